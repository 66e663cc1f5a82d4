"""LLaVA instruction data on COCO 2017 images, in the layout of ``LLaVA-Instruct-150K``: the
three files, their merge with repeated image ids, and the images under their COCO 2017
or COCO 2014 names.
"""

from __future__ import annotations

import json
import random
import textwrap
from pathlib import Path
from typing import Any

from tio_data.demo.scene import _Ids, _ImageSpec, _Obj, _random_objects, _side
from tio_data.demo.sharing import Taker, coco_2014
from tio_data.demo.writers import _Run, demo_writer

LLAVA_RECORDS: dict[str, int] = {
    "conversation_58k": 12,
    "complex_reasoning_77k": 8,
    "detail_23k": 6,
}
"""Good records per file and per unit of scale (``llava_instruct_150k`` holds all of them)."""

_ID_START = 100_000_000_000
_FALLBACK_EVERY = 5  # every 5th image exists only as its COCO 2014 file
_TRUNCATED_ROW = 3  # the item the truncated variant cuts (0-based)
LLAVA_DIR = "llava"
TRUNCATED_DIR = "variants/llava-truncated"


class _JsonList:
    """A JSON list written item by item, as ``json.dumps(items, indent=...)`` would write it
    whole (optionally as the value of one key of an object: ``{"annotations": [...]}``)."""

    def __init__(
        self, path: Path, *, indent: int, key: str | None = None, ensure_ascii: bool = True
    ) -> None:
        self._f = path.open("w", encoding="utf-8")
        self._indent, self._ensure_ascii, self._key = indent, ensure_ascii, key
        self._level = 2 if key is not None else 1
        self.count = 0
        self._f.write("{\n" + " " * indent + json.dumps(key) + ": [" if key is not None else "[")

    def item_text(self, item: Any) -> str:
        text = json.dumps(item, indent=self._indent, ensure_ascii=self._ensure_ascii)
        return textwrap.indent(text, " " * (self._indent * self._level))

    def write(self, item: Any) -> None:
        self._f.write(("," if self.count else "") + "\n" + self.item_text(item))
        self.count += 1

    def cut_short(self, item: Any) -> None:
        """End the file in the middle of ``item``: a truncated download."""
        text = self.item_text(item)
        self._f.write(("," if self.count else "") + "\n" + text[: len(text) // 2])
        self._f.close()

    def close(self) -> None:
        pad = " " * (self._indent * (self._level - 1))
        self._f.write(("\n" + pad if self.count else "") + "]")
        if self._key is not None:
            self._f.write("\n}")
        self._f.close()


def _plural(name: str, n: int) -> str:
    if n == 1:
        return name
    return name + ("es" if name.endswith("s") else "s")


def _count_of(image: _ImageSpec, obj: _Obj) -> int:
    return sum(1 for o in image.objects if o.category is obj.category)


def inventory(image: _ImageSpec) -> str:
    """What the image shows, counted: ``"2 dogs, 1 car"`` (categories by name)."""
    counts: dict[str, int] = {}
    for o in image.objects:
        counts[o.category.name] = counts.get(o.category.name, 0) + 1
    return ", ".join(f"{n} {_plural(name, n)}" for name, n in sorted(counts.items()))


def _qa(rng: random.Random, image: _ImageSpec) -> tuple[str, str]:
    """One question about the drawn objects and its answer."""
    obj = rng.choice(image.objects)
    name, n = obj.category.name, _count_of(image, obj)
    kind = rng.randrange(3)
    if kind == 0:
        verb = "is" if n == 1 else "are"
        return (
            f"How many {_plural(name, 2)} are in the image?",
            f"There {verb} {n} {_plural(name, n)} in the image.",
        )
    if kind == 1:
        return (
            f"Where is the {name} in the image?",
            f"The {name} is on the {_side(image, obj)} side of the image.",
        )
    return "What objects can be seen in the image?", f"The image shows {inventory(image)}."


def _with_marker(question: str, before: bool) -> str:
    return f"<image>\n{question}" if before else f"{question}\n<image>"


def _turns(pairs: list[tuple[str, str]], before: bool) -> list[dict[str, str]]:
    turns = []
    for i, (q, a) in enumerate(pairs):
        turns.append({"from": "human", "value": _with_marker(q, before) if i == 0 else q})
        turns.append({"from": "gpt", "value": a})
    return turns


def _conversation(rng: random.Random, image: _ImageSpec, index: int) -> list[dict[str, str]]:
    pairs: dict[str, str] = {}
    for _ in range(rng.randint(1, 3)):
        q, a = _qa(rng, image)
        pairs.setdefault(q, a)
    return _turns(list(pairs.items()), before=index % 4 == 3)


def _complex_reasoning(rng: random.Random, image: _ImageSpec, index: int) -> list[dict[str, str]]:
    a, b = rng.sample(image.objects, 2)
    first = (
        f"What might be the reason for the {a.category.name} being near the {b.category.name}?",
        f"The {a.category.name} and the {b.category.name} may have been placed together on "
        f"purpose. The {a.category.name} is on the {_side(image, a)} side, the "
        f"{b.category.name} on the {_side(image, b)} side, which suggests a deliberate layout.",
    )
    pairs = [first]
    if index % 4 == 1:
        pairs.append(_qa(rng, image))
    return _turns(pairs, before=True)


def _detail(rng: random.Random, image: _ImageSpec) -> list[dict[str, str]]:
    request = rng.choice(
        ("Describe the image in detail.", "What do you see happening in this image?")
    )
    biggest = max(image.objects, key=lambda o: o.box.area)
    answer = (
        f"The image shows {inventory(image)} on a plain background.\n\nThe largest of them "
        f"is a {biggest.category.name} on the {_side(image, biggest)} side of the image."
        "\n\nEach object is drawn as a filled rectangle with a darker outline."
    )
    return _turns([(request, answer)], before=False)


def _new_image(run: _Run, rng: random.Random, ids: _Ids, made: int, shared: Taker) -> _ImageSpec:
    """A new COCO 2017 image, or (with a profile's sharing) an earlier source's COCO 2014
    photo, which the adapter finds under its 2014 name."""
    reused = shared.take()
    if reused is not None:
        return reused
    image_id = ids.next()
    width, height = run.image_size(rng, "coco")
    if made % _FALLBACK_EVERY == _FALLBACK_EVERY - 1:
        rel = f"train2014/COCO_train2014_{image_id:012d}.jpg"
    else:
        rel = f"train2017/{image_id:012d}.jpg"
    spec = _ImageSpec(
        key=str(image_id),
        rel_path=rel,
        width=width,
        height=height,
        objects=_random_objects(rng, width, height, None),
        png=made % 10 == 7,
    )
    run.write_image("coco", spec)
    return spec


def _item(image: _ImageSpec, conversations: list[dict[str, str]]) -> dict[str, Any]:
    name = f"{int(image.key):012d}"
    return {"id": name, "image": f"{name}.jpg", "conversations": conversations}


def _bad_items(
    rng: random.Random, ids: _Ids, images: list[_ImageSpec], good: list[dict[str, Any]]
) -> list[tuple[str, Any]]:
    """(expected reason, item): one per reject reason of the adapter."""
    image = images[0]

    def fresh(**changes: Any) -> dict[str, Any]:
        return _item(image, _conversation(rng, image, 0)) | changes

    turn = {"from": "human", "value": "Is there a cup?"}
    answer = {"from": "gpt", "value": "Yes, there is."}
    dangling = ids.next()  # never rendered
    other = images[1]
    return [
        ("conversation_empty", fresh(conversations=[])),
        ("conversation_not_alternating", fresh(conversations=[turn, turn, answer])),
        ("conversation_speaker_unknown", fresh(conversations=[turn, {**answer, "from": "bot"}])),
        ("conversation_unanswered", fresh(conversations=[turn, answer, turn])),
        ("utterance_empty", fresh(conversations=[{**turn, "value": "<image>\n"}, answer])),
        ("image_missing", fresh(id=f"{dangling:012d}", image=f"{dangling:012d}.jpg")),
        ("image_id_inconsistent", fresh(image=f"{int(other.key):012d}.jpg")),
        ("image_id_malformed", fresh(id="coco-abc")),
        ("text_has_location_token", fresh(conversations=[turn, {**answer, "value": "<bin_5>"}])),
        ("duplicate_record", json.loads(json.dumps(good[0]))),
        ("record_invalid", ["not", "an", "object"]),
    ]


@demo_writer("llava", order=4, folders=("llava",))
def write_llava(run: _Run, scale: int, bad_records: bool, rejects: list[dict]) -> dict[str, int]:
    """The four LLaVA files (and their images); returns good records per ``source/split``,
    the recipe's source names being the task names (``llava_conversation_58k``, ...).

    Written under the tree's root::

        llava/conversation_58k.json         multi-turn Q&A, "<image>" after the first question
                                            (before it in every 4th record)
        llava/complex_reasoning_77k.json    one question (two in every 4th record), "<image>" before
        llava/detail_23k.json               one request, a long answer with blank lines
        llava/llava_instruct_150k.json      the three above merged and shuffled, as the real file
                                            merges them: an image id occurs up to three times
        coco/train2017/{id:012d}.jpg        the images (every 10th holds PNG data, as in COCO)
        coco/train2014/COCO_train2014_{id:012d}.jpg   every 5th image only under its COCO 2014 name
                                            (the adapter's fallback for the same photo)
        variants/llava-truncated/conversation_58k.json   with ``bad_records``: the same document
                                            cut in the middle of an item

    Each file is one JSON list indented by 4, items ``{id, image, conversations}`` with ``id`` the
    12-digit COCO id as a string. Image ids start at 100,000,000,000, far above any id of the
    GuessWhat?! demo (which start below 2,000 with gaps of at most 4,000 per image), so the two
    sources never share a photo by accident. Texts talk about the objects drawn in the image
    (filled rectangles, :mod:`tio_data.demo.scene`).

    With ``bad_records``, one bad item per reject reason of the adapter is appended to
    ``conversation_58k.json`` after its good items (:func:`_bad_items`); the truncated variant's
    expected reject (``file_unreadable`` at the row of the cut item) is not in the tree's list,
    which holds the primary files' only.
    """
    rng = random.Random(f"{run.seed}:llava")
    ids = _Ids(rng, _ID_START + rng.randint(0, 1000), 400)
    n = {stem: run.n(f"{_source_name(stem)}/train", k * scale) for stem, k in LLAVA_RECORDS.items()}
    shared = run.taker(rng, "llava", coco_2014)
    images = [_new_image(run, rng, ids, made, shared) for made in range(max(n.values()))]
    files: dict[str, list[dict[str, Any]]] = {
        "conversation_58k": [
            _item(im, _conversation(rng, im, i))
            for i, im in enumerate(images[: n["conversation_58k"]])
        ],
        "complex_reasoning_77k": [
            _item(im, _complex_reasoning(rng, im, i))
            for i, im in enumerate(images[: n["complex_reasoning_77k"]])
        ],
        "detail_23k": [_item(im, _detail(rng, im)) for im in images[: n["detail_23k"]]],
    }
    merged = [item for items in files.values() for item in items]
    rng.shuffle(merged)
    # the real merged file is not the whole of the three (150K of their 158K items)
    files["llava_instruct_150k"] = merged[: run.n("llava_instruct_150k/train", len(merged))]
    counts: dict[str, int] = {}
    for stem in ("llava_instruct_150k", "conversation_58k", "complex_reasoning_77k", "detail_23k"):
        rel = f"{LLAVA_DIR}/{stem}.json"
        out = _JsonList(run.path(rel), indent=4)
        try:
            for item in files[stem]:
                out.write(item)
            counts[f"{_source_name(stem)}/train"] = out.count
            if bad_records and stem == "conversation_58k":
                for reason, item in _bad_items(rng, ids, images, files[stem]):
                    rejects.append(_reject(_source_name(stem), rel, reason, out.count))
                    out.write(item)
        finally:
            out.close()
    if bad_records:
        _write_truncated(run, files["conversation_58k"])
    return counts


def _source_name(stem: str) -> str:
    """The recipe's source (and task) name of a file: ``conversation_58k`` ->
    ``llava_conversation_58k``; ``llava_instruct_150k`` is its own."""
    return stem if stem.startswith("llava_") else f"llava_{stem}"


def _reject(source: str, file: str, reason: str, row: int) -> dict[str, Any]:
    return {"source": source, "file": file, "line": None, "row": row, "reason": reason}


def _write_truncated(run: _Run, items: list[dict[str, Any]]) -> None:
    """``conversation_58k.json`` cut in the middle of item ``_TRUNCATED_ROW``: a reader gets
    the items before it, then ``file_unreadable`` at that row."""
    rel = f"{TRUNCATED_DIR}/conversation_58k.json"
    out = _JsonList(run.path(rel), indent=4)
    for item in items[:_TRUNCATED_ROW]:
        out.write(item)
    out.cut_short(items[_TRUNCATED_ROW])
