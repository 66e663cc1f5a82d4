"""Recipes: typed, versioned YAML describing which sources and tasks make a corpus: its
sources (adapter + folder) and, per output split, the ``(source, task, p)`` entries of
TiO's mixing rule (spec §5). Unknown keys are an error, so a typo never silently changes
a corpus; ``extends:`` writes an ablation as the changes it makes to another recipe. A
recipe is user input, read defensively (:class:`_RecipeLoader`): every problem is a
:class:`RecipeError` with one line naming the file.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import string
from collections.abc import Iterable
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar

import yaml
from pydantic import BaseModel, Field, ValidationError, field_validator, model_validator
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from tio_data.core.image_ids import ImageIdError, parse_global_id
from tio_data.core.models import FrozenModel
from tio_data.core.token_lengths import TokensSpec
from tio_data.errors import TioDataError
from tio_data.io.safe_io import FileTooLargeError, NotRegularFileError, read_regular
from tio_data.prompts import TASKS

MIB = 1 << 20
GIB = 1 << 30

P_MAX = 100.0
"""The largest ``p`` of a task entry. ``p`` above 1 repeats a source's records (the plan
draws ``int(p * count)``: oversampling a small source); but no sensible mixture repeats a
source a hundred times, while a typo such as ``1e9`` would make the plan try to draw a billion
samples per million records (hours of work and a full disk before anything fails)."""

MAX_RECIPE_BYTES = 1 * MIB
"""A recipe is a hand-written page of YAML (TiO's full mixture is a few KiB); the cap keeps a
wrong ``--recipe`` path (a dataset, a log) from being read into memory and parsed."""

MAX_YAML_NODES = 100_000
"""YAML nodes a recipe may expand to, aliases expanded. TiO's full mixture is well under a
thousand; the cap keeps whatever walks the loaded recipe (validation, the canonical JSON
that is hashed) linear in the file, where 9 nested anchors of 10 aliases each would make
it walk 10**9 nodes."""

MAX_YAML_DEPTH = 64
"""Nesting depth of a recipe's YAML, aliases expanded. A recipe's own structure is 6 levels
deep (``splits.train.tasks.0.p``); adapter options add a few. Deeper documents are refused
before PyYAML's recursive composer or a JSON encoder could run out of stack."""

MAX_EXCLUDE_BYTES = 64 * MIB
"""TiO's own exclusion list has 29,827 ids in about 1 MB; 64 times that leaves room for much
larger evaluation sets without reading an arbitrary file into memory."""

SPLIT_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_]{0,63}$")
"""An output split names its shard files, ``{split}-{index:06d}.tar``: no ``-`` (a split
``a-000001`` would make ``a-000001-000000.tar``, which reads as shards of split ``a`` and is
matched by ``a-*``), no ``.`` or ``/`` (extensions, hidden files, paths), not empty; ``_`` is
fine, nothing splits a shard name on it. At most 64 characters, far below file-name limits."""


class RecipeError(TioDataError, ValueError):
    """A recipe that cannot be used; the message names the file and the problem."""


class SourceSpec(FrozenModel):
    adapter: str = Field(description="registered adapter name, e.g. 'guesswhat'")
    path: str = Field(description="the source's folder, relative to --sources")
    images: str | None = Field(
        default=None, description="image root relative to --sources (adapter default if unset)"
    )
    options: dict[str, Any] = Field(default_factory=dict, description="adapter options")


class TaskEntry(FrozenModel):
    source: str
    task: str
    p: float = Field(
        ge=0,
        le=P_MAX,
        allow_inf_nan=False,
        strict=True,  # a number, not a string or a boolean
        description="share of the source's records drawn for this task; above 1 the records "
        "are repeated (oversampling); 0 switches the entry off (ablations)",
    )
    style: int | None = Field(default=None, description="fix the style (e.g. 0 for test sets)")


class SplitSpec(FrozenModel):
    tasks: list[TaskEntry] = Field(min_length=1)
    round_total_to: int = Field(
        default=1, ge=1, description="round the split's total down to a multiple (TiO: 512)"
    )
    draw: Literal["random", "expand"] = Field(
        default="random",
        description="random: one seeded (style, turn) draw per record and task; "
        "expand: every valid style and turn",
    )
    epochs: int = Field(
        default=1,
        ge=1,
        le=100,
        description="draw: random: materialize this many independent seeded draws of every "
        "drawn record (TiO draws afresh each time it reads a record); epoch e has its own "
        "contiguous shards (manifest shards[].epoch) and its keys end in e{e} from epoch 1 on",
    )

    @model_validator(mode="after")
    def _check_expand(self) -> SplitSpec:
        """``expand`` already emits every style and turn of a record, so repeating it
        (``p > 1``) only duplicates samples; and TiO's multiple-of-512 rounding counts one
        sample per draw, which is not what an expanded record yields."""
        if self.draw != "expand":
            return self
        if self.epochs > 1:
            raise ValueError(
                "epochs above 1 needs draw: random (draw: expand already holds every draw, "
                "each with its probability as weight)"
            )
        if self.round_total_to > 1:
            raise ValueError(
                f"round_total_to {self.round_total_to} needs draw: random (with draw: expand "
                "a record yields several samples, so the total is not the number of draws "
                "the rounding counts); use round_total_to: 1"
            )
        repeated = [f"{e.source}/{e.task} p={e.p:g}" for e in self.tasks if e.p > 1]
        if repeated:
            raise ValueError(
                "draw: expand already emits every style and turn of a record, so p above 1 "
                f"would only duplicate samples: {', '.join(repeated)}"
            )
        return self


