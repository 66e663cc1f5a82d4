"""The box codec: every box conversion, TiO's location tokens and the other models' box
languages, in one place (the only module with box arithmetic).

Units are in the names: ``pixel xyxy`` (corners in pixels: the one internal convention,
every source box is converted to it on entry), ``coco xywh``, ``normalized xyxy`` (in
[0, 1]), ``openimages`` (``XMin, XMax, YMin, YMax``, normalized) and ``bins`` (four ints
in ``0..NUM_BINS-1``, TiO's ``<bin_N>`` tokens). A coordinate that is not a real number
(a string, a bool, None) is ``box_malformed``, so a source whose boxes drift to another
type is rejected instead of being parsed by accident.
"""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

from tio_data.core.text import safe_detail
from tio_data.errors import UnknownNameError

NUM_BINS = 1000
CLIP_LOW = 1e-3  # TiO clips normalized coordinates to [1e-3, 1 - 1e-3] before quantizing.
CLIP_HIGH = 1 - 1e-3

# A tolerance for boxes that overshoot the image border by float noise or by a pixel
# (COCO has boxes with x + w = width + 0.01). Beyond it, a box is "outside the image".
DEFAULT_BORDER_TOLERANCE_PX = 1.0

BoxTuple = tuple[float, float, float, float]
Bins = tuple[int, int, int, int]
Decoder = Literal["exact", "tio"]
Convention = Literal["normalized", "pixel"]

# classify_box_convention: how far outside [0, 1] a normalized coordinate may be (float
# noise of a conversion) and below which largest coordinate a box is too small to be pixels.
DEFAULT_NORMALIZED_TOLERANCE = 1e-3
AMBIGUOUS_MAX_COORD = 2.0

# EXIF orientations that swap width and height (transpose, rotate 90 CW, transverse, 90 CCW).
_SWAPPING_ORIENTATIONS = frozenset({5, 6, 7, 8})

_TOKEN_RE = re.compile(r"<bin_(\d+)>")
# One strict item: an optional "- " list marker, an optional "region: ", four tokens.
_BIN = r"<bin_(0|[1-9]\d{0,2})>"  # TiO writes bins without leading zeros
_STRICT_RE = re.compile(rf"(?:- )?(?:region: )?{_BIN} {_BIN} {_BIN} {_BIN}")
_STRICT_SEP_RE = re.compile(r"[ \n]+")  # between strict items: spaces and/or newlines


class BoxError(ValueError):
    """A box that cannot be used. ``code`` is a stable reason label (used in rejects)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


class TokenParseError(ValueError):
    """A location-token string that does not parse."""


# --------------------------------------------------------------------------- conversions


def _four(values: Sequence[float], what: str) -> BoxTuple:
    """Four real numbers as floats, or ``box_malformed``. Every conversion starts here."""
    if isinstance(values, str | bytes | bytearray | Mapping) or not hasattr(values, "__len__"):
        raise BoxError(
            "box_malformed", f"{what} must be a list of 4 numbers, got {type(values).__name__}"
        )
    if len(values) != 4:
        raise BoxError("box_malformed", f"{what} must have 4 numbers, got {len(values)}")
    a, b, c, d = (_coordinate(v, i, what) for i, v in enumerate(values))
    return a, b, c, d


def _coordinate(v: object, index: int, what: str) -> float:
    """One coordinate as a float. ``float()`` alone would accept ``"12.5"`` and ``True``."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real):  # np.bool_ is not Real
        shown = safe_detail(repr(v), 40) if isinstance(v, str) else type(v).__name__
        raise BoxError("box_malformed", f"{what}: coordinate {index} is not a number: {shown}")
    try:
        return float(v)
    except OverflowError:  # an int beyond the float range, e.g. 10**400
        raise BoxError(
            "box_malformed", f"{what}: coordinate {index} is too large for a float"
        ) from None


def pixel_xyxy(values: Sequence[float]) -> BoxTuple:
    """A source's pixel xyxy box as four floats; ``box_malformed`` if it is not four real
    numbers. No geometry is checked here (that is :func:`validate_pixel_box`)."""
    return _four(values, "box xyxy")


def coco_xywh_to_xyxy(xywh: Sequence[float]) -> BoxTuple:
    """COCO ``[x, y, w, h]`` pixels -> pixel xyxy."""
    x, y, w, h = _four(xywh, "COCO box [x, y, w, h]")
    return x, y, x + w, y + h


def xyxy_to_coco_xywh(xyxy: Sequence[float]) -> BoxTuple:
    """Pixel xyxy -> COCO ``[x, y, w, h]`` pixels."""
    x1, y1, x2, y2 = _four(xyxy, "box xyxy")
    return x1, y1, x2 - x1, y2 - y1


def normalized_to_pixel(xyxy_norm: Sequence[float], width: float, height: float) -> BoxTuple:
    """Normalized xyxy in [0, 1] -> pixel xyxy. Not clamped: a value outside [0, 1] gives a
    pixel outside the image, for :func:`validate_pixel_box` to judge; use
    :func:`clamp_normalized` first for float noise at the border."""
    x1, y1, x2, y2 = _four(xyxy_norm, "normalized box xyxy")
    return x1 * width, y1 * height, x2 * width, y2 * height


def pixel_to_normalized(xyxy: Sequence[float], width: float, height: float) -> BoxTuple:
    """Pixel xyxy -> normalized xyxy (not clipped). Same float division as TiO's NumPy code."""
    x1, y1, x2, y2 = _four(xyxy, "box xyxy")
    return x1 / width, y1 / height, x2 / width, y2 / height


