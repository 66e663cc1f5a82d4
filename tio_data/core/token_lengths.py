"""Token lengths against TiO's limits: TiO's tokenizer rebuilt with ``tokenizers`` (no
``transformers``; the files are the user's, never downloaded), counts as TiO's collator
measures them, what an over-long sample becomes (kept, rejected, or truncated on the left
as TiO's collator does), and the per split/task statistics of the manifest. README,
"Token lengths", has the rules.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import Field

from tio_data.core.models import StrictModel
from tio_data.errors import TioDataError
from tio_data.io.safe_io import FileTooLargeError, NotRegularFileError, read_regular

if TYPE_CHECKING:
    from tokenizers import Tokenizer

TIO_MAX_SOURCE = 240  # TiO's max_src_length: tokens, <s> and </s> included
TIO_MAX_TARGET = 320  # TiO's max_tgt_length
SPECIAL_PER_TEXT = 2  # <s> and </s>

# The files a TiO tokenizer folder must hold (published with TiO), and their size cap.
TOKENIZER_FILES = (
    "vocab.json",
    "merges.txt",
    "added_tokens.json",
    "special_tokens_map.json",
    "tokenizer_config.json",
)
_MAX_FILE_BYTES = 16 << 20
_VERIFIED_CLASSES = ("OFATokenizer", "BartTokenizer")

# Histogram bins, token counts: bin i holds EDGES[i-1] < n <= EDGES[i]; the last bin n >
# EDGES[-1]. 240 and 320 are edges, so "within a limit" is a sum of whole bins.
HISTOGRAM_EDGES: tuple[int, ...] = (*range(16, 513, 16), 768, 1024, 2048)
PERCENTILES = (50, 90, 95, 99)
# What a cut must not split: a box's location tokens with their "region: " (and a detection
# line's "- "), so every location token a truncated text keeps is in a whole group.
_LOCATION_GROUP_RE = re.compile(r"(?:- )?region: <bin_\d+> <bin_\d+> <bin_\d+> <bin_\d+>")

Side = Literal["left", "right"]
OverLimit = Literal["keep", "reject", "truncate"]
Outcome = Literal["within", "kept", "rejected", "truncated"]


class TokenizerError(TioDataError):
    """A tokenizer folder that is missing, incomplete or not TiO's kind of tokenizer."""


class TokensSpec(StrictModel):
    """The recipe's ``tokens``: which tokenizer counts, TiO's limits, and what an over-long
    sample becomes (README "Token lengths")."""

    tokenizer: str | None = Field(
        default=None,
        description="folder with TiO's tokenizer files (vocab.json, merges.txt, "
        "added_tokens.json, special_tokens_map.json, tokenizer_config.json), relative to the "
        "recipe file (tio-data build --tokenizer overrides it); null: tokens are not counted",
    )
    max_source: int = Field(
        default=TIO_MAX_SOURCE, ge=3, description="source tokens, <s> and </s> included"
    )
    max_target: int = Field(
        default=TIO_MAX_TARGET, ge=3, description="target tokens, <s> and </s> included"
    )
    over_limit: OverLimit = Field(
        default="keep",
        description="a sample over a limit: keep it as rendered (counted); reject it at write "
        "time (text_too_long); truncate it as TiO's tokenizer does (counted too)",
    )
    target_side: Side = Field(
        default="left",
        description="truncate: the side a target loses; left is TiO's (its collator "
        "truncates the target with the same left-truncating tokenizer); the source always "
        "loses its left",
    )


# ---- the tokenizer


def _read(folder: Path, name: str) -> bytes:
    path = folder / name
    try:
        return read_regular(path, max_bytes=_MAX_FILE_BYTES)
    except FileNotFoundError:
        raise TokenizerError(
            f"tokenizer file not found: {path} (a TiO tokenizer folder holds "
            f"{', '.join(TOKENIZER_FILES)})"
        ) from None
    except (NotRegularFileError, FileTooLargeError, OSError) as exc:
        raise TokenizerError(f"tokenizer file {path} cannot be read: {exc}") from None


def _json(folder: Path, name: str, data: bytes) -> Any:
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise TokenizerError(f"tokenizer file {folder / name} is not JSON: {exc}") from None


