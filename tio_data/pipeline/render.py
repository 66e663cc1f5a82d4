"""From a record and a planned draw to a sample: the one place the pipeline calls the task
renderers, used by the scan (can every task of the record's split render it? which draws
does ``draw: expand`` enumerate?) and by the write stage. A draw is seeded per record and
repetition, so it does not depend on any other record.
"""

from __future__ import annotations

import json
import random
from typing import Any

from tio_data.config.recipe import Recipe
from tio_data.core.boxes import box_to_tokens, scale_box
from tio_data.core.schema import (
    SCHEMA_VERSION,
    Record,
    Sample,
    SampleImage,
    SampleTarget,
    safe_key_part,
)
from tio_data.pipeline.hashing import hash64
from tio_data.prompts import Draw, RenderError, RenderOptions, TaskRenderer

# A draw as the scan and plan tables carry it: [style, turn, [choice...]].
DrawJson = list[Any]


def unrenderable(record: Record, task: TaskRenderer, style: int | None) -> str | None:
    """Why ``task`` cannot render ``record`` under the styles it may draw, or None."""
    missing = task.unrenderable_styles(record, style)
    if not missing:
        return None
    names = ", ".join(s.name for s in missing)
    return f"{task.name}: style(s) {names} have nothing to render for this record"


def expansions(record: Record, task: TaskRenderer, style: int | None) -> list[DrawJson]:
    """Every draw ``draw: expand`` emits for ``record``, in the task's order."""
    return [[d.style, d.turn, list(d.choice)] for d in task.expand(record, style)]


def encode_choice(choice: tuple[int, ...] | list[int]) -> str:
    """A draw's choice in a plan column ("" when none)."""
    return json.dumps(list(choice), separators=(",", ":")) if choice else ""


def decode_choice(text: str) -> tuple[int, ...]:
    return tuple(json.loads(text)) if text else ()


def sample_key(task: str, record: Record, draw: Draw) -> str:
    """``{task}_{split}_{record id}_{draw}``, e.g. ``invig_answer_train_255_s0t1``
    (:meth:`Draw.key_suffix`: style, turn, then choice and repetition when used).

    The source name is prefixed when the task does not already name it (two recipe
    sources read by one adapter; a task named like its source, as each LLaVA file is,
    names it), so keys are unique within a build."""
    key = f"{task}_{safe_key_part(record.split)}_{safe_key_part(record.record_id)}"
    key += f"_{draw.key_suffix()}"
    named = task == record.source or task.startswith(f"{record.source}_")
    return key if named else f"{safe_key_part(record.source)}_{key}"


def draw_for(
    recipe: Recipe,
    split: str,
    task: TaskRenderer,
    record: Record,
    *,
    style: int,
    turn: int,
    choice: tuple[int, ...],
    repeat: int,
    epoch: int = 0,
) -> Draw:
    """The planned draw if the plan enumerated it (``turn >= 0``), else the seeded
    training-time draw (``style < 0``: drawn too, else fixed by the recipe); each
    repetition and each epoch draws on its own."""
    if turn >= 0:
        return Draw(style, turn, repeat, choice, epoch)
    parts: tuple[object, ...] = (recipe.seed, "render", split, record.source, task.name, record.uid)
    if repeat:
        parts += (repeat,)
    if epoch:
        parts += ("epoch", epoch)
    rng = random.Random(hash64(*parts))
    d = task.draw(record, rng, None if style < 0 else style)
    return Draw(d.style, d.turn, repeat, d.choice, epoch)


def render_sample(
    recipe: Recipe,
    split: str,
    task: TaskRenderer,
    record: Record,
    draw: Draw,
    image: SampleImage,
    options: RenderOptions,
    *,
    weight: float = 1.0,
) -> Sample:
    """One sample; :class:`RenderError` if the task cannot render this draw. ``weight``
    is the draw's probability for an expanded draw (1 for a random one)."""
    r = task.render(record, draw, options)
    box = task.target_box(record)
    target = None
    if box is not None:
        size = (record.image.width, record.image.height)  # the record's frame (oriented)
        tokens = box_to_tokens(box, *size)  # normalized: the same whatever the stored size
        stored = scale_box(box, size, (image.width, image.height))  # the stored image's pixels
        target = SampleTarget(box=stored, tokens=tokens)
    return Sample(
        schema_version=SCHEMA_VERSION,
        key=sample_key(task.name, record, draw),
        source=record.source,
        split=split,
        task=task.name,
        style=r.style.name,
        style_index=r.style.index,
        turn=r.turn,
        repeat=draw.repeat,
        epoch=draw.epoch,
        weight=weight,
        src_text=r.src_text,
        tgt_text=r.tgt_text,
        image=image,
        target=target,
        tokens=None,  # counted per shard by the write stage (tio_data.core.token_lengths)
        dialog=record.utterances(),
        provenance=record.provenance,
        record_id=record.record_id,
        recipe=recipe.name,
    )


__all__ = [
    "Draw",
    "RenderError",
    "decode_choice",
    "draw_for",
    "encode_choice",
    "expansions",
    "render_sample",
    "sample_key",
    "unrenderable",
]
