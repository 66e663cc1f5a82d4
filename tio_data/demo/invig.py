"""InViG referred objects on OpenImages images, in the four formats of the demo tree.

Hub schema 1 (the primary), hub schemas 2 and 3 and the raw release jsonl hold the same records
in the same order; :class:`_InvigSplitWriters` writes one image and its records to all four.
"""

from __future__ import annotations

import json
import random
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import pyarrow as pa

from tio_data.demo.scene import (
    _POOL_EVERY,
    _REUSE_FRACTION,
    _group_plan,
    _Ids,
    _ImageSpec,
    _nearest_other,
    _Obj,
    _random_objects,
    _side,
)
from tio_data.demo.writers import _dumps, _hub_schema, _JsonLines, _ParquetRows, _Run, _Writers

INVIG_RECORDS: dict[str, int] = {"train": 100, "validation": 16, "test": 16}
IMAGE_DIR = "openimages"  # the source folder of InViG's images (shared with OpenImages')
_LOOKAHEAD = 64  # images whose rows wait for their files (photo images render meanwhile)
_RAW_SPLIT = {"train": "train", "validation": "valid", "test": "test"}

_DRINKS = frozenset({"bottle", "cup", "wine glass"})


@dataclass(frozen=True)
class _Ref:
    id: str
    image: _ImageSpec
    target_index: int
    dialog: tuple[tuple[str, str], ...]  # first pair ("", request)
    dialog_cn: tuple[tuple[str, str], ...]
    question_candidates: tuple[str, ...]
    answer_candidates: tuple[str, ...]

    @property
    def target(self) -> _Obj:
        return self.image.objects[self.target_index]


_CLOSING = ("ok, i will get it for you.", "thanks.")
# dialog_cn is not used by TiO: placeholder Chinese of the same shape as the English dialog.
_CLOSING_CN = ("好的，我这就拿给你。", "谢谢。")
_TURN_CN = ("是这个吗？", "是的。")


def _invig_request(rng: random.Random, target: _Obj) -> str:
    name = target.category.name
    if name in _DRINKS and rng.random() < 0.6:
        return rng.choice(
            (f"i'd like a drink, please pass me the {name}.", f"i am thirsty, bring me the {name}.")
        )
    return rng.choice(
        (
            f"please pass me the {name}.",
            f"i need the {name}.",
            f"hand me that {name}, please.",
            f"i want the {name} over there.",
        )
    )


def _invig_turn(rng: random.Random, image: _ImageSpec, target: _Obj) -> tuple[str, str]:
    """A robot question and the human answer consistent with ``target``."""
    name, side = target.category.name, _side(image, target)
    kind = rng.random()
    if kind < 0.3:
        return f"which {name} do you mean?", f"the one on the {side}."
    if kind < 0.6:
        asked = rng.choice(("left", "right"))
        if asked == side:
            return f"is it the one on the {asked}?", rng.choice(("yes.", "yes, that one."))
        return f"is it the one on the {asked}?", f"no, the one on the {side}."
    if kind < 0.85:
        near = _nearest_other(image, target)
        asked = near if rng.random() < 0.6 else rng.choice(image.objects)
        answer = "yes." if asked.category is near.category else "no."
        return f"do you mean the one near the {asked.category.name}?", answer
    bigger = target.box.area >= max(o.box.area for o in image.objects) / 2
    asked_big = rng.random() < 0.5
    answer = "yes." if asked_big == bigger else "no."
    return f"is it the {'bigger' if asked_big else 'smaller'} one?", answer


def _make_ref(rng: random.Random, ref_id: int, image: _ImageSpec, target_index: int) -> _Ref:
    """1-4 turns after the request; ~15% end on a robot statement (TiO's renderer drops it)."""
    target = image.objects[target_index]
    closing = rng.random() < 0.15
    n_questions = rng.randint(1, 3 if closing else 4)
    turns = [_invig_turn(rng, image, target) for _ in range(n_questions)]
    if closing:
        turns.append(_CLOSING)
    dialog = (("", _invig_request(rng, target)), *turns)
    dialog_cn = (
        ("", "请把那个递给我。"),
        *(_CLOSING_CN if t == _CLOSING else _TURN_CN for t in turns),
    )
    candidates = [_invig_turn(rng, image, target) for _ in range(3)]
    return _Ref(
        id=str(ref_id),
        image=image,
        target_index=target_index,
        dialog=dialog,
        dialog_cn=dialog_cn,
        question_candidates=tuple(q for q, _ in candidates),
        answer_candidates=tuple(a for _, a in candidates),
    )


