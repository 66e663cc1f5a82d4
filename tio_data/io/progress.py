"""Progress on stderr, as a terminal shows it or as a log keeps it.

Why two forms: tqdm redraws its bar with carriage returns, which a terminal overwrites but a
log file (a ``plan`` piped to a file, a cluster job's stderr) keeps, hundreds of updates on
one ever longer line. So on a terminal the bar is tqdm's; anywhere else a stage writes
plain lines: one at most every :data:`LOG_INTERVAL_S` seconds while it runs, and one when it
ends (``desc: 12/12 task, 4518 records, 900 records/s, 5.0 s``), never a ``\\r``.
"""

from __future__ import annotations

import sys
import time
from types import TracebackType
from typing import IO, Protocol

from tqdm import tqdm

LOG_INTERVAL_S = 10.0  # at most one line per stage this often while it runs (logs)


class ProgressBar(Protocol):
    """What the stages use of a progress display (tqdm's names)."""

    def update(self, n: int = 1) -> object: ...
    def set_postfix_str(self, s: str = "", refresh: bool = True) -> object: ...
    def close(self) -> object: ...
    def __enter__(self) -> ProgressBar: ...
    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> object: ...


class LineProgress:
    """Progress as log lines (see the module docstring)."""

    def __init__(
        self,
        *,
        total: int,
        desc: str,
        unit: str,
        stream: IO[str],
        interval: float = LOG_INTERVAL_S,
    ) -> None:
        self.total, self.desc, self.unit = total, desc, unit
        self.stream, self.interval = stream, interval
        self.n = 0
        self.postfix = ""
        self.start = self.last = time.monotonic()
        self.shown = -1  # the count of the last line written
        self.closed = False

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if self.n >= self.total or now - self.last >= self.interval:
            self._line(now)

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self.postfix = s

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            if self.shown != self.n:
                self._line(time.monotonic())

    def _line(self, now: float) -> None:
        parts = [f"{self.desc}: {self.n}/{self.total} {self.unit}"]
        if self.postfix:
            parts.append(self.postfix)
        parts.append(f"{now - self.start:.1f} s")
        self.stream.write(", ".join(parts) + "\n")
        self.stream.flush()
        self.shown, self.last = self.n, now

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def progress_bar(
    *, total: int, desc: str, unit: str, enabled: bool = True, stream: IO[str] | None = None
) -> ProgressBar:
    """tqdm's bar on a terminal, :class:`LineProgress` elsewhere, nothing when disabled."""
    out = sys.stderr if stream is None else stream
    if not enabled:
        return tqdm(total=total, desc=desc, unit=unit, disable=True)
    isatty = getattr(out, "isatty", None)
    if isatty is not None and isatty():
        return tqdm(total=total, desc=desc, unit=unit, file=out, leave=True)
    return LineProgress(total=total, desc=desc, unit=unit, stream=out)
