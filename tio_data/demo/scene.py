"""Demo scenes: object categories, boxes, objects and image specs, and their rendering. An
image is first an :class:`_ImageSpec` (boxes in hundredths of a pixel), drawn by
:func:`_render` from an RNG of its own, so pixels do not depend on the order in which
images are generated; also the id sequences and how records are grouped onto images.
"""

from __future__ import annotations

import io
import random
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

_REUSE_FRACTION = 0.1  # share of evaluation records placed on a training image
_POOL_EVERY = 4  # every 4th training image is kept as a reuse candidate (bounded memory)
_JPEG_QUALITY = 90


@dataclass(frozen=True)
class Category:
    """An object category with its COCO id, its OpenImages display name and its drawing colour."""

    name: str
    coco_id: int
    openimages_name: str
    colour: tuple[int, int, int]

    @property
    def outline(self) -> tuple[int, int, int]:
        """The darker 1 px outline, so adjacent same-category boxes stay distinguishable."""
        r, g, b = self.colour
        return (r * 3 // 5, g * 3 // 5, b * 3 // 5)


# Colours are far apart so a JPEG-decoded box centre maps back to its category unambiguously.
CATEGORIES: tuple[Category, ...] = (
    Category("person", 1, "Person", (230, 25, 75)),
    Category("bicycle", 2, "Bicycle", (0, 130, 200)),
    Category("car", 3, "Car", (255, 225, 25)),
    Category("boat", 9, "Boat", (60, 180, 75)),
    Category("cat", 17, "Cat", (245, 130, 48)),
    Category("dog", 18, "Dog", (145, 30, 180)),
    Category("umbrella", 28, "Umbrella", (70, 240, 240)),
    Category("kite", 38, "Kite", (240, 50, 230)),
    Category("bottle", 44, "Bottle", (0, 0, 128)),
    Category("wine glass", 46, "Wine glass", (128, 0, 0)),
    Category("cup", 47, "Coffee cup", (255, 255, 255)),
    Category("chair", 62, "Chair", (40, 40, 40)),
    Category("book", 84, "Book", (128, 128, 0)),
    Category("teddy bear", 88, "Teddy bear", (170, 110, 40)),
)

_BY_NAME = {c.name: c for c in CATEGORIES} | {c.openimages_name.lower(): c for c in CATEGORIES}


def category_colour(name: str) -> tuple[int, int, int]:
    """Fill colour of a category given its COCO or OpenImages name, for checks on the images."""
    return _BY_NAME[name.lower()].colour


def _px(centi: int, integral: bool) -> int | float:
    """A coordinate in hundredths of a pixel as the int or 2-decimal float the files carry."""
    return centi // 100 if integral else centi / 100


@dataclass(frozen=True)
class _Box:
    """A box kept in hundredths of a pixel, so that x + w prints without float noise."""

    x: int
    y: int
    w: int
    h: int
    integral: bool

    def xywh(self) -> list[int | float]:
        return [_px(v, self.integral) for v in (self.x, self.y, self.w, self.h)]

    def xyxy(self) -> list[float]:
        corners = (self.x, self.y, self.x + self.w, self.y + self.h)
        return [float(_px(v, self.integral)) for v in corners]

    def polygon(self) -> list[int | float]:
        x0, y0, x1, y1 = self.x, self.y, self.x + self.w, self.y + self.h
        return [_px(v, self.integral) for v in (x0, y0, x1, y0, x1, y1, x0, y1)]

    @property
    def area(self) -> float:
        return self.w * self.h / 10_000

    @property
    def centre(self) -> tuple[float, float]:
        return ((self.x + self.w / 2) / 100, (self.y + self.h / 2) / 100)

    def pixel_rect(self) -> tuple[int, int, int, int]:
        """Inclusive pixel rectangle covered by the box: round(x) .. round(x + w) - 1."""
        x0, y0 = (self.x + 50) // 100, (self.y + 50) // 100
        x1, y1 = (self.x + self.w + 50) // 100 - 1, (self.y + self.h + 50) // 100 - 1
        return (x0, y0, x1, y1)


@dataclass(frozen=True)
class _Obj:
    id: int
    category: Category
    box: _Box


@dataclass(frozen=True)
class _ImageSpec:
    """One image: where it lives (relative to its source root), its size and its objects."""

    key: str  # COCO image id as text, or the OpenImages hex16 id
    rel_path: str  # e.g. "train2014/COCO_train2014_000000175527.jpg" or "train/0ceb....jpg"
    width: int
    height: int
    objects: tuple[_Obj, ...]
    png: bool = False
    flickr_url: str = ""

    @property
    def file_name(self) -> str:
        return self.rel_path.rsplit("/", 1)[-1]


class _Ids:
    """Increasing ids with random gaps: unique without remembering what was handed out."""

    def __init__(self, rng: random.Random, start: int, max_gap: int) -> None:
        self._rng, self._next, self._max_gap = rng, start, max_gap

    def next(self) -> int:
        value = self._next
        self._next += self._rng.randint(1, self._max_gap)
        return value


def _random_box(rng: random.Random, width: int, height: int) -> _Box:
    """A box strictly inside the image, at least 8 px a side (area >= 64 px²)."""
    integral = rng.random() < 0.3
    max_w, max_h = int(width * 0.6), int(height * 0.6)
    if integral:
        w, h = rng.randint(8, max_w), rng.randint(8, max_h)
        x, y = rng.randint(1, width - 1 - w), rng.randint(1, height - 1 - h)
        return _Box(x * 100, y * 100, w * 100, h * 100, True)
    w, h = rng.randint(800, max_w * 100), rng.randint(800, max_h * 100)
    x = rng.randint(100, (width - 1) * 100 - w)
    y = rng.randint(100, (height - 1) * 100 - h)
    return _Box(x, y, w, h, False)


def _random_objects(
    rng: random.Random, width: int, height: int, ids: _Ids | None
) -> tuple[_Obj, ...]:
    """2-6 objects; COCO objects take globally unique ids, OpenImages ones their index."""
    n = rng.randint(2, 6)
    return tuple(
        _Obj(ids.next() if ids else i, rng.choice(CATEGORIES), _random_box(rng, width, height))
        for i in range(n)
    )


def _random_size(rng: random.Random) -> tuple[int, int]:
    return rng.randint(96, 256), rng.randint(72, 192)


def _render(spec: _ImageSpec, seed: int) -> bytes:
    """Encode the image of ``spec``; its own RNG keeps pixels independent of generation order."""
    rng = random.Random(f"{seed}:pixels:{spec.rel_path}")
    img = _background(rng, spec.width, spec.height)
    draw = ImageDraw.Draw(img)
    for obj in sorted(spec.objects, key=lambda o: -o.box.area):
        draw.rectangle(obj.box.pixel_rect(), fill=obj.category.colour, outline=obj.category.outline)
    buf = io.BytesIO()
    if spec.png:
        img.save(buf, format="PNG")
    else:
        img.save(buf, format="JPEG", quality=_JPEG_QUALITY)
    return buf.getvalue()


def _background(rng: random.Random, width: int, height: int) -> Image.Image:
    """A solid colour or a horizontal/vertical two-colour gradient."""
    c1 = np.array([rng.randint(60, 200) for _ in range(3)], dtype=np.float32)
    if rng.random() < 0.4:
        return Image.new("RGB", (width, height), tuple(int(v) for v in c1))
    c2 = np.array([rng.randint(60, 200) for _ in range(3)], dtype=np.float32)
    horizontal = rng.random() < 0.5
    t = np.linspace(0.0, 1.0, width if horizontal else height, dtype=np.float32)
    line = c1[None, :] * (1 - t[:, None]) + c2[None, :] * t[:, None]
    if horizontal:
        arr = np.broadcast_to(line[None, :, :], (height, width, 3))
    else:
        arr = np.broadcast_to(line[:, None, :], (height, width, 3))
    return Image.fromarray(np.ascontiguousarray(arr.round().astype(np.uint8)), "RGB")


def _side(image: _ImageSpec, obj: _Obj) -> str:
    return "left" if obj.box.centre[0] < image.width / 2 else "right"


def _nearest_other(image: _ImageSpec, obj: _Obj) -> _Obj:
    cx, cy = obj.box.centre

    def dist(o: _Obj) -> float:
        ox, oy = o.box.centre
        return (ox - cx) ** 2 + (oy - cy) ** 2

    return min((o for o in image.objects if o is not obj), key=dist)


def _group_plan(rng: random.Random, n: int, n_reuse: int, max_group: int) -> list[tuple[bool, int]]:
    """(reuses a training image, number of records) per image; sizes add up to exactly n."""
    plan: list[tuple[bool, int]] = []
    left = n - n_reuse
    while left > 0:
        size = min(left, rng.randint(1, max_group))
        plan.append((False, size))
        left -= size
    for _ in range(n_reuse):
        plan.insert(rng.randint(0, len(plan)), (True, 1))
    return plan


def _pick_targets(rng: random.Random, objects: tuple[_Obj, ...], k: int) -> list[_Obj]:
    """k targets, distinct while the image has enough objects."""
    order = rng.sample(objects, len(objects))
    return [order[i % len(order)] for i in range(k)]
