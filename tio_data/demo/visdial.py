"""VisDial v1.0 dialogs in the official layout: one JSON document per split, with the key
orders, shared question and answer lists and unanswered last test rounds of the real files.
"""

from __future__ import annotations

import dataclasses
import json
import random
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from tio_data.demo.bad_records import _reject
from tio_data.demo.scene import CATEGORIES, _Ids, _ImageSpec, _random_objects
from tio_data.demo.sharing import NO_SHARING, Taker, coco_2014
from tio_data.demo.writers import _Run, demo_writer

VISDIAL_DIALOGS: dict[str, int] = {"train": 30, "val": 8, "test": 8}
VISDIAL_TRAIN_ID_BASE = 200_000_000_000  # COCO ids of the train images (12 digits)
_ROUNDS = 10  # rounds of a train/val dialog, as in the real files
_OPTIONS = 100  # answer options per round
_VAL2014_SHARE = 0.3  # train images in COCO's val2014 folder
_DOCUMENT_SPLIT = {"train": "train", "val": "val2018", "test": "test2018"}
_OWN_FOLDER = {"val": "VisualDialog_val2018", "test": "VisualDialog_test2018"}
_SOURCE = "visdial"  # the recipe's name for the source, in expected rejects
TRUNCATED_DIR = "variants/visdial-truncated"
_VARIANT_REJECTS = "EXPECTED_REJECTS.jsonl"  # the name tio_data.demo.tree gives the tree's list
# Answers no round gives, so that every round can have _OPTIONS distinct options.
_FILLER_ANSWERS = tuple(f"i think there are {n}" for n in range(2, _OPTIONS + 2))

Round = tuple[str, str | None]  # (question, answer); None: a test dialog's last round


@dataclass(frozen=True)
class _Dialog:
    image: _ImageSpec
    caption: str
    rounds: tuple[Round, ...]


class _Texts:
    """One file's question or answer list: each string once, in order of first use."""

    def __init__(self) -> None:
        self.items: list[str] = []
        self._index: dict[str, int] = {}

    def index(self, text: str) -> int:
        if text not in self._index:
            self._index[text] = len(self.items)
            self.items.append(text)
        return self._index[text]


@dataclass
class _File:
    """One split's document being built: its lists and its dialogs as JSON objects."""

    split: str  # the file's name part: train / val / test
    questions: _Texts
    answers: _Texts
    dialogs: list[dict[str, Any]]
    bulk: np.random.Generator | None = None  # a profile tree's fast draws (see _options)

    @property
    def rel(self) -> str:
        return f"visdial/visdial_1.0_{self.split}.json"


# --------------------------------------------------------------------------- texts


def _article(name: str) -> str:
    return f"an {name}" if name[0] in "aeiou" else f"a {name}"


def _caption(image: _ImageSpec) -> str:
    names = list(dict.fromkeys(o.category.name for o in image.objects))
    listed = ", ".join(_article(n) for n in names[:-1])
    listed = f"{listed} and {_article(names[-1])}" if listed else _article(names[-1])
    return f"a picture with {listed}"


def _question(rng: random.Random, image: _ImageSpec) -> Round:
    """A question about the image and the answer its objects give."""
    names = [o.category.name for o in image.objects]
    kind = rng.randrange(7)
    if kind == 0:
        name = rng.choice(CATEGORIES).name
        return f"is there {_article(name)} in the picture", (
            "yes" if name in names else "no, i don’t see one"
        )
    if kind == 1:
        name = rng.choice(names)
        return f"how many {name} objects are there", str(names.count(name))
    if kind == 2:
        obj = rng.choice(image.objects)
        left = obj.box.centre[0] < image.width / 2
        return f"is the {obj.category.name} on the left", (
            "yes" if left else "no, it’s on the right"
        )
    if kind == 3:
        return "is the photo in color", "yes"
    if kind == 4:
        return "what time of day is ", "i can’t tell"  # the trailing space of real questions
    if kind == 5:
        return "is this indoors", rng.choice(("i think so", "not sure", "no"))
    biggest = max(image.objects, key=lambda o: o.box.area)
    return "what is the biggest thing in the picture", _article(biggest.category.name)


