"""End-to-end build tests on generated demo sources: determinism, accounting of every
record, exclusion of evaluation images, resumability, and loading by trainers."""

from __future__ import annotations

import json
import shutil
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from tio_data.demo import GUESSWHAT_GAMES, write_demo_sources
from tio_data.pipeline import BuildError, run_build
from tio_data.pipeline import write as write_stage
from tio_data.tools.validate import validate_build

REPO = Path(__file__).resolve().parents[1]
IVG = REPO / "recipes" / "ivg.yaml"


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_demo_sources(tmp_path_factory.mktemp("src") / "demo", scale=1).root


@pytest.fixture(scope="module")
def bad_sources(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_demo_sources(
        tmp_path_factory.mktemp("bad") / "demo", scale=1, bad_records=True
    ).root


@pytest.fixture(scope="module")
def built(sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("out") / "ivg"
    run_build(IVG, sources, out, progress=False)
    return out


@pytest.fixture(scope="module")
def bad_built(bad_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("out") / "bad"
    run_build(IVG, bad_sources, out, progress=False, unknown_evaluation_images="warn")
    return out


@pytest.fixture(scope="module")
def bad_built_full(bad_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """recipes/full.yaml on the bad tree: every source, every planted bad record."""
    out = tmp_path_factory.mktemp("out") / "bad-full"
    run_build(
        REPO / "recipes" / "full.yaml",
        bad_sources,
        out,
        progress=False,
        unknown_evaluation_images="warn",
    )
    return out


def manifest_of(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


@pytest.mark.slow
def test_build_is_valid_and_complete(built: Path) -> None:
    report = validate_build(built)
    assert report.ok, report.problems
    m = manifest_of(built)
    assert report.samples == m["samples"] > 0
    # TiO's rule: the training total is a multiple of 512.
    assert m["splits"]["train"]["samples"] % 512 == 0
    assert {c["task"] for c in m["counts"]} == {
        "guesswhat_question",
        "guesswhat_answer",
        "guesswhat_grounding",
        "invig_question",
        "invig_answer",
        "invig_grounding",
    }
    # The training split beside the paper's table: every train sample in one row.
    rows = {r["source"]: r for r in m["paper_table"]}
    assert set(rows) == {"guesswhat", "invig"}
    assert sum(r["samples"] for r in rows.values()) == m["splits"]["train"]["samples"]
    assert rows["guesswhat"]["paper_samples"] == 68_700 and rows["invig"]["paper_images"] == 17_700
    assert all(0 < r["images"] <= r["records"] <= r["samples"] for r in rows.values())
    # Test sets use style 0 only.
    assert {c["style"] for c in m["counts"] if c["split"] == "test"} == {"default", "answer"}
    assert not (built / ".work").exists()
    names = sorted(p.name for p in built.glob("*.tar"))
    assert names == sorted(e["name"] for e in m["shards"])
    assert all(n.split("-")[0] in {"train", "validation", "test"} for n in names)


@pytest.mark.slow
def test_two_builds_are_byte_identical(sources: Path, built: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    run_build(IVG, sources, again, progress=False, keep_work=True)
    shutil.rmtree(again / ".work")
    assert tree_bytes(again) == tree_bytes(built)


@pytest.mark.slow
def test_worker_count_does_not_change_bytes(sources: Path, built: Path, tmp_path: Path) -> None:
    parallel = tmp_path / "parallel"
    run_build(IVG, sources, parallel, workers=2, progress=False)
    assert tree_bytes(parallel) == tree_bytes(built)


@pytest.mark.slow
def test_another_seed_changes_the_draws(sources: Path, built: Path, tmp_path: Path) -> None:
    other = tmp_path / "seed1"
    run_build(IVG, sources, other, seed=1, progress=False)
    assert manifest_of(other)["recipe"]["sha256"] != manifest_of(built)["recipe"]["sha256"]
    assert tree_bytes(other)["train-000000.tar"] != tree_bytes(built)["train-000000.tar"]


def _position(r: dict) -> tuple:
    return (r["source"], r["file"], r["line"], r["row"], r["reason"])


@pytest.mark.slow
@pytest.mark.parametrize("which", ["ivg", "full"])
def test_every_record_is_accounted_for(
    bad_sources: Path, which: str, request: pytest.FixtureRequest
) -> None:
    out = request.getfixturevalue("bad_built" if which == "ivg" else "bad_built_full")
    assert validate_build(out).ok
    m = manifest_of(out)
    rejects = [json.loads(line) for line in (out / "rejects.jsonl").read_text().splitlines()]
    # the planted rejects of the files the recipe reads (variants/ are other layouts)
    expected = [
        e
        for line in (bad_sources / "EXPECTED_REJECTS.jsonl").read_text().splitlines()
        if (e := json.loads(line))["source"] in m["sources"]
        and not e["file"].startswith("variants/")
    ]
    # (the demo plants LLaVA's bad records in one file and RefCOCO's in RefCOCO alone)
    planted_in = set(m["sources"]) - {
        "llava_instruct_150k",
        "llava_complex_reasoning_77k",
        "llava_detail_23k",
        "refcocog",
        "refcocoplus",
    }
    assert {e["source"] for e in expected} == planted_in
    # Every planted record is rejected with exactly its reason at its position, once, and
    # nothing else is rejected but the games the recipe's status filter drops.
    reported = Counter(_position(r) for r in rejects if r["reason"] != "status_filtered")
    assert reported == Counter(map(_position, expected))
    assert {r["source"] for r in rejects if r["reason"] == "status_filtered"} == {"guesswhat"}
    assert {r["stage"] for r in rejects} == {"read"}
    for source, rec in m["sources"].items():
        assert rec["read"] == rec["rejected"] + rec["excluded"] + rec["not_drawn"] + rec["used"]
        assert rec["rejected"] == sum(rec["rejected_by_reason"].values())
        # The read count is what the files hold: every line/row of every input file.
        from_inputs = sum(i["read"] for i in m["inputs"] if i["source"] == source)
        assert rec["read"] == from_inputs
        n_rejects = sum(1 for r in rejects if r["source"] == source and r["stage"] == "read")
        assert n_rejects == rec["rejected"]
    for r in rejects:
        assert r["detail"] and r["file"] and (r["line"] is not None or r["row"] is not None)
    reasons = m["rejects"]["by_reason"]
    for reason in (
        "json_malformed",
        "utf8_invalid",
        "image_missing",
        "box_zero_area",
        "box_outside_image",
        "box_nan",
        "target_not_found",
        "dialog_empty",
        "file_unreadable",
        "dialog_first_slot_not_empty",
        "dialog_parity",
        "status_filtered",
        "path_outside_sources",
        "image_not_a_file",
        "image_too_large",
        "image_format_unsupported",
        "text_has_location_token",
        "text_invalid",
        "box_malformed",
        "box_degenerate",
        "box_convention_ambiguous",
        "image_id_malformed",
        "image_id_inconsistent",
        "dialog_too_short",
        "number_out_of_range",
        "record_too_large",
    ):
        assert reasons.get(reason, 0) >= 1, reason


def _sample_image_ids(out: Path, split: str) -> set[str]:
    """Global image ids of a split's samples, from the samples' JSON (no image decoded)."""
    import tarfile

    ids = set()
    for shard in sorted(out.glob(f"{split}-*.tar")):
        with tarfile.open(shard) as tar:
            for member in tar:
                if member.name.endswith(".json"):
                    data = tar.extractfile(member).read()  # type: ignore[union-attr]
                    ids.add(json.loads(data)["image"]["global_id"])
    return ids


@pytest.mark.slow
def test_rejected_evaluation_records_keep_their_images_out_of_train(
    bad_sources: Path, bad_built: Path
) -> None:
    """The planted valid games (one rejected by the adapter, two retracted by the scan when
    their gzip member failed its CRC) are on training images no good evaluation game is on:
    their rejects alone make those images evaluation images, excluded from train."""
    import gzip

    rejects = [json.loads(line) for line in (bad_built / "rejects.jsonl").read_text().splitlines()]
    planted = [
        r
        for r in rejects
        if r["file"] == "guesswhat/guesswhat.valid.jsonl.gz" and r["reason"] != "status_filtered"
    ]
    assert [r["reason"] for r in planted] == ["box_zero_area"] + ["file_unreadable"] * 3
    on_images = [r for r in planted if r["image_id"] is not None]
    assert len(on_images) == 3 and all(r["split"] == "validation" for r in on_images)
    images = {r["image_id"] for r in on_images}
    with gzip.open(bad_sources / "guesswhat" / "guesswhat.train.jsonl.gz") as fh:
        good = [json.loads(next(fh)) for _ in range(GUESSWHAT_GAMES["train"])]  # scale 1
    kept_out = [
        g for g in good if g["status"] == "success" and f"coco.{g['image']['id']}" in images
    ]
    assert kept_out  # games that would be in train but for the rejected evaluation records
    assert images.isdisjoint(_sample_image_ids(bad_built, "train"))


def test_read_counts_match_the_source_files(sources: Path, built: Path) -> None:
    """Records read = lines of the jsonl files + rows of the parquet files."""
    import gzip

    import pyarrow.parquet as pq

    m = manifest_of(built)

    def count_lines(path: Path) -> int:
        with gzip.open(path) as fh:
            return sum(1 for line in fh if line.strip())

    lines = sum(count_lines(p) for p in (sources / "guesswhat").glob("*.jsonl.gz"))
    rows = sum(pq.ParquetFile(p).metadata.num_rows for p in (sources / "invig").rglob("*.parquet"))
    assert m["sources"]["guesswhat"]["read"] == lines
    assert m["sources"]["invig"]["read"] == rows


def _samples(out: Path, split: str | None = None):
    import webdataset as wds

    urls = [str(p) for p in sorted(out.glob(f"{split or '*'}-*.tar"))]
    return list(wds.WebDataset(urls, shardshuffle=False).decode("pil"))


@pytest.mark.slow
def test_evaluation_images_never_in_train(built: Path) -> None:
    m = manifest_of(built)
    assert m["exclusion"]["image_ids_from_evaluation_splits"] > 0
    assert sum(m["exclusion"]["excluded_records"].values()) > 0
    train = {s["json"]["image"]["global_id"] for s in _samples(built, "train")}
    evaluation = {s["json"]["image"]["global_id"] for s in _samples(built, "validation")}
    evaluation |= {s["json"]["image"]["global_id"] for s in _samples(built, "test")}
    assert train and evaluation
    assert not train & evaluation


@pytest.mark.slow
def test_user_exclude_list(sources: Path, built: Path, tmp_path: Path) -> None:
    train_ids = sorted({s["json"]["image"]["global_id"] for s in _samples(built, "train")})
    ids_file = tmp_path / "test_images.json"
    ids_file.write_text(json.dumps(train_ids[:5]))
    out = tmp_path / "excl"
    run_build(IVG, sources, out, exclude_images=ids_file, progress=False)
    m = manifest_of(out)
    assert m["exclusion"]["image_ids_from_user_list"] == 5
    assert sum(m["exclusion"]["excluded_records"].values()) > sum(
        manifest_of(built)["exclusion"]["excluded_records"].values()
    )
    assert not set(train_ids[:5]) & {
        s["json"]["image"]["global_id"] for s in _samples(out, "train")
    }


@pytest.mark.slow
def test_shards_load_with_webdataset(built: Path) -> None:
    samples = _samples(built)
    m = manifest_of(built)
    assert len(samples) == m["samples"]
    fields = {frozenset(s["json"]) for s in samples}
    assert len(fields) == 1  # the same fields in every sample
    assert {s["json"]["weight"] for s in samples} == {1.0}  # one random draw each
    s = samples[0]
    assert s["jpg"].size == (s["json"]["image"]["width"], s["json"]["image"]["height"])
    assert "." not in s["__key__"]


@pytest.mark.slow
def test_shards_load_with_datasets(built: Path) -> None:
    datasets = pytest.importorskip("datasets")
    files = {
        split: sorted(str(p) for p in built.glob(f"{split}-*.tar"))
        for split in ("train", "validation", "test")
    }
    ds = datasets.load_dataset("webdataset", data_files=files)
    m = manifest_of(built)
    for split in files:
        assert ds[split].num_rows == m["splits"][split]["samples"]
    row = ds["train"][0]
    assert row["json"]["src_text"].startswith(" \n#instruction: ")
    assert row["jpg"].size == (row["json"]["image"]["width"], row["json"]["image"]["height"])


def test_rerun_of_a_finished_build_does_nothing(sources: Path, built: Path) -> None:
    before = tree_bytes(built)
    result = run_build(IVG, sources, built, progress=False)
    assert result.skipped
    assert tree_bytes(built) == before


@pytest.mark.slow
def test_resume_after_a_crash_gives_the_same_bytes(
    sources: Path, built: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "crashy"
    real = write_stage.run_write_task

    def crash_on_second(ctx, index):  # type: ignore[no-untyped-def]
        if index == 1:
            raise KeyboardInterrupt("killed")
        return real(ctx, index)

    monkeypatch.setattr("tio_data.pipeline.run_write_task", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        run_build(IVG, sources, out, progress=False)
    assert not (out / "manifest.json").exists()
    assert not (out / "train-000000.tar").exists() or (out / ".work").exists()
    # No half-written shard looks complete: only finished shards have their final name.
    finished = {p.name for p in out.glob("*.tar")}
    assert "test-000000.tar" in finished or "train-000000.tar" in finished
    assert not any(p.name.endswith(".tar") for p in out.glob(".*tmp*"))
    monkeypatch.setattr("tio_data.pipeline.run_write_task", real)
    run_build(IVG, sources, out, progress=False)
    assert tree_bytes(out) == tree_bytes(built)


def test_out_dir_of_another_recipe_is_refused(sources: Path, built: Path, tmp_path: Path) -> None:
    recipe = tmp_path / "other.yaml"
    recipe.write_text(IVG.read_text().replace("name: ivg", "name: other"))
    with pytest.raises(BuildError, match="another recipe"):
        run_build(recipe, sources, built, progress=False)
    ids = tmp_path / "ids.json"
    ids.write_text('["coco.1"]')
    with pytest.raises(BuildError, match="exclusion list"):
        run_build(IVG, sources, built, exclude_images=ids, progress=False)


def test_validate_catches_a_corrupt_shard(built: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(built, copy)
    shard = copy / "train-000000.tar"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    report = validate_build(copy)
    assert not report.ok
    assert any("sha256" in p for p in report.problems)


def test_validate_catches_a_stray_shard(built: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy2"
    shutil.copytree(built, copy)
    shutil.copy(copy / "test-000000.tar", copy / "test-000099.tar")
    report = validate_build(copy)
    assert any("not in the manifest" in p for p in report.problems)


def _small_shards_recipe(tmp_path: Path, **replace: str) -> Path:
    text = IVG.read_text().replace("max_samples: 1000", "max_samples: 100")
    for old, new in replace.items():
        text = text.replace(old, new)
    path = tmp_path / "recipe.yaml"
    path.write_text(text)
    return path


@pytest.mark.slow
def test_sigkill_then_rerun_gives_the_same_bytes(sources: Path, tmp_path: Path) -> None:
    """A real kill -9 in the middle of the write stage, then a rerun."""
    import os
    import signal
    import subprocess
    import sys
    import time

    recipe = _small_shards_recipe(tmp_path)
    clean = tmp_path / "clean"
    run_build(recipe, sources, clean, progress=False)
    out = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-m",
        "tio_data.cli",
        "build",
        "--recipe",
        str(recipe),
        "--sources",
        str(sources),
        "--out",
        str(out),
        "--no-progress",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if len(list((out / ".work" / "write").glob("*.done"))) >= 2:
            break
        time.sleep(0.01)
    assert proc.poll() is None, "the build finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "manifest.json").exists()
    done = {p.name.removesuffix(".done") for p in (out / ".work" / "write").glob("*.done")}
    assert done
    # Every shard under its final name is complete: it is byte-identical to the clean one.
    for tar in out.glob("*.tar"):
        assert tar.read_bytes() == (clean / tar.name).read_bytes()
    run_build(recipe, sources, out, progress=False)
    assert tree_bytes(out) == tree_bytes(clean)
    assert validate_build(out).ok


@pytest.mark.slow
def test_draws_do_not_move_when_records_are_added_or_reordered(
    sources: Path, built: Path, tmp_path: Path
) -> None:
    """A record keeps its style and turn (so its key and texts) in another input order."""
    import gzip

    import pyarrow.parquet as pq

    other = tmp_path / "reordered"
    shutil.copytree(sources, other)
    train = other / "guesswhat" / "guesswhat.train.jsonl.gz"
    with gzip.open(train) as fh:
        lines = fh.read().splitlines(keepends=True)
    train.write_bytes(gzip.compress(b"".join(reversed(lines[10:])), mtime=0))
    out = tmp_path / "out"
    run_build(IVG, other, out, progress=False)

    def texts(root: Path) -> dict[str, tuple[str, str]]:
        t = pq.read_table(sorted(root.glob("train-*.parquet")))
        return {
            k: (s, g)
            for k, s, g in zip(
                t["key"].to_pylist(),
                t["src_text"].to_pylist(),
                t["tgt_text"].to_pylist(),
                strict=True,
            )
            if k.startswith("guesswhat")
        }

    before, after = texts(built), texts(out)
    common = before.keys() & after.keys()
    assert len(common) > 0.8 * len(after)
    assert {k: before[k] for k in common} == {k: after[k] for k in common}

    # ... and each (task, record) that appears in both kept its style and turn.
    def draws(keys):  # type: ignore[no-untyped-def]
        return {k.rsplit("_", 1)[0]: k.rsplit("_", 1)[1] for k in keys}

    b, a = draws(before), draws(after)
    assert all(b[r] == a[r] for r in b.keys() & a.keys())


@pytest.mark.slow
def test_expand_mode_emits_every_valid_style_and_turn(sources: Path, tmp_path: Path) -> None:
    from collections import defaultdict

    from tio_data.prompts import DialogText, expand, get_task

    recipe = _small_shards_recipe(
        tmp_path, **{"round_total_to: 512": "round_total_to: 1", "draw: random": "draw: expand"}
    )
    out = tmp_path / "expand"
    run_build(recipe, sources, out, progress=False)
    assert validate_build(out).ok
    got: dict[tuple[str, str], set[tuple[int, int]]] = defaultdict(set)
    dialogs = {}
    for s in _samples(out, "train"):
        j = s["json"]
        got[(j["task"], j["record_id"])].add((j["style_index"], j["turn"]))
        dialogs[(j["task"], j["record_id"])] = DialogText(
            tuple(u["text"] for u in j["dialog"]), j["target"]["tokens"]
        )
    assert len(got) > 100
    for (task, _), pairs in got.items():
        assert pairs == set(expand(get_task(task), dialogs[(task, _)]))
    assert any(len(p) > 2 for p in got.values())
    # shard.max_samples bounds samples (the plan enumerates every expanded sample), and
    # the shards are full but for the last of each split
    m = manifest_of(out)
    for split in m["splits"]:
        sizes = [e["samples"] for e in m["shards"] if e["split"] == split]
        assert all(n <= 100 for n in sizes) and all(n == 100 for n in sizes[:-1])
    assert m["splits"]["train"]["samples"] > 100


def _first_train_jpeg(src: Path) -> tuple[dict, Path]:
    import gzip

    with gzip.open(src / "guesswhat" / "guesswhat.train.jsonl.gz") as fh:
        game = json.loads(fh.readline())
    name = game["image"]["file_name"]
    image = src / "coco" / name.split("_")[1] / name
    assert image.read_bytes()[:3] == b"\xff\xd8\xff", "pick a JPEG for this test"
    return game, image


@pytest.mark.slow
def test_a_truncated_image_is_rejected_at_scan_time(sources: Path, tmp_path: Path) -> None:
    """The scan decodes every image in full, so a truncated JPEG is a read-stage reject and
    the plan's totals (a multiple of 512 for train) hold."""
    src = tmp_path / "src"
    shutil.copytree(sources, src)
    game, image = _first_train_jpeg(src)
    data = image.read_bytes()
    image.write_bytes(data[: len(data) * 2 // 3])
    out = tmp_path / "out"
    run_build(IVG, src, out, progress=False)
    assert validate_build(out).ok
    m = manifest_of(out)
    gw = m["sources"]["guesswhat"]
    assert gw["rejected_by_reason"]["image_corrupt"] >= 1
    assert m["rejects"]["write_stage_samples"] == {}
    assert m["splits"]["train"]["samples"] % 512 == 0
    assert m["splits"]["train"]["shortfall"] == 0
    written = {s["json"]["image"]["global_id"] for s in _samples(out)}
    assert f"coco.{game['image']['id']}" not in written


@pytest.mark.slow
def test_an_image_that_changes_after_the_scan_is_rejected_before_the_draw(
    sources: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Bytes that differ from what the scan hashed are never stored: the image stage
    refuses them (image_changed), every record that shows the image is a reject at its
    own position, and they leave the pools before the draw, so the totals hold."""
    import tio_data.pipeline as build_module

    src = tmp_path / "src"
    shutil.copytree(sources, src)
    game, image = _first_train_jpeg(src)
    real_list = build_module.list_wanted

    def list_then_change(ctx, analysis):
        n = real_list(ctx, analysis)
        image.write_bytes(image.read_bytes() + b"\0")
        return n

    monkeypatch.setattr(build_module, "list_wanted", list_then_change)
    out = tmp_path / "out"
    run_build(IVG, src, out, progress=False)
    assert validate_build(out).ok
    m = manifest_of(out)
    rejects = [json.loads(line) for line in (out / "rejects.jsonl").read_text().splitlines()]
    changed = [r for r in rejects if r["reason"] == "image_changed"]
    assert changed and all(r["stage"] == "read" and image.name in r["detail"] for r in changed)
    assert all(r["line"] is not None for r in changed if r["source"] == "guesswhat")
    assert m["rejects"]["write_stage_samples"] == {}
    train = m["splits"]["train"]
    assert train["planned"] == train["samples"] and train["samples"] % 512 == 0
    assert train["shortfall"] == 0
    gw = m["sources"]["guesswhat"]
    assert gw["rejected_by_reason"]["image_changed"] == sum(
        1 for r in changed if r["source"] == "guesswhat"
    )
    assert gw["read"] == gw["rejected"] + gw["excluded"] + gw["not_drawn"] + gw["used"]
    written = {s["json"]["image"]["global_id"] for s in _samples(out)}
    assert f"coco.{game['image']['id']}" not in written


@pytest.mark.slow
def test_the_write_stage_opens_no_source_image(
    sources: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Once the image stage has stored an image, the shards are written from its pack
    files: deleting every source image before the write stage changes nothing."""
    import tio_data.pipeline as build_module

    reference = tmp_path / "reference"
    run_build(IVG, sources, reference, progress=False)
    src = tmp_path / "src"
    shutil.copytree(sources, src)
    real_plan = build_module.make_plan

    def plan_then_delete(ctx, analysis=None):
        summary = real_plan(ctx, analysis)
        for folder in ("coco", "openimages"):
            shutil.rmtree(src / folder)
        return summary

    monkeypatch.setattr(build_module, "make_plan", plan_then_delete)
    out = tmp_path / "out"
    run_build(IVG, src, out, progress=False)
    for tar in sorted(reference.glob("*.tar")):
        assert (out / tar.name).read_bytes() == tar.read_bytes()


def test_tio_published_evaluation_list_is_accepted(sources: Path, tmp_path: Path) -> None:
    """TiO's own list of 29,827 evaluation image ids, in the form it published."""
    tio_list = REPO.parent / "shared" / "real-samples" / "openimages" / "test_images.json"
    if not tio_list.exists():
        pytest.skip(f"shared real samples not available at {tio_list}")
    out = tmp_path / "out"
    run_build(IVG, sources, out, exclude_images=tio_list, progress=False)
    m = manifest_of(out)
    assert m["exclusion"]["image_ids_from_user_list"] == len(json.loads(tio_list.read_text()))
    assert validate_build(out).ok


@pytest.mark.slow
def test_a_duplicated_record_is_rejected_once(sources: Path, tmp_path: Path) -> None:
    import gzip

    src = tmp_path / "src"
    shutil.copytree(sources, src)
    train = src / "guesswhat" / "guesswhat.train.jsonl.gz"
    with gzip.open(train) as fh:
        lines = fh.read().splitlines(keepends=True)
    train.write_bytes(gzip.compress(b"".join([*lines, lines[0]]), mtime=0))
    out = tmp_path / "out"
    run_build(IVG, src, out, progress=False)
    assert validate_build(out).ok
    rejects = [json.loads(line) for line in (out / "rejects.jsonl").read_text().splitlines()]
    dups = [r for r in rejects if r["reason"] == "duplicate_record"]
    assert [(d["file"], d["line"]) for d in dups] == [
        ("guesswhat/guesswhat.train.jsonl.gz", len(lines) + 1)
    ]
    gw = manifest_of(out)["sources"]["guesswhat"]
    assert gw["rejected_by_reason"]["duplicate_record"] == 1
    assert gw["read"] == gw["rejected"] + gw["excluded"] + gw["not_drawn"] + gw["used"]


@pytest.mark.slow
def test_overwrite_never_empties_a_foreign_folder(sources: Path, tmp_path: Path) -> None:
    out = tmp_path / "mixed"
    run_build(IVG, sources, out, progress=False)
    (out / "notes.txt").write_text("mine")
    with pytest.raises(BuildError, match="refuses to empty"):
        run_build(IVG, sources, out, overwrite=True, progress=False)
    assert (out / "notes.txt").exists() and (out / "manifest.json").exists()
    (out / "notes.txt").unlink()
    assert not run_build(IVG, sources, out, overwrite=True, progress=False).skipped


@pytest.mark.slow
def test_output_does_not_depend_on_where_the_sources_live(
    bad_sources: Path, tmp_path: Path
) -> None:
    here, there = tmp_path / "a" / "out", tmp_path / "b" / "out"
    moved = tmp_path / "elsewhere" / "deeper" / "sources"
    shutil.copytree(bad_sources, moved)
    run_build(IVG, bad_sources, here, progress=False, unknown_evaluation_images="warn")
    run_build(IVG, moved, there, progress=False, unknown_evaluation_images="warn")
    assert tree_bytes(here) == tree_bytes(there)
    assert str(bad_sources) not in (here / "rejects.jsonl").read_text()


def _tamper_first_json(built: Path, copy: Path, match: str, change) -> None:
    """Copy a build and rewrite the first sample JSON whose member name contains ``match``."""
    import io
    import tarfile

    shutil.copytree(built, copy)
    shard = copy / "train-000000.tar"
    with tarfile.open(shard) as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar]  # type: ignore[union-attr]
    done = False
    with tarfile.open(shard, "w", format=tarfile.GNU_FORMAT) as tar:
        for m, data in members:
            if not done and m.name.endswith(".json") and match in m.name:
                j = json.loads(data)
                change(j)
                data = json.dumps(j).encode()
                m.size = len(data)
                done = True
            tar.addfile(m, io.BytesIO(data))
    assert done


def test_validate_checks_the_location_tokens_in_the_texts(built: Path, tmp_path: Path) -> None:
    def three_tokens(j: dict) -> None:
        j["tgt_text"] = " region: <bin_1> <bin_2> <bin_3>"  # a group of three

    copy = tmp_path / "tokens"
    _tamper_first_json(built, copy, "grounding", three_tokens)
    problems = validate_build(copy).problems
    assert any("outside a 'region: ' group" in p for p in problems)
    assert any("sha256 does not match the manifest" in p for p in problems)


def test_validate_checks_the_structure_of_the_source_text(built: Path, tmp_path: Path) -> None:
    """A second #region: line (what an utterance with a newline would have added) and a
    line break in a target are both found."""

    def second_region(j: dict) -> None:
        j["src_text"] += "\n#region: <bin_1> <bin_2> <bin_3> <bin_4>"
        j["tgt_text"] = " yes.\n#region: no"

    copy = tmp_path / "structure"
    _tamper_first_json(built, copy, "answer", second_region)
    problems = validate_build(copy).problems
    assert any("structure of a TiO prompt" in p for p in problems)
    assert any("tgt_text has a line break that is not a '- region:' line" in p for p in problems)


@pytest.mark.slow
def test_the_post_build_leak_check_fails_the_build(
    sources: Path, built: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """If the exclusion ever let an evaluation image through (simulated: the set checked
    after writing holds a training image the plan did not exclude), the build fails before
    the manifest is written, and validate finds the same leak in a finished build."""
    import importlib

    from tio_data.errors import TioDataError
    from tio_data.io.files import sha256_file
    from tio_data.outputs.leakage import EvaluationSet

    train_id = next(s["json"]["image"]["global_id"] for s in _samples(built, "train"))
    real_read = EvaluationSet.read

    def with_a_train_image(path: Path) -> EvaluationSet:
        ev = real_read(path)
        return EvaluationSet(ev.ids | {train_id}, ev.sha256)

    finalize_stage = importlib.import_module("tio_data.pipeline.finalize")
    monkeypatch.setattr(finalize_stage.EvaluationSet, "read", staticmethod(with_a_train_image))
    out = tmp_path / "leaky"
    with pytest.raises(TioDataError, match=train_id):
        run_build(IVG, sources, out, progress=False)
    assert not (out / "manifest.json").exists()
    monkeypatch.undo()

    copy = tmp_path / "copy"
    shutil.copytree(built, copy)
    ev_path = copy / "evaluation_images.json"
    ev = json.loads(ev_path.read_text())
    ev["image_ids"] = sorted([*ev["image_ids"], train_id])
    ev_path.write_text(json.dumps(ev))
    m = manifest_of(copy)
    m["exclusion"]["file_sha256"] = sha256_file(ev_path)
    (copy / "manifest.json").write_text(json.dumps(m))
    problems = validate_build(copy).problems
    assert any("evaluation image in the training split" in p and train_id in p for p in problems)
    assert any(p.startswith("leakage (shard parquet)") for p in problems)


def test_split_names_are_checked_against_the_sources(sources: Path, tmp_path: Path) -> None:
    """A typo never excludes nothing silently: unknown names, and source splits that are
    neither train nor evaluation, are errors before any reading."""
    from tio_data.config.recipe import RecipeError

    base = IVG.read_text()
    cases = {
        "evaluation_splits: [validation, test]": "evaluation_splits: [valid, test]",
        "train_split: train": "train_split: trian",
    }
    for old, new in cases.items():
        recipe = tmp_path / "r.yaml"
        recipe.write_text(base.replace(old, new))
        with pytest.raises(RecipeError, match="is not a split of any source"):
            run_build(recipe, sources, tmp_path / "out", progress=False)
    recipe.write_text(
        base.replace("evaluation_splits: [validation, test]", "evaluation_splits: [test]")
    )
    with pytest.raises(RecipeError, match="neither train_split nor in evaluation_splits"):
        run_build(recipe, sources, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_expanded_samples_carry_their_probability_under_tios_draw(
    sources: Path, tmp_path: Path
) -> None:
    """With draw: expand the weights of a record's samples of a task sum to 1 (the style
    fixed by the recipe: its turns alone), and the seeded draws of many records converge
    to them; a random draw's sample weighs 1."""
    import random
    from collections import Counter, defaultdict

    from tio_data.core.schema import GroundingGame, ImageRef, ObjectAnn, Provenance, Utterance
    from tio_data.prompts import get_task

    recipe = _small_shards_recipe(
        tmp_path, **{"round_total_to: 512": "round_total_to: 1", "draw: random": "draw: expand"}
    )
    out = tmp_path / "expand"
    run_build(recipe, sources, out, progress=False)
    sums: dict[tuple[str, str, str], float] = defaultdict(float)
    for s in _samples(out):
        j = s["json"]
        sums[(j["split"], j["task"], j["record_id"])] += j["weight"]
    assert sums and all(abs(total - 1) < 1e-9 for total in sums.values())

    # the empirical distribution of TiO's seeded draws converges to the weights
    task = get_task("invig_question")
    texts = ["the cup please.", "is it red?", "no.", "the blue one?", "yes.", "left?", "yes."]
    dialog = [
        Utterance(speaker="human" if i % 2 == 0 else "agent", text=t)  # type: ignore[arg-type]
        for i, t in enumerate(texts)
    ]
    image = ImageRef(
        global_id="openimages.00000000000000aa",
        width=100,
        height=100,
        path="x.jpg",
        sha256="0" * 64,
        format="JPEG",
        mode="RGB",
    )
    game = GroundingGame(
        source="invig",
        split="train",
        record_id="1",
        image=image,
        objects=[ObjectAnn(id="target", box=(10, 10, 50, 50))],
        target_id="target",
        dialog=dialog,
        provenance=Provenance(file="f", row=0),
    )
    draws = task.expand(game)
    weights = {(d.style, d.turn): task.probability(game, d) for d in draws}
    assert abs(sum(weights.values()) - 1) < 1e-9
    rng = random.Random(0)
    n = 40_000
    seen = Counter((d.style, d.turn) for d in (task.draw(game, rng) for _ in range(n)))
    for key, w in weights.items():
        assert abs(seen[key] / n - w) < 0.01, (key, seen[key] / n, w)


@pytest.mark.slow
def test_epochs_materialize_independent_draws_in_shards_of_their_own(
    sources: Path, tmp_path: Path
) -> None:
    """epochs: 3 gives every drawn record three independent seeded draws: the same
    (record, task) groups in each epoch, in shards of their own (manifest shards[].epoch),
    keys ending in e1/e2, and draws that differ between epochs."""
    from collections import defaultdict

    recipe = _small_shards_recipe(
        tmp_path, **{"round_total_to: 512": "round_total_to: 512\n    epochs: 3"}
    )
    out = tmp_path / "epochs"
    run_build(recipe, sources, out, progress=False)
    assert validate_build(out).ok
    m = manifest_of(out)
    train_shards = [e for e in m["shards"] if e["split"] == "train"]
    epochs = [e["epoch"] for e in train_shards]
    assert epochs == sorted(epochs) and set(epochs) == {0, 1, 2}
    assert m["splits"]["train"]["samples"] == 3 * 512
    epoch_of = {e["name"]: e["epoch"] for e in train_shards}
    by_epoch: dict[int, dict[tuple[str, str], tuple[int, int]]] = defaultdict(dict)
    for s in _samples(out, "train"):
        j = s["json"]
        assert j["epoch"] == epoch_of[Path(s["__url__"]).name]
        assert j["key"].endswith(f"e{j['epoch']}") == (j["epoch"] > 0)
        by_epoch[j["epoch"]][(j["task"], j["record_id"])] = (j["style_index"], j["turn"])
    groups = [set(by_epoch[e]) for e in range(3)]
    assert groups[0] == groups[1] == groups[2] and len(groups[0]) == 512
    differ = sum(by_epoch[0][g] != by_epoch[1][g] for g in groups[0])
    assert differ > 0


# Recipes whose big files are cut into scan tasks of {part_mib} MiB (the sources' option).
LINES_RECIPE = """version: 1
name: lines
sources:
  guesswhat:
    adapter: guesswhat
    path: guesswhat
    images: coco
    options: {{part_mib: {part_mib}}}
  invig:
    adapter: invig
    path: variants/invig-raw
    images: openimages
    options: {{part_mib: {part_mib}}}
evaluation_splits: [validation, test]
splits:
  train:
    tasks:
      - {{source: guesswhat, task: guesswhat_question, p: 1}}
      - {{source: invig, task: invig_grounding, p: 1}}
  validation:
    tasks:
      - {{source: guesswhat, task: guesswhat_grounding, p: 1}}
      - {{source: invig, task: invig_grounding, p: 1}}
  test:
    tasks: [{{source: invig, task: invig_answer, p: 1}}]
"""
DOCUMENTS_RECIPE = """version: 1
name: parts
evaluation_splits: null
sources:
  visdial: {{adapter: visdial, path: visdial, options: {{part_mib: {part_mib}}}}}
  llava_conversation_58k:
    {{adapter: llava, path: llava, options: {{file: conversation_58k, part_mib: {part_mib}}}}}
splits:
  train:
    tasks:
      - {{source: visdial, task: visdial_answer, p: 1}}
      - {{source: llava_conversation_58k, task: llava_conversation_58k, p: 1}}
"""


def _one_task_and_many(
    recipe: str, part_mib: float, sources: Path, tmp_path: Path
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Build ``recipe`` with one scan task per file and with its big files cut into parts
    of ``part_mib``: the same shard and parquet bytes, counts and rejects (in another
    order: task order); the manifests, for the caller's checks of the inputs."""
    manifests = []
    for name, mib in (("one", 64), ("many", part_mib)):
        path = tmp_path / f"{name}.yaml"
        path.write_text(recipe.format(part_mib=mib))
        # the bad tree's cut gzip member leaves an evaluation file's rest unknown: warn
        built = run_build(
            path, sources, tmp_path / name, progress=False, unknown_evaluation_images="warn"
        )
        manifests.append(built.manifest)
    one, many = manifests
    assert many["sources"] == one["sources"] and many["counts"] == one["counts"]
    names = [
        e["name"].replace(".tar", suffix) for e in one["shards"] for suffix in (".tar", ".parquet")
    ]
    assert names
    for name in names:
        assert (tmp_path / "many" / name).read_bytes() == (tmp_path / "one" / name).read_bytes()
    assert validate_build(tmp_path / "many").ok
    rejects = [
        sorted((tmp_path / d / "rejects.jsonl").read_text().splitlines()) for d in ("one", "many")
    ]
    assert rejects[0] == rejects[1]
    return one, many


@pytest.mark.slow
@pytest.mark.parametrize("tree", ["sources", "bad_sources"])
def test_a_big_json_lines_file_in_several_scan_tasks_gives_the_same_build(
    tree: str, request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    """GuessWhat?! (gzip) and InViG raw (plain) JSON lines cut into scan tasks by byte
    offset (every part reads the file, each builds the records of the lines starting in
    its slice): the same shards, rejects and counts as one task per file, the bad tree's
    planted bad lines and gzip failures included."""

    sources = request.getfixturevalue(tree)
    one, many = _one_task_and_many(LINES_RECIPE, 0.004, sources, tmp_path)
    files = {e["file"] for e in one["inputs"]}
    assert len(one["inputs"]) == len(files) and len(many["inputs"]) >= len(files) + 10
    assert {e["file"] for e in many["inputs"]} == files
    for e in many["inputs"]:  # every part names its file's own hash
        assert e["sha256"] == next(o["sha256"] for o in one["inputs"] if o["file"] == e["file"])
    assert tree == "sources" or (tmp_path / "one" / "rejects.jsonl").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("tree", ["sources", "bad_sources"])
def test_a_big_json_document_in_several_scan_tasks_gives_the_same_shards(
    tree: str, request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    """LLaVA and VisDial documents are split into scan tasks (every part parses the
    document, each reads its share of the items): the shards are the same bytes as with
    one task per file, and every record is accounted for once."""

    sources = request.getfixturevalue(tree)
    one, many = _one_task_and_many(DOCUMENTS_RECIPE, 0.002, sources, tmp_path)
    assert len(many["inputs"]) > len(one["inputs"]) + 4
