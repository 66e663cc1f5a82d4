"""Demo trees of a named size: ``tio`` is every source of TiO's mixture at its published size.

``scale`` only multiplies small counts; a profile feeds the same writers per-source, per-split
record counts (the hub copies' split sizes of ``../shared/spec/acquisition.md``; TiO's notes for
LLaVA's four files) and the shares of photos reused across sources
(:mod:`tio_data.demo.sharing`), with thumbnails for images (a few of real size on request).
The tree is written once: ``PROFILE.json``, written last, names what it holds, and a rerun
with the same arguments finds it and writes nothing. Same arguments, same bytes.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tio_data import __version__
from tio_data.demo.photos import DemoImages
from tio_data.demo.tree import PROFILE_MARKER

if TYPE_CHECKING:  # the package imports every module of it at its start: no cycle at runtime
    from tio_data.demo import DemoSummary

GENERATOR_FORMAT = 3
"""Bumped whenever a profile tree's bytes change for the same arguments: a cached tree of
another format is rewritten."""


@dataclass(frozen=True)
class DemoProfile:
    """Record counts per ``"{source}/{split}"`` (the build's source and split names) and, per
    consumer source, the share of its new images taken from earlier sources."""

    name: str
    counts: dict[str, int]
    share: dict[str, float]
    sources: tuple[str, ...]
    images_estimate: int  # images a full-size tree has (measured), to spread ``photos``

    def scaled(self, fraction: float) -> dict[str, int]:
        """Every count times ``fraction`` (at least 2, what the writers need)."""
        return {k: max(2, round(n * fraction)) for k, n in self.counts.items()}


TIO = DemoProfile(
    name="tio",
    counts={
        # acquisition.md: hub copy jxu124/guesswhat
        "guesswhat/train": 92_136,
        "guesswhat/valid": 19_665,
        "guesswhat/test": 19_593,
        # jxu124/visdial
        "visdial/train": 123_287,
        "visdial/val": 2_064,
        "visdial/test": 8_000,
        # jxu124/refcoco, refcocoplus, refcocog (refcoco's "test" is testA)
        "refcoco/train": 42_404,
        "refcoco/validation": 3_811,
        "refcoco/testA": 1_975,
        "refcoco/testB": 1_810,
        "refcocoplus/train": 42_278,
        "refcocoplus/validation": 3_805,
        "refcocoplus/testA": 1_975,
        "refcocoplus/testB": 1_798,
        "refcocog/train": 42_226,
        "refcocog/validation": 2_573,
        "refcocog/test": 5_023,
        # TiO's notes (tio-prompts.md §5, recipes/full.yaml): 150k, 58k, 77k, 23k
        "llava_instruct_150k/train": 150_000,
        "llava_conversation_58k/train": 58_000,
        "llava_complex_reasoning_77k/train": 77_000,
        "llava_detail_23k/train": 23_000,
        # jxu124/invig (the current revision)
        "invig/train": 17_710,
        "invig/validation": 996,
        "invig/test": 1_997,
        # "about 3,500 pairs"
        "cc_sbu_align/train": 3_500,
        # TiO's subset of about 28K images; TiO evaluated on none, 1K each stand for them
        "openimages/train": 28_000,
        "openimages/validation": 1_000,
        "openimages/test": 1_000,
    },
    share={"refcoco": 0.7, "refcocog": 0.7, "visdial": 1.0, "llava": 0.95, "openimages": 0.3},
    sources=(
        "guesswhat",
        "invig",
        "refcoco",
        "visdial",
        "llava",
        "cc_sbu_align",
        "openimages",
    ),
    images_estimate=175_000,
)

PROFILES: dict[str, DemoProfile] = {TIO.name: TIO}

Progress = Callable[[str, dict[str, int], int, float], None]


def _key(profile: DemoProfile, fraction: float, seed: int, photos: int) -> dict[str, Any]:
    return {
        "profile": profile.name,
        "fraction": fraction,
        "seed": seed,
        "photos": photos,
        "generator": f"tio-data {__version__}, profile format {GENERATOR_FORMAT}",
    }


def cached_summary(
    out_dir: Path, profile: DemoProfile, fraction: float, seed: int, photos: int
) -> DemoSummary | None:
    """What a complete tree of these arguments under ``out_dir`` holds, or None."""
    from tio_data.demo import DemoSummary

    marker = Path(out_dir) / PROFILE_MARKER
    if not marker.is_file():
        return None
    try:
        done = json.loads(marker.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    key = _key(profile, fraction, seed, photos)
    if not isinstance(done, dict) or {k: done.get(k) for k in key} != key:
        return None
    return DemoSummary(
        root=Path(out_dir),
        files=done["files"],
        images=done["images"],
        records=done["records"],
        planted_rejects=0,
        photos=done["photos_written"],
    )


def write_profile_sources(
    out_dir: Path,
    profile: DemoProfile | str = TIO,
    *,
    fraction: float = 1.0,
    seed: int = 0,
    photos: int = 0,
    workers: int | None = None,
    progress: Progress | None = None,
) -> tuple[DemoSummary, bool]:
    """Write (or find cached) the tree of ``profile`` at ``fraction`` of its counts.

    Returns the summary and whether it was cached (nothing written). ``photos``: about that
    many photo-like JPEGs of real size among the thumbnails (rendered in ``workers``
    processes, None: one per core; the bytes never depend on it).
    """
    if isinstance(profile, str):
        if profile not in PROFILES:
            raise ValueError(f"unknown profile {profile!r}; known: {', '.join(PROFILES)}")
        profile = PROFILES[profile]
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    if photos < 0:
        raise ValueError(f"photos must be >= 0, got {photos}")
    from tio_data.demo import write_demo_sources

    cached = cached_summary(out_dir, profile, fraction, seed, photos)
    if cached is not None:
        return cached, True
    expected = max(1, round(profile.images_estimate * fraction))
    summary = write_demo_sources(
        out_dir,
        1,
        seed=seed,
        images=DemoImages(style="thumbnail"),
        sources=profile.sources,
        workers=workers,
        counts=profile.scaled(fraction),
        share=profile.share,
        photo_every=max(1, expected // photos) if photos else 0,
        photo_limit=photos,
        progress=progress,
        variants=False,
        note=(
            f"Profile `{profile.name}` at fraction {fraction}: the record counts of "
            f"`tio_data.demo.profile`, photos shared across sources, thumbnails "
            f"(64-128 px){f', {photos} photo-like images of real size' if photos else ''}."
        ),
    )
    done = _key(profile, fraction, seed, photos) | {
        "counts": profile.scaled(fraction),
        "records": summary.records,
        "images": summary.images,
        "files": summary.files,
        "photos_written": summary.photos,
    }
    text = json.dumps(done, indent=2, sort_keys=True) + "\n"
    (Path(out_dir) / PROFILE_MARKER).write_text(text, encoding="utf-8")
    return summary, False
