"""One file over HTTP(S) from a list of mirrors, resumable and verified."""

from __future__ import annotations

import email.utils
import hashlib
import http.client
import json
import os
import re
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from tio_data import __version__
from tio_data.errors import TioDataError
from tio_data.io.files import sha256_file

_CONTENT_RANGE = re.compile(r"^bytes (\d+)-(\d+)/(\d+|\*)$")
_UNSATISFIED_RANGE = re.compile(r"^bytes \*/(\d+)$")
_PROGRESS_EVERY = 0.25  # seconds between progress calls
_USER_AGENT = f"tio-data/{__version__} (+sources fetch)"


class DownloadError(TioDataError):
    """A file no mirror could deliver as published; the message names every URL tried."""


@dataclass(frozen=True)
class HttpFile:
    """One published file: its mirrors in order, where it goes, what it must be."""

    urls: tuple[str, ...]
    dest: Path
    size: int | None = None  # bytes, when published
    sha256: str | None = None  # lower-case hex, when published

    @property
    def partial(self) -> Path:
        return self.dest.with_name(self.dest.name + ".partial")

    @property
    def meta(self) -> Path:
        return self.dest.with_name(self.dest.name + ".partial.meta")


@dataclass(frozen=True)
class RetryPolicy:
    attempts: int = 6  # failed attempts per mirror (without a byte gained) before the next
    backoff: float = 1.0  # first delay in seconds, doubled after each failed attempt
    max_backoff: float = 60.0
    max_retry_after: float = 600.0  # a longer Retry-After is cut to this
    timeout: float = 60.0  # seconds a connect or a read may take (a stall is a cut)
    chunk: int = 1 << 20  # bytes per read


@dataclass(frozen=True)
class Progress:
    """What a progress display needs: bytes of ``dest`` on disk, of ``total``, and the
    rate of this run's transfer (bytes per second)."""

    dest: Path
    url: str
    done: int
    total: int | None
    rate: float
    final: bool = False


ProgressFn = Callable[[Progress], None]


@dataclass(frozen=True)
class Downloaded:
    """A file in place. ``transferred`` counts the bytes received in this call (0 when
    DEST was already there and verified); ``url`` is None then."""

    dest: Path
    url: str | None
    size: int
    sha256: str
    transferred: int


class _Retry(Exception):
    """This attempt failed in a way worth trying again (after ``delay`` if the server said)."""

    def __init__(self, reason: str, *, delay: float | None = None, gained: bool = False) -> None:
        super().__init__(reason)
        self.delay, self.gained = delay, gained


class _MirrorFailed(Exception):
    """This mirror cannot deliver the file; try the next."""


