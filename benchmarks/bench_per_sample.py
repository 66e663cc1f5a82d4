"""Per-record and per-sample cost of a ``verify: header`` build against its floors, and 2
workers against 1, side by side in one command (issue 16, items 3 and 4).

Why: at TiO's size (955K samples on 135K images) the Python work per record (the scan) and
per sample (render, JSON, tar, parquet) is the build's time once no pixel is decoded; this
benchmark says how far each is from the bare library doing the same physical work.

* **scan per record** = the build's scan stage / records read, against the *scan floor*:
  every input file read and parsed by the standard library alone (``json.loads`` of each
  JSON line, ``json.load`` of a JSON document, the C ``pickle.load`` of a refs file,
  ``csv.reader`` of a CSV) plus every image file of the tree read and ``sha256``-hashed
  once (what the scan must do for leakage by content), per record;
* **build per sample** = the whole 1-worker build / samples, against the *write floor*:
  the build's own shard members (read into memory before the clock starts) written as
  tar files with ``tarfile`` headers, one ``write`` per member, each tar ``fsync``'ed;
* **2 workers vs 1**: the whole build's wall time, and the CPU seconds both spend (the
  machine may be shared: CPU seconds are the steadier figure).

Each build runs in a fresh process (``scale_runs.py build``); runs alternate and figures are
medians of ``--repeats`` rounds. Ratios only, never a timed assertion. The sources are the
demo tree at ``--scale`` (small generated images, the issue's "header-mode cost per sample,
small images"; ``--photos`` for photo-like JPEGs of real sizes), generated once into
``--cache``.

Usage:
    .venv/bin/python benchmarks/bench_per_sample.py                   # scale 10, 3 rounds
    .venv/bin/python benchmarks/bench_per_sample.py --scale 3 --repeats 1   # smoke test
    .venv/bin/python benchmarks/bench_per_sample.py --json per_sample.json
"""

from __future__ import annotations

import argparse
import csv
import gzip
import hashlib
import json
import os
import pickle
import resource
import shutil
import subprocess
import sys
import tarfile
import time
from pathlib import Path
from statistics import median
from typing import Any

REPO = Path(__file__).resolve().parents[1]
RUNS = Path(__file__).resolve().parent / "scale_runs.py"
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".gif", ".bmp", ".webp"}


def demo_tree(cache: Path, scale: int, photos: bool) -> Path:
    """The demo sources at ``scale``, written once (a ``.complete`` marker says it is whole)."""
    root = cache / f"demo-scale{scale}{'-photos' if photos else ''}"
    if not (root / ".complete").exists():
        shutil.rmtree(root, ignore_errors=True)
        cmd = [sys.executable, "-m", "tio_data.cli", "make-demo-sources", str(root)]
        cmd += ["--scale", str(scale), *(["--photos"] if photos else [])]
        subprocess.run(cmd, check=True, cwd=REPO, stdout=subprocess.DEVNULL)
        (root / ".complete").write_text("")
    return root


def header_recipe(cache: Path) -> Path:
    """recipes/full.yaml with ``images: {verify: header}``."""
    recipe = cache / "full_header.yaml"
    text = (REPO / "recipes" / "full.yaml").read_text(encoding="utf-8")
    recipe.write_text(text + "images:\n  verify: header\n", encoding="utf-8")
    return recipe


def _cpu_children() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def build(recipe: Path, src: Path, out: Path, workers: int) -> dict[str, Any]:
    """One build in a fresh process: its result line, its CPU seconds (it and its workers)
    and the records it read (from its manifest). ``out`` is left for the floors."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, str(RUNS), "build", "--recipe", str(recipe), "--sources", str(src)]
    cmd += ["--out", str(out), "--workers", str(workers)]
    cpu = _cpu_children()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    lines = [x for x in proc.stdout.splitlines() if x.startswith("{")]
    if proc.returncode != 0 or not lines:
        raise SystemExit(f"build failed: {proc.stderr.strip().splitlines()[-1:]}")
    result = json.loads(lines[-1])
    result["cpu_seconds"] = _cpu_children() - cpu
    manifest = json.loads((out / "manifest.json").read_text(encoding="utf-8"))
    result["records"] = sum(i.get("read", 0) for i in manifest["inputs"] if i["kind"] == "records")
    result["inputs"] = [i["file"] for i in manifest["inputs"]]
    return result


def _parse(path: Path) -> int:
    """Parse one input file with the standard library alone; the items it holds."""
    name = path.name
    opener = gzip.open if name.endswith(".gz") else open
    stem = name.removesuffix(".gz")
    if stem.endswith(".jsonl"):
        with opener(path, "rb") as fh:
            return sum(1 for line in fh if line.strip() and json.loads(line) is not None)
    if stem.endswith(".json"):
        with opener(path, "rb") as fh:
            return len(json.load(fh) or ())
    if stem.endswith(".p"):
        with open(path, "rb") as fh:
            return len(pickle.load(fh, encoding="utf-8", errors="surrogateescape"))
    if stem.endswith(".csv"):
        with opener(path, "rt", encoding="utf-8", newline="") as fh:
            return sum(1 for _ in csv.reader(fh))
    path.read_bytes()  # anything else (a class list): read
    return 0


def scan_floor(src: Path, inputs: list[str]) -> dict[str, Any]:
    """Seconds to parse every input file and hash every image of the tree once."""
    images = sorted(p for p in src.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    started = time.perf_counter()
    for rel in inputs:
        _parse(src / rel)
    parsed = time.perf_counter() - started
    for path in images:
        hashlib.sha256(path.read_bytes()).hexdigest()
    return {"seconds": time.perf_counter() - started, "parse_s": parsed, "images": len(images)}


def write_floor(out: Path, dest: Path) -> dict[str, Any]:
    """Seconds to write the build's shard members as tars again (bytes in memory first)."""
    shards = []
    for tar_path in sorted(out.glob("*.tar")):
        with tarfile.open(tar_path) as tf:
            members = [(m.name, tf.extractfile(m).read()) for m in tf if m.isfile()]  # type: ignore[union-attr]
        shards.append((tar_path.name, members))
    shutil.rmtree(dest, ignore_errors=True)
    dest.mkdir(parents=True)
    started = time.perf_counter()
    for name, members in shards:
        with open(dest / name, "wb") as fh:
            for member, data in members:
                info = tarfile.TarInfo(member)
                info.size, info.mtime, info.mode = len(data), 946684800, 0o644
                pad = -len(data) % tarfile.BLOCKSIZE
                fh.write(info.tobuf(tarfile.USTAR_FORMAT) + data + b"\0" * pad)
            fh.write(b"\0" * (2 * tarfile.BLOCKSIZE))
            fh.flush()
            os.fsync(fh.fileno())
    seconds = time.perf_counter() - started
    shutil.rmtree(dest, ignore_errors=True)
    return {"seconds": seconds, "shards": len(shards)}


