"""Images: read safely, identified by their bytes, verified once, stored as JPEG.

The format comes from the bytes, never the extension (real COCO ``.jpg`` files hold PNG
data), and Pillow may use only that decoder; decompression bombs are refused from the
header; one full decode verifies an image before it reaches a shard, not in the middle
of training. :func:`prepare_shard_image` stores the source JPEG byte for byte when that
is what a viewer sees, else an 8-bit RGB JPEG (README, "Images").
"""

from __future__ import annotations

import errno
import hashlib
import io
import os
import re
import stat
import struct
import threading
import warnings
import zlib
from collections import Counter, OrderedDict
from collections.abc import Callable, Hashable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Generic, Literal, Protocol, TypeVar

import numpy as np
from PIL import Image, UnidentifiedImageError

from tio_data.core.boxes import orient_box, oriented_size
from tio_data.core.perceptual_hash import DECODE_SIDE, PerceptualHashes, perceptual_hashes
from tio_data.io import jpeg_codec
from tio_data.io.files import tmp_path
from tio_data.io.safe_io import FileTooLargeError, NotRegularFileError, racy, read_regular

T = TypeVar("T")

JPEG_QUALITY = 95  # for sources that must be re-encoded
EXIF_ORIENTATION = 0x0112  # TIFF/EXIF tag number

_MAGIC = (
    (b"\xff\xd8\xff", "JPEG"),
    (b"\x89PNG\r\n\x1a\n", "PNG"),
    (b"GIF87a", "GIF"),
    (b"GIF89a", "GIF"),
    (b"BM", "BMP"),
)

# Formats we recognise but do not store: a clearer reject than "not an image".
_UNSUPPORTED_MAGIC = (
    (b"II*\x00", "TIFF"),
    (b"MM\x00*", "TIFF"),
    (b"II+\x00", "BigTIFF"),
    (b"MM\x00+", "BigTIFF"),
    (b"\x00\x00\x00\x0cjP  \r\n\x87\n", "JPEG 2000"),
    (b"\xff\x4f\xff\x51", "JPEG 2000"),  # raw codestream
    (b"\x00\x00\x00\x0cJXL \r\n\x87\n", "JPEG XL"),
    (b"\xff\x0a", "JPEG XL"),  # raw codestream
    (b"8BPS", "PSD"),
    (b"qoif", "QOI"),
    (b"DDS ", "DDS"),
    (b"v/1\x01", "OpenEXR"),
)
_HEIF_BRANDS = {
    b"avif": "AVIF",
    b"avis": "AVIF",
    b"heic": "HEIF",
    b"heix": "HEIF",
    b"hevc": "HEIF",
    b"hevx": "HEIF",
    b"heim": "HEIF",
    b"heis": "HEIF",
    b"mif1": "HEIF",
    b"msf1": "HEIF",
}

_SNIFF_BYTES = 16  # enough for every magic above

# What Pillow raises for bad data while opening or decoding (it has no common base
# class). Deliberately not ``Exception``: a bug of ours must not become a reject.
_DECODE_ERRORS: tuple[type[BaseException], ...] = (
    OSError,  # includes UnidentifiedImageError, "image file is truncated"
    SyntaxError,  # "broken PNG file", bad JPEG markers
    ValueError,
    TypeError,
    IndexError,  # Pillow itself treats IndexError/TypeError as bad data in open()
    EOFError,
    struct.error,
    zlib.error,
)
_BOMB_ERRORS = (Image.DecompressionBombError, Image.DecompressionBombWarning)

# Pillow modes we can turn into 8-bit RGB with a defined meaning.
_SIXTEEN_BIT_MODES = frozenset({"I;16", "I;16L", "I;16B", "I;16N", "I"})
_ALPHA_MODES = frozenset({"RGBA", "RGBa", "LA", "La", "PA"})
_CONVERTIBLE_MODES = (
    frozenset({"1", "L", "P", "RGB", "RGBX", "CMYK", "YCbCr"}) | _ALPHA_MODES | _SIXTEEN_BIT_MODES
)
_PASSTHROUGH_MODES = frozenset({"RGB", "L"})  # a JPEG in these modes is stored as is

# EXIF orientation -> the transpose that brings the stored pixels into the viewed frame.
_TRANSPOSE = {
    2: Image.Transpose.FLIP_LEFT_RIGHT,
    3: Image.Transpose.ROTATE_180,
    4: Image.Transpose.FLIP_TOP_BOTTOM,
    5: Image.Transpose.TRANSPOSE,
    6: Image.Transpose.ROTATE_270,
    7: Image.Transpose.TRANSVERSE,
    8: Image.Transpose.ROTATE_90,
}


