"""Near-copies of evaluation images among the training records, before the draw.

The image stage gave every distinct image its 64-bit perceptual hash (training pools, and
the evaluation images: ``hash_only`` when no split draws them), and each evaluation image
its crops' hashes too. Here the distinct training images are compared with the distinct
evaluation images (the nearest of an image's hashes) by Hamming distance through
:class:`tio_data.core.perceptual_hash.HammingIndex` (multi-index hashing, never all pairs).
A training record whose image is within ``leakage.max_distance`` of an evaluation image is
a near-copy: with ``near_duplicates: exclude`` it leaves the training pools before
``n = int(p * count)`` is taken (like a refused image: TiO's totals hold), counted per
source; with ``report`` it stays and is only listed. Everything is sorted by sha256, so the
result does not depend on the number of workers.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from tio_data.core.perceptual_hash import CROP_MARGIN, HammingIndex
from tio_data.io.files import atomic_write_text
from tio_data.outputs.manifest import NearDuplicates, NearImage, NearPair
from tio_data.pipeline.context import BuildContext
from tio_data.pipeline.image_stage import evaluation_rows
from tio_data.pipeline.pools import Analysis, as_bool, load_scanned
from tio_data.pipeline.stages import read_arrow

TOP_PAIRS = 50  # pairs the manifest lists; the work folder has them all


@dataclass(frozen=True)
class NearCopies:
    """What the check found: per source, the training rows whose image is a near-copy
    (excluded from the pools in ``exclude`` mode), and the manifest's block."""

    rows: dict[str, np.ndarray]  # bool mask over the source's scan rows
    summary: NearDuplicates | None
    exclude: bool

    def excluded(self, source: str) -> np.ndarray | None:
        return self.rows.get(source) if self.exclude else None


@dataclass(frozen=True)
class _Hashed:
    """The image stage's perceptual hashes as arrays, one row per image hashed: its sha256
    (sorted), its own hash, and for an evaluation image its crops' hashes (flat, with the
    row each belongs to). Arrays, not a dict of lists: at TiO's size a dict held 120 MiB."""

    sha256: pa.Array  # string, sorted
    phash: np.ndarray  # uint64, the image's own hash
    crops: np.ndarray  # uint64, every crop hash of every row that has crops
    crop_owner: np.ndarray  # int64, the row of each crop hash

    def rows_of(self, shas: pa.Array) -> np.ndarray:
        """The row of each sha256, -1 for an image not hashed."""
        found = pc.index_in(shas, value_set=self.sha256)
        return np.asarray(pc.fill_null(found, -1).to_numpy(zero_copy_only=False), np.int64)


def _hashes(ctx: BuildContext) -> _Hashed | None:
    """Every image hashed (decoded by the image stage), sorted by sha256; None without an
    image stage."""
    path = ctx.workdir.image_index
    if not path.exists():
        return None
    t = read_arrow(path).select(["source_sha256", "ok", "phash", "phash_crops"])
    t = t.filter(pc.and_(t.column("ok"), pc.is_valid(t.column("phash"))))
    t = t.sort_by("source_sha256")
    crops = t.column("phash_crops").combine_chunks()
    lengths = pc.fill_null(pc.list_value_length(crops), 0).to_numpy(zero_copy_only=False)
    return _Hashed(
        sha256=t.column("source_sha256").combine_chunks(),
        phash=np.asarray(t.column("phash").to_numpy(), np.uint64),
        crops=np.asarray(pc.list_flatten(crops).to_numpy(zero_copy_only=False), np.uint64),
        crop_owner=np.repeat(np.arange(t.num_rows, dtype=np.int64), lengths),
    )


@dataclass(frozen=True)
class _Pairs:
    """Near pairs as arrays, sorted by (distance, training sha256, evaluation sha256)."""

    distance: np.ndarray  # int64
    train: np.ndarray  # int64, rows of the training images' table
    evaluation: np.ndarray  # int64, rows of the evaluation images' table

    def __len__(self) -> int:
        return len(self.distance)


def _matches(index_hashes: np.ndarray, queries: np.ndarray, distance: int) -> np.ndarray:
    """(query, indexed, distance) rows of every pair within ``distance``."""
    if distance < 0 or not len(index_hashes) or not len(queries):
        return np.empty((0, 3), np.int64)
    return HammingIndex(index_hashes, distance).pairs(queries)


def _nearest_pairs(
    hashed: _Hashed, train_rows: np.ndarray, eval_rows: np.ndarray, distance: int
) -> _Pairs:
    """Every (training image, evaluation image) pair within ``distance`` of the evaluation
    image's own hash or within ``distance - CROP_MARGIN`` of one of its crops' (the nearest
    giving the distance). ``train_rows``/``eval_rows``: rows of ``hashed``, each in sha256
    order, so sorting by positions is sorting by sha256.

    Two indexes, not one: the crops are compared within a smaller distance, whose index
    has more bands of more bits each, so far fewer candidates (TiO's size, demo tree: 35 s
    for one index of both, 5 s for two)."""
    queries = hashed.phash[train_rows]
    own = _matches(hashed.phash[eval_rows], queries, distance)
    # the crops of the evaluation images, each with its evaluation image's position
    position = np.full(len(hashed.phash), -1, np.int64)
    position[eval_rows] = np.arange(len(eval_rows))
    crop_eval = position[hashed.crop_owner]
    keep = crop_eval >= 0
    crop = _matches(hashed.crops[keep], queries, distance - CROP_MARGIN)
    crop[:, 1] = crop_eval[keep][crop[:, 1]]
    found = np.concatenate([own, crop])
    # per (training, evaluation) image the smallest distance: sorted, the first of each run
    found = found[np.lexsort((found[:, 2], found[:, 1], found[:, 0]))]
    first = np.ones(len(found), bool)
    first[1:] = np.any(found[1:, :2] != found[:-1, :2], axis=1)
    found = found[first]
    found = found[np.lexsort((found[:, 1], found[:, 0], found[:, 2]))]
    return _Pairs(distance=found[:, 2], train=found[:, 0], evaluation=found[:, 1])


