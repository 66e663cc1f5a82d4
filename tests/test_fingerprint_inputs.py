"""Every file a build reads is an input (issue 12, item 10): the manifest's ``inputs`` list
it with its sha256, and changing it changes the manifest's ``fingerprint``.

For every adapter and every layout the demo generator writes, one build of that source
alone (through the CLI, one worker so that every read happens in the CLI's process, under
an audit hook that records the files it opens) and then, for each file of the layout, one
build with that file changed: its sha256 in ``inputs`` and the fingerprint change, the
other files' hashes do not. The byte-level changes keep each file's content (a gzip
member's mtime, a parquet file's metadata, a pickle's protocol, a trailing newline), so
each build still succeeds; RefCOCO's boxes and OpenImages' class names are changed as
values too, the two cases the issue found.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import pickle
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from tio_data.pipeline.context import inputs_digest

pytestmark = pytest.mark.slow  # builds, runs or servers: not in scripts/test.sh --quick

REPO = Path(__file__).resolve().parents[1]
TIMEOUT = 120
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png"}

# The CLI under an audit hook: every file opened under the sources root (images aside) is
# written to LOG at exit. argv: sources root, log path, then the CLI's arguments.
AUDITED_CLI = """
import atexit, json, os, sys
root, log = os.path.realpath(sys.argv[1]), sys.argv[2]
opened = set()
def hook(event, args):
    if event == "open" and isinstance(args[0], (str, bytes, os.PathLike)):
        path = os.path.realpath(os.fsdecode(args[0]))
        if path.startswith(root + os.sep):
            opened.add(os.path.relpath(path, root))
sys.addaudithook(hook)
atexit.register(lambda: open(log, "w").write(json.dumps(sorted(opened))))
sys.argv = ["tio-data", *sys.argv[3:]]
from tio_data.cli import app
app()
"""


@dataclass(frozen=True)
class Case:
    """One source alone, in one of its layouts."""

    name: str
    adapter: str
    path: str
    task: str
    options: str = "{}"
    images: str | None = None
    extra: str = ""  # more recipe text (the existence templates)


EXISTENCE = """existence:
  question: "is there any {category} in the picture?"
  answer_yes: "yes, there is."
  answer_no: "no, there is not."
