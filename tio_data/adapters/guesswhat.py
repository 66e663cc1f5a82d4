"""GuessWhat?! adapter: the games of both published JSON-lines variants and of the hub
parquet copy, normalized to one :class:`~tio_data.core.schema.GroundingGame`.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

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
    json_lines_parts,
    normalize_pairs,
    pixel_size,
)
from tio_data.adapters.image_collections import COCO
from tio_data.adapters.source_info import Reference, SourceInfo
from tio_data.core.boxes import coco_xywh_to_xyxy, pixel_xyxy
from tio_data.core.image_ids import global_image_id, id_in_file_name, lenient_global_id
from tio_data.core.paper import PaperRow
from tio_data.core.schema import GroundingGame, Provenance, Reject
from tio_data.io.readers import Retraction

_JSONL_RE = re.compile(r"^guesswhat\.(train|valid|test)\.jsonl(\.gz)?$")
_PARQUET_RE = re.compile(r"^(train|validation|valid|test)[-_.]")
_COCO_NAME_RE = re.compile(r"^COCO_([a-z]+\d{4})_(\d+)\.\w+$")
HUB_COLUMNS = [
    "raw_objects",
    "raw_info",
    "dialog",
    "bbox",
    "global_image_id",
    "image_path",
    "anns_id",
]


@register
class GuessWhatAdapter(Adapter):
    """GuessWhat?! games from the JSON-lines release or the hub parquet copy.

    * ``guesswhat.{train,valid,test}.jsonl.gz``, variant "image": ``image`` {id, file_name,
      width, height}, ``objects`` a list, ``qas`` [{question, answer}], ``id``; variant
      "picture": ``picture`` {...}, ``picture_id``, ``dialogue_id``, ``objects`` a dict keyed
      by the object id, ``qas`` [{q, a}]. The variant is detected per line, so a file may
      even mix them.
    * hub copy ``jxu124/guesswhat`` as parquet: ``raw_objects`` / ``raw_info`` JSON strings,
      ``dialog`` [[q, a]], ``bbox``, ``global_image_id``, ``image_path``, ``anns_id``.

    Boxes are COCO ``[x, y, w, h]`` pixels in every variant. Images are COCO 2014, under the
    image root as ``train2014/COCO_train2014_%012d.jpg`` (the folder is read from the name).
    """

    name = "guesswhat"
    kind = "grounding_game"
    info = SourceInfo(
        tasks=("guesswhat_question", "guesswhat_answer", "guesswhat_grounding"),
        image_collections=("coco",),
        references={
            "guesswhat": Reference(
                "GuessWhat?!",
                "guesswhat.{train,valid,test}.jsonl.gz, or the hub copy jxu124/guesswhat",
                "H. de Vries, F. Strub, S. Chandar, O. Pietquin, H. Larochelle, A. Courville. "
                "GuessWhat?! Visual object discovery through multi-modal dialogue. CVPR 2017.",
            )
        },
        paper_rows={"guesswhat": PaperRow("GuessWhat?!", "VG + dialog", 40_100, 68_700)},
        cites_images=(COCO,),
    )
    default_images = "coco"

    @classmethod
    def option_defaults(cls) -> dict[str, Any]:
        # TiO trained on successful games only; null keeps every status. part_mib: a big
        # JSON-lines file is scanned in parts of that many decompressed MiB.
        return {"status": ["success"], "part_mib": JSON_LINES_PART_MIB}

    def discover(self) -> list[InputFile]:
        self._require_root()
        files: list[InputFile] = []
        for path in sorted(self.root.iterdir()):
            m = _JSONL_RE.match(path.name)
            if m:
                files += json_lines_parts(
                    SPLIT_ALIASES[m.group(1)],
                    path,
                    self.rel(path),
                    "jsonl",
                    part_mib=self.options["part_mib"],
                )
        parquet = sorted(self.root.glob("*.parquet")) + sorted(self.root.glob("data/*.parquet"))
        for path in parquet:
            m = _PARQUET_RE.match(path.name)
            if m:
                files.append(InputFile(SPLIT_ALIASES[m.group(1)], path, self.rel(path), "hub"))
        if not files:
            raise SourceNotFoundError(
                f"source {self.source!r}: no GuessWhat?! files in {self.root} (expected "
                "guesswhat.{train,valid,test}.jsonl.gz or the hub's data/{split}-*.parquet)"
            )
        self._require_one_layout(files)
        self._require_image_root()
        return files

    def read(self, f: InputFile, ctx: ReadContext) -> Iterator[GroundingGame | Reject | Retraction]:
        if f.layout == "hub":
            yield from self._read_hub(f, ctx)
        else:
            yield from self._read_jsonl(f, ctx)

    # ----------------------------------------------------------------- jsonl

    def _read_jsonl(
        self, f: InputFile, ctx: ReadContext
    ) -> Iterator[GroundingGame | Reject | Retraction]:
        yield from self.records_of(
            f,
            ctx,
            self.json_lines(f, ctx),
            record_id=_game_id,
            make=lambda game, prov: self._game_from_jsonl(game, f, ctx, prov),
            peek=self._peek_jsonl,
        )

    @staticmethod
    def _jsonl_image_fields(game: dict[str, Any]) -> tuple[str, dict[str, Any]]:
        """(global id, image dict) of a game of either variant."""
        if "picture" in game:  # variant "picture"
            image, raw_id = game["picture"], game["picture_id"]
        else:  # variant "image"
            image = game["image"]
            raw_id = image["id"]
        return global_image_id("coco", raw_id), image

    def _jsonl_image(self, game: dict[str, Any]) -> tuple[str, Path, dict[str, Any]]:
        """(global id, confined path, image dict) of a game of either variant."""
        global_id, image = self._jsonl_image_fields(game)
        return global_id, self._coco_path(image["file_name"], global_id), image

    def _peek_jsonl(self, game: Any) -> ImagePeek:
        """A rejected game's image: its id read leniently (``589.0`` is 589), else the
        number in its file name."""

        def image() -> dict[str, Any]:
            return game["picture"] if "picture" in game else game["image"]

        return ImagePeek.of(
            [
                lambda: lenient_global_id(
                    "coco", game["picture_id"] if "picture" in game else image()["id"]
                ),
                lambda: id_in_file_name("coco", image()["file_name"]),
            ],
            lambda: self._coco_path(image()["file_name"], None),
        )

    def _game_from_jsonl(
        self, game: dict[str, Any], f: InputFile, ctx: ReadContext, prov: Provenance
    ) -> GroundingGame:
        if not isinstance(game, dict):
            raise RecordError(
                "record_invalid", f"a game must be a JSON object, got {type(game).__name__}"
            )
        self._check_status(game.get("status"))
        global_id, image_path, image = self._jsonl_image(game)
        if "picture" in game:  # variant "picture": objects a dict keyed by the object id
            qas = [(qa["q"], qa["a"]) for qa in game["qas"]]
        else:
            qas = [(qa["question"], qa["answer"]) for qa in game["qas"]]
        return build_game(
            ctx,
            source=self.source,
            split=f.split,
            record_id=_game_id(game),
            image_global_id=global_id,
            image_path=image_path,
            annotated_size=(pixel_size(image["width"]), pixel_size(image["height"])),
            objects=_coco_objects(game["objects"]),
            target_id=_object_id(game["object_id"]),
            dialog=normalize_pairs(
                qas, first_slot_empty=False, parity=ctx.grounding_parity, ctx=ctx
            ),
            status=game.get("status"),
            provenance=prov,
        )

    # ----------------------------------------------------------------- hub parquet

    def _read_hub(self, f: InputFile, ctx: ReadContext) -> Iterator[GroundingGame | Reject]:
        yield from self.records_of(
            f,
            ctx,
            self.parquet_rows(f, ctx, columns=HUB_COLUMNS, batch_size=256),
            record_id=_hub_game_id,
            make=lambda row, prov: self._game_from_hub(row, f, ctx, prov),
            peek=self._peek_hub,
        )

    def _hub_image(self, row: dict[str, Any]) -> tuple[str, Path]:
        global_id = global_image_id("coco", row["global_image_id"])
        return global_id, self._coco_path(row["image_path"], global_id)

    def _peek_hub(self, row: dict[str, Any]) -> ImagePeek:
        return ImagePeek.of(
            [
                lambda: lenient_global_id("coco", row["global_image_id"]),
                lambda: id_in_file_name("coco", row["image_path"]),
            ],
            lambda: self._coco_path(row["image_path"], None),
        )

    def _game_from_hub(
        self, row: dict[str, Any], f: InputFile, ctx: ReadContext, prov: Provenance
    ) -> GroundingGame:
        try:
            info = json.loads(row["raw_info"])
            objects_raw = json.loads(row["raw_objects"])
        except json.JSONDecodeError as exc:
            raise RecordError(
                "json_malformed", f"raw_info/raw_objects is not JSON: {exc}"
            ) from None
        if not isinstance(info, dict):
            raise RecordError("record_invalid", "raw_info must be a JSON object")
        self._check_status(info.get("status"))
        global_id, image_path = self._hub_image(row)
        target_id = _object_id(row["anns_id"])
        # What TiO trained on is the hub's own bbox column (pixel xyxy); the COCO box of
        # anns_id must agree with it, else one of the two is wrong and the record is out.
        hub_box = pixel_xyxy(row["bbox"])
        objects = []
        for obj in _coco_objects(objects_raw):
            if obj.id == target_id:
                if _max_diff(obj.box, hub_box) > 0.5:
                    raise RecordError(
                        "box_inconsistent",
                        f"bbox {list(hub_box)} disagrees with the COCO box of object "
                        f"{target_id} {list(obj.box)} (pixel xyxy)",
                    )
                obj = RawObject(obj.id, obj.category, hub_box)
            objects.append(obj)
        image = info.get("image", {})
        size = (
            (pixel_size(image["width"]), pixel_size(image["height"])) if "width" in image else None
        )
        pairs = [tuple(p) for p in row["dialog"]]
        return build_game(
            ctx,
            source=self.source,
            split=f.split,
            record_id=info.get("id", target_id),
            image_global_id=global_id,
            image_path=image_path,
            annotated_size=size,
            objects=objects,
            target_id=target_id,
            dialog=normalize_pairs(
                pairs, first_slot_empty=False, parity=ctx.grounding_parity, ctx=ctx
            ),
            status=info.get("status"),
            provenance=prov,
        )

    # ----------------------------------------------------------------- helpers

    def _check_status(self, status: str | None) -> None:
        keep = self.options["status"]
        if keep is not None and status not in keep:
            raise RecordError("status_filtered", f"status {status!r} is not in {keep}")

    def _coco_path(self, file_name: str, global_id: str | None) -> Path:
        """The image file of a COCO name (``COCO_train2014_%012d.jpg`` lives in
        ``train2014/``), confined to the image folder; the number in the name must be the
        game's image id (a renamed or mismatched file would put another photo in), unless
        ``global_id`` is None (a rejected record's image, for leakage control)."""
        m = _COCO_NAME_RE.match(Path(file_name).name) if isinstance(file_name, str) else None
        if m is None:
            return self.image_file(file_name)
        if global_id is not None and f"coco.{int(m.group(2))}" != global_id:
            raise RecordError(
                "image_id_inconsistent",
                f"image file {Path(file_name).name} is not the image {global_id}",
            )
        if "/" in file_name:  # the hub's image_path: already "train2014/COCO_..."
            return self.image_file(file_name)
        return self.image_file(f"{m.group(1)}/{file_name}")


def _game_id(game: Any) -> Any:
    if isinstance(game, dict):
        return game.get("id", game.get("dialogue_id"))
    return None


def _hub_game_id(row: dict[str, Any]) -> Any:
    """The game id of a hub row as its record gets it (``raw_info.id``, else ``anns_id``)."""
    try:
        info = json.loads(row.get("raw_info") or "{}")
    except (json.JSONDecodeError, TypeError):
        info = None
    if isinstance(info, dict) and info.get("id") is not None:
        return info["id"]
    return row.get("anns_id")


def _object_id(value: object) -> str:
    if isinstance(value, bool) or not isinstance(value, int | str):
        raise RecordError("record_invalid", "object id must be an integer or a string")
    return str(value)


def _coco_objects(objects: list[dict[str, Any]] | dict[str, dict[str, Any]]) -> list[RawObject]:
    """The objects of a game, given as a list (variant "image") or as a dict keyed by the
    object id (variant "picture"; accepted in the hub's ``raw_objects`` too)."""
    if isinstance(objects, dict):
        objects = [{**o, "id": o.get("id", k)} for k, o in objects.items()]
    return [_coco_object(o) for o in objects]


def _coco_object(o: dict[str, Any]) -> RawObject:
    return RawObject(
        id=_object_id(o["id"]), category=o.get("category"), box=coco_xywh_to_xyxy(o["bbox"])
    )


def _max_diff(a: Sequence[float], b: Sequence[float]) -> float:
    if len(b) != 4:
        return float("inf")
    return max(abs(x - y) for x, y in zip(a, b, strict=True))
