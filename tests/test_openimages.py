"""OpenImages: the box-CSV adapter (real sample, demo tree, buckets, options), the
``openimages_detection`` styles and the ``openimages_existence`` question (golden strings
written from tio-prompts.md §4 and TiO's code, bins computed by hand), the demo generator,
and an end-to-end build."""

from __future__ import annotations

import csv
import io
import json
import random
import re
from collections import Counter
from functools import partial
from pathlib import Path

import pytest
from PIL import Image

from tio_data.adapters import get_adapter
from tio_data.adapters.base import InputFile, ReadContext, SourceNotFoundError
from tio_data.adapters.openimages import (
    OpenImagesSetupError,
    _layout,
    bucket_of,
    read_class_list,
)
from tio_data.config.recipe import SourceSpec
from tio_data.core.boxes import orient_box
from tio_data.core.openimages_classes import tio_names
from tio_data.core.schema import Detection, ImageRef, ObjectAnn, Provenance, Reject
from tio_data.demo.openimages import (
    OPENIMAGES_IMAGES,
    write_openimages,
)
from tio_data.demo.scene import category_colour
from tio_data.demo.tree import _write_invig
from tio_data.demo.writers import _Run
from tio_data.pipeline import run_build
from tio_data.prompts import Draw, RenderError, RenderOptions, get_task
from tio_data.tools.validate import validate_build

REAL = Path(__file__).resolve().parents[2] / "shared" / "real-samples" / "openimages"
REAL_CSV = REAL / "test-annotations-bbox.csv"
needs_real = pytest.mark.skipif(
    not REAL_CSV.is_file(), reason=f"real OpenImages samples not found at {REAL}"
)
DETECTION = get_task("openimages_detection")
EXISTENCE = get_task("openimages_existence")
EMPTY_SRC = ' \n#instruction: {}\n#context: ""'

# --------------------------------------------------------------------------- helpers


def make_adapter(root: Path, path: str = "openimages", **options: object):
    spec = SourceSpec(adapter="openimages", path=path, images="openimages", options=options)
    return get_adapter("openimages")("openimages", spec, root)


def read_all(adapter, root: Path, files: list[InputFile] | None = None):
    ctx = ReadContext(sources_root=root, images_dir=root / ".embedded")
    items = [i for f in (files or adapter.discover()) for i in adapter.read(f, ctx)]
    records = [i for i in items if isinstance(i, Detection)]
    rejects = [i for i in items if isinstance(i, Reject)]
    assert len(records) + len(rejects) == len(items)
    return records, rejects, ctx.counters


def detection(width: int, height: int, objects: list[tuple[str, tuple[float, ...]]]) -> Detection:
    image = ImageRef(
        global_id="openimages.0123456789abcdef",
        width=width,
        height=height,
        path="openimages/train/0123456789abcdef.jpg",
        sha256="0" * 64,
        format="JPEG",
        mode="RGB",
    )
    return Detection(
        source="openimages",
        split="train",
        record_id="0123456789abcdef",
        image=image,
        objects=[ObjectAnn(id=str(i), category=c, box=b) for i, (c, b) in enumerate(objects)],
        provenance=Provenance(file="openimages/oidv6-train-annotations-bbox.csv", line=2),
    )


# Two cups and one bottle/jar on a 1000 x 500 image (pixel xyxy). Bins by hand
# (normalize, clip to [0.001, 0.999], round(v * 999) half to even):
#   cup A (600, 100, 800, 300): .6 -> 599.4 -> 599, .2 -> 199.8 -> 200, .8 -> 799, .6 -> 599
#   cup B (100, 50, 300, 250):  .1 -> 99.9 -> 100, .1 -> 100, .3 -> 299.7 -> 300, .5 -> 499.5 -> 500
#   jar C (400, 200, 450, 400): .4 -> 399.6 -> 400, .4 -> 400, .45 -> 449.55 -> 450, .8 -> 799
# Sorted by x1 * 100 + y1 (normalized): B (10.1) before A (60.2).
CUPS = detection(
    1000,
    500,
    [
        ("Cup", (600, 100, 800, 300)),
        ("Bottle/jar", (400, 200, 450, 400)),
        ("Cup", (100, 50, 300, 250)),
    ],
)
A = "<bin_599> <bin_200> <bin_799> <bin_599>"
B = "<bin_100> <bin_100> <bin_300> <bin_500>"
C = "<bin_400> <bin_400> <bin_450> <bin_799>"
VOCAB = RenderOptions(vocabularies={"openimages": ("Apple", "Bottle/jar", "Cup", "Dog")})
# categories of CUPS, sorted: 0 "Bottle/jar", 1 "Cup"; absent from VOCAB: "Apple", "Dog"


