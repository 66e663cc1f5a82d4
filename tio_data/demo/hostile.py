"""Hostile inputs, written by the project's own code into a demo source tree. The build
promises that no input, however malformed or malicious, makes it crash, hang, read outside
the sources root, or put an evaluation image into the training split; such a promise is
only worth the inputs it was tested against, so they are reproducible: each function adds
one hostile file or record to a demo tree (records, images, FIFOs, recipes) and returns
where it is and what the build must report for it. The same calls give the same bytes.
"""

from __future__ import annotations

import base64
import copy
import gzip
import json
import os
import random
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image, ImageDraw

from tio_data.demo.writers import _gzip_member

__all__ = [
    "GuessWhatFile",
    "InvigFile",
    "NewIds",
    "Planted",
    "billion_laughs_yaml",
    "coco_image_info",
    "coco_object",
    "deep_json_line",
    "guesswhat_game",
    "guesswhat_train_only_images",
    "gzip_member_with_bad_crc",
    "incompressible_padding",
    "invig_row",
    "invig_train_only_rows",
    "long_integer_line",
    "make_fifo",
    "oversized_line",
    "write_bomb_jpeg",
    "write_bomb_png",
    "write_exif_rotated_jpeg",
    "write_png",
    "write_secret_jpeg",
    "zero_zlib_stream",
]


@dataclass(frozen=True)
class Planted:
    """One hostile record and what the build must make of it.

    ``reason`` is the reject reason expected at (``file``, ``line``/``row``); ``None`` means
    the record must be accepted (and, with ``p >= 1``, used). ``line`` is 1-based (JSON
    lines), ``row`` 0-based (parquet), as in ``rejects.jsonl``. ``extra`` holds what a
    particular case checks (an expected box, a pixel reference, ...)."""

    case: str
    source: str
    file: str
    reason: str | None
    line: int | None = None
    row: int | None = None
    record_id: str | None = None
    image_id: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


class NewIds:
    """Fresh integer ids far above the demo's (its ids stay below a million)."""

    def __init__(self, start: int = 9_000_000) -> None:
        self._next = start

    def next(self) -> int:
        self._next += 1
        return self._next


# --------------------------------------------------------------------------- source files


class GuessWhatFile:
    """A GuessWhat?! ``guesswhat.{split}.jsonl.gz`` opened for appending lines.

    The file is rewritten on :meth:`save` (or leaving the ``with`` block) as one gzip
    member holding the original lines and the appended ones, followed by any raw bytes
    given to :meth:`append_raw` (e.g. a member that fails its CRC). Line numbers are
    1-based and count every line, as the readers do."""

    def __init__(self, tree: Path, split: str) -> None:
        self.rel = f"guesswhat/guesswhat.{split}.jsonl.gz"
        self.path = tree / self.rel
        data = gzip.decompress(self.path.read_bytes())
        self.lines: list[bytes] = data.split(b"\n")
        if self.lines and self.lines[-1] == b"":
            self.lines.pop()
        self._raw = b""
        self._raw_lines = 0

    def games(self) -> list[dict[str, Any]]:
        """The file's original games (every line is one in a demo tree)."""
        return [json.loads(line) for line in self.lines if line.strip()]

    def append(self, line: bytes | dict[str, Any]) -> int:
        """Append one line (a game is written with ``json.dumps``); returns its number."""
        if self._raw:
            raise RuntimeError("lines cannot follow the raw bytes appended after the member")
        if isinstance(line, dict):
            line = json.dumps(line).encode("utf-8")
        if b"\n" in line:
            raise ValueError("one line at a time")
        self.lines.append(line)
        return len(self.lines)

    def append_raw(self, data: bytes, n_lines: int) -> int:
        """Append raw bytes after the member (``n_lines`` lines once decompressed); returns
        the number of the first of those lines."""
        first = len(self.lines) + self._raw_lines + 1
        self._raw += data
        self._raw_lines += n_lines
        return first

    def save(self) -> None:
        body = b"".join(line + b"\n" for line in self.lines)
        self.path.write_bytes(_gzip_member(body) + self._raw)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.save()


