"""``tio-data export``: a demo build's boxes in every other model's box language.

Built once per module: the ivg demo build (per_sample storage: grounding, answer and
question tasks, boxes in ``#region:`` lines and ``region:`` answers) and a detection build
in grouped storage (OpenImages answers listing several boxes, one ``- region:`` line
each). Each export is checked against its source: the same keys, order and image bytes,
the same number of boxes per text, the text outside the boxes unchanged, each box within
the format's quantization of the source box, the parquet and stats beside each shard and
a manifest of its own; byte-identical on rerun; the output-folder rules of a build."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tarfile
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

import tio_data.tools.box_language as export_module
from tio_data.cli import app
from tio_data.core.boxes import BOX_FORMATS, bins_to_normalized, normalized_to_pixel
from tio_data.errors import UnknownNameError
from tio_data.io.shard_writer import ShardWriter
from tio_data.pipeline import run_build
from tio_data.tools.box_language import ExportError, export_build, rewrite_text
from tio_data.tools.validate import validate_build

REPO = Path(__file__).resolve().parents[1]
TIO_SPAN = re.compile(r"<bin_(\d+)> <bin_(\d+)> <bin_(\d+)> <bin_(\d+)>")
# Each language's box, as its model writes it (written from the grammar, not the code).
GRAMMAR = {
    "tio": r"<bin_\d+> <bin_\d+> <bin_\d+> <bin_\d+>",
    "qwen-vl": r"<box>\(\d+,\d+\),\(\d+,\d+\)</box>",
    "qwen2.5-vl": r"\[\d+, \d+, \d+, \d+\]",
    "florence2": r"(?:<loc_\d{1,3}>){4}",
    "kosmos2": r"<object><patch_index_\d{4}><patch_index_\d{4}></object>",
    "paligemma": r"(?:<loc\d{4}>){4}",
    "shikra": r"\[[01]\.\d{3},[01]\.\d{3},[01]\.\d{3},[01]\.\d{3}\]",
    "ferret": r"\[\d+, \d+, \d+, \d+\]",
}
REWRITTEN = ("src_text", "tgt_text", "target", "box_format")
TWO_SHIKRA_BOXES = "[0.100,0.100,0.200,0.200] [0.300,0.300,0.400,0.400]"
DETECTION = """version: 1
name: detection
seed: 0
sources:
  openimages: {adapter: openimages, path: openimages}
train_split: train
splits:
  train:
    round_total_to: 1
    tasks:
      - {source: openimages, task: openimages_detection, p: 1.0}
shard:
  max_samples: 16
  storage: grouped
