"""The catalog: the bundled file validates, every published checksum in it is one
``../shared/spec/acquisition.md`` lists (none invented), a user file overrides and extends
it by id, and ``sources list`` reads it through a recipe."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tio_data.cli import app
from tio_data.config.recipe import load_recipe, resolve_recipe_path
from tio_data.sources.catalog import CatalogError, load_catalog
from tio_data.sources.listing import list_sources

ACQUISITION = Path(__file__).resolve().parents[2] / "shared" / "spec" / "acquisition.md"


def test_the_bundled_catalog_serves_every_source_of_full() -> None:
    catalog = load_catalog()
    recipe = load_recipe(resolve_recipe_path("full"))
    for name, spec in recipe.sources.items():
        assert catalog.source_for(spec) == name, name
    for entry in catalog.entries:
        assert entry.seen_at, entry.id


@pytest.mark.skipif(not ACQUISITION.exists(), reason="needs ../shared/spec/acquisition.md")
def test_every_checksum_and_size_is_a_published_one() -> None:
    text = ACQUISITION.read_text()
    published = set(re.findall(r"\b[0-9a-f]{64}\b", text)) | set(
        re.findall(r"\b[0-9a-f]{32}\b", text)
    )
    sizes = {int(s.replace(",", "")) for s in re.findall(r"\b\d{1,3}(?:,\d{3})+\b", text)}
    for entry in load_catalog().entries:
        for digest in (entry.sha256, entry.md5):
            assert digest is None or digest in published, (entry.id, digest)
        assert entry.bytes is None or entry.bytes in sizes, (entry.id, entry.bytes)


def test_a_user_catalog_overrides_and_extends_by_id(tmp_path: Path) -> None:
    user = tmp_path / "mirror.yaml"
    user.write_text(
        "entries:\n"
        "  - id: visdial/visdial_1.0_val.zip\n"
        "    origin: {type: http, urls: ['http://mirror.local/visdial_1.0_val.zip']}\n"
        "  - id: refcoco/hub\n"
        "    origin: {type: hub, repo: jxu124/refcoco, revision: abc123, files: 'data/*.parquet'}\n"
        "  - id: visdial/extra.json\n"
        "    source: visdial\n"
        "    path: visdial/extra.json\n"
        "    origin: {type: http, urls: ['http://mirror.local/extra.json']}\n"
        "    seen_at: [our cache]\n"
        "sources:\n"
        "  cc_sbu_align: {notes: on the lab share}\n"
    )
    bundled, merged = load_catalog(), load_catalog(user)
    val = merged.entry("visdial/visdial_1.0_val.zip")
    assert val.origin.urls == ["http://mirror.local/visdial_1.0_val.zip"]  # type: ignore[union-attr]
    before = bundled.entry("visdial/visdial_1.0_val.zip")
    assert (val.bytes, val.sha256, val.archive) == (before.bytes, before.sha256, before.archive)
    assert merged.entry("refcoco/hub").origin.revision == "abc123"  # type: ignore[union-attr]
    assert merged.entry("visdial/extra.json").path == "visdial/extra.json"
    assert len(merged.entries) == len(bundled.entries) + 1
    assert merged.sources["cc_sbu_align"].notes == "on the lab share"
    assert merged.sources["cc_sbu_align"].licence == bundled.sources["cc_sbu_align"].licence


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("entries:\n  - id: new\n    source: visdial\n", "invalid catalog"),
        ("entries:\n  - id: coco/train2014.zip\n    sha256: nothex\n", "sha256"),
        ("entries:\n  - {path: x}\n", "without an id"),
        ("surprise: 1\n", "unknown catalog keys"),
        ("entries:\n  - id: coco/train2014.zip\n    path: ../escape.zip\n", "relative"),
        ("[1, 2]\n", "must be a mapping"),
    ],
)
def test_a_bad_user_catalog_is_one_error(tmp_path: Path, text: str, words: str) -> None:
    user = tmp_path / "bad.yaml"
    user.write_text(text)
    with pytest.raises(CatalogError, match=re.escape(words)):
        load_catalog(user)


def test_the_cli_says_a_bad_catalog_in_one_line(tmp_path: Path, demo_sources: Path) -> None:
    user = tmp_path / "bad.yaml"
    user.write_text("surprise: 1\n")
    result = CliRunner().invoke(
        app,
        [
            "sources",
            "check",
            "--recipe",
            "ivg",
            "--sources",
            str(demo_sources),
            "--catalog",
            str(user),
        ],
    )
    assert result.exit_code == 2
    assert "unknown catalog keys" in result.output


def test_the_listing_of_full() -> None:
    listing = list_sources(load_catalog(), load_recipe(resolve_recipe_path("full")))
    by_name = {s.source: s for s in listing.sources}
    assert by_name["refcoco"].layout == "hub"  # the refer server is down
    assert by_name["refcoco"].files[0].path == "refcoco/refcoco/data/"
    assert [i.id for i in listing.images] == [
        "coco/train2014.zip",
        "coco/train2017.zip",
        "coco/val2014.zip",
        "openimages/images",
    ]
    coco = 13_510_573_713 + 6_645_013_297 + 19_336_861_798
    assert listing.download_bytes >= coco
    assert listing.peak_disk_bytes == listing.disk_bytes + 19_336_861_798
    assert [s.split(":")[0] for s in listing.manual_steps] == ["cc_sbu_align/cc_sbu_align.zip"]
    assert by_name["cc_sbu_align"].manual
    assert "openimages/images" in listing.unknown_sizes


def test_the_listing_cli(tmp_path: Path) -> None:
    runner = CliRunner()
    result = runner.invoke(app, ["sources", "list", "--recipe", "ivg", "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.output)
    assert [s["source"] for s in data["sources"]] == ["guesswhat", "invig"]
    text = runner.invoke(app, ["sources", "list", "--recipe", "ivg"])
    assert text.exit_code == 0 and "guesswhat.train.jsonl.gz" in text.output
    everything = runner.invoke(app, ["sources", "list", "--json"])
    assert len(json.loads(everything.output)["sources"]) == len(load_catalog().sources)
    assert (
        "Example: tio-data sources list" in runner.invoke(app, ["sources", "list", "--help"]).output
    )
