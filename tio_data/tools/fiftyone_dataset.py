"""Loading a finished build into a FiftyOne dataset (``tio-data fiftyone``), to look at it:
one FiftyOne sample per distinct stored image with every corpus sample that shows it,
the same dataset whatever the storage mode, deterministic, in memory bounded whatever
the build's size, and replaced atomically for a reader.
"""

from __future__ import annotations

import hashlib
import json
import os
import tarfile
import tempfile
from collections import Counter, defaultdict
from collections.abc import Iterator
from contextlib import ExitStack
from dataclasses import dataclass
from itertools import islice
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from tio_data.core.boxes import pixel_to_normalized
from tio_data.core.schema import Sample
from tio_data.errors import TioDataError
from tio_data.io.files import dumps, sha256_file, tmp_path, writer_tag
from tio_data.io.progress import progress_bar
from tio_data.outputs.build_folder import BuildFolderError, load_build_manifest, open_build_file
from tio_data.outputs.manifest import Manifest
from tio_data.outputs.names import MANIFEST
from tio_data.outputs.shard_reader import GroupedShardError, expand_groups

MEDIA_SUFFIX = ".fiftyone-media"
_ADD_BATCH = 1000  # images per add_samples call: bounds the fo.Sample objects held at once
_SPILL_PREFIX = 2  # hex digits of the image sha256 naming a spill file: 256 files


class FiftyOneExportError(TioDataError):
    """The build cannot be loaded (not a finished build, a shard that disagrees with the
    manifest, a dataset name already taken, ...); the message names what and where."""


@dataclass(frozen=True)
class FiftyOneSummary:
    """What :func:`load_into_fiftyone` made."""

    name: str
    images: int  # FiftyOne samples: distinct stored images
    corpus_samples: int
    detections: int
    media_dir: Path
    images_written: int  # media files written by this run
    images_reused: int  # media files already there with the right bytes
    replaced: bool  # an existing dataset of that name was replaced


@dataclass(frozen=True)
class _Image:
    """One distinct stored image of the build (its corpus samples are spilled)."""

    sha256: str
    path: Path
    width: int  # pixels of the stored JPEG
    height: int
    size_bytes: int


@dataclass
class _Read:
    """What reading the shards found."""

    images: dict[str, _Image]  # by sha256
    spill: Path  # {2 hex}.jsonl: one [image sha256, corpus sample] line per corpus sample
    samples: int
    targets: Counter[str]  # corpus samples with a target, per task
    written: int  # media files
    reused: int


def default_media_dir(out: Path) -> Path:
    """``OUT.fiftyone-media`` beside the build folder (outside it: a build's
    ``--overwrite`` refuses a folder holding files it did not write)."""
    out = out.absolute()
    return out.parent / f"{out.name}{MEDIA_SUFFIX}"


def media_path(media_dir: Path, sha256: str) -> Path:
    """Where an image's JPEG is extracted: content-addressed, 256 subfolders."""
    return media_dir / sha256[:2] / f"{sha256}.jpg"


def _read_manifest(out: Path) -> Manifest:
    """The build's manifest, checked (:func:`tio_data.outputs.build_folder.load_build_manifest`)."""
    if not os.path.lexists(out / MANIFEST):
        raise FiftyOneExportError(f"{out}: no manifest.json: not a finished tio-data build")
    try:
        return Manifest.model_validate(load_build_manifest(out, export=False))
    except BuildFolderError as exc:
        raise FiftyOneExportError(str(exc)) from None


def _check_shard_bytes(out: Path, name: str, sha256: str) -> None:
    """The shard is a regular file of the folder with the bytes its manifest hashed: a
    shard edited by hand is refused before webdataset reads a member of it."""
    with open_build_file(out, name) as fh:
        if hashlib.file_digest(fh, "sha256").hexdigest() != sha256:
            raise FiftyOneExportError(
                f"{out / name}: not the shard its manifest lists (sha256 differs); run "
                "tio-data validate on the build"
            )


def _first(exc: ValidationError) -> str:
    """A validation error's first problem, on one line: ``field.path: message``."""
    first = exc.errors()[0]
    return f"{'.'.join(str(p) for p in first['loc']) or '(root)'}: {first['msg']}"


def _extract(data: bytes, sha256: str, media_dir: Path) -> bool:
    """Write an image's bytes to its media file unless a file with those bytes is there;
    True when written. Written under a temporary name and renamed, not fsync'ed: the media
    folder is a cache whose names are checked against the bytes on every reuse."""
    path = media_path(media_dir, sha256)
    if path.is_file() and sha256_file(path) == sha256:
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(path)
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return True


