"""The box languages of other grounding models (tio_data.core.boxes.BOX_FORMATS), on goldens
worked out by hand from each model's own published processing code (the file is cited
above each table: repository, path, commit), then a property test: decoding an encoded
box gives the box back within the format's quantization, on any image shape.

The running example is the image of Qwen's process_bbox.ipynb: a 640 x 428 COCO photo
with the box (146, 137, 615, 415), a non-square image on which the languages differ."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tio_data.core.boxes import (
    BOX_FORMATS,
    BoxError,
    TokenParseError,
    get_box_format,
    qwen25vl_frame,
)
from tio_data.errors import UnknownNameError

BOX = (146, 137, 615, 415)  # pixel xyxy on a 640 x 428 image (process_bbox.ipynb)
W, H = 640, 428
FULL = (0, 0, W, H)  # the whole image: every right/bottom edge on the border
OVERSHOOT = (-0.5, -0.5, W + 0.5, H + 0.5)  # within the 1 px a build tolerates

# (format, box, width, height, expected text)
GOLDENS = [
    # tio: TiO prompt spec §1 (shared/spec/tio-prompts.md): clip to [0.001, 0.999], then
    # round(v * 999) half to even. 146/640*999 = 227.9 -> 228, 137/428*999 = 319.8 -> 320,
    # 615/640*999 = 959.98 -> 960, 415/428*999 = 968.7 -> 969; 0 clips to 0.001 -> bin 1,
    # 1 clips to 0.999 -> 998.0 -> 998.
    ("tio", (0, 12, 30, 40), 100, 100, "<bin_1> <bin_120> <bin_300> <bin_400>"),  # spec §1
    ("tio", BOX, W, H, "<bin_228> <bin_320> <bin_960> <bin_969>"),
    ("tio", FULL, W, H, "<bin_1> <bin_1> <bin_998> <bin_998>"),
    ("tio", OVERSHOOT, W, H, "<bin_1> <bin_1> <bin_998> <bin_998>"),
    # qwen-vl: Qwen/Qwen-VL-Chat tokenization_qwen.py (copy x1ngzai/Qwen-VL-Chat-Int4
    # @1cd721a27dd0): from_list_format writes '(%d,%d),(%d,%d)' in <box></box>;
    # QwenLM/Qwen-VL README.md @aa00ed04091e: values "normalized ... in [0, 1000)".
    # floor(146/640*1000 = 228.1) = 228, floor(320.09) = 320, floor(960.94) = 960,
    # floor(969.6) = 969 (Qwen2-VL's notebook rounds these to 228, 320, 961, 970); the
    # right border 1000 is outside [0, 1000): 999.
    ("qwen-vl", BOX, W, H, "<box>(228,320),(960,969)</box>"),
    ("qwen-vl", (64, 107, 320, 214), W, H, "<box>(100,250),(500,500)</box>"),  # exact .0
    ("qwen-vl", FULL, W, H, "<box>(0,0),(999,999)</box>"),
    ("qwen-vl", OVERSHOOT, W, H, "<box>(0,0),(999,999)</box>"),
    # qwen2.5-vl: QwenLM/Qwen3-VL (ex Qwen2.5-VL) qwen-vl-finetune/tools/process_bbox.ipynb
    # @271ad065fcd8, convert_to_qwen25vl_format: smart_resize(428, 640) = (420, 644), then
    # round(v * 644/640) / round(v * 420/428), clamped to [0, side - 1]. The notebook's own
    # printed output for this box is [147, 134, 619, 407].
    ("qwen2.5-vl", BOX, W, H, "[147, 134, 619, 407]"),
    ("qwen2.5-vl", FULL, W, H, "[0, 0, 643, 419]"),  # 644 and 420 clamp to 643, 419
    ("qwen2.5-vl", OVERSHOOT, W, H, "[0, 0, 643, 419]"),
    # 4000 x 3000 is above max_pixels (1280 * 28 * 28): frame 1148 x 840;
    # 1000 * 1148/4000 = 287, 750 * 840/3000 = 210, 861, 630.
    ("qwen2.5-vl", (1000, 750, 3000, 2250), 4000, 3000, "[287, 210, 861, 630]"),
    # 56 x 56 is its own frame (56 * 56 = min_pixels): 2.5 -> 2 and 10.5 -> 10, 3.5 -> 4
    # and 11.5 -> 12 (Python's round, half to even, as the notebook's).
    ("qwen2.5-vl", (2.5, 3.5, 10.5, 11.5), 56, 56, "[2, 4, 10, 12]"),
    # florence2: huggingface/transformers src/transformers/models/florence2/
    # processing_florence2.py @06053b84c14d, Florence2PostProcessor.quantize:
    # floor(v / (side / 1000)).clamp(0, 999): 146/0.64 = 228.1 -> 228, 137/0.428 = 320.09
    # -> 320, 615/0.64 = 960.9 -> 960, 415/0.428 = 969.6 -> 969; 640/0.64 = 1000 -> 999.
    ("florence2", BOX, W, H, "<loc_228><loc_320><loc_960><loc_969>"),
    ("florence2", (64, 107, 320, 214), W, H, "<loc_100><loc_250><loc_500><loc_500>"),  # edges
    ("florence2", FULL, W, H, "<loc_0><loc_0><loc_999><loc_999>"),
    ("florence2", OVERSHOOT, W, H, "<loc_0><loc_0><loc_999><loc_999>"),
    # kosmos2: huggingface/transformers src/transformers/models/kosmos2/processing_kosmos2.py
    # @00ad3b0b80c5, coordinate_to_patch_index (32 patches per side): UL floor(v * 32), LR
    # ceil(v * 32 - 1), index row * 32 + column, written %04d. 0.228 * 32 = 7.3 -> 7,
    # 0.320 * 32 = 10.24 -> 10: 10 * 32 + 7 = 327; 0.961 * 32 - 1 = 29.75 -> 30,
    # 0.9696 * 32 - 1 = 30.03 -> 31: 31 * 32 + 30 = 1022.
    ("kosmos2", BOX, W, H, "<object><patch_index_0327><patch_index_1022></object>"),
    ("kosmos2", FULL, W, H, "<object><patch_index_0000><patch_index_1023></object>"),
    ("kosmos2", OVERSHOOT, W, H, "<object><patch_index_0000><patch_index_1023></object>"),
    # the right/bottom edge exactly on a cell edge (0.5 * 32 - 1 = 15): cell 15, not 16.
    ("kosmos2", (0, 0, 320, 214), W, H, "<object><patch_index_0000><patch_index_0495></object>"),
    # the boxes of transformers' Kosmos-2 docs example (patch_index_to_coordinate of
    # 0044/0863 and 0005/0911) encode back to those indices.
    (
        "kosmos2",
        (0.390625, 0.046875, 0.984375, 0.828125),
        1,
        1,
        "<object><patch_index_0044><patch_index_0863></object>",
    ),
    (
        "kosmos2",
        (0.171875, 0.015625, 0.484375, 0.890625),
        1,
        1,
        "<object><patch_index_0005><patch_index_0911></object>",
    ),
    # paligemma: google-research/big_vision big_vision/pp/proj/paligemma/segmentation.py
    # @11eea5740d59, refcoco_mask2str: bbox (ymin, xmin, ymax, xmax) normalized,
    # round(v * 1023) (half to even), clipped to [0, 1023], '<loc%04d>' joined.
    # y1: 137/428 * 1023 = 327.5 -> 327, x1: 146/640 * 1023 = 233.4 -> 233,
    # y2: 415/428 * 1023 = 991.9 -> 992, x2: 615/640 * 1023 = 983.0 -> 983.
    ("paligemma", BOX, W, H, "<loc0327><loc0233><loc0992><loc0983>"),
    ("paligemma", FULL, W, H, "<loc0000><loc0000><loc1023><loc1023>"),
    # on a 2046 px side v/2046 * 1023 = v/2: 0.5 -> 0, 1.5 -> 2, 2.5 -> 2, 3.5 -> 4 (y first)
    ("paligemma", (1, 3, 5, 7), 2046, 2046, "<loc0002><loc0000><loc0004><loc0002>"),
    # -0.5 rounds to 0; 2047/2046 * 1023 = 1023.5 rounds to 1024, clipped to 1023
    ("paligemma", (-1, -1, 2047, 2047), 2046, 2046, "<loc0000><loc0000><loc1023><loc1023>"),
    # shikra: shikras/shikra @ff79a4ced85d mllm/dataset/utils/transform.py (Expand2square,
    # box_xyxy_expand2square, norm_box_xyxy) and mllm/dataset/process_function/
    # box_process_function.py (PlainBoxFormatter, precision 3): the image is pasted into a
    # max(w, h) square, offset (max - min) // 2 on its short axis; the box moves with it,
    # is divided by the square's side, clamped to [0, 1], rounded to 3 decimals, '%.3f'.
    # 300 x 200: square 300, y + 50: (30, 70, 270, 230) / 300.
    ("shikra", (30, 20, 270, 180), 300, 200, "[0.100,0.233,0.900,0.767]"),
    ("shikra", (0, 0, 300, 200), 300, 200, "[0.000,0.167,1.000,0.833]"),
    ("shikra", (0, 0, 100, 300), 100, 300, "[0.333,0.000,0.667,1.000]"),  # tall: x + 100
    ("shikra", (0, 0, 101, 100), 101, 100, "[0.000,0.000,1.000,0.990]"),  # (101-100)//2 = 0
    ("shikra", (-1, -1, 301, 201), 300, 200, "[0.000,0.163,1.000,0.837]"),  # clamped to [0, 1]
    ("shikra", BOX, W, H, "[0.228,0.380,0.961,0.814]"),  # y + 106
    # ferret: apple/ml-ferret ferret/train/train.py @5fc7ff83ef93: regulate_box clamps the
    # pixel box to [0, side - 1], get_bbox_coor multiplies by 1000 * 1.0 / side (VOCAB_IMAGE_W
    # = 1000), written '[%d, %d, %d, %d]' through int(): 146 * 1.5625 = 228.1 -> 228,
    # 137 * 2.336 = 320.09 -> 320, 960.9 -> 960, 969.6 -> 969; the border: 639 * 1.5625 =
    # 998.4 -> 998, 427 * 1000/428 = 997.7 -> 997.
    ("ferret", BOX, W, H, "[228, 320, 960, 969]"),
    ("ferret", FULL, W, H, "[0, 0, 998, 997]"),
    ("ferret", OVERSHOOT, W, H, "[0, 0, 998, 997]"),
]


@pytest.mark.parametrize(("name", "box", "width", "height", "expected"), GOLDENS)
def test_encode_matches_the_models_own_rule(
    name: str, box: tuple[float, ...], width: int, height: int, expected: str
) -> None:
    assert BOX_FORMATS[name].encode(box, width, height) == expected


# (format, text, width, height, expected pixel boxes)
DECODE_GOLDENS = [
    # tio: bin / 999 of the side, the exact inverse of the encoder (spec §1).
    ("tio", "region: <bin_1> <bin_120> <bin_300> <bin_400>", 999, 999, [(1, 120, 300, 400)]),
    # qwen-vl: tokenization_qwen.py draw_bbox_on_latest_picture: v / 1000 * side (the README's
    # high-five example box, on a 2000 x 1000 image).
    (
        "qwen-vl",
        "<ref>击掌</ref><box>(536,509),(588,602)</box>",
        2000,
        1000,
        [(1072, 509, 1176, 602)],
    ),
    # qwen2.5-vl: absolute pixels of the 644 x 420 frame, scaled back to 640 x 428.
    ("qwen2.5-vl", "[0, 0, 644, 420]", W, H, [(0, 0, 640, 428)]),
    # florence2: dequantize, (q + 0.5) * side / 1000: the bins' centres.
    ("florence2", "<loc_0><loc_0><loc_999><loc_999>", 1000, 500, [(0.5, 0.25, 999.5, 499.75)]),
    # kosmos2: transformers' Kosmos-2 docs example (patch_index_to_coordinate): the cells'
    # centres ...
    (
        "kosmos2",
        "<phrase> a snowman</phrase><object><patch_index_0044><patch_index_0863></object> "
        "warming himself by<phrase> a fire</phrase><object><patch_index_0005>"
        "<patch_index_0911></object>.",
        1,
        1,
        [(0.390625, 0.046875, 0.984375, 0.828125), (0.171875, 0.015625, 0.484375, 0.890625)],
    ),
    # ... or their outer edges when both corners share a row (0000 and 0031: row 0) ...
    ("kosmos2", "<object><patch_index_0000><patch_index_0031></object>", 32, 32, [(0, 0, 32, 1)]),
    # ... and several boxes of one object, separated by </delimiter_of_multi_objects/>.
    (
        "kosmos2",
        "<object><patch_index_0044><patch_index_0863></delimiter_of_multi_objects/>"
        "<patch_index_0005><patch_index_0911></object>",
        64,
        64,
        [(25, 3, 63, 53), (11, 1, 31, 57)],
    ),
    # paligemma: big_vision evaluators/proj/paligemma/transfers/segmentation.py
    # @8e9b05bf19fb: tokens / 1023, y first.
    ("paligemma", "<loc0000><loc0000><loc1023><loc1023> cat", W, H, [(0, 0, W, H)]),
    ("paligemma", "<loc0341><loc0682><loc0682><loc1023>", 1023, 2046, [(682, 682, 1023, 1364)]),
    # shikra: de_norm_box_xyxy (v * side of the square), then the Expand2square offset undone.
    ("shikra", "[0.100,0.250,0.900,0.750]", 300, 200, [(30, 25, 270, 175)]),
    # ferret: ferret/eval/model_refcoco.py resize_bbox: v * side / 1000.
    ("ferret", "[228, 320, 960, 969]", 1000, 2000, [(228, 640, 960, 1938)]),
]


@pytest.mark.parametrize(("name", "text", "width", "height", "expected"), DECODE_GOLDENS)
def test_decode_matches_the_models_own_reader(
    name: str, text: str, width: int, height: int, expected: list[tuple[float, ...]]
) -> None:
    boxes = BOX_FORMATS[name].decode(text, width, height)
    assert len(boxes) == len(expected)
    for got, want in zip(boxes, expected, strict=True):
        assert got == pytest.approx(want, abs=1e-9)


def test_qwen25vl_frame_is_smart_resize() -> None:
    assert qwen25vl_frame(640, 428) == (644, 420)  # process_bbox.ipynb: (420, 644) as (h, w)
    assert qwen25vl_frame(4000, 3000) == (1148, 840)  # above max_pixels: scaled down
    assert qwen25vl_frame(20, 10) == (84, 56)  # below min_pixels (56 * 56): scaled up
    assert qwen25vl_frame(28, 28, min_pixels=28 * 28) == (28, 28)  # min_pixels given
    with pytest.raises(BoxError, match="aspect ratio"):
        qwen25vl_frame(6000, 20)  # smart_resize refuses a ratio above 200


def test_decode_reads_several_boxes_in_order_and_ignores_the_text_around() -> None:
    for name, fmt in BOX_FORMATS.items():
        boxes = [(10, 20, 30, 40), (50, 60, 190, 90), (0, 0, 200, 100)]
        text = "there are 3.\n- region: " + "\n- region: ".join(
            fmt.encode(b, 200, 100) for b in boxes
        )
        decoded = fmt.decode(text, 200, 100)
        assert len(decoded) == 3, name
        bx, by = fmt.error_bound(200, 100)
        for got, want in zip(decoded, boxes, strict=True):
            for i, (g, w) in enumerate(zip(got, want, strict=True)):
                assert abs(g - w) <= (bx if i % 2 == 0 else by) + 1e-9, name


@pytest.mark.parametrize(
    ("name", "text"),
    [
        ("tio", "<bin_1000> <bin_1> <bin_2> <bin_3>"),
        ("qwen-vl", "<box>(0,0),(1001,5)</box>"),
        ("florence2", "<loc_1000><loc_0><loc_1><loc_1>"),
        ("kosmos2", "<object><patch_index_0000><patch_index_1024></object>"),
        ("paligemma", "<loc1024><loc0000><loc0001><loc0001>"),
        ("shikra", "[0.100,0.200,1.300,0.400]"),
        ("ferret", "[1, 2, 1001, 4]"),
    ],
)
def test_decode_refuses_a_number_out_of_the_languages_range(name: str, text: str) -> None:
    with pytest.raises(TokenParseError, match=name):
        BOX_FORMATS[name].decode(text, 100, 100)


def test_bad_input_is_a_named_error() -> None:
    fmt = BOX_FORMATS["florence2"]
    with pytest.raises(BoxError) as err:
        fmt.encode((math.nan, 0, 10, 10), 100, 100)
    assert err.value.code == "box_nan"
    with pytest.raises(BoxError) as err:
        fmt.encode(("1", 0, 10, 10), 100, 100)  # type: ignore[arg-type]
    assert err.value.code == "box_malformed"
    for size in ((0, 100), (100.0, 100), (True, 100)):
        with pytest.raises(ValueError, match="image size"):
            fmt.encode((0, 0, 10, 10), *size)  # type: ignore[arg-type]


def test_an_unknown_format_lists_the_known_ones() -> None:
    with pytest.raises(UnknownNameError) as err:
        get_box_format("qwen3")
    assert str(err.value) == (
        "unknown box format 'qwen3'; known: tio, qwen-vl, qwen2.5-vl, florence2, kosmos2, "
        "paligemma, shikra, ferret"
    )
    assert get_box_format("kosmos2") is BOX_FORMATS["kosmos2"]


def test_every_format_says_where_its_rule_comes_from() -> None:
    for fmt in BOX_FORMATS.values():
        assert fmt.source and fmt.units and fmt.rounding and fmt.axis_order and fmt.frame
        assert fmt.name in BOX_FORMATS and BOX_FORMATS[fmt.name] is fmt


# ---------------------------------------------------------------- the round trip

sizes = st.integers(min_value=28, max_value=3000)  # every side qwen2.5-vl resizes (<= 200:1)
fractions = st.floats(min_value=0.0, max_value=1.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(
    name=st.sampled_from(sorted(BOX_FORMATS)),
    width=sizes,
    height=sizes,
    xs=st.tuples(fractions, fractions),
    ys=st.tuples(fractions, fractions),
)
def test_decode_of_encode_is_within_the_formats_quantization(
    name: str, width: int, height: int, xs: tuple[float, float], ys: tuple[float, float]
) -> None:
    """Any box inside any image comes back within ``error_bound`` (per axis, pixels): the
    format's rounding, plus its clamping at the border."""
    fmt = BOX_FORMATS[name]
    x1, x2 = sorted(v * width for v in xs)
    y1, y2 = sorted(v * height for v in ys)
    box = (x1, y1, x2, y2)
    text = fmt.encode(box, width, height)
    (back,) = fmt.decode(text, width, height)
    bx, by = fmt.error_bound(width, height)
    for i, (got, want) in enumerate(zip(back, box, strict=True)):
        bound = (bx if i % 2 == 0 else by) + 1e-9 * max(width, height)
        assert abs(got - want) <= bound, (name, width, height, box, text, back)
