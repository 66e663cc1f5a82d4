"""``tio-data inspect``: a self-contained HTML report of a finished build, and contact
sheets of one task's samples. The report is one HTML file that loads nothing (inline
``data:`` thumbnails and SVG charts, no JavaScript, a Content-Security-Policy that allows
only ``data:`` images, every dataset text escaped), and the samples shown are a function
of the build alone, read without a pass over the images.
"""

from __future__ import annotations

import base64
import html
import io
import math
import tarfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import pyarrow as pa
from PIL import Image, ImageDraw, ImageFont, ImageOps
from pydantic import ValidationError

from tio_data import __version__
from tio_data.core.boxes import BoxTuple, scale_box
from tio_data.core.schema import Reject, Sample
from tio_data.io.files import atomic_write_bytes, atomic_write_text
from tio_data.io.readers import parquet_file
from tio_data.outputs.build_folder import (
    image_header_problem,
    load_build_manifest,
    member_problem,
    open_build_file,
    read_member,
)
from tio_data.outputs.names import MANIFEST, REJECTS
from tio_data.outputs.shard_reader import GroupedShardError, expand_groups
from tio_data.tools.inspect_near import near_copies_section
from tio_data.tools.inspect_plots import (
    AREA_LOG10,
    ASPECT_LOG2,
    SIDES,
    Distributions,
    InspectError,
    histogram_svg,
    read_distributions,
    stacked_bars_svg,
)

DEFAULT_PER_TASK = 8
THUMB_SIDE = 256  # px: a thumbnail fits a THUMB_SIDE square (small images are enlarged)
THUMB_QUALITY = 88  # JPEG quality of the inline thumbnails (4:4:4, so the box stays crisp)
BOX_COLOUR = (255, 221, 0)  # the target box, inside a one-pixel black outline
BOX_OUTLINE = (0, 0, 0)
REJECT_EXAMPLES = 3  # examples shown per reject reason
SHEET_COLUMNS = 4  # a contact sheet's columns (fewer when it has fewer samples)
SHEET_PAD = 6  # px around each thumbnail of a contact sheet
SHEET_LABEL = 16  # px of label under each thumbnail (the sample key)
SHEET_BACKGROUND = (40, 40, 40)


@dataclass(frozen=True)
class ShownSample:
    """A sample as the report shows it: its texts, where it is from, and its thumbnail
    with the target box drawn."""

    sample: Sample
    thumbnail_jpeg: bytes
    thumbnail_size: tuple[int, int]


@dataclass(frozen=True)
class ReportResult:
    path: Path
    bytes: int
    shown: int  # samples in the grids
    groups: int  # split/task grids


# --------------------------------------------------------------------------- the build


def load_manifest(out: Path) -> dict[str, Any]:
    """The build's manifest, checked (:func:`tio_data.outputs.build_folder.load_build_manifest`:
    its schema, plain shard names, a regular file): a tampered one is one error."""
    path = out / MANIFEST
    manifest = load_build_manifest(out)
    missing = [k for k in ("counts", "shards", "sources", "rejects", "splits") if k not in manifest]
    if missing:
        raise InspectError(f"{path}: has no {', '.join(missing)} (not a tio-data manifest)")
    return manifest


def split_order(manifest: Mapping[str, Any]) -> list[str]:
    """The build's splits: the recipe's train split first, then the others by name."""
    train = manifest.get("recipe", {}).get("resolved", {}).get("train_split")
    return sorted(manifest["splits"], key=lambda s: (s != train, s))


def split_tasks(manifest: Mapping[str, Any], split: str) -> list[str]:
    """The tasks a split holds samples of, sorted."""
    return sorted({c["task"] for c in manifest["counts"] if c["split"] == split and c["samples"]})


def _shards_of(out: Path, manifest: Mapping[str, Any], split: str) -> list[Path]:
    return [
        out / s["name"]
        for s in sorted(manifest["shards"], key=lambda s: s["name"])
        if s["split"] == split
    ]


