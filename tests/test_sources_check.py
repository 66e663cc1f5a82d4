"""``tio-data sources check``: the demo tree is a tree a build can run on; a tree with a
file missing, one cut short, a zip not extracted and a folder misplaced is not, and each
is named with its fix; --json follows its schema; the lock detects a changed file."""

from __future__ import annotations

import json
import os
import shutil
import zipfile
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tio_data.cli import app
from tio_data.config.recipe import load_recipe, resolve_recipe_path
from tio_data.sources import lock as lockfile
from tio_data.sources.catalog import load_catalog
from tio_data.sources.check import check_sources
from tio_data.sources.check_report import CheckReport
from tio_data.sources.file_format import format_problem

FULL = load_recipe(resolve_recipe_path("full"))


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True)
    return dst


def _problems(report: CheckReport) -> list[tuple[str, str | None, str, str | None]]:
    every = [*report.findings, *(f for s in report.sources for f in s.findings)]
    return [(f.level, f.path, f.problem, f.fix) for f in every]


def test_the_demo_tree_checks_ok(demo_sources: Path) -> None:
    report = check_sources(FULL, demo_sources, load_catalog())
    errors = [p for p in _problems(report) if p[0] == "error"]
    assert report.ok and not errors, errors
    assert report.demo_tree  # sizes are not compared with the published files'
    by_name = {s.source: s for s in report.sources}
    assert set(by_name) == set(FULL.sources)
    visdial = by_name["visdial"]
    assert visdial.layouts == ["json"] and visdial.splits == ["test", "train", "validation"]
    assert visdial.images_sampled > 0 and visdial.images_found == visdial.images_sampled
    assert by_name["refcoco"].catalog_source == "refcoco"
    assert by_name["llava_detail_23k"].catalog_source == "llava_detail_23k"


def _broken_tree(demo_sources: Path, tmp_path: Path) -> Path:
    """One file missing, one cut short, one zip not extracted, one folder too deep, and
    VisDial's val images unzipped at the source folder (read there: not an error)."""
    root = _copy(demo_sources, tmp_path / "broken")
    (root / "guesswhat" / "guesswhat.test.jsonl.gz").unlink()
    val = root / "visdial" / "visdial_1.0_val.json"
    val.write_bytes(val.read_bytes()[:-300])
    coco = root / "coco"
    with zipfile.ZipFile(coco / "val2014.zip", "w") as z:
        for p in sorted((coco / "val2014").iterdir()):
            z.write(p, f"val2014/{p.name}")
    shutil.rmtree(coco / "val2014")
    inner = coco / "train2017" / "train2017"
    inner.mkdir()
    for p in sorted((coco / "train2017").glob("*.jpg")):
        p.rename(inner / p.name)
    (root / "visdial" / "images" / "VisualDialog_val2018").rename(
        root / "visdial" / "VisualDialog_val2018"
    )
    return root


def test_a_broken_tree_names_each_problem_with_its_fix(demo_sources: Path, tmp_path: Path) -> None:
    root = _broken_tree(demo_sources, tmp_path)
    report = check_sources(FULL, root, load_catalog())
    assert not report.ok
    problems = _problems(report)
    text = "\n".join(
        f"{lvl} {path}: {problem} | fix: {fix}" for lvl, path, problem, fix in problems
    )

    def one(path: str, words: str, level: str = "error") -> tuple:
        found = [p for p in problems if p[1] == path and words in p[2] and p[0] == level]
        assert found, f"no {level} at {path} with {words!r} in:\n{text}"
        return found[0]

    # the missing file: the split the recipe needs is missing, with the URL to get it from
    missing = one("guesswhat", "has no test files")
    assert "guesswhat.test.jsonl.gz: download https://florian-strub.com/" in missing[3]
    one("guesswhat/guesswhat.test.jsonl.gz", "missing", level="warning")
    # the file cut short, seen from its tail
    cut = one("visdial/visdial_1.0_val.json", "cut short")
    assert "download it again" in cut[3]
    # the zip not extracted, and where to unzip it
    zipped = one("coco/val2014.zip", "val2014.zip is not extracted")
    assert zipped[3] == "unzip it in coco/: cd coco && unzip val2014.zip"
    # the folder one level too deep, and the move that fixes it
    deep = one("coco/train2017/train2017/", "images one level too deep")
    assert deep[3].startswith("mv coco/train2017/train2017/* coco/train2017/")
    # what the missing images of the records are explained by
    llava = next(s for s in report.sources if s.source == "llava_instruct_150k")
    assert llava.images_found < llava.images_sampled
    # VisDial's val images where unzipping puts them: used, said, not an error
    moved = one("visdial/VisualDialog_val2018/", "it is used as it is", level="info")
    assert "expected under visdial/images/" in moved[2]
    assert (
        next(s for s in report.sources if s.source == "visdial").image_folders[
            "visdial/images/VisualDialog_val2018"
        ]
        == "visdial/VisualDialog_val2018"
    )


