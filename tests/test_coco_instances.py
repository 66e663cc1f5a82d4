"""COCO instances: the ``coco_existence`` question (golden strings written from
tio-prompts.md §4 "Existence question" and the recipe's default wording), the
``coco_instances`` adapter on the demo tree and on hand-made documents, the demo generator,
and an end-to-end build reading the train file only."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from tio_data.adapters import get_adapter, tasks_of
from tio_data.adapters.base import ReadContext, SourceNotFoundError
from tio_data.config.recipe import SourceSpec
from tio_data.core.schema import Detection, ImageRef, ObjectAnn, Provenance, Reject
from tio_data.demo.coco_instances import (
    COCO_INSTANCES_IMAGES,
    ID_START,
    INSTANCES_REL,
    write_coco_instances,
)
from tio_data.demo.scene import CATEGORIES
from tio_data.demo.writers import _Run
from tio_data.errors import TioDataError
from tio_data.pipeline import run_build
from tio_data.prompts import Draw, RenderOptions, get_task
from tio_data.tools.validate import validate_build

EXISTENCE = get_task("coco_existence")
SRC = ' \n#instruction: {}\n#context: ""'

# --------------------------------------------------------------------------- the task

# A person and two cups on a 640 x 480 image (pixel xyxy); categories sorted: cup, person.
RECORD = Detection(
    source="coco",
    split="train",
    record_id="42",
    image=ImageRef(
        global_id="coco.42",
        width=640,
        height=480,
        path="coco/train2014/COCO_train2014_000000000042.jpg",
        sha256="0" * 64,
        format="JPEG",
        mode="RGB",
    ),
    objects=[
        ObjectAnn(id="1", category="person", box=(10, 20, 110, 300)),
        ObjectAnn(id="2", category="cup", box=(300, 200, 340, 260)),
        ObjectAnn(id="3", category="cup", box=(400, 200, 440, 260)),
    ],
    provenance=Provenance(file="coco/annotations/instances_train2014.json", row=0),
)
VOCAB = {"coco": ("cup", "dog", "person", "teddy bear")}  # absent: dog, teddy bear


def test_task_contract() -> None:
    assert tasks_of("coco_instances") == ("coco_existence",) and EXISTENCE.kind == "detection"
    assert [s.name for s in EXISTENCE.styles] == ["present", "absent"]


def test_default_wording_present_and_absent() -> None:
    options = RenderOptions(vocabularies=VOCAB)
    r = EXISTENCE.render(RECORD, Draw(0, choice=(1,)), options)
    assert (r.src_text, r.tgt_text) == (SRC.format("is there a person?"), " yes.")
    r = EXISTENCE.render(RECORD, Draw(0, choice=(0,)), options)
    assert (r.src_text, r.tgt_text) == (SRC.format("is there a cup?"), " yes.")
    r = EXISTENCE.render(RECORD, Draw(1, choice=(0,)), options)
    assert (r.src_text, r.tgt_text) == (SRC.format("is there a dog?"), " no.")
    r = EXISTENCE.render(RECORD, Draw(1, choice=(2**31,)), options)  # second half: teddy bear
    assert (r.src_text, r.tgt_text, r.style.name) == (
        SRC.format("is there a teddy bear?"),
        " no.",
        "absent",
    )
    assert EXISTENCE.target_box(RECORD) is None


def test_recipe_wording() -> None:
    options = RenderOptions(
        vocabularies=VOCAB,
        extra={
            "existence": {
                "question": "Can you see a {category}?",
                "yes": "Yes, I can see a {category}.",
                "no": "No, there is no {category}.",
            }
        },
    )
    r = EXISTENCE.render(RECORD, Draw(0, choice=(1,)), options)
    assert (r.src_text, r.tgt_text) == (
        SRC.format("can you see a person?"),
        " yes, i can see a person.",
    )
    r = EXISTENCE.render(RECORD, Draw(1, choice=(0,)), options)
    assert (r.src_text, r.tgt_text) == (SRC.format("can you see a dog?"), " no, there is no dog.")


def test_expand_gives_one_positive_and_one_negative_per_category() -> None:
    draws = EXISTENCE.expand(RECORD)
    options = RenderOptions(vocabularies=VOCAB)
    texts = [EXISTENCE.render(RECORD, d, options) for d in draws]
    assert [(t.src_text, t.tgt_text) for t in texts[:2]] == [
        (SRC.format("is there a cup?"), " yes."),
        (SRC.format("is there a person?"), " yes."),
    ]
    assert sorted(t.src_text for t in texts[2:]) == [
        SRC.format("is there a dog?"),
        SRC.format("is there a teddy bear?"),
    ]


# --------------------------------------------------------------------------- adapter helpers


def make_adapter(root: Path, path: str = "coco/annotations", **options: object):
    spec = SourceSpec(adapter="coco_instances", path=path, images="coco", options=options)
    return get_adapter("coco_instances")("coco_instances", spec, root)


def read_all(adapter, root: Path) -> tuple[list[Detection], list[Reject], Counter[str]]:
    ctx = ReadContext(sources_root=root, images_dir=root / ".embedded")
    items = [i for f in adapter.discover() for i in adapter.read(f, ctx)]
    records = [i for i in items if isinstance(i, Detection)]
    rejects = [i for i in items if isinstance(i, Reject)]
    assert len(records) + len(rejects) == len(items)
    return records, rejects, ctx.counters


def write_demo(root: Path, bad_records: bool) -> tuple[dict[str, int], list[dict[str, Any]]]:
    rejects: list[dict[str, Any]] = []
    return write_coco_instances(_Run(root=root, seed=0), 1, bad_records, rejects), rejects


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, list]:
    root = tmp_path_factory.mktemp("coco-instances")
    counts, rejects = write_demo(root, bad_records=True)
    return root, counts, rejects


def document(root: Path) -> dict[str, Any]:
    with (root / INSTANCES_REL).open(encoding="utf-8") as fh:  # a demo file: small
        return json.load(fh)


# --------------------------------------------------------------------------- demo + adapter


def test_demo_layout(demo: tuple[Path, dict, list]) -> None:
    root, counts, _ = demo
    assert counts == {"coco_instances/train": COCO_INSTANCES_IMAGES}
    doc = document(root)
    assert list(doc) == ["info", "images", "licenses", "annotations", "categories"]
    assert all(i["id"] >= ID_START for i in doc["images"])
    good = {i["id"] for i in doc["images"][:COCO_INSTANCES_IMAGES]}
    order = [a["image_id"] for a in doc["annotations"] if a["image_id"] in good]
    assert order != sorted(order)  # not grouped by image
    assert any(a["iscrowd"] == 1 for a in doc["annotations"])
    files = {p.name for p in (root / "coco" / "train2014").iterdir()}
    named = {i["file_name"] for i in doc["images"]}
    assert len(files - named) == 1  # the dangling file
    assert {p.name for p in (root / "coco").iterdir()} == {"annotations", "train2014"}


def test_demo_is_deterministic_and_planting_keeps_good_records(
    tmp_path: Path, demo: tuple[Path, dict, list]
) -> None:
    bad_root = demo[0]
    write_demo(tmp_path / "a", bad_records=False)
    write_demo(tmp_path / "b", bad_records=False)
    a, b = document(tmp_path / "a"), document(tmp_path / "b")
    assert a == b
    bad = document(bad_root)
    assert bad["images"][:COCO_INSTANCES_IMAGES] == a["images"]
    assert bad["annotations"][: len(a["annotations"])] == a["annotations"]
    for p in (tmp_path / "a" / "coco" / "train2014").iterdir():
        assert (bad_root / "coco" / "train2014" / p.name).read_bytes() == p.read_bytes()
    records, rejects, _ = read_all(make_adapter(tmp_path / "a"), tmp_path / "a")
    assert (len(records), rejects) == (COCO_INSTANCES_IMAGES, [])


def test_adapter_reads_every_entry_with_the_planted_rejects(demo: tuple[Path, dict, list]) -> None:
    root, counts, expected = demo
    records, rejects, counters = read_all(make_adapter(root), root)
    doc = document(root)
    orphans = [
        a for a in doc["annotations"] if a["image_id"] not in {i["id"] for i in doc["images"]}
    ]
    assert len(records) + len(rejects) == len(doc["images"]) + len(orphans)  # every item
    assert len(records) == counts["coco_instances/train"]
    got = [
        {"source": r.source, "file": r.file, "line": r.line, "row": r.row, "reason": r.reason}
        for r in rejects
    ]
    assert sorted(got, key=json.dumps) == sorted(expected, key=json.dumps)
    assert {e["reason"] for e in expected} == {
        "image_info_missing",
        "image_missing",
        "label_unknown",
        "box_outside_image",
        "objects_empty",
    }
    assert all(r.image_id and r.image_id.startswith("coco.") for r in rejects)
    # every annotation of a good image is a box of its record, crowd boxes included
    by_image = Counter(a["image_id"] for a in doc["annotations"])
    crowd = sum(
        a["iscrowd"]
        for a in doc["annotations"]
        if a["image_id"] in {int(r.record_id) for r in records}
    )
    assert counters["boxes/iscrowd"] >= crowd > 0
    names = {c.coco_id: c.name for c in CATEGORIES}
    anns = {a["id"]: a for a in doc["annotations"]}
    for r in records:
        assert r.image.global_id == f"coco.{r.record_id}"
        assert r.image.path == f"coco/train2014/COCO_train2014_{int(r.record_id):012d}.jpg"
        assert len(r.objects) == by_image[int(r.record_id)]
        for o in r.objects:
            x, y, w, h = anns[int(o.id)]["bbox"]
            assert o.box == pytest.approx((x, y, x + w, y + h))  # pixel xyxy
            assert o.category == names[anns[int(o.id)]["category_id"]]
    assert make_adapter(root).vocabulary() == tuple(sorted(c.name for c in CATEGORIES))


def write_instances(root: Path, name: str, doc: dict[str, Any]) -> None:
    (root / "ann").mkdir(parents=True, exist_ok=True)
    (root / "ann" / name).write_text(json.dumps(doc), encoding="utf-8")
    (root / "coco").mkdir(exist_ok=True)


def test_files_option_and_discover_errors(tmp_path: Path) -> None:
    empty = {"images": [], "annotations": [], "categories": []}
    write_instances(tmp_path, "instances_val2014.json", empty)
    with pytest.raises(SourceNotFoundError, match=r"instances_train2014\.json"):
        make_adapter(tmp_path, "ann").discover()  # a val file alone is not read by default
    (f,) = make_adapter(tmp_path, "ann", files=["instances_val2014.json"]).discover()
    assert (f.split, f.layout) == ("validation", "coco2014")
    write_instances(tmp_path, "instances_train2014.json", empty)
    (f,) = make_adapter(tmp_path, "ann").discover()
    assert f.split == "train"
    write_instances(tmp_path, "instances_train2017.json", empty)
    with pytest.raises(SourceNotFoundError, match="mixes layouts"):
        make_adapter(tmp_path, "ann").discover()
    with pytest.raises(SourceNotFoundError, match="not found"):
        make_adapter(tmp_path, "ann", files=["instances_val2017.json"]).discover()
    with pytest.raises(TioDataError, match="not an instances file"):
        make_adapter(tmp_path, "ann", files=["captions_train2014.json"]).discover()


def test_damaged_document_rejects_every_image(
    tmp_path: Path, demo: tuple[Path, dict, list]
) -> None:
    text = (demo[0] / INSTANCES_REL).read_text(encoding="utf-8")
    (tmp_path / "ann").mkdir()
    (tmp_path / "ann" / "instances_train2014.json").write_text(
        text[: text.index('"annotations"') + 200], encoding="utf-8"
    )
    (tmp_path / "coco").symlink_to(demo[0] / "coco")
    records, rejects, _ = read_all(make_adapter(tmp_path, "ann"), tmp_path)
    assert records == []
    # the cut document's own reject, and every image entry: its categories may be incomplete
    n_images = len(document(demo[0])["images"])
    assert Counter(r.reason for r in rejects) == {"file_unreadable": n_images + 1}


# --------------------------------------------------------------------------- end to end

RECIPE = """\
version: 1
name: coco-existence
seed: 5
sources:
  coco_instances: {adapter: coco_instances, path: coco/annotations, images: coco}
