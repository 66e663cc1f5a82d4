"""The existence question on COCO instances (spec §4, "Existence question"): the rendering,
draws and wording of ``openimages_existence`` (:mod:`tio_data.prompts.detection`), on the
records of the ``coco_instances`` adapter. Negatives name a COCO category absent from the
image (the adapter's vocabulary: the category names of its files); the wording is the
recipe's ``existence`` section."""

from __future__ import annotations

from tio_data.prompts.base import register_task
from tio_data.prompts.detection import OpenImagesExistence


@register_task
class CocoExistence(OpenImagesExistence):
    """Is there a {category}? A COCO category of the image (yes) or an absent one (no)."""

    name = "coco_existence"
