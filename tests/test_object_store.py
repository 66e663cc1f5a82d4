"""``build --out s3://...`` against a real local S3 server (moto in server mode, started
here on 127.0.0.1 with a free port and a log of every request it serves): the objects are
a local build's bytes, the manifest is written last, a kill during upload resumes with only
the missing objects, foreign and other builds are refused, errors are one line."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from unittest.mock import ANY

import boto3
import pytest
from click.testing import Result
from s3_server import moto_backend, serve_s3
from typer.testing import CliRunner

from tio_data.cli import app
from tio_data.io.files import dumps
from tio_data.pipeline import BuildError, object_store, run_build
from tio_data.pipeline.object_store import (
    LOCK,
    MANIFEST,
    PUBLISHING,
    RemoteLock,
    Store,
    default_staging,
    local_out,
    parse_destination,
    publish,
)

pytestmark = pytest.mark.slow  # builds, runs or servers: not in scripts/test.sh --quick

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()


# ---------------------------------------------------------------- the server


@dataclass
class S3Server:
    """A moto S3 server in a thread of this process; ``requests`` logs what it served."""

    url: str
    requests: list[tuple[str, str, str]] = field(default_factory=list)  # method, path, query

    @property
    def client(self) -> Any:
        return boto3.client("s3", endpoint_url=self.url, region_name="us-east-1")

    def bucket(self, name: str) -> str:
        self.client.create_bucket(Bucket=name)
        return name

    def objects(self, bucket: str, prefix: str) -> dict[str, bytes]:
        """Every object under ``prefix/``, by name relative to it."""
        c, out = self.client, {}
        for page in c.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix + "/"):
            for o in page.get("Contents", []):
                body = c.get_object(Bucket=bucket, Key=o["Key"])["Body"].read()
                out[o["Key"][len(prefix) + 1 :]] = body
        return out

    def names(self, bucket: str, prefix: str) -> set[str]:
        listing = self.client.list_objects_v2(Bucket=bucket, Prefix=prefix + "/")
        return {o["Key"][len(prefix) + 1 :] for o in listing.get("Contents", [])}

    def writes(self, bucket: str, prefix: str, since: int = 0) -> list[str]:
        """Names of the objects written (a PUT, or a multipart upload completed), in order."""
        start, out = f"/{bucket}/{prefix}/", []
        for method, path, query in self.requests[since:]:
            name = path[len(start) :] if path.startswith(start) else None
            plain_put = method == "PUT" and "partNumber" not in query
            completed = method == "POST" and query.startswith("uploadId")
            if name and (plain_put or completed):
                out.append(name)
        return out


@pytest.fixture(scope="module")
def s3(tmp_path_factory: pytest.TempPathFactory) -> Iterator[S3Server]:
    """The server, and this process's (and its children's) environment pointing at it."""
    backend = moto_backend()
    server: S3Server | None = None

    def logged(environ: dict[str, Any], start_response: Any) -> Any:
        assert server is not None
        server.requests.append(
            (environ["REQUEST_METHOD"], environ["PATH_INFO"], environ.get("QUERY_STRING", ""))
        )
        return backend(environ, start_response)

    with serve_s3(logged, tmp_path_factory.mktemp("s3-home")) as url:
        server = S3Server(url)
        yield server


# ---------------------------------------------------------------- builds to compare with


@pytest.fixture(scope="module")
def recipe(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """ivg with 60 samples per shard: 13 shards, 42 files (enough to kill an upload midway)."""
    path = tmp_path_factory.mktemp("recipe") / "ivg_small_shards.yaml"
    path.write_text(
        f"extends: {REPO / 'recipes' / 'ivg.yaml'}\nname: ivg_small_shards\n"
        "shard: {max_samples: 60}\n"
    )
    return path


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and not p.relative_to(root).as_posix().startswith(".")
    }


@pytest.fixture(scope="module")
def reference(recipe: Path, demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A local build of the recipe: what the bucket must hold, byte for byte."""
    out = tmp_path_factory.mktemp("reference") / "out"
    run_build(recipe, demo_sources, out, progress=False)
    tree = tree_bytes(out)
    assert len(tree) > 20
    return tree


def cli_args(recipe: Path, sources: Path, out: str, *extra: str) -> list[str]:
    return [
        "build",
        "--recipe",
        str(recipe),
        "--sources",
        str(sources),
        "--out",
        out,
        "--workers",
        "1",
        "--no-progress",
        *extra,
    ]


