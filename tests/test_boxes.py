"""The box codec (TiO prompt spec §1): conversions, validation, location tokens.

The encoder is compared with an independent NumPy transcription of TiO's
``bbox_to_sbbox`` formula (normalize by ``[w, h, w, h]``, ``np.clip`` to
``[1e-3, 1 - 1e-3]``, ``(v * (num_bins - 1)).round()``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image, ImageDraw, ImageOps

from tio_data.core.boxes import (
    CLIP_HIGH,
    CLIP_LOW,
    DEFAULT_BORDER_TOLERANCE_PX,
    NUM_BINS,
    BoxError,
    TokenParseError,
    bins_to_normalized,
    bins_to_tokens,
    box_to_bins,
    box_to_tokens,
    check_box_renders,
    clamp_normalized,
    classify_box_convention,
    coco_xywh_to_xyxy,
    looks_normalized,
    normalized_to_bins,
    normalized_to_pixel,
    openimages_to_pixel,
    orient_box,
    oriented_size,
    parse_tokens,
    pixel_to_normalized,
    pixel_xyxy,
    quantize,
    region_text,
    tokens_to_box,
    unlabelled_box_to_pixel,
    validate_pixel_box,
    xyxy_to_coco_xywh,
)

SETTINGS = settings(derandomize=True, deadline=None, max_examples=150)
MANY = settings(derandomize=True, deadline=None, max_examples=600)


def tio_reference_bins(bbox, w, h, num_bins=1000):
    """TiO's formula, transcribed with NumPy (np.clip + ndarray.round, half-to-even)."""
    v = np.asarray(bbox, dtype=np.float64).reshape(4) / np.asarray([w, h, w, h])
    v = np.clip(v, 1e-3, 1 - 1e-3)
    return tuple(int((v[i] * (num_bins - 1)).round()) for i in range(4))


# --------------------------------------------------------------------------- golden encoding


def test_constants():
    assert NUM_BINS == 1000
    assert CLIP_LOW == 1e-3
    assert CLIP_HIGH == 1 - 1e-3


def test_spec_example_unit_image():
    assert normalized_to_bins((0.0, 0.12, 0.3, 0.4)) == (1, 120, 300, 400)
    assert box_to_bins((0.0, 0.12, 0.3, 0.4), 1, 1) == (1, 120, 300, 400)
    assert box_to_tokens((0.0, 0.12, 0.3, 0.4), 1, 1) == "<bin_1> <bin_120> <bin_300> <bin_400>"


def test_box_to_tokens_docstring_example():
    assert box_to_tokens((0, 12, 30, 40), 100, 100) == "<bin_1> <bin_120> <bin_300> <bin_400>"


def test_scale_is_999_not_1000():
    # 0.75 * 999 = 749.25 -> 749 (x 1000 would give 750); 0.9 * 999 = 899.1 -> 899 (not 900).
    assert quantize(0.75) == 749
    assert quantize(0.9) == 899  # 899.1
    assert box_to_bins((0, 0, 75, 90), 100, 100) == (1, 1, 749, 899)


def test_non_square_image_normalizes_x_by_width_and_y_by_height():
    # x by 200, y by 50: (20/200, 10/50, 100/200, 40/50) = (0.1, 0.2, 0.5, 0.8)
    assert box_to_bins((20, 10, 100, 40), 200, 50) == (100, 200, 500, 799)
    assert tio_reference_bins((20, 10, 100, 40), 200, 50) == (100, 200, 500, 799)


@pytest.mark.parametrize(
    ("p", "q", "half", "expected"),
    [
        (1, 2, 499.5, 500),  # odd below: rounds up to even
        (1, 6, 166.5, 166),  # even below: rounds DOWN (half-up would give 167)
        (5, 6, 832.5, 832),
        (1, 18, 55.5, 56),
        (7, 18, 388.5, 388),
        (11, 18, 610.5, 610),
        (13, 18, 721.5, 722),
    ],
)
def test_half_to_even(p, q, half, expected):
    v = p / q
    assert v * 999 == half  # exactly a half in float: the rounding rule decides
    assert quantize(v) == expected
    assert expected % 2 == 0
    assert int(np.float64(v * 999).round()) == expected  # NumPy agrees
    # The same through a pixel box on a q x q image.
    assert box_to_bins((p, p, p, p), q, q) == (expected,) * 4


def test_half_to_even_pixel_box_on_6x18_image():
    # x1 = 1/6 -> 166.5 -> 166, y1 = 1/18 -> 55.5 -> 56, x2 = 5/6 -> 832.5 -> 832,
    # y2 = 7/18 -> 388.5 -> 388.  Half-up rounding would give (167, 56, 833, 389).
    assert box_to_bins((1, 1, 5, 7), 6, 18) == (166, 56, 832, 388)
    assert box_to_tokens((1, 1, 5, 7), 6, 18) == "<bin_166> <bin_56> <bin_832> <bin_388>"


