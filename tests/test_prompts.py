"""The prompt renderer (TiO prompt spec §2-§4).

Golden tests use literal strings. An independent reference renderer below transcribes
TiO's own data-preparation code literally (a dialog list with the instruction at index 0,
``make_text_pair`` with the random turn supplied by the caller, the per-task dialog
preparation and stop-style prefixes) and is compared with the project's renderers under
hypothesis.
"""

from __future__ import annotations

import random
from collections import Counter

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tio_data.core.boxes import bins_to_tokens
from tio_data.errors import UnknownNameError
from tio_data.prompts import (
    PAPER_STOP_INSTRUCTION,
    STOP_INSTRUCTION,
    TASKS,
    DialogTask,
    DialogText,
    RenderError,
    Rendering,
    draw_style_and_turn,
    expand,
    get_task,
    invig_flat,
    make_src_text,
    make_text_pair,
    max_turn,
    target_index,
    turn_range,
)

# The grounding-game tasks, which this file checks against TiO's dialog code; every other
# family of tasks has its own test file (test_refcoco.py, test_visdial.py, ...).
GAME_TASKS = {name: t for name, t in TASKS.items() if isinstance(t, DialogTask)}

R = "<bin_1> <bin_320> <bin_304> <bin_880>"
STOP = "can you specify which region the context describes?"
PAPER = "can you specify the target object?"

# The spec's §4 evaluation-log example, as InViG pairs (robot, human) with an empty first slot.
INVIG_PAIRS = [
    ["", "a lot of wine, it looks delicious."],
    ["yeah, which bottle do you like?", "i like the one on the far left."],
    ["is there a sign ...?", "yes."],
]
INVIG = DialogText(
    (
        "a lot of wine, it looks delicious.",
        "yeah, which bottle do you like?",
        "i like the one on the far left.",
        "is there a sign ...?",
        "yes.",
    ),
    R,
)

GW_PAIRS = [
    ("Is it a PERSON?", "No"),
    ("is it the  red car?", "Yes"),
    ("the one on the left?", "N/A"),
]
GW = DialogText(tuple(u for pair in GW_PAIRS for u in pair), R)


def src(instruction: str, context: str, region: str | None = None) -> str:
    """A literal source text, spelled out (no renderer logic: just the §2 template)."""
    text = f' \n#instruction: {instruction}\n#context: "{context}"'
    return text if region is None else text + f"\n#region: {region}"


def pair(task: str, dialog: DialogText, style: int, turn: int, **kw) -> tuple[str, str]:
    r = TASKS[task].render_dialog(dialog, style, turn, **kw)
    assert isinstance(r, Rendering)
    assert r.style.index == style and r.turn == turn
    return r.src_text, r.tgt_text


def test_constants_and_task_names():
    assert STOP_INSTRUCTION == STOP
    assert PAPER_STOP_INSTRUCTION == PAPER
    assert set(TASKS) >= {
        "guesswhat_question",
        "guesswhat_answer",
        "guesswhat_grounding",
        "invig_question",
        "invig_answer",
        "invig_grounding",
    }
    assert all(TASKS[name].name == name for name in TASKS)


def test_style_weights():
    weights = {name: [(s.weight, s.stop) for s in t.styles] for name, t in GAME_TASKS.items()}
    assert weights == {
        "guesswhat_question": [(9, False), (1, True)],
        "guesswhat_answer": [(1, False)],
        "guesswhat_grounding": [(9, False), (1, True)],
        "invig_question": [(9, False), (1, True)],
        "invig_answer": [(9, False), (1, False)],
        "invig_grounding": [(9, False), (1, True)],
    }
    assert all(s.index == i for t in TASKS.values() for i, s in enumerate(t.styles))


# --------------------------------------------------------------------------- §2 / §3 building


def test_make_text_pair_docstring_example():
    assert make_text_pair("answer the question.", ["is it red?", "yes."], human_first=True) == (
        ' \n#instruction: answer the question.\n#context: "human: is it red?"',
        " yes.",
    )


def test_make_src_text_is_raw():
    # Before the double-space replacement and lower-casing.
    assert make_src_text("Do  It.", ["A  b", "C"], human_first=False) == (
        ' \n#instruction: Do  It.\n#context: "agent: A  b human: C"'
    )
    assert make_src_text("x", [], human_first=True, region=R) == (
        f' \n#instruction: x\n#context: ""\n#region: {R}'
    )
    assert make_src_text("x", ["a", "b", "c"], human_first=True) == (
        ' \n#instruction: x\n#context: "human: a agent: b human: c"'
    )


def test_empty_context():
    assert make_text_pair("describe.", ["A Caption"], human_first=False) == (
        ' \n#instruction: describe.\n#context: ""',
        " a caption",
    )
    assert make_text_pair("x", ["a"], human_first=False, region=R) == (
        f' \n#instruction: x\n#context: ""\n#region: {R}',
        " a",
    )


