"""Stage 5 of 5 (scan, images, plan, write, finalize), finalize: gather every task's outputs
(in task order) into ``manifest.json`` and ``rejects.jsonl``, check that the counts add up
and that no evaluation image reached the training split, and only then declare success (the
manifest is written last)."""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import polars as pl
import pyarrow.parquet as pq

from tio_data import __version__
from tio_data.adapters import paper_key, paper_table
from tio_data.core.schema import SCHEMA_VERSION
from tio_data.core.token_lengths import TokenStats
from tio_data.errors import TioDataError
from tio_data.io.files import read_json, sha256_file, tmp_path, write_json
from tio_data.outputs.dataset_card import split_patterns, write_hub_files
from tio_data.outputs.leakage import EvaluationSet, find_leaks
from tio_data.outputs.manifest import InputFacts, Manifest
from tio_data.outputs.names import SHARD_SUFFIXES
from tio_data.outputs.shard_files import ShardStats
from tio_data.pipeline.context import INPUTS_KEY, BuildContext, inputs_digest
from tio_data.pipeline.image_stage import stage_summary
from tio_data.pipeline.plan import EmptyTrainingSplitError
from tio_data.pipeline.scan import first_task_of_its_file, scan_paths
from tio_data.pipeline.stages import PlanSummary, ScanStats, read_stage
from tio_data.pipeline.workdir import task_rejects


class AccountingError(RuntimeError):
    """The manifest's counts do not add up: a bug, never bad input."""


class LeakageError(TioDataError):
    """An evaluation image is in a training shard: the build must not be published."""


def _image_counts(shard_tables: list[Path]) -> tuple[dict[str, int], int]:
    """Unique global image ids per split and in all, from the shards' parquet (lazily)."""
    if not shard_tables:
        return {}, 0
    ids = pl.scan_parquet(shard_tables, glob=False).select("split", "image_id").unique()
    per_split = ids.group_by("split").len().collect()
    unique = ids.select(pl.col("image_id").n_unique()).collect().item()
    return dict(zip(per_split["split"].to_list(), per_split["len"].to_list(), strict=True)), unique


def _train_by_source(shard_tables: list[Path]) -> dict[str, dict[str, int]]:
    """Per source of the training shards: unique images, records and samples."""
    if not shard_tables:
        return {}
    rows = (
        pl.scan_parquet(shard_tables, glob=False)
        .group_by("source")
        .agg(
            pl.col("image_id").n_unique().alias("images"),
            pl.col("record_id").n_unique().alias("records"),
            pl.len().alias("samples"),
        )
        .sort("source")
        .collect()
    )
    return {r.pop("source"): r for r in rows.iter_rows(named=True)}


def _paper_table(ctx: BuildContext, by_source: dict[str, dict[str, int]]) -> list[dict[str, Any]]:
    """The training split per row of the paper's table (spec §5), beside its numbers."""
    rows: dict[str, dict[str, Any]] = {}
    table = paper_table()
    for source, counts in by_source.items():
        key = paper_key(source, ctx.recipe.sources[source].adapter)
        name = key or source
        row = rows.setdefault(name, {"source": name, "images": 0, "records": 0, "samples": 0})
        for k in ("images", "records", "samples"):
            row[k] += counts[k]
        paper = table.get(key) if key else None
        row["paper_images"] = paper.images if paper else None
        row["paper_samples"] = paper.samples if paper else None
    return [rows[k] for k in sorted(rows)]


def _concatenate(parts: list[Path], out: Path) -> int:
    """Stream ``parts`` into ``out`` (constant memory); returns the number of lines."""
    lines = 0
    with open(out, "wb") as dst:
        for part in parts:
            with open(part, "rb") as src:
                for line in src:
                    dst.write(line)
                    lines += 1
    return lines


