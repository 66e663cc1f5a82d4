"""The non-game tasks against an independent transcription of TiO's own prompt code.

``tests/test_prompts.py`` compares the GuessWhat?!/InViG tasks (``DialogTask``) with a
transcription of TiO's dialog code; this file does the same for every other task. The
transcription below takes plain Python data (texts, boxes, image sizes, and whatever TiO
would have drawn at random: a turn, a caption, a category and its count) and returns
(src, tgt) as TiO's ``DataPrompt`` would; it imports nothing from ``tio_data.prompts``.
Hypothesis generates records of each kind, and every draw of ``task.expand(record)`` (and
some ``task.draw(record, rng)``) must render exactly the transcription's text for that draw.

Source of the transcription: repository ``jxu124/TiO``, file ``src/tio_utils/prompt.py`` at
commit 4bdd318 ("refactor: 第一次提交", 2023-06-15; moved unchanged to
``tio_core/utils/prompt.py`` in f090895), class ``DataPrompt``: ``make_src_text``,
``make_text_pair``, ``refcoco_caption``, ``refcoco_grounding``, ``visdial_question``,
``visdial_answer``, ``visdial_caption``, ``openimages_detection``, ``cc_sbu_align_caption``,
``llava_instruct_150k``, ``llava_conversation_58k``, ``llava_complex_reasoning_77k``,
``llava_detail_23k``; and ``bbox_to_sbbox`` in ``src/tio_utils/data.py``. That version is the
one the spec quotes. A later commit (0eb7b81, 2023-07-20) changed two tasks, and the spec's
explicit text wins over it: ``refcoco_grounding``'s instruction became ``which region does the
context describe?`` (spec §4: ``which region does the following text describe?``), and
``openimages_detection`` deduplicated its boxes through a ``set``, wrote ``where are {c}
located?`` answers without ``- ``, asked ``where are {absent} located?``, added a sixth style
and drew with weights ``[0, 0, 1, 0, 1, 9]`` (spec §4: five styles, 2, 2, 3, 2, 1, the
``how many {absent} ...`` wording).

What is inferred, not read in TiO's code:

* the records TiO's functions received came from its hub copies of the datasets, whose
  loaders are not in the repository: the RefCOCO ``bbox`` is taken to be pixel xyxy on the
  image (``bbox_to_sbbox(bbox, *image.size)``), the OpenImages ``anns_info`` boxes
  normalized xyxy (``bbox_to_sbbox(bbox)`` without a size), VisDial and LLaVA ``dialog`` a
  list of (question, answer) / (human, gpt) pairs. Records here hold pixel boxes, so the
  OpenImages boxes are normalized by the image size before they reach the transcription
  (``x / width``, the division ``bbox_to_sbbox`` itself uses);
* TiO's random choices are made by the caller: the transcription checks that the value it is
  given is one TiO could have drawn (``random.randint`` ranges, ``random.choice`` domains);
* the absent category: TiO draws ``random.choice(list(known_cates - set(categorys)))``, whose
  order is that of a Python ``set``; the toolkit's order is the vocabulary's (a ticket ``t``
  names ``absent[t * len(absent) >> 32]``, ``tio_data/prompts/detection.py``), replicated here;
* a VisDial test dialog's unanswered last round (TiO never saw one: ``None + '.'`` would
  fail): the toolkit keeps its question alone, checked separately below;
* ``openimages_existence`` is not TiO's (spec §4, "Existence question": its wording is the
  recipe's); its reference is TiO's detection shape (the question as the instruction, an
  empty context, the answer as the one agent utterance) with the recipe's templates.
"""

from __future__ import annotations

import contextlib
import importlib.util
import random
from collections import Counter
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tio_data.core.boxes import openimages_to_pixel
from tio_data.core.schema import (
    Caption,
    Conversation,
    Detection,
    DialogRound,
    ImageRef,
    ObjectAnn,
    Provenance,
    ReferringExpression,
    Utterance,
    VisualDialog,
)
from tio_data.prompts import TASKS, DialogTask, Draw, RenderError, RenderOptions

# =========================================================================== TiO transcription
#
# jxu124/TiO src/tio_utils/prompt.py (4bdd318), DataPrompt, and src/tio_utils/data.py,
# bbox_to_sbbox. Plain data in, TiO's (src, tgt) out. Nothing from tio_data.prompts.

