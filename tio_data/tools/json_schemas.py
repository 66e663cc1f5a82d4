"""JSON Schemas generated from the pydantic models; ``schemas/`` holds the committed copies."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pydantic import TypeAdapter

from tio_data.config.recipe import Recipe, RecipeExtension
from tio_data.core.schema import (
    RECORDS,
    ExportedImageGroup,
    ExportedSample,
    ImageGroup,
    Reject,
    Sample,
)
from tio_data.outputs.dry_plan_report import PlanReport
from tio_data.outputs.export_manifest import ExportManifest
from tio_data.outputs.manifest import Manifest

# "record" is the union of every record kind, discriminated by ``kind``.
EXPORTED: dict[str, TypeAdapter[Any]] = {
    "sample": TypeAdapter(Sample),
    "image_group": TypeAdapter(ImageGroup),
    "record": RECORDS,
    "reject": TypeAdapter(Reject),
    "recipe": TypeAdapter(Recipe),
    "recipe_extension": TypeAdapter(RecipeExtension),  # a recipe with extends:
    "manifest": TypeAdapter(Manifest),
    "plan": TypeAdapter(PlanReport),  # tio-data plan --json
    # tio-data export: its samples (boxes in another language), image groups and manifest
    "exported_sample": TypeAdapter(ExportedSample),
    "exported_image_group": TypeAdapter(ExportedImageGroup),
    "export_manifest": TypeAdapter(ExportManifest),
}


def render_schemas() -> dict[str, str]:
    """File name -> JSON text, exactly as written to ``schemas/``."""
    return {
        f"{name}.schema.json": json.dumps(adapter.json_schema(), indent=2, sort_keys=True) + "\n"
        for name, adapter in EXPORTED.items()
    }


def export_schemas(out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in render_schemas().items():
        path = out_dir / name
        path.write_text(text, encoding="utf-8")
        written.append(path)
    return written


def stale_schemas(out_dir: Path) -> list[str]:
    """Names of the committed schema files that differ from the models (or are missing)."""
    stale = []
    for name, text in render_schemas().items():
        path = out_dir / name
        if not path.exists() or path.read_text(encoding="utf-8") != text:
            stale.append(name)
    return stale
