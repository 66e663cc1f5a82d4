"""The build: scan → images → plan → write → finalize, resumable and deterministic. Each
stage is a list of tasks (pure functions of context and task index that write their own
outputs and a completion marker last) or a single step in the driver, so rerunning a
killed build skips every finished task.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from tio_data.adapters import load_checked_recipe
from tio_data.config.recipe import load_exclude_list
from tio_data.core.token_lengths import TokenCounter, resolve_tokenizer
from tio_data.io.files import read_json
from tio_data.pipeline.context import BuildContext, resolve_context
from tio_data.pipeline.executors import ExecutorSpec, executor_session, release_memory, run_tasks
from tio_data.pipeline.finalize import finalize
from tio_data.pipeline.image_stage import list_wanted, merge_index, run_image_task
from tio_data.pipeline.options import BuildOptions
from tio_data.pipeline.outdir import (
    BuildError,
    OutputLock,
    create_out,
    output_errors,
    prepare_out,
    remove_work,
)
from tio_data.pipeline.plan import (
    EmptyTrainingSplitError,
    check_training_split,
    make_plan,
    shards_of,
)
from tio_data.pipeline.pools import analyse
from tio_data.pipeline.scan import run_scan_task
from tio_data.pipeline.stages import PlanSummary
from tio_data.pipeline.write import run_write_task

__all__ = [
    "BuildError",
    "BuildOptions",
    "BuildResult",
    "EmptyTrainingSplitError",
    "ExecutorSpec",
    "prepare_context",
    "run_build",
    "scan_and_plan",
]


@dataclass(frozen=True)
class BuildResult:
    manifest: dict[str, Any]
    skipped: bool  # True when the output was already complete


def prepare_context(
    recipe_path: Path,
    sources: Path,
    out: Path,
    options: BuildOptions | None = None,
    *,
    image_check: Literal["decode", "header"] = "decode",
) -> BuildContext:
    """The recipe read and checked against the sources (every adapter found its files,
    the split names and task kinds fit): everything a build or a plan needs, before any
    reading or writing. The options' ``seed`` and ``unknown_evaluation_images`` override
    the recipe's."""
    options = options or BuildOptions()
    recipe = load_checked_recipe(
        recipe_path, seed=options.seed, unknown_evaluation_images=options.unknown_evaluation_images
    )
    if not sources.is_dir():
        raise BuildError(f"sources folder not found: {sources}")
    exclude_ids = load_exclude_list(recipe_path, recipe, options.exclude_images)
    tokenizer_dir = resolve_tokenizer(recipe.tokens, recipe_path.parent, options.tokenizer)
    if tokenizer_dir is not None:
        TokenCounter.for_folder(tokenizer_dir)  # a folder that is not TiO's tokenizer fails here
    return resolve_context(
        recipe, sources.resolve(), out.resolve(), exclude_ids, image_check, tokenizer_dir
    )


def scan_and_plan(
    ctx: BuildContext, *, executor: ExecutorSpec | int, progress: bool
) -> PlanSummary:
    """Stages 1 to 3: every scan task (finished ones skipped), the images, the plan
    (``executor`` an int: that many local worker processes)."""
    if isinstance(executor, int):
        executor = ExecutorSpec(workers=executor)
    run_tasks(
        run_scan_task,
        ctx,
        len(ctx.scan_tasks),
        executor=executor,
        desc="scan",
        unit="records",
        progress=progress,
    )
    if ctx.image_check == "decode" and not ctx.workdir.plan_summary.exists():
        analysis = analyse(ctx)  # the pools: the image stage's work, then the plan's draw
        n_image_tasks = list_wanted(ctx, analysis)
        run_tasks(
            run_image_task,
            ctx,
            n_image_tasks,
            executor=executor,
            desc="images",
            unit="images",
            progress=progress,
        )
        merge_index(ctx, n_image_tasks)
        release_memory()  # what listing the images' work left behind, before the plan
        return make_plan(ctx, analysis)
    return make_plan(ctx)


def run_build(
    recipe_path: Path,
    sources: Path,
    out: Path,
    options: BuildOptions | None = None,
    **fields: Any,
) -> BuildResult:
    """Build the corpus of a recipe from the source folders under ``sources`` into ``out``.

    ``out`` is locked from before anything is written in it until the end (a second
    build into it gets a :class:`BuildError`), and holds only the build: the folder
    rules (reuse, resume, ``--overwrite``, refusing foreign entries) live in
    :mod:`tio_data.pipeline.outdir`. Failures to write ``out`` (full, read-only, ...) are
    a :class:`BuildError` too; the build is then unfinished and a rerun resumes it.
    ``fields`` replace the options' fields by name (``run_build(r, s, o, workers=2)``).
    """
    opts = BuildOptions.of(options, **fields)
    ctx = prepare_context(recipe_path, sources, out, opts)
    spec = ExecutorSpec(kind=opts.executor, workers=opts.workers, ray_address=opts.ray_address)
    progress = opts.progress
    wd = ctx.workdir
    create_out(ctx.out)
    with OutputLock(ctx.out), output_errors(wd):
        if prepare_out(wd, ctx.fingerprint(), overwrite=opts.overwrite, keep_work=opts.keep_work):
            return BuildResult(read_json(wd.manifest), skipped=True)
        with executor_session(spec):  # one pool (or Ray cluster) for every stage
            summary = scan_and_plan(ctx, executor=spec, progress=progress)
            try:
                check_training_split(ctx, summary)
            except EmptyTrainingSplitError:
                # a recipe to change, not a build to resume: OUT is left as it was
                remove_work(wd)
                raise
            release_memory()  # the plan's tables: the driver waits for the writers next
            run_tasks(
                run_write_task,
                ctx,
                len(shards_of(summary)),
                executor=spec,
                desc="write",
                unit="samples",
                progress=progress,
            )
        release_memory()
        manifest = finalize(ctx)
        if not opts.keep_work:
            remove_work(wd)
    return BuildResult(manifest, skipped=False)
