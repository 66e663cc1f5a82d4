"""The streaming reader of one big JSON document: items one at a time with their index,
never an exception on bad input, bounded nesting and item size."""

from __future__ import annotations

import json
import os
import threading
import time
import tracemalloc
from functools import partial
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tio_data.errors import InputDriftError
from tio_data.io.json_documents import (
    MAX_DEPTH,
    BadJsonItem,
    JsonItem,
    SkippedJsonItem,
    iter_json_items,
)
from tio_data.io.readers import BadItem
from tio_data.io.safe_io import LastFileMemo


def summary(items: list) -> list[tuple]:
    return [
        ("ok", i.index, i.value) if isinstance(i, JsonItem) else (i.reason, i.row) for i in items
    ]


def test_items_at_a_path_with_their_index(tmp_path: Path) -> None:
    doc = {
        "version": "1.0",
        "data": {"questions": ["q0", "q1"], "dialogs": [{"a": 1}, {"a": [2.5]}]},
    }
    path = tmp_path / "d.json"
    path.write_text(json.dumps(doc, indent=1))
    assert summary(list(iter_json_items(path, "data.questions.item"))) == [
        ("ok", 0, "q0"),
        ("ok", 1, "q1"),
    ]
    assert summary(list(iter_json_items(path, "data.dialogs.item"))) == [
        ("ok", 0, {"a": 1}),
        ("ok", 1, {"a": [2.5]}),
    ]
    path.write_text(json.dumps([[1, [2]], {"x": {"y": [3]}}, "s", None]))
    assert [i.value for i in iter_json_items(path, "item")] == [
        [1, [2]],
        {"x": {"y": [3]}},
        "s",
        None,
    ]


def test_a_document_cut_short_ends_with_one_bad_item_at_the_next_index(tmp_path: Path) -> None:
    path = tmp_path / "d.json"
    path.write_text(json.dumps([{"n": i} for i in range(5)])[:-12])
    items = list(iter_json_items(path, "item"))
    assert all(isinstance(i, JsonItem) for i in items[:-1])
    assert (items[-1].reason, items[-1].row) == ("file_unreadable", len(items) - 1)
    path.write_text("{not json")
    (bad,) = iter_json_items(path, "item")
    assert isinstance(bad, BadItem) and bad.row == 0


@pytest.mark.slow
def test_deep_nesting_is_refused_without_exhausting_memory(tmp_path: Path) -> None:
    path = tmp_path / "deep.json"
    path.write_text("[" + "[" * 100_000)
    tracemalloc.start()
    items = list(iter_json_items(path, "item"))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert summary(items) == [("json_malformed", 0)]
    assert str(MAX_DEPTH) in items[0].detail
    assert peak < 20 << 20


def test_an_item_over_the_limit_is_record_too_large(tmp_path: Path) -> None:
    path = tmp_path / "d.json"
    path.write_text(json.dumps(["small", "x" * 400_000, "small again"]))
    got = summary(list(iter_json_items(path, "item", max_item_bytes=100_000)))
    assert got == [("ok", 0, "small"), ("record_too_large", 1), ("ok", 2, "small again")]


def test_what_is_not_a_regular_file_is_one_bad_item_and_never_blocks(tmp_path: Path) -> None:
    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)
    out: list = []
    t = threading.Thread(target=lambda: out.extend(iter_json_items(fifo, "item")), daemon=True)
    t.start()
    t.join(timeout=10)
    assert not t.is_alive()
    for items in (
        out,
        list(iter_json_items(tmp_path, "item")),
        list(iter_json_items(Path("/dev/zero"), "item")),
    ):
        assert summary(items) == [("file_unreadable", 0)]
    gz = tmp_path / "d.json.gz"
    gz.write_bytes(b"\x1f\x8b\x08\x00rest")
    assert summary(list(iter_json_items(gz, "item"))) == [("file_unreadable", 0)]


def test_details_never_quote_the_document(tmp_path: Path) -> None:
    path = tmp_path / "d.json"
    path.write_text('[{"secret": "SECRET-TOKEN"}, {"secret": SECRET-TOKEN}]')
    items = list(iter_json_items(path, "item"))
    assert isinstance(items[-1], BadItem)
    assert "SECRET" not in items[-1].detail


