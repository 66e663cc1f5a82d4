"""The real CLI in a subprocess, as the hostile-input tests run it.

Every run checks what the build promises whatever its input: no traceback, and an exit 2 is
exactly one ``error:`` line, and gives the peak RSS of that run's processes (``wait4`` on the
child: the largest of it and the workers it waited for; ``RUSAGE_CHILDREN`` would be the
largest child of the whole test session). :func:`trimmed_recipe` is ``full.yaml`` with only
the sources a case needs.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FULL = REPO / "recipes" / "full.yaml"
CLI = [sys.executable, "-m", "tio_data.cli"]
TIMEOUT = 180  # seconds: a hang fails the test instead of blocking the suite
MAX_RSS_MIB = 1024  # issue 12: every hostile case under 1 GB

# The recipe sources of full.yaml, in its order.
FULL_SOURCES = (
    "invig",
    "guesswhat",
    "visdial",
    "refcoco",
    "refcocog",
    "refcocoplus",
    "cc_sbu_align",
    "llava_instruct_150k",
    "llava_conversation_58k",
    "llava_complex_reasoning_77k",
    "llava_detail_23k",
    "openimages",
)
# The sources of full.yaml's validation and test splits.
EVALUATION_SPLIT_SOURCES = frozenset({"invig", "guesswhat"})


def trimmed_recipe(
    tmp: Path,
    keep: str | Iterable[str],
    extra: str = "",
    *,
    name: str = "trimmed",
    round_total_to: int | None = 1,
) -> Path:
    """``full.yaml`` with only ``keep``, every record drawn (``round_total_to``; None keeps
    full's 512), plus ``extra`` (YAML); full's validation and test splits are removed when
    none of their sources is kept (unless ``extra`` says what to remove)."""
    kept = {keep} if isinstance(keep, str) else set(keep)
    removed = ", ".join(s for s in FULL_SOURCES if s not in kept)
    text = f"version: 1\nextends: {FULL}\nname: {name}\nremove_sources: [{removed}]\n"
    if not kept & EVALUATION_SPLIT_SOURCES and "remove_splits" not in extra:
        text += "remove_splits: [validation, test]\n"
    if round_total_to is not None:
        text += f"splits:\n  train: {{round_total_to: {round_total_to}}}\n"
    path = tmp / f"{name}.yaml"
    path.write_text(text + extra)
    return path


@dataclass
class Run:
    proc: subprocess.CompletedProcess[str]
    max_rss_mib: float  # peak RSS of this run's largest process, MiB

    @property
    def error_lines(self) -> list[str]:
        return [line for line in self.proc.stderr.splitlines() if line.startswith("error:")]


def run(*args: str, timeout: float = TIMEOUT, env: dict[str, str] | None = None) -> Run:
    """``tio-data ARGS``: exit 0, 1 or 2, never a traceback; exit 2 is one ``error:`` line."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        _reset_peak_rss()
        peak = tempfile.NamedTemporaryFile(prefix="rss-", delete=False)  # noqa: SIM115
        peak.close()
        child = subprocess.Popen(
            [sys.executable, "-c", _MEASURED, peak.name, *args],
            stdout=out, stderr=err, cwd=REPO, env=env,
        )  # fmt: skip
        try:
            _, status, usage = _wait4(child.pid, timeout)
        except subprocess.TimeoutExpired:
            child.kill()
            os.wait4(child.pid, 0)
            raise
        child.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read().decode(errors="replace"), err.read().decode(errors="replace")
    proc = subprocess.CompletedProcess(child.args, child.returncode, stdout, stderr)
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert proc.returncode in (0, 1, 2), (proc.returncode, proc.stderr[-3000:])
    if proc.returncode == 2:
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr[-3000:]
    own = Path(peak.name).read_text()
    Path(peak.name).unlink()
    return Run(proc, (int(own) if own else usage.ru_maxrss) / 1024)


# ``python -m tio_data.cli ARGS`` that writes its own peak RSS (KiB) to a file at exit: the
# largest of its own memory's high-water mark (VmHWM: of this process since its exec) and
# of the workers it waited for. wait4's ru_maxrss would also hold the test process's RSS at
# the spawn (the vfork child execs from its memory), over 1 GiB late in a full session.
_MEASURED = """
import atexit, resource, runpy, sys
out = sys.argv.pop(1)
def _peak():
    hwm = next(int(x.split()[1]) for x in open("/proc/self/status") if x.startswith("VmHWM"))
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    with open(out, "w") as fh:
        fh.write(str(max(hwm, kids)))
atexit.register(_peak)
runpy.run_module("tio_data.cli", run_name="__main__", alter_sys=True)
"""


def _reset_peak_rss() -> None:
    """Lower this process's RSS high-water mark to its current RSS (Linux ``clear_refs``
    5). A child starts from it: Popen's vfork child execs from this process's memory, and
    the kernel carries that memory's peak into the child's ``ru_maxrss``, so without this
    every run after a test that once took 1.4 GB in the session reports 1.4 GB."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass  # not Linux, or not allowed: the measure is an upper bound


def _wait4(pid: int, timeout: float) -> tuple[int, int, resource.struct_rusage]:
    """``os.wait4`` with a deadline (polling: wait4 has no timeout of its own)."""
    deadline = time.monotonic() + timeout
    while True:
        reaped, status, usage = os.wait4(pid, os.WNOHANG)
        if reaped:
            return reaped, status, usage
        if time.monotonic() > deadline:
            raise subprocess.TimeoutExpired([str(pid)], timeout)
        time.sleep(0.02)


def run_cli(
    *args: str, timeout: float = TIMEOUT, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """:func:`run`'s process, for tests that need no memory figure."""
    return run(*args, timeout=timeout, env=env).proc


def cli_build(
    recipe: Path,
    sources: Path,
    out: Path | str,
    *flags: str,
    workers: int | None = 1,
    timeout: float = TIMEOUT,
    env: dict[str, str] | None = None,
) -> Run:
    """``tio-data build`` of ``recipe`` (exit 0 or 2), with the peak RSS of its processes."""
    worker_flags = ("--workers", str(workers)) if workers is not None else ()
    result = run(
        "build",
        "--recipe",
        str(recipe),
        "--sources",
        str(sources),
        "--out",
        str(out),
        "--no-progress",
        *worker_flags,
        *flags,
        timeout=timeout,
        env=env,
    )
    assert result.proc.returncode in (0, 2), (result.proc.returncode, result.proc.stderr[-3000:])
    return result
