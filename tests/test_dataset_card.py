"""The build folder as a dataset the hub tooling reads (tio_data.outputs.dataset_card): the card's
YAML, ``datasets.load_dataset(OUT)`` on every split with images and boxes (per-sample and
grouped), a shard whose first samples all come from one source, the shard lists and
patterns, the wids index and its random access, the card's own loading snippets."""

from __future__ import annotations

import json
import re
import shutil
import tarfile
from pathlib import Path
from typing import Any

import pytest
import yaml

from tio_data.io.shard_writer import ShardWriter
from tio_data.outputs.dataset_card import (
    CARD,
    card_features,
    shard_pattern,
    shards_txt_name,
    split_patterns,
    wids_index_name,
    write_hub_files,
)
from tio_data.pipeline import run_build

datasets = pytest.importorskip("datasets")

REPO = Path(__file__).resolve().parents[1]
IVG = REPO / "recipes" / "ivg.yaml"


def tar_items(path: Path) -> list[tuple[str, dict[str, bytes]]]:
    """(key, {ext: bytes}) of a shard, in tar order."""
    items: list[tuple[str, dict[str, bytes]]] = []
    with tarfile.open(path) as tar:
        for m in tar:
            key, _, ext = m.name.partition(".")
            if not items or items[-1][0] != key:
                items.append((key, {}))
            items[-1][1][ext] = tar.extractfile(m).read()  # type: ignore[union-attr]
    return items


def split_items(out: Path, manifest: dict, split: str) -> list[tuple[str, dict[str, bytes]]]:
    names = sorted(e["name"] for e in manifest["shards"] if e["split"] == split)
    return [item for name in names for item in tar_items(out / name)]


def hub_files(out: Path, manifest: dict[str, Any]) -> dict[str, bytes]:
    """Write the hub files of a finished build (as finalize does) and return them; when the
    build already wrote them, they must be the same bytes."""
    before = {p.name: p.read_bytes() for p in out.glob("*") if p.name.endswith((".md", ".txt"))}
    before.update({p.name: p.read_bytes() for p in out.glob("*.wids.json")})
    names = write_hub_files(out, manifest)
    after = {n: (out / n).read_bytes() for n in names}
    if CARD in before:  # wired into finalize: the build's own files
        assert before == after
    return after


def build(recipe: Path, sources: Path, out: Path) -> dict[str, Any]:
    run_build(recipe, sources, out, progress=False)
    manifest = json.loads((out / "manifest.json").read_text())
    hub_files(out, manifest)
    return manifest


def recipe(tmp: Path, name: str, text: str) -> Path:
    path = tmp / f"{name}.yaml"
    path.write_text(f"extends: {IVG}\nname: {name}\n{text}")
    return path


def load(out: Path, cache: Path) -> Any:
    return datasets.load_dataset(str(out), cache_dir=str(cache))


