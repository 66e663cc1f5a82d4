"""The near-copy pairs of the plan (:func:`tio_data.pipeline.near_duplicates._nearest_pairs`)
are exactly the brute-force rule: a training image is near an evaluation image when it is
within ``d`` bits of the evaluation image's own hash or within ``d - CROP_MARGIN`` of one
of its crops' hashes, the nearest giving the distance, one pair per two images, sorted by
(distance, training image, evaluation image)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
from hypothesis import given, settings
from hypothesis import strategies as st

from tio_data.core.perceptual_hash import CROP_MARGIN, hamming
from tio_data.pipeline.near_duplicates import _Hashed, _nearest_pairs


def _hashed(own: list[int], crops: list[list[int]]) -> _Hashed:
    """Rows 0..n-1, each with its own hash and (an evaluation image) its crops'."""
    return _Hashed(
        sha256=pa.array([f"{k:064x}" for k in range(len(own))], pa.string()),
        phash=np.array(own, np.uint64),
        crops=np.array([h for c in crops for h in c], np.uint64),
        crop_owner=np.array([k for k, c in enumerate(crops) for _ in c], np.int64),
    )


def _brute(
    own: list[int], crops: list[list[int]], train: list[int], evaluation: list[int], d: int
) -> list[tuple[int, int, int]]:
    out = []
    for q, t in enumerate(train):
        for e, row in enumerate(evaluation):
            found = [hamming(own[t], own[row])] if hamming(own[t], own[row]) <= d else []
            found += [
                hamming(own[t], c) for c in crops[row] if hamming(own[t], c) <= d - CROP_MARGIN
            ]
            if found:
                out.append((min(found), q, e))
    return sorted(out)


def _flipped(h: int, bits: list[int]) -> int:
    for b in bits:
        h ^= 1 << b
    return h


@settings(max_examples=80, deadline=None)
@given(
    base=st.lists(st.integers(0, 2**64 - 1), min_size=1, max_size=6),
    images=st.lists(
        st.tuples(
            st.integers(0, 5),  # which base hash the image is near
            st.lists(st.integers(0, 63), max_size=9),  # bits flipped in its own hash
            st.lists(st.lists(st.integers(0, 63), max_size=9), max_size=4),  # its crops'
        ),
        min_size=2,
        max_size=24,
    ),
    n_eval=st.integers(1, 12),
    d=st.integers(0, 10),
)
def test_the_pairs_are_the_brute_force_rule(
    base: list[int], images: list[tuple], n_eval: int, d: int
) -> None:
    own = [_flipped(base[b % len(base)], bits) for b, bits, _ in images]
    n_eval = min(n_eval, len(images) - 1)
    evaluation = list(range(n_eval))  # rows of evaluation images have crops
    train = list(range(n_eval, len(images)))
    crops = [
        [_flipped(own[k], c) for c in images[k][2]] if k < n_eval else []
        for k in range(len(images))
    ]
    pairs = _nearest_pairs(
        _hashed(own, crops), np.array(train, np.int64), np.array(evaluation, np.int64), d
    )
    found = list(
        zip(pairs.distance.tolist(), pairs.train.tolist(), pairs.evaluation.tolist(), strict=True)
    )
    assert found == _brute(own, crops, train, evaluation, d)


def test_a_crop_counts_only_within_the_margin_and_the_nearest_hash_wins() -> None:
    d = 6
    image = 0
    crop = 0b1111  # 4 bits from the image's own hash
    own = [image, 0b11_1111, crop ^ 0b1, 0b1111_1111]  # eval, then three training images
    crops = [[crop], [], [], []]
    pairs = _nearest_pairs(_hashed(own, crops), np.array([1, 2, 3]), np.array([0]), d)
    found = list(zip(pairs.distance.tolist(), pairs.train.tolist(), strict=True))
    # row 1: 6 from the image (within d), 2 from the crop (within d - 2): the crop's 2 wins
    # row 2: 1 from the crop; row 3: 8 from the image, 4 from the crop: the crop's 4
    assert found == [(1, 1), (2, 0), (4, 2)]
    far = _nearest_pairs(_hashed(own, crops), np.array([3]), np.array([0]), 5)
    assert len(far) == 0  # 4 from the crop is not within 5 - CROP_MARGIN = 3