def _corpus_sample(s: Sample, shard: str) -> dict[str, Any]:
    return {
        "key": s.key,
        "split": s.split,
        "source": s.source,
        "task": s.task,
        "style": s.style,
        "style_index": s.style_index,
        "turn": s.turn,
        "repeat": s.repeat,
        "epoch": s.epoch,
        "weight": s.weight,
        "record_id": s.record_id,
        "global_id": s.image.global_id,
        "src_text": s.src_text,
        "tgt_text": s.tgt_text,
        "target_box": list(s.target.box) if s.target else None,  # pixel xyxy, stored image
        "target_tokens": s.target.tokens if s.target else None,
        "shard": shard,
    }


def _shard_samples(path: Path) -> Iterator[tuple[str, bytes, Sample]]:
    """(key, jpg bytes, Sample) of every corpus sample of a shard, either storage mode."""
    import webdataset as wds

    # No node or worker splitting: every shard is read whole, whatever RANK says.
    ds = wds.WebDataset(
        str(path), shardshuffle=False, nodesplitter=None, workersplitter=None, empty_check=False
    ).compose(expand_groups)
    try:
        for item in ds:
            key = item["__key__"]
            if not isinstance(item.get("jpg"), bytes) or not isinstance(item.get("json"), bytes):
                raise FiftyOneExportError(f"{path}: item {key!r} needs a jpg and a json member")
            try:
                sample = Sample.model_validate_json(item["json"])
            except ValidationError as exc:
                raise FiftyOneExportError(
                    f"{path}: item {key!r} is not a Sample: {_first(exc)}"
                ) from None
            yield key, item["jpg"], sample
    except (GroupedShardError, tarfile.TarError) as exc:
        raise FiftyOneExportError(f"{path}: {exc}") from None


def read_build(
    out: Path, manifest: Manifest, media_dir: Path, spill: Path, *, progress: bool
) -> _Read:
    """Read every shard once: each distinct stored image extracted to ``media_dir`` when
    first met (its bytes checked against its sha256), every corpus sample spilled to
    ``spill``. Each shard must be on disk and hold the samples of the split the manifest
    says.

    Memory is bounded whatever the build's size: the shards are read once (each image
    extracted and hashed when first met), the corpus samples spilled to 256 files by the
    first two hex digits of their image's sha256 (a temporary folder in the media folder),
    then each spill file, in hex order, gives its images' FiftyOne samples, added in
    batches. What is held at once: a line per distinct image, one spill file's samples
    (1/256 of the build) and one batch.
    """
    found = _Read({}, spill, 0, Counter(), 0, 0)
    bar = progress_bar(total=manifest.samples, desc="read shards", unit="sample", enabled=progress)
    with bar, ExitStack() as files:
        spill_files: dict[str, Any] = {}
        for entry in manifest.shards:
            path = out / entry.name
            try:
                _check_shard_bytes(out, entry.name, entry.sha256)
            except FileNotFoundError:
                raise FiftyOneExportError(
                    f"{path}: listed in the manifest, missing on disk"
                ) from None
            n = 0
            for key, jpg, sample in _shard_samples(path):
                n += 1
                bar.update()
                if sample.split != entry.split:
                    raise FiftyOneExportError(
                        f"{path}: sample {key!r} is of split {sample.split!r}, the shard of "
                        f"{entry.split!r}"
                    )
                _add_image(found, path, key, jpg, sample, media_dir)
                prefix = sample.image.sha256[:_SPILL_PREFIX]
                if prefix not in spill_files:
                    spill_files[prefix] = files.enter_context(
                        open(spill / f"{prefix}.jsonl", "w", encoding="utf-8")
                    )
                line = dumps([sample.image.sha256, _corpus_sample(sample, entry.name)])
                spill_files[prefix].write(line + "\n")
                if sample.target is not None:
                    found.targets[sample.task] += 1
            if n != entry.samples:
                raise FiftyOneExportError(
                    f"{path}: holds {n} samples, the manifest says {entry.samples}"
                )
            found.samples += n
    return found


def _add_image(
    found: _Read, shard: Path, key: str, jpg: bytes, sample: Sample, media_dir: Path
) -> None:
    """Record a sample's image: extracted and checked when first met; a later sample of
    the same bytes must give the same size."""
    meta = sample.image
    image = found.images.get(meta.sha256)
    if image is not None:
        if (meta.width, meta.height) != (image.width, image.height):
            raise FiftyOneExportError(
                f"{shard}: sample {key!r} says image {meta.sha256} is {meta.width}x"
                f"{meta.height}, another sample {image.width}x{image.height}"
            )
        return
    actual = hashlib.sha256(jpg).hexdigest()
    if actual != meta.sha256:
        raise FiftyOneExportError(
            f"{shard}: sample {key!r}: its jpg's sha256 is {actual}, its JSON says {meta.sha256}"
        )
    if _extract(jpg, meta.sha256, media_dir):
        found.written += 1
    else:
        found.reused += 1
    path = media_path(media_dir, meta.sha256)
    found.images[meta.sha256] = _Image(meta.sha256, path, meta.width, meta.height, len(jpg))


