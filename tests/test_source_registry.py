"""A source registers everything about itself where it is read (its adapter module) and
where its demo tree is written (its demo writer): this fails when a registered source
lacks any part, so adding a source cannot silently skip one."""

from __future__ import annotations

import pytest

from tio_data.adapters import ADAPTERS, paper_table, tasks_of
from tio_data.core.image_ids import IMAGE_SOURCES
from tio_data.demo import SOURCES as DEMO_SOURCES
from tio_data.prompts import TASKS, get_task


@pytest.mark.parametrize("name", sorted(ADAPTERS))
def test_a_registered_source_declares_every_part(name: str) -> None:
    cls = ADAPTERS[name]
    info = cls.info
    assert info.tasks, f"{name}: no task renders it"
    for task in info.tasks:
        assert get_task(task).kind == cls.kind, f"{name}: {task} renders another kind"
    assert info.image_collections, f"{name}: no image collection"
    assert set(info.image_collections) <= set(IMAGE_SOURCES), f"{name}: unknown collection"
    assert info.references, f"{name}: nothing for the dataset card to cite"
    for ref in info.references.values():
        assert ref.dataset and ref.files and ref.citation and ref.licence
    assert set(info.dataset_of_name.values()) <= set(info.references)
    assert name in DEMO_SOURCES, f"{name}: no demo writer (tio_data.demo.writers.demo_writer)"


def test_every_task_renders_exactly_one_source() -> None:
    owners = {t: [a for a in ADAPTERS if t in tasks_of(a)] for t in TASKS}
    assert {t: o for t, o in owners.items() if len(o) != 1} == {}


def test_the_paper_table_is_the_adapters_rows() -> None:
    """Every row of TiO's table (spec §5) is declared by one adapter, the nine sources of
    recipes/full.yaml; coco_instances is not in TiO's mixture."""
    table = paper_table()
    assert sorted(table) == [
        "cc_sbu_align",
        "guesswhat",
        "invig",
        "llava",
        "openimages",
        "refcoco",
        "refcocog",
        "refcocoplus",
        "visdial",
    ]
    assert (table["guesswhat"].images, table["guesswhat"].samples) == (40_100, 68_700)
    assert not ADAPTERS["coco_instances"].info.paper_rows
