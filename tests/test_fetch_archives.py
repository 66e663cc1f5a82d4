"""tio_data.sources.transfer.archives: hostile zips and tars are refused with nothing left
in the target; a good archive is extracted once (a marker), into folders it shares."""

from __future__ import annotations

import io
import os
import tarfile
import zipfile
from pathlib import Path

import pytest

from tio_data.sources.transfer.archives import (
    ArchiveError,
    ExtractLimits,
    extract,
    is_extracted,
)


def make_zip(path: Path, members: dict[str, bytes], *, symlinks: dict[str, str] | None = None):
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
        for name, target in (symlinks or {}).items():
            info = zipfile.ZipInfo(name)
            info.external_attr = (0o120777 << 16) | 0x20
            zf.writestr(info, target)
    return path


def make_tar(path: Path, members: list[tarfile.TarInfo], data: dict[str, bytes] | None = None):
    with tarfile.open(path, "w:gz") as tf:
        for info in members:
            payload = (data or {}).get(info.name)
            if payload is not None:
                info.size = len(payload)
                tf.addfile(info, io.BytesIO(payload))
            else:
                tf.addfile(info)
    return path


def tar_info(name: str, kind: bytes = tarfile.REGTYPE, link: str = "") -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type, info.linkname = kind, link
    return info