"""

CASES = [
    Case("guesswhat-image", "guesswhat", "guesswhat", "guesswhat_question"),
    Case("guesswhat-picture", "guesswhat", "variants/guesswhat-picture", "guesswhat_question"),
    Case("guesswhat-hub", "guesswhat", "variants/guesswhat-hub", "guesswhat_question"),
    Case("invig-hub-v1", "invig", "invig", "invig_question"),
    Case("invig-hub-v2", "invig", "variants/invig-hub-v2", "invig_question"),
    Case("invig-hub-v3", "invig", "variants/invig-hub-v3", "invig_question"),
    Case("invig-raw", "invig", "variants/invig-raw", "invig_question"),
    Case("refcoco-refer", "refcoco", "refcoco/refcoco", "refcoco_grounding"),
    Case("refcocog-refer", "refcoco", "refcoco/refcocog", "refcoco_grounding"),
    Case("refcoco-hub", "refcoco", "variants/refcoco-hub", "refcoco_grounding"),
    Case("visdial", "visdial", "visdial", "visdial_question"),
    Case("cc_sbu_align", "cc_sbu_align", "cc_sbu_align", "cc_sbu_align_caption"),
    *(
        Case(
            f"llava-{f}", "llava", "llava", f"llava_{f.removeprefix('llava_')}", f"{{file: {f}}}"
        )
        for f in ("llava_instruct_150k", "conversation_58k", "complex_reasoning_77k", "detail_23k")
    ),
    Case("openimages-v6", "openimages", "openimages", "openimages_detection"),
    Case("openimages-v5", "openimages", "variants/openimages-v5", "openimages_detection"),
    Case("openimages-v7", "openimages", "variants/openimages-v7", "openimages_detection"),
    Case(
        "coco_instances",
        "coco_instances",
        "coco/annotations",
        "coco_existence",
        images="coco",
        extra=EXISTENCE,
    ),
]


def _llava_file(case: Case) -> str:
    return case.options.removeprefix("{file: ").removesuffix("}")


def recipe_text(case: Case) -> str:
    images = f", images: {case.images}" if case.images else ""
    if case.adapter == "openimages" and case.path != "openimages":
        images = ", images: openimages"
    return (
        f"version: 1\nname: fp-{case.name}\nseed: 0\nsources:\n"
        f"  src: {{adapter: {case.adapter}, path: {case.path}{images}, options: {case.options}}}\n"
        "train_split: train\nevaluation_splits: null\n"
        f"{case.extra}"
        "splits:\n  train:\n    round_total_to: 1\n"
        f"    tasks:\n      - {{source: src, task: {case.task}, p: 1.0}}\n"
    )


def build(
    recipe: Path, sources: Path, out: Path, log: Path | None = None
) -> tuple[dict, list[str]]:
    """The real CLI (one worker); the manifest and the files it opened under ``sources``."""
    args = ["build", "--recipe", str(recipe), "--sources", str(sources), "--out", str(out)]
    args += ["--no-progress", "--workers", "1"]
    log = log or out.with_name(out.name + ".opened.json")
    proc = subprocess.run(
        [sys.executable, "-c", AUDITED_CLI, str(sources), str(log), *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=TIMEOUT,
    )
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    manifest = json.loads((out / "manifest.json").read_text())
    return manifest, json.loads(log.read_text())


# ----------------------------------------------------------------- changing one file


def _gzip_mtime(path: Path) -> None:
    """The same lines, another gzip header (its mtime field)."""
    data = gzip.decompress(path.read_bytes())
    path.write_bytes(gzip.compress(data, mtime=1234567))


def _parquet_metadata(path: Path) -> None:
    """The same rows, another key-value entry in the parquet footer."""
    table = pq.read_table(path)
    meta = dict(table.schema.metadata or {})
    meta[b"tio-test"] = b"changed"
    pq.write_table(table.replace_schema_metadata(meta), path)


def _pickle_protocol(path: Path) -> None:
    """The same refs, pickled with another protocol (a trusted demo file: plain pickle)."""
    refs = pickle.loads(path.read_bytes())  # the test's own demo file
    path.write_bytes(pickle.dumps(refs, protocol=4))


def _trailing_newline(path: Path) -> None:
    path.write_bytes(path.read_bytes() + b"\n")


def change_one_file(path: Path) -> None:
    if path.suffix == ".gz":
        _gzip_mtime(path)
    elif path.suffix == ".parquet":
        _parquet_metadata(path)
    elif path.suffix == ".p":
        _pickle_protocol(path)
    else:  # JSON documents, JSON lines, CSV: a trailing newline is legal in each
        _trailing_newline(path)


def hashes(manifest: dict) -> dict[str, str | None]:
    return {i["file"]: i["sha256"] for i in manifest["inputs"]}


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def tree(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A private copy of the demo tree: each test changes a file and puts it back."""
    root = tmp_path_factory.mktemp("fp") / "sources"
    shutil.copytree(demo_sources, root)
    return root


