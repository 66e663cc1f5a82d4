"""The README's copy-paste snippets run as they are.

Every ```python block of README.md right after a ``<!-- tested -->`` line runs here,
each on its own (a fresh namespace, as a reader pastes it), in a folder that holds demo
builds of ``recipes/ivg.yaml``:

* ``corpus/ivg``: per-sample storage, ``shard.max_samples: 200`` (train in 3 shards,
  validation and test in one each);
* ``corpus/ivg-grouped``: the same with ``storage: grouped``.

A snippet fails the test by raising, or by making webdataset warn (what the README's
webdataset arguments are there to avoid; not counted: the ResourceWarnings of webdataset's
own unclosed shard files, which Python hides by default).
"""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import pytest

from tio_data.outputs.dataset_card import write_hub_files
from tio_data.pipeline import run_build

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
_TESTED = re.compile(r"^<!-- tested -->\n```python\n(.*?)^```$", re.M | re.S)


def marked_snippets(text: str) -> list[tuple[int, str]]:
    """(line number, code) of each tested python block of a markdown text."""
    return [(text.count("\n", 0, m.start(1)) + 1, m[1]) for m in _TESTED.finditer(text)]


def test_marked_snippets_are_found() -> None:
    text = "a\n<!-- tested -->\n```python\nx = 1\n```\n```python\nnot = tested\n```\n"
    assert marked_snippets(text) == [(4, "x = 1\n")]


SNIPPETS = marked_snippets(README.read_text(encoding="utf-8"))


def test_the_readme_has_marked_snippets() -> None:
    assert len(SNIPPETS) >= 6, "the 'Using a corpus' snippets are marked <!-- tested -->"


@pytest.fixture(scope="module")
def corpus(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("readme")
    for name, shard in (
        ("ivg", "{max_samples: 200}"),
        ("ivg-grouped", "{max_samples: 200, storage: grouped}"),
    ):
        recipe = root / f"{name}.yaml"
        base = REPO / "recipes" / "ivg.yaml"
        recipe.write_text(f"extends: {base}\nname: {name}\nshard: {shard}\n")
        out = root / "corpus" / name
        run_build(recipe, demo_sources, out, progress=False)
        if not (out / "README.md").exists():  # until finalize writes the hub files itself
            write_hub_files(out, json.loads((out / "manifest.json").read_text()))
    return root


@pytest.mark.slow
@pytest.mark.parametrize(("line", "code"), SNIPPETS, ids=[f"README.md:{n}" for n, _ in SNIPPETS])
def test_readme_snippet_runs(
    line: int, code: str, corpus: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    for extra in ("datasets", "torch", "wids"):  # optional extras, all in .[dev]
        if re.search(rf"\b{extra}\b", code):
            pytest.importorskip(extra)
    monkeypatch.chdir(corpus)
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        exec(compile(code, f"README.md:{line}", "exec"), {"__name__": "__readme__"})
    from_webdataset = [
        w
        for w in caught
        if "webdataset" in w.filename and not issubclass(w.category, ResourceWarning)
    ]
    assert not from_webdataset, [str(w.message) for w in from_webdataset]
