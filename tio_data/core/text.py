"""What text is admitted into a prompt: one rule set for every free-text field.

Every utterance, referring expression, caption and category name goes through
:func:`clean_text` before it reaches the renderer. The renderer puts ``#instruction:``,
``#context:`` and ``#region:`` on their own lines and TiO reads ``<bin_N>`` as boxes, so
a source string must not be able to open a line or spell a box. :func:`safe_detail` is
the other direction: any string made safe for a reject's ``detail``.
"""

from __future__ import annotations

import re
import unicodedata
from collections import Counter

LINE_BREAK_COUNTER = "text_normalized/line_break"
CONTROL_COUNTER = "text_normalized/control_removed"

# Rule 3: CRLF first so that the pair becomes one space, then each single break or tab.
_LINE_BREAK_RE = re.compile("\r\n|[\n\r\t\v\f\x85\u2028\u2029]")
# Rule 4: C0 minus \t \n \v \f \r, DEL, C1 minus NEL (U+0085).
_CONTROL_RE = re.compile("[\x00-\x08\x0e-\x1f\x7f\x80-\x84\x86-\x9f]")
_SURROGATE_RE = re.compile("[\ud800-\udfff]")
_ASCII_CONTROL_RE = re.compile("[\x00-\x1f\x7f]")  # every ASCII character rules 3-4 touch
# Rule 5: \d as in TiO's lenient reader (Unicode digits: int() accepts them too).
_LOCATION_TOKEN_RE = re.compile(r"<bin_\d+>")

# safe_detail: what is escaped (controls, separators that break lines, surrogates).
_UNSAFE_DETAIL_RE = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029\ud800-\udfff]")
_SHORT_ESCAPES = {"\n": "\\n", "\r": "\\r", "\t": "\\t"}


