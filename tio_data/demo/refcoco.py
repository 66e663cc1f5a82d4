"""RefCOCO, RefCOCO+ and RefCOCOg refs on COCO train2014 images, in the ``refer`` layout
(pickled refs beside ``instances.json``) and as the hub copy.
"""

from __future__ import annotations

import json
import pickle
import random
from collections.abc import Callable
from dataclasses import dataclass, replace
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
from tio_data.demo.sharing import NO_SHARING, coco_train2014
from tio_data.demo.writers import _dumps, _hub_schema, _ParquetRows, _Run, demo_writer

REFCOCO_REFS: dict[str, int] = {"train": 40, "val": 8, "testA": 6, "testB": 6}
REFCOCOG_REFS: dict[str, int] = {"train": 40, "val": 8, "test": 8}
_GOOGLE_SPLIT = {"train": "train", "val": "val", "test": "val"}  # Google's split has no test
_HUB_SPLIT = {"train": "train", "val": "validation", "testA": "testA", "testB": "testB"}
# split names as a build reports them (tio_data.adapters.refcoco.REF_SPLITS)
_BUILD_SPLIT = {s: s for s in ("train", "test", "testA", "testB")} | {"val": "validation"}
_ADJECTIVES = ("big", "small", "dark", "bright", "tall")
HUB_DIR = "variants/refcoco-hub"
BROKEN_DIR = "variants/refcoco-broken"


@dataclass(frozen=True)
class _Ref:
    ref_id: int
    image: _ImageSpec
    target: _Obj
    split: str  # as the refs file writes it: "val", not "validation"
    sentences: tuple[tuple[int, str, str], ...]  # (sent_id, raw, sent)


class _RefIds:
    """The COCO image and annotation ids the three datasets share; :meth:`refs` gives a
    dataset's own ref and sentence ids."""

    def __init__(self, rng: random.Random) -> None:
        self.shared = NO_SHARING  # earlier sources' photos, with a profile's sharing
        self.image = _Ids(rng, 900_000_000 + rng.randint(0, 999), 40)
        self.ann = _Ids(rng, 950_000_000 + rng.randint(0, 999), 30)
        self.images_made = 0

    @staticmethod
    def refs(rng: random.Random) -> tuple[_Ids, _Ids]:
        """(ref ids, sentence ids) of one dataset: both start near 0, as in the real files."""
        return _Ids(rng, rng.randint(0, 20), 3), _Ids(rng, rng.randint(0, 20), 4)


def _new_image(run: _Run, rng: random.Random, ids: _RefIds) -> _ImageSpec:
    reused = ids.shared.take()
    if reused is not None:
        return reused
    image_id = ids.image.next()
    width, height = run.image_size(rng, "coco")
    spec = _ImageSpec(
        key=str(image_id),
        rel_path=f"train2014/COCO_train2014_{image_id:012d}.jpg",
        width=width,
        height=height,
        objects=_random_objects(rng, width, height, ids.ann),
        png=ids.images_made % 10 == 3,
        flickr_url=f"http://farm{rng.randint(1, 9)}.staticflickr.com/{rng.randint(1000, 9999)}/"
        f"{rng.randint(10**9, 10**10 - 1)}_{rng.getrandbits(40):010x}_z.jpg",
    )
    ids.images_made += 1
    run.write_image("coco", spec)
    return spec


# --------------------------------------------------------------------------- expressions

Words = Callable[[random.Random, _ImageSpec, _Obj], list[list[str]]]


def _unc_words(rng: random.Random, image: _ImageSpec, target: _Obj) -> list[list[str]]:
    cat, side = target.category.name, _side(image, target)
    other = _nearest_other(image, target).category.name
    return [
        [side, cat],
        [cat, "on", "the", side],
        ["the", cat, "with", "the", other],
        [cat, "next", "to", "the", other],
        ["far", side, cat],
    ]


def _plus_words(rng: random.Random, image: _ImageSpec, target: _Obj) -> list[list[str]]:
    """RefCOCO+ forbids location words."""
    cat, adj = target.category.name, rng.choice(_ADJECTIVES)
    other = _nearest_other(image, target).category.name
    return [[adj, cat], ["the", adj, cat], [cat, "with", "the", other], ["plain", cat]]


