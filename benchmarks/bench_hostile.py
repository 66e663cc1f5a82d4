"""Cost of the hostile inputs of issue 12 against a clean build of the same tree.

Each case is a small edit of a scale-1 demo tree (`make-demo-sources --scale 1`), built
by the real CLI in a fresh process with a trimmed recipe (`extends: full`, only the
sources the case touches, `round_total_to: 1`), beside a clean build of the unedited
tree with the same recipe (the baseline, run in the same command). For each case: wall
time, the ratio to its baseline, the peak RSS of the build's process tree (the largest
process, `wait4`'s ru_maxrss), the exit code, and the rejects the edit added (reason:
count). The targets: peak RSS <= 1 GiB, time <= 2x the clean build (plus a few seconds
for cases that add legal bytes the build must read, e.g. a 12 MiB value).

Usage: .venv/bin/python benchmarks/bench_hostile.py [--only CASE ...] [--json results.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FULL = REPO / "recipes" / "full.yaml"
GIB = 1 << 30
TIMEOUT = 900  # seconds per build: a case still running then is reported as a hang

# The recipe sources each case's trimmed recipe keeps.
LLAVA = ("llava_instruct_150k",)
VISDIAL = ("visdial",)
OPENIMAGES = ("openimages",)
REFCOCO = ("refcoco", "llava_instruct_150k")


def _recipe(folder: Path, keep: tuple[str, ...]) -> Path:
    """full.yaml with only ``keep`` left, every record drawn (round_total_to: 1)."""
    import yaml

    base = yaml.safe_load(FULL.read_text())
    drop = sorted(set(base["sources"]) - set(keep))
    kept = {
        name: split for name, split in base["splits"].items()
        if any(t["source"] in keep for t in split["tasks"])
    }
    splits = {name: {"round_total_to": 1} for name, split in kept.items()
              if "round_total_to" in split}
    text = {"version": 1, "name": "hostile-" + "-".join(keep), "extends": str(FULL),
            "remove_splits": sorted(set(base["splits"]) - set(kept)),
            "remove_sources": drop, "splits": splits}
    path = folder / f"recipe-{'-'.join(keep)}.yaml"
    path.write_text(yaml.safe_dump(text, sort_keys=False))
    return path


@dataclass
class Run:
    seconds: float
    rss_mib: float
    rc: int
    rejects: Counter[str]
    samples: int
    last_line: str


def _build(recipe: Path, sources: Path, out: Path) -> Run:
    cmd = [sys.executable, "-m", "tio_data.cli", "build", "--recipe", str(recipe),
           "--sources", str(sources), "--out", str(out), "--workers", "1", "--no-progress"]
    start = time.perf_counter()
    with open(out.parent / f"{out.name}.log", "wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
        deadline = start + TIMEOUT
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.perf_counter() > deadline:
                proc.kill()
                pid, status, usage = os.wait4(proc.pid, 0)
                break
            time.sleep(0.05)
    seconds = time.perf_counter() - start
    rc = os.waitstatus_to_exitcode(status)
    lines = (out.parent / f"{out.name}.log").read_text(errors="replace").strip().splitlines()
    rejects: Counter[str] = Counter()
    samples = 0
    manifest = out / "manifest.json"
    if rc == 0 and manifest.is_file():
        m = json.loads(manifest.read_text())
        rejects.update(m["rejects"]["by_reason"])
        samples = m["samples"]
    return Run(seconds, usage.ru_maxrss / 1024, rc, rejects, samples, lines[-1] if lines else "")


# --------------------------------------------------------------------------- cases
# Each edits a copy of the demo tree in place; the builder's inputs are the tree and the
# recipe, nothing else.


def _llava_items(tree: Path) -> tuple[Path, list]:
    path = tree / "llava" / "llava_instruct_150k.json"
    return path, json.loads(path.read_text())


def _llava_value(size: int) -> Callable[[Path], None]:
    def edit(tree: Path) -> None:
        path, items = _llava_items(tree)
        items[0]["conversations"][1]["value"] = "a" * size
        path.write_text(json.dumps(items))

    return edit


def _llava_literal(literal: str) -> Callable[[Path], None]:
    """A raw value no encoder writes (1e400, an integer >= 2**63) in item 1."""

    def edit(tree: Path) -> None:
        path, items = _llava_items(tree)
        items[1]["extra"] = "@@"
        path.write_text(json.dumps(items).replace('"@@"', literal))

    return edit


def _visdial_extra(tree: Path) -> None:
    path = tree / "visdial" / "visdial_1.0_train.json"
    doc = json.loads(path.read_text())
    doc["data"]["dialogs"][0]["extra"] = "@@"
    path.write_text(json.dumps(doc).replace('"@@"', "1e20"))


def _visdial_surrogate(tree: Path) -> None:
    path = tree / "visdial" / "visdial_1.0_train.json"
    text = path.read_text()
    doc = json.loads(text)
    doc["data"]["questions"][0] = "@@"
    path.write_text(json.dumps(doc).replace('"@@"', '"what is \\ud800 the biggest"'))


def _openimages_csv(tree: Path) -> Path:
    return tree / "openimages" / "oidv6-train-annotations-bbox.csv"


def _openimages_boxes(count: int) -> Callable[[Path], None]:
    """``count`` boxes of one category on the first training image."""

    def edit(tree: Path) -> None:
        path = _openimages_csv(tree)
        lines = path.read_text().splitlines()
        first = lines[1].split(",")
        rows = []
        for i in range(count):
            row = list(first)
            x = (i % 97) / 100
            row[4:8] = [f"{x:.4f}", f"{x + 0.02:.4f}", "0.1000", "0.2000"]
            rows.append(",".join(row))
        path.write_text("\n".join([*lines, *rows]) + "\n")

    return edit


def _openimages_rows(count: int) -> Callable[[Path], None]:
    """``count`` legal rows spread over the training images already in the CSV."""

    def edit(tree: Path) -> None:
        path = _openimages_csv(tree)
        lines = path.read_text().splitlines()
        body = lines[1:]
        with open(path, "a") as fh:
            for i in range(count):
                fh.write(body[i % len(body)] + "\n")

    return edit


def _nul_tail(path_of: Callable[[Path], Path], size: int) -> Callable[[Path], None]:
    """A sparse tail of NUL bytes (what a preallocated partial download leaves)."""

    def edit(tree: Path) -> None:
        path = path_of(tree)
        os.truncate(path, path.stat().st_size + size)

    return edit


def _instances(tree: Path) -> Path:
    return tree / "refcoco" / "refcoco" / "instances.json"


def _huge_annotation(size: int) -> Callable[[Path], None]:
    def edit(tree: Path) -> None:
        path = _instances(tree)
        doc = json.loads(path.read_text())
        doc["annotations"][0]["segmentation"] = [[0.5] * (size // 4)]
        path.write_text(json.dumps(doc))

    return edit


def _instances_literal(tree: Path) -> None:
    path = _instances(tree)
    doc = json.loads(path.read_text())
    doc["images"][0]["width"] = "@@"
    path.write_text(json.dumps(doc).replace('"@@"', "1e400"))


def _refs(tree: Path) -> Path:
    return tree / "refcoco" / "refcoco" / "refs(unc).p"


def _pickle_of_empty_dicts(count: int) -> Callable[[Path], None]:
    """A list of ``count`` empty dicts written opcode by opcode (3 bytes a dict)."""

    def edit(tree: Path) -> None:
        with open(_refs(tree), "wb") as fh:
            fh.write(b"\x80\x02]q\x00(")  # PROTO 2, EMPTY_LIST, BINPUT, MARK
            chunk = b"}" * (1 << 20)  # EMPTY_DICT
            for _ in range(count // len(chunk)):
                fh.write(chunk)
            fh.write(b"e.")  # APPENDS, STOP

    return edit


def _ref_with_repeated_sentence(count: int) -> Callable[[Path], None]:
    """One ref whose sentences are ``count`` references to one sentence (memoized)."""

    def edit(tree: Path) -> None:
        path = _refs(tree)
        refs = pickle.loads(path.read_bytes())
        sentence = refs[0]["sentences"][0]
        refs[0]["sentences"] = [sentence] * count
        path.write_bytes(pickle.dumps(refs, protocol=2))

    return edit


def _sparse(path_of: Callable[[Path], Path], size: int) -> Callable[[Path], None]:
    def edit(tree: Path) -> None:
        path = path_of(tree)
        path.unlink()
        with open(path, "wb") as fh:
            fh.truncate(size)

    return edit


CASES: dict[str, tuple[tuple[str, ...], Callable[[Path], None]]] = {
    "llava value 12 MiB (legal)": (LLAVA, _llava_value(12 << 20)),
    "llava value 50 MB (over the limit)": (LLAVA, _llava_value(50_000_000)),
    "llava 1e400 in item 1": (LLAVA, _llava_literal("1e400")),
    "llava 2**64 in item 1": (LLAVA, _llava_literal(str(2**64))),
    "visdial extra 1e20": (VISDIAL, _visdial_extra),
    "visdial lone surrogate": (VISDIAL, _visdial_surrogate),
    "openimages 20,000 boxes of one category": (OPENIMAGES, _openimages_boxes(20_000)),
    "openimages 1M rows": (OPENIMAGES, _openimages_rows(1_000_000)),
    "openimages 1 GiB NUL tail": (OPENIMAGES, _nul_tail(_openimages_csv, GIB)),
    "instances.json 300 MB annotation": (REFCOCO, _huge_annotation(300_000_000)),
    "instances.json width 1e400": (REFCOCO, _instances_literal),
    "refs pickle of 32M empty dicts": (REFCOCO, _pickle_of_empty_dicts(32 << 20)),
    "ref with 3M references to one sentence": (REFCOCO, _ref_with_repeated_sentence(3_000_000)),
    "refs pickle sparse 1 TB": (REFCOCO, _sparse(_refs, 1 << 40)),
    "llava file sparse 1 TB": (LLAVA, _sparse(lambda t: _llava_items(t)[0], 1 << 40)),
}


def _edit(case: str, tree: Path) -> None:
    CASES[case][1](tree)


def _in_a_child(case: str, tree: Path) -> None:
    """Write ``case`` into ``tree`` in a spawned process: writing a 300 MB document grows a
    process to GBs, and Linux carries a parent's RSS at fork into its children's
    ``ru_maxrss``, so every later build would report this process's size, not its own."""
    child = multiprocessing.get_context("spawn").Process(target=_edit, args=(case, tree))
    child.start()
    child.join()
    if child.exitcode != 0:
        raise SystemExit(f"writing the case failed (exit {child.exitcode})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="*", help="case names (substrings) to run")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args()
    cases = {
        name: case for name, case in CASES.items()
        if not args.only or any(o in name for o in args.only)
    }
    with tempfile.TemporaryDirectory(prefix="bench-hostile-") as tmp:
        root = Path(tmp)
        demo = root / "demo"
        subprocess.run([sys.executable, "-m", "tio_data.cli", "make-demo-sources", str(demo),
                        "--scale", "1"], check=True, capture_output=True, cwd=REPO)
        baselines: dict[tuple[str, ...], Run] = {}
        rows = []
        print(f"{'case':42} {'seconds':>8} {'x clean':>8} {'RSS MiB':>8} {'rc':>3} "
          f"{'samples':>8}  outcome")
        for name, (keep, _) in cases.items():
            recipe = _recipe(root, keep)
            if keep not in baselines:
                baselines[keep] = _build(recipe, demo, root / f"clean-{len(baselines)}")
                b = baselines[keep]
                print(f"{'clean: ' + ', '.join(keep):42} {b.seconds:8.1f} {1:8.2f} "
                      f"{b.rss_mib:8.0f} {b.rc:3} {b.samples:8}")
            tree = root / "tree"
            shutil.copytree(demo, tree)
            _in_a_child(name, tree)
            run = _build(recipe, tree, root / "out")
            base = baselines[keep]
            added = run.rejects - base.rejects
            outcome = ", ".join(f"{k}: {v}" for k, v in sorted(added.items())) or "no new reject"
            if run.rc != 0:
                outcome = run.last_line[:100]
            print(f"{name:42} {run.seconds:8.1f} {run.seconds / base.seconds:8.2f} "
                  f"{run.rss_mib:8.0f} {run.rc:3} {run.samples:8}  {outcome}")
            rows.append({"case": name, "seconds": run.seconds, "clean_seconds": base.seconds,
                         "rss_mib": run.rss_mib, "rc": run.rc, "samples": run.samples,
                         "clean_samples": base.samples, "outcome": outcome})
            shutil.rmtree(tree)
            shutil.rmtree(root / "out", ignore_errors=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
