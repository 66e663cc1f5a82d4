"""Streaming readers for source files (JSON lines, gzip, parquet), with positions, that
never raise on bad input: each yields a parsed item or a :class:`BadItem` saying what
went wrong where, for the adapter to turn into a reject. Memory stays bounded by one line
or one batch, never by the file's size: only regular files are read, a record over the
limit is ``record_too_large`` and skipped unparsed, and a gzip member that fails its
check retracts the lines already yielded from it (:class:`Retraction`).
"""

from __future__ import annotations

import json
import os
import stat
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from tio_data.io.safe_io import NotRegularFileError, open_regular, regular_file_problem

__all__ = [
    "DEFAULT_MAX_RECORD_BYTES",
    "GZIP_MAGIC",
    "UTF8_BOM",
    "BadItem",
    "BadLine",
    "JsonLine",
    "LineBlock",
    "ParquetRow",
    "Retraction",
    "iter_json_lines",
    "iter_line_blocks",
    "iter_parquet_rows",
    "json_lines_size_hint",
    "parquet_columns",
    "parquet_file",
    "strip_utf8_bom",
]

GZIP_MAGIC = b"\x1f\x8b"
UTF8_BOM = b"\xef\xbb\xbf"
DEFAULT_MAX_RECORD_BYTES = 16 << 20  # the recipe's limits.max_record_bytes default
_READ_CHUNK = 1 << 20  # bytes read from the file at a time
_OUT_CHUNK = 1 << 20  # decompressed bytes produced at a time (bounds a gzip bomb's cost)


@dataclass(frozen=True)
class BadItem:
    """An unreadable line/row (or the unreadable rest of a file)."""

    reason: str
    detail: str
    line: int | None = None
    row: int | None = None


@dataclass(frozen=True)
class JsonLine:
    line: int  # 1-based
    value: Any


@dataclass(frozen=True)
class Retraction:
    """Lines first_line..last_line (1-based, inclusive) were already yielded but belong to a
    gzip member that failed its integrity check: the consumer must turn every record it took
    from them into a reject (file_unreadable), never use it."""

    first_line: int
    last_line: int
    reason: str  # "file_unreadable"
    detail: str


@dataclass(frozen=True)
class ParquetRow:
    row: int  # 0-based, within the file
    value: dict[str, Any]


# --------------------------------------------------------------------------- opening


def _open_failure(path: Path, exc: OSError) -> str:
    """The detail of a file that cannot be opened (no absolute path: rejects show the file)."""
    if isinstance(exc, NotRegularFileError):
        return f"not a regular file ({exc.what})"
    # os.open of a socket fails (ENXIO) before open_regular can fstat it: name what it is
    try:
        mode: int | None = os.stat(path).st_mode
    except OSError:
        mode = None
    if mode is not None and not stat.S_ISREG(mode):
        return f"not a regular file ({regular_file_problem(path)})"
    return f"the file cannot be opened ({type(exc).__name__}: {exc.strerror or exc})"


# --------------------------------------------------------------------------- byte chunks


@dataclass(slots=True)
class _MemberStart:
    """The decompressed bytes that follow belong to a new gzip member."""


@dataclass(slots=True)
class _Failure:
    """Nothing more can be read; ``detail`` says why."""

    detail: str


_Chunk = bytes | _MemberStart | _Failure

_ZLIB_MEANING = {
    "incorrect data check": "fails its CRC32 check",
    "incorrect length check": "fails its length (ISIZE) check",
    "incorrect header check": "does not start with a gzip header",
}


def _zlib_failure(member: int, exc: zlib.error) -> _Failure:
    message = str(exc)
    what = next((v for k, v in _ZLIB_MEANING.items() if k in message), "is corrupt")
    return _Failure(f"gzip member {member} {what}: zlib.error: {message}")


def _plain_chunks(fh: BinaryIO, first: bytes) -> Iterator[_Chunk]:
    chunk = first
    while chunk:
        yield chunk
        chunk = fh.read(_READ_CHUNK)