@dataclass
class _ScanOutputs:
    """What the scan tasks left, gathered in scan order."""

    inputs: list[dict[str, Any]] = field(default_factory=list)  # the manifest's inputs
    reject_files: list[Path] = field(default_factory=list)  # rejects.jsonl's parts, in order
    read: Counter[str] = field(default_factory=Counter)  # records read per source
    rejected: dict[str, Counter[str]] = field(default_factory=lambda: defaultdict(Counter))
    counters: dict[str, Counter[str]] = field(default_factory=lambda: defaultdict(Counter))


@dataclass
class _WriteOutputs:
    """What the write tasks left, gathered in shard order."""

    shards: list[dict[str, Any]] = field(default_factory=list)  # the manifest's shards
    counts: Counter[tuple[str, str, str, str]] = field(default_factory=Counter)
    failed: dict[tuple[str, str], list[str]] = field(default_factory=lambda: defaultdict(list))
    rejects: Counter[str] = field(default_factory=Counter)  # failed samples per reason
    samples_by_split: Counter[str] = field(default_factory=Counter)
    tokens: TokenStats = field(default_factory=TokenStats)
    reject_files: list[Path] = field(default_factory=list)


def finalize(ctx: BuildContext) -> dict[str, Any]:
    """Gather, check (a training split left empty, a leak, counts that do not add up),
    then write rejects.jsonl, evaluation_images.json and, last, manifest.json."""
    wd = ctx.workdir
    plan = read_stage(wd.plan_summary, PlanSummary)
    scan = _gather_scan(ctx, plan)
    written = _gather_write(ctx, plan)
    _check_training_written(ctx, plan, written)
    _check_no_leak(ctx, plan)
    records = _account(ctx, plan, scan, written)
    manifest = _manifest(ctx, plan, scan, written, records)
    # the dataset card, shard lists and wids indexes: what the hub tooling reads
    hub_files = write_hub_files(wd.out, manifest)
    manifest["files"] = sorted([*manifest["files"], *hub_files])
    manifest = Manifest.model_validate(manifest).model_dump(mode="json")
    # rejects.jsonl's temporary only now: nothing that can fail above leaves one in OUT
    parts = [*scan.reject_files, wd.plan_rejects, *written.reject_files]
    manifest["rejects"]["lines"] = _concatenate(parts, tmp_path(wd.rejects))
    tmp_path(wd.rejects).replace(wd.rejects)
    write_json(wd.evaluation_images, read_json(wd.plan_evaluation_images))
    write_json(wd.manifest, manifest, indent=1)
    return manifest


def _gather_scan(ctx: BuildContext, plan: PlanSummary) -> _ScanOutputs:
    """Every scan task's stats: the inputs (a file split over several tasks hashed once,
    by its first; side files once per source), its rejects file, its counts; then the
    plan's rejects per source (records read twice, images refused)."""
    wd, out = ctx.workdir, _ScanOutputs()
    side_files: dict[tuple[str, str], dict[str, Any]] = {}  # (source, file) -> its entry
    for i, task in enumerate(ctx.scan_tasks):
        _, rejects_path, stats_path = scan_paths(wd.scan_base(task.source, task.index))
        st = read_stage(stats_path, ScanStats)
        entry = st.model_dump(include=set(InputFacts.model_fields)) | {"kind": "records"}
        first = first_task_of_its_file(ctx, i)
        if first != i:  # one file, several tasks: the first one hashed it
            entry["sha256"] = out.inputs[first]["sha256"]
        out.inputs.append(entry)
        for side in st.side_files:  # listed once per source, with the hash its first task made
            known = side_files.setdefault((task.source, side.file), {
                "source": task.source,
                "file": side.file,
                "layout": task.file.layout,
                "split": None,
                "bytes": side.bytes,
                "sha256": side.sha256,
                "read": 0,
                "kind": "side",
            })
            known["sha256"] = known["sha256"] or side.sha256
        out.read[task.source] += st.read
        out.rejected[task.source].update(st.rejected)
        out.counters[task.source].update(st.counters)
        out.reject_files.append(rejects_path)
    out.inputs += side_files.values()
    for s, acc in plan.accounting.items():
        if acc.duplicates:
            out.rejected[s]["duplicate_record"] += acc.duplicates
        out.rejected[s].update(acc.image_rejected)
    return out