# --------------------------------------------------------------------------- detection styles


def test_style_any_k_lists_the_drawn_boxes_with_replacement_in_draw_order() -> None:
    r = DETECTION.render(CUPS, Draw(0, choice=(1, 2, 1, 1)), VOCAB)
    assert r.src_text == EMPTY_SRC.format("point out the location of any 2 cup.")
    assert r.tgt_text == f" there are 2 cup. here are 2 of them.\n- region: {A}\n- region: {A}"
    r = DETECTION.render(CUPS, Draw(0, choice=(1, 1, 0)), VOCAB)
    assert r.tgt_text == f" there are 2 cup. here are 1 of them.\n- region: {B}"
    assert (r.style.name, r.turn) == ("any_k", 0)


def test_style_any_more_lists_every_box() -> None:
    r = DETECTION.render(CUPS, Draw(1, choice=(1, 5)), VOCAB)
    assert r.src_text == EMPTY_SRC.format("point out the location of any 5 cup.")
    assert r.tgt_text == f" there are only 2 cup.\n- region: {B}\n- region: {A}"


def test_style_where_and_how_many() -> None:
    r = DETECTION.render(CUPS, Draw(2, choice=(1,)), VOCAB)
    assert r.src_text == ' \n#instruction: where are cup located?\n#context: ""'
    assert r.tgt_text == f" there are 2 cup.\n- region: {B}\n- region: {A}"
    r = DETECTION.render(CUPS, Draw(3, choice=(1,)), VOCAB)
    assert r.src_text == EMPTY_SRC.format("how many cup are there? where are they located?")
    assert r.tgt_text == f" there are 2 cup.\n- region: {B}\n- region: {A}"


def test_slash_in_a_category_is_spoken_as_or() -> None:
    r = DETECTION.render(CUPS, Draw(3, choice=(0,)), VOCAB)
    assert r.src_text == (
        ' \n#instruction: how many bottle or jar are there? where are they located?\n#context: ""'
    )
    assert r.tgt_text == f" there are 1 bottle or jar.\n- region: {C}"


def test_style_absent_names_a_vocabulary_category_not_in_the_image() -> None:
    # ticket t names absent[t * 2 >> 32]: 0 -> "Apple", 2**31 -> "Dog"
    r = DETECTION.render(CUPS, Draw(4, choice=(0,)), VOCAB)
    assert r.src_text == EMPTY_SRC.format("how many apple are there? where are they located?")
    assert r.tgt_text == " there is no apple."
    r = DETECTION.render(CUPS, Draw(4, choice=(2**31,)), VOCAB)
    assert r.tgt_text == " there is no dog."
    assert DETECTION.render(CUPS, Draw(4, choice=(2**32 - 1,)), VOCAB).tgt_text == (
        " there is no dog."
    )
    slash = RenderOptions(vocabularies={"openimages": ("Cup", "Salt/pepper")})
    one_cup = detection(100, 100, [("Cup", (10, 10, 50, 50))])
    assert DETECTION.render(one_cup, Draw(4, choice=(7,)), slash).tgt_text == (
        " there is no salt or pepper."
    )


def test_boxes_are_sorted_on_normalized_coordinates() -> None:
    # 100 x 1000 image: by x1*100 + y1 in pixels Q (1200) would precede P (1900); on
    # normalized coordinates (TiO's last code) P (10.9) precedes Q (12.0).
    #   P (10, 900, 20, 950): .1 -> 100, .9 -> 899.1 -> 899, .2 -> 199.8 -> 200, .95 -> 949
    #   Q (12, 0, 30, 100):   .12 -> 119.88 -> 120, 0 -> clip .001 -> 1, .3 -> 300, .1 -> 100
    dogs = detection(100, 1000, [("Dog", (12, 0, 30, 100)), ("Dog", (10, 900, 20, 950))])
    r = DETECTION.render(dogs, Draw(2, choice=(0,)), VOCAB)
    assert r.tgt_text == (
        " there are 2 dog.\n- region: <bin_100> <bin_899> <bin_200> <bin_949>"
        "\n- region: <bin_120> <bin_1> <bin_300> <bin_100>"
    )


def test_upper_case_names_are_lower_cased() -> None:
    rec = detection(1000, 500, [("Teddy Bear", (100, 50, 300, 250))])
    r = DETECTION.render(rec, Draw(2, choice=(0,)), VOCAB)
    assert r.src_text == EMPTY_SRC.format("where are teddy bear located?")
    assert r.tgt_text == f" there are 1 teddy bear.\n- region: {B}"