def _invig_raw_anns(image: _ImageSpec) -> list[dict[str, Any]]:
    return [{"bbox": o.box.xyxy(), "category": o.category.openimages_name} for o in image.objects]


_IMAGE_STRUCT = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
_DIALOG = pa.list_(pa.list_(pa.string()))

INVIG_HUB1_SCHEMA = _hub_schema(
    [
        ("id", pa.string()),
        ("dialog", _DIALOG),
        ("dialog_cn", _DIALOG),
        ("bbox", pa.list_(pa.float64())),
        ("category", pa.string()),
        ("image_path", pa.string()),
        ("global_image_id", pa.string()),
        ("raw_target", pa.list_(pa.int64())),
        ("raw_anns", pa.string()),
    ]
)
INVIG_HUB2_SCHEMA = _hub_schema(
    [
        ("dialog", _DIALOG),
        ("dialog_cn", _DIALOG),
        ("bbox", pa.list_(pa.float64())),
        ("image", _IMAGE_STRUCT),
        ("image_id", pa.string()),
    ]
)
INVIG_HUB3_SCHEMA = _hub_schema(
    [
        (
            "ref_list",
            pa.list_(
                pa.struct(
                    [
                        ("bbox", pa.list_(pa.float64())),
                        ("category", pa.string()),
                        ("dialog", _DIALOG),
                        ("dialog_cn", _DIALOG),
                        ("id", pa.string()),
                    ]
                )
            ),
        ),
        (
            "image_info",
            pa.struct(
                [
                    ("file_name", pa.string()),
                    ("height", pa.int64()),
                    ("id", pa.string()),
                    ("width", pa.int64()),
                ]
            ),
        ),
        ("image", _IMAGE_STRUCT),
    ]
)


def _pairs(dialog: tuple[tuple[str, str], ...]) -> list[list[str]]:
    return [list(p) for p in dialog]


def _invig_hub1_row(ref: _Ref) -> dict[str, Any]:
    """Hub schema 1 (the primary, what TiO trained on): one row per referred object."""
    return {
        "id": ref.id,
        "dialog": _pairs(ref.dialog),
        "dialog_cn": _pairs(ref.dialog_cn),
        "bbox": ref.target.box.xyxy(),
        "category": ref.target.category.openimages_name,
        "image_path": ref.image.rel_path,
        "global_image_id": f"openimages.{ref.image.key}",
        "raw_target": [ref.target_index],
        "raw_anns": json.dumps(_invig_raw_anns(ref.image)),
    }


def _invig_hub2_row(ref: _Ref, image_bytes: bytes) -> dict[str, Any]:
    """Hub schema 2: the image file embedded as an HF Image struct."""
    return {
        "dialog": _pairs(ref.dialog),
        "dialog_cn": _pairs(ref.dialog_cn),
        "bbox": ref.target.box.xyxy(),
        "image": {"bytes": image_bytes, "path": ref.image.file_name},
        "image_id": ref.image.key,
    }


def _invig_hub3_row(image: _ImageSpec, refs: list[_Ref], image_bytes: bytes) -> dict[str, Any]:
    """Hub schema 3 (current): one row per image, boxes normalized by the image size."""

    def normalized(ref: _Ref) -> list[float]:
        x0, y0, x1, y1 = ref.target.box.xyxy()
        return [x0 / image.width, y0 / image.height, x1 / image.width, y1 / image.height]

    return {
        "ref_list": [
            {
                "bbox": normalized(r),
                "category": r.target.category.openimages_name,
                "dialog": _pairs(r.dialog),
                "dialog_cn": _pairs(r.dialog_cn),
                "id": r.id,
            }
            for r in refs
        ],
        "image_info": {
            "file_name": image.file_name,
            "height": image.height,
            "id": image.key,
            "width": image.width,
        },
        "image": {"bytes": image_bytes, "path": image.file_name},
    }


def _invig_raw_record(ref: _Ref, with_candidates: bool) -> dict[str, Any]:
    """The raw release line: request, questions and answers split apart, boxes pixel xyxy."""
    turns = ref.dialog[1:]
    ann: dict[str, Any] = {
        "bboxes": [o.box.xyxy() for o in ref.image.objects],
        "ref_exp": ref.dialog[0][1],
        "questions": [q for q, _ in turns],
        "answers": [a for _, a in turns],
        "ref_bboxes": [ref.target.box.xyxy()],
    }
    if with_candidates:
        ann["question_candidates"] = list(ref.question_candidates)
        ann["answer_candidates"] = list(ref.answer_candidates)
    return {
        "filename": ref.image.file_name,
        "width": ref.image.width,
        "height": ref.image.height,
        "id": ref.id,
        "label": ref.target.category.openimages_name,
        "ann": ann,
    }


