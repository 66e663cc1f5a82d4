"""Reading a finished build folder (or an export's) that may have been edited by hand. The
tools on a finished build read names and sizes from ``manifest.json`` and bytes from the
shards, and a folder is not trusted just because it holds a manifest: it may be damaged,
or edited by someone who means harm. One place holds the rules they share
(:func:`load_build_manifest`); a breach is one :class:`BuildFolderError` line naming the
file and the entry.
"""

from __future__ import annotations

import io
import json
import os
import re
import stat
import tarfile
from pathlib import Path
from typing import Any, BinaryIO

from PIL import Image
from pydantic import ValidationError

from tio_data.errors import TioDataError
from tio_data.io.safe_io import NotRegularFileError, file_kind
from tio_data.outputs.export_manifest import ExportManifest
from tio_data.outputs.manifest import Manifest
from tio_data.outputs.names import MANIFEST

MAX_MANIFEST_BYTES = 64 << 20  # a full TiO build's manifest is about 1 MB
# A stored image is at most limits.max_image_bytes (64 MiB by default); a group's JSON, an
# image's samples, is a few hundred KB: no legitimate member comes near this.
MAX_MEMBER_BYTES = 128 << 20
# A JSON member is parsed whole. A build writes samples of up to about 6x
# limits.max_record_bytes (the record in its dialog, its context and its target; quotes
# escaped), and a grouped item holds an image's samples: the byte bound is the members'.
# What json.loads builds is bounded by the values it holds (a "," or ":" before each
# but the first of a container): a build's sample holds a few hundred.
MAX_JSON_MEMBER_BYTES = MAX_MEMBER_BYTES
MAX_JSON_MEMBER_VALUES = 4_000_000
MAX_IMAGE_PIXELS = 100_000_000  # limits.max_image_pixels' default: no stored image is larger
FILE_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")
MEMBER_RE = re.compile(r"^(?P<key>[A-Za-z0-9_-]+)\.(?P<ext>jpg|json)$")


class BuildFolderError(TioDataError):
    """A build folder that cannot be trusted (damaged, or edited by hand); the message
    names the file and the entry."""


def _first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    where = ".".join(str(p) for p in err["loc"]) or "(top level)"
    return f"{where}: {err['msg']}"


def _lone_surrogate_at(value: Any, where: str = "") -> str | None:
    """The path of the first string (key or value) holding a lone surrogate, or None."""
    if isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            return where or "(top level)"
    elif isinstance(value, dict):
        for k, v in value.items():
            found = _lone_surrogate_at(k, f"{where}.{k!a}") or _lone_surrogate_at(v, f"{where}.{k}")
            if found:
                return found.lstrip(".")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            if found := _lone_surrogate_at(v, f"{where}.{i}"):
                return found.lstrip(".")
    return None


def name_problem(name: str) -> str | None:
    """Why ``name`` (from a manifest) is not a plain file name of the folder, or None."""
    if FILE_NAME_RE.match(name) is None or ".." in name:
        return f"{name!a} is not a plain file name in the build folder"
    return None