def test_double_space_replacement_is_a_single_pass():
    s, t = make_text_pair(
        "Answer  The Question.", ["Is  it   RED?", "  Yes    it   is.  "], human_first=True
    )
    # two spaces -> one; three -> two; four -> two (one pass of str.replace("  ", " "))
    assert s == ' \n#instruction: answer the question.\n#context: "human: is it  red?"'
    assert t == " yes  it  is."
    # A double space formed at the join of two utterances is replaced too.
    s, t = make_text_pair("x", ["hi ", "  there", "ok"], human_first=False)
    assert s == ' \n#instruction: x\n#context: "agent: hi human:  there"'
    assert t == " ok"


def test_target_is_stripped_then_prefixed_by_one_space():
    assert make_text_pair("x", ["\n  Hello World \t"], human_first=False)[1] == " hello world"
    assert make_text_pair("x", ["q", "   "], human_first=True)[1] == " "


def test_lower_casing_of_everything():
    s, t = make_text_pair(
        "ASK A Question.", ["Is It RED?", "YES, It Is."], human_first=True, region="<BIN_1>"
    )
    assert s == ' \n#instruction: ask a question.\n#context: "human: is it red?"\n#region: <bin_1>'
    assert t == " yes, it is."
    assert s == s.lower() and t == t.lower()


@pytest.mark.parametrize(
    ("n", "agent_first", "human_first"),
    [(0, -1, -1), (1, 0, -1), (2, 0, 0), (3, 1, 0), (4, 1, 1), (5, 2, 1), (6, 2, 2), (7, 3, 2)],
)
def test_max_turn_both_parities(n, agent_first, human_first):
    assert max_turn(n, human_first=False) == agent_first
    assert max_turn(n, human_first=True) == human_first
    # §3 on d = [instruction, u0, ...]: agent-first len(d) // 2 - 1, human-first (len(d)-1)//2-1
    d_len = n + 1
    assert agent_first == d_len // 2 - 1
    assert human_first == (d_len - 1) // 2 - 1


def test_target_index():
    assert [target_index(t, human_first=False) for t in range(4)] == [1, 3, 5, 7]
    assert [target_index(t, human_first=True) for t in range(4)] == [2, 4, 6, 8]


def test_turn_range():
    assert turn_range(6, human_first=False, min_turn=0) == range(0, 3)
    assert turn_range(6, human_first=False, min_turn=None) == range(2, 3)
    assert turn_range(6, human_first=False, min_turn=1) == range(1, 3)
    assert turn_range(6, human_first=True, min_turn=0) == range(0, 3)
    assert turn_range(5, human_first=True, min_turn=0) == range(0, 2)
    assert turn_range(5, human_first=True, min_turn=None) == range(1, 2)
    # min_turn above max_turn: TiO's min(min_turn, max_turn) gives the single last turn.
    assert turn_range(1, human_first=False, min_turn=1) == range(0, 1)
    assert turn_range(2, human_first=False, min_turn=5) == range(0, 1)
    # short dialogs: no valid turn at all
    assert turn_range(0, human_first=False, min_turn=0) == range(0)
    assert turn_range(1, human_first=True, min_turn=0) == range(0)
    assert turn_range(1, human_first=True, min_turn=None) == range(0)
    assert turn_range(0, human_first=True, min_turn=None) == range(0)


def test_make_text_pair_turns():
    utts = ["Q1?", "A1", "Q2?", "A2"]
    assert make_text_pair("i", utts, human_first=False, turn=0) == (src("i", ""), " q1?")
    assert make_text_pair("i", utts, human_first=False, turn=1) == (
        src("i", "agent: q1? human: a1"),
        " q2?",
    )
    # agent-first with 4 utterances: max_turn 1, the last utterance is never a target
    assert make_text_pair("i", utts, human_first=False) == make_text_pair(
        "i", utts, human_first=False, turn=1
    )
    assert make_text_pair("i", utts, human_first=True, turn=0) == (src("i", "human: q1?"), " a1")
    assert make_text_pair("i", utts, human_first=True) == (
        src("i", "human: q1? agent: a1 human: q2?"),
        " a2",
    )


def test_make_text_pair_errors():
    with pytest.raises(RenderError) as exc:
        make_text_pair("i", [], human_first=False)
    assert exc.value.code == "dialog_too_short"
    with pytest.raises(RenderError) as exc:
        make_text_pair("i", ["only one"], human_first=True)
    assert exc.value.code == "dialog_too_short"
    with pytest.raises(RenderError) as exc:
        make_text_pair("i", [], human_first=True, turn=0)
    assert exc.value.code == "dialog_too_short"
    for turn in (-1, 3, 100):
        with pytest.raises(RenderError) as exc:
            make_text_pair("i", ["a", "b", "c", "d", "e", "f"], human_first=True, turn=turn)
        assert exc.value.code == "turn_out_of_range"
    with pytest.raises(RenderError) as exc:
        make_text_pair("i", ["a", "b"], human_first=False, turn=1)
    assert exc.value.code == "turn_out_of_range"
    assert isinstance(exc.value, ValueError)