def _images_with_samples(found: _Read) -> Iterator[tuple[_Image, list[dict[str, Any]]]]:
    """Every image with its corpus samples sorted by key, in sha256 order: one spill file
    (sha256 prefix) in memory at a time."""
    for spill_file in sorted(found.spill.glob("*.jsonl")):
        by_image: defaultdict[str, list[dict[str, Any]]] = defaultdict(list)
        with open(spill_file, encoding="utf-8") as fh:
            for line in fh:
                sha, corpus_sample = json.loads(line)
                by_image[sha].append(corpus_sample)
        for sha in sorted(by_image):
            yield found.images[sha], sorted(by_image[sha], key=lambda s: s["key"])


def _import_fiftyone() -> Any:
    try:
        import fiftyone
    except ModuleNotFoundError as exc:
        raise FiftyOneExportError(
            f"tio-data fiftyone needs FiftyOne ({exc.name} is missing): "
            "pip install 'tio-data[fiftyone]'"
        ) from None
    return fiftyone


def _fiftyone_sample(fo: Any, image: _Image, samples: list[dict[str, Any]]) -> Any:
    """The FiftyOne sample of an image and its corpus samples (sorted by key). Its fields:

    * ``filepath``: the image, extracted once to the media folder, content-addressed:
      ``{media}/{sha256[:2]}/{sha256}.jpg`` (default media folder: ``OUT.fiftyone-media``
      beside the build). A file already there is reused when its bytes hash to its name.
    * ``metadata``: ``ImageMetadata`` (width, height in pixels of the stored JPEG, size).
    * ``tags``: the splits the image is in (``dataset.match_tags("train")``).
    * ``image_sha256``; ``splits``, ``sources``, ``tasks``, ``styles``, ``global_ids``:
      sorted lists of the distinct values over the image's corpus samples (an image is in
      one split and one source in practice, but nothing in a build forbids more).
    * ``targets``: ``Detections``, one per corpus sample with a target, in
      ``corpus_samples`` order: ``label`` the task, ``bounding_box`` FiftyOne's relative
      ``[x, y, w, h]`` in [0, 1] of the stored image, from the sample's pixel xyxy
      ``target.box`` (not clamped: a box the build let overshoot the border by up to a
      pixel stays so); attributes ``key`` (the corpus sample's), ``split``, ``style``,
      ``tokens`` (TiO's location tokens).
    * ``corpus_samples``: a list of dicts, one per corpus sample of the image, sorted by
      key: ``key``, ``split``, ``source``, ``task``, ``style``, ``style_index``, ``turn``,
      ``repeat``, ``epoch``, ``weight``, ``record_id``, ``global_id``, ``src_text``,
      ``tgt_text``, ``target_box`` (pixel xyxy in the stored image, or null),
      ``target_tokens`` (or null), ``shard`` (the tar file holding it).

    The dataset is persistent, its ``info["tio_data"]`` names the build (folder, recipe,
    storage, fingerprint, media folder) and ``default_classes`` are the tasks with targets.
    Deterministic: samples in ``image_sha256`` order, lists sorted, the same fields and
    values for the same build whatever its storage mode (only the database's ids differ).
    """
    detections = []
    for s in samples:
        if s["target_box"] is None:
            continue
        # pixel xyxy in the stored image -> normalized xyxy -> FiftyOne's relative xywh
        x1, y1, x2, y2 = pixel_to_normalized(s["target_box"], image.width, image.height)
        detections.append(
            fo.Detection(
                label=s["task"],
                bounding_box=[x1, y1, x2 - x1, y2 - y1],
                key=s["key"],
                split=s["split"],
                style=s["style"],
                tokens=s["target_tokens"],
            )
        )
    splits = sorted({s["split"] for s in samples})
    return fo.Sample(
        filepath=str(image.path),
        tags=splits,
        metadata=fo.ImageMetadata(
            size_bytes=image.size_bytes,
            mime_type="image/jpeg",
            width=image.width,
            height=image.height,
        ),
        image_sha256=image.sha256,
        splits=splits,
        sources=sorted({s["source"] for s in samples}),
        tasks=sorted({s["task"] for s in samples}),
        styles=sorted({s["style"] for s in samples}),
        global_ids=sorted({s["global_id"] for s in samples}),
        targets=fo.Detections(detections=detections),
        corpus_samples=samples,
    )


