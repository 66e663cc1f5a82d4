"""Tests of the streaming readers: regular files only, bounded records, parser crashes,
no file bytes in details, gzip member integrity (retractions) and parquet row limits."""

from __future__ import annotations

import gzip
import itertools
import json
import os
import signal
import socket
import tracemalloc
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tio_data.io import readers
from tio_data.io.readers import (
    BadItem,
    JsonLine,
    ParquetRow,
    Retraction,
    iter_json_lines,
    iter_parquet_rows,
    parquet_columns,
)
from tio_data.io.safe_io import NotRegularFileError

MB = 1 << 20


@pytest.fixture
def no_hang() -> Iterator[None]:
    """Fail (instead of hanging the suite) if a read blocks, e.g. on a FIFO."""

    def on_alarm(signum: int, frame: Any) -> None:
        raise TimeoutError("the reader blocked")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(10)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


@pytest.fixture
def one_byte_reads(monkeypatch: pytest.MonkeyPatch) -> None:
    """Feed zlib one compressed byte at a time: every byte of a member's data then comes
    out before its trailer is checked, so which lines were yielded is exact."""
    monkeypatch.setattr(readers, "_READ_CHUNK", 1)


def summary(items: list[Any]) -> list[tuple[Any, ...]]:
    out: list[tuple[Any, ...]] = []
    for i in items:
        if isinstance(i, JsonLine):
            out.append(("ok", i.line, i.value))
        elif isinstance(i, Retraction):
            out.append(("retract", i.first_line, i.last_line))
        elif isinstance(i, BadItem):
            out.append((i.reason, i.line if i.row is None else i.row))
        else:
            out.append(("ok-row", i.row, i.value))
    return out


def lines_of(member: int, n: int) -> bytes:
    return b"".join(json.dumps({"m": member, "i": i}).encode() + b"\n" for i in range(n))


def oks(first_line: int, member: int, n: int) -> list[tuple[Any, ...]]:
    return [("ok", first_line + i, {"m": member, "i": i}) for i in range(n)]


# --------------------------------------------------------------------------- regular files


def non_regular_paths(tmp_path: Path) -> dict[str, Path]:
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    sock_path = tmp_path / "sock"
    sock = socket.socket(socket.AF_UNIX)
    sock.bind(os.fspath(sock_path))
    sock.close()  # the socket file stays
    return {
        "a FIFO": fifo,
        "a directory": tmp_path,
        "a character device": Path("/dev/zero"),
        "a socket": sock_path,
    }


def test_only_regular_files_are_read(tmp_path: Path, no_hang: None) -> None:
    for what, path in non_regular_paths(tmp_path).items():
        detail = f"not a regular file ({what})"
        assert list(iter_json_lines(path)) == [BadItem("file_unreadable", detail, line=1)]
        assert list(iter_parquet_rows(path)) == [BadItem("file_unreadable", detail, row=0)]
    with pytest.raises(NotRegularFileError):
        parquet_columns(tmp_path / "fifo")
    with pytest.raises(FileNotFoundError):
        parquet_columns(tmp_path / "absent.parquet")
    (missing,) = iter_json_lines(tmp_path / "absent.jsonl")
    assert isinstance(missing, BadItem)
    assert (missing.reason, missing.line) == ("file_unreadable", 1)
    assert str(tmp_path) not in missing.detail


# --------------------------------------------------------------------------- line limits


@pytest.mark.parametrize("packed", [False, True])
def test_line_limit(tmp_path: Path, packed: bool) -> None:
    limit = 100
    at_limit = json.dumps({"s": "x" * (limit - 9)}).encode()
    assert len(at_limit) == limit
    over = json.dumps({"s": "x" * limit}).encode()
    data = b"\n".join([b"[1]", over, at_limit, b"", over + b"\r", b"[2]", over]) + b"\n" + over
    path = tmp_path / "x.jsonl"
    path.write_bytes(gzip.compress(data) if packed else data)
    items = list(iter_json_lines(path, max_line_bytes=limit))
    assert summary(items) == [
        ("ok", 1, [1]),
        ("record_too_large", 2),
        ("ok", 3, {"s": "x" * (limit - 9)}),
        ("record_too_large", 5),
        ("ok", 6, [2]),
        ("record_too_large", 7),
        ("record_too_large", 8),  # the last line, with no newline
    ]
    assert items[1].detail == f"the line is larger than the limit ({limit} bytes)"


