"""TiO's whole mixture (``recipes/full.yaml``) built on TiO-size demo sources, measured.

Why this exists: every other figure comes from small trees and was extrapolated to TiO's
corpus (about 955K samples on 135K images); this builds it. The sources are the ``tio``
profile (``tio-data make-demo-sources DIR --profile tio``: every source at its published
record counts, photos shared across sources, thumbnails; ``--fraction`` scales it down),
generated once into ``--work`` and cached. Then one build per configuration, each in a fresh
child process (``scale_runs.py build``, which times the stages: scan, images and write are
the executor's task runs, ``driver`` the rest: context, plan, finalize):

* ``w1``: 1 worker, per-sample storage (the recipe as it is);
* ``w2``: 2 workers, per-sample storage: its output must be byte-identical to ``w1``'s;
* ``grouped-w2``: 2 workers, ``shard.storage: grouped``.

Per build: wall time and stage times; peak RSS of every process (the driver and each pool
worker: ``VmHWM`` from ``/proc`` sampled every 0.2 s over the child's process tree, so growth
in a process's last 0.2 s can be missed; the driver's own ``VmHWM`` at exit and ``wait4``'s
figure beside it); disk of the work folder (``--keep-work``, measured after the build: the
stages only add to it) and of the output; ``tio-data validate``; the training split's records
per source beside the paper's table (the manifest's ``paper_table``) and each source's
records read, excluded (evaluation images) and used; sha256 of every output file.

Resumable: a configuration whose ``results/{name}.json`` exists is not run again (delete it to
re-measure); the sources are not regenerated while their cache marker matches. Writes
``results/bench_full.json`` and ``results/bench_full.md`` (the README's table). Times on a
shared machine are inflated by its other load: the JSON records the load average.

Usage:
  .venv/bin/python benchmarks/bench_full.py --work /work/tmp/bench_full            # full size
  .venv/bin/python benchmarks/bench_full.py --work /work/tmp/bench_full01 --fraction 0.1
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from bench_scale import machine
from scale_corpora import REPO

RUNS = Path(__file__).resolve().parent / "scale_runs.py"
FULL = REPO / "recipes" / "full.yaml"
CLI = [sys.executable, "-m", "tio_data.cli"]
CONFIGS: dict[str, tuple[int, str]] = {  # name -> (workers, storage)
    "w1": (1, "per_sample"),
    "w2": (2, "per_sample"),
    "grouped-w2": (2, "grouped"),
}
SAMPLE_S = 0.2
MIB = 2**20


# ---------------------------------------------------------------------------------------------
# A measured child: wall time, peak RSS of every process of its tree
# ---------------------------------------------------------------------------------------------


def _status(pid: int) -> dict[str, str]:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return {}
    return dict(line.split(":\t", 1) for line in text.splitlines() if ":\t" in line)


def _children(pids: set[int]) -> set[int]:
    """Every live process whose parent is in ``pids``, transitively."""
    parent: dict[int, int] = {}
    for entry in os.scandir("/proc"):
        if entry.name.isdigit():
            try:
                stat = Path(f"/proc/{entry.name}/stat").read_text()
            except OSError:
                continue
            parent[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    tree, grown = set(pids), True
    while grown:
        more = {p for p, pp in parent.items() if pp in tree and p not in tree}
        tree |= more
        grown = bool(more)
    return tree


def measured(cmd: list[str], log: Path) -> dict[str, Any]:
    """Run ``cmd`` (stdout and stderr to ``log``); its wall time, its exit code, its last
    JSON stdout line, and the peak RSS (MiB) of each process of its tree."""
    peaks: dict[int, dict[str, Any]] = {}
    with open(log, "wb") as out:
        started = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=REPO)
        done = threading.Event()

        def sample() -> None:
            while not done.is_set():
                for pid in _children({proc.pid}):
                    st = _status(pid)
                    if "VmHWM" not in st:
                        continue
                    hwm = int(st["VmHWM"].split()[0]) / 1024
                    seen = peaks.setdefault(pid, {"name": st.get("Name", "?"), "mib": 0.0})
                    seen["mib"] = max(seen["mib"], hwm)
                done.wait(SAMPLE_S)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        seconds = time.perf_counter() - started
        done.set()
        sampler.join()
    text = log.read_text(errors="replace")
    lines = [x for x in text.splitlines() if x.startswith("{")]
    driver = peaks.pop(proc.pid, {"mib": 0.0})
    return {
        "exit": proc.returncode,
        "seconds": round(seconds, 2),
        "result": json.loads(lines[-1]) if lines else None,
        "rss_driver_mib": round(driver["mib"], 1),
        "rss_wait4_mib": round(usage.ru_maxrss / 1024, 1),
        # CPU of the child and of the children it waited for (pool workers): less inflated
        # by the machine's other load than the wall time
        "cpu_seconds": round(usage.ru_utime + usage.ru_stime, 1),
        "rss_others_mib": sorted((round(p["mib"], 1) for p in peaks.values()), reverse=True),
        "tail": text.splitlines()[-3:],
    }


# ---------------------------------------------------------------------------------------------
# What a build left
# ---------------------------------------------------------------------------------------------


def disk_mib(path: Path) -> float:
    """Disk used by ``path`` (allocated blocks, as ``du``), MiB; 0 if absent."""
    if not path.exists():
        return 0.0
    total = 0
    for root, _, files in os.walk(path):
        for name in files:
            try:
                total += os.lstat(os.path.join(root, name)).st_blocks * 512
            except OSError:
                continue
    return round(total / MIB, 1)


def output_hashes(out: Path) -> dict[str, str]:
    """sha256 of every file of a build folder but its work folder and lock."""
    hashes = {}
    for path in sorted(out.rglob("*")):
        rel = path.relative_to(out).as_posix()
        if rel.startswith(".work") or rel == ".tio-data.lock" or not path.is_file():
            continue
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        hashes[rel] = h.hexdigest()
    return hashes


def manifest_figures(out: Path) -> dict[str, Any]:
    m = json.loads((out / "manifest.json").read_text())
    return {
        "samples": m["samples"],
        "shards": len(m["shards"]),
        "shard_bytes": sum(s["bytes"] for s in m["shards"]),
        "splits": {k: v["samples"] for k, v in m["splits"].items()},
        "distinct_images": m["images"].get("distinct"),
        "sources": {
            k: {f: v[f] for f in ("read", "excluded", "rejected", "not_drawn", "used")}
            for k, v in m["sources"].items()
        },
        "paper_table": m["paper_table"],
    }


def write_recipe(folder: Path, storage: str) -> Path:
    """full.yaml, or full.yaml with grouped shards."""
    if storage == "per_sample":
        return FULL
    path = folder / f"full-{storage}.yaml"
    path.write_text(
        f"version: 1\nextends: {FULL}\nname: full-{storage}\n"
        f"shard:\n  max_samples: 1000\n  storage: {storage}\n",
        encoding="utf-8",
    )
    return path


# ---------------------------------------------------------------------------------------------
# The steps
# ---------------------------------------------------------------------------------------------


def generate(work: Path, fraction: float, photos: int) -> dict[str, Any]:
    sources = work / "sources"
    path = work / "results" / "generate.json"
    marker = sources / "PROFILE.json"
    if path.exists() and marker.exists():
        done = json.loads(path.read_text())
        if done["fraction"] != fraction or done["photos"] != photos:
            raise SystemExit(
                f"{work} holds the profile at fraction {done['fraction']} with "
                f"{done['photos']} photos: use another --work"
            )
        return done
    cmd = [*CLI, "make-demo-sources", str(sources), "--profile", "tio"]
    cmd += ["--fraction", str(fraction), "--photo-images", str(photos)]
    print(f"generating the sources: {' '.join(cmd[2:])}", flush=True)
    run = measured(cmd, work / "results" / "generate.log")
    if run["exit"] != 0:
        raise SystemExit(f"make-demo-sources failed: {run['tail']}")
    done = json.loads(marker.read_text())
    result = {
        "fraction": fraction,
        "photos": photos,
        "seconds": run["seconds"],
        "cpu_seconds": run["cpu_seconds"],
        "rss_mib": max(run["rss_driver_mib"], *run["rss_others_mib"], 0.0),
        "disk_mib": disk_mib(sources),
        "images": done["images"],
        "records": sum(done["records"].values()),
        "files": done["files"],
        "log": run["tail"],
        "load_before": os.getloadavg(),
    }
    path.write_text(json.dumps(result, indent=2) + "\n")
    return result


def build(work: Path, name: str, keep_outputs: bool) -> dict[str, Any]:
    path = work / "results" / f"{name}.json"
    if path.exists():
        print(f"{name}: done before ({path})", flush=True)
        return json.loads(path.read_text())
    workers, storage = CONFIGS[name]
    out = work / f"out-{name}"
    recipe = write_recipe(work / "results", storage)
    load = os.getloadavg()
    cmd = [sys.executable, str(RUNS), "build", "--recipe", str(recipe)]
    cmd += ["--sources", str(work / "sources"), "--out", str(out)]
    cmd += ["--workers", str(workers), "--keep-work"]
    print(f"{name}: building ({workers} worker(s), {storage})", flush=True)
    run = measured(cmd, work / "results" / f"{name}.log")
    if run["exit"] != 0 or run["result"] is None:
        raise SystemExit(f"{name}: the build failed: {run['tail']}")
    child = run.pop("result")
    stages = dict(child["stage_seconds"])
    stages["driver"] = round(child["seconds"] - sum(stages.values()), 2)
    validate = measured([*CLI, "validate", str(out)], work / "results" / f"{name}.validate.log")
    result = {
        "name": name,
        "workers": workers,
        "storage": storage,
        "seconds": round(child["seconds"], 2),
        "cpu_seconds": run["cpu_seconds"],
        "stage_seconds": stages,
        "rss_driver_mib": run["rss_driver_mib"],
        "rss_driver_vmhwm_mib": child["rss_self_mb"],
        "rss_wait4_mib": run["rss_wait4_mib"],
        "rss_workers_mib": run["rss_others_mib"],
        "work_mib": disk_mib(out / ".work"),
        "output_mib": round(disk_mib(out) - disk_mib(out / ".work"), 1),
        "valid": validate["exit"] == 0,
        "validate_seconds": validate["seconds"],
        "load_before": load,
        "load_after": os.getloadavg(),
        **manifest_figures(out),
        "hashes": output_hashes(out),
    }
    if not keep_outputs:
        shutil.rmtree(out)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"{name}: {result['seconds']} s, {result['samples']} samples", flush=True)
    return result


# ---------------------------------------------------------------------------------------------
# The table
# ---------------------------------------------------------------------------------------------


def identical(a: dict[str, Any], b: dict[str, Any]) -> str:
    if a["hashes"] == b["hashes"]:
        return f"yes ({len(a['hashes'])} files)"
    differ = sorted(
        k
        for k in a["hashes"].keys() | b["hashes"].keys()
        if a["hashes"].get(k) != b["hashes"].get(k)
    )
    return f"no: {len(differ)} files differ ({', '.join(differ[:3])}...)"


def markdown(gen: dict[str, Any], builds: dict[str, dict[str, Any]], info: dict[str, Any]) -> str:
    lines = [
        f"Profile `tio` at fraction {info['fraction']}: {gen['records']:,} records, "
        f"{gen['images']:,} images ({gen['disk_mib']:,.0f} MiB); generated in "
        f"{gen['seconds']:.0f} s wall, {gen.get('cpu_seconds', float('nan')):.0f} s CPU, "
        f"peak RSS {gen['rss_mib']:,.0f} MiB.",
        "",
        "| build | wall s | CPU s | scan | images | write | driver | peak RSS MiB, driver / pool "
        "processes | work MiB | output MiB | samples | valid |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, b in builds.items():
        st = b["stage_seconds"]
        workers = ", ".join(f"{x:.0f}" for x in b["rss_workers_mib"]) or "-"
        lines.append(
            f"| {name} | {b['seconds']:.0f} | {b.get('cpu_seconds', float('nan')):.0f} "
            f"| {st.get('scan', 0):.0f} | {st.get('images', 0):.0f} "
            f"| {st.get('write', 0):.0f} | {st['driver']:.0f} | {b['rss_driver_mib']:.0f} / "
            f"{workers} | {b['work_mib']:,.0f} | {b['output_mib']:,.0f} | {b['samples']:,} "
            f"| {'yes' if b['valid'] else 'NO'} |"
        )
    if "w1" in builds and "w2" in builds:
        lines += ["", f"w1 and w2 outputs byte-identical: {identical(builds['w1'], builds['w2'])}."]
    first = next(iter(builds.values()), None)
    if first is not None:
        lines += [
            "",
            "| source | read | excluded (eval image) | used | train records | train samples "
            "| paper samples (full corpus) |",
            "|---|---|---|---|---|---|---|",
        ]
        paper = {row["source"]: row for row in first["paper_table"]}
        srcs = first["sources"]
        for key in sorted(paper):
            row = paper[key]
            members = [s for s in srcs if s == key or (key == "llava" and s.startswith("llava"))]
            read = sum(srcs[s]["read"] for s in members)
            excluded = sum(srcs[s]["excluded"] for s in members)
            used = sum(srcs[s]["used"] for s in members)
            lines.append(
                f"| {key} | {read:,} | {excluded:,} | {used:,} | {row['records']:,} "
                f"| {row['samples']:,} | {row['paper_samples']:,} |"
            )
    m = info["machine"]
    lines += [
        "",
        f"Machine: {m['cpu']}, {m['cores_usable']} cores, {m['ram_gib']} GiB, Python "
        f"{m['python']}; commit {m['commit']}. Load average before each build: "
        + ", ".join(f"{n} {b['load_before'][0]:.1f}" for n, b in builds.items())
        + " (the machine is shared: times are inflated by the other load).",
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--work", type=Path, required=True, help="sources, outputs, results")
    parser.add_argument("--fraction", type=float, default=1.0, help="of the tio profile")
    parser.add_argument("--photo-images", type=int, default=0, help="photo-like images")
    parser.add_argument("--configs", default=",".join(CONFIGS), help="which builds, in order")
    parser.add_argument("--keep-outputs", action="store_true", help="keep the build folders")
    args = parser.parse_args()
    names = [n for n in args.configs.split(",") if n]
    unknown = sorted(set(names) - set(CONFIGS))
    if unknown:
        raise SystemExit(f"unknown configurations {unknown}; known: {', '.join(CONFIGS)}")
    (args.work / "results").mkdir(parents=True, exist_ok=True)
    gen = generate(args.work, args.fraction, args.photo_images)
    builds = {name: build(args.work, name, args.keep_outputs) for name in names}
    info = {"fraction": args.fraction, "machine": machine()}
    table = markdown(gen, builds, info)
    results = {"generate": gen, "builds": builds, **info}
    (args.work / "results" / "bench_full.json").write_text(json.dumps(results, indent=2) + "\n")
    (args.work / "results" / "bench_full.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
