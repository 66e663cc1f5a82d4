"""Deterministic demo source trees in the official layouts of GuessWhat?! and InViG.

Why this exists: the real sources are tens of gigabytes, need accounts or long downloads, and
cannot be shipped with the project. The adapters, the end-to-end demo, the tests and the
benchmarks still need inputs that look exactly like the published files: same file names, same
key order, same box conventions, same split names, the same quirks (PNG data behind a ``.jpg``
name, evaluation splits that reuse training images, dialogs whose last robot turn is not a
question). :func:`write_demo_sources` writes such a tree from a seed, byte for byte the same on
every run, in about a second, with images small enough to render fast but whose drawn objects sit
exactly at the annotated boxes, so a visual check of a rendered sample is meaningful.

Layout written under ``out_dir``::

    DEMO.md                                    marker: a later run may overwrite this tree
    coco/train2014/COCO_train2014_{id:012d}.jpg
    coco/val2014/COCO_val2014_{id:012d}.jpg    ~10% of the COCO files hold PNG data
    openimages/{train,validation,test}/{hex16}.jpg
    guesswhat/guesswhat.{train,valid,test}.jsonl.gz          variant "image" (primary)
    invig/data/{train,validation,test}-00000-of-00001.parquet  hub schema 1 (primary)
    variants/guesswhat-picture/guesswhat.{train,valid,test}.jsonl.gz   variant "picture"
    variants/guesswhat-hub/data/{train,validation,test}-00000-of-00001.parquet
    variants/invig-hub-v2/data/{train,validation,test}-00000-of-00001.parquet
    variants/invig-hub-v3/data/{train,validation,test}-00000-of-00001.parquet
    variants/invig-raw/{train,valid,test}.jsonl
    EXPECTED_REJECTS.jsonl                     only with ``bad_records=True``

Counts, multiplied by ``scale``: GuessWhat?! 120 / 24 / 24 games (train / valid / test) on COCO
2014 images, about 3 games per image, about 85% with status ``success``; about 10% of the valid
and test games are on a train2014 image that also has train games, so that evaluation-image
exclusion has something to exclude. InViG 100 / 16 / 16 referred objects on OpenImages images,
1-2 per image, about 10% of the validation/test records on a train image. Every variant holds
the same games/records as its primary tree (same ids, images, dialogs, boxes) in another format,
in the same order; images are written once and shared. The formats:

- GuessWhat?! "image" (primary): one game per line, keys in the order of a real line
  (``status, qas, questioner_id, timestamp, image, object_id, objects, id``), COCO xywh pixels.
- GuessWhat?! "picture": ``dialogue_id``/``picture_id``/``picture``, ``qas`` as ``q``/``a``,
  ``objects`` a dict keyed by the object id as a string, with ``iscrowd``.
- GuessWhat?! hub copy: one row per game, target box as pixel xyxy, raw parts as JSON strings.
- InViG hub schema 1 (primary, what TiO trained on): one row per referred object, pixel xyxy,
  ``dialog`` pairs whose first pair is ``["", request]``; about 15% of the dialogs end on a robot
  statement rather than a question (TiO's renderer drops that turn).
- InViG hub schema 2: dialog, box and the image file embedded (HF ``Image`` struct).
- InViG hub schema 3: one row per image, ``ref_list`` with boxes normalized to [0, 1].
- InViG raw release: jsonl with ``ref_exp``/``questions``/``answers``; valid/test add candidates.

The hub parquet files carry the ``huggingface`` schema metadata, so ``datasets`` decodes
``image`` columns as images, as it does for the real files.

Images: a solid or two-colour gradient background; each object is a filled rectangle in its
category's colour (:data:`CATEGORIES`) with a 1 px darker outline, covering exactly the pixels of
its box (``round(x) .. round(x + w) - 1``). Objects are drawn in order of decreasing area (ties in
list order), so small objects stay visible. With ``images=DemoImages(style="photo")`` the images
are photo-like JPEGs of real sizes instead (COCO 640x480, OpenImages 1024 px and up; textured
backgrounds and textured objects, still exactly at their boxes; see
:mod:`tio_data.demo.photos`), for benchmarks whose codec costs must be those of real photos.

With ``bad_records=True`` one bad record per rejection reason is appended after the good records
of the primary train files and of the GuessWhat?! valid file, and listed in
``EXPECTED_REJECTS.jsonl`` (reason codes and positions as the build reports them); the GuessWhat?!
train file then ends with a truncated gzip member, the valid file with a member whose CRC32 fails,
and the images some records point at (a directory, a decompression bomb, a TIFF) are new files
under ``coco/train2014/`` (see :mod:`tio_data.demo.bad_records`). Planting happens after
everything else, so every other file, and every good record and image, is byte-identical to the
tree written without ``bad_records``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tio_data.demo.cc_sbu_align import write_cc_sbu_align
from tio_data.demo.coco_instances import write_coco_instances
from tio_data.demo.guesswhat import GUESSWHAT_GAMES
from tio_data.demo.guesswhat import GUESSWHAT_HUB_SCHEMA as GUESSWHAT_HUB_SCHEMA
from tio_data.demo.invig import INVIG_HUB1_SCHEMA as INVIG_HUB1_SCHEMA
from tio_data.demo.invig import INVIG_HUB2_SCHEMA as INVIG_HUB2_SCHEMA
from tio_data.demo.invig import INVIG_HUB3_SCHEMA as INVIG_HUB3_SCHEMA
from tio_data.demo.invig import INVIG_RECORDS
from tio_data.demo.llava import write_llava
from tio_data.demo.openimages import write_openimages
from tio_data.demo.photos import PHOTO, SYNTHETIC, DemoImages, PhotoRenderer
from tio_data.demo.refcoco import write_refcoco
from tio_data.demo.scene import CATEGORIES, Category, category_colour
from tio_data.demo.sharing import SharedImages
from tio_data.demo.tree import (
    MARKER,
    REJECTS_FILE,
    _demo_md,
    _prepare_dir,
    _write_guesswhat,
    _write_invig,
)
from tio_data.demo.visdial import write_visdial
from tio_data.demo.writers import _Run

__all__ = [
    "CATEGORIES",
    "GUESSWHAT_GAMES",
    "INVIG_RECORDS",
    "MARKER",
    "REJECTS_FILE",
    "SOURCES",
    "Category",
    "DemoImages",
    "DemoSummary",
    "category_colour",
    "write_demo_sources",
]


_Writer = Callable[[_Run, int, bool, list[dict[str, Any]]], dict[str, int]]


@dataclass(frozen=True)
class DemoSummary:
    """What :func:`write_demo_sources` wrote, so callers can check counts without re-reading.

    ``records`` counts the good records of the primary trees per ``"{source}/{split}"`` (every
    game counts, whatever its status); ``planted_rejects`` is the number of lines of
    ``EXPECTED_REJECTS.jsonl`` (0 without ``bad_records``).
    """

    root: Path
    files: int
    images: int
    records: dict[str, int]
    planted_rejects: int
    photos: int = 0  # photo-like images of real size among ``images``


SOURCES: tuple[str, ...] = (
    "guesswhat",
    "invig",
    "refcoco",
    "visdial",
    "llava",
    "cc_sbu_align",
    "openimages",
    "coco_instances",
)
"""The sources a demo tree holds, in the order they are written; ``sources=`` picks some."""

_WRITERS: dict[str, _Writer] = {
    "guesswhat": _write_guesswhat,
    "invig": _write_invig,
    "refcoco": write_refcoco,
    "visdial": write_visdial,
    "llava": write_llava,
    "cc_sbu_align": write_cc_sbu_align,
    "openimages": write_openimages,
    "coco_instances": write_coco_instances,
}


def write_demo_sources(
    out_dir: Path,
    scale: int = 1,
    *,
    seed: int = 0,
    bad_records: bool = False,
    images: DemoImages = SYNTHETIC,
    sources: Collection[str] | None = None,
    workers: int | None = None,
    counts: Mapping[str, int] | None = None,
    share: Mapping[str, float] | None = None,
    photo_every: int = 0,
    photo_limit: int = 0,
    progress: Callable[[str, dict[str, int], int, float], None] | None = None,
    note: str = "",
    variants: bool = True,
) -> DemoSummary:
    """Write a demo source tree under ``out_dir``; the same arguments give the same bytes.

    ``scale`` multiplies every record count (work grows linearly). ``out_dir`` must be absent,
    empty or a previous demo tree (it has ``DEMO.md``), else :class:`FileExistsError`.
    ``images`` sets how the images look (:class:`DemoImages`: small synthetic ones by default,
    ``style="photo"`` for photo-sized JPEGs, for benchmarks). ``sources`` (default: all of
    :data:`SOURCES`) writes only some sources; each source draws from its own seeded stream,
    so their files are the same as in the full tree. ``workers`` is the number of processes
    that render photo images (None: one per core, 0: this process); it never changes a byte.

    A profile (:func:`tio_data.demo.profile.write_profile_sources`) also passes ``counts``
    (records per ``"{source}/{split}"``, replacing the defaults times ``scale``), ``share``
    (per consumer source, the share of its new images taken from earlier sources, see
    :mod:`tio_data.demo.sharing`), ``photo_every``/``photo_limit`` (every k-th image, at most
    that many, a photo-like JPEG of real size), ``progress`` (called after each source with
    its name, records, images and seconds), ``note`` (appended to ``DEMO.md``) and
    ``variants=False`` (only the primary files: no ``variants/`` tree, which no recipe of
    TiO's mixture reads).
    """
    if scale < 1:
        raise ValueError(f"scale must be >= 1, got {scale}")
    chosen = SOURCES if sources is None else tuple(s for s in SOURCES if s in set(sources))
    unknown = sorted(set(sources or ()) - set(SOURCES))
    if unknown or not chosen:
        got = ", ".join(sorted(sources or ())) or "none"
        raise ValueError(f"sources must be some of {', '.join(SOURCES)}; got {got}")
    root = Path(out_dir)
    _prepare_dir(root)
    photo_subset = photo_every > 0 and photo_limit > 0
    renderer = (
        PhotoRenderer(seed, PHOTO if photo_subset else images, workers)
        if images.photo or photo_subset
        else None
    )
    run = _Run(
        root=root,
        seed=seed,
        style=images,
        renderer=renderer,
        counts=dict(counts or {}),
        shared=SharedImages(dict(share)) if share else None,
        photo_every=photo_every if photo_subset else 0,
        photo_limit=photo_limit,
        bulk=counts is not None,
        variants=variants,
    )
    text = _demo_md(scale, seed, bad_records, images, None if sources is None else chosen)
    run.path(MARKER).write_text(text + (f"\n{note}\n" if note else ""), encoding="utf-8")
    rejects: list[dict[str, Any]] = []
    records: dict[str, int] = {}
    try:
        for name in chosen:
            start, images_before = time.perf_counter(), run.images
            written = _WRITERS[name](run, scale, bad_records, rejects)
            records |= written
            if progress is not None:
                elapsed = time.perf_counter() - start
                progress(name, written, run.images - images_before, elapsed)
    except BaseException:
        if renderer is not None:
            renderer.close(cancel=True)
        raise
    if renderer is not None:
        renderer.close()
    if bad_records:
        text = "".join(json.dumps(r) + "\n" for r in rejects)
        run.path(REJECTS_FILE).write_text(text, encoding="utf-8")
    return DemoSummary(
        root=root,
        files=run.files,
        images=run.images,
        records=records,
        planted_rejects=len(rejects),
        photos=run.photos,
    )
