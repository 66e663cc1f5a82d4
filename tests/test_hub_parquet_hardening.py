"""The hub parquet layouts (GuessWhat?! ``jxu124/guesswhat``, InViG ``jxu124/invig``)
attacked through the CLI: a parquet file whose rows hold non-UTF-8 strings, nulls
everywhere, nested nulls, huge strings and lists (over ``limits.max_record_bytes``),
inf/nan boxes, a corrupt row group, or whose columns have the wrong types. Each bad row
is a reject at its row with its reason and the rest of the file is read; a file whose
schema is not the layout stops the build with one ``error:`` line (the schema-drift rule,
``limits.max_invalid_share``). Unit tests of :func:`tio_data.io.readers.iter_parquet_rows`
pin the reader's side.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from cli_runs import MAX_RSS_MIB, cli_build

from tio_data.io.readers import BadItem, ParquetRow, iter_parquet_rows

REPO = Path(__file__).resolve().parents[1]
GW = "variants/guesswhat-hub/data/train-00000-of-00001.parquet"
MAX_RECORD_BYTES = 300_000


def build(src: Path, tmp: Path) -> subprocess.CompletedProcess[str]:
    """ivg.yaml over the hub layouts, every record drawn, a small record limit."""
    text = (REPO / "recipes" / "ivg.yaml").read_text()
    text = text.replace("path: guesswhat\n", "path: variants/guesswhat-hub\n")
    text = text.replace("path: invig\n", "path: variants/invig-hub-v3\n")
    text = text.replace("round_total_to: 512", "round_total_to: 1")
    text += f"limits:\n  max_record_bytes: {MAX_RECORD_BYTES}\n"
    recipe = tmp / "hub.yaml"
    recipe.write_text(text)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    result = cli_build(recipe, src, tmp / "out", workers=None, env=env)
    assert result.max_rss_mib < MAX_RSS_MIB
    return result.proc


def copy_sources(demo_sources: Path, tmp: Path) -> Path:
    src = tmp / "src"
    shutil.copytree(demo_sources, src, symlinks=True)
    return src


def rejects(tmp: Path) -> dict[int, dict[str, Any]]:
    """The rejects of the planted file, by row."""
    lines = (tmp / "out" / "rejects.jsonl").read_text().splitlines()
    found = [json.loads(line) for line in lines]
    return {r["row"]: r for r in found if r["file"] == GW}


def not_utf8(values: list[bytes]) -> pa.Array:
    """A string column holding bytes that are not UTF-8 (parquet writers do not check)."""
    binary = pa.array(values, pa.binary())
    return pa.Array.from_buffers(pa.string(), len(values), binary.buffers())


@pytest.mark.slow
def test_hostile_rows_are_rejected_at_their_row(demo_sources: Path, tmp_path: Path) -> None:
    src = copy_sources(demo_sources, tmp_path)
    path = src / GW
    table = pq.read_table(path)
    rows = table.to_pylist()
    n = len(rows)
    # successful games (the recipe's status filter would reject the others first)
    ok = [i for i, r in enumerate(rows) if json.loads(r["raw_info"])["status"] == "success"]
    utf8, box, nested, nulls, string, lst = ok[1:7]
    raw_info = [r["raw_info"].encode() for r in rows]
    raw_info[utf8] = b'{"id": 1, "image": "\xff\xfe"}'
    rows[box]["bbox"] = [float("inf"), float("nan"), 1.0, 2.0]
    rows[nested]["dialog"] = [[None, None]]
    rows[nulls] = dict.fromkeys(rows[nulls])
    rows[string]["raw_objects"] = "x" * (10 * MAX_RECORD_BYTES)  # 10x the limit
    rows[lst]["dialog"] = [["is it a cup?", "No"]] * 100_000
    planted = pa.Table.from_pylist(rows, schema=table.schema)
    i = planted.schema.get_field_index("raw_info")
    planted = planted.set_column(i, "raw_info", not_utf8(raw_info))
    assert planted.column("raw_info").null_count == 0  # the nulls row keeps its bytes
    pq.write_table(planted, path)

    proc = build(src, tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = {row: r["reason"] for row, r in rejects(tmp_path).items()}
    assert got[utf8] == "utf8_invalid"
    assert got[box] == "box_inconsistent"  # checked against the object's COCO box first
    assert got[nested] in {"utterance_empty", "record_invalid", "dialog_malformed"}
    assert got[nulls] == "record_invalid"
    assert got[string] == "record_too_large"
    assert got[lst] == "record_too_large"
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    read = sum(i["read"] for i in manifest["inputs"] if i["file"] == GW)
    assert read == n  # every row read: the bad ones as rejects, the rest used or drawn


@pytest.mark.slow
def test_wrong_column_types_stop_the_build(demo_sources: Path, tmp_path: Path) -> None:
    src = copy_sources(demo_sources, tmp_path)
    path = src / GW
    n = pq.read_metadata(path).num_rows
    columns = {name: pa.array([7] * n, pa.int64()) for name in pq.read_schema(path).names}
    pq.write_table(pa.table(columns), path)
    proc = build(src, tmp_path)
    assert proc.returncode == 2, proc.stdout[-2000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert lines[0].startswith("error:") and GW in " ".join(lines), proc.stderr[-2000:]
    assert not (tmp_path / "out" / "manifest.json").exists()


@pytest.mark.slow
def test_corrupt_row_group_loses_only_itself(demo_sources: Path, tmp_path: Path) -> None:
    src = copy_sources(demo_sources, tmp_path)
    path = src / GW
    table = pq.read_table(path)
    pq.write_table(table, path, row_group_size=40, compression="none")
    corrupt_page(path, table.column("raw_objects")[50].as_py())
    proc = build(src, tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    found = rejects(tmp_path)
    assert found[40]["reason"] == "file_unreadable"
    assert "row group 1 (rows 40..79)" in found[40]["detail"]
    assert not any(40 < row < 80 for row in found)
    used = [s for s in read_record_ids(tmp_path) if s.startswith("guesswhat")]
    assert used  # rows 0..39 and 80.. are read


def corrupt_page(path: Path, text: str) -> None:
    """Overwrite bytes inside the (uncompressed) page holding ``text``."""
    data = bytearray(path.read_bytes())
    at = data.index(text.encode()[:60])
    data[at - 48 : at + 8] = b"\xff" * 56
    path.write_bytes(bytes(data))


def read_record_ids(tmp: Path) -> list[str]:
    out = tmp / "out"
    ids = []
    for p in sorted(out.glob("*.parquet")):
        t = pq.read_table(p, columns=["source", "record_id"]).to_pylist()
        ids += [f"{r['source']}/{r['record_id']}" for r in t]
    return ids


# --------------------------------------------------------------------------- the reader


def rows_of(path: Path, **kw: Any) -> list[ParquetRow | BadItem]:
    return list(iter_parquet_rows(path, **kw))


def test_reader_non_utf8_string_is_utf8_invalid_at_its_row(tmp_path: Path) -> None:
    path = tmp_path / "t.parquet"
    pq.write_table(pa.table({"s": not_utf8([b"ok", b"\xff bad", b"fine"])}), path)
    items = rows_of(path)
    assert [type(i).__name__ for i in items] == ["ParquetRow", "BadItem", "ParquetRow"]
    assert items[1] == BadItem("utf8_invalid", "a string value is not valid UTF-8", row=1)


def test_reader_uint64_above_int64_is_read_exactly(tmp_path: Path) -> None:
    path = tmp_path / "t.parquet"
    pq.write_table(pa.table({"u": pa.array([1, 2**64 - 1], pa.uint64())}), path)
    assert [i.value["u"] for i in rows_of(path)] == [1, 2**64 - 1]  # type: ignore[union-attr]


def test_reader_huge_string_is_refused_by_its_arrow_size(tmp_path: Path) -> None:
    path = tmp_path / "t.parquet"
    pq.write_table(pa.table({"s": ["a", "x" * 1_000_000, "b"]}), path)
    items = rows_of(path, max_row_bytes=100_000)
    assert isinstance(items[1], BadItem) and items[1].reason == "record_too_large"
    assert [i.value["s"] for i in (items[0], items[2])] == ["a", "b"]  # type: ignore[union-attr]


def test_reader_corrupt_row_group_then_the_next_groups(tmp_path: Path) -> None:
    path = tmp_path / "t.parquet"
    pq.write_table(
        pa.table({"s": [f"row{i:03d}" * 40 for i in range(300)]}),
        path,
        row_group_size=100,
        compression="none",
    )
    corrupt_page(path, "row150" * 10)
    items = rows_of(path)
    bad = [i for i in items if isinstance(i, BadItem)]
    assert len(bad) == 1 and bad[0].reason == "file_unreadable" and bad[0].row == 100
    good = [i.row for i in items if isinstance(i, ParquetRow)]
    assert good == [*range(100), *range(200, 300)]


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="os.mkfifo unavailable")
def test_reader_fifo_is_file_unreadable_without_waiting(tmp_path: Path) -> None:
    path = tmp_path / "t.parquet"
    os.mkfifo(path)
    (item,) = rows_of(path)
    assert isinstance(item, BadItem) and item.reason == "file_unreadable" and item.row == 0
