"""The perceptual hash (near-copies stay near, a mirror does not) and the multi-index
Hamming search (exactly the brute-force pairs). Letter-boxed copies are measured, not
promised: benchmarks/bench_near_duplicates.py."""

from __future__ import annotations

import io
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image, ImageEnhance

from tio_data.config.recipe import NEAR_DUPLICATE_DISTANCE
from tio_data.core.images import (
    ImageTransform,
    inspect_image,
    perceptual_hash_of,
    prepare_shard_image,
)
from tio_data.core.perceptual_hash import (
    CROP_SHARES,
    HammingIndex,
    bands,
    crop_hashes,
    hamming,
    phash,
    popcount64,
)
from tio_data.demo.photos import DemoImages, render_photo
from tio_data.demo.scene import _ImageSpec

D = NEAR_DUPLICATE_DISTANCE
MAX_PIXELS = 100_000_000


@pytest.fixture(scope="module")
def photos() -> list[Image.Image]:
    images = DemoImages(style="photo")
    rng = random.Random("test_perceptual_hash")
    out = []
    for i in range(6):
        w, h = images.size(rng, "coco")
        spec = _ImageSpec(key=str(i), rel_path=f"c/{i}.jpg", width=w, height=h, objects=())
        im = Image.open(io.BytesIO(render_photo(spec, 0, images, "coco")))
        im.load()
        out.append(im)
    return out


def _jpeg(im: Image.Image, quality: int = 90) -> bytes:
    buf = io.BytesIO()
    im.save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _reloaded(im: Image.Image, quality: int = 90) -> Image.Image:
    out = Image.open(io.BytesIO(_jpeg(im, quality)))
    out.load()
    return out


def test_the_hash_is_64_bits_and_deterministic(photos: list[Image.Image]) -> None:
    for im in photos:
        h = phash(im)
        assert 0 <= h < 2**64
        assert phash(im.copy()) == h
    assert len({phash(im) for im in photos}) == len(photos)


