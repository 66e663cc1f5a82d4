"""The cc_sbu_align adapter (MiniGPT-4's SBU captions), its caption task and its demo file.

The real sample (``../shared/real-samples/sbu``: a published ``filter_cap.json`` and ten of its
images, captions translated) is read in place. Golden strings are written by hand from
tio-prompts.md §4: ``what does the image show?`` / ``describe the image.``, empty context.
(The build with cc_sbu_align and LLaVA together is in ``test_llava.py``.)
"""

from __future__ import annotations

import io
import json
import random
from pathlib import Path
from typing import Any

import pytest
from PIL import Image

from tio_data.adapters import get_adapter
from tio_data.adapters.base import Adapter, ReadContext, SourceNotFoundError
from tio_data.config.recipe import SourceSpec
from tio_data.core.schema import Caption, ImageRef, Provenance, Reject
from tio_data.demo.cc_sbu_align import CC_SBU_IMAGES, write_cc_sbu_align
from tio_data.demo.writers import _Run
from tio_data.prompts import Draw, RenderOptions, get_task

REAL = Path(__file__).resolve().parents[2] / "shared" / "real-samples"


def cc_adapter(root: Path, path: str = "cc_sbu_align", images: str | None = None) -> Adapter:
    spec = SourceSpec(adapter="cc_sbu_align", path=path, images=images)
    return get_adapter("cc_sbu_align")("cc_sbu_align", spec, root)


def read(a: Adapter, root: Path, tmp: Path) -> tuple[list[Caption], list[Reject], ReadContext]:
    ctx = ReadContext(sources_root=root, images_dir=tmp / "embedded")
    items = [i for f in a.discover() for i in a.read(f, ctx)]
    assert all(isinstance(i, Caption | Reject) for i in items)
    return (
        [i for i in items if isinstance(i, Caption)],
        [i for i in items if isinstance(i, Reject)],
        ctx,
    )


