"""One COCO photo reached through several sources has one global id: an evaluation ref of
RefCOCO (testA) keeps that photo out of the GuessWhat?! and LLaVA training records that
use it, and the manifest reports the removals per source."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import polars as pl
import pytest
from PIL import Image

from tio_data.adapters.refcoco import load_refs
from tio_data.demo.hostile import GuessWhatFile, coco_image_info, coco_object, guesswhat_game
from tio_data.pipeline import run_build
from tio_data.tools.validate import validate_build

pytestmark = pytest.mark.slow  # builds, runs or servers: not in scripts/test.sh --quick

REPO = Path(__file__).resolve().parents[1]
FULL = REPO / "recipes" / "full.yaml"


def test_a_refcoco_testa_photo_leaves_every_training_source(
    demo_sources: Path, tmp_path: Path
) -> None:
    tree = tmp_path / "tree"
    shutil.copytree(demo_sources, tree)
    refs = load_refs(tree / "refcoco" / "refcoco" / "refs(unc).p")
    image_id = next(r["image_id"] for r in refs if r["split"] == "testA")
    photo = tree / "coco" / "train2014" / f"COCO_train2014_{image_id:012d}.jpg"
    with Image.open(photo) as im:
        width, height = im.size

    # a GuessWhat?! train game on that photo
    with GuessWhatFile(tree, "train") as gw:
        game = guesswhat_game(
            gw.games()[0],
            987654321,
            image=coco_image_info(image_id, width, height),
            objects=[coco_object(987654322, [10.0, 10.0, width / 2, height / 2])],
        )
        gw.append(game)
    # a LLaVA train conversation on it, by its COCO 2017 name (found under train2014)
    llava = tree / "llava" / "conversation_58k.json"
    items = json.loads(llava.read_text())
    items.append(
        {
            "id": f"{image_id:012d}",
            "image": f"{image_id:012d}.jpg",
            "conversations": [
                {"from": "human", "value": "<image>\nwhat is in the picture?"},
                {"from": "gpt", "value": "a few coloured shapes."},
            ],
        }
    )
    llava.write_text(json.dumps(items, indent=1))

    out = tmp_path / "out"
    m = run_build(FULL, tree, out, progress=False).manifest
    assert validate_build(out).ok
    evaluation = json.loads((out / "evaluation_images.json").read_text())
    assert f"coco.{image_id}" in evaluation["image_ids"]
    train = pl.read_parquet(
        [out / e["name"].replace(".tar", ".parquet") for e in m["shards"] if e["split"] == "train"]
    )
    assert f"coco.{image_id}" not in set(train["image_id"].to_list())
    # exactly the two planted records are removed, each reported under its own source
    before = run_build(FULL, demo_sources, tmp_path / "before", progress=False).manifest
    by_source, was = m["exclusion"]["by_source"], before["exclusion"]["by_source"]
    for source in ("guesswhat", "llava_conversation_58k"):
        assert by_source[source]["records_by_id"] == was[source]["records_by_id"] + 1
        assert m["sources"][source]["excluded"] == before["sources"][source]["excluded"] + 1
    # both planted records are excluded, not rejected, and the accounting adds up
    for source in ("guesswhat", "llava_conversation_58k"):
        rec = m["sources"][source]
        assert rec["read"] == rec["rejected"] + rec["excluded"] + rec["not_drawn"] + rec["used"]
