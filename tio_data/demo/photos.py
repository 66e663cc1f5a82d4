"""Photo-like demo images: real photo sizes and real JPEG costs, objects still at their boxes.
The default demo images are small and mostly flat colour, so a benchmark on them hides
where a build's time goes; ``DemoImages(style="photo")`` writes JPEGs of the real
datasets' sizes whose content has the statistics that set a codec's cost (1/f texture,
smooth lighting, clutter, grain), so that the files come out near the real mean sizes.
"""

from __future__ import annotations

import io
import multiprocessing
import os
import random
from collections import deque
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Literal

import numpy as np
from PIL import Image, ImageDraw

from tio_data.demo.scene import _ImageSpec, _random_size

Family = Literal["coco", "openimages"]

BANK_TEXTURES = 4
"""Noise textures in the bank; an image picks one of them and a random crop offset (about a
million distinct offsets per texture), so no two images share their pixels."""

PERIOD = 1024
"""Pixels after which a bank texture repeats (its noise fields live on a torus of this side):
larger than a COCO image, so those never show a repeat."""

OBJECT_TEXTURE_STD = 10.0
"""Standard deviation (8-bit levels, per channel) of the texture inside an object: enough to
give object pixels photo-like detail, small enough that a box's mean colour stays its
category's (the colours are at least about 60 levels apart)."""

# JPEG qualities, measured to give the real mean file sizes with the content below: COCO 640 px
# at 94, mean 151 KB (p10-p90 127-175 KB; COCO train2014 averages about 160 KB); OpenImages
# 1024-1600 px at 92, mean 413 KB (p10-p90 271-634 KB).
_QUALITY: dict[Family, int] = {"coco": 94, "openimages": 92}
_MAX_SIDE = 4096  # bank memory grows with the square of the largest side
_PENDING_PER_WORKER = 16  # images queued ahead per worker process (bounded memory)


