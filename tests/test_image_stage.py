"""The image stage (each distinct image handled once), the image order of the plan and
grouped storage, on the scale-1 demo tree."""

from __future__ import annotations

import json
import tarfile
from collections import Counter
from pathlib import Path

import pyarrow.parquet as pq
import pytest

import tio_data.pipeline.image_stage as image_stage
from tio_data.core.schema import ImageGroup
from tio_data.io.files import dumps
from tio_data.pipeline import run_build

pytestmark = pytest.mark.slow  # builds, runs or servers: not in scripts/test.sh --quick

REPO = Path(__file__).resolve().parents[1]
IVG = REPO / "recipes" / "ivg.yaml"
FULL = REPO / "recipes" / "full.yaml"


def _recipe(
    tmp_path: Path, name: str, extra: str, base: Path = IVG, recipe_name: str | None = None
) -> Path:
    """A recipe extending ``base``; ``recipe_name`` (default ``name``) is what samples carry."""
    path = tmp_path / f"{name}.yaml"
    path.write_text(
        f"version: 1\nname: {recipe_name or name}\nextends: {base}\n{extra}", encoding="utf-8"
    )
    return path


def _items(tar_path: Path) -> list[tuple[str, dict[str, bytes]]]:
    """(key, {ext: bytes}) of every item of a shard, in tar order."""
    items: dict[str, dict[str, bytes]] = {}
    with tarfile.open(tar_path) as tar:
        for member in tar.getmembers():
            key, ext = member.name.split(".", 1)
            fh = tar.extractfile(member)
            assert fh is not None
            items.setdefault(key, {})[ext] = fh.read()
    return list(items.items())


def _per_sample_items(out: Path) -> dict[str, tuple[bytes, bytes]]:
    """sample key -> (jpg, json) of a per_sample build."""
    found = {}
    for tar in sorted(out.glob("*.tar")):
        for key, files in _items(tar):
            found[key] = (files["jpg"], files["json"])
    return found


