"""Near-copies of evaluation images planted in other sources' training records, under new
ids and new bytes (resized, re-encoded, cropped by 4 %, gray), leave the training split;
nothing else does; a mirrored copy stays; ``report`` lists them, ``off`` does not look;
the result does not depend on the number of workers; a 5 % off-centre crop is found by the
evaluation image's crop hashes only."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import pickle
import shutil
from collections.abc import Callable
from pathlib import Path

import polars as pl
import pytest
from PIL import Image

from tio_data.config.recipe import NEAR_DUPLICATE_DISTANCE
from tio_data.core.perceptual_hash import hamming, phash
from tio_data.pipeline import run_build
from tio_data.tools.inspect_report import write_report
from tio_data.tools.validate import validate_build

pytestmark = pytest.mark.slow  # builds, runs or servers: not in scripts/test.sh --quick

REPO = Path(__file__).resolve().parents[1]
FULL = REPO / "recipes" / "full.yaml"
PLANTED = ("llava_conversation_58k", "cc_sbu_align", "visdial", "openimages")
LLAVA_ID, FLIPPED_ID, VISDIAL_ID = 777000001, 777000002, 777000003
CC_ID, OI_ID = "777001", "7777777700000001"


def _open(path: Path) -> Image.Image:
    with Image.open(path) as im:
        return im.convert("RGB")


def _save(im: Image.Image, path: Path, quality: int = 90) -> bytes:
    buf = io.BytesIO()
    im.save(buf, format="JPEG", quality=quality)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(buf.getvalue())
    return buf.getvalue()


def _half(im: Image.Image) -> Image.Image:
    return im.resize((im.width // 2, im.height // 2), Image.Resampling.BICUBIC)


def _crop4(im: Image.Image) -> Image.Image:
    dx, dy = round(im.width * 0.04), round(im.height * 0.04)
    return im.crop((dx // 2, dy // 2, im.width - (dx - dx // 2), im.height - (dy - dy // 2)))


def _evaluation_images(tree: Path) -> dict[str, Path]:
    """An image of an evaluation record of four sources."""
    with (tree / "openimages" / "validation-annotations-bbox.csv").open() as f:
        oi_val = next(csv.DictReader(f))["ImageID"]
    with (tree / "openimages" / "test-annotations-bbox.csv").open() as f:
        oi_test = next(csv.DictReader(f))["ImageID"]
    val = json.loads((tree / "visdial" / "visdial_1.0_val.json").read_text())
    vd = val["data"]["dialogs"][0]["image_id"]
    with (tree / "refcoco" / "refcoco" / "refs(unc).p").open("rb") as f:
        refs = pickle.load(f)
    testa = next(r["image_id"] for r in refs if r["split"] == "testA")
    return {
        "openimages_validation": tree / "openimages" / "validation" / f"{oi_val}.jpg",
        "openimages_test": tree / "openimages" / "test" / f"{oi_test}.jpg",
        "visdial_val": tree
        / "visdial"
        / "images"
        / "VisualDialog_val2018"
        / f"VisualDialog_val2018_{vd:012d}.jpg",
        "refcoco_testa": tree / "coco" / "train2014" / f"COCO_train2014_{testa:012d}.jpg",
    }


def _plant(tree: Path) -> dict[str, str]:
    """The near-copies, each in a training record of another source; returns the sha256
    of each planted image by source (and ``flipped``)."""
    evaluation = _evaluation_images(tree)
    planted: dict[str, str] = {}
    coco = tree / "coco"

    def put(kind: str, src: str, make: Callable[[Image.Image], Image.Image], dest: Path, q=90):
        planted[kind] = hashlib.sha256(_save(make(_open(evaluation[src])), dest, q)).hexdigest()

    # LLaVA: an OpenImages validation photo at half size, as a COCO 2017 file
    put(
        "llava_conversation_58k",
        "openimages_validation",
        _half,
        coco / "train2017" / f"{LLAVA_ID:012d}.jpg",
    )
    # and a mirrored copy of it: not a near-copy (left and right change meaning)
    put(
        "flipped",
        "openimages_validation",
        lambda im: im.transpose(Image.Transpose.FLIP_LEFT_RIGHT),
        coco / "train2017" / f"{FLIPPED_ID:012d}.jpg",
    )
    llava = tree / "llava" / "conversation_58k.json"
    items = json.loads(llava.read_text())
    for n in (LLAVA_ID, FLIPPED_ID):
        items.append({**items[0], "id": f"{n:012d}", "image": f"{n:012d}.jpg"})
    llava.write_text(json.dumps(items, indent=1))
    # cc_sbu_align: a VisDial validation photo re-encoded at quality 40
    put(
        "cc_sbu_align",
        "visdial_val",
        lambda im: im,
        tree / "cc_sbu_align" / "image" / f"{CC_ID}.jpg",
        40,
    )
    cc = tree / "cc_sbu_align" / "filter_cap.json"
    caps = json.loads(cc.read_text())
    caps["annotations"].append({**caps["annotations"][0], "image_id": CC_ID})
    cc.write_text(json.dumps(caps, indent=1))
    # VisDial train: a RefCOCO testA photo cropped by 4 %
    put(
        "visdial",
        "refcoco_testa",
        _crop4,
        coco / "train2014" / f"COCO_train2014_{VISDIAL_ID:012d}.jpg",
    )
    train = tree / "visdial" / "visdial_1.0_train.json"
    data = json.loads(train.read_text())
    data["data"]["dialogs"].append({**data["data"]["dialogs"][0], "image_id": VISDIAL_ID})
    train.write_text(json.dumps(data))
    # OpenImages train: an OpenImages test photo in gray
    put(
        "openimages",
        "openimages_test",
        lambda im: im.convert("L"),
        tree / "openimages" / "train" / f"{OI_ID}.jpg",
    )
    boxes = tree / "openimages" / "oidv6-train-annotations-bbox.csv"
    lines = boxes.read_text().splitlines()
    first = lines[1].split(",")[0]
    copied = [OI_ID + line[len(first) :] for line in lines[1:] if line.startswith(first + ",")]
    boxes.write_text("\n".join([*lines, *copied]) + "\n")
    # the copies are near in the hash, the mirror is not (on these very images)
    for kind, src in (("flipped", "openimages_validation"),):
        got = phash(_open(tree / "coco" / "train2017" / f"{FLIPPED_ID:012d}.jpg"))
        assert hamming(got, phash(_open(evaluation[src]))) > NEAR_DUPLICATE_DISTANCE, kind
    return planted


@pytest.fixture(scope="module")
def planted_tree(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory):
    tree = tmp_path_factory.mktemp("near") / "tree"
    shutil.copytree(demo_sources, tree)
    return tree, _plant(tree)


def _recipe(tmp: Path, mode: str) -> Path:
    path = tmp / f"near_{mode}.yaml"
    path.write_text(
        f"version: 1\nextends: {FULL}\nname: near_{mode}\nleakage: {{near_duplicates: {mode}}}\n"
    )
    return path


def _train_ids(out: Path, m: dict) -> set[str]:
    tables = [out / e["name"].replace(".tar", ".parquet") for e in m["shards"]]
    train = pl.read_parquet(
        [t for t, e in zip(tables, m["shards"], strict=True) if e["split"] == "train"]
    )
    return set(train["image_id"].to_list())


@pytest.fixture(scope="module")
def baseline(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    return run_build(
        FULL, demo_sources, tmp_path_factory.mktemp("near") / "base", progress=False
    ).manifest


def test_planted_near_copies_leave_training_and_nothing_else_does(
    planted_tree, baseline: dict, tmp_path: Path
) -> None:
    tree, planted = planted_tree
    out = tmp_path / "out"
    m = run_build(FULL, tree, out, progress=False, keep_work=True).manifest
    assert validate_build(out).ok
    near = m["exclusion"]["near_duplicates"]
    assert near["mode"] == "exclude" and near["max_distance"] == NEAR_DUPLICATE_DISTANCE
    assert near["pairs"] == 4 and near["training_images_matched"] == 4
    pairs = [
        json.loads(line)
        for line in (out / ".work" / "plan" / "near_duplicates.jsonl").read_text().splitlines()
    ]
    assert pairs == near["top_pairs"]
    assert {p["train"]["source"]: p["train"]["sha256"] for p in pairs} == {
        s: planted[s] for s in PLANTED
    }
    assert all(p["evaluation"]["split"] != "train" for p in pairs)
    assert planted["flipped"] not in {p["train"]["sha256"] for p in pairs}
    by_source, was = m["exclusion"]["by_source"], baseline["exclusion"]["by_source"]
    for source, counts in by_source.items():
        expected = 1 if source in PLANTED else 0
        assert counts["records_near_duplicate"] == expected, source
        assert counts["images_near_duplicate"] == expected, source
        assert near["records"][source] == expected, source
        assert counts["records_by_id"] == was[source]["records_by_id"], source
        assert counts["records_by_content"] == was[source]["records_by_content"], source
        assert m["sources"][source]["excluded"] == (
            baseline["sources"][source]["excluded"] + expected
        ), source
        rec = m["sources"][source]
        assert rec["read"] == rec["rejected"] + rec["excluded"] + rec["not_drawn"] + rec["used"]
    ids = _train_ids(out, m)
    for planted_id in (f"coco.{LLAVA_ID}", f"coco.{VISDIAL_ID}", f"openimages.{OI_ID}"):
        assert planted_id not in ids
    # the report shows the pairs side by side, pictures read from the sources
    page = write_report(out, tmp_path / "report.html", sources=tree).path.read_text()
    section = page.split('id="near"')[1].split('id="samples"')[0]
    assert section.count("<tr>") == 1 + 4  # the header and the four pairs
    assert section.count("data:image/jpeg;base64,") == 8
    for p in pairs:
        assert p["train"]["path"] in section and p["evaluation"]["path"] in section
    bare = write_report(out, tmp_path / "bare.html").path.read_text()
    assert "--sources DIR" in bare.split('id="near"')[1].split('id="samples"')[0]
    # the mirrored copy stays drawable: one more llava record used or not drawn
    now, then = (
        m["sources"]["llava_conversation_58k"],
        baseline["sources"]["llava_conversation_58k"],
    )
    assert now["used"] + now["not_drawn"] == then["used"] + then["not_drawn"] + 1


def test_report_lists_the_pairs_and_excludes_nothing(
    planted_tree, baseline: dict, tmp_path: Path
) -> None:
    tree, planted = planted_tree
    out = tmp_path / "out"
    m = run_build(_recipe(tmp_path, "report"), tree, out, progress=False).manifest
    near = m["exclusion"]["near_duplicates"]
    assert near["mode"] == "report" and near["pairs"] == 4
    assert {p["train"]["sha256"] for p in near["top_pairs"]} == {planted[s] for s in PLANTED}
    assert sum(near["records"].values()) == 4
    for source, counts in m["exclusion"]["by_source"].items():
        assert counts["records_near_duplicate"] == 0
        assert m["sources"][source]["excluded"] == baseline["sources"][source]["excluded"]
        rec, was = m["sources"][source], baseline["sources"][source]
        more = {"llava_conversation_58k": 2}.get(source, 1 if source in PLANTED else 0)
        assert rec["used"] + rec["not_drawn"] == was["used"] + was["not_drawn"] + more, source


def test_off_does_not_hash(planted_tree, baseline: dict, tmp_path: Path) -> None:
    tree, _ = planted_tree
    m = run_build(_recipe(tmp_path, "off"), tree, tmp_path / "out", progress=False).manifest
    assert m["exclusion"]["near_duplicates"] is None
    for source, counts in m["exclusion"]["by_source"].items():
        assert counts["records_near_duplicate"] == 0
        assert m["sources"][source]["excluded"] == baseline["sources"][source]["excluded"]


def test_the_same_with_two_workers(planted_tree, tmp_path: Path) -> None:
    tree, _ = planted_tree
    one = run_build(FULL, tree, tmp_path / "one", progress=False).manifest
    two = run_build(FULL, tree, tmp_path / "two", progress=False, workers=2).manifest
    assert one["exclusion"] == two["exclusion"]
    assert one["shards"] == two["shards"]


def _cropped(im: Image.Image, left: float, top: float, right: float, bottom: float):
    """``im`` with these shares of its width and height cut off each side."""
    w, h = im.size
    box = (round(w * left), round(h * top), w - round(w * right), h - round(h * bottom))
    return im.crop(box)


def test_a_copy_cropped_by_5_percent_is_found_by_the_crop_hashes(
    demo_sources: Path, tmp_path: Path
) -> None:
    """A photo-like OpenImages test image, and in LLaVA's training records a copy of it
    cropped by 5 % off-centre (4 % from the left, 1 % from the right; 1 % and 4 % top and
    bottom), which its own hash misses: with ``leakage.crops`` (the default) the copy
    leaves training, with ``crops: false`` it stays."""
    from tio_data.demo.photos import DemoImages, render_photo
    from tio_data.demo.scene import _ImageSpec

    tree = tmp_path / "tree"
    shutil.copytree(demo_sources, tree)
    target = _evaluation_images(tree)["openimages_test"]
    with Image.open(target) as im:
        size = im.size
    spec = _ImageSpec(key="p", rel_path="p.jpg", width=size[0], height=size[1], objects=())
    target.write_bytes(render_photo(spec, 1, DemoImages(style="photo"), "openimages"))
    copy = _cropped(_open(target), 0.04, 0.01, 0.01, 0.04)
    assert hamming(phash(copy), phash(_open(target))) > NEAR_DUPLICATE_DISTANCE
    sha = hashlib.sha256(_save(copy, tree / "coco" / "train2017" / f"{LLAVA_ID:012d}.jpg"))
    llava = tree / "llava" / "conversation_58k.json"
    items = json.loads(llava.read_text())
    items.append({**items[0], "id": f"{LLAVA_ID:012d}", "image": f"{LLAVA_ID:012d}.jpg"})
    llava.write_text(json.dumps(items, indent=1))

    with_crops = run_build(FULL, tree, tmp_path / "crops", progress=False).manifest
    near = with_crops["exclusion"]["near_duplicates"]
    assert [p["train"]["sha256"] for p in near["top_pairs"]] == [sha.hexdigest()]
    assert near["top_pairs"][0]["evaluation"]["path"] == target.relative_to(tree).as_posix()
    assert near["records"]["llava_conversation_58k"] == 1
    assert near["evaluation_hashes"] > near["evaluation_images"]  # the crops' too

    recipe = tmp_path / "no_crops.yaml"
    recipe.write_text(
        f"version: 1\nextends: {FULL}\nname: no_crops\nleakage: {{crops: false}}\n"
    )
    plain = run_build(recipe, tree, tmp_path / "plain", progress=False).manifest
    near = plain["exclusion"]["near_duplicates"]
    assert near["pairs"] == 0 and near["evaluation_hashes"] == near["evaluation_images"]
