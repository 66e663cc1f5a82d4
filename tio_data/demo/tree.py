"""The tree as a whole: its marker, what a rerun may clear, ``DEMO.md``, and the drivers.

Each source's driver writes its train, valid and test splits in that order and plants bad
records last, so that every good record and image is the same with or without ``bad_records``.
"""

from __future__ import annotations

import random
import shutil
from pathlib import Path
from typing import Any

from tio_data.demo.bad_records import _plant_guesswhat, _plant_guesswhat_eval, _plant_invig
from tio_data.demo.guesswhat import (
    GUESSWHAT_GAMES,
    _guesswhat_split,
    _GuessWhatIds,
    _GuessWhatSplitWriters,
)
from tio_data.demo.invig import INVIG_RECORDS, _invig_split, _InvigSplitWriters, _InvigState
from tio_data.demo.photos import DemoImages
from tio_data.demo.scene import _ImageSpec
from tio_data.demo.writers import DEMO_SOURCES, _Run, demo_writer

MARKER = "DEMO.md"
PROFILE_MARKER = "PROFILE.json"  # a profile tree, complete (tio_data.demo.profile)
REJECTS_FILE = "EXPECTED_REJECTS.jsonl"
# Top-level names several writers share; _top_level adds each writer's own folders.
_SHARED_TOP_LEVEL = (MARKER, REJECTS_FILE, PROFILE_MARKER, "coco", "openimages", "variants")


@demo_writer("guesswhat", order=0, folders=("guesswhat",))
def _write_guesswhat(
    run: _Run, scale: int, bad_records: bool, rejects: list[dict[str, Any]]
) -> dict[str, int]:
    """All GuessWhat?! files; returns good games per split.

    Bad records are planted last, after valid and test, so that every good record (and image)
    is the same whether or not ``bad_records`` is set. Written::

        coco/train2014/COCO_train2014_{id:012d}.jpg
        coco/val2014/COCO_val2014_{id:012d}.jpg    ~10% of the COCO files hold PNG data
        guesswhat/guesswhat.{train,valid,test}.jsonl.gz          variant "image" (primary)
        variants/guesswhat-picture/guesswhat.{train,valid,test}.jsonl.gz   variant "picture"
        variants/guesswhat-hub/data/{train,validation,test}-00000-of-00001.parquet

    Counts, multiplied by ``scale``: 120 / 24 / 24 games (train / valid / test) on COCO 2014
    images, about 3 games per image, about 85% with status ``success``; about 10% of the
    valid and test games are on a train2014 image that also has train games, so that
    evaluation-image exclusion has something to exclude. Every variant holds the same games
    as the primary tree (same ids, images, dialogs, boxes) in the same order:

    - "image" (primary): one game per line, keys in the order of a real line
      (``status, qas, questioner_id, timestamp, image, object_id, objects, id``), COCO xywh
      pixels.
    - "picture": ``dialogue_id``/``picture_id``/``picture``, ``qas`` as ``q``/``a``,
      ``objects`` a dict keyed by the object id as a string, with ``iscrowd``.
    - hub copy: one row per game, target box as pixel xyxy, raw parts as JSON strings.
    """
    rng = random.Random(f"{run.seed}:guesswhat")
    ids = _GuessWhatIds(rng)
    pool: list[_ImageSpec] = []
    with _GuessWhatSplitWriters(run, "train") as train:
        n = run.n("guesswhat/train", GUESSWHAT_GAMES["train"] * scale)
        for game in _guesswhat_split(run, rng, ids, "train", n, pool):
            train.write(game)
        records = {"guesswhat/train": train.primary.lines}
        rng.shuffle(pool)  # evaluation splits reuse training images in random order
        templates = pool[:4]  # kept for planting: valid/test pop from the pool
        for split in ("valid", "test"):
            with _GuessWhatSplitWriters(run, split) as w:
                n = run.n(f"guesswhat/{split}", GUESSWHAT_GAMES[split] * scale)
                for game in _guesswhat_split(run, rng, ids, split, n, pool):
                    w.write(game)
                records[f"guesswhat/{split}"] = w.primary.lines
        if bad_records:
            rejects.extend(_plant_guesswhat(run, rng, ids, templates, train))
            # training images no good evaluation game is on: only the planted rejects make
            # them evaluation images, so the build's exclusion of them is visible
            unused = [t for t in templates if any(t is q for q in pool)]
            valid_lines = records["guesswhat/valid"]
            eval_images = unused or templates
            rejects.extend(_plant_guesswhat_eval(run, rng, ids, eval_images, "valid", valid_lines))
    return records


