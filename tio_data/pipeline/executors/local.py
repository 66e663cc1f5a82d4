"""The local executor: tasks in this process (one worker) or in a pool of spawned worker
processes that die with the build's process."""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed, wait
from contextlib import contextmanager
from typing import Any

import pyarrow as pa

from tio_data.core.images import forget_probed_files
from tio_data.pipeline.executors.spec import Advance, ExecutorSpec, TaskFn

_session_pools: dict[ExecutorSpec, ProcessPoolExecutor] = {}  # of the open local sessions


@contextmanager
def local_session(executor: ExecutorSpec) -> Iterator[None]:
    """The local pool's worker processes, started once for the stages of one build (none
    for one worker)."""
    if executor.workers <= 1 or executor in _session_pools:
        yield
        return
    with _process_pool(executor.workers) as pool:
        _session_pools[executor] = pool
        try:
            yield
        finally:
            del _session_pools[executor]


def release_memory() -> None:
    """Give the memory a finished stage freed back to the system, so that the driver's
    peak is the largest stage's, not the sum of their leftovers: Python's garbage, Arrow's
    pool (jemalloc keeps freed pages) and glibc's heap (``malloc_trim``)."""
    forget_probed_files()  # the scan's image probes (the driver runs scan tasks at 1 worker)
    gc.collect()
    pa.default_memory_pool().release_unused()
    if _LIBC is not None:
        _LIBC.malloc_trim(0)


def _load_libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
    except OSError:
        return None
    return libc if libc is not None and hasattr(libc, "malloc_trim") else None


_LIBC = _load_libc()


def _process_pool(workers: int) -> ProcessPoolExecutor:
    # spawn, not fork: pyarrow's thread pools do not survive a fork. A
    # ProcessPoolExecutor, not a multiprocessing.Pool: when a task fails the pool is
    # terminated, and Pool.terminate() can kill a worker holding the result queue's
    # lock, which hangs the parent forever (seen with two workers on a full disk).
    # The workers are the parallelism: the tokenizer's own thread pool would only add CPU.
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    return ProcessPoolExecutor(
        workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_exit_with_parent,
        initargs=(os.getpid(),),
    )


_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _exit_with_parent(parent: int) -> None:
    """A pool worker's first act: die with the build's process (killed with SIGKILL, it
    cannot tell its workers). On Linux the kernel kills the worker as the parent dies
    (``PR_SET_PDEATHSIG``): a worker that lived on would keep writing into OUT after the
    parent's lock is gone, under the feet of the next build there. Elsewhere, and as a
    fallback, a thread that polls the parent ends the worker within a second."""
    if _LIBC is not None and hasattr(_LIBC, "prctl"):
        _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent:  # the parent died before the line above
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def run_local(fn: TaskFn, ctx: Any, n_tasks: int, executor: ExecutorSpec, advance: Advance) -> None:
    if executor.workers <= 1 or n_tasks <= 1:
        for i in range(n_tasks):
            advance(fn(ctx, i))
        return
    pool = _session_pools.get(executor)
    if pool is not None:
        _run_in_pool(pool, fn, ctx, n_tasks, advance)
        return
    with _process_pool(min(executor.workers, n_tasks)) as pool:
        _run_in_pool(pool, fn, ctx, n_tasks, advance)


def _run_in_pool(
    pool: ProcessPoolExecutor, fn: TaskFn, ctx: Any, n_tasks: int, advance: Advance
) -> None:
    futures = [pool.submit(fn, ctx, i) for i in range(n_tasks)]
    try:
        for future in as_completed(futures):
            advance(future.result())
    finally:
        for future in futures:
            future.cancel()
        wait(futures)  # the running ones: no task writes once the caller handles a failure
