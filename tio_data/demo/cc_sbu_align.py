"""MiniGPT-4's ``cc_sbu_align`` in its published layout (``filter_cap.json`` and its
images), with the repeated image ids of the real copies.
"""

from __future__ import annotations

import random
from typing import Any

from tio_data.demo.llava import _JsonList, inventory
from tio_data.demo.scene import _Ids, _ImageSpec, _random_objects, _side
from tio_data.demo.writers import _Run, demo_writer

CC_SBU_IMAGES = 10
"""Images per unit of scale; each has one caption, one of them a second one."""

CC_SBU_DIR = "cc_sbu_align"
SOURCE = "cc_sbu_align"


def _caption(rng: random.Random, image: _ImageSpec) -> str:
    first = max(image.objects, key=lambda o: o.box.area)
    opening = rng.choice(("The image shows", "This picture depicts", "In this image we see"))
    return (
        f"{opening} {inventory(image)} on a plain background. "
        f"The largest is a {first.category.name} on the {_side(image, first)} side."
    )


def _new_image(run: _Run, rng: random.Random, ids: _Ids) -> _ImageSpec:
    image_id = ids.next()
    width, height = run.image_size(rng, "coco")
    spec = _ImageSpec(
        key=str(image_id),
        rel_path=f"image/{image_id}.jpg",
        width=width,
        height=height,
        objects=_random_objects(rng, width, height, None),
    )
    run.write_image(CC_SBU_DIR, spec)
    return spec


def _bad_entries(
    ids: _Ids, image: _ImageSpec, first: dict[str, str]
) -> list[tuple[str, dict[str, Any]]]:
    missing = ids.next()  # never rendered
    return [
        ("duplicate_record", dict(first)),
        ("image_missing", {"image_id": str(missing), "caption": "The image shows a cup."}),
        ("caption_empty", {"image_id": image.key, "caption": " "}),
        ("record_invalid", {"image_id": image.key, "caption": 42}),
        ("image_id_malformed", {"image_id": "../image/7", "caption": "The image shows a cup."}),
        ("text_has_location_token", {"image_id": image.key, "caption": "a cup at <bin_3>."}),
    ]


@demo_writer("cc_sbu_align", order=5, folders=("cc_sbu_align",))
def write_cc_sbu_align(
    run: _Run, scale: int, bad_records: bool, rejects: list[dict[str, Any]]
) -> dict[str, int]:
    """``filter_cap.json`` and its images; returns good records per ``source/split``::

        cc_sbu_align/filter_cap.json     {"annotations": [{"image_id": "7", "caption": "..."}]},
                                         indented by 2, UTF-8 as is (like the real file)
        cc_sbu_align/image/{image_id}.jpg

    Image ids are small integers written as strings, as in the real file. The captions describe
    the objects drawn in the image (filled rectangles, :mod:`tio_data.demo.scene`). Among the good
    entries, one image per unit of scale has a second, different caption later in the file (the
    copies of ``filter_cap.json`` that repeat an ``image_id``): both are records.

    With ``bad_records``, after the good entries: an identical copy of the first entry
    (``duplicate_record``), an entry whose image does not exist (``image_missing``), an empty
    caption (``caption_empty``), a caption that is not a string (``record_invalid``), a malformed
    image id (``image_id_malformed``) and a caption with a location token
    (``text_has_location_token``).
    """
    rng = random.Random(f"{run.seed}:cc_sbu_align")
    ids = _Ids(rng, rng.randint(1, 20), 6)
    n_records = run.n(f"{SOURCE}/train", (CC_SBU_IMAGES + 1) * scale)
    images = [_new_image(run, rng, ids) for _ in range(n_records - scale)]
    entries = [{"image_id": im.key, "caption": _caption(rng, im)} for im in images]
    for k in range(scale):  # a second caption of an image already captioned
        image = images[(3 + k * CC_SBU_IMAGES) % len(images)]
        entries.append({"image_id": image.key, "caption": _caption(rng, image) + " Again."})
    rel = f"{CC_SBU_DIR}/filter_cap.json"
    out = _JsonList(run.path(rel), indent=2, key="annotations", ensure_ascii=False)
    try:
        for entry in entries:
            out.write(entry)
        counts = {f"{SOURCE}/train": out.count}
        if bad_records:
            for reason, entry in _bad_entries(ids, images[0], entries[0]):
                rejects.append(
                    {
                        "source": SOURCE,
                        "file": rel,
                        "line": None,
                        "row": out.count,
                        "reason": reason,
                    }
                )
                out.write(entry)
    finally:
        out.close()
    return counts
