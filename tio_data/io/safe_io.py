"""Reading what records point at, safely: one place for the rules every read obeys. A
record's path must stay under an allowed root (:func:`confine`), only regular files are
opened (:func:`open_regular`: never a FIFO, device or directory), and a size limit bounds
memory. No error message holds file bytes: a detail may end up in ``rejects.jsonl``, and
a path pointing at a secret must not leak its contents there.
"""

from __future__ import annotations

import errno
import os
import stat
import time
from collections.abc import Callable, Hashable, Sequence
from pathlib import Path
from typing import BinaryIO, Generic, TypeVar

T = TypeVar("T")


class UnsafePathError(ValueError):
    """A record's path that leaves the allowed roots (or is absolute)."""

    code = "path_outside_sources"


class NotRegularFileError(OSError):
    """A path that exists but is not a regular file (directory, FIFO, device, socket)."""

    def __init__(self, path: Path, what: str) -> None:
        super().__init__(errno.EINVAL, f"not a regular file ({what})", os.fspath(path))
        self.what = what


class FileTooLargeError(OSError):
    """A file larger than the limit the caller set."""

    def __init__(self, path: Path, size: int, limit: int) -> None:
        super().__init__(
            errno.EFBIG, f"file is larger than the limit ({size} > {limit} bytes)", os.fspath(path)
        )
        self.size = size
        self.limit = limit


# A file written this recently may be written again within the clock's granularity (a
# few ms) without its size or mtime moving: a cache by file identity does not keep it
# (git's "racily clean" rule).
RACY_SECONDS = 2.0


def racy(st: os.stat_result) -> bool:
    """True when a file's identity cannot yet vouch for its content (see RACY_SECONDS)."""
    return st.st_mtime_ns > time.time_ns() - int(RACY_SECONDS * 1e9)


class LastFileMemo(Generic[T]):
    """The value last computed from one file, kept while the file keeps its identity
    (path, device, inode, size, mtime) and the caller's ``extra`` key: the scan parts of a
    big document each need what is computed from the whole of it, and a process running
    several parts computes it once. One entry: a new file replaces it; a file written in
    the last :data:`RACY_SECONDS` is not kept. Readers must not change the value."""

    def __init__(self) -> None:
        self._key: tuple[Hashable, ...] | None = None
        self._value: T | None = None

    def get(self, path: Path, extra: Hashable, compute: Callable[[], T]) -> T:
        try:
            st = os.stat(path)
        except OSError:
            return compute()  # it says what is wrong with the file
        key = (os.fspath(path), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, extra)
        if self._key == key:
            return self._value  # type: ignore[return-value]
        self._key = self._value = None  # the old value is freed before the new one is made
        value = compute()
        if stat.S_ISREG(st.st_mode) and not racy(st):
            self._key, self._value = key, value
        return value


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


file_kind = _kind  # what a non-regular file is, for messages ("a FIFO", "a directory", ...)


def confine(
    base: Path,
    relative: str,
    roots: Sequence[Path],
    *,
    roots_resolved: bool = False,
    real_dirs: dict[tuple[str, str], str] | None = None,
) -> Path:
    """``base / relative``, resolved, if it lies under one of ``roots`` (resolved too,
    unless ``roots_resolved`` says the caller already did: an adapter resolves its roots
    once, not once per record).

    ``relative`` comes from a record. It must be a relative path; the resolved result
    (symlinks followed) must be inside a root. Raises :class:`UnsafePathError` otherwise.
    The file need not exist: a missing file is the caller's ``image_missing``.

    ``real_dirs``, a cache the caller keeps for one scan task, holds the resolved folders
    already seen: thousands of records name files of one folder, and resolving its path
    again is an ``lstat`` per component; the file's own name is still checked each time
    (a symlink is resolved whole).
    """
    if not isinstance(relative, str):
        raise UnsafePathError(f"a path must be a string, got {type(relative).__name__}")
    if "\x00" in relative:
        raise UnsafePathError("the path contains a NUL character")
    if relative.startswith(("/", "\\")) or os.path.isabs(relative):
        raise UnsafePathError(f"absolute path {relative!r} in a record")
    if real_dirs is None:
        resolved = os.path.realpath(base / relative)
    else:
        resolved = _resolved(os.fspath(base), relative, real_dirs)
    for root in roots:
        if _is_under(resolved, os.fspath(root) if roots_resolved else os.path.realpath(root)):
            return Path(resolved)
    raise UnsafePathError(f"{relative!r} resolves outside the sources root")


