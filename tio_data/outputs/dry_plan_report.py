"""What ``tio-data plan`` reports (``--json``), typed so that its schema is published
(``schemas/plan.schema.json``) and scripts can rely on it. Its counts are those of the
build the same arguments would make, but for write-time failures (an image that changes
between the scan and the write), which a build reports as a split's ``shortfall``.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from tio_data.core.models import StrictModel
from tio_data.outputs.manifest import ExclusionCounts, MixingEntry


class RecipeRef(StrictModel):
    name: str
    sha256: str = Field(description="sha256 of the resolved recipe's canonical JSON")


class SourceSplitRecords(StrictModel):
    """One source's records of one source split: ``read = rejected + excluded + available``."""

    read: int = Field(description="records read (accepted and rejected)")
    rejected: int = Field(description="rejected at scan time, duplicates included")
    excluded: int = Field(
        description="training records whose image is an evaluation image (0 off the train split)"
    )
    available: int = Field(description="what the mixing counts (MixingEntry.count)")


class SourcePlan(StrictModel):
    """One source, as the manifest's ``sources`` entry will give it (``read = rejected +
    excluded + not_drawn + used``), with the split and image counts a build does not list."""

    adapter: str
    files: int = Field(description="input files found")
    read: int
    rejected: int
    rejected_by_reason: dict[str, int]
    excluded_by_id: int
    excluded_by_content: int
    not_drawn: int = Field(description="valid records the mixture does not draw")
    used: int = Field(description="records drawn for at least one sample")
    splits: dict[str, SourceSplitRecords] = Field(description="by source split")
    images: int = Field(description="unique global image ids of its accepted records")
    images_used: dict[str, int] = Field(
        description="per output split: unique global image ids of its planned samples"
    )


class SampleCount(StrictModel):
    split: str
    source: str
    task: str
    samples: int = Field(description="planned samples (every epoch, every repetition)")


class SplitSummary(StrictModel):
    samples: int = Field(description="planned samples: the build's manifest splits[].planned")
    shards: int
    images: int = Field(description="unique global image ids (the manifest's splits[].images)")
    draw: str
    round_total_to: int
    epochs: int


class PlanReport(StrictModel):
    tool_version: str
    recipe: RecipeRef
    image_check: Literal["decode", "header"] = Field(
        description="decode: the scan decoded every image, so image rejects are counted "
        "(with --out or --decode); header: headers only (no pixel decoded), so an image whose "
        "pixel data is corrupt is counted as available"
    )
    work: str | None = Field(
        description="the --out whose .work holds the scan and plan (a build with the same "
        "arguments resumes from them), or null: a temporary folder, deleted"
    )
    sources: dict[str, SourcePlan]
    exclusion: ExclusionCounts
    mixing: list[MixingEntry] = Field(description="n = int(p * count), then the split rounding")
    samples: list[SampleCount] = Field(
        description="sorted by split, source, task; a task with no planned sample is left out"
    )
    splits: dict[str, SplitSummary]
    samples_total: int
