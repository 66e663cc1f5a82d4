"""Damaged JPEGs: does every check of the image stage refuse what the full decode refuses?

The corruption check of each distinct image is a full decode by Pillow (``verify: full``),
and could be a reduced-size one (``verify: draft``: libjpeg-turbo's 1/8 DCT scaling, which
still entropy-decodes every coefficient) or the re-encode path's own decode (DCT-scaled, by
Pillow or by simplejpeg with its complaints left to Pillow). This generates photo-like
640x480 JPEGs in several encodings (baseline 4:2:0, progressive, 4:4:4, gray, restart
markers, optimized Huffman tables), damages each of them in many ways (truncations at every
part of the file, byte and bit flips and zeroed ranges in the entropy-coded data, inserted
and deleted bytes, early end markers, damaged marker segments), and compares, file by file:

* the toolkit's verdicts: ``pillow_full`` (the scan's header check, then ``verify_image``:
  the reference), ``draft`` (``prepare_shard_image`` with passthrough/draft),
  ``reencode_pillow`` and ``reencode_simplejpeg`` (reencode to 512 px); each verdict is "ok"
  or the reject reason;
* the raw libraries, to show why the codec path leaves complaints to Pillow:
  ``simplejpeg`` (strict: warnings raise) and, when installed, ``turbojpeg`` (PyTurboJPEG,
  a warning counted as a complaint), full and 1/8 scale. Their verdicts are "ok",
  "complaint" (a libjpeg-turbo warning or error).

It prints a table per kind of damage (files refused by each check), the disagreements with
``pillow_full`` (exit status 1 if a toolkit check has any), and the time of a draft check
against a full one on the undamaged files (CPU time of this process, per file the median
over rounds, the two checks back to back).

Usage: .venv/bin/python benchmarks/verify_damage.py [--photos 2] [--per-kind 9] [--seed 0]
(defaults: 2 photos x 6 encodings x 10 kinds x 9 = 1,080 damaged files, about a minute).
"""

from __future__ import annotations

import argparse
import io
import random
import statistics
import time
import warnings
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from PIL import Image

from tio_data.core.images import (
    ImageError,
    ImageTransform,
    inspect_image,
    prepare_shard_image,
    verify_image,
)
from tio_data.demo.photos import DemoImages, render_photo
from tio_data.demo.scene import _ImageSpec

MAX_PIXELS = 100_000_000  # the recipe's default limits.max_image_pixels
PHOTO_SIZE = (640, 480)  # COCO's
ENCODINGS: dict[str, dict[str, object]] = {
    "baseline": {"quality": 92},
    "progressive": {"quality": 90, "progressive": True},
    "yuv444": {"quality": 95, "subsampling": 0},
    "gray": {"quality": 90},
    "restart": {"quality": 90, "restart_marker_rows": 2},
    "optimized": {"quality": 85, "optimize": True},
}

TOOLKIT = {
    "pillow_full": None,  # the reference: the scan's full decode
    "draft": ImageTransform("passthrough", None, 90, "draft", "pillow"),
    "reencode_pillow": ImageTransform("reencode", 512, 90, "full", "pillow"),
    "reencode_simplejpeg": ImageTransform("reencode", 512, 90, "full", "simplejpeg"),
}


# --- the files --------------------------------------------------------------------------


def photo_jpegs(n_photos: int, seed: int) -> list[tuple[str, bytes]]:
    """``n_photos`` photo-like 640x480 images (``tio_data.demo.photos``) in every encoding of
    :data:`ENCODINGS`, as (label "encoding/photo", JPEG bytes); a function of ``seed`` alone."""
    images = DemoImages(style="photo", coco_size=PHOTO_SIZE, openimages_long_side=(640, 640))
    out = []
    for i in range(n_photos):
        spec = _ImageSpec(key=str(i), rel_path=f"damage/{i}.jpg", width=640, height=480, objects=())
        with Image.open(io.BytesIO(render_photo(spec, seed, images, "coco"))) as im:
            rgb = im.convert("RGB")
        for name, options in ENCODINGS.items():
            source = rgb.convert("L") if name == "gray" else rgb
            buf = io.BytesIO()
            source.save(buf, format="JPEG", **options)
            out.append((f"{name}/{i}", buf.getvalue()))
    return out


