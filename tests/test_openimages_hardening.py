"""OpenImages under hostile input (issue 12, items 2, 4 and part of 11), through the CLI.

Each case is a small edit of the scale-1 demo tree's ``openimages`` folder, built with a
trimmed recipe (``extends`` full, only the openimages source, ``round_total_to: 1``,
``limits.max_record_bytes`` 300 kB): its expected reject at its CSV line, the manifest's
counts adding up, and the peak RSS of the build (every child of this test process waited
for so far: an upper bound for each build) under 1 GB, with inputs far over the limits
so that a bound that were not structural would show.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import subprocess
import tarfile
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from cli_runs import FULL_SOURCES, MAX_RSS_MIB, cli_build

from tio_data.core.schema import Detection, ImageRef, ObjectAnn, Provenance
from tio_data.io.readers import BadItem, LineBlock, iter_line_blocks
from tio_data.prompts import Draw, RenderError, get_task
from tio_data.prompts.base import TaskRenderer
from tio_data.prompts.detection import MAX_EXPANDED_INTS

REPO = Path(__file__).resolve().parents[1]
FULL = REPO / "recipes" / "full.yaml"
LIMIT = 300_000  # limits.max_record_bytes of these builds
TRAIN = "openimages/oidv6-train-annotations-bbox.csv"
TEST = "openimages/test-annotations-bbox.csv"
CLASSES = "openimages/class-descriptions-boxable.csv"
HEADER = (
    "ImageID,Source,LabelName,Confidence,XMin,XMax,YMin,YMax,"
    "IsOccluded,IsTruncated,IsGroupOf,IsDepiction,IsInside"
)
OTHERS = [s for s in FULL_SOURCES if s != "openimages"]
DETECTION = get_task("openimages_detection")


# --------------------------------------------------------------------------- helpers


def recipe(tmp: Path, *, test_expand: bool = False, limit: int | None = LIMIT) -> Path:
    """full.yaml with only the openimages source (every record drawn: p 1)."""
    text = (
        f"extends: {json.dumps(str(FULL))}\nname: oi_hostile\n"
        f"remove_splits: [validation{'' if test_expand else ', test'}]\n"
        f"remove_sources: [{', '.join(OTHERS)}]\n"
        "splits:\n  train:\n    round_total_to: 1\n    tasks:\n"
        "      - {source: openimages, task: openimages_detection, p: 1.0}\n"
    )
    if test_expand:
        text += (
            "  test:\n    replace: true\n    draw: expand\n    round_total_to: 1\n    tasks:\n"
            "      - {source: openimages, task: openimages_detection, p: 1.0, style: 0}\n"
        )
    if limit is not None:
        text += f"limits: {{max_record_bytes: {limit}}}\n"
    path = tmp / "oi.yaml"
    path.write_text(text)
    return path


def tree(demo_sources: Path, tmp: Path) -> Path:
    """A copy of the demo tree's openimages folder (the only one these recipes read)."""
    root = tmp / "sources"
    shutil.copytree(demo_sources / "openimages", root / "openimages")
    return root


def build(recipe_path: Path, sources: Path, out: Path) -> subprocess.CompletedProcess[str]:
    """The real CLI (no traceback, exit 0 or 2, then one ``error:`` line), RSS < 1 GB."""
    run = cli_build(recipe_path, sources, out, workers=None, timeout=300)
    assert run.max_rss_mib < MAX_RSS_MIB, f"a build peaked at {run.max_rss_mib:.0f} MiB"
    return run.proc


