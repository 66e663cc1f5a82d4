"""Grouped storage: the reader (tio_data.outputs.shard_reader) and its validation.

A per-sample demo build is regrouped here into grouped shards (each shard's samples
gathered by image into ImageGroup items, written with the project's ShardWriter, the
parquet and stats rebuilt), so that the reader and the validator are tested on the
format itself, with defects planted where a writer could go wrong; real grouped builds
(``storage: grouped``) are read beside per-sample builds in image order."""

from __future__ import annotations

import importlib.util
import json
import pickle
import shutil
import subprocess
import sys
import tarfile
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tio_data.core.schema import SCHEMA_VERSION, ImageGroup, Sample
from tio_data.io.files import dumps, write_json
from tio_data.io.shard_writer import ShardWriter
from tio_data.outputs.shard_files import SHARD_META_SCHEMA
from tio_data.outputs.shard_reader import (
    GroupedShardError,
    ShardReader,
    expand_groups,
    group_key,
    sample_pipeline,
    split_shards,
)
from tio_data.pipeline import run_build
from tio_data.tools.validate import PARQUET_COLUMNS, validate_build

REPO = Path(__file__).resolve().parents[1]
IVG = REPO / "recipes" / "ivg.yaml"


@dataclass
class Group:
    key: str
    jpg: bytes
    image: dict
    samples: list[dict]


def shard_items(path: Path) -> list[tuple[str, dict[str, bytes]]]:
    """(key, {ext: bytes}) of a shard, in tar order."""
    items: list[tuple[str, dict[str, bytes]]] = []
    with tarfile.open(path) as tar:
        for m in tar:
            key, _, ext = m.name.partition(".")
            if not items or items[-1][0] != key:
                items.append((key, {}))
            items[-1][1][ext] = tar.extractfile(m).read()  # type: ignore[union-attr]
    return items


def groups_of(build: Path) -> dict[str, list[Group]]:
    """Each shard's samples gathered by image (groups in order of their image's first
    sample, samples in shard order), keyed as the grouped format says: an image that
    already had a group in an earlier shard of the split is its next part."""
    manifest = json.loads((build / "manifest.json").read_text())
    parts: Counter[tuple[str, str]] = Counter()
    shards: dict[str, list[Group]] = {}
    for entry in manifest["shards"]:
        by_image: dict[str, Group] = {}
        for _, files in shard_items(build / entry["name"]):
            sample = json.loads(files["json"])
            image = sample["image"]
            ident = dumps(image)
            if ident not in by_image:
                base = group_key(image["source_sha256"], entry["epoch"])
                part = parts[(entry["split"], base)]
                parts[(entry["split"], base)] += 1
                by_image[ident] = Group(
                    group_key(image["source_sha256"], entry["epoch"], part), files["jpg"], image, []
                )
            by_image[ident].samples.append(sample)
        shards[entry["name"]] = list(by_image.values())
    return shards


def meta_row(sample: dict) -> tuple:
    """The sample's parquet row, as validate reads it (checked against the writer's rows
    in the first test)."""
    s = Sample.model_validate(sample)
    return tuple(column(s) for column in PARQUET_COLUMNS.values())


def write_grouped(src: Path, dst: Path, shards: dict[str, list[Group]]) -> None:
    """A copy of build ``src`` whose shards hold ``shards``' groups, with the parquet,
    stats and manifest rebuilt from those samples (so that a planted defect is the only
    thing wrong)."""
    shutil.copytree(src, dst)
    manifest = json.loads((dst / "manifest.json").read_text())
    counts: Counter[tuple[str, str, str, str]] = Counter()
    by_split: Counter[str] = Counter()
    for entry in manifest["shards"]:
        groups = shards[entry["name"]]
        path = dst / entry["name"]
        with ShardWriter(path) as w:
            for g in groups:
                group = ImageGroup.model_validate(
                    {
                        "schema_version": SCHEMA_VERSION,
                        "key": g.key,
                        "image": g.image,
                        "samples": g.samples,
                    }
                )
                w.add(g.key, {"jpg": g.jpg, "json": dumps(group.model_dump(mode="json")).encode()})
        samples = [s for g in groups for s in g.samples]
        rows = [dict(zip(PARQUET_COLUMNS, row, strict=True)) for row in map(meta_row, samples)]
        pq.write_table(
            pa.Table.from_pylist(rows, schema=SHARD_META_SCHEMA), path.with_suffix(".parquet")
        )
        stats_path = path.with_suffix(".stats.json")
        stats = json.loads(stats_path.read_text())
        per_shard = Counter(f"{s['source']}/{s['task']}/{s['style']}" for s in samples)
        stats.update(
            samples=len(samples),
            items=len(groups),
            bytes=w.bytes,
            sha256=w.sha256,
            counts=dict(per_shard),
        )
        write_json(stats_path, stats)
        entry.update(samples=len(samples), bytes=w.bytes, sha256=w.sha256)
        by_split[entry["split"]] += len(samples)
        counts.update((s["split"], s["source"], s["task"], s["style"]) for s in samples)
    for split, info in manifest["splits"].items():
        info["samples"] = by_split[split]
    manifest["counts"] = [
        {"split": a, "source": b, "task": c, "style": d, "samples": n}
        for (a, b, c, d), n in sorted(counts.items())
    ]
    manifest["storage"] = "grouped"
    write_json(dst / "manifest.json", manifest, indent=1)


