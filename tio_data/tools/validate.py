"""Re-read a finished build (or an export) and check everything the manifest promises: each
shard's bytes, every item and sample, the stored images (each distinct one decoded once),
TiO's prompt structure, no evaluation image in training, the files beside each shard and
the totals (:func:`validate_build`).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import tarfile
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import polars as pl
import pyarrow as pa
from PIL import Image
from pydantic import ValidationError

from tio_data.core.boxes import (
    BoxError,
    BoxFormat,
    TokenParseError,
    box_to_bins,
    get_box_format,
    parse_tokens,
    validate_pixel_box,
)
from tio_data.core.images import sniff_format
from tio_data.core.schema import ExportedImageGroup, ExportedSample, ImageGroup, Sample, SampleImage
from tio_data.errors import UnknownNameError
from tio_data.io.readers import parquet_file
from tio_data.io.shard_writer import SAMPLE_EXTENSIONS
from tio_data.outputs.build_folder import (
    BuildFolderError,
    build_file_problem,
    image_header_problem,
    load_build_manifest,
    member_problem,
    open_build_file,
    read_build_text,
    read_member,
)
from tio_data.outputs.dataset_card import wids_index_name
from tio_data.outputs.leakage import EvaluationSet, find_leaks
from tio_data.outputs.names import EVALUATION_IMAGES, MANIFEST, REJECTS, STATS_SUFFIX
from tio_data.outputs.shard_files import SHARD_META_SCHEMA, ShardStats
from tio_data.outputs.shard_reader import GROUP_KEY_RE
from tio_data.tools.box_language import format_info

MAX_PROBLEMS_PER_SHARD = 20
MAX_SIDE_FILE_BYTES = 256 << 20  # stats.json, a wids index, evaluation_images.json
_JSON_ERRORS = (ValueError, RecursionError)  # JSONDecodeError, UnicodeDecodeError, 4300 digits
_REGION_RE = re.compile(r"region: (<bin_\d+> <bin_\d+> <bin_\d+> <bin_\d+>)")
# TiO's source text: " \n#instruction: ...\n#context: \"...\"" and optionally "\n#region: ..."
_SRC_RE = re.compile(r'^ \n#instruction: [^\n]*\n#context: "[^\n]*"(\n#region: [^\n]*)?$')
# A source truncated on the left as TiO's tokenizer does (tokens.over_limit: truncate): the
# end of such a prompt, from inside its first line, its #instruction: line or its context
_SRC_TAIL_RE = re.compile(
    r'^(?: ?\n#instruction: [^\n]*\n#context: "|[^\n]*\n#context: "|)[^\n]*"(\n#region: [^\n]*)?$'
)

# What each column of a shard's parquet holds, read from its sample (SHARD_META_SCHEMA).
PARQUET_COLUMNS: dict[str, Callable[[Sample], Any]] = {
    "key": lambda s: s.key,
    "split": lambda s: s.split,
    "source": lambda s: s.source,
    "task": lambda s: s.task,
    "style": lambda s: s.style,
    "turn": lambda s: s.turn,
    "repeat": lambda s: s.repeat,
    "epoch": lambda s: s.epoch,
    "weight": lambda s: s.weight,
    "record_id": lambda s: s.record_id,
    "image_id": lambda s: s.image.global_id,
    "image_sha256": lambda s: s.image.sha256,
    "image_source_sha256": lambda s: s.image.source_sha256,
    "width": lambda s: s.image.width,
    "height": lambda s: s.image.height,
    "src_text": lambda s: s.src_text,
    "tgt_text": lambda s: s.tgt_text,
    "target_tokens": lambda s: s.target.tokens if s.target else None,
    "src_tokens": lambda s: s.tokens.src if s.tokens else None,
    "tgt_tokens": lambda s: s.tokens.tgt if s.tokens else None,
    "src_cut": lambda s: s.tokens.src_cut if s.tokens else None,
    "tgt_cut": lambda s: s.tokens.tgt_cut if s.tokens else None,
}


@dataclass
class ValidationReport:
    out: Path
    shards: int = 0
    samples: int = 0
    images: int = 0  # distinct stored images decoded (each once)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, where: str, message: str) -> None:
        self.problems.append(f"{where}: {message}")


def decode_size(jpeg: bytes) -> tuple[int, int]:
    """Decode every pixel of a stored JPEG (the corruption check); its size in pixels.
    Raises what Pillow raises on data that does not decode."""
    with Image.open(io.BytesIO(jpeg), formats=["JPEG"]) as im:
        im.load()
        return im.width, im.height


class _ImageVerdicts:
    """Each distinct stored image is decoded once per build, however many samples and
    shards repeat it: the verdict (its size in pixels, or what is wrong with it) is kept
    by the sha256 of its bytes, for every image of the build (64 hex characters and a
    pair of ints per image: 35 MB for TiO's 135K images, measured). A bounded cache would
    decode again an image whose samples are spread over shards."""

    def __init__(self) -> None:
        self._by_sha256: dict[str, tuple[int, int] | str] = {}

    def __len__(self) -> int:
        return len(self._by_sha256)

    def verdict(self, sha256: str, jpeg: bytes) -> tuple[int, int] | str:
        found = self._by_sha256.get(sha256)
        if found is None:
            found = self._by_sha256[sha256] = self._judge(jpeg)
        return found

    @staticmethod
    def _judge(jpeg: bytes) -> tuple[int, int] | str:
        """Its header is checked before any pixel is decoded: a JPEG claiming more pixels
        than a build stores is a problem, never a decode."""
        if sniff_format(jpeg[:16]) != "JPEG":
            return "image is not JPEG data"
        if (problem := image_header_problem(jpeg)) is not None:
            return problem
        try:
            return decode_size(jpeg)
        except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
            return f"image does not decode: {exc}"


@dataclass
class _Build:
    """What the checks of one build share across its shards."""

    manifest: dict[str, Any]
    report: ValidationReport
    evaluation: EvaluationSet | None
    storage: str  # the manifest's: per_sample or grouped
    train_split: str
    recipe: str  # the name every sample carries
    fmt: BoxFormat | None = None  # an export's box language (None: a build, TiO's tokens)
    images: _ImageVerdicts = field(default_factory=_ImageVerdicts)
    sample_keys: set[str] = field(default_factory=set)
    group_keys: dict[str, set[str]] = field(default_factory=dict)  # per split
    counts: Counter[tuple[str, str, str, str]] = field(default_factory=Counter)


@dataclass
class _Shard:
    """One shard's tally: its samples (expanded, in shard order) as parquet rows."""

    entry: dict[str, Any]
    samples: int = 0
    items: int = 0
    count_known: bool = True  # False when a group's JSON could not be read
    rows_known: bool = True  # False when a sample's JSON could not be read
    rows: list[tuple[Any, ...]] = field(default_factory=list)
    counts: Counter[str] = field(default_factory=Counter)  # 'source/task/style'

    @property
    def name(self) -> str:
        return self.entry["name"]


def _check_structure(where: str, sample: Sample, report: ValidationReport) -> None:
    """A text can only add a prompt line if it carries a line break: every source text
    must have exactly the lines its task writes, and a target no line but the
    ``- region:`` lines of a detection answer."""
    truncated = sample.tokens is not None and sample.tokens.src_cut > 0
    if truncated and not _SRC_TAIL_RE.match(sample.src_text):
        report.add(where, "src_text truncated by tokens.over_limit is not the end of a TiO prompt")
    elif not truncated and not _SRC_RE.match(sample.src_text):
        report.add(
            where,
            "src_text does not have the structure of a TiO prompt "
            "(one #instruction:, one #context:, at most one #region: line)",
        )
    lines = sample.tgt_text.split("\n")
    if "\r" in sample.tgt_text or any(not line.startswith("- region: ") for line in lines[1:]):
        report.add(where, "tgt_text has a line break that is not a '- region:' line")


def _check_texts(where: str, sample: Sample, report: ValidationReport) -> None:
    for text_name in ("src_text", "tgt_text"):
        text = getattr(sample, text_name)
        if not text.isascii() and _has_lone_surrogate(text):
            report.add(where, f"{text_name} has a lone surrogate (a build rejects it)")
        # Every location token must belong to a well-formed "region: " group of four.
        for group in _REGION_RE.findall(text):
            try:
                parse_tokens(group, strict=True)
            except TokenParseError as exc:
                report.add(where, f"{text_name}: {exc}")
        if "<bin_" in _REGION_RE.sub("", text):
            report.add(where, f"{text_name} has location tokens outside a 'region: ' group")
        if text != text.lower():
            report.add(where, f"{text_name} is not lower-cased")


def _has_lone_surrogate(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return True
    return False


def _check_exported_texts(
    where: str,
    sample: Sample,
    fmt: BoxFormat,
    size: tuple[int, int],
    bound: tuple[float, float],
    report: ValidationReport,
) -> None:
    """An export's texts: no TiO token left (but in TiO's own language), every box in
    ``fmt``'s language decodes and lies in the image (within ``bound``, the language's
    quantization, at the border)."""
    slack_x, slack_y = bound
    for text_name in ("src_text", "tgt_text"):
        text = getattr(sample, text_name)
        if fmt.name != "tio" and "<bin_" in text:
            report.add(where, f"{text_name} still has TiO location tokens")
        try:
            boxes = fmt.decode(text, *size)
        except (TokenParseError, ValueError) as exc:
            report.add(where, f"{text_name}: {exc}")
            continue
        for x0, y0, x1, y1 in boxes:
            if not (
                -slack_x <= x0 <= x1 <= size[0] + slack_x
                and -slack_y <= y0 <= y1 <= size[1] + slack_y
            ):
                report.add(where, f"{text_name}: box {[x0, y0, x1, y1]} is not inside the image")


def _check_exported_target(
    where: str,
    sample: Sample,
    fmt: BoxFormat,
    size: tuple[int, int],
    bound: tuple[float, float],
    report: ValidationReport,
) -> None:
    """``target.tokens`` in ``fmt``'s language: one box, within ``bound`` (the language's
    error bound) of the box."""
    if sample.target is None:
        return
    try:
        validate_pixel_box(sample.target.box, *size)
        boxes = fmt.decode(sample.target.tokens, *size)
    except (TokenParseError, BoxError, ValueError) as exc:
        report.add(where, f"target: {exc}")
        return
    if len(boxes) != 1:
        report.add(where, f"target tokens hold {len(boxes)} boxes in {fmt.name}, not one")
        return
    bounds = (*bound, *bound)
    if any(
        abs(a - b) > b_max + 1e-6 * max(size)
        for a, b, b_max in zip(boxes[0], sample.target.box, bounds, strict=True)
    ):
        report.add(
            where,
            f"target tokens decode to {list(boxes[0])}, not within {fmt.name}'s error bound "
            f"of the target box {list(sample.target.box)}",
        )


def _check_target(
    where: str, sample: Sample, size: tuple[int, int], report: ValidationReport
) -> None:
    """The target's tokens against its pixel box, in the stored image of ``size`` pixels."""
    if sample.target is None:
        return
    try:
        (bins,) = parse_tokens(sample.target.tokens, strict=True)
        validate_pixel_box(sample.target.box, *size)
        if bins != box_to_bins(sample.target.box, *size):
            report.add(where, "target tokens do not encode the target box")
    except (TokenParseError, BoxError, ValueError) as exc:
        report.add(where, f"target: {exc}")


def _check_image(
    build: _Build, where: str, image: SampleImage, jpeg: bytes, who: str
) -> tuple[int, int] | None:
    """The stored bytes against ``image`` (of a sample or a group); the decoded size in
    pixels, or None when the image does not decode."""
    report = build.report
    sha256 = hashlib.sha256(jpeg).hexdigest()
    if sha256 != image.sha256:
        report.add(where, f"image sha256 does not match the {who}'s image.sha256")
    verdict = build.images.verdict(sha256, jpeg)
    if isinstance(verdict, str):
        report.add(where, verdict)
        return None
    if verdict != (image.width, image.height):
        report.add(
            where, f"image is {verdict[0]}x{verdict[1]}, {who} says {image.width}x{image.height}"
        )
    return verdict


def _check_sample(
    build: _Build, shard: _Shard, where: str, sample: Sample, size: tuple[int, int] | None
) -> None:
    """Everything about one sample but its image bytes (checked once per item)."""
    report, entry = build.report, shard.entry
    if sample.key in build.sample_keys:
        report.add(where, "key already used by another sample of this build")
    build.sample_keys.add(sample.key)
    if sample.split != entry["split"]:
        report.add(where, f"split {sample.split!r} in a {entry['split']!r} shard")
    if sample.epoch != entry["epoch"]:
        report.add(where, f"epoch {sample.epoch} in a shard of epoch {entry['epoch']}")
    if sample.recipe != build.recipe:
        report.add(where, f"recipe {sample.recipe!r} != {build.recipe!r}")
    _check_structure(where, sample, report)
    if build.fmt is None:
        _check_texts(where, sample, report)
        if size is not None:
            _check_target(where, sample, size, report)
    else:
        box_format = getattr(sample, "box_format", None)  # an ExportedSample's
        if box_format != build.fmt.name:
            report.add(where, f"box_format {box_format!r} is not the export's {build.fmt.name!r}")
        if size is not None:
            bound = build.fmt.error_bound(*size)
            _check_exported_texts(where, sample, build.fmt, size, bound, report)
            _check_exported_target(where, sample, build.fmt, size, bound, report)
    if build.evaluation is not None and sample.split == build.train_split:
        image = sample.image
        why = build.evaluation.leak(image.global_id, image.sha256, image.source_sha256)
        if why is not None:
            report.add(where, f"evaluation image in the training split: {why}")
    build.counts[(sample.split, sample.source, sample.task, sample.style)] += 1
    shard.counts[f"{sample.source}/{sample.task}/{sample.style}"] += 1
    row = tuple(column(sample) for column in PARQUET_COLUMNS.values())
    if build.fmt is not None:
        row = (*row, getattr(sample, "box_format", None))
    shard.rows.append(row)


def _check_group_key(build: _Build, shard: _Shard, where: str, group: ImageGroup) -> None:
    report, split = build.report, shard.entry["split"]
    m = GROUP_KEY_RE.match(group.key)
    if m is None:
        report.add(where, "group key is not img_{32 hex}[_e{epoch}][_p{part}]")
    else:
        if m.group(1) != group.image.source_sha256[:32]:
            report.add(where, "group key does not name its image's source sha256")
        if int(m.group(2) or 0) != shard.entry["epoch"]:
            report.add(where, f"group key's epoch is not the shard's ({shard.entry['epoch']})")
    keys = build.group_keys.setdefault(split, set())
    if group.key in keys:
        report.add(where, f"group key already used in split {split!r}")
    keys.add(group.key)


def _image_differences(a: SampleImage, b: SampleImage) -> str:
    return ", ".join(
        f"{name} {getattr(a, name)!r} vs {getattr(b, name)!r}"
        for name in SampleImage.model_fields
        if getattr(a, name) != getattr(b, name)
    )


def _check_group(
    build: _Build, shard: _Shard, where: str, key: str, raw: dict[str, Any], jpeg: bytes
) -> None:
    report = build.report
    model = ImageGroup if build.fmt is None else ExportedImageGroup
    try:
        group = model.model_validate(raw)
    except ValidationError as exc:
        report.add(where, f"json does not match the {model.__name__} schema: {exc}")
        shard.samples += len(raw["samples"])
        shard.rows_known = False
        return
    if group.key != key:
        report.add(where, f"json key {group.key!r} differs from the member name")
    _check_group_key(build, shard, where, group)
    size = _check_image(build, where, group.image, jpeg, "group")
    for sample in group.samples:
        swhere = f"{where}/{sample.key}"
        if sample.image.model_copy(update={"global_id": group.image.global_id}) != group.image:
            report.add(
                swhere,
                "the sample's image differs from its group's: "
                + _image_differences(sample.image, group.image),
            )
        _check_sample(build, shard, swhere, sample, size)
        shard.samples += 1


def _check_single(
    build: _Build, shard: _Shard, where: str, key: str, raw: Any, jpeg: bytes
) -> None:
    report = build.report
    shard.samples += 1
    model = Sample if build.fmt is None else ExportedSample
    try:
        sample = model.model_validate(raw)
    except ValidationError as exc:
        report.add(where, f"json does not match the {model.__name__} schema: {exc}")
        shard.rows_known = False
        return
    if sample.key != key:
        report.add(where, f"json key {sample.key!r} differs from the member name")
    size = _check_image(build, where, sample.image, jpeg, "sample")
    _check_sample(build, shard, where, sample, size)


def _check_item(build: _Build, shard: _Shard, key: str, files: dict[str, bytes]) -> None:
    report = build.report
    where = f"{shard.name}:{key}"
    shard.items += 1
    if set(files) != set(SAMPLE_EXTENSIONS):
        report.add(where, f"has {sorted(files)}, expected {list(SAMPLE_EXTENSIONS)}")
        shard.rows_known = False
        shard.count_known = shard.count_known and build.storage == "per_sample"
        shard.samples += 1
        return
    try:
        raw = json.loads(files["json"])
    except _JSON_ERRORS as exc:
        report.add(where, f"json does not parse: {str(exc)[:200]}")
        shard.rows_known = False
        shard.count_known = shard.count_known and build.storage == "per_sample"
        shard.samples += 1
        return
    is_group = isinstance(raw, dict) and isinstance(raw.get("samples"), list)
    if is_group and build.storage == "per_sample":
        report.add(where, "an image group in a per_sample build")
    if not is_group and build.storage == "grouped":
        report.add(where, "a single sample in a grouped build (expected an image group)")
    if is_group:
        _check_group(build, shard, where, key, raw, files["jpg"])
    else:
        _check_single(build, shard, where, key, raw, files["jpg"])


def _count_item(shard: _Shard, files: dict[str, bytes]) -> None:
    """Past the problem limit, items are only counted."""
    try:
        raw = json.loads(files.get("json", b"null"))
    except _JSON_ERRORS:
        raw = None
    samples = raw.get("samples") if isinstance(raw, dict) else None
    shard.samples += len(samples) if isinstance(samples, list) else 1
    shard.items += 1


def _tar_items(
    fh: io.BufferedReader, name: str, report: ValidationReport
) -> Iterator[tuple[str, dict[str, bytes]]]:
    """The shard's items, streamed: consecutive members of one key (as WebDataset reads
    them), one item in memory at a time. A member a build does not write (a link, a
    ``../`` or absolute name, another extension, a size no stored image or JSON has) is
    reported from its header and never read."""
    key: str | None = None
    files: dict[str, bytes] = {}
    with tarfile.open(fileobj=fh, mode="r:") as tar:
        for m in tar:
            name_key, _, ext = m.name.partition(".")
            problem = member_problem(m)
            if problem is not None:
                report.add(name, f"unexpected {problem}")
                continue
            if name_key != key:
                if key is not None:
                    yield key, files
                key, files = name_key, {}
            if ext in files:
                report.add(f"{name}:{name_key}", f"member {m.name!r} appears twice")
            files[ext] = read_member(tar, m)
    if key is not None:
        yield key, files


def _check_stats(build: _Build, out: Path, shard: _Shard) -> None:
    report, entry = build.report, shard.entry
    path = out / Path(shard.name).with_suffix(STATS_SUFFIX).name
    if (problem := build_file_problem(out, path.name)) is not None:
        report.add(path.name, problem)
        return
    try:
        text = read_build_text(out, path.name, max_bytes=MAX_SIDE_FILE_BYTES)
        stats = ShardStats.model_validate(json.loads(text))
    except BuildFolderError as exc:
        report.add(path.name, str(exc))
        return
    except (*_JSON_ERRORS, ValidationError) as exc:
        report.add(path.name, f"does not match the shard stats schema: {str(exc)[:300]}")
        return
    if (stats.shard, stats.split) != (entry["name"], entry["split"]):
        report.add(path.name, f"is the stats of {stats.shard} ({stats.split})")
    if (stats.bytes, stats.sha256) != (entry["bytes"], entry["sha256"]):
        report.add(path.name, "bytes or sha256 differ from the manifest's entry of the shard")
    if shard.count_known and stats.samples != shard.samples:
        report.add(path.name, f"says {stats.samples} samples, the shard holds {shard.samples}")
    if shard.count_known and stats.items != shard.items:
        report.add(path.name, f"says {stats.items} tar items, the shard holds {shard.items}")
    if shard.rows_known and stats.counts != dict(shard.counts):
        report.add(path.name, "counts per source/task/style differ from the shard's samples")


def _check_parquet(build: _Build, out: Path, shard: _Shard) -> None:
    """One row per sample, the samples in shard order (a group's samples expanded)."""
    report = build.report
    path = out / Path(shard.name).with_suffix(".parquet").name
    if (problem := build_file_problem(out, path.name)) is not None:
        report.add(path.name, problem)
        return
    try:
        with open_build_file(out, path.name) as fh:
            pf = parquet_file(fh)
            if pf.metadata.num_rows != shard.samples and shard.count_known:
                rows = pf.metadata.num_rows
                report.add(path.name, f"{rows} rows, the shard holds {shard.samples} samples")
                return
            table = pf.read()
    except BuildFolderError as exc:
        report.add(path.name, str(exc))
        return
    except (OSError, ValueError, pa.ArrowException) as exc:
        report.add(path.name, f"not a readable parquet file: {str(exc)[:300]}")
        return
    extra = ["box_format"] if build.fmt is not None else []  # an export's column
    names = [*SHARD_META_SCHEMA.names, *extra]
    if table.column_names != names:
        report.add(path.name, f"columns {table.column_names} are not {names}")
        return
    if shard.count_known and table.num_rows != shard.samples:
        report.add(path.name, f"{table.num_rows} rows, the shard holds {shard.samples} samples")
        return
    if not shard.rows_known:
        return
    row_names = [*PARQUET_COLUMNS, *extra]
    columns = [table.column(name).to_pylist() for name in row_names]
    differ = [
        i
        for i, (row, want) in enumerate(zip(zip(*columns, strict=True), shard.rows, strict=True))
        if row != want
    ]
    if differ:
        i = differ[0]
        row = tuple(column[i] for column in columns)
        shown = [n for n, a, b in zip(row_names, row, shard.rows[i], strict=True) if a != b]
        report.add(
            path.name,
            f"{len(differ)} rows differ from the shard's samples in order; first: row {i} "
            f"(sample {shard.rows[i][0]}), columns {shown}",
        )


def _check_shard(build: _Build, out: Path, entry: dict[str, Any]) -> int:
    report = build.report
    path = out / entry["name"]
    try:
        fh = open_build_file(out, entry["name"])
    except (BuildFolderError, OSError) as exc:
        report.add(path.name, str(exc))
        return 0
    with fh:
        size = os.fstat(fh.fileno()).st_size
        if size != entry["bytes"]:
            report.add(path.name, f"size {size} != manifest {entry['bytes']}")
        if _sha256(fh) != entry["sha256"]:
            report.add(path.name, "sha256 does not match the manifest")
        fh.seek(0)
        return _check_shard_items(build, out, fh, entry)


def _sha256(fh: io.BufferedReader) -> str:
    h = hashlib.sha256()
    while chunk := fh.read(1 << 20):
        h.update(chunk)
    return h.hexdigest()


def _check_shard_items(
    build: _Build, out: Path, fh: io.BufferedReader, entry: dict[str, Any]
) -> int:
    report = build.report
    path = out / entry["name"]
    shard = _Shard(entry)
    first_problem = len(report.problems)
    checking = True
    try:
        for key, files in _tar_items(fh, path.name, report):
            if checking and len(report.problems) - first_problem >= MAX_PROBLEMS_PER_SHARD:
                report.add(path.name, "too many problems, stopped checking this shard")
                checking = shard.rows_known = False
            if checking:
                _check_item(build, shard, key, files)
            else:
                _count_item(shard, files)
    except tarfile.TarError as exc:
        report.add(path.name, f"not a readable tar: {str(exc)[:200]}")
        return 0
    if shard.count_known and shard.samples != entry["samples"]:
        report.add(path.name, f"{shard.samples} samples, manifest says {entry['samples']}")
    _check_stats(build, out, shard)
    _check_parquet(build, out, shard)
    return shard.samples


def _evaluation_set(
    out: Path, name: str, sha256: str | None, report: ValidationReport
) -> EvaluationSet | None:
    if (problem := build_file_problem(out, name)) is not None:
        report.add(name, f"{problem}: the training split cannot be checked for leakage")
        return None
    try:
        text = read_build_text(out, name, max_bytes=MAX_SIDE_FILE_BYTES)
    except BuildFolderError as exc:
        report.add(name, str(exc))
        return None
    if hashlib.sha256(text.encode("utf-8")).hexdigest() != sha256:
        report.add(name, "sha256 does not match the manifest")
        return None
    try:
        data = json.loads(text)
        return EvaluationSet(frozenset(data["image_ids"]), frozenset(data["sha256"]))
    except (*_JSON_ERRORS, KeyError, TypeError) as exc:
        report.add(name, f"not an evaluation image list: {type(exc).__name__}")
        return None


def _read_manifest(out: Path, report: ValidationReport) -> dict[str, Any] | None:
    """The folder's manifest, checked against its schema (a build's or an export's)."""
    try:
        return load_build_manifest(out)
    except BuildFolderError as exc:
        report.add(MANIFEST, str(exc))
        return None


def _setup(out: Path, manifest: dict[str, Any], report: ValidationReport) -> _Build | None:
    """What the shard checks need: for an export, its box language and the evaluation
    images it copied (their hash in its ``side_files``)."""
    if manifest.get("kind") != "export":
        exclusion = manifest["exclusion"]
        evaluation = _evaluation_set(out, exclusion["file"], exclusion["file_sha256"], report)
        train_split, recipe = exclusion["train_split"], manifest["recipe"]["name"]
        return _Build(manifest, report, evaluation, manifest["storage"], train_split, recipe)
    name = manifest["box_format"]["name"]
    try:
        fmt = get_box_format(name)
    except UnknownNameError as exc:
        report.add(MANIFEST, str(exc))
        return None
    if format_info(fmt).model_dump() != manifest["box_format"]:
        report.add(
            MANIFEST,
            f"box format {name!r} is not the rule this tio-data writes (the export was made by "
            "another version): its boxes cannot be checked",
        )
        return None
    side = manifest["side_files"]
    for file_name, sha256 in side.items():
        if file_name == EVALUATION_IMAGES:
            continue
        problem = build_file_problem(out, file_name)
        if problem is None:
            with open_build_file(out, file_name) as fh:
                problem = None if _sha256(fh) == sha256 else "not the bytes the manifest hashed"
        if problem is not None:
            report.add(file_name, problem)
    file_name = EVALUATION_IMAGES
    evaluation = _evaluation_set(out, file_name, side.get(file_name), report)
    train_split = manifest["source"]["train_split"]
    recipe = manifest["source"]["recipe"]
    return _Build(manifest, report, evaluation, manifest["storage"], train_split, recipe, fmt)


def validate_build(out: Path) -> ValidationReport:
    """Check a build folder (or an export's); the report lists every problem found (empty
    when valid).

    Per shard: its bytes and sha256 match the manifest; every member is ``{key}.jpg`` or
    ``{key}.json``, both present for each key. An item is a sample (``storage: per_sample``) or an
    image group (``storage: grouped``: a valid :class:`ImageGroup` whose key is
    :func:`tio_data.outputs.shard_reader.group_key` of its image and epoch, unique in its split, and
    every sample of which has the group's ``image``), as the manifest's ``storage`` says. The stored
    image's sha256 and size match its ``image``, and it decodes: each distinct image is decoded once
    per build, whichever samples and shards repeat it (verdicts are kept by sha256). Each sample is
    a valid :class:`Sample`, its key unique in the build, its split, epoch and recipe those of the
    shard; its target tokens parse strictly, agree with the pixel box, and the box lies inside the
    image; the source text has exactly the structure of TiO's prompt (one ``#instruction:`` line,
    one ``#context:`` line, at most one ``#region:`` line); a training sample's image is not an
    evaluation image (by id or by the sha256 of its bytes, against ``evaluation_images.json``, whose
    hash the manifest holds). The shard's parquet holds one row per sample, the samples in shard
    order; its ``stats.json`` agrees with the shard and the manifest. Overall: the sample counts per
    split and per source/task/style, and the set of shard files, match the manifest.

    An export (``manifest.json`` of ``kind: export``, :mod:`tio_data.tools.box_language`) gets the
    same checks in its box language: each sample is an :class:`ExportedSample` whose ``box_format``
    is the manifest's; no TiO location token is left in its texts, every box they write decodes in
    that language and lies in the image; ``target.tokens`` decodes to one box within the language's
    error bound of ``target.box``; the parquet has the ``box_format`` column; the files copied from
    the build (``rejects.jsonl``, ``evaluation_images.json``) are the bytes the manifest hashed, and
    the training split is checked for evaluation images against them.
    """
    report = ValidationReport(out)
    manifest = _read_manifest(out, report)
    build = None if manifest is None else _setup(out, manifest, report)
    if manifest is None or build is None:
        return report
    listed = {e["name"] for e in manifest["shards"]}
    on_disk = {p.name for p in out.glob("*.tar")}
    for name in sorted(on_disk - listed):
        report.add(name, "shard on disk is not in the manifest (left by an unfinished build?)")
    samples_by_split: Counter[str] = Counter()
    for entry in manifest["shards"]:
        if (problem := build_file_problem(out, entry["name"])) is not None:
            report.add(entry["name"], f"listed in the manifest: {problem}")
            continue
        n = _check_shard(build, out, entry)
        report.shards += 1
        report.samples += n
        samples_by_split[entry["split"]] += n
    report.images = len(build.images)
    for split, info in manifest["splits"].items():
        if samples_by_split[split] != info["samples"]:
            report.add(
                f"split {split}",
                f"{samples_by_split[split]} samples, manifest says {info['samples']}",
            )
    if build.evaluation is not None:
        tables = [
            out / Path(e["name"]).with_suffix(".parquet").name
            for e in manifest["shards"]
            if e["split"] == build.train_split
        ]
        readable = [t for t in tables if build_file_problem(out, t.name) is None]
        try:
            leaks = find_leaks(readable, build.evaluation)
        except (OSError, pl.exceptions.PolarsError) as exc:  # a parquet reported above
            leaks = []
            report.add("leakage (shard parquet)", f"cannot be read: {str(exc)[:200]}")
        for leak in leaks:
            report.add("leakage (shard parquet)", leak)
    _check_wids_indexes(out, manifest, report)
    if build.fmt is None:
        _check_build_totals(out, manifest, build)
    return report


def _check_wids_indexes(out: Path, manifest: dict[str, Any], report: ValidationReport) -> None:
    """Each split's wids index lists exactly the split's shards (plain names of this
    folder) with their tar items: an index pointing elsewhere would make a loader read
    files the build never wrote."""
    for split in sorted({e["split"] for e in manifest["shards"]}):
        name = wids_index_name(split)
        if name not in manifest["files"]:
            continue
        if (problem := build_file_problem(out, name)) is not None:
            report.add(name, problem)
            continue
        expected = sorted(
            (e["name"], e["items"]) for e in manifest["shards"] if e["split"] == split
        )
        try:
            index = json.loads(read_build_text(out, name, max_bytes=MAX_SIDE_FILE_BYTES))
            found = sorted((s["url"], s["nsamples"]) for s in index["shardlist"])
        except BuildFolderError as exc:
            report.add(name, str(exc))
            continue
        except (*_JSON_ERRORS, KeyError, TypeError) as exc:
            report.add(name, f"not a wids index: {type(exc).__name__}")
            continue
        if found != expected:
            report.add(name, "its shards are not the split's shards of the manifest")


def _check_build_totals(out: Path, manifest: dict[str, Any], build: _Build) -> None:
    """A build's manifest counts (per split/source/task/style, per source) and rejects."""
    report = build.report
    expected = Counter(
        {(c["split"], c["source"], c["task"], c["style"]): c["samples"] for c in manifest["counts"]}
    )
    if build.counts != expected:
        diff = sorted(set(build.counts.items()) ^ set(expected.items()))
        report.add(
            "counts", f"per split/source/task/style counts differ from the manifest: {diff[:6]}"
        )
    for source, rec in manifest["sources"].items():
        parts = rec["rejected"] + rec["excluded"] + rec["not_drawn"] + rec["used"]
        if parts != rec["read"]:
            report.add(f"source {source}", f"records do not add up: {rec}")
    if (problem := build_file_problem(out, REJECTS)) is not None:
        report.add(REJECTS, problem)
        return
    lines = 0
    with open_build_file(out, REJECTS) as fh:  # counted in chunks: a line may be huge
        while chunk := fh.read(1 << 20):
            lines += chunk.count(b"\n")
    if lines != manifest["rejects"]["lines"]:
        report.add(REJECTS, "line count differs from the manifest")
