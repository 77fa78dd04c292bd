"""The compound tree a config describes (after Equalizer): worker tasks and the compounds above them.

A node's ``place`` is its explicit part of its parent's share, in the parent mode's own key (a
``2d`` child's viewport, a ``db`` child's range, an ``eye`` child's eye), or None for an even
split; a compound's ``params`` are its mode's own settings (a ``2d`` grid). Only the mode reads
either (see ``decomp.modes``). A compound's ``balance`` is its own balance table (a
``config.BalanceSettings``, already resolved against what it inherits), or None when it takes its
parent's (the top-level ``[balance]`` at the root). ``node`` is the MPI rank a node's tasks run on in
a cluster config (``cluster.config``: a child without one inherits its parent's, the root's defaults to 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class TaskSpec:
    """A leaf of the compound tree: one worker process."""

    place: Any = None
    device: int | None = None
    node: int | None = None  # the MPI rank it runs on (cluster configs); None: its parent's


@dataclass(frozen=True)
class CompoundSpec:
    """An inner node of the compound tree: a mode dividing its share among its children."""

    mode: str
    children: tuple[CompoundSpec | TaskSpec, ...]
    place: Any = None
    params: Any = None
    node: int | None = None  # the MPI rank its tasks run on unless they name another; None: its parent's
    balance: Any = None


def count_tasks(node: CompoundSpec | TaskSpec) -> int:
    """Number of worker tasks (leaves) under ``node``."""
    if isinstance(node, TaskSpec):
        return 1
    return sum(count_tasks(child) for child in node.children)


def names_nodes(node: CompoundSpec | TaskSpec) -> bool:
    """Whether any compound or task under ``node`` (itself included) has a ``node`` key (a cluster config)."""
    if node.node is not None:
        return True
    return isinstance(node, CompoundSpec) and any(names_nodes(c) for c in node.children)
