"""Output helpers: counted, deterministic writers. :class:`_Run` counts every file and image
written and draws images in the run's style; the gzip, jsonl and parquet writers stream
their records and give the same bytes on every run (gzip mtime 0, no file name), and hub
parquet schemas carry the ``huggingface`` metadata of the real files.
"""

from __future__ import annotations

import gzip
import io
import json
import random
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Self, TypeVar

import pyarrow as pa
import pyarrow.parquet as pq

from tio_data.demo.photos import PHOTO, SYNTHETIC, DemoImages, Family, PhotoRenderer
from tio_data.demo.scene import _ImageSpec, _render
from tio_data.demo.sharing import NO_SHARING, Accept, SharedImages, Taker

_BATCH_ROWS = 128  # parquet rows buffered before a row group is written
_OPENIMAGES_DIR = "openimages"  # the source folder whose images are OpenImages-sized


@dataclass
class _Run:
    """The output root, how images look, and what has been written under it.

    Images go through :meth:`write_image`; with photo images (``style.photo``) they are
    rendered by ``renderer`` in worker processes while the records are written, so a caller
    that needs an image's bytes asks :meth:`image_bytes`, which waits for that file.

    A profile run (:mod:`tio_data.demo.profile`) also sets ``counts`` (records per
    ``"{source}/{split}"``, in place of the writers' defaults times ``scale``), ``shared``
    (images reused across sources) and ``photo_every``/``photo_limit`` (every k-th image a
    photo-like JPEG of real size, at most that many, in a tree of small ones).
    """

    root: Path
    seed: int
    style: DemoImages = SYNTHETIC
    renderer: PhotoRenderer | None = None
    files: int = 0
    images: int = 0
    counts: Mapping[str, int] = field(default_factory=dict)
    shared: SharedImages | None = None
    photo_every: int = 0
    photo_limit: int = 0
    photos: int = 0
    bulk: bool = False  # a profile tree: cheaper draws where the exact ones cost minutes
    variants: bool = True  # the other formats of a source (variants/); a profile has none
    _sizes_drawn: int = 0
    _photo_next: bool = False

    def n(self, key: str, default: int) -> int:
        """Records of ``"{source}/{split}"``: the profile's count, else ``default``."""
        return self.counts.get(key, default)

    def taker(self, rng: random.Random, consumer: str, accept: Accept) -> Taker:
        """Earlier sources' images ``consumer`` may reuse (none without sharing)."""
        if self.shared is None:
            return NO_SHARING
        return self.shared.taker(rng, consumer, accept)

    def path(self, rel: str) -> Path:
        """Path of a new output file (parents created); counts it as written."""
        p = self.root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        self.files += 1
        return p

    def image_size(self, rng: random.Random, family: Family) -> tuple[int, int]:
        """(width, height) in pixels of a new image of ``family`` ("coco": COCO, VisDial and
        cc_sbu_align; "openimages": OpenImages and InViG), drawn from the source's ``rng``."""
        if self.style.photo:
            return self.style.size(rng, family)
        self._photo_next = False
        if self.photo_every and self.photos < self.photo_limit:
            self._sizes_drawn += 1
            if self._sizes_drawn % self.photo_every == 1 or self.photo_every == 1:
                self._photo_next = True
                return PHOTO.size(rng, family)
        return self.style.small_size(rng)

    def write_image(self, source_dir: str, spec: _ImageSpec) -> None:
        path = self.path(f"{source_dir}/{spec.rel_path}")
        self.images += 1
        if self.shared is not None:
            self.shared.add(source_dir, spec)
        photo, self._photo_next = self._photo_next, False
        if photo:
            self.photos += 1
        if self.renderer is None or not (self.style.photo or photo):
            path.write_bytes(_render(spec, self.seed))
        else:
            family: Family = "openimages" if source_dir == _OPENIMAGES_DIR else "coco"
            self.renderer.submit(path, spec, family)

    def image_bytes(self, source_dir: str, spec: _ImageSpec) -> bytes:
        """The file of an image written earlier, once it is on disk."""
        path = self.root / source_dir / spec.rel_path
        if self.renderer is not None:
            self.renderer.wait(path)
        return path.read_bytes()

    def has_file(self, rel: str) -> bool:
        """Whether ``rel`` was written, or is queued to be."""
        path = self.root / rel
        return path.exists() or (self.renderer is not None and self.renderer.pending(path))


def _gzip_member(data: bytes) -> bytes:
    """One gzip member with a fixed header (mtime 0, no file name): byte-identical across runs."""
    buf = io.BytesIO()
    with gzip.GzipFile(fileobj=buf, mode="wb", mtime=0, filename="") as gz:
        gz.write(data)
    return buf.getvalue()


