"""The distributions of ``tio-data inspect`` and the inline SVG charts that draw them. Every
distribution is aggregated by polars from the shard parquet files beside the tars, never
by decoding an image, so memory is bounded by the histogram bins, not the samples. Charts
are plain SVG strings (no JavaScript, fonts or external reference), every text escaped,
byte-identical for the same inputs.
"""

from __future__ import annotations

import bisect
import html
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import polars as pl
from pydantic import ValidationError

from tio_data.core.boxes import NUM_BINS
from tio_data.core.token_lengths import (
    HISTOGRAM_EDGES,
    SPECIAL_PER_TEXT,
    TIO_MAX_SOURCE,
    TIO_MAX_TARGET,
    TokensReport,
)
from tio_data.errors import TioDataError
from tio_data.outputs.build_folder import build_file_problem

Side = Literal["source", "target"]
SIDES: tuple[Side, Side] = ("source", "target")

TIO_TOKEN_LIMITS: dict[Side, int] = {"source": TIO_MAX_SOURCE, "target": TIO_MAX_TARGET}

# The proxy: words, punctuation marks and location tokens, one each, plus <s> and </s>
# (TiO's counts include them). TiO's BPE splits rare words into several pieces and keeps
# a <bin_N> whole: on the demo build (full, scale 3) the proxy is 0.81-0.98 of the real
# source count (median 0.91) and 0.83-1.00 of the target count.
PROXY_PATTERN = r"<bin_\d+>|\w+|[^\w\s]"
PROXY_MEASURE = (
    "proxy, not TiO's tokenizer: words, punctuation marks and <bin_N> tokens counted one "
    "each, plus <s> and </s> (the build's manifest has no token counts: the recipe names "
    "no tokenizer)"
)

# Box area as a fraction of the image, log10 bins from 1e-4 to 1; aspect w/h (pixels),
# log2 bins from 1:16 to 16:1. Values beyond either end fall in the end bins.
AREA_LOG10 = (-4.0, 0.25, 16)  # first low, step, bins
ASPECT_LOG2 = (-4.0, 0.5, 16)

SPLIT_COLOURS = ("#4878d0", "#ee854a", "#6acc64", "#d65f5f", "#956cb4", "#8c613c")


class InspectError(TioDataError):
    """A build that cannot be inspected; the message names the file."""


@dataclass(frozen=True)
class Histogram:
    """Counts over bins with low edges ``lows``: bin i holds lows[i] <= v < lows[i + 1];
    the first bin also holds everything below lows[0], the last everything from
    lows[-1] up (an open bin)."""

    lows: tuple[float, ...]
    counts: tuple[int, ...]

    def __post_init__(self) -> None:
        if len(self.lows) != len(self.counts) or not self.lows:
            raise ValueError(f"{len(self.lows)} bin edges for {len(self.counts)} counts")

    @property
    def total(self) -> int:
        return sum(self.counts)


@dataclass(frozen=True)
class LengthStats:
    """One side (source or target) of one split/task: samples per bin of
    :attr:`TokenLengths.edges`, the largest length, nearest-rank percentiles, and how many
    samples exceed TiO's limit."""

    counts: tuple[int, ...]
    max: int
    p50: int
    p95: int
    over_limit: int

    @property
    def samples(self) -> int:
        return sum(self.counts)


@dataclass(frozen=True)
class TokenLengths:
    measure: str  # what was counted, shown beside every figure
    exact: bool  # True: TiO's tokenizer; False: the proxy
    limits: dict[Side, int]
    # bin i holds edges[i-1] < n <= edges[i] (bin 0: n <= edges[0]); the last, n > edges[-1]
    edges: tuple[int, ...]
    by_task: dict[tuple[str, str], dict[Side, LengthStats]]  # (split, task) -> side -> stats

    def histogram(self, side: Side) -> Histogram:
        """Every split and task of one side, as a :class:`Histogram` (integer lengths:
        bin i holds edges[i-1] + 1 <= n < edges[i] + 1)."""
        bins = len(self.edges) + 1
        counts = [0] * bins
        for stats in self.by_task.values():
            for i, n in enumerate(stats[side].counts):
                counts[i] += n
        return Histogram((0.0, *(e + 1.0 for e in self.edges)), tuple(counts))


