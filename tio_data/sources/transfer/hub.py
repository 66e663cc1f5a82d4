"""Files of a hub dataset repository, at a pinned revision, where the adapters read them."""

from __future__ import annotations

import fnmatch
import importlib
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tio_data.errors import TioDataError
from tio_data.io.files import sha256_file

_COMMIT = re.compile(r"^[0-9a-f]{40}$")


class HubError(TioDataError):
    """A hub file that could not be listed, fetched or verified."""


@dataclass(frozen=True)
class HubRepo:
    """Which files of which repository at which commit, and the folder they go to."""

    repo: str  # "jxu124/invig"
    revision: str  # a 40-hex commit
    dest: Path  # the source folder: files keep their repo paths under it
    allow_patterns: tuple[str, ...] = ("data/*.parquet",)
    repo_type: str = "dataset"


@dataclass(frozen=True)
class HubFile:
    path: str  # in the repository
    size: int | None
    sha256: str | None  # the LFS oid (the file's sha256), when an LFS file


@dataclass(frozen=True)
class HubFetched:
    repo: str
    revision: str
    path: str
    dest: Path
    size: int
    sha256: str
    transferred: int  # bytes fetched now (0: it was there)

    @property
    def origin(self) -> str:
        return hub_origin(self.repo, self.revision, self.path)


HubProgressFn = Callable[[str, int, int | None], None]  # (path, bytes done, total)


def hub_origin(repo: str, revision: str, path: str, repo_type: str = "dataset") -> str:
    """A hub file's origin as the lock records it: ``hf://datasets/{repo}@{rev}/{path}``."""
    return f"hf://{repo_type}s/{repo}@{revision}/{path}"


def resolve_revision(
    repo: str, revision: str | None, *, endpoint: str | None = None, repo_type: str = "dataset"
) -> str:
    """The commit ``revision`` names (a branch, a tag, or None: the default branch): what
    a fetch pins when the catalog names no commit, and records in the lock."""
    if revision is not None and _COMMIT.match(revision):
        return revision
    api = _hub().HfApi(endpoint=endpoint, token=False if endpoint else None)
    try:
        info = api.repo_info(repo, repo_type=repo_type, revision=revision)
    except _network_errors() as exc:
        raise HubError(f"hub {repo}@{revision or 'default branch'}: {exc}") from None
    if not isinstance(info.sha, str) or not _COMMIT.match(info.sha):
        raise HubError(f"hub {repo}@{revision or 'default branch'}: the hub gave no commit")
    return info.sha


def list_files(repo: HubRepo, *, endpoint: str | None = None) -> list[HubFile]:
    """The repository's files at the revision that match ``allow_patterns``, sorted."""
    _check_revision(repo)
    api = _hub().HfApi(endpoint=endpoint, token=False if endpoint else None)
    try:
        info = api.repo_info(
            repo.repo, repo_type=repo.repo_type, revision=repo.revision, files_metadata=True
        )
    except _network_errors() as exc:
        raise HubError(f"hub {repo.repo}@{repo.revision}: cannot list the files: {exc}") from None
    found = []
    for sibling in info.siblings or []:
        if any(fnmatch.fnmatch(sibling.rfilename, p) for p in repo.allow_patterns):
            lfs = sibling.lfs
            found.append(
                HubFile(sibling.rfilename, sibling.size, lfs.sha256 if lfs is not None else None)
            )
    return sorted(found, key=lambda f: f.path)


