"""Carrying out a fetch plan: free disk first, then the files, then the images."""

from __future__ import annotations

import fcntl
import os
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

from tio_data.errors import TioDataError
from tio_data.sources import lock as lockfile
from tio_data.sources.transfer.archives import ArchiveError, ExtractLimits, extract
from tio_data.sources.transfer.http import DownloadError, Progress, RetryPolicy, download
from tio_data.sources.transfer.hub import HubError, fetch_file
from tio_data.sources.transfer.openimages_ids import requests_from_tree
from tio_data.sources.transfer.plan import (
    HttpItem,
    HubItem,
    ImagesItem,
    Item,
    ManualItem,
    Plan,
)
from tio_data.sources.transfer.s3 import (
    ESTIMATED_IMAGE_BYTES,
    BucketError,
    ImageRequest,
    fetch_images,
    looks_complete_jpeg,
)

FETCH_LOCK = ".sources-fetch.lock"
_SAVE_EVERY = 5.0  # seconds between lock-file saves while fetching
_DISK_MARGIN = 1.02  # the plan's sizes plus 2 %


class FetchError(TioDataError):
    """A fetch that cannot start (disk space, another fetch running)."""


class DiskSpaceError(FetchError):
    pass


Status = Literal["fetched", "present", "manual", "failed"]


@dataclass(frozen=True)
class Outcome:
    item: Item
    status: Status
    transferred: int = 0
    detail: str = ""


@dataclass(frozen=True)
class FetchReport:
    outcomes: tuple[Outcome, ...]
    lock_problem: str | None = None  # the lock file could not be written

    @property
    def transferred(self) -> int:
        return sum(o.transferred for o in self.outcomes)

    @property
    def failed(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.status == "failed"]


class Events(Protocol):
    """What a display is told (the CLI: a progress bar on a terminal, lines otherwise)."""

    def begin(self, item: Item) -> None: ...
    def progress(self, item: Item, done: int, total: int | None, rate: float) -> None: ...
    def end(self, outcome: Outcome) -> None: ...


class Quiet:
    def begin(self, item: Item) -> None:
        pass

    def progress(self, item: Item, done: int, total: int | None, rate: float) -> None:
        pass

    def end(self, outcome: Outcome) -> None:
        pass


def check_disk(plan: Plan) -> tuple[int, int]:
    """(bytes needed, bytes free) of the plan's folder; :class:`DiskSpaceError` when the
    published sizes do not fit."""
    need = int(plan.disk_bytes * _DISK_MARGIN)
    where = plan.root
    while not where.exists() and where != where.parent:
        where = where.parent
    free = shutil.disk_usage(where).free
    if need > free:
        unknown = len(plan.unknown_sizes)
        more = f" (and {unknown} item(s) of unpublished size)" if unknown else ""
        raise DiskSpaceError(
            f"not enough free space in {plan.root}: the fetch needs {human_bytes(need)}{more}, "
            f"{human_bytes(free)} is free; free some space or fetch part with --only SOURCE"
        )
    return need, free


def run_plan(
    plan: Plan,
    *,
    workers: int = 4,
    policy: RetryPolicy | None = None,
    events: Events | None = None,
    hub_endpoint: str | None = None,
    keep_archives: bool = False,
) -> FetchReport:
    """Fetch every item of ``plan`` that is not done (see the module docstring).

    Why in this order, and how a kill is survived:

    * the free space of the sources folder (``shutil.disk_usage``) is compared with the
      plan's sizes before anything starts (sizes not published are not counted, and the
      report says how many); a full disk later is an error that keeps what is done;
    * HTTP and hub files run ``workers`` at a time; an archive is verified, extracted safely
      and (unless ``keep_archives``) removed; then the OpenImages images the files now on
      disk name are fetched, ``workers`` at a time (their count is known only then);
    * every file fetched (or found in place and verified) is recorded in
      ``DIR/sources.lock.json`` (:mod:`tio_data.sources.lock`), saved every few seconds and
      at the end, so a rerun knows it without hashing it again;
    * one fetch per folder at a time (``DIR/.sources-fetch.lock``, an exclusive ``flock``);
      a kill leaves partial files that the next run resumes (HTTP Range), redoes (an
      extraction, one image) or skips (what the lock or a marker says is done): no completed
      byte is fetched twice.
    """
    events = events or Quiet()
    plan.root.mkdir(parents=True, exist_ok=True)
    check_disk(plan)
    outcomes: list[Outcome] = []
    with _exclusive(plan.root), _Book(plan.root) as book:
        files = [i for i in plan.items if isinstance(i, HttpItem | HubItem)]

        def one(item: Item) -> Outcome:
            events.begin(item)
            outcome = _fetch_item(
                item, plan.root, book, policy, events, hub_endpoint, keep_archives
            )
            events.end(outcome)
            return outcome

        with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
            outcomes += list(pool.map(one, files))
        for item in plan.items:
            if isinstance(item, ImagesItem):
                events.begin(item)
                outcome = _fetch_images(item, plan.root, book, workers, events)
                events.end(outcome)
                outcomes.append(outcome)
            elif isinstance(item, ManualItem):
                outcome = Outcome(item, "present" if item.done else "manual", 0, item.instruction)
                events.end(outcome)
                outcomes.append(outcome)
    return FetchReport(tuple(outcomes), book.problem)


