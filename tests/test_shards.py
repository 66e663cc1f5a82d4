"""The shard writer writes exactly the bytes Python's tarfile writes (GNU format, fixed
headers), with its own faster header and one write per member."""

from __future__ import annotations

import io
import random
import string
import tarfile
from pathlib import Path

from hypothesis import given
from hypothesis import strategies as st

from tio_data.io.shard_writer import TAR_MTIME, ShardWriter, _header, _tarfile_header

KEY_CHARS = string.ascii_letters + string.digits + "_-"


@given(
    st.text(alphabet=KEY_CHARS + ".", min_size=1, max_size=140),
    st.one_of(st.integers(0, 4096), st.integers(0, 8**11 + 5)),
)
def test_the_fast_header_is_tarfiles(name: str, size: int) -> None:
    assert _header(name, size) == _tarfile_header(name, size)


def test_a_non_ascii_name_takes_tarfiles_path() -> None:
    assert _header("caf\u00e9.json", 10) == _tarfile_header("caf\u00e9.json", 10)


def test_a_shard_is_byte_identical_to_tarfiles(tmp_path: Path) -> None:
    rng = random.Random(0)
    samples = [
        (
            "".join(rng.choice(KEY_CHARS) for _ in range(rng.randint(1, 130))) + str(i),
            {
                "jpg": rng.randbytes(rng.randint(0, 3000)),
                "json": rng.randbytes(rng.randint(0, 700)),
            },
        )
        for i in range(60)
    ]
    with ShardWriter(tmp_path / "a.tar") as w:
        for key, files in samples:
            w.add(key, files)
    buf = io.BytesIO()
    with tarfile.TarFile(fileobj=buf, mode="w", format=tarfile.GNU_FORMAT) as t:
        for key, files in samples:
            for ext in ("jpg", "json"):
                info = tarfile.TarInfo(f"{key}.{ext}")
                info.size, info.mtime, info.mode = len(files[ext]), TAR_MTIME, 0o644
                info.uid = info.gid = 0
                info.uname = info.gname = ""
                t.addfile(info, io.BytesIO(files[ext]))
    data = (tmp_path / "a.tar").read_bytes()
    assert data == buf.getvalue()
    assert w.items == len(samples) and w.bytes == len(data)
    import hashlib

    assert w.sha256 == hashlib.sha256(data).hexdigest()
