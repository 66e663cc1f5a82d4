"""The data schema: what adapters produce (records, a union by ``kind``) and what the shards
contain (:class:`Sample`, :class:`ImageGroup`, :class:`Reject`). Boxes are pixel xyxy
floats everywhere here. The JSON Schemas in ``schemas/`` are generated from these models
(``tio-data schema export``); a test fails when they are stale.
"""

from __future__ import annotations

import hashlib
import re
from typing import Annotated, Literal

from pydantic import Field, TypeAdapter

from tio_data.core.models import FrozenModel
from tio_data.core.text import safe_detail

SCHEMA_VERSION = "1.0.0"

Speaker = Literal["human", "agent"]
PixelXYXY = tuple[float, float, float, float]

_KEY_UNSAFE = re.compile(r"[^A-Za-z0-9_-]+")
_KEY_SAFE = re.compile(r"[A-Za-z0-9_](?:[A-Za-z0-9_-]*[A-Za-z0-9_])?")  # kept as it is
_KEY_HASHED = re.compile(r"-h[0-9a-f]{16}$")  # the marker of a hashed form


def safe_key_part(value: object) -> str:
    """``str(value)`` as a part of a WebDataset key (``[A-Za-z0-9_-]+``; a dot would start
    the extension), injective so that two record ids never share a key.

    * A raw id that is already safe (``[A-Za-z0-9_-]+``, not starting or ending with
      ``-``) is returned unchanged, so the keys of normal ids (``255``, ``a-b``) never move.
    * Any other id gets today's safe form (each run of other characters -> ``-``, ``-``
      stripped at the ends, ``x`` if nothing is left) plus ``-h`` and 16 hex digits of the
      blake2b-64 of its UTF-8 bytes (``surrogatepass``: a lone surrogate is hashed, not a
      crash, and distinct strings still give distinct bytes): ``a.b`` -> ``a-b-h…``,
      ``日本`` -> ``x-h…``.
    * A safe raw id that itself ends in ``-h`` + 16 lowercase hex digits is treated as
      unsafe (and so hashed), which is what makes the map injective: an unchanged result
      never ends in that marker and a hashed one always does, so a hashed form of one id
      can never equal the raw form of another (``a-b-h<digest of "a.b">`` given raw is
      hashed again). Two hashed forms are equal only if their 64-bit digests collide:
      about ``n**2 / 2**65`` for ``n`` unsafe ids sharing a safe form (3e-8 for a million,
      e.g. all-CJK ids, which all have the safe form ``x``); accepted. (32 bits would not
      do: 100k such ids would collide with probability 0.7.)
    """
    raw = str(value)
    if _KEY_SAFE.fullmatch(raw) and not _KEY_HASHED.search(raw):
        return raw
    safe = _KEY_UNSAFE.sub("-", raw).strip("-") or "x"
    digest = hashlib.blake2b(raw.encode("utf-8", "surrogatepass"), digest_size=8).hexdigest()
    return f"{safe}-h{digest}"


class Provenance(FrozenModel):
    """Where a record came from. ``file`` is relative to the sources root."""

    file: str
    line: int | None = Field(default=None, description="1-based line number (JSON lines)")
    row: int | None = Field(default=None, description="0-based row number (parquet)")
    item: int | None = Field(
        default=None, description="0-based index inside the row (one row holding several records)"
    )

    def where(self) -> str:
        parts = [self.file]
        if self.line is not None:
            parts.append(f"line {self.line}")
        if self.row is not None:
            parts.append(f"row {self.row}")
        if self.item is not None:
            parts.append(f"item {self.item}")
        return ", ".join(parts)


class ImageRef(FrozenModel):
    """An image a record points at, as the scan verified it (decoded in full once).

    Exactly one of ``path`` and ``embedded_sha256`` is set. ``width`` and ``height`` are
    those of the image the shards store, i.e. after the EXIF ``orientation`` is applied;
    the record's boxes are in that frame too.
    """

    global_id: str = Field(description="'{image_source}.{id}', e.g. 'coco.527572'")
    width: int = Field(gt=0, description="pixels, after EXIF orientation")
    height: int = Field(gt=0, description="pixels, after EXIF orientation")
    path: str | None = Field(default=None, description="image file, relative to the sources root")
    embedded_sha256: str | None = Field(
        default=None,
        description="sha256 of image bytes embedded in the source file, extracted to the work dir",
    )
    sha256: str = Field(description="sha256 of the source image's bytes (content identity)")
    format: str = Field(description="format read from the bytes: JPEG, PNG, ...")
    mode: str = Field(description="Pillow mode of the source image, e.g. RGB, L, CMYK, I;16")
    orientation: int = Field(
        default=1, ge=1, le=8, description="EXIF orientation of the source (1: none)"
    )


class ObjectAnn(FrozenModel):
    id: str
    category: str | None = None
    box: PixelXYXY = Field(description="pixel xyxy")


class Utterance(FrozenModel):
    """One line of a dialog. ``human`` knows the target; ``agent`` is the robot/questioner."""

    speaker: Speaker
    text: str


