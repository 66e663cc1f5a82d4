"""OpenImages images by id from the public bucket, anonymously and concurrently."""

from __future__ import annotations

import hashlib
import os
import threading
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tio_data.core.image_ids import ImageIdError, global_image_id
from tio_data.errors import TioDataError

OPENIMAGES_BUCKET = "open-images-dataset"
OPENIMAGES_KEY = "{split}/{ImageID}.jpg"
OPENIMAGES_SPLITS = ("train", "validation", "test")
# For plans: the train set's 513 GB over its 1.74M images (the bucket's downsampled copies).
ESTIMATED_IMAGE_BYTES = 295_000
_MISSING_CODES = frozenset({"NoSuchKey", "404", "NotFound"})


class BucketError(TioDataError):
    """The bucket could not be reached or refused every request."""


@dataclass(frozen=True)
class ImageRequest:
    """One image by id, with the splits whose folder may hold it, in the order tried."""

    image_id: str  # 16 lower-case hex digits
    splits: tuple[str, ...]


@dataclass(frozen=True)
class BucketSpec:
    bucket: str = OPENIMAGES_BUCKET
    key: str = OPENIMAGES_KEY  # {split} and {ImageID}
    endpoint: str | None = None  # --s3-endpoint: a mirror
    region: str = "us-east-1"

    def key_of(self, split: str, image_id: str) -> str:
        return self.key.format(split=split, ImageID=image_id)

    def origin(self, key: str) -> str:
        return f"s3://{self.bucket}/{key}"


@dataclass(frozen=True)
class ImageFetched:
    image_id: str
    split: str
    key: str
    dest: Path
    size: int
    sha256: str | None  # None when it was there already (not re-hashed)
    transferred: int


@dataclass
class ImagesReport:
    fetched: list[ImageFetched] = field(default_factory=list)  # incl. those already there
    missing: list[ImageRequest] = field(default_factory=list)  # no split's key exists
    failed: list[tuple[ImageRequest, str]] = field(default_factory=list)

    @property
    def transferred(self) -> int:
        return sum(f.transferred for f in self.fetched)


ImagesProgressFn = Callable[[int, int, int], None]  # (images done, of total, bytes received)
VerifiedFn = Callable[[Path], bool]


def requests_for(
    image_ids: Iterable[str], split: str, *, fallback: bool = False
) -> list[ImageRequest]:
    """The images ``image_ids`` (bare or ``openimages.``-prefixed) of one split, sorted and
    deduplicated; with ``fallback`` the other splits' folders are tried after it (a
    record whose image split is not known: InViG's raw release)."""
    if split not in OPENIMAGES_SPLITS:
        raise ValueError(f"not an OpenImages split: {split!r}")
    splits = (split, *(s for s in OPENIMAGES_SPLITS if s != split)) if fallback else (split,)
    ids = set()
    for raw in image_ids:
        try:
            ids.add(global_image_id("openimages", raw).partition(".")[2])
        except ImageIdError as exc:
            raise TioDataError(f"OpenImages id {str(raw)[:40]!r}: {exc}") from None
    return [ImageRequest(i, splits) for i in sorted(ids)]


def looks_complete_jpeg(path: Path) -> bool:
    """A file that starts with a JPEG SOI and ends with an EOI marker (a cut download
    lacks the end; trailing zero padding is allowed)."""
    try:
        with open(path, "rb") as fh:
            if fh.read(2) != b"\xff\xd8":
                return False
            fh.seek(max(0, os.fstat(fh.fileno()).st_size - 64))
            tail = fh.read().rstrip(b"\x00")
    except OSError:
        return False
    return tail.endswith(b"\xff\xd9")


def make_client(spec: BucketSpec, workers: int) -> Any:
    """An anonymous S3 client (no credential is looked up or sent)."""
    try:
        import botocore.session
        from botocore import UNSIGNED
        from botocore.config import Config
    except ImportError as exc:
        raise BucketError(
            f"OpenImages images need botocore ({exc}): pip install 'tio-data[fetch]'"
        ) from None

    session = botocore.session.get_session()
    config = Config(
        signature_version=UNSIGNED,
        max_pool_connections=max(10, workers),
        retries={"max_attempts": 6, "mode": "standard"},
        connect_timeout=30,
        read_timeout=60,
    )
    return session.create_client(
        "s3", region_name=spec.region, endpoint_url=spec.endpoint, config=config
    )