def jpeg(path: Path, size: tuple[int, int] = (16, 12)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    Image.new("RGB", size, (30, 90, 150)).save(buf, format="JPEG")
    path.write_bytes(buf.getvalue())


def write_annotations(root: Path, entries: list[Any]) -> None:
    (root / "cc_sbu_align").mkdir(parents=True, exist_ok=True)
    text = json.dumps({"annotations": entries}, indent=2, ensure_ascii=False)
    (root / "cc_sbu_align" / "filter_cap.json").write_text(text, "utf-8")


def caption_record(text: str) -> Caption:
    image = ImageRef(
        global_id="cc_sbu_align.2", width=8, height=8, path="x.jpg", sha256="0" * 64,
        format="JPEG", mode="RGB",
    )  # fmt: skip
    return Caption(
        source="cc_sbu_align", split="train", record_id="2", image=image,
        provenance=Provenance(file="f", row=0), caption=text,
    )  # fmt: skip


# ------------------------------------------------------------------------------- the real file


def test_real_sample_reads_every_entry(tmp_path: Path) -> None:
    root = REAL
    if not (root / "sbu" / "filter_cap.json").is_file():
        pytest.skip(f"real sample sbu/filter_cap.json not found under {REAL}")
    a = cc_adapter(root, path="sbu")
    (f,) = a.discover()
    assert (f.split, f.rel, f.layout) == ("train", "sbu/filter_cap.json", "filter_cap")
    ctx = ReadContext(sources_root=root, images_dir=tmp_path)
    items = list(a.read(f, ctx))
    n_entries = len(json.loads(f.path.read_text("utf-8"))["annotations"])  # 3.6 KB
    assert n_entries == 10
    assert [type(i) for i in items] == [Caption] * n_entries
    ids = ["2", "3", "4", "5", "8", "10", "11", "12", "13", "14"]  # strings in the file
    assert [c.record_id for c in items] == ids
    assert [c.image.global_id for c in items] == [f"cc_sbu_align.{i}" for i in ids]
    assert [c.image.path for c in items] == [f"sbu/image/{i}.jpg" for i in ids]
    assert {(c.image.width, c.image.height, c.image.format) for c in items} == {(224, 224, "JPEG")}
    assert all(c.caption.strip() and c.split == "train" for c in items)
    assert [c.provenance.row for c in items] == list(range(10))
    r = get_task("cc_sbu_align_caption").render(items[0], Draw(1, 0), RenderOptions())
    assert r.src_text == ' \n#instruction: describe the image.\n#context: ""'
    assert r.tgt_text == " " + items[0].caption  # Chinese: lower-casing changes nothing


# -------------------------------------------------------------------------------- golden prompt


def test_caption_task_golden_both_styles() -> None:
    task = get_task("cc_sbu_align_caption")
    assert [(s.name, s.weight) for s in task.styles] == [("show", 1), ("describe", 1)]
    rec = caption_record("A man fishing on the grass by a river.  A bridge is behind him. ")
    assert task.expand(rec) == [Draw(0, 0), Draw(1, 0)]
    assert task.expand(rec, style=1) == [Draw(1, 0)]
    show = task.render(rec, Draw(0, 0), RenderOptions())
    assert (show.src_text, show.tgt_text, show.style.name) == (
        ' \n#instruction: what does the image show?\n#context: ""',
        " a man fishing on the grass by a river. a bridge is behind him.",
        "show",
    )
    describe = task.render(rec, Draw(1, 0), RenderOptions())
    assert (describe.src_text, describe.tgt_text) == (
        ' \n#instruction: describe the image.\n#context: ""',
        " a man fishing on the grass by a river. a bridge is behind him.",
    )
    drawn = {task.draw(rec, random.Random(seed)).style for seed in range(30)}
    assert drawn == {0, 1}
    assert task.target_box(rec) is None


# ------------------------------------------------------------------------------------- adapter


def test_repeated_image_ids_identical_and_different(tmp_path: Path) -> None:
    entries = [
        {"image_id": "2", "caption": "A dog."},
        {"image_id": "3", "caption": "A cat."},
        {"image_id": "2", "caption": "A dog on a lawn."},  # another caption: a record
        {"image_id": "2", "caption": "A dog."},  # an identical copy: a duplicate
        {"image_id": "2", "caption": "A dog\non grass."},
    ]
    write_annotations(tmp_path, entries)
    for i in (2, 3):
        jpeg(tmp_path / "cc_sbu_align" / "image" / f"{i}.jpg")
    records, rejects, ctx = read(cc_adapter(tmp_path), tmp_path, tmp_path)
    assert [(r.record_id, r.caption) for r in records] == [
        ("2", "A dog."),
        ("3", "A cat."),
        ("2-1", "A dog on a lawn."),
        ("2-2", "A dog on grass."),  # the line break is a space
    ]
    assert ctx.counters["text_normalized/line_break"] == 1
    assert {r.image.global_id for r in records if r.record_id.startswith("2")} == {"cc_sbu_align.2"}
    (dup,) = rejects
    assert (dup.reason, dup.row, dup.record_id, dup.image_id) == (
        "duplicate_record",
        3,
        "2",
        "cc_sbu_align.2",
    )
    assert "row 0" in dup.detail
    assert len({r.uid for r in records}) == len(records)


def test_image_ids_are_checked_before_they_name_a_file(tmp_path: Path) -> None:
    entries = [
        {"image_id": "../../etc/passwd", "caption": "x"},
        {"image_id": "cc_sbu_align.2", "caption": "x"},
        {"image_id": 2, "caption": "An integer id is read too."},
        {"image_id": True, "caption": "x"},
        {"caption": "no id"},
    ]
    write_annotations(tmp_path, entries)
    jpeg(tmp_path / "cc_sbu_align" / "image" / "2.jpg")
    records, rejects, _ = read(cc_adapter(tmp_path), tmp_path, tmp_path)
    assert [(r.record_id, r.image.path) for r in records] == [("2", "cc_sbu_align/image/2.jpg")]
    assert [(r.row, r.reason) for r in rejects] == [
        (0, "image_id_malformed"),
        (1, "image_id_malformed"),
        (3, "record_invalid"),
        (4, "record_invalid"),
    ]


def test_layout_is_checked(tmp_path: Path) -> None:
    (tmp_path / "cc_sbu_align").mkdir()
    with pytest.raises(SourceNotFoundError, match="filter_cap"):
        cc_adapter(tmp_path).discover()
    write_annotations(tmp_path, [])
    with pytest.raises(SourceNotFoundError, match="image folder not found"):
        cc_adapter(tmp_path).discover()
    (tmp_path / "cc_sbu_align" / "image").mkdir()
    (tmp_path / "cc_sbu_align" / "filter_cap.json").write_text("[]")
    with pytest.raises(SourceNotFoundError, match="not a JSON object"):
        cc_adapter(tmp_path).discover()
    # images elsewhere: the recipe's images folder holds image/
    write_annotations(tmp_path, [{"image_id": "4", "caption": "A cup."}])
    jpeg(tmp_path / "pictures" / "image" / "4.jpg")
    records, _, _ = read(cc_adapter(tmp_path, images="pictures"), tmp_path, tmp_path)
    assert [r.image.path for r in records] == ["pictures/image/4.jpg"]


def test_cut_document_is_one_reject_at_the_first_lost_entry(tmp_path: Path) -> None:
    write_annotations(tmp_path, [{"image_id": str(i), "caption": "A cup."} for i in (1, 2, 3)])
    path = tmp_path / "cc_sbu_align" / "filter_cap.json"
    text = path.read_text()
    path.write_text(text[: text.index('"image_id": "3"')])
    for i in (1, 2):
        jpeg(tmp_path / "cc_sbu_align" / "image" / f"{i}.jpg")
    records, rejects, _ = read(cc_adapter(tmp_path), tmp_path, tmp_path)
    assert [r.record_id for r in records] == ["1", "2"]
    assert [(r.row, r.reason) for r in rejects] == [(2, "file_unreadable")]


# ---------------------------------------------------------------------------------------- demo


def test_demo_every_entry_accounted_for(tmp_path: Path) -> None:
    root = tmp_path / "src"
    expected: list[dict[str, Any]] = []
    counts = write_cc_sbu_align(_Run(root, 0), 1, True, expected)
    assert counts == {"cc_sbu_align/train": CC_SBU_IMAGES + 1}
    records, rejects, _ = read(cc_adapter(root), root, tmp_path)
    document = json.loads((root / "cc_sbu_align" / "filter_cap.json").read_text())  # tiny
    n_entries = len(document["annotations"])
    positions = sorted([r.provenance.row for r in records] + [r.row for r in rejects])
    assert positions == list(range(n_entries))
    assert len(records) == CC_SBU_IMAGES + 1
    assert any(r.record_id.endswith("-1") for r in records)  # the duplicated image id
    got = [
        {"source": r.source, "file": r.file, "line": r.line, "row": r.row, "reason": r.reason}
        for r in rejects
    ]
    assert got == expected
    assert {e["reason"] for e in expected} >= {"image_missing", "caption_empty", "duplicate_record"}
    clean = tmp_path / "clean"
    write_cc_sbu_align(_Run(clean, 0), 1, False, [])
    good, none, _ = read(cc_adapter(clean), clean, tmp_path / "c")
    assert none == [] and good == records
