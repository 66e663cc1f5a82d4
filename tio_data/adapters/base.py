"""The adapter contract: official source files in, records or :class:`Reject` out. An
adapter lists its input files (one scan task each) and streams them, and never raises on
bad input: whatever one record makes Python or a library raise becomes that record's
reject at :meth:`Adapter.guarded`, so the build can account for every record. Paths,
texts and image ids go through the shared checks (:meth:`Adapter.image_file`,
:func:`~tio_data.core.text.clean_text`, :mod:`tio_data.core.image_ids`).
"""

from __future__ import annotations

import hashlib
import json
import os
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property, partial
from pathlib import Path
from typing import Any, ClassVar

from tio_data.adapters.source_info import SourceInfo
from tio_data.config.recipe import LimitsSpec, SourceSpec
from tio_data.core.boxes import BoxError, check_box_renders, orient_box, validate_pixel_box
from tio_data.core.image_ids import ImageIdError
from tio_data.core.images import ImageError, ImageInfo, ImageProber, embedded_path, read_image
from tio_data.core.schema import (
    GroundingGame,
    ImageRef,
    ObjectAnn,
    Provenance,
    Record,
    RecordKind,
    Reject,
    Utterance,
)
from tio_data.core.text import TextError, clean_text
from tio_data.errors import TioDataError
from tio_data.io.readers import (
    BadItem,
    JsonLine,
    ParquetRow,
    Retraction,
    iter_arrow_rows,
    iter_json_lines,
    iter_parquet_rows,
    json_lines_size_hint,
    saved_dataset_files,
)
from tio_data.io.safe_io import UnsafePathError, confine, relative_to_root

COCO_FOLDERS = frozenset({"train2014", "val2014", "train2017"})  # COCO's image zips
OPENIMAGES_FOLDERS = frozenset({"train", "validation", "test"})  # {split}/{ImageID}.jpg
VISDIAL_FOLDERS = frozenset({"VisualDialog_val2018", "VisualDialog_test2018"})  # its own zips
ARCHIVE_FOLDERS = COCO_FOLDERS | OPENIMAGES_FOLDERS | VISDIAL_FOLDERS
"""The top folders of the official image archives: an adapter finds each of its own
(:attr:`Adapter.archive_names`) under its documented place, or where unzipping puts it
(:meth:`Adapter.folder_base`)."""


def _relative(root: Path, path: Path) -> str:
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return str(path)


class SourceNotFoundError(TioDataError, FileNotFoundError):
    """A source folder (or its files) is missing; the message says what was expected."""


class RecordError(ValueError):
    """A record that cannot be used. ``code`` is the stable reject reason."""

    def __init__(self, code: str, detail: str) -> None:
        super().__init__(detail)
        self.code = code
        self.detail = detail


@dataclass(frozen=True)
class InputFile:
    """One file of a source, the unit of a scan task. A big file is several tasks, part
    ``part`` of ``parts``, each reading the whole file but building only its share of
    the records (the records, whose images are the cost, are shared out):

    * a JSON document (:func:`document_parts`): the items whose index is ``part`` modulo
      ``parts`` (:meth:`owns`);
    * a JSON-lines file (:func:`json_lines_parts`): the lines starting in the part's
      slice of the ``span`` decompressed bytes, the last part up to the end whatever the
      file's real size (:meth:`owns_offset`), so the parts' records, one after another,
      are in the file's order.
    """

    split: str  # normalized: train / validation / test
    path: Path  # absolute
    rel: str  # relative to the sources root (what provenance shows)
    layout: str  # which published layout, e.g. "jsonl-image", "hub-v1"
    part: int = 0
    parts: int = 1
    span: int = 0  # JSON lines: the decompressed bytes the parts share out

    def owns(self, index: int) -> bool:
        """Whether item ``index`` of the document is this part's to read."""
        return index % self.parts == self.part

    def owns_offset(self, offset: int) -> bool:
        """Whether the line starting at byte ``offset`` (decompressed) is this part's."""
        if self.parts == 1:
            return True
        if offset < self.part * self.span // self.parts:
            return False
        return self.part == self.parts - 1 or offset < (self.part + 1) * self.span // self.parts


