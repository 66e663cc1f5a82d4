"""The LLaVA adapter, its four tasks, its demo files, and a build with LLaVA and cc_sbu_align.

Golden strings are written by hand from tio-prompts.md §2-§4 (and TiO's ``DataPrompt.llava_*``):
``answer the question.`` human-first for llava_instruct_150k / llava_conversation_58k, the first
human turn as the instruction, agent-first, for llava_complex_reasoning_77k / llava_detail_23k.
Real records are the ones quoted in public documentation (``../shared/real-samples/llava``,
read in place).
"""

from __future__ import annotations

import io
import json
import random
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from PIL import Image

from tio_data.adapters import get_adapter
from tio_data.adapters.base import Adapter, ReadContext, SourceNotFoundError
from tio_data.config.recipe import SourceSpec
from tio_data.core.schema import Conversation, ImageRef, Provenance, Reject, Utterance
from tio_data.demo.cc_sbu_align import write_cc_sbu_align
from tio_data.demo.llava import LLAVA_RECORDS, write_llava
from tio_data.demo.writers import _Run
from tio_data.errors import TioDataError
from tio_data.prompts import Draw, RenderOptions, get_task
from tio_data.prompts.llava import SubsetMismatchError

REAL = Path(__file__).resolve().parents[2] / "shared" / "real-samples"
OPTIONS = RenderOptions()
ANSWER = " \n#instruction: answer the question.\n#context: "


# ------------------------------------------------------------------------------------ helpers


def quoted_records() -> dict[str, dict[str, Any]]:
    """The quoted LLaVA records by id and file (QUOTED.md: lines 1-3 are instruction files)."""
    path = REAL / "llava" / "quoted-records.jsonl"
    if not path.is_file():
        pytest.skip(f"real sample {path} not found (shared samples absent)")
    lines = [json.loads(line) for line in path.read_text("utf-8").splitlines()]
    return {"conversation_58k": lines[0], "detail_23k": lines[1], "complex_reasoning_77k": lines[2]}


