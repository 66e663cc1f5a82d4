"""Near-copies of evaluation images: recall per kind of copy, false matches, cost.

On photo-like JPEGs at the real sizes (``tio_data.demo.photos``: a COCO set, 640x480 /
480x640 / 640x427, and an OpenImages set, 1024-1600 px on the long side), each photo plays
an evaluation image, hashed as the image stage hashes an evaluation image no split draws
(``perceptual_hash_of``: a reduced decode, at least 64 px a side). Its copies are made the
way the web and the hubs make them (each saved as a JPEG at quality 90, then hashed as a
training image is: the image stage's full decode, ``prepare_shard_image(perceptual=True)``):

* resized to 50 % and 25 % (bicubic);
* re-encoded at JPEG quality 30, 50, 70 and 95 (the copy itself at that quality);
* cropped by 2, 5 and 10 % of each side's length (split between its two ends at random);
* brightened (x1.3) and darkened (x0.7);
* converted to gray;
* letter-boxed: padded with black bars to a square, and to 16:9 (pillar-boxed portraits);
* and, as a control that must not match, mirrored (a horizontal flip).

Printed: recall per kind at several distances; false matches among all pairs of distinct
photos at each distance (with the number of pairs and the smallest distance found); the
hash's extra CPU time per image as a ratio of the image stage's own (``prepare_shard_image``
with and without ``perceptual``, back to back on each image, defaults: passthrough, full
verification; and reencode to 512 px); and the index's time for TiO's size (135K training x
30K evaluation hashes, uniform random: the candidates per query then follow the formula).

Usage: .venv/bin/python benchmarks/bench_near_duplicates.py [--coco 400] [--openimages 150]
       [--rounds 5] [--json out.json]
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import random
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image, ImageEnhance

from tio_data.config.recipe import ImagesSpec
from tio_data.core.images import (
    ImageInfo,
    ImageTransform,
    inspect_image,
    perceptual_hash_of,
    prepare_shard_image,
)
from tio_data.core.perceptual_hash import (
    CROP_MARGIN,
    CROP_SHARES,
    HASH_BITS,
    HammingIndex,
    hamming,
    popcount64,
)
from tio_data.demo.photos import Family
from tio_data.demo.photos import photo_set as demo_photo_set

MAX_PIXELS = 100_000_000
DISTANCES = (4, 6, 8, 10, 12)
COPY_QUALITY = 90


def photo_set(family: Family, n: int, seed: int) -> list[bytes]:
    """``n`` photo-like JPEGs of ``family`` (:func:`tio_data.demo.photos.photo_set`)."""
    return demo_photo_set(family, n, seed, "bench_near_duplicates")


def _jpeg(im: Image.Image, quality: int = COPY_QUALITY) -> bytes:
    buf = io.BytesIO()
    im.save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _crop(share: float) -> Callable[[Image.Image, random.Random], Image.Image]:
    def crop(im: Image.Image, rng: random.Random) -> Image.Image:
        w, h = im.size
        cw, ch = round(w * share), round(h * share)
        left, top = rng.randint(0, cw), rng.randint(0, ch)
        return im.crop((left, top, w - (cw - left), h - (ch - top)))

    return crop


def _boxed(aspect: float) -> Callable[[Image.Image, random.Random], Image.Image]:
    """Padded with black bars to ``aspect`` (width / height; a portrait gets its inverse)."""

    def boxed(im: Image.Image, rng: random.Random) -> Image.Image:
        w, h = im.size
        a = aspect if w >= h else 1 / aspect
        size = (round(h * a), h) if w / h < a else (w, round(w / a))
        canvas = Image.new("RGB", size, (0, 0, 0))
        canvas.paste(im, ((size[0] - w) // 2, (size[1] - h) // 2))
        return canvas

    return boxed


def _resized(share: float) -> Callable[[Image.Image, random.Random], Image.Image]:
    def resized(im: Image.Image, rng: random.Random) -> Image.Image:
        w, h = im.size
        return im.resize((round(w * share), round(h * share)), Image.Resampling.BICUBIC)

    return resized


def _requality(quality: int) -> Callable[[Image.Image, random.Random], bytes]:
    return lambda im, rng: _jpeg(im, quality)


KINDS: dict[str, Callable[[Image.Image, random.Random], Image.Image | bytes]] = {
    "resize 50%": _resized(0.5),
    "resize 25%": _resized(0.25),
    **{f"JPEG q{q}": _requality(q) for q in (30, 50, 70, 95)},
    "crop 2%": _crop(0.02),
    "crop 5%": _crop(0.05),
    "crop 10%": _crop(0.10),
    "brighter x1.3": lambda im, rng: ImageEnhance.Brightness(im).enhance(1.3),
    "darker x0.7": lambda im, rng: ImageEnhance.Brightness(im).enhance(0.7),
    "gray": lambda im, rng: im.convert("L"),
    "letter-box 1:1": _boxed(1.0),
    "letter-box 16:9": _boxed(16 / 9),
    "mirrored (control)": lambda im, rng: im.transpose(Image.Transpose.FLIP_LEFT_RIGHT),
}


def _scanned(data: bytes) -> ImageInfo:
    return inspect_image(data, max_pixels=MAX_PIXELS)


def training_hash(data: bytes, transform: ImageTransform) -> int:
    """A training image's hash: the image stage's own decode."""
    shard = prepare_shard_image(
        data, scanned=_scanned(data), transform=transform, max_pixels=MAX_PIXELS, perceptual=True
    )
    assert shard.phash is not None
    return shard.phash


def evaluation_hashes(data: bytes) -> list[int]:
    """An evaluation image's hashes when no split draws it (the hash-only reduced decode):
    the image's, then its crops' (``leakage.crops``, the default)."""
    hashes = perceptual_hash_of(data, scanned=_scanned(data), max_pixels=MAX_PIXELS, crops=True)
    return [hashes.image, *hashes.crops]


def recall(
    photos: list[bytes], transform: ImageTransform, seed: int
) -> dict[str, dict[str, list[int]]]:
    """Per kind, the distance of each copy to its photo: to the photo's own hash
    (``whole``), and with the crops' hashes (``crops``: the smaller of that and the nearest
    crop's distance plus ``CROP_MARGIN``, so that "within d" means what the build does)."""
    out: dict[str, dict[str, list[int]]] = {k: {"whole": [], "crops": []} for k in KINDS}
    for n, data in enumerate(photos):
        original = evaluation_hashes(data)
        with Image.open(io.BytesIO(data)) as im:
            im.load()
            for kind, make in KINDS.items():
                rng = random.Random(f"{seed}:{n}:{kind}")
                copy = make(im, rng)
                copy_bytes = copy if isinstance(copy, bytes) else _jpeg(copy)
                copied = training_hash(copy_bytes, transform)
                out[kind]["whole"].append(hamming(original[0], copied))
                out[kind]["crops"].append(_effective(copied, original))
    return out