def test_line_limit_across_reads(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A line is measured across reads (here 7 bytes each), not per read."""
    monkeypatch.setattr(readers, "_READ_CHUNK", 7)
    path = tmp_path / "x.jsonl"
    path.write_bytes(b'["abcdefghij"]\n[1]\n["abcdefghijklmnopqrstuvwxyz"]\n["x"]')
    assert summary(list(iter_json_lines(path, max_line_bytes=20))) == [
        ("ok", 1, ["abcdefghij"]),
        ("ok", 2, [1]),
        ("record_too_large", 3),
        ("ok", 4, ["x"]),
    ]


def write_filler(path: Path, size: int, *, packed: bool, tail: bytes = b"") -> None:
    """``size`` bytes without a newline (then ``tail``), written and compressed in pieces."""
    piece = b"x" * MB
    with open(path, "wb") as out:
        comp = zlib.compressobj(1, zlib.DEFLATED, 16 + zlib.MAX_WBITS) if packed else None
        for _ in range(size // MB):
            out.write(comp.compress(piece) if comp else piece)
        out.write(comp.compress(tail) + comp.flush() if comp else tail)


def peak_traced(path: Path, limit: int) -> tuple[list[tuple[Any, ...]], int]:
    tracemalloc.start()
    try:
        items = summary(list(iter_json_lines(path, max_line_bytes=limit)))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return items, peak


@pytest.mark.parametrize("packed", [False, True])
def test_huge_line_memory_is_bounded(tmp_path: Path, packed: bool) -> None:
    """A 40 MB line (and a 40 MB file with no newline) costs a few MB, not 40."""
    size = 40 * MB
    path = tmp_path / "big.jsonl"
    write_filler(path, size, packed=packed, tail=b'\n{"after": 1}\n')
    items, peak = peak_traced(path, MB)
    assert items == [("record_too_large", 1), ("ok", 2, {"after": 1})]
    assert peak < 8 * MB, peak

    write_filler(path, size, packed=packed)  # no newline at all
    items, peak = peak_traced(path, MB)
    assert items == [("record_too_large", 1)]
    assert peak < 8 * MB, peak


# --------------------------------------------------------------------------- JSON parser


def test_json_that_crashes_the_parser(tmp_path: Path) -> None:
    path = tmp_path / "x.jsonl"
    lines = [
        b"[" * 100_000,
        b'{"a":' * 100_000,
        b"1" * 5000,  # more digits than Python converts to an int
        b'{"w": 1e400, "n": -1e400}',  # inf: the box code rejects it, not the reader
        b"[3]",
    ]
    path.write_bytes(b"\n".join(lines) + b"\n")
    items = list(iter_json_lines(path))
    assert summary(items) == [
        ("json_malformed", 1),
        ("json_malformed", 2),
        ("json_malformed", 3),
        ("ok", 4, {"w": float("inf"), "n": float("-inf")}),
        ("ok", 5, [3]),
    ]
    assert "nested too deeply" in items[0].detail
    assert "4300" in items[2].detail


def test_details_carry_no_file_bytes(tmp_path: Path) -> None:
    path = tmp_path / "x.jsonl"
    path.write_bytes(b'{"k": "caf\xff\xfesecret"}\n{"secret": \n')
    bad_utf8, bad_json = iter_json_lines(path)
    assert bad_utf8 == BadItem("utf8_invalid", "not UTF-8 at byte offset 10 of the line", line=1)
    assert isinstance(bad_json, BadItem)
    assert bad_json.reason == "json_malformed"
    assert "secret" not in bad_json.detail


# --------------------------------------------------------------------------- gzip members


def three_members(tmp_path: Path, corrupt: str) -> Path:
    """Members of 3, 4 and 2 lines; member 2's trailer corrupted as ``corrupt`` says."""
    second = bytearray(gzip.compress(lines_of(2, 4)))
    if corrupt == "crc":
        second[-8] ^= 0xFF
    elif corrupt == "isize":
        second[-1] ^= 0x01
    path = tmp_path / "x.jsonl.gz"
    path.write_bytes(gzip.compress(lines_of(1, 3)) + second + gzip.compress(lines_of(3, 2)))
    return path


@pytest.mark.parametrize(("corrupt", "check"), [("crc", "CRC32"), ("isize", "length (ISIZE)")])
def test_failed_member_is_retracted(
    tmp_path: Path, one_byte_reads: None, corrupt: str, check: str
) -> None:
    items = list(iter_json_lines(three_members(tmp_path, corrupt)))
    assert summary(items) == [
        *oks(1, 1, 3),
        *oks(4, 2, 4),
        ("retract", 4, 7),
        ("file_unreadable", 8),  # member 3 is never read
    ]
    retraction, bad = items[-2:]
    assert isinstance(retraction, Retraction)
    assert retraction.reason == "file_unreadable"
    assert f"gzip member 2 fails its {check} check" in retraction.detail
    assert bad.detail == f"the rest of the file cannot be read ({retraction.detail})"


def test_failed_small_member_is_never_yielded(tmp_path: Path) -> None:
    """With the default reads, a member that fails in the read holding its trailer gives
    none of that read's lines: no retraction, the failure at the member's first line."""
    items = list(iter_json_lines(three_members(tmp_path, "crc")))
    assert summary(items) == [*oks(1, 1, 3), ("file_unreadable", 4)]


def test_single_member_crc_failure(tmp_path: Path, one_byte_reads: None) -> None:
    data = bytearray(gzip.compress(b"\n" + lines_of(1, 5)))  # line 1 is blank
    data[-5] ^= 0x10
    path = tmp_path / "x.jsonl.gz"
    path.write_bytes(bytes(data))
    assert summary(list(iter_json_lines(path))) == [
        *oks(2, 1, 5),
        ("retract", 1, 6),
        ("file_unreadable", 7),
    ]


def test_member_of_bad_lines_only_is_not_retracted(tmp_path: Path, one_byte_reads: None) -> None:
    second = bytearray(gzip.compress(b"{oops\n\n"))
    second[-8] ^= 0xFF
    path = tmp_path / "x.jsonl.gz"
    path.write_bytes(gzip.compress(lines_of(1, 2)) + second)
    assert summary(list(iter_json_lines(path))) == [
        *oks(1, 1, 2),
        ("json_malformed", 3),
        ("file_unreadable", 5),
    ]


@pytest.mark.parametrize("reads", ["one-byte", "default"])
def test_truncated_member(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, reads: str) -> None:
    if reads == "one-byte":
        monkeypatch.setattr(readers, "_READ_CHUNK", 1)
    second = gzip.compress(lines_of(2, 40))
    cut = second[: len(second) * 2 // 3]
    decodable = zlib.decompressobj(wbits=31).decompress(cut)  # what any reader can get out
    n = decodable.count(b"\n")
    assert 0 < n < 40
    path = tmp_path / "x.jsonl.gz"
    path.write_bytes(gzip.compress(lines_of(1, 3)) + cut)
    items = list(iter_json_lines(path))
    assert summary(items) == [
        *oks(1, 1, 3),
        *oks(4, 2, n),
        ("retract", 4, 3 + n),
        ("file_unreadable", 4 + n),
    ]
    assert "EOFError" in items[-1].detail
    assert "gzip member 2 is truncated" in items[-1].detail


def test_truncated_before_a_line_of_the_member(tmp_path: Path) -> None:
    """The member's first line is cut: the failure at that line, nothing to retract."""
    second = gzip.compress(lines_of(2, 3))
    path = tmp_path / "x.jsonl.gz"
    path.write_bytes(gzip.compress(lines_of(1, 2)) + second[:15])
    assert summary(list(iter_json_lines(path))) == [*oks(1, 1, 2), ("file_unreadable", 3)]


def test_good_members_with_blank_lines_and_padding(tmp_path: Path) -> None:
    path = tmp_path / "x.jsonl.gz"
    members = [lines_of(1, 3) + b"\n", b"", b"  \n" + lines_of(2, 2), lines_of(3, 1)]
    path.write_bytes(b"".join(gzip.compress(m) for m in members) + b"\x00" * 16)
    assert summary(list(iter_json_lines(path))) == [*oks(1, 1, 3), *oks(6, 2, 2), *oks(8, 3, 1)]


@pytest.mark.parametrize("reads", [1, 5, 1 << 20])
def test_member_boundary_inside_a_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, reads: int
) -> None:
    monkeypatch.setattr(readers, "_READ_CHUNK", reads)
    data = lines_of(1, 6)
    cuts = [0, 5, 30, 31, 60, len(data)]  # inside lines, and one member of one byte
    members = [gzip.compress(data[a:b]) for a, b in itertools.pairwise(cuts)]
    path = tmp_path / "x.jsonl.gz"
    path.write_bytes(b"".join(members))
    assert summary(list(iter_json_lines(path))) == oks(1, 1, 6)


def test_spanning_line_is_retracted_with_the_failed_member(
    tmp_path: Path, one_byte_reads: None
) -> None:
    """Line 3 starts in member 1 and ends in member 2, which fails: line 3 is retracted."""
    data = lines_of(1, 5)
    cut = data.index(b"\n", data.index(b"\n") + 1) + 4  # 3 bytes into line 3
    second = bytearray(gzip.compress(data[cut:]))
    second[-8] ^= 0xFF
    path = tmp_path / "x.jsonl.gz"
    path.write_bytes(gzip.compress(data[:cut]) + second)
    assert summary(list(iter_json_lines(path))) == [
        *oks(1, 1, 5),
        ("retract", 3, 5),
        ("file_unreadable", 6),
    ]


def test_garbage_after_the_last_member(tmp_path: Path) -> None:
    path = tmp_path / "x.jsonl.gz"
    path.write_bytes(gzip.compress(lines_of(1, 2)) + b"trailing junk\n")
    items = list(iter_json_lines(path))
    assert summary(items) == [*oks(1, 1, 2), ("file_unreadable", 3)]
    assert "gzip member 2 does not start with a gzip header" in items[-1].detail
    assert "junk" not in items[-1].detail


def test_gzip_bomb_is_decompressed_in_bounded_chunks(tmp_path: Path) -> None:
    """32 MB of lines out of a 32 KB member come out one chunk at a time."""
    line = json.dumps(["x" * (64 * 1024)]).encode() + b"\n"
    path = tmp_path / "x.jsonl.gz"
    path.write_bytes(gzip.compress(line * 512, 1))
    assert path.stat().st_size < MB
    tracemalloc.start()
    try:
        count = sum(isinstance(i, JsonLine) for i in iter_json_lines(path))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert count == 512
    assert peak < 6 * MB, peak


# --------------------------------------------------------------------------- parts


def effective(items: list[Any]) -> list[tuple[Any, ...]]:
    """What a consumer keeps: the items, with every line a retraction names marked."""
    out = summary([i for i in items if not isinstance(i, Retraction)])
    for r in (i for i in items if isinstance(i, Retraction)):
        out = [
            ("retracted", o[1]) if o[0] == "ok" and r.first_line <= o[1] <= r.last_line else o
            for o in out
        ]
    return out


def hostile_json_lines(tmp_path: Path) -> dict[str, Path]:
    """Files whose lines, blanks, bad lines and failures are where parts may cut them."""
    files: dict[str, Path] = {}

    def put(name: str, data: bytes) -> None:
        files[name] = tmp_path / name
        files[name].write_bytes(data)

    mixed = b"".join(
        [lines_of(1, 4), b"\n  \n", b"{oops\n", b"\xff\xfe\n", b"[" * 40 + b"\n", lines_of(2, 5)]
    )
    put("plain.jsonl", mixed + b'{"no": "newline"}')
    put("mixed.jsonl.gz", gzip.compress(mixed))
    put("members.jsonl.gz", b"".join(gzip.compress(lines_of(m, 3 + m)) for m in range(4)))
    put("crc.jsonl.gz", three_members(tmp_path, "crc").read_bytes())
    second = gzip.compress(lines_of(2, 40))
    put("truncated.jsonl.gz", gzip.compress(lines_of(1, 3)) + second[: len(second) * 2 // 3])
    put("junk.jsonl.gz", gzip.compress(lines_of(1, 6)) + b"trailing junk\n")
    data = lines_of(1, 5)
    cut = data.index(b"\n", data.index(b"\n") + 1) + 4
    spanning = bytearray(gzip.compress(data[cut:]))
    spanning[-8] ^= 0xFF
    put("spanning.jsonl.gz", gzip.compress(data[:cut]) + spanning)
    return files


@pytest.mark.parametrize("reads", [1, 7, 1 << 20])
def test_parts_of_a_file_together_read_what_one_reader_reads(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, reads: int
) -> None:
    """A big JSON-lines file is read by several scan tasks, each owning the lines that
    start in its slice of the bytes: in part order, their items (records, bad lines,
    the failure, and what each retracts of its own) are exactly one reader's, for every
    number of parts and any size estimate, too small or too large."""
    from tio_data.adapters.base import InputFile

    monkeypatch.setattr(readers, "_READ_CHUNK", reads)
    monkeypatch.setattr(readers, "_OUT_CHUNK", max(reads, 16))
    limit = 30  # the 40 "[" line is too large
    for name, path in hostile_json_lines(tmp_path).items():
        whole = effective(list(iter_json_lines(path, max_line_bytes=limit)))
        assert whole, name
        size = readers.json_lines_size_hint(path)
        for parts, span in itertools.product((2, 3, 5, 9), (size, 1, size // 3, 10 * size)):
            got: list[tuple[Any, ...]] = []
            for k in range(parts):
                f = InputFile("train", path, name, "jsonl", k, parts, span)
                got += effective(
                    list(iter_json_lines(path, max_line_bytes=limit, owns=f.owns_offset))
                )
            assert got == whole, (name, parts, span)


def test_an_unreadable_file_is_reported_by_its_first_part_only(tmp_path: Path) -> None:
    from tio_data.adapters.base import InputFile

    missing = tmp_path / "gone.jsonl"
    items = [
        list(
            iter_json_lines(
                missing, owns=InputFile("train", missing, "x", "jsonl", k, 3, 99).owns_offset
            )
        )
        for k in range(3)
    ]
    assert [summary(i) for i in items] == [[("file_unreadable", 1)], [], []]


def test_the_size_hint_is_the_decompressed_size_of_a_gzip_file(tmp_path: Path) -> None:
    data = lines_of(1, 500)
    gz, plain = tmp_path / "a.jsonl.gz", tmp_path / "a.jsonl"
    gz.write_bytes(gzip.compress(data))
    plain.write_bytes(data)
    assert readers.json_lines_size_hint(gz) == len(data) == readers.json_lines_size_hint(plain)
    assert readers.json_lines_size_hint(tmp_path / "missing") == 0
    bomb = tmp_path / "bomb.jsonl.gz"  # 64 MiB of zeros in ~65 KB: not 1000 parts
    bomb.write_bytes(gzip.compress(b"\0" * (64 << 20)))
    assert readers.json_lines_size_hint(bomb) == 20 * bomb.stat().st_size
    os.mkfifo(tmp_path / "fifo")
    assert readers.json_lines_size_hint(tmp_path / "fifo") == 0  # never opened for reading


# --------------------------------------------------------------------------- parquet


def test_parquet_row_limit(tmp_path: Path) -> None:
    rows = [{"i": i, "s": "x" * (2000 if i in (3, 4, 9) else 10)} for i in range(12)]
    path = tmp_path / "t.parquet"
    pq.write_table(pa.Table.from_pylist(rows), path, row_group_size=5)
    items = list(iter_parquet_rows(path, batch_size=4, max_row_bytes=1000))
    too_large = {3, 4, 9}
    assert [(type(i).__name__, i.row) for i in items] == [
        ("BadItem" if r in too_large else "ParquetRow", r) for r in range(12)
    ]
    assert [i.value for i in items if isinstance(i, ParquetRow)] == [
        rows[r] for r in range(12) if r not in too_large
    ]
    bad = items[3]
    assert isinstance(bad, BadItem)
    assert bad.reason == "record_too_large"
    assert "2008 > 1000" in bad.detail  # 2000 bytes of string + 8 of int64
    # a column not read does not count
    assert all(isinstance(i, ParquetRow) for i in iter_parquet_rows(path, columns=["i"]))


def test_parquet_rows_are_converted_in_runs(tmp_path: Path) -> None:
    """Rows are converted a few at a time (runs of at most max_row_bytes), in order."""
    rows = [{"s": "y" * 300, "n": i} for i in range(10)]
    path = tmp_path / "t.parquet"
    pq.write_table(pa.Table.from_pylist(rows), path)
    items = list(iter_parquet_rows(path, max_row_bytes=1000))
    assert [(i.row, i.value) for i in items] == list(enumerate(rows))


@pytest.mark.parametrize(
    ("array", "sizes"),
    [
        (pa.array(["ab", None, "cde"]), [2, 0, 3]),
        (pa.array([b"ab", b""], pa.large_binary()), [2, 0]),
        (pa.array(["abc", "d"], pa.string_view()), [3, 1]),
        (pa.array([1, None, 3], pa.int32()), [4, 4, 4]),
        (pa.array([True, False]), [1, 1]),
        (pa.array([[1, 2], [], None, [3]], pa.list_(pa.int64())), [16, 0, 0, 8]),
        (pa.array([["ab", "c"], ["defg"]]), [3, 4]),
        (pa.array([[["ab"], ["c", "de"]], [["f"]]]), [5, 1]),
        (pa.array([{"a": "xy", "b": 1}, {"a": None, "b": 2}]), [10, 8]),
        (pa.array([[("k", "vv")]], pa.map_(pa.string(), pa.string())), [3]),
        (pa.array([[1, 2], [3, 4]], pa.list_(pa.int16(), 2)), [4, 4]),
        (pa.array(["aaa", "b", "aaa"]).dictionary_encode(), [3, 1, 3]),
        (pa.array([None, None]), [0, 0]),
    ],
)
def test_value_size_estimate(array: pa.Array, sizes: list[int]) -> None:
    assert readers._value_sizes(array).tolist() == sizes
    if len(array) > 1:  # slices count only their own values
        assert readers._value_sizes(array.slice(1)).tolist() == sizes[1:]


def test_parquet_value_python_cannot_represent(tmp_path: Path) -> None:
    table = pa.table({"d": pa.array([0, 2**31 - 1, 1], pa.date32()), "i": [0, 1, 2]})
    path = tmp_path / "t.parquet"
    pq.write_table(table, path)
    assert summary(list(iter_parquet_rows(path))) == [
        ("ok-row", 0, {"d": table["d"][0].as_py(), "i": 0}),
        ("record_invalid", 1),
        ("ok-row", 2, {"d": table["d"][2].as_py(), "i": 2}),
    ]


def test_parquet_columns(tmp_path: Path) -> None:
    path = tmp_path / "t.parquet"
    pq.write_table(pa.table({"a": [1], "b": ["x"]}), path)
    assert parquet_columns(path) == ["a", "b"]
    path.write_bytes(b"not parquet")
    with pytest.raises(pa.ArrowException):
        parquet_columns(path)