"""
runner = CliRunner()


@pytest.fixture(scope="module")
def ivg(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ivg") / "out"
    run_build(REPO / "recipes" / "ivg.yaml", demo_sources, out, progress=False)
    return out


@pytest.fixture(scope="module")
def detection(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("detection")
    (folder / "detection.yaml").write_text(DETECTION)
    run_build(folder / "detection.yaml", demo_sources, folder / "out", progress=False)
    return folder / "out"


def manifest_of(folder: Path) -> dict[str, Any]:
    return json.loads((folder / "manifest.json").read_text())


def tar_items(path: Path) -> list[tuple[str, bytes, dict[str, Any]]]:
    """(key, jpg bytes, JSON) per tar item, in order."""
    with tarfile.open(path) as tar:
        members = tar.getmembers()
        data = {m.name: tar.extractfile(m).read() for m in members}  # type: ignore[union-attr]
    keys = [m.name.removesuffix(".json") for m in members if m.name.endswith(".json")]
    return [(k, data[f"{k}.jpg"], json.loads(data[f"{k}.json"])) for k in keys]


def samples_of(folder: Path) -> list[tuple[str, bytes, dict[str, Any]]]:
    """(shard, image bytes, sample) per sample of a build or export, in shard order."""
    out = []
    for entry in manifest_of(folder)["shards"]:
        for _, jpg, doc in tar_items(folder / entry["name"]):
            for sample in doc.get("samples", [doc]):
                out.append((entry["name"], jpg, sample))
    return out


def tio_boxes(text: str, width: int, height: int) -> list[tuple[float, ...]]:
    return [
        normalized_to_pixel(bins_to_normalized([int(g) for g in m.groups()]), width, height)
        for m in TIO_SPAN.finditer(text)
    ]


def within(got: tuple[float, ...], want: tuple[float, ...], bound: tuple[float, float]) -> bool:
    return all(
        abs(g - w) <= bound[i % 2] + 1e-9 for i, (g, w) in enumerate(zip(got, want, strict=True))
    )


def files_of(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def check_export(source: Path, dest: Path, name: str) -> list[dict[str, Any]]:
    """Every check an export must pass against its source; returns the exported samples."""
    fmt = BOX_FORMATS[name]
    manifest, src_manifest = manifest_of(dest), manifest_of(source)
    assert manifest["kind"] == "export" and manifest["box_format"]["name"] == name
    assert manifest["source"]["manifest_sha256"] == sha256(source / "manifest.json")
    assert manifest["storage"] == src_manifest["storage"]
    assert manifest["samples"] == src_manifest["samples"]
    assert [e["name"] for e in manifest["shards"]] == [e["name"] for e in src_manifest["shards"]]
    for entry in manifest["shards"]:
        assert sha256(dest / entry["name"]) == entry["sha256"]
        assert (dest / entry["name"]).stat().st_size == entry["bytes"]
    assert sorted(p.name for p in dest.iterdir()) == sorted([*manifest["files"], "manifest.json"])
    for side in ("rejects.jsonl", "evaluation_images.json"):
        assert (dest / side).read_bytes() == (source / side).read_bytes()
        assert manifest["side_files"][side] == sha256(dest / side)
    report = validate_build(dest)
    assert report.ok, report.problems[:5]
    assert report.samples == manifest["samples"]

    old, new = samples_of(source), samples_of(dest)
    assert [(s, o["key"]) for s, _, o in old] == [(s, n["key"]) for s, _, n in new]
    boxes = exact = 0
    for (_, old_jpg, o), (_, new_jpg, n) in zip(old, new, strict=True):
        assert new_jpg == old_jpg  # the image bytes, copied
        assert {k: v for k, v in n.items() if k not in REWRITTEN} == {
            k: v for k, v in o.items() if k not in REWRITTEN
        }
        assert n["box_format"] == name
        w, h = o["image"]["width"], o["image"]["height"]
        bound = fmt.error_bound(w, h)
        for field in ("src_text", "tgt_text"):
            before, after = o[field], n[field]
            # the text outside the boxes is kept byte for byte
            assert TIO_SPAN.sub("\0", before) == re.sub(GRAMMAR[name], "\0", after)
            if name != "tio":
                assert "<bin_" not in after
            decoded = fmt.decode(after, w, h)
            assert len(decoded) == len(TIO_SPAN.findall(before))  # as many boxes
            for span, got in zip(TIO_SPAN.finditer(before), decoded, strict=True):
                boxes += 1
                if o["target"] is not None and span.group(0) == o["target"]["tokens"]:
                    exact += 1  # the target: re-encoded from the exact pixel box
                    assert within(got, tuple(o["target"]["box"]), bound)
                else:  # decoded from TiO's tokens first
                    assert within(got, tio_boxes(span.group(0), w, h)[0], bound)
        if o["target"] is None:
            assert n["target"] is None
        else:
            assert n["target"]["box"] == o["target"]["box"]
            assert n["target"]["tokens"] == fmt.encode(o["target"]["box"], w, h)
            (target,) = fmt.decode(n["target"]["tokens"], w, h)
            assert within(target, tuple(o["target"]["box"]), bound)
    counts = manifest["boxes"]
    assert (counts["boxes"], counts["from_target_box"]) == (boxes, exact)
    assert counts["from_tokens"] == boxes - exact

    new_samples = [n for _, _, n in new]
    for entry in manifest["shards"]:
        stem = entry["name"].removesuffix(".tar")
        table = pq.read_table(dest / f"{stem}.parquet").to_pylist()
        rows = {r["key"]: r for r in table}
        source_rows = pq.read_table(source / f"{stem}.parquet").to_pylist()
        assert [r["key"] for r in table] == [r["key"] for r in source_rows]
        for row, src_row in zip(table, source_rows, strict=True):
            kept = ("src_text", "tgt_text", "target_tokens", "box_format")
            assert {k: v for k, v in row.items() if k not in kept} == {
                k: v for k, v in src_row.items() if k not in kept
            }
        for s in (s for s in new_samples if s["key"] in rows):
            row = rows[s["key"]]
            assert (row["src_text"], row["tgt_text"], row["box_format"]) == (
                s["src_text"],
                s["tgt_text"],
                name,
            )
            assert row["target_tokens"] == (s["target"]["tokens"] if s["target"] else None)
        stats = json.loads((dest / f"{stem}.stats.json").read_text())
        source_stats = json.loads((source / f"{stem}.stats.json").read_text())
        assert (stats["sha256"], stats["bytes"]) == (entry["sha256"], entry["bytes"])
        assert {k: v for k, v in stats.items() if k not in ("sha256", "bytes")} == {
            k: v for k, v in source_stats.items() if k not in ("sha256", "bytes")
        }
    return new_samples


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BOX_FORMATS))
def test_every_box_of_the_ivg_build_is_rewritten_and_nothing_else(
    ivg: Path, tmp_path: Path, name: str
) -> None:
    dest = tmp_path / name
    manifest = export_build(ivg, name, dest, overwrite=False, progress=False)
    assert manifest == manifest_of(dest)
    samples = check_export(ivg, dest, name)
    boxes = manifest["boxes"]
    # every box of ivg is a sample's target (a region answer or a #region: line)
    assert boxes["boxes"] == boxes["from_target_box"] > 0
    assert boxes["targets"] == sum(s["target"] is not None for s in samples)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BOX_FORMATS))
def test_a_detection_answer_keeps_all_its_boxes_in_grouped_storage(
    detection: Path, tmp_path: Path, name: str
) -> None:
    dest = tmp_path / name
    manifest = export_build(detection, name, dest, overwrite=False, progress=False)
    assert manifest["storage"] == "grouped"
    samples = check_export(detection, dest, name)
    most = max(samples, key=lambda s: len(BOX_FORMATS[name].decode(s["tgt_text"], 1000, 1000)))
    assert len(BOX_FORMATS[name].decode(most["tgt_text"], 1000, 1000)) >= 3
    assert most["tgt_text"].count("\n- region: ") >= 3  # one line per box, as TiO wrote it
    assert manifest["boxes"]["from_tokens"] == manifest["boxes"]["boxes"] > 0  # no pixel box
    for entry in manifest["shards"]:  # the same groups: one item per image, same image
        old, new = tar_items(detection / entry["name"]), tar_items(dest / entry["name"])
        assert [(k, j, d["image"]) for k, j, d in old] == [(k, j, d["image"]) for k, j, d in new]
        assert [len(d["samples"]) for _, _, d in old] == [len(d["samples"]) for _, _, d in new]


def test_the_tio_export_is_the_build_with_its_format_named(ivg: Path, tmp_path: Path) -> None:
    export_build(ivg, "tio", tmp_path / "tio", overwrite=False, progress=False)
    for (_, _, old), (_, _, new) in zip(samples_of(ivg), samples_of(tmp_path / "tio"), strict=True):
        assert new == {**old, "box_format": "tio"}


@pytest.mark.slow
def test_the_export_is_deterministic_and_a_rerun_reuses_it(ivg: Path, tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    export_build(ivg, "paligemma", a, overwrite=False, progress=False)
    export_build(ivg, "paligemma", b, overwrite=False, progress=False)
    assert files_of(a) == files_of(b)
    mtimes = {p.name: p.stat().st_mtime_ns for p in a.iterdir()}
    again = export_build(ivg, "paligemma", a, overwrite=False, progress=False)
    assert again == manifest_of(a)
    assert {p.name: p.stat().st_mtime_ns for p in a.iterdir()} == mtimes  # nothing rewritten
    export_build(ivg, "paligemma", a, overwrite=True, progress=False)
    assert files_of(a) == files_of(b)


@pytest.mark.slow
def test_a_killed_export_is_redone(
    ivg: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Killed while moving its files into DEST (2 of them moved, no manifest): the next run
    recognises them as its own and redoes the export."""
    clean = tmp_path / "clean"
    export_build(ivg, "ferret", clean, overwrite=False, progress=False)

    class Killed(Exception):
        pass

    moved: list[Path] = []

    class KilledOs:
        """The os module, but for a kill after two of the final moves into DEST."""

        def __getattr__(self, name: str) -> Any:
            return getattr(os, name)

        @staticmethod
        def replace(src: Path, dst: Path) -> None:
            if len(moved) == 2:
                raise Killed
            moved.append(dst)
            os.replace(src, dst)

    dest = tmp_path / "dest"
    monkeypatch.setattr(export_module, "os", KilledOs())
    with pytest.raises(Killed):
        export_build(ivg, "ferret", dest, overwrite=False, progress=False)
    monkeypatch.undo()
    assert not (dest / "manifest.json").exists() and len(moved) == 2
    export_build(ivg, "ferret", dest, overwrite=False, progress=False)
    assert files_of(dest) == files_of(clean)