def _skip_padding(fh: BinaryIO, pending: bytes) -> bytes:
    """The bytes after NUL padding between members (gzip tools allow it), b"" at the end."""
    while True:
        pending = pending.lstrip(b"\x00")
        if pending:
            return pending
        pending = fh.read(_READ_CHUNK)
        if not pending:
            return b""


def _gzip_chunks(fh: BinaryIO, first: bytes) -> Iterator[_Chunk]:
    """Decompressed bytes, member by member, each member announced by :class:`_MemberStart`.

    One ``zlib.decompressobj`` per member: zlib checks the member's CRC32 and ISIZE when
    it reaches the trailer and raises ``zlib.error`` on a mismatch (Python's ``gzip``
    module also checks them, but only after handing out the member's data, with no way
    to tell which lines it came from). ``max_length`` bounds each output chunk, so a
    decompression bomb costs one chunk of memory at a time.

    When ``decompress`` raises, zlib drops the output of that call: the data of the read
    that reached a bad trailer never comes out (for a member smaller than one read, none
    of its data does); the data of earlier reads has come out and the caller retracts it.
    """
    pending = first
    member = 0
    while pending := _skip_padding(fh, pending):
        member += 1
        yield _MemberStart()
        d = zlib.decompressobj(wbits=16 + zlib.MAX_WBITS)
        while not d.eof:
            try:
                out = d.decompress(pending, _OUT_CHUNK)
            except zlib.error as exc:  # bad header, invalid deflate data, CRC or ISIZE
                yield _zlib_failure(member, exc)
                return
            pending = d.unconsumed_tail
            if out:
                yield out  # there may be more output even with no input left: loop again
            elif not d.eof and not pending:
                pending = fh.read(_READ_CHUNK)
                if not pending:
                    yield _Failure(
                        f"gzip member {member} is truncated: "
                        "EOFError: the file ends inside the member"
                    )
                    return
        pending = d.unused_data


def _chunks(fh: BinaryIO) -> Iterator[_Chunk]:
    """The file's bytes, decompressed if it is gzip (told by its first bytes, not its name)."""
    try:
        first = fh.read(max(_READ_CHUNK, len(GZIP_MAGIC)))
        if first.startswith(GZIP_MAGIC):
            yield from _gzip_chunks(fh, first)
        else:
            yield from _plain_chunks(fh, first)
    except OSError as exc:  # an I/O error while reading: the rest is unreadable
        yield _Failure(f"{type(exc).__name__}: {exc.strerror or exc}")


# --------------------------------------------------------------------------- lines


@dataclass(slots=True)  # not frozen: a frozen dataclass is slower to create, once a line
class _Line:
    no: int
    start: int  # byte offset of the line's first byte in the (decompressed) stream
    data: bytes | bytearray  # without its b"\n"


@dataclass(slots=True)
class _TooLarge:
    no: int
    start: int
    limit: int


@dataclass(slots=True)
class _MemberAt:
    """A gzip member starts in line ``no`` (the line then in progress)."""

    no: int


@dataclass(slots=True)
class _FailedAt:
    no: int  # the first line not (completely) read
    start: int  # its byte offset
    detail: str


_LineEvent = _Line | _TooLarge | _MemberAt | _FailedAt


def _split_lines(chunks: Iterator[_Chunk], limit: int) -> Iterator[_LineEvent]:
    """Lines numbered from 1, holding at most ``limit`` bytes of a line.

    A line whose bytes (without the newline) exceed ``limit`` is dropped as soon as that
    is known and its remaining bytes are discarded up to its newline; it comes out as
    :class:`_TooLarge` when it ends. A line cut by a failure is not yielded: the failure
    is at its number.
    """
    no = 1  # the line in progress
    start = 0  # its byte offset
    base = 0  # the byte offset of the current chunk
    buf = bytearray()
    over = False  # the line in progress is too large: its bytes are being discarded
    for chunk in chunks:
        if isinstance(chunk, _MemberStart):
            yield _MemberAt(no)
            continue
        if isinstance(chunk, _Failure):
            yield _FailedAt(no, start, chunk.detail)
            return
        pos = 0
        while True:
            nl = chunk.find(b"\n", pos)
            end = len(chunk) if nl < 0 else nl
            if not over and len(buf) + end - pos > limit:
                over, buf = True, bytearray()
            if nl < 0:
                if not over:
                    buf += chunk[pos:]
                break
            if over:
                yield _TooLarge(no, start, limit)
            elif buf:
                buf += chunk[pos:nl]
                yield _Line(no, start, buf)
            else:
                yield _Line(no, start, chunk[pos:nl])
            no, pos, buf, over = no + 1, nl + 1, bytearray(), False
            start = base + pos
        base += len(chunk)
    if over:
        yield _TooLarge(no, start, limit)
    elif buf:
        yield _Line(no, start, buf)


