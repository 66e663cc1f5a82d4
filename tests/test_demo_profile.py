"""The ``tio`` demo profile: TiO's record counts, photos shared across sources, cached, the same
bytes every run (issue 16). On a small fraction of the profile, so that the checks are quick."""

from __future__ import annotations

import csv
import gzip
import hashlib
import json
import pickle
from pathlib import Path

import pytest
from cli_runs import FULL, run
from PIL import Image

from tio_data.demo import DemoSummary
from tio_data.demo.profile import TIO, write_profile_sources
from tio_data.demo.tree import PROFILE_MARKER

FRACTION = 0.003


def _hashes(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, DemoSummary, bool]:
    root = tmp_path_factory.mktemp("profile") / "tio"
    summary, cached = write_profile_sources(root, "tio", fraction=FRACTION)
    return root, summary, cached


@pytest.fixture(scope="module")
def tree(written: tuple[Path, DemoSummary, bool]) -> Path:
    return written[0]


def test_counts_per_source_and_split(written: tuple[Path, DemoSummary, bool]) -> None:
    root, summary, cached = written
    assert not cached
    assert summary.records == TIO.scaled(FRACTION)
    assert TIO.scaled(1.0) == TIO.counts
    assert TIO.counts["guesswhat/train"] == 92_136 and TIO.counts["visdial/train"] == 123_287
    llava = [k for k in TIO.counts if k.startswith("llava")]
    assert sum(TIO.counts[k] for k in llava) == 308_000
    assert not (root / "variants").exists()  # no recipe of the mixture reads them


def test_two_generations_are_byte_identical(tree: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    write_profile_sources(again, "tio", fraction=FRACTION)
    assert _hashes(again) == _hashes(tree)


def test_the_marker_makes_a_rerun_a_no_op(tree: Path) -> None:
    marker = json.loads((tree / PROFILE_MARKER).read_text())
    assert marker["profile"] == "tio" and marker["fraction"] == FRACTION
    assert marker["generator"].startswith("tio-data ")
    before = {p: p.stat().st_mtime_ns for p in tree.rglob("*")}
    summary, cached = write_profile_sources(tree, "tio", fraction=FRACTION)
    assert cached and summary.records == TIO.scaled(FRACTION)
    assert {p: p.stat().st_mtime_ns for p in tree.rglob("*")} == before


def test_another_fraction_rewrites_the_tree(tmp_path: Path) -> None:
    root = tmp_path / "t"
    write_profile_sources(root, "tio", fraction=0.0005)
    (root / "coco" / "stray.txt").write_text("left by a previous tree")
    summary, cached = write_profile_sources(root, "tio", fraction=0.0006)
    assert not cached and summary.records == TIO.scaled(0.0006)
    assert not (root / "coco" / "stray.txt").exists()
    assert json.loads((root / PROFILE_MARKER).read_text())["fraction"] == 0.0006


def _guesswhat_ids(tree: Path, split: str) -> set[int]:
    with gzip.open(tree / f"guesswhat/guesswhat.{split}.jsonl.gz", "rt") as fh:
        return {json.loads(line)["image"]["id"] for line in fh}


def _refcoco_ids(tree: Path, dataset: str, split_by: str) -> set[int]:
    refs = pickle.loads((tree / f"refcoco/{dataset}/refs({split_by}).p").read_bytes())
    return {r["image_id"] for r in refs}


def test_photos_are_shared_across_sources_as_in_the_real_data(tree: Path) -> None:
    guesswhat = _guesswhat_ids(tree, "train")
    guesswhat_eval = _guesswhat_ids(tree, "valid") | _guesswhat_ids(tree, "test")
    refcoco = _refcoco_ids(tree, "refcoco", "unc")
    refcocog = _refcoco_ids(tree, "refcocog", "umd")
    assert guesswhat & refcoco and guesswhat & refcocog
    visdial = {
        d["image_id"]
        for d in json.loads((tree / "visdial/visdial_1.0_train.json").read_text())["data"][
            "dialogs"
        ]
    }
    assert visdial & guesswhat and visdial & refcoco
    assert visdial & guesswhat_eval  # VisDial's training dialogs on evaluation images: excluded
    llava = {
        int(item["id"]) for item in json.loads((tree / "llava/conversation_58k.json").read_text())
    }
    assert llava & visdial and llava & guesswhat
    import pyarrow.parquet as pq

    invig = {
        row["global_image_id"].split(".", 1)[1]
        for row in pq.read_table(tree / "invig/data/train-00000-of-00001.parquet").to_pylist()
    }
    with open(tree / "openimages/oidv6-train-annotations-bbox.csv", newline="") as fh:
        openimages = {row["ImageID"] for row in csv.DictReader(fh)}
    assert invig & openimages


def test_distinct_images_have_distinct_bytes(tree: Path) -> None:
    """The image stage dedups by sha256 and the plan excludes evaluation images by content:
    two different photos must never be the same bytes."""
    images = [p for p in tree.rglob("*.jpg") if p.is_file()]
    assert len(images) > 500
    assert len({hashlib.sha256(p.read_bytes()).digest() for p in images}) == len(images)
    with Image.open(images[0]) as im:
        assert 64 <= im.width <= 128 and 48 <= im.height <= 96  # thumbnails


@pytest.mark.slow
def test_a_photo_subset(tmp_path: Path) -> None:
    summary, _ = write_profile_sources(
        tmp_path / "t", "tio", fraction=FRACTION, photos=3, workers=0
    )
    assert summary.photos == 3
    sizes = []
    for p in (tmp_path / "t").rglob("*.jpg"):
        with Image.open(p) as im:
            sizes.append(im.width)
    assert sum(w >= 480 for w in sizes) == 3


@pytest.mark.slow
def test_full_recipe_builds_and_validates(tree: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    build = run(
        "build",
        "--recipe",
        str(FULL),
        "--sources",
        str(tree),
        "--out",
        str(out),
        "--no-progress",
        timeout=900,
    )
    assert build.proc.returncode == 0, build.proc.stderr[-2000:]
    assert run("validate", str(out)).proc.returncode == 0
    manifest = json.loads((out / "manifest.json").read_text())
    counts = TIO.scaled(FRACTION)
    for source, figures in manifest["sources"].items():
        assert figures["read"] == sum(n for k, n in counts.items() if k.split("/")[0] == source)
    excluded = manifest["exclusion"]["by_source"]
    for source in ("visdial", "llava_conversation_58k", "refcoco"):
        assert excluded[source]["records_by_id"] > 0  # the overlaps reach the exclusion
    assert all(v["records_by_content"] == 0 for v in excluded.values())


@pytest.mark.slow
def test_cli_profile_is_cached_and_an_unknown_profile_is_one_error_line(tmp_path: Path) -> None:
    root = tmp_path / "cli"
    args = ("make-demo-sources", str(root), "--profile", "tio", "--fraction", "0.0005")
    first = run(*args)
    assert first.proc.returncode == 0 and "guesswhat:" in first.proc.stdout
    second = run(*args)
    assert second.proc.returncode == 0 and "up to date" in second.proc.stdout
    bad = run("make-demo-sources", str(tmp_path / "x"), "--profile", "nope")
    assert bad.proc.returncode == 2 and "unknown profile" in bad.error_lines[0]