def fetch_file(
    repo: HubRepo,
    file: HubFile,
    *,
    endpoint: str | None = None,
    progress: HubProgressFn | None = None,
) -> HubFetched:
    """One file into ``repo.dest / file.path``, checked against its listed size and sha256.

    Why: the hub copies (``jxu124/invig``, ``guesswhat``, ``refcoco``, ...) change from upload to
    upload (the parquet names carry a hash; one revision had two ``test-*`` files; a later
    InViG revision embeds its images), so a fetch names a commit, never a branch. The files go
    through ``huggingface_hub`` (its resumable downloads, its auth and mirror handling) with
    ``local_dir`` = the source folder, so ``data/{split}-*.parquet`` lands exactly where the
    guesswhat, invig and refcoco adapters look (``{source path}/data/*.parquet``); its own
    bookkeeping stays in ``{source path}/.cache/huggingface/``, which no adapter reads. With a
    commit hash as revision, a file already there with its metadata is returned without a
    request, so a second fetch transfers nothing.

    The endpoint is ``--hub-endpoint`` when given (then no token is sent: a mirror is a third
    party), else ``huggingface_hub``'s own (``HF_ENDPOINT``, read when it is imported).
    Listing the revision (sizes and LFS sha256 of every file) makes the plan's byte counts and
    lets every file be checked against its published sha256 after the download.
    """
    _check_revision(repo)
    hf_hub_download = _hub().hf_hub_download
    dest = repo.dest / file.path
    before = dest.stat().st_size if dest.is_file() else None
    try:
        got = hf_hub_download(
            repo.repo,
            file.path,
            repo_type=repo.repo_type,
            revision=repo.revision,
            local_dir=repo.dest,
            endpoint=endpoint,
            token=False if endpoint else None,
            tqdm_class=_tqdm_for(file.path, progress),
        )
    except (*_network_errors(), ValueError) as exc:
        raise HubError(f"hub {repo.repo}@{repo.revision}/{file.path}: {exc}") from None
    path = Path(str(got))
    size = path.stat().st_size
    if file.size is not None and size != file.size:
        path.unlink()  # not the published file: never left in place (a rerun fetches it)
        raise HubError(
            f"hub {repo.repo}@{repo.revision}/{file.path}: {size} bytes, the hub lists "
            f"{file.size} (the file was removed)"
        )
    sha = sha256_file(path)
    if file.sha256 is not None and sha != file.sha256:
        path.unlink()
        raise HubError(
            f"hub {repo.repo}@{repo.revision}/{file.path}: sha256 mismatch: expected "
            f"{file.sha256}, got {sha} (the file was removed)"
        )
    fresh = before is None or before != size
    return HubFetched(repo.repo, repo.revision, file.path, path, size, sha, size if fresh else 0)


def _hub() -> Any:
    """huggingface_hub, or a one-line error naming the extra that installs it."""
    try:
        return importlib.import_module("huggingface_hub")
    except ImportError as exc:
        raise HubError(
            f"hub files need huggingface_hub ({exc}): pip install 'tio-data[fetch]'"
        ) from None


def _network_errors() -> tuple[type[BaseException], ...]:
    """What huggingface_hub raises for an unreachable or refusing hub: its HTTP errors,
    and the transport's (httpx2, httpx or requests, by version), which it lets through."""
    from huggingface_hub.errors import HfHubHTTPError

    found: list[type[BaseException]] = [HfHubHTTPError, OSError]
    for module, name in (
        ("httpx2", "HTTPError"),
        ("httpx", "HTTPError"),
        ("requests", "RequestException"),
    ):
        try:
            found.append(getattr(importlib.import_module(module), name))
        except (ImportError, AttributeError):
            continue
    return tuple(found)


def _check_revision(repo: HubRepo) -> None:
    if not _COMMIT.match(repo.revision):
        raise HubError(
            f"hub {repo.repo}: revision {repo.revision!r} is not a commit hash (40 hex "
            "digits): a branch moves, so a fetch would not be reproducible"
        )


def _tqdm_for(path: str, progress: HubProgressFn | None) -> Any:
    """A tqdm class that reports to ``progress`` and prints nothing (huggingface_hub
    accepts ``tqdm_class``; its own bars would fight the CLI's)."""
    from tqdm.auto import tqdm

    class _Reporting(tqdm):  # type: ignore[misc, type-arg]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            kwargs["disable"] = False
            kwargs["file"] = open(os.devnull, "w")  # noqa: SIM115 - closed in close()
            super().__init__(*args, **kwargs)

        def update(self, n: float | None = 1) -> bool | None:
            out = super().update(n)
            if progress is not None:
                progress(path, int(self.n), int(self.total) if self.total else None)
            return out

        def close(self) -> None:
            super().close()
            fp = getattr(self, "fp", None)
            if fp is not None and not fp.closed:
                fp.close()

    return _Reporting