class TextError(ValueError):
    """A text that cannot go into a prompt. ``code`` is a stable reject reason."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


def clean_text(value: object, *, field: str, counters: Counter[str]) -> str:
    """``value`` as it may appear in a prompt, or :class:`TextError`. ``field`` names the
    text in messages (``"utterance 3"``, ``"category"``); ``counters`` receives the
    ``text_normalized/*`` counts (+1 per text changed). The rules, in the order applied:

    1. **Not a string** -> rejected, ``record_invalid`` (``"{field} must be a string, got
       int"``). A number or null where text belongs is a schema drift of the source, not
       text to render (``str(3)`` would silently become an utterance).
    2. **Lone surrogates** (a JSON ``"\\ud800"`` decodes to a ``str`` that has no UTF-8
       encoding) -> rejected, ``text_invalid``. Such a string cannot be written to a shard,
       a tokenizer or a JSON file (pydantic's ``model_dump_json`` raises on it), and there is
       no character to replace it with that would be the source's text.
    3. **Line breaks and tabs** -> one space each: ``\\n``, ``\\r``, ``\\r\\n`` (one space for
       the pair), ``\\v``, ``\\f``, U+0085 (NEL), U+2028 (line separator), U+2029 (paragraph
       separator) and ``\\t``. Counted once per text changed as ``text_normalized/line_break``.
       After this, ``#region:`` or ``#context:`` can only start a line where the renderer puts
       one. A space (not nothing) keeps the words on either side apart; runs of spaces are
       not collapsed, TiO's own single-pass ``"  "`` -> ``" "`` replacement applies later as
       to any text.
    4. **Other control characters are removed**: C0 (U+0000-U+001F except those of rule 3),
       DEL (U+007F) and C1 (U+0080-U+009F except U+0085). Counted once per text changed as
       ``text_normalized/control_removed``. Removed rather than rejected: they are invisible,
       carry no words (NUL padding, terminal escapes, mojibake of a Windows-1252 round trip),
       and rejecting would drop a whole dialog for a byte nobody can see; removing them
       cannot open a line (rule 3 ran first) and the location-token check below runs on the
       result, so removal cannot assemble a token either (``"<bin\\x00_5>"`` is rejected).
    5. **Location tokens** -> rejected, ``text_has_location_token``: any ``<bin_N>`` (``N`` one
       or more digits, any value) in the text *as TiO will see it*. TiO lower-cases the whole
       prompt, so ``<BIN_5>`` and ``<Bin_12>`` become real tokens; the check runs on
       ``text.lower()`` (exactly TiO's operation; ``str.lower`` maps no non-ASCII character
       onto ``b``, ``i``, ``n``, ``_``, ``<``, ``>`` or a digit, so nothing else becomes one
       by lower-casing). For non-ASCII text the check also runs on its NFKC form
       (``＜ｂｉｎ＿５＞`` in full-width letters): whether TiO's tokenizer normalizes text
       before matching its added tokens is not known here, and such spellings do not occur in
       natural text, so rejecting them costs nothing. TiO's double-space replacement cannot
       create a token (it never removes the last space between two characters), and the
       renderer always puts a space, quote or colon between two fields, so a token cannot
       straddle fields. Bins outside 0..999 and leading zeros (``<bin_1500>``, ``<bin_007>``)
       are rejected too: they are not in TiO's vocabulary, but TiO's lenient reader (and
       :func:`tio_data.core.boxes.parse_tokens` with ``strict=False``) reads them as boxes.
    6. **Everything else is kept as is**: no Unicode normalization, no case change, no
       stripping beyond what the callers do (emptiness is the caller's check, e.g.
       ``utterance_empty``), format characters such as zero-width joiners kept (they are
       part of emoji and of some scripts). Normal text comes out byte-identical to the input,
       so prompts stay byte-identical to TiO's.
    """
    if not isinstance(value, str):
        raise TextError("record_invalid", f"{field} must be a string, got {type(value).__name__}")
    if value.isascii() and _ASCII_CONTROL_RE.search(value) is None:
        # the common case, the same result: no surrogate, nothing rules 3-4 change, and
        # a location token needs a "<"
        if "<" in value:
            _check_location_tokens(value, field)
        return value
    _check_surrogates(value, field)
    text = _normalize(value, counters)
    _check_location_tokens(text, field)
    return text


def _check_surrogates(text: str, field: str) -> None:
    m = _SURROGATE_RE.search(text)
    if m is not None:
        raise TextError(
            "text_invalid",
            f"{field} has a lone surrogate U+{ord(m.group()):04X} at offset {m.start()} "
            f"(not encodable as UTF-8): {safe_detail(text, 80)}",
        )


def _normalize(text: str, counters: Counter[str]) -> str:
    """Rules 3 and 4. Line breaks before controls: both sets are disjoint, but the order
    documents that nothing removed can leave a break behind."""
    spaced = _LINE_BREAK_RE.sub(" ", text)
    if spaced != text:
        counters[LINE_BREAK_COUNTER] += 1
    cleaned = _CONTROL_RE.sub("", spaced)
    if cleaned != spaced:
        counters[CONTROL_COUNTER] += 1
    return cleaned


def _check_location_tokens(text: str, field: str) -> None:
    forms = [text.lower()]
    if not text.isascii():  # NFKC is the identity on ASCII
        forms.append(unicodedata.normalize("NFKC", text).lower())
    for form in forms:
        m = _LOCATION_TOKEN_RE.search(form)
        if m is not None:
            raise TextError(
                "text_has_location_token",
                f"{field} contains a location token {safe_detail(m.group(), 40)} "
                f"(TiO would read it as a box): {safe_detail(text, 80)}",
            )


def safe_detail(text: str, max_chars: int = 300) -> str:
    """``text`` made safe for a reject's ``detail``/``record_id``: always encodable as
    UTF-8 and on one line, at most ``max_chars`` characters plus a length note.

    Lone surrogates become ``\\udXXX`` (backslashreplace; pydantic's ``model_dump_json``
    raises ``PydanticSerializationError`` on them, which would lose the whole reject),
    control characters and U+2028/U+2029 become ``\\n``, ``\\xNN`` or ``\\uNNNN`` so a
    reject stays one readable line. Longer results are cut at a character boundary and
    end with ``"… (N chars)"``, N the length of the input. For display only: the escaping
    is not reversible (a literal backslash is not escaped).
    """
    if not _UNSAFE_DETAIL_RE.search(text) and len(text) <= max_chars:
        return text
    out: list[str] = []
    used = 0
    for ch in text:
        piece = _escape_char(ch)
        if used + len(piece) > max_chars:
            out.append(f"… ({len(text)} chars)")
            break
        out.append(piece)
        used += len(piece)
    return "".join(out)


def _escape_char(ch: str) -> str:
    if not _UNSAFE_DETAIL_RE.match(ch):
        return ch
    if ch in _SHORT_ESCAPES:
        return _SHORT_ESCAPES[ch]
    code = ord(ch)
    return f"\\x{code:02x}" if code <= 0xFF else f"\\u{code:04x}"