def _wanted_keys(
    out: Path, manifest: Mapping[str, Any], split: str, tasks: Sequence[str], per_task: int
) -> list[tuple[Path, dict[str, str]]]:
    """The first ``per_task`` samples of each task in shard order, per shard: ``(tar,
    {sample key: tar key prefix})`` (the prefix is the key itself for per-sample storage,
    ``img_`` + 32 hex of the source image's sha256 for grouped storage). Reads three
    parquet columns per shard and stops at the first shard after which every task is
    complete.

    Which samples are shown is a function of the build alone: the first ``per_task`` samples of each
    split and task in shard order (the parquet beside each shard lists its samples in order). Only
    those samples are read from the tars: the parquet says which keys a shard holds, the tar's
    headers are walked (its data is skipped by seeking) and only the wanted members are read, so a
    big build costs one pass over the parquet columns and a few hundred members. Both storage modes
    are read through :func:`tio_data.outputs.shard_reader.expand_groups`. The box drawn is the
    sample's ``target.box`` (pixel xyxy in the stored image's frame, ``image.width`` x
    ``image.height``), scaled to the thumbnail.
    """
    grouped = manifest.get("storage", "per_sample") == "grouped"
    left = dict.fromkeys(tasks, per_task)
    wanted: list[tuple[Path, dict[str, str]]] = []
    for tar in _shards_of(out, manifest, split):
        if not any(left.values()):
            break
        parquet = tar.with_suffix(".parquet")
        if not parquet.is_file():
            raise InspectError(f"{parquet}: missing (every shard has its parquet beside it)")
        try:
            keys = _first_keys(out, parquet.name, left, grouped=grouped)
        except (KeyError, TypeError, OSError, pa.ArrowException) as exc:
            raise InspectError(f"{parquet}: not a shard's parquet: {str(exc)[:200]}") from None
        if keys:
            wanted.append((tar, keys))
    return wanted


def _first_keys(
    out: Path, name: str, left: dict[str, int], *, grouped: bool
) -> dict[str, str]:
    """The keys of the parquet ``name`` whose task still wants samples (``left`` counts
    down), as ``{sample key: tar key prefix}``."""
    with open_build_file(out, name) as fh:
        table = parquet_file(fh).read(columns=["key", "task", "image_source_sha256"])
    keys: dict[str, str] = {}
    for key, task, sha in zip(
        table.column("key").to_pylist(),
        table.column("task").to_pylist(),
        table.column("image_source_sha256").to_pylist(),
        strict=True,
    ):
        if left.get(task, 0) > 0:
            if not isinstance(key, str) or not isinstance(sha, str):
                raise TypeError(f"row of sample {key!a} has no key or image hash")
            left[task] -= 1
            keys[key] = f"img_{sha[:32]}" if grouped else key
    return keys


def _tar_items(tar_path: Path, prefixes: set[str], *, grouped: bool) -> Iterator[dict[str, Any]]:
    """The items of a shard whose key is in ``prefixes`` (grouped: starts with one, as a
    group key may carry ``_e``/``_p`` suffixes), as webdataset gives them (raw bytes),
    each yielded as soon as it has its jpg and json. Only the headers of the other
    members are read: tarfile seeks over their data."""
    item: dict[str, Any] = {}
    with (
        open_build_file(tar_path.parent, tar_path.name) as fh,
        tarfile.open(fileobj=fh, mode="r:") as tar,
    ):
        for member in tar:
            key, _, ext = member.name.partition(".")
            if (key[:36] if grouped else key) not in prefixes:
                continue
            if (problem := member_problem(member)) is not None:
                raise InspectError(f"{tar_path}: {problem}")
            if item and item["__key__"] != key:
                yield item
                item = {}
            item.setdefault("__key__", key)
            item["__url__"] = str(tar_path)
            item[ext] = read_member(tar, member)
            if "jpg" in item and "json" in item:
                yield item
                item = {}
    if item:
        yield item