# Each task's ``weights`` list, in style order.
TIO_WEIGHTS = {
    "refcoco_caption": [1],
    "refcoco_grounding": [1],
    "visdial_question": [1],
    "visdial_answer": [1],
    "visdial_caption": [1, 1],
    "openimages_detection": [2, 2, 3, 2, 1],
    "cc_sbu_align_caption": [1, 1],
    "llava_instruct_150k": [1],
    "llava_conversation_58k": [1],
    "llava_complex_reasoning_77k": [1],
    "llava_detail_23k": [1],
}


def tio_bbox_to_sbbox(bbox, w=None, h=None, num_bins=1000):
    """data.py bbox_to_sbbox: pixel box and image size, or a normalized box -> 4 tokens."""
    if w is not None and h is not None:
        bbox = np.asarray(bbox).reshape(4) / np.asarray([w, h, w, h])
    bbox = np.clip(bbox, 1e-3, 1 - 1e-3)
    quant_x0 = "<bin_{}>".format(int((bbox[0] * (num_bins - 1)).round()))  # noqa: UP032
    quant_y0 = "<bin_{}>".format(int((bbox[1] * (num_bins - 1)).round()))  # noqa: UP032
    quant_x1 = "<bin_{}>".format(int((bbox[2] * (num_bins - 1)).round()))  # noqa: UP032
    quant_y1 = "<bin_{}>".format(int((bbox[3] * (num_bins - 1)).round()))  # noqa: UP032
    return f"{quant_x0} {quant_y0} {quant_x1} {quant_y1}"


def tio_make_src_text(instruction, context=None, region=None, human_first=False):
    speakers = ["human", "agent"] if human_first else ["agent", "human"]
    if context is None:
        context = ""
    elif type(context) is list:
        context = " ".join([f"{speakers[i % 2]}: {c}" for i, c in enumerate(context)])
    src_text = f' \n#instruction: {instruction}\n#context: "{context}"'
    if region is not None:
        src_text = src_text + f"\n#region: {region}"
    return src_text


def tio_turns(dialog, min_turn, human_first):
    """The turns make_text_pair can take: max_turn, or random.randint's range."""
    max_turn = (len(dialog) - 1) // 2 - 1 if human_first else len(dialog) // 2 - 1
    if min_turn is None:
        return [max_turn]
    return list(range(min(min_turn, max_turn), max_turn + 1))


def tio_make_text_pair(dialog, min_turn=None, src_sbbox=None, human_first=False, *, turn=None):
    """make_text_pair; ``turn`` is what random.randint drew (required when min_turn is set)."""
    max_turn = (len(dialog) - 1) // 2 - 1 if human_first else len(dialog) // 2 - 1
    if min_turn is None:
        assert turn is None or turn == max_turn, (turn, max_turn)
        turn = max_turn
    else:
        assert turn in tio_turns(dialog, min_turn, human_first), (turn, max_turn)
    i = turn * 2 + 2 if human_first else turn * 2 + 1
    instruction = dialog[0]
    context = dialog[1:i]
    tgt_text = dialog[i]
    src_text = tio_make_src_text(instruction, context, src_sbbox, human_first).replace("  ", " ")
    tgt_text = (" " + tgt_text.strip()).replace("  ", " ")
    return src_text, tgt_text


def tio_pick(text_candidate, style, weights):
    assert len(text_candidate) == len(weights) and 0 <= style < len(weights)
    return text_candidate[style][0].lower(), text_candidate[style][1].lower()


def tio_refcoco_caption(bbox, width, height, captions, caption_index, style):
    sbbox = tio_bbox_to_sbbox(bbox, width, height)
    caption = captions[caption_index]  # random.choice(features['captions'])
    dialogs = [["describe the region briefly.", caption]]
    text_candidate = [tio_make_text_pair(d, src_sbbox=sbbox) for d in dialogs]
    return tio_pick(text_candidate, style, [1])


def tio_refcoco_grounding(bbox, width, height, captions, caption_index, style):
    sbbox = tio_bbox_to_sbbox(bbox, width, height)
    caption = captions[caption_index]
    dialogs = [["which region does the following text describe?", caption, f"region: {sbbox}"]]
    text_candidate = [tio_make_text_pair(d, human_first=True) for d in dialogs]
    return tio_pick(text_candidate, style, [1])


def tio_visdial_flat(dialog):
    return [j for i in dialog for j in [i[0] + "?", i[1] + "."]]


