"""A real moto S3 server on 127.0.0.1 for the object-store tests, and this process's (and
its children's) AWS environment pointing at it: no other credentials, config or metadata
service is ever asked."""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from moto.moto_server import werkzeug_app
from werkzeug.serving import make_server

from tio_data.pipeline import object_store

WsgiApp = Callable[[dict[str, Any], Any], Any]


def moto_backend() -> WsgiApp:
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    return werkzeug_app.DomainDispatcherApplication(werkzeug_app.create_backend_app)


@contextmanager
def serve_s3(app: WsgiApp, home: Path) -> Iterator[str]:
    """Serve ``app`` (moto, or a layer in front of it) on a free port of 127.0.0.1; yields
    its URL with the environment set (staging under ``home``), restored afterwards."""
    httpd = make_server(
        "127.0.0.1", 0, app, threaded=True, request_handler=werkzeug_app.MotoRequestHandler
    )
    url = f"http://127.0.0.1:{httpd.server_port}"
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    env = {
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
        "AWS_ENDPOINT_URL_S3": url,
        "AWS_EC2_METADATA_DISABLED": "true",  # never ask a metadata service for credentials
        "AWS_CONFIG_FILE": str(home / "config"),
        "AWS_SHARED_CREDENTIALS_FILE": str(home / "credentials"),
        object_store.STAGING_ENV: str(home / "staging"),
    }
    try:
        with pytest.MonkeyPatch.context() as mp:
            for k in [k for k in os.environ if k.startswith("AWS_")]:
                mp.delenv(k)
            for k, v in env.items():
                mp.setenv(k, v)
            yield url
    finally:
        httpd.shutdown()
        thread.join()
