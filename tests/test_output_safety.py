"""Output folder safety: --overwrite deletes only what the build wrote, a lock keeps two
builds out of one folder, a build killed in its final cleanup can be rerun, and every
problem writing --out (a file, read-only, full) is one ``error:`` line, exit code 2.

Read-only and full folders are real small tmpfs mounts (root only; skipped otherwise).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from click.testing import Result
from typer.testing import CliRunner

from tio_data.cli import app
from tio_data.pipeline import BuildError, run_build
from tio_data.pipeline import outdir as outdir_module
from tio_data.pipeline import write as write_stage
from tio_data.pipeline.outdir import OutputLock, output_error
from tio_data.tools.validate import validate_build

REPO = Path(__file__).resolve().parents[1]
IVG = REPO / "recipes" / "ivg.yaml"
runner = CliRunner()


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@dataclass(frozen=True)
class Reference:
    """A clean build of the demo sources, kept with its work dir (to measure it)."""

    out: Path
    tree: dict[str, bytes]  # what a finished output holds, byte for byte (no .work)

    def size(self, pattern: str) -> int:
        return sum(p.stat().st_size for p in self.out.glob(pattern) if p.is_file())


@pytest.fixture(scope="module")
def reference(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Reference:
    out = tmp_path_factory.mktemp("reference") / "out"
    run_build(IVG, demo_sources, out, keep_work=True, progress=False)
    tree = {k: v for k, v in tree_bytes(out).items() if not k.startswith(".work/")}
    return Reference(out, tree)


def finished_copy(reference: Reference, dst: Path, *, keep_work: bool = False) -> Path:
    """A finished output without a build (copying is cheaper than building)."""
    shutil.copytree(
        reference.out, dst, ignore=None if keep_work else shutil.ignore_patterns(".work")
    )
    return dst


def interrupted_build(sources: Path, out: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A build stopped in the write stage: plan written, the first shard finished."""
    real = write_stage.run_write_task

    def crash_on_second(ctx, index):  # type: ignore[no-untyped-def]
        if index == 1:
            raise KeyboardInterrupt("killed")
        return real(ctx, index)

    monkeypatch.setattr("tio_data.pipeline.run_write_task", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        run_build(IVG, sources, out, progress=False)
    monkeypatch.setattr("tio_data.pipeline.run_write_task", real)
    assert (out / ".work" / "plan" / "plan.json").exists()
    assert not (out / "manifest.json").exists()


def cli_build(sources: Path, out: Path, *extra: str) -> Result:
    args = ["build", "--recipe", str(IVG), "--sources", str(sources), "--out", str(out)]
    return runner.invoke(app, [*args, "--no-progress", *extra])


def one_error_line(result: Result) -> str:
    """The single ``error:`` line of a failed command (exit 2, no traceback)."""
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert result.exit_code == 2, result.output
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), result.stderr
    assert "Traceback" not in result.output
    return lines[0]


def cli_command(sources: Path, out: Path, *extra: str) -> list[str]:
    """The real command line (a subprocess: what a user runs)."""
    return [
        sys.executable,
        "-m",
        "tio_data.cli",
        "build",
        "--recipe",
        str(IVG),
        "--sources",
        str(sources),
        "--out",
        str(out),
        "--no-progress",
        *extra,
    ]


# ---------------------------------------------------------------- --overwrite


@pytest.mark.slow
def test_overwrite_keeps_a_shard_the_manifest_does_not_list(
    demo_sources: Path, reference: Reference, tmp_path: Path
) -> None:
    out = finished_copy(reference, tmp_path / "out")
    (out / "train-000099.tar").write_bytes(b"mine")
    before = tree_bytes(out)
    with pytest.raises(BuildError, match=r"refuses to empty .*train-000099\.tar"):
        run_build(IVG, demo_sources, out, overwrite=True, progress=False)
    assert tree_bytes(out) == before  # nothing deleted, no lock file left
    # Reusing the finished build writes nothing, so the foreign file is no obstacle.
    assert run_build(IVG, demo_sources, out, progress=False).skipped
    assert tree_bytes(out) == before


