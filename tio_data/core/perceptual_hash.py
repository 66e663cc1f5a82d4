"""A 64-bit perceptual hash of an image (the classic pHash, from the image stage's own
decode), and :class:`HammingIndex`, which finds hashes within a Hamming distance by
multi-index hashing instead of comparing all pairs. Used to keep near-copies of evaluation
images out of training (README, "Near-copies").
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache

import numpy as np
from PIL import Image

HASH_BITS = 64
_SIDE = 32  # the gray image the DCT sees is an area average to 32 x 32
_LOW = 8  # the lowest 8 x 8 frequencies make the 64 bits
_SAMPLE = 128  # a larger decode is point-sampled to at most this many pixels a side first
DECODE_SIDE = 64
"""Pixels a side a decode for the hash alone needs at least (a JPEG's DCT scale is chosen
by it): 1/4 of a COCO photo, 1/8 of an OpenImages one; at 1/8 a COCO photo (80 x 60) or a
small image gave hashes a few bits further from its full decode's."""


@cache
def _dct_rows() -> np.ndarray:
    """The first :data:`_LOW` rows of the orthonormal DCT-II matrix of size :data:`_SIDE`."""
    n = np.arange(_SIDE)
    k = np.arange(_LOW)[:, None]
    m = np.cos(np.pi * (2 * n + 1) * k / (2 * _SIDE)) * np.sqrt(2.0 / _SIDE)
    m[0] /= np.sqrt(2.0)
    return m.astype(np.float32)


def sampled_gray(im: Image.Image) -> Image.Image:
    """The pixels the DCT reads: ``im`` point-sampled (Pillow's nearest) to at most
    :data:`_SAMPLE` pixels a side, in gray (``L``), area-averaged (Pillow's box filter) to
    32 x 32. Point samples first, not an area average of every pixel: averaging a
    full-size decode would cost a fifth of the decode (measured), sampling a few percent,
    and the box filter after it smooths what sampling adds."""
    return _gray_sample(im, _SAMPLE).resize((_SIDE, _SIDE), Image.Resampling.BOX)


def _gray_sample(im: Image.Image, side: int) -> Image.Image:
    """``im`` point-sampled (Pillow's nearest) to at most ``side`` pixels a side, in gray."""
    w, h = im.size
    if w > side or h > side:
        im = im.resize((min(w, side), min(h, side)), Image.Resampling.NEAREST)
    return im if im.mode == "L" else im.convert("L")


def phash(im: Image.Image) -> int:
    """The 64-bit perceptual hash of ``im`` (any mode Pillow converts to ``L``), as an
    unsigned int: bit 63 is the DC coefficient, then row by row (vertical frequency major).

    The pixels are area-averaged to 32 x 32 gray, the 8 x 8 lowest frequencies of their
    2-D DCT-II are kept, and each bit says whether a coefficient is above their median
    (Zauner 2010, as ``imagehash.phash`` computes it, with an area filter instead of
    Lanczos, so that a full decode and a 1/8 DCT-scaled decode hash within a bit or two).

    Deliberately not flip-invariant: a horizontal flip negates every coefficient of odd
    horizontal frequency (about half the bits), and for grounding a mirrored photo is
    another sample. Nothing is trimmed: cutting uniform borders (to see through
    letter-boxing) made the hash unstable on plain backgrounds, where JPEG ringing moves
    the border between copies (12-16 bits instead of 0-2 on the demo's images)."""
    small = sampled_gray(im)
    pixels = np.frombuffer(small.tobytes(), np.uint8).reshape(_SIDE, _SIDE).astype(np.float32)
    d = _dct_rows()
    low = (d @ pixels @ d.T).ravel()
    middle = np.sort(low)[31:33]  # (np.partition and np.median cost more at 64 values)
    bits = low > (middle[0] + middle[1]) / 2  # the median of the 64 values
    return int.from_bytes(np.packbits(bits).tobytes(), "big")


