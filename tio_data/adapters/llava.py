"""LLaVA instruction data (``LLaVA-Instruct-150K``): conversations about COCO train2017
images, streamed item by item from the release's JSON lists. Images are COCO photos under
their global ``coco.{id}``, so leakage control sees them as the same photos as the other
COCO sources'.
"""

from __future__ import annotations

import re
import unicodedata
from collections import Counter
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from typing import Any

from tio_data.adapters import register
from tio_data.adapters.base import (
    COCO_FOLDERS,
    Adapter,
    ImagePeek,
    InputFile,
    OccurrenceIds,
    ReadContext,
    RecordError,
    SourceNotFoundError,
    document_item_id,
    document_parts,
    verified_image,
)
from tio_data.adapters.image_collections import COCO, coco_file_name
from tio_data.adapters.source_info import Reference, SourceInfo
from tio_data.config.recipe import SourceSpec
from tio_data.core.image_ids import global_image_id
from tio_data.core.paper import PaperRow
from tio_data.core.schema import Conversation, Provenance, Reject, Utterance
from tio_data.core.text import clean_text
from tio_data.errors import TioDataError
from tio_data.io.json_documents import JsonItem, iter_json_items
from tio_data.io.safe_io import NotRegularFileError, open_regular

LLAVA_FILES = ("llava_instruct_150k", "conversation_58k", "complex_reasoning_77k", "detail_23k")
TRAIN = "train"  # the only split of LLaVA and of cc_sbu_align
IMAGE_MARKER = "<image>"
# The marker with the line break after it, or before it, or bare (tried in that order at
# each position, so "a\n<image>\nb" loses one break and keeps the words apart), in any
# case: TiO lower-cases the prompt, so "<IMAGE>" is the marker too.
_MARKER_RE = re.compile(r"<image>\n|\n<image>|<image>", re.IGNORECASE)
_COCO_STEM_RE = re.compile(r"^(?:COCO_[a-z]+\d{4}_)?(\d+)$")
_SPEAKERS = {"human": "human", "gpt": "agent"}


def document_starts_with(path: Path, opener: bytes) -> bool | None:
    """Whether the JSON document at ``path`` starts (after whitespace) with ``opener``; None
    when it cannot be read here (the reader then rejects it with its reason)."""
    try:
        with open_regular(path) as fh:
            head = fh.read(4096).lstrip(b" \t\r\n\xef\xbb\xbf")
    except (NotRegularFileError, OSError):
        return None
    return head[:1] == opener if head else None


def without_image_marker(text: object, counters: Counter[str]) -> object:
    """``text`` without LLaVA's ``<image>`` markers (in any case) and the line break next
    to each, in one pass (a non-string is returned as is: :func:`clean_text` rejects it
    with its reason). What one pass leaves (``<imag<image>e>``) is refused later, on the
    cleaned text (:func:`_check_no_marker`)."""
    if not isinstance(text, str) or IMAGE_MARKER not in (lower := text.lower()):
        return text
    if lower.startswith(IMAGE_MARKER + "\n"):
        counters["llava/image_marker_before"] += 1
    elif lower.endswith("\n" + IMAGE_MARKER):
        counters["llava/image_marker_after"] += 1
    else:
        counters["llava/image_marker_elsewhere"] += 1
    return _MARKER_RE.sub("", text)


