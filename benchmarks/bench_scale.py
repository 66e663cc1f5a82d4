"""Build speed, memory and storage against the physical limits, on photo-like sources at scale.

Each figure is a ratio against a baseline run side by side in the same invocation, on the same
sources: runs alternate (build, its baselines, the next build, ...), each in a fresh child
process (``scale_runs.py``: a build's peak RSS is then the build's), and times are medians of
``--repeats`` rounds. The sources are photo-like demo trees (``DemoImages(style="photo")``,
COCO-size 640x480 and OpenImages-size 1024-1600 px), generated once and cached in ``--cache``
(``scale_corpora.py``); each build's output is deleted as soon as it has been measured.

Rows (targets from issue 7):

* pass-through build, 1 worker, per-sample storage: MB/s of shards written, against Python
  ``tarfile`` headers writing the same members (image bytes read from their files, one tar per
  shard, fsync'ed like the build's); time <= 1.25x (tar + one full decode per distinct image);
  with ``images.verify: header``, <= 1.25x tar alone;
* re-encode (``max_side: 512, quality: 90``) on the OpenImages-size set, 1 worker: distinct
  images/s >= 0.85x the bare codec loop (the build's codec, DCT-scaled decode, resize, encode)
  and >= 1.5x a naive Pillow loop (full decode, resize, encode);
* 2 workers vs 1 (>= 1.8x); Ray vs local (2 workers each, one Ray run, the start of its local
  cluster included);
* peak RSS (largest process of the build) at two input scales, image-grouped, 2 workers:
  within 20%;
* grouped vs per-sample shard bytes (information), and grouped shard bytes vs the bytes of the
  distinct images they hold (<= 1.1x).

A row whose feature fails (not installed, not landed) shows the child's last error line; the
others still run. ``--profile`` re-runs each build whose row missed its target under py-spy
(``--subprocesses``, raw collapsed stacks) into ``--profile-dir`` and prints its hottest frames.

Usage:
  .venv/bin/python benchmarks/bench_scale.py --json /tmp/bench_scale.json
  .venv/bin/python benchmarks/bench_scale.py --quick            # a small smoke run, ~1 minute
  .venv/bin/python benchmarks/bench_scale.py --profile --sections passthrough
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tarfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from statistics import median
from typing import Any

from scale_corpora import (
    REPO,
    SCALES,
    VARIANTS,
    Sources,
    corpora,
    ensure_sources,
    write_recipe,
)

RUNS = Path(__file__).resolve().parent / "scale_runs.py"
SECTIONS = ("passthrough", "reencode", "scale")
MB = 1e6


class ChildFailed(Exception):
    """A measured child exited with an error; the message is its last stderr line."""


def child(kind: str, *args: str, profile: Path | None = None) -> dict[str, Any]:
    cmd = [sys.executable, str(RUNS), kind, *args]
    if profile is not None:
        spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
        if not Path(spy).exists():
            raise ChildFailed("py-spy is not installed (.venv/bin/pip install py-spy)")
        cmd = [spy, "record", "--subprocesses", "--format", "raw", "-o", str(profile), "--", *cmd]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    lines = [x for x in proc.stdout.splitlines() if x.startswith("{")]
    if proc.returncode != 0 or not lines:
        errors = [x.strip() for x in proc.stderr.splitlines() if x.strip()]
        raise ChildFailed(errors[-1] if errors else f"{kind} exited with {proc.returncode}")
    return json.loads(lines[-1])


@dataclass
class Runs:
    """Every measured run by name, and the first error of each name that failed."""

    results: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)

    def run(self, name: str, fn: Callable[[], dict[str, Any]]) -> dict[str, Any] | None:
        if name in self.errors:
            return None  # failed once: the same feature, the same failure
        try:
            result = fn()
        except ChildFailed as exc:
            self.errors[name] = str(exc)
            print(f"  {name}: FAILED: {exc}", flush=True)
            return None
        self.results.setdefault(name, []).append(result)
        shown = {k: round(v, 2) if isinstance(v, float) else v for k, v in result.items()}
        print(f"  {name}: {shown}", flush=True)
        return result

    def median(self, name: str, key: str = "seconds") -> float:
        if name not in self.results:
            raise KeyError(self.errors.get(name, f"{name} did not run"))
        return median(r[key] for r in self.results[name])

    def first(self, name: str) -> dict[str, Any]:
        if name not in self.results:
            raise KeyError(self.errors.get(name, f"{name} did not run"))
        return self.results[name][0]


def build(
    recipe: Path,
    src: Sources,
    out: Path,
    workers: int,
    executor: str = "local",
    inspect: Callable[[Path], dict[str, Any]] | None = None,
) -> Callable[..., dict[str, Any]]:
    """A build run: the child, then ``inspect(out)`` merged into its result, then ``out``
    deleted (whatever happened)."""

    def go(profile: Path | None = None) -> dict[str, Any]:
        args = ["--recipe", str(recipe), "--sources", str(src.root), "--out", str(out)]
        args += ["--workers", str(workers), "--executor", executor]
        try:
            result = child("build", *args, profile=profile)
            return result | (inspect(out) if inspect is not None else {})
        finally:
            shutil.rmtree(out, ignore_errors=True)

    return go


# ---------------------------------------------------------------------------------------------
# What a build wrote: the baselines' inputs
# ---------------------------------------------------------------------------------------------


def _key_sha(out: Path) -> dict[str, str]:
    import pyarrow.parquet as pq

    keys: dict[str, str] = {}
    for path in sorted(out.glob("*.parquet")):
        table = pq.read_table(path, columns=["key", "image_sha256"])
        keys.update(zip(table["key"].to_pylist(), table["image_sha256"].to_pylist(), strict=True))
    return keys


def distinct_sources(out: Path, src: Sources, listing: Path) -> int:
    """Write the source paths of the distinct images a build holds (one per line)."""
    import pyarrow.parquet as pq

    shas: set[str] = set()
    for path in sorted(out.glob("*.parquet")):
        shas.update(pq.read_table(path, columns=["image_source_sha256"])[0].to_pylist())
    paths = sorted(str(src.image_path(sha)) for sha in shas)
    listing.write_text("\n".join(paths) + "\n", encoding="utf-8")
    return len(paths)


def tar_plan(out: Path, src: Sources, plan: Path, blob: Path) -> dict[str, int]:
    """The members of every shard of ``out``, in order: an image member whose bytes are a
    source file's as a reference to that file (the tar baseline reads it, as a build must),
    anything else (the JSON) copied into ``blob``."""
    manifest = json.loads((out / "manifest.json").read_text())
    key_sha = _key_sha(out)
    shards, counts = [], Counter[str]()
    with blob.open("wb") as fb:
        for shard in manifest["shards"]:
            members: list[list[Any]] = []
            with tarfile.open(out / shard["name"]) as tf:
                for m in tf:
                    sha = key_sha.get(m.name.rsplit(".", 1)[0]) if m.name.endswith(".jpg") else None
                    entry = src.index.get(sha) if sha else None
                    if entry is not None and entry[1] == m.size:
                        members.append([m.name, "file", str(src.root / entry[0]), m.size])
                        counts["file"] += 1
                    else:
                        data = tf.extractfile(m).read()  # type: ignore[union-attr]
                        members.append([m.name, "blob", fb.tell(), len(data)])
                        fb.write(data)
                        counts["blob"] += 1
            shards.append({"name": shard["name"], "members": members})
    plan.write_text(json.dumps({"shards": shards}), encoding="utf-8")
    return dict(counts)


def grouped_bytes(out: Path) -> dict[str, int]:
    """Shard bytes, and bytes and count of the image members of a grouped build."""
    manifest = json.loads((out / "manifest.json").read_text())
    images = count = 0
    for shard in manifest["shards"]:
        with tarfile.open(out / shard["name"]) as tf:
            for m in tf:
                if m.name.endswith(".jpg"):
                    images, count = images + m.size, count + 1
    total = sum(s["bytes"] for s in manifest["shards"])
    return {"shard_bytes": total, "image_bytes": images, "image_members": count}


# ---------------------------------------------------------------------------------------------
# The sections
# ---------------------------------------------------------------------------------------------


def passthrough_section(
    runs: Runs, src: Sources, work: Path, repeats: int, workers: int
) -> dict[str, Callable[..., dict[str, Any]]]:
    """Pass-through builds (1 and ``workers`` workers, local and Ray, verify full and header)
    alternating with the tar and decode baselines; the first build's output gives the
    baselines their inputs. Returns the builds, for --profile."""
    recipe = write_recipe(work / "recipes", src.corpus, "passthrough")
    header = write_recipe(work / "recipes", src.corpus, "header")
    plan, blob, listing = work / "tar-plan.json", work / "tar-blob.bin", work / "distinct.txt"
    out, tar_out = work / "out", work / "tar-out"

    def baselines_inputs(built: Path) -> dict[str, Any]:
        members = tar_plan(built, src, plan, blob)
        return {"tar_members": members, "distinct_images": distinct_sources(built, src, listing)}

    def tar() -> dict[str, Any]:
        try:
            return child("tar", "--members", str(plan), "--blob", str(blob), "--out", str(tar_out))
        finally:
            shutil.rmtree(tar_out, ignore_errors=True)

    for r in range(repeats):
        runs.run("pt_1w", build(recipe, src, out, 1, inspect=None if r else baselines_inputs))
        if plan.exists():
            runs.run("tar", tar)
            runs.run("decode", lambda: child("decode", "--paths", str(listing)))
        runs.run("header_1w", build(header, src, out, 1))
        runs.run(f"pt_{workers}w", build(recipe, src, out, workers))
        if r == 0:  # once: an information row, and a local Ray cluster takes long to start
            runs.run(f"ray_{workers}w", build(recipe, src, out, workers, "ray"))
    return {
        "pt_1w": build(recipe, src, out, 1),
        "header_1w": build(header, src, out, 1),
        f"pt_{workers}w": build(recipe, src, out, workers),
    }


def reencode_section(
    runs: Runs, src: Sources, work: Path, repeats: int
) -> dict[str, Callable[..., dict[str, Any]]]:
    """Re-encode builds (1 worker) alternating with the bare codec loop (the build's codec)
    and the naive loop over the distinct images the first build stored."""
    from tio_data.config.recipe import ImagesSpec
    from tio_data.core.images import ImageTransform

    spec = VARIANTS["reencode"]["images"]
    codec = ImageTransform.from_spec(ImagesSpec(**spec)).codec
    recipe = write_recipe(work / "recipes", src.corpus, "reencode")
    listing, out = work / "distinct-re.txt", work / "out"
    loop = ("--paths", str(listing), "--max-side", str(spec["max_side"]))
    loop += ("--quality", str(spec["quality"]))

    def listed(built: Path) -> dict[str, Any]:
        return {"distinct_images": distinct_sources(built, src, listing), "bare_codec": codec}

    for r in range(repeats):
        runs.run("re_1w", build(recipe, src, out, 1, inspect=None if r else listed))
        if listing.exists():
            runs.run("bare", lambda: child("bare", *loop, "--codec", codec))
            runs.run("naive", lambda: child("naive", *loop))
    return {"re_1w": build(recipe, src, out, 1)}


def scale_section(runs: Runs, small: Sources, large: Sources, work: Path, workers: int) -> None:
    """The same image-grouped build at two input scales (peak RSS, storage bytes); once each:
    neither figure is a time."""
    for name, src in (("grouped_small", small), ("grouped_large", large)):
        recipe = write_recipe(work / "recipes", src.corpus, "grouped")
        runs.run(name, build(recipe, src, work / "out", workers, inspect=grouped_bytes))


# ---------------------------------------------------------------------------------------------
# Rows
# ---------------------------------------------------------------------------------------------


@dataclass
class Row:
    figure: str
    measured: str = ""
    baseline: str = ""
    ratio: float | None = None
    target: str = "info"
    status: str = "info"
    profile_build: str | None = None  # the run name --profile re-runs when the target is missed


def _row(figure: str, target: str, fn: Callable[[], tuple[str, str, float]], build: str | None):
    """A row from ``fn`` (measured, baseline, ratio); a missing run makes it an error row.
    ``target``: "info", "<= x", ">= x" or "within x" (|ratio - 1| <= x)."""
    try:
        measured, baseline, ratio = fn()
    except KeyError as exc:
        return Row(figure, target=target, status=f"error: {exc.args[0]}")
    status = "info"
    if target != "info":
        op, value = target.split()
        limit = float(value)
        ok = {"<=": ratio <= limit, ">=": ratio >= limit, "within": abs(ratio - 1) <= limit}[op]
        status = "pass" if ok else "miss"
    return Row(figure, measured, baseline, round(ratio, 3), target, status, build)


def rows(runs: Runs, workers: int, sections: list[str]) -> list[Row]:
    """The table: each figure, its baseline, their ratio and the target (issue 7); only the
    rows whose sections ran."""
    m, first, w = runs.median, runs.first, workers

    def mb_s(name: str, seconds: float) -> float:
        return first(name)["shard_bytes"] / MB / seconds

    def rss(name: str) -> float:
        return max(first(name)["rss_self_mb"], first(name)["rss_children_mb"])

    def img_s(seconds: float) -> str:
        return f"{first('re_1w')['distinct_images'] / seconds:.1f} img/s"

    def sized(name: str, key: str = "shard_bytes") -> str:
        return f"{first(name)[key] / MB:.0f} MB"

    def throughput() -> tuple[str, str, float]:
        build, tar = mb_s("pt_1w", m("pt_1w")), mb_s("pt_1w", m("tar"))
        return f"{build:.0f} MB/s", f"{tar:.0f} MB/s", build / tar

    p, r, sc = ("passthrough",), ("reencode",), ("scale",)
    needs = [p, p, p, r, r, r, r, p, p, sc, p + sc, sc]  # the sections each row below reads
    table = [
        _row("pass-through build, 1 worker: MB/s of shards vs tar", "info", throughput, None),
        _row(
            "pass-through build time vs tar + 1 full decode/image",
            "<= 1.25",
            lambda: (
                f"{m('pt_1w'):.1f} s",
                f"{m('tar'):.1f} + {m('decode'):.1f} s",
                m("pt_1w") / (m("tar") + m("decode")),
            ),
            "pt_1w",
        ),
        _row(
            "verify: header build time vs tar",
            "<= 1.25",
            lambda: (f"{m('header_1w'):.1f} s", f"{m('tar'):.1f} s", m("header_1w") / m("tar")),
            "header_1w",
        ),
        _row(
            "re-encode 512, 1 worker: images/s vs bare codec loop",
            ">= 0.85",
            lambda: (img_s(m("re_1w")), img_s(m("bare")), m("bare") / m("re_1w")),
            "re_1w",
        ),
        _row(
            "re-encode 512, 1 worker: images/s vs naive Pillow loop",
            ">= 1.5",
            lambda: (img_s(m("re_1w")), img_s(m("naive")), m("naive") / m("re_1w")),
            "re_1w",
        ),
        _row(
            "re-encode 512, the build's image stage vs bare codec loop",
            ">= 0.85",
            lambda: (
                img_s(m("re_1w", "images_s")),
                img_s(m("bare")),
                m("bare") / m("re_1w", "images_s"),
            ),
            "re_1w",
        ),
        _row(
            "re-encode 512, the build's image stage vs naive Pillow loop",
            ">= 1.5",
            lambda: (
                img_s(m("re_1w", "images_s")),
                img_s(m("naive")),
                m("naive") / m("re_1w", "images_s"),
            ),
            "re_1w",
        ),
        _row(
            f"pass-through build: {w} workers vs 1 (speed-up)",
            ">= 1.8",
            lambda: (f"{m(f'pt_{w}w'):.1f} s", f"{m('pt_1w'):.1f} s", m("pt_1w") / m(f"pt_{w}w")),
            f"pt_{w}w",
        ),
        _row(
            f"Ray vs local executor, {w} workers (speed; Ray start included)",
            "info",
            lambda: (
                f"{m(f'ray_{w}w'):.1f} s",
                f"{m(f'pt_{w}w'):.1f} s",
                m(f"pt_{w}w") / m(f"ray_{w}w"),
            ),
            None,
        ),
        _row(
            "peak RSS (largest process), large vs small input",
            "within 0.2",
            lambda: (
                f"{rss('grouped_large'):.0f} MiB",
                f"{rss('grouped_small'):.0f} MiB",
                rss("grouped_large") / rss("grouped_small"),
            ),
            None,  # py-spy profiles time, not memory
        ),
        _row(
            "grouped vs per-sample shard bytes (small input)",
            "info",
            lambda: (
                sized("grouped_small"),
                sized("pt_1w"),
                first("grouped_small")["shard_bytes"] / first("pt_1w")["shard_bytes"],
            ),
            None,
        ),
        _row(
            "grouped shard bytes vs distinct image bytes (large input)",
            "<= 1.1",
            lambda: (
                sized("grouped_large"),
                sized("grouped_large", "image_bytes"),
                first("grouped_large")["shard_bytes"] / first("grouped_large")["image_bytes"],
            ),
            None,
        ),
    ]
    return [row for row, need in zip(table, needs, strict=True) if set(need) <= set(sections)]


def print_table(table: list[Row]) -> None:
    heads = ("figure", "measured", "baseline", "ratio", "target", "result")
    cells = [
        (
            r.figure,
            r.measured,
            r.baseline,
            "" if r.ratio is None else f"{r.ratio:.2f}",
            r.target,
            r.status,
        )
        for r in table
    ]
    widths = [max(len(h), *(min(len(c[i]), 60) for c in cells)) for i, h in enumerate(heads)]
    print("  ".join(h.ljust(widths[i]) for i, h in enumerate(heads)))
    print("  ".join("-" * x for x in widths))
    for c in cells:
        print("  ".join(v.ljust(widths[i]) for i, v in enumerate(c)))


# ---------------------------------------------------------------------------------------------
# Profiles and the machine
# ---------------------------------------------------------------------------------------------


def hottest(profile: Path, top: int = 8) -> dict[str, list[tuple[str, float]]]:
    """From py-spy's raw output (``process;frame;...;frame count`` lines): the frames with
    the most self time, and the tio_data functions with the most inclusive time (the
    stages), each as (frame, share of all samples)."""
    own: Counter[str] = Counter()
    inclusive: Counter[str] = Counter()
    total = 0
    for line in profile.read_text(errors="replace").splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        frames = [f for f in stack.split(";") if not f.startswith("process ")]
        n = int(count)
        total += n
        own[frames[-1] if frames else "(idle)"] += n
        for function in {re.sub(r":\d+\)$", ")", f) for f in frames if "tio_data/" in f}:
            inclusive[function] += n  # once per sample, whatever the recursion or line
    total = total or 1
    return {
        "self": [(f, n / total) for f, n in own.most_common(top)],
        "tio_data_inclusive": [(f, n / total) for f, n in inclusive.most_common(top)],
    }


def machine() -> dict[str, Any]:
    from PIL import features

    def version(name: str) -> str | None:
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return None

    cpu = (
        next(
            (
                line.split(":", 1)[1].strip()
                for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")
            ),
            platform.processor(),
        )
        if Path("/proc/cpuinfo").exists()
        else platform.processor()
    )
    ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "status", "--porcelain"], capture_output=True, text=True, cwd=REPO
    ).stdout.strip()
    return {
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)),
        "cpu": cpu,
        "ram_gib": round(ram, 1),
        "python": platform.python_version(),
        "pillow": version("pillow"),
        "libjpeg_turbo": features.version("libjpeg_turbo"),
        "simplejpeg": version("simplejpeg"),
        "numpy": version("numpy"),
        "ray": version("ray"),
        "commit": commit + (" (uncommitted changes)" if dirty else ""),
        "platform": platform.platform(),
    }


# ---------------------------------------------------------------------------------------------


def main() -> None:
    doc = __doc__ or ""
    parser = argparse.ArgumentParser(
        description=doc.split("\n\n")[0],
        epilog=doc[doc.index("Usage:") :],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--cache",
        type=Path,
        default=Path("/tmp/tio-bench-cache"),
        help="where generated sources are kept between runs",
    )
    parser.add_argument(
        "--work",
        type=Path,
        default=None,
        help="where builds write (deleted after each); default CACHE/runs",
    )
    parser.add_argument("--json", type=Path, help="write every figure and run here")
    parser.add_argument("--quick", action="store_true", help="tiny corpora, 1 round: a smoke test")
    parser.add_argument("--repeats", type=int, default=None, help="rounds (default 3, quick 1)")
    parser.add_argument(
        "--scales",
        default=None,
        help="demo scales of coco-small,coco-large,openimages (default: "
        f"{','.join(map(str, SCALES['full']))}; quick: {','.join(map(str, SCALES['quick']))})",
    )
    parser.add_argument("--workers", type=int, default=2, help="the parallel builds' workers")
    parser.add_argument(
        "--sections",
        default=",".join(SECTIONS),
        help=f"comma-separated subset of {', '.join(SECTIONS)}",
    )
    parser.add_argument(
        "--profile",
        action="store_true",
        help="profile (py-spy) each build whose row missed its target",
    )
    parser.add_argument(
        "--profile-dir", type=Path, default=None, help="where profiles go; default CACHE/profiles"
    )
    args = parser.parse_args()
    sections = [s for s in args.sections.split(",") if s]
    if unknown := sorted(set(sections) - set(SECTIONS)):
        parser.error(f"unknown sections {unknown}; known: {', '.join(SECTIONS)}")
    repeats = args.repeats or (1 if args.quick else 3)
    size = "quick" if args.quick else "full"
    scales = SCALES[size]
    if args.scales:
        scales = tuple(int(x) for x in args.scales.split(","))
        if len(scales) != 3 or min(scales) < 1:
            parser.error("--scales takes three positive integers: small,large,openimages")
        size = "custom"
    args.cache.mkdir(parents=True, exist_ok=True)
    work = args.work or args.cache / "runs"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    started = time.perf_counter()

    info: dict[str, Any] = {"machine": machine(), "size": size, "repeats": repeats}
    print(f"machine: {info['machine']}")
    print(f"disk free: {shutil.disk_usage(args.cache).free / 2**30:.1f} GiB under {args.cache}")
    print(f"sources ({size}, cached in {args.cache}):", flush=True)
    wanted = {
        "passthrough": ["coco-small"],
        "reencode": ["openimages"],
        "scale": ["coco-small", "coco-large"],
    }
    needed = sorted({c for s in sections for c in wanted[s]})
    srcs = {name: ensure_sources(args.cache, corpora(scales)[name]) for name in needed}
    for name, src in srcs.items():
        print(f"  {name}: {src.summary} at {src.root}", flush=True)
    info["corpora"] = {n: s.summary | asdict(s.corpus) for n, s in srcs.items()}
    info["generate_s"] = round(time.perf_counter() - started, 1)

    runs = Runs()
    builds: dict[str, Callable[..., dict[str, Any]]] = {}
    if "passthrough" in sections:
        print("pass-through (coco-small):", flush=True)
        builds |= passthrough_section(runs, srcs["coco-small"], work, repeats, args.workers)
    if "reencode" in sections:
        print("re-encode (openimages):", flush=True)
        builds |= reencode_section(runs, srcs["openimages"], work, repeats)
    if "scale" in sections:
        print("scale (coco-small, coco-large; grouped):", flush=True)
        scale_section(runs, srcs["coco-small"], srcs["coco-large"], work, args.workers)
    table = rows(runs, args.workers, sections)
    info["measure_s"] = round(time.perf_counter() - started - info["generate_s"], 1)

    if args.profile:
        folder = args.profile_dir or args.cache / "profiles"
        folder.mkdir(parents=True, exist_ok=True)
        profiled: set[str] = set()
        for row in table:
            if row.status != "miss" or row.profile_build not in builds:
                continue
            if row.profile_build in profiled:
                continue
            profiled.add(row.profile_build)
            path = folder / f"{row.profile_build}.txt"
            print(f"profiling {row.profile_build} ({row.figure}) -> {path}", flush=True)
            try:
                builds[row.profile_build](profile=path)
            except ChildFailed as exc:
                print(f"  profile failed: {exc}")
                continue
            top = hottest(path)
            info.setdefault("profiles", {})[row.profile_build] = {"path": str(path)} | top
            for kind, frames in top.items():
                print(f"  {kind}:")
                for frame, share in frames:
                    print(f"    {share:6.1%}  {frame}")

    print()
    print_table(table)
    total = time.perf_counter() - started
    print(
        f"\n{size} run, {repeats} round(s): sources {info['generate_s']} s, "
        f"measurements {info['measure_s']} s, total {total:.0f} s"
    )
    if args.json:
        info["rows"] = [asdict(r) for r in table]
        info["runs"], info["errors"] = runs.results, runs.errors
        info["total_s"] = round(total, 1)
        args.json.write_text(json.dumps(info, indent=1, default=str) + "\n", encoding="utf-8")
        print(f"wrote {args.json}")
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