def openimages_to_pixel(
    x_min: float, x_max: float, y_min: float, y_max: float, width: float, height: float
) -> BoxTuple:
    """OpenImages ``XMin, XMax, YMin, YMax`` (normalized, that order) -> pixel xyxy."""
    return normalized_to_pixel((x_min, y_min, x_max, y_max), width, height)


def looks_normalized(xyxy: Sequence[float]) -> bool:
    """True when every coordinate is within [0, 1].

    Superseded by :func:`classify_box_convention` (which tolerates float noise at the
    border and rejects the ambiguous boxes); kept until the InViG adapter has switched.
    """
    return all(0.0 <= v <= 1.0 for v in _four(xyxy, "box xyxy"))


def classify_box_convention(
    xyxy: Sequence[float], *, tolerance: float = DEFAULT_NORMALIZED_TOLERANCE
) -> Convention:
    """Whether an unlabelled box is normalized or pixel xyxy, for sources that do not say
    (InViG hub); ``box_convention_ambiguous`` when no answer is safe.

    * every coordinate within ``[-tolerance, 1 + tolerance]``: normalized (a pixel box
      that small would cover at most one pixel, which no annotation does);
    * otherwise, no coordinate above 2.0: ambiguous. As pixels the box is at most 2x2 px
      (no annotation); as normalized it lies outside the image (a wrong box). E.g.
      ``[0.1, 0.2, 1.0111, 0.9]`` or a negative normalized value ``[-0.3, 0.1, 0.5, 0.9]``;
    * otherwise: pixel.

    A box with a NaN or infinite coordinate is returned as ``"pixel"`` so that
    :func:`validate_pixel_box` reports it as ``box_nan``, like any other NaN box.
    Convert a normalized box with ``normalized_to_pixel(clamp_normalized(box), w, h)``
    (or :func:`unlabelled_box_to_pixel`, which does both steps).
    """
    box = _four(xyxy, "box xyxy")
    if not all(math.isfinite(v) for v in box):
        return "pixel"
    if all(-tolerance <= v <= 1 + tolerance for v in box):
        return "normalized"
    if max(box) <= AMBIGUOUS_MAX_COORD:
        raise BoxError(
            "box_convention_ambiguous",
            f"box {list(box)} is neither normalized (a coordinate is outside [0, 1]) nor "
            f"plausibly pixels (no coordinate above {AMBIGUOUS_MAX_COORD:g})",
        )
    return "pixel"


def clamp_normalized(
    xyxy_norm: Sequence[float], *, tolerance: float = DEFAULT_NORMALIZED_TOLERANCE
) -> BoxTuple:
    """Normalized xyxy with float noise at the border removed: values within ``tolerance``
    outside [0, 1] are clamped to [0, 1] (so ``1.0004`` is the right border, not a pixel
    beyond it). A finite value farther out is ``box_outside_image``; NaN and infinities
    pass through unchanged for :func:`validate_pixel_box` to report as ``box_nan``."""
    box = _four(xyxy_norm, "normalized box xyxy")
    for v in box:
        if math.isfinite(v) and not -tolerance <= v <= 1 + tolerance:
            raise BoxError(
                "box_outside_image",
                f"normalized box {list(box)} lies outside [0, 1] by more than {tolerance:g}",
            )
    a, b, c, d = (min(max(v, 0.0), 1.0) if math.isfinite(v) else v for v in box)
    return a, b, c, d


def unlabelled_box_to_pixel(
    xyxy: Sequence[float],
    width: float,
    height: float,
    *,
    tolerance: float = DEFAULT_NORMALIZED_TOLERANCE,
) -> tuple[Convention, BoxTuple]:
    """A box of unknown convention -> (its convention, pixel xyxy): classified by
    :func:`classify_box_convention`, clamped and scaled when normalized. The convention is
    returned for the caller's ``bbox_convention/*`` counter."""
    convention = classify_box_convention(xyxy, tolerance=tolerance)
    if convention == "normalized":
        norm = clamp_normalized(xyxy, tolerance=tolerance)
        return convention, normalized_to_pixel(norm, width, height)
    return convention, _four(xyxy, "box xyxy")


# --------------------------------------------------------------------------- validation


def validate_pixel_box(
    xyxy: Sequence[float],
    width: float,
    height: float,
    *,
    tolerance_px: float = DEFAULT_BORDER_TOLERANCE_PX,
) -> BoxTuple:
    """Return the box as floats, or raise :class:`BoxError` saying what is wrong.

    Checks, in this order (the first failure is the reason): NaN/inf, inverted corners,
    zero area, outside the image (beyond ``tolerance_px``).
    """
    box = _four(xyxy, "box xyxy")
    x1, y1, x2, y2 = box
    if not all(math.isfinite(v) for v in box):
        raise BoxError("box_nan", f"box has a NaN or infinite coordinate: {list(box)}")
    if not (width > 0 and height > 0):
        raise BoxError("image_size_invalid", f"image size must be positive, got {width}x{height}")
    if x2 < x1 or y2 < y1:
        raise BoxError(
            "box_inverted", f"box corners are inverted (x2 < x1 or y2 < y1): {list(box)}"
        )
    if x2 == x1 or y2 == y1:
        raise BoxError("box_zero_area", f"box has zero area: {list(box)}")
    if (
        x1 < -tolerance_px
        or y1 < -tolerance_px
        or x2 > width + tolerance_px
        or y2 > height + tolerance_px
    ):
        raise BoxError(
            "box_outside_image",
            f"box {list(box)} lies outside the {width:g}x{height:g} image",
        )
    return box


