"""The tools that run on a finished build, attacked with a build folder edited by hand.

One build of the demo sources per module; each case copies the folder, tampers with it
as an attacker would (the manifest, a shard's members, the files beside a shard), and
runs the real CLI in a subprocess: ``validate`` must name the problem (the shard, the
sample key) and exit 1; ``export``, ``inspect`` and ``summary`` must refuse with one
``error:`` line and exit 2. Never a traceback, never a read outside the folder (a file
outside holds a marker that must not reach any output), peak RSS under 1 GB.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import tarfile
from collections.abc import Callable
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from cli_runs import MAX_RSS_MIB, run
from PIL import Image

from tio_data.errors import TioDataError

pytestmark = pytest.mark.slow  # builds, runs or servers: not in scripts/test.sh --quick

REPO = Path(__file__).resolve().parents[1]
TIMEOUT = 120
TRAIN = "train-000000.tar"
MARKER = "TIO-TAMPER-SECRET-91c3"
Member = tuple[tarfile.TarInfo, bytes]

needs_fifo = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="os.mkfifo unavailable")


def cli(*args: str | Path, timeout: float = TIMEOUT) -> subprocess.CompletedProcess[str]:
    """The real CLI: no traceback, no byte of the marker beside the build, under 1 GB."""
    result = run(*map(str, args), timeout=timeout, env={**os.environ, "PYTHONPATH": str(REPO)})
    proc = result.proc
    assert MARKER not in proc.stdout + proc.stderr
    assert result.max_rss_mib < MAX_RSS_MIB, f"a tool's peak RSS was {result.max_rss_mib:.0f} MiB"
    return proc


def refused(proc: subprocess.CompletedProcess[str]) -> str:
    """The one error line of an exit-2 refusal."""
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-2000:], proc.stderr[-2000:])
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), proc.stderr[-2000:]
    return lines[0]


def invalid(proc: subprocess.CompletedProcess[str]) -> str:
    assert proc.returncode == 1, (proc.returncode, proc.stdout[-2000:], proc.stderr[-2000:])
    return proc.stderr


@pytest.fixture(scope="module")
def build(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("tampered")
    recipe = tmp / "ivg.yaml"
    recipe.write_text((REPO / "recipes" / "ivg.yaml").read_text())
    out = tmp / "out"
    proc = cli(
        "build", "--recipe", recipe, "--sources", demo_sources, "--out", out, "--no-progress"
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert cli("validate", out).returncode == 0
    return out


@pytest.fixture
def copy(build: Path, tmp_path: Path) -> Path:
    out = tmp_path / "out"
    shutil.copytree(build, out, symlinks=True)
    (tmp_path / "secret.txt").write_text(MARKER)
    return out


# --------------------------------------------------------------------------- tampering


def manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


def write_manifest(out: Path, m: dict) -> None:
    (out / "manifest.json").write_text(json.dumps(m, indent=1))


def shard_entry(m: dict, name: str = TRAIN) -> dict:
    return next(e for e in m["shards"] if e["name"] == name)


def members(path: Path) -> list[Member]:
    with tarfile.open(path) as tar:
        return [(m, tar.extractfile(m).read()) for m in tar]  # type: ignore[union-attr]


def write_members(out: Path, items: list[Member], name: str = TRAIN) -> None:
    """Rewrite the shard with ``items`` and make the manifest agree with its new bytes,
    so that only the structural checks can catch the edit (not the hash)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for info, data in items:
            info.size = len(data) if info.isreg() else 0
            tar.addfile(info, io.BytesIO(data) if info.isreg() else None)
    rehash(out, name, buf.getvalue())


def rehash(out: Path, name: str, data: bytes) -> None:
    import hashlib

    (out / name).write_bytes(data)
    m = manifest(out)
    shard_entry(m, name).update(bytes=len(data), sha256=hashlib.sha256(data).hexdigest())
    write_manifest(out, m)


def edit_sample(out: Path, change: Callable[[dict, bytes], tuple[dict, bytes]]) -> str:
    """Change the first sample of the train shard (its JSON and image); its key."""
    items = members(out / TRAIN)
    (jpg_info, jpg), (json_info, raw) = items[0], items[1]
    sample, new_jpg = change(json.loads(raw), jpg)
    items[0] = (jpg_info, new_jpg)
    items[1] = (json_info, json.dumps(sample).encode())
    write_members(out, items)
    return sample["key"]


