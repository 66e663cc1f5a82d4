"""What a source declares about itself besides how it is read: the tasks that render it,
the image collections it shows, what the dataset card cites, its row of TiO's table.
Everything that lists sources derives from these, so adding a source touches its
adapter, its demo writer and its tests (``tests/test_source_registry.py`` checks it).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from tio_data.core.paper import PaperRow


@dataclass(frozen=True)
class Reference:
    """What a dataset card says about a dataset a build reads. ``licence`` is what
    ``../shared/spec/sources.md`` states, and it states none: each is "see the source's
    terms" (the corpus inherits every source's terms; read them before using it)."""

    dataset: str
    files: str  # what the adapter reads, as sources.md describes it
    citation: str
    licence: str = "see the source's terms"


@dataclass(frozen=True)
class SourceInfo:
    tasks: tuple[str, ...]  # the tasks that render its records (each renders its kind)
    image_collections: tuple[str, ...]  # core.image_ids.IMAGE_SOURCES its records' ids are in
    references: Mapping[str, Reference]  # the datasets it reads, by name (the first: default)
    paper_rows: Mapping[str, PaperRow]  # recipes/full.yaml source name -> TiO's table row
    cites_images: tuple[Reference, ...] = ()  # image collections cited beside it
    # a recipe source's name or folder -> which of ``references`` it reads (RefCOCO's three)
    dataset_of_name: Mapping[str, str] = field(default_factory=dict)