@pytest.mark.parametrize(
    "draw",
    [
        Draw(0, choice=(1, 3, 0, 0, 0)),  # k > num
        Draw(0, choice=(1, 2, 0)),  # k boxes announced, one given
        Draw(0, choice=(1, 1, 2)),  # no box 2
        Draw(1, choice=(1, 2)),  # m must be num+1..num+4
        Draw(1, choice=(1, 7)),
        Draw(2, choice=(2,)),  # no category 2
        Draw(4, choice=(2**32,)),
    ],
)
def test_invalid_draws_are_render_errors(draw: Draw) -> None:
    with pytest.raises(RenderError) as err:
        DETECTION.render(CUPS, draw, VOCAB)
    assert err.value.code == "draw_invalid"


def test_absent_without_vocabulary_or_absent_category_is_a_render_error() -> None:
    with pytest.raises(RenderError) as err:
        DETECTION.render(CUPS, Draw(4, choice=(0,)), RenderOptions())
    assert err.value.code == "vocabulary_missing"
    full = RenderOptions(vocabularies={"openimages": ("Bottle/jar", "Cup")})
    with pytest.raises(RenderError) as err:
        DETECTION.render(CUPS, Draw(4, choice=(0,)), full)
    assert err.value.code == "no_absent_category"


@pytest.mark.slow
def test_draw_follows_tio_distributions() -> None:
    styles: Counter[int] = Counter()
    ks: Counter[int] = Counter()
    ms: Counter[int] = Counter()
    n = 3000
    for seed in range(n):
        d = DETECTION.draw(CUPS, random.Random(seed))
        assert d == DETECTION.draw(CUPS, random.Random(seed))  # reproducible
        styles[d.style] += 1
        DETECTION.render(CUPS, d, VOCAB)  # every draw renders
        if d.style in (0, 1):
            num = 1 if d.choice[0] == 0 else 2
            if d.style == 0:
                k = d.choice[1]
                assert 1 <= k <= num and len(d.choice) == 2 + k
                assert all(0 <= i < num for i in d.choice[2:])
                ks[k] += num == 2
            else:
                assert num + 1 <= d.choice[1] <= num + 4
                ms[d.choice[1] - num] += 1
    for style, weight in enumerate((2, 2, 3, 2, 1)):
        assert abs(styles[style] / n - weight / 10) < 0.03, styles
    assert set(ms) == {1, 2, 3, 4}
    assert ks[1] > 0 and ks[2] > 0
    assert DETECTION.draw(CUPS, random.Random(0), style=2).style == 2


def test_expand_is_bounded_fixed_and_keyed_injectively() -> None:
    draws = DETECTION.expand(CUPS)
    # per category (jar: 1 box, cups: 2): any_k k=1..num, any_more m=num+1..num+4, where,
    # how_many; and one absent draw
    assert [d.style for d in draws] == [0] * 3 + [1] * 8 + [2] * 2 + [3] * 2 + [4]
    assert draws[:3] == [
        Draw(0, choice=(0, 1, 0)),
        Draw(0, choice=(1, 1, 0)),
        Draw(0, choice=(1, 2, 0, 1)),
    ]
    assert draws == DETECTION.expand(CUPS)
    assert len({d.key_suffix() for d in draws}) == len(draws)
    for d in draws:
        DETECTION.render(CUPS, d, VOCAB)
    assert [d.style for d in DETECTION.expand(CUPS, style=2)] == [2, 2]
    assert DETECTION.unrenderable_styles(CUPS) == []
    assert DETECTION.target_box(CUPS) is None


# --------------------------------------------------------------------------- existence


def test_existence_default_wording() -> None:
    r = EXISTENCE.render(CUPS, Draw(0, choice=(1,)), VOCAB)
    assert (r.src_text, r.tgt_text) == (' \n#instruction: is there a cup?\n#context: ""', " yes.")
    r = EXISTENCE.render(CUPS, Draw(0, choice=(0,)), VOCAB)
    assert r.src_text == ' \n#instruction: is there a bottle or jar?\n#context: ""'
    r = EXISTENCE.render(CUPS, Draw(1, choice=(2**31,)), VOCAB)
    assert (r.src_text, r.tgt_text) == (' \n#instruction: is there a dog?\n#context: ""', " no.")
    assert (r.style.name, r.turn) == ("absent", 0)


def test_existence_wording_comes_from_the_recipe() -> None:
    options = RenderOptions(
        vocabularies=VOCAB.vocabularies,
        extra={
            "existence": {
                "question": "Do you see a {category} here?",
                "yes": "Yes, there is a {category}.",
                "no": "No.",
            }
        },
    )
    r = EXISTENCE.render(CUPS, Draw(0, choice=(0,)), options)
    assert r.src_text == ' \n#instruction: do you see a bottle or jar here?\n#context: ""'
    assert r.tgt_text == " yes, there is a bottle or jar."
    r = EXISTENCE.render(CUPS, Draw(1, choice=(0,)), options)
    assert (r.src_text, r.tgt_text) == (
        ' \n#instruction: do you see a apple here?\n#context: ""',
        " no.",
    )