def _load_note() -> str:
    one, five, _ = os.getloadavg()
    return f"load average {one:.1f} (5 min {five:.1f}) on {os.cpu_count()} cores"


def main() -> None:
    doc = __doc__ or ""
    parser = argparse.ArgumentParser(
        description=doc.split("\n\n")[0],
        epilog=doc[doc.index("Usage:") :],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--cache", type=Path, default=Path("/tmp/tio-bench-cache"))
    parser.add_argument("--scale", type=int, default=10, help="demo scale (10: 8.1K samples)")
    parser.add_argument("--photos", action="store_true", help="photo-like JPEGs of real sizes")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path, help="write every run and figure here")
    args = parser.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    src = demo_tree(args.cache, args.scale, args.photos)
    recipe = header_recipe(args.cache)
    work = args.cache / "per-sample-runs"
    runs: dict[str, list[dict[str, Any]]] = {"1w": [], "2w": [], "scan_floor": [], "tar": []}
    loads = [_load_note()]
    for r in range(args.repeats):
        for workers in (1, 2):
            res = build(recipe, src, work / "out", workers)
            runs[f"{workers}w"].append(res)
            if workers == 1:
                runs["tar"].append(write_floor(work / "out", work / "tar"))
                runs["scan_floor"].append(scan_floor(src, res["inputs"]))
            shutil.rmtree(work / "out", ignore_errors=True)
            print(f"round {r + 1} {workers}w: {res['seconds']:.2f} s", flush=True)
        loads.append(_load_note())

    def med(name: str, key: str = "seconds") -> float:
        return median(x[key] for x in runs[name])

    one = runs["1w"][0]
    records, samples = one["records"], one["samples"]
    scan_s = median(x["stage_seconds"]["scan"] for x in runs["1w"])
    rows = [
        (
            "scan, 1 worker: ms per record",
            1e3 * scan_s / records,
            1e3 * med("scan_floor") / records,
            "parse + sha256 of the images",
        ),
        (
            "header build, 1 worker: ms per sample",
            1e3 * med("1w") / samples,
            1e3 * med("tar") / samples,
            "write the same tar members",
        ),
        ("2 workers vs 1: wall seconds (speed-up)", med("2w"), med("1w"), "1 worker"),
        (
            "2 workers vs 1: CPU seconds",
            med("2w", "cpu_seconds"),
            med("1w", "cpu_seconds"),
            "1 worker",
        ),
    ]
    print(
        f"\n{records} records, {samples} samples; {args.repeats} rounds; {loads[0]} .. {loads[-1]}"
    )
    print("| figure | measured | floor | ratio | floor is |\n|---|---|---|---|---|")
    for figure, measured, floor, what in rows:
        ratio = floor / measured if figure.startswith("2 workers vs 1: wall") else measured / floor
        print(f"| {figure} | {measured:.3f} | {floor:.3f} | {ratio:.2f} | {what} |")
    stages = {
        n: {k: round(median(x["stage_seconds"].get(k, 0.0) for x in runs[n]), 2) for k in names}
        for n in ("1w", "2w")
        for names in [sorted(one["stage_seconds"])]
    }
    print(f"stage seconds (medians): {stages}")
    if args.json:
        figures = {"runs": runs, "loads": loads, "stages": stages, "rows": rows}
        args.json.write_text(json.dumps(figures, indent=1, default=str), encoding="utf-8")


if __name__ == "__main__":
    main()