def _parse_line(no: int, data: bytes | bytearray) -> JsonLine | BadItem | None:
    """One line as JSON; None for a blank line."""
    if not data.strip():
        return None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:  # the detail must not carry the file's bytes
        return BadItem("utf8_invalid", f"not UTF-8 at byte offset {exc.start} of the line", line=no)
    try:
        value = json.loads(text)
    except RecursionError:  # nesting deeper than the interpreter's recursion limit
        return BadItem("json_malformed", "not JSON: nested too deeply to parse", line=no)
    except ValueError as exc:  # JSONDecodeError (a position only), or an int over 4300 digits
        return BadItem("json_malformed", f"not JSON: {exc}", line=no)
    return JsonLine(no, value)


def _json_items(
    events: Iterator[_LineEvent], owns: Callable[[int], bool]
) -> Iterator[JsonLine | BadItem | Retraction]:
    """Parse the lines ``owns`` their start offset, and retract a failed gzip member's
    lines that were already yielded."""
    member_first: int | None = None  # first line of the current gzip member (None: plain)
    taken = False  # a JsonLine of the current member was yielded
    last_done = 0  # the last line completely read
    for ev in events:
        if isinstance(ev, _MemberAt):
            member_first, taken = ev.no, False
            continue
        if not owns(ev.start):
            if not isinstance(ev, _FailedAt):
                last_done = ev.no
                continue
            # another reader reports the failure; this one retracts what it took
            if taken and member_first is not None:
                yield Retraction(member_first, last_done, "file_unreadable", ev.detail)
            return
        if isinstance(ev, _Line):
            last_done = ev.no
            item = _parse_line(ev.no, ev.data)
            if item is not None:
                taken = taken or (member_first is not None and isinstance(item, JsonLine))
                yield item
        elif isinstance(ev, _TooLarge):
            last_done = ev.no
            detail = f"the line is larger than the limit ({ev.limit} bytes)"
            yield BadItem("record_too_large", detail, line=ev.no)
        else:
            if taken and member_first is not None:
                yield Retraction(member_first, last_done, "file_unreadable", ev.detail)
            yield BadItem(
                "file_unreadable", f"the rest of the file cannot be read ({ev.detail})", line=ev.no
            )


def _every_offset(offset: int) -> bool:
    return True


def iter_json_lines(
    path: Path,
    *,
    max_line_bytes: int = DEFAULT_MAX_RECORD_BYTES,
    owns: Callable[[int], bool] = _every_offset,
) -> Iterator[JsonLine | BadItem | Retraction]:
    """JSON lines from a plain or gzip file (detected by its bytes, not its name).

    Line numbers are 1-based and count every line, blank ones included; blank lines are
    skipped. ``owns(offset)`` says whether the line starting at that byte offset of the
    (decompressed) stream is this reader's: several readers of one big file (scan tasks)
    each read and check all of it, but parse and yield only their own lines and report
    only their own failures, so that together they yield what one reader would. Items:

    * :class:`JsonLine`: a parsed line (any JSON value; the adapter checks its type);
    * :class:`BadItem` ``utf8_invalid`` / ``json_malformed`` / ``record_too_large``
      (more than ``max_line_bytes`` bytes, newline excluded) at that line;
    * :class:`BadItem` ``file_unreadable`` at line 1 for a file that cannot be opened or
      is not a regular file; at the first line not read for a gzip member that is
      corrupt, fails its CRC32/length check or is truncated, for bytes after the last
      member that are not gzip, or for an I/O error. Nothing after it is read;
    * :class:`Retraction`, just before that ``file_unreadable``, when records of the
      failed gzip member were already yielded (a line spanning two members belongs to
      both).
    """
    try:
        fh = open_regular(path)
    except OSError as exc:  # missing, not a regular file, permission...
        if owns(0):
            yield BadItem("file_unreadable", _open_failure(path, exc), line=1)
        return
    with fh:
        yield from _json_items(_split_lines(_chunks(fh), max_line_bytes), owns)