def open_build_file(out: Path, name: str, *, max_bytes: int | None = None) -> BinaryIO:
    """Open the file ``name`` of the folder ``out`` for reading: a plain name
    (:func:`name_problem`), a regular file, not a symlink, at most ``max_bytes``. A FIFO
    is never waited on (opened non-blocking, checked with ``fstat``). Raises
    :class:`BuildFolderError` (FileNotFoundError when it does not exist)."""
    if problem := name_problem(name):
        raise BuildFolderError(f"{out}: {problem}")
    path = out / name
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | os.O_NOFOLLOW)
    except FileNotFoundError:
        raise
    except OSError as exc:  # ELOOP: a symlink; EACCES...
        what = "a symlink" if os.path.islink(path) else (exc.strerror or type(exc).__name__)
        raise BuildFolderError(f"{path}: not a regular file of the build ({what})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise NotRegularFileError(path, file_kind(st.st_mode))
        if max_bytes is not None and st.st_size > max_bytes:
            raise BuildFolderError(f"{path}: {st.st_size} bytes, more than {max_bytes}")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except NotRegularFileError as exc:
        os.close(fd)
        raise BuildFolderError(f"{path}: not a regular file of the build ({exc.what})") from None
    except BaseException:
        os.close(fd)
        raise


def build_file_problem(out: Path, name: str) -> str | None:
    """Why the file ``name`` of ``out`` cannot be read as a build file, without opening
    it (``lstat``), or None: for reporting, the read itself goes through
    :func:`open_build_file`."""
    if problem := name_problem(name):
        return problem
    try:
        st = os.lstat(out / name)
    except FileNotFoundError:
        return "missing"
    except OSError as exc:
        return exc.strerror or type(exc).__name__
    if stat.S_ISLNK(st.st_mode):
        return "a symlink, not a file of the build"
    return None if stat.S_ISREG(st.st_mode) else f"not a regular file ({file_kind(st.st_mode)})"


def read_build_text(out: Path, name: str, *, max_bytes: int) -> str:
    """The UTF-8 text of the folder's file ``name`` (:func:`open_build_file`)."""
    with open_build_file(out, name, max_bytes=max_bytes) as fh:
        data = fh.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise BuildFolderError(f"{out / name}: more than {max_bytes} bytes")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise BuildFolderError(f"{out / name}: not UTF-8 (byte {exc.start})") from None


def load_build_manifest(out: Path | str, *, export: bool | None = None) -> dict[str, Any]:
    """The folder's manifest, checked; ``export``: True requires an export's manifest,
    False a build's, None takes either. The rules every tool on a build folder shares:

    * ``manifest.json`` is a regular file in the folder (not a symlink, FIFO or directory),
      at most :data:`MAX_MANIFEST_BYTES`, valid JSON without a lone surrogate, and valid
      against its schema (:class:`~tio_data.outputs.manifest.Manifest`, or
      :class:`~tio_data.outputs.export_manifest.ExportManifest` for an export).
    * Every file name it lists (shards, ``files``) is a plain name in the folder
      (:data:`FILE_NAME_RE`: no ``/``, no ``..``, not absolute, no leading dot), each shard a
      ``.tar`` listed once: a name can never point a read, or an export's write, outside the
      folder.
    * A file of the folder is opened only if it is a regular file, not through a symlink
      (:func:`open_build_file`): a symlink to ``/etc/shadow`` or a FIFO named like a shard is
      refused, never read, never waited on.
    * A tar member is read only if it is a regular file named ``{key}.jpg`` or
      ``{key}.json`` of at most :data:`MAX_MEMBER_BYTES` (:func:`member_problem`): a symlink,
      hardlink, ``../`` or absolute name, or a sparse member claiming gigabytes, is refused
      before its data is read.
    * A stored image's header is checked against the size its JSON gives and against
      :data:`MAX_IMAGE_PIXELS` before it is decoded (:func:`image_header_problem`): a JPEG
      claiming 50000 x 50000 pixels in a few KB is never decoded.
    """
    out = Path(out)
    if not out.is_dir():
        raise BuildFolderError(f"build folder not found: {out}")
    path = out / MANIFEST
    try:
        text = read_build_text(out, MANIFEST, max_bytes=MAX_MANIFEST_BYTES)
    except FileNotFoundError:
        what = "is not a finished tio-data build (no manifest.json)"
        raise BuildFolderError(f"{out} {what}") from None
    try:
        manifest = json.loads(text)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, ints over 4300 digits
        raise BuildFolderError(f"{path}: not valid JSON: {str(exc)[:200]}") from None
    if (where := _lone_surrogate_at(manifest)) is not None:
        raise BuildFolderError(f"{path}: a lone surrogate in {where[:200]}")
    is_export = isinstance(manifest, dict) and manifest.get("kind") == "export"
    if export is not None and is_export != export:
        what = "an export" if is_export else "a build"
        raise BuildFolderError(f"{out} is {what}, not {'an export' if export else 'a build'}")
    model = ExportManifest if is_export else Manifest
    try:
        model.model_validate(manifest)
    except ValidationError as exc:
        raise BuildFolderError(
            f"{path}: does not match the {model.__name__} schema: {_first_error(exc)[:300]}"
        ) from None
    _check_names(path, manifest)
    return manifest


def _check_names(path: Path, manifest: dict[str, Any]) -> None:
    seen: set[str] = set()
    for i, entry in enumerate(manifest["shards"]):
        name = entry["name"]
        problem = name_problem(name) or (None if name.endswith(".tar") else "not a .tar")
        if problem is None and name in seen:
            problem = f"{name!a} is listed twice"
        if problem:
            raise BuildFolderError(f"{path}: shards.{i}: {problem}")
        seen.add(name)
    for i, name in enumerate(manifest["files"]):
        if problem := name_problem(name):
            raise BuildFolderError(f"{path}: files.{i}: {problem}")


def member_problem(member: tarfile.TarInfo) -> str | None:
    """Why a shard's member is not one a build writes (checked from its header alone,
    before its data is read), or None: a member is at most :data:`MAX_MEMBER_BYTES`
    (:func:`read_member` also bounds a JSON member's values)."""
    if not member.isreg():
        kind = "a symlink" if member.issym() else "a hardlink" if member.islnk() else "not a file"
        return f"member {member.name!a} is {kind}"
    if member.sparse is not None or member.type == tarfile.GNUTYPE_SPARSE:
        return f"member {member.name!a} is a sparse file"
    found = MEMBER_RE.match(member.name)
    if found is None:
        return f"member {member.name!a} is not named {{key}}.jpg or {{key}}.json"
    max_bytes = MAX_JSON_MEMBER_BYTES if found["ext"] == "json" else MAX_MEMBER_BYTES
    if member.size > max_bytes:
        return f"member {member.name!a} is {member.size} bytes, more than {max_bytes}"
    return None


def read_member(tar: tarfile.TarFile, member: tarfile.TarInfo) -> bytes:
    """The data of a member :func:`member_problem` accepted (raises ``tarfile.ReadError``
    when the tar ends before it)."""
    fh = tar.extractfile(member)
    if fh is None:  # not a regular file: member_problem refuses these
        raise tarfile.ReadError(f"member {member.name!a} has no data")
    data = fh.read(member.size + 1)
    if len(data) != member.size:
        raise tarfile.ReadError(f"member {member.name!a} is truncated")
    if member.name.endswith(".json"):
        values = data.count(b",") + data.count(b":")
        if values > MAX_JSON_MEMBER_VALUES:
            raise tarfile.ReadError(
                f"member {member.name!a} holds more than {MAX_JSON_MEMBER_VALUES} JSON values"
            )
    return data


def image_header_problem(
    jpeg: bytes,
    width: int | None = None,
    height: int | None = None,
    *,
    max_pixels: int = MAX_IMAGE_PIXELS,
) -> str | None:
    """Why a stored image must not be decoded or shown, from its header alone, or None:
    not a JPEG; more than ``max_pixels``; not the ``width`` x ``height`` its JSON gives
    (when given); not 8-bit RGB or gray (a CMYK JPEG); an EXIF orientation other than 1
    (a viewer would turn it, the box would not). A build stores none of these."""
    try:
        with Image.open(io.BytesIO(jpeg), formats=["JPEG"]) as im:
            size, mode = im.size, im.mode
            orientation = im.getexif().get(0x0112, 1)
    except Image.DecompressionBombError:  # Pillow's own bound, above twice ~89 M pixels
        return f"image header says more than {max_pixels} pixels"
    except (OSError, SyntaxError, ValueError) as exc:
        return f"image is not a readable JPEG: {str(exc)[:200]}"
    if size[0] * size[1] > max_pixels:
        return f"image header says {size[0]}x{size[1]}, more than {max_pixels} pixels"
    if width is not None and size != (width, height):
        return f"image is {size[0]}x{size[1]}, its JSON says {width}x{height}"
    if mode not in ("RGB", "L"):
        return f"image is {mode}, a build stores 8-bit RGB or grayscale JPEGs"
    if orientation != 1:
        return f"image has EXIF orientation {orientation!a}, a build stores orientation 1"
    return None
