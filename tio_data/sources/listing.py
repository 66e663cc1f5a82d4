"""``tio-data sources list``: what a recipe needs, per source, before anything is fetched:
files, where each is published, sizes, the total download and the disk needed after
extraction, licences, and which parts need a manual step.

Why: the first hour with an empty disk is deciding what to get; the catalog knows it, so
the listing is the catalog read through the recipe (each recipe source's default layout
and the image archives its records use, each counted once however many sources share it).
"""

from __future__ import annotations

from pydantic import Field

from tio_data.config.recipe import Recipe, SourceSpec
from tio_data.core.models import FrozenModel
from tio_data.sources.catalog import Catalog, Entry


class ListedEntry(FrozenModel):
    id: str
    path: str = Field(description="where it goes, relative to the sources folder")
    layout: str
    origin: str = Field(description="where it is published, in one line")
    bytes: int | None = Field(description="published size")
    approx_bytes: int | None = Field(description="a size shown on a page, not checked")
    sha256: str | None
    archive: str | None = Field(description="zip, tar, ... (extracted after the download)")
    provides: list[str]
    manual: bool
    instruction: str | None
    licence: str | None


class ListedSource(FrozenModel):
    source: str = Field(description="the recipe's name (or the catalog's, without a recipe)")
    catalog_source: str | None
    title: str | None
    layout: str | None = Field(description="the layout listed: the catalog's default")
    other_layouts: list[str]
    licence: str | None
    terms: str | None
    files: list[ListedEntry]
    images: list[str] = Field(description="entry ids of the image archives its records use")
    manual: bool = Field(description="a part of it cannot be fetched unattended")
    notes: str | None


class SourcesListing(FrozenModel):
    """``tio-data sources list --json``."""

    recipe: str | None
    sources: list[ListedSource]
    images: list[ListedEntry] = Field(description="the image archives, each listed once")
    download_bytes: int = Field(description="sum of the known sizes (published or approximate)")
    disk_bytes: int = Field(
        description="disk after extraction with the archives deleted (an archive's content "
        "counted as its size: JPEGs barely compress)"
    )
    peak_disk_bytes: int = Field(
        description="disk while extracting one archive at a time: disk_bytes plus the "
        "largest archive"
    )
    unknown_sizes: list[str] = Field(description="entry ids whose size is not known")
    manual_steps: list[str] = Field(description="'entry id: instruction' of each manual part")


def _listed(entry: Entry, path: str, provides: list[str], licence: str | None) -> ListedEntry:
    o = entry.origin
    if o.type == "http":
        origin = " | ".join(o.urls)
    elif o.type == "hub":
        origin = f"hf://{o.repo_type}s/{o.repo}@{o.revision or '(unpinned)'}/{o.files}"
    elif o.type == "bucket":
        origin = f"s3://{o.bucket}/{o.key}" + (" (only the images used)" if entry.selected else "")
    else:
        origin = "manual" + (f": {o.url}" if o.url else "")
    return ListedEntry(
        id=entry.id,
        path=path,
        layout=entry.layout,
        origin=origin,
        bytes=entry.bytes,
        approx_bytes=entry.approx_bytes,
        sha256=entry.sha256,
        archive=None if entry.archive is None else entry.archive.format,
        provides=provides,
        manual=entry.manual,
        instruction=o.instruction if o.type == "manual" else None,
        licence=entry.licence or licence,
    )


def _rebase(path: str, default: str, actual: str) -> str:
    default = default.rstrip("/") + "/"
    return actual.rstrip("/") + "/" + path[len(default) :] if path.startswith(default) else path


def _source(catalog: Catalog, name: str, spec: SourceSpec | None) -> ListedSource:
    cat_name = name if spec is None else catalog.source_for(spec)
    if cat_name is None:
        return ListedSource(
            source=name,
            catalog_source=None,
            title=None,
            layout=None,
            other_layouts=[],
            licence=None,
            terms=None,
            files=[],
            images=[],
            manual=False,
            notes=f"the catalog has no source for adapter {spec.adapter if spec else '?'} "
            f"at {spec.path if spec else '?'} (add one with --catalog)",
        )
    src = catalog.sources[cat_name]
    actual = src.folder if spec is None else spec.path
    files = []
    for e in catalog.entries_of(cat_name, src.default_layout):
        if e.id in src.images:  # listed once, with the image archives
            continue
        provides = [_rebase(p, src.folder, actual) for p in e.provided]
        files.append(_listed(e, _rebase(e.path, src.folder, actual), provides, src.licence))
    return ListedSource(
        source=name,
        catalog_source=cat_name,
        title=src.title,
        layout=src.default_layout,
        other_layouts=[x for x in catalog.layouts_of(cat_name) if x != src.default_layout],
        licence=src.licence,
        terms=src.terms,
        files=files,
        images=list(src.images),
        manual=any(f.manual for f in files),
        notes=src.notes,
    )


def _image_path(catalog: Catalog, entry: Entry, spec: SourceSpec | None, path: str) -> str:
    """An image entry's path under the first recipe source's image folder that uses it."""
    folder = catalog.sources[entry.source].folder
    return path if spec is None else _rebase(path, folder, spec.images or folder)


def list_sources(catalog: Catalog, recipe: Recipe | None = None) -> SourcesListing:
    """What ``recipe`` needs (every catalog source without one), with totals."""
    if recipe is None:
        pairs: list[tuple[str, SourceSpec | None]] = [(n, None) for n in catalog.sources]
    else:
        pairs = [(n, s) for n, s in sorted(recipe.sources.items())]
    listed = [_source(catalog, name, spec) for name, spec in pairs]
    images: dict[str, ListedEntry] = {}
    for (_, spec), src in zip(pairs, listed, strict=True):
        for image_id in src.images:
            entry = catalog.entry(image_id)
            if image_id not in images:
                path = _image_path(catalog, entry, spec, entry.path)
                provides = [_image_path(catalog, entry, spec, p) for p in entry.provided]
                licence = catalog.sources[entry.source].licence
                images[image_id] = _listed(entry, path, provides, licence)
    every = [f for s in listed for f in s.files] + list(images.values())
    unique = {f.id: f for f in every}.values()
    download = largest_archive = 0
    unknown = []
    for f in unique:
        size = f.bytes if f.bytes is not None else f.approx_bytes
        if size is None:
            unknown.append(f.id)
            continue
        download += size
        if f.archive is not None:
            largest_archive = max(largest_archive, size)
    manual = [f"{f.id}: {f.instruction}" for f in unique if f.manual]
    return SourcesListing(
        recipe=None if recipe is None else recipe.name,
        sources=listed,
        images=sorted(images.values(), key=lambda e: e.id),
        download_bytes=download,
        disk_bytes=download,
        peak_disk_bytes=download + largest_archive,
        unknown_sizes=sorted(unknown),
        manual_steps=manual,
    )


def human_bytes(n: int | None) -> str:
    if n is None:
        return "?"
    value = float(n)
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if value < 1000 or unit == "TB":
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1000
    return f"{n} B"  # pragma: no cover
