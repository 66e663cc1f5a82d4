"""RefCOCO, RefCOCO+ and RefCOCOg adapter: the ``refer`` layout (a refs pickle, read by a
bounded unpickler that runs nothing, beside a streamed ``instances.json``) and the hub
parquet copies. Splits are per ref, so a refs file is one scan task per split it holds.
"""

from __future__ import annotations

import copyreg
import io
import itertools
import json
import pickle
import re
import struct
import sys
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence, Sized
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, BinaryIO, ClassVar

from tio_data.adapters import register
from tio_data.adapters.base import (
    SPLIT_ALIASES,
    Adapter,
    ImagePeek,
    InputFile,
    ReadContext,
    RecordError,
    SourceNotFoundError,
    pixel_size,
    record_id_text,
    verified_image,
)
from tio_data.adapters.image_collections import COCO, coco_file_name
from tio_data.adapters.source_info import Reference, SourceInfo
from tio_data.core.boxes import (
    check_box_renders,
    coco_xywh_to_xyxy,
    pixel_xyxy,
)
from tio_data.core.image_ids import global_image_id, id_in_file_name, lenient_global_id
from tio_data.core.paper import PaperRow
from tio_data.core.schema import Provenance, ReferringExpression, Reject
from tio_data.core.text import clean_text
from tio_data.errors import TioDataError
from tio_data.io.json_documents import BadJsonItem, iter_json_items
from tio_data.io.readers import BadItem
from tio_data.io.safe_io import open_regular

REFER = "refer"
HUB = "hub"
UNREADABLE = "refer-unreadable"  # a refs pickle discover could not load: read() rejects it
SPLIT_BY = ("unc", "umd", "google")  # the order ``split_by: auto`` prefers
MAX_REFS_BYTES = 256 << 20  # 5x the largest published refs file (RefCOCOg, ~50 MB)
INSTANCES = "instances.json"
REF_SPLITS = {**SPLIT_ALIASES, "testA": "testA", "testB": "testB", "testC": "testC"}
TRAIN = "train"
BOX_AGREEMENT_PX = 0.5  # hub bbox vs its raw_anns box (pixel xyxy), per coordinate
MAX_ID = 1 << 63  # a COCO id is an int64 (pyarrow, numpy): larger is number_out_of_range

_REFS_RE = re.compile(r"^refs\((unc|umd|google)\)\.p$")
_HUB_RE = re.compile(r"^(train|validation|valid|val|testA|testB|testC|test)(?=[-_.])")
_NUMBER_RE = re.compile(r"(\d+)\.\w+$")
HUB_COLUMNS = [
    "ref_id",
    "ann_id",
    "image_id",
    "split",
    "sentences",
    "category_id",
    "raw_anns",
    "raw_image_info",
    "bbox",
]


# --------------------------------------------------------------------------- refs pickle


class RefsUnreadableError(TioDataError):
    """A refs file that cannot be loaded; the message says why (for its reject)."""


MAX_REFS_OBJECTS = 6_000_000  # objects one refs file may build (RefCOCO's: about 1.7M)
_CHECK_EVERY = 4096  # opcodes between two counts of the objects built


class OutOfRange:
    """What the unpickler gives for an integer outside int64 (a LONG opcode of more than 8
    bytes, or a text integer of more than 19 digits): never built, so a ref holding one is
    that ref's ``number_out_of_range`` reject, not the whole file's."""

    def __repr__(self) -> str:
        return "an integer out of range"


OUT_OF_RANGE = OutOfRange()


def _refused(self: _PlainUnpickler) -> None:
    raise pickle.UnpicklingError(
        "the pickle uses an opcode that calls Python code (a reduce, a build, a persistent "
        "id or an out-of-band buffer); a refs file holds plain containers and scalars only"
    )


def _extension(size: int) -> Callable[[_PlainUnpickler], None]:
    """EXT1/2/4: the global a registered extension code names goes to ``find_class``
    (which refuses it), never through the stdlib's cache of codes already resolved."""

    def load(self: _PlainUnpickler) -> None:
        code = int.from_bytes(self.read(size), "little")
        key = copyreg._extension_registry.get(code)  # type: ignore[attr-defined]
        if key is None:
            raise pickle.UnpicklingError(f"the pickle uses the unregistered extension code {code}")
        self.find_class(*key)

    return load


