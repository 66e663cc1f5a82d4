"""The shard writer writes exactly the bytes Python's tarfile writes (GNU format, fixed
headers), with its own faster header and one write and one hash update per chunk of
members (small members gathered, a large one written whole)."""

from __future__ import annotations

import hashlib
import io
import random
import string
import tarfile
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tio_data.io.shard_writer import _CHUNK, TAR_MTIME, ShardWriter, _header, _tarfile_header

KEY_CHARS = string.ascii_letters + string.digits + "_-"


@given(
    st.text(alphabet=KEY_CHARS + ".", min_size=1, max_size=140),
    st.one_of(st.integers(0, 4096), st.integers(0, 8**11 + 5)),
)
def test_the_fast_header_is_tarfiles(name: str, size: int) -> None:
    assert _header(name, size) == _tarfile_header(name, size)


def test_a_non_ascii_name_takes_tarfiles_path() -> None:
    assert _header("caf\u00e9.json", 10) == _tarfile_header("caf\u00e9.json", 10)


def _tarfile_bytes(samples: list[tuple[str, dict[str, bytes]]]) -> bytes:
    buf = io.BytesIO()
    with tarfile.TarFile(fileobj=buf, mode="w", format=tarfile.GNU_FORMAT) as t:
        for key, files in samples:
            for ext in ("jpg", "json"):
                info = tarfile.TarInfo(f"{key}.{ext}")
                info.size, info.mtime, info.mode = len(files[ext]), TAR_MTIME, 0o644
                info.uid = info.gid = 0
                info.uname = info.gname = ""
                t.addfile(info, io.BytesIO(files[ext]))
    return buf.getvalue()


@pytest.mark.parametrize(
    ("n", "jpg_bytes"),
    [
        (0, (0, 0)),  # an empty shard: the end-of-archive blocks alone
        (60, (0, 3000)),  # thumbnails: the shard is less than one chunk
        (900, (0, 6000)),  # several chunks of small members
        (5, (_CHUNK - 600, 2 * _CHUNK + 700)),  # members larger than a chunk
    ],
)
def test_a_shard_is_byte_identical_to_tarfiles(
    tmp_path: Path, n: int, jpg_bytes: tuple[int, int]
) -> None:
    rng = random.Random(n)
    samples = [
        (
            "".join(rng.choice(KEY_CHARS) for _ in range(rng.randint(1, 130))) + str(i),
            {
                "jpg": rng.randbytes(rng.randint(*jpg_bytes)),
                "json": rng.randbytes(rng.randint(0, 700)),
            },
        )
        for i in range(n)
    ]
    with ShardWriter(tmp_path / "a.tar") as w:
        for key, files in samples:
            w.add(key, files)
    data = (tmp_path / "a.tar").read_bytes()
    assert data == _tarfile_bytes(samples)
    assert w.items == len(samples) and w.bytes == len(data)
    assert w.sha256 == hashlib.sha256(data).hexdigest()