def _umd_words(rng: random.Random, image: _ImageSpec, target: _Obj) -> list[list[str]]:
    """RefCOCOg's expressions are longer sentences."""
    cat, side, adj = target.category.name, _side(image, target), rng.choice(_ADJECTIVES)
    other = _nearest_other(image, target).category.name
    return [
        ["a", cat, "on", "the", side, "side", "of", "the", "picture"],
        ["the", adj, cat, "that", "is", "next", "to", "a", other],
        ["a", cat, "with", "a", other, "near", "it"],
    ]


def _raw(rng: random.Random, words: list[str]) -> str:
    """What an annotator typed for the normalized ``words``."""
    r = rng.random()
    if r < 0.2:
        return " ".join(words).upper()
    if r < 0.35 and "with" in words:
        return " ".join("w" if w == "with" else w for w in words)
    if r < 0.45:
        return "  ".join(words)
    return " ".join(words).capitalize()


def _sentences(
    rng: random.Random, sent_ids: _Ids, forms: list[list[str]], most: int
) -> tuple[tuple[int, str, str], ...]:
    chosen = rng.sample(forms, rng.randint(1, min(most, len(forms))))
    return tuple((sent_ids.next(), _raw(rng, w), " ".join(w)) for w in chosen)


# --------------------------------------------------------------------------- refs


def _dataset_refs(
    run: _Run,
    rng: random.Random,
    ids: _RefIds,
    counts: dict[str, int],
    scale: int,
    words: Words,
    most_sentences: int,
    dataset: str,
) -> tuple[list[_Ref], list[_ImageSpec], list[_ImageSpec]]:
    """(refs, images in the order made, training images kept for reuse and planting).

    Splits in order; every evaluation split puts about ``_REUSE_FRACTION`` of its refs on
    training images (one ref each), the rest on new images of its own."""
    ref_ids, sent_ids = _RefIds.refs(rng)
    refs: list[_Ref] = []
    images: list[_ImageSpec] = []
    pool: list[_ImageSpec] = []
    for split, n in counts.items():
        n = run.n(f"{dataset}/{_BUILD_SPLIT[split]}", n * scale)
        n_reuse = 0 if split == "train" else max(1, round(n * _REUSE_FRACTION))
        if split != "train":
            rng.shuffle(pool)
        for reuse, size in _group_plan(rng, n, n_reuse, max_group=3):
            if reuse and pool:
                image = pool.pop()
            else:
                image = _new_image(run, rng, ids)
                images.append(image)
                if split == "train" and len(images) % _POOL_EVERY == 1:
                    pool.append(image)
            for target in _pick_targets(rng, image.objects, size):
                forms = words(rng, image, target)
                sentences = _sentences(rng, sent_ids, forms, most_sentences)
                refs.append(_Ref(ref_ids.next(), image, target, split, sentences))
    with_train = {r.image.key for r in refs if r.split == "train"}
    return refs, images, [im for im in images if im.key in with_train]


def _plus_refs(rng: random.Random, refcoco: list[_Ref]) -> list[_Ref]:
    """RefCOCO+: RefCOCO's referred objects and splits, its own ids and words."""
    ref_ids, sent_ids = _RefIds.refs(rng)
    return [
        replace(
            r,
            ref_id=ref_ids.next(),
            sentences=_sentences(rng, sent_ids, _plus_words(rng, r.image, r.target), 3),
        )
        for r in refcoco
    ]


def _first_per_split(run: _Run, dataset: str, refs: list[_Ref]) -> list[_Ref]:
    """The first refs of each split, as many as the profile gives ``dataset`` (RefCOCO+ has
    a few refs fewer than RefCOCO); all of them without a profile count."""
    left = {s: run.n(f"{dataset}/{_BUILD_SPLIT[s]}", -1) for s in _BUILD_SPLIT}
    kept = []
    for r in refs:
        if left[r.split] != 0:
            left[r.split] -= 1
            kept.append(r)
    return kept


# --------------------------------------------------------------------------- file contents


