"""OpenImages images from an OpenImages-like bucket on a real moto S3 server
(tests/s3_server.py), read anonymously; the ids a recipe needs, from a demo sources tree."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from s3_server import moto_backend, serve_s3

from tio_data.config.recipe import SourceSpec
from tio_data.demo import write_demo_sources
from tio_data.sources.transfer.openimages_ids import requests_from_tree
from tio_data.sources.transfer.s3 import (
    BucketSpec,
    ImageRequest,
    fetch_images,
    looks_complete_jpeg,
    requests_for,
)

BUCKET = "open-images-dataset"
SOURCES = {
    "invig": SourceSpec(adapter="invig", path="invig", images="openimages"),
    "openimages": SourceSpec(adapter="openimages", path="openimages"),
}


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("demo")
    write_demo_sources(root, 1, sources=["invig", "openimages"])
    return root


@pytest.fixture
def bucket(tmp_path: Path, demo: Path) -> Iterator[str]:
    """A moto server whose bucket holds every demo OpenImages image under its key."""
    with serve_s3(moto_backend(), tmp_path / "aws") as url:
        signed = _signed_client(url)
        signed.create_bucket(Bucket=BUCKET)
        for path in sorted((demo / "openimages").glob("*/*.jpg")):
            key = f"{path.parent.name}/{path.name}"
            # public like the real bucket: an anonymous GET is answered
            signed.put_object(Bucket=BUCKET, Key=key, Body=path.read_bytes(), ACL="public-read")
        yield url


def _signed_client(url: str):  # the test's own writes (the fetcher's client is unsigned)
    import botocore.session

    return botocore.session.get_session().create_client(
        "s3", region_name="us-east-1", endpoint_url=url
    )


def demo_images(demo: Path) -> dict[str, str]:
    return {p.stem: p.parent.name for p in (demo / "openimages").glob("*/*.jpg")}


def test_the_ids_of_a_tree_are_the_images_its_records_name(demo: Path):
    found = requests_from_tree(demo, SOURCES)
    assert list(found) == [demo / "openimages"]
    requests = found[demo / "openimages"]
    assert {r.image_id: r.splits[0] for r in requests} == demo_images(demo)
    assert all(len(r.splits) == 1 for r in requests)  # hub v1 and the CSVs name the split


def test_the_raw_invig_release_tries_every_split(demo: Path, tmp_path: Path):
    shutil.copytree(demo / "variants" / "invig-raw", tmp_path / "invig")
    found = requests_from_tree(tmp_path, {"invig": SOURCES["invig"]})
    requests = found[tmp_path / "openimages"]
    assert requests and all(sorted(r.splits) == ["test", "train", "validation"] for r in requests)
    valid = [r for r in requests if r.splits[0] == "validation"]
    assert valid  # valid.jsonl: its own split first


def test_the_image_ids_option_limits_the_detection_images(demo: Path, tmp_path: Path):
    shutil.copytree(
        demo / "openimages", tmp_path / "openimages", ignore=shutil.ignore_patterns("*.jpg")
    )
    some = sorted(demo_images(demo))[:3]
    (tmp_path / "ids.txt").write_text("\n".join(f"openimages.{i}" for i in some) + "\ncoco.5\n")
    spec = SourceSpec(adapter="openimages", path="openimages", options={"image_ids": "ids.txt"})
    found = requests_from_tree(tmp_path, {"openimages": spec})[tmp_path / "openimages"]
    assert {r.image_id for r in found} <= set(some)


def test_requests_for_ids_of_a_split():
    got = requests_for(
        ["openimages.00000000000000AB", "00000000000000ab", "0000000000000001"], "validation"
    )
    assert got == [
        ImageRequest("0000000000000001", ("validation",)),
        ImageRequest("00000000000000ab", ("validation",)),
    ]
    assert requests_for(["0000000000000001"], "test", fallback=True)[0].splits == (
        "test",
        "train",
        "validation",
    )


@pytest.mark.slow
def test_images_are_fetched_anonymously_and_skipped_when_present(
    demo: Path, bucket: str, tmp_path: Path
):
    requests = requests_from_tree(demo, SOURCES)[demo / "openimages"]
    root = tmp_path / "openimages"
    spec = BucketSpec(endpoint=bucket)
    seen: list[tuple[int, int, int]] = []
    report = fetch_images(requests, root, spec, workers=4, progress=lambda *a: seen.append(a))
    assert not report.missing and not report.failed
    assert len(report.fetched) == len(requests)
    for f in report.fetched:
        assert f.dest.read_bytes() == (demo / "openimages" / f.split / f.dest.name).read_bytes()
    assert report.transferred == sum(f.size for f in report.fetched)
    assert seen[-1][:2] == (len(requests), len(requests))
    assert not list(root.rglob("*.partial"))

    cut = report.fetched[0].dest  # a cut image is fetched again, the others are kept
    cut.write_bytes(cut.read_bytes()[:100])
    assert not looks_complete_jpeg(cut)
    again = fetch_images(requests, root, spec, workers=4)
    assert again.transferred == report.fetched[0].size
    assert looks_complete_jpeg(cut)


@pytest.mark.slow
def test_a_missing_key_falls_back_to_the_other_splits(demo: Path, bucket: str, tmp_path: Path):
    image_id, split = sorted(demo_images(demo).items())[0]
    order = ("test", split) if split != "test" else ("train", split)
    requests = [ImageRequest(image_id, order), ImageRequest("f" * 16, ("train",))]
    report = fetch_images(requests, tmp_path, BucketSpec(endpoint=bucket), workers=2)
    assert [(f.image_id, f.split) for f in report.fetched] == [(image_id, split)]
    assert report.missing == [ImageRequest("f" * 16, ("train",))]


def test_unreadable_files_name_no_image_and_raise_nothing(demo: Path, tmp_path: Path):
    """A box CSV without ImageID, a cut gzip: the build reports them; the ids of the
    readable files are still found."""
    shutil.copytree(
        demo / "openimages", tmp_path / "openimages", ignore=shutil.ignore_patterns("*.jpg")
    )
    (tmp_path / "openimages" / "test-annotations-bbox.csv").write_text("Nope,Columns\n1,2\n")
    (tmp_path / "invig").mkdir()
    raw = (demo / "variants" / "invig-raw" / "train.jsonl").read_bytes()
    import gzip

    (tmp_path / "invig" / "train.jsonl.gz").write_bytes(gzip.compress(raw)[:-40])
    found = requests_from_tree(tmp_path, SOURCES)[tmp_path / "openimages"]
    splits = {r.splits[0] for r in found}
    assert "train" in splits and "validation" in splits
