"""The import graph of ``lady``: no module imports, directly or through others, a module that imports it.

Every ``import lady...`` / ``from lady... import`` counts, at the top of a module or inside a function
(a function-level import only hides a circle from the interpreter, not from a reader); imports under
``if TYPE_CHECKING:`` do not, since they never run.
"""

from __future__ import annotations

import ast
from pathlib import Path

import lady

SRC = Path(lady.__file__).resolve().parent


def _module_names() -> dict[str, Path]:
    out = {}
    for path in sorted(SRC.rglob("*.py")):
        parts = ("lady", *path.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imported(tree: ast.AST, module: str, is_package: bool) -> list[str]:
    """Dotted names that ``module`` imports (``from a import b`` gives ``a.b`` and ``a``)."""
    names: list[str] = []
    package = module if is_package else module.rpartition(".")[0]

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            names.extend(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            names.append(base)
            names.extend(f"{base}.{a.name}" for a in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return names


def import_graph() -> dict[str, set[str]]:
    """``{module: {lady modules it imports}}`` over every module of the installed ``lady`` sources."""
    modules = _module_names()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        for name in _imported(tree, module, path.name == "__init__.py"):
            if name in modules and name != module:
                graph[module].add(name)
            # ``from lady.data import cache`` names the module ``lady.data.cache``, and also runs
            # ``lady.data`` (the package): both edges are real
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                connect(w)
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
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    return cycles


def test_the_checker_finds_a_circle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert import_cycles(graph) == [["a", "b", "c"]]
    assert import_cycles({"a": {"b"}, "b": set()}) == []
    tree = ast.parse(
        "from typing import TYPE_CHECKING\n"
        "from lady.data import cache\n"
        "from . import schema\n"
        "if TYPE_CHECKING:\n    from lady.synth.world import World\n"
        "def f():\n    import lady.sim.metrics\n"
    )
    names = _imported(tree, "lady.data.index", is_package=False)
    assert {"lady.data.cache", "lady.data.schema", "lady.sim.metrics"} <= set(names)
    assert "lady.synth.world" not in names


def test_no_module_import_circle():
    graph = import_graph()
    assert len(graph) > 50 and graph["lady.data.windows"]  # the walk saw the package
    cycles = import_cycles(graph)
    assert not cycles, "import circles (each a set of modules that import each other):\n" + "\n".join(
        "  " + ", ".join(c) for c in cycles
    )