def tio_visdial_question(dialog, turn, style):
    dialog = tio_visdial_flat(dialog)
    dialogs = [["ask a question based on the image.", *dialog]]
    text_candidate = [tio_make_text_pair(d, 0, turn=turn) for d in dialogs]
    return tio_pick(text_candidate, style, [1])


def tio_visdial_answer(dialog, turn, style):
    dialog = tio_visdial_flat(dialog)
    dialogs = [["answer the question.", *dialog]]
    text_candidate = [tio_make_text_pair(d, 0, human_first=True, turn=turn) for d in dialogs]
    return tio_pick(text_candidate, style, [1])


def tio_visdial_caption(caption, style):
    dialogs = [["what does the image show?", caption], ["describe the image briefly.", caption]]
    text_candidate = [tio_make_text_pair(d) for d in dialogs]
    return tio_pick(text_candidate, style, [1, 1])


def tio_cc_sbu_align_caption(caption, style):
    dialogs = [["what does the image show?", caption], ["describe the image.", caption]]
    text_candidate = [tio_make_text_pair(d) for d in dialogs]
    return tio_pick(text_candidate, style, [1, 1])


def tio_llava_answer(dialog, turn, style):
    """llava_instruct_150k and llava_conversation_58k (the same code)."""
    dialog = [j for i in dialog for j in i]
    dialog = ["answer the question.", *dialog]
    text_candidate = [tio_make_text_pair(dialog, 0, human_first=True, turn=turn)]
    return tio_pick(text_candidate, style, [1])


def tio_llava_instruction(dialog, style):
    """llava_complex_reasoning_77k and llava_detail_23k (the same code)."""
    dialog = [j for i in dialog for j in i]
    text_candidate = [tio_make_text_pair(dialog)]
    return tio_pick(text_candidate, style, [1])


def tio_openimages_detection(anns_info, known_cates, style, c, num_less, num_more, picks, false_c):
    """openimages_detection with its random draws supplied: ``c`` (random.choice over the
    Counter's categories), ``num_less`` and ``num_more`` (the two randints), ``picks``
    (the indices random.choices(sbboxes, k=num_less) drew) and ``false_c``."""
    bboxes = np.asarray([i["bbox"] for i in anns_info])
    categorys = [i["category"] for i in anns_info]
    counts = dict(Counter(categorys).most_common())
    assert c in counts
    num = counts[c]
    mask = [i == c for i in categorys]
    bboxes = bboxes[np.where(mask)].tolist()
    bboxes.sort(key=lambda a: a[0] * 100 + a[1])
    sbboxes = [tio_bbox_to_sbbox(bbox) for bbox in bboxes]
    assert num_less in range(1, num + 1)  # num - random.randint(0, num - 1)
    assert num_more in range(num + 1, num + 5)  # num + random.randint(1, 4)
    assert len(picks) == num_less and all(0 <= p < len(sbboxes) for p in picks)
    assert false_c in set(known_cates) - set(categorys)
    c = c.replace("/", " or ")
    false_c = false_c.replace("/", " or ")
    chosen = [sbboxes[p] for p in picks]  # random.choices(sbboxes, k=num_less)
    dialogs = [
        [
            f"point out the location of any {num_less} {c}.",
            f" there are {num} {c}. here are {num_less} of them.\n"
            + "\n".join([f"- region: {sbbox}" for sbbox in chosen]),
        ],
        [
            f"point out the location of any {num_more} {c}.",
            f" there are only {num} {c}.\n"
            + "\n".join([f"- region: {sbbox}" for sbbox in sbboxes]),
        ],
        [
            f"where are {c} located?",
            f" there are {num} {c}.\n" + "\n".join([f"- region: {sbbox}" for sbbox in sbboxes]),
        ],
        [
            f"how many {c} are there? where are they located?",
            f" there are {num} {c}.\n" + "\n".join([f"- region: {sbbox}" for sbbox in sbboxes]),
        ],
        [f"how many {false_c} are there? where are they located?", f" there is no {false_c}."],
    ]
    text_candidate = [tio_make_text_pair(d) for d in dialogs]
    return tio_pick(text_candidate, style, [2, 2, 3, 2, 1])


def ref_existence(category, present, templates):
    """Not TiO's: the existence question in the shape of TiO's detection tasks."""
    c = category.replace("/", " or ")
    answer = templates["yes"] if present else templates["no"]
    dialog = [templates["question"].format(category=c), answer.format(category=c)]
    return tio_pick([tio_make_text_pair(dialog)], 0, [1])


