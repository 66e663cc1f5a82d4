"""Tests of the photo-like demo images (``DemoImages(style="photo")``) and of ``sources=``.

The benchmarks trust these trees to cost what real COCO and OpenImages photos cost (real
sizes, realistic JPEG sizes) while keeping the demo's invariant (objects drawn exactly at their
boxes, records giving the real image sizes); and the default tree must stay byte for byte what
it was before the option existed (tests, the demo build's golden hash and the adapters' tests
depend on it).
"""

from __future__ import annotations

import gzip
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from tio_data.demo import DemoImages, category_colour, write_demo_sources
from tio_data.pipeline import run_build
from tio_data.tools.validate import validate_build

REPO = Path(__file__).resolve().parents[1]
PHOTO = DemoImages(style="photo")
PHOTO_SOURCES = ("guesswhat", "invig")
COCO_SIZES = {(640, 480), (480, 640), (640, 427)}

# sha256 over the sorted (path, sha256 of content) pairs of the default scale-1 trees, computed
# before the photo option was added. Pillow's JPEG encoder and pyarrow's parquet writer decide
# these bytes: after upgrading either, check the tree is otherwise unchanged and update on purpose.
# Issue 15 changed the three OpenImages class lists only (the official 601-class list instead of
# 21 classes, two with wrong names; every other file identical): 80bcce6a... and 6160d59b...
# before.
DEFAULT_TREE_SHA256 = "fe253df8ee6d1b83a0bad3efaf7d24b4fc66d79fb3a76b8ff8b6ae77f0c9c020"
BAD_RECORDS_TREE_SHA256 = "dfdd6c916d0bd256b2b015cb669529628b8371e81b07154ee1c4fa04067fd367"