def read_samples(
    out: Path,
    manifest: Mapping[str, Any],
    per_task: int,
    *,
    split: str | None = None,
    task: str | None = None,
) -> dict[tuple[str, str], list[ShownSample]]:
    """The samples the report shows, ``(split, task) -> samples`` in split and task
    order, each task's samples in shard order; ``split``/``task`` restrict them."""
    shown: dict[tuple[str, str], list[ShownSample]] = {}
    for s in split_order(manifest):
        if split is not None and s != split:
            continue
        tasks = [t for t in split_tasks(manifest, s) if task is None or t == task]
        for t in tasks:
            shown[(s, t)] = []
        grouped = manifest.get("storage", "per_sample") == "grouped"
        for tar, keys in _wanted_keys(out, manifest, s, tasks, per_task):
            found = 0
            try:
                for item in expand_groups(_tar_items(tar, set(keys.values()), grouped=grouped)):
                    if item["__key__"] not in keys:
                        continue
                    sample = _parse_sample(tar, item)
                    if (sample.split, sample.task) not in shown or sample.split != s:
                        raise InspectError(
                            f"{tar}: sample {sample.key!r} says split {sample.split!r}, task "
                            f"{sample.task!r}: not what its shard and parquet say"
                        )
                    shown[(s, sample.task)].append(_show(tar, sample, item["jpg"]))
                    found += 1
                    if found == len(keys):
                        break
            except (GroupedShardError, tarfile.TarError, OSError) as exc:
                raise InspectError(f"{tar}: {exc}") from None
            if found != len(keys):
                raise InspectError(
                    f"{tar}: {len(keys) - found} of the samples its parquet lists are not in it"
                )
    return shown


def _parse_sample(tar: Path, item: Mapping[str, Any]) -> Sample:
    key = item["__key__"]
    if "json" not in item or "jpg" not in item:
        raise InspectError(f"{tar}: sample {key!r} lacks its .json or .jpg member")
    try:
        return Sample.model_validate_json(item["json"])
    except ValidationError as exc:
        raise InspectError(
            f"{tar}: sample {key!r} is not a valid Sample: {exc.errors()[0]['msg']}"
        ) from None


def _show(tar: Path, sample: Sample, jpg: bytes) -> ShownSample:
    frame = (sample.image.width, sample.image.height)
    box = sample.target.box if sample.target is not None else None
    if (problem := image_header_problem(jpg, *frame)) is not None:  # never decode a bomb
        raise InspectError(f"{tar}: sample {sample.key!r}: {problem}")
    try:
        thumb = box_thumbnail(jpg, frame, box)
    except (OSError, ValueError) as exc:
        raise InspectError(f"{tar}: sample {sample.key!r}: {exc}") from None
    buf = io.BytesIO()
    thumb.save(buf, "JPEG", quality=THUMB_QUALITY, subsampling=0)
    return ShownSample(sample, buf.getvalue(), thumb.size)


# --------------------------------------------------------------------------- images


def box_thumbnail(
    jpg: bytes, frame: tuple[int, int], box: BoxTuple | None, *, side: int = THUMB_SIDE
) -> Image.Image:
    """The stored image scaled to fit a ``side`` square (up or down, aspect kept) with
    ``box`` (pixel xyxy in the ``frame`` (w, h) the sample's JSON gives) drawn on it. A
    JPEG is decoded at reduced size when it is much bigger than the thumbnail."""
    with Image.open(io.BytesIO(jpg)) as img:
        if img.size != frame:
            raise ValueError(
                f"the image is {img.size[0]}x{img.size[1]}, its JSON says {frame[0]}x{frame[1]}"
            )
        img.draft("RGB", (side, side))  # JPEG: DCT scaling, never below the requested size
        rgb = img.convert("RGB")
    thumb = ImageOps.contain(rgb, (side, side), method=Image.Resampling.BICUBIC)
    if box is not None:
        draw_box(thumb, scale_box(box, frame, thumb.size))
    return thumb


