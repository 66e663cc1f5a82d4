"""GuessWhat?! games on COCO 2014 images, in the three formats of the demo tree.

Variant "image" (the primary), variant "picture" and the hub parquet copy hold the same games in
the same order; :class:`_GuessWhatSplitWriters` writes one game to all three at once.
"""

from __future__ import annotations

import json
import random
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

import pyarrow as pa

from tio_data.demo.scene import (
    _POOL_EVERY,
    _REUSE_FRACTION,
    CATEGORIES,
    _group_plan,
    _Ids,
    _ImageSpec,
    _nearest_other,
    _Obj,
    _pick_targets,
    _random_objects,
    _side,
)
from tio_data.demo.writers import _dumps, _GzipLines, _hub_schema, _ParquetRows, _Run, _Writers

GUESSWHAT_GAMES: dict[str, int] = {"train": 120, "valid": 24, "test": 24}
_HUB_SPLIT = {"train": "train", "valid": "validation", "test": "test"}
_COCO_DIR = {"train": "train2014", "valid": "val2014", "test": "val2014"}


@dataclass(frozen=True)
class _Game:
    id: int
    image: _ImageSpec
    target: _Obj
    qas: tuple[tuple[int, str, str], ...]  # (qa id, question, answer)
    status: str
    questioner_id: int
    timestamp: str


class _GuessWhatIds:
    def __init__(self, rng: random.Random) -> None:
        self.game = _Ids(rng, rng.randint(1, 500), 40)
        self.image = _Ids(rng, rng.randint(9, 2000), 4000)
        self.object = _Ids(rng, rng.randint(100, 5000), 3000)
        self.qa = _Ids(rng, rng.randint(1, 100), 12)
        self.images_made = 0


def _new_coco_image(run: _Run, rng: random.Random, ids: _GuessWhatIds, split: str) -> _ImageSpec:
    """Draw and write a new COCO image; every 10th is PNG data under the .jpg name, like COCO."""
    image_id = ids.image.next()
    width, height = run.image_size(rng, "coco")
    coco_dir = _COCO_DIR[split]
    secret = f"{rng.getrandbits(40):010x}"
    flickr = (
        f"http://farm{rng.randint(1, 9)}.staticflickr.com/{rng.randint(1000, 9999)}/"
        f"{rng.randint(10**9, 10**10 - 1)}_{secret}_z.jpg"
    )
    spec = _ImageSpec(
        key=str(image_id),
        rel_path=f"{coco_dir}/COCO_{coco_dir}_{image_id:012d}.jpg",
        width=width,
        height=height,
        objects=_random_objects(rng, width, height, ids.object),
        png=ids.images_made % 10 == 3,
        flickr_url=flickr,
    )
    ids.images_made += 1
    run.write_image("coco", spec)
    return spec


def _gw_question(rng: random.Random, image: _ImageSpec, target: _Obj) -> tuple[str, str]:
    """A yes/no question and the answer the oracle would give for ``target``."""
    kind = rng.random()
    if kind < 0.45:
        cat = target.category if rng.random() < 0.4 else rng.choice(image.objects).category
        q, yes = f"is it a {cat.name}?", cat is target.category
    elif kind < 0.75:
        side = rng.choice(("left", "right"))
        q, yes = f"is it on the {side}?", side == _side(image, target)
    else:
        near = _nearest_other(image, target)
        other = near if rng.random() < 0.6 else rng.choice(image.objects)
        cat = target.category if rng.random() < 0.7 else rng.choice(CATEGORIES)
        q = f"is it the {cat.name} near the {other.category.name}?"
        yes = cat is target.category and other.category is near.category
    if rng.random() < 0.03:
        return q, "N/A"
    return q, "Yes" if yes else "No"


def _make_game(rng: random.Random, ids: _GuessWhatIds, image: _ImageSpec, target: _Obj) -> _Game:
    r = rng.random()
    status = "success" if r < 0.85 else "failure" if r < 0.93 else "incomplete"
    questions: dict[str, str] = {}
    for _ in range(rng.randint(1, 6)):
        q, a = _gw_question(rng, image, target)
        questions.setdefault(q, a)  # a player does not ask the same question twice
    qas = tuple((ids.qa.next(), q, a) for q, a in questions.items())
    when = datetime(2016, 5, 2) + timedelta(seconds=rng.randrange(120 * 86_400))
    return _Game(
        id=ids.game.next(),
        image=image,
        target=target,
        qas=qas,
        status=status,
        questioner_id=rng.randint(0, 250),
        timestamp=when.strftime("%Y-%m-%d %H:%M:%S"),
    )


def _gw_image_info(image: _ImageSpec) -> dict[str, Any]:
    return {
        "file_name": image.file_name,
        "coco_url": f"http://mscoco.org/images/{image.key}",
        "height": image.height,
        "width": image.width,
        "flickr_url": image.flickr_url,
        "id": int(image.key),
    }