class _GzipLines:
    """A ``.jsonl.gz`` written as a stream; raw bytes may follow the first member."""

    def __init__(self, path: Path) -> None:
        self._raw = path.open("wb")
        self._gz: gzip.GzipFile | None = gzip.GzipFile(
            fileobj=self._raw, mode="wb", mtime=0, filename=""
        )
        self.lines = 0

    def write(self, line: bytes) -> None:
        assert self._gz is not None, "member already ended"
        self._gz.write(line + b"\n")
        self.lines += 1

    def append_raw(self, data: bytes) -> None:
        """Append bytes after the current member (ending it), e.g. a broken second member."""
        self._end_member()
        self._raw.write(data)

    def _end_member(self) -> None:
        if self._gz is not None:
            self._gz.close()  # writes the trailer; the raw file stays open
            self._gz = None

    def close(self) -> None:
        self._end_member()
        self._raw.close()


class _JsonLines:
    """A plain ``.jsonl`` file written as a stream."""

    def __init__(self, path: Path) -> None:
        self._f = path.open("wb")

    def write(self, line: bytes) -> None:
        self._f.write(line + b"\n")

    def close(self) -> None:
        self._f.close()


_HF_DTYPES = {"string": "string", "double": "float64", "int64": "int64", "binary": "binary"}


def _hf_feature(t: pa.DataType, name: str) -> Any:
    """The ``datasets`` feature (2023 JSON form) of a column, so ``image`` decodes as Image."""
    if name == "image" and pa.types.is_struct(t):
        return {"_type": "Image"}
    if pa.types.is_list(t):
        inner = t.value_type
        if pa.types.is_struct(inner):
            return [_hf_feature(inner, "")]
        return {"feature": _hf_feature(inner, ""), "_type": "Sequence"}
    if pa.types.is_struct(t):
        return {f.name: _hf_feature(f.type, f.name) for f in t}
    return {"dtype": _HF_DTYPES[str(t)], "_type": "Value"}


def _hub_schema(fields: list[tuple[str, pa.DataType]]) -> pa.Schema:
    """A hub-style schema carrying the ``huggingface`` metadata the hub's parquet files have."""
    schema = pa.schema(fields)
    features = {f.name: _hf_feature(f.type, f.name) for f in schema}
    meta = json.dumps({"info": {"features": features}})
    return schema.with_metadata({b"huggingface": meta.encode()})


class _ParquetRows:
    """Rows buffered into row groups of ``_BATCH_ROWS``, so big splits stream to disk."""

    def __init__(self, path: Path, schema: pa.Schema) -> None:
        self._schema = schema
        self._writer = pq.ParquetWriter(path, schema)
        self._rows: list[dict[str, Any]] = []
        self.count = 0

    def write(self, row: dict[str, Any]) -> None:
        self._rows.append(row)
        self.count += 1
        if len(self._rows) >= _BATCH_ROWS:
            self._flush()

    def _flush(self) -> None:
        if self._rows:
            self._writer.write_table(pa.Table.from_pylist(self._rows, schema=self._schema))
            self._rows = []

    def close(self) -> None:
        self._flush()
        self._writer.close()


_W = TypeVar("_W", _GzipLines, _JsonLines, _ParquetRows)


class _Writers:
    """A group of open writers closed together, whatever happens."""

    def __init__(self) -> None:
        self._open: list[_GzipLines | _JsonLines | _ParquetRows] = []

    def add(self, writer: _W) -> _W:
        self._open.append(writer)
        return writer

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        for w in self._open:
            w.close()


def _dumps(record: Any) -> bytes:
    """One JSON line as the real files have it: default separators, NaN allowed."""
    return json.dumps(record).encode("utf-8")


DemoWriter = Callable[["_Run", int, bool, list[dict[str, Any]]], dict[str, int]]


@dataclass(frozen=True)
class DemoSource:
    """A source's demo writer, registered by its module (:func:`demo_writer`): the demo
    tree has no list of sources to edit."""

    name: str  # the adapter's name
    order: int  # sources are written in this order (it fixes the tree's bytes)
    folders: tuple[str, ...]  # the top-level folders it writes (an overwrite removes them)
    write: DemoWriter  # (run, scale, bad_records, rejects) -> good records per "source/split"


DEMO_SOURCES: dict[str, DemoSource] = {}


def demo_writer(
    name: str, *, order: int, folders: tuple[str, ...]
) -> Callable[[DemoWriter], DemoWriter]:
    """Decorator: register ``write`` as the demo writer of the adapter ``name``."""

    def register(write: DemoWriter) -> DemoWriter:
        if name in DEMO_SOURCES:
            raise ValueError(f"demo writer {name!r} is registered twice")
        DEMO_SOURCES[name] = DemoSource(name, order, folders, write)
        return write

    return register