def false_matches(hashes: list[int]) -> tuple[int, dict[int, int], int]:
    """(pairs, distance -> pairs at or below it, smallest distance) over all pairs."""
    h = np.array(hashes, dtype=np.uint64)
    i, j = np.triu_indices(len(h), k=1)
    d = popcount64(h[i] ^ h[j])
    return len(d), {t: int((d <= t).sum()) for t in DISTANCES}, int(d.min())


def _effective(training: int, evaluation: list[int]) -> int:
    """The distance the build compares with ``max_distance`` (see :func:`recall`)."""
    crops = min((hamming(training, h) for h in evaluation[1:]), default=HASH_BITS)
    return min(hamming(training, evaluation[0]), crops + CROP_MARGIN)


def false_matches_with_crops(
    training: list[int], evaluation: list[list[int]]
) -> tuple[int, dict[int, int], int]:
    """As :func:`false_matches`, for every (training photo, other evaluation photo) pair,
    by the distance the build compares (:func:`_effective`; ordered pairs: the crops make
    the comparison asymmetric)."""
    t = np.array(training, dtype=np.uint64)
    nearest = []
    for j, hashes in enumerate(evaluation):
        d = popcount64(t[:, None] ^ np.array(hashes, dtype=np.uint64)[None, :])
        d = np.minimum(d[:, 0], d[:, 1:].min(axis=1) + CROP_MARGIN)
        nearest.append(np.delete(d, j))
    d = np.concatenate(nearest)
    return len(d), {x: int((d <= x).sum()) for x in DISTANCES}, int(d.min())