@dataclass(frozen=True)
class Distributions:
    samples: dict[tuple[str, str, str], int]  # (split, source, task) -> samples
    images: dict[tuple[str, str], int]  # (split, source) -> distinct stored images
    box_area: Histogram  # log10 of box area / image area, samples with a target box
    box_aspect: Histogram  # log2 of box width / height in pixels
    lengths: TokenLengths


# --------------------------------------------------------------------------- reading


def shard_parquets(out: Path, manifest: Mapping[str, Any]) -> list[Path]:
    """The parquet beside every shard the manifest lists; a missing one is an error."""
    paths = [out / (Path(s["name"]).stem + ".parquet") for s in manifest["shards"]]
    missing = [p.name for p in paths if build_file_problem(out, p.name) == "missing"]
    if missing:
        raise InspectError(f"{out}: missing shard parquet files {missing[:5]}")
    for p in paths:  # a symlink out of the folder, a FIFO: never read
        if (problem := build_file_problem(out, p.name)) is not None:
            raise InspectError(f"{p}: {problem}")
    return paths


def read_distributions(out: Path, manifest: Mapping[str, Any]) -> Distributions:
    """The distributions of the report, read from the build's shard parquet files.

    Token lengths are the real counts of TiO's tokenizer when the manifest holds them
    (``manifest["tokens"]``, :class:`tio_data.core.token_lengths.TokensReport`, written when the
    recipe names a tokenizer); otherwise they are a **proxy** computed from the texts
    (:data:`PROXY_PATTERN`), labelled as such wherever it is shown. Either way the report gets a
    :class:`TokenLengths` in the bins of :data:`tio_data.core.token_lengths.HISTOGRAM_EDGES`.
    """
    files = shard_parquets(out, manifest)
    samples: dict[tuple[str, str, str], int] = {}
    for c in manifest["counts"]:
        key = (c["split"], c["source"], c["task"])
        samples[key] = samples.get(key, 0) + int(c["samples"])
    if not files:
        empty = Histogram((0.0,), (0,))
        return Distributions(samples, {}, empty, empty, _no_lengths(manifest))
    try:
        return _distributions(manifest, files, samples)
    except (OSError, pl.exceptions.PolarsError) as exc:  # a parquet not of a shard's schema
        raise InspectError(f"{out}: the shard parquets cannot be read: {str(exc)[:200]}") from None


def _distributions(
    manifest: Mapping[str, Any], files: list[Path], samples: dict[tuple[str, str, str], int]
) -> Distributions:
    lf = pl.scan_parquet([str(f) for f in files], glob=False)
    images = {
        (r["split"], r["source"]): int(r["images"])
        for r in _collect(
            lf.group_by("split", "source").agg(
                pl.col("image_source_sha256").n_unique().alias("images")
            )
        ).iter_rows(named=True)
    }
    area, aspect = _box_histograms(lf)
    tokens = manifest.get("tokens")
    lengths = lengths_from_manifest(tokens) if tokens is not None else _proxy_lengths(lf)
    return Distributions(samples, images, area, aspect, lengths)


def _collect(lf: pl.LazyFrame) -> pl.DataFrame:
    return lf.collect(engine="streaming")


def _bin_index(value: pl.Expr, first_low: float, step: float, bins: int) -> pl.Expr:
    return ((value - first_low) / step).floor().clip(0, bins - 1).cast(pl.Int32)


def _counts(df: pl.DataFrame, bins: int) -> tuple[int, ...]:
    counts = [0] * bins
    for b, n in df.iter_rows():
        counts[b] = int(n)
    return tuple(counts)