class ImageError(ValueError):
    """An image that cannot be used; ``code`` is a stable reject reason:

    ``image_missing``            the file does not exist
    ``image_not_a_file``         a directory, FIFO, device or socket
    ``image_too_large``          more bytes than ``max_bytes`` or more pixels than ``max_pixels``
    ``image_unreadable``         permission / I/O error, or bytes that are not an image at all
    ``image_format_unsupported`` a known image format we do not store (TIFF, HEIF, ...), or a
                                 pixel mode without a defined range (float ``F``)
    ``image_corrupt``            a supported format whose header or pixel data does not decode
    ``image_size_mismatch``      the decode finds another frame (size, mode, orientation) than
                                 the header-only scan said (the record's boxes are in that one)

    No message ever contains bytes of the file (a record may point at a secret, and the
    message ends up in ``rejects.jsonl``): Pillow's messages go through :func:`_describe`.
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code

    def __reduce__(self) -> tuple[type[ImageError], tuple[str, str]]:
        # The default pickles ``args`` (the message only) and fails on unpickling.
        return (type(self), (self.code, str(self)))


@dataclass(frozen=True)
class ImageHeader:
    """What the header says, before any pixel is decoded."""

    format: str  # from the bytes: "JPEG", "PNG", "GIF", "BMP", "WEBP"
    width: int  # pixels, as stored (before EXIF orientation)
    height: int  # pixels, as stored
    mode: str  # Pillow mode after open: "RGB", "L", "CMYK", "I;16", "P", "LA", ...


@dataclass(frozen=True)
class ImageInfo:
    """A fully decoded, verified image.

    ``width``/``height`` are the stored pixels (what plain PIL reports, before EXIF
    orientation). ``orientation`` is the EXIF orientation 1..8 as Pillow reads it (EXIF,
    or XMP when EXIF has none); absent or invalid values (0, 9, non-integers) count as 1,
    which is also what ``ImageOps.exif_transpose`` does with them.
    """

    format: str
    width: int  # pixels
    height: int  # pixels
    orientation: int  # EXIF orientation, 1..8
    mode: str
    sha256: str  # hex, of the source bytes

    @property
    def oriented_size(self) -> tuple[int, int]:
        """(width, height) in pixels as a viewer shows it: swapped for orientations 5..8."""
        return oriented_size(self.width, self.height, self.orientation)


@dataclass(frozen=True)
class ShardImage:
    """The JPEG a shard stores for one source image.

    ``source_width``/``source_height`` are the source's size in the viewed frame (EXIF
    orientation applied) before any resize: the frame a record's pixel boxes are in. Left
    out (None), they are the stored size, i.e. an image that was not resized.
    """

    jpeg: bytes
    sha256: str  # hex, of ``jpeg``
    source_sha256: str  # hex, of the source bytes
    source_format: str
    width: int  # pixels of the stored JPEG (EXIF orientation applied)
    height: int  # pixels of the stored JPEG
    converted: bool  # True when re-encoded, False when the source bytes are stored
    orientation: int  # the source's EXIF orientation, 1..8
    source_width: int | None = None  # pixels, viewed frame, before any resize
    source_height: int | None = None  # pixels
    phash: int | None = None  # 64-bit perceptual hash (viewed frame) when asked for
    crop_hashes: tuple[int, ...] = ()  # of its crops (an evaluation image), when asked for

    def __post_init__(self) -> None:
        if self.source_width is None:
            object.__setattr__(self, "source_width", self.width)
        if self.source_height is None:
            object.__setattr__(self, "source_height", self.height)


# --- reading ------------------------------------------------------------------------------


def read_image(path: Path, *, max_bytes: int) -> bytes:
    """The bytes of an image file of at most ``max_bytes`` bytes, as :class:`ImageError`
    on failure. Messages carry no path (the caller knows how to show it) and no content."""
    try:
        return read_regular(path, max_bytes=max_bytes)
    except FileNotFoundError:
        raise ImageError("image_missing", "image file not found") from None
    except NotADirectoryError:
        raise ImageError("image_missing", "image file not found (a parent is a file)") from None
    except NotRegularFileError as exc:
        raise ImageError("image_not_a_file", f"not a regular file ({exc.what})") from None
    except FileTooLargeError as exc:
        raise ImageError(
            "image_too_large",
            f"image file is larger than the limit ({exc.size} > {exc.limit} bytes)",
        ) from None
    except OSError as exc:
        if exc.errno == errno.ENXIO:  # open() of a socket (fstat never gets to see it)
            raise ImageError("image_not_a_file", "not a regular file (a socket)") from None
        reason = exc.strerror or type(exc).__name__
        raise ImageError("image_unreadable", f"cannot read the image file: {reason}") from None


# --- format -------------------------------------------------------------------------------


def sniff_format(head: bytes) -> str | None:
    """The supported image format from the first bytes, or None."""
    for magic, name in _MAGIC:
        if head.startswith(magic):
            return name
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "WEBP"
    return None


def _sniff_unsupported(head: bytes) -> str | None:
    """A known image format we do not store, from the first bytes, or None."""
    for magic, name in _UNSUPPORTED_MAGIC:
        if head.startswith(magic):
            return name
    if head[4:8] == b"ftyp":  # ISO base media file: HEIF/AVIF by major brand
        return _HEIF_BRANDS.get(head[8:12])
    if head[:4] in (b"\x00\x00\x01\x00", b"\x00\x00\x02\x00") and head[4:6] != b"\x00\x00":
        return "ICO" if head[2] == 1 else "CUR"
    return None


def _format_of(data: bytes) -> str:
    fmt = sniff_format(data[:_SNIFF_BYTES])
    if fmt is not None:
        return fmt
    other = _sniff_unsupported(data[:_SNIFF_BYTES])
    if other is not None:
        raise ImageError("image_format_unsupported", f"{other} images are not supported")
    raise ImageError("image_unreadable", "not an image (unknown format)")


# --- Pillow, bounded ----------------------------------------------------------------------


class _PillowPixelLimit:
    """Raises ``Image.MAX_IMAGE_PIXELS`` to the caller's limit while we decode.

    Pillow warns above ``MAX_IMAGE_PIXELS`` (~89 M pixels) and refuses above twice that,
    which would reject images a recipe explicitly allows. We check the header ourselves,
    so inside the scope Pillow's limit is ``max(its own, ours)``: whatever Pillow still
    reports is above our limit too. Scopes nest and overlap across threads; the original
    value is restored when the last one ends.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._active: Counter[int] = Counter()
        self._saved: int | None = None

    @contextmanager
    def at_least(self, pixels: int) -> Iterator[None]:
        with self._lock:
            if not self._active:
                self._saved = Image.MAX_IMAGE_PIXELS
            self._active[pixels] += 1
            self._apply()
        try:
            yield
        finally:
            with self._lock:
                self._active[pixels] -= 1
                if not self._active[pixels]:
                    del self._active[pixels]
                if self._active:
                    self._apply()
                else:
                    Image.MAX_IMAGE_PIXELS = self._saved

    def _apply(self) -> None:
        if self._saved is not None:  # None: Pillow's check is off, leave it off
            Image.MAX_IMAGE_PIXELS = max(self._saved, *self._active)


