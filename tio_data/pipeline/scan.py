"""Stage 1 of 5 (scan, images, plan, write, finalize), scan: one task per input file (or
part of one). Stream the file through its adapter and write the normalized records
(Arrow IPC, memory-mappable for random access by the later stages), the rejects and the
counters.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc

from tio_data.adapters.base import Adapter, ReadContext
from tio_data.config.recipe import LimitsSpec
from tio_data.core.images import ImageProber
from tio_data.core.schema import RECORD_TYPES, Record, Reject, record_from_json
from tio_data.errors import InputDriftError, UnknownEvaluationImageError
from tio_data.io.files import tmp_path
from tio_data.io.readers import Retraction
from tio_data.io.safe_io import open_regular
from tio_data.outputs.names import STATS_SUFFIX
from tio_data.pipeline.context import BuildContext, ScanTask, check_input_size, shown_path
from tio_data.pipeline.render import expansions, unrenderable
from tio_data.pipeline.stages import (
    SCAN_INDEX_SCHEMA,
    SCAN_RECORDS_SCHEMA,
    ScanStats,
    SideFileStats,
    read_arrow,
    read_stage,
    write_arrow,
    write_stage,
)
from tio_data.pipeline.workdir import is_done, mark_done, task_rejects
from tio_data.prompts import RenderError, TaskRenderer, get_task

_BATCH = 512
_EXAMPLES = 3
MAX_UNKNOWN_SHOWN = 20  # rejected evaluation records without an image, listed per task


def scan_index_path(base: Path) -> Path:
    """The scan task's index table (SCAN_INDEX_SCHEMA), row for row with its records."""
    return base.with_name(base.name + ".index.arrow")


def scan_paths(base: Path) -> tuple[Path, Path, Path]:
    """(records .arrow, rejects .jsonl, stats .json) of a scan task."""
    return (
        base.with_name(base.name + ".arrow"),
        task_rejects(base),
        base.with_name(base.name + STATS_SUFFIX),
    )


class ScannedRecords:
    """Random access to scanned records by (source, file index, row): each scan file is
    memory-mapped once per reader, so only the rows asked for are touched."""

    def __init__(self, ctx: BuildContext) -> None:
        self._ctx = ctx
        self._columns: dict[tuple[str, int], pa.ChunkedArray] = {}

    def get(self, source: str, file_index: int, row: int) -> Record:
        key = (source, file_index)
        col = self._columns.get(key)
        if col is None:
            path, _, _ = scan_paths(self._ctx.workdir.scan_base(source, file_index))
            col = pa.ipc.open_file(pa.memory_map(str(path))).read_all().column("record")
            self._columns[key] = col
        return record_from_json(col[row].as_py())


# The split of a reject from a file of every split that could not be read (a RefCOCO refs
# pickle): it counts as an evaluation split for leakage.
UNKNOWN_SPLIT = "unknown"


@dataclass
class _ScanTally:
    """What a scan task counts besides its records."""

    rejected: Counter[str]
    eval_images: set[tuple[str, str | None, str | None]]  # (split, image id, sha256)
    eval_without_image: Counter[str]  # per split: rejected records whose image is unknown
    invalid_examples: list[str]
    unknown_images: list[str]  # the first of those, each "file position (record): reason"

    def add(self, reject: Reject, ctx: ReadContext) -> None:
        self.rejected[reject.reason] += 1
        # a split of None is unknown (a file of every split that cannot be read): it may
        # be an evaluation record
        if reject.split is None or ctx.is_evaluation(reject.split):
            if reject.image_id is None and reject.image_sha256 is None:
                self.eval_without_image[reject.split or UNKNOWN_SPLIT] += 1
                if len(self.unknown_images) < MAX_UNKNOWN_SHOWN:
                    self.unknown_images.append(unknown_image_entry(reject))
            else:
                split = reject.split or UNKNOWN_SPLIT
                self.eval_images.add((split, reject.image_id, reject.image_sha256))
        if reject.reason == "record_invalid" and len(self.invalid_examples) < _EXAMPLES:
            where = f"line {reject.line}" if reject.line is not None else f"row {reject.row}"
            self.invalid_examples.append(f"{where}: {reject.detail}")