def jpeg(path: Path, size: tuple[int, int] = (32, 24)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    Image.new("RGB", size, (120, 80, 40)).save(buf, format="JPEG")
    path.write_bytes(buf.getvalue())


def write_list(path: Path, items: list[Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(items, indent=4), "utf-8")


def adapter(
    root: Path, file: str | None, path: str = "llava", images: str | None = None
) -> Adapter:
    options = {} if file is None else {"file": file}
    spec = SourceSpec(adapter="llava", path=path, images=images, options=options)
    return get_adapter("llava")("llava_" + (file or "x"), spec, root)


def read(a: Adapter, root: Path, tmp: Path) -> tuple[list[Conversation], list[Reject], Counter]:
    ctx = ReadContext(sources_root=root, images_dir=tmp / "embedded")
    items = [i for f in a.discover() for i in a.read(f, ctx)]
    assert all(isinstance(i, Conversation | Reject) for i in items)
    return (
        [i for i in items if isinstance(i, Conversation)],
        [i for i in items if isinstance(i, Reject)],
        ctx.counters,
    )


def conversation(subset: str, *texts: str) -> Conversation:
    """A record with alternating turns, human first (as the adapter gives them)."""
    image = ImageRef(
        global_id="coco.1",
        width=4,
        height=4,
        path="x.jpg",
        sha256="0" * 64,
        format="JPEG",
        mode="L",
    )
    turns = [
        Utterance(speaker="human" if i % 2 == 0 else "agent", text=t) for i, t in enumerate(texts)
    ]
    prov = Provenance(file="f", row=0)
    return Conversation(
        source="s", split="train", record_id="1", image=image, provenance=prov, subset=subset,
        turns=turns,
    )  # fmt: skip


def render(task: str, record: Conversation, turn: int) -> tuple[str, str]:
    r = get_task(task).render(record, Draw(0, turn), OPTIONS)
    return r.src_text, r.tgt_text


# ------------------------------------------------------------------------------ golden prompts


@pytest.fixture
def quoted_tree(tmp_path: Path) -> Path:
    """The three quoted instruction records, each in its file, with an image each: the bus
    under train2017, the plaza only under its COCO 2014 name, the frisbee under val2014."""
    records = quoted_records()
    for stem, record in records.items():
        write_list(tmp_path / "llava" / f"{stem}.json", [record])
    jpeg(tmp_path / "coco" / "train2017" / "000000033471.jpg")
    jpeg(tmp_path / "coco" / "train2014" / "COCO_train2014_000000442786.jpg")
    jpeg(tmp_path / "coco" / "val2014" / "COCO_val2014_000000215677.jpg")
    return tmp_path


def test_conversation_58k_golden_every_turn(quoted_tree: Path, tmp_path: Path) -> None:
    (rec,), rejects, counters = read(
        adapter(quoted_tree, "conversation_58k"), quoted_tree, tmp_path
    )
    assert rejects == []
    assert rec.record_id == "000000033471" and rec.image.global_id == "coco.33471"
    assert rec.image.path == "coco/train2017/000000033471.jpg"
    assert rec.subset == "conversation_58k"
    assert [t.speaker for t in rec.turns] == ["human", "agent"] * 3
    assert rec.turns[0].text == "What are the colors of the bus in the image?"
    assert counters["llava/image_marker_after"] == 1
    task = get_task("llava_conversation_58k")
    assert task.expand(rec) == [Draw(0, 0), Draw(0, 1), Draw(0, 2)]
    assert render("llava_conversation_58k", rec, 0) == (
        ANSWER + '"human: what are the colors of the bus in the image?"',
        " the bus in the image is white and red.",
    )
    assert render("llava_conversation_58k", rec, 1) == (
        ANSWER + '"human: what are the colors of the bus in the image? agent: the bus in the '
        'image is white and red. human: what feature can be seen on the back of the bus?"',
        " the back of the bus features an advertisement.",
    )
    assert render("llava_conversation_58k", rec, 2) == (
        ANSWER + '"human: what are the colors of the bus in the image? agent: the bus in the '
        "image is white and red. human: what feature can be seen on the back of the bus? "
        "agent: the back of the bus features an advertisement. human: is the bus driving down "
        'the street or pulled off to the side?"',
        " the bus is driving down the street, which is crowded with people and other vehicles.",
    )


def test_detail_23k_golden_blank_lines_become_one_space(quoted_tree: Path, tmp_path: Path) -> None:
    (rec,), _, counters = read(adapter(quoted_tree, "detail_23k"), quoted_tree, tmp_path)
    assert rec.image.path == "coco/train2014/COCO_train2014_000000442786.jpg"  # the fallback
    assert counters["llava/image_marker_after"] == 1
    assert counters["text_normalized/line_break"] == 1
    assert get_task("llava_detail_23k").expand(rec) == [Draw(0, 0)]
    assert render("llava_detail_23k", rec, 0) == (
        ' \n#instruction: what do you see happening in this image?\n#context: ""',
        " the scene depicts a lively plaza area with several people walking and enjoying their "
        "time. a man is standing in the plaza with his legs crossed, holding a kite in his hand. "
        "the kite has multiple sections attached to it, spread out in various directions as if "
        "ready for flight. numerous people are scattered throughout the plaza, walking and "
        "interacting with others. some of these individuals are carrying handbags, and others "
        "have backpacks. the image captures the casual, social atmosphere of a bustling plaza "
        "on a nice day.",
    )


def test_complex_reasoning_77k_golden_marker_before(quoted_tree: Path, tmp_path: Path) -> None:
    (rec,), _, counters = read(adapter(quoted_tree, "complex_reasoning_77k"), quoted_tree, tmp_path)
    assert rec.image.path == "coco/val2014/COCO_val2014_000000215677.jpg"
    assert counters["llava/image_marker_before"] == 1
    assert render("llava_complex_reasoning_77k", rec, 0) == (
        " \n#instruction: what skill set might someone need to perform such a frisbee trick?"
        '\n#context: ""',
        " to perform the frisbee trick shown in the image, where the man is passing a frisbee "
        "between or underneath his legs, a person would need a combination of skills. these "
        "skills include good hand-eye coordination, agility, balance, flexibility, and "
        "dexterity. additionally, the ability to throw and catch the frisbee accurately while "
        "maintaining control of bodily movements would also be essential. to perfect the trick, "
        "practicing these skills and building up muscle memory through repetition would be "
        "beneficial.",
    )


def test_instruction_tasks_are_agent_first_over_the_whole_conversation() -> None:
    texts = ("What is in the box?", "A cat.", "Why is it there?", "It likes  boxes.")
    for task, subset in (
        ("llava_complex_reasoning_77k", "complex_reasoning_77k"),
        ("llava_detail_23k", "detail_23k"),
    ):
        rec = conversation(subset, *texts)
        assert get_task(task).expand(rec) == [Draw(0, 1)]  # the last assistant turn only
        assert render(task, rec, 1) == (
            " \n#instruction: what is in the box?\n"
            '#context: "agent: a cat. human: why is it there?"',
            " it likes boxes.",
        )


def test_answer_tasks_are_human_first_with_a_random_turn() -> None:
    texts = ("What is in the box?", "A cat.", "Why is it there?", "It likes  boxes.")
    for task, subset in (
        ("llava_instruct_150k", "llava_instruct_150k"),
        ("llava_conversation_58k", "conversation_58k"),
    ):
        rec = conversation(subset, *texts)
        t = get_task(task)
        assert [s.name for s in t.styles] == ["default"]
        assert t.expand(rec) == [Draw(0, 0), Draw(0, 1)]
        assert render(task, rec, 0) == (ANSWER + '"human: what is in the box?"', " a cat.")
        assert render(task, rec, 1) == (
            ANSWER + '"human: what is in the box? agent: a cat. human: why is it there?"',
            " it likes boxes.",
        )
        drawn = {t.draw(rec, random.Random(seed)) for seed in range(40)}
        assert drawn == {Draw(0, 0), Draw(0, 1)}  # TiO: uniform in [0, max_turn]
        assert t.draw(rec, random.Random(7)) == t.draw(rec, random.Random(7))


def test_a_task_refuses_the_records_of_another_file() -> None:
    task = get_task("llava_detail_23k")
    assert task.source_problem({"file": "detail_23k"}) is None
    problem = task.source_problem({"file": "conversation_58k"})
    assert problem is not None and "detail_23k.json" in problem and "conversation_58k" in problem
    rec = conversation("conversation_58k", "q?", "a.")
    with pytest.raises(SubsetMismatchError, match="llava_detail_23k renders the records of"):
        task.unrenderable_styles(rec)
    with pytest.raises(SubsetMismatchError):
        task.render(rec, Draw(0, 0), OPTIONS)
    assert isinstance(SubsetMismatchError("x"), TioDataError)  # the CLI's exit 2


# ------------------------------------------------------------------------------------- adapter


def test_image_marker_removed_wherever_it_stands(tmp_path: Path) -> None:
    values = [
        ("<image>\nWhat is it?", "What is it?", "before"),
        ("What is it?\n<image>", "What is it?", "after"),
        ("What is\n<image>\nit?", "What is it?", "elsewhere"),  # one break kept: a space
        ("<image>What is it?", "What is it?", "elsewhere"),
    ]
    answer = {"from": "gpt", "value": "A <image>cup."}
    items = [
        {"id": "000000000007", "image": "000000000007.jpg",
         "conversations": [{"from": "human", "value": v}, answer]}
        for v, _, _ in values
    ]  # fmt: skip
    write_list(tmp_path / "llava" / "conversation_58k.json", items)
    jpeg(tmp_path / "coco" / "train2017" / "000000000007.jpg")
    records, rejects, counters = read(adapter(tmp_path, "conversation_58k"), tmp_path, tmp_path)
    assert rejects == []
    assert [r.turns[0].text for r in records] == [want for _, want, _ in values]
    assert {r.turns[1].text for r in records} == {"A cup."}
    assert counters["llava/image_marker_before"] == 1
    assert counters["llava/image_marker_after"] == 1
    assert counters["llava/image_marker_elsewhere"] == 2 + 4  # + each answer's marker
    # the same image id, other conversations: injective record ids
    assert [r.record_id for r in records] == [
        "000000000007",
        "000000000007-1",
        "000000000007-2",
        "000000000007-3",
    ]


def test_image_lookup_order(tmp_path: Path) -> None:
    """train2017 first, then the COCO 2014 names of the same photo; a path is read as given."""
    items = [
        {"id": f"{n:012d}", "image": f"{n:012d}.jpg",
         "conversations": [{"from": "human", "value": "q?"}, {"from": "gpt", "value": "a."}]}
        for n in (1, 2, 3, 4)
    ] + [
        {"id": "000000000005", "image": "train2017/000000000005.jpg",
         "conversations": [{"from": "human", "value": "q?"}, {"from": "gpt", "value": "a."}]}
    ]  # fmt: skip
    write_list(tmp_path / "llava" / "detail_23k.json", items)
    coco = tmp_path / "coco"
    jpeg(coco / "train2017" / "000000000001.jpg", (10, 10))
    jpeg(coco / "train2014" / "COCO_train2014_000000000001.jpg", (20, 20))  # not used
    jpeg(coco / "train2014" / "COCO_train2014_000000000002.jpg")
    jpeg(coco / "val2014" / "COCO_val2014_000000000003.jpg")
    jpeg(coco / "train2017" / "000000000005.jpg")
    records, rejects, _ = read(adapter(tmp_path, "detail_23k"), tmp_path, tmp_path)
    assert [r.image.path for r in records] == [
        "coco/train2017/000000000001.jpg",
        "coco/train2014/COCO_train2014_000000000002.jpg",
        "coco/val2014/COCO_val2014_000000000003.jpg",
        "coco/train2017/000000000005.jpg",
    ]
    assert records[0].image.width == 10
    assert [r.image.global_id for r in records] == ["coco.1", "coco.2", "coco.3", "coco.5"]
    (missing,) = rejects
    assert (missing.reason, missing.row, missing.image_id) == ("image_missing", 3, "coco.4")
    assert "train2017/000000000004.jpg" in missing.detail and "val2014" in missing.detail


def test_options_and_layout_are_checked(tmp_path: Path) -> None:
    with pytest.raises(TioDataError, match="needs the option file"):
        adapter(tmp_path, None)
    with pytest.raises(TioDataError, match="needs the option file"):
        adapter(tmp_path, "conversation_59k")
    (tmp_path / "llava").mkdir()
    (tmp_path / "coco").mkdir()
    with pytest.raises(SourceNotFoundError, match=r"detail_23k\.json not found"):
        adapter(tmp_path, "detail_23k").discover()
    (tmp_path / "llava" / "detail_23k.json").write_text('{"annotations": []}')
    with pytest.raises(SourceNotFoundError, match="not a JSON list"):
        adapter(tmp_path, "detail_23k").discover()
    (tmp_path / "llava" / "detail_23k.json").write_text("[]")
    (f,) = adapter(tmp_path, "detail_23k").discover()
    assert (f.split, f.rel, f.layout) == ("train", "llava/detail_23k.json", "json-list")


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict[str, Any]]]:
    root = tmp_path_factory.mktemp("demo") / "src"
    rejects: list[dict[str, Any]] = []
    run = _Run(root, 0)
    write_llava(run, 1, True, rejects)
    write_cc_sbu_align(run, 1, True, rejects)
    return root, rejects


