"""Safe extraction of a downloaded zip or tar(.gz) into a source folder."""

from __future__ import annotations

import gzip
import json
import os
import shutil
import stat
import tarfile
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO

from tio_data.errors import TioDataError
from tio_data.io.files import atomic_write_text

_MIB = 1 << 20
_COPY_CHUNK = _MIB
_MAX_LINK = 4096  # bytes of a zip symlink's target


class ArchiveError(TioDataError):
    """An archive refused (unsafe or unreadable); the message names it and the member."""


@dataclass(frozen=True)
class ExtractLimits:
    max_total_bytes: int = 64 << 30
    max_ratio: float = 100.0  # uncompressed / compressed, in total and per member
    max_members: int = 2_000_000
    ratio_floor: int = _MIB  # a member (or total) smaller than this is never a bomb


@dataclass(frozen=True)
class Extracted:
    archive: Path
    target: Path
    members: int
    bytes: int
    top_level: tuple[str, ...]
    skipped: bool  # the marker said it was done already


def marker_path(archive_name: str, target: Path) -> Path:
    return target / f".{archive_name}.extracted.json"


def is_extracted(
    archive_name: str, target: Path, *, size: int | None = None, sha256: str | None = None
) -> bool:
    """Whether ``target`` holds a finished extraction of this archive (its marker, with the
    archive's size and sha256 when they are given)."""
    try:
        marker = json.loads(marker_path(archive_name, target).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    if not isinstance(marker, dict):
        return False
    if size is not None and marker.get("archive_bytes") != size:
        return False
    return sha256 is None or marker.get("archive_sha256") == sha256


def extract(
    archive: Path,
    target: Path,
    *,
    limits: ExtractLimits | None = None,
    archive_sha256: str | None = None,
) -> Extracted:
    r"""Extract ``archive`` (zip, tar, tar.gz/bz2/xz: told from the bytes) into ``target``;
    a no-op when its marker says so. Raise :class:`ArchiveError` on anything unsafe, with
    nothing of the archive left in ``target``.

    Why: an archive from a mirror is input like any other, and an archive can write where it
    likes (``../../.bashrc``, ``/etc/x``, a symlink out then a file through it), make devices,
    or unpack a few kilobytes into terabytes. So every member is checked before a byte of it
    is written, and nothing lands in the target until the whole archive passed:

    * names: no absolute path (``/x``, ``C:x``), no ``..`` component, no NUL; ``\`` counts as
      a separator (archives made on Windows);
    * links: a symbolic link must point inside the extraction (checked on the name and again
      on the resolved path before every write), a hard link must name a member already
      extracted; devices, FIFOs and other special members are refused;
    * size: at most ``max_members`` members and ``max_total_bytes`` bytes (counted as they
      are written, not only as declared), and at most ``max_ratio`` times the archive's size
      in total and per member above ``_MIB`` bytes (a zip bomb);
    * the members go to a temporary folder beside them (``TARGET/.{archive}.extracting``),
      which is moved into TARGET file by file once every member passed; a marker
      (``TARGET/.{archive}.extracted.json``, the archive's size and sha256) makes a rerun a
      no-op, and a killed extraction is redone from the start (the temporary is deleted).
    """
    limits = limits or ExtractLimits()
    size = archive.stat().st_size
    marker = marker_path(archive.name, target)
    if is_extracted(archive.name, target, size=size, sha256=archive_sha256):
        info = json.loads(marker.read_text(encoding="utf-8"))
        return Extracted(
            archive, target, info["members"], info["bytes"], tuple(info["top_level"]), True
        )
    target.mkdir(parents=True, exist_ok=True)
    staging = target / f".{archive.name}.extracting"
    _remove_tree(staging)  # what a killed run left
    staging.mkdir()
    try:
        writer = _Writer(archive, staging, size, limits)
        if zipfile.is_zipfile(archive):
            _extract_zip(archive, writer)
        elif tarfile.is_tarfile(archive):
            _extract_tar(archive, writer)
        else:
            raise ArchiveError(f"{archive}: neither a zip nor a tar archive")
        top_level = tuple(sorted(p.name for p in staging.iterdir()))
        _move_into(staging, target)
    except OSError as exc:  # a full disk, a read-only target: nothing of it is left
        raise ArchiveError(f"{archive}: cannot extract into {target}: {exc}") from None
    finally:
        _remove_tree(staging)
    record = {
        "archive": archive.name,
        "archive_bytes": size,
        "archive_sha256": archive_sha256,
        "members": writer.members,
        "bytes": writer.total,
        "top_level": list(top_level),
    }
    atomic_write_text(marker, json.dumps(record, sort_keys=True) + "\n")
    return Extracted(archive, target, writer.members, writer.total, top_level, False)


# --------------------------------------------------------------------------- checks


def safe_member_name(archive: Path, name: str) -> PurePosixPath:
    """The member's path relative to the extraction root, or :class:`ArchiveError`."""
    if "\x00" in name:
        raise ArchiveError(f"{archive}: member {name!r} has a NUL byte in its name")
    posix = name.replace("\\", "/")
    if posix.startswith("/") or (len(posix) > 1 and posix[1] == ":"):
        raise ArchiveError(f"{archive}: member {name!r} has an absolute path")
    parts = [p for p in posix.split("/") if p not in ("", ".")]
    if ".." in parts:
        raise ArchiveError(f"{archive}: member {name!r} points outside the target (..)")
    if not parts:
        raise ArchiveError(f"{archive}: member {name!r} has an empty name")
    return PurePosixPath(*parts)


class _Writer:
    """Writes checked members under the staging folder and keeps the counts and caps."""

    def __init__(self, archive: Path, root: Path, archive_bytes: int, limits: ExtractLimits):
        self.archive, self.root, self.limits = archive, root, limits
        self.real_root = os.path.realpath(root)
        self.archive_bytes = max(archive_bytes, 1)
        self.members = 0
        self.total = 0

    def count_member(self, name: str) -> None:
        self.members += 1
        if self.members > self.limits.max_members:
            raise ArchiveError(
                f"{self.archive}: more than {self.limits.max_members} members (at {name!r})"
            )

    def check_declared(self, name: str, size: int, compressed: int | None) -> None:
        """Refuse a member by its declared sizes before reading it."""
        lim = self.limits
        if self.total + size > lim.max_total_bytes:
            raise ArchiveError(
                f"{self.archive}: more than {lim.max_total_bytes} bytes uncompressed "
                f"(at member {name!r}): refused as a possible zip bomb"
            )
        if (
            compressed is not None
            and size > lim.ratio_floor
            and size > lim.max_ratio * max(compressed, 1)
        ):
            raise ArchiveError(
                f"{self.archive}: member {name!r} expands {size / max(compressed, 1):.0f}x "
                f"(limit {lim.max_ratio:.0f}x): refused as a possible zip bomb"
            )

    def path_of(self, rel: PurePosixPath) -> Path:
        """Where a member goes; its parent must resolve inside the root (a link planted by
        an earlier member cannot redirect a write)."""
        path = self.root.joinpath(*rel.parts)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._inside(os.path.realpath(path.parent), str(rel))
        if path.is_symlink() or path.is_dir():
            raise ArchiveError(
                f"{self.archive}: member {str(rel)!r} would replace a link or folder"
            )
        return path

    def _inside(self, real: str, name: str) -> None:
        if real != self.real_root and not real.startswith(self.real_root + os.sep):
            raise ArchiveError(f"{self.archive}: member {name!r} points outside the target")

    def write_file(self, rel: PurePosixPath, source: IO[bytes]) -> None:
        path = self.path_of(rel)
        with open(path, "wb") as out:
            while chunk := source.read(_COPY_CHUNK):
                self.total += len(chunk)
                self._check_running(str(rel))
                out.write(chunk)

    def _check_running(self, name: str) -> None:
        lim = self.limits
        if self.total > lim.max_total_bytes or (
            self.total > lim.ratio_floor and self.total > lim.max_ratio * self.archive_bytes
        ):
            raise ArchiveError(
                f"{self.archive}: expands past {self.total} bytes at member {name!r} "
                f"(limits: {lim.max_total_bytes} bytes, {lim.max_ratio:.0f}x the archive): "
                "refused as a possible zip bomb"
            )

    def make_dir(self, rel: PurePosixPath) -> None:
        path = self.root.joinpath(*rel.parts)
        path.mkdir(parents=True, exist_ok=True)
        self._inside(os.path.realpath(path), str(rel))

    def symlink(self, rel: PurePosixPath, link: str) -> None:
        """A symbolic link whose target stays inside the extraction."""
        if not link or link.startswith(("/", "\\")) or (len(link) > 1 and link[1] == ":"):
            raise ArchiveError(f"{self.archive}: link {str(rel)!r} -> {link!r} points outside")
        resolved = os.path.normpath(os.path.join(str(rel.parent), link.replace("\\", "/")))
        if resolved == ".." or resolved.startswith("../") or os.path.isabs(resolved):
            raise ArchiveError(
                f"{self.archive}: link {str(rel)!r} -> {link!r} points outside the target"
            )
        path = self.path_of(rel)
        os.symlink(link, path)
        self._inside(os.path.realpath(path), f"{rel} -> {link}")

    def hardlink(self, rel: PurePosixPath, link_name: str) -> None:
        source_rel = safe_member_name(self.archive, link_name)
        source = self.root.joinpath(*source_rel.parts)
        if not source.is_file() or source.is_symlink():
            raise ArchiveError(
                f"{self.archive}: hard link {str(rel)!r} -> {link_name!r} names no extracted file"
            )
        self._inside(os.path.realpath(source), f"{rel} -> {link_name}")
        os.link(source, self.path_of(rel))


def _extract_zip(archive: Path, writer: _Writer) -> None:
    try:
        with zipfile.ZipFile(archive) as zf:
            infos = zf.infolist()
            declared = sum(i.file_size for i in infos)
            writer.check_declared("(all members)", declared, archive.stat().st_size)
            for info in infos:
                writer.count_member(info.filename)
                rel = safe_member_name(archive, info.filename)
                mode = info.external_attr >> 16
                if info.flag_bits & 0x1:
                    raise ArchiveError(f"{archive}: member {info.filename!r} is encrypted")
                if stat.S_ISLNK(mode):
                    if info.file_size > _MAX_LINK:
                        raise ArchiveError(f"{archive}: link {info.filename!r} is too long")
                    writer.symlink(rel, zf.read(info).decode("utf-8", errors="replace"))
                elif mode and stat.S_IFMT(mode) not in (0, stat.S_IFREG, stat.S_IFDIR):
                    raise ArchiveError(
                        f"{archive}: member {info.filename!r} is a special file (device, FIFO)"
                    )
                elif info.is_dir():
                    writer.make_dir(rel)
                else:
                    writer.check_declared(info.filename, info.file_size, info.compress_size)
                    with zf.open(info) as src:
                        writer.write_file(rel, src)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, NotImplementedError) as exc:
        raise ArchiveError(f"{archive}: unreadable zip: {exc}") from None


