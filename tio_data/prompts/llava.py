"""The LLaVA tasks (spec §4): one task per file of ``LLaVA-Instruct-150K``, rendering a
:class:`~tio_data.core.schema.Conversation` as TiO's prompt code does (``DataPrompt.llava_*``
in ``tio_core/utils/prompt.py`` of ``jxu124/TiO``), each only on the records of its file.
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Mapping
from typing import Any, ClassVar

from tio_data.core.schema import Conversation
from tio_data.errors import TioDataError
from tio_data.prompts.base import (
    Draw,
    Rendering,
    RenderOptions,
    Style,
    TurnTask,
    register_task,
)
from tio_data.prompts.core import make_text_pair, turn_range

ANSWER_INSTRUCTION = "answer the question."


class SubsetMismatchError(TioDataError, ValueError):
    """A LLaVA task given records of another LLaVA file: a recipe mistake."""


class LlavaTask(TurnTask):
    """A task over the conversations of one LLaVA file (``subset``).

    * ``llava_instruct_150k``, ``llava_conversation_58k``: the instruction
      ``answer the question.`` put before the turns, human-first, a random turn from 0: the
      target is the ``turn``-th assistant answer, the context every turn before it;
    * ``llava_complex_reasoning_77k``, ``llava_detail_23k``: the first human turn *is* the
      instruction (TiO passes the flat turns to its builder with no instruction of its own),
      agent-first over the rest, the whole conversation: the target is the last assistant
      turn, the context the turns between (empty for a one-question record, the usual case).

    Each task renders only the records of the file it is named after (``Conversation.subset``).
    A recipe only says which adapter a source uses, not which file, so a task given a source
    that reads another file is refused by :meth:`LlavaTask.source_problem` (for the build to
    call before any work) and, failing that, by the first record it sees: a
    :class:`SubsetMismatchError` stops the build, rather than every record being rejected for a
    reason that is not theirs.
    """

    kind = "conversation"
    styles = (Style(0, "default", 1),)
    subset: ClassVar[str]

    def source_problem(self, options: Mapping[str, Any]) -> str | None:
        """Why this task cannot render a source whose adapter options are ``options``, or
        None: the source must read this task's file (option ``file``)."""
        if options.get("file") == self.subset:
            return None
        return (
            f"task {self.name} renders the records of {self.subset}.json, but the source "
            f"reads option file: {options.get('file')!r}"
        )

    def _check(self, record: Conversation) -> None:
        problem = self.source_problem({"file": record.subset})
        if problem is not None:
            raise SubsetMismatchError(f"source {record.source!r}: {problem}")

    @abstractmethod
    def _utterances(self, record: Conversation) -> tuple[str, tuple[str, ...], bool]:
        """(instruction, utterances after it, human_first) as TiO's builder takes them."""

    def turns(self, record: Conversation, style: int) -> range:
        self._check(record)
        _, utterances, human_first = self._utterances(record)
        min_turn = 0 if human_first else None  # answer tasks draw a turn; the others do not
        return turn_range(len(utterances), human_first=human_first, min_turn=min_turn)

    def render(self, record: Conversation, draw: Draw, options: RenderOptions) -> Rendering:
        self._check(record)
        instruction, utterances, human_first = self._utterances(record)
        src, tgt = make_text_pair(instruction, utterances, human_first=human_first, turn=draw.turn)
        return Rendering(src, tgt, self.style(draw.style), draw.turn)


class _AnswerTask(LlavaTask):
    """``answer the question.``, human-first over every turn, a random turn from 0."""

    def _utterances(self, record: Conversation) -> tuple[str, tuple[str, ...], bool]:
        return ANSWER_INSTRUCTION, tuple(t.text for t in record.turns), True


class _InstructionTask(LlavaTask):
    """The first human turn as the instruction, agent-first, the whole conversation."""

    def _utterances(self, record: Conversation) -> tuple[str, tuple[str, ...], bool]:
        first, *rest = (t.text for t in record.turns)
        return first, tuple(rest), False


@register_task
class LlavaInstruct150k(_AnswerTask):
    name = "llava_instruct_150k"
    subset = "llava_instruct_150k"


@register_task
class LlavaConversation58k(_AnswerTask):
    name = "llava_conversation_58k"
    subset = "conversation_58k"


@register_task
class LlavaComplexReasoning77k(_InstructionTask):
    name = "llava_complex_reasoning_77k"
    subset = "complex_reasoning_77k"


@register_task
class LlavaDetail23k(_InstructionTask):
    name = "llava_detail_23k"
    subset = "detail_23k"