@pytest.mark.parametrize(
    "existence",
    [
        {"question": "is there a {object}?"},
        {"question": "is there a {0}?"},
        {"yes": ""},
        {"no": 3},
        {"question": "is there a {category?"},
        {"answer": "yes"},
        "is there a {category}?",
    ],
)
def test_bad_existence_templates_are_render_errors(existence: object) -> None:
    options = RenderOptions(vocabularies=VOCAB.vocabularies, extra={"existence": existence})
    with pytest.raises(RenderError) as err:
        EXISTENCE.render(CUPS, Draw(0, choice=(0,)), options)
    assert err.value.code == "template_invalid"


def test_existence_draw_and_expand() -> None:
    styles = Counter(EXISTENCE.draw(CUPS, random.Random(s)).style for s in range(2000))
    assert abs(styles[0] / 2000 - 0.5) < 0.05
    draws = EXISTENCE.expand(CUPS)
    assert draws[:2] == [Draw(0, choice=(0,)), Draw(0, choice=(1,))]
    negatives = [EXISTENCE.render(CUPS, d, VOCAB).src_text for d in draws[2:]]
    # as many negatives as categories, naming distinct absent categories
    assert sorted(negatives) == sorted(
        EMPTY_SRC.format(f"is there {c}?") for c in ("an apple", "a dog")
    )
    assert len({d.key_suffix() for d in draws}) == len(draws)


# --------------------------------------------------------------------------- class list, ids


def test_v6_and_v7_class_lists(tmp_path: Path) -> None:
    v6 = tmp_path / "class-descriptions-boxable.csv"
    v6.write_text('/m/011k07,Tortoise\n/m/018xm,Ball\n/m/0cmx8,"Drill (Tool)"\n')
    v7 = tmp_path / "oidv7-class-descriptions-boxable.csv"
    v7.write_text("LabelName,DisplayName\n/m/018xm,Ball (Object)\n/m/011k07,Tortoise\n")
    assert read_class_list(v6, "v6").names == {
        "/m/011k07": "Tortoise",
        "/m/018xm": "Ball",
        "/m/0cmx8": "Drill (Tool)",
    }
    classes = read_class_list(v7, "v7")
    assert classes.names == {"/m/018xm": "Ball (Object)", "/m/011k07": "Tortoise"}
    assert classes.vocabulary() == ("Ball (Object)", "Tortoise")
    bad = tmp_path / "bad.csv"
    for text in ("/m/1,A\n/m/1,B\n", "/m/1\n", "/m/1,A,B\n", ""):
        bad.write_text(text)
        with pytest.raises(OpenImagesSetupError):
            read_class_list(bad, "v6")


@needs_real
def test_the_hierarchy_json_is_not_a_class_list(tmp_path: Path) -> None:
    oi = tmp_path / "openimages"
    (oi / "test").mkdir(parents=True)
    (oi / "bbox_labels_600_hierarchy.json").write_bytes(
        (REAL / "bbox_labels_600_hierarchy.json").read_bytes()
    )
    (oi / "test-annotations-bbox.csv").write_text(REAL_CSV.read_text().splitlines()[0] + "\n")
    with pytest.raises(SourceNotFoundError, match="not a class list"):
        make_adapter(tmp_path).discover()


# --------------------------------------------------------------------------- real sample


REAL_LABELS = {  # the six labels of the real test subset (names as in the boxable list)
    "/m/031n1": "Human foot",
    "/m/02p0tk3": "Human body",
    "/m/0dzf4": "Human mouth",
    "/m/0k65p": "Human hand",
    "/m/04hgtk": "Human head",
    "/m/035r7c": "Human leg",
}


def real_rows() -> list[dict[str, str]]:
    with REAL_CSV.open(newline="") as fh:
        return list(csv.DictReader(fh))


def real_root(tmp_path: Path, with_images: list[str]) -> Path:
    """A source folder with a class list of the sample's labels and tiny images for some
    of its ImageIDs; the box CSV is read in place (see real_files)."""
    oi = tmp_path / "openimages"
    (oi / "test").mkdir(parents=True)
    (oi / "class-descriptions-boxable.csv").write_text(
        "".join(f"{k},{v}\n" for k, v in REAL_LABELS.items())
    )
    for key in with_images:
        Image.new("RGB", (160, 120), (90, 90, 90)).save(oi / "test" / f"{key}.jpg")
    return tmp_path