# --------------------------------------------------------------------------- EXIF orientation


def _check_orientation(orientation: int) -> None:
    valid = isinstance(orientation, numbers.Integral) and not isinstance(orientation, bool)
    if not valid or not 1 <= orientation <= 8:
        raise ValueError(f"EXIF orientation must be an int in 1..8, got {orientation!r}")


def oriented_size(width: int, height: int, orientation: int) -> tuple[int, int]:
    """(width, height) in pixels of a stored ``width`` x ``height`` image once its EXIF
    ``orientation`` is applied: swapped for 5..8 (the quarter turns and the transposes)."""
    _check_orientation(orientation)
    return (height, width) if orientation in _SWAPPING_ORIENTATIONS else (width, height)


def orient_box(xyxy: Sequence[float], width: float, height: float, orientation: int) -> BoxTuple:
    """Pixel xyxy on the stored ``width`` x ``height`` image -> pixel xyxy of the same
    region after the EXIF ``orientation`` is applied (``PIL.ImageOps.exif_transpose``).

    Pillow's transpose per orientation, with ``W, H`` the stored size and a point
    ``(x, y)`` in continuous pixel coordinates (corners, not pixel centres, so integer
    boxes map to integer boxes exactly):

    ===  =============================  ==================
    1    none                           ``(x, y)``
    2    FLIP_LEFT_RIGHT (mirror)       ``(W - x, y)``
    3    ROTATE_180                     ``(W - x, H - y)``
    4    FLIP_TOP_BOTTOM                ``(x, H - y)``
    5    TRANSPOSE                      ``(y, x)``
    6    ROTATE_270 (90° clockwise)     ``(H - y, x)``
    7    TRANSVERSE                     ``(H - y, W - x)``
    8    ROTATE_90 (90° anticlockwise)  ``(y, W - x)``
    ===  =============================  ==================

    The corners are re-sorted so the result is again (upper-left, bottom-right).
    """
    _check_orientation(orientation)
    x1, y1, x2, y2 = _four(xyxy, "box xyxy")
    w, h = width, height
    if orientation == 1:
        return x1, y1, x2, y2
    if orientation == 2:
        return w - x2, y1, w - x1, y2
    if orientation == 3:
        return w - x2, h - y2, w - x1, h - y1
    if orientation == 4:
        return x1, h - y2, x2, h - y1
    if orientation == 5:
        return y1, x1, y2, x2
    if orientation == 6:
        return h - y2, x1, h - y1, x2
    if orientation == 7:
        return h - y2, w - x2, h - y1, w - x1
    return y1, w - x2, y2, w - x1  # 8


def scale_box(xyxy: Sequence[float], size: tuple[int, int], to_size: tuple[int, int]) -> BoxTuple:
    """Pixel xyxy on a ``size`` (w, h) image -> pixel xyxy of the same region on the image
    resized to ``to_size``: x scales by w'/w and y by h'/h (continuous corner coordinates,
    so a box touching the border still does). The same size returns the box unchanged.
    The location tokens are normalized, so they do not change; only the pixel box that
    describes the stored image does."""
    x1, y1, x2, y2 = _four(xyxy, "box xyxy")
    if tuple(size) == tuple(to_size):
        return x1, y1, x2, y2
    sx, sy = to_size[0] / size[0], to_size[1] / size[1]
    return x1 * sx, y1 * sy, x2 * sx, y2 * sy


# --------------------------------------------------------------------------- encoding


def quantize(v: float) -> int:
    """One normalized coordinate -> its bin (TiO §1: clip, then ``int(round(v * 999))``)."""
    clipped = min(max(v, CLIP_LOW), CLIP_HIGH)
    return round(clipped * (NUM_BINS - 1))  # Python rounds half to even, like NumPy


def normalized_to_bins(xyxy_norm: Sequence[float]) -> Bins:
    """Normalized xyxy -> bins."""
    a, b, c, d = _four(xyxy_norm, "normalized box xyxy")
    return quantize(a), quantize(b), quantize(c), quantize(d)


def box_to_bins(xyxy: Sequence[float], width: float, height: float) -> Bins:
    """Pixel xyxy -> bins."""
    return normalized_to_bins(pixel_to_normalized(xyxy, width, height))


def bins_to_tokens(bins: Sequence[int]) -> str:
    """Bins -> ``"<bin_a> <bin_b> <bin_c> <bin_d>"``."""
    if len(bins) != 4 or not all(type(b) is int and 0 <= b < NUM_BINS for b in bins):
        raise ValueError(f"bins must be four ints in 0..{NUM_BINS - 1}, got {bins!r}")
    return " ".join(f"<bin_{b}>" for b in bins)


def check_box_renders(xyxy: Sequence[float], width: float, height: float) -> Bins:
    """The bins of a validated pixel box; ``box_degenerate`` when they describe no region.

    Quantization (and TiO's clip to [0.001, 0.999]) can give x1 and x2, or y1 and y2, the
    same bin: a box narrower than about a thousandth of the image, or one squeezed against
    the border by the clip. Its location tokens would be a zero-width region.
    """
    bins = box_to_bins(xyxy, width, height)
    x1, y1, x2, y2 = bins
    if x2 <= x1 or y2 <= y1:
        raise BoxError(
            "box_degenerate",
            f"box {list(_four(xyxy, 'box xyxy'))} on the {width:g}x{height:g} image quantizes "
            f"to bins {list(bins)}: x1 and x2 (or y1 and y2) share a bin, so its tokens "
            "describe no region",
        )
    return bins


