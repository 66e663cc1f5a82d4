"""Images: safe reading, format sniffing, bomb refusal, verification and shard conversion.

Reference conversions are computed here with numpy, independently of the code under test.
Bomb images are crafted headers (or all-zero PNGs compressed from tiny blocks): nothing
big is ever allocated, and decoding is forbidden while they are checked.
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
import socket
import struct
import threading
import time
import warnings
import zlib
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageFile, ImageOps, JpegImagePlugin, PngImagePlugin

from tio_data.core import images
from tio_data.core.images import (
    JPEG_QUALITY,
    ErrorCachingLRU,
    ImageError,
    ImageInfo,
    ImageProber,
    ShardImage,
    embedded_path,
    probe,
    read_image,
    sniff_format,
    store_embedded,
    to_shard_jpeg,
    verify_image,
)

MAX_PIXELS = 100_000_000  # the recipe's default limits.max_image_pixels
MAX_BYTES = 1 << 20

# --- helpers ------------------------------------------------------------------------------


def encode(im: Image.Image, fmt: str = "JPEG", **kw: object) -> bytes:
    out = io.BytesIO()
    im.save(out, format=fmt, **kw)
    return out.getvalue()


def decode(data: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB")).astype(np.float64)


def gradient_rgb(width: int = 64, height: int = 48) -> np.ndarray:
    """A smooth picture (JPEG-friendly) as uint8 (height, width, 3)."""
    x = np.linspace(0, 255, width)[None, :]
    y = np.linspace(0, 255, height)[:, None]
    r = np.broadcast_to(x, (height, width))
    g = np.broadcast_to(y, (height, width))
    b = np.full((height, width), 128.0)
    return np.dstack([r, g, b]).round().astype(np.uint8)


def png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def png_bytes(
    width: int,
    height: int,
    *,
    bit_depth: int,
    color_type: int,
    rows: Iterable[bytes],
    extra: bytes = b"",
) -> bytes:
    """A PNG written by hand (filter 0 on every row), for what Pillow cannot save."""
    comp = zlib.compressobj(6)
    idat = b"".join(comp.compress(row) for row in rows) + comp.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, color_type, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + png_chunk(b"IHDR", ihdr)
        + extra
        + png_chunk(b"IDAT", idat)
        + png_chunk(b"IEND", b"")
    )


def png16(values: np.ndarray, color_type: int, extra: bytes = b"") -> bytes:
    """A 16-bit PNG from uint16 values shaped (height, width, samples)."""
    height, width = values.shape[:2]
    big_endian = values.astype(">u2")
    rows = (b"\x00" + big_endian[y].tobytes() for y in range(height))
    return png_bytes(width, height, bit_depth=16, color_type=color_type, rows=rows, extra=extra)


def with_jpeg_size(jpeg: bytes, width: int, height: int) -> bytes:
    """``jpeg`` with its SOF0 header claiming ``width`` x ``height`` pixels."""
    pos = 2  # after SOI
    while pos < len(jpeg):
        assert jpeg[pos] == 0xFF, "not at a marker"
        marker = jpeg[pos + 1]
        length = struct.unpack(">H", jpeg[pos + 2 : pos + 4])[0]
        if marker == 0xC0:  # SOF0: length(2) precision(1) height(2) width(2)
            patched = bytearray(jpeg)
            patched[pos + 5 : pos + 9] = struct.pack(">HH", height, width)
            return bytes(patched)
        pos += 2 + length
    raise AssertionError("no SOF0 marker")


SMALL_JPEG = encode(Image.fromarray(gradient_rgb(16, 16)))


@pytest.fixture
def no_decoding(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any attempt to decode pixels fails the test (header parsing stays allowed)."""

    def forbidden(self: ImageFile.ImageFile) -> None:
        raise AssertionError("pixels were decoded")

    monkeypatch.setattr(ImageFile.ImageFile, "load", forbidden)
    assert JpegImagePlugin.JpegImageFile.load is forbidden
    assert PngImagePlugin.PngImageFile.load is forbidden