# --------------------------------------------------------------------------- the spec example


def test_spec_evaluation_log_example_invig_grounding():
    # The flat list is the pairs flattened, first (empty) slot dropped.
    assert INVIG.utterances == tuple(u for p in INVIG_PAIRS for u in p)[1:]
    assert pair("invig_grounding", INVIG, 0, 2) == (
        ' \n#instruction: which region does the context describe?\n#context: "human: a lot of '
        "wine, it looks delicious. agent: yeah, which bottle do you like? human: i like the one "
        'on the far left. agent: is there a sign ...? human: yes."',
        " region: <bin_1> <bin_320> <bin_304> <bin_880>",
    )
    assert list(TASKS["invig_grounding"].turns(INVIG, 0)) == [2]


# --------------------------------------------------------------------------- InViG goldens

INVIG_CTX_ALL = (
    "human: a lot of wine, it looks delicious. agent: yeah, which bottle do you like? "
    "human: i like the one on the far left. agent: is there a sign ...? human: yes."
)


def test_invig_question_goldens():
    task = TASKS["invig_question"]
    assert list(task.turns(INVIG, 0)) == [0, 1]
    assert list(task.turns(INVIG, 1)) == [0, 1]
    i = "ask a question to guess what i want."
    assert pair("invig_question", INVIG, 0, 0) == (
        src(i, "human: a lot of wine, it looks delicious."),
        " yeah, which bottle do you like?",
    )
    assert pair("invig_question", INVIG, 0, 1) == (
        src(
            i,
            "human: a lot of wine, it looks delicious. agent: yeah, which bottle do you like? "
            "human: i like the one on the far left.",
        ),
        " is there a sign ...?",
    )
    assert pair("invig_question", INVIG, 1, 0) == (
        src(STOP, "human: a lot of wine, it looks delicious."),
        " not yet. yeah, which bottle do you like?",
    )
    assert pair("invig_question", INVIG, 1, 1, stop_form="released") == (
        src(
            STOP,
            "human: a lot of wine, it looks delicious. agent: yeah, which bottle do you like? "
            "human: i like the one on the far left.",
        ),
        " not yet. is there a sign ...?",
    )
    assert pair("invig_question", INVIG, 1, 0, stop_form="paper") == (
        src(PAPER, "human: a lot of wine, it looks delicious."),
        " no",
    )
    assert pair("invig_question", INVIG, 1, 1, stop_form="paper")[1] == " no"
    # the non-stop style ignores stop_form
    assert pair("invig_question", INVIG, 0, 1, stop_form="paper") == pair(
        "invig_question", INVIG, 0, 1
    )
    for style in (0, 1):
        with pytest.raises(RenderError) as exc:
            task.render_dialog(INVIG, style, 2)
        assert exc.value.code == "turn_out_of_range"


def test_invig_answer_goldens():
    task = TASKS["invig_answer"]
    assert list(task.turns(INVIG, 0)) == [1, 2]  # agent-first, min_turn 1
    assert list(task.turns(INVIG, 1)) == [0]
    i = "answer the question based on the region."
    assert pair("invig_answer", INVIG, 0, 1) == (
        src(
            i,
            "agent: a lot of wine, it looks delicious. human: yeah, which bottle do you like?",
            R,
        ),
        " i like the one on the far left.",
    )
    assert pair("invig_answer", INVIG, 0, 2) == (
        src(
            i,
            "agent: a lot of wine, it looks delicious. human: yeah, which bottle do you like? "
            "agent: i like the one on the far left. human: is there a sign ...?",
            R,
        ),
        " yes.",
    )
    assert pair("invig_answer", INVIG, 1, 0) == (
        src("state your query about the region.", "", R),
        " a lot of wine, it looks delicious.",
    )
    # neither style is a stop style: stop_form changes nothing
    assert pair("invig_answer", INVIG, 1, 0, stop_form="paper") == pair("invig_answer", INVIG, 1, 0)
    assert pair("invig_answer", INVIG, 0, 2, stop_form="paper") == pair("invig_answer", INVIG, 0, 2)
    with pytest.raises(RenderError) as exc:
        task.render_dialog(INVIG, 0, 3)
    assert exc.value.code == "turn_out_of_range"
    with pytest.raises(RenderError) as exc:
        task.render_dialog(INVIG, 1, 1)
    assert exc.value.code == "turn_out_of_range"


