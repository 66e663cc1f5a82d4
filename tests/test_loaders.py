"""tio_data.loaders: decoded items (RGB image, sample JSON, target box in the image's
frame, optional resize to TiO's input), a webdataset pipeline, a torch IterableDataset
under a real DataLoader with two workers (a split of several shards and one of a single
shard, both storage modes), batching, and random access through the wids index."""

from __future__ import annotations

import io
import json
import math
import tarfile
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from PIL import Image

from tio_data.loaders import (
    TIO_INPUT_SIZE,
    LoaderError,
    ShardsInPlace,
    collate_samples,
    decode_group,
    decode_sample,
    torch_dataset,
    wds_pipeline,
    wids_dataset,
)
from tio_data.outputs.dataset_card import write_hub_files
from tio_data.pipeline import run_build

REPO = Path(__file__).resolve().parents[1]
IVG = REPO / "recipes" / "ivg.yaml"


def build(demo_sources: Path, tmp: Path, name: str, shard: str) -> Path:
    recipe = tmp / f"{name}.yaml"
    recipe.write_text(f"extends: {IVG}\nname: {name}\nshard: {shard}\n")
    out = tmp / "out"
    run_build(recipe, demo_sources, out, progress=False)
    if not (out / "README.md").exists():  # until finalize writes the hub files itself
        write_hub_files(out, json.loads((out / "manifest.json").read_text()))
    return out