evaluation_splits: null
existence:
  question: "is there any {category} in the picture?"
  answer_yes: "yes, there is."
  answer_no: "no, there is not."
splits:
  train:
    tasks:
      - {source: coco_instances, task: coco_existence, p: 1.0}
"""


@pytest.mark.slow
def test_end_to_end_build_reads_train_only(tmp_path: Path, demo: tuple[Path, dict, list]) -> None:
    import shutil
    import tarfile

    shared, counts, expected = demo
    root = tmp_path / "tree"  # a copy: the module's demo tree stays as written
    shutil.copytree(shared, root)
    # a val file in the folder is not read by default: no evaluation split, no exclusion
    (root / "coco" / "annotations" / "instances_val2014.json").write_text(
        json.dumps({"images": [], "annotations": [], "categories": []})
    )
    recipe = tmp_path / "coco.yaml"
    recipe.write_text(RECIPE, encoding="utf-8")
    out = tmp_path / "out"
    run_build(recipe, root, out, progress=False)
    report = validate_build(out)
    assert report.ok, report.problems
    m = json.loads((out / "manifest.json").read_text())
    acc = m["sources"]["coco_instances"]
    assert acc["read"] == counts["coco_instances/train"] + len(expected)
    assert acc["rejected_by_reason"] == dict(Counter(e["reason"] for e in expected))
    assert acc["used"] == counts["coco_instances/train"]
    assert [i["split"] for i in m["inputs"]] == ["train"]
    assert m["splits"]["train"]["samples"] == counts["coco_instances/train"]
    names = {c.name for c in CATEGORIES}
    seen = Counter()
    for shard in sorted(out.glob("train-*.tar")):
        with tarfile.open(shard) as tar:
            for member in tar.getmembers():
                if member.name.endswith(".json"):
                    fh = tar.extractfile(member)
                    assert fh is not None
                    s = json.loads(fh.read())
                    question = s["src_text"].split("#instruction: ")[1].split("\n")[0]
                    assert question.startswith("is there any ") and question.endswith(
                        " in the picture?"
                    )
                    category = question.removeprefix("is there any ").removesuffix(
                        " in the picture?"
                    )
                    assert category in names
                    seen[s["tgt_text"]] += 1
    assert set(seen) <= {" yes, there is.", " no, there is not."}
    assert sum(seen.values()) == counts["coco_instances/train"]