@pytest.mark.parametrize(
    ("v", "expected"),
    [
        (-5.0, 1),
        (-1e-9, 1),
        (0.0, 1),
        (0.0005, 1),
        (0.001, 1),  # 0.999 -> 1
        (0.0015, 1),  # 1.4985 -> 1
        (0.002, 2),  # 1.998 -> 2
        (0.999, 998),  # 998.001 -> 998
        (1.0, 998),
        (1.5, 998),
        (math.inf, 998),
        (-math.inf, 1),
    ],
)
def test_clipping(v, expected):
    assert quantize(v) == expected


def test_clipping_keeps_bins_off_0_and_999():
    assert box_to_bins((-10, -10, 1000, 1000), 100, 100) == (1, 1, 998, 998)
    assert box_to_bins((0, 0, 100, 100), 100, 100) == (1, 1, 998, 998)


_sizes = st.one_of(
    st.integers(1, 5000),
    st.sampled_from([6, 18, 36, 54, 1998, 3996]),  # sizes where x / size * 999 hits halves
    st.floats(0.5, 5000.0, allow_nan=False, allow_infinity=False),
)


@st.composite
def pixel_boxes_and_sizes(draw):
    w = draw(_sizes)
    h = draw(_sizes)

    def coord(size):
        return draw(
            st.one_of(
                st.integers(-3, int(size) + 3),
                st.floats(-0.1 * size, 1.1 * size, allow_nan=False, allow_infinity=False),
            )
        )

    return (coord(w), coord(h), coord(w), coord(h)), w, h


@pytest.mark.slow
@MANY
@given(pixel_boxes_and_sizes())
def test_box_to_bins_matches_tio_numpy_reference(args):
    box, w, h = args
    bins = box_to_bins(box, w, h)
    assert bins == tio_reference_bins(box, w, h)
    assert all(isinstance(b, int) and 1 <= b <= 998 for b in bins)
    assert box_to_tokens(box, w, h) == " ".join(f"<bin_{b}>" for b in bins)


@SETTINGS
@given(st.lists(st.floats(-0.5, 1.5, allow_nan=False), min_size=4, max_size=4))
def test_normalized_to_bins_matches_reference_on_unit_image(v):
    assert normalized_to_bins(v) == tio_reference_bins(v, 1, 1)


# --------------------------------------------------------------------------- conversions


def test_coco_xywh_golden():
    assert coco_xywh_to_xyxy([10, 20, 30, 40]) == (10.0, 20.0, 40.0, 60.0)
    assert xyxy_to_coco_xywh((10, 20, 40, 60)) == (10.0, 20.0, 30.0, 40.0)
    assert all(isinstance(v, float) for v in coco_xywh_to_xyxy([1, 2, 3, 4]))


def test_normalized_golden():
    assert normalized_to_pixel((0.1, 0.2, 0.5, 1.0), 200, 100) == (20.0, 20.0, 100.0, 100.0)
    assert pixel_to_normalized((20, 20, 100, 100), 200, 100) == (0.1, 0.2, 0.5, 1.0)


def test_openimages_order_is_xmin_xmax_ymin_ymax():
    # XMin=0.1, XMax=0.5, YMin=0.2, YMax=0.6 on a 100 x 200 image.
    assert openimages_to_pixel(0.1, 0.5, 0.2, 0.6, 100, 200) == pytest.approx(
        (10.0, 40.0, 50.0, 120.0)
    )
    x1, y1, x2, y2 = openimages_to_pixel(0.25, 0.75, 0.0, 0.5, 400, 100)
    assert (x1, y1, x2, y2) == (100.0, 0.0, 300.0, 50.0)


def test_conversion_errors_are_box_malformed():
    for bad in ([1, 2, 3], [1, 2, 3, 4, 5], []):
        with pytest.raises(BoxError) as exc:
            coco_xywh_to_xyxy(bad)
        assert exc.value.code == "box_malformed"
    with pytest.raises(BoxError) as exc:
        pixel_to_normalized([1, 2, "x", 4], 10, 10)
    assert exc.value.code == "box_malformed"
    with pytest.raises(BoxError) as exc:
        normalized_to_bins([None, 0, 0, 0])
    assert exc.value.code == "box_malformed"


def test_looks_normalized():
    assert looks_normalized((0.0, 0.1, 1.0, 0.9))
    assert not looks_normalized((0.0, 0.1, 1.5, 0.9))
    assert not looks_normalized((-0.01, 0.1, 0.5, 0.9))
    assert not looks_normalized((10, 20, 30, 40))


_finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)
_unit = st.floats(0.0, 1.0, allow_nan=False)
_pos_size = st.floats(1.0, 1e4, allow_nan=False)


