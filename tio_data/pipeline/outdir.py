"""The output folder's rules, in one place: what a build may find in OUT, what
``--overwrite`` deletes, the lock that keeps two builds out of one folder, and how a
failure to write OUT becomes one readable error instead of a traceback. Whose an entry
is, is decided by the folder's own records (manifest, plan, ``.work/config.json``),
never by a name pattern: a file neither lists is foreign, never deleted or replaced.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import re
import shutil
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from tio_data.errors import TioDataError
from tio_data.io.files import (
    dumps,
    read_json,
    remove_stale_temporaries,
    temporary_target,
    write_json,
)
from tio_data.outputs.names import (
    CARD,
    DELETING,
    SHARD_SUFFIXES,
    shards_txt_name,
    wids_index_name,
)
from tio_data.pipeline.context import same_configuration
from tio_data.pipeline.stages import PlanSummary, read_stage
from tio_data.pipeline.workdir import WorkDir


class BuildError(TioDataError, RuntimeError):
    """A build that cannot start or continue; the message says why and what to do."""


TRASH_PREFIX = ".work.trash-"  # .work renamed aside just before it is deleted
_SHARD_TAR = re.compile(r"^[A-Za-z0-9_-]+-\d{6}\.tar$")  # a manifest entry we may delete
_TRASH = re.compile(rf"^{re.escape(TRASH_PREFIX)}\d+$")
_SHOWN = 5  # foreign entries named in an error

# errno values that mean "OUT cannot be written", not "the build has a bug".
WRITE_ERRNOS = frozenset(
    {
        errno.ENOSPC,
        errno.EDQUOT,
        errno.EROFS,
        errno.EACCES,
        errno.EPERM,
        errno.ENOTDIR,
        errno.EEXIST,
        errno.EISDIR,
        errno.EFBIG,
        errno.ENAMETOOLONG,
    }
)
_SPACE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})
# An unnamed ENOSPC is blamed on OUT only when OUT's filesystem is (nearly) full.
_FULL_BELOW_BYTES = 64 << 20
# pyarrow's OSErrors carry no filename, only "... local file '/path' ..." in the text.
_ARROW_PATH = re.compile(r"file '([^']+)'")


# ---------------------------------------------------------------- errors writing OUT


def _error_path(exc: OSError) -> str | None:
    if exc.filename is not None:
        return os.fsdecode(exc.filename)
    found = _ARROW_PATH.search(str(exc))
    return found.group(1) if found else None


def _is_under(path: str, out: Path) -> bool:
    p = Path(os.path.abspath(path))
    return p == out or out in p.parents


def _filesystem_full(out: Path) -> bool:
    """Whether OUT's filesystem is out of blocks or inodes (for an ENOSPC without a name:
    writes through an open file never say which file)."""
    try:
        st = os.statvfs(out)
    except OSError:
        return False
    return st.f_bavail * st.f_frsize < _FULL_BELOW_BYTES or (st.f_files > 0 and st.f_favail == 0)


def output_error(exc: OSError, out: Path) -> BuildError | None:
    """The :class:`BuildError` for an OSError that means OUT cannot be written (full,
    read-only, not permitted, ...), or None for any other error: failures reading the
    sources are the adapters' business and a bug keeps its traceback."""
    if exc.errno not in WRITE_ERRNOS:
        return None
    path = _error_path(exc)
    if path is not None and not _is_under(path, out):
        return None
    if path is None and exc.errno not in _SPACE_ERRNOS:
        return None
    if path is None and exc.errno == errno.ENOSPC and not _filesystem_full(out):
        return None
    where = f" ({path})" if path is not None else ""
    if exc.errno in _SPACE_ERRNOS:
        todo = "free space and rerun to resume"
    else:
        todo = "make it writable and rerun to resume, or use another --out"
    return BuildError(
        f"cannot write the output folder {out}: {os.strerror(exc.errno)}{where}; "
        f"the build is unfinished: {todo}"
    )


