"""Streaming the records of one big JSON document (VisDial, LLaVA, cc_sbu_align, COCO
``instances.json``): never ``json.load`` of a file of hundreds of MB.

:func:`iter_json_items` yields the items of an array one at a time, with their index,
and like the line readers never raises on bad records: a bad item is a
:class:`BadJsonItem` (its reject), and the rest of the document is read.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from tio_data.errors import InputDriftError
from tio_data.io.readers import DEFAULT_MAX_RECORD_BYTES, GZIP_MAGIC, BadItem
from tio_data.io.safe_io import NotRegularFileError, open_regular

__all__ = ["MAX_DEPTH", "BadJsonItem", "JsonItem", "SkippedJsonItem", "iter_json_items"]

MAX_DEPTH = 128  # levels from the document's root; a record is a few levels deep
CHUNK = 1 << 20  # bytes per read
_MAX_KEY_BYTES = 4096  # a longer key is kept to its end unread: it matches no path

_WS = re.compile(rb"[ \t\n\r]*+")
# inside a container: everything but brackets, complete strings included (a string cut by
# the end of the buffer stops the match at its quote); _SKIP_FLAT also takes containers
# without a container inside whole (a conversation's turns, a polygon), so that Python
# only sees the brackets of nested ones
_STR = rb'"(?:[^"\\]++|\\.)*+"'
_FLAT = rb'(?:[^"\[\]{}]++|' + _STR + rb")*+"
_SKIP = re.compile(_FLAT, re.DOTALL)
_SKIP_FLAT = re.compile(
    rb"(?:[^\"\[\]{}]++|" + _STR + rb"|\{" + _FLAT + rb"\}|\[" + _FLAT + rb"\])*+", re.DOTALL
)
_STRING_BODY = re.compile(rb'(?:[^"\\]++|\\.)*+', re.DOTALL)
# a whole item nested at most 4 deep (a VisDial dialog: its rounds' answer options are the
# 4th level), with what follows it up to its comma (or up to the array's end, not taken):
# what :meth:`_Splitter._run` takes in one regex call
_L1 = rb"\{" + _FLAT + rb"\}|\[" + _FLAT + rb"\]"
_C1 = rb'(?:[^"\[\]{}]++|' + _STR + rb"|" + _L1 + rb")*+"
_L2 = rb"\{" + _C1 + rb"\}|\[" + _C1 + rb"\]"
_C2 = rb'(?:[^"\[\]{}]++|' + _STR + rb"|" + _L2 + rb")*+"
_L3 = rb"\{" + _C2 + rb"\}|\[" + _C2 + rb"\]"
_C3 = rb'(?:[^"\[\]{}]++|' + _STR + rb"|" + _L3 + rb")*+"
_L4 = rb"\{" + _C3 + rb"\}|\[" + _C3 + rb"\]"
_ITEM = re.compile(
    rb"(" + _L4 + rb"|" + _STR + rb'|[^ \t\n\r,:\[\]{}"]++)[ \t\n\r]*+(?:(,)[ \t\n\r]*+|(?=\]))',
    re.DOTALL,
)
# inside a container: as _SKIP_FLAT, containers up to 3 deep taken whole (skipping a big
# array of 4-level items, Python sees two brackets an item instead of dozens)
_SKIP_DEEP = re.compile(_C3, re.DOTALL)
_DEEP_LEVELS = 3  # the levels _SKIP_DEEP may take whole below the current one
_BARE = re.compile(rb'[^ \t\n\r,:\[\]{}"]*+')  # a number or a literal
_SCALAR = re.compile(rb"-?(?:0|[1-9][0-9]*)(?:\.[0-9]+)?(?:[eE][-+]?[0-9]+)?|true|false|null")
# What may hold a number out of range (19+ digits, a 3-digit exponent: found in the item's
# bytes mapped to "0", "e", "+", "-" and " ", as bytes.find is 10x faster than a regex
# search here) or a surrogate escape: only such an item is checked further (a false
# positive only costs time).
_NUMERIC = bytes.maketrans(b"0123456789eE", b"0000000000ee")
_NUMERIC = bytes(c if c in b"0e" else 0x20 for c in _NUMERIC)  # and "+", "-" deleted
_NINETEEN_DIGITS = b"0" * 19
_SURROGATE_ESCAPE = re.compile(rb"\\u[dD][89a-fA-F]")
_INT64 = (-(1 << 63), 1 << 63)
_KINDS = {ord("{"): "an object", ord('"'): "a string", ord("t"): "a boolean"}
_KINDS |= {ord("f"): "a boolean", ord("n"): "null"}
_CLOSER = {ord("["): ord("]"), ord("{"): ord("}")}


@dataclass(frozen=True)
class JsonItem:
    index: int  # 0-based position in its array
    value: Any
    prefix: str = "item"  # which array (when several are read in one pass)


@dataclass(frozen=True)
class SkippedJsonItem:
    """An item found but not parsed: its index is not among those the reader ``owns``
    (another scan part's). Its bytes were only walked over, so nothing is known of it,
    not even whether it is valid JSON: the part that owns it says."""

    index: int
    prefix: str = "item"


@dataclass(frozen=True)
class BadJsonItem(BadItem):
    """A bad item (``row`` its index), or the unreadable rest of the document."""

    prefix: str | None = None  # the item's array; None: the document itself
    value: Any = None  # the parsed value of an item refused for a number or a text


def iter_json_items(
    path: Path,
    prefix: str | tuple[str, ...],
    *,
    max_item_bytes: int = DEFAULT_MAX_RECORD_BYTES,
    name: str | None = None,
    chunk: int = CHUNK,
    owns: Callable[[int], bool] | None = None,
) -> Iterator[JsonItem | BadJsonItem | SkippedJsonItem]:
    """The items of the array at ``prefix`` of the JSON document at ``path`` (or of the
    arrays at several prefixes, in document order, in one pass: :attr:`JsonItem.prefix`
    says which; a bad item's ``row`` is the index in the array being read). ``name``: how
    an :class:`InputDriftError` names the file (default: its name).

    ``prefix`` is in ijson's syntax: ``"item"`` for a top-level list,
    ``"data.dialogs.item"``, ``"annotations.item"``; a path without ``item`` (``"split"``)
    yields the one value there. Memory is bounded by one item plus one read. A path that is
    not a regular file, or a document cut short or whose structure is broken, ends the
    stream with one :class:`BadJsonItem` at the first item that could not be read. One bad
    item is that item's reject only, and the rest of the document is read:

    * more than ``max_item_bytes`` bytes: ``record_too_large``, never held whole nor parsed;
    * not JSON (including ``NaN``/``Infinity``), or nested deeper than :data:`MAX_DEPTH`:
      ``json_malformed``; not UTF-8: ``utf8_invalid`` (as the line readers say);
    * an integer outside int64 or a number that is not a finite double (``1e400``):
      ``number_out_of_range``; a lone surrogate escape (``"\\ud800"``): ``text_invalid``
      (such a string cannot be written to a shard). Such an item keeps its parsed value in
      :attr:`BadJsonItem.value`, so that an adapter can still tell which image it was on.

    A document that holds no array at a prefix ending in ``item`` (``annotations`` is an
    object, a string, or missing) is a schema drift, not bad data: once the document has
    been read to its end, :class:`~tio_data.errors.InputDriftError` names the path.

    ``owns(index)``: only the items it accepts are parsed; the others are
    :class:`SkippedJsonItem` (a scan part reads its share of a big document without
    parsing the rest, which is most of the cost of reading it)."""
    prefixes = (prefix,) if isinstance(prefix, str) else tuple(prefix)
    try:
        fh = open_regular(path)
    except NotRegularFileError as exc:
        yield BadJsonItem("file_unreadable", f"not a regular file ({exc.what})", row=0)
        return
    except OSError as exc:
        yield BadJsonItem(
            "file_unreadable", f"the file cannot be opened ({exc.strerror})", row=0
        )
        return
    with fh:
        if fh.read(2) == GZIP_MAGIC:
            yield BadJsonItem(
                "file_unreadable",
                "a compressed JSON document is not read (decompress it first)",
                row=0,
            )
            return
        fh.seek(0)
        splitter = _Splitter(_Buffer(fh, chunk), prefixes, max_item_bytes)
        yield from _items(splitter, prefixes, owns)
    if splitter.complete:
        missing = splitter.missing_arrays()
        if missing:
            raise InputDriftError(f"{name or path.name}: {missing}")


def _items(
    splitter: _Splitter, prefixes: tuple[str, ...], owns: Callable[[int], bool] | None
) -> Iterator[JsonItem | BadJsonItem | SkippedJsonItem]:
    counts = dict.fromkeys(prefixes, 0)
    last = prefixes[0]
    try:
        for span in splitter.spans():
            last = span.prefix
            index = counts[last]
            counts[last] += 1
            if owns is not None and not owns(index):
                yield SkippedJsonItem(index, last)
                continue
            yield _parsed(span, index)
    except _Broken as exc:
        what = "cut short" if exc.cut else f"malformed ({exc})"
        yield BadJsonItem(
            exc.reason,
            f"the document is {what} {_where(counts[last], last)}",
            row=counts[last],
            prefix=None,
        )
    except OSError as exc:
        yield BadJsonItem(
            "file_unreadable",
            f"the rest of the document cannot be read ({exc.strerror or type(exc).__name__}) "
            f"{_where(counts[last], last)}",
            row=counts[last],
            prefix=None,
        )


def _where(count: int, prefix: str) -> str:
    array = "" if prefix == "item" else f" of {prefix.removesuffix('.item')}"
    return f"after item {count - 1}{array}" if count else f"before the first item{array}"


# --------------------------------------------------------------------------- one item


@dataclass(slots=True)
class _Span:
    prefix: str
    data: bytes | None  # None: over the size limit, not kept
    size: int
    too_deep: bool
    limit: int


class _Refused(ValueError):
    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


def _no_constant(name: str) -> Any:
    raise _Refused("json_malformed", f"not JSON: {name} is not a JSON number")


def _int64(text: str) -> int:
    if len(text) > 20 or not _INT64[0] <= (value := int(text)) < _INT64[1]:
        raise _Refused("number_out_of_range", "an integer is outside the 64-bit range")
    return value


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise _Refused("number_out_of_range", "a number is beyond the range of a double")
    return value


_PLAIN = json.JSONDecoder(parse_constant=_no_constant)
_CHECKED = json.JSONDecoder(parse_int=_int64, parse_float=_finite, parse_constant=_no_constant)


def _parsed(span: _Span, index: int) -> JsonItem | BadJsonItem:
    """One item's value, or its reject (the reasons in :func:`iter_json_items`)."""

    def bad(reason: str, detail: str, value: Any = None) -> BadJsonItem:
        detail = f"item {index}: {detail}"
        return BadJsonItem(reason, detail, row=index, prefix=span.prefix, value=value)

    if span.data is None:
        return bad("record_too_large", f"{span.size} bytes, over the limit of {span.limit}")
    if span.too_deep:
        return bad("json_malformed", f"nested deeper than {MAX_DEPTH} levels")
    try:
        text = span.data.decode("utf-8")
    except UnicodeDecodeError as exc:  # the detail must not carry the file's bytes
        return bad("utf8_invalid", f"not UTF-8 at byte {exc.start} of the item")
    numbers = span.data.translate(_NUMERIC, b"+-")
    checked = _NINETEEN_DIGITS in numbers or b"e000" in numbers
    try:
        value = (_CHECKED if checked else _PLAIN).decode(text)
    except _Refused as exc:
        return bad(exc.reason, str(exc), _lenient(text) if checked else None)
    except RecursionError:
        return bad("json_malformed", "not JSON: nested too deeply to parse")
    except ValueError as exc:  # JSONDecodeError: a position only
        return bad("json_malformed", f"not JSON: {exc}")
    if _SURROGATE_ESCAPE.search(span.data) is not None:
        try:
            json.dumps(value, ensure_ascii=False).encode("utf-8")
        except UnicodeEncodeError:
            return bad("text_invalid", "a string has a lone surrogate (not Unicode text)", value)
    return JsonItem(index, value, span.prefix)


def _lenient(text: str) -> Any:
    """The item's value with its big numbers as they are (for the adapter's peek)."""
    try:
        return json.loads(text, parse_int=lambda s: int(s) if len(s) <= 4300 else None)
    except (ValueError, RecursionError):
        return None


# --------------------------------------------------------------------------- splitter


class _Broken(ValueError):
    """The document's structure is broken (``cut``: it ends too early)."""

    def __init__(
        self, detail: str = "", *, cut: bool = False, reason: str = "file_unreadable"
    ) -> None:
        super().__init__(detail)
        self.cut, self.reason = cut, reason


class _Buffer:
    """The document's bytes read so far that are still needed, addressed by absolute
    offset. ``hold`` (an offset) keeps the bytes from there on (an item being split),
    until more than ``hold_limit`` of them would be kept (``held_over`` then)."""

    def __init__(self, fh: BinaryIO, chunk: int) -> None:
        self.fh, self.chunk = fh, max(1, chunk)
        self.data = bytearray()
        self.base = 0  # offset of data[0]
        self.hold: int | None = None
        self.hold_limit = 0
        self.held_over = False

    @property
    def end(self) -> int:
        return self.base + len(self.data)

    def more(self, pos: int) -> bool:
        """Read on (False at the end of the file); bytes before ``pos`` (and before the
        hold) are dropped."""
        if self.hold is not None and pos - self.hold > self.hold_limit:
            self.hold, self.held_over = None, True
        keep = pos if self.hold is None else self.hold
        if keep > self.base:
            del self.data[: keep - self.base]
            self.base = keep
        new = self.fh.read(self.chunk)
        if not new:
            return False
        self.data += new
        return True

    def start_hold(self, pos: int, limit: int) -> None:
        self.hold, self.hold_limit, self.held_over = pos, limit, False

    def take(self, start: int, end: int) -> bytes | None:
        """The held bytes ``[start, end)`` (None if they were over the limit); ends the hold."""
        kept = None if self.held_over else bytes(self.data[start - self.base : end - self.base])
        self.hold, self.held_over = None, False
        return kept

    def byte(self, pos: int) -> int | None:
        """The first byte at or after ``pos`` that is not whitespace, and its offset (None
        at the end of the file)."""
        while True:
            m = _WS.match(self.data, pos - self.base)
            pos = self.base + m.end()
            if pos < self.end:
                return pos
            if not self.more(pos):
                return None

    def string_end(self, pos: int) -> int:
        """The offset after the closing quote of the string whose body starts at ``pos``."""
        while True:
            pos = self.base + _STRING_BODY.match(self.data, pos - self.base).end()
            if pos < self.end and self.data[pos - self.base] == 0x22:
                return pos + 1
            if not self.more(pos):  # pos is the end, or a backslash cut from what it escapes
                raise _Broken(cut=True)

    def bare_end(self, pos: int) -> int:
        while True:
            pos = self.base + _BARE.match(self.data, pos - self.base).end()
            if pos < self.end or not self.more(pos):
                return pos

    def container_end(self, pos: int, depth: int) -> tuple[int, bool]:
        """(offset after the container opening at ``pos``, whether it is nested deeper
        than :data:`MAX_DEPTH` from the root, ``depth`` being its own level). Brackets must
        match, up to that depth."""
        stack = bytearray([self.data[pos - self.base]])
        extra = 0  # levels beyond MAX_DEPTH (not type-checked: the item is refused anyway)
        too_deep = depth > MAX_DEPTH
        pos += 1
        while True:
            level = depth + len(stack) + extra
            if level + _DEEP_LEVELS <= MAX_DEPTH:
                skip = _SKIP_DEEP
            else:
                skip = _SKIP_FLAT if level < MAX_DEPTH else _SKIP
            data, base = self.data, self.base
            pos = base + skip.match(data, pos - base).end()
            if pos == base + len(data):
                if not self.more(pos):
                    if too_deep:  # what the item is, whatever follows
                        deep = f"nested deeper than {MAX_DEPTH} levels"
                        raise _Broken(deep, reason="json_malformed")
                    raise _Broken(cut=True)
                continue
            c = data[pos - base]
            if c == 0x22:  # a string cut by the end of the buffer
                pos = self.string_end(pos + 1)
                continue
            pos += 1
            if c in _CLOSER:
                if depth + len(stack) + extra > MAX_DEPTH:
                    extra += 1
                    too_deep = True
                else:
                    stack.append(c)
            elif extra:
                extra -= 1
            elif _CLOSER[stack.pop()] != c:
                raise _Broken("brackets do not match")
            elif not stack:
                return pos, too_deep

    def value_end(self, pos: int, depth: int) -> tuple[int, bool]:
        """(offset after the value starting at ``pos``, nested too deep)."""
        c = self.data[pos - self.base]
        if c in _CLOSER:
            return self.container_end(pos, depth)
        if c == 0x22:
            return self.string_end(pos + 1), False
        end = self.bare_end(pos)
        if end == pos:
            raise _Broken("a value is missing")
        return end, False


@dataclass
class _Frame:
    opener: int  # "{" or "["
    path: tuple[str, ...]
    state: str  # key, colon, value, next (a comma or the end)
    first: bool = True  # nothing read in it yet (an empty container may close)
    key: str = ""  # the key being read ("\0": one that cannot be read, matching no path)


class _Splitter:
    """The spans of the wanted items, found by walking the document's structure along the
    wanted paths (keys, colons, commas and brackets there) and skipping every other value
    whole. Compiled regexes over 1 MiB reads (time linear in the document; a string cut by
    a read resumes where it stopped) find each item's byte span, tracking brackets only
    inside an item; each item is then parsed by the standard library's ``json`` (C speed).
    ijson was used before: its C backend stops the whole document at one big number, and
    the event stream built into Python objects was the parse's main cost."""

    def __init__(self, buf: _Buffer, prefixes: tuple[str, ...], limit: int) -> None:
        self.buf, self.limit = buf, limit
        self.wanted = {tuple(p.split(".")): p for p in prefixes}
        self.on_path = {w[:k] for w in self.wanted for k in range(len(w))}
        # arrays the wanted items are in: the kind of the value first seen there
        self.arrays: dict[tuple[str, ...], str | None] = {
            w[:-1]: None for w in self.wanted if w[-1] == "item"
        }
        self.complete = False

    def missing_arrays(self) -> str | None:
        for path, kind in self.arrays.items():
            if kind != "an array":
                where = ".".join(path) or "the document's top level"
                if kind is None:
                    return f"the document has no array at {where}"
                return f"{where} is {kind}, not an array"
        return None

    def spans(self) -> Iterator[_Span]:
        buf = self.buf
        frames: list[_Frame] = []
        while buf.end < 3 and buf.more(0):
            pass
        pos = buf.byte(3 if buf.data.startswith(b"\xef\xbb\xbf") else 0)  # a UTF-8 BOM
        done = False  # the root value has been read
        while True:
            if pos is None:
                if done:
                    self.complete = True
                    return
                raise _Broken(cut=True)
            if done:
                raise _Broken("data after the document's end")
            c = buf.data[pos - buf.base]
            frame = frames[-1] if frames else None
            if frame is None or frame.state == "value":
                path = () if frame is None else (*frame.path, frame.key)
                if frame is not None and frame.opener == 0x5B:
                    path = (*frame.path, "item")
                    if c == 0x5D and frame.first:  # an empty array
                        pos, done = self._close(frames, pos)
                        continue
                    if path in self.wanted:
                        end, closing = yield from self._run(path, pos)
                        if end > pos:
                            frame.first, pos = False, end
                            if closing:
                                frame.state = "next"
                            pos = buf.byte(pos)
                            continue
                pos, opened = yield from self._value(path, pos, len(frames) + 1)
                if opened is not None:
                    frames.append(_Frame(c, path, "key" if c == 0x7B else "value"))
                elif frame is None:
                    done = True
                else:
                    frame.state = "next"
            elif frame.state == "key":
                if c == 0x7D and frame.first:
                    pos, done = self._close(frames, pos)
                    continue
                if c != 0x22:
                    raise _Broken("a key is not a string")
                pos = self._key(frame, pos)
                frame.state = "colon"
            elif frame.state == "colon":
                if c != 0x3A:
                    raise _Broken("a colon is missing")
                frame.state, pos = "value", pos + 1
            else:  # next
                if c == 0x2C:
                    frame.state = "key" if frame.opener == 0x7B else "value"
                    frame.first, pos = False, pos + 1
                elif c == _CLOSER[frame.opener]:
                    pos, done = self._close(frames, pos)
                    continue
                else:
                    raise _Broken("a comma is missing")
            pos = buf.byte(pos)

    def _run(self, path: tuple[str, ...], pos: int) -> Generator[_Span, None, tuple[int, bool]]:
        """The fast path: the items from ``pos`` on that :data:`_ITEM` takes whole within
        the buffer, each with its comma; returns (where it stopped, whether at the array's
        end). Anything else (an item cut by the buffer's end, deeper, broken) is left to
        the general walk."""
        buf, prefix, limit = self.buf, self.wanted[path], self.limit
        data, base = buf.data, buf.base
        at = pos - base
        match = _ITEM.match
        while (m := match(data, at)) is not None:  # the buffer is not read on meanwhile
            start, end = m.span(1)
            size = end - start
            at = m.end()
            kept = bytes(data[start:end]) if size <= limit else None
            yield _Span(prefix, kept, size, False, limit)
            if m.start(2) < 0:  # no comma: the array's end
                return base + at, True
        return base + at, False

    def _close(self, frames: list[_Frame], pos: int) -> tuple[int | None, bool]:
        """Close the innermost container at ``pos``: (next token's offset, root done)."""
        frames.pop()
        if frames:
            frames[-1].state = "next"
        return self.buf.byte(pos + 1), not frames

    def _key(self, frame: _Frame, pos: int) -> int:
        buf = self.buf
        buf.start_hold(pos, _MAX_KEY_BYTES)
        end = buf.string_end(pos + 1)
        raw = buf.take(pos, end)
        try:
            frame.key = "\0" if raw is None else str(json.loads(raw.decode("utf-8")))
        except ValueError:  # not UTF-8 or a bad escape: a key no path names
            frame.key = "\0"
        return end

    def _value(
        self, path: tuple[str, ...], pos: int, depth: int
    ) -> Generator[_Span, None, tuple[int, int | None]]:
        """Read the value at ``pos`` (its path ``path``): yield it if wanted, skip it, or
        return (its own offset, its opener) when it is a container to walk into."""
        buf = self.buf
        c = buf.data[pos - buf.base]
        if path in self.arrays:
            kind = "an array" if c == 0x5B else _KINDS.get(c, "a number")
            if self.arrays[path] != "an array":
                self.arrays[path] = kind
        prefix = self.wanted.get(path)
        if prefix is not None:
            buf.start_hold(pos, self.limit)
            end, too_deep = buf.value_end(pos, depth)
            data = buf.take(pos, end)
            kept = data if end - pos <= self.limit else None
            yield _Span(prefix, kept, end - pos, too_deep, self.limit)
            return end, None
        if path in self.on_path and (c == 0x5B or c == 0x7B) and depth <= MAX_DEPTH:
            return pos + 1, c
        if c in _CLOSER or c == 0x22:
            return buf.value_end(pos, depth)[0], None
        buf.start_hold(pos, 64)  # a number or literal is checked, not parsed
        end = buf.value_end(pos, depth)[0]
        raw = buf.take(pos, end)
        if raw is None or _SCALAR.fullmatch(raw) is None:
            raise _Broken("a value is not JSON")
        return end, None
