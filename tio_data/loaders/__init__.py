"""Loaders for trainers: a build's samples decoded, with their target box in the frame of
the image they come with, for either storage mode (:func:`decode_sample` says the item):
a webdataset pipeline (:func:`wds_pipeline`), a torch ``IterableDataset`` that gives every
sample exactly once over workers and ranks (:func:`torch_dataset`, batched by
:func:`collate_samples`), and random access by index (:func:`wids_dataset`).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import stat
import tempfile
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

from PIL import Image

from tio_data.core.boxes import BoxTuple, scale_box
from tio_data.outputs.build_folder import image_header_problem, load_build_manifest, read_build_text
from tio_data.outputs.dataset_card import wids_index_name
from tio_data.outputs.names import MANIFEST
from tio_data.outputs.shard_reader import missing_split_text, sample_pipeline

TIO_INPUT_SIZE = (512, 512)  # (width, height) of TiO's image input, pixels

Size = int | tuple[int, int] | None
Source = str | Path | Sequence[str | Path]


class LoaderError(ValueError):
    """An item the loaders cannot decode; the message names the shard and the key."""


def _size(resize: Size) -> tuple[int, int] | None:
    """``resize`` as (width, height) pixels: an int n is (n, n)."""
    if resize is None:
        return None
    pair = (resize, resize) if isinstance(resize, int) else resize
    if not (
        isinstance(pair, tuple)
        and len(pair) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in pair)
    ):
        raise ValueError(f"resize must be a positive int or (width, height), got {resize!r}")
    return pair


def _where(item: dict[str, Any]) -> str:
    return f"{item.get('__url__', '<no url>')}: {item.get('__key__')!r}"


def _decode_image(item: dict[str, Any], info: dict[str, Any]) -> Image.Image:
    """The item's JPEG as RGB, checked to be the size its JSON says (the frame of the box)."""
    problem = image_header_problem(item["jpg"])
    if problem is not None:  # checked before decoding: a bomb's header says its size
        raise LoaderError(f"{_where(item)}: the image is refused before decoding: {problem}")
    try:
        with Image.open(io.BytesIO(item["jpg"])) as img:
            image = img.convert("RGB")
    except (OSError, SyntaxError) as exc:  # what Pillow raises on bytes it cannot decode
        raise LoaderError(f"{_where(item)}: the image does not decode: {exc}") from None
    if image.size != (info["width"], info["height"]):
        raise LoaderError(
            f"{_where(item)}: the image is {image.size[0]}x{image.size[1]}, its JSON says "
            f"{info['width']}x{info['height']}"
        )
    return image


def _resized(image: Image.Image, size: tuple[int, int] | None) -> Image.Image:
    if size is None or image.size == size:
        return image
    return image.resize(size, Image.Resampling.BICUBIC)


def _box(sample: dict[str, Any], frame: tuple[int, int], size: tuple[int, int] | None) -> Any:
    target = sample["target"]
    if target is None:
        return None
    box: BoxTuple = tuple(target["box"])  # type: ignore[assignment]
    return box if size is None else scale_box(box, frame, size)


def _json(item: dict[str, Any]) -> dict[str, Any]:
    data = item.get("json")
    if not isinstance(data, bytes | bytearray):
        raise LoaderError(
            f"{_where(item)}: json is not bytes (decode with the loaders, not .decode())"
        )
    try:
        return json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise LoaderError(f"{_where(item)}: its JSON does not parse: {exc}") from None


def decode_sample(item: dict[str, Any], *, resize: Size = None) -> dict[str, Any]:
    """A raw per-sample item (``jpg`` and ``json`` bytes, as a per-sample shard or
    :func:`tio_data.outputs.shard_reader.expand_groups` gives it) as a loader item.

    Every loader yields the same item, for either storage mode (grouped shards are expanded
    by :mod:`tio_data.outputs.shard_reader`)::

        {"__key__": sample key, "__url__": its shard,
         "image": PIL RGB image (resized when asked),
         "json": the Sample as a dict (schemas/sample.schema.json),
         "box": the target box, pixel xyxy floats in ``image``'s frame, or None (no target)}

    ``resize`` resizes to TiO's input, :data:`TIO_INPUT_SIZE`: TiO's image processor warps
    every image to 512 x 512 with Pillow's bicubic filter (``T.Resize((512, 512),
    BICUBIC)`` in ``ofa_invig/common.py``; its ``preprocessor_config.json`` says
    ``shortest_edge: 512``, which ConvNeXt's processor also warps to a square at 384 and
    above). The box is scaled with :func:`tio_data.core.boxes.scale_box` (x by w'/w, y by h'/h);
    the location tokens in the texts are normalized and do not change.
    """
    sample = _json(item)
    if "samples" in sample:
        raise LoaderError(
            f"{_where(item)}: an image group: expand it first (tio_data.outputs.shard_reader)"
        )
    return _decoded(item, sample, resize, box=lambda frame, size: _box(sample, frame, size))


