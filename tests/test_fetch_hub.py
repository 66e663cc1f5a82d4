"""tio_data.sources.transfer.hub through huggingface_hub against a stand-in hub server
(tests/hub_server.py): a demo hub copy lands where the adapter reads it, at the pinned
commit, verified; a second fetch transfers nothing."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path

import pytest
from hub_server import HubServer, serve_hub

from tio_data.sources.transfer.hub import (
    HubError,
    HubFile,
    HubRepo,
    fetch_file,
    list_files,
    resolve_revision,
)

FILES = {
    "data/train-00000-of-00001.parquet": b"PAR1" + bytes(range(256)) * 40 + b"PAR1",
    "data/validation-00000-of-00001.parquet": b"PAR1 validation PAR1",
    "README.md": b"# card\n",
}


@pytest.fixture
def hub() -> Iterator[HubServer]:
    with serve_hub() as h:
        yield h


def test_a_pinned_repo_is_listed_fetched_and_verified(hub: HubServer, tmp_path: Path):
    commit = hub.add_repo("jxu124/invig", FILES)
    repo = HubRepo("jxu124/invig", commit, tmp_path / "invig")
    files = list_files(repo, endpoint=hub.url)
    assert [f.path for f in files] == sorted(p for p in FILES if p.startswith("data/"))
    seen: list[tuple[str, int, int | None]] = []
    got = [fetch_file(repo, f, endpoint=hub.url, progress=lambda *a: seen.append(a)) for f in files]
    for fetched in got:
        content = FILES[fetched.path]
        assert fetched.dest == tmp_path / "invig" / fetched.path
        assert fetched.dest.read_bytes() == content
        assert fetched.sha256 == hashlib.sha256(content).hexdigest()
        assert fetched.transferred == len(content)
        assert fetched.origin == f"hf://datasets/jxu124/invig@{commit}/{fetched.path}"
    assert seen and seen[-1][1] == seen[-1][2]
    assert sum(hub.served.values()) == sum(len(FILES[f.path]) for f in files)
    hub.served.clear()
    again = [fetch_file(repo, f, endpoint=hub.url) for f in files]
    assert [g.transferred for g in again] == [0, 0]
    assert sum(hub.served.values()) == 0
    assert not (tmp_path / "invig" / "README.md").exists()


def test_a_sha256_other_than_the_listing_is_refused(hub: HubServer, tmp_path: Path):
    commit = hub.add_repo("jxu124/guesswhat", FILES)
    repo = HubRepo("jxu124/guesswhat", commit, tmp_path / "gw")
    path = "data/validation-00000-of-00001.parquet"
    wrong = HubFile(path, len(FILES[path]), "0" * 64)
    with pytest.raises(HubError, match=r"sha256 mismatch: expected 0{64}, got .*removed"):
        fetch_file(repo, wrong, endpoint=hub.url)
    assert not (tmp_path / "gw" / path).exists()  # never left in place
    right = HubFile(path, len(FILES[path]), hashlib.sha256(FILES[path]).hexdigest())
    assert fetch_file(repo, right, endpoint=hub.url).transferred == len(FILES[path])


def test_a_branch_is_not_a_pinned_revision(hub: HubServer, tmp_path: Path):
    hub.add_repo("jxu124/refcoco", FILES)
    with pytest.raises(HubError, match="not a commit hash"):
        list_files(HubRepo("jxu124/refcoco", "main", tmp_path), endpoint=hub.url)


def test_an_unknown_revision_is_one_error(hub: HubServer, tmp_path: Path):
    hub.add_repo("jxu124/refcoco", FILES)
    with pytest.raises(HubError, match="cannot list the files"):
        list_files(HubRepo("jxu124/refcoco", "f" * 40, tmp_path), endpoint=hub.url)


def test_the_default_branch_resolves_to_its_commit(hub: HubServer):
    commit = hub.add_repo("jxu124/refcocog", FILES)
    assert resolve_revision("jxu124/refcocog", None, endpoint=hub.url) == commit
    assert resolve_revision("jxu124/refcocog", "main", endpoint=hub.url) == commit
    assert resolve_revision("x/y", commit) == commit  # a commit: no request


def test_a_fetch_pins_the_default_branch_in_the_lock(hub: HubServer, tmp_path: Path):
    """A catalog entry without a revision takes the default branch's commit once; the lock
    keeps it, so a rerun after the branch moved neither refetches nor mixes commits."""
    import yaml

    from tio_data.config.recipe import load_recipe, resolve_recipe_path
    from tio_data.sources.catalog import load_catalog
    from tio_data.sources.transfer.fetch import run_plan
    from tio_data.sources.transfer.plan import make_plan

    repo = "liuhaotian/LLaVA-Instruct-150K"
    first = hub.add_repo(repo, {"detail_23k.json": b"[]"}, commit="1" * 40)
    entry = {
        "id": "llava/detail_23k.json",
        "origin": {"type": "hub", "repo": repo, "revision": None, "files": "detail_23k.json"},
        "approx_bytes": None,
        "sha256": None,
    }
    (tmp_path / "c.yaml").write_text(yaml.safe_dump({"entries": [entry]}))
    catalog = load_catalog(tmp_path / "c.yaml")
    recipe = load_recipe(resolve_recipe_path("full"))
    to = tmp_path / "sources"
    (to / "coco" / "train2017").mkdir(parents=True)  # LLaVA's images: there (nothing fetched)

    def fetch() -> int:
        plan = make_plan(recipe, to, catalog, only=["llava_detail_23k"], hub_endpoint=hub.url)
        assert [i.entry for i in plan.items if not i.done] in ([], ["llava/detail_23k.json"])
        report = run_plan(plan, hub_endpoint=hub.url)
        assert not report.failed
        return report.transferred

    assert fetch() == 2
    lock = (to / "sources.lock.json").read_text()
    assert f"hf://datasets/{repo}@{first}/detail_23k.json" in lock
    hub.add_repo(repo, {"detail_23k.json": b"[1, 2]"}, commit="2" * 40)  # main moved on
    hub.served.clear()
    assert fetch() == 0 and sum(hub.served.values()) == 0
    assert (to / "llava" / "detail_23k.json").read_bytes() == b"[]"
