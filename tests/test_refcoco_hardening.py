"""RefCOCO (and COCO instances) under attack, through the CLI: refs pickles that would
build too much (millions of objects, a memo index of 2**30, one sentence referenced
millions of times), integers beyond int64 (a ref id of 10**5000, a COCO image id of
2**63 - 1) and the hub parquet layout with float and huge ids. Each ends as the reject
of its file or record with its reason, the build stays under 1 GB of peak RSS, and
nothing prints a traceback."""

from __future__ import annotations

import json
import pickle
import struct
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from cli_runs import MAX_RSS_MIB, cli_build, trimmed_recipe
from test_hostile import check_outputs
from test_leakage_unknown_images import REFS, copy_demo, first_ref, rejects_of, write_refs

from tio_data.adapters.refcoco import MAX_REF_VALUES, MAX_REFS_OBJECTS, load_refs

pytestmark = pytest.mark.slow  # builds, runs or servers: not in scripts/test.sh --quick

HUB = "variants/refcoco-hub"
HUB_RECIPE = "sources:\n  refcoco: {adapter: refcoco, path: variants/refcoco-hub}\n"


def build_refcoco(src: Path, tmp: Path, extra: str = "") -> tuple[Path, Any]:
    """A build of RefCOCO with a LLaVA file beside it (so that the train split has samples
    whatever RefCOCO gives)."""
    recipe = trimmed_recipe(tmp, {"refcoco", "llava_conversation_58k"}, extra)
    run = cli_build(recipe, src, tmp / "out")
    assert run.max_rss_mib < MAX_RSS_MIB, run.max_rss_mib
    return tmp / "out", run


def test_refs_pickle_of_millions_of_empty_dicts_is_refused_while_parsing(
    demo_sources: Path, tmp_path: Path
) -> None:
    """Twice the object limit in EMPTY_DICT opcodes (one byte each: a 12 MB file that the
    C unpickler would turn into 12M dicts); refused after the limit, never built. The
    file's evaluation refs are then unknown: the default stops the build, ``warn`` goes on."""
    src = copy_demo(demo_sources, tmp_path)
    n = 2 * MAX_REFS_OBJECTS
    (src / REFS).write_bytes(b"\x80\x02](" + b"}" * n + b"e.")
    (tmp_path / "strict").mkdir()
    _, strict = build_refcoco(src, tmp_path / "strict")
    assert strict.proc.returncode == 2
    assert f"{REFS} row 0, split unknown" in strict.error_lines[0]
    out, run = build_refcoco(src, tmp_path, "unknown_evaluation_images: warn\n")
    assert run.proc.returncode == 0, run.proc.stderr[-2000:]
    (reject,) = rejects_of(out, REFS)
    assert (reject["reason"], reject["row"]) == ("file_unreadable", 0)
    assert f"more than {MAX_REFS_OBJECTS:,} objects" in reject["detail"]
    check_outputs(out)


def test_refs_pickle_with_a_huge_memo_index_is_read_in_bounded_memory(
    demo_sources: Path, tmp_path: Path
) -> None:
    """A LONG_BINPUT at index 2**30 (5 bytes) makes the C unpickler allocate and clear an
    8 GB memo; the bounded one keeps a dict, and the refs after it read as usual."""
    src = copy_demo(demo_sources, tmp_path)
    good = (src / REFS).read_bytes()
    assert good[:2] == b"\x80\x02"
    (src / REFS).write_bytes(good[:2] + b"Nr" + struct.pack("<I", 1 << 30) + b"0" + good[2:])
    assert load_refs(src / REFS) == pickle.loads(good)
    out, run = build_refcoco(src, tmp_path)
    assert run.proc.returncode == 0, run.proc.stderr[-2000:]
    assert not [r for r in rejects_of(out, REFS) if r["reason"] == "file_unreadable"]
    assert check_outputs(out).manifest["sources"]["refcoco"]["used"] > 0


def test_ref_holding_one_sentence_three_million_times_is_too_large(
    demo_sources: Path, tmp_path: Path
) -> None:
    """A 6 MB pickle (the memo shares the sentence) that used to write a 111 MB sample:
    the ref is ``record_too_large`` by its length alone; the other refs are used."""
    src = copy_demo(demo_sources, tmp_path)
    refs = load_refs(src / REFS)
    row, ref = first_ref(refs, "train")
    ref["sentences"] = [ref["sentences"][0]] * 3_000_000
    write_refs(src, refs)
    assert (src / REFS).stat().st_size < 8 << 20
    out, run = build_refcoco(src, tmp_path)
    assert run.proc.returncode == 0, run.proc.stderr[-2000:]
    (reject,) = [r for r in rejects_of(out, REFS) if r["row"] == row]
    assert reject["reason"] == "record_too_large"
    assert f"more than {MAX_REF_VALUES:,} values" in reject["detail"]
    o = check_outputs(out)
    assert not o.of("refcoco", str(ref["ref_id"]))
    assert max(len(json.dumps(s.json)) for s in o.samples) < 1 << 20
    assert o.manifest["sources"]["refcoco"]["used"] > 0