def tokenizer_sha256(files: dict[str, bytes]) -> str:
    """One hash of a tokenizer folder's files (name and content): what the counts depend on."""
    h = hashlib.sha256()
    for name in sorted(files):
        h.update(f"{name}\0{hashlib.sha256(files[name]).hexdigest()}\n".encode())
    return h.hexdigest()


def _special_tokens(folder: Path, special_map: Any) -> dict[str, tuple[str, bool, bool]]:
    """Per key of ``special_tokens_map.json`` (``bos_token``, ...): (content, lstrip,
    rstrip). A plain string strips both sides, as transformers 4.30 does for an added
    token that is not an ``AddedToken``."""
    where = folder / "special_tokens_map.json"
    if not isinstance(special_map, dict):
        raise TokenizerError(f"{where} is not a JSON object")
    out: dict[str, tuple[str, bool, bool]] = {}
    for key, value in special_map.items():
        if not key.endswith("_token"):
            continue  # additional_special_tokens: TiO's has none
        if isinstance(value, str):
            out[key] = (value, True, True)
        elif isinstance(value, dict) and isinstance(value.get("content"), str):
            out[key] = (value["content"], bool(value.get("lstrip")), bool(value.get("rstrip")))
        else:
            raise TokenizerError(f"{where}: {key} is not a token: {value!r}")
    for key in ("bos_token", "eos_token"):
        if key not in out:
            raise TokenizerError(f"{where} has no {key}")
    return out


def resolve_tokenizer(
    spec: TokensSpec, recipe_dir: Path, override: Path | None = None
) -> Path | None:
    """The tokenizer folder a build counts with: ``override`` (``--tokenizer``), else the
    recipe's ``tokens.tokenizer`` (relative to the recipe's folder), else None (no
    counting), which only ``over_limit: keep`` allows."""
    if override is not None:
        folder = override
    elif spec.tokenizer is not None:
        folder = recipe_dir / spec.tokenizer
    elif spec.over_limit != "keep":
        raise TokenizerError(
            f"tokens.over_limit: {spec.over_limit} needs TiO's tokenizer: set tokens.tokenizer "
            "in the recipe or pass --tokenizer"
        )
    else:
        return None
    if not folder.is_dir():
        raise TokenizerError(f"tokenizer folder not found: {folder}")
    return folder.resolve()


def folder_sha256(folder: Path) -> str:
    """:func:`tokenizer_sha256` of a folder's tokenizer files, without loading them (for
    the build's fingerprint: a rerun with other tokenizer files must not resume)."""
    return tokenizer_sha256({name: _read(folder, name) for name in TOKENIZER_FILES})


@dataclass(frozen=True)
class LoadedTokenizer:
    tokenizer: Tokenizer
    sha256: str
    vocab_size: int


def _config(folder: Path, files: dict[str, bytes]) -> None:
    """Refuse a folder whose settings differ from TiO's (only that one is reproduced)."""
    config = _json(folder, "tokenizer_config.json", files["tokenizer_config.json"])
    if not isinstance(config, dict):
        raise TokenizerError(f"{folder / 'tokenizer_config.json'} is not a JSON object")
    cls, prefix = config.get("tokenizer_class"), config.get("add_prefix_space", False)
    if cls not in _VERIFIED_CLASSES or prefix:
        raise TokenizerError(
            f"{folder / 'tokenizer_config.json'}: tokenizer_class {cls!r}, add_prefix_space "
            f"{prefix!r}: only TiO's (OFATokenizer or BartTokenizer, add_prefix_space false) "
            "is reproduced"
        )


def _merges(folder: Path, data: bytes) -> list[tuple[str, str]]:
    """The merges as the slow tokenizer reads them: the first line (``#version``) and the
    text after the last newline are not merges."""
    try:
        lines = data.decode("utf-8").split("\n")[1:-1]
    except UnicodeDecodeError as exc:
        raise TokenizerError(f"{folder / 'merges.txt'} is not UTF-8: {exc}") from None
    merges: list[tuple[str, str]] = []
    for i, line in enumerate(lines):
        pair = line.split()
        if len(pair) != 2:
            raise TokenizerError(f"{folder / 'merges.txt'} line {i + 2} is not two tokens")
        merges.append((pair[0], pair[1]))
    return merges


