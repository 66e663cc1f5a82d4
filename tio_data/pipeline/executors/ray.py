"""Build tasks on a Ray cluster (``tio-data build --executor ray``): the same per-task
functions as the local executor, one Ray task per index. The only module that imports
ray, and only inside its functions, so tio-data works without Ray installed.
"""

from __future__ import annotations

import hashlib
import logging
import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache
from importlib import metadata
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

import tio_data
from tio_data.pipeline.outdir import BuildError

if TYPE_CHECKING:
    from tio_data.pipeline.executors.spec import Advance, ExecutorSpec, TaskFn

MAX_RETRIES = 3  # resubmissions of a task whose worker process or node died
LOCAL_OBJECT_STORE_BYTES = 128 << 20  # it holds only the context and the tasks' counts
CONNECT_SECONDS = 10.0  # a --ray-address that does not accept a connection by then is refused
STOP_WAIT_SECONDS = 60.0  # after a failure, how long to wait for cancelled tasks to stop
# Distributions whose version shapes the bytes a task writes (codecs, parquet writer).
OUTPUT_DISTRIBUTIONS = ("tio-data", "pillow", "pyarrow", "numpy", "simplejpeg", "PyTurboJPEG")
SOURCE_DIGEST = "tio-data source"  # a digest of the package's files, beside the versions


def _import_ray() -> ModuleType:
    # Before the import: no usage-stats prompt or report; and the errors of tasks cancelled
    # after a failure are not printed at exit (the first failure is the one reported).
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("RAY_IGNORE_UNHANDLED_ERRORS", "1")
    try:
        import ray
    except ImportError as exc:
        raise BuildError(
            f"--executor ray needs Ray ({exc}): pip install 'tio-data[ray]', "
            "or use --executor local"
        ) from exc
    return ray


@cache
def output_environment() -> tuple[tuple[str, str | None], ...]:
    """What shapes the bytes a task writes, in this process: a digest of tio-data's own
    files (a checkout's edits do not change the version) and the installed versions of
    :data:`OUTPUT_DISTRIBUTIONS` (None: not installed)."""

    def version(name: str) -> str | None:
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return None

    return (
        (SOURCE_DIGEST, _package_digest()),
        *((name, version(name)) for name in OUTPUT_DISTRIBUTIONS),
    )


def _package_digest() -> str:
    root = Path(tio_data.__file__).parent
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0")
        digest.update(hashlib.sha256(path.read_bytes()).digest())
    return digest.hexdigest()[:16]