# =========================================================================== records and draws

SOURCE_OPENIMAGES = "openimages"
LLAVA_SUBSETS = {  # the file each LLaVA task is named after (LLaVA-Instruct-150K)
    "llava_instruct_150k": "llava_instruct_150k",
    "llava_conversation_58k": "conversation_58k",
    "llava_complex_reasoning_77k": "complex_reasoning_77k",
    "llava_detail_23k": "detail_23k",
}
# Display names as OpenImages writes them: a "/", parentheses, capitals, a double space.
CATEGORY_POOL = ("Cup", "Bottle/Jar", "Human  face", "dog", "Dog", "Drill (Tool)")
VOCABULARY_EXTRA = ("Apple", "Organ (Musical Instrument)", "Zebra", "Tin can", "Bat/Ball")


def image(width: int, height: int, source: str = "coco") -> ImageRef:
    return ImageRef(
        global_id=f"{source}.1",
        width=width,
        height=height,
        path="images/1.jpg",
        sha256="0" * 64,
        format="JPEG",
        mode="RGB",
    )


def common(source: str, width: int, height: int) -> dict:
    return {
        "source": source,
        "split": "train",
        "record_id": "r1",
        "image": image(width, height, source),
        "provenance": Provenance(file="f", row=0),
    }


_pieces = st.sampled_from(
    [
        *("a", "Red", "CUP", "is it", "?", ".", "the", "One.", " ", "  ", "   ", "Yes", "no"),
        *("N/A", "left?", "İ", "é", "\n", ",", "...", '"', "region:", "ß", "<image>"),
    ]
)
_text = st.lists(_pieces, max_size=6).map("".join)
_size = st.integers(1, 2048)


@st.composite
def _coordinate(draw, extent: int) -> float:
    """A pixel coordinate on [0, extent], some just off a bin boundary or past the image."""
    return draw(
        st.one_of(
            st.integers(0, extent).map(float),
            st.floats(0, extent, allow_nan=False),
            st.integers(0, 998).map(lambda n: (n + 0.5) * extent / 999),
            st.floats(-0.05 * extent, 1.05 * extent, allow_nan=False),
        )
    )


@st.composite
def _pixel_box(draw, width: int, height: int) -> tuple[float, float, float, float]:
    x1, x2 = sorted([draw(_coordinate(width)), draw(_coordinate(width))])
    y1, y2 = sorted([draw(_coordinate(height)), draw(_coordinate(height))])
    return (x1, y1, x2, y2)


@st.composite
def referring_expressions(draw) -> ReferringExpression:
    w, h = draw(_size), draw(_size)
    return ReferringExpression(
        **common("refcoco", w, h),
        box=draw(_pixel_box(w, h)),
        expressions=draw(st.lists(_text, min_size=1, max_size=4)),
    )


@st.composite
def visual_dialogs(draw, unanswered_last: bool = False) -> VisualDialog:
    rounds = [
        DialogRound(question=q, answer=a)
        for q, a in draw(st.lists(st.tuples(_text, _text), min_size=1, max_size=5))
    ]
    if unanswered_last:
        rounds[-1] = DialogRound(question=rounds[-1].question, answer=None)
    return VisualDialog(**common("visdial", 8, 8), caption=draw(_text), rounds=rounds)


@st.composite
def conversations(draw, subset: str) -> Conversation:
    pairs = draw(st.lists(st.tuples(_text, _text), min_size=1, max_size=4))
    turns = [
        Utterance(speaker=speaker, text=text)
        for pair in pairs
        for speaker, text in zip(("human", "agent"), pair, strict=True)
    ]
    return Conversation(**common("llava", 8, 8), subset=subset, turns=turns)


@st.composite
def detections(draw) -> Detection:
    w, h = draw(_size), draw(_size)
    # Coordinates from a small grid too, so that sort keys tie and boxes repeat.
    grid_box = st.tuples(*[st.integers(0, 4)] * 4).map(
        lambda g: (g[0] * w / 4, g[1] * h / 4, g[2] * w / 4, g[3] * h / 4)
    )
    objects = draw(
        st.lists(
            st.tuples(st.sampled_from(CATEGORY_POOL), st.one_of(grid_box, _pixel_box(w, h))),
            min_size=1,
            max_size=7,
        )
    )
    return Detection(
        **common(SOURCE_OPENIMAGES, w, h),
        objects=[ObjectAnn(id=str(i), category=c, box=b) for i, (c, b) in enumerate(objects)],
    )


