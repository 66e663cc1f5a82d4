"""Keys and uids are injective (schema.safe_key_part): two record ids never share a key,
and the key of a normal id is the id itself."""

from __future__ import annotations

import hashlib
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tio_data.core.schema import GroundingGame, safe_key_part

SETTINGS = settings(derandomize=True, deadline=None, max_examples=300)
KEY_RE = re.compile(r"^[A-Za-z0-9_-]+$")

EXAMPLES = [
    "a.b",
    "a-b",
    "a/b",
    "a b",
    "a_b",
    "ab",
    "a--b",
    "a..b",
    "日本",
    "中国",
    "",
    "x",
    "-",
    "-a",
    "a-",
    "\ud800",
    "\udc00",
    "a\ud800",
    "a-b-h4eb68d4d2828008e",  # the hashed form of "a.b", given raw
    "x-he83335cfe1549b3a",  # the hashed form of "日本", given raw
]


def test_examples_all_differ_and_are_safe() -> None:
    keys = [safe_key_part(r) for r in EXAMPLES]
    assert len(set(keys)) == len(EXAMPLES), keys
    assert all(KEY_RE.match(k) for k in keys)


@pytest.mark.parametrize(
    "raw", ["a-b", "255", "a_b", "a--b", "COCO_train2014_000000123", "abc_DEF-9", "x", "_"]
)
def test_safe_ids_are_unchanged(raw: str) -> None:
    assert safe_key_part(raw) == raw


def test_hashed_form_is_stable() -> None:
    # Golden values: a key must not move between versions of the toolkit.
    assert safe_key_part("a.b") == "a-b-h4eb68d4d2828008e"
    assert safe_key_part("日本") == "x-he83335cfe1549b3a"
    assert safe_key_part("-a") == "a-h58483cd46c04b37e"
    digest = hashlib.blake2b(b"a.b", digest_size=8).hexdigest()
    assert safe_key_part("a.b") == f"a-b-h{digest}"


def test_non_strings_use_their_str() -> None:
    assert safe_key_part(255) == "255"
    assert safe_key_part(1.5) == safe_key_part("1.5")


def test_a_hashed_form_given_raw_is_hashed_again() -> None:
    hashed = safe_key_part("a.b")
    assert safe_key_part(hashed) != hashed
    assert safe_key_part(hashed).startswith(hashed + "-h")
    # only the exact marker (lowercase hex, 16 digits) is reserved
    for raw in ("a-b-H4EB68D4D2828008E", "a-b-h4eb68d4d2828008", "a-b-h4eb68d4d2828008ex"):
        assert safe_key_part(raw) == raw


def test_lone_surrogate_does_not_crash() -> None:
    key = safe_key_part("id\ud800")
    assert KEY_RE.match(key) and key.startswith("id-h")
    assert key != safe_key_part("id\\ud800")  # hashed with surrogatepass, not backslashes


def test_uid_differs_for_ids_that_differ_only_in_unsafe_characters() -> None:
    def uid(record_id: str) -> str:
        game = GroundingGame.model_construct(source="invig", split="train", record_id=record_id)
        return game.uid

    assert uid("255") == "invig_train_255"
    uids = {uid(r) for r in ("a.b", "a-b", "a/b", "a b", "日本", "中国")}
    assert len(uids) == 6


# --------------------------------------------------------------------------- properties

# ids near the edge: mostly safe characters and the ones that map to "-", plus any text
_near = st.text(alphabet="ab-_. /\u65e5", max_size=8)
_any = st.text(alphabet=st.one_of(st.characters(), st.characters(categories=["Cs"])), max_size=12)
_ids = st.one_of(_near, _any)


@SETTINGS
@given(_ids, _ids)
def test_distinct_ids_give_distinct_key_parts(a: str, b: str) -> None:
    ka, kb = safe_key_part(a), safe_key_part(b)
    assert KEY_RE.match(ka) and KEY_RE.match(kb)
    assert (ka == kb) == (a == b)


@SETTINGS
@given(_ids)
def test_hashed_forms_given_raw_do_not_collide(raw: str) -> None:
    key = safe_key_part(raw)
    # the key itself, read as another raw id, never maps back onto the same key unless
    # it is that raw id (safe ids are fixed points, hashed forms move on)
    assert (safe_key_part(key) == key) == (key == raw)


@settings(derandomize=True, deadline=None, max_examples=50)
@given(st.lists(_ids, unique=True, max_size=50))
def test_a_set_of_ids_keeps_its_size(ids: list[str]) -> None:
    assert len({safe_key_part(i) for i in ids}) == len(ids)