def _segments(data: bytes) -> tuple[list[tuple[int, int, int]], int]:
    """The marker segments before the first scan as (marker, start, length field), and where
    the first scan's entropy-coded data starts."""
    pos, segments = 2, []
    while pos + 4 <= len(data) and data[pos] == 0xFF:
        marker = data[pos + 1]
        length = int.from_bytes(data[pos + 2 : pos + 4], "big")
        segments.append((marker, pos, length))
        pos += 2 + length
        if marker == 0xDA:  # SOS: entropy-coded data follows
            return segments, pos
    raise ValueError("no scan found: not a JPEG this study made")


def _in_scan(rng: random.Random, scan: int, data: bytes) -> int:
    return rng.randrange(scan, len(data) - 2)  # entropy-coded data, EOI excluded


def _truncate(rng: random.Random, data: bytes, scan: int) -> bytes:
    return data[: rng.randrange(2, len(data) - 2)]  # anywhere, headers included


def _truncate_tail(rng: random.Random, data: bytes, scan: int) -> bytes:
    return data[: len(data) - rng.randrange(1, 65)]  # the last 1..64 bytes lost


def _flip_byte(rng: random.Random, data: bytes, scan: int) -> bytes:
    out = bytearray(data)
    out[_in_scan(rng, scan, data)] ^= rng.randrange(1, 256)
    return bytes(out)


def _flip_bits(rng: random.Random, data: bytes, scan: int) -> bytes:
    out = bytearray(data)
    for _ in range(rng.randrange(2, 21)):
        out[_in_scan(rng, scan, data)] ^= 1 << rng.randrange(8)
    return bytes(out)


def _zero_range(rng: random.Random, data: bytes, scan: int) -> bytes:
    start = _in_scan(rng, scan, data)
    end = min(len(data) - 2, start + rng.choice([16, 64, 256, 1024, 4096]))
    return data[:start] + bytes(end - start) + data[end:]


def _insert(rng: random.Random, data: bytes, scan: int) -> bytes:
    at = _in_scan(rng, scan, data)
    return data[:at] + rng.randbytes(rng.randrange(1, 65)) + data[at:]


def _delete(rng: random.Random, data: bytes, scan: int) -> bytes:
    at = _in_scan(rng, scan, data)
    return data[:at] + data[at + rng.randrange(1, 65) :]


def _early_marker(rng: random.Random, data: bytes, scan: int) -> bytes:
    """An end-of-image, restart or start-of-image marker written over the scan data."""
    at = _in_scan(rng, scan, data)
    marker = rng.choice([b"\xff\xd9", b"\xff\xd0", b"\xff\xd3", b"\xff\xd8"])
    return data[:at] + marker + data[at + 2 :]


def _marker_type(rng: random.Random, data: bytes, scan: int) -> bytes:
    """A header segment's marker turned into another one."""
    segments, _ = _segments(data)
    _, start, _ = rng.choice(segments)
    out = bytearray(data)
    out[start + 1] = rng.choice([m for m in range(0xC0, 0xFF) if m != data[start + 1]])
    return bytes(out)


def _marker_body(rng: random.Random, data: bytes, scan: int) -> bytes:
    """A header segment's length field or one byte of its body changed (DQT, DHT, SOF, SOS,
    APP...)."""
    segments, _ = _segments(data)
    _, start, length = rng.choice(segments)
    out = bytearray(data)
    if rng.random() < 0.3:
        out[start + 2 : start + 4] = rng.randrange(65536).to_bytes(2, "big")
    else:
        out[rng.randrange(start + 4, start + 2 + length)] ^= rng.randrange(1, 256)
    return bytes(out)


DAMAGES: dict[str, Callable[[random.Random, bytes, int], bytes]] = {
    "truncate": _truncate,
    "truncate_tail": _truncate_tail,
    "flip_byte": _flip_byte,
    "flip_bits": _flip_bits,
    "zero_range": _zero_range,
    "insert": _insert,
    "delete": _delete,
    "early_marker": _early_marker,
    "marker_type": _marker_type,
    "marker_body": _marker_body,
}


