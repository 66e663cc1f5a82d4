"""The measured programs of ``bench_scale.py``, each run in a fresh process by it.

A fresh process per run, so that a build's peak RSS is the build's (and its pool workers')
and no run warms a cache for the next one but the page cache, which every run shares alike
(the sources are read before anything is timed). Each prints one JSON line: what it did and
the seconds it took, timed around the work only (not the interpreter's start or imports).

* ``build``: :func:`tio_data.pipeline.run_build` of a recipe.
* ``tar``: the physical floor of writing a build's shards: the same members (names and
  bytes; an image member read from its source file, as a build must read it) written with
  headers from Python's ``tarfile.TarInfo.tobuf``, each member in one ``write`` call, one
  tar per shard, each ``fsync``'ed and closed, as the build's shard writer does.
* ``decode``: one full Pillow decode of each image (the build's ``verify: full`` check).
* ``bare``: the re-encode floor: read, DCT-scaled decode, resize, encode of each image with
  the codec the build uses, called directly (no checks, no hashing, no bookkeeping).
* ``naive``: what a plain script does: Pillow full decode, resize, encode.

Usage (by bench_scale.py): python benchmarks/scale_runs.py KIND [options]
"""

from __future__ import annotations

import argparse
import io
import json
import os
import resource
import sys
import tarfile
import time
from pathlib import Path
from typing import Any


def _peak_rss_mb() -> dict[str, float]:
    """Peak RSS in MiB of this process and of its largest waited-for child (pool workers).

    This process's own is ``VmHWM`` (the high-water mark of its memory map, new at exec):
    ``getrusage(RUSAGE_SELF)`` would also count the parent's size at the fork, which Linux
    carries across exec. A pool worker is forked from this process and execs at once, so its
    ``RUSAGE_CHILDREN`` figure is at most max(this process's peak, the worker's own)."""
    status = Path("/proc/self/status").read_text()
    hwm_kib = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmHWM"))
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return {"rss_self_mb": round(hwm_kib / 1024, 1), "rss_children_mb": round(children, 1)}


def build(args: argparse.Namespace) -> dict[str, Any]:
    import tio_data.pipeline as pipeline
    from tio_data.pipeline import run_build

    stages: dict[str, float] = {}  # seconds per stage (run_tasks' desc: scan, images, write)
    real_run_tasks = pipeline.run_tasks

    def timed_run_tasks(*a: Any, **k: Any) -> int:
        t = time.perf_counter()
        done = real_run_tasks(*a, **k)
        stages[k["desc"]] = stages.get(k["desc"], 0.0) + time.perf_counter() - t
        return done

    pipeline.run_tasks = timed_run_tasks  # the stages' own time, for the image-stage rows
    started = time.perf_counter()
    result = run_build(
        Path(args.recipe),
        Path(args.sources),
        Path(args.out),
        workers=args.workers,
        executor=args.executor,
        overwrite=True,
        progress=False,
        keep_work=args.keep_work,
    )
    seconds = time.perf_counter() - started
    manifest = result.manifest
    images = manifest.get("images", {})
    return {
        "seconds": seconds,
        "samples": manifest["samples"],
        "shards": len(manifest["shards"]),
        "shard_bytes": sum(s["bytes"] for s in manifest["shards"]),
        "distinct_images": images.get("distinct"),
        "codec": images.get("codec"),
        "codec_version": images.get("codec_version"),
        "stage_seconds": {k: round(v, 3) for k, v in sorted(stages.items())},
        "images_s": stages.get("images", 0.0),
        **_peak_rss_mb(),
    }


def tar(args: argparse.Namespace) -> dict[str, Any]:
    plan = json.loads(Path(args.members).read_text())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    written = 0
    started = time.perf_counter()
    with open(args.blob, "rb") as blob:
        for shard in plan["shards"]:
            with open(out / shard["name"], "wb") as fh:
                for name, kind, ref, size in shard["members"]:
                    if kind == "file":
                        data = Path(ref).read_bytes()
                    else:
                        blob.seek(ref)
                        data = blob.read(size)
                    info = tarfile.TarInfo(name)
                    info.size, info.mtime, info.mode = len(data), 946684800, 0o644
                    pad = -len(data) % tarfile.BLOCKSIZE
                    fh.write(info.tobuf(tarfile.USTAR_FORMAT) + data + b"\0" * pad)
                    written += tarfile.BLOCKSIZE + len(data) + pad
                fh.write(b"\0" * (2 * tarfile.BLOCKSIZE))
                fh.flush()
                os.fsync(fh.fileno())
    return {"seconds": time.perf_counter() - started, "bytes": written}