# The most a gzip JSON-lines file is taken to expand when sharing it out (text JSON
# compresses 5-10x): a forged ISIZE (a bomb's) cannot make a file many scan tasks,
# each of which would decompress all of it.
_MAX_HINT_RATIO = 20


def json_lines_size_hint(path: Path) -> int:
    """The bytes a JSON-lines file decompresses to, as far as is cheap to know: a gzip
    file's last ISIZE (exact for one member under 4 GiB) capped at 20x the file, else
    the file's size; 0 when it cannot be read. Only a hint for sharing a file out among
    scan tasks: a wrong one unbalances them, it does not change what they read."""
    try:
        with open_regular(path) as fh:
            size = os.fstat(fh.fileno()).st_size
            if size < 18 or fh.read(2) != GZIP_MAGIC:
                return size
            fh.seek(size - 4)
            return min(int.from_bytes(fh.read(4), "little"), _MAX_HINT_RATIO * size)
    except OSError:
        return 0


# --------------------------------------------------------------------------- line blocks


def strip_utf8_bom(data: bytes) -> bytes:
    """``data`` without a leading UTF-8 byte-order mark (spreadsheet tools write one on
    CSV exports): the one place a text file's BOM is dropped."""
    return data[len(UTF8_BOM) :] if data.startswith(UTF8_BOM) else data


_LINE_HEAD = 64  # bytes of a refused line kept to tell which record it was (never shown)
_BLOCK_BYTES = 16 << 20  # bytes read at a time by iter_line_blocks
_BLOCK_LINES = 1 << 18  # lines in one block at most (a file of blank lines: small blocks)


@dataclass(frozen=True)
class BadLine:
    """A line :func:`iter_line_blocks` left out of its block: ``record_too_large`` (over
    the limit, never held whole) or ``binary_data`` (a NUL byte: binary data, e.g. the
    zero-filled tail a preallocated partial download leaves). ``head`` is the line's
    first bytes, for the reader to tell whose line it was; it must never reach a detail."""

    line: int
    reason: str
    detail: str
    head: bytes


@dataclass(frozen=True)
class LineBlock:
    """Consecutive whole lines of a file, the first being line ``first_line`` (1-based).
    Each refused line (``bad``, in order) is there as an empty line, so every line keeps
    its number; the last line of the file may lack its newline."""

    first_line: int
    data: bytes
    bad: tuple[BadLine, ...]


def _too_large(no: int, limit: int, head: bytes) -> BadLine:
    detail = f"the line is larger than the limit ({limit} bytes)"
    return BadLine(no, "record_too_large", detail, head)


def _binary(no: int, head: bytes) -> BadLine:
    detail = "the line holds NUL bytes (binary data: e.g. a partial download's zero-filled tail)"
    return BadLine(no, "binary_data", detail, head)


