"""InViG adapter: the three hub schemas of ``jxu124/invig`` (as parquet on disk) and the
raw jsonl release, normalized to one :class:`~tio_data.core.schema.GroundingGame`. The
empty first robot slot is checked and each box's convention (pixel or normalized) is
classified, never assumed, because the schemas do not all document them.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator, Sequence
from functools import partial
from itertools import zip_longest
from pathlib import Path, PurePosixPath
from typing import Any

import pyarrow as pa

from tio_data.adapters import register
from tio_data.adapters.base import (
    JSON_LINES_PART_MIB,
    SPLIT_ALIASES,
    Adapter,
    ImagePeek,
    InputFile,
    RawObject,
    ReadContext,
    RecordError,
    SourceNotFoundError,
    build_game,
    check_image,
    json_lines_parts,
    normalize_pairs,
    pixel_size,
)
from tio_data.adapters.image_collections import OPENIMAGES
from tio_data.adapters.source_info import Reference, SourceInfo
from tio_data.core.boxes import BoxError, pixel_xyxy, unlabelled_box_to_pixel
from tio_data.core.image_ids import global_image_id
from tio_data.core.images import ImageInfo, store_embedded
from tio_data.core.paper import PaperRow
from tio_data.core.schema import GroundingGame, Provenance, Reject
from tio_data.io.readers import ParquetRow, Retraction, parquet_columns
from tio_data.io.safe_io import NotRegularFileError

_SPLIT_RE = re.compile(r"(train|validation|valid|val|test)")
_HEX16_STEM = re.compile(r"^[0-9a-fA-F]{16}$")
TARGET_ID = "target"
UNREADABLE = "unreadable"  # a parquet file whose schema cannot be read: read() rejects it
IMAGE_SPLITS = ("train", "validation", "test")  # OpenImages folders under the image root


@register
class InvigAdapter(Adapter):
    """InViG dialogs from the three hub schemas of ``jxu124/invig`` or the raw jsonl release.

    * hub v1 (what TiO trained on), one row per referred object: ``id``, ``dialog`` (pairs),
      ``bbox``, ``category``, ``image_path``, ``global_image_id``, ``raw_target``, ``raw_anns``.
    * hub v2: ``dialog``, ``bbox``, ``image`` (embedded), ``image_id``.
    * hub v3 (current), one row per image: ``ref_list`` [{bbox, category, dialog, id}],
      ``image_info`` {file_name, height, id, width}, ``image`` (embedded).
    * raw release: jsonl with ``filename``, ``width``, ``height``, ``id``, ``label``,
      ``ann`` {bboxes, ref_exp, questions, answers, ref_bboxes} (pixel xyxy).

    The hub schema is detected from the parquet columns. Dialogs are (robot, human) pairs
    whose first pair is ``["", request]``; that empty slot is checked (spec §4), never
    assumed. Whether a box is pixel or normalized xyxy is not documented for every schema,
    so each box is classified by :func:`tio_data.core.boxes.classify_box_convention` (a box that
    fits neither is ``box_convention_ambiguous``) and the count of
    each convention is reported (``bbox_convention/*``). Embedded images are extracted once
    into the build's work dir, content-addressed.
    """

    name = "invig"
    kind = "grounding_game"
    info = SourceInfo(
        tasks=("invig_question", "invig_answer", "invig_grounding"),
        image_collections=("openimages",),
        references={
            "invig": Reference(
                "InViG",
                "the hub copy jxu124/invig (parquet), or the raw release ZhangHanbo/invig-dataset",
                "H. Zhang, Y. Mo, J. Xu, Q. Si, T. Kong. InViG: Interactive Visual-Language "
                "Disambiguation with 21K Human-to-Human Dialogues. "
                "https://github.com/ZhangHanbo/invig-dataset, 2023.",
            )
        },
        paper_rows={"invig": PaperRow("InViG", "VG + dialog", 17_700, 18_100)},
        cites_images=(OPENIMAGES,),
    )
    default_images = "openimages"

    @classmethod
    def option_defaults(cls) -> dict[str, Any]:
        # part_mib: the raw release's JSON lines are scanned in parts of that many MiB
        return {"part_mib": JSON_LINES_PART_MIB}

    def discover(self) -> list[InputFile]:
        self._require_root()
        files: list[InputFile] = []
        candidates = sorted(self.root.glob("*.parquet")) + sorted(self.root.glob("data/*.parquet"))
        for path in candidates:
            layout = _hub_layout(path)
            files.append(InputFile(_split_of(path), path, self.rel(path), layout))
        for path in sorted(self.root.glob("*.jsonl")) + sorted(self.root.glob("*.jsonl.gz")):
            files += json_lines_parts(
                _split_of(path), path, self.rel(path), "raw", part_mib=self.options["part_mib"]
            )
        if not files:
            raise SourceNotFoundError(
                f"source {self.source!r}: no InViG files in {self.root} (expected the hub's "
                "data/{split}-*.parquet or the raw release's {split}.jsonl)"
            )
        self._require_one_layout(files, ignore=frozenset({UNREADABLE}))
        if any(f.layout in ("hub-v1", "raw") for f in files):  # v2/v3 embed their images
            self._require_image_root()
        return files

    def read(self, f: InputFile, ctx: ReadContext) -> Iterator[GroundingGame | Reject | Retraction]:
        if f.layout == "raw":
            yield from self._read_raw(f, ctx)
            return
        rows = self.parquet_rows(f, ctx, batch_size=64)
        if f.layout == UNREADABLE:
            bad = next((i for i in rows if isinstance(i, Reject)), None)
            if bad is None:  # the rows read now, but the schema (so the layout) could not
                bad = self.reject(
                    f, "file_unreadable", "the parquet schema could not be read", row=0
                )
            yield bad
            return
        for item in rows:
            if not isinstance(item, ParquetRow):
                yield item
                continue
            row = item.value
            if f.layout == "hub-v3":
                yield from self._read_v3_row(f, ctx, item.row, row)
            else:
                prov = Provenance(file=f.rel, row=item.row)
                build = self._v1 if f.layout == "hub-v1" else self._v2
                # hub v2 has no id column: its records are "{image_id}-{row}" (see _v2)
                v2_id = f"{row.get('image_id')}-{item.row}"
                record_id = row.get("id") if f.layout == "hub-v1" else v2_id
                peek = self._peek_v1 if f.layout == "hub-v1" else self._peek_v2
                yield self.guarded(
                    f,
                    prov,
                    record_id,
                    partial(build, row, f, ctx, prov),
                    ctx,
                    peek=partial(peek, row, ctx),
                )

    def _read_v3_row(
        self, f: InputFile, ctx: ReadContext, row_index: int, row: dict[str, Any]
    ) -> Iterator[GroundingGame | Reject]:
        refs = row.get("ref_list") or []
        image = _extract_once(row.get("image"), ctx)  # one image, several refs
        peek = partial(self._peek_v3, row, image)
        if not isinstance(refs, list) or not refs:
            prov = Provenance(file=f.rel, row=row_index)
            make = partial(_raise, RecordError("record_invalid", "ref_list is empty"))
            yield self.guarded(f, prov, None, make, ctx, peek=peek)
            return
        for i, ref in enumerate(refs):
            prov = Provenance(file=f.rel, row=row_index, item=i)
            ref_id = ref.get("id") if isinstance(ref, dict) else None
            make = partial(self._v3, row, ref, image, f, ctx, prov)
            yield self.guarded(f, prov, ref_id, make, ctx, peek=peek)

    # ----------------------------------------------------------------- image of a row

    def _v1_image(self, row: dict[str, Any]) -> tuple[str, Path]:
        """(global id, confined path) of a hub v1 row; the id must name the file."""
        global_id = global_image_id("openimages", row["global_image_id"])
        path = self.image_file(row["image_path"])
        _check_stem(path, global_id)
        return global_id, path

    def _peek_v1(self, row: dict[str, Any], ctx: ReadContext) -> ImagePeek:
        """A rejected row's image: its id, else its file name's stem (the ImageID)."""
        return ImagePeek.of(
            [
                lambda: global_image_id("openimages", row["global_image_id"]),
                lambda: global_image_id("openimages", PurePosixPath(row["image_path"]).stem),
            ],
            lambda: self.image_file(row["image_path"]),
        )

    def _peek_v2(self, row: dict[str, Any], ctx: ReadContext) -> ImagePeek:
        digest = _extract_once(row.get("image"), ctx)
        return ImagePeek(
            global_id=global_image_id("openimages", row["image_id"]),
            embedded_sha256=None if isinstance(digest, RecordError) else digest,
        )

    def _peek_v3(self, row: dict[str, Any], image: str | RecordError) -> ImagePeek:
        return ImagePeek(
            global_id=global_image_id("openimages", row["image_info"]["id"]),
            embedded_sha256=None if isinstance(image, RecordError) else image,
        )

    # ----------------------------------------------------------------- hub schemas

    def _v1(
        self, row: dict[str, Any], f: InputFile, ctx: ReadContext, prov: Provenance
    ) -> GroundingGame:
        global_id, image_path = self._v1_image(row)
        info = check_image(ctx, path=image_path, embedded_sha256=None)
        objects = [self._target(row["bbox"], row.get("category"), info.width, info.height, ctx)]
        objects += _candidates(
            row.get("raw_anns"), row.get("raw_target"), info.width, info.height, ctx
        )
        return self._game(
            ctx,
            f,
            prov,
            record_id=row["id"],
            global_id=global_id,
            objects=objects,
            pairs=row["dialog"],
            image_path=image_path,
            info=info,
        )

    def _v2(
        self, row: dict[str, Any], f: InputFile, ctx: ReadContext, prov: Provenance
    ) -> GroundingGame:
        digest = _extract(row["image"], ctx)
        info = check_image(ctx, path=None, embedded_sha256=digest)
        global_id = global_image_id("openimages", row["image_id"])
        objects = [self._target(row["bbox"], row.get("category"), info.width, info.height, ctx)]
        return self._game(
            ctx,
            f,
            prov,
            record_id=f"{global_id.partition('.')[2]}-{prov.row}",
            global_id=global_id,
            objects=objects,
            pairs=row["dialog"],
            digest=digest,
            info=info,
        )

    def _v3(
        self,
        row: dict[str, Any],
        ref: dict[str, Any],
        image: str | RecordError,
        f: InputFile,
        ctx: ReadContext,
        prov: Provenance,
    ) -> GroundingGame:
        if isinstance(image, RecordError):
            raise image
        digest = image
        info = check_image(ctx, path=None, embedded_sha256=digest)
        image_info = row["image_info"]
        objects = [self._target(ref["bbox"], ref.get("category"), info.width, info.height, ctx)]
        return self._game(
            ctx,
            f,
            prov,
            record_id=ref["id"],
            global_id=global_image_id("openimages", image_info["id"]),
            objects=objects,
            pairs=ref["dialog"],
            digest=digest,
            info=info,
            annotated_size=(pixel_size(image_info["width"]), pixel_size(image_info["height"])),
        )

    # ----------------------------------------------------------------- raw release

    def _read_raw(
        self, f: InputFile, ctx: ReadContext
    ) -> Iterator[GroundingGame | Reject | Retraction]:
        yield from self.records_of(
            f,
            ctx,
            self.json_lines(f, ctx),
            record_id=lambda rec: rec.get("id") if isinstance(rec, dict) else None,
            make=lambda rec, prov: self._raw(rec, f, ctx, prov),
            peek=lambda rec: self._peek_raw(rec, f.split),
        )

    def _raw_image(self, rec: dict[str, Any], split: str) -> tuple[str, Path]:
        filename = rec["filename"]
        if not isinstance(filename, str):
            raise RecordError("record_invalid", "filename must be a string")
        return global_image_id("openimages", Path(filename).stem), self._raw_image_path(
            filename, split
        )

    def _peek_raw(self, rec: Any, split: str) -> ImagePeek:
        return ImagePeek.of(
            lambda: global_image_id("openimages", Path(rec["filename"]).stem),
            lambda: self._raw_image_path(rec["filename"], split),
        )

    def _raw(
        self, rec: dict[str, Any], f: InputFile, ctx: ReadContext, prov: Provenance
    ) -> GroundingGame:
        ann = rec["ann"]
        questions, answers = list(ann["questions"]), list(ann["answers"])
        if len(answers) > len(questions):
            raise RecordError(
                "dialog_malformed", f"{len(answers)} answers for {len(questions)} questions"
            )
        pairs = [
            ["", ann["ref_exp"]],
            *([q, a] for q, a in zip_longest(questions, answers, fillvalue="")),
        ]
        global_id, image_path = self._raw_image(rec, f.split)
        info = check_image(ctx, path=image_path, embedded_sha256=None)
        target_box = pixel_xyxy(ann["ref_bboxes"][0])
        objects = [self._target(target_box, rec.get("label"), info.width, info.height, ctx)]
        others = [pixel_xyxy(b) for b in ann.get("bboxes", [])]
        objects += [
            RawObject(f"ann{i}", None, b)
            for i, b in enumerate(o for o in others if o != target_box)
        ]
        return self._game(
            ctx,
            f,
            prov,
            record_id=rec["id"],
            global_id=global_id,
            objects=objects,
            pairs=pairs,
            image_path=image_path,
            info=info,
            annotated_size=(pixel_size(rec["width"]), pixel_size(rec["height"])),
        )

    def _raw_image_path(self, filename: str, split: str) -> Path:
        # The raw release gives a bare file name; OpenImages keeps images in split folders,
        # and an evaluation record may be on an image of another OpenImages split.
        folders = [self.image_root, self.image_root / split]
        folders += [self.image_root / s for s in IMAGE_SPLITS if s != split]
        candidates = [self.image_file(filename, under=folder) for folder in folders]
        return next((p for p in candidates if p.exists()), candidates[0])

    # ----------------------------------------------------------------- shared

    def _target(
        self, box: Sequence[float], category: str | None, width: int, height: int, ctx: ReadContext
    ) -> RawObject:
        return RawObject(TARGET_ID, category, _to_pixel(box, width, height, ctx))

    def _game(
        self,
        ctx: ReadContext,
        f: InputFile,
        prov: Provenance,
        *,
        record_id: str,
        global_id: str,
        objects: list[RawObject],
        pairs: Sequence[Sequence[str]],
        image_path: Path | None = None,
        digest: str | None = None,
        info: ImageInfo,
        annotated_size: tuple[int, int] | None = None,
    ) -> GroundingGame:
        """Normalize one referred object; the image is a file (``image_path``) or embedded
        bytes already extracted (``digest``).

        A dialog left with the opening request alone (after the parity rule) is
        ``dialog_too_short``: TiO's InViG code cannot render it (its answer task would take
        the request as the human's answer)."""
        if isinstance(pairs, str | bytes) or not isinstance(pairs, Sequence | list):
            raise RecordError("dialog_malformed", "dialog must be a list of pairs")
        dialog = normalize_pairs(
            [tuple(p) for p in pairs], first_slot_empty=True, parity=ctx.grounding_parity, ctx=ctx
        )
        if len(dialog) < 3:
            raise RecordError(
                "dialog_too_short",
                f"the dialog has {len(dialog)} utterance(s); InViG needs the request and at "
                "least one question and answer",
            )
        return build_game(
            ctx,
            source=self.source,
            split=f.split,
            record_id=record_id,
            image_global_id=global_id,
            image_path=image_path,
            embedded_sha256=digest,
            annotated_size=annotated_size,
            objects=objects,
            target_id=TARGET_ID,
            dialog=dialog,
            status=None,
            provenance=prov,
            image_info=info,
        )


def _hub_layout(path: Path) -> str:
    try:
        columns = set(parquet_columns(path))
    except (pa.ArrowException, NotRegularFileError, OSError):
        return UNREADABLE  # truncated/corrupt: read() yields its file_unreadable reject
    if {"ref_list", "image_info"} <= columns:
        return "hub-v3"
    if {"image_path", "global_image_id", "dialog", "bbox"} <= columns:
        return "hub-v1"
    if {"image", "image_id", "dialog", "bbox"} <= columns:
        return "hub-v2"
    raise SourceNotFoundError(f"{path}: not a known InViG hub schema (columns: {sorted(columns)})")


def _split_of(path: Path) -> str:
    m = _SPLIT_RE.search(path.name)
    if not m:
        raise SourceNotFoundError(f"{path}: cannot tell the split from the file name")
    return SPLIT_ALIASES[m.group(1)]


def _raise(err: Exception) -> GroundingGame:
    raise err


def _check_stem(path: Path, global_id: str) -> None:
    """A file named by an OpenImages id must be the image the record says (a renamed file
    would put another photo under this id, past the leakage check)."""
    stem = path.stem
    if _HEX16_STEM.match(stem) and f"openimages.{stem.lower()}" != global_id:
        raise RecordError(
            "image_id_inconsistent", f"image file {path.name} is not the image {global_id}"
        )


def _to_pixel(box: Sequence[float], width: int, height: int, ctx: ReadContext) -> tuple[float, ...]:
    """A box of unstated convention (pixel or normalized xyxy) -> pixel xyxy, counted."""
    convention, xyxy = unlabelled_box_to_pixel(box, width, height)
    ctx.counters[f"bbox_convention/{convention}"] += 1
    return xyxy


def _candidates(
    raw_anns: str | None,
    raw_target: Sequence[int] | None,
    width: int,
    height: int,
    ctx: ReadContext,
) -> list[RawObject]:
    """Other objects of the image from hub v1's ``raw_anns`` (JSON), the target excluded.
    Candidates are context, never rendered: an unreadable list or box drops only what is
    unreadable (counted)."""
    if not raw_anns:
        return []
    try:
        anns = json.loads(raw_anns)
        target_index = set(raw_target or [])
        items = [(i, a) for i, a in enumerate(anns) if i not in target_index]
    except (json.JSONDecodeError, RecursionError, TypeError, ValueError):
        ctx.counters["raw_anns_unreadable"] += 1
        return []
    out = []
    for i, a in items:
        try:
            out.append(
                RawObject(f"ann{i}", a.get("category"), _to_pixel(a["bbox"], width, height, ctx))
            )
        except (BoxError, KeyError, AttributeError, TypeError) as exc:
            code = exc.code if isinstance(exc, BoxError) else "record_invalid"
            ctx.counters[f"object_dropped/{code}"] += 1
    return out


def _extract_once(image: Any, ctx: ReadContext) -> str | RecordError:
    """:func:`_extract` for a row shared by several records: the error is kept, to be
    reported for each of them."""
    try:
        return _extract(image, ctx)
    except RecordError as err:
        return err


def _extract(image: Any, ctx: ReadContext) -> str:
    """The HF Image feature: a struct {bytes, path}; extract the bytes to the work dir."""
    data = image.get("bytes") if isinstance(image, dict) else None
    if not data:
        raise RecordError("image_missing", "the row has no embedded image bytes")
    return store_embedded(data, ctx.images_dir)
