"""Progress output (issue 15, item 5): a bar on a terminal; in a log, plain lines (one per
stage end, at most one per interval while a stage runs), never a carriage return."""

from __future__ import annotations

import io
import subprocess
import sys
import time
from pathlib import Path

import pytest
from tqdm import tqdm

from tio_data.io.progress import LOG_INTERVAL_S, LineProgress, progress_bar

REPO = Path(__file__).resolve().parents[1]
CLI = (sys.executable, "-m", "tio_data.cli")


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_log_gets_lines_and_a_terminal_the_bar() -> None:
    log = progress_bar(total=3, desc="x", unit="task", stream=io.StringIO())
    assert isinstance(log, LineProgress)
    bar = progress_bar(total=3, desc="x", unit="task", stream=_Terminal())
    assert isinstance(bar, tqdm)
    bar.close()
    off = progress_bar(total=3, desc="x", unit="task", enabled=False, stream=io.StringIO())
    assert isinstance(off, tqdm) and off.disable


def test_a_stage_writes_one_line_at_its_end_within_the_interval() -> None:
    log = io.StringIO()
    with LineProgress(total=500, desc="scan", unit="task", stream=log, interval=3600) as bar:
        for _ in range(500):
            bar.set_postfix_str("12 records, 3 records/s")
            bar.update(1)
    lines = log.getvalue().splitlines()
    assert len(lines) == 1 and "\r" not in log.getvalue()
    assert lines[0].startswith("scan: 500/500 task, 12 records, 3 records/s, ")


def test_a_long_stage_writes_a_line_per_interval() -> None:
    log = io.StringIO()
    bar = LineProgress(total=4, desc="write", unit="task", stream=log, interval=0.0)
    for _ in range(3):
        bar.update(1)
    bar.close()  # stopped before the end (an error): its count is still written once
    bar.close()
    assert [line.split(",")[0] for line in log.getvalue().splitlines()] == [
        "write: 1/4 task",
        "write: 2/4 task",
        "write: 3/4 task",
    ]


@pytest.mark.slow
def test_a_piped_plan_writes_no_carriage_return(demo_sources: Path) -> None:
    """``tio-data plan`` with stderr to a pipe: no ``\\r``, and the progress lines bounded
    by the stages (one each) and the run's length (one per interval while one runs)."""
    start = time.monotonic()
    proc = subprocess.run(
        [*CLI, "plan", "--recipe", "recipes/full.yaml", "--sources", str(demo_sources)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    elapsed = time.monotonic() - start
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "\r" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    stages = [line for line in lines if line.startswith("scan: ")]
    assert stages and stages[-1].startswith("scan: 28/28 task")
    assert len(lines) <= 2 * (1 + elapsed / LOG_INTERVAL_S), lines
