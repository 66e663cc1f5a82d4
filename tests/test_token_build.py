"""Token lengths in a real build: counted at write time with TiO's tokenizer, reported in
the manifest, and each over-limit policy applied (keep, reject, truncate)."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from tio_data.pipeline import run_build
from tio_data.tools.validate import validate_build

REPO = Path(__file__).resolve().parents[1]
TOKENIZER = REPO.parent / "shared" / "fixtures" / "tio-tokenizer"

pytestmark = pytest.mark.skipif(
    not TOKENIZER.is_dir(), reason=f"TiO's tokenizer not available at {TOKENIZER}"
)


def _recipe(tmp_path: Path, name: str, tokens: str) -> Path:
    path = tmp_path / f"{name}.yaml"
    path.write_text(
        f"version: 1\nname: {name}\nextends: {REPO / 'recipes' / 'full.yaml'}\n"
        f"shard:\n  max_samples: 200\ntokens:\n{tokens}",
        encoding="utf-8",
    )
    return path


def _rows(out: Path):
    return pq.read_table(sorted(out.glob("*.parquet"))).to_pylist()


def test_keep_counts_every_sample(demo_sources: Path, tmp_path: Path) -> None:
    from tio_data.core.token_lengths import TokenCounter

    recipe = _recipe(tmp_path, "keep", f"  tokenizer: {TOKENIZER}\n")
    out = tmp_path / "keep"
    m = run_build(recipe, demo_sources, out, progress=False).manifest
    assert validate_build(out).ok
    tokens = m["tokens"]
    assert (tokens["max_source"], tokens["max_target"], tokens["over_limit"]) == (240, 320, "keep")
    rows = _rows(out)
    assert sum(t["all"]["samples"] for t in tokens["splits"].values()) == len(rows) == m["samples"]
    counter = TokenCounter.for_folder(TOKENIZER)
    src, tgt = counter.count([r["src_text"] for r in rows], [r["tgt_text"] for r in rows])
    assert [r["src_tokens"] for r in rows] == src
    assert [r["tgt_tokens"] for r in rows] == tgt
    train = tokens["splits"]["train"]["all"]
    assert train["source"]["max"] == max(r["src_tokens"] for r in rows if r["split"] == "train")


def test_reject_and_truncate_with_low_limits(demo_sources: Path, tmp_path: Path) -> None:
    """Limits far below the demo's lengths: reject makes text_too_long write rejects at the
    records' positions (a shortfall, counted); truncate stores texts that tokenize to the
    limits, and two workers write the same bytes as one."""
    from tio_data.core.token_lengths import TokenCounter

    limits = f"  tokenizer: {TOKENIZER}\n  max_source: 40\n  max_target: 8\n"
    rej = _recipe(tmp_path, "reject", limits + "  over_limit: reject\n")
    m = run_build(rej, demo_sources, tmp_path / "rej", progress=False).manifest
    assert validate_build(tmp_path / "rej").ok
    rejects = [
        json.loads(x) for x in (tmp_path / "rej" / "rejects.jsonl").read_text().split("\n") if x
    ]
    too_long = [r for r in rejects if r["reason"] == "text_too_long"]
    assert too_long and all(r["stage"] == "write" and r["file"] for r in too_long)
    assert m["rejects"]["write_stage_samples"]["text_too_long"] == len(too_long)
    assert sum(s["shortfall"] for s in m["splits"].values()) == len(too_long)
    assert sum(t["all"]["rejected"] for t in m["tokens"]["splits"].values()) == len(too_long)

    cut = _recipe(tmp_path, "truncate", limits + "  over_limit: truncate\n")
    one = run_build(cut, demo_sources, tmp_path / "cut1", progress=False, workers=1).manifest
    two = run_build(cut, demo_sources, tmp_path / "cut2", progress=False, workers=2).manifest
    assert one == two
    assert validate_build(tmp_path / "cut1").ok
    for tar in sorted((tmp_path / "cut1").glob("*.tar")):
        assert (tmp_path / "cut2" / tar.name).read_bytes() == tar.read_bytes()
    rows = _rows(tmp_path / "cut1")
    counter = TokenCounter.for_folder(TOKENIZER)
    src, tgt = counter.count([r["src_text"] for r in rows], [r["tgt_text"] for r in rows])
    assert max(src) <= 40 and max(tgt) <= 8
    assert any(r["src_cut"] for r in rows) and any(r["tgt_cut"] for r in rows)
    assert sum(t["all"]["truncated"] for t in one["tokens"]["splits"].values()) > 0
    assert one["samples"] == sum(s["planned"] for s in one["splits"].values())
