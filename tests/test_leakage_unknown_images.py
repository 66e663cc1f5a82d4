"""A rejected evaluation record still keeps its image out of training, through the CLI.

The issue's case: a RefCOCO ``testA`` ref whose ``image_id`` is a float (``900000589.0``)
was rejected without an image, and a LLaVA training record on that photo reached the
train shard. Now every adapter that reads evaluation splits reads a rejected record's
image leniently (the id as a whole float, else its annotation, else its file name); a
record whose image still cannot be known stops the build (the default,
``unknown_evaluation_images: error``, or ``--strict-leakage``) with one ``error:`` line
naming its file and record, or, with ``--allow-unknown-evaluation-images`` (recipe:
``warn``), is a warning on stderr and listed in the manifest.

Builds use trimmed recipes (``extends`` full, only the sources a case needs,
``round_total_to: 1``) on a copy of the scale-1 demo tree.
"""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path
from typing import Any

import pytest
from cli_runs import cli_build, trimmed_recipe
from test_hostile import check_outputs

from tio_data.adapters.refcoco import load_refs
from tio_data.demo.hostile import GuessWhatFile

pytestmark = pytest.mark.slow  # builds, runs or servers: not in scripts/test.sh --quick

REFS = "refcoco/refcoco/refs(unc).p"


def copy_demo(demo_sources: Path, tmp: Path) -> Path:
    src = tmp / "src"
    shutil.copytree(demo_sources, src, symlinks=True)
    return src


def write_refs(src: Path, refs: list[Any]) -> None:
    (src / REFS).write_bytes(pickle.dumps(refs, protocol=2))


def add_llava_record(src: Path, image_number: int) -> str:
    """A LLaVA training conversation on COCO image ``image_number``; returns its id."""
    llava = src / "llava" / "conversation_58k.json"
    items = json.loads(llava.read_text())
    record_id = f"{image_number:012d}"
    items.append(
        {
            "id": record_id,
            "image": f"{image_number:012d}.jpg",
            "conversations": [
                {"from": "human", "value": "<image>\nwhat is in the picture?"},
                {"from": "gpt", "value": "a few coloured shapes."},
            ],
        }
    )
    llava.write_text(json.dumps(items, indent=1))
    return record_id


def rejects_of(out: Path, file: str) -> list[dict[str, Any]]:
    lines = (out / "rejects.jsonl").read_text(encoding="utf-8").splitlines()
    return [r for r in map(json.loads, lines) if r["file"] == file]


def first_ref(refs: list[dict[str, Any]], split: str) -> tuple[int, dict[str, Any]]:
    return next((i, r) for i, r in enumerate(refs) if r["split"] == split)


def assert_llava_record_excluded(out: Path, image_number: int, record_id: str) -> None:
    """The planted LLaVA record is excluded by id, and no training sample shows the image
    (besides what :func:`check_outputs` checks for every build)."""
    o = check_outputs(out)
    image = f"coco.{image_number}"
    assert image in o.evaluation["image_ids"]
    assert not [s for s in o.train() if s.json["image"]["global_id"] == image]
    assert not o.of("llava_conversation_58k", record_id)
    assert o.manifest["exclusion"]["by_source"]["llava_conversation_58k"]["records_by_id"] == 1
    assert o.manifest["exclusion"]["rejected_evaluation_records_without_image"] == 0


# --------------------------------------------------------------------------- the case


def test_refcoco_testa_ref_with_a_float_image_id_keeps_its_photo_out_of_llava_train(
    demo_sources: Path, tmp_path: Path
) -> None:
    src = copy_demo(demo_sources, tmp_path)
    refs = load_refs(src / REFS)
    row, ref = first_ref(refs, "testA")
    number = ref["image_id"]
    ref["image_id"] = float(number)  # 900000589.0 in the issue
    write_refs(src, refs)
    record_id = add_llava_record(src, number)

    recipe = trimmed_recipe(tmp_path, {"refcoco", "llava_conversation_58k"})
    run = cli_build(recipe, src, tmp_path / "out")
    assert run.proc.returncode == 0, run.proc.stderr[-2000:]
    (reject,) = [r for r in rejects_of(tmp_path / "out", REFS) if r["row"] == row]
    assert (reject["reason"], reject["split"]) == ("record_invalid", "testA")
    assert reject["image_id"] == f"coco.{number}" and reject["image_sha256"]
    assert_llava_record_excluded(tmp_path / "out", number, record_id)


