"""Stage 4, finalize: gather every task's outputs (in task order) into ``manifest.json``
and ``rejects.jsonl``, check that the counts add up and that no evaluation image reached
the training split, and only then declare success (the manifest is written last)."""

from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import polars as pl
import pyarrow.parquet as pq

from tio_data import __version__
from tio_data.core.paper import PAPER_TABLE, paper_key
from tio_data.core.schema import SCHEMA_VERSION
from tio_data.core.token_lengths import TokenStats
from tio_data.errors import TioDataError
from tio_data.io.files import read_json, sha256_file, tmp_path, write_json
from tio_data.outputs.dataset_card import split_patterns, write_hub_files
from tio_data.outputs.leakage import EvaluationSet, find_leaks
from tio_data.outputs.manifest import Manifest
from tio_data.pipeline.context import INPUTS_KEY, BuildContext, inputs_digest
from tio_data.pipeline.image_stage import stage_summary
from tio_data.pipeline.plan import EmptyTrainingSplitError
from tio_data.pipeline.scan import first_task_of_its_file, scan_paths
from tio_data.pipeline.stages import PlanSummary, ScanStats, ShardStats, read_stage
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
    for source, counts in by_source.items():
        key = paper_key(source, ctx.recipe.sources[source].adapter)
        name = key or source
        row = rows.setdefault(name, {"source": name, "images": 0, "records": 0, "samples": 0})
        for k in ("images", "records", "samples"):
            row[k] += counts[k]
        paper = PAPER_TABLE.get(key) if key else None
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


