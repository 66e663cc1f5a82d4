"""The default build (per-sample storage, pass-through images, full verification) writes
the bytes it wrote before the image stage existed: a change to these hashes is a change
to every corpus built with the defaults, so it is made on purpose or not at all.

The hash covers every shard (tar) and its metadata (parquet) of two demo builds, in file
name order. JPEGs that must be converted (PNG sources) are encoded by this environment's
Pillow: a Pillow upgrade may change them; then re-pin after checking that only those
images changed.

History of the pins:
- the image stage (issue 7) kept the bytes of the build before it: 69f9908d... (ivg) and
  3e796bb4... (full);
- token lengths (issue 8) added the sample's ``tokens`` field (null without a tokenizer)
  and four parquet columns: every image byte and every other JSON field unchanged
  (checked member by member against the previous build).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from tio_data.pipeline import run_build

pytestmark = pytest.mark.slow  # builds, runs or servers: not in scripts/test.sh --quick

REPO = Path(__file__).resolve().parents[1]

GOLDEN = {
    "ivg": "8136811b72094289248079598b9236b9190894af0d84c10cffff25e032f9a36d",
    "full": "9c7d512566f8f9b6bb1380fa6a3292927de4e831a19fe89ad1a39efcd9920b05",
}


def build_hash(out: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(out.glob("*.tar")) + sorted(out.glob("*.parquet")):
        h.update(p.name.encode())
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


@pytest.mark.parametrize("recipe", sorted(GOLDEN))
def test_default_build_bytes_are_pinned(recipe: str, demo_sources: Path, tmp_path: Path) -> None:
    out = tmp_path / recipe
    run_build(REPO / "recipes" / f"{recipe}.yaml", demo_sources, out, progress=False)
    assert build_hash(out) == GOLDEN[recipe]
