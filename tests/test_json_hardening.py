"""Issue 12, the streamed JSON documents (LLaVA, VisDial, cc_sbu_align, COCO
``instances.json``) under attack, through the real CLI: one value (a number out of range,
a lone surrogate, a huge or broken item) is that record's reject at its row and the rest
of the document is read; an item over the size limit is refused without being built; a
document without its array stops the build; no image marker reaches a prompt; an id is
its canonical form. Each case: a small edit of a scale-1 demo tree built with a trimmed
recipe (``extends`` full, the other sources removed, ``round_total_to: 1``)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from collections import Counter
from pathlib import Path
from typing import Any

import cli_runs
import pytest
from test_hostile import check_outputs, read_samples

from tio_data.demo import write_demo_sources

pytestmark = pytest.mark.slow  # builds, runs or servers: not in scripts/test.sh --quick

REPO = Path(__file__).resolve().parents[1]
MAX_RECORD_BYTES = 300_000
GB = 1 << 30
COCO_RECIPE = """\
version: 1
name: coco-existence
seed: 5
sources:
  coco_instances: {adapter: coco_instances, path: coco/annotations, images: coco}
  cc_sbu_align: {adapter: cc_sbu_align, path: cc_sbu_align}  # a split never empty
evaluation_splits: null
existence:
  question: "is there any {category} in the picture?"
  answer_yes: "yes, there is."
  answer_no: "no, there is not."
splits:
  train:
    round_total_to: 1
    tasks:
      - {source: coco_instances, task: coco_existence, p: 1.0}
      - {source: cc_sbu_align, task: cc_sbu_align_caption, p: 1.0}
"""


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A scale-1 demo tree of this module (its tests copy the files they edit)."""
    return write_demo_sources(tmp_path_factory.mktemp("json-demo") / "demo", scale=1).root


def trimmed_recipe(tmp: Path, keep: str, *, max_record_bytes: int = MAX_RECORD_BYTES) -> Path:
    """full.yaml with one source left, every record drawn, a small record limit."""
    limits = f"limits:\n  max_record_bytes: {max_record_bytes}\n"
    return cli_runs.trimmed_recipe(tmp, keep, limits, name=f"only_{keep}")


def copy_tree(tree: Path, tmp: Path, *edited: str) -> Path:
    """A copy of ``tree`` whose files are hard links but the ``edited`` ones, copied (so
    editable); symlinks would lead outside the sources root, which the build refuses."""
    root = tmp / "sources"
    shutil.copytree(tree, root, copy_function=os.link)
    for rel in edited:
        (root / rel).unlink()
        shutil.copy2(tree / rel, root / rel)
    return root


def build(recipe: Path, sources: Path, out: Path) -> tuple[subprocess.CompletedProcess, int]:
    """The real CLI; (process, peak RSS in bytes of the biggest child so far)."""
    run = cli_runs.cli_build(recipe, sources, out, workers=None, timeout=300)
    return run.proc, int(run.max_rss_mib * 1024 * 1024)


def rejects_at(out: Path, file: str) -> list[tuple[int | None, str]]:
    rows = [json.loads(x) for x in (out / "rejects.jsonl").read_text().splitlines()]
    return [(r["row"], r["reason"]) for r in rows if r["file"] == file]


def dump_items(path: Path, items: list[Any]) -> None:
    path.write_text(json.dumps(items, indent=2), encoding="utf-8")


def replace_once(text: str, old: str, new: str) -> str:
    assert text.count(old) >= 1, old
    return text.replace(old, new, 1)


# ------------------------------------------------------------------------------------ LLaVA

LLAVA = "llava/conversation_58k.json"