def _utterance(speaker: Speaker, text: str) -> Utterance:
    """An :class:`Utterance` of a validated record's own text: built without validating
    again (the record's fields already are a speaker's text), a few microseconds less per
    line on the write stage's hot path."""
    return Utterance.model_construct(speaker=speaker, text=text)


class _Record(FrozenModel):
    """What every record kind has: where it is from, which image, and its id.

    Boxes in a record are pixel xyxy in the frame of the stored image (``image.width`` x
    ``image.height``, EXIF orientation applied)."""

    source: str
    split: str
    record_id: str = Field(description="the source's own id of the record")
    image: ImageRef
    provenance: Provenance

    @property
    def uid(self) -> str:
        """Unique within a build and safe as part of a WebDataset key."""
        parts = (self.source, self.split, self.record_id)
        return "_".join(safe_key_part(p) for p in parts)

    def utterances(self) -> list[Utterance]:
        """The record's text as a dialog, for the sample's ``dialog`` field (the same
        shape for every kind, so loaders see one type)."""
        return []


class GroundingGame(_Record):
    """An interactive-grounding game: an image, candidate objects, a target, a dialog
    (GuessWhat?!, InViG)."""

    kind: Literal["grounding_game"] = "grounding_game"
    objects: list[ObjectAnn] = Field(min_length=1)
    target_id: str
    dialog: list[Utterance] = Field(min_length=1)
    status: str | None = None

    @property
    def target(self) -> ObjectAnn:
        for obj in self.objects:
            if obj.id == self.target_id:
                return obj
        raise LookupError(f"target {self.target_id!r} is not among the objects")

    def utterances(self) -> list[Utterance]:
        return list(self.dialog)


class ReferringExpression(_Record):
    """One referred object and the expressions that name it (RefCOCO, RefCOCO+, RefCOCOg)."""

    kind: Literal["referring_expression"] = "referring_expression"
    box: PixelXYXY = Field(description="pixel xyxy of the referred object")
    category: str | None = None
    expressions: list[str] = Field(min_length=1)

    def utterances(self) -> list[Utterance]:
        return [_utterance("human", e) for e in self.expressions]


class DialogRound(FrozenModel):
    question: str
    answer: str | None = Field(description="null on the last round of a VisDial test dialog")


class VisualDialog(_Record):
    """A caption and question/answer rounds about the image (VisDial)."""

    kind: Literal["visual_dialog"] = "visual_dialog"
    caption: str
    rounds: list[DialogRound] = Field(min_length=1)

    def utterances(self) -> list[Utterance]:
        out = []
        for r in self.rounds:
            out.append(_utterance("agent", r.question))
            if r.answer is not None:
                out.append(_utterance("human", r.answer))
        return out


class Caption(_Record):
    """An image and one caption (cc_sbu_align)."""

    kind: Literal["caption"] = "caption"
    caption: str

    def utterances(self) -> list[Utterance]:
        return [_utterance("agent", self.caption)]


class Conversation(_Record):
    """Alternating turns about the image (LLaVA: ``human`` asks, ``agent`` is gpt).
    ``subset`` is the file it came from (``conversation_58k``, ...)."""

    kind: Literal["conversation"] = "conversation"
    subset: str
    turns: list[Utterance] = Field(min_length=2)

    def utterances(self) -> list[Utterance]:
        return list(self.turns)


class Detection(_Record):
    """Every annotated box of an image with its category (OpenImages)."""

    kind: Literal["detection"] = "detection"
    objects: list[ObjectAnn] = Field(min_length=1, description="category set on every object")


Record = Annotated[
    GroundingGame | ReferringExpression | VisualDialog | Caption | Conversation | Detection,
    Field(discriminator="kind"),
]
RecordKind = Literal[
    "grounding_game",
    "referring_expression",
    "visual_dialog",
    "caption",
    "conversation",
    "detection",
]
RECORDS: TypeAdapter[Record] = TypeAdapter(Record)
RECORD_TYPES = (GroundingGame, ReferringExpression, VisualDialog, Caption, Conversation, Detection)


def record_from_json(text: str | bytes) -> Record:
    """A record of any kind from its JSON (the scan table's ``record`` column)."""
    return RECORDS.validate_json(text)


class SampleImage(FrozenModel):
    global_id: str
    width: int = Field(gt=0, description="pixels of the stored JPEG")
    height: int = Field(gt=0, description="pixels of the stored JPEG")
    sha256: str = Field(description="sha256 of the JPEG bytes stored in the shard")
    source_sha256: str = Field(description="sha256 of the source image's bytes")
    source_format: str = Field(description="format of the source image, read from its bytes")
    converted: bool = Field(
        description="true when the source was re-encoded (not JPEG, not 8-bit RGB/L, or "
        "EXIF-rotated)"
    )
    orientation: int = Field(
        ge=1, le=8, description="EXIF orientation of the source, applied to the stored pixels"
    )


