"""The load equalizer (after Equalizer's ``loadEqualizer.cpp``): move every ``2d`` and ``db``
compound's splits each frame so that every worker's busy time matches its usage share.

:func:`balance_shares` is one compound's algorithm, a pure function of (its children's shares,
the last complete frame's busy times, ``EqualizerSettings``) -> shares:

* the workers form a binary split tree (each node's first half of the tasks to the left), and
  each node cuts its area in two: a ``2d`` node along the longer side of its rectangle, a ``db``
  node along its block of kd-tree leaves;
* the cost of any part of the frame is estimated from the last frame assuming uniform cost inside
  each old share (per pixel for ``2d``, per leaf for ``db``); the measured split is where the
  accumulated cost reaches the node's total times the left side's usage over the node's;
* the new split is ``damping * old + (1 - damping) * measured``, snapped to a multiple of
  ``boundary`` units (pixels, or leaves: a DB split always sits on a leaf start, so every leaf
  stays in exactly one range), and it stays at the old split when it would move by less than
  ``resistance`` units.

Because every node cuts its own region in two, the shares always tile the screen (2D) or partition
[0, 1) (DB) exactly, whatever the times say. :func:`balance_tree` runs it top-down over a
compound tree, a nested compound counting as one child of its parent (the sum of its tasks' times
and weights), then balancing its own tasks inside the part its parent gave it; ``eye`` compounds
move nothing. :class:`LoadEqualizer` holds the current shares for the engine, which attaches one to
its compound tree (:func:`equalizer_for`).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from parrender.decomp.nodes import CompoundSpec, TaskSpec
from parrender.decomp.share import Share
from parrender.mesh.tree import leaf_block

BALANCED_MODES = ("2d", "db")
"""Compound modes the load equalizer splits: screen tiles along the longer side, or kd-tree ranges."""


class EqualizerSettings(Protocol):
    """What the equalizer reads of a compound's balance table (``config.BalanceSettings``, the
    dataclass a config holds, checked where it is read; the equalizer sits below the config and
    names only the fields it uses). See the module's docstring for their meaning."""

    mode: str
    damping: float
    boundary: int
    resistance: float
    usage: tuple[float, ...] | None


class BalancedConfig(Protocol):
    """What :func:`equalizer_for` reads of a run's config (``config.Config``)."""

    balance: EqualizerSettings
    compound: CompoundSpec | TaskSpec

    def balances(self) -> bool:
        """Whether any compound's equalizer moves its split."""


COST_FLOOR = 1e-6
"""A uniform cost per unit (a fraction of the frame's mean cost per unit) added everywhere: a
share that took no time (empty, or all culled) still costs more the larger it gets, so the
accumulated cost strictly increases and every target has exactly one split."""


def _busy_times(busy: Sequence[float | None]) -> np.ndarray:
    """Seconds per task; no figure (a task with nothing to do), a negative or non-finite one is 0."""
    times = np.array([0.0 if b is None else b for b in busy], dtype=np.float64)
    times[~np.isfinite(times) | (times < 0.0)] = 0.0
    return times