def test_llava_one_bad_value_is_its_items_reject(tree: Path, tmp_path: Path) -> None:
    """1e400, 2**63, a lone surrogate (high and low), a broken item and an item 10x the
    limit: each its item's reject at its row; every other item a record (the old reader
    lost the rest of the document at the first of them). Markers in any case are removed;
    one that a removal assembles is refused; RSS stays under 1 GB."""
    root = copy_tree(tree, tmp_path, LLAVA)
    path = root / LLAVA
    items = json.loads(path.read_text())
    n = len(items)
    raw = [json.dumps(x, indent=2) for x in items]
    in_value = {  # text put at the start of the item's first "value" string
        3: "\\ud800 ",
        4: "\\udc80 ",
        6: "very " * (MAX_RECORD_BYTES * 2),  # 10x the limit
        7: "<IMAGE>\\n",
        8: "<imag<image>e> ",
    }
    for k, new in in_value.items():
        at = raw[k].index('"value": "') + len('"value": "')
        raw[k] = raw[k][:at] + new + raw[k][at:]
    raw[1] = replace_once(raw[1], '"from": "human"', '"from": "human", "x": 1e400')
    raw[2] = replace_once(raw[2], '"from": "human"', '"from": "human", "x": 9223372036854775808')
    raw[5] = replace_once(raw[5], '"from": "human"', '"from": "human" "x"')
    path.write_text("[\n" + ",\n".join(raw) + "\n]\n", encoding="utf-8")
    proc, rss = build(trimmed_recipe(tmp_path, "llava_conversation_58k"), root, tmp_path / "o")
    assert proc.returncode == 0, proc.stderr
    assert rejects_at(tmp_path / "o", LLAVA) == [
        (1, "number_out_of_range"),
        (2, "number_out_of_range"),
        (3, "text_invalid"),
        (4, "text_invalid"),
        (5, "json_malformed"),
        (6, "record_too_large"),
        (8, "text_has_image_marker"),
    ]
    o = check_outputs(tmp_path / "o")
    acc = o.manifest["sources"]["llava_conversation_58k"]
    assert acc["read"] == n and acc["used"] == n - 7
    texts = [s.json["src_text"] + s.json["tgt_text"] for s in read_samples(tmp_path / "o")]
    assert texts and not any("<image>" in t.lower() for t in texts)
    assert rss < GB