class ShardSpec(FrozenModel):
    """How samples are cut into shards and laid out in them."""

    max_samples: int = Field(default=1000, ge=1, description="samples per shard, at most")
    storage: Literal["per_sample", "grouped"] = Field(
        default="per_sample",
        description="per_sample: each sample a {key}.jpg + {key}.json pair, read by any "
        "WebDataset reader; grouped: each image stored once per shard as {key}.jpg + "
        "{key}.json holding all its samples (tio_data.outputs.shard_reader expands it back "
        "into samples)",
    )
    order: Literal["sample", "image"] | None = Field(
        default=None,
        description="sample: every sample at its own hashed position (an image's samples "
        "spread over the split); image: images in hashed order, an image's samples adjacent "
        "and in one shard. Default: sample for per_sample storage, image for grouped (which "
        "needs it)",
    )

    @property
    def sample_order(self) -> Literal["sample", "image"]:
        """The order in effect (``order`` unset: what the storage needs)."""
        if self.order is not None:
            return self.order
        return "image" if self.storage == "grouped" else "sample"

    @model_validator(mode="after")
    def _grouped_needs_image_order(self) -> ShardSpec:
        if self.storage == "grouped" and self.order == "sample":
            raise ValueError(
                "storage: grouped stores each image once per shard, so its samples must be "
                "in one shard: use order: image (or leave order unset)"
            )
        return self


class LimitsSpec(FrozenModel):
    """Bounds on what one input may cost; beyond them a record is a reject, not a crash."""

    max_record_bytes: int = Field(
        default=16 * MIB,
        ge=1,
        description="a JSON line or parquet row larger than this is "
        "rejected (record_too_large) without being parsed",
    )
    max_input_bytes: int = Field(
        default=8 * GIB,
        ge=1,
        description="an input file (records or side file, e.g. instances.json) larger than "
        "this stops the build before it is read or hashed: TiO's biggest, OpenImages' train "
        "box CSV, is about 2.3 GB; a bigger one is most likely a preallocated or corrupt "
        "download",
    )
    max_image_bytes: int = Field(
        default=64 * MIB,
        ge=1,
        description="an image file larger than this is rejected "
        "(image_too_large) without being read",
    )
    max_image_pixels: int = Field(
        default=100_000_000,
        ge=1,
        description="width x height from the image header; "
        "larger images (decompression bombs) are rejected (image_too_large) before decoding",
    )
    max_invalid_share: float = Field(
        default=0.5,
        ge=0,
        le=1,
        allow_inf_nan=False,
        description="if more than this share of a file's records are record_invalid (and at "
        "least min_invalid_records), the build stops: a schema drift or an adapter bug, not bad "
        "data",
    )
    min_invalid_records: int = Field(
        default=20,
        ge=1,
        description="record_invalid rejects a file may have before max_invalid_share applies",
    )


class ImagesSpec(FrozenModel):
    """How source images become the JPEGs the shards store. Each distinct image is read,
    verified, transformed and encoded once (the build's image stage), whatever the number
    of samples that show it."""

    mode: Literal["passthrough", "reencode"] = Field(
        default="passthrough",
        description="passthrough: a JPEG a viewer shows as stored (8-bit RGB/gray, no EXIF "
        "rotation) is stored byte for byte, anything else converted to an RGB JPEG at "
        "quality 95; reencode: every image decoded (reduced-size where the codec can), "
        "resized to fit max_side and encoded at quality",
    )
    max_side: int | None = Field(
        default=None,
        ge=16,
        le=65535,
        description="reencode: the longest side of a stored image in pixels (never enlarged); "
        "null keeps the size",
    )
    quality: int = Field(default=90, ge=1, le=100, description="reencode: the JPEG quality")
    verify: Literal["full", "draft", "header"] = Field(
        default="full",
        description="the corruption check each distinct image gets: full: every pixel "
        "decoded; draft: a JPEG decoded at reduced size (every coefficient still entropy-"
        "decoded, so the same damage is caught); header: no decode at all, for trusted "
        "sources (a corrupt image then reaches the shards)",
    )
    codec: Literal["auto", "pillow", "simplejpeg"] = Field(
        default="auto",
        description="the JPEG codec of reencode: auto picks the fastest one installed "
        "(measured: see README 'Images'); the manifest records the codec and its version",
    )

    @model_validator(mode="after")
    def _max_side_needs_reencode(self) -> ImagesSpec:
        if self.max_side is not None and self.mode != "reencode":
            raise ValueError("images.max_side resizes, which needs mode: reencode")
        return self

    exif_orientation: Literal["apply", "reject"] = Field(
        default="apply",
        description="apply: rotate/flip the image as its EXIF orientation says, re-encode it "
        "and transform the boxes into that frame; reject: reject the record "
        "(image_exif_rotated)",
    )


