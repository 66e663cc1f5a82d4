"""``tio-data export``: a finished build with its boxes written in another model's box
language (``tio_data.core.boxes.BOX_FORMATS``: qwen-vl, qwen2.5-vl, florence2, kosmos2,
paligemma, shikra, ferret, or tio itself), as a new build folder: every location-token
span rewritten, everything else copied byte for byte, under the build's folder rules
and with a manifest of its own (:func:`export_build`).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tarfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import pyarrow as pa
import pyarrow.parquet as pq

from tio_data import __version__
from tio_data.core.boxes import (
    NUM_BINS,
    BoxFormat,
    bins_to_normalized,
    get_box_format,
    normalized_to_pixel,
)
from tio_data.errors import TioDataError
from tio_data.io.files import dumps, read_json, sha256_file, tmp_path, write_json
from tio_data.io.progress import ProgressBar, progress_bar
from tio_data.io.readers import parquet_file
from tio_data.io.shard_writer import ShardWriter
from tio_data.outputs.build_folder import (
    MAX_JSON_MEMBER_BYTES,
    BuildFolderError,
    build_file_problem,
    load_build_manifest,
    member_problem,
    open_build_file,
    read_build_text,
    read_member,
)
from tio_data.outputs.dataset_card import hub_file_names, write_hub_files
from tio_data.outputs.export_manifest import (
    BoxCounts,
    BoxFormatInfo,
    ExportManifest,
    ExportSource,
    ExportSplit,
)
from tio_data.outputs.manifest import ShardInfo, ToolInfo
from tio_data.outputs.names import (
    MANIFEST,
    SHARD_SUFFIXES,
    SIDE_FILES,
)
from tio_data.outputs.shard_files import SHARD_META_SCHEMA, ShardStats
from tio_data.pipeline.outdir import (
    OutputLock,
    create_out,
    empty_out,
    output_errors,
    remove_work,
    survey,
)
from tio_data.pipeline.workdir import WorkDir

EXPORT_VERSION = "1.1.0"  # of this folder layout and ExportManifest (1.1: dataset card)

_SPAN_RE = re.compile(r"<bin_(\d+)> <bin_(\d+)> <bin_(\d+)> <bin_(\d+)>")
_TOKEN_RE = re.compile(r"<bin_\d+>")
_MEMBER_RE = re.compile(r"^(?P<key>[A-Za-z0-9_-]+)\.(?P<ext>jpg|json)$")


class ExportError(TioDataError):
    """A source build that cannot be exported, or an output folder that cannot take the
    export; the message names the folder, shard or sample."""


def format_info(fmt: BoxFormat) -> BoxFormatInfo:
    """The codec's descriptive fields (the ones the model names), for the manifest."""
    return BoxFormatInfo.model_validate(fmt, from_attributes=True)


# ---------------------------------------------------------------- rewriting one sample


@dataclass
class _BoxTally:
    boxes: int = 0
    from_target_box: int = 0
    samples_with_boxes: int = 0
    targets: int = 0

    def counts(self) -> BoxCounts:
        return BoxCounts(
            boxes=self.boxes,
            from_target_box=self.from_target_box,
            from_tokens=self.boxes - self.from_target_box,
            samples_with_boxes=self.samples_with_boxes,
            targets=self.targets,
        )