@register
class LlavaAdapter(Adapter):
    """LLaVA conversations about COCO photos, one source per file of the release.

    Layout read (see ``../shared/spec/sources.md``): one of ``llava_instruct_150k.json``,
    ``conversation_58k.json``, ``complex_reasoning_77k.json``, ``detail_23k.json`` in the source
    folder, chosen by the option ``file`` (the stem; required), so a recipe has one source per
    file. Each is one indented JSON list of ``{id, image, conversations: [{from, value}]}``,
    streamed item by item (:func:`tio_data.io.json_documents.iter_json_items`), never loaded whole.
    Every record is in split ``train`` (LLaVA has no evaluation split) and carries the stem as
    :attr:`~tio_data.core.schema.Conversation.subset`: the tasks of :mod:`tio_data.prompts.llava`
    render only the subset they are named after.

    * ``id`` is the 12-digit COCO id as a string: the global image id is ``coco.{int(id)}`` (COCO
      2014 and 2017 share ids), so a LLaVA image is the same photo as a GuessWhat?!, RefCOCO or
      VisDial image of that id and leakage control sees it.
    * ``image`` is the COCO 2017 file name (``000000033471.jpg``); its number must be the id
      (``image_id_inconsistent`` otherwise). The file is looked up under the image root (default
      ``coco``) in this order: ``train2017/{image}``, then the same photo under its COCO 2014
      names ``train2014/COCO_train2014_%012d.jpg`` and ``val2014/COCO_val2014_%012d.jpg``
      (train2017 is train2014 plus most of val2014, so a COCO 2014 download holds every LLaVA
      image). A name with a folder (``coco/train2017/...`` in related files) is read as given.
    * ``conversations`` alternate ``human`` / ``gpt`` starting with ``human`` and end with
      ``gpt``; ``gpt`` becomes the speaker ``agent``. The ``<image>`` marker is removed wherever
      it stands, with the line break next to it (before the text in some records, after it in
      others: detected per text, counted as ``llava/image_marker_{before,after,elsewhere}``).
      Texts then go through :func:`tio_data.core.text.clean_text`: the blank lines of long answers
      become spaces (``text_normalized/line_break``). TiO's older code kept them (it only
      removed ``"<image>\\n"``); here they cannot stay: an assistant turn is also context of a
      later turn (``#context:`` must stay one line) and ``tio-data validate`` refuses a target
      with a line break that is not a detection line. ``"\\n\\n"`` becomes two spaces, which
      TiO's double-space replacement makes one.
    * The same ``id`` occurs several times in ``llava_instruct_150k.json`` (it merges the three
      other files): record ids are made injective by :class:`OccurrenceIds` (``{id}``, then
      ``{id}-1``, ``{id}-2`` for further conversations about that image); an identical copy of
      an earlier item is ``duplicate_record``.

    Reject reasons of this adapter: ``conversation_empty``, ``conversation_speaker_unknown`` (a
    ``from`` other than human/gpt), ``conversation_not_alternating``, ``conversation_unanswered``
    (ends with a human turn), ``utterance_empty`` (nothing left of a value once the marker is
    removed), ``text_has_image_marker`` (a text that still spells the marker once its markers are
    removed, e.g. ``<imag<image>e>``), ``image_missing`` (no file in any of the places above),
    ``image_id_inconsistent``,
    ``duplicate_record``, ``record_invalid`` (not an object, a field missing or of the wrong
    type), and the shared ones (``image_id_malformed``, ``text_has_location_token``, image and
    path reasons, and ``file_unreadable`` / ``json_malformed`` for a document cut short).
    """

    name = "llava"
    kind = "conversation"
    info = SourceInfo(
        tasks=(
            "llava_instruct_150k",
            "llava_conversation_58k",
            "llava_complex_reasoning_77k",
            "llava_detail_23k",
        ),
        image_collections=("coco",),
        references={
            "llava": Reference(
                "LLaVA-Instruct-150K",
                "llava_instruct_150k.json, conversation_58k.json, complex_reasoning_77k.json, "
                "detail_23k.json",
                "H. Liu, C. Li, Q. Wu, Y. J. Lee. Visual Instruction Tuning. NeurIPS 2023.",
            )
        },
        # the four files are one row of the paper's table
        paper_rows={"llava": PaperRow("LLaVA", "VQA", 195_400, 257_200)},
        cites_images=(COCO,),
    )
    default_images = "coco"
    archive_names = COCO_FOLDERS

    @classmethod
    def option_defaults(cls) -> dict[str, Any]:
        # file: required, one of LLAVA_FILES; part_mib: a scan task per this many MiB
        return {"file": None, "part_mib": 64}

    def __init__(self, source: str, spec: SourceSpec, sources_root: Path) -> None:
        super().__init__(source, spec, sources_root)
        stem = self.options["file"]
        if stem not in LLAVA_FILES:
            raise TioDataError(
                f"source {source!r}: adapter llava needs the option file, one of "
                f"{', '.join(LLAVA_FILES)} (got {stem!r})"
            )
        self.subset: str = stem  # the file the recipe chose, e.g. conversation_58k

    def discover(self) -> list[InputFile]:
        self._require_root()
        path = self.root / f"{self.subset}.json"
        if not path.is_file():
            raise SourceNotFoundError(
                f"source {self.source!r}: {path} not found (option file: {self.subset})"
            )
        if document_starts_with(path, b"[") is False:
            raise SourceNotFoundError(
                f"source {self.source!r}: {path} is not a JSON list (LLaVA's layout)"
            )
        self._require_image_root()
        return document_parts(
            TRAIN, path, self.rel(path), "json-list", part_mib=self.options["part_mib"]
        )

    def read(self, f: InputFile, ctx: ReadContext) -> Iterator[Conversation | Reject]:
        ids = OccurrenceIds()
        subset = self.subset
        limit = ctx.limits.max_record_bytes
        for item in iter_json_items(f.path, "item", max_item_bytes=limit, name=f.rel):
            if not isinstance(item, JsonItem):
                if f.owns(item.row or 0):
                    yield self.reject_bad(f, item)
                continue
            value = item.value
            raw_id = value.get("id") if isinstance(value, dict) else None
            record_id: object = raw_id
            first_copy = None
            if isinstance(raw_id, str | int) and not isinstance(raw_id, bool):
                # every part assigns every id, so that ids do not depend on the parts
                record_id, first_copy = ids.assign(str(raw_id), value, item.index)
            if not f.owns(item.index):
                continue
            prov = Provenance(file=f.rel, row=item.index)
            make = partial(self._conversation, value, record_id, first_copy, subset, ctx, prov)
            yield self.guarded(f, prov, record_id, make, ctx, peek=partial(self._image_peek, value))

    def _conversation(
        self,
        item: Any,
        record_id: object,
        first_copy: int | None,
        subset: str,
        ctx: ReadContext,
        prov: Provenance,
    ) -> Conversation:
        rid = document_item_id(item, record_id, first_copy, what="an item")
        turns = _turns(item["conversations"], ctx)
        global_id = global_image_id("coco", item["id"])
        path = self._image_path(item["image"], global_id)
        return Conversation(
            source=self.source,
            split=TRAIN,
            record_id=rid,
            image=verified_image(ctx, global_id=global_id, path=path).ref,
            provenance=prov,
            subset=subset,
            turns=turns,
        )

    def _image_peek(self, item: Any) -> ImagePeek:
        return ImagePeek.of(
            lambda: global_image_id("coco", item["id"]),
            lambda: self._image_path(item["image"], None),
        )

    def _image_path(self, name: object, global_id: str | None) -> Path:
        """The image file of ``name`` (lookup order in :class:`LlavaAdapter`), confined to the
        image folder. ``global_id`` None: the lenient lookup of a rejected record's image."""
        if not isinstance(name, str):
            raise RecordError(
                "record_invalid", f"image must be a string, got {type(name).__name__}"
            )
        m = _COCO_STEM_RE.match(Path(name).stem)
        if m is None or (global_id is not None and f"coco.{int(m.group(1))}" != global_id):
            raise RecordError(
                "image_id_inconsistent", f"image file {name!r:.80} is not the image {global_id}"
            )
        if "/" in name:  # a path relative to the image root, read as given
            return self.image_file(name)
        number = int(m.group(1))
        candidates = [
            f"train2017/{name}",
            coco_file_name("train2014", number),
            coco_file_name("val2014", number),
        ]
        first = None
        for candidate in candidates:  # each confined, so a link out fails as it is met
            path = self.image_file(candidate)
            if path.exists():
                return path
            first = first or path
        if global_id is None:
            return first
        raise RecordError(
            "image_missing", f"image file not found as any of {', '.join(candidates)}"
        )


