"""Stage 3 of 5 (scan, images, plan, write, finalize), plan: TiO's mixing rule (spec §5)
over the scanned records, with every evaluation image kept out of the training split
(by id, by bytes and as a near-copy: :mod:`tio_data.pipeline.near_duplicates`).
Every random choice is a hash of ``(seed, purpose, split, source, task, record uid)``, so
a record's fate does not change when other records are added, removed or reordered. The
plan is a table with one row per sample, cut into shards, so that each write task is a
pure function of (plan, task index).
"""

from __future__ import annotations

import itertools
import json
from collections import Counter
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from tio_data.config.recipe import TaskEntry
from tio_data.core.schema import Reject
from tio_data.errors import TioDataError
from tio_data.io.files import atomic_write_text, tmp_path, write_json
from tio_data.outputs.manifest import ExclusionCounts, MixingEntry
from tio_data.pipeline.context import BuildContext
from tio_data.pipeline.executors import release_memory
from tio_data.pipeline.hashing import hash64
from tio_data.pipeline.image_stage import image_failures
from tio_data.pipeline.near_duplicates import NearCopies, find_near_copies
from tio_data.pipeline.pools import Analysis, analyse, as_bool, pool_rows
from tio_data.pipeline.render import encode_choice
from tio_data.pipeline.scan import (
    ScannedRecords,
    scan_paths,
)
from tio_data.pipeline.stages import (
    PLAN_SCHEMA,
    PlanSummary,
    ShardPlan,
    SourceAccounting,
    SplitPlan,
    read_stage,
    write_stage,
)

__all__ = ["PLAN_SCHEMA", "hash64", "make_plan", "shards_of"]


def _hashes(
    uids: pa.Array | pa.ChunkedArray,
    seed: int,
    purpose: str,
    split: str,
    entry: TaskEntry,
    repeat: int = 0,
    epoch: int = 0,
) -> np.ndarray:
    """hash64(seed, purpose, split, source, task, uid[, repeat][, "epoch", epoch]) for every
    uid, as uint64 (repetition and epoch are parts only from the second one on, so plans of
    p <= 1 and one epoch do not move)."""
    prefix: tuple[object, ...] = (seed, purpose, split, entry.source, entry.task)
    suffix: tuple[object, ...] = (repeat,) if repeat else ()
    if epoch:
        suffix += ("epoch", epoch)
    return np.fromiter(
        (hash64(*prefix, u, *suffix) for u in uids.to_pylist()), dtype=np.uint64, count=len(uids)
    )


def _expansions(ctx: BuildContext, source: str, file_index: int, rows: np.ndarray) -> list[dict]:
    """The scan's enumerated draws of some records (for ``draw: expand``)."""
    records, _, _ = scan_paths(ctx.workdir.scan_base(source, file_index))
    with pa.memory_map(str(records)) as mm:
        col = pa.ipc.open_file(mm).read_all().column("expansions")
        return [json.loads(v) for v in col.take(pa.array(rows)).to_pylist()]


def _round_down(ns: list[int], multiple: int) -> list[int]:
    """Round the total down to a multiple, taking from the last entries first (spec §5)."""
    out = list(ns)
    excess = sum(out) % multiple
    for i in range(len(out) - 1, -1, -1):
        if excess == 0:
            break
        take = min(out[i], excess)
        out[i] -= take
        excess -= take
    return out