@pytest.fixture(scope="module")
def per_sample(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """ivg with several train shards (and one-shard validation and test splits)."""
    tmp = tmp_path_factory.mktemp("card")
    build(recipe(tmp, "ivg_small_shards", "shard: {max_samples: 200}\n"), demo_sources, tmp / "out")
    return tmp / "out"


@pytest.fixture(scope="module")
def grouped(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("card-grouped")
    text = "shard: {max_samples: 200, storage: grouped}\n"
    build(recipe(tmp, "ivg_grouped", text), demo_sources, tmp / "out")
    return tmp / "out"


def manifest_of(out: Path) -> dict[str, Any]:
    return json.loads((out / "manifest.json").read_text())


def front_matter(out: Path) -> dict[str, Any]:
    text = (out / CARD).read_text(encoding="utf-8")
    match = re.match(r"^---\n(.*?)\n---\n", text, re.S)
    assert match, "the card starts with a YAML header"
    return yaml.safe_load(match[1])


# --------------------------------------------------------------------------- the card


@pytest.mark.slow
def test_card_yaml_parses_and_lists_every_shard(per_sample: Path) -> None:
    m = manifest_of(per_sample)
    header = front_matter(per_sample)
    (config,) = header["configs"]
    listed = {f["split"]: f["path"] for f in config["data_files"]}
    shards = {s: sorted(e["name"] for e in m["shards"] if e["split"] == s) for s in m["splits"]}
    assert listed == shards
    assert len(listed["train"]) == 3  # 512 samples, 200 a shard
    assert all(name.endswith(".tar") for names in listed.values() for name in names)
    assert header["dataset_info"]["features"] == card_features("per_sample")
    # how datasets reads it: the configs and the features, not inferred ones
    from datasets.info import DatasetInfosDict
    from datasets.utils.metadata import MetadataConfigs
    from huggingface_hub import DatasetCard  # what datasets reads a card with

    data = DatasetCard.load(per_sample / CARD).data
    assert MetadataConfigs.from_dataset_card_data(data)["default"]["data_files"]
    from tio_data.outputs.hf_features import sample_features

    assert DatasetInfosDict.from_dataset_card_data(data)["default"].features == sample_features()


def test_card_body_names_recipe_sources_licences_and_the_paper(per_sample: Path) -> None:
    m = manifest_of(per_sample)
    text = (per_sample / CARD).read_text(encoding="utf-8")
    assert m["recipe"]["sha256"] in text
    assert m["recipe"]["resolved"]["description"].strip() in text
    for row in m["paper_table"]:
        assert (
            f"| {row['source']} | {row['images']:,} | {row['records']:,} | {row['samples']:,} |"
            in text
        )
        assert f"{row['paper_samples']:,}" in text
    for source in m["recipe"]["resolved"]["sources"]:
        assert re.search(rf"^\| {source} \| .+ \| see the source's terms \|", text, re.M), source
    assert "GuessWhat?! Visual object discovery through multi-modal dialogue" in text
    assert "InViG: Interactive Visual-Language Disambiguation" in text
    assert "Microsoft COCO" in text and "Open Images" in text  # the images they show


def test_shard_lists_patterns_and_determinism(per_sample: Path) -> None:
    import braceexpand

    m = manifest_of(per_sample)
    patterns = split_patterns(m)
    assert patterns == {
        "test": "test-000000.tar",
        "train": "train-{000000..000002}.tar",
        "validation": "validation-000000.tar",
    }
    for split, pattern in patterns.items():
        names = (per_sample / shards_txt_name(split)).read_text().splitlines()
        assert names == sorted(e["name"] for e in m["shards"] if e["split"] == split)
        assert list(braceexpand.braceexpand(pattern)) == names
    first = {p.name: p.read_bytes() for p in per_sample.iterdir() if p.is_file()}
    assert write_hub_files(per_sample, m) == sorted(
        [CARD, *(f(s) for s in m["splits"] for f in (shards_txt_name, wids_index_name))]
    )
    assert {p.name: p.read_bytes() for p in per_sample.iterdir() if p.is_file()} == first


def test_shard_pattern_needs_one_splits_consecutive_shards() -> None:
    assert shard_pattern(["a_b-000003.tar", "a_b-000004.tar"]) == "a_b-{000003..000004}.tar"
    for bad in ([], ["train-000000.tar", "train-000002.tar"], ["train-000000.tar", "x-000001.tar"]):
        with pytest.raises(ValueError):
            shard_pattern(bad)


# --------------------------------------------------------------------------- datasets


def rows_equal_tar(ds: Any, items: list[tuple[str, dict[str, bytes]]]) -> None:
    """Every row is its tar item: key, the whole JSON (every field typed as declared, nulls
    kept), and the image bytes."""
    assert [r["__key__"] for r in ds] == [k for k, _ in items]
    for row, (_, files) in zip(ds, items, strict=True):
        assert row["json"] == json.loads(files["json"])
    raw = ds.cast_column("jpg", datasets.Image(decode=False))
    assert [r["jpg"]["bytes"] for r in raw] == [f["jpg"] for _, f in items]


@pytest.mark.slow
def test_load_dataset_returns_every_split_with_images_and_boxes(
    per_sample: Path, tmp_path: Path
) -> None:
    from tio_data.outputs.hf_features import sample_features

    m = manifest_of(per_sample)
    ds = load(per_sample, tmp_path / "hf")
    assert set(ds) == set(m["splits"])
    for split, info in m["splits"].items():
        assert ds[split].num_rows == info["samples"]
        assert ds[split].features == sample_features()
        rows_equal_tar(ds[split], split_items(per_sample, m, split))
    row = ds["train"][0]
    image, sample = row["jpg"], row["json"]
    assert image.size == (sample["image"]["width"], sample["image"]["height"])
    x1, y1, x2, y2 = sample["target"]["box"]
    assert 0 <= x1 < x2 <= image.size[0] and 0 <= y1 < y2 <= image.size[1]


@pytest.mark.slow
def test_a_shard_whose_first_samples_come_from_one_source_loads(
    demo_sources: Path, tmp_path: Path
) -> None:
    """InViG's parquet rows have ``provenance.row`` and a null ``line``, GuessWhat?!'s jsonl
    the reverse, VisDial's answers no target: a shard of InViG first, then GuessWhat?!, then
    VisDial (and one of VisDial first) is what inference from the first samples cannot
    type. The card's declared features load it."""
    mix = tmp_path / "mix.yaml"
    mix.write_text(
        "version: 1\nname: mix\nseed: 0\ntrain_split: train\nsources:\n"
        "  guesswhat: {adapter: guesswhat, path: guesswhat, images: coco}\n"
        "  invig: {adapter: invig, path: invig, images: openimages}\n"
        "  visdial: {adapter: visdial, path: visdial}\n"
        "splits:\n  train:\n    tasks:\n"
        "      - {source: invig, task: invig_grounding, p: 1.0}\n"
        "      - {source: guesswhat, task: guesswhat_grounding, p: 1.0}\n"
        "      - {source: visdial, task: visdial_answer, p: 1.0}\n"
    )
    out = tmp_path / "out"
    m = build(mix, demo_sources, out)
    by_source: dict[str, list[tuple[str, dict[str, bytes]]]] = {}
    for key, files in split_items(out, m, "train"):
        by_source.setdefault(json.loads(files["json"])["source"], []).append((key, files))
    invig, guesswhat, visdial = by_source["invig"], by_source["guesswhat"], by_source["visdial"]
    assert min(len(invig), len(guesswhat), len(visdial)) >= 8
    half = len(visdial) // 2
    orders = [
        invig[: len(invig) // 2] + guesswhat[: len(guesswhat) // 2] + visdial[:half],
        visdial[half:] + invig[len(invig) // 2 :] + guesswhat[len(guesswhat) // 2 :],
    ]
    for e in m["shards"]:
        (out / e["name"]).unlink()
    m["shards"] = []
    for i, order in enumerate(orders):
        name = f"train-{i:06d}.tar"
        with ShardWriter(out / name) as w:
            for key, files in order:
                w.add(key, {"jpg": files["jpg"], "json": files["json"]})
        n = len(order)
        m["shards"].append(
            {"name": name, "split": "train", "epoch": 0, "samples": n, "items": n}
            | {"bytes": w.bytes, "sha256": w.sha256}
        )
    (out / "manifest.json").write_text(json.dumps(m))
    write_hub_files(out, m)

    for name in ("train-000000.tar", "train-000001.tar"):  # what the card prevents
        with pytest.raises(datasets.exceptions.DatasetGenerationError):
            datasets.load_dataset(
                "webdataset",
                data_files={"train": str(out / name)},
                cache_dir=str(tmp_path / f"inferred-{name}"),
            )
    train = load(out, tmp_path / "hf")["train"]
    assert train.num_rows == sum(len(o) for o in orders)
    rows_equal_tar(train, [item for o in orders for item in o])
    first = train[0]["json"]
    assert first["provenance"]["line"] is None and first["provenance"]["row"] is not None
    later = train[len(orders[0]) - 1]["json"]
    assert later["source"] == "visdial" and later["target"] is None


@pytest.mark.slow
def test_load_dataset_on_a_grouped_build_gives_image_groups(grouped: Path, tmp_path: Path) -> None:
    """With storage: grouped a row is a tar item, an image group (``json.samples``)."""
    m = manifest_of(grouped)
    assert front_matter(grouped)["dataset_info"]["features"] == card_features("grouped")
    ds = load(grouped, tmp_path / "hf")
    for split in m["splits"]:
        items = sum(e["items"] for e in m["shards"] if e["split"] == split)
        assert ds[split].num_rows == items < m["splits"][split]["samples"]
        assert sum(len(r["samples"]) for r in ds[split]["json"]) == m["splits"][split]["samples"]
        rows_equal_tar(ds[split], split_items(grouped, m, split))
    group = ds["train"][0]
    assert group["jpg"].size == (group["json"]["image"]["width"], group["json"]["image"]["height"])
    assert all(s["target"]["box"] for s in group["json"]["samples"])


# --------------------------------------------------------------------------- wids


@pytest.mark.parametrize("build_name", ["per_sample", "grouped"])
def test_wids_random_access_returns_the_right_item(
    build_name: str, request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    """The index's urls are relative: the folder is moved first. Item i is the split's
    i-th tar item (a sample, or an image group), compared with the tar."""
    wids = pytest.importorskip("wids")
    from tio_data.loaders import ShardsInPlace

    moved = tmp_path / "moved"
    shutil.copytree(request.getfixturevalue(build_name), moved)
    m = manifest_of(moved)
    for split in m["splits"]:
        index = json.loads((moved / wids_index_name(split)).read_text())
        assert index["__kind__"] == "wids-shard-index-v1" and index["wids_version"] == 1
        entries = sorted((e for e in m["shards"] if e["split"] == split), key=lambda e: e["name"])
        assert [s["url"] for s in index["shardlist"]] == [e["name"] for e in entries]
        assert [s["nsamples"] for s in index["shardlist"]] == [e["items"] for e in entries]
        items = split_items(moved, m, split)
        ds = wids.ShardListDataset(
            str(moved / wids_index_name(split)), localname=ShardsInPlace(), transformations=[]
        )
        assert len(ds) == len(items)
        for i in sorted({0, len(items) // 2, len(items) - 1, *range(0, len(items), 37)}):
            got = ds[i]
            key, files = items[i]
            assert got["__key__"] == key
            assert got[".json"].getvalue() == files["json"]
            assert got[".jpg"].getvalue() == files["jpg"]
            assert Path(got["__shard__"]).parent == moved


# --------------------------------------------------------------------------- the card's snippets


def card_snippets(out: Path) -> list[str]:
    text = (out / CARD).read_text(encoding="utf-8")
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    return [b.replace('OUT = "path/to/this/folder"', f"OUT = {str(out)!r}") for b in blocks]


@pytest.mark.slow
@pytest.mark.parametrize("build_name", ["per_sample", "grouped"])
def test_the_cards_loading_snippets_run(
    build_name: str, request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    pytest.importorskip("wids")
    out = request.getfixturevalue(build_name)
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf"))
    snippets = card_snippets(out)
    assert len(snippets) == 4
    m = manifest_of(out)
    for code in snippets:
        scope: dict[str, Any] = {}
        exec(compile(code, f"{out.name}/{CARD}", "exec"), scope)
        if "load_dataset" in code:
            assert set(scope["ds"]) == set(m["splits"])
        elif "wids_dataset" in code:  # tio_data.loaders: per-sample items
            assert scope["item"]["image"].mode == "RGB"
            assert sum(1 for _ in scope["ds"]) == m["splits"]["train"]["samples"]
        elif "ShardListDataset" in code:  # wids: tar items
            assert len(scope["ds"]) == sum(e["items"] for e in m["shards"] if e["split"] == "train")
        else:
            assert "WebDataset" in code
            assert sum(1 for _ in scope["ds"]) == m["splits"]["train"]["samples"]
