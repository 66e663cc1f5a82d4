"""The pools the plan draws from: the scanned records of every source, which are
duplicates, which are excluded (their image is an evaluation image), per output split and
source. Computed once per build (:func:`analyse`): the image stage lists its work (the
pools' images) from it, and the plan draws from the same pools."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from tio_data.config.recipe import RecipeError
from tio_data.core.schema import Reject
from tio_data.pipeline.context import BuildContext, evaluation_split_names
from tio_data.pipeline.scan import (
    MAX_UNKNOWN_SHOWN,
    UNKNOWN_SPLIT,
    ScannedRecords,
    scan_index_path,
    scan_paths,
)
from tio_data.pipeline.stages import SCAN_INDEX_SCHEMA, ScanStats, read_stage

_SCANNED = ("uid", "split", "image_id", "image_sha256")


def load_scanned(ctx: BuildContext, source: str, columns: tuple[str, ...] = _SCANNED) -> pa.Table:
    """``columns`` of the scan index (SCAN_INDEX_SCHEMA), plus file_index and row, of every record
    a source's scan produced."""
    tables = []
    for task in ctx.scan_tasks:
        if task.source != source:
            continue
        index = scan_index_path(ctx.workdir.scan_base(source, task.index))
        with pa.memory_map(str(index)) as mm:
            t = pa.ipc.open_file(mm).read_all().select(list(columns))
        n = t.num_rows
        t = t.append_column("file_index", pa.array(np.full(n, task.index, dtype=np.int32)))
        t = t.append_column("row", pa.array(np.arange(n, dtype=np.int64)))
        tables.append(t)
    if not tables:
        schema = pa.schema(
            [SCAN_INDEX_SCHEMA.field(name) for name in columns]
            + [("file_index", pa.int32()), ("row", pa.int64())]
        )
        return schema.empty_table()
    return pa.concat_tables(tables).combine_chunks()


def _duplicate_mask(uids: pa.ChunkedArray | pa.Array) -> np.ndarray:
    """True for every occurrence of a uid after its first (in table order)."""
    n = len(uids)
    mask = np.zeros(n, dtype=bool)
    if n < 2:
        return mask
    order = np.asarray(
        pc.sort_indices(
            pa.table({"u": uids, "i": np.arange(n)}),
            sort_keys=[("u", "ascending"), ("i", "ascending")],
        )
    )
    sorted_uids = pc.take(uids, pa.array(order))
    same = np.asarray(pc.equal(sorted_uids[1:], sorted_uids[:-1]).to_numpy(zero_copy_only=False))
    mask[order[1:][same]] = True
    return mask


def as_bool(array: pa.Array | pa.ChunkedArray) -> np.ndarray:
    return np.asarray(array.to_numpy(zero_copy_only=False), dtype=bool)


@dataclass(frozen=True)
class EvaluationImages:
    """What the training split must not contain: global ids and sha256s of image bytes."""

    ids: frozenset[str]
    sha256: frozenset[str]
    from_splits: int  # ids taken from evaluation records (accepted or rejected)
    from_rejected: int  # of those, ids known only from rejected records
    without_image: int  # rejected evaluation records that did not say their image
    unknown: tuple[str, ...] = ()  # the first of those, one line each (scan.unknown_image_entry)


def _evaluation_images(
    ctx: BuildContext, scanned: dict[str, pa.Table], eval_splits: list[str]
) -> EvaluationImages:
    ids: set[str] = set()
    hashes: set[str] = set()
    names = pa.array(eval_splits, pa.string())
    for t in scanned.values():
        mask = pc.is_in(t.column("split"), names)
        ids.update(pc.unique(t.column("image_id").filter(mask)).to_pylist())
        hashes.update(pc.unique(t.column("image_sha256").filter(mask)).to_pylist())
    accepted = set(ids)
    evaluation = {*eval_splits, UNKNOWN_SPLIT}  # a reject's split it could not tell counts
    without = 0
    unknown: list[str] = []
    for task in ctx.scan_tasks:
        _, _, stats_path = scan_paths(ctx.workdir.scan_base(task.source, task.index))
        st = read_stage(stats_path, ScanStats)
        for split, image_id, sha256 in st.rejected_evaluation_images:
            if split in evaluation:
                if image_id is not None:
                    ids.add(image_id)
                if sha256 is not None:
                    hashes.add(sha256)
        without += sum(
            n for split, n in st.rejected_evaluation_without_image.items() if split in evaluation
        )
        if any(split in evaluation for split in st.rejected_evaluation_without_image):
            unknown.extend(st.unknown_evaluation_images)
    from_splits = len(ids)
    ids.update(ctx.user_exclude_ids)
    return EvaluationImages(
        ids=frozenset(ids),
        sha256=frozenset(h for h in hashes if h),
        from_splits=from_splits,
        from_rejected=from_splits - len(accepted),
        without_image=without,
        unknown=tuple(unknown[:MAX_UNKNOWN_SHOWN]),
    )