def _cpu(f: Callable[..., object], *args: object) -> float:
    t = time.process_time()
    f(*args)
    return time.process_time() - t


def stage_cost(photos: list[bytes], transform: ImageTransform, rounds: int) -> tuple[float, float]:
    """(CPU seconds per image without the hash, ratio with it): the image stage's per-image
    work (sha256 of the bytes, ``prepare_shard_image``), without and with ``perceptual``
    back to back on each image ``rounds`` times, each image's fastest run of either kept
    (other processes only ever add time: the minimum is the least disturbed)."""
    scanned = [_scanned(d) for d in photos]

    def one(data: bytes, info: ImageInfo, perceptual: bool) -> None:
        hashlib.sha256(data).hexdigest()
        prepare_shard_image(
            data, scanned=info, transform=transform, max_pixels=MAX_PIXELS, perceptual=perceptual
        )

    base = with_hash = 0.0
    for data, info in zip(photos, scanned, strict=True):
        a, b = [], []
        for r in range(rounds):
            order = (False, True) if r % 2 else (True, False)
            for perceptual in order:
                (b if perceptual else a).append(_cpu(one, data, info, perceptual))
        base += min(a)
        with_hash += min(b)
    return base / len(photos), with_hash / base


def _hash_only(data: bytes, info: ImageInfo, crops: bool) -> None:
    perceptual_hash_of(data, scanned=info, max_pixels=MAX_PIXELS, crops=crops)


def crop_cost(photos: list[bytes], rounds: int) -> tuple[float, float]:
    """(CPU seconds per evaluation image for the hash-only decode and hash, the same with
    its crops' hashes): what ``leakage.crops`` adds per evaluation image, fastest of
    ``rounds`` back-to-back runs each."""
    plain = with_crops = 0.0
    for data in photos:
        info = _scanned(data)
        runs: dict[bool, list[float]] = {False: [], True: []}
        for r in range(rounds):
            for crops in (False, True) if r % 2 else (True, False):
                runs[crops].append(_cpu(_hash_only, data, info, crops))
        plain += min(runs[False])
        with_crops += min(runs[True])
    return plain / len(photos), with_crops / len(photos)