@SETTINGS
@given(st.tuples(_finite, _finite, st.floats(0, 1e4), st.floats(0, 1e4)))
def test_coco_round_trip(xywh):
    xyxy = coco_xywh_to_xyxy(xywh)
    assert xyxy[0] == xywh[0] and xyxy[1] == xywh[1]
    assert xyxy[2] >= xyxy[0] and xyxy[3] >= xyxy[1]
    assert xyxy_to_coco_xywh(xyxy) == pytest.approx(xywh, abs=1e-9, rel=1e-12)


@SETTINGS
@given(st.tuples(_finite, _finite, _finite, _finite))
def test_xyxy_coco_round_trip(xyxy):
    assert coco_xywh_to_xyxy(xyxy_to_coco_xywh(xyxy)) == pytest.approx(xyxy, abs=1e-9, rel=1e-12)


@SETTINGS
@given(st.tuples(_unit, _unit, _unit, _unit), _pos_size, _pos_size)
def test_normalized_round_trip(norm, w, h):
    pixel = normalized_to_pixel(norm, w, h)
    assert pixel_to_normalized(pixel, w, h) == pytest.approx(norm, abs=1e-12)
    assert normalized_to_pixel(pixel_to_normalized(pixel, w, h), w, h) == pytest.approx(
        pixel, abs=1e-9
    )


@SETTINGS
@given(st.tuples(_unit, _unit, _unit, _unit), _pos_size, _pos_size)
def test_openimages_round_trip(oi, w, h):
    x_min, x_max, y_min, y_max = oi
    pixel = openimages_to_pixel(x_min, x_max, y_min, y_max, w, h)
    assert pixel == normalized_to_pixel((x_min, y_min, x_max, y_max), w, h)
    nx1, ny1, nx2, ny2 = pixel_to_normalized(pixel, w, h)
    assert (nx1, nx2, ny1, ny2) == pytest.approx((x_min, x_max, y_min, y_max), abs=1e-12)


# --------------------------------------------------------------------------- validation


def _code(xyxy, w=100, h=100, **kw):
    with pytest.raises(BoxError) as exc:
        validate_pixel_box(xyxy, w, h, **kw)
    return exc.value.code


def test_validate_accepts_and_returns_floats():
    box = validate_pixel_box([1, 2, 30, 40], 100, 100)
    assert box == (1.0, 2.0, 30.0, 40.0)
    assert all(isinstance(v, float) for v in box)
    assert validate_pixel_box((0, 0, 100, 100), 100, 100) == (0.0, 0.0, 100.0, 100.0)


def test_validate_error_codes():
    assert _code((math.nan, 0, 10, 10)) == "box_nan"
    assert _code((0, 0, math.inf, 10)) == "box_nan"
    assert _code((0, -math.inf, 10, 10)) == "box_nan"
    assert _code((20, 0, 10, 10)) == "box_inverted"
    assert _code((0, 20, 10, 10)) == "box_inverted"
    assert _code((10, 0, 10, 10)) == "box_zero_area"
    assert _code((0, 10, 10, 10)) == "box_zero_area"
    assert _code((0, 0, 150, 10)) == "box_outside_image"
    assert _code((-5, 0, 10, 10)) == "box_outside_image"
    assert _code((0, 0, 10, 10), 0, 100) == "image_size_invalid"
    assert _code((0, 0, 10, 10), 100, -1) == "image_size_invalid"
    assert _code((0, 0, 10)) == "box_malformed"
    assert _code(("a", 0, 10, 10)) == "box_malformed"


def test_validate_check_order_first_failure_wins():
    # NaN before inverted; inverted before zero area; zero area before outside.
    assert _code((math.nan, 50, -10, 50)) == "box_nan"
    assert _code((30, 0, 10, 0)) == "box_inverted"
    assert _code((500, 500, 500, 600)) == "box_zero_area"
    assert _code((500, 0, 400, 10)) == "box_inverted"


def test_validate_border_tolerance():
    assert DEFAULT_BORDER_TOLERANCE_PX == 1.0
    # COCO-style overshoot by float noise / within a pixel is accepted by default.
    assert validate_pixel_box((0, 0, 100.01, 100.5), 100, 100) == (0.0, 0.0, 100.01, 100.5)
    assert validate_pixel_box((-1.0, -1.0, 101.0, 101.0), 100, 100) == (-1.0, -1.0, 101.0, 101.0)
    assert _code((0, 0, 101.01, 50)) == "box_outside_image"
    assert _code((-1.01, 0, 50, 50)) == "box_outside_image"
    assert _code((0, 0, 50, 101.5)) == "box_outside_image"
    # tolerance 0: the border is exact.
    assert validate_pixel_box((0, 0, 100, 100), 100, 100, tolerance_px=0) == (0, 0, 100, 100)
    assert _code((0, 0, 100.01, 50), tolerance_px=0) == "box_outside_image"
    assert _code((0, -0.01, 50, 50), tolerance_px=0) == "box_outside_image"
    # a wider tolerance accepts more.
    assert validate_pixel_box((-5, 0, 105, 50), 100, 100, tolerance_px=5.0) == (-5, 0, 105, 50)