def rewrite_text(
    text: str,
    fmt: BoxFormat,
    width: int,
    height: int,
    target: dict[str, Any] | None,
    *,
    where: str,
) -> tuple[str, int, int]:
    """``text`` with every TiO box span in ``fmt``'s language: (new text, spans, spans
    taken from the exact ``target["box"]`` because their tokens are ``target["tokens"]``).
    Other spans are decoded at the bin centre in the ``width`` x ``height`` frame. A
    location token outside a four-token span, or a bin above 999, is an error."""
    pieces: list[str] = []
    pos = n = exact = 0
    for m in _SPAN_RE.finditer(text):
        bins = [int(g) for g in m.groups()]
        if any(b >= NUM_BINS for b in bins):
            raise ExportError(f"{where}: bin out of range 0..{NUM_BINS - 1}: {m.group(0)!r}")
        if target is not None and m.group(0) == target["tokens"]:
            box = tuple(target["box"])
            exact += 1
        else:
            box = normalized_to_pixel(bins_to_normalized(bins), width, height)
        pieces += [text[pos : m.start()], fmt.encode(box, width, height)]
        pos, n = m.end(), n + 1
    pieces.append(text[pos:])
    stray = len(_TOKEN_RE.findall(text)) - 4 * n
    if stray:
        raise ExportError(f"{where}: {stray} location token(s) outside a four-token box")
    return "".join(pieces), n, exact


def rewrite_sample(
    sample: dict[str, Any], fmt: BoxFormat, tally: _BoxTally, *, where: str
) -> dict[str, Any]:
    """A sample's JSON with its boxes in ``fmt``'s language.

    Precision (pixel xyxy of the stored image). A span whose tokens are the sample's target
    (``target.tokens``: the region of a grounding answer, the ``#region:`` of an answer or
    caption task) is re-encoded from the exact ``target.box``: the exported box is as good as
    the language allows (:meth:`tio_data.core.boxes.BoxFormat.error_bound`). Any other span (the
    boxes of a detection answer: the sample keeps no pixel box for them) can only be decoded
    from TiO's tokens, at the bin's centre (``bin / 999`` of the side): within half a TiO bin
    (0.5/999 of the side, 0.05 %) of the annotated box, a whole bin (0.1 %) where TiO's clip
    to [0.001, 0.999] acted (a box touching the border); the language's own quantization then
    adds to that. The manifest counts both kinds (``boxes.from_target_box``,
    ``boxes.from_tokens``).
    """
    image = sample["image"]
    width, height = image["width"], image["height"]
    target = sample.get("target")
    out = dict(sample)
    spans = 0
    for name in ("src_text", "tgt_text"):
        out[name], n, exact = rewrite_text(
            sample[name], fmt, width, height, target, where=f"{where} {name}"
        )
        spans += n
        tally.boxes += n
        tally.from_target_box += exact
    tally.samples_with_boxes += int(spans > 0)
    if target is not None:
        out["target"] = {**target, "tokens": fmt.encode(target["box"], width, height)}
        tally.targets += 1
    out["box_format"] = fmt.name
    return out


# ---------------------------------------------------------------- reading a shard


class _HashingReader:
    """A file read front to back by tarfile's stream mode, hashed as it is read."""

    def __init__(self, fh: BinaryIO) -> None:
        self._fh = fh
        self.sha256 = hashlib.sha256()

    def read(self, n: int = -1) -> bytes:
        data = self._fh.read(n)
        self.sha256.update(data)
        return data

    def finish(self) -> str:
        while self.read(1 << 20):
            pass
        return self.sha256.hexdigest()


def _items(tar: tarfile.TarFile, shard: str) -> Iterator[tuple[str, bytes, bytes]]:
    """(key, jpg, json) per tar item, in order: each item is ``{key}.jpg`` then
    ``{key}.json`` (tio_data.io.shard_writer.ShardWriter)."""
    pending: tuple[str, bytes] | None = None
    for member in tar:
        found = _MEMBER_RE.match(member.name)
        problem = member_problem(member)
        if problem is not None or found is None:
            raise ExportError(f"{shard}: unexpected {problem or f'member {member.name!a}'}")
        data = read_member(tar, member)
        key, ext = found["key"], found["ext"]
        if ext == "jpg" and pending is None:
            pending = (key, data)
        elif ext == "json" and pending is not None and pending[0] == key:
            yield key, pending[1], data
            pending = None
        else:
            raise ExportError(
                f"{shard}: member {member.name!r} is not the jpg + json pair expected"
            )
    if pending is not None:
        raise ExportError(f"{shard}: item {pending[0]!r} has no json")