def test_demo_files_every_item_accounted_for(
    demo: tuple[Path, list[dict[str, Any]]], tmp_path: Path
) -> None:
    root, expected = demo
    got = []
    for stem, n_good in (
        ("llava_instruct_150k", sum(LLAVA_RECORDS.values())),
        *LLAVA_RECORDS.items(),
    ):
        records, rejects, _ = read(adapter(root, stem), root, tmp_path / stem)
        n_items = len(json.loads((root / "llava" / f"{stem}.json").read_text()))  # a tiny file
        positions = [r.provenance.row for r in records] + [r.row for r in rejects]
        assert sorted(positions) == list(range(n_items)), stem
        assert len(records) == n_good, stem
        assert len({r.uid for r in records}) == len(records), stem
        got += [{"source": r.source, "file": r.file, "line": r.line, "row": r.row,
                 "reason": r.reason} for r in rejects]  # fmt: skip
    planted = [e for e in expected if e["file"].startswith("llava/")]
    assert got == planted
    assert {e["reason"] for e in planted} == {
        "conversation_empty",
        "conversation_not_alternating",
        "conversation_speaker_unknown",
        "conversation_unanswered",
        "utterance_empty",
        "image_missing",
        "image_id_inconsistent",
        "image_id_malformed",
        "text_has_location_token",
        "duplicate_record",
        "record_invalid",
    }