class ExistenceSpec(FrozenModel):
    """The wording of the synthesized existence question (``openimages_existence``): the
    released prompts do not contain it, so it is the recipe's, not code's. Each text may
    use ``{category}`` (the category asked about) and ``{article}`` ("a" or "an", as the
    category's name takes it: "is there an apple?") and nothing else."""

    question: str = Field(default="is there {article} {category}?", min_length=1)
    # not "yes"/"no": YAML reads those keys as booleans
    answer_yes: str = Field(default="yes.", min_length=1, description="the category is there")
    answer_no: str = Field(default="no.", min_length=1, description="it is not")

    def templates(self) -> dict[str, str]:
        """The wording as the existence task reads it (``RenderOptions.extra``)."""
        return {"question": self.question, "yes": self.answer_yes, "no": self.answer_no}

    @model_validator(mode="after")
    def _only_category(self) -> ExistenceSpec:
        for name in ("question", "answer_yes", "answer_no"):
            text = getattr(self, name)
            try:
                fields = {f for _, f, _, _ in string.Formatter().parse(text) if f is not None}
            except ValueError as exc:
                raise ValueError(f"existence.{name}: {exc}") from None
            if not fields <= {"category", "article"}:
                raise ValueError(
                    f"existence.{name} may only use {{category}} and {{article}}, found "
                    f"{sorted(fields)}"
                )
        return self


NEAR_DUPLICATE_DISTANCE = 6
"""The default ``leakage.max_distance``: chosen from ``benchmarks/bench_near_duplicates.py``
(README, "Leakage"): nearly every resized, re-encoded, brightened and gray copy within it,
no pair of distinct photos within twice it (the closest is 12 bits apart); at 8, one pair
of the demo's flat synthetic images (scale 3) already matched."""


class LeakageSpec(FrozenModel):
    """Leakage control beyond ids and bytes: near-copies of evaluation images (README,
    "Leakage"). Each distinct image gets a 64-bit perceptual hash in the image stage; a
    training record whose image is within ``max_distance`` bits of an evaluation image's
    is a near-copy."""

    near_duplicates: Literal["exclude", "report", "off"] = Field(
        default="exclude",
        description="exclude: near-copies leave the training split (counted per source, the "
        "pairs in the manifest's exclusion block); report: they are only listed; off: no "
        "perceptual hash is computed",
    )
    max_distance: int = Field(
        default=NEAR_DUPLICATE_DISTANCE,
        ge=0,
        le=16,
        description="Hamming distance (bits of 64) at or below which two images are "
        "near-copies; measured in the README's table",
    )
    crops: bool = Field(
        default=True,
        description="also compare each evaluation image's crops (4 % and 8 % of each side, "
        "at 9 anchors: tio_data.core.perceptual_hash.CROP_SHARES) with the training images, "
        "so that a cropped copy is found (README's table)",
    )

    @field_validator("near_duplicates", mode="before")
    @classmethod
    def _yaml_off(cls, value: object) -> object:
        """YAML 1.1 reads a bare ``off`` as the boolean false: that is what it means."""
        return "off" if value is False else value