def listing(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def test_a_zip_is_extracted_once_and_marked(tmp_path: Path):
    archive = make_zip(
        tmp_path / "train2014.zip", {"train2014/a.jpg": b"a", "train2014/b.jpg": b"b"}
    )
    target = tmp_path / "coco"
    got = extract(archive, target, archive_sha256="abc")
    assert (target / "train2014" / "a.jpg").read_bytes() == b"a"
    assert (got.members, got.bytes, got.top_level, got.skipped) == (2, 2, ("train2014",), False)
    assert is_extracted("train2014.zip", target, size=archive.stat().st_size, sha256="abc")
    assert not is_extracted("train2014.zip", target, sha256="other")
    (target / "train2014" / "a.jpg").write_bytes(b"edited")
    assert extract(archive, target, archive_sha256="abc").skipped  # the marker: a no-op
    assert (target / "train2014" / "a.jpg").read_bytes() == b"edited"
    assert not any(p.name.endswith(".extracting") for p in target.iterdir())


def test_two_archives_fill_one_folder(tmp_path: Path):
    a = make_zip(tmp_path / "a.zip", {"annotations/instances_train2014.json": b"1"})
    b = make_zip(tmp_path / "b.zip", {"annotations/instances_train2017.json": b"2"})
    target = tmp_path / "coco"
    extract(a, target)
    extract(b, target)
    assert sorted(p.name for p in (target / "annotations").iterdir()) == [
        "instances_train2014.json",
        "instances_train2017.json",
    ]


def test_a_killed_extraction_is_redone_from_the_start(tmp_path: Path):
    archive = make_zip(tmp_path / "x.zip", {"x/a": b"a"})
    target = tmp_path / "t"
    (target / ".x.zip.extracting" / "x").mkdir(parents=True)
    (target / ".x.zip.extracting" / "x" / "junk").write_bytes(b"left by a kill")
    extract(archive, target)
    assert listing(target) == [".x.zip.extracted.json", "x", "x/a"]


@pytest.mark.parametrize(
    "name", ["../evil.txt", "a/../../evil.txt", "/etc/evil.txt", "C:/evil.txt", "..\\evil.txt"]
)
def test_zip_slip_is_refused(tmp_path: Path, name: str):
    archive = make_zip(tmp_path / "slip.zip", {"ok/a": b"a", name: b"evil"})
    target = tmp_path / "t"
    with pytest.raises(ArchiveError, match=r"slip\.zip: member"):
        extract(archive, target)
    assert listing(target) == []
    assert not (tmp_path / "evil.txt").exists()


def test_a_zip_symlink_out_is_refused(tmp_path: Path):
    archive = make_zip(tmp_path / "l.zip", {"a": b"a"}, symlinks={"out": "../../etc"})
    with pytest.raises(ArchiveError, match="points outside"):
        extract(archive, tmp_path / "t")
    assert listing(tmp_path / "t") == []


def test_a_tar_symlink_out_is_refused(tmp_path: Path):
    archive = make_tar(tmp_path / "l.tar.gz", [tar_info("d/link", tarfile.SYMTYPE, "../../x")])
    with pytest.raises(ArchiveError, match="points outside"):
        extract(archive, tmp_path / "t")
    assert listing(tmp_path / "t") == []


def test_a_file_written_through_a_planted_link_is_refused(tmp_path: Path):
    """A link out followed by a file through it: refused at the link, nothing written
    outside (the resolved parent of every write is checked too)."""
    outside = tmp_path / "outside"
    outside.mkdir()
    members = [tar_info("link", tarfile.SYMTYPE, "../outside"), tar_info("link/f")]
    archive = make_tar(tmp_path / "p.tar.gz", members, {"link/f": b"x"})
    with pytest.raises(ArchiveError):
        extract(archive, tmp_path / "t")
    assert list(outside.iterdir()) == []


def test_a_link_inside_is_kept(tmp_path: Path):
    members = [
        tar_info("d/f"),
        tar_info("d/alias", tarfile.SYMTYPE, "f"),
        tar_info("d/hard", tarfile.LNKTYPE, "d/f"),
    ]
    archive = make_tar(tmp_path / "ok.tar.gz", members, {"d/f": b"data"})
    extract(archive, tmp_path / "t")
    assert (tmp_path / "t" / "d" / "alias").read_bytes() == b"data"
    assert os.readlink(tmp_path / "t" / "d" / "alias") == "f"
    assert (tmp_path / "t" / "d" / "hard").read_bytes() == b"data"


@pytest.mark.parametrize("kind", [tarfile.CHRTYPE, tarfile.BLKTYPE, tarfile.FIFOTYPE])
def test_devices_and_fifos_are_refused(tmp_path: Path, kind: bytes):
    archive = make_tar(tmp_path / "dev.tar.gz", [tar_info("dev/null", kind)])
    with pytest.raises(ArchiveError, match="special file"):
        extract(archive, tmp_path / "t")


def test_an_absolute_tar_member_is_refused(tmp_path: Path):
    archive = make_tar(tmp_path / "abs.tar.gz", [tar_info("/tmp/x")], {"/tmp/x": b"x"})
    with pytest.raises(ArchiveError, match="absolute path"):
        extract(archive, tmp_path / "t")


def test_a_zip_bomb_is_refused_by_its_ratio(tmp_path: Path):
    archive = make_zip(tmp_path / "bomb.zip", {"zeros.bin": bytes(20 << 20)})
    assert archive.stat().st_size < 100_000
    with pytest.raises(ArchiveError, match="zip bomb"):
        extract(archive, tmp_path / "t")
    assert listing(tmp_path / "t") == []


def test_a_tar_bomb_is_refused_while_it_expands(tmp_path: Path):
    """A tar's declared sizes say nothing about the gzip ratio: counted as written."""
    archive = make_tar(tmp_path / "bomb.tar.gz", [tar_info("z")], {"z": bytes(20 << 20)})
    with pytest.raises(ArchiveError, match="zip bomb"):
        extract(archive, tmp_path / "t")
    assert listing(tmp_path / "t") == []


def test_the_total_size_cap(tmp_path: Path):
    archive = make_zip(tmp_path / "big.zip", {"a": os.urandom(5000), "b": os.urandom(5000)})
    with pytest.raises(ArchiveError, match="more than 8000 bytes"):
        extract(archive, tmp_path / "t", limits=ExtractLimits(max_total_bytes=8000))


def test_not_an_archive(tmp_path: Path):
    path = tmp_path / "x.zip"
    path.write_bytes(b"not a zip at all")
    with pytest.raises(ArchiveError, match="neither a zip nor a tar"):
        extract(path, tmp_path / "t")