CROP_SHARES = (0.04, 0.08)
"""Crops an evaluation image is also hashed at (a share of each side's length, at the 3 x 3
anchors of :func:`crop_hashes`): a training copy cropped by a few percent is near one of
them (README, "Near-copies", measures the recall per crop)."""
CROP_MARGIN = 2
"""A training image matches a crop's hash only within ``max_distance - CROP_MARGIN`` bits:
each crop is one more chance for two distinct images to meet (the hashes have 32 set bits
each, so distances are even: 2 is one step). On the demo's flat synthetic images a 4 % crop
of an InViG test image came 6 bits from another InViG image without it."""
_ANCHORS = (0.0, 0.5, 1.0)  # where the cut goes: all of it at the start, split, at the end


def crop_hashes(im: Image.Image) -> tuple[int, ...]:
    """The :func:`phash` of ``im`` cropped by each of :data:`CROP_SHARES` at 3 x 3 anchors
    (18 hashes, in that order). A crop moves and scales what the 32 x 32 grid sees, which
    the hash of the whole frame does not survive beyond ~2 %; hashing the evaluation side's
    crops (not the training side's: there are fewer evaluation images) finds a cropped
    copy within a few bits of the crop nearest to it. ``im`` is point-sampled to at most
    twice :data:`_SAMPLE` a side in gray once, and the crops are cut from that."""
    im = _gray_sample(im, 2 * _SAMPLE)
    w, h = im.size
    out = []
    for share in CROP_SHARES:
        cw, ch = w * share, h * share  # pixels cut off the width and the height
        for fx in _ANCHORS:
            for fy in _ANCHORS:
                left, top = cw * fx, ch * fy
                box = (round(left), round(top), round(w - cw + left), round(h - ch + top))
                out.append(phash(im.crop(box)))
    return tuple(out)


@dataclass(frozen=True)
class PerceptualHashes:
    """An image's hash and, for an evaluation image, its crops' (:func:`crop_hashes`)."""

    image: int
    crops: tuple[int, ...] = ()


def perceptual_hashes(im: Image.Image, *, crops: bool) -> PerceptualHashes:
    """:func:`phash` of ``im``, and :func:`crop_hashes` when ``crops``."""
    return PerceptualHashes(phash(im), crop_hashes(im) if crops else ())


def hamming(a: int, b: int) -> int:
    """Bits in which two hashes differ."""
    return (a ^ b).bit_count()


def popcount64(x: np.ndarray) -> np.ndarray:
    """Set bits of each uint64: numpy's ``bitwise_count`` (numpy 2), else SWAR."""
    if hasattr(np, "bitwise_count"):
        return np.bitwise_count(np.asarray(x, dtype=np.uint64)).astype(np.int64)
    x = x.astype(np.uint64, copy=True)
    x -= (x >> np.uint64(1)) & np.uint64(0x5555555555555555)
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return ((x * np.uint64(0x0101010101010101)) >> np.uint64(56)).astype(np.int64)


def bands(max_distance: int) -> list[tuple[int, int]]:
    """(shift, width) of the ``max_distance + 1`` bands the 64 bits are cut into, widths
    differing by at most one bit."""
    m = max_distance + 1
    if not 1 <= m <= HASH_BITS:
        raise ValueError(f"max_distance must be 0..{HASH_BITS - 1}, got {max_distance}")
    out, shift = [], 0
    for i in range(m):
        width = HASH_BITS // m + (1 if i < HASH_BITS % m else 0)
        out.append((shift, width))
        shift += width
    return out


@dataclass(frozen=True)
class Match:
    """A query hash within the distance of an indexed one (positions in their arrays)."""

    query: int
    indexed: int
    distance: int


# Candidates verified per numpy pass: 2^19 x ~80 bytes of temporaries = ~40 MiB. 2^22 made
# the build driver's peak RSS 350 MiB higher at any size, and was slower (1.7 s against
# 1.0 s for the 98M candidates of the tio profile at fraction 0.2: the chunk left the cache).
CANDIDATES_AT_ONCE = 1 << 19


