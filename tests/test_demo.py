"""Tests of the demo source trees: determinism, layout, formats, images and planted rejects.

The adapters, the demo and the benchmarks trust these trees to look like the real sources and to
be internally consistent (images match their annotations, variants match their primaries), so
these tests check that from the files alone, the way an adapter would read them.
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import math
import re
import zlib
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest
from PIL import Image

from tio_data.demo import CATEGORIES, MARKER, REJECTS_FILE, DemoSummary, write_demo_sources

GW_SPLITS = ("train", "valid", "test")
HUB_SPLITS = ("train", "validation", "test")
GW_HUB = dict(zip(GW_SPLITS, HUB_SPLITS, strict=True))
INVIG_RAW = dict(zip(HUB_SPLITS, GW_SPLITS, strict=True))
EXPECTED_RECORDS = {
    "guesswhat/train": 120,
    "guesswhat/valid": 24,
    "guesswhat/test": 24,
    "invig/train": 100,
    "invig/validation": 16,
    "invig/test": 16,
}
GW_KEYS = ["status", "qas", "questioner_id", "timestamp", "image", "object_id", "objects", "id"]
JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PALETTE = {c.name: c.colour for c in CATEGORIES} | {c.openimages_name: c.colour for c in CATEGORIES}


# ---------------------------------------------------------------------------------------------
# Fixtures and readers
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> DemoSummary:
    return write_demo_sources(tmp_path_factory.mktemp("demo") / "clean")


@pytest.fixture(scope="module")
def bad(tmp_path_factory: pytest.TempPathFactory) -> DemoSummary:
    return write_demo_sources(tmp_path_factory.mktemp("demo") / "bad", bad_records=True)


def tree_hashes(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


# This file checks the GuessWhat?! and InViG part of the demo tree; every other source's
# generator has its own test file (test_refcoco.py, test_visdial.py, ...).
OURS = ("guesswhat", "invig")


def ours(mapping: dict[str, Any]) -> dict[str, Any]:
    """The entries of a "{source}/..." keyed mapping that belong to GuessWhat?! or InViG."""
    return {k: v for k, v in mapping.items() if k.split("/")[0] in OURS}


def our_file(rel: str) -> bool:
    """A file of the tree written by the GuessWhat?! or InViG generators (their images,
    records and variants)."""
    first, _, rest = rel.partition("/")
    if first in OURS or rel == MARKER:
        return True
    if first == "variants":
        return rest.startswith(("guesswhat-", "invig-"))
    if rel.startswith("coco/annotations/"):  # COCO instances: test_coco_instances.py
        return False
    return first in ("coco", "openimages") and not rel.endswith(".csv")


def gz_lines(path: Path) -> list[bytes]:
    """Every line Python's gzip delivers, stopping quietly at a truncated member."""
    lines: list[bytes] = []
    try:
        with gzip.open(path, "rb") as f:
            lines.extend(f)
    except EOFError:
        pass
    return lines


def gw_games(root: Path, split: str, variant: str = "guesswhat") -> list[dict[str, Any]]:
    return [json.loads(line) for line in gz_lines(root / variant / f"guesswhat.{split}.jsonl.gz")]


def parquet_rows(path: Path) -> list[dict[str, Any]]:
    return pq.read_table(path).to_pylist()


def shard(split: str) -> str:
    return f"{split}-00000-of-00001.parquet"


def coco_path(root: Path, file_name: str) -> Path:
    return root / "coco" / file_name.split("_")[1] / file_name


def image_size(path: Path) -> tuple[int, int]:
    with Image.open(path) as im:
        return im.size


def xywh_inside(box: list[float], width: int, height: int) -> bool:
    x, y, w, h = box
    return x > 0 and y > 0 and x + w < width and y + h < height and w * h >= 36


def xyxy_inside(box: list[float], width: int, height: int) -> bool:
    x0, y0, x1, y1 = box
    return 0 < x0 < x1 < width and 0 < y0 < y1 < height and (x1 - x0) * (y1 - y0) >= 36


def good_invig_rows(root: Path, split: str, n: int | None = None) -> list[dict[str, Any]]:
    rows = parquet_rows(root / "invig" / "data" / shard(split))
    return rows if n is None else rows[:n]


# ---------------------------------------------------------------------------------------------
# Determinism, summary, layout
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_same_arguments_give_identical_bytes(tmp_path: Path, clean: DemoSummary) -> None:
    again = write_demo_sources(tmp_path / "again")
    assert tree_hashes(again.root) == tree_hashes(clean.root)
    other = tree_hashes(write_demo_sources(tmp_path / "seed1", seed=1).root)
    same = {k for k, v in tree_hashes(clean.root).items() if other.get(k) == v}
    # even DEMO.md differs (it names the seed); only the fixed OpenImages class lists do not
    assert {Path(k).name for k in same} <= {
        "class-descriptions-boxable.csv",
        "oidv7-class-descriptions-boxable.csv",
    }


