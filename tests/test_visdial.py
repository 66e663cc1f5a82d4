"""VisDial v1.0: the adapter (real sample, demo tree, hand-made edge cases), the three
tasks (golden strings written from spec §2-§4 and TiO's prompt code), the demo generator,
and an end-to-end build.

The real sample (``../shared/real-samples/visdial``) is read in place through a symlink in
``tmp_path``; its images do not exist, so placeholder images are generated there under the
names the adapter expects, from the sample's own image ids.
"""

from __future__ import annotations

import io
import json
import random
import tarfile
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from PIL import Image

from tio_data.adapters import get_adapter, tasks_of
from tio_data.adapters.base import Adapter, ReadContext, SourceNotFoundError
from tio_data.config.recipe import LimitsSpec, SourceSpec
from tio_data.core.schema import DialogRound, ImageRef, Provenance, Reject, VisualDialog
from tio_data.demo.visdial import (
    TRUNCATED_DIR,
    VISDIAL_DIALOGS,
    VISDIAL_TRAIN_ID_BASE,
    write_visdial,
)
from tio_data.demo.writers import _Run
from tio_data.errors import InputDriftError, TioDataError
from tio_data.pipeline import run_build
from tio_data.prompts import Draw, RenderError, RenderOptions, get_task
from tio_data.tools.validate import validate_build

REAL = Path(__file__).resolve().parents[2] / "shared" / "real-samples" / "visdial"
OPTS = RenderOptions()

# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------


def record(rounds: list[tuple[str, str | None]], caption: str = "a dog on a sofa") -> VisualDialog:
    return VisualDialog(
        source="visdial",
        split="train",
        record_id="1",
        image=ImageRef(
            global_id="coco.1", width=64, height=48, sha256="0" * 64, format="JPEG", mode="RGB"
        ),
        provenance=Provenance(file="visdial/visdial_1.0_train.json", row=0),
        caption=caption,
        rounds=[DialogRound(question=q, answer=a) for q, a in rounds],
    )


def render(task: str, rec: VisualDialog, style: int, turn: int) -> tuple[str, str]:
    r = get_task(task).render(rec, Draw(style, turn), OPTS)
    assert (r.style.index, r.turn) == (style, turn)
    return r.src_text, r.tgt_text


def make_adapter(root: Path, path: str = "visdial", **options: Any) -> Adapter:
    spec = SourceSpec(adapter="visdial", path=path, images="coco", options=options)
    return get_adapter("visdial")("visdial", spec, root)


def read_all(
    adapter: Adapter, root: Path, **ctx_kw: Any
) -> tuple[dict[str, list[VisualDialog | Reject]], ReadContext]:
    ctx = ReadContext(sources_root=root, images_dir=root / ".images", **ctx_kw)
    return {f.rel: list(adapter.read(f, ctx)) for f in adapter.discover()}, ctx


def write_image(path: Path, size: tuple[int, int] = (16, 12), fmt: str = "JPEG") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    Image.new("RGB", size, (90, 140, 200)).save(buf, format=fmt)
    path.write_bytes(buf.getvalue())


def own_image(root: Path, split: str, image_id: int) -> Path:
    folder = {"val": "VisualDialog_val2018", "test": "VisualDialog_test2018"}[split]
    return root / "visdial" / "images" / folder / f"{folder}_{image_id:012d}.jpg"


def coco_image(root: Path, image_id: int, folder: str = "train2014") -> Path:
    return root / "coco" / folder / f"COCO_{folder}_{image_id:012d}.jpg"


def write_doc(root: Path, split: str, document: dict[str, Any]) -> Path:
    """A hand-made VisDial file (and the image folders discover asks for)."""
    (root / "coco").mkdir(parents=True, exist_ok=True)
    (root / "visdial" / "images").mkdir(parents=True, exist_ok=True)
    path = root / "visdial" / f"visdial_1.0_{split}.json"
    path.write_text(json.dumps(document), encoding="utf-8")
    return path