class _PlainUnpickler(pickle._Unpickler):  # type: ignore[name-defined]
    """An unpickler that builds plain containers and scalars only, and at most
    :data:`MAX_REFS_OBJECTS` objects.

    The Python implementation of the stdlib unpickler (``pickle._Unpickler``) with a
    dispatch table of its own. A pickle runs code by naming a callable (``os.system``,
    ``builtins.eval``, a class with a ``__reduce__``) and calling it: every name, whatever
    opcode carries it (GLOBAL, STACK_GLOBAL, INST, OBJ, EXT1/2/4), goes to
    :meth:`find_class`, which refuses all of them, and the opcodes that call (REDUCE,
    BUILD, NEWOBJ, NEWOBJ_EX) or hand objects over (PERSID, BINPERSID, out-of-band
    buffers) are refused themselves. What is left builds dicts, lists, tuples, strings,
    numbers, booleans and None (and sets and bytes, harmless, which the ref reader treats
    as malformed fields).

    Why not the C unpickler: it cannot be bounded. Its memo is an array indexed by the
    file's LONG_BINPUT index, so a 9-byte pickle putting at index 2**26 makes it allocate
    and clear 1 GB (2**31: 32 GB), and nothing counts the objects it builds (64 MB of
    EMPTY_DICT opcodes are 32M dicts, 6 GB). Here the memo is a dict, and every
    :data:`_CHECK_EVERY` opcodes the objects built so far are counted
    (``sys.getallocatedblocks``); past the limit the file is refused. Integers outside
    int64 are never built (:data:`OUT_OF_RANGE`). It is about 4x slower than the C
    unpickler (3-4 s for a 21 MB refs file of 50K refs, on a quiet core): the price of a
    bound.
    """

    dispatch: ClassVar[dict[int, Any]] = dict(pickle._Unpickler.dispatch)  # type: ignore[attr-defined]
    for _op in (
        pickle.REDUCE,
        pickle.BUILD,
        pickle.NEWOBJ,
        pickle.NEWOBJ_EX,
        pickle.PERSID,
        pickle.BINPERSID,
        pickle.NEXT_BUFFER,
        pickle.READONLY_BUFFER,
    ):
        dispatch[_op[0]] = _refused
    del _op
    dispatch[pickle.EXT1[0]] = _extension(1)
    dispatch[pickle.EXT2[0]] = _extension(2)
    dispatch[pickle.EXT4[0]] = _extension(4)

    def __init__(self, fh: BinaryIO) -> None:
        super().__init__(fh, encoding="utf-8", errors="surrogateescape")
        self._fh = fh

    def load(self) -> Any:
        """The stdlib's loop (``pickle._Unpickler.load``), counting the objects built every
        :data:`_CHECK_EVERY` opcodes."""
        self._unframer = pickle._Unframer(self._file_read, self._file_readline)  # type: ignore[attr-defined]
        self.read = self._unframer.read
        self.readinto = self._unframer.readinto
        self.readline = self._unframer.readline
        self.metastack: list[Any] = []
        self.stack: list[Any] = []
        self.append = self.stack.append
        self.proto = 0
        read, dispatch = self.read, self.dispatch
        start = sys.getallocatedblocks()
        ops = 0
        try:
            while True:
                key = read(1)
                if not key:
                    raise EOFError
                dispatch[key[0]](self)
                ops += 1
                if ops % _CHECK_EVERY == 0 and sys.getallocatedblocks() - start > MAX_REFS_OBJECTS:
                    raise RefsUnreadableError(
                        f"the refs pickle builds more than {MAX_REFS_OBJECTS:,} objects (after "
                        f"{self._fh.tell():,} bytes); a refs file has about one per word of "
                        "its sentences (RefCOCO's: 1.7M)"
                    )
        except pickle._Stop as stop:  # type: ignore[attr-defined]
            return stop.value

    def find_class(self, module: str, name: str) -> Any:
        raise pickle.UnpicklingError(
            f"the pickle names the Python global {module[:60]}.{name[:60]}, which could run "
            "code; a refs file holds plain containers and scalars only"
        )

    def load_long1(self) -> None:
        n = self.read(1)[0]
        self.append(_long(self.read(n)))

    def load_long4(self) -> None:
        (n,) = struct.unpack("<i", self.read(4))
        if n < 0:
            raise pickle.UnpicklingError("LONG pickle has negative byte count")
        self.append(_long(self.read(n)))

    def load_int(self) -> None:
        self.append(_text_int(self.readline(), pickle.INT))

    def load_long(self) -> None:
        self.append(_text_int(self.readline(), pickle.LONG))

    dispatch[pickle.LONG1[0]] = load_long1
    dispatch[pickle.LONG4[0]] = load_long4
    dispatch[pickle.INT[0]] = load_int
    dispatch[pickle.LONG[0]] = load_long


def _long(data: bytes) -> int | OutOfRange:
    """A LONG1/LONG4 integer: int64 at most (8 bytes), else :data:`OUT_OF_RANGE`."""
    if len(data) > 8:
        return OUT_OF_RANGE
    return int.from_bytes(data, "little", signed=True)


def _text_int(line: bytes, op: bytes) -> int | bool | OutOfRange:
    """An INT/LONG text integer (protocol 0), its digits counted before it is built."""
    text = line.strip().rstrip(b"L")
    if op == pickle.INT and text in (b"00", b"01"):
        return text == b"01"
    if len(text.lstrip(b"+-")) > 19:
        return OUT_OF_RANGE
    value = int(text)
    return value if -(1 << 63) <= value < (1 << 63) else OUT_OF_RANGE