def box_to_tokens(xyxy: Sequence[float], width: float, height: float) -> str:
    """Pixel xyxy on a ``width`` x ``height`` image -> TiO location tokens.

    >>> box_to_tokens((0, 12, 30, 40), 100, 100)
    '<bin_1> <bin_120> <bin_300> <bin_400>'
    """
    return bins_to_tokens(box_to_bins(xyxy, width, height))


def region_text(tokens: str) -> str:
    """A region as TiO writes it in text: ``"region: <bin_..> x4"``."""
    return f"region: {tokens}"


# --------------------------------------------------------------------------- decoding


def parse_tokens(text: str, *, strict: bool = True) -> list[Bins]:
    """Location tokens -> a list of boxes as bins.

    strict: the text must be exactly one or more ``[region: ]<bin_a> <bin_b> <bin_c> <bin_d>``
    groups separated by whitespace or newlines (``- `` list markers allowed, as in the
    OpenImages detection targets), every bin in ``0..999``; anything else raises
    :class:`TokenParseError`.

    lenient (``strict=False``): TiO's reader: every ``<bin_N>`` anywhere in the text, grouped
    by four, an incomplete trailing group ignored, bins clamped to ``0..999``.
    """
    if not strict:
        values = [min(int(v), NUM_BINS - 1) for v in _TOKEN_RE.findall(text)]
        n = len(values) // 4 * 4
        return [(values[i], values[i + 1], values[i + 2], values[i + 3]) for i in range(0, n, 4)]

    boxes: list[Bins] = []
    pos = 0
    rest = text.strip()
    if not rest:
        raise TokenParseError("no location tokens in an empty string")
    while True:
        m = _STRICT_RE.match(rest, pos)
        if m is None:
            raise TokenParseError(
                f"not a location-token group at offset {pos}: {rest[pos : pos + 40]!r}"
            )
        bins = tuple(int(g) for g in m.groups())
        if any(b >= NUM_BINS for b in bins):
            raise TokenParseError(f"bin out of range 0..{NUM_BINS - 1}: {m.group(0)!r}")
        boxes.append(bins)  # type: ignore[arg-type]
        pos = m.end()
        if pos == len(rest):
            return boxes
        sep = _STRICT_SEP_RE.match(rest, pos)
        if sep is None:
            raise TokenParseError(
                f"location-token groups must be separated by spaces or newlines, at offset {pos}: "
                f"{rest[pos : pos + 40]!r}"
            )
        pos = sep.end()


def bins_to_normalized(bins: Sequence[int], *, decoder: Decoder = "exact") -> BoxTuple:
    """Bins -> normalized xyxy.

    ``exact``: ``bin / 999``, the inverse of :func:`quantize` (decode then encode is the
    identity on the encoder's bins 1..998). ``tio``: ``bin / 1000`` clipped to [0.001, 0.999],
    TiO's own decoder, which can move a bin by one on re-encoding.
    """
    if decoder == "exact":
        a, b, c, d = (v / (NUM_BINS - 1) for v in bins)
    elif decoder == "tio":
        a, b, c, d = (min(max(v / NUM_BINS, CLIP_LOW), CLIP_HIGH) for v in bins)
    else:  # pragma: no cover - guarded by the Literal type
        raise ValueError(f"unknown decoder {decoder!r}")
    return a, b, c, d


def tokens_to_box(
    text: str, width: float, height: float, *, strict: bool = True, decoder: Decoder = "exact"
) -> BoxTuple:
    """The single region in ``text`` -> pixel xyxy. Raises if there is not exactly one."""
    boxes = parse_tokens(text, strict=strict)
    if len(boxes) != 1:
        raise TokenParseError(f"expected exactly one region, found {len(boxes)} in {text!r}")
    return normalized_to_pixel(bins_to_normalized(boxes[0], decoder=decoder), width, height)


# --------------------------------------------------------------------------- box languages
#
# Other grounding models write boxes differently: their bin count, rounding, axis order
# and the image the numbers refer to all differ. Each `BoxFormat` below is one model's
# language, written from that model's published processing code (cited in `source`; the
# rule is re-implemented from reading it, nothing is copied). `tio-data export`
# (tio_data/tools/box_language.py) rewrites a build's location tokens in one of them.
#
# Every encoder takes a pixel xyxy box on the image as stored (`width` x `height`) and
# does its arithmetic in Python floats (float64). The references run in the dtype of
# their tensors (float32 for the torch/TF ones), which can put a coordinate lying within
# about 1e-7 of a bin edge in the neighbouring bin; nowhere else do they differ.

BoxEncoder = Callable[[BoxTuple, int, int], str]
BoxDecoder = Callable[[str, int, int], list[BoxTuple]]
ErrorBound = Callable[[int, int], tuple[float, float]]


