"""The image stage's per-image transform (``images.prepare_shard_image``) and its codecs.

Passthrough with a full check must be byte for byte what ``to_shard_jpeg`` gives (a build's
golden hash depends on it); reencode sizes, orientation, colour rules, quality, determinism
and every installed codec; the draft check's verdicts on damaged files (the small version of
``benchmarks/verify_damage.py``); error codes; the header-only orientation of a PNG.
Reference results are computed here with Pillow/numpy, independently of the code under test.
"""

from __future__ import annotations

import hashlib
import importlib.util
import io
import struct
import sys
import zlib
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from PIL import Image, ImageFile, ImageOps

from tio_data.config.recipe import ImagesSpec
from tio_data.core import images
from tio_data.core.images import (
    RESIZE_FILTER,
    ImageError,
    ImageInfo,
    ImageTransform,
    ShardImage,
    dct_reduction,
    fitted_size,
    inspect_image,
    prepare_shard_image,
    to_shard_jpeg,
    verify_image,
)
from tio_data.demo.hostile import write_exif_rotated_jpeg, write_png
from tio_data.io import jpeg_codec

MAX_PIXELS = 100_000_000
CODECS = sorted(c for c in jpeg_codec.CODECS if jpeg_codec.installed(c))
FULL = ImageTransform("passthrough", None, 90, "full", "pillow")


def encode(im: Image.Image, fmt: str = "JPEG", **kw: object) -> bytes:
    out = io.BytesIO()
    im.save(out, format=fmt, **kw)
    return out.getvalue()


