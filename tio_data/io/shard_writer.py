"""Deterministic WebDataset tar shards: ``{key}.jpg`` + ``{key}.json`` per sample, fixed tar
headers (the same samples give the same bytes on any machine), streamed to a temporary
name and renamed into place only when complete.
"""

from __future__ import annotations

import hashlib
import os
import queue
import tarfile
import threading
from pathlib import Path
from types import TracebackType

from tio_data.io.files import tmp_path

TAR_MTIME = 946684800  # 2000-01-01T00:00:00Z, fixed so shards are byte-identical
SAMPLE_EXTENSIONS = ("jpg", "json")  # written in this order for every sample


_BLOCK = tarfile.BLOCKSIZE  # 512
_ZEROS = bytes(_BLOCK)  # a member's padding is a slice of it
_RECORD = tarfile.RECORDSIZE  # 20 blocks: tar files are padded to a multiple of this


# Bytes gathered before one write(2) and one update of the hash: members are 1-3 KB
# thumbnails to ~150 KB photos, and per member the hand-over to the hash thread cost more
# than the hash (hashlib keeps the GIL for an update under 2 KiB).
_CHUNK = 1 << 20
_HASH_QUEUE = 8  # chunks waiting for the hash thread, at most (8 MiB)


class _BackgroundSha256:
    """sha256 of a stream, computed in a thread while the caller goes on (hashlib releases
    the GIL on large updates): at ~0.8 GB/s the shard hash is otherwise a tenth of a
    pass-through build. The chunks are hashed in the order given, so the digest is the
    sequential one."""

    def __init__(self) -> None:
        # bounded: a writer faster than the hash waits instead of holding the shard in memory
        self._queue: queue.Queue[bytes | None] = queue.Queue(maxsize=_HASH_QUEUE)
        self._hash = hashlib.sha256()
        self._thread = threading.Thread(target=self._run, name="shard-sha256", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while (chunk := self._queue.get()) is not None:
            self._hash.update(chunk)

    def update(self, chunk: bytes) -> None:
        self._queue.put(chunk)

    def hexdigest(self) -> str:
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        return self._hash.hexdigest()


def _tarfile_header(name: str, size: int) -> bytes:
    """The tar header block(s) of a member as :mod:`tarfile` writes them: GNU format (a
    long name gets its ``././@LongLink`` blocks), fixed mtime, owner and mode."""
    info = tarfile.TarInfo(name=name)
    info.size = size
    info.mtime = TAR_MTIME
    info.mode = 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info.tobuf(tarfile.GNU_FORMAT, tarfile.ENCODING, "surrogateescape")


def _blank_header() -> bytes:
    """:func:`_tarfile_header` with the fields that vary zeroed: the name (bytes 0-99), the
    size (124-135) and the checksum (148-155, spaces while the checksum is summed)."""
    buf = bytearray(_tarfile_header("x", 0))
    buf[0:100] = bytes(100)
    buf[124:136] = bytes(12)
    buf[148:156] = b" " * 8
    return bytes(buf)


_BLANK = _blank_header()
_SHORT_NAME = 99  # bytes: a longer name takes tarfile's path (GNU long-name blocks)
_MAX_SIZE = 8**11 - 1  # what 11 octal digits hold (8 GiB); larger: tarfile's path


def _header(name: str, size: int) -> bytes:
    """The header :func:`_tarfile_header` gives, built from a fixed template (a shard
    writes two per sample: tarfile's TarInfo costs ~10x more). The keys are ASCII."""
    raw = name.encode("ascii", "surrogateescape") if name.isascii() else None
    if raw is None or len(raw) > _SHORT_NAME or size > _MAX_SIZE:
        return _tarfile_header(name, size)
    buf = bytearray(_BLANK)
    buf[0 : len(raw)] = raw
    buf[124:136] = b"%011o\0" % size
    buf[148:156] = b"%06o\0 " % sum(buf)  # tar's checksum: the unsigned byte sum
    return bytes(buf)


class ShardWriter:
    """Write one shard: ``with ShardWriter(path) as w: w.add(key, {"jpg": ..., "json": ...})``.

    The bytes are those :mod:`tarfile` writes (GNU format, then two zero blocks and
    padding to a record), gathered into chunks of about :data:`_CHUNK` bytes, each one
    write and one update of the hash as it is written: no per-member file object, no
    second pass over the shard."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._tmp = tmp_path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self._tmp, "wb", buffering=_CHUNK)  # noqa: SIM115 - closed in close()/abort()
        self._hasher = _BackgroundSha256()
        self._pending: list[bytes] = []  # what is not yet written nor hashed
        self._pending_bytes = 0
        self._size = 0  # bytes given, written or pending
        self.items = 0  # tar items (a sample, or with grouped storage an image group)
        self.sha256 = ""
        self.bytes = 0

    def _write(self, *pieces: bytes) -> None:
        for piece in pieces:
            self._pending.append(piece)
            self._pending_bytes += len(piece)
            self._size += len(piece)
        if self._pending_bytes >= _CHUNK:
            self._flush()

    def _flush(self) -> None:
        """The pending pieces as one chunk: one write, one hash update."""
        chunk = b"".join(self._pending)
        self._pending.clear()
        self._pending_bytes = 0
        self._fh.write(chunk)
        self._hasher.update(chunk)

    def add(self, key: str, files: dict[str, bytes]) -> None:
        if "." in key or "/" in key:
            raise ValueError(f"WebDataset keys must not contain '.' or '/': {key!r}")
        if set(files) != set(SAMPLE_EXTENSIONS):
            raise ValueError(f"a sample has exactly {SAMPLE_EXTENSIONS}, got {sorted(files)}")
        for ext in SAMPLE_EXTENSIONS:
            data = files[ext]
            pad = -len(data) % _BLOCK
            self._write(_header(f"{key}.{ext}", len(data)), data, _ZEROS[:pad])
        self.items += 1

    def close(self) -> None:
        end = 2 * _BLOCK  # the end-of-archive marker, then padding to a whole record
        self._write(bytes(end + (-(self._size + end) % _RECORD)))
        self._flush()
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        self.sha256 = self._hasher.hexdigest()
        self.bytes = self._size
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        self._hasher.hexdigest()  # stops its thread
        self._fh.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