def test_summary_matches_the_tree(clean: DemoSummary) -> None:
    files = [p for p in clean.root.rglob("*") if p.is_file()]
    images = [p for p in files if p.suffix == ".jpg"]
    assert clean.files == len(files)
    assert clean.images == len(images)
    assert ours(clean.records) == EXPECTED_RECORDS
    sources = {k.split("/")[0] for k in clean.records}
    assert sources >= {"guesswhat", "invig", "refcoco", "visdial", "openimages", "cc_sbu_align"}
    assert clean.planted_rejects == 0
    assert (clean.root / MARKER).is_file()
    assert not (clean.root / REJECTS_FILE).exists()


def test_layout(clean: DemoSummary) -> None:
    root = clean.root
    expected = {MARKER}
    for s in GW_SPLITS:
        expected |= {
            f"guesswhat/guesswhat.{s}.jsonl.gz",
            f"variants/guesswhat-picture/guesswhat.{s}.jsonl.gz",
            f"variants/invig-raw/{s}.jsonl",
        }
    for s in HUB_SPLITS:
        expected |= {
            f"invig/data/{shard(s)}",
            f"variants/guesswhat-hub/data/{shard(s)}",
            f"variants/invig-hub-v2/data/{shard(s)}",
            f"variants/invig-hub-v3/data/{shard(s)}",
        }
    rels = {r for r in tree_hashes(root) if our_file(r)}
    assert {r for r in rels if not r.endswith(".jpg")} == expected
    image_pattern = re.compile(
        r"coco/(?P<d>(train|val)2014)/COCO_(?P=d)_\d{12}\.jpg|coco/train2017/\d{12}\.jpg"
        r"|openimages/(train|validation|test)/[0-9a-f]{16}\.jpg"
    )
    for rel in rels - expected:
        assert image_pattern.fullmatch(rel), rel


# ---------------------------------------------------------------------------------------------
# GuessWhat?! formats
# ---------------------------------------------------------------------------------------------


def test_guesswhat_primary_format(clean: DemoSummary) -> None:
    root = clean.root
    raw_first = gz_lines(root / "guesswhat" / "guesswhat.train.jsonl.gz")[0]
    assert raw_first.startswith(b'{"status": "') and b'", "qas": [{"answer": "' in raw_first
    game_ids: set[int] = set()
    objects_by_id: dict[int, tuple[str, list[float]]] = {}
    statuses: list[str] = []
    for split in GW_SPLITS:
        for g in gw_games(root, split):
            assert list(g) == GW_KEYS
            assert g["id"] not in game_ids
            game_ids.add(g["id"])
            statuses.append(g["status"])
            assert re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d", g["timestamp"])
            assert isinstance(g["questioner_id"], int)
            img = g["image"]
            assert list(img) == ["file_name", "coco_url", "height", "width", "flickr_url", "id"]
            coco_dir = img["file_name"].split("_")[1]
            assert coco_dir in {"train2014", "val2014"}
            assert img["file_name"] == f"COCO_{coco_dir}_{img['id']:012d}.jpg"
            assert img["coco_url"] == f"http://mscoco.org/images/{img['id']}"
            assert img["flickr_url"].startswith("http://farm")
            assert 2 <= len(g["objects"]) <= 6
            for o in g["objects"]:
                assert list(o) == ["category", "area", "bbox", "category_id", "segment", "id"]
                x, y, w, h = o["bbox"]
                assert isinstance(o["area"], float) and math.isclose(o["area"], w * h)
                assert o["segment"] == [
                    [x, y, round(x + w, 2), y, round(x + w, 2), round(y + h, 2), x, round(y + h, 2)]
                ]
                assert all(round(v, 2) == v for v in o["bbox"])
                # the same object (same id) is the same annotation wherever it appears
                seen = objects_by_id.setdefault(o["id"], (o["category"], o["bbox"]))
                assert seen == (o["category"], o["bbox"])
            target = next(o for o in g["objects"] if o["id"] == g["object_id"])
            assert 1 <= len(g["qas"]) <= 6
            for qa in g["qas"]:
                assert list(qa) == ["answer", "question", "id"]
                assert qa["question"].endswith("?") and qa["answer"] in {"Yes", "No", "N/A"}
                m = re.fullmatch(r"is it a (.+)\?", qa["question"])
                if m and qa["answer"] != "N/A":
                    assert (qa["answer"] == "Yes") == (m.group(1) == target["category"])
                m = re.fullmatch(r"is it on the (left|right)\?", qa["question"])
                if m and qa["answer"] != "N/A":
                    centre = target["bbox"][0] + target["bbox"][2] / 2
                    side = "left" if centre < img["width"] / 2 else "right"
                    assert (qa["answer"] == "Yes") == (m.group(1) == side)
    assert set(statuses) == {"success", "failure", "incomplete"}
    assert 0.75 <= statuses.count("success") / len(statuses) <= 0.95