@pytest.mark.slow
def test_the_output_folder_rules_are_the_builds(ivg: Path, detection: Path, tmp_path: Path) -> None:
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(ExportError, match="not empty and is not a tio-data output"):
        export_build(ivg, "kosmos2", foreign, overwrite=True, progress=False)
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]

    dest = tmp_path / "dest"
    export_build(ivg, "florence2", dest, overwrite=False, progress=False)
    with pytest.raises(ExportError, match="holds another export; use another --out or --overwrite"):
        export_build(ivg, "kosmos2", dest, overwrite=False, progress=False)
    (dest / "notes.txt").write_text("mine")
    with pytest.raises(ExportError, match=re.escape("entries tio-data did not write: notes.txt")):
        export_build(ivg, "kosmos2", dest, overwrite=True, progress=False)
    assert manifest_of(dest)["box_format"]["name"] == "florence2"  # nothing was deleted
    (dest / "notes.txt").unlink()
    export_build(ivg, "kosmos2", dest, overwrite=True, progress=False)
    assert manifest_of(dest)["box_format"]["name"] == "kosmos2"
    check_export(ivg, dest, "kosmos2")

    a_build = tmp_path / "a-build"
    shutil.copytree(detection, a_build)
    with pytest.raises(ExportError, match="holds a tio-data build"):
        export_build(ivg, "shikra", a_build, overwrite=False, progress=False)
    export_build(ivg, "shikra", a_build, overwrite=True, progress=False)
    check_export(ivg, a_build, "shikra")

    with pytest.raises(ExportError, match="outside the build"):
        export_build(ivg, "shikra", ivg, overwrite=True, progress=False)
    with pytest.raises(ExportError, match="outside the build"):
        export_build(ivg, "shikra", ivg / "exported", overwrite=True, progress=False)
    with pytest.raises(
        ExportError, match=re.escape("is an export (box format kosmos2); export from the")
    ):
        export_build(dest, "tio", tmp_path / "again", overwrite=False, progress=False)
    with pytest.raises(ExportError, match=re.escape("(no manifest.json)")):
        export_build(foreign, "tio", tmp_path / "again", overwrite=False, progress=False)
    with pytest.raises(UnknownNameError, match=re.escape("known: tio, qwen-vl, qwen2.5-vl")):
        export_build(ivg, "qwen3-vl", tmp_path / "again", overwrite=False, progress=False)