@contextmanager
def _converted(out: Path) -> Iterator[None]:
    try:
        yield
    except OSError as exc:
        err = output_error(exc, out)
        if err is None:
            raise
        raise err from exc


@contextmanager
def output_errors(wd: WorkDir) -> Iterator[None]:
    """Run a build step, turning failures to write OUT into one :class:`BuildError`.

    Afterwards the temporaries in OUT are deleted (on a full disk they hold the space a
    rerun needs; everything finished stays, so the rerun resumes). Use it only while
    holding the lock: no other build may be writing those temporaries. Pool workers'
    errors arrive here too: multiprocessing re-raises them in the parent, errno and
    filename included."""
    try:
        yield
    except OSError as exc:
        err = output_error(exc, wd.out)
        if err is None:
            raise
        with suppress(OSError):  # best effort: the error above is what the user needs
            remove_temporaries(wd, survey(wd))
        raise err from exc


def create_out(out: Path) -> None:
    """Create OUT (and its parents) before anything else, so the lock can go in it."""
    if out.exists() and not out.is_dir():
        raise BuildError(f"--out {out} is a file, not a folder; use another --out")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        if exc.errno not in WRITE_ERRNOS:
            raise
        blocker = next((p for p in out.parents if p.exists() and not p.is_dir()), None)
        if blocker is not None:
            raise BuildError(
                f"cannot create the output folder {out}: {blocker} is a file; use another --out"
            ) from exc
        raise BuildError(
            f"cannot create the output folder {out}: {os.strerror(exc.errno)} "
            f"({exc.filename}); use another --out"
        ) from exc


# ---------------------------------------------------------------- the lock


def _same_file(path: Path, fd: int) -> bool:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    fst = os.fstat(fd)
    return (st.st_dev, st.st_ino) == (fst.st_dev, fst.st_ino)


def _holder(fd: int) -> dict[str, Any] | None:
    """The pid and host written in a lock file; None when it is not a tio-data lock."""
    text = os.pread(fd, 4096, 0)
    if not text.strip():
        return {}
    try:
        info = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return info if isinstance(info, dict) and isinstance(info.get("pid"), int) else None


# How long a build that found the lock taken waits for its holder to write its pid:
# the holder writes it right after its flock, so only that window is ever seen empty.
HOLDER_WRITE_WAIT_S = 2.0


def _wait_for_holder(fd: int) -> dict[str, Any] | None:
    """The holder's pid and host, waiting out the moment between its flock and its write.

    Bounded: a holder that never writes (not tio-data, or stopped) gives ``{}``.
    """
    deadline = time.monotonic() + HOLDER_WRITE_WAIT_S
    while True:
        info = _holder(fd)
        if info != {} or time.monotonic() >= deadline:
            return info
        time.sleep(0.01)


class OutputLock:
    """``with OutputLock(out):`` — hold ``OUT/.tio-data.lock`` for a whole build.

    The lock is ``flock(LOCK_EX | LOCK_NB)`` on the file, with the holder's pid and
    host written in it for the message a second build gets. The kernel drops a flock
    when its holder dies, however it dies, so a stale lock file (its pid dead, no flock
    held) is simply taken over: no pid checks, no timeouts. Releasing deletes the file
    (a finished output holds only the build) while still holding the flock; a build
    that opened the old file just before flocks a deleted inode, which it detects (the
    path no longer names that inode) and retries on the new file.
    """

    def __init__(self, out: Path) -> None:
        self.path = WorkDir(out).lock
        self._fd: int | None = None

    def acquire(self) -> None:
        with _converted(self.path.parent):
            while self._fd is None:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
                try:
                    self._fd = self._lock(fd)
                finally:
                    if self._fd is None:
                        os.close(fd)
            try:
                self._write_holder()
            except OSError:
                self.release()  # e.g. a full disk: do not keep a lock nobody will release
                raise

    def _lock(self, fd: int) -> int | None:
        """``fd`` once it holds the lock on the current lock file, None to retry."""
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            info = _wait_for_holder(fd) or {}
            who = f"pid {info['pid']} on {info.get('host', '?')}" if info else "another process"
            raise BuildError(
                f"{self.path.parent} is being built by {who}; lock file {self.path}: wait for "
                "that build to finish or use another --out"
            ) from None
        if not _same_file(self.path, fd):
            return None  # unlinked by a finishing holder after we opened it
        if _holder(fd) is None:
            raise BuildError(
                f"{self.path} is not a tio-data lock file; remove it or use another --out"
            )
        return fd

    def _write_holder(self) -> None:
        assert self._fd is not None
        data = (dumps({"host": socket.gethostname(), "pid": os.getpid()}) + "\n").encode()
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, data, 0)

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        finally:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> OutputLock:
        self.acquire()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.release()