def test_guesswhat_variants_hold_the_same_games(clean: DemoSummary) -> None:
    root = clean.root
    for split in GW_SPLITS:
        games = gw_games(root, split)
        pictures = gw_games(root, split, "variants/guesswhat-picture")
        hub = parquet_rows(root / "variants/guesswhat-hub/data" / shard(GW_HUB[split]))
        assert [g["id"] for g in games] == [p["dialogue_id"] for p in pictures]
        assert [g["id"] for g in games] == [json.loads(r["raw_info"])["id"] for r in hub]
        for g, p, r in zip(games, pictures, hub, strict=True):
            assert list(p) == [
                "dialogue_id",
                "picture_id",
                "picture",
                "object_id",
                "objects",
                "qas",
                "status",
                "questioner_id",
                "timestamp",
            ]
            assert p["picture_id"] == g["image"]["id"]
            assert p["picture"] == {k: g["image"][k] for k in p["picture"]}
            assert list(p["picture"]) == ["file_name", "flickr_url", "width", "coco_url", "height"]
            assert p["object_id"] == g["object_id"] and p["status"] == g["status"]
            assert [(q["q"], q["a"], q["id"]) for q in p["qas"]] == [
                (q["question"], q["answer"], q["id"]) for q in g["qas"]
            ]
            assert p["objects"] == {
                str(o["id"]): {
                    k: o[k] for k in ("category", "category_id", "bbox", "area", "segment")
                }
                | {"iscrowd": 0}
                for o in g["objects"]
            }
            target = next(o for o in g["objects"] if o["id"] == g["object_id"])
            x, y, w, h = target["bbox"]
            assert r["bbox"] == pytest.approx([x, y, x + w, y + h])
            assert r["category"] == target["category"]
            assert r["anns_id"] == str(g["object_id"])
            assert r["global_image_id"] == f"coco.{g['image']['id']}"
            name = g["image"]["file_name"]
            assert r["image_path"] == f"{name.split('_')[1]}/{name}"
            assert r["dialog"] == [[q["question"], q["answer"]] for q in g["qas"]]
            assert json.loads(r["raw_objects"]) == g["objects"]
            info = json.loads(r["raw_info"])
            assert info == {
                k: g[k]
                for k in ("id", "image", "status", "object_id", "questioner_id", "timestamp")
            }


def test_evaluation_splits_reuse_training_images(clean: DemoSummary) -> None:
    root = clean.root
    train_gw = {g["image"]["id"] for g in gw_games(root, "train")}
    assert all("train2014" in g["image"]["file_name"] for g in gw_games(root, "train"))
    for split in ("valid", "test"):
        games = gw_games(root, split)
        reused = [g for g in games if "train2014" in g["image"]["file_name"]]
        assert 1 <= len(reused) <= 0.25 * len(games)
        assert all(g["image"]["id"] in train_gw for g in reused)
        assert all(g["image"]["id"] not in train_gw for g in games if g not in reused)
    train_oi = {r["global_image_id"] for r in good_invig_rows(root, "train")}
    for split in ("validation", "test"):
        rows = good_invig_rows(root, split)
        reused = [r for r in rows if r["image_path"].startswith("train/")]
        assert 1 <= len(reused) <= 0.25 * len(rows)
        assert all(r["global_image_id"] in train_oi for r in reused)


# ---------------------------------------------------------------------------------------------
# InViG formats
# ---------------------------------------------------------------------------------------------


def test_hub_parquet_schemas_have_exactly_the_listed_columns(clean: DemoSummary) -> None:
    columns = {
        "invig/data": [
            "id",
            "dialog",
            "dialog_cn",
            "bbox",
            "category",
            "image_path",
            "global_image_id",
            "raw_target",
            "raw_anns",
        ],
        "variants/guesswhat-hub/data": [
            "raw_objects",
            "raw_info",
            "dialog",
            "bbox",
            "category",
            "global_image_id",
            "image_path",
            "anns_id",
        ],
        "variants/invig-hub-v2/data": ["dialog", "dialog_cn", "bbox", "image", "image_id"],
        "variants/invig-hub-v3/data": ["ref_list", "image_info", "image"],
    }
    for folder, names in columns.items():
        for split in HUB_SPLITS:
            schema = pq.read_schema(clean.root / folder / shard(split))
            assert schema.names == names, (folder, split)

    def type_of(folder: str, column: str) -> str:
        schema = pq.read_schema(clean.root / folder / shard("train"))
        # parquet names list items "element" on the way back; the name is not part of the type
        return str(schema.field(column).type).replace("<element: ", "<item: ")

    v3 = "variants/invig-hub-v3/data"
    dialog = "list<item: list<item: string>>"
    assert type_of(v3, "ref_list") == (
        "list<item: struct<bbox: list<item: double>, category: string, "
        f"dialog: {dialog}, dialog_cn: {dialog}, id: string>>"
    )
    info = "struct<file_name: string, height: int64, id: string, width: int64>"
    assert type_of(v3, "image_info") == info
    assert type_of(v3, "image") == "struct<bytes: binary, path: string>"
    assert type_of("variants/invig-hub-v2/data", "image") == "struct<bytes: binary, path: string>"
    assert type_of("invig/data", "raw_target") == "list<item: int64>"
    assert type_of("invig/data", "bbox") == "list<item: double>"
    assert type_of("invig/data", "dialog") == dialog
    assert type_of("variants/guesswhat-hub/data", "dialog") == dialog
    assert type_of("variants/guesswhat-hub/data", "bbox") == "list<item: double>"