def index_time(n_train: int, n_eval: int, distance: int, seed: int) -> tuple[float, int]:
    """(CPU seconds, pairs found) of indexing ``n_eval`` random hashes and searching
    ``n_train``."""
    rng = np.random.default_rng(seed)
    train = rng.integers(0, 2**63, n_train, dtype=np.uint64) * np.uint64(2) + rng.integers(
        0, 2, n_train, dtype=np.uint64
    )
    evaluation = rng.integers(0, 2**63, n_eval, dtype=np.uint64) * np.uint64(2)
    t = time.process_time()
    found = HammingIndex(evaluation, distance).search(train)
    return time.process_time() - t, len(found)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--coco", type=int, default=400, help="photos of the COCO set")
    parser.add_argument("--openimages", type=int, default=150, help="photos of the OpenImages set")
    parser.add_argument("--rounds", type=int, default=9, help="runs per image, cost measurement")
    parser.add_argument("--only-cost", action="store_true", help="measure the cost alone")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--index-train", type=int, default=135_000)
    parser.add_argument("--index-eval", type=int, default=30_000)
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args(argv)

    photos = photo_set("coco", args.coco, args.seed) + photo_set(
        "openimages", args.openimages, args.seed
    )
    default = ImageTransform.from_spec(ImagesSpec())
    result: dict[str, object] = {"photos": len(photos)}

    costs = (
        ("passthrough, verify full (defaults)", default),
        (
            "reencode max_side 512",
            ImageTransform.from_spec(ImagesSpec(mode="reencode", max_side=512)),
        ),
    )
    if args.only_cost:
        for label, transform in costs:
            for family, part in (
                ("COCO", photos[: args.coco]),
                ("OpenImages", photos[args.coco :]),
            ):
                per_image, ratio = stage_cost(part, transform, args.rounds)
                print(
                    f"image stage, {label}, {family}: {1e3 * per_image:.2f} ms per image; "
                    f"with the hash {ratio:.3f}x"
                )
        return 0
    distances = recall(photos, default, args.seed)
    print(f"recall on {len(photos)} photos ({args.coco} COCO, {args.openimages} OpenImages)")
    table: dict[str, dict[str, object]] = {}
    for side in ("whole", "crops"):
        print(
            f"\n{side}: the copy's distance to "
            + ("the photo's own hash" if side == "whole" else "the nearest of its 19 hashes")
        )
        print("| copy | " + " | ".join(f"d <= {t}" for t in DISTANCES) + " | median | max |")
        print("|---|" + "---|" * (len(DISTANCES) + 2))
        for kind, by_side in distances.items():
            ds = by_side[side]
            shares = [sum(d <= t for d in ds) / len(ds) for t in DISTANCES]
            table.setdefault(kind, {})[side] = {
                "recall": dict(zip(DISTANCES, shares, strict=True)),
                "median": statistics.median(ds),
                "max": max(ds),
            }
            cells = " | ".join(f"{100 * s:.1f} %" for s in shares)
            print(f"| {kind} | {cells} | {statistics.median(ds):g} | {max(ds)} |")
    result["recall"] = table

    evaluation = [evaluation_hashes(d) for d in photos]
    training = [training_hash(d, default) for d in photos]
    pairs, within, smallest = false_matches_with_crops(training, evaluation)
    print(
        f"false matches among {pairs:,} (training photo, other evaluation photo) pairs, "
        f"with the 19 evaluation hashes (crops within d - {CROP_MARGIN}): "
        + ", ".join(f"d <= {t}: {n}" for t, n in within.items())
        + f"; smallest distance {smallest}"
    )
    result["false_matches with crops"] = {"pairs": pairs, "within": within, "min": smallest}
    for name, hashes in (
        ("evaluation hashes (reduced decode)", [e[0] for e in evaluation]),
        ("training hashes (full decode)", training),
    ):
        pairs, within, smallest = false_matches(hashes)
        print(
            f"false matches among {pairs:,} pairs of distinct photos, {name}: "
            + ", ".join(f"d <= {t}: {n}" for t, n in within.items())
            + f"; smallest distance {smallest}"
        )
        result[f"false_matches {name}"] = {"pairs": pairs, "within": within, "min": smallest}

    for label, transform in costs:
        per_image, ratio = stage_cost(photos[: max(40, len(photos) // 4)], transform, args.rounds)
        print(
            f"image stage, {label}: {1e3 * per_image:.2f} ms per image; with the hash "
            f"{ratio:.3f}x (+{100 * (ratio - 1):.1f} %)"
        )
        result[f"cost {label}"] = {"per_image_s": per_image, "ratio": ratio}

    plain, cropped = crop_cost(photos[: max(40, len(photos) // 4)], args.rounds)
    print(
        f"evaluation image, hash-only decode: {1e3 * plain:.2f} ms; with its crops' hashes "
        f"{1e3 * cropped:.2f} ms"
    )
    result["cost crops"] = {"plain_s": plain, "with_crops_s": cropped}
    n_crops = 1 + 9 * len(CROP_SHARES)
    seconds, found = index_time(args.index_train, n_crops * args.index_eval, 6, args.seed)
    print(
        f"index with crops: {args.index_train:,} x {n_crops} x {args.index_eval:,} random "
        f"hashes, d <= 6: {seconds:.2f} s CPU ({found} pairs)"
    )
    result["index d6 with crops"] = seconds
    for d in DISTANCES:
        seconds, found = index_time(args.index_train, args.index_eval, d, args.seed)
        print(
            f"index: {args.index_train:,} x {args.index_eval:,} random hashes, d <= {d}: "
            f"{seconds:.2f} s CPU ({found} pairs)"
        )
        result[f"index d{d}"] = seconds
    if args.json:
        args.json.write_text(json.dumps(result, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
