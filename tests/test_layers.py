"""The package's layers, read from the source with ast (imports inside functions count as well): a module
imports only from its own layer or the layers below it, sim < tasks < train < runs < search < api, report,
cli, with the top-level modules (config, provenance, run_layout) under them all; the layers above the task
reach the simulator only through it; and no modules import each other in a circle."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "racelab"

#: Layer of each subpackage; a module of racelab/ itself (config, provenance, run_layout) is layer 0.
LAYERS = {"sim": 1, "tasks": 2, "train": 3, "runs": 4, "search": 5, "api": 6, "report": 6, "cli": 6}
#: Imports of the simulator from above the task layer, with why.
SIM_ALLOWED = {("racelab.cli", "racelab.sim.bench")}  # `platform bench sim` measures the simulator itself


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, name: str) -> set[str]:
    """The racelab modules `path` imports (`from racelab.x import y` counts racelab.x.y where that is a module)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.split(".")[0] == "racelab")
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1])
                source = f"{base}.{node.module}" if node.module else base
            else:
                source = node.module or ""
            if source.split(".")[0] != "racelab":
                continue
            found.add(source)
            found.update(f"{source}.{a.name}" for a in node.names if f"{source}.{a.name}" in MODULES)
    return {m for m in found if m in MODULES}


MODULES = {module_name(p): p for p in PACKAGE.rglob("*.py")}
IMPORTS = {name: imported_modules(path, name) for name, path in MODULES.items()}


def layer(name: str) -> int:
    parts = name.split(".")
    if len(parts) == 1:
        return 0
    return LAYERS.get(parts[1], 0)


def test_every_subpackage_has_a_layer():
    subpackages = {p.parent.name for p in PACKAGE.glob("*/__init__.py")} | {"cli"}
    assert subpackages == set(LAYERS)


@pytest.mark.parametrize("name", sorted(MODULES))
def test_a_module_imports_only_its_own_layer_and_those_below(name):
    upward = sorted(m for m in IMPORTS[name] if layer(m) > layer(name))
    assert not upward, f"{name} (layer {layer(name)}) imports from above: {upward}"


@pytest.mark.parametrize("name", sorted(n for n in MODULES if layer(n) > LAYERS["tasks"]))
def test_the_layers_above_the_task_reach_the_simulator_through_it(name):
    direct = sorted(m for m in IMPORTS[name] if m.startswith("racelab.sim") and (name, m) not in SIM_ALLOWED)
    assert not direct, f"{name} imports the simulator directly: {direct} (use racelab.tasks)"


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of `graph` (module → the modules it imports), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_no_modules_import_each_other_in_a_circle():
    # Importing racelab.x.y runs racelab/x/__init__.py first, whatever the importer: an edge from a module to a
    # package it is part of says nothing about the module's own dependencies, and is left out.
    graph = {n: {m for m in deps if m != n and not n.startswith(m + ".")} for n, deps in IMPORTS.items()}
    circle = _cycle(graph)
    assert circle is None, " -> ".join(circle)


def test_the_circle_finder_finds_a_circle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_imports_are_read_from_functions_too():
    evaluate = IMPORTS["racelab.train.evaluate"]
    assert "racelab.train.onnx_policy" in evaluate  # imported inside _Policy.__init__
