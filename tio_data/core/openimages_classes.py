"""TiO's OpenImages category names: the 601 display names of the official boxable class list
(``class-descriptions-boxable.csv`` of V5, which V6 uses too), with their label ids.

Why here: TiO draws the absent category of ``openimages_detection`` from a fixed set of
names (``known_cates`` in TiO's ``prompt.py``), whatever class list its data came with. That
set is exactly the list's display names (checked name for name against TiO's code and the
official file, whose sha256 the test pins), so a sample is reproducible by TiO's code only
if its absent category is one of them. The names are facts of OpenImages' class list, kept
as package data (``openimages_boxable.csv``, written by ``scripts/make_openimages_names.py``
from the official file); the label ids let a source whose class list words a class
differently (V7's disambiguated names) be matched class for class.
"""

from __future__ import annotations

import csv
import functools
import io
from collections.abc import Mapping
from importlib import resources
from types import MappingProxyType

DATA_FILE = "openimages_boxable.csv"


@functools.cache
def tio_classes() -> Mapping[str, str]:
    """Label id -> display name of TiO's 601 boxable classes, in the official file's order."""
    text = resources.files(__package__).joinpath(DATA_FILE).read_text(encoding="utf-8")
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or rows[0] != ["LabelName", "DisplayName"]:  # pragma: no cover - package data
        raise RuntimeError(f"{DATA_FILE}: not a LabelName,DisplayName table")
    return MappingProxyType({label: name for label, name in rows[1:]})


@functools.cache
def tio_names() -> tuple[str, ...]:
    """TiO's 601 names, sorted: the absent categories TiO draws from (minus an image's)."""
    return tuple(sorted(tio_classes().values()))