_PIXEL_LIMIT = _PillowPixelLimit()

_BYTES_LITERAL = re.compile(r"""b'(?:[^'\\]|\\.)*'|b"(?:[^"\\]|\\.)*\"""")
_STR_LITERAL = re.compile(r"""'(?:[^'\\]|\\.)*'|"(?:[^"\\]|\\.)*\"""")
_OBJECT_REPR = re.compile(r"<[^<>]* at 0x[0-9a-fA-F]+>")
_MAX_DETAIL = 160  # characters of a Pillow message kept in a reject


def _describe(exc: BaseException) -> str:
    """Pillow's message without what it quotes from the file (byte/string literals) or
    object addresses (not deterministic), printable and short."""
    text = str(exc) or type(exc).__name__
    text = _BYTES_LITERAL.sub("<bytes>", text)
    text = _STR_LITERAL.sub("<text>", text)
    text = _OBJECT_REPR.sub("the data", text)
    text = "".join(ch if " " <= ch <= "~" else "?" for ch in text)
    return text[:_MAX_DETAIL]


@contextmanager
def _pillow_errors(fmt: str, max_pixels: int) -> Iterator[None]:
    """Run Pillow with its bomb check at our limit, failures mapped to :class:`ImageError`.

    ``catch_warnings`` is process-wide, not per thread; should another thread's scope
    drop our filter, Pillow's warning is only printed, and since Pillow's limit is at
    least ours here, our header check refuses the image anyway.
    """
    try:
        with _PIXEL_LIMIT.at_least(max_pixels), warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            yield
    except ImageError:
        raise
    except _BOMB_ERRORS:
        raise ImageError(
            "image_too_large",
            f"image has more than {max_pixels} pixels (refused before decoding)",
        ) from None
    except UnidentifiedImageError:
        raise ImageError("image_corrupt", f"the {fmt} header does not parse") from None
    except _DECODE_ERRORS as exc:
        raise ImageError(
            "image_corrupt", f"{fmt} image does not decode: {_describe(exc)}"
        ) from None


def _check_header(im: Image.Image, fmt: str, max_pixels: int) -> ImageHeader:
    """Size and mode from the header: refuse bombs and pixel modes we cannot convert."""
    width, height = im.size
    if width <= 0 or height <= 0:
        raise ImageError("image_corrupt", f"image has no pixels ({width}x{height})")
    _check_pixels(width, height, max_pixels)
    if im.mode not in _CONVERTIBLE_MODES:
        raise ImageError(
            "image_format_unsupported",
            f"{fmt} pixel mode {im.mode} is not supported (no defined 8-bit range)",
        )
    return ImageHeader(fmt, width, height, im.mode)


def _check_pixels(width: int, height: int, max_pixels: int) -> None:
    if width * height > max_pixels:
        raise ImageError(
            "image_too_large",
            f"image is {width}x{height} pixels, more than the limit of {max_pixels} "
            "(refused from the header, not decoded)",
        )


def _open(data: bytes, fmt: str) -> Image.Image:
    """Pillow's header parse with only the sniffed decoder allowed."""
    return Image.open(io.BytesIO(data), formats=[fmt])


def probe(data: bytes, *, max_pixels: int) -> ImageHeader:
    """Format, size and mode from the header only (cheap: no pixel is decoded).

    Raises :class:`ImageError` as :func:`verify_image` does, except that pixel data is
    not checked, so a truncated image passes.
    """
    fmt = _format_of(data)
    with _pillow_errors(fmt, max_pixels), _open(data, fmt) as im:
        return _check_header(im, fmt, max_pixels)


def _orientation(im: Image.Image) -> int:
    """EXIF orientation as Pillow reads it (EXIF, else XMP), 1 when absent or invalid."""
    return _valid_orientation(im.getexif().get(EXIF_ORIENTATION, 1))


def _valid_orientation(value: object) -> int:
    if isinstance(value, int) and 1 <= value <= 8:
        return value
    return 1


def _header_orientation(im: Image.Image, data: bytes) -> int:
    """The orientation :func:`_orientation` gives after a full decode, from the header alone.

    Pillow reads a PNG's chunks that follow the pixel data (eXIf, text, XMP) only while it
    decodes the pixels, and ``PngImageFile.getexif`` decodes them to get there. Instead,
    those chunks are moved before the pixel data (:func:`_png_metadata_first`) and Pillow's
    own rule is applied to what it then reads at open (``Image.Image.getexif``, the base
    method, which only looks at ``im.info``): the same answer, no pixel decompressed.
    """
    if im.format != "PNG":
        return _orientation(im)
    rebuilt = _png_metadata_first(data, animated=bool(getattr(im, "is_animated", False)))
    if rebuilt is None:
        return _valid_orientation(Image.Image.getexif(im).get(EXIF_ORIENTATION, 1))
    with _open(rebuilt, "PNG") as meta:
        return _valid_orientation(Image.Image.getexif(meta).get(EXIF_ORIENTATION, 1))


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_chunks(data: bytes) -> Iterator[tuple[bytes, int, int]]:
    """(type, start, end) of each chunk of a PNG up to IEND, from the length fields alone
    (the data is skipped, not read); stops at a chunk that runs past the end of the bytes
    (the decode reports the truncation)."""
    pos = len(_PNG_SIGNATURE)
    while pos + 12 <= len(data):
        length, kind = struct.unpack_from(">I4s", data, pos)
        end = pos + 12 + length  # length 4, type 4, data, CRC 4
        if end > len(data):
            return
        yield kind, pos, end
        if kind == b"IEND":
            return
        pos = end