def decode_group(item: dict[str, Any], *, resize: Size = None) -> dict[str, Any]:
    """A raw image-group item (``storage: grouped``) as ``{"__key__", "__url__", "image",
    "json": the ImageGroup, "boxes": each sample's target box in the image's frame, or None}``."""
    group = _json(item)
    if "samples" not in group:
        raise LoaderError(f"{_where(item)}: not an image group")
    return _decoded(
        item,
        group,
        resize,
        boxes=lambda frame, size: [_box(s, frame, size) for s in group["samples"]],
    )


def _decoded(
    item: dict[str, Any],
    value: dict[str, Any],
    resize: Size,
    **boxes: Callable[[tuple[int, int], tuple[int, int] | None], Any],
) -> dict[str, Any]:
    """The loader item of a sample or an image group: its image decoded (and resized),
    its JSON, and its box field(s) (``box`` or ``boxes``) in the image's final frame."""
    size = _size(resize)
    image = _decode_image(item, value["image"])
    frame = image.size
    return {
        "__key__": item.get("__key__"),
        "__url__": item.get("__url__"),
        "image": _resized(image, size),
        "json": value,
        **{name: make(frame, size) for name, make in boxes.items()},
    }


def wds_pipeline(
    source: Source,
    split: str | None = None,
    *,
    resize: Size = None,
    shuffle_shards: bool = False,
    shuffle_buffer: int = 0,
    seed: int = 0,
) -> Any:
    """A webdataset pipeline of loader items over a build folder's split
    (``wds_pipeline("corpus/ivg", "train", resize=TIO_INPUT_SIZE)``) or shard urls, of
    either storage mode. Shards are split over ranks and DataLoader workers the
    webdataset way, a worker without a shard yields nothing; ``shuffle_shards`` and
    ``shuffle_buffer`` are :func:`tio_data.outputs.shard_reader.sample_pipeline`'s (the buffer holds
    the undecoded bytes; decoding runs after it)."""
    size = _size(resize)
    ds = sample_pipeline(
        source, split, shuffle_shards=shuffle_shards, shuffle_buffer=shuffle_buffer, seed=seed
    )
    return ds.map(partial(decode_sample, resize=size))


def torch_dataset(
    source: Source,
    split: str | None = None,
    *,
    resize: Size = None,
    shuffle_shards: bool = False,
    shuffle_buffer: int = 0,
    seed: int = 0,
    rank: int | None = None,
    world_size: int | None = None,
) -> Any:
    """A torch ``IterableDataset`` of loader items (needs torch: the ``torch`` extra),
    decoded in the DataLoader workers::

        train = torch_dataset("corpus/ivg", "train", resize=TIO_INPUT_SIZE,
                              shuffle_shards=True, shuffle_buffer=20_000)
        loader = DataLoader(train, batch_size=32, num_workers=4, collate_fn=collate_samples)
        for epoch in range(epochs):
            train.set_epoch(epoch)
            for batch in loader: ...

    It is :class:`tio_data.outputs.shard_reader.ShardSamples` (how work is split over workers and
    ranks, the epoch's order, unequal counts per rank: see there)."""
    from tio_data.outputs.shard_reader import ShardSamples

    size = _size(resize)
    return ShardSamples(
        source,
        split,
        shuffle_shards=shuffle_shards,
        shuffle_buffer=shuffle_buffer,
        seed=seed,
        rank=rank,
        world_size=world_size,
        transform=partial(decode_sample, resize=size),
    )


def collate_samples(items: list[dict[str, Any]]) -> dict[str, Any]:
    """A batch of loader items for a torch ``DataLoader`` (``collate_fn``)::

        {"__key__": [str], "image": uint8 tensor [B, 3, H, W], "box": float32 [B, 4]
         (pixel xyxy; NaN where a sample has no target), "has_box": bool [B],
         "src_text": [str], "tgt_text": [str], "json": [dict]}

    The images must share a size: load with ``resize=`` (e.g. TIO_INPUT_SIZE)."""
    import numpy as np
    import torch

    sizes = {item["image"].size for item in items}
    if len(sizes) != 1:
        raise ValueError(
            f"images of {len(sizes)} sizes in one batch ({sorted(sizes)[:3]}...): load with "
            "resize=TIO_INPUT_SIZE, or batch with your own collate_fn"
        )
    images = np.stack([np.asarray(item["image"], dtype=np.uint8) for item in items])
    nan = (float("nan"),) * 4
    return {
        "__key__": [item["__key__"] for item in items],
        "image": torch.from_numpy(images).permute(0, 3, 1, 2).contiguous(),
        "box": torch.tensor(
            [nan if i["box"] is None else i["box"] for i in items], dtype=torch.float32
        ),
        "has_box": torch.tensor([item["box"] is not None for item in items]),
        "src_text": [item["json"]["src_text"] for item in items],
        "tgt_text": [item["json"]["tgt_text"] for item in items],
        "json": [item["json"] for item in items],
    }


