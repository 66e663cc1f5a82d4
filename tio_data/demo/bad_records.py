"""Bad records planted after every good record, one per rejection reason, with their rejects.
A build promises that every record it reads is used or rejected with a reason at its
position; each planted record comes with the reject the build must report for it
(``EXPECTED_REJECTS.jsonl``), which makes that promise checkable end to end.
"""

from __future__ import annotations

import dataclasses
import io
import json
import random
import zlib
from collections.abc import Callable
from typing import Any

from PIL import Image

from tio_data.demo.guesswhat import (
    _GuessWhatIds,
    _GuessWhatSplitWriters,
    _gw_image_record,
    _gw_primary_rel,
    _make_game,
)
from tio_data.demo.invig import _invig_hub1_row, _InvigSplitWriters, _InvigState, _make_ref
from tio_data.demo.scene import _ImageSpec
from tio_data.demo.writers import _dumps, _gzip_member, _Run
from tio_data.io.readers import DEFAULT_MAX_RECORD_BYTES

_BOMB_SIZE = 60_000  # pixels a side claimed by the bomb's header: 3.6e9 pixels, far over the limit
# Blank bytes after the lines of the CRC-failed member: more than one decompression chunk of the
# reader (tio_data.io.readers._OUT_CHUNK, 1 MiB), so its lines come out before the trailer is read.
_CRC_PADDING = 2 << 20

Planted = list[tuple[str, bytes]]  # (expected reason, the line as written)


@dataclasses.dataclass
class _GwPlanter:
    """What every planted game is made from: fresh, valid games on a training image."""

    run: _Run
    rng: random.Random
    ids: _GuessWhatIds
    image: _ImageSpec

    def fresh(self, img: _ImageSpec | None = None) -> dict[str, Any]:
        img = img or self.image
        game = _make_game(self.rng, self.ids, img, self.rng.choice(img.objects))
        return _gw_image_record(dataclasses.replace(game, status="success"))

    def on_new_image(self, data: bytes | None, size: tuple[int, int] | None = None) -> bytes:
        """A game on a new image id whose file holds ``data`` (None: a directory of that
        name), annotated with ``size`` (default: the template's)."""
        image_id = self.ids.image.next()  # no good record has it
        rel = f"train2014/COCO_train2014_{image_id:012d}.jpg"
        if data is None:
            (self.run.root / "coco" / rel).mkdir(parents=True)
        else:
            self.run.path(f"coco/{rel}").write_bytes(data)
        width, height = size or (self.image.width, self.image.height)
        spec = dataclasses.replace(
            self.image, key=str(image_id), rel_path=rel, width=width, height=height
        )
        return _dumps(self.fresh(spec))


def _target(rec: dict[str, Any]) -> dict[str, Any]:
    return next(o for o in rec["objects"] if o["id"] == rec["object_id"])


def _edited(p: _GwPlanter, edit: Callable[[dict[str, Any]], object]) -> bytes:
    """A fresh game changed in place by ``edit``, as its line."""
    rec = p.fresh()
    edit(rec)
    return _dumps(rec)


def _gw_read_cases(p: _GwPlanter) -> Planted:
    """The original cases: lines that do not parse, a missing image, bad boxes and dialogs."""
    image = p.image

    def utf8(rec: dict[str, Any]) -> None:
        rec["qas"][0]["question"] = "is it the BADBYTES one?"

    def zero_area(rec: dict[str, Any]) -> None:
        _target(rec)["bbox"][2], _target(rec)["area"] = 0, 0.0

    def outside(rec: dict[str, Any]) -> None:
        box = _target(rec)["bbox"]
        box[0], box[2] = rec["image"]["width"] - 10, 40  # x + w = width + 30

    missing_id = p.ids.image.next()  # never rendered
    missing = dataclasses.replace(
        image, key=str(missing_id), rel_path=f"train2014/COCO_train2014_{missing_id:012d}.jpg"
    )
    return [
        ("json_malformed", _dumps(p.fresh())[:200]),
        ("utf8_invalid", _edited(p, utf8).replace(b"BADBYTES", b"caf\xff\xfe")),
        ("image_missing", _dumps(p.fresh(missing))),
        ("box_zero_area", _edited(p, zero_area)),
        ("box_outside_image", _edited(p, outside)),
        ("box_nan", _edited(p, lambda r: _target(r)["bbox"].__setitem__(0, float("nan")))),
        ("target_not_found", _edited(p, lambda r: r.update(object_id=p.ids.object.next()))),
        ("dialog_empty", _edited(p, lambda r: r.update(qas=[]))),
    ]


