"""The JPEG codecs of the re-encode path: Pillow (always there) and simplejpeg, the faster
one chosen by ``auto`` (README, "Images", has the measurements).

Both wrap libjpeg-turbo. :mod:`tio_data.core.images` owns the rules (verification, colour
conversion, orientation, resize); this module only decodes and encodes, and a complaint
of simplejpeg hands the image back to Pillow, whose verdict counts.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import io
import re
from functools import cache
from pathlib import Path

import numpy as np
from PIL import Image, features

PREFERENCE = ("simplejpeg", "pillow")  # auto's order, measured (README, "Images")
CODECS = frozenset(PREFERENCE)


class CodecUnavailableError(ValueError):
    """The recipe names a codec that is not installed here."""


@cache
def installed(name: str) -> bool:
    """Whether the codec ``name`` can be used in this environment."""
    if name == "pillow":
        return True
    if name == "simplejpeg":
        return importlib.util.find_spec("simplejpeg") is not None
    raise ValueError(f"unknown JPEG codec {name!r} (known: {', '.join(sorted(CODECS))})")


def resolve(name: str) -> str:
    """``auto`` -> the first installed codec of :data:`PREFERENCE`; a named codec -> itself,
    if it is installed."""
    if name == "auto":
        return next(codec for codec in PREFERENCE if installed(codec))
    if not installed(name):
        raise CodecUnavailableError(
            f"images.codec: {name} is not installed (pip install {name}), or use codec: auto"
        )
    return name


@cache
def version(name: str) -> str:
    """Everything that decides the bytes the codec writes, for the manifest: the codec's
    version and its libjpeg-turbo's, plus Pillow's (it resizes, and decodes what the codec
    does not) for a codec other than Pillow."""
    pillow = f"Pillow {importlib.metadata.version('pillow')} (libjpeg-turbo {_pillow_libjpeg()})"
    if name == "pillow":
        return pillow
    if name == "simplejpeg":
        return (
            f"simplejpeg {importlib.metadata.version('simplejpeg')} "
            f"(libjpeg-turbo {_simplejpeg_libjpeg()}); {pillow}"
        )
    raise ValueError(f"unknown JPEG codec {name!r}")


def _pillow_libjpeg() -> str:
    return features.version("libjpeg_turbo") or features.version("jpg") or "unknown"


def _simplejpeg_libjpeg() -> str:
    """The libjpeg-turbo version built into simplejpeg's extension (it has no API for it):
    the library's own copyright string, as the wheels on PyPI bundle the library."""
    import simplejpeg._jpeg as ext

    found = re.search(rb"libjpeg-turbo version ([0-9][0-9.]*)", Path(ext.__file__).read_bytes())
    return found.group(1).decode() if found else "unknown (system library)"


def decode_rgb(
    name: str, data: bytes, *, width: int, height: int, reduce: int
) -> np.ndarray | None:
    """8-bit RGB pixels (height, width, 3) of a YCbCr or gray JPEG, decoded at 1/``reduce``
    of its stored ``width`` x ``height`` (libjpeg-turbo's DCT scaling: ceil(w / reduce) x
    ceil(h / reduce)).

    None whenever the codec cannot vouch for the result: any complaint of libjpeg-turbo, a
    header that disagrees with the scan's size, a colour space it should not convert, or a
    scale other than the one asked. The caller then decodes with Pillow, whose verdict
    counts. Only ``simplejpeg`` decodes here; Pillow's decode is :mod:`tio_data.core.images`'.

    simplejpeg decodes with ``strict=True``: any warning of libjpeg-turbo (corrupt entropy
    data, extraneous bytes, premature end) is a complaint. Pillow ignores those warnings
    (it refuses truncated files and fatal errors only), so simplejpeg complains about many
    files Pillow accepts and never accepts one Pillow refuses: the set of images a build
    refuses does not depend on the codec."""
    if name != "simplejpeg":
        raise ValueError(f"decode_rgb is simplejpeg's fast path, not {name!r}'s")
    import simplejpeg

    try:
        h, w, colourspace, _ = simplejpeg.decode_jpeg_header(data)
        if (w, h) != (width, height) or colourspace not in ("YCbCr", "Gray"):
            return None
        want = (-(-h // reduce), -(-w // reduce))
        pixels = simplejpeg.decode_jpeg(
            data, colorspace="RGB", min_height=want[0], min_width=want[1], strict=True
        )
    except ValueError:  # simplejpeg's only error for bad data, warnings included (strict)
        return None
    return pixels if pixels.shape[:2] == want else None


def encode(name: str, rgb: Image.Image, quality: int) -> bytes:
    """A baseline 4:2:0 JPEG of the 8-bit RGB image ``rgb`` at ``quality``, nothing but
    pixels (no EXIF, so no orientation flag; no ICC profile). The accurate integer DCT and
    the standard Huffman tables: Pillow's defaults, asked of simplejpeg explicitly (its own
    defaults are 4:4:4 and the fast DCT)."""
    if rgb.mode != "RGB":
        raise ValueError(f"encode expects an RGB image, got {rgb.mode}")
    if name == "pillow":
        rgb.info.clear()  # nothing from the source's metadata may ride along
        out = io.BytesIO()
        rgb.save(out, format="JPEG", quality=quality)
        return out.getvalue()
    if name == "simplejpeg":
        import simplejpeg

        return simplejpeg.encode_jpeg(
            np.asarray(rgb),
            quality=quality,
            colorspace="RGB",
            colorsubsampling="420",
            fastdct=False,
        )
    raise ValueError(f"unknown JPEG codec {name!r}")