class ShardsInPlace:
    """A wids ``localname`` that reads each shard where it is.

    wids "downloads" a shard to its local name unless a file is there, under a lock file
    beside that name. Its default local name is a copy in ``/tmp/_wids_cache`` named after
    the url, which it reuses as long as it exists, also after the shard was rebuilt (a
    stale copy), and copying a local shard is a waste. Here the local name is a symlink,
    re-pointed at the shard at every open, in a private folder: no copy, nothing stale,
    and no file written beside the shards (a read-only corpus works)."""

    def __init__(self, folder: str | Path | None = None) -> None:
        default = Path(tempfile.gettempdir()) / f"tio-data-wids-{os.getuid()}"
        self.folder = Path(folder) if folder is not None else default

    def _check_folder(self) -> None:
        """The folder is ours alone: a shared temporary folder another user could write
        to would let them point our links at other files."""
        self.folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = os.lstat(self.folder)
        if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o022:
            raise PermissionError(
                f"{self.folder}: not a directory of this user that only it can write; "
                "give ShardsInPlace(folder) another one"
            )

    def __call__(self, url: str) -> str:
        path = Path(url.removeprefix("file://")).resolve()
        if not path.is_file():
            raise FileNotFoundError(f"{url}: no such shard")
        self._check_folder()
        digest = hashlib.sha256(str(path).encode("utf-8", "surrogateescape")).hexdigest()[:32]
        link = self.folder / f"{digest}-{path.name}"
        tmp = link.with_name(f".{link.name}.{os.getpid()}")
        tmp.unlink(missing_ok=True)
        os.symlink(path, tmp)
        os.replace(tmp, link)  # atomic: a concurrent reader sees the old or the new link
        return str(link)


def _read(member: Any) -> bytes:
    """A wids member's bytes (its mmap reader gives a BytesIO per member)."""
    return member.getvalue() if isinstance(member, io.BytesIO) else bytes(member)


def _wids_item(item: dict[str, Any], *, resize: tuple[int, int] | None) -> dict[str, Any]:
    """wids' raw item (``.jpg``/``.json`` streams, ``__shard__``) as a loader item."""
    members = {k for k in item if not k.startswith("__")}
    if members != {".jpg", ".json"}:
        raise LoaderError(f"{item.get('__shard__')}: {item.get('__key__')!r} has {sorted(members)}")
    raw = {"__key__": item["__key__"], "__url__": item["__shard__"]}
    raw.update(jpg=_read(item[".jpg"]), json=_read(item[".json"]))
    if b'"samples":' in raw["json"]:
        return decode_group(raw, resize=resize)
    return decode_sample(raw, resize=resize)


def _check_wids_index(out: Path, split: str) -> None:
    """The index lists only the split's shards of the folder's (checked) manifest, by
    plain name: an index edited to point at another file would have wids map it."""
    manifest = load_build_manifest(out)
    shards = {e["name"] for e in manifest["shards"] if e["split"] == split}
    name = wids_index_name(split)
    try:
        index = json.loads(read_build_text(out, name, max_bytes=64 << 20))
        urls = [entry["url"] for entry in index["shardlist"]]
    except (ValueError, RecursionError, KeyError, TypeError) as exc:
        raise LoaderError(f"{out / name}: not a wids index ({type(exc).__name__})") from None
    stray = [u for u in urls if u not in shards]
    if stray:
        raise LoaderError(f"{out / name}: lists {stray[0]!a}, not a {split} shard of the build")


def wids_dataset(out: str | Path, split: str, *, resize: Size = None) -> Any:
    """Random access to a build's split through its wids index (needs the ``wids``
    package): ``ds[i]`` is the i-th tar item of the split in shard order, as a loader
    item; with ``storage: grouped`` the i-th image group (:func:`decode_group`). Shards
    are read in place (:class:`ShardsInPlace`)."""
    import wids

    index = Path(out) / wids_index_name(split)
    if not index.is_file():
        if (Path(out) / MANIFEST).is_file():
            raise FileNotFoundError(f"{index}: no wids index: {missing_split_text(out, split)}")
        raise FileNotFoundError(f"{index}: no wids index (is {out} a finished build?)")
    _check_wids_index(Path(out), split)
    return wids.ShardListDataset(
        str(index),
        localname=ShardsInPlace(),
        transformations=[partial(_wids_item, resize=_size(resize))],
    )


__all__ = [
    "TIO_INPUT_SIZE",
    "LoaderError",
    "ShardsInPlace",
    "collate_samples",
    "decode_group",
    "decode_sample",
    "torch_dataset",
    "wds_pipeline",
    "wids_dataset",
]
