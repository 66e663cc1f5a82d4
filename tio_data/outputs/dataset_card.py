"""The files that make a build folder a dataset the hub tooling reads as it is: a dataset
card whose YAML header maps each split to its tars and declares every feature (so
``datasets.load_dataset(OUT)`` infers nothing), and each split's shard list and ``wids``
index (:func:`write_hub_files`).
"""

from __future__ import annotations

import re
import types
import typing
from collections import defaultdict
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin

import yaml
from pydantic import BaseModel

from tio_data.adapters import images_cited, source_reference
from tio_data.core.schema import ExportedImageGroup, ExportedSample, ImageGroup, Sample
from tio_data.io.files import atomic_write_text, dumps
from tio_data.outputs.names import CARD, shards_txt_name, wids_index_name

_SHARD = re.compile(r"^(?P<split>\w+)-(?P<index>[0-9]{6})\.tar$")
_DTYPES = {str: "string", int: "int64", float: "float64", bool: "bool"}


# --------------------------------------------------------------------------- features


def _yaml_type(annotation: Any) -> dict[str, Any]:
    """The ``datasets`` card YAML of one field's type (what ``Features._to_yaml_list``
    writes for it): ``{"dtype": ...}``, ``{"struct": [...]}`` or ``{"list": ..., "length": n}``.
    ``X | None`` is typed X: Arrow columns are nullable, a null needs no type of its own."""
    origin, args = get_origin(annotation), get_args(annotation)
    if origin in (Union, types.UnionType):
        (inner,) = [a for a in args if a is not type(None)]
        return _yaml_type(inner)
    if origin is typing.Annotated:
        return _yaml_type(args[0])
    if origin is Literal:
        return {"dtype": _DTYPES[type(args[0])]}
    if origin in (tuple, list):
        inner = _yaml_type(args[0])
        # a list of scalars is written `list: float64`, a list of structs `list: [fields]`
        item = inner.get("dtype", inner.get("struct", inner))
        if origin is tuple:  # a box: four floats (pixel xyxy)
            return {"list": item, "length": len(args)}
        return {"list": item}
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return {"struct": model_features_yaml(annotation)}
    if annotation in _DTYPES:
        return {"dtype": _DTYPES[annotation]}
    raise TypeError(f"no datasets feature for {annotation!r}")  # a new field type: add it


def model_features_yaml(model: type[BaseModel]) -> list[dict[str, Any]]:
    """The fields of ``model`` as the ``features`` list of a dataset card."""
    return [{"name": n, **_yaml_type(f.annotation)} for n, f in model.model_fields.items()]


def card_features(storage: str, *, exported: bool = False) -> list[dict[str, Any]]:
    """The features of a tar item: ``__key__`` and ``__url__`` (the webdataset builder
    adds them), ``jpg`` an image, ``json`` a Sample (per_sample) or an ImageGroup (their
    Exported variants for a ``tio-data export``)."""
    models = {
        (False, "per_sample"): Sample,
        (False, "grouped"): ImageGroup,
        (True, "per_sample"): ExportedSample,
        (True, "grouped"): ExportedImageGroup,
    }
    item = models[(exported, storage)]
    return [
        {"name": "__key__", "dtype": "string"},
        {"name": "__url__", "dtype": "string"},
        {"name": "jpg", "dtype": "image"},
        {"name": "json", "struct": model_features_yaml(item)},
    ]


# --------------------------------------------------------------------------- shard lists


def split_shard_names(manifest: dict[str, Any]) -> dict[str, list[str]]:
    """Each split's shard file names in index order (splits without a shard left out)."""
    names: dict[str, list[str]] = defaultdict(list)
    for entry in manifest["shards"]:
        names[entry["split"]].append(entry["name"])
    return {split: sorted(names[split]) for split in sorted(names)}


def shard_pattern(names: list[str]) -> str:
    """The brace pattern webdataset expands to exactly ``names`` (``train-{000000..000012}.tar``;
    one shard: its name). The names must be one split's consecutive shards."""
    found = [_SHARD.match(n) for n in names]
    if not names or not all(found):
        raise ValueError(f"not shard names of the form split-NNNNNN.tar: {names[:3]}")
    splits = {m["split"] for m in found if m}
    indices = [int(m["index"]) for m in found if m]
    if len(splits) != 1 or indices != list(range(indices[0], indices[0] + len(indices))):
        raise ValueError(f"not one split's consecutive shards: {names[0]} .. {names[-1]}")
    if len(names) == 1:
        return names[0]
    (split,) = splits
    return f"{split}-{{{indices[0]:06d}..{indices[-1]:06d}}}.tar"


def split_patterns(manifest: dict[str, Any]) -> dict[str, str]:
    """``manifest["splits"][split]["pattern"]`` for each split with shards."""
    return {split: shard_pattern(names) for split, names in split_shard_names(manifest).items()}