def _repetitions(pool: np.ndarray, n: int, keys_of) -> list[tuple[int, np.ndarray]]:
    """(repeat, rows) of ``n`` draws from ``pool``: whole passes, then a hashed partial one.
    ``keys_of(rows, repeat)`` gives the draw keys of a repetition."""
    count = len(pool)
    if n == 0 or count == 0:
        return []
    out = [(r, pool) for r in range(n // count)]
    rest = n % count
    if rest:
        repeat = n // count
        keys = keys_of(pool, repeat)
        out.append((repeat, pool[np.argsort(keys, kind="stable")[:rest]]))
    return out


def _expand(ctx: BuildContext, split: str, part: pa.Table, entry: TaskEntry) -> pa.Table:
    """One row per draw of every group of a ``draw: expand`` entry, as the scan
    enumerated them (the task's own notion of every valid draw)."""
    columns: dict[str, list[Any]] = {name: [] for name in PLAN_SCHEMA.names}
    rows = part.to_pylist()
    by_file: dict[int, list[int]] = {}
    for i, r in enumerate(rows):
        by_file.setdefault(r["file_index"], []).append(i)
    draws: dict[int, list] = {}
    key = f"{split}/{entry.task}"
    for file_index, idx in by_file.items():
        scan_rows = np.array([rows[i]["row"] for i in idx], dtype=np.int64)
        found = _expansions(ctx, entry.source, file_index, scan_rows)
        for i, value in zip(idx, found, strict=True):
            draws[i] = value[key]
    for i, r in enumerate(rows):
        for style, turn, choice in draws[i]:
            for name in PLAN_SCHEMA.names:
                columns[name].append(r[name])
            columns["style"][-1] = style
            columns["turn"][-1] = turn
            columns["choice"][-1] = encode_choice(choice)
    return pa.table(columns, schema=PLAN_SCHEMA)


_PLAN_ORDER = ("order", "uid", "task", "repeat", "style", "turn", "choice")


def _order_and_cut(
    table: pa.Table, order: str, size: int, seed: int, split: str, epoch: int
) -> tuple[pa.Table, list[tuple[int, int]]]:
    """The epoch's plan rows in shard order, and the (start, stop) rows of each shard.

    ``sample``: every sample at its own hashed position, shards of ``size`` rows.
    ``image``: images in hashed order, each image's samples adjacent (in their own hashed
    order) and in one shard: a shard ends before an image that would not fit, and only
    an image with more than ``size`` samples is cut, its pieces numbered by
    ``image_part``."""
    if order == "sample" or table.num_rows == 0:
        table = table.sort_by([(k, "ascending") for k in _PLAN_ORDER])
        return table, [(a, min(a + size, table.num_rows)) for a in range(0, table.num_rows, size)]
    shas = table.column("image_sha256")
    distinct = pc.unique(shas)
    keys = pa.array(
        [hash64(seed, "image", split, epoch, h) for h in distinct.to_pylist()], pa.uint64()
    )
    image_order = pc.take(keys, pc.index_in(shas, distinct))
    table = table.append_column("image_order", image_order)
    table = table.sort_by(
        [(k, "ascending") for k in ("image_order", "image_sha256", *_PLAN_ORDER)]
    ).drop_columns(["image_order"])
    sorted_shas = table.column("image_sha256").combine_chunks()
    n = len(sorted_shas)
    first = np.ones(n, dtype=bool)  # the first row of each image's run
    if n > 1:
        first[1:] = np.asarray(pc.not_equal(sorted_shas[1:], sorted_shas[:-1]), dtype=bool)
    bounds = [*np.flatnonzero(first).tolist(), n]
    cuts: list[tuple[int, int]] = []
    parts = np.zeros(n, np.int16)
    start = 0
    for a, b in itertools.pairwise(bounds):
        if b - start > size and a > start:  # the image does not fit: end the shard before it
            cuts.append((start, a))
            start = a
        piece = 0
        while b - start > size:  # an image with more samples than a shard holds
            cuts.append((start, start + size))
            start += size
            piece += 1
            parts[start:b] = piece
    if start < n:
        cuts.append((start, n))
    table = table.set_column(
        table.schema.get_field_index("image_part"), "image_part", pa.array(parts, pa.int16())
    )
    return table, cuts


def _plan_rows(
    ctx: BuildContext,
    split: str,
    draw: str,
    entry: TaskEntry,
    repeat: int,
    chosen: np.ndarray,
    scanned: dict[str, pa.Table],
    epoch: int,
) -> pa.Table:
    """The plan rows of one (entry, repetition) for one epoch: drawn at write time, or
    enumerated here for ``draw: expand``."""
    t = scanned[entry.source]
    uids = t.column("uid").take(pa.array(chosen))
    m = len(chosen)
    seed = ctx.recipe.seed
    part = pa.table(
        {
            "order": _hashes(uids, seed, "order", split, entry, repeat, epoch),
            "uid": uids,
            "source": pa.repeat(entry.source, m),
            "task": pa.repeat(entry.task, m),
            "style": np.full(m, -1 if entry.style is None else entry.style, np.int16),
            "turn": np.full(m, -1, np.int16),
            "choice": pa.repeat("", m),
            "repeat": np.full(m, repeat, np.int32),
            "epoch": np.full(m, epoch, np.int16),
            "file_index": t.column("file_index").to_numpy()[chosen],
            "row": t.column("row").to_numpy()[chosen],
            "image_sha256": t.column("image_sha256").take(pa.array(chosen)),
            "image_part": np.zeros(m, np.int16),
        },
        schema=PLAN_SCHEMA,
    )
    return _expand(ctx, split, part, entry) if draw == "expand" else part


def _image_rejects(
    ctx: BuildContext, a: Analysis, pools: dict[tuple[str, str], np.ndarray]
) -> tuple[dict[str, np.ndarray], list[Reject]]:
    """Per source, the records whose image the image stage refused (corrupt, changed
    since the scan, ...), each a reject at its record's position; they leave the pools
    before the draw, so TiO's totals hold. Without an image stage (a header-only
    ``tio-data plan``) nothing is refused."""
    failed = image_failures(ctx)
    refused = {s: np.zeros(a.scanned[s].num_rows, dtype=bool) for s in a.sources}
    rejects: list[Reject] = []
    if not failed:
        return refused, rejects
    codes = pa.array(sorted(failed), pa.string())
    records = ScannedRecords(ctx)
    for (_, source), rows in sorted(pools.items()):
        t = a.scanned[source]
        hit = as_bool(pc.is_in(t.column("image_sha256").take(pa.array(rows)), codes))
        for i in rows[hit]:
            if refused[source][i]:
                continue
            refused[source][i] = True
            game = records.get(source, int(t["file_index"][i].as_py()), int(t["row"][i].as_py()))
            code, message = failed[game.image.sha256]
            shown = game.image.path or f"embedded image sha256:{game.image.embedded_sha256}"
            rejects.append(Reject.of_record(game, code, f"{shown}: {message}"))
    return refused, rejects


def _train_pool(
    pools: dict[tuple[str, str], np.ndarray], train: str, source: str, refused: np.ndarray
) -> np.ndarray:
    """The scan rows of ``source`` the training split may draw, refused images left out."""
    rows = pools.get((train, source))
    if rows is None:
        return np.zeros(0, dtype=np.int64)
    return rows[~refused[rows]]


def _by_source(a: Analysis, near: dict[str, np.ndarray] | None) -> dict[str, dict[str, int]]:
    """The id and content exclusions per source, with the near-copies excluded."""
    out = {}
    for s, counts in a.exclusion_by_source.items():
        hit = near[s] if near is not None else np.zeros(a.scanned[s].num_rows, dtype=bool)
        shas = a.scanned[s].column("image_sha256").filter(pa.array(hit))
        out[s] = {
            **counts,
            "records_near_duplicate": int(hit.sum()),
            "images_near_duplicate": len(set(shas.to_pylist())),
        }
    return out


def make_plan(ctx: BuildContext, analysis: Analysis | None = None) -> PlanSummary:
    """Compute and persist the plan; returns its summary (also written to plan.json).
    ``analysis``: the one the image stage listed its work from (computed here if None).

    Per output split and ``(source, task, p)`` entry: ``n = int(p * count)`` with ``count``
    the source's records in that split (for the training split: after excluding every
    evaluation image: README, "Leakage"); the split's total rounded down to a multiple of
    ``round_total_to`` by taking from the last entries; then ``n`` records drawn. ``p > 1``
    repeats: ``p = 2.5`` takes every record twice and half of them a third time, each
    repetition a draw of its own (its own style and turn, its own key).
    """
    wd = ctx.workdir
    if wd.plan_summary.exists():
        return read_stage(wd.plan_summary, PlanSummary)
    a = analysis if analysis is not None else analyse(ctx)
    all_pools = pool_rows(ctx, a)
    refused, image_rejects = _image_rejects(ctx, a, all_pools)
    train = ctx.recipe.train_split
    near = find_near_copies(
        ctx, a, {s: _train_pool(all_pools, train, s, refused[s]) for s in a.sources}
    )
    release_memory()  # the search's temporaries (~200 MiB at TiO's size), before the tables
    excluded = dict(a.excluded)  # by id and bytes; in exclude mode, near-copies too
    for s in a.sources:
        hit = near.excluded(s)
        if hit is not None:
            excluded[s] = excluded[s] | hit
    used = {s: np.zeros(a.scanned[s].num_rows, dtype=bool) for s in a.sources}
    mixing: list[MixingEntry] = []
    split_info: dict[str, SplitPlan] = {}
    wd.plan_dir.mkdir(parents=True, exist_ok=True)
    for split in sorted(ctx.recipe.splits):
        spec = ctx.recipe.splits[split]
        pools = {}
        for s in {e.source for e in spec.tasks}:
            rows = all_pools[(split, s)]
            pools[s] = rows[~refused[s][rows] & ~excluded[s][rows]]
        groups = _draw_split(ctx, split, pools, a.scanned, mixing)
        for entry, _, chosen in groups:
            used[entry.source][chosen] = True
        split_info[split] = _write_split_plan(ctx, split, groups, a.scanned)
    summary = PlanSummary(
        splits=split_info,
        mixing=mixing,
        accounting=_accounting(a, excluded, refused, image_rejects, used),
        exclusion=_exclusion_counts(ctx, a, excluded, near),
    )
    # the plan's rejects: records read twice, then records whose image was refused
    rejects = [*a.dup_rejects, *image_rejects]
    atomic_write_text(wd.plan_rejects, "".join(r.model_dump_json() + "\n" for r in rejects))
    write_json(
        wd.plan_evaluation_images,
        {"image_ids": sorted(a.evaluation.ids), "sha256": sorted(a.evaluation.sha256)},
    )
    write_stage(wd.plan_summary, summary)
    return summary


def _draw_split(
    ctx: BuildContext,
    split: str,
    pools: dict[str, np.ndarray],
    scanned: dict[str, pa.Table],
    mixing: list[MixingEntry],
) -> list[tuple[TaskEntry, int, np.ndarray]]:
    """TiO's mixing rule for one split: per entry ``n = int(p * count)``, the total
    rounded down, then the records drawn (and repeated for ``p > 1``); appends each
    entry's row of the mixing table. Returns (entry, repeat, scan rows) groups."""
    spec, seed = ctx.recipe.splits[split], ctx.recipe.seed
    counts = [len(pools[e.source]) for e in spec.tasks]
    raw_n = [int(e.p * c) for e, c in zip(spec.tasks, counts, strict=True)]
    final_n = _round_down(raw_n, spec.round_total_to)
    groups: list[tuple[TaskEntry, int, np.ndarray]] = []
    for entry, count, n0, n in zip(spec.tasks, counts, raw_n, final_n, strict=True):
        mixing.append(
            MixingEntry(
                split=split,
                source=entry.source,
                task=entry.task,
                p=entry.p,
                count=count,
                n=n0,
                n_rounded=n,
            )
        )
        uids = scanned[entry.source].column("uid")

        def keys_of(
            rows: np.ndarray,
            repeat: int,
            entry: TaskEntry = entry,
            uids: pa.ChunkedArray = uids,
        ) -> np.ndarray:
            return _hashes(uids.take(pa.array(rows)), seed, "draw", split, entry, repeat)

        for repeat, chosen in _repetitions(pools[entry.source], n, keys_of):
            groups.append((entry, repeat, chosen))
    return groups


def _write_split_plan(
    ctx: BuildContext,
    split: str,
    groups: list[tuple[TaskEntry, int, np.ndarray]],
    scanned: dict[str, pa.Table],
) -> SplitPlan:
    """The split's plan table, one row group per shard (a write task reads only its own),
    and each epoch in shards of its own: the same records, each epoch its own order and
    draws."""
    recipe, spec = ctx.recipe, ctx.recipe.splits[split]
    out = ctx.workdir.plan_table(split)
    tmp = tmp_path(out)
    size = recipe.shard.max_samples
    shards: list[ShardPlan] = []
    n_rows = 0
    with pq.ParquetWriter(tmp, PLAN_SCHEMA) as writer:
        for epoch in range(spec.epochs):
            parts = [
                _plan_rows(ctx, split, spec.draw, entry, repeat, chosen, scanned, epoch)
                for entry, repeat, chosen in groups
            ]
            table = pa.concat_tables(parts) if parts else PLAN_SCHEMA.empty_table()
            table, cuts = _order_and_cut(
                table, recipe.shard.sample_order, size, recipe.seed, split, epoch
            )
            for start, stop in cuts:
                writer.write_table(table.slice(start, stop - start), row_group_size=size)
                shards.append(
                    ShardPlan(
                        split=split,
                        index=len(shards),
                        start=n_rows + start,
                        stop=n_rows + stop,
                        epoch=epoch,
                    )
                )
            n_rows += table.num_rows
    tmp.replace(out)
    return SplitPlan(
        planned=n_rows,
        shards=shards,
        draw=spec.draw,
        round_total_to=spec.round_total_to,
        epochs=spec.epochs,
    )


def _accounting(
    a: Analysis,
    excluded: dict[str, np.ndarray],
    refused: dict[str, np.ndarray],
    image_rejects: list[Reject],
    used: dict[str, np.ndarray],
) -> dict[str, SourceAccounting]:
    """Per source, where its scanned records went (finalize adds the write stage's)."""
    refused_by_reason: dict[str, Counter[str]] = {s: Counter() for s in a.sources}
    for r in image_rejects:
        refused_by_reason[r.source][r.reason] += 1
    valid = a.valid
    return {
        s: SourceAccounting(
            records=int(a.scanned[s].num_rows),
            duplicates=int((~valid[s]).sum()),
            excluded=int(excluded[s].sum()),
            image_rejected=dict(sorted(refused_by_reason[s].items())),
            used=int(used[s].sum()),
            not_drawn=int((valid[s] & ~excluded[s] & ~refused[s] & ~used[s]).sum()),
        )
        for s in a.sources
    }


def _exclusion_counts(
    ctx: BuildContext, a: Analysis, excluded: dict[str, np.ndarray], near: NearCopies
) -> ExclusionCounts:
    """The manifest's exclusion block: where the evaluation images came from, and what
    each source lost to them (``excluded``: by id, bytes and near-copies)."""
    evaluation = a.evaluation
    return ExclusionCounts.model_validate(
        {
            "train_split": ctx.recipe.train_split,
            "evaluation_splits": a.eval_splits,
            "image_ids_from_evaluation_splits": evaluation.from_splits,
            "image_ids_from_rejected_records": evaluation.from_rejected,
            "image_ids_from_user_list": len(ctx.user_exclude_ids),
            "image_ids_total": len(evaluation.ids),
            "image_sha256_total": len(evaluation.sha256),
            "rejected_evaluation_records_without_image": evaluation.without_image,
            "unknown_evaluation_images": list(evaluation.unknown),
            "excluded_records": {s: int(excluded[s].sum()) for s in a.sources},
            "by_source": _by_source(a, near.rows if near.exclude else None),
            "near_duplicates": near.summary,
        }
    )


class EmptyTrainingSplitError(TioDataError):
    """The plan draws no training sample: a build would publish nothing to train on."""


def check_training_split(ctx: BuildContext, summary: PlanSummary) -> None:
    """Refuse a plan whose training split has no sample (:class:`EmptyTrainingSplitError`,
    before any shard is written), saying why: the rounding took every sample
    (``round_total_to`` above the samples drawn, common with a small source), or no
    source has a usable training record (all rejected, excluded or refused). An empty
    evaluation split is only a warning (see :func:`tio_data.cli.print_summary`): the
    training shards are still what the build is for."""
    train = ctx.recipe.train_split
    info = summary.splits.get(train)
    if info is None or info.planned > 0:
        return
    entries = [m for m in summary.mixing if m.split == train]
    drawn = sum(m.n for m in entries)
    if drawn > 0:
        why = (
            f"round_total_to {info.round_total_to} > {drawn} samples drawn (int(p * count) "
            f"over its {len(entries)} entries), so rounding the total down leaves 0; set "
            f"splits.{train}.round_total_to to at most {drawn} (e.g. 1)"
        )
    else:
        left = {m.source: m.count for m in entries}
        why = (
            "no source of the split has a training record left after rejects, duplicates "
            "and the exclusion of evaluation images ("
            + ", ".join(f"{source}: {n}" for source, n in sorted(left.items()))
            + "); tio-data plan lists the rejects by reason"
        )
    raise EmptyTrainingSplitError(f"splits.{train} plans 0 samples, nothing to train on: {why}")


def shards_of(summary: PlanSummary) -> list[ShardPlan]:
    """Every write task, in a fixed order (splits sorted, then shard index)."""
    return summary.shards()