@pytest.fixture(scope="module")
def png_bomb() -> bytes:
    """30000 x 30000 1-bit PNG of zeros: ~110 kB of file, 900 M pixels."""
    side = 30_000
    block = (b"\x00" * (1 + side // 8)) * 1000  # 1000 rows: filter byte + 3750 bytes
    return png_bytes(side, side, bit_depth=1, color_type=0, rows=[block] * (side // 1000))


def code_of(fn: object, *args: object, **kw: object) -> str:
    with pytest.raises(ImageError) as err:
        fn(*args, **kw)  # type: ignore[operator]
    return err.value.code


# --- reading ------------------------------------------------------------------------------


def test_read_image_returns_the_bytes(tmp_path: Path) -> None:
    path = tmp_path / "a.jpg"
    path.write_bytes(SMALL_JPEG)
    assert read_image(path, max_bytes=MAX_BYTES) == SMALL_JPEG


def test_read_image_missing(tmp_path: Path) -> None:
    assert code_of(read_image, tmp_path / "nope.jpg", max_bytes=MAX_BYTES) == "image_missing"
    (tmp_path / "file").write_bytes(b"x")
    assert code_of(read_image, tmp_path / "file" / "a.jpg", max_bytes=10) == "image_missing"


def test_read_image_directory(tmp_path: Path) -> None:
    assert code_of(read_image, tmp_path, max_bytes=MAX_BYTES) == "image_not_a_file"


def test_read_image_fifo_does_not_block(tmp_path: Path) -> None:
    fifo = tmp_path / "pipe.jpg"
    os.mkfifo(fifo)
    outcome: list[BaseException | bytes] = []

    def attempt() -> None:
        try:
            outcome.append(read_image(fifo, max_bytes=MAX_BYTES))
        except BaseException as exc:  # reported to the test thread below
            outcome.append(exc)

    worker = threading.Thread(target=attempt, daemon=True)
    worker.start()
    worker.join(timeout=5)
    if worker.is_alive():  # unblock the reader so the thread ends, then fail
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        pytest.fail("read_image blocked on a FIFO")
    (result,) = outcome
    assert isinstance(result, ImageError)
    assert result.code == "image_not_a_file"
    assert "FIFO" in str(result)


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="no /dev/zero")
def test_read_image_device() -> None:
    assert code_of(read_image, Path("/dev/zero"), max_bytes=MAX_BYTES) == "image_not_a_file"


def test_read_image_socket(tmp_path: Path) -> None:
    path = tmp_path / "s.jpg"
    if len(os.fsencode(path)) > 100:
        pytest.skip("tmp path too long for a unix socket")
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.bind(os.fspath(path))
        assert code_of(read_image, path, max_bytes=MAX_BYTES) == "image_not_a_file"


def test_read_image_too_large(tmp_path: Path) -> None:
    path = tmp_path / "big.jpg"
    secret = b"TOPSECRET" * 100
    path.write_bytes(SMALL_JPEG + secret)
    with pytest.raises(ImageError) as err:
        read_image(path, max_bytes=len(SMALL_JPEG))
    assert err.value.code == "image_too_large"
    assert "TOPSECRET" not in str(err.value)


def test_read_image_os_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Permission and I/O errors (simulated: the tests may run as root)."""

    def denied(path: Path, *, max_bytes: int) -> bytes:
        raise PermissionError(13, "Permission denied", os.fspath(path))

    monkeypatch.setattr(images, "read_regular", denied)
    with pytest.raises(ImageError) as err:
        read_image(tmp_path / "a.jpg", max_bytes=MAX_BYTES)
    assert err.value.code == "image_unreadable"
    assert str(err.value) == "cannot read the image file: Permission denied"


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads everything")
def test_read_image_permission(tmp_path: Path) -> None:
    path = tmp_path / "locked.jpg"
    path.write_bytes(SMALL_JPEG)
    path.chmod(0)
    try:
        assert code_of(read_image, path, max_bytes=MAX_BYTES) == "image_unreadable"
    finally:
        path.chmod(0o600)


# --- format -------------------------------------------------------------------------------


def test_sniff_format() -> None:
    assert sniff_format(SMALL_JPEG[:16]) == "JPEG"
    assert sniff_format(encode(Image.new("RGB", (2, 2)), "PNG")[:16]) == "PNG"
    assert sniff_format(encode(Image.new("RGB", (2, 2)), "WEBP")[:16]) == "WEBP"
    assert sniff_format(b"II*\x00" + b"\x00" * 12) is None


def test_tiff_is_unsupported() -> None:
    tiff = encode(Image.fromarray(gradient_rgb(8, 8)), "TIFF")
    assert code_of(verify_image, tiff, max_pixels=MAX_PIXELS) == "image_format_unsupported"
    assert code_of(to_shard_jpeg, tiff, max_pixels=MAX_PIXELS) == "image_format_unsupported"


@pytest.mark.parametrize(
    "head",
    [
        b"MM\x00*\x00\x00\x00\x08",
        b"\x00\x00\x00\x0cjP  \r\n\x87\n",
        b"\x00\x00\x00\x18ftypheic\x00\x00\x00\x00",
        b"\x00\x00\x00\x1cftypavif\x00\x00\x00\x00",
        b"\x00\x00\x01\x00\x01\x00\x10\x10",  # ICO with one image
        b"8BPS\x00\x01",
    ],
)
def test_known_formats_are_unsupported(head: bytes) -> None:
    data = head + b"\x00" * 64
    assert code_of(verify_image, data, max_pixels=MAX_PIXELS) == "image_format_unsupported"


def test_random_bytes_are_unreadable_and_not_echoed() -> None:
    data = bytes(np.random.default_rng(7).integers(0, 256, 256, dtype=np.uint8))
    data = b"SECRET=hunter2\x00\x01" + data
    for fn in (verify_image, to_shard_jpeg, probe):
        with pytest.raises(ImageError) as err:
            fn(data, max_pixels=MAX_PIXELS)
        message = str(err.value)
        assert err.value.code == "image_unreadable"
        assert message == "not an image (unknown format)"
        assert "SECRET" not in message
        assert repr(data[:8])[2:-1] not in message


def test_pillow_messages_lose_quoted_file_bytes() -> None:
    """Pillow quotes chunk types (file bytes) in some errors; they must not reach a reject."""
    rows = [b"\x00" + bytes(range(48))] * 16
    z = zlib.compress(b"".join(rows))
    ihdr = png_chunk(b"IHDR", struct.pack(">IIBBBBB", 16, 16, 8, 2, 0, 0, 0))
    bad_chunk = struct.pack(">I", 4) + b"K\x01EY" + b"abcd" + b"\x00" * 4  # not a chunk type
    broken = (
        b"\x89PNG\r\n\x1a\n"
        + ihdr
        + png_chunk(b"IDAT", z[: len(z) // 2])
        + bad_chunk  # Pillow: SyntaxError("broken PNG file (chunk b'K\\x01EY')")
        + png_chunk(b"IDAT", z[len(z) // 2 :])
        + png_chunk(b"IEND", b"")
    )
    with pytest.raises(ImageError) as err:
        verify_image(broken, max_pixels=MAX_PIXELS)
    assert err.value.code == "image_corrupt"
    assert "broken PNG file" in str(err.value)
    assert "EY" not in str(err.value)
    assert "0x" not in images._describe(OSError("cannot identify <_io.BytesIO object at 0x7f>"))


def test_only_the_sniffed_decoder_is_used(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[object] = []
    real_open = Image.open

    def spy(fp: object, mode: str = "r", formats: object = None) -> Image.Image:
        seen.append(formats)
        return real_open(fp, mode, formats)  # type: ignore[arg-type]

    monkeypatch.setattr(Image, "open", spy)
    png = encode(Image.new("RGB", (4, 4)), "PNG")
    verify_image(png, max_pixels=MAX_PIXELS)
    to_shard_jpeg(png, max_pixels=MAX_PIXELS)
    probe(SMALL_JPEG, max_pixels=MAX_PIXELS)
    assert seen == [["PNG"], ["PNG"], ["JPEG"]]


def test_png_in_a_jpg_file_is_converted(tmp_path: Path) -> None:
    path = tmp_path / "really_png.jpg"
    path.write_bytes(encode(Image.fromarray(gradient_rgb()), "PNG"))
    data = read_image(path, max_bytes=MAX_BYTES)
    assert verify_image(data, max_pixels=MAX_PIXELS).format == "PNG"
    shard = to_shard_jpeg(data, max_pixels=MAX_PIXELS)
    assert shard.source_format == "PNG"
    assert shard.converted
    assert sniff_format(shard.jpeg[:16]) == "JPEG"
    assert np.abs(decode(shard.jpeg) - gradient_rgb()).mean() < 2


# --- corrupt ------------------------------------------------------------------------------


def test_truncated_jpeg_is_corrupt() -> None:
    data = encode(Image.fromarray(gradient_rgb(128, 96)))
    cut = data[: len(data) // 2]
    assert probe(cut, max_pixels=MAX_PIXELS).width == 128  # the header alone is fine
    assert code_of(verify_image, cut, max_pixels=MAX_PIXELS) == "image_corrupt"
    assert code_of(to_shard_jpeg, cut, max_pixels=MAX_PIXELS) == "image_corrupt"


def test_truncated_png_is_corrupt() -> None:
    data = encode(Image.fromarray(gradient_rgb(128, 96)), "PNG")
    cut = data[: len(data) - 40]
    assert code_of(verify_image, cut, max_pixels=MAX_PIXELS) == "image_corrupt"


def test_corrupt_header_is_corrupt() -> None:
    png = encode(Image.new("RGB", (4, 4)), "PNG")
    assert code_of(verify_image, png[:12], max_pixels=MAX_PIXELS) == "image_corrupt"


# --- decompression bombs ------------------------------------------------------------------


def test_jpeg_bomb_is_refused_from_the_header(no_decoding: None) -> None:
    bomb = with_jpeg_size(SMALL_JPEG, 60_000, 60_000)
    assert len(bomb) < 2_000
    for fn in (probe, verify_image, to_shard_jpeg):
        assert code_of(fn, bomb, max_pixels=MAX_PIXELS) == "image_too_large"


@pytest.mark.slow
def test_png_bomb_is_refused_from_the_header(png_bomb: bytes, no_decoding: None) -> None:
    assert len(png_bomb) < 1_000_000
    for fn in (probe, verify_image, to_shard_jpeg):
        assert code_of(fn, png_bomb, max_pixels=MAX_PIXELS) == "image_too_large"


def test_our_limit_is_checked_below_pillows(no_decoding: None) -> None:
    with pytest.raises(ImageError) as err:
        verify_image(with_jpeg_size(SMALL_JPEG, 200, 100), max_pixels=10_000)
    assert err.value.code == "image_too_large"
    assert "200x100" in str(err.value)


def test_pillows_warning_never_escapes(no_decoding: None) -> None:
    """90 M pixels: above Pillow's warning threshold (~89.5 M), below its error threshold."""
    header = with_jpeg_size(SMALL_JPEG, 10_000, 9_000)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert code_of(probe, header, max_pixels=50_000_000) == "image_too_large"
        assert probe(header, max_pixels=MAX_PIXELS).width == 10_000  # within the recipe's


def test_a_raised_limit_really_works(no_decoding: None) -> None:
    """225 M pixels: Pillow alone refuses (> 2 x 89.5 M); a recipe allowing 300 M accepts."""
    header = with_jpeg_size(SMALL_JPEG, 15_000, 15_000)
    before = Image.MAX_IMAGE_PIXELS
    assert code_of(probe, header, max_pixels=MAX_PIXELS) == "image_too_large"
    assert probe(header, max_pixels=300_000_000).height == 15_000
    assert before == Image.MAX_IMAGE_PIXELS  # restored


def test_a_raised_limit_works_while_decoding(monkeypatch: pytest.MonkeyPatch) -> None:
    """The full decode (not just the header) runs under the raised limit too."""
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 1_000)  # Pillow errors above 2000
    data = encode(Image.fromarray(gradient_rgb(100, 100)), "PNG")  # 10 000 pixels
    assert verify_image(data, max_pixels=20_000).width == 100
    assert to_shard_jpeg(data, max_pixels=20_000).width == 100
    assert code_of(verify_image, data, max_pixels=5_000) == "image_too_large"
    assert Image.MAX_IMAGE_PIXELS == 1_000


def test_pixel_limit_scopes_nest() -> None:
    limit = images._PillowPixelLimit()
    before = Image.MAX_IMAGE_PIXELS
    assert before is not None
    with limit.at_least(before * 4):
        with limit.at_least(before * 2):
            assert before * 4 == Image.MAX_IMAGE_PIXELS
        assert before * 4 == Image.MAX_IMAGE_PIXELS
        with limit.at_least(10):
            assert before * 4 == Image.MAX_IMAGE_PIXELS
    assert before == Image.MAX_IMAGE_PIXELS


# --- verification -------------------------------------------------------------------------


def test_verify_image_info() -> None:
    data = encode(Image.fromarray(gradient_rgb(64, 48)))
    info = verify_image(data, max_pixels=MAX_PIXELS)
    assert info == ImageInfo(
        format="JPEG",
        width=64,
        height=48,
        orientation=1,
        mode="RGB",
        sha256=hashlib.sha256(data).hexdigest(),
    )
    assert info.oriented_size == (64, 48)


@pytest.mark.parametrize(
    ("fmt", "mode", "expected_mode"),
    [
        ("JPEG", "L", "L"),
        ("JPEG", "CMYK", "CMYK"),
        ("PNG", "P", "P"),
        ("PNG", "LA", "LA"),
        ("PNG", "RGBA", "RGBA"),
        ("PNG", "1", "1"),
        ("GIF", "P", "P"),
        ("BMP", "RGB", "RGB"),
    ],
)
def test_verify_image_mode(fmt: str, mode: str, expected_mode: str) -> None:
    data = encode(Image.fromarray(gradient_rgb(8, 8)).convert(mode), fmt)
    info = verify_image(data, max_pixels=MAX_PIXELS)
    assert (info.format, info.mode) == (fmt, expected_mode)


# --- EXIF orientation ---------------------------------------------------------------------

# What each orientation does to the stored pixels to show them (numpy, (row, col, channel)).
VIEWED = {
    1: lambda a: a,
    2: lambda a: a[:, ::-1],
    3: lambda a: a[::-1, ::-1],
    4: lambda a: a[::-1, :],
    5: lambda a: a.transpose(1, 0, 2),
    6: lambda a: np.rot90(a, -1),  # 90 degrees clockwise
    7: lambda a: a[::-1, ::-1].transpose(1, 0, 2),  # flip over the anti-diagonal
    8: lambda a: np.rot90(a, 1),  # 90 degrees counter-clockwise
}


def cornered(width: int = 200, height: int = 100) -> np.ndarray:
    """Grey picture with a red top-left corner and a blue top-right one."""
    a = np.full((height, width, 3), 128, np.uint8)
    a[:30, :30] = (255, 0, 0)
    a[:30, -30:] = (0, 0, 255)
    return a


def oriented_jpeg(orientation: int, pixels: np.ndarray | None = None) -> bytes:
    exif = Image.Exif()
    exif[0x0112] = orientation
    return encode(Image.fromarray(cornered() if pixels is None else pixels), exif=exif)


def test_exif_orientation_6() -> None:
    data = oriented_jpeg(6)
    info = verify_image(data, max_pixels=MAX_PIXELS)
    assert (info.width, info.height, info.orientation) == (200, 100, 6)
    assert info.oriented_size == (100, 200)
    shard = to_shard_jpeg(data, max_pixels=MAX_PIXELS, verified=info)
    assert shard.converted
    assert (shard.width, shard.height, shard.orientation) == (100, 200, 6)
    stored = decode(shard.jpeg)
    assert stored.shape == (200, 100, 3)
    with Image.open(io.BytesIO(data)) as src:
        reference = np.asarray(ImageOps.exif_transpose(src).convert("RGB")).astype(float)
    assert np.abs(stored - reference).mean() < 2
    # rotated clockwise: the red top-left corner is now top-right, blue is bottom-right
    assert stored[10, 90, 0] > 200 and stored[10, 90, 2] < 60
    assert stored[190, 90, 2] > 200 and stored[190, 90, 0] < 60
    with Image.open(io.BytesIO(shard.jpeg)) as out:
        assert 0x0112 not in out.getexif()
        assert out.size == (100, 200)


@pytest.mark.parametrize("orientation", range(1, 9))
def test_every_orientation(orientation: int) -> None:
    data = oriented_jpeg(orientation)
    info = verify_image(data, max_pixels=MAX_PIXELS)
    assert info.orientation == orientation
    assert (info.width, info.height) == (200, 100)
    expected_size = (100, 200) if orientation >= 5 else (200, 100)
    assert info.oriented_size == expected_size
    shard = to_shard_jpeg(data, max_pixels=MAX_PIXELS)
    assert (shard.width, shard.height) == expected_size
    assert shard.converted == (orientation != 1)
    stored = decode(shard.jpeg)
    assert stored.shape[1::-1] == expected_size
    assert np.abs(stored - VIEWED[orientation](cornered())).mean() < 3
    with Image.open(io.BytesIO(data)) as src:  # what HF `datasets` would show
        viewed = np.asarray(ImageOps.exif_transpose(src).convert("RGB")).astype(float)
    assert np.abs(stored - viewed).mean() < 2


@pytest.mark.parametrize("orientation", [0, 9, 65535])
def test_invalid_orientation_counts_as_1(orientation: int) -> None:
    data = oriented_jpeg(orientation)
    info = verify_image(data, max_pixels=MAX_PIXELS)
    assert info.orientation == 1
    shard = to_shard_jpeg(data, max_pixels=MAX_PIXELS)
    assert shard.jpeg == data
    assert not shard.converted


def test_png_orientation_is_applied() -> None:
    exif = Image.Exif()
    exif[0x0112] = 8
    data = encode(Image.fromarray(cornered()), "PNG", exif=exif)
    assert verify_image(data, max_pixels=MAX_PIXELS).orientation == 8
    shard = to_shard_jpeg(data, max_pixels=MAX_PIXELS)
    assert (shard.width, shard.height) == (100, 200)
    assert np.abs(decode(shard.jpeg) - VIEWED[8](cornered())).mean() < 2


# --- passthrough --------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["RGB", "L"])
def test_plain_jpeg_is_stored_byte_for_byte(mode: str) -> None:
    data = encode(Image.fromarray(gradient_rgb()).convert(mode))
    shard = to_shard_jpeg(data, max_pixels=MAX_PIXELS)
    digest = hashlib.sha256(data).hexdigest()
    assert shard == ShardImage(
        jpeg=data,
        sha256=digest,
        source_sha256=digest,
        source_format="JPEG",
        width=64,
        height=48,
        converted=False,
        orientation=1,
    )


def test_verified_passthrough_is_not_decoded_again(monkeypatch: pytest.MonkeyPatch) -> None:
    data = encode(Image.fromarray(gradient_rgb()))
    info = verify_image(data, max_pixels=MAX_PIXELS)

    def forbidden(*args: object, **kw: object) -> None:
        raise AssertionError("decoded again")

    monkeypatch.setattr(Image, "open", forbidden)
    shard = to_shard_jpeg(data, max_pixels=MAX_PIXELS, verified=info)
    assert shard.jpeg is data
    assert not shard.converted


def test_verified_for_other_bytes_is_ignored() -> None:
    good = encode(Image.fromarray(gradient_rgb()))
    info = verify_image(good, max_pixels=MAX_PIXELS)
    truncated = good[: len(good) // 2]
    assert code_of(to_shard_jpeg, truncated, max_pixels=MAX_PIXELS, verified=info) == (
        "image_corrupt"
    )


def test_verified_passthrough_still_honours_max_pixels() -> None:
    data = encode(Image.fromarray(gradient_rgb()))
    info = verify_image(data, max_pixels=MAX_PIXELS)
    assert code_of(to_shard_jpeg, data, max_pixels=100, verified=info) == "image_too_large"


# --- conversion ---------------------------------------------------------------------------


def luminance(rgb: np.ndarray) -> np.ndarray:
    return rgb.mean(axis=2)


def test_16_bit_gray_png_is_scaled_not_clipped() -> None:
    values = np.tile(np.linspace(0, 65535, 256).round().astype(np.uint16), (32, 1))
    data = encode(Image.fromarray(values), "PNG")
    info = verify_image(data, max_pixels=MAX_PIXELS)
    assert info.mode == "I;16"  # what Pillow 13 gives for 16-bit gray
    shard = to_shard_jpeg(data, max_pixels=MAX_PIXELS)
    assert shard.converted
    stored = luminance(decode(shard.jpeg))
    reference = np.round(values / 257)
    assert abs(stored.mean() - values.mean() / 257) < 1.5
    assert np.abs(stored - reference).mean() < 1.5


def test_16_bit_gray_png_with_transparency_key() -> None:
    values = np.array([[1000, 30000], [30000, 65535]], np.uint16).repeat(8, 0).repeat(8, 1)
    data = png16(values[..., None], color_type=0, extra=png_chunk(b"tRNS", b"\x75\x30"))
    stored = luminance(decode(to_shard_jpeg(data, max_pixels=MAX_PIXELS).jpeg))
    reference = np.where(values == 30000, 255, np.round(values / 257))
    assert np.abs(stored - reference).mean() < 2


def test_16_bit_rgb_png() -> None:
    height, width = 32, 64
    x = np.linspace(0, 65535, width)[None, :].repeat(height, 0)
    y = np.linspace(0, 65535, height)[:, None].repeat(width, 1)
    values = np.dstack([x, y, 65535 - x]).round().astype(np.uint16)
    data = png16(values, color_type=2)
    assert verify_image(data, max_pixels=MAX_PIXELS).mode == "RGB"  # Pillow: high byte
    stored = decode(to_shard_jpeg(data, max_pixels=MAX_PIXELS).jpeg)
    reference = np.round(values / 257)
    assert np.abs(stored.mean(axis=(0, 1)) - reference.mean(axis=(0, 1))).max() < 1.5
    assert np.abs(stored - reference).mean() < 2


def test_16_bit_rgb_png_with_transparency_key() -> None:
    values = np.full((16, 16, 3), 20000, np.uint16)
    values[:8] = (1000, 40000, 60000)  # top half is the key colour
    key = png_chunk(b"tRNS", struct.pack(">HHH", 1000, 40000, 60000))
    stored = decode(
        to_shard_jpeg(png16(values, color_type=2, extra=key), max_pixels=MAX_PIXELS).jpeg
    )
    assert np.abs(stored[:6] - 255).mean() < 2  # transparent: white
    assert np.abs(stored[10:] - round(20000 / 257)).mean() < 2


def test_16_bit_gray_alpha_png() -> None:
    height, width = 16, 64
    gray = np.linspace(0, 65535, width)[None, :].repeat(height, 0)
    alpha = np.linspace(65535, 0, height)[:, None].repeat(width, 1)
    values = np.dstack([gray, alpha]).round().astype(np.uint16)
    data = png16(values, color_type=4)
    stored = luminance(decode(to_shard_jpeg(data, max_pixels=MAX_PIXELS).jpeg))
    a = values[..., 1] / 65535
    reference = values[..., 0] / 257 * a + 255 * (1 - a)
    assert np.abs(stored - reference).mean() < 2


def test_cmyk_jpeg() -> None:
    height, width = 32, 64
    c = np.linspace(0, 255, width)[None, :].repeat(height, 0)
    m = np.full((height, width), 60.0)
    y = np.linspace(0, 200, height)[:, None].repeat(width, 1)
    k = np.full((height, width), 40.0)
    cmyk = np.dstack([c, m, y, k]).round().astype(np.uint8)
    data = encode(Image.fromarray(cmyk, "CMYK"), quality=95)
    shard = to_shard_jpeg(data, max_pixels=MAX_PIXELS)
    assert shard.converted
    with Image.open(io.BytesIO(shard.jpeg)) as out:
        assert out.mode == "RGB"
    stored = decode(shard.jpeg)
    f = cmyk.astype(float) / 255
    reference = 255 * (1 - f[..., :3]) * (1 - f[..., 3:4])
    assert np.abs(stored - reference).mean() < 3


def test_palette_png_with_transparency() -> None:
    palette = [255, 0, 0, 0, 255, 0, 0, 0, 255]  # red, green, blue
    indices = np.zeros((32, 32), np.uint8)
    indices[:, 16:] = 1
    indices[16:, :] = 2
    im = Image.fromarray(indices, "P")
    im.putpalette(palette)
    data = encode(im, "PNG", transparency=1)  # green is transparent
    info = verify_image(data, max_pixels=MAX_PIXELS)
    assert info.mode == "P"
    stored = decode(to_shard_jpeg(data, max_pixels=MAX_PIXELS).jpeg)
    rgb = np.array(palette, float).reshape(3, 3)[indices]
    reference = np.where((indices == 1)[..., None], 255.0, rgb)
    assert np.abs(stored - reference).mean() < 4
    assert np.abs(stored[4:12, 20:28] - 255).max() < 8  # the transparent quarter is white


def test_la_png() -> None:
    gray = np.linspace(0, 255, 64)[None, :].repeat(32, 0)
    alpha = np.linspace(255, 0, 32)[:, None].repeat(64, 1)
    la = np.dstack([gray, alpha]).round().astype(np.uint8)
    data = encode(Image.fromarray(la, "LA"), "PNG")
    stored = luminance(decode(to_shard_jpeg(data, max_pixels=MAX_PIXELS).jpeg))
    a = la[..., 1] / 255
    reference = la[..., 0] * a + 255 * (1 - a)
    assert np.abs(stored - reference).mean() < 2


def test_rgba_webp_over_white() -> None:
    rgba = np.dstack([gradient_rgb(), np.full((48, 64), 128, np.uint8)])
    data = encode(Image.fromarray(rgba, "RGBA"), "WEBP", lossless=True)
    stored = decode(to_shard_jpeg(data, max_pixels=MAX_PIXELS).jpeg)
    reference = gradient_rgb() * (128 / 255) + 255 * (1 - 128 / 255)
    assert np.abs(stored - reference).mean() < 2


@pytest.mark.parametrize(
    ("fmt", "mode"),
    [("PNG", "1"), ("PNG", "L"), ("GIF", "P"), ("BMP", "RGB"), ("BMP", "P"), ("WEBP", "RGB")],
)
def test_other_formats_are_converted(fmt: str, mode: str) -> None:
    picture = Image.fromarray(gradient_rgb())
    if mode == "P":  # undithered: JPEG cannot keep dither noise, and need not
        source = picture.quantize(64, dither=Image.Dither.NONE)
    else:
        source = picture.convert(mode)
    shard = to_shard_jpeg(encode(source, fmt), max_pixels=MAX_PIXELS)
    assert (shard.source_format, shard.converted) == (fmt, True)
    assert (shard.width, shard.height) == (64, 48)
    reference = np.asarray(source.convert("RGB")).astype(float)
    assert np.abs(decode(shard.jpeg) - reference).mean() < 4


def test_conversion_is_deterministic_and_bare() -> None:
    exif = Image.Exif()
    exif[0x0112] = 3
    exif[0x010F] = "camera maker"
    im = Image.fromarray(gradient_rgb())
    data = encode(im, "PNG", exif=exif, icc_profile=b"not really a profile")
    first = to_shard_jpeg(data, max_pixels=MAX_PIXELS)
    assert to_shard_jpeg(data, max_pixels=MAX_PIXELS) == first
    assert first.sha256 == hashlib.sha256(first.jpeg).hexdigest()
    assert first.source_sha256 == hashlib.sha256(data).hexdigest()
    with Image.open(io.BytesIO(first.jpeg)) as out:
        assert len(out.getexif()) == 0
        assert "icc_profile" not in out.info
        assert out.mode == "RGB"
    assert JPEG_QUALITY == 95


# --- prober and cache ---------------------------------------------------------------------


def counting_reads(monkeypatch: pytest.MonkeyPatch) -> list[Path]:
    calls: list[Path] = []
    real = images.read_image

    def counted(path: Path, *, max_bytes: int) -> bytes:
        calls.append(path)
        return real(path, max_bytes=max_bytes)

    monkeypatch.setattr(images, "read_image", counted)
    return calls


def test_prober_caches_results_and_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = counting_reads(monkeypatch)
    good, bad = tmp_path / "good.jpg", tmp_path / "bad.jpg"
    good.write_bytes(SMALL_JPEG)
    bad.write_bytes(SMALL_JPEG[:100])
    prober = ImageProber(max_bytes=MAX_BYTES, max_pixels=MAX_PIXELS)
    for _ in range(3):
        assert prober(good).width == 16
        with pytest.raises(ImageError, match="does not decode") as err:
            prober(bad)
        assert err.value.code == "image_corrupt"
    assert calls == [good, bad]


def test_prober_limits(tmp_path: Path) -> None:
    path = tmp_path / "a.jpg"
    path.write_bytes(SMALL_JPEG)
    assert code_of(ImageProber(max_bytes=100, max_pixels=MAX_PIXELS), path) == "image_too_large"
    assert code_of(ImageProber(max_bytes=MAX_BYTES, max_pixels=100), path) == "image_too_large"


def test_prober_pickles_with_cached_errors(tmp_path: Path) -> None:
    path = tmp_path / "a.jpg"
    path.write_bytes(SMALL_JPEG)
    prober = ImageProber(max_bytes=MAX_BYTES, max_pixels=MAX_PIXELS)
    prober(path)
    with pytest.raises(ImageError):
        prober(tmp_path / "missing.jpg")
    clone = pickle.loads(pickle.dumps(prober))
    assert clone(path).width == 16
    with pytest.raises(ImageError) as err:
        clone(tmp_path / "missing.jpg")
    assert err.value.code == "image_missing"


def test_image_error_pickles() -> None:
    err = pickle.loads(pickle.dumps(ImageError("image_corrupt", "bad")))
    assert (err.code, str(err)) == ("image_corrupt", "bad")


def test_lru_is_bounded() -> None:
    lru: ErrorCachingLRU[int] = ErrorCachingLRU(2)
    computed: list[str] = []

    def compute(key: str) -> int:
        computed.append(key)
        return len(key)

    for key in ["a", "bb", "a", "ccc", "bb"]:
        assert lru.get(key, lambda key=key: compute(key)) == len(key)
    assert computed == ["a", "bb", "ccc", "bb"]


# --- embedded -----------------------------------------------------------------------------


def test_store_embedded(tmp_path: Path) -> None:
    digest = store_embedded(SMALL_JPEG, tmp_path)
    assert digest == hashlib.sha256(SMALL_JPEG).hexdigest()
    path = embedded_path(tmp_path, digest)
    assert path == tmp_path / digest[:2] / digest
    assert path.read_bytes() == SMALL_JPEG
    assert store_embedded(SMALL_JPEG, tmp_path) == digest
    assert [p.name for p in path.parent.iterdir()] == [digest]


def test_32_bit_int_gray_is_read_as_16_bit() -> None:
    """Mode I (older Pillow's 16-bit PNG): clipped to 0..65535, then round(v / 257)."""
    values = np.array([[-5, 0, 257, 1000, 65535, 70000]], np.int32)
    im = Image.fromarray(values)
    assert im.mode == "I"
    gray = np.asarray(images._sixteen_bit_to_l(im))
    assert gray.tolist() == [[0, 0, 1, 4, 255, 255]]


def test_float_pixels_are_unsupported() -> None:
    """Mode F has no defined range: refused rather than guessed (no supported format
    produces it today, so this checks the header rule directly)."""
    with pytest.raises(ImageError) as err:
        images._check_header(Image.new("F", (2, 2)), "PNG", MAX_PIXELS)
    assert err.value.code == "image_format_unsupported"


def _aged(path: Path, data: bytes, age_s: float = 60.0) -> Path:
    """``data`` written to ``path`` with an mtime in the past (not "racy": cacheable)."""
    path.write_bytes(data)
    past = time.time_ns() - int(age_s * 1e9)
    os.utime(path, ns=(past, past))
    return path


def test_a_process_probes_each_file_once_across_probers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Scan tasks (one prober each) of one process share the probes of a file, results and
    errors, by its identity: a file changed on disk (content and mtime, or replaced) is
    probed again; a missing file and a file just written are never cached."""
    monkeypatch.setattr(images, "_PROBED_FILES", ErrorCachingLRU(16))
    calls = counting_reads(monkeypatch)
    good = _aged(tmp_path / "good.jpg", SMALL_JPEG)
    bad = _aged(tmp_path / "bad.jpg", SMALL_JPEG[:100])
    for _ in range(3):
        prober = ImageProber(max_bytes=MAX_BYTES, max_pixels=MAX_PIXELS, decode=False)
        assert prober(good).width == 16
        assert code_of(prober, bad) == "image_corrupt"
        assert code_of(prober, tmp_path / "missing.jpg") == "image_missing"
    assert calls.count(good) == 1 and calls.count(bad) == 1
    assert calls.count(tmp_path / "missing.jpg") == 3
    # other limits: another probe
    assert code_of(ImageProber(max_bytes=100, max_pixels=MAX_PIXELS), good) == "image_too_large"
    # the bad file repaired in place (an older mtime than now, but another one): probed again
    _aged(bad, SMALL_JPEG, age_s=30.0)
    assert ImageProber(max_bytes=MAX_BYTES, max_pixels=MAX_PIXELS, decode=False)(bad).width == 16
    # replaced by another file with the same size and mtime: another inode
    other = _aged(tmp_path / "other.jpg", SMALL_JPEG[:100])
    st = good.stat()
    os.utime(other, ns=(st.st_atime_ns, st.st_mtime_ns))
    os.replace(other, good)
    replaced = ImageProber(max_bytes=MAX_BYTES, max_pixels=MAX_PIXELS, decode=False)
    assert code_of(replaced, good) == "image_corrupt"
    # just written: read each time
    fresh = tmp_path / "fresh.jpg"
    fresh.write_bytes(SMALL_JPEG)
    for _ in range(2):
        ImageProber(max_bytes=MAX_BYTES, max_pixels=MAX_PIXELS, decode=False)(fresh)
    assert calls.count(fresh) == 2