def _paths(args: argparse.Namespace) -> list[Path]:
    return [Path(line) for line in Path(args.paths).read_text().splitlines() if line]


def decode(args: argparse.Namespace) -> dict[str, Any]:
    from PIL import Image

    paths = _paths(args)
    started = time.perf_counter()
    for path in paths:
        with Image.open(io.BytesIO(path.read_bytes())) as im:
            im.load()
    return {"seconds": time.perf_counter() - started, "images": len(paths)}


def bare(args: argparse.Namespace) -> dict[str, Any]:
    """DCT-scaled decode at the build's reduction, resize (the build's filter), encode."""
    import numpy as np
    from PIL import Image

    from tio_data.core.images import RESIZE_FILTER, dct_reduction, fitted_size

    paths = _paths(args)
    started = time.perf_counter()
    if args.codec == "simplejpeg":
        import simplejpeg

        for path in paths:
            data = path.read_bytes()
            h, w, _, _ = simplejpeg.decode_jpeg_header(data)
            tw, th = fitted_size(w, h, args.max_side)
            r = dct_reduction(w, h, tw, th)
            pixels = simplejpeg.decode_jpeg(
                data, colorspace="RGB", min_height=-(-h // r), min_width=-(-w // r)
            )
            img = Image.fromarray(pixels).resize((tw, th), RESIZE_FILTER, box=(0, 0, w / r, h / r))
            simplejpeg.encode_jpeg(np.asarray(img), args.quality, "RGB", "420", fastdct=False)
    elif args.codec == "pillow":
        for path in paths:
            with Image.open(io.BytesIO(path.read_bytes())) as im:
                w, h = im.size
                tw, th = fitted_size(w, h, args.max_side)
                r = dct_reduction(w, h, tw, th)
                im.draft(im.mode, (w // r, h // r))  # as the build asks Pillow
                img = im.convert("RGB").resize((tw, th), RESIZE_FILTER, box=(0, 0, w / r, h / r))
                img.save(io.BytesIO(), format="JPEG", quality=args.quality)
    else:
        raise SystemExit(f"bare: unknown codec {args.codec!r}")
    return {"seconds": time.perf_counter() - started, "images": len(paths)}


def naive(args: argparse.Namespace) -> dict[str, Any]:
    from PIL import Image

    from tio_data.core.images import RESIZE_FILTER, fitted_size

    paths = _paths(args)
    started = time.perf_counter()
    for path in paths:
        with Image.open(io.BytesIO(path.read_bytes())) as im:
            rgb = im.convert("RGB")
        out = rgb.resize(fitted_size(*rgb.size, args.max_side), RESIZE_FILTER)
        out.save(io.BytesIO(), format="JPEG", quality=args.quality)
    return {"seconds": time.perf_counter() - started, "images": len(paths)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="kind", required=True)
    b = sub.add_parser("build")
    b.add_argument("--recipe", required=True)
    b.add_argument("--sources", required=True)
    b.add_argument("--out", required=True)
    b.add_argument("--workers", type=int, default=1)
    b.add_argument("--executor", choices=("local", "ray"), default="local")
    b.add_argument("--keep-work", action="store_true", help="keep OUT/.work (to measure it)")
    t = sub.add_parser("tar")
    t.add_argument("--members", required=True)
    t.add_argument("--blob", required=True)
    t.add_argument("--out", required=True)
    for name in ("decode", "bare", "naive"):
        p = sub.add_parser(name)
        p.add_argument("--paths", required=True, help="one image path per line")
        if name != "decode":
            p.add_argument("--max-side", type=int, required=True)
            p.add_argument("--quality", type=int, required=True)
        if name == "bare":
            p.add_argument("--codec", required=True)
    args = parser.parse_args()
    run = {"build": build, "tar": tar, "decode": decode, "bare": bare, "naive": naive}[args.kind]
    print(json.dumps(run(args)))
    sys.stdout.flush()


if __name__ == "__main__":
    main()
