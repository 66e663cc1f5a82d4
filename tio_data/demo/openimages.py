"""OpenImages boxes in the official CSV layout (V6 names, with V7 and V5 variants), on
OpenImages images shared with InViG's folder; rows grouped by label as in the real files.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterator
from typing import Any

from tio_data.core.openimages_classes import tio_classes
from tio_data.demo.bad_records import _reject
from tio_data.demo.scene import CATEGORIES, _Box, _ImageSpec, _Obj, _random_box
from tio_data.demo.sharing import openimages_split
from tio_data.demo.writers import _Run, demo_writer

SOURCE = "openimages"
IMAGE_DIR = "openimages"
OPENIMAGES_IMAGES: dict[str, int] = {"train": 40, "validation": 8, "test": 8}  # x scale
SPLITS = ("train", "validation", "test")
HEADER = (
    "ImageID,Source,LabelName,Confidence,XMin,XMax,YMin,YMax,"
    "IsOccluded,IsTruncated,IsGroupOf,IsDepiction,IsInside"
)
_BOX_FILE = {
    "v6": {
        "train": "oidv6-train-annotations-bbox.csv",
        "validation": "validation-annotations-bbox.csv",
        "test": "test-annotations-bbox.csv",
    },
}
_BOX_FILE["v5"] = _BOX_FILE["v6"] | {"train": "train-annotations-bbox.csv"}
_CLASS_LIST_FILE = {
    "v6": "class-descriptions-boxable.csv",
    "v7": "oidv7-class-descriptions-boxable.csv",
}
_TREES = {  # folder -> (box file names, class list)
    IMAGE_DIR: ("v6", "v6"),
    "variants/openimages-v7": ("v6", "v7"),
    "variants/openimages-v5": ("v5", "v6"),
}

# Label ids of the demo categories (the scene's OpenImages display names), as in the official
# boxable class list (tests/test_openimages_tio_names.py checks them).
LABELS: dict[str, str] = {
    "Person": "/m/01g317",
    "Bicycle": "/m/0199g",
    "Car": "/m/0k4j",
    "Boat": "/m/019jd",
    "Cat": "/m/01yrx",
    "Dog": "/m/0bt9lr",
    "Umbrella": "/m/0hnnb",
    "Kite": "/m/02zt3",
    "Bottle": "/m/04dr76w",
    "Wine glass": "/m/09tvcd",
    "Coffee cup": "/m/02p5f1q",
    "Chair": "/m/01mzpv",
    "Book": "/m/0bt_c3",
    "Teddy bear": "/m/0kmg4",
}
# The V7 variant's names where they differ from the official V5/V6 list: V7 words some
# classes apart (the issue tracker cites Ball (Object)); the other 600 names are the V5 ones
# (the demo has no copy of the real V7 file to take more from).
V7_NAMES: dict[str, str] = {"/m/018xm": "Ball (Object)"}
UNKNOWN_LABEL = "/m/0zzzzz9"  # in no class list
_SOURCES = ("xclick", "freeform", "activemil")
_TINY = (1.9e-05, 4.9e-05, 5.600000000000001e-05, 1.4000000000000001e-05)  # real values


def class_list_rows(release: str) -> list[tuple[str, str]]:
    """(LabelName, DisplayName) of the demo class list, in the release's order: the 601
    boxable classes of the official list (TiO's names), V7's sorted by name."""
    rows = list(tio_classes().items())
    if release == "v7":
        return sorted(((label, V7_NAMES.get(label, name)) for label, name in rows), key=_name)
    return rows


def _name(row: tuple[str, str]) -> str:
    return row[1]


def _class_list_bytes(release: str) -> bytes:
    """The class list file: V6 as the official file is written (no header, CRLF line ends,
    the last line LF: the same 12,011 bytes), V7 with its header and LF line ends."""
    lines = [f"{label},{name}" for label, name in class_list_rows(release)]
    if release == "v7":
        return ("\n".join(["LabelName,DisplayName", *lines]) + "\n").encode()
    return ("\r\n".join(lines) + "\n").encode()


def _coordinate(rng: random.Random, v: float) -> str:
    """A normalized coordinate as a rewritten CSV has it: 6 decimals, sometimes float
    noise (``0.8370000000000001``); a value below 1e-4 comes out in exponent notation."""
    v = round(v, 6)
    if 0 < v < 1 and rng.random() < 0.2:
        v = math.nextafter(v, 2.0 if rng.random() < 0.5 else -1.0)
    return repr(v)


def _box_line(
    rng: random.Random, key: str, label: str, xyxy: tuple[str, str, str, str], flags: str
) -> str:
    x_min, y_min, x_max, y_max = xyxy
    source = rng.choice(_SOURCES)
    return f"{key},{source},{label},1,{x_min},{x_max},{y_min},{y_max},{flags}"


def _flags(rng: random.Random) -> str:
    occluded, truncated = int(rng.random() < 0.4), int(rng.random() < 0.2)
    group, depiction = int(rng.random() < 0.05), int(rng.random() < 0.05)
    return f"{occluded},{truncated},{group},{depiction},0"


def _object_line(rng: random.Random, image: _ImageSpec, obj: _Obj) -> str:
    """The CSV line of one drawn object: its box normalized by the image size. A box on the
    left/top border gets a tiny exponent-notation XMin/YMin instead of 0, as in the real
    files (a few thousandths of a pixel: the drawn box still starts at pixel 0)."""
    x0, y0, x1, y1 = obj.box.xyxy()
    w, h = image.width, image.height
    x_min = repr(rng.choice(_TINY)) if x0 == 0 else _coordinate(rng, x0 / w)
    y_min = repr(rng.choice(_TINY)) if y0 == 0 else _coordinate(rng, y0 / h)
    xyxy = (x_min, y_min, _coordinate(rng, x1 / w), _coordinate(rng, y1 / h))
    return _box_line(rng, image.key, LABELS[obj.category.openimages_name], xyxy, _flags(rng))


class _Images:
    """Image ids and images: ids unique in this tree and never an existing file's."""

    def __init__(self, run: _Run, rng: random.Random) -> None:
        self.run, self.rng = run, rng
        self.used: set[str] = set()
        # InViG's images of each split, reused with a profile's sharing
        self.shared = {s: run.taker(rng, SOURCE, openimages_split(s)) for s in SPLITS}

    def new_key(self) -> str:
        while True:
            key = f"{self.rng.getrandbits(64):016x}"
            taken = key in self.used or any(
                self.run.has_file(f"{IMAGE_DIR}/{s}/{key}.jpg") for s in SPLITS
            )
            if not taken:
                self.used.add(key)
                return key

    def new_image(self, split: str, objects: tuple[_Obj, ...] | None = None) -> _ImageSpec:
        rng = self.rng
        reused = self.shared[split].take() if objects is None else None
        if reused is not None:
            return reused
        width, height = self.run.image_size(rng, "openimages")
        key = self.new_key()
        if objects is None:
            objects = _detection_objects(rng, width, height)
        spec = _ImageSpec(key, f"{split}/{key}.jpg", width, height, objects)
        self.run.write_image(IMAGE_DIR, spec)
        return spec


def _detection_objects(rng: random.Random, width: int, height: int) -> tuple[_Obj, ...]:
    """1-3 categories with 1-3 boxes each, in random order; in ~20% of the images the first
    box touches the left (or top) border."""
    objects: list[_Obj] = []
    for category in rng.sample(CATEGORIES, rng.randint(1, 3)):
        for _ in range(rng.randint(1, 3)):
            objects.append(_Obj(len(objects), category, _random_box(rng, width, height)))
    rng.shuffle(objects)
    if rng.random() < 0.2:
        b = objects[0].box
        moved = (
            _Box(0, b.y, b.w, b.h, b.integral)
            if rng.random() < 0.6
            else _Box(b.x, 0, b.w, b.h, b.integral)
        )
        objects[0] = _Obj(objects[0].id, objects[0].category, moved)
    return tuple(objects)


def _split_lines(
    rng: random.Random, images: _Images, split: str, n: int
) -> tuple[list[str], list[_ImageSpec]]:
    """The good lines of one split, grouped by label like the real files (images scattered)."""
    specs = [images.new_image(split) for _ in range(n)]
    keyed: list[tuple[str, float, str]] = []
    for spec in specs:
        for obj in spec.objects:
            line = _object_line(rng, spec, obj)
            keyed.append((LABELS[obj.category.openimages_name], rng.random(), line))
    keyed.sort()
    return [line for _, _, line in keyed], specs


@demo_writer("openimages", order=6, folders=("openimages",))
def write_openimages(
    run: _Run, scale: int, bad_records: bool, rejects: list[dict[str, Any]]
) -> dict[str, int]:
    """Every OpenImages file; returns good images per split.

    Layout written (``run.root`` relative)::

        openimages/oidv6-train-annotations-bbox.csv    the boxes (V6 names), not sorted by ImageID
        openimages/validation-annotations-bbox.csv
        openimages/test-annotations-bbox.csv
        openimages/class-descriptions-boxable.csv      V6 class list: no header, label-id order
        openimages/{train,validation,test}/{ImageID}.jpg
        variants/openimages-v7/                        the same boxes; oidv7-class-descriptions-
                                                       boxable.csv (header, sorted by name,
                                                       disambiguated names such as Ball (Object))
        variants/openimages-v5/                        the same boxes, the train file under its
                                                       V4/V5 name train-annotations-bbox.csv

    The CSVs sit beside the image folders, as in a download of the release (the recipe's
    ``path: openimages``, images default ``openimages``). Every variant holds the same good
    rows in the same order, and every category a box uses has the same display name in both
    class lists, so all three give the same records.

    What the files have, as the real ones do: rows grouped by label (an image's rows scattered
    through the file), normalized coordinates in the order ``XMin, XMax, YMin, YMax`` rounded to
    6 decimals, some with the float noise of a pandas rewrite (``0.8370000000000001``), boxes
    touching the left or top border written in exponent notation (``1.9e-05``), ``Source`` among
    ``xclick``/``freeform``/``activemil``, and the five flag columns. Images have 1-3 categories
    with 1-3 boxes each, drawn exactly at their boxes (:mod:`tio_data.demo.scene`).

    Image ids never collide with InViG's (both write ``openimages/{split}/``): an id whose file
    already exists in any split is never handed out, and both draw 64-bit ids from their own seeded
    streams.
    """
    rng = random.Random(f"{run.seed}:openimages")
    images = _Images(run, rng)
    lines: dict[str, list[str]] = {}
    records: dict[str, int] = {}
    train_specs: list[_ImageSpec] = []
    for split in SPLITS:
        n = run.n(f"{SOURCE}/{split}", OPENIMAGES_IMAGES[split] * scale)
        lines[split], specs = _split_lines(rng, images, split, n)
        records[f"{SOURCE}/{split}"] = len(specs)
        if split == "train":
            train_specs = specs
    for folder, (names, release) in _TREES.items():
        if not run.variants and folder != IMAGE_DIR:
            continue
        for split in SPLITS:
            text = "\n".join([HEADER, *lines[split]]) + "\n"
            run.path(f"{folder}/{_BOX_FILE[names][split]}").write_text(text, encoding="utf-8")
        run.path(f"{folder}/{_CLASS_LIST_FILE[release]}").write_bytes(_class_list_bytes(release))
    if bad_records:
        rel = f"{IMAGE_DIR}/{_BOX_FILE['v6']['train']}"
        first_line = 2 + len(lines["train"])  # line 1 is the header
        planted = list(_plant(rng, images, train_specs[0]))
        with (run.root / rel).open("a", encoding="utf-8") as fh:
            for i, (reason, line) in enumerate(planted):
                fh.write(line + "\n")
                if reason is not None:
                    rejects.append(_reject(SOURCE, rel, reason, line=first_line + i))
    return records


def _valid_box(rng: random.Random, image: _ImageSpec) -> tuple[str, str, str, str]:
    x0, y0, x1, y1 = image.objects[0].box.xyxy()
    w, h = image.width, image.height
    return tuple(_coordinate(rng, v) for v in (x0 / w, y0 / h, x1 / w, y1 / h))  # type: ignore[return-value]


def _plant(
    rng: random.Random, images: _Images, image: _ImageSpec
) -> Iterator[tuple[str | None, str]]:
    """(expected reject reason or None, line) of each planted line, in file order.

    Rows on a good train image (its record keeps its good boxes), then images of their own:
    one whose file does not exist (two rows, one reject at the first), one whose only box
    quantizes to no region (a new image file, drawn without objects: a box that narrow
    covers no pixel).

    With ``bad_records``, rows planted after the good rows of the primary train CSV (see
    :func:`_plant`), each with the reject the build must report at its line; besides them a blank
    line (counter ``csv/blank_lines``) and a degenerate box on a good image (dropped, counter
    ``box_dropped/box_degenerate``), which are not rejects.
    """
    key, person = image.key, LABELS["Person"]
    box = _valid_box(rng, image)
    flags = "0,0,0,0,0"
    yield "record_invalid", f"{key},xclick,{person},1,0.1,0.5"  # fields missing
    yield None, ""  # a blank line: not a row (csv/blank_lines)
    yield "label_unknown", _box_line(rng, key, UNKNOWN_LABEL, box, flags)
    yield "box_inverted", _box_line(rng, key, person, ("0.6", box[1], "0.4", box[3]), flags)
    yield "box_malformed", _box_line(rng, key, person, ("0.3x", box[1], box[2], box[3]), flags)
    yield "box_outside_image", _box_line(rng, key, person, (box[0], box[1], "1.25", box[3]), flags)
    yield "box_nan", _box_line(rng, key, person, ("nan", box[1], box[2], box[3]), flags)
    degenerate = ("0.5", box[1], "0.5002", box[3])  # one bin wide: dropped, counted
    yield None, _box_line(rng, key, person, degenerate, flags)
    yield "image_id_malformed", _box_line(rng, "not-an-image-id", person, box, flags)
    missing = images.new_key()  # no file is written for it
    yield "image_missing", _box_line(rng, missing, person, box, flags)
    yield None, _box_line(rng, missing, person, box, flags)  # same image: one reject
    tiny = images.new_image("train", objects=())
    yield "box_degenerate", _box_line(rng, tiny.key, person, degenerate, flags)