class _Tiles:
    """The ``2d`` cost field: each old tile's time spread evenly over its pixels.

    Regions are ``(x0, y0, x1, y1)`` pixel rectangles; a split is a pixel column (axis 0) or row (1).
    """

    def __init__(self, shares: Sequence[Share], times: np.ndarray, root: Share):
        vp = np.array([s.viewport for s in shares], dtype=np.int64).reshape(-1, 4)
        self.lo = vp[:, :2]  # (n, 2) x0, y0
        self.hi = vp[:, :2] + vp[:, 2:]  # (n, 2) x1, y1
        area = vp[:, 2] * vp[:, 3]
        self.live = area > 0
        self.density = np.where(self.live, times / np.maximum(area, 1), 0.0)
        x, y, w, h = root.viewport
        self.root = (x, y, x + w, y + h)
        self.floor = COST_FLOOR * times.sum() / max(w * h, 1)

    def extent(self, region) -> tuple[int, int, int]:
        """(axis, first, last position) of the cut: across the longer side, x on a tie (Equalizer's rule)."""
        x0, y0, x1, y1 = region
        return (0, x0, x1) if x1 - x0 >= y1 - y0 else (1, y0, y1)

    def cumulative(self, region, axis: int) -> np.ndarray:
        """Estimated cost of the region left of (above) each position ``first .. last``."""
        other = 1 - axis
        lo, hi = region[axis], region[axis + 2]
        o_lo, o_hi = region[other], region[other + 2]
        across = np.clip(np.minimum(self.hi[:, other], o_hi) - np.maximum(self.lo[:, other], o_lo), 0, None)
        positions = np.arange(lo, hi + 1)
        along = np.clip(np.minimum(positions[None, :], self.hi[:, axis, None]) - np.maximum(self.lo[:, axis], lo)[:, None],
                        0, None)  # fmt: skip
        return (self.density * across) @ along + self.floor * (o_hi - o_lo) * (positions - lo)

    def old_split(self, region, axis: int, left: Sequence[int]) -> int:
        """Where the left tasks' old tiles ended along ``axis`` (the region's start when they had none)."""
        lo, hi = region[axis], region[axis + 2]
        ends = [int(self.hi[i, axis]) for i in left if self.live[i]]
        return min(max(max(ends), lo), hi) if ends else lo

    def cut(self, region, axis: int, at: int):
        """The two parts of ``region`` either side of position ``at``."""
        x0, y0, x1, y1 = region
        return ((x0, y0, at, y1), (at, y0, x1, y1)) if axis == 0 else ((x0, y0, x1, at), (x0, at, x1, y1))

    def share(self, old: Share, region) -> Share:
        """``old`` moved onto ``region``."""
        x0, y0, x1, y1 = region
        return dataclasses.replace(old, viewport=(x0, y0, x1 - x0, y1 - y0))


