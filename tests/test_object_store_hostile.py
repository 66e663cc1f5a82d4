"""``build --out s3://`` against a hostile server, through the real CLI (a subprocess): a
moto server on 127.0.0.1 behind a small WSGI layer that, while armed, answers a request
matching a pattern with a 5xx, with a wrong ETag, or only after a delay. Every failure is
one ``error:`` line in bounded time with no manifest at the destination, and a rerun
against the healed server resumes (the objects already there are reused)."""

from __future__ import annotations

import os
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import boto3
import pytest
from cli_runs import cli_build
from s3_server import moto_backend, serve_s3

from tio_data.pipeline import object_store

pytestmark = pytest.mark.slow  # builds, runs or servers: not in scripts/test.sh --quick

REPO = Path(__file__).resolve().parents[1]
TIMEOUT = 120


@dataclass
class Hostility:
    """What the server does to requests whose method and path match, while ``mode`` is set."""

    mode: str | None = None  # "5xx", "etag", "slow"
    method: str = "PUT"
    path_contains: str = ".tar"
    delay_s: float = 5.0
    hits: int = 0


@dataclass
class Server:
    url: str
    hostility: Hostility

    @property
    def client(self) -> Any:
        return boto3.client("s3", endpoint_url=self.url, region_name="us-east-1")

    def names(self, bucket: str, prefix: str) -> set[str]:
        listing = self.client.list_objects_v2(Bucket=bucket, Prefix=prefix + "/")
        return {o["Key"][len(prefix) + 1 :] for o in listing.get("Contents", [])}


@pytest.fixture(scope="module")
def s3(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    backend = moto_backend()
    hostility = Hostility()

    def hostile(environ: dict[str, Any], start_response: Any) -> Any:
        h = hostility
        hit = (
            h.mode is not None
            and environ["REQUEST_METHOD"] == h.method
            and h.path_contains in environ["PATH_INFO"]
        )
        if not hit:
            return backend(environ, start_response)
        h.hits += 1
        if h.mode == "5xx":
            environ["wsgi.input"].read(int(environ.get("CONTENT_LENGTH") or 0))
            start_response("503 Service Unavailable", [("Content-Type", "application/xml")])
            return [b"<Error><Code>ServiceUnavailable</Code><Message>hostile</Message></Error>"]
        if h.mode == "slow":
            time.sleep(h.delay_s)
            return backend(environ, start_response)

        def wrong_etag(status: str, headers: list[tuple[str, str]], *exc: Any) -> Any:
            headers = [(k, '"0123456789abcdef0123456789abcdef"' if k.lower() == "etag" else v)
                       for k, v in headers]
            return start_response(status, headers, *exc)

        return backend(environ, wrong_etag)

    with serve_s3(hostile, tmp_path_factory.mktemp("s3-home")) as url:
        yield Server(url, hostility)


@pytest.fixture
def healed(s3: Server) -> Iterator[Hostility]:
    yield s3.hostility
    s3.hostility.mode = None
    s3.hostility.hits = 0


@pytest.fixture(scope="module")
def recipe(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("recipe") / "ivg_small_shards.yaml"
    path.write_text(
        f"extends: {REPO / 'recipes' / 'ivg.yaml'}\nname: ivg_small_shards\n"
        "shard: {max_samples: 60}\n"
    )
    return path


# fast failure for the tests: one attempt per call, 2 s to answer
FAST = '{"config_kwargs": {"read_timeout": 2, "retries": {"max_attempts": 1}}}'


def tio_build(recipe: Path, sources: Path, url: str) -> subprocess.CompletedProcess[str]:
    """The real CLI, one worker, fast failures; exit 0 or one ``error:`` line (exit 2)."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    run = cli_build(recipe, sources, url, "--storage-options", FAST, timeout=TIMEOUT, env=env)
    return run.proc


def _fails_then_resumes(
    s3: Server, h: Hostility, recipe: Path, sources: Path, bucket: str, mode: str
) -> None:
    s3.client.create_bucket(Bucket=bucket)
    url = f"s3://{bucket}/ivg"
    h.mode = mode
    failed = tio_build(recipe, sources, url)
    assert failed.returncode == 2 and h.hits > 0
    assert "error: cannot use s3://" in failed.stderr or "error: s3://" in failed.stderr
    assert "manifest.json" not in s3.names(bucket, "ivg")  # never a partial build published
    before = s3.names(bucket, "ivg")
    h.mode = None
    done = tio_build(recipe, sources, url)
    assert done.returncode == 0, done.stderr
    names = s3.names(bucket, "ivg")
    assert "manifest.json" in names and object_store.PUBLISHING not in names
    assert object_store.LOCK not in names
    assert before - {object_store.PUBLISHING, object_store.LOCK} <= names
    if before - {object_store.PUBLISHING, object_store.LOCK}:
        assert "already there" in done.stdout


def test_5xx_on_every_shard_put_is_one_error_and_a_rerun_resumes(
    s3: Server, healed: Hostility, recipe: Path, demo_sources: Path
) -> None:
    _fails_then_resumes(s3, healed, recipe, demo_sources, "hostile-5xx", "5xx")


def test_a_server_slower_than_the_read_timeout_is_one_error_and_a_rerun_resumes(
    s3: Server, healed: Hostility, recipe: Path, demo_sources: Path
) -> None:
    healed.delay_s = 4.0  # twice FAST's read_timeout
    _fails_then_resumes(s3, healed, recipe, demo_sources, "hostile-slow", "slow")


def test_wrong_etags_neither_break_the_upload_nor_fool_the_resume(
    s3: Server, healed: Hostility, recipe: Path, demo_sources: Path
) -> None:
    """ETags are the server's word, not ours (SSE-KMS and S3-compatible stores give ETags
    that are not the MD5): uploads are checked by size and the sha256 the build stores
    in each object's metadata. A server answering every PUT and HEAD with a wrong ETag
    gets the same objects, whose bytes are the manifest's, and a rerun uploads nothing."""
    import hashlib
    import json

    bucket = "hostile-etag"
    s3.client.create_bucket(Bucket=bucket)
    url = f"s3://{bucket}/ivg"
    healed.mode, healed.method, healed.path_contains = "etag", "PUT", "/ivg/"
    done = tio_build(recipe, demo_sources, url)
    assert done.returncode == 0 and healed.hits > 0, done.stderr
    healed.method, healed.hits = "HEAD", 0  # the resume's look at what is there
    again = tio_build(recipe, demo_sources, url)
    assert again.returncode == 0, again.stderr
    assert healed.hits > 0 and "already there" in again.stdout
    manifest = json.loads(
        s3.client.get_object(Bucket=bucket, Key="ivg/manifest.json")["Body"].read()
    )
    for shard in manifest["shards"]:
        body = s3.client.get_object(Bucket=bucket, Key=f"ivg/{shard['name']}")["Body"].read()
        assert hashlib.sha256(body).hexdigest() == shard["sha256"]
