"""tio_data.sources.transfer.http against a real local HTTP server with injected failures:
resume, retries, Retry-After, mirrors, checksums, a server that ignores Range."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from http_server import Fault, FileServer, serve_files

from tio_data.sources.transfer.http import (
    DownloadError,
    HttpFile,
    Progress,
    RetryPolicy,
    download,
)

DATA = os.urandom(300_000)
SHA = hashlib.sha256(DATA).hexdigest()
FAST = RetryPolicy(attempts=3, backoff=0.01, timeout=5, chunk=16_384)


@pytest.fixture
def server() -> Iterator[FileServer]:
    with serve_files() as s:
        yield s


class Sleeps(list[float]):
    def __call__(self, seconds: float) -> None:
        self.append(seconds)


def item(server: FileServer, tmp_path: Path, *paths: str, **kw: object) -> HttpFile:
    urls = tuple(server.url + p for p in paths)
    return HttpFile(urls, tmp_path / "out" / "file.bin", **kw)  # type: ignore[arg-type]


def test_a_plain_download_is_verified_and_moved_into_place(server: FileServer, tmp_path: Path):
    server.add("/f", DATA)
    seen: list[Progress] = []
    it = item(server, tmp_path, "/f", size=len(DATA), sha256=SHA)
    got = download(it, policy=FAST, progress=seen.append)
    assert it.dest.read_bytes() == DATA
    assert (got.sha256, got.size, got.transferred) == (SHA, len(DATA), len(DATA))
    assert not it.partial.exists() and not it.meta.exists()
    assert seen[-1].final and seen[-1].done == len(DATA) and seen[-1].rate > 0
    again = download(it, policy=FAST)  # in place and verified: nothing asked
    assert again.transferred == 0 and again.url is None
    assert server.served["/f"] == len(DATA)


def test_a_partial_file_is_resumed_with_range(server: FileServer, tmp_path: Path):
    server.add("/f", DATA)
    it = item(server, tmp_path, "/f", size=len(DATA), sha256=SHA)
    it.dest.parent.mkdir(parents=True)
    it.partial.write_bytes(DATA[:100_000])
    got = download(it, policy=FAST)
    assert it.dest.read_bytes() == DATA
    assert got.transferred == len(DATA) - 100_000
    assert server.served["/f"] == len(DATA) - 100_000
    assert server.requests[-1].range == "bytes=100000-"


def test_a_cut_mid_body_is_resumed_where_it_stopped(server: FileServer, tmp_path: Path):
    server.add("/f", DATA)
    server.fail("/f", Fault("cut", after=70_000), Fault("cut", after=50_000))
    it = item(server, tmp_path, "/f", sha256=SHA)
    got = download(it, policy=FAST)
    assert it.dest.read_bytes() == DATA
    assert server.served["/f"] == len(DATA)  # no byte twice
    assert [r.range for r in server.requests] == [None, "bytes=70000-", "bytes=120000-"]
    assert got.transferred == len(DATA)


def test_5xx_is_retried_with_exponential_backoff(server: FileServer, tmp_path: Path):
    server.add("/f", DATA)
    server.fail("/f", Fault("status", code=500), Fault("status", code=503))
    sleeps = Sleeps()
    download(item(server, tmp_path, "/f", sha256=SHA), policy=FAST, sleep=sleeps)
    assert sleeps == [0.01, 0.02]


def test_429_retry_after_is_honoured(server: FileServer, tmp_path: Path):
    server.add("/f", DATA)
    server.fail("/f", Fault("status", code=429, retry_after="7"))
    sleeps = Sleeps()
    download(item(server, tmp_path, "/f", sha256=SHA), policy=FAST, sleep=sleeps)
    assert sleeps == [7.0]


def test_a_server_that_ignores_range_restarts_the_partial_cleanly(
    server: FileServer, tmp_path: Path
):
    server.add("/f", DATA)
    server.fail("/f", Fault("ignore_range"))
    it = item(server, tmp_path, "/f", size=len(DATA), sha256=SHA)
    it.dest.parent.mkdir(parents=True)
    it.partial.write_bytes(DATA[:1000])
    download(it, policy=FAST)
    assert it.dest.read_bytes() == DATA


def test_a_partial_of_another_version_is_restarted_through_if_range(
    server: FileServer, tmp_path: Path
):
    """The partial's bytes came from this URL under another ETag: If-Range gets a 200."""
    server.add("/f", DATA)
    it = item(server, tmp_path, "/f", sha256=SHA)
    it.dest.parent.mkdir(parents=True)
    it.partial.write_bytes(b"x" * 5000)
    it.meta.write_text(json.dumps({"url": f"{server.url}/f", "etag": '"old"'}))
    download(it, policy=FAST)
    assert it.dest.read_bytes() == DATA
    assert server.requests[-1].if_range == '"old"'