def test_invig_grounding_goldens():
    i = "which region does the context describe?"
    assert list(TASKS["invig_grounding"].turns(INVIG, 1)) == [2]
    assert pair("invig_grounding", INVIG, 0, 2) == (src(i, INVIG_CTX_ALL), f" region: {R}")
    assert pair("invig_grounding", INVIG, 1, 2) == (src(STOP, INVIG_CTX_ALL), f" sure. region: {R}")
    assert pair("invig_grounding", INVIG, 1, 2, stop_form="paper") == (
        src(PAPER, INVIG_CTX_ALL),
        " yes",
    )
    assert pair("invig_grounding", INVIG, 0, 2, stop_form="paper") == pair(
        "invig_grounding", INVIG, 0, 2
    )


# The InViG trim: "ok, got it." is no question, the list is long: the last two are dropped.
TRIM = DialogText(
    ("Get me the Cup.", "which one? the red one?", "the red one.", "ok, got it.", "thanks"), R
)
# Three utterances, the second-to-last without "?": trimmed only for grounding (> 2).
SHORT = DialogText(("bring me the cup.", "this one.", "yes."), R)


def test_invig_flat():
    assert invig_flat(TRIM.utterances, min_len=3) == TRIM.utterances[:3]
    assert invig_flat(TRIM.utterances, min_len=2) == TRIM.utterances[:3]
    assert invig_flat(SHORT.utterances, min_len=3) == SHORT.utterances
    assert invig_flat(SHORT.utterances, min_len=2) == SHORT.utterances[:1]
    assert invig_flat(INVIG.utterances, min_len=2) == INVIG.utterances  # "?" in [-2]
    assert invig_flat(("a", "b"), min_len=2) == ("a", "b")
    assert invig_flat(("a",), min_len=2) == ("a",)
    assert invig_flat((), min_len=3) == ()
    # only one pass: the new second-to-last is not looked at again
    assert invig_flat(("a", "b", "c", "d", "e", "f", "g"), min_len=3) == ("a", "b", "c", "d", "e")


def test_invig_trim_applied_by_every_invig_task():
    assert pair("invig_question", TRIM, 0, 0) == (
        src("ask a question to guess what i want.", "human: get me the cup."),
        " which one? the red one?",
    )
    assert list(TASKS["invig_question"].turns(TRIM, 0)) == [0]
    assert list(TASKS["invig_answer"].turns(TRIM, 0)) == [1]
    assert pair("invig_answer", TRIM, 0, 1) == (
        src(
            "answer the question based on the region.",
            "agent: get me the cup. human: which one? the red one?",
            R,
        ),
        " the red one.",
    )
    assert pair("invig_grounding", TRIM, 0, 1) == (
        src(
            "which region does the context describe?",
            "human: get me the cup. agent: which one? the red one? human: the red one.",
        ),
        f" region: {R}",
    )


def test_invig_trim_length_threshold_differs_for_grounding():
    # question/answer: 3 is not > 3, nothing is dropped
    assert list(TASKS["invig_question"].turns(SHORT, 0)) == [0]
    assert pair("invig_question", SHORT, 0, 0) == (
        src("ask a question to guess what i want.", "human: bring me the cup."),
        " this one.",
    )
    assert pair("invig_answer", SHORT, 0, 1) == (
        src(
            "answer the question based on the region.",
            "agent: bring me the cup. human: this one.",
            R,
        ),
        " yes.",
    )
    # grounding: 3 > 2, the last two are dropped
    assert list(TASKS["invig_grounding"].turns(SHORT, 0)) == [0]
    assert pair("invig_grounding", SHORT, 0, 0) == (
        src("which region does the context describe?", "human: bring me the cup."),
        f" region: {R}",
    )


def test_invig_single_utterance_dialog():
    # TiO's own code would fail on this one (it reads dialog[-2]); the toolkit applies §3.
    one = DialogText(("Give me the Cup.",), R)
    assert list(TASKS["invig_question"].turns(one, 0)) == []
    assert list(TASKS["invig_question"].turns(one, 1)) == []
    with pytest.raises(RenderError) as exc:
        draw_style_and_turn(TASKS["invig_question"], one, random.Random(0))
    assert exc.value.code == "dialog_too_short"
    assert list(TASKS["invig_answer"].turns(one, 0)) == [0]
    assert pair("invig_answer", one, 1, 0) == (
        src("state your query about the region.", "", R),
        " give me the cup.",
    )
    assert pair("invig_grounding", one, 0, 0) == (
        src("which region does the context describe?", "human: give me the cup."),
        f" region: {R}",
    )
    empty = DialogText((), R)
    assert expand(TASKS["invig_answer"], empty) == []
    assert expand(TASKS["invig_question"], empty) == []