class Recipe(FrozenModel):
    version: Literal[1] = 1
    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    description: str = ""
    seed: int = 0
    sources: dict[str, SourceSpec] = Field(min_length=1)
    splits: dict[str, SplitSpec] = Field(min_length=1)
    train_split: str = "train"
    evaluation_splits: list[str] | None = Field(
        default=None,
        description="source splits whose images are kept out of the training split; null: "
        "every split other than train_split that any source has. Every split a source has "
        "must be the train split or an evaluation split, and every name listed must exist",
    )
    exclude_image_ids: str | None = Field(
        default=None,
        description="extra JSON list of global image ids to keep out of training (TiO's form), "
        "relative to the recipe file",
    )
    grounding_parity: Literal["reject", "repair"] = Field(
        default="reject",
        description="a dialog ending with the agent (region would not be the target): "
        "reject the record, or repair it by dropping the unanswered agent turn",
    )
    stop_question: Literal["released", "paper"] = "released"
    unknown_evaluation_images: Literal["error", "warn"] = Field(
        default="error",
        description="a rejected evaluation record whose image cannot be known (not from its "
        "id read leniently, its annotation or its file name), so that its image cannot be kept "
        "out of training: error stops the build naming the file and record; warn builds on, "
        "with a warning and the record listed in the manifest (exclusion.unknown_images). "
        "The build's --strict-leakage / --allow-unknown-evaluation-images override it",
    )
    shard: ShardSpec = Field(default_factory=ShardSpec)
    limits: LimitsSpec = Field(default_factory=LimitsSpec)
    images: ImagesSpec = Field(default_factory=ImagesSpec)
    existence: ExistenceSpec = Field(default_factory=ExistenceSpec)
    tokens: TokensSpec = Field(default_factory=TokensSpec)
    leakage: LeakageSpec = Field(default_factory=LeakageSpec)

    @model_validator(mode="after")
    def _check_references(self) -> Recipe:
        """Names that must refer to something: sources, tasks, styles, and a task that can
        render its source's records (a GuessWhat?! task on InViG dialogs gives wrong
        prompts, not an error, so it is refused here)."""
        self._check_split_names()
        for split, spec in self.splits.items():
            seen: set[tuple[str, str]] = set()
            for entry in spec.tasks:
                if entry.source not in self.sources:
                    raise ValueError(
                        f"splits.{split}: source {entry.source!r} is not in sources "
                        f"({', '.join(sorted(self.sources))})"
                    )
                if entry.task not in TASKS:
                    raise ValueError(
                        f"splits.{split}: unknown task {entry.task!r}; known tasks: "
                        f"{', '.join(sorted(TASKS))}"
                    )
                if entry.style is not None:
                    n = len(TASKS[entry.task].styles)
                    if not 0 <= entry.style < n:
                        raise ValueError(
                            f"splits.{split}: {entry.task} has styles 0..{n - 1}, not {entry.style}"
                        )
                if (entry.source, entry.task) in seen:
                    raise ValueError(f"splits.{split}: ({entry.source}, {entry.task}) listed twice")
                seen.add((entry.source, entry.task))
        if self.evaluation_splits is not None and self.train_split in self.evaluation_splits:
            raise ValueError(f"train_split {self.train_split!r} cannot be an evaluation split")
        return self

    def _check_split_names(self) -> None:
        """Output split names become shard file names (see :data:`SPLIT_NAME_RE`); two that
        differ only in case would write the same files on macOS and Windows."""
        by_folded: dict[str, str] = {}
        for name in self.splits:
            if not SPLIT_NAME_RE.match(name):
                raise ValueError(
                    f"splits: split name {name!r} cannot name shard files "
                    "({split}-{index:06d}.tar): use 1 to 64 letters, digits or '_', "
                    "starting with a letter or digit"
                )
            other = by_folded.setdefault(name.casefold(), name)
            if other != name:
                raise ValueError(
                    f"splits: {other!r} and {name!r} differ only in case; their shard files "
                    "would collide on a case-insensitive file system"
                )

    def canonical_json(self) -> str:
        return json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))

    def sha256(self) -> str:
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()


# ---------------------------------------------------------------- extends


MAX_EXTENDS_DEPTH = 16
"""Recipes one ``extends`` chain may pass through (A extends B extends C ...). TiO's
ablations need two levels; the cap turns a runaway chain (generated files) into an error."""


class RemoveEntry(FrozenModel):
    """An entry an extending recipe removes from a split: the ``(source, task)`` entry, or
    with ``task`` unset every entry of ``source``. It must match at least one entry: a typo
    never silently keeps a source in the mixture."""

    source: str
    task: str | None = Field(default=None, description="unset: every entry of the source")

    def matches(self, entry: dict[str, Any]) -> bool:
        return entry["source"] == self.source and self.task in (None, entry["task"])

    def __str__(self) -> str:
        return f"({self.source}, {self.task})" if self.task else f"source {self.source!r}"


class SplitChanges(FrozenModel):
    """How an extending recipe changes one output split, in this order: ``remove``, then
    ``tasks`` (an entry whose ``(source, task)`` the split has replaces it in place, so it
    keeps its position, which matters because the rounding takes from the last entries;
    any other is appended), then the settings given (``round_total_to``, ``draw``,
    ``epochs``; unset: the base's). With ``replace: true``, or for a split the base does
    not have, the split is ``tasks`` and the settings given here alone (unset ones take
    :class:`SplitSpec`'s defaults)."""

    replace: bool = Field(default=False, description="replace the base's split wholesale")
    remove: list[RemoveEntry] = Field(default_factory=list)
    tasks: list[TaskEntry] = Field(
        default_factory=list, description="entries added, or replacing the same (source, task)"
    )
    round_total_to: int | None = Field(default=None, ge=1)
    draw: Literal["random", "expand"] | None = None
    epochs: int | None = Field(default=None, ge=1, le=100)

    SETTINGS: ClassVar[tuple[str, ...]] = ("round_total_to", "draw", "epochs")

    @model_validator(mode="after")
    def _check(self) -> SplitChanges:
        if self.replace and self.remove:
            raise ValueError("replace: true replaces the whole split, so remove has no effect")
        if self.replace and not self.tasks:
            raise ValueError("replace: true needs tasks (remove_splits drops a split)")
        seen: set[tuple[str, str]] = set()
        for e in self.tasks:
            if (e.source, e.task) in seen:
                raise ValueError(f"({e.source}, {e.task}) listed twice")
            seen.add((e.source, e.task))
        return self