def test_the_cli_exit_codes_and_json(demo_sources: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    ok = runner.invoke(
        app, ["sources", "check", "--recipe", "full", "--sources", str(demo_sources)]
    )
    assert ok.exit_code == 0, ok.output
    assert "a build can run" in ok.output
    root = _broken_tree(demo_sources, tmp_path)
    bad = runner.invoke(
        app, ["sources", "check", "--recipe", "full", "--sources", str(root), "--json"]
    )
    assert bad.exit_code == 1, bad.output
    report = CheckReport.model_validate_json(bad.output)  # the schema's model
    assert not report.ok and report.errors >= 4
    shape = json.loads(bad.output)
    assert {"recipe", "sources_root", "sources", "findings", "errors", "warnings", "ok"} <= set(
        shape
    )
    assert {"source", "layouts", "files", "images_found", "findings", "ok"} <= set(
        shape["sources"][0]
    )
    helped = runner.invoke(app, ["sources", "check", "--help"])
    assert "Example: tio-data sources check" in helped.output


def test_a_published_size_that_differs_is_a_warning_and_strict_makes_it_an_error(
    demo_sources: Path, tmp_path: Path
) -> None:
    root = _copy(demo_sources, tmp_path / "not-demo")
    (root / "DEMO.md").unlink()  # compare with the catalog as for a real tree
    recipe = load_recipe(resolve_recipe_path("full"))
    report = check_sources(recipe, root, load_catalog())
    sized = [p for p in _problems(report) if p[1] == "openimages/class-descriptions-boxable.csv"]
    assert sized and sized[0][0] == "warning", sized
    assert "the published file has 12,011" in sized[0][2]
    assert report.ok
    strict = check_sources(recipe, root, load_catalog(), strict=True)
    assert not strict.ok


def test_the_lock_detects_a_changed_file(demo_sources: Path, tmp_path: Path) -> None:
    root = _copy(demo_sources, tmp_path / "locked")
    rel = "llava/detail_23k.json"
    lock = lockfile.SourcesLock().record(lockfile.entry_for(root, rel, "local"))
    lockfile.save(root, lock)
    assert lockfile.load(root) == lock
    assert lockfile.changed(root, lock.files[0]) is None
    report = check_sources(FULL, root, load_catalog())
    assert report.lock and not [p for p in _problems(report) if "sources.lock.json" in p[2]]
    path = root / rel
    data = bytearray(path.read_bytes())
    data[10] = ord("X") if data[10] != ord("X") else ord("Y")  # same size, other bytes
    path.write_bytes(bytes(data))
    os.utime(path, ns=(0, 10**9))
    changed = lockfile.changed(root, lock.files[0])
    assert changed is not None and changed.startswith("sha256 ")
    report = check_sources(FULL, root, load_catalog())
    flagged = [p for p in _problems(report) if p[1] == rel and "sources.lock.json" in p[2]]
    assert flagged and flagged[0][0] == "warning", _problems(report)
    assert not check_sources(FULL, root, load_catalog(), strict=True).ok


def test_deep_hashes_and_reads_every_record(demo_sources: Path) -> None:
    report = check_sources(FULL, demo_sources, load_catalog(), deep=True)
    assert report.ok
    guesswhat = next(s for s in report.sources if s.source == "guesswhat")
    assert all(f.sha256 for f in guesswhat.files)
    assert guesswhat.records_sampled == 168  # every game of the three files


def test_refs_of_another_split_by(demo_sources: Path, tmp_path: Path) -> None:
    root = _copy(demo_sources, tmp_path / "refs")
    (root / "refcoco" / "refcocog" / "refs(umd).p").unlink()
    text = (
        resolve_recipe_path("full")
        .read_text()
        .replace(
            "    path: refcoco/refcocog\n",
            "    path: refcoco/refcocog\n    options: {split_by: umd}\n",
        )
    )
    recipe_path = tmp_path / "umd.yaml"
    recipe_path.write_text(text.replace("extends:", "# extends:"))
    report = check_sources(load_recipe(recipe_path), root, load_catalog())
    found = [p for p in _problems(report) if "refs(google).p present, recipe asks for umd" in p[2]]
    assert found and "split_by: google" in found[0][3]


@pytest.mark.parametrize(
    ("name", "data", "problem"),
    [
        ("a.json", b'{"a": [1, 2', "does not end"),
        ("a.parquet", b"PAR1....", "PAR1"),
        ("refs(unc).p", b"\x80\x04K\x01", "pickle"),
        ("a.zip", b"PK\x03\x04....", "end-of-archive"),
        ("a.csv", b"a,b\n1,2", "line end"),
        ("a.jsonl.gz", b"\x1f\x8b\x08\x00\x00\x00\x00\x00\x00\x03+I-.", "gzip"),
        ("empty.json", b"", "empty"),
    ],
)
def test_format_problems_from_the_bytes(
    tmp_path: Path, name: str, data: bytes, problem: str
) -> None:
    path = tmp_path / name
    path.write_bytes(data)
    found = format_problem(path, deep=False)
    assert found is not None and problem in found


def test_write_lock_records_the_checked_files_and_a_later_check_sees_a_change(
    demo_sources: Path, tmp_path: Path
) -> None:
    root = _copy(demo_sources, tmp_path / "record")
    runner = CliRunner()
    args = ["sources", "check", "--recipe", "ivg", "--sources", str(root)]
    first = runner.invoke(app, [*args, "--write-lock"])
    assert first.exit_code == 0, first.output
    lock = lockfile.load(root)
    paths = [e.path for e in lock.files]
    assert "guesswhat/guesswhat.train.jsonl.gz" in paths
    assert all(e.origin == "local" and len(e.sha256) == 64 for e in lock.files)
    again = runner.invoke(app, [*args, "--write-lock"])
    assert again.exit_code == 0 and lockfile.load(root) == lock  # unchanged: kept as it was
    path = root / "guesswhat" / "guesswhat.valid.jsonl.gz"
    path.write_bytes(path.read_bytes() + b"\0")
    changed = runner.invoke(app, [*args, "--strict"])
    assert changed.exit_code == 1
    assert "changed since sources.lock.json" in changed.output


def test_a_v7_class_list_beside_v6_box_files_is_said(demo_sources: Path, tmp_path: Path) -> None:
    text = resolve_recipe_path("full").read_text()
    recipe_path = tmp_path / "v7.yaml"
    recipe_path.write_text(
        text.replace(
            "    adapter: openimages\n    path: openimages\n",
            "    adapter: openimages\n    path: variants/openimages-v7\n    images: openimages\n",
        )
    )
    report = check_sources(load_recipe(recipe_path), demo_sources, load_catalog())
    found = [p for p in _problems(report) if p[2].startswith("class list is V7, file names V6")]
    assert found and found[0][0] == "warning" and report.ok


def test_a_user_catalog_changes_what_check_compares(demo_sources: Path, tmp_path: Path) -> None:
    root = _copy(demo_sources, tmp_path / "own-release")
    (root / "DEMO.md").unlink()
    size = (root / "openimages" / "class-descriptions-boxable.csv").stat().st_size
    user = tmp_path / "ours.yaml"
    user.write_text(
        "entries:\n  - id: openimages/class-descriptions-boxable.csv\n"
        f"    bytes: {size}\n    sha256: null\n    seen_at: [our release]\n"
    )
    runner = CliRunner()
    args = ["sources", "check", "--recipe", "full", "--sources", str(root), "--json"]
    published = CheckReport.model_validate_json(runner.invoke(app, args).output)
    merged = runner.invoke(app, [*args, "--catalog", str(user)])
    ours = CheckReport.model_validate_json(merged.output)
    path = "openimages/class-descriptions-boxable.csv"
    assert [p for p in _problems(published) if p[1] == path]
    assert not [p for p in _problems(ours) if p[1] == path]


def test_big_side_files_are_not_read_for_the_sample(
    demo_sources: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import tio_data.sources.check as check

    monkeypatch.setattr(check, "SAMPLE_MAX_BYTES", 1000)  # the demo's instances.json is more
    report = check_sources(FULL, demo_sources, load_catalog())
    by_name = {s.source: s for s in report.sources}
    refcoco = by_name["refcoco"]
    assert refcoco.records_sampled == 0
    assert any(f.problem.startswith("records not sampled") for f in refcoco.findings)
    assert by_name["llava_detail_23k"].records_sampled > 0  # the smallest file, no side file
    assert report.ok
