"""``tio-data sources check``: is a sources tree complete, readable and laid out as the
adapters read it, and if not, what exactly to do.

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

from __future__ import annotations

import itertools
import os
import tempfile
from collections import Counter
from pathlib import Path
from typing import Literal

from tio_data.adapters import get_adapter
from tio_data.adapters.base import (
    ARCHIVE_FOLDERS,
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
        self.demo = (root / "DEMO.md").is_file()
        self.lock = lockfile.load(root)
        self.has_lock = (root / lockfile.LOCK_NAME).is_file()
        self.hashed: dict[Path, str] = {}
        # problems of folders several sources share (coco/): reported once, for the tree
        self.tree: dict[tuple[str | None, str], Finding] = {}
        self.seen_files: dict[Path, FileCheck] = {}

    # -------------------------------------------------------------- paths

    def rel(self, path: Path) -> str:
        try:
            return path.relative_to(self.root).as_posix()
        except ValueError:
            return str(path)

    def rebased(self, spec: SourceSpec, cat_source: str | None, path: str) -> str:
        """A catalog path (under a source's default folder) under the recipe's folders:
        the source's own under ``path``, an image entry's under ``images``."""
        if cat_source is None:
            return path
        default = self.catalog.sources[cat_source].folder.rstrip("/") + "/"
        if path.startswith(default):
            return spec.path.rstrip("/") + "/" + path[len(default) :]
        return path

    def image_rebased(self, adapter: Adapter, entry: Entry, path: str | None = None) -> str:
        """An image entry's path (its own ``path`` by default) under the recipe source's
        image folder (``images``) instead of the image source's default folder."""
        path = entry.path if path is None else path
        folder = self.catalog.sources[entry.source].folder.rstrip("/") + "/"
        if path.startswith(folder):
            return self.rel(adapter.image_root) + "/" + path[len(folder) :]
        return path

    def entry_path(
        self, spec: SourceSpec, adapter: Adapter, cat_name: str | None, entry: Entry, path: str
    ) -> str:
        """A path of ``entry`` in this tree: the source's own under the recipe's ``path``,
        an image entry's under the recipe's ``images``."""
        if entry.source == cat_name:
            return self.rebased(spec, cat_name, path)
        return self.image_rebased(adapter, entry, path)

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
        rel = self.rel(path)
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
        self._layout_mistakes(spec, adapter, cat_name, mistakes)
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
                    fix=self._missing_fix(spec, adapter, cat_name),
                )
            )
            return self._result(name, spec, cat_name, findings, adapter=adapter)
        files = self._inputs(spec, adapter, cat_name, inputs, findings)
        self._missing_entries(spec, cat_name, findings)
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
        by_path = self._entries_by_path(spec, adapter, cat_name)
        out: list[FileCheck] = []
        done: set[Path] = set()
        for f in inputs:
            for path, role in [(f.path, "records"), *((p, "side") for p in adapter.side_files(f))]:
                if path in done:
                    continue
                done.add(path)
                entry = by_path.get(self.rel(path))
                out.append(self.file(path, role, entry, findings))  # type: ignore[arg-type]
        if self.deep:  # the archives kept beside what they extracted
            for rel, entry in sorted(self._archives(spec, adapter, cat_name).items()):
                path = self.root / rel
                if path.is_file() and path not in done:
                    out.append(self.file(path, "archive", entry, findings))
        return out

    def _entries_by_path(
        self, spec: SourceSpec, adapter: Adapter, cat_name: str | None
    ) -> dict[str, Entry]:
        found: dict[str, Entry] = {}
        if cat_name is None:
            return found
        for entry in self.catalog.entries_of(cat_name):
            for p in entry.provided:
                found[self.rebased(spec, cat_name, p)] = entry
        return found

    def _archives(
        self, spec: SourceSpec, adapter: Adapter, cat_name: str | None
    ) -> dict[str, Entry]:
        """Archive entries of the source and of its images: rebased path -> entry."""
        out: dict[str, Entry] = {}
        if cat_name is None:
            return out
        for entry in self.catalog.entries_of(cat_name):
            if entry.archive is not None:
                out[self.rebased(spec, cat_name, entry.path)] = entry
        for image_id in self.catalog.sources[cat_name].images:
            entry = self.catalog.entry(image_id)
            if entry.archive is not None:
                out[self.image_rebased(adapter, entry)] = entry
        return out

    # -------------------------------------------------------------- diagnoses

    def _layout_mistakes(
        self, spec: SourceSpec, adapter: Adapter, cat_name: str | None, findings: list[Finding]
    ) -> None:
        self._unextracted(spec, adapter, cat_name, findings)
        self._too_deep(adapter, findings)
        if spec.adapter == "refcoco":
            self._refs_split_by(adapter, findings)
        if spec.adapter == "openimages":
            self._class_list_version(adapter, findings)

    def _unextracted(
        self, spec: SourceSpec, adapter: Adapter, cat_name: str | None, findings: list[Finding]
    ) -> None:
        """An archive on disk whose content is not: say to extract it, and where."""
        for rel, entry in sorted(self._archives(spec, adapter, cat_name).items()):
            archive = self.root / rel
            if not archive.is_file() or entry.archive is None:
                continue
            missing = []
            for p in entry.archive.provides:
                there = self.root / self.entry_path(spec, adapter, cat_name, entry, p)
                name = there.name
                if name in ARCHIVE_FOLDERS:
                    there = adapter.folder_base(name, there.parent) / name
                if not there.exists():
                    missing.append(self.rel(there) + ("/" if p.endswith("/") else ""))
            base = archive.parent
            if missing:
                findings.append(
                    Finding(
                        level="error",
                        path=rel,
                        problem=f"{archive.name} is not extracted ({', '.join(missing)} missing)",
                        fix=f"unzip it in {self.rel(base)}/: cd {self.rel(base)} && "
                        f"unzip {archive.name}",
                    )
                )

    def _too_deep(self, adapter: Adapter, findings: list[Finding]) -> None:
        """``X/X/`` where ``X/`` was expected: an archive extracted into a folder of its
        own name."""
        bases = [b for b, _ in adapter.documented_bases()]
        for base in dict.fromkeys((*bases, adapter.root, self.root)):
            for name in sorted(ARCHIVE_FOLDERS):
                outer = base / name
                inner = outer / name
                if inner.is_dir():
                    findings.append(
                        Finding(
                            level="error",
                            path=self.rel(inner) + "/",
                            problem="images one level too deep: "
                            f"found {self.rel(inner)}/, expected its files in {self.rel(outer)}/",
                            fix=f"mv {self.rel(inner)}/* {self.rel(outer)}/ && rmdir "
                            f"{self.rel(inner)}",
                        )
                    )

    def _refs_split_by(self, adapter: Adapter, findings: list[Finding]) -> None:
        want = adapter.options.get("split_by")
        if want in (None, "auto") or not adapter.root.is_dir():
            return
        present = sorted(p.name[len("refs(") : -len(").p")] for p in adapter.root.glob("refs(*).p"))
        if present and want not in present:
            have = ", ".join(f"refs({p}).p" for p in present)
            findings.append(
                Finding(
                    level="error",
                    path=self.rel(adapter.root),
                    problem=f"{have} present, recipe asks for {want} (options.split_by)",
                    fix=f"set options.split_by: {present[0]} (or auto), or add refs({want}).p "
                    "from the refer release",
                )
            )

    def _class_list_version(self, adapter: Adapter, findings: list[Finding]) -> None:
        root = adapter.root
        v7 = (root / "oidv7-class-descriptions-boxable.csv").is_file()
        v6_boxes = (root / "oidv6-train-annotations-bbox.csv").is_file() or (
            root / "train-annotations-bbox.csv"
        ).is_file()
        if v7 and v6_boxes and not (root / "class-descriptions-boxable.csv").is_file():
            findings.append(
                Finding(
                    level="warning",
                    path=self.rel(root / "oidv7-class-descriptions-boxable.csv"),
                    problem="class list is V7, file names V6: the category names are V7's "
                    "disambiguated ones (e.g. 'Ball (Object)'), not the V6 names TiO drew from",
                    fix="for TiO's names put V6's class-descriptions-boxable.csv there instead",
                )
            )

    def _missing_entries(
        self, spec: SourceSpec, cat_name: str | None, findings: list[Finding]
    ) -> None:
        """The files of the catalog layout found (the one with most of its files on disk)
        that are not there, each with where it is published. A warning: whether the
        build needs it is the split check's to say (see :func:`_split_findings`)."""
        if cat_name is None:
            return
        by_layout: dict[str, tuple[int, list[tuple[str, Entry]]]] = {}
        for layout in self.catalog.layouts_of(cat_name):
            present, missing = 0, []
            for entry in self.catalog.entries_of(cat_name, layout):
                for p in entry.provided:
                    rel = self.rebased(spec, cat_name, p)
                    there = self.root / rel
                    name = there.name
                    if name in ARCHIVE_FOLDERS and not there.exists():
                        there = there.parent.parent / name  # unzipped beside images/
                    if there.exists():
                        present += 1
                    else:
                        missing.append((rel, entry))
            by_layout[layout] = (present, missing)
        if not by_layout:
            return
        present, missing = max(by_layout.values(), key=lambda v: v[0])
        if present == 0:
            return
        for rel, entry in missing:
            findings.append(
                Finding(
                    level="warning",
                    path=rel,
                    problem=f"missing ({entry.id} of the catalog)",
                    fix=describe_origin(entry),
                )
            )

    def _missing_fix(self, spec: SourceSpec, adapter: Adapter, cat_name: str | None) -> str | None:
        """What to get for a source whose files are missing: its default layout's entries
        (and images) that are not on disk, each with where it is published."""
        if cat_name is None:
            return None
        source = self.catalog.sources[cat_name]
        wanted = self.catalog.entries_of(cat_name, source.default_layout)
        wanted += [self.catalog.entry(i) for i in source.images]
        steps = []
        for entry in wanted:
            if entry.source != cat_name:
                continue  # an image entry: the sample of records says what is missing
            provided = [self.rebased(spec, cat_name, p) for p in entry.provided]
            if all((self.root / p).exists() for p in provided):
                continue
            steps.append(f"{', '.join(provided)}: {describe_origin(entry)}")
        return "; ".join(steps) or None

    # -------------------------------------------------------------- records sample

    def _sample(
        self, adapter: Adapter, inputs: list[InputFile], findings: list[Finding]
    ) -> tuple[int, int, int, Counter[str]]:
        """(records, images, images found, rejects by reason) of a sample of records (all
        with ``deep``), read through the adapter with image headers only."""
        firsts = [f for f in inputs if f.part == 0]
        if not self.deep:
            by_size = sorted(firsts, key=lambda f: _size(f.path))
            firsts = [
                f for i, f in enumerate(by_size) if i == 0 or _size(f.path) <= SAMPLE_MAX_BYTES
            ]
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
                    path=self.rel(adapter.image_root),
                    problem=f"{missing} of {images} images of the "
                    f"{'records' if self.deep else 'sampled records'} are missing or unreadable "
                    f"(image folder {self.rel(adapter.image_root)}/)",
                    fix=self._image_fix(adapter),
                )
            )
        return records, images, found, rejected

    def _image_fix(self, adapter: Adapter) -> str:
        """The tree problems under the image folder (what explains missing images), else
        where the images are published."""
        folder = self.rel(adapter.image_root)
        known = [p for p, _ in self.tree if p is not None and p.startswith(folder + "/")]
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


def describe_origin(entry: Entry) -> str:
    """Where an entry is published, in one phrase (for a fix)."""
    o = entry.origin
    size = f" ({entry.size_hint:,} bytes)" if entry.size_hint else ""
    if o.type == "http":
        name = o.urls[0].rsplit("/", 1)[-1]
        unzip = f", then unzip {name}" if entry.archive else ""
        return f"download {o.urls[0]}{size}{unzip}"
    if o.type == "hub":
        rev = f"@{o.revision}" if o.revision else ""
        return f"hub {o.repo_type} {o.repo}{rev}: {o.files}{size}"
    if o.type == "bucket":
        return f"s3://{o.bucket}/{o.key} (only the images the recipe uses)"
    return f"by hand: {o.instruction}"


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
    """Check the tree ``sources_dir`` for ``recipe`` (see the module docstring).
    ``record_lock``: afterwards, record every file checked whole (present and readable)
    in ``sources.lock.json`` (hashing those not hashed yet), so that a later check sees
    any change; files already locked and unchanged keep their entry (and origin)."""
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