class RecipeExtension(FrozenModel):
    """A recipe written as the changes it makes to another (``extends``), e.g. an ablation
    of ``full.yaml``. The result is an ordinary :class:`Recipe` (validated as one; its hash
    is the resolved recipe's, so how it was spelled does not matter). Changes apply in this
    order: ``remove_splits``, ``remove_sources`` (each source with its entries in every
    split), ``sources`` (added, or replaced whole, by name), ``splits``
    (:class:`SplitChanges`), then the settings below. Removing what the base does not have
    is an error, and so is a split left without entries. A source no split uses is kept:
    it is still read, so its evaluation images stay out of training (as with TiO's fixed
    exclusion list); ``remove_sources`` drops it."""

    version: Literal[1] = 1
    extends: str = Field(
        min_length=1, description="the recipe this one changes, relative to this file"
    )
    name: str = Field(
        pattern=r"^[A-Za-z0-9_.-]+$", description="required: an extension is another recipe"
    )
    description: str | None = Field(default=None, description="null or unset: the base's")
    seed: int | None = Field(default=None, description="null or unset: the base's")
    remove_splits: list[str] = Field(default_factory=list)
    remove_sources: list[str] = Field(default_factory=list)
    sources: dict[str, SourceSpec] = Field(default_factory=dict)
    splits: dict[str, SplitChanges] = Field(default_factory=dict)
    train_split: str | None = Field(default=None, description="null or unset: the base's")
    evaluation_splits: list[str] | None = Field(
        default=None, description="unset: the base's; null: every split but the train split"
    )
    exclude_image_ids: str | None = Field(
        default=None,
        description="unset: the base's (kept relative to its file); null: none; "
        "else relative to this file",
    )
    grounding_parity: Literal["reject", "repair"] | None = None
    stop_question: Literal["released", "paper"] | None = None
    unknown_evaluation_images: Literal["error", "warn"] | None = None
    shard: ShardSpec | None = Field(default=None, description="the fields given replace the base's")
    limits: LimitsSpec | None = Field(
        default=None, description="the fields given replace the base's"
    )
    images: ImagesSpec | None = Field(
        default=None, description="the fields given replace the base's"
    )
    existence: ExistenceSpec | None = Field(
        default=None, description="the fields given replace the base's"
    )
    tokens: TokensSpec | None = Field(
        default=None, description="the fields given replace the base's"
    )
    leakage: LeakageSpec | None = Field(
        default=None, description="the fields given replace the base's"
    )


_NULL_IS_A_VALUE = ("evaluation_splits", "exclude_image_ids")
_REPLACED = (
    "description",
    "seed",
    "train_split",
    *_NULL_IS_A_VALUE,
    "grounding_parity",
    "stop_question",
    "unknown_evaluation_images",
)
_MERGED = ("shard", "limits", "images", "existence", "tokens", "leakage")


def _names(values: Iterable[str]) -> str:
    return ", ".join(sorted(values)) or "none"


def _changed_split(
    base: dict[str, Any] | None, changes: SplitChanges, where: str
) -> dict[str, Any]:
    """A split's data after ``changes`` (see :class:`SplitChanges`)."""
    if base is None or changes.replace:
        if changes.remove:
            raise RecipeError(f"{where}.remove: the base has no such split to remove from")
        if not changes.tasks:
            raise RecipeError(f"{where}: the base has no such split; a new split needs tasks")
        spec: dict[str, Any] = {}
        tasks: list[dict[str, Any]] = []
    else:
        spec = dict(base)
        tasks = list(base["tasks"])
    for r in changes.remove:
        kept = [e for e in tasks if not r.matches(e)]
        if len(kept) == len(tasks):
            have = _names(f"({e['source']}, {e['task']})" for e in tasks)
            raise RecipeError(f"{where}.remove: {r} matches no entry of the split (it has: {have})")
        tasks = kept
    position = {(e["source"], e["task"]): i for i, e in enumerate(tasks)}
    for entry in changes.tasks:
        data = entry.model_dump(mode="json")
        i = position.get((entry.source, entry.task))
        if i is None:
            position[(entry.source, entry.task)] = len(tasks)
            tasks.append(data)
        else:
            tasks[i] = data
    spec["tasks"] = tasks
    for key in changes.SETTINGS:
        value = getattr(changes, key)
        if value is not None:
            spec[key] = value
    return spec


def _rebased(value: str | None, base_dir: Path, here_dir: Path) -> str | None:
    """A recipe-relative path of the base, relative to the extending recipe's folder."""
    if value is None or Path(value).is_absolute():
        return value
    base_dir, here_dir = base_dir.resolve(), here_dir.resolve()
    if base_dir == here_dir:
        return value
    return Path(os.path.relpath(base_dir / value, here_dir)).as_posix()


