"""The packages' layers run one way: a module imports only its own layer and the layers
below it, and no modules import each other in a circle, not even for types.

Every import statement counts, wherever it stands (a function body, ``TYPE_CHECKING``).
The layers, lowest first, are the ones docs/architecture.md's package layout names.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: lowest first; a module's layer is the longest prefix of its name listed here
LAYERS: tuple[tuple[str, ...], ...] = (
    ("agents.arrays", "agents.errors", "agents.values", "agents.tomlfiles"),
    ("agents.geometry",),
    ("agents.control",),
    ("agents.net",),
    ("agents.hearing",),
    ("agents.machine",),
    ("agents.node",),
    ("faults.plan", "faults.plans"),
    ("faults.link", "faults.process"),
    ("faults.runtime", "faults.remote", "faults.agent"),
    ("sim.world", "sim.scenarios"),
    ("sim.record",),
    ("sim.node",),
    ("sim.launch",),
    ("sim.bench",),
    ("sim.cli",),
)
PACKAGES = ("agents", "sim", "faults")


def _modules() -> dict[str, Path]:
    """Every module of the three packages, by dotted name (a package by its own)."""
    found = {}
    for top in PACKAGES:
        for path in (ROOT / top).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            found[name] = path
    return found


def _imports(path: Path, known: dict[str, Path]) -> set[str]:
    """The project's modules that one file imports (``from pkg import mod`` as pkg.mod)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                name = f"{node.module}.{alias.name}"
                out.add(name if name in known else node.module)
        elif isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
    return {name for name in out if name in known}


def _layer(name: str) -> int | None:
    """The index in LAYERS of a module's layer, None for a package's own __init__ above
    the layers (``agents``, ``sim``, ``faults``)."""
    best: tuple[int, int] | None = None
    for index, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if name == prefix or name.startswith(prefix + "."):
                if best is None or len(prefix) > best[0]:
                    best = (len(prefix), index)
    return None if best is None else best[1]


MODULES = _modules()
GRAPH = {name: _imports(path, MODULES) - {name} for name, path in MODULES.items()}


@pytest.mark.parametrize("name", sorted(MODULES))
def test_every_module_has_a_layer_and_imports_only_down(name: str) -> None:
    if name in PACKAGES:
        assert not GRAPH[name], f"{name}/__init__.py imports {sorted(GRAPH[name])}"
        return
    layer = _layer(name)
    assert layer is not None, f"{name} is in no layer of LAYERS: place it"
    upward = sorted(dep for dep in GRAPH[name] if (_layer(dep) or 0) > layer)
    assert not upward, f"{name} imports from layers above its own: {upward}"


def test_no_modules_import_each_other_in_a_circle() -> None:
    cycles = _cycles(GRAPH)
    assert not cycles, f"import cycles: {cycles}"


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components of more than one module, iteratively."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
            elif child not in index:
                index[child] = low[child] = len(index)
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(sorted(graph[child]))))
            elif child in on_stack:
                low[node] = min(low[node], index[child])
    return found


def test_the_cycle_finder_finds_a_circle() -> None:
    """The check above could fail: a made-up circle of three is found, a chain is not."""
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []
