"""Photos shared across sources, as real data shares them: a source reuses earlier sources' images.

In the real corpus one COCO photo is a GuessWhat?! game, a RefCOCO ref, a VisDial dialog and a
LLaVA conversation at once, and InViG's images are OpenImages images: the build's cross-source
exclusion and its image dedup only do real work on such a tree. With sharing on (a profile,
:mod:`tio_data.demo.profile`) every image written is registered here and a later source takes
an earlier one (each once) instead of drawing a new one; with sharing off nothing is drawn,
so the default trees are unchanged.
"""

from __future__ import annotations

import random
from collections.abc import Callable

from tio_data.demo.scene import _ImageSpec

Accept = Callable[[str, _ImageSpec], bool]  # (source folder, spec) -> may be reused


class SharedImages:
    """Every image written so far, by source folder (``coco``, ``openimages``, ...)."""

    def __init__(self, share: dict[str, float]) -> None:
        self.share = dict(share)
        self._written: list[tuple[str, _ImageSpec]] = []

    def add(self, source_dir: str, spec: _ImageSpec) -> None:
        self._written.append((source_dir, spec))

    def taker(self, rng: random.Random, consumer: str, accept: Accept) -> Taker:
        """What ``consumer`` may reuse: the accepted images written so far, in a random order
        from ``consumer``'s stream (no draw at all when its share is 0)."""
        p = self.share.get(consumer, 0.0)
        if p <= 0:
            return Taker(rng, 0.0, [])
        eligible = [spec for d, spec in self._written if accept(d, spec)]
        rng.shuffle(eligible)
        return Taker(rng, p, eligible)


class Taker:
    """Hands out a consumer's reused images, each at most once, while any are left."""

    def __init__(self, rng: random.Random, p: float, eligible: list[_ImageSpec]) -> None:
        self._rng, self._p, self._eligible = rng, p, eligible
        self.taken = 0

    def take(self) -> _ImageSpec | None:
        """An earlier source's image (with probability ``p``), or None: draw a new one."""
        if self._p <= 0 or self.taken >= len(self._eligible):
            return None
        if self._p < 1 and self._rng.random() >= self._p:
            return None
        self.taken += 1
        return self._eligible[self.taken - 1]


NO_SHARING = Taker(random.Random(0), 0.0, [])
"""A taker that never reuses: for a run without sharing."""


def coco_2014(source_dir: str, spec: _ImageSpec) -> bool:
    """A COCO 2014 photo (``train2014/`` or ``val2014/``): what VisDial and LLaVA can name."""
    return source_dir == "coco" and spec.rel_path.startswith(("train2014/", "val2014/"))


def coco_train2014(source_dir: str, spec: _ImageSpec) -> bool:
    """A COCO train2014 photo: what the RefCOCO family is on."""
    return source_dir == "coco" and spec.rel_path.startswith("train2014/")


def openimages_split(split: str) -> Accept:
    """An OpenImages image of ``split`` (InViG's, for the OpenImages detection source)."""
    return lambda d, spec: d == "openimages" and spec.rel_path.startswith(f"{split}/")
