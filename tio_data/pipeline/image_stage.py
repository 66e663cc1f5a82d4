"""Stage 2 of 5 (scan, images, plan, write, finalize), images: verify, transform and encode
each distinct image once. It runs before the draw, on the images of every record a split
may draw from, so that a record whose image is refused is a reject at its own position
and leaves its pool before ``n = int(p * count)`` is taken: TiO's totals hold, with no
shortfall, and writing a shard only copies bytes.
"""

from __future__ import annotations

import hashlib
import os
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from tio_data.core.boxes import oriented_size
from tio_data.core.images import (
    ImageError,
    ImageInfo,
    ImageTransform,
    ShardImage,
    embedded_path,
    prepare_shard_image,
    read_image,
)
from tio_data.io.files import tmp_path
from tio_data.pipeline.context import BuildContext
from tio_data.pipeline.pools import Analysis, load_scanned, pool_rows
from tio_data.pipeline.stages import read_arrow, write_arrow
from tio_data.pipeline.workdir import is_done, mark_done

IMAGES_PER_TASK = 256  # fixed: the slices (and so the pack files) do not depend on workers

_WANTED_COLUMNS = (
    "image_sha256",
    "image_path",
    "image_embedded",
    "image_format",
    "image_mode",
    "image_orientation",
    "image_width",
    "image_height",
)

INDEX_SCHEMA = pa.schema(
    [
        ("source_sha256", pa.string()),  # the key: sha256 of the source image's bytes
        ("ok", pa.bool_()),
        ("code", pa.string()),  # a reject reason when not ok
        ("message", pa.string()),
        ("pack", pa.int32()),  # the image task whose pack file holds the JPEG
        ("offset", pa.int64()),  # bytes into the pack file
        ("length", pa.int64()),
        ("sha256", pa.string()),  # of the stored JPEG
        ("width", pa.int32()),  # pixels of the stored JPEG
        ("height", pa.int32()),
        ("source_width", pa.int32()),  # pixels of the source, after EXIF orientation
        ("source_height", pa.int32()),
        ("source_format", pa.string()),
        ("converted", pa.bool_()),
        ("orientation", pa.int8()),
    ]
)