def test_integers_beyond_int64_in_a_ref_are_number_out_of_range(
    demo_sources: Path, tmp_path: Path
) -> None:
    """A ref id of 10**5000 (which ``str`` refuses to print), a category id of 2**64 and
    an ann id of 2**63: each that ref's ``number_out_of_range``, never a traceback."""
    src = copy_demo(demo_sources, tmp_path)
    refs = load_refs(src / REFS)
    train = [i for i, r in enumerate(refs) if r["split"] == "train"][:3]
    refs[train[0]]["ref_id"] = 10**5000
    refs[train[1]]["category_id"] = 2**64
    refs[train[2]]["ann_id"] = 2**63
    write_refs(src, refs)
    out, run = build_refcoco(src, tmp_path)
    assert run.proc.returncode == 0, run.proc.stderr[-2000:]
    by_row = {r["row"]: r for r in rejects_of(out, REFS)}
    for row in train:
        assert by_row[row]["reason"] == "number_out_of_range", by_row.get(row)
    assert by_row[train[0]]["record_id"] is None  # an id that does not print is not quoted
    check_outputs(out)


def test_coco_image_id_of_int64_max_is_a_reject_with_its_reason(
    demo_sources: Path, tmp_path: Path
) -> None:
    """Its annotation used to be lost (``image_id + 1`` is not an int64): now the image
    gets its annotations and is ``image_missing`` (there is no such photo)."""
    src = copy_demo(demo_sources, tmp_path)
    path = src / "coco" / "annotations" / "instances_train2014.json"
    doc = json.loads(path.read_text())
    big = 2**63 - 1
    doc["images"].append({**doc["images"][0], "id": big, "file_name": "x.jpg"})
    doc["annotations"].append({**doc["annotations"][0], "id": 2**62, "image_id": big})
    path.write_text(json.dumps(doc))
    extra = "sources:\n  coco: {adapter: coco_instances, path: coco/annotations}\n"
    recipe = trimmed_recipe(tmp_path, {"llava_conversation_58k"}, extra)
    run = cli_build(recipe, src, tmp_path / "out")
    assert run.proc.returncode == 0, run.proc.stderr[-2000:]
    rejects = rejects_of(tmp_path / "out", "coco/annotations/instances_train2014.json")
    (reject,) = [r for r in rejects if r["row"] == len(doc["images"]) - 1]
    assert reject["reason"] == "image_missing", reject
    assert reject["image_id"] == f"coco.{big}"


# --------------------------------------------------------------------------- hub parquet


def rewrite_hub(src: Path, split: str, change: dict[str, pa.Array | list[Any]]) -> int:
    """Replace columns of the hub file of ``split``; returns its number of rows."""
    path = next((src / HUB / "data").glob(f"{split}-*.parquet"))
    table = pq.read_table(path)
    for name, values in change.items():
        column = values if isinstance(values, pa.Array) else pa.array(values)
        table = table.set_column(table.schema.get_field_index(name), name, column)
    pq.write_table(table, path)
    return table.num_rows


def hub_rejects(out: Path, split: str) -> list[dict[str, Any]]:
    return [r for r in rejects_of(out, f"{HUB}/data/{split}-00000-of-00001.parquet")]


def test_hub_testa_with_float_image_ids_keeps_every_image_out_of_train(
    demo_sources: Path, tmp_path: Path
) -> None:
    """A testA file whose image_id column is float64: every row is rejected, each with its
    image (read leniently), so every one stays an evaluation image."""
    src = copy_demo(demo_sources, tmp_path)
    path = next((src / HUB / "data").glob("testA-*.parquet"))
    ids = pq.read_table(path).column("image_id").to_pylist()
    rewrite_hub(src, "testA", {"image_id": pa.array([float(i) for i in ids], pa.float64())})
    out, run = build_refcoco(src, tmp_path, HUB_RECIPE)
    assert run.proc.returncode == 0, run.proc.stderr[-2000:]
    rejects = hub_rejects(out, "testA")
    assert len(rejects) == len(ids)
    assert {r["reason"] for r in rejects} == {"record_invalid"}
    assert [r["image_id"] for r in rejects] == [f"coco.{i}" for i in ids]
    evaluation = set(check_outputs(out).evaluation["image_ids"])
    assert {f"coco.{i}" for i in ids} <= evaluation


def test_hub_huge_ids_and_a_huge_row_are_their_rows_rejects(
    demo_sources: Path, tmp_path: Path
) -> None:
    """A uint64 ref id beyond int64 and a row over limits.max_record_bytes (a 17 MiB
    sentence; the limit is 16 MiB): each that row's reject, the other rows used."""
    src = copy_demo(demo_sources, tmp_path)
    path = next((src / HUB / "data").glob("train-*.parquet"))
    table = pq.read_table(path)
    ref_ids = [2**64 - 1, *table.column("ref_id").to_pylist()[1:]]
    sentences = table.column("sentences").to_pylist()
    sentences[1] = [{**sentences[1][0], "sent": "x" * (17 << 20)}]
    rewrite_hub(
        src,
        "train",
        {
            "ref_id": pa.array(ref_ids, pa.uint64()),
            "sentences": pa.array(sentences, table.schema.field("sentences").type),
        },
    )
    out, run = build_refcoco(src, tmp_path, HUB_RECIPE)
    assert run.proc.returncode == 0, run.proc.stderr[-2000:]
    by_row = {r["row"]: r["reason"] for r in hub_rejects(out, "train")}
    assert by_row[0] == "number_out_of_range"
    assert by_row[1] == "record_too_large"
    assert check_outputs(out).manifest["sources"]["refcoco"]["used"] > 0