def _changed(path: Path) -> ExportError:
    return ExportError(
        f"{path} is not the shard its manifest lists (sha256 differs): the build changed or "
        "is damaged; run tio-data validate on it"
    )


@dataclass
class _ShardResult:
    info: ShardInfo
    keys: list[str]
    src_text: list[str]
    tgt_text: list[str]
    target_tokens: list[str | None]


def _export_shard(
    src: Path,
    entry: dict[str, Any],
    stage: Path,
    fmt: BoxFormat,
    *,
    grouped: bool,
    tally: _BoxTally,
    bar: ProgressBar,
) -> _ShardResult:
    """Read one source shard (checking it is the bytes its manifest says) and write its
    rewritten copy, same keys, same image bytes, under ``stage``."""
    name = entry["name"]
    keys: list[str] = []
    src_text: list[str] = []
    tgt_text: list[str] = []
    target_tokens: list[str | None] = []

    def rewritten(sample: dict[str, Any], where: str) -> dict[str, Any]:
        new = rewrite_sample(sample, fmt, tally, where=where)
        keys.append(new["key"])
        src_text.append(new["src_text"])
        tgt_text.append(new["tgt_text"])
        target_tokens.append(new["target"]["tokens"] if new["target"] else None)
        bar.update(1)
        return new

    def rewritten_item(key: str, raw: bytes) -> dict[str, Any]:
        doc = json.loads(raw)
        if not grouped:
            if doc.get("key") != key:
                raise ExportError(f"{name}: item {key!r} holds sample {doc.get('key')!r}")
            return rewritten(doc, f"{name}: {key!r}")
        if not isinstance(doc.get("samples"), list) or doc.get("key") != key:
            raise ExportError(f"{name}: item {key!r} is not an image group")
        return {
            **doc,
            "samples": [rewritten(s, f"{name}: {s.get('key')!r}") for s in doc["samples"]],
        }

    with open_build_file(src, name) as fh, ShardWriter(stage / name) as out:
        reader = _HashingReader(fh)
        try:
            with tarfile.open(fileobj=reader, mode="r|", bufsize=1 << 20) as tar:  # type: ignore[call-overload]
                for key, jpg, raw in _items(tar, name):
                    out.add(key, {"jpg": jpg, "json": dumps(rewritten_item(key, raw)).encode()})
        except (tarfile.TarError, ValueError, RecursionError, KeyError, TypeError) as exc:
            if reader.finish() != entry["sha256"]:
                raise _changed(src / name) from None
            if isinstance(exc, ExportError):
                raise
            what = f"{type(exc).__name__}: {str(exc)[:200]}"
            raise ExportError(f"{src / name} is malformed: {what}") from None
        if reader.finish() != entry["sha256"]:
            raise _changed(src / name)
    if len(keys) != entry["samples"]:
        raise ExportError(f"{name}: {len(keys)} samples, its manifest says {entry['samples']}")
    info = ShardInfo(
        name=name,
        split=entry["split"],
        epoch=entry["epoch"],
        samples=len(keys),
        items=out.items,
        bytes=out.bytes,
        sha256=out.sha256,
    )
    return _ShardResult(info, keys, src_text, tgt_text, target_tokens)