def load_tio_tokenizer(folder: Path) -> LoadedTokenizer:
    """TiO's tokenizer from its published files, as ``tokenizers`` objects; a
    :class:`TokenizerError` naming the file if anything does not fit.

    TiO's is a BART byte-level BPE (``OFATokenizer``, a slow ``BartTokenizer`` subclass,
    run under transformers 4.30.2) with ``<code_0..8191>`` and ``<bin_0..999>`` added. The
    rebuild reproduces the reference ids exactly: the added tokens are split out first and
    swallow the whitespace on both sides (4.30's slow tokenizer strips around added tokens
    given as plain strings, so ``region: <bin_1> <bin_2>`` has no space tokens), special
    tokens keep their own ``lstrip``/``rstrip``, ``<s>``/``</s>`` frame every text. Newer
    transformers releases keep those spaces; the reference is the release TiO trained with
    (checked on every case of ``shared/fixtures/tokenizer_cases.json``)."""
    try:
        from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers, processors
    except ImportError:
        raise TokenizerError(
            "counting TiO's tokens needs the tokenizers package: pip install 'tio-data[tokens]'"
        ) from None

    files = {name: _read(folder, name) for name in TOKENIZER_FILES}
    _config(folder, files)
    vocab = _json(folder, "vocab.json", files["vocab.json"])
    added = _json(folder, "added_tokens.json", files["added_tokens.json"])
    for name, table in (("vocab.json", vocab), ("added_tokens.json", added)):
        if not isinstance(table, dict) or not all(type(v) is int for v in table.values()):
            raise TokenizerError(f"{folder / name} must map tokens to integer ids")
    tok = Tokenizer(models.BPE(vocab=vocab, merges=_merges(folder, files["merges.txt"])))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    special_map = _json(folder, "special_tokens_map.json", files["special_tokens_map.json"])
    specials = _special_tokens(folder, special_map)
    for content, lstrip, rstrip in sorted(set(specials.values())):
        if content not in vocab:
            raise TokenizerError(f"{folder}: special token {content!r} is not in vocab.json")
        tok.add_special_tokens(
            [AddedToken(content, lstrip=lstrip, rstrip=rstrip, normalized=False, special=True)]
        )
    # added tokens given as plain strings: transformers 4.30 strips whitespace on both sides
    names = sorted(added, key=lambda t: added[t])
    tok.add_tokens([AddedToken(t, lstrip=True, rstrip=True, normalized=False) for t in names])
    wrong = [t for t in names if tok.token_to_id(t) != added[t]]
    if wrong:
        raise TokenizerError(
            f"{folder / 'added_tokens.json'}: {len(wrong)} ids do not follow vocab.json "
            f"consecutively, first {wrong[0]!r}: {added[wrong[0]]}"
        )
    bos, eos = specials["bos_token"][0], specials["eos_token"][0]
    tok.post_processor = processors.TemplateProcessing(
        single=f"{bos} $A {eos}",
        special_tokens=[(bos, tok.token_to_id(bos)), (eos, tok.token_to_id(eos))],
    )
    return LoadedTokenizer(tok, tokenizer_sha256(files), tok.get_vocab_size(with_added_tokens=True))


@lru_cache(maxsize=4)
def _cached(folder: str) -> LoadedTokenizer:
    return load_tio_tokenizer(Path(folder))


