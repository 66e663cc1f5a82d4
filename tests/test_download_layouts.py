"""The layouts downloads produce, read without a recipe edit: an official image archive
unzipped where it lands (VisDial's ``VisualDialog_val2018/`` at the source folder, COCO's
``train2014/`` at the sources root) builds the same shards as the documented layout, and
the manifest says which folder it read; a ``datasets.save_to_disk`` folder (TiO's cache
layout) is read as the hub copy it was made from."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest
from cli_runs import trimmed_recipe

from tio_data.config.recipe import load_recipe
from tio_data.io.files import sha256_file
from tio_data.io.readers import iter_arrow_rows, saved_dataset_files
from tio_data.pipeline import run_build
from tio_data.pipeline.dry_plan import run_plan
from tio_data.sources import lock as lockfile
from tio_data.sources.catalog import load_catalog
from tio_data.sources.check import check_sources
from tio_data.sources.lock import SourcesLock
from tio_data.tools.validate import validate_build


def _shards_hash(out: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(out.glob("*.tar")) + sorted(out.glob("*.parquet")):
        h.update(p.name.encode())
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


@pytest.mark.slow  # two builds
def test_archives_unzipped_where_they_land_build_the_same_shards(
    demo_sources: Path, tmp_path: Path
) -> None:
    recipe = trimmed_recipe(tmp_path, "visdial")
    moved = tmp_path / "moved"
    shutil.copytree(demo_sources, moved)
    for name in ("VisualDialog_val2018", "VisualDialog_test2018"):
        (moved / "visdial" / "images" / name).rename(moved / "visdial" / name)
    (moved / "visdial" / "images").rmdir()
    (moved / "coco" / "train2014").rename(moved / "train2014")
    rel = "visdial/visdial_1.0_val.json"
    lock = lockfile.save(moved, SourcesLock().record(lockfile.entry_for(moved, rel, "local")))
    documented = run_build(recipe, demo_sources, tmp_path / "documented", progress=False)
    unzipped = run_build(recipe, moved, tmp_path / "unzipped", progress=False)
    assert documented.manifest["samples"] == unzipped.manifest["samples"] > 0
    assert _shards_hash(tmp_path / "documented") == _shards_hash(tmp_path / "unzipped")
    folders = {f["documented"]: f["used"] for f in unzipped.manifest["image_folders"]}
    assert folders["visdial/images/VisualDialog_val2018"] == "visdial/VisualDialog_val2018"
    assert folders["visdial/images/VisualDialog_test2018"] == "visdial/VisualDialog_test2018"
    assert folders["coco/train2014"] == "train2014"
    assert folders["coco/val2014"] == "coco/val2014"
    same = {f["documented"]: f["used"] for f in documented.manifest["image_folders"]}
    assert all(k == v for k, v in same.items()) and "coco/train2014" in same
    assert validate_build(tmp_path / "unzipped").ok
    # the lock of the sources folder, by its sha256, beside the inputs
    assert unzipped.manifest["sources_lock"]["sha256"] == sha256_file(lock)
    assert documented.manifest["sources_lock"] is None


def _save_to_disk(hub_copy: Path, dest: Path) -> Path:
    """The hub copy's parquet files loaded with ``datasets`` and saved as TiO saved them."""
    datasets = pytest.importorskip("datasets")
    files = {p.name.split("-")[0]: str(p) for p in sorted((hub_copy / "data").glob("*.parquet"))}
    datasets.load_dataset("parquet", data_files=files).save_to_disk(str(dest))
    return dest


def _counts(report: object) -> dict[str, object]:
    data = json.loads(report.model_dump_json())  # type: ignore[attr-defined]
    return {
        name: {k: v for k, v in source.items() if k != "files"}
        for name, source in data["sources"].items()
    } | {"samples": data["samples_total"]}


@pytest.mark.parametrize(
    ("source", "hub_copy", "extra"),
    [
        ("guesswhat", "variants/guesswhat-hub", "images: coco, options: {status: [success]}"),
        ("invig", "invig", "images: openimages"),
        ("refcoco", "variants/refcoco-hub", "images: coco"),
    ],
)
def test_a_save_to_disk_folder_reads_as_its_hub_copy(
    demo_sources: Path, tmp_path: Path, source: str, hub_copy: str, extra: str
) -> None:
    tree = tmp_path / "sources"
    tree.mkdir()
    for name in ("coco", "openimages", "DEMO.md"):
        (tree / name).symlink_to(demo_sources / name)
    (tree / "hub").symlink_to(demo_sources / hub_copy)
    _save_to_disk(demo_sources / hub_copy, tree / "saved")
    assert {s for s, _ in saved_dataset_files(tree / "saved")} >= {"train", "validation"}
    adapter = "refcoco" if source == "refcoco" else source
    plans = {}
    for folder in ("hub", "saved"):
        spec = f"sources:\n  {source}: {{adapter: {adapter}, path: {folder}, {extra}}}\n"
        recipe = trimmed_recipe(tmp_path, source, spec, name=f"{source}_{folder}")
        plans[folder] = _counts(run_plan(recipe, tree, progress=False))
    assert plans["saved"] == plans["hub"]
    assert plans["saved"]["samples"]


@pytest.mark.slow  # a build
def test_a_save_to_disk_folder_builds_and_validates(demo_sources: Path, tmp_path: Path) -> None:
    tree = tmp_path / "sources"
    tree.mkdir()
    (tree / "coco").symlink_to(demo_sources / "coco")
    _save_to_disk(demo_sources / "variants" / "guesswhat-hub", tree / "guesswhat")
    recipe = trimmed_recipe(tmp_path, "guesswhat")
    checked = check_sources(load_recipe(recipe), tree, load_catalog())
    assert checked.ok and not [f for s in checked.sources for f in s.findings], checked
    assert checked.sources[0].records_sampled > 0
    result = run_build(recipe, tree, tmp_path / "out", progress=False)
    inputs = [i["file"] for i in result.manifest["inputs"]]
    assert "guesswhat/train/data-00000-of-00001.arrow" in inputs
    assert result.manifest["samples"] > 0
    assert validate_build(tmp_path / "out").ok


def test_a_cut_arrow_file_is_one_reject(demo_sources: Path, tmp_path: Path) -> None:
    saved = _save_to_disk(demo_sources / "variants" / "guesswhat-hub", tmp_path / "saved")
    arrow = saved / "train" / "data-00000-of-00001.arrow"
    whole = list(iter_arrow_rows(arrow))
    assert len(whole) == 120 and all(hasattr(r, "value") for r in whole)
    arrow.write_bytes(arrow.read_bytes()[: arrow.stat().st_size // 2])
    items = list(iter_arrow_rows(arrow))
    assert items[-1].reason == "file_unreadable"  # type: ignore[union-attr]
    assert sum(1 for i in items if getattr(i, "reason", None)) == 1