def _write_meta(
    src: Path, stage: Path, result: _ShardResult, fmt: BoxFormat, source_sha256: str
) -> list[str]:
    """The parquet and stats.json beside a rewritten shard (checked to be those of the
    source shard of ``source_sha256``: the manifest hashes neither); returns their names."""
    stem = result.info.name.removesuffix(".tar")
    parquet, stats = f"{stem}.parquet", f"{stem}.stats.json"
    try:  # the parquet is not hashed by the manifest: checked against the shard it was read
        with open_build_file(src, parquet) as fh:
            table = parquet_file(fh).read()  # read_table would import pyarrow.dataset
        keys = table.column("key").to_pylist()
    except FileNotFoundError:
        raise ExportError(f"{src / parquet}: missing (every shard has its parquet)") from None
    except (KeyError, OSError, pa.ArrowException) as exc:
        raise ExportError(f"{src / parquet}: not the shard's parquet: {str(exc)[:200]}") from None
    if keys != result.keys or table.schema.names != SHARD_META_SCHEMA.names:
        raise ExportError(f"{src / parquet}: its rows are not the samples of {result.info.name}")
    for column, values in (
        ("src_text", result.src_text),
        ("tgt_text", result.tgt_text),
        ("target_tokens", result.target_tokens),
    ):
        i = table.schema.get_field_index(column)
        table = table.set_column(i, column, pa.array(values, type=pa.string()))
    n = len(result.keys)
    table = table.append_column("box_format", pa.array([fmt.name] * n, type=pa.string()))
    tmp = tmp_path(stage / parquet)
    pq.write_table(table, tmp)
    tmp.replace(stage / parquet)
    try:
        shard_stats = json.loads(read_build_text(src, stats, max_bytes=MAX_JSON_MEMBER_BYTES))
        ShardStats.model_validate(shard_stats)
    except FileNotFoundError:
        raise ExportError(f"{src / stats}: missing (every shard has its stats.json)") from None
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, ValidationError
        raise ExportError(f"{src / stats}: not a shard's stats: {str(exc)[:200]}") from None
    if (shard_stats["shard"], shard_stats["sha256"], shard_stats["samples"]) != (
        result.info.name,
        source_sha256,
        result.info.samples,
    ):
        raise ExportError(f"{src / stats}: not the stats of {result.info.name} its manifest lists")
    shard_stats.update(bytes=result.info.bytes, sha256=result.info.sha256)
    write_json(stage / stats, shard_stats)
    return [parquet, stats]


# ---------------------------------------------------------------- the source and DEST


def read_source(out: Path) -> tuple[dict[str, Any], str]:
    """A finished tio-data build's manifest and its sha256; an :class:`ExportError` for
    anything else (no folder, no manifest, an export)."""
    path = out / MANIFEST
    try:
        manifest = load_build_manifest(out)  # its schema, plain shard names
    except BuildFolderError as exc:
        raise ExportError(str(exc)) from None
    if manifest["tool"]["name"] != "tio-data":
        raise ExportError(f"{path} is not a tio-data manifest")
    if manifest.get("kind") == "export":
        name = manifest.get("box_format", {}).get("name")
        raise ExportError(
            f"{out} is an export (box format {name}); export from the build it was made from"
        )
    with open_build_file(out, MANIFEST) as fh:
        return manifest, hashlib.file_digest(fh, "sha256").hexdigest()


def _marker(wd: WorkDir) -> dict[str, Any] | None:
    """What an unfinished export left in ``.work/config.json`` (its fingerprint and the
    files it moves into DEST), or None when ``.work`` is not an export's."""
    if not wd.config.is_file():
        return None
    try:
        config = read_json(wd.config)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return config if isinstance(config, dict) and "export" in config else None


