"""TiO's published statistics of its training data (spec §5), to set a build beside.

The paper counts, per source, unique images and samples, where a "sample" is a record
drawn (a GuessWhat?! game counts once, whatever tasks render it): compare with a build's
training ``records`` per source, not its ``samples`` (which count every task).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PaperRow:
    name: str  # as the paper names the source
    task: str  # as the paper's table names what it is used for
    images: int
    samples: int


# Keyed by the recipe source name of recipes/full.yaml; llava is the sum of its four files.
PAPER_TABLE: dict[str, PaperRow] = {
    "cc_sbu_align": PaperRow("SBU captions (MiniGPT-4 cc_sbu_align)", "caption", 3_400, 3_400),
    "llava": PaperRow("LLaVA", "VQA", 195_400, 257_200),
    "visdial": PaperRow("VisDial", "dialog", 103_400, 103_400),
    "guesswhat": PaperRow("GuessWhat?!", "VG + dialog", 40_100, 68_700),
    "invig": PaperRow("InViG", "VG + dialog", 17_700, 18_100),
    "refcoco": PaperRow("RefCOCO", "VG + caption", 12_700, 31_700),
    "refcocog": PaperRow("RefCOCOg", "VG + caption", 17_400, 33_100),
    "refcocoplus": PaperRow("RefCOCO+", "VG + caption", 12_700, 31_600),
    "openimages": PaperRow("OpenImages", "VG", 28_000, 28_000),
}
PAPER_TOTAL_SAMPLES = 955_000
PAPER_TOTAL_IMAGES = 135_000


def paper_key(source: str, adapter: str) -> str | None:
    """Which row of the paper's table a recipe source belongs to (the four LLaVA files
    are one row), or None."""
    if source in PAPER_TABLE:
        return source
    return adapter if adapter in PAPER_TABLE else None