def _box_histograms(lf: pl.LazyFrame) -> tuple[Histogram, Histogram]:
    """Area and aspect of every sample's target box, from its location tokens (bins are
    normalized coordinates: bin / (NUM_BINS - 1), the exact decoder of tio_data.core.boxes)
    and the stored image's size."""
    coords = pl.col("target_tokens").str.extract_all(r"\d+").list.eval(pl.element().cast(pl.Int32))
    w_norm = (coords.list.get(2) - coords.list.get(0)) / (NUM_BINS - 1)
    h_norm = (coords.list.get(3) - coords.list.get(1)) / (NUM_BINS - 1)
    boxes = (
        lf.filter(pl.col("target_tokens").is_not_null())
        .select(
            w_norm.alias("w"),
            h_norm.alias("h"),
            pl.col("width").cast(pl.Float64).alias("W"),
            pl.col("height").cast(pl.Float64).alias("H"),
        )
        .filter((pl.col("w") > 0) & (pl.col("h") > 0))
    )
    hists = []
    for name, value, (low, step, bins) in (
        ("area", (pl.col("w") * pl.col("h")).log10(), AREA_LOG10),
        ("aspect", (pl.col("w") * pl.col("W") / (pl.col("h") * pl.col("H"))).log(2), ASPECT_LOG2),
    ):
        df = _collect(
            boxes.select(_bin_index(value, low, step, bins).alias(name)).group_by(name).len()
        )
        hists.append(Histogram(tuple(low + i * step for i in range(bins)), _counts(df, bins)))
    return hists[0], hists[1]