class InvigFile:
    """An InViG hub-v1 ``invig/data/{split}-00000-of-00001.parquet`` opened for appending
    rows (same schema and metadata as the demo's); rewritten on :meth:`save`."""

    def __init__(self, tree: Path, split: str) -> None:
        self.rel = f"invig/data/{split}-00000-of-00001.parquet"
        self.path = tree / self.rel
        self._table = pq.read_table(self.path)
        self._new: list[dict[str, Any]] = []

    def rows(self) -> list[dict[str, Any]]:
        return self._table.to_pylist()

    def append(self, row: dict[str, Any]) -> int:
        """Append one row; returns its 0-based row number."""
        self._new.append(row)
        return self._table.num_rows + len(self._new) - 1

    def save(self) -> None:
        new = pa.Table.from_pylist(self._new, schema=self._table.schema)
        pq.write_table(pa.concat_tables([self._table, new]), self.path)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.save()


def guesswhat_train_only_images(tree: Path) -> list[tuple[int, list[dict[str, Any]]]]:
    """(image id, its successful train games) for every train2014 image holding JPEG data
    that no valid or test game uses, in file order: templates whose image no evaluation
    record makes an evaluation image."""
    evaluation = {
        g["image"]["id"] for split in ("valid", "test") for g in GuessWhatFile(tree, split).games()
    }
    by_image: dict[int, list[dict[str, Any]]] = {}
    for g in GuessWhatFile(tree, "train").games():
        image = g["image"]
        if image["id"] in evaluation or g["status"] != "success":
            continue
        path = tree / "coco" / "train2014" / image["file_name"]
        if path.read_bytes()[:3] != b"\xff\xd8\xff":
            continue
        by_image.setdefault(image["id"], []).append(g)
    return list(by_image.items())


def invig_train_only_rows(tree: Path) -> list[dict[str, Any]]:
    """Train rows of the primary InViG file whose image no validation or test row uses."""
    evaluation = {
        r["global_image_id"]
        for split in ("validation", "test")
        for r in InvigFile(tree, split).rows()
    }
    return [r for r in InvigFile(tree, "train").rows() if r["global_image_id"] not in evaluation]


def guesswhat_game(
    template: dict[str, Any],
    game_id: int | str,
    *,
    image: dict[str, Any] | None = None,
    objects: list[dict[str, Any]] | None = None,
    object_id: int | None = None,
    status: str = "success",
) -> dict[str, Any]:
    """A copy of a GuessWhat?! game (variant "image") with a new id, optionally on another
    image with other objects; everything else (dialog, key order) as in the template."""
    game = copy.deepcopy(template)
    game["id"] = game_id
    game["status"] = status
    if image is not None:
        game["image"] = {**game["image"], **image}
    if objects is not None:
        game["objects"] = objects
        game["object_id"] = objects[0]["id"] if object_id is None else object_id
    return game


def coco_image_info(image_id: int, width: int, height: int, folder: str = "train2014") -> dict:
    """The ``image`` dict of a GuessWhat?! game on COCO image ``image_id``."""
    return {
        "file_name": f"COCO_{folder}_{image_id:012d}.jpg",
        "coco_url": f"http://mscoco.org/images/{image_id}",
        "height": height,
        "width": width,
        "id": image_id,
    }


def coco_object(object_id: int, bbox: list[float], category: str = "cup") -> dict[str, Any]:
    """A GuessWhat?! object with a COCO ``[x, y, w, h]`` pixel box."""
    x, y, w, h = bbox
    return {
        "category": category,
        "area": w * h,
        "bbox": bbox,
        "category_id": 47,
        "segment": [[x, y, x + w, y, x + w, y + h, x, y + h]],
        "id": object_id,
    }


def invig_row(template: dict[str, Any], record_id: str, **changes: Any) -> dict[str, Any]:
    """A copy of an InViG hub-v1 row with a new id and the given columns changed."""
    row = copy.deepcopy(template)
    row["id"] = record_id
    row.update(changes)
    return row


# --------------------------------------------------------------------------- raw lines


