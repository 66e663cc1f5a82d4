"""The sources folder as the catalog sees it: a catalog path (written under a source's
default folder) in this tree, under the recipe's ``path`` for a source's own files and
under its ``images`` for the image archives its records use."""

from __future__ import annotations

from pathlib import Path

from tio_data.adapters.base import Adapter
from tio_data.config.recipe import SourceSpec
from tio_data.sources.catalog import Catalog, Entry


class SourcesTree:
    def __init__(self, root: Path, catalog: Catalog) -> None:
        self.root = root
        self.catalog = catalog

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

    def entries_by_path(
        self, spec: SourceSpec, adapter: Adapter, cat_name: str | None
    ) -> dict[str, Entry]:
        found: dict[str, Entry] = {}
        if cat_name is None:
            return found
        for entry in self.catalog.entries_of(cat_name):
            for p in entry.provided:
                found[self.rebased(spec, cat_name, p)] = entry
        return found

    def archives(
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