def test_invig_dialogs(clean: DemoSummary) -> None:
    rows = [r for s in HUB_SPLITS for r in good_invig_rows(clean.root, s)]
    assert len({r["id"] for r in rows}) == len(rows)
    closing = 0
    for r in rows:
        dialog = r["dialog"]
        assert dialog[0][0] == "" and dialog[0][1] and "?" not in dialog[0][1]
        assert 2 <= len(dialog) <= 5
        assert all(len(pair) == 2 for pair in dialog)
        assert [len(p) for p in r["dialog_cn"]] == [len(p) for p in dialog]
        assert r["dialog_cn"][0][0] == ""
        for robot, human in dialog[1:]:
            assert robot and human and "?" not in human
        assert all(robot.endswith("?") for robot, _ in dialog[1:-1])
        flat = [u for pair in dialog for u in pair]
        if "?" not in flat[-2]:
            closing += 1
        else:
            assert flat[-2].endswith("?")
    assert 0.04 <= closing / len(rows) <= 0.3


def test_invig_variants_hold_the_same_records(clean: DemoSummary) -> None:
    root = clean.root
    for split in HUB_SPLITS:
        rows = good_invig_rows(root, split)
        v2 = parquet_rows(root / "variants/invig-hub-v2/data" / shard(split))
        v3 = parquet_rows(root / "variants/invig-hub-v3/data" / shard(split))
        raw_path = root / "variants/invig-raw" / f"{INVIG_RAW[split]}.jsonl"
        raw = [json.loads(line) for line in raw_path.read_text().splitlines()]
        refs = [ref | {"info": v["image_info"]} for v in v3 for ref in v["ref_list"]]
        assert [r["id"] for r in rows] == [x["id"] for x in raw] == [x["id"] for x in refs]
        assert len({v["image_info"]["id"] for v in v3}) == len(v3)  # one row per image
        for r, b, x, ref in zip(rows, v2, raw, refs, strict=True):
            key = r["global_image_id"].removeprefix("openimages.")
            anns = json.loads(r["raw_anns"])
            assert anns[r["raw_target"][0]] == {"bbox": r["bbox"], "category": r["category"]}
            assert r["image_path"].endswith(f"/{key}.jpg")
            assert (b["dialog"], b["dialog_cn"], b["bbox"]) == (
                r["dialog"],
                r["dialog_cn"],
                r["bbox"],
            )
            assert b["image_id"] == key and b["image"]["path"] == f"{key}.jpg"
            assert x["filename"] == f"{key}.jpg" and x["label"] == r["category"]
            ann = x["ann"]
            assert ann["bboxes"] == [a["bbox"] for a in anns]
            assert ann["ref_bboxes"] == [r["bbox"]]
            assert [ann["ref_exp"]] + [
                u for q_a in zip(ann["questions"], ann["answers"], strict=True) for u in q_a
            ] == [u for pair in r["dialog"] for u in pair][1:]
            assert ("question_candidates" in ann) == (split != "train")
            if split != "train":
                assert len(ann["question_candidates"]) == len(ann["answer_candidates"]) == 3
            assert ref["info"]["id"] == key and ref["category"] == r["category"]
            assert (ref["dialog"], ref["dialog_cn"]) == (r["dialog"], r["dialog_cn"])
            w, h = x["width"], x["height"]
            assert (ref["info"]["width"], ref["info"]["height"]) == (w, h)
            x0, y0, x1, y1 = r["bbox"]
            assert ref["bbox"] == pytest.approx([x0 / w, y0 / h, x1 / w, y1 / h])
            assert all(0 <= v <= 1 for v in ref["bbox"])


# ---------------------------------------------------------------------------------------------
# Images
# ---------------------------------------------------------------------------------------------