def _extract_tar(archive: Path, writer: _Writer) -> None:
    try:
        with tarfile.open(archive, "r:*") as tf:
            for member in tf:
                writer.count_member(member.name)
                rel = safe_member_name(archive, member.name)
                if member.issym():
                    writer.symlink(rel, member.linkname)
                elif member.islnk():
                    writer.hardlink(rel, member.linkname)
                elif member.isdir():
                    writer.make_dir(rel)
                elif member.isreg():
                    writer.check_declared(member.name, member.size, None)
                    src = tf.extractfile(member)
                    if src is None:  # pragma: no cover - isreg() members have data
                        raise ArchiveError(f"{archive}: member {member.name!r} has no data")
                    with src:
                        writer.write_file(rel, src)
                else:
                    raise ArchiveError(
                        f"{archive}: member {member.name!r} is a special file (device, FIFO)"
                    )
    except (tarfile.TarError, EOFError, gzip.BadGzipFile, zlib.error) as exc:
        raise ArchiveError(f"{archive}: unreadable tar: {exc}") from None


# --------------------------------------------------------------------------- moving


def _move_into(staging: Path, target: Path) -> None:
    """Every entry of ``staging`` to the same place under ``target``: folders merged (two
    archives may fill one folder: COCO's annotation zips both hold ``annotations/``),
    files and links replacing what is there (a killed move is redone whole)."""
    for parent, dirs, files in os.walk(staging):
        rel = Path(parent).relative_to(staging)
        for name in list(dirs):
            src = Path(parent, name)
            if src.is_symlink():  # a link to a folder moves as a link
                dirs.remove(name)
                files.append(name)
            else:
                (target / rel / name).mkdir(parents=True, exist_ok=True)
        for name in files:
            dest = target / rel / name
            if dest.is_dir() and not dest.is_symlink():
                raise ArchiveError(f"{target}: {rel / name} is a folder; the archive has a file")
            os.replace(Path(parent, name), dest)


def _remove_tree(path: Path) -> None:
    if path.is_symlink() or path.is_file():
        path.unlink()
    elif path.exists():
        shutil.rmtree(path)
