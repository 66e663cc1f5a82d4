"""Executors: the local process pool and a real local Ray cluster run the same tasks and
write the same bytes; task failures come back as the task raised them; temporary names
are unique per host and process and stale ones are removed; the core never imports ray.

One Ray cluster (2 CPUs) serves the whole module: it is started by the executor's own
session code and shut down at the end. Ray must be installed (it is in the dev extra).
"""

from __future__ import annotations

import errno
import gzip
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import ray
import yaml

from tio_data.errors import InputDriftError
from tio_data.io import files
from tio_data.pipeline import BuildError, run_build
from tio_data.pipeline.executors import ExecutorSpec, executor_session, run_tasks
from tio_data.pipeline.executors.ray import MAX_RETRIES, _run_task, output_environment

pytestmark = pytest.mark.slow  # builds, runs or servers: not in scripts/test.sh --quick

REPO = Path(__file__).resolve().parents[1]
RAY2 = ExecutorSpec("ray", workers=2)


@pytest.fixture(scope="module")
def ray_address() -> Iterator[str]:
    """A local Ray cluster for the module, started (and stopped) by ``executor_session``;
    yields its address. This module's helper tasks are shipped to the workers by value."""
    module = sys.modules[__name__]
    ray.cloudpickle.register_pickle_by_value(module)
    try:
        with executor_session(RAY2):
            assert ray.is_initialized()
            assert ray.cluster_resources()["CPU"] == 2
            yield ray.get_runtime_context().gcs_address
        assert not ray.is_initialized()  # the session shut down the cluster it started
    finally:
        ray.cloudpickle.unregister_pickle_by_value(module)