def small_doc(split: str, dialogs: list[dict[str, Any]], **data: Any) -> dict[str, Any]:
    lists = {
        "questions": ["is it a dog", "what color is it ", "what’s that"],
        "answers": ["yes", "brown", "no", "a cat"],
    }
    name = {"train": "train", "val": "val2018", "test": "test2018"}[split]
    return {"version": "1.0", "split": name, "data": {**lists, **data, "dialogs": dialogs}}


def qa(q: int, a: int, gt: int = 0, options: list[int] | None = None) -> dict[str, Any]:
    opts = options if options is not None else [a, *[i for i in range(4) if i != a]]
    return {"answer": a, "gt_index": gt, "question": q, "answer_options": opts}


def records_of(items: list[VisualDialog | Reject]) -> list[VisualDialog]:
    return [i for i in items if isinstance(i, VisualDialog)]


def rejects_of(items: list[VisualDialog | Reject]) -> list[Reject]:
    return [i for i in items if isinstance(i, Reject)]


def reject_positions(items: list[VisualDialog | Reject]) -> list[tuple[int | None, str]]:
    return [(r.row, r.reason) for r in rejects_of(items)]


def reject_key(r: Reject) -> dict[str, Any]:
    """A reject in the form of the demo's expected rejects."""
    return {"source": r.source, "file": r.file, "line": r.line, "row": r.row, "reason": r.reason}


# ---------------------------------------------------------------------------------------------
# Tasks: golden strings (spec §2-§4)
# ---------------------------------------------------------------------------------------------

TWO_ROUNDS = record([("is it a dog", "yes"), ("what color", "brown")])


def test_tasks_are_registered_for_visdial() -> None:
    assert sorted(tasks_of("visdial")) == ["visdial_answer", "visdial_caption", "visdial_question"]
    for name in tasks_of("visdial"):
        assert get_task(name).kind == "visual_dialog"


def test_visdial_answer_golden() -> None:
    assert render("visdial_answer", TWO_ROUNDS, 0, 0) == (
        ' \n#instruction: answer the question.\n#context: "human: is it a dog?"',
        " yes.",
    )
    assert render("visdial_answer", TWO_ROUNDS, 0, 1) == (
        ' \n#instruction: answer the question.\n#context: "human: is it a dog? agent: yes. '
        'human: what color?"',
        " brown.",
    )


def test_visdial_question_golden() -> None:
    assert render("visdial_question", TWO_ROUNDS, 0, 0) == (
        ' \n#instruction: ask a question based on the image.\n#context: ""',
        " is it a dog?",
    )
    assert render("visdial_question", TWO_ROUNDS, 0, 1) == (
        ' \n#instruction: ask a question based on the image.\n#context: "agent: is it a dog? '
        'human: yes."',
        " what color?",
    )


def test_visdial_caption_golden_both_styles() -> None:
    rec = record([("is it a dog", "yes")], caption="A Dog  on a sofa ")
    assert render("visdial_caption", rec, 0, 0) == (
        ' \n#instruction: what does the image show?\n#context: ""',
        " a dog on a sofa",
    )
    assert render("visdial_caption", rec, 1, 0) == (
        ' \n#instruction: describe the image briefly.\n#context: ""',
        " a dog on a sofa",
    )
    assert [s.name for s in get_task("visdial_caption").styles] == ["show", "describe"]
    assert [s.weight for s in get_task("visdial_caption").styles] == [1, 1]


def test_texts_are_used_as_stored_like_tio() -> None:
    """TiO appends '?'/'.' to the stored strings without stripping: a trailing space stays
    before the '?'; the double-space pass and lower-casing apply to the whole prompt."""
    rec = record([("what time of day is ", "can’t  tell"), ("IS it  Sunny", "no")])
    assert render("visdial_answer", rec, 0, 1) == (
        ' \n#instruction: answer the question.\n#context: "human: what time of day is ? '
        'agent: can’t tell. human: is it sunny?"',
        " no.",
    )
    assert render("visdial_question", rec, 0, 0)[1] == " what time of day is ?"


