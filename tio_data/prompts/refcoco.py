"""The RefCOCO-family tasks (spec §4): describe a region, and find the region an expression
describes, over one of the ref's expressions chosen as TiO's code does.
"""

from __future__ import annotations

import random
from abc import abstractmethod
from typing import ClassVar

from tio_data.core.boxes import box_to_tokens, region_text
from tio_data.core.schema import PixelXYXY, ReferringExpression
from tio_data.prompts.base import (
    Draw,
    Rendering,
    RenderOptions,
    Style,
    TaskRenderer,
    register_task,
)
from tio_data.prompts.core import RenderError, make_text_pair


class _ReferringTask(TaskRenderer):
    """A task over one expression of a referred object; one style, turn 0.

    Both tasks render a :class:`~tio_data.core.schema.ReferringExpression` through one of its
    expressions, chosen as TiO's code does it: ``random.choice(features['captions'])``, uniform over
    the ref's sentences, before the (single) style is drawn. The chosen index is the draw's
    ``choice`` (``Draw(style, 0, choice=(expression_index,))``), so keys say which expression a
    sample holds; ``draw: expand`` emits one draw per expression, in order.

    Turns, as TiO's ``make_text_pair`` gives them (spec §3), always turn 0:

    * ``refcoco_caption``: agent-first over ``[expression]``: ``max_turn = 2 // 2 - 1 = 0``, the
      target is ``d[1]``, the context ``d[1:1]`` is empty (``#context: ""``), and the
      referred box is the ``#region:``.
    * ``refcoco_grounding``: human-first over ``[expression, "region: {box}"]``:
      ``max_turn = (3 - 1) // 2 - 1 = 0``, the target is ``d[2]`` (the region) and the context
      is the one human utterance ``human: {expression}``; no ``#region:``.
    """

    kind = "referring_expression"
    styles = (Style(0, "default", 1),)
    instruction: ClassVar[str]

    def expand(self, record: ReferringExpression, style: int | None = None) -> list[Draw]:
        return [
            Draw(s.index, 0, choice=(i,))
            for s in self.candidate_styles(style)
            for i in range(len(record.expressions))
        ]

    def draw(
        self, record: ReferringExpression, rng: random.Random, style: int | None = None
    ) -> Draw:
        if not record.expressions:
            raise RenderError("expressions_empty", f"{self.name}: the record has no expression")
        index = rng.randrange(len(record.expressions))  # TiO: random.choice(captions)
        return Draw(self.draw_style(rng, style), 0, choice=(index,))

    def render(self, record: ReferringExpression, draw: Draw, options: RenderOptions) -> Rendering:
        style = self.style(draw.style)
        if draw.turn != 0:
            raise RenderError("turn_out_of_range", f"{self.name} has turn 0 only, not {draw.turn}")
        src, tgt = self.text_pair(self.expression(record, draw), self.region(record))
        return Rendering(src, tgt, style, 0)

    @abstractmethod
    def text_pair(self, expression: str, region: str) -> tuple[str, str]:
        """The (src, tgt) of one expression and the region's location tokens."""

    def expression(self, record: ReferringExpression, draw: Draw) -> str:
        if len(draw.choice) != 1 or not 0 <= draw.choice[0] < len(record.expressions):
            raise RenderError(
                "choice_out_of_range",
                f"{self.name}: choice {list(draw.choice)} is not one of the "
                f"{len(record.expressions)} expressions",
            )
        return record.expressions[draw.choice[0]]

    @staticmethod
    def region(record: ReferringExpression) -> str:
        """The referred box as location tokens (pixel xyxy on the stored image)."""
        return box_to_tokens(record.box, record.image.width, record.image.height)

    def target_box(self, record: ReferringExpression) -> PixelXYXY:
        return record.box


@register_task
class RefcocoCaption(_ReferringTask):
    name = "refcoco_caption"
    instruction = "describe the region briefly."

    def text_pair(self, expression: str, region: str) -> tuple[str, str]:
        return make_text_pair(
            self.instruction, [expression], human_first=False, turn=0, region=region
        )


@register_task
class RefcocoGrounding(_ReferringTask):
    name = "refcoco_grounding"
    instruction = "which region does the following text describe?"

    def text_pair(self, expression: str, region: str) -> tuple[str, str]:
        return make_text_pair(
            self.instruction, [expression, region_text(region)], human_first=True, turn=0
        )
