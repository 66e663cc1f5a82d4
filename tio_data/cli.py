"""The ``tio-data`` command. Every error a user can cause ends in one readable line
and a non-zero exit, never a traceback."""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, TypeVar

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from tio_data import __version__
from tio_data.errors import TioDataError

if TYPE_CHECKING:
    from tio_data.outputs.dry_plan_report import PlanReport
    from tio_data.pipeline.options import BuildOptions

app = typer.Typer(
    help="Build TiO's interactive-visual-grounding corpus as validated WebDataset shards.\n\n"
    "Example: tio-data build --recipe recipes/ivg.yaml --sources demo/sources --out demo/out",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
schema_app = typer.Typer(
    help="JSON Schemas of the sample, record, reject, recipe and manifest models.\n\n"
    "Example: tio-data schema export --check",
    no_args_is_help=True,
)
app.add_typer(schema_app, name="schema")
sources_app = typer.Typer(
    help="Getting the sources: what a recipe needs (list), whether a tree is complete and "
    "laid out as the adapters read it (check), fetching it (fetch).\n\n"
    "Example: tio-data sources check --recipe full --sources /data",
    no_args_is_help=True,
)
app.add_typer(sources_app, name="sources")
# Piped or captured output gets a wide console: 80 columns would fold task names.
console = Console(width=None if sys.stdout.isatty() else 160)
err_console = Console(stderr=True, soft_wrap=True)
T = TypeVar("T")


def plain(value: object) -> str:
    """``value`` as text that rich prints as it is: a path or a value holding ``[/]`` or
    ``[bold]`` is shown, never rendered as markup (nor does it break the line's markup)."""
    return escape(str(value))


def print_error(message: object) -> None:
    """The one place an ``error:`` line is printed: the message as plain text (an error
    names paths and values from the data; the Ray hint ``pip install 'tio-data[ray]'``
    keeps its ``[ray]``)."""
    err_console.print(f"[bold red]error:[/] {plain(message)}", highlight=False)


def _run(fn: Callable[[], T]) -> T:
    try:
        return fn()
    except (TioDataError, FileExistsError) as exc:
        print_error(exc)
        raise typer.Exit(2) from None


def _recipe_path(value: Path) -> Path:
    """A recipe file, or a bundled recipe's name (tio_data/recipes/), from any directory."""
    from tio_data.config.recipe import RecipeError, resolve_recipe_path

    try:
        return resolve_recipe_path(value)
    except RecipeError as exc:  # one line, like every other error
        print_error(exc)
        raise typer.Exit(2) from None


# The options of every command that builds or plans a recipe.
RecipeOption = Annotated[
    Path,
    typer.Option(
        help="Recipe YAML, or a bundled recipe's name: full, ivg, only_invig, "
        "ablations/tio/wo_vg, ...",
        callback=_recipe_path,
    ),
]
SourcesOption = Annotated[
    Path, typer.Option(help="Folder holding the source folders the recipe names.")
]
StrictLeakageOption = Annotated[
    bool | None,
    typer.Option(
        "--strict-leakage/--allow-unknown-evaluation-images",
        help="A rejected evaluation record whose image cannot be known: stop with an error "
        "naming it (strict), or build on with a warning, the record listed in the manifest. "
        "Default: the recipe's unknown_evaluation_images (error unless it says warn).",
    ),
]


def _unknown_images_policy(strict: bool | None) -> Literal["error", "warn"] | None:
    """The recipe override of ``--strict-leakage`` / ``--allow-unknown-evaluation-images``."""
    return None if strict is None else "error" if strict else "warn"



def default_workers() -> int:
    """One worker per core this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _executor_kind(name: str) -> Literal["local", "ray"]:
    if name not in ("local", "ray"):
        print_error(f"unknown executor {name!r}; known: local, ray")
        raise typer.Exit(2)
    return "local" if name == "local" else "ray"


def _version(value: bool) -> None:
    if value:
        console.print(f"tio-data {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Show the version.")
    ] = False,
) -> None:
    """tio-data: sources → normalized records → TiO prompts → WebDataset shards."""


@app.command()
def build(
    recipe: RecipeOption,
    sources: SourcesOption,
    out: Annotated[
        str,
        typer.Option(
            help="Output folder for shards and manifest, or an object store prefix: "
            "s3://bucket/prefix (built in a local staging folder, then uploaded, manifest "
            "last) or file:///absolute/path (a local folder)."
        ),
    ],
    workers: Annotated[
        int | None,
        typer.Option(
            min=1, help="Worker processes (local) or concurrent tasks (ray); default: cores."
        ),
    ] = None,
    executor: Annotated[
        str, typer.Option(help="Where tasks run: local (a process pool) or ray.")
    ] = "local",
    ray_address: Annotated[
        str | None,
        typer.Option(help="With --executor ray: the cluster to join (default: start a local one)."),
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Override the recipe's seed.")] = None,
    exclude_images: Annotated[
        Path | None, typer.Option(help="Extra JSON list of global image ids to keep out of train.")
    ] = None,
    keep_work: Annotated[bool, typer.Option(help="Keep OUT/.work after success.")] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing tio-data output.")] = False,
    progress: Annotated[bool, typer.Option(help="Show progress bars.")] = True,
    tokenizer: Annotated[
        Path | None,
        typer.Option(
            help="TiO's tokenizer folder: count every sample's tokens against TiO's limits "
            "(overrides the recipe's tokens.tokenizer)."
        ),
    ] = None,
    staging: Annotated[
        Path | None,
        typer.Option(
            help="With an s3:// --out: the local folder to build in before uploading "
            "(default: $TIO_DATA_STAGING or ~/.cache/tio-data/staging/<hash of the URL>)."
        ),
    ] = None,
    keep_staging: Annotated[
        bool, typer.Option(help="With an s3:// --out: keep the staging folder after upload.")
    ] = False,
    strict_leakage: StrictLeakageOption = None,
    storage_options: Annotated[
        str | None,
        typer.Option(
            help='With an s3:// --out: s3fs options as JSON, e.g. \'{"endpoint_url": '
            '"http://127.0.0.1:9000"}\' (default: the AWS_* variables and ~/.aws).'
        ),
    ] = None,
) -> None:
    """Build a corpus. A killed build resumes where it stopped when rerun.

    Example: tio-data build --recipe recipes/ivg.yaml --sources demo/sources --out demo/out

    Example: tio-data build --recipe recipes/ivg.yaml --sources demo/sources --out s3://bucket/ivg
    """
    from tio_data.pipeline import BuildOptions, run_build
    from tio_data.pipeline.object_store import local_out

    start = time.monotonic()
    folder = _run(lambda: local_out(out))
    options = BuildOptions(  # what a build into a folder and into a store share
        workers=workers or default_workers(),
        executor=_executor_kind(executor),
        ray_address=ray_address,
        seed=seed,
        exclude_images=exclude_images,
        keep_work=keep_work,
        overwrite=overwrite,
        progress=progress,
        tokenizer=tokenizer,
        unknown_evaluation_images=_unknown_images_policy(strict_leakage),
    )
    if folder is None:
        _build_to_url(
            recipe,
            sources,
            out,
            options,
            start=start,
            staging=staging,
            keep_staging=keep_staging,
            storage_options=storage_options,
        )
        return
    if staging is not None or keep_staging or storage_options is not None:
        print_error(
            "--staging, --keep-staging and --storage-options are for an "
            f"object store --out (s3://...), not the folder {out}"
        )
        raise typer.Exit(2)
    result = _run(lambda: run_build(recipe, sources, folder, options))
    if result.skipped:
        console.print(f"{plain(out)} already holds this build; nothing to do.")
    print_summary(result.manifest)
    elapsed = time.monotonic() - start
    samples = result.manifest["samples"]
    console.print(
        f"{samples} samples in {len(result.manifest['shards'])} shards → {plain(out)} "
        f"({elapsed:.1f} s, {samples / max(elapsed, 1e-9):.0f} samples/s)"
    )


def _build_to_url(
    recipe: Path,
    sources: Path,
    url: str,
    options: BuildOptions,
    *,
    start: float,
    staging: Path | None,
    keep_staging: bool,
    storage_options: str | None,
) -> None:
    """``build`` into an object store (:mod:`tio_data.pipeline.object_store`), with its report."""
    from tio_data.pipeline.object_store import build_to_url, parse_storage_options

    result = _run(
        lambda: build_to_url(
            recipe,
            sources,
            url,
            options,
            staging=staging,
            keep_staging=keep_staging,
            storage_options=parse_storage_options(storage_options),
        )
    )
    if result.skipped:
        console.print(f"{plain(url)} already holds this build; nothing to do.")
    print_summary(result.manifest)
    elapsed = time.monotonic() - start
    samples = result.manifest["samples"]
    console.print(
        f"{samples} samples in {len(result.manifest['shards'])} shards → {plain(url)} "
        f"({elapsed:.1f} s, {samples / max(elapsed, 1e-9):.0f} samples/s); uploaded "
        f"{len(result.uploaded)} objects, {len(result.reused)} already there",
        highlight=False,
    )
    if result.staging_kept:
        console.print(f"staging folder kept: {plain(result.staging)}", highlight=False)


@app.command()
def plan(
    recipe: RecipeOption,
    sources: SourcesOption,
    out: Annotated[
        Path | None,
        typer.Option(
            help="Keep the scan and plan in OUT/.work: a build with the same arguments then "
            "only writes the shards. Default: a temporary folder, deleted."
        ),
    ] = None,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the report as JSON (schemas/plan.schema.json).")
    ] = False,
    workers: Annotated[int, typer.Option(min=1, help="Processes for the scan.")] = 1,
    seed: Annotated[int | None, typer.Option(help="Override the recipe's seed.")] = None,
    exclude_images: Annotated[
        Path | None, typer.Option(help="Extra JSON list of global image ids to keep out of train.")
    ] = None,
    overwrite: Annotated[
        bool, typer.Option(help="With --out: replace an existing tio-data output.")
    ] = False,
    progress: Annotated[bool, typer.Option(help="Show progress bars (on stderr).")] = True,
    decode: Annotated[
        bool | None,
        typer.Option(
            "--decode/--no-decode",
            help="Decode every image as a build does (default: only with --out; without it "
            "only headers are read: fast, but corrupt pixel data is not seen).",
        ),
    ] = None,
    strict_leakage: StrictLeakageOption = None,
) -> None:
    """What a build would make, without writing a shard.

    Records per source and split, rejects by reason, exclusions, samples per
    split/source/task after mixing, images. It runs the build's own scan and mixing, so
    the counts are the build's; by default it reads image headers only (no pixel
    decoded), so an image whose pixel data is corrupt is counted as available.

    Example: tio-data plan --recipe recipes/ivg.yaml --sources demo/sources --json
    """
    from tio_data.pipeline import BuildOptions
    from tio_data.pipeline.dry_plan import run_plan

    start = time.monotonic()
    options = BuildOptions(
        workers=workers,
        seed=seed,
        exclude_images=exclude_images,
        overwrite=overwrite,
        progress=progress,
        unknown_evaluation_images=_unknown_images_policy(strict_leakage),
    )
    report = _run(lambda: run_plan(recipe, sources, options, out=out, decode=decode))
    if as_json:
        typer.echo(report.model_dump_json(indent=2))
        return
    print_plan(report)
    print_unknown_images(report.exclusion.model_dump())
    where = (
        f"scan and plan kept in {plain(out)}/.work: `tio-data build` with the same arguments "
        "resumes from them"
        if out is not None
        else "nothing kept (use --out to let a build reuse the scan)"
    )
    console.print(
        f"{report.samples_total} samples planned in {time.monotonic() - start:.1f} s; "
        + (
            "every image was decoded (image rejects are counted)"
            if report.image_check == "decode"
            else "image headers only (an image with corrupt pixel data counts as available)"
        )
        + f"; {where}",
        highlight=False,
    )


@app.command()
def validate(
    out: Annotated[Path, typer.Argument(help="A build output folder.")],
) -> None:
    """Re-read every shard and check it against the schema and the manifest.

    Example: tio-data validate demo/out
    """
    from tio_data.tools.validate import validate_build

    report = validate_build(out)
    if report.ok:
        console.print(
            f"[green]valid:[/] {report.shards} shards, {report.samples} samples in {plain(out)}"
        )
        return
    for p in report.problems[:50]:
        err_console.print(f"[red]✗[/] {plain(p)}", highlight=False)
    if len(report.problems) > 50:
        err_console.print(f"... and {len(report.problems) - 50} more")
    err_console.print(f"[bold red]invalid:[/] {len(report.problems)} problem(s) in {plain(out)}")
    raise typer.Exit(1)


@app.command("make-demo-sources")
def make_demo_sources(
    directory: Annotated[Path, typer.Argument(help="Where to write the demo source tree.")],
    scale: Annotated[
        int, typer.Option(min=1, help="Size multiplier (1 = a few hundred records).")
    ] = 1,
    seed: Annotated[int, typer.Option(help="Generator seed.")] = 0,
    bad_records: Annotated[
        bool, typer.Option(help="Plant one bad record of each kind (for tests and demos).")
    ] = False,
    photos: Annotated[
        bool,
        typer.Option(
            help="Photo-like JPEGs of real sizes (COCO 640x480, OpenImages 1024-1600 px, "
            "~150/~400 KB) instead of small generated images: for benchmarks."
        ),
    ] = False,
    source: Annotated[
        list[str] | None,
        typer.Option(
            help="Write only this source (repeatable); default all: guesswhat, invig, "
            "refcoco, visdial, llava, cc_sbu_align, openimages, coco_instances."
        ),
    ] = None,
    profile: Annotated[
        str | None,
        typer.Option(
            help="A named size instead of --scale: 'tio' is every source of TiO's mixture "
            "at its published record counts (~777K records on ~175K thumbnails, photos "
            "shared across sources), written once and cached (PROFILE.json)."
        ),
    ] = None,
    fraction: Annotated[
        float,
        typer.Option(min=0.0001, max=1.0, help="With --profile: this share of every count."),
    ] = 1.0,
    photo_images: Annotated[
        int,
        typer.Option(
            min=0,
            help="With --profile: about this many photo-like JPEGs of real size, spread "
            "over the tree, among the thumbnails.",
        ),
    ] = 0,
) -> None:
    """Write demo source trees of every source in their official layouts.

    Example: tio-data make-demo-sources demo/sources --scale 2
    Example: tio-data make-demo-sources demo/photos --photos --scale 20 --source guesswhat
    Example: tio-data make-demo-sources /work/tmp/tio --profile tio --fraction 0.1
    """
    if profile is not None:
        _make_profile_sources(directory, profile, fraction, seed, photo_images)
        return
    from tio_data.demo import DemoImages, write_demo_sources

    images = DemoImages(style="photo") if photos else DemoImages()
    summary = _run(
        lambda: write_demo_sources(
            directory, scale, seed=seed, bad_records=bad_records, images=images, sources=source
        )
    )
    console.print(f"wrote {summary.files} files ({summary.images} images) to {plain(directory)}")
    for name, n in sorted(summary.records.items()):
        console.print(f"  {name}: {n} records")
    if summary.planted_rejects:
        console.print(f"  planted bad records: {summary.planted_rejects}")


def _make_profile_sources(
    directory: Path, profile: str, fraction: float, seed: int, photos: int
) -> None:
    """make-demo-sources --profile: the cached profile tree, with a line per source."""
    from tio_data.demo.profile import PROFILES, write_profile_sources

    if profile not in PROFILES:
        print_error(f"unknown profile {profile!r}: known profiles are {', '.join(PROFILES)}")
        raise typer.Exit(2)

    def progress(name: str, records: dict[str, int], images: int, seconds: float) -> None:
        console.print(
            f"  {name}: {sum(records.values()):,} records, {images:,} new images, {seconds:.1f} s"
        )

    started = time.perf_counter()
    summary, cached = _run(
        lambda: write_profile_sources(
            directory, profile, fraction=fraction, seed=seed, photos=photos, progress=progress
        )
    )
    total = sum(summary.records.values())
    if cached:
        console.print(f"up to date: {plain(directory)} (profile {profile}, fraction {fraction})")
    else:
        console.print(
            f"wrote {summary.files:,} files ({summary.images:,} images, {summary.photos:,} "
            f"photo-like) to {plain(directory)} in {time.perf_counter() - started:.1f} s"
        )
    console.print(f"  {total:,} records")


@app.command()
def summary(out: Annotated[Path, typer.Argument(help="A build output folder.")]) -> None:
    """Print the summary tables of a finished build.

    Example: tio-data summary demo/out
    """
    from tio_data.outputs.build_folder import load_build_manifest

    print_summary(_run(lambda: load_build_manifest(out, export=False)), mixing=True)


@app.command()
def demo(
    directory: Annotated[Path, typer.Option(help="Working folder for the demo.")] = Path("demo"),
    scale: Annotated[
        int,
        typer.Option(
            min=1,
            help="Demo size multiplier (at 3 most sources of full reach the training split: "
            "TiO's rounding to 512 takes from the last entries).",
        ),
    ] = 3,
    workers: Annotated[int, typer.Option(min=1, help="Processes for the build.")] = 1,
    recipe: RecipeOption = Path("full"),
    shard_samples: Annotated[
        int,
        typer.Option(
            min=1,
            help="Samples per shard of the demo build: small, so that every split has "
            "several shards, as a DataLoader with several workers wants.",
        ),
    ] = 25,
    tokenizer: Annotated[
        Path | None,
        typer.Option(help="TiO's tokenizer folder: count tokens against TiO's limits."),
    ] = None,
) -> None:
    """The whole job on bundled demo data: make sources, build, validate, summarize.

    The build's recipe is DIRECTORY/recipe.yaml: the given recipe with
    shard.max_samples set to --shard-samples.

    Example: tio-data demo --directory demo --scale 3 --recipe full
    """
    from tio_data.adapters import load_checked_recipe
    from tio_data.demo import write_demo_sources
    from tio_data.pipeline import run_build
    from tio_data.tools.validate import validate_build

    sources, out = directory / "sources", directory / "out"
    if out.exists():
        shutil.rmtree(out)
    made = _run(lambda: write_demo_sources(sources, scale))
    console.print(f"demo sources: {made.files} files, {made.images} images in {plain(sources)}")
    demo_recipe = directory / "recipe.yaml"
    base = _run(lambda: load_checked_recipe(recipe))
    demo_recipe.write_text(
        f"# written by tio-data demo: {recipe.resolve()} in shards of {shard_samples}\n"
        f"version: 1\nname: {base.name}\nextends: {json.dumps(str(recipe.resolve()))}\n"
        f"shard:\n  max_samples: {shard_samples}\n",
        encoding="utf-8",
    )
    start = time.monotonic()
    result = _run(
        lambda: run_build(demo_recipe, sources, out, workers=workers, tokenizer=tokenizer)
    )
    elapsed = time.monotonic() - start
    report = validate_build(out)
    print_summary(result.manifest)
    samples = result.manifest["samples"]
    console.print(
        f"built {samples} samples in {elapsed:.1f} s "
        f"({samples / max(elapsed, 1e-9):.0f} samples/s) → {plain(out)}"
    )
    if not report.ok:
        for p in report.problems[:20]:
            err_console.print(f"[red]✗[/] {plain(p)}", highlight=False)
        raise typer.Exit(1)
    console.print(f"[green]valid:[/] {report.shards} shards, {report.samples} samples")


@schema_app.command("export")
def schema_export(
    out: Annotated[Path, typer.Option(help="Folder for the *.schema.json files.")] = Path(
        "schemas"
    ),
    check: Annotated[bool, typer.Option(help="Only check that the files are current.")] = False,
) -> None:
    """Write (or check) the JSON Schemas generated from the pydantic models.

    Example: tio-data schema export --out schemas
    """
    from tio_data.tools.json_schemas import export_schemas, stale_schemas

    if check:
        stale = stale_schemas(out)
        if stale:
            err_console.print(f"[bold red]stale:[/] {', '.join(stale)}; run tio-data schema export")
            raise typer.Exit(1)
        console.print("schemas are current")
        return
    for path in export_schemas(out):
        console.print(f"wrote {plain(path)}")


def print_summary(manifest: dict[str, Any], *, mixing: bool = False) -> None:
    """Per split/source/task counts, per-source record accounting, rejects by reason
    (and, with ``mixing``, how TiO's mixing rule turned record counts into draws)."""
    t = Table(title=f"samples — recipe {manifest['recipe']['name']}", title_justify="left")
    for col in ("split", "source", "task", "style", "samples"):
        t.add_column(col, justify="right" if col == "samples" else "left", overflow="fold")
    per_task: dict[tuple[str, str, str], dict[str, int]] = {}
    for c in manifest["counts"]:
        per_task.setdefault((c["split"], c["source"], c["task"]), {})[c["style"]] = c["samples"]
    for (split, source, task), styles in per_task.items():
        style_text = ", ".join(f"{k} {v}" for k, v in sorted(styles.items()))
        t.add_row(split, source, task, style_text, str(sum(styles.values())))
    t.add_row("all", "", "", "", str(manifest["samples"]), style="bold")
    console.print(t)

    a = Table(title="records per source", title_justify="left")
    for col in ("source", "read", "used", "not drawn", "excluded (eval image)", "rejected"):
        a.add_column(col, justify="left" if col == "source" else "right", overflow="fold")
    for source, rec in manifest["sources"].items():
        a.add_row(
            source, *(str(rec[k]) for k in ("read", "used", "not_drawn", "excluded", "rejected"))
        )
    console.print(a)
    if mixing:
        x = Table(title="mixing (n = int(p × count), split totals rounded)", title_justify="left")
        for col in ("split", "source", "task", "p", "count", "n", "drawn"):
            x.add_column(
                col,
                justify="left" if col in ("split", "source", "task") else "right",
                overflow="fold",
            )
        for e in manifest["mixing"]:
            x.add_row(
                e["split"],
                e["source"],
                e["task"],
                f"{e['p']:g}",
                str(e["count"]),
                str(e["n"]),
                str(e["n_rounded"]),
            )
        console.print(x)
    reasons = manifest["rejects"]["by_reason"]
    if reasons:
        console.print("rejected by reason: " + ", ".join(f"{k} {v}" for k, v in reasons.items()))
    p = Table(title="training split beside TiO's paper (spec §5)", title_justify="left")
    for col in ("source", "images", "records", "samples", "paper images", "paper samples"):
        p.add_column(col, justify="left" if col == "source" else "right", overflow="fold")
    for row in manifest["paper_table"]:
        paper = [row["paper_images"], row["paper_samples"]]
        p.add_row(
            row["source"],
            *(f"{row[k]:,}" for k in ("images", "records", "samples")),
            *("" if v is None else f"{v:,}" for v in paper),
        )
    console.print(p)
    ex = manifest["exclusion"]
    removed = ", ".join(
        f"{s} {e['records_by_id']} by id + {e['records_by_content']} by content"
        for s, e in ex["by_source"].items()
    )
    console.print(
        f"leakage control: {ex['image_ids_total']} evaluation image ids and "
        f"{ex['image_sha256_total']} hashes (splits {', '.join(ex['evaluation_splits'])}); "
        f"training records removed: {removed}"
    )
    print_unknown_images(ex)
    for split, info in manifest["splits"].items():
        if info["samples"] == 0:
            err_console.print(
                f"[bold yellow]warning:[/] split {split}: 0 samples, so no shard, shard list "
                "or wids index: "
                + (
                    f"its entries drew none with round_total_to {info['round_total_to']} "
                    "(tio-data summary shows the mixing)"
                    if info["planned"] == 0
                    else f"all {info['planned']} planned samples failed at write time "
                    "(rejects.jsonl, stage write)"
                ),
                highlight=False,
            )
        elif info["shortfall"]:
            err_console.print(
                f"[bold yellow]warning:[/] split {split}: {info['shortfall']} of "
                f"{info['planned']} planned samples failed at write time, so its "
                f"{info['samples']} samples are not a multiple of {info['round_total_to']} "
                "(see rejects.jsonl, stage write)",
                highlight=False,
            )


def print_unknown_images(exclusion: dict[str, Any]) -> None:
    """A warning per rejected evaluation record whose image is unknown (a build with
    ``unknown_evaluation_images: warn``): its image may be in the training split."""
    n = exclusion.get("rejected_evaluation_records_without_image", 0)
    if not n:
        return
    err_console.print(
        f"[bold yellow]warning:[/] {n} rejected evaluation record(s) do not say their image, "
        "so it cannot be kept out of training (manifest exclusion.unknown_evaluation_images; "
        "--strict-leakage stops the build instead):",
        highlight=False,
        markup=True,
    )
    for line in exclusion.get("unknown_evaluation_images", []):
        err_console.print(f"  {line}", highlight=False, markup=False)


def print_plan(report: PlanReport) -> None:
    """The tables of ``tio-data plan``: records, rejects and exclusions per source,
    the mixing, and what each output split would hold."""
    r = Table(title=f"records per source and split — recipe {report.recipe.name}")
    r.title_justify = "left"
    for col in ("source", "split", "read", "rejected", "excluded", "available"):
        r.add_column(
            col, justify="left" if col in ("source", "split") else "right", overflow="fold"
        )
    for source, info in report.sources.items():
        for split, n in info.splits.items():
            r.add_row(
                source, split, *(str(v) for v in (n.read, n.rejected, n.excluded, n.available))
            )
    console.print(r)

    a = Table(title="records per source (as the manifest will count them)", title_justify="left")
    for col in ("source", "files", "read", "used", "not drawn", "excluded", "rejected", "images"):
        a.add_column(col, justify="left" if col == "source" else "right", overflow="fold")
    for source, info in report.sources.items():
        a.add_row(
            source,
            *(
                str(v)
                for v in (
                    info.files,
                    info.read,
                    info.used,
                    info.not_drawn,
                    info.excluded_by_id + info.excluded_by_content,
                    info.rejected,
                    info.images,
                )
            ),
        )
    console.print(a)
    for source, info in report.sources.items():
        if info.rejected_by_reason:
            reasons = ", ".join(f"{k} {v}" for k, v in info.rejected_by_reason.items())
            console.print(f"rejected ({source}): {reasons}", highlight=False)
    ex = report.exclusion
    removed = ", ".join(
        f"{s} {e.records_by_id} by id + {e.records_by_content} by content"
        for s, e in ex.by_source.items()
    )
    console.print(
        f"leakage control: {ex.image_ids_total} evaluation image ids and "
        f"{ex.image_sha256_total} hashes (splits {', '.join(ex.evaluation_splits)}); "
        f"training records removed: {removed}",
        highlight=False,
    )

    samples = {(c.split, c.source, c.task): c.samples for c in report.samples}
    x = Table(title="mixing (n = int(p × count), split totals rounded)", title_justify="left")
    for col in ("split", "source", "task", "p", "count", "n", "drawn", "samples"):
        x.add_column(
            col,
            justify="left" if col in ("split", "source", "task") else "right",
            overflow="fold",
        )
    for e in report.mixing:
        x.add_row(
            e.split,
            e.source,
            e.task,
            f"{e.p:g}",
            str(e.count),
            str(e.n),
            str(e.n_rounded),
            str(samples.get((e.split, e.source, e.task), 0)),
        )
    console.print(x)

    s = Table(title="output splits", title_justify="left")
    for col in ("split", "samples", "shards", "images", "draw", "epochs"):
        s.add_column(col, justify="left" if col in ("split", "draw") else "right", overflow="fold")
    for split, info in report.splits.items():
        s.add_row(
            split,
            str(info.samples),
            str(info.shards),
            str(info.images),
            info.draw,
            str(info.epochs),
        )
    console.print(s)


@app.command("fiftyone")
def fiftyone_command(
    out: Annotated[Path, typer.Argument(help="A finished build folder.")],
    name: Annotated[
        str | None, typer.Option(help="FiftyOne dataset name (default: the recipe's name).")
    ] = None,
    media_dir: Annotated[
        Path | None,
        typer.Option(help="Where the images are extracted, once (default: OUT.fiftyone-media)."),
    ] = None,
    overwrite: Annotated[
        bool, typer.Option(help="Replace an existing FiftyOne dataset of that name.")
    ] = False,
    progress: Annotated[bool, typer.Option(help="Show progress bars.")] = True,
) -> None:
    """Load a build into a FiftyOne dataset: one sample per image, the target boxes as
    Detections labelled by task, the corpus samples' texts. Needs the fiftyone extra.

    Example: tio-data fiftyone demo/out --name ivg-demo --overwrite
    """
    from tio_data.tools.fiftyone_dataset import load_into_fiftyone

    s = _run(
        lambda: load_into_fiftyone(
            out, name=name, media_dir=media_dir, overwrite=overwrite, progress=progress
        )
    )
    console.print(
        f"FiftyOne dataset {s.name!r}{' (replaced)' if s.replaced else ''}: {s.images} images, "
        f"{s.corpus_samples} corpus samples, {s.detections} target boxes; media in "
        f"{s.media_dir} ({s.images_written} written, {s.images_reused} already there). "
        f'Open it: import fiftyone as fo; fo.load_dataset("{s.name}")',
        highlight=False,
    )


@app.command("inspect")
def inspect_build(
    out: Annotated[Path, typer.Argument(help="A finished build folder.")],
    html: Annotated[
        Path | None,
        typer.Option(
            help="The HTML report to write (default: OUT.report.html beside OUT; with "
            "--sheet, only written when given)."
        ),
    ] = None,
    per_task: Annotated[
        int, typer.Option(min=1, help="Samples shown per split and task: the first in shard order.")
    ] = 8,
    sheet: Annotated[
        Path | None, typer.Option(help="Write a contact sheet PNG of --task's samples.")
    ] = None,
    task: Annotated[str | None, typer.Option(help="With --sheet: the task to show.")] = None,
    split: Annotated[
        str | None,
        typer.Option(
            help="With --sheet: the split (default: train, else the first with the task)."
        ),
    ] = None,
    sources: Annotated[
        Path | None,
        typer.Option(
            help="The build's sources folder: the near-copy pairs are shown with their "
            "pictures (read from it; neither image need be in the build)."
        ),
    ] = None,
) -> None:
    """Write a self-contained HTML report of a build (one file, images inline, nothing
    external): per split and task the first samples with their target box drawn and their
    texts; samples per source/task, token lengths against TiO's 240/320 limits, box area
    and aspect, images per source; rejects by reason with examples; the accounting; the
    closest near-copies of evaluation images, side by side (with --sources).

    Example: tio-data inspect demo/out --html demo/report.html --per-task 8

    Example: tio-data inspect demo/out --sources demo/sources

    Example: tio-data inspect demo/out --sheet demo/grounding.png --task invig_grounding
    """
    from tio_data.tools.inspect_report import write_contact_sheet, write_report

    if sheet is None and (task is not None or split is not None):
        print_error("--task and --split are for --sheet")
        raise typer.Exit(2)
    if sheet is not None and task is None:
        print_error("--sheet needs --task (the task to show)")
        raise typer.Exit(2)
    if sheet is None or html is not None:
        r = _run(lambda: write_report(out, html, per_task=per_task, sources=sources))
        console.print(
            f"wrote {r.path} ({r.bytes / 1e6:.1f} MB; {r.shown} samples in {r.groups} "
            "split/task grids)",
            highlight=False,
        )
    if sheet is not None and task is not None:
        shown_task = task
        path, n = _run(
            lambda: write_contact_sheet(out, sheet, shown_task, split=split, per_task=per_task)
        )
        console.print(f"wrote {plain(path)} ({n} {task} samples)", highlight=False)


@app.command("export")
def export_command(
    out: Annotated[Path, typer.Argument(help="A finished build folder.")],
    box_format: Annotated[
        str,
        typer.Option(
            "--box-format",
            help="The box language: tio, qwen-vl, qwen2.5-vl, florence2, kosmos2, paligemma, "
            "shikra or ferret (README: Box languages).",
        ),
    ],
    dest: Annotated[Path, typer.Option("--out", help="The new build folder to write.")],
    overwrite: Annotated[
        bool, typer.Option(help="Replace an existing tio-data build or export in --out.")
    ] = False,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Write a build's boxes in another model's box language, as a new build folder: the
    same shards, keys and image bytes, every location-token span of the texts rewritten.

    Example: tio-data export demo/out --box-format qwen-vl --out demo/out-qwen-vl
    """
    from tio_data.tools.box_language import export_build

    m = _run(lambda: export_build(out, box_format, dest, overwrite=overwrite, progress=progress))
    b = m["boxes"]
    console.print(
        f"{m['samples']} samples in {len(m['shards'])} shards → {dest}: {b['boxes']} boxes in "
        f"{m['box_format']['name']} ({b['from_target_box']} from the exact target box, "
        f"{b['from_tokens']} decoded from TiO's tokens)",
        highlight=False,
    )


# ---------------------------------------------------------------- tio-data sources ...

CatalogOption = Annotated[
    Path | None,
    typer.Option(
        "--catalog",
        help="A catalog file (YAML, schemas/catalog.schema.json) merged onto the bundled one "
        "by id: mirrors, internal caches, moved hosts, pinned revisions.",
    ),
]


@sources_app.command("fetch")
def sources_fetch(
    recipe: RecipeOption,
    to: Annotated[Path, typer.Option(help="The sources folder to fill (a build's --sources).")],
    only: Annotated[
        list[str] | None, typer.Option(help="Only this recipe source (repeatable).")
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Print the plan (what, from where, bytes) only.")
    ] = False,
    workers: Annotated[int, typer.Option(min=1, help="Transfers at a time.")] = 4,
    hub_endpoint: Annotated[
        str | None,
        typer.Option(help="A hub mirror (default: huggingface_hub's, HF_ENDPOINT if set)."),
    ] = None,
    s3_endpoint: Annotated[
        str | None, typer.Option(help="An S3 endpoint serving the OpenImages bucket (a mirror).")
    ] = None,
    catalog: CatalogOption = None,
    keep_archives: Annotated[
        bool, typer.Option(help="Keep each archive beside what it extracted.")
    ] = False,
) -> None:
    """Fetch what a recipe needs into a sources folder, laid out as the adapters read it.

    HTTP files resume after a kill (Range), retry with backoff (429 Retry-After honoured),
    fall back to mirrors and are checked against the published size and sha256; archives
    are extracted safely; hub files come at a pinned commit; OpenImages images only those
    the records name, from the public bucket. Every file is recorded in
    DIR/sources.lock.json. Manual sources print what to do.

    Example: tio-data sources fetch --recipe full --to /data --dry-run
    Example: tio-data sources fetch --recipe ivg --to /data --only invig --workers 8
    """
    from tio_data.config.recipe import load_recipe
    from tio_data.sources.catalog import load_catalog
    from tio_data.sources.transfer.fetch import LineEvents, check_disk, human_bytes, run_plan
    from tio_data.sources.transfer.plan import make_plan

    def planned():  # type: ignore[no-untyped-def]
        return make_plan(
            load_recipe(recipe),
            to,
            load_catalog(catalog),
            only=only,
            hub_endpoint=hub_endpoint,
            s3_endpoint=s3_endpoint,
            keep_archives=keep_archives,
        )

    plan = _run(planned)
    _print_fetch_plan(plan)
    if dry_run:
        need, free = _run(lambda: check_disk(plan))
        console.print(
            f"dry run: {len(plan.todo)} item(s) to fetch, {human_bytes(plan.download_bytes)} "
            f"to transfer, {human_bytes(need)} of disk needed, {human_bytes(free)} free",
            highlight=False,
        )
        return
    bar = _FetchBar() if sys.stderr.isatty() else None
    events = bar or LineEvents(lambda t: console.print(plain(t), highlight=False))
    with bar or nullcontext():
        report = _run(
            lambda: run_plan(
                plan,
                workers=workers,
                events=events,
                hub_endpoint=hub_endpoint,
                keep_archives=keep_archives,
            )
        )
    fetched = sum(o.status == "fetched" for o in report.outcomes)
    present = sum(o.status == "present" for o in report.outcomes)
    console.print(
        f"{fetched} item(s) fetched, {present} already there; "
        f"{report.transferred:,} bytes transferred into {plain(to)}",
        highlight=False,
    )
    for o in report.outcomes:
        if o.status == "manual":
            console.print(f"by hand: {plain(o.item.dest)}: {plain(o.detail)}", highlight=False)
    if report.failed or report.lock_problem:  # one line, each reason; a rerun resumes
        failed = [f"{o.item.dest}: {o.detail}" for o in report.failed]
        failed += [report.lock_problem] if report.lock_problem else []
        print_error(
            f"{len(report.failed)} item(s) not fetched (rerun to resume): " + "; ".join(failed)
        )
        raise typer.Exit(2)
    console.print(f"next: tio-data sources check --recipe {plain(recipe)} --sources {plain(to)}")


def _print_fetch_plan(plan: Any) -> None:
    from tio_data.sources.transfer.fetch import human_bytes

    table = Table(title=f"fetch plan into {plain(plan.root)}", show_lines=False)
    for col in ("to", "for", "from", "bytes", "state"):
        table.add_column(col, overflow="fold")
    for item in plan.items:
        size = "?" if item.bytes is None else human_bytes(item.bytes)
        manual = hasattr(item, "instruction")
        state = "done" if item.done else ("by hand" if manual else "to fetch")
        table.add_row(
            plain(item.dest),
            plain(", ".join(item.sources)),
            plain(item.origin),
            size,
            state + (f" ({plain(item.note)})" if item.note and not item.done else ""),
        )
    console.print(table)
    if plan.not_in_catalog:
        console.print(
            "not in the catalog (nothing fetched): " + plain(", ".join(plan.not_in_catalog))
        )


class _FetchBar:
    """A rich progress bar per item, on stderr (a terminal)."""

    def __init__(self) -> None:
        from rich.progress import (
            BarColumn,
            DownloadColumn,
            Progress,
            TextColumn,
            TransferSpeedColumn,
        )

        self.bar = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            DownloadColumn(),
            TransferSpeedColumn(),
            console=err_console,
            transient=False,
        )
        self.tasks: dict[str, Any] = {}

    def __enter__(self) -> _FetchBar:
        self.bar.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.stop()

    def begin(self, item: Any) -> None:
        if not item.done:
            self.tasks[item.dest] = self.bar.add_task(plain(item.dest), total=item.bytes)

    def progress(self, item: Any, done: int, total: int | None, rate: float) -> None:
        task = self.tasks.get(item.dest)
        if task is not None:
            label = plain(item.dest)
            if hasattr(item, "image_specs"):  # counted in images, not bytes
                label += f": {done:,}/{total or '?'} images"
            self.bar.update(task, completed=done, total=total, description=label)

    def end(self, outcome: Any) -> None:
        task = self.tasks.get(outcome.item.dest)
        if task is not None:
            total = self.bar.tasks[task].total
            self.bar.update(task, completed=total or self.bar.tasks[task].completed)
        if outcome.status == "failed":
            self.bar.console.print(
                f"[red]failed[/] {plain(outcome.item.dest)}: {plain(outcome.detail)}"
            )


def _catalog(path: Path | None) -> Any:
    from tio_data.sources.catalog import load_catalog

    return _run(lambda: load_catalog(path))


@sources_app.command("list")
def sources_list(
    recipe: Annotated[
        Path | None,
        typer.Option(
            help="Recipe YAML or a bundled recipe's name; default: every source of the catalog.",
            callback=lambda v: None if v is None else _recipe_path(v),
        ),
    ] = None,
    catalog: CatalogOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the listing as JSON.")] = False,
) -> None:
    """What a recipe needs, per source: files, where each is published, sizes, the total
    download and the disk after extraction, licences, and which parts need a manual step.

    Example: tio-data sources list --recipe full
    """
    from tio_data.config.recipe import load_recipe
    from tio_data.sources.listing import human_bytes, list_sources

    cat = _catalog(catalog)
    loaded = None if recipe is None else _run(lambda: load_recipe(recipe))
    listing = list_sources(cat, loaded)
    if as_json:
        typer.echo(listing.model_dump_json(indent=2))
        return
    table = Table(title=f"sources of {listing.recipe or 'the catalog'}", show_lines=True)
    for column in ("source", "layout", "files (where they go: size, from)", "licence"):
        table.add_column(column)
    for src in listing.sources:
        lines = [
            f"{f.path}: {human_bytes(f.bytes or f.approx_bytes)}"
            f"{' (manual)' if f.manual else ''}, {f.origin}"
            for f in src.files
        ]
        if src.images:
            lines.append("images: " + ", ".join(src.images))
        table.add_row(
            plain(src.source),
            plain(src.layout or "?"),
            plain("\n".join(lines) or (src.notes or "")),
            plain(src.licence or "?"),
        )
    console.print(table)
    for image in listing.images:
        console.print(
            f"images {plain(image.id)} -> {plain(', '.join(image.provides))}: "
            f"{human_bytes(image.bytes or image.approx_bytes)}, {plain(image.origin)}",
            highlight=False,
        )
    console.print(
        f"download {human_bytes(listing.download_bytes)}, disk after extraction "
        f"{human_bytes(listing.disk_bytes)} (peak {human_bytes(listing.peak_disk_bytes)} "
        f"while extracting); size unknown: {plain(', '.join(listing.unknown_sizes) or 'none')}",
        highlight=False,
    )
    for step in listing.manual_steps:
        console.print(f"[yellow]manual:[/] {plain(step)}", highlight=False)


@sources_app.command("check")
def sources_check(
    recipe: RecipeOption,
    sources: SourcesOption,
    catalog: CatalogOption = None,
    as_json: Annotated[
        bool,
        typer.Option(
            "--json", help="Print the report as JSON (schemas/sources_check.schema.json)."
        ),
    ] = False,
    deep: Annotated[
        bool,
        typer.Option(
            help="Hash every file (against the catalog and sources.lock.json) and read every "
            "record, checking every referenced image exists (minutes on a full tree)."
        ),
    ] = False,
    strict: Annotated[
        bool,
        typer.Option(
            help="A file that differs from the published one (size, sha256) or from the lock "
            "is an error, not a warning."
        ),
    ] = False,
    write_lock: Annotated[
        bool,
        typer.Option(
            help="Record every file checked whole in SOURCES/sources.lock.json (hashing it), "
            "so that a later check sees any change."
        ),
    ] = False,
) -> None:
    """Whether a sources tree is complete and laid out as the recipe's adapters read it:
    per source the layout found, each file present and whole, sizes against the catalog,
    the lock, a sample of records and their images; every problem with its fix. Exit 0
    when a build can run, 1 with the list of what is missing or unreadable.

    Example: tio-data sources check --recipe full --sources /data --deep
    """
    from tio_data.config.recipe import load_recipe
    from tio_data.sources.check import check_sources

    cat = _catalog(catalog)
    loaded = _run(lambda: load_recipe(recipe))
    report = _run(
        lambda: check_sources(
            loaded,
            sources,
            cat,
            deep=deep,
            strict=strict,
            recipe_name=str(recipe),
            record_lock=write_lock,
        )
    )
    if as_json:
        typer.echo(report.model_dump_json(indent=2))
    else:
        print_sources_check(report)
    if not report.ok:
        raise typer.Exit(1)


_MARK = {"error": "[red]✗[/]", "warning": "[yellow]![/]", "info": "[blue]·[/]"}


def _print_finding(f: Any, indent: str) -> None:
    where = f"{plain(f.path)}: " if f.path and not f.problem.startswith(f"found {f.path}") else ""
    console.print(f"{indent}{_MARK[f.level]} {where}{plain(f.problem)}", highlight=False)
    if f.fix:
        console.print(f"{indent}    fix: {plain(f.fix)}", highlight=False)


def print_sources_check(report: Any) -> None:
    for src in report.sources:
        mark = "[green]✓[/]" if src.ok else "[red]✗[/]"
        sample = (
            f"images {src.images_found}/{src.images_sampled} of "
            f"{'all' if report.deep else 'a sample of'} {src.records_sampled} records"
        )
        layout = ", ".join(src.layouts) or "none found"
        console.print(
            f"{mark} {plain(src.source)} ({plain(src.folder)}): layout {plain(layout)}, "
            f"{len(src.files)} files, {sample}",
            highlight=False,
        )
        for f in src.findings:
            _print_finding(f, "    ")
    for f in report.findings:
        _print_finding(f, "")
    verdict = "[green]a build can run[/]" if report.ok else "[bold red]a build cannot run[/]"
    console.print(
        f"{verdict}: {report.errors} error(s), {report.warnings} warning(s) in "
        f"{plain(report.sources_root)}",
        highlight=False,
    )


if __name__ == "__main__":  # pragma: no cover
    app()