def _turns(conversations: Any, ctx: ReadContext) -> list[Utterance]:
    """The turns of a conversation, checked: alternating human/gpt from human to gpt."""
    if not isinstance(conversations, list):
        raise RecordError(
            "record_invalid",
            f"conversations must be a list, got {type(conversations).__name__}",
        )
    if not conversations:
        raise RecordError("conversation_empty", "the conversation has no turns")
    turns = []
    for i, turn in enumerate(conversations):
        speaker = turn["from"]
        if speaker not in _SPEAKERS:
            raise RecordError(
                "conversation_speaker_unknown",
                f"turn {i} is from {speaker!r:.40}; expected 'human' or 'gpt'",
            )
        expected = "human" if i % 2 == 0 else "gpt"
        if speaker != expected:
            raise RecordError(
                "conversation_not_alternating",
                f"turn {i} is from {speaker!r}, expected {expected!r} (turns alternate "
                "human/gpt, starting with human)",
            )
        value = without_image_marker(turn["value"], ctx.counters)
        text = clean_text(value, field=f"turn {i}", counters=ctx.counters)
        _check_no_marker(text, i)
        if not text.strip():
            raise RecordError("utterance_empty", f"turn {i} is empty")
        turns.append(Utterance(speaker=_SPEAKERS[speaker], text=text))  # type: ignore[arg-type]
    if turns[-1].speaker != "agent":
        raise RecordError(
            "conversation_unanswered", "the conversation ends with a human turn, unanswered"
        )
    return turns


def _check_no_marker(text: str, turn: int) -> None:
    """No marker may reach a prompt: a cleaned text that still spells ``<image>`` as TiO
    will see it (lower-cased; for non-ASCII text also in NFKC form, as the location-token
    check) once its markers were removed is refused, ``text_has_image_marker``. A second
    removal pass would not do: markers nested n deep need n passes (``<imag<image>e>``),
    and control characters that :func:`clean_text` removes can assemble one
    (``<ima\\x00ge>``); no real LLaVA text is either."""
    forms = [text.lower()]
    if not text.isascii():
        forms.append(unicodedata.normalize("NFKC", text).lower())
    if any(IMAGE_MARKER in form for form in forms):
        raise RecordError(
            "text_has_image_marker",
            f"turn {turn} still spells the image marker once its markers are removed",
        )