class _BlockSplitter:
    """The state of :func:`iter_line_blocks` between reads: the line in progress (its
    bytes while within the limit, else only its head) and whether it holds a NUL."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.no = 1  # the line in progress
        self.pending = bytearray()
        self.head = b""  # of the line in progress once it is over the limit
        self.over = False
        self.nul = False

    def _refusal(self) -> BadLine | None:
        if self.over:
            return _too_large(self.no, self.limit, self.head)
        if self.nul:
            return _binary(self.no, bytes(self.pending[:_LINE_HEAD]))
        return None

    def _extend(self, data: bytes) -> None:
        """Add bytes (no newline among them) to the line in progress."""
        if not self.over and len(self.pending) + len(data) > self.limit:
            self.over = True
            self.head = bytes(self.pending[:_LINE_HEAD]) + data[: _LINE_HEAD - len(self.pending)]
            self.pending = bytearray()
        if not self.over:
            self.pending += data
        if not self.nul and b"\x00" in data:
            self.nul = True

    def feed(self, chunk: bytes, newlines: np.ndarray) -> LineBlock | None:
        """The whole lines ``chunk`` completes, as a block (None: it ends no line);
        ``newlines`` are the offsets of its newlines."""
        if len(newlines) == 0:
            self._extend(chunk)
            return None
        first_end = int(newlines[0])
        self._extend(chunk[:first_end])
        first_no = self.no
        refusal = self._refusal()
        bad: list[BadLine] = [] if refusal is None else [refusal]
        out = bytearray(b"\n" if refusal is not None else self.pending + b"\n")
        # the lines that start and end within the chunk: line first_no + 1 + i is
        # chunk[starts[i]:ends[i]]
        starts, ends = newlines[:-1] + 1, newlines[1:]
        over = set(np.flatnonzero(ends - starts > self.limit).tolist())
        refused = over | self._nul_lines(chunk, newlines)
        view = memoryview(chunk)
        pos = first_end + 1
        for i in sorted(refused):
            start, end = int(starts[i]), int(ends[i])
            out += view[pos:start]
            out += b"\n"
            pos = end + 1
            no, head = first_no + 1 + i, bytes(view[start : min(end, start + _LINE_HEAD)])
            bad.append(_too_large(no, self.limit, head) if i in over else _binary(no, head))
        last_end = int(newlines[-1])
        out += view[pos : last_end + 1]
        self.no = first_no + len(newlines)
        self.pending, self.head, self.over, self.nul = bytearray(), b"", False, False
        self._extend(chunk[last_end + 1 :])
        return LineBlock(first_no, bytes(out), tuple(bad))

    @staticmethod
    def _nul_lines(chunk: bytes, newlines: np.ndarray) -> set[int]:
        """The lines within the chunk (indices as in :meth:`feed`) holding a NUL: one
        search per such line, so a zero-filled stretch costs no array of its size."""
        found: set[int] = set()
        last_end = int(newlines[-1])
        pos = chunk.find(b"\0", int(newlines[0]) + 1, last_end)
        while pos >= 0:
            i = int(np.searchsorted(newlines, pos)) - 1
            found.add(i)
            pos = chunk.find(b"\0", int(newlines[i + 1]) + 1, last_end)
        return found

    def finish(self) -> LineBlock | None:
        """The last line, when the file does not end with a newline."""
        if not self.pending and not self.over and not self.nul:
            return None
        refusal = self._refusal()
        if refusal is not None:
            return LineBlock(self.no, b"", (refusal,))
        return LineBlock(self.no, bytes(self.pending), ())


def iter_line_blocks(
    path: Path,
    *,
    max_line_bytes: int = DEFAULT_MAX_RECORD_BYTES,
    block_bytes: int = _BLOCK_BYTES,
    max_lines: int = _BLOCK_LINES,
) -> Iterator[LineBlock | BadItem]:
    """A plain text file as blocks of whole lines, for a reader that parses many lines
    at once (a CSV given to polars block by block). A block holds at most ``max_lines``
    lines (so that a file of blank lines makes small blocks). Memory: one read of
    ``block_bytes``, its block, and the line in progress, at most ``max_line_bytes`` (more
    is never held: the line is refused as soon as it is over the limit and its bytes are
    discarded up to its newline). The lines are found with numpy, so the cost per line is
    not a Python loop's (the JSON-lines reader, :func:`_split_lines`, parses one line at a
    time anyway).

    A line over ``max_line_bytes`` (newline excluded) or holding a NUL byte is not in its
    block: it is a :class:`BadLine` of it, an empty line in its place. A file that cannot
    be opened is one :class:`BadItem` ``file_unreadable`` at line 1; an I/O error while
    reading, one at the first line not read (nothing after it is read)."""
    try:
        fh = open_regular(path)
    except OSError as exc:  # missing, not a regular file, permission...
        yield BadItem("file_unreadable", _open_failure(path, exc), line=1)
        return
    splitter = _BlockSplitter(max_line_bytes)
    with fh:
        while True:
            try:
                chunk = fh.read(block_bytes)
            except OSError as exc:
                why = f"{type(exc).__name__}: {exc.strerror or exc}"
                detail = f"the rest of the file cannot be read ({why})"
                yield BadItem("file_unreadable", detail, line=splitter.no)
                return
            if not chunk:
                break
            for part, newlines in _parts(chunk, max_lines):
                block = splitter.feed(part, newlines)
                if block is not None:
                    yield block
    last = splitter.finish()
    if last is not None:
        yield last


def _parts(chunk: bytes, max_lines: int) -> Iterator[tuple[bytes, np.ndarray]]:
    """``chunk`` cut after every ``max_lines``-th newline, each part with the offsets of
    its newlines (found once); the last part holds the bytes after the last newline."""
    if chunk.find(b"\n") < 0:  # memchr: a stretch without newlines (a NUL tail) costs no array
        yield chunk, np.empty(0, dtype=np.intp)
        return
    newlines = np.flatnonzero(np.frombuffer(chunk, dtype=np.uint8) == 10)
    start = 0
    for i in range(max_lines, len(newlines), max_lines):
        cut = int(newlines[i - 1]) + 1
        yield chunk[start:cut], newlines[i - max_lines : i] - start
        start = cut
    first = (len(newlines) - 1) // max_lines * max_lines if len(newlines) else 0
    yield chunk[start:], newlines[first:] - start


# --------------------------------------------------------------------------- parquet


def parquet_file(fh: BinaryIO, **options: Any) -> pq.ParquetFile:
    """pyarrow's reader on a file already opened and checked (``open_regular``), through a
    native file of its own, never the Python file object: pyarrow's IO threads would hold
    that object and take the GIL to release it, so a process exiting on an error while one
    does aborts ("terminate called without an active exception", exit 134: 1 in 30 error
    exits of ``tio-data inspect``). ``/proc/self/fd`` reopens the same file, not its name."""
    proc = f"/proc/self/fd/{fh.fileno()}"
    source = pa.OSFile(proc) if os.path.exists(proc) else pa.BufferReader(fh.read())
    return pq.ParquetFile(source, **options)


def parquet_columns(path: Path) -> list[str]:
    """The top-level column names of a parquet file.

    Opens the file with :func:`open_regular`, so a FIFO never hangs it. Raises
    :class:`NotRegularFileError` (an ``OSError``) for a directory, FIFO, device or
    socket, another ``OSError`` if it cannot be opened or read, ``pa.ArrowException`` if
    it is not a readable parquet file: callers catch ``(pa.ArrowException, OSError)`` and
    let :func:`iter_parquet_rows` produce the ``file_unreadable`` item.
    """
    with open_regular(path) as fh:
        return list(parquet_file(fh).schema_arrow.names)


def _fixed_width(t: pa.DataType) -> int | None:
    """Bytes per value of a fixed-width type (bool counts 1), None for other types."""
    if pa.types.is_fixed_size_binary(t):
        return int(t.byte_width)
    if pa.types.is_null(t):
        return 0
    if pa.types.is_nested(t) or pa.types.is_dictionary(t):
        return None
    try:
        return (t.bit_width + 7) // 8
    except ValueError:  # pyarrow: "Non-fixed width type" (binary, string, views...)
        return None


_BINARY_LIKE = (
    pa.types.is_binary,
    pa.types.is_string,
    pa.types.is_large_binary,
    pa.types.is_large_string,
)


def _value_sizes(arr: pa.Array) -> np.ndarray:
    """Estimated data bytes of each value of ``arr`` (int64, one per value).

    The estimate is the data a value carries in Arrow: string/binary lengths, the width of
    a fixed-width value, a list's values summed, a struct's fields summed, a dictionary
    value's size; nulls count 0 (strings) or their width. Offsets and validity bitmaps are
    left out. Types it does not know are given the array's average (its buffer size
    divided by its length).
    """
    t = arr.type
    n = len(arr)
    if isinstance(arr, pa.ExtensionArray):
        return _value_sizes(arr.storage)
    width = _fixed_width(t)
    if width is not None:
        return np.full(n, width, dtype=np.int64)
    if pa.types.is_binary_view(t) or pa.types.is_string_view(t):
        arr = pc.cast(arr, pa.large_binary())  # binary_length has no kernel for views
        t = arr.type
    if any(is_type(t) for is_type in _BINARY_LIKE):
        lengths = pc.binary_length(arr).fill_null(0)
        return lengths.to_numpy(zero_copy_only=False).astype(np.int64)
    if pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_map(t):
        offsets = arr.offsets.to_numpy(zero_copy_only=False).astype(np.int64)  # of this slice
        child_width = None if pa.types.is_map(t) else _fixed_width(t.value_type)
        if child_width is not None:
            return np.diff(offsets) * child_width
        cum = np.concatenate(([0], np.cumsum(_value_sizes(arr.values))))  # values: unsliced
        return cum[offsets[1:]] - cum[offsets[:-1]]
    if pa.types.is_fixed_size_list(t):
        k = t.list_size
        child = _value_sizes(arr.values)[arr.offset * k : (arr.offset + n) * k]
        return child.reshape(n, k).sum(axis=1) if k else np.zeros(n, dtype=np.int64)
    if pa.types.is_struct(t):
        total = np.zeros(n, dtype=np.int64)
        for i in range(t.num_fields):
            total += _value_sizes(arr.field(i))  # field(i) is adjusted to the slice
        return total
    if pa.types.is_dictionary(t):
        sizes = _value_sizes(arr.dictionary)
        indices = arr.indices.fill_null(0).to_numpy(zero_copy_only=False).astype(np.int64)
        return sizes[indices] if len(sizes) else np.zeros(n, dtype=np.int64)
    return np.full(n, arr.nbytes // max(n, 1), dtype=np.int64)


def _row_sizes(batch: pa.RecordBatch) -> np.ndarray:
    """Estimated bytes of each row of ``batch``: the sum of its columns' value sizes."""
    total = np.zeros(batch.num_rows, dtype=np.int64)
    for column in batch.columns:
        total += _value_sizes(column)
    return total