def test_box_error_is_value_error_with_message():
    with pytest.raises(ValueError, match="inverted"):
        validate_pixel_box((20, 0, 10, 10), 100, 100)
    with pytest.raises(ValueError, match="outside the 100x50 image"):
        validate_pixel_box((0, 0, 10, 60), 100, 50)


# --------------------------------------------------------------------------- tokens


def test_bins_to_tokens_and_region_text():
    assert bins_to_tokens((0, 5, 998, 999)) == "<bin_0> <bin_5> <bin_998> <bin_999>"
    tokens = "<bin_1> <bin_2> <bin_3> <bin_4>"
    assert region_text(tokens) == "region: <bin_1> <bin_2> <bin_3> <bin_4>"
    for bad in ((1, 2, 3), (1, 2, 3, 1000), (1, 2, 3, -1), (1, 2, 3, 4.0), (1, 2, 3, 4, 5)):
        with pytest.raises(ValueError):
            bins_to_tokens(bad)


def test_strict_parse_single_region_with_and_without_prefix():
    assert parse_tokens("<bin_1> <bin_120> <bin_300> <bin_400>") == [(1, 120, 300, 400)]
    assert parse_tokens("region: <bin_1> <bin_120> <bin_300> <bin_400>") == [(1, 120, 300, 400)]
    assert parse_tokens("  region: <bin_0> <bin_0> <bin_999> <bin_999>\n") == [(0, 0, 999, 999)]


def test_strict_parse_multiple_regions():
    text = (
        "- region: <bin_1> <bin_2> <bin_3> <bin_4>\n"
        "- region: <bin_10> <bin_20> <bin_30> <bin_40>\n"
        "- region: <bin_100> <bin_200> <bin_300> <bin_400>"
    )
    assert parse_tokens(text) == [(1, 2, 3, 4), (10, 20, 30, 40), (100, 200, 300, 400)]
    assert parse_tokens("<bin_1> <bin_2> <bin_3> <bin_4> <bin_5> <bin_6> <bin_7> <bin_8>") == [
        (1, 2, 3, 4),
        (5, 6, 7, 8),
    ]
    assert parse_tokens(
        "region: <bin_1> <bin_2> <bin_3> <bin_4>\n\nregion: <bin_5> <bin_6> <bin_7> <bin_8>"
    ) == [(1, 2, 3, 4), (5, 6, 7, 8)]


@pytest.mark.parametrize(
    "text",
    [
        "",
        "   \n ",
        "garbage",
        "region:",
        "<bin_1><bin_2><bin_3><bin_4>",  # TiO-style, no spaces
        "<bin_1> <bin_2> <bin_3>",  # three tokens
        "<bin_1>  <bin_2> <bin_3> <bin_4>",  # two spaces inside a group
        "<bin_1>\n<bin_2> <bin_3> <bin_4>",  # newline inside a group
        "<bin_1000> <bin_2> <bin_3> <bin_4>",  # out of range
        "<bin_1> <bin_2> <bin_3> <bin_-4>",
        "<bin_1> <bin_2> <bin_3> <bin_x>",
        "region:<bin_1> <bin_2> <bin_3> <bin_4>",  # missing space after the colon
        "Region: <bin_1> <bin_2> <bin_3> <bin_4>",
        "the box is <bin_1> <bin_2> <bin_3> <bin_4>",  # prose before
        "<bin_1> <bin_2> <bin_3> <bin_4> is the box",  # prose after
        "<bin_1> <bin_2> <bin_3> <bin_4> <bin_5>",  # trailing incomplete group
        "sure. region: <bin_1> <bin_2> <bin_3> <bin_4>",
        # groups glued together / garbage separators (rejected since the strict-parse fix)
        "<bin_1> <bin_2> <bin_3> <bin_4><bin_5> <bin_6> <bin_7> <bin_8>",
        "<bin_1> <bin_2> <bin_3> <bin_4>region: <bin_5> <bin_6> <bin_7> <bin_8>",
        "<bin_1> <bin_2> <bin_3> <bin_4>---<bin_5> <bin_6> <bin_7> <bin_8>",
        "-region: <bin_1> <bin_2> <bin_3> <bin_4>",
        "- - - <bin_1> <bin_2> <bin_3> <bin_4>",
        "-",
    ],
)
def test_strict_parse_rejects(text):
    with pytest.raises(TokenParseError):
        parse_tokens(text)
    with pytest.raises(TokenParseError):
        parse_tokens(text, strict=True)


