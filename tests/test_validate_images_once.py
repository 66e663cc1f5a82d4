"""Validation decodes each distinct stored image once per build, not once per sample,
even when an image's samples are spread over many shards (per-sample storage in hashed
order); the verdict is kept by the sha256 of the bytes actually stored, so a damaged
copy of an image seen intact elsewhere is still found. (Grouped builds: in
test_grouped_reader.py.)"""

from __future__ import annotations

import shutil
import tarfile
from collections import Counter
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from tio_data.io.shard_writer import ShardWriter
from tio_data.pipeline import run_build
from tio_data.tools import validate
from tio_data.tools.validate import validate_build

REPO = Path(__file__).resolve().parents[1]
IVG = REPO / "recipes" / "ivg.yaml"


@pytest.fixture(scope="module")
def built(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    recipe = tmp_path_factory.mktemp("recipe") / "ivg.yaml"
    recipe.write_text(IVG.read_text().replace("max_samples: 1000", "max_samples: 100"))
    out = tmp_path_factory.mktemp("out") / "ivg"
    run_build(recipe, demo_sources, out, progress=False)
    return out


def shards_of_image(out: Path) -> dict[str, set[str]]:
    """image sha256 -> the shards that hold one of its samples (from the parquet)."""
    found: dict[str, set[str]] = {}
    for table in sorted(out.glob("*.parquet")):
        for sha in pq.read_table(table, columns=["image_sha256"]).column(0).to_pylist():
            found.setdefault(sha, set()).add(table.with_suffix(".tar").name)
    return found


@pytest.mark.slow
def test_each_distinct_image_is_decoded_once(built: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    images = shards_of_image(built)
    assert max(len(s) for s in images.values()) >= 3  # images repeat across shards
    decoded: Counter[bytes] = Counter()
    real = validate.decode_size

    def counting(jpeg: bytes) -> tuple[int, int]:
        decoded[jpeg] += 1
        return real(jpeg)

    monkeypatch.setattr(validate, "decode_size", counting)
    report = validate_build(built)
    assert report.ok, report.problems[:5]
    assert sum(decoded.values()) == len(decoded) == len(images) == report.images
    assert report.images < report.samples / 3


@pytest.mark.slow
def test_a_damaged_copy_of_an_image_seen_intact_is_still_found(built: Path, tmp_path: Path) -> None:
    """The last shard's first sample whose image an earlier shard holds intact: its
    bytes are truncated; the verdict of the intact bytes must not cover them."""
    images = shards_of_image(built)
    copy = tmp_path / "copy"
    shutil.copytree(built, copy)
    shard = copy / "train-000004.tar"
    with tarfile.open(shard) as tar:
        members = [(m.name, tar.extractfile(m).read()) for m in tar]  # type: ignore[union-attr]
    table = pq.read_table(shard.with_suffix(".parquet"), columns=["key", "image_sha256"])
    damaged = next(
        key
        for key, sha in zip(*(c.to_pylist() for c in table.columns), strict=True)
        if min(images[sha]) < shard.name
    )
    with ShardWriter(shard) as w:
        for (jpg_name, jpg), (_, js) in zip(members[::2], members[1::2], strict=True):
            key = jpg_name.partition(".")[0]
            w.add(key, {"jpg": jpg[: len(jpg) // 2] if key == damaged else jpg, "json": js})
    problems = validate_build(copy).problems
    where = f"train-000004.tar:{damaged}: "
    assert where + "image sha256 does not match the sample's image.sha256" in problems
    assert any(p.startswith(where + "image does not decode") for p in problems), problems