def _extended(base: Recipe, base_dir: Path, ext: RecipeExtension, here: Path) -> dict[str, Any]:
    """The data of the recipe ``ext`` (read from ``here``) makes of ``base`` (read from a
    file in ``base_dir``), for :class:`Recipe` to validate."""
    where = f"recipe {here}"
    data = base.model_dump(mode="json")
    data["name"] = ext.name
    data["exclude_image_ids"] = _rebased(data["exclude_image_ids"], base_dir, here.parent)
    data["tokens"]["tokenizer"] = _rebased(data["tokens"]["tokenizer"], base_dir, here.parent)
    splits: dict[str, dict[str, Any]] = data["splits"]
    sources: dict[str, Any] = data["sources"]
    for name in ext.remove_splits:
        if name not in splits:
            raise RecipeError(
                f"{where}: remove_splits: the base has no split {name!r} (it has: {_names(splits)})"
            )
        if name in ext.splits:
            raise RecipeError(f"{where}: split {name!r} is both removed and changed")
        del splits[name]
    for name in ext.remove_sources:
        if name not in sources:
            raise RecipeError(
                f"{where}: remove_sources: the base has no source {name!r} "
                f"(it has: {_names(sources)})"
            )
        if name in ext.sources:
            raise RecipeError(
                f"{where}: source {name!r} is both removed and given in sources "
                "(giving it alone replaces it)"
            )
        del sources[name]
        for spec in splits.values():
            spec["tasks"] = [e for e in spec["tasks"] if e["source"] != name]
    for name, source in ext.sources.items():
        sources[name] = source.model_dump(mode="json")
    for name, changes in ext.splits.items():
        splits[name] = _changed_split(splits.get(name), changes, f"{where}: splits.{name}")
    for name, spec in splits.items():
        if not spec["tasks"]:
            raise RecipeError(
                f"{where}: split {name!r} has no entries left; drop it with remove_splits"
            )
    for key in _REPLACED:
        value = getattr(ext, key)
        if value is not None or (key in _NULL_IS_A_VALUE and key in ext.model_fields_set):
            data[key] = value
    for key in _MERGED:
        changed = getattr(ext, key)
        if changed is not None:
            data[key] = {**data[key], **changed.model_dump(mode="json", exclude_unset=True)}
    return data


_MAX_PROBLEMS = 5  # validation problems listed in the one-line message


def _loc_part(part: int | str) -> str:
    # Keys come from the user's file: quote anything that could break the line or read oddly.
    if isinstance(part, int) or re.fullmatch(r"[A-Za-z0-9_.-]+", part):
        return str(part)
    return repr(part)


def _format_validation_error(path: Path, err: ValidationError) -> str:
    """Pydantic's errors as one line: ``invalid recipe PATH: where: problem; ...``."""
    problems = []
    errors = err.errors()
    for e in errors[:_MAX_PROBLEMS]:
        where = ".".join(_loc_part(p) for p in e["loc"]) or "(top level)"
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        elif e["type"] == "value_error" and "error" in e.get("ctx", {}):
            msg = str(e["ctx"]["error"])  # our own validators: drop pydantic's "Value error, "
        else:
            msg = e["msg"]
        msg = " ".join(msg.split())
        # A model validator's message already says where (splits.x: ...).
        problems.append(msg if where == "(top level)" else f"{where}: {msg}")
    more = len(errors) - _MAX_PROBLEMS
    tail = f"; and {more} more" if more > 0 else ""
    return f"invalid recipe {path}: " + "; ".join(problems) + tail


class RecipeYamlLimitError(yaml.MarkedYAMLError):
    """A YAML document beyond what a recipe may be (size with aliases expanded, depth,
    duplicate keys, non-JSON types)."""


_TIMESTAMP_TAG = "tag:yaml.org,2002:timestamp"
_MERGE_TAG = "tag:yaml.org,2002:merge"


def _refuse_tag(loader: yaml.SafeLoader, node: Node) -> Any:
    raise RecipeYamlLimitError(
        None,
        None,
        f"the tag {node.tag} is not allowed in a recipe (only JSON types)",
        node.start_mark,
    )