def _convert(batch: pa.RecordBatch, first_row: int) -> Iterator[ParquetRow | BadItem]:
    """Rows of a slice as dicts; a row Python cannot represent is ``record_invalid``."""
    try:
        values = batch.to_pylist()
    except (OverflowError, ValueError, pa.ArrowException):  # e.g. a date out of range
        values = None
    if values is not None:
        for i, value in enumerate(values):
            yield ParquetRow(first_row + i, value)
        return
    for i in range(batch.num_rows):  # find the rows that fail, keep the others
        try:
            (value,) = batch.slice(i, 1).to_pylist()
        except UnicodeDecodeError:  # a string column's bytes that are not UTF-8
            yield BadItem("utf8_invalid", "a string value is not valid UTF-8", row=first_row + i)
            continue
        except (OverflowError, ValueError, pa.ArrowException) as exc:
            detail = f"the row has a value Python cannot represent ({type(exc).__name__})"
            yield BadItem("record_invalid", detail, row=first_row + i)
            continue
        yield ParquetRow(first_row + i, value)


def _batch_rows(
    batch: pa.RecordBatch, first_row: int, max_row_bytes: int
) -> Iterator[ParquetRow | BadItem]:
    """The rows of one batch, too large ones as ``record_too_large``, converted in runs of at
    most ``max_row_bytes`` estimated bytes, so the Python copy stays near one row's limit."""
    sizes = _row_sizes(batch)
    start, run_bytes = 0, 0
    for i, size in enumerate(sizes.tolist()):
        if size <= max_row_bytes and run_bytes + size <= max_row_bytes:
            run_bytes += size
            continue
        yield from _convert(batch.slice(start, i - start), first_row + start)
        if size > max_row_bytes:
            detail = f"the row is larger than the limit (about {size} > {max_row_bytes} bytes)"
            yield BadItem("record_too_large", detail, row=first_row + i)
            start, run_bytes = i + 1, 0
        else:
            start, run_bytes = i, size
    yield from _convert(batch.slice(start), first_row + start)