@dataclass(frozen=True)
class BoxFormat:
    """One model's box language: how a pixel xyxy box on a ``width`` x ``height`` image is
    written in that model's text (:meth:`encode`) and read back (:meth:`decode`).

    The descriptive fields are what the README's table shows: ``example`` the token form,
    ``units`` what a number counts, ``axis_order``, ``rounding`` (and clamping), ``frame``
    the image the numbers refer to, ``source`` the published file the rule comes from.
    """

    name: str
    example: str
    units: str
    axis_order: str
    rounding: str
    frame: str
    source: str
    encoder: BoxEncoder = field(repr=False)
    decoder: BoxDecoder = field(repr=False)
    bound: ErrorBound = field(repr=False)

    def encode(self, box_xyxy_pixels: Sequence[float], width: int, height: int) -> str:
        """Pixel xyxy -> this language. Boxes overshooting the border (within the 1 px a
        build tolerates) are clamped by the format's own rule; NaN is ``box_nan``."""
        _check_frame(width, height)
        box = _four(box_xyxy_pixels, "box xyxy")
        if not all(math.isfinite(v) for v in box):
            raise BoxError("box_nan", f"box has a NaN or infinite coordinate: {list(box)}")
        return self.encoder(box, width, height)

    def decode(self, text: str, width: int, height: int) -> list[BoxTuple]:
        """Every box written in this language in ``text``, in order, as pixel xyxy floats
        on the ``width`` x ``height`` image; text around the boxes is ignored, a number out
        of the format's range is a :class:`TokenParseError`."""
        _check_frame(width, height)
        return self.decoder(text, width, height)

    def error_bound(self, width: int, height: int) -> tuple[float, float]:
        """The largest ``|decode(encode(b)) - b|`` in pixels, (along x, along y), for a box
        inside the image: the format's quantization (and its clamping at the border)."""
        _check_frame(width, height)
        return self.bound(width, height)


def _check_frame(width: int, height: int) -> None:
    for v in (width, height):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v <= 0:
            raise ValueError(f"image size must be positive integers, got {width!r}x{height!r}")


def _clamp(v: float, lo: float, hi: float) -> float:
    return min(max(v, lo), hi)


def _numbers(match: re.Match[str], high: float, what: str) -> list[int]:
    """The integer groups of a decoded box, each in ``0..high``."""
    values = [int(g) for g in match.groups()]
    if any(v > high for v in values):
        raise TokenParseError(f"{what}: a value is out of range 0..{high:g}: {match.group(0)!r}")
    return values


# ---- tio: TiO's own location tokens (spec §1; the functions above)


def _tio_encode(box: BoxTuple, width: int, height: int) -> str:
    return box_to_tokens(box, width, height)


_TIO_BOX_RE = re.compile(r"<bin_(\d+)> <bin_(\d+)> <bin_(\d+)> <bin_(\d+)>")


def _tio_decode(text: str, width: int, height: int) -> list[BoxTuple]:
    return [
        normalized_to_pixel(bins_to_normalized(_numbers(m, NUM_BINS - 1, "tio")), width, height)
        for m in _TIO_BOX_RE.finditer(text)
    ]


# ---- qwen-vl: <box>(x1,y1),(x2,y2)</box>, integers normalized to [0, 1000)
#
# Qwen-VL's tokenizer writes a box given as integers with "%d" (tokenization_qwen.py,
# from_list_format) and reads it back as v / 1000 * side (draw_bbox_on_latest_picture);
# its README says the values are "normalized ... in the range [0, 1000)". The rule that
# produced its training numbers is in no published code: this codec takes the one that
# fits both, floor(v / side * 1000) (what "%d" does to the scaled float) clamped to 999.
# Its RefCOCO evaluation (eval_mm/evaluate_grounding.py) divides by 999 instead.


def _qwen_vl_unit(v: float, side: int) -> int:
    return int(_clamp(math.floor(v / side * 1000), 0, 999))


def _qwen_vl_encode(box: BoxTuple, width: int, height: int) -> str:
    x1, y1, x2, y2 = box
    a, b = _qwen_vl_unit(x1, width), _qwen_vl_unit(y1, height)
    c, d = _qwen_vl_unit(x2, width), _qwen_vl_unit(y2, height)
    return f"<box>({a},{b}),({c},{d})</box>"


_QWEN_VL_BOX_RE = re.compile(r"<box>\((\d+),(\d+)\),\((\d+),(\d+)\)</box>")


def _qwen_vl_decode(text: str, width: int, height: int) -> list[BoxTuple]:
    out = []
    for m in _QWEN_VL_BOX_RE.finditer(text):
        a, b, c, d = _numbers(m, 1000, "qwen-vl")
        out.append((a / 1000 * width, b / 1000 * height, c / 1000 * width, d / 1000 * height))
    return out


# ---- qwen2.5-vl: absolute pixels of the image as Qwen2.5-VL's processor resizes it


QWEN25VL_FACTOR = 28  # 14 px patches, merged 2 x 2
QWEN25VL_MIN_PIXELS = 56 * 56
QWEN25VL_MAX_PIXELS = 14 * 14 * 4 * 1280  # process_bbox.ipynb's default (1280 merged patches)
QWEN25VL_MAX_RATIO = 200


def qwen25vl_frame(
    width: int,
    height: int,
    *,
    factor: int = QWEN25VL_FACTOR,
    min_pixels: int = QWEN25VL_MIN_PIXELS,
    max_pixels: int = QWEN25VL_MAX_PIXELS,
) -> tuple[int, int]:
    """(width, height) in pixels of a ``width`` x ``height`` image after Qwen2.5-VL's
    ``smart_resize``: both sides multiples of ``factor`` (rounded half to even), scaled
    into ``[min_pixels, max_pixels]`` keeping the aspect ratio. A side below ``factor``
    becomes ``factor`` (qwen-vl-utils; process_bbox.ipynb's copy raises there instead)."""
    _check_frame(width, height)
    if max(width, height) / min(width, height) > QWEN25VL_MAX_RATIO:
        raise BoxError(
            "box_frame_invalid",
            f"qwen2.5-vl: aspect ratio of {width}x{height} is above {QWEN25VL_MAX_RATIO}",
        )
    h_bar = max(factor, round(height / factor) * factor)
    w_bar = max(factor, round(width / factor) * factor)
    if h_bar * w_bar > max_pixels:
        beta = math.sqrt(height * width / max_pixels)
        h_bar = math.floor(height / beta / factor) * factor
        w_bar = math.floor(width / beta / factor) * factor
    elif h_bar * w_bar < min_pixels:
        beta = math.sqrt(min_pixels / (height * width))
        h_bar = math.ceil(height * beta / factor) * factor
        w_bar = math.ceil(width * beta / factor) * factor
    return w_bar, h_bar