def _check_reachable(address: str, timeout: float = CONNECT_SECONDS) -> None:
    """One bounded TCP connect to ``host:port`` (or ``ray://host:port``) before
    ``ray.init``, which on an address where nothing listens retries for ever with GCS
    warnings: :class:`BuildError` at once on a refusal, after ``timeout`` seconds on
    silence. ``auto`` and other forms are left to Ray."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit() or not host:
        return
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except OSError as exc:
        why = "timed out" if isinstance(exc, TimeoutError) else exc.strerror or str(exc)
        raise BuildError(
            f"--ray-address {address}: cannot connect to the Ray cluster there ({why}; the "
            f"connect waits at most {timeout:.0f} s); start it (ray start --head) or check "
            "the address"
        ) from None


@contextmanager
def ray_session(spec: ExecutorSpec) -> Iterator[None]:
    """Connected to Ray for the duration: to ``spec.ray_address`` (or ``RAY_ADDRESS``),
    else to a local cluster of ``spec.workers`` CPUs started here. At the end a local
    cluster is shut down and a remote one only disconnected from. If Ray is already
    initialized (the caller's ``ray.init``, or an enclosing session) it is used as it is
    and left as it is."""
    ray = _import_ray()
    if ray.is_initialized():
        yield
        return
    address = spec.ray_address or os.environ.get("RAY_ADDRESS") or None
    options: dict[str, Any] = {"include_dashboard": False, "logging_level": logging.WARNING}
    if address is None:
        # "local": a new cluster, never one another user started on this machine.
        options |= {
            "address": "local",
            "num_cpus": spec.workers,
            "object_store_memory": LOCAL_OBJECT_STORE_BYTES,
        }
    else:
        options["address"] = address
        _check_reachable(address)
    try:
        ray.init(**options)
    except ConnectionError as exc:
        where = f"the Ray cluster at {address}" if address else "a local Ray cluster"
        raise BuildError(f"cannot connect to {where}: {exc}") from exc
    except ValueError as exc:  # a malformed address
        if address is None:
            raise
        raise BuildError(f"--ray-address {address}: {exc}") from exc
    try:
        yield
    finally:
        ray.shutdown()


def run_on_ray(
    fn: TaskFn,
    ctx: Any,
    n_tasks: int,
    spec: ExecutorSpec,
    advance: Advance,
    *,
    desc: str,
) -> None:
    """Run ``fn(ctx, i)`` for every ``i`` as Ray tasks, calling ``advance`` with each
    result as it arrives; at most ``spec.workers`` tasks in flight. On the first failure
    the tasks in flight are cancelled and waited for, then the task's error is raised.

    It runs the same per-task functions as the local executor, ``fn(ctx, index) -> int``:
    the context is put in the object store once, one Ray task per index, at most
    ``workers`` in flight. A task lost with its worker process or node is resubmitted (up to
    :data:`MAX_RETRIES` times), which is safe because tasks are idempotent: a finished task
    left its ``.done`` marker, and temporary names are unique per host and process
    (:mod:`tio_data.io.files`), so a retry can never write into the temporary of the attempt it
    replaces, even if that one is still running on a node the cluster gave up on. An
    exception a task raises is not retried (it would raise again) and reaches the driver as
    the task raised it (type, message, errno, filename; the remote traceback chained), so a
    :class:`~tio_data.errors.TioDataError` or an unwritable OUT is one ``error:`` line.

    Every node must see the sources and OUT at the same paths (a shared filesystem) and run
    the driver's tio-data and codec versions: a task checks them (:func:`output_environment`)
    before it runs.
    """
    if n_tasks == 0:
        return
    ray = _import_ray()
    with ray_session(spec):
        task = ray.remote(num_cpus=1, max_retries=MAX_RETRIES, retry_exceptions=False)(_run_task)
        ctx_ref = ray.put(ctx)
        environment = output_environment()
        gate = _gate_class(ray).remote()
        in_flight: dict[Any, int] = {}  # ObjectRef -> task index
        submitted = 0
        try:
            while submitted < n_tasks or in_flight:
                while submitted < n_tasks and len(in_flight) < spec.workers:
                    ref = task.remote(fn, ctx_ref, submitted, environment, gate)
                    in_flight[ref] = submitted
                    submitted += 1
                (ref,), _ = ray.wait(list(in_flight), num_returns=1)
                index = in_flight.pop(ref)
                advance(_result(ray, ref, f"{desc} task {index}"))
        finally:
            _stop(ray, list(in_flight), gate)
            ray.kill(gate)


@cache
def _gate_class(ray: ModuleType) -> Any:
    """The actor class of a run's gate: open while the run goes on, closed by the driver
    before it cancels the tasks in flight after a failure. A task checks it before it
    starts, so one that Ray starts after the cancellation (a task between its lease and its
    start when ``ray.cancel`` came, or one resubmitted after its worker was killed) does
    nothing; one that had started is killed by the forced cancel."""

    @ray.remote(num_cpus=0, max_restarts=0)
    class Gate:
        def __init__(self) -> None:
            self.open = True

        def close(self) -> None:
            self.open = False

        def is_open(self) -> bool:
            return self.open

    return Gate


def _run_task(
    fn: TaskFn,
    ctx: Any,
    index: int,
    driver_environment: tuple[tuple[str, str | None], ...],
    gate: Any = None,
) -> int:
    """One task on a Ray worker, after checking that the node has the driver's versions
    of what shapes the output (with others it would write other bytes) and that the run
    has not been stopped (:func:`_gate_class`: then it returns at once, writing nothing)."""
    here = dict(output_environment())
    for name, version in driver_environment:
        if here.get(name) != version:
            fix = (
                "install the driver's tio-data on the nodes; where they share its files, do not "
                "edit them during a build"
                if name == SOURCE_DIGEST
                else "install the driver's environment on the nodes"
            )
            raise BuildError(
                f"Ray node {socket.gethostname()} has {name} {here.get(name) or 'not installed'}"
                f", the driver {version or 'not installed'}: every node must run the driver's "
                f"code and versions ({fix})"
            )
    if gate is not None and not _import_ray().get(gate.is_open.remote()):
        return 0
    return fn(ctx, index)


def _result(ray: ModuleType, ref: Any, what: str) -> int:
    """A finished task's count; its exception raised as the task raised it."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as exc:
        cause = exc.cause
        if not isinstance(cause, Exception) or isinstance(cause, ray.exceptions.RayError):
            raise
        if isinstance(cause, ImportError):  # the driver imported the same code: the node lacks it
            raise BuildError(
                f"{what} on the Ray cluster: {cause}: every node needs the driver's environment "
                "(tio-data and its dependencies)"
            ) from exc
        raise cause from exc  # exc's text is the remote traceback
    except ray.exceptions.RayError as exc:  # e.g. the worker or node died on every attempt
        text = str(exc).strip()
        why = text.splitlines()[0] if text else type(exc).__name__
        raise BuildError(
            f"{what} failed on the Ray cluster: {why} (a task lost with its worker is "
            f"retried {MAX_RETRIES} times); the build is unfinished: rerun to resume"
        ) from exc


def _stop(ray: ModuleType, refs: list[Any], gate: Any) -> None:
    """Close the gate, cancel the tasks still in flight and wait until they have stopped,
    so that no task writes into OUT once the driver handles a failure (and deletes
    temporaries)."""
    if not refs:
        return
    ray.get(gate.close.remote())
    for ref in refs:
        ray.cancel(ref, force=True)
    ray.wait(refs, num_returns=len(refs), timeout=STOP_WAIT_SECONDS)
