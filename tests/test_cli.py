"""The command line as a user meets it: help with examples, one-line errors, exit codes."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tio_data.cli import app
from tio_data.tools.json_schemas import stale_schemas

pytestmark = pytest.mark.slow  # builds, runs or servers: not in scripts/test.sh --quick

REPO = Path(__file__).resolve().parents[1]
IVG = REPO / "recipes" / "ivg.yaml"
runner = CliRunner()


def tio(*args: str) -> subprocess.CompletedProcess[str]:
    """Run the real console entry point in a subprocess (what a user runs)."""
    return subprocess.run(
        [sys.executable, "-m", "tio_data.cli", *args], capture_output=True, text=True, cwd=REPO
    )


HELP_COMMANDS = [
    [],
    ["build"],
    ["validate"],
    ["plan"],
    ["make-demo-sources"],
    ["summary"],
    ["demo"],
    ["schema"],
    ["schema", "export"],
    ["export"],
    ["fiftyone"],
    ["inspect"],
    ["sources"],
    ["sources", "list"],
    ["sources", "check"],
    ["sources", "fetch"],
]


@pytest.mark.parametrize("command", HELP_COMMANDS)
def test_every_command_has_help_with_an_example(command: list[str]) -> None:
    result = runner.invoke(app, [*command, "--help"], terminal_width=200)
    assert result.exit_code == 0
    assert "Example: tio-data" in result.output


def test_the_help_test_covers_every_command() -> None:
    """Every command the app registers is in the list above (a new command needs its
    --help example too)."""
    import typer.main

    group = typer.main.get_command(app)
    registered = {(name,) for name in group.commands}  # type: ignore[attr-defined]
    listed = {tuple(c) for c in HELP_COMMANDS if len(c) == 1}
    assert registered <= listed, sorted(registered - listed)


def test_committed_schemas_are_current() -> None:
    assert stale_schemas(REPO / "schemas") == [], "run: tio-data schema export"


def test_schema_check_fails_when_stale(tmp_path: Path) -> None:
    result = runner.invoke(app, ["schema", "export", "--out", str(tmp_path), "--check"])
    assert result.exit_code == 1


def _one_error_line(proc: subprocess.CompletedProcess[str]) -> str:
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert lines and lines[0].startswith("error:"), proc.stderr
    return " ".join(lines)


def test_missing_sources_folder(tmp_path: Path) -> None:
    proc = tio(
        "build",
        "--recipe",
        str(IVG),
        "--sources",
        str(tmp_path / "nope"),
        "--out",
        str(tmp_path / "out"),
    )
    assert "sources folder not found" in _one_error_line(proc)


def test_missing_source_subfolder(tmp_path: Path) -> None:
    (tmp_path / "src").mkdir()
    proc = tio(
        "build",
        "--recipe",
        str(IVG),
        "--sources",
        str(tmp_path / "src"),
        "--out",
        str(tmp_path / "out"),
    )
    msg = _one_error_line(proc)
    assert "folder not found" in msg and "guesswhat" in msg


def test_missing_image_folder(tmp_path: Path) -> None:
    from tio_data.demo import write_demo_sources

    src = write_demo_sources(tmp_path / "src").root
    shutil.rmtree(src / "coco")
    proc = tio("build", "--recipe", str(IVG), "--sources", str(src), "--out", str(tmp_path / "o"))
    msg = _one_error_line(proc)
    assert "image folder not found" in msg and "coco" in msg


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (lambda t: t.replace("seed: 0", "seed: 0\nsede: 1"), "sede: unknown key"),
        (lambda t: t.replace("p: 0.1", "p: -1"), "greater than or equal to 0"),
        (lambda t: t.replace("task: invig_question", "task: invig_questions"), "unknown task"),
        (lambda t: t.replace("adapter: invig", "adapter: invg"), "unknown adapter 'invg'"),
        (lambda t: t.replace("status: [success]", "statuses: [success]"), "unknown option"),
        (lambda t: t + "\n  - [", "not valid YAML"),
    ],
)
def test_invalid_recipe_is_one_clear_error(tmp_path: Path, edit, expected: str) -> None:  # type: ignore[no-untyped-def]
    recipe = tmp_path / "bad.yaml"
    recipe.write_text(edit(IVG.read_text()))
    (tmp_path / "src" / "guesswhat").mkdir(parents=True)
    (tmp_path / "src" / "invig").mkdir(parents=True)
    proc = tio(
        "build",
        "--recipe",
        str(recipe),
        "--sources",
        str(tmp_path / "src"),
        "--out",
        str(tmp_path / "out"),
    )
    msg = _one_error_line(proc)
    assert expected in msg
    if "unknown" in expected and "key" not in expected:
        assert "known" in msg


def test_missing_recipe(tmp_path: Path) -> None:
    proc = tio(
        "build",
        "--recipe",
        str(tmp_path / "none.yaml"),
        "--sources",
        str(tmp_path),
        "--out",
        str(tmp_path / "out"),
    )
    assert "recipe not found" in _one_error_line(proc)


def test_demo_command_end_to_end(tmp_path: Path) -> None:
    proc = tio("demo", "--directory", str(tmp_path / "demo"))
    assert proc.returncode == 0, proc.stderr
    assert "valid:" in proc.stdout
    assert "guesswhat_grounding" in proc.stdout and "invig_question" in proc.stdout
    assert "records per source" in proc.stdout
    proc = tio("validate", str(tmp_path / "demo" / "out"))
    assert proc.returncode == 0 and "valid:" in proc.stdout
    proc = tio("summary", str(tmp_path / "demo" / "out"))
    assert proc.returncode == 0 and "mixing" in proc.stdout and "records per source" in proc.stdout


def test_validate_fails_with_a_report(tmp_path: Path) -> None:
    proc = tio("validate", str(tmp_path))
    assert proc.returncode == 1
    assert "no manifest.json" in proc.stderr
