"""What ``tio-data sources check`` reports (``--json``: ``schemas/sources_check.schema.json``):
per source the layout and files found, a sample of records and their images, and every
problem with its fix."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from tio_data.core.models import FrozenModel

Level = Literal["error", "warning", "info"]


class Finding(FrozenModel):
    level: Level
    path: str | None = Field(description="relative to the sources folder")
    problem: str
    fix: str | None = None


class FileCheck(FrozenModel):
    path: str = Field(description="relative to the sources folder")
    role: Literal["records", "side", "archive"]
    entry: str | None = Field(description="the catalog entry providing it, if any")
    bytes: int | None = Field(description="null: missing or not a regular file")
    published_bytes: int | None
    sha256: str | None = Field(description="computed (deep, or changed since the lock)")
    published_sha256: str | None


class SourceCheck(FrozenModel):
    source: str = Field(description="the recipe's name")
    adapter: str
    catalog_source: str | None
    folder: str
    layouts: list[str] = Field(description="the adapter's layouts found (hub, jsonl, ...)")
    splits: list[str]
    files: list[FileCheck]
    image_folders: dict[str, str] = Field(description="documented folder -> folder read")
    records_sampled: int
    images_sampled: int
    images_found: int
    rejected_by_reason: dict[str, int]
    findings: list[Finding]
    ok: bool


class CheckReport(FrozenModel):
    """``tio-data sources check --json``."""

    recipe: str
    sources_root: str
    deep: bool
    strict: bool
    demo_tree: bool = Field(description="DEMO.md present: catalog sizes are not compared")
    lock: bool = Field(description="sources.lock.json present")
    sources: list[SourceCheck]
    findings: list[Finding] = Field(description="about the recipe as a whole")
    errors: int
    warnings: int
    ok: bool = Field(description="a build of the recipe can run (exit 0)")
