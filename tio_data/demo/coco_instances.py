"""COCO instances (``instances_train2014.json``) on generated COCO train2014 images: the
official document in one line of JSON, annotations not grouped by image, categories last.
"""

from __future__ import annotations

import json
import random
from typing import Any

from tio_data.demo.bad_records import _reject
from tio_data.demo.scene import CATEGORIES, _Box, _Ids, _ImageSpec, _Obj, _random_objects
from tio_data.demo.writers import _Run, demo_writer

SOURCE = "coco_instances"
INSTANCES_REL = "coco/annotations/instances_train2014.json"
COCO_INSTANCES_IMAGES = 12  # good train2014 images, x scale
ID_START = 300_000_000_000
_CROWD_SHARE = 0.1
_UNKNOWN_CATEGORY = 999


def _spec(
    run: _Run,
    rng: random.Random,
    image_id: int,
    objects: tuple[_Obj, ...] | None,
    ann_ids: _Ids,
    *,
    write: bool = True,
) -> _ImageSpec:
    width, height = run.image_size(rng, "coco")
    if objects is None:
        objects = _random_objects(rng, width, height, ann_ids)
    spec = _ImageSpec(
        key=str(image_id),
        rel_path=f"train2014/COCO_train2014_{image_id:012d}.jpg",
        width=width,
        height=height,
        objects=objects,
    )
    if write:
        run.write_image("coco", spec)
    return spec


def _image_entry(spec: _ImageSpec) -> dict[str, Any]:
    return {
        "license": 3,
        "file_name": spec.file_name,
        "coco_url": f"http://images.cocodataset.org/train2014/{spec.file_name}",
        "height": spec.height,
        "width": spec.width,
        "date_captured": "2013-11-14 11:18:45",
        "flickr_url": "",
        "id": int(spec.key),
    }


def _annotation(
    spec: _ImageSpec, obj: _Obj, crowd: bool, category_id: int | None = None
) -> dict[str, Any]:
    return {
        "segmentation": [obj.box.polygon()],
        "area": obj.box.area,
        "iscrowd": int(crowd),
        "image_id": int(spec.key),
        "bbox": obj.box.xywh(),
        "category_id": obj.category.coco_id if category_id is None else category_id,
        "id": obj.id,
    }


@demo_writer("coco_instances", order=7, folders=("coco",))
def write_coco_instances(
    run: _Run, scale: int, bad_records: bool, rejects: list[dict[str, Any]]
) -> dict[str, int]:
    """The instances file and its images; returns good images per split.

    Layout written (``run.root`` relative)::

        coco/annotations/instances_train2014.json   the official document: info, images,
                                                    licenses, annotations, categories
        coco/train2014/COCO_train2014_{id:012d}.jpg the images, their objects drawn at the boxes

    As in the real file: one line of JSON, ``annotations`` not grouped by image (shuffled),
    each with ``segmentation`` (the box as a polygon), ``area``, ``iscrowd`` (1 on about one
    box in ten), ``image_id``, ``bbox`` COCO ``[x, y, w, h]`` pixels (integers or 2-decimal
    floats), ``category_id``, ``id``; ``categories`` last, with every demo category (so that a
    record has absent categories to ask about). Image and annotation ids start at 3e11, above
    every other demo's (GuessWhat?! below 3e5 x scale, RefCOCO from 9e8, LLaVA from 1e11,
    VisDial from 2e11), so no COCO photo of this demo is another demo's.
    """
    rng = random.Random(f"{run.seed}:coco_instances")
    image_ids = _Ids(rng, ID_START + rng.randint(0, 1000), 50)
    ann_ids = _Ids(rng, ID_START + rng.randint(0, 1000), 20)
    images: list[dict[str, Any]] = []
    annotations: list[dict[str, Any]] = []
    for _ in range(COCO_INSTANCES_IMAGES * scale):
        spec = _spec(run, rng, image_ids.next(), None, ann_ids)
        images.append(_image_entry(spec))
        annotations += [_annotation(spec, o, rng.random() < _CROWD_SHARE) for o in spec.objects]
    rng.shuffle(annotations)  # the real files are not grouped by image
    if bad_records:
        _plant(run, rng, image_ids, ann_ids, images, annotations, rejects)
    document = {
        "info": {"description": "demo COCO 2014", "version": "1.0", "year": 2014},
        "images": images,
        "licenses": [
            {
                "url": "http://creativecommons.org/licenses/by/2.0/",
                "id": 3,
                "name": "Attribution License",
            }
        ],
        "annotations": annotations,
        "categories": [
            {"supercategory": "demo", "id": c.coco_id, "name": c.name} for c in CATEGORIES
        ],
    }
    run.path(INSTANCES_REL).write_text(json.dumps(document), encoding="utf-8")
    return {f"{SOURCE}/train": COCO_INSTANCES_IMAGES * scale}


def _plant(
    run: _Run,
    rng: random.Random,
    image_ids: _Ids,
    ann_ids: _Ids,
    images: list[dict[str, Any]],
    annotations: list[dict[str, Any]],
    rejects: list[dict[str, Any]],
) -> None:
    """Append the bad entries and their expected rejects.

    Bad records (``bad_records=True``), appended after the good entries of each array (good
    images and entries are the same without them), each with the reject the build reports
    (``row``: the entry's index in ``images``, or in ``annotations`` for an orphan annotation):

    * an annotation whose ``image_id`` is in no ``images`` entry: ``image_info_missing``;
    * an image entry whose file does not exist: ``image_missing``;
    * an image whose annotation names no category: ``label_unknown``;
    * an image with a box past its right edge: ``box_outside_image``;
    * an image entry without annotations: ``objects_empty``;
    * and a dangling image file (under train2014, named by no entry), which is not read and
      not a reject.
    """

    def bad_image(reason: str, spec: _ImageSpec) -> None:
        rejects.append(_reject(SOURCE, INSTANCES_REL, reason, row=len(images)))
        images.append(_image_entry(spec))

    orphan = _spec(run, rng, image_ids.next(), None, ann_ids, write=False)
    rejects.append(_reject(SOURCE, INSTANCES_REL, "image_info_missing", row=len(annotations)))
    annotations.append(_annotation(orphan, orphan.objects[0], False))

    missing = _spec(run, rng, image_ids.next(), None, ann_ids, write=False)
    bad_image("image_missing", missing)
    annotations += [_annotation(missing, o, False) for o in missing.objects]

    unknown = _spec(run, rng, image_ids.next(), None, ann_ids)
    bad_image("label_unknown", unknown)
    annotations.append(_annotation(unknown, unknown.objects[0], False, _UNKNOWN_CATEGORY))
    annotations += [_annotation(unknown, o, False) for o in unknown.objects[1:]]

    outside = _spec(run, rng, image_ids.next(), None, ann_ids)
    bad_image("box_outside_image", outside)
    first = outside.objects[0]
    past = _Box(first.box.x, first.box.y, outside.width * 100, first.box.h, first.box.integral)
    annotations.append(_annotation(outside, _Obj(first.id, first.category, past), False))
    annotations += [_annotation(outside, o, False) for o in outside.objects[1:]]

    bad_image("objects_empty", _spec(run, rng, image_ids.next(), (), ann_ids))

    _spec(run, rng, image_ids.next(), None, ann_ids)  # dangling: a file no entry names