def test_lower_casing_in_tasks():
    loud = DialogText(
        ("GET Me The CUP.", "Which ONE?", "The RED One."), "<bin_1> <bin_2> <bin_3> <bin_4>"
    )
    s, t = pair("invig_question", loud, 1, 0)
    assert s == src(STOP, "human: get me the cup.")
    assert t == " not yet. which one?"
    s, t = pair("invig_grounding", loud, 1, 1)
    assert s == src(STOP, "human: get me the cup. agent: which one? human: the red one.")
    assert t == " sure. region: <bin_1> <bin_2> <bin_3> <bin_4>"


# --------------------------------------------------------------------------- GuessWhat goldens

GW_I_Q = "ask a close-ended question to guess what i want."
GW_I_A = "answer the question based on the region with yes or no."
GW_CTX = [
    "",
    "agent: is it a person? human: no",
    "agent: is it a person? human: no agent: is it the red car? human: yes",
]
GW_QUESTIONS = [" is it a person?", " is it the red car?", " the one on the left?"]


def test_guesswhat_question_goldens():
    task = TASKS["guesswhat_question"]
    assert list(task.turns(GW, 0)) == [0, 1, 2]
    assert list(task.turns(GW, 1)) == [0, 1, 2]
    assert pair("guesswhat_question", GW, 0, 0) == (
        ' \n#instruction: ask a close-ended question to guess what i want.\n#context: ""',
        " is it a person?",
    )
    assert pair("guesswhat_question", GW, 0, 1) == (
        " \n#instruction: ask a close-ended question to guess what i want.\n"
        '#context: "agent: is it a person? human: no"',
        " is it the red car?",
    )
    assert pair("guesswhat_question", GW, 0, 2) == (
        " \n#instruction: ask a close-ended question to guess what i want.\n"
        '#context: "agent: is it a person? human: no agent: is it the red car? human: yes"',
        " the one on the left?",
    )
    for turn in range(3):
        assert pair("guesswhat_question", GW, 0, turn) == (
            src(GW_I_Q, GW_CTX[turn]),
            GW_QUESTIONS[turn],
        )
        assert pair("guesswhat_question", GW, 1, turn) == (
            src(STOP, GW_CTX[turn]),
            " not yet." + GW_QUESTIONS[turn],
        )
        assert pair("guesswhat_question", GW, 1, turn, stop_form="paper") == (
            src(PAPER, GW_CTX[turn]),
            " no",
        )
    assert pair("guesswhat_question", GW, 1, 0)[1] == " not yet. is it a person?"
    with pytest.raises(RenderError) as exc:
        task.render_dialog(GW, 0, 3)
    assert exc.value.code == "turn_out_of_range"


def test_guesswhat_answer_goldens():
    task = TASKS["guesswhat_answer"]
    assert list(task.turns(GW, 0)) == [0, 1, 2]
    assert pair("guesswhat_answer", GW, 0, 0) == (
        " \n#instruction: answer the question based on the region with yes or no.\n"
        '#context: "human: is it a person?"\n#region: <bin_1> <bin_320> <bin_304> <bin_880>',
        " no",
    )
    assert pair("guesswhat_answer", GW, 0, 1) == (
        src(GW_I_A, "human: is it a person? agent: no human: is it the red car?", R),
        " yes",
    )
    assert pair("guesswhat_answer", GW, 0, 2) == (
        src(
            GW_I_A,
            "human: is it a person? agent: no human: is it the red car? agent: yes "
            "human: the one on the left?",
            R,
        ),
        " n/a",
    )
    assert pair("guesswhat_answer", GW, 0, 2, stop_form="paper") == pair(
        "guesswhat_answer", GW, 0, 2
    )
    with pytest.raises(RenderError) as exc:
        task.render_dialog(GW, 0, 3)
    assert exc.value.code == "turn_out_of_range"
    with pytest.raises(ValueError, match=r"styles 0\.\.0"):
        task.render_dialog(GW, 1, 0)


def test_guesswhat_grounding_goldens():
    task = TASKS["guesswhat_grounding"]
    assert list(task.turns(GW, 0)) == [3]
    assert list(task.turns(GW, 1)) == [3]
    ctx = (
        "agent: is it a person? human: no agent: is it the red car? human: yes "
        "agent: the one on the left? human: n/a"
    )
    assert pair("guesswhat_grounding", GW, 0, 3) == (
        ' \n#instruction: which region does the context describe?\n#context: "' + ctx + '"',
        " region: <bin_1> <bin_320> <bin_304> <bin_880>",
    )
    assert pair("guesswhat_grounding", GW, 1, 3) == (src(STOP, ctx), f" sure. region: {R}")
    assert pair("guesswhat_grounding", GW, 1, 3, stop_form="released") == (
        src(STOP, ctx),
        " sure. region: <bin_1> <bin_320> <bin_304> <bin_880>",
    )
    assert pair("guesswhat_grounding", GW, 1, 3, stop_form="paper") == (src(PAPER, ctx), " yes")
    # one round only
    one = DialogText(("Is it RED?", "Yes"), R)
    assert pair("guesswhat_grounding", one, 0, 1) == (
        src("which region does the context describe?", "agent: is it red? human: yes"),
        f" region: {R}",
    )
    # no rounds: the region with an empty context (TiO does the same: max_turn 0)
    assert pair("guesswhat_grounding", DialogText((), R), 0, 0) == (
        src("which region does the context describe?", ""),
        f" region: {R}",
    )