def length_stats(lengths: Mapping[int, int], edges: Sequence[int], limit: int) -> LengthStats:
    """:class:`LengthStats` of exact counts ``{length: samples}`` in the bins of ``edges``
    (:class:`TokenLengths`' convention, that of :mod:`tio_data.core.token_lengths`)."""
    counts = [0] * (len(edges) + 1)
    for n, k in lengths.items():
        counts[bisect.bisect_left(edges, n)] += k
    total, ranked = sum(lengths.values()), sorted(lengths.items())

    def nearest_rank(q: int) -> int:  # the least n with at least q % of samples <= n
        rank, seen = -(-q * total // 100), 0
        for n, k in ranked:
            seen += k
            if seen >= rank:
                return n
        return 0

    over = sum(k for n, k in ranked if n > limit)
    return LengthStats(
        tuple(counts), max(lengths, default=0), nearest_rank(50), nearest_rank(95), over
    )


def _proxy_lengths(lf: pl.LazyFrame) -> TokenLengths:
    """The proxy lengths of every sample (:data:`PROXY_PATTERN`), per split and task:
    the query returns one row per split, task and distinct length."""
    column = {"source": "src_text", "target": "tgt_text"}
    by_task: dict[tuple[str, str], dict[Side, LengthStats]] = {}
    for side in SIDES:
        n = pl.col(column[side]).str.count_matches(PROXY_PATTERN) + SPECIAL_PER_TEXT
        rows = _collect(lf.group_by("split", "task", n.alias("n")).len().sort("split", "task", "n"))
        exact: dict[tuple[str, str], dict[int, int]] = {}
        for split, task, length, k in rows.iter_rows():
            exact.setdefault((split, task), {})[int(length)] = int(k)
        for key, lengths in exact.items():
            stats = length_stats(lengths, HISTOGRAM_EDGES, TIO_TOKEN_LIMITS[side])
            by_task.setdefault(key, {})[side] = stats
    return TokenLengths(
        PROXY_MEASURE, False, dict(TIO_TOKEN_LIMITS), HISTOGRAM_EDGES, dict(sorted(by_task.items()))
    )


def _no_lengths(manifest: Mapping[str, Any]) -> TokenLengths:
    tokens = manifest.get("tokens")
    if tokens is not None:
        return lengths_from_manifest(tokens)
    return TokenLengths(PROXY_MEASURE, False, dict(TIO_TOKEN_LIMITS), HISTOGRAM_EDGES, {})


def lengths_from_manifest(tokens: Any) -> TokenLengths:
    """The real token counts a build wrote into its manifest (a
    :class:`tio_data.core.token_lengths.TokensReport`)."""
    try:
        report = TokensReport.model_validate(tokens)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise InspectError(
            f"manifest.json: tokens.{where}: {first['msg']} "
            "(not a tio_data.core.token_lengths.TokensReport)"
        ) from None
    edges = tuple(report.histogram_edges)
    by_task: dict[tuple[str, str], dict[Side, LengthStats]] = {}
    for split, split_tokens in report.splits.items():
        for task, t in split_tokens.tasks.items():
            sides = {}
            for side, stats in (("source", t.source), ("target", t.target)):
                if len(stats.histogram) != len(edges) + 1:
                    raise InspectError(
                        f"manifest.json: tokens.splits.{split}.tasks.{task}.{side}: "
                        f"{len(stats.histogram)} bins for {len(edges)} edges"
                    )
                sides[side] = LengthStats(
                    tuple(stats.histogram), stats.max, stats.p50, stats.p95, stats.over
                )
            by_task[(split, task)] = sides
    measure = (
        f"TiO's tokenizer ({report.library}, {report.vocab_size:,} tokens, files sha256 "
        f"{report.tokenizer_sha256[:12]}…), <s> and </s> included, of the rendered texts; "
        f"over-long samples: {report.over_limit}"
    )
    limits: dict[Side, int] = {"source": report.max_source, "target": report.max_target}
    return TokenLengths(measure, True, limits, edges, dict(sorted(by_task.items())))


# --------------------------------------------------------------------------- SVG


def _e(text: object) -> str:
    return html.escape(str(text), quote=True)


def _f(v: float) -> str:
    return f"{v:.1f}"


_FONT = 'font-family="sans-serif" font-size="11"'


def stacked_bars_svg(
    title: str, rows: Sequence[tuple[str, Mapping[str, int]]], series: Sequence[str]
) -> str:
    """Horizontal bars, one per row label, stacked by series (e.g. splits), with the
    row's total at the end and a legend; every segment has a hover title."""
    label_w = 8 + 6.6 * max((len(label) for label, _ in rows), default=4)
    bar_w, row_h, top = 420.0, 18.0, 34.0
    width = label_w + bar_w + 70
    height = top + row_h * len(rows) + 8
    peak = max((sum(v.values()) for _, v in rows), default=0) or 1
    colour = {s: SPLIT_COLOURS[i % len(SPLIT_COLOURS)] for i, s in enumerate(series)}
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" class="chart" width="{_f(width)}" '
        f'height="{_f(height)}" viewBox="0 0 {_f(width)} {_f(height)}" role="img" '
        f'aria-label="{_e(title)}" {_FONT}>',
        f'<text x="0" y="12" font-weight="bold">{_e(title)}</text>',
    ]
    x = label_w
    for s in series:
        parts.append(f'<rect x="{_f(x)}" y="18" width="10" height="10" fill="{colour[s]}"/>')
        parts.append(f'<text x="{_f(x + 14)}" y="27">{_e(s)}</text>')
        x += 22 + 6.6 * len(s)
    for i, (label, values) in enumerate(rows):
        y = top + i * row_h
        parts.append(
            f'<text x="{_f(label_w - 6)}" y="{_f(y + 12)}" text-anchor="end">{_e(label)}</text>'
        )
        x = label_w
        for s in series:
            n = values.get(s, 0)
            if n <= 0:
                continue
            w = bar_w * n / peak
            parts.append(
                f'<rect x="{_f(x)}" y="{_f(y + 2)}" width="{_f(max(w, 0.5))}" '
                f'height="{_f(row_h - 4)}" fill="{colour[s]}"><title>{_e(label)}, {_e(s)}: '
                f"{n:,}</title></rect>"
            )
            x += w
        parts.append(f'<text x="{_f(x + 4)}" y="{_f(y + 12)}">{sum(values.values()):,}</text>')
    parts.append("</svg>")
    return "".join(parts)