def tree_sha256(root: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(root.rglob("*")):
        if path.is_file():
            h.update(path.relative_to(root).as_posix().encode() + b"\0")
            h.update(hashlib.sha256(path.read_bytes()).digest())
    return h.hexdigest()


def files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def photos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A photo-style tree of GuessWhat?! (COCO images) and InViG (OpenImages images),
    rendered in this process."""
    root = tmp_path_factory.mktemp("photos") / "inline"
    return write_demo_sources(root, images=PHOTO, sources=PHOTO_SOURCES, workers=0).root


def gw_games(root: Path) -> list[dict[str, Any]]:
    with gzip.open(root / "guesswhat" / "guesswhat.train.jsonl.gz", "rt") as fh:
        return [json.loads(line) for line in fh]


def coco_path(root: Path, file_name: str) -> Path:
    return root / "coco" / file_name.split("_")[1] / file_name


def invig_records(root: Path) -> list[dict[str, Any]]:
    lines = (root / "variants" / "invig-raw" / "train.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines]


# ---------------------------------------------------------------------------------------------
# The default tree is unchanged
# ---------------------------------------------------------------------------------------------


def test_default_tree_is_byte_identical_to_before(demo_sources: Path) -> None:
    assert tree_sha256(demo_sources) == DEFAULT_TREE_SHA256


def test_default_tree_with_bad_records_is_byte_identical_to_before(bad_demo_sources: Path) -> None:
    assert tree_sha256(bad_demo_sources) == BAD_RECORDS_TREE_SHA256


def test_a_subset_of_sources_writes_the_same_files_as_the_full_tree(
    demo_sources: Path, tmp_path: Path
) -> None:
    subset = ("invig", "openimages", "coco_instances")
    part = write_demo_sources(tmp_path / "part", sources=subset).root
    full, mine = files(demo_sources), files(part)
    del mine["DEMO.md"]  # says which sources it holds
    assert mine and all(full[rel] == data for rel, data in mine.items())
    assert {rel.split("/")[0] for rel in mine} == {"invig", "openimages", "coco", "variants"}
    assert (
        "Only these sources were written: invig, openimages, coco_instances."
        in (part / "DEMO.md").read_text()
    )


@pytest.mark.parametrize("sources", [["guesswhat", "imagenet"], [], "guesswhat"])
def test_unknown_or_no_sources_are_refused(tmp_path: Path, sources: Any) -> None:
    with pytest.raises(ValueError, match="sources must be some of"):
        write_demo_sources(tmp_path / "x", sources=sources)
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(
    "bad",
    [{"style": "oil"}, {"coco_size": (32, 480)}, {"openimages_long_side": (1600, 1024)}],
)
def test_bad_demo_images_are_refused(bad: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match="DemoImages"):
        DemoImages(**bad)


# ---------------------------------------------------------------------------------------------
# Photo images
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_photo_tree_is_deterministic_and_independent_of_workers(
    photos: Path, tmp_path: Path
) -> None:
    pooled = write_demo_sources(tmp_path / "pool", images=PHOTO, sources=PHOTO_SOURCES, workers=2)
    assert pooled.images > 100
    assert tree_sha256(pooled.root) == tree_sha256(photos)


@pytest.mark.slow
def test_photo_records_give_the_real_image_sizes(photos: Path) -> None:
    games = gw_games(photos)
    for game in games:
        info = game["image"]
        with Image.open(coco_path(photos, info["file_name"])) as im:
            assert im.format == "JPEG" and im.mode == "RGB"
            assert im.size == (info["width"], info["height"])
            assert im.size in COCO_SIZES
    for rec in invig_records(photos):
        with Image.open(photos / "openimages" / "train" / rec["filename"]) as im:
            assert im.format == "JPEG"
            assert im.size == (rec["width"], rec["height"])
            long, short = max(im.size), min(im.size)
            assert 1024 <= long <= 1600
            assert short in (round(long * 3 / 4), round(long * 2 / 3))
    sizes = {g["image"]["width"] for g in games} | {g["image"]["height"] for g in games}
    assert sizes == {640, 480, 427}  # every COCO shape occurs


def test_photo_boxes_scale_with_the_image_and_stay_inside(photos: Path) -> None:
    widths = []
    for game in gw_games(photos):
        w_img, h_img = game["image"]["width"], game["image"]["height"]
        for obj in game["objects"]:
            x, y, w, h = obj["bbox"]
            assert 0 < x < x + w < w_img and 0 < y < y + h < h_img
            widths.append(w / w_img)
    # uniform up to 60% of the side: boxes far larger than the synthetic images' 256 px
    assert max(widths) > 0.4 and max(widths) * 640 > 256


@pytest.mark.parametrize(("family", "low", "high"), [("coco", 110, 200), ("openimages", 280, 650)])
def test_photo_jpeg_sizes_are_those_of_real_photos(
    photos: Path, family: str, low: int, high: int
) -> None:
    """Mean file size in KB: COCO train2014 averages ~160 KB at 640 px; OpenImages at
    1024 px and up, ~300-600 KB."""
    folder = photos / family
    sizes = [p.stat().st_size / 1024 for p in folder.rglob("*.jpg")]
    assert len(sizes) > 40
    assert low <= float(np.mean(sizes)) <= high
    assert min(sizes) > low / 3  # never a flat, tiny file


def _pixel_rect(bbox: list[float]) -> tuple[int, int, int, int]:
    """Inclusive pixel rectangle of a COCO xywh box: round(x) .. round(x + w) - 1."""
    x, y, w, h = (round(v * 100) for v in bbox)
    return ((x + 50) // 100, (y + 50) // 100, (x + w + 50) // 100 - 1, (y + h + 50) // 100 - 1)


def test_photo_objects_are_drawn_at_their_boxes(photos: Path) -> None:
    """Inside each box (3 px in from its edge, where nothing smaller is drawn over it) the
    decoded pixels average to the box's category colour, and they are textured, not flat."""
    checked = 0
    for game in gw_games(photos)[:40]:
        objects = game["objects"]
        order = sorted(
            objects, key=lambda o: -round(o["bbox"][2] * 100) * round(o["bbox"][3] * 100)
        )
        with Image.open(coco_path(photos, game["image"]["file_name"])) as im:
            pixels = np.asarray(im.convert("RGB"), dtype=np.float64)
        for i, obj in enumerate(order):
            x0, y0, x1, y1 = _pixel_rect(obj["bbox"])
            inner = (x0 + 3, y0 + 3, x1 - 3, y1 - 3)
            if inner[2] - inner[0] < 4 or inner[3] - inner[1] < 4:
                continue
            later = [_pixel_rect(o["bbox"]) for o in order[i + 1 :]]
            if any(
                a <= inner[2] and inner[0] <= c and b <= inner[3] and inner[1] <= d
                for a, b, c, d in later
            ):
                continue
            patch = pixels[inner[1] : inner[3] + 1, inner[0] : inner[2] + 1]
            mean = patch.reshape(-1, 3).mean(axis=0)
            assert np.abs(mean - category_colour(obj["category"])).max() < 12, obj
            if patch.size > 300:
                assert patch.reshape(-1, 3).std(axis=0).max() > 2  # textured, not a flat fill
            checked += 1
    assert checked > 40


def test_photo_background_is_textured_at_several_scales(photos: Path) -> None:
    """A photo's background varies at fine and at coarse scales (not a flat fill or a plain
    gradient): pixel-to-pixel differences and 32 px block means both spread."""
    game = gw_games(photos)[0]
    with Image.open(coco_path(photos, game["image"]["file_name"])) as im:
        gray = np.asarray(im.convert("L"), dtype=np.float64)
    fine = np.abs(np.diff(gray, axis=1)).mean()
    h, w = (s // 32 * 32 for s in gray.shape)
    blocks = gray[:h, :w].reshape(h // 32, 32, w // 32, 32).mean(axis=(1, 3))
    assert fine > 2 and blocks.std() > 5


@pytest.mark.slow
def test_photo_tree_builds_and_validates(photos: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    result = run_build(REPO / "recipes" / "ivg.yaml", photos, out, workers=1, progress=False)
    assert result.manifest["samples"] > 300
    report = validate_build(out)
    assert report.ok, report.problems[:5]


def test_photo_demo_md_says_what_the_images_are(photos: Path) -> None:
    text = (photos / "DEMO.md").read_text()
    assert "photo-like JPEGs" in text and "1024-1600 px on the long side" in text
    assert "Only these sources were written: guesswhat, invig." in text


def test_photo_images_of_one_size_differ_everywhere(photos: Path) -> None:
    """Random crops of the texture bank: no two images share their pixels."""
    landscape = [
        coco_path(photos, g["image"]["file_name"])
        for g in gw_games(photos)
        if (g["image"]["width"], g["image"]["height"]) == (640, 480)
    ]
    first, second = sorted(set(landscape))[:2]
    with Image.open(first) as a, Image.open(second) as b:
        diff = np.abs(np.asarray(a, dtype=np.int16) - np.asarray(b, dtype=np.int16))
    assert diff.mean() > 10