class HammingIndex:
    """Hashes (uint64) indexed for the query "which are within ``max_distance`` bits?".

    Multi-index hashing (Norouzi et al. 2012): the 64 bits are cut into ``d + 1`` bands;
    two hashes within distance ``d`` agree exactly on at least one band (pigeonhole).

    Per band, the indexed positions sorted by the band's value: a query's candidates are
    the runs with its band values (binary search), verified by popcount. Each pair is found
    once, whatever the number of bands it shares. The work is the number of candidates,
    about ``queries x indexed x bands / 2^(64 / bands)`` for spread hashes: near linear
    for small distances (measured in ``benchmarks/bench_near_duplicates.py``)."""

    def __init__(self, hashes: np.ndarray, max_distance: int) -> None:
        self.hashes = np.asarray(hashes, dtype=np.uint64)
        self.max_distance = max_distance
        self._bands = bands(max_distance)
        self._sorted: list[tuple[np.ndarray, np.ndarray]] = []
        for shift, width in self._bands:
            key = _band(self.hashes, shift, width)
            order = np.argsort(key, kind="stable")
            self._sorted.append((key[order], order))

    def search(self, queries: np.ndarray, chunk: int = CANDIDATES_AT_ONCE) -> list[Match]:
        """Every (query, indexed) pair within the distance, sorted by query then indexed
        position (:meth:`pairs`, as objects)."""
        return [
            Match(query=q, indexed=i, distance=d) for q, i, d in self.pairs(queries, chunk).tolist()
        ]

    def pairs(self, queries: np.ndarray, chunk: int = CANDIDATES_AT_ONCE) -> np.ndarray:
        """Every pair within the distance as int64 rows (query, indexed, distance), sorted
        by query then indexed position; ``chunk`` bounds the candidates verified at once
        (memory: about 80 bytes each, in the numpy temporaries of one chunk)."""
        queries = np.asarray(queries, dtype=np.uint64)
        found_q: list[np.ndarray] = [np.zeros(0, np.int64)]
        found_i: list[np.ndarray] = [np.zeros(0, np.int64)]
        for (shift, width), (keys, order) in zip(self._bands, self._sorted, strict=True):
            qk = _band(queries, shift, width)
            lo = np.searchsorted(keys, qk, side="left")
            hi = np.searchsorted(keys, qk, side="right")
            for q, i in _candidate_chunks(lo, hi - lo, chunk):
                idx = order[i]
                near = popcount64(queries[q] ^ self.hashes[idx]) <= self.max_distance
                found_q.append(q[near])
                found_i.append(idx[near])
        q, i = np.concatenate(found_q), np.concatenate(found_i)
        # a pair agreeing on several bands is found once per band: one key per pair
        n = np.int64(max(len(self.hashes), 1))
        q, i = np.divmod(np.unique(q * n + i), n)
        return np.stack([q, i, popcount64(queries[q] ^ self.hashes[i])], axis=1)


def _band(hashes: np.ndarray, shift: int, width: int) -> np.ndarray:
    mask = np.uint64((1 << width) - 1)
    return (hashes >> np.uint64(shift)) & mask


def _candidate_chunks(
    lo: np.ndarray, counts: np.ndarray, chunk: int
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(query positions, sorted positions) of every candidate, at most about ``chunk`` at a
    time: query q's candidates are sorted positions lo[q] .. lo[q] + counts[q] - 1."""
    total = np.cumsum(counts)
    start = 0
    n = len(counts)
    while start < n:
        base = total[start - 1] if start else 0
        stop = int(np.searchsorted(total, base + chunk, side="right"))
        stop = max(stop, start + 1)
        c = counts[start:stop]
        if c.sum():
            q = np.repeat(np.arange(start, stop), c)
            first = np.repeat(lo[start:stop] - (np.cumsum(c) - c), c)
            i = first + np.arange(int(c.sum()))
            yield q, i
        start = stop