@pytest.mark.parametrize(
    "copy",
    [
        lambda im: im.resize((im.width // 2, im.height // 2), Image.Resampling.BICUBIC),
        lambda im: im.resize((im.width // 4, im.height // 4), Image.Resampling.BICUBIC),
        lambda im: _reloaded(im, 40),
        lambda im: im.convert("L"),
        lambda im: ImageEnhance.Brightness(im).enhance(1.2),
        lambda im: im.crop((6, 5, im.width - 6, im.height - 4)),  # about 2 %
    ],
    ids=["resize50", "resize25", "jpeg40", "gray", "brighter", "crop2"],
)
def test_near_copies_are_within_the_default_distance(photos: list[Image.Image], copy) -> None:
    for im in photos:
        assert hamming(phash(im), phash(_reloaded(copy(im)))) <= D


def test_a_mirrored_copy_is_not_a_near_copy(photos: list[Image.Image]) -> None:
    """Left and right change meaning for grounding: the hash is not flip-invariant."""
    for im in photos:
        mirrored = im.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
        assert hamming(phash(im), phash(mirrored)) > 2 * D


def test_distinct_photos_are_far_apart(photos: list[Image.Image]) -> None:
    hashes = [phash(im) for im in photos]
    assert min(hamming(a, b) for i, a in enumerate(hashes) for b in hashes[:i]) > D


def test_the_stage_decode_and_the_hash_only_decode_agree(photos: list[Image.Image]) -> None:
    """A stored image's hash comes from the stage's full decode, an evaluation image no
    split draws from a reduced decode: the same photo gets nearly the same bits."""
    transform = ImageTransform(
        mode="passthrough", max_side=None, quality=90, verify="full", codec="pillow"
    )
    for im in photos:
        data = _jpeg(im)
        scanned = inspect_image(data, max_pixels=MAX_PIXELS)
        stored = prepare_shard_image(
            data, scanned=scanned, transform=transform, max_pixels=MAX_PIXELS, perceptual=True
        )
        assert stored.jpeg == data  # passthrough: the hash changes nothing stored
        assert stored.phash is not None
        only = perceptual_hash_of(data, scanned=scanned, max_pixels=MAX_PIXELS)
        assert hamming(stored.phash, only.image) <= 4 and only.crops == ()
        plain = prepare_shard_image(
            data, scanned=scanned, transform=transform, max_pixels=MAX_PIXELS
        )
        assert plain.phash is None and plain.jpeg == stored.jpeg


def _cropped(im: Image.Image, share: float, rng: random.Random) -> Image.Image:
    """``im`` with ``share`` of each side cut, split at random between its two ends."""
    cw, ch = round(im.width * share), round(im.height * share)
    left, top = rng.randint(0, cw), rng.randint(0, ch)
    return im.crop((left, top, im.width - (cw - left), im.height - (ch - top)))


def test_cropped_copies_are_near_a_crop_hash(photos: list[Image.Image]) -> None:
    """A copy cropped by 3-8 % (cut anywhere between the ends) is within the distance of
    one of the evaluation image's crop hashes, mostly not of its own hash; a mirror of the
    image is near none of them."""
    rng = random.Random(5)
    whole_misses = 0
    for im in photos:
        crops = crop_hashes(im)
        assert len(crops) == 9 * len(CROP_SHARES)
        for share in (0.03, 0.05, 0.08):
            copy = phash(_reloaded(_cropped(im, share, rng)))
            assert min(hamming(copy, c) for c in crops) <= D
            whole_misses += hamming(copy, phash(im)) > D
        mirror = phash(im.transpose(Image.Transpose.FLIP_LEFT_RIGHT))
        assert min(hamming(mirror, c) for c in (phash(im), *crops)) > D
    assert whole_misses >= len(photos)  # without the crops these would be missed


def test_the_stage_gives_crop_hashes_from_its_own_decode(photos: list[Image.Image]) -> None:
    """Asked for crops (an evaluation image), the stored image's decode and the hash-only
    reduced decode give the 18 crop hashes, within a few bits of each other (a crop's
    bounds fall on other pixels at the reduced size)."""
    transform = ImageTransform(
        mode="passthrough", max_side=None, quality=90, verify="full", codec="pillow"
    )
    distances = []
    for im in photos[:3]:
        data = _jpeg(im)
        scanned = inspect_image(data, max_pixels=MAX_PIXELS)
        stored = prepare_shard_image(
            data,
            scanned=scanned,
            transform=transform,
            max_pixels=MAX_PIXELS,
            perceptual=True,
            crops=True,
        )
        assert stored.jpeg == data and len(stored.crop_hashes) == 9 * len(CROP_SHARES)
        only = perceptual_hash_of(data, scanned=scanned, max_pixels=MAX_PIXELS, crops=True)
        distances += [hamming(a, b) for a, b in zip(stored.crop_hashes, only.crops, strict=True)]
    assert max(distances) <= D and sorted(distances)[len(distances) // 2] <= 2, distances


def test_a_rotated_source_is_hashed_in_its_viewed_frame(photos: list[Image.Image]) -> None:
    im = photos[0]
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 clockwise to view
    buf = io.BytesIO()
    im.transpose(Image.Transpose.ROTATE_90).save(buf, format="JPEG", quality=92, exif=exif)
    data = buf.getvalue()
    scanned = inspect_image(data, max_pixels=MAX_PIXELS)
    assert scanned.orientation == 6
    hashed = perceptual_hash_of(data, scanned=scanned, max_pixels=MAX_PIXELS)
    assert hamming(hashed.image, phash(im)) <= D


def test_popcount_matches_python() -> None:
    rng = np.random.default_rng(0)
    x = rng.integers(0, 2**63, 1000, dtype=np.uint64) * np.uint64(2) + np.uint64(1)
    assert popcount64(x).tolist() == [int(v).bit_count() for v in x.tolist()]


@pytest.mark.parametrize("d", [0, 1, 5, 8, 12, 16])
def test_bands_cover_the_64_bits(d: int) -> None:
    cut = bands(d)
    assert len(cut) == d + 1
    assert sum(w for _, w in cut) == 64
    assert [s for s, _ in cut] == [sum(w for _, w in cut[:i]) for i in range(len(cut))]
    assert max(w for _, w in cut) - min(w for _, w in cut) <= 1


def _brute(queries: list[int], indexed: list[int], d: int) -> list[tuple[int, int, int]]:
    return [
        (q, i, hamming(a, b))
        for q, a in enumerate(queries)
        for i, b in enumerate(indexed)
        if hamming(a, b) <= d
    ]


@settings(max_examples=60, deadline=None)
@given(
    base=st.lists(st.integers(0, 2**64 - 1), min_size=1, max_size=20),
    flips=st.lists(st.lists(st.integers(0, 63), max_size=14), min_size=1, max_size=30),
    d=st.integers(0, 12),
    chunk=st.sampled_from([1, 7, 1 << 20]),
)
def test_the_index_finds_exactly_the_brute_force_pairs(
    base: list[int], flips: list[list[int]], d: int, chunk: int
) -> None:
    queries = []
    for n, bits in enumerate(flips):  # near and far copies of the indexed hashes
        h = base[n % len(base)]
        for b in bits:
            h ^= 1 << b
        queries.append(h)
    index = HammingIndex(np.array(base, dtype=np.uint64), d)
    found = index.search(np.array(queries, dtype=np.uint64), chunk=chunk)
    assert [(m.query, m.indexed, m.distance) for m in found] == _brute(queries, base, d)


def test_an_empty_index_or_query_finds_nothing() -> None:
    assert HammingIndex(np.array([], dtype=np.uint64), 8).search(np.array([1], np.uint64)) == []
    assert HammingIndex(np.array([1], dtype=np.uint64), 8).search(np.array([], np.uint64)) == []


@pytest.mark.parametrize(
    ("text", "mode", "distance"),
    [
        ("", "exclude", D),
        ("leakage: {near_duplicates: off}\n", "off", D),  # YAML 1.1 reads off as false
        ("leakage: {near_duplicates: report, max_distance: 6}\n", "report", 6),
        ("leakage: {max_distance: 10}\n", "exclude", 10),  # fields given replace the base's
    ],
)
def test_the_recipe_leakage_key(tmp_path, text: str, mode: str, distance: int) -> None:
    from pathlib import Path

    from tio_data.config.recipe import load_recipe

    ivg = Path(__file__).resolve().parents[1] / "recipes" / "ivg.yaml"
    path = tmp_path / "r.yaml"
    path.write_text(f"version: 1\nextends: {ivg}\nname: r\n{text}")
    leakage = load_recipe(path).leakage
    assert (leakage.near_duplicates, leakage.max_distance) == (mode, distance)


def test_a_distance_beyond_16_bits_is_refused(tmp_path) -> None:
    from pathlib import Path

    from tio_data.config.recipe import RecipeError, load_recipe

    ivg = Path(__file__).resolve().parents[1] / "recipes" / "ivg.yaml"
    path = tmp_path / "r.yaml"
    path.write_text(f"version: 1\nextends: {ivg}\nname: r\nleakage: {{max_distance: 20}}\n")
    with pytest.raises(RecipeError, match="max_distance"):
        load_recipe(path)
