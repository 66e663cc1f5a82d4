"""OpenImages boxes adapter: the V4-V7 box CSVs and a boxable class list, one
:class:`~tio_data.core.schema.Detection` per image. The CSVs are big and not sorted by
image, so each is split into parallel scan tasks by a hash bucket of the ImageID, each
reading the file in blocks of whole lines with memory bounded by its bucket.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import polars as pl

from tio_data.adapters import register
from tio_data.adapters.base import (
    Adapter,
    ImagePeek,
    InputFile,
    ReadContext,
    RecordError,
    SourceNotFoundError,
    verified_image,
)
from tio_data.adapters.image_collections import OPENIMAGES
from tio_data.adapters.source_info import SourceInfo
from tio_data.config.recipe import SourceSpec
from tio_data.core.boxes import (
    BoxError,
    check_box_renders,
    clamp_normalized,
    openimages_to_pixel,
    orient_box,
    validate_pixel_box,
)
from tio_data.core.image_ids import ImageIdError, global_image_id
from tio_data.core.openimages_classes import tio_classes, tio_names
from tio_data.core.paper import PaperRow
from tio_data.core.schema import Detection, ObjectAnn, Provenance, Reject
from tio_data.core.text import TextError, clean_text, safe_detail
from tio_data.errors import TioDataError
from tio_data.io.json_documents import iter_json_items
from tio_data.io.readers import BadItem, LineBlock, iter_line_blocks, strip_utf8_bom
from tio_data.io.safe_io import open_regular, read_regular, regular_file_problem

# Box CSVs per split, in the names the releases used (one split: one of them).
BOX_FILES: dict[str, tuple[str, ...]] = {
    "train": ("oidv6-train-annotations-bbox.csv", "train-annotations-bbox.csv"),
    "validation": ("validation-annotations-bbox.csv",),
    "test": ("test-annotations-bbox.csv",),
}
CLASS_LISTS: dict[str, str] = {  # file name -> release
    "class-descriptions-boxable.csv": "v6",
    "oidv7-class-descriptions-boxable.csv": "v7",
}
COORDINATES = ("XMin", "XMax", "YMin", "YMax")  # the CSV's order
REQUIRED_COLUMNS = ("ImageID", "LabelName", *COORDINATES)
FLAG_COLUMNS = ("IsOccluded", "IsTruncated", "IsGroupOf", "IsDepiction", "IsInside")
ABSENT_CATEGORIES = ("tio", "class_list")  # option absent_categories: where absents come from

_MIB = 1 << 20
_MAX_CLASS_LIST_BYTES = 16 * _MIB  # the real list is 20 KB
_MAX_ID_LIST_BYTES = 256 * _MIB
_MAX_HEADER_BYTES = 64 * 1024
_SLICE_ROWS = 8192  # rows converted to Python at a time
_LAYOUT_RE = re.compile(r"^classes-(v6|v7)/bucket-(\d+)-of-(\d+)$")
_HEX16_RE = re.compile(rb"^[0-9a-f]{16}$")
_LABEL_RE = re.compile(r"^/[a-z]/[0-9a-z_]{1,32}$")  # /m/0199g, /g/11bc5fvx3g


class OpenImagesSetupError(TioDataError):
    """A class list, image-id list or option that cannot be used (a set-up mistake)."""


# --------------------------------------------------------------------------- class list


@dataclass(frozen=True)
class ClassList:
    release: str  # "v6" (no header) or "v7" (header)
    names: dict[str, str]  # LabelName -> DisplayName (cleaned)

    def vocabulary(self) -> tuple[str, ...]:
        """The boxable display names, sorted: the absent categories with the adapter's
        ``absent_categories: class_list`` (the default, ``tio``, draws from TiO's fixed
        list, :mod:`tio_data.core.openimages_classes`, which is the V5/V6 list's names)."""
        return tuple(sorted(set(self.names.values())))


def read_class_list(path: Path, release: str) -> ClassList:
    """A boxable class list: ``LabelName,DisplayName`` rows, with the V7 header or without
    (V4-V6), a UTF-8 BOM dropped. Small (601 rows), so read whole (at most 16 MiB: a huge
    line or a zero-filled tail is a file too large), with the csv module (names may be
    quoted). A set-up file: any bad row is an error naming the row, never quoting it."""
    try:
        data = strip_utf8_bom(read_regular(path, max_bytes=_MAX_CLASS_LIST_BYTES))
    except OSError as exc:
        raise OpenImagesSetupError(f"class list {path}: cannot be read ({exc})") from None
    if b"\0" in data:
        row = data.count(b"\n", 0, data.index(b"\0")) + 1
        raise OpenImagesSetupError(
            f"class list {path}: row {row} holds NUL bytes (binary data, e.g. a partial "
            "download's zero-filled tail)"
        )
    text = data.decode("utf-8", errors="replace")
    names: dict[str, str] = {}
    rows: dict[str, int] = {}
    counters: Counter[str] = Counter()
    reader = csv.reader(io.StringIO(text))
    while True:
        try:
            row = next(reader, None)
        except csv.Error as exc:  # e.g. a field over the csv module's limit
            raise OpenImagesSetupError(
                f"class list {path}: row {reader.line_num} is not CSV ({exc})"
            ) from None
        if row is None:
            break
        i = reader.line_num
        if not row or (i == 1 and [c.strip() for c in row] == ["LabelName", "DisplayName"]):
            continue
        label = _class_row(path, i, row)
        if label in names:
            shown = repr(label) if _LABEL_RE.match(label) else "its label"
            raise OpenImagesSetupError(
                f"class list {path}: row {i} repeats {shown} (first listed in row {rows[label]})"
            )
        try:
            names[label] = clean_text(row[1].strip(), field="category", counters=counters)
        except TextError as exc:
            raise OpenImagesSetupError(f"class list {path}: row {i}: {exc}") from None
        if names[label] == label or _LABEL_RE.match(names[label]):
            raise OpenImagesSetupError(
                f"class list {path}: row {i}: its DisplayName is a label id, not a name (the "
                "list gives no display names; a prompt would say 'or m or ...'): use the "
                "boxable class list whose second column is the name"
            )
        rows[label] = i
    if not names:
        raise OpenImagesSetupError(f"class list {path}: no classes")
    return ClassList(release, names)


def _class_row(path: Path, i: int, row: list[str]) -> str:
    """The label of a class-list row, or the error saying what the row lacks."""
    if len(row) != 2:
        problem = f"has {len(row)} fields"
    elif not row[0].strip():
        problem = "has an empty LabelName"
    elif not row[1].strip():
        problem = "has an empty DisplayName"
    else:
        return row[0].strip()
    raise OpenImagesSetupError(f"class list {path}: row {i} {problem}, not 'LabelName,DisplayName'")


# --------------------------------------------------------------------------- image-id list


def read_image_ids(path: Path) -> frozenset[str]:
    """The OpenImages ids of a JSON list (streamed) or a text file (one id a line), as
    lower-case hex. ``openimages.``-prefixed ids are accepted; ids of other image sources
    (``coco.123``) are skipped, so TiO's global-id lists can be given as they are."""
    problem = regular_file_problem(path)
    if problem is not None:
        raise OpenImagesSetupError(f"image_ids {path}: {problem}")
    with open_regular(path, max_bytes=_MAX_ID_LIST_BYTES) as fh:
        head = fh.read(64).lstrip()
    if head.startswith(b"["):
        entries: Iterator[tuple[int, object]] = _json_entries(path)
    else:
        entries = _text_entries(path)
    ids: set[str] = set()
    for index, entry in entries:
        if isinstance(entry, str) and "." in entry:
            prefix = entry.strip().partition(".")[0].lower()
            if prefix != "openimages":
                continue
        try:
            ids.add(global_image_id("openimages", entry).partition(".")[2])
        except ImageIdError as exc:
            raise OpenImagesSetupError(f"image_ids {path}: entry {index}: {exc}") from None
    return frozenset(ids)


def _json_entries(path: Path) -> Iterator[tuple[int, object]]:
    for item in iter_json_items(path, "item", name=path.name):
        if isinstance(item, BadItem):
            raise OpenImagesSetupError(f"image_ids {path}: {item.reason}: {item.detail}")
        yield item.index, item.value


def _text_entries(path: Path) -> Iterator[tuple[int, object]]:
    with open_regular(path, max_bytes=_MAX_ID_LIST_BYTES) as fh:
        for index, raw in enumerate(io.TextIOWrapper(fh, encoding="utf-8", errors="replace")):
            if raw.strip():
                yield index, raw.strip()


# --------------------------------------------------------------------------- the CSV


def bucket_of(image_id: str, buckets: int) -> int:
    """The scan task of an image: ``int(id[:8], 16) % buckets`` (0 if not hex), the same
    rule the polars query applies (:func:`_bucket_rows`)."""
    try:
        return int(image_id.strip()[:8], 16) % buckets
    except ValueError:
        return 0


def _layout(release: str, bucket: int, buckets: int) -> str:
    return f"classes-{release}/bucket-{bucket:03d}-of-{buckets:03d}"


def _parse_layout(layout: str) -> tuple[str, int, int]:
    m = _LAYOUT_RE.match(layout)
    if m is None:  # pragma: no cover - discover() writes every layout
        raise ValueError(f"not an OpenImages layout: {layout!r}")
    return m.group(1), int(m.group(2)), int(m.group(3))


def read_header(path: Path) -> list[str]:
    """The column names of a box CSV (its first line, a UTF-8 BOM dropped)."""
    with open_regular(path) as fh:
        line = strip_utf8_bom(fh.readline(_MAX_HEADER_BYTES))
    return [c.strip() for c in line.decode("utf-8", errors="replace").rstrip("\r\n").split(",")]


@dataclass(frozen=True)
class _Row:
    """One CSV line of a bucket, as the polars query gives it (coordinates normalized)."""

    line: int
    key: str | None  # ImageID, stripped and lower-cased
    label: str | None
    coords: tuple[float | None, float | None, float | None, float | None]  # XMin, XMax, YMin, YMax
    bad: str | None  # the coordinates (names) written but not numbers, e.g. "XMax,YMin"
    flags: tuple[str | None, ...]  # the drop_boxes_with columns


def _block_rows(
    block: LineBlock,
    header: Sequence[str],
    bucket: int,
    buckets: int,
    wanted: frozenset[str] | None,
    flags: Sequence[str],
) -> tuple[pl.DataFrame, int]:
    """The rows of one bucket in a block of whole lines (polars parses the block; the
    header line and the lines the block reader refused are not rows), and the number of
    blank lines among them (not rows: counted, dropped here so that a file of blank
    lines costs nothing)."""
    schema = {name: pl.String for name in header}
    frame = pl.read_csv(
        block.data,
        has_header=False,
        schema=schema,
        columns=[list(header).index(c) for c in (*REQUIRED_COLUMNS, *flags)],
        quote_char=None,
        encoding="utf8-lossy",
        truncate_ragged_lines=True,
        row_index_name="_line",
        row_index_offset=block.first_line,
        raise_if_empty=False,
    )
    key = pl.col("ImageID").str.strip_chars().str.to_lowercase()
    number = {c: pl.col(c).str.strip_chars().cast(pl.Float64, strict=False) for c in COORDINATES}
    bad = [
        pl.when(number[c].is_null() & pl.col(c).is_not_null()).then(pl.lit(c)) for c in COORDINATES
    ]
    size = pl.sum_horizontal(
        *(pl.col(c).str.len_bytes().fill_null(0) + 1 for c in (*REQUIRED_COLUMNS, *flags))
    )
    hex_prefix = key.str.slice(0, 8).str.to_integer(base=16, strict=False).fill_null(0)
    refused = [b.line for b in block.bad]
    lf = frame.lazy().filter((pl.col("_line") >= 2) & ~pl.col("_line").is_in(refused))
    lf = lf.filter((hex_prefix % buckets) == bucket)
    if wanted is not None:
        lf = lf.filter(key.is_in(sorted(wanted)))
    lf = lf.select(
        pl.col("_line").cast(pl.Int64),
        key.alias("_key"),
        pl.col("LabelName").str.strip_chars(),
        *(number[c].alias(c) for c in COORDINATES),
        pl.concat_str(bad, separator=",", ignore_nulls=True).replace("", None).alias("_bad"),
        *(pl.col(c).str.strip_chars() for c in flags),
        size.cast(pl.Int64).alias("_size"),
    )
    frame = lf.collect()
    blank = (
        pl.col("_key").fill_null("").eq("")
        & pl.col("LabelName").fill_null("").eq("")
        & pl.all_horizontal(*(pl.col(c).is_null() for c in COORDINATES))
    )
    blanks = frame.filter(blank).height
    return (frame.filter(~blank) if blanks else frame), blanks


def _sorted_rows(frames: list[pl.DataFrame]) -> pl.DataFrame:
    """A bucket's rows sorted by (ImageID, line); ``frames`` is emptied (one copy held)."""
    rows = pl.concat(frames, rechunk=False) if frames else None
    frames.clear()
    if rows is None:
        return pl.DataFrame()
    return rows.sort(["_key", "_line"], nulls_last=False)


def _split_too_large(frame: pl.DataFrame, limit: int) -> tuple[pl.DataFrame, pl.DataFrame]:
    """The rows of the images whose rows hold more than ``limit`` bytes of the fields read
    (an image's rows are its record: ``limits.max_record_bytes`` bounds it, so an image
    of a million boxes is one reject, never a million objects in memory), and the images
    cut: their key, first line, rows and bytes."""
    per_image = (
        frame.filter(pl.col("_key").is_not_null())
        .group_by("_key")
        .agg(pl.col("_line").min(), pl.len().alias("rows"), pl.col("_size").sum())
        .filter(pl.col("_size") > limit)
        .sort("_line")
    )
    if per_image.height == 0:
        return frame, per_image
    return frame.filter(~pl.col("_key").is_in(per_image["_key"].implode())), per_image


def _line_key(head: bytes) -> str | None:
    """The ImageID a refused line starts with, when it has the form of one (the line is
    then that image's: a row of an evaluation image lost to a bad line still excludes it)."""
    field = head.split(b",", 1)[0].strip().lower()
    return field.decode("ascii") if _HEX16_RE.match(field) else None


def _rows(frame: pl.DataFrame, n_flags: int) -> Iterator[_Row]:
    for part in frame.iter_slices(_SLICE_ROWS):
        for t in part.iter_rows():
            yield _Row(t[0], t[1] or None, t[2] or None, t[3:7], t[7], t[8 : 8 + n_flags])


def _groups(rows: Iterator[_Row]) -> Iterator[list[_Row]]:
    """Consecutive rows of one image (the rows come sorted by image); a row without an
    ImageID is a group of its own."""
    group: list[_Row] = []
    for row in rows:
        if group and (row.key is None or row.key != group[0].key):
            yield group
            group = []
        group.append(row)
    if group:
        yield group


@dataclass(frozen=True)
class _Box:
    line: int
    category: str
    norm: tuple[float, float, float, float]  # normalized xyxy, clamped to [0, 1]


def _check_row(row: _Row, classes: ClassList) -> _Box:
    """A row as a box, or :class:`RecordError` / :class:`BoxError` with the row's reason."""
    if row.key is None:
        raise RecordError("record_invalid", "missing field 'ImageID'")
    if row.label is None:
        raise RecordError("record_invalid", "missing field 'LabelName'")
    if row.bad is not None:
        raise BoxError("box_malformed", f"not a number: {row.bad}")
    for name, value in zip(COORDINATES, row.coords, strict=True):
        if value is None:
            raise RecordError("record_invalid", f"missing field {name!r}")
    category = classes.names.get(row.label)
    if category is None:
        # the label is quoted only when it has a label's form (never arbitrary file bytes)
        shown = repr(row.label) if _LABEL_RE.match(row.label) else "the LabelName"
        raise RecordError("label_unknown", f"{shown} is not in the {classes.release} class list")
    x_min, x_max, y_min, y_max = row.coords
    norm = clamp_normalized((x_min, y_min, x_max, y_max))  # type: ignore[arg-type]
    validate_pixel_box(norm, 1.0, 1.0, tolerance_px=0.0)  # NaN, inverted, zero area
    return _Box(row.line, category, norm)


# --------------------------------------------------------------------------- the adapter


@register
class OpenImagesAdapter(Adapter):
    """OpenImages box CSVs -> one :class:`Detection` per image, every box with its category.

    Layout read (the recipe's ``path``; images under ``images``, default ``openimages``)::

        {path}/oidv6-train-annotations-bbox.csv   or train-annotations-bbox.csv (the V4/V5 name)
        {path}/validation-annotations-bbox.csv
        {path}/test-annotations-bbox.csv
        {path}/class-descriptions-boxable.csv     V4-V6: no header, ``LabelName,DisplayName``
          or oidv7-class-descriptions-boxable.csv V7: with that header, disambiguated names
        {images}/{train,validation,test}/{ImageID}.jpg

    Box CSV columns: ``ImageID, Source, LabelName, Confidence, XMin, XMax, YMin, YMax,
    IsOccluded, IsTruncated, IsGroupOf, IsDepiction, IsInside``, coordinates normalized (note
    the order XMin, XMax, YMin, YMax), written by whatever tool made the copy (float noise
    ``0.8370000000000001``, exponents ``1.9e-05``). ``bbox_labels_600_hierarchy.json`` is not a
    class list (it repeats labels and has ``Part`` children) and is never read.

    Why the reading is shaped this way:

    * The train CSV is large and, like real subsets, not sorted by ImageID (rows are
      grouped by label, one image's rows scattered through the file). Each CSV is split
      into ``ceil(bytes / bucket_mib MiB)`` scan tasks by the first 8 hex digits of the
      ImageID (``int(id[:8], 16) % n``: stable across runs and library versions, uniform
      because the ids are hashes). A task reads the file in blocks of whole lines
      (:func:`~tio_data.io.readers.iter_line_blocks`: a line over ``limits.max_record_bytes`` or
      holding a NUL byte is refused without being held), parses each block with polars (only
      the needed columns), keeps the rows of its bucket and sorts them by (ImageID, line): its
      memory is bounded by one bucket and one block, never by the file or one line, and the
      tasks run in parallel (README, "Sources read", has the peak memory of a task).
    * The CSV is read without quoting (no published box CSV quotes a field), so one line is one
      row and ``line`` in a reject is the line of the file (1-based, the header is line 1);
      a stray quote makes that row's fields bad instead of swallowing the rest of the file.
      Bytes that are not UTF-8 are replaced (U+FFFD), so they make one row bad, not the file.

    What a record is, and what is rejected (every data line is exactly one of: a box of a
    record, a dropped box (counted), a rejected row, a row of a rejected image):

    * A row that cannot be a box is rejected at its line: a field missing (``record_invalid``),
      a coordinate that is not a number (``box_malformed``), a label not in the class list
      (``label_unknown``: a class-list mismatch is worth seeing at its position, so it is never
      dropped silently), NaN/inf (``box_nan``), XMin > XMax or YMin > YMax
      (``box_inverted``), zero area (``box_zero_area``), a coordinate outside [0, 1] by more than
      the codec's tolerance (``box_outside_image``; float noise at the border is clamped).
    * An image whose id is malformed (``image_id_malformed``), whose file is missing or unusable
      (``image_missing``, ``image_corrupt``, ...) is rejected once, at its first line.
    * A valid box that quantizes to no region is dropped (``box_dropped/box_degenerate``), as is a
      box with a flag listed in ``drop_boxes_with`` (``box_dropped/IsGroupOf``, ...); an image left
      without boxes is rejected (``box_degenerate`` / ``boxes_all_dropped``).
    * A line over ``limits.max_record_bytes`` (``record_too_large``) or holding a NUL byte
      (``binary_data``: e.g. the zero-filled tail of a preallocated partial download) is
      rejected at its line, reported by the task of the image its line starts with (bucket 0
      if none); an image whose rows hold more than ``limits.max_record_bytes`` bytes of the
      fields read is one ``record_too_large`` at its first line. Details never quote the
      file's bytes (a label only when it has a label's form, ``/m/0199g``).
    * Blank lines are not rows (``csv/blank_lines``). A UTF-8 BOM on the box CSV or the class
      list is dropped (:func:`~tio_data.io.readers.strip_utf8_bom`).

    So a box CSV's ``read`` count (records + rejects) is its images plus its rejected rows.

    Boxes are in the frame of the image file as stored (OpenImages publishes no image size to
    compare with), turned by its EXIF orientation like every other source's.

    Options: ``image_ids`` (a JSON list or a text file of ImageIDs, bare or ``openimages.``-
    prefixed, relative to --sources: only those images are read, in every split; ids of other
    image sources, as in TiO's ``test_images.json``, are ignored), ``bucket_mib`` (CSV bytes per
    scan task), ``drop_boxes_with`` (flag columns whose value ``1`` drops a box, e.g.
    ``[IsGroupOf]``; default none: TiO's renderer counted every box), ``absent_categories``
    (where the absent categories of ``openimages_detection`` and ``openimages_existence``
    come from: ``tio``, the default, TiO's fixed list of the 601 boxable display names,
    ``known_cates`` in TiO's ``prompt.py``, so that every sample is one TiO's code can
    produce; ``class_list``: the source's class list; either minus the image's categories).
    A class list whose DisplayName is a label id (``/m/04dr76w``) is a set-up error naming
    the file and row: its names would be prompts such as "how many or m or 04dr76w are
    there?".
    """

    name = "openimages"
    kind = "detection"
    info = SourceInfo(
        tasks=("openimages_detection", "openimages_existence"),
        image_collections=("openimages",),
        references={"openimages": OPENIMAGES},
        paper_rows={"openimages": PaperRow("OpenImages", "VG", 28_000, 28_000)},
    )
    default_images = "openimages"

    @classmethod
    def option_defaults(cls) -> dict[str, Any]:
        return {
            "image_ids": None,
            "bucket_mib": 128,
            "drop_boxes_with": [],
            "absent_categories": "tio",
        }

    def __init__(self, source: str, spec: SourceSpec, sources_root: Path) -> None:
        super().__init__(source, spec, sources_root)
        self._classes: ClassList | None = None
        self._wanted: frozenset[str] | None = None
        self._wanted_read = False
        self._check_options()

    def _check_options(self) -> None:
        mib = self.options["bucket_mib"]
        if isinstance(mib, bool) or not isinstance(mib, int | float) or not mib > 0:
            raise OpenImagesSetupError(
                f"source {self.source!r}: bucket_mib must be a positive number, got {mib!r}"
            )
        flags = self.options["drop_boxes_with"]
        if not isinstance(flags, list) or any(f not in FLAG_COLUMNS for f in flags):
            raise OpenImagesSetupError(
                f"source {self.source!r}: drop_boxes_with must be a list of {FLAG_COLUMNS}, "
                f"got {flags!r}"
            )
        absent = self.options["absent_categories"]
        if absent not in ABSENT_CATEGORIES:
            raise OpenImagesSetupError(
                f"source {self.source!r}: absent_categories must be one of "
                f"{', '.join(ABSENT_CATEGORIES)}, got {absent!r}"
            )
        ids = self.options["image_ids"]
        if ids is not None and not isinstance(ids, str):
            raise OpenImagesSetupError(
                f"source {self.source!r}: image_ids must be a path, got {ids!r}"
            )

    # ----------------------------------------------------------------- set-up

    def class_list(self) -> ClassList:
        """The source's boxable class list (exactly one of the V6 and V7 files)."""
        if self._classes is None:
            found = [(self.root / n, r) for n, r in CLASS_LISTS.items() if (self.root / n).exists()]
            if not found:
                raise SourceNotFoundError(
                    f"source {self.source!r}: no boxable class list in {self.root} (expected "
                    f"{' or '.join(CLASS_LISTS)}; bbox_labels_600_hierarchy.json is not a "
                    "class list)"
                )
            if len(found) > 1:
                raise SourceNotFoundError(
                    f"source {self.source!r}: {self.root} has both {' and '.join(CLASS_LISTS)}; "
                    "keep the one the boxes were annotated with"
                )
            path, release = found[0]
            self._classes = read_class_list(path, release)
        return self._classes

    def vocabulary(self) -> tuple[str, ...]:
        """The absent categories' names: TiO's 601 (``absent_categories: tio``) or the
        class list's (``class_list``)."""
        if self.options["absent_categories"] == "class_list":
            return self.class_list().vocabulary()
        return tio_names()

    def category_aliases(self) -> dict[str, str]:
        """With TiO's names: a class-list name -> TiO's name of the same label, where they
        differ (a V7 list's disambiguated names), so that the image's own class is never
        drawn as absent under TiO's name."""
        if self.options["absent_categories"] == "class_list":
            return {}
        tio = tio_classes()
        return {
            name: tio[label]
            for label, name in self.class_list().names.items()
            if label in tio and tio[label] != name
        }

    def side_files(self, f: InputFile) -> tuple[Path, ...]:
        """Every box file is read with the class list, and the ``image_ids`` list if set."""
        found = tuple(self.root / n for n in CLASS_LISTS if (self.root / n).exists())
        ids = self.image_ids_path()
        return found if ids is None else (*found, ids)

    def image_ids_path(self) -> Path | None:
        """The file the ``image_ids`` option names (relative: to the sources root)."""
        value = self.options["image_ids"]
        if not isinstance(value, str):
            return None
        path = Path(value)
        return path if path.is_absolute() else self.sources_root / path

    def wanted_ids(self) -> frozenset[str] | None:
        """The ``image_ids`` option's ids, or None when every image is read."""
        if not self._wanted_read:
            path = self.image_ids_path()
            if path is not None:
                self._wanted = read_image_ids(path)
            self._wanted_read = True
        return self._wanted

    def discover(self) -> list[InputFile]:
        self._require_root()
        release = self.class_list().release
        files: list[InputFile] = []
        for split, names in BOX_FILES.items():
            present = [self.root / n for n in names if (self.root / n).exists()]
            if len(present) > 1:
                raise SourceNotFoundError(
                    f"source {self.source!r}: {self.root} has two {split} box files "
                    f"({', '.join(p.name for p in present)}) of the same records; keep one"
                )
            for path in present:
                self._check_box_file(path)
                size = path.stat().st_size
                buckets = max(1, math.ceil(size / (self.options["bucket_mib"] * _MIB)))
                for b in range(buckets):
                    layout = _layout(release, b, buckets)
                    files.append(InputFile(split, path, self.rel(path), layout))
        if not files:
            expected = ", ".join(n for names in BOX_FILES.values() for n in names)
            raise SourceNotFoundError(
                f"source {self.source!r}: no OpenImages box CSV in {self.root} "
                f"(expected {expected})"
            )
        self._require_image_root()
        self.wanted_ids()  # a bad list fails here, before any work
        return sorted(files, key=lambda f: (f.rel, f.layout))

    def _check_box_file(self, path: Path) -> None:
        problem = regular_file_problem(path)
        if problem is not None:
            raise SourceNotFoundError(f"source {self.source!r}: {path}: {problem}")
        header = read_header(path)
        repeated = sorted({c for c in header if header.count(c) > 1})
        if repeated:
            raise SourceNotFoundError(
                f"source {self.source!r}: {path}: its header repeats the column(s) "
                f"{', '.join(repeated)[:200]}"
            )
        needed = (*REQUIRED_COLUMNS, *self.options["drop_boxes_with"])
        missing = [c for c in needed if c not in header]
        if missing:
            raise SourceNotFoundError(
                f"source {self.source!r}: {path} lacks the column(s) {', '.join(missing)} of an "
                f"OpenImages box CSV (its header: {','.join(header)[:200]})"
            )

    # ----------------------------------------------------------------- reading

    def read(self, f: InputFile, ctx: ReadContext) -> Iterator[Detection | Reject]:
        _, bucket, buckets = _parse_layout(f.layout)
        classes, wanted = self.class_list(), self.wanted_ids()
        flags = list(self.options["drop_boxes_with"])
        problem = regular_file_problem(f.path)
        if problem is not None:
            yield self.reject(f, "file_unreadable", f"the box CSV is {problem}", line=1)
            return
        limit = ctx.limits.max_record_bytes
        frames: list[pl.DataFrame] = []
        try:
            header = read_header(f.path)
            for block in iter_line_blocks(f.path, max_line_bytes=limit):
                if isinstance(block, BadItem):  # the file cannot be read (further)
                    if bucket == 0:  # one task of the file reports it
                        yield self.reject_bad(f, block)
                    return
                yield from self._refused_lines(f, ctx, block, bucket, buckets)
                rows, blanks = _block_rows(block, header, bucket, buckets, wanted, flags)
                frames.append(rows)
                if blanks:
                    ctx.counters["csv/blank_lines"] += blanks
        except (pl.exceptions.PolarsError, OSError) as exc:
            detail = f"the box CSV cannot be read: {type(exc).__name__}: {exc}"
            yield self.reject(f, "file_unreadable", safe_detail(detail, 200), line=1)
            return
        if not frames:
            return
        frame, too_large = _split_too_large(_sorted_rows(frames), limit)
        for key, line, rows, size in too_large.iter_rows():
            detail = (
                f"the image's {rows} rows hold {size} bytes, more than the limit "
                f"({limit} bytes, limits.max_record_bytes)"
            )
            row = _Row(line, key, None, (None,) * 4, None, ())
            yield self._row_reject(f, ctx, row, RecordError("record_too_large", detail))
        for group in _groups(_rows(frame, len(flags))):
            yield from self._read_image(f, ctx, group, classes, flags)

    def _refused_lines(
        self, f: InputFile, ctx: ReadContext, block: LineBlock, bucket: int, buckets: int
    ) -> Iterator[Reject]:
        """The rejects of this bucket's lines the block reader refused (over the limit,
        binary): a line whose start names an image belongs to that image's bucket, any
        other to bucket 0, so exactly one task of the file reports it."""
        for bad in block.bad:
            key = _line_key(bad.head)
            if (0 if key is None else bucket_of(key, buckets)) != bucket:
                continue
            row = _Row(bad.line, key, None, (None,) * 4, None, ())
            yield self._row_reject(f, ctx, row, RecordError(bad.reason, bad.detail))

    def _read_image(
        self,
        f: InputFile,
        ctx: ReadContext,
        group: list[_Row],
        classes: ClassList,
        flags: Sequence[str],
    ) -> Iterator[Detection | Reject]:
        """The rejects of an image's bad rows, then its record or its reject."""
        key = group[0].key
        if key is None:  # rows without an ImageID come one per group (blank lines: none)
            yield self._row_reject(
                f, ctx, group[0], RecordError("record_invalid", "missing field 'ImageID'")
            )
            return
        prov = Provenance(file=f.rel, line=group[0].line)
        peek = partial(self._image_peek, f.split, key)
        try:
            global_id = global_image_id("openimages", key)
        except ImageIdError as exc:
            detail = f"the ImageID ({len(key)} characters) is not 16 hexadecimal digits"
            make = partial(_raise, RecordError(exc.code, detail))
            yield self.guarded(f, prov, key, make, ctx, peek=peek)
            return
        boxes: list[_Box] = []
        dropped = 0
        for row in group:
            try:
                box = _check_row(row, classes)
            except (RecordError, BoxError) as err:
                yield self._row_reject(f, ctx, row, err)
                continue
            flag = next((n for n, v in zip(flags, row.flags, strict=True) if v == "1"), None)
            if flag is not None:
                ctx.counters[f"box_dropped/{flag}"] += 1
                dropped += 1
                continue
            boxes.append(box)
        if not boxes and not dropped:
            return  # every row was rejected on its own
        make = partial(self._detection, f, ctx, key, global_id, boxes, prov)
        yield self.guarded(f, prov, key, make, ctx, peek=peek)

    def _image_peek(self, split: str, key: str) -> ImagePeek:
        return ImagePeek.of(
            lambda: global_image_id("openimages", key),
            lambda: self.image_file(f"{split}/{key}.jpg"),
        )

    def _row_reject(self, f: InputFile, ctx: ReadContext, row: _Row, err: Exception) -> Reject:
        prov = Provenance(file=f.rel, line=row.line)
        peek = None if row.key is None else partial(self._image_peek, f.split, row.key)
        return self.guarded(f, prov, row.key, partial(_raise, err), ctx, peek=peek)

    def _detection(
        self,
        f: InputFile,
        ctx: ReadContext,
        key: str,
        global_id: str,
        boxes: Sequence[_Box],
        prov: Provenance,
    ) -> Detection:
        if not boxes:
            raise RecordError(
                "boxes_all_dropped",
                "every box of the image has a flag in drop_boxes_with "
                f"{self.options['drop_boxes_with']}",
            )
        image = verified_image(
            ctx, global_id=global_id, path=self.image_file(f"{f.split}/{key}.jpg")
        )
        info = image.info
        out_w, out_h = image.size
        objects: list[ObjectAnn] = []
        dropped: Counter[str] = Counter()  # counted only if the image is kept
        for box in boxes:
            x1, y1, x2, y2 = box.norm
            # stored frame; valid, as the normalized box was (checked in _check_row)
            pixel = openimages_to_pixel(x1, x2, y1, y2, info.width, info.height)
            if info.orientation != 1:
                pixel = orient_box(pixel, info.width, info.height, info.orientation)
            try:
                check_box_renders(pixel, out_w, out_h)
            except BoxError as err:
                dropped[f"box_dropped/{err.code}"] += 1
                continue
            objects.append(ObjectAnn(id=str(box.line), category=box.category, box=pixel))
        if not objects:
            raise RecordError(
                "box_degenerate",
                f"every box of the image quantizes to no region on the {out_w}x{out_h} image",
            )
        ctx.counters.update(dropped)
        return Detection(
            source=self.source,
            split=f.split,
            record_id=key,
            image=image.ref,
            objects=objects,
            provenance=prov,
        )


def _raise(exc: Exception) -> Any:
    raise exc
