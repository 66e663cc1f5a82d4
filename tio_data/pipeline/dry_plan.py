"""``tio-data plan``: what a build would make, without writing a shard. It runs the build's
own scan and mixing plan and reports from their outputs, so its counts are the build's by
construction, not an estimate.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from tio_data import __version__
from tio_data.outputs.dry_plan_report import (
    PlanReport,
    RecipeRef,
    SampleCount,
    SourcePlan,
    SourceSplitRecords,
    SplitSummary,
)
from tio_data.pipeline import BuildOptions, prepare_context, scan_and_plan
from tio_data.pipeline.context import BuildContext
from tio_data.pipeline.outdir import BuildError, OutputLock, create_out, output_errors, prepare_out
from tio_data.pipeline.plan import make_plan
from tio_data.pipeline.pools import load_scanned
from tio_data.pipeline.scan import scan_paths
from tio_data.pipeline.stages import PlanSummary, ScanStats, read_stage


def run_plan(
    recipe_path: Path,
    sources: Path,
    options: BuildOptions | None = None,
    *,
    out: Path | None = None,
    decode: bool | None = None,
    **fields: Any,
) -> PlanReport:
    """Scan and plan the build of ``recipe_path`` from ``sources`` (the arguments of
    :func:`tio_data.pipeline.run_build`); returns what it would write.

    ``decode`` (default: only with ``out``) makes the scan decode every image, as a build
    does, so that image rejects are counted and a build can resume from the scan;
    without it the scan reads headers only (no pixel decoded), which is what makes a plan
    fast, at the price of not seeing corrupt pixel data. A plan runs on the local
    executor; ``fields`` replace the options' fields by name.

    With ``out`` the scan and plan stay in ``OUT/.work``, under the same rules as a build's
    (lock, fingerprint, resume), so a ``tio-data build`` with the same arguments resumes
    from them and only writes shards. Without it they go to a temporary folder, deleted
    afterwards.
    """
    opts = BuildOptions.of(options, **fields)
    if decode is None:
        decode = out is not None
    if out is not None and not decode:
        raise BuildError("--out keeps the scan for a build, which needs --decode")
    temporary = None
    if out is None:
        temporary = Path(tempfile.mkdtemp(prefix="tio-data-plan-"))
        target = temporary / "out"
    else:
        target = out
    try:
        image_check = "decode" if decode else "header"
        ctx = prepare_context(recipe_path, sources, target, opts, image_check=image_check)
        wd = ctx.workdir
        create_out(ctx.out)
        with OutputLock(ctx.out), output_errors(wd):
            finished = prepare_out(wd, ctx.fingerprint(), overwrite=opts.overwrite, keep_work=True)
            if finished and not wd.plan_summary.is_file():
                raise BuildError(
                    f"{target} holds this build, finished (its scan was not kept); "
                    f"`tio-data summary {target}` shows its counts"
                )
            if finished:
                summary = make_plan(ctx)  # reads the kept plan
            else:
                summary = scan_and_plan(ctx, executor=opts.workers, progress=opts.progress)
            return _report(ctx, summary, None if out is None else str(out))
    finally:
        if temporary is not None:
            shutil.rmtree(temporary, ignore_errors=True)


def _reject_splits(path: Path, default_split: str) -> Counter[str]:
    """Rejects per split in a rejects file (a reject that did not get as far as its
    record's split counts in the split of its file)."""
    found: Counter[str] = Counter()
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            found[json.loads(line).get("split") or default_split] += 1
    return found


@dataclass
class _Tallies:
    """Per source, what the scan and the duplicate check rejected (by split and by
    reason), the records read per split and the input files."""

    read: dict[str, Counter[str]] = field(default_factory=lambda: defaultdict(Counter))
    rejected: dict[str, Counter[str]] = field(default_factory=lambda: defaultdict(Counter))
    reasons: dict[str, Counter[str]] = field(default_factory=lambda: defaultdict(Counter))
    files: Counter[str] = field(default_factory=Counter)


def _rejects(ctx: BuildContext) -> _Tallies:
    wd = ctx.workdir
    t = _Tallies()
    for task in ctx.scan_tasks:
        _, rejects_path, stats_path = scan_paths(wd.scan_base(task.source, task.index))
        t.files[task.source] += 1
        t.reasons[task.source].update(read_stage(stats_path, ScanStats).rejected)
        by_split = _reject_splits(rejects_path, task.file.split)
        t.rejected[task.source].update(by_split)
        t.read[task.source].update(by_split)
    with open(wd.plan_rejects, encoding="utf-8") as fh:  # duplicates, refused images
        for line in fh:
            r = json.loads(line)
            t.rejected[r["source"]][r["split"]] += 1
            t.reasons[r["source"]][r["reason"]] += 1
    return t


def _source_plan(
    ctx: BuildContext,
    summary: PlanSummary,
    source: str,
    tallies: _Tallies,
    plans: dict[str, pa.Table],
    samples: list[SampleCount],
    split_images: dict[str, set[str]],
) -> SourcePlan:
    """One source's report; adds its planned samples to ``samples`` and their image ids
    to ``split_images``."""
    scanned = load_scanned(ctx, source)
    # the row of a (file_index, row) pair in `scanned`, which concatenates the scan files
    sizes = np.bincount(scanned.column("file_index").to_numpy(), minlength=tallies.files[source])
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    images_used: dict[str, int] = {}
    for split, table in plans.items():
        mine = table.filter(pc.equal(table.column("source"), source))
        rows = offsets[mine.column("file_index").to_numpy()] + mine.column("row").to_numpy()
        ids = scanned.column("image_id").take(pa.array(rows, pa.int64())).drop_null()
        split_images[split].update(pc.unique(ids).to_pylist())
        images_used[split] = len(pc.unique(ids))
        tasks = Counter(mine.column("task").to_pylist())
        samples.extend(
            SampleCount(split=split, source=source, task=t, samples=n) for t, n in tasks.items()
        )
    read, rejected = tallies.read[source], tallies.rejected[source]
    read.update(scanned.column("split").to_pylist())
    acc = summary.accounting[source]
    per_split = {}
    for split in sorted(read):
        excluded = acc.excluded if split == ctx.recipe.train_split else 0
        per_split[split] = SourceSplitRecords(
            read=read[split],
            rejected=rejected[split],
            excluded=excluded,
            available=read[split] - rejected[split] - excluded,
        )
    ex = summary.exclusion.by_source[source]
    return SourcePlan(
        adapter=ctx.recipe.sources[source].adapter,
        files=tallies.files[source],
        read=sum(read.values()),
        rejected=sum(rejected.values()),
        rejected_by_reason=dict(sorted(tallies.reasons[source].items())),
        excluded_by_id=ex.records_by_id,
        excluded_by_content=ex.records_by_content,
        not_drawn=acc.not_drawn,
        used=acc.used,
        splits=per_split,
        images=len(pc.unique(scanned.column("image_id").drop_null())),
        images_used=images_used,
    )


def _report(ctx: BuildContext, summary: PlanSummary, work: str | None) -> PlanReport:
    recipe = ctx.recipe
    tallies = _rejects(ctx)
    plans = {split: pq.read_table(ctx.workdir.plan_table(split)) for split in sorted(recipe.splits)}
    samples: list[SampleCount] = []
    split_images: dict[str, set[str]] = {split: set() for split in plans}
    sources = {
        source: _source_plan(ctx, summary, source, tallies, plans, samples, split_images)
        for source in sorted(recipe.sources)
    }
    _check_counts(summary, sources)
    splits = {
        split: SplitSummary(
            samples=summary.splits[split].planned,
            shards=len(summary.splits[split].shards),
            images=len(split_images[split]),
            draw=spec.draw,
            round_total_to=spec.round_total_to,
            epochs=spec.epochs,
        )
        for split, spec in sorted(recipe.splits.items())
    }
    return PlanReport(
        tool_version=__version__,
        recipe=RecipeRef(name=recipe.name, sha256=recipe.sha256()),
        image_check=ctx.image_check,
        work=work,
        sources=sources,
        exclusion=summary.exclusion,
        mixing=summary.mixing,
        samples=sorted(samples, key=lambda c: (c.split, c.source, c.task)),
        splits=splits,
        samples_total=sum(s.samples for s in splits.values()),
    )


def _check_counts(summary: PlanSummary, sources: dict[str, SourcePlan]) -> None:
    """The report's counts against the plan's own: a difference is a bug here."""
    for s, plan in sources.items():
        excluded = sum(x.excluded for x in plan.splits.values())
        parts = plan.rejected + excluded + plan.not_drawn + plan.used
        if parts != plan.read or sum(plan.rejected_by_reason.values()) != plan.rejected:
            raise RuntimeError(f"plan report: the records of source {s} do not add up")
    for e in summary.mixing:
        split = sources[e.source].splits.get(e.split)
        if split is None or split.available != e.count:
            raise RuntimeError(
                f"plan report: {e.split}/{e.source} has {split and split.available} records "
                f"available, the plan counted {e.count}"
            )
