"""The prompt renderer: TiO's prompt language (spec §2-§4), in one place. Every instruction
string TiO was trained on lives in this package and nowhere else; adapters hand over
records, never prompt text. :mod:`.core` is TiO's string builder, :mod:`.base` the task
contract and registry, and each other module a family of tasks, registered on import.
"""

from __future__ import annotations

# Task modules register themselves on import; keep this list sorted.
from tio_data.prompts import games  # noqa: F401
from tio_data.prompts.base import (
    TASKS,
    Draw,
    Rendering,
    RenderOptions,
    Style,
    TaskRenderer,
    get_task,
    register_task,
)
from tio_data.prompts.core import (
    PAPER_STOP_INSTRUCTION,
    STOP_INSTRUCTION,
    RenderError,
    StopForm,
    make_src_text,
    make_text_pair,
    max_turn,
    target_index,
    turn_range,
)
from tio_data.prompts.games import (
    DialogTask,
    DialogText,
    draw_style_and_turn,
    expand,
    invig_flat,
)


def _import_tasks() -> None:
    """Import every task module of this package (sorted): each registers its tasks, so
    adding a family of tasks is adding a module, with no list to keep in sync."""
    import importlib
    import pkgutil

    for module in sorted(m.name for m in pkgutil.iter_modules(__path__)):
        if module not in ("base", "core"):
            importlib.import_module(f"{__name__}.{module}")


_import_tasks()

__all__ = [
    "PAPER_STOP_INSTRUCTION",
    "STOP_INSTRUCTION",
    "TASKS",
    "DialogTask",
    "DialogText",
    "Draw",
    "RenderError",
    "RenderOptions",
    "Rendering",
    "StopForm",
    "Style",
    "TaskRenderer",
    "draw_style_and_turn",
    "expand",
    "get_task",
    "invig_flat",
    "make_src_text",
    "make_text_pair",
    "max_turn",
    "register_task",
    "target_index",
    "turn_range",
]
