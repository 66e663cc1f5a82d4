"""How a build runs, beside what it builds (the recipe, the sources folder): one model
handed from the CLI to the local build, the object-store build and the plan, so that an
option is declared, typed and defaulted once."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from tio_data.core.models import FrozenModel


class BuildOptions(FrozenModel):
    workers: int = Field(1, ge=1, description="worker processes (local) or tasks (ray)")
    executor: Literal["local", "ray"] = "local"
    ray_address: str | None = None  # with executor ray: the cluster to join
    seed: int | None = None  # overrides the recipe's
    exclude_images: Path | None = None  # extra JSON list of global ids kept out of train
    tokenizer: Path | None = None  # overrides the recipe's tokens.tokenizer
    unknown_evaluation_images: Literal["error", "warn"] | None = None  # overrides the recipe's
    keep_work: bool = False  # keep OUT/.work after success
    overwrite: bool = False  # replace an existing tio-data output
    progress: bool = True

    @classmethod
    def of(cls, options: BuildOptions | None = None, **fields: Any) -> BuildOptions:
        """``options`` with ``fields`` replaced, validated (an unknown name is an error):
        the keyword form of the Python API (``run_build(..., workers=2)``)."""
        base = options.model_dump() if options is not None else {}
        return cls.model_validate({**base, **fields})