def test_lenient_parse_reads_tio_style():
    assert parse_tokens("<bin_1><bin_2><bin_3><bin_4>", strict=False) == [(1, 2, 3, 4)]
    assert parse_tokens("<bin_1><bin_2><bin_3><bin_4><bin_5><bin_6>", strict=False) == [
        (1, 2, 3, 4)
    ]  # the incomplete trailing group is ignored
    assert parse_tokens(
        "sure. region: <bin_1> <bin_2> <bin_3> <bin_4> and <bin_5><bin_6><bin_7><bin_8>x<bin_9>",
        strict=False,
    ) == [(1, 2, 3, 4), (5, 6, 7, 8)]
    assert parse_tokens("<bin_1500><bin_2><bin_3><bin_0004>", strict=False) == [(999, 2, 3, 4)]
    assert parse_tokens("", strict=False) == []
    assert parse_tokens("no tokens <bin_x>", strict=False) == []
    assert parse_tokens("<bin_1> <bin_2> <bin_3>", strict=False) == []


@SETTINGS
@given(st.lists(st.tuples(*[st.integers(0, 999)] * 4), min_size=1, max_size=4), st.data())
def test_strict_and_lenient_agree_on_well_formed_text(boxes, data):
    prefix = data.draw(st.sampled_from(["", "region: ", "- region: ", "- "]))
    sep = data.draw(st.sampled_from([" ", "\n", "  \n ", "\n\n"]))
    text = sep.join(prefix + bins_to_tokens(b) for b in boxes)
    assert parse_tokens(text) == boxes
    assert parse_tokens(text, strict=False) == boxes


# --------------------------------------------------------------------------- decoding


def test_exact_decoder_is_the_inverse_of_the_encoder_exhaustive():
    for b in range(NUM_BINS):
        v = bins_to_normalized((b, b, b, b))
        assert v == (b / 999,) * 4
        re = normalized_to_bins(v)
        if 1 <= b <= 998:  # every bin the encoder can produce
            assert re == (b,) * 4, b
        else:  # 0 and 999 are never written: the clip sends them to 1 and 998
            assert re == ((1,) * 4 if b == 0 else (998,) * 4)


def test_encoder_range_is_1_to_998():
    produced = {quantize(i / 10000) for i in range(-10, 10011)}
    assert min(produced) == 1
    assert max(produced) == 998
    assert produced == set(range(1, 999))


def test_tio_decoder_moves_some_bins_by_one_never_more():
    moved = []
    for b in range(NUM_BINS):
        v = bins_to_normalized((b, b, b, b), decoder="tio")
        assert v == (min(max(b / 1000, 0.001), 0.999),) * 4
        re = normalized_to_bins(v)[0]
        assert abs(re - b) <= 1, b
        if re != b:
            moved.append(b)
    assert moved  # the documented drift exists
    assert 0 in moved and 999 in moved
    assert 501 in moved and 998 in moved  # b/1000*999 = b - b/1000 < b - 0.5 for b > 500
    assert 100 not in moved and 500 not in moved  # 500 -> 499.5 -> 500 (half-to-even)
    assert set(moved) == {0, *range(501, 1000)}


def test_decoders_differ():
    assert bins_to_normalized((500, 1, 998, 999)) == (500 / 999, 1 / 999, 998 / 999, 1.0)
    assert bins_to_normalized((500, 0, 998, 999), decoder="tio") == (0.5, 0.001, 0.998, 0.999)


def test_tokens_to_box_golden():
    assert tokens_to_box("region: <bin_0> <bin_999> <bin_999> <bin_0>", 999, 999) == (
        0.0,
        999.0,
        999.0,
        0.0,
    )
    assert tokens_to_box(
        "<bin_500> <bin_0> <bin_1000> <bin_250>", 1000, 100, strict=False, decoder="tio"
    ) == pytest.approx((500.0, 0.1, 999.0, 25.0))
    assert tokens_to_box("<bin_1><bin_2><bin_3><bin_4>", 999, 999, strict=False) == pytest.approx(
        (1.0, 2.0, 3.0, 4.0)
    )


def test_tokens_to_box_needs_exactly_one_region():
    two = "<bin_1> <bin_2> <bin_3> <bin_4>\n<bin_5> <bin_6> <bin_7> <bin_8>"
    with pytest.raises(TokenParseError, match="exactly one"):
        tokens_to_box(two, 100, 100)
    with pytest.raises(TokenParseError, match="exactly one"):
        tokens_to_box("no tokens", 100, 100, strict=False)
    with pytest.raises(TokenParseError):
        tokens_to_box("<bin_1><bin_2><bin_3><bin_4>", 100, 100)  # strict by default