def _prepare_dest(wd: WorkDir, fingerprint: dict[str, str], *, overwrite: bool) -> bool:
    """Make DEST (locked) ready for the export; True when it already holds this export,
    which is then left as it is.

    The output folder follows the build's rules (:mod:`tio_data.pipeline.outdir`): it is
    locked while written; a folder holding anything tio-data did not write is refused;
    another build or export is replaced only with ``overwrite``; the same export of the same
    build is left as it is. Everything is written under ``DEST/.work/export`` first and moved
    into place at the end, manifest last; a killed export is redone by the next run. The
    output is a pure function of the source build and the format: byte-identical on rerun.
    """
    contents = survey(wd)
    marker = _marker(wd)
    listed = set(marker["files"]) if marker else set()
    foreign = [n for n in contents.foreign if n not in listed]
    finished = contents.manifest
    if foreign:
        shown = ", ".join(foreign[:5]) + (
            f" and {len(foreign) - 5} more" if len(foreign) > 5 else ""
        )
        if not contents.ours:
            raise ExportError(
                f"{wd.out} is not empty and is not a tio-data output ({shown}); use another --out"
            )
        raise ExportError(
            f"{wd.out} holds entries tio-data did not write: {shown}; an output folder must hold "
            "only the export: move them away or use another --out"
        )
    same = finished is not None and finished.get("fingerprint") == fingerprint
    if same and not overwrite:
        if marker is not None:
            remove_work(wd)  # killed after its manifest was in place: only cleanup was left
        return True
    if finished is not None and not overwrite:
        what = "another export" if finished.get("kind") == "export" else "a tio-data build"
        raise ExportError(f"{wd.out} holds {what}; use another --out or --overwrite")
    if contents.unfinished and marker is None and not overwrite:
        raise ExportError(
            f"{wd.out} holds an unfinished tio-data build; use another --out or --overwrite"
        )
    for name in sorted(listed):  # an unfinished export's files already moved into DEST
        (wd.out / name).unlink(missing_ok=True)
    empty_out(wd, contents)  # manifest moved aside first, .work's config.json last
    return False


# ---------------------------------------------------------------- the export


def export_build(
    out: Path | str,
    box_format: str | BoxFormat,
    dest: Path | str,
    *,
    overwrite: bool,
    progress: bool,
) -> dict[str, Any]:
    """Export the finished build ``out`` with its boxes in ``box_format`` (a name of
    ``tio_data.core.boxes.BOX_FORMATS``, or a :class:`BoxFormat`) into the new folder ``dest``;
    returns the export's manifest.

    What changes, in every sample of every shard (per_sample and grouped storage alike):

    * each location-token span of ``src_text`` and ``tgt_text`` (four TiO tokens
      ``<bin_a> <bin_b> <bin_c> <bin_d>``: a ``#region:`` line, a ``region:`` answer, each
      ``- region:`` line of a detection answer) is replaced by the same box in the chosen
      language; the text around the spans is kept byte for byte (``region: `` and ``- `` stay);
    * ``target.tokens`` becomes the target box in that language (``target.box``, pixel xyxy
      of the stored image, is unchanged), so the JSON says in one field what its text says;
    * a ``box_format`` field names the language (so a sample read on its own says how to
      read its boxes).

    Everything else is copied: the same keys and order, the same image bytes (never decoded),
    the parquet beside each shard with its ``src_text``/``tgt_text``/``target_tokens``
    columns rewritten and a ``box_format`` column added, ``stats.json`` with the new shard
    size and hash, ``rejects.jsonl`` and ``evaluation_images.json`` byte for byte, and a
    manifest of its own (:class:`ExportManifest`) naming the source build by the sha256 of
    its manifest, the format with its rule and source, and how each box was obtained. Like a
    build, an export has a dataset card (``README.md``, its features those of
    :class:`~tio_data.core.schema.ExportedSample`, so ``datasets.load_dataset(DEST)`` reads it with
    nothing inferred), ``{split}.shards.txt`` and ``{split}.wids.json``
    (:mod:`tio_data.outputs.dataset_card`); ``tio-data validate`` checks it
    (:mod:`tio_data.tools.validate`).
    """
    fmt = get_box_format(box_format) if isinstance(box_format, str) else box_format
    out, dest = Path(out).resolve(), Path(dest).resolve()
    source, source_sha256 = read_source(out)
    if dest == out or out in dest.parents or dest in out.parents:
        raise ExportError(f"--out {dest} must be a folder outside the build {out} and not hold it")
    info = format_info(fmt)
    fingerprint = {
        "source_manifest_sha256": source_sha256,
        "box_format": fmt.name,
        "box_format_sha256": hashlib.sha256(dumps(info.model_dump()).encode()).hexdigest(),
        "tool_version": __version__,
        "export_version": EXPORT_VERSION,
    }
    shards = source["shards"]
    side = [n for n in SIDE_FILES if n in source["files"]]
    for name in side:
        if (problem := build_file_problem(out, name)) is not None:
            raise ExportError(f"{out / name}: {problem} (the manifest lists it)")
    stems = [e["name"].removesuffix(".tar") for e in shards]
    files = sorted(
        [
            *side,
            *(f"{s}{suffix}" for s in stems for suffix in SHARD_SUFFIXES),
            *hub_file_names(source),
        ]
    )
    wd = WorkDir(dest)
    create_out(dest)
    with OutputLock(dest), output_errors(wd):
        if _prepare_dest(wd, fingerprint, overwrite=overwrite):
            return read_json(wd.manifest)
        wd.work.mkdir(exist_ok=True)
        write_json(wd.config, {"export": fingerprint, "files": files})
        stage = wd.work / "export"
        stage.mkdir(exist_ok=True)
        manifest = _write_export(
            out, stage, source, fmt, fingerprint=fingerprint, files=files, progress=progress
        )
        write_json(stage / MANIFEST, manifest, indent=1)
        for name in files:  # each an atomic rename; the manifest last says it is finished
            os.replace(stage / name, dest / name)
        os.replace(stage / MANIFEST, wd.manifest)
        remove_work(wd)
    return manifest