def test_several_arrays_in_one_pass_and_sizes_measured_per_item(tmp_path: Path) -> None:
    """Two arrays read in one pass, in document order (VisDial puts its lists before or
    after the dialogs); an item's size never includes what came before it in the file."""
    path = tmp_path / "d.json"
    doc = {"data": {"dialogs": [{"n": "x" * 200_000}, {"n": 1}], "questions": ["q0", "q1"]}}
    path.write_text(json.dumps(doc))
    got = list(
        iter_json_items(path, ("data.questions.item", "data.dialogs.item"), max_item_bytes=100_000)
    )
    assert [
        (getattr(i, "prefix", None), i.row if isinstance(i, BadItem) else i.index) for i in got
    ] == [
        ("data.dialogs.item", 0),  # a bad item names its array
        ("data.dialogs.item", 1),
        ("data.questions.item", 0),
        ("data.questions.item", 1),
    ]
    assert got[0].reason == "record_too_large"


# ------------------------------------------------------------------ the byte-level splitter

_leaves = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(1 << 63), max_value=(1 << 63) - 1)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(alphabet=st.characters(exclude_categories=["Cs"]), max_size=12)
)
_values = st.recursive(
    _leaves,
    lambda inner: st.lists(inner, max_size=4)
    | st.dictionaries(st.text(alphabet='ab"\\[]{}:, ', max_size=3), inner, max_size=4),
    max_leaves=20,
)


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    items=st.lists(_values, max_size=6),
    before=st.dictionaries(st.sampled_from(["x", "y", "da", "[]"]), _values, max_size=2),
    indent=st.sampled_from([None, 0, 2]),
    ascii_only=st.booleans(),
    chunk=st.sampled_from([1, 2, 7, 64, 1 << 20]),
)
def test_items_equal_json_loads_at_every_chunk_size(
    tmp_path_factory: pytest.TempPathFactory,
    items: list,
    before: dict,
    indent: int | None,
    ascii_only: bool,
    chunk: int,
) -> None:
    """For any document json.dumps writes, the items are json.loads(doc)[...]'s, whatever
    the read size (1 and 7 cut every token), for a top-level list and a nested path with
    other values (skipped whole) before and after it."""
    path = tmp_path_factory.mktemp("prop") / "d.json"
    dump = partial(json.dumps, indent=indent, ensure_ascii=ascii_only)
    path.write_text(dump(items), encoding="utf-8")
    got = list(iter_json_items(path, "item", chunk=chunk))
    assert [(i.index, i.value) for i in got] == list(enumerate(json.loads(dump(items))))
    doc = {**before, "data": {"pre": before, "dialogs": items, "post": [before]}, "z": before}
    path.write_text(dump(doc), encoding="utf-8")
    got = list(iter_json_items(path, ("data.dialogs.item", "z"), chunk=chunk))
    assert all(isinstance(i, JsonItem) for i in got)
    want = [("data.dialogs.item", i, v) for i, v in enumerate(json.loads(dump(items)))]
    assert [(i.prefix, i.index, i.value) for i in got] == [*want, ("z", 0, before)]
    # a scan part's share: the others' items are skipped, not parsed, at the same indexes
    got = list(iter_json_items(path, "data.dialogs.item", chunk=chunk, owns=lambda i: i % 2))
    assert [
        (i.index, None if isinstance(i, SkippedJsonItem) else i.value) for i in got
    ] == [(i, v if i % 2 else None) for _, i, v in want]
    assert all(isinstance(i, SkippedJsonItem) == (i.index % 2 == 0) for i in got)