def test_unanswered_last_round_of_a_test_dialog() -> None:
    """Its question can be the next question; it is never an answer target."""
    rec = record([("is it a dog", "yes"), ("what color", None)])
    question, answer = get_task("visdial_question"), get_task("visdial_answer")
    assert question.expand(rec) == [Draw(0, 0), Draw(0, 1)]
    assert render("visdial_question", rec, 0, 1) == (
        ' \n#instruction: ask a question based on the image.\n#context: "agent: is it a dog? '
        'human: yes."',
        " what color?",
    )
    assert answer.expand(rec) == [Draw(0, 0)]
    with pytest.raises(RenderError):
        answer.render(rec, Draw(0, 1), OPTS)
    only = record([("what color", None)])
    assert answer.expand(only) == []
    assert [s.name for s in answer.unrenderable_styles(only)] == ["default"]
    with pytest.raises(RenderError, match="no valid turn"):
        answer.draw(only, random.Random(0))
    assert render("visdial_question", only, 0, 0)[1] == " what color?"


def test_expand_and_draw() -> None:
    rec = record([(f"question {i}", f"answer {i}") for i in range(10)])
    for name in ("visdial_question", "visdial_answer"):
        task = get_task(name)
        assert task.expand(rec) == [Draw(0, t) for t in range(10)]
        draws = [task.draw(rec, random.Random(seed)) for seed in range(200)]
        assert {d.turn for d in draws} == set(range(10))  # uniform over [0, max_turn]
        assert draws == [task.draw(rec, random.Random(seed)) for seed in range(200)]
    caption = get_task("visdial_caption")
    assert caption.expand(rec) == [Draw(0, 0), Draw(1, 0)]
    assert caption.expand(rec, style=1) == [Draw(1, 0)]
    styles = Counter(caption.draw(rec, random.Random(seed)).style for seed in range(400))
    assert set(styles) == {0, 1} and min(styles.values()) > 150
    assert caption.draw(rec, random.Random(0), style=1) == Draw(1, 0)


# ---------------------------------------------------------------------------------------------
# Adapter: the real sample
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def real_tree(tmp_path: Path) -> Path:
    sample = REAL / "visdial_1.0_val.json"
    if not sample.exists():
        pytest.skip(f"real sample not found: {sample} (shared samples absent)")
    folder = tmp_path / "visdial"
    folder.mkdir()
    for name in (
        "visdial_1.0_val.json",
        "visdial_1.0_val_crowdsourced.json",
        "visdial_1.0_val_dense_annotations_crowdsourced.json",
    ):
        if (REAL / name).exists():
            (folder / name).symlink_to(REAL / name)
    (tmp_path / "coco").mkdir()
    with sample.open(encoding="utf-8") as fh:  # 3 MB: the test may hold it
        dialogs = json.load(fh)["data"]["dialogs"]
    for d in dialogs:
        write_image(own_image(tmp_path, "val", d["image_id"]))
    return tmp_path


def test_real_sample_reads_every_dialog(real_tree: Path) -> None:
    adapter = make_adapter(real_tree)
    files = adapter.discover()
    # Only the dialog file is an input: the crowdsourced and dense annotation files are not.
    assert [(f.rel, f.split) for f in files] == [("visdial/visdial_1.0_val.json", "validation")]
    out, ctx = read_all(adapter, real_tree)
    items = out["visdial/visdial_1.0_val.json"]
    assert len(items) == 50 and not rejects_of(items)
    first = items[0]
    assert isinstance(first, VisualDialog)
    assert (first.record_id, first.image.global_id) == ("185565", "visdial.185565")
    assert first.image.path == (
        "visdial/images/VisualDialog_val2018/VisualDialog_val2018_000000185565.jpg"
    )
    assert first.caption == "a bedroom is filled with lots of posters and a busy computer desk"
    assert first.rounds[:2] == [
        DialogRound(question="is the photo in color", answer="yes"),
        DialogRound(question="is it a professional photo", answer="no"),
    ]
    assert [i.provenance.row for i in items] == list(range(50))
    assert ctx.counters["visdial/split_missing"] == 0  # its split is "val2018", at the end