class TokenCounter:
    """Counts and cuts texts with TiO's tokenizer, a batch at a time. One per process
    (:meth:`for_folder` caches the loaded tokenizer: a write task makes one per shard)."""

    def __init__(self, loaded: LoadedTokenizer) -> None:
        self._tok = loaded.tokenizer
        self.sha256 = loaded.sha256
        self.vocab_size = loaded.vocab_size

    @classmethod
    def for_folder(cls, folder: Path) -> TokenCounter:
        return cls(_cached(str(folder.resolve())))

    @staticmethod
    def library() -> str:
        import tokenizers

        return f"tokenizers {tokenizers.__version__}"

    def ids(self, text: str, *, special: bool = True) -> list[int]:
        """TiO's token ids of one text (``special``: framed by ``<s>`` ... ``</s>``)."""
        return list(self._tok.encode(text, add_special_tokens=special).ids)

    def token(self, token_id: int) -> str | None:
        return self._tok.id_to_token(token_id)

    def lengths(self, texts: Sequence[str]) -> list[int]:
        """Tokens of each text, ``<s>`` and ``</s>`` included, in one batch."""
        return [len(e.ids) for e in self._tok.encode_batch_fast(list(texts))]

    def count(
        self, src_texts: Sequence[str], tgt_texts: Sequence[str]
    ) -> tuple[list[int], list[int]]:
        """(source lengths, target lengths): both lists in one batch."""
        n = len(src_texts)
        if len(tgt_texts) != n:
            raise ValueError(f"{n} source texts but {len(tgt_texts)} target texts")
        lens = self.lengths([*src_texts, *tgt_texts])
        return lens[:n], lens[n:]

    def cut(self, text: str, max_tokens: int, side: Side) -> tuple[str, int, int]:
        """``text`` cut to ``max_tokens`` (``<s>``/``</s>`` included) on ``side``, as the
        exact substring that tokenizes to the ids TiO's truncation keeps, moved to the
        next place where that holds and no location group is split:
        (text, tokens removed, of which beyond TiO's cut).

        A cut at token ids has no exact text: decoding the kept ids adds spaces around
        location tokens, "cleans up" spaces before punctuation and turns a character split
        between two byte tokens into U+FFFD, and re-tokenizing that text gives other ids.
        The cut moves on (the extra tokens counted ``beyond_tio``) where it is not exact (a
        cut inside a character split over byte tokens, or inside a word whose tail
        tokenizes differently on its own) or where it would split a location group
        (``region: <bin_a> <bin_b> <bin_c> <bin_d>``, which must stay whole to mean a box)."""
        enc = self._tok.encode(text, add_special_tokens=False)
        ids, offsets = enc.ids, enc.offsets
        n, keep = len(ids), max_tokens - SPECIAL_PER_TEXT
        if n <= keep:
            return text, 0, 0
        groups = [m.span() for m in _LOCATION_GROUP_RE.finditer(text)]

        def splits_a_group(at: int) -> bool:
            return any(start < at < end for start, end in groups)

        if side == "left":
            for k in range(n - keep, n):
                at = offsets[k][0]
                tail = text[at:]
                if not splits_a_group(at) and self._content_ids(tail) == ids[k:]:
                    return tail, k, k - (n - keep)
            return "", n, keep
        for m in range(keep, 0, -1):
            at = offsets[m - 1][1]
            head = text[:at]
            if not splits_a_group(at) and self._content_ids(head) == ids[:m]:
                return head, n - m, keep - m
        return "", n, keep

    def _content_ids(self, text: str) -> list[int]:
        return list(self._tok.encode(text, add_special_tokens=False).ids)


# ---- what an over-long sample becomes


@dataclass(frozen=True)
class TokenVerdict:
    """One sample under the policy. ``src_tokens``/``tgt_tokens`` are the tokens of the
    texts to store (re-tokenizing them gives exactly these counts); ``*_cut`` what
    truncation removed from the rendered texts (so rendered = tokens + cut)."""

    outcome: Outcome
    src_text: str
    tgt_text: str
    src_tokens: int
    tgt_tokens: int
    src_cut: int = 0
    tgt_cut: int = 0
    beyond_tio: int = 0  # of the cuts, tokens removed beyond TiO's own cut (exactness)
    detail: str = ""

    @property
    def rendered_lengths(self) -> tuple[int, int]:
        return self.src_tokens + self.src_cut, self.tgt_tokens + self.tgt_cut