def _png_metadata_first(data: bytes, *, animated: bool) -> bytes | None:
    """The PNG with the chunks that follow its pixel data moved before it, or None when
    there are none.

    Moved are the chunks Pillow's decode reads after the pixels (``load_end``): everything
    after the first IDAT but further IDATs, up to IEND, or for an animated PNG up to the next
    frame's fcTL. Their CRCs are computed afresh: Pillow checks CRCs at open but not after
    the pixels, so a bad one must not refuse here what the decode accepts.
    """
    first_idat = None
    moved: list[bytes] = []
    for kind, start, end in _png_chunks(data):
        if kind == b"IDAT":
            if first_idat is None:
                first_idat = start
            continue
        if first_idat is None:
            continue
        if kind == b"IEND" or (kind == b"fcTL" and animated):
            break
        body = data[start + 8 : end - 4]
        moved.append(data[start : start + 8] + body + struct.pack(">I", zlib.crc32(kind + body)))
    if first_idat is None or not moved:
        return None
    return data[:first_idat] + b"".join(moved) + data[first_idat:]


@contextmanager
def _decoded(
    data: bytes, max_pixels: int, *, reduce: int = 1, sha256: str | None = None
) -> Iterator[tuple[Image.Image, ImageInfo]]:
    """The decoded image and its info; errors while decoding are ImageErrors, errors in the
    caller's block are not (they would be our bugs, not bad data).

    ``reduce`` > 1 decodes a JPEG at that fraction of its size (Pillow's ``draft``:
    libjpeg-turbo's DCT scaling, 2, 4 or 8; every coefficient is still entropy-decoded, so
    the same damage fails); the yielded image is then ceil(w / reduce) x ceil(h / reduce)
    (or, should Pillow decline to scale, the stored size) while ``info`` keeps the stored
    size. Other formats ignore it. ``sha256``: the caller's
    hash of these very bytes, not computed again.
    """
    fmt = _format_of(data)
    with _pillow_errors(fmt, max_pixels):
        im = _open(data, fmt)
        try:
            header = _check_header(im, fmt, max_pixels)
            if reduce > 1 and fmt == "JPEG":
                _draft(im, reduce)
            im.load()  # every pixel: truncated/corrupt data fails here
            orientation = _orientation(im)  # after load: PNG may put eXIf after the pixels
        except BaseException:
            im.close()
            raise
    info = ImageInfo(
        format=header.format,
        width=header.width,
        height=header.height,
        orientation=orientation,
        mode=header.mode,
        sha256=sha256 or hashlib.sha256(data).hexdigest(),
    )
    with im:
        yield im, info