def test_real_sample_matches_an_independent_reading(real_tree: Path) -> None:
    """Every round resolves to the strings its indices name, byte for byte (trailing spaces
    and non-ASCII included)."""
    with (REAL / "visdial_1.0_val.json").open(encoding="utf-8") as fh:
        data = json.load(fh)["data"]
    out, _ = read_all(make_adapter(real_tree), real_tree)
    items = out["visdial/visdial_1.0_val.json"]
    for d, rec in zip(data["dialogs"], items, strict=True):
        assert isinstance(rec, VisualDialog)
        assert rec.caption == d["caption"]
        expected = [
            (data["questions"][r["question"]], data["answers"][r["answer"]]) for r in d["dialog"]
        ]
        assert [(r.question, r.answer) for r in rec.rounds] == expected
    assert any(q != q.strip() for q in data["questions"])  # the sample has trailing spaces


# ---------------------------------------------------------------------------------------------
# Adapter: hand-made files
# ---------------------------------------------------------------------------------------------


def test_dialogs_before_lists_and_lists_before_dialogs_read_alike(tmp_path: Path) -> None:
    dialogs = [{"image_id": 7, "dialog": [qa(0, 0), qa(1, 1)], "caption": "a dog"}]
    doc = small_doc("val", dialogs)
    write_image(own_image(tmp_path, "val", 7))
    path = write_doc(tmp_path, "val", doc)
    first, _ = read_all(make_adapter(tmp_path), tmp_path)
    reordered = {"data": {"dialogs": dialogs, **doc["data"]}, "split": "val2018"}
    path.write_text(json.dumps(reordered), encoding="utf-8")
    second, _ = read_all(make_adapter(tmp_path), tmp_path)
    assert first == second
    (rec,) = first["visdial/visdial_1.0_val.json"]
    assert isinstance(rec, VisualDialog)
    assert [(r.question, r.answer) for r in rec.rounds] == [
        ("is it a dog", "yes"),
        ("what color is it ", "brown"),
    ]


def test_train_images_are_found_in_either_coco_folder(tmp_path: Path) -> None:
    dialogs = [{"image_id": i, "dialog": [qa(0, 0)], "caption": "a dog"} for i in (11, 12, 13)]
    write_doc(tmp_path, "train", small_doc("train", dialogs))
    write_image(coco_image(tmp_path, 11, "train2014"))
    write_image(coco_image(tmp_path, 12, "val2014"), fmt="PNG")  # PNG data under .jpg
    out, _ = read_all(make_adapter(tmp_path), tmp_path)
    items = out["visdial/visdial_1.0_train.json"]
    found, (missing,) = records_of(items), rejects_of(items)
    assert [r.image.path for r in found] == [
        "coco/train2014/COCO_train2014_000000000011.jpg",
        "coco/val2014/COCO_val2014_000000000012.jpg",
    ]
    assert [r.image.global_id for r in found] == ["coco.11", "coco.12"]
    assert found[1].image.format == "PNG"
    assert (missing.row, missing.reason, missing.image_id) == (2, "image_missing", "coco.13")
    assert "train2014/COCO_train2014_000000000013.jpg" in missing.detail


def test_test_dialogs_keep_the_unanswered_last_round(tmp_path: Path) -> None:
    last = {"question": 2, "answer_options": [0, 1, 2, 3]}
    dialogs = [
        {"image_id": 5, "dialog": [{"answer": 0, "question": 0}, last], "caption": "a cat"},
        {"image_id": 6, "dialog": [last], "caption": "a cat"},
        {"image_id": 8, "dialog": [{"question": 0}, last], "caption": "a cat"},
    ]
    for i in (5, 6, 8):
        write_image(own_image(tmp_path, "test", i))
    write_doc(tmp_path, "test", small_doc("test", dialogs))
    out, ctx = read_all(make_adapter(tmp_path), tmp_path)
    a, b, c = out["visdial/visdial_1.0_test.json"]
    assert isinstance(a, VisualDialog) and isinstance(b, VisualDialog)
    assert [(r.question, r.answer) for r in a.rounds] == [
        ("is it a dog", "yes"),
        ("what’s that", None),
    ]
    assert a.image.global_id == "visdial.5" and a.split == "test"
    assert [(r.question, r.answer) for r in b.rounds] == [("what’s that", None)]
    assert isinstance(c, Reject) and (c.row, c.reason) == (2, "record_invalid")
    assert "round 1 has no answer" in c.detail
    assert c.image_id == "visdial.8" and c.image_sha256 is not None  # an evaluation image
    assert ctx.counters["visdial/unanswered_last_round"] == 2