def test_a_changed_shard_is_refused(ivg: Path, tmp_path: Path) -> None:
    changed = tmp_path / "changed"
    shutil.copytree(ivg, changed)
    tar = changed / "validation-000000.tar"
    data = bytearray(tar.read_bytes())
    data[512 + 100] ^= 0xFF  # inside the first image's bytes: still a readable tar
    tar.write_bytes(bytes(data))
    with pytest.raises(ExportError, match="not the shard its manifest lists"):
        export_build(changed, "qwen-vl", tmp_path / "dest", overwrite=False, progress=False)


def test_rewrite_text_takes_the_exact_target_box_and_refuses_stray_tokens() -> None:
    """On a 3000 px side a TiO bin is 3 px: x1 = 1001.6 is bin 334, which decodes to 1003.0.
    Ferret writes int(v * 1000 / 3000): 333 from the exact box, 334 from the tokens."""
    fmt = BOX_FORMATS["ferret"]
    tokens = "<bin_334> <bin_200> <bin_800> <bin_899>"
    target = {"box": [1001.6, 601.0, 2401.0, 2701.0], "tokens": tokens}
    text = f" region: {tokens}"
    assert rewrite_text(text, fmt, 3000, 3000, target, where="s") == (
        " region: [333, 200, 800, 900]",
        1,
        1,
    )
    assert rewrite_text(text, fmt, 3000, 3000, None, where="s") == (
        " region: [334, 200, 800, 899]",
        1,
        0,
    )
    with pytest.raises(
        ExportError, match=re.escape("s: 1 location token(s) outside a four-token box")
    ):
        rewrite_text("a <bin_1> <bin_2> <bin_3> <bin_4> <bin_5>", fmt, 10, 10, None, where="s")
    with pytest.raises(ExportError, match="bin out of range"):
        rewrite_text("<bin_1000> <bin_2> <bin_3> <bin_4>", fmt, 10, 10, None, where="s")


