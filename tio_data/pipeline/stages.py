"""The contracts between the stages, in one place: what each task writes and the next stage
reads, as pydantic models (the JSON files) and Arrow schemas (the tables), side by side:
scan (``{i}.index.arrow``, ``{i}.arrow``, ``{i}.stats.json``), plan (``{split}.parquet``,
``plan.json``) and write (the files of :mod:`tio_data.outputs.shard_files`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, TypeVar

import pyarrow as pa
from pydantic import Field

from tio_data.core.models import StrictModel
from tio_data.io.files import read_json, tmp_path, write_json
from tio_data.outputs.manifest import ExclusionCounts, InputFacts, MixingEntry

# The scan writes two tables per task, row for row: the index (what the image stage and
# the plan read for every record: small) and the records (read only for the rows a write
# task or a reject needs). Arrow reads a record batch's body whole, so one table would make
# the plan read every record's JSON.
SCAN_INDEX_SCHEMA = pa.schema(
    [
        ("uid", pa.string()),
        ("split", pa.string()),
        ("image_id", pa.string()),
        ("image_sha256", pa.string()),  # of the source image's bytes
        ("line", pa.int64()),  # 1-based line of a JSON-lines record, else null
        # the record's ImageRef, for the image stage (which reads no record JSON):
        ("image_path", pa.string()),  # relative to the sources root, or null
        ("image_embedded", pa.string()),  # sha256 of an embedded image, or null
        ("image_format", pa.string()),
        ("image_mode", pa.string()),
        ("image_orientation", pa.int8()),
        ("image_width", pa.int32()),  # pixels, after EXIF orientation (the boxes' frame)
        ("image_height", pa.int32()),
    ]
)
SCAN_RECORDS_SCHEMA = pa.schema(
    [
        ("expansions", pa.string()),  # JSON {"split/task": [[style, turn, [choice]], ...]}
        ("record", pa.string()),  # the record (any kind) as JSON
    ]
)

PLAN_SCHEMA = pa.schema(
    [
        ("order", pa.uint64()),
        ("uid", pa.string()),
        ("source", pa.string()),
        ("task", pa.string()),
        ("style", pa.int16()),  # -1: drawn per record at write time
        ("turn", pa.int16()),  # -1: drawn per record at write time; else planned (expand)
        ("choice", pa.string()),  # a planned draw's other choices, JSON ints ("" if none)
        ("repeat", pa.int32()),  # 0 for the first draw of a record, 1.. for p > 1
        ("epoch", pa.int16()),  # 0.., the split's epochs: independent draws of the records
        ("file_index", pa.int32()),  # scan task index within the source
        ("row", pa.int64()),  # row in that scan file
        ("image_sha256", pa.string()),  # the source image's bytes (order: image groups by it)
        ("image_part", pa.int16()),  # order: image: which shard's piece of the image's samples
    ]
)

M = TypeVar("M", bound=StrictModel)


def read_arrow(path: Path) -> pa.Table:
    """A stage's Arrow IPC table, memory-mapped."""
    with pa.memory_map(str(path)) as mm:
        return pa.ipc.open_file(mm).read_all()


def write_arrow(path: Path, table: pa.Table) -> None:
    """Write a stage's Arrow IPC table under a temporary name, then rename it into place."""
    tmp = tmp_path(path)
    with pa.OSFile(os.fspath(tmp), "wb") as sink, pa.ipc.new_file(sink, table.schema) as w:
        w.write_table(table)
    os.replace(tmp, path)


def read_stage(path: Path, model: type[M]) -> M:
    return model.model_validate(read_json(path))


def write_stage(path: Path, value: StrictModel) -> None:
    write_json(path, value.model_dump(mode="json"))


class SideFileStats(StrictModel):
    """A file besides its input file that a scan task read (:meth:`Adapter.side_files`)."""

    file: str = Field(description="relative to the sources root (absolute when outside it)")
    bytes: int
    sha256: str | None = Field(
        description="null when not a regular file, or when an earlier task of the source hashed it"
    )


class ScanStats(InputFacts):
    """What one scan task read from one input file (a records file: its split is known)."""

    split: str
    records: int
    rejected: dict[str, int]
    counters: dict[str, int]
    rejected_evaluation_images: list[tuple[str, str | None, str | None]] = Field(
        description="[split, image id, sha256] of every rejected evaluation record"
    )
    rejected_evaluation_without_image: dict[str, int] = Field(
        description="per split: rejected evaluation records that did not say their image"
    )
    unknown_evaluation_images: list[str] = Field(
        default_factory=list,
        description="the first of those (file, position, record, split, reason), one line each",
    )
    side_files: list[SideFileStats] = Field(
        default_factory=list, description="the other files the task read (instances.json, ...)"
    )


class ShardPlan(StrictModel):
    split: str
    index: int
    start: int = Field(description="first row of the split's plan table")
    stop: int
    epoch: int = Field(description="the epoch whose draws this shard holds")


class SplitPlan(StrictModel):
    planned: int = Field(description="samples (rows of the plan table)")
    shards: list[ShardPlan]
    draw: str
    round_total_to: int
    epochs: int


class SourceAccounting(StrictModel):
    records: int
    duplicates: int
    excluded: int
    image_rejected: dict[str, int] = Field(
        description="records whose image the image stage refused, by reason"
    )
    used: int
    not_drawn: int


class PlanSummary(StrictModel):
    splits: dict[str, SplitPlan]
    mixing: list[MixingEntry]
    accounting: dict[str, SourceAccounting]
    exclusion: ExclusionCounts

    def shards(self) -> list[ShardPlan]:
        """Every write task, in a fixed order (splits sorted, then shard index)."""
        return [sh for split in sorted(self.splits) for sh in self.splits[split].shards]


__all__: list[Any] = [
    "PLAN_SCHEMA",
    "SCAN_INDEX_SCHEMA",
    "SCAN_RECORDS_SCHEMA",
    "PlanSummary",
    "ScanStats",
    "ShardPlan",
    "SourceAccounting",
    "SplitPlan",
    "read_arrow",
    "read_stage",
    "write_arrow",
    "write_stage",
]
