"""The per-shard files beside each tar, as the write stage writes them and the tools read
them (img2dataset's layout): ``{shard}.parquet``, one row per sample mirroring
:class:`tio_data.core.schema.Sample` (:data:`SHARD_META_SCHEMA`), and
``{shard}.stats.json`` (:class:`ShardStats`)."""

from __future__ import annotations

from typing import Any

import pyarrow as pa
from pydantic import Field

from tio_data.core.models import StrictModel

SHARD_META_SCHEMA = pa.schema(
    [
        ("key", pa.string()),
        ("split", pa.string()),
        ("source", pa.string()),
        ("task", pa.string()),
        ("style", pa.string()),
        ("turn", pa.int32()),
        ("repeat", pa.int32()),
        ("epoch", pa.int32()),
        ("weight", pa.float64()),
        ("record_id", pa.string()),
        ("image_id", pa.string()),
        ("image_sha256", pa.string()),
        ("image_source_sha256", pa.string()),
        ("width", pa.int32()),
        ("height", pa.int32()),
        ("src_text", pa.string()),
        ("tgt_text", pa.string()),
        ("target_tokens", pa.string()),
        # TiO's tokens of the stored texts (null: not counted) and what truncation removed
        ("src_tokens", pa.int32()),
        ("tgt_tokens", pa.int32()),
        ("src_cut", pa.int32()),
        ("tgt_cut", pa.int32()),
    ]
)



class FailedSample(StrictModel):
    uid: str
    source: str
    reason: str


class ShardStats(StrictModel):
    shard: str
    split: str
    index: int
    planned: int
    samples: int
    items: int = Field(description="tar items: samples, or image groups (storage: grouped)")
    bytes: int
    sha256: str
    counts: dict[str, int] = Field(description="samples per 'source/task/style'")
    failed_samples: list[FailedSample]
    tokens: dict[str, Any] | None = Field(
        default=None, description="TokenStats.to_json() of the shard; null: not counted"
    )
