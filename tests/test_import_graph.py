"""The import graph of the two packages: no cycle between modules, none between the subpackages of slamscale, and
slamscale never imports tracker outside slamscale/cli (the composition root).

Read statically (every ``import`` anywhere in a module, also inside functions; ``if TYPE_CHECKING:`` blocks excepted,
they never run), so a cycle hidden in a function-local import fails too.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("slamscale", "tracker")


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imported_names(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """Every module of ``modules`` that ``name`` imports (a package's parents count: importing a.b.c runs a.b)."""
    names: set[str] = set()
    is_package = path.name == "__init__.py"

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                for other in child.orelse:
                    visit_node(other)
            else:
                visit_node(child)

    def visit_node(node: ast.AST) -> None:
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[:len(base) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            for alias in node.names:  # "from pkg import submodule" imports the submodule
                names.add(f"{module}.{alias.name}" if f"{module}.{alias.name}" in modules else module)
        else:
            visit(node)

    visit(ast.parse(path.read_text(encoding="utf-8"), str(path)))
    found = set()
    for imported in names:
        parts = imported.split(".")
        for k in range(1, len(parts) + 1):  # the module itself (or its nearest known parent) and its packages
            candidate = ".".join(parts[:k])
            if candidate in modules and candidate != name and not name.startswith(candidate + "."):
                found.add(candidate)
    return found


@functools.lru_cache(maxsize=1)
def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imported_names(name, path, modules) for name, path in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one node (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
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
                    out.append(sorted(component))
    return out


def _describe(graph: dict[str, set[str]], cycles: list[list[str]]) -> str:
    lines = []
    for component in cycles:
        members = set(component)
        lines.append(" <-> ".join(component) + ": " + "; ".join(
            f"{a} imports {', '.join(sorted(graph[a] & members))}" for a in component))
    return "\n".join(lines)


def _unit(module: str) -> str:
    """The layer a module belongs to: tracker, a subpackage of slamscale, or a top-level slamscale module."""
    parts = module.split(".")
    return "tracker" if parts[0] == "tracker" else ".".join(parts[:2])


def test_the_cycle_finder_finds_a_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_between_modules():
    graph = _graph()
    assert len(graph) > 100 and "slamscale.calibration.models" in graph["slamscale.calibration"]
    cycles = _cycles(graph)
    assert not cycles, "import cycles:\n" + _describe(graph, cycles)


def test_no_import_cycle_between_subpackages():
    packages: dict[str, set[str]] = {}
    for module, imported in _graph().items():
        packages.setdefault(_unit(module), set()).update(_unit(m) for m in imported if _unit(m) != _unit(module))
    for imported in list(packages.values()):
        for unit in imported:
            packages.setdefault(unit, set())
    cycles = _cycles(packages)
    assert not cycles, "import cycles between packages:\n" + _describe(packages, cycles)


def test_slamscale_imports_tracker_only_in_the_cli():
    wrong = {module: sorted(m for m in imported if m.split(".")[0] == "tracker")
             for module, imported in _graph().items()
             if module.split(".")[0] == "slamscale" and not module.startswith("slamscale.cli")}
    assert not {k: v for k, v in wrong.items() if v}
