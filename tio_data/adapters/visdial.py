"""VisDial v1.0 adapter: ``visdial_1.0_{train,val,test}.json``, one dialog per image. Each
file is one big JSON document, streamed in passes (the shared question and answer lists,
then the dialogs) whatever its key order, never loaded whole. Train images are COCO
photos (``coco.{id}``); val and test images are VisDial's own.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Sequence
from contextlib import closing
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

from tio_data.adapters import register
from tio_data.adapters.base import (
    SPLIT_ALIASES,
    VISDIAL_FOLDERS,
    Adapter,
    ImagePeek,
    InputFile,
    ReadContext,
    RecordError,
    SourceNotFoundError,
    document_parts,
    verified_image,
)
from tio_data.adapters.image_collections import COCO, coco_file_name
from tio_data.adapters.source_info import Reference, SourceInfo
from tio_data.core.image_ids import global_image_id, lenient_global_id
from tio_data.core.paper import PaperRow
from tio_data.core.schema import DialogRound, Provenance, Reject, VisualDialog
from tio_data.core.text import clean_text, safe_detail
from tio_data.errors import InputDriftError, TioDataError
from tio_data.io.json_documents import BadJsonItem, JsonItem, SkippedJsonItem, iter_json_items
from tio_data.io.readers import BadItem
from tio_data.io.safe_io import LastFileMemo

_FILE_RE = re.compile(r"^visdial_1\.0_(train|val|test)\.json$")
# The top-level "split" of each file, as the real files spell it (val2018, test2018).
_DOCUMENT_SPLITS = {
    "train": "train",
    "val2018": "validation",
    "test2018": "test",
    "val": "validation",
    "test": "test",
}
# VisDial's own image folders (and file-name prefixes) of the evaluation splits.
_OWN_IMAGE_FOLDERS = {"validation": "VisualDialog_val2018", "test": "VisualDialog_test2018"}
_COCO_FOLDERS = ("train2014", "val2014")  # where a train image may be, in TiO's order


@dataclass(frozen=True)
class _Texts:
    """The question and answer lists of one file; ``problem`` says why they cannot be
    trusted (the document could not be read to its end), or None."""

    questions: list[Any]
    answers: list[Any]
    problem: str | None


def _read_texts(f: InputFile, limit: int) -> _Texts:
    prefixes = ("data.questions.item", "data.answers.item")
    lists: dict[str, list[Any]] = {prefix: [] for prefix in prefixes}
    problem = None
    for item in iter_json_items(f.path, prefixes, max_item_bytes=limit, name=f.rel):
        if isinstance(item, JsonItem):
            lists[item.prefix].append(item.value)
        elif isinstance(item, BadJsonItem) and item.prefix is not None:
            # one bad string: the dialogs that use it are rejected, not the file
            lists[item.prefix].append(_Unreadable(item.reason, item.detail))
        elif problem is None:
            problem = f"{item.reason}: {item.detail}"
    return _Texts(lists[prefixes[0]], lists[prefixes[1]], problem)


_TEXTS: LastFileMemo[_Texts] = LastFileMemo()  # per process: a file's scan parts share it


@dataclass(frozen=True)
class _Unreadable:
    """An item of a question or answer list that could not be read (its reject reason)."""

    reason: str
    detail: str


@register
class VisDialAdapter(Adapter):
    """VisDial v1.0 dialogs: ``visdial_1.0_{train,val,test}.json``, one dialog per image.

    Layout read (see ``../shared/spec/sources.md``, "VisDial v1.0"), under the source folder::

        visdial_1.0_train.json   {version, split: "train",    data: {questions, answers, dialogs}}
        visdial_1.0_val.json     {version, split: "val2018",  data: ...}
        visdial_1.0_test.json    {version, split: "test2018", data: ...}
        images/VisualDialog_val2018/VisualDialog_val2018_%012d.jpg     (option ``own_images``)
        images/VisualDialog_test2018/VisualDialog_test2018_%012d.jpg

    ``questions`` and ``answers`` are lists of strings shared by every dialog of the file; a
    dialog is ``{image_id, caption, dialog: [{question, answer, answer_options, gt_index}]}``
    whose ``question``/``answer`` are indices into them. Train images are COCO 2014, under the
    image folder (recipe ``images``, default ``coco``) as ``train2014/COCO_train2014_%012d.jpg``
    or ``val2014/COCO_val2014_%012d.jpg`` (VisDial 1.0 train uses both COCO folders: the train
    folder is looked at first, as TiO did); their global ids are ``coco.{id}``. Val and test
    images are VisDial's own, ``visdial.{id}``.

    Reading: each file is one JSON document, streamed (:func:`iter_json_items`), never loaded
    whole. The document's key order differs between published copies (the real val file has
    ``dialogs`` before ``questions``), so the file is read in passes: the top-level ``split``
    (stopping at it), then the question list, then the answer list, into memory (tens of
    thousands of short strings), then the dialogs one at a time. Each pass parses the
    document again (the train file is mostly the numbers of ``answer_options``): that is the
    price of not holding it.

    What is checked, and the reject reasons (besides the base ones: ``image_missing``,
    ``image_id_malformed``, ``text_invalid``, ``text_has_location_token``, ...):

    * ``file_unreadable``: the document cannot be parsed to its end (cut short, malformed),
      at the first dialog that cannot be read, and also every dialog read before that point:
      the question and answer lists cannot be shown complete (an item of them may be missing
      or unreadable, which would shift every index after it), so no dialog of a damaged file
      is used. A top-level ``split`` that disagrees with the file name (``val2018`` in
      ``visdial_1.0_test.json``) stops the build (:class:`InputDriftError`): a renamed file
      would put evaluation dialogs into train. A document without ``split`` is read by its
      file name (counted ``visdial/split_missing``).
    * ``record_invalid``: a question or answer index that is not an integer or is out of the
      list's range (this is a schema drift when it happens to many dialogs, which the scan's
      ``limits.max_invalid_share`` turns into a stopped build), a round that is not an object,
      a round without ``answer`` other than the last round of a test dialog, a ``gt_index``
      outside ``answer_options``.
    * ``answer_inconsistent``: ``answer_options[gt_index]`` is not ``answer`` (checked where
      both are present: train and val rounds); the record contradicts itself.
    * ``dialog_empty``: no rounds. ``utterance_empty``: a question or answer that is empty or
      only spaces. ``caption_empty``: the same for the caption.

    Texts are kept as the file has them (after :func:`tio_data.core.text.clean_text`): lower case,
    questions without ``?`` and answers without the final period (the task renderer appends
    them, as TiO does), trailing spaces and non-ASCII characters (``what’s``) included, because
    TiO's renderer uses the strings as they are (``question + '?'``). A test dialog's last
    round has a question and no answer: it is kept, with ``answer=None``.

    Files ignored: the companions of the real release in the same folder,
    ``*_dense_annotations*.json`` (relevance scores of the val answer options, no dialog text)
    and ``*_crowdsourced*.json`` (VisDialConv, re-collected dialogs for val images: another
    dataset; reading it too would count those images' dialogs twice). Only the three names
    above are inputs.
    """

    name = "visdial"
    kind = "visual_dialog"
    info = SourceInfo(
        tasks=("visdial_question", "visdial_answer", "visdial_caption"),
        image_collections=("coco", "visdial"),
        references={
            "visdial": Reference(
                "VisDial v1.0",
                "visdial_1.0_{train,val,test}.json, VisualDialog_{val,test}2018 images",
                "A. Das, S. Kottur, K. Gupta, A. Singh, D. Yadav, J. M. F. Moura, D. Parikh, "
                "D. Batra. Visual Dialog. CVPR 2017.",
            )
        },
        paper_rows={"visdial": PaperRow("VisDial", "dialog", 103_400, 103_400)},
        cites_images=(COCO,),
    )
    default_images = "coco"  # the train images; val/test images: option own_images
    archive_names = frozenset(_COCO_FOLDERS) | VISDIAL_FOLDERS

    @classmethod
    def option_defaults(cls) -> dict[str, Any]:
        # VisDial's own val2018/test2018 image folders live here, relative to the source
        # folder: {own_images}/VisualDialog_val2018/VisualDialog_val2018_%012d.jpg.
        # part_mib: a scan task per this many MiB of a document (each parses it whole)
        return {"own_images": "images", "part_mib": 64}

    def documented_bases(self) -> tuple[tuple[Path, frozenset[str]], ...]:
        coco = frozenset(_COCO_FOLDERS)
        return ((self.image_root, coco), (self.own_image_root, VISDIAL_FOLDERS))

    def folder_fallbacks(self, name: str) -> tuple[Path, ...]:
        """VisDial's own image zips unzipped at the source folder (where the JSON files
        are): ``visdial/VisualDialog_val2018/``."""
        return (self.root,) if name in VISDIAL_FOLDERS else (self.sources_root,)

    @property
    def own_image_root(self) -> Path:
        own = self.options["own_images"]
        if not isinstance(own, str) or not own:
            raise TioDataError(
                f"source {self.source!r}: option own_images must be a folder name relative "
                f"to the source folder, got {own!r}"
            )
        return self.root / own

    def discover(self) -> list[InputFile]:
        self._require_root()
        part_mib = self.options["part_mib"]
        files = [
            part
            for path in sorted(self.root.iterdir())
            if (m := _FILE_RE.match(path.name))
            for part in document_parts(
                SPLIT_ALIASES[m.group(1)], path, self.rel(path), "json", part_mib=part_mib
            )
        ]
        if not files:
            raise SourceNotFoundError(
                f"source {self.source!r}: no VisDial files in {self.root} (expected "
                "visdial_1.0_{train,val,test}.json)"
            )
        if any(f.split == "train" for f in files):
            self._require_image_root()
        own = [self.folder_base(n, self.own_image_root) / n for n in _OWN_IMAGE_FOLDERS.values()]
        found = self.own_image_root.is_dir() or any(p.is_dir() for p in own)
        if any(f.split != "train" for f in files) and not found:
            raise SourceNotFoundError(
                f"source {self.source!r}: folder of VisDial's own val/test images not found: "
                f"{self.own_image_root} (option own_images, relative to {self.root}; it "
                "holds VisualDialog_val2018/ and VisualDialog_test2018/; unzipped at "
                f"{self.root} they are read there as well)"
            )
        return files

    def read(self, f: InputFile, ctx: ReadContext) -> Iterator[VisualDialog | Reject]:
        self._check_document_split(f, ctx)
        texts = self._texts(f, ctx)
        read = 0
        items = iter_json_items(
            f.path,
            "data.dialogs.item",
            max_item_bytes=ctx.limits.max_record_bytes,
            name=f.rel,
            owns=f.owns,  # the other parts' dialogs are walked over, not parsed
        )
        for item in items:
            read += 1
            index = item.row if isinstance(item, BadItem) else item.index
            if isinstance(item, SkippedJsonItem) or not f.owns(index or 0):
                continue
            if isinstance(item, BadJsonItem):
                peek = partial(self._image_peek, item.value, f.split)
                yield self.reject_bad(f, item, ctx, peek=peek)
                continue
            prov = Provenance(file=f.rel, row=item.index)
            dialog = item.value
            yield self.guarded(
                f,
                prov,
                _raw_image_id(dialog),
                partial(self._dialog, dialog, texts, f, ctx, prov),
                ctx,
                peek=partial(self._image_peek, dialog, f.split),
            )
        if read == 0:  # no array at data.dialogs is the reader's InputDriftError
            raise InputDriftError(
                f"{f.rel}: the document's data.dialogs is empty: it is not a VisDial 1.0 "
                "dialog file"
            )

    # ----------------------------------------------------------------- file level

    def _check_document_split(self, f: InputFile, ctx: ReadContext) -> None:
        """The document's own ``split`` must be the file name's (only the first item is
        read, so a document that starts with it is not parsed further)."""
        items = iter_json_items(f.path, "split", max_item_bytes=ctx.limits.max_record_bytes)
        with closing(items):
            for item in items:
                if isinstance(item, BadItem):
                    return  # the dialog pass reports the damage, at its position
                value = item.value
                if not isinstance(value, str) or _DOCUMENT_SPLITS.get(value) != f.split:
                    raise InputDriftError(
                        f"{f.rel}: the document says split {safe_detail(repr(value), 60)} "
                        f"but its file name says {f.split}; a renamed file would mix splits"
                    )
                return
        ctx.counters["visdial/split_missing"] += 1

    @staticmethod
    def _texts(f: InputFile, ctx: ReadContext) -> _Texts:
        """Both string lists, whatever their place in the document, in one pass; once
        per process for all the parts of a file (:data:`_TEXTS`).

        The lists are held whole, so what bounds their memory is the file, not a per-item
        limit: their items are read with the file's size as the limit. (That also keeps
        :func:`iter_json_items` from measuring a list's first item together with every
        byte before it, e.g. all the dialogs of the real val file, and calling it too
        large.)"""
        try:
            limit = max(ctx.limits.max_record_bytes, f.path.stat().st_size)
        except OSError:  # the list pass reports the unreadable file
            limit = ctx.limits.max_record_bytes
        return _TEXTS.get(f.path, (f.rel, limit), lambda: _read_texts(f, limit))

    # ----------------------------------------------------------------- one dialog

    def _image(self, raw_id: object, split: str) -> tuple[str, Path]:
        """(global id, confined path) of a dialog's image."""
        if split == "train":
            global_id = global_image_id("coco", raw_id)
            number = int(global_id.partition(".")[2])
            paths = [
                self.image_file(coco_file_name(folder, number))
                for folder in _COCO_FOLDERS
            ]
            return global_id, next((p for p in paths if p.exists()), paths[0])
        global_id = global_image_id("visdial", raw_id)
        number = int(global_id.partition(".")[2])
        folder = _OWN_IMAGE_FOLDERS[split]
        rel = f"{folder}/{folder}_{number:012d}.jpg"
        return global_id, self.image_file(rel, under=self.own_image_root)

    def _image_peek(self, dialog: Any, split: str) -> ImagePeek:
        """A rejected dialog's image, its id read leniently (``254167.0`` is 254167)."""
        source = "coco" if split == "train" else "visdial"

        def raw() -> str:
            return lenient_global_id(source, dialog["image_id"]).partition(".")[2]

        return ImagePeek.of(
            lambda: self._image(raw(), split)[0], lambda: self._image(raw(), split)[1]
        )

    def _dialog(
        self, dialog: Any, texts: _Texts, f: InputFile, ctx: ReadContext, prov: Provenance
    ) -> VisualDialog:
        if texts.problem is not None:
            raise RecordError(
                "file_unreadable",
                "the document cannot be read to its end, so its question and answer lists "
                f"may be incomplete and no dialog of it is used ({texts.problem})",
            )
        if not isinstance(dialog, dict):
            raise RecordError(
                "record_invalid", f"a dialog must be a JSON object, got {type(dialog).__name__}"
            )
        global_id, image_path = self._image(dialog["image_id"], f.split)
        raw_rounds = dialog["dialog"]
        if not isinstance(raw_rounds, list):
            raise RecordError("record_invalid", "dialog must be a list of rounds")
        if not raw_rounds:
            raise RecordError("dialog_empty", "the dialog has no rounds")
        last = len(raw_rounds) - 1
        rounds = [
            _round(i, r, texts, may_lack_answer=f.split == "test" and i == last, ctx=ctx)
            for i, r in enumerate(raw_rounds)
        ]
        caption = clean_text(dialog["caption"], field="caption", counters=ctx.counters)
        if not caption.strip():
            raise RecordError("caption_empty", "the caption is empty")
        return build_visual_dialog(
            ctx,
            source=self.source,
            split=f.split,
            record_id=global_id.partition(".")[2],
            image_global_id=global_id,
            image_path=image_path,
            caption=caption,
            rounds=rounds,
            provenance=prov,
        )