def test_llava_a_12_mib_value_is_read_in_linear_time(tree: Path, tmp_path: Path) -> None:
    """A legal 12 MiB value (under a 16 MiB limit) is a record; the reader splits it in
    linear time (the old one re-lexed it on every 1 KiB read: 29 s for a 3 s build)."""
    root = copy_tree(tree, tmp_path, LLAVA)
    items = json.loads((root / LLAVA).read_text())
    items[0]["conversations"][1]["value"] = "a long answer. " * (12 * (1 << 20) // 15)
    dump_items(root / LLAVA, items)
    recipe = trimmed_recipe(tmp_path, "llava_conversation_58k", max_record_bytes=16 << 20)
    proc, rss = build(recipe, root, tmp_path / "o")
    assert proc.returncode == 0, proc.stderr
    assert rejects_at(tmp_path / "o", LLAVA) == []
    acc = check_outputs(tmp_path / "o").manifest["sources"]["llava_conversation_58k"]
    assert acc["read"] == acc["used"] == len(items)
    assert rss < GB


# ---------------------------------------------------------------------------------- VisDial

VISDIAL = "visdial/visdial_1.0_train.json"


def test_visdial_one_value_loses_one_dialog_not_the_file(tree: Path, tmp_path: Path) -> None:
    """``"extra": 1e20`` is a number like any other (the old reader lost every dialog of
    the file to it); 1e400 in a dialog is that dialog's reject; a lone surrogate in one
    question rejects the dialogs that ask it (text_invalid), not the file, and is never
    read as "?"."""
    root = copy_tree(tree, tmp_path, VISDIAL)
    doc = json.loads((root / VISDIAL).read_text())
    dialogs, questions = doc["data"]["dialogs"], doc["data"]["questions"]
    used_q = dialogs[2]["dialog"][0]["question"]
    askers = [
        k for k, d in enumerate(dialogs) if any(r["question"] == used_q for r in d["dialog"])
    ]
    dialogs[0]["extra"] = "@1E20@"
    dialogs[1]["extra"] = "@1E400@"
    questions[used_q] = "@SURROGATE@" + questions[used_q]
    text = json.dumps(doc).replace('"@1E20@"', "1e20").replace('"@1E400@"', "1e400")
    text = text.replace("@SURROGATE@", "\\ud800 ")
    (root / VISDIAL).write_text(text)
    proc, rss = build(trimmed_recipe(tmp_path, "visdial"), root, tmp_path / "o")
    assert proc.returncode == 0, proc.stderr
    assert rss < GB
    got = rejects_at(tmp_path / "o", VISDIAL)
    want = {k: "text_invalid" for k in askers} | {1: "number_out_of_range"}  # one per dialog
    assert got == sorted(want.items())
    acc = check_outputs(tmp_path / "o").manifest["sources"]["visdial"]
    assert acc["used"] >= len(dialogs) - 1 - len(askers) > 0
    texts = [s.json["src_text"] for s in read_samples(tmp_path / "o")]
    assert not any("?" + questions[used_q][len("@SURROGATE@") :] in t for t in texts)


# ---------------------------------------------------------------------------- cc_sbu_align

CC = "cc_sbu_align/filter_cap.json"


@pytest.mark.parametrize(
    ("annotations", "message"),
    [
        ({"0": {"image_id": "1", "caption": "A cup."}}, "annotations is an object, not an array"),
        ("none", "annotations is a string, not an array"),
        (None, "the document has no array at annotations"),
    ],
)
def test_cc_sbu_align_annotations_not_an_array_stops_the_build(
    tree: Path, tmp_path: Path, annotations: Any, message: str
) -> None:
    root = copy_tree(tree, tmp_path, CC)
    doc = {"annotations": annotations} if annotations is not None else {"other": []}
    (root / CC).write_text(json.dumps(doc))
    proc, _ = build(trimmed_recipe(tmp_path, "cc_sbu_align"), root, tmp_path / "o")
    assert proc.returncode == 2
    assert f"{CC}: {message}" in proc.stderr
    assert not (tmp_path / "o" / "manifest.json").exists()


def test_cc_sbu_align_an_id_is_its_canonical_form(tree: Path, tmp_path: Path) -> None:
    root = copy_tree(tree, tmp_path, CC)
    doc = json.loads((root / CC).read_text())
    entries = doc["annotations"]
    first = entries[0]["image_id"]
    for k, spelled in enumerate(["5\n", "05", " 5", "+5", "5 "], start=1):
        entries.insert(k, {"image_id": spelled, "caption": "A cup on a table."})
    entries[0]["image_id"] = first
    (root / CC).write_text(json.dumps(doc, indent=2))
    proc, _ = build(trimmed_recipe(tmp_path, "cc_sbu_align"), root, tmp_path / "o")
    assert proc.returncode == 0, proc.stderr
    assert rejects_at(tmp_path / "o", CC) == [(k, "image_id_malformed") for k in range(1, 6)]


# ------------------------------------------------------------------------- COCO instances

INSTANCES = "coco/annotations/instances_train2014.json"


def coco_build(root: Path, tmp: Path) -> tuple[subprocess.CompletedProcess, int]:
    recipe = tmp / "coco.yaml"
    recipe.write_text(COCO_RECIPE + f"limits:\n  max_record_bytes: {MAX_RECORD_BYTES}\n")
    return build(recipe, root, tmp / "o")


def test_coco_width_1e400_is_that_images_reject(tree: Path, tmp_path: Path) -> None:
    """One image entry's ``width: 1e400`` is that entry's reject (its annotations then
    belong to no image: image_info_missing), every other image is read (the old reader
    made the whole file one reject)."""
    root = copy_tree(tree, tmp_path, INSTANCES)
    doc = json.loads((root / INSTANCES).read_text())
    image = doc["images"][1]
    image["width"] = "@W@"
    (root / INSTANCES).write_text(json.dumps(doc).replace('"@W@"', "1e400"))
    proc, rss = coco_build(root, tmp_path)
    assert proc.returncode == 0, proc.stderr
    got = Counter(rejects_at(tmp_path / "o", INSTANCES))
    assert got[(1, "number_out_of_range")] == 1
    own = [k for k, a in enumerate(doc["annotations"]) if a["image_id"] == image["id"]]
    assert all(got[(k, "image_info_missing")] == 1 for k in own)
    o = check_outputs(tmp_path / "o")
    assert o.manifest["sources"]["coco_instances"]["used"] > len(doc["images"]) // 2
    assert rss < GB


def test_coco_an_annotation_over_the_limit_is_refused_unbuilt(tree: Path, tmp_path: Path) -> None:
    """A 30 MB annotation (100x the limit; the issue's 300 MB one took 6.4 GB and 213 s):
    ``record_too_large`` at its row without being built, RSS far under 1 GB; the images
    are then rejected file_unreadable (their categories may be incomplete), as
    documented."""
    root = copy_tree(tree, tmp_path, INSTANCES)
    doc = json.loads((root / INSTANCES).read_text())
    doc["annotations"][3]["segmentation"] = "@SEG@"
    head, tail = json.dumps(doc).split('"@SEG@"')
    with (root / INSTANCES).open("w") as fh:
        fh.write(head + "[[")
        fh.write("12.5, 30.25, " * 2_300_000)
        fh.write("1.0]]" + tail)
    proc, rss = coco_build(root, tmp_path)
    assert proc.returncode in (0, 2)
    got = rejects_at(tmp_path / "o", INSTANCES)
    assert (3, "record_too_large") in got
    assert {reason for _, reason in got} == {"record_too_large", "file_unreadable"}
    assert rss < GB