def real_files(buckets: int) -> list[InputFile]:
    rel = "openimages/test-annotations-bbox.csv"
    return [InputFile("test", REAL_CSV, rel, _layout("v6", b, buckets)) for b in range(buckets)]


@needs_real
def test_real_sample_groups_unsorted_rows_per_image(tmp_path: Path) -> None:
    rows = real_rows()
    keys = [r["ImageID"] for r in rows]
    assert keys != sorted(keys)  # grouped by label, as published
    by_image: dict[str, list[tuple[int, dict[str, str]]]] = {}
    for line, r in enumerate(rows, start=2):
        by_image.setdefault(r["ImageID"], []).append((line, r))
    with_images = sorted(by_image, key=lambda k: -len(by_image[k]))[:3]
    root = real_root(tmp_path, with_images)
    records, rejects, _ = read_all(make_adapter(root), root, real_files(1))
    # every image is one record or one reject (the others have no image file here)
    assert {r.record_id for r in records} == set(with_images)
    assert len(records) + len(rejects) == len(by_image) == 2281
    assert Counter(r.reason for r in rejects) == {"image_missing": 2281 - 3}
    assert all(r.image_id == f"openimages.{r.record_id}" for r in rejects)
    for rec in records:
        lines = by_image[rec.record_id]
        assert rec.provenance.line == lines[0][0]
        assert [o.id for o in rec.objects] == [str(line) for line, _ in lines]
        for obj, (_, row) in zip(rec.objects, lines, strict=True):
            assert obj.category == REAL_LABELS[row["LabelName"]]
            expected = (
                float(row["XMin"]) * 160,
                float(row["YMin"]) * 120,
                float(row["XMax"]) * 160,
                float(row["YMax"]) * 120,
            )
            assert obj.box == pytest.approx(expected)
        assert rec.image.global_id == f"openimages.{rec.record_id}"
        assert (rec.image.width, rec.image.height) == (160, 120)


@needs_real
def test_buckets_partition_the_images(tmp_path: Path) -> None:
    root = real_root(tmp_path, [])
    adapter = make_adapter(root)
    whole = {r.record_id for r in read_all(adapter, root, real_files(1))[1]}
    seen: list[str] = []
    for f in real_files(4):
        bucket = int(f.layout.split("-")[-3])
        ids = [r.record_id for r in read_all(adapter, root, [f])[1]]
        assert all(bucket_of(i, 4) == bucket for i in ids)
        assert ids == sorted(ids)  # each bucket in image order
        seen += ids
    assert sorted(seen) == sorted(whole) and len(seen) == len(whole)


@needs_real
def test_image_ids_restrict_the_images(tmp_path: Path) -> None:
    rows = real_rows()
    chosen = sorted({r["ImageID"] for r in rows})[:5]
    root = real_root(tmp_path, [])
    (root / "ids.txt").write_text("\n".join([chosen[0].upper(), *chosen[1:], ""]))
    adapter = make_adapter(root, image_ids="ids.txt")
    _, rejects, _ = read_all(adapter, root, real_files(2))
    assert sorted(r.record_id for r in rejects) == chosen
    # TiO's list of evaluation ids (JSON, global ids of several sources): its coco ids are
    # skipped, and none of its OpenImages ids is in this subset
    (root / "tio.json").write_bytes((REAL / "test_images.json").read_bytes())
    adapter = make_adapter(root, image_ids="tio.json")
    assert len(adapter.wanted_ids()) == 1987
    assert read_all(adapter, root, real_files(1))[:2] == ([], [])
    (root / "bad.json").write_text('["openimages.0cebb6e70884dc6d", "zz"]')
    with pytest.raises(OpenImagesSetupError, match="entry 1"):
        make_adapter(root, image_ids="bad.json").wanted_ids()


# --------------------------------------------------------------------------- demo tree


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, int], list[dict]]:
    root = tmp_path_factory.mktemp("oi") / "demo"
    rejects: list[dict] = []
    counts = write_openimages(_Run(root, 0), 1, True, rejects)
    return root, counts, rejects


@pytest.fixture(scope="module")
def clean_demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("oi") / "clean"
    write_openimages(_Run(root, 0), 1, False, [])
    return root


def identity(records: list[Detection]) -> list[tuple]:
    return sorted(
        (r.split, r.record_id, r.image.sha256, tuple((o.category, o.box) for o in r.objects))
        for r in records
    )