def _raw_image_id(dialog: Any) -> Any:
    return dialog.get("image_id") if isinstance(dialog, dict) else None


def _index(value: object, what: str) -> int:
    """A list index as the file gives it: an integer (not a bool, not a float)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise RecordError(
            "record_invalid", f"{what} must be an integer index, got {type(value).__name__}"
        )
    return value


def _lookup(values: Sequence[Any], value: object, what: str, n: int) -> Any:
    """``values[value]`` for the ``what`` index of round ``n`` (1-based) as the file gives
    it; never a negative (Python) index."""
    i = _index(value, f"round {n}: {what} index")
    if not 0 <= i < len(values):
        raise RecordError(
            "record_invalid",
            f"round {n}: {what} index {i} is out of range: the file has {len(values)} {what}s",
        )
    if isinstance(values[i], _Unreadable):
        bad = values[i]
        raise RecordError(bad.reason, f"round {n}: {what} {i} of the file: {bad.detail}")
    return values[i]


def _utterance(value: object, field: str, ctx: ReadContext) -> str:
    text = clean_text(value, field=field, counters=ctx.counters)
    if not text.strip():
        raise RecordError("utterance_empty", f"{field} is empty")
    return text


def _round(
    i: int, r: Any, texts: _Texts, *, may_lack_answer: bool, ctx: ReadContext
) -> DialogRound:
    """Round ``i`` (0-based) resolved to its texts, with VisDial's own consistency check."""
    n = i + 1
    if not isinstance(r, dict):
        raise RecordError("record_invalid", f"round {n} must be a JSON object")
    question = _utterance(
        _lookup(texts.questions, r["question"], "question", n), f"question {n}", ctx
    )
    if "answer" not in r:
        if not may_lack_answer:
            raise RecordError(
                "record_invalid",
                f"round {n} has no answer (only the last round of a test dialog may lack one)",
            )
        ctx.counters["visdial/unanswered_last_round"] += 1
        return DialogRound(question=question, answer=None)
    answer_index = _index(r["answer"], f"round {n}: answer index")
    answer = _utterance(_lookup(texts.answers, answer_index, "answer", n), f"answer {n}", ctx)
    if "gt_index" in r and "answer_options" in r:
        options = r["answer_options"]
        gt = _index(r["gt_index"], f"round {n}: gt_index")
        if not isinstance(options, list) or not 0 <= gt < len(options):
            raise RecordError(
                "record_invalid", f"round {n}: gt_index {gt} is not a position in answer_options"
            )
        if options[gt] != answer_index:
            raise RecordError(
                "answer_inconsistent",
                f"round {n}: answer_options[gt_index={gt}] is {safe_detail(repr(options[gt]), 40)}"
                f" but answer is {answer_index}",
            )
    return DialogRound(question=question, answer=answer)


def build_visual_dialog(
    ctx: ReadContext,
    *,
    source: str,
    split: str,
    record_id: str,
    image_global_id: str,
    image_path: Path,
    caption: str,
    rounds: list[DialogRound],
    provenance: Provenance,
) -> VisualDialog:
    """The record, once its image exists and decodes: the image is probed last, after
    every cheaper check, as :func:`tio_data.adapters.base.build_game` does. No boxes, so
    the EXIF orientation only turns the size (and ``images.exif_orientation: reject``
    still applies)."""
    return VisualDialog(
        source=source,
        split=split,
        record_id=record_id,
        image=verified_image(ctx, global_id=image_global_id, path=image_path).ref,
        caption=caption,
        rounds=rounds,
        provenance=provenance,
    )
