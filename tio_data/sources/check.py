"""``tio-data sources check``: is a sources tree complete, readable and laid out as the
adapters read it, and if not, what exactly to do."""

from __future__ import annotations

import itertools
import os
import tempfile
from collections import Counter
from pathlib import Path
from typing import Literal

from tio_data.adapters import get_adapter
from tio_data.adapters.base import (
    Adapter,
    InputFile,
    ReadContext,
    SourceNotFoundError,
)
from tio_data.config.recipe import Recipe, SourceSpec
from tio_data.core.images import ImageProber
from tio_data.core.schema import Reject
from tio_data.errors import TioDataError
from tio_data.io.files import sha256_file
from tio_data.io.readers import Retraction
from tio_data.sources import lock as lockfile
from tio_data.sources.catalog import Catalog, Entry
from tio_data.sources.check_report import CheckReport, FileCheck, Finding, Level, SourceCheck
from tio_data.sources.file_format import format_problem
from tio_data.sources.layout_mistakes import layout_mistakes, missing_entries, missing_fix
from tio_data.sources.tree_paths import SourcesTree

SAMPLE_RECORDS = 16
"""Records read per sampled input file by default."""
SAMPLE_MAX_BYTES = 64 << 20
"""Input files sampled by default: those at most this big (and always the smallest)."""
IMAGE_REASONS = frozenset({"image_missing", "image_not_a_file"})
"""Rejects that say a record's image is not there."""


