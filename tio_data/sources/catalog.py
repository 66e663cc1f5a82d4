"""The catalog: where every file an adapter reads is published, typed.

Hosts move (the RefCOCO server is down, GuessWhat?! moved twice), so URLs, mirrors, hub
revisions, sizes and checksums are data (``catalog.yaml`` beside this module), not code.
A user file of the same schema (``--catalog FILE``) is merged onto it by id: an entry or
source given there replaces the fields it names and keeps the others; a new id extends
the catalog. Checksums are only those published somewhere (``seen_at`` says where), never
computed here: unknown is null.
"""

from __future__ import annotations

import re
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import Field, ValidationError, model_validator

from tio_data.config.recipe import SourceSpec
from tio_data.core.models import FrozenModel
from tio_data.errors import TioDataError
from tio_data.io.safe_io import FileTooLargeError, NotRegularFileError, read_regular

MAX_CATALOG_BYTES = 4 << 20
"""A catalog is a few pages of YAML (the bundled one is about 25 KB)."""

_SHA256 = r"^[0-9a-f]{64}$"
_MD5 = r"^[0-9a-f]{32}$"
_REL = re.compile(r"^(?!/)(?!.*(?:^|/)\.\.(?:/|$)).+$")


class CatalogError(TioDataError, ValueError):
    """A catalog file that cannot be used; the message names the file and the problem."""


class HttpOrigin(FrozenModel):
    """A file on an HTTP(S) server: the URLs are tried in order (the first is the
    publisher's, the others mirrors or web-archive copies)."""

    type: Literal["http"]
    urls: list[str] = Field(min_length=1)


class HubOrigin(FrozenModel):
    """Files of a Hugging Face hub repository at a revision."""

    type: Literal["hub"]
    repo: str = Field(description="e.g. jxu124/refcoco")
    repo_type: Literal["dataset", "model"] = "dataset"
    revision: str | None = Field(
        default=None,
        description="the commit to fetch; null: none was seen pinned (the fetcher takes the "
        "default branch and records the commit it got in sources.lock.json)",
    )
    files: str = Field(description="a path or glob in the repository, e.g. data/*.parquet")


class BucketOrigin(FrozenModel):
    """Single objects of a public bucket, one per image id (OpenImages)."""

    type: Literal["bucket"]
    bucket: str
    key: str = Field(description="key pattern, e.g. {split}/{ImageID}.jpg")
    anonymous: bool = True


class ManualOrigin(FrozenModel):
    """Nothing a program can fetch unattended (a Google Drive page, a login, a conversion):
    the instruction says what to do; ``sources check`` confirms the result."""

    type: Literal["manual"]
    instruction: str
    url: str | None = None


Origin = Annotated[
    HttpOrigin | HubOrigin | BucketOrigin | ManualOrigin, Field(discriminator="type")
]


class Archive(FrozenModel):
    format: Literal["zip", "tar", "tar.gz"]
    provides: list[str] = Field(
        min_length=1,
        description="what extracting it in the folder of ``path`` yields (relative to the "
        "sources root; a folder ends with /)",
    )


class Entry(FrozenModel):
    """One published file (or set of files) and what it provides on disk."""

    id: str
    source: str = Field(description="the catalog source it belongs to")
    layout: str = Field(
        default="official", description="official, hub, save_to_disk, ... (one source's variants)"
    )
    path: str = Field(
        description="where it lands, relative to the sources root with the source's default "
        "folder (a folder ends with /)"
    )
    origin: Origin
    bytes: int | None = Field(default=None, ge=0, description="published size; null: unknown")
    approx_bytes: int | None = Field(
        default=None, ge=0, description="a size shown on a page (for planning, never checked)"
    )
    sha256: str | None = Field(default=None, pattern=_SHA256, description="published; null: none")
    md5: str | None = Field(default=None, pattern=_MD5)
    archive: Archive | None = None
    provides: list[str] | None = Field(
        default=None, description="what it provides when not an archive (default: path)"
    )
    selected: bool = Field(
        default=False, description="only the files a recipe references are fetched (by id)"
    )
    licence: str | None = Field(default=None, description="when not the source's")
    seen_at: list[str] = Field(min_length=1, description="where each fact was seen")
    notes: str | None = None

    @model_validator(mode="after")
    def _relative_paths(self) -> Entry:
        for p in [self.path, *self.provided]:
            if not _REL.match(p):
                raise ValueError(f"entry {self.id}: path {p!r} must be relative, without '..'")
        return self

    @property
    def provided(self) -> list[str]:
        """The paths an adapter reads once this entry is in place (extracted)."""
        if self.archive is not None:
            return self.archive.provides
        return self.provides if self.provides is not None else [self.path]

    @property
    def manual(self) -> bool:
        return self.origin.type == "manual"

    @property
    def size_hint(self) -> int | None:
        return self.bytes if self.bytes is not None else self.approx_bytes


