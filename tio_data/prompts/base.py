"""The task contract and the task registry. A task renders one kind of record (``kind``);
which sources it renders is the adapters' to say (``SourceInfo.tasks``). A renderer is a
pure function of ``(record, draw, options)``: no randomness of its own, no I/O, so a
sample is fixed by its seeded draw.
"""

from __future__ import annotations

import random
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

from tio_data.core.schema import PixelXYXY, RecordKind
from tio_data.errors import UnknownNameError
from tio_data.prompts.core import RenderError, StopForm


@dataclass(frozen=True)
class Style:
    """One alternative rendering of a task; ``weight`` is its share of TiO's draw."""

    index: int
    name: str
    weight: int
    stop: bool = False


@dataclass(frozen=True)
class Draw:
    """What one sample of a (record, task) is: its style, its turn (0 for tasks without
    turns), the repetition of the record (``p > 1``), and ``choice``: whatever else the
    task drew, as integers (the index of a referring expression; a detection's category,
    count and boxes). Keys encode every part (:meth:`key_suffix`), so they are injective."""

    style: int
    turn: int = 0
    repeat: int = 0
    choice: tuple[int, ...] = ()
    epoch: int = 0

    def key_suffix(self) -> str:
        """``s{style}t{turn}[c{i-j-...}][r{repeat}][e{epoch}]``: the parts written only when
        used, so keys of records without choices, repetitions or epochs do not move."""
        suffix = f"s{self.style}t{self.turn}"
        if self.choice:
            suffix += "c" + "-".join(str(c) for c in self.choice)
        if self.repeat:
            suffix += f"r{self.repeat}"
        if self.epoch:
            suffix += f"e{self.epoch}"
        return suffix


@dataclass(frozen=True)
class RenderOptions:
    """Recipe options a renderer reads: the stop-question form, and per source the
    vocabulary a task may draw absent categories from (for OpenImages, TiO's 601 boxable
    names by default) and the aliases of the source's categories in that vocabulary (a
    record category -> the vocabulary's name of the same class, where they differ: V7's
    ``Ball (Object)`` is TiO's ``Ball``), so that an absent category is never the image's
    own class under another name."""

    stop_form: StopForm = "released"
    vocabularies: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    category_aliases: Mapping[str, Mapping[str, str]] = field(default_factory=dict)
    extra: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Rendering:
    src_text: str
    tgt_text: str
    style: Style
    turn: int


