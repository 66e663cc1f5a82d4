"""Whether a file ends as its format ends, from its first and last bytes: a cut download
is seen without reading the file (a gzip file, whose end looks like any other bytes, is
decompressed)."""

from __future__ import annotations

import gzip
import os
import zlib
from pathlib import Path

GZIP_CHECK_MAX_BYTES = 256 << 20
"""A gzip file up to this size is decompressed whole by default (CRC checked); bigger ones
only with ``deep``: a cut gzip file's last bytes look like any others."""
_ARROW_EOS = b"\xff\xff\xff\xff\x00\x00\x00\x00"  # an Arrow IPC stream's end marker


def _tail(path: Path, n: int = 65_536) -> bytes:
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        fh.seek(max(0, size - n))
        return fh.read()


def _head(path: Path, n: int = 8) -> bytes:
    with open(path, "rb") as fh:
        return fh.read(n)


def _gzip_problem(path: Path) -> str | None:
    try:
        with gzip.open(path, "rb") as fh:
            while fh.read(1 << 20):
                pass
    except (OSError, EOFError, zlib.error) as exc:
        return f"the gzip stream cannot be read to its end ({type(exc).__name__}: {exc})"
    return None


def format_problem(path: Path, *, deep: bool) -> str | None:
    """Why a file does not end as its format ends (cut short, not that format), or None.
    Reads its first bytes and its tail; a gzip file is decompressed (up to
    :data:`GZIP_CHECK_MAX_BYTES`, any size with ``deep``)."""
    name = path.name
    size = path.stat().st_size
    if size == 0:
        return "the file is empty"
    head = _head(path)
    if name.endswith(".gz"):
        if head[:2] != b"\x1f\x8b":
            return "not gzip data (no gzip magic)"
        if deep or size <= GZIP_CHECK_MAX_BYTES:
            return _gzip_problem(path)
        return None
    tail = _tail(path)
    if name.endswith(".parquet"):
        if head[:4] != b"PAR1" or tail[-4:] != b"PAR1":
            return "not a whole parquet file (no PAR1 at its start and end): cut short?"
    elif name.endswith(".json"):
        last = tail.rstrip()[-1:]
        if last not in (b"}", b"]"):
            return "the JSON document does not end with } or ]: cut short?"
    elif name.endswith(".p") or name.endswith(".pkl"):
        if head[:1] != b"\x80" or tail[-1:] != b".":
            return "not a whole pickle (it must start with a protocol byte and end with '.')"
    elif name.endswith(".zip"):
        if b"PK\x05\x06" not in tail:
            return "the zip has no end-of-archive record: cut short?"
    elif name.endswith((".csv", ".jsonl")):
        if not tail.endswith(b"\n"):
            return "the last line has no line end: cut short?"
    elif name.endswith(".arrow") and tail[-8:] != _ARROW_EOS and tail[-6:] != b"ARROW1":
        return "the Arrow stream has no end marker: cut short?"
    return None