def apply_policy(
    spec: TokensSpec,
    src_texts: Sequence[str],
    tgt_texts: Sequence[str],
    src_lens: Sequence[int],
    tgt_lens: Sequence[int],
    counter: TokenCounter | None = None,
) -> list[TokenVerdict]:
    """The verdict on each sample, given its lengths (:meth:`TokenCounter.count`):
    within both limits, or over one and kept / rejected / truncated as ``spec`` says
    (truncation needs the ``counter``)."""
    out: list[TokenVerdict] = []
    for src, tgt, ns, nt in zip(src_texts, tgt_texts, src_lens, tgt_lens, strict=True):
        over_src, over_tgt = ns > spec.max_source, nt > spec.max_target
        if not (over_src or over_tgt):
            out.append(TokenVerdict("within", src, tgt, ns, nt))
        elif spec.over_limit == "keep":
            out.append(TokenVerdict("kept", src, tgt, ns, nt))
        elif spec.over_limit == "reject":
            out.append(
                TokenVerdict("rejected", src, tgt, ns, nt, detail=_over_detail(spec, ns, nt))
            )
        else:
            if counter is None:
                raise ValueError("over_limit: truncate needs the TokenCounter")
            s_text, s_cut, s_beyond = (src, 0, 0)
            t_text, t_cut, t_beyond = (tgt, 0, 0)
            if over_src:
                s_text, s_cut, s_beyond = counter.cut(src, spec.max_source, "left")
            if over_tgt:
                t_text, t_cut, t_beyond = counter.cut(tgt, spec.max_target, spec.target_side)
            out.append(
                TokenVerdict(
                    "truncated",
                    s_text,
                    t_text,
                    src_tokens=ns - s_cut,
                    tgt_tokens=nt - t_cut,
                    src_cut=s_cut,
                    tgt_cut=t_cut,
                    beyond_tio=s_beyond + t_beyond,
                    detail=_over_detail(spec, ns, nt),
                )
            )
    return out


def _over_detail(spec: TokensSpec, ns: int, nt: int) -> str:
    parts = []
    if ns > spec.max_source:
        parts.append(f"source has {ns} tokens > {spec.max_source}")
    if nt > spec.max_target:
        parts.append(f"target has {nt} tokens > {spec.max_target}")
    return ", ".join(parts) + " (TiO's tokenizer, <s> and </s> included)"


# ---- statistics


class _Group:
    """Exact counts of one (split, task): tokens of the rendered texts (before any policy,
    so the figures do not depend on it) and the policy's outcomes."""

    __slots__ = ("outcomes", "source", "target")

    def __init__(self) -> None:
        self.source: Counter[int] = Counter()
        self.target: Counter[int] = Counter()
        self.outcomes: Counter[str] = Counter()  # within/kept/rejected/truncated, beyond_tio


class TokenStats:
    """Per split and task: exact length counts and outcomes. Adding and merging commute,
    so shards merged in any order give the same JSON (keys sorted)."""

    def __init__(self) -> None:
        self._groups: dict[tuple[str, str], _Group] = {}

    def _group(self, split: str, task: str) -> _Group:
        return self._groups.setdefault((split, task), _Group())

    def add(self, split: str, task: str, verdict: TokenVerdict) -> None:
        g = self._group(split, task)
        ns, nt = verdict.rendered_lengths
        g.source[ns] += 1
        g.target[nt] += 1
        g.outcomes[verdict.outcome] += 1
        if verdict.beyond_tio:
            g.outcomes["beyond_tio"] += verdict.beyond_tio

    def merge(self, other: TokenStats) -> TokenStats:
        for (split, task), o in other._groups.items():
            g = self._group(split, task)
            g.source.update(o.source)
            g.target.update(o.target)
            g.outcomes.update(o.outcomes)
        return self

    def to_json(self) -> dict[str, Any]:
        """The exact counts (a shard's ``stats.json``): split -> task -> counters."""
        out: dict[str, Any] = {}
        for split, task in sorted(self._groups):
            g = self._groups[(split, task)]
            out.setdefault(split, {})[task] = {
                "source": {str(n): g.source[n] for n in sorted(g.source)},
                "target": {str(n): g.target[n] for n in sorted(g.target)},
                "outcomes": {k: g.outcomes[k] for k in sorted(g.outcomes)},
            }
        return out

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> TokenStats:
        stats = cls()
        for split, tasks in data.items():
            for task, d in tasks.items():
                g = stats._group(split, task)
                g.source.update({int(n): c for n, c in d["source"].items()})
                g.target.update({int(n): c for n, c in d["target"].items()})
                g.outcomes.update(d["outcomes"])
        return stats

    def report(self, spec: TokensSpec, counter: TokenCounter) -> TokensReport:
        """The manifest's ``tokens`` block."""
        splits: dict[str, SplitTokens] = {}
        for split in sorted({s for s, _ in self._groups}):
            every = _Group()
            tasks = {}
            for (s, task), g in sorted(self._groups.items()):
                if s != split:
                    continue
                tasks[task] = _task_tokens(g, spec)
                every.source.update(g.source)
                every.target.update(g.target)
                every.outcomes.update(g.outcomes)
            splits[split] = SplitTokens(all=_task_tokens(every, spec), tasks=tasks)
        return TokensReport(
            tokenizer_sha256=counter.sha256,
            library=counter.library(),
            vocab_size=counter.vocab_size,
            max_source=spec.max_source,
            max_target=spec.max_target,
            over_limit=spec.over_limit,
            target_side=spec.target_side,
            histogram_edges=list(HISTOGRAM_EDGES),
            splits=splits,
        )