def _ref_dict(ref: _Ref, split: str | None = None) -> dict[str, Any]:
    """A ref as the pickle holds it, keys in the order of a real ref."""
    image_id = int(ref.image.key)
    index = ref.image.objects.index(ref.target)
    return {
        "sent_ids": [i for i, _, _ in ref.sentences],
        "file_name": f"COCO_train2014_{image_id:012d}_{index}.jpg",
        "ann_id": ref.target.id,
        "ref_id": ref.ref_id,
        "image_id": image_id,
        "split": split or ref.split,
        "sentences": [
            {"tokens": sent.split(), "raw": raw, "sent_id": i, "sent": sent}
            for i, raw, sent in ref.sentences
        ],
        "category_id": ref.target.category.coco_id,
    }


def _image_entry(image: _ImageSpec) -> dict[str, Any]:
    return {
        "license": 1 + int(image.key) % 6,
        "file_name": image.file_name,
        "coco_url": f"http://mscoco.org/images/{int(image.key)}",
        "height": image.height,
        "width": image.width,
        "date_captured": "2013-11-21 23:06:41",
        "flickr_url": image.flickr_url,
        "id": int(image.key),
    }


def _annotation(image: _ImageSpec, obj: _Obj) -> dict[str, Any]:
    return {
        "segmentation": [obj.box.polygon()],
        "area": obj.box.area,
        "iscrowd": 0,
        "image_id": int(image.key),
        "bbox": obj.box.xywh(),
        "category_id": obj.category.coco_id,
        "id": obj.id,
    }


def _instances(images: list[_ImageSpec]) -> dict[str, Any]:
    """``instances.json`` of a dataset: every object of every one of its images."""
    return {
        "info": {"description": "demo instances of a refer dataset", "version": "1.0"},
        "images": [_image_entry(im) for im in images],
        "licenses": [{"url": "http://creativecommons.org/licenses/by/2.0/", "id": 1}],
        "annotations": [_annotation(im, o) for im in images for o in im.objects],
        "categories": [
            {"supercategory": "object", "id": c.coco_id, "name": c.name} for c in CATEGORIES
        ],
    }


def _pickle(refs: list[dict[str, Any]]) -> bytes:
    return pickle.dumps(refs, protocol=2)  # the published refs are Python 2 pickles


_SENTENCE = pa.struct(
    [
        ("tokens", pa.list_(pa.string())),
        ("raw", pa.string()),
        ("sent_id", pa.int64()),
        ("sent", pa.string()),
    ]
)
REFCOCO_HUB_SCHEMA = _hub_schema(
    [
        ("sent_ids", pa.list_(pa.int64())),
        ("file_name", pa.string()),
        ("ann_id", pa.int64()),
        ("ref_id", pa.int64()),
        ("image_id", pa.int64()),
        ("split", pa.string()),
        ("sentences", pa.list_(_SENTENCE)),
        ("category_id", pa.int64()),
        ("raw_anns", pa.string()),
        ("raw_image_info", pa.string()),
        ("raw_sentences", pa.string()),
        ("image_path", pa.string()),
        ("bbox", pa.list_(pa.float64())),
        ("captions", pa.list_(pa.string())),
        ("global_image_id", pa.string()),
        ("anns_id", pa.string()),
    ]
)


def _hub_row(ref: _Ref) -> dict[str, Any]:
    """A ``jxu124/refcoco`` row: the ref, its box as pixel xyxy, raw parts as JSON."""
    row = _ref_dict(ref)
    return {
        **row,
        "raw_anns": json.dumps(_annotation(ref.image, ref.target)),
        "raw_image_info": json.dumps(_image_entry(ref.image)),
        "raw_sentences": json.dumps(row["sentences"]),
        "image_path": f"coco/{ref.image.rel_path}",
        "bbox": ref.target.box.xyxy(),
        "captions": [s["sent"] for s in row["sentences"]],
        "global_image_id": f"coco.{ref.image.key}",
        "anns_id": str(ref.target.id),
    }


# --------------------------------------------------------------------------- bad records


@dataclass
class _Planted:
    refs: list[dict[str, Any]]  # appended to the refs list
    images: list[dict[str, Any]]  # appended to instances.json
    annotations: list[dict[str, Any]]
    rejects: list[tuple[str, int]]  # (reason, row) in the refs file


