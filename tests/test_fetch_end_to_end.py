"""From an empty folder to a validated build, with nothing but local servers: the demo
sources packed as the official downloads (tests/fetch_trees.py) are served by an HTTP
server, a stand-in hub (InViG, LLaVA) and a moto S3 bucket (the OpenImages images);
``sources fetch`` with a ``--catalog`` pointing at them, the manual step done by hand,
``sources check`` exit 0, ``build --recipe full``, ``validate``; a second fetch
transfers 0 bytes from any of the three servers."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from cli_runs import cli_build, run_cli
from fetch_trees import LLAVA_REVISION, catalog_file, pack_demo
from http_server import serve_files
from hub_server import serve_hub
from s3_server import moto_backend, serve_s3

from tio_data.demo import write_demo_sources

BUCKET = "open-images-dataset"


class CountingS3:
    """The moto app, counting the object GETs (a GET of /bucket/key)."""

    def __init__(self, app: Callable[..., Any]) -> None:
        self.app, self.gets = app, 0

    def __call__(self, environ: dict[str, Any], start_response: Any) -> Any:
        path = environ.get("PATH_INFO", "")
        if environ["REQUEST_METHOD"] == "GET" and path.count("/") >= 2:
            self.gets += 1
        return self.app(environ, start_response)


def tree(root: Path, below: str) -> dict[str, str]:
    base = root / below
    return {
        p.relative_to(base).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(base.rglob("*"))
        if p.is_file() and ".cache" not in p.parts and not p.name.startswith(".")
    }


@pytest.mark.slow
def test_from_an_empty_folder_to_a_validated_build(tmp_path: Path):
    demo = tmp_path / "demo"
    write_demo_sources(demo, 1)
    packed = pack_demo(demo)
    s3 = CountingS3(moto_backend())
    with serve_files() as http, serve_hub() as hub, serve_s3(s3, tmp_path / "aws") as s3_url:
        import botocore.session

        signed = botocore.session.get_session().create_client(
            "s3", region_name="us-east-1", endpoint_url=s3_url
        )
        signed.create_bucket(Bucket=BUCKET)
        for key, data in packed.images.items():
            signed.put_object(Bucket=BUCKET, Key=key, Body=data, ACL="public-read")
        s3.gets = 0
        urls = {e: [http.add(f"/{e}", data)] for e, data in packed.files.items()}
        invig = hub.add_repo("jxu124/invig", packed.invig)
        hub.add_repo("liuhaotian/LLaVA-Instruct-150K", packed.llava, commit=LLAVA_REVISION)
        catalog = catalog_file(tmp_path / "catalog.yaml", urls, packed, invig_revision=invig)

        to = tmp_path / "sources"
        env = {**os.environ, "HF_HOME": str(tmp_path / "hf-home")}
        args = (
            "sources", "fetch", "--recipe", "full", "--to", str(to), "--catalog", str(catalog),
            "--hub-endpoint", hub.url, "--s3-endpoint", s3_url, "--workers", "4",
        )  # fmt: skip
        first = run_cli(*args, env=env)
        assert first.returncode == 0, first.stderr
        assert "by hand: cc_sbu_align.zip" in first.stdout  # the manual source's instruction
        assert sum(http.served.values()) == sum(len(d) for d in packed.files.values())
        assert s3.gets == len(packed.images)

        shutil.copytree(demo / "cc_sbu_align", to / "cc_sbu_align")  # the manual step
        check = run_cli(
            "sources", "check", "--recipe", "full", "--sources", str(to), "--catalog", str(catalog)
        )
        assert check.returncode == 0, check.stdout[-3000:]

        for below in (
            "coco/train2014",
            "coco/val2014",
            "coco/train2017",
            "guesswhat",
            "invig/data",
            "refcoco",
            "visdial",
            "llava",
            "openimages",
        ):
            assert tree(to, below) == tree(demo, below), below
        lock = json.loads((to / "sources.lock.json").read_text())
        origins = {f["path"]: f["origin"] for f in lock["files"]}
        assert origins["invig/data/train-00000-of-00001.parquet"].startswith(
            f"hf://datasets/jxu124/invig@{invig}/"
        )
        assert any(o.startswith(f"s3://{BUCKET}/") for o in origins.values())

        build = cli_build(Path("full"), to, tmp_path / "out", workers=2)
        assert build.proc.returncode == 0, build.proc.stderr[-3000:]
        valid = run_cli("validate", str(tmp_path / "out"))
        assert valid.returncode == 0, valid.stderr[-3000:]

        http.reset_counts()
        hub.served.clear()
        s3.gets = 0
        second = run_cli(*args, env=env)
        assert second.returncode == 0, second.stderr
        assert "0 bytes transferred" in second.stdout
        assert sum(http.served.values()) == 0 and not http.requests
        assert sum(hub.served.values()) == 0
        assert s3.gets == 0
