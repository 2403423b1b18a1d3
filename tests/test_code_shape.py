"""The project's code stays in pieces a reader can hold: no class over 300 lines and no function
over 80 (a function's lines run from its ``def`` to its last line, docstring and comments
included; a class's include its methods).

The renderer (fleet/sim/render.py) is left out: ``render_frame`` draws one frame in one pass
and reads best that way.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("perception_common", "r2snet", "cloud_tasknet", "robot_agent", "fleet", "adapter_registry")
EXCLUDED_FILES = {"fleet/sim/render.py"}
# Alembic migrations are history: a migration, once released, is never edited.
EXCLUDED_FOLDERS = ("adapter_registry/migrations/versions/",)
MAX_CLASS_LINES = 300
MAX_FUNCTION_LINES = 80

def _definitions(tree: ast.AST, prefix: str = ""):
    """(qualified name, node) of every class and function, nested ones included."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, (ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            name = f"{prefix}{node.name}"
            yield name, node
            yield from _definitions(node, name + ".")
        else:
            yield from _definitions(node, prefix)


def offenders(root: Path = ROOT) -> dict[str, int]:
    """{"path:qualified name": lines} of every class and function over its limit in the
    packages under ``root``."""
    found = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            if rel in EXCLUDED_FILES or rel.startswith(EXCLUDED_FOLDERS):
                continue
            for name, node in _definitions(ast.parse(path.read_text(), filename=rel)):
                lines = node.end_lineno - node.lineno + 1
                limit = MAX_CLASS_LINES if isinstance(node, ast.ClassDef) else MAX_FUNCTION_LINES
                if lines > limit:
                    found[f"{rel}:{name}"] = lines
    return found


@pytest.fixture(scope="module")
def found() -> dict[str, int]:
    return offenders()


def test_no_class_or_function_over_its_limit(found):
    assert not found, (f"over {MAX_CLASS_LINES} lines (class) or {MAX_FUNCTION_LINES} (function); split them: "
                       + ", ".join(f"{k} ({v} lines)" for k, v in sorted(found.items())))


def test_the_walk_finds_long_definitions_nested_or_not(tmp_path):
    """A fake tree: a method over the limit inside a short class, a class over its limit, a short
    function, and a long function in the renderer (left out)."""
    long_body = "".join(f"        x{i} = {i}\n" for i in range(MAX_FUNCTION_LINES))
    methods = "".join(f"    def m{i}(self):\n        return {i}\n\n" for i in range(MAX_CLASS_LINES // 3 + 1))
    (tmp_path / "fleet" / "sim").mkdir(parents=True)
    (tmp_path / "fleet" / "a.py").write_text(f"class Short:\n    def method(self):\n{long_body}\n\ndef short():\n    return 1\n\n\n"
                                             f"class Long:\n{methods}")
    (tmp_path / "fleet" / "sim" / "render.py").write_text(f"def render_frame():\n{long_body}")
    assert offenders(tmp_path) == {"fleet/a.py:Short.method": MAX_FUNCTION_LINES + 1,
                                   "fleet/a.py:Long": 1 + 3 * (MAX_CLASS_LINES // 3 + 1) - 1}


def _bound_names(tree: ast.Module) -> set[str]:
    """Names a module binds at its top level (definitions, assignments, imports)."""
    names = set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            for target in node.targets if isinstance(node, ast.Assign) else [node.target]:
                names.update(n.id for n in ast.walk(target) if isinstance(n, ast.Name))
    return names


def _declared_all(tree: ast.Module) -> list[str] | None:
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets):
            return [e.value for e in node.value.elts]  # type: ignore[attr-defined]
    return None


def test_every_module_says_what_it_exports():
    """Each module (package __init__ and __main__ aside) declares ``__all__``, and every name in
    it exists there."""
    missing, unbound = [], []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if path.name in ("__init__.py", "__main__.py") or rel.startswith("adapter_registry/migrations/"):
                continue
            tree = ast.parse(path.read_text(), filename=rel)
            declared = _declared_all(tree)
            if declared is None:
                missing.append(rel)
            else:
                unbound += [f"{rel}:{name}" for name in declared if name not in _bound_names(tree)]
    assert not missing, f"no __all__ in: {', '.join(missing)}"
    assert not unbound, f"__all__ names what the module does not define: {', '.join(unbound)}"
