"""JPEG codec speed on photo-like images: Pillow, simplejpeg and PyTurboJPEG, side by side.

For the re-encode path (``images: {mode: reencode, max_side: 512}``) and the ``draft`` check,
this times, per image, on two sets of photo-like JPEGs (``tio_data.demo.photos``: a COCO
set, 640x480 / 480x640 / 640x427, and an OpenImages set, 1024-1600 px on the long side):

* full decode; the 1/8 decode of ``verify: draft``; the decode for 512 px at the
  power-of-two DCT scale ``images.dct_reduction`` picks, and (simplejpeg) at the smallest of
  libjpeg-turbo's M/8 scales still at least 512 px;
* the resize to 512 px (Pillow for every codec) with the chosen filter (bicubic) and others;
* the encode of the 512 px image at quality 90 (4:2:0, accurate DCT);
* the whole path: ``prepare_shard_image`` (the toolkit) with each codec, the bare loop of
  each codec (open, reduced decode, resize, encode: nothing else), and the naive loop (full
  decode, resize, encode).

Every figure is CPU time of this one process (the codecs are single-threaded, and on a
shared machine other processes do not count in it), per image the median over rounds, the
entries of a row run back to back on each image; each row's ratios are against the row's
first entry (Pillow, or the chosen variant): ratios are what to read. PyTurboJPEG needs the system's
libturbojpeg (Debian: ``apt-get install libturbojpeg0``; with libjpeg-turbo 2.x, PyTurboJPEG
below 2.0); without it its entries are left out.

Usage: .venv/bin/python benchmarks/bench_codecs.py [--coco 24] [--openimages 12] [--rounds 7]
       [--json out.json]
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from tio_data.core.images import (
    RESIZE_FILTER,
    ImageInfo,
    ImageTransform,
    dct_reduction,
    fitted_size,
    inspect_image,
    prepare_shard_image,
)
from tio_data.demo.photos import Family
from tio_data.demo.photos import photo_set as demo_photo_set
from tio_data.io import jpeg_codec

MAX_SIDE = 512
QUALITY = 90
MAX_PIXELS = 100_000_000


def photo_set(family: Family, n: int, seed: int) -> list[bytes]:
    """``n`` photo-like JPEGs of ``family`` (:func:`tio_data.demo.photos.photo_set`)."""
    return demo_photo_set(family, n, seed, "bench_codecs")


def _turbo() -> object | None:
    try:
        from turbojpeg import TurboJPEG

        return TurboJPEG()
    except (ImportError, OSError, RuntimeError):  # no module, no library, wrong version
        return None


@dataclass(frozen=True)
class Image512:
    """What the stages of one image need, computed once."""

    data: bytes
    scanned: ImageInfo  # the header-only scan's
    size: tuple[int, int]  # stored pixels
    target: tuple[int, int]  # pixels after the resize
    reduce: int  # the power-of-two DCT reduction for the target
    decoded: Image.Image  # decoded at 1/reduce (Pillow)
    decoded_m8: Image.Image  # decoded at the smallest M/8 scale >= target (simplejpeg)
    resized: Image.Image  # the 512 px image


def prepare(data: bytes) -> Image512:
    import simplejpeg

    with Image.open(io.BytesIO(data)) as im:
        size = im.size
        target = fitted_size(*size, MAX_SIDE)
        reduce = dct_reduction(*size, *target)
        im.draft("RGB", (size[0] // reduce, size[1] // reduce))
        decoded = im.convert("RGB")
    m8 = Image.fromarray(simplejpeg.decode_jpeg(data, min_width=target[0], min_height=target[1]))
    scanned = inspect_image(data, max_pixels=MAX_PIXELS)
    resized = _resize(decoded, size, reduce, target)
    return Image512(data, scanned, size, target, reduce, decoded, m8, resized)


def _resize(
    im: Image.Image, size: tuple[int, int], reduce: int, target: tuple[int, int], f=RESIZE_FILTER
) -> Image.Image:
    return im.resize(target, f, box=(0, 0, size[0] / reduce, size[1] / reduce))


def _pillow_decode(data: bytes, reduce: int = 1) -> Image.Image:
    with Image.open(io.BytesIO(data)) as im:
        if reduce > 1:
            im.draft(im.mode, (im.width // reduce, im.height // reduce))
        im.load()
        return im


def _pillow_encode(im: Image.Image) -> bytes:
    out = io.BytesIO()
    im.save(out, format="JPEG", quality=QUALITY)
    return out.getvalue()


Row = list[tuple[str, Callable[[Image512], object]]]


def rows(turbo: object | None) -> dict[str, Row]:
    """Each row: (label, what runs on one image); the first entry is the row's baseline."""
    import simplejpeg

    def sj_decode(x: Image512, reduce: int) -> np.ndarray:
        w, h = x.size
        return simplejpeg.decode_jpeg(x.data, min_width=-(-w // reduce), min_height=-(-h // reduce))

    def sj_encode(im: Image.Image) -> bytes:
        return simplejpeg.encode_jpeg(np.asarray(im), QUALITY, "RGB", "420", fastdct=False)

    def pillow_path(x: Image512) -> bytes:
        return _pillow_encode(_resize(_pillow_decode(x.data, x.reduce), x.size, x.reduce, x.target))

    def sj_path(x: Image512) -> bytes:
        im = Image.fromarray(sj_decode(x, x.reduce))
        return sj_encode(_resize(im, x.size, x.reduce, x.target))

    def sj_path_m8(x: Image512) -> bytes:
        im = Image.fromarray(
            simplejpeg.decode_jpeg(x.data, min_width=x.target[0], min_height=x.target[1])
        )
        return sj_encode(im.resize(x.target, RESIZE_FILTER))

    def naive(x: Image512) -> bytes:
        im = _pillow_decode(x.data)
        return _pillow_encode(im.resize(x.target, RESIZE_FILTER))

    def toolkit(codec: str) -> Callable[[Image512], object]:
        transform = ImageTransform("reencode", MAX_SIDE, QUALITY, "full", codec)

        def run(x: Image512) -> bytes:
            scanned = x.scanned
            return prepare_shard_image(
                x.data, scanned=scanned, transform=transform, max_pixels=MAX_PIXELS
            ).jpeg

        return run

    out: dict[str, Row] = {
        "decode full": [
            ("pillow", lambda x: _pillow_decode(x.data)),
            ("simplejpeg", lambda x: sj_decode(x, 1)),
        ],
        "decode 1/8 (draft)": [
            ("pillow", lambda x: _pillow_decode(x.data, 8)),
            ("simplejpeg", lambda x: sj_decode(x, 8)),
        ],
        "decode for 512": [
            ("pillow", lambda x: _pillow_decode(x.data, x.reduce)),
            ("simplejpeg", lambda x: sj_decode(x, x.reduce)),
            (
                "simplejpeg m/8",
                lambda x: simplejpeg.decode_jpeg(
                    x.data, min_width=x.target[0], min_height=x.target[1]
                ),
            ),
        ],
        "resize to 512": [
            ("bicubic", lambda x: _resize(x.decoded, x.size, x.reduce, x.target)),
            (
                "bilinear",
                lambda x: _resize(x.decoded, x.size, x.reduce, x.target, Image.Resampling.BILINEAR),
            ),
            (
                "lanczos",
                lambda x: _resize(x.decoded, x.size, x.reduce, x.target, Image.Resampling.LANCZOS),
            ),
            ("bicubic from m/8", lambda x: x.decoded_m8.resize(x.target, RESIZE_FILTER)),
        ],
        "encode q90": [
            ("pillow", lambda x: _pillow_encode(x.resized)),
            ("simplejpeg", lambda x: sj_encode(x.resized)),
        ],
        "reencode 512: toolkit": [
            ("pillow", toolkit("pillow")),
            ("simplejpeg", toolkit("simplejpeg")),
        ],
        "reencode 512: bare loops": [
            ("pillow", pillow_path),
            ("simplejpeg", sj_path),
            ("simplejpeg m/8", sj_path_m8),
            ("naive", naive),
        ],
    }
    if turbo is not None:
        import turbojpeg

        def tj_decode(x: Image512, reduce: int) -> np.ndarray:
            return turbo.decode(x.data, pixel_format=turbojpeg.TJPF_RGB, scaling_factor=(1, reduce))

        def tj_encode(im: Image.Image) -> bytes:
            return turbo.encode(np.asarray(im), QUALITY, turbojpeg.TJPF_RGB, turbojpeg.TJSAMP_420)

        def tj_path(x: Image512) -> bytes:
            im = Image.fromarray(tj_decode(x, x.reduce))
            return tj_encode(_resize(im, x.size, x.reduce, x.target))

        out["decode full"].append(("turbojpeg", lambda x: tj_decode(x, 1)))
        out["decode 1/8 (draft)"].append(("turbojpeg", lambda x: tj_decode(x, 8)))
        out["decode for 512"].append(("turbojpeg", lambda x: tj_decode(x, x.reduce)))
        out["encode q90"].append(("turbojpeg", lambda x: tj_encode(x.resized)))
        out["reencode 512: bare loops"].insert(3, ("turbojpeg", tj_path))
    return out


def measure(
    images: list[Image512], table: dict[str, Row], rounds: int
) -> dict[str, dict[str, float]]:
    """Seconds per image of every entry: the CPU time of this process (the codecs are
    single-threaded; other processes on a shared machine do not count in it), per image the
    median over ``rounds``, entries of a row run one after another on the same image so
    that they see the same machine."""
    times: dict[tuple[str, str], list[list[float]]] = {}
    for _ in range(rounds):
        for row, entries in table.items():
            for i, x in enumerate(images):
                for label, fn in entries:
                    t = time.process_time()
                    fn(x)
                    dt = time.process_time() - t
                    per_image = times.setdefault((row, label), [[] for _ in images])
                    per_image[i].append(dt)
    out: dict[str, dict[str, float]] = {}
    for (row, label), per_image in times.items():
        total = sum(statistics.median(ts) for ts in per_image)
        out.setdefault(row, {})[label] = total / len(images)
    return out


def print_set(name: str, images: list[Image512], result: dict[str, dict[str, float]]) -> None:
    sizes = sorted({x.size for x in images})
    kb = statistics.mean(len(x.data) for x in images) / 1024
    smallest, largest = (f"{w}x{h}" for w, h in (sizes[0], sizes[-1]))
    print(f"\n{name}: {len(images)} images, {smallest} .. {largest}, mean {kb:.0f} KB")
    print(f"{'':26s} ms per image (ratio to the row's first entry)")
    for row, entries in result.items():
        base = next(iter(entries.values()))
        cells = "   ".join(
            f"{label} {t * 1000:.2f} ({t / base:.2f})" for label, t in entries.items()
        )
        print(f"{row:26s} {cells}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--coco", type=int, default=24, help="images of the COCO set")
    parser.add_argument("--openimages", type=int, default=12, help="images of the OpenImages set")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="also write the medians (seconds) here")
    args = parser.parse_args(argv)
    turbo = _turbo()
    print(f"codecs: {jpeg_codec.version('simplejpeg')}")
    print(f"auto resolves to: {jpeg_codec.resolve('auto')}")
    if turbo is None:
        print("PyTurboJPEG or libturbojpeg not installed: its entries are left out")
    else:
        import importlib.metadata

        print(
            f"PyTurboJPEG {importlib.metadata.version('PyTurboJPEG')} (the system's libturbojpeg)"
        )
    report = {}
    for family, n in (("coco", args.coco), ("openimages", args.openimages)):
        images = [prepare(d) for d in photo_set(family, n, args.seed)]
        result = measure(images, rows(turbo), args.rounds)
        print_set(family, images, result)
        report[family] = result
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