@pytest.fixture(scope="module")
def small_shards_recipe(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """recipes/full.yaml (all nine sources) with shards of at most 150 samples: several
    write tasks per split, so tasks of a stage run side by side and finish in any order."""
    recipe = yaml.safe_load((REPO / "recipes" / "full.yaml").read_text())
    recipe.setdefault("shard", {})["max_samples"] = 150
    path = tmp_path_factory.mktemp("recipe") / "full-small-shards.yaml"
    path.write_text(yaml.safe_dump(recipe, sort_keys=False))
    return path


def tree_digest(out: Path) -> dict[str, str]:
    """sha256 of every file under ``out`` (the lock aside: it is gone after a build)."""
    return {
        str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(out.rglob("*"))
        if p.is_file() and p.name != ".tio-data.lock"
    }


# ---------------------------------------------------------------- same bytes everywhere


def test_local_and_ray_write_the_same_bytes(
    ray_address: str, demo_sources: Path, small_shards_recipe: Path, tmp_path: Path
) -> None:
    runs = {
        "local-1": {"workers": 1},
        "local-2": {"workers": 2},
        "ray-2": {"workers": 2, "executor": "ray"},
    }
    digests = {}
    for name, options in runs.items():
        result = run_build(
            small_shards_recipe, demo_sources, tmp_path / name, progress=False, **options
        )
        digests[name] = tree_digest(tmp_path / name)
        assert result.manifest["samples"] > 0
    reference = digests["local-1"]
    assert sum(name.endswith(".tar") for name in reference) >= 6  # several write tasks
    assert {".work"}.isdisjoint(n.split("/")[0] for n in reference)  # only the build
    for name, digest in digests.items():
        assert digest == reference, f"{name} differs from local-1"
    manifest = (tmp_path / "ray-2" / "manifest.json").read_text()
    for executor_specific in ('"ray"', '"executor"', '"workers"', '"ray_address"'):
        assert executor_specific not in manifest  # as a key or a value
    assert os.uname().nodename not in manifest


def test_a_resumed_build_finishes_on_ray_what_local_started(
    ray_address: str, demo_sources: Path, small_shards_recipe: Path, tmp_path: Path
) -> None:
    """Half the write tasks done locally, the rest on Ray, after stale temporaries of
    two other hosts (and of an older tio-data) were left in OUT and .work: the build
    deletes them and writes the bytes of a build done in one go."""
    reference = tmp_path / "reference"
    run_build(small_shards_recipe, demo_sources, reference, progress=False)
    out = tmp_path / "out"
    run_build(small_shards_recipe, demo_sources, out, keep_work=True, progress=False)
    (out / "manifest.json").unlink()  # unfinished: finalize must run again
    write_dir = out / ".work" / "write"
    done = sorted(write_dir.glob("*.done"))
    for marker in done[::2]:  # every other write task must run again
        marker.unlink()
        shard = marker.name.removesuffix(".done")
        for suffix in (".tar", ".parquet", ".stats.json"):
            (out / f"{shard}{suffix}").unlink()
    shard = done[0].name.removesuffix(".done")
    stale = [
        out / files.temporary_name(f"{shard}.tar", "node-a-4242-0badf00d"),
        out / files.temporary_name(f"{shard}.tar", "node-b-4242-0badf00d"),
        out / f".{shard}.parquet.tmp4242",  # named as before temporaries named the host
        write_dir / files.temporary_name(f"{shard}.rejects.jsonl", "node-a-7-12345678"),
    ]
    for path in stale:
        path.write_bytes(b"partial")
    run_build(small_shards_recipe, demo_sources, out, executor="ray", workers=2, progress=False)
    assert not [p for p in stale if p.exists()]
    assert tree_digest(out) == tree_digest(reference)


def _record_pid(ctx: str, index: int) -> int:
    Path(ctx, f"{os.getpid()}-{index}").touch()
    return 1


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_a_session_keeps_one_pool_for_all_stages(tmp_path: Path) -> None:
    """Without a session each stage's pool is gone when the stage ends; in one, the
    workers of the first stage are still there (and serve the next) until it closes."""
    spec = ExecutorSpec("local", workers=2)
    with executor_session(spec):
        for stage in ("scan", "write"):
            assert run_tasks(_record_pid, str(tmp_path), 4, executor=spec, desc=stage,
                             unit="u", progress=False) == 4  # fmt: skip
        pids = {int(p.name.split("-")[0]) for p in tmp_path.iterdir()}
        assert 1 <= len(pids) <= 2 and os.getpid() not in pids
        assert all(_alive(pid) for pid in pids)
    assert not any(_alive(pid) for pid in pids)


# ---------------------------------------------------------------- failures


def test_a_task_error_is_one_error_line(
    ray_address: str, demo_sources: Path, tmp_path: Path
) -> None:
    """A source file whose records all fail the adapter's structure check stops the
    build in a scan task on Ray: the CLI (joining the module's cluster with
    --ray-address) prints the task's error as one line, exit 2, and the cluster it
    joined is left running."""
    sources = tmp_path / "sources"
    (sources / "guesswhat").mkdir(parents=True)
    for name in ("invig", "coco", "openimages"):
        (sources / name).symlink_to(demo_sources / name)
    for split in ("train", "test"):
        name = f"guesswhat/guesswhat.{split}.jsonl.gz"
        (sources / name).symlink_to(demo_sources / name)
    with gzip.open(sources / "guesswhat" / "guesswhat.valid.jsonl.gz", "wt") as fh:
        for i in range(40):
            fh.write(json.dumps({"status": "success", "qas": i, "image": {"id": i}}) + "\n")
    recipe = REPO / "recipes" / "ivg.yaml"
    with pytest.raises(InputDriftError, match=r"guesswhat\.valid\.jsonl\.gz: 40 of 40 records"):
        run_build(recipe, sources, tmp_path / "in-process", executor="ray", workers=2,
                  progress=False)  # fmt: skip
    proc = subprocess.run(
        [sys.executable, "-m", "tio_data.cli", "build", "--recipe", str(recipe),
         "--sources", str(sources), "--out", str(tmp_path / "cli"), "--executor", "ray",
         "--ray-address", ray_address, "--no-progress"],
        capture_output=True, text=True, cwd=REPO, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: guesswhat/guesswhat.valid.jsonl.gz")
    assert ray.is_initialized() and ray.get(ray.put(7)) == 7  # still up for the module


def _fail_on_index_2(ctx: str, index: int) -> int:
    if index == 2:
        raise FileNotFoundError(errno.ENOENT, "No such file or directory", f"{ctx}/missing")
    return 1


def test_a_task_exception_keeps_its_type_errno_and_filename(
    ray_address: str, tmp_path: Path
) -> None:
    with pytest.raises(FileNotFoundError) as caught:
        run_tasks(_fail_on_index_2, str(tmp_path), 4, executor=RAY2, desc="t", unit="u",
                  progress=False)  # fmt: skip
    assert type(caught.value) is FileNotFoundError  # not Ray's wrapper class
    assert (caught.value.errno, caught.value.filename) == (errno.ENOENT, f"{tmp_path}/missing")
    assert "_fail_on_index_2" in str(caught.value.__cause__)  # the remote traceback


def _fail_at_once_or_write_late(ctx: str, index: int) -> int:
    if index == 0:
        raise ValueError("task 0 failed")
    time.sleep(3)
    Path(ctx, f"late-{index}").write_text("written after the failure")
    return 1


def test_tasks_in_flight_are_stopped_after_a_failure(ray_address: str, tmp_path: Path) -> None:
    """The driver handles a failure (and deletes temporaries) only once no task can
    still write."""
    with pytest.raises(ValueError, match="task 0 failed"):
        run_tasks(_fail_at_once_or_write_late, str(tmp_path), 6, executor=RAY2, desc="t",
                  unit="u", progress=False)  # fmt: skip
    time.sleep(4)  # past the moment task 1 would have written, had it not been stopped
    assert list(tmp_path.iterdir()) == []


def _write_marker(ctx: str, index: int) -> int:
    Path(ctx, f"ran-{index}").write_text("ran")
    return 1


def test_a_task_started_after_the_gate_closed_does_nothing(
    ray_address: str, tmp_path: Path
) -> None:
    """The race a cancellation cannot close (a task Ray starts after the driver cancelled
    it): the driver closes the run's gate first, and a task that starts then writes
    nothing."""
    from tio_data.pipeline.executors.ray import _gate_class

    with executor_session(RAY2):
        gate = _gate_class(ray).remote()
        run = ray.remote(num_cpus=1)(_run_task)
        env = output_environment()
        assert ray.get(run.remote(_write_marker, str(tmp_path), 0, env, gate)) == 1
        ray.get(gate.close.remote())
        assert ray.get(run.remote(_write_marker, str(tmp_path), 1, env, gate)) == 0
        ray.kill(gate)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ran-0"]


def _die_on_first_attempt(ctx: str, index: int) -> int:
    attempt = Path(ctx, f"attempt-{index}")
    if not attempt.exists():
        attempt.write_text(str(os.getpid()))
        os._exit(1)  # the worker process dies mid-task: Ray resubmits it
    return index + 1


def _always_die(ctx: str, index: int) -> int:
    os._exit(1)


def test_a_task_lost_with_its_worker_is_retried(ray_address: str, tmp_path: Path) -> None:
    total = run_tasks(_die_on_first_attempt, str(tmp_path), 2, executor=RAY2, desc="t",
                      unit="u", progress=False)  # fmt: skip
    assert total == 1 + 2
    with pytest.raises(BuildError, match=rf"write task 0 failed .* retried {MAX_RETRIES} times"):
        run_tasks(_always_die, str(tmp_path), 1, executor=RAY2, desc="write", unit="u",
                  progress=False)  # fmt: skip


def _import_what_the_node_lacks(ctx: str, index: int) -> int:
    import tio_data_plugin_missing_on_the_nodes  # noqa: F401

    return 1


def test_a_node_missing_a_module_is_one_error(ray_address: str) -> None:
    with pytest.raises(BuildError, match=r"^scan task 0 on the Ray cluster: No module named "
                       r"'tio_data_plugin_missing_on_the_nodes': every node needs the driver's "
                       r"environment"):  # fmt: skip
        run_tasks(_import_what_the_node_lacks, None, 1, executor=RAY2, desc="scan", unit="u",
                  progress=False)  # fmt: skip


def test_a_node_with_other_versions_refuses_to_run(tmp_path: Path) -> None:
    driver = tuple(
        (name, "0.0.0-elsewhere" if name == "tio-data" else version)
        for name, version in output_environment()
    )
    with pytest.raises(BuildError, match=r"has tio-data \S+, the driver 0\.0\.0-elsewhere"):
        _run_task(_fail_on_index_2, str(tmp_path), 0, driver)
    assert _run_task(_fail_on_index_2, str(tmp_path), 0, output_environment()) == 1


OTHER_CODE_DRIVER = textwrap.dedent(
    """
    import operator, sys
    sys.path.insert(0, sys.argv[1])  # this driver's tio_data: an edited copy
    import tio_data
    from tio_data.pipeline import BuildError
    from tio_data.pipeline.executors import ExecutorSpec, run_tasks
    assert tio_data.__file__.startswith(sys.argv[1])
    spec = ExecutorSpec("ray", workers=2, ray_address=sys.argv[2])
    try:
        run_tasks(operator.add, 0, 2, executor=spec, desc="scan", unit="records", progress=False)
    except BuildError as exc:
        print(exc)
    """
)


def test_nodes_running_other_tio_data_code_are_refused(ray_address: str, tmp_path: Path) -> None:
    """A driver whose tio-data has one edited file (same version number) joins the
    module's cluster, whose workers import the installed tio-data: its tasks refuse."""
    copy = tmp_path / "checkout"
    shutil.copytree(Path(files.__file__).parents[1], copy / "tio_data",
                    ignore=shutil.ignore_patterns("__pycache__"))  # fmt: skip
    with open(copy / "tio_data" / "core" / "text.py", "a") as fh:
        fh.write("\n# an edit on the driver's machine only\n")
    proc = subprocess.run(
        [sys.executable, "-c", OTHER_CODE_DRIVER, str(copy), ray_address],
        capture_output=True, text=True, cwd=tmp_path, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert re.fullmatch(
        r"Ray node \S+ has tio-data source [0-9a-f]{16}, the driver [0-9a-f]{16}: every node "
        r"must run the driver's code and versions \(install the driver's tio-data on the "
        r"nodes; where they share its files, do not edit them during a build\)\n",
        proc.stdout,
    ), proc.stdout


# ---------------------------------------------------------------- temporary names


def test_temporary_names_are_unique_per_host_and_process(monkeypatch: pytest.MonkeyPatch) -> None:
    target = Path("/out/train-000000.tar")
    names = set()
    for host in ("node-a", "node-b.cluster.local", "node-a"):  # node-a twice: a retry
        monkeypatch.setattr(files, "_writer_tag", None)  # a new process ...
        monkeypatch.setattr(files.socket, "gethostname", lambda host=host: host)
        tmp = files.tmp_path(target)
        assert files.tmp_path(target) == tmp  # stable within a process
        assert tmp.parent == target.parent and tmp.name.startswith(".train-000000.tar.tmp-")
        assert host.replace(".", "-") in tmp.name and str(os.getpid()) in tmp.name
        assert files.temporary_target(tmp.name) == target.name
        names.add(tmp.name)
    assert len(names) == 3  # same host, same pid, new attempt: still another name
    child = subprocess.run(
        [sys.executable, "-c", "from pathlib import Path; from tio_data.io.files import tmp_path; "
         "print(tmp_path(Path('/out/train-000000.tar')).name)"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    assert files.temporary_target(child) == target.name and child not in names


def test_temporary_targets_and_stale_removal(tmp_path: Path) -> None:
    ours = {
        ".a.tar.tmp-node-1-99-deadbeef": "a.tar",
        ".a.tar.tmp-n-1-0-00000000": "a.tar",
        ".x.stats.json.tmp12": "x.stats.json",  # named as before temporaries named the host
    }
    not_ours = ["a.tar", ".a.tar", ".a.tar.tmp", ".a.tar.tmp-node-99", ".a.tar.tmp-h-1-xyz",
                "a.tar.tmp12", ".a.tar.tmp-h-1-DEADBEEF"]  # fmt: skip
    for name, target in ours.items():
        assert files.temporary_target(name) == target
    for name in not_ours:
        assert files.temporary_target(name) is None, name
    (tmp_path / "deep" / "er").mkdir(parents=True)
    for i, name in enumerate([*ours, *not_ours]):
        (tmp_path / ("deep/er" if i % 2 else "") / name).write_text("x")
    assert files.remove_stale_temporaries(tmp_path) == len(ours)
    left = sorted(p.name for p in tmp_path.rglob("*") if p.is_file())
    assert left == sorted(not_ours)


def test_a_failed_atomic_write_leaves_no_temporary(tmp_path: Path) -> None:
    with pytest.raises(TypeError):  # fails after the temporary was created
        files.atomic_write_bytes(tmp_path / "x.json", "not bytes")  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- ray stays optional

NO_RAY_BUILD = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    import tio_data.pipeline
    from tio_data.pipeline import run_build
    assert "ray" not in sys.modules, "import tio_data.pipeline imported ray"
    run_build(Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]), workers=2, progress=False)
    assert "ray" not in sys.modules, "a local build imported ray"
    print("ok")
    """
)

WITHOUT_RAY = textwrap.dedent(
    """
    import sys
    sys.modules["ray"] = None  # as if Ray were not installed: import ray raises ImportError
    from tio_data.pipeline import BuildError
    from tio_data.pipeline.executors import ExecutorSpec, run_tasks
    try:
        run_tasks(print, None, 1, executor=ExecutorSpec("ray"), desc="scan", unit="records")
    except BuildError as exc:
        print(exc)
    """
)


def test_the_pipeline_and_a_local_build_do_not_import_ray(
    demo_sources: Path, tmp_path: Path
) -> None:
    recipe = REPO / "recipes" / "ivg.yaml"
    proc = subprocess.run(
        [sys.executable, "-c", NO_RAY_BUILD, str(recipe), str(demo_sources), str(tmp_path / "o")],
        capture_output=True, text=True, cwd=REPO, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_the_ray_executor_without_ray_says_what_to_install() -> None:
    proc = subprocess.run(
        [sys.executable, "-c", WITHOUT_RAY], capture_output=True, text=True, cwd=REPO, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    assert (
        "--executor ray needs Ray" in proc.stdout and "pip install 'tio-data[ray]'" in proc.stdout
    )


_SLOW_POOL = """
import sys, time
from tio_data.pipeline.executors import ExecutorSpec, run_tasks

def slow(ctx, index):
    time.sleep(60)
    return 1

if __name__ == "__main__":
    run_tasks(slow, None, 4, executor=ExecutorSpec(workers=2), desc="t", unit="t", progress=False)
"""


def _children(pid: int) -> set[int]:
    found = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.add(int(stat.parent.name))
    return found


def test_pool_workers_exit_when_the_build_is_killed(tmp_path: Path) -> None:
    """A SIGKILLed build cannot tell its pool workers: they watch their parent and exit
    instead of waiting on the task queue forever."""
    import signal
    import subprocess
    import time

    script = tmp_path / "slow_pool.py"
    script.write_text(_SLOW_POOL, encoding="utf-8")
    proc = subprocess.Popen([sys.executable, str(script)])
    deadline = time.monotonic() + 60
    workers: set[int] = set()
    while time.monotonic() < deadline:
        workers = {p for p in _children(proc.pid) if "spawn_main" in _cmdline(p)}
        if len(workers) == 2:
            break
        time.sleep(0.2)
    assert len(workers) == 2, "the pool did not start"
    time.sleep(1.0)  # the workers run their initializer before taking a task
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(Path(f"/proc/{p}").exists() for p in workers):
        time.sleep(0.2)
    alive = [p for p in workers if Path(f"/proc/{p}").exists() and _state(p) != "Z"]
    assert not alive, f"pool workers {alive} outlived their killed parent"


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "gone"


_KILLED_PARENT = """
import ctypes, os, sys, time
from pathlib import Path
from tio_data.pipeline.executors import ExecutorSpec, run_tasks


def task(folder, i):
    signal = ctypes.c_int(0)
    ctypes.CDLL(None).prctl(2, ctypes.byref(signal), 0, 0, 0)  # PR_GET_PDEATHSIG
    Path(folder, f"worker{i}").write_text(f"{os.getpid()} {signal.value}")
    time.sleep(60)
    Path(folder, f"late{i}").write_text("written after the build was killed")
    return 1


if __name__ == "__main__":
    run_tasks(task, sys.argv[1], 2, executor=ExecutorSpec("local", 2), desc="t", unit="x",
              progress=False)
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(") ")[-1][0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_pool_workers_die_with_a_killed_build(tmp_path: Path) -> None:
    """A build killed with SIGKILL cannot stop its workers; the kernel must (a worker that
    lived on would write into OUT after the build's lock is gone, under a rerun)."""
    import signal

    script = tmp_path / "killed_parent.py"
    script.write_text(_KILLED_PARENT)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path)], cwd=REPO)
    deadline = time.monotonic() + 120
    while len(list(tmp_path.glob("worker*"))) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    workers = [p.read_text().split() for p in sorted(tmp_path.glob("worker*"))]
    assert len(workers) == 2
    assert all(int(sig) == signal.SIGKILL for _, sig in workers)  # set before any task
    proc.kill()
    proc.wait()
    while any(_alive(int(pid)) for pid, _ in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(int(pid)) for pid, _ in workers)
    assert not list(tmp_path.glob("late*"))
