"""The per-process cache of loaded refs files (:class:`RefsCache`): a refs file's split
tasks in one process load it once; a file changed on disk (content, size, mtime, or
replaced by another file) is loaded again, and a file that cannot be loaded is not
cached."""

from __future__ import annotations

import os
import pickle
import time
from pathlib import Path

import pytest

from tio_data.adapters import refcoco
from tio_data.adapters.refcoco import RefsCache, RefsUnreadableError


def _write(path: Path, refs: list[dict[str, object]], age_s: float = 60.0) -> None:
    """Write ``refs`` with an mtime ``age_s`` in the past (a file just written is "racy":
    not cached, see test_a_file_just_written_is_not_cached)."""
    path.write_bytes(pickle.dumps(refs, protocol=2))
    past = time.time_ns() - int(age_s * 1e9)
    os.utime(path, ns=(past, past))


@pytest.fixture
def loads(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """How many times the unpickler ran."""
    calls: list[int] = []
    real = refcoco._load_open_refs

    def counting(fh):  # type: ignore[no-untyped-def]
        calls.append(1)
        return real(fh)

    monkeypatch.setattr(refcoco, "_load_open_refs", counting)
    return calls


def test_a_file_is_loaded_once_until_dropped(tmp_path: Path, loads: list[int]) -> None:
    path = tmp_path / "refs(unc).p"
    _write(path, [{"ref_id": 1, "split": "train"}])
    cache = RefsCache()
    first = cache.load(path)
    assert cache.load(path) is first
    assert len(loads) == 1
    cache.drop()
    again = cache.load(path)
    assert again == first and again is not first
    assert len(loads) == 2


def test_a_changed_file_is_loaded_again(tmp_path: Path, loads: list[int]) -> None:
    path = tmp_path / "refs(unc).p"
    _write(path, [{"ref_id": 1, "split": "train"}])
    cache = RefsCache()
    assert cache.load(path) == [{"ref_id": 1, "split": "train"}]
    st = path.stat()
    _write(path, [{"ref_id": 2, "split": "train"}], age_s=59.0)  # same size, new content
    assert path.stat().st_size == st.st_size
    assert cache.load(path) == [{"ref_id": 2, "split": "train"}]
    # replaced by another file of the same size and mtime: another inode
    other = tmp_path / "other.p"
    _write(other, [{"ref_id": 3, "split": "train"}])
    now = path.stat()
    os.utime(other, ns=(now.st_atime_ns, now.st_mtime_ns))
    os.replace(other, path)
    assert cache.load(path) == [{"ref_id": 3, "split": "train"}]
    assert len(loads) == 3


def test_another_path_replaces_the_entry(tmp_path: Path, loads: list[int]) -> None:
    a, b = tmp_path / "a.p", tmp_path / "b.p"
    _write(a, [{"ref_id": 1}])
    _write(b, [{"ref_id": 2}])
    cache = RefsCache()
    assert cache.load(a) == [{"ref_id": 1}]
    assert cache.load(b) == [{"ref_id": 2}]
    assert cache.load(a) == [{"ref_id": 1}]  # one entry: a was evicted by b
    assert len(loads) == 3


def test_an_unreadable_file_is_not_cached(tmp_path: Path) -> None:
    path = tmp_path / "refs(unc).p"
    path.write_bytes(b"\x80\x02}.")  # a dict, not a list
    cache = RefsCache()
    for _ in range(2):
        with pytest.raises(RefsUnreadableError, match="not a list"):
            cache.load(path)
    _write(path, [{"ref_id": 1}])
    assert cache.load(path) == [{"ref_id": 1}]
    with pytest.raises(RefsUnreadableError, match="cannot be opened"):
        cache.load(tmp_path / "missing.p")


def test_a_file_just_written_is_not_cached(tmp_path: Path, loads: list[int]) -> None:
    """Its mtime may not move at a second write within the clock's granularity."""
    path = tmp_path / "refs(unc).p"
    path.write_bytes(pickle.dumps([{"ref_id": 1}], protocol=2))
    cache = RefsCache()
    cache.load(path)
    cache.load(path)
    assert len(loads) == 2