@demo_writer("invig", order=1, folders=("invig",))
def _write_invig(
    run: _Run, scale: int, bad_records: bool, rejects: list[dict[str, Any]]
) -> dict[str, int]:
    """All InViG files; returns good records per split. Planting comes last, as for GuessWhat?!.
    Written::

        openimages/{train,validation,test}/{hex16}.jpg
        invig/data/{train,validation,test}-00000-of-00001.parquet  hub schema 1 (primary)
        variants/invig-hub-v2/data/{train,validation,test}-00000-of-00001.parquet
        variants/invig-hub-v3/data/{train,validation,test}-00000-of-00001.parquet
        variants/invig-raw/{train,valid,test}.jsonl

    Counts, multiplied by ``scale``: 100 / 16 / 16 referred objects on OpenImages images, 1-2
    per image, about 10% of the validation/test records on a train image. Every variant holds
    the same records as the primary tree, in the same order; images are written once:

    - hub schema 1 (primary, what TiO trained on): one row per referred object, pixel xyxy,
      ``dialog`` pairs whose first pair is ``["", request]``; about 15% of the dialogs end on
      a robot statement rather than a question (TiO's renderer drops that turn).
    - hub schema 2: dialog, box and the image file embedded (HF ``Image`` struct).
    - hub schema 3: one row per image, ``ref_list`` with boxes normalized to [0, 1].
    - raw release: jsonl with ``ref_exp``/``questions``/``answers``; valid/test add candidates.

    The hub parquet files carry the ``huggingface`` schema metadata, so ``datasets`` decodes
    ``image`` columns as images, as it does for the real files.
    """
    rng = random.Random(f"{run.seed}:invig")
    state = _InvigState(run, rng)
    pool: list[_ImageSpec] = []
    with _InvigSplitWriters(run, "train") as train:
        n = run.n("invig/train", INVIG_RECORDS["train"] * scale)
        for image, refs in _invig_split(state, "train", n, pool):
            train.write(image, refs)
        train.drain()
        records = {"invig/train": train.primary.count}
        rng.shuffle(pool)
        template = pool[0]
        for split in ("validation", "test"):
            with _InvigSplitWriters(run, split) as w:
                n = run.n(f"invig/{split}", INVIG_RECORDS[split] * scale)
                for image, refs in _invig_split(state, split, n, pool):
                    w.write(image, refs)
                w.drain()
                records[f"invig/{split}"] = w.primary.count
        if bad_records:
            rejects.extend(_plant_invig(state, template, train))
    return records


def _top_level() -> tuple[str, ...]:
    """Everything a demo run writes at the top level: only these are removed on overwrite."""
    folders = {f for source in DEMO_SOURCES.values() for f in source.folders}
    return (*_SHARED_TOP_LEVEL, *sorted(folders - set(_SHARED_TOP_LEVEL)))


def _prepare_dir(root: Path) -> None:
    """Create ``root``, or clear a previous demo tree; never touch anything else."""
    if root.exists() and not root.is_dir():
        raise FileExistsError(f"{root} exists and is not a directory")
    if root.exists() and any(root.iterdir()):
        if not (root / MARKER).is_file():
            raise FileExistsError(
                f"refusing to write demo sources into {root}: the directory is not empty and "
                f"has no {MARKER} marker, so it is not a previous demo tree"
            )
        for name in _top_level():
            p = root / name
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            elif p.exists() or p.is_symlink():
                p.unlink()
    root.mkdir(parents=True, exist_ok=True)