def test_grounding_parity_errors():
    odd = DialogText(("is it red?", "yes", "is it big?"), R)  # ends with the agent's question
    for style in (0, 1):
        turns = TASKS["guesswhat_grounding"].turns(odd, style)
        assert list(turns) == [1]
        with pytest.raises(RenderError) as exc:
            TASKS["guesswhat_grounding"].render_dialog(odd, style, turns[0])
        assert exc.value.code == "dialog_parity"
    # human-first grounding: an even flat list ends with the agent
    even = DialogText(("get me the cup.", "which one?", "this?", "is it this one?"), R)
    assert invig_flat(even.utterances, min_len=2) == even.utterances  # "?" in [-2]: no trim
    even_trimmed = DialogText(("get me the cup.", "which one?", "the red one.", "is it red?"), R)
    for dialog in (even, even_trimmed):
        for style in (0, 1):
            turns = TASKS["invig_grounding"].turns(dialog, style)
            assert len(turns) == 1
            with pytest.raises(RenderError) as exc:
                TASKS["invig_grounding"].render_dialog(dialog, style, turns[0])
            assert exc.value.code == "dialog_parity"
            with pytest.raises(RenderError) as exc:
                TASKS["invig_grounding"].render_dialog(dialog, style, turns[0], stop_form="paper")
            assert exc.value.code == "dialog_parity"


def test_bad_style_index():
    for task in GAME_TASKS.values():
        with pytest.raises(ValueError, match=task.name):
            task.turns(GW, len(task.styles))
        with pytest.raises(ValueError):
            task.style(-1)


# --------------------------------------------------------------------------- draws / registry


def test_draw_is_reproducible_with_a_seed():
    for task in GAME_TASKS.values():
        a = random.Random(20240501)
        b = random.Random(20240501)
        draws_a = [draw_style_and_turn(task, GW, a) for _ in range(200)]
        draws_b = [draw_style_and_turn(task, GW, b) for _ in range(200)]
        assert draws_a == draws_b
        for style, turn in draws_a:
            assert turn in task.turns(GW, style)
    c = random.Random(7)
    other = [draw_style_and_turn(TASKS["guesswhat_question"], GW, c) for _ in range(200)]
    d = random.Random(20240501)
    assert other != [draw_style_and_turn(TASKS["guesswhat_question"], GW, d) for _ in range(200)]


def test_draw_respects_a_fixed_style():
    rng = random.Random(3)
    for name in ("guesswhat_question", "invig_answer", "invig_grounding"):
        task = TASKS[name]
        for style in range(len(task.styles)):
            for _ in range(100):
                s, t = draw_style_and_turn(task, INVIG, rng, style=style)
                assert s == style
                assert t in task.turns(INVIG, style)


def test_draw_style_frequencies_near_9_to_1_and_turns_uniform():
    rng = random.Random(12345)
    n = 5000
    draws = [draw_style_and_turn(TASKS["guesswhat_question"], GW, rng) for _ in range(n)]
    styles = Counter(s for s, _ in draws)
    turns = Counter(t for _, t in draws)
    assert set(styles) == {0, 1}
    assert 400 <= styles[1] <= 600  # expected 500, sd ~21
    assert set(turns) == {0, 1, 2}
    assert all(1400 <= turns[t] <= 1934 for t in turns)  # expected 1667 each
    single = [draw_style_and_turn(TASKS["guesswhat_answer"], GW, rng) for _ in range(100)]
    assert {s for s, _ in single} == {0}


def test_draw_too_short():
    with pytest.raises(RenderError) as exc:
        draw_style_and_turn(TASKS["guesswhat_question"], DialogText((), R), random.Random(0))
    assert exc.value.code == "dialog_too_short"
    with pytest.raises(RenderError) as exc:
        draw_style_and_turn(
            TASKS["guesswhat_answer"], DialogText(("q?",), R), random.Random(0), style=0
        )
    assert exc.value.code == "dialog_too_short"