def test_demo_merged_file_repeats_ids_and_uses_both_image_folders(
    demo: tuple[Path, list[dict[str, Any]]], tmp_path: Path
) -> None:
    root, _ = demo
    records, _, counters = read(adapter(root, "llava_instruct_150k"), root, tmp_path)
    by_image = Counter(r.image.global_id for r in records)
    assert max(by_image.values()) == 3  # conversation, complex reasoning and detail
    assert any(r.record_id.endswith("-2") for r in records)
    folders = {r.image.path.split("/")[1] for r in records if r.image.path}
    assert folders == {"train2017", "train2014"}
    assert counters["llava/image_marker_before"] and counters["llava/image_marker_after"]
    ids = {int(r.image.global_id.split(".")[1]) for r in records}
    assert min(ids) >= 100_000_000_000  # disjoint from the GuessWhat?! demo's COCO ids


def test_demo_good_records_do_not_depend_on_bad_records(
    demo: tuple[Path, list[dict[str, Any]]], tmp_path: Path
) -> None:
    clean = tmp_path / "clean"
    write_llava(_Run(clean, 0), 1, False, [])
    bad_root, _ = demo
    for stem in ("llava_instruct_150k", *LLAVA_RECORDS):
        good, _, _ = read(adapter(clean, stem), clean, tmp_path / "c")
        with_bad, _, _ = read(adapter(bad_root, stem), bad_root, tmp_path / "b")
        assert good == with_bad
    assert not (clean / "variants").exists()
    again = tmp_path / "again"
    write_llava(_Run(again, 0), 1, False, [])
    for p in sorted(clean.rglob("*.json")):
        assert p.read_bytes() == (again / p.relative_to(clean)).read_bytes()