def unknown_image_entry(reject: Reject) -> str:
    """One line naming a rejected evaluation record whose image is unknown: its file, its
    position, its record id when it has one, its split and its reason."""
    where = [
        f"{name} {value}"
        for name, value in (("line", reject.line), ("row", reject.row), ("item", reject.item))
        if value is not None
    ]
    record = f" (record {reject.record_id})" if reject.record_id is not None else ""
    position = f" {', '.join(where)}" if where else ""
    split = reject.split or "unknown (the file holds every split)"
    return f"{reject.file}{position}{record}, split {split}: {reject.reason}"


def _check_unknown_images(tally: _ScanTally, policy: str) -> None:
    """Stop the build at the first rejected evaluation record whose image is unknown,
    unless the recipe says ``unknown_evaluation_images: warn``: its image, which may be
    in another source's training records, cannot be kept out of training."""
    if policy != "error" or not tally.unknown_images:
        return
    total = sum(tally.eval_without_image.values())
    more = f" (and {total - 1} more in this file)" if total > 1 else ""
    raise UnknownEvaluationImageError(
        f"{tally.unknown_images[0]}: a rejected evaluation record whose image cannot be "
        f"known{more}, so it cannot be kept out of training; fix the record, or build with "
        "--allow-unknown-evaluation-images (recipe: unknown_evaluation_images: warn) to "
        "build on with a warning"
    )


@dataclass(frozen=True)
class _SplitTask:
    """A task the recipe renders a source's records of one split with."""

    task: TaskRenderer
    style: int | None  # fixed by the recipe, else drawn
    expand: bool  # the split's draw mode is expand: the plan needs every draw


def _tasks_by_split(ctx: BuildContext, source: str) -> dict[str, list[_SplitTask]]:
    """For each split, the tasks the recipe renders this source's records with."""
    out: dict[str, list[_SplitTask]] = {}
    for split, spec in ctx.recipe.splits.items():
        for entry in spec.tasks:
            if entry.source == source:
                task = _SplitTask(get_task(entry.task), entry.style, spec.draw == "expand")
                out.setdefault(split, []).append(task)
    return out


def _file_facts(
    path: Path, shown: str, limits: LimitsSpec, *, hash_it: bool
) -> tuple[int, str | None]:
    """(bytes, sha256) of an input file; sha256 is None for what is not a regular file
    (a FIFO is never opened for reading, so it cannot hang the scan), or when another
    scan task of the same file hashes it (``hash_it`` False: finalize copies its hash).
    The size limit comes first: a file over ``limits.max_input_bytes`` (also one that grew
    past it since the build started) is an :class:`InputTooLargeError`, never hashed in
    full."""
    check_input_size(path, shown, limits)
    try:
        with open_regular(path) as fh:
            size = os.fstat(fh.fileno()).st_size
            if not hash_it:
                return size, None
            h = hashlib.sha256()
            read = 0
            while chunk := fh.read(1 << 20):
                read += len(chunk)
                if read > limits.max_input_bytes:  # it grows while it is read
                    check_input_size(path, shown, limits)
                    break
                h.update(chunk)
            return size, h.hexdigest()
    except OSError:
        return 0, None


def _side_file_stats(
    ctx: BuildContext, adapter: Adapter, index: int
) -> list[SideFileStats]:
    """The side files of scan task ``index``, each hashed by the first task of its source
    that lists it (finalize copies that hash to the others)."""
    task = ctx.scan_tasks[index]
    earlier: set[Path] = set()
    for t in ctx.scan_tasks[:index]:
        if t.source == task.source:
            earlier.update(adapter.side_files(t.file))
    out = []
    for path in adapter.side_files(task.file):
        shown = shown_path(ctx.sources_root, path)
        size, sha256 = _file_facts(path, shown, ctx.recipe.limits, hash_it=path not in earlier)
        out.append(SideFileStats(file=shown, bytes=size, sha256=sha256))
    return out


def first_task_of_its_file(ctx: BuildContext, index: int) -> int:
    """The first scan task reading the same file as task ``index`` (a big file is several
    tasks: OpenImages buckets, RefCOCO splits): only that one hashes the file."""
    path = ctx.scan_tasks[index].file.path
    return next(i for i, t in enumerate(ctx.scan_tasks) if t.file.path == path)


def _retracted(lines: pa.Array, retractions: Iterable[Retraction]) -> pa.Array:
    mask = pa.array([False] * len(lines))
    for r in retractions:
        inside = pc.and_(pc.greater_equal(lines, r.first_line), pc.less_equal(lines, r.last_line))
        mask = pc.or_(mask, pc.fill_null(inside, False))
    return mask


