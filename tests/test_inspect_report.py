"""``tio-data inspect``: the HTML report (rendered in a real headless Chromium), the
thumbnails' boxes, escaping, contact sheets, both storage modes."""

from __future__ import annotations

import io
import json
import re
import shutil
import tarfile
from pathlib import Path

import polars as pl
import pytest
from PIL import Image
from typer.testing import CliRunner

from tio_data.cli import app
from tio_data.core.schema import Sample
from tio_data.core.token_lengths import HISTOGRAM_EDGES
from tio_data.pipeline import run_build
from tio_data.tools.inspect_plots import (
    PROXY_PATTERN,
    TIO_TOKEN_LIMITS,
    length_stats,
    read_distributions,
)
from tio_data.tools.inspect_report import (
    BOX_COLOUR,
    BOX_OUTLINE,
    SHEET_LABEL,
    SHEET_PAD,
    THUMB_SIDE,
    InspectError,
    box_line_width,
    box_thumbnail,
    load_manifest,
    read_samples,
    reject_examples,
    render_report,
    sample_card,
    write_contact_sheet,
    write_report,
)

REPO = Path(__file__).resolve().parent.parent
XSS = '</pre><script>console.error("xss")</script><img src=x onerror="console.error(1)"> & "q"'


@pytest.fixture(scope="module")
def full_build(tmp_path_factory: pytest.TempPathFactory, bad_demo_sources: Path) -> Path:
    """recipes/full.yaml on the demo sources with planted bad records (rejects of ~40
    reasons), per-sample storage."""
    out = tmp_path_factory.mktemp("inspect") / "full"
    run_build(
        REPO / "recipes" / "full.yaml",
        bad_demo_sources,
        out,
        progress=False,
        unknown_evaluation_images="warn",
    )
    return out


def _ivg_build(root: Path, sources: Path, name: str, shard: str) -> Path:
    recipe = root / f"{name}.yaml"
    recipe.write_text(
        f"extends: {REPO / 'recipes' / 'ivg.yaml'}\nname: {name}\nshard: {shard}\n",
        encoding="utf-8",
    )
    run_build(recipe, sources, root / name, progress=False)
    return root / name


@pytest.fixture(scope="module")
def mode_builds(tmp_path_factory: pytest.TempPathFactory, demo_sources: Path) -> tuple[Path, Path]:
    """The same samples in the same order, stored per sample and grouped."""
    root = tmp_path_factory.mktemp("inspect-modes")
    per_sample = _ivg_build(root, demo_sources, "per_sample", "{storage: per_sample, order: image}")
    grouped = _ivg_build(root, demo_sources, "grouped", "{storage: grouped}")
    return per_sample, grouped


def _flat_jpeg(size: tuple[int, int], colour: tuple[int, int, int] = (120, 120, 120)) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", size, colour).save(buf, "JPEG", quality=95)
    return buf.getvalue()


# --------------------------------------------------------------------------- boxes


@pytest.mark.parametrize(
    ("size", "box"),
    [
        ((200, 100), (50.0, 20.0, 150.0, 80.0)),  # enlarged 1.28x to 256x128
        ((2000, 1000), (500.0, 200.0, 1500.0, 800.0)),  # DCT-scaled decode, then 0.128x
        ((90, 300), (0.0, 0.0, 90.0, 300.0)),  # the whole image: clamped to the border
    ],
)
def test_box_is_drawn_where_target_box_is(size: tuple[int, int], box: tuple) -> None:
    thumb = box_thumbnail(_flat_jpeg(size), size, box)
    assert max(thumb.size) == THUMB_SIDE
    sx, sy = thumb.size[0] / size[0], thumb.size[1] / size[1]
    x1, y1 = round(box[0] * sx), round(box[1] * sy)
    x2, y2 = round(box[2] * sx) - 1, round(box[3] * sy) - 1
    x1, y1 = max(x1, 0), max(y1, 0)
    x2, y2 = min(x2, thumb.size[0] - 1), min(y2, thumb.size[1] - 1)
    thick = box_line_width(thumb.size)
    mid_x, mid_y = (x1 + x2) // 2, (y1 + y2) // 2
    px = thumb.load()
    # the coloured band runs along the inside of all four edges
    for p in ((x1, mid_y), (x2, mid_y), (mid_x, y1), (mid_x, y2), (x1 + thick - 1, mid_y)):
        assert px[p] == BOX_COLOUR, p
    # a black line just inside the band; just outside it when the box is not at the border
    assert px[x1 + thick, mid_y] == BOX_OUTLINE
    if x1 > 0:
        assert px[x1 - 1, mid_y] == BOX_OUTLINE
        assert px[0, 0] != BOX_COLOUR and px[0, 0] != BOX_OUTLINE
    # the inside of the region is the image, untouched
    r, g, b = px[mid_x, mid_y]
    assert abs(r - 120) <= 3 and abs(g - 120) <= 3 and abs(b - 120) <= 3