def test_expand_lists_every_style_and_turn_once():
    assert expand(TASKS["guesswhat_question"], GW) == [
        (0, 0),
        (0, 1),
        (0, 2),
        (1, 0),
        (1, 1),
        (1, 2),
    ]
    assert expand(TASKS["guesswhat_question"], GW, style=1) == [(1, 0), (1, 1), (1, 2)]
    assert expand(TASKS["guesswhat_answer"], GW) == [(0, 0), (0, 1), (0, 2)]
    assert expand(TASKS["guesswhat_grounding"], GW) == [(0, 3), (1, 3)]
    assert expand(TASKS["invig_question"], INVIG) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert expand(TASKS["invig_answer"], INVIG) == [(0, 1), (0, 2), (1, 0)]
    assert expand(TASKS["invig_grounding"], INVIG) == [(0, 2), (1, 2)]
    assert expand(TASKS["invig_grounding"], INVIG, style=0) == [(0, 2)]
    for task in GAME_TASKS.values():
        for dialog in (GW, INVIG, TRIM, SHORT):
            pairs = expand(task, dialog)
            assert len(pairs) == len(set(pairs))
            assert pairs == [(s, t) for s in range(len(task.styles)) for t in task.turns(dialog, s)]


def test_get_task():
    for name, task in GAME_TASKS.items():
        assert get_task(name) is task
    with pytest.raises(UnknownNameError) as exc:
        get_task("guesswhat_caption")
    message = str(exc.value)
    assert "guesswhat_caption" in message
    for name in GAME_TASKS:
        assert name in message
    assert isinstance(exc.value, KeyError)


# --------------------------------------------------------------------------- TiO reference
#
# A literal transcription of TiO's data preparation, independent of tio_data.prompts.


def ref_make_text_pair(dialog, turn, src_sbbox=None, human_first=False):
    """TiO's make_text_pair with the random turn supplied; dialog[0] is the instruction."""
    speakers = ["human", "agent"] if human_first else ["agent", "human"]
    i = turn * 2 + 2 if human_first else turn * 2 + 1
    instruction = dialog[0]
    context = dialog[1:i]
    tgt_text = dialog[i]
    context = " ".join([f"{speakers[k % 2]}: {c}" for k, c in enumerate(context)])
    src_text = f' \n#instruction: {instruction}\n#context: "{context}"'
    if src_sbbox is not None:
        src_text = src_text + f"\n#region: {src_sbbox}"
    src_text = src_text.replace("  ", " ")
    tgt_text = (" " + tgt_text.strip()).replace("  ", " ")
    return src_text, tgt_text


def ref_turns(dialog, min_turn, human_first):
    """TiO's max_turn and the range random.randint draws from ([max_turn] if min_turn is None)."""
    max_t = (len(dialog) - 1) // 2 - 1 if human_first else len(dialog) // 2 - 1
    if min_turn is None:
        return max_t, [max_t]
    return max_t, list(range(min(min_turn, max_t), max_t + 1))


def ref_flatten(task, pairs):
    flat = [j for p in pairs for j in p]
    return flat[1:] if task.startswith("invig") else flat


def ref_candidates(task, dialog, sbbox):
    """Per style: (dialog with the instruction at 0, min_turn, src_sbbox, human_first, prefix)."""
    dialog = list(dialog)
    gq = "ask a close-ended question to guess what i want."
    if task == "guesswhat_question":
        return [([gq, *dialog], 0, None, False, ""), ([STOP, *dialog], 0, None, False, " not yet.")]
    if task == "guesswhat_answer":
        return [([GW_I_A, *dialog], 0, sbbox, True, "")]
    if task == "guesswhat_grounding":
        g = "which region does the context describe?"
        return [
            ([g, *dialog, f" region: {sbbox}"], None, None, False, ""),
            ([STOP, *dialog, f" region: {sbbox}"], None, None, False, " sure."),
        ]
    if task == "invig_question":
        if "?" not in dialog[-2] and len(dialog) > 3:
            dialog = dialog[:-2]
        q = "ask a question to guess what i want."
        return [([q, *dialog], 0, None, True, ""), ([STOP, *dialog], 0, None, True, " not yet.")]
    if task == "invig_answer":
        if "?" not in dialog[-2] and len(dialog) > 3:
            dialog = dialog[:-2]
        return [
            (["answer the question based on the region.", *dialog], 1, sbbox, False, ""),
            (["state your query about the region.", dialog[0]], 0, sbbox, False, ""),
        ]
    if task == "invig_grounding":
        if "?" not in dialog[-2] and len(dialog) > 2:
            dialog = dialog[:-2]
        g = "which region does the context describe?"
        return [
            ([g, *dialog, f" region: {sbbox}"], None, None, True, ""),
            ([STOP, *dialog, f" region: {sbbox}"], None, None, True, " sure."),
        ]
    raise AssertionError(task)