def _check_record_splits(ctx: BuildContext, scanned: dict[str, pa.Table]) -> None:
    """Splits named per record (not per file) must obey the same rule as file splits."""
    listed = ctx.recipe.evaluation_splits
    if listed is None:
        return
    allowed = {ctx.recipe.train_split, *listed}
    for source, t in sorted(scanned.items()):
        for name in sorted(set(pc.unique(t.column("split")).to_pylist()) - allowed):
            raise RecipeError(
                f"source {source!r} has records of split {name!r}, which is neither "
                "train_split nor in evaluation_splits, so their images would not be kept out "
                "of training"
            )


def _duplicates(ctx: BuildContext, scanned: dict[str, pa.Table]) -> tuple[dict, list[Reject]]:
    """Per source, the mask of valid (first-seen) records, and a reject per duplicate."""
    rejects: list[Reject] = []
    valid: dict[str, np.ndarray] = {}
    records = ScannedRecords(ctx)
    for s, t in scanned.items():
        dup = _duplicate_mask(t.column("uid"))
        valid[s] = ~dup
        for i in np.flatnonzero(dup):
            game = records.get(s, int(t["file_index"][i].as_py()), int(t["row"][i].as_py()))
            rejects.append(
                Reject.of_record(
                    game, "duplicate_record", f"record uid {game.uid} was already read"
                )
            )
    return valid, rejects


@dataclass
class Analysis:
    """What the plan knows before it draws: the scanned records of every source, which
    are duplicates, which are excluded (their image is an evaluation image), and per
    output split and source the pool of records it may draw from. Computed once per
    build: the image stage lists its work (the pools' images) from it, and the plan draws
    from the same pools."""

    sources: list[str]
    scanned: dict[str, pa.Table]
    eval_splits: list[str]
    valid: dict[str, np.ndarray]  # first occurrence of its uid
    dup_rejects: list[Reject]
    evaluation: EvaluationImages
    excluded: dict[str, np.ndarray]
    exclusion_by_source: dict[str, dict[str, int]]

    def pool(self, split: str, source: str) -> np.ndarray:
        """Rows of ``source``'s records that ``split`` may draw: of that split, first seen,
        not excluded."""
        in_split = as_bool(pc.equal(self.scanned[source].column("split"), split))
        return np.flatnonzero(in_split & self.valid[source] & ~self.excluded[source])


def analyse(ctx: BuildContext) -> Analysis:
    recipe = ctx.recipe
    sources = sorted(recipe.sources)
    scanned = {s: load_scanned(ctx, s) for s in sources}
    _check_record_splits(ctx, scanned)
    found = {sp for t in scanned.values() for sp in pc.unique(t.column("split")).to_pylist()}
    found |= {task.file.split for task in ctx.scan_tasks}
    eval_splits = evaluation_split_names(recipe, found)

    valid, dup_rejects = _duplicates(ctx, scanned)
    evaluation = _evaluation_images(ctx, scanned, eval_splits)
    eval_ids = pa.array(sorted(evaluation.ids), pa.string())
    eval_hashes = pa.array(sorted(evaluation.sha256), pa.string())

    excluded: dict[str, np.ndarray] = {}
    exclusion_by_source: dict[str, dict[str, int]] = {}
    for s in sources:
        t = scanned[s]
        in_train = as_bool(pc.equal(t.column("split"), recipe.train_split)) & valid[s]
        by_id = as_bool(pc.is_in(t.column("image_id"), eval_ids)) & in_train
        same_bytes = as_bool(pc.is_in(t.column("image_sha256"), eval_hashes))
        by_content = same_bytes & in_train & ~by_id
        excluded[s] = by_id | by_content
        exclusion_by_source[s] = {
            "records_by_id": int(by_id.sum()),
            "records_by_content": int(by_content.sum()),
            "images_by_id": len(set(t.column("image_id").filter(pa.array(by_id)).to_pylist())),
            "images_by_content": len(
                set(t.column("image_sha256").filter(pa.array(by_content)).to_pylist())
            ),
        }
    return Analysis(
        sources=sources,
        scanned=scanned,
        eval_splits=eval_splits,
        valid=valid,
        dup_rejects=dup_rejects,
        evaluation=evaluation,
        excluded=excluded,
        exclusion_by_source=exclusion_by_source,
    )


def pool_rows(ctx: BuildContext, a: Analysis) -> dict[tuple[str, str], np.ndarray]:
    """(output split, source) -> the pool's scan rows, for every entry of the recipe."""
    return {
        (split, e.source): a.pool(split, e.source)
        for split, spec in sorted(ctx.recipe.splits.items())
        for e in spec.tasks
    }