def list_wanted(ctx: BuildContext, a: Analysis) -> int:
    """Write ``wanted.arrow`` from the pools of ``a`` (the plan's own analysis), once: a
    rerun reuses it; returns the number of tasks.

    The driver lists the work (``wanted.arrow``: one row per distinct image, the first record
    that shows it giving the path, sorted by sha256); the tasks are fixed slices of that list
    (:data:`IMAGES_PER_TASK`), so their outputs do not depend on the number of workers. Each
    task reads an image, checks its bytes are those the scan hashed, verifies it (a full or
    reduced-size decode, or the header alone: ``images.verify``), applies EXIF orientation
    and colour conversion, optionally resizes, encodes once
    (:func:`tio_data.core.images.prepare_shard_image`), and appends the JPEG to its pack file,
    with an index row (offset, length, sha256, sizes) or the reason it was refused. The
    driver then merges the task indexes into one table, sorted by source sha256, that the
    write stage looks images up in: writing a shard only copies bytes.
    """
    wd = ctx.workdir
    if not wd.images_wanted.exists():
        pools = pool_rows(ctx, a)
        tables = []
        for source in a.sources:
            rows = [r for (_, s), r in pools.items() if s == source]
            if not rows:
                continue
            chosen = np.unique(np.concatenate(rows))
            t = load_scanned(ctx, source, _WANTED_COLUMNS).take(pa.array(chosen))
            tables.append(t.drop_columns(["file_index", "row"]))
        wd.images_wanted.parent.mkdir(parents=True, exist_ok=True)
        if tables:
            # the first record (sources by name, then scan order) that shows an image
            # names the file to read; any other has the same bytes
            wanted = pa.concat_tables(tables).combine_chunks()
            first = pc.sort_indices(
                pa.table({"sha": wanted.column("image_sha256"), "i": np.arange(wanted.num_rows)}),
                sort_keys=[("sha", "ascending"), ("i", "ascending")],
            )
            wanted = wanted.take(first)
            shas = wanted.column("image_sha256")
            keep = np.ones(wanted.num_rows, dtype=bool)
            if wanted.num_rows > 1:
                keep[1:] = ~np.asarray(pc.equal(shas[1:], shas[:-1]), dtype=bool)
            wanted = wanted.filter(pa.array(keep))
        else:
            wanted = pa.schema([_scan_field(c) for c in _WANTED_COLUMNS]).empty_table()
        write_arrow(wd.images_wanted, wanted)
    n = read_arrow(wd.images_wanted).num_rows
    return -(-n // IMAGES_PER_TASK)


def _scan_field(name: str) -> pa.Field:
    from tio_data.pipeline.stages import SCAN_INDEX_SCHEMA

    return SCAN_INDEX_SCHEMA.field(name)


def _refused(sha: str, err: ImageError) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(INDEX_SCHEMA.names)
    row.update(source_sha256=sha, ok=False, code=err.code, message=str(err))
    return row


def run_image_task(ctx: BuildContext, index: int) -> int:
    """Prepare one slice of the distinct images; returns how many (for progress)."""
    wd = ctx.workdir
    base = wd.image_task_base(index)
    if is_done(base):
        return read_arrow(wd.image_index_part(index)).num_rows
    wanted = read_arrow(wd.images_wanted).slice(index * IMAGES_PER_TASK, IMAGES_PER_TASK)
    transform = ImageTransform.from_spec(ctx.recipe.images)
    rows: list[dict[str, Any]] = []
    pack_path = wd.image_pack(index)
    tmp = tmp_path(pack_path)
    offset = 0
    with open(tmp, "wb") as pack:
        for w in wanted.to_pylist():
            sha = w["image_sha256"]
            try:
                shard = _prepare(ctx, w, transform)
            except ImageError as err:
                rows.append(_refused(sha, err))
                continue
            pack.write(shard.jpeg)
            rows.append(
                {
                    "source_sha256": sha,
                    "ok": True,
                    "code": None,
                    "message": None,
                    "pack": index,
                    "offset": offset,
                    "length": len(shard.jpeg),
                    "sha256": shard.sha256,
                    "width": shard.width,
                    "height": shard.height,
                    "source_width": shard.source_width,
                    "source_height": shard.source_height,
                    "source_format": shard.source_format,
                    "converted": shard.converted,
                    "orientation": shard.orientation,
                }
            )
            offset += len(shard.jpeg)
    os.replace(tmp, pack_path)
    write_arrow(wd.image_index_part(index), pa.Table.from_pylist(rows, schema=INDEX_SCHEMA))
    mark_done(base)
    return len(rows)


def _prepare(ctx: BuildContext, w: dict[str, Any], transform: ImageTransform) -> ShardImage:
    """One wanted image read, checked against what the scan hashed and read of its
    header, and prepared for the shards; an :class:`ImageError` when it cannot be."""
    wd, limits, sha = ctx.workdir, ctx.recipe.limits, w["image_sha256"]
    if w["image_path"] is not None:
        path = ctx.sources_root / w["image_path"]
    else:
        path = embedded_path(wd.images, w["image_embedded"] or "")
    oriented = (w["image_width"], w["image_height"])
    stored = oriented_size(*oriented, w["image_orientation"])  # its own inverse
    data = read_image(path, max_bytes=limits.max_image_bytes)
    if hashlib.sha256(data).hexdigest() != sha:
        raise ImageError("image_changed", "the file changed since the scan read it")
    scanned = ImageInfo(
        format=w["image_format"],
        width=stored[0],
        height=stored[1],
        orientation=w["image_orientation"],
        mode=w["image_mode"],
        sha256=sha,
    )
    shard = prepare_shard_image(
        data, scanned=scanned, transform=transform, max_pixels=limits.max_image_pixels
    )
    if (shard.source_width, shard.source_height) != oriented:
        raise ImageError(
            "image_size_mismatch",
            f"decoded {shard.source_width}x{shard.source_height}, the header said "
            f"{oriented[0]}x{oriented[1]}",
        )
    return shard


def merge_index(ctx: BuildContext, n_tasks: int) -> None:
    """One index for the write stage, in sha256 order (the slices already are)."""
    wd = ctx.workdir
    if wd.image_index.exists():
        return
    parts = [read_arrow(wd.image_index_part(i)) for i in range(n_tasks)]
    table = pa.concat_tables(parts) if parts else INDEX_SCHEMA.empty_table()
    write_arrow(wd.image_index, table.combine_chunks())


def image_failures(ctx: BuildContext) -> dict[str, tuple[str, str]]:
    """source sha256 -> (reason, message) of every image the stage refused; empty when the
    stage did not run (a header-only ``tio-data plan``)."""
    path = ctx.workdir.image_index
    if not path.exists():
        return {}
    t = read_arrow(path)
    t = t.filter(pc.invert(t.column("ok")))  # a mask, not an expression: no query engine
    return {
        r["source_sha256"]: (r["code"], r["message"])
        for r in t.select(["source_sha256", "code", "message"]).to_pylist()
    }


def stage_summary(ctx: BuildContext) -> dict[str, Any]:
    """What the stage did, for the manifest: the transform, the codec and the totals."""
    transform = ImageTransform.from_spec(ctx.recipe.images)
    t = read_arrow(ctx.workdir.image_index)
    ok = t.filter(t.column("ok"))
    refused = Counter(t.filter(pc.invert(t.column("ok"))).column("code").to_pylist())
    return {
        "mode": transform.mode,
        "max_side": transform.max_side,
        "quality": transform.quality if transform.mode == "reencode" else None,
        "verify": transform.verify,
        "codec": transform.codec,
        "codec_version": transform.codec_version(),
        "distinct": t.num_rows,
        "stored": ok.num_rows,
        "converted": int(pc.sum(ok.column("converted")).as_py() or 0),
        "resized": int(
            pc.sum(pc.not_equal(ok.column("width"), ok.column("source_width"))).as_py() or 0
        ),
        "stored_bytes": int(pc.sum(ok.column("length")).as_py() or 0),
        "refused": dict(sorted(refused.items())),
    }


@dataclass(frozen=True)
class StoredImage:
    """A prepared image as the write stage uses it (one row of the merged index)."""

    sha256: str
    source_sha256: str
    width: int
    height: int
    source_width: int
    source_height: int
    source_format: str
    converted: bool
    orientation: int
    pack: int
    offset: int
    length: int


class StoredImages:
    """The prepared images a write task needs: looked up in the merged index once per
    shard, read from the pack files by offset (no decode, no source file opened)."""

    def __init__(self, ctx: BuildContext, source_sha256s: list[str]) -> None:
        self._wd = ctx.workdir
        index = read_arrow(self._wd.image_index)
        wanted = pa.array(sorted(set(source_sha256s)), pa.string())
        rows = index.filter(pc.is_in(index.column("source_sha256"), wanted))
        self._by_sha: dict[str, StoredImage] = {}
        for r in rows.to_pylist():
            if not r["ok"]:  # the plan rejected its records: a bug if a sample asks for it
                continue
            del r["ok"], r["code"], r["message"]
            self._by_sha[r["source_sha256"]] = StoredImage(**r)
        self._packs: dict[int, int] = {}

    def info(self, source_sha256: str) -> StoredImage:
        """The stored image's entry (size, hashes, where its bytes are); reads nothing."""
        image = self._by_sha.get(source_sha256)
        if image is None:
            raise RuntimeError(
                f"image sha256:{source_sha256} is not in the image stage's index: the plan "
                "drew a record whose image was not prepared"
            )
        return image

    def get(self, source_sha256: str) -> tuple[StoredImage, bytes]:
        image = self.info(source_sha256)
        fd = self._packs.get(image.pack)
        if fd is None:
            fd = os.open(self._wd.image_pack(image.pack), os.O_RDONLY)
            self._packs[image.pack] = fd
        data = os.pread(fd, image.length, image.offset)
        if len(data) != image.length:
            raise RuntimeError(f"pack {image.pack} is shorter than its index says")
        return image, data

    def close(self) -> None:
        for fd in self._packs.values():
            os.close(fd)
        self._packs.clear()