def _restoring(path: Path) -> Callable[[], None]:
    saved = path.read_bytes()
    return lambda: path.write_bytes(saved)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_every_file_read_is_an_input_and_changes_the_fingerprint(
    case: Case, tree: Path, tmp_path: Path
) -> None:
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(recipe_text(case))
    base, opened = build(recipe, tree, tmp_path / "base")
    inputs = hashes(base)
    assert "inputs_sha256" in base["fingerprint"]
    # every file the build opened (images aside) is an input, with its real sha256
    read = {f for f in opened if Path(f).suffix.lower() not in IMAGE_SUFFIXES}
    assert read, opened
    assert read <= set(inputs), (sorted(read - set(inputs)), sorted(inputs))
    for name, digest in inputs.items():
        assert digest == sha256(tree / name), name
    if case.adapter == "refcoco" and "refer" in case.name:
        assert f"{case.path}/instances.json" in inputs
    if case.adapter == "openimages":
        assert any("class-descriptions" in f for f in inputs), inputs
    if case.adapter == "llava":
        assert set(inputs) == {f"llava/{_llava_file(case)}.json"}

    if case.adapter == "refcoco" and "refer" in case.name:
        assert f"{case.path}/instances.json" in read  # the audit sees side files
    if case.adapter == "openimages":
        assert any("class-descriptions" in f for f in read), read

    # every file changed (in bytes, not in content): every hash follows its file's bytes,
    # and the fingerprint changes (test_inputs_digest_covers_every_entry: any one entry)
    restores = [_restoring(tree / name) for name in sorted(inputs)]
    try:
        for name in sorted(inputs):
            change_one_file(tree / name)
        expected = {name: sha256(tree / name) for name in inputs}
        changed, _ = build(recipe, tree, tmp_path / "changed")
    finally:
        for restore in restores:
            restore()
    now = hashes(changed)
    assert now == expected
    assert all(now[name] != inputs[name] for name in inputs)
    assert changed["fingerprint"]["inputs_sha256"] != base["fingerprint"]["inputs_sha256"]
    # the configuration part is the same build: only the inputs digest moved
    same = {k: v for k, v in changed["fingerprint"].items() if k != "inputs_sha256"}
    assert same == {k: v for k, v in base["fingerprint"].items() if k != "inputs_sha256"}


def test_inputs_digest_covers_every_entry(tree: Path, tmp_path: Path) -> None:
    """The fingerprint's inputs digest changes with any one entry's sha256 or size, of a
    records file or a side file (the manifest of a real build, one entry at a time)."""
    case = next(c for c in CASES if c.name == "refcoco-refer")
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(recipe_text(case))
    m, _ = build(recipe, tree, tmp_path / "out")
    assert m["fingerprint"]["inputs_sha256"] == inputs_digest(m["inputs"])
    assert {i["kind"] for i in m["inputs"]} == {"records", "side"}
    for k in range(len(m["inputs"])):
        for field, value in (("sha256", "0" * 64), ("bytes", -1)):
            edited = [dict(i) for i in m["inputs"]]
            edited[k][field] = value
            assert inputs_digest(edited) != m["fingerprint"]["inputs_sha256"]


# ----------------------------------------------------------------- the two cases


def test_shifting_every_refcoco_box_changes_the_fingerprint(tree: Path, tmp_path: Path) -> None:
    """instances.json: every box one pixel to the right changes the shards, and now also
    the instances.json entry of ``inputs`` and the fingerprint."""
    case = next(c for c in CASES if c.name == "refcoco-refer")
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(recipe_text(case))
    base, _ = build(recipe, tree, tmp_path / "base")
    path = tree / case.path / "instances.json"
    restore = _restoring(path)
    try:
        doc = json.loads(path.read_text())
        for ann in doc["annotations"]:
            ann["bbox"][0] += 1
        path.write_text(json.dumps(doc))
        shifted, _ = build(recipe, tree, tmp_path / "shifted")
    finally:
        restore()
    name = f"{case.path}/instances.json"
    assert hashes(shifted)[name] != hashes(base)[name]
    assert shifted["fingerprint"] != base["fingerprint"]
    assert [s["sha256"] for s in shifted["shards"]] != [s["sha256"] for s in base["shards"]]


def test_renaming_an_openimages_class_changes_the_fingerprint(tree: Path, tmp_path: Path) -> None:
    case = next(c for c in CASES if c.name == "openimages-v6")
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(recipe_text(case))
    base, _ = build(recipe, tree, tmp_path / "base")
    path = tree / "openimages" / "class-descriptions-boxable.csv"
    restore = _restoring(path)
    try:
        lines = path.read_text().splitlines(keepends=True)
        label, name = lines[0].split(",", 1)
        lines[0] = f"{label},Renamed {name}"
        path.write_text("".join(lines))
        renamed, _ = build(recipe, tree, tmp_path / "renamed")
    finally:
        restore()
    file = "openimages/class-descriptions-boxable.csv"
    entry = next(i for i in renamed["inputs"] if i["file"] == file)
    assert entry["kind"] == "side" and entry["split"] is None and entry["read"] == 0
    assert hashes(renamed)[file] != hashes(base)[file]
    assert renamed["fingerprint"] != base["fingerprint"]