# What loading a damaged pickle can raise (seen by fuzzing truncations and flipped bytes).
_PICKLE_FAILURES = (
    pickle.UnpicklingError,
    EOFError,
    ValueError,  # UnicodeDecodeError too
    TypeError,
    AttributeError,
    KeyError,
    IndexError,
    OverflowError,
    MemoryError,
    RecursionError,
    struct.error,  # a truncated opcode argument
)


def load_refs(path: Path) -> list[Any]:
    """The refs of a ``refs(*).p`` file, loaded whole by :class:`_PlainUnpickler`.

    Python 2 byte strings (the published pickles were written by Python 2) are decoded as
    UTF-8, undecodable bytes kept as lone surrogates, so that only the ref carrying them is
    rejected (``text_invalid``). Raises :class:`RefsUnreadableError`.
    """
    try:
        fh = open_regular(path, max_bytes=MAX_REFS_BYTES)
    except OSError as exc:
        raise RefsUnreadableError(f"the refs file cannot be opened: {exc.strerror}") from None
    with fh:  # its size is checked before reading (open_regular): then read at once,
        data = fh.read(MAX_REFS_BYTES + 1)  # the unpickler's one-byte reads are fastest
    if len(data) > MAX_REFS_BYTES:  # it grew after the check
        raise RefsUnreadableError(f"the refs file is larger than the limit {MAX_REFS_BYTES}")
    stream = io.BytesIO(data)
    del data
    refs = _unpickle(stream)
    if stream.read(1):
        raise RefsUnreadableError("the refs file has data after the end of its pickle")
    if not isinstance(refs, list):
        raise RefsUnreadableError(f"the refs pickle holds a {type(refs).__name__}, not a list")
    return refs


def _unpickle(fh: BinaryIO) -> Any:
    try:
        return _PlainUnpickler(fh).load()
    except _PICKLE_FAILURES as exc:
        message = str(exc).split("\n", 1)[0][:200]
        raise RefsUnreadableError(
            f"the refs pickle cannot be loaded ({type(exc).__name__}: {message})"
        ) from None


def ref_split(ref: object) -> str | None:
    """The normalized split of a ref, or None when it has no known split."""
    split = ref.get("split") if isinstance(ref, dict) else None
    return REF_SPLITS.get(split) if isinstance(split, str) else None


@dataclass(frozen=True)
class RefSplitTasks:
    """Which scan task reads which ref: one task per split found, and the task that
    rejects the refs without a known split (the first evaluation split, if any)."""

    splits: tuple[str, ...]
    stray: str

    @classmethod
    def of(cls, refs: Iterable[object]) -> RefSplitTasks:
        found = sorted({s for s in map(ref_split, refs) if s is not None})
        if not found:
            return cls((TRAIN,), TRAIN)
        evaluation = [s for s in found if s != TRAIN]
        return cls(tuple(found), evaluation[0] if evaluation else found[0])

    def task_of(self, ref: object) -> str:
        return ref_split(ref) or self.stray


# --------------------------------------------------------------------------- instances.json


@dataclass
class CocoTables:
    """What the refs of one scan task need from ``instances.json``: annotation id ->
    {bbox (COCO xywh pixels), category_id, image_id}; image id -> {file_name, width,
    height}; category id -> name. ``damage`` says why the document could not be read whole
    (then a ref whose entry is missing is ``file_unreadable``, not ``target_not_found``)."""

    annotations: dict[int, dict[str, Any]] = field(default_factory=dict)
    images: dict[int, dict[str, Any]] = field(default_factory=dict)
    categories: dict[int, object] = field(default_factory=dict)
    damage: str | None = None

    def annotation(self, ann_id: int) -> dict[str, Any]:
        return self._entry(self.annotations, ann_id, "target_not_found", "annotation")

    def image(self, image_id: int) -> dict[str, Any]:
        return self._entry(self.images, image_id, "image_info_missing", "image")

    def _entry(self, table: dict[int, Any], key: int, code: str, what: str) -> Any:
        if key in table:
            return table[key]
        if self.damage is not None:
            raise RecordError("file_unreadable", f"no {what} {key}, and {self.damage}")
        raise RecordError(code, f"{INSTANCES} has no {what} with id {key}")


_KEPT = {
    "images": ("file_name", "width", "height"),
    "annotations": ("bbox", "category_id", "image_id"),
}