@SETTINGS
@given(pixel_boxes_and_sizes())
def test_tokens_to_box_round_trip_within_half_a_bin(args):
    box, w, h = args
    decoded = tokens_to_box(box_to_tokens(box, w, h), w, h)
    sizes = (w, h, w, h)
    for original, back, size in zip(box, decoded, sizes, strict=True):
        clipped = min(max(original / size, CLIP_LOW), CLIP_HIGH) * size
        assert abs(back - clipped) <= (0.5 / 999) * size * (1 + 1e-9) + 1e-9
    # and re-encoding the decoded box gives the same tokens (exact decoder)
    assert box_to_tokens(decoded, w, h) == box_to_tokens(box, w, h)


def test_strict_parse_rejects_leading_zeros() -> None:
    # TiO's vocabulary has <bin_7>, never <bin_007>: such a string is not a location token.
    with pytest.raises(TokenParseError):
        parse_tokens("<bin_007> <bin_1> <bin_2> <bin_3>", strict=True)
    assert parse_tokens("<bin_0> <bin_10> <bin_100> <bin_999>", strict=True) == [(0, 10, 100, 999)]


def test_bins_to_tokens_rejects_bools() -> None:
    with pytest.raises(ValueError):
        bins_to_tokens((True, 2, 3, 4))


# --------------------------------------------------------------------------- coordinate types


def _malformed(fn, *args):  # type: ignore[no-untyped-def]
    with pytest.raises(BoxError) as exc:
        fn(*args)
    assert exc.value.code == "box_malformed"
    return str(exc.value)


@pytest.mark.parametrize(
    "box",
    [
        ["1", 2, 3, 4],  # float() would have parsed it
        [1, 2, 3, "4.5"],
        [True, 2, 3, 4],
        [1, False, 3, 4],
        [np.bool_(True), 2, 3, 4],
        [None, 2, 3, 4],
        [[1], 2, 3, 4],
        [1, 2, 3, b"4"],
        [1, 2, 3, 4j],
        "abcd",  # a str of length 4
        b"abcd",
        {0: 1, 1: 2, 2: 3, 3: 4},
        None,
        5,
        np.zeros((2, 2)),
    ],
)
def test_non_numeric_coordinates_are_malformed_in_every_conversion(box) -> None:  # type: ignore[no-untyped-def]
    for fn, args in [
        (coco_xywh_to_xyxy, ()),
        (xyxy_to_coco_xywh, ()),
        (pixel_to_normalized, (10, 10)),
        (normalized_to_pixel, (10, 10)),
        (normalized_to_bins, ()),
        (box_to_bins, (10, 10)),
        (validate_pixel_box, (10, 10)),
        (pixel_xyxy, ()),
        (classify_box_convention, ()),
        (orient_box, (10, 10, 6)),
    ]:
        _malformed(fn, box, *args)


def test_numpy_scalars_and_arrays_are_numbers() -> None:
    box = [np.float32(1.5), np.int64(2), np.float64(30), np.uint8(40)]
    assert validate_pixel_box(box, 100, 100) == (1.5, 2.0, 30.0, 40.0)
    assert all(type(v) is float for v in pixel_xyxy(box))
    assert pixel_xyxy(np.array([1, 2, 3, 4])) == (1.0, 2.0, 3.0, 4.0)
    assert box_to_bins(np.array([0.0, 12.0, 30.0, 40.0]), 100, 100) == (1, 120, 300, 400)


def test_huge_integer_is_malformed_not_overflow() -> None:
    message = _malformed(validate_pixel_box, [0, 0, 10**400, 10], 100, 100)
    assert "too large" in message
    _malformed(coco_xywh_to_xyxy, [0, 0, 10, -(10**5000)])  # no repr of a 5000-digit int
    assert _code((0, 0, 10**300, 10)) == "box_outside_image"  # fits in a float


def _verdict(fn, box):  # type: ignore[no-untyped-def]
    try:
        return ("ok", fn(box, "box"))
    except BoxError as err:
        return (err.code, str(err))


_COORDINATE = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(),
    st.integers(min_value=-(10**400), max_value=10**400),  # beyond the float range too
    st.booleans(),
    st.floats(width=32).map(np.float32),
    st.integers(-(2**63), 2**63 - 1).map(np.int64),
    st.booleans().map(np.bool_),
    st.sampled_from([None, "1.5", b"2", 3j, [1.0]]),
)


@SETTINGS
@given(st.lists(_COORDINATE, min_size=3, max_size=5), st.sampled_from([list, tuple]))
def test_fast_coordinate_path_gives_the_checked_paths_verdicts(values, kind) -> None:  # type: ignore[no-untyped-def]
    """``_four``'s fast path (plain floats and ints in a list or tuple) and the checked path
    agree on every input: the same floats, or the same reason and message."""
    from tio_data.core.boxes import _four, _four_checked

    box = kind(values)
    fast, checked = _verdict(_four, box), _verdict(_four_checked, box)
    if fast[0] == "ok" and checked[0] == "ok":
        assert [math.isnan(v) for v in fast[1]] == [math.isnan(v) for v in checked[1]]
        assert [v for v in fast[1] if v == v] == [v for v in checked[1] if v == v]
        assert all(type(v) is float for v in fast[1])
    else:
        assert fast == checked


