"""TiO's tokenizer rebuilt with ``tokenizers`` (every reference case of
``../shared/fixtures/tokenizer_cases.json``), truncation as TiO's collator does it, the
over-limit policy on crafted over-long samples, and the statistics (merge, JSON,
determinism). The tokenizer files are the shared fixture, read in place; without it the
tests that need it are skipped (never downloaded)."""

from __future__ import annotations

import json
import random
import re
import shutil
from pathlib import Path
from typing import Any

import pytest
from pydantic import ValidationError

from tio_data.core.token_lengths import (
    HISTOGRAM_EDGES,
    TIO_MAX_SOURCE,
    TIO_MAX_TARGET,
    TokenCounter,
    TokenizerError,
    TokensSpec,
    TokenStats,
    TokenVerdict,
    apply_policy,
    folder_sha256,
    load_tio_tokenizer,
    resolve_tokenizer,
)
from tio_data.io.files import dumps

FIXTURES = Path(__file__).resolve().parents[2] / "shared" / "fixtures"
TOKENIZER = FIXTURES / "tio-tokenizer"
CASES_FILE = FIXTURES / "tokenizer_cases.json"


def _cases() -> dict[str, Any]:
    if not CASES_FILE.is_file():
        return {"cases": []}
    return json.loads(CASES_FILE.read_text())


CASES = _cases()


@pytest.fixture(scope="module")
def counter() -> TokenCounter:
    if not (TOKENIZER / "vocab.json").is_file():
        pytest.skip(f"TiO's tokenizer fixture not found at {TOKENIZER} (shared fixtures absent)")
    return TokenCounter.for_folder(TOKENIZER)


def _needs_cases() -> None:
    if not CASES["cases"]:
        pytest.skip(f"tokenizer cases not found at {CASES_FILE} (shared fixtures absent)")


# ---- the tokenizer reproduces the reference


@pytest.mark.parametrize("i", range(len(CASES["cases"]) or 1))
def test_every_reference_case(counter: TokenCounter, i: int) -> None:
    _needs_cases()
    case = CASES["cases"][i]
    ids = counter.ids(case["text"])
    assert ids == case["input_ids"]
    assert counter.ids(case["text"], special=False) == case["input_ids_no_special"]
    assert [counter.token(t) for t in ids] == case["tokens"]
    assert counter.lengths([case["text"]]) == [len(case["input_ids"])]


def test_reference_is_transformers_4_30_not_newer(counter: TokenCounter) -> None:
    """Where transformers 4.36 keeps the spaces around location tokens, ours follows the
    release TiO trained with (4.30.2)."""
    _needs_cases()
    newer = [c for c in CASES["cases"] if "input_ids_transformers_4_36_2_NOT_REFERENCE" in c]
    assert len(newer) >= 5
    for case in newer:
        ours = counter.ids(case["text"])
        assert ours == case["input_ids"] != case["input_ids_transformers_4_36_2_NOT_REFERENCE"]


def test_vocabulary_and_special_ids(counter: TokenCounter) -> None:
    _needs_cases()
    assert counter.vocab_size == CASES["len_tokenizer"] == 59_457
    specials = CASES["special_ids"]
    for name, content in (("bos", "<s>"), ("pad", "<pad>"), ("eos", "</s>"), ("unk", "<unk>")):
        assert counter.ids(content, special=False) == [specials[name]]
    assert counter.ids("<mask>", special=False) == [specials["mask"]]
    lo, hi = CASES["id_ranges"]["bin_tokens <bin_0>..<bin_999>"]
    assert counter.ids("<bin_0> <bin_999>", special=False) == [lo, hi]
    lo, hi = CASES["id_ranges"]["code_tokens <code_0>..<code_8191>"]
    assert counter.ids("<code_0><code_8191>", special=False) == [lo, hi]


def test_batched_lengths_are_the_unpadded_lengths(counter: TokenCounter) -> None:
    _needs_cases()
    batch = CASES["batch_padding"]
    texts = batch["texts"]
    src, tgt = counter.count(texts, list(reversed(texts)))
    expected = [sum(mask) for mask in batch["attention_mask"]]
    assert src == expected
    assert tgt == list(reversed(expected))
    every = [c["text"] for c in CASES["cases"]]
    assert counter.lengths(every) == [len(counter.ids(t)) for t in every]


def test_count_needs_pairs(counter: TokenCounter) -> None:
    with pytest.raises(ValueError, match="2 source texts but 1 target"):
        counter.count(["a", "b"], ["c"])


# ---- truncation as TiO's collator does it


