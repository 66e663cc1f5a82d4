"""A stand-in for the hub that ``huggingface_hub`` (the version pinned in
scripts/constraints.txt) accepts, on 127.0.0.1, serving dataset repositories from memory.

What it answers (../shared/spec/acquisition.md, "Talking to the hub in tests"):

* ``GET /api/datasets/{repo}[/revision/{rev}][?blobs=true]``: JSON with ``id``, ``sha`` and
  ``siblings[]`` (``rfilename``; with blobs: ``size``, ``blobId``, ``lfs`` {size, sha256,
  pointerSize});
* ``HEAD``/``GET /datasets/{repo}/resolve/{rev}/{path}``: ``X-Repo-Commit``, ``ETag`` and
  ``X-Linked-Etag`` (the sha256, as the hub gives for LFS files), ``Content-Length`` and
  ``X-Linked-Size``; GET honours ``Range``.

``rev`` is the commit or a branch name mapped to it. Body bytes sent are counted per file."""

from __future__ import annotations

import hashlib
import json
import re
import threading
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import unquote, urlsplit

_API = re.compile(r"^/api/datasets/(?P<repo>[^/]+/[^/]+)(?:/revision/(?P<rev>[^/]+))?$")
_RESOLVE = re.compile(r"^/datasets/(?P<repo>[^/]+/[^/]+)/resolve/(?P<rev>[^/]+)/(?P<path>.+)$")
_RANGE = re.compile(r"^bytes=(\d+)-(\d*)$")


@dataclass
class HubRepoData:
    commit: str
    files: dict[str, bytes]
    branches: tuple[str, ...] = ("main",)


@dataclass
class HubServer:
    repos: dict[str, HubRepoData] = field(default_factory=dict)
    served: Counter[str] = field(default_factory=Counter)  # "repo/path" -> body bytes
    url: str = ""
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add_repo(self, repo: str, files: dict[str, bytes], commit: str | None = None) -> str:
        commit = commit or hashlib.sha1(repo.encode()).hexdigest()
        self.repos[repo] = HubRepoData(commit, dict(files))
        return commit

    def resolve(self, repo: str, rev: str) -> HubRepoData | None:
        data = self.repos.get(repo)
        if data is None or (rev != data.commit and rev not in data.branches):
            return None
        return data


def _handler(hub: HubServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, format: str, *args: object) -> None:
            pass

        def do_GET(self) -> None:
            self._route(body=True)

        def do_HEAD(self) -> None:
            self._route(body=False)

        def _route(self, body: bool) -> None:
            parts = urlsplit(self.path)
            path = unquote(parts.path)
            if m := _API.match(path):
                rev = m["rev"] or "main"
                self._info(m["repo"], rev, "blobs=true" in parts.query.lower())
            elif m := _RESOLVE.match(path):
                self._file(m["repo"], m["rev"], m["path"], body)
            else:
                self._json(404, {"error": "not found"})

        def _info(self, repo: str, rev: str, blobs: bool) -> None:
            data = hub.resolve(repo, rev)
            if data is None:
                self._json(404, {"error": f"{repo}@{rev} not found"}, error_code="RevisionNotFound")
                return
            siblings = []
            for name, content in sorted(data.files.items()):
                sibling: dict[str, object] = {"rfilename": name}
                if blobs:
                    sibling["size"] = len(content)
                    sibling["blobId"] = hashlib.sha1(content).hexdigest()
                    sibling["lfs"] = {
                        "size": len(content),
                        "sha256": hashlib.sha256(content).hexdigest(),
                        "pointerSize": 134,
                    }
                siblings.append(sibling)
            self._json(
                200, {"id": repo, "sha": data.commit, "private": False, "siblings": siblings}
            )

        def _file(self, repo: str, rev: str, name: str, body: bool) -> None:
            data = hub.resolve(repo, rev)
            content = None if data is None else data.files.get(name)
            if data is None or content is None:
                self.send_response(404)
                self.send_header("X-Error-Code", "EntryNotFound")
                if data is not None:
                    self.send_header("X-Repo-Commit", data.commit)
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            sha = hashlib.sha256(content).hexdigest()
            start = 0
            m = _RANGE.match(self.headers.get("Range") or "")
            if body and m and int(m.group(1)) < len(content):
                start = int(m.group(1))
            payload = content[start:]
            self.send_response(206 if start else 200)
            if start:
                self.send_header(
                    "Content-Range", f"bytes {start}-{len(content) - 1}/{len(content)}"
                )
            self.send_header("X-Repo-Commit", data.commit)
            self.send_header("ETag", f'"{sha}"')
            self.send_header("X-Linked-Etag", f'"{sha}"')
            self.send_header("X-Linked-Size", str(len(content)))
            self.send_header("Content-Length", str(len(payload)))
            self.send_header("Accept-Ranges", "bytes")
            self.end_headers()
            if body:
                self.wfile.write(payload)
                with hub.lock:
                    hub.served[f"{repo}/{name}"] += len(payload)

        def _json(self, code: int, obj: object, error_code: str | None = None) -> None:
            raw = json.dumps(obj).encode()
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            if error_code:
                self.send_header("X-Error-Code", error_code)
            self.send_header("Content-Length", str(len(raw)))
            self.end_headers()
            self.wfile.write(raw)

    return Handler


@contextmanager
def serve_hub() -> Iterator[HubServer]:
    hub = HubServer()
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _handler(hub))
    httpd.daemon_threads = True
    hub.url = f"http://127.0.0.1:{httpd.server_port}"
    thread = threading.Thread(target=httpd.serve_forever, args=(0.05,), daemon=True)
    thread.start()
    try:
        yield hub
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join()
