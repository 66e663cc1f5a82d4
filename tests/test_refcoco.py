"""Tests of the RefCOCO family: the restricted refs unpickler, the ``refcoco`` adapter (refer
layout and hub copy) on the demo trees and on the quoted real records, the two tasks
(golden strings written from spec §2-§4), and an end-to-end build with leakage control."""

from __future__ import annotations

import copyreg
import json
import os
import pickle
import random
import re
import shutil
from collections import Counter
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from tio_data.adapters import get_adapter, tasks_of
from tio_data.adapters.base import Adapter, ReadContext, SourceNotFoundError
from tio_data.adapters.refcoco import (
    MAX_REFS_BYTES,
    UNREADABLE,
    RefsUnreadableError,
    load_refs,
)
from tio_data.config.recipe import SourceSpec
from tio_data.core.schema import ImageRef, Provenance, ReferringExpression, Reject
from tio_data.demo.refcoco import REFCOCO_HUB_SCHEMA, write_refcoco
from tio_data.demo.writers import _Run
from tio_data.errors import TioDataError
from tio_data.pipeline import run_build
from tio_data.prompts import Draw, RenderError, RenderOptions, get_task
from tio_data.tools.validate import validate_build

REAL = Path(__file__).resolve().parents[2] / "shared" / "real-samples" / "refcoco"
REFCOCO = "refcoco/refcoco"
REFS = f"{REFCOCO}/refs(unc).p"
HUB = "variants/refcoco-hub"
SMALL_REFS = [
    {
        "sent_ids": [0, 1],
        "file_name": "COCO_train2014_000000581857_16.jpg",
        "ann_id": 1719310,
        "ref_id": 0,
        "image_id": 581857,
        "split": "train",
        "sentences": [
            {"tokens": ["blue", "shirt"], "raw": "blue shirt", "sent_id": 0, "sent": "x"}
        ],
        "category_id": 1,
    }
] * 2

# ---------------------------------------------------------------------------------------------
# Helpers and fixtures
# ---------------------------------------------------------------------------------------------


def make_adapter(root: Path, path: str, **options: Any) -> Adapter:
    spec = SourceSpec(adapter="refcoco", path=path, images="coco", options=options)
    return get_adapter("refcoco")("refcoco", spec, root)


def read_all(
    root: Path, path: str, images_dir: Path, **options: Any
) -> tuple[list[ReferringExpression], list[Reject]]:
    adapter = make_adapter(root, path, **options)
    ctx = ReadContext(sources_root=root, images_dir=images_dir)
    records: list[ReferringExpression] = []
    rejects: list[Reject] = []
    for f in adapter.discover():
        for item in adapter.read(f, ctx):
            (rejects if isinstance(item, Reject) else records).append(item)  # type: ignore[arg-type]
    return records, rejects


def write_tree(root: Path, bad_records: bool) -> tuple[dict[str, int], list[dict[str, Any]]]:
    rejects: list[dict[str, Any]] = []
    counts = write_refcoco(_Run(root=root, seed=0), 1, bad_records, rejects)
    return counts, rejects


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("refcoco") / "good"
    write_tree(root, bad_records=False)
    return root