def iter_parquet_rows(
    path: Path,
    columns: list[str] | None = None,
    batch_size: int = 256,
    *,
    max_row_bytes: int = DEFAULT_MAX_RECORD_BYTES,
) -> Iterator[ParquetRow | BadItem]:
    """Rows of a parquet file as dicts (0-based ``row``), one batch in memory at a time.

    Items: :class:`ParquetRow`; :class:`BadItem` ``record_too_large`` for a row whose
    estimated size (see :func:`_value_sizes`, taken from the Arrow data before the row is
    converted to Python) exceeds ``max_row_bytes``, the next rows being read on;
    ``record_invalid`` for a row with a value Python cannot represent (a timestamp out of
    ``datetime``'s range); ``utf8_invalid`` for a row with a string that is not UTF-8 (the
    parquet writer does not check); ``file_unreadable`` at row 0 for a file that cannot be
    opened, is not a regular file or has no readable footer, or at the first row not read
    of a row group with a corrupt page (the rest of that group is one item; the next row
    groups are read on).

    Memory: one decoded batch of ``batch_size`` rows, so about ``batch_size *
    max_row_bytes`` when every row is just under the limit, plus the Python values of
    rows totalling at most ``max_row_bytes``. Column chunks are streamed through a
    ``_READ_CHUNK`` buffer rather than read whole. A row over the limit still has to be decoded
    by Arrow before its size is known: the limit bounds what is converted and passed on,
    not what a single pathological page costs to decode.
    """
    try:
        fh = open_regular(path)
    except OSError as exc:  # missing, not a regular file, permission...
        yield BadItem("file_unreadable", _open_failure(path, exc), row=0)
        return
    with fh:
        try:
            pf = parquet_file(fh, buffer_size=_READ_CHUNK)
            groups = [pf.metadata.row_group(g).num_rows for g in range(pf.num_row_groups)]
        # ArrowInvalid (not parquet, truncated, corrupt footer), ArrowIOError / OSError (the
        # read itself failed): nothing of the file can be read
        except (pa.ArrowException, OSError) as exc:
            detail = f"parquet file cannot be read: {type(exc).__name__}: {exc}"
            yield BadItem("file_unreadable", detail, row=0)
            return
        row = 0
        for g, n_rows in enumerate(groups):
            yield from _row_group_rows(pf, g, row, n_rows, columns, batch_size, max_row_bytes)
            row += n_rows


def _row_group_rows(
    pf: pq.ParquetFile,
    group: int,
    first_row: int,
    n_rows: int,
    columns: list[str] | None,
    batch_size: int,
    max_row_bytes: int,
) -> Iterator[ParquetRow | BadItem]:
    """The rows of one row group. Pages are checked as they are decoded, so a corrupt page
    makes the unread rest of its row group one ``file_unreadable`` item (at its first row
    not read); the next row group, whose column chunks the footer locates on their own,
    is read on: one damaged group does not lose the file."""
    row = first_row
    try:
        for batch in pf.iter_batches(batch_size=batch_size, row_groups=[group], columns=columns):
            yield from _batch_rows(batch, row, max_row_bytes)
            row += batch.num_rows
    except (pa.ArrowException, OSError) as exc:
        last = first_row + n_rows - 1
        detail = (
            f"parquet row group {group} (rows {row}..{last}) cannot be read: "
            f"{type(exc).__name__}: {exc}"
        )
        yield BadItem("file_unreadable", detail, row=row)