def ref_render(candidate, turn):
    d, _, sbbox, human_first, prefix = candidate
    s, t = ref_make_text_pair(d, turn, src_sbbox=sbbox, human_first=human_first)
    s, t = s.lower(), t.lower()
    return s, (prefix + t if prefix else t)


def compare_with_reference(task_name, flat, sbbox):
    """Every style and valid turn of one task on one flat dialog; returns #renderings checked."""
    task = TASKS[task_name]
    dialog = DialogText(tuple(flat), sbbox)
    try:
        candidates = ref_candidates(task_name, flat, sbbox)
    except IndexError:  # TiO's InViG trim reads dialog[-2]: undefined below two utterances
        return 0
    assert len(candidates) == len(task.styles)
    checked = 0
    expected_expand = []
    for style, cand in enumerate(candidates):
        d, min_turn, _, human_first, prefix = cand
        max_t, turns = ref_turns(d, min_turn, human_first)
        project_turns = task.turns(dialog, style)
        if max_t < 0:  # TiO would index the instruction or wrap around; the toolkit refuses
            assert list(project_turns) == []
            with pytest.raises(RenderError):
                task.render_dialog(dialog, style, 0)
            continue
        assert list(project_turns) == turns
        expected_expand += [(style, t) for t in turns]
        for turn in turns:
            grounding = min_turn is None
            if grounding and turn * 2 + (2 if human_first else 1) != len(d) - 1:
                # TiO's target would be an utterance, not the region: detected, not emitted
                for form in ("released", "paper"):
                    with pytest.raises(RenderError) as exc:
                        task.render_dialog(dialog, style, turn, stop_form=form)
                    assert exc.value.code == "dialog_parity"
                continue
            expected = ref_render(cand, turn)
            r = task.render_dialog(dialog, style, turn)
            assert (r.src_text, r.tgt_text) == expected
            assert (r.style.index, r.turn) == (style, turn)
            paper = task.render_dialog(dialog, style, turn, stop_form="paper")
            if prefix:  # the paper's stop question: same context, yes/no target
                assert paper.src_text == expected[0].replace(
                    f"#instruction: {STOP}", f"#instruction: {PAPER}", 1
                )
                assert paper.tgt_text == (" yes" if grounding else " no")
            else:
                assert (paper.src_text, paper.tgt_text) == expected
            checked += 1
    assert expand(task, dialog) == expected_expand
    return checked


_pieces = st.sampled_from(
    [
        "a",
        "Red",
        "CUP",
        "is it",
        "?",
        "the",
        "One.",
        " ",
        "  ",
        "   ",
        "Yes",
        "no",
        "N/A",
        "left?",
        "İ",
        "é",
        "\t",
        "\n",
        ",",
        "...",
        '"',
        "region:",
        "ß",
    ]
)
_text = st.lists(_pieces, max_size=6).map("".join)
_region = st.tuples(*[st.integers(0, 999)] * 4).map(bins_to_tokens)
_gw_pairs = st.lists(st.tuples(_text, _text), min_size=0, max_size=5)
_invig_pairs = st.builds(
    lambda first, rest: [["", first], *rest],
    _text,
    st.lists(st.lists(_text, min_size=2, max_size=2), max_size=5),
)

SETTINGS = settings(derandomize=True, deadline=None, max_examples=250)


@pytest.mark.slow
@SETTINGS
@given(_gw_pairs, _invig_pairs, _region)
def test_renderers_match_tio_reference_on_pairs(gw_pairs, invig_pairs, sbbox):
    for name in ("guesswhat_question", "guesswhat_answer", "guesswhat_grounding"):
        compare_with_reference(name, ref_flatten(name, gw_pairs), sbbox)
    for name in ("invig_question", "invig_answer", "invig_grounding"):
        compare_with_reference(name, ref_flatten(name, invig_pairs), sbbox)


@pytest.mark.slow
@SETTINGS
@given(st.lists(_text, max_size=9), _region)
def test_renderers_match_tio_reference_on_any_flat_list(flat, sbbox):
    # Any length and parity, including the ones that end with the wrong speaker.
    for name in GAME_TASKS:
        compare_with_reference(name, flat, sbbox)


def test_reference_comparison_covers_every_task_style_and_parity():
    # A deterministic sweep, so the comparison provably runs on every task, style and turn.
    rng = random.Random(99)
    words = ["Is it RED?", "yes", "no  way", "the   left one.", "OK", "which?", ""]
    checked = Counter()
    for n in range(0, 10):
        for _ in range(3):
            flat = [rng.choice(words) for _ in range(n)]
            for name in GAME_TASKS:
                checked[name] += compare_with_reference(name, flat, R)
    assert all(checked[name] > 20 for name in GAME_TASKS), checked