class _Checker:
    """One check run: the recipe, the tree, the catalog and the lock."""

    def __init__(
        self, recipe: Recipe, root: Path, catalog: Catalog, *, deep: bool, strict: bool
    ) -> None:
        self.recipe = recipe
        self.root = root
        self.catalog = catalog
        self.deep = deep
        self.strict = strict
        self.tree_paths = SourcesTree(root, catalog)
        self.demo = (root / "DEMO.md").is_file()
        self.lock = lockfile.load(root)
        self.has_lock = (root / lockfile.LOCK_NAME).is_file()
        self.hashed: dict[Path, str] = {}
        # problems of folders several sources share (coco/): reported once, for the tree
        self.tree: dict[tuple[str | None, str], Finding] = {}
        self.seen_files: dict[Path, FileCheck] = {}

    # -------------------------------------------------------------- paths

    def hash(self, path: Path) -> str:
        if path not in self.hashed:
            self.hashed[path] = sha256_file(path)
        return self.hashed[path]

    # -------------------------------------------------------------- one file

    def file(
        self,
        path: Path,
        role: Literal["records", "side", "archive"],
        entry: Entry | None,
        findings: list[Finding],
    ) -> FileCheck:
        if path in self.seen_files:
            return self.seen_files[path]
        rel = self.tree_paths.rel(path)
        published_bytes = None if entry is None or entry.archive else entry.bytes
        published_sha = None if entry is None or entry.archive else entry.sha256
        if role == "archive" and entry is not None:
            published_bytes, published_sha = entry.bytes, entry.sha256
        size = digest = None
        try:
            st = os.stat(path)
        except OSError:
            findings.append(Finding(level="error", path=rel, problem="missing", fix=None))
        else:
            if not path.is_file():
                findings.append(
                    Finding(level="error", path=rel, problem="not a regular file", fix=None)
                )
            else:
                size = st.st_size
                digest = self._content(path, rel, size, published_bytes, published_sha, findings)
        check = FileCheck(
            path=rel,
            role=role,
            entry=None if entry is None else entry.id,
            bytes=size,
            published_bytes=published_bytes,
            sha256=digest,
            published_sha256=published_sha,
        )
        self.seen_files[path] = check
        return check

    def _content(
        self,
        path: Path,
        rel: str,
        size: int,
        published_bytes: int | None,
        published_sha: str | None,
        findings: list[Finding],
    ) -> str | None:
        problem = format_problem(path, deep=self.deep)
        if problem is not None:
            findings.append(
                Finding(
                    level="error",
                    path=rel,
                    problem=f"unreadable: {problem} ({size:,} bytes)",
                    fix="download it again (tio-data sources fetch resumes a cut download)",
                )
            )
        differs: Level = "error" if self.strict else "warning"
        compare = not self.demo
        if compare and published_bytes is not None and size != published_bytes:
            findings.append(
                Finding(
                    level=differs,
                    path=rel,
                    problem=f"{size:,} bytes, the published file has {published_bytes:,}",
                    fix="another release, a subset or a cut download: fetch it again "
                    "if it should be the published file",
                )
            )
        digest = None
        if self.deep:
            digest = self.hash(path)
            if compare and published_sha is not None and digest != published_sha:
                findings.append(
                    Finding(
                        level=differs,
                        path=rel,
                        problem=f"sha256 {digest}, the published file has {published_sha}",
                        fix="another release or a local edit: fetch it again if it should "
                        "be the published file",
                    )
                )
        locked = self.lock.get(rel)
        if locked is not None:
            change = lockfile.changed(self.root, locked, deep=self.deep)
            if change is not None:
                findings.append(
                    Finding(
                        level=differs,
                        path=rel,
                        problem=f"changed since sources.lock.json: {change}",
                        fix="fetch it again, or record the new file in the lock",
                    )
                )
        return digest

    # -------------------------------------------------------------- one source

    def source(self, name: str, spec: SourceSpec) -> SourceCheck:
        findings: list[Finding] = []
        cat_name = self.catalog.source_for(spec)
        try:
            adapter = get_adapter(spec.adapter)(name, spec, self.root)
        except TioDataError as exc:
            findings.append(Finding(level="error", path=None, problem=str(exc)))
            return self._result(name, spec, cat_name, findings)
        mistakes: list[Finding] = []
        layout_mistakes(self.tree_paths, spec, adapter, cat_name, mistakes)
        for m in mistakes:
            self.tree.setdefault((m.path, m.problem), m)
        try:
            inputs = adapter.discover()
        except (SourceNotFoundError, TioDataError) as exc:
            findings.append(
                Finding(
                    level="error",
                    path=spec.path,
                    problem=str(exc),
                    fix=missing_fix(self.tree_paths, spec, adapter, cat_name),
                )
            )
            return self._result(name, spec, cat_name, findings, adapter=adapter)
        files = self._inputs(spec, adapter, cat_name, inputs, findings)
        missing_entries(self.tree_paths, spec, cat_name, findings)
        sampled = self._sample(adapter, inputs, findings)
        return self._result(
            name,
            spec,
            cat_name,
            findings,
            adapter=adapter,
            inputs=inputs,
            files=files,
            sampled=sampled,
        )

    def _result(
        self,
        name: str,
        spec: SourceSpec,
        cat_name: str | None,
        findings: list[Finding],
        *,
        adapter: Adapter | None = None,
        inputs: list[InputFile] | None = None,
        files: list[FileCheck] | None = None,
        sampled: tuple[int, int, int, Counter[str]] | None = None,
    ) -> SourceCheck:
        records, images, found, rejected = sampled or (0, 0, 0, Counter())
        folders = {}
        if adapter is not None:
            folders = dict(adapter.archive_folders())
            for documented, used in folders.items():
                if documented != used:
                    findings.append(
                        Finding(
                            level="info",
                            path=used + "/",
                            problem=f"found {used}/: expected under "
                            f"{documented.rsplit('/', 1)[0]}/; it is used as it is",
                        )
                    )
        return SourceCheck(
            source=name,
            adapter=spec.adapter,
            catalog_source=cat_name,
            folder=spec.path,
            layouts=sorted({f.layout for f in inputs or []}),
            splits=sorted({f.split for f in inputs or []}),
            files=files or [],
            image_folders=folders,
            records_sampled=records,
            images_sampled=images,
            images_found=found,
            rejected_by_reason=dict(sorted(rejected.items())),
            findings=findings,
            ok=not any(f.level == "error" for f in findings),
        )

    def _inputs(
        self,
        spec: SourceSpec,
        adapter: Adapter,
        cat_name: str | None,
        inputs: list[InputFile],
        findings: list[Finding],
    ) -> list[FileCheck]:
        by_path = self.tree_paths.entries_by_path(spec, adapter, cat_name)
        out: list[FileCheck] = []
        done: set[Path] = set()
        for f in inputs:
            for path, role in [(f.path, "records"), *((p, "side") for p in adapter.side_files(f))]:
                if path in done:
                    continue
                done.add(path)
                entry = by_path.get(self.tree_paths.rel(path))
                out.append(self.file(path, role, entry, findings))  # type: ignore[arg-type]
        if self.deep:  # the archives kept beside what they extracted
            for rel, entry in sorted(self.tree_paths.archives(spec, adapter, cat_name).items()):
                path = self.root / rel
                if path.is_file() and path not in done:
                    out.append(self.file(path, "archive", entry, findings))
        return out

    # -------------------------------------------------------------- records sample

    def _sample(
        self, adapter: Adapter, inputs: list[InputFile], findings: list[Finding]
    ) -> tuple[int, int, int, Counter[str]]:
        """(records, images, images found, rejects by reason) of a sample of records (all
        with ``deep``), read through the adapter with image headers only."""
        firsts = [f for f in inputs if f.part == 0]
        if not self.deep:
            firsts = self._sampled_files(adapter, firsts, findings)
        records = images = found = 0
        rejected: Counter[str] = Counter()
        limits = self.recipe.limits
        prober = ImageProber(limits.max_image_bytes, limits.max_image_pixels, decode=False)
        with tempfile.TemporaryDirectory(prefix="tio-check-") as tmp:
            ctx = ReadContext(
                sources_root=self.root,
                images_dir=Path(tmp),
                train_split=self.recipe.train_split,
                limits=limits,
                prober=prober,
            )
            for f in firsts:
                whole = [f] if not self.deep else [g for g in inputs if g.path == f.path]
                for part in whole:
                    items = adapter.read(part, ctx)
                    if not self.deep:
                        items = itertools.islice(items, SAMPLE_RECORDS)
                    try:
                        for item in items:
                            if isinstance(item, Reject):
                                rejected[item.reason] += 1
                                images += item.reason in IMAGE_REASONS
                                known = any(
                                    f.path == item.file and f.problem.startswith("unreadable")
                                    for f in findings
                                )
                                if item.reason == "file_unreadable" and not known:
                                    findings.append(
                                        Finding(
                                            level="error",
                                            path=item.file,
                                            problem=f"unreadable: {item.detail}",
                                            fix="download it again",
                                        )
                                    )
                            elif not isinstance(item, Retraction):
                                records += 1
                                images += 1
                                found += 1
                    except TioDataError as exc:
                        findings.append(
                            Finding(level="error", path=part.rel, problem=str(exc), fix=None)
                        )
        records += sum(rejected.values())
        missing = images - found
        if missing:
            findings.append(
                Finding(
                    level="error",
                    path=self.tree_paths.rel(adapter.image_root),
                    problem=f"{missing} of {images} images of the "
                    f"{'records' if self.deep else 'sampled records'} are missing or unreadable "
                    f"(image folder {self.tree_paths.rel(adapter.image_root)}/)",
                    fix=self._image_fix(adapter),
                )
            )
        return records, images, found, rejected

    def _sampled_files(
        self, adapter: Adapter, firsts: list[InputFile], findings: list[Finding]
    ) -> list[InputFile]:
        """The files a default check samples: those of at most :data:`SAMPLE_MAX_BYTES`
        and the smallest (a big streamed document yields its first records at once),
        unless reading its first record means reading big side files (RefCOCO's
        ``instances.json``): then none, said, and ``--deep`` reads them."""
        by_size = sorted(firsts, key=lambda f: _size(f.path))
        chosen = []
        for i, f in enumerate(by_size):
            sides = sum(_size(p) for p in adapter.side_files(f))
            if sides <= SAMPLE_MAX_BYTES and (i == 0 or _size(f.path) <= SAMPLE_MAX_BYTES):
                chosen.append(f)
        if firsts and not chosen:
            findings.append(
                Finding(
                    level="info",
                    path=by_size[0].rel,
                    problem="records not sampled: reading one means reading side files of "
                    f"more than {SAMPLE_MAX_BYTES >> 20} MiB",
                    fix="tio-data sources check --deep reads every record",
                )
            )
        return chosen

    def _image_fix(self, adapter: Adapter) -> str:
        """The tree problems under the image folder (what explains missing images), else
        where the images are published."""
        folder = self.tree_paths.rel(adapter.image_root)
        names = {n for _, group in adapter.documented_bases() for n in group}
        known = [
            p
            for p, _ in self.tree
            if p is not None
            and p.startswith(folder + "/")
            and any(part in names or part.removesuffix(".zip") in names for part in p.split("/"))
        ]
        if known:
            return f"see the problems of {', '.join(sorted(set(known)))} below"
        return (
            "get the image archives the catalog lists for this source (tio-data sources "
            f"list) and extract them under {folder}/"
        )


