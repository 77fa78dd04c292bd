"""The compound tree a config describes (after Equalizer): worker tasks and the compounds above them.

A node's ``place`` is its explicit part of its parent's share, in the parent mode's own key (a
``2d`` child's viewport, a ``db`` child's range, an ``eye`` child's eye), or None for an even
split; a compound's ``params`` are its mode's own settings (a ``2d`` grid). Only the mode reads
either (see ``decomp.modes``). A compound's ``balance`` is its own balance table (a
``config.BalanceSettings``, already resolved against what it inherits), or None when it takes its
parent's (the top-level ``[balance]`` at the root).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class TaskSpec:
    """A leaf of the compound tree: one worker process."""

    place: Any = None
    device: int | None = None


@dataclass(frozen=True)
class CompoundSpec:
    """An inner node of the compound tree: a mode dividing its share among its children."""

    mode: str
    children: tuple[CompoundSpec | TaskSpec, ...]
    place: Any = None
    params: Any = None
    balance: Any = None


def count_tasks(node: CompoundSpec | TaskSpec) -> int:
    """Number of worker tasks (leaves) under ``node``."""
    if isinstance(node, TaskSpec):
        return 1
    return sum(count_tasks(child) for child in node.children)