class _Leaves:
    """The ``db`` cost field: each old range's time spread evenly over the kd-tree leaves it drew.

    Regions are ``(first, end)`` leaf blocks; a split is a leaf index (axis 0, the only one).
    """

    def __init__(self, shares: Sequence[Share], times: np.ndarray, root: Share, leaf_starts: np.ndarray):
        self.starts = np.asarray(leaf_starts, dtype=np.float64)
        self.root_range = root.db_range
        self.root = leaf_block(self.starts, root.db_range)
        blocks = np.array([leaf_block(self.starts, s.db_range) for s in shares], dtype=np.int64).reshape(
            -1, 2
        )
        self.first, self.end = blocks[:, 0], blocks[:, 1]
        counts = self.end - self.first
        self.live = counts > 0
        # every leaf index of every block, and the per-leaf time of its block, in one scatter
        leaves = np.repeat(self.first - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        self.cost = np.zeros(len(self.starts), dtype=np.float64)
        np.add.at(
            self.cost, leaves, np.repeat(np.where(self.live, times / np.maximum(counts, 1), 0.0), counts)
        )
        self.cost += COST_FLOOR * times.sum() / max(self.root[1] - self.root[0], 1)

    def extent(self, region) -> tuple[int, int, int]:
        """(axis, first, end leaf) of the cut."""
        return 0, region[0], region[1]

    def cumulative(self, region, axis: int) -> np.ndarray:
        """Estimated cost of the region's leaves before each leaf index ``first .. end``."""
        return np.concatenate(([0.0], np.cumsum(self.cost[region[0] : region[1]])))

    def old_split(self, region, axis: int, left: Sequence[int]) -> int:
        """Where the left tasks' old blocks ended (the region's start when they had no leaf)."""
        ends = [int(self.end[i]) for i in left if self.live[i]]
        return min(max(max(ends), region[0]), region[1]) if ends else region[0]

    def cut(self, region, axis: int, at: int):
        """The two blocks either side of leaf ``at``."""
        return (region[0], at), (at, region[1])

    def share(self, old: Share, region) -> Share:
        """``old`` moved onto the leaf block ``region``: its range runs from leaf start to leaf start
        (the root's own ends at the root's ends, so the ranges partition it with no float seam)."""

        def edge(k: int) -> float:
            if k <= self.root[0]:
                return self.root_range[0]
            return self.root_range[1] if k >= self.root[1] else float(self.starts[k])

        return dataclasses.replace(old, db_range=(edge(region[0]), edge(region[1])))


def _snap(at: float, lo: int, hi: int, boundary: int) -> int:
    """``at`` rounded (half up) to ``lo`` plus a multiple of ``boundary``, inside [lo, hi]."""
    return min(max(lo + boundary * int(math.floor((at - lo) / boundary + 0.5)), lo), hi)


def _divide(
    space, region, tasks: list[int], usage: np.ndarray, settings: EqualizerSettings, out: list
) -> None:
    """Give ``tasks`` their parts of ``region``: one split here, then each half recursively."""
    if len(tasks) == 1:
        out[tasks[0]] = region
        return
    left, right = tasks[: len(tasks) // 2], tasks[len(tasks) // 2 :]
    axis, lo, hi = space.extent(region)
    at = lo
    if hi > lo:
        cost = space.cumulative(region, axis)
        target = cost[-1] * usage[left].sum() / usage[tasks].sum()
        measured = float(np.interp(target, cost, np.arange(lo, hi + 1)))
        old = space.old_split(region, axis, left)
        at = _snap(settings.damping * old + (1.0 - settings.damping) * measured, lo, hi, settings.boundary)
        if abs(at - old) < settings.resistance:
            at = old
    first, second = space.cut(region, axis, at)
    _divide(space, first, left, usage, settings, out)
    _divide(space, second, right, usage, settings, out)


def balance_shares(
    shares: Sequence[Share],
    busy: Sequence[float | None],
    settings: EqualizerSettings,
    mode: str,
    root: Share,
    leaf_starts: np.ndarray | None = None,
    usage: Sequence[float] | None = None,
    measured: Sequence[Share] | None = None,
) -> tuple[Share, ...]:
    """The next frame's shares of one compound's children, from their current ``shares`` and the
    ``busy`` seconds each took in the last complete frame (None: it had nothing to do).

    ``mode`` is the compound's (``"2d"``: ``root.viewport`` is cut; ``"db"``: ``root.db_range`` is
    cut on the leaf starts ``leaf_starts``, the tree's ``KdTree.leaf_starts``). ``usage``: one
    weight per child (default: ``settings.usage``, else all equal). ``measured``: the shares the
    times were measured on when they differ from ``shares`` (a parent compound has just moved this
    one: its cost is estimated from where the times came from). With fewer than two children, or no
    time measured at all, ``shares`` come back as they are.
    """
    shares = tuple(shares)
    measured = shares if measured is None else tuple(measured)
    times = _busy_times(busy)
    if not len(times) == len(shares) == len(measured):
        raise ValueError(
            f"{len(times)} busy times and {len(measured)} measured shares for {len(shares)} shares"
        )
    if len(shares) < 2 or times.sum() <= 0.0:
        return shares
    usage = usage if usage is not None else settings.usage
    usage = np.ones(len(shares)) if usage is None else np.asarray(usage, dtype=np.float64)
    if len(usage) != len(shares):
        raise ValueError(f"{len(usage)} usage weights for {len(shares)} shares")
    if mode == "2d":
        space = _Tiles(measured, times, root)
    elif mode == "db":
        if leaf_starts is None:
            raise ValueError("a db split needs the tree's leaf starts")
        space = _Leaves(measured, times, root, leaf_starts)
    else:
        raise ValueError(f"the load equalizer splits '2d' or 'db' compounds, not {mode!r}")
    regions: list = [None] * len(shares)
    _divide(space, space.root, list(range(len(shares))), usage, settings, regions)
    return tuple(space.share(s, r) for s, r in zip(shares, regions))


@dataclass(frozen=True)
class BalanceNode:
    """A compound of the tree as the equalizers see it: its mode, its children (each a task index,
    in worker order, or a nested ``BalanceNode``) and its equalizer's settings (None: the settings
    ``balance_tree`` is given). Equalizer attaches one load equalizer per compound: each node may
    balance with its own damping, boundary, resistance and usage, or not at all (mode ``"none"``)."""

    mode: str
    children: tuple[int | BalanceNode, ...]
    settings: EqualizerSettings | None = None

    @property
    def tasks(self) -> tuple[int, ...]:
        """Every task under this compound, in worker order."""
        return tuple(t for c in self.children for t in ((c,) if isinstance(c, int) else c.tasks))

    @classmethod
    def of(cls, compound: CompoundSpec, settings: EqualizerSettings | None = None) -> BalanceNode:
        """The node of a config's compound tree; tasks are numbered depth-first, as ``compile_plan`` does.

        With ``settings`` (the top-level ``[balance]``) every node carries its own: its compound's
        balance table, else its parent's settings. A compound's ``usage`` weighs its own workers, so
        a child that inherits its parent's settings does not inherit its weights."""
        numbers = itertools.count()

        def walk(node: CompoundSpec, inherited: EqualizerSettings | None) -> BalanceNode:
            own = inherited if node.balance is None else node.balance
            below = None if own is None else dataclasses.replace(own, usage=None)
            children = tuple(
                next(numbers) if isinstance(c, TaskSpec) else walk(c, below) for c in node.children
            )
            return cls(node.mode, children, own)

        return walk(compound, settings)

    def walk(self):
        """This node and every compound under it, parents first."""
        yield self
        for child in self.children:
            if not isinstance(child, int):
                yield from child.walk()


def task_weights(node: BalanceNode, usage: Sequence[float] | None = None) -> np.ndarray:
    """Each task's weight (its part of the work): ``usage`` (one per task of ``node``, default all 1),
    replaced under every compound whose settings give their own ``usage`` (the innermost wins)."""
    tasks = node.tasks
    weights = (
        np.ones(max(tasks, default=-1) + 1) if usage is None else np.asarray(usage, dtype=np.float64).copy()
    )
    for sub in node.walk():
        if sub.settings is not None and sub.settings.usage is not None:
            weights[list(sub.tasks)] = sub.settings.usage
    return weights


def _envelope(shares: Sequence[Share], tasks: Sequence[int]) -> Share:
    """The part of the frame a compound's tasks hold together: their bounding viewport and their
    joined range (the first task's share, widened)."""
    held = [shares[t] for t in tasks]
    live = [s.viewport for s in held if not s.is_empty] or [held[0].viewport]
    x0, y0 = min(v[0] for v in live), min(v[1] for v in live)
    x1, y1 = max(v[0] + v[2] for v in live), max(v[1] + v[3] for v in live)
    return dataclasses.replace(
        held[0],
        viewport=(x0, y0, x1 - x0, y1 - y0),
        db_range=(min(s.db_range[0] for s in held), max(s.db_range[1] for s in held)),
    )


def _extent(mode: str, share: Share) -> float:
    """How much of a ``mode`` compound's dimension ``share`` holds: pixels for ``2d``, range for ``db``."""
    return share.viewport[2] * share.viewport[3] if mode == "2d" else share.db_range[1] - share.db_range[0]


def _edge_map(old: tuple[float, float], new: tuple[float, float], to_int: bool):
    """The map of edges from the interval ``old`` onto ``new``: ends to ends exactly, affine
    between (rounded half up to pixels for ``to_int``), so tasks that tiled or partitioned
    ``old`` tile or partition ``new``."""
    (a, b), (c, d) = old, new

    def edge(e: float):
        if e <= a:
            return c
        if e >= b:
            return d
        value = c + (e - a) * (d - c) / (b - a)
        return min(max(int(math.floor(value + 0.5)), c), d) if to_int else value

    return edge


def _move(shares: list[Share], tasks: Sequence[int], mode: str, old: Share, new: Share) -> None:
    """Carry ``tasks`` (a child compound's) from its old part ``old`` of a ``mode`` parent to ``new``:
    the parent's dimension only (viewports for ``2d``, ranges for ``db``)."""
    if mode == "2d":
        ox, oy, ow, oh = old.viewport
        nx, ny, nw, nh = new.viewport
        fx = _edge_map((ox, ox + ow), (nx, nx + nw), True)
        fy = _edge_map((oy, oy + oh), (ny, ny + nh), True)
        for t in tasks:
            x, y, w, h = shares[t].viewport
            x0, x1, y0, y1 = fx(x), fx(x + w), fy(y), fy(y + h)
            shares[t] = dataclasses.replace(shares[t], viewport=(x0, y0, x1 - x0, y1 - y0))
    else:
        f = _edge_map(old.db_range, new.db_range, False)
        for t in tasks:
            a, b = shares[t].db_range
            shares[t] = dataclasses.replace(shares[t], db_range=(f(a), f(b)))


def balance_tree(
    node: BalanceNode,
    region: Share,
    shares: Sequence[Share],
    busy: Sequence[float | None],
    settings: EqualizerSettings,
    leaf_starts: np.ndarray | None,
    plan_shares: Sequence[Share],
    measured: Sequence[Share] | None = None,
    weights: np.ndarray | None = None,
) -> tuple[Share, ...]:
    """The next frame's shares of every task under ``node`` (which holds ``region``), every ``2d``
    and ``db`` compound balanced on its own, top-down (Equalizer's nested load equalizers).

    A compound's child compound counts as one child: its time is the sum of its tasks', its usage
    the sum of their weights. Once a parent has moved a child compound's part of the frame, the
    child's tasks are carried along (``_move``) and the child balances them inside it, estimating
    cost from where their times were measured. A child compound whose part was empty is carried
    from the plan's shares (nothing else says how its tasks divided it). ``eye`` compounds move
    nothing and pass their children's parts on.

    Each node balances with its own ``node.settings`` (``settings`` where it has none); one whose
    mode is ``"none"`` keeps its children's split, and its child compounds still balance inside
    their parts. ``weights``: each task's weight (``task_weights``; default from ``settings.usage``).
    """
    shares = list(shares)
    measured = list(shares if measured is None else measured)
    times = _busy_times(busy)
    if weights is None:
        weights = task_weights(node, settings.usage)
    own = node.settings if node.settings is not None else settings
    children = node.children
    groups = [(c,) if isinstance(c, int) else c.tasks for c in children]
    parts = [_envelope(shares, g) for g in groups]
    # a child compound empty in the plan (more tiles than pixels) has no division of its tasks to
    # carry into a part it might get: such a compound keeps its plan split
    movable = (
        own.mode == "load"
        and node.mode in BALANCED_MODES
        and len(children) > 1
        and all(
            _extent(node.mode, _envelope(plan_shares, g)) > 0
            for c, g in zip(children, groups)
            if not isinstance(c, int)
        )
    )
    if movable:
        moved = balance_shares(parts, [times[list(g)].sum() for g in groups], own, node.mode, region, leaf_starts,
                               usage=[weights[list(g)].sum() for g in groups],
                               measured=[_envelope(measured, g) for g in groups])  # fmt: skip
        for child, group, old, new in zip(children, groups, parts, moved):
            if isinstance(child, int):
                shares[child] = new
            elif new != old:
                if _extent(node.mode, old) <= 0:  # an empty part says nothing of how its tasks divided it
                    for t in group:
                        shares[t] = plan_shares[t]
                    old = _envelope(shares, group)
                _move(shares, group, node.mode, old, new)
        parts = moved
    for child, part in zip(children, parts):
        if not isinstance(child, int):
            shares = list(
                balance_tree(child, part, shares, busy, settings, leaf_starts, plan_shares, measured, weights)
            )
    return tuple(shares)


class LoadEqualizer:
    """Load equalizers attached to a compound tree: its tasks' current shares, moved after each frame.

    ``frozen`` holds the shares where they are (eqPly's ``f`` key); ``observe`` then changes nothing.
    """

    def __init__(
        self,
        settings: EqualizerSettings,
        node: BalanceNode,
        root: Share,
        shares: Sequence[Share],
        leaf_starts: np.ndarray | None = None,
    ):
        """Start from ``shares`` (the plan's) of the tasks under ``node``, which holds ``root``;
        ``settings`` serve the nodes that carry none."""
        self.settings = settings
        self.node = node
        self.weights = task_weights(node, settings.usage)
        self.root = root
        self.leaf_starts = leaf_starts
        self.plan_shares: tuple[Share, ...] = tuple(shares)
        self.shares: tuple[Share, ...] = self.plan_shares
        self.frozen = False

    def observe(self, busy: Sequence[float | None]) -> None:
        """Take the busy seconds of the frame just rendered with ``shares``; move them for the next."""
        if not self.frozen:
            self.shares = balance_tree(
                self.node,
                self.root,
                self.shares,
                busy,
                self.settings,
                self.leaf_starts,
                self.plan_shares,
                weights=self.weights,
            )


def equalizer_for(config: BalancedConfig, plan, tree) -> LoadEqualizer | None:
    """The equalizers ``config``'s balance tables attach to the compounds of ``plan`` (a
    ``decomp.compound.Plan`` of the model's kd-tree ``tree``): the top-level ``[balance]`` and each
    compound's own (``CompoundSpec.balance``), or None when no compound balances."""
    if not config.balances():
        return None
    eye = plan.eyes[0]
    root = Share(eye.eye, 0, (0, 0, *eye.size))
    return LoadEqualizer(
        config.balance, BalanceNode.of(config.compound, config.balance), root, plan.shares, tree.leaf_starts
    )
