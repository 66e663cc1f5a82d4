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
    perceptual_hash_of,
    prepare_shard_image,
    read_image,
)
from tio_data.io.files import tmp_path
from tio_data.pipeline.context import BuildContext
from tio_data.pipeline.pools import Analysis, as_bool, load_scanned, pool_rows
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
        ("phash", pa.uint64()),  # perceptual hash; null when near_duplicates is off
        ("hash_only", pa.bool_()),  # an evaluation image hashed, not stored (no pack)
        ("phash_crops", pa.list_(pa.uint64())),  # an evaluation image's crops' hashes
    ]
)


def list_wanted(ctx: BuildContext, a: Analysis) -> int:
    """Write ``wanted.arrow`` from the pools of ``a`` (the plan's own analysis), once: a
    rerun reuses it; returns the number of tasks. The pools' images come first (sha256
    order), then, for the near-copy check, the evaluation images that are not among them
    (``hash_only``: hashed, not stored); ``evaluation`` marks every evaluation image (its
    crops are hashed too: ``leakage.crops``).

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
        stored = _distinct_images(
            ctx, a, {s: [r for (_, x), r in pools.items() if x == s] for s in a.sources}
        )
        stored = stored.append_column("hash_only", pa.array(np.zeros(stored.num_rows, bool)))
        evaluated = stored.schema.empty_table().drop_columns(["hash_only"])
        if ctx.recipe.leakage.near_duplicates != "off":
            evaluated = _distinct_images(
                ctx, a, {s: [evaluation_rows(a, ctx.recipe.train_split, s)] for s in a.sources}
            )
        shas = evaluated.column("image_sha256")
        parts = [stored.append_column("evaluation", pc.is_in(stored.column("image_sha256"), shas))]
        only = evaluated.filter(pc.invert(pc.is_in(shas, stored.column("image_sha256"))))
        only = only.append_column("hash_only", pa.array(np.ones(only.num_rows, bool)))
        parts.append(only.append_column("evaluation", pa.array(np.ones(only.num_rows, bool))))
        wd.images_wanted.parent.mkdir(parents=True, exist_ok=True)
        write_arrow(wd.images_wanted, pa.concat_tables(parts).combine_chunks())
    n = read_arrow(wd.images_wanted).num_rows
    return -(-n // IMAGES_PER_TASK)


def evaluation_rows(a: Analysis, train_split: str, source: str) -> np.ndarray:
    """Scan rows of ``source`` whose image is an evaluation image the near-copy check
    compares against: first-seen records of an evaluation split, and training records
    excluded by id or bytes (an image named as an evaluation image)."""
    t = a.scanned[source]
    names = pa.array(a.eval_splits, pa.string())
    in_eval = as_bool(pc.is_in(t.column("split"), names)) & a.valid[source]
    return np.flatnonzero(in_eval | a.excluded[source])


def _distinct_images(ctx: BuildContext, a: Analysis, rows: dict[str, list[np.ndarray]]) -> pa.Table:
    """One row per distinct image (``_WANTED_COLUMNS``) of the given scan rows, sorted by
    sha256: the first record (sources by name, then scan order) that shows an image names
    the file to read; any other has the same bytes."""
    tables = []
    for source in a.sources:
        chosen = [r for r in rows.get(source, []) if len(r)]
        if not chosen:
            continue
        t = load_scanned(ctx, source, _WANTED_COLUMNS).take(
            pa.array(np.unique(np.concatenate(chosen)))
        )
        tables.append(t.drop_columns(["file_index", "row"]))
    if not tables:
        return pa.schema([_scan_field(c) for c in _WANTED_COLUMNS]).empty_table()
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
    return wanted.filter(pa.array(keep))


def _scan_field(name: str) -> pa.Field:
    from tio_data.pipeline.stages import SCAN_INDEX_SCHEMA

    return SCAN_INDEX_SCHEMA.field(name)


def _refused(sha: str, err: ImageError, hash_only: bool = False) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(INDEX_SCHEMA.names)
    row.update(source_sha256=sha, ok=False, code=err.code, message=str(err), hash_only=hash_only)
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
            hash_only = bool(w["hash_only"])
            crops = bool(w["evaluation"]) and ctx.recipe.leakage.crops
            try:
                data, scanned = _read_checked(ctx, w)
                if hash_only:
                    max_pixels = ctx.recipe.limits.max_image_pixels
                    rows.append(_hashed_only(sha, data, scanned, max_pixels, crops))
                    continue
                shard = _prepare(ctx, w, data, scanned, transform, crops)
            except ImageError as err:
                rows.append(_refused(sha, err, hash_only))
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
                    "phash": shard.phash,
                    "hash_only": False,
                    "phash_crops": list(shard.crop_hashes) if crops else None,
                }
            )
            offset += len(shard.jpeg)
    os.replace(tmp, pack_path)
    write_arrow(wd.image_index_part(index), pa.Table.from_pylist(rows, schema=INDEX_SCHEMA))
    mark_done(base)
    return len(rows)


def _read_checked(ctx: BuildContext, w: dict[str, Any]) -> tuple[bytes, ImageInfo]:
    """One wanted image's bytes, checked against what the scan hashed, and what the scan
    read of its header (stored size, before EXIF orientation)."""
    wd, limits, sha = ctx.workdir, ctx.recipe.limits, w["image_sha256"]
    if w["image_path"] is not None:
        path = ctx.sources_root / w["image_path"]
    else:
        path = embedded_path(wd.images, w["image_embedded"] or "")
    stored = oriented_size(w["image_width"], w["image_height"], w["image_orientation"])
    data = read_image(path, max_bytes=limits.max_image_bytes)
    if hashlib.sha256(data).hexdigest() != sha:
        raise ImageError("image_changed", "the file changed since the scan read it")
    scanned = ImageInfo(
        format=w["image_format"],
        width=stored[0],  # oriented_size is its own inverse
        height=stored[1],
        orientation=w["image_orientation"],
        mode=w["image_mode"],
        sha256=sha,
    )
    return data, scanned


def _prepare(
    ctx: BuildContext,
    w: dict[str, Any],
    data: bytes,
    scanned: ImageInfo,
    transform: ImageTransform,
    crops: bool,
) -> ShardImage:
    """One wanted image prepared for the shards (with its perceptual hash unless the
    recipe turns near-copies off, and its crops' for an evaluation image); an
    :class:`ImageError` when it cannot be."""
    shard = prepare_shard_image(
        data,
        scanned=scanned,
        transform=transform,
        max_pixels=ctx.recipe.limits.max_image_pixels,
        perceptual=ctx.recipe.leakage.near_duplicates != "off",
        crops=crops,
    )
    oriented = (w["image_width"], w["image_height"])
    if (shard.source_width, shard.source_height) != oriented:
        raise ImageError(
            "image_size_mismatch",
            f"decoded {shard.source_width}x{shard.source_height}, the header said "
            f"{oriented[0]}x{oriented[1]}",
        )
    return shard


def _hashed_only(
    sha: str, data: bytes, scanned: ImageInfo, max_pixels: int, crops: bool
) -> dict[str, Any]:
    """The index row of an evaluation image hashed for the near-copy check alone."""
    row: dict[str, Any] = dict.fromkeys(INDEX_SCHEMA.names)
    hashes = perceptual_hash_of(data, scanned=scanned, max_pixels=max_pixels, crops=crops)
    row.update(source_sha256=sha, ok=True, phash=hashes.image, hash_only=True)
    row["phash_crops"] = list(hashes.crops) if crops else None
    return row


def merge_index(ctx: BuildContext, n_tasks: int) -> None:
    """One index for the write stage, in sha256 order (the slices already are)."""
    wd = ctx.workdir
    if wd.image_index.exists():
        return
    parts = [read_arrow(wd.image_index_part(i)) for i in range(n_tasks)]
    table = pa.concat_tables(parts) if parts else INDEX_SCHEMA.empty_table()
    write_arrow(wd.image_index, table.combine_chunks().sort_by("source_sha256"))


def image_failures(ctx: BuildContext) -> dict[str, tuple[str, str]]:
    """source sha256 -> (reason, message) of every image the stage refused; empty when the
    stage did not run (a header-only ``tio-data plan``)."""
    path = ctx.workdir.image_index
    if not path.exists():
        return {}
    t = read_arrow(path)
    t = t.filter(pc.invert(t.column("ok")))  # a mask, not an expression: no query engine
    t = t.filter(pc.invert(t.column("hash_only")))  # not stored: their failure rejects nothing
    return {
        r["source_sha256"]: (r["code"], r["message"])
        for r in t.select(["source_sha256", "code", "message"]).to_pylist()
    }


def stage_summary(ctx: BuildContext) -> dict[str, Any]:
    """What the stage did, for the manifest: the transform, the codec and the totals."""
    transform = ImageTransform.from_spec(ctx.recipe.images)
    t = read_arrow(ctx.workdir.image_index)
    t = t.filter(pc.invert(t.column("hash_only")))  # evaluation images hashed, not stored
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
            if not r["ok"] or r["hash_only"]:  # a bug if a sample asks for it
                continue
            del r["ok"], r["code"], r["message"], r["phash"], r["hash_only"], r["phash_crops"]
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