@pytest.fixture(scope="module")
def per_sample(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """train: 3 shards; validation and test: 1 shard each."""
    tmp = tmp_path_factory.mktemp("loaders")
    return build(demo_sources, tmp, "ivg_loaders", "{max_samples: 200}")


@pytest.fixture(scope="module")
def grouped(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("loaders-grouped")
    return build(demo_sources, tmp, "ivg_loaders_grouped", "{max_samples: 200, storage: grouped}")


def samples_of(out: Path, split: str) -> dict[str, dict[str, Any]]:
    """Every sample of a split by key, from the tars (groups expanded), with its JPEG."""
    manifest = json.loads((out / "manifest.json").read_text())
    found: dict[str, dict[str, Any]] = {}
    for entry in sorted(manifest["shards"], key=lambda e: e["name"]):
        if entry["split"] != split:
            continue
        with tarfile.open(out / entry["name"]) as tar:
            members = {m.name: tar.extractfile(m).read() for m in tar}  # type: ignore[union-attr]
        for name, data in members.items():
            if name.endswith(".json"):
                item = json.loads(data)
                jpg = members[name[: -len("json")] + "jpg"]
                for s in item.get("samples", [item]):
                    found[s["key"]] = {"json": s, "jpg": jpg}
    assert found
    return found


def check_item(
    item: dict[str, Any], expected: dict[str, Any], size: tuple[int, int] | None
) -> None:
    sample = expected["json"]
    assert item["json"] == sample
    image = item["image"]
    assert isinstance(image, Image.Image) and image.mode == "RGB"
    w, h = sample["image"]["width"], sample["image"]["height"]
    assert image.size == (size or (w, h))
    box = sample["target"]["box"]
    if size is None:
        assert list(item["box"]) == box  # a tuple (a DataLoader without collate_fn: a list)
        with Image.open(io.BytesIO(expected["jpg"])) as raw:
            assert image.tobytes() == raw.convert("RGB").tobytes()
    else:  # the same region of the resized image: x by w'/w, y by h'/h
        sx, sy = size[0] / w, size[1] / h
        want = (box[0] * sx, box[1] * sy, box[2] * sx, box[3] * sy)
        assert all(
            math.isclose(a, b, rel_tol=1e-12) for a, b in zip(item["box"], want, strict=True)
        )


# --------------------------------------------------------------------------- decoding


@pytest.mark.slow
@pytest.mark.parametrize("resize", [None, TIO_INPUT_SIZE])
def test_wds_pipeline_gives_every_sample_decoded_with_its_box(
    per_sample: Path, resize: tuple[int, int] | None
) -> None:
    expected = samples_of(per_sample, "train")
    items = list(wds_pipeline(per_sample, "train", resize=resize))
    assert sorted(i["__key__"] for i in items) == sorted(expected)
    for item in items:
        check_item(item, expected[item["__key__"]], resize)
        assert item["__url__"].endswith(".tar")


@pytest.mark.slow
def test_the_resize_is_tios_bicubic_warp(per_sample: Path) -> None:
    """TiO warps every image to 512x512 with Pillow's bicubic filter (its
    ``T.Resize((512, 512), BICUBIC)`` on a PIL image is ``Image.resize``)."""
    item = next(iter(wds_pipeline(per_sample, "validation", resize=512)))
    raw = samples_of(per_sample, "validation")[item["__key__"]]["jpg"]
    with Image.open(io.BytesIO(raw)) as img:
        want = img.convert("RGB").resize((512, 512), Image.Resampling.BICUBIC)
    assert item["image"].tobytes() == want.tobytes()
    assert TIO_INPUT_SIZE == (512, 512)


@pytest.mark.slow
def test_grouped_and_per_sample_builds_give_the_same_items(per_sample: Path, grouped: Path) -> None:
    a = {i["__key__"]: i for i in wds_pipeline(per_sample, "test")}
    b = {i["__key__"]: i for i in wds_pipeline(grouped, "test")}
    assert a.keys() == b.keys()
    for key, item in a.items():
        assert {**item["json"], "recipe": None} == {**b[key]["json"], "recipe": None}
        assert item["box"] == b[key]["box"]
        assert item["image"].tobytes() == b[key]["image"].tobytes()


def raw_item(out: Path, split: str) -> dict[str, Any]:
    key, s = next(iter(samples_of(out, split).items()))
    return {
        "__key__": key,
        "__url__": "x.tar",
        "jpg": s["jpg"],
        "json": json.dumps(s["json"]).encode(),
    }


def test_decode_refuses_what_it_cannot_decode(per_sample: Path) -> None:
    item = raw_item(per_sample, "validation")
    sample = json.loads(item["json"])
    sample["image"]["width"] += 1  # the JSON says another size than the JPEG has
    with pytest.raises(LoaderError, match=rf"x\.tar: '{item['__key__']}': the image is"):
        decode_sample({**item, "json": json.dumps(sample).encode()})
    with pytest.raises(LoaderError, match="does not decode"):
        decode_sample({**item, "jpg": item["jpg"][: len(item["jpg"]) // 3]})
    with pytest.raises(LoaderError, match="does not parse"):
        decode_sample({**item, "json": b"{"})
    with pytest.raises(LoaderError, match="not bytes"):
        decode_sample({**item, "json": sample})
    group = {"key": "g", "image": sample["image"], "samples": [sample]}
    with pytest.raises(LoaderError, match="an image group"):
        decode_sample({**item, "json": json.dumps(group).encode()})
    with pytest.raises(LoaderError, match="not an image group"):
        decode_group(item)
    for bad in (0, (512,), (512, -1), 1.5):
        with pytest.raises(ValueError, match="resize"):
            decode_sample(item, resize=bad)  # type: ignore[arg-type]


def test_a_sample_without_target_has_no_box(per_sample: Path) -> None:
    item = raw_item(per_sample, "validation")
    sample = json.loads(item["json"])
    sample["target"] = None
    got = decode_sample({**item, "json": json.dumps(sample).encode()}, resize=TIO_INPUT_SIZE)
    assert got["box"] is None and got["image"].size == TIO_INPUT_SIZE


# --------------------------------------------------------------------------- torch


@pytest.mark.slow
@pytest.mark.parametrize("build_name", ["per_sample", "grouped"])
@pytest.mark.parametrize("split", ["train", "validation"])  # 3 shards; 1 shard, 2 workers
def test_torch_loader_with_two_workers_gives_every_sample_once(
    build_name: str, split: str, request: pytest.FixtureRequest
) -> None:
    from torch.utils.data import DataLoader

    out = request.getfixturevalue(build_name)
    expected = samples_of(out, split)
    dataset = torch_dataset(out, split, shuffle_shards=True, shuffle_buffer=50, seed=3)
    items = list(DataLoader(dataset, batch_size=None, num_workers=2))
    assert Counter(i["__key__"] for i in items) == Counter(expected.keys())
    for item in items:
        check_item(item, expected[item["__key__"]], None)


@pytest.mark.slow
def test_torch_batches_of_resized_images(per_sample: Path) -> None:
    import torch
    from torch.utils.data import DataLoader

    expected = samples_of(per_sample, "train")
    dataset = torch_dataset(per_sample, "train", resize=TIO_INPUT_SIZE)
    loader = DataLoader(dataset, batch_size=16, num_workers=2, collate_fn=collate_samples)
    keys = []
    for batch in loader:
        n = len(batch["__key__"])
        assert batch["image"].shape == (n, 3, 512, 512) and batch["image"].dtype == torch.uint8
        assert batch["box"].shape == (n, 4) and bool(batch["has_box"].all())
        for key, box, src in zip(batch["__key__"], batch["box"], batch["src_text"], strict=True):
            sample = expected[key]["json"]
            w, h = sample["image"]["width"], sample["image"]["height"]
            x1, y1, x2, y2 = sample["target"]["box"]
            want = torch.tensor([x1 * 512 / w, y1 * 512 / h, x2 * 512 / w, y2 * 512 / h])
            assert torch.allclose(box, want) and src == sample["src_text"]
        keys += batch["__key__"]
    assert sorted(keys) == sorted(expected)


def test_collate_marks_missing_boxes_and_refuses_mixed_sizes(per_sample: Path) -> None:
    item = decode_sample(raw_item(per_sample, "validation"), resize=TIO_INPUT_SIZE)
    batch = collate_samples([item, {**item, "box": None}])
    assert batch["has_box"].tolist() == [True, False]
    assert not batch["box"][1].isfinite().any() and batch["box"][0].isfinite().all()
    small = {**item, "image": item["image"].resize((8, 8))}
    with pytest.raises(ValueError, match="resize=TIO_INPUT_SIZE"):
        collate_samples([item, small])


def test_wds_pipeline_under_a_dataloader_with_more_workers_than_shards(per_sample: Path) -> None:
    from torch.utils.data import DataLoader

    expected = samples_of(per_sample, "validation")
    items = list(DataLoader(wds_pipeline(per_sample, "validation"), batch_size=None, num_workers=2))
    assert Counter(i["__key__"] for i in items) == Counter(expected.keys())


# --------------------------------------------------------------------------- wids


@pytest.mark.slow
def test_wids_dataset_random_access(per_sample: Path, grouped: Path) -> None:
    pytest.importorskip("wids")
    expected = samples_of(per_sample, "train")
    in_order = [i["__key__"] for i in wds_pipeline(per_sample, "train")]
    ds = wids_dataset(per_sample, "train", resize=TIO_INPUT_SIZE)
    assert len(ds) == len(in_order)
    for i in (0, 1, 199, 200, len(in_order) - 1):
        item = ds[i]
        assert item["__key__"] == in_order[i]
        check_item(item, expected[item["__key__"]], TIO_INPUT_SIZE)
    # grouped: item i is the i-th image group, with each of its samples' boxes
    groups = wids_dataset(grouped, "train")
    group = groups[len(groups) - 1]
    assert [s["target"]["box"] for s in group["json"]["samples"]] == [
        list(b) for b in group["boxes"]
    ]
    assert group["image"].size == (
        group["json"]["image"]["width"],
        group["json"]["image"]["height"],
    )


@pytest.mark.slow
def test_wids_reads_shards_in_place_and_never_stale(demo_sources: Path, tmp_path: Path) -> None:
    """No copy, no file beside the shards; a shard rebuilt at the same path is read anew."""
    pytest.importorskip("wids")
    links = tmp_path / "links"
    out = build(demo_sources, tmp_path, "ivg_wids", "{max_samples: 200}")
    before = sorted(p.name for p in out.iterdir())
    first = samples_of(out, "validation")
    import wids

    def first_key() -> str:
        ds = wids.ShardListDataset(
            str(out / "validation.wids.json"), localname=ShardsInPlace(links), transformations=[]
        )
        return ds[0]["__key__"]

    key = first_key()
    assert key in first
    assert sorted(p.name for p in out.iterdir()) == before
    assert all(p.is_symlink() for p in links.iterdir())
    # the shard's path now holds other bytes (the test split's shard), as after a rebuild
    (out / "validation-000000.tar").write_bytes((out / "test-000000.tar").read_bytes())
    index = json.loads((out / "validation.wids.json").read_text())
    index["shardlist"][0]["nsamples"] = json.loads((out / "test.wids.json").read_text())[
        "shardlist"
    ][0]["nsamples"]
    (out / "validation.wids.json").write_text(json.dumps(index))
    assert first_key() == next(iter(samples_of(out, "test")))


def test_shards_in_place_refuses_a_folder_others_can_write(
    tmp_path: Path, per_sample: Path
) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    with pytest.raises(PermissionError, match="only it can write"):
        ShardsInPlace(shared)(str(per_sample / "test-000000.tar"))
    with pytest.raises(FileNotFoundError, match="no such shard"):
        ShardsInPlace(tmp_path / "mine")(str(per_sample / "test-000099.tar"))
    link = ShardsInPlace(tmp_path / "mine")(f"file://{per_sample / 'test-000000.tar'}")
    assert Path(link).resolve() == (per_sample / "test-000000.tar").resolve()