def test_thumbnail_without_a_box_and_a_frame_mismatch() -> None:
    thumb = box_thumbnail(_flat_jpeg((64, 32)), (64, 32), None)
    assert thumb.size == (256, 128)
    assert BOX_COLOUR not in {c for _, c in thumb.getcolors(1 << 16)}
    with pytest.raises(ValueError, match="its JSON says 65x32"):
        box_thumbnail(_flat_jpeg((64, 32)), (65, 32), None)


@pytest.mark.slow
def test_thumbnail_box_matches_the_shard_sample(mode_builds: tuple[Path, Path]) -> None:
    """A grid thumbnail's box is the sample's target.box scaled to the thumbnail."""
    out = mode_builds[0]
    shown = read_samples(out, load_manifest(out), 1, task="invig_grounding")
    sample = next(iter(shown.values()))[0]
    assert sample.sample.target is not None
    x1, y1, _, y2 = sample.sample.target.box
    w, h = sample.sample.image.width, sample.sample.image.height
    tw, th = sample.thumbnail_size
    with Image.open(io.BytesIO(sample.thumbnail_jpeg)) as img:
        rgb = img.convert("RGB")
    px = rgb.load()
    cx, cy = round(x1 * tw / w), round((y1 + y2) / 2 * th / h)
    r, g, b = px[cx, cy]  # yellow, after JPEG: red and green high, blue low
    assert r > 200 and g > 180 and b < 90, (r, g, b)


# --------------------------------------------------------------------------- escaping


@pytest.mark.slow
def test_sample_texts_are_escaped(mode_builds: tuple[Path, Path]) -> None:
    out = mode_builds[0]
    shown = next(iter(read_samples(out, load_manifest(out), 1).values()))[0]
    evil = shown.sample.model_copy(update={"src_text": XSS, "tgt_text": "<b>&amp;</b>"})
    card = sample_card(type(shown)(evil, shown.thumbnail_jpeg, shown.thumbnail_size))
    assert "<script" not in card and "<b>" not in card and 'onerror="' not in card
    assert "&lt;/pre&gt;&lt;script&gt;console.error(&quot;xss&quot;)&lt;/script&gt;" in card
    assert "&lt;b&gt;&amp;amp;&lt;/b&gt;" in card


@pytest.mark.slow
def test_report_is_self_contained_and_deterministic(full_build: Path, tmp_path: Path) -> None:
    a = write_report(full_build, tmp_path / "a.html", per_task=2)
    b = write_report(full_build, tmp_path / "b.html", per_task=2)
    page = a.path.read_text(encoding="utf-8")
    assert page == b.path.read_text(encoding="utf-8")
    assert a.bytes == len(page.encode("utf-8"))
    assert "<script" not in page.lower()
    refs = re.findall(r'\b(?:src|href)="([^"]*)"', page)
    assert refs and all(r.startswith(("data:", "#")) for r in refs), sorted(set(refs))[:5]
    assert "url(" not in page and "@import" not in page
    assert "Content-Security-Policy" in page and "default-src 'none'" in page


# --------------------------------------------------------------------------- selection


