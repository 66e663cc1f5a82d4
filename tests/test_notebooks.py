"""The notebooks in notebooks/ run against a demo build, and the repository keeps them
stripped.

Each notebook is read into memory and executed by nbclient in a kernel of this venv
(ipykernel's own ``python3`` spec, which launches ``sys.executable``, whatever
kernelspecs the machine has installed) with ``TIO_DATA_BUILD`` pointing at a demo build
in tmp_path, its working directory in tmp_path, a timeout per cell and no network: an
IPython startup file (in a private ``IPYTHONDIR``) makes every Python socket refuse to
connect anywhere but loopback, and name lookups of other hosts fail. A cell that raises
fails the test with that cell's error. Nothing is written into the repository; the
executed copy is kept in tmp_path for a look after a failure.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import nbformat
import pytest
from jupyter_client.kernelspec import KernelSpecManager
from jupyter_client.manager import KernelManager
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError, CellTimeoutError

from tio_data.config.recipe import Recipe, RecipeExtension
from tio_data.pipeline import run_build

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = REPO / "notebooks"
STRIP = REPO / "scripts" / "strip_notebooks.py"
EXPECTED = ("inspect_corpus.ipynb", "train_loader.ipynb")
TOKENIZER = REPO.parent / "shared" / "fixtures" / "tio-tokenizer"  # TiO's, as tests/test_tokens.py
CELL_TIMEOUT = 180  # s for one cell (an epoch over the demo's train split takes a few)
STARTUP_TIMEOUT = 60  # s for the kernel to start
ANSI_ESCAPE = re.compile(r"\x1b\[[0-9;]*m")  # the colours of IPython's tracebacks
# What scripts/strip_notebooks.py leaves as a notebook's metadata.
PLAIN_METADATA = {
    "kernelspec": {"display_name": "Python 3 (ipykernel)", "language": "python", "name": "python3"},
    "language_info": {"name": "python"},
}

NO_NETWORK = '''
"""tests/test_notebooks.py: no network in an executed notebook (loopback and Unix sockets
only; the kernel's own ZMQ sockets are not Python sockets)."""
import ipaddress
import socket

_LOCAL_NAMES = {None, "", "localhost", "localhost.localdomain"}


def _address(host):
    """``host`` as an IP address, or None when it is a name (or None)."""
    if isinstance(host, bytes):
        host = host.decode()
    try:
        return ipaddress.ip_address(str(host).split("%")[0])
    except ValueError:
        return None


def _is_local(host):
    address = _address(host)
    return host in _LOCAL_NAMES if address is None else address.is_loopback


def _guard(method):
    def guarded(self, address, *args):
        if self.family in (socket.AF_INET, socket.AF_INET6) and not _is_local(address[0]):
            raise OSError(f"no network in a notebook test: connect to {address!r} refused")
        return method(self, address, *args)
    return guarded


def _lookup(original):
    def guarded(host, *args, **kwargs):
        if _address(host) is None and not _is_local(host):  # a name: DNS
            raise OSError(f"no network in a notebook test: lookup of {host!r} refused")
        return original(host, *args, **kwargs)
    return guarded


socket.socket.connect = _guard(socket.socket.connect)
socket.socket.connect_ex = _guard(socket.socket.connect_ex)
socket.getaddrinfo = _lookup(socket.getaddrinfo)
'''


@dataclass(frozen=True)
class Executed:
    notebook: nbformat.NotebookNode  # with its outputs
    failure: str | None  # the failing cell and its error, or None


def execute(nb: nbformat.NotebookNode, name: str, build: Path, workdir: Path) -> Executed:
    """Run ``nb`` (in memory) in a fresh kernel of this venv, in ``workdir``, against
    ``build``; the executed copy is written to ``workdir / name``."""
    ipython_dir = workdir / "ipython"
    startup = ipython_dir / "profile_default" / "startup"
    startup.mkdir(parents=True, exist_ok=True)
    (startup / "00-no-network.py").write_text(NO_NETWORK, encoding="utf-8")
    env = {
        **os.environ,
        "TIO_DATA_BUILD": str(build),
        "IPYTHONDIR": str(ipython_dir),  # the guard above; no history in the home folder
        "HF_HUB_OFFLINE": "1",
        "HF_DATASETS_OFFLINE": "1",
    }
    km = KernelManager(
        kernel_name="python3",
        kernel_spec_manager=KernelSpecManager(kernel_dirs=[]),  # ipykernel's: sys.executable
        transport="ipc",  # Unix sockets in workdir: the kernel needs no TCP port either
        ip=str(workdir / "kernel"),
    )
    client = NotebookClient(
        nb,
        km=km,
        timeout=CELL_TIMEOUT,
        startup_timeout=STARTUP_TIMEOUT,
        allow_errors=False,
        resources={"metadata": {"path": str(workdir)}},  # the kernel's working directory
    )
    failure = None
    try:
        client.execute(env=env)
    except (CellExecutionError, CellTimeoutError) as exc:
        failed = [
            i
            for i, cell in enumerate(nb.cells)
            if any(o.get("output_type") == "error" for o in cell.get("outputs", []))
        ]
        where = f"cell {failed[0]} (id {nb.cells[failed[0]].get('id')})" if failed else "a cell"
        failure = f"notebooks/{name}: {where} failed:\n{ANSI_ESCAPE.sub('', str(exc))}"
    finally:
        if km.has_kernel:  # a kernel manager we pass in is ours to shut down, not nbclient's
            km.shutdown_kernel(now=True)
    nbformat.write(nb, workdir / name)
    return Executed(nb, failure)


def outputs_text(nb: nbformat.NotebookNode, cell_id: str) -> str:
    """The text a cell printed or displayed (stdout and text/plain)."""
    cell = next(c for c in nb.cells if c.get("id") == cell_id)
    parts = []
    for out in cell.outputs:
        if out.output_type == "stream":
            parts.append(out.text)
        elif out.output_type in ("display_data", "execute_result"):
            parts.append(out.data.get("text/plain", ""))
    return "".join(parts)


def output_types(nb: nbformat.NotebookNode, cell_id: str) -> set[str]:
    cell = next(c for c in nb.cells if c.get("id") == cell_id)
    return {
        mime
        for out in cell.outputs
        if out.output_type in ("display_data", "execute_result")
        for mime in out.data
    }


def build_full(sources: Path, tmp: Path, extra: str = "") -> Path:
    """recipes/full.yaml on ``sources`` in shards of 100 samples (the train split of the
    scale-1 demo in several shards, validation in one: fewer shards than the loader's
    workers), plus the recipe lines ``extra``."""
    recipe = tmp / "full_notebooks.yaml"
    recipe.write_text(
        "version: 1\nname: full_notebooks\n"
        f"extends: {json.dumps(str(REPO / 'recipes' / 'full.yaml'))}\n"
        "shard: {max_samples: 100}\n" + extra,
        encoding="utf-8",
    )
    out = tmp / "out"
    run_build(recipe, sources, out, progress=False)
    return out


@pytest.fixture(scope="module")
def demo_build(demo_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_full(demo_sources, tmp_path_factory.mktemp("notebook-build"))


@pytest.fixture(scope="module", params=EXPECTED)
def executed(
    request: pytest.FixtureRequest, demo_build: Path, tmp_path_factory: pytest.TempPathFactory
) -> tuple[str, Executed]:
    """Each notebook executed once against the demo build."""
    name = request.param
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    workdir = tmp_path_factory.mktemp(Path(name).stem)
    return name, execute(nb, name, demo_build, workdir)


@pytest.mark.slow
def test_notebook_runs(executed: tuple[str, Executed], demo_build: Path) -> None:
    name, result = executed
    if result.failure is not None:
        pytest.fail(result.failure, pytrace=False)
    nb = result.notebook
    manifest = json.loads((demo_build / "manifest.json").read_text(encoding="utf-8"))
    if name == "inspect_corpus.ipynb":
        assert outputs_text(nb, "build").startswith(f"build: {demo_build}\n")
        tasks = {c["task"] for c in manifest["counts"] if c["samples"]}
        shown = outputs_text(nb, "samples")
        assert all(f"/ {task}: " in shown for task in tasks), shown[:2000]
        assert "image/jpeg" in output_types(nb, "samples")  # the contact sheets
        assert output_types(nb, "lengths-plots") == {"image/svg+xml", "text/plain"}
        lengths = outputs_text(nb, "lengths")
        if manifest.get("tokens") is None:
            assert "PROXY lengths" in lengths
        else:
            assert "TiO's tokenizer" in lengths and "PROXY" not in lengths
        rejects = outputs_text(nb, "rejects")
        for reason, n in manifest["rejects"]["by_reason"].items():
            assert f"=== {reason}: {n:,}" in rejects
    else:
        epoch = outputs_text(nb, "epoch")
        for split in ("train", "validation"):
            n = manifest["splits"][split]["samples"]
            assert f"{split}: {n:,} samples ({n:,} distinct)" in epoch
        assert "image/jpeg" in output_types(nb, "batch-images")
        assert "image: torch.uint8 [16, 3, 512, 512]" in outputs_text(nb, "batch")


def test_inspect_notebook_shows_the_manifests_token_counts(
    demo_sources: Path, tmp_path: Path
) -> None:
    """With a tokenizer in the recipe, the build's manifest has a ``tokens`` block and the
    notebook shows those counts, not the proxy."""
    if not all("tokens" in m.model_fields for m in (Recipe, RecipeExtension)):
        pytest.skip("the recipe has no tokens section yet (tio_data.core.token_lengths.TokensSpec)")
    if not (TOKENIZER / "vocab.json").is_file():
        pytest.skip(f"TiO's tokenizer fixture not found at {TOKENIZER} (shared fixtures absent)")
    build = build_full(
        demo_sources, tmp_path, f"tokens: {{tokenizer: {json.dumps(str(TOKENIZER))}}}\n"
    )
    manifest = json.loads((build / "manifest.json").read_text(encoding="utf-8"))
    assert manifest.get("tokens") is not None
    name = "inspect_corpus.ipynb"
    result = execute(nbformat.read(NOTEBOOKS / name, as_version=4), name, build, tmp_path)
    if result.failure is not None:
        pytest.fail(result.failure, pytrace=False)
    lengths = outputs_text(result.notebook, "lengths")
    assert "Measured: TiO's tokenizer" in lengths and "PROXY" not in lengths
    policy = outputs_text(result.notebook, "tokens-policy")
    assert f"over_limit: {manifest['tokens']['over_limit']}, limits 240 / 320" in policy


def test_repository_notebooks_are_stripped() -> None:
    """No outputs, no execution counts, no cell metadata but tags, and the notebook's
    metadata a plain python3 kernelspec (scripts/strip_notebooks.py makes them so)."""
    paths = sorted(NOTEBOOKS.glob("*.ipynb"))
    assert set(EXPECTED) <= {p.name for p in paths}
    for path in paths:
        nb = nbformat.read(path, as_version=nbformat.NO_CONVERT)
        nbformat.validate(nb)
        fix = f"{path.name}: run .venv/bin/python scripts/strip_notebooks.py"
        assert nb.metadata == PLAIN_METADATA, f"{fix} (metadata {dict(nb.metadata)})"
        for i, cell in enumerate(nb.cells):
            assert set(cell.metadata) <= {"tags"}, f"{fix} (cell {i} metadata)"
            if cell.cell_type == "code":
                assert cell.outputs == [], f"{fix} (cell {i} has outputs)"
                assert cell.execution_count is None, f"{fix} (cell {i} has an execution count)"
    check = subprocess.run(
        [sys.executable, str(STRIP), "--check", *map(str, paths)], capture_output=True, text=True
    )
    assert check.returncode == 0, check.stdout + check.stderr


@pytest.mark.slow
def test_strip_script_turns_an_executed_notebook_back_into_the_repository_one(
    executed: tuple[str, Executed], tmp_path: Path
) -> None:
    name, result = executed
    if result.failure is not None:
        pytest.skip(f"{name} did not execute (test_notebook_runs fails)")
    dirty = tmp_path / name
    nb = nbformat.from_dict(result.notebook)
    nb.metadata["widgets"] = {"state": {}}  # what Jupyter may save besides outputs
    nb.metadata["kernelspec"] = {"display_name": "venv", "language": "python", "name": "tio"}
    nbformat.write(nb, dirty)
    assert any(c.get("outputs") for c in nb.cells)
    check = subprocess.run([sys.executable, str(STRIP), "--check", str(dirty)], capture_output=True)
    assert check.returncode == 1
    subprocess.run([sys.executable, str(STRIP), str(dirty)], check=True, capture_output=True)
    assert dirty.read_bytes() == (NOTEBOOKS / name).read_bytes()


@pytest.mark.slow
def test_a_failing_cell_fails_with_its_error_and_the_network_is_closed(
    demo_build: Path, tmp_path: Path
) -> None:
    """The harness itself: the kernel runs in tmp_path with TIO_DATA_BUILD set, name
    lookups and connections to other hosts raise the guard's error, and a failure names
    the failing cell and carries its error."""
    nb = nbformat.v4.new_notebook(
        cells=[
            nbformat.v4.new_code_cell(
                "import os, socket\n"
                "print(os.environ['TIO_DATA_BUILD'], os.getcwd())\n"
                "try:\n"
                "    socket.getaddrinfo('example.org', 443)\n"
                "except OSError as exc:\n"
                "    print(exc)",
                id="a",
            ),
            nbformat.v4.new_code_cell(
                "import socket\nsocket.create_connection(('192.0.2.1', 80), timeout=5)", id="b"
            ),
            nbformat.v4.new_code_cell("print('never')", id="c"),
        ]
    )
    result = execute(nb, "probe.ipynb", demo_build, tmp_path)
    assert outputs_text(result.notebook, "a") == (
        f"{demo_build} {tmp_path}\n"  # the build it was given; it runs in tmp_path
        "no network in a notebook test: lookup of 'example.org' refused\n"
    )
    assert result.failure is not None
    assert result.failure.startswith("notebooks/probe.ipynb: cell 1 (id b) failed:")
    assert "no network in a notebook test: connect to ('192.0.2.1', 80) refused" in result.failure
    assert outputs_text(result.notebook, "c") == ""


@pytest.mark.slow
@pytest.mark.parametrize(
    ("text", "error"),
    [
        ('{"cells": ', "not JSON"),
        ('{"nbformat": 3, "cells": []}', "not a version-4 notebook"),
        ('{"nbformat": 4, "nbformat_minor": 5, "metadata": {}}', "no list of cells"),
        ('{"nbformat": 4, "nbformat_minor": 5, "cells": []}', "'metadata' is a required"),
    ],
)
def test_strip_script_refuses_what_is_not_a_notebook(text: str, error: str, tmp_path: Path) -> None:
    path = tmp_path / "x.ipynb"
    path.write_text(text, encoding="utf-8")
    run = subprocess.run([sys.executable, str(STRIP), str(path)], capture_output=True, text=True)
    assert run.returncode == 2
    assert run.stderr.startswith(f"{path}: ") and error in run.stderr
    assert len(run.stderr.strip().splitlines()) == 1
    assert path.read_text(encoding="utf-8") == text