def test_every_referenced_image_exists_with_the_annotated_size(clean: DemoSummary) -> None:
    root = clean.root
    for split in GW_SPLITS:
        for g in gw_games(root, split):
            img = g["image"]
            path = coco_path(root, img["file_name"])
            assert image_size(path) == (img["width"], img["height"])
            assert all(xywh_inside(o["bbox"], img["width"], img["height"]) for o in g["objects"])
        for p in gw_games(root, split, "variants/guesswhat-picture"):
            pic = p["picture"]
            assert image_size(coco_path(root, pic["file_name"])) == (pic["width"], pic["height"])
            assert all(
                xywh_inside(o["bbox"], pic["width"], pic["height"]) for o in p["objects"].values()
            )
    for split in HUB_SPLITS:
        for r in parquet_rows(root / "variants/guesswhat-hub/data" / shard(split)):
            w, h = image_size(root / "coco" / r["image_path"])
            assert xyxy_inside(r["bbox"], w, h)
        for r in good_invig_rows(root, split):
            w, h = image_size(root / "openimages" / r["image_path"])
            assert xyxy_inside(r["bbox"], w, h)
            assert all(xyxy_inside(a["bbox"], w, h) for a in json.loads(r["raw_anns"]))
        files = {p.name: p for p in (root / "openimages").rglob("*.jpg")}
        for r in parquet_rows(root / "variants/invig-hub-v2/data" / shard(split)):
            data = r["image"]["bytes"]
            assert data == files[r["image"]["path"]].read_bytes()
            with Image.open(io.BytesIO(data)) as im:
                assert xyxy_inside(r["bbox"], *im.size)
        for r in parquet_rows(root / "variants/invig-hub-v3/data" / shard(split)):
            info = r["image_info"]
            assert r["image"]["bytes"] == files[info["file_name"]].read_bytes()
            assert image_size(files[info["file_name"]]) == (info["width"], info["height"])
        raw_path = root / "variants/invig-raw" / f"{INVIG_RAW[split]}.jsonl"
        for line in raw_path.read_text().splitlines():
            x = json.loads(line)
            assert image_size(files[x["filename"]]) == (x["width"], x["height"])
            assert all(xyxy_inside(b, x["width"], x["height"]) for b in x["ann"]["bboxes"])


def test_image_formats_by_their_bytes(clean: DemoSummary) -> None:
    coco = sorted((clean.root / "coco").rglob("*.jpg"))
    heads = [p.read_bytes()[:8] for p in coco]
    png = sum(h.startswith(PNG_MAGIC) for h in heads)
    assert png >= 1 and 0.05 <= png / len(coco) <= 0.2
    assert all(h.startswith(PNG_MAGIC) or h.startswith(JPEG_MAGIC) for h in heads)
    openimages = list((clean.root / "openimages").rglob("*.jpg"))
    assert all(p.read_bytes()[:3] == JPEG_MAGIC for p in openimages)
    for p in [*coco, *openimages]:
        with Image.open(p) as im:
            assert 96 <= im.width <= 256 and 72 <= im.height <= 192


def nearest_category_colour(pixel: tuple[int, int, int]) -> tuple[int, int, int]:
    return min(
        PALETTE.values(), key=lambda c: sum((a - b) ** 2 for a, b in zip(c, pixel, strict=True))
    )


def check_drawn(path: Path, objects: list[tuple[str, float, float, float, float]]) -> int:
    """Objects (category, x0, y0, x1, y1) are drawn largest first: check uncovered centres."""
    with Image.open(path) as im:
        rgb = im.convert("RGB")
    order = sorted(objects, key=lambda o: -(o[3] - o[1]) * (o[4] - o[2]))
    checked = 0
    for i, (cat, x0, y0, x1, y1) in enumerate(order):
        cx, cy = int((x0 + x1) / 2), int((y0 + y1) / 2)
        if any(a - 2 <= cx <= c + 2 and b - 2 <= cy <= d + 2 for _, a, b, c, d in order[i + 1 :]):
            continue
        pixel = rgb.getpixel((cx, cy))
        assert isinstance(pixel, tuple)
        expected = PALETTE[cat]
        assert max(abs(a - b) for a, b in zip(pixel, expected, strict=True)) <= 30, (path, cat)
        assert nearest_category_colour(pixel) == expected
        checked += 1
    return checked


def test_objects_are_drawn_at_their_boxes(clean: DemoSummary) -> None:
    root, checked, total = clean.root, 0, 0
    seen: set[str] = set()
    for split in GW_SPLITS:
        for g in gw_games(root, split):
            if g["image"]["file_name"] in seen:
                continue
            seen.add(g["image"]["file_name"])
            objs = [
                (
                    o["category"],
                    o["bbox"][0],
                    o["bbox"][1],
                    o["bbox"][0] + o["bbox"][2],
                    o["bbox"][1] + o["bbox"][3],
                )
                for o in g["objects"]
            ]
            checked += check_drawn(coco_path(root, g["image"]["file_name"]), objs)
            total += len(objs)
    for split in HUB_SPLITS:
        for r in good_invig_rows(root, split):
            if r["image_path"] in seen:
                continue
            seen.add(r["image_path"])
            objs = [(a["category"], *a["bbox"]) for a in json.loads(r["raw_anns"])]
            checked += check_drawn(root / "openimages" / r["image_path"], objs)
            total += len(objs)
    assert checked >= 0.5 * total