class _RecipeLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` with limits: safe_load builds aliases as shared references, so
    loading a billion-laughs document is cheap, but everything that walks the result
    (pydantic, the canonical JSON) expands it. The composed node graph is therefore checked
    before construction: its size and depth with aliases expanded (memoized per node, so
    the check is linear in the file), recursive aliases, duplicate keys. Only JSON's types
    come out: a date stays a string, ``!!binary``/``!!set``/``!!omap``/``!!pairs`` are
    refused (bytes in adapter options would break the recipe's hash), and ``1e9`` is a
    number as in YAML 1.2 and JSON."""

    yaml_implicit_resolvers: ClassVar[dict[Any, list[tuple[str, re.Pattern[str]]]]] = {
        first: [(tag, regexp) for tag, regexp in resolvers if tag != _TIMESTAMP_TAG]
        for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
    }

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: Node | None, index: Any) -> Node:
        """Bound the nesting while composing: PyYAML's composer recurses per level."""
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                raise RecipeYamlLimitError(
                    None,
                    None,
                    f"nested deeper than {MAX_YAML_DEPTH} levels",
                    self.peek_event().start_mark,
                )
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def compose_document(self) -> Node:
        node = super().compose_document()
        _check_node_graph(node)
        return node


for _tag in ("binary", "set", "omap", "pairs", "timestamp"):
    _RecipeLoader.add_constructor(f"tag:yaml.org,2002:{_tag}", _refuse_tag)
# YAML 1.1 (PyYAML) reads 1e9 and 1.0e9 as strings (it wants a dot and a signed exponent);
# YAML 1.2 and JSON read numbers. A recipe's p: 1e9 must be the number the cap refuses.
_RecipeLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _children(node: Node) -> list[Node]:
    if isinstance(node, SequenceNode):
        return list(node.value)
    if isinstance(node, MappingNode):
        return [n for pair in node.value for n in pair]
    return []


def _check_duplicate_keys(node: MappingNode) -> None:
    """PyYAML keeps the last of two equal keys; in a recipe that hides a typo (a source or
    split listed twice). Merge keys (``<<``) are exempt: overriding them is their purpose.
    Keys are compared as written (tag and text)."""
    seen: set[tuple[str, str]] = set()
    for key, _ in node.value:
        if not isinstance(key, ScalarNode) or key.tag == _MERGE_TAG:
            continue
        ident = (key.tag, key.value)
        if ident in seen:
            raise RecipeYamlLimitError(
                None, None, f"duplicate key {key.value[:60]!r}", key.start_mark
            )
        seen.add(ident)


def _check_node_graph(root: Node) -> None:
    """Refuse a node graph that expands (aliases followed) to more than
    :data:`MAX_YAML_NODES` nodes or deeper than :data:`MAX_YAML_DEPTH`, or that is recursive.

    Iterative post-order walk; each node's expanded size and depth are computed once (an
    alias is the same node object as its anchor), so the work is linear in the graph."""
    size: dict[int, int] = {}
    depth: dict[int, int] = {}
    on_path: set[int] = set()
    stack: list[tuple[Node, bool]] = [(root, False)]
    while stack:
        node, children_done = stack.pop()
        key = id(node)
        if children_done:
            children = _children(node)
            n = 1 + sum(size[id(c)] for c in children)
            d = 1 + max((depth[id(c)] for c in children), default=0)
            if n > MAX_YAML_NODES:
                raise RecipeYamlLimitError(
                    None,
                    None,
                    f"anchors and aliases expand to more than {MAX_YAML_NODES} YAML nodes "
                    "(a billion-laughs document?)",
                    node.start_mark,
                )
            if d > MAX_YAML_DEPTH:
                raise RecipeYamlLimitError(
                    None,
                    None,
                    f"aliases expand to nesting deeper than {MAX_YAML_DEPTH} levels",
                    node.start_mark,
                )
            size[key], depth[key] = n, d
            on_path.discard(key)
            continue
        if key in size:
            continue
        if isinstance(node, MappingNode):
            _check_duplicate_keys(node)
        on_path.add(key)
        stack.append((node, True))
        for child in _children(node):
            if id(child) in on_path:
                raise RecipeYamlLimitError(
                    None,
                    None,
                    "an alias refers to a node that contains it (recursive alias)",
                    child.start_mark,
                )
            if id(child) not in size:
                stack.append((child, False))


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """PyYAML's error (several lines, with a caret drawing) as one line with the position."""
    if isinstance(exc, yaml.MarkedYAMLError):
        text = ": ".join(p for p in (exc.context, exc.problem) if p) or type(exc).__name__
        mark = exc.problem_mark or exc.context_mark
        if mark is not None:
            text += f" (line {mark.line + 1}, column {mark.column + 1})"
    else:
        text = str(exc)
    return " ".join(text.split())


def _parse_yaml(text: str) -> Any:
    loader = _RecipeLoader(text)
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()


def _read_text(path: Path, *, what: str, max_bytes: int) -> str:
    """A user-named file's text, or a :class:`RecipeError` saying why not: only regular
    files are opened (a directory, FIFO or device is refused, never read or waited on),
    the size is capped, the text must be UTF-8."""
    try:
        data = read_regular(path, max_bytes=max_bytes)
    except FileNotFoundError:
        raise RecipeError(f"{what} not found: {path}") from None
    except NotRegularFileError as exc:
        raise RecipeError(f"{what} {path} is {exc.what}, not a file") from None
    except FileTooLargeError as exc:
        limit = f"{exc.limit // MIB} MiB" if exc.limit % MIB == 0 else f"{exc.limit} bytes"
        raise RecipeError(f"{what} {path} is larger than {limit} ({exc.size} bytes)") from None
    except OSError as exc:
        raise RecipeError(f"{what} {path} cannot be read: {exc.strerror or exc}") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise RecipeError(
            f"{what} {path} is not UTF-8 text (invalid byte at offset {exc.start})"
        ) from None


def _read_mapping(path: Path) -> dict[Any, Any]:
    """A recipe file's YAML mapping, read through the guarded loader."""
    text = _read_text(path, what="recipe", max_bytes=MAX_RECIPE_BYTES)
    try:
        raw = _parse_yaml(text)
    except RecipeYamlLimitError as exc:
        raise RecipeError(f"recipe {path} is refused: {_yaml_problem(exc)}") from None
    except yaml.YAMLError as exc:
        raise RecipeError(f"recipe {path} is not valid YAML: {_yaml_problem(exc)}") from None
    if not isinstance(raw, dict):
        raise RecipeError(f"recipe {path} must be a mapping, got {type(raw).__name__}")
    return raw


M = TypeVar("M", bound=BaseModel)


def _validated(path: Path, model: type[M], data: dict[Any, Any]) -> M:
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise RecipeError(_format_validation_error(path, err)) from None


BUNDLED_RECIPES = Path(__file__).resolve().parent.parent / "recipes"  # shipped in the package


def bundled_recipe_names() -> list[str]:
    """``full``, ``ivg``, ``ablations/tio/only_invig``, ...: the recipes the package ships."""
    return sorted(
        p.relative_to(BUNDLED_RECIPES).with_suffix("").as_posix()
        for p in BUNDLED_RECIPES.rglob("*.yaml")
    )


def resolve_recipe_path(value: str | Path) -> Path:
    """A recipe file, or the name of a bundled recipe (``full``, ``ivg``,
    ``ablations/tio/wo_vg``: works from any directory after ``pip install``). A path that
    exists wins over a bundled name."""
    path = Path(value)
    if path.is_file():
        return path
    name = path.as_posix().removesuffix(".yaml")
    if name.startswith("recipes/"):  # the repository's recipes/ is the bundled folder
        name = name.removeprefix("recipes/")
    if not path.is_absolute() and ".." not in Path(name).parts:
        bundled = BUNDLED_RECIPES / f"{name}.yaml"
        if bundled.is_file():
            return bundled
    if path.exists():
        return path  # not a regular file: the guarded loader says so
    raise RecipeError(
        f"recipe not found: {value} (no such file, and not a bundled recipe; bundled: "
        + ", ".join(bundled_recipe_names())
        + ")"
    )


def load_recipe(
    path: str | Path,
    *,
    seed: int | None = None,
    unknown_evaluation_images: Literal["error", "warn"] | None = None,
) -> Recipe:
    """Read and validate a recipe, following its ``extends`` chain (see
    :class:`RecipeExtension`). ``seed`` and ``unknown_evaluation_images`` (the command
    line's) override the resolved recipe's."""
    recipe = _resolve(Path(path), (), seed)
    if unknown_evaluation_images is None:
        return recipe
    return recipe.model_copy(update={"unknown_evaluation_images": unknown_evaluation_images})


def _resolve(path: Path, chain: tuple[Path, ...], seed: int | None) -> Recipe:
    """The recipe of ``path``; ``chain`` holds the files that extend it (to find cycles).
    Every file of a chain is read through the guarded loader, and each base must be a
    valid recipe on its own."""
    real = path.resolve()
    if real in chain:
        cycle = " -> ".join(str(p) for p in (*chain, real))
        raise RecipeError(f"recipe {path}: extends cycle: {cycle}")
    if len(chain) >= MAX_EXTENDS_DEPTH:
        raise RecipeError(
            f"recipe {path}: more than {MAX_EXTENDS_DEPTH} recipes in one extends chain"
        )
    raw = _read_mapping(path)
    if "extends" in raw:
        ext = _validated(path, RecipeExtension, raw)
        base_path = path.parent / ext.extends
        try:
            base = _resolve(base_path, (*chain, real), None)
        except RecipeError as exc:
            raise RecipeError(f"{exc} (extended by {path})") from None
        raw = _extended(base, base_path.parent, ext, path)
    if seed is not None:
        raw["seed"] = seed
    return _validated(path, Recipe, raw)


_MAX_BAD_IDS_SHOWN = 3


def load_exclude_list(recipe_path: Path, recipe: Recipe, extra: Path | None) -> list[str]:
    """The user's extra evaluation image ids (TiO's form: a JSON list of global ids),
    normalized with :func:`~tio_data.core.image_ids.parse_global_id` (so ``COCO.000123`` excludes
    the same photo as ``coco.123``), deduplicated and sorted. A malformed id is an error,
    not skipped: an id that silently matches nothing would let an evaluation image leak
    into training."""
    paths = []
    if recipe.exclude_image_ids:
        paths.append(recipe_path.parent / recipe.exclude_image_ids)
    if extra is not None:
        paths.append(extra)
    ids: set[str] = set()
    for p in paths:
        text = _read_text(p, what="exclude list", max_bytes=MAX_EXCLUDE_BYTES)
        try:
            data = json.loads(text)
        except RecursionError:
            raise RecipeError(f"exclude list {p} is not JSON: nested too deeply") from None
        except ValueError as exc:  # JSONDecodeError, or an integer too long to convert
            raise RecipeError(f"exclude list {p} is not JSON: {exc}") from None
        if not isinstance(data, list) or not all(isinstance(x, str) for x in data):
            raise RecipeError(f"exclude list {p} must be a JSON list of global image id strings")
        bad: list[str] = []
        n_bad = 0
        for raw in data:
            try:
                ids.add(parse_global_id(raw))
            except ImageIdError as exc:
                n_bad += 1
                if len(bad) < _MAX_BAD_IDS_SHOWN:
                    bad.append(f"{raw[:60]!r} ({exc})")
        if n_bad:
            raise RecipeError(
                f"exclude list {p} has {n_bad} malformed global image ids (of {len(data)}), "
                f"first: {'; '.join(bad)}"
            )
    return sorted(ids)