def wids_index(manifest: dict[str, Any], split: str, *, name: str | None = None) -> dict[str, Any]:
    """The split's wids shard index: the format ``wids`` reads (``widsindex`` writes it),
    urls relative to the index file (wids resolves them against its folder). ``nsamples``
    is the shard's tar items: samples, or image groups with ``storage: grouped``;
    ``filesize`` and ``sha256`` are the manifest's; ``name`` defaults to the recipe's."""
    entries = sorted(
        (e for e in manifest["shards"] if e["split"] == split), key=lambda e: e["name"]
    )
    if not entries:
        raise ValueError(f"split {split!r} has no shard")
    return {
        "__kind__": "wids-shard-index-v1",
        "wids_version": 1,
        "name": f"{name or manifest['recipe']['name']}-{split}",
        "shardlist": [
            {
                "url": e["name"],
                "nsamples": e["items"],
                "filesize": e["bytes"],
                "sha256": e["sha256"],
            }
            for e in entries
        ],
    }


# --------------------------------------------------------------------------- sources


TIO_CITATION = (
    "J. Xu, H. Zhang, Q. Si, Y. Li, X. Lan, T. Kong. Towards Unified Interactive Visual "
    "Grounding in The Wild. arXiv:2401.16699, 2024."
)


# --------------------------------------------------------------------------- the card


def _table(header: list[str], rows: list[list[Any]]) -> str:
    def cell(v: Any) -> str:
        text = "–" if v is None else f"{v:,}" if isinstance(v, int) else str(v)
        return text.replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def card_header(manifest: dict[str, Any], *, box_format: str | None = None) -> dict[str, Any]:
    """The YAML header: configs (each split's tars, listed by name) and dataset_info; an
    export's (``box_format``) declares its :class:`ExportedSample` fields."""
    shards = split_shard_names(manifest)
    name = manifest["recipe"]["name"]
    return {
        "pretty_name": f"tio-data {name}" + (f" ({box_format} boxes)" if box_format else ""),
        "license": "other",
        "license_name": "per-source",
        "tags": ["tio-data", "webdataset", "visual-grounding"],
        "configs": [
            {
                "config_name": "default",
                "default": True,
                "data_files": [{"split": s, "path": names} for s, names in shards.items()],
            }
        ],
        "dataset_info": {
            "config_name": "default",
            # no `splits`: datasets wants each split's Arrow size in bytes with it, which
            # only datasets can know; the counts are in the body and the manifest
            "features": card_features(manifest["storage"], exported=box_format is not None),
        },
    }


def _sources_section(manifest: dict[str, Any]) -> str:
    specs = manifest["recipe"]["resolved"]["sources"]
    rows, cited = [], {}
    for name in sorted(specs):
        ref = source_reference(name, specs[name])
        records = manifest["sources"].get(name, {})
        images = images_cited(specs[name]["adapter"])
        if ref is None:
            rows.append([name, specs[name]["adapter"], "see the source's terms", "–", "–"])
            continue
        rows.append(
            [
                name,
                ref.dataset,
                ref.licence,
                records.get("used"),
                "; ".join(r.dataset for r in images) or "its own",
            ]
        )
        for r in (ref, *images):
            cited[r.dataset] = r
    refs = [[r.dataset, r.files, r.licence, r.citation] for _, r in sorted(cited.items())]
    return "\n\n".join(
        [
            "## Sources\n\nThe corpus is derived from these datasets and inherits their terms: "
            "read each source's licence and terms of use before using or sharing it.",
            _table(["recipe source", "dataset", "licence", "records used", "images"], rows),
            _table(["dataset", "files read", "licence", "cite"], refs),
            f"TiO, whose training mixture the recipes reproduce: {TIO_CITATION}",
        ]
    )


def _counts_section(manifest: dict[str, Any]) -> str:
    per_task: dict[tuple[str, str, str], int] = defaultdict(int)
    for row in manifest["counts"]:
        per_task[(row["split"], row["source"], row["task"])] += row["samples"]
    splits = [
        [s, i["samples"], i["shards"], i["images"]] for s, i in sorted(manifest["splits"].items())
    ]
    paper = [
        [
            r["source"],
            r["images"],
            r["records"],
            r["samples"],
            r["paper_images"],
            r["paper_samples"],
        ]
        for r in manifest["paper_table"]
    ]
    return "\n\n".join(
        [
            "## Counts",
            _table(["split", "samples", "shards", "images"], splits),
            _table(
                ["split", "source", "task", "samples"],
                [[*k, n] for k, n in sorted(per_task.items())],
            ),
            "The training split beside TiO's table of its data. The paper's \"samples\" are "
            "records drawn (a game counts once whatever tasks render it): compare them with "
            "*records*; *samples* counts every task's sample.",
            _table(
                ["source", "images", "records", "samples", "paper: images", "paper: samples"],
                paper,
            ),
        ]
    )


