"""Caption tasks of caption sources (spec §4): ``cc_sbu_align_caption``, as TiO's
``DataPrompt.cc_sbu_align_caption`` renders it: agent-first over ``[instruction, caption]``
(an empty context, the caption as the target), two instructions of weight 1.
"""

from __future__ import annotations

import random
from typing import ClassVar

from tio_data.core.schema import Caption, VisualDialog
from tio_data.prompts.base import (
    Draw,
    Rendering,
    RenderOptions,
    Style,
    TaskRenderer,
    register_task,
)
from tio_data.prompts.core import make_text_pair


class CaptionTask(TaskRenderer):
    """A caption as the one agent utterance after the style's instruction: ``#context:
    ""``, target the caption (cc_sbu_align's and VisDial's caption tasks; both records
    have a ``caption``). No turn to draw: only the style."""

    instructions: ClassVar[tuple[str, ...]]

    def expand(self, record: Caption | VisualDialog, style: int | None = None) -> list[Draw]:
        return [Draw(s.index, 0) for s in self.candidate_styles(style)]

    def draw(
        self, record: Caption | VisualDialog, rng: random.Random, style: int | None = None
    ) -> Draw:
        return Draw(self.draw_style(rng, style), 0)

    def render(
        self, record: Caption | VisualDialog, draw: Draw, options: RenderOptions
    ) -> Rendering:
        style = self.style(draw.style)
        src, tgt = make_text_pair(
            self.instructions[style.index], [record.caption], human_first=False, turn=0
        )
        return Rendering(src, tgt, style, 0)


@register_task
class CcSbuAlignCaption(CaptionTask):
    name = "cc_sbu_align_caption"
    kind = "caption"
    styles = (Style(0, "show", 1), Style(1, "describe", 1))
    instructions = ("what does the image show?", "describe the image.")
