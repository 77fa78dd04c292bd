"""Cluster configs: the ``node`` keys that place a compound's tasks on MPI ranks, checked against the ranks started.

A config is a cluster config when it has a ``[cluster]`` table or any ``node = R`` key (on a
compound or a task, as Equalizer configs name nodes). A node without one inherits its parent's;
the root's defaults to 0. Every task therefore runs on exactly one rank; rank 0 holds the output.

The ``[cluster]`` table (``config.ClusterSettings``: the strategy between ranks, radix-k's ``k``,
``interlace``, the frame timeout) is read with the rest of the config; the colour gather's
``color_transfer`` and the depth's ``depth_transfer`` are ``[engine]`` knobs.

What depends on the number of ranks started is checked by :func:`check_ranks` once MPI is up, and
the strategy's name by :func:`check_strategy` (nothing below ``cluster`` imports its registry).
"""

from __future__ import annotations

from dataclasses import dataclass

from parrender.decomp.modes.base import join_path
from parrender.decomp.nodes import CompoundSpec, TaskSpec


@dataclass(frozen=True)
class TaskNode:
    """Where one task of the plan runs: its rank and the config key path that decided it."""

    rank: int
    path: str  # the key path of the ``node`` key it got its rank from ("compound" for the root default)


def task_nodes(root: CompoundSpec | TaskSpec) -> tuple[TaskNode, ...]:
    """Every task's rank, in the plan's task order (``compile_plan``'s depth-first walk)."""
    out: list[TaskNode] = []

    def walk(node, path: str, inherited: TaskNode) -> None:
        here = inherited if node.node is None else TaskNode(node.node, join_path(path, "node"))
        if isinstance(node, TaskSpec):
            out.append(here)
            return
        for i, child in enumerate(node.children):
            walk(child, join_path(join_path(path, "children"), i), here)

    walk(root, "compound", TaskNode(0, "compound"))
    return tuple(out)


def check_ranks(source: str, nodes: tuple[TaskNode, ...], size: int) -> None:
    """Refuse, as a ``ValueError`` naming the file and the key, a config naming a rank that was not started."""
    named = sorted({n.rank for n in nodes})
    for n in nodes:
        if n.rank >= size:
            started = "1 rank (0)" if size == 1 else f"{size} ranks (0-{size - 1})"
            raise ValueError(
                f"{source}: {n.path}: rank {n.rank} does not exist: {started} started, and the config "
                f"names {len(named)} rank{'s' if len(named) > 1 else ''} "
                f"({', '.join(map(str, named))}): start it with mpiexec -n {named[-1] + 1}"
            )


def check_strategy(config) -> str:
    """The config's strategy between ranks (its ``cluster.compositing``, else the registry's default);
    a ``ValueError`` naming the file and the key for a name the registry does not hold."""
    from parrender.cluster.compositing.registry import DEFAULT_STRATEGY, STRATEGIES

    name = config.cluster.compositing or DEFAULT_STRATEGY
    if name not in STRATEGIES:
        raise ValueError(
            f"{config.source}: cluster.compositing: must be one of "
            f"{', '.join(repr(n) for n in STRATEGIES)}, got {name!r}"
        )
    return name
