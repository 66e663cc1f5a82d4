"""Small file helpers: canonical JSON, atomic writes (temporary name, fsync, rename) and
the temporary names themselves, so that a killed writer never leaves a file that looks
complete and two writers never share a temporary.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import socket
from contextlib import suppress
from pathlib import Path
from typing import Any

_HOST_UNSAFE = re.compile(r"[^A-Za-z0-9-]+")
_HOST_CHARS = 32  # of the host name kept in a temporary name
# A temporary of ours: ``.{target}.tmp-{host}-{pid}-{8 hex}``, or ``.{target}.tmp{pid}``
# as written before temporaries named the host (an unfinished build of then is resumable).
_TEMPORARY = re.compile(r"^\.(?P<target>.+)\.tmp(?:-[A-Za-z0-9-]+-\d+-[0-9a-f]{8}|\d+)$")

_writer_tag: tuple[int, str] | None = None  # (pid, tag) of this process


def writer_tag() -> str:
    """``{host}-{pid}-{random}``: what makes this process's temporary names its own. Drawn
    once per process (a forked child, whose pid differs, draws its own).

    A temporary is named ``.{name}.tmp-{host}-{pid}-{random}``, so two writers of one
    output never share a temporary, even on a shared filesystem: a Ray task retried on
    another node (or in a new worker process on the same node) while the attempt it
    replaces is still running, or two hosts whose processes have the same pid. Within a
    process the name of a given output is stable, so a writer may compute it twice.
    Whatever killed writers leave under these names is recognised by
    :func:`temporary_target` and deleted at the start of the next build
    (:mod:`tio_data.pipeline.outdir`)."""
    global _writer_tag
    pid = os.getpid()
    if _writer_tag is None or _writer_tag[0] != pid:
        host = _HOST_UNSAFE.sub("-", socket.gethostname()).strip("-")[:_HOST_CHARS] or "host"
        _writer_tag = (pid, f"{host}-{pid}-{secrets.token_hex(4)}")
    return _writer_tag[1]


def temporary_name(name: str, tag: str) -> str:
    """The temporary name of the file ``name`` for the writer ``tag`` (see :func:`writer_tag`)."""
    return f".{name}.tmp-{tag}"


def temporary_target(name: str) -> str | None:
    """The name of the file a temporary called ``name`` was to become (any writer, any
    host), or None when ``name`` is not one of our temporary names."""
    found = _TEMPORARY.match(name)
    return found["target"] if found else None


def tmp_path(path: Path) -> Path:
    """Where this process streams a large output before renaming it into place."""
    return path.with_name(temporary_name(path.name, writer_tag()))


def remove_stale_temporaries(folder: Path) -> int:
    """Delete every temporary under ``folder`` (recursively; any writer, any host): what
    killed writers left. Only while no writer can be running (the build holds OUT's
    lock and its tasks have not started). Returns how many were deleted."""
    n = 0
    for parent, _, files in os.walk(folder):
        for name in files:
            if temporary_target(name) is not None:
                Path(parent, name).unlink(missing_ok=True)
                n += 1
    return n


def dumps(obj: Any) -> str:
    """Canonical JSON: sorted keys, no spaces, UTF-8 kept. Byte-identical across runs."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that ``path`` is either absent or complete: a
    temporary, fsync'ed, renamed into place (deleted if the write fails)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with suppress(OSError):  # the error being raised is the one to report
            tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def write_json(path: Path, obj: Any, *, indent: int | None = None) -> None:
    if indent is None:
        text = dumps(obj) + "\n"
    else:
        text = json.dumps(obj, sort_keys=True, indent=indent, ensure_ascii=False) + "\n"
    atomic_write_text(path, text)


def read_json(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"))


def sha256_file(path: Path) -> str:
    """sha256 of a file, read in 1 MiB chunks (constant memory)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()