_vocabulary = st.permutations(CATEGORY_POOL + VOCABULARY_EXTRA).map(tuple)
_ticket = st.one_of(st.integers(0, 2**32 - 1), st.sampled_from([0, 1, 2**31, 2**32 - 1]))
_seed = st.integers(0, 2**32 - 1)


def draws_of(task, record, seeds) -> list[Draw]:
    """Every expanded draw, then TiO-style random draws from the given seeds."""
    out = list(task.expand(record))
    for seed in seeds:
        # A drawn style with nothing to render raises; expand then has no draw of it.
        with contextlib.suppress(RenderError):
            out.append(task.draw(record, random.Random(seed)))
    return out


def rendered(task, record, draw: Draw, options: RenderOptions | None = None):
    r = task.render(record, draw, options or RenderOptions())
    assert (r.style.index, r.turn) == (draw.style, draw.turn)
    return r.src_text, r.tgt_text


# =========================================================================== glue: record -> TiO


def reference_refcoco(name: str, record: ReferringExpression, draw: Draw):
    (index,) = draw.choice
    fn = tio_refcoco_caption if name == "refcoco_caption" else tio_refcoco_grounding
    w, h = record.image.width, record.image.height
    return fn(list(record.box), w, h, list(record.expressions), index, draw.style)


def visdial_pairs(record: VisualDialog):
    return [[r.question, r.answer] for r in record.rounds]


def llava_pairs(record: Conversation):
    texts = [t.text for t in record.turns]
    return [texts[i : i + 2] for i in range(0, len(texts), 2)]


def anns_info(record: Detection):
    """TiO's anns_info: the record's boxes normalized by the image size (see the docstring)."""
    w, h = record.image.width, record.image.height
    return [
        {"bbox": (np.asarray(o.box) / np.asarray([w, h, w, h])).tolist(), "category": o.category}
        for o in record.objects
    ]


def absent_by_ticket(record: Detection, vocabulary, ticket: int) -> str:
    """The toolkit's stand-in for TiO's random.choice over the absent categories."""
    present = {o.category for o in record.objects}
    absent = [name for name in vocabulary if name not in present]
    return absent[ticket * len(absent) >> 32]


def reference_detection(record: Detection, draw: Draw, vocabulary):
    """Map a Draw's choice (detection.py's table) to TiO's random draws. TiO draws every
    value whatever the style; those the style does not use get any valid value here."""
    categories = sorted({o.category for o in record.objects})
    present = set(categories)
    c = categories[0] if draw.style == 4 else categories[draw.choice[0]]
    num = sum(o.category == c for o in record.objects)
    num_less, picks = (draw.choice[1], list(draw.choice[2:])) if draw.style == 0 else (1, [0])
    num_more = draw.choice[1] if draw.style == 1 else num + 1
    if draw.style == 4:
        false_c = absent_by_ticket(record, vocabulary, draw.choice[0])
    else:
        false_c = next(n for n in vocabulary if n not in present)
    return tio_openimages_detection(
        anns_info(record), vocabulary, draw.style, c, num_less, num_more, picks, false_c
    )


# =========================================================================== tests

SETTINGS = settings(derandomize=True, deadline=None, max_examples=120)


def test_style_weights_are_tios():
    for name, weights in TIO_WEIGHTS.items():
        assert [s.weight for s in TASKS[name].styles] == weights, name
        assert [s.index for s in TASKS[name].styles] == list(range(len(weights))), name


def test_quantizer_transcription_matches_the_spec_example():
    # spec §1: (0.0, 0.12, 0.3, 0.4) on a unit image.
    assert tio_bbox_to_sbbox([0.0, 0.12, 0.3, 0.4]) == "<bin_1> <bin_120> <bin_300> <bin_400>"
    assert tio_bbox_to_sbbox([0, 12, 30, 40], 100, 100) == "<bin_1> <bin_120> <bin_300> <bin_400>"


@pytest.mark.slow
@SETTINGS
@given(referring_expressions(), st.lists(_seed, max_size=3))
def test_refcoco_tasks_match_tio(record, seeds):
    for name in ("refcoco_caption", "refcoco_grounding"):
        task = TASKS[name]
        expanded = task.expand(record)
        # TiO: random.choice(captions), then the one style.
        assert [(d.style, d.turn, d.choice) for d in expanded] == [
            (0, 0, (i,)) for i in range(len(record.expressions))
        ]
        for draw in draws_of(task, record, seeds):
            assert rendered(task, record, draw) == reference_refcoco(name, record, draw)


