"""COCO instances adapter: COCO's official annotation files, one
:class:`~tio_data.core.schema.Detection` per image (every annotated box with its category),
for the existence question (``coco_existence``). Only the train files are read unless the
``files`` option names others: a val file would make every COCO val photo an evaluation
image and remove it from the other sources' training data.
"""

from __future__ import annotations

import math
import re
from array import array
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np

from tio_data.adapters import register
from tio_data.adapters.base import (
    Adapter,
    ImagePeek,
    InputFile,
    ReadContext,
    RecordError,
    SourceNotFoundError,
    pixel_size,
    verified_image,
)
from tio_data.adapters.image_collections import COCO, coco_file_name
from tio_data.adapters.source_info import SourceInfo
from tio_data.core.boxes import BoxError, check_box_renders, coco_xywh_to_xyxy
from tio_data.core.image_ids import global_image_id, id_in_file_name, lenient_global_id
from tio_data.core.schema import Detection, ObjectAnn, Provenance, Reject
from tio_data.core.text import TextError, clean_text
from tio_data.errors import TioDataError
from tio_data.io.json_documents import BadJsonItem, JsonItem, iter_json_items
from tio_data.io.readers import BadItem

FILE_RE = re.compile(r"^instances_(train|val)(2014|2017)\.json$")
SPLITS = {"train": "train", "val": "validation"}
ARRAYS = ("images.item", "annotations.item", "categories.item")
_NAN = float("nan")


def image_relative_path(split: str, year: str, image_id: int) -> str:
    """The official image file of an image id, relative to the image root."""
    return coco_file_name(f"{split}{year}", image_id)