class Source(FrozenModel):
    """A dataset as the catalog knows it, and which recipe sources it serves."""

    title: str
    folder: str = Field(description="its default folder under the sources root")
    adapter: str | None = Field(default=None, description="the adapter that reads it")
    when: dict[str, str] = Field(
        default_factory=dict,
        description="how a recipe source is matched besides its adapter: folder (the last "
        "part of its path) or option.NAME",
    )
    images: list[str] = Field(
        default_factory=list, description="entry ids of the images its records use"
    )
    licence: str
    terms: str | None = None
    default_layout: str = "official"
    seen_at: list[str] = Field(min_length=1)
    notes: str | None = None

    def matches(self, spec: SourceSpec) -> bool:
        if spec.adapter != self.adapter:
            return False
        for key, want in self.when.items():
            if key == "folder":
                got: object = Path(spec.path).name
            elif key.startswith("option."):
                got = spec.options.get(key.removeprefix("option."))
            else:
                return False
            if got != want:
                return False
        return True


class Catalog(FrozenModel):
    """``catalog.yaml``: sources by name, entries by id (``schemas/catalog.schema.json``)."""

    version: Literal[1] = 1
    sources: dict[str, Source]
    entries: list[Entry]

    @model_validator(mode="after")
    def _references(self) -> Catalog:
        ids = [e.id for e in self.entries]
        twice = sorted({i for i in ids if ids.count(i) > 1})
        if twice:
            raise ValueError(f"entry ids given twice: {', '.join(twice)}")
        for e in self.entries:
            if e.source not in self.sources:
                raise ValueError(f"entry {e.id}: unknown source {e.source!r}")
        known = set(ids)
        for name, s in self.sources.items():
            missing = [i for i in s.images if i not in known]
            if missing:
                raise ValueError(f"source {name}: unknown image entries {missing}")
        return self

    def entry(self, entry_id: str) -> Entry:
        return next(e for e in self.entries if e.id == entry_id)

    def entries_of(self, source: str, layout: str | None = None) -> list[Entry]:
        return [
            e for e in self.entries if e.source == source and (layout is None or e.layout == layout)
        ]

    def layouts_of(self, source: str) -> list[str]:
        return sorted({e.layout for e in self.entries_of(source)})

    def source_for(self, spec: SourceSpec) -> str | None:
        """The catalog source serving a recipe source (None: the catalog has none)."""
        found = [name for name, s in self.sources.items() if s.matches(spec)]
        return found[0] if len(found) == 1 else None


def _merge(base: Any, extra: Any) -> Any:
    """``extra`` over ``base``: mappings merged key by key, anything else replaced."""
    if isinstance(base, dict) and isinstance(extra, dict):
        return {**base, **{k: _merge(base.get(k), v) for k, v in extra.items()}}
    return extra


def merge_raw(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """A user catalog over the bundled one: sources by name and entries by id, field by
    field (a user entry naming only ``origin`` keeps the bundled size and checksum)."""
    out = dict(base)
    out["sources"] = _merge(base.get("sources", {}), extra.get("sources", {}))
    entries = {e["id"]: e for e in base.get("entries", [])}
    for e in extra.get("entries", []) or []:
        if not isinstance(e, dict) or "id" not in e:
            raise CatalogError(f"a catalog entry without an id: {e!r:.80}")
        entries[e["id"]] = _merge(entries.get(e["id"]), e) if e["id"] in entries else e
    out["entries"] = list(entries.values())
    unknown = set(extra) - {"version", "sources", "entries"}
    if unknown:
        raise CatalogError(f"unknown catalog keys: {', '.join(sorted(unknown))}")
    return out


def _read_yaml(text: str, where: str) -> dict[str, Any]:
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CatalogError(f"catalog {where} is not valid YAML: {exc}") from None
    if not isinstance(raw, dict):
        raise CatalogError(f"catalog {where} must be a mapping")
    return raw


def _read_user(path: Path) -> dict[str, Any]:
    try:
        data = read_regular(path, max_bytes=MAX_CATALOG_BYTES)
    except FileNotFoundError:
        raise CatalogError(f"catalog not found: {path}") from None
    except (NotRegularFileError, FileTooLargeError, OSError) as exc:
        raise CatalogError(f"catalog {path} cannot be read: {exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise CatalogError(f"catalog {path} is not UTF-8 text") from None
    return _read_yaml(text, str(path))


def bundled_raw() -> dict[str, Any]:
    text = resources.files("tio_data.sources").joinpath("catalog.yaml").read_text("utf-8")
    return _read_yaml(text, "tio_data/sources/catalog.yaml")


def load_catalog(extra: Path | None = None) -> Catalog:
    """The bundled catalog, with ``extra`` (a user file, same schema) merged on by id."""
    raw = bundled_raw()
    where = "tio_data/sources/catalog.yaml"
    if extra is not None:
        raw = merge_raw(raw, _read_user(extra))
        where = f"{where} + {extra}"
    try:
        return Catalog.model_validate(raw)
    except ValidationError as err:
        problems = "; ".join(
            f"{'.'.join(map(str, e['loc'])) or '(top)'}: {e['msg']}" for e in err.errors()[:5]
        )
        raise CatalogError(f"invalid catalog {where}: {problems}") from None
