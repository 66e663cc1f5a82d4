"""Tests of the GuessWhat?! and InViG adapters and of the streaming readers under them.

Inputs are real records where they exist (``../shared/real-samples``, read in place, never
copied into the project), trees built in ``tmp_path`` by the tests, and the demo source trees
(``tests/conftest.py``), whose variants must all read to the same records as their primaries.
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import math
import shutil
import zlib
from collections import Counter
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from tio_data.adapters import get_adapter
from tio_data.adapters.base import Adapter, ReadContext, SourceNotFoundError
from tio_data.config.recipe import SourceSpec
from tio_data.core.images import embedded_path, to_shard_jpeg, verify_image
from tio_data.core.schema import GroundingGame, Reject
from tio_data.errors import TioDataError, UnknownNameError
from tio_data.io.readers import (
    BadItem,
    JsonLine,
    ParquetRow,
    Retraction,
    iter_json_lines,
    iter_parquet_rows,
)

REAL = Path(__file__).resolve().parents[2] / "shared" / "real-samples"
MAX_PIXELS = 100_000_000
JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
REAL_GAME_BOX = [536.47, 374.05, 78.15, 36.21]  # COCO xywh of object 179938 in the real line
GW_VARIANTS = ("variants/guesswhat-picture", "variants/guesswhat-hub")
INVIG_VARIANTS = ("variants/invig-hub-v2", "variants/invig-hub-v3", "variants/invig-raw")

# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------


def real_sample(rel: str) -> Path:
    path = REAL / rel
    if not path.exists():
        pytest.skip(f"real sample {rel} not found under {REAL} (shared samples absent)")
    return path


def make_adapter(
    name: str, root: Path, path: str, images: str | None = None, **options: Any
) -> Adapter:
    spec = SourceSpec(adapter=name, path=path, images=images, options=options)
    return get_adapter(name)(name, spec, root)


def read_all(
    adapter: Adapter, root: Path, images_dir: Path, **ctx_kw: Any
) -> tuple[list[GroundingGame | Reject], ReadContext]:
    ctx = ReadContext(sources_root=root, images_dir=images_dir, **ctx_kw)
    items: list[GroundingGame | Reject] = []
    for f in adapter.discover():
        items.extend(adapter.read(f, ctx))
    return items, ctx


def read_source(
    name: str, root: Path, path: str, images_dir: Path, **options: Any
) -> tuple[list[GroundingGame], list[Reject], ReadContext]:
    items, ctx = read_all(make_adapter(name, root, path, **options), root, images_dir)
    assert all(isinstance(i, GroundingGame | Reject) for i in items)
    games = [i for i in items if isinstance(i, GroundingGame)]
    rejects = [i for i in items if isinstance(i, Reject)]
    return games, rejects, ctx


def write_gz_lines(path: Path, lines: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(gzip.compress("".join(line + "\n" for line in lines).encode("utf-8")))


def write_parquet(path: Path, rows: list[dict[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), path)


def write_image(path: Path, size: tuple[int, int], fmt: str = "JPEG") -> bytes:
    path.parent.mkdir(parents=True, exist_ok=True)
    out = io.BytesIO()
    Image.new("RGB", size, (90, 140, 200)).save(out, format=fmt)
    path.write_bytes(out.getvalue())
    return out.getvalue()


def dialog_of(game: GroundingGame) -> list[tuple[str, str]]:
    return [(u.speaker, u.text) for u in game.dialog]


def assert_box(actual: tuple[float, ...], expected: list[float], tol: float = 1e-6) -> None:
    assert len(actual) == 4
    assert all(
        math.isclose(a, e, rel_tol=0, abs_tol=tol) for a, e in zip(actual, expected, strict=True)
    ), (
        actual,
        expected,
    )


def xywh_to_xyxy(b: list[float]) -> list[float]:
    return [b[0], b[1], b[0] + b[2], b[1] + b[3]]


# ---------------------------------------------------------------------------------------------
# GuessWhat?!: the real game line
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def real_game_line() -> str:
    lines = real_sample("guesswhat/quoted-records.jsonl").read_text(encoding="utf-8").splitlines()
    assert lines, "quoted-records.jsonl is empty"
    return lines[0]


def real_game_tree(tmp_path: Path, line: str) -> Path:
    """``tmp_path/src`` with the real line as guesswhat.train.jsonl.gz and a 640x426 image."""
    root = tmp_path / "src"
    write_gz_lines(root / "guesswhat" / "guesswhat.train.jsonl.gz", [line])
    write_image(root / "coco" / "train2014" / "COCO_train2014_000000175527.jpg", (640, 426))
    return root


def to_picture_variant(game: dict[str, Any]) -> dict[str, Any]:
    """The same game in the published "picture" variant (objects keyed by id, q/a pairs)."""
    image = game["image"]
    return {
        "dialogue_id": game["id"],
        "picture_id": image["id"],
        "picture": {
            k: image[k] for k in ("file_name", "flickr_url", "width", "coco_url", "height")
        },
        "object_id": game["object_id"],
        "objects": {
            str(o["id"]): {k: v for k, v in o.items() if k != "id"} | {"iscrowd": 0}
            for o in game["objects"]
        },
        "qas": [{"q": qa["question"], "a": qa["answer"], "id": qa["id"]} for qa in game["qas"]],
        "status": game["status"],
        "questioner_id": game["questioner_id"],
        "timestamp": game["timestamp"],
    }


def to_hub_row(game: dict[str, Any]) -> dict[str, Any]:
    """The same game as a row of the hub copy ``jxu124/guesswhat``."""
    target = next(o for o in game["objects"] if o["id"] == game["object_id"])
    info = {k: game[k] for k in ("id", "image", "status", "object_id", "questioner_id")}
    return {
        "raw_objects": json.dumps(game["objects"]),
        "raw_info": json.dumps(info),
        "dialog": [[qa["question"], qa["answer"]] for qa in game["qas"]],
        "bbox": xywh_to_xyxy(target["bbox"]),
        "category": target["category"],
        "global_image_id": f"coco.{game['image']['id']}",
        "image_path": f"train2014/{game['image']['file_name']}",
        "anns_id": str(game["object_id"]),
    }


def test_real_guesswhat_line(tmp_path: Path, real_game_line: str) -> None:
    root = real_game_tree(tmp_path, real_game_line)
    games, rejects, _ = read_source("guesswhat", root, "guesswhat", tmp_path / "img")
    assert rejects == []
    assert len(games) == 1
    g = games[0]
    assert (g.source, g.split, g.record_id, g.status) == ("guesswhat", "train", "2488", "success")
    assert g.image.global_id == "coco.175527"
    assert (g.image.width, g.image.height) == (640, 426)
    assert g.image.path == "coco/train2014/COCO_train2014_000000175527.jpg"
    assert g.image.embedded_sha256 is None
    assert g.target_id == "179938"
    x, y, w, h = REAL_GAME_BOX
    assert_box(g.target.box, [x, y, x + w, y + h], tol=1e-9)
    assert g.target.category == "boat"
    assert [o.id for o in g.objects] == ["1424479", "622400", "179938", "180748"]
    assert_box(g.objects[0].box, [398.57, 286.02, 398.57 + 136.26, 286.02 + 87.92], tol=1e-9)
    assert dialog_of(g) == [
        ("agent", "is it in the sky?"),
        ("human", "No"),
        ("agent", "is it the umbrella?"),
        ("human", "No"),
        ("agent", "is it the ocean?"),
        ("human", "No"),
        ("agent", "is it the lifeboat?"),
        ("human", "Yes"),
    ]
    assert (g.provenance.file, g.provenance.line) == ("guesswhat/guesswhat.train.jsonl.gz", 1)
    assert g.provenance.row is None and g.provenance.item is None


def test_real_guesswhat_line_in_other_variants_reads_the_same(
    tmp_path: Path, real_game_line: str
) -> None:
    root = real_game_tree(tmp_path, real_game_line)
    game = json.loads(real_game_line)
    write_gz_lines(
        root / "picture" / "guesswhat.train.jsonl.gz", [json.dumps(to_picture_variant(game))]
    )
    write_parquet(root / "hub" / "data" / "train-00000-of-00001.parquet", [to_hub_row(game)])

    (primary,), _, _ = read_source("guesswhat", root, "guesswhat", tmp_path / "img")
    (picture,), rej_p, _ = read_source(
        "guesswhat", root, "picture", tmp_path / "img", images="coco"
    )
    (hub,), rej_h, _ = read_source("guesswhat", root, "hub", tmp_path / "img", images="coco")
    assert rej_p == rej_h == []
    expected = primary.model_dump(exclude={"provenance"})
    assert picture.model_dump(exclude={"provenance"}) == expected
    assert hub.model_dump(exclude={"provenance"}) == expected
    assert (picture.provenance.file, picture.provenance.line) == (
        "picture/guesswhat.train.jsonl.gz",
        1,
    )
    assert hub.provenance.file == "hub/data/train-00000-of-00001.parquet"
    assert (hub.provenance.row, hub.provenance.line) == (0, None)

    # raw_objects as a dict keyed by the object id (the "picture" form) reads the same
    row = to_hub_row(game)
    row["raw_objects"] = json.dumps({str(o["id"]): o for o in game["objects"]})
    write_parquet(root / "hub2" / "data" / "train-00000-of-00001.parquet", [row])
    (hub2,), rej, _ = read_source("guesswhat", root, "hub2", tmp_path / "img", images="coco")
    assert rej == [] and hub2.model_dump(exclude={"provenance"}) == expected


def test_real_guesswhat_line_status_and_size_checks(tmp_path: Path, real_game_line: str) -> None:
    root = real_game_tree(tmp_path, real_game_line)
    game = json.loads(real_game_line)
    failed = game | {"status": "failure", "id": 2489}
    wrong_size = game | {"id": 2490, "image": game["image"] | {"height": 427}}
    write_gz_lines(
        root / "guesswhat" / "guesswhat.train.jsonl.gz",
        [real_game_line, json.dumps(failed), json.dumps(wrong_size)],
    )
    games, rejects, _ = read_source("guesswhat", root, "guesswhat", tmp_path / "img")
    assert [g.record_id for g in games] == ["2488"]
    assert [(r.reason, r.line, r.record_id) for r in rejects] == [
        ("status_filtered", 2, "2489"),
        ("image_size_mismatch", 3, "2490"),
    ]
    assert all(r.file == "guesswhat/guesswhat.train.jsonl.gz" for r in rejects)
    assert "640x427" in rejects[1].detail and "640x426" in rejects[1].detail

    games, rejects, _ = read_source("guesswhat", root, "guesswhat", tmp_path / "img", status=None)
    assert [g.record_id for g in games] == ["2488", "2489"]
    assert games[1].status == "failure"
    assert [r.reason for r in rejects] == ["image_size_mismatch"]


# ---------------------------------------------------------------------------------------------
# Real COCO files that are PNG data behind a .jpg name
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["COCO_val2014_000000250993.jpg", "COCO_val2014_000000328238.jpg"])
def test_real_png_named_jpg_coco_image(tmp_path: Path, real_game_line: str, name: str) -> None:
    real = real_sample(f"coco-images/{name}")
    data = real.read_bytes()
    assert data.startswith(PNG_MAGIC), "the sample is expected to be PNG data named .jpg"
    with Image.open(real) as im:
        width, height = im.size
    root = tmp_path / "src"
    image_path = root / "coco" / "val2014" / name
    image_path.parent.mkdir(parents=True)
    shutil.copyfile(real, image_path)
    image_id = int(name.rsplit("_", 1)[1].split(".")[0])
    game = json.loads(real_game_line)
    game["image"] |= {"file_name": name, "id": image_id, "width": width, "height": height}
    write_gz_lines(root / "guesswhat" / "guesswhat.valid.jsonl.gz", [json.dumps(game)])

    games, rejects, _ = read_source("guesswhat", root, "guesswhat", tmp_path / "img")
    assert rejects == []
    (g,) = games
    assert g.split == "validation"
    assert g.image.global_id == f"coco.{image_id}"
    assert g.image.path == f"coco/val2014/{name}"
    assert (g.image.width, g.image.height) == (width, height)

    info = verify_image(image_path.read_bytes(), max_pixels=MAX_PIXELS)
    assert (info.format, info.width, info.height) == ("PNG", width, height)
    shard = to_shard_jpeg(data, max_pixels=MAX_PIXELS)
    assert shard.converted is True
    assert shard.source_format == "PNG"
    assert shard.jpeg.startswith(JPEG_MAGIC)
    assert shard.sha256 == hashlib.sha256(shard.jpeg).hexdigest()
    assert (shard.width, shard.height) == (width, height)
    with Image.open(io.BytesIO(shard.jpeg)) as im:
        assert (im.format, im.size, im.mode) == ("JPEG", (width, height), "RGB")


# ---------------------------------------------------------------------------------------------
# InViG: a real OpenImages JPEG in each hub schema
# ---------------------------------------------------------------------------------------------

REAL_INVIG_BOX = [120.5, 80.25, 410.0, 400.75]  # pixel xyxy on the 640x430 image
OTHER_INVIG_BOX = [10.0, 12.0, 100.0, 200.0]
REAL_INVIG_DIALOG = [
    ["", "i'd like something to drink, please."],
    ["do you mean the cup on the left?", "no, the one on the right."],
    ["this one?", "yes."],
]
EXPECTED_INVIG_DIALOG = [
    ("human", "i'd like something to drink, please."),
    ("agent", "do you mean the cup on the left?"),
    ("human", "no, the one on the right."),
    ("agent", "this one?"),
    ("human", "yes."),
]


@pytest.fixture
def real_invig_image() -> tuple[bytes, str]:
    path = real_sample("invig/image.jpg")
    categories = json.loads(real_sample("invig/object_categories.json").read_text("utf-8"))
    assert "Teddy bear" in categories  # a real InViG category name, used as the label
    return path.read_bytes(), "Teddy bear"


def test_real_invig_jpeg_hub_v1(tmp_path: Path, real_invig_image: tuple[bytes, str]) -> None:
    data, category = real_invig_image
    root = tmp_path / "src"
    (root / "openimages" / "train").mkdir(parents=True)
    (root / "openimages" / "train" / "image.jpg").write_bytes(data)
    anns = [
        {"bbox": OTHER_INVIG_BOX, "category": "Cup"},
        {"bbox": REAL_INVIG_BOX, "category": category},
    ]
    row = {
        "id": "4242",
        "dialog": REAL_INVIG_DIALOG,
        "dialog_cn": [
            ["", "我想喝点东西。"],
            ["左边的杯子？", "不，右边的。"],
            ["这个？", "是的。"],
        ],
        "bbox": REAL_INVIG_BOX,
        "category": category,
        "image_path": "train/image.jpg",
        "global_image_id": "openimages.0123456789ABCDEF",
        "raw_target": [1],
        "raw_anns": json.dumps(anns),
    }
    write_parquet(root / "invig" / "data" / "train-00000-of-00001.parquet", [row])
    games, rejects, ctx = read_source("invig", root, "invig", tmp_path / "img")
    assert rejects == []
    (g,) = games
    assert (g.source, g.split, g.record_id, g.status) == ("invig", "train", "4242", None)
    assert g.image.global_id == "openimages.0123456789abcdef"  # normalized: lower-case hex
    assert (g.image.width, g.image.height) == (640, 430)
    assert g.image.path == "openimages/train/image.jpg"
    assert g.target.category == category
    assert_box(g.target.box, REAL_INVIG_BOX, tol=0)
    # the candidate list holds the other annotation, not the target twice
    assert [(o.id, o.category) for o in g.objects] == [("target", category), ("ann0", "Cup")]
    assert_box(g.objects[1].box, OTHER_INVIG_BOX, tol=0)
    assert dialog_of(g) == EXPECTED_INVIG_DIALOG
    assert (g.provenance.file, g.provenance.row) == ("invig/data/train-00000-of-00001.parquet", 0)
    assert ctx.counters["bbox_convention/pixel"] == 2
    assert ctx.counters["bbox_convention/normalized"] == 0


def test_invig_hub_v1_image_paths_stay_under_the_roots(
    tmp_path: Path, real_invig_image: tuple[bytes, str]
) -> None:
    """A row's image path that is absolute or leaves the roots is a reject and is never
    read; an image folder the recipe names explicitly outside the sources root is read."""
    data, category = real_invig_image
    root = tmp_path / "src"
    (root / "openimages").mkdir(parents=True)
    elsewhere = tmp_path / "images-elsewhere" / "image.jpg"
    elsewhere.parent.mkdir()
    elsewhere.write_bytes(data)
    row = {
        "id": "1",
        "dialog": REAL_INVIG_DIALOG,
        "bbox": REAL_INVIG_BOX,
        "category": category,
        "image_path": str(elsewhere),
        "global_image_id": "openimages.0123456789abcdef",
    }
    rows = [row, row | {"id": "2", "image_path": "../../images-elsewhere/image.jpg"}]
    write_parquet(root / "invig" / "data" / "train-00000-of-00001.parquet", rows)
    games, rejects, _ = read_source("invig", root, "invig", tmp_path / "img")
    assert games == []
    assert [(r.reason, r.record_id) for r in rejects] == [
        ("path_outside_sources", "1"),
        ("path_outside_sources", "2"),
    ]

    rows = [row | {"image_path": "image.jpg"}]
    write_parquet(root / "invig" / "data" / "train-00000-of-00001.parquet", rows)
    games, rejects, _ = read_source(
        "invig", root, "invig", tmp_path / "img", images=str(elsewhere.parent)
    )
    assert rejects == []
    assert games[0].image.path == str(elsewhere)


@pytest.mark.parametrize("schema", ["hub-v2", "hub-v3"])
def test_real_invig_jpeg_embedded(
    tmp_path: Path, real_invig_image: tuple[bytes, str], schema: str
) -> None:
    data, category = real_invig_image
    width, height = 640, 430
    image = {"bytes": data, "path": "image.jpg"}
    if schema == "hub-v2":
        row: dict[str, Any] = {
            "dialog": REAL_INVIG_DIALOG,
            "dialog_cn": [],
            "bbox": REAL_INVIG_BOX,
            "image": image,
            "image_id": "0123456789abcdef",
        }
    else:
        x0, y0, x1, y1 = REAL_INVIG_BOX
        ref = {
            "bbox": [x0 / width, y0 / height, x1 / width, y1 / height],
            "category": category,
            "dialog": REAL_INVIG_DIALOG,
            "dialog_cn": [],
            "id": "4242",
        }
        info = {
            "file_name": "image.jpg",
            "height": height,
            "id": "0123456789abcdef",
            "width": width,
        }
        row = {"ref_list": [ref], "image_info": info, "image": image}
    root = tmp_path / "src"
    write_parquet(root / "invig" / "data" / "validation-00000-of-00001.parquet", [row])
    images_dir = tmp_path / "img"
    games, rejects, ctx = read_source("invig", root, "invig", images_dir)
    assert rejects == []
    (g,) = games
    assert g.split == "validation"
    assert g.image.global_id == "openimages.0123456789abcdef"
    assert (g.image.width, g.image.height) == (width, height)
    assert g.image.path is None
    digest = hashlib.sha256(data).hexdigest()
    assert g.image.embedded_sha256 == digest
    assert embedded_path(images_dir, digest).read_bytes() == data
    embedded = embedded_path(images_dir, digest).read_bytes()
    assert verify_image(embedded, max_pixels=MAX_PIXELS).format == "JPEG"
    assert_box(g.target.box, REAL_INVIG_BOX)
    assert dialog_of(g) == EXPECTED_INVIG_DIALOG
    if schema == "hub-v2":
        assert g.record_id == "0123456789abcdef-0"
        assert ctx.counters == Counter({"bbox_convention/pixel": 1})
    else:
        assert g.record_id == "4242"
        assert (g.provenance.row, g.provenance.item) == (0, 0)
        assert ctx.counters == Counter({"bbox_convention/normalized": 1})


# ---------------------------------------------------------------------------------------------
# Demo trees: every variant reads to the same records as its primary
# ---------------------------------------------------------------------------------------------


def by_split_and_id(games: list[GroundingGame]) -> dict[tuple[str, str], GroundingGame]:
    out = {(g.split, g.record_id): g for g in games}
    assert len(out) == len(games), "duplicate (split, record_id)"
    return out


def assert_same_game(a: GroundingGame, b: GroundingGame, *, category: bool = True) -> None:
    assert dialog_of(a) == dialog_of(b)
    assert_box(a.target.box, list(b.target.box))
    if category:  # hub v2 has no category column
        assert a.target.category == b.target.category
    assert a.image.global_id == b.image.global_id
    assert (a.image.width, a.image.height) == (b.image.width, b.image.height)
    assert a.status == b.status


@pytest.mark.slow
def test_guesswhat_variants_match_primary(demo_sources: Path, tmp_path: Path) -> None:
    root = demo_sources
    primary, rejects, _ = read_source("guesswhat", root, "guesswhat", tmp_path, status=None)
    assert rejects == []
    assert Counter(g.split for g in primary) == {"train": 120, "validation": 24, "test": 24}
    ref = by_split_and_id(primary)
    for variant in GW_VARIANTS:
        games, rejects, _ = read_source(
            "guesswhat", root, variant, tmp_path, images="coco", status=None
        )
        assert rejects == [], variant
        got = by_split_and_id(games)
        assert set(got) == set(ref), variant
        for key, g in got.items():
            p = ref[key]
            assert_same_game(g, p)
            assert g.target_id == p.target_id
            assert g.image.path == p.image.path
            assert [o.id for o in g.objects] == [o.id for o in p.objects]
            for go, po in zip(g.objects, p.objects, strict=True):
                assert_box(go.box, list(po.box))
            assert g.provenance.file.startswith(variant + "/")


def test_guesswhat_status_filter(demo_sources: Path, tmp_path: Path) -> None:
    everything, _, _ = read_source("guesswhat", demo_sources, "guesswhat", tmp_path, status=None)
    statuses = Counter(g.status for g in everything)
    assert set(statuses) == {"success", "failure", "incomplete"}
    not_success = {(g.split, g.record_id) for g in everything if g.status != "success"}
    for path in ("guesswhat", *GW_VARIANTS):
        games, rejects, _ = read_source("guesswhat", demo_sources, path, tmp_path, images="coco")
        assert {g.status for g in games} == {"success"}
        assert len(games) == statuses["success"]
        assert {r.reason for r in rejects} == {"status_filtered"}
        assert len(rejects) == len(not_success)
        # the reject names the game id (as the record would), in every variant
        assert {r.record_id for r in rejects} == {rid for _, rid in not_success}, path
        for r in rejects:
            assert r.file.startswith(path + "/")
            assert (r.line is None) != (r.row is None)  # a line (jsonl) or a row (parquet)
    # an explicit list keeps exactly those statuses
    games, rejects, _ = read_source(
        "guesswhat", demo_sources, "guesswhat", tmp_path, status=["failure", "incomplete"]
    )
    assert {(g.split, g.record_id) for g in games} == not_success
    assert len(rejects) == statuses["success"]


def test_invig_variants_match_primary(demo_sources: Path, tmp_path: Path) -> None:
    root = demo_sources
    primary, rejects, ctx = read_source("invig", root, "invig", tmp_path)
    assert rejects == []
    assert Counter(g.split for g in primary) == {"train": 100, "validation": 16, "test": 16}
    assert ctx.counters["bbox_convention/normalized"] == 0
    ref = by_split_and_id(primary)

    # hub v3 and the raw release carry the record ids
    for variant in ("variants/invig-hub-v3", "variants/invig-raw"):
        games, rejects, ctx = read_source("invig", root, variant, tmp_path, images="openimages")
        assert rejects == [], (variant, rejects[:3])
        got = by_split_and_id(games)
        assert set(got) == set(ref), variant
        for key, g in got.items():
            assert_same_game(g, ref[key])
        if variant.endswith("v3"):
            # v3 stores normalized boxes: every one was seen as such and converted to pixels
            assert ctx.counters["bbox_convention/normalized"] == len(games)
            assert ctx.counters["bbox_convention/pixel"] == 0
            for key, g in got.items():
                image_file = root / ref[key].image.path
                assert (
                    g.image.embedded_sha256 == hashlib.sha256(image_file.read_bytes()).hexdigest()
                )
        else:
            assert ctx.counters["bbox_convention/normalized"] == 0
            for key, g in got.items():
                assert g.image.path == ref[key].image.path

    # hub v2 has no id column: its rows are in the primary's order, ids are "{image_id}-{row}"
    games, rejects, ctx = read_source(
        "invig", root, "variants/invig-hub-v2", tmp_path, images="openimages"
    )
    assert rejects == []
    assert ctx.counters["bbox_convention/normalized"] == 0
    for split in ("train", "validation", "test"):
        v2 = sorted((g for g in games if g.split == split), key=lambda g: g.provenance.row)
        p1 = sorted((g for g in primary if g.split == split), key=lambda g: g.provenance.row)
        assert len(v2) == len(p1)
        for g, p in zip(v2, p1, strict=True):
            assert_same_game(g, p, category=False)
            assert g.target.category is None
            assert (
                g.record_id == f"{p.image.global_id.removeprefix('openimages.')}-{g.provenance.row}"
            )


# ---------------------------------------------------------------------------------------------
# Planted bad records
# ---------------------------------------------------------------------------------------------


def gzip_complete_lines(path: Path) -> tuple[list[bytes], bool]:
    """The complete lines of a (multi-member) gzip file up to its first failed member
    (truncated, or failing its CRC32: its lines count), and whether there is one."""
    data, out = path.read_bytes(), b""
    while data:
        d = zlib.decompressobj(wbits=-zlib.MAX_WBITS)  # raw deflate: we check the CRC
        body = d.decompress(data[10:])  # the demo's members have a bare 10-byte header
        out += body
        if not d.eof or int.from_bytes(d.unused_data[:4], "little") != zlib.crc32(body):
            return out.split(b"\n")[: out.count(b"\n")], True
        data = d.unused_data[8:]
    return out.split(b"\n")[: out.count(b"\n")], False


def read_retracted(
    name: str, root: Path, images_dir: Path
) -> tuple[list[GroundingGame], list[Reject]]:
    """What the scan keeps of a source: the records of a gzip member that failed its check
    after being read (a Retraction) become file_unreadable rejects at their lines."""
    adapter = make_adapter(name, root, name)
    ctx = ReadContext(sources_root=root, images_dir=images_dir)
    games: list[GroundingGame] = []
    rejects: list[Reject] = []
    for f in adapter.discover():
        items = list(adapter.read(f, ctx))
        spans = [(i.first_line, i.last_line) for i in items if isinstance(i, Retraction)]
        for i in items:
            if isinstance(i, Reject):
                rejects.append(i)
            elif isinstance(i, GroundingGame):
                line = i.provenance.line or 0
                if any(a <= line <= b for a, b in spans):
                    rejects.append(adapter.reject(f, "file_unreadable", "retracted", line=line))
                else:
                    games.append(i)
    return games, rejects


@pytest.mark.slow
def test_bad_records_match_expected_rejects(bad_demo_sources: Path, tmp_path: Path) -> None:
    root = bad_demo_sources
    expected = [
        json.loads(line)
        for line in (root / "EXPECTED_REJECTS.jsonl").read_text("utf-8").splitlines()
    ]
    # every source of the demo plants bad records; this file checks the two read here
    # (each other source's own test file checks its own, and test_build all of them)
    assert {e["source"] for e in expected} >= {"guesswhat", "invig"}
    expected = [e for e in expected if e["source"] in ("guesswhat", "invig")]
    got = []
    for name in ("guesswhat", "invig"):
        _, rejects = read_retracted(name, root, tmp_path)
        got += [
            {"source": r.source, "file": r.file, "line": r.line, "row": r.row, "reason": r.reason}
            for r in rejects
            if r.reason != "status_filtered"
        ]
    key = json.dumps
    assert sorted(map(key, got)) == sorted(map(key, expected))


@pytest.mark.slow
def test_bad_records_every_item_accounted_for(
    bad_demo_sources: Path, demo_sources: Path, tmp_path: Path
) -> None:
    root = bad_demo_sources
    truncated_files = []
    for name in ("guesswhat", "invig"):
        adapter = make_adapter(name, root, name)
        ctx = ReadContext(sources_root=root, images_dir=tmp_path)
        for f in adapter.discover():
            items = [i for i in adapter.read(f, ctx) if not isinstance(i, Retraction)]
            if f.path.suffix == ".parquet":
                n_rows = pq.ParquetFile(f.path).metadata.num_rows
                positions = [
                    i.provenance.row if isinstance(i, GroundingGame) else i.row for i in items
                ]
                assert sorted(positions) == list(range(n_rows)), f.rel
                continue
            lines, truncated = gzip_complete_lines(f.path)
            n = sum(1 for line in lines if line.strip())
            positions = [
                i.provenance.line if isinstance(i, GroundingGame) else i.line for i in items
            ]
            if truncated:
                truncated_files.append(f.rel)
                unreadable = [
                    i for i in items if isinstance(i, Reject) and i.reason == "file_unreadable"
                ]
                assert [r.line for r in unreadable] == [len(lines) + 1], f.rel
                assert len(items) == n + 1
                assert sorted(positions) == [*range(1, n + 1), n + 1]
            else:
                assert sorted(positions) == list(range(1, n + 1)), f.rel
    assert truncated_files == [
        "guesswhat/guesswhat.train.jsonl.gz",
        "guesswhat/guesswhat.valid.jsonl.gz",
    ]
    # planting leaves every good record as it is in the clean tree
    for name in ("guesswhat", "invig"):
        bad_games, _ = read_retracted(name, root, tmp_path / "b")
        good_games, _, _ = read_source(name, demo_sources, name, tmp_path / "g")
        assert bad_games == good_games


def test_bad_dialog_parity_repaired(bad_demo_sources: Path, tmp_path: Path) -> None:
    root = bad_demo_sources
    expected = [
        json.loads(line)
        for line in (root / "EXPECTED_REJECTS.jsonl").read_text("utf-8").splitlines()
    ]
    (parity,) = [e for e in expected if e["source"] == "invig" and e["reason"] == "dialog_parity"]
    adapter = make_adapter("invig", root, "invig")
    items, ctx = read_all(adapter, root, tmp_path, grounding_parity="repair")
    repaired = [
        i
        for i in items
        if isinstance(i, GroundingGame)
        and i.provenance.file == parity["file"]
        and i.provenance.row == parity["row"]
    ]
    assert len(repaired) == 1
    assert ctx.counters["repaired/dialog_parity"] == 1
    raw = pq.read_table(root / parity["file"]).slice(parity["row"], 1).to_pylist()[0]
    assert raw["dialog"][-1][1] == ""
    kept_pairs = raw["dialog"][1:-1]
    expected_dialog = [("human", raw["dialog"][0][1])]
    for q, a in kept_pairs:
        expected_dialog += [("agent", q), ("human", a)]
    assert dialog_of(repaired[0]) == expected_dialog
    assert dialog_of(repaired[0])[-1][0] == "human"
    reasons = Counter(i.reason for i in items if isinstance(i, Reject))
    assert "dialog_parity" not in reasons
    assert sum(reasons.values()) == sum(1 for e in expected if e["source"] == "invig") - 1


# ---------------------------------------------------------------------------------------------
# Readers
# ---------------------------------------------------------------------------------------------

MIXED_LINES = [
    b'{"a": 1}',
    b'{"a": 2',  # malformed JSON
    b'{"a": "caf\xff"}',  # invalid UTF-8
    b"",  # blank
    b"   \t",  # whitespace only
    b'["not", "an", "object"]',
    b'{"a": 3}\r',
]
MIXED_EXPECTED = [
    ("ok", 1, {"a": 1}),
    ("json_malformed", 2, None),
    ("utf8_invalid", 3, None),
    ("ok", 6, ["not", "an", "object"]),
    ("ok", 7, {"a": 3}),
]


def summarize(items: list[JsonLine | BadItem]) -> list[tuple[str, int | None, Any]]:
    return [
        ("ok", i.line, i.value) if isinstance(i, JsonLine) else (i.reason, i.line, None)
        for i in items
    ]


@pytest.mark.parametrize(
    ("name", "compress"),
    [("plain.jsonl", False), ("packed.jsonl.gz", True), ("plain-named.jsonl.gz", False)],
)
def test_json_lines_bad_items(tmp_path: Path, name: str, compress: bool) -> None:
    data = b"\n".join(MIXED_LINES) + b"\n"
    path = tmp_path / name
    path.write_bytes(gzip.compress(data) if compress else data)
    items = list(iter_json_lines(path))
    assert summarize(items) == MIXED_EXPECTED
    assert all(isinstance(i, JsonLine | BadItem) for i in items)


def test_json_lines_no_final_newline_and_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "x.jsonl"
    path.write_bytes(b'{"a": 1}\n{"a": 2}')
    assert summarize(list(iter_json_lines(path))) == [("ok", 1, {"a": 1}), ("ok", 2, {"a": 2})]
    path.write_bytes(b"")
    assert list(iter_json_lines(path)) == []


def test_json_lines_corrupt_gzip(tmp_path: Path) -> None:
    lines = [json.dumps({"n": i}).encode() for i in range(200)]
    data = gzip.compress(b"\n".join(lines) + b"\n")
    path = tmp_path / "x.jsonl.gz"

    bad_method = bytearray(data)
    bad_method[2] = 0x00  # compression method must be 8 (deflate)
    path.write_bytes(bytes(bad_method))
    (item,) = iter_json_lines(path)
    assert isinstance(item, BadItem)
    assert (item.reason, item.line) == ("file_unreadable", 1)

    bad_crc = bytearray(data)
    bad_crc[-6] ^= 0xFF  # CRC32 in the trailer: every line decodes, the check fails at the end
    path.write_bytes(bytes(bad_crc))
    # zlib checks the trailer in the same call that decompressed this small member, so none
    # of its (possibly corrupted) lines is ever delivered (larger members: a Retraction)
    items = list(iter_json_lines(path))
    assert summarize(items) == [("file_unreadable", 1, None)]

    path.write_bytes(b"\x1f\x8b")  # the magic and nothing else
    assert summarize(list(iter_json_lines(path))) == [("file_unreadable", 1, None)]

    # a good member followed by a truncated one: the good lines, then where reading stopped
    second = gzip.compress(b'{"n": "lost"}\n' * 50)
    path.write_bytes(gzip.compress(b'{"n": 0}\n{"n": 1}\n') + second[: len(second) // 3])
    items = list(iter_json_lines(path))
    assert summarize(items[:2]) == [("ok", 1, {"n": 0}), ("ok", 2, {"n": 1})]
    assert items[-1].reason == "file_unreadable"
    assert "EOFError" in items[-1].detail
    assert all(isinstance(i, JsonLine) for i in items[:-1])


def test_json_lines_missing_file(tmp_path: Path) -> None:
    assert summarize(list(iter_json_lines(tmp_path / "absent.jsonl"))) == [
        ("file_unreadable", 1, None)
    ]


def test_parquet_rows_and_truncated_file(tmp_path: Path) -> None:
    path = tmp_path / "t.parquet"
    rows = [{"i": i, "s": f"row {i}", "l": [i, i + 1]} for i in range(100)]
    pq.write_table(pa.Table.from_pylist(rows), path, row_group_size=30)
    items = list(iter_parquet_rows(path, batch_size=7))
    assert all(isinstance(i, ParquetRow) for i in items)
    assert [i.row for i in items] == list(range(100))
    assert [i.value for i in items] == rows
    assert [i.value for i in iter_parquet_rows(path, columns=["s"])][:2] == [
        {"s": "row 0"},
        {"s": "row 1"},
    ]

    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 4, 3):
        path.write_bytes(data[:cut])
        (bad,) = list(iter_parquet_rows(path))
        assert isinstance(bad, BadItem)
        assert (bad.reason, bad.row) == ("file_unreadable", 0)
    path.write_text("not a parquet file\n")
    assert [i.reason for i in iter_parquet_rows(path)] == ["file_unreadable"]


def test_adapters_turn_bad_items_into_rejects(tmp_path: Path) -> None:
    root = tmp_path / "src"
    gw = root / "gw" / "guesswhat.test.jsonl.gz"
    gw.parent.mkdir(parents=True)
    for images in ("coco", "openimages"):  # the image roots must exist, even if unused
        (root / images).mkdir()
    gw.write_bytes(gzip.compress(b'{"id": 1\n\n[1, 2]\n{"id": 7, "status": "success"}\n\xff\xfe\n'))
    _, rejects, _ = read_source("guesswhat", root, "gw", tmp_path / "img")
    assert [(r.reason, r.line, r.record_id) for r in rejects] == [
        ("json_malformed", 1, None),
        ("record_invalid", 3, None),
        ("record_invalid", 4, "7"),
        ("utf8_invalid", 5, None),
    ]
    assert all(r.file == "gw/guesswhat.test.jsonl.gz" and r.source == "guesswhat" for r in rejects)
    assert "missing field" in rejects[2].detail

    # a truncated parquet file is rejected by both adapters, not raised (discovery included)
    table = pa.Table.from_pylist(
        [
            {
                "id": "1",
                "dialog": [["", "x"]],
                "bbox": [0.0, 0.0, 1.0, 1.0],
                "image_path": "a.jpg",
                "global_image_id": "openimages.a",
            }
        ]
    )
    for name, rel in (
        ("invig", "iv/data/train-00000-of-00001.parquet"),
        ("guesswhat", "gh/data/train-00000-of-00001.parquet"),
    ):
        path = root / rel
        path.parent.mkdir(parents=True)
        pq.write_table(table, path)
        path.write_bytes(path.read_bytes()[:-30])
        games, rejects, _ = read_source(name, root, rel.split("/")[0], tmp_path / "img")
        assert games == []
        assert [(r.reason, r.file, r.row) for r in rejects] == [("file_unreadable", rel, 0)]


# ---------------------------------------------------------------------------------------------
# Discovery and configuration errors
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["guesswhat", "invig"])
def test_discover_missing_and_empty_folder(tmp_path: Path, name: str) -> None:
    adapter = make_adapter(name, tmp_path, "nowhere")
    with pytest.raises(SourceNotFoundError) as exc:
        adapter.discover()
    assert str(tmp_path / "nowhere") in str(exc.value)
    assert isinstance(exc.value, TioDataError) and isinstance(exc.value, FileNotFoundError)

    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "README.txt").write_text("unrelated")
    with pytest.raises(SourceNotFoundError, match=r"no .* files in") as exc:
        make_adapter(name, tmp_path, "empty").discover()
    assert str(tmp_path / "empty") in str(exc.value)


def test_discover_both_layouts_in_one_folder(demo_sources: Path, tmp_path: Path) -> None:
    gw = tmp_path / "gw"
    shutil.copytree(demo_sources / "guesswhat", gw)
    shutil.copytree(demo_sources / "variants" / "guesswhat-hub" / "data", gw / "data")
    with pytest.raises(SourceNotFoundError, match=r"mixes layouts \(hub, jsonl\)") as exc:
        make_adapter("guesswhat", tmp_path, "gw").discover()
    assert str(gw) in str(exc.value)

    iv = tmp_path / "iv"
    shutil.copytree(demo_sources / "invig", iv)
    shutil.copyfile(demo_sources / "variants" / "invig-raw" / "train.jsonl", iv / "train.jsonl")
    with pytest.raises(SourceNotFoundError, match=r"mixes layouts \(hub-v1, raw\)") as exc:
        make_adapter("invig", tmp_path, "iv").discover()
    assert str(iv) in str(exc.value)

    # Two hub schemas of the same dialogs in one folder would double-count too.
    v3 = tmp_path / "v3"
    shutil.copytree(demo_sources / "invig", v3)
    shutil.copyfile(
        demo_sources / "variants" / "invig-hub-v3" / "data" / "train-00000-of-00001.parquet",
        v3 / "data" / "train-v3.parquet",
    )
    with pytest.raises(SourceNotFoundError, match=r"mixes layouts \(hub-v1, hub-v3\)"):
        make_adapter("invig", tmp_path, "v3").discover()


def test_discover_lists_files_in_order(demo_sources: Path) -> None:
    files = make_adapter("guesswhat", demo_sources, "guesswhat").discover()
    assert [(f.rel, f.split, f.layout) for f in files] == [
        ("guesswhat/guesswhat.test.jsonl.gz", "test", "jsonl"),
        ("guesswhat/guesswhat.train.jsonl.gz", "train", "jsonl"),
        ("guesswhat/guesswhat.valid.jsonl.gz", "validation", "jsonl"),
    ]
    layouts = {
        path: {f.layout for f in make_adapter("invig", demo_sources, path).discover()}
        for path in ("invig", *INVIG_VARIANTS)
    }
    assert layouts == {
        "invig": {"hub-v1"},
        "variants/invig-hub-v2": {"hub-v2"},
        "variants/invig-hub-v3": {"hub-v3"},
        "variants/invig-raw": {"raw"},
    }
    raw = make_adapter("invig", demo_sources, "variants/invig-raw").discover()
    assert sorted(f.split for f in raw) == ["test", "train", "validation"]


def test_discover_unknown_invig_files(tmp_path: Path) -> None:
    write_parquet(tmp_path / "iv" / "train.parquet", [{"foo": 1}])
    with pytest.raises(SourceNotFoundError, match="not a known InViG hub schema") as exc:
        make_adapter("invig", tmp_path, "iv").discover()
    assert "train.parquet" in str(exc.value) and "foo" in str(exc.value)
    (tmp_path / "iv" / "train.parquet").unlink()
    (tmp_path / "iv" / "dialogs.jsonl").write_text("{}\n")
    with pytest.raises(SourceNotFoundError, match="cannot tell the split"):
        make_adapter("invig", tmp_path, "iv").discover()


def test_unknown_option_and_unknown_adapter(tmp_path: Path) -> None:
    with pytest.raises(TioDataError) as exc:
        make_adapter("guesswhat", tmp_path, "gw", statuses=["success"])
    message = str(exc.value)
    assert "statuses" in message and "'status'" in message and "guesswhat" in message
    with pytest.raises(TioDataError, match="unknown option"):
        make_adapter("invig", tmp_path, "iv", status=None)

    with pytest.raises(UnknownNameError) as exc:
        get_adapter("nope")
    assert isinstance(exc.value, TioDataError)
    from tio_data.adapters import ADAPTERS

    known = ", ".join(sorted(ADAPTERS))
    assert {"guesswhat", "invig"} <= set(ADAPTERS)
    assert str(exc.value) == f"unknown adapter 'nope'; known adapters: {known}"


# ---------------------------------------------------------------------------------------------
# InViG specifics
# ---------------------------------------------------------------------------------------------

SMALL = (200, 120)  # generated image size
SMALL_BOX = [20.0, 10.0, 80.0, 100.0]


QA_DIALOG = [["", "the cup please."], ["this one?", "yes."]]


def v1_row(rid: str, dialog: list[list[str]], bbox: list[float] | None = None) -> dict[str, Any]:
    return {
        "id": rid,
        "dialog": dialog,
        "dialog_cn": [],
        "bbox": bbox or SMALL_BOX,
        "category": "Cup",
        "image_path": "train/00000000000000aa.jpg",
        "global_image_id": "openimages.00000000000000aa",
        "raw_target": [0],
        "raw_anns": json.dumps([{"bbox": bbox or SMALL_BOX, "category": "Cup"}]),
    }


def small_invig_tree(tmp_path: Path, rows: list[dict[str, Any]]) -> Path:
    root = tmp_path / "src"
    write_image(root / "openimages" / "train" / "00000000000000aa.jpg", SMALL)
    write_parquet(root / "invig" / "data" / "train-00000-of-00001.parquet", rows)
    return root


def test_invig_dialog_slots_and_parity(tmp_path: Path) -> None:
    rows = [
        v1_row("ok", [["", "the cup please."], ["this one?", "yes."]]),
        v1_row("first", [["which one?", "the cup."], ["this one?", "yes."]]),
        v1_row("parity", [["", "the cup please."], ["this one?", "yes."], ["and now?", ""]]),
        v1_row("only-request", [["", "the cup please."]]),
        v1_row("empty-middle", [["", "the cup please."], ["", "yes."]]),
    ]
    root = small_invig_tree(tmp_path, rows)
    games, rejects, ctx = read_source("invig", root, "invig", tmp_path / "img")
    assert [g.record_id for g in games] == ["ok"]
    # the request alone: TiO's InViG code cannot render it (its answer task would take the
    # request for the human's answer)
    assert [(r.reason, r.row, r.record_id) for r in rejects] == [
        ("dialog_first_slot_not_empty", 1, "first"),
        ("dialog_parity", 2, "parity"),
        ("dialog_too_short", 3, "only-request"),
        ("utterance_empty", 4, "empty-middle"),
    ]
    assert ctx.counters["repaired/dialog_parity"] == 0

    items, ctx = read_all(
        make_adapter("invig", root, "invig"), root, tmp_path / "img", grounding_parity="repair"
    )
    kept = {i.record_id: i for i in items if isinstance(i, GroundingGame)}
    assert set(kept) == {"ok", "parity"}
    assert dialog_of(kept["parity"]) == [
        ("human", "the cup please."),
        ("agent", "this one?"),
        ("human", "yes."),
    ]
    assert ctx.counters["repaired/dialog_parity"] == 1
    assert sorted(i.reason for i in items if isinstance(i, Reject)) == [
        "dialog_first_slot_not_empty",
        "dialog_too_short",
        "utterance_empty",
    ]


def raw_record(rid: str, questions: list[str], answers: list[str]) -> dict[str, Any]:
    return {
        "filename": "00000000000000aa.jpg",
        "width": SMALL[0],
        "height": SMALL[1],
        "id": rid,
        "label": "Cup",
        "ann": {
            "bboxes": [SMALL_BOX, [100.0, 20.0, 150.0, 60.0]],
            "ref_exp": "the cup please.",
            "questions": questions,
            "answers": answers,
            "ref_bboxes": [SMALL_BOX],
        },
    }


def test_invig_raw_release_parity(tmp_path: Path) -> None:
    root = tmp_path / "src"
    # the image is under train/ while the records are in valid.jsonl: found all the same
    write_image(root / "openimages" / "train" / "00000000000000aa.jpg", SMALL)
    records = [
        raw_record("even", ["this one?"], ["yes."]),
        raw_record("odd", ["this one?", "and that?"], ["no."]),
        raw_record("too-many-answers", ["this one?"], ["no.", "yes."]),
    ]
    path = root / "raw" / "valid.jsonl"
    path.parent.mkdir(parents=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    games, rejects, ctx = read_source("invig", root, "raw", tmp_path / "img", images="openimages")
    assert [g.record_id for g in games] == ["even"]
    g = games[0]
    assert g.split == "validation"
    assert g.image.path == "openimages/train/00000000000000aa.jpg"
    assert g.image.global_id == "openimages.00000000000000aa"
    assert dialog_of(g) == [("human", "the cup please."), ("agent", "this one?"), ("human", "yes.")]
    assert [o.id for o in g.objects] == ["target", "ann0"]  # the target box is not repeated
    assert [(r.reason, r.line, r.record_id) for r in rejects] == [
        ("dialog_parity", 2, "odd"),
        ("dialog_malformed", 3, "too-many-answers"),
    ]
    items, ctx = read_all(
        make_adapter("invig", root, "raw", images="openimages"),
        root,
        tmp_path / "img",
        grounding_parity="repair",
    )
    odd = next(i for i in items if isinstance(i, GroundingGame) and i.record_id == "odd")
    assert dialog_of(odd) == [
        ("human", "the cup please."),
        ("agent", "this one?"),
        ("human", "no."),
    ]
    assert ctx.counters["repaired/dialog_parity"] == 1


def test_invig_box_conventions(tmp_path: Path) -> None:
    w, h = SMALL
    x0, y0, x1, y1 = SMALL_BOX
    normalized = [x0 / w, y0 / h, x1 / w, y1 / h]
    rows = [
        v1_row("pixel", QA_DIALOG),
        v1_row("normalized", QA_DIALOG, bbox=normalized),
    ]
    root = small_invig_tree(tmp_path, rows)
    games, rejects, ctx = read_source("invig", root, "invig", tmp_path / "img")
    assert rejects == []
    for g in games:
        assert_box(g.target.box, SMALL_BOX)
    # per row: the target box and the one raw_anns box (the target, excluded as a candidate)
    assert ctx.counters["bbox_convention/pixel"] == 1
    assert ctx.counters["bbox_convention/normalized"] == 1


def test_invig_v3_bad_refs(tmp_path: Path) -> None:
    data = write_image(tmp_path / "x.jpg", SMALL)
    w, h = SMALL
    ref = {
        "bbox": [0.1, 0.1, 0.5, 0.9],
        "category": "Cup",
        "dialog": QA_DIALOG,
        "dialog_cn": [],
        "id": "r1",
    }
    image = {"bytes": data, "path": "x.jpg"}
    rows = [
        {
            "ref_list": [ref, None],
            "image_info": {"file_name": "x.jpg", "height": h, "id": "00000000000000cc", "width": w},
            "image": image,
        },
        {
            "ref_list": [],
            "image_info": {"file_name": "x.jpg", "height": h, "id": "00000000000000cc", "width": w},
            "image": image,
        },
        {
            "ref_list": [ref | {"id": "r2"}],
            "image_info": {
                "file_name": "x.jpg",
                "height": h + 1,
                "id": "00000000000000cc",
                "width": w,
            },
            "image": image,
        },
        {
            "ref_list": [ref | {"id": "r3"}],
            "image_info": {"file_name": "x.jpg", "height": h, "id": "00000000000000cc", "width": w},
            "image": {"bytes": None, "path": "x.jpg"},
        },
    ]
    root = tmp_path / "src"
    write_parquet(root / "iv" / "test-00000-of-00001.parquet", rows)
    games, rejects, _ = read_source("invig", root, "iv", tmp_path / "img")
    assert [(g.record_id, g.provenance.row, g.provenance.item) for g in games] == [("r1", 0, 0)]
    assert_box(games[0].target.box, [0.1 * w, 0.1 * h, 0.5 * w, 0.9 * h])
    assert [(r.reason, r.row, r.item, r.record_id) for r in rejects] == [
        ("record_invalid", 0, 1, None),
        ("record_invalid", 1, None, None),
        ("image_size_mismatch", 2, 0, "r2"),
        ("image_missing", 3, 0, "r3"),
    ]


def test_invig_v2_rejects_carry_the_record_id(tmp_path: Path) -> None:
    data = write_image(tmp_path / "x.jpg", SMALL)
    row = {
        "dialog": QA_DIALOG,
        "dialog_cn": [],
        "bbox": SMALL_BOX,
        "image": {"bytes": data, "path": "x.jpg"},
        "image_id": "00000000000000bb",
    }
    rows = [row, row | {"image": {"bytes": None, "path": "x.jpg"}}, row | {"bbox": [1.0, 2.0]}]
    root = tmp_path / "src"
    write_parquet(root / "iv" / "data" / "train-00000-of-00001.parquet", rows)
    games, rejects, _ = read_source("invig", root, "iv", tmp_path / "img")
    assert [g.record_id for g in games] == ["00000000000000bb-0"]
    assert games[0].image.global_id == "openimages.00000000000000bb"
    assert [(r.reason, r.row, r.record_id) for r in rejects] == [
        ("image_missing", 1, "00000000000000bb-1"),
        ("box_malformed", 2, "00000000000000bb-2"),
    ]


def test_guesswhat_hub_target_box_is_the_hub_bbox(demo_sources: Path, tmp_path: Path) -> None:
    """TiO trained on the hub's own ``bbox`` column: the target box is that column, checked
    against the object's COCO box (0.5 px), not the other way round. The image folder may
    be a symlink to another place (its real path is an allowed root)."""
    hub = demo_sources / "variants" / "guesswhat-hub" / "data"
    table = pq.read_table(next(hub.glob("train-*.parquet")))
    row = table.slice(0, 1).to_pylist()[0]
    root = tmp_path / "src"
    root.mkdir()
    (root / "coco").symlink_to(demo_sources / "coco")
    shifted = [v + 0.3 for v in row["bbox"]]
    far = [v + 5.0 for v in row["bbox"]]
    rows = [row | {"bbox": shifted}, row | {"bbox": far}]
    write_parquet(root / "gw" / "data" / "train-00000-of-00001.parquet", rows)
    games, rejects, _ = read_source("guesswhat", root, "gw", tmp_path / "img")
    assert len(games) == 1
    assert_box(games[0].target.box, shifted, tol=1e-9)
    assert [(r.reason, r.row) for r in rejects] == [("box_inconsistent", 1)]


def test_the_record_boundary_gives_each_failure_its_reason(tmp_path: Path) -> None:
    """What one record makes Python raise is that record's reject, with a reason per kind;
    anything else (a bug, an interrupt) propagates."""
    from tio_data.adapters.base import InputFile
    from tio_data.core.schema import Provenance

    adapter = make_adapter("guesswhat", tmp_path, "gw")
    ctx = ReadContext(sources_root=tmp_path, images_dir=tmp_path / "img")
    f = InputFile("train", tmp_path / "gw" / "x.jsonl", "gw/x.jsonl", "jsonl")
    prov = Provenance(file=f.rel, line=7)

    def raising(exc: BaseException):
        def make():
            raise exc

        return make

    cases = {
        MemoryError(): "record_too_large",
        OverflowError("int too large"): "number_out_of_range",
        UnicodeEncodeError("utf-8", "\ud800", 0, 1, "surrogates not allowed"): "text_invalid",
        RecursionError(): "record_invalid",
        KeyError("qas"): "record_invalid",
        TypeError("bad"): "record_invalid",
    }
    for exc, reason in cases.items():
        reject = adapter.guarded(f, prov, "\ud800id", raising(exc), ctx)
        assert isinstance(reject, Reject)
        assert (reject.reason, reject.line, reject.split) == (reason, 7, "train")
        reject.model_dump_json()  # a lone surrogate in the id cannot break rejects.jsonl
    with pytest.raises(ZeroDivisionError):
        adapter.guarded(f, prov, 1, raising(ZeroDivisionError()), ctx)