def read_coco_tables(
    path: Path,
    *,
    ann_ids: set[int],
    image_ids: set[int],
    max_item_bytes: int,
    counters: Counter[str],
) -> CocoTables:
    """The entries of ``instances.json`` that ``ann_ids`` and ``image_ids`` need, and every
    category's name, streamed by :func:`iter_json_items`: one pass over the document per
    array (``images``, ``annotations``, ``categories``), each item dropped once its kept
    fields are copied.

    Why not pycocotools (the reference reader of this format): ``COCO(file)`` does
    ``json.load`` of the whole document and indexes all of it, segmentations included,
    which for RefCOCO's files costs gigabytes of Python objects to answer three small
    lookups; streaming keeps memory to what the refs point at.
    """
    tables = CocoTables()
    wanted: dict[str, tuple[dict[int, Any], set[int] | None]] = {
        "images": (tables.images, image_ids),
        "annotations": (tables.annotations, ann_ids),
        "categories": (tables.categories, None),
    }
    for array, (table, keep) in wanted.items():
        items = iter_json_items(
            path, f"{array}.item", max_item_bytes=max_item_bytes, name=INSTANCES
        )
        for item in items:
            if isinstance(item, BadJsonItem) and _not_needed(item.value, keep):
                counters[f"instances/{array}_bad_unused"] += 1  # an entry no ref points at
                continue
            if isinstance(item, BadItem):
                tables.damage = tables.damage or (
                    f"{INSTANCES} could not be read whole ({item.reason} while reading its "
                    f"{array}, after {item.row} of them: {item.detail})"
                )
                continue
            value = item.value
            key = value.get("id") if isinstance(value, dict) else None
            if not _is_int(key):
                counters[f"instances/{array}_without_id"] += 1
            elif keep is not None and key not in keep:
                continue
            elif key in table:
                counters[f"instances/{array}_duplicate_id"] += 1
            elif array == "categories":
                table[key] = value.get("name")
            else:
                table[key] = {k: value[k] for k in _KEPT[array] if k in value}
    return tables


def _not_needed(value: object, keep: set[int] | None) -> bool:
    """Whether a bad item of instances.json is an entry that no ref needs (its id could be
    read and is not one of ``keep``): then its damage does not matter."""
    key = value.get("id") if isinstance(value, dict) else None
    return keep is not None and _is_int(key) and key not in keep


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _int_id(value: object, what: str) -> int:
    """A COCO id (ann_id, image_id, category_id): a non-negative integer."""
    if not _is_int(value) or value < 0:  # type: ignore[operator]
        raise RecordError("record_invalid", f"{what} must be a non-negative integer")
    if value >= MAX_ID:  # type: ignore[operator]
        raise RecordError("number_out_of_range", f"{what} is beyond int64")
    return int(value)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- the adapter