def test_demo_is_read_with_every_planted_reject_at_its_line(demo) -> None:
    root, counts, expected = demo
    records, rejects, counters = read_all(make_adapter(root), root)
    assert Counter(f"openimages/{r.split}" for r in records) == counts
    assert counts == {f"openimages/{s}": n for s, n in OPENIMAGES_IMAGES.items()}
    got = sorted((r.file, r.line, r.reason) for r in rejects)
    assert got == sorted((e["file"], e["line"], e["reason"]) for e in expected)
    assert {e["reason"] for e in expected} >= {
        "record_invalid",
        "label_unknown",
        "image_missing",
        "box_inverted",
    }
    assert counters["csv/blank_lines"] == 1
    assert counters["box_dropped/box_degenerate"] == 1


def test_demo_good_records_do_not_depend_on_bad_records(demo, clean_demo: Path) -> None:
    root, _, _ = demo
    bad, _, _ = read_all(make_adapter(root), root)
    good, rejects, counters = read_all(make_adapter(clean_demo), clean_demo)
    assert identity(bad) == identity(good) and rejects == [] and not counters
    assert [r.provenance for r in bad] == [r.provenance for r in good]


def test_demo_variants_give_the_same_records(demo, clean_demo: Path) -> None:
    base = identity(read_all(make_adapter(clean_demo), clean_demo)[0])
    for variant in ("variants/openimages-v7", "variants/openimages-v5"):
        adapter = make_adapter(clean_demo, path=variant)
        assert identity(read_all(adapter, clean_demo)[0]) == base
    v7_path = "variants/openimages-v7"
    v6 = make_adapter(clean_demo, absent_categories="class_list")
    v7 = make_adapter(clean_demo, path=v7_path, absent_categories="class_list")
    assert "Ball" in v6.vocabulary() and "Ball (Object)" in v7.vocabulary()
    assert len(v6.vocabulary()) == len(v7.vocabulary()) == 601
    assert v6.category_aliases() == v7.category_aliases() == {}
    # TiO's names (the default) whatever the list; V7's Ball (Object) is TiO's Ball
    tio = make_adapter(clean_demo, path=v7_path)
    assert tio.vocabulary() == make_adapter(clean_demo).vocabulary() == tio_names()
    assert tio.category_aliases() == {"Ball (Object)": "Ball"}
    assert make_adapter(clean_demo).category_aliases() == {}
    assert {f.rel for f in make_adapter(clean_demo, path="variants/openimages-v5").discover()} >= {
        "variants/openimages-v5/train-annotations-bbox.csv"
    }


def test_demo_files_look_like_the_published_ones(clean_demo: Path) -> None:
    text = (clean_demo / "openimages" / "oidv6-train-annotations-bbox.csv").read_text()
    header, *lines = text.splitlines()
    assert header.split(",") == [
        "ImageID", "Source", "LabelName", "Confidence", "XMin", "XMax", "YMin", "YMax",
        "IsOccluded", "IsTruncated", "IsGroupOf", "IsDepiction", "IsInside",
    ]  # fmt: skip
    ids = [line.split(",")[0] for line in lines]
    labels = [line.split(",")[2] for line in lines]
    assert labels == sorted(labels) and ids != sorted(ids)  # grouped by label
    first, last = {}, {}
    for i, key in enumerate(ids):
        first.setdefault(key, i)
        last[key] = i
    assert any(last[k] - first[k] + 1 > ids.count(k) for k in first)  # rows scattered
    assert re.search(r",\d\.\d*[0-9]{12,}", text)  # float noise
    assert re.search(r",\d(\.\d+)?e-0\d,", text)  # exponent notation
    v6 = (clean_demo / "openimages" / "class-descriptions-boxable.csv").read_text()
    v7 = (clean_demo / "variants/openimages-v7/oidv7-class-descriptions-boxable.csv").read_text()
    assert not v6.startswith("LabelName") and v7.startswith("LabelName,DisplayName\n")
    names = [line.split(",", 1)[1] for line in v7.splitlines()[1:]]
    assert names == sorted(names)


def test_demo_images_show_the_boxes(clean_demo: Path) -> None:
    records, _, _ = read_all(make_adapter(clean_demo), clean_demo)
    checked = 0
    for rec in records:
        with Image.open(clean_demo / rec.image.path) as im:
            pixels = im.convert("RGB")
            for obj in rec.objects:
                x1, y1, x2, y2 = obj.box
                cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
                covered = any(
                    o is not obj
                    and (o.box[2] - o.box[0]) * (o.box[3] - o.box[1]) <= (x2 - x1) * (y2 - y1)
                    and o.box[0] - 2 <= cx <= o.box[2] + 2
                    and o.box[1] - 2 <= cy <= o.box[3] + 2
                    for o in rec.objects
                )
                if covered:  # a smaller box is drawn over this one's centre
                    continue
                got = pixels.getpixel((int(cx), int(cy)))
                want = category_colour(obj.category)
                assert max(abs(a - b) for a, b in zip(got, want, strict=True)) < 40
                checked += 1
    assert checked > 100


