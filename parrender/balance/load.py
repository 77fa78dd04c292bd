"""The load equalizer (after Equalizer's ``loadEqualizer.cpp``): move the root compound's splits
each frame so that every worker's busy time matches its usage share.

:func:`balance_shares` is the whole algorithm, a pure function of (shares, the last complete
frame's busy times, ``BalanceSettings``) -> shares:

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
[0, 1) (DB) exactly, whatever the times say. :class:`LoadEqualizer` holds the current shares for
the engine, which attaches one to its root compound (:func:`equalizer_for`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from parrender.config import BalanceSettings, Config
from parrender.decomp.share import Share
from parrender.mesh.tree import leaf_block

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
        blocks = np.array([leaf_block(self.starts, s.db_range) for s in shares], dtype=np.int64).reshape(-1, 2)
        self.first, self.end = blocks[:, 0], blocks[:, 1]
        counts = self.end - self.first
        self.live = counts > 0
        # every leaf index of every block, and the per-leaf time of its block, in one scatter
        leaves = np.repeat(self.first - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        self.cost = np.zeros(len(self.starts), dtype=np.float64)
        np.add.at(self.cost, leaves, np.repeat(np.where(self.live, times / np.maximum(counts, 1), 0.0), counts))
        self.cost += COST_FLOOR * times.sum() / max(self.root[1] - self.root[0], 1)

    def extent(self, region) -> tuple[int, int, int]:
        """(axis, first, end leaf) of the cut."""
        return 0, region[0], region[1]

    def cumulative(self, region, axis: int) -> np.ndarray:
        """Estimated cost of the region's leaves before each leaf index ``first .. end``."""
        return np.concatenate(([0.0], np.cumsum(self.cost[region[0]:region[1]])))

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


def _divide(space, region, tasks: list[int], usage: np.ndarray, settings: BalanceSettings, out: list) -> None:
    """Give ``tasks`` their parts of ``region``: one split here, then each half recursively."""
    if len(tasks) == 1:
        out[tasks[0]] = region
        return
    left, right = tasks[: len(tasks) // 2], tasks[len(tasks) // 2:]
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


def balance_shares(shares: Sequence[Share], busy: Sequence[float | None], settings: BalanceSettings, mode: str,
                   root: Share, leaf_starts: np.ndarray | None = None) -> tuple[Share, ...]:
    """The next frame's shares of the root compound's tasks, from their current ``shares`` and the
    ``busy`` seconds each took in the last complete frame (None: it had nothing to do).

    ``mode`` is the root's (``"2d"``: ``root.viewport`` is cut; ``"db"``: ``root.db_range`` is cut
    on the leaf starts ``leaf_starts``, the tree's ``KdTree.leaf_starts``). With fewer than two
    tasks, or no time measured at all, the shares stay as they are.
    """
    shares = tuple(shares)
    times = _busy_times(busy)
    if len(times) != len(shares):
        raise ValueError(f"{len(times)} busy times for {len(shares)} shares")
    if len(shares) < 2 or times.sum() <= 0.0:
        return shares
    usage = np.ones(len(shares)) if settings.usage is None else np.asarray(settings.usage, dtype=np.float64)
    if len(usage) != len(shares):
        raise ValueError(f"{len(usage)} usage weights for {len(shares)} shares")
    if mode == "2d":
        space = _Tiles(shares, times, root)
    elif mode == "db":
        if leaf_starts is None:
            raise ValueError("a db split needs the tree's leaf starts")
        space = _Leaves(shares, times, root, leaf_starts)
    else:
        raise ValueError(f"the load equalizer splits '2d' or 'db' compounds, not {mode!r}")
    regions: list = [None] * len(shares)
    _divide(space, space.root, list(range(len(shares))), usage, settings, regions)
    return tuple(space.share(s, r) for s, r in zip(shares, regions))


class LoadEqualizer:
    """A load equalizer attached to a compound: its tasks' current shares, moved after each frame.

    ``frozen`` holds the shares where they are (eqPly's ``f`` key); ``observe`` then changes nothing.
    """

    def __init__(self, settings: BalanceSettings, mode: str, root: Share, shares: Sequence[Share],
                 leaf_starts: np.ndarray | None = None):
        """Start from ``shares`` (the plan's) inside the compound's ``root`` share."""
        self.settings = settings
        self.mode = mode
        self.root = root
        self.leaf_starts = leaf_starts
        self.shares: tuple[Share, ...] = tuple(shares)
        self.frozen = False

    def observe(self, busy: Sequence[float | None]) -> None:
        """Take the busy seconds of the frame just rendered with ``shares``; move them for the next."""
        if not self.frozen:
            self.shares = balance_shares(self.shares, busy, self.settings, self.mode, self.root, self.leaf_starts)


def equalizer_for(config: Config, plan, tree) -> LoadEqualizer | None:
    """The equalizer ``config``'s ``[balance]`` attaches to the root compound of ``plan`` (a
    ``decomp.compound.Plan`` of the model's kd-tree ``tree``), or None for ``mode = "none"``. The
    config has checked that the root is a ``2d`` or ``db`` compound of tasks, so its share is its
    eye image whole."""
    if config.balance.mode == "none":
        return None
    eye = plan.eyes[0]
    root = Share(eye.eye, 0, (0, 0, *eye.size))
    mode = config.compound.mode
    return LoadEqualizer(config.balance, mode, root, plan.shares, tree.leaf_starts if mode == "db" else None)