def ivg_build(sources: Path, factory: pytest.TempPathFactory, shard: str) -> Path:
    """ivg in shards of 100 samples (6 train shards; test and validation one each)."""
    recipe = factory.mktemp("recipe") / "ivg.yaml"
    recipe.write_text(IVG.read_text().replace("max_samples: 1000", f"max_samples: 100{shard}"))
    out = factory.mktemp("build") / "out"
    run_build(recipe, sources, out, progress=False)
    return out


@pytest.fixture(scope="module")
def per_sample(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The default order: an image's samples spread over the split's shards."""
    return ivg_build(demo_sources, tmp_path_factory, "")


@pytest.fixture(scope="module")
def image_ordered(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return ivg_build(demo_sources, tmp_path_factory, "\n  order: image")


@pytest.fixture(scope="module")
def real_grouped(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return ivg_build(demo_sources, tmp_path_factory, "\n  storage: grouped")


@pytest.fixture(scope="module")
def grouped(per_sample: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("grouped") / "out"
    write_grouped(per_sample, out, groups_of(per_sample))
    return out


def items_of(source: Path, split: str | None) -> list[dict]:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # shardshuffle is set: webdataset must not warn
        return list(sample_pipeline(source, split))


def comparable(item: dict) -> tuple:
    return (item["__key__"], Path(item["__url__"]).name, item["jpg"], item["json"])


# ---------------------------------------------------------------- the format itself


@pytest.mark.slow
def test_the_regrouped_build_is_valid_and_stores_each_image_once_per_shard(
    per_sample: Path, grouped: Path
) -> None:
    report = validate_build(grouped)
    assert report.ok, report.problems[:5]
    reference = validate_build(per_sample)
    assert (report.samples, report.images) == (reference.samples, reference.images)
    groups = 0
    for name in split_shards(grouped, "train"):
        items = shard_items(Path(name))
        images = [json.loads(f["json"])["image"]["sha256"] for _, f in items]
        assert len(images) == len(set(images))  # one item per image in a shard
        groups += len(items)
        # the rebuilt parquet is the writer's, in expanded order
        original = pq.read_table(per_sample / Path(name).with_suffix(".parquet").name)
        rebuilt = pq.read_table(Path(name).with_suffix(".parquet"))
        order = {k: i for i, k in enumerate(original.column("key").to_pylist())}
        assert rebuilt.equals(original.take([order[k] for k in rebuilt.column("key").to_pylist()]))
    train = sum(
        e["samples"]
        for e in json.loads((grouped / "manifest.json").read_text())["shards"]
        if e["split"] == "train"
    )
    assert groups < train
    assert (grouped / "train-000000.tar").stat().st_size < (
        per_sample / "train-000000.tar"
    ).stat().st_size
    keys = [key for name in split_shards(grouped, "train") for key, _ in shard_items(Path(name))]
    assert len(keys) == len(set(keys)) and all(k.startswith("img_") for k in keys)
    assert any("_p" in k for k in keys)  # images spread over shards: later parts


def _copy(groups: dict[str, list[Group]]) -> dict[str, list[Group]]:
    return {
        name: [
            Group(g.key, g.jpg, json.loads(dumps(g.image)), json.loads(dumps(g.samples)))
            for g in gs
        ]
        for name, gs in groups.items()
    }


def _image_in_two_shards(groups: dict[str, list[Group]]) -> tuple[Group, Group]:
    """Two groups of one image in two train shards."""
    seen: dict[str, Group] = {}
    for name, gs in groups.items():
        for g in gs if name.startswith("train-") else []:
            if g.image["sha256"] in seen:
                return seen[g.image["sha256"]], g
            seen[g.image["sha256"]] = g
    raise AssertionError("no image has groups in two shards")


def _other_image(groups: dict[str, list[Group]]) -> None:
    g = next(g for g in groups["train-000001.tar"] if len(g.samples) > 1)
    g.samples[1]["image"]["orientation"] = 6 if g.image["orientation"] != 6 else 1


def _bytes_not_the_image(groups: dict[str, list[Group]]) -> None:
    groups["train-000002.tar"][3].jpg += b"\0"  # decodes the same; another sha256


def _duplicate_key(groups: dict[str, list[Group]]) -> None:
    first, later = _image_in_two_shards(groups)
    later.samples.append(json.loads(dumps(first.samples[0])))


def _group_key_of_another_image(groups: dict[str, list[Group]]) -> None:
    g = groups["test-000000.tar"][0]
    g.key = "img_" + "0" * 32


def _group_key_twice(groups: dict[str, list[Group]]) -> None:
    first, later = _image_in_two_shards(groups)
    later.key = first.key


@pytest.mark.slow
@pytest.mark.parametrize(
    ("plant", "problem"),
    [
        (_other_image, "the sample's image differs from its group's: orientation"),
        (_bytes_not_the_image, "image sha256 does not match the group's image.sha256"),
        (_duplicate_key, "key already used by another sample of this build"),
        (_group_key_of_another_image, "group key does not name its image's source sha256"),
        (_group_key_twice, "group key already used in split 'train'"),
    ],
)
def test_a_planted_defect_in_a_grouped_build_is_one_problem(
    per_sample: Path, tmp_path: Path, plant: Callable[[dict[str, list[Group]]], None], problem: str
) -> None:
    groups = _copy(groups_of(per_sample))
    plant(groups)
    write_grouped(per_sample, tmp_path / "out", groups)
    problems = validate_build(tmp_path / "out").problems
    assert len(problems) == 1 and problem in problems[0], problems


def _manifest_count(out: Path) -> str:
    m = json.loads((out / "manifest.json").read_text())
    m["shards"][1]["samples"] += 1
    write_json(out / "manifest.json", m, indent=1)
    return f"{m['shards'][1]['name']}: {m['shards'][1]['samples'] - 1} samples, manifest says"


def _stats_count(out: Path) -> str:
    path = out / "train-000003.stats.json"
    stats = json.loads(path.read_text())
    stats["samples"] -= 1
    write_json(path, stats)
    return f"train-000003.stats.json: says {stats['samples']} samples, the shard holds"


def _parquet_count(out: Path) -> str:
    path = out / "validation-000000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.slice(0, table.num_rows - 1), path)
    return f"validation-000000.parquet: {table.num_rows - 1} rows, the shard holds"


@pytest.mark.slow
@pytest.mark.parametrize("plant", [_manifest_count, _stats_count, _parquet_count])
def test_a_count_that_disagrees_with_the_grouped_shard_is_one_problem(
    grouped: Path, tmp_path: Path, plant: Callable[[Path], str]
) -> None:
    shutil.copytree(grouped, tmp_path / "out")
    problem = plant(tmp_path / "out")
    problems = validate_build(tmp_path / "out").problems
    assert len(problems) == 1 and problems[0].startswith(problem), problems


@pytest.mark.slow
@pytest.mark.parametrize("build", ["grouped", "real_grouped"])
def test_validation_decodes_each_image_of_a_grouped_build_once(
    build: str, monkeypatch: pytest.MonkeyPatch, request: pytest.FixtureRequest
) -> None:
    from tio_data.tools import validate

    grouped = request.getfixturevalue(build)

    decoded: Counter[bytes] = Counter()
    real = validate.decode_size

    def counting(jpeg: bytes) -> tuple[int, int]:
        decoded[jpeg] += 1
        return real(jpeg)

    monkeypatch.setattr(validate, "decode_size", counting)
    report = validate_build(grouped)
    assert report.ok, report.problems[:5]
    images = {
        k
        for t in grouped.glob("*.parquet")
        for k in pq.read_table(t).column("image_sha256").to_pylist()
    }
    assert sum(decoded.values()) == len(decoded) == len(images) == report.images


# ---------------------------------------------------------------- expand_groups / webdataset


@pytest.mark.slow
@pytest.mark.parametrize("split", ["train", "test"])
def test_expanding_gives_the_per_sample_items_byte_for_byte(
    per_sample: Path, grouped: Path, split: str
) -> None:
    """Every sample, byte-identical; in the per-sample order gathered by image (the
    per-sample order itself when that is image order)."""
    for name in split_shards(per_sample, split):
        shard = Path(name).name
        reference = [comparable(i) for i in items_of(per_sample / shard, None)]
        expanded = [comparable(i) for i in items_of(grouped / shard, None)]
        first_of_image: dict[bytes, int] = {}
        for i, item in enumerate(reference):
            first_of_image.setdefault(item[2], i)
        gathered = sorted(reference, key=lambda item: first_of_image[item[2]])
        assert expanded == gathered
        assert len(expanded) == len(reference) > 0


@pytest.mark.slow
def test_a_grouped_build_reads_as_the_per_sample_build_in_image_order(
    image_ordered: Path, real_grouped: Path
) -> None:
    for split in ("train", "validation", "test"):
        reference = [comparable(i) for i in items_of(image_ordered, split)]
        assert [comparable(i) for i in items_of(real_grouped, split)] == reference != []
    a, b = validate_build(image_ordered), validate_build(real_grouped)
    assert a.ok and b.ok, (a.problems[:3], b.problems[:3])
    assert (a.samples, a.images) == (b.samples, b.images)
    tars = [
        sum(p.stat().st_size for p in out.glob("*.tar")) for out in (image_ordered, real_grouped)
    ]
    assert tars[1] < tars[0]


def test_one_pipeline_reads_both_modes_and_decodes(per_sample: Path, grouped: Path) -> None:
    mixed = [str(per_sample / "train-000000.tar"), str(grouped / "train-000001.tar")]
    items = list(sample_pipeline(mixed).decode("pil"))
    reference = [
        *sample_pipeline(per_sample / "train-000000.tar").decode("pil"),
        *sample_pipeline(per_sample / "train-000001.tar").decode("pil"),
    ]
    assert sorted(i["__key__"] for i in items) == sorted(i["__key__"] for i in reference)
    by_key = {i["__key__"]: i for i in reference}
    for item in items:
        assert item["json"] == by_key[item["__key__"]]["json"]
        assert item["jpg"].size == (item["json"]["image"]["width"], item["json"]["image"]["height"])
    expected = {i["__key__"] for i in items_of(per_sample, "train")}
    assert {i["__key__"] for i in items_of(grouped, "train")} == expected


def test_the_pipeline_shuffles_shards_and_samples(grouped: Path) -> None:
    plain = [i["__key__"] for i in items_of(grouped, "train")]
    ds = sample_pipeline(grouped, "train", shuffle_shards=True, shuffle_buffer=200, seed=1)
    epochs = [[i["__key__"] for i in ds] for _ in range(2)]
    assert all(sorted(e) == sorted(plain) for e in epochs)
    assert plain != epochs[0] != epochs[1]


def _group_item(grouped: Path) -> dict:
    key, files = shard_items(grouped / "test-000000.tar")[0]
    return {"__key__": key, "__url__": "shard.tar", "jpg": files["jpg"], "json": files["json"]}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda g, i: g["samples"][0]["image"].update(width=1), "has another image"),
        (lambda g, i: g.update(key="img_other"), "says key 'img_other'"),
        (lambda g, i: g["samples"][0].update(key="a.b"), "has no valid key"),
        (lambda g, i: g.update(samples=[]), "at least one sample"),
        (lambda g, i: i.pop("jpg"), "expected jpg and json"),
    ],
)
def test_a_malformed_group_is_an_error_naming_shard_and_key(
    grouped: Path, change: Callable[[dict, dict], object], message: str
) -> None:
    item = _group_item(grouped)
    group = json.loads(item["json"])
    change(group, item)
    item["json"] = dumps(group).encode()
    with pytest.raises(GroupedShardError, match=message) as err:
        list(expand_groups([item]))
    assert f"shard.tar: group {item['__key__']!r}" in str(err.value)


def test_a_group_after_decode_is_an_error(grouped: Path) -> None:
    item = _group_item(grouped)
    item["json"] = json.loads(item["json"])
    with pytest.raises(GroupedShardError, match=r"before \.decode\(\)"):
        list(expand_groups([item]))


def test_per_sample_items_pass_through_unchanged(per_sample: Path) -> None:
    items = items_of(per_sample / "test-000000.tar", None)
    assert list(expand_groups(iter(items))) == items
    assert all(a is b for a, b in zip(expand_groups(items), items, strict=True))


# ---------------------------------------------------------------- worker and rank splitting


def keys_of_split(build: Path, split: str) -> list[str]:
    """The split's sample keys, from its parquet (one row per sample)."""
    tables = [Path(u).with_suffix(".parquet") for u in split_shards(build, split)]
    return [k for t in tables for k in pq.read_table(t, columns=["key"]).column("key").to_pylist()]


@pytest.mark.slow
@pytest.mark.parametrize("consumers", [1, 2, 4, 6, 7, 12])
def test_every_sample_once_over_any_number_of_consumers(grouped: Path, consumers: int) -> None:
    """6 train shards: by shard up to 6 consumers, by group beyond."""
    urls = split_shards(grouped, "train")
    assert len(urls) == 6
    reader = ShardReader(urls, shuffle_shards=True, shuffle_buffer=50, seed=3)
    for epoch in (0, 1):
        got = Counter(
            i["__key__"] for c in range(consumers) for i in reader.samples(c, consumers, epoch)
        )
        assert sorted(got) == sorted(keys_of_split(grouped, "train"))
        assert set(got.values()) == {1}
    assert reader.shard_order(0) != reader.shard_order(1)


def test_an_image_goes_to_one_consumer_when_splitting_by_item(grouped: Path) -> None:
    reader = ShardReader(split_shards(grouped, "test"))
    seen: dict[str, int] = {}
    for c in range(3):
        for item in reader.samples(c, 3):
            sha = json.loads(item["json"])["image"]["sha256"]
            assert seen.setdefault(sha, c) == c


# ShardSamples needs the torch extra; everything else here runs without it.
needs_torch = pytest.mark.skipif(
    importlib.util.find_spec("torch") is None, reason="torch (the torch extra) is not installed"
)


@pytest.mark.slow
@needs_torch
@pytest.mark.parametrize("name", ["grouped", "real_grouped", "per_sample"])
def test_a_dataloader_with_two_workers_over_one_shard_yields_every_sample_once(
    name: str, per_sample: Path, request: pytest.FixtureRequest
) -> None:
    from torch.utils.data import DataLoader

    from tio_data.outputs.shard_reader import ShardSamples

    build = request.getfixturevalue(name)
    assert len(split_shards(build, "test")) == 1
    ds = ShardSamples(build, "test", shuffle_buffer=16)
    got = Counter(i["__key__"] for i in DataLoader(ds, batch_size=None, num_workers=2))
    assert sorted(got) == sorted(keys_of_split(per_sample, "test"))
    assert set(got.values()) == {1}


@pytest.mark.slow
@needs_torch
def test_ranks_and_workers_cover_every_sample_once(grouped: Path) -> None:
    """2 ranks x 2 workers over 6 shards (by shard) and over the one test shard (by item)."""
    from torch.utils.data import DataLoader

    from tio_data.outputs.shard_reader import ShardSamples

    for split in ("train", "test"):
        got: Counter[str] = Counter()
        for rank in range(2):
            ds = ShardSamples(grouped, split, shuffle_shards=True, rank=rank, world_size=2)
            ds.set_epoch(1)
            got.update(i["__key__"] for i in DataLoader(ds, batch_size=None, num_workers=2))
        assert sorted(got) == sorted(keys_of_split(grouped, split))
        assert set(got.values()) == {1}


@needs_torch
def test_shard_samples_transform_and_pickle(grouped: Path) -> None:
    """A spawned worker gets the dataset pickled: the class is found by name, and the
    rank travels with it."""
    from tio_data.outputs.shard_reader import ShardSamples

    ds = ShardSamples(grouped, "test", rank=1, world_size=2, transform=len)
    copy = pickle.loads(pickle.dumps(ds))
    assert type(copy) is ShardSamples and (copy.rank, copy.world_size) == (1, 2)
    assert set(copy) == {4}  # __key__, __url__, jpg, json
    with pytest.raises(ValueError, match=r"rank 2 is not in 0\.\.1"):
        ShardSamples(grouped, "test", rank=2, world_size=2)
    with pytest.raises(ValueError, match="name the split"):
        ShardSamples(grouped)


@pytest.mark.slow
def test_the_reader_imports_without_torch() -> None:
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import tio_data.outputs.shard_reader as g, tio_data.tools.validate\n"
        "try:\n    g.ShardSamples\nexcept ImportError as e:\n    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "needs torch: pip install 'tio-data[torch]'" in out.stdout
