"""The one base of every pydantic model in the package: a key the model does not declare
is an error, never silently dropped (a misspelt recipe key or a stale manifest field
fails where it is read). ``FrozenModel`` adds immutability for values that are shared
or hashed: records, samples, the recipe."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid")


class FrozenModel(StrictModel):
    model_config = ConfigDict(frozen=True)