@dataclass(frozen=True)
class Damaged:
    base: str  # label of the undamaged file
    kind: str  # a key of DAMAGES
    data: bytes


def damaged_files(bases: list[tuple[str, bytes]], per_kind: int, seed: int) -> Iterator[Damaged]:
    """``per_kind`` files per kind of damage per base file; a function of the arguments."""
    for label, data in bases:
        _, scan = _segments(data)
        for kind, damage in DAMAGES.items():
            rng = random.Random(f"{seed}:{label}:{kind}")
            for _ in range(per_kind):
                yield Damaged(label, kind, damage(rng, data, scan))


# --- the verdicts -------------------------------------------------------------------------


def toolkit_verdicts(data: bytes) -> dict[str, str]:
    """ "ok" or the reject reason of each toolkit check. The header-only scan comes first,
    as in a build: a file it refuses never reaches a decode, whatever the check."""
    try:
        scanned = inspect_image(data, max_pixels=MAX_PIXELS)
    except ImageError as err:
        return dict.fromkeys(TOOLKIT, f"scan:{err.code}")
    out = {}
    for name, transform in TOOLKIT.items():
        try:
            if transform is None:
                verify_image(data, max_pixels=MAX_PIXELS)
            else:
                prepare_shard_image(
                    data, scanned=scanned, transform=transform, max_pixels=MAX_PIXELS
                )
            out[name] = "ok"
        except ImageError as err:
            out[name] = err.code
    return out


