"""The VisDial tasks (spec §4): ask the next question, answer the question, caption. They
render a :class:`~tio_data.core.schema.VisualDialog` exactly as TiO's released prompt code
does (``DataPrompt.visdial_*`` in ``tio_core/utils/prompt.py`` of ``jxu124/TiO``), not as
an older converter in its history did.
"""

from __future__ import annotations

from typing import ClassVar

from tio_data.core.schema import VisualDialog
from tio_data.prompts.base import (
    Draw,
    Rendering,
    RenderOptions,
    Style,
    TurnTask,
    register_task,
)
from tio_data.prompts.captions import CaptionTask
from tio_data.prompts.core import make_text_pair, turn_range


def visdial_utterances(record: VisualDialog) -> tuple[str, ...]:
    """TiO's flat VisDial dialog: ``q1?, a1., q2?, a2., ...`` (an unanswered last round
    gives its question only)."""
    out: list[str] = []
    for r in record.rounds:
        out.append(r.question + "?")
        if r.answer is not None:
            out.append(r.answer + ".")
    return tuple(out)


class _DialogTurnTask(TurnTask):
    """One instruction over the flat dialog, the turn drawn from ``[0, max_turn]``.

    * the flat list is ``[q + "?", a + "."]`` for every round (:func:`visdial_utterances`):
      the texts as the file has them (no strip, so a question stored as ``"what time of day
      is "`` becomes ``"what time of day is ?"``, as in TiO), the caption not included;
    * ``visdial_question`` is agent-first over it with a random turn from 0 (the model asks),
      ``visdial_answer`` human-first with a random turn from 0 (the model answers);
    * ``visdial_caption`` has two styles of weight 1 and an empty context.

    That code read the hub copy ``jxu124/visdial`` (``image``, ``caption``, ``dialog`` as
    question/answer pairs; config ``training.yml``: ``visdial_question 1, visdial_answer 1,
    visdial_caption 0.2``). An older converter in TiO's history (``utils/convert_datasets.py``)
    capitalized the texts, added a caption sentence and dropped the last round; it is not what
    the released prompts render, and is not followed.

    TiO trained on the train split only, where every round has an answer. The last round of a
    test dialog has none (``answer=None``): its question is kept, without an answer after it,
    so ``visdial_question`` may end on it and ``visdial_answer`` never targets it (human-first,
    the turn range stops at the last answer). TiO's own code would fail on such a round
    (``None + '.'``); this is the reading that keeps its turn arithmetic unchanged.
    """

    kind = "visual_dialog"
    styles = (Style(0, "default", 1),)
    instruction: ClassVar[str]
    human_first: ClassVar[bool]

    def turns(self, record: VisualDialog, style: int) -> range:
        n = len(visdial_utterances(record))
        return turn_range(n, human_first=self.human_first, min_turn=0)

    def render(self, record: VisualDialog, draw: Draw, options: RenderOptions) -> Rendering:
        src, tgt = make_text_pair(
            self.instruction,
            visdial_utterances(record),
            human_first=self.human_first,
            turn=draw.turn,
        )
        return Rendering(src, tgt, self.style(draw.style), draw.turn)


@register_task
class VisDialQuestion(_DialogTurnTask):
    name = "visdial_question"
    instruction = "ask a question based on the image."
    human_first = False


@register_task
class VisDialAnswer(_DialogTurnTask):
    name = "visdial_answer"
    instruction = "answer the question."
    human_first = True


@register_task
class VisDialCaption(CaptionTask):
    name = "visdial_caption"
    kind = "visual_dialog"
    styles = (Style(0, "show", 1), Style(1, "describe", 1))
    instructions = ("what does the image show?", "describe the image briefly.")
