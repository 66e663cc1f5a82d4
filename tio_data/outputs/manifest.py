"""The manifest of a build (``manifest.json``), typed so that its schema is published
(``schemas/manifest.schema.json``) and ``validate`` can check its shape."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field

from tio_data.core.models import StrictModel
from tio_data.core.token_lengths import TokensReport


class ToolInfo(StrictModel):
    name: str
    version: str


class RecipeInfo(StrictModel):
    name: str
    sha256: str = Field(description="sha256 of the resolved recipe's canonical JSON")
    resolved: dict[str, Any]


class InputFacts(StrictModel):
    """What is known of an input file once it is read: the scan's stats of a task and
    the manifest's entry of a file share these fields."""

    source: str
    file: str = Field(description="relative to the sources root")
    layout: str = Field(description="a side file: the layout of the records it serves")
    split: str | None = Field(description="null for a side file (read by every split's tasks)")
    bytes: int
    sha256: str | None = Field(description="null when the path is not a regular file")
    read: int = Field(description="records read from this file (including rejects; 0: side)")


class InputInfo(InputFacts):
    """A file the build read: a records file (one entry per scan task: a big file is
    several), or a side file such as RefCOCO's ``instances.json`` or OpenImages' class
    list (one entry per source). Images are not listed: each record hashes its own."""

    kind: Literal["records", "side"] = Field(
        default="records", description="side: a file read beside a records file"
    )


class ImageFolderInfo(StrictModel):
    """An official archive's image folder a source's records are read from: where the
    README puts it and where the build found it (the same, or where unzipping the archive
    put it: ``visdial/VisualDialog_val2018`` for ``visdial/images/VisualDialog_val2018``)."""

    source: str
    documented: str = Field(description="relative to the sources root")
    used: str = Field(description="relative to the sources root")


class SourcesLockInfo(StrictModel):
    """The sources folder's ``sources.lock.json`` when it has one (``tio-data sources``)."""

    file: str = Field(description="relative to the sources root")
    bytes: int
    sha256: str


class SourceRecords(StrictModel):
    """Every record read is exactly one of: used, not drawn, excluded, rejected."""

    read: int
    rejected: int
    excluded: int = Field(
        description="training records whose image is an evaluation image (by id, bytes or, "
        "with leakage.near_duplicates: exclude, as a near-copy)"
    )
    not_drawn: int = Field(description="valid records the mixture did not draw")
    used: int = Field(description="records that produced at least one sample")
    rejected_by_reason: dict[str, int]
    counters: dict[str, int] = Field(description="adapter counters, e.g. bbox_convention/pixel")


class SourceExclusion(StrictModel):
    """What leakage control removed from one source's training records."""

    records_by_id: int = Field(description="training records whose image id is an evaluation image")
    records_by_content: int = Field(
        description="other training records whose image bytes equal an evaluation image's"
    )
    images_by_id: int
    images_by_content: int
    records_near_duplicate: int = Field(
        default=0,
        description="other training records whose image is within leakage.max_distance of an "
        "evaluation image's perceptual hash (leakage.near_duplicates: exclude; report: 0)",
    )
    images_near_duplicate: int = Field(default=0, description="their distinct images (sha256)")


class NearImage(StrictModel):
    """One side of a near-copy pair: the image (sha256) and the first record showing it."""

    sha256: str
    source: str
    split: str
    uid: str
    image_id: str
    path: str | None = Field(description="relative to the sources root; null: embedded")


class NearPair(StrictModel):
    distance: int = Field(description="Hamming distance of the two 64-bit perceptual hashes")
    train: NearImage
    evaluation: NearImage


class NearDuplicates(StrictModel):
    """The near-copy check (README, "Leakage"): training images within ``max_distance``
    bits of an evaluation image's 64-bit perceptual hash."""

    mode: Literal["exclude", "report"]
    max_distance: int
    training_images: int = Field(description="distinct training images hashed and compared")
    evaluation_images: int = Field(description="distinct evaluation images hashed")
    evaluation_not_hashed: int = Field(
        description="evaluation images whose decode failed: compared by id and bytes only"
    )
    evaluation_hashes: int = Field(
        description="hashes the evaluation images were compared by: each image's, and its "
        "crops' (leakage.crops)"
    )
    pairs: int = Field(description="(training image, evaluation image) pairs within the distance")
    training_images_matched: int
    records: dict[str, int] = Field(
        description="per source, training records whose image is a near-copy (excluded when "
        "mode is exclude, else only listed)"
    )
    top_pairs: list[NearPair] = Field(
        description="the closest pairs (at most 50; distance, then hashes), every pair in the "
        "work folder's plan/near_duplicates.jsonl"
    )


