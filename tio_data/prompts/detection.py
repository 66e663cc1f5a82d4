"""The OpenImages tasks (spec §4): TiO's five detection styles, and the existence question.
Both render a :class:`~tio_data.core.schema.Detection` (every box of an image with its
category) through :class:`DetectionView`, in TiO's order, so that the prompts are TiO's.
"""

from __future__ import annotations

import hashlib
import random
import string
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from tio_data.core.boxes import box_to_tokens, pixel_to_normalized, region_text
from tio_data.core.schema import Detection
from tio_data.prompts.articles import indefinite_article
from tio_data.prompts.base import (
    Draw,
    Rendering,
    RenderOptions,
    Style,
    TaskRenderer,
    register_task,
)
from tio_data.prompts.core import RenderError, make_text_pair

TICKETS = 1 << 32  # a draw's absent-category ticket is in 0 .. TICKETS - 1
EXISTENCE_DEFAULTS: Mapping[str, str] = {
    "question": "is there {article} {category}?",
    "yes": "yes.",
    "no": "no.",
}
TEMPLATE_FIELDS = frozenset({"category", "article"})  # "article": "a" or "an" (articles.py)


@dataclass(frozen=True)
class DetectionView:
    """What the OpenImages tasks render from: the record's distinct categories, sorted, and
    per category its boxes as location tokens, sorted by TiO's key ``x1 * 100 + y1`` on
    normalized coordinates (TiO's last OpenImages code sorts the normalized boxes of its
    records; ties keep the record's order)."""

    categories: tuple[str, ...]  # distinct display names, sorted
    regions: tuple[tuple[str, ...], ...]  # per category: its boxes' tokens, in TiO's order


def detection_view(record: Detection) -> DetectionView:
    w, h = record.image.width, record.image.height
    by_category: dict[str, list[tuple[float, int, str]]] = {}
    for i, obj in enumerate(record.objects):
        if obj.category is None:  # pragma: no cover - the adapter sets every category
            raise RenderError("record_invalid", f"object {obj.id} has no category")
        x1, y1, _, _ = pixel_to_normalized(obj.box, w, h)
        tokens = box_to_tokens(obj.box, w, h)
        by_category.setdefault(obj.category, []).append((x1 * 100 + y1, i, tokens))
    categories = tuple(sorted(by_category))
    regions = tuple(tuple(t for _, _, t in sorted(by_category[c])) for c in categories)
    return DetectionView(categories, regions)


def category_counts(record: Detection) -> tuple[int, ...]:
    """The number of boxes of each distinct category, in the sorted order of
    :func:`detection_view` (without computing any box's tokens)."""
    counts: dict[str, int] = {}
    for obj in record.objects:
        if obj.category is None:  # pragma: no cover - the adapter sets every category
            raise RenderError("record_invalid", f"object {obj.id} has no category")
        counts[obj.category] = counts.get(obj.category, 0) + 1
    return tuple(counts[c] for c in sorted(counts))


# The most integers one record's ``draw: expand`` may hold in its choices: any_k lists
# k boxes for every k up to a category's count n, n(n+1)/2 integers, so a category of
# 1,000 boxes needs 500,500. TiO draws one k per sample (no enumeration, no bound); a record
# over this is rejected (``record_too_large``) by the scan, never built.
MAX_EXPANDED_INTS = 1 << 20


def _style_draws(style: int, nums: Sequence[int]) -> int:
    """How many draws :meth:`OpenImagesDetection.expand` gives ``style``."""
    return (sum(nums), 4 * len(nums), len(nums), len(nums), 1)[style]