def _gw_path_and_image_cases(p: _GwPlanter) -> Planted:
    """Image paths that must not be opened, image files that must not be decoded, image ids
    that do not name the file. The outside paths need not exist: they are refused first."""
    other = p.ids.image.next()  # an id that is not the template's

    def file_name(name: str) -> Callable[[dict[str, Any]], None]:
        return lambda rec: rec["image"].update(file_name=name)

    return [
        ("path_outside_sources", _edited(p, file_name("../../outside.jpg"))),
        ("path_outside_sources", _edited(p, file_name(f"/{p.image.rel_path}"))),  # absolute
        ("image_not_a_file", p.on_new_image(None)),
        ("image_too_large", p.on_new_image(_jpeg_bomb(), (_BOMB_SIZE, _BOMB_SIZE))),
        ("image_format_unsupported", p.on_new_image(_tiff(p.image.width, p.image.height))),
        ("image_id_malformed", _edited(p, lambda r: r["image"].update(id="abc"))),
        ("image_id_inconsistent", _edited(p, file_name(f"COCO_train2014_{other:012d}.jpg"))),
    ]


def _gw_value_cases(p: _GwPlanter) -> Planted:
    """Texts and numbers that parse as JSON but must not reach a prompt or a box."""

    def question(text: str) -> Callable[[dict[str, Any]], None]:
        return lambda rec: rec["qas"][0].update(question=text)

    def coordinate(index: int, value: object) -> Callable[[dict[str, Any]], None]:
        return lambda rec: _target(rec)["bbox"].__setitem__(index, value)

    huge = _edited(p, question("is it the " + "very " * (DEFAULT_MAX_RECORD_BYTES // 5) + "one?"))
    return [
        ("text_has_location_token", _edited(p, question("is it the one at <bin_5>?"))),
        ("text_invalid", _edited(p, question("is it the \ud800 one?"))),  # json: "\ud800"
        ("box_malformed", _edited(p, coordinate(0, 10**399))),  # 400 digits: no float
        ("box_malformed", _edited(p, coordinate(1, "12.5"))),
        ("box_degenerate", _edited(p, coordinate(2, 1e-9))),  # one bin for x1 and x2
        ("number_out_of_range", _width_1e400(p.fresh())),
        ("record_too_large", huge),
    ]


def _width_1e400(rec: dict[str, Any]) -> bytes:
    """A line whose image width is the literal ``1e400`` (JSON parses it to inf)."""
    line = _dumps(rec)
    literal = b'"width": %d,' % rec["image"]["width"]
    assert line.count(literal) == 1
    return line.replace(literal, b'"width": 1e400,')


def _jpeg_bomb() -> bytes:
    """A small JPEG whose SOF header claims ``_BOMB_SIZE`` pixels a side."""
    buf = io.BytesIO()
    Image.new("RGB", (8, 8), (128, 128, 128)).save(buf, format="JPEG")
    data = bytearray(buf.getvalue())
    pos = 2  # after SOI: walk the marker segments up to the frame header
    while data[pos + 1] not in (0xC0, 0xC1, 0xC2):
        pos += 2 + int.from_bytes(data[pos + 2 : pos + 4], "big")
    data[pos + 5 : pos + 9] = _BOMB_SIZE.to_bytes(2, "big") * 2  # height, then width
    return bytes(data)


def _tiff(width: int, height: int) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (width, height), (90, 140, 200)).save(buf, format="TIFF")
    return buf.getvalue()


def _plant_guesswhat(
    run: _Run,
    rng: random.Random,
    ids: _GuessWhatIds,
    templates: list[_ImageSpec],
    w: _GuessWhatSplitWriters,
) -> list[dict[str, Any]]:
    """Append one bad game per case to the primary train file, then a truncated member.

    * ``guesswhat/guesswhat.train.jsonl.gz`` (variant "image"), after the good games, one line per
      case of :func:`_gw_read_cases`, :func:`_gw_path_and_image_cases` and
      :func:`_gw_value_cases` (bytes that do not parse; image paths that leave the sources root or
      name a directory, a decompression bomb, a TIFF behind a ``.jpg`` name; malformed or
      inconsistent image ids; utterances with a location token or a lone surrogate; boxes that
      are not numbers, overflow or quantize to nothing; a width of ``1e400``; a line over the
      recipe's default ``limits.max_record_bytes``), then a gzip member cut short so that no line
      of it can be decoded (one ``file_unreadable`` at its first line).

    What planted records point at (a directory named like an image, the bomb, the TIFF) is new
    under ``coco/train2014/``, with image ids no good record uses; the paths that lead outside the
    tree name nothing that exists, and nothing is written outside it.
    """
    p = _GwPlanter(run, rng, ids, templates[0])
    planted = _gw_read_cases(p) + _gw_path_and_image_cases(p) + _gw_value_cases(p)
    rejects = []
    for reason, line in planted:
        w.primary.write(line)
        rejects.append(_reject("guesswhat", w.primary_rel, reason, line=w.primary.lines))
    tail = [_dumps(p.fresh(rng.choice(templates))) + b"\n" for _ in range(3)]
    w.primary.append_raw(_truncated_member(tail))
    first_lost = w.primary.lines + 1
    rejects.append(_reject("guesswhat", w.primary_rel, "file_unreadable", line=first_lost))
    return rejects


def _plant_guesswhat_eval(
    run: _Run,
    rng: random.Random,
    ids: _GuessWhatIds,
    images: list[_ImageSpec],
    split: str,
    good_lines: int,
) -> list[dict[str, Any]]:
    """Append to an evaluation file (closed, ``good_lines`` lines long) a member with one
    rejected game on a training image, then a CRC-failed member of two good games.

    ``images`` are training images, best ones no good evaluation game is on, so that only
    these rejects make them evaluation images.

    ``guesswhat/guesswhat.valid.jsonl.gz`` is an evaluation file, hence the members of its own after
    the good games: one rejected game on a training image (a rejected evaluation record must still
    keep its image out of train), then a member of two good-looking games on training images
    whose CRC32 fails. That member is padded past one decompression chunk of the reader, so
    its lines are delivered before its trailer is checked: the scan must retract them
    (``file_unreadable`` at each line, their images still evaluation images), and the reader
    reports the unread rest at the next line. It lives in the evaluation file because in the
    train file it would hide the truncated member (a reader stops at the first failed member).
    """
    rel = _gw_primary_rel(split)
    p = _GwPlanter(run, rng, ids, images[0])

    def zero_area(rec: dict[str, Any]) -> None:
        _target(rec)["bbox"][3], _target(rec)["area"] = 0, 0.0

    rejected = _edited(p, zero_area)
    retracted = [_dumps(p.fresh(images[i % len(images)])) for i in (1, 2)]
    with (run.root / rel).open("ab") as fh:
        fh.write(_gzip_member(rejected + b"\n"))
        fh.write(_crc_failed_member([line + b"\n" for line in retracted]))
    first = good_lines + 1
    rejects = [_reject("guesswhat", rel, "box_zero_area", line=first)]
    lines = range(first + 1, first + 2 + len(retracted))  # each retracted line, then the rest
    return rejects + [_reject("guesswhat", rel, "file_unreadable", line=n) for n in lines]


def _crc_failed_member(lines: list[bytes]) -> bytes:
    """A gzip member of ``lines`` and ``_CRC_PADDING`` spaces (no newline) whose CRC32 fails.

    zlib checks the CRC when it reaches the trailer; the padding puts the trailer beyond the
    reader's first decompression chunk, so the lines are delivered first and must be
    retracted. The padding is the start of the line after them, which is never completed.
    """
    member = bytearray(_gzip_member(b"".join(lines) + b" " * _CRC_PADDING))
    member[-8] ^= 0xFF  # the trailer: CRC32 (4 bytes), then ISIZE (4 bytes)
    return bytes(member)


def _truncated_member(lines: list[bytes]) -> bytes:
    """A gzip member of ``lines`` cut (by >= 20 bytes) so no complete line can be decoded.

    Any reader then fails with an unexpected end of stream before delivering a line of this
    member, so the position of the failure is the member's first line whatever the reader's
    chunking.
    """
    member = _gzip_member(b"".join(lines))

    def decodable(n: int) -> int:
        return len(zlib.decompressobj(wbits=31).decompress(member[:n]))

    lo, hi = 11, len(member) - 20  # keep the 10-byte header: the stream is gzip, just cut short
    if decodable(hi) < len(lines[0]):
        return member[:hi]
    while lo < hi:  # largest prefix that still decodes less than the first line
        mid = (lo + hi + 1) // 2
        if decodable(mid) < len(lines[0]):
            lo = mid
        else:
            hi = mid - 1
    return member[:lo]


def _reject(
    source: str, file: str, reason: str, *, line: int | None = None, row: int | None = None
) -> dict[str, Any]:
    return {"source": source, "file": file, "line": line, "row": row, "reason": reason}


def _plant_invig(
    state: _InvigState, image: _ImageSpec, w: _InvigSplitWriters
) -> list[dict[str, Any]]:
    """Append one bad row per case to the primary train parquet (after every good row)."""

    def fresh(**changes: Any) -> dict[str, Any]:
        return _invig_hub1_row(_make_ref(state.rng, state.ref_ids.next(), image, 0)) | changes

    rows = _invig_box_and_dialog_cases(fresh, image) + _invig_image_and_text_cases(
        fresh, state, image
    )
    rejects = []
    for reason, bad in rows:
        rejects.append(_reject("invig", w.primary_rel, reason, row=w.primary.count))
        w.primary.write(bad)
    return rejects


_Fresh = Callable[..., dict[str, Any]]


def _with_box(row: dict[str, Any], box: list[float]) -> dict[str, Any]:
    """The row with its target box replaced, in ``bbox`` and in ``raw_anns`` alike."""
    anns = json.loads(row["raw_anns"])
    anns[row["raw_target"][0]]["bbox"] = box
    return row | {"bbox": box, "raw_anns": json.dumps(anns)}


def _invig_box_and_dialog_cases(fresh: _Fresh, image: _ImageSpec) -> list[tuple[str, Any]]:
    x0, y0, x1, y1 = image.objects[0].box.xyxy()
    first_slot, parity = fresh(), fresh()
    first_slot["dialog"][0] = ["which one?", "the cup"]
    parity["dialog"].append(["is it the red one?", ""])
    parity["dialog_cn"].append(["是红色的那个吗？", ""])
    return [
        ("box_nan", _with_box(fresh(), [float("nan"), y0, x1, y1])),
        ("box_zero_area", _with_box(fresh(), [x0, y0, x0, y1])),
        ("box_outside_image", _with_box(fresh(), [image.width - 30.0, y0, image.width + 40.0, y1])),
        ("dialog_empty", fresh(dialog=[], dialog_cn=[])),
        ("dialog_first_slot_not_empty", first_slot),
        ("dialog_parity", parity),
    ]


def _invig_image_and_text_cases(
    fresh: _Fresh, state: _InvigState, image: _ImageSpec
) -> list[tuple[str, Any]]:
    key, other = state.new_hex(), state.new_hex()  # never rendered
    missing = {"image_path": f"train/{key}.jpg", "global_image_id": f"openimages.{key}"}
    location = fresh()
    location["dialog"][1][1] = "the one at <BIN_12>."  # TiO lower-cases: a real token
    return [
        ("image_missing", fresh(**missing)),
        ("path_outside_sources", fresh(image_path="../../x.jpg")),
        ("image_id_malformed", fresh(global_image_id="openimages.not-hex")),
        ("image_id_inconsistent", fresh(global_image_id=f"openimages.{other}")),
        ("box_convention_ambiguous", _with_box(fresh(), [0.1, 0.2, 1.2, 0.9])),
        ("dialog_too_short", fresh(dialog=[["", "the red cup."]], dialog_cn=[["", "红杯子。"]])),
        ("text_has_location_token", location),
    ]