def _dialog(rng: random.Random, image: _ImageSpec, split: str) -> _Dialog:
    n = _ROUNDS if split != "test" else rng.randint(1, _ROUNDS)
    rounds = [_question(rng, image) for _ in range(n)]
    if split == "test":
        rounds[-1] = (rounds[-1][0], None)
    return _Dialog(image, _caption(image), tuple(rounds))


# --------------------------------------------------------------------------- JSON objects


def _options(
    rng: random.Random, n_answers: int, answer: int | None, bulk: np.random.Generator | None
) -> tuple[list[int], int]:
    """100 distinct answer indices and the position of ``answer`` among them (None: a test
    round's options, without a known answer; the position is then meaningless).

    ``bulk`` (a profile tree) draws them from numpy: ``random.sample`` would cost minutes at
    VisDial's 1.2M rounds."""
    if bulk is not None:
        order = [i for i in bulk.permutation(n_answers).tolist() if i != answer]
        if answer is None:
            return order[:_OPTIONS], 0
        gt = int(bulk.integers(_OPTIONS))
        others = order[: _OPTIONS - 1]
        return [*others[:gt], answer, *others[gt:]], gt
    if answer is None:
        return rng.sample(range(n_answers), _OPTIONS), 0
    others = rng.sample([i for i in range(n_answers) if i != answer], _OPTIONS - 1)
    gt = rng.randrange(_OPTIONS)
    return [*others[:gt], answer, *others[gt:]], gt


def _round_json(rng: random.Random, f: _File, q: int, a: int | None, last: bool) -> dict:
    """A round in the key order of the real files (``answer, gt_index, question,
    answer_options``); test rounds as the test file has them."""
    if f.split == "test":
        if last:
            options, _ = _options(rng, len(f.answers.items), None, f.bulk)
            return {"question": q, "answer_options": options}
        return {"answer": a, "question": q}
    options, gt = _options(rng, len(f.answers.items), a, f.bulk)
    return {"answer": a, "gt_index": gt, "question": q, "answer_options": options}


def _dialog_json(rng: random.Random, f: _File, image_id: int, d: _Dialog) -> dict[str, Any]:
    indices = [
        (f.questions.index(q), None if a is None else f.answers.index(a)) for q, a in d.rounds
    ]
    last = len(indices) - 1
    rounds = [_round_json(rng, f, q, a, i == last) for i, (q, a) in enumerate(indices)]
    return {"image_id": image_id, "dialog": rounds, "caption": d.caption}


def _new_file(split: str, dialogs: list[_Dialog]) -> _File:
    """The lists first (every text of the split, then the fillers), so options can be drawn."""
    f = _File(split, _Texts(), _Texts(), [])
    for d in dialogs:
        for q, a in d.rounds:
            f.questions.index(q)
            if a is not None:
                f.answers.index(a)
    for filler in _FILLER_ANSWERS:
        f.answers.index(filler)
    return f


def _pieces(f: _File) -> Iterator[tuple[str, bool]]:
    """The document's text in the split's key order, piece by piece (True: the piece is a
    dialog), so that a train document of 123K dialogs is written without being held whole."""
    parts = {
        "version": json.dumps("1.0"),
        "split": json.dumps(_DOCUMENT_SPLIT[f.split]),
        "questions": json.dumps(f.questions.items),
        "answers": json.dumps(f.answers.items),
    }
    data_order = {
        "train": ("questions", "answers", "dialogs"),
        "val": ("dialogs", "answers", "questions"),
        "test": ("answers", "dialogs", "questions"),
    }[f.split]
    top_order = {
        "train": ("version", "split", "data"),
        "val": ("version", "data", "split"),
        "test": ("split", "version", "data"),
    }[f.split]
    yield "{", False
    for i, top in enumerate(top_order):
        yield ", " * (i > 0) + f'"{top}": ', False
        if top != "data":
            yield parts[top], False
            continue
        yield "{", False
        for j, key in enumerate(data_order):
            yield ", " * (j > 0) + f'"{key}": ', False
            if key != "dialogs":
                yield parts[key], False
                continue
            yield "[", False
            for k, d in enumerate(f.dialogs):
                yield ", " * (k > 0), False
                yield json.dumps(d), True
            yield "]", False
        yield "}", False
    yield "}", False


def _document(f: _File) -> tuple[str, list[int]]:
    """The document's text, and where each dialog starts in it."""
    pieces: list[str] = []
    starts: list[int] = []
    size = 0  # a list of pieces joined once: += on one string is quadratic here
    for piece, dialog in _pieces(f):
        if dialog:
            starts.append(size)
        pieces.append(piece)
        size += len(piece)
    return "".join(pieces), starts