def _loading_section(manifest: dict[str, Any]) -> str:
    splits = split_shard_names(manifest)
    if not splits:  # every planned sample failed at write time: nothing to load
        return "## Loading\n\nThis build has no shard: every split has 0 samples.\n"
    split = manifest["recipe"]["resolved"].get("train_split", "train")
    if split not in splits:
        split = next(iter(splits))
    pattern = shard_pattern(splits[split])
    grouped = manifest["storage"] == "grouped"
    item = (
        "one row per image group: `json.samples` holds its samples (storage: grouped)"
        if grouped
        else "one row per sample: `jpg` a PIL image, `json` the sample, "
        "`json.target.box` pixel xyxy in that image"
    )
    expand = ".compose(expand_groups)" if grouped else ""
    expand_import = "from tio_data.outputs.shard_reader import expand_groups\n" if grouped else ""
    grouped_item = ": an image group, not a sample" if grouped else ""
    return f"""## Loading

Each split's shards are listed in `{{split}}.shards.txt`, as a brace pattern in
`manifest.json` (`splits.{{split}}.pattern`), and indexed for random access in
`{{split}}.wids.json`. `OUT` below is this folder.

With `datasets` ({item}; the features above are declared, nothing is inferred):

```python
import datasets
OUT = "path/to/this/folder"
ds = datasets.load_dataset(OUT)
```

With `webdataset`:

```python
import webdataset as wds
{expand_import}OUT = "path/to/this/folder"
urls = OUT + "/{pattern}"  # a brace pattern: not an f-string
ds = wds.WebDataset(urls, shardshuffle=False, empty_check=False){expand}.decode("pil")
```

Random access with `wids` (item i is the split's i-th tar item{grouped_item}); wids
copies each shard to `/tmp/_wids_cache` and reuses the copy after a rebuild, unless
`localname` says where a shard is:

```python
import wids
from tio_data.loaders import ShardsInPlace
OUT = "path/to/this/folder"
index = OUT + "/{split}.wids.json"
ds = wids.ShardListDataset(index, localname=ShardsInPlace(), transformations=[])
```

With `tio_data.loaders` (per-sample items of either storage mode: the RGB image, the
sample JSON and its target box as pixel xyxy in that image, optionally resized to TiO's
512x512 input with the box transformed), for webdataset, a torch `DataLoader` or random
access:

```python
from tio_data.loaders import TIO_INPUT_SIZE, torch_dataset, wds_pipeline, wids_dataset
OUT = "path/to/this/folder"
ds = wds_pipeline(OUT, "{split}", resize=TIO_INPUT_SIZE)
train = torch_dataset(OUT, "{split}", resize=TIO_INPUT_SIZE, shuffle_shards=True)
item = wids_dataset(OUT, "{split}")[0]
```
"""


def card_text(manifest: dict[str, Any]) -> str:
    """The whole ``README.md``: YAML header, then the human-readable card."""
    recipe = manifest["recipe"]
    header = yaml.safe_dump(card_header(manifest), sort_keys=False, allow_unicode=True)
    description = recipe["resolved"].get("description", "").strip()
    about = (
        f"Built by tio-data {manifest['tool']['version']} (sample schema "
        f"{manifest['schema_version']}) from the recipe `{recipe['name']}`, sha256 "
        f"`{recipe['sha256']}` (the resolved recipe is in `manifest.json`), seed "
        f"{manifest['seed']}; storage `{manifest['storage']}`; {manifest['samples']:,} samples."
    )
    body = [
        f"# {recipe['name']}: a TiO training corpus",
        description or "(the recipe has no description)",
        about,
        _counts_section(manifest),
        _sources_section(manifest),
        _loading_section(manifest),
    ]
    return f"---\n{header}---\n\n" + "\n\n".join(part.rstrip("\n") for part in body) + "\n"


def _box_format_section(export: dict[str, Any]) -> str:
    fmt, boxes = export["box_format"], export["boxes"]
    rows = [
        ["example", f"`{fmt['example']}`"],
        ["units", fmt["units"]],
        ["axis order", fmt["axis_order"]],
        ["rounding", fmt["rounding"]],
        ["frame", fmt["frame"]],
        ["written from", fmt["source"]],
    ]
    return "\n\n".join(
        [
            f"## Boxes: {fmt['name']}",
            f"Every box of `src_text` and `tgt_text`, and `json.target.tokens`, is written in "
            f"{fmt['name']}'s box language instead of TiO's location tokens; `json.box_format` "
            "says so in each sample, and `json.target.box` is still pixel xyxy of the stored "
            "image. The text around the boxes is TiO's, byte for byte.",
            _table(["", fmt["name"]], rows),
            f"{boxes['from_target_box']:,} of the {boxes['boxes']:,} boxes are targets, "
            "re-encoded from their exact pixel box; the other "
            f"{boxes['from_tokens']:,} (detection answers' boxes) were decoded from TiO's "
            "tokens (within half a TiO bin, 0.05 % of the side) before being re-encoded.",
        ]
    )