def _apply_retractions(
    index_tmp: Path,
    records_tmp: Path,
    retractions: list[Retraction],
    tally: _ScanTally,
    rctx: ReadContext,
    rejects_out,
) -> int:
    """Remove the records of failed gzip members from the scan tables, as rejects; returns
    how many records remain."""
    index, table = read_arrow(index_tmp), read_arrow(records_tmp)
    mask = _retracted(index.column("line").combine_chunks(), retractions)
    for record in table.filter(mask).column("record").to_pylist():
        game = record_from_json(record)
        r = next(
            r for r in retractions if r.first_line <= (game.provenance.line or 0) <= r.last_line
        )
        reject = Reject.of_record(game, r.reason, r.detail)
        tally.add(reject, rctx)
        rejects_out.write(reject.model_dump_json() + "\n")
    keep = pc.invert(mask)
    kept_index, kept = index.filter(keep), table.filter(keep)
    write_arrow(index_tmp, kept_index)
    write_arrow(records_tmp, kept)
    return kept.num_rows


def run_scan_task(ctx: BuildContext, index: int) -> int:
    """Scan one input file; returns the number of records read (for progress): stream it
    through its adapter into the index and record tables and the rejects, apply the
    adapter's retractions, check drift and unknown evaluation images, then publish.

    Besides the adapter's checks it rejects what the plan could not count on (a record a
    task of its split cannot render, ``dialog_too_short``; the records of a gzip member that
    failed its check, ``file_unreadable``) and keeps the ids and hashes of rejected
    evaluation records, whose images are still evaluation images. A file where most records
    are ``record_invalid`` stops the build: an adapter bug or a schema drift, not bad data.
    """
    task = ctx.scan_tasks[index]
    base = ctx.workdir.scan_base(task.source, task.index)
    records_path, rejects_path, stats_path = scan_paths(base)
    if is_done(base):
        return read_stage(stats_path, ScanStats).read
    base.parent.mkdir(parents=True, exist_ok=True)
    recipe = ctx.recipe
    adapter = ctx.adapter(task.source)
    rctx = _read_context(ctx)
    tally = _ScanTally(Counter(), set(), Counter(), [], [])
    index_path = scan_index_path(base)
    tmp_records, tmp_rejects = tmp_path(records_path), tmp_path(rejects_path)
    tmp_index = tmp_path(index_path)
    n_records, retractions = _stream(
        ctx, adapter, task, rctx, tally, (tmp_index, tmp_records, tmp_rejects)
    )
    if retractions:
        with open(tmp_rejects, "a", encoding="utf-8") as rejects_out:
            n_records = _apply_retractions(
                tmp_index, tmp_records, retractions, tally, rctx, rejects_out
            )
    read = n_records + sum(tally.rejected.values())
    _check_drift(task.file.rel, read, tally, recipe.limits)
    _check_unknown_images(tally, recipe.unknown_evaluation_images)
    os.replace(tmp_index, index_path)
    os.replace(tmp_records, records_path)
    os.replace(tmp_rejects, rejects_path)
    size, sha256 = _file_facts(
        task.file.path,
        task.file.rel,
        recipe.limits,
        hash_it=first_task_of_its_file(ctx, index) == index,
    )
    stats = ScanStats(
        source=task.source,
        file=task.file.rel,
        layout=task.file.layout,
        split=task.file.split,
        bytes=size,
        sha256=sha256,
        read=read,
        records=n_records,
        rejected=dict(sorted(tally.rejected.items())),
        counters=dict(sorted(rctx.counters.items())),
        rejected_evaluation_images=sorted(tally.eval_images, key=lambda t: [x or "" for x in t]),
        rejected_evaluation_without_image=dict(sorted(tally.eval_without_image.items())),
        unknown_evaluation_images=tally.unknown_images,
        side_files=_side_file_stats(ctx, adapter, index),
    )
    write_stage(stats_path, stats)
    mark_done(base)
    return read


def _read_context(ctx: BuildContext) -> ReadContext:
    recipe = ctx.recipe
    return ReadContext(
        sources_root=ctx.sources_root,
        images_dir=ctx.workdir.images,
        train_split=recipe.train_split,
        grounding_parity=recipe.grounding_parity,
        exif_orientation=recipe.images.exif_orientation,
        limits=recipe.limits,
        # Headers only: the image stage decodes each distinct image once, for all the
        # records (of every source) that show it.
        prober=ImageProber(
            max_bytes=recipe.limits.max_image_bytes,
            max_pixels=recipe.limits.max_image_pixels,
            decode=False,
        ),
    )


