"""TiO's published statistics of its training data (spec §5), to set a build beside. The
paper's "sample" is a record drawn (a game counts once, whatever tasks render it): compare
it with a build's training ``records`` per source, not its ``samples``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PaperRow:
    name: str  # as the paper names the source
    task: str  # as the paper's table names what it is used for
    images: int
    samples: int


# The rows are declared by the adapters (``SourceInfo.paper_rows``: tio_data.adapters.paper_table).
PAPER_TOTAL_SAMPLES = 955_000
PAPER_TOTAL_IMAGES = 135_000