def _plant_refs(ids: _RefIds, template: _Ref, first_row: int, next_ref_id: int) -> _Planted:
    """One bad ref per case, on ``template``'s training image unless the case needs another:
    an ``ann_id`` instances.json does not have; no sentences; a val ref whose sentences are
    all empty (a rejected evaluation ref: its image must still leave training); a split the
    dataset does not have; a dangling image (in instances.json, no file); an image
    instances.json does not list."""
    p = _Planted([], [], [], [])

    def add(reason: str, ref: dict[str, Any]) -> None:
        p.rejects.append((reason, first_row + len(p.refs)))
        p.refs.append({**ref, "ref_id": next_ref_id + len(p.refs)})

    base = _ref_dict(template)
    add("target_not_found", {**base, "ann_id": ids.ann.next()})
    add("expressions_empty", {**base, "sentences": [], "sent_ids": []})
    empty = [{"tokens": [], "raw": " ", "sent_id": 0, "sent": ""}]
    add("expressions_empty", {**base, "split": "val", "sentences": empty, "sent_ids": [0]})
    add("split_invalid", {**base, "split": "trainval"})
    for reason, listed in (("image_missing", True), ("image_info_missing", False)):
        obj = replace(template.target, id=ids.ann.next())
        image_id = ids.image.next()  # no file is written for it
        rel_path = f"train2014/COCO_train2014_{image_id:012d}.jpg"
        image = replace(template.image, key=str(image_id), rel_path=rel_path, objects=(obj,))
        if listed:
            p.images.append(_image_entry(image))
        p.annotations.append(_annotation(image, obj))
        add(reason, _ref_dict(replace(template, image=image, target=obj)))
    return p


def _reject(file: str, reason: str, row: int) -> dict[str, Any]:
    return {"source": "refcoco", "file": file, "line": None, "row": row, "reason": reason}


# --------------------------------------------------------------------------- the driver


