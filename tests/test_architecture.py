"""The package's import graph: no cycles, and the commands sit on top of everything else.

Read with the stdlib ``ast`` (nothing is imported): every ``import`` and ``from ... import`` in a
module, at module level or inside functions, relative ones resolved against the module's package.
``from package import name`` counts as an import of ``package.name`` when that is a module.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = "parrender"
ROOT = Path(__file__).resolve().parents[1] / PACKAGE


def module_names() -> dict[str, Path]:
    """Every module of the package by dotted name (a package by its ``__init__``)."""
    names = {}
    for path in ROOT.rglob("*.py"):
        parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        names[".".join(parts)] = path
    return names


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The package modules that module ``name`` (file ``path``) imports, anywhere in its body."""
    is_package = path.name == "__init__.py"
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            targets = [module] + [f"{module}.{alias.name}" for alias in node.names]
        else:
            continue
        for target in targets:
            # "import a.b.c" runs a, a.b and a.b.c; the deepest package module is the edge that matters
            while target and target not in known:
                target = target.rpartition(".")[0]
            if target.startswith(PACKAGE) and target != name:
                found.add(target)
    return found


def import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports."""
    modules = module_names()
    known = set(modules)
    return {name: imports_of(name, path, known) for name, path in modules.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as ``[a, b, ..., a]``, or None (iterative depth-first search)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    for start in sorted(graph):
        if state.get(start):
            continue
        path, stack = [start], [iter(sorted(graph[start]))]
        state[start] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            elif not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph.get(nxt, ()))))
    return None


def test_the_graph_sees_function_level_and_relative_imports():
    graph = import_graph()
    assert "parrender.commands.bench" in graph["parrender.commands"]  # from parrender.commands import bench
    assert "parrender.render.quantize" in graph["parrender.render.renderer"]  # from .quantize import ...
    assert "parrender.parallel.engine" in graph["parrender.measure.benchmark"]  # inside run_benchmark
    assert "parrender.config" in graph["parrender.decomp.compound"]


def test_find_cycle_names_the_modules_of_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_only_the_command_line_imports_the_commands():
    offenders = sorted(
        f"{name} imports {target}"
        for name, targets in import_graph().items()
        if name != f"{PACKAGE}.cli" and not name.startswith(f"{PACKAGE}.commands")
        for target in targets
        if target == f"{PACKAGE}.commands" or target.startswith(f"{PACKAGE}.commands.")
    )
    assert not offenders, "; ".join(offenders)


def test_the_knob_registry_stays_light():
    # config loading imports the registry: it must not pull in numba or moderngl
    registry = ast.parse((ROOT / "knobs.py").read_text())
    imported = {
        alias.name.split(".")[0]
        for node in ast.walk(registry)
        if isinstance(node, ast.Import)
        for alias in node.names
    }
    imported |= {
        node.module.split(".")[0]
        for node in ast.walk(registry)
        if isinstance(node, ast.ImportFrom) and node.module
    }
    assert not imported & {"numba", "moderngl", "numpy", PACKAGE}, imported


def test_the_view_sits_on_top_beside_the_commands():
    # parrender.view is an application (a server over the engine): only the command line and its
    # command use it, and it uses the layers below it, never the commands (checked above)
    offenders = sorted(
        f"{name} imports {target}"
        for name, targets in import_graph().items()
        if not name.startswith(f"{PACKAGE}.view") and name != f"{PACKAGE}.commands.view"
        for target in targets
        if target == f"{PACKAGE}.view" or target.startswith(f"{PACKAGE}.view.")
    )
    assert not offenders, "; ".join(offenders)


def test_cluster_sits_beside_parallel():
    # cluster (ranks across machines) may use parallel/render/decomp/mesh and the registry below them;
    # nothing under it imports cluster, and cluster never imports measuring or command code
    graph = import_graph()
    below = ("parallel", "render", "decomp", "mesh", "balance", "knobs", "config", "fileio", "text")
    upward = sorted(
        f"{name} imports {target}"
        for name, targets in graph.items()
        if name.startswith(f"{PACKAGE}.cluster")
        for target in targets
        if target != PACKAGE
        and not target.startswith(f"{PACKAGE}.cluster")
        and not any(target == f"{PACKAGE}.{b}" or target.startswith(f"{PACKAGE}.{b}.") for b in below)
    )
    assert not upward, "; ".join(upward)
    downward = sorted(
        f"{name} imports {target}"
        for name, targets in graph.items()
        if any(name == f"{PACKAGE}.{b}" or name.startswith(f"{PACKAGE}.{b}.") for b in below)
        for target in targets
        if target.startswith(f"{PACKAGE}.cluster")
    )
    assert not downward, "; ".join(downward)