def _gw_objects(image: _ImageSpec) -> list[dict[str, Any]]:
    return [
        {
            "category": o.category.name,
            "area": o.box.area,
            "bbox": o.box.xywh(),
            "category_id": o.category.coco_id,
            "segment": [o.box.polygon()],
            "id": o.id,
        }
        for o in image.objects
    ]


def _gw_image_record(game: _Game) -> dict[str, Any]:
    """Variant "image" (the primary): the key order of a real line."""
    return {
        "status": game.status,
        "qas": [{"answer": a, "question": q, "id": i} for i, q, a in game.qas],
        "questioner_id": game.questioner_id,
        "timestamp": game.timestamp,
        "image": _gw_image_info(game.image),
        "object_id": game.target.id,
        "objects": _gw_objects(game.image),
        "id": game.id,
    }


def _gw_picture_record(game: _Game) -> dict[str, Any]:
    """Variant "picture": ``picture``/``dialogue_id``, q/a pairs, objects keyed by id."""
    info = _gw_image_info(game.image)
    return {
        "dialogue_id": game.id,
        "picture_id": info["id"],
        "picture": {k: info[k] for k in ("file_name", "flickr_url", "width", "coco_url", "height")},
        "object_id": game.target.id,
        "objects": {
            str(o.id): {
                "category": o.category.name,
                "category_id": o.category.coco_id,
                "bbox": o.box.xywh(),
                "area": o.box.area,
                "segment": [o.box.polygon()],
                "iscrowd": 0,
            }
            for o in game.image.objects
        },
        "qas": [{"q": q, "a": a, "id": i} for i, q, a in game.qas],
        "status": game.status,
        "questioner_id": game.questioner_id,
        "timestamp": game.timestamp,
    }


GUESSWHAT_HUB_SCHEMA = _hub_schema(
    [
        ("raw_objects", pa.string()),
        ("raw_info", pa.string()),
        ("dialog", pa.list_(pa.list_(pa.string()))),
        ("bbox", pa.list_(pa.float64())),
        ("category", pa.string()),
        ("global_image_id", pa.string()),
        ("image_path", pa.string()),
        ("anns_id", pa.string()),
    ]
)


def _gw_hub_row(game: _Game) -> dict[str, Any]:
    """Hub copy ``jxu124/guesswhat``: target box as pixel xyxy, raw parts as JSON strings."""
    info = {
        "id": game.id,
        "image": _gw_image_info(game.image),
        "status": game.status,
        "object_id": game.target.id,
        "questioner_id": game.questioner_id,
        "timestamp": game.timestamp,
    }
    return {
        "raw_objects": json.dumps(_gw_objects(game.image)),
        "raw_info": json.dumps(info),
        "dialog": [[q, a] for _, q, a in game.qas],
        "bbox": game.target.box.xyxy(),
        "category": game.target.category.name,
        "global_image_id": f"coco.{game.image.key}",
        "image_path": game.image.rel_path,
        "anns_id": str(game.target.id),
    }


def _gw_primary_rel(split: str) -> str:
    """The primary (variant "image") file of a split, relative to the tree's root."""
    return f"guesswhat/guesswhat.{split}.jsonl.gz"


class _GuessWhatSplitWriters(_Writers):
    """The primary file and its two variants for one split, fed one game at a time."""

    def __init__(self, run: _Run, split: str) -> None:
        super().__init__()
        self.primary_rel = _gw_primary_rel(split)
        self.primary = self.add(_GzipLines(run.path(self.primary_rel)))
        self.variants = run.variants
        if not self.variants:
            return
        picture_rel = f"variants/guesswhat-picture/guesswhat.{split}.jsonl.gz"
        self.picture = self.add(_GzipLines(run.path(picture_rel)))
        hub_rel = f"variants/guesswhat-hub/data/{_HUB_SPLIT[split]}-00000-of-00001.parquet"
        self.hub = self.add(_ParquetRows(run.path(hub_rel), GUESSWHAT_HUB_SCHEMA))

    def write(self, game: _Game) -> None:
        self.primary.write(_dumps(_gw_image_record(game)))
        if self.variants:
            self.picture.write(_dumps(_gw_picture_record(game)))
            self.hub.write(_gw_hub_row(game))


def _guesswhat_split(
    run: _Run,
    rng: random.Random,
    ids: _GuessWhatIds,
    split: str,
    n_games: int,
    pool: list[_ImageSpec],
) -> Iterator[_Game]:
    """Games of one split, image by image; train fills ``pool``, valid/test take from it."""
    n_reuse = 0 if split == "train" else round(n_games * _REUSE_FRACTION)
    for reuse, size in _group_plan(rng, n_games, n_reuse, max_group=5):
        if reuse and pool:
            image = pool.pop()
        else:
            image = _new_coco_image(run, rng, ids, split)
            if split == "train" and ids.images_made % _POOL_EVERY == 1:
                pool.append(image)
        for target in _pick_targets(rng, image.objects, size):
            yield _make_game(rng, ids, image, target)