def test_demo_image_ids_never_collide_with_invig(tmp_path: Path, clean_demo: Path) -> None:
    alone = tmp_path / "invig_alone"
    _write_invig(_Run(alone, 0), 1, False, [])
    invig = {p.relative_to(alone): p.read_bytes() for p in (alone / "openimages").rglob("*.jpg")}
    ours_alone = identity(read_all(make_adapter(clean_demo), clean_demo)[0])
    for invig_first in (True, False):
        root = tmp_path / f"both_{invig_first}"
        run = _Run(root, 0)
        writers = [partial(_write_invig, run), partial(write_openimages, run)]
        for write in writers if invig_first else writers[::-1]:
            write(1, False, [])
        files = {p.relative_to(root): p.read_bytes() for p in (root / "openimages").rglob("*.jpg")}
        assert all(files[rel] == data for rel, data in invig.items())  # InViG's images intact
        records, _, _ = read_all(make_adapter(root), root)
        assert identity(records) == ours_alone  # ours too (same ids, same pixels)
        assert len(files) == len(invig) + len(records)


def test_demo_is_deterministic(tmp_path: Path) -> None:
    def tree(root: Path) -> dict[str, bytes]:
        write_openimages(_Run(root, 3), 1, True, [])
        return {
            p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()
        }

    assert tree(tmp_path / "a") == tree(tmp_path / "b")


# --------------------------------------------------------------------------- adapter options


def test_drop_boxes_with_flags(clean_demo: Path) -> None:
    group_rows = 0
    for csv_file in (clean_demo / "openimages").glob("*-annotations-bbox.csv"):
        rows = csv_file.read_text().splitlines()[1:]
        group_rows += sum(1 for line in rows if line.split(",")[10] == "1")
    assert group_rows > 0
    every, _, _ = read_all(make_adapter(clean_demo), clean_demo)
    adapter = make_adapter(clean_demo, drop_boxes_with=["IsGroupOf"])
    records, rejects, counters = read_all(adapter, clean_demo)
    assert counters["box_dropped/IsGroupOf"] == group_rows
    kept = sum(len(r.objects) for r in records)
    assert kept + group_rows == sum(len(r.objects) for r in every)
    # an image whose every box is a group box is rejected, never silently lost
    assert len(records) + len(rejects) == len(every)
    assert all(r.reason == "boxes_all_dropped" for r in rejects)
    with pytest.raises(OpenImagesSetupError):
        make_adapter(clean_demo, drop_boxes_with=["IsBlue"])
    with pytest.raises(OpenImagesSetupError):
        make_adapter(clean_demo, bucket_mib=0)


def test_small_buckets_give_the_same_records(clean_demo: Path) -> None:
    adapter = make_adapter(clean_demo, bucket_mib=0.002)  # about 2 KB of CSV per scan task
    files = adapter.discover()
    assert len(files) > 6 and len({f.layout for f in files if f.split == "train"}) > 2
    assert identity(read_all(adapter, clean_demo)[0]) == identity(
        read_all(make_adapter(clean_demo), clean_demo)[0]
    )


def test_discover_refuses_ambiguous_or_broken_layouts(tmp_path: Path) -> None:
    oi = tmp_path / "openimages"
    (oi / "train").mkdir(parents=True)
    header = "ImageID,Source,LabelName,Confidence,XMin,XMax,YMin,YMax\n"
    (oi / "class-descriptions-boxable.csv").write_text("/m/01g317,Person\n")
    with pytest.raises(SourceNotFoundError, match="no OpenImages box CSV"):
        make_adapter(tmp_path).discover()
    (oi / "train-annotations-bbox.csv").write_text(header)
    assert [f.split for f in make_adapter(tmp_path).discover()] == ["train"]
    (oi / "oidv6-train-annotations-bbox.csv").write_text(header)
    with pytest.raises(SourceNotFoundError, match="two train box files"):
        make_adapter(tmp_path).discover()
    (oi / "train-annotations-bbox.csv").unlink()
    (oi / "oidv7-class-descriptions-boxable.csv").write_text("LabelName,DisplayName\n/m/1,A\n")
    with pytest.raises(SourceNotFoundError, match="both"):
        make_adapter(tmp_path).discover()
    (oi / "oidv7-class-descriptions-boxable.csv").unlink()
    (oi / "oidv6-train-annotations-bbox.csv").write_text("ImageID,LabelName,XMin,YMin\n")
    with pytest.raises(SourceNotFoundError, match="XMax, YMax"):
        make_adapter(tmp_path).discover()


