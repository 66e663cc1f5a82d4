"""The file names of a build folder (OUT, or an object store prefix), spelt once: the
pipeline writes them, the object store publishes them, the tools read them."""

from __future__ import annotations

MANIFEST = "manifest.json"  # written last: its presence means the build finished
REJECTS = "rejects.jsonl"
EVALUATION_IMAGES = "evaluation_images.json"  # the evaluation images kept out of train
CARD = "README.md"  # the dataset card
LOCK = ".tio-data.lock"  # held while a build (or a publish) runs there
DELETING = f".{MANIFEST}.deleting"  # an --overwrite in progress: the old manifest
PUBLISHING = ".tio-data.publish.json"  # an unfinished publish: its files and fingerprint
SIDE_FILES = (REJECTS, EVALUATION_IMAGES)  # beside the shards, copied as they are by exports
SHARD_SUFFIXES = (".tar", ".parquet", ".stats.json")  # the files of one shard
STATS_SUFFIX = ".stats.json"


def shard_stem(split: str, index: int) -> str:
    """``train-000042``: a shard's name without suffix (no dots: a webdataset key rule)."""
    return f"{split}-{index:06d}"


def shards_txt_name(split: str) -> str:
    return f"{split}.shards.txt"


def wids_index_name(split: str) -> str:
    return f"{split}.wids.json"