def pixels(data: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB")).astype(np.float64)


def textured(width: int, height: int, seed: int = 0) -> Image.Image:
    """Smooth gradients, a few hard edges and some noise: JPEG-like content whose every
    region is distinguishable (a wrong orientation or offset shows)."""
    rng = np.random.default_rng(seed)
    x = np.linspace(0, 1, width)[None, :]
    y = np.linspace(0, 1, height)[:, None]
    r = 40 + 170 * x + 0 * y
    g = 40 + 170 * y + 0 * x
    b = 128 + 60 * np.sin(9 * x + 5 * y)
    rgb = np.dstack([r, g, b]) + rng.normal(0, 3, (height, width, 3))
    rgb[: height // 3, : width // 4] = (230, 30, 30)  # a red block in the stored top left
    return Image.fromarray(np.clip(rgb, 0, 255).astype(np.uint8), "RGB")


def jpeg(width: int, height: int, **kw: object) -> bytes:
    return encode(textured(width, height), quality=92, **kw)


def prepare(data: bytes, transform: ImageTransform, max_pixels: int = MAX_PIXELS) -> ShardImage:
    scanned = inspect_image(data, max_pixels=MAX_PIXELS)
    return prepare_shard_image(data, scanned=scanned, transform=transform, max_pixels=max_pixels)


def reencode(max_side: int | None, codec: str, quality: int = 90) -> ImageTransform:
    return ImageTransform("reencode", max_side, quality, "full", codec)


def code_of(data: bytes, transform: ImageTransform, max_pixels: int = MAX_PIXELS) -> str:
    with pytest.raises(ImageError) as err:
        prepare(data, transform, max_pixels)
    return err.value.code


def rotated_jpeg(tmp_path: Path, orientation: int, size: tuple[int, int] = (64, 48)) -> bytes:
    path = tmp_path / f"rotated{orientation}.jpg"
    write_exif_rotated_jpeg(path, size, (4, 4, 20, 12), orientation=orientation)
    return path.read_bytes()


def cmyk_jpeg() -> bytes:
    rgb = np.asarray(textured(64, 48))
    cmyk = np.dstack([255 - rgb, np.full(rgb.shape[:2], 20)]).astype(np.uint8)
    return encode(Image.fromarray(cmyk, "CMYK"))


def png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def exif_body(orientation: int) -> bytes:
    exif = Image.Exif()
    exif[0x0112] = orientation
    return exif.tobytes()[6:]  # an eXIf chunk holds the TIFF data, without "Exif\0\0"


def png_with_exif(
    orientations_before: tuple[int, ...], orientations_after: tuple[int, ...]
) -> bytes:
    """A PNG with eXIf chunks before and after its pixel data."""
    png = encode(textured(40, 30), "PNG")
    ihdr_end, iend = 8 + 25, png.rindex(b"IEND") - 4
    before = b"".join(png_chunk(b"eXIf", exif_body(o)) for o in orientations_before)
    after = b"".join(png_chunk(b"eXIf", exif_body(o)) for o in orientations_after)
    return png[:ihdr_end] + before + png[ihdr_end:iend] + after + png[iend:]


def hostile_inputs(tmp_path: Path) -> dict[str, bytes]:
    """Every kind of source the conversion rules cover."""
    rgba = textured(40, 30).convert("RGBA")
    rgba.putalpha(Image.linear_gradient("L").resize((40, 30)))
    palette = textured(40, 30).convert("P", palette=Image.Palette.ADAPTIVE, colors=16)
    gray16 = tmp_path / "gray16.png"
    write_png(gray16, np.tile(np.linspace(0, 65535, 50).astype(np.uint16), (20, 1)))
    rgb16 = tmp_path / "rgb16.png"
    write_png(rgb16, (np.asarray(textured(30, 20)).astype(np.uint16) * 257))
    out = {f"rotated{o}": rotated_jpeg(tmp_path, o) for o in range(2, 9)}
    out |= {
        "rgb_jpeg": jpeg(64, 48),
        "gray_jpeg": encode(textured(64, 48).convert("L")),
        "progressive_jpeg": jpeg(64, 48, progressive=True),
        "cmyk_jpeg": cmyk_jpeg(),
        "png": encode(textured(40, 30), "PNG"),
        "rgba_png": encode(rgba, "PNG"),
        "la_png": encode(rgba.convert("LA"), "PNG"),
        "palette_png": encode(palette, "PNG", transparency=3),
        "gray16_png": gray16.read_bytes(),
        "rgb16_png": rgb16.read_bytes(),
        "exif_after_pixels_png": png_with_exif((), (6,)),
        "gif": encode(palette, "GIF"),
        "bmp": encode(textured(40, 30), "BMP"),
        "webp": encode(textured(40, 30), "WEBP", quality=80),
    }
    return out


# --- passthrough: byte for byte what the build always stored -------------------------------


def test_passthrough_full_is_to_shard_jpeg_on_the_demo_images(demo_sources: Path) -> None:
    files = sorted(p for p in demo_sources.rglob("*") if p.suffix.lower() in (".jpg", ".png"))
    assert len(files) > 100
    kinds = set()
    for path in files:
        data = path.read_bytes()
        expected = to_shard_jpeg(data, max_pixels=MAX_PIXELS)
        assert prepare(data, FULL) == expected, path
        kinds.add(expected.converted)
    assert kinds == {True, False}  # both paths were exercised


def test_passthrough_full_is_to_shard_jpeg_on_every_kind_of_source(tmp_path: Path) -> None:
    for name, data in hostile_inputs(tmp_path).items():
        expected = to_shard_jpeg(data, max_pixels=MAX_PIXELS)
        shard = prepare(data, FULL)
        assert shard == expected, name
        assert shard.jpeg == expected.jpeg, name
        assert (shard.source_width, shard.source_height) == (shard.width, shard.height), name


@pytest.mark.parametrize("verify", ["draft", "header"])
def test_other_checks_store_the_same_images(tmp_path: Path, verify: str) -> None:
    transform = ImageTransform("passthrough", None, 90, verify, "pillow")
    for name, data in hostile_inputs(tmp_path).items():
        assert prepare(data, transform) == to_shard_jpeg(data, max_pixels=MAX_PIXELS), name


def test_shard_image_source_size_defaults_to_the_stored_size() -> None:
    shard = ShardImage(b"x", "a", "a", "JPEG", 64, 48, False, 1)
    assert (shard.source_width, shard.source_height) == (64, 48)
    rotated = to_shard_jpeg(rotated_jpeg_bytes(6), max_pixels=MAX_PIXELS)
    assert (
        (rotated.source_width, rotated.source_height) == (48, 64) == (rotated.width, rotated.height)
    )


def rotated_jpeg_bytes(orientation: int, size: tuple[int, int] = (64, 48)) -> bytes:
    exif = Image.Exif()
    exif[0x0112] = orientation
    return encode(textured(*size), exif=exif.tobytes())


def test_header_check_decodes_nothing_for_a_passthrough_jpeg(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    data = jpeg(64, 48)
    scanned = inspect_image(data, max_pixels=MAX_PIXELS)

    def forbidden(*args: object, **kw: object) -> None:
        raise AssertionError("decoded")

    monkeypatch.setattr(Image, "open", forbidden)
    header = ImageTransform("passthrough", None, 90, "header", "pillow")
    shard = prepare_shard_image(data, scanned=scanned, transform=header, max_pixels=MAX_PIXELS)
    assert shard.jpeg is data
    assert not shard.converted


def test_header_check_passes_a_truncated_jpeg_but_not_one_it_must_convert() -> None:
    header = ImageTransform("passthrough", None, 90, "header", "pillow")
    plain = jpeg(320, 240)
    assert prepare(plain[: len(plain) // 2], header).jpeg == plain[: len(plain) // 2]
    rotated = rotated_jpeg_bytes(6, (320, 240))
    assert code_of(rotated[: len(rotated) // 2], header) == "image_corrupt"  # decoded anyway


def test_draft_decodes_at_an_eighth(monkeypatch: pytest.MonkeyPatch) -> None:
    sizes = []
    real = images._draft

    def spy(im: Image.Image, reduce: int) -> None:
        real(im, reduce)
        sizes.append(im.size)

    monkeypatch.setattr(images, "_draft", spy)
    prepare(jpeg(640, 480), ImageTransform("passthrough", None, 90, "draft", "pillow"))
    assert sizes == [(80, 60)]


# --- reencode: sizes, frames, colours, quality --------------------------------------------


def test_fitted_size() -> None:
    assert fitted_size(640, 480, 512) == (512, 384)
    assert fitted_size(480, 640, 512) == (384, 512)
    assert fitted_size(1001, 667, 512) == (512, 341)  # 341.16
    assert fitted_size(1000, 333, 100) == (100, 33)  # 33.3
    assert fitted_size(1000, 335, 100) == (100, 34)  # 33.5: half up
    assert fitted_size(5000, 3, 512) == (512, 1)  # never 0
    assert fitted_size(300, 200, 512) == (300, 200)  # never enlarged
    assert fitted_size(512, 200, 512) == (512, 200)
    assert fitted_size(4000, 3000, None) == (4000, 3000)


def test_dct_reduction_is_the_smallest_scale_still_at_least_the_target() -> None:
    assert dct_reduction(640, 480, 512, 384) == 1
    assert dct_reduction(1024, 768, 512, 384) == 2
    assert dct_reduction(1600, 1200, 512, 384) == 2  # 1/4 is 400 px
    assert dct_reduction(4000, 3000, 512, 384) == 4  # 1/8 is 500 px
    assert dct_reduction(4096, 3072, 512, 384) == 8
    assert dct_reduction(640, 480, 1, 1) == 8
    assert dct_reduction(5, 5000, 1, 512) == 4  # at most the short side
    for w, h, tw, th in [(1001, 667, 512, 341), (333, 1000, 33, 100), (17, 9, 2, 1)]:
        r = dct_reduction(w, h, tw, th)
        assert -(-w // r) >= tw and -(-h // r) >= th
        assert r == 8 or -(-w // (2 * r)) < tw or -(-h // (2 * r)) < th or 2 * r > min(w, h)


@pytest.mark.slow
@pytest.mark.parametrize("codec", CODECS)
@pytest.mark.parametrize(
    ("size", "max_side", "expected"),
    [
        ((640, 480), 512, (512, 384)),  # landscape, no DCT scaling
        ((480, 640), 512, (384, 512)),  # portrait
        ((1025, 683), 512, (512, 341)),  # 1/2 with a partial last pixel, odd sizes
        ((1200, 900), 128, (128, 96)),  # 1/8
        ((333, 1000), 100, (33, 100)),
    ],
)
def test_reencode_sizes(
    codec: str, size: tuple[int, int], max_side: int, expected: tuple[int, int]
) -> None:
    data = jpeg(*size)
    shard = prepare(data, reencode(max_side, codec))
    assert (shard.width, shard.height) == expected
    assert (shard.source_width, shard.source_height) == size
    assert shard.converted and shard.source_sha256 == hashlib.sha256(data).hexdigest()
    assert shard.sha256 == hashlib.sha256(shard.jpeg).hexdigest()
    with Image.open(io.BytesIO(shard.jpeg)) as stored:
        assert (stored.format, stored.mode, stored.size) == ("JPEG", "RGB", expected)
        assert "exif" not in stored.info and "icc_profile" not in stored.info
    # the content is the source's, resized: against a full decode + the same filter
    reference = np.asarray(
        Image.open(io.BytesIO(data)).convert("RGB").resize(expected, RESIZE_FILTER)
    )
    assert np.abs(pixels(shard.jpeg) - reference).mean() < 3


@pytest.mark.parametrize("codec", CODECS)
def test_a_passthrough_jpeg_within_max_side_is_stored_as_is(codec: str) -> None:
    data = jpeg(300, 200)
    for max_side in (512, 300, None):
        shard = prepare(data, reencode(max_side, codec))
        assert shard.jpeg is data and not shard.converted
        assert (shard.width, shard.height, shard.source_width) == (300, 200, 300)


@pytest.mark.slow
@pytest.mark.parametrize("codec", CODECS)
@pytest.mark.parametrize("orientation", range(1, 9))
def test_orientation_is_applied_before_the_resize(codec: str, orientation: int) -> None:
    exif = Image.Exif()
    exif[0x0112] = orientation
    data = encode(textured(1025, 683), quality=92, exif=exif.tobytes())
    shard = prepare(data, reencode(256, codec))
    viewed = (683, 1025) if orientation >= 5 else (1025, 683)
    assert (shard.source_width, shard.source_height) == viewed
    assert (shard.width, shard.height) == fitted_size(*viewed, 256)
    assert shard.orientation == orientation
    with Image.open(io.BytesIO(data)) as im:
        reference = ImageOps.exif_transpose(im.convert("RGB")).resize(
            (shard.width, shard.height), RESIZE_FILTER
        )
    # a half-pixel error in where the DCT-scaled decode maps (mirrors move its partial
    # column first) would show along every edge: the mean stays within JPEG noise
    assert np.abs(pixels(shard.jpeg) - np.asarray(reference)).mean() < 3


@pytest.mark.parametrize("codec", CODECS)
def test_reencode_keeps_the_colour_rules(tmp_path: Path, codec: str) -> None:
    # 16-bit gray: round(v / 257), not Pillow's clipping (which gives white)
    gray16 = tmp_path / "gray16.png"
    write_png(gray16, np.full((300, 400), 32896, dtype=np.uint16))  # 128 * 257
    shard = prepare(gray16.read_bytes(), reencode(100, codec))
    assert (shard.width, shard.height) == (100, 75)
    assert abs(pixels(shard.jpeg).mean() - 128) < 1.5
    # alpha over white
    clear = Image.new("RGBA", (300, 200), (0, 0, 255, 0))
    assert pixels(prepare(encode(clear, "PNG"), reencode(100, codec)).jpeg).min() > 250
    # CMYK and palette: what to_shard_jpeg makes of them, resized
    for data in (cmyk_jpeg(), encode(textured(64, 48).convert("P"), "PNG")):
        shard = prepare(data, reencode(32, codec))
        converted = Image.open(io.BytesIO(to_shard_jpeg(data, max_pixels=MAX_PIXELS).jpeg))
        reference = np.asarray(converted.resize((shard.width, shard.height), RESIZE_FILTER))
        assert np.abs(pixels(shard.jpeg) - reference).mean() < 4


@pytest.mark.parametrize("codec", CODECS)
def test_quality_is_honoured_and_output_is_deterministic(codec: str) -> None:
    data = jpeg(1024, 768)
    low = prepare(data, reencode(512, codec, quality=50))
    high = prepare(data, reencode(512, codec, quality=95))
    assert low.jpeg != high.jpeg and len(low.jpeg) < len(high.jpeg)
    assert prepare(data, reencode(512, codec, quality=50)) == low  # the same bytes again
    for shard in (low, high):
        with Image.open(io.BytesIO(shard.jpeg)) as im:
            im.load()
            assert im.size == (512, 384)


def test_converted_images_use_reencode_quality_not_95(tmp_path: Path) -> None:
    data = rotated_jpeg(tmp_path, 6, size=(200, 100))
    a = prepare(data, reencode(None, "pillow", quality=40))
    assert a.converted and (a.width, a.height) == (100, 200)
    assert a.jpeg != to_shard_jpeg(data, max_pixels=MAX_PIXELS).jpeg
    assert len(a.jpeg) < len(to_shard_jpeg(data, max_pixels=MAX_PIXELS).jpeg)


@pytest.mark.skipif("simplejpeg" not in CODECS, reason="simplejpeg not installed")
def test_the_codecs_agree_on_the_pixels() -> None:
    data = jpeg(1600, 1200)
    a, b = (prepare(data, reencode(512, c)) for c in ("pillow", "simplejpeg"))
    assert (a.width, a.height) == (b.width, b.height)
    assert np.abs(pixels(a.jpeg) - pixels(b.jpeg)).mean() < 1.5


@pytest.mark.skipif("simplejpeg" not in CODECS, reason="simplejpeg not installed")
def test_a_jpeg_simplejpeg_complains_about_is_left_to_pillow() -> None:
    good = jpeg(640, 480)
    # zeroed entropy data: libjpeg-turbo warns (corrupt data), Pillow ignores its warnings
    middle = len(good) // 2
    data = good[:middle] + bytes(1024) + good[middle + 1024 :]
    assert jpeg_codec.decode_rgb("simplejpeg", data, width=640, height=480, reduce=1) is None
    verify_image(data, max_pixels=MAX_PIXELS)  # Pillow's verdict: usable
    shard = prepare(data, reencode(512, "simplejpeg"))
    assert (shard.width, shard.height) == (512, 384)


# --- codecs and the recipe --------------------------------------------------------------


def test_transform_from_the_recipe() -> None:
    passthrough = ImageTransform.from_spec(ImagesSpec())
    assert passthrough == FULL  # passthrough converts with Pillow, whatever codec says
    spec = ImagesSpec(mode="reencode", max_side=512, quality=85, verify="draft", codec="pillow")
    assert ImageTransform.from_spec(spec) == ImageTransform("reencode", 512, 85, "draft", "pillow")
    auto = ImageTransform.from_spec(ImagesSpec(mode="reencode", max_side=512))
    assert auto.codec == next(c for c in jpeg_codec.PREFERENCE if jpeg_codec.installed(c))
    assert "Pillow " in auto.codec_version() and "libjpeg-turbo" in auto.codec_version()


def test_a_codec_that_is_not_installed_is_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(jpeg_codec, "installed", lambda name: name == "pillow")
    assert jpeg_codec.resolve("auto") == "pillow"
    with pytest.raises(jpeg_codec.CodecUnavailableError, match="simplejpeg is not installed"):
        ImageTransform.from_spec(ImagesSpec(mode="reencode", codec="simplejpeg"))


@pytest.mark.parametrize(
    "kw",
    [
        {"mode": "passthrough", "max_side": 512},
        {"mode": "passthrough", "codec": "simplejpeg"},
        {"quality": 0},
        {"codec": "turbojpeg"},
        {"verify": "none"},
    ],
)
def test_invalid_transforms_are_refused(kw: dict[str, object]) -> None:
    args: dict[str, object] = {
        "mode": "reencode",
        "max_side": None,
        "quality": 90,
        "verify": "full",
        "codec": "pillow",
    } | kw
    with pytest.raises(ValueError):
        ImageTransform(**args)  # type: ignore[arg-type]


# --- errors -------------------------------------------------------------------------------

ALL_TRANSFORMS = [
    FULL,
    ImageTransform("passthrough", None, 90, "draft", "pillow"),
    *(reencode(256, c) for c in CODECS),
]


@pytest.mark.parametrize(
    "transform", ALL_TRANSFORMS, ids=lambda t: f"{t.mode}-{t.verify}-{t.codec}"
)
def test_errors_map_to_reject_codes(tmp_path: Path, transform: ImageTransform) -> None:
    good = jpeg(640, 480)
    assert code_of(good[: len(good) // 2], transform) == "image_corrupt"
    rotated = rotated_jpeg(tmp_path, 6, size=(640, 480))
    assert code_of(rotated[: len(rotated) * 2 // 3], transform) == "image_corrupt"
    png = encode(textured(600, 300), "PNG")
    assert code_of(png[: len(png) // 2], transform) == "image_corrupt"
    assert code_of(good, transform, max_pixels=1000) == "image_too_large"
    header = ImageTransform(transform.mode, transform.max_side, 90, "header", transform.codec)
    assert code_of(good, header, max_pixels=1000) == "image_too_large"


@pytest.mark.parametrize(
    "transform", ALL_TRANSFORMS, ids=lambda t: f"{t.mode}-{t.verify}-{t.codec}"
)
def test_a_scan_that_disagrees_with_the_decode_is_a_mismatch(
    tmp_path: Path, transform: ImageTransform
) -> None:
    rotated = rotated_jpeg(tmp_path, 3, size=(640, 480))
    true = inspect_image(rotated, max_pixels=MAX_PIXELS)
    wrongs = [ImageInfo("JPEG", 480, 640, 3, "RGB", true.sha256)]  # another size
    if transform.codec == "pillow":  # a Pillow decode also reads the orientation; a codec's
        # decode takes the scan's (the same bytes: the same header)
        wrongs.append(ImageInfo("JPEG", 640, 480, 1, "RGB", true.sha256))
    for wrong in wrongs:
        with pytest.raises(ImageError) as err:
            prepare_shard_image(rotated, scanned=wrong, transform=transform, max_pixels=MAX_PIXELS)
        assert err.value.code == "image_size_mismatch"


# --- the draft check on damaged files -------------------------------------------------------


def verify_damage() -> ModuleType:
    """benchmarks/verify_damage.py: the study, run small here."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "verify_damage.py"
    spec = importlib.util.spec_from_file_location("verify_damage", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("verify_damage", module)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_every_check_gives_the_full_decodes_verdict_on_damaged_files() -> None:
    study_module = verify_damage()
    bases = study_module.photo_jpegs(1, seed=7)  # one photo in the 6 encodings
    files = list(study_module.damaged_files(bases, per_kind=1, seed=7))
    assert len(files) == 60
    verdicts = [study_module.toolkit_verdicts(f.data) for f in files]
    for f, v in zip(files, verdicts, strict=True):
        assert len(set(v.values())) == 1, (f.base, f.kind, v)
    reference = [v["pillow_full"] for v in verdicts]
    assert 10 < sum(r != "ok" for r in reference) < 50  # the study has both outcomes
    assert verdicts[0]["draft"] != "ok"  # a truncated baseline file


# --- the header-only scan of a PNG's orientation ------------------------------------------


@pytest.mark.parametrize(
    ("before", "after", "expected"),
    [((), (6,), 6), ((3,), (6,), 6), ((8,), (), 8), ((), (2, 7), 7), ((), (), 1)],
)
def test_header_only_png_orientation_is_the_decodes(
    monkeypatch: pytest.MonkeyPatch, before: tuple[int, ...], after: tuple[int, ...], expected: int
) -> None:
    data = png_with_exif(before, after)
    assert verify_image(data, max_pixels=MAX_PIXELS).orientation == expected

    def forbidden(self: ImageFile.ImageFile) -> None:
        raise AssertionError("pixels decompressed")

    monkeypatch.setattr(ImageFile.ImageFile, "load", forbidden)
    assert inspect_image(data, max_pixels=MAX_PIXELS).orientation == expected


def test_header_only_png_orientation_ignores_a_bad_crc_after_the_pixels() -> None:
    data = bytearray(png_with_exif((), (6,)))
    crc_at = data.rindex(b"IEND") - 4 - 4  # the eXIf chunk's CRC, before IEND's length
    data[crc_at : crc_at + 4] = b"\0\0\0\0"
    data = bytes(data)
    assert verify_image(data, max_pixels=MAX_PIXELS).orientation == 6  # Pillow: not checked
    assert inspect_image(data, max_pixels=MAX_PIXELS).orientation == 6


def test_header_only_png_orientation_of_xmp_after_the_pixels() -> None:
    png = encode(textured(40, 30), "PNG")
    iend = png.rindex(b"IEND") - 4
    xmp = (
        b"XML:com.adobe.xmp\0\0\0\0\0<x:xmpmeta><tiff:Orientation>5</tiff:Orientation></x:xmpmeta>"
    )
    data = png[:iend] + png_chunk(b"iTXt", xmp) + png[iend:]
    assert verify_image(data, max_pixels=MAX_PIXELS).orientation == 5
    assert inspect_image(data, max_pixels=MAX_PIXELS).orientation == 5


def test_header_only_scan_of_a_truncated_png_passes() -> None:
    png = encode(textured(200, 100), "PNG")
    cut = png[: len(png) // 2]
    assert inspect_image(cut, max_pixels=MAX_PIXELS).orientation == 1  # the decode will tell
    with pytest.raises(ImageError):
        verify_image(cut, max_pixels=MAX_PIXELS)
