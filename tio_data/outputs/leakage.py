"""The evaluation images of a build and the check that none reached the training split:
the plan computes the set (by global id and by sha256 of the bytes) into
``OUT/evaluation_images.json``; :func:`find_leaks` scans the training shards' metadata
for any of them, and the build fails if it finds one (``tio-data validate`` runs it too).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import polars as pl

from tio_data.io.files import read_json

MAX_REPORTED = 20


@dataclass(frozen=True)
class EvaluationSet:
    ids: frozenset[str]
    sha256: frozenset[str]

    @classmethod
    def read(cls, path: Path) -> EvaluationSet:
        data = read_json(path)
        return cls(frozenset(data["image_ids"]), frozenset(data["sha256"]))

    def leak(self, image_id: str, *hashes: str) -> str | None:
        """Why an image is an evaluation image, or None."""
        if image_id in self.ids:
            return f"image id {image_id} is an evaluation image"
        for h in hashes:
            if h in self.sha256:
                return f"image {image_id} has the bytes of an evaluation image (sha256 {h})"
        return None


def find_leaks(shard_tables: list[Path], evaluation: EvaluationSet) -> list[str]:
    """One line per training sample whose image is an evaluation image (at most
    :data:`MAX_REPORTED`), read from the shards' parquet metadata."""
    if not shard_tables:
        return []
    ids = pl.Series(sorted(evaluation.ids), dtype=pl.String).implode()
    hashes = pl.Series(sorted(evaluation.sha256), dtype=pl.String).implode()
    found = (
        pl.scan_parquet(shard_tables, include_file_paths="shard", glob=False)
        .filter(
            pl.col("image_id").is_in(ids)
            | pl.col("image_sha256").is_in(hashes)
            | pl.col("image_source_sha256").is_in(hashes)
        )
        .select("shard", "key", "image_id", "image_sha256", "image_source_sha256")
        .head(MAX_REPORTED)
        .collect()
    )
    lines = []
    for row in found.iter_rows(named=True):
        why = evaluation.leak(row["image_id"], row["image_sha256"], row["image_source_sha256"])
        lines.append(f"{Path(row['shard']).with_suffix('.tar').name}:{row['key']}: {why}")
    return lines