# ---------------------------------------------------------------------------------------------
# Planted bad records
# ---------------------------------------------------------------------------------------------


GW_TRAIN = "guesswhat/guesswhat.train.jsonl.gz"
GW_VALID = "guesswhat/guesswhat.valid.jsonl.gz"
IV_TRAIN = "invig/data/train-00000-of-00001.parquet"
# The planted records' reasons in file order: GuessWhat?! train lines from 121 (scale 1), then a
# truncated member; GuessWhat?! valid lines from 25 (a rejected game, then the two games of a
# member whose CRC fails and the unread rest); InViG train rows from 100.
GW_PLANTED = [
    "json_malformed",
    "utf8_invalid",
    "image_missing",
    "box_zero_area",
    "box_outside_image",
    "box_nan",
    "target_not_found",
    "dialog_empty",
    "path_outside_sources",
    "path_outside_sources",
    "image_not_a_file",
    "image_too_large",
    "image_format_unsupported",
    "image_id_malformed",
    "image_id_inconsistent",
    "text_has_location_token",
    "text_invalid",
    "box_malformed",
    "box_malformed",
    "box_degenerate",
    "number_out_of_range",
    "record_too_large",
]
GW_VALID_PLANTED = ["box_zero_area", "file_unreadable", "file_unreadable", "file_unreadable"]
IV_PLANTED = [
    "box_nan",
    "box_zero_area",
    "box_outside_image",
    "dialog_empty",
    "dialog_first_slot_not_empty",
    "dialog_parity",
    "image_missing",
    "path_outside_sources",
    "image_id_malformed",
    "image_id_inconsistent",
    "box_convention_ambiguous",
    "dialog_too_short",
    "text_has_location_token",
]


def expected_rejects(scale: int) -> list[dict[str, Any]]:
    """``EXPECTED_REJECTS.jsonl`` of a tree of ``scale``, from the lists above."""
    gw_train = EXPECTED_RECORDS["guesswhat/train"] * scale
    gw_valid = EXPECTED_RECORDS["guesswhat/valid"] * scale
    iv_train = EXPECTED_RECORDS["invig/train"] * scale

    def at(source: str, file: str, reason: str, line: int | None = None, row: int | None = None):
        return {"source": source, "file": file, "line": line, "row": row, "reason": reason}

    gw = [*GW_PLANTED, "file_unreadable"]
    return (
        [at("guesswhat", GW_TRAIN, r, line=gw_train + 1 + i) for i, r in enumerate(gw)]
        + [at("guesswhat", GW_VALID, r, gw_valid + 1 + i) for i, r in enumerate(GW_VALID_PLANTED)]
        + [at("invig", IV_TRAIN, r, row=iv_train + i) for i, r in enumerate(IV_PLANTED)]
    )


def gz_members(path: Path) -> list[tuple[bytes, str]]:
    """(decompressed bytes, "ok" | "crc" | "truncated") per gzip member, checking each CRC32
    ourselves: Python's gzip stops at the first bad member without saying what is after it."""
    data, members = path.read_bytes(), []
    while data:
        assert data[:4] == b"\x1f\x8b\x08\x00"  # no optional fields: a 10-byte header
        d = zlib.decompressobj(wbits=-zlib.MAX_WBITS)
        body = d.decompress(data[10:])
        if not d.eof:
            members.append((body, "truncated"))
            break
        crc = int.from_bytes(d.unused_data[:4], "little")
        members.append((body, "ok" if crc == zlib.crc32(body) else "crc"))
        data = d.unused_data[8:]
    return members


def gw_target(game: dict[str, Any]) -> dict[str, Any]:
    return next(o for o in game["objects"] if o["id"] == game["object_id"])