def draw_box(img: Image.Image, box: BoxTuple) -> None:
    """Draw pixel xyxy ``box`` (continuous corners: the region covers pixels x1..x2-1)
    on ``img``: a band of ``BOX_COLOUR`` along the inside of the region's border, about
    1 % of the image's longest side thick (at least 2 px), between one-pixel black lines
    just outside and just inside it, so the box shows on any background (a yellow object
    included)."""
    w, h = img.size
    x1, y1 = (min(max(round(v), 0), n - 1) for v, n in ((box[0], w), (box[1], h)))
    x2, y2 = (min(max(round(v) - 1, 0), n - 1) for v, n in ((box[2], w), (box[3], h)))
    x2, y2 = max(x2, x1), max(y2, y1)
    thick = box_line_width(img.size)
    draw = ImageDraw.Draw(img)
    draw.rectangle((x1 - 1, y1 - 1, x2 + 1, y2 + 1), outline=BOX_OUTLINE, width=1)
    draw.rectangle((x1, y1, x2, y2), outline=BOX_COLOUR, width=thick)
    if x2 - x1 > 2 * thick and y2 - y1 > 2 * thick:
        inner = (x1 + thick, y1 + thick, x2 - thick, y2 - thick)
        draw.rectangle(inner, outline=BOX_OUTLINE, width=1)


def box_line_width(size: tuple[int, int]) -> int:
    """Pixels of the coloured band of a drawn box on an image of ``size``."""
    return max(2, round(max(size) / 100))


