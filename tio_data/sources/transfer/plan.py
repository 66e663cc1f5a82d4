"""The fetch plan: what a recipe needs from the catalog, as typed transfer items."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

from tio_data.adapters import get_adapter
from tio_data.adapters.base import ARCHIVE_FOLDERS
from tio_data.config.recipe import Recipe, SourceSpec
from tio_data.errors import TioDataError
from tio_data.sources import lock as lockfile
from tio_data.sources.catalog import Catalog, Entry, HubOrigin
from tio_data.sources.transfer.archives import is_extracted
from tio_data.sources.transfer.http import HttpFile
from tio_data.sources.transfer.hub import (
    HubError,
    HubFile,
    HubRepo,
    hub_origin,
    list_files,
    resolve_revision,
)
from tio_data.sources.transfer.openimages_ids import requests_from_tree
from tio_data.sources.transfer.s3 import ESTIMATED_IMAGE_BYTES, BucketSpec, looks_complete_jpeg

Book = dict[str, lockfile.LockEntry]  # the lock's entries by path


class PlanError(TioDataError):
    """A fetch that cannot be planned (an unknown --only source, ...)."""


@dataclass(frozen=True, kw_only=True)
class Item:
    """One thing to fetch. ``dest`` is relative to the sources folder; ``bytes`` is what
    is left to transfer and ``disk_bytes`` what it takes on disk (None: not published)."""

    entry: str
    sources: tuple[str, ...]
    dest: str
    origin: str
    bytes: int | None
    disk_bytes: int | None
    done: bool
    note: str = ""


@dataclass(frozen=True, kw_only=True)
class HttpItem(Item):
    file: HttpFile
    extract_to: str | None = None  # an archive: the folder it is extracted in


@dataclass(frozen=True, kw_only=True)
class HubItem(Item):
    repo: HubRepo
    files: tuple[HubFile, ...] = ()
    problem: str | None = None  # the listing failed: the fetch reports it


@dataclass(frozen=True, kw_only=True)
class ImagesItem(Item):
    bucket: BucketSpec
    image_specs: tuple[tuple[str, SourceSpec], ...]  # the recipe sources whose images
    images: int | None = None  # how many are still missing, when known


@dataclass(frozen=True, kw_only=True)
class ManualItem(Item):
    instruction: str
    url: str | None = None


@dataclass(frozen=True)
class Plan:
    root: Path
    items: tuple[Item, ...]
    not_in_catalog: tuple[str, ...] = ()  # recipe sources the catalog does not know

    @property
    def todo(self) -> list[Item]:
        return [i for i in self.items if not i.done and not isinstance(i, ManualItem)]

    @property
    def manual(self) -> list[ManualItem]:
        return [i for i in self.items if isinstance(i, ManualItem) and not i.done]

    @property
    def download_bytes(self) -> int:
        return sum(i.bytes or 0 for i in self.todo)

    @property
    def disk_bytes(self) -> int:
        return sum(i.disk_bytes or 0 for i in self.todo)

    @property
    def unknown_sizes(self) -> list[Item]:
        return [i for i in self.todo if i.bytes is None]


@dataclass
class _Wanted:
    entry: Entry
    dest: str
    provides: list[str]
    sources: list[tuple[str, SourceSpec]] = field(default_factory=list)
    local_dir: str = ""  # hub entries: the source folder the repo paths go under


def make_plan(
    recipe: Recipe,
    root: Path,
    catalog: Catalog,
    *,
    only: Iterable[str] | None = None,
    hub_endpoint: str | None = None,
    s3_endpoint: str | None = None,
    keep_archives: bool = False,
) -> Plan:
    """The plan of ``recipe`` into the sources folder ``root`` (see the module docstring).

    Why a plan first: a user should see what will be fetched, from where, and how many
    bytes, before a single byte is (``--dry-run``), the free disk must be checked against the
    sizes before starting, and a rerun must know what is already done without fetching it
    again. Each item says what (a catalog entry), from where, how many bytes, where it goes
    (relative to the sources folder) and whether it is done:

    * per recipe source, the entries of the catalog layout already (partly) on disk, else of
      the source's default layout, and the entries of its images (COCO zips, the OpenImages
      bucket); an entry several sources need is one item;
    * paths are the catalog's (each source's default folder) moved under the recipe's
      ``path`` (the source's own files) or ``images`` (its images), as ``sources check``
      reads them;
    * done: an archive whose extraction marker is there (or whose ``provides`` are all there
      without a download in progress); a file whose lock entry is unchanged (size and mtime:
      nothing is hashed); hub files all in the lock at the commit; a manual entry whose
      ``provides`` exist. The images' count is known once the files naming them are there.
    """
    names = sorted(recipe.sources)
    if only:
        unknown = sorted(set(only) - set(names))
        if unknown:
            raise PlanError(
                f"--only {', '.join(unknown)}: not a source of recipe {recipe.name!r} "
                f"(its sources: {', '.join(names)})"
            )
        names = [n for n in names if n in set(only)]
    wanted: dict[tuple[str, str], _Wanted] = {}
    missing: list[str] = []
    for name in names:
        spec = recipe.sources[name]
        cat = catalog.source_for(spec)
        if cat is None:
            missing.append(name)
            continue
        adapter = get_adapter(spec.adapter)(name, spec, root)
        image_root = _rel(adapter.image_root, root)
        for entry in catalog.entries_of(cat, _layout_for(catalog, cat, spec, root)):
            _want(wanted, entry, name, spec, partial(_own, catalog, cat, spec), spec.path)
        for image_entry in catalog.sources[cat].images:
            entry = catalog.entry(image_entry)
            _want(wanted, entry, name, spec, partial(_image, catalog, entry, image_root))
    lock = lockfile.load(root) if root.is_dir() else lockfile.SourcesLock()
    book = {f.path: f for f in lock.files}
    items = [
        _item(w, root, book, hub_endpoint, s3_endpoint, keep_archives)
        for w in sorted(wanted.values(), key=lambda w: (w.dest, w.entry.id))
    ]
    return Plan(root, tuple(items), tuple(missing))


def _want(
    wanted: dict[tuple[str, str], _Wanted],
    entry: Entry,
    name: str,
    spec: SourceSpec,
    move: Callable[[str], str],
    local_dir: str = "",
) -> None:
    dest = move(entry.path)
    key = (entry.id, dest)
    if key not in wanted:
        wanted[key] = _Wanted(entry, dest, [move(p) for p in entry.provided], local_dir=local_dir)
    wanted[key].sources.append((name, spec))


def _layout_for(catalog: Catalog, cat: str, spec: SourceSpec, root: Path) -> str:
    """The catalog layout with most of its files on disk (a tree holding another layout
    than the default must not get a second copy: an adapter refuses two forms of the same
    records), else the source's default."""
    best, best_present = catalog.sources[cat].default_layout, 0
    for layout in catalog.layouts_of(cat):
        present = sum(
            (root / _own(catalog, cat, spec, p)).exists()
            for entry in catalog.entries_of(cat, layout)
            for p in entry.provided
        )
        if present > best_present:
            best, best_present = layout, present
    return best


def _own(catalog: Catalog, cat: str, spec: SourceSpec, path: str) -> str:
    """A catalog path under the source's default folder, under the recipe's ``path``."""
    default = catalog.sources[cat].folder.rstrip("/") + "/"
    if path.startswith(default):
        return spec.path.rstrip("/") + "/" + path[len(default) :]
    return path


def _image(catalog: Catalog, entry: Entry, image_root: str, path: str) -> str:
    """An image entry's path under the recipe source's image folder (``images``)."""
    folder = catalog.sources[entry.source].folder.rstrip("/") + "/"
    if path.startswith(folder):
        return image_root.rstrip("/") + "/" + path[len(folder) :]
    return path


def _rel(path: Path, root: Path) -> str:
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return str(path)


# --------------------------------------------------------------------------- items


def _item(
    w: _Wanted,
    root: Path,
    book: Book,
    hub_endpoint: str | None,
    s3_endpoint: str | None,
    keep_archives: bool,
) -> Item:
    e, origin = w.entry, w.entry.origin
    common = {"entry": e.id, "sources": tuple(sorted({n for n, _ in w.sources})), "dest": w.dest}
    if origin.type == "http":
        return _http_item(w, root, book, keep_archives, common)
    if origin.type == "hub":
        return _hub_item(w, origin, root, book, hub_endpoint, common)
    if origin.type == "bucket":
        spec = BucketSpec(bucket=origin.bucket, key=origin.key, endpoint=s3_endpoint)
        return _images_item(w, spec, root, book, common)
    done = all((root / p).exists() for p in w.provides)
    return ManualItem(
        **common,
        origin=origin.url or "by hand",
        bytes=None,
        disk_bytes=e.size_hint,
        done=done,
        note=origin.instruction,
        instruction=origin.instruction,
        url=origin.url,
    )


def _http_item(
    w: _Wanted, root: Path, book: Book, keep_archives: bool, common: dict[str, Any]
) -> HttpItem:
    e = w.entry
    assert e.origin.type == "http"
    dest = root / w.dest
    file = HttpFile(tuple(e.origin.urls), dest, e.bytes, e.sha256)
    size = e.size_hint
    left = None if size is None else max(0, size - _size(file.partial))
    if e.archive is not None:
        target = dest.parent
        staging = target / f".{dest.name}.extracting"
        done = is_extracted(dest.name, target, size=e.bytes, sha256=e.sha256) or (
            not dest.exists()
            and not file.partial.exists()
            and not staging.exists()
            and all(_provided(root, p) for p in w.provides)
        )
        if dest.exists() and _locked(book, root, w.dest, e):
            left = 0
        disk = None if size is None else size * (2 if keep_archives else 1)
        return HttpItem(
            **common,
            origin=e.origin.urls[0],
            bytes=0 if done else left,
            disk_bytes=0 if done else disk,
            done=done,
            note=f"extract in {_rel(target, root)}/",
            file=file,
            extract_to=_rel(target, root),
        )
    done = _locked(book, root, w.dest, e)
    return HttpItem(
        **common,
        origin=e.origin.urls[0],
        bytes=0 if done else left,
        disk_bytes=0 if done else size,
        done=done,
        file=file,
    )


def _provided(root: Path, rel: str) -> bool:
    """``rel`` is there, or (an official archive folder) where unzipping it puts it and
    the adapters read it too: beside its documented parent, or at the sources root."""
    path = root / rel
    if path.exists():
        return True
    name = path.name
    return name in ARCHIVE_FOLDERS and (
        (path.parent.parent / name).is_dir() or (root / name).is_dir()
    )


def _locked(book: Book, root: Path, rel: str, e: Entry) -> bool:
    """In the lock, unchanged since (size and mtime), and the published file if known."""
    locked = book.get(rel)
    if locked is None or lockfile.changed(root, locked) is not None:
        return False
    if e.bytes is not None and locked.bytes != e.bytes:
        return False
    return e.sha256 is None or locked.sha256 == e.sha256


def _hub_item(
    w: _Wanted,
    origin: HubOrigin,
    root: Path,
    book: Book,
    endpoint: str | None,
    common: dict[str, Any],
) -> HubItem:
    e = w.entry
    local = root / w.local_dir
    prefix = f"hf://{origin.repo_type}s/{origin.repo}@"
    mine = [f for f in book.values() if f.entry == e.id and f.origin.startswith(prefix)]
    pinned = sorted({f.origin[len(prefix) :].split("/", 1)[0] for f in mine})
    item = HubItem(
        **common,
        origin=f"hub {origin.repo}@{origin.revision or 'default branch'}: {origin.files}",
        bytes=e.size_hint,
        disk_bytes=e.size_hint,
        done=False,
        repo=HubRepo(origin.repo, origin.revision or "", local, (origin.files,), origin.repo_type),
    )
    try:
        revision = (
            pinned[0]
            if len(pinned) == 1
            else resolve_revision(
                origin.repo, origin.revision, endpoint=endpoint, repo_type=origin.repo_type
            )
        )
        repo = replace(item.repo, revision=revision)
        at = [f for f in mine if f.origin.startswith(f"{prefix}{revision}/")]
        if at and all(lockfile.changed(root, f) is None for f in at):
            return replace(
                item,
                repo=repo,
                bytes=0,
                disk_bytes=0,
                done=True,
                origin=_hub_phrase(origin, revision),
            )
        files = list_files(repo, endpoint=endpoint)
    except HubError as exc:
        return replace(item, problem=str(exc), note=f"cannot list: {exc}")
    if not files:
        return replace(
            item, repo=repo, problem=f"hub {origin.repo}@{revision}: no file matches {origin.files}"
        )
    if e.sha256 is not None and len(files) == 1:
        files = [replace(files[0], sha256=e.sha256)]
    todo = [f for f in files if not _hub_locked(book, root, local, f, repo)]
    left = sum(f.size or 0 for f in todo)
    return replace(
        item,
        repo=repo,
        files=tuple(files),
        origin=_hub_phrase(origin, revision),
        bytes=left,
        disk_bytes=left,
        done=not todo,
        note=f"{len(files)} file(s)",
    )


def _hub_phrase(origin: HubOrigin, revision: str) -> str:
    return f"hub {origin.repo}@{revision[:12]}: {origin.files}"


def _hub_locked(book: Book, root: Path, local: Path, f: HubFile, repo: HubRepo) -> bool:
    rel = _rel(local / f.path, root)
    locked = book.get(rel)
    return (
        locked is not None
        and locked.origin == hub_origin(repo.repo, repo.revision, f.path, repo.repo_type)
        and lockfile.changed(root, locked) is None
        and (f.sha256 is None or locked.sha256 == f.sha256)
    )


def _images_item(
    w: _Wanted, spec: BucketSpec, root: Path, book: Book, common: dict[str, Any]
) -> ImagesItem:
    """The images known now (from the files on disk); the fetch counts again after the
    files that name them are in place."""
    specs = tuple(sorted({n: s for n, s in w.sources}.items()))
    origin = f"s3://{spec.bucket}/{spec.key}" + (f" at {spec.endpoint}" if spec.endpoint else "")
    count: int | None = None
    note = "the images the recipe's records name (counted once their files are in place)"
    if root.is_dir():
        try:
            found = requests_from_tree(root, dict(specs))
        except TioDataError:
            found = {}
        present = _images_present(found, root, book)
        count = sum(len(reqs) for reqs in found.values()) - present
        if found:
            note = f"{count} image(s) missing of {count + present} the records name"
    size = None if count is None else count * ESTIMATED_IMAGE_BYTES
    return ImagesItem(
        **common,
        origin=origin,
        bytes=size,
        disk_bytes=size,
        done=count == 0,  # the fetch counts again: files fetched now may name more
        note=note + (f" (about {ESTIMATED_IMAGE_BYTES:,} bytes each)" if count else ""),
        bucket=spec,
        image_specs=specs,
        images=count,
    )


def _images_present(found: dict, root: Path, book: Book) -> int:
    n = 0
    for image_root, reqs in found.items():
        for req in reqs:
            for split in req.splits:
                path = image_root / split / f"{req.image_id}.jpg"
                locked = book.get(_rel(path, root))
                ok = locked is not None and lockfile.changed(root, locked) is None
                if ok or (locked is None and path.is_file() and looks_complete_jpeg(path)):
                    n += 1
                    break
    return n


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0