def _draft(im: Image.Image, reduce: int) -> None:
    """Ask Pillow for the JPEG at 1/``reduce`` of its size, in its own mode.

    Pillow picks the largest of 8, 4, 2, 1 that is at most ``min(w // rw, h // rh)`` for a
    requested ``rw x rh``; asking ``w // reduce x h // reduce`` makes that exactly
    ``reduce`` (for ``reduce`` <= min(w, h), which :func:`dct_reduction` ensures)."""
    width, height = im.size
    if im.draft(im.mode, (width // reduce, height // reduce)) is None:
        return  # Pillow declines (not one tile: a damaged header); the load decides, unscaled
    expected = (-(-width // reduce), -(-height // reduce))
    if im.size != expected:  # our arithmetic, or a Pillow that scales differently
        raise RuntimeError(f"draft gave {im.size}, expected {expected} for 1/{reduce}")


def verify_image(data: bytes, *, max_pixels: int) -> ImageInfo:
    """Decode every pixel of ``data`` once; :class:`ImageError` if it is not usable."""
    with _decoded(data, max_pixels) as (_, info):
        return info


def inspect_image(data: bytes, *, max_pixels: int) -> ImageInfo:
    """What :func:`verify_image` gives, from the header alone (no pixel decoded): for the
    header-only scan and ``tio-data plan``, which must be fast; a corrupt or truncated image
    passes here. The EXIF orientation is the one the full decode finds, also for a PNG whose
    eXIf chunk follows its pixel data (:func:`_header_orientation`)."""
    fmt = _format_of(data)
    with _pillow_errors(fmt, max_pixels), _open(data, fmt) as im:
        header = _check_header(im, fmt, max_pixels)
        orientation = _header_orientation(im, data)
    return ImageInfo(
        format=header.format,
        width=header.width,
        height=header.height,
        orientation=orientation,
        mode=header.mode,
        sha256=hashlib.sha256(data).hexdigest(),
    )


# --- the scan's cache ---------------------------------------------------------------------


class ErrorCachingLRU(Generic[T]):
    """A bounded LRU of results *or* :class:`ImageError` s: many records share one image,
    a bad image is reported for each of them without being read again, and memory does
    not grow with the input."""

    def __init__(self, max_entries: int) -> None:
        self._cache: OrderedDict[Hashable, T | ImageError] = OrderedDict()
        self._max = max_entries

    def get(self, key: Hashable, compute: Callable[[], T]) -> T:
        hit = self._cache.get(key)
        if hit is None:
            try:
                hit = compute()
            except ImageError as err:
                hit = err
            self._cache[key] = hit
            if len(self._cache) > self._max:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        if isinstance(hit, ImageError):
            raise hit
        return hit

    def clear(self) -> None:
        self._cache.clear()


# The scan's probes of one process across its tasks, by the file's identity (device,
# inode, size, mtime, ctime: a hard link is the same file) and the probe's limits: the
# sources share images (a COCO photo is shown by GuessWhat?!, the three RefCOCOs, VisDial
# and LLaVA), and a scan task's own LRU forgets them between tasks. A file changed on disk
# has another key. ~600 bytes an entry: 64K entries are ~40 MB; the driver empties it
# between stages (forget_probed_files, from release_memory).
PROBED_FILES_MAX = 1 << 16
_PROBED_FILES: ErrorCachingLRU[ImageInfo] = ErrorCachingLRU(PROBED_FILES_MAX)


def forget_probed_files() -> None:
    """Empty this process's probes (:data:`_PROBED_FILES`): the scan is over."""
    _PROBED_FILES.clear()


class ImageProber:
    """:func:`read_image` + :func:`verify_image` per path, results and errors cached
    (``decode=False``: :func:`inspect_image`, the header alone, for ``tio-data plan``).

    Holds no open file or image between calls, so it pickles (to worker processes).
    """

    def __init__(
        self, max_bytes: int, max_pixels: int, max_entries: int = 4096, *, decode: bool = True
    ) -> None:
        self.max_bytes = max_bytes
        self.max_pixels = max_pixels
        self.decode = decode
        self._lru: ErrorCachingLRU[ImageInfo] = ErrorCachingLRU(max_entries)

    def __call__(self, path: Path) -> ImageInfo:
        return self._lru.get(os.fspath(path), lambda: self._probe_file(path))

    def _probe_file(self, path: Path) -> ImageInfo:
        """The process's result for this very file (:data:`_PROBED_FILES`), or a new one."""
        try:
            st = os.stat(path)
        except OSError:
            return self._verify(path)  # missing, or a parent not a folder: read_image says so
        if not stat.S_ISREG(st.st_mode) or racy(st):
            return self._verify(path)
        key = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
        key += (self.max_bytes, self.max_pixels, self.decode)
        return _PROBED_FILES.get(key, lambda: self._verify(path))

    def _verify(self, path: Path) -> ImageInfo:
        data = read_image(path, max_bytes=self.max_bytes)
        check = verify_image if self.decode else inspect_image
        return check(data, max_pixels=self.max_pixels)


# --- conversion for the shards ------------------------------------------------------------


def _is_passthrough(info: ImageInfo) -> bool:
    """A JPEG any decoder shows as stored: 8-bit RGB/gray and no rotation to apply."""
    return info.format == "JPEG" and info.mode in _PASSTHROUGH_MODES and info.orientation == 1


def to_shard_jpeg(data: bytes, *, max_pixels: int, verified: ImageInfo | None = None) -> ShardImage:
    """The JPEG a shard stores for ``data``.

    A passthrough JPEG (RGB or gray, orientation 1) is stored byte for byte; when
    ``verified`` is the scan's :class:`ImageInfo` for these very bytes (same sha256), it is
    not even decoded again. Anything else is fully decoded, turned into the frame a viewer
    sees (EXIF orientation applied), converted to 8-bit RGB (alpha over white) and encoded
    at ``JPEG_QUALITY`` without EXIF or ICC data, so every decoder sees the same pixels.
    """
    source_sha256 = hashlib.sha256(data).hexdigest()
    if (
        verified is not None
        and verified.sha256 == source_sha256
        and _is_passthrough(verified)
        and verified.width * verified.height <= max_pixels
    ):
        return _stored_as_is(data, verified)
    with _decoded(data, max_pixels) as (im, info):
        if _is_passthrough(info):
            return _stored_as_is(data, info)
        rgb = _to_rgb8(_oriented(im, info.orientation), data, info)
    jpeg = _encode_jpeg(rgb)
    return ShardImage(
        jpeg=jpeg,
        sha256=hashlib.sha256(jpeg).hexdigest(),
        source_sha256=source_sha256,
        source_format=info.format,
        width=rgb.width,
        height=rgb.height,
        converted=True,
        orientation=info.orientation,
        source_width=rgb.width,  # not resized: the viewed frame is the stored one
        source_height=rgb.height,
    )


def _stored_as_is(
    data: bytes, info: ImageInfo, hashes: PerceptualHashes | None = None
) -> ShardImage:
    """A passthrough JPEG's own bytes (orientation 1: its stored frame is the viewed one)."""
    return ShardImage(
        jpeg=data,
        sha256=info.sha256,
        source_sha256=info.sha256,
        source_format=info.format,
        width=info.width,
        height=info.height,
        converted=False,
        orientation=info.orientation,
        source_width=info.width,
        source_height=info.height,
        phash=None if hashes is None else hashes.image,
        crop_hashes=() if hashes is None else hashes.crops,
    )


def _oriented(im: Image.Image, orientation: int) -> Image.Image:
    """The pixels in the viewed frame (what ``ImageOps.exif_transpose`` gives)."""
    method = _TRANSPOSE.get(orientation)
    return im if method is None else im.transpose(method)


def _to_rgb8(im: Image.Image, data: bytes, info: ImageInfo) -> Image.Image:
    """8-bit RGB with a defined meaning for every supported mode.

    * 16-bit gray (``I;16*``, and ``I`` which older Pillow gives for 16-bit PNGs, clipped
      to 0..65535): 8-bit = round(v / 257). Pillow's ``convert("L")`` clips instead, which
      turns most 16-bit images white.
    * 16-bit RGB, RGBA and gray+alpha PNGs arrive already 8-bit: Pillow keeps the high
      byte (v >> 8), within one level of round(v / 257).
    * CMYK (Adobe inverted included: Pillow undoes that when decoding), palette, ``1``,
      YCbCr: Pillow's conversion to RGB.
    * Alpha (an alpha channel, or a ``transparency`` key colour/palette entry): composited
      over white.
    """
    if im.mode in _SIXTEEN_BIT_MODES:
        im = _sixteen_bit_to_l(im)
    transparency = im.info.get("transparency")
    if transparency is not None and _png_bit_depth(data, info) == 16 and im.mode == "RGB":
        im = _with_eight_bit_key(im, transparency)
    if im.mode in _ALPHA_MODES or "transparency" in im.info:
        return _over_white(im.convert("RGBA"))
    return im.convert("RGB")


def _sixteen_bit_to_l(im: Image.Image) -> Image.Image:
    """16-bit gray -> 8-bit gray by round(v / 257), with a 16-bit transparency key kept."""
    values = np.clip(np.asarray(im).astype(np.int64), 0, 65535)
    gray = ((values + 128) // 257).astype(np.uint8)  # round(v / 257): 257 is odd, no ties
    key = im.info.get("transparency")
    if isinstance(key, int):
        rgba = np.dstack([gray, gray, gray, np.where(values == key, 0, 255).astype(np.uint8)])
        return Image.fromarray(rgba, "RGBA")
    return Image.fromarray(gray, "L")


def _png_bit_depth(data: bytes, info: ImageInfo) -> int | None:
    """Bits per sample from a PNG's IHDR (signature 8 + length 4 + type 4 + w 4 + h 4)."""
    if info.format != "PNG" or len(data) < 25:
        return None
    return data[24]


def _with_eight_bit_key(im: Image.Image, transparency: object) -> Image.Image:
    """A 16-bit RGB PNG's key colour is 16-bit while Pillow's pixels are 8-bit (high byte):
    compare in 8 bits, or the wrong pixels (or none) become transparent."""
    im = im.copy()
    if isinstance(transparency, tuple) and len(transparency) == 3:
        im.info["transparency"] = tuple(int(v) >> 8 for v in transparency)
    else:
        del im.info["transparency"]
    return im


def _over_white(rgba: Image.Image) -> Image.Image:
    background = Image.new("RGB", rgba.size, (255, 255, 255))
    background.paste(rgba, mask=rgba.getchannel("A"))
    return background


def _encode_jpeg(rgb: Image.Image) -> bytes:
    """Deterministic JPEG: fixed quality, no EXIF (so no orientation flag), no ICC."""
    return jpeg_codec.encode("pillow", rgb, JPEG_QUALITY)


# --- the image stage: one transform per recipe --------------------------------------------

RESIZE_FILTER = Image.Resampling.BICUBIC
"""The resize filter of ``reencode``: Pillow's bicubic (antialiased: its support widens with
the reduction, so nothing aliases). It is the filter TiO's training code resizes with (OFA's
``utils/transforms.py``), so a stored image is what TiO's own loader makes of the source."""

_DCT_REDUCTIONS = (8, 4, 2, 1)
"""The DCT scalings used, 1/8 to 1/1. libjpeg-turbo also scales by 3/8, 5/8, 3/4 and 7/8,
but those have no SIMD code: ``benchmarks/bench_codecs.py`` measures them slower than the
power-of-two scale above them plus the resize."""


class ImagesSettings(Protocol):
    """The recipe's ``images`` settings as :meth:`ImageTransform.from_spec` reads them
    (``config.recipe.ImagesSpec``, a layer above this module)."""

    @property
    def mode(self) -> Literal["passthrough", "reencode"]: ...
    @property
    def max_side(self) -> int | None: ...
    @property
    def quality(self) -> int: ...
    @property
    def verify(self) -> Literal["full", "draft", "header"]: ...
    @property
    def codec(self) -> str: ...


@dataclass(frozen=True)
class ImageTransform:
    """What the recipe asks of every stored image (``recipe.ImagesSpec``, resolved).

    ``codec`` is the resolved backend of :mod:`tio_data.io.jpeg_codec`. ``passthrough``
    converts the images it must (rotated, PNG, CMYK, ...) with Pillow at
    :data:`JPEG_QUALITY`, as the build always did (its bytes are pinned), so its codec is
    ``pillow`` whatever the recipe says; ``quality`` and ``max_side`` are ``reencode``'s.
    """

    mode: Literal["passthrough", "reencode"]
    max_side: int | None  # pixels, the longest side of a stored image; None: not resized
    quality: int  # JPEG quality 1..100 of reencode
    verify: Literal["full", "draft", "header"]
    codec: str

    def __post_init__(self) -> None:
        if self.mode not in ("passthrough", "reencode"):
            raise ValueError(f"mode must be passthrough or reencode, got {self.mode!r}")
        if self.verify not in ("full", "draft", "header"):
            raise ValueError(f"verify must be full, draft or header, got {self.verify!r}")
        if self.codec not in jpeg_codec.CODECS:
            raise ValueError(f"codec must be one of {sorted(jpeg_codec.CODECS)}: {self.codec!r}")
        if not 1 <= self.quality <= 100:
            raise ValueError(f"quality must be 1..100, got {self.quality}")
        if self.max_side is not None and (self.max_side < 1 or self.mode != "reencode"):
            raise ValueError("max_side must be a positive number of pixels, with reencode")
        if self.mode == "passthrough" and self.codec != "pillow":
            raise ValueError("passthrough converts with Pillow (its output is pinned)")

    @classmethod
    def from_spec(cls, spec: ImagesSettings) -> ImageTransform:
        """The recipe's images settings, ``codec: auto`` resolved to the measured-fastest
        installed backend (:func:`tio_data.io.jpeg_codec.resolve`)."""
        codec = "pillow" if spec.mode == "passthrough" else jpeg_codec.resolve(spec.codec)
        return cls(
            mode=spec.mode,
            max_side=spec.max_side,
            quality=spec.quality,
            verify=spec.verify,
            codec=codec,
        )

    def codec_version(self) -> str:
        """The codec and library versions that decide the stored bytes, for the manifest."""
        return jpeg_codec.version(self.codec)


def fitted_size(width: int, height: int, max_side: int | None) -> tuple[int, int]:
    """(width, height) in pixels scaled so that the longer side is ``max_side``; never
    enlarged (``max_side`` None or not smaller: unchanged). The other side is
    ``short * max_side / long`` rounded half up, in exact integer arithmetic, at least 1."""
    long = max(width, height)
    if max_side is None or long <= max_side:
        return width, height

    def scaled(side: int) -> int:
        return max(1, (2 * side * max_side + long) // (2 * long))

    return scaled(width), scaled(height)


def dct_reduction(width: int, height: int, target_width: int, target_height: int) -> int:
    """The largest ``r`` of 8, 4, 2, 1 whose DCT-scaled decode of a ``width`` x ``height``
    JPEG, ceil(w / r) x ceil(h / r), is still at least the target (pixels, the same frame):
    never below it, so the resize after it only reduces. ``r`` is at most min(w, h), as
    Pillow's ``draft`` needs."""
    for r in _DCT_REDUCTIONS:
        if (
            r <= min(width, height)
            and -(-width // r) >= target_width
            and -(-height // r) >= target_height
        ):
            return r
    return 1


def prepare_shard_image(
    data: bytes,
    *,
    scanned: ImageInfo,
    transform: ImageTransform,
    max_pixels: int,
    perceptual: bool = False,
    crops: bool = False,
) -> ShardImage:
    """The JPEG a shard stores for ``data`` under ``transform``, with one decode at most.

    ``scanned`` is the scan's header-only :class:`ImageInfo` of these very bytes (the
    caller has checked their sha256 against it; it is not hashed again).

    * A JPEG a viewer shows as stored (8-bit RGB or gray, EXIF orientation 1) that needs no
      resize (``passthrough``, or ``reencode`` within ``max_side``) is stored byte for byte
      after the check ``verify`` asks: ``full`` decodes every pixel, ``draft`` decodes at
      1/8 scale (every coefficient is still entropy-decoded: the same verdicts, measured by
      ``benchmarks/verify_damage.py``), ``header`` decodes nothing. Re-encoding such an image
      would only add a generation of JPEG loss, at the cost of a decode and an encode.
    * Anything else is decoded once, and that decode is its verification whatever
      ``verify`` says: a JPEG at the smallest DCT scale still at least the target size
      (:func:`dct_reduction`). It is turned into the viewed frame (EXIF orientation),
      converted to 8-bit RGB by :func:`to_shard_jpeg`'s rules, resized so that the longer
      side is ``max_side`` (:func:`fitted_size`, :data:`RESIZE_FILTER`) and encoded without
      EXIF or ICC: in ``passthrough`` by Pillow at :data:`JPEG_QUALITY`, byte for byte what
      :func:`to_shard_jpeg` gives; in ``reencode`` at ``quality`` by ``transform.codec``,
      which decodes the JPEGs it can and leaves the rest, and any JPEG it complains about,
      to Pillow (:func:`tio_data.io.jpeg_codec.decode_rgb`).

    Raises :class:`ImageError` for bad data (the codes of :func:`verify_image`), and
    ``image_size_mismatch`` when the decode finds another frame (format, stored size, mode,
    orientation) than ``scanned`` says: a record's boxes are in ``scanned``'s frame.

    ``perceptual``: also the image's :func:`tio_data.core.perceptual_hash.phash`, from the
    pixels this decode gives (the stored image's when it is resized); only ``verify:
    header`` then decodes what it would not (reduced, for the hash alone). ``crops`` (an
    evaluation image): also its crops' hashes (``crop_hashes``), from the same pixels.
    """
    hashing = _Hashing(perceptual, crops)
    viewed = scanned.oriented_size
    target = fitted_size(*viewed, transform.max_side) if transform.mode == "reencode" else viewed
    if _is_passthrough(scanned) and target == viewed:
        return _verified_as_is(data, scanned, transform.verify, max_pixels, hashing)
    if transform.mode == "passthrough":
        return _transformed(data, scanned, max_pixels, target, JPEG_QUALITY, "pillow", hashing)
    if transform.codec != "pillow":
        fast = _codec_transformed(data, scanned, max_pixels, target, transform, hashing)
        if fast is not None:
            return fast
    return _transformed(
        data, scanned, max_pixels, target, transform.quality, transform.codec, hashing
    )


@dataclass(frozen=True)
class _Hashing:
    """Which perceptual hashes a decode also gives (:func:`prepare_shard_image`)."""

    perceptual: bool = False
    crops: bool = False

    def of(self, im: Image.Image) -> PerceptualHashes | None:
        return perceptual_hashes(im, crops=self.crops) if self.perceptual else None


def _verified_as_is(
    data: bytes, scanned: ImageInfo, verify: str, max_pixels: int, hashing: _Hashing
) -> ShardImage:
    if verify == "header" and not hashing.perceptual:
        _check_pixels(scanned.width, scanned.height, max_pixels)
        return _stored_as_is(data, scanned)
    reduce = 1 if verify == "full" else dct_reduction(scanned.width, scanned.height, 1, 1)
    if verify == "header":  # the hash alone asks for pixels: a reduced decode, no verdict
        reduce = _hash_reduction(scanned)
        _check_pixels(scanned.width, scanned.height, max_pixels)
        try:
            with _decoded(data, max_pixels, reduce=reduce, sha256=scanned.sha256) as (im, _):
                hashed = hashing.of(im)
        except ImageError:
            hashed = None  # header: a corrupt image is stored anyway, only without a hash
        return _stored_as_is(data, scanned, hashed)
    with _decoded(data, max_pixels, reduce=reduce, sha256=scanned.sha256) as (im, info):
        _check_scanned(info, scanned)
        hashed = hashing.of(im)
    return _stored_as_is(data, info, hashed)


def perceptual_hash_of(
    data: bytes, *, scanned: ImageInfo, max_pixels: int, crops: bool = False
) -> PerceptualHashes:
    """The :func:`~tio_data.core.perceptual_hash.phash` of an image that is not stored
    (an evaluation image no output split draws), and its crops' with ``crops``: one decode,
    reduced for a JPEG (DECODE_SIDE), in the viewed frame, converted as a stored image would
    be. :class:`ImageError` for bad data, as :func:`prepare_shard_image`."""
    reduce = _hash_reduction(scanned) if scanned.format == "JPEG" else 1
    with _decoded(data, max_pixels, reduce=reduce, sha256=scanned.sha256) as (im, info):
        _check_scanned(info, scanned)
        if im.mode in _PASSTHROUGH_MODES:
            view = _oriented(im, info.orientation)
        else:
            view = _to_rgb8(_oriented(im, info.orientation), data, info)
        return perceptual_hashes(view, crops=crops)


def _hash_reduction(scanned: ImageInfo) -> int:
    """The DCT scale of a decode for the hash alone: at least ``DECODE_SIDE`` pixels a side
    (or the image's own size)."""
    w, h = scanned.width, scanned.height
    return dct_reduction(w, h, min(w, DECODE_SIDE), min(h, DECODE_SIDE))


def _transformed(
    data: bytes,
    scanned: ImageInfo,
    max_pixels: int,
    target: tuple[int, int],
    quality: int,
    codec: str,
    hashing: _Hashing,
) -> ShardImage:
    """Pillow's decode (DCT-scaled for a JPEG), orientation, colour, resize, ``codec``'s
    encode."""
    reduce = _reduction(scanned, target) if scanned.format == "JPEG" else 1
    with _decoded(data, max_pixels, reduce=reduce, sha256=scanned.sha256) as (im, info):
        _check_scanned(info, scanned)
        if im.size == (info.width, info.height):
            reduce = 1  # not scaled (another format, or Pillow declined)
        rgb = _to_rgb8(_oriented(im, info.orientation), data, info)
    rgb = _resized(rgb, target, _covered(scanned, reduce))
    return _converted(jpeg_codec.encode(codec, rgb, quality), scanned, rgb, hashing.of(rgb))


def _codec_transformed(
    data: bytes,
    scanned: ImageInfo,
    max_pixels: int,
    target: tuple[int, int],
    transform: ImageTransform,
    hashing: _Hashing,
) -> ShardImage | None:
    """The codec's own decode of a YCbCr/gray JPEG, or None to leave the image to Pillow
    (another format or mode, or a JPEG the codec complains about)."""
    if scanned.format != "JPEG" or scanned.mode not in _PASSTHROUGH_MODES:
        return None
    _check_pixels(scanned.width, scanned.height, max_pixels)  # before anything is allocated
    reduce = _reduction(scanned, target)
    pixels = jpeg_codec.decode_rgb(
        transform.codec, data, width=scanned.width, height=scanned.height, reduce=reduce
    )
    if pixels is None:
        return None
    rgb = _oriented(Image.fromarray(pixels), scanned.orientation)
    rgb = _resized(rgb, target, _covered(scanned, reduce))
    hashed = hashing.of(rgb)
    jpeg = jpeg_codec.encode(transform.codec, rgb, transform.quality)
    return _converted(jpeg, scanned, rgb, hashed)


def _reduction(scanned: ImageInfo, target: tuple[int, int]) -> int:
    """:func:`dct_reduction` for a target in the viewed frame."""
    stored_target = oriented_size(*target, scanned.orientation)  # the swap is its own inverse
    return dct_reduction(scanned.width, scanned.height, *stored_target)


def _covered(scanned: ImageInfo, reduce: int) -> tuple[float, float, float, float]:
    """The box (pixel xyxy, viewed frame) of a 1/``reduce`` decode that the source covers.

    A DCT-scaled decode is ceil(w / r) x ceil(h / r) pixels, and its last column and row
    cover only a part of a pixel's worth of the source when r does not divide the size:
    the source is ``(0, 0, w / r, h / r)`` of it in the stored frame, moved where EXIF
    orientation puts it (a mirror puts the partial column first). Resizing that box
    (Pillow's ``resize(box=)``) maps source pixel coordinates onto the stored image exactly.
    """
    width, height = scanned.width, scanned.height
    decoded = (-(-width // reduce), -(-height // reduce))
    box = (0.0, 0.0, width / reduce, height / reduce)
    return orient_box(box, decoded[0], decoded[1], scanned.orientation)


def _resized(
    rgb: Image.Image, target: tuple[int, int], box: tuple[float, float, float, float]
) -> Image.Image:
    if rgb.size == target and box == (0, 0, *target):
        return rgb
    out = rgb.resize(target, RESIZE_FILTER, box=box)
    if out.size != target:  # our arithmetic
        raise RuntimeError(f"resize gave {out.size}, expected {target}")
    return out


def _converted(
    jpeg: bytes, scanned: ImageInfo, rgb: Image.Image, hashes: PerceptualHashes | None = None
) -> ShardImage:
    viewed = scanned.oriented_size
    return ShardImage(
        jpeg=jpeg,
        sha256=hashlib.sha256(jpeg).hexdigest(),
        source_sha256=scanned.sha256,
        source_format=scanned.format,
        width=rgb.width,
        height=rgb.height,
        converted=True,
        orientation=scanned.orientation,
        source_width=viewed[0],
        source_height=viewed[1],
        phash=None if hashes is None else hashes.image,
        crop_hashes=() if hashes is None else hashes.crops,
    )


def _check_scanned(info: ImageInfo, scanned: ImageInfo) -> None:
    """The decode must find the frame the scan's header gave: the record's boxes are in
    it. (For the same bytes it always does; a header-only scan that missed an orientation
    would be caught here.)"""
    found = (info.format, info.width, info.height, info.mode, info.orientation)
    said = (scanned.format, scanned.width, scanned.height, scanned.mode, scanned.orientation)
    if found != said:
        raise ImageError(
            "image_size_mismatch",
            "the decode found {} {}x{} {} with EXIF orientation {}, the scan's header said "
            "{} {}x{} {} with orientation {}".format(*found, *said),
        )


# --- embedded images ----------------------------------------------------------------------


def store_embedded(data: bytes, images_dir: Path) -> str:
    """Write embedded image bytes (from a parquet row) into the work dir, content-addressed.

    Returns the sha256. The write is atomic, so a killed scan leaves no partial file.
    """
    digest = hashlib.sha256(data).hexdigest()
    target = embedded_path(images_dir, digest)
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = tmp_path(target)
        tmp.write_bytes(data)
        os.replace(tmp, target)
    return digest


def embedded_path(images_dir: Path, digest: str) -> Path:
    return images_dir / digest[:2] / digest