@dataclass(frozen=True)
class DemoImages:
    """What the demo's images look like.

    ``style="synthetic"`` (the default) is the small flat-colour images of
    :mod:`tio_data.demo.scene`, fast and tiny, for tests. ``style="photo"`` writes photo-like
    JPEGs: COCO-family images (COCO, VisDial, cc_sbu_align) at ``coco_size`` (width x height
    in pixels; 60% of them at that size, 20% turned to portrait, 20% at the 3:2 height, e.g.
    640x427), OpenImages-family images (OpenImages, InViG) with a long side in
    ``openimages_long_side`` (pixels, inclusive: half of them at the minimum, the rest uniform
    in the range), 4:3 or 3:2, a fifth of them portrait. Photo images are all JPEG (the
    synthetic style's PNG-behind-``.jpg`` quirk is for adapter tests, not for timing).
    ``style="thumbnail"`` is the synthetic images at 64-128 x 48-96 px (JPEGs of 1-3 KB):
    what a TiO-size tree uses, so that 135K images fit on a disk and render in a minute.
    """

    style: Literal["synthetic", "thumbnail", "photo"] = "synthetic"
    coco_size: tuple[int, int] = (640, 480)
    openimages_long_side: tuple[int, int] = (1024, 1600)

    def __post_init__(self) -> None:
        if self.style not in ("synthetic", "thumbnail", "photo"):
            raise ValueError(
                f"DemoImages.style must be 'synthetic', 'thumbnail' or 'photo', got {self.style!r}"
            )
        w, h = self.coco_size
        lo, hi = self.openimages_long_side
        if not (64 <= w <= _MAX_SIDE and 64 <= h <= _MAX_SIDE):
            raise ValueError(f"DemoImages.coco_size must be 64..{_MAX_SIDE} px a side: {w}x{h}")
        if not 64 <= lo <= hi <= _MAX_SIDE:
            raise ValueError(
                "DemoImages.openimages_long_side must be (min, max) with "
                f"64 <= min <= max <= {_MAX_SIDE}: got ({lo}, {hi})"
            )

    @property
    def photo(self) -> bool:
        """Whether images are photo-like (else the small synthetic ones)."""
        return self.style == "photo"

    def small_size(self, rng: random.Random) -> tuple[int, int]:
        """(width, height) of a new synthetic image (a thumbnail in the thumbnail style)."""
        if self.style == "thumbnail":
            return rng.randint(64, 128), rng.randint(48, 96)
        return _random_size(rng)

    def size(self, rng: random.Random, family: Family) -> tuple[int, int]:
        """(width, height) in pixels of a new photo of ``family``, drawn from ``rng``."""
        r = rng.random()
        if family == "coco":
            w, h = self.coco_size
            if r < 0.6:
                return w, h
            if r < 0.8:
                return h, w
            return w, round(w * 2 / 3)
        lo, hi = self.openimages_long_side
        long = lo if rng.random() < 0.5 else rng.randint(lo, hi)
        short = round(long * (3 / 4 if rng.random() < 0.6 else 2 / 3))
        return (short, long) if r < 0.2 else (long, short)

    @property
    def bank_side(self) -> int:
        """Side of the square bank textures: the largest image side plus room for offsets."""
        largest = max(*self.coco_size, self.openimages_long_side[1])
        return -(-(largest + 256) // 512) * 512


SYNTHETIC = DemoImages()
"""The default: the small synthetic images of :mod:`tio_data.demo.scene`."""

PHOTO = DemoImages(style="photo")
"""Photo-like JPEGs of real sizes (a profile tree's ``photos`` subset)."""


# ---------------------------------------------------------------------------------------------
# The texture bank
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Bank:
    textures: tuple[Image.Image, ...]  # RGB, per channel mean ~128, std ~40: the scene content
    light: Image.Image  # RGB, very smooth: lighting and large gradients
    side: int


def _noise(rng: np.random.Generator, side: int, beta: float) -> np.ndarray:
    """A periodic side x side field with amplitude spectrum 1/f**beta (beta 1: natural
    images'), zero mean and unit standard deviation, float32."""
    fy = np.fft.fftfreq(side)[:, None]
    fx = np.fft.rfftfreq(side)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    shape = (side, side // 2 + 1)
    spectrum = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) / f**beta
    spectrum[0, 0] = 0.0
    field = np.fft.irfft2(spectrum, s=(side, side))
    field -= field.mean()
    field /= field.std()
    return field.astype(np.float32)


def _tiled(tile: np.ndarray, side: int) -> Image.Image:
    """An RGB image of side x side pixels tiling a periodic uint8 texture (seamless: every
    field in a tile is periodic), clipped from float levels."""
    np.clip(tile, 0, 255, out=tile)
    reps = -(-side // tile.shape[0])
    whole = np.tile(np.rint(tile).astype(np.uint8), (reps, reps, 1))[:side, :side]
    return Image.fromarray(np.ascontiguousarray(whole), "RGB")


@lru_cache(maxsize=2)
def _texture_bank(seed: int, side: int) -> _Bank:
    """The bank of one run: a function of the seed and the side only. The fields are
    computed on a :data:`PERIOD`-pixel torus and tiled, so building the bank costs well under
    a second (an image wider than the period repeats its texture; a codec does not care)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, side, 0x7105]))
    n = PERIOD
    textures = []
    for _ in range(BANK_TEXTURES):
        coarse = _noise(rng, n, float(rng.uniform(0.9, 1.15)))
        fine = _noise(rng, n, 0.4)
        mix = rng.uniform(-1.0, 1.0, size=(2, 3)).astype(np.float32)
        mix /= np.linalg.norm(mix, axis=1, keepdims=True)
        rgb = rng.standard_normal(size=(n, n, 3), dtype=np.float32)
        rgb *= 8  # sensor grain
        rgb += 128
        rgb += coarse[..., None] * (30 * mix[0] + 16)  # + 16: a shared luminance, as in photos
        rgb += fine[..., None] * (34 * mix[1])
        textures.append(_tiled(rgb, side))
    light = np.stack([_noise(rng, n, 2.2) for _ in range(3)], axis=-1)
    return _Bank(tuple(textures), _tiled(128 + 45 * light, side), side)


# ---------------------------------------------------------------------------------------------
# One image
# ---------------------------------------------------------------------------------------------


def _lut(gain: np.ndarray, offset: np.ndarray) -> list[int]:
    """The 768-entry RGB lookup table of ``v -> offset + (v - 128) * gain`` per channel."""
    v = np.arange(256, dtype=np.float32)[None, :] - 128
    table = offset[:, None] + v * gain[:, None]
    return np.clip(table, 0, 255).round().astype(np.uint8).ravel().tolist()


def _crop(rng: random.Random, texture: Image.Image, side: int, w: int, h: int) -> Image.Image:
    x, y = rng.randrange(side - w + 1), rng.randrange(side - h + 1)
    return texture.crop((x, y, x + w, y + h))


def _triples(rng: random.Random, lo: float, hi: float) -> np.ndarray:
    return np.array([rng.uniform(lo, hi) for _ in range(3)], dtype=np.float32)


def render_photo(spec: _ImageSpec, seed: int, images: DemoImages, family: Family) -> bytes:
    """The JPEG of ``spec`` in the photo style; a pure function of its arguments.

    A bank of large noise textures is computed once per process from the seed; each image
    is then a few C-level Pillow operations on random crops of it (a colour transform
    through a lookup table, a blend with a lighting field, textured shapes pasted through
    masks) plus its JPEG encode. The demo's invariant holds: each object is a rectangle
    covering exactly the pixels of its box (``round(x) .. round(x + w) - 1``), with its
    category's 1 px darker outline, filled with its category colour plus a low-amplitude
    texture (zero mean before clipping at 0 and 255, standard deviation
    :data:`OBJECT_TEXTURE_STD`), drawn in order of decreasing area; a decoded box interior
    therefore averages to its category colour."""
    bank = _texture_bank(seed, images.bank_side)
    rng = random.Random(f"{seed}:photo:{spec.rel_path}")
    w, h, side = spec.width, spec.height, bank.side
    # the scene: one texture's crop through the scene's palette, under a smooth light
    palette = _lut(_triples(rng, 0.6, 1.3), _triples(rng, 70, 180))
    img = _crop(rng, bank.textures[rng.randrange(BANK_TEXTURES)], side, w, h).point(palette)
    img = Image.blend(img, _crop(rng, bank.light, side, w, h), rng.uniform(0.25, 0.45))
    # clutter: textured ellipses and triangles at many scales
    for _ in range(rng.randint(4, 10)):
        _paste_shape(rng, img, bank)
    # the annotated objects, exactly at their boxes, biggest first
    draw = ImageDraw.Draw(img)
    for obj in sorted(spec.objects, key=lambda o: -o.box.area):
        x0, y0, x1, y1 = obj.box.pixel_rect()
        colour = np.array(obj.category.colour, dtype=np.float32)
        gain = np.full(3, OBJECT_TEXTURE_STD / 40.0, dtype=np.float32)  # bank std ~40
        texture = bank.textures[rng.randrange(BANK_TEXTURES)]
        patch = _crop(rng, texture, side, x1 - x0 + 1, y1 - y0 + 1)
        img.paste(patch.point(_lut(gain, colour)), (x0, y0))
        draw.rectangle((x0, y0, x1, y1), outline=obj.category.outline)
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=_QUALITY[family])
    return buf.getvalue()


def photo_set(family: Family, n: int, seed: int, salt: str) -> list[bytes]:
    """``n`` photo-like JPEGs of ``family`` at the sizes :class:`DemoImages` draws for it,
    with no objects: the benchmarks' realistic images (``salt`` names the set)."""
    images = DemoImages(style="photo")
    rng = random.Random(f"{seed}:{salt}:{family}")
    out = []
    for i in range(n):
        width, height = images.size(rng, family)
        spec = _ImageSpec(
            key=str(i), rel_path=f"{family}/{i}.jpg", width=width, height=height, objects=()
        )
        out.append(render_photo(spec, seed, images, family))
    return out


def _paste_shape(rng: random.Random, img: Image.Image, bank: _Bank) -> None:
    w, h = img.size
    sw = rng.randint(max(4, w // 40), max(8, w // 3))
    sh = max(4, round(sw * rng.uniform(0.4, 1.6)))
    x, y = rng.randint(-sw // 2, w - sw // 2), rng.randint(-sh // 2, h - sh // 2)
    mask = Image.new("L", (sw, sh), 0)
    if rng.random() < 0.6:
        ImageDraw.Draw(mask).ellipse((0, 0, sw - 1, sh - 1), fill=255)
    else:
        corners = [(rng.randrange(sw), rng.randrange(sh)) for _ in range(3)]
        ImageDraw.Draw(mask).polygon(corners, fill=255)
    texture = bank.textures[rng.randrange(BANK_TEXTURES)]
    fill = _crop(rng, texture, bank.side, sw, sh).point(
        _lut(_triples(rng, 0.3, 1.0), _triples(rng, 30, 225))
    )
    img.paste(fill, (x, y), mask)


# ---------------------------------------------------------------------------------------------
# Rendering in worker processes
# ---------------------------------------------------------------------------------------------

_worker_job: tuple[int, DemoImages] | None = None


def _init_worker(seed: int, images: DemoImages) -> None:
    global _worker_job
    _worker_job = (seed, images)
    _texture_bank(seed, images.bank_side)  # built once per worker, before the first image


def _render_to(path: Path, spec: _ImageSpec, family: Family) -> None:
    assert _worker_job is not None, "worker not initialized"
    seed, images = _worker_job
    path.write_bytes(render_photo(spec, seed, images, family))


def default_workers() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


class PhotoRenderer:
    """Writes photo-style images, in ``workers`` processes (0: in this process).

    :meth:`submit` queues an image (at most a few per worker wait, so memory stays flat);
    :meth:`wait` blocks until one file is written, so it can be read back; :meth:`close`
    waits for all of them and re-raises the first error. The bytes of every file are the same
    whatever ``workers`` is: every image depends only on the seed and its own spec. Workers
    are spawned, so a script that writes photo trees needs the usual
    ``if __name__ == "__main__":`` guard.
    """

    def __init__(self, seed: int, images: DemoImages, workers: int | None = None) -> None:
        self._seed, self._images = seed, images
        self._workers = default_workers() if workers is None else workers
        if self._workers < 0:
            raise ValueError(f"workers must be >= 0, got {workers}")
        self._pool: ProcessPoolExecutor | None = None
        self._pending: dict[Path, Future[None]] = {}
        self._order: deque[Path] = deque()

    def submit(self, path: Path, spec: _ImageSpec, family: Family) -> None:
        if self._workers == 0:
            path.write_bytes(render_photo(spec, self._seed, self._images, family))
            return
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                self._workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_init_worker,
                initargs=(self._seed, self._images),
            )
        while len(self._order) >= self._workers * _PENDING_PER_WORKER:
            self.wait(self._order[0])
        self._pending[path] = self._pool.submit(_render_to, path, spec, family)
        self._order.append(path)

    def pending(self, path: Path) -> bool:
        return path in self._pending

    def wait(self, path: Path) -> None:
        future = self._pending.pop(path, None)
        if future is not None:
            self._order.remove(path)
            future.result()

    def close(self, *, cancel: bool = False) -> None:
        """Wait for every queued image (or, with ``cancel``, drop them) and stop the workers."""
        try:
            if not cancel:
                while self._order:
                    self.wait(self._order[0])
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=True, cancel_futures=cancel)
                self._pool = None
