"""The build's on-disk layout (:class:`WorkDir`) and the small file helpers every stage
shares. Every task writes its outputs under temporary names and renames them into place,
then writes its ``.done`` marker last, so a killed build never leaves a file that looks
complete, and a rerun skips exactly the tasks that finished.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tio_data.io.files import write_json
from tio_data.outputs.names import (
    EVALUATION_IMAGES,
    LOCK,
    MANIFEST,
    REJECTS,
    STATS_SUFFIX,
    shard_stem,
)


@dataclass(frozen=True)
class WorkDir:
    """The paths of a build folder and of its resumable state, named here once:

    ::

        OUT/
          manifest.json               written last: its presence means the build finished
          rejects.jsonl
          evaluation_images.json      the evaluation image ids and sha256s kept out of train
          .tio-data.lock              held (flock) while a build runs in this folder
          {split}-{index:06d}.tar     WebDataset shards
          {split}-{index:06d}.parquet one metadata row per sample (img2dataset style)
          {split}-{index:06d}.stats.json
          .work.trash-{pid}/          .work renamed after success, then removed (rerun: finished)
          .manifest.json.deleting     an --overwrite in progress: the old manifest, deleted last
          .work/                      resumable state; removed after success unless --keep-work
            config.json               what this work dir is for (recipe hash, tool version)
            scan/{source}/{i:04d}.index.arrow + .arrow + .rejects.jsonl + .stats.json + .done
            images/                   embedded source images, content-addressed
            prepared/wanted.arrow     the image stage's work: one row per distinct image
            prepared/{i:05d}.pack + .arrow + .done   the JPEGs of a slice, and their index
            prepared/index.arrow      every slice's index, merged (sha256 order)
            plan/{split}.parquet, plan.json
            plan/near_duplicates.jsonl  training images near an evaluation image, a pair a line
            write/{split}-{index:06d}.rejects.jsonl + .done
    """

    out: Path

    @property
    def work(self) -> Path:
        return self.out / ".work"

    @property
    def config(self) -> Path:
        return self.work / "config.json"

    @property
    def images(self) -> Path:
        return self.work / "images"

    @property
    def prepared(self) -> Path:
        """The image stage's folder: each distinct image verified, converted, encoded."""
        return self.work / "prepared"

    @property
    def images_wanted(self) -> Path:
        return self.prepared / "wanted.arrow"

    def image_task_base(self, index: int) -> Path:
        return self.prepared / f"{index:05d}"

    def image_pack(self, index: int) -> Path:
        return self.prepared / f"{index:05d}.pack"

    def image_index_part(self, index: int) -> Path:
        return self.prepared / f"{index:05d}.arrow"

    @property
    def image_index(self) -> Path:
        return self.prepared / "index.arrow"

    def scan_base(self, source: str, index: int) -> Path:
        return self.work / "scan" / source / f"{index:04d}"

    @property
    def plan_dir(self) -> Path:
        return self.work / "plan"

    def plan_table(self, split: str) -> Path:
        return self.plan_dir / f"{split}.parquet"

    @property
    def plan_rejects(self) -> Path:
        """The plan's rejects: records read twice (first occurrence kept), then records
        whose image the image stage refused."""
        return self.plan_dir / "plan.rejects.jsonl"

    @property
    def plan_summary(self) -> Path:
        return self.plan_dir / "plan.json"

    @property
    def plan_evaluation_images(self) -> Path:
        """The evaluation image set the plan kept out of training, read by finalize's
        leakage check (and copied to OUT as :attr:`evaluation_images`)."""
        return self.plan_dir / EVALUATION_IMAGES

    @property
    def plan_near_duplicates(self) -> Path:
        """Every (training image, evaluation image) pair within ``leakage.max_distance``
        (JSON lines, :class:`tio_data.outputs.manifest.NearPair`), sorted by distance then
        hashes; the manifest keeps the closest."""
        return self.plan_dir / "near_duplicates.jsonl"

    def shard_name(self, split: str, index: int) -> str:
        return shard_stem(split, index)

    def shard_tar(self, split: str, index: int) -> Path:
        return self.out / f"{self.shard_name(split, index)}.tar"

    def shard_parquet(self, split: str, index: int) -> Path:
        return self.out / f"{self.shard_name(split, index)}.parquet"

    def shard_stats(self, split: str, index: int) -> Path:
        return self.out / f"{self.shard_name(split, index)}{STATS_SUFFIX}"

    def write_base(self, split: str, index: int) -> Path:
        return self.work / "write" / self.shard_name(split, index)

    @property
    def manifest(self) -> Path:
        return self.out / MANIFEST

    @property
    def rejects(self) -> Path:
        return self.out / REJECTS

    @property
    def evaluation_images(self) -> Path:
        return self.out / EVALUATION_IMAGES

    @property
    def lock(self) -> Path:
        return self.out / LOCK


def done_marker(base: Path) -> Path:
    return base.with_name(base.name + ".done")


def task_rejects(base: Path) -> Path:
    """The rejects (JSON lines) of the scan or write task at ``base``."""
    return base.with_name(base.name + ".rejects.jsonl")


def is_done(base: Path) -> bool:
    return done_marker(base).exists()


def mark_done(base: Path, info: dict[str, Any] | None = None) -> None:
    write_json(done_marker(base), info or {})
