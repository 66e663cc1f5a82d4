"""Stage 4 of 5 (scan, images, plan, write, finalize), write: one task per shard, a pure
function of (plan, shard index). It renders each planned sample and copies its image from
the image stage's pack (no source file opened, nothing decoded); a sample that still
fails becomes a write-stage reject and the shard is written with the rest.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from tio_data.core.schema import SCHEMA_VERSION, Record, Reject, Sample, SampleImage, SampleTokens
from tio_data.core.token_lengths import TokenStats, TokenVerdict, apply_policy
from tio_data.io.files import atomic_write_text, dumps, tmp_path
from tio_data.io.shard_writer import ShardWriter
from tio_data.outputs.shard_files import SHARD_META_SCHEMA, FailedSample, ShardStats
from tio_data.outputs.shard_reader import group_key
from tio_data.pipeline.context import BuildContext
from tio_data.pipeline.image_stage import StoredImage, StoredImages
from tio_data.pipeline.plan import shards_of
from tio_data.pipeline.render import RenderError, decode_choice, draw_for, render_sample
from tio_data.pipeline.scan import ScannedRecords
from tio_data.pipeline.stages import (
    PlanSummary,
    ShardPlan,
    read_stage,
    write_stage,
)
from tio_data.pipeline.workdir import is_done, mark_done, task_rejects
from tio_data.prompts import RenderOptions, get_task


def _sample_image(record: Record, stored: StoredImage) -> SampleImage:
    return SampleImage(
        global_id=record.image.global_id,
        width=stored.width,
        height=stored.height,
        sha256=stored.sha256,
        source_sha256=stored.source_sha256,
        source_format=stored.source_format,
        converted=stored.converted,
        orientation=stored.orientation,
    )


def _add_meta_row(meta: dict[str, list[Any]], sample: Sample) -> None:
    """Append a sample's row to the shard parquet's columns (SHARD_META_SCHEMA)."""
    image = sample.image
    for name, value in (
        ("key", sample.key),
        ("split", sample.split),
        ("source", sample.source),
        ("task", sample.task),
        ("style", sample.style),
        ("turn", sample.turn),
        ("repeat", sample.repeat),
        ("epoch", sample.epoch),
        ("weight", sample.weight),
        ("record_id", sample.record_id),
        ("image_id", image.global_id),
        ("image_sha256", image.sha256),
        ("image_source_sha256", image.source_sha256),
        ("width", image.width),
        ("height", image.height),
        ("src_text", sample.src_text),
        ("tgt_text", sample.tgt_text),
        ("target_tokens", sample.target.tokens if sample.target else None),
        ("src_tokens", sample.tokens.src if sample.tokens else None),
        ("tgt_tokens", sample.tokens.tgt if sample.tokens else None),
        ("src_cut", sample.tokens.src_cut if sample.tokens else None),
        ("tgt_cut", sample.tokens.tgt_cut if sample.tokens else None),
    ):
        meta[name].append(value)


class _Group:
    """The samples of one image in a grouped shard, written when the image changes."""

    def __init__(self, tar: ShardWriter) -> None:
        self._tar = tar
        self.key: str | None = None
        self._image: SampleImage | None = None
        self._jpeg = b""
        self._samples: list[dict[str, Any]] = []

    def add(self, key: str, image: SampleImage, jpeg: bytes, sample: dict[str, Any]) -> None:
        if key != self.key:
            self.flush()
            self.key, self._image, self._jpeg = key, image, jpeg
        self._samples.append(sample)

    def flush(self) -> None:
        if self.key is None or not self._samples:
            return
        assert self._image is not None
        group = {
            "schema_version": SCHEMA_VERSION,
            "key": self.key,
            "image": self._image.model_dump(mode="json"),
            "samples": self._samples,
        }
        self._tar.add(self.key, {"jpg": self._jpeg, "json": dumps(group).encode()})
        self.key, self._samples = None, []


@dataclass
class _ShardOutput:
    """What one write task produces besides the tar: rejects, counts, metadata rows."""

    rejects: list[Reject] = field(default_factory=list)
    failed: list[FailedSample] = field(default_factory=list)
    counts: Counter[str] = field(default_factory=Counter)  # per "source/task/style"
    meta: dict[str, list[Any]] = field(
        default_factory=lambda: {name: [] for name in SHARD_META_SCHEMA.names}
    )
    written: int = 0

    def reject(self, game: Record, code: str, detail: str) -> None:
        self.rejects.append(
            Reject.at(
                game.source,
                game.provenance,
                code,
                detail,
                record_id=game.record_id,
                split=game.split,
                image_id=game.image.global_id,
                stage="write",
            )
        )
        self.failed.append(FailedSample(uid=game.uid, source=game.source, reason=code))


_Rendered = tuple[Record, Sample, dict[str, Any]]  # (record, sample, its plan row)


def run_write_task(ctx: BuildContext, index: int) -> int:
    """Write one shard; returns the number of samples written (for progress): render its
    planned samples, count their tokens, write the tar, then the files beside it."""
    wd = ctx.workdir
    shard = shards_of(read_stage(wd.plan_summary, PlanSummary))[index]
    base = wd.write_base(shard.split, shard.index)
    if is_done(base):
        return read_stage(wd.shard_stats(shard.split, shard.index), ShardStats).samples
    plan = pq.ParquetFile(wd.plan_table(shard.split)).read_row_group(shard.index)
    if plan.num_rows != shard.stop - shard.start:  # the plan writes one row group per shard
        raise RuntimeError(
            f"plan row group {shard.index} has {plan.num_rows} rows, expected "
            f"{shard.stop - shard.start}"
        )
    out = _ShardOutput()
    images = StoredImages(ctx, plan.column("image_sha256").to_pylist())
    try:
        rendered = _render(ctx, shard, plan, images, out)
        counter = ctx.token_counter()
        token_stats = TokenStats() if counter is not None else None
        verdicts: list[TokenVerdict | None] = [None] * len(rendered)
        if counter is not None:  # TiO's tokens of the shard's texts in one batch
            src = [s.src_text for _, s, _ in rendered]
            tgt = [s.tgt_text for _, s, _ in rendered]
            lens = counter.count(src, tgt)
            verdicts = list(apply_policy(ctx.recipe.tokens, src, tgt, *lens, counter))
        tar = _write_tar(ctx, shard, rendered, verdicts, images, token_stats, out)
    finally:
        images.close()
    _write_beside(ctx, shard, tar, token_stats, out)
    mark_done(base, {"sha256": tar.sha256})
    return out.written


def _render(
    ctx: BuildContext, shard: ShardPlan, plan: pa.Table, images: StoredImages, out: _ShardOutput
) -> list[_Rendered]:
    """Every planned sample's texts (the image bytes are copied by the tar writer); a
    sample its task cannot render is a reject."""
    recipe = ctx.recipe
    options = RenderOptions(
        stop_form=recipe.stop_question,
        vocabularies=ctx.vocabularies(),
        category_aliases=ctx.category_aliases(),
        extra={"existence": recipe.existence.templates()},
    )
    scanned = ScannedRecords(ctx)
    records: dict[tuple[str, int, int], Record] = {}  # parsed once per shard
    fixed_styles = {(e.source, e.task): e.style for e in recipe.splits[shard.split].tasks}
    rendered: list[_Rendered] = []
    for planned in plan.to_pylist():
        where = (planned["source"], planned["file_index"], planned["row"])
        game = records.get(where)
        if game is None:
            game = records[where] = scanned.get(*where)
        image = _sample_image(game, images.info(planned["image_sha256"]))
        try:
            task = get_task(planned["task"])
            draw = draw_for(
                recipe,
                shard.split,
                task,
                game,
                style=planned["style"],
                turn=planned["turn"],
                choice=decode_choice(planned["choice"]),
                repeat=planned["repeat"],
                epoch=planned["epoch"],
            )
            fixed = fixed_styles[(planned["source"], planned["task"])]
            weight = task.probability(game, draw, fixed) if planned["turn"] >= 0 else 1.0
            sample = render_sample(
                recipe, shard.split, task, game, draw, image, options, weight=weight
            )
        except RenderError as err:
            out.reject(game, err.code, f"{planned['task']}: {err}")
            continue
        rendered.append((game, sample, planned))
    return rendered


def _write_tar(
    ctx: BuildContext,
    shard: ShardPlan,
    rendered: list[_Rendered],
    verdicts: list[TokenVerdict | None],
    images: StoredImages,
    token_stats: TokenStats | None,
    out: _ShardOutput,
) -> ShardWriter:
    """The shard's tar: each sample with its stored JPEG (or, grouped, each image with
    its samples), after the over-limit token policy; returns the closed writer."""
    grouped = ctx.recipe.shard.storage == "grouped"
    with ShardWriter(ctx.workdir.shard_tar(shard.split, shard.index)) as tar:
        group = _Group(tar)
        for (game, sample, planned), verdict in zip(rendered, verdicts, strict=True):
            if verdict is not None:
                assert token_stats is not None
                token_stats.add(sample.split, sample.task, verdict)
                if verdict.outcome == "rejected":
                    out.reject(game, "text_too_long", f"{sample.task}: {verdict.detail}")
                    continue
                tokens = SampleTokens(
                    src=verdict.src_tokens,
                    tgt=verdict.tgt_tokens,
                    src_cut=verdict.src_cut,
                    tgt_cut=verdict.tgt_cut,
                )
                update = {"src_text": verdict.src_text, "tgt_text": verdict.tgt_text}
                sample = sample.model_copy(update={**update, "tokens": tokens})
            stored, jpeg = images.get(planned["image_sha256"])
            dumped = sample.model_dump(mode="json")
            if grouped:
                key = group_key(stored.source_sha256, shard.epoch, planned["image_part"])
                group.add(key, sample.image, jpeg, dumped)
            else:
                tar.add(sample.key, {"jpg": jpeg, "json": dumps(dumped).encode()})
            out.written += 1
            out.counts[f"{sample.source}/{sample.task}/{sample.style}"] += 1
            _add_meta_row(out.meta, sample)
        group.flush()
    return tar


def _write_beside(
    ctx: BuildContext,
    shard: ShardPlan,
    tar: ShardWriter,
    token_stats: TokenStats | None,
    out: _ShardOutput,
) -> None:
    """The files beside the tar: its parquet, its stats, the task's rejects."""
    wd = ctx.workdir
    parquet_path = wd.shard_parquet(shard.split, shard.index)
    tmp = tmp_path(parquet_path)
    pq.write_table(pa.table(out.meta, schema=SHARD_META_SCHEMA), tmp)
    tmp.replace(parquet_path)
    atomic_write_text(
        task_rejects(wd.write_base(shard.split, shard.index)),
        "".join(r.model_dump_json() + "\n" for r in out.rejects),
    )
    stats = ShardStats(
        shard=wd.shard_tar(shard.split, shard.index).name,
        split=shard.split,
        index=shard.index,
        planned=shard.stop - shard.start,
        samples=out.written,
        items=tar.items,
        bytes=tar.bytes,
        sha256=tar.sha256,
        counts=dict(sorted(out.counts.items())),
        failed_samples=out.failed,
        tokens=token_stats.to_json() if token_stats is not None else None,
    )
    write_stage(wd.shard_stats(shard.split, shard.index), stats)