def test_fast_coordinate_path_edge_cases() -> None:
    from tio_data.core.boxes import _four, _four_checked

    for box in (
        [0, 0, 10**400, 10],  # OverflowError: the checked path's message
        (True, 1.0, 2.0, 3.0),
        [float("nan"), 1, 2, 3],
        [2**63, 2**64, -(2**70), 1],
        (1.0, 2.0, 3.0),
    ):
        fast, checked = _verdict(_four, box), _verdict(_four_checked, box)
        assert repr(fast) == repr(checked)


def test_inf_and_nan_stay_box_nan() -> None:
    assert _code((0, 0, float("inf"), 10)) == "box_nan"
    assert _code((np.float64("nan"), 0, 10, 10)) == "box_nan"


# --------------------------------------------------------------------------- conventions


@pytest.mark.parametrize(
    ("box", "expected"),
    [
        ((0.0, 0.1, 1.0, 0.9), "normalized"),
        ((0.1, 0.2, 1.0005, 0.9), "normalized"),  # float noise past the border
        ((-0.001, 0.0, 0.5, 1.001), "normalized"),  # exactly the tolerance
        ((0, 0, 0, 0), "normalized"),  # degenerate, for validation to reject
        ((10, 20, 30, 40), "pixel"),
        ((0, 0, 2.5, 2), "pixel"),
        ((-1, 0, 50, 50), "pixel"),  # a pixel box over the border, by a pixel
        ((0.0, 0.0, 3.0, 0.5), "pixel"),
        ((math.nan, 0.1, 0.2, 0.3), "pixel"),  # validation says box_nan
        ((0.1, 0.1, math.inf, 0.3), "pixel"),
    ],
)
def test_classify_box_convention(box, expected) -> None:  # type: ignore[no-untyped-def]
    assert classify_box_convention(box) == expected


@pytest.mark.parametrize(
    "box",
    [
        (0.1, 0.2, 1.0000001 + 0.01, 0.9),
        (-0.3, 0.1, 0.5, 0.9),  # a negative normalized value
        (0.1, 0.2, 1.5, 0.9),
        (0, 0, 2, 2),  # as pixels: 2x2 px
        (-0.0011, 0.0, 0.5, 0.5),
    ],
)
def test_ambiguous_boxes_are_rejected(box) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(BoxError) as exc:
        classify_box_convention(box)
    assert exc.value.code == "box_convention_ambiguous"


def test_classify_tolerance_is_configurable() -> None:
    assert classify_box_convention((0.0, 0.0, 1.05, 1.0), tolerance=0.1) == "normalized"
    with pytest.raises(BoxError):
        classify_box_convention((0.0, 0.0, 1.0005, 1.0), tolerance=0.0)


def test_clamp_normalized() -> None:
    assert clamp_normalized((-0.0005, 0.2, 1.0004, 1.0)) == (0.0, 0.2, 1.0, 1.0)
    assert clamp_normalized((0.1, 0.2, 0.3, 0.4)) == (0.1, 0.2, 0.3, 0.4)
    with pytest.raises(BoxError) as exc:
        clamp_normalized((0.1, 0.2, 1.01, 0.4))
    assert exc.value.code == "box_outside_image"
    nan_box = clamp_normalized((math.nan, 0.2, 0.3, 0.4))
    assert math.isnan(nan_box[0])


def test_unlabelled_box_to_pixel() -> None:
    assert unlabelled_box_to_pixel((0.1, 0.2, 1.0004, 0.5), 200, 100) == (
        "normalized",
        (20.0, 20.0, 200.0, 50.0),
    )
    assert unlabelled_box_to_pixel([10, 20, 30, 40], 200, 100) == (
        "pixel",
        (10.0, 20.0, 30.0, 40.0),
    )
    with pytest.raises(BoxError, match="neither normalized"):
        unlabelled_box_to_pixel((0.1, 0.2, 1.2, 0.5), 200, 100)


def test_looks_normalized_type_checks() -> None:
    with pytest.raises(BoxError):
        looks_normalized(("0", 0, 1, 1))


# --------------------------------------------------------------------------- renders


def test_check_box_renders_returns_the_bins() -> None:
    assert check_box_renders((0, 12, 30, 40), 100, 100) == (1, 120, 300, 400)
    assert check_box_renders((10, 10, 10.2, 10.2), 100, 100) == (100, 100, 102, 102)