def test_left_cut_matches_the_reference_truncation(counter: TokenCounter) -> None:
    _needs_cases()
    batch = CASES["batch_truncation_left"]
    pad = CASES["special_ids"]["pad"]
    for text, expected in zip(batch["texts"], batch["input_ids"], strict=True):
        kept, removed, beyond = counter.cut(text, 16, "left")
        assert counter.ids(kept) == [t for t in expected if t != pad]
        assert text.endswith(kept)
        assert beyond == 0
        assert removed == len(counter.ids(text)) - len(counter.ids(kept))


def test_cuts_at_tio_limits_keep_tios_ids(counter: TokenCounter) -> None:
    """The 902-token case cut to 240 (left) and 320 (either side): the stored substring
    tokenizes to exactly the ids TiO's truncation keeps."""
    _needs_cases()
    case = max(CASES["cases"], key=lambda c: len(c["input_ids"]))
    text, content = case["text"], case["input_ids_no_special"]
    assert len(content) > TIO_MAX_TARGET
    left, removed, _ = counter.cut(text, TIO_MAX_SOURCE, "left")
    assert counter.ids(left) == [0, *content[-(TIO_MAX_SOURCE - 2) :], 2]
    assert removed == len(content) - (TIO_MAX_SOURCE - 2)
    assert text.endswith(left)
    right, removed, _ = counter.cut(text, TIO_MAX_TARGET, "right")
    assert counter.ids(right) == [0, *content[: TIO_MAX_TARGET - 2], 2]
    assert text.startswith(right)
    assert counter.cut(text, len(case["input_ids"]), "left") == (text, 0, 0)


def test_a_cut_inside_a_character_moves_to_an_exact_boundary(counter: TokenCounter) -> None:
    """Byte tokens split an emoji: a text starting inside it cannot exist, so the cut
    drops the rest of the character too, and says how many tokens that cost."""
    text = " 👍🏽 ok 🤖🚀 日本語のテキスト"
    content = counter.ids(text, special=False)
    moved = 0
    for keep in range(1, len(content)):
        for side in ("left", "right"):
            kept, removed, beyond = counter.cut(text, keep + 2, side)
            got = counter.ids(kept, special=False)
            assert len(got) == len(content) - removed <= keep
            assert len(got) == keep - beyond
            if side == "left":
                assert got == content[removed:] and text.endswith(kept)
            else:
                assert got == content[: len(content) - removed] and text.startswith(kept)
            moved += beyond > 0
    assert moved > 0


def test_cuts_of_english_text_are_exact(counter: TokenCounter) -> None:
    """A cut inside an English word re-tokenizes to TiO's ids (no extra token lost)."""
    text = ' \n#instruction: which region does the context describe?\n#context: "human: ' + (
        "the surfboard near the windowsill agent: is it unbelievably big? human: yes. " * 30
    )
    content = counter.ids(text, special=False)
    rng = random.Random(0)
    for keep in rng.sample(range(1, len(content)), 40):
        for side in ("left", "right"):
            kept, removed, beyond = counter.cut(text, keep + 2, side)
            assert beyond == 0
            assert removed == len(content) - keep
            assert (text.endswith if side == "left" else text.startswith)(kept)


def test_a_cut_never_splits_a_location_group(counter: TokenCounter) -> None:
    """A detection answer with 60 boxes, cut to TiO's 320 on either side: every location
    token it keeps is in a whole ``region:`` group of four."""
    lines = [
        f"- region: <bin_{i}> <bin_{i + 1}> <bin_{i + 300}> <bin_{i + 301}>" for i in range(60)
    ]
    text = " there are 60 person.\n" + "\n".join(lines)
    group = re.compile(r"region: <bin_\d+> <bin_\d+> <bin_\d+> <bin_\d+>")
    content = counter.ids(text, special=False)
    for side in ("left", "right"):
        for limit in range(300, 321):
            kept, removed, beyond = counter.cut(text, limit, side)
            assert len(counter.ids(kept)) == len(content) - removed + 2 <= limit
            assert "<bin_" not in group.sub("", kept)
            assert (text.endswith if side == "left" else text.startswith)(kept)
            # at most the rest of the 7-token group TiO cut through: "-", " region", ":", bins
            assert beyond <= 6


# ---- the policy on crafted over-long samples


def _long_sample(counter: TokenCounter) -> tuple[str, str]:
    context = " ".join(
        f"agent: is it the {w} one near the table? human: no, it is not." for w in ["red"] * 40
    )
    instruction = "which region does the context describe?"
    src = f' \n#instruction: {instruction}\n#context: "human: the cup i want {context}"'
    tgt = " " + "it is a long answer about the cup and the table. " * 40
    assert counter.lengths([src])[0] > TIO_MAX_SOURCE
    assert counter.lengths([tgt])[0] > TIO_MAX_TARGET
    return src, tgt