def test_a_missing_answer_outside_test_is_invalid(tmp_path: Path) -> None:
    dialogs = [{"image_id": 5, "dialog": [qa(0, 0), {"question": 1}], "caption": "x"}]
    write_image(own_image(tmp_path, "val", 5))
    write_doc(tmp_path, "val", small_doc("val", dialogs))
    out, _ = read_all(make_adapter(tmp_path), tmp_path)
    assert reject_positions(out["visdial/visdial_1.0_val.json"]) == [(0, "record_invalid")]


def test_record_rejects_have_reasons_and_positions(tmp_path: Path) -> None:
    def d(i: int, rounds: list[Any], caption: object = "a dog") -> dict[str, Any]:
        return {"image_id": i, "dialog": rounds, "caption": caption}

    dialogs = [
        d(1, [qa(0, 0)]),  # good
        d(2, [qa(5, 0)]),  # question index 5: the list has 4 questions
        d(3, [qa(-1, 0)]),  # a negative index must not read from the end
        d(4, [qa(True, 0)]),  # a bool is not an index
        d(5, [qa(0, 9)]),  # answer index out of range
        d(6, [qa(0, 1, gt=2, options=[0, 1, 2, 3])]),  # options[2] is 2, not the answer 1
        d(7, [qa(0, 0, gt=7, options=[0, 1])]),  # gt_index outside the options
        d(8, []),
        d(9, [qa(0, 0)], caption="  "),
        d(10, [qa(0, 0)], caption=3),
        d(11, [qa(3, 0)]),  # question 3 is only spaces
        d(12, [qa(0, 0)], caption="see <bin_12> here"),
        "not a dialog",
        {"dialog": [qa(0, 0)], "caption": "x"},
        d(-5, [qa(0, 0)]),
    ]
    for i in range(1, 13):
        write_image(own_image(tmp_path, "val", i))
    doc = small_doc("val", dialogs)
    doc["data"]["questions"].append("   ")
    write_doc(tmp_path, "val", doc)
    out, _ = read_all(make_adapter(tmp_path), tmp_path)
    items = out["visdial/visdial_1.0_val.json"]
    assert isinstance(items[0], VisualDialog)
    assert reject_positions(items) == [
        (1, "record_invalid"),
        (2, "record_invalid"),
        (3, "record_invalid"),
        (4, "record_invalid"),
        (5, "answer_inconsistent"),
        (6, "record_invalid"),
        (7, "dialog_empty"),
        (8, "caption_empty"),
        (9, "record_invalid"),
        (10, "utterance_empty"),
        (11, "text_has_location_token"),
        (12, "record_invalid"),
        (13, "record_invalid"),
        (14, "image_id_malformed"),
    ]
    rejects = rejects_of(items)
    assert "question index 5 is out of range: the file has 4 questions" in rejects[0].detail
    assert "question index -1 is out of range" in rejects[1].detail
    assert all(r.split == "validation" for r in rejects)
    assert rejects[0].image_id == "visdial.2"


def test_a_damaged_document_uses_none_of_its_dialogs(tmp_path: Path) -> None:
    dialogs = [{"image_id": i, "dialog": [qa(0, 0)], "caption": "a dog"} for i in range(1, 5)]
    for i in range(1, 5):
        write_image(own_image(tmp_path, "val", i))
    path = write_doc(tmp_path, "val", small_doc("val", dialogs))
    text = path.read_text(encoding="utf-8")
    third = text.index('{"image_id": 3')
    path.write_text(text[: third + 20], encoding="utf-8")  # lists first, then cut in dialog 3
    out, _ = read_all(make_adapter(tmp_path), tmp_path)
    items = out["visdial/visdial_1.0_val.json"]
    assert reject_positions(items) == [
        (0, "file_unreadable"),
        (1, "file_unreadable"),
        (2, "file_unreadable"),
    ]
    first = rejects_of(items)[0]
    assert "no dialog of it is used" in first.detail
    assert first.image_id == "visdial.1" and first.image_sha256  # still an evaluation image


