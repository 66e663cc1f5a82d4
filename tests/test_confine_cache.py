"""``confine`` with a scan task's cache of resolved folders (``real_dirs``) resolves every
path as ``os.path.realpath`` does: symlinked folders and files, ``..``, ``.``, doubled
slashes, missing names, links that leave the root."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tio_data.io.safe_io import UnsafePathError, confine

_PARTS = ["a", "b", "link_a", "link_file", "outside", "sibling", "missing", "..", ".", "", "f.jpg"]
_PARTS += ["loop", "images_2"]


def _tree(root: Path) -> Path:
    """images/{a/f.jpg, a/b/f.jpg, link_a -> a, a/link_file -> b/f.jpg, outside -> /tmp's
    sibling, loop -> loop}."""
    images = root / "images"
    (images / "a" / "b").mkdir(parents=True)
    (images / "a" / "f.jpg").write_bytes(b"x")
    (images / "a" / "b" / "f.jpg").write_bytes(b"y")
    (root / "elsewhere").mkdir()
    (root / "elsewhere" / "f.jpg").write_bytes(b"z")
    os.symlink("a", images / "link_a")
    os.symlink("b/f.jpg", images / "a" / "link_file")
    os.symlink(root / "elsewhere", images / "outside")
    os.symlink("loop", images / "a" / "loop")
    (root / "images_2").mkdir()  # shares the root's name as a prefix: not under it
    (root / "images_2" / "f.jpg").write_bytes(b"w")
    os.symlink(root / "images_2", images / "sibling")
    return images


def _verdict(images: Path, relative: str, real_dirs: dict[tuple[str, str], str] | None) -> str:
    """confine's answer; without a cache, the roots resolved by confine itself."""
    try:
        return os.fspath(
            confine(images, relative, [images], real_dirs=real_dirs, roots_resolved=bool(real_dirs))
        )
    except UnsafePathError as err:
        return f"unsafe: {err}"


@settings(derandomize=True, deadline=None, max_examples=300)
@given(st.lists(st.lists(st.sampled_from(_PARTS), min_size=1, max_size=5), min_size=1, max_size=6))
def test_cached_folders_resolve_as_realpath(  # type: ignore[no-untyped-def]
    tmp_path_factory: pytest.TempPathFactory, paths
) -> None:
    images = _tree(tmp_path_factory.mktemp("tree"))
    cache: dict[tuple[str, str], str] = {}
    for parts in paths:  # one cache over several records, as in a scan task
        relative = "/".join(parts)
        assert _verdict(images, relative, cache) == _verdict(images, relative, None), relative
        if not relative.startswith("/"):  # (an absolute path is refused before resolving)
            assert _verdict(images, relative, None) == _pathlib_verdict(images, relative)


def _pathlib_verdict(images: Path, relative: str) -> str:
    """What confine answered before it compared strings: ``Path.is_relative_to``."""
    resolved = Path(os.path.realpath(images / relative))
    if resolved.is_relative_to(Path(os.path.realpath(images))):
        return os.fspath(resolved)
    return f"unsafe: {relative!r} resolves outside the sources root"


def test_a_link_to_outside_is_refused_with_the_cache(tmp_path: Path) -> None:
    images = _tree(tmp_path)
    cache: dict[tuple[str, str], str] = {}
    assert confine(images, "a/f.jpg", [images], real_dirs=cache) == images / "a" / "f.jpg"
    assert confine(images, "a/link_file", [images], real_dirs=cache) == images / "a/b/f.jpg"
    for relative in (
        "outside/f.jpg",
        "a/../../elsewhere/f.jpg",
        "link_a/../outside/f.jpg",
        "sibling/f.jpg",
        "../images_2/f.jpg",
    ):
        with pytest.raises(UnsafePathError):
            confine(images, relative, [images], real_dirs=cache)
    os.symlink(tmp_path / "elsewhere" / "f.jpg", images / "a" / "escape.jpg")
    with pytest.raises(UnsafePathError):  # a file turned into a link after its folder was cached
        confine(images, "a/escape.jpg", [images], real_dirs=cache)