# ---------------------------------------------------------------- what OUT holds


@dataclass(frozen=True)
class OutContents:
    """What OUT holds, sorted by who wrote it (from the folder's own records)."""

    manifest: dict[str, Any] | None  # manifest.json, when tio-data's: a finished build
    deleting: dict[str, Any] | None  # the manifest of a build --overwrite was deleting
    unfinished: bool  # .work/config.json exists: an unfinished (or kept) build
    owned: tuple[str, ...]  # entries of OUT this tool wrote: what --overwrite deletes
    foreign: tuple[str, ...]  # everything else

    @property
    def ours(self) -> bool:
        return self.manifest is not None or self.deleting is not None or self.unfinished


def deleting_manifest(wd: WorkDir) -> Path:
    """Where --overwrite moves the manifest before deleting the build it lists."""
    return wd.out / DELETING


def _read_manifest(path: Path) -> dict[str, Any] | None:
    """The manifest at ``path`` when it is a tio-data manifest, else None."""
    if not path.is_file():
        return None
    try:
        m = read_json(path)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    if not isinstance(m, dict) or not isinstance(m.get("shards"), list):
        return None
    tool = m.get("tool")
    return m if isinstance(tool, dict) and tool.get("name") == "tio-data" else None


def _shard_stems(wd: WorkDir, *manifests: dict[str, Any] | None) -> set[str]:
    """Shards the manifests list or the plan plans (without suffix)."""
    stems: set[str] = set()
    for manifest in manifests:
        for entry in manifest["shards"] if manifest else []:
            name = entry.get("name") if isinstance(entry, dict) else None
            if isinstance(name, str) and _SHARD_TAR.match(name):
                stems.add(name.removesuffix(".tar"))
    if wd.plan_summary.is_file():
        plan = read_stage(wd.plan_summary, PlanSummary)
        stems |= {wd.shard_name(s.split, s.index) for s in plan.shards()}
    return stems


def _hub_files(wd: WorkDir, *manifests: dict[str, Any] | None) -> set[str]:
    """The dataset card, shard lists and wids indexes of the splits the manifests list or
    the plan plans (finalize writes them just before the manifest)."""
    splits: set[str] = set()
    for manifest in manifests:
        if manifest and isinstance(manifest.get("splits"), dict):
            splits |= {s for s in manifest["splits"] if isinstance(s, str)}
    if wd.plan_summary.is_file():
        splits |= set(read_stage(wd.plan_summary, PlanSummary).splits)
    names = {CARD}
    for split in splits:
        names |= {shards_txt_name(split), wids_index_name(split)}
    return names


def _abandoned_work(work: Path) -> bool:
    """A .work holding nothing but config.json temporaries: a build killed while it
    created its work dir (before config.json said whose it is)."""
    if not work.is_dir() or work.is_symlink():
        return False
    return all(temporary_target(p.name) == "config.json" for p in work.iterdir())


