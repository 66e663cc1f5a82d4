"""What text is admitted into a prompt (tio_data.core.text): the rules of clean_text, one test
each, and safe_detail's guarantee that a reject can always be written as JSON."""

from __future__ import annotations

import json
import re
from collections import Counter

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel
from pydantic_core import PydanticSerializationError

from tio_data.core.text import (
    CONTROL_COUNTER,
    LINE_BREAK_COUNTER,
    TextError,
    clean_text,
    safe_detail,
)
from tio_data.prompts import make_text_pair

SETTINGS = settings(derandomize=True, deadline=None, max_examples=200)

LINE_BREAKS = ["\n", "\r", "\r\n", "\v", "\f", "\x85", "\u2028", "\u2029", "\t"]
CONTROLS = ["\x00", "\x01", "\x08", "\x0e", "\x1b", "\x1c", "\x1f", "\x7f", "\x80", "\x9f"]


def clean(value: object, counters: Counter[str] | None = None) -> str:
    return clean_text(
        value, field="utterance", counters=Counter() if counters is None else counters
    )


def code_of(value: object) -> str:
    with pytest.raises(TextError) as exc:
        clean(value)
    assert isinstance(exc.value, ValueError)
    return exc.value.code


# --------------------------------------------------------------------------- rule 1: type


@pytest.mark.parametrize(
    ("value", "type_name"),
    [(3, "int"), (None, "NoneType"), (True, "bool"), (b"yes", "bytes"), (["a"], "list")],
)
def test_not_a_string_is_record_invalid(value: object, type_name: str) -> None:
    with pytest.raises(TextError, match=f"^caption must be a string, got {type_name}$") as exc:
        clean_text(value, field="caption", counters=Counter())
    assert exc.value.code == "record_invalid"


# --------------------------------------------------------------------------- rule 2: surrogates


def test_lone_surrogate_is_text_invalid() -> None:
    text = json.loads('"is it \\ud800 red?"')  # what a JSON source can decode to
    with pytest.raises(UnicodeEncodeError):
        text.encode("utf-8")
    with pytest.raises(TextError, match="U\\+D800 at offset 6") as exc:
        clean(text)
    assert exc.value.code == "text_invalid"
    assert code_of("\udfff") == "text_invalid"
    str(exc.value).encode("utf-8")  # the message itself is safe


def test_surrogate_pair_in_json_is_a_normal_character() -> None:
    assert clean(json.loads('"\\ud83d\\ude00"')) == "\U0001f600"


# --------------------------------------------------------------------------- rule 3: line breaks


@pytest.mark.parametrize("brk", LINE_BREAKS)
def test_each_line_break_and_tab_becomes_one_space(brk: str) -> None:
    counters: Counter[str] = Counter()
    assert clean(f"is it{brk}red?", counters) == "is it red?"
    assert counters == Counter({LINE_BREAK_COUNTER: 1})


def test_crlf_is_one_space_and_the_count_is_per_text() -> None:
    counters: Counter[str] = Counter()
    assert clean("a\r\nb\n\nc\r\n\r\nd\n", counters) == "a b  c  d "
    assert counters[LINE_BREAK_COUNTER] == 1
    clean("one\ntwo", counters)
    assert counters[LINE_BREAK_COUNTER] == 2


def test_region_marker_cannot_start_a_line() -> None:
    text = clean('red."\n#region: the left one')
    assert text == 'red." #region: the left one'
    src, _ = make_text_pair("answer the question.", [text, "yes."], human_first=True)
    assert [line.split(":")[0] for line in src.splitlines()] == [" ", "#instruction", "#context"]


# --------------------------------------------------------------------------- rule 4: controls


@pytest.mark.parametrize("ctl", CONTROLS)
def test_control_characters_are_removed(ctl: str) -> None:
    counters: Counter[str] = Counter()
    assert clean(f"is it{ctl} red?", counters) == "is it red?"
    assert counters == Counter({CONTROL_COUNTER: 1})


def test_both_counters_once_per_text() -> None:
    counters: Counter[str] = Counter()
    assert clean("\x1b[31mred\x1b[0m\nyes\x00\x00\r\n", counters) == "[31mred[0m yes "
    assert counters == Counter({LINE_BREAK_COUNTER: 1, CONTROL_COUNTER: 1})


# --------------------------------------------------------------------------- rule 5: tokens


@pytest.mark.parametrize(
    "text",
    [
        "<bin_5>",
        "the one at <bin_1> <bin_2> <bin_3> <bin_4>",
        "<BIN_5>",  # TiO lower-cases the prompt: a real token
        "<Bin_12>",
        "<bin_1500>",  # not in the vocabulary, but TiO's lenient reader reads it
        "<bin_007>",
        "x<bin_0>y",
        "<bin\x00_5>",  # the removed NUL would assemble a token
        "<b\x7fin_5>",
        "＜ｂｉｎ＿５＞",  # full-width: a token under NFKC
        "<ＢＩＮ_5>",
    ],
)
def test_location_tokens_are_rejected(text: str) -> None:
    with pytest.raises(TextError, match="location token") as exc:
        clean(text)
    assert exc.value.code == "text_has_location_token"