SHORT = (' \n#instruction: answer the question.\n#context: "agent: is it red?"', " yes.")


def _verdicts(counter: TokenCounter, spec: TokensSpec) -> list[TokenVerdict]:
    long_src, long_tgt = _long_sample(counter)
    src = [SHORT[0], long_src, SHORT[0], long_src]
    tgt = [SHORT[1], SHORT[1], long_tgt, long_tgt]
    return apply_policy(spec, src, tgt, *counter.count(src, tgt), counter)


def test_keep(counter: TokenCounter) -> None:
    spec = TokensSpec(tokenizer=str(TOKENIZER))
    v = _verdicts(counter, spec)
    assert [x.outcome for x in v] == ["within", "kept", "kept", "kept"]
    long_src, long_tgt = _long_sample(counter)
    assert v[3].src_text == long_src and v[3].tgt_text == long_tgt
    (n_src,), (n_tgt,) = counter.count([long_src], [long_tgt])
    assert (v[3].src_tokens, v[3].tgt_tokens) == (n_src, n_tgt)
    assert v[3].src_cut == v[3].tgt_cut == v[3].beyond_tio == 0


def test_reject(counter: TokenCounter) -> None:
    spec = TokensSpec(tokenizer=str(TOKENIZER), over_limit="reject")
    v = _verdicts(counter, spec)
    assert [x.outcome for x in v] == ["within", "rejected", "rejected", "rejected"]
    n_src = counter.lengths([_long_sample(counter)[0]])[0]
    assert v[1].detail.startswith(f"source has {n_src} tokens > 240")
    assert "target" not in v[1].detail
    assert v[2].detail.startswith("target has") and "> 320" in v[2].detail


@pytest.mark.parametrize("target_side", ["left", "right"])
def test_truncate(counter: TokenCounter, target_side: str) -> None:
    spec = TokensSpec(tokenizer=str(TOKENIZER), over_limit="truncate", target_side=target_side)
    v = _verdicts(counter, spec)
    assert [x.outcome for x in v] == ["within", "truncated", "truncated", "truncated"]
    long_src, long_tgt = _long_sample(counter)
    src_ids = counter.ids(long_src, special=False)
    tgt_ids = counter.ids(long_tgt, special=False)
    both = v[3]
    # the source loses its beginning (instruction, opening request), exactly as TiO's does
    assert counter.ids(both.src_text) == [0, *src_ids[-238:], 2]
    assert long_src.endswith(both.src_text) and "#instruction" not in both.src_text
    kept_tgt = tgt_ids[-318:] if target_side == "left" else tgt_ids[:318]
    assert counter.ids(both.tgt_text) == [0, *kept_tgt, 2]
    assert (both.src_tokens, both.tgt_tokens) == (240, 320)
    (n_src,), (n_tgt,) = counter.count([long_src], [long_tgt])
    assert both.rendered_lengths == (n_src, n_tgt)
    assert (both.src_cut, both.tgt_cut) == (n_src - 240, n_tgt - 320)
    assert v[1].tgt_text == SHORT[1] and v[1].tgt_cut == 0  # only what is over is cut
    assert v[2].src_text == SHORT[0] and v[2].src_cut == 0
    (s_short,), (t_short,) = counter.count([SHORT[0]], [SHORT[1]])
    assert v[0] == TokenVerdict("within", SHORT[0], SHORT[1], s_short, t_short)


def test_policy_needs_a_tokenizer(tmp_path: Path) -> None:
    spec = TokensSpec(over_limit="reject")
    with pytest.raises(TokenizerError, match=r"over_limit: reject needs TiO's tokenizer"):
        resolve_tokenizer(spec, tmp_path)
    assert resolve_tokenizer(TokensSpec(), tmp_path) is None  # keep: counting is optional
    (tmp_path / "tok").mkdir()
    assert resolve_tokenizer(spec, tmp_path, tmp_path / "tok") == (tmp_path / "tok").resolve()
    named = TokensSpec(tokenizer="tok", over_limit="truncate")
    assert resolve_tokenizer(named, tmp_path) == (tmp_path / "tok").resolve()  # recipe-relative
    with pytest.raises(TokenizerError, match="tokenizer folder not found"):
        resolve_tokenizer(TokensSpec(tokenizer="missing"), tmp_path)
    with pytest.raises(ValidationError):
        TokensSpec(max_source=2)
    with pytest.raises(ValidationError):
        TokensSpec(over_limit="drop")
    with pytest.raises(ValueError, match="needs the TokenCounter"):
        apply_policy(TokensSpec(over_limit="truncate"), ["x"], ["y"], [999], [3])