def _fetch_item(
    item: Item,
    root: Path,
    book: _Book,
    policy: RetryPolicy | None,
    events: Events,
    hub_endpoint: str | None,
    keep_archives: bool,
) -> Outcome:
    if item.done:
        return Outcome(item, "present")
    try:
        if isinstance(item, HttpItem):
            return _fetch_http(item, root, book, policy, events, keep_archives)
        assert isinstance(item, HubItem)
        return _fetch_hub(item, root, book, events, hub_endpoint)
    except (DownloadError, ArchiveError, HubError, lockfile.LockError) as exc:
        return Outcome(item, "failed", 0, str(exc))
    except OSError as exc:  # the local side (a full disk) after the transfer
        return Outcome(item, "failed", 0, f"{exc.filename or item.dest}: {exc.strerror or exc}")


def _fetch_http(
    item: HttpItem,
    root: Path,
    book: _Book,
    policy: RetryPolicy | None,
    events: Events,
    keep_archives: bool,
) -> Outcome:
    def progress(p: Progress) -> None:
        events.progress(item, p.done, p.total, p.rate)

    got = download(item.file, policy=policy, progress=progress)
    origin = got.url or book.origin_of(item.dest) or item.file.urls[0]
    book.record(item.dest, origin, got.sha256, item.entry)
    if item.extract_to is not None:
        limits = ExtractLimits()
        if item.file.size is not None:  # a big published archive may need more than the cap
            limits = ExtractLimits(max_total_bytes=max(limits.max_total_bytes, item.file.size * 4))
        extract(item.file.dest, root / item.extract_to, limits=limits, archive_sha256=got.sha256)
        if not keep_archives:
            item.file.dest.unlink(missing_ok=True)
    status: Status = "fetched" if got.transferred else "present"
    return Outcome(item, status, got.transferred)


def _fetch_hub(
    item: HubItem, root: Path, book: _Book, events: Events, endpoint: str | None
) -> Outcome:
    if item.problem is not None:
        raise HubError(item.problem)
    transferred = 0
    base = sum(f.size or 0 for f in item.files)
    done_before = 0
    started = time.monotonic()
    for f in item.files:

        def progress(path: str, done: int, total: int | None, before: int = done_before) -> None:
            rate = (before + done) / max(time.monotonic() - started, 1e-6)
            events.progress(item, before + done, base or None, rate)

        got = fetch_file(item.repo, f, endpoint=endpoint, progress=progress)
        book.record(_rel(got.dest, root), got.origin, got.sha256, item.entry)
        transferred += got.transferred
        done_before += got.size
    return Outcome(item, "fetched" if transferred else "present", transferred)


def _fetch_images(
    item: ImagesItem, root: Path, book: _Book, workers: int, events: Events
) -> Outcome:
    try:
        found = requests_from_tree(root, dict(item.image_specs))
    except TioDataError as exc:
        return Outcome(item, "failed", 0, f"cannot read the ids of the images: {exc}")
    if not found:
        return Outcome(item, "present", 0, "no record names an OpenImages image file")
    missing_now = _missing_images(found, book)
    need = int(missing_now * ESTIMATED_IMAGE_BYTES * _DISK_MARGIN)
    free = shutil.disk_usage(root).free
    if need > free:  # counted only now: the files naming them have just arrived
        return Outcome(
            item,
            "failed",
            0,
            f"{missing_now:,} images to fetch, about {human_bytes(need)}, {human_bytes(free)} "
            "free: free some space, or name fewer images (the openimages source's image_ids "
            "option: TiO's subset is about 28K)",
        )
    transferred, missing, failed = 0, 0, []
    for image_root, requests in sorted(found.items()):

        def progress(done: int, total: int, received: int) -> None:
            events.progress(item, done, total, 0.0)

        try:
            report = fetch_images(
                requests,
                image_root,
                item.bucket,
                workers=workers,
                verified=book.verified_image,
                progress=progress,
            )
        except BucketError as exc:
            return Outcome(item, "failed", transferred, str(exc))
        for f in report.fetched:
            rel = _rel(f.dest, root)
            if f.transferred or not book.has(rel):
                book.record(rel, item.bucket.origin(f.key), f.sha256, item.entry)
        transferred += report.transferred
        missing += len(report.missing)
        failed += [f"{r.image_id}: {why}" for r, why in report.failed]
    if failed or missing:
        detail = f"{missing} image(s) not in the bucket under any split" if missing else ""
        if failed:
            detail = "; ".join([*([detail] if detail else []), *failed[:5]])
            detail += f" ({len(failed)} failed)" if len(failed) > 5 else ""
        return Outcome(item, "failed", transferred, detail)
    return Outcome(item, "fetched" if transferred else "present", transferred)