def one_error_line(result: Result) -> str:
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert result.exit_code == 2, result.output
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), result.stderr
    return lines[0]


# ---------------------------------------------------------------- a build, uploaded


def test_the_objects_are_a_local_build_and_the_manifest_is_written_last(
    s3: S3Server, recipe: Path, demo_sources: Path, reference: dict
) -> None:
    bucket, url = s3.bucket("corpus"), "s3://corpus/ivg"
    mark = len(s3.requests)
    result = runner.invoke(app, cli_args(recipe, demo_sources, url))
    assert result.exit_code == 0, result.output
    assert s3.objects(bucket, "ivg") == reference  # no lock, no publish record left
    writes = s3.writes(bucket, "ivg", mark)
    data = [w for w in writes if w not in (LOCK, PUBLISHING)]
    assert writes[0] == LOCK and writes.index(PUBLISHING) < writes.index(data[0])
    assert data[-1] == MANIFEST and sorted(data) == sorted(reference)  # each once, manifest last
    meta = s3.client.head_object(Bucket=bucket, Key="ivg/train-000000.tar")["Metadata"]
    assert meta["sha256"] == json.loads(reference["train-000000.stats.json"])["sha256"]
    assert not default_staging(parse_destination(url)).exists()  # removed after the upload
    assert f"uploaded {len(reference)} objects, 0 already there" in result.output

    mark = len(s3.requests)
    again = runner.invoke(app, cli_args(recipe, demo_sources, url))
    assert again.exit_code == 0, again.output
    assert "already holds this build; nothing to do" in again.output
    assert s3.writes(bucket, "ivg", mark) == [LOCK]  # the lock alone: nothing built or uploaded
    assert s3.objects(bucket, "ivg") == reference


_SLOW_UPLOADS = """
import sys, time
from tio_data.pipeline import object_store

object_store.UPLOAD_THREADS = 1
real_put = object_store.Store.put_file


def slow_put(self, f):
    time.sleep(0.25)  # a slow network: time for the test to see some objects and kill
    real_put(self, f)


object_store.Store.put_file = slow_put
from tio_data.cli import app

app(sys.argv[1:])
"""