@pytest.mark.slow
def test_overwrite_deletes_exactly_what_the_build_wrote(
    demo_sources: Path, reference: Reference, tmp_path: Path
) -> None:
    out = finished_copy(reference, tmp_path / "out", keep_work=True)
    leftovers = [
        ".train-000000.tar.tmp123",  # a killed writer's temporary of a listed shard
        ".rejects.jsonl.tmp7",
        ".work.trash-4242/scan/x.arrow",  # a cleanup killed half-way
    ]
    for name in leftovers:
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_bytes(b"")
    (out / ".tio-data.lock").write_bytes(b"")  # a stale lock: taken over, then removed
    (out / ".mine.tmp12").write_bytes(b"mine")  # matches the temporaries' pattern only
    with pytest.raises(BuildError, match=r"did not write: \.mine\.tmp12"):
        run_build(IVG, demo_sources, out, overwrite=True, progress=False)
    assert all((out / name).exists() for name in leftovers)
    (out / ".mine.tmp12").unlink()
    result = run_build(IVG, demo_sources, out, overwrite=True, progress=False)
    assert not result.skipped
    assert tree_bytes(out) == reference.tree


@pytest.mark.slow
def test_overwrite_of_an_unfinished_build(
    demo_sources: Path, reference: Reference, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "out"
    interrupted_build(demo_sources, out, monkeypatch)
    (out / ".train-000000.tar.tmp99").write_bytes(b"partial")  # planned: ours
    (out / "validation-000099.tar").write_bytes(b"mine")  # not planned: foreign
    with pytest.raises(BuildError, match=r"validation-000099\.tar"):
        run_build(IVG, demo_sources, out, overwrite=True, progress=False)
    assert (out / ".train-000000.tar.tmp99").exists() and (out / ".work").is_dir()
    (out / "validation-000099.tar").unlink()
    run_build(IVG, demo_sources, out, overwrite=True, progress=False)
    assert tree_bytes(out) == reference.tree


@pytest.mark.slow
def test_an_overwrite_stopped_half_way_never_looks_finished(
    demo_sources: Path, reference: Reference, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = finished_copy(reference, tmp_path / "out", keep_work=True)
    real_remove = outdir_module._remove
    removed: list[Path] = []

    def remove_then_die(path: Path) -> None:
        if len(removed) == 2:
            raise KeyboardInterrupt("killed")
        removed.append(path)
        real_remove(path)

    monkeypatch.setattr(outdir_module, "_remove", remove_then_die)
    with pytest.raises(KeyboardInterrupt):
        run_build(IVG, demo_sources, out, overwrite=True, progress=False)
    monkeypatch.setattr(outdir_module, "_remove", real_remove)
    assert not (out / "manifest.json").exists()  # no reuse of a half-deleted build
    assert (out / ".manifest.json.deleting").exists()
    # A plain rerun finishes the deletion the user asked for, then builds.
    assert not run_build(IVG, demo_sources, out, progress=False).skipped
    assert tree_bytes(out) == reference.tree


@pytest.mark.slow
def test_a_work_dir_abandoned_before_its_config_is_ours(
    demo_sources: Path, reference: Reference, tmp_path: Path
) -> None:
    """Killed between creating .work and writing .work/config.json."""
    out = tmp_path / "out"
    (out / ".work").mkdir(parents=True)
    (out / ".work" / ".config.json.tmp55").write_text("{")
    run_build(IVG, demo_sources, out, progress=False)
    assert tree_bytes(out) == reference.tree


@pytest.mark.parametrize("overwrite", [False, True])
def test_a_folder_that_is_not_ours_is_refused(
    demo_sources: Path, tmp_path: Path, overwrite: bool
) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "train-000000.tar").write_bytes(b"mine")  # a shard's name, but no manifest
    (out / "notes.txt").write_text("mine")
    with pytest.raises(BuildError, match="not a tio-data output"):
        run_build(IVG, demo_sources, out, overwrite=overwrite, progress=False)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "train-000000.tar"]


