"""Writes ``tio_data/core/openimages_boxable.csv``: TiO's 601 OpenImages category names
(``known_cates`` in TiO's ``prompt.py``), which are exactly the display names of the
official boxable class list (V5, used by V6 too), with their label ids.

Usage: ``python scripts/make_openimages_names.py [CLASS_LIST]`` (default:
``../shared/real-samples/openimages/class-descriptions-boxable.csv``, the official file,
sha256 2fa47fb1...). The file written holds the facts only (label id, display name; a
header, LF line ends, the official file's row order), not a copy of the file's bytes;
``tests/test_openimages_tio_names.py`` checks it against the official list.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT = REPO.parent / "shared" / "real-samples" / "openimages" / "class-descriptions-boxable.csv"
OUT = REPO / "tio_data" / "core" / "openimages_boxable.csv"


def main(source: Path) -> None:
    with source.open(newline="", encoding="utf-8") as fh:
        rows = [(label.strip(), name.strip()) for label, name in csv.reader(fh)]
    if len(rows) != 601 or len({n for _, n in rows}) != 601:
        raise SystemExit(f"{source}: expected 601 distinct classes, got {len(rows)}")
    lines = ["LabelName,DisplayName", *(f"{label},{name}" for label, name in rows)]
    OUT.write_text("\n".join(lines) + "\n", encoding="utf-8", newline="\n")
    print(f"wrote {OUT} ({len(rows)} classes from {source})")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT)