def _lengths(counts: Counter[int], limit: int) -> LengthStats:
    total = sum(counts.values())
    hist = [0] * (len(HISTOGRAM_EDGES) + 1)
    bin_of = 0
    for n in sorted(counts):
        while bin_of < len(HISTOGRAM_EDGES) and n > HISTOGRAM_EDGES[bin_of]:
            bin_of += 1
        hist[bin_of] += counts[n]
    pct: dict[str, int] = {}
    for q in PERCENTILES:  # nearest rank: the least n with at least q % of samples <= n
        rank, seen = -(-q * total // 100), 0
        for n in sorted(counts):
            seen += counts[n]
            if seen >= rank:
                pct[f"p{q}"] = n
                break
    return LengthStats(
        min=min(counts, default=0),
        max=max(counts, default=0),
        mean=round(sum(n * c for n, c in counts.items()) / total, 2) if total else 0.0,
        **{k: pct.get(k, 0) for k in ("p50", "p90", "p95", "p99")},
        over=sum(c for n, c in counts.items() if n > limit),
        histogram=hist,
    )


def _task_tokens(g: _Group, spec: TokensSpec) -> TaskTokens:
    o = g.outcomes
    return TaskTokens(
        samples=sum(g.source.values()),
        source=_lengths(g.source, spec.max_source),
        target=_lengths(g.target, spec.max_target),
        over_limit=o["kept"] + o["rejected"] + o["truncated"],
        kept=o["kept"],
        rejected=o["rejected"],
        truncated=o["truncated"],
        beyond_tio=o["beyond_tio"],
    )


# ---- the manifest's ``tokens`` block (typed: published in the manifest's schema)


class LengthStats(StrictModel):
    min: int
    max: int
    mean: float
    p50: int = Field(description="nearest rank: the least length with 50 % of samples at most it")
    p90: int
    p95: int
    p99: int
    over: int = Field(description="samples longer than the limit")
    histogram: list[int] = Field(
        description="samples per bin of histogram_edges: bin i holds edges[i-1] < n <= "
        "edges[i], the last bin n > edges[-1]"
    )


class TaskTokens(StrictModel):
    samples: int = Field(description="samples rendered (written + rejected text_too_long)")
    source: LengthStats = Field(description="tokens of the rendered source, before any cut")
    target: LengthStats
    over_limit: int = Field(description="samples over either limit")
    kept: int = Field(description="of those, stored as rendered (over_limit: keep)")
    rejected: int = Field(description="rejected text_too_long (over_limit: reject)")
    truncated: int = Field(description="stored cut to the limits (over_limit: truncate)")
    beyond_tio: int = Field(
        description="tokens the cuts removed beyond TiO's own cut, so that the stored text "
        "tokenizes exactly (a cut inside a character) and no location group is split"
    )


class SplitTokens(StrictModel):
    all: TaskTokens
    tasks: dict[str, TaskTokens]


class TokensReport(StrictModel):
    """Token lengths of every sample with TiO's tokenizer, against its limits."""

    tokenizer_sha256: str = Field(description="of the tokenizer files (tokenizer_sha256)")
    library: str
    vocab_size: int
    max_source: int
    max_target: int
    over_limit: OverLimit
    target_side: Side
    histogram_edges: list[int]
    splits: dict[str, SplitTokens]


__all__ = [
    "HISTOGRAM_EDGES",
    "TIO_MAX_SOURCE",
    "TIO_MAX_TARGET",
    "TOKENIZER_FILES",
    "LengthStats",
    "SplitTokens",
    "TaskTokens",
    "TokenCounter",
    "TokenStats",
    "TokenVerdict",
    "TokenizerError",
    "TokensReport",
    "TokensSpec",
    "apply_policy",
    "folder_sha256",
    "load_tio_tokenizer",
    "resolve_tokenizer",
    "tokenizer_sha256",
]