def test_truncated_variant(demo: tuple[Path, list[dict[str, Any]]], tmp_path: Path) -> None:
    root, _ = demo
    a = adapter(root, "conversation_58k", path="variants/llava-truncated", images="coco")
    records, rejects, _ = read(a, root, tmp_path)
    assert [r.provenance.row for r in records] == [0, 1, 2]
    (cut,) = rejects
    assert (cut.reason, cut.row, cut.file) == (
        "file_unreadable",
        3,
        "variants/llava-truncated/conversation_58k.json",
    )


# ------------------------------------------------------------------------------------ the build


RECIPE = """\
version: 1
name: llava_sbu
seed: 0
sources:
  llava_conversation_58k:
    adapter: llava
    path: llava
    options: {{file: conversation_58k}}
  llava_detail_23k:
    adapter: llava
    path: llava
    options: {{file: {detail_file}}}
  cc_sbu_align:
    adapter: cc_sbu_align
    path: cc_sbu_align
train_split: train
evaluation_splits: null
splits:
  train:
    tasks:
      - {{source: llava_conversation_58k, task: llava_conversation_58k, p: 1.0}}
      - {{source: llava_detail_23k, task: llava_detail_23k, p: 1.0}}
      - {{source: cc_sbu_align, task: cc_sbu_align_caption, p: 1.0}}
"""


