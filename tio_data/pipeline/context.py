"""What every build task needs, resolved once: picklable, so local processes and Ray
workers receive the same object and run the same per-task functions."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from tio_data import __version__
from tio_data.adapters import get_adapter
from tio_data.adapters.base import Adapter, InputFile
from tio_data.config.recipe import LimitsSpec, Recipe, RecipeError
from tio_data.core.schema import SCHEMA_VERSION
from tio_data.core.token_lengths import TokenCounter, folder_sha256
from tio_data.errors import TioDataError
from tio_data.pipeline.workdir import WorkDir
from tio_data.prompts import get_task

# The manifest's fingerprint adds this digest of its ``inputs`` (every file read, with its
# sha256) to :meth:`BuildContext.fingerprint`, which is known before the scan.
INPUTS_KEY = "inputs_sha256"


class InputTooLargeError(TioDataError):
    """An input file is larger than ``limits.max_input_bytes``: the build stops before
    reading or hashing it (one ``error:``), as for a missing file."""


def shown_path(sources_root: Path, path: Path) -> str:
    """An input's name in the manifest: relative to the sources root when under it."""
    try:
        return path.relative_to(sources_root).as_posix()
    except ValueError:
        return str(path)


def check_input_size(path: Path, shown: str, limits: LimitsSpec) -> None:
    """:class:`InputTooLargeError` when ``path`` is over ``limits.max_input_bytes``, from its
    size alone (a stat: bounded time, even for a sparse 1 TB file). A missing or special
    file passes: its reader rejects it."""
    try:
        size = os.stat(path).st_size
    except OSError:
        return
    if size > limits.max_input_bytes:
        raise InputTooLargeError(
            f"{shown}: {size:,} bytes, more than limits.max_input_bytes "
            f"({limits.max_input_bytes:,}); TiO's biggest input file (OpenImages' train box "
            "CSV) is about 2.3 GB, so this is most likely a preallocated or corrupt download "
            "(nothing was read); raise limits.max_input_bytes in the recipe if the file is right"
        )


def same_configuration(recorded: object, fingerprint: dict[str, str]) -> bool:
    """Whether a recorded fingerprint (a manifest's, which adds :data:`INPUTS_KEY`, or one
    written before the scan) is of the build ``fingerprint`` describes: same recipe,
    exclusion list, tool and options. The inputs digest is not compared: it is only known
    after the scan (a finished build is reused as it is, see README "Resuming")."""
    if not isinstance(recorded, dict):
        return False
    return {k: v for k, v in recorded.items() if k != INPUTS_KEY} == fingerprint


