"""Output to an object store: ``tio-data build --out s3://bucket/prefix``. An object store
has no rename, so a build is built whole into a local staging folder under the local
folder's rules, then published: every file uploaded as one object, ``manifest.json``
last, so a prefix without a manifest is not a finished build, exactly as locally. The
destination's own records decide what is ours, what resumes and who writes
(:func:`build_to_url`). Only ``s3://`` goes through s3fs; a local ``--out`` never imports it.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shutil
import socket
import threading
import uuid
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal
from urllib.parse import unquote

from tio_data.io.files import dumps, read_json, sha256_file
from tio_data.outputs.names import DELETING, LOCK, MANIFEST, PUBLISHING, SHARD_SUFFIXES, SIDE_FILES
from tio_data.pipeline import BuildError, BuildOptions, BuildResult, prepare_context, run_build
from tio_data.pipeline.context import same_configuration
from tio_data.pipeline.outdir import Holding, overwrite_rule
from tio_data.pipeline.workdir import WorkDir

# Every request ends in bounded time: a silent or failing server is one error, not a hang.
# s3fs retries a call (5xx, timeouts) S3FS_RETRIES times (its default: 5), botocore each
# attempt ``max_attempts`` times; worst case per call about 3 x 2 x read_timeout.
# --storage-options replaces the client's (e.g. {"config_kwargs": {"read_timeout": 300}}).
S3FS_RETRIES = 3
BOUNDED_CLIENT: dict[str, Any] = {
    "config_kwargs": {
        "connect_timeout": 10,
        "read_timeout": 60,
        "retries": {"max_attempts": 2, "mode": "standard"},
    },
}
STAGING_ENV = "TIO_DATA_STAGING"
HEARTBEAT_S = 60.0  # how often a running build refreshes its lock object
STALE_AFTER_S = 600.0  # a lock not refreshed for this long is stale, wherever its writer runs
UPLOAD_THREADS = 4  # files uploaded at once (each a single PUT or one multipart upload)
MULTIPART_CHUNK_BYTES = 64 << 20  # a file of 2 chunks or more is a multipart upload
_MAX_PARTS = 10_000  # S3's limit per multipart upload
_S3_SCHEMES = ("s3", "s3a")
_URL = re.compile(r"^(?P<scheme>[A-Za-z][A-Za-z0-9+.-]*)://(?P<rest>.*)$")
_BUCKET = re.compile(r"^[a-z0-9][a-z0-9.-]{1,61}[a-z0-9]$")


class ObjectStoreError(BuildError):
    """The destination cannot be reached, read or written; the message names the URL."""


# ---------------------------------------------------------------- destinations


def is_url(out: str) -> bool:
    return _URL.match(out) is not None


def local_out(out: str) -> Path | None:
    """The folder for a local ``--out`` (a path, or a ``file://`` URL); None for an object
    store URL (see :func:`parse_destination`)."""
    m = _URL.match(out)
    if m is None:
        return Path(out)
    if m["scheme"].lower() != "file":
        return None
    host, _, path = m["rest"].partition("/")
    if host not in ("", "localhost"):
        raise BuildError(f"--out {out}: a file:// URL names a local folder, not host {host!r}")
    return Path("/" + unquote(path))


@dataclass(frozen=True)
class Destination:
    url: str  # normalized: s3://bucket/prefix, no trailing slash
    protocol: str  # the fsspec protocol
    root: str  # bucket/prefix, as fsspec names it

    def path(self, name: str) -> str:
        return f"{self.root}/{name}"

    def url_of(self, name: str) -> str:
        return f"{self.url}/{name}"

    @property
    def bucket(self) -> str:
        return self.root.split("/", 1)[0]

    @property
    def key_prefix(self) -> str:
        """The keys under the destination start with this (``prefix/``, or empty)."""
        _, _, prefix = self.root.partition("/")
        return prefix + "/" if prefix else ""


def parse_destination(url: str) -> Destination:
    """``s3://bucket/prefix`` (or ``s3a://``) checked and normalized: one slash between
    parts, none at the end, no ``.``/``..`` parts."""
    m = _URL.match(url)
    scheme = m["scheme"].lower() if m else ""
    if m is None or scheme not in _S3_SCHEMES:
        raise BuildError(
            f"--out {url}: unsupported URL scheme {scheme!r}; use s3://bucket/prefix, "
            "file:///absolute/path or a local path"
        )
    bucket, *parts = m["rest"].split("/")
    if not _BUCKET.match(bucket):
        raise BuildError(f"--out {url}: {bucket!r} is not an S3 bucket name")
    parts = [p for p in parts if p]
    if any(p in (".", "..") for p in parts):
        raise BuildError(f"--out {url}: '.' and '..' are not allowed in the prefix")
    root = "/".join([bucket, *parts])
    return Destination(f"s3://{root}", "s3", root)


def parse_storage_options(text: str | None) -> dict[str, Any]:
    """``--storage-options``: a JSON object of keyword arguments for the filesystem."""
    if text is None:
        return {}
    try:
        options = json.loads(text)
    except json.JSONDecodeError as exc:
        raise BuildError(f"--storage-options is not JSON: {exc}") from None
    if not isinstance(options, dict):
        raise BuildError("--storage-options must be a JSON object, e.g. '{\"anon\": false}'")
    return options


# ---------------------------------------------------------------- the staging folder


def staging_root() -> Path:
    """Where default staging folders go: ``$TIO_DATA_STAGING``, else the user's cache."""
    if os.environ.get(STAGING_ENV):
        return Path(os.environ[STAGING_ENV])
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "tio-data" / "staging"


def default_staging(dest: Destination) -> Path:
    """The staging folder of a destination: the same on every rerun, so a killed build
    resumes there. It holds ``destination.json`` (which URL it is for) and ``build/``."""
    return staging_root() / hashlib.sha256(dest.url.encode()).hexdigest()[:16]


def _staged_fingerprint(build_dir: Path) -> dict[str, Any] | None:
    """The fingerprint of what a staging build folder holds (finished or not)."""
    wd = WorkDir(build_dir)
    for path in (wd.config, wd.manifest):
        try:
            data = read_json(path)
        except (FileNotFoundError, NotADirectoryError, json.JSONDecodeError):
            continue
        if isinstance(data, dict):
            return data.get("fingerprint", data) if path == wd.manifest else data
    return None


@dataclass(frozen=True)
class StagedFile:
    name: str  # relative posix path: the object's name under the prefix
    path: Path
    size: int
    sha256: str


def _build_files(build_dir: Path) -> list[Path]:
    """The files a build folder publishes: every regular file except hidden ones (``.work``,
    the lock, temporaries, cleanup leftovers), in subfolders too."""
    found = []
    for folder, dirs, files in os.walk(build_dir):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for name in sorted(f for f in files if not f.startswith(".")):
            path = Path(folder, name)
            if path.is_symlink() or not path.is_file():
                raise BuildError(f"staging folder {build_dir}: {path} is not a regular file")
            found.append(path)
    return found


def staged_files(build_dir: Path) -> list[StagedFile]:
    """Every file of a finished build with its size and sha256, manifest last."""
    found = [
        StagedFile(p.relative_to(build_dir).as_posix(), p, p.stat().st_size, sha256_file(p))
        for p in _build_files(build_dir)
    ]
    names = {f.name for f in found}
    manifest = read_json(build_dir / MANIFEST) if MANIFEST in names else None
    missing = sorted(set(manifest.get("files", [])) - names) if manifest else [MANIFEST]
    if missing:
        raise BuildError(f"staging folder {build_dir} is not a finished build: no {missing[0]}")
    return sorted(found, key=lambda f: (f.name == MANIFEST, f.name))


# ---------------------------------------------------------------- the store


class Store:
    """The destination's objects through fsspec, every failure an :class:`ObjectStoreError`
    naming the URL (errors reading local files stay what they are)."""

    def __init__(self, dest: Destination, storage_options: dict[str, Any]) -> None:
        try:
            import fsspec
            import s3fs  # noqa: F401  (fsspec names the package to install less plainly)
        except ImportError:
            raise BuildError(
                f"--out {dest.url} needs fsspec and s3fs: pip install 'tio-data[s3]'"
            ) from None
        self.dest = dest
        options = {"use_listings_cache": False, "skip_instance_cache": True, **BOUNDED_CLIENT}
        with self.errors():
            try:  # the client is made here, so that a misspelled option is a clear error
                self.fs = fsspec.filesystem(dest.protocol, **(options | storage_options))
                self.fs.connect()
                if hasattr(self.fs, "retries"):
                    self.fs.retries = S3FS_RETRIES
            except TypeError as exc:
                raise BuildError(f"--storage-options for {dest.url}: {exc}") from None

    @contextmanager
    def errors(self, name: str | None = None) -> Iterator[None]:
        from botocore.exceptions import BotoCoreError, ClientError, NoCredentialsError

        where = self.dest.url if name is None else self.dest.url_of(name)
        try:
            yield
        except FileExistsError:
            raise  # a conditional PUT that found the object: the caller's business
        except NoCredentialsError:
            raise ObjectStoreError(
                f"no credentials for {where}: set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY "
                "(or AWS_PROFILE), or pass --storage-options"
            ) from None
        except (BotoCoreError, ClientError) as exc:
            raise ObjectStoreError(f"cannot use {where}: {exc}") from None
        except FileNotFoundError as exc:
            if "bucket" in str(exc).lower():
                raise ObjectStoreError(
                    f"{self.dest.url}: bucket {self.dest.bucket!r} does not exist"
                ) from None
            raise ObjectStoreError(f"{where}: not found ({exc})") from None
        except PermissionError as exc:
            raise ObjectStoreError(
                f"{where}: access denied ({exc}); check the credentials"
            ) from None
        except OSError as exc:
            if exc.filename is not None and Path(os.fsdecode(exc.filename)).exists():
                raise  # a local file (reading the staging folder): not the store's fault
            raise ObjectStoreError(f"cannot use {where}: {exc}") from None

    def list(self) -> dict[str, int]:
        """Every object under the prefix: name relative to it → size in bytes."""
        with self.errors():
            found = self.fs.find(self.dest.root, detail=True)
        out = {}
        for path, info in found.items():
            name = path[len(self.dest.root) + 1 :] if path.startswith(self.dest.root + "/") else ""
            if name and not name.endswith("/"):  # "" or "x/": a console's folder marker
                out[name] = int(info["size"])
        return out

    def read(self, name: str) -> bytes | None:
        with self.errors(name):
            try:
                return bytes(self.fs.cat_file(self.dest.path(name)))
            except FileNotFoundError:
                return None

    def sha256(self, name: str) -> str | None:
        """The sha256 this tool stored in the object's metadata (None: none there)."""
        with self.errors(name):
            try:
                return self.fs.metadata(self.dest.path(name)).get("sha256")
            except FileNotFoundError:
                return None

    def age_s(self, name: str) -> float | None:
        """Seconds since the object was last written, by the store's clock."""
        with self.errors(name):
            try:
                modified = self.fs.info(self.dest.path(name))["LastModified"]
            except FileNotFoundError:
                return None
        return (datetime.now(UTC) - modified).total_seconds()

    def put_file(self, f: StagedFile) -> None:
        chunk = max(MULTIPART_CHUNK_BYTES, math.ceil(f.size / _MAX_PARTS))
        with self.errors(f.name):
            self.fs.put_file(
                str(f.path), self.dest.path(f.name), chunksize=chunk, Metadata={"sha256": f.sha256}
            )

    def put_bytes(self, name: str, data: bytes, *, exclusive: bool = False) -> None:
        """One PUT; ``exclusive``: only if no object has the name (FileExistsError)."""
        sha = hashlib.sha256(data).hexdigest()
        mode = "create" if exclusive else "overwrite"
        with self.errors(name):
            self.fs.pipe_file(self.dest.path(name), data, mode=mode, Metadata={"sha256": sha})

    def copy(self, src: str, dst: str) -> None:
        with self.errors(src):
            self.fs.copy(self.dest.path(src), self.dest.path(dst))

    def delete(self, names: list[str]) -> None:
        if names:
            with self.errors(names[0]):
                self.fs.rm([self.dest.path(n) for n in names])

    def abort_incomplete_uploads(self) -> int:
        """Abort the multipart uploads under the prefix that were never completed (a killed
        upload leaves its parts, stored and billed, invisible to a listing)."""
        bucket, n = self.dest.bucket, 0
        page: dict[str, str] = {}
        with self.errors():
            while True:
                listing = self.fs.call_s3(
                    "list_multipart_uploads", Bucket=bucket, Prefix=self.dest.key_prefix, **page
                )
                for upload in listing.get("Uploads", []):
                    key, upload_id = upload["Key"], upload["UploadId"]
                    self.fs.call_s3(
                        "abort_multipart_upload", Bucket=bucket, Key=key, UploadId=upload_id
                    )
                    n += 1
                if not listing.get("IsTruncated"):
                    return n
                page = {
                    "KeyMarker": listing["NextKeyMarker"],
                    "UploadIdMarker": listing["NextUploadIdMarker"],
                }


# ---------------------------------------------------------------- the lock


def _boot_id() -> str:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process
    return True


class RemoteLock:
    """``.tio-data.lock`` under the prefix for a whole build and publish.

    One writer per prefix. S3 has no flock: ``.tio-data.lock`` (host, boot id, pid, a
    token) is created with a conditional PUT (``If-None-Match: *``) before the build
    starts and refreshed every :data:`HEARTBEAT_S` seconds; a second build refuses it
    unless it is stale (its writer on this machine is dead, or it was not refreshed for
    :data:`STALE_AFTER_S`). Before the manifest goes up the writer checks the lock is still
    its own. Two writers that bypass this (another tool, a clock far off) are not detected.
    """

    def __init__(self, store: Store) -> None:
        self.store = store
        self.token = uuid.uuid4().hex
        self.body = (
            dumps(
                {
                    "host": socket.gethostname(),
                    "boot_id": _boot_id(),
                    "pid": os.getpid(),
                    "token": self.token,
                    "started": datetime.now(UTC).isoformat(timespec="seconds"),
                }
            )
            + "\n"
        ).encode()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.lost: str | None = None  # why the lock is no longer ours (seen by the heartbeat)

    def _holder(self) -> dict[str, Any] | None:
        data = self.store.read(LOCK)
        if data is None:
            return None
        try:
            info = json.loads(data)
        except (json.JSONDecodeError, UnicodeDecodeError):
            info = None
        if not isinstance(info, dict) or not isinstance(info.get("pid"), int):
            raise BuildError(
                f"{self.store.dest.url_of(LOCK)} is not a tio-data lock; delete it or use "
                "another --out"
            )
        return info

    def _stale(self, info: dict[str, Any]) -> bool:
        here = info.get("host") == socket.gethostname() and info.get("boot_id") == _boot_id()
        if here and not _pid_alive(info["pid"]):
            return True
        age = self.store.age_s(LOCK)
        return age is not None and age > STALE_AFTER_S

    def acquire(self) -> None:
        for _ in range(3):
            info = self._holder()
            if info is not None and not self._stale(info):
                raise BuildError(
                    f"{self.store.dest.url} is being built by pid {info['pid']} on "
                    f"{info.get('host', '?')} since {info.get('started', '?')}; lock object "
                    f"{self.store.dest.url_of(LOCK)}: wait for that build to finish (the lock "
                    f"is stale {STALE_AFTER_S:.0f} s after its last refresh) or use another --out"
                )
            try:
                self.store.put_bytes(LOCK, self.body, exclusive=info is None)
            except FileExistsError:
                continue  # created by another build since we looked
            if self._holder_token() == self.token:
                self._start_heartbeat()
                return
        raise BuildError(f"{self.store.dest.url}: another build took the lock first")

    def _holder_token(self) -> str | None:
        info = self._holder()
        return None if info is None else info.get("token")

    def _start_heartbeat(self) -> None:
        def beat() -> None:
            while not self._stop.wait(HEARTBEAT_S):
                try:
                    if self._holder_token() != self.token:
                        self.lost = "another build took over the lock"
                        return
                    self.store.put_bytes(LOCK, self.body)
                except BuildError:
                    continue  # a network blip: the next beat retries; check() reads the lock

        self._thread = threading.Thread(target=beat, name="tio-data-lock", daemon=True)
        self._thread.start()

    def check(self) -> None:
        """Raise unless the lock is still ours (before the manifest makes a build final)."""
        if self.lost is None and self._holder_token() != self.token:
            self.lost = "another build took over the lock"
        if self.lost is not None:
            raise BuildError(f"{self.store.dest.url}: {self.lost}; rerun to resume")

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self._holder_token() == self.token:
            self.store.delete([LOCK])

    def __enter__(self) -> RemoteLock:
        self.acquire()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if exc_type is None:
            self.release()
            return
        with suppress(BuildError):  # the error in flight is the one to report
            self.release()


# ---------------------------------------------------------------- what the prefix holds


def _safe_names(names: Any) -> set[str]:
    """The names a record lists that may be objects of ours: relative, no hidden or
    ``..`` part (a crafted manifest must not make --overwrite delete anything else)."""
    if not isinstance(names, list | dict):
        return set()
    return {
        n
        for n in names
        if isinstance(n, str) and n and all(p and not p.startswith(".") for p in n.split("/"))
    }


def _manifest_files(manifest: dict[str, Any]) -> set[str]:
    """Every file a finished build's manifest lists (its ``files``, its shards' three
    files, the fixed names), and the manifest."""
    names = _safe_names(manifest.get("files")) | {MANIFEST, *SIDE_FILES}
    for entry in manifest.get("shards", []):
        name = entry.get("name") if isinstance(entry, dict) else None
        if isinstance(name, str) and name.endswith(".tar"):
            stem = name.removesuffix(".tar")
            names |= _safe_names([stem + s for s in SHARD_SUFFIXES])
    return names


def _record(data: bytes | None) -> dict[str, Any] | None:
    """A manifest or publish record of this tool, else None."""
    if data is None:
        return None
    try:
        record = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    if not isinstance(record, dict):
        return None
    tool = record.get("tool")
    return record if isinstance(tool, dict) and tool.get("name") == "tio-data" else None


@dataclass(frozen=True)
class RemoteContents:
    """What a destination prefix holds.

    The destination's rules mirror the output folder's, decided by its own records:

    * ``.tio-data.publish.json`` (written before the first file) lists the files an
      unfinished publish uploads, with their size and sha256, and the build's fingerprint;
      ``manifest.json`` lists a finished build. Objects neither lists are foreign: a prefix
      holding one is refused, and nothing is ever deleted that they do not list.
    * Resume: an object already there with the local file's size and sha256 (kept in the
      object's metadata, ``x-amz-meta-sha256``) is not uploaded again; a rerun after a kill
      uploads what is missing or different, then the manifest. Incomplete multipart uploads
      a kill left under the prefix are aborted.
    * A prefix holding a finished build with another fingerprint is refused unless
      ``--overwrite``, which deletes only what that build listed, manifest first (copied
      aside to ``.manifest.json.deleting``, deleted last: an interrupted deletion never
      leaves a prefix that looks finished, and the next run finishes it). The old build
      stays intact until the new one is built and about to be published.
    """

    objects: dict[str, int]  # name → size
    manifest: dict[str, Any] | None  # a finished build of this tool
    deleting: dict[str, Any] | None  # the manifest of a build --overwrite was deleting
    publishing: dict[str, Any] | None  # an unfinished publish
    owned: tuple[str, ...]  # objects this tool wrote: what --overwrite deletes
    foreign: tuple[str, ...]

    @property
    def ours(self) -> bool:
        return any(r is not None for r in (self.manifest, self.deleting, self.publishing))


def survey(store: Store) -> RemoteContents:
    objects = store.list()
    manifest = _record(store.read(MANIFEST)) if MANIFEST in objects else None
    deleting = _record(store.read(DELETING)) if DELETING in objects else None
    publishing = _record(store.read(PUBLISHING)) if PUBLISHING in objects else None
    listed = {LOCK}
    for record in (manifest, deleting):
        if record is not None:
            listed |= _manifest_files(record)
    if deleting is not None:
        listed.add(DELETING)
    if publishing is not None:
        listed |= _safe_names(publishing.get("files")) | {PUBLISHING}
    listed.discard(MANIFEST)  # only a manifest of this tool is ours
    if manifest is not None:
        listed.add(MANIFEST)
    owned = tuple(sorted(n for n in objects if n in listed))
    foreign = tuple(sorted(n for n in objects if n not in listed))
    return RemoteContents(objects, manifest, deleting, publishing, owned, foreign)


def _shown(names: tuple[str, ...]) -> str:
    more = len(names) - 5
    return ", ".join(names[:5]) + (f" and {more} more" if more > 0 else "")


def check_destination(
    contents: RemoteContents, fingerprint: dict[str, Any], url: str, *, overwrite: bool
) -> Literal["done", "empty_first", "publish"]:
    """What to do with the prefix: ``done`` (it holds this finished build),
    ``empty_first`` (delete the tio-data build it holds, then publish), ``publish``; by
    the same rule as a folder (:func:`tio_data.pipeline.outdir.overwrite_rule`), and
    anything else is refused before anything is built or deleted."""
    manifest, publishing = contents.manifest, contents.publishing
    held = Holding(
        where=url,
        noun="objects",
        finished=(manifest.get("fingerprint") or {}) if manifest is not None else None,
        unfinished=(publishing.get("fingerprint") or {}) if publishing is not None else None,
        deleting=contents.deleting is not None,
        ours=contents.ours,
        foreign=_shown(contents.foreign) if contents.foreign else "",
    )
    verdict = overwrite_rule(held, fingerprint, overwrite=overwrite)
    return {"reuse": "done", "empty_first": "empty_first", "continue": "publish"}[verdict]


def empty_destination(store: Store, contents: RemoteContents) -> None:
    """``--overwrite``: delete what this tool wrote there, the manifest first (set aside as
    :data:`DELETING`), the records that say whose the rest is last."""
    deleting = DELETING in contents.objects
    if contents.manifest is not None:
        store.copy(MANIFEST, DELETING)
        store.delete([MANIFEST])
        deleting = True
    last = {MANIFEST, DELETING, PUBLISHING, LOCK}
    store.delete([n for n in contents.owned if n not in last])
    if PUBLISHING in contents.objects:
        store.delete([PUBLISHING])
    if deleting:
        store.delete([DELETING])


# ---------------------------------------------------------------- publishing


@dataclass(frozen=True)
class Published:
    uploaded: tuple[str, ...]  # objects written by this run, manifest last
    reused: tuple[str, ...]  # already there with the same size and sha256


def _publish_record(files: list[StagedFile], fingerprint: dict[str, Any]) -> bytes:
    record = {
        "tool": {"name": "tio-data"},
        "fingerprint": fingerprint,
        "files": {f.name: {"size": f.size, "sha256": f.sha256} for f in files},
    }
    return (dumps(record) + "\n").encode()


def publish(
    store: Store,
    build_dir: Path,
    fingerprint: dict[str, Any],
    lock: RemoteLock,
    *,
    overwrite: bool,
) -> Published:
    """Upload the finished build in ``build_dir``: the publish record first, every file not
    already there, a check of sizes, then the manifest and the record's removal."""
    files = staged_files(build_dir)
    contents = survey(store)
    action = check_destination(contents, fingerprint, store.dest.url, overwrite=overwrite)
    if action == "done":
        return Published((), tuple(f.name for f in files))
    if action == "empty_first":
        empty_destination(store, contents)
        contents = survey(store)
    names = {f.name for f in files}
    if contents.publishing is not None:  # a resumed publish: drop what it meant and we do not
        store.delete(sorted(_safe_names(contents.publishing.get("files")) - names))
    store.put_bytes(PUBLISHING, _publish_record(files, fingerprint))
    store.abort_incomplete_uploads()

    def upload(f: StagedFile) -> bool:
        if contents.objects.get(f.name) == f.size and store.sha256(f.name) == f.sha256:
            return False
        store.put_file(f)
        return True

    body, manifest = files[:-1], files[-1]
    with ThreadPoolExecutor(UPLOAD_THREADS, thread_name_prefix="tio-data-upload") as pool:
        sent = list(pool.map(upload, body))
    there = store.list()
    wrong = [f.name for f in body if there.get(f.name) != f.size]
    if wrong:
        raise ObjectStoreError(
            f"{store.dest.url_of(wrong[0])}: the uploaded object does not have the local "
            "file's size; rerun to upload it again"
        )
    lock.check()
    store.put_file(manifest)
    store.delete([PUBLISHING])
    uploaded = [f.name for f, s in zip(body, sent, strict=True) if s] + [manifest.name]
    reused = [f.name for f, s in zip(body, sent, strict=True) if not s]
    return Published(tuple(uploaded), tuple(reused))


# ---------------------------------------------------------------- build → publish


@dataclass(frozen=True)
class PublishResult:
    manifest: dict[str, Any]
    skipped: bool  # the destination already held this build: nothing built or uploaded
    uploaded: tuple[str, ...]
    reused: tuple[str, ...]
    staging: Path  # the build folder used (removed unless kept)
    staging_kept: bool


def build_to_url(
    recipe_path: Path,
    sources: Path,
    url: str,
    options: BuildOptions | None = None,
    *,
    staging: Path | None = None,
    keep_staging: bool = False,
    storage_options: dict[str, Any] | None = None,
    **fields: Any,
) -> PublishResult:
    """Build a recipe into the object store prefix ``url``.

    Order: check the recipe and sources; take the destination's lock; refuse a prefix
    that holds something else (before hours of building); build into the staging folder
    (resuming there after a kill); publish; release the lock; remove the staging folder
    unless ``keep_staging`` or ``keep_work`` (which keeps ``.work`` there). ``fields``
    replace the options' fields by name, as in :func:`run_build`. The destination's rules:
    :class:`RemoteContents` and :class:`RemoteLock`.
    """
    opts = BuildOptions.of(options, **fields)
    overwrite, keep_work = opts.overwrite, opts.keep_work
    dest = parse_destination(url)
    own_root = default_staging(dest) if staging is None else None
    build_dir = own_root / "build" if own_root is not None else staging
    assert build_dir is not None
    fingerprint = prepare_context(recipe_path, sources, build_dir, opts).fingerprint()
    store = Store(dest, storage_options or {})
    with RemoteLock(store) as lock:
        contents = survey(store)
        action = check_destination(contents, fingerprint, dest.url, overwrite=overwrite)
        if action == "done":  # a publish killed after its manifest may have left its record
            store.delete([n for n in (PUBLISHING,) if n in contents.objects])
            assert contents.manifest is not None
            keep = keep_staging or keep_work or own_root is None  # --staging: not ours to clean
            kept = _remove_staging(own_root, build_dir, keep=keep)
            return PublishResult(contents.manifest, True, (), (), build_dir, kept)
        staged = _staged_fingerprint(build_dir)
        other = staged is not None and not same_configuration(staged, fingerprint)
        if other and own_root is None and not overwrite:
            raise BuildError(
                f"--staging {build_dir} holds a build of another recipe, exclusion list or "
                "version; use another --staging or --overwrite"
            )
        if own_root is not None:
            own_root.mkdir(parents=True, exist_ok=True)
            (own_root / "destination.json").write_text(dumps({"url": dest.url}) + "\n")
        result: BuildResult = run_build(
            recipe_path, sources, build_dir, opts, overwrite=overwrite or other
        )
        done = publish(store, build_dir, fingerprint, lock, overwrite=overwrite)
    kept = _remove_staging(own_root, build_dir, keep=keep_staging or keep_work)
    return PublishResult(result.manifest, False, done.uploaded, done.reused, build_dir, kept)


def _remove_staging(own_root: Path | None, build_dir: Path, *, keep: bool) -> bool:
    """Delete the staging folder after a publish; True when it is kept. A default one is
    this tool's cache and goes whole; a ``--staging`` folder loses the build's files, and
    the folder itself only if that empties it."""
    if keep or not build_dir.exists():
        return keep and build_dir.exists()
    if own_root is not None:
        shutil.rmtree(own_root)
        return False
    for path in _build_files(build_dir):
        path.unlink()
    for folder, _, _ in sorted(os.walk(build_dir), key=lambda w: -len(w[0])):
        if not any(Path(folder).iterdir()):
            Path(folder).rmdir()
    return build_dir.exists()