class TaskRenderer(ABC):
    """One task of spec §4. Subclasses declare their kind and styles. For a record a task can:

    * :meth:`TaskRenderer.draw` TiO's training-time choice (style by weight, then whatever
      the style draws: a turn, an expression, a category and its count) from a seeded
      generator the caller makes;
    * :meth:`TaskRenderer.expand` every valid choice (the recipe's ``draw: expand``);
    * :meth:`TaskRenderer.render` the (source, target) text of one :class:`Draw`.

    A renderer is a pure function of ``(record, draw, options)``: no randomness of its own,
    no I/O.
    """

    name: ClassVar[str]
    kind: ClassVar[RecordKind]
    styles: ClassVar[tuple[Style, ...]]

    def style(self, index: int) -> Style:
        if not 0 <= index < len(self.styles):
            raise ValueError(f"{self.name} has styles 0..{len(self.styles) - 1}, not {index}")
        return self.styles[index]

    def candidate_styles(self, style: int | None) -> tuple[Style, ...]:
        """The styles a draw may pick: ``style`` if fixed, else every style with weight."""
        if style is not None:
            return (self.style(style),)
        return tuple(s for s in self.styles if s.weight > 0)

    def draw_style(self, rng: random.Random, style: int | None) -> int:
        """TiO's style draw: by weight, unless the recipe fixes it."""
        if style is not None:
            return style
        weights = [s.weight for s in self.styles]
        return rng.choices(range(len(self.styles)), weights=weights)[0]

    @abstractmethod
    def expand(self, record: Any, style: int | None = None) -> list[Draw]:
        """Every valid draw of ``record``, in a fixed order (``draw: expand``)."""

    @abstractmethod
    def draw(self, record: Any, rng: random.Random, style: int | None = None) -> Draw:
        """TiO's training-time draw, reproducible through the caller's seeded ``rng``.
        Raises :class:`RenderError` when the drawn style has nothing to render."""

    @abstractmethod
    def render(self, record: Any, draw: Draw, options: RenderOptions) -> Rendering:
        """The (src, tgt) pair of one draw."""

    def unrenderable_styles(self, record: Any, style: int | None = None) -> list[Style]:
        """The styles a draw may pick that have nothing to render for this record: the
        scan rejects such a record before the plan counts on its samples."""
        drawn = {d.style for d in self.expand(record, style)}
        return [s for s in self.candidate_styles(style) if s.index not in drawn]

    def probability(self, record: Any, draw: Draw, style: int | None = None) -> float:
        """The probability that :meth:`draw` gives ``draw`` (its style, turn and choice):
        the style's share of the weights (1 when the recipe fixes the style) times a
        uniform choice among that style's expanded draws. A task whose draw is not
        uniform within a style overrides this. With ``draw: expand`` every sample carries
        it as ``weight``, so a weighted sampler reproduces TiO's training distribution."""
        styles = self.candidate_styles(style)
        if draw.style not in {s.index for s in styles}:
            return 0.0
        total = sum(s.weight for s in styles) if style is None else 1
        share = 1.0 if style is not None else self.style(draw.style).weight / total
        same = [d for d in self.expand(record, draw.style) if d.style == draw.style]
        key = (draw.turn, draw.choice)
        if key not in {(d.turn, d.choice) for d in same}:
            return 0.0
        return share / len(same)

    def source_problem(self, options: Mapping[str, Any]) -> str | None:
        """Why this task cannot render a source whose adapter options are ``options``
        (e.g. a LLaVA task given another LLaVA file), or None; the build checks it
        before any work."""
        return None

    def target_box(self, record: Any) -> PixelXYXY | None:
        """The box the sample's ``target`` holds (pixel xyxy), or None."""
        return None


class TurnTask(TaskRenderer):
    """A task that draws a style, then a turn uniformly from the style's valid turns
    (TiO's random turn): VisDial's and LLaVA's dialog tasks. Subclasses give the turns
    and render one."""

    @abstractmethod
    def turns(self, record: Any, style: int) -> range:
        """The valid turns of ``record`` for ``style`` (empty: nothing to render)."""

    def expand(self, record: Any, style: int | None = None) -> list[Draw]:
        return [
            Draw(s.index, t)
            for s in self.candidate_styles(style)
            for t in self.turns(record, s.index)
        ]

    def draw(self, record: Any, rng: random.Random, style: int | None = None) -> Draw:
        s = self.draw_style(rng, style)
        turns = self.turns(record, s)
        if len(turns) == 0:
            raise RenderError("dialog_too_short", f"{self.name}: the record has no valid turn")
        return Draw(s, rng.randint(turns.start, turns.stop - 1))


TASKS: dict[str, TaskRenderer] = {}


def register_task(cls: type[TaskRenderer]) -> type[TaskRenderer]:
    """Class decorator: make a task available to recipes under ``cls.name``."""
    if cls.name in TASKS:
        raise ValueError(f"task {cls.name!r} is registered twice")
    TASKS[cls.name] = cls()
    return cls


def get_task(name: str) -> TaskRenderer:
    """The renderer of a task name; the error lists the known names."""
    try:
        return TASKS[name]
    except KeyError:
        raise UnknownNameError(
            f"unknown task {name!r}; known tasks: {', '.join(sorted(TASKS))}"
        ) from None


__all__ = [
    "TASKS",
    "Draw",
    "RenderError",
    "RenderOptions",
    "Rendering",
    "Style",
    "TaskRenderer",
    "TurnTask",
    "get_task",
    "register_task",
]