def test_exif_rotated_image_turns_its_boxes(tmp_path: Path) -> None:
    oi = tmp_path / "openimages"
    (oi / "train").mkdir(parents=True)
    (oi / "class-descriptions-boxable.csv").write_text("/m/01g317,Person\n")
    key = "00000000000000aa"
    (oi / "oidv6-train-annotations-bbox.csv").write_text(
        "ImageID,Source,LabelName,Confidence,XMin,XMax,YMin,YMax\n"
        f"{key},xclick,/m/01g317,1,0.25,0.75,0.1,0.5\n"
    )
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise for display
    buf = io.BytesIO()
    Image.new("RGB", (200, 100), (10, 200, 10)).save(buf, format="JPEG", exif=exif)
    (oi / "train" / f"{key}.jpg").write_bytes(buf.getvalue())
    (rec,), rejects, counters = read_all(make_adapter(tmp_path), tmp_path)
    assert rejects == [] and counters["exif/oriented"] == 1
    assert (rec.image.width, rec.image.height, rec.image.orientation) == (100, 200, 6)
    assert rec.objects[0].box == pytest.approx(orient_box((50, 10, 150, 50), 200, 100, 6))


# --------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_build_with_detection_and_existence(demo, tmp_path: Path) -> None:
    root, counts, expected = demo
    recipe = tmp_path / "oi.yaml"
    recipe.write_text(
        """
version: 1
name: oi
seed: 0
sources:
  openimages: {adapter: openimages, path: openimages, options: {bucket_mib: 0.004}}
train_split: train
evaluation_splits: null
splits:
  train:
    round_total_to: 8
    tasks:
      - {source: openimages, task: openimages_detection, p: 1.0}
      - {source: openimages, task: openimages_existence, p: 1.0}
  test:
    round_total_to: 1
    draw: expand
    tasks:
      - {source: openimages, task: openimages_detection, p: 1.0, style: 2}
"""
    )
    out = tmp_path / "out"
    run_build(recipe, root, out, progress=False)
    report = validate_build(out)
    # validate accepts the detection target's "\n- region:" lines (_check_structure)
    assert report.ok, report.problems
    m = json.loads((out / "manifest.json").read_text())
    acc = m["sources"]["openimages"]
    n_records = sum(counts.values())
    assert acc["read"] == n_records + len(expected)
    assert acc["rejected"] == len(expected)
    assert acc["rejected_by_reason"] == dict(Counter(e["reason"] for e in expected))
    assert acc["used"] + acc["not_drawn"] + acc["excluded"] + acc["rejected"] == acc["read"]
    assert acc["counters"] == {"box_dropped/box_degenerate": 1, "csv/blank_lines": 1}
    assert sum(i["read"] for i in m["inputs"]) == acc["read"]
    assert len({i["layout"] for i in m["inputs"] if i["split"] == "train"}) > 1  # buckets
    assert m["splits"]["train"]["samples"] == 2 * counts["openimages/train"]
    test_records = [r for r in read_all(make_adapter(root), root)[0] if r.split == "test"]
    per_category = sum(len({o.category for o in r.objects}) for r in test_records)
    assert m["splits"]["test"]["samples"] == per_category  # style where: one per category
    lines = [json.loads(x) for x in (out / "rejects.jsonl").read_text().splitlines()]
    assert sorted((r["line"], r["reason"]) for r in lines) == sorted(
        (e["line"], e["reason"]) for e in expected
    )
    tasks = {c["task"] for c in m["counts"]}
    assert tasks == {"openimages_detection", "openimages_existence"}
    styles = {c["style"] for c in m["counts"] if c["split"] == "test"}
    assert styles == {"where"}


@pytest.mark.slow
def test_a_file_of_several_scan_tasks_is_hashed_once(demo_sources: Path, tmp_path: Path) -> None:
    """A CSV split into buckets is several scan tasks; only the first hashes the file, and
    the manifest gives every one of its entries that hash."""
    import hashlib

    from tio_data.pipeline import run_build

    recipe = tmp_path / "oi.yaml"
    recipe.write_text(
        "version: 1\nname: oi\nevaluation_splits: null\nsources:\n"
        "  openimages: {adapter: openimages, path: openimages, options: {bucket_mib: 0.001}}\n"
        "splits:\n  train:\n    tasks:\n"
        "      - {source: openimages, task: openimages_detection, p: 1}\n"
    )
    m = run_build(recipe, demo_sources, tmp_path / "out", progress=False).manifest
    train = [i for i in m["inputs"] if i["file"].endswith("train-annotations-bbox.csv")]
    assert len(train) > 1
    digest = hashlib.sha256((demo_sources / train[0]["file"]).read_bytes()).hexdigest()
    assert {i["sha256"] for i in train} == {digest}