# --------------------------------------------------------------------------- images


@dataclass
class _VisDialState:
    run: _Run
    rng: random.Random
    coco_ids: _Ids
    own_ids: _Ids
    coco_images: int = 0
    shared: Taker = NO_SHARING  # earlier sources' COCO photos, with a profile's sharing

    def train_image(self) -> tuple[int, _ImageSpec]:
        reused = self.shared.take()
        if reused is not None:
            return int(reused.key), reused
        image_id = self.coco_ids.next()
        folder = "val2014" if self.rng.random() < _VAL2014_SHARE else "train2014"
        spec = self._spec(image_id, f"{folder}/COCO_{folder}_{image_id:012d}.jpg")
        spec = dataclasses.replace(spec, png=self.coco_images % 10 == 3)
        self.coco_images += 1
        self.run.write_image("coco", spec)
        return image_id, spec

    def own_image(self, split: str) -> tuple[int, _ImageSpec]:
        image_id = self.own_ids.next()
        folder = _OWN_FOLDER[split]
        spec = self._spec(image_id, f"images/{folder}/{folder}_{image_id:012d}.jpg")
        self.run.write_image("visdial", spec)
        return image_id, spec

    def _spec(self, image_id: int, rel_path: str) -> _ImageSpec:
        width, height = self.run.image_size(self.rng, "coco")
        objects = _random_objects(self.rng, width, height, None)
        return _ImageSpec(str(image_id), rel_path, width, height, objects)


def _split_file(state: _VisDialState, split: str, n: int) -> _File:
    made = []
    for _ in range(n):
        image_id, image = state.train_image() if split == "train" else state.own_image(split)
        made.append((image_id, _dialog(state.rng, image, split)))
    f = _new_file(split, [d for _, d in made])
    if state.run.bulk:
        f.bulk = np.random.default_rng(state.rng.getrandbits(64))
    f.dialogs = [_dialog_json(state.rng, f, image_id, d) for image_id, d in made]
    return f


# --------------------------------------------------------------------------- bad records


Planted = list[tuple[str, dict[str, Any]]]  # (expected reason, the dialog as written)


def _planted(state: _VisDialState, files: dict[str, _File]) -> dict[str, Planted]:
    """Per file, the bad dialogs to append, each made from a copy of a good one."""
    train, val, test = files["train"], files["val"], files["test"]

    def copy(d: dict[str, Any], **changes: Any) -> dict[str, Any]:
        return json.loads(json.dumps(d)) | changes

    out_of_range = copy(train.dialogs[0], image_id=state.coco_ids.next())
    out_of_range["dialog"][1]["question"] = len(train.questions.items) + 7
    missing = copy(train.dialogs[1], image_id=state.coco_ids.next())  # no file is written
    empty = copy(train.dialogs[2], image_id=state.coco_ids.next(), dialog=[])
    image_id, _ = state.own_image("val")
    inconsistent = copy(val.dialogs[0], image_id=image_id)
    first = inconsistent["dialog"][0]
    first["answer"] = next(o for o in first["answer_options"] if o != first["answer"])
    image_id, _ = state.own_image("test")
    unanswered = copy(test.dialogs[0], image_id=image_id)
    unanswered["dialog"].insert(0, {"question": 0})  # a first round without its answer
    return {
        "train": [
            ("record_invalid", out_of_range),
            ("image_missing", missing),
            ("dialog_empty", empty),
        ],
        "val": [("answer_inconsistent", inconsistent)],
        "test": [("record_invalid", unanswered)],
    }


def _write_truncated(run: _Run, train: _File) -> None:
    """The good train document cut in the middle of a dialog, and the rejects it gives."""
    text, starts = _document(train)
    cut = len(train.dialogs) // 2
    end = starts[cut] + len(json.dumps(train.dialogs[cut])) // 2
    rel = f"{TRUNCATED_DIR}/visdial_1.0_train.json"
    run.path(rel).write_text(text[:end], encoding="utf-8")
    rejects = [_reject(_SOURCE, rel, "file_unreadable", row=row) for row in range(cut + 1)]
    lines = "".join(json.dumps(r) + "\n" for r in rejects)
    run.path(f"{TRUNCATED_DIR}/{_VARIANT_REJECTS}").write_text(lines, encoding="utf-8")