def survey(wd: WorkDir) -> OutContents:
    """Sort OUT's entries into owned and foreign."""
    manifest = _read_manifest(wd.manifest)
    deleting = _read_manifest(deleting_manifest(wd))
    unfinished = wd.config.is_file()
    ours = manifest is not None or deleting is not None or unfinished
    written: set[str] = set()  # files a build writes here (their temporaries are ours too)
    if ours:
        written = {wd.manifest.name, wd.rejects.name, wd.evaluation_images.name}
        stems = _shard_stems(wd, manifest, deleting)
        written |= {stem + suffix for stem in stems for suffix in SHARD_SUFFIXES}
        written |= _hub_files(wd, manifest, deleting)
    owned_files = (written - {wd.manifest.name}) | {wd.lock.name}
    if manifest is not None:
        owned_files.add(wd.manifest.name)  # not a manifest.json that is not ours
    if deleting is not None:
        owned_files.add(deleting_manifest(wd).name)
    owned, foreign = [], []
    for name in sorted(p.name for p in wd.out.iterdir()):
        is_ours = (
            name in owned_files
            or temporary_target(name) in written
            or (name == wd.work.name and (ours or _abandoned_work(wd.work)))
            or (_TRASH.match(name) is not None and ours)
        )
        (owned if is_ours else foreign).append(name)
    return OutContents(manifest, deleting, unfinished, tuple(owned), tuple(foreign))


def _foreign_text(contents: OutContents) -> str:
    shown = ", ".join(contents.foreign[:_SHOWN])
    more = len(contents.foreign) - _SHOWN
    return shown + (f" and {more} more" if more > 0 else "")


# ---------------------------------------------------------------- deleting


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def _remove_work_config_last(wd: WorkDir) -> None:
    """Delete .work with config.json last: killed half-way, .work still says whose it is."""
    if not wd.work.is_dir() or wd.work.is_symlink():
        _remove(wd.work)
        return
    for child in wd.work.iterdir():
        if child != wd.config:
            _remove(child)
    wd.config.unlink(missing_ok=True)
    wd.work.rmdir()


def remove_trash(wd: WorkDir) -> None:
    """Delete the .work folders that earlier cleanups renamed aside and did not finish."""
    for p in wd.out.iterdir():
        if _TRASH.match(p.name):
            _remove(p)


def remove_work(wd: WorkDir) -> None:
    """Delete .work after the manifest is written. It is renamed aside first (one atomic
    step, after which OUT looks finished), then deleted: a build killed in between
    leaves a ``.work.trash-{pid}`` folder that the next run deletes."""
    if not wd.work.exists():
        return
    trash = wd.out / f"{TRASH_PREFIX}{os.getpid()}"
    _remove(trash)
    os.rename(wd.work, trash)
    shutil.rmtree(trash)


def remove_temporaries(wd: WorkDir, contents: OutContents) -> None:
    """Delete the temporaries killed writers left: in OUT, those of files we own; under
    .work, all (the tasks that wrote them rerun)."""
    for name in contents.owned:
        if temporary_target(name) is not None:
            (wd.out / name).unlink(missing_ok=True)
    if wd.work.is_dir() and not wd.work.is_symlink():
        remove_stale_temporaries(wd.work)


def empty_out(wd: WorkDir, contents: OutContents) -> None:
    """``--overwrite``: delete what this tool wrote. The manifest is first moved aside
    (:func:`deleting_manifest`; one atomic step after which OUT no longer looks
    finished) and deleted last, so a build killed half-way leaves a folder that still
    says whose it is, and the next run finishes the deletion."""
    deleting = deleting_manifest(wd)
    if wd.manifest.name in contents.owned:
        os.replace(wd.manifest, deleting)
    last = {wd.manifest.name, deleting.name, wd.work.name, wd.lock.name}
    for name in contents.owned:
        if name not in last:
            _remove(wd.out / name)
    if wd.work.name in contents.owned:
        _remove_work_config_last(wd)
    deleting.unlink(missing_ok=True)


# ---------------------------------------------------------------- deciding