def test_lists_after_many_dialogs_are_read_under_a_small_record_limit(tmp_path: Path) -> None:
    """The real val file puts about 29 MB of dialogs before its lists: a list item is not
    too large because of what precedes it (the record limit applies to each dialog)."""
    dialogs = [{"image_id": i, "dialog": [qa(0, 0)] * 10, "caption": "a dog"} for i in range(1, 31)]
    for i in range(1, 31):
        write_image(own_image(tmp_path, "val", i))
    doc = small_doc("val", dialogs)
    doc["data"] = {
        "dialogs": dialogs,
        "answers": doc["data"]["answers"],
        "questions": doc["data"]["questions"],
    }
    path = write_doc(tmp_path, "val", doc)
    limits = LimitsSpec(max_record_bytes=3000)
    assert path.stat().st_size > 4 * limits.max_record_bytes
    out, _ = read_all(make_adapter(tmp_path), tmp_path, limits=limits)
    items = out["visdial/visdial_1.0_val.json"]
    assert len(items) == 30 and all(isinstance(i, VisualDialog) for i in items)


def test_document_split_must_match_the_file_name(tmp_path: Path) -> None:
    dialogs = [{"image_id": 1, "dialog": [qa(0, 0)], "caption": "a dog"}]
    write_image(coco_image(tmp_path, 1))
    doc = small_doc("train", dialogs)
    doc["split"] = "test2018"
    write_doc(tmp_path, "train", doc)
    adapter = make_adapter(tmp_path)
    with pytest.raises(InputDriftError, match="says split 'test2018'"):
        read_all(adapter, tmp_path)
    del doc["split"]
    write_doc(tmp_path, "train", doc)
    out, ctx = read_all(adapter, tmp_path)
    assert isinstance(out["visdial/visdial_1.0_train.json"][0], VisualDialog)
    assert ctx.counters["visdial/split_missing"] == 1


def test_a_document_without_dialogs_stops_the_build(tmp_path: Path) -> None:
    write_doc(tmp_path, "val", {"version": "1.0", "split": "val2018", "data": {}})
    with pytest.raises(InputDriftError, match="has no array at data"):
        read_all(make_adapter(tmp_path), tmp_path)


def test_discover_errors(tmp_path: Path) -> None:
    with pytest.raises(SourceNotFoundError, match="folder not found"):
        make_adapter(tmp_path).discover()
    (tmp_path / "visdial").mkdir()
    (tmp_path / "visdial" / "visdial_1.0_val_dense_annotations.json").write_text("[]")
    with pytest.raises(SourceNotFoundError, match="no VisDial files"):
        make_adapter(tmp_path).discover()
    (tmp_path / "visdial" / "visdial_1.0_val.json").write_text("{}")
    with pytest.raises(SourceNotFoundError, match="own val/test images"):
        make_adapter(tmp_path).discover()
    (tmp_path / "visdial" / "own").mkdir()
    assert len(make_adapter(tmp_path, own_images="own").discover()) == 1
    with pytest.raises(TioDataError, match="own_images"):
        make_adapter(tmp_path, own_images=3).discover()
    (tmp_path / "visdial" / "visdial_1.0_train.json").write_text("{}")
    with pytest.raises(SourceNotFoundError, match="image folder not found"):
        make_adapter(tmp_path, own_images="own").discover()  # no coco/ for train


# ---------------------------------------------------------------------------------------------
# Demo generator and the adapter on its tree
# ---------------------------------------------------------------------------------------------


def write_demo(root: Path, bad_records: bool) -> tuple[dict[str, int], list[dict[str, Any]]]:
    rejects: list[dict[str, Any]] = []
    counts = write_visdial(_Run(root=root, seed=0), 1, bad_records, rejects)
    return counts, rejects


@pytest.fixture(scope="module")
def bad_demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, list]:
    root = tmp_path_factory.mktemp("visdial-bad")
    counts, rejects = write_demo(root, bad_records=True)
    return root, counts, rejects