def _qwen25vl_codec(min_pixels: int, max_pixels: int) -> tuple[BoxEncoder, BoxDecoder, ErrorBound]:
    def frame(width: int, height: int) -> tuple[int, int]:
        return qwen25vl_frame(width, height, min_pixels=min_pixels, max_pixels=max_pixels)

    def encode(box: BoxTuple, width: int, height: int) -> str:
        rw, rh = frame(width, height)
        sx, sy = rw / width, rh / height
        x1, y1, x2, y2 = box
        a = int(_clamp(round(x1 * sx), 0, rw - 1))
        b = int(_clamp(round(y1 * sy), 0, rh - 1))
        c = int(_clamp(round(x2 * sx), 0, rw - 1))
        d = int(_clamp(round(y2 * sy), 0, rh - 1))
        return f"[{a}, {b}, {c}, {d}]"

    def decode(text: str, width: int, height: int) -> list[BoxTuple]:
        rw, rh = frame(width, height)
        sx, sy = rw / width, rh / height
        out = []
        for m in _BRACKET_INTS_RE.finditer(text):
            a, b, c, d = _numbers(m, max(rw, rh), "qwen2.5-vl")
            out.append((a / sx, b / sy, c / sx, d / sy))
        return out

    def bound(width: int, height: int) -> tuple[float, float]:
        rw, rh = frame(width, height)  # half a resized pixel; a whole one at the far border
        return width / rw, height / rh

    return encode, decode, bound


_BRACKET_INTS_RE = re.compile(r"\[(\d+), (\d+), (\d+), (\d+)\]")


# ---- florence2: <loc_x1><loc_y1><loc_x2><loc_y2>, 1000 bins per side, floor


def _florence2_bin(v: float, side: int) -> int:
    return int(_clamp(math.floor(v / (side / 1000)), 0, 999))


def _florence2_encode(box: BoxTuple, width: int, height: int) -> str:
    x1, y1, x2, y2 = box
    bins = (
        _florence2_bin(x1, width),
        _florence2_bin(y1, height),
        _florence2_bin(x2, width),
        _florence2_bin(y2, height),
    )
    return "".join(f"<loc_{b}>" for b in bins)


_FLORENCE2_BOX_RE = re.compile(r"<loc_(\d+)><loc_(\d+)><loc_(\d+)><loc_(\d+)>")


def _florence2_decode(text: str, width: int, height: int) -> list[BoxTuple]:
    pw, ph = width / 1000, height / 1000
    out = []
    for m in _FLORENCE2_BOX_RE.finditer(text):
        a, b, c, d = _numbers(m, 999, "florence2")
        out.append(((a + 0.5) * pw, (b + 0.5) * ph, (c + 0.5) * pw, (d + 0.5) * ph))
    return out


# ---- kosmos2: <object><patch_index_UL><patch_index_LR></object>, a 32 x 32 grid

KOSMOS2_PATCHES_PER_SIDE = 32


def _kosmos2_encode(box: BoxTuple, width: int, height: int) -> str:
    n = KOSMOS2_PATCHES_PER_SIDE
    # Normalized and clamped to [0, 1] (the reference takes normalized boxes inside the
    # image; the clamp keeps a box overshooting the border by float noise on the grid).
    x1, y1, x2, y2 = (
        _clamp(box[0] / width, 0.0, 1.0),
        _clamp(box[1] / height, 0.0, 1.0),
        _clamp(box[2] / width, 0.0, 1.0),
        _clamp(box[3] / height, 0.0, 1.0),
    )
    ul_x, ul_y = min(math.floor(x1 * n), n - 1), min(math.floor(y1 * n), n - 1)
    lr_x, lr_y = max(math.ceil(x2 * n - 1), 0), max(math.ceil(y2 * n - 1), 0)
    ul, lr = ul_y * n + ul_x, lr_y * n + lr_x
    return f"<object><patch_index_{ul:04d}><patch_index_{lr:04d}></object>"


_KOSMOS2_OBJECT_RE = re.compile(
    r"<object>((?:<patch_index_\d+><patch_index_\d+></delimiter_of_multi_objects/>)*"
    r"<patch_index_\d+><patch_index_\d+>)</object>"
)
_KOSMOS2_PAIR_RE = re.compile(r"<patch_index_(\d+)><patch_index_(\d+)>")


def _kosmos2_corners(ul: int, lr: int) -> BoxTuple:
    """A pair of patch indices -> normalized xyxy: the cells' centres, or the cells' outer
    edges when both corners share a row or a column (the reference's decoder)."""
    n = KOSMOS2_PATCHES_PER_SIDE
    cell = 1.0 / n
    ul_x, ul_y, lr_x, lr_y = ul % n, ul // n, lr % n, lr // n
    if ul == lr or ul_x == lr_x or ul_y == lr_y:
        return ul_x * cell, ul_y * cell, lr_x * cell + cell, lr_y * cell + cell
    half = cell / 2
    return ul_x * cell + half, ul_y * cell + half, lr_x * cell + half, lr_y * cell + half