@pytest.mark.slow
def test_bad_records_are_listed_and_planted(bad: DemoSummary, clean: DemoSummary) -> None:
    root = bad.root
    rejects = [json.loads(line) for line in (root / REJECTS_FILE).read_text().splitlines()]
    assert [r for r in rejects if r["source"] in OURS] == expected_rejects(1)
    assert bad.planted_rejects == len(rejects)
    assert bad.records == clean.records
    assert ours(bad.records) == EXPECTED_RECORDS

    # Train: the good games and planted lines in one member, then a member too short to
    # deliver a line (Python's gzip: EOFError after the planted lines).
    (body, first), (cut, second) = gz_members(root / GW_TRAIN)
    assert (first, second) == ("ok", "truncated") and b"\n" not in cut
    with pytest.raises(EOFError), gzip.open(root / GW_TRAIN, "rb") as f:
        for _ in f:
            pass
    lines = body.split(b"\n")[:-1]
    assert len(lines) == 120 + len(GW_PLANTED)
    assert lines[:120] == [line.rstrip(b"\n") for line in gz_lines(clean.root / GW_TRAIN)]
    check_planted_guesswhat(root, list(zip(GW_PLANTED, lines[120:], strict=True)))
    check_planted_valid(root, clean.root)
    check_planted_invig(root, clean.root)

    # Nothing but the planted files (and the marker) differs from the clean tree; the planted
    # images are new files, and the directory named like an image is not a file.
    clean_hashes = {k: v for k, v in tree_hashes(clean.root).items() if our_file(k)}
    bad_hashes = {k: v for k, v in tree_hashes(root).items() if our_file(k)}
    assert clean_hashes.items() - bad_hashes.items() == {
        (k, v) for k, v in clean_hashes.items() if k in {MARKER, GW_TRAIN, GW_VALID, IV_TRAIN}
    }
    # (new OpenImages images are the OpenImages generator's planted records, COCO images of
    # ids from 9e8 on those of the RefCOCO, LLaVA, VisDial and COCO-instances generators)
    new = {
        n
        for n in set(bad_hashes) - set(clean_hashes)
        if n.startswith("coco/") and int(Path(n).stem.rsplit("_", 1)[-1]) < 900_000_000
    }
    assert len(new) == 2 and all(
        re.fullmatch(r"coco/train2014/COCO_train2014_\d{12}\.jpg", n) for n in new
    )


def check_planted_guesswhat(root: Path, planted: list[tuple[str, bytes]]) -> None:
    """Each planted train line is bad in the way its reason says, and only that way."""
    twice = ("path_outside_sources", "box_malformed")
    raw = {reason: line for reason, line in planted if reason not in twice}
    pairs = {r: [json.loads(line) for reason, line in planted if reason == r] for r in twice}
    with pytest.raises(json.JSONDecodeError):
        json.loads(raw["json_malformed"])
    assert b"\xff\xfe" in raw["utf8_invalid"]
    with pytest.raises(UnicodeDecodeError):
        raw["utf8_invalid"].decode("utf-8")
    assert len(raw["record_too_large"]) > 16 << 20  # the recipes' default max_record_bytes
    assert b'"width": 1e400,' in raw["number_out_of_range"]
    assert b"\\ud800" in raw["text_invalid"]  # a JSON escape: the line itself is UTF-8
    huge_line = planted[GW_PLANTED.index("box_malformed")][1]
    assert re.search(rb"\[1\d{399}, ", huge_line)  # a 400-digit integer literal
    games = {r: json.loads(line) for r, line in raw.items() if r not in GW_PLANTED[:2]}
    for g in games.values():
        assert list(g) == GW_KEYS and g["status"] == "success"

    def image_file(reason: str) -> Path:
        return coco_path(root, games[reason]["image"]["file_name"])

    assert not image_file("image_missing").exists()
    assert gw_target(games["box_zero_area"])["bbox"][2] == 0
    zoom = games["box_outside_image"]
    assert gw_target(zoom)["bbox"][0] + gw_target(zoom)["bbox"][2] > zoom["image"]["width"] + 20
    assert math.isnan(gw_target(games["box_nan"])["bbox"][0])
    assert b"NaN" in raw["box_nan"]
    missing = games["target_not_found"]
    assert missing["object_id"] not in {o["id"] for o in missing["objects"]}
    assert games["dialog_empty"]["qas"] == []

    outside = [g["image"]["file_name"] for g in pairs["path_outside_sources"]]
    assert outside[0] == "../../outside.jpg" and outside[1].startswith("/")
    assert not (root.parent / "outside.jpg").exists()  # refused before it is opened
    assert image_file("image_not_a_file").is_dir()
    bomb = games["image_too_large"]
    assert image_file("image_too_large").stat().st_size < 2000
    header = image_file("image_too_large").read_bytes()
    sof = header.index(b"\xff\xc0")  # Pillow itself would refuse to open it
    assert header[sof + 5 : sof + 9] == (60_000).to_bytes(2, "big") * 2  # height, width
    assert (bomb["image"]["width"], bomb["image"]["height"]) == (60_000, 60_000)
    tiff = image_file("image_format_unsupported")
    assert tiff.read_bytes()[:4] in (b"II*\x00", b"MM\x00*")
    assert games["image_id_malformed"]["image"]["id"] == "abc"
    wrong = games["image_id_inconsistent"]["image"]
    assert int(wrong["file_name"].split("_")[-1].split(".")[0]) != wrong["id"]
    assert "<bin_5>" in games["text_has_location_token"]["qas"][0]["question"]
    assert "\ud800" in games["text_invalid"]["qas"][0]["question"]
    huge, text = pairs["box_malformed"]
    assert gw_target(huge)["bbox"][0] == 10**399 and gw_target(text)["bbox"][1] == "12.5"
    assert gw_target(games["box_degenerate"])["bbox"][2] == 1e-9
    assert games["number_out_of_range"]["image"]["width"] == math.inf