def test_folder_hash_is_the_loaded_one(counter: TokenCounter) -> None:
    assert folder_sha256(TOKENIZER) == counter.sha256


# ---- statistics


def _verdict(ns: int, nt: int, spec: TokensSpec) -> TokenVerdict:
    over = ns > spec.max_source or nt > spec.max_target
    return TokenVerdict("kept" if over else "within", "s", "t", ns, nt)


def test_stats_merge_in_any_order() -> None:
    spec = TokensSpec()
    rng = random.Random(1)
    rows = [
        (
            rng.choice(["train", "validation"]),
            rng.choice(["a_task", "b_task"]),
            rng.randrange(3, 600),
            rng.randrange(3, 500),
        )
        for _ in range(500)
    ]
    whole = TokenStats()
    for split, task, ns, nt in rows:
        whole.add(split, task, _verdict(ns, nt, spec))
    shards = []
    for lo in range(0, 500, 120):
        st = TokenStats()
        for split, task, ns, nt in rows[lo : lo + 120]:
            st.add(split, task, _verdict(ns, nt, spec))
        shards.append(TokenStats.from_json(json.loads(dumps(st.to_json()))))  # via stats.json
    forward, backward = TokenStats(), TokenStats()
    for st in shards:
        forward.merge(st)
    for st in reversed(shards):
        backward.merge(st)
    assert dumps(forward.to_json()) == dumps(backward.to_json()) == dumps(whole.to_json())


def test_report(counter: TokenCounter) -> None:
    spec = TokensSpec(tokenizer=str(TOKENIZER))
    stats = TokenStats()
    lengths = [*range(3, 103), 240, 241, 500, 5000]  # 104 samples of one task
    for n in lengths:
        stats.add("train", "x_task", _verdict(n, 320 if n != 500 else 321, spec))
    stats.add("train", "y_task", _verdict(10, 10, spec))
    report = stats.report(spec, counter)
    x = report.splits["train"].tasks["x_task"]
    assert x.samples == 104
    assert (x.source.min, x.source.max, x.source.over) == (3, 5000, 3)  # 241, 500, 5000
    assert x.source.p50 == 54 and x.source.p99 == 500  # nearest rank: 52nd and 103rd of 104
    assert x.target.over == 1 and x.over_limit == x.kept == 3  # 500 is over on both sides
    assert sum(x.source.histogram) == 104 and len(x.source.histogram) == len(HISTOGRAM_EDGES) + 1
    edge = HISTOGRAM_EDGES.index(240)
    assert sum(x.source.histogram[: edge + 1]) == 101 and x.source.histogram[-1] == 1
    assert report.splits["train"].all.samples == 105
    assert report.tokenizer_sha256 == counter.sha256 and report.max_source == 240
    assert report.model_dump(mode="json")["histogram_edges"][-1] == 2048
    assert 320 in HISTOGRAM_EDGES


def test_counts_are_deterministic_across_loads(counter: TokenCounter) -> None:
    _needs_cases()
    texts = [c["text"] for c in CASES["cases"]]
    fresh = TokenCounter(load_tio_tokenizer(TOKENIZER))
    assert fresh.sha256 == counter.sha256
    assert fresh.count(texts, texts[::-1]) == counter.count(texts, texts[::-1])


# ---- a folder that is not TiO's tokenizer


def _copy(tmp_path: Path) -> Path:
    if not TOKENIZER.is_dir():
        pytest.skip(f"TiO's tokenizer fixture not found at {TOKENIZER}")
    folder = tmp_path / "tok"
    shutil.copytree(TOKENIZER, folder)
    for p in folder.iterdir():
        p.chmod(0o644)
    return folder


def test_missing_file_is_named(tmp_path: Path) -> None:
    folder = _copy(tmp_path)
    (folder / "merges.txt").unlink()
    with pytest.raises(TokenizerError, match=r"tokenizer file not found: .*merges\.txt"):
        load_tio_tokenizer(folder)


def test_other_tokenizer_settings_are_refused(tmp_path: Path) -> None:
    folder = _copy(tmp_path)
    config = json.loads((folder / "tokenizer_config.json").read_text())
    (folder / "tokenizer_config.json").write_text(json.dumps({**config, "add_prefix_space": True}))
    with pytest.raises(TokenizerError, match="only TiO's"):
        load_tio_tokenizer(folder)


def test_added_ids_must_follow_the_vocabulary(tmp_path: Path) -> None:
    folder = _copy(tmp_path)
    added = json.loads((folder / "added_tokens.json").read_text())
    added["<bin_0>"] += 1
    (folder / "added_tokens.json").write_text(json.dumps(added))
    with pytest.raises(TokenizerError, match=r"added_tokens\.json"):
        load_tio_tokenizer(folder)