def _part_count(size: int, part_mib: float, max_parts: int) -> int:
    return min(max_parts, max(1, -(-size // max(1, int(part_mib * (1 << 20))))))


def document_parts(
    split: str, path: Path, rel: str, layout: str, *, part_mib: float
) -> list[InputFile]:
    """One :class:`InputFile` per ``part_mib`` MiB of a big JSON document (at least one),
    so that its records are scanned by several tasks in parallel."""
    parts = _part_count(path.stat().st_size, part_mib, max_parts=1 << 30)
    return [InputFile(split, path, rel, layout, k, parts) for k in range(parts)]


# A JSON-lines file's scan parts: MiB of decompressed lines per part, and at most this many
# parts (each decompresses and splits the whole file: about 15 ms per MiB of gzip here).
JSON_LINES_PART_MIB = 4
JSON_LINES_MAX_PARTS = 8


def json_lines_parts(
    split: str,
    path: Path,
    rel: str,
    layout: str,
    *,
    part_mib: float,
    max_parts: int = JSON_LINES_MAX_PARTS,
) -> list[InputFile]:
    """One :class:`InputFile` per ``part_mib`` MiB of a JSON-lines file's decompressed
    lines (at least one, at most ``max_parts``: every part decompresses and splits the
    whole file, so more parts cost more), for the scan to read it in parallel. The
    number of parts depends only on the file, never on the number of workers."""
    span = json_lines_size_hint(path)
    parts = _part_count(span, part_mib, max_parts)
    return [InputFile(split, path, rel, layout, k, parts, span) for k in range(parts)]


@dataclass(frozen=True)
class ImagePeek:
    """What a record says about its image, read leniently so that a rejected record still
    tells which image it was on (an evaluation record's image stays an evaluation image)."""

    global_id: str | None = None
    path: Path | None = None  # confined to the allowed roots
    embedded_sha256: str | None = None

    @classmethod
    def of(
        cls,
        global_id: Callable[[], str] | Sequence[Callable[[], str]],
        path: Callable[[], Path] | None = None,
    ) -> ImagePeek:
        """Each part on its own: a record whose path is refused (outside the sources, or
        naming another image) still says its image id. ``global_id`` may be several ways
        to know the id, tried in order (the id read leniently, then what else names the
        image: its annotation, its file name): the first that gives one wins."""
        ways = [global_id] if callable(global_id) else list(global_id)
        found = next((i for i in map(_lenient, ways) if i is not None), None)
        return cls(global_id=found, path=None if path is None else _lenient(path))


@dataclass
class ReadContext:
    """What an adapter may use besides its own files."""

    sources_root: Path
    images_dir: Path  # where embedded images are extracted (content-addressed)
    train_split: str = "train"
    grounding_parity: str = "reject"  # or "repair"
    exif_orientation: str = "apply"  # or "reject"
    limits: LimitsSpec = field(default_factory=LimitsSpec)
    counters: Counter[str] = field(default_factory=Counter)
    prober: ImageProber | None = None

    def __post_init__(self) -> None:
        if self.prober is None:
            self.prober = ImageProber(
                max_bytes=self.limits.max_image_bytes, max_pixels=self.limits.max_image_pixels
            )
        self._hashes: dict[Path, str | None] = {}
        self.real_sources_root = self.sources_root.resolve()  # once, not per record

    def is_evaluation(self, split: str) -> bool:
        """Every split but the training split is an evaluation split (the recipe checks
        that no other split name exists)."""
        return split != self.train_split

    def probe(self, path: Path) -> ImageInfo:
        assert self.prober is not None
        return self.prober(path)

    def image_sha256(self, path: Path) -> str | None:
        """sha256 of an image file's bytes, or None when it cannot be read (memoized)."""
        if path not in self._hashes:
            try:
                data = read_image(path, max_bytes=self.limits.max_image_bytes)
            except ImageError:
                digest = None
            else:
                digest = hashlib.sha256(data).hexdigest()
            if len(self._hashes) > 65536:
                self._hashes.clear()
            self._hashes[path] = digest
        return self._hashes[path]


SPLIT_ALIASES = {
    "train": "train",
    "valid": "validation",
    "val": "validation",
    "validation": "validation",
    "test": "test",
}


def _lenient(part: Callable[[], Any]) -> Any:
    """``part()``, or None when the record cannot give it."""
    try:
        return part()
    except RECORD_FAILURES:
        return None


def _failure(exc: BaseException) -> tuple[str, str] | None:
    """The reject (reason, detail) of what one record made the code raise, or None for an
    exception that is not about the record (a bug, an interrupt): it propagates."""
    if isinstance(exc, RecordError):
        return exc.code, exc.detail
    if isinstance(exc, BoxError | TextError | ImageIdError | ImageError):
        return exc.code, str(exc)
    if isinstance(exc, UnsafePathError):
        return exc.code, str(exc)
    if isinstance(exc, KeyError):
        return "record_invalid", f"missing field {exc.args[0]!r}"
    if isinstance(exc, UnicodeError):  # lone surrogates in a string the record carries
        return "text_invalid", f"{type(exc).__name__}: a string is not valid Unicode"
    if isinstance(exc, OverflowError):  # e.g. int(1e400) for a size or an id
        return "number_out_of_range", f"a number is out of range: {exc}"
    if isinstance(exc, RecursionError):
        return "record_invalid", "the record is nested too deeply"
    if isinstance(exc, MemoryError):
        return "record_too_large", "the record does not fit in memory"
    if isinstance(exc, TypeError | ValueError | AttributeError | IndexError):
        # a field of the wrong type or shape; a file where most records end here is an
        # adapter bug or a schema drift, which the scan stops on (limits.max_invalid_share)
        return "record_invalid", f"{type(exc).__name__}: {exc}"
    return None


# What the record boundary catches: everything :func:`_failure` gives a reason.
RECORD_FAILURES = (
    RecordError,
    BoxError,
    TextError,
    ImageIdError,
    ImageError,
    UnsafePathError,
    KeyError,
    UnicodeError,
    OverflowError,
    RecursionError,
    MemoryError,
    TypeError,
    ValueError,
    AttributeError,
    IndexError,
)


class Adapter(ABC):
    """Base class of all adapters. Subclasses set ``name`` and register themselves."""

    name: ClassVar[str]
    kind: ClassVar[RecordKind]  # the record kind it produces (what its tasks render)
    info: ClassVar[SourceInfo]  # its tasks, image collections, citation, paper row
    default_images: ClassVar[str | None] = None  # image root relative to --sources
    # the official archives' top folders its image paths start with (ARCHIVE_FOLDERS)
    archive_names: ClassVar[frozenset[str]] = frozenset()

    def __init__(self, source: str, spec: SourceSpec, sources_root: Path) -> None:
        self.source = source  # the recipe's name for it, e.g. "guesswhat"
        self.spec = spec
        self.sources_root = sources_root
        self.root = sources_root / spec.path
        images = spec.images if spec.images is not None else self.default_images
        self.image_root = sources_root / images if images is not None else self.root
        unknown = set(spec.options) - set(self.option_defaults())
        if unknown:
            raise TioDataError(
                f"source {source!r}: unknown option(s) {sorted(unknown)} for adapter "
                f"{self.name!r}; known: {sorted(self.option_defaults())}"
            )
        self.options = {**self.option_defaults(), **spec.options}

    @classmethod
    def option_defaults(cls) -> dict[str, Any]:
        return {}

    def vocabulary(self) -> tuple[str, ...] | None:
        """The category names a task may draw absent categories from (OpenImages'
        boxable classes), or None when the source has none."""
        return None

    def category_aliases(self) -> Mapping[str, str]:
        """The source's category names whose class the vocabulary names otherwise
        (record category -> vocabulary name); empty when the two agree."""
        return {}

    def side_files(self, f: InputFile) -> tuple[Path, ...]:
        """The files besides ``f.path`` that reading ``f`` opens (RefCOCO's
        ``instances.json``, OpenImages' class list), images aside (each record hashes its
        own). They are inputs of the build like ``f`` itself: size-checked before the scan,
        hashed, listed in the manifest's ``inputs`` and covered by its fingerprint, so an
        adapter that reads another file must name it here. Default: none."""
        return ()

    @abstractmethod
    def discover(self) -> list[InputFile]:
        """The input files, sorted; raises :class:`SourceNotFoundError` if there are none."""

    @abstractmethod
    def read(self, f: InputFile, ctx: ReadContext) -> Iterator[Record | Reject | Retraction]:
        """Every record of one file, as a record or a reject (or a retraction of records
        already read from a gzip member that then failed its check)."""

    # ----------------------------------------------------------------- helpers

    @property
    def roots(self) -> tuple[Path, ...]:
        """Where a record's paths may lead: the sources root and the image folder (which
        the recipe may put elsewhere)."""
        return (self.sources_root, self.image_root)

    @cached_property
    def _real_roots(self) -> tuple[Path, ...]:
        """:attr:`roots` with symlinks resolved, once per adapter (one scan task)."""
        return tuple(Path(os.path.realpath(root)) for root in self.roots)

    def image_file(self, relative: str, *, under: Path | None = None) -> Path:
        """A record's image path, resolved under ``under`` (default: the image folder) and
        confined to :attr:`roots`; :class:`UnsafePathError` if it leads elsewhere. A path
        in an official archive's folder (``train2014/...``) is looked up where unzipping
        the archive puts it when the documented place has no such folder
        (:meth:`folder_base`)."""
        base = self.image_root if under is None else under
        first = relative.split("/", 1)[0]
        if first in self.archive_names:
            base = self.folder_base(first, base)
        return confine(
            base, relative, self._real_roots, roots_resolved=True, real_dirs=self._real_dirs
        )

    @cached_property
    def _real_dirs(self) -> dict[tuple[str, str], str]:
        """The resolved image folders this adapter (one scan task) has seen (:func:`confine`)."""
        return {}

    def folder_base(self, name: str, documented: Path) -> Path:
        """Where the archive folder ``name`` is: under ``documented`` (the README's place),
        else where its archive unpacks when unzipped at the top (:meth:`folder_fallbacks`:
        ``train2014/`` at the sources root); ``documented`` when it is nowhere. One stat
        per folder per adapter."""
        key = (name, documented)
        cache = self.__dict__.setdefault("_folder_bases", {})
        if key not in cache:
            candidates = (documented, *self.folder_fallbacks(name))
            cache[key] = next((c for c in candidates if (c / name).is_dir()), documented)
        return cache[key]

    def folder_fallbacks(self, name: str) -> tuple[Path, ...]:
        """Where else the archive folder ``name`` may be: the sources root (an image
        collection's zip unzipped there). Not the source folder, whose own subfolders
        (a ``save_to_disk`` folder's ``train/``) are no image folders."""
        return (self.sources_root,)

    def documented_bases(self) -> tuple[tuple[Path, frozenset[str]], ...]:
        """The folders this adapter's archive folders are documented under, each with the
        archive folders it holds: the image folder, COCO's and OpenImages' (VisDial adds
        its own-images folder)."""
        return ((self.image_root, self.archive_names),)

    def archive_folders(self) -> list[tuple[str, str]]:
        """(documented, used) of every archive folder found, relative to the sources root:
        what the manifest lists (``image_folders``), so a build says which it read."""
        found = []
        for base, names in self.documented_bases():
            for name in sorted(names):
                used = self.folder_base(name, base) / name
                if used.is_dir():
                    root = self.sources_root
                    found.append((_relative(root, base / name), _relative(root, used)))
        return found

    def _require_root(self) -> None:
        if not self.root.is_dir():
            raise SourceNotFoundError(
                f"source {self.source!r}: folder not found: {self.root} "
                f"(recipe path {self.spec.path!r} under --sources {self.sources_root})"
            )

    def _require_image_root(self) -> None:
        """A missing image folder is a set-up mistake, not bad records: fail before reading.
        An archive folder unpacked at the source folder or the sources root stands in."""
        moved = any(
            self.folder_base(name, self.image_root) != self.image_root
            for name in self.archive_names
        )
        if not self.image_root.is_dir() and not moved:
            raise SourceNotFoundError(
                f"source {self.source!r}: image folder not found: {self.image_root} "
                f"(recipe 'images' under --sources {self.sources_root})"
            )

    def _require_one_layout(
        self, files: Sequence[InputFile], ignore: frozenset[str] = frozenset()
    ) -> None:
        """Two published forms of the same records in one folder would count each twice."""
        layouts = sorted({f.layout for f in files} - ignore)
        if len(layouts) > 1:
            raise SourceNotFoundError(
                f"source {self.source!r}: {self.root} mixes layouts ({', '.join(layouts)}) of "
                "the same records; point the recipe at a folder holding one of them"
            )

    def saved_dataset(self) -> list[tuple[str, Path]]:
        """(split name, Arrow file) of a ``datasets.save_to_disk`` folder at the source
        folder (TiO's cache layout: ``dataset_dict.json`` + one folder per split with
        ``state.json`` and its Arrow files), read like the hub's parquet copy."""
        return saved_dataset_files(self.root)

    def rel(self, path: Path) -> str:
        return path.relative_to(self.sources_root).as_posix()

    def guarded(
        self,
        f: InputFile,
        prov: Provenance,
        record_id: object,
        make: Callable[[], Record],
        ctx: ReadContext,
        *,
        peek: Callable[[], ImagePeek] | None = None,
    ) -> Record | Reject:
        """Run one record's normalization; any problem with the record becomes a reject at
        ``prov`` (see :func:`_failure` for the reasons). The reject says which image the
        record was on when ``peek`` can tell, and for an evaluation split also the image's
        sha256, so that a rejected evaluation record still excludes its image."""
        try:
            return make()
        except RECORD_FAILURES as exc:
            failure = _failure(exc)
            if failure is None:  # pragma: no cover - every class above has a reason
                raise
            code, detail = failure
        image_id, sha256 = self._peek(peek, f.split, ctx)
        return Reject.at(
            self.source,
            prov,
            code,
            detail,
            record_id=record_id,
            split=f.split,
            image_id=image_id,
            image_sha256=sha256,
        )

    def _peek(
        self, peek: Callable[[], ImagePeek] | None, split: str, ctx: ReadContext
    ) -> tuple[str | None, str | None]:
        if peek is None:
            return None, None
        try:
            seen = peek()
        except RECORD_FAILURES:
            return None, None
        sha256 = seen.embedded_sha256
        if sha256 is None and seen.path is not None and ctx.is_evaluation(split):
            sha256 = ctx.image_sha256(seen.path)
        return seen.global_id, sha256

    def reject(
        self,
        f: InputFile,
        code: str,
        detail: str,
        *,
        line: int | None = None,
        row: int | None = None,
        item: int | None = None,
        record_id: object = None,
        split_known: bool = True,
    ) -> Reject:
        """A reject at a position of ``f``, on its split; ``split_known=False`` for what
        may hold records of any split (a RefCOCO refs file that cannot be loaded): its
        split is None, which the leakage gate counts as an unknown evaluation image."""
        prov = Provenance(file=f.rel, line=line, row=row, item=item)
        split = f.split if split_known else None
        return Reject.at(self.source, prov, code, detail, record_id=record_id, split=split)

    def reject_bad(
        self,
        f: InputFile,
        bad: BadItem,
        ctx: ReadContext | None = None,
        *,
        peek: Callable[[], ImagePeek] | None = None,
    ) -> Reject:
        """A reader's bad item as a reject; with ``peek`` (and ``ctx``) the reject says
        which image the item was on when its value could be parsed (an item refused for a
        number or a text: :class:`tio_data.io.json_documents.BadJsonItem`), so that a bad
        evaluation item still excludes its image."""
        if peek is None or ctx is None:
            return self.reject(f, bad.reason, bad.detail, line=bad.line, row=bad.row)
        image_id, sha256 = self._peek(peek, f.split, ctx)
        prov = Provenance(file=f.rel, line=bad.line, row=bad.row)
        return Reject.at(
            self.source,
            prov,
            bad.reason,
            bad.detail,
            split=f.split,
            image_id=image_id,
            image_sha256=sha256,
        )

    def json_lines(
        self, f: InputFile, ctx: ReadContext
    ) -> Iterator[JsonLine | Reject | Retraction]:
        """The lines of a JSON-lines file, an unreadable one already as its reject (a
        :class:`Retraction` is passed on: the scan turns what it retracts into rejects)."""
        lines = iter_json_lines(
            f.path, max_line_bytes=ctx.limits.max_record_bytes, owns=f.owns_offset
        )
        for item in lines:
            yield self.reject_bad(f, item) if isinstance(item, BadItem) else item

    def records_of(
        self,
        f: InputFile,
        ctx: ReadContext,
        items: Iterable[JsonLine | ParquetRow | Reject | Retraction],
        *,
        record_id: Callable[[Any], object],
        make: Callable[[Any, Provenance], Record],
        peek: Callable[[Any], ImagePeek],
    ) -> Iterator[Record | Reject | Retraction]:
        """Each item of :meth:`json_lines` or :meth:`parquet_rows` through the record
        boundary (:meth:`guarded`) at its line or row; rejects and retractions pass on."""
        for item in items:
            if isinstance(item, JsonLine):
                prov = Provenance(file=f.rel, line=item.line)
            elif isinstance(item, ParquetRow):
                prov = Provenance(file=f.rel, row=item.row)
            else:
                yield item
                continue
            value = item.value
            yield self.guarded(
                f,
                prov,
                record_id(value),
                partial(make, value, prov),
                ctx,
                peek=partial(peek, value),
            )

    def parquet_rows(
        self, f: InputFile, ctx: ReadContext, *, columns: list[str] | None = None, batch_size: int
    ) -> Iterator[ParquetRow | Reject]:
        """The rows of a parquet file (or of an Arrow file of a ``save_to_disk`` folder),
        an unreadable one already as its reject."""
        reader = iter_arrow_rows if f.path.suffix == ".arrow" else iter_parquet_rows
        rows = reader(
            f.path,
            columns=columns,
            batch_size=batch_size,
            max_row_bytes=ctx.limits.max_record_bytes,
        )
        for item in rows:
            yield self.reject_bad(f, item) if isinstance(item, BadItem) else item


@dataclass(frozen=True)
class RawObject:
    """A candidate object as a source gives it, already converted to pixel xyxy in the frame
    of the image file as stored (before EXIF orientation)."""

    id: str
    category: str | None
    box: Sequence[float]  # pixel xyxy


def _display_path(ctx: ReadContext, path: Path) -> str:
    """Relative to the sources root, so records and rejects do not depend on where the
    sources live; an image folder the recipe puts outside the root stays absolute."""
    text = os.fspath(path)
    return relative_to_root(text, os.fspath(ctx.real_sources_root)) or text


def check_image(ctx: ReadContext, *, path: Path | None, embedded_sha256: str | None) -> ImageInfo:
    """Read and fully decode an image file (or an extracted embedded image) once per scan
    task; :class:`RecordError` if unusable."""
    if path is not None:
        target = path
        shown = _display_path(ctx, path)
    else:
        target = embedded_path(ctx.images_dir, embedded_sha256 or "")
        shown = f"embedded image sha256:{embedded_sha256}"
    try:
        return ctx.probe(target)
    except ImageError as err:
        raise RecordError(err.code, f"{shown}: {err}") from None


def pixel_size(value: object) -> int:
    """An annotated image width or height in pixels: an integer (not a bool, not a string;
    a float only if it is whole, as JSON writers sometimes give them)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or value != int(value):
        raise RecordError("record_invalid", f"image size must be an integer, got {value!r:.40}")
    return int(value)


def record_id_text(value: object) -> str:
    """A record id as text; it must be encodable (it ends up in keys and JSON)."""
    if isinstance(value, bool) or not isinstance(value, str | int):
        raise RecordError(
            "record_invalid",
            f"record id must be a string or an integer, got {type(value).__name__}",
        )
    text = str(value)
    text.encode("utf-8")  # UnicodeEncodeError (lone surrogate) -> text_invalid
    if not text:
        raise RecordError("record_invalid", "record id is empty")
    return text


def _frame(ctx: ReadContext, info: ImageInfo, annotated_size: tuple[int, int] | None) -> bool:
    """Whether the record's boxes are in the stored pixel frame (True: they must be turned
    by the EXIF orientation) or already in the oriented frame (False).

    The annotation says its image size: equal to the stored size, boxes are in the stored
    frame; equal only to the oriented size (an annotator who saw the rotated picture),
    they are in the oriented frame. Without a size (InViG), the stored frame.
    """
    stored = (info.width, info.height)
    if info.orientation != 1 and ctx.exif_orientation == "reject":
        raise RecordError(
            "image_exif_rotated",
            f"the image has EXIF orientation {info.orientation} and the recipe says "
            "images.exif_orientation: reject",
        )
    if annotated_size is None or annotated_size == stored:
        return True
    if info.orientation != 1 and annotated_size == info.oriented_size:
        ctx.counters["exif/boxes_in_oriented_frame"] += 1
        return False
    raise RecordError(
        "image_size_mismatch",
        f"annotated size {annotated_size[0]}x{annotated_size[1]} but the image is "
        f"{info.width}x{info.height}",
    )


@dataclass(frozen=True)
class VerifiedImage:
    """A record's image as the scan verified it, and the frame its boxes are in.

    ``ref`` is what the record stores (the oriented size, the bytes' sha256);
    :meth:`box` takes a box as annotated (pixel xyxy in the annotation's frame), validates
    it there and returns it in the frame of the stored image."""

    ref: ImageRef
    info: ImageInfo
    boxes_in_stored_frame: bool  # True: annotated on the pixels as stored, before EXIF

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels of the image the shards store (EXIF applied)."""
        return self.ref.width, self.ref.height

    def box(self, xyxy: Sequence[float]) -> tuple[float, float, float, float]:
        info = self.info
        frame = (info.width, info.height) if self.boxes_in_stored_frame else info.oriented_size
        box = validate_pixel_box(xyxy, *frame)
        if self.boxes_in_stored_frame and info.orientation != 1:
            box = orient_box(box, info.width, info.height, info.orientation)
        return box


def verified_image(
    ctx: ReadContext,
    *,
    global_id: str,
    path: Path | None,
    embedded_sha256: str | None = None,
    annotated_size: tuple[int, int] | None = None,
    info: ImageInfo | None = None,
) -> VerifiedImage:
    """The image part every record kind shares, in one place: the image exists, decodes in
    full and has the annotated size; the recipe's EXIF policy; the :class:`ImageRef` with
    the stored (oriented) size. Raises :class:`RecordError`."""
    info = info or check_image(ctx, path=path, embedded_sha256=embedded_sha256)
    stored_frame = _frame(ctx, info, annotated_size)
    if info.orientation != 1:
        ctx.counters["exif/oriented"] += 1
    width, height = info.oriented_size  # pixels, EXIF orientation applied
    ref = ImageRef(
        global_id=global_id,
        width=width,
        height=height,
        path=None if path is None else _display_path(ctx, path),
        embedded_sha256=embedded_sha256,
        sha256=info.sha256,
        format=info.format,
        mode=info.mode,
        orientation=info.orientation,
    )
    return VerifiedImage(ref, info, stored_frame)


def build_game(
    ctx: ReadContext,
    *,
    source: str,
    split: str,
    record_id: object,
    image_global_id: str,
    image_path: Path | None,
    embedded_sha256: str | None = None,
    annotated_size: tuple[int, int] | None,
    objects: Sequence[RawObject],
    target_id: str,
    dialog: Sequence[tuple[str, str]],
    status: str | None,
    provenance: Provenance,
    image_info: ImageInfo | None = None,
) -> GroundingGame:
    """Validate and normalize one game; raises with the first problem.

    The checks every grounding source shares, in one place: the dialog is not empty and
    its texts are admissible (:func:`clean_text`), the image (:func:`verified_image`), the
    target is among the objects and its box is valid and renders to a region. Boxes are
    validated in the frame they were annotated in, then turned into the frame of the
    stored image (EXIF orientation applied). An invalid non-target candidate box drops
    only that candidate (counted as ``object_dropped/<reason>``).
    """
    if not dialog:
        raise RecordError("dialog_empty", "the dialog has no utterances")
    texts = [clean_text(text, field="utterance", counters=ctx.counters) for _, text in dialog]
    if not any(text.strip() for text in texts):
        raise RecordError("dialog_empty", "every utterance of the dialog is empty")
    rid = record_id_text(record_id)
    image = verified_image(
        ctx,
        global_id=image_global_id,
        path=image_path,
        embedded_sha256=embedded_sha256,
        annotated_size=annotated_size,
        info=image_info,
    )
    if not any(o.id == target_id for o in objects):
        raise RecordError(
            "target_not_found", f"target id {target_id!r} is not among the {len(objects)} objects"
        )
    kept: list[ObjectAnn] = []
    for obj in objects:
        try:
            box = image.box(obj.box)
            if obj.id == target_id:
                check_box_renders(box, *image.size)
        except BoxError as err:
            if obj.id == target_id:
                raise RecordError(err.code, f"target box: {err}") from None
            ctx.counters[f"object_dropped/{err.code}"] += 1
            continue
        category = None
        if obj.category is not None:
            category = clean_text(obj.category, field="category", counters=ctx.counters)
        kept.append(ObjectAnn(id=obj.id, category=category, box=box))
    return GroundingGame(
        source=source,
        split=split,
        record_id=rid,
        image=image.ref,
        objects=kept,
        target_id=target_id,
        dialog=[
            Utterance(speaker=s, text=t)  # type: ignore[arg-type]
            for (s, _), t in zip(dialog, texts, strict=True)
        ],
        status=status,
        provenance=provenance,
    )


class OccurrenceIds:
    """Injective record ids for a file in which one source id can occur several times.

    The first item with a base id keeps it (``"2"``); a later item with the same base and
    other content gets ``{base}-{k}``, ``k`` counting the distinct contents of that base in
    file order (``"2-1"``, ``"2-2"``). Every item is counted, valid or not, so an id never
    depends on whether an earlier item was rejected. The base ids of these sources are
    integers (their image ids), so ``{base}-{k}`` is never another item's base. An item
    identical to an earlier one gets that item's id and :meth:`assign` says where the first
    copy was: the adapter rejects it as ``duplicate_record`` (a copy adds no sample, only
    weight). Memory: one 8-byte digest per distinct item.
    """

    def __init__(self) -> None:
        self._seen: dict[str, dict[bytes, tuple[str, int]]] = {}

    def assign(self, base: str, content: object, row: int) -> tuple[str, int | None]:
        """(record id, row of an identical earlier item or None) for the item at ``row``."""
        digest = hashlib.blake2b(
            json.dumps(content, sort_keys=True).encode("utf-8", "surrogatepass"), digest_size=8
        ).digest()
        contents = self._seen.setdefault(base, {})
        if digest in contents:
            record_id, first_row = contents[digest]
            return record_id, first_row
        record_id = base if not contents else f"{base}-{len(contents)}"
        contents[digest] = (record_id, row)
        return record_id, None


def document_item_id(item: object, record_id: object, first_copy: int | None, *, what: str) -> str:
    """The checks an item of a big JSON document (LLaVA, cc_sbu_align) gets before its
    fields are read: a JSON object, not a second identical copy of an earlier item
    (:class:`OccurrenceIds`), an encodable record id; returns that id."""
    if not isinstance(item, dict):
        raise RecordError(
            "record_invalid", f"{what} must be a JSON object, got {type(item).__name__}"
        )
    if first_copy is not None:
        raise RecordError(
            "duplicate_record",
            f"an identical copy of the item at row {first_copy} (same id and content)",
        )
    return record_id_text(record_id)


def normalize_pairs(
    pairs: Sequence[Sequence[str]], *, first_slot_empty: bool, parity: str, ctx: ReadContext
) -> list[tuple[str, str]]:
    """(agent, human) pairs -> speaker-tagged utterances, with TiO's InViG reading.

    ``first_slot_empty``: the first pair is ``["", request]`` (InViG): its empty agent slot
    is checked, never assumed, and dropped. A last pair whose human slot is empty means
    the dialog ends with the agent: for grounding the region would not be the target
    (spec §4), so the record is rejected (``dialog_parity``) or, with
    ``parity="repair"``, that unanswered agent turn is dropped (counted).
    """
    if not pairs:
        raise RecordError("dialog_empty", "the dialog has no pairs")
    for i, pair in enumerate(pairs):
        if len(pair) != 2 or not all(isinstance(x, str) for x in pair):
            raise RecordError("dialog_malformed", f"dialog pair {i} is not two strings")
    if first_slot_empty:
        if pairs[0][0].strip():
            raise RecordError(
                "dialog_first_slot_not_empty",
                "expected the first pair to be ['', request], but its first slot is not empty",
            )
        flat: list[tuple[str, str]] = [("human", pairs[0][1])]
        rest = pairs[1:]
    else:
        flat, rest = [], pairs
    for agent, human in rest:
        flat.append(("agent", agent))
        flat.append(("human", human))
    if len(flat) > 1 and not flat[-1][1].strip():
        if parity != "repair":
            raise RecordError(
                "dialog_parity",
                "the dialog ends with an unanswered agent turn, so the region would not be "
                "the grounding target",
            )
        ctx.counters["repaired/dialog_parity"] += 1
        flat = flat[:-2]
    if any(not text.strip() for _, text in flat):
        raise RecordError("utterance_empty", "the dialog has an empty utterance")
    return flat
