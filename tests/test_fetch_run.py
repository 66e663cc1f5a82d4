"""``tio-data sources fetch`` against local servers: a SIGKILL and a rerun fetch no
completed byte twice (counted on the server), a checksum mismatch, a dead mirror, a full
disk; the plan and the disk check alone."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from cli_runs import CLI, REPO, run_cli
from fetch_trees import Packed, catalog_file, pack_demo
from http_server import Fault, FileServer, serve_files

from tio_data.config.recipe import load_recipe, resolve_recipe_path
from tio_data.demo import write_demo_sources
from tio_data.sources.catalog import load_catalog
from tio_data.sources.transfer import fetch as fetch_module
from tio_data.sources.transfer.archives import marker_path
from tio_data.sources.transfer.fetch import DiskSpaceError, check_disk
from tio_data.sources.transfer.plan import HttpItem, ImagesItem, make_plan

GUESSWHAT = (
    "guesswhat/guesswhat.train.jsonl.gz",
    "guesswhat/guesswhat.valid.jsonl.gz",
    "guesswhat/guesswhat.test.jsonl.gz",
    "coco/train2014.zip",
    "coco/val2014.zip",
)


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("demo")
    write_demo_sources(root, 1)
    return root


@pytest.fixture(scope="module")
def packed(demo: Path) -> Packed:
    return pack_demo(demo)


@pytest.fixture
def server(packed: Packed) -> Iterator[FileServer]:
    with serve_files() as s:
        for entry, data in packed.files.items():
            s.add(f"/{entry}", data)
        yield s


def urls_of(server: FileServer, packed: Packed) -> dict[str, list[str]]:
    return {entry: [f"{server.url}/{entry}"] for entry in packed.files}


def fetch_args(to: Path, catalog: Path, *extra: str) -> list[str]:
    return [
        "sources",
        "fetch",
        "--recipe",
        "full",
        "--to",
        str(to),
        "--catalog",
        str(catalog),
        *extra,
    ]


def on_disk(to: Path, entry: str, size: int) -> int:
    """Bytes of ``entry`` a killed fetch left on disk: whole, extracted, partial or none."""
    dest = to / entry
    if dest.is_file():
        return dest.stat().st_size
    if marker_path(dest.name, dest.parent).is_file():
        return size
    partial = dest.with_name(dest.name + ".partial")
    return partial.stat().st_size if partial.is_file() else 0


def wait_for(condition: Callable[[], bool], proc: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + 120  # a hang fails the test instead of blocking it
    while not condition():
        assert proc.poll() is None, "the fetch ended before it could be killed"
        assert time.monotonic() < deadline, "the fetch did not get there"
        time.sleep(0.05)


def tree(root: Path, below: str) -> dict[str, bytes]:
    base = root / below
    return {
        p.relative_to(base).as_posix(): p.read_bytes()
        for p in sorted(base.rglob("*"))
        if p.is_file()
    }


@pytest.mark.slow
def test_a_killed_fetch_resumes_without_fetching_a_completed_byte_twice(
    tmp_path: Path, demo: Path, packed: Packed, server: FileServer
):
    catalog = catalog_file(
        tmp_path / "catalog.yaml", urls_of(server, packed), packed, invig_revision="0" * 40
    )
    held = "coco/train2014.zip"
    size = len(packed.files[held])
    server.fail(f"/{held}", Fault("hold", after=size // 3))
    to = tmp_path / "sources"
    args = fetch_args(to, catalog, "--only", "guesswhat", "--workers", "4")
    log = open(tmp_path / "first.log", "wb")  # noqa: SIM115 - closed below
    proc = subprocess.Popen([*CLI, *args], cwd=REPO, stdout=log, stderr=log, start_new_session=True)
    partial = to / "coco" / "train2014.zip.partial"
    try:
        wait_for(
            lambda: (
                all((to / e).is_file() for e in GUESSWHAT[:3])
                and partial.is_file()
                and partial.stat().st_size >= size // 3
            ),
            proc,
        )
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        log.close()
    left = {e: on_disk(to, e, len(packed.files[e])) for e in GUESSWHAT}
    assert left[held] == size // 3 and all(left[e] == len(packed.files[e]) for e in GUESSWHAT[:3])
    server.reset_counts()

    second = run_cli(*args)
    assert second.returncode == 0, second.stderr
    for entry in GUESSWHAT:  # each file: exactly the bytes the kill had not landed
        assert server.served[f"/{entry}"] == len(packed.files[entry]) - left[entry], entry
    resumed = [r for r in server.requests if r.path == f"/{held}"]
    assert [r.range for r in resumed] == [f"bytes={size // 3}-"]
    assert tree(to, "coco/train2014") == tree(demo, "coco/train2014")
    assert tree(to, "guesswhat") == tree(demo, "guesswhat")
    assert not list(to.rglob("*.partial")) and not (to / held).exists()  # extracted, removed

    server.reset_counts()
    third = run_cli(*args)
    assert third.returncode == 0, third.stderr
    assert sum(server.served.values()) == 0 and not server.requests


@pytest.mark.slow
def test_a_checksum_mismatch_names_the_url_and_both_hashes(
    tmp_path: Path, packed: Packed, server: FileServer
):
    import hashlib

    entry = "guesswhat/guesswhat.valid.jsonl.gz"
    server.fail(f"/{entry}", *[Fault("wrong")] * 6)
    catalog = catalog_file(
        tmp_path / "c.yaml", urls_of(server, packed), packed, invig_revision="0" * 40
    )
    to = tmp_path / "sources"
    got = run_cli(*fetch_args(to, catalog, "--only", "guesswhat"))
    assert got.returncode == 2
    good = hashlib.sha256(packed.files[entry]).hexdigest()
    bad = hashlib.sha256(bytes(b ^ 0xFF for b in packed.files[entry])).hexdigest()
    line = got.stderr.strip()
    assert f"{server.url}/{entry}" in line and good in line and bad in line, line
    assert not (to / entry).exists() and not (to / (entry + ".partial")).exists()
    assert (to / "guesswhat" / "guesswhat.train.jsonl.gz").is_file()  # the others are done


@pytest.mark.slow
def test_a_dead_mirror_falls_back_to_the_next(tmp_path: Path, packed: Packed, server: FileServer):
    urls = urls_of(server, packed)
    entry = "guesswhat/guesswhat.train.jsonl.gz"
    urls[entry] = [f"{server.url}/moved/{entry}", *urls[entry]]
    catalog = catalog_file(tmp_path / "c.yaml", urls, packed, invig_revision="0" * 40)
    got = run_cli(*fetch_args(tmp_path / "s", catalog, "--only", "guesswhat"))
    assert got.returncode == 0, got.stderr
    paths = [r.path for r in server.requests]
    assert paths.index(f"/moved/{entry}") < paths.index(f"/{entry}")
    assert f"fetch {entry}: from {server.url}/moved/{entry}" in got.stdout  # lines, not a bar
    assert f"done {entry}: " in got.stdout
    lock = (tmp_path / "s" / "sources.lock.json").read_text()
    assert f'"origin": "{server.url}/{entry}"' in lock


@pytest.fixture
def tiny_disk(tmp_path: Path) -> Iterator[Path]:
    """A 400 KB tmpfs (root can mount one; skipped where it cannot)."""
    mount = tmp_path / "tiny"
    mount.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(mount)], capture_output=True
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], check=True)


@pytest.mark.slow
def test_a_full_disk_is_one_error_and_a_rerun_resumes(
    tmp_path: Path, packed: Packed, server: FileServer, tiny_disk: Path
):
    """No published sizes, so the disk check cannot see it coming: the write fails."""
    catalog = catalog_file(
        tmp_path / "c.yaml",
        urls_of(server, packed),
        packed,
        invig_revision="0" * 40,
        published=False,
    )
    to = tiny_disk / "sources"
    got = run_cli(*fetch_args(to, catalog, "--only", "guesswhat", "--workers", "1"))
    assert got.returncode == 2
    assert "No space left on device" in got.stderr
    assert not list(to.rglob("*.extracting"))  # a failed extraction leaves nothing half done
    left = {e: on_disk(to, e, len(packed.files[e])) for e in GUESSWHAT}
    subprocess.run(["mount", "-o", "remount,size=8m", str(tiny_disk)], check=True)
    server.reset_counts()
    again = run_cli(*fetch_args(to, catalog, "--only", "guesswhat", "--workers", "1"))
    assert again.returncode == 0, again.stderr
    for entry in GUESSWHAT:  # what the full disk had let land is not fetched again
        assert server.served[f"/{entry}"] == len(packed.files[entry]) - left[entry], entry


@pytest.mark.slow
def test_the_disk_check_refuses_before_any_request(
    tmp_path: Path, packed: Packed, server: FileServer, tiny_disk: Path
):
    catalog = catalog_file(
        tmp_path / "c.yaml", urls_of(server, packed), packed, invig_revision="0" * 40
    )
    got = run_cli(*fetch_args(tiny_disk / "s", catalog, "--only", "guesswhat"))
    assert got.returncode == 2
    assert "not enough free space" in got.stderr
    assert not server.requests


def test_the_plan_and_the_disk_check(
    tmp_path: Path, packed: Packed, monkeypatch: pytest.MonkeyPatch
):
    urls = {e: [f"http://127.0.0.1:9/{e}"] for e in packed.files}
    cat = load_catalog(catalog_file(tmp_path / "c.yaml", urls, packed, invig_revision="0" * 40))
    recipe = load_recipe(resolve_recipe_path("full"))
    plan = make_plan(recipe, tmp_path / "s", cat, only=["guesswhat", "openimages"])
    by_entry = {i.entry: i for i in plan.items}
    assert set(by_entry) >= set(GUESSWHAT) | {"openimages/images"}
    zip_item = by_entry["coco/train2014.zip"]
    assert isinstance(zip_item, HttpItem) and zip_item.extract_to == "coco"
    assert zip_item.bytes == len(packed.files["coco/train2014.zip"]) and not zip_item.done
    assert isinstance(by_entry["openimages/images"], ImagesItem)
    assert set(by_entry["openimages/images"].sources) == {"openimages"}
    assert plan.download_bytes == sum(i.bytes or 0 for i in plan.todo)

    class Usage:
        free = plan.disk_bytes  # the 2 % margin does not fit

    monkeypatch.setattr(fetch_module.shutil, "disk_usage", lambda _: Usage)
    with pytest.raises(DiskSpaceError, match="not enough free space"):
        check_disk(plan)
    Usage.free = plan.disk_bytes * 2
    need, free = check_disk(plan)
    assert need <= free


def test_only_names_sources_of_the_recipe(tmp_path: Path):
    from tio_data.sources.transfer.plan import PlanError

    recipe = load_recipe(resolve_recipe_path("full"))
    with pytest.raises(PlanError, match="--only nope: not a source of recipe"):
        make_plan(recipe, tmp_path, load_catalog(), only=["nope"])


@pytest.mark.slow
def test_a_dry_run_prints_the_plan_and_fetches_nothing(
    tmp_path: Path, packed: Packed, server: FileServer
):
    catalog = catalog_file(
        tmp_path / "c.yaml", urls_of(server, packed), packed, invig_revision="0" * 40
    )
    got = run_cli(*fetch_args(tmp_path / "s", catalog, "--only", "guesswhat", "--dry-run"))
    assert got.returncode == 0, got.stderr
    assert "dry run: 5 item(s) to fetch" in got.stdout and "coco/train2014.zip" in got.stdout
    assert not server.requests and not (tmp_path / "s").exists()


def test_the_images_are_checked_against_the_disk_once_counted(
    tmp_path: Path, demo: Path, packed: Packed, monkeypatch: pytest.MonkeyPatch
):
    """The images a recipe needs are known once the box CSVs are there: a count that does
    not fit is an error naming the image_ids option, before any image is asked for."""
    from tio_data.sources.transfer.fetch import run_plan

    to = tmp_path / "s"
    shutil.copytree(demo / "openimages", to / "openimages", ignore=shutil.ignore_patterns("*.jpg"))
    urls = {e: [f"http://127.0.0.1:9/{e}"] for e in packed.files}  # never asked: all there
    path = catalog_file(tmp_path / "c.yaml", urls, packed, invig_revision="0" * 40, published=False)
    recipe = load_recipe(resolve_recipe_path("full"))
    plan = make_plan(recipe, to, load_catalog(path), only=["openimages"])
    calls: list[Path] = []

    class Usage:
        def __init__(self, free: int) -> None:
            self.free = free

    def usage(where: Path) -> Usage:  # the plan fits; the images, counted, do not
        calls.append(where)
        return Usage(10**15 if len(calls) == 1 else 1000)

    monkeypatch.setattr(fetch_module.shutil, "disk_usage", usage)
    report = run_plan(plan)
    assert [o.item.entry for o in report.failed] == ["openimages/images"]
    assert "images to fetch" in report.failed[0].detail and "image_ids" in report.failed[0].detail
    assert not list((to / "openimages").glob("*/*.jpg"))


def test_an_archive_unzipped_where_it_lands_is_not_fetched_again(tmp_path: Path, packed: Packed):
    """``visdial/VisualDialog_val2018/`` beside ``visdial/images/``, ``train2014/`` at the
    sources root: read there by the adapters, so done."""
    urls = {e: [f"http://127.0.0.1:9/{e}"] for e in packed.files}
    cat = load_catalog(catalog_file(tmp_path / "c.yaml", urls, packed, invig_revision="0" * 40))
    to = tmp_path / "s"
    (to / "visdial" / "VisualDialog_val2018").mkdir(parents=True)
    (to / "train2014").mkdir()
    plan = make_plan(load_recipe(resolve_recipe_path("full")), to, cat, only=["visdial"])
    done = {i.entry: i.done for i in plan.items}
    assert done["visdial/VisualDialog_val2018.zip"] and done["coco/train2014.zip"]
    assert not done["visdial/VisualDialog_test2018.zip"] and not done["coco/val2014.zip"]