def _stream(
    ctx: BuildContext,
    adapter: Adapter,
    task: ScanTask,
    rctx: ReadContext,
    tally: _ScanTally,
    tmp: tuple[Path, Path, Path],
) -> tuple[int, list[Retraction]]:
    """The adapter's items into the (temporary) index, records and rejects files, in
    batches; returns the records written and the retractions to apply."""
    tmp_index, tmp_records, tmp_rejects = tmp
    tasks = _tasks_by_split(ctx, task.source)
    retractions: list[Retraction] = []
    n_records = 0
    columns: dict[str, list] = {
        name: [] for name in (*SCAN_INDEX_SCHEMA.names, *SCAN_RECORDS_SCHEMA.names)
    }
    with (
        pa.OSFile(os.fspath(tmp_index), "wb") as index_sink,
        pa.ipc.new_file(index_sink, SCAN_INDEX_SCHEMA) as index_writer,
        pa.OSFile(os.fspath(tmp_records), "wb") as sink,
        pa.ipc.new_file(sink, SCAN_RECORDS_SCHEMA) as writer,
        open(tmp_rejects, "w", encoding="utf-8") as rejects_out,
    ):

        def flush() -> None:
            if columns["uid"]:
                for w, schema in ((index_writer, SCAN_INDEX_SCHEMA), (writer, SCAN_RECORDS_SCHEMA)):
                    batch = {name: columns[name] for name in schema.names}
                    w.write_batch(pa.record_batch(batch, schema=schema))
                for values in columns.values():
                    values.clear()

        for item in adapter.read(task.file, rctx):
            if isinstance(item, Retraction):
                retractions.append(item)
                continue
            if isinstance(item, RECORD_TYPES):
                item = _check_renderable(item, tasks.get(item.split, []))
            if isinstance(item, Reject):
                tally.add(item, rctx)
                rejects_out.write(item.model_dump_json() + "\n")
                continue
            _add_row(columns, *item)
            n_records += 1
            if len(columns["uid"]) >= _BATCH:
                flush()
        flush()
    return n_records, retractions


def _add_row(columns: dict[str, list], game: Record, ranges: str) -> None:
    """One record's row of the index and records tables."""
    ref = game.image
    columns["uid"].append(game.uid)
    columns["split"].append(game.split)
    columns["image_id"].append(ref.global_id)
    columns["image_sha256"].append(ref.sha256)
    columns["line"].append(game.provenance.line)
    columns["image_path"].append(ref.path)
    columns["image_embedded"].append(ref.embedded_sha256)
    columns["image_format"].append(ref.format)
    columns["image_mode"].append(ref.mode)
    columns["image_orientation"].append(ref.orientation)
    columns["image_width"].append(ref.width)
    columns["image_height"].append(ref.height)
    columns["expansions"].append(ranges)
    columns["record"].append(game.model_dump_json())


def _check_renderable(record: Record, tasks: list[_SplitTask]) -> tuple[Record, str] | Reject:
    """The record with the draws of its expand tasks, or a ``dialog_too_short`` reject
    when a task the recipe gives its split cannot render it (the plan counts on every
    drawn record giving its samples; a failure at write time would break the total)."""
    for t in tasks:
        why = unrenderable(record, t.task, t.style)
        if why is not None:
            return Reject.of_record(record, "dialog_too_short", why)
    try:  # a task may refuse to enumerate a record too large for it
        draws = {
            f"{record.split}/{t.task.name}": expansions(record, t.task, t.style)
            for t in tasks
            if t.expand
        }
    except RenderError as err:
        return Reject.of_record(record, err.code, str(err))
    return record, json.dumps(draws, sort_keys=True, separators=(",", ":"))


def _check_drift(file: str, read: int, tally: _ScanTally, limits) -> None:
    invalid = tally.rejected.get("record_invalid", 0)
    if invalid >= limits.min_invalid_records and invalid > limits.max_invalid_share * read:
        examples = "; ".join(tally.invalid_examples)
        raise InputDriftError(
            f"{file}: {invalid} of {read} records are record_invalid (more than "
            f"{limits.max_invalid_share:.0%}): the file does not have the layout its adapter "
            f"reads, or the adapter has a bug. First: {examples} (limits.max_invalid_share "
            "raises the threshold)"
        )