def _demo_md(
    scale: int,
    seed: int,
    bad_records: bool,
    images: DemoImages,
    sources: tuple[str, ...] | None,
) -> str:
    counts = ", ".join(f"{k} {v * scale}" for k, v in GUESSWHAT_GAMES.items())
    invig = ", ".join(f"{k} {v * scale}" for k, v in INVIG_RECORDS.items())
    rejects = (
        f"Bad records, one per reject reason, are planted after the good records of the "
        f"primary train files and of `guesswhat/guesswhat.valid.jsonl.gz`, and listed in "
        f"`{REJECTS_FILE}`: `guesswhat/guesswhat.train.jsonl.gz` ends with a truncated gzip "
        f"member, the valid file with a member whose CRC32 fails; the images they point at "
        f"(a directory named like an image, a decompression bomb, a TIFF under a `.jpg` "
        f"name) are under `coco/train2014/`."
        if bad_records
        else "No bad records are planted."
    )
    return f"""# Demo source tree

Written by `tio_data.demo.write_demo_sources(scale={scale}, seed={seed}, \
bad_records={bad_records})`. Synthetic data in the official layouts of GuessWhat?! and InViG,
for demos, tests and benchmarks. This file marks the directory as a demo tree: a later run may
delete and rewrite it.

- `coco/{{train2014,val2014}}/`: COCO 2014 images (about 10% hold PNG data under a `.jpg` name).
- `openimages/{{train,validation,test}}/`: OpenImages images (JPEG).
- `guesswhat/`: GuessWhat?! games, variant "image" (primary): {counts}. About 10% of the
  valid and test games are on train2014 images that also have train games.
- `invig/data/`: InViG hub schema 1 (primary), one row per referred object: {invig}.
  About 10% of the validation and test records are on train images.
- `variants/guesswhat-picture/`: the same games, variant "picture".
- `variants/guesswhat-hub/`: the same games, hub parquet copy.
- `variants/invig-hub-v2/`, `variants/invig-hub-v3/`: the same records, hub schemas 2 and 3
  (images embedded; schema 3 has one row per image and normalized boxes).
- `variants/invig-raw/`: the same records, raw release jsonl.
- `refcoco/{{refcoco,refcoco+,refcocog}}/`: the `refer` layout (`refs(unc).p` / `refs(umd).p`
  pickles and `instances.json`), refs of every split (train, val, testA, testB, test) on
  COCO train2014 images; `variants/refcoco-hub/`: the hub parquet copy.
- `visdial/visdial_1.0_{{train,val,test}}.json` and VisDial's own val2018/test2018 images
  under `visdial/images/`; train images are COCO 2014.
- `llava/{{llava_instruct_150k,conversation_58k,complex_reasoning_77k,detail_23k}}.json` on
  COCO 2017 names under `coco/train2017/` (some only under their COCO 2014 name).
- `cc_sbu_align/filter_cap.json` and `cc_sbu_align/image/`.
- `coco/annotations/instances_train2014.json`: COCO instances (every box of an image, crowd
  boxes included) for the existence question, on COCO train2014 images.
- `openimages/*-annotations-bbox.csv` and the boxable class list: OpenImages boxes (not sorted
  by ImageID, float noise, exponent notation), on images under `openimages/{{split}}/`.

Every image shows each object as a filled rectangle in its category's colour exactly at its box.
{rejects}
{_options_md(images, sources)}"""


def _options_md(images: DemoImages, sources: tuple[str, ...] | None) -> str:
    """What a non-default tree differs by (nothing for the default tree, whose text is fixed)."""
    notes = []
    if images.photo:
        (w, h), (lo, hi) = images.coco_size, images.openimages_long_side
        notes.append(
            f'Images are photo-like JPEGs (`DemoImages(style="photo")`): COCO, VisDial and '
            f"cc_sbu_align images {w}x{h} (some {h}x{w} or {w}x{round(w * 2 / 3)}), OpenImages "
            f"and InViG images {lo}-{hi} px on the long side; objects are textured rectangles "
            "in their category's colour, still exactly at their boxes; no PNG files."
        )
    if sources is not None:
        notes.append(f"Only these sources were written: {', '.join(sources)}.")
    return "".join(f"\n{n}\n" for n in notes)