@register
class RefCocoAdapter(Adapter):
    """RefCOCO/+/g referring expressions from the ``refer`` layout or the hub parquet copies.

    Layouts read, one per source folder (a folder holding both is refused, as for the other
    adapters; see ``../shared/spec/sources.md``):

    * ``refer`` (the layout of the ``refer`` API): ``refs(unc).p`` (RefCOCO, RefCOCO+) or
      ``refs(umd).p`` / ``refs(google).p`` (RefCOCOg), a pickled list of refs {``ref_id``,
      ``ann_id``, ``image_id``, ``category_id``, ``split``, ``sentences`` [{``sent``, ...}],
      ...}, next to ``instances.json`` (COCO ``images``, ``annotations``, ``categories``). The
      option ``split_by`` names the refs file (``unc``, ``umd``, ``google``); its default
      ``auto`` takes the only one, or the standard split of the dataset when there are several:
      ``unc`` before ``umd`` before ``google`` (RefCOCO's folder also holds ``refs(google).p``;
      RefCOCOg's standard split is ``umd``).
    * hub copies ``jxu124/refcoco``, ``refcocoplus``, ``refcocog`` as parquet,
      ``data/{split}-*.parquet``: the ref's columns plus ``bbox`` (pixel xyxy, what TiO trained
      on), ``raw_anns`` and ``raw_image_info`` (JSON strings of the COCO annotation and image;
      a ``raw_anns`` holding a list of the image's annotations is read too).

    Splits are per ref (``train``, ``val``, ``test``, ``testA``, ``testB``, ``testC``; ``val``
    is normalized to ``validation``, the others are kept). The pipeline knows a source's splits
    from its input files, so :meth:`RefCocoAdapter.discover` reads the refs once and lists the
    refs file once per split it holds: each of those scan tasks reads only the refs of its
    split. A ref whose split is missing or unknown is rejected (``split_invalid``) by the task
    of the first evaluation split, so that its image is kept out of training (it may well be an
    evaluation ref). Hub files name their split; a row whose own ``split`` disagrees is
    ``split_inconsistent``.

    Memory: a refs pickle is small (tens of MB at most), so it is loaded
    whole, once at discover time and once per scan task, and only the task's own refs are kept.
    ``instances.json`` is large (hundreds of MB, mostly segmentations), so it is streamed
    (:func:`read_coco_tables`) and only what the task's refs point at is kept.

    The box of a ref is its annotation's COCO ``[x, y, w, h]`` (pixels) looked up by ``ann_id``;
    the hub's own ``bbox`` must agree with it. Images are COCO train2014, named from
    ``image_id`` as ``train2014/COCO_train2014_%012d.jpg`` under the image root (a ref's
    ``file_name``, e.g. ``COCO_train2014_000000581857_16.jpg``, names the ref, not a file).

    Reject reasons of this adapter besides the shared ones (box, image, text):

    * ``file_unreadable``: a refs pickle that is truncated, corrupt, not a list, too large, or
      that names a Python global (which would run code: :func:`load_refs` refuses it, and no
      ref of the file is read); a hub parquet file that cannot be read; a ref whose annotation
      or image entry is missing while ``instances.json`` could not be read whole (the
      document's damage is the reason, not the ref).
    * ``target_not_found``: no annotation with the ref's ``ann_id``.
    * ``image_info_missing``: no ``images`` entry for the ref's ``image_id`` (no annotated size).
    * ``image_id_inconsistent``: the annotation, the image entry or the hub's
      ``raw_image_info`` is of another image than the ref.
    * ``annotation_inconsistent``: the ref's ``category_id`` is not its annotation's, or the hub's
      ``raw_anns`` is another annotation than ``ann_id``.
    * ``box_inconsistent``: the hub's ``bbox`` is not the box of its ``raw_anns``.
    * ``expressions_empty``: the ref has no sentence with text (empty sentences are dropped and
      counted as ``expression_dropped/empty``).
    * ``split_invalid``, ``split_inconsistent``: see above.
    """

    name = "refcoco"
    kind = "referring_expression"
    info = SourceInfo(
        tasks=("refcoco_grounding", "refcoco_caption"),
        image_collections=("coco",),
        references={
            "refcoco": Reference(
                "RefCOCO",
                "refcoco/refs(unc).p + instances.json (the refer layout), or jxu124/refcoco",
                "L. Yu, P. Poirson, S. Yang, A. C. Berg, T. L. Berg. Modeling Context in "
                "Referring Expressions. ECCV 2016.",
            ),
            "refcoco+": Reference(
                "RefCOCO+",
                "refcoco+/refs(unc).p + instances.json (the refer layout), or jxu124/refcocoplus",
                "L. Yu, P. Poirson, S. Yang, A. C. Berg, T. L. Berg. Modeling Context in "
                "Referring Expressions. ECCV 2016.",
            ),
            "refcocog": Reference(
                "RefCOCOg",
                "refcocog/refs(umd).p or refs(google).p + instances.json, or jxu124/refcocog",
                "J. Mao, J. Huang, A. Toshev, O. Camburu, A. Yuille, K. Murphy. Generation and "
                "Comprehension of Unambiguous Object Descriptions. CVPR 2016; the umd split: "
                "V. K. Nagaraja, V. I. Morariu, L. S. Davis. Modeling Context Between Objects "
                "for Referring Expression Understanding. ECCV 2016.",
            ),
        },
        paper_rows={
            "refcoco": PaperRow("RefCOCO", "VG + caption", 12_700, 31_700),
            "refcocog": PaperRow("RefCOCOg", "VG + caption", 17_400, 33_100),
            "refcocoplus": PaperRow("RefCOCO+", "VG + caption", 12_700, 31_600),
        },
        cites_images=(COCO,),
        dataset_of_name={
            "refcoco": "refcoco",
            "refcoco+": "refcoco+",
            "refcocoplus": "refcoco+",
            "refcocog": "refcocog",
        },
    )
    default_images = "coco"

    @classmethod
    def option_defaults(cls) -> dict[str, Any]:
        # which refs(*).p to read; auto: the only one, else unc, umd, google in that order
        return {"split_by": "auto"}

    def discover(self) -> list[InputFile]:
        self._require_root()
        refs = {
            m.group(1): path
            for path in sorted(self.root.iterdir())
            if (m := _REFS_RE.match(path.name))
        }
        parquet = sorted(self.root.glob("*.parquet")) + sorted(self.root.glob("data/*.parquet"))
        hub = [InputFile(_hub_split(p), p, self.rel(p), HUB) for p in parquet]
        if not refs and not hub:
            raise SourceNotFoundError(
                f"source {self.source!r}: no RefCOCO files in {self.root} (expected refs(unc).p, "
                f"refs(umd).p or refs(google).p with {INSTANCES}, or the hub's "
                "data/{split}-*.parquet)"
            )
        self._require_one_layout(
            hub + [InputFile(TRAIN, p, self.rel(p), REFER) for p in refs.values()]
        )
        files = hub or self._refer_files(self._refs_file(refs))
        self._require_image_root()
        return files

    def _refs_file(self, found: dict[str, Path]) -> Path:
        choice = self.options["split_by"]
        if choice == "auto":
            return found[next(s for s in SPLIT_BY if s in found)]
        if choice not in SPLIT_BY:
            raise TioDataError(
                f"source {self.source!r}: option split_by must be auto, {', '.join(SPLIT_BY)}; "
                f"got {choice!r}"
            )
        if choice not in found:
            names = ", ".join(p.name for p in found.values())
            raise SourceNotFoundError(
                f"source {self.source!r}: split_by {choice!r} but {self.root} has no "
                f"refs({choice}).p (it has {names})"
            )
        return found[choice]

    def _refer_files(self, path: Path) -> list[InputFile]:
        """One input file per split of the refs (see the class docstring)."""
        if not (self.root / INSTANCES).is_file():
            raise SourceNotFoundError(
                f"source {self.source!r}: {path.name} needs {INSTANCES} next to it in {self.root}"
            )
        rel = self.rel(path)
        try:
            plan = RefSplitTasks.of(load_refs(path))
        except RefsUnreadableError:
            return [InputFile(TRAIN, path, rel, UNREADABLE)]  # read() gives its reject
        return [InputFile(split, path, rel, REFER) for split in plan.splits]

    def side_files(self, f: InputFile) -> tuple[Path, ...]:
        """The refer layout's refs are read with the ``instances.json`` beside them."""
        return (self.root / INSTANCES,) if f.layout == REFER else ()

    def read(self, f: InputFile, ctx: ReadContext) -> Iterator[ReferringExpression | Reject]:
        if f.layout == HUB:
            yield from self._read_hub(f, ctx)
            return
        # A refs file that cannot be loaded holds refs of every split, evaluation ones
        # included: its reject's split is unknown (the leakage gate's unknown images).
        try:
            refs = load_refs(f.path)
        except RefsUnreadableError as exc:
            yield self.reject(f, "file_unreadable", str(exc), row=0, split_known=False)
            return
        if f.layout == UNREADABLE:  # it loads now: it changed since it was listed
            detail = "the refs file could not be loaded when the source was listed"
            yield self.reject(f, "file_unreadable", detail, row=0, split_known=False)
            return
        plan = RefSplitTasks.of(refs)
        mine = [(i, ref) for i, ref in enumerate(refs) if plan.task_of(ref) == f.split]
        del refs  # only this task's refs are kept
        coco = read_coco_tables(
            self.root / INSTANCES,
            ann_ids=_ids_of(mine, "ann_id"),
            image_ids=_ids_of(mine, "image_id"),
            max_item_bytes=ctx.limits.max_record_bytes,
            counters=ctx.counters,
        )
        for i, ref in mine:
            prov = Provenance(file=f.rel, row=i)
            yield self.guarded(
                f,
                prov,
                _raw_ref_id(ref),
                partial(self._from_refer, ref, coco, f, ctx, prov),
                ctx,
                peek=partial(self._image_peek, ref, coco),
            )

    def _from_refer(
        self, ref: object, coco: CocoTables, f: InputFile, ctx: ReadContext, prov: Provenance
    ) -> ReferringExpression:
        if not isinstance(ref, dict):
            raise RecordError("record_invalid", f"a ref must be a dict, got {type(ref).__name__}")
        check_ref_bounds(ref, max_text_bytes=ctx.limits.max_record_bytes)
        if ref_split(ref) is None:
            raise RecordError(
                "split_invalid",
                f"split {_shown(ref.get('split'))} is not one of {sorted(set(REF_SPLITS))}",
            )
        image_id = _int_id(ref["image_id"], "image_id")
        ann = coco.annotation(_int_id(ref["ann_id"], "ann_id"))
        if ann.get("image_id") != image_id:
            raise RecordError(
                "image_id_inconsistent",
                f"annotation {ref['ann_id']} is on image {_shown(ann.get('image_id'))}, "
                f"the ref on image {image_id}",
            )
        category_id = ann.get("category_id")
        if "category_id" in ref and ref["category_id"] != category_id:
            raise RecordError(
                "annotation_inconsistent",
                f"the ref's category_id {_shown(ref['category_id'])} is not its annotation's "
                f"({_shown(category_id)})",
            )
        info = coco.image(image_id)
        _check_file_name(info.get("file_name"), image_id)
        category = coco.categories.get(category_id) if _is_int(category_id) else None
        if category is None:
            ctx.counters["category/unknown_id"] += 1
        return self._record(
            ctx,
            f,
            prov,
            ref=ref,
            image_id=image_id,
            annotated_size=(pixel_size(info["width"]), pixel_size(info["height"])),
            box=coco_xywh_to_xyxy(ann["bbox"]),
            category=category,
        )

    # ----------------------------------------------------------------- hub parquet

    def _read_hub(self, f: InputFile, ctx: ReadContext) -> Iterator[ReferringExpression | Reject]:
        yield from self.records_of(
            f,
            ctx,
            self.parquet_rows(f, ctx, columns=HUB_COLUMNS, batch_size=256),
            record_id=_raw_ref_id,
            make=lambda row, prov: self._from_hub(row, f, ctx, prov),
            peek=self._image_peek,
        )

    def _from_hub(
        self, row: dict[str, Any], f: InputFile, ctx: ReadContext, prov: Provenance
    ) -> ReferringExpression:
        check_ref_bounds(row, max_text_bytes=ctx.limits.max_record_bytes)
        if ref_split(row) != f.split:
            raise RecordError(
                "split_inconsistent",
                f"the row's split {_shown(row.get('split'))} is not its file's ({f.split})",
            )
        image_id = _int_id(row["image_id"], "image_id")
        ann = _hub_annotation(row["raw_anns"], _int_id(row["ann_id"], "ann_id"))
        info = _json_object(row["raw_image_info"], "raw_image_info")
        if ann.get("image_id") != image_id or info.get("id") != image_id:
            raise RecordError(
                "image_id_inconsistent",
                f"raw_anns / raw_image_info are not of the row's image {image_id}",
            )
        _check_file_name(info.get("file_name"), image_id)
        # What TiO trained on is the hub's bbox (pixel xyxy); it must be raw_anns' box.
        box = pixel_xyxy(row["bbox"])
        coco_box = coco_xywh_to_xyxy(ann["bbox"])
        if max(abs(a - b) for a, b in zip(box, coco_box, strict=True)) > BOX_AGREEMENT_PX:
            raise RecordError(
                "box_inconsistent",
                f"bbox {list(box)} is not the box of raw_anns {list(coco_box)} (pixel xyxy)",
            )
        return self._record(
            ctx,
            f,
            prov,
            ref=row,
            image_id=image_id,
            annotated_size=(pixel_size(info["width"]), pixel_size(info["height"])),
            box=box,
            category=None,  # the hub copies carry category ids only, no names
        )

    # ----------------------------------------------------------------- one record

    def _image_path(self, image_id: int) -> Path:
        return self.image_file(coco_file_name("train2014", image_id))

    def _image_peek(self, ref: object, coco: CocoTables | None = None) -> ImagePeek:
        """The image of a rejected ref, known any way it can be: its ``image_id`` read
        leniently (``900000589.0`` is image 900000589), else its annotation's image
        (``ann_id`` in ``instances.json``, or a hub row's ``raw_anns``/``raw_image_info``),
        else its ``file_name``; the path (for the content hash) from the id found."""
        get = ref.get if isinstance(ref, dict) else (lambda key: None)
        peek = ImagePeek.of(
            [
                lambda: lenient_global_id("coco", get("image_id")),
                lambda: _annotation_image(get("ann_id"), coco, get("raw_anns")),
                lambda: lenient_global_id("coco", _json_object(get("raw_image_info"), "")["id"]),
                lambda: id_in_file_name("coco", get("file_name")),
            ]
        )
        if peek.global_id is None:
            return peek
        number = int(peek.global_id.partition(".")[2])
        return ImagePeek.of(lambda: peek.global_id or "", lambda: self._image_path(number))

    def _record(
        self,
        ctx: ReadContext,
        f: InputFile,
        prov: Provenance,
        *,
        ref: dict[str, Any],
        image_id: int,
        annotated_size: tuple[int, int],
        box: Sequence[float],
        category: object,
    ) -> ReferringExpression:
        """Validate and normalize one ref; raises with the first problem.

        The checks of :func:`tio_data.adapters.base.build_game`, for one box: the texts are
        admissible, the image exists, decodes and has the annotated size, the box is valid
        in the frame it was annotated in, is turned into the stored image's frame (EXIF
        orientation) and renders to a region.
        """
        expressions = _expressions(ref["sentences"], ctx.counters)
        record_id = record_id_text(ref["ref_id"])
        name = None
        if category is not None:
            name = clean_text(category, field="category", counters=ctx.counters)
        image = verified_image(
            ctx,
            global_id=global_image_id("coco", image_id),
            path=self._image_path(image_id),
            annotated_size=annotated_size,
        )
        xyxy = image.box(box)  # validated in the annotated frame, in the stored one
        check_box_renders(xyxy, *image.size)
        return ReferringExpression(
            source=self.source,
            split=f.split,
            record_id=record_id,
            image=image.ref,
            box=xyxy,
            category=name,
            expressions=expressions,
            provenance=prov,
        )