def test_a_checksum_mismatch_names_the_url_and_both_hashes(server: FileServer, tmp_path: Path):
    server.add("/f", DATA)
    server.fail("/f", Fault("wrong"))
    it = item(server, tmp_path, "/f", size=len(DATA), sha256=SHA)
    wrong = hashlib.sha256(bytes(b ^ 0xFF for b in DATA)).hexdigest()
    with pytest.raises(DownloadError) as err:
        download(it, policy=FAST)
    message = str(err.value)
    assert f"{server.url}/f" in message and SHA in message and wrong in message
    assert not it.partial.exists() and not it.dest.exists()


def test_a_size_the_server_contradicts_is_refused(server: FileServer, tmp_path: Path):
    server.add("/f", DATA)
    it = item(server, tmp_path, "/f", size=len(DATA) + 1)
    with pytest.raises(DownloadError, match="size mismatch"):
        download(it, policy=FAST)
    assert not it.dest.exists()


def test_mirrors_are_tried_in_order(server: FileServer, tmp_path: Path):
    server.add("/good", DATA)
    server.add("/busy", DATA)
    server.fail("/busy", *[Fault("status", code=502)] * 3)
    it = item(server, tmp_path, "/gone", "/busy", "/good", sha256=SHA)
    got = download(it, policy=FAST, sleep=Sleeps())
    assert got.url == f"{server.url}/good" and it.dest.read_bytes() == DATA
    assert [r.path for r in server.requests] == ["/gone", "/busy", "/busy", "/busy", "/good"]


def test_every_mirror_failing_is_one_error_naming_each(server: FileServer, tmp_path: Path):
    it = item(server, tmp_path, "/a", "/b")
    with pytest.raises(DownloadError) as err:
        download(it, policy=FAST)
    assert f"{server.url}/a: HTTP 404" in str(err.value)
    assert f"{server.url}/b: HTTP 404" in str(err.value)


def test_a_slow_trickle_arrives_whole_with_progress(server: FileServer, tmp_path: Path):
    data = DATA[:40_000]
    server.add("/f", data)
    server.fail("/f", Fault("trickle", chunk=2000, delay=0.02))
    seen: list[Progress] = []
    download(item(server, tmp_path, "/f"), policy=FAST, progress=seen.append)
    assert (tmp_path / "out" / "file.bin").read_bytes() == data
    assert len(seen) >= 2 and [p.done for p in seen] == sorted(p.done for p in seen)


def test_a_complete_partial_without_a_published_size_is_finished_by_a_416(
    server: FileServer, tmp_path: Path
):
    server.add("/f", DATA)
    it = item(server, tmp_path, "/f")
    it.dest.parent.mkdir(parents=True)
    it.partial.write_bytes(DATA)
    got = download(it, policy=FAST)
    assert got.transferred == 0 and it.dest.read_bytes() == DATA


def test_a_different_file_in_place_is_never_overwritten(server: FileServer, tmp_path: Path):
    server.add("/f", DATA)
    it = item(server, tmp_path, "/f", sha256=SHA)
    it.dest.parent.mkdir(parents=True)
    it.dest.write_bytes(b"mine")
    with pytest.raises(DownloadError, match="remove it to fetch it again"):
        download(it, policy=FAST)
    assert it.dest.read_bytes() == b"mine"


def test_a_stalled_body_is_a_cut_and_resumed(server: FileServer, tmp_path: Path):
    """No byte for longer than the read timeout: the request is dropped and the rest
    asked for with Range (the server's stalled answer never completes)."""
    server.add("/f", DATA)
    server.fail("/f", Fault("hold", after=100_000))
    policy = RetryPolicy(attempts=3, backoff=0.01, timeout=0.5, chunk=16_384)
    it = item(server, tmp_path, "/f", sha256=SHA)
    download(it, policy=policy)
    assert it.dest.read_bytes() == DATA
    assert [r.range for r in server.requests] == [None, "bytes=100000-"]


def test_retry_after_as_seconds_or_a_date():
    from datetime import UTC, datetime, timedelta
    from email.utils import format_datetime

    from tio_data.sources.transfer.http import _retry_after

    assert _retry_after("120") == 120.0
    later = format_datetime(datetime.now(UTC) + timedelta(seconds=3600), usegmt=True)
    assert 3500 < (_retry_after(later) or 0) <= 3600
    assert _retry_after("soon") is None and _retry_after(None) is None