def finalize(ctx: BuildContext) -> dict[str, Any]:
    wd = ctx.workdir
    plan = read_stage(wd.plan_summary, PlanSummary)
    shards = plan.shards()
    used = {s: acc.used for s, acc in plan.accounting.items()}

    # ---- inputs and read-stage rejects, in scan order
    inputs: list[dict[str, Any]] = []
    side_files: dict[tuple[str, str], dict[str, Any]] = {}  # (source, file) -> its entry
    reject_files: list[Path] = []  # concatenated, in this order, into rejects.jsonl
    read: Counter[str] = Counter()
    rejected: dict[str, Counter[str]] = defaultdict(Counter)
    counters: dict[str, Counter[str]] = defaultdict(Counter)
    for i, task in enumerate(ctx.scan_tasks):
        _, rejects_path, stats_path = scan_paths(wd.scan_base(task.source, task.index))
        st = read_stage(stats_path, ScanStats)
        entry = st.model_dump(
            include={"source", "file", "layout", "split", "bytes", "sha256", "read"}
        )
        entry["kind"] = "records"
        first = first_task_of_its_file(ctx, i)
        if first != i:  # one file, several tasks: the first one hashed it
            entry["sha256"] = inputs[first]["sha256"]
        inputs.append(entry)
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
        read[task.source] += st.read
        rejected[task.source].update(st.rejected)
        counters[task.source].update(st.counters)
        reject_files.append(rejects_path)
    inputs += side_files.values()
    reject_files.append(wd.plan_rejects)
    for s, acc in plan.accounting.items():
        if acc.duplicates:
            rejected[s]["duplicate_record"] += acc.duplicates
        rejected[s].update(acc.image_rejected)

    # ---- shards and write-stage failures, in shard order
    shard_entries, counts_rows = [], Counter()
    failed: dict[tuple[str, str], list[str]] = defaultdict(list)  # (source, uid) -> reasons
    write_rejects: Counter[str] = Counter()
    samples_by_split: Counter[str] = Counter()
    token_stats = TokenStats()
    for sh in shards:
        st = read_stage(wd.shard_stats(sh.split, sh.index), ShardStats)
        if st.tokens is not None:
            token_stats.merge(TokenStats.from_json(st.tokens))
        shard_entries.append(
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
        samples_by_split[sh.split] += st.samples
        for key, n in st.counts.items():
            source, task, style = key.split("/")
            counts_rows[(sh.split, source, task, style)] += n
        for g in st.failed_samples:
            failed[(g.source, g.uid)].append(g.reason)
            write_rejects[g.reason] += 1
        base = wd.write_base(sh.split, sh.index)
        reject_files.append(task_rejects(base))

    train = ctx.recipe.train_split
    if train in plan.splits and samples_by_split[train] == 0:
        raise EmptyTrainingSplitError(
            f"splits.{train}: every one of its {plan.splits[train].planned} planned samples "
            "failed at write time (their images changed or broke after the scan), so there "
            f"is nothing to train on; the reasons are in {wd.work}/write"
        )
    evaluation_tmp = wd.plan_evaluation_images
    evaluation = EvaluationSet.read(evaluation_tmp)
    leaks = find_leaks(
        [wd.shard_parquet(s.split, s.index) for s in shards if s.split == train], evaluation
    )
    if leaks:
        raise LeakageError(
            f"{len(leaks)}+ training samples have an evaluation image (a bug in the exclusion; "
            "nothing was published): " + "; ".join(leaks[:3])
        )

    # A record counts as used when at least one of its planned samples was written;
    # if every one failed at write time it is a rejected record (with the first reason).
    records: dict[str, dict[str, int]] = {}
    if failed:
        planned: Counter[tuple[str, str]] = Counter()
        for split in plan.splits:
            t = pq.read_table(wd.plan_table(split), columns=["source", "uid"])
            for s, u in zip(
                t.column("source").to_pylist(), t.column("uid").to_pylist(), strict=True
            ):
                if (s, u) in failed:
                    planned[(s, u)] += 1
        for (s, u), reasons in sorted(failed.items()):
            if len(reasons) == planned[(s, u)]:
                used[s] -= 1
                rejected[s][reasons[0]] += 1
    for s in sorted(ctx.recipe.sources):
        acc = plan.accounting[s]
        rej = dict(sorted(rejected[s].items()))
        rec = {
            "read": read[s],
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
            "counters": dict(sorted(counters[s].items())),
        }

    by_reason: Counter[str] = Counter()
    for s in records:
        by_reason.update(records[s]["rejected_by_reason"])
    counts = [
        {"split": sp, "source": so, "task": ta, "style": st, "samples": n}
        for (sp, so, ta, st), n in sorted(counts_rows.items())
    ]
    images_by_split, unique_images = _image_counts(
        [wd.shard_parquet(s.split, s.index) for s in shards]
    )
    train_tables = [wd.shard_parquet(s.split, s.index) for s in shards if s.split == train]
    paper_rows = _paper_table(ctx, _train_by_source(train_tables))
    splits = {}
    for split in sorted(plan.splits):
        info = plan.splits[split]
        written = samples_by_split[split]
        splits[split] = {
            "samples": written,
            "planned": info.planned,
            "shortfall": info.planned - written,
            "round_total_to": info.round_total_to,
            "shards": sum(1 for e in shard_entries if e["split"] == split),
            "images": images_by_split.get(split, 0),
        }
    shard_files = [
        p.name
        for s in shards
        for p in (
            wd.shard_tar(s.split, s.index),
            wd.shard_parquet(s.split, s.index),
            wd.shard_stats(s.split, s.index),
        )
    ]
    counter = ctx.token_counter()
    manifest = {
        "tool": {"name": "tio-data", "version": __version__},
        "fingerprint": {**ctx.fingerprint(), INPUTS_KEY: inputs_digest(inputs)},
        "schema_version": SCHEMA_VERSION,
        "recipe": {
            "name": ctx.recipe.name,
            "sha256": ctx.recipe.sha256(),
            "resolved": ctx.recipe.model_dump(mode="json"),
        },
        "seed": ctx.recipe.seed,
        "inputs": inputs,
        "image_folders": [
            {"source": source, "documented": documented, "used": used}
            for source in sorted(ctx.recipe.sources)
            for documented, used in ctx.adapter(source).archive_folders()
        ],
        "sources": records,
        "exclusion": {
            **plan.exclusion.model_dump(mode="json"),
            "file": wd.evaluation_images.name,
            "file_sha256": sha256_file(evaluation_tmp),
        },
        "mixing": [m.model_dump(mode="json") for m in plan.mixing],
        "splits": splits,
        "counts": counts,
        "storage": ctx.recipe.shard.storage,
        "images": {"unique": unique_images, **stage_summary(ctx)},
        "tokens": None if counter is None else token_stats.report(ctx.recipe.tokens, counter),
        "rejects": {
            "records": sum(r["rejected"] for r in records.values()),
            "lines": 0,  # set below, once the manifest is complete
            "by_reason": dict(sorted(by_reason.items())),
            "write_stage_samples": dict(sorted(write_rejects.items())),
        },
        "samples": sum(samples_by_split.values()),
        "paper_table": paper_rows,
        "shards": shard_entries,
        "files": sorted([wd.rejects.name, wd.evaluation_images.name, *shard_files]),
    }
    for split, pattern in split_patterns(manifest).items():
        manifest["splits"][split]["pattern"] = pattern
    # the dataset card, shard lists and wids indexes: what the hub tooling reads
    hub_files = write_hub_files(wd.out, manifest)
    manifest["files"] = sorted([*manifest["files"], *hub_files])
    manifest = Manifest.model_validate(manifest).model_dump(mode="json")
    # rejects.jsonl's temporary only now: nothing that can fail above leaves one in OUT
    manifest["rejects"]["lines"] = _concatenate(reject_files, tmp_path(wd.rejects))
    tmp_path(wd.rejects).replace(wd.rejects)
    write_json(wd.evaluation_images, read_json(evaluation_tmp))
    write_json(wd.manifest, manifest, indent=1)
    return manifest