def histogram_svg(
    title: str,
    hist: Histogram,
    tick: Sequence[str],
    *,
    xlabel: str,
    limit: tuple[float, str] | None = None,
) -> str:
    """Vertical bars over equal-width bins, ``tick[i]`` under every few bins (the first
    tick is the low edge of the first bin; ``len(tick) == len(hist.counts) + 1``, the
    last naming the open end), and, with ``limit=(value, label)``, a red line at
    ``value`` on the binned axis with the share of samples beyond it."""
    if len(tick) != len(hist.counts) + 1:
        raise ValueError(f"{len(tick)} ticks for {len(hist.counts)} bins")
    left, top, plot_w, plot_h = 46.0, 22.0, 560.0, 140.0
    width, height = left + plot_w + 16, top + plot_h + 40
    bins = len(hist.counts)
    bw = plot_w / bins
    peak = max(hist.counts) or 1
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" class="chart" width="{_f(width)}" '
        f'height="{_f(height)}" viewBox="0 0 {_f(width)} {_f(height)}" role="img" '
        f'aria-label="{_e(title)}" {_FONT}>',
        f'<text x="0" y="12" font-weight="bold">{_e(title)}</text>',
        f'<line x1="{_f(left)}" y1="{_f(top + plot_h)}" x2="{_f(left + plot_w)}" '
        f'y2="{_f(top + plot_h)}" stroke="#555"/>',
        f'<text x="{_f(left - 4)}" y="{_f(top + 8)}" text-anchor="end">{peak:,}</text>',
        f'<text x="{_f(left - 4)}" y="{_f(top + plot_h)}" text-anchor="end">0</text>',
    ]
    for i, n in enumerate(hist.counts):
        h = plot_h * n / peak
        x = left + i * bw
        parts.append(
            f'<rect x="{_f(x + 0.5)}" y="{_f(top + plot_h - h)}" width="{_f(max(bw - 1, 0.5))}" '
            f'height="{_f(h)}" fill="#4878d0"><title>{_e(tick[i])} to {_e(tick[i + 1])}: '
            f"{n:,}</title></rect>"
        )
    every = max(1, math.ceil(bins / 8))
    for i in range(0, bins + 1, every):
        parts.append(
            f'<text x="{_f(left + i * bw)}" y="{_f(top + plot_h + 14)}" '
            f'text-anchor="middle">{_e(tick[i])}</text>'
        )
    parts.append(
        f'<text x="{_f(left + plot_w / 2)}" y="{_f(top + plot_h + 32)}" '
        f'text-anchor="middle">{_e(xlabel)}</text>'
    )
    if limit is not None:
        value, label = limit
        x = left + plot_w * _axis_position(hist.lows, value)
        parts.append(
            f'<line class="limit" x1="{_f(x)}" y1="{_f(top - 4)}" x2="{_f(x)}" '
            f'y2="{_f(top + plot_h)}" stroke="#c00" stroke-width="2"/>'
            f'<text x="{_f(x + 4)}" y="{_f(top + 6)}" fill="#c00">{_e(label)}</text>'
        )
    parts.append("</svg>")
    return "".join(parts)


def _axis_position(lows: Sequence[float], value: float) -> float:
    """Where ``value`` falls on an axis of equal-width bins with these low edges, as a
    fraction of its width (bins are drawn equally wide whatever their span)."""
    n = len(lows)
    if value <= lows[0]:
        return 0.0
    for i in range(n - 1):
        if value < lows[i + 1]:
            return (i + (value - lows[i]) / (lows[i + 1] - lows[i])) / n
    return (n - 1) / n if n > 1 else 0.0