def test_the_command(ivg: Path, tmp_path: Path) -> None:
    help_ = runner.invoke(app, ["export", "--help"], terminal_width=200)
    assert help_.exit_code == 0
    assert "Example: tio-data export" in help_.output and "--box-format" in help_.output
    listed = re.sub(r"[\s│]+", " ", help_.output)  # rich wraps the option's help in a box
    assert all(name in listed for name in BOX_FORMATS)  # the help lists every language
    dest = tmp_path / "cli"
    ok = runner.invoke(
        app, ["export", str(ivg), "--box-format", "florence2", "--out", str(dest), "--no-progress"]
    )
    assert ok.exit_code == 0, ok.output
    assert "florence2" in ok.output and manifest_of(dest)["box_format"]["name"] == "florence2"
    bad = runner.invoke(app, ["export", str(ivg), "--box-format", "yolo", "--out", str(dest)])
    assert bad.exit_code == 2
    assert "error: unknown box format 'yolo'; known: tio, qwen-vl" in bad.output


# ---------------------------------------------------------------- validating an export


def _edit_first_sample(dest: Path, edit: Any) -> str:
    """Rewrite the first train shard of ``dest`` with ``edit(sample)`` applied to its first
    sample, and update its manifest entry and stats.json to the new bytes: only the
    sample-level checks can then find what changed. Returns the sample's key."""
    manifest = manifest_of(dest)
    entry = next(e for e in manifest["shards"] if e["split"] == "train")
    items = tar_items(dest / entry["name"])
    key = items[0][0]
    with ShardWriter(dest / entry["name"]) as out:
        for i, (k, jpg, doc) in enumerate(items):
            out.add(k, {"jpg": jpg, "json": json.dumps(edit(doc) if i == 0 else doc).encode()})
    entry.update(bytes=out.bytes, sha256=out.sha256)
    (dest / "manifest.json").write_text(json.dumps(manifest, indent=1))
    stats_path = dest / entry["name"].replace(".tar", ".stats.json")
    stats = json.loads(stats_path.read_text())
    stats.update(bytes=out.bytes, sha256=out.sha256)
    stats_path.write_text(json.dumps(stats))
    return key


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "edit", "problem"),
    [
        ("qwen-vl", lambda d: {**d, "box_format": "florence2"}, "box_format 'florence2' is not"),
        (
            "florence2",
            lambda d: {
                **d,
                "target": {**d["target"], "tokens": "<loc_0><loc_0><loc_999><loc_999>"},
            },
            "not within florence2's error bound",
        ),
        (
            "paligemma",
            lambda d: {**d, "tgt_text": d["tgt_text"] + " <bin_1> <bin_2> <bin_3> <bin_4>"},
            "tgt_text still has TiO location tokens",
        ),
        (
            "shikra",
            lambda d: {
                **d,
                "target": {**d["target"], "tokens": TWO_SHIKRA_BOXES},
            },
            "target tokens hold 2 boxes in shikra, not one",
        ),
        ("ferret", lambda d: {k: v for k, v in d.items() if k != "box_format"}, "ExportedSample"),
        (
            "kosmos2",
            lambda d: {**d, "src_text": d["src_text"] + "\n#instruction: x"},
            "structure of a TiO prompt",
        ),
    ],
)
def test_validate_finds_what_an_edited_export_gets_wrong(
    ivg: Path, tmp_path: Path, name: str, edit: Any, problem: str
) -> None:
    dest = tmp_path / name
    export_build(ivg, name, dest, overwrite=False, progress=False)

    def with_target(doc: dict[str, Any]) -> dict[str, Any]:
        assert doc["target"] is not None  # the first train sample of ivg has a box
        return edit(doc)

    key = _edit_first_sample(dest, with_target)
    problems = validate_build(dest).problems
    assert problems and all(key in p for p in problems), problems
    assert any(problem in p for p in problems), problems