def _kosmos2_decode(text: str, width: int, height: int) -> list[BoxTuple]:
    out = []
    for obj in _KOSMOS2_OBJECT_RE.finditer(text):
        for m in _KOSMOS2_PAIR_RE.finditer(obj.group(1)):
            ul, lr = _numbers(m, KOSMOS2_PATCHES_PER_SIDE**2 - 1, "kosmos2")
            out.append(normalized_to_pixel(_kosmos2_corners(ul, lr), width, height))
    return out


# ---- paligemma: <locY1><locX1><locY2><locX2>, 1024 tokens, y first


def _paligemma_bin(v: float, side: int) -> int:
    return int(_clamp(round(v / side * 1023), 0, 1023))


def _paligemma_encode(box: BoxTuple, width: int, height: int) -> str:
    x1, y1, x2, y2 = box
    bins = (
        _paligemma_bin(y1, height),
        _paligemma_bin(x1, width),
        _paligemma_bin(y2, height),
        _paligemma_bin(x2, width),
    )
    return "".join(f"<loc{b:04d}>" for b in bins)


_PALIGEMMA_BOX_RE = re.compile(r"<loc(\d{4})><loc(\d{4})><loc(\d{4})><loc(\d{4})>")


def _paligemma_decode(text: str, width: int, height: int) -> list[BoxTuple]:
    out = []
    for m in _PALIGEMMA_BOX_RE.finditer(text):
        ya, xa, yb, xb = _numbers(m, 1023, "paligemma")
        out.append((xa / 1023 * width, ya / 1023 * height, xb / 1023 * width, yb / 1023 * height))
    return out


# ---- shikra: [x1,y1,x2,y2], 3-decimal floats on the image padded to a square


def _shikra_square(width: int, height: int) -> tuple[int, int, int]:
    """Shikra's ``Expand2square`` frame: (side, x offset, y offset) in pixels. The image is
    pasted into a ``max(w, h)`` square at an offset of ``(max - min) // 2`` on its short
    axis, and its boxes move with it."""
    side = max(width, height)
    return side, (side - width) // 2, (side - height) // 2


def _shikra_encode(box: BoxTuple, width: int, height: int) -> str:
    side, dx, dy = _shikra_square(width, height)
    x1, y1, x2, y2 = box
    shifted = (x1 + dx, y1 + dy, x2 + dx, y2 + dy)
    return "[" + ",".join(f"{round(_clamp(v / side, 0.0, 1.0), 3):.3f}" for v in shifted) + "]"


_SHIKRA_NUM = r"(\d(?:\.\d*)?)"
_SHIKRA_BOX_RE = re.compile(rf"\[{_SHIKRA_NUM},{_SHIKRA_NUM},{_SHIKRA_NUM},{_SHIKRA_NUM}\]")


def _shikra_decode(text: str, width: int, height: int) -> list[BoxTuple]:
    side, dx, dy = _shikra_square(width, height)
    out = []
    for m in _SHIKRA_BOX_RE.finditer(text):
        a, b, c, d = (float(g) for g in m.groups())
        if max(a, b, c, d) > 1.0:
            raise TokenParseError(f"shikra: a value is out of range 0..1: {m.group(0)!r}")
        out.append((a * side - dx, b * side - dy, c * side - dx, d * side - dy))
    return out


# ---- ferret: [x1, y1, x2, y2], integers on a 1000 x 1000 grid, truncated


def _ferret_unit(v: float, side: int) -> int:
    ratio = 1000 * 1.0 / side
    return int(_clamp(v, 0, side - 1) * ratio)  # int() truncates: v >= 0 here


def _ferret_encode(box: BoxTuple, width: int, height: int) -> str:
    x1, y1, x2, y2 = box
    a, b = _ferret_unit(x1, width), _ferret_unit(y1, height)
    c, d = _ferret_unit(x2, width), _ferret_unit(y2, height)
    return f"[{a}, {b}, {c}, {d}]"


def _ferret_decode(text: str, width: int, height: int) -> list[BoxTuple]:
    rw, rh = width * 1.0 / 1000, height * 1.0 / 1000
    out = []
    for m in _BRACKET_INTS_RE.finditer(text):
        a, b, c, d = _numbers(m, 1000, "ferret")
        out.append((a * rw, b * rh, c * rw, d * rh))
    return out


# ---- the registry


def _sides(k: float) -> ErrorBound:
    """An error bound of ``k`` times each side."""
    return lambda width, height: (width * k, height * k)


def qwen25vl_format(
    *, min_pixels: int = QWEN25VL_MIN_PIXELS, max_pixels: int = QWEN25VL_MAX_PIXELS
) -> BoxFormat:
    """The qwen2.5-vl language for a processor configured with ``min_pixels`` /
    ``max_pixels`` (the frame the absolute coordinates refer to depends on them)."""
    encode, decode, bound = _qwen25vl_codec(min_pixels, max_pixels)
    return BoxFormat(
        name="qwen2.5-vl",
        example="[x1, y1, x2, y2]  (the bbox_2d value)",
        units=f"pixels of the smart_resize frame (factor 28, {min_pixels}..{max_pixels} px)",
        axis_order="x1, y1, x2, y2",
        rounding="round half to even, clamped to [0, side - 1]",
        frame="the image as Qwen2.5-VL's processor resizes it (qwen25vl_frame)",
        source="QwenLM/Qwen3-VL (ex Qwen2.5-VL) qwen-vl-finetune/tools/process_bbox.ipynb "
        "@271ad065 (convert_to_qwen25vl_format, smart_resize) and "
        "qwen-vl-utils/src/qwen_vl_utils/vision_process.py @c15045f8",
        encoder=encode,
        decoder=decode,
        bound=bound,
    )