@dataclass(frozen=True)
class Holding:
    """What a destination (OUT, or an object store prefix) holds, as the overwrite rule
    sees it: the same rule for both, so a folder and a prefix refuse the same things."""

    where: str  # the folder or URL, for messages
    noun: str  # "entries" (a folder) or "objects" (a prefix)
    finished: object  # the recorded fingerprint of the finished build it holds ({}: none
    # recorded), None when it holds no finished build
    unfinished: object  # the fingerprint of an unfinished build or upload, or None
    deleting: bool  # an interrupted --overwrite left something to delete
    ours: bool  # some record says tio-data wrote here
    foreign: str  # the entries tio-data did not write, shown ("" when none)


Verdict = Literal["reuse", "empty_first", "continue"]


def overwrite_rule(held: Holding, fingerprint: dict[str, Any], *, overwrite: bool) -> Verdict:
    """What to do with a destination before anything is built or deleted: ``reuse`` (it
    holds this finished build), ``empty_first`` (delete the tio-data build it holds:
    ``--overwrite``, or an interrupted one), ``continue`` (empty, or this build
    unfinished). Anything else is a :class:`BuildError` naming what is in the way."""
    kind = "folder" if held.noun == "entries" else "prefix"
    if overwrite or held.deleting:
        if held.foreign:
            why = (
                f"it holds {held.noun} tio-data did not write: {held.foreign}"
                if held.ours
                else f"it is not a tio-data output ({held.foreign})"
            )
            what = "--overwrite refuses to empty" if overwrite else "cannot finish emptying"
            raise BuildError(f"{what} {held.where}: {why}")
        return "empty_first"
    other = "of another recipe, exclusion list or version; use another --out or --overwrite"
    if held.finished is not None:
        if not same_configuration(held.finished, fingerprint):
            raise BuildError(f"{held.where} holds a finished build {other}")
        return "reuse"
    if held.unfinished is not None and held.unfinished != fingerprint:
        raise BuildError(f"{held.where} holds an unfinished build {other}")
    if held.foreign and not held.ours:
        raise BuildError(
            f"{held.where} is not empty and is not a tio-data output ({held.foreign}); "
            "use another --out"
        )
    if held.foreign:
        raise BuildError(
            f"{held.where} holds {held.noun} tio-data did not write: {held.foreign}; an output "
            f"{kind} must hold only the build: move them away or use another --out"
        )
    return "continue"


def _holding(wd: WorkDir, contents: OutContents) -> Holding:
    manifest = contents.manifest
    finished = (manifest.get("fingerprint") or {}) if manifest is not None else None
    return Holding(
        where=str(wd.out),
        noun="entries",
        finished=finished,
        unfinished=read_json(wd.config) if contents.unfinished else None,
        deleting=contents.deleting is not None,
        ours=contents.ours,
        foreign=_foreign_text(contents) if contents.foreign else "",
    )


def prepare_out(
    wd: WorkDir, fingerprint: dict[str, str], *, overwrite: bool, keep_work: bool
) -> bool:
    """Check OUT (locked, see :class:`OutputLock`) and make it ready; True when it already
    holds this exact build, which is then left as it is (except leftovers of its cleanup).

    A folder is accepted when it is empty, holds this build finished (reused) or
    unfinished (resumed, its temporaries deleted), or with ``--overwrite`` any tio-data
    build, which is deleted first (as is what an interrupted ``--overwrite`` left).
    Anything else, and any foreign entry next to a build that would be written, is
    refused before anything is deleted."""
    contents = survey(wd)
    verdict = overwrite_rule(_holding(wd, contents), fingerprint, overwrite=overwrite)
    if verdict == "empty_first":
        empty_out(wd, contents)  # also what an interrupted --overwrite left to delete
        contents = survey(wd)
        verdict = overwrite_rule(_holding(wd, contents), fingerprint, overwrite=False)
    if verdict == "reuse":
        remove_trash(wd)
        if not keep_work:
            remove_work(wd)
        return True
    remove_temporaries(wd, contents)
    if wd.work.name in contents.owned and not contents.unfinished:
        _remove(wd.work)  # abandoned before config.json was written
    wd.work.mkdir(exist_ok=True)
    write_json(wd.config, fingerprint)
    return False
