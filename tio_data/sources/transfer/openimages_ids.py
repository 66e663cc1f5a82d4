"""Which OpenImages images a recipe needs, read from its sources tree."""

from __future__ import annotations

import gzip
import json
import re
from collections.abc import Iterator, Mapping
from pathlib import Path, PurePosixPath

import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from tio_data.adapters import get_adapter
from tio_data.adapters.openimages import BOX_FILES, OpenImagesAdapter
from tio_data.config.recipe import SourceSpec
from tio_data.core.image_ids import ImageIdError, global_image_id
from tio_data.sources.transfer.s3 import OPENIMAGES_SPLITS, ImageRequest

_SPLIT_RE = re.compile(r"(train|validation|valid|val|test)")
_SPLITS = {"valid": "validation", "val": "validation"}  # the others are their own name


def requests_from_tree(
    sources_root: Path, sources: Mapping[str, SourceSpec]
) -> dict[Path, list[ImageRequest]]:
    """The OpenImages images the recipe's ``sources`` reference, per image root (the
    folder that holds ``{split}/{ImageID}.jpg``), sorted by id. An id wanted in several
    splits' folders keeps the first source's order of splits.

    Why: only the images the recipe's records name are worth fetching (about 30K of 1.9M).
    They are named the way the adapters name them:

    * ``invig`` (``tio_data/adapters/invig.py``): hub v1 parquet rows carry ``image_path``
      (``{split}/{ImageID}.jpg`` under the image root) and ``global_image_id``; the raw
      release's lines carry a bare ``filename`` whose OpenImages split is not stated (the
      adapter looks in every split's folder, the record's own first, and so is the fetch);
      hub v2/v3 embed their images: nothing to fetch.
    * ``openimages`` (``tio_data/adapters/openimages.py``): the ImageIDs of each box CSV, in
      that CSV's split (``{split}/{ImageID}.jpg``), only those of the ``image_ids`` option
      when it is set (TiO's ~28K subset).

    So the box CSVs and the InViG files must be in place first (``fetch`` gets them before
    the images). Ids that are not OpenImages ids are skipped (the adapters reject them).
    """
    wanted: dict[Path, dict[str, tuple[str, ...]]] = {}
    for name, spec in sorted(sources.items()):
        if spec.adapter not in ("invig", "openimages"):
            continue
        adapter = get_adapter(spec.adapter)(name, spec, sources_root)
        if isinstance(adapter, OpenImagesAdapter):
            found = _openimages(adapter)
        else:
            found = _invig(adapter.root)
        into = wanted.setdefault(adapter.image_root, {})
        for image_id, splits in found:
            into[image_id] = into.get(image_id, ()) + tuple(
                s for s in splits if s not in into.get(image_id, ())
            )
    return {root: [ImageRequest(i, ids[i]) for i in sorted(ids)] for root, ids in wanted.items()}


def _openimages(adapter: OpenImagesAdapter) -> Iterator[tuple[str, tuple[str, ...]]]:
    only = adapter.wanted_ids()
    for split, names in BOX_FILES.items():
        for file_name in names:
            path = adapter.root / file_name
            if path.is_file():
                for image_id in _csv_ids(path):
                    if only is None or image_id in only:
                        yield image_id, (split,)


def _csv_ids(path: Path) -> list[str]:
    """The distinct ImageIDs of a box CSV (its first column by name), as the adapter
    normalizes them; malformed ones skipped."""
    try:
        frame = _csv_id_frame(path)
    except (pl.exceptions.PolarsError, OSError):
        return []  # unreadable or without an ImageID column: the build reports the file
    return sorted(i for i in frame["ImageID"].to_list() if i and _is_id(i))


def _csv_id_frame(path: Path) -> pl.DataFrame:
    return (
        pl.scan_csv(
            path,
            has_header=True,
            infer_schema=False,
            quote_char=None,
            truncate_ragged_lines=True,
            ignore_errors=True,
        )
        .select(pl.col("ImageID").str.strip_chars().str.to_lowercase())
        .unique()
        .collect()
    )


def _invig(root: Path) -> Iterator[tuple[str, tuple[str, ...]]]:
    for path in sorted(root.glob("*.parquet")) + sorted(root.glob("data/*.parquet")):
        yield from _invig_parquet(path)
    for path in sorted(root.glob("*.jsonl")) + sorted(root.glob("*.jsonl.gz")):
        split = _split_of(path)
        fallback = (split, *(s for s in OPENIMAGES_SPLITS if s != split))
        for name in _raw_file_names(path):
            stem = PurePosixPath(name).stem
            if _is_id(stem):
                yield stem.lower(), fallback


def _invig_parquet(path: Path) -> Iterator[tuple[str, tuple[str, ...]]]:
    """Hub v1 rows: ``image_path`` ``{split}/{id}.jpg``; other schemas embed images."""
    try:
        columns = set(pq.read_schema(path).names)
    except (pa.ArrowException, OSError):
        return  # unreadable: the build reports it
    if "image_path" not in columns:
        return
    try:
        table = pq.read_table(path, columns=["image_path"])
    except (pa.ArrowException, OSError):
        return
    for value in table.column("image_path").to_pylist():
        if not isinstance(value, str):
            continue
        rel = PurePosixPath(value)
        split = rel.parts[0] if len(rel.parts) > 1 else _split_of(path)
        if _is_id(rel.stem) and split in OPENIMAGES_SPLITS:
            yield rel.stem.lower(), (split,)


def _raw_file_names(path: Path) -> Iterator[str]:
    opener = gzip.open if path.name.endswith(".gz") else open
    try:
        with opener(path, "rt", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                try:
                    record = json.loads(line)
                except ValueError:
                    continue
                name = record.get("filename") if isinstance(record, dict) else None
                if isinstance(name, str):
                    yield name
    except (OSError, EOFError):  # a cut gzip: the names read so far; the build reports it
        return


def _split_of(path: Path) -> str:
    m = _SPLIT_RE.search(path.name)
    return _SPLITS.get(m.group(1), m.group(1)) if m else "train"


def _is_id(text: str) -> bool:
    try:
        global_image_id("openimages", text)
    except ImageIdError:
        return False
    return True