def dialogs_in(path: Path) -> list[dict[str, Any]]:
    with path.open(encoding="utf-8") as fh:  # a demo file: small
        return json.load(fh)["data"]["dialogs"]


def test_demo_files_have_the_real_layout(bad_demo: tuple[Path, dict, list]) -> None:
    root, counts, _ = bad_demo
    assert counts == {f"visdial/{s}": n for s, n in VISDIAL_DIALOGS.items()}
    val = (root / "visdial" / "visdial_1.0_val.json").read_text(encoding="utf-8")
    assert val.startswith('{"version": "1.0", "data": {"dialogs": [')  # dialogs before lists
    assert val.endswith('"split": "val2018"}')
    train = (root / "visdial" / "visdial_1.0_train.json").read_text(encoding="utf-8")
    assert train.startswith('{"version": "1.0", "split": "train", "data": {"questions": [')
    test = (root / "visdial" / "visdial_1.0_test.json").read_text(encoding="utf-8")
    assert test.startswith('{"split": "test2018"')
    assert "\\u2019" in train and "what time of day is " in train
    with (root / "visdial" / "visdial_1.0_train.json").open(encoding="utf-8") as fh:
        data = json.load(fh)["data"]
    for d in data["dialogs"][: counts["visdial/train"]]:
        assert d["image_id"] >= VISDIAL_TRAIN_ID_BASE
        assert len(d["dialog"]) == 10
        for r in d["dialog"]:
            assert len(set(r["answer_options"])) == 100
            assert r["answer_options"][r["gt_index"]] == r["answer"]
    for d in dialogs_in(root / "visdial" / "visdial_1.0_test.json")[: counts["visdial/test"]]:
        *answered, last = d["dialog"]
        assert 1 <= len(d["dialog"]) <= 10
        assert set(last) == {"question", "answer_options"}
        assert all(set(r) == {"answer", "question"} for r in answered)
    folders = {p.parent.name for p in (root / "coco").rglob("*.jpg")}
    assert folders == {"train2014", "val2014"}


def test_demo_is_deterministic_and_planting_keeps_good_records(
    tmp_path: Path, bad_demo: tuple[Path, dict, list]
) -> None:
    bad_root, _, _ = bad_demo
    good_root = tmp_path / "good"
    write_demo(good_root, bad_records=False)
    again = tmp_path / "again"
    write_demo(again, bad_records=False)

    def files(root: Path) -> dict[str, bytes]:
        return {
            p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()
        }

    assert files(good_root) == files(again)
    good, bad = files(good_root), files(bad_root)
    for rel, data in good.items():  # images identical; documents extended after good dialogs
        if rel.endswith(".jpg"):
            assert bad[rel] == data
    for split in ("train", "val", "test"):
        rel = Path("visdial") / f"visdial_1.0_{split}.json"
        n = len(dialogs_in(good_root / rel))
        assert dialogs_in(bad_root / rel)[:n] == dialogs_in(good_root / rel)
    out, _ = read_all(make_adapter(good_root), good_root)
    assert not [r for items in out.values() for r in rejects_of(items)]


def test_demo_tree_reads_with_every_planted_reject(bad_demo: tuple[Path, dict, list]) -> None:
    root, counts, expected = bad_demo
    out, _ = read_all(make_adapter(root), root)
    got = [reject_key(r) for items in out.values() for r in rejects_of(items)]
    assert sorted(got, key=json.dumps) == sorted(expected, key=json.dumps)
    assert Counter(e["reason"] for e in expected) == {
        "record_invalid": 2,
        "image_missing": 1,
        "dialog_empty": 1,
        "answer_inconsistent": 1,
    }
    for split in ("train", "val", "test"):
        rel = f"visdial/visdial_1.0_{split}.json"
        items = out[rel]
        assert len(items) == len(dialogs_in(root / rel))  # every dialog accounted for
        assert len(records_of(items)) == counts[f"visdial/{split}"]
    train = records_of(out["visdial/visdial_1.0_train.json"])
    assert {r.image.global_id.split(".")[0] for r in train} == {"coco"}
    assert any("/val2014/" in (r.image.path or "") for r in train)
    val = records_of(out["visdial/visdial_1.0_val.json"])
    assert all(r.image.global_id.startswith("visdial.") for r in val)
    assert all((r.image.path or "").startswith("visdial/images/VisualDialog_val2018/") for r in val)