@pytest.mark.slow
def test_first_samples_per_split_and_task_in_shard_order(full_build: Path) -> None:
    manifest = load_manifest(full_build)
    shown = read_samples(full_build, manifest, 5)
    rows = pl.read_parquet(
        [
            full_build / (Path(s["name"]).stem + ".parquet")
            for s in sorted(manifest["shards"], key=lambda s: s["name"])
        ]
    )
    expected: dict[tuple[str, str], list[str]] = {}
    for split, task, key in rows.select("split", "task", "key").iter_rows():
        expected.setdefault((split, task), [])
        if len(expected[(split, task)]) < 5:
            expected[(split, task)].append(key)
    assert {k: [s.sample.key for s in v] for k, v in shown.items()} == expected
    assert next(iter(shown))[0] == "train"  # the train split first
    small = read_samples(full_build, manifest, 10**6, split="validation", task="invig_grounding")
    assert len(small[("validation", "invig_grounding")]) == 1  # all there are


def test_both_storage_modes_show_the_same_samples(mode_builds: tuple[Path, Path]) -> None:
    per_sample, grouped = mode_builds
    assert load_manifest(grouped)["storage"] == "grouped"
    a = read_samples(per_sample, load_manifest(per_sample), 3)
    b = read_samples(grouped, load_manifest(grouped), 3)
    assert list(a) == list(b) and sum(len(v) for v in a.values()) > 12
    for k in a:
        # the recipes differ only in name and storage, which samples carry as `recipe`
        same = [s.sample.model_dump(exclude={"recipe"}) for s in a[k]]
        assert same == [s.sample.model_dump(exclude={"recipe"}) for s in b[k]]
        assert [s.thumbnail_jpeg for s in a[k]] == [s.thumbnail_jpeg for s in b[k]]


def test_grouped_report_renders(mode_builds: tuple[Path, Path], tmp_path: Path) -> None:
    result = write_report(mode_builds[1], tmp_path / "g.html", per_task=2)
    page = result.path.read_text(encoding="utf-8")
    assert "storage grouped" in page
    assert (
        page.count('<figure class="sample"')
        == result.shown
        == sum(min(2, n) for n in _task_totals(mode_builds[1]).values())
    )


def _task_totals(out: Path) -> dict[tuple[str, str], int]:
    totals: dict[tuple[str, str], int] = {}
    for c in load_manifest(out)["counts"]:
        totals[(c["split"], c["task"])] = totals.get((c["split"], c["task"]), 0) + c["samples"]
    return totals


# --------------------------------------------------------------------------- figures


