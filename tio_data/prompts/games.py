"""The interactive-grounding tasks (spec §4): GuessWhat?! and InViG question, answer and
grounding, with their stop-question styles, rendered from a game's flat dialog
(:class:`DialogText`). The dialog-level functions are what the golden and property tests
check against TiO's code.
"""

from __future__ import annotations

import random
from abc import abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

from tio_data.core.boxes import box_to_tokens, region_text
from tio_data.core.schema import GroundingGame, PixelXYXY
from tio_data.prompts.base import (
    Draw,
    Rendering,
    RenderOptions,
    Style,
    TaskRenderer,
    register_task,
)
from tio_data.prompts.core import (
    PAPER_STOP_INSTRUCTION,
    STOP_INSTRUCTION,
    RenderError,
    StopForm,
    make_text_pair,
    target_index,
    turn_range,
)


@dataclass(frozen=True)
class DialogText:
    """What a dialog task renders from: the flat utterances and the target's tokens.

    ``utterances`` is the dialog as the source's TiO preparation gives it (GuessWhat?!:
    ``q1, a1, q2, a2, ...``; InViG: ``request, q1, a1, ...`` without the empty first
    slot). ``region`` is the target box as location tokens.
    """

    utterances: tuple[str, ...]
    region: str


class DialogTask(TaskRenderer):
    """A task over a grounding game's dialog: it chooses a style and a turn."""

    kind = "grounding_game"

    @staticmethod
    def dialog(game: GroundingGame) -> DialogText:
        """The game as the renderer reads it: utterances and the target's tokens."""
        target = game.target
        tokens = box_to_tokens(target.box, game.image.width, game.image.height)
        return DialogText(tuple(u.text for u in game.dialog), tokens)

    @abstractmethod
    def turns(self, dialog: DialogText, style: int) -> range:
        """The turns this style can render for this dialog (TiO's random-turn range)."""

    @abstractmethod
    def render_dialog(
        self, dialog: DialogText, style: int, turn: int, *, stop_form: StopForm = "released"
    ) -> Rendering:
        """The (src, tgt) pair of one style and turn."""

    def expand(self, record: GroundingGame, style: int | None = None) -> list[Draw]:
        return [Draw(s, t) for s, t in expand(self, self.dialog(record), style=style)]

    def draw(self, record: GroundingGame, rng: random.Random, style: int | None = None) -> Draw:
        s, t = draw_style_and_turn(self, self.dialog(record), rng, style=style)
        return Draw(s, t)

    def render(self, record: GroundingGame, draw: Draw, options: RenderOptions) -> Rendering:
        return self.render_dialog(
            self.dialog(record), draw.style, draw.turn, stop_form=options.stop_form
        )

    def target_box(self, record: GroundingGame) -> PixelXYXY:
        return record.target.box

    def _pair(
        self,
        style: int,
        turn: int,
        instruction: str,
        utterances: Sequence[str],
        *,
        human_first: bool,
        region: str | None = None,
    ) -> Rendering:
        src, tgt = make_text_pair(
            instruction, utterances, human_first=human_first, turn=turn, region=region
        )
        return Rendering(src, tgt, self.style(style), turn)


def _stop_instruction(stop_form: StopForm) -> str:
    return STOP_INSTRUCTION if stop_form == "released" else PAPER_STOP_INSTRUCTION


def _with_region(utterances: Sequence[str], region: str) -> tuple[str, ...]:
    # TiO appends f" region: {sbbox}" (leading space, stripped again for the target).
    return (*utterances, " " + region_text(region))


def _check_region_is_target(task: str, n_utterances: int, turn: int, human_first: bool) -> None:
    """Spec §4: with the region appended, the target must be that region (parity)."""
    if target_index(turn, human_first=human_first) != n_utterances:  # d[n] is the region
        raise RenderError(
            "dialog_parity",
            f"{task}: the dialog ends with the wrong speaker, so the target would be an "
            "utterance instead of the region",
        )


def invig_flat(utterances: Sequence[str], *, min_len: int) -> tuple[str, ...]:
    """TiO's InViG trim: drop the last two utterances when the second-to-last has no '?'
    and the list is longer than ``min_len`` (3 for question/answer, 2 for grounding)."""
    if len(utterances) > min_len and "?" not in utterances[-2]:
        return tuple(utterances[:-2])
    return tuple(utterances)


class _QuestionTask(DialogTask):
    instruction: ClassVar[str]
    human_first: ClassVar[bool]

    def _utterances(self, dialog: DialogText) -> tuple[str, ...]:
        return dialog.utterances

    def turns(self, dialog: DialogText, style: int) -> range:
        self.style(style)
        return turn_range(len(self._utterances(dialog)), human_first=self.human_first, min_turn=0)

    def render_dialog(
        self, dialog: DialogText, style: int, turn: int, *, stop_form: StopForm = "released"
    ) -> Rendering:
        utts = self._utterances(dialog)
        if not self.style(style).stop:
            return self._pair(style, turn, self.instruction, utts, human_first=self.human_first)
        r = self._pair(
            style, turn, _stop_instruction(stop_form), utts, human_first=self.human_first
        )
        # Released form: "not yet. {next question}"; paper form: "no" (not the last round).
        tgt = " not yet." + r.tgt_text if stop_form == "released" else " no"
        return Rendering(r.src_text, tgt, r.style, r.turn)