def test_sigkill_during_the_upload_then_rerun_uploads_only_what_is_missing(
    s3: S3Server, recipe: Path, demo_sources: Path, reference: dict
) -> None:
    bucket, url = s3.bucket("killed"), "s3://killed/ivg"
    proc = subprocess.Popen(
        [sys.executable, "-c", _SLOW_UPLOADS, *cli_args(recipe, demo_sources, url)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        if len(s3.names(bucket, "ivg") & set(reference)) >= 3:
            break
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    time.sleep(0.3)  # a request the server had whole when the client died completes
    before = s3.names(bucket, "ivg")
    uploaded = before & set(reference)
    assert 3 <= len(uploaded) < len(reference) - 5, "the kill did not land mid-upload"
    assert MANIFEST not in before and {LOCK, PUBLISHING} <= before  # unfinished, lock stale
    staging = default_staging(parse_destination(url)) / "build"
    assert (staging / MANIFEST).exists()  # the build had finished; the upload had not

    mark = len(s3.requests)
    result = runner.invoke(app, cli_args(recipe, demo_sources, url))
    assert result.exit_code == 0, result.output
    data = [w for w in s3.writes(bucket, "ivg", mark) if w not in (LOCK, PUBLISHING)]
    assert sorted(data) == sorted(set(reference) - uploaded) and data[-1] == MANIFEST
    assert s3.objects(bucket, "ivg") == reference
    assert not staging.exists()


# ---------------------------------------------------------------- what the prefix holds


def upload_tree(s3: S3Server, bucket: str, prefix: str, tree: dict[str, bytes]) -> None:
    for name, body in tree.items():
        s3.client.put_object(Bucket=bucket, Key=f"{prefix}/{name}", Body=body)


def test_another_build_is_refused_and_overwrite_deletes_only_what_it_listed(
    s3: S3Server, recipe: Path, demo_sources: Path, reference: dict
) -> None:
    bucket, url = s3.bucket("other"), "s3://other/ivg"
    upload_tree(s3, bucket, "ivg", reference)
    s3.client.put_object(Bucket=bucket, Key="ivg-notes.txt", Body=b"beside the prefix")
    refused = runner.invoke(app, cli_args(recipe, demo_sources, url, "--seed", "1"))
    assert "holds a finished build of another recipe" in one_error_line(refused)
    assert s3.objects(bucket, "ivg") == reference

    mark = len(s3.requests)
    args = cli_args(recipe, demo_sources, url, "--seed", "1", "--overwrite", "--keep-staging")
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    new = s3.objects(bucket, "ivg")
    manifest = json.loads(new[MANIFEST])
    assert manifest["seed"] == 1 and set(new) == {*manifest["files"], MANIFEST}
    assert s3.writes(bucket, "ivg", mark)[-1] == MANIFEST
    body = s3.client.get_object(Bucket=bucket, Key="ivg-notes.txt")["Body"].read()
    assert body == b"beside the prefix"  # "ivg-notes.txt" is not under "ivg/": not touched
    staging = default_staging(parse_destination(url)) / "build"
    assert "staging folder kept" in result.output and tree_bytes(staging) == new


def test_foreign_objects_are_refused_even_with_overwrite(
    s3: S3Server, recipe: Path, demo_sources: Path, reference: dict
) -> None:
    bucket = s3.bucket("foreign")
    s3.client.put_object(Bucket=bucket, Key="mine/notes.txt", Body=b"a user's file")
    for extra in ((), ("--overwrite",)):
        line = one_error_line(
            runner.invoke(app, cli_args(recipe, demo_sources, "s3://foreign/mine", *extra))
        )
        assert "is not a tio-data output (notes.txt)" in line
    upload_tree(s3, bucket, "built", reference)
    s3.client.put_object(Bucket=bucket, Key="built/train-000099.tar", Body=b"not listed")
    line = one_error_line(
        runner.invoke(app, cli_args(recipe, demo_sources, "s3://foreign/built", "--overwrite"))
    )
    assert "tio-data did not write: train-000099.tar" in line
    assert s3.names(bucket, "built") == {*reference, "train-000099.tar"}  # nothing deleted
    assert s3.names(bucket, "mine") == {"notes.txt"}


def test_an_overwrite_killed_half_way_is_finished_by_the_next_run(
    s3: S3Server, recipe: Path, demo_sources: Path, reference: dict
) -> None:
    """The old manifest set aside as .manifest.json.deleting, some of its files gone: the
    prefix no longer looks finished, and a rerun without --overwrite finishes the job."""
    bucket, url = s3.bucket("halfway"), "s3://halfway/ivg"
    upload_tree(s3, bucket, "ivg", {k: v for k, v in reference.items() if k != MANIFEST})
    s3.client.put_object(Bucket=bucket, Key="ivg/.manifest.json.deleting", Body=reference[MANIFEST])
    s3.client.delete_object(Bucket=bucket, Key="ivg/train-000000.tar")
    result = runner.invoke(app, cli_args(recipe, demo_sources, url))
    assert result.exit_code == 0, result.output
    assert s3.objects(bucket, "ivg") == reference


# ---------------------------------------------------------------- the lock


def write_lock(s3: S3Server, bucket: str, prefix: str, **holder: Any) -> None:
    s3.client.put_object(Bucket=bucket, Key=f"{prefix}/{LOCK}", Body=dumps(holder).encode())


def test_a_live_lock_refuses_a_second_build_before_it_builds(
    s3: S3Server, recipe: Path, demo_sources: Path
) -> None:
    bucket, url = s3.bucket("locked"), "s3://locked/ivg"
    boot_id = object_store._boot_id()
    write_lock(s3, bucket, "ivg", host=socket.gethostname(), boot_id=boot_id, pid=os.getpid())
    line = one_error_line(runner.invoke(app, cli_args(recipe, demo_sources, url)))
    assert f"s3://locked/ivg is being built by pid {os.getpid()} on {socket.gethostname()}" in line
    assert not default_staging(parse_destination(url)).exists()  # refused before building
    write_lock(s3, bucket, "ivg", host="elsewhere", pid=1)
    line = one_error_line(runner.invoke(app, cli_args(recipe, demo_sources, url)))
    assert "being built by pid 1 on elsewhere" in line
    s3.client.put_object(Bucket=bucket, Key=f"ivg/{LOCK}", Body=b"my notes")
    line = one_error_line(runner.invoke(app, cli_args(recipe, demo_sources, url)))
    assert "is not a tio-data lock" in line


def test_a_stale_lock_is_taken_over_and_released(
    s3: S3Server, monkeypatch: pytest.MonkeyPatch
) -> None:
    bucket = s3.bucket("stale")
    store = Store(parse_destination("s3://stale/p"), {})
    write_lock(s3, bucket, "p", host="elsewhere", pid=1)
    monkeypatch.setattr(object_store, "STALE_AFTER_S", 0.0)  # not refreshed "for too long"
    monkeypatch.setattr(object_store, "HEARTBEAT_S", 0.05)
    mark = len(s3.requests)
    with RemoteLock(store) as lock:
        holder = json.loads(s3.objects(bucket, "p")[LOCK])
        assert holder["token"] == lock.token and holder["pid"] == os.getpid()
        deadline = time.monotonic() + 30
        while s3.writes(bucket, "p", mark).count(LOCK) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert s3.writes(bucket, "p", mark).count(LOCK) >= 3  # taken over, then refreshed
        lock.check()
        with pytest.raises(FileExistsError):  # how a second build's create-if-absent fails
            store.put_bytes(LOCK, b"{}", exclusive=True)
    assert s3.names(bucket, "p") == set()  # released
    monkeypatch.setattr(object_store, "HEARTBEAT_S", 3600.0)
    with RemoteLock(store) as lock:
        write_lock(s3, bucket, "p", host="elsewhere", pid=1, token="theirs")
        with pytest.raises(BuildError, match="another build took over the lock"):
            lock.check()
    assert s3.names(bucket, "p") == {LOCK}  # not ours any more: left to its holder


# ---------------------------------------------------------------- big files, killed uploads


def fake_build(folder: Path, files: dict[str, bytes]) -> dict[str, str]:
    """A folder shaped as a finished build (a manifest listing ``files``)."""
    folder.mkdir()
    for name, body in files.items():
        (folder / name).write_bytes(body)
    fingerprint = {"recipe_sha256": "0" * 64}
    manifest = {"tool": {"name": "tio-data"}, "files": sorted(files), "shards": []}
    (folder / MANIFEST).write_text(dumps({**manifest, "fingerprint": fingerprint}))
    return fingerprint


def test_a_big_file_is_one_multipart_upload_and_a_killed_one_is_aborted(
    s3: S3Server, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    bucket = s3.bucket("big")
    monkeypatch.setattr(object_store, "MULTIPART_CHUNK_BYTES", 5 << 20)
    big = bytes(range(256)) * (11 << 12)  # 11 MiB: 3 parts of at most 5 MiB
    fingerprint = fake_build(tmp_path / "build", {"big.tar": big, "small.json": b"{}"})
    left = s3.client.create_multipart_upload(Bucket=bucket, Key="p/big.tar")["UploadId"]
    s3.client.upload_part(Bucket=bucket, Key="p/big.tar", UploadId=left, PartNumber=1, Body=b"x")
    store = Store(parse_destination("s3://big/p"), {})
    real_put = Store.put_file

    def killed_at_the_manifest(self: Store, f: object) -> None:
        if getattr(f, "name", None) == MANIFEST:
            raise KeyboardInterrupt("killed")
        real_put(self, f)  # type: ignore[arg-type]

    monkeypatch.setattr(Store, "put_file", killed_at_the_manifest)
    mark = len(s3.requests)
    with pytest.raises(KeyboardInterrupt), RemoteLock(store) as lock:
        publish(store, tmp_path / "build", fingerprint, lock, overwrite=False)
    assert any(m == "POST" and q == "uploads" for m, _, q in s3.requests[mark:])
    assert s3.objects(bucket, "p")["big.tar"] == big
    assert s3.client.list_multipart_uploads(Bucket=bucket).get("Uploads", []) == []
    assert s3.names(bucket, "p") == {"big.tar", "small.json", PUBLISHING}  # lock released

    monkeypatch.setattr(Store, "put_file", real_put)
    s3.client.put_object(Bucket=bucket, Key="p/small.json", Body=b"[]")  # same size, other bytes
    with RemoteLock(store) as lock:
        done = publish(store, tmp_path / "build", fingerprint, lock, overwrite=False)
    assert done.reused == ("big.tar",) and done.uploaded == ("small.json", MANIFEST)
    assert s3.objects(bucket, "p") == {"big.tar": big, "small.json": b"{}", MANIFEST: ANY}


# ---------------------------------------------------------------- URLs, local paths, errors


def test_destinations_and_their_staging_folders(monkeypatch: pytest.MonkeyPatch) -> None:
    a = parse_destination("s3://bkt//corpora/ivg/")
    assert a == parse_destination("S3A://bkt/corpora/ivg") and a.url == "s3://bkt/corpora/ivg"
    assert a.key_prefix == "corpora/ivg/" and parse_destination("s3://bkt").key_prefix == ""
    monkeypatch.setenv(object_store.STAGING_ENV, "/scratch")
    assert default_staging(a) == Path("/scratch") / default_staging(a).name
    assert default_staging(a) != default_staging(parse_destination("s3://bkt/corpora"))
    assert local_out("file:///data/out") == Path("/data/out") == local_out("/data/out")
    assert local_out("file://localhost/data/my%20out") == Path("/data/my out")
    assert local_out("relative/out") == Path("relative/out") and local_out("s3://b/p") is None
    for bad, why in [
        ("gs://bkt/p", "unsupported URL scheme 'gs'"),
        ("s3://Bad_Bucket/p", "is not an S3 bucket name"),
        ("s3://bkt/a/../b", "'.' and '..' are not allowed"),
    ]:
        with pytest.raises(BuildError, match=why):
            parse_destination(bad)
    with pytest.raises(BuildError, match="not host 'server'"):
        local_out("file://server/share")


_LOCAL_BUILD = """
import json, sys
from tio_data.cli import app

try:
    app(sys.argv[1:])
except SystemExit as exc:
    assert not exc.code, exc.code
print(json.dumps({m: m in sys.modules for m in ("s3fs", "fsspec", "botocore")}))
"""


def test_a_file_url_is_the_local_folder_and_imports_no_s3fs(
    recipe: Path, demo_sources: Path, reference: dict, tmp_path: Path
) -> None:
    out = tmp_path / "out dir"
    args = cli_args(recipe, demo_sources, "file://" + str(out).replace(" ", "%20"))
    proc = subprocess.run(
        [sys.executable, "-c", _LOCAL_BUILD, *args], capture_output=True, text=True, check=True
    )
    imported = json.loads(proc.stdout.strip().splitlines()[-1])
    assert imported == {"s3fs": False, "fsspec": False, "botocore": False}
    assert tree_bytes(out) == reference and not (out / ".work").exists()


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_store_errors_are_one_line_naming_the_url(
    s3: S3Server, recipe: Path, demo_sources: Path, tmp_path: Path
) -> None:
    def error(url: str, *extra: str, env: dict[str, str | None] | None = None) -> str:
        return one_error_line(
            runner.invoke(app, cli_args(recipe, demo_sources, url, *extra), env=env)
        )

    assert "s3://no-such-bucket/x: bucket 'no-such-bucket' does not exist" in error(
        "s3://no-such-bucket/x"
    )
    no_keys = {"AWS_ACCESS_KEY_ID": None, "AWS_SECRET_ACCESS_KEY": None}
    assert "no credentials for s3://corpus/nokeys" in error("s3://corpus/nokeys", env=no_keys)
    # the endpoint from --storage-options (every other test takes it from AWS_ENDPOINT_URL_S3)
    endpoint = f"http://127.0.0.1:{closed_port()}"
    once = {"retries": {"max_attempts": 1}}  # botocore's retries off: a quicker failure
    options = json.dumps({"endpoint_url": endpoint, "config_kwargs": once})
    line = error("s3://corpus/refused", "--storage-options", options)
    assert "cannot use s3://corpus/refused" in line and "Could not connect" in line
    line = error("s3://corpus/x", "--storage-options", '{"endpoint": "http://x"}')
    assert "--storage-options for s3://corpus/x" in line and "'endpoint'" in line
    assert "--storage-options is not JSON" in error("s3://corpus/x", "--storage-options", "{")
    assert "unsupported URL scheme 'gs'" in error("gs://corpus/x")
    assert "are for an object store --out" in error(str(tmp_path / "out"), "--keep-staging")
    assert not (tmp_path / "out").exists()