@SETTINGS
@given(visual_dialogs(), st.lists(_seed, max_size=3))
def test_visdial_tasks_match_tio(record, seeds):
    pairs = visdial_pairs(record)
    flat = tio_visdial_flat(pairs)
    for name, fn, human_first in (
        ("visdial_question", tio_visdial_question, False),
        ("visdial_answer", tio_visdial_answer, True),
    ):
        task = TASKS[name]
        turns = tio_turns(["instruction", *flat], 0, human_first)
        assert [(d.style, d.turn) for d in task.expand(record)] == [(0, t) for t in turns]
        for draw in draws_of(task, record, seeds):
            assert rendered(task, record, draw) == fn(pairs, draw.turn, draw.style)
    task = TASKS["visdial_caption"]
    assert [(d.style, d.turn) for d in task.expand(record)] == [(0, 0), (1, 0)]
    for draw in draws_of(task, record, seeds):
        assert rendered(task, record, draw) == tio_visdial_caption(record.caption, draw.style)


@SETTINGS
@given(visual_dialogs(unanswered_last=True))
def test_visdial_unanswered_last_round_keeps_its_question(record):
    # Not TiO's (its data had no unanswered round): the flat list ends with the last
    # question alone; TiO's make_text_pair applies to it unchanged.
    pairs = visdial_pairs(record)
    flat = [*tio_visdial_flat(pairs[:-1]), pairs[-1][0] + "?"]
    for name, instruction, human_first in (
        ("visdial_question", "ask a question based on the image.", False),
        ("visdial_answer", "answer the question.", True),
    ):
        task, dialog = TASKS[name], [instruction, *flat]
        turns = [t for t in tio_turns(dialog, 0, human_first) if t >= 0]
        assert [d.turn for d in task.expand(record)] == turns
        for draw in task.expand(record):
            expected = tio_make_text_pair(dialog, 0, human_first=human_first, turn=draw.turn)
            assert rendered(task, record, draw) == tio_pick([expected], 0, [1])
    # The last question is the target of visdial_question's last turn, never answered.
    last = TASKS["visdial_question"].expand(record)[-1]
    expected_target = (" " + (pairs[-1][0] + "?").strip()).replace("  ", " ").lower()
    assert rendered(TASKS["visdial_question"], record, last)[1] == expected_target


@SETTINGS
@given(_text, st.lists(_seed, max_size=3))
def test_cc_sbu_align_caption_matches_tio(caption, seeds):
    record = Caption(**common("cc_sbu_align", 8, 8), caption=caption)
    task = TASKS["cc_sbu_align_caption"]
    assert [(d.style, d.turn) for d in task.expand(record)] == [(0, 0), (1, 0)]
    for draw in draws_of(task, record, seeds):
        assert rendered(task, record, draw) == tio_cc_sbu_align_caption(caption, draw.style)


@pytest.mark.slow
@SETTINGS
@given(st.data(), st.lists(_seed, max_size=3))
def test_llava_tasks_match_tio(data, seeds):
    for name, subset in LLAVA_SUBSETS.items():
        record = data.draw(conversations(subset), label=name)
        pairs = llava_pairs(record)
        flat = [j for p in pairs for j in p]
        task = TASKS[name]
        if name in ("llava_instruct_150k", "llava_conversation_58k"):
            turns = tio_turns(["answer the question.", *flat], 0, True)
            assert [(d.style, d.turn) for d in task.expand(record)] == [(0, t) for t in turns]
            for draw in draws_of(task, record, seeds):
                assert rendered(task, record, draw) == tio_llava_answer(
                    pairs, draw.turn, draw.style
                )
        else:
            assert [(d.style, d.turn) for d in task.expand(record)] == [
                (0, t) for t in tio_turns(flat, None, False)
            ]
            for draw in draws_of(task, record, seeds):
                assert rendered(task, record, draw) == tio_llava_instruction(pairs, draw.style)


def detection_support(record: Detection) -> set[tuple[int, ...]]:
    """What TiO's openimages_detection can draw, boxes and absent category aside: per style
    and category (its index among the sorted distinct ones), k or m."""
    categories = sorted({o.category for o in record.objects})
    out: set[tuple[int, ...]] = {(4,)}
    for c, name in enumerate(categories):
        num = sum(o.category == name for o in record.objects)
        out |= {(0, c, k) for k in range(1, num + 1)}
        out |= {(1, c, m) for m in range(num + 1, num + 5)}
        out |= {(2, c), (3, c)}
    return out


