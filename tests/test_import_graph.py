"""Imports only point down: the package's import graph (every ``tio_data`` import of
every module, function-local and ``TYPE_CHECKING`` ones included, parsed with ``ast``)
has no cycle, and a module imports only its own package and the layers below it."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "tio_data"

# The layers, bottom first; a module may import its own layer and the layers before it.
# Names of one tuple are one layer of independent packages: none imports another.
# ``tio_data`` is the package's __init__ (its version).
LAYERS: tuple[tuple[str, ...], ...] = (
    ("tio_data", "errors"),
    ("io",),  # bytes: files, confined reads, readers, the shard tar writer, JPEG codecs
    ("core",),  # the domain model: records, samples, boxes, text, images, token lengths
    ("prompts",),  # the prompt language and the task registry
    ("config",),  # the recipe (names the tasks, so above prompts)
    ("adapters",),  # one module per source: records from the official files
    ("outputs",),  # the files of a build folder: written by the pipeline, read by tools
    ("pipeline",),  # scan, images, plan, write, finalize; executors; object store
    ("tools", "loaders", "demo"),  # on finished builds / for trainers / demo sources
    ("cli",),
)
RANK = {name: i for i, layer in enumerate(LAYERS) for name in layer}

# What the layer above the pipeline (tools, loaders, demo) may use of it: only the export,
# which writes a folder as a build does, uses the output folder's rules and the work
# folder. The files a build writes are the outputs layer's (shard files, names, manifest).
PIPELINE_FOR_TOOLS = frozenset({"tio_data.pipeline.outdir", "tio_data.pipeline.workdir"})


@functools.cache
def module_names() -> dict[str, Path]:
    names = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        names[".".join(parts)] = path
    return names


def imports_of(path: Path, modules: dict[str, Path]) -> set[str]:
    """The tio_data modules ``path`` imports, anywhere in the file (a function-local
    import hid a cycle once). ``from pkg import name`` is the module ``pkg.name`` when
    that is a module, else ``pkg``."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.split(".")[0] == "tio_data")
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] != "tio_data":
                continue
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                found.add(sub if sub in modules else node.module)
        elif isinstance(node, ast.ImportFrom):  # relative: not used in this package
            raise AssertionError(f"{path}: relative import; write tio_data.… in full")
    return found


@functools.cache
def graph() -> dict[str, set[str]]:
    modules = module_names()
    edges = {}
    for name, path in modules.items():
        targets = imports_of(path, modules) - {name}
        unknown = targets - modules.keys()
        assert not unknown, f"{name} imports modules that do not exist: {sorted(unknown)}"
        edges[name] = targets
    return edges


def layer_of(module: str) -> str:
    parts = module.split(".")
    return parts[0] if len(parts) == 1 else parts[1]


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_every_package_has_a_layer() -> None:
    layers = {layer_of(m) for m in module_names()}
    assert layers == set(RANK), (
        f"not in LAYERS: {sorted(layers - set(RANK))}; gone: {sorted(set(RANK) - layers)}"
    )


def a_cycle(edges: dict[str, set[str]], component: list[str]) -> list[str]:
    """One shortest cycle through the component's first module (breadth first)."""
    start, inside = component[0], set(component)
    paths = {start: [start]}
    queue = [start]
    while queue:
        v = queue.pop(0)
        for w in sorted(edges[v] & inside):
            if w == start:
                return [*paths[v], start]
            if w not in paths:
                paths[w] = [*paths[v], w]
                queue.append(w)
    raise AssertionError(f"not a cycle: {component}")


def test_no_import_cycle() -> None:
    edges = graph()
    shown = [
        f"{' -> '.join(a_cycle(edges, c))}  (a cycle of the {len(c)} modules {', '.join(c)})"
        for c in cycles(edges)
    ]
    assert not shown, "import cycles:\n" + "\n".join(shown)


def test_imports_only_point_down() -> None:
    up = [
        f"{a} -> {b}  ({layer_of(a)} may not import {layer_of(b)})"
        for a, targets in sorted(graph().items())
        for b in sorted(targets)
        if layer_of(a) != layer_of(b) and RANK[layer_of(b)] >= RANK[layer_of(a)]
    ]
    assert not up, "imports that do not point down:\n" + "\n".join(up)


def test_tools_reach_the_pipeline_only_through_its_contracts() -> None:
    reach = [
        f"{a} -> {b}"
        for a, targets in sorted(graph().items())
        if RANK[layer_of(a)] == RANK["tools"]
        for b in sorted(targets)
        if layer_of(b) == "pipeline" and b not in PIPELINE_FOR_TOOLS
    ]
    assert not reach, "beyond the pipeline's contracts (PIPELINE_FOR_TOOLS):\n" + "\n".join(reach)


def test_the_check_sees_what_it_must() -> None:
    """The graph holds a function-local import (the Ray executor's, imported only when
    asked for) and a TYPE_CHECKING one; the cycle finder finds a planted cycle."""
    edges = graph()
    assert "tio_data.pipeline.executors.ray" in edges["tio_data.pipeline.executors"]
    assert "tio_data.pipeline.executors.spec" in edges["tio_data.pipeline.executors.ray"]
    planted = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(planted) == [["a", "b", "c"]]
    assert a_cycle(planted, ["a", "b", "c"]) == ["a", "b", "c", "a"]


def test_every_model_has_the_one_strict_base() -> None:
    """One strict base (core/models.py): a model on plain BaseModel would drop a
    misspelt key silently."""
    offenders = []
    for name, path in module_names().items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ClassDef) and name != "tio_data.core.models":
                bases = {b.id for b in node.bases if isinstance(b, ast.Name)}
                bases |= {b.attr for b in node.bases if isinstance(b, ast.Attribute)}
                if "BaseModel" in bases:
                    offenders.append(f"{name}.{node.name}")
    assert not offenders, f"models on BaseModel, not core.models.StrictModel: {offenders}"


def test_pipeline_functions_read_as_their_steps() -> None:
    """No function of the pipeline over about 60 lines: a stage body is its steps."""
    long = []
    for name, path in module_names().items():
        if name.startswith("tio_data.pipeline"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    lines = (node.end_lineno or node.lineno) - node.lineno + 1
                    if lines > 64:
                        long.append(f"{name}.{node.name}: {lines} lines")
    assert not long, long