def deep_json_line(depth: int) -> bytes:
    """A JSON array nested ``depth`` levels deep: valid JSON no recursive parser reads."""
    return b"[" * depth + b"]" * depth


def long_integer_line(game: dict[str, Any], digits: int) -> bytes:
    """``game`` as a JSON line whose ``questioner_id`` is an integer of ``digits`` digits
    (Python's ``json`` refuses integers above 4300 digits; no encoder writes them)."""
    marker = "__LONG_INTEGER__"
    line = json.dumps({**game, "questioner_id": marker}).encode()
    return line.replace(json.dumps(marker).encode(), b"7" * digits)


def oversized_line(game: dict[str, Any], size: int) -> bytes:
    """``game`` as a JSON line padded (an extra string field) to at least ``size`` bytes."""
    base = len(json.dumps(game).encode())
    return json.dumps({**game, "padding": "x" * max(0, size - base)}).encode()


def gzip_member_with_bad_crc(lines: list[bytes]) -> bytes:
    """A gzip member of ``lines`` whose CRC32 in the trailer is wrong (ISIZE is right)."""
    member = bytearray(_gzip_member(b"".join(line + b"\n" for line in lines)))
    member[-8:-4] = bytes(b ^ 0xFF for b in member[-8:-4])
    return bytes(member)


def incompressible_padding(rng: random.Random, n_chars: int) -> str:
    """``n_chars`` of printable text that gzip cannot shrink much (base64 of random bytes,
    about 3/4 of its size compressed): to make a gzip member span several reads."""
    return base64.b64encode(rng.randbytes(n_chars * 3 // 4 + 3)).decode()[:n_chars]


# --------------------------------------------------------------------------- images


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def write_png(path: Path, pixels: np.ndarray) -> None:
    """A PNG of ``pixels``, written by hand: ``uint16`` gives 16 bits per sample, ``uint8``
    8; shape (H, W) is gray, (H, W, 3) RGB."""
    if pixels.dtype == np.uint16:
        depth, dtype = 16, ">u2"
    elif pixels.dtype == np.uint8:
        depth, dtype = 8, "u1"
    else:
        raise ValueError(f"pixels must be uint8 or uint16, got {pixels.dtype}")
    if pixels.ndim == 2:
        colour = 0
    elif pixels.ndim == 3 and pixels.shape[2] == 3:
        colour = 2
    else:
        raise ValueError(f"pixels must be (H, W) or (H, W, 3), got {pixels.shape}")
    height, width = pixels.shape[:2]
    rows = b"".join(b"\x00" + pixels[y].astype(dtype).tobytes() for y in range(height))
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    path.write_bytes(
        _PNG_SIGNATURE
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", zlib.compress(rows, 9))
        + _png_chunk(b"IEND", b"")
    )


def zero_zlib_stream(n_bytes: int, unit: int = 1 << 20) -> Iterator[bytes]:
    """A valid zlib stream of ``n_bytes`` zero bytes, produced without compressing them all.

    Each ``unit`` of zeros is compressed after a full flush, which resets the compressor:
    from the second unit on, every unit compresses to the same bytes, which are repeated.
    The Adler-32 of ``n`` zero bytes is ``(n mod 65521) << 16 | 1`` and replaces the one
    the compressor computed over the units it really saw. Memory: one unit."""
    c = zlib.compressobj(9)
    zeros = bytes(unit)
    n_units, rest = divmod(n_bytes, unit)
    if n_units < 3:
        out = c.compress(bytes(n_bytes)) + c.flush()
        yield out
        return
    first = c.compress(zeros) + c.flush(zlib.Z_FULL_FLUSH)
    second = c.compress(zeros) + c.flush(zlib.Z_FULL_FLUSH)
    third = c.compress(zeros) + c.flush(zlib.Z_FULL_FLUSH)
    if second != third:  # pragma: no cover - zlib's full flush resets the state
        raise RuntimeError("zlib output after a full flush is not repeatable")
    yield first
    for _ in range(n_units - 1):
        yield second
    tail = c.compress(bytes(rest)) + c.flush()
    yield tail[:-4] + struct.pack(">I", ((n_bytes % 65521) << 16) | 1)


def write_bomb_png(path: Path, width: int, height: int) -> int:
    """An 8-bit gray PNG of ``width`` x ``height`` black pixels, streamed to ``path``: a
    decompression bomb (30000 x 30000 is ~875 KB on disk and 900 MB decoded) written
    without ever holding its pixels. Returns the file size."""
    chunk_limit = 1 << 16
    with open(path, "wb") as fh:
        fh.write(_PNG_SIGNATURE)
        fh.write(_png_chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)))
        pending = b""
        for piece in zero_zlib_stream(height * (width + 1)):
            pending += piece
            while len(pending) >= chunk_limit:
                fh.write(_png_chunk(b"IDAT", pending[:chunk_limit]))
                pending = pending[chunk_limit:]
        if pending:
            fh.write(_png_chunk(b"IDAT", pending))
        fh.write(_png_chunk(b"IEND", b""))
        return fh.tell()