def _record(checker: _Checker, findings: list[Finding]) -> None:
    """Every checked file without an error of its own into the lock (origin ``local``,
    or the one already recorded when the file is unchanged)."""
    bad = {f.path for f in findings if f.level == "error"}
    lock = checker.lock
    for path, check in sorted(checker.seen_files.items()):
        if check.bytes is None or check.path in bad or not path.is_relative_to(checker.root):
            continue
        old = lock.get(check.path)
        if old is not None and lockfile.changed(checker.root, old) is None:
            continue
        entry = lockfile.entry_for(
            checker.root, check.path, "local", sha256=checker.hashed.get(path), entry=check.entry
        )
        lock = lock.record(entry)
    lockfile.save(checker.root, lock)


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def check_sources(
    recipe: Recipe,
    sources_dir: Path,
    catalog: Catalog,
    *,
    deep: bool = False,
    strict: bool = False,
    recipe_name: str | None = None,
    record_lock: bool = False,
) -> CheckReport:
    """Check the tree ``sources_dir`` for ``recipe``.
    ``record_lock``: afterwards, record every file checked whole (present and readable)
    in ``sources.lock.json`` (hashing those not hashed yet), so that a later check sees
    any change; files already locked and unchanged keep their entry (and origin).

    Why: a build finds a missing or misplaced file one error at a time, each after a scan. The
    check looks at everything a recipe needs at once and names each problem with its fix.

    What it does per recipe source, by default in seconds on a full tree:

    * the adapter lists its inputs (``discover``: stats and headers), so "a build can run" is
      decided by the code the build runs;
    * before that, the mistakes downloads produce are looked for in the tree: an archive not
      extracted, a folder one level too deep, an archive folder unpacked beside its documented
      place (read there: said, not an error), a refs file of another ``split_by``, a V7 class
      list beside V6 box files;
    * every input and side file: present, a regular file, its tail as its format ends (a JSON
      document ends with ``}``/``]``, parquet with ``PAR1``, a pickle with ``.``, a zip with
      its end record: a truncated download is seen without reading it), its size against the
      catalog's published one, and against ``sources.lock.json`` (a file whose size or mtime
      changed since is hashed and compared);
    * a sample of records read through the adapter (the smallest input files, a few records
      each, image headers only): how many of their images exist, and what else is rejected.

    ``deep`` hashes every file (against the catalog's sha256 and the lock) and reads every
    record, checking that every referenced image exists. A file that differs from the
    published one is a warning naming both values (another release, a subset), an error with
    ``strict``. The report is :class:`CheckReport` (``schemas/sources_check.schema.json``).
    """
    root = Path(sources_dir)
    top: list[Finding] = []
    if not root.is_dir():
        top.append(
            Finding(
                level="error",
                path=str(root),
                problem="the sources folder does not exist",
                fix="create it and fetch the sources: tio-data sources fetch --recipe R --to DIR",
            )
        )
        return CheckReport(
            recipe=recipe_name or recipe.name,
            sources_root=str(root),
            deep=deep,
            strict=strict,
            demo_tree=False,
            lock=False,
            sources=[],
            findings=top,
            errors=1,
            warnings=0,
            ok=False,
        )
    checker = _Checker(recipe, root, catalog, deep=deep, strict=strict)
    results = [checker.source(name, spec) for name, spec in sorted(recipe.sources.items())]
    top += list(checker.tree.values())
    top += _split_findings(recipe, results)
    if checker.demo:
        top.append(
            Finding(
                level="info",
                path="DEMO.md",
                problem="a demo tree: sizes and checksums are not compared with the catalog",
            )
        )
    every = top + [f for r in results for f in r.findings]
    errors = sum(f.level == "error" for f in every)
    if record_lock:
        _record(checker, every)
    return CheckReport(
        recipe=recipe_name or recipe.name,
        sources_root=str(root),
        deep=deep,
        strict=strict,
        demo_tree=checker.demo,
        lock=checker.has_lock,
        sources=results,
        findings=top,
        errors=errors,
        warnings=sum(f.level == "warning" for f in every),
        ok=errors == 0,
    )


def _split_findings(recipe: Recipe, results: list[SourceCheck]) -> list[Finding]:
    """Every output split draws from sources that have it (what the build checks first);
    the fix names the source's missing files."""
    have = {r.source: set(r.splits) for r in results if r.layouts}
    missing = {
        r.source: [f"{f.path}: {f.fix}" for f in r.findings if f.problem.startswith("missing (")]
        for r in results
    }
    out = []
    pairs = {(split, e.source) for split, spec in recipe.splits.items() for e in spec.tasks}
    for split, source in sorted(pairs):
        if source in have and split not in have[source]:
            found = ", ".join(sorted(have[source])) or "none"
            get = "; ".join(missing[source]) or (
                "add the split's file (tio-data sources list shows each source's files)"
            )
            out.append(
                Finding(
                    level="error",
                    path=recipe.sources[source].path,
                    problem=f"splits.{split}: source {source!r} has no {split} files "
                    f"(it has: {found})",
                    fix=get,
                )
            )
    return out
