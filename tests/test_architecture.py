"""The package's import graph: no cycles, and every import runs down the layers (``LAYERS``).

Read with the stdlib ``ast`` (nothing is imported): every ``import`` and ``from ... import`` in a
module, at module level, inside functions or under ``if TYPE_CHECKING:``, relative ones resolved
against the module's package. ``from package import name`` counts as an import of
``package.name`` when that is a module.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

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
            # a module's own packages ("from parrender.x import y" in parrender.x.z) are imported
            # before it, so they are no edge (a cycle through them is not one)
            if target.startswith(PACKAGE) and target != name and not name.startswith(target + "."):
                found.add(target)
    return found


LAYERS: tuple[tuple[str, ...], ...] = (
    ("__main__",),
    ("cli",),
    ("commands",),
    ("view", "measure"),
    ("cluster", "parallel"),
    ("config",),
    ("balance",),
    ("decomp",),
    ("render",),
    ("mesh",),
    ("knobs", "errors", "text", "fileio", "stopping", ""),
)
"""The package's layers, top first, each a tuple of top-level modules or packages (``""``: the
package's own ``__init__``). A module may import modules of its own layer and of the layers below
it, never above: the command line on the commands, the commands on the applications (viewer,
measurements), those on the engines (one machine, a cluster), the engines on the config that
describes them, the config on the equalizers, the decompositions, drawing, and the meshes; at the
bottom the registries and helpers every layer reads (the knobs, ``ConfigError``, text, file output).
A layer that reads a type defined above it names what it reads as a ``typing.Protocol`` of its own
(``decomp.compound.PlanConfig``, ``balance.load.BalancedConfig``) instead of importing it."""


def layer_of(name: str) -> int:
    """Index in ``LAYERS`` of module ``name`` (0: the top); KeyError for a module no layer holds."""
    parts = name.split(".")
    top = parts[1] if len(parts) > 1 else ""
    for index, layer in enumerate(LAYERS):
        if top in layer:
            return index
    raise KeyError(f"{name}: in no layer of LAYERS ({PACKAGE}.{top} needs a place there)")


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """``"a imports b (layer i above j)"`` for every import of a higher layer, sorted."""
    return sorted(
        f"{name} imports {target} ({'/'.join(LAYERS[layer_of(target)]) or PACKAGE} above "
        f"{'/'.join(LAYERS[layer_of(name)]) or PACKAGE})"
        for name, targets in graph.items()
        for target in targets
        if layer_of(target) < layer_of(name)
    )


@functools.cache
def import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports (parsed once per session; the tests only read it)."""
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
    assert "parrender.config" in graph["parrender.parallel.worker"]  # inside auto_leaf_budget


def test_the_graph_sees_imports_under_type_checking(tmp_path):
    module = tmp_path / "m.py"
    module.write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from parrender.cli import main\n"
    )
    assert imports_of("parrender.mesh.m", module, {"parrender.cli", "parrender.mesh.m"}) == {"parrender.cli"}


def test_every_module_has_a_layer():
    for name in module_names():
        layer_of(name)  # KeyError names the module and the missing entry
    with pytest.raises(KeyError, match="parrender.newpart"):
        layer_of("parrender.newpart.thing")


def test_upward_imports_names_an_import_of_a_higher_layer():
    graph = {
        "parrender.decomp.compound": {"parrender.parallel.pixels", "parrender.render.camera"},
        "parrender.parallel.engine": {"parrender.config", "parrender.knobs", "parrender.parallel.shm"},
        "parrender.knobs": {"parrender"},
        "parrender.mesh.model": {"parrender.commands.args"},
    }
    assert upward_imports(graph) == [
        "parrender.decomp.compound imports parrender.parallel.pixels (cluster/parallel above decomp)",
        "parrender.mesh.model imports parrender.commands.args (commands above mesh)",
    ]


def test_no_import_runs_up_the_layers():
    upward = upward_imports(import_graph())
    assert not upward, "imports up the layers (see LAYERS):\n" + "\n".join(upward)


def test_the_config_offers_exactly_the_registered_strategies():
    # config.py sits below parallel/, so it names the strategies itself; the registry implements them
    from parrender.config import COMPOSITING
    from parrender.parallel.compositing.registry import STRATEGIES

    assert COMPOSITING == tuple(STRATEGIES)


def test_a_module_importing_its_own_package_is_no_edge():
    graph = import_graph()
    # cluster/compositing/registry.py: "from parrender.cluster.compositing import binary_swap, ..."
    assert "parrender.cluster.compositing.binary_swap" in graph["parrender.cluster.compositing.registry"]
    assert "parrender.cluster.compositing" not in graph["parrender.cluster.compositing.registry"]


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
    below = ("parallel", "render", "decomp", "mesh", "balance", "knobs", "config", "errors", "fileio", "text")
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
