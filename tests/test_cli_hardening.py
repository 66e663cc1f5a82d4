"""Issue 12, items 7 and 8, through the real CLI: a build whose training split ends with
0 samples is one ``error:`` (OUT left as it was), an empty evaluation split a warning that
every downstream file and loader handles; errors are printed as plain text (rich markup in
a path or the Ray hint is not rendered); an input file over ``limits.max_input_bytes``
(a sparse 1 TB refs pickle or LLaVA file) is one ``error:`` in bounded time, before it is
read or hashed; an unreachable ``--ray-address`` is one ``error:`` after a bounded connect.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from cli_runs import MAX_RSS_MIB, cli_build, run_cli, trimmed_recipe

from tio_data.tools.validate import validate_build

pytestmark = pytest.mark.slow  # builds, runs or servers: not in scripts/test.sh --quick

REPO = Path(__file__).resolve().parents[1]
TIMEOUT = 60  # seconds: a hang fails the test instead of blocking the suite


def only(tmp: Path, keep: str, body: str = "", name: str = "trimmed") -> Path:
    """full.yaml with every source but ``keep`` removed, plus ``body`` (YAML), full's
    ``round_total_to: 512`` kept (what the empty-split cases need)."""
    return trimmed_recipe(tmp, keep, body, name=name, round_total_to=None)


def tio(
    *args: str, env: dict[str, str] | None = None, timeout: float = TIMEOUT
) -> subprocess.CompletedProcess[str]:
    return run_cli(*args, env=env, timeout=timeout)


def build(recipe: Path, sources: Path, out: Path, *more: str, **kw) -> subprocess.CompletedProcess:
    kw.setdefault("timeout", TIMEOUT)
    return cli_build(recipe, sources, out, *more, workers=None, **kw).proc


def leftovers(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir()) if out.exists() else []


# --------------------------------------------------------------- item 7: empty splits


def test_a_train_only_recipe_under_round_total_to_is_one_error(
    demo_sources: Path, tmp_path: Path
) -> None:
    """The common case: a train-only recipe over fewer records than round_total_to 512."""
    recipe = only(tmp_path, "guesswhat", "remove_splits: [validation, test]\n")
    out = tmp_path / "out"
    proc = build(recipe, demo_sources, out)
    assert proc.returncode == 2
    assert "splits.train plans 0 samples, nothing to train on: round_total_to 512 >" in proc.stderr
    assert "samples drawn" in proc.stderr and "round_total_to to at most" in proc.stderr
    assert leftovers(out) == []  # no temporary, no .work: a recipe to fix, not to resume
    # with the advice followed, the same OUT builds
    fixed = only(
        tmp_path, "guesswhat", "remove_splits: [validation, test]\n"
        "splits:\n  train: {round_total_to: 1}\n",
    )
    assert build(fixed, demo_sources, out).returncode == 0
    assert validate_build(out).ok


def test_every_training_record_rejected_is_one_error(demo_sources: Path, tmp_path: Path) -> None:
    tree = tmp_path / "tree"
    shutil.copytree(demo_sources, tree)
    items = [
        {
            "id": str(i),
            "image": f"missing-{i}.jpg",
            "conversations": [
                {"from": "human", "value": "<image>\nwhat is it?"},
                {"from": "gpt", "value": "a shape."},
            ],
        }
        for i in range(6)
    ]
    (tree / "llava" / "detail_23k.json").write_text(json.dumps(items))
    recipe = only(tmp_path, "llava_detail_23k", "splits:\n  train: {round_total_to: 1}\n")
    out = tmp_path / "out"
    proc = build(recipe, tree, out)
    assert proc.returncode == 2
    assert "splits.train plans 0 samples, nothing to train on" in proc.stderr
    assert "no source of the split has a training record left" in proc.stderr
    assert "llava_detail_23k: 0" in proc.stderr
    assert leftovers(out) == []


def test_an_empty_evaluation_split_is_a_warning_handled_downstream(
    demo_sources: Path, tmp_path: Path
) -> None:
    recipe = only(
        tmp_path,
        "guesswhat",
        "splits:\n  train: {round_total_to: 1}\n  validation: {round_total_to: 100000}\n",
    )
    out = tmp_path / "out"
    proc = build(recipe, demo_sources, out)
    assert proc.returncode == 0, proc.stderr
    assert "warning: split validation: 0 samples, so no shard" in proc.stderr
    m = json.loads((out / "manifest.json").read_text())
    assert m["splits"]["validation"] == {
        "samples": 0,
        "planned": 0,
        "shortfall": 0,
        "round_total_to": 100000,
        "shards": 0,
        "images": 0,
        "pattern": None,
    }
    names = set(leftovers(out))
    assert not any(n.startswith("validation") for n in names)
    assert {"train.shards.txt", "train.wids.json", "test.shards.txt", "README.md"} <= names
    assert not any(".tmp" in n or n == ".work" for n in names), names
    assert "| validation | 0 | 0 | 0 |" in (out / "README.md").read_text()
    assert tio("validate", str(out)).returncode == 0
    summary = tio("summary", str(out))
    assert summary.returncode == 0 and "warning: split validation: 0 samples" in summary.stderr
    # the loaders say why there is nothing to load
    code = (
        "import sys\nfrom tio_data.loaders import wds_pipeline, wids_dataset\n"
        "for f in (wds_pipeline, wids_dataset):\n"
        "    try:\n        f(sys.argv[1], 'validation')\n"
        "    except FileNotFoundError as e:\n        print(e)\n"
    )
    loaded = subprocess.run(
        [sys.executable, "-c", code, str(out)], capture_output=True, text=True, timeout=TIMEOUT
    )
    lines = loaded.stdout.splitlines()
    assert len(lines) == 2 and all("split 'validation' has 0 samples" in x for x in lines), lines


# --------------------------------------------------------------- item 7: markup


def test_markup_in_a_path_is_printed_as_it_is(tmp_path: Path) -> None:
    sources = tmp_path / "[bold]x[/bold]" / "[/]"
    proc = tio("build", "--recipe", "full", "--sources", str(sources), "--out", str(tmp_path / "o"))
    assert proc.returncode == 2
    assert f"error: sources folder not found: {sources}" in proc.stderr


def test_markup_in_a_validate_problem_is_printed_as_it_is(tmp_path: Path) -> None:
    out = tmp_path / "[red]b[/red][/]"
    out.mkdir(parents=True)
    proc = tio("validate", str(out))
    assert proc.returncode == 1
    assert str(out) in proc.stderr


def test_the_ray_hint_keeps_its_extra(demo_sources: Path, tmp_path: Path) -> None:
    """Without Ray (an import that fails), the hint names ``tio-data[ray]`` whole."""
    blocked = tmp_path / "no-ray" / "ray"
    blocked.mkdir(parents=True)
    (blocked / "__init__.py").write_text("raise ImportError('no Ray in this test')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(blocked.parent), str(REPO)])}
    recipe = only(tmp_path, "guesswhat", "splits:\n  train: {round_total_to: 1}\n")
    proc = build(recipe, demo_sources, tmp_path / "out", "--executor", "ray", env=env)
    assert proc.returncode == 2
    assert "pip install 'tio-data[ray]'" in proc.stderr, proc.stderr


# --------------------------------------------------------------- item 8: hangs


def _unused_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_unreachable_ray_address_is_one_error(demo_sources: Path, tmp_path: Path) -> None:
    recipe = only(tmp_path, "guesswhat", "splits:\n  train: {round_total_to: 1}\n")
    address = f"127.0.0.1:{_unused_port()}"
    proc = build(
        recipe, demo_sources, tmp_path / "out", "--executor", "ray", "--ray-address", address,
        timeout=30,
    )
    assert proc.returncode == 2
    assert f"error: --ray-address {address}: cannot connect to the Ray cluster there" in (
        proc.stderr
    )


@pytest.mark.parametrize(
    ("source", "file"),
    [("refcoco", "refcoco/refcoco/refs(unc).p"), ("llava_detail_23k", "llava/detail_23k.json")],
)
def test_a_sparse_terabyte_input_is_refused_before_it_is_read(
    source: str, file: str, demo_sources: Path, tmp_path: Path
) -> None:
    tree = tmp_path / "tree"
    shutil.copytree(demo_sources, tree)
    with open(tree / file, "r+b") as fh:
        fh.truncate(1 << 40)  # sparse: a preallocated download of 1 TB
    recipe = only(tmp_path, source, "splits:\n  train: {round_total_to: 1}\n")
    out = tmp_path / "out"
    result = cli_build(recipe, tree, out, workers=None, timeout=TIMEOUT)
    proc = result.proc
    assert proc.returncode == 2
    assert f"error: {file}: 1,099,511,627,776 bytes, more than limits.max_input_bytes" in (
        proc.stderr
    )
    assert result.max_rss_mib < MAX_RSS_MIB
    assert leftovers(out) == []  # refused before OUT was touched


def test_a_side_file_over_the_limit_is_refused(demo_sources: Path, tmp_path: Path) -> None:
    """instances.json is an input too: the limit applies to it (set between its size and
    the refs pickle's here)."""
    root = demo_sources / "refcoco" / "refcoco"
    refs, instances = (root / "refs(unc).p").stat().st_size, (root / "instances.json").stat()
    assert refs < instances.st_size
    limit = (refs + instances.st_size) // 2
    recipe = only(
        tmp_path,
        "refcoco",
        f"splits:\n  train: {{round_total_to: 1}}\nlimits: {{max_input_bytes: {limit}}}\n",
    )
    proc = build(recipe, demo_sources, tmp_path / "out")
    assert proc.returncode == 2
    assert f"error: refcoco/refcoco/instances.json: {instances.st_size:,} bytes" in proc.stderr
    assert f"limits.max_input_bytes ({limit:,})" in proc.stderr