def check_planted_valid(root: Path, clean_root: Path) -> None:
    """The valid file is the clean one plus a member of one bad game and a member of two
    good-looking games that fails its CRC, padded past the reader's 1 MiB chunk."""
    data = (root / GW_VALID).read_bytes()
    assert data.startswith((clean_root / GW_VALID).read_bytes())
    members = gz_members(root / GW_VALID)
    assert [status for _, status in members] == ["ok", "ok", "crc"]
    rejected = json.loads(members[1][0])
    *retracted, padding = members[2][0].split(b"\n")
    assert len(retracted) == 2 and len(padding) > 1 << 20 and not padding.strip()
    evaluation = {
        g["image"]["id"] for split in ("valid", "test") for g in gw_games(clean_root, split)
    }
    for game in [rejected, *map(json.loads, retracted)]:
        assert game["status"] == "success" and "train2014" in game["image"]["file_name"]
    assert rejected["image"]["id"] not in evaluation  # only its reject makes it one
    assert gw_target(rejected)["bbox"][3] == 0


def check_planted_invig(root: Path, clean_root: Path) -> None:
    rows = parquet_rows(root / IV_TRAIN)
    assert len(rows) == 100 + len(IV_PLANTED)
    assert rows[:100] == parquet_rows(clean_root / IV_TRAIN)
    bad_rows = dict(zip(IV_PLANTED, rows[100:], strict=True))
    assert math.isnan(bad_rows["box_nan"]["bbox"][0])
    x0, _, x1, _ = bad_rows["box_zero_area"]["bbox"]
    assert x0 == x1
    outside = bad_rows["box_outside_image"]
    width, _ = image_size(root / "openimages" / outside["image_path"])
    assert outside["bbox"][2] > width + 20
    assert bad_rows["dialog_empty"]["dialog"] == []
    assert bad_rows["dialog_first_slot_not_empty"]["dialog"][0] == ["which one?", "the cup"]
    assert bad_rows["dialog_parity"]["dialog"][-1] == ["is it the red one?", ""]
    assert not (root / "openimages" / bad_rows["image_missing"]["image_path"]).exists()
    assert bad_rows["path_outside_sources"]["image_path"] == "../../x.jpg"
    assert bad_rows["image_id_malformed"]["global_image_id"] == "openimages.not-hex"
    wrong = bad_rows["image_id_inconsistent"]
    assert Path(wrong["image_path"]).stem != wrong["global_image_id"].removeprefix("openimages.")
    ambiguous = bad_rows["box_convention_ambiguous"]
    assert ambiguous["bbox"] == [0.1, 0.2, 1.2, 0.9]  # neither normalized nor pixels
    assert (
        json.loads(ambiguous["raw_anns"])[ambiguous["raw_target"][0]]["bbox"] == ambiguous["bbox"]
    )
    assert bad_rows["dialog_too_short"]["dialog"] == [["", "the red cup."]]
    assert "<BIN_12>" in bad_rows["text_has_location_token"]["dialog"][1][1]


@pytest.mark.slow
def test_scale_two_doubles_the_records(tmp_path: Path, clean: DemoSummary) -> None:
    two = write_demo_sources(tmp_path / "two", 2, bad_records=True)
    assert two.records == {k: 2 * v for k, v in clean.records.items()}
    assert 1.6 <= two.images / clean.images <= 2.4
    rejects = [json.loads(line) for line in (two.root / REJECTS_FILE).read_text().splitlines()]
    assert [r for r in rejects if r["source"] in OURS] == expected_rejects(2)
    assert two.planted_rejects == len(rejects)
    assert len(gz_lines(two.root / GW_TRAIN)) == 240 + len(GW_PLANTED)


# ---------------------------------------------------------------------------------------------
# Output directory handling
# ---------------------------------------------------------------------------------------------


def test_refuses_a_non_empty_directory_that_is_not_a_demo_tree(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not a previous demo tree"):
        write_demo_sources(tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]
    with pytest.raises(FileExistsError):
        write_demo_sources(tmp_path / "notes.txt")


@pytest.mark.slow
def test_overwrites_a_previous_demo_tree(tmp_path: Path, clean: DemoSummary) -> None:
    out = tmp_path / "out"
    write_demo_sources(out, 2, bad_records=True)
    (out / "user-notes.txt").write_text("not ours")
    again = write_demo_sources(out)
    hashes = tree_hashes(again.root)
    assert hashes.pop("user-notes.txt")
    assert hashes == tree_hashes(clean.root)


def test_hub_files_declare_hf_features(clean: DemoSummary) -> None:
    datasets = pytest.importorskip("datasets")
    for folder in ("invig-hub-v2", "invig-hub-v3"):
        schema = pq.read_schema(clean.root / "variants" / folder / "data" / shard("test"))
        features = datasets.Features.from_arrow_schema(schema)
        assert type(features["image"]).__name__ == "Image"