def write_bomb_jpeg(path: Path, width: int, height: int) -> None:
    """A 16 x 16 baseline JPEG whose frame header (SOF0) claims ``width`` x ``height``:
    a few hundred bytes that a decoder would allocate ``width * height`` pixels for."""
    if not (0 < width < 65536 and 0 < height < 65536):
        raise ValueError("JPEG sizes are 16-bit")
    buf = _jpeg_bytes(Image.new("RGB", (16, 16), (90, 120, 150)))
    sof = buf.find(b"\xff\xc0")
    if sof < 0:  # pragma: no cover - Pillow writes baseline JPEGs by default
        raise RuntimeError("no SOF0 marker")
    data = bytearray(buf)
    data[sof + 5 : sof + 9] = struct.pack(">HH", height, width)
    path.write_bytes(bytes(data))


def _jpeg_bytes(im: Image.Image, **options: Any) -> bytes:
    import io

    out = io.BytesIO()
    im.save(out, format="JPEG", quality=95, **options)
    return out.getvalue()


def write_exif_rotated_jpeg(
    path: Path,
    size: tuple[int, int],
    box: tuple[int, int, int, int],
    *,
    orientation: int = 6,
    colour: tuple[int, int, int] = (230, 25, 75),
    background: tuple[int, int, int] = (128, 128, 128),
) -> None:
    """A JPEG of ``size`` (stored pixels) with a filled rectangle covering the pixel xyxy
    ``box`` (``x1 .. x2 - 1``), carrying EXIF ``orientation``: a viewer shows it turned."""
    im = Image.new("RGB", size, background)
    x1, y1, x2, y2 = box
    ImageDraw.Draw(im).rectangle((x1, y1, x2 - 1, y2 - 1), fill=colour)
    exif = Image.Exif()
    exif[0x0112] = orientation
    path.write_bytes(_jpeg_bytes(im, exif=exif.tobytes()))


def write_secret_jpeg(path: Path, marker: bytes) -> bytes:
    """A valid JPEG carrying ``marker`` in a comment segment: a file outside the sources
    root whose reading would show (a JPEG is stored byte for byte, so its comment would
    reach the shards). Returns the file's bytes."""
    body = _jpeg_bytes(Image.new("RGB", (32, 24), (10, 200, 10)))
    if len(marker) > 60000:
        raise ValueError("marker too long for one JPEG comment")
    comment = b"\xff\xfe" + struct.pack(">H", len(marker) + 2) + marker
    data = body[:2] + comment + body[2:]  # right after SOI
    path.write_bytes(data)
    return data


def make_fifo(path: Path) -> None:
    """A named pipe at ``path`` (opening it for reading blocks until a writer comes)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    os.mkfifo(path)


# --------------------------------------------------------------------------- recipes


def billion_laughs_yaml(levels: int = 9, width: int = 10) -> str:
    """A YAML document of a few hundred bytes whose aliases expand to ``width ** levels``
    strings (a billion with the defaults), under a key no recipe has."""
    lines = [f"l0: &l0 [{', '.join(['lol'] * width)}]"]
    for i in range(1, levels):
        lines.append(f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * width)}]")
    return "laughs:\n" + "".join(f"  {line}\n" for line in lines)