def _gather_write(ctx: BuildContext, plan: PlanSummary) -> _WriteOutputs:
    """Every shard's stats: its manifest entry, its sample counts, its failed samples."""
    wd, out = ctx.workdir, _WriteOutputs()
    for sh in plan.shards():
        st = read_stage(wd.shard_stats(sh.split, sh.index), ShardStats)
        if st.tokens is not None:
            out.tokens.merge(TokenStats.from_json(st.tokens))
        out.shards.append(
            {
                "name": st.shard,
                "split": sh.split,
                "epoch": sh.epoch,
                "samples": st.samples,
                "items": st.items,
                "bytes": st.bytes,
                "sha256": st.sha256,
            }
        )
        out.samples_by_split[sh.split] += st.samples
        for key, n in st.counts.items():
            source, task, style = key.split("/")
            out.counts[(sh.split, source, task, style)] += n
        for g in st.failed_samples:
            out.failed[(g.source, g.uid)].append(g.reason)
            out.rejects[g.reason] += 1
        out.reject_files.append(task_rejects(wd.write_base(sh.split, sh.index)))
    return out


def _check_training_written(ctx: BuildContext, plan: PlanSummary, written: _WriteOutputs) -> None:
    train = ctx.recipe.train_split
    if train in plan.splits and written.samples_by_split[train] == 0:
        raise EmptyTrainingSplitError(
            f"splits.{train}: every one of its {plan.splits[train].planned} planned samples "
            "failed at write time (their images changed or broke after the scan), so there "
            f"is nothing to train on; the reasons are in {ctx.workdir.work}/write"
        )


def _check_no_leak(ctx: BuildContext, plan: PlanSummary) -> None:
    """The leakage gate: the training shards as written, against the evaluation set."""
    wd, train = ctx.workdir, ctx.recipe.train_split
    evaluation = EvaluationSet.read(wd.plan_evaluation_images)
    leaks = find_leaks(
        [wd.shard_parquet(s.split, s.index) for s in plan.shards() if s.split == train],
        evaluation,
    )
    if leaks:
        raise LeakageError(
            f"{len(leaks)}+ training samples have an evaluation image (a bug in the exclusion; "
            "nothing was published): " + "; ".join(leaks[:3])
        )


def _account(
    ctx: BuildContext, plan: PlanSummary, scan: _ScanOutputs, written: _WriteOutputs
) -> dict[str, dict[str, Any]]:
    """Per source: every record read is exactly one of rejected, excluded, not drawn,
    used (an :class:`AccountingError` when not). A record counts as used when at least
    one of its planned samples was written; if every one failed at write time it is a
    rejected record (with the first reason)."""
    used = {s: acc.used for s, acc in plan.accounting.items()}
    rejected = scan.rejected
    if written.failed:
        planned: Counter[tuple[str, str]] = Counter()
        for split in plan.splits:
            t = pq.read_table(ctx.workdir.plan_table(split), columns=["source", "uid"])
            for s, u in zip(
                t.column("source").to_pylist(), t.column("uid").to_pylist(), strict=True
            ):
                if (s, u) in written.failed:
                    planned[(s, u)] += 1
        for (s, u), reasons in sorted(written.failed.items()):
            if len(reasons) == planned[(s, u)]:
                used[s] -= 1
                rejected[s][reasons[0]] += 1
    records: dict[str, dict[str, Any]] = {}
    for s in sorted(ctx.recipe.sources):
        acc = plan.accounting[s]
        rej = dict(sorted(rejected[s].items()))
        rec = {
            "read": scan.read[s],
            "rejected": sum(rej.values()),
            "excluded": acc.excluded,
            "not_drawn": acc.not_drawn,
            "used": used[s],
        }
        if rec["rejected"] + rec["excluded"] + rec["not_drawn"] + rec["used"] != rec["read"]:
            raise AccountingError(f"source {s}: records do not add up: {rec}")
        records[s] = {
            **rec,
            "rejected_by_reason": rej,
            "counters": dict(sorted(scan.counters[s].items())),
        }
    return records