class SampleTarget(FrozenModel):
    box: PixelXYXY = Field(description="pixel xyxy")
    tokens: str = Field(description="'<bin_a> <bin_b> <bin_c> <bin_d>'")


class SampleTokens(FrozenModel):
    """The sample's texts in TiO's tokens (README "Token lengths")."""

    src: int = Field(description="tokens of src_text with TiO's tokenizer, <s> and </s> included")
    tgt: int = Field(description="tokens of tgt_text")
    src_cut: int = Field(
        description="tokens truncation removed from the rendered source (over_limit: "
        "truncate), else 0"
    )
    tgt_cut: int


class Sample(FrozenModel):
    """One training sample; every field is present in every sample (null when absent)."""

    schema_version: str
    key: str = Field(pattern=r"^[A-Za-z0-9_-]+$")
    source: str
    split: str
    task: str
    style: str
    style_index: int
    turn: int
    repeat: int = Field(ge=0, description="0, or which repetition of the record (p > 1)")
    epoch: int = Field(ge=0, description="which of the split's epochs this draw belongs to")
    weight: float = Field(
        ge=0,
        le=1,
        description="draw: expand: the sample's probability under TiO's draw (style weight x "
        "uniform choice), summing to 1 over a record's samples of a task; draw: random: 1",
    )
    src_text: str
    tgt_text: str
    image: SampleImage
    target: SampleTarget | None
    tokens: SampleTokens | None = Field(description="null when the build counts no tokens")
    dialog: list[Utterance]
    provenance: Provenance
    record_id: str
    recipe: str


class ImageGroup(FrozenModel):
    """One item of a ``storage: grouped`` shard: an image stored once (``{key}.jpg``) and,
    in ``{key}.json``, every sample of the shard that shows it, each exactly the JSON a
    ``per_sample`` shard would hold for it (its ``image`` is this group's ``image``, but
    for ``global_id``: the same bytes may be another dataset's photo, and each sample
    keeps its record's id).
    :mod:`tio_data.outputs.shard_reader` expands a group back into per-sample items."""

    schema_version: str
    key: str = Field(pattern=r"^[A-Za-z0-9_-]+$")
    image: SampleImage
    samples: list[Sample] = Field(min_length=1)


class ExportedSample(Sample):
    """A sample of a ``tio-data export`` (:mod:`tio_data.tools.box_language`): the build's
    sample with every box of ``src_text`` and ``tgt_text``, and ``target.tokens``, written
    in the box language ``box_format`` instead of TiO's location tokens; ``target.box`` is
    unchanged (pixel xyxy of the stored image), everything else is the build's."""

    box_format: str = Field(
        description="the box language of the texts and target.tokens "
        "(tio_data.core.boxes.BOX_FORMATS; the export's manifest describes its rule)"
    )


class ExportedImageGroup(ImageGroup):
    """An image group of an export of a ``storage: grouped`` build: its samples are
    :class:`ExportedSample`."""

    samples: list[ExportedSample] = Field(min_length=1)  # type: ignore[assignment]


class Reject(FrozenModel):
    """A record (or, at write time, a sample) that did not make it, and why.

    ``split`` and ``image_id`` are filled whenever the record could be read that far: the
    image of a rejected evaluation record is still an evaluation image.
    """

    source: str
    file: str
    line: int | None = None
    row: int | None = None
    item: int | None = None
    reason: str
    detail: str
    record_id: str | None = None
    split: str | None = None
    image_id: str | None = Field(default=None, description="global id, when known")
    image_sha256: str | None = Field(
        default=None, description="sha256 of the image bytes (evaluation splits), when readable"
    )
    stage: Literal["read", "write"] = "read"

    @classmethod
    def at(
        cls,
        source: str,
        where: Provenance,
        reason: str,
        detail: str,
        *,
        record_id: object = None,
        split: str | None = None,
        image_id: str | None = None,
        image_sha256: str | None = None,
        stage: Literal["read", "write"] = "read",
    ) -> Reject:
        """The one way to make a reject: at a record's position, with every text made safe
        for JSON (a detail may quote a record's id or field, lone surrogates included)."""
        return cls(
            source=source,
            file=safe_detail(where.file),
            line=where.line,
            row=where.row,
            item=where.item,
            reason=reason,
            detail=safe_detail(detail),
            record_id=None if record_id is None else safe_detail(str(record_id)),
            split=split,
            image_id=image_id,
            image_sha256=image_sha256,
            stage=stage,
        )

    @classmethod
    def of_record(cls, record: Record, reason: str, detail: str) -> Reject:
        """The reject of a whole record that was read (a duplicate, a retracted gzip member,
        a refused image, a dialog no task can render): at its position, with its ids and
        its image's id and bytes' sha256 (a rejected evaluation record's image stays an
        evaluation image)."""
        return cls.at(
            record.source,
            record.provenance,
            reason,
            detail,
            record_id=record.record_id,
            split=record.split,
            image_id=record.image.global_id,
            image_sha256=record.image.sha256,
        )