@demo_writer("refcoco", order=2, folders=("refcoco",))
def write_refcoco(
    run: _Run, scale: int, bad_records: bool, rejects: list[dict[str, Any]]
) -> dict[str, int]:
    """Every RefCOCO-family file; returns the good refs per
    ``"{source}/{split}"`` as a build names them (``refcoco``, ``refcocoplus``, ``refcocog``;
    ``val`` as ``validation``).

    Written under the tree's root (``{n}`` multiplied by ``scale``)::

        refcoco/refcoco/refs(unc).p, instances.json     train 40 / val 8 / testA 6 / testB 6 refs
        refcoco/refcoco+/refs(unc).p, instances.json    RefCOCO's objects and splits, other words
        refcoco/refcocog/refs(umd).p, refs(google).p, instances.json
                                                        umd: train 40 / val 8 / test 8 refs;
                                                        google: the same refs, test -> val
        variants/refcoco-hub/data/{train,validation,testA,testB}-00000-of-00001.parquet
                                                        RefCOCO's refs as ``jxu124/refcoco`` rows
        variants/refcoco-broken/refs(unc).p, instances.json   (bad_records only) a cut pickle
        coco/train2014/COCO_train2014_{id:012d}.jpg     the images (about 10% PNG data)

    As in the real files: refs are a pickled list of dicts (protocol 2, the key order of a real
    ref); each sentence has ``raw`` (as typed: capitals, ``w`` for "with", double spaces),
    ``sent`` (lower-cased, normalized) and ``tokens``; a ref's ``file_name`` names the ref
    (``..._{k}.jpg``), not an image; ``instances.json`` has every object of every image of the
    dataset, segmentations included; RefCOCO+ refers to RefCOCO's objects with the same splits and
    no location words. About 10% of every evaluation split's refs are on an image that also has
    train refs, so that leakage control has train refs to exclude. Image ids start at 900000000
    and annotation ids at 950000000, far above the GuessWhat?! demo's (which start below 2,000 and
    grow by at most 4,000 per image), so the two never name the same image.

    Bad records (``bad_records=True``), planted after every good one (good refs, rows and images
    are the same without them): appended to ``refcoco/refcoco/refs(unc).p`` (see
    :func:`_plant_refs`); appended to the hub's train file, a row whose ``bbox`` is not its
    annotation's and a row of another split; and the ``variants/refcoco-broken`` folder, whose
    pickle is cut in half. The expected rejects name the recipe source ``refcoco``.
    """
    rng = random.Random(f"{run.seed}:refcoco")
    ids = _RefIds(rng)
    ids.shared = run.taker(rng, "refcoco", coco_train2014)
    refcoco, images, train_images = _dataset_refs(
        run, rng, ids, REFCOCO_REFS, scale, _unc_words, 3, "refcoco"
    )
    plus = _first_per_split(run, "refcocoplus", _plus_refs(rng, refcoco))
    ids.shared = run.taker(rng, "refcocog", coco_train2014)
    refcocog, g_images, _ = _dataset_refs(
        run, rng, ids, REFCOCOG_REFS, scale, _umd_words, 2, "refcocog"
    )

    unc = [_ref_dict(r) for r in refcoco]
    instances = _instances(images)
    good_pickle = _pickle(unc)
    hub_rows = {
        split: [_hub_row(r) for r in refcoco if r.split == split and run.variants]
        for split in _HUB_SPLIT
    }
    if bad_records:
        template = next(r for r in refcoco if r.split == "train" and r.image is train_images[0])
        planted = _plant_refs(ids, template, len(unc), max(r.ref_id for r in refcoco) + 1)
        unc += planted.refs
        instances["images"] += planted.images
        instances["annotations"] += planted.annotations
        rel = "refcoco/refcoco/refs(unc).p"
        rejects.extend(_reject(rel, reason, row) for reason, row in planted.rejects)
        rejects.extend(_plant_hub(rng, hub_rows["train"]))
        broken = f"{BROKEN_DIR}/refs(unc).p"
        run.path(broken).write_bytes(good_pickle[: len(good_pickle) // 2])
        run.path(f"{BROKEN_DIR}/instances.json").write_bytes(_dumps(_instances(images)))
        rejects.append(_reject(broken, "file_unreadable", 0))

    _write_refer(run, "refcoco/refcoco", {"unc": unc}, instances)
    _write_refer(run, "refcoco/refcoco+", {"unc": [_ref_dict(r) for r in plus]}, _instances(images))
    google = [_ref_dict(r, _GOOGLE_SPLIT[r.split]) for r in refcocog]
    umd = [_ref_dict(r) for r in refcocog]
    _write_refer(run, "refcoco/refcocog", {"umd": umd, "google": google}, _instances(g_images))
    for split, rows in hub_rows.items() if run.variants else ():
        path = run.path(f"{HUB_DIR}/data/{_HUB_SPLIT[split]}-00000-of-00001.parquet")
        writer = _ParquetRows(path, REFCOCO_HUB_SCHEMA)
        for row in rows:
            writer.write(row)
        writer.close()

    counts: dict[str, int] = {}
    for source, refs in (("refcoco", refcoco), ("refcocoplus", plus), ("refcocog", refcocog)):
        for r in refs:
            key = f"{source}/{_BUILD_SPLIT[r.split]}"
            counts[key] = counts.get(key, 0) + 1
    return counts


def _plant_hub(rng: random.Random, train_rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Append to the hub's train rows a row whose bbox is 5 px off its annotation's and a
    row that says it is of the val split; returns their expected rejects."""
    rel = f"{HUB_DIR}/data/train-00000-of-00001.parquet"
    template = train_rows[rng.randrange(len(train_rows))]
    next_id = max(r["ref_id"] for r in train_rows) + 1_000_000
    shifted = [v + 5.0 for v in template["bbox"]]
    cases = [
        ("box_inconsistent", {**template, "ref_id": next_id, "bbox": shifted}),
        ("split_inconsistent", {**template, "ref_id": next_id + 1, "split": "val"}),
    ]
    out = []
    for reason, row in cases:
        out.append(_reject(rel, reason, len(train_rows)))
        train_rows.append(row)
    return out


def _write_refer(
    run: _Run, folder: str, refs_by: dict[str, list[dict[str, Any]]], instances: dict[str, Any]
) -> None:
    for split_by, refs in refs_by.items():
        run.path(f"{folder}/refs({split_by}).p").write_bytes(_pickle(refs))
    run.path(f"{folder}/instances.json").write_bytes(_dumps(instances))
