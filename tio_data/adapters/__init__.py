"""Adapters by name: ``get_adapter("guesswhat")``. Adding a source is adding a module here:
what it declares (:class:`~tio_data.adapters.source_info.SourceInfo`) is all that the
recipe check, the dataset card and the paper table know about it."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from tio_data.config.recipe import Recipe, RecipeError, TaskEntry, load_recipe
from tio_data.core.paper import PaperRow
from tio_data.errors import UnknownNameError

if TYPE_CHECKING:
    from tio_data.adapters.base import Adapter
    from tio_data.adapters.source_info import Reference

ADAPTERS: dict[str, type[Adapter]] = {}


def register(cls: type[Adapter]) -> type[Adapter]:
    """Class decorator: make an adapter available to recipes under ``cls.name``."""
    if cls.name in ADAPTERS:
        raise ValueError(f"adapter {cls.name!r} is registered twice")
    ADAPTERS[cls.name] = cls
    return cls


def get_adapter(name: str) -> type[Adapter]:
    """The adapter class of a name; the error lists the known names."""
    try:
        return ADAPTERS[name]
    except KeyError:
        known = ", ".join(sorted(ADAPTERS)) or "(none)"
        raise UnknownNameError(f"unknown adapter {name!r}; known adapters: {known}") from None


def tasks_of(adapter: str) -> tuple[str, ...]:
    """The tasks that render the records of ``adapter`` (what its module declares)."""
    return get_adapter(adapter).info.tasks


def load_checked_recipe(
    path: Path,
    *,
    seed: int | None = None,
    unknown_evaluation_images: Literal["error", "warn"] | None = None,
) -> Recipe:
    """:func:`~tio_data.config.recipe.load_recipe`, then every source's adapter known and
    every task one its source's adapter declares: the one check that a task fits a
    source, before anything is read. A :class:`RecipeError` naming the file."""
    recipe = load_recipe(path, seed=seed, unknown_evaluation_images=unknown_evaluation_images)
    for split, spec in sorted(recipe.splits.items()):
        for entry in spec.tasks:
            problem = _task_problem(recipe, split, entry)
            if problem is not None:
                raise RecipeError(f"recipe {path}: {problem}")
    return recipe


def _task_problem(recipe: Recipe, split: str, entry: TaskEntry) -> str | None:
    adapter = recipe.sources[entry.source].adapter
    if adapter not in ADAPTERS:
        known = ", ".join(sorted(ADAPTERS))
        return f"sources.{entry.source}: unknown adapter {adapter!r}; known adapters: {known}"
    fitting = tasks_of(adapter)
    if entry.task in fitting:
        return None
    renders = sorted(a for a, cls in ADAPTERS.items() if entry.task in cls.info.tasks)
    return (
        f"splits.{split}: task {entry.task} cannot render source {entry.source!r} "
        f"(adapter {adapter!r}; {entry.task} renders {', '.join(renders)}); "
        f"tasks for adapter {adapter!r}: {', '.join(sorted(fitting))}"
    )


def paper_table() -> dict[str, PaperRow]:
    """TiO's table (spec §5), by the source names of ``recipes/full.yaml``."""
    return {k: row for cls in ADAPTERS.values() for k, row in cls.info.paper_rows.items()}


def paper_key(source: str, adapter: str) -> str | None:
    """Which row of the paper's table a recipe source belongs to (the four LLaVA files
    are one row), or None."""
    table = paper_table()
    if source in table:
        return source
    return adapter if adapter in table else None


def source_reference(name: str, spec: dict[str, Any]) -> Reference | None:
    """What the dataset card cites for a recipe source (None: an adapter not registered
    here). A source whose adapter reads several datasets (RefCOCO's three) is the one its
    name or folder names, else the adapter's first."""
    cls = ADAPTERS.get(spec["adapter"])
    if cls is None:
        return None
    info = cls.info
    for word in (name.lower(), Path(spec["path"]).name.lower()):
        if word in info.dataset_of_name:
            return info.references[info.dataset_of_name[word]]
    return next(iter(info.references.values()))


def images_cited(adapter: str) -> tuple[Reference, ...]:
    """The image collections the card cites beside a source of ``adapter``."""
    cls = ADAPTERS.get(adapter)
    return cls.info.cites_images if cls is not None else ()


def _import_adapters() -> None:
    """Import every module of this package (sorted): each registers its adapters, so
    adding a source is adding a module, with no list to keep in sync."""
    import importlib
    import pkgutil

    for module in sorted(m.name for m in pkgutil.iter_modules(__path__)):
        if module not in ("base", "source_info", "image_collections"):
            importlib.import_module(f"{__name__}.{module}")


_import_adapters()
