"""Reading a build's shards as per-sample items, whatever their storage mode: a grouped
shard's items (one image and the samples that show it, :func:`group_key`) are expanded
back into exactly the items a per-sample shard would hold (:func:`expand_groups`), so one
pipeline reads both. README, "Grouped storage", says how to shuffle them.
"""

from __future__ import annotations

import functools
import json
import os
import random
import re
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tio_data.io.files import dumps
from tio_data.outputs.names import MANIFEST

# img_{first 32 hex of the source image's sha256}[_e{epoch > 0}][_p{part > 0}]
GROUP_KEY_RE = re.compile(r"^img_([0-9a-f]{32})(?:_e([1-9][0-9]*))?(?:_p([1-9][0-9]*))?$")
_GROUP_MARK = b'"samples":'  # in a group's JSON, never in a sample's (no field of that name)
_MEMBERS = frozenset({"jpg", "json"})


class GroupedShardError(ValueError):
    """A grouped shard's item is malformed; the message names the shard and the key."""


def group_key(source_sha256: str, epoch: int = 0, part: int = 0) -> str:
    """The key of an image's group in a shard: the image (first 32 hex of the sha256 of
    its source bytes), the split's epoch when > 0, and the part when one image's samples
    fill more than one shard (the first part has none)."""
    key = f"img_{source_sha256[:32]}"
    if epoch > 0:
        key += f"_e{epoch}"
    if part > 0:
        key += f"_p{part}"
    return key


def _where(item: dict[str, Any]) -> str:
    return f"{item.get('__url__', '<no url>')}: group {item.get('__key__')!r}"


def _expand_one(item: dict[str, Any], group: dict[str, Any]) -> Iterator[dict[str, Any]]:
    key, where = item.get("__key__"), _where(item)
    members = {k for k in item if not k.startswith("__")}
    if members != _MEMBERS:
        raise GroupedShardError(f"{where}: has members {sorted(members)}, expected jpg and json")
    jpg = item["jpg"]
    if not isinstance(jpg, bytes | bytearray):
        raise GroupedShardError(f"{where}: jpg is not bytes (expand_groups runs before .decode)")
    if group.get("key") != key:
        raise GroupedShardError(f"{where}: its JSON says key {group.get('key')!r}")
    image, samples = group.get("image"), group["samples"]
    if not isinstance(image, dict) or not samples:
        raise GroupedShardError(f"{where}: a group needs an image and at least one sample")
    meta = {k: v for k, v in item.items() if k.startswith("__") and k != "__key__"}
    for i, sample in enumerate(samples):
        skey = sample.get("key") if isinstance(sample, dict) else None
        if not isinstance(skey, str) or not skey or "." in skey or "/" in skey:
            raise GroupedShardError(f"{where}: sample {i} has no valid key")
        if not _same_stored_image(sample.get("image"), image):
            raise GroupedShardError(f"{where}: sample {skey!r} has another image than its group")
        yield {"__key__": skey, **meta, "jpg": jpg, "json": dumps(sample).encode()}


def _same_stored_image(sample_image: object, group_image: dict[str, Any]) -> bool:
    """A sample's image is its group's in every field but ``global_id``: the same bytes
    may be another dataset's photo, and the sample keeps its record's id."""
    if not isinstance(sample_image, dict):
        return False
    return {**sample_image, "global_id": None} == {**group_image, "global_id": None}