def support_key(draw: Draw) -> tuple[int, ...]:
    if draw.style == 4:
        return (4,)
    if draw.style in (0, 1):
        return (draw.style, draw.choice[0], draw.choice[1])
    return (draw.style, draw.choice[0])


@pytest.mark.slow
@SETTINGS
@given(detections(), _vocabulary, st.lists(_ticket, max_size=3), st.lists(_seed, max_size=4))
def test_openimages_detection_matches_tio(record, vocabulary, tickets, seeds):
    task = TASKS["openimages_detection"]
    options = RenderOptions(vocabularies={SOURCE_OPENIMAGES: vocabulary})
    expanded = task.expand(record)
    assert {support_key(d) for d in expanded} == detection_support(record)
    assert len(expanded) == len({support_key(d) for d in expanded})
    draws = draws_of(task, record, seeds) + [Draw(4, choice=(t,)) for t in tickets]
    for draw in draws:
        assert support_key(draw) in detection_support(record)
        assert rendered(task, record, draw, options) == reference_detection(
            record, draw, vocabulary
        )


@pytest.mark.slow
@SETTINGS
@given(detections(), st.data())
def test_openimages_detection_random_picks_match_tio(record, data):
    # Style 0 with boxes drawn with replacement, in draw order, as random.choices does.
    task = TASKS["openimages_detection"]
    vocabulary = CATEGORY_POOL + VOCABULARY_EXTRA
    categories = sorted({o.category for o in record.objects})
    c = data.draw(st.integers(0, len(categories) - 1))
    num = sum(o.category == categories[c] for o in record.objects)
    k = data.draw(st.integers(1, num))
    picks = data.draw(st.lists(st.integers(0, num - 1), min_size=k, max_size=k))
    draw = Draw(0, choice=(c, k, *picks))
    options = RenderOptions(vocabularies={SOURCE_OPENIMAGES: vocabulary})
    assert rendered(task, record, draw, options) == reference_detection(record, draw, vocabulary)


_csv_value = st.integers(0, 10**6).map(lambda m: m / 10**6)  # as the CSV writes them
_tie_prone = st.tuples(st.integers(0, 100), st.integers(0, 10)).map(
    lambda t: (t[0] / 1000, t[1] / 10)  # x1 * 100 + y1 ties exactly, e.g. (.075, .7), (.08, .2)
)


@st.composite
def _csv_box(draw) -> list[float]:
    """OpenImages normalized xyxy (XMin, YMin, XMax, YMax) with six decimals."""
    x1, y1 = draw(st.one_of(st.tuples(_csv_value, _csv_value), _tie_prone))
    return [x1, y1, max(x1, draw(_csv_value)), max(y1, draw(_csv_value))]


@pytest.mark.slow
@SETTINGS
@given(_size, _size, st.lists(_csv_box(), min_size=1, max_size=6))
def test_openimages_csv_boxes_through_pixels_match_tio(width, height, boxes):
    # TiO quantized the CSV's normalized values; the record holds them as pixels
    # (openimages_to_pixel) and the renderer normalizes back. With six decimals no bin can
    # move (a value's distance to a rounding boundary is >= 5e-7, far above the float
    # error), and the order is TiO's unless two keys x1 * 100 + y1 are equal in decimal
    # arithmetic: then TiO's order is decided by float rounding of the CSV values, and the
    # round trip may swap the tied boxes (both orders are sorted by the spec's key).
    objects = [
        ObjectAnn(id=str(i), category="Cup", box=openimages_to_pixel(a, c, b, d, width, height))
        for i, (a, b, c, d) in enumerate(boxes)
    ]
    record = Detection(**common(SOURCE_OPENIMAGES, width, height), objects=objects)
    vocabulary = CATEGORY_POOL + VOCABULARY_EXTRA
    options = RenderOptions(vocabularies={SOURCE_OPENIMAGES: vocabulary})
    anns = [{"bbox": b, "category": "Cup"} for b in boxes]
    n = len(boxes)
    for draw in (Draw(1, choice=(0, n + 1)), Draw(2, choice=(0,)), Draw(3, choice=(0,))):
        got = rendered(TASKS["openimages_detection"], record, draw, options)
        expected = tio_openimages_detection(
            anns, vocabulary, draw.style, "Cup", 1, n + 1, [0], "Apple"
        )
        assert got[0] == expected[0]
        assert sorted(got[1].split("\n")) == sorted(expected[1].split("\n"))
        keys = [Fraction(str(b[0])) * 100 + Fraction(str(b[1])) for b in boxes]
        if len(set(keys)) == len(keys):
            assert got == expected