def test_distributions_from_the_parquet(full_build: Path) -> None:
    manifest = load_manifest(full_build)
    dist = read_distributions(full_build, manifest)
    rows = pl.read_parquet(full_build / "*.parquet")
    assert sum(dist.samples.values()) == manifest["samples"] == rows.height
    assert dist.box_area.total == dist.box_aspect.total == rows["target_tokens"].is_not_null().sum()
    assert not dist.lengths.exact and "proxy" in dist.lengths.measure
    pattern = re.compile(PROXY_PATTERN)
    for (split, task), stats in dist.lengths.by_task.items():
        mine = rows.filter((pl.col("split") == split) & (pl.col("task") == task))
        for side, column in (("source", "src_text"), ("target", "tgt_text")):
            n = [len(pattern.findall(t)) + 2 for t in mine[column]]  # + <s> and </s>
            assert stats[side].max == max(n)
            assert stats[side].over_limit == sum(v > TIO_TOKEN_LIMITS[side] for v in n)
            assert stats[side].samples == len(n)
            assert stats[side].p50 == sorted(n)[(len(n) + 1) // 2 - 1]
    images = rows.group_by("split", "source").agg(pl.col("image_source_sha256").n_unique())
    assert dist.images == {(s, src): n for s, src, n in images.iter_rows()}


def test_token_counts_from_the_manifest_replace_the_proxy(full_build: Path) -> None:
    manifest = load_manifest(full_build)
    edges = list(HISTOGRAM_EDGES)
    lengths = {"min": 20, "max": 333, "mean": 90.5, "p50": 80, "p90": 150, "p95": 200}
    side = {**lengths, "p99": 300, "over": 2, "histogram": [0] * (len(edges) + 1)}
    side["histogram"][2], side["histogram"][21] = 5, 2  # 33..48 and 337..352 tokens
    task = {"samples": 7, "source": side, "target": side, "over_limit": 2}
    task |= {"kept": 2, "rejected": 0, "truncated": 0, "beyond_tio": 0}
    manifest["tokens"] = {
        "tokenizer_sha256": "ab" * 32,
        "library": "tokenizers 0.23.3",
        "vocab_size": 59457,
        "max_source": 240,
        "max_target": 320,
        "over_limit": "keep",
        "target_side": "left",
        "histogram_edges": edges,
        "splits": {"train": {"all": task, "tasks": {"invig_question": task}}},
    }
    dist = read_distributions(full_build, manifest)
    assert dist.lengths.exact and dist.lengths.measure.startswith("TiO's tokenizer (tokenizers")
    assert dist.lengths.histogram("source").counts == tuple(side["histogram"])
    stats = dist.lengths.by_task[("train", "invig_question")]["target"]
    assert (stats.p50, stats.p95, stats.max, stats.over_limit) == (80, 200, 333, 2)
    page = render_report(full_build, manifest, dist, {}, [])
    assert "TiO&#x27;s tokenizer (tokenizers 0.23.3" in page and "proxy, not" not in page
    assert "2 of 7 over 240" in page
    manifest["tokens"]["splits"]["train"]["tasks"]["invig_question"]["source"] = {"max": 3}
    with pytest.raises(
        InspectError, match=r"manifest\.json: tokens\.splits\.train\..*source\.min: Field required"
    ):
        read_distributions(full_build, manifest)


def test_length_stats_bins_as_tio_data_tokens() -> None:
    """Bin i holds edges[i-1] < n <= edges[i]; percentiles by nearest rank."""
    stats = length_stats({0: 1, 16: 1, 17: 1, 240: 1, 241: 6}, [16, 32, 240], 240)
    assert stats.counts == (2, 1, 1, 6)
    assert (stats.max, stats.over_limit, stats.p50, stats.p95) == (241, 6, 241, 241)
    assert length_stats({}, [16], 240).counts == (0, 0)


def test_rejects_by_reason_with_examples(full_build: Path) -> None:
    manifest = load_manifest(full_build)
    reasons = reject_examples(full_build, manifest, per_reason=2)
    by_reason = manifest["rejects"]["by_reason"]
    assert len(by_reason) > 30
    assert {r.reason: r.count for r in reasons} == by_reason
    for r in reasons:
        assert 1 <= len(r.examples) <= min(2, r.count)
        assert all(x.reason == r.reason for x in r.examples)
    counts = [r.count for r in reasons]
    assert counts == sorted(counts, reverse=True)


def test_contact_sheet_dimensions(full_build: Path, tmp_path: Path) -> None:
    cell_w, cell_h = THUMB_SIDE + 2 * SHEET_PAD, THUMB_SIDE + 2 * SHEET_PAD + SHEET_LABEL
    for per_task, (cols, rows) in ((6, (4, 2)), (3, (3, 1)), (8, (4, 2))):
        png = tmp_path / f"sheet{per_task}.png"
        path, n = write_contact_sheet(full_build, png, "invig_grounding", per_task=per_task)
        assert n == per_task
        with Image.open(path) as img:
            assert img.format == "PNG" and img.size == (cols * cell_w, rows * cell_h)
            rgb = img.convert("RGB")
        assert BOX_COLOUR in {c for _, c in rgb.getcolors(1 << 20)}  # the boxes, drawn
    _, n = write_contact_sheet(
        full_build, tmp_path / "v.png", "invig_grounding", split="validation"
    )
    assert n == 1
    with pytest.raises(InspectError, match="no samples of task 'nope'; tasks: guesswhat_answer"):
        write_contact_sheet(full_build, tmp_path / "x.png", "nope")
    with pytest.raises(InspectError, match="split 'validation' has no invig_question"):
        write_contact_sheet(full_build, tmp_path / "x.png", "invig_question", split="validation")


# --------------------------------------------------------------------------- CLI


def test_cli_inspect(full_build: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    report = tmp_path / "r.html"
    sheet = tmp_path / "s.png"
    result = runner.invoke(
        app, ["inspect", str(full_build), "--html", str(report), "--per-task", "1"]
    )
    assert result.exit_code == 0, result.output
    assert report.is_file() and f"wrote {report}" in result.output
    result = runner.invoke(
        app, ["inspect", str(full_build), "--sheet", str(sheet), "--task", "invig_answer"]
    )
    assert result.exit_code == 0, result.output
    assert sheet.is_file() and "8 invig_answer samples" in result.output
    result = runner.invoke(app, ["inspect", str(full_build), "--sheet", str(sheet)])
    assert result.exit_code == 2 and "--sheet needs --task" in result.output
    result = runner.invoke(app, ["inspect", str(tmp_path)])
    assert result.exit_code == 2 and "no manifest.json" in result.output
    result = runner.invoke(app, ["inspect", "--help"])
    assert result.exit_code == 0 and "Example: tio-data inspect" in result.output


# --------------------------------------------------------------------------- browser


def _chromium() -> str:
    path = shutil.which("chromium")
    if path is None:
        pytest.fail(
            "Chromium is not installed: scripts/setup.sh dev installs it (apt-get install chromium)"
        )
    return path


def _plant_text(out: Path, text: str) -> str:
    """Rewrite the first sample of the first train shard with ``text`` as its source and
    target texts (a dataset's text is untrusted); returns its key."""
    tar_path = out / "train-000000.tar"
    with tarfile.open(tar_path) as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar]  # type: ignore[union-attr]
    key = next(m.name for m, _ in members if m.name.endswith(".json")).removesuffix(".json")
    with tarfile.open(tar_path, "w", format=tarfile.USTAR_FORMAT) as tar:
        for member, data in members:
            if member.name == f"{key}.json":
                sample = json.loads(data)
                sample["src_text"], sample["tgt_text"] = text, text
                data = json.dumps(sample).encode()
                Sample.model_validate_json(data)
                member.size = len(data)
            tar.addfile(member, io.BytesIO(data))
    return key


@pytest.mark.slow
def test_report_in_headless_chromium(full_build: Path, tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    out = tmp_path / "full"
    shutil.copytree(full_build, out)
    planted = _plant_text(out, XSS)
    per_task = 3
    result = write_report(out, tmp_path / "report.html", per_task=per_task)
    totals = _task_totals(out)
    messages: list[tuple[str, str]] = []
    requests: list[str] = []
    url = result.path.resolve().as_uri()
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=_chromium(),
            args=[
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
            ],
        )
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.on("console", lambda m: messages.append((m.type, m.text)))
            page.on("pageerror", lambda e: messages.append(("pageerror", str(e))))
            page.on("request", lambda r: requests.append(r.url))
            page.goto(url, wait_until="load")
            counts = page.eval_on_selector_all(
                "div.grid",
                "gs => gs.map(g => [g.dataset.split, g.dataset.task,"
                " g.querySelectorAll('figure.sample img').length])",
            )
            broken = page.eval_on_selector_all(
                "figure.sample img",
                "is => is.filter(i => !i.complete || i.naturalWidth === 0).length",
            )
            scripts = page.eval_on_selector_all("script", "s => s.length")
            planted_text = page.locator(f'figure[data-key="{planted}"] pre.src').inner_text()
            title = page.title()
            page.screenshot(path=str(tmp_path / "report.png"))
            page.locator("#samples").scroll_into_view_if_needed()
            page.locator("div.grid").first.screenshot(path=str(tmp_path / "grid.png"))
        finally:
            browser.close()
    assert [m for m in messages if m[0] in ("error", "pageerror")] == [], messages
    assert requests == [url], requests  # the document itself, nothing else (data: is not fetched)
    assert {(s, t): n for s, t, n in counts} == {k: min(per_task, n) for k, n in totals.items()}
    assert broken == 0 and scripts == 0
    assert planted_text == XSS and title == "tio-data report: full"
    for name, least in (("report.png", (1280, 900)), ("grid.png", (600, 200))):
        with Image.open(tmp_path / name) as shot:
            assert shot.format == "PNG" and shot.size[0] >= least[0] and shot.size[1] >= least[1]
            colours = shot.convert("RGB").getcolors(1 << 24)
        assert colours is not None and len(colours) > 50, name  # not blank
