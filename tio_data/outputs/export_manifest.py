"""The manifest of a box-language export folder (``tio-data export``), typed so that its
schema is published (``schemas/export_manifest.schema.json``) and the build folder reader
can check an export as it checks a build."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from tio_data.core.models import StrictModel
from tio_data.outputs.manifest import ShardInfo, ToolInfo


class ExportSource(StrictModel):
    manifest_sha256: str = Field(description="sha256 of the source build's manifest.json")
    recipe: str
    recipe_sha256: str
    fingerprint: dict[str, str] = Field(description="the source build's fingerprint")
    samples: int
    train_split: str = Field(description="the split evaluation_images.json is kept out of")


class BoxFormatInfo(StrictModel):
    """The language the boxes are written in (README "Box languages")."""

    name: str
    example: str
    units: str
    axis_order: str
    rounding: str
    frame: str
    source: str = Field(description="the published code the rule was written from")


class BoxCounts(StrictModel):
    boxes: int = Field(description="location-token spans rewritten")
    from_target_box: int = Field(description="spans that are the target: from target.box")
    from_tokens: int = Field(
        description="other spans (detection boxes): decoded from TiO's tokens, within half a "
        "TiO bin (0.05 % of the side; 0.1 % where TiO's clip acted) before re-encoding"
    )
    samples_with_boxes: int
    targets: int = Field(description="samples whose target.tokens were re-encoded")


class ExportSplit(StrictModel):
    samples: int
    shards: int


class ExportManifest(StrictModel):
    tool: ToolInfo
    kind: Literal["export"] = "export"
    export_version: str
    schema_version: str = Field(description="the Sample schema version of the source build")
    fingerprint: dict[str, str] = Field(description="what a rerun must match to reuse DEST")
    source: ExportSource
    box_format: BoxFormatInfo
    storage: Literal["per_sample", "grouped"]
    samples: int
    splits: dict[str, ExportSplit]
    boxes: BoxCounts
    shards: list[ShardInfo]
    side_files: dict[str, str] = Field(
        description="sha256 of each file copied from the build byte for byte (rejects.jsonl, "
        "evaluation_images.json)"
    )
    files: list[str] = Field(description="every file of the export beside manifest.json")