def test_openimages_detection_without_absent_category_is_refused():
    # TiO's random.choice([]) would raise; the toolkit names the problem.
    record = Detection(
        **common(SOURCE_OPENIMAGES, 10, 10),
        objects=[ObjectAnn(id="0", category="Cup", box=(1, 1, 5, 5))],
    )
    options = RenderOptions(vocabularies={SOURCE_OPENIMAGES: ("Cup",)})
    with pytest.raises(RenderError) as exc:
        TASKS["openimages_detection"].render(record, Draw(4, choice=(0,)), options)
    assert exc.value.code == "no_absent_category"


_template_text = st.lists(st.sampled_from(["Is", "there", " ", "  ", "a", "?", ".", "N/A"]))
_template = st.builds(
    lambda before, after: "".join(before) + "{category}" + "".join(after),
    _template_text,
    _template_text,
)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["openimages_existence", "coco_existence"])
@SETTINGS
@given(detections(), _vocabulary, _template, _template, _template, st.lists(_seed, max_size=3))
def test_existence_matches_reference(name, record, vocabulary, question, yes, no, seeds):
    """Both existence tasks (OpenImages' and COCO's render alike, each from its source's
    vocabulary)."""
    task = TASKS[name]
    templates = {"question": question, "yes": yes, "no": no}
    options = RenderOptions(
        vocabularies={SOURCE_OPENIMAGES: vocabulary}, extra={"existence": templates}
    )
    categories = sorted({o.category for o in record.objects})
    expanded = task.expand(record)
    assert [d for d in expanded if d.style == 0] == [
        Draw(0, choice=(c,)) for c in range(len(categories))
    ]
    assert sum(d.style == 1 for d in expanded) == len(categories)
    for draw in draws_of(task, record, seeds):
        if draw.style == 0:
            expected = ref_existence(categories[draw.choice[0]], True, templates)
        else:
            (ticket,) = draw.choice
            expected = ref_existence(absent_by_ticket(record, vocabulary, ticket), False, templates)
        assert rendered(task, record, draw, options) == expected


# =========================================================================== coverage


REFERENCE_TESTS = {
    "refcoco_caption": test_refcoco_tasks_match_tio,
    "refcoco_grounding": test_refcoco_tasks_match_tio,
    "visdial_question": test_visdial_tasks_match_tio,
    "visdial_answer": test_visdial_tasks_match_tio,
    "visdial_caption": test_visdial_tasks_match_tio,
    "cc_sbu_align_caption": test_cc_sbu_align_caption_matches_tio,
    "llava_instruct_150k": test_llava_tasks_match_tio,
    "llava_conversation_58k": test_llava_tasks_match_tio,
    "llava_complex_reasoning_77k": test_llava_tasks_match_tio,
    "llava_detail_23k": test_llava_tasks_match_tio,
    "openimages_detection": test_openimages_detection_matches_tio,
    "openimages_existence": test_existence_matches_reference,
    "coco_existence": test_existence_matches_reference,
}


def _games_reference():
    """tests/test_prompts.py, loaded by path, for its TiO reference of the game tasks."""
    path = Path(__file__).with_name("test_prompts.py")
    spec = importlib.util.spec_from_file_location("_test_prompts_games_reference", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_task_is_compared_with_a_reference():
    games = _games_reference()
    dialog = ["is it red?", "yes", "is it left?", "no", "the cup?", "yes"]
    for name, task in TASKS.items():
        if isinstance(task, DialogTask):
            # test_prompts.py's reference knows this task and each of its styles.
            candidates = games.ref_candidates(name, dialog, "<bin_1> <bin_2> <bin_3> <bin_4>")
            assert len(candidates) == len(task.styles), name
            assert name in games.GAME_TASKS, name
        else:
            assert name in REFERENCE_TESTS, f"task {name} has no TiO reference comparison"
            assert name in TIO_WEIGHTS or name.endswith("_existence"), name
    assert set(REFERENCE_TESTS) <= set(TASKS), set(REFERENCE_TESTS) - set(TASKS)
