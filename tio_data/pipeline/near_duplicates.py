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


def _hashes(ctx: BuildContext) -> dict[str, list[int]] | None:
    """source sha256 -> perceptual hashes of every image hashed (the image's, then its
    crops' for an evaluation image); None without an image stage."""
    path = ctx.workdir.image_index
    if not path.exists():
        return None
    t = read_arrow(path).select(["source_sha256", "ok", "phash", "phash_crops"])
    t = t.filter(t.column("ok"))
    t = t.filter(pc.is_valid(t.column("phash")))
    return {
        sha: [image, *(crops or ())]
        for sha, image, crops in zip(
            t.column("source_sha256").to_pylist(),
            t.column("phash").to_pylist(),
            t.column("phash_crops").to_pylist(),
            strict=True,
        )
    }


def _nearest_pairs(
    hashes: dict[str, list[int]], train_shas: list[str], eval_shas: list[str], distance: int
) -> list[tuple[int, str, str]]:
    """(distance, training sha256, evaluation sha256) of every pair within ``distance`` of
    the evaluation image's own hash or within ``distance - CROP_MARGIN`` of one of its
    crops' (the nearest giving the distance); sorted."""
    owner = np.array([i for i, h in enumerate(eval_shas) for _ in hashes[h]], np.int64)
    is_crop = np.array([k > 0 for h in eval_shas for k in range(len(hashes[h]))], bool)
    indexed = np.array([x for h in eval_shas for x in hashes[h]], np.uint64)
    queries = np.array([hashes[h][0] for h in train_shas], np.uint64)
    nearest: dict[tuple[int, int], int] = {}
    for m in HammingIndex(indexed, distance).search(queries):
        if is_crop[m.indexed] and m.distance > distance - CROP_MARGIN:
            continue
        key = (m.query, int(owner[m.indexed]))
        nearest[key] = min(m.distance, nearest.get(key, m.distance))
    return sorted((d, train_shas[q], eval_shas[e]) for (q, e), d in nearest.items())


def _first_rows(a: Analysis, rows: dict[str, np.ndarray]) -> dict[str, tuple[str, int]]:
    """sha256 -> (source, scan row) of the first record showing it (sources by name)."""
    first: dict[str, tuple[str, int]] = {}
    for source in a.sources:
        r = rows[source]
        shas = a.scanned[source].column("image_sha256").take(pa.array(r)).to_pylist()
        for sha, i in zip(shas, r.tolist(), strict=True):
            if sha is not None:  # a record without image bytes has nothing to compare
                first.setdefault(sha, (source, i))
    return first


def find_near_copies(
    ctx: BuildContext, a: Analysis, train_rows: dict[str, np.ndarray]
) -> NearCopies:
    """Compare the training images of ``train_rows`` (per source, the pools' rows of the
    training split, refused images left out) with the evaluation images; writes every pair
    to the work folder."""
    spec = ctx.recipe.leakage
    empty = {s: np.zeros(a.scanned[s].num_rows, dtype=bool) for s in a.sources}
    hashes = _hashes(ctx) if spec.near_duplicates != "off" else None
    if hashes is None:
        return NearCopies(empty, None, exclude=False)
    eval_rows = {s: evaluation_rows(a, ctx.recipe.train_split, s) for s in a.sources}
    train_first = _first_rows(a, train_rows)
    eval_first = _first_rows(a, eval_rows)
    train_shas = sorted(h for h in train_first if h in hashes)
    eval_all = sorted(eval_first)
    eval_shas = [h for h in eval_all if h in hashes]
    pairs = _nearest_pairs(hashes, train_shas, eval_shas, spec.max_distance)
    near = pa.array(sorted({t for _, t, _ in pairs}), pa.string())
    rows = dict(empty)
    for source in a.sources:
        t = a.scanned[source]
        mask = np.zeros(t.num_rows, dtype=bool)
        mask[train_rows[source]] = True
        rows[source] = mask & as_bool(pc.is_in(t.column("image_sha256"), near))
    described = _describe(ctx, a, pairs, train_first, eval_first)
    atomic_write_text(
        ctx.workdir.plan_near_duplicates,
        "".join(json.dumps(p.model_dump(mode="json"), sort_keys=True) + "\n" for p in described),
    )
    summary = NearDuplicates(
        mode=spec.near_duplicates,
        max_distance=spec.max_distance,
        training_images=len(train_shas),
        evaluation_images=len(eval_shas),
        evaluation_not_hashed=len(eval_all) - len(eval_shas),
        evaluation_hashes=sum(len(hashes[h]) for h in eval_shas),
        pairs=len(pairs),
        training_images_matched=len(near),
        records={s: int(rows[s].sum()) for s in a.sources},
        top_pairs=described[:TOP_PAIRS],
    )
    return NearCopies(rows, summary, exclude=spec.near_duplicates == "exclude")


def _describe(
    ctx: BuildContext,
    a: Analysis,
    pairs: list[tuple[int, str, str]],
    train_first: dict[str, tuple[str, int]],
    eval_first: dict[str, tuple[str, int]],
) -> list[NearPair]:
    paths: dict[str, pa.ChunkedArray] = {}

    def image(sha: str, where: tuple[str, int]) -> NearImage:
        source, i = where
        if source not in paths:
            paths[source] = load_scanned(ctx, source, ("image_path",)).column("image_path")
        t = a.scanned[source]
        return NearImage(
            sha256=sha,
            source=source,
            split=t.column("split")[i].as_py(),
            uid=t.column("uid")[i].as_py(),
            image_id=t.column("image_id")[i].as_py(),
            path=paths[source][i].as_py(),
        )

    return [
        NearPair(
            distance=d,
            train=image(t, train_first[t]),
            evaluation=image(e, eval_first[e]),
        )
        for d, t, e in pairs
    ]
