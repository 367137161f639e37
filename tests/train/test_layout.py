"""The package layout: no module and no package imports another in a circle; train/ imports cvmrdesc,
never the other way; cvmrdesc/ never imports torch. Read with ast, every import counted (also those
inside functions)."""

import ast
from pathlib import Path

from tests.helpers import REPO

PACKAGES = ("cvmrdesc", "train")


def module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (``from package import module`` names the module)."""
    modules = {module_name(p): p for package in PACKAGES for p in (REPO / package).rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets |= {f"{node.module}.{alias.name}" for alias in node.names} | {node.module}
        graph[name] = {t for t in targets if t in modules and t != name}
    return graph


def cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` (its nodes in order), or None when it is acyclic."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for target in sorted(graph.get(node, ())):
            if state.get(target) == 1:
                return path[path.index(target) :] + [target]
            if target not in state and (found := visit(target)):
                return found
        state[node] = 2
        path.pop()
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def unit_of(module: str, depth: int) -> str:
    """The first ``depth`` parts of a module name: its top-level package (1), or within train/ its
    sub-package or top-level module (2: train.data, train.evaluate, train.geometry, ...)."""
    return ".".join(module.split(".")[:depth])


def units_graph(depth: int) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for module, targets in import_graph().items():
        unit = unit_of(module, depth)
        graph.setdefault(unit, set()).update({unit_of(t, depth) for t in targets} - {unit})
    return graph


def test_no_module_imports_another_in_a_circle():
    assert cycle(import_graph()) is None


def test_no_package_imports_another_in_a_circle():
    assert cycle(units_graph(1)) is None  # cvmrdesc and train
    assert cycle(units_graph(2)) is None  # train.data, train.evaluate and train's modules


def test_cvmrdesc_never_imports_train_or_torch():
    for path in (REPO / "cvmrdesc").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            names += [node.module] if isinstance(node, ast.ImportFrom) and node.module else []
            assert not [n for n in names if n.split(".")[0] in ("train", "torch")], path


def test_the_cycle_finder_finds_cycles():
    assert cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert cycle({"a": {"b"}, "b": set()}) is None