def inputs_digest(inputs: list[dict]) -> str:
    """sha256 of the manifest's ``inputs`` (canonical JSON): any file's bytes changing
    changes it, and so the manifest's fingerprint."""
    text = json.dumps(inputs, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class ScanTask:
    source: str
    index: int  # within the source
    file: InputFile


@dataclass(frozen=True)
class BuildContext:
    recipe: Recipe
    sources_root: Path
    out: Path
    user_exclude_ids: tuple[str, ...] = ()
    scan_tasks: tuple[ScanTask, ...] = field(default=())
    # decode: the scan decodes every image (a build); header: headers only (tio-data plan
    # without --out: fast, but corrupt pixel data is not caught)
    image_check: Literal["decode", "header"] = "decode"
    # TiO's tokenizer folder (tio_data.core.token_lengths.resolve_tokenizer), or None: no
    # token counting
    tokenizer: Path | None = None

    @property
    def workdir(self) -> WorkDir:
        return WorkDir(self.out)

    def adapter(self, source: str) -> Adapter:
        spec = self.recipe.sources[source]
        return get_adapter(spec.adapter)(source, spec, self.sources_root)

    def vocabularies(self) -> dict[str, tuple[str, ...]]:
        """Per source, the category vocabulary its adapter reads (e.g. OpenImages'
        boxable classes), for tasks that draw absent categories."""
        out = {}
        for source in sorted(self.recipe.sources):
            vocabulary = self.adapter(source).vocabulary()
            if vocabulary is not None:
                out[source] = vocabulary
        return out

    def category_aliases(self) -> dict[str, dict[str, str]]:
        """Per source, its categories' names in its vocabulary where they differ (see
        :class:`~tio_data.prompts.base.RenderOptions`); sources without any are left out."""
        out = {}
        for source in sorted(self.recipe.sources):
            aliases = self.adapter(source).category_aliases()
            if aliases:
                out[source] = dict(aliases)
        return out

    def fingerprint(self) -> dict[str, str]:
        """What an output folder must match to be resumed or reused (also in the manifest)."""
        ids = "\n".join(self.user_exclude_ids).encode()
        return {
            "recipe_sha256": self.recipe.sha256(),
            "tool_version": __version__,
            "schema_version": SCHEMA_VERSION,
            "user_exclude_ids_sha256": hashlib.sha256(ids).hexdigest(),
            "image_check": self.image_check,
            "tokenizer_sha256": folder_sha256(self.tokenizer) if self.tokenizer else "",
        }

    def token_counter(self) -> TokenCounter | None:
        """TiO's tokenizer (loaded once per process), or None when tokens are not counted."""
        return TokenCounter.for_folder(self.tokenizer) if self.tokenizer else None


def resolve_context(
    recipe: Recipe,
    sources_root: Path,
    out: Path,
    user_exclude_ids: list[str],
    image_check: Literal["decode", "header"] = "decode",
    tokenizer: Path | None = None,
) -> BuildContext:
    """Instantiate every adapter (unknown adapters and missing folders fail here, before
    any work) and list the scan tasks in a fixed order: sources by name, files sorted."""
    tasks: list[ScanTask] = []
    base = BuildContext(recipe, sources_root, out, tuple(user_exclude_ids))
    adapters = {source: base.adapter(source) for source in sorted(recipe.sources)}
    splits: dict[str, set[str]] = {}
    for source, adapter in adapters.items():
        for i, f in enumerate(adapter.discover()):
            tasks.append(ScanTask(source, i, f))
            splits.setdefault(source, set()).add(f.split)
    check_split_names(recipe, splits)
    check_task_options(recipe, adapters)
    for t in tasks:  # size limits first: nothing is read or hashed beyond them
        for path in (t.file.path, *adapters[t.source].side_files(t.file)):
            check_input_size(path, shown_path(sources_root, path), recipe.limits)
    return BuildContext(
        recipe, sources_root, out, tuple(user_exclude_ids), tuple(tasks), image_check, tokenizer
    )


def check_task_options(recipe: Recipe, adapters: dict[str, Adapter]) -> None:
    """Every task accepts its source's options (:meth:`TaskRenderer.source_problem`);
    that the task fits the source was checked with the recipe
    (:func:`tio_data.adapters.load_checked_recipe`)."""
    for split, spec in sorted(recipe.splits.items()):
        for entry in spec.tasks:
            task = get_task(entry.task)
            problem = task.source_problem(adapters[entry.source].options)
            if problem is not None:
                raise RecipeError(f"splits.{split}: source {entry.source!r}: {problem}")


def check_split_names(recipe: Recipe, found: dict[str, set[str]]) -> None:
    """The recipe's split names against the splits the sources have: a typo must not
    exclude nothing or draw nothing silently (:class:`RecipeError`, exit 2).

    * ``train_split`` and every listed evaluation split exist in some source;
    * every split a source has is the train split or an evaluation split (else its
      images would be neither excluded nor trained on by design: refused);
    * every output split draws only from sources that have a split of its name.
    """
    every = set().union(*found.values()) if found else set()
    known = ", ".join(sorted(every)) or "(none)"
    if recipe.train_split not in every:
        raise RecipeError(
            f"train_split {recipe.train_split!r} is not a split of any source (found: {known})"
        )
    listed = recipe.evaluation_splits
    if listed is not None:
        for name in listed:
            if name not in every:
                raise RecipeError(
                    f"evaluation_splits: {name!r} is not a split of any source (found: {known})"
                )
        for source, names in sorted(found.items()):
            for name in sorted(names - {recipe.train_split} - set(listed)):
                raise RecipeError(
                    f"source {source!r} has split {name!r}, which is neither train_split nor "
                    "in evaluation_splits, so its images would not be kept out of training; "
                    "list it in evaluation_splits (or leave evaluation_splits unset: every "
                    "split but the train split)"
                )
    for split, spec in sorted(recipe.splits.items()):
        for entry in spec.tasks:
            have = found.get(entry.source, set())
            if split not in have:
                raise RecipeError(
                    f"splits.{split}: source {entry.source!r} has no split {split!r} (it has: "
                    f"{', '.join(sorted(have)) or 'none'})"
                )


def evaluation_split_names(recipe: Recipe, found: set[str]) -> list[str]:
    """The evaluation splits of a build: as listed, or every split but the train split."""
    if recipe.evaluation_splits is not None:
        return sorted(recipe.evaluation_splits)
    return sorted(found - {recipe.train_split})