def outputs(out: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The manifest and rejects of a finished build, its openimages counts checked."""
    manifest = json.loads((out / "manifest.json").read_text())
    rejects = [json.loads(x) for x in (out / "rejects.jsonl").read_text().splitlines()]
    acc = manifest["sources"]["openimages"]
    assert acc["used"] + acc["not_drawn"] + acc["excluded"] + acc["rejected"] == acc["read"]
    reasons = Counter(r["reason"] for r in rejects if r["source"] == "openimages")
    assert acc["rejected_by_reason"] == dict(reasons)
    assert sum(i["read"] for i in manifest["inputs"]) == acc["read"]
    return manifest, rejects


def reasons_at(rejects: list[dict[str, Any]], file: str) -> dict[int, str]:
    return {r["line"]: r["reason"] for r in rejects if r["file"] == file}


def lines_of(path: Path) -> int:
    return path.read_bytes().count(b"\n")


def first_row(path: Path) -> list[str]:
    return path.read_text().splitlines()[1].split(",")


def box_rows(key: str, label: str, n: int, seed: int = 0) -> str:
    rng = random.Random(seed)
    rows = []
    for _ in range(n):
        x, y = rng.uniform(0, 0.8), rng.uniform(0, 0.8)
        coords = f"{x:.6f},{x + 0.1:.6f},{y:.6f},{y + 0.1:.6f}"
        rows.append(f"{key},xclick,{label},1,{coords},0,0,0,0,0\n")
    return "".join(rows)


def samples_of(out: Path, record_id: str) -> list[dict[str, Any]]:
    found = []
    for path in sorted(out.glob("*.tar")):
        with tarfile.open(path) as tar:
            for m in tar:
                if m.name.endswith(".json"):
                    sample = json.loads(tar.extractfile(m).read())  # type: ignore[union-attr]
                    if sample["record_id"] == record_id:
                        found.append(sample)
    return found


@pytest.fixture(scope="module")
def clean(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The manifest of a build of the unedited tree."""
    tmp = tmp_path_factory.mktemp("oi-clean")
    out = tmp / "out"
    assert build(recipe(tmp), tree(demo_sources, tmp), out).returncode == 0
    return outputs(out)[0]


# --------------------------------------------------------------------------- item 2


@pytest.mark.slow
def test_twenty_thousand_boxes_of_one_category_render_in_linear_cost(
    demo_sources: Path, tmp_path: Path
) -> None:
    root = tree(demo_sources, tmp_path)
    key, _, label = first_row(root / TRAIN)[:3]
    with open(root / TRAIN, "a") as fh:
        fh.write(box_rows(key, label, 20_000))  # 1.6 MB of CSV; the old expand: 8 GB
    out = tmp_path / "out"  # limits.max_record_bytes: the default, 16 MiB
    assert build(recipe(tmp_path, limit=None), root, out).returncode == 0
    _, rejects = outputs(out)
    assert reasons_at(rejects, TRAIN) == {}
    (sample,) = samples_of(out, key)
    if sample["style"] != "absent":
        count = sum(r.split(",")[:3] == [key, "xclick", label] for r in (root / TRAIN).open())
        assert f"there are {count} " in sample["tgt_text"] or "there are only" in sample["tgt_text"]


@pytest.mark.slow
def test_an_image_whose_rows_exceed_the_record_limit_is_one_reject(
    demo_sources: Path, tmp_path: Path, clean: dict[str, Any]
) -> None:
    """50,000 rows of one image: about 10x limits.max_record_bytes; one reject at the
    image's first line, every other image read as in the clean build."""
    root = tree(demo_sources, tmp_path)
    key, _, label = first_row(root / TRAIN)[:3]
    with open(root / TRAIN, "a") as fh:
        fh.write(box_rows(key, label, 50_000))
    out = tmp_path / "out"
    assert build(recipe(tmp_path), root, out).returncode == 0
    manifest, rejects = outputs(out)
    assert reasons_at(rejects, TRAIN) == {2: "record_too_large"}
    (reject,) = [r for r in rejects if r["file"] == TRAIN]
    assert "limits.max_record_bytes" in reject["detail"] and reject["record_id"] == key
    acc, before = manifest["sources"]["openimages"], clean["sources"]["openimages"]
    assert acc["read"] == before["read"]  # the image is still one record read
    assert acc["used"] == before["used"] - 1


@pytest.mark.slow
def test_expand_refuses_a_record_it_cannot_enumerate_in_bounded_cost(
    demo_sources: Path, tmp_path: Path
) -> None:
    root = tree(demo_sources, tmp_path)
    key, _, label = first_row(root / TEST)[:3]
    with open(root / TEST, "a") as fh:
        fh.write(box_rows(key, label, 1_500))  # any_k: 1.1M integers of choices
    out = tmp_path / "out"
    assert build(recipe(tmp_path, test_expand=True), root, out).returncode == 0
    manifest, rejects = outputs(out)
    assert reasons_at(rejects, TEST) == {2: "record_too_large"}
    assert manifest["splits"]["test"]["samples"] > 0  # the other test images expanded


def _record(objects: list[tuple[str, tuple[float, float, float, float]]]) -> Detection:
    image = ImageRef(
        global_id="openimages.0123456789abcdef",
        width=1000,
        height=800,
        path="openimages/train/0123456789abcdef.jpg",
        sha256="0" * 64,
        format="JPEG",
        mode="RGB",
    )
    return Detection(
        source="openimages",
        split="train",
        record_id="0123456789abcdef",
        image=image,
        objects=[ObjectAnn(id=str(i), category=c, box=b) for i, (c, b) in enumerate(objects)],
        provenance=Provenance(file=TRAIN, line=2),
    )


def _random_record(rng: random.Random) -> Detection:
    objects = []
    for _ in range(rng.randint(1, 9)):
        x, y = rng.uniform(0, 800), rng.uniform(0, 600)
        objects.append((rng.choice(["Cup", "Dog", "Bottle/jar"]), (x, y, x + 100, y + 100)))
    return _record(objects)


def test_closed_form_renderability_and_probability_equal_the_expansion() -> None:
    """The counts-based answers are the base class's (computed from ``expand``) exactly."""
    rng = random.Random(7)
    for _ in range(200):
        record = _random_record(rng)
        for fixed in (None, 0, 1, 4):
            assert DETECTION.unrenderable_styles(record, fixed) == TaskRenderer.unrenderable_styles(
                DETECTION, record, fixed
            )
            draws = [
                *DETECTION.expand(record, fixed),
                Draw(0, choice=(0, 1, 1)),
                Draw(1, choice=(0, 99)),
                Draw(2, choice=(5,)),
                Draw(4, choice=(0,)),
                Draw(2, turn=1, choice=(0,)),
            ]
            for d in draws:
                want = TaskRenderer.probability(DETECTION, record, d, fixed)
                assert DETECTION.probability(record, d, fixed) == want


def test_a_huge_category_costs_linear_time_outside_expand() -> None:
    record = _record([("Cup", (10.0, 10.0, 20.0, 20.0))] * 20_000)
    assert DETECTION.unrenderable_styles(record) == []
    assert DETECTION.probability(record, Draw(2, choice=(0,))) == pytest.approx(3 / 10)
    draw = DETECTION.draw(record, random.Random(0), style=3)
    assert draw.choice == (0,)
    with pytest.raises(RenderError) as err:
        DETECTION.expand(record)
    assert err.value.code == "record_too_large" and str(MAX_EXPANDED_INTS) in str(err.value)


# --------------------------------------------------------------------------- item 4


@pytest.mark.slow
def test_a_zero_filled_tail_and_a_binary_line_are_rejects_at_their_lines(
    demo_sources: Path, tmp_path: Path, clean: dict[str, Any]
) -> None:
    """A 64 MiB NUL tail (about 200x the limit: never held) after a row holding a NUL:
    each a reject at its line, the rest of the file read as in the clean build."""
    root = tree(demo_sources, tmp_path)
    csv_path = root / TRAIN
    key, _, label = first_row(csv_path)[:3]
    binary_line = lines_of(csv_path) + 1
    with open(csv_path, "ab") as fh:
        fh.write(f"{key},xclick,{label},1,0.1\0\0,0.2,0.1,0.2,0,0,0,0,0\n".encode())
    tail_line = binary_line + 1
    os.truncate(csv_path, csv_path.stat().st_size + (64 << 20))  # sparse: no disk used
    out = tmp_path / "out"
    assert build(recipe(tmp_path), root, out).returncode == 0
    manifest, rejects = outputs(out)
    assert reasons_at(rejects, TRAIN) == {binary_line: "binary_data", tail_line: "record_too_large"}
    for r in rejects:
        assert "\\u0000" not in json.dumps(r["detail"]) and "xclick" not in r["detail"]
    binary = next(r for r in rejects if r["line"] == binary_line)
    assert binary["record_id"] == key  # the line names its image (it still excludes it)
    acc, before = manifest["sources"]["openimages"], clean["sources"]["openimages"]
    assert acc["read"] == before["read"] + 2 and acc["used"] == before["used"]


def test_line_blocks_never_hold_a_line_over_the_limit(tmp_path: Path) -> None:
    path = tmp_path / "x.csv"
    path.write_bytes(b"a\n" + b"b" * 5000 + b"\nc\0\nd")
    blocks = list(iter_line_blocks(path, max_line_bytes=100, block_bytes=64))
    assert all(isinstance(b, LineBlock) for b in blocks)
    assert all(len(b.data) <= 64 + 100 + 2 for b in blocks if isinstance(b, LineBlock))
    bad = [(x.line, x.reason) for b in blocks if isinstance(b, LineBlock) for x in b.bad]
    assert bad == [(2, "record_too_large"), (3, "binary_data")]
    data = b"".join(b.data for b in blocks if isinstance(b, LineBlock))
    assert data == b"a\n\n\nd"  # refused lines are empty lines: numbering kept
    missing = list(iter_line_blocks(tmp_path / "none.csv"))
    assert isinstance(missing[0], BadItem) and missing[0].reason == "file_unreadable"


# --------------------------------------------------------------------------- BOM, class list


@pytest.mark.slow
def test_a_utf8_bom_on_the_box_csvs_and_the_class_list_is_accepted(
    demo_sources: Path, tmp_path: Path, clean: dict[str, Any]
) -> None:
    root = tree(demo_sources, tmp_path)
    for name in (TRAIN, TEST, CLASSES, "openimages/validation-annotations-bbox.csv"):
        (root / name).write_bytes(b"\xef\xbb\xbf" + (root / name).read_bytes())
    out = tmp_path / "out"
    proc = build(recipe(tmp_path), root, out)
    assert proc.returncode == 0, proc.stderr
    manifest, rejects = outputs(out)
    assert rejects == []
    assert manifest["sources"]["openimages"] == clean["sources"]["openimages"]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        # the demo's list is the official one: Apple is row 14 of 601, Tortoise row 1
        (lambda b: b.replace(b"Apple", b"Ap\0ple"), "row 14 holds NUL bytes"),
        (lambda b: b + b.splitlines(keepends=True)[0], "row 602 repeats '/m/011k07'"),
        (lambda b: b.replace(b",Apple", b","), "row 14 has an empty DisplayName"),
        (lambda b: b.replace(b",Apple", b",Apple,x"), "row 14 has 3 fields"),
        (lambda b: b + b"\0" * 100, "row 602 holds NUL bytes"),
        # display names missing: the label ids twice (a prompt would say "or m or 014j1m")
        (lambda b: b.replace(b",Apple", b",/m/014j1m"), "row 14: its DisplayName is a label id"),
    ],
)
def test_a_bad_class_list_is_one_error_naming_the_row(
    demo_sources: Path, tmp_path: Path, edit: Any, expected: str
) -> None:
    root = tree(demo_sources, tmp_path)
    path = root / CLASSES
    path.write_bytes(edit(path.read_bytes()))
    proc = build(recipe(tmp_path), root, tmp_path / "out")
    assert proc.returncode == 2 and expected in proc.stderr, proc.stderr
    assert "\0" not in proc.stderr and "\\x00" not in proc.stderr


@pytest.mark.slow
def test_a_class_list_with_a_huge_zero_filled_tail_is_refused_unread(
    demo_sources: Path, tmp_path: Path
) -> None:
    root = tree(demo_sources, tmp_path)
    path = root / CLASSES
    os.truncate(path, path.stat().st_size + (1 << 30))  # sparse 1 GiB
    proc = build(recipe(tmp_path), root, tmp_path / "out")
    assert proc.returncode == 2 and "class list" in proc.stderr
    assert "larger than the limit" in proc.stderr