def _is_under(path: str, root: str) -> bool:
    return relative_to_root(path, root) is not None


def relative_to_root(path: str, root: str) -> str | None:
    """``Path(path).relative_to(root).as_posix()`` (``"."`` for the root itself), or None
    when ``path`` is not under ``root``, for normalized absolute paths (no ``.``, ``..``,
    doubled or trailing slash: what realpath and ``Path`` give), without building ``Path``
    objects: it runs once or twice per record."""
    if path == root:
        return "."
    prefix = root if root.endswith("/") else root + "/"
    return path[len(prefix) :] if path.startswith(prefix) else None


def _resolved(base: str, relative: str, real_dirs: dict[tuple[str, str], str]) -> str:
    """``os.path.realpath(base/relative)``, the folder's part from ``real_dirs``: the same
    path when the last component is a plain name that is not a symlink (realpath resolves
    a folder, then appends a name that is not a link, or that does not exist, as it is)."""
    parts = relative.split("/")
    if "" in parts or "." in parts or parts[-1] == "..":  # what pathlib would normalize first
        return os.path.realpath(Path(base) / relative)
    head, _, name = relative.rpartition("/")
    folder = real_dirs.get((base, head))
    if folder is None:
        folder = os.path.realpath(os.path.join(base, head) if head else base)
        real_dirs[(base, head)] = folder
    candidate = os.path.join(folder, name)
    try:
        is_link = stat.S_ISLNK(os.lstat(candidate).st_mode)
    except OSError:  # missing (or unreadable): realpath keeps the name as it is
        is_link = False
    return os.path.realpath(candidate) if is_link else candidate


def open_regular(path: Path, *, max_bytes: int | None = None) -> BinaryIO:
    """Open ``path`` for binary reading if it is a regular file (never blocks on a FIFO).

    The file is opened non-blocking and checked with ``fstat`` *after* opening, so a FIFO
    is never waited on (opening one for reading blocks until a writer appears) and a file
    swapped for a FIFO between a check and the open cannot hang the build.

    Raises :class:`FileNotFoundError`, :class:`NotRegularFileError`,
    :class:`FileTooLargeError` (when ``max_bytes`` is given and the file is larger), or
    another :class:`OSError` (permission, I/O).
    """
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise NotRegularFileError(path, _kind(st.st_mode))
        if max_bytes is not None and st.st_size > max_bytes:
            raise FileTooLargeError(path, st.st_size, max_bytes)
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_regular(path: Path, *, max_bytes: int) -> bytes:
    """The whole content of a regular file of at most ``max_bytes`` bytes: the limit is
    checked before reading (``fstat``) and while reading (the file may grow)."""
    with open_regular(path, max_bytes=max_bytes) as fh:
        data = fh.read(max_bytes + 1)
    if len(data) > max_bytes:  # it grew after the fstat
        raise FileTooLargeError(path, len(data), max_bytes)
    return data


def regular_file_problem(path: Path) -> str | None:
    """Why ``path`` cannot be read as a regular file (without opening it), or None.

    For listing input files, where opening each one just to look would be wasteful; the
    read itself still goes through :func:`open_regular`.
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return "not found"
    except OSError as exc:
        return exc.strerror or type(exc).__name__
    return None if stat.S_ISREG(st.st_mode) else _kind(st.st_mode)