def _int(value: object) -> int | None:
    """A COCO id: a non-negative integer (not a bool), else None."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 0 or value >= 2**63:
        return None
    return value


@dataclass
class _Annotations:
    """What one pass keeps of a file, compactly, in typed arrays.

    A file is one scan task and one streaming pass over the document
    (:func:`~tio_data.io.json_documents.iter_json_items` on ``images.item``,
    ``annotations.item`` and ``categories.item`` at once; never ``json.load``: the train
    files are hundreds of MB, mostly segmentations, which are never kept). Annotations are
    not grouped by image in the file, so the pass keeps per annotation its position, id,
    image id, category id and box (7 x 8 bytes) and per image its position, id and size,
    and groups them by image after the pass (a stable argsort by image id). The categories
    come last in the official files, which is why no record is made before the pass ends.
    """

    ann_row: array = field(default_factory=lambda: array("q"))  # index in annotations
    ann_id: array = field(default_factory=lambda: array("q"))  # -1: none
    image_id: array = field(default_factory=lambda: array("q"))
    category_id: array = field(default_factory=lambda: array("q"))  # -1: not an id
    box: array = field(default_factory=lambda: array("d"))  # COCO xywh pixels; NaN: malformed
    image_row: dict[int, int] = field(default_factory=dict)  # image id -> index in images
    image_size: dict[int, tuple[int, int] | RecordError] = field(default_factory=dict)
    categories: dict[int, str] = field(default_factory=dict)  # id -> cleaned name
    # (row, error, the image's global id when a lenient reading still tells it)
    bad_images: list[tuple[int, RecordError, str | None]] = field(default_factory=list)
    damage: str | None = None  # why not every annotation could be read


@register
class CocoInstancesAdapter(Adapter):
    """COCO ``instances_*.json`` -> one :class:`Detection` per image, every box with its category.

    Layout read (the recipe's ``path``; images under ``images``, default ``coco``)::

        {path}/instances_train2014.json   or instances_train2017.json
        {path}/instances_val2014.json     or instances_val2017.json   (only if ``files`` names it)
        {images}/train2014/COCO_train2014_%012d.jpg   {images}/val2014/COCO_val2014_%012d.jpg
        {images}/train2017/%012d.jpg                  {images}/val2017/%012d.jpg

    A file is one JSON document {``images`` [{``id``, ``width``, ``height``, ...}],
    ``annotations`` [{``id``, ``image_id``, ``category_id``, ``bbox`` COCO ``[x, y, w, h]``
    pixels, ``iscrowd``, ``segmentation``, ...}], ``categories`` [{``id``, ``name``, ...}]}.
    The image file name is built from the image id and the file's split and year (as RefCOCO's
    adapter does); ``file_name`` is not trusted as a path.

    **Only the train files by default** (option ``files``). Every split of a recipe other than
    its train split is an evaluation split, whose images are kept out of training *from every
    source*. Reading ``instances_val2014.json`` would therefore make every COCO val2014 photo
    an evaluation image and remove it from VisDial's and GuessWhat?!'s training data (both
    train on val2014 photos). So by default only ``instances_train{2014,2017}.json`` are read;
    name the files to read explicitly (``files: [instances_train2017.json,
    instances_val2017.json]``) only when that exclusion is what you want. One year at a time:
    train2017 holds train2014 and most of val2014, so two years would give each photo twice.

    Decisions:

    * **Crowd boxes are kept** (``iscrowd: 1``, counted as ``boxes/iscrowd``): a crowd box is
      the region of several instances of its category, so its category is in the image;
      dropping it would let the existence question answer "no" about a crowd of people.
    * **An image with a bad annotation is rejected whole** (the reason is the annotation's, the
      detail names it): a record that silently lost a box could lose its category, and the
      existence question would then draw it as absent. The same holds for a box that
      quantizes to no region (``box_degenerate``) and an unknown ``category_id``
      (``label_unknown``).
    * A document that cannot be read to its end, or whose annotations could not all be read
      (an annotation over ``limits.max_record_bytes``), rejects every image of the file as
      ``file_unreadable`` for the same reason (besides the bad item's own reject). A bad entry
      of ``images`` (``width: 1e400``, a lone surrogate, over the size limit) is that entry's
      reject only (its image still named when its id can be read); its annotations then
      belong to no image entry (``image_info_missing``).

    Accounting: every entry of ``images`` is a record or a reject (at ``row`` = its index in
    ``images``), and so is every annotation that belongs to no image entry (at ``row`` = its
    index in ``annotations``; the detail says ``annotations[k]``). So a file's read count is
    its image entries plus its orphan annotations (plus bad items). Reject reasons besides the
    shared ones (image, box, text): ``image_info_missing`` (an annotation whose ``image_id`` is
    not in ``images``), ``objects_empty`` (an image entry without annotations),
    ``label_unknown``, ``duplicate_record`` (an image id listed twice: the later entry),
    ``record_invalid`` (an entry without a usable id, size or ``bbox``), ``file_unreadable``.
    """

    name = "coco_instances"
    kind = "detection"
    info = SourceInfo(
        tasks=("coco_existence",),
        image_collections=("coco",),
        references={"coco_instances": COCO},
        paper_rows={},  # not in TiO's mixture: an extra source of existence questions
    )
    default_images = "coco"

    @classmethod
    def option_defaults(cls) -> dict[str, Any]:
        # files: the instances files to read (names in the folder); None: the train files
        # found. A val file makes every one of its images an evaluation image of the build.
        return {"files": None}

    def _names(self) -> list[str]:
        files = self.options["files"]
        present = sorted(
            p.name for p in self.root.iterdir() if p.is_file() and FILE_RE.match(p.name)
        )
        if files is None:
            return [n for n in present if n.startswith("instances_train")]
        if not isinstance(files, list) or not all(isinstance(n, str) for n in files):
            raise TioDataError(f"source {self.source!r}: option files must be a list of names")
        for n in files:
            if not FILE_RE.match(n):
                raise TioDataError(
                    f"source {self.source!r}: option files: {n!r} is not an instances file "
                    "name (instances_{train,val}{2014,2017}.json)"
                )
            if n not in present:
                raise SourceNotFoundError(f"source {self.source!r}: {self.root / n} not found")
        return sorted(set(files))

    def discover(self) -> list[InputFile]:
        self._require_root()
        files = []
        for n in self._names():
            m = FILE_RE.match(n)
            assert m is not None  # _names keeps matching names only
            path = self.root / n
            files.append(InputFile(SPLITS[m.group(1)], path, self.rel(path), f"coco{m.group(2)}"))
        if not files:
            raise SourceNotFoundError(
                f"source {self.source!r}: no instances_train2014.json or "
                f"instances_train2017.json in {self.root} (option files names others)"
            )
        self._require_one_layout(files)
        self._require_image_root()
        return sorted(files, key=lambda f: f.rel)

    def vocabulary(self) -> tuple[str, ...]:
        """The categories a negative may name: the category names of the files read, sorted.
        It streams each file once more, reading only ``categories``: a second full parse at
        write time."""
        names: set[str] = set()
        counters: Counter[str] = Counter()
        for f in self.discover():
            for item in iter_json_items(f.path, "categories.item", name=f.rel):
                if isinstance(item, JsonItem) and isinstance(item.value, dict):
                    name = _category_name(item.value, counters)
                    if name is not None:
                        names.add(name)
        return tuple(sorted(names))

    # ----------------------------------------------------------------- reading

    def read(self, f: InputFile, ctx: ReadContext) -> Iterator[Detection | Reject]:
        year = f.layout.removeprefix("coco")
        split = "train" if f.split == "train" else "val"
        table = _Annotations()
        limit = ctx.limits.max_record_bytes
        for item in iter_json_items(f.path, ARRAYS, max_item_bytes=limit, name=f.rel):
            if isinstance(item, BadJsonItem) and item.prefix == "images.item":
                # that image entry's reject (its annotations then have no image: each is
                # image_info_missing); its image still known when its id could be read
                peek = partial(self._bad_entry_peek, item.value, split, year)
                yield self.reject_bad(f, item, ctx, peek=peek)
            elif isinstance(item, BadItem):  # an annotation or category, or the document
                yield self.reject_bad(f, item)
                table.damage = table.damage or f"{item.reason}: {item.detail}"
            else:
                _keep(table, item, ctx.counters)
        for row, err, known in table.bad_images:
            prov = Provenance(file=f.rel, row=row)
            peek = None if known is None else partial(self._known_peek, known, split, year)
            yield self.guarded(f, prov, None, partial(_raise, err), ctx, peek=peek)
        order = np.argsort(np.frombuffer(table.image_id, dtype=np.int64), kind="stable")
        sorted_ids = np.frombuffer(table.image_id, dtype=np.int64)[order]
        for image_id, row in table.image_row.items():  # in images order
            # both ends by side, never image_id + 1: 2**63 - 1 + 1 is not an int64
            lo = int(np.searchsorted(sorted_ids, image_id, side="left"))
            hi = int(np.searchsorted(sorted_ids, image_id, side="right"))
            prov = Provenance(file=f.rel, row=row)
            rel = image_relative_path(split, year, image_id)
            make = partial(self._detection, f, ctx, table, image_id, order[lo:hi], rel, prov)
            peek = partial(self._image_peek, image_id, rel)
            yield self.guarded(f, prov, image_id, make, ctx, peek=peek)
        for k in np.flatnonzero(~np.isin(sorted_ids, list(table.image_row))):
            a = int(order[k])
            image_id = table.image_id[a]
            err = RecordError(
                "image_info_missing",
                f"annotations[{table.ann_row[a]}] names image_id {image_id}, which is not "
                "in images",
            )
            prov = Provenance(file=f.rel, row=table.ann_row[a])
            peek = partial(self._image_peek, image_id, image_relative_path(split, year, image_id))
            yield self.guarded(f, prov, image_id, partial(_raise, err), ctx, peek=peek)

    def _bad_entry_peek(self, entry: Any, split: str, year: str) -> ImagePeek:
        """The image of an entry the reader refused (a number or a text), read as
        leniently as an entry rejected for its id."""
        known = _lenient_id(entry, "id", "file_name")
        return ImagePeek() if known is None else self._known_peek(known, split, year)

    def _image_peek(self, image_id: int, rel: str) -> ImagePeek:
        return ImagePeek.of(lambda: global_image_id("coco", image_id), lambda: self.image_file(rel))

    def _known_peek(self, global_id: str, split: str, year: str) -> ImagePeek:
        """The image of an entry rejected for its id, known from a lenient reading."""
        rel = image_relative_path(split, year, int(global_id.partition(".")[2]))
        return ImagePeek.of(lambda: global_id, lambda: self.image_file(rel))

    def _detection(
        self,
        f: InputFile,
        ctx: ReadContext,
        table: _Annotations,
        image_id: int,
        anns: np.ndarray,
        rel: str,
        prov: Provenance,
    ) -> Detection:
        if table.damage is not None:
            raise RecordError(
                "file_unreadable",
                f"the annotations could not all be read ({table.damage}), so this image's "
                "categories may be incomplete",
            )
        size = table.image_size[image_id]
        if isinstance(size, RecordError):
            raise size
        if len(anns) == 0:
            raise RecordError("objects_empty", f"image {image_id} has no annotations")
        image = verified_image(
            ctx,
            global_id=global_image_id("coco", image_id),
            path=self.image_file(rel),
            annotated_size=size,
        )
        objects: list[ObjectAnn] = []
        for a in (int(i) for i in anns):
            row, ann_id = table.ann_row[a], table.ann_id[a]
            what = f"annotations[{row}] (id {ann_id})"
            category = table.categories.get(table.category_id[a])
            if category is None:
                raise RecordError(
                    "label_unknown",
                    f"{what}: category_id {table.category_id[a]} is not in categories",
                )
            xywh = table.box[4 * a : 4 * a + 4]
            if any(math.isnan(v) for v in xywh):
                raise RecordError("box_malformed", f"{what}: bbox is not four numbers")
            try:
                box = image.box(coco_xywh_to_xyxy(xywh))  # pixel xyxy, stored image's frame
                check_box_renders(box, *image.size)
            except BoxError as err:
                raise RecordError(err.code, f"{what}: {err}") from None
            object_id = str(ann_id) if ann_id >= 0 else f"annotations[{row}]"
            objects.append(ObjectAnn(id=object_id, category=category, box=box))
        return Detection(
            source=self.source,
            split=f.split,
            record_id=str(image_id),
            image=image.ref,
            objects=objects,
            provenance=prov,
        )


def _keep(table: _Annotations, item: JsonItem, counters: Counter[str]) -> None:
    """Copy what the records need from one item of the pass; drop the rest."""
    value = item.value
    if item.prefix == "categories.item":
        key = _int(value.get("id")) if isinstance(value, dict) else None
        name = _category_name(value, counters) if isinstance(value, dict) else None
        if key is None or name is None:
            counters["instances/categories_invalid"] += 1
        elif key in table.categories:
            counters["instances/categories_duplicate_id"] += 1
        else:
            table.categories[key] = name
        return
    if item.prefix == "images.item":
        key = _int(value.get("id")) if isinstance(value, dict) else None
        if key is None:
            err = RecordError("record_invalid", f"images[{item.index}] has no integer id")
            known = _lenient_id(value, "id", "file_name")
            table.bad_images.append((item.index, err, known))
        elif key in table.image_row:
            err = RecordError(
                "duplicate_record",
                f"image id {key} is already listed at images[{table.image_row[key]}]",
            )
            table.bad_images.append((item.index, err, f"coco.{key}"))
        else:
            table.image_row[key] = item.index
            table.image_size[key] = _size(value)
        return
    image_id = _int(value.get("image_id")) if isinstance(value, dict) else None
    if image_id is None:
        err = RecordError("record_invalid", f"annotations[{item.index}] has no integer image_id")
        # no image to give it to: its own reject, on the image a lenient reading finds
        table.bad_images.append((item.index, err, _lenient_id(value, "image_id", None)))
        return
    box = _xywh(value.get("bbox"))
    if value.get("iscrowd") == 1:
        counters["boxes/iscrowd"] += 1
    category_id = _int(value.get("category_id"))
    ann_id = _int(value.get("id"))
    table.ann_row.append(item.index)
    table.ann_id.append(-1 if ann_id is None else ann_id)
    table.image_id.append(image_id)
    table.category_id.append(-1 if category_id is None else category_id)
    table.box.extend(box)


def _lenient_id(value: object, key: str, file_name: str | None) -> str | None:
    """The global id an entry rejected for its id still tells: the id read leniently
    (``5.0`` is 5), else the number of its ``file_name``; None when neither does."""
    if not isinstance(value, dict):
        return None
    ways = [lambda: lenient_global_id("coco", value.get(key))]
    if file_name is not None:
        ways.append(lambda: id_in_file_name("coco", value.get(file_name)))
    return ImagePeek.of(ways).global_id


def _xywh(bbox: object) -> list[float]:
    """A COCO ``[x, y, w, h]`` (pixels) as four floats; four NaN when it is not four numbers
    (inf stays inf, for the box check to reject)."""
    if not isinstance(bbox, list) or len(bbox) != 4:
        return [_NAN] * 4
    out = []
    for v in bbox:
        if isinstance(v, bool) or not isinstance(v, int | float):
            return [_NAN] * 4
        try:
            out.append(float(v))
        except OverflowError:  # an integer beyond float range
            out.append(math.inf)
    return out


def _size(value: dict[str, Any]) -> tuple[int, int] | RecordError:
    try:
        return pixel_size(value["width"]), pixel_size(value["height"])
    except RecordError as err:
        return err
    except KeyError as err:
        return RecordError("record_invalid", f"image entry without {err.args[0]!r}")


def _category_name(value: dict[str, Any], counters: Counter[str]) -> str | None:
    name = value.get("name")
    if not isinstance(name, str) or not name.strip():
        return None
    try:
        return clean_text(name.strip(), field="category", counters=counters)
    except TextError:
        return None


def _raise(exc: Exception) -> Any:
    raise exc