def first_key(out: Path) -> str:
    return members(out / TRAIN)[0][0].name.partition(".")[0]


def jpeg(size: tuple[int, int] = (64, 48), mode: str = "RGB", **save: object) -> bytes:
    buf = io.BytesIO()
    Image.new(mode, size, 128 if mode == "L" else (200, 100, 50, 0)[: len(mode)]).save(
        buf, "JPEG", **save
    )
    return buf.getvalue()


def bomb_jpeg(width: int, height: int) -> bytes:
    """A few hundred bytes of JPEG whose frame header says ``width`` x ``height``."""
    data = bytearray(jpeg((16, 16)))
    sof = data.index(b"\xff\xc0")
    data[sof + 5 : sof + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return bytes(data)


def run_tools(out: Path, tmp: Path) -> dict[str, subprocess.CompletedProcess[str]]:
    procs = {
        "validate": cli("validate", out),
        "export": cli(
            "export", out, "--box-format", "qwen-vl", "--out", tmp / "exp", "--no-progress"
        ),
        "inspect": cli("inspect", out, "--html", tmp / "report.html"),
        "summary": cli("summary", out),
    }
    return procs


# --------------------------------------------------------------------------- the manifest


def _not_json(out: Path) -> None:
    (out / "manifest.json").write_text("{not json")


def _wrong_type(out: Path) -> None:
    m = manifest(out)
    shard_entry(m)["samples"] = "many"
    write_manifest(out, m)


def _huge_number(out: Path) -> None:
    text = (out / "manifest.json").read_text()
    (out / "manifest.json").write_text(text.replace('"samples": ', '"samples": 1' + "0" * 5000, 1))


def _lone_surrogate(out: Path) -> None:
    m = manifest(out)
    m["recipe"]["name"] = "ivg\ud800"
    (out / "manifest.json").write_text(json.dumps(m))  # ensure_ascii: the \ud800 escape


def _dotdot_name(out: Path) -> None:
    m = manifest(out)
    shard_entry(m)["name"] = "../secret.txt"
    write_manifest(out, m)


def _absolute_name(out: Path) -> None:
    m = manifest(out)
    shard_entry(m)["name"] = str(out.parent / "secret.txt")
    write_manifest(out, m)


def _manifest_fifo(out: Path) -> None:
    (out / "manifest.json").unlink()
    os.mkfifo(out / "manifest.json")


def _manifest_symlink(out: Path) -> None:
    shutil.copy(out / "manifest.json", out.parent / "manifest-outside.json")
    (out / "manifest.json").unlink()
    (out / "manifest.json").symlink_to(out.parent / "manifest-outside.json")


MANIFEST_CASES = {
    "not_json": (_not_json, "not valid JSON"),
    "wrong_type": (_wrong_type, "shards.1.samples"),
    "huge_number": (_huge_number, "not valid JSON"),
    "lone_surrogate": (_lone_surrogate, "lone surrogate in recipe.name"),
    "dotdot_shard_name": (_dotdot_name, "is not a plain file name"),
    "absolute_shard_name": (_absolute_name, "is not a plain file name"),
    "manifest_fifo": (_manifest_fifo, "not a regular file of the build (a FIFO)"),
    "manifest_symlink": (_manifest_symlink, "not a regular file of the build (a symlink)"),
}


@pytest.mark.parametrize("case", sorted(MANIFEST_CASES))
def test_tampered_manifest_is_refused_by_every_tool(copy: Path, tmp_path: Path, case: str) -> None:
    if "fifo" in case and not hasattr(os, "mkfifo"):
        pytest.skip("os.mkfifo unavailable")
    tamper, expected = MANIFEST_CASES[case]
    tamper(copy)
    procs = run_tools(copy, tmp_path)
    assert "manifest.json: " in invalid(procs["validate"])
    assert expected in procs["validate"].stderr
    for tool in ("export", "inspect", "summary"):
        assert expected in refused(procs[tool]), tool
    assert not (tmp_path / "exp" / "manifest.json").exists()
    assert not (tmp_path / "report.html").exists()


# --------------------------------------------------------------------------- the shard file


def _shard_symlink(out: Path) -> None:
    shutil.copy(out / TRAIN, out.parent / "outside.tar")
    (out / TRAIN).unlink()
    (out / TRAIN).symlink_to(out.parent / "outside.tar")


def _shard_fifo(out: Path) -> None:
    (out / TRAIN).unlink()
    os.mkfifo(out / TRAIN)


def _shard_directory(out: Path) -> None:
    (out / TRAIN).unlink()
    (out / TRAIN).mkdir()


def _parquet_fifo(out: Path) -> None:
    (out / "train-000000.parquet").unlink()
    os.mkfifo(out / "train-000000.parquet")


SHARD_FILE_CASES = {
    "symlink": (_shard_symlink, TRAIN, "a symlink"),
    "fifo": (_shard_fifo, TRAIN, "a FIFO"),
    "directory": (_shard_directory, TRAIN, "a directory"),
    "parquet_fifo": (_parquet_fifo, "train-000000.parquet", "a FIFO"),
}


@pytest.mark.parametrize("case", sorted(SHARD_FILE_CASES))
def test_shard_file_that_is_not_a_regular_file(copy: Path, tmp_path: Path, case: str) -> None:
    if "fifo" in case and not hasattr(os, "mkfifo"):
        pytest.skip("os.mkfifo unavailable")
    tamper, name, what = SHARD_FILE_CASES[case]
    tamper(copy)
    procs = run_tools(copy, tmp_path)
    stderr = invalid(procs["validate"])
    assert any(line.startswith(f"✗ {name}") and what in line for line in stderr.splitlines())
    assert name in refused(procs["export"]) and what in procs["export"].stderr
    assert what in refused(procs["inspect"])
    assert procs["summary"].returncode == 0  # it reads the manifest alone


# --------------------------------------------------------------------------- shard members


def _rename_member(items: list[Member]) -> tuple[list[Member], str]:
    info = items[1][0]
    key = info.name.partition(".")[0]
    info.name = f"{key}.txt"
    return items, f"{TRAIN}: unexpected member '{key}.txt' is not named"


def _duplicate_member(items: list[Member]) -> tuple[list[Member], str]:
    key = items[1][0].name.partition(".")[0]
    dup = tarfile.TarInfo(items[1][0].name)
    return [items[0], items[1], (dup, items[1][1]), *items[2:]], f"{TRAIN}:{key}: member"


def _dotdot_member(items: list[Member]) -> tuple[list[Member], str]:
    items[1][0].name = "../" + items[1][0].name
    return items, "is not named {key}.jpg or {key}.json"


def _absolute_member(items: list[Member]) -> tuple[list[Member], str]:
    items[1][0].name = "/tmp/" + items[1][0].name
    return items, "is not named {key}.jpg or {key}.json"


def _symlink_member(items: list[Member]) -> tuple[list[Member], str]:
    link = tarfile.TarInfo(items[1][0].name)
    link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
    return [items[0], (link, b""), *items[2:]], "is a symlink"


def _hardlink_member(items: list[Member]) -> tuple[list[Member], str]:
    link = tarfile.TarInfo(items[1][0].name)
    link.type, link.linkname = tarfile.LNKTYPE, items[0][0].name
    return [items[0], (link, b""), *items[2:]], "is a hardlink"


MEMBER_CASES = {
    "renamed": _rename_member,
    "duplicated": _duplicate_member,
    "dotdot_name": _dotdot_member,
    "absolute_name": _absolute_member,
    "symlink": _symlink_member,
    "hardlink": _hardlink_member,
}


@pytest.mark.parametrize("case", sorted(MEMBER_CASES))
def test_shard_member_edited_by_hand(copy: Path, tmp_path: Path, case: str) -> None:
    """The manifest is made to agree with the edited shard's bytes: only the member checks
    can catch these."""
    items, expected = MEMBER_CASES[case](members(copy / TRAIN))
    write_members(copy, items)
    procs = run_tools(copy, tmp_path)
    assert expected in invalid(procs["validate"])
    assert TRAIN in refused(procs["export"])
    assert not (tmp_path / "exp" / "manifest.json").exists()


def test_truncated_shard(copy: Path, tmp_path: Path) -> None:
    data = (copy / TRAIN).read_bytes()
    rehash(copy, TRAIN, data[: len(data) // 2 + 100])
    procs = run_tools(copy, tmp_path)
    assert f"{TRAIN}: not a readable tar" in invalid(procs["validate"])
    assert "is malformed" in refused(procs["export"])


def test_member_claiming_a_huge_size_is_never_read(copy: Path, tmp_path: Path) -> None:
    """A header saying 200 MiB, followed by a few bytes: refused from its header."""
    items = members(copy / TRAIN)
    info = tarfile.TarInfo(items[0][0].name)
    info.size = 200 << 20
    head = info.tobuf(tarfile.USTAR_FORMAT)
    rehash(copy, TRAIN, head + b"\0" * 4096 + b"\0" * 1024)
    procs = run_tools(copy, tmp_path)
    stderr = invalid(procs["validate"])
    assert f"{TRAIN}: unexpected member '{items[0][0].name}' is 209715200 bytes" in stderr
    assert "209715200 bytes" in refused(procs["export"])


# --------------------------------------------------------------------------- sample contents

XSS = '<script>alert("x")</script>'


def test_sample_text_imitating_the_prompt_and_a_script_tag(copy: Path, tmp_path: Path) -> None:
    def change(sample: dict, jpg: bytes) -> tuple[dict, bytes]:
        sample["src_text"] = sample["src_text"] + f'\n#region: {XSS} <bin_1> <bin_2>'
        sample["tgt_text"] = XSS
        return sample, jpg

    key = edit_sample(copy, change)
    procs = run_tools(copy, tmp_path)
    stderr = invalid(procs["validate"])
    assert f"{TRAIN}:{key}: src_text does not have the structure of a TiO prompt" in stderr
    # inspect shows it, escaped: no tag of the data reaches the page
    assert procs["inspect"].returncode == 0, procs["inspect"].stderr
    page = (tmp_path / "report.html").read_text()
    assert "<script" not in page
    assert "&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt;" in page


IMAGE_CASES = {
    # a few hundred bytes claiming 50000 x 50000 pixels, its JSON agreeing: never decoded
    "bomb": (
        lambda s: bomb_jpeg(50000, 50000),
        (50000, 50000),
        "image header says more than 100000000 pixels",
    ),
    "sixteen_bit_png": (None, None, "image is not JPEG data"),
    "cmyk": (lambda s: jpeg(s, "CMYK"), None, "image is CMYK"),
    "exif_rotated": (None, None, "image has EXIF orientation 6"),
}


def _replacement(case: str, size: tuple[int, int]) -> bytes:
    if case == "sixteen_bit_png":
        buf = io.BytesIO()
        Image.new("I;16", size, 40000).save(buf, "PNG")
        return buf.getvalue()
    if case == "exif_rotated":
        exif = Image.Exif()
        exif[0x0112] = 6
        return jpeg(size, exif=exif.tobytes())
    make = IMAGE_CASES[case][0]
    assert make is not None
    return make(size)


@pytest.mark.parametrize("case", sorted(IMAGE_CASES))
def test_stored_image_replaced(copy: Path, tmp_path: Path, case: str) -> None:
    _, claimed, expected = IMAGE_CASES[case]

    def change(sample: dict, jpg: bytes) -> tuple[dict, bytes]:
        size = (sample["image"]["width"], sample["image"]["height"])
        if claimed is not None:
            sample["image"]["width"], sample["image"]["height"] = claimed
        return sample, _replacement(case, size)

    key = edit_sample(copy, change)
    procs = run_tools(copy, tmp_path)
    assert f"{TRAIN}:{key}: {expected}" in invalid(procs["validate"])
    if case == "bomb":
        assert "more than 100000000 pixels" in refused(procs["inspect"])


def test_loader_refuses_a_bomb_before_decoding(copy: Path) -> None:
    from tio_data.loaders import LoaderError, decode_sample

    sample = json.loads(members(copy / TRAIN)[1][1])
    sample["image"]["width"] = sample["image"]["height"] = 50000
    raw = json.dumps(sample).encode()
    item = {"__key__": sample["key"], "jpg": bomb_jpeg(50000, 50000), "json": raw}
    with pytest.raises(LoaderError, match="more than 100000000 pixels"):
        decode_sample(item)


# --------------------------------------------------------------------------- files beside a shard


def _parquet_disagrees(out: Path) -> str:
    path = out / "train-000000.parquet"
    table = pq.read_table(path)
    keys = table.column("key").to_pylist()
    keys[3] = "someone_else"
    import pyarrow as pa

    pq.write_table(table.set_column(0, "key", pa.array(keys, pa.string())), path)
    return "train-000000.parquet: 1 rows differ from the shard's samples in order; first: row 3"


def _parquet_wrong_types(out: Path) -> str:
    import pyarrow as pa

    path = out / "train-000000.parquet"
    n = pq.read_metadata(path).num_rows
    pq.write_table(pa.table({"key": list(range(n)), "task": [1.5] * n}), path)
    return "train-000000.parquet: columns ['key', 'task'] are not"


def _parquet_corrupt(out: Path) -> str:
    path = out / "train-000000.parquet"
    data = bytearray(path.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = b"\xff" * 64
    data[-12:-8] = b"\xff\xff\xff\x7f"  # the footer length: past the file
    path.write_bytes(bytes(data))
    return "train-000000.parquet: not a readable parquet file"


def _stats_disagrees(out: Path) -> str:
    path = out / "train-000000.stats.json"
    stats = json.loads(path.read_text())
    stats["samples"] += 1
    path.write_text(json.dumps(stats))
    return "train-000000.stats.json: says"


def _wids_outside(out: Path) -> str:
    path = out / "train.wids.json"
    index = json.loads(path.read_text())
    index["shardlist"][0]["url"] = "../secret.txt"
    path.write_text(json.dumps(index))
    return "train.wids.json: its shards are not the split's shards of the manifest"


def _rejects_huge_line(out: Path) -> str:
    path = out / "rejects.jsonl"
    lines = path.read_bytes()
    path.write_bytes(b'{"detail": "' + b"x" * (60 << 20) + b'"}\n' + lines)
    return "rejects.jsonl: line count differs"


BESIDE_CASES = {
    "parquet_disagrees": _parquet_disagrees,
    "parquet_wrong_types": _parquet_wrong_types,
    "parquet_corrupt": _parquet_corrupt,
    "stats_disagrees": _stats_disagrees,
    "wids_outside": _wids_outside,
}


@pytest.mark.parametrize("case", sorted(BESIDE_CASES))
def test_file_beside_a_shard_disagrees(copy: Path, tmp_path: Path, case: str) -> None:
    expected = BESIDE_CASES[case](copy)
    procs = run_tools(copy, tmp_path)
    assert expected in invalid(procs["validate"])
    if case.startswith("parquet") or case.startswith("stats"):
        assert "train-000000." in refused(procs["export"])
    if case.startswith("parquet"):
        assert refused(procs["inspect"])


def test_rejects_with_a_huge_line(copy: Path, tmp_path: Path) -> None:
    """60 MB on one line: counted and shown in bounded memory."""
    expected = _rejects_huge_line(copy)
    procs = run_tools(copy, tmp_path)
    assert expected in invalid(procs["validate"])
    assert "rejects.jsonl: a line of more than 65536 bytes" in refused(procs["inspect"])


def test_wids_index_pointing_outside_is_refused_by_the_loader(copy: Path) -> None:
    pytest.importorskip("wids")
    from tio_data.loaders import LoaderError, wids_dataset

    _wids_outside(copy)
    with pytest.raises(LoaderError, match=r"lists '\.\./secret\.txt', not a train shard"):
        wids_dataset(copy, "train")


def test_loaders_and_fiftyone_refuse_a_shard_name_leaving_the_folder(copy: Path) -> None:
    from tio_data.outputs.shard_reader import split_shards
    from tio_data.tools.fiftyone_dataset import _read_manifest

    _dotdot_name(copy)
    with pytest.raises(TioDataError, match="is not a plain file name"):
        split_shards(copy, "train")
    with pytest.raises(TioDataError, match="is not a plain file name"):
        _read_manifest(copy)


def test_fiftyone_refuses_a_shard_edited_by_hand(copy: Path, tmp_path: Path) -> None:
    """The shard's bytes are checked against the manifest before webdataset reads it."""
    from tio_data.tools.fiftyone_dataset import FiftyOneExportError, _read_manifest, read_build

    data = bytearray((copy / TRAIN).read_bytes())
    data[1000] ^= 1
    (copy / TRAIN).write_bytes(bytes(data))
    m = _read_manifest(copy)
    spill = tmp_path / "spill"
    spill.mkdir()
    with pytest.raises(FiftyOneExportError, match="sha256 differs"):
        read_build(copy, m, tmp_path / "media", spill, progress=False)