def expand_groups(items: Iterable[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    """A webdataset stage: each group item becomes its samples' items, ``{"__key__":
    sample key, "__url__": ..., "jpg": the group's image bytes, "json": the sample's
    canonical JSON}``, exactly what a per-sample shard holds for them; other items pass
    through unchanged. Put it before ``.decode()``::

        wds.WebDataset(urls, shardshuffle=False).compose(expand_groups).decode("pil")

    A malformed group raises :class:`GroupedShardError` naming its shard and key (the
    structure is checked, not the schema: ``tio-data validate`` checks that)."""
    for item in items:
        data = item.get("json")
        if isinstance(data, dict) and "samples" in data:
            raise GroupedShardError(f"{_where(item)}: expand_groups must run before .decode()")
        if not isinstance(data, bytes | bytearray) or _GROUP_MARK not in data:
            yield item
            continue
        try:
            parsed = json.loads(data)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise GroupedShardError(f"{_where(item)}: its JSON does not parse: {exc}") from None
        if isinstance(parsed, dict) and isinstance(parsed.get("samples"), list):
            yield from _expand_one(item, parsed)
        else:
            yield item


def missing_split_text(out: str | Path, split: str) -> str:
    """Why a build folder has no shard of ``split``, for the loaders' errors: a split its
    manifest lists with 0 samples (a build may end with an empty evaluation split), a
    split it does not have, or no manifest at all."""
    manifest = Path(out) / MANIFEST
    try:
        splits = json.loads(manifest.read_text(encoding="utf-8"))["splits"]
    except (OSError, ValueError, KeyError, TypeError):
        return f"{out}: no shard of split {split!r} (and no readable manifest.json)"
    if isinstance(splits, dict) and split in splits:
        return f"{out}: split {split!r} has 0 samples in this build (no shard, no index)"
    known = ", ".join(sorted(splits)) if isinstance(splits, dict) else "?"
    return f"{out}: the build has no split {split!r} (it has: {known})"


def split_shards(out: str | Path, split: str) -> list[str]:
    """The shard files of ``split`` in a build folder, in index order: those its
    ``manifest.json`` lists, or, without a manifest (a folder of copied shards), the
    ``{split}-NNNNNN.tar`` files in it."""
    from tio_data.outputs.build_folder import load_build_manifest  # imports pydantic models

    out = Path(out)
    if os.path.lexists(out / MANIFEST):  # checked: plain shard names of this folder
        entries = load_build_manifest(out)["shards"]
        names = sorted(e["name"] for e in entries if e["split"] == split)
    else:
        names = sorted(p.name for p in out.glob(f"{split}-[0-9][0-9][0-9][0-9][0-9][0-9].tar"))
    if not names:
        raise FileNotFoundError(missing_split_text(out, split))
    return [str(out / n) for n in names]


def _urls(source: str | Path | Sequence[str | Path], split: str | None) -> list[str] | str:
    """A build folder and a split, or shard paths / a brace pattern, as webdataset urls."""
    if isinstance(source, str | Path) and Path(source).is_dir():
        if split is None:
            raise ValueError(f"{source} is a build folder: name the split to read")
        return split_shards(source, split)
    if split is not None:
        raise ValueError("split is only for a build folder; got shard urls")
    if isinstance(source, str | Path):
        return str(source)
    return [str(u) for u in source]


def sample_pipeline(
    source: str | Path | Sequence[str | Path],
    split: str | None = None,
    *,
    shuffle_shards: bool = False,
    shuffle_buffer: int = 0,
    seed: int = 0,
) -> Any:
    """The webdataset pipeline of per-sample items (raw bytes: add ``.decode(...)``) over
    a build folder's split (``sample_pipeline("corpus/ivg", "train")``) or shard urls, of
    either storage mode. Shards are split over distributed ranks and DataLoader workers
    by webdataset (``split_by_node``, ``split_by_worker``), and a worker or rank left
    without a shard yields nothing rather than failing (``empty_check=False``); when a
    split has fewer shards than workers x ranks, use ``ShardSamples``, which splits by
    item. ``shuffle_shards`` reshuffles the shard order each time the pipeline is iterated
    in a process (webdataset's ``detshuffle``: with DataLoader workers, use
    ``persistent_workers=True`` or the order repeats every epoch); ``shuffle_buffer``: see
    the module's shuffling rule."""
    import webdataset as wds

    urls = _urls(source, split)
    n_urls = len(urls) if isinstance(urls, list) else len(wds.shardlists.expand_urls(urls))
    ds = wds.WebDataset(
        urls,
        shardshuffle=n_urls if shuffle_shards else False,
        detshuffle=shuffle_shards,
        seed=seed,
        nodesplitter=wds.split_by_node,
        workersplitter=wds.split_by_worker,
        empty_check=False,
    ).compose(expand_groups)
    if shuffle_buffer > 0:
        ds = ds.shuffle(shuffle_buffer, initial=shuffle_buffer)
    return ds


def buffer_shuffle(
    items: Iterable[dict[str, Any]], size: int, rng: random.Random
) -> Iterator[dict[str, Any]]:
    """Shuffle a stream through a buffer of ``size`` items: each item leaves at a uniform
    random slot of the buffer, so it stays about ``size`` picks."""
    buf: list[dict[str, Any]] = []
    for item in items:
        if len(buf) < size:
            buf.append(item)
            continue
        j = rng.randrange(size)
        yield buf[j]
        buf[j] = item
    rng.shuffle(buf)
    yield from buf


def _tar_items(urls: Iterable[str]) -> Iterator[dict[str, Any]]:
    """The raw items of each shard in turn, as webdataset reads them; each shard is closed
    when read (webdataset's own opener leaves that to the garbage collector)."""
    import webdataset as wds
    from webdataset.tariterators import group_by_keys, tar_file_expander

    for url in urls:
        with wds.gopen(url, "rb") as stream:
            yield from group_by_keys(tar_file_expander([{"url": url, "stream": stream}]))


@dataclass
class ShardReader:
    """The torch-free part of ``ShardSamples``: which raw items a consumer (one
    DataLoader worker of one rank) reads in an epoch, expanded and shuffled.

    With at least as many shards as consumers, consumer ``c`` of ``n`` reads shards
    ``c, c + n, ...`` of the epoch's shard order; with fewer, every consumer reads every
    shard and keeps raw items (groups, or per-sample items) ``c, c + n, ...``, so an image
    is read by one consumer and every sample comes out exactly once overall."""

    urls: list[str]
    shuffle_shards: bool = False
    shuffle_buffer: int = 0
    seed: int = 0

    def shard_order(self, epoch: int) -> list[str]:
        """The epoch's shard order: the same on every rank and worker (a function of seed
        and epoch), so that they split one list."""
        urls = list(self.urls)
        if self.shuffle_shards:
            random.Random(f"tio-data shards {self.seed} {epoch}").shuffle(urls)
        return urls

    def samples(self, consumer: int, consumers: int, epoch: int = 0) -> Iterator[dict[str, Any]]:
        if not 0 <= consumer < consumers:
            raise ValueError(f"consumer {consumer} is not in 0..{consumers - 1}")
        urls = self.shard_order(epoch)
        by_shard = len(urls) >= consumers
        mine = urls[consumer::consumers] if by_shard else urls
        raw = _tar_items(mine)
        if not by_shard:
            raw = (item for i, item in enumerate(raw) if i % consumers == consumer)
        items = expand_groups(raw)
        if self.shuffle_buffer > 0:
            rng = random.Random(f"tio-data samples {self.seed} {epoch} {consumer}")
            items = buffer_shuffle(items, self.shuffle_buffer, rng)
        return items


@functools.cache
def _shard_samples_class() -> type:
    try:
        import torch.distributed as dist
        from torch.utils.data import IterableDataset, get_worker_info
    except ModuleNotFoundError:
        raise ImportError(
            "tio_data.outputs.shard_reader.ShardSamples needs torch: pip install 'tio-data[torch]'"
        ) from None

    class ShardSamples(IterableDataset):
        """Per-sample items of a build's split (or of shard urls), either storage mode,
        for a torch ``DataLoader``::

            ds = ShardSamples("corpus/ivg", "train", shuffle_shards=True, shuffle_buffer=20_000)
            for epoch in range(n):
                ds.set_epoch(epoch)
                for item in DataLoader(ds, batch_size=None, num_workers=4): ...

        Items are raw (``__key__``, ``__url__``, ``jpg`` bytes, ``json`` bytes) unless
        ``transform`` maps them (it runs in the workers: decode there). Work is split over
        DataLoader workers and ranks (``rank``/``world_size``, else ``torch.distributed``
        when initialized, else one rank) as :class:`ShardReader` says. The epoch's order
        depends on the seed and on ``set_epoch``'s value plus the number of earlier
        iterations of this copy of the dataset (so persistent workers, which never see
        ``set_epoch``, still reshuffle). Ranks may get unequal sample counts: a DDP
        trainer should run a fixed number of steps per epoch."""

        def __init__(
            self,
            source: str | Path | Sequence[str | Path],
            split: str | None = None,
            *,
            shuffle_shards: bool = False,
            shuffle_buffer: int = 0,
            seed: int = 0,
            rank: int | None = None,
            world_size: int | None = None,
            transform: Callable[[dict[str, Any]], Any] | None = None,
        ) -> None:
            super().__init__()
            urls = _urls(source, split)
            if isinstance(urls, str):
                import webdataset as wds

                urls = list(wds.shardlists.expand_urls(urls))
            if (rank is None) != (world_size is None):
                raise ValueError("give both rank and world_size, or neither")
            if world_size is not None and not 0 <= rank < world_size:  # type: ignore[operator]
                raise ValueError(f"rank {rank} is not in 0..{world_size - 1}")
            self.reader = ShardReader(urls, shuffle_shards, shuffle_buffer, seed)
            self.rank, self.world_size = rank, world_size
            self.transform = transform
            self.epoch = 0
            self._iterations = 0

        def set_epoch(self, epoch: int) -> None:
            self.epoch = epoch

        def _rank_and_world(self) -> tuple[int, int]:
            if self.rank is not None and self.world_size is not None:
                return self.rank, self.world_size
            if dist.is_available() and dist.is_initialized():
                return dist.get_rank(), dist.get_world_size()
            return 0, 1

        def __getstate__(self) -> dict[str, Any]:
            # Spawned workers do not inherit the process group: resolve the rank here.
            state = dict(self.__dict__)
            state["rank"], state["world_size"] = self._rank_and_world()
            return state

        def __iter__(self) -> Iterator[Any]:
            rank, world = self._rank_and_world()
            info = get_worker_info()
            worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
            epoch = self.epoch + self._iterations
            self._iterations += 1
            items = self.reader.samples(rank * workers + worker, world * workers, epoch)
            if self.transform is None:
                return items
            return map(self.transform, items)

    ShardSamples.__module__ = __name__
    ShardSamples.__qualname__ = "ShardSamples"
    return ShardSamples


def __getattr__(name: str) -> Any:
    # ShardSamples subclasses torch's IterableDataset; torch is imported only when it is
    # asked for, so the rest of this module (and validate) works without torch.
    if name == "ShardSamples":
        return _shard_samples_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "GROUP_KEY_RE",
    "GroupedShardError",
    "ShardReader",
    "ShardSamples",  # noqa: F822 - provided by __getattr__ (needs torch)
    "buffer_shuffle",
    "expand_groups",
    "group_key",
    "sample_pipeline",
    "split_shards",
]