def _splits(
    plan: PlanSummary, written: _WriteOutputs, images_by_split: dict[str, int]
) -> dict[str, dict[str, Any]]:
    splits = {}
    for split in sorted(plan.splits):
        info = plan.splits[split]
        samples = written.samples_by_split[split]
        splits[split] = {
            "samples": samples,
            "planned": info.planned,
            "shortfall": info.planned - samples,
            "round_total_to": info.round_total_to,
            "shards": sum(1 for e in written.shards if e["split"] == split),
            "images": images_by_split.get(split, 0),
        }
    return splits


def _manifest(
    ctx: BuildContext,
    plan: PlanSummary,
    scan: _ScanOutputs,
    written: _WriteOutputs,
    records: dict[str, dict[str, Any]],
) -> dict[str, Any]:
    """The manifest's body (before the hub files and its validation)."""
    wd, shards, train = ctx.workdir, plan.shards(), ctx.recipe.train_split
    by_reason: Counter[str] = Counter()
    for r in records.values():
        by_reason.update(r["rejected_by_reason"])
    counts = [
        {"split": sp, "source": so, "task": ta, "style": st, "samples": n}
        for (sp, so, ta, st), n in sorted(written.counts.items())
    ]
    images_by_split, unique_images = _image_counts(
        [wd.shard_parquet(s.split, s.index) for s in shards]
    )
    train_tables = [wd.shard_parquet(s.split, s.index) for s in shards if s.split == train]
    shard_files = [
        f"{wd.shard_name(s.split, s.index)}{suffix}" for s in shards for suffix in SHARD_SUFFIXES
    ]
    counter = ctx.token_counter()
    manifest = {
        "tool": {"name": "tio-data", "version": __version__},
        "fingerprint": {**ctx.fingerprint(), INPUTS_KEY: inputs_digest(scan.inputs)},
        "schema_version": SCHEMA_VERSION,
        "recipe": {
            "name": ctx.recipe.name,
            "sha256": ctx.recipe.sha256(),
            "resolved": ctx.recipe.model_dump(mode="json"),
        },
        "seed": ctx.recipe.seed,
        "inputs": scan.inputs,
        "sources": records,
        "exclusion": {
            **plan.exclusion.model_dump(mode="json"),
            "file": wd.evaluation_images.name,
            "file_sha256": sha256_file(wd.plan_evaluation_images),
        },
        "mixing": [m.model_dump(mode="json") for m in plan.mixing],
        "splits": _splits(plan, written, images_by_split),
        "counts": counts,
        "storage": ctx.recipe.shard.storage,
        "images": {"unique": unique_images, **stage_summary(ctx)},
        "tokens": None if counter is None else written.tokens.report(ctx.recipe.tokens, counter),
        "rejects": {
            "records": sum(r["rejected"] for r in records.values()),
            "lines": 0,  # set once the manifest is complete
            "by_reason": dict(sorted(by_reason.items())),
            "write_stage_samples": dict(sorted(written.rejects.items())),
        },
        "samples": sum(written.samples_by_split.values()),
        "paper_table": _paper_table(ctx, _train_by_source(train_tables)),
        "shards": written.shards,
        "files": sorted([wd.rejects.name, wd.evaluation_images.name, *shard_files]),
    }
    for split, pattern in split_patterns(manifest).items():
        manifest["splits"][split]["pattern"] = pattern
    return manifest