class _Partial:
    """``DEST.partial`` and the running sha256 of its bytes."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.size = 0
        self.hasher = hashlib.sha256()
        if path.exists():
            with open(path, "rb") as fh:
                while chunk := fh.read(1 << 20):
                    self.hasher.update(chunk)
                    self.size += len(chunk)

    def restart(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "wb"):
            pass
        self.size, self.hasher = 0, hashlib.sha256()

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)
        self.size, self.hasher = 0, hashlib.sha256()


@dataclass
class _Meter:
    """Throttled progress calls for one download."""

    item: HttpFile
    fn: ProgressFn | None
    started: float
    received: int = 0
    last: float = 0.0

    def update(self, url: str, done: int, total: int | None, *, final: bool = False) -> None:
        now = time.monotonic()
        if self.fn is None or (not final and now - self.last < _PROGRESS_EVERY):
            return
        self.last = now
        rate = self.received / max(now - self.started, 1e-6)
        self.fn(Progress(self.item.dest, url, done, total, rate, final))


def download(
    item: HttpFile,
    *,
    policy: RetryPolicy | None = None,
    progress: ProgressFn | None = None,
    sleep: Callable[[float], None] = time.sleep,
) -> Downloaded:
    """Fetch ``item`` into place (or verify it is there); raise :class:`DownloadError`
    naming every mirror's failure when none delivers it.

    Why it is shaped this way: the published files are big (COCO's train2014.zip alone is
    over ten billion bytes) and their hosts are slow, rate-limited and sometimes gone, so a
    download must survive a kill, a cut connection, a 429 and a dead mirror without fetching
    a completed byte twice, and must never leave a file in place that is not the published
    one.

    * The bytes go to ``DEST.partial`` (and what answered to ``DEST.partial.meta``: the URL and
      its ETag/Last-Modified). A rerun asks for the rest with ``Range: bytes=N-`` (and
      ``If-Range`` when the same URL gave a validator); a ``206`` whose ``Content-Range``
      starts at N is appended, a ``200`` (a server that ignores Range, or a file changed
      since) restarts the partial cleanly from byte 0.
    * Retries with exponential backoff: 5xx, 408, 429 (``Retry-After`` honoured, seconds or a
      date), connection errors, a body cut short or stalled (resumed where it stopped). An
      attempt that brought bytes does not count against ``attempts``. Other 4xx (404, 403)
      and a size or checksum mismatch go to the next mirror at once.
    * The expected size and sha256 (when known) are checked before the partial is fsync'ed and
      renamed onto DEST. A mismatch removes the partial and names the URL and both values.
      The sha256 is computed while the bytes arrive (a resumed partial's prefix is read once).
    * The standard library's ``urllib`` and ``http.client``, not ``requests`` (installed in the
      dev venv only through other packages): no dependency for the core install, and direct
      access to the status, the headers and a streaming body, which is all this needs;
      urllib keeps the Range header across redirects (Dropbox, the web archive redirect).
    """
    policy = policy or RetryPolicy()
    if not item.urls:
        raise DownloadError(f"{item.dest}: no URL to fetch it from")
    try:
        return _download(item, policy, progress, sleep)
    except OSError as exc:  # the local side: a full disk, a read-only folder
        raise DownloadError(
            f"cannot write {item.partial}: {exc.strerror or exc}; free space and rerun "
            "(it resumes from the bytes already there)"
        ) from None


def _download(
    item: HttpFile,
    policy: RetryPolicy,
    progress: ProgressFn | None,
    sleep: Callable[[float], None],
) -> Downloaded:
    if item.dest.exists():
        return _verify_existing(item)
    item.dest.parent.mkdir(parents=True, exist_ok=True)
    meter = _Meter(item, progress, time.monotonic())
    partial = _Partial(item.partial)
    failures: list[str] = []
    for url in item.urls:
        try:
            _from_mirror(item, url, partial, policy, meter, sleep)
        except _MirrorFailed as exc:
            failures.append(f"{url}: {exc}")
            continue
        sha = partial.hasher.hexdigest()
        _move_into_place(item, partial)
        meter.update(url, partial.size, partial.size, final=True)
        return Downloaded(item.dest, url, partial.size, sha, meter.received)
    raise DownloadError(f"could not fetch {item.dest.name}: " + "; ".join(failures))


def _verify_existing(item: HttpFile) -> Downloaded:
    """DEST is there: keep it when it is the published file, else say so (never
    overwrite a file a user may have put there)."""
    size = item.dest.stat().st_size
    if item.size is not None and size != item.size:
        raise DownloadError(
            f"{item.dest} exists with {size} bytes, the published file has {item.size}: "
            "remove it to fetch it again"
        )
    sha = sha256_file(item.dest)
    if item.sha256 is not None and sha != item.sha256:
        raise DownloadError(
            f"{item.dest} exists with sha256 {sha}, the published file has {item.sha256}: "
            "remove it to fetch it again"
        )
    return Downloaded(item.dest, None, size, sha, 0)


def _from_mirror(
    item: HttpFile,
    url: str,
    partial: _Partial,
    policy: RetryPolicy,
    meter: _Meter,
    sleep: Callable[[float], None],
) -> None:
    """Bring ``partial`` to the whole file from ``url`` and check it; raise
    :class:`_MirrorFailed` (the partial removed when its bytes are wrong)."""
    failed = 0
    while True:
        try:
            _transfer(item, url, partial, policy, meter)
            break
        except _Retry as exc:
            failed = 0 if exc.gained else failed + 1
            if failed >= policy.attempts:
                raise _MirrorFailed(f"gave up after {failed} failed attempts ({exc})") from None
            delay = exc.delay
            if delay is None:
                delay = 0.0 if exc.gained else policy.backoff * 2 ** (failed - 1)
            sleep(min(delay, policy.max_backoff if exc.delay is None else policy.max_retry_after))
    if item.size is not None and partial.size != item.size:
        got = partial.size
        partial.remove()
        raise _MirrorFailed(f"size mismatch: expected {item.size} bytes, got {got}")
    sha = partial.hasher.hexdigest()
    if item.sha256 is not None and sha != item.sha256:
        partial.remove()
        item.meta.unlink(missing_ok=True)
        raise _MirrorFailed(
            f"sha256 mismatch: expected {item.sha256}, got {sha} (the partial file was removed)"
        )


def _transfer(
    item: HttpFile, url: str, partial: _Partial, policy: RetryPolicy, meter: _Meter
) -> None:
    """One request: append the rest of the file to the partial. Returns when the body is
    complete; raises :class:`_Retry` or :class:`_MirrorFailed`."""
    if item.size is not None and partial.size == item.size:
        return  # a previous run got every byte; only the check and the move were left
    if item.size is not None and partial.size > item.size:
        partial.restart()
    offset = partial.size
    headers = {"User-Agent": _USER_AGENT, "Accept-Encoding": "identity"}
    if offset:
        headers["Range"] = f"bytes={offset}-"
        validator = _validator_for(item, url)
        if validator:
            headers["If-Range"] = validator
    try:
        response = urllib.request.urlopen(
            urllib.request.Request(url, headers=headers), timeout=policy.timeout
        )
    except urllib.error.HTTPError as exc:
        with exc:
            _refused(exc, partial, offset)
        return
    except (urllib.error.URLError, OSError, http.client.HTTPException) as exc:
        raise _Retry(f"connection failed: {_reason(exc)}") from None
    with response:
        start, total = _body_range(response, offset)
        if start != offset:  # a 200: the server ignored Range, or the file changed
            partial.restart()
        if item.size is not None and total is not None and total != item.size:
            raise _MirrorFailed(
                f"size mismatch: expected {item.size} bytes, the server has {total}"
            )
        _write_meta(item, url, response.headers)
        _stream(response, url, partial, total, policy, meter)


def _refused(exc: urllib.error.HTTPError, partial: _Partial, offset: int) -> None:
    """An error status: a 416 on a complete partial is success; else retry or give up."""
    if exc.code == 416 and offset:
        m = _UNSATISFIED_RANGE.match(exc.headers.get("Content-Range", "") or "")
        if m and int(m.group(1)) == offset:
            return  # every byte is there already (the size was not published)
        partial.restart()
        raise _Retry("the range asked for is not on the server: restarting", gained=True)
    if exc.code == 429 or exc.code == 408 or exc.code >= 500:
        raise _Retry(f"HTTP {exc.code}", delay=_retry_after(exc.headers.get("Retry-After")))
    raise _MirrorFailed(f"HTTP {exc.code} {exc.reason}")


def _body_range(response: http.client.HTTPResponse, offset: int) -> tuple[int, int | None]:
    """(first byte of the body, total bytes of the file or None)."""
    length = response.headers.get("Content-Length")
    if response.status == 206:
        m = _CONTENT_RANGE.match(response.headers.get("Content-Range", "") or "")
        if m is None:
            raise _Retry("a 206 without a usable Content-Range")
        total = None if m.group(3) == "*" else int(m.group(3))
        return int(m.group(1)), total
    return 0, int(length) if length and length.isdigit() else None


def _stream(
    response: http.client.HTTPResponse,
    url: str,
    partial: _Partial,
    total: int | None,
    policy: RetryPolicy,
    meter: _Meter,
) -> None:
    gained = 0
    with open(partial.path, "ab") as fh:
        while True:
            try:
                chunk = response.read1(policy.chunk)  # what arrived: a slow body still moves
            except (OSError, http.client.HTTPException) as exc:  # cut, reset, stalled
                fh.flush()
                raise _Retry(
                    f"connection cut after {partial.size} bytes: {_reason(exc)}", gained=gained > 0
                ) from None
            if not chunk:
                break
            try:
                fh.write(chunk)
            except OSError as exc:  # a full disk: retrying cannot help, the partial is kept
                raise DownloadError(
                    f"cannot write {partial.path} after {partial.size} bytes: "
                    f"{exc.strerror or exc}; free space and rerun (it resumes from there)"
                ) from None
            partial.hasher.update(chunk)
            partial.size += len(chunk)
            gained += len(chunk)
            meter.received += len(chunk)
            meter.update(url, partial.size, total)
    if total is not None and partial.size < total:
        raise _Retry(f"body ended at {partial.size} of {total} bytes", gained=gained > 0)


def _move_into_place(item: HttpFile, partial: _Partial) -> None:
    with open(partial.path, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(partial.path, item.dest)
    item.meta.unlink(missing_ok=True)


def _write_meta(item: HttpFile, url: str, headers: http.client.HTTPMessage) -> None:
    """Remember which URL and version the partial's bytes came from (for If-Range)."""
    meta = {"url": url, "etag": headers.get("ETag"), "last_modified": headers.get("Last-Modified")}
    item.meta.write_text(json.dumps(meta), encoding="utf-8")


def _validator_for(item: HttpFile, url: str) -> str | None:
    """The partial's ETag (a strong one) or Last-Modified, when ``url`` gave its bytes."""
    try:
        meta = json.loads(item.meta.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(meta, dict) or meta.get("url") != url:
        return None
    etag = meta.get("etag")
    if isinstance(etag, str) and etag and not etag.startswith("W/"):
        return etag
    modified = meta.get("last_modified")
    return modified if isinstance(modified, str) and modified else None


def _retry_after(value: str | None) -> float | None:
    """Seconds from a ``Retry-After`` header (delta-seconds or an HTTP date)."""
    if not value:
        return None
    value = value.strip()
    if value.isdigit():
        return float(value)
    with suppress(TypeError, ValueError, IndexError):
        when = email.utils.parsedate_to_datetime(value)
        if when.tzinfo is None:
            when = when.replace(tzinfo=UTC)
        return max(0.0, (when - datetime.now(UTC)).total_seconds())
    return None


def _reason(exc: BaseException) -> str:
    if isinstance(exc, urllib.error.URLError) and not isinstance(exc, urllib.error.HTTPError):
        return str(exc.reason)
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
