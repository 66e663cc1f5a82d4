"""The demo sources packed as the official downloads (COCO's image zips, the refer zips,
VisDial's zips, the raw GuessWhat?! and OpenImages files, the InViG and LLaVA hub repos,
the OpenImages images as bucket objects), and a catalog file (``--catalog``) that points
every entry at the local servers: what the fetch tests serve."""

from __future__ import annotations

import hashlib
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import yaml

ZIP_TIME = (2020, 1, 1, 0, 0, 0)  # members dated alike: the same tree packs to the same bytes

# entry id -> (the demo folder or file packed, the folder of the tree its names start at)
ZIPS: dict[str, tuple[str, str]] = {
    "coco/train2014.zip": ("coco/train2014", "coco"),
    "coco/val2014.zip": ("coco/val2014", "coco"),
    "coco/train2017.zip": ("coco/train2017", "coco"),
    "refcoco/refcoco.zip": ("refcoco/refcoco", "refcoco"),
    "refcoco/refcoco+.zip": ("refcoco/refcoco+", "refcoco"),
    "refcoco/refcocog.zip": ("refcoco/refcocog", "refcoco"),
    "visdial/visdial_1.0_train.zip": ("visdial/visdial_1.0_train.json", "visdial"),
    "visdial/visdial_1.0_val.zip": ("visdial/visdial_1.0_val.json", "visdial"),
    "visdial/visdial_1.0_test.zip": ("visdial/visdial_1.0_test.json", "visdial"),
    "visdial/VisualDialog_val2018.zip": ("visdial/images/VisualDialog_val2018", "visdial/images"),
    "visdial/VisualDialog_test2018.zip": (
        "visdial/images/VisualDialog_test2018",
        "visdial/images",
    ),
}
RAW = (
    "guesswhat/guesswhat.train.jsonl.gz",
    "guesswhat/guesswhat.valid.jsonl.gz",
    "guesswhat/guesswhat.test.jsonl.gz",
    "openimages/oidv6-train-annotations-bbox.csv",
    "openimages/validation-annotations-bbox.csv",
    "openimages/test-annotations-bbox.csv",
    "openimages/class-descriptions-boxable.csv",
)
LLAVA = {
    "llava/llava_instruct_150k.json": "llava_instruct_150k.json",
    "llava/conversation_58k.json": "conversation_58k.json",
    "llava/complex_reasoning_77k.json": "complex_reasoning_77k.json",
    "llava/detail_23k.json": "detail_23k.json",
}
LLAVA_REVISION = "9923e2a62815b77116265bc0b8271383d42100fd"  # the catalog's pin


@dataclass
class Packed:
    files: dict[str, bytes] = field(default_factory=dict)  # entry id -> the published bytes
    invig: dict[str, bytes] = field(default_factory=dict)  # hub repo path -> bytes
    llava: dict[str, bytes] = field(default_factory=dict)
    images: dict[str, bytes] = field(default_factory=dict)  # bucket key -> bytes


def zip_of(root: Path, packed: str, base: str) -> bytes:
    """``root/packed`` (a file or a folder) as a zip whose names start below ``base``."""
    import io

    buf = io.BytesIO()
    source = root / packed
    paths = [source] if source.is_file() else sorted(p for p in source.rglob("*") if p.is_file())
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in paths:
            info = zipfile.ZipInfo(path.relative_to(root / base).as_posix(), ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, path.read_bytes())
    return buf.getvalue()


def pack_demo(demo: Path) -> Packed:
    out = Packed()
    for entry, (packed, base) in ZIPS.items():
        out.files[entry] = zip_of(demo, packed, base)
    for rel in RAW:
        out.files[rel] = (demo / rel).read_bytes()
    for path in sorted((demo / "invig" / "data").glob("*.parquet")):
        out.invig[f"data/{path.name}"] = path.read_bytes()
    for entry, name in LLAVA.items():
        out.llava[name] = (demo / entry).read_bytes()
    for path in sorted((demo / "openimages").glob("*/*.jpg")):
        out.images[f"{path.parent.name}/{path.name}"] = path.read_bytes()
    return out


def catalog_file(
    path: Path,
    urls: dict[str, list[str]],
    packed: Packed,
    *,
    invig_revision: str,
    published: bool = True,
) -> Path:
    """A ``--catalog`` file: every packed entry at ``urls[entry]`` with its size and
    sha256 (``published``; else none, as for most real files), the hub entries at the
    stand-in's commits, the RefCOCO family in its official layout (the demo's)."""
    entries: list[dict[str, object]] = []
    for entry, data in packed.files.items():
        digest = hashlib.sha256(data).hexdigest()
        entries.append(
            {
                "id": entry,
                "origin": {"type": "http", "urls": urls[entry]},
                "bytes": len(data) if published else None,
                "approx_bytes": None,
                "sha256": digest if published else None,
                "md5": None,
            }
        )
    entries.append(
        {
            "id": "invig/hub",
            "origin": {
                "type": "hub",
                "repo": "jxu124/invig",
                "revision": invig_revision,
                "files": "data/*.parquet",
            },
        }
    )
    for entry, name in LLAVA.items():
        data = packed.llava[name]
        entries.append(
            {
                "id": entry,
                "bytes": len(data),
                "approx_bytes": None,
                "sha256": hashlib.sha256(data).hexdigest(),
            }
        )
    sources = {
        name: {"default_layout": "official"} for name in ("refcoco", "refcocoplus", "refcocog")
    }
    path.write_text(yaml.safe_dump({"version": 1, "sources": sources, "entries": entries}))
    return path
