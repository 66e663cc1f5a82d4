"""What a `pip install` gives: the recipes inside the package, usable by name from any
directory, and a build without setuptools warnings."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tio_data.cli import app
from tio_data.config.recipe import (
    BUNDLED_RECIPES,
    RecipeError,
    bundled_recipe_names,
    load_recipe,
    resolve_recipe_path,
)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("wheel")
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-v",
            "-w",
            str(out),
            str(REPO),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    (whl,) = out.glob("tio_data-*.whl")
    return whl, run.stdout + run.stderr


@pytest.mark.slow
def test_the_wheel_ships_every_recipe(wheel: tuple[Path, str]) -> None:
    whl, _ = wheel
    names = set(zipfile.ZipFile(whl).namelist())
    for name in bundled_recipe_names():
        assert f"tio_data/recipes/{name}.yaml" in names
    assert "tio_data/sources/catalog.yaml" in names  # tio-data sources reads it


def test_building_the_wheel_gives_no_setuptools_warning(wheel: tuple[Path, str]) -> None:
    _, log = wheel
    assert "SetuptoolsDeprecationWarning" not in log
    assert "License classifiers are deprecated" not in log
    assert "project.license` as a TOML table is deprecated" not in log


def test_the_repository_recipes_folder_is_the_bundled_one() -> None:
    assert (REPO / "recipes").resolve() == BUNDLED_RECIPES


def test_bundled_recipes_resolve_by_name_from_any_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    assert {"full", "ivg", "only_invig", "ablations/tio/wo_vg"} <= set(bundled_recipe_names())
    for name in ("full", "full.yaml", "recipes/full.yaml", "ablations/tio/wo_vg"):
        path = resolve_recipe_path(name)
        assert path.is_relative_to(BUNDLED_RECIPES)
        assert load_recipe(path).name
    local = tmp_path / "full.yaml"  # a file of that name here wins
    local.write_text("not used", encoding="utf-8")
    assert resolve_recipe_path("full.yaml") == Path("full.yaml")
    with pytest.raises(RecipeError, match="bundled: ablations/tio/base, "):
        resolve_recipe_path("nonesuch")
    with pytest.raises(RecipeError):
        resolve_recipe_path("../../etc/passwd")


def test_plan_by_recipe_name_outside_the_repository(
    demo_sources: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(
        app, ["plan", "--recipe", "ivg", "--sources", str(demo_sources), "--json", "--no-progress"]
    )
    assert result.exit_code == 0, result.output
    assert '"name": "ivg"' in result.output
    bad = CliRunner().invoke(app, ["plan", "--recipe", "nonesuch", "--sources", str(demo_sources)])
    assert bad.exit_code == 2 and "bundled:" in bad.output