@demo_writer("visdial", order=3, folders=("visdial",))
def write_visdial(
    run: _Run, scale: int, bad_records: bool, rejects: list[dict[str, Any]]
) -> dict[str, int]:
    """Every VisDial file; returns the good dialogs per ``visdial/{train,val,test}``.

    The good dialogs and their images come first, for every split, then the planted ones
    (their rejects appended to ``rejects``), so good records are the same either way.

    Written under the tree's root::

        visdial/visdial_1.0_{train,val,test}.json
        visdial/images/VisualDialog_{val,test}2018/VisualDialog_{val,test}2018_{id:012d}.jpg
        coco/{train2014,val2014}/COCO_{folder}_{id:012d}.jpg    the train dialogs' images
        variants/visdial-truncated/visdial_1.0_train.json      only with bad_records
        variants/visdial-truncated/EXPECTED_REJECTS.jsonl       its rejects (its own recipe source)

    What the files share with the real ones: the top-level ``split`` is ``train`` / ``val2018``
    / ``test2018``; ``questions`` and ``answers`` are lists of strings (lower case, no ``?``, no
    final period, some questions with a trailing space, some texts with ``’``, written as JSON
    ``\\u2019`` escapes as the real files are) that rounds index; train and val rounds have 100
    ``answer_options`` with ``answer_options[gt_index] == answer``; test dialogs have 1 to 10
    rounds, the last one with ``question`` and ``answer_options`` only. Key orders differ between
    the files as between published copies: train has ``questions, answers, dialogs``, val has
    ``dialogs`` first and ``split`` last (as the real val file), test starts with ``split``.
    The lists are per file (the real files all carry the same full lists), with unused answers
    so that every round has 100 distinct options.

    Images: every dialog is on its own image, drawn like every demo image (objects as filled
    rectangles, :mod:`tio_data.demo.scene`); questions and the caption talk about those
    objects. Train images are COCO 2014 ids from :data:`VISDIAL_TRAIN_ID_BASE` (2e11) up, far
    from the other demos' COCO ids: GuessWhat?! starts below 2,000 and grows by at most 4,000 per
    image, LLaVA starts at 1e11 and grows by at most 400 per image. They are in
    ``train2014/`` or, for about 30%, ``val2014/`` (VisDial 1.0 train covers both); about 10%
    hold PNG data under the ``.jpg`` name, as in COCO. Val and test images are VisDial's own
    (``visdial.{id}``), one id sequence for both.

    Bad records (``bad_records=True``), after every good dialog of their file: in train a
    question index out of range (``record_invalid``), a dialog whose image does not exist
    (``image_missing``) and one with no rounds (``dialog_empty``); in val a round whose
    ``answer_options[gt_index]`` is not its answer (``answer_inconsistent``, on an image of its
    own); in test a round before the last without an answer (``record_invalid``). And a separate
    variant, the good train document cut in the middle of a dialog: every dialog before the cut
    is ``file_unreadable`` (its lists cannot be shown complete) and so is the cut one.
    """
    rng = random.Random(f"{run.seed}:visdial")
    state = _VisDialState(
        run,
        rng,
        coco_ids=_Ids(rng, VISDIAL_TRAIN_ID_BASE + rng.randint(1, 999), 5000),
        own_ids=_Ids(rng, rng.randint(1, 999), 3000),
    )
    state.shared = run.taker(rng, "visdial", coco_2014)
    files = {
        s: _split_file(state, s, run.n(f"visdial/{s}", n * scale))
        for s, n in VISDIAL_DIALOGS.items()
    }
    counts = {f"visdial/{s}": len(f.dialogs) for s, f in files.items()}
    if bad_records:
        _write_truncated(run, files["train"])
        for split, planted in _planted(state, files).items():
            f = files[split]
            for reason, dialog in planted:
                rejects.append(_reject(_SOURCE, f.rel, reason, row=len(f.dialogs)))
                f.dialogs.append(dialog)
    for f in files.values():
        with run.path(f.rel).open("w", encoding="utf-8") as fh:
            for piece, _ in _pieces(f):
                fh.write(piece)
    return counts


__all__ = ["TRUNCATED_DIR", "VISDIAL_DIALOGS", "VISDIAL_TRAIN_ID_BASE", "write_visdial"]