class _InvigSplitWriters(_Writers):
    """The primary parquet and its three variants for one split, fed image by image.

    Hub schemas 2 and 3 embed each image's file, so an image's rows wait in a short queue
    (:data:`_LOOKAHEAD` images) until its file is written: photo images render in worker
    processes meanwhile. Rows come out in the order they were fed; :meth:`drain` empties the
    queue (before counting rows or appending planted ones).
    """

    def __init__(self, run: _Run, split: str) -> None:
        super().__init__()
        self._run = run
        shard = f"{split}-00000-of-00001.parquet"
        self.primary_rel = f"invig/data/{shard}"
        self.primary = self.add(_ParquetRows(run.path(self.primary_rel), INVIG_HUB1_SCHEMA))
        self._candidates = split != "train"
        self._queue: deque[tuple[_ImageSpec, list[_Ref]]] = deque()
        self.variants = run.variants
        if not self.variants:
            return
        hub2, hub3 = (run.path(f"variants/invig-hub-v{v}/data/{shard}") for v in (2, 3))
        self.hub2 = self.add(_ParquetRows(hub2, INVIG_HUB2_SCHEMA))
        self.hub3 = self.add(_ParquetRows(hub3, INVIG_HUB3_SCHEMA))
        raw_split = _RAW_SPLIT[split]
        self.raw = self.add(_JsonLines(run.path(f"variants/invig-raw/{raw_split}.jsonl")))

    def write(self, image: _ImageSpec, refs: list[_Ref]) -> None:
        self._queue.append((image, refs))
        if len(self._queue) > _LOOKAHEAD:
            self._emit(*self._queue.popleft())

    def drain(self) -> None:
        while self._queue:
            self._emit(*self._queue.popleft())

    def _emit(self, image: _ImageSpec, refs: list[_Ref]) -> None:
        if not self.variants:
            for ref in refs:
                self.primary.write(_invig_hub1_row(ref))
            return
        image_bytes = self._run.image_bytes(IMAGE_DIR, image)
        for ref in refs:
            self.primary.write(_invig_hub1_row(ref))
            self.hub2.write(_invig_hub2_row(ref, image_bytes))
            self.raw.write(_dumps(_invig_raw_record(ref, self._candidates)))
        self.hub3.write(_invig_hub3_row(image, refs, image_bytes))

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            if exc_type is None:
                self.drain()
        finally:
            super().__exit__(exc_type, exc, tb)


class _InvigState:
    def __init__(self, run: _Run, rng: random.Random) -> None:
        self.run, self.rng = run, rng
        self.ref_ids = _Ids(rng, rng.randint(1, 1000), 7)
        self.hex_used: set[str] = set()
        self.images_made = 0

    def new_hex(self) -> str:
        while True:
            key = f"{self.rng.getrandbits(64):016x}"
            if key not in self.hex_used:
                self.hex_used.add(key)
                return key

    def new_image(self, split: str) -> _ImageSpec:
        """Draw and write a new OpenImages image (always JPEG)."""
        width, height = self.run.image_size(self.rng, "openimages")
        spec = _ImageSpec(
            key=(key := self.new_hex()),
            rel_path=f"{split}/{key}.jpg",
            width=width,
            height=height,
            objects=_random_objects(self.rng, width, height, None),
        )
        self.images_made += 1
        self.run.write_image(IMAGE_DIR, spec)
        return spec


def _invig_split(
    state: _InvigState, split: str, n_refs: int, pool: list[_ImageSpec]
) -> Iterator[tuple[_ImageSpec, list[_Ref]]]:
    """(image, its referred objects) of one split; train fills ``pool``."""
    rng = state.rng
    n_reuse = 0 if split == "train" else round(n_refs * _REUSE_FRACTION)
    for reuse, size in _group_plan(rng, n_refs, n_reuse, max_group=2):
        if reuse and pool:
            image = pool.pop()
        else:
            image = state.new_image(split)
            if split == "train" and state.images_made % _POOL_EVERY == 1:
                pool.append(image)
        order = rng.sample(range(len(image.objects)), len(image.objects))
        refs = [_make_ref(rng, state.ref_ids.next(), image, order[i]) for i in range(size)]
        yield image, refs