def test_validate_checks_the_files_an_export_copied(ivg: Path, tmp_path: Path) -> None:
    dest = tmp_path / "qwen-vl"
    export_build(ivg, "qwen-vl", dest, overwrite=False, progress=False)
    (dest / "rejects.jsonl").write_text("")
    evaluation = json.loads((dest / "evaluation_images.json").read_text())
    (dest / "evaluation_images.json").write_text(json.dumps(evaluation) + " ")
    problems = validate_build(dest).problems
    assert any(p.startswith("rejects.jsonl: ") for p in problems), problems
    assert "evaluation_images.json: sha256 does not match the manifest" in problems


@pytest.mark.slow
def test_validate_finds_an_evaluation_image_in_an_exports_training_split(
    ivg: Path, tmp_path: Path
) -> None:
    """The leakage check of a build, on the export: a training sample moved onto a test
    image (with its parquet row) is found, by id and by content."""
    dest = tmp_path / "florence2"
    export_build(ivg, "florence2", dest, overwrite=False, progress=False)
    test_image = next(d["image"] for _, _, d in samples_of(dest) if d["split"] == "test")
    manifest = manifest_of(dest)
    entry = next(e for e in manifest["shards"] if e["split"] == "train")
    parquet = dest / entry["name"].replace(".tar", ".parquet")
    table = pq.read_table(parquet)
    ids = table.column("image_id").to_pylist()
    ids[0] = test_image["global_id"]
    table = table.set_column(table.schema.get_field_index("image_id"), "image_id", [ids])
    pq.write_table(table, parquet)
    problems = validate_build(dest).problems
    assert any("leakage" in p and test_image["global_id"] in p for p in problems), problems


@pytest.mark.slow
def test_an_export_has_a_dataset_card_that_datasets_loads(ivg: Path, tmp_path: Path) -> None:
    import datasets

    dest = tmp_path / "paligemma"
    manifest = export_build(ivg, "paligemma", dest, overwrite=False, progress=False)
    card = (dest / "README.md").read_text()
    assert "paligemma" in card.split("---")[1]  # the YAML header's pretty_name
    assert manifest["box_format"]["example"] in card and "## Boxes: paligemma" in card
    for split in manifest["splits"]:
        assert (dest / f"{split}.shards.txt").is_file() and (dest / f"{split}.wids.json").is_file()
    ds = datasets.load_dataset(str(dest), cache_dir=str(tmp_path / "hf"))
    assert {s: ds[s].num_rows for s in ds} == {
        s: i["samples"] for s, i in manifest["splits"].items()
    }
    assert ds["train"].features["json"]["box_format"] == datasets.Value("string")
    row = ds["train"][0]
    assert row["json"]["box_format"] == "paligemma"
    w, h = row["jpg"].size
    (box,) = BOX_FORMATS["paligemma"].decode(row["json"]["target"]["tokens"], w, h)
    assert within(
        box, tuple(row["json"]["target"]["box"]), BOX_FORMATS["paligemma"].error_bound(w, h)
    )