@pytest.mark.parametrize("chunk", [1, 7, 1 << 20])
def test_one_bad_value_is_its_items_reject_and_the_rest_is_read(
    tmp_path: Path, chunk: int
) -> None:
    """Numbers out of int64/double range, lone surrogates, NaN, bad UTF-8, broken JSON and
    too deep nesting inside an item: that item's reject; every other item is read."""
    bad = [
        (b'{"n": 9223372036854775808}', "number_out_of_range"),
        (b'{"n": -9223372036854775809}', "number_out_of_range"),
        (b'{"n": 1e400}', "number_out_of_range"),
        (b'{"n": -1' + b"0" * 400 + b".5}", "number_out_of_range"),
        (b'{"n": 1' + b"0" * 5000 + b"}", "number_out_of_range"),
        (b'{"t": "what is \\ud800 the biggest"}', "text_invalid"),
        (b'{"\\udc80": 1}', "text_invalid"),
        (b'{"n": NaN}', "json_malformed"),
        (b'{"n": 1 2}', "json_malformed"),
        (b'{"t": "\xff\xfe"}', "utf8_invalid"),
        (b"[" * (MAX_DEPTH + 5) + b"]" * (MAX_DEPTH + 5), "json_malformed"),
    ]
    good = [
        b'{"n": 9223372036854775807, "m": -9223372036854775808}',
        b'{"t": "\\ud83d\\ude00 \\\\ud800", "f": 1.7e308, "e": 1e-400}',
    ]
    path = tmp_path / "d.json"
    path.write_bytes(b"[" + b",\n".join([*good, *(b for b, _ in bad), *good]) + b"]")
    got = list(iter_json_items(path, "item", chunk=chunk))
    assert summary(got) == [
        ("ok", 0, {"n": (1 << 63) - 1, "m": -(1 << 63)}),
        ("ok", 1, {"t": "\U0001f600 \\ud800", "f": 1.7e308, "e": 0.0}),
        *[(reason, 2 + k) for k, (_, reason) in enumerate(bad)],
        ("ok", 2 + len(bad), {"n": (1 << 63) - 1, "m": -(1 << 63)}),
        ("ok", 3 + len(bad), {"t": "\U0001f600 \\ud800", "f": 1.7e308, "e": 0.0}),
    ]
    # the refused item keeps its value (an adapter can still tell which image it was on)
    assert got[2].value == {"n": 1 << 63} and got[7].value == {"t": "what is \ud800 the biggest"}
    assert all(b"\xff" not in i.detail.encode() for i in got if isinstance(i, BadItem))


def test_an_item_over_the_limit_is_never_held(tmp_path: Path) -> None:
    """A 40 MB item with a 1 MB limit: refused from its span, memory bounded by the limit
    plus one read (tracemalloc's peak), the items after it read."""
    path = tmp_path / "d.json"
    with path.open("wb") as fh:
        fh.write(b'[{"a": 1}, {"segmentation": [[')
        fh.write(b"1.5, " * 8_000_000)
        fh.write(b'0]], "s": "' + b"x" * 1_000_000 + b'"}, {"a": 2}]')
    tracemalloc.start()
    got = summary(list(iter_json_items(path, "item", max_item_bytes=1 << 20)))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert got == [("ok", 0, {"a": 1}), ("record_too_large", 1), ("ok", 2, {"a": 2})]
    assert peak < 6 << 20


@pytest.mark.slow
def test_a_long_string_is_split_in_linear_time(tmp_path: Path) -> None:
    """A 64 MB string item read in 1 KiB reads: each read resumes the string where the
    previous one stopped (the old reader re-lexed it on every read: quadratic)."""
    path = tmp_path / "d.json"
    path.write_bytes(b'[{"v": "' + b"ab\\n" * (16 << 20) + b'"}]')
    start = time.process_time()
    (item,) = iter_json_items(path, "item", max_item_bytes=1 << 30, chunk=1024)
    assert isinstance(item, JsonItem) and len(item.value["v"]) == 48 << 20
    assert time.process_time() - start < 30  # quadratic would be hours; linear is ~1 s


def test_a_document_broken_at_its_first_item_says_so(tmp_path: Path) -> None:
    path = tmp_path / "d.json"
    for text, where in [
        ('[{"a": 1', "before the first item"),
        ('{"annotations": [{"a": 1}, {"a": 2}', "after item 1 of annotations"),
        ('{"annotations": [{"a": 1}] "x": 2}', "after item 0 of annotations"),
    ]:
        path.write_text(text)
        prefix = "annotations.item" if "annotations" in text else "item"
        bad = list(iter_json_items(path, prefix))[-1]
        assert isinstance(bad, BadJsonItem) and bad.reason == "file_unreadable", bad
        assert bad.prefix is None and where in bad.detail and "-1" not in bad.detail


