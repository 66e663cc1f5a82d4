"""MiniGPT-4's ``cc_sbu_align``: about 3.4K SBU / Conceptual Captions images with long
captions, one caption record per entry of ``filter_cap.json`` (train split only).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from typing import Any

from tio_data.adapters import register
from tio_data.adapters.base import (
    Adapter,
    ImagePeek,
    InputFile,
    OccurrenceIds,
    ReadContext,
    RecordError,
    SourceNotFoundError,
    document_item_id,
    verified_image,
)
from tio_data.adapters.llava import TRAIN, document_starts_with
from tio_data.adapters.source_info import Reference, SourceInfo
from tio_data.core.image_ids import global_image_id
from tio_data.core.paper import PaperRow
from tio_data.core.schema import Caption, Provenance, Reject
from tio_data.core.text import clean_text
from tio_data.io.json_documents import JsonItem, iter_json_items

ANNOTATIONS = "filter_cap.json"
IMAGE_DIR = "image"
# an id is exactly its canonical form: digits, no sign, no leading zero, nothing after
# (fullmatch: "$" would accept "5\n"); 20 digits at most, as image_ids accepts
_ID_RE = re.compile(r"0|[1-9][0-9]{0,19}")


@register
class CcSbuAlignAdapter(Adapter):
    """``filter_cap.json`` (streamed) and ``image/{image_id}.jpg``, one record per entry.

    Layout read (see ``../shared/spec/sources.md``)::

        {path}/filter_cap.json     {"annotations": [{"image_id": "2", "caption": "..."}, ...]}
        {path}/image/{image_id}.jpg

    The annotations are streamed (:func:`tio_data.io.json_documents.iter_json_items`, prefix
    ``annotations.item``), never loaded whole. The image folder is the source folder unless the
    recipe's ``images`` says otherwise; images are ``image/{image_id}.jpg`` under it, the id as
    written in the file. Every record is in split ``train`` (the source has no evaluation split).

    * ``image_id`` is a string of digits (a real file: ``"2"``, ``"3"``, ...) in its canonical
      form: the global image id is ``cc_sbu_align.{int(image_id)}``; anything else (``"5\\n"``,
      ``"05"``, ``" 5"``, ``"+5"``) is ``image_id_malformed`` (checked before the id is used in a
      path: two spellings of one id would be two records on one image under two file names).
    * ``annotations`` must be an array: an object or a string there stops the build
      (:class:`~tio_data.errors.InputDriftError`, from the reader), as VisDial's drift does.
    * Each entry is one record, as TiO counted pairs. Copies of ``filter_cap.json`` exist in which
      an ``image_id`` appears several times: a further entry with another caption is a record of
      its own with the id ``{image_id}-{k}`` (:class:`~tio_data.adapters.llava.OccurrenceIds`), an
      entry identical to an earlier one is ``duplicate_record`` (it would add weight, not a
      sample).
    * The caption goes through :func:`tio_data.core.text.clean_text`; an empty one is
      ``caption_empty``.

    Reject reasons of this adapter: ``caption_empty``, ``duplicate_record``, ``record_invalid`` (an
    entry that is not an object, a field missing or not a string), and the shared ones
    (``image_id_malformed``, ``image_missing`` and the other image reasons,
    ``path_outside_sources``, ``text_has_location_token``, ``file_unreadable`` / ``json_malformed``
    for a broken document).
    """

    name = "cc_sbu_align"
    kind = "caption"
    info = SourceInfo(
        tasks=("cc_sbu_align_caption",),
        image_collections=("cc_sbu_align",),
        references={
            "cc_sbu_align": Reference(
                "MiniGPT-4 cc_sbu_align",
                "cc_sbu_align/filter_cap.json + image/{image_id}.jpg",
                "D. Zhu, J. Chen, X. Shen, X. Li, M. Elhoseiny. MiniGPT-4: Enhancing "
                "Vision-Language Understanding with Advanced Large Language Models. "
                "arXiv:2304.10592, 2023.",
            )
        },
        paper_rows={
            "cc_sbu_align": PaperRow(
                "SBU captions (MiniGPT-4 cc_sbu_align)", "caption", 3_400, 3_400
            )
        },
    )
    default_images = None  # the images are in the source folder: {path}/image/

    def discover(self) -> list[InputFile]:
        self._require_root()
        path = self.root / ANNOTATIONS
        if not path.is_file():
            raise SourceNotFoundError(
                f"source {self.source!r}: {path} not found (cc_sbu_align's {ANNOTATIONS})"
            )
        if document_starts_with(path, b"{") is False:
            raise SourceNotFoundError(
                f"source {self.source!r}: {path} is not a JSON object with 'annotations'"
            )
        if not (self.image_root / IMAGE_DIR).is_dir():
            raise SourceNotFoundError(
                f"source {self.source!r}: image folder not found: {self.image_root / IMAGE_DIR}"
            )
        return [InputFile(TRAIN, path, self.rel(path), "filter_cap")]

    def read(self, f: InputFile, ctx: ReadContext) -> Iterator[Caption | Reject]:
        ids = OccurrenceIds()
        items = iter_json_items(  # no array at annotations: the reader's InputDriftError
            f.path, "annotations.item", max_item_bytes=ctx.limits.max_record_bytes, name=f.rel
        )
        for item in items:
            if not isinstance(item, JsonItem):
                yield self.reject_bad(f, item)
                continue
            prov = Provenance(file=f.rel, row=item.index)
            value = item.value
            raw_id = value.get("image_id") if isinstance(value, dict) else None
            record_id: object = raw_id
            first_copy = None
            if isinstance(raw_id, str | int) and not isinstance(raw_id, bool):
                record_id, first_copy = ids.assign(str(raw_id), value, item.index)
            make = partial(self._caption, value, record_id, first_copy, ctx, prov)
            yield self.guarded(f, prov, record_id, make, ctx, peek=partial(self._image_peek, value))

    def _caption(
        self,
        entry: Any,
        record_id: object,
        first_copy: int | None,
        ctx: ReadContext,
        prov: Provenance,
    ) -> Caption:
        rid = document_item_id(entry, record_id, first_copy, what="an annotation")
        caption = clean_text(entry["caption"], field="caption", counters=ctx.counters)
        if not caption.strip():
            raise RecordError("caption_empty", "the caption is empty")
        global_id, path = self._image(entry["image_id"])
        return Caption(
            source=self.source,
            split=TRAIN,
            record_id=rid,
            image=verified_image(ctx, global_id=global_id, path=path).ref,
            provenance=prov,
            caption=caption,
        )

    def _image(self, image_id: object) -> tuple[str, Path]:
        """(global id, confined path) of an entry's image; the id is checked first, so only
        digits ever reach the path (a file's id is a string; an integer is read too)."""
        if isinstance(image_id, bool) or not isinstance(image_id, str | int):
            raise RecordError(
                "record_invalid", f"image_id must be a string, got {type(image_id).__name__}"
            )
        text = str(image_id)
        if _ID_RE.fullmatch(text) is None:
            raise RecordError("image_id_malformed", f"image_id {text!r:.40} is not an integer")
        return global_image_id("cc_sbu_align", text), self.image_file(f"{IMAGE_DIR}/{text}.jpg")

    def _image_peek(self, entry: Any) -> ImagePeek:
        return ImagePeek.of(
            lambda: self._image(entry["image_id"])[0], lambda: self._image(entry["image_id"])[1]
        )