MAX_REF_VALUES = 100_000  # values (containers, strings, numbers) in one ref; a real one: ~60


def check_ref_bounds(ref: dict[str, Any], *, max_text_bytes: int) -> None:
    """What one ref of a pickle may hold, checked before any of it is used: at most
    :data:`MAX_REF_VALUES` values, counted as they are reached (a value the pickle's memo
    shares is counted each time, so one sentence referenced 3M times, a 6 MB pickle, is
    refused without being walked: a list's length is counted before its items, and a ref
    that contains itself ends at the bound too); strings of at most ``max_text_bytes``
    characters together (``limits.max_record_bytes``, as for a line of the other sources);
    every integer an int64 (a ref id of 10**5000 would not even print)."""
    stack: list[object] = [ref]
    values = 0
    text = 0
    while stack:
        value = stack.pop()
        if value is OUT_OF_RANGE or (
            _is_int(value) and not -MAX_ID <= value < MAX_ID  # type: ignore[operator]
        ):
            raise RecordError("number_out_of_range", "the ref holds an integer beyond int64")
        if isinstance(value, str | bytes):
            text += len(value)
            if text > max_text_bytes:
                raise RecordError(
                    "record_too_large",
                    f"the ref's strings hold more than {max_text_bytes:,} characters",
                )
            continue
        if isinstance(value, dict):
            items: Sized = value
            children: Iterable[object] = itertools.chain(value.keys(), value.values())
        elif isinstance(value, list | tuple | set | frozenset):
            items = children = value
        else:
            continue
        values += 2 * len(items) if isinstance(value, dict) else len(items)
        if values > MAX_REF_VALUES:
            raise RecordError(
                "record_too_large", f"the ref holds more than {MAX_REF_VALUES:,} values"
            )
        stack.extend(children)


