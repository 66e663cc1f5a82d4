"""Deterministic demo source trees in the official layouts of every source the adapters read
(:data:`SOURCES`). The real sources are tens of gigabytes, need accounts or long downloads
and cannot be shipped, yet the adapters, the end-to-end demo, the tests and the benchmarks
need inputs that look exactly like the published files, quirks included (PNG data behind a
``.jpg`` name, evaluation splits that reuse training images). :func:`write_demo_sources`
writes such a tree from a seed, the same bytes on every run.
"""

from __future__ import annotations

import importlib
import json
import pkgutil
import time
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tio_data.demo.guesswhat import GUESSWHAT_GAMES
from tio_data.demo.guesswhat import GUESSWHAT_HUB_SCHEMA as GUESSWHAT_HUB_SCHEMA
from tio_data.demo.invig import INVIG_HUB1_SCHEMA as INVIG_HUB1_SCHEMA
from tio_data.demo.invig import INVIG_HUB2_SCHEMA as INVIG_HUB2_SCHEMA
from tio_data.demo.invig import INVIG_HUB3_SCHEMA as INVIG_HUB3_SCHEMA
from tio_data.demo.invig import INVIG_RECORDS
from tio_data.demo.photos import PHOTO, SYNTHETIC, DemoImages, PhotoRenderer
from tio_data.demo.scene import CATEGORIES, Category, category_colour
from tio_data.demo.sharing import SharedImages
from tio_data.demo.tree import (
    MARKER,
    REJECTS_FILE,
    _demo_md,
    _prepare_dir,
)
from tio_data.demo.writers import DEMO_SOURCES, _Run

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


def _import_writers() -> None:
    """Import every module of this package: each source's writer registers itself."""
    for module in sorted(m.name for m in pkgutil.iter_modules(__path__)):
        importlib.import_module(f"{__name__}.{module}")


_import_writers()
SOURCES: tuple[str, ...] = tuple(sorted(DEMO_SOURCES, key=lambda n: DEMO_SOURCES[n].order))
"""The sources a demo tree holds, in the order they are written (each writer module
registers itself: :func:`tio_data.demo.writers.demo_writer`); ``sources=`` picks some."""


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

    The tree holds ``DEMO.md`` (the marker: a later run may overwrite this tree), each
    source's files in its official layout (the writers of the source modules say which),
    ``variants/`` (the other published layouts of a source, holding the same records in
    the same order) and, with ``bad_records``, ``EXPECTED_REJECTS.jsonl``.

    Images: a solid or two-colour gradient background; each object is a filled rectangle in its
    category's colour (:data:`CATEGORIES`) with a 1 px darker outline, covering exactly the pixels
    of its box (``round(x) .. round(x + w) - 1``). Objects are drawn in order of decreasing area
    (ties in list order), so small objects stay visible. With ``images=DemoImages(style="photo")``
    the images are photo-like JPEGs of real sizes instead (:mod:`tio_data.demo.photos`), still
    exactly at their boxes, for benchmarks whose codec costs must be those of real photos.

    With ``bad_records=True`` one bad record per rejection reason is appended after the good records
    of each source's primary files and listed in ``EXPECTED_REJECTS.jsonl`` (reason codes and
    positions as the build reports them; see :mod:`tio_data.demo.bad_records` and each source's
    writer). Planting happens after everything else, so every other file, and every good record
    and image, is byte-identical to the tree written without ``bad_records``.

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
            written = DEMO_SOURCES[name].write(run, scale, bad_records, rejects)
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