def test_demo_truncated_variant(bad_demo: tuple[Path, dict, list]) -> None:
    root, _, _ = bad_demo
    expected = [
        json.loads(line)
        for line in (root / TRUNCATED_DIR / "EXPECTED_REJECTS.jsonl").read_text().splitlines()
    ]
    out, _ = read_all(make_adapter(root, path=TRUNCATED_DIR), root)
    (items,) = out.values()
    assert records_of(items) == []
    assert [reject_key(r) for r in rejects_of(items)] == expected
    assert len(expected) == VISDIAL_DIALOGS["train"] // 2 + 1


# ---------------------------------------------------------------------------------------------
# End to end
# ---------------------------------------------------------------------------------------------

RECIPE = """\
version: 1
name: visdial-demo
seed: 3
sources:
  visdial:
    adapter: visdial
    path: visdial
    images: coco
evaluation_splits: null
splits:
  train:
    tasks:
      - {source: visdial, task: visdial_question, p: 1.0}
      - {source: visdial, task: visdial_answer, p: 1.0}
      - {source: visdial, task: visdial_caption, p: 1.0}
"""


@pytest.mark.slow
def test_end_to_end_build(tmp_path: Path, bad_demo: tuple[Path, dict, list]) -> None:
    root, counts, expected = bad_demo
    recipe = tmp_path / "visdial.yaml"
    recipe.write_text(RECIPE, encoding="utf-8")
    out = tmp_path / "out"
    run_build(recipe, root, out, progress=False)
    report = validate_build(out)
    assert report.ok, report.problems
    m = json.loads((out / "manifest.json").read_text())
    rec = m["sources"]["visdial"]
    read = sum(len(dialogs_in(root / "visdial" / f"visdial_1.0_{s}.json")) for s in VISDIAL_DIALOGS)
    assert rec["read"] == read
    assert rec["read"] == rec["rejected"] + rec["excluded"] + rec["not_drawn"] + rec["used"]
    assert rec["rejected_by_reason"] == dict(Counter(e["reason"] for e in expected))
    assert rec["used"] == counts["visdial/train"]  # val/test dialogs are not drawn for train
    rejects = [json.loads(line) for line in (out / "rejects.jsonl").read_text().splitlines()]
    assert sorted((r["file"], r["row"], r["reason"]) for r in rejects) == sorted(
        (e["file"], e["row"], e["reason"]) for e in expected
    )
    assert {(c["task"], c["samples"]) for c in m["counts"]} >= {
        ("visdial_question", counts["visdial/train"]),
        ("visdial_answer", counts["visdial/train"]),
    }
    assert (
        sum(c["samples"] for c in m["counts"] if c["task"] == "visdial_caption")
        == counts["visdial/train"]
    )
    assert m["splits"]["train"]["samples"] == 3 * counts["visdial/train"]
    instructions = {
        "visdial_question": "ask a question based on the image.",
        "visdial_answer": "answer the question.",
    }
    samples = 0
    for shard in sorted(out.glob("train-*.tar")):
        with tarfile.open(shard) as tar:
            for member in tar.getmembers():
                if not member.name.endswith(".json"):
                    continue
                fh = tar.extractfile(member)
                assert fh is not None
                s = json.loads(fh.read())
                samples += 1
                assert s["target"] is None and s["image"]["global_id"].startswith("coco.")
                dialog = [u["text"] for u in s["dialog"]]
                if s["task"] == "visdial_caption":
                    assert s["src_text"].endswith('\n#context: ""')
                    continue
                assert s["src_text"].startswith(f" \n#instruction: {instructions[s['task']]}\n")
                turn = s["turn"]
                if s["task"] == "visdial_question":
                    assert s["tgt_text"] == " " + (dialog[2 * turn] + "?").strip()
                else:
                    assert s["tgt_text"] == " " + (dialog[2 * turn + 1] + ".").strip()
    assert samples == m["samples"]