def _hub_split(path: Path) -> str:
    m = _HUB_RE.match(path.name)
    if m is None:
        raise SourceNotFoundError(f"{path}: cannot tell the split from the file name")
    return REF_SPLITS[m.group(1)]


def _raw_ref_id(ref: object) -> int | str | None:
    """A ref's id as its reject may quote it (never a container: a reject stringifies it)."""
    value = ref.get("ref_id") if isinstance(ref, dict) else None
    return value if isinstance(value, int | str) else None


def _shown(value: object) -> str:
    """A value of a record, shown in a detail: short, and never a whole container."""
    if isinstance(value, str | int | float) or value is None:
        return repr(value)[:60]
    return f"a {type(value).__name__}"


def _ids_of(refs: list[tuple[int, Any]], key: str) -> set[int]:
    """The ids the refs give under ``key``, read leniently (a ref with a float id is
    rejected, but its annotation still tells its image: see ``_image_peek``)."""
    ids = (_lenient_int(r.get(key)) for _, r in refs if isinstance(r, dict))
    return {i for i in ids if i is not None}


def _lenient_int(value: object) -> int | None:
    """An id as a rejected record may give it: an integer, or a whole float; else None."""
    if _is_int(value) and 0 <= value < MAX_ID:  # type: ignore[operator]
        return int(value)  # type: ignore[arg-type]
    if isinstance(value, float) and value.is_integer() and 0 <= value < MAX_ID:
        return int(value)
    return None