def _declare_fields(fo: Any, dataset: Any) -> None:
    """The sample schema, declared up front so that it does not depend on the data."""
    dataset.add_sample_field("image_sha256", fo.StringField)
    for name in ("splits", "sources", "tasks", "styles", "global_ids"):
        dataset.add_sample_field(name, fo.ListField, subfield=fo.StringField)
    dataset.add_sample_field("targets", fo.EmbeddedDocumentField, embedded_doc_type=fo.Detections)
    for name in ("key", "split", "style", "tokens"):
        dataset.add_sample_field(f"targets.detections.{name}", fo.StringField)
    dataset.add_sample_field("corpus_samples", fo.ListField, subfield=fo.DictField)


def _fill(fo: Any, dataset: Any, found: _Read, progress: bool) -> None:
    samples = (_fiftyone_sample(fo, im, cs) for im, cs in _images_with_samples(found))
    while batch := list(islice(samples, _ADD_BATCH)):
        dataset.add_samples(batch, expand_schema=False, progress=progress)


def load_into_fiftyone(
    out: Path,
    *,
    name: str | None = None,
    media_dir: Path | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> FiftyOneSummary:
    """Load the build in ``out`` into the FiftyOne dataset ``name`` (default: the
    recipe's name) on FiftyOne's configured database (``FIFTYONE_DATABASE_URI``, else
    its bundled MongoDB), extracting the images to ``media_dir`` (default
    :func:`default_media_dir`). An existing dataset of that name is refused unless
    ``overwrite``, which replaces it once the new one is complete."""
    out = out.absolute()
    manifest = _read_manifest(out)
    name = manifest.recipe.name if name is None else name
    if not name.strip():
        raise FiftyOneExportError("the dataset name is empty")
    media_dir = default_media_dir(out) if media_dir is None else media_dir.absolute()
    if media_dir.resolve().is_relative_to(out.resolve()):
        raise FiftyOneExportError(
            f"{media_dir}: the media folder must not be inside the build folder {out}"
        )
    fo = _import_fiftyone()
    try:
        exists = fo.dataset_exists(name)
    except ConnectionError as exc:
        raise FiftyOneExportError(f"cannot reach FiftyOne's database: {exc}") from None
    if exists and not overwrite:
        raise FiftyOneExportError(
            f"FiftyOne dataset {name!r} exists: pass --overwrite to replace it"
        )
    media_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".corpus-samples-", dir=media_dir) as spill:
        found = read_build(out, manifest, media_dir, Path(spill), progress=progress)
        replaced = _create_dataset(fo, name, found, manifest, out, media_dir, overwrite, progress)
    return FiftyOneSummary(
        name=name,
        images=len(found.images),
        corpus_samples=found.samples,
        detections=sum(found.targets.values()),
        media_dir=media_dir,
        images_written=found.written,
        images_reused=found.reused,
        replaced=replaced,
    )


def _create_dataset(
    fo: Any,
    name: str,
    found: _Read,
    manifest: Manifest,
    out: Path,
    media_dir: Path,
    overwrite: bool,
    progress: bool,
) -> bool:
    """Fill a temporary dataset, then put it under ``name``; True when it replaced one.
    On any failure the temporary dataset is deleted and an old one stays.

    Replacing is atomic for a reader: the dataset is filled under a temporary name (not
    persistent, so FiftyOne drops it if the process dies), and only then is an existing
    dataset of that name deleted (``overwrite``) and the new one renamed into place.
    """
    dataset = fo.Dataset(f"{name}.loading-{writer_tag()}")  # not persistent until renamed
    try:
        _declare_fields(fo, dataset)
        _fill(fo, dataset, found, progress)
        dataset.default_classes = sorted(found.targets)
        dataset.info = {
            "tio_data": {
                "build": str(out),
                "recipe": manifest.recipe.name,
                "storage": manifest.storage,
                "fingerprint": dict(sorted(manifest.fingerprint.items())),
                "media_dir": str(media_dir),
                "samples": manifest.samples,
            }
        }
        dataset.save()
        replaced = bool(fo.dataset_exists(name))
        if replaced:
            if not overwrite:  # created by someone else while this one was loading
                raise FiftyOneExportError(
                    f"FiftyOne dataset {name!r} appeared while loading: rerun with --overwrite"
                )
            fo.delete_dataset(name)
        dataset.name = name
        dataset.persistent = True
    except BaseException:
        if not dataset.deleted:
            dataset.delete()
        raise
    return replaced