def _write_export(
    out: Path,
    stage: Path,
    source: dict[str, Any],
    fmt: BoxFormat,
    *,
    fingerprint: dict[str, str],
    files: list[str],
    progress: bool,
) -> dict[str, Any]:
    """Every file of the export under ``stage`` (the names ``files``); its manifest."""
    grouped = source.get("storage") == "grouped"
    tally = _BoxTally()
    infos: list[ShardInfo] = []
    written: list[str] = []
    with progress_bar(
        total=source["samples"], desc=f"export {fmt.name}", unit="samples", enabled=progress
    ) as bar:
        for entry in source["shards"]:
            result = _export_shard(out, entry, stage, fmt, grouped=grouped, tally=tally, bar=bar)
            infos.append(result.info)
            written += [entry["name"], *_write_meta(out, stage, result, fmt, entry["sha256"])]
    side_files: dict[str, str] = {}
    for name in SIDE_FILES:
        if name in source["files"]:
            with open_build_file(out, name) as fh, open(stage / name, "wb") as copy:
                shutil.copyfileobj(fh, copy, 1 << 20)
            written.append(name)
            side_files[name] = sha256_file(stage / name)
    hub = hub_file_names(source)
    if sorted([*written, *hub]) != files:  # the names DEST's marker promised: a bug if not
        raise RuntimeError(f"export wrote {sorted([*written, *hub])}, expected {files}")
    splits: dict[str, ExportSplit] = {}
    for i in infos:
        s = splits.setdefault(i.split, ExportSplit(samples=0, shards=0))
        s.samples, s.shards = s.samples + i.samples, s.shards + 1
    recipe = source.get("recipe", {})
    manifest: dict[str, Any] = ExportManifest(
        tool=ToolInfo(name="tio-data", version=__version__),
        export_version=EXPORT_VERSION,
        schema_version=source.get("schema_version", ""),
        fingerprint=fingerprint,
        source=ExportSource(
            manifest_sha256=fingerprint["source_manifest_sha256"],
            recipe=recipe.get("name", ""),
            recipe_sha256=recipe.get("sha256", ""),
            fingerprint=source.get("fingerprint", {}),
            samples=source["samples"],
            train_split=source["exclusion"]["train_split"],
        ),
        box_format=format_info(fmt),
        storage="grouped" if grouped else "per_sample",
        samples=sum(i.samples for i in infos),
        splits=dict(sorted(splits.items())),
        boxes=tally.counts(),
        shards=infos,
        side_files=side_files,
        files=files,
    ).model_dump(mode="json")
    # the dataset card, shard lists and wids indexes, as a build's (tio_data.outputs.dataset_card)
    if write_hub_files(stage, source, export=manifest) != hub:
        raise RuntimeError("the export's hub files are not the ones hub_file_names promised")
    return manifest