@pytest.mark.parametrize(
    "text",
    [
        "<bin_>",
        "<bin_x>",
        "bin_5",
        "< bin_5 >",
        "<bin _5>",
        "<bin\n_5>",  # the break becomes a space: no token
        "<bın_5>",  # dotless i: lower() keeps it, not a token
        "<bİn_5>",  # lower() gives 'i' + U+0307: not a token
        "<bin-5>",
        "<region_5>",
    ],
)
def test_near_tokens_are_kept(text: str) -> None:
    assert clean(text) == text.replace("\n", " ")


def test_no_token_after_tio_processing() -> None:
    # TiO's double-space replacement runs on the whole prompt; a cleaned text cannot make
    # it produce a token.
    text = clean("<bin  _5>  <bin_ 5>")
    src, _ = make_text_pair("answer the question.", [text, "yes."], human_first=True)
    assert not re.search(r"<bin_\d+>", src)


# --------------------------------------------------------------------------- rule 6: kept as is


@pytest.mark.parametrize(
    "text",
    [
        "is it the red one?",
        "  leading and trailing  ",
        "two  spaces",
        'a "quoted" word, #region: inline',
        "café",  # precomposed
        "cafe\u0301",  # decomposed: not normalized
        "non\u00a0breaking",
        "\U0001f469\u200d\U0001f4bb",  # ZWJ emoji sequence
        "日本語のテキスト",
        "",
    ],
)
def test_normal_text_is_unchanged(text: str) -> None:
    counters: Counter[str] = Counter()
    assert clean(text, counters) == text
    assert not counters


# --------------------------------------------------------------------------- properties

# every code point; surrogates (excluded by st.characters() by default) drawn on purpose
_any_text = st.text(
    alphabet=st.one_of(st.characters(), st.characters(categories=["Cs"]), st.sampled_from("\r\n")),
    max_size=40,
)
_tokenish = st.text(alphabet="<>bBiInN_05 \n\x00\u2028", max_size=20)


@SETTINGS
@given(st.one_of(_any_text, _tokenish))
def test_clean_text_output_is_safe_and_idempotent(text: str) -> None:
    try:
        out = clean(text)
    except TextError as err:
        assert err.code in {"text_invalid", "text_has_location_token"}
        return
    out.encode("utf-8")
    assert len(out.splitlines()) <= 1
    assert not re.search("[\x00-\x1f\x7f-\x9f\u2028\u2029]", out)
    assert not re.search(r"<bin_\d+>", out.lower())
    counters: Counter[str] = Counter()
    assert clean(out, counters) == out
    assert not counters


# --------------------------------------------------------------------------- safe_detail


class _Detail(BaseModel):
    detail: str


def test_pydantic_raises_on_a_lone_surrogate() -> None:
    # Why safe_detail exists: pydantic 2 accepts the str but cannot serialize it.
    with pytest.raises(PydanticSerializationError):
        _Detail(detail="a\ud800b").model_dump_json()


def test_safe_detail_escapes_surrogates_and_controls() -> None:
    assert safe_detail("a\ud800b") == "a\\ud800b"
    assert safe_detail("a\udc01") == "a\\udc01"
    assert safe_detail("x\ny\r\tz") == "x\\ny\\r\\tz"
    assert safe_detail("\x00\x1b\x7f\x85\u2028") == "\\x00\\x1b\\x7f\\x85\\u2028"
    assert safe_detail("日本 ok") == "日本 ok"
    assert json.loads(_Detail(detail=safe_detail("a\ud800b")).model_dump_json()) == {
        "detail": "a\\ud800b"
    }


def test_safe_detail_truncates_with_length() -> None:
    assert safe_detail("abcdef", max_chars=6) == "abcdef"
    assert safe_detail("abcdefg", max_chars=6) == "abcdef… (7 chars)"
    # an escape is never cut in half
    assert safe_detail("abcde\x00", max_chars=6) == "abcde… (6 chars)"
    long = "x" * 1000
    assert safe_detail(long) == "x" * 300 + "… (1000 chars)"


@SETTINGS
@given(_any_text, st.integers(1, 30))
def test_safe_detail_always_serializes(text: str, max_chars: int) -> None:
    out = safe_detail(text, max_chars)
    out.encode("utf-8")
    assert len(out.splitlines()) <= 1
    assert len(out) <= max_chars + len(f"… ({len(text)} chars)")
    _Detail(detail=out).model_dump_json()


@SETTINGS
@given(st.text(alphabet=st.sampled_from("ab <>_BIN0159\t\r\n\x00\x7f\x1b"), max_size=24))
@example("<BIN_12> left")
@example("a\r\nb\x00<bin_3>")
@example("plain words")
def test_the_ascii_fast_path_gives_what_the_rules_give(value: str) -> None:
    """ASCII text skips rules 2-4 when it has no control character: the same text, the
    same counters and the same verdict on location tokens as the rules applied in turn."""
    from tio_data.core import text as text_module

    fast: Counter[str] = Counter()
    slow: Counter[str] = Counter()
    try:
        got: str | None = clean_text(value, field="f", counters=fast)
    except TextError as err:
        got = err.code
    try:
        text_module._check_surrogates(value, "f")
        expected: str | None = text_module._normalize(value, slow)
        text_module._check_location_tokens(expected, "f")
    except TextError as err:
        expected = err.code
    assert got == expected and fast == slow
