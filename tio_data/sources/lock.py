"""``DIR/sources.lock.json``: every fetched or checked file with its origin, size, sha256,
time and tool version.

Why: a published checksum exists for a few files only; the lock records what actually
landed, so that ``sources check`` can tell a file changed since (a re-download, a local
edit, a truncation) without hashing a whole tree each time: a file whose size and mtime
are the lock's is taken as unchanged; any other is hashed and compared. ``sources fetch``
writes its entries through this module (``entry_for`` + ``SourcesLock.record`` + ``save``).
"""

from __future__ import annotations

import os
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal

from pydantic import Field, ValidationError

from tio_data import __version__
from tio_data.core.models import FrozenModel
from tio_data.errors import TioDataError
from tio_data.io.files import atomic_write_text, sha256_file
from tio_data.io.safe_io import FileTooLargeError, NotRegularFileError, read_regular

LOCK_NAME = "sources.lock.json"
MAX_LOCK_BYTES = 256 << 20  # about 1M entries (OpenImages images are one each)


class LockError(TioDataError, ValueError):
    """A lock file that cannot be read; the message names it."""


class LockEntry(FrozenModel):
    path: str = Field(description="relative to the sources folder, POSIX separators")
    origin: str = Field(description="where it came from: a URL, hf://..., s3://..., or 'local'")
    bytes: int = Field(ge=0)
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    mtime_ns: int | None = Field(default=None, description="the file's mtime when recorded")
    time: str = Field(description="when recorded, ISO 8601 UTC")
    tool_version: str
    entry: str | None = Field(default=None, description="the catalog entry id, if any")


class SourcesLock(FrozenModel):
    """The lock file (``schemas/sources_lock.schema.json``); ``files`` sorted by path."""

    version: Literal[1] = 1
    files: list[LockEntry] = Field(default_factory=list)

    def get(self, path: str) -> LockEntry | None:
        return next((e for e in self.files if e.path == path), None)

    def record(self, entry: LockEntry) -> SourcesLock:
        """A new lock with ``entry`` replacing any entry of its path."""
        kept = [e for e in self.files if e.path != entry.path]
        return SourcesLock(files=sorted([*kept, entry], key=lambda e: e.path))


def entry_for(
    root: Path,
    rel: str,
    origin: str,
    *,
    sha256: str | None = None,
    entry: str | None = None,
) -> LockEntry:
    """The lock entry of the file ``root/rel`` as it is now (hashed unless ``sha256`` is
    given, e.g. by a fetcher that hashed the bytes as they arrived)."""
    path = root / rel
    st = os.stat(path)
    return LockEntry(
        path=Path(rel).as_posix(),
        origin=origin,
        bytes=st.st_size,
        sha256=sha256 or sha256_file(path),
        mtime_ns=st.st_mtime_ns,
        time=datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        tool_version=__version__,
        entry=entry,
    )


def load(root: Path) -> SourcesLock:
    """``root/sources.lock.json``, or an empty lock when there is none."""
    path = root / LOCK_NAME
    if not path.exists():
        return SourcesLock()
    try:
        return SourcesLock.model_validate_json(read_regular(path, max_bytes=MAX_LOCK_BYTES))
    except (NotRegularFileError, FileTooLargeError, OSError) as exc:
        raise LockError(f"{path} cannot be read: {exc}") from None
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(map(str, first["loc"])) or "(top)"
        raise LockError(f"{path} is not a sources lock: {where}: {first['msg']}") from None


def save(root: Path, lock: SourcesLock) -> Path:
    """Write the lock atomically (a reader sees the old file or the new one, whole)."""
    path = root / LOCK_NAME
    atomic_write_text(path, lock.model_dump_json(indent=1) + "\n")
    return path


def changed(root: Path, entry: LockEntry, *, deep: bool = False) -> str | None:
    """How ``root/entry.path`` differs from its lock entry, or None when it does not.
    Size and mtime as recorded: unchanged without hashing (unless ``deep``); else the
    file is hashed."""
    path = root / entry.path
    try:
        st = os.stat(path)
    except OSError:
        return "missing"
    if st.st_size != entry.bytes:
        return f"{st.st_size:,} bytes, the lock has {entry.bytes:,} (recorded {entry.time})"
    if not deep and entry.mtime_ns is not None and st.st_mtime_ns == entry.mtime_ns:
        return None
    digest = sha256_file(path)
    if digest != entry.sha256:
        return f"sha256 {digest}, the lock has {entry.sha256} (recorded {entry.time})"
    return None
