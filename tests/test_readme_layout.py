"""README's "Layout of the code" lists every module and package of tio_data, and nothing
that is not there.

The tree's entries are ``name/`` (a folder) or ``name.py`` at two spaces per level; a
``.py`` name further on a line (a folder's description or its continuation lines, which
start at the description column) is a module of the folder above it."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "tio_data"
ENTRY = re.compile(r"^( *)([a-z_0-9]+/|[a-z_0-9]+\.py)(?=\s|$)")
MODULE = re.compile(r"(?<![\w./])([a-z_0-9]+\.py)\b")
DESCRIPTION_COLUMN = 20


def layout_block() -> list[str]:
    text = (REPO / "README.md").read_text()
    section = text.split("\n## Layout of the code\n", 1)[1].split("\n## ", 1)[0]
    block = section.split("```\n", 2)[1]
    lines = block.splitlines()
    assert lines[0] == "tio_data/", "the tree starts at tio_data/"
    return lines[1:]


def listed() -> set[str]:
    """Paths relative to tio_data/: folders end with "/"."""
    paths: set[str] = set()
    stack: list[str] = []  # the folders the current line is in
    for line in layout_block():
        entry = ENTRY.match(line)
        if entry and len(entry.group(1)) < DESCRIPTION_COLUMN:
            indent, name = len(entry.group(1)), entry.group(2)
            if indent == 0:  # the repository's other folders: the tree is over
                break
            assert indent % 2 == 0, f"odd indentation: {line!r}"
            del stack[indent // 2 - 1 :]
            path = "".join(stack) + name
            assert path not in paths, f"listed twice: {path}"
            paths.add(path)
            if name.endswith("/"):
                stack.append(name)
            rest = line[entry.end() :]
            folder = "".join(stack)
        else:
            rest = line
        for module in MODULE.findall(rest):
            path = folder + module
            assert path not in paths, f"listed twice: {path}"
            paths.add(path)
    return paths


def present() -> set[str]:
    paths = set()
    for path in PACKAGE.rglob("*"):
        rel = path.relative_to(PACKAGE)
        if "__pycache__" in rel.parts or any(p.startswith(".") for p in rel.parts):
            continue
        if path.is_dir() and ((path / "__init__.py").exists() or rel.parts == ("recipes",)):
            paths.add(rel.as_posix() + "/")
        elif path.suffix == ".py" and path.name != "__init__.py":
            paths.add(rel.as_posix())
    return paths


def test_the_layout_lists_every_module_and_nothing_else() -> None:
    shown, there = listed(), present()
    assert not there - shown, f"not in README's Layout of the code: {sorted(there - shown)}"
    assert not shown - there, f"in README's Layout of the code but gone: {sorted(shown - there)}"


def test_the_parser_reads_descriptions_and_continuations() -> None:
    shown = listed()
    assert "adapters/refcoco.py" in shown  # a continuation line
    assert "adapters/base.py" in shown  # a folder's description
    assert "pipeline/executors/ray.py" in shown  # three levels
    assert "cli.py" in shown