def library_verdicts(data: bytes) -> dict[str, str]:
    """ "ok" or "complaint" of the raw libraries (any libjpeg-turbo warning or error)."""
    import simplejpeg

    out = {}
    for scale in (1, 8):
        try:
            kw = {}
            if scale > 1:
                h, w, _, _ = simplejpeg.decode_jpeg_header(data)
                kw = {"min_height": -(-h // scale), "min_width": -(-w // scale)}
            simplejpeg.decode_jpeg(data, strict=True, **kw)
            out[f"simplejpeg_1/{scale}"] = "ok"
        except ValueError:
            out[f"simplejpeg_1/{scale}"] = "complaint"
    turbo = _turbojpeg()
    if turbo is not None:
        for scale in (1, 8):
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                try:
                    turbo.decode(data, scaling_factor=(1, scale))
                    out[f"turbojpeg_1/{scale}"] = "ok"
                except (OSError, UserWarning):
                    out[f"turbojpeg_1/{scale}"] = "complaint"
    return out


_TURBO: list[object] = []


def _turbojpeg() -> object | None:
    """PyTurboJPEG's decoder, or None when it or the system's libturbojpeg is missing."""
    if not _TURBO:
        try:
            from turbojpeg import TurboJPEG

            _TURBO.append(TurboJPEG())
        except (ImportError, OSError, RuntimeError):  # no module, no library, wrong version
            _TURBO.append(None)
    return _TURBO[0]


@dataclass
class Study:
    """Counts over the damaged files: refused per (kind, check), and per check the files it
    refuses that the reference accepts (``stricter``) and the other way round (``laxer``);
    a toolkit check must also give the reference's reason (``other_reason``)."""

    files: Counter[str]
    refused: Counter[tuple[str, str]]
    stricter: Counter[str]
    laxer: Counter[str]
    other_reason: Counter[str]
    examples: dict[str, str]  # check -> one disagreeing file, described

    @property
    def checks(self) -> list[str]:
        return sorted({c for _, c in self.refused}, key=_check_order)

    def toolkit_disagreements(self) -> int:
        return sum(self.stricter[c] + self.laxer[c] + self.other_reason[c] for c in TOOLKIT)


def _check_order(name: str) -> tuple[int, str]:
    return (0 if name in TOOLKIT else 1, name)


def run_study(files: Iterator[Damaged], *, libraries: bool = True) -> Study:
    study = Study(Counter(), Counter(), Counter(), Counter(), Counter(), {})
    for f in files:
        study.files[f.kind] += 1
        verdicts = toolkit_verdicts(f.data)
        if libraries:
            verdicts.update(library_verdicts(f.data))
        reference = verdicts["pillow_full"]
        for check, verdict in verdicts.items():
            if verdict != "ok":
                study.refused[(f.kind, check)] += 1
            if (verdict == "ok") != (reference == "ok"):
                (study.laxer if verdict == "ok" else study.stricter)[check] += 1
            elif check in TOOLKIT and verdict != reference:
                study.other_reason[check] += 1
            else:
                continue
            study.examples.setdefault(check, f"{f.base} {f.kind}: {verdict}, reference {reference}")
    return study


def draft_speed(bases: list[tuple[str, bytes]], rounds: int = 15) -> dict[str, float]:
    """CPU time of the draft check over the full one (passthrough, the undamaged files) per
    encoding and for all: per file the median over ``rounds``, the two checks back to back
    on each file."""
    full = ImageTransform("passthrough", None, 90, "full", "pillow")
    checks = {"full": full, "draft": TOOLKIT["draft"]}
    times: dict[str, list[list[float]]] = {name: [[] for _ in bases] for name in checks}
    for _ in range(rounds):
        for i, (_, data) in enumerate(bases):
            scanned = inspect_image(data, max_pixels=MAX_PIXELS)
            for name, transform in checks.items():
                t = time.process_time()
                prepare_shard_image(
                    data, scanned=scanned, transform=transform, max_pixels=MAX_PIXELS
                )
                times[name][i].append(time.process_time() - t)
    groups = {"all": list(range(len(bases)))}
    for i, (label, _) in enumerate(bases):
        groups.setdefault(label.split("/")[0], []).append(i)
    return {
        group: sum(statistics.median(times["draft"][i]) for i in members)
        / sum(statistics.median(times["full"][i]) for i in members)
        for group, members in groups.items()
    }


SHORT = {
    "pillow_full": "full",
    "draft": "draft",
    "reencode_pillow": "re_pil",
    "reencode_simplejpeg": "re_sj",
    "simplejpeg_1/1": "sj",
    "simplejpeg_1/8": "sj/8",
    "turbojpeg_1/1": "tj",
    "turbojpeg_1/8": "tj/8",
}


def print_table(study: Study) -> None:
    checks = study.checks
    head = " ".join(f"{SHORT.get(c, c):>7s}" for c in checks)
    print(f"{'damage':14s} {'files':>5s} {head}")
    for kind in DAMAGES:
        row = " ".join(f"{study.refused[(kind, c)]:7d}" for c in checks)
        print(f"{kind:14s} {study.files[kind]:5d} {row}")
    total = sum(study.files.values())
    row = " ".join(f"{sum(study.refused[(k, c)] for k in DAMAGES):7d}" for c in checks)
    print(f"{'all':14s} {total:5d} {row}")
    for label, counts in (
        ("stricter", study.stricter),
        ("laxer", study.laxer),
        ("other reason", study.other_reason),
    ):
        print(f"{label:14s} {'':5s} " + " ".join(f"{counts[c]:7d}" for c in checks))
    print(
        "full: the scan's full decode (the reference); draft: passthrough, verify draft; "
        "re_pil/re_sj: reencode to 512 with Pillow/simplejpeg; sj, tj: simplejpeg (strict) "
        "and PyTurboJPEG alone, full and 1/8 scale; stricter/laxer: files refused/accepted "
        "against the reference"
    )
    for check, example in study.examples.items():
        print(f"  e.g. {SHORT.get(check, check)}: {example}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--photos", type=int, default=2, help="photos (x 6 encodings)")
    parser.add_argument("--per-kind", type=int, default=9, help="files per kind per base file")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    bases = photo_jpegs(args.photos, args.seed)
    sizes = [len(d) // 1024 for _, d in bases]
    print(f"{len(bases)} base JPEGs 640x480 ({min(sizes)}-{max(sizes)} KB): {', '.join(ENCODINGS)}")
    if _turbojpeg() is None:
        print("(PyTurboJPEG or libturbojpeg not installed: its columns are left out)")
    study = run_study(damaged_files(bases, args.per_kind, args.seed))
    print("files refused by each check (toolkit: pillow_full is the reference; libraries: raw)")
    print_table(study)
    ratios = draft_speed(bases)
    print(
        "draft check time / full check time: "
        + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items())
    )
    return 1 if study.toolkit_disagreements() else 0


if __name__ == "__main__":
    raise SystemExit(main())