def fetch_images(
    requests: list[ImageRequest],
    root: Path,
    spec: BucketSpec,
    *,
    workers: int = 8,
    verified: VerifiedFn = looks_complete_jpeg,
    progress: ImagesProgressFn | None = None,
    client: Any = None,
) -> ImagesReport:
    """Every requested image to ``root/{split}/{ImageID}.jpg`` (``root``: the recipe's
    OpenImages image root), ``workers`` at a time; images already there and
    ``verified`` are kept without a request.

    Why: TiO uses about 30K OpenImages images (its detection subset and InViG's); the whole
    release is far larger (README "Getting the sources"). The public bucket
    ``open-images-dataset`` holds every image under ``{split}/{ImageID}.jpg`` (at most 1024
    px on the long side) and is read with unsigned requests, as the official
    ``downloader.py`` and FiftyOne do, so no account is needed and no credential of the
    user's is ever sent (nor to a mirror given by ``--s3-endpoint``).

    botocore (with ``signature_version=UNSIGNED``), not boto3: it is already installed with
    the ``s3`` extra (s3fs depends on it through aiobotocore), a client is thread-safe, and
    its ``standard`` retry mode retries throttling and 5xx with backoff. Each image is a small
    whole object: it is written to ``DEST.partial`` and renamed, so a killed fetch leaves no
    half image under its name, and a rerun skips every image present and verified (the
    caller's check, by default a whole JPEG: SOI at the start, EOI at the end).
    """
    report = ImagesReport()
    lock = threading.Lock()
    done = [0, 0]  # images, bytes
    todo = []
    for req in requests:
        there = _present(req, root, verified)
        if there is not None:
            report.fetched.append(there)
        else:
            todo.append(req)
    if not todo:
        return report
    client = client or make_client(spec, workers)

    def one(req: ImageRequest) -> None:
        result = _fetch_one(req, root, spec, client)
        with lock:
            if isinstance(result, ImageFetched):
                report.fetched.append(result)
                done[1] += result.transferred
            elif result is None:
                report.missing.append(req)
            else:
                report.failed.append((req, result))
            done[0] += 1
            if progress is not None:
                progress(done[0], len(todo), done[1])

    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        list(pool.map(one, todo))
    report.fetched.sort(key=lambda f: f.dest)
    report.missing.sort(key=lambda r: r.image_id)
    report.failed.sort(key=lambda f: f[0].image_id)
    return report


def _present(req: ImageRequest, root: Path, verified: VerifiedFn) -> ImageFetched | None:
    for split in req.splits:
        dest = root / split / f"{req.image_id}.jpg"
        if dest.is_file() and verified(dest):
            key = f"{split}/{req.image_id}.jpg"
            return ImageFetched(req.image_id, split, key, dest, dest.stat().st_size, None, 0)
    return None


def _fetch_one(
    req: ImageRequest, root: Path, spec: BucketSpec, client: Any
) -> ImageFetched | str | None:
    """The image from the first split whose key exists; None if none does; the error's
    text when a request failed (after botocore's retries)."""
    from botocore.exceptions import BotoCoreError, ClientError

    for split in req.splits:
        key = spec.key_of(split, req.image_id)
        try:
            response = client.get_object(Bucket=spec.bucket, Key=key)
            data = response["Body"].read()
        except ClientError as exc:
            code = str(exc.response.get("Error", {}).get("Code", ""))
            if code in _MISSING_CODES:
                continue
            return f"{spec.origin(key)}: {code or exc}"
        except (BotoCoreError, OSError) as exc:
            return f"{spec.origin(key)}: {type(exc).__name__}: {exc}"
        expected = response.get("ContentLength")
        if isinstance(expected, int) and expected != len(data):
            return f"{spec.origin(key)}: {len(data)} bytes received of {expected}"
        dest = root / split / f"{req.image_id}.jpg"
        _write(dest, data)
        sha = hashlib.sha256(data).hexdigest()
        return ImageFetched(req.image_id, split, key, dest, len(data), sha, len(data))
    return None


def _write(dest: Path, data: bytes) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    partial = dest.with_name(dest.name + ".partial")
    with open(partial, "wb") as fh:
        fh.write(data)
    os.replace(partial, dest)
