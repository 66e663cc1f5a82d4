"""Module docstrings say what a module is and why, in a few lines (issue 13): the details
live with the classes and functions that implement them, and measurements, which go
stale, live in the README's Performance section or the benchmarks that produce them."""

from __future__ import annotations

import ast
import re
import statistics
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "tio_data"
MAX_LINES = 12
MAX_MEDIAN = 6

# a figure from a run: a time, a size, a speed-up, a percentage
MEASUREMENT = re.compile(
    r"\d(?:[\d,.]*\d)?\s?(?:ms|µs|MB|GB|KB|MiB|GiB|KiB|MB/s|img/s)\b"
    r"|\d\s?%"
    r"|\d(?:\.\d+)?x (?:faster|slower|the)\b"
)


def module_docstrings() -> dict[str, str | None]:
    return {
        str(path.relative_to(PACKAGE.parent)): ast.get_docstring(ast.parse(path.read_text()))
        for path in sorted(PACKAGE.rglob("*.py"))
    }


def test_every_module_says_what_it_is_in_a_few_lines() -> None:
    docs = module_docstrings()
    missing = [name for name, doc in docs.items() if not doc]
    assert not missing, f"modules without a docstring: {missing}"
    lengths = {name: len(doc.splitlines()) for name, doc in docs.items() if doc}
    long = {name: n for name, n in lengths.items() if n > MAX_LINES}
    assert not long, f"module docstrings over {MAX_LINES} lines (move the detail): {long}"
    median = statistics.median(lengths.values())
    assert median <= MAX_MEDIAN, f"median module docstring is {median} lines (> {MAX_MEDIAN})"


def test_no_measurement_in_a_module_docstring() -> None:
    found = {
        name: m.group()
        for name, doc in module_docstrings().items()
        if doc and (m := MEASUREMENT.search(doc))
    }
    assert not found, f"measurements belong in README's Performance section: {found}"


def test_the_measurement_check_sees_what_it_must() -> None:
    measured = ("about 5 ms an image", "1.4 GB peak", "0.94x the time", "within 3%", "2.5x faster")
    for text in measured:
        assert MEASUREMENT.search(text), text
    for text in ("TiO's 512 x 512 input", "``max_side: 512``", "spec §5", "int64"):
        assert not MEASUREMENT.search(text), text