@dataclass(frozen=True)
class _Images:
    """Distinct hashed images of some scan rows, as rows of :class:`_Hashed` (sorted, so in
    sha256 order), each with the first record showing it (sources by name, then scan
    order); and how many distinct images of those rows were not hashed."""

    hashed_row: np.ndarray  # int64, ascending
    source: np.ndarray  # int64, position in the analysis's sorted sources
    row: np.ndarray  # int64, scan row within that source
    not_hashed: int

    def __len__(self) -> int:
        return len(self.hashed_row)


def _first_rows(a: Analysis, rows: dict[str, np.ndarray], hashed: _Hashed) -> _Images:
    """The distinct images of ``rows`` (per source, scan rows). Positions, not sha256
    strings, are what is compared and sorted (a record without image bytes has nothing to
    compare and is left out)."""
    none = np.zeros(0, np.int64)  # each list starts with it: no source, no rows
    at, sources, scan_rows, unhashed = [none], [none], [none], []
    for k, source in enumerate(a.sources):
        r = np.asarray(rows[source], np.int64)
        shas = a.scanned[source].column("image_sha256").take(pa.array(r))
        found = hashed.rows_of(shas)
        at.append(found)
        sources.append(np.full(len(r), k, np.int64))
        scan_rows.append(r)
        unhashed.extend(shas.filter(pa.array(found < 0)).drop_null().chunks)
    distinct, first = np.unique(np.concatenate(at), return_index=True)  # first occurrences
    keep = distinct >= 0
    first = first[keep]
    not_hashed = len(pc.unique(pa.chunked_array(unhashed, pa.string())))
    return _Images(
        hashed_row=distinct[keep],
        source=np.concatenate(sources)[first],
        row=np.concatenate(scan_rows)[first],
        not_hashed=not_hashed,
    )


def find_near_copies(
    ctx: BuildContext, a: Analysis, train_rows: dict[str, np.ndarray]
) -> NearCopies:
    """Compare the training images of ``train_rows`` (per source, the pools' rows of the
    training split, refused images left out) with the evaluation images; writes every pair
    to the work folder."""
    spec = ctx.recipe.leakage
    empty = {s: np.zeros(a.scanned[s].num_rows, dtype=bool) for s in a.sources}
    hashed = _hashes(ctx) if spec.near_duplicates != "off" else None
    if hashed is None:
        return NearCopies(empty, None, exclude=False)
    eval_rows = {s: evaluation_rows(a, ctx.recipe.train_split, s) for s in a.sources}
    train = _first_rows(a, train_rows, hashed)
    evaluation = _first_rows(a, eval_rows, hashed)
    pairs = _nearest_pairs(hashed, train.hashed_row, evaluation.hashed_row, spec.max_distance)
    near = hashed.sha256.take(pa.array(train.hashed_row[np.unique(pairs.train)]))
    rows = dict(empty)
    for source in a.sources:
        t = a.scanned[source]
        mask = np.zeros(t.num_rows, dtype=bool)
        mask[train_rows[source]] = True
        rows[source] = mask & as_bool(pc.is_in(t.column("image_sha256"), near))
    top = _write_pairs(ctx, a, hashed, pairs, train, evaluation)
    eval_hashes = len(evaluation) + int(np.isin(hashed.crop_owner, evaluation.hashed_row).sum())
    summary = NearDuplicates(
        mode=spec.near_duplicates,
        max_distance=spec.max_distance,
        training_images=len(train),
        evaluation_images=len(evaluation),
        evaluation_not_hashed=evaluation.not_hashed,
        evaluation_hashes=eval_hashes,
        pairs=len(pairs),
        training_images_matched=len(near),
        records={s: int(rows[s].sum()) for s in a.sources},
        top_pairs=top,
    )
    return NearCopies(rows, summary, exclude=spec.near_duplicates == "exclude")


def _write_pairs(
    ctx: BuildContext,
    a: Analysis,
    hashed: _Hashed,
    pairs: _Pairs,
    train: _Images,
    evaluation: _Images,
) -> list[NearPair]:
    """Every pair, one JSON line each, to the work folder (only the lines are held, not
    the objects); returns the first :data:`TOP_PAIRS` for the manifest."""
    paths: dict[str, pa.ChunkedArray] = {}

    def image(images: _Images, k: int) -> NearImage:
        source = a.sources[int(images.source[k])]
        i = int(images.row[k])
        if source not in paths:
            paths[source] = load_scanned(ctx, source, ("image_path",)).column("image_path")
        t = a.scanned[source]
        return NearImage(
            sha256=hashed.sha256[int(images.hashed_row[k])].as_py(),
            source=source,
            split=t.column("split")[i].as_py(),
            uid=t.column("uid")[i].as_py(),
            image_id=t.column("image_id")[i].as_py(),
            path=paths[source][i].as_py(),
        )

    top: list[NearPair] = []
    lines = []
    for d, q, e in zip(
        pairs.distance.tolist(), pairs.train.tolist(), pairs.evaluation.tolist(), strict=True
    ):
        pair = NearPair(distance=d, train=image(train, q), evaluation=image(evaluation, e))
        lines.append(json.dumps(pair.model_dump(mode="json"), sort_keys=True) + "\n")
        if len(top) < TOP_PAIRS:
            top.append(pair)
    atomic_write_text(ctx.workdir.plan_near_duplicates, "".join(lines))
    return top