BOX_FORMATS: dict[str, BoxFormat] = {
    f.name: f
    for f in (
        BoxFormat(
            name="tio",
            example="<bin_x1> <bin_y1> <bin_x2> <bin_y2>",
            units="1000 bins of the side (0..999; the clip writes 1..998)",
            axis_order="x1, y1, x2, y2",
            rounding="clip to [0.001, 0.999], round(v * 999) half to even",
            frame="the stored image",
            source="TiO prompt spec §1 (shared/spec/tio-prompts.md); decoded as bin / 999",
            encoder=_tio_encode,
            decoder=_tio_decode,
            bound=_sides(1 / (NUM_BINS - 1)),  # half a bin; a whole one where the clip acts
        ),
        BoxFormat(
            name="qwen-vl",
            example="<box>(x1,y1),(x2,y2)</box>",
            units="thousandths of the side, integers in [0, 1000)",
            axis_order="x1, y1, x2, y2",
            rounding="floor(v / side * 1000), clamped to 999; decoded v / 1000 * side",
            frame="the original image",
            source="Qwen/Qwen-VL-Chat tokenization_qwen.py (from_list_format, "
            "draw_bbox_on_latest_picture; copy x1ngzai/Qwen-VL-Chat-Int4 @1cd721a2) and "
            "QwenLM/Qwen-VL README.md @aa00ed04 ('[0, 1000)'); the encoder's rounding is "
            "in no published code",
            encoder=_qwen_vl_encode,
            decoder=_qwen_vl_decode,
            bound=_sides(1 / 1000),
        ),
        qwen25vl_format(),
        BoxFormat(
            name="florence2",
            example="<loc_x1><loc_y1><loc_x2><loc_y2>",
            units="1000 bins of the side (0..999)",
            axis_order="x1, y1, x2, y2",
            rounding="floor(v / (side / 1000)), clamped to 999; decoded at the bin centre",
            frame="the original image",
            source="huggingface/transformers src/transformers/models/florence2/"
            "processing_florence2.py @06053b84 (Florence2PostProcessor.quantize/dequantize)",
            encoder=_florence2_encode,
            decoder=_florence2_decode,
            bound=_sides(1 / 2000),
        ),
        BoxFormat(
            name="kosmos2",
            example="<object><patch_index_UL><patch_index_LR></object>",
            units="cells of a 32 x 32 grid; index = row * 32 + column (0000..1023)",
            axis_order="upper-left cell, lower-right cell",
            rounding="UL floor(v * 32), LR ceil(v * 32 - 1); decoded at the cells' centres "
            "(outer edges when they share a row or column)",
            frame="the original image",
            source="huggingface/transformers src/transformers/models/kosmos2/"
            "processing_kosmos2.py @00ad3b0b (coordinate_to_patch_index, "
            "patch_index_to_coordinate)",
            encoder=_kosmos2_encode,
            decoder=_kosmos2_decode,
            bound=_sides(1 / KOSMOS2_PATCHES_PER_SIDE),
        ),
        BoxFormat(
            name="paligemma",
            example="<locY1><locX1><locY2><locX2>",
            units="1024 tokens <loc0000>..<loc1023> over the side",
            axis_order="y1, x1, y2, x2",
            rounding="round(v / side * 1023) half to even, clipped to [0, 1023]; "
            "decoded v / 1023 * side",
            frame="the original image",
            source="google-research/big_vision big_vision/pp/proj/paligemma/segmentation.py "
            "@11eea574 (refcoco_mask2str) and evaluators/proj/paligemma/transfers/"
            "segmentation.py @8e9b05bf",
            encoder=_paligemma_encode,
            decoder=_paligemma_decode,
            bound=_sides(1 / 2046),
        ),
        BoxFormat(
            name="shikra",
            example="[x1,y1,x2,y2]  e.g. [0.125,0.310,0.500,0.998]",
            units="fractions of the padded square's side, 3 decimals",
            axis_order="x1, y1, x2, y2",
            rounding="clamp to [0, 1], round(v, 3), written '%.3f'",
            frame="the image padded to a max(w, h) square, centred (Expand2square)",
            source="shikras/shikra mllm/dataset/utils/transform.py (norm_box_xyxy, "
            "box_xyxy_expand2square) and mllm/dataset/process_function/"
            "box_process_function.py (PlainBoxFormatter) @ff79a4ce",
            encoder=_shikra_encode,
            decoder=_shikra_decode,
            bound=lambda width, height: (max(width, height) * 5e-4,) * 2,
        ),
        BoxFormat(
            name="ferret",
            example="[x1, y1, x2, y2]",
            units="a 1000 x 1000 grid, integers 0..999",
            axis_order="x1, y1, x2, y2",
            rounding="clamp to [0, side - 1] px, int(v * 1000 / side) (truncated); "
            "decoded v * side / 1000",
            frame="the original image",
            source="apple/ml-ferret ferret/train/train.py @5fc7ff83 (regulate_box, "
            "get_bbox_coor, VOCAB_IMAGE_W) and ferret/eval/model_refcoco.py (resize_bbox)",
            encoder=_ferret_encode,
            decoder=_ferret_decode,
            bound=lambda width, height: (1 + width / 1000, 1 + height / 1000),
        ),
    )
}


def get_box_format(name: str) -> BoxFormat:
    """The registered format ``name``; an unknown name is an error listing the known ones."""
    try:
        return BOX_FORMATS[name]
    except KeyError:
        known = ", ".join(BOX_FORMATS)
        raise UnknownNameError(f"unknown box format {name!r}; known: {known}") from None