def contact_sheet(samples: Sequence[ShownSample]) -> Image.Image:
    """The thumbnails in a grid of ``SHEET_COLUMNS`` columns (fewer when there are fewer
    samples), each centred in a ``THUMB_SIDE`` square with ``SHEET_PAD`` around it and its
    sample key in a ``SHEET_LABEL`` strip beneath: ``columns x (THUMB_SIDE + 2 PAD)`` by
    ``rows x (THUMB_SIDE + 2 PAD + LABEL)`` pixels."""
    if not samples:
        raise ValueError("a contact sheet needs at least one sample")
    cols = min(SHEET_COLUMNS, len(samples))
    rows = math.ceil(len(samples) / cols)
    cell_w, cell_h = THUMB_SIDE + 2 * SHEET_PAD, THUMB_SIDE + 2 * SHEET_PAD + SHEET_LABEL
    sheet = Image.new("RGB", (cols * cell_w, rows * cell_h), SHEET_BACKGROUND)
    draw = ImageDraw.Draw(sheet)
    font = ImageFont.load_default()
    for i, shown in enumerate(samples):
        x, y = (i % cols) * cell_w, (i // cols) * cell_h
        with Image.open(io.BytesIO(shown.thumbnail_jpeg)) as thumb:
            tw, th = thumb.size
            sheet.paste(
                thumb.convert("RGB"),
                (x + SHEET_PAD + (THUMB_SIDE - tw) // 2, y + SHEET_PAD + (THUMB_SIDE - th) // 2),
            )
        draw.text(
            (x + SHEET_PAD, y + SHEET_PAD + THUMB_SIDE + 2),
            shown.sample.key[:42],
            fill=(230, 230, 230),
            font=font,
        )
    return sheet


def write_contact_sheet(
    out: Path, png: Path, task: str, *, split: str | None = None, per_task: int = 16
) -> tuple[Path, int]:
    """Write the contact sheet of one task's first ``per_task`` samples (of ``split``,
    default the first split in recipe order that holds the task); returns the path and
    the number of samples on it."""
    manifest = load_manifest(out)
    holding = [s for s in split_order(manifest) if task in split_tasks(manifest, s)]
    if not holding:
        known = sorted({c["task"] for c in manifest["counts"]})
        raise InspectError(f"{out}: no samples of task {task!r}; tasks: {', '.join(known)}")
    if split is not None and split not in holding:
        raise InspectError(
            f"{out}: split {split!r} has no {task} samples; these do: {', '.join(holding)}"
        )
    chosen = split or holding[0]
    samples = read_samples(out, manifest, per_task, split=chosen, task=task)[(chosen, task)]
    buf = io.BytesIO()
    contact_sheet(samples).save(buf, "PNG")
    atomic_write_bytes(png, buf.getvalue())
    return png, len(samples)


# --------------------------------------------------------------------------- rejects


@dataclass(frozen=True)
class RejectReason:
    reason: str
    count: int
    examples: list[Reject]


MAX_REJECT_LINE_BYTES = 64 << 10  # a reject's detail is cut to 300 characters by the build


def _bounded_lines(fh: BinaryIO, path: Path) -> Iterator[bytes]:
    """The lines of ``rejects.jsonl``, each read with a bound: a huge line is an error,
    never held in memory."""
    while line := fh.readline(MAX_REJECT_LINE_BYTES + 1):
        if len(line) > MAX_REJECT_LINE_BYTES and not line.endswith(b"\n"):
            raise InspectError(f"{path}: a line of more than {MAX_REJECT_LINE_BYTES} bytes")
        yield line


def reject_examples(
    out: Path, manifest: Mapping[str, Any], per_reason: int = REJECT_EXAMPLES
) -> list[RejectReason]:
    """Every reject reason with its count (the manifest's) and its first ``per_reason``
    lines of ``rejects.jsonl``, read as a stream that stops once every reason has its
    examples."""
    counts: dict[str, int] = dict(manifest["rejects"]["by_reason"])
    for reason, n in manifest["rejects"].get("write_stage_samples", {}).items():
        counts[reason] = counts.get(reason, 0) + int(n)
    examples: dict[str, list[Reject]] = {r: [] for r in counts}
    path = out / REJECTS
    if counts and not path.is_file():
        raise InspectError(
            f"{path}: missing, but the manifest counts {sum(counts.values())} rejects"
        )
    if counts:
        with open_build_file(out, REJECTS) as fh:
            for lineno, line in enumerate(_bounded_lines(fh, path), 1):
                try:
                    reject = Reject.model_validate_json(line)
                except ValidationError as exc:
                    raise InspectError(
                        f"{path}: line {lineno}: not a Reject: {exc.errors()[0]['msg']}"
                    ) from None
                shown = examples.setdefault(reject.reason, [])
                if len(shown) < per_reason:
                    shown.append(reject)
                if all(
                    len(v) >= min(per_reason, counts.get(r, per_reason))
                    for r, v in examples.items()
                ):
                    break
    order = sorted(examples, key=lambda r: (-counts.get(r, 0), r))
    return [RejectReason(r, counts.get(r, 0), examples[r]) for r in order]


# --------------------------------------------------------------------------- HTML


def _e(text: object) -> str:
    return html.escape(str(text), quote=True)


def _table(header: Sequence[str], rows: Sequence[Sequence[object]], *, cls: str = "") -> str:
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = "".join(
        "<tr>"
        + "".join(
            f'<td class="n">{v:,}</td>' if isinstance(v, int) else f"<td>{_e(v)}</td>" for v in row
        )
        + "</tr>"
        for row in rows
    )
    return f'<table class="{_e(cls)}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def sample_card(shown: ShownSample) -> str:
    """One grid cell: the thumbnail and, beneath it, the sample's texts, escaped."""
    s = shown.sample
    data = base64.b64encode(shown.thumbnail_jpeg).decode("ascii")
    w, h = shown.thumbnail_size
    box = (
        "no target box"
        if s.target is None
        else "box " + ", ".join(f"{v:.1f}" for v in s.target.box)
    )
    meta = (
        f"{s.source} · {s.style} · {s.image.global_id} ({s.image.width}x{s.image.height}) · {box}"
    )
    return (
        f'<figure class="sample" data-split="{_e(s.split)}" data-task="{_e(s.task)}" '
        f'data-key="{_e(s.key)}">'
        f'<img src="data:image/jpeg;base64,{data}" width="{w}" height="{h}" alt="{_e(s.key)}">'
        f'<figcaption><div class="key">{_e(s.key)}</div><div class="meta">{_e(meta)}</div>'
        f'<div class="label">source</div><pre class="src">{_e(s.src_text)}</pre>'
        f'<div class="label">target</div><pre class="tgt">{_e(s.tgt_text)}</pre>'
        "</figcaption></figure>"
    )


def _edge_ticks(low: float, step: float, bins: int, fmt: Callable[[float], str]) -> list[str]:
    return [fmt(low + i * step) for i in range(bins + 1)]


def _ratio(log2: float) -> str:
    return f"1:{2**-log2:g}" if log2 < 0 else f"{2**log2:g}:1"


def _lengths_section(dist: Distributions) -> str:
    lengths = dist.lengths
    unit = "tokens" if lengths.exact else "proxy tokens"
    cls = "measure" if lengths.exact else "measure proxy"
    parts = [f'<p class="{cls}">Measured: {_e(lengths.measure)}.</p>']
    ticks = ["0", *(str(e) for e in lengths.edges), "∞"]  # bin i: ticks[i] < n <= ticks[i+1]
    for side in SIDES:
        hist = lengths.histogram(side)
        limit = lengths.limits[side]
        over = sum(stats[side].over_limit for stats in lengths.by_task.values())
        parts.append(
            histogram_svg(
                f"{side} length, all splits ({unit}): {over:,} of {hist.total:,} over {limit}",
                hist,
                ticks,
                xlabel=f"{side} length in {unit}, <s> and </s> included",
                limit=(limit + 1.0, f"TiO limit {limit}"),  # over the limit: n >= limit + 1
            )
        )
    rows = []
    for (split, task), stats in lengths.by_task.items():
        src, tgt = stats["source"], stats["target"]
        per_side = [v for x in (src, tgt) for v in (x.p50, x.p95, x.max, x.over_limit)]
        rows.append([split, task, src.samples, *per_side])
    limits = lengths.limits
    header = ["split", "task", "samples"]
    for side in SIDES:
        header += [f"{side} p50", f"{side} p95", f"{side} max", f"{side} > {limits[side]}"]
    parts.append(_table(header, rows, cls="lengths"))
    return "".join(parts)


def _boxes_section(dist: Distributions) -> str:
    low, step, bins = AREA_LOG10
    area = histogram_svg(
        f"box area / image area, samples with a target box ({dist.box_area.total:,})",
        dist.box_area,
        _edge_ticks(low, step, bins, lambda v: f"{10**v:.2g}"),
        xlabel="fraction of the image (log scale; the end bins hold everything beyond)",
    )
    low, step, bins = ASPECT_LOG2
    aspect = histogram_svg(
        f"box aspect width:height in pixels ({dist.box_aspect.total:,})",
        dist.box_aspect,
        _edge_ticks(low, step, bins, _ratio),
        xlabel="width : height (log scale; the end bins hold everything beyond)",
    )
    return area + aspect


def _counts_section(dist: Distributions, splits: list[str]) -> str:
    by_task: dict[str, dict[str, int]] = {}
    for (split, source, task), n in sorted(
        dist.samples.items(), key=lambda kv: (kv[0][1], kv[0][2])
    ):
        by_task.setdefault(f"{source} / {task}", {})[split] = n
    by_source: dict[str, dict[str, int]] = {}
    for (split, source), n in sorted(dist.images.items(), key=lambda kv: kv[0][1]):
        by_source.setdefault(source, {})[split] = n
    return stacked_bars_svg(
        "samples per source / task", list(by_task.items()), splits
    ) + stacked_bars_svg(
        "distinct stored images per source (by source sha256)", list(by_source.items()), splits
    )


def _accounting_section(manifest: Mapping[str, Any], splits: list[str]) -> str:
    cols = ("read", "used", "not_drawn", "excluded", "rejected")
    rows = [[src, *(int(rec[c]) for c in cols)] for src, rec in manifest["sources"].items()]
    split_rows = [
        [
            s,
            *(
                int(manifest["splits"][s].get(c, 0))
                for c in ("samples", "planned", "shortfall", "shards", "images")
            ),
        ]
        for s in splits
    ]
    return _table(
        ["source", "read", "used", "not drawn", "excluded (eval image)", "rejected"],
        rows,
        cls="accounting",
    ) + _table(
        ["split", "samples", "planned", "shortfall", "shards", "images"], split_rows, cls="splits"
    )


def _rejects_section(reasons: Sequence[RejectReason]) -> str:
    if not reasons:
        return "<p>No record was rejected.</p>"
    rows = []
    for r in reasons:
        ex = "".join(
            f'<li><span class="meta">{_e(x.source)} · {_e(x.split or "-")} · '
            f"{_e(_where(x))} · record {_e(x.record_id or '-')} · {_e(x.stage)}</span> "
            f"{_e(x.detail)}</li>"
            for x in r.examples
        )
        rows.append(
            f"<tr><td>{_e(r.reason)}</td><td class='n'>{r.count:,}</td><td><ul>{ex}</ul></td></tr>"
        )
    return (
        '<table class="rejects"><thead><tr><th>reason</th><th>records</th><th>first examples '
        f"(rejects.jsonl)</th></tr></thead><tbody>{''.join(rows)}</tbody></table>"
    )


def _where(r: Reject) -> str:
    parts = [r.file]
    parts += [
        f"{name} {v}"
        for name, v in (("line", r.line), ("row", r.row), ("item", r.item))
        if v is not None
    ]
    return ", ".join(parts)


def _grids_section(
    shown: Mapping[tuple[str, str], list[ShownSample]], manifest: Mapping[str, Any]
) -> str:
    totals: dict[tuple[str, str], int] = {}
    for c in manifest["counts"]:
        totals[(c["split"], c["task"])] = totals.get((c["split"], c["task"]), 0) + int(c["samples"])
    parts, current = [], None
    for (split, task), samples in shown.items():
        if split != current:
            if current is not None:
                parts.append("</section>")
            parts.append(f'<section class="split" id="samples-{_e(split)}"><h3>{_e(split)}</h3>')
            current = split
        parts.append(
            f'<h4 id="samples-{_e(split)}-{_e(task)}">{_e(task)} <span class="meta">first '
            f"{len(samples)} of {totals.get((split, task), 0):,} in shard order</span></h4>"
            f'<div class="grid" data-split="{_e(split)}" data-task="{_e(task)}">'
            + "".join(sample_card(s) for s in samples)
            + "</div>"
        )
    if current is not None:
        parts.append("</section>")
    return "".join(parts)


_CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"
_CSS = """
body{font-family:system-ui,sans-serif;margin:1.5rem;color:#222;background:#fafafa}
h1{font-size:1.4rem}h2{margin-top:2rem;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.6rem 0;font-size:.85rem}
td,th{border:1px solid #ccc;padding:.2rem .5rem;text-align:left;vertical-align:top}
td.n{text-align:right}
.rejects ul{margin:0;padding-left:1rem}.meta{color:#666;font-size:.8rem}
.proxy{background:#fff3cd;padding:.3rem .6rem;border-left:4px solid #e0a800}
svg.chart{display:block;margin:.8rem 0;background:#fff}
.grid{display:grid;grid-template-columns:repeat(auto-fill,minmax(272px,1fr));gap:.8rem}
figure.sample{margin:0;padding:.5rem;background:#fff;border:1px solid #ddd;min-width:0}
figure.sample img{display:block;margin:0 auto;max-width:256px;max-height:256px}
.key{font-family:monospace;font-size:.75rem;word-break:break-all}
.label{font-size:.7rem;color:#888;margin-top:.3rem;text-transform:uppercase}
pre{white-space:pre-wrap;word-break:break-word;font-size:.75rem;margin:0;max-height:12rem;overflow:auto;background:#f4f4f4;padding:.2rem}
nav a{margin-right:.8rem}
td.near img{display:block;max-width:192px;max-height:192px}
"""


def render_report(
    out: Path,
    manifest: Mapping[str, Any],
    dist: Distributions,
    shown: Mapping[tuple[str, str], list[ShownSample]],
    reasons: Sequence[RejectReason],
    sources: Path | None = None,
) -> str:
    """The report's HTML: one string, nothing external. ``sources``: the sources folder,
    to show the near-copy pairs' pictures."""
    splits = split_order(manifest)
    recipe = manifest.get("recipe", {})
    name = recipe.get("name", "?")
    sha = str(recipe.get("sha256", manifest.get("fingerprint", {}).get("recipe_sha256", "")))[:12]
    tool = manifest.get("tool", {})
    summary = (
        f"{manifest.get('samples', 0):,} samples in {len(manifest['shards'])} shards "
        f"({', '.join(splits)}); storage {manifest.get('storage', 'per_sample')}; "
        f"built by {tool.get('name', 'tio-data')} {tool.get('version', '?')}, schema "
        f"{manifest.get('schema_version', '?')}; recipe sha256 {sha}…"
    )
    nav = "".join(
        f'<a href="#{a}">{t}</a>'
        for a, t in (
            ("accounting", "accounting"),
            ("counts", "samples and images"),
            ("lengths", "lengths"),
            ("boxes", "boxes"),
            ("rejects", "rejects"),
            ("near", "near-copies"),
            ("samples", "samples"),
        )
    )
    body = (
        f"<h1>tio-data build report: recipe {_e(name)}</h1>"
        f"<p>{_e(out.name)}: {_e(summary)}</p><nav>{nav}</nav>"
        f'<h2 id="accounting">Record accounting</h2>{_accounting_section(manifest, splits)}'
        f'<h2 id="counts">Samples and images</h2>{_counts_section(dist, splits)}'
        f'<h2 id="lengths">Source and target lengths against TiO\'s limits</h2>'
        f"{_lengths_section(dist)}"
        f'<h2 id="boxes">Target boxes</h2>{_boxes_section(dist)}'
        f'<h2 id="rejects">Rejects by reason</h2>{_rejects_section(reasons)}'
        f'<h2 id="near">Near-copies of evaluation images</h2>'
        f"{near_copies_section(manifest, sources)}"
        f'<h2 id="samples">Samples (target box in yellow)</h2>{_grids_section(shown, manifest)}'
    )
    return (
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
        f'<meta http-equiv="Content-Security-Policy" content="{_CSP}">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f'<link rel="icon" href="data:,"><title>tio-data report: {_e(name)}</title>'
        f"<style>{_CSS}</style></head><body>{body}"
        f'<footer class="meta">tio-data {_e(__version__)} inspect</footer></body></html>\n'
    )


def default_report_path(out: Path) -> Path:
    """Beside the build, not in it (an output folder holds only the build)."""
    return out.parent / f"{out.name}.report.html"


def write_report(
    out: Path,
    html_path: Path | None = None,
    *,
    per_task: int = DEFAULT_PER_TASK,
    sources: Path | None = None,
) -> ReportResult:
    """Write the HTML report of the build in ``out`` (default :func:`default_report_path`);
    ``sources``: the build's sources folder, for the near-copy pairs' pictures."""
    if per_task < 1:
        raise InspectError(f"per_task must be at least 1, got {per_task}")
    manifest = load_manifest(out)
    dist = read_distributions(out, manifest)
    shown = read_samples(out, manifest, per_task)
    page = render_report(out, manifest, dist, shown, reject_examples(out, manifest), sources)
    path = html_path or default_report_path(out)
    atomic_write_text(path, page)
    return ReportResult(
        path, len(page.encode("utf-8")), sum(len(v) for v in shown.values()), len(shown)
    )