def _missing_images(found: dict[Path, list[ImageRequest]], book: _Book) -> int:
    """How many of the images are in no split's folder (whole, or unchanged since the lock)."""

    def there(root: Path, req: ImageRequest) -> bool:
        paths = (root / split / f"{req.image_id}.jpg" for split in req.splits)
        return any(p.is_file() and book.verified_image(p) for p in paths)

    return sum(not there(root, req) for root, reqs in found.items() for req in reqs)


# --------------------------------------------------------------------------- the lock


class _Book:
    """The lock's entries by path, recorded from several threads, saved now and then."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.entries = {e.path: e for e in lockfile.load(root).files}
        self.mutex = threading.Lock()
        self.saved = time.monotonic()
        self.dirty = False
        self.problem: str | None = None
        self.every = _SAVE_EVERY  # grows with the lock: a save never takes over 5 % of the time

    def __enter__(self) -> _Book:
        return self

    def __exit__(self, *exc: object) -> None:
        self.save()

    def has(self, rel: str) -> bool:
        return rel in self.entries

    def origin_of(self, rel: str) -> str | None:
        entry = self.entries.get(rel)
        return entry.origin if entry is not None else None

    def record(self, rel: str, origin: str, sha256: str | None, entry: str) -> None:
        """The file as it is now (hashed here unless the transfer hashed it)."""
        new = lockfile.entry_for(self.root, rel, origin, sha256=sha256, entry=entry)
        with self.mutex:
            self.entries[new.path] = new
            self.dirty = True
            due = time.monotonic() - self.saved > self.every
        if due:
            self.save()

    def verified_image(self, path: Path) -> bool:
        """An image in place: its lock entry unchanged, or (not in the lock) a whole JPEG."""
        rel = _rel(path, self.root)
        entry = self.entries.get(rel)
        if entry is not None:
            return lockfile.changed(self.root, entry) is None
        return looks_complete_jpeg(path)

    def save(self) -> None:
        """Write the lock; a failure (a full disk) is kept for the report, never raised
        from a transfer's thread: the files themselves are in place either way."""
        with self.mutex:
            if not self.dirty:
                return
            files = sorted(self.entries.values(), key=lambda e: e.path)
            started = time.monotonic()
            try:
                lockfile.save(self.root, lockfile.SourcesLock(files=files))
            except OSError as exc:
                self.problem = (
                    f"cannot write {self.root / lockfile.LOCK_NAME}: {exc.strerror or exc}"
                )
                return
            self.saved, self.dirty, self.problem = time.monotonic(), False, None
            self.every = max(_SAVE_EVERY, 20 * (self.saved - started))


@contextmanager
def _exclusive(root: Path) -> Iterator[None]:
    path = root / FETCH_LOCK
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FetchError(f"another fetch is writing {root} ({path} is locked)") from None
        yield
    finally:
        os.close(fd)


def _rel(path: Path, root: Path) -> str:
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return str(path)


def human_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:,.0f} {unit}" if unit == "B" else f"{n:,.1f} {unit}"
        n /= 1000
    return f"{n} TB"  # pragma: no cover


class LineEvents:
    """Progress as lines (a log, a pipe, CI): one when an item starts and ends, and one
    every ``every`` seconds per item in between."""

    def __init__(self, write: Callable[[str], None], every: float = 10.0) -> None:
        self.write, self.every = write, every
        self.last: dict[str, float] = {}
        self.mutex = threading.Lock()

    def begin(self, item: Item) -> None:
        if not item.done:
            self.write(f"fetch {item.dest}: from {item.origin}")

    def progress(self, item: Item, done: int, total: int | None, rate: float) -> None:
        now = time.monotonic()
        with self.mutex:
            if now - self.last.get(item.dest, now - self.every) < self.every:
                return
            self.last[item.dest] = now
        if isinstance(item, ImagesItem):
            self.write(f"  {item.dest}: {done:,} of {total or '?'} images")
            return
        of = f" of {human_bytes(total)} ({100 * done / total:.0f}%)" if total else ""
        speed = f" at {human_bytes(rate)}/s" if rate else ""
        self.write(f"  {item.dest}: {human_bytes(done)}{of}{speed}")

    def end(self, outcome: Outcome) -> None:
        item = outcome.item
        if outcome.status == "fetched":
            self.write(f"done {item.dest}: {human_bytes(outcome.transferred)} transferred")
        elif outcome.status == "failed":
            self.write(f"failed {item.dest}: {outcome.detail}")