@pytest.fixture(scope="module")
def bad_tree(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[Path, dict[str, int], list[dict[str, Any]]]:
    root = tmp_path_factory.mktemp("refcoco") / "bad"
    counts, rejects = write_tree(root, bad_records=True)
    return root, counts, rejects


def pickled_refs(root: Path, rel: str) -> list[dict[str, Any]]:
    return load_refs(root / rel)


def refer_folder(root: Path, refs: bytes, instances: dict[str, Any]) -> None:
    folder = root / "ref"
    folder.mkdir(parents=True)
    (folder / "refs(unc).p").write_bytes(refs)
    (folder / "instances.json").write_text(json.dumps(instances))
    (root / "coco").mkdir(exist_ok=True)


class _Evil:
    """Pickles to a call of os.system: loading it with pickle.load would create ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (os.system, (f"touch {self.marker}",))


# ---------------------------------------------------------------------------------------------
# The restricted unpickler
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_a_pickle_that_would_run_code_is_refused(tmp_path: Path, protocol: int) -> None:
    marker = tmp_path / "marker"
    data = pickle.dumps([{"ref_id": 0, "split": "train", "x": _Evil(marker)}], protocol)
    path = tmp_path / "refs(unc).p"
    path.write_bytes(data)
    with pytest.raises(RefsUnreadableError, match="Python global"):
        load_refs(path)
    assert not marker.exists()


def test_every_way_to_name_a_global_is_refused(tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    cmd = f"touch {marker}".encode()
    payloads = {
        "GLOBAL": b"cos\nsystem\n(S'" + cmd + b"'\ntR.",
        "INST": b"(S'" + cmd + b"'\nios\nsystem\n.",
        "eval": b"cbuiltins\neval\n(S'open(\"" + str(marker).encode() + b'", "w")\'\ntR.',
        "PERSID": b"\x80\x02P0\n.",
    }
    code = 0x7FFFF0  # EXT3: a registered extension code is looked up through find_class
    copyreg.add_extension("os", "system", code)
    try:
        payloads["EXT"] = (
            b"\x80\x02\x84"
            + code.to_bytes(4, "little")
            + b"X"
            + (len(cmd).to_bytes(4, "little") + cmd + b"\x85R.")
        )
        for name, data in payloads.items():
            path = tmp_path / f"{name}.p"
            path.write_bytes(data)
            with pytest.raises(RefsUnreadableError):
                load_refs(path)
    finally:
        copyreg.remove_extension("os", "system", code)
    assert not marker.exists()


def test_the_adapter_rejects_a_code_running_refs_file(tmp_path: Path) -> None:
    """The hostile file is one ``file_unreadable`` reject (row 0), and nothing runs: it is
    input data gone wrong, like a truncated file, not a missing source."""
    marker = tmp_path / "marker"
    refer_folder(tmp_path, pickle.dumps([_Evil(marker)], 2), {"images": [], "annotations": []})
    adapter = make_adapter(tmp_path, "ref")
    files = adapter.discover()
    assert [(f.split, f.layout) for f in files] == [("train", UNREADABLE)]
    ctx = ReadContext(sources_root=tmp_path, images_dir=tmp_path / "img")
    items = list(adapter.read(files[0], ctx))
    assert len(items) == 1 and isinstance(items[0], Reject)
    assert (items[0].reason, items[0].row, items[0].file) == (
        "file_unreadable",
        0,
        "ref/refs(unc).p",
    )
    assert "posix.system" in items[0].detail
    assert not marker.exists()


@pytest.mark.slow
@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_every_truncation_of_a_pickle_is_unreadable(tmp_path: Path, protocol: int) -> None:
    data = pickle.dumps(SMALL_REFS, protocol)
    path = tmp_path / "refs.p"
    for cut in range(len(data)):
        path.write_bytes(data[:cut])
        with pytest.raises(RefsUnreadableError):
            load_refs(path)
    path.write_bytes(data)
    assert load_refs(path) == SMALL_REFS


@pytest.mark.slow
@pytest.mark.parametrize("protocol", [0, 2, 5])
def test_corrupt_pickles_load_or_are_unreadable(tmp_path: Path, protocol: int) -> None:
    """Flipped bytes never escape as another exception (the fuzz that chose the caught
    exceptions), nor run anything."""
    data = pickle.dumps(SMALL_REFS, protocol)
    rng = random.Random(protocol)
    path = tmp_path / "refs.p"
    outcomes: Counter[str] = Counter()
    for _ in range(400):
        b = bytearray(data)
        for _ in range(rng.randint(1, 3)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        path.write_bytes(bytes(b))
        try:
            load_refs(path)
        except RefsUnreadableError:
            outcomes["unreadable"] += 1
        else:
            outcomes["loaded"] += 1
    assert outcomes["unreadable"] > 100


def test_refs_file_shape_and_size(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "refs.p"
    path.write_bytes(pickle.dumps({"refs": []}, 2))
    with pytest.raises(RefsUnreadableError, match="not a list"):
        load_refs(path)
    path.write_bytes(pickle.dumps([], 2) + b"junk")
    with pytest.raises(RefsUnreadableError, match="after the end"):
        load_refs(path)
    path.write_bytes(pickle.dumps(SMALL_REFS, 2))
    monkeypatch.setattr("tio_data.adapters.refcoco.MAX_REFS_BYTES", 10)
    with pytest.raises(RefsUnreadableError, match="larger than the limit"):
        load_refs(path)
    assert MAX_REFS_BYTES >= 1 << 28  # far above the largest real refs file (~50 MB)
    with pytest.raises(RefsUnreadableError, match="cannot be opened"):
        load_refs(tmp_path)  # a directory


def test_python2_byte_strings_are_utf8(tmp_path: Path) -> None:
    """The published pickles come from Python 2, whose ``str`` is bytes (SHORT_BINSTRING)."""
    word = "café".encode()
    data = (
        b"\x80\x02]q\x00}q\x01(U\x04sentq\x02U"
        + bytes([len(word)])
        + word
        + b"q\x03U\x03badq\x04U\x01\xffq\x05ua."
    )
    path = tmp_path / "refs.p"
    path.write_bytes(data)
    assert load_refs(path) == [{"sent": "café", "bad": "\udcff"}]  # lone surrogate: text_invalid


# ---------------------------------------------------------------------------------------------
# Discover: layouts, splits, options
# ---------------------------------------------------------------------------------------------


def test_discover_lists_the_refs_file_once_per_split(tree: Path) -> None:
    files = make_adapter(tree, REFCOCO).discover()
    assert [(f.split, f.rel, f.layout) for f in files] == [
        (split, REFS, "refer") for split in ("testA", "testB", "train", "validation")
    ]
    g = make_adapter(tree, "refcoco/refcocog").discover()  # umd and google: auto -> umd
    assert [(f.split, f.rel) for f in g] == [
        (s, "refcoco/refcocog/refs(umd).p") for s in ("test", "train", "validation")
    ]
    hub = make_adapter(tree, HUB).discover()
    assert [(f.split, f.layout) for f in hub] == [
        ("testA", "hub"),
        ("testB", "hub"),
        ("train", "hub"),
        ("validation", "hub"),
    ]


def test_split_by_chooses_the_refs_file(tree: Path, tmp_path: Path) -> None:
    records, rejects = read_all(tree, "refcoco/refcocog", tmp_path, split_by="google")
    assert not rejects
    assert Counter(r.split for r in records) == {"train": 40, "validation": 16}
    assert {r.provenance.file for r in records} == {"refcoco/refcocog/refs(google).p"}
    umd, _ = read_all(tree, "refcoco/refcocog", tmp_path, split_by="umd")
    assert Counter(r.split for r in umd) == {"train": 40, "validation": 8, "test": 8}
    with pytest.raises(SourceNotFoundError, match=r"refs\(unc\)\.p"):
        make_adapter(tree, "refcoco/refcocog", split_by="unc").discover()
    with pytest.raises(TioDataError, match="split_by must be"):
        make_adapter(tree, "refcoco/refcocog", split_by="UMD").discover()


def test_discover_refuses_missing_or_mixed_layouts(tree: Path, tmp_path: Path) -> None:
    (tmp_path / "coco").mkdir()
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceNotFoundError, match="no RefCOCO files"):
        make_adapter(tmp_path, "empty").discover()
    with pytest.raises(SourceNotFoundError, match="folder not found"):
        make_adapter(tmp_path, "absent").discover()
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(tree / REFS, alone / "refs(unc).p")
    with pytest.raises(SourceNotFoundError, match=r"instances\.json"):
        make_adapter(tmp_path, "alone").discover()
    mixed = tmp_path / "mixed"
    shutil.copytree(tree / REFCOCO, mixed)
    shutil.copytree(tree / HUB / "data", mixed / "data")
    with pytest.raises(SourceNotFoundError, match="mixes layouts"):
        make_adapter(tmp_path, "mixed").discover()
    odd = tmp_path / "odd" / "data"
    odd.mkdir(parents=True)
    shutil.copy(next((tree / HUB / "data").glob("train-*")), odd / "everything-0.parquet")
    with pytest.raises(SourceNotFoundError, match="split"):
        make_adapter(tmp_path, "odd").discover()


# ---------------------------------------------------------------------------------------------
# Records from the demo trees
# ---------------------------------------------------------------------------------------------


def test_records_are_the_refs_with_their_annotations(tree: Path, tmp_path: Path) -> None:
    records, rejects = read_all(tree, REFCOCO, tmp_path)
    refs = pickled_refs(tree, REFS)
    assert not rejects and len(records) == len(refs) == 60
    instances = json.loads((tree / REFCOCO / "instances.json").read_text())  # tiny demo file
    anns = {a["id"]: a for a in instances["annotations"]}
    names = {c["id"]: c["name"] for c in instances["categories"]}
    split_names = {"train": "train", "val": "validation", "testA": "testA", "testB": "testB"}
    for r in records:
        ref = refs[r.provenance.row]  # type: ignore[index]
        x, y, w, h = anns[ref["ann_id"]]["bbox"]
        assert r.record_id == str(ref["ref_id"])
        assert r.split == split_names[ref["split"]]
        assert r.box == (x, y, x + w, y + h)  # COCO xywh -> pixel xyxy
        assert r.expressions == [s["sent"] for s in ref["sentences"]]
        assert r.category == names[ref["category_id"]]
        assert r.image.global_id == f"coco.{ref['image_id']}"
        assert r.image.path == f"coco/train2014/COCO_train2014_{ref['image_id']:012d}.jpg"
        assert r.provenance.file == REFS
    raws = [s["raw"] for ref in refs for s in ref["sentences"]]
    assert any(raw.isupper() for raw in raws) and any("  " in raw for raw in raws)
    assert {r.image.format for r in records} == {"JPEG", "PNG"}  # PNG data behind .jpg


def test_every_evaluation_split_reuses_a_training_image(tree: Path, tmp_path: Path) -> None:
    for folder in (REFCOCO, "refcoco/refcocog"):
        records, _ = read_all(tree, folder, tmp_path)
        train = {r.image.global_id for r in records if r.split == "train"}
        for split in {r.split for r in records} - {"train"}:
            assert any(r.image.global_id in train for r in records if r.split == split), split


def test_hub_copy_reads_to_the_same_records(tree: Path, tmp_path: Path) -> None:
    refer, _ = read_all(tree, REFCOCO, tmp_path)
    hub, rejects = read_all(tree, HUB, tmp_path)
    assert not rejects

    def key(r: ReferringExpression) -> tuple[Any, ...]:
        box = tuple(round(v, 6) for v in r.box)  # hub xyxy vs x + w: float noise only
        return (r.record_id, r.split, box, tuple(r.expressions), r.image)

    assert sorted(map(key, hub)) == sorted(map(key, refer))
    assert {r.category for r in hub} == {None}  # the hub carries category ids only


def test_refcoco_plus_refers_to_refcoco_objects_without_location_words(
    tree: Path, tmp_path: Path
) -> None:
    refcoco, _ = read_all(tree, REFCOCO, tmp_path)
    plus, rejects = read_all(tree, "refcoco/refcoco+", tmp_path)
    assert not rejects
    assert [(r.split, r.box, r.image.global_id) for r in plus] == [
        (r.split, r.box, r.image.global_id) for r in refcoco
    ]
    words = {w for r in plus for e in r.expressions for w in e.split()}
    assert not words & {"left", "right", "far"}


def test_demo_ids_are_realistic_and_apart_from_guesswhat(tree: Path, tmp_path: Path) -> None:
    records, _ = read_all(tree, "refcoco/refcocog", tmp_path)
    ids = {int(r.image.global_id.split(".")[1]) for r in records}
    assert all(900_000_000 <= i < 10**12 for i in ids)


# ---------------------------------------------------------------------------------------------
# Bad records: every planted one at its position with its reason; every ref accounted for
# ---------------------------------------------------------------------------------------------


def test_bad_records_match_expected_rejects(bad_tree: tuple, tmp_path: Path) -> None:
    root, counts, expected = bad_tree
    got: list[dict[str, Any]] = []
    for folder in (REFCOCO, HUB, "variants/refcoco-broken"):
        records, rejects = read_all(root, folder, tmp_path)
        if folder == REFCOCO:
            refs = pickled_refs(root, REFS)
            assert len(records) + len(rejects) == len(refs)  # every ref accounted for
            assert len(records) == sum(v for k, v in counts.items() if k.startswith("refcoco/"))
        if folder == HUB:
            rows = sum(pq.ParquetFile(p).metadata.num_rows for p in (root / HUB).rglob("*.parquet"))
            assert len(records) + len(rejects) == rows
        got += [
            {"source": "refcoco", "file": r.file, "line": r.line, "row": r.row, "reason": r.reason}
            for r in rejects
        ]
    assert sorted(got, key=json.dumps) == sorted(expected, key=json.dumps)
    reasons = {e["reason"] for e in expected}
    assert reasons >= {"target_not_found", "expressions_empty", "image_missing", "file_unreadable"}


def test_planting_leaves_every_good_record_and_image_as_it_was(
    tree: Path, bad_tree: tuple, tmp_path: Path
) -> None:
    root, counts, _ = bad_tree
    good_files = {p.relative_to(tree) for p in tree.rglob("*") if p.is_file()}
    bad_files = {p.relative_to(root) for p in root.rglob("*") if p.is_file()}
    assert good_files < bad_files
    changed = {
        rel.as_posix()
        for rel in good_files
        if (tree / rel).read_bytes() != (root / rel).read_bytes()
    }
    assert changed == {
        REFS,
        f"{REFCOCO}/instances.json",
        f"{HUB}/data/train-00000-of-00001.parquet",
    }
    n_good = sum(n for key, n in counts.items() if key.startswith("refcoco/"))
    assert pickled_refs(root, REFS)[:n_good] == pickled_refs(tree, REFS)
    again = tmp_path / "again"
    write_tree(again, bad_records=True)  # the same seed gives the same bytes
    assert all((again / rel).read_bytes() == (root / rel).read_bytes() for rel in bad_files)


def test_planted_rejects_keep_their_image_and_split(bad_tree: tuple, tmp_path: Path) -> None:
    root, _, _ = bad_tree
    _, rejects = read_all(root, REFCOCO, tmp_path)
    refs = pickled_refs(root, REFS)
    by_reason = {r.reason: r for r in rejects if r.reason != "expressions_empty"}
    empty_val = next(r for r in rejects if r.reason == "expressions_empty" and r.split != "train")
    assert empty_val.split == "validation"
    assert empty_val.image_id == f"coco.{refs[empty_val.row]['image_id']}"  # type: ignore[index]
    assert empty_val.image_sha256 is not None  # an evaluation image, still excluded
    # a ref without a known split is rejected by the first evaluation split's task
    assert by_reason["split_invalid"].split == "testA"
    assert by_reason["split_invalid"].image_id is not None


def test_damaged_instances_is_not_target_not_found(tree: Path, tmp_path: Path) -> None:
    root = tmp_path / "src"
    shutil.copytree(tree / REFCOCO, root / "ref")
    (root / "coco").symlink_to(tree / "coco")
    text = (root / "ref" / "instances.json").read_bytes()
    cut = text.index(b'"annotations"') + len(text[text.index(b'"annotations"') :]) // 2
    (root / "ref" / "instances.json").write_bytes(text[:cut])
    records, rejects = read_all(root, "ref", tmp_path / "img")
    assert len(records) + len(rejects) == 60
    assert records and rejects
    assert {r.reason for r in rejects} == {"file_unreadable"}
    assert all("instances.json could not be read whole" in r.detail for r in rejects)


# ---------------------------------------------------------------------------------------------
# The quoted real records (../shared/real-samples/refcoco), read in place
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def quoted() -> list[dict[str, Any]]:
    path = REAL / "quoted-records.jsonl"
    if not path.exists():
        pytest.skip(f"real samples not found under {REAL} (shared samples absent)")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def real_tree(
    root: Path, ref: dict[str, Any], image: dict[str, Any], ann: dict[str, Any], size: tuple
) -> None:
    categories = [{"supercategory": "animal", "id": 18, "name": "dog"}]
    instances = {"images": [image], "annotations": [ann], "categories": categories}
    refer_folder(root, pickle.dumps([ref], 2), instances)
    rel = f"train2014/COCO_train2014_{image['id']:012d}.jpg"
    (root / "coco" / "train2014").mkdir(parents=True)
    Image.new("RGB", size, (90, 120, 150)).save(root / "coco" / rel, format="JPEG")


def test_real_ref_as_quoted_names_an_annotation_of_another_file(
    quoted: list[dict[str, Any]], tmp_path: Path
) -> None:
    """The quoted ref (ann 1719310 on image 581857) and the quoted instances entries
    (image 98304, annotation 3007) are from different places: the ref's annotation is not
    there, and its ``file_name`` (``..._16.jpg``) is never taken for an image."""
    ref, image, ann, _ = quoted
    real_tree(tmp_path, ref, image, ann, (640, 424))
    _, rejects = read_all(tmp_path, "ref", tmp_path / "img")
    assert [(r.reason, r.record_id, r.image_id) for r in rejects] == [
        ("target_not_found", "0", "coco.581857")
    ]


def test_real_ref_on_the_quoted_annotation(quoted: list[dict[str, Any]], tmp_path: Path) -> None:
    ref, image, ann, category = quoted
    assert category == {"supercategory": "person", "id": 1, "name": "person"}
    on_ann = {**ref, "ann_id": ann["id"], "image_id": image["id"], "category_id": 18}
    real_tree(tmp_path, on_ann, image, ann, (image["width"], image["height"]))
    records, rejects = read_all(tmp_path, "ref", tmp_path / "img")
    assert not rejects
    (r,) = records
    assert r.box == pytest.approx((263.87, 216.88, 285.0, 232.05))  # [263.87, 216.88, 21.13, 15.17]
    assert r.expressions == ["the lady with the blue shirt", "lady with back to us", "blue shirt"]
    assert (r.record_id, r.split, r.category) == ("0", "train", "dog")
    assert (r.image.width, r.image.height, r.image.global_id) == (640, 424, "coco.98304")


@pytest.mark.parametrize(
    ("edit", "reason"),
    [
        ({"category_id": 1}, "annotation_inconsistent"),  # the quoted ref's own category
        ({"image_id": 581857}, "image_id_inconsistent"),  # not the annotation's image
        ({"sentences": []}, "expressions_empty"),
        ({"sentences": [{"sent": "a <bin_3> box"}]}, "text_has_location_token"),
        ({"split": "val2014"}, "split_invalid"),
        ({"ann_id": "3007"}, "record_invalid"),
    ],
)
def test_real_ref_checks(
    quoted: list[dict[str, Any]], tmp_path: Path, edit: dict[str, Any], reason: str
) -> None:
    ref, image, ann, _ = quoted
    on_ann = {**ref, "ann_id": ann["id"], "image_id": image["id"], "category_id": 18, **edit}
    real_tree(tmp_path, on_ann, image, ann, (image["width"], image["height"]))
    _, rejects = read_all(tmp_path, "ref", tmp_path / "img")
    assert [r.reason for r in rejects] == [reason]


def test_real_ref_annotated_size_must_be_the_image_size(
    quoted: list[dict[str, Any]], tmp_path: Path
) -> None:
    ref, image, ann, _ = quoted
    on_ann = {**ref, "ann_id": ann["id"], "image_id": image["id"], "category_id": 18}
    real_tree(tmp_path, on_ann, image, ann, (320, 212))
    _, rejects = read_all(tmp_path, "ref", tmp_path / "img")
    assert [r.reason for r in rejects] == ["image_size_mismatch"]


def test_hub_raw_anns_may_list_the_image_annotations(tree: Path, tmp_path: Path) -> None:
    row = pq.read_table(next((tree / HUB / "data").glob("train-*"))).slice(0, 1).to_pylist()[0]
    ann = json.loads(row["raw_anns"])
    other = {**ann, "id": ann["id"] + 1, "bbox": [0, 0, 1, 1]}
    (tmp_path / "hub" / "data").mkdir(parents=True)
    edited = {**row, "raw_anns": json.dumps([other, ann])}
    table = pa.Table.from_pylist([row, edited], schema=REFCOCO_HUB_SCHEMA)
    pq.write_table(table, tmp_path / "hub" / "data" / "train-00000-of-00001.parquet")
    (tmp_path / "coco").symlink_to(tree / "coco")
    records, rejects = read_all(tmp_path, "hub", tmp_path / "img")
    assert not rejects and records[0].box == records[1].box


@pytest.mark.parametrize(
    ("edit", "reason"),
    [
        ({"raw_anns": "{"}, "json_malformed"),
        ({"ann_id": 1}, "annotation_inconsistent"),
        ({"raw_anns": "[]"}, "target_not_found"),
        ({"raw_anns": "3"}, "record_invalid"),
        (
            {"raw_image_info": json.dumps({"id": 1, "width": 9, "height": 9})},
            "image_id_inconsistent",
        ),
        (
            {"sentences": [{"tokens": [], "raw": "", "sent_id": 1, "sent": " "}]},
            "expressions_empty",
        ),
    ],
)
def test_hub_row_checks(tree: Path, tmp_path: Path, edit: dict[str, Any], reason: str) -> None:
    row = pq.read_table(next((tree / HUB / "data").glob("train-*"))).slice(0, 1).to_pylist()[0]
    (tmp_path / "hub" / "data").mkdir(parents=True)
    table = pa.Table.from_pylist([{**row, **edit}], schema=REFCOCO_HUB_SCHEMA)
    pq.write_table(table, tmp_path / "hub" / "data" / "train-00000-of-00001.parquet")
    (tmp_path / "coco").symlink_to(tree / "coco")
    _, rejects = read_all(tmp_path, "hub", tmp_path / "img")
    assert [r.reason for r in rejects] == [reason]


# ---------------------------------------------------------------------------------------------
# The tasks: golden strings from spec §2-§4
# ---------------------------------------------------------------------------------------------


def referring(expressions: list[str], box: tuple = (0, 12, 30, 40)) -> ReferringExpression:
    image = ImageRef(
        global_id="coco.1", width=100, height=100, path="coco/x.jpg", sha256="0", format="JPEG",
        mode="RGB",
    )  # fmt: skip
    return ReferringExpression(
        source="refcoco",
        split="train",
        record_id="7",
        image=image,
        provenance=Provenance(file="refs.p", row=0),
        box=box,
        expressions=expressions,
    )


def render(task: str, record: ReferringExpression, index: int = 0) -> tuple[str, str]:
    r = get_task(task).render(record, Draw(0, 0, choice=(index,)), RenderOptions())
    assert (r.style.name, r.turn) == ("default", 0)
    return r.src_text, r.tgt_text


def test_refcoco_caption_golden() -> None:
    assert render("refcoco_caption", referring(["lady with back to us"])) == (
        ' \n#instruction: describe the region briefly.\n#context: ""\n'
        "#region: <bin_1> <bin_120> <bin_300> <bin_400>",
        " lady with back to us",
    )


def test_refcoco_grounding_golden() -> None:
    assert render("refcoco_grounding", referring(["lady with back to us"])) == (
        " \n#instruction: which region does the following text describe?\n"
        '#context: "human: lady with back to us"',
        " region: <bin_1> <bin_120> <bin_300> <bin_400>",
    )


def test_double_spaces_and_case_follow_tio() -> None:
    """One pass of "  " -> " " (three spaces leave two), then lower-case (spec §2)."""
    record = referring(["blue shirt", "The  LADY   with"])
    assert render("refcoco_caption", record, 1)[1] == " the lady  with"
    assert render("refcoco_grounding", record, 1)[0] == (
        " \n#instruction: which region does the following text describe?\n"
        '#context: "human: the lady  with"'
    )


def test_expand_gives_one_draw_per_expression() -> None:
    record = referring(["a", "b", "c"])
    for task in ("refcoco_caption", "refcoco_grounding"):
        draws = get_task(task).expand(record)
        assert draws == [Draw(0, 0, choice=(i,)) for i in range(3)]
        assert len({d.key_suffix() for d in draws}) == 3
        assert get_task(task).expand(record, style=0) == draws
        assert get_task(task).unrenderable_styles(record) == []


def test_draw_picks_an_expression_uniformly_and_reproducibly() -> None:
    record = referring(["a", "b", "c"])
    task = get_task("refcoco_grounding")
    assert task.draw(record, random.Random(5)) == task.draw(record, random.Random(5))
    seen = Counter(task.draw(record, random.Random(seed)).choice for seed in range(3000))
    assert set(seen) == {(0,), (1,), (2,)}
    assert all(850 < n < 1150 for n in seen.values())


def test_render_refuses_a_draw_it_cannot_render() -> None:
    task = get_task("refcoco_caption")
    record = referring(["a"])
    for draw in (Draw(0, 0, choice=(1,)), Draw(0, 0), Draw(0, 0, choice=(0, 0))):
        with pytest.raises(RenderError) as err:
            task.render(record, draw, RenderOptions())
        assert err.value.code == "choice_out_of_range"
    with pytest.raises(RenderError):
        task.render(record, Draw(0, 1, choice=(0,)), RenderOptions())
    assert task.target_box(record) == (0, 12, 30, 40)


def test_tasks_are_registered_for_the_adapter() -> None:
    assert sorted(tasks_of("refcoco")) == ["refcoco_caption", "refcoco_grounding"]
    assert {get_task(t).kind for t in tasks_of("refcoco")} == {"referring_expression"}
    assert get_adapter("refcoco").kind == "referring_expression"


# ---------------------------------------------------------------------------------------------
# End to end: build, validate, keep evaluation images out of train
# ---------------------------------------------------------------------------------------------

RECIPE = """\
version: 1
name: refcoco-e2e
seed: 0
sources:
  refcoco: {adapter: refcoco, path: refcoco/refcoco, images: coco}
  refcocog: {adapter: refcoco, path: refcoco/refcocog, images: coco}
train_split: train
evaluation_splits: null
splits:
  train:
    tasks:
      - {source: refcoco, task: refcoco_caption, p: 1.0}
      - {source: refcoco, task: refcoco_grounding, p: 1.0}
      - {source: refcocog, task: refcoco_grounding, p: 1.0}
  testA:
    draw: expand
    tasks:
      - {source: refcoco, task: refcoco_grounding, p: 1.0}
"""


@pytest.mark.slow
def test_end_to_end_build(bad_tree: tuple, tmp_path: Path) -> None:
    root, counts, expected = bad_tree
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(RECIPE)
    out = tmp_path / "out"
    run_build(recipe, root, out, progress=False)
    report = validate_build(out)
    assert report.ok, report.problems
    manifest = json.loads((out / "manifest.json").read_text())

    refs = pickled_refs(root, REFS)
    gref = pickled_refs(root, "refcoco/refcocog/refs(umd).p")
    acc = manifest["sources"]["refcoco"]
    planted = Counter(e["reason"] for e in expected if e["file"] == REFS)
    assert acc["read"] == len(refs) and acc["rejected_by_reason"] == dict(planted)
    assert manifest["sources"]["refcocog"]["read"] == len(gref)

    # evaluation images: every non-train ref's, rejected ones included
    def eval_images(refs: list[dict[str, Any]]) -> set[str]:
        return {f"coco.{r['image_id']}" for r in refs if r["split"] != "train"}

    evaluation = eval_images(refs) | eval_images(gref)
    train = pq.read_table(out / "train-000000.parquet").to_pylist()
    assert train and not {s["image_id"] for s in train} & evaluation
    n_good = sum(n for key, n in counts.items() if key.startswith("refcoco/"))
    good_train = [r for r in refs[:n_good] if r["split"] == "train"]
    on_eval = [r for r in good_train if f"coco.{r['image_id']}" in evaluation]
    assert on_eval and acc["excluded"] == len(on_eval)
    assert manifest["exclusion"]["image_ids_from_rejected_records"] >= 1

    # each sample holds the expression its key names, and the referred box
    sentences = {
        (source, str(r["ref_id"])): [s["sent"] for s in r["sentences"]]
        for source, some in (("refcoco", refs), ("refcocog", gref))
        for r in some
    }
    for s in train:
        index = int(re.search(r"c(\d+)$", s["key"]).group(1))  # type: ignore[union-attr]
        if s["task"] == "refcoco_caption":
            assert s["tgt_text"] == " " + sentences[s["source"], s["record_id"]][index]
        else:
            assert s["tgt_text"] == " region: " + s["target_tokens"]
            assert f'"human: {sentences[s["source"], s["record_id"]][index]}"' in s["src_text"]
    # testA is expanded: one sample per expression of every good testA ref
    test_a = pq.read_table(out / "testA-000000.parquet").to_pylist()
    good_test_a = [r for r in refs[:n_good] if r["split"] == "testA"]
    assert len(test_a) == sum(len(r["sentences"]) for r in good_test_a)
    assert {s["split"] for s in test_a} == {"testA"}


def test_build_refuses_per_record_splits_the_recipe_does_not_name(
    tree: Path, tmp_path: Path
) -> None:
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(RECIPE.replace("evaluation_splits: null", "evaluation_splits: [testA]"))
    with pytest.raises(TioDataError, match="testB"):
        run_build(recipe, tree, tmp_path / "out", progress=False)