@pytest.mark.parametrize(
    "box",
    [
        (10, 10, 10 + 1e-9, 50),  # 1e-9 px wide
        (10, 10, 50, 10 + 1e-9),  # 1e-9 px high
        (10, 10, 10.04, 50),  # narrower than half a bin
        (99.95, 0, 100, 50),  # squeezed against the border by TiO's clip: 998 and 998
        (0, 0, 0.05, 50),  # 1 and 1
    ],
)
def test_degenerate_boxes(box) -> None:  # type: ignore[no-untyped-def]
    validate_pixel_box(box, 100, 100)  # a valid box ...
    with pytest.raises(BoxError, match="share a bin") as exc:
        check_box_renders(box, 100, 100)  # ... whose tokens describe no region
    assert exc.value.code == "box_degenerate"


# --------------------------------------------------------------------------- EXIF orientation

# What ImageOps.exif_transpose does per orientation (Pillow's own table).
PIL_TRANSPOSE = {
    2: Image.Transpose.FLIP_LEFT_RIGHT,
    3: Image.Transpose.ROTATE_180,
    4: Image.Transpose.FLIP_TOP_BOTTOM,
    5: Image.Transpose.TRANSPOSE,
    6: Image.Transpose.ROTATE_270,
    7: Image.Transpose.TRANSVERSE,
    8: Image.Transpose.ROTATE_90,
}


def _drawn(width: int, height: int, box: tuple[int, int, int, int]) -> Image.Image:
    im = Image.new("L", (width, height), 0)
    x1, y1, x2, y2 = box
    ImageDraw.Draw(im).rectangle((x1, y1, x2 - 1, y2 - 1), fill=255)  # inclusive corners
    assert im.getbbox() == box  # getbbox: exclusive right/bottom, i.e. pixel xyxy
    return im


def _exif_transposed(im: Image.Image, orientation: int) -> Image.Image:
    im.getexif()[0x0112] = orientation
    return ImageOps.exif_transpose(im)


@pytest.mark.parametrize("orientation", range(1, 9))
@pytest.mark.parametrize("box", [(1, 1, 4, 3), (0, 0, 7, 5), (2, 0, 3, 5), (6, 4, 7, 5)])
def test_orient_box_matches_pillow_exif_transpose(orientation, box) -> None:  # type: ignore[no-untyped-def]
    w, h = 7, 5
    out = _exif_transposed(_drawn(w, h, box), orientation)
    assert out.size == oriented_size(w, h, orientation)
    assert out.getbbox() == orient_box(box, w, h, orientation)
    if orientation != 1:  # the same through Pillow's transpose method directly
        direct = _drawn(w, h, box).transpose(PIL_TRANSPOSE[orientation])
        assert direct.getbbox() == orient_box(box, w, h, orientation)


@settings(derandomize=True, deadline=None, max_examples=60)
@given(st.integers(1, 12), st.integers(1, 12), st.integers(1, 8), st.data())
def test_orient_box_matches_pillow_on_random_boxes(w, h, orientation, data) -> None:  # type: ignore[no-untyped-def]
    x1 = data.draw(st.integers(0, w - 1))
    x2 = data.draw(st.integers(x1 + 1, w))
    y1 = data.draw(st.integers(0, h - 1))
    y2 = data.draw(st.integers(y1 + 1, h))
    out = _exif_transposed(_drawn(w, h, (x1, y1, x2, y2)), orientation)
    assert out.size == oriented_size(w, h, orientation)
    assert out.getbbox() == orient_box((x1, y1, x2, y2), w, h, orientation)


def test_oriented_size() -> None:
    assert [oriented_size(640, 480, o) for o in range(1, 9)] == [(640, 480)] * 4 + [(480, 640)] * 4
    assert oriented_size(640, 480, np.int64(6)) == (480, 640)  # an int from NumPy is fine


def test_orient_box_float_and_validity() -> None:
    # a float box stays inside the oriented frame and keeps its area
    box = (10.5, 20.25, 30.75, 45.0)
    for o in range(1, 9):
        ow, oh = oriented_size(100, 50, o)
        b = orient_box(box, 100, 50, o)
        validate_pixel_box(b, ow, oh, tolerance_px=0)
        assert (b[2] - b[0]) * (b[3] - b[1]) == pytest.approx((30.75 - 10.5) * (45.0 - 20.25))
    # rotating 90 CW (6) then 90 CCW (8) is the identity
    turned = orient_box(box, 100, 50, 6)
    assert orient_box(turned, 50, 100, 8) == box


@pytest.mark.parametrize("orientation", [0, 9, -1, True, 6.0, None])
def test_orientation_outside_1_to_8_is_value_error(orientation) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="orientation"):
        orient_box((0, 0, 1, 1), 10, 10, orientation)
    with pytest.raises(ValueError, match="orientation"):
        oriented_size(10, 10, orientation)