@pytest.mark.parametrize("how", ["ann_id", "file_name"])
def test_refcoco_ref_without_an_image_id_is_known_by_its_annotation_or_file_name(
    demo_sources: Path, tmp_path: Path, how: str
) -> None:
    src = copy_demo(demo_sources, tmp_path)
    refs = load_refs(src / REFS)
    row, ref = first_ref(refs, "testB")
    number = ref["image_id"]
    ref["image_id"] = "not a number"
    if how == "file_name":  # no annotation to ask either: the file name alone tells it
        ref["ann_id"] = None
    write_refs(src, refs)
    record_id = add_llava_record(src, number)
    run = cli_build(
        trimmed_recipe(tmp_path, {"refcoco", "llava_conversation_58k"}), src, tmp_path / "out"
    )
    assert run.proc.returncode == 0, run.proc.stderr[-2000:]
    (reject,) = [r for r in rejects_of(tmp_path / "out", REFS) if r["row"] == row]
    assert reject["image_id"] == f"coco.{number}"
    assert_llava_record_excluded(tmp_path / "out", number, record_id)


# --------------------------------------------------------------------------- unknowable


@pytest.fixture(scope="module")
def unknowable(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """A testA ref that says nothing about its image (no id, annotation or file name):
    the tree, and the line that names it."""
    tmp = tmp_path_factory.mktemp("unknowable")
    src = copy_demo(demo_sources, tmp)
    refs = load_refs(src / REFS)
    row, ref = first_ref(refs, "testA")
    ref.update(image_id=None, ann_id=None, file_name=None)
    write_refs(src, refs)
    return src, f"{REFS} row {row} (record {ref['ref_id']}), split testA: record_invalid"


def test_unknowable_evaluation_image_stops_the_build_by_default(
    unknowable: tuple[Path, str], tmp_path: Path
) -> None:
    src, named = unknowable
    for flags in ((), ("--strict-leakage",)):
        out = tmp_path / f"out{len(flags)}"
        run = cli_build(trimmed_recipe(tmp_path, {"refcoco"}), src, out, *flags)
        assert run.proc.returncode == 2
        (line,) = run.error_lines
        assert line.startswith(f"error: {named}: a rejected evaluation record"), line
        assert "--allow-unknown-evaluation-images" in line
        assert not (out / "manifest.json").exists()


def test_unknowable_evaluation_image_is_a_warning_when_allowed(
    unknowable: tuple[Path, str], tmp_path: Path
) -> None:
    src, named = unknowable
    recipe = trimmed_recipe(tmp_path, {"refcoco"})
    run = cli_build(recipe, src, tmp_path / "out", "--allow-unknown-evaluation-images")
    assert run.proc.returncode == 0, run.proc.stderr[-2000:]
    warning = [line for line in run.proc.stderr.splitlines() if line.startswith("warning:")]
    assert len(warning) == 1 and "1 rejected evaluation record(s)" in warning[0]
    assert f"  {named}" in run.proc.stderr.splitlines()
    exclusion = check_outputs(tmp_path / "out").manifest["exclusion"]
    assert exclusion["rejected_evaluation_records_without_image"] == 1
    assert exclusion["unknown_evaluation_images"] == [named]


def test_recipe_key_downgrades_and_the_flag_overrides_it(
    unknowable: tuple[Path, str], tmp_path: Path
) -> None:
    src, named = unknowable
    recipe = trimmed_recipe(tmp_path, {"refcoco"}, "unknown_evaluation_images: warn\n")
    run = cli_build(recipe, src, tmp_path / "warn")
    assert run.proc.returncode == 0, run.proc.stderr[-2000:]
    manifest = json.loads((tmp_path / "warn" / "manifest.json").read_text())
    assert manifest["exclusion"]["unknown_evaluation_images"] == [named]
    assert manifest["recipe"]["resolved"]["unknown_evaluation_images"] == "warn"
    run = cli_build(recipe, src, tmp_path / "strict", "--strict-leakage")
    assert run.proc.returncode == 2 and named in run.error_lines[0]


def test_an_unreadable_refs_file_hides_evaluation_refs_and_stops_the_build(
    demo_sources: Path, tmp_path: Path
) -> None:
    """A refs pickle holds every split's refs: one that cannot be loaded hides the images
    of its val/test refs, so its reject's split is unknown and the strict default stops
    (``warn`` goes on, and the manifest counts it)."""
    src = copy_demo(demo_sources, tmp_path)
    data = (src / REFS).read_bytes()
    (src / REFS).write_bytes(data[: len(data) // 2])  # cut in half: unreadable
    recipe = trimmed_recipe(tmp_path, {"refcoco", "llava_conversation_58k"})
    run = cli_build(recipe, src, tmp_path / "strict")
    assert run.proc.returncode == 2
    (line,) = run.error_lines
    assert f"{REFS} row 0, split unknown (the file holds every split): file_unreadable" in line
    run = cli_build(recipe, src, tmp_path / "warn", "--allow-unknown-evaluation-images")
    assert run.proc.returncode == 0, run.proc.stderr[-2000:]
    (reject,) = rejects_of(tmp_path / "warn", REFS)
    assert (reject["reason"], reject["split"]) == ("file_unreadable", None)
    exclusion = check_outputs(tmp_path / "warn").manifest["exclusion"]
    assert exclusion["rejected_evaluation_records_without_image"] == 1


# --------------------------------------------------------------------------- other adapters


def test_guesswhat_valid_game_with_a_float_image_id_keeps_its_photo_out_of_train(
    demo_sources: Path, tmp_path: Path
) -> None:
    src = copy_demo(demo_sources, tmp_path)
    with GuessWhatFile(src, "valid") as valid:
        games = valid.games()
        game = dict(games[0])
        variant = "picture" if "picture" in game else "image"
        image = dict(game[variant])
        number = int(game["picture_id"] if variant == "picture" else image["id"])
        if variant == "picture":
            game["picture_id"] = float(number)
        else:
            image["id"] = float(number)
        game[variant] = image
        game["id"] = 987654321
        line = valid.append(game)
    record_id = add_llava_record(src, number)
    recipe = trimmed_recipe(tmp_path, {"guesswhat", "llava_conversation_58k"})
    run = cli_build(recipe, src, tmp_path / "out")
    assert run.proc.returncode == 0, run.proc.stderr[-2000:]
    (reject,) = [r for r in rejects_of(tmp_path / "out", valid.rel) if r["line"] == line]
    assert reject["image_id"] == f"coco.{number}"
    assert_llava_record_excluded(tmp_path / "out", number, record_id)


def test_visdial_val_dialog_with_a_float_image_id_keeps_its_image(
    demo_sources: Path, tmp_path: Path
) -> None:
    src = copy_demo(demo_sources, tmp_path)
    path = src / "visdial" / "visdial_1.0_val.json"
    doc = json.loads(path.read_text())
    dialog = doc["data"]["dialogs"][0]
    number = dialog["image_id"]
    dialog["image_id"] = float(number)
    path.write_text(json.dumps(doc))
    run = cli_build(trimmed_recipe(tmp_path, {"visdial"}), src, tmp_path / "out")
    assert run.proc.returncode == 0, run.proc.stderr[-2000:]
    (reject,) = [r for r in rejects_of(tmp_path / "out", "visdial/visdial_1.0_val.json")]
    assert reject["row"] == 0 and reject["image_id"] == f"visdial.{number}"
    assert reject["image_sha256"]  # the file exists: excluded by content too
    o = check_outputs(tmp_path / "out")
    assert f"visdial.{number}" in o.evaluation["image_ids"]
    assert reject["image_sha256"] in o.evaluation["sha256"]


def test_coco_instances_val_image_with_a_float_id_keeps_its_photo_out_of_train(
    demo_sources: Path, tmp_path: Path
) -> None:
    """A val instances file (named in ``files``): an image entry whose id is a float is
    rejected, and its photo is still an evaluation image (a LLaVA record on it is
    excluded)."""
    src = copy_demo(demo_sources, tmp_path)
    ann = src / "coco" / "annotations"
    doc = json.loads((ann / "instances_train2014.json").read_text())
    entry = doc["images"][0]
    number = entry["id"]
    entry["id"] = float(number)
    (ann / "instances_val2014.json").write_text(json.dumps(doc))
    record_id = add_llava_record(src, number)
    extra = (
        "sources:\n  coco:\n    adapter: coco_instances\n    path: coco/annotations\n"
        "    options: {files: [instances_val2014.json]}\n"
    )
    recipe = trimmed_recipe(tmp_path, {"llava_conversation_58k"}, extra)
    run = cli_build(recipe, src, tmp_path / "out")
    assert run.proc.returncode == 0, run.proc.stderr[-2000:]
    rejects = rejects_of(tmp_path / "out", "coco/annotations/instances_val2014.json")
    (reject,) = [r for r in rejects if r["row"] == 0 and r["reason"] == "record_invalid"]
    assert reject["image_id"] == f"coco.{number}"
    assert_llava_record_excluded(tmp_path / "out", number, record_id)


def test_an_output_folder_whose_name_is_a_glob_pattern_builds_and_is_checked(
    demo_sources: Path, tmp_path: Path
) -> None:
    """The leakage check and the finalize read the shards' parquet by their exact paths:
    an --out named ``out 2**30 [x]`` was a polars glob pattern (a traceback)."""
    out = tmp_path / "out 2**30 [x]"
    run = cli_build(trimmed_recipe(tmp_path, {"refcoco"}), demo_sources, out)
    assert run.proc.returncode == 0, run.proc.stderr[-2000:]
    assert check_outputs(out).manifest["samples"] > 0