def _annotation_image(ann_id: object, coco: CocoTables | None, raw_anns: object) -> str:
    """The global image id of a ref's annotation: from ``instances.json`` (the refer
    layout) or from a hub row's ``raw_anns``. Raises when it cannot be known."""
    key = _lenient_int(ann_id)
    if coco is not None:
        if key is None:
            raise RecordError("record_invalid", "no annotation id")
        return lenient_global_id("coco", coco.annotations[key]["image_id"])
    value = _json(raw_anns, "raw_anns")
    if isinstance(value, list):
        value = next(a for a in value if isinstance(a, dict) and _lenient_int(a.get("id")) == key)
    return lenient_global_id("coco", value["image_id"])


def _expressions(sentences: object, counters: Counter[str]) -> list[str]:
    """Each sentence's ``sent`` (lower-cased and normalized by the dataset), cleaned; the
    empty ones dropped (counted); ``expressions_empty`` when none is left."""
    if not isinstance(sentences, list):
        raise RecordError("record_invalid", "sentences must be a list")
    out = []
    for i, sentence in enumerate(sentences):
        if not isinstance(sentence, dict):
            raise RecordError("record_invalid", f"sentence {i} is not a dict")
        text = clean_text(sentence["sent"], field=f"sentence {i}", counters=counters)
        if text.strip():
            out.append(text)
        else:
            counters["expression_dropped/empty"] += 1
    if not out:
        raise RecordError("expressions_empty", "the ref has no sentence with text")
    return out


def _check_file_name(file_name: object, image_id: int) -> None:
    """An image entry's ``file_name`` (when given) must carry the ref's image id."""
    if file_name is None:
        return
    m = _NUMBER_RE.search(file_name) if isinstance(file_name, str) else None
    if m is None or int(m.group(1)) != image_id:
        raise RecordError(
            "image_id_inconsistent",
            f"image entry {_shown(file_name)} is not the file of image {image_id}",
        )


def _json(text: object, what: str) -> Any:
    if not isinstance(text, str):
        raise RecordError("record_invalid", f"{what} must be a JSON string")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise RecordError("json_malformed", f"{what} is not JSON: {exc.msg}") from None


def _json_object(text: object, what: str) -> dict[str, Any]:
    value = _json(text, what)
    if not isinstance(value, dict):
        raise RecordError("record_invalid", f"{what} must be a JSON object")
    return value


def _hub_annotation(text: object, ann_id: int) -> dict[str, Any]:
    """The ref's annotation from a hub row's ``raw_anns``: the annotation itself (a JSON
    object), or, read as well, a list of the image's annotations holding it."""
    value = _json(text, "raw_anns")
    if isinstance(value, list):
        found = [a for a in value if isinstance(a, dict) and a.get("id") == ann_id]
        if not found:
            raise RecordError("target_not_found", f"raw_anns has no annotation {ann_id}")
        return found[0]
    if not isinstance(value, dict):
        raise RecordError("record_invalid", "raw_anns must be a JSON object or list")
    if value.get("id") != ann_id:
        raise RecordError(
            "annotation_inconsistent",
            f"raw_anns is annotation {_shown(value.get('id'))}, not ann_id {ann_id}",
        )
    return value