@pytest.mark.slow
def test_resuming_refuses_foreign_entries(
    demo_sources: Path, reference: Reference, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "out"
    interrupted_build(demo_sources, out, monkeypatch)
    (out / "notes.txt").write_text("mine")
    with pytest.raises(BuildError, match=r"did not write: notes\.txt; an output folder must hold"):
        run_build(IVG, demo_sources, out, progress=False)
    (out / "notes.txt").unlink()
    run_build(IVG, demo_sources, out, progress=False)
    assert tree_bytes(out) == reference.tree


# ---------------------------------------------------------------- the lock


def test_a_held_lock_refuses_a_second_build(demo_sources: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    with OutputLock(out) as lock:
        with pytest.raises(BuildError, match=rf"is being built by pid {os.getpid()} on "):
            run_build(IVG, demo_sources, out, progress=False)
        assert json.loads(lock.path.read_text())["pid"] == os.getpid()
        assert sorted(p.name for p in out.iterdir()) == [".tio-data.lock"]
    assert not any(out.iterdir())  # released: the lock file is gone


_HOLD_LOCK = """
import sys, time
from pathlib import Path
from tio_data.pipeline.outdir import OutputLock, output_error
OutputLock(Path(sys.argv[1])).acquire()
print("locked", flush=True)
time.sleep(120)
"""


@pytest.mark.slow
def test_a_lock_held_by_another_process_then_left_stale_by_its_death(
    demo_sources: Path, reference: Reference, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    out.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD_LOCK, str(out)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "locked\n"
        line = one_error_line(cli_build(demo_sources, out))
        assert f"is being built by pid {holder.pid} on " in line and ".tio-data.lock" in line
    finally:
        holder.kill()
        holder.wait()
    # Killed: its lock file stays, naming a dead pid, but nobody holds the flock.
    assert json.loads((out / ".tio-data.lock").read_text())["pid"] == holder.pid
    result = cli_build(demo_sources, out)
    assert result.exit_code == 0, result.output
    assert "lock" not in result.stderr.lower()  # taken over without a word
    assert tree_bytes(out) == reference.tree


@pytest.mark.slow
def test_a_stale_lock_file_of_a_dead_pid_is_taken_over(
    demo_sources: Path, reference: Reference, tmp_path: Path
) -> None:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()  # reaped: its pid is dead
    out = tmp_path / "out"
    out.mkdir()
    (out / ".tio-data.lock").write_text(json.dumps({"host": "elsewhere", "pid": child.pid}))
    assert not run_build(IVG, demo_sources, out, progress=False).skipped
    assert tree_bytes(out) == reference.tree


def test_the_lock_survives_a_holder_unlinking_it_under_us(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The unlink race: between our open and our flock, the previous holder finishes and
    deletes the file; we must not keep a lock on the deleted inode."""
    import fcntl

    real_flock = fcntl.flock
    calls: list[int] = []
    lock = OutputLock(tmp_path)

    def racing_flock(fd: int, operation: int) -> None:
        if not calls:
            lock.path.unlink()
        calls.append(fd)
        real_flock(fd, operation)

    monkeypatch.setattr(outdir_module.fcntl, "flock", racing_flock)
    with lock:
        assert len(calls) == 2  # retried on a fresh file
        assert lock._fd is not None
        assert os.stat(lock.path).st_ino == os.fstat(lock._fd).st_ino
    assert not lock.path.exists()


def test_a_lock_caught_between_its_flock_and_its_pid_write_names_the_pid(
    tmp_path: Path,
) -> None:
    """The holder writes its pid just after its flock; a second build that finds the
    flock taken in that instant waits for the pid instead of saying "another process"."""
    import fcntl
    import threading

    path = OutputLock(tmp_path).path
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)  # held, file still empty
    writer = threading.Timer(
        0.2, lambda: os.pwrite(fd, json.dumps({"host": "h", "pid": 4242}).encode(), 0)
    )
    writer.start()
    try:
        with pytest.raises(BuildError, match="is being built by pid 4242 on h;"):
            OutputLock(tmp_path).acquire()
    finally:
        writer.join()
        os.close(fd)


def test_a_holder_that_never_writes_its_pid_is_reported_after_a_bounded_wait(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import fcntl

    monkeypatch.setattr(outdir_module, "HOLDER_WRITE_WAIT_S", 0.1)
    path = OutputLock(tmp_path).path
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        with pytest.raises(BuildError, match="is being built by another process"):
            OutputLock(tmp_path).acquire()
    finally:
        os.close(fd)


def test_a_file_that_is_not_our_lock_is_left_alone(demo_sources: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / ".tio-data.lock").write_text("my notes")
    with pytest.raises(BuildError, match="not a tio-data lock file"):
        run_build(IVG, demo_sources, out, progress=False)
    assert (out / ".tio-data.lock").read_text() == "my notes"


@pytest.mark.slow
def test_two_builds_at_once_into_one_folder(
    demo_sources: Path, reference: Reference, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    procs = [
        subprocess.Popen(
            cli_command(demo_sources, out),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    results = [(p.wait(timeout=300), *p.communicate()) for p in procs]
    for code, _, stderr in results:
        assert code in (0, 2) and "Traceback" not in stderr, stderr
        if code == 2:
            assert "is being built by pid" in stderr, stderr
    assert any(code == 0 for code, _, _ in results)
    assert validate_build(out).ok
    assert tree_bytes(out) == reference.tree


# ---------------------------------------------------------------- the final cleanup


def test_a_cleanup_stopped_half_way_is_finished_by_a_rerun(
    demo_sources: Path, reference: Reference, tmp_path: Path
) -> None:
    """The manifest is written, then .work is removed: stopped in the middle, a rerun
    recognizes the finished build and only finishes the cleanup."""
    out = finished_copy(reference, tmp_path / "out", keep_work=True)
    (out / ".work" / "config.json").unlink()
    for p in (out / ".work" / "scan").rglob("*.arrow"):
        p.unlink()
    trash = out / ".work.trash-4242" / "plan"
    trash.mkdir(parents=True)
    (trash / "plan.json").write_text("{}")
    result = run_build(IVG, demo_sources, out, progress=False)
    assert result.skipped
    assert tree_bytes(out) == reference.tree


_KILLED_IN_CLEANUP = """
import os, shutil, sys, time
from pathlib import Path

real_unlink = os.unlink
removed = 0


def unlink(path, *args, **kwargs):
    global removed
    real_unlink(path, *args, **kwargs)
    if kwargs.get("dir_fd") is not None:  # shutil.rmtree (the fd-based one) at work
        removed += 1
        if removed == 10:
            Path(sys.argv[1]).touch()
            time.sleep(120)


os.unlink = unlink
from tio_data.cli import app

app(sys.argv[2:])
"""


@pytest.mark.slow
def test_sigkill_during_the_final_cleanup_then_rerun(
    demo_sources: Path, reference: Reference, tmp_path: Path
) -> None:
    """A real kill -9 while ``.work`` is being deleted (paused there, so it is hit)."""
    out, marker = tmp_path / "out", tmp_path / "in-cleanup"
    cmd = cli_command(demo_sources, out)
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILLED_IN_CLEANUP, str(marker), *cmd[3:]],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 120
    while not marker.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert marker.exists(), "the build did not reach its cleanup"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert (out / "manifest.json").exists() and not (out / ".work").exists()
    trash = out / f".work.trash-{proc.pid}"
    assert trash.is_dir() and any(trash.rglob("*"))
    assert (out / ".tio-data.lock").exists()  # stale now
    assert run_build(IVG, demo_sources, out, progress=False).skipped
    assert tree_bytes(out) == reference.tree
    assert validate_build(out).ok


# ---------------------------------------------------------------- --out problems


def test_out_is_a_file(demo_sources: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.write_text("mine")
    assert "is a file, not a folder" in one_error_line(cli_build(demo_sources, out))
    assert out.read_text() == "mine"


def test_out_is_under_a_file(demo_sources: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("mine")
    line = one_error_line(cli_build(demo_sources, blocker / "out"))
    assert "cannot create the output folder" in line and "is a file" in line
    assert blocker.read_text() == "mine"


@dataclass(frozen=True)
class Tmpfs:
    path: Path

    def remount(self, options: str) -> None:
        subprocess.run(["mount", "-o", f"remount,{options}", str(self.path)], check=True)


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Callable[[str], Tmpfs]]:
    """``tmpfs("size=1m")`` mounts a small real filesystem in tmp_path (unmounted after)."""
    mounted: list[Path] = []

    def mount(options: str) -> Tmpfs:
        if os.geteuid() != 0 or shutil.which("mount") is None:
            pytest.skip("mounting a tmpfs needs root and mount(8)")
        path = tmp_path / f"fs{len(mounted)}"
        path.mkdir()
        proc = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
            capture_output=True,
            text=True,
        )
        if proc.returncode != 0:
            pytest.skip(f"mounting a tmpfs is not permitted here: {proc.stderr.strip()}")
        mounted.append(path)
        return Tmpfs(path)

    yield mount
    for path in reversed(mounted):
        if subprocess.run(["umount", str(path)], check=False).returncode != 0:
            subprocess.run(["umount", "-l", str(path)], check=False)  # busy: detach it


def test_out_on_a_read_only_filesystem(demo_sources: Path, tmpfs: Callable[[str], Tmpfs]) -> None:
    fs = tmpfs("size=1m,ro")
    line = one_error_line(cli_build(demo_sources, fs.path / "out"))
    assert "cannot create the output folder" in line and "Read-only file system" in line
    line = one_error_line(cli_build(demo_sources, fs.path))  # exists, cannot hold a lock
    assert f"cannot write the output folder {fs.path}: Read-only file system" in line


def _round_up(n: int, unit: int = 64 << 10) -> int:
    return -(-n // unit) * unit


def _full_disk_size(reference: Reference, stage: str) -> int:
    """A tmpfs size that lets the build start and fail in ``stage``."""
    scan = reference.size(".work/scan/**/*")
    if stage == "scan":
        return _round_up(scan // 2)
    work = reference.size(".work/**/*")
    first = reference.size("test-000000.*")  # the first shard written
    size = _round_up(work + first + (256 << 10))
    assert size < work + first + reference.size("train-000000.*")
    return size


def _failing_command(cmd: list[str], timeout: float = 120) -> str:
    """Run a command that must fail with one ``error:`` line (exit 2); returns the line.

    In its own process group with a timeout, so that a hung build (e.g. a process pool
    that deadlocks after a worker's error) fails this test instead of hanging the suite."""
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail(f"the build hung for {timeout:.0f} s instead of failing: {' '.join(cmd)}")
    assert proc.returncode == 2, (stdout, stderr)
    assert "Traceback" not in stderr, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), stderr
    return lines[0]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("stage", "workers"), [("scan", 1), ("write", 1), ("scan", 2), ("write", 2)]
)
def test_a_full_disk_is_one_error_and_a_rerun_resumes(
    demo_sources: Path,
    reference: Reference,
    tmpfs: Callable[[str], Tmpfs],
    stage: str,
    workers: int,
) -> None:
    fs = tmpfs(f"size={_full_disk_size(reference, stage)}")
    out = fs.path / "out"
    line = _failing_command(cli_command(demo_sources, out, "--workers", str(workers)))
    assert f"cannot write the output folder {out}: No space left on device" in line
    assert "free space and rerun to resume" in line
    assert (out / ".work" / "plan" / "plan.json").exists() == (stage == "write")
    assert not (out / "manifest.json").exists()
    for tar in out.glob("*.tar"):  # under its final name only when complete
        assert tar.read_bytes() == reference.tree[tar.name]
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]  # temporaries removed
    assert not (out / ".tio-data.lock").exists()
    fs.remount("size=64m")
    result = cli_build(demo_sources, out, "--workers", str(workers))
    assert result.exit_code == 0, result.output
    assert validate_build(out).ok
    assert tree_bytes(out) == reference.tree


def test_only_errors_writing_out_become_build_errors(tmp_path: Path) -> None:
    """Reading the sources and bugs keep their own errors (and tracebacks)."""
    out = tmp_path / "out"
    inside, outside = str(out / ".work" / "x.arrow"), str(tmp_path / "sources" / "a.jsonl")
    read_only = output_error(OSError(errno.EROFS, "Read-only file system", inside), out)
    assert read_only is not None and f"({inside})" in str(read_only)
    arrow = OSError(errno.EACCES, f"Failed to open local file '{inside}'. Detail: [errno 13]")
    assert output_error(arrow, out) is not None
    assert output_error(OSError(errno.EACCES, "Permission denied", outside), out) is None
    assert output_error(FileNotFoundError(errno.ENOENT, "gone", inside), out) is None  # a bug
    assert output_error(OSError(errno.EDQUOT, "Disk quota exceeded"), out) is not None
    # A write without a name is blamed on OUT only when OUT's filesystem is full.
    out.mkdir()
    st = os.statvfs(out)
    if st.f_bavail * st.f_frsize > 1 << 30:
        assert output_error(OSError(errno.ENOSPC, "No space left on device"), out) is None