def test_each_distinct_image_is_prepared_once(
    demo_sources: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Across all sources of the full recipe (COCO images are shared by GuessWhat?!,
    RefCOCO, VisDial, LLaVA and the COCO instances), one prepare per distinct image."""
    calls: Counter[str] = Counter()
    real = image_stage.prepare_shard_image

    def counting(data: bytes, **kw):
        calls[kw["scanned"].sha256] += 1
        return real(data, **kw)

    monkeypatch.setattr(image_stage, "prepare_shard_image", counting)
    out = tmp_path / "out"
    m = run_build(FULL, demo_sources, out, progress=False, keep_work=True).manifest
    assert calls and max(calls.values()) == 1
    assert m["images"]["distinct"] == len(calls)
    assert m["images"]["stored"] + sum(m["images"]["refused"].values()) == len(calls)
    # every image a shard holds was prepared, and no image that no pool can draw
    shown = set(pq.read_table(sorted(out.glob("*.parquet"))).column("image_source_sha256"))
    assert {s.as_py() for s in shown} <= set(calls)


def test_images_of_records_no_split_draws_are_not_decoded(
    demo_sources: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """GuessWhat?! kept only for its evaluation images (no output split draws from it)
    costs no stored image: the stage's work is the pools' images, here InViG's alone, and
    GuessWhat?!'s evaluation images are decoded (reduced) only for the near-copy check's
    hash, never stored (``hash_only``)."""
    remove = "    remove:\n      - {source: guesswhat}\n"
    recipe = _recipe(
        tmp_path,
        "invig-only",
        "splits:\n  train:\n    round_total_to: 1\n"  # a train split of InViG's alone
        + remove
        + "".join(f"  {s}:\n{remove}" for s in ("validation", "test")),
    )
    calls: list[str] = []
    real = image_stage.prepare_shard_image

    def counting(data: bytes, **kw):
        calls.append(kw["scanned"].sha256)
        return real(data, **kw)

    monkeypatch.setattr(image_stage, "prepare_shard_image", counting)
    out = tmp_path / "out"
    m = run_build(recipe, demo_sources, out, progress=False, keep_work=True).manifest
    assert m["sources"]["guesswhat"]["used"] == 0
    import pyarrow as pa
    import pyarrow.compute

    with pa.memory_map(str(out / ".work" / "prepared" / "wanted.arrow")) as mm:
        wanted = pa.ipc.open_file(mm).read_all()
    stored = wanted.filter(pa.compute.invert(wanted.column("hash_only")))
    paths = stored.column("image_path").to_pylist()
    assert paths and all(p.startswith("openimages/") for p in paths if p)
    assert len(calls) == len(set(calls)) == stored.num_rows
    only = wanted.filter(wanted.column("hash_only")).column("image_path").to_pylist()
    assert only and all(p.startswith("coco/") for p in only)  # GuessWhat?!'s val/test photos
    assert m["images"]["distinct"] == stored.num_rows  # the manifest counts stored work only


def test_image_order_keeps_an_image_in_one_shard(demo_sources: Path, tmp_path: Path) -> None:
    """order: image: images in hashed order, an image's samples adjacent and in one shard;
    the same samples as the default order, only their order differs."""
    recipe = _recipe(tmp_path, "by-image", "shard:\n  max_samples: 40\n  order: image\n")
    by_image = run_build(recipe, demo_sources, tmp_path / "img", progress=False).manifest
    default = run_build(
        _recipe(tmp_path, "default", "shard:\n  max_samples: 40\n"),
        demo_sources,
        tmp_path / "def",
        progress=False,
    ).manifest
    assert by_image["samples"] == default["samples"]
    a, b = _per_sample_items(tmp_path / "img"), _per_sample_items(tmp_path / "def")
    assert set(a) == set(b)
    assert all(a[k][0] == b[k][0] for k in a)  # the same image bytes per sample
    shards_of_image: dict[tuple[str, str], set[str]] = {}
    for tar in sorted((tmp_path / "img").glob("*.tar")):
        shas = [json.loads(f["json"])["image"]["source_sha256"] for _, f in _items(tar)]
        runs = [s for i, s in enumerate(shas) if i == 0 or s != shas[i - 1]]
        assert len(runs) == len(set(runs)), f"{tar.name}: an image's samples are not adjacent"
        split = tar.name.split("-")[0]
        for s in set(shas):
            shards_of_image.setdefault((split, s), set()).add(tar.name)
    assert all(len(v) == 1 for v in shards_of_image.values())
    assert all(e["samples"] <= 40 for e in by_image["shards"])


def test_an_image_with_more_samples_than_a_shard_is_cut_into_parts(
    demo_sources: Path, tmp_path: Path
) -> None:
    recipe = _recipe(tmp_path, "tiny", "shard:\n  max_samples: 2\n  storage: grouped\n")
    m = run_build(recipe, demo_sources, tmp_path / "out", progress=False).manifest
    keys = [k for tar in sorted((tmp_path / "out").glob("*.tar")) for k, _ in _items(tar)]
    assert any(k.endswith("_p1") for k in keys)
    assert all(e["samples"] <= 2 for e in m["shards"])


def test_grouped_storage_holds_each_image_once_per_shard_and_the_same_samples(
    demo_sources: Path, tmp_path: Path
) -> None:
    """Each grouped item is an image stored once with its samples, each sample exactly
    the JSON a per_sample build of the same order holds, and the image bytes the same."""
    grouped = _recipe(
        tmp_path, "grouped", "shard:\n  max_samples: 60\n  storage: grouped\n", recipe_name="x"
    )
    ordered = _recipe(
        tmp_path, "ordered", "shard:\n  max_samples: 60\n  order: image\n", recipe_name="x"
    )
    mg = run_build(grouped, demo_sources, tmp_path / "g", progress=False).manifest
    mo = run_build(ordered, demo_sources, tmp_path / "o", progress=False).manifest
    assert mg["storage"] == "grouped" and mo["storage"] == "per_sample"
    assert mg["samples"] == mo["samples"]
    per_sample = _per_sample_items(tmp_path / "o")
    expanded: list[str] = []
    group_bytes = 0
    for tar in sorted((tmp_path / "g").glob("*.tar")):
        items = _items(tar)
        images = [json.loads(f["json"])["image"]["sha256"] for _, f in items]
        assert len(images) == len(set(images)), f"{tar.name} stores an image twice"
        for key, files in items:
            group = ImageGroup.model_validate_json(files["json"])
            assert group.key == key and key.startswith("img_")
            group_bytes += len(files["jpg"])
            for sample in group.samples:
                jpg, js = per_sample[sample.key]
                assert files["jpg"] == jpg
                assert dumps(sample.model_dump(mode="json")).encode() == js
                assert sample.image == group.image
                expanded.append(sample.key)
    assert sorted(expanded) == sorted(per_sample)
    # the order inside the grouped shards is the per_sample build's order
    ordered_keys = [k for tar in sorted((tmp_path / "o").glob("*.tar")) for k, _ in _items(tar)]
    assert expanded == ordered_keys
    # each stored image once per shard: far fewer bytes than one copy per sample
    total = sum(e["bytes"] for e in mg["shards"])
    assert total < sum(e["bytes"] for e in mo["shards"])
    assert sum(e["items"] for e in mg["shards"]) < mg["samples"]
    assert group_bytes <= total


def test_grouped_order_sample_is_refused(tmp_path: Path) -> None:
    from tio_data.config.recipe import RecipeError, load_recipe

    recipe = _recipe(tmp_path, "bad", "shard:\n  storage: grouped\n  order: sample\n")
    with pytest.raises(RecipeError, match="order: image"):
        load_recipe(recipe)


@pytest.mark.parametrize("storage", ["per_sample", "grouped"])
def test_two_workers_write_the_same_bytes(storage: str, demo_sources: Path, tmp_path: Path) -> None:
    recipe = _recipe(
        tmp_path, storage, f"shard:\n  max_samples: 50\n  storage: {storage}\n", base=FULL
    )
    one = run_build(recipe, demo_sources, tmp_path / "one", progress=False, workers=1)
    two = run_build(recipe, demo_sources, tmp_path / "two", progress=False, workers=2)
    assert one.manifest == two.manifest
    for f in sorted((tmp_path / "one").iterdir()):
        if f.is_file() and not f.name.startswith("."):
            assert (tmp_path / "two" / f.name).read_bytes() == f.read_bytes(), f.name


def test_a_killed_image_stage_resumes(
    demo_sources: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A failure in the middle of the image stage leaves finished slices done; the rerun
    prepares only the rest and writes the same bytes as an uninterrupted build."""
    reference = tmp_path / "reference"
    run_build(FULL, demo_sources, reference, progress=False)
    out = tmp_path / "out"
    real = image_stage.run_image_task

    def fail_on_second(ctx, index):
        if index == 1:
            raise KeyboardInterrupt
        return real(ctx, index)

    monkeypatch.setattr("tio_data.pipeline.run_image_task", fail_on_second)
    with pytest.raises(KeyboardInterrupt):
        run_build(FULL, demo_sources, out, progress=False)
    assert (out / ".work" / "prepared" / "00000.done").exists()
    monkeypatch.undo()
    prepared: list[str] = []
    real_prepare = image_stage.prepare_shard_image

    def counting(data: bytes, **kw):
        prepared.append(kw["scanned"].sha256)
        return real_prepare(data, **kw)

    monkeypatch.setattr(image_stage, "prepare_shard_image", counting)
    run_build(FULL, demo_sources, out, progress=False)
    # only the slices after the finished one were prepared again
    distinct = json.loads((reference / "manifest.json").read_text())["images"]["distinct"]
    assert len(prepared) == distinct - image_stage.IMAGES_PER_TASK
    for f in sorted(reference.glob("*.tar")):
        assert (out / f.name).read_bytes() == f.read_bytes()


def test_reencode_resizes_images_and_boxes_but_not_tokens(
    demo_sources: Path, tmp_path: Path
) -> None:
    """reencode to max_side 64 (the demo images are 96-256 px): every stored image fits,
    its JSON size is the stored one, the target box is scaled into it, and the texts and
    tokens are those of the passthrough build (tokens are normalized)."""
    from PIL import Image

    from tio_data.tools.validate import validate_build

    recipe = _recipe(
        tmp_path,
        "small",
        "images:\n  mode: reencode\n  max_side: 64\n  quality: 80\n",
        recipe_name="x",
    )
    plain = _recipe(tmp_path, "plain", "", recipe_name="x")
    m = run_build(recipe, demo_sources, tmp_path / "re", progress=False).manifest
    run_build(plain, demo_sources, tmp_path / "pt", progress=False)
    assert validate_build(tmp_path / "re").ok
    assert m["images"]["mode"] == "reencode" and m["images"]["resized"] > 0
    assert m["images"]["codec"] in {"simplejpeg", "pillow"} and m["images"]["codec_version"]
    small, big = _per_sample_items(tmp_path / "re"), _per_sample_items(tmp_path / "pt")
    assert set(small) == set(big)
    import io

    for key, (jpg, js) in small.items():
        a, b = json.loads(js), json.loads(big[key][1])
        with Image.open(io.BytesIO(jpg)) as im:
            assert im.size == (a["image"]["width"], a["image"]["height"])
            assert max(im.size) <= 64
        assert (a["src_text"], a["tgt_text"]) == (b["src_text"], b["tgt_text"])
        if b["target"] is None:
            assert a["target"] is None
            continue
        assert a["target"]["tokens"] == b["target"]["tokens"]
        sx = a["image"]["width"] / b["image"]["width"]
        sy = a["image"]["height"] / b["image"]["height"]
        expected = [b["target"]["box"][i] * (sx if i % 2 == 0 else sy) for i in range(4)]
        assert a["target"]["box"] == pytest.approx(expected)
