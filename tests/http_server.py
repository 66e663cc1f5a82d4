"""A real threaded HTTP file server on 127.0.0.1 for the fetch tests: Range requests,
failures injected per path (error statuses, 429 with Retry-After, a connection cut
mid-body, wrong bytes, a slow trickle, a server that ignores Range, a body held until
released), and a count of the body bytes sent per path, so that a test can say how many
bytes a download took from the server."""

from __future__ import annotations

import hashlib
import re
import socket
import threading
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Literal

_RANGE = re.compile(r"^bytes=(\d+)-(\d*)$")


@dataclass
class Fault:
    """What the next request of a path gets instead of a plain answer.

    status: answer ``code`` (with ``retry_after`` when set); cut: send ``after`` body bytes
    then drop the connection; wrong: every byte flipped; trickle: ``chunk`` bytes at a time
    with ``delay`` seconds between; ignore_range: a 200 with the whole file whatever the
    Range; hold: send ``after`` bytes, then wait until :meth:`FileServer.release`."""

    kind: Literal["status", "cut", "wrong", "trickle", "ignore_range", "hold"]
    code: int = 500
    retry_after: str | None = None
    after: int = 0
    chunk: int = 1024
    delay: float = 0.0


@dataclass(frozen=True)
class Request:
    method: str
    path: str
    range: str | None
    if_range: str | None


@dataclass
class FileServer:
    files: dict[str, bytes] = field(default_factory=dict)
    faults: dict[str, list[Fault]] = field(default_factory=dict)
    served: Counter[str] = field(default_factory=Counter)  # body bytes written per path
    requests: list[Request] = field(default_factory=list)
    url: str = ""
    released: threading.Event = field(default_factory=threading.Event)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, path: str, data: bytes) -> str:
        self.files[path] = data
        return self.url + path

    def fail(self, path: str, *faults: Fault) -> None:
        self.faults.setdefault(path, []).extend(faults)

    def release(self) -> None:
        self.released.set()

    def next_fault(self, path: str) -> Fault | None:
        with self.lock:
            pending = self.faults.get(path)
            return pending.pop(0) if pending else None

    def count(self, path: str, n: int) -> None:
        with self.lock:
            self.served[path] += n

    def reset_counts(self) -> None:
        with self.lock:
            self.served.clear()
            self.requests.clear()


def _handler(server: FileServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, format: str, *args: object) -> None:
            pass

        def do_HEAD(self) -> None:
            self._answer(body=False)

        def do_GET(self) -> None:
            self._answer(body=True)

        def _answer(self, body: bool) -> None:
            path = self.path.split("?", 1)[0]
            rng = self.headers.get("Range")
            with server.lock:
                server.requests.append(
                    Request(self.command, path, rng, self.headers.get("If-Range"))
                )
            data = server.files.get(path)
            if data is None:
                self._status(404)
                return
            fault = server.next_fault(path) if body else None
            if fault is not None and fault.kind == "status":
                self._status(fault.code, fault.retry_after)
                return
            etag = f'"{hashlib.sha1(data).hexdigest()[:16]}"'
            start, end = 0, len(data) - 1
            m = _RANGE.match(rng or "")
            partial = m is not None and not (fault and fault.kind == "ignore_range")
            if_range = self.headers.get("If-Range")
            if partial and if_range is not None and if_range != etag:
                partial = False
            if partial and m is not None:
                start = int(m.group(1))
                end = int(m.group(2)) if m.group(2) else len(data) - 1
                if start >= len(data):
                    self.send_response(416)
                    self.send_header("Content-Range", f"bytes */{len(data)}")
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
            payload = data[start : end + 1]
            if fault is not None and fault.kind == "wrong":
                payload = bytes(b ^ 0xFF for b in payload)
            self.send_response(206 if partial else 200)
            if partial:
                self.send_header("Content-Range", f"bytes {start}-{end}/{len(data)}")
            self.send_header("Content-Length", str(len(payload)))
            self.send_header("Accept-Ranges", "bytes")
            self.send_header("ETag", etag)
            self.end_headers()
            if body:
                self._body(path, payload, fault)

        def _body(self, path: str, payload: bytes, fault: Fault | None) -> None:
            try:
                if fault is not None and fault.kind in ("cut", "hold"):
                    self._send(path, payload[: fault.after])
                    if fault.kind == "hold":
                        server.released.wait()
                    self.close_connection = True
                    self.connection.shutdown(socket.SHUT_RDWR)
                    return
                if fault is not None and fault.kind == "trickle":
                    for i in range(0, len(payload), fault.chunk):
                        self._send(path, payload[i : i + fault.chunk])
                        time.sleep(fault.delay)
                    return
                self._send(path, payload)
            except (BrokenPipeError, ConnectionResetError):
                self.close_connection = True

        def _send(self, path: str, data: bytes) -> None:
            self.wfile.write(data)
            self.wfile.flush()
            server.count(path, len(data))

        def _status(self, code: int, retry_after: str | None = None) -> None:
            self.send_response(code)
            if retry_after is not None:
                self.send_header("Retry-After", retry_after)
            self.send_header("Content-Length", "0")
            self.end_headers()

    return Handler


@contextmanager
def serve_files() -> Iterator[FileServer]:
    """A :class:`FileServer` listening on a free port of 127.0.0.1 until the block ends."""
    server = FileServer()
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _handler(server))
    httpd.daemon_threads = True
    server.url = f"http://127.0.0.1:{httpd.server_port}"
    thread = threading.Thread(target=httpd.serve_forever, args=(0.05,), daemon=True)
    thread.start()
    try:
        yield server
    finally:
        server.release()
        httpd.shutdown()
        httpd.server_close()
        thread.join()