def test_a_bom_is_read_and_outside_values_are_checked(tmp_path: Path) -> None:
    path = tmp_path / "d.json"
    path.write_bytes(b'\xef\xbb\xbf{"v": 1, "annotations": [1, 2]}')
    assert summary(list(iter_json_items(path, "annotations.item"))) == [
        ("ok", 0, 1),
        ("ok", 1, 2),
    ]
    for text in ['{"v": tru, "annotations": []}', '{"annotations": [1,]}', "[1] [2]", "[1}"]:
        path.write_text(text)
        assert list(iter_json_items(path, "annotations.item"))[-1].reason == "file_unreadable"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"annotations": {"0": {"image_id": "1"}}}', "annotations is an object, not an array"),
        ('{"annotations": "none"}', "annotations is a string, not an array"),
        ('{"images": []}', "the document has no array at annotations"),
        ('{"x": {"annotations": []}}', "the document has no array at annotations"),
    ],
)
def test_no_array_at_the_path_is_a_drift(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "d.json"
    path.write_text(text)
    with pytest.raises(InputDriftError, match=f"^the/rel.json: {message}$"):
        list(iter_json_items(path, "annotations.item", name="the/rel.json"))
    path.write_text('{"annotations": []}')
    assert list(iter_json_items(path, "annotations.item")) == []


@pytest.mark.parametrize("chunk", [1, 7, 1 << 20])
def test_the_items_another_part_owns_are_skipped_whatever_they_hold(
    tmp_path: Path, chunk: int
) -> None:
    """A bad item another part owns is that part's to report: skipped here, not parsed;
    a document broken after it is still every part's one bad item, at its position."""
    path = tmp_path / "d.json"
    path.write_bytes(b'[{"a": 1}, {"n": 1e400}, {"t": "\\ud800"}, {"a": [[[[2]]]]}, {"cut": ')
    mine = list(iter_json_items(path, "item", chunk=chunk, owns=lambda i: i in (0, 3)))
    assert [type(i).__name__ for i in mine] == [
        "JsonItem", "SkippedJsonItem", "SkippedJsonItem", "JsonItem", "BadJsonItem"
    ]
    assert mine[3].value == {"a": [[[[2]]]]} and (mine[4].row, mine[4].prefix) == (4, None)
    theirs = list(iter_json_items(path, "item", chunk=chunk, owns=lambda i: i in (1, 2)))
    assert [(type(i).__name__, getattr(i, "reason", None)) for i in theirs] == [
        ("SkippedJsonItem", None),
        ("BadJsonItem", "number_out_of_range"),
        ("BadJsonItem", "text_invalid"),
        ("SkippedJsonItem", None),
        ("BadJsonItem", mine[4].reason),
    ]


def test_a_file_memo_computes_once_per_file_identity(tmp_path: Path) -> None:
    """Two reads of an unchanged file compute once; an edit (another size or mtime), another
    file or another extra key computes again; a file written just now is not kept."""
    a, b = tmp_path / "a", tmp_path / "b"
    a.write_text("one")
    b.write_text("two")
    old = time.time() - 60
    os.utime(a, (old, old))
    os.utime(b, (old, old))
    memo: LastFileMemo[str] = LastFileMemo()
    calls: list[str] = []

    def compute(path: Path) -> str:
        calls.append(path.name)
        return path.read_text()

    assert memo.get(a, 1, lambda: compute(a)) == "one"
    assert memo.get(a, 1, lambda: compute(a)) == "one"
    assert memo.get(a, 2, lambda: compute(a)) == "one"
    assert memo.get(b, 2, lambda: compute(b)) == "two"
    assert calls == ["a", "a", "b"]
    b.write_text("three")  # racy: kept by no one
    assert memo.get(b, 2, lambda: compute(b)) == "three"
    assert memo.get(b, 2, lambda: compute(b)) == "three"
    assert calls == ["a", "a", "b", "b", "b"]
    assert memo.get(tmp_path / "missing", 2, lambda: "computed") == "computed"
