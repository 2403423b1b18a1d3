"""The layering of docs/architecture.md, checked on the source: every import of a project module,
function-level ones included, follows the allowed arrows, and no module imports itself back
through any chain (no cycle)."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("perception_common", "r2snet", "cloud_tasknet", "robot_agent", "adapter_registry", "fleet")

# Which layers a layer may import (besides itself), as docs/architecture.md's tables say. A layer
# is a top-level package, or a sub-package of fleet; a dotted entry allows that module only.
ALLOWED: dict[str, set[str]] = {
    "perception_common": set(),
    "adapter_registry": {"perception_common.private_files", "perception_common.safe_text"},
    "r2snet": {"perception_common"},
    "cloud_tasknet": {"perception_common"},
    "robot_agent": {"perception_common", "r2snet", "cloud_tasknet.client"},
    "fleet.sim": {"perception_common"},
    "fleet.security": {"perception_common"},
    "fleet.labelling": {"fleet.sim", "perception_common"},
    "fleet.pipelines": {"fleet.sim", "cloud_tasknet", "r2snet", "perception_common"},
    "fleet.experiments": {"fleet.sim", "fleet.labelling", "cloud_tasknet", "r2snet", "perception_common"},
    "fleet.services": {"fleet.security", "adapter_registry", "cloud_tasknet.client", "r2snet", "perception_common"},
    "fleet.demo": {"fleet.services", "fleet.security", "fleet.sim", "fleet.labelling", "r2snet", "perception_common"},
    "fleet.cli": {"*"},
    "fleet": {"*"},  # fleet/__init__.py and fleet/__main__.py
}


def project_modules(root: Path = ROOT) -> dict[str, Path]:
    """Dotted module name -> file, for every module of the project's packages."""
    modules = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def imported_modules(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules that ``module`` imports anywhere in its body (functions included).
    ``from pkg import name`` counts as importing ``pkg.name`` where that is a module, else ``pkg``."""
    found = set()
    is_package = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name in modules)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative import: resolve against this module's package
                package = module.split(".") if is_package else module.split(".")[:-1]
                package = package[: len(package) - node.level + 1]
                base = ".".join(package + ([base] if base else []))
            for alias in node.names:
                if f"{base}.{alias.name}" in modules:
                    found.add(f"{base}.{alias.name}")
                elif base in modules:
                    found.add(base)
    found.discard(module)
    return found


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    modules = project_modules(root)
    return {m: imported_modules(m, p, modules) for m, p in modules.items()}


def layer_of(module: str) -> str:
    parts = module.split(".")
    if parts[0] == "fleet" and len(parts) > 1 and f"fleet.{parts[1]}" in ALLOWED:
        return f"fleet.{parts[1]}"
    return parts[0]


def may_import(importer: str, imported: str) -> bool:
    layer, target = layer_of(importer), layer_of(imported)
    allowed = ALLOWED[layer]
    return target == layer or "*" in allowed or target in allowed or any(
        imported == a or imported.startswith(a + ".") for a in allowed)


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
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
    return found


def test_the_walk_sees_function_level_and_relative_imports(tmp_path):
    (tmp_path / "r2snet").mkdir()
    (tmp_path / "r2snet" / "__init__.py").write_text("")
    (tmp_path / "r2snet" / "a.py").write_text("def f():\n    from r2snet import b\n")
    (tmp_path / "r2snet" / "b.py").write_text("from .a import f\n")
    graph = import_graph(tmp_path)
    assert graph["r2snet.a"] == {"r2snet.b"} and graph["r2snet.b"] == {"r2snet.a"}
    assert cycles(graph) == [["r2snet.a", "r2snet.b"]]


def test_layer_rules_refuse_an_upward_import():
    assert not may_import("perception_common.boxes", "r2snet.model")
    assert not may_import("robot_agent.agent", "cloud_tasknet.responder")
    assert may_import("robot_agent.agent", "cloud_tasknet.client")
    assert not may_import("fleet.services.worker", "robot_agent.agent")
    assert may_import("fleet.cli.main", "robot_agent.agent")


@pytest.fixture(scope="module")
def project_graph() -> dict[str, set[str]]:
    """The project's import graph, parsed once for the checks below (each parse reads every
    module of the tree: ~1 s of one core)."""
    return import_graph()


def test_no_import_cycle_among_the_project_modules(project_graph):
    assert cycles(project_graph) == []


def test_every_import_follows_the_architecture(project_graph):
    graph = project_graph
    assert {layer_of(m) for m in graph} <= set(ALLOWED), "a new layer: add it to docs/architecture.md and ALLOWED"
    wrong = sorted(f"{m} -> {t}" for m, targets in graph.items() for t in targets if not may_import(m, t))
    assert wrong == []


@pytest.mark.parametrize("side", ["cloud_tasknet", "adapter_registry", "fleet.services", "fleet.pipelines",
                                  "fleet.experiments", "fleet.demo"])
def test_the_cloud_side_never_imports_the_robot_agent(side, project_graph):
    assert not [m for m, targets in project_graph.items() if layer_of(m) == side
                for t in targets if t.startswith("robot_agent")]