def export_card_text(export: dict[str, Any], source: dict[str, Any]) -> str:
    """The ``README.md`` of a ``tio-data export``: the source build's card with the
    export's features, the box language and its precision (``export``, the
    :class:`~tio_data.outputs.export_manifest.ExportManifest` as JSON; ``source``, the build's
    manifest)."""
    fmt = export["box_format"]["name"]
    recipe = source["recipe"]
    header = yaml.safe_dump(
        card_header(source, box_format=fmt), sort_keys=False, allow_unicode=True
    )
    about = (
        f"Exported by tio-data {export['tool']['version']} from a build of the recipe "
        f"`{recipe['name']}` (manifest sha256 `{export['source']['manifest_sha256']}`, "
        f"made by tio-data {source['tool']['version']}, sample schema "
        f"{source['schema_version']}); storage `{export['storage']}`; "
        f"{export['samples']:,} samples. Its `manifest.json` describes the export, the "
        "source build's manifest the recipe."
    )
    body = [
        f"# {recipe['name']}, boxes in {fmt}: a TiO training corpus",
        recipe["resolved"].get("description", "").strip() or "(the recipe has no description)",
        about,
        _box_format_section(export),
        _counts_section(source),
        _sources_section(source),
        _loading_section(source),
    ]
    return f"---\n{header}---\n\n" + "\n\n".join(part.rstrip("\n") for part in body) + "\n"


def hub_file_names(manifest: dict[str, Any]) -> list[str]:
    """The names :func:`write_hub_files` writes for ``manifest`` (sorted)."""
    names = [CARD]
    for split in split_shard_names(manifest):
        names += [shards_txt_name(split), wids_index_name(split)]
    return sorted(names)


def write_hub_files(
    out: Path, manifest: dict[str, Any], *, export: dict[str, Any] | None = None
) -> list[str]:
    """Write the card, the shard lists and the wids indexes into ``out`` (each atomically);
    return the names written, for ``manifest["files"]``. The same manifest gives the same
    bytes. For an export, ``manifest`` is the source build's, ``export`` the export's
    manifest (as far as written: its shards, box format and counts).

    * ``README.md``: a dataset card. Its YAML header has ``configs`` whose ``data_files`` map
      each split to its ``*.tar`` shards, so ``datasets.load_dataset(OUT)`` takes the
      webdataset builder and the tars (without it, the folder's parquet files win and the
      rows have no image), and ``dataset_info.features`` declaring the type of every JSON
      field, so that nothing is inferred from a shard's first samples (inference types a
      field ``null`` when it is null there, e.g. ``provenance.line`` of InViG's parquet rows,
      and fails on the first later value). The body: the recipe, the sources with their
      licences and citations, the counts beside TiO's paper, how to load it.
    * ``{split}.shards.txt``: the split's shard file names, one a line.
    * ``{split}.wids.json``: the split's ``wids`` index (webdataset's random-access reader:
      ``wids.ShardListDataset``), urls relative to the folder, so it can move.

    The features are written from the pydantic models (:class:`~tio_data.core.schema.Sample`, or
    :class:`~tio_data.core.schema.ImageGroup` for ``storage: grouped``) without importing
    ``datasets`` (an optional extra the build does not need); they are the YAML form of
    :func:`tio_data.outputs.hf_features.sample_features` (a test holds the two equal).

    With ``storage: grouped`` a tar item is an image group, not a sample: ``load_dataset``
    gives one row per group (``json.samples`` the list of its samples) and the wids index
    counts groups (``nsamples`` is wids' name for tar items). ``tio_data.loaders`` and
    ``tio_data.outputs.shard_reader`` give per-sample items for both modes.
    """
    out = Path(out)
    shards = manifest if export is None else {**manifest, "shards": export["shards"]}
    name = (
        None if export is None else f"{manifest['recipe']['name']}-{export['box_format']['name']}"
    )
    written = []
    for split, names in split_shard_names(shards).items():
        atomic_write_text(out / shards_txt_name(split), "".join(n + "\n" for n in names))
        index = wids_index(shards, split, name=name)
        atomic_write_text(out / wids_index_name(split), dumps(index) + "\n")
        written += [shards_txt_name(split), wids_index_name(split)]
    text = card_text(manifest) if export is None else export_card_text(export, shards)
    atomic_write_text(out / CARD, text)
    return sorted([*written, CARD])