def _style_ints(style: int, nums: Sequence[int]) -> int:
    """How many integers the choices of those draws hold."""
    if style == 0:
        return sum(n * (n + 1) // 2 + 2 * n for n in nums)
    return (0, 8 * len(nums), len(nums), len(nums), 1)[style]


def _is_expanded(record: Detection, draw: Draw, nums: Sequence[int]) -> bool:
    """Whether ``draw`` is one of :meth:`OpenImagesDetection.expand`'s (turn aside)."""
    choice = draw.choice
    if draw.style == 4:
        return choice == (uid_ticket(record, "absent"),)
    if not choice or not 0 <= choice[0] < len(nums):
        return False
    num = nums[choice[0]]
    if draw.style == 0:
        k = choice[1] if len(choice) > 1 else 0
        return 1 <= k <= num and choice[2:] == tuple(range(k))
    if draw.style == 1:
        return len(choice) == 2 and num + 1 <= choice[1] <= num + 4
    return len(choice) == 1


def spoken(category: str) -> str:
    """A category name as TiO writes it in a prompt: ``/`` becomes `` or ``."""
    return category.replace("/", " or ")


def absent_category(
    record: Detection, view: DetectionView, ticket: int, options: RenderOptions
) -> str:
    """The vocabulary category a ticket names among those absent from the record.

    Absent categories come from the source's vocabulary (the boxable display names,
    ``RenderOptions.vocabularies[source]``), which only ``render`` receives: a draw cannot name
    one by its index. A draw therefore carries a 32-bit *ticket* ``t``, and the absent category
    is ``absent[t * len(absent) >> 32]`` of the vocabulary minus the record's categories, in
    vocabulary order: uniform up to ``len(absent) / 2**32`` (about 1e-7), fixed by the draw, and
    the same on every run. (If ``draw``/``expand`` received the vocabulary, the choice could hold
    the index itself.)
    """
    vocabulary = options.vocabularies.get(record.source)
    if vocabulary is None:
        raise RenderError(
            "vocabulary_missing",
            f"no category vocabulary for source {record.source!r} (its adapter has none)",
        )
    aliases = options.category_aliases.get(record.source, {})
    present = set(view.categories) | {aliases[c] for c in view.categories if c in aliases}
    absent = [name for name in vocabulary if name not in present]
    if not absent:
        raise RenderError("no_absent_category", "every vocabulary category is in the image")
    if not 0 <= ticket < TICKETS:
        raise RenderError("draw_invalid", f"ticket {ticket} is outside 0..{TICKETS - 1}")
    return absent[ticket * len(absent) >> 32]


def uid_ticket(record: Detection, salt: str) -> int:
    """A ticket fixed by the record (for ``expand``), independent of any seed."""
    digest = hashlib.blake2b(f"{record.uid}:{salt}".encode(), digest_size=4).digest()
    return int.from_bytes(digest, "big")


def _category(view: DetectionView, draw: Draw) -> int:
    if not draw.choice or not 0 <= draw.choice[0] < len(view.categories):
        raise RenderError("draw_invalid", f"choice {draw.choice} names no category of the record")
    return draw.choice[0]


def _one_turn(task: TaskRenderer, draw: Draw, instruction: str, target: str) -> Rendering:
    """TiO's ``make_text_pair([instruction, target])``: agent-first, empty context."""
    src, tgt = make_text_pair(instruction, [target], human_first=False)
    return Rendering(src, tgt, task.style(draw.style), 0)


def _listed(head: str, regions: Sequence[str]) -> str:
    return head + "\n" + "\n".join(f"- {region_text(r)}" for r in regions)


@register_task
class OpenImagesDetection(TaskRenderer):
    """TiO's ``openimages_detection``: five styles over one category of the image.

    Choices (``Draw.choice``), per style of ``openimages_detection``:

    =====  ===========  ===================================  =================================
    style  name         choice                               TiO
    =====  ===========  ===================================  =================================
    0      any_k        ``(c, k, i_1, ..., i_k)``            k uniform in 1..num, boxes drawn
                                                             with replacement, in draw order
    1      any_more     ``(c, m)``                           m uniform in num+1..num+4
    2      where        ``(c,)``
    3      how_many     ``(c,)``
    4      absent       ``(ticket,)``
    =====  ===========  ===================================  =================================

    ``c`` is the index of the category in the record's sorted distinct categories (TiO draws it
    uniformly among them), ``i_j`` index the category's sorted boxes.

    ``expand`` (every valid draw, at most :data:`MAX_EXPANDED_INTS` integers of choices): per
    category, style 0 for every k in 1..num with the first k sorted boxes (drawing the same box
    twice is a training-time accident, not a distinct answer), style 1 for every m in
    num+1..num+4, styles 2 and 3 once; style 4 once, with a ticket derived from the record's
    uid. ``openimages_existence`` expands to one positive per category and as many negatives,
    whose tickets are spread evenly so that they name distinct absent categories while the
    vocabulary has enough of them.

    Cost: ``draw``, ``render``, the renderability check and a draw's probability are linear in
    the record's boxes (computed from the per-category counts, never from the expansion), so
    ``draw: random`` renders an image of any number of boxes the adapter admits (its rows are
    bounded by ``limits.max_record_bytes``); only ``draw: expand`` enumerates, and refuses a
    record whose enumeration would exceed :data:`MAX_EXPANDED_INTS`.
    """

    name = "openimages_detection"
    kind = "detection"
    styles = (
        Style(0, "any_k", 2),
        Style(1, "any_more", 2),
        Style(2, "where", 3),
        Style(3, "how_many", 2),
        Style(4, "absent", 1),
    )

    def draw(self, record: Detection, rng: random.Random, style: int | None = None) -> Draw:
        s = self.draw_style(rng, style)
        if s == 4:
            return Draw(4, choice=(rng.getrandbits(32),))
        view = detection_view(record)
        c = rng.randrange(len(view.categories))
        num = len(view.regions[c])
        if s == 0:
            k = rng.randint(1, num)
            return Draw(0, choice=(c, k, *(rng.randrange(num) for _ in range(k))))
        if s == 1:
            return Draw(1, choice=(c, num + rng.randint(1, 4)))
        return Draw(s, choice=(c,))

    def expand(self, record: Detection, style: int | None = None) -> list[Draw]:
        nums = category_counts(record)
        size = sum(_style_ints(s.index, nums) for s in self.candidate_styles(style))
        if size > MAX_EXPANDED_INTS:
            raise RenderError(
                "record_too_large",
                f"draw: expand would enumerate {size} integers of choices for this record's "
                f"boxes (at most {MAX_EXPANDED_INTS}: any_k lists k boxes for every k up to "
                "a category's count)",
            )
        out: list[Draw] = []
        for s in self.candidate_styles(style):
            if s.index == 4:
                out.append(Draw(4, choice=(uid_ticket(record, "absent"),)))
                continue
            for c, num in enumerate(nums):
                if s.index == 0:
                    out += [Draw(0, choice=(c, k, *range(k))) for k in range(1, num + 1)]
                elif s.index == 1:
                    out += [Draw(1, choice=(c, m)) for m in range(num + 1, num + 5)]
                else:
                    out.append(Draw(s.index, choice=(c,)))
        return out

    def unrenderable_styles(self, record: Detection, style: int | None = None) -> list[Style]:
        """From the category counts, never the expansion (whose any_k part grows with the
        square of a category's boxes): every style renders a record with a box, the
        absent style any record."""
        if category_counts(record):
            return []
        return [s for s in self.candidate_styles(style) if s.index != 4]

    def probability(self, record: Detection, draw: Draw, style: int | None = None) -> float:
        """:meth:`TaskRenderer.probability` (uniform within a style over :meth:`expand`'s
        draws) in closed form from the category counts: the same value, at a cost linear
        in the boxes, whatever their number."""
        styles = self.candidate_styles(style)
        if draw.style not in {s.index for s in styles}:
            return 0.0
        total = sum(s.weight for s in styles) if style is None else 1
        share = 1.0 if style is not None else self.style(draw.style).weight / total
        nums = category_counts(record)
        if draw.turn != 0 or not _is_expanded(record, draw, nums):
            return 0.0
        return share / _style_draws(draw.style, nums)

    def render(self, record: Detection, draw: Draw, options: RenderOptions) -> Rendering:
        view = detection_view(record)
        if self.style(draw.style).index == 4:
            if len(draw.choice) != 1:
                raise RenderError("draw_invalid", f"style absent takes a ticket, got {draw.choice}")
            absent = spoken(absent_category(record, view, draw.choice[0], options))
            instruction = f"how many {absent} are there? where are they located?"
            return _one_turn(self, draw, instruction, f"there is no {absent}.")
        c = _category(view, draw)
        name, regions = spoken(view.categories[c]), view.regions[c]
        num = len(regions)
        if draw.style == 0:
            k, picks = (draw.choice[1], draw.choice[2:]) if len(draw.choice) > 1 else (0, ())
            if not 1 <= k <= num or len(picks) != k or not all(0 <= i < num for i in picks):
                raise RenderError("draw_invalid", f"any_k: choice {draw.choice} for {num} boxes")
            head = f"there are {num} {name}. here are {k} of them."
            return _one_turn(
                self,
                draw,
                f"point out the location of any {k} {name}.",
                _listed(head, [regions[i] for i in picks]),
            )
        if draw.style == 1:
            m = draw.choice[1] if len(draw.choice) == 2 else 0
            if not num + 1 <= m <= num + 4:
                raise RenderError("draw_invalid", f"any_more: m = {m} for {num} boxes")
            head = f"there are only {num} {name}."
            instruction = f"point out the location of any {m} {name}."
            return _one_turn(self, draw, instruction, _listed(head, regions))
        if draw.style == 2:
            instruction = f"where are {name} located?"
        else:
            instruction = f"how many {name} are there? where are they located?"
        return _one_turn(self, draw, instruction, _listed(f"there are {num} {name}.", regions))


def existence_templates(options: RenderOptions) -> dict[str, str]:
    """The recipe's existence wording (``extra["existence"]``) over the defaults; every
    field a string whose only format fields are ``{category}`` and ``{article}``."""
    given: Any = options.extra.get("existence") or {}
    if not isinstance(given, Mapping):
        raise RenderError("template_invalid", "extra.existence must be a mapping")
    unknown = set(given) - set(EXISTENCE_DEFAULTS)
    if unknown:
        raise RenderError(
            "template_invalid", f"extra.existence: unknown field(s) {sorted(unknown)}"
        )
    templates = {**EXISTENCE_DEFAULTS, **given}
    for key, text in templates.items():
        if not isinstance(text, str) or not text.strip():
            raise RenderError("template_invalid", f"extra.existence.{key} must be a text")
        try:
            fields = {f for _, f, _, _ in string.Formatter().parse(text) if f is not None}
        except ValueError as exc:
            raise RenderError("template_invalid", f"extra.existence.{key}: {exc}") from None
        if not fields <= TEMPLATE_FIELDS:
            raise RenderError(
                "template_invalid",
                f"extra.existence.{key} may only use {{category}} and {{article}}, found "
                f"{sorted(fields)}",
            )
    return templates


@register_task
class OpenImagesExistence(TaskRenderer):
    """Is there a {category}? A category of the image (yes) or an absent boxable one (no).

    The existence question (spec §4, "Existence question"): its wording is the recipe's
    (``RenderOptions.extra["existence"]``, fields ``question``, ``yes``, ``no``, each may use
    ``{category}`` and ``{article}``, "a" or "an" for the category's name
    (:func:`~tio_data.prompts.articles.indefinite_article`); the recipe's ``existence``
    section, checked when the recipe loads); :data:`EXISTENCE_DEFAULTS` (the paper's ``Is
    there a [OBJ]?`` with the article the name takes, lower-cased like every TiO text: "is
    there an apple?"). TiO's code has no existence question (none of its repository's
    commits has one), so the wording is English, not a string of TiO's. The question is the
    instruction and the context is empty, as in TiO's detection tasks. Absent categories
    come from the source's vocabulary (for OpenImages, TiO's 601 boxable names by default)
    minus the image's categories.
    """

    name = "openimages_existence"
    kind = "detection"
    styles = (Style(0, "present", 1), Style(1, "absent", 1))

    def draw(self, record: Detection, rng: random.Random, style: int | None = None) -> Draw:
        s = self.draw_style(rng, style)
        if s == 1:
            return Draw(1, choice=(rng.getrandbits(32),))
        return Draw(0, choice=(rng.randrange(len(detection_view(record).categories)),))

    def expand(self, record: Detection, style: int | None = None) -> list[Draw]:
        n = len(detection_view(record).categories)
        out: list[Draw] = []
        for s in self.candidate_styles(style):
            if s.index == 0:
                out += [Draw(0, choice=(c,)) for c in range(n)]
            else:
                base, step = uid_ticket(record, "existence"), TICKETS // n
                out += [Draw(1, choice=((base + j * step) % TICKETS,)) for j in range(n)]
        return out

    def render(self, record: Detection, draw: Draw, options: RenderOptions) -> Rendering:
        templates = existence_templates(options)
        view = detection_view(record)
        if self.style(draw.style).index == 0:
            category, answer = view.categories[_category(view, draw)], templates["yes"]
        else:
            if len(draw.choice) != 1:
                raise RenderError("draw_invalid", f"style absent takes a ticket, got {draw.choice}")
            category = absent_category(record, view, draw.choice[0], options)
            answer = templates["no"]
        name = spoken(category)
        fields = {"category": name, "article": indefinite_article(name)}
        question = templates["question"].format(**fields)
        return _one_turn(self, draw, question, answer.format(**fields))