@pytest.mark.slow
def test_build_with_llava_and_cc_sbu_align(
    demo: tuple[Path, list[dict[str, Any]]], tmp_path: Path
) -> None:
    from tio_data.pipeline import run_build
    from tio_data.tools.validate import validate_build

    root, expected = demo
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(RECIPE.format(detail_file="detail_23k"))
    out = tmp_path / "out"
    run_build(recipe, root, out, progress=False)
    report = validate_build(out)
    assert report.ok, report.problems
    m = json.loads((out / "manifest.json").read_text())
    good = {
        "llava_conversation_58k": LLAVA_RECORDS["conversation_58k"],
        "llava_detail_23k": LLAVA_RECORDS["detail_23k"],
        "cc_sbu_align": 11,
    }
    for source, rec in m["sources"].items():
        assert rec["read"] == rec["rejected"] + rec["excluded"] + rec["not_drawn"] + rec["used"]
        assert rec["read"] - rec["rejected"] == good[source], source
    assert m["sources"]["llava_detail_23k"]["rejected"] == 0
    rejects = [json.loads(line) for line in (out / "rejects.jsonl").read_text().splitlines()]
    reported = Counter((r["source"], r["file"], r["row"], r["reason"]) for r in rejects)
    planted = Counter(
        (e["source"], e["file"], e["row"], e["reason"])
        for e in expected
        if e["source"] in good and not e["file"].startswith("variants/")
    )
    assert reported == planted
    samples = {(c["task"], c["split"]) for c in m["counts"]}
    assert samples == {
        ("llava_conversation_58k", "train"),
        ("llava_detail_23k", "train"),
        ("cc_sbu_align_caption", "train"),
    }


def test_build_refuses_a_task_for_another_file(
    demo: tuple[Path, list[dict[str, Any]]], tmp_path: Path
) -> None:
    from tio_data.pipeline import run_build

    root, _ = demo
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(RECIPE.format(detail_file="complex_reasoning_77k"))
    with pytest.raises(TioDataError, match="llava_detail_23k renders the records of detail_23k"):
        run_build(recipe, root, tmp_path / "out", progress=False)


def test_a_llava_task_given_another_file_is_refused_before_any_work(tmp_path: Path) -> None:
    """The recipe names adapters, not files: the build checks each task against its
    source's options before reading (an error, exit 2), instead of stopping mid-scan."""
    from tio_data.config.recipe import RecipeError
    from tio_data.pipeline import run_build

    src = tmp_path / "src"
    (src / "llava").mkdir(parents=True)
    (src / "coco").mkdir()
    (src / "llava" / "detail_23k.json").write_text("[]")
    recipe = tmp_path / "r.yaml"
    recipe.write_text(
        "version: 1\nname: wrong\nsources:\n  llava_detail_23k:\n    adapter: llava\n"
        "    path: llava\n    options: {file: detail_23k}\n"
        "splits:\n  train:\n    tasks:\n"
        "      - {source: llava_detail_23k, task: llava_conversation_58k, p: 1}\n"
    )
    with pytest.raises(RecipeError, match="renders the records of conversation_58k"):
        run_build(recipe, src, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