class _GroundingTask(DialogTask):
    instruction: ClassVar[str] = "which region does the context describe?"
    human_first: ClassVar[bool]
    styles = (Style(0, "default", 9), Style(1, "stop", 1, stop=True))

    def _utterances(self, dialog: DialogText) -> tuple[str, ...]:
        return dialog.utterances

    def turns(self, dialog: DialogText, style: int) -> range:
        self.style(style)
        n = len(self._utterances(dialog)) + 1  # + the region
        return turn_range(n, human_first=self.human_first, min_turn=None)

    def render_dialog(
        self, dialog: DialogText, style: int, turn: int, *, stop_form: StopForm = "released"
    ) -> Rendering:
        utts = self._utterances(dialog)
        _check_region_is_target(self.name, len(utts) + 1, turn, self.human_first)
        with_region = _with_region(utts, dialog.region)
        if not self.style(style).stop:
            return self._pair(
                style, turn, self.instruction, with_region, human_first=self.human_first
            )
        r = self._pair(
            style, turn, _stop_instruction(stop_form), with_region, human_first=self.human_first
        )
        # Released form: "sure. region: {box}"; paper form: "yes" (the last round).
        tgt = " sure." + r.tgt_text if stop_form == "released" else " yes"
        return Rendering(r.src_text, tgt, r.style, r.turn)


@register_task
class GuessWhatQuestion(_QuestionTask):
    name = "guesswhat_question"
    instruction = "ask a close-ended question to guess what i want."
    human_first = False
    styles = (Style(0, "default", 9), Style(1, "stop", 1, stop=True))


@register_task
class GuessWhatAnswer(DialogTask):
    name = "guesswhat_answer"
    instruction: ClassVar[str] = "answer the question based on the region with yes or no."
    styles = (Style(0, "default", 1),)

    def turns(self, dialog: DialogText, style: int) -> range:
        self.style(style)
        return turn_range(len(dialog.utterances), human_first=True, min_turn=0)

    def render_dialog(
        self, dialog: DialogText, style: int, turn: int, *, stop_form: StopForm = "released"
    ) -> Rendering:
        return self._pair(
            style, turn, self.instruction, dialog.utterances, human_first=True, region=dialog.region
        )


@register_task
class GuessWhatGrounding(_GroundingTask):
    name = "guesswhat_grounding"
    human_first = False


@register_task
class InvigQuestion(_QuestionTask):
    name = "invig_question"
    instruction = "ask a question to guess what i want."
    human_first = True
    styles = (Style(0, "default", 9), Style(1, "stop", 1, stop=True))

    def _utterances(self, dialog: DialogText) -> tuple[str, ...]:
        return invig_flat(dialog.utterances, min_len=3)


@register_task
class InvigAnswer(DialogTask):
    name = "invig_answer"
    styles = (Style(0, "answer", 9), Style(1, "query", 1))
    _answer = "answer the question based on the region."
    _query = "state your query about the region."

    def turns(self, dialog: DialogText, style: int) -> range:
        utts = invig_flat(dialog.utterances, min_len=3)
        if self.style(style).index == 0:
            return turn_range(len(utts), human_first=False, min_turn=1)
        return turn_range(min(len(utts), 1), human_first=False, min_turn=0)

    def render_dialog(
        self, dialog: DialogText, style: int, turn: int, *, stop_form: StopForm = "released"
    ) -> Rendering:
        utts = invig_flat(dialog.utterances, min_len=3)
        if self.style(style).index == 0:
            # The model plays the human: agent-first, so the human's lines are "agent".
            return self._pair(
                style, turn, self._answer, utts, human_first=False, region=dialog.region
            )
        return self._pair(
            style, turn, self._query, utts[:1], human_first=False, region=dialog.region
        )


@register_task
class InvigGrounding(_GroundingTask):
    name = "invig_grounding"
    human_first = True

    def _utterances(self, dialog: DialogText) -> tuple[str, ...]:
        return invig_flat(dialog.utterances, min_len=2)


def draw_style_and_turn(
    task: DialogTask, dialog: DialogText, rng: random.Random, *, style: int | None = None
) -> tuple[int, int]:
    """TiO's training-time draw, made reproducible by the caller's seeded ``rng``:
    a style by weight (unless fixed), then a turn uniformly from its valid range."""
    if style is None:
        weights = [s.weight for s in task.styles]
        style = rng.choices(range(len(task.styles)), weights=weights)[0]
    turns = task.turns(dialog, style)
    if len(turns) == 0:
        raise RenderError("dialog_too_short", f"{task.name}: the dialog has no valid turn")
    return style, rng.randint(turns.start, turns.stop - 1)


def expand(
    task: DialogTask, dialog: DialogText, *, style: int | None = None
) -> list[tuple[int, int]]:
    """Every valid (style, turn) of a dialog, in order (the recipe's ``draw: expand``)."""
    styles = range(len(task.styles)) if style is None else [style]
    return [(s, t) for s in styles for t in task.turns(dialog, s)]