class ExclusionCounts(StrictModel):
    """How the evaluation images were computed (README, "Leakage") and what they removed."""

    train_split: str
    evaluation_splits: list[str]
    image_ids_from_evaluation_splits: int = Field(
        description="images of evaluation records, accepted or rejected"
    )
    image_ids_from_rejected_records: int = Field(
        description="of those, images known only from rejected evaluation records"
    )
    image_ids_from_user_list: int
    image_ids_total: int
    image_sha256_total: int
    rejected_evaluation_records_without_image: int = Field(
        description="rejected evaluation records that could not be read far enough to know "
        "their image"
    )
    unknown_evaluation_images: list[str] = Field(
        default_factory=list,
        description="the first 20 of those, one line each (file, position, record, split, "
        "reason): their images may be in the training split (recipe unknown_evaluation_images: "
        "warn; the default, error, stops the build at the first)",
    )
    excluded_records: dict[str, int]
    by_source: dict[str, SourceExclusion]
    near_duplicates: NearDuplicates | None = Field(
        default=None,
        description="near-copies of evaluation images; null when leakage.near_duplicates is off "
        "or no image was decoded (a header-only plan)",
    )


class Exclusion(ExclusionCounts):
    """The plan's exclusion counts, and where the evaluation set itself is written."""

    file: str = Field(description="the evaluation ids and hashes, beside the manifest")
    file_sha256: str


class MixingEntry(StrictModel):
    split: str
    source: str
    task: str
    p: float
    count: int = Field(description="the source's records in the split after exclusion")
    n: int = Field(description="int(p * count)")
    n_rounded: int = Field(description="after rounding the split total down")


class SplitInfo(StrictModel):
    samples: int
    planned: int = Field(description="samples the plan drew (a multiple of round_total_to)")
    shortfall: int = Field(
        description="planned samples that failed at write time (0 unless an image changed or "
        "broke after the scan): then samples is not a multiple of round_total_to"
    )
    round_total_to: int
    shards: int
    images: int = Field(description="unique global image ids")
    pattern: str | None = Field(
        default=None,
        description="brace pattern of the split's shards, e.g. train-{000000..000012}.tar "
        "(null: no shard)",
    )


class CountRow(StrictModel):
    split: str
    source: str
    task: str
    style: str
    samples: int


class ImagesInfo(StrictModel):
    """The stored images, and what the image stage did to produce them (README "Images")."""

    unique: int = Field(description="unique global image ids in the shards")
    mode: Literal["passthrough", "reencode"]
    max_side: int | None = Field(description="reencode: the longest stored side, pixels")
    quality: int | None = Field(description="reencode: the JPEG quality")
    verify: Literal["full", "draft", "header"]
    codec: str = Field(description="the JPEG codec that encoded converted/re-encoded images")
    codec_version: str
    distinct: int = Field(description="distinct source images (by sha256) the stage handled")
    stored: int = Field(description="of those, stored (the rest were refused)")
    converted: int = Field(description="stored images that are not the source bytes")
    resized: int = Field(description="stored images smaller than their source")
    stored_bytes: int = Field(description="bytes of the distinct stored JPEGs")
    refused: dict[str, int] = Field(description="distinct images refused, by reason")


class RejectsInfo(StrictModel):
    records: int
    lines: int = Field(description="lines of rejects.jsonl")
    by_reason: dict[str, int]
    write_stage_samples: dict[str, int]


class ShardInfo(StrictModel):
    name: str
    split: str
    epoch: int = Field(description="the split's epoch whose draws the shard holds (0..)")
    samples: int
    items: int = Field(description="tar items: samples, or image groups (storage: grouped)")
    bytes: int
    sha256: str


class PaperTableRow(StrictModel):
    """The training split of one row of TiO's table of its data (spec §5): a source, or
    the four LLaVA files together. The paper's "samples" are records drawn: compare them
    with ``records``; ``samples`` counts every task's sample."""

    source: str
    images: int = Field(description="unique image ids in the training shards")
    records: int = Field(description="unique records with a training sample")
    samples: int
    paper_images: int | None = Field(description="the paper's figure, null if not in it")
    paper_samples: int | None


class Manifest(StrictModel):
    tool: ToolInfo
    fingerprint: dict[str, str] = Field(
        description="recipe, exclusion list, tool and schema hashes: what a rerun must match; "
        "and inputs_sha256, the digest of inputs (every file read, with its sha256)"
    )
    schema_version: str
    recipe: RecipeInfo
    seed: int
    inputs: list[InputInfo]
    image_folders: list[ImageFolderInfo] = Field(
        default_factory=list,
        description="the official archives' image folders read, documented and used place",
    )
    sources_lock: SourcesLockInfo | None = Field(
        default=None, description="the sources folder's sources.lock.json, null when none"
    )
    sources: dict[str, SourceRecords]
    exclusion: Exclusion
    mixing: list[MixingEntry]
    splits: dict[str, SplitInfo]
    counts: list[CountRow]
    storage: Literal["per_sample", "grouped"] = Field(
        description="per_sample: {key}.jpg + {key}.json per sample; grouped: one item per "
        "image and shard (tio_data.core.schema.ImageGroup, read with tio_data.outputs.shard_reader)"
    )
    images: ImagesInfo
    tokens: TokensReport | None = Field(
        description="token lengths with TiO's tokenizer per split and task (README 'Token "
        "lengths'); null when the build counts no tokens"
    )
    rejects: RejectsInfo
    samples: int
    paper_table: list[PaperTableRow] = Field(
        description="the training split per source, beside TiO's published figures"
    )
    shards: list[ShardInfo]
    files: list[str] = Field(description="every file of the build beside manifest.json")
