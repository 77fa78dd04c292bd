"""Mode ``db`` (sort-last): the children split the parent's kd-tree range; depth decides each pixel.

Children give ``range = [start, end]`` within the parent's range, all of them or none (an even
split). A leaf is drawn by the range holding its start, so a partition draws every leaf once.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any

from parrender.decomp.modes.base import Mode, join_path
from parrender.decomp.nodes import CompoundSpec
from parrender.decomp.share import CompositeOp, EyeImage, Share

RANGE_TOLERANCE = 1e-12
"""Explicit ranges may gap or overlap by this much; :func:`_snap_ranges` closes such seams."""


def _snap_ranges(ranges: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Explicit ranges made an exact partition of [0, 1): each starts where the previous ends.

    A leaf starting inside a gap the config check accepted would be drawn by nobody (and one in
    an overlap twice).
    """
    order = sorted(range(len(ranges)), key=lambda i: ranges[i])
    snapped = list(ranges)
    edge = 0.0
    for k, i in enumerate(order):
        end = 1.0 if k == len(order) - 1 else ranges[i][1]
        snapped[i] = (edge, end)
        edge = end
    return snapped


class DB(Mode):
    """kd-tree ranges, depth-composited."""

    name = "db"
    op = CompositeOp.DEPTH_MIN
    child_key = "range"
    child_key_phrase = "a range"

    def read_place(self, reader, table: dict, path: str) -> Any:
        """``range = [start, end]`` inside [0, 1] with start below end."""
        db_range = reader.numbers(table, "range", path, 2, 0.0, 1.0)
        if db_range is not None and not db_range[0] < db_range[1]:
            raise reader.fail(join_path(path, "range"), f"start must be below end, got {list(db_range)}")
        return db_range

    def check_places(self, reader, places: list, path: str) -> None:
        """The ranges must partition [0, 1] (within ``RANGE_TOLERANCE``)."""
        ranges = sorted(places)
        if abs(ranges[0][0]) > RANGE_TOLERANCE or abs(ranges[-1][1] - 1.0) > RANGE_TOLERANCE:
            raise reader.fail(path, f"ranges must cover [0, 1], they cover [{ranges[0][0]}, {ranges[-1][1]}]")
        for (_, end), (start, _) in itertools.pairwise(ranges):
            if abs(end - start) > RANGE_TOLERANCE:
                kind = "overlap" if start < end else "leave a gap"
                raise reader.fail(path, f"ranges {kind} at {min(start, end)}..{max(start, end)}")

    def divide(self, node: CompoundSpec, share: Share, eyes: tuple[EyeImage, ...]) -> list[Share]:
        """Scale the children's fractions onto the parent's range."""
        children = node.children
        start, end = share.db_range
        if all(c.place is not None for c in children):
            fractions = _snap_ranges([c.place for c in children])
        else:
            n = len(children)
            fractions = [(i / n, (i + 1) / n) for i in range(n)]
        shares = []
        for a, b in fractions:
            # The last child ends exactly at the parent's end, so ranges partition it with no float gap.
            lo = start + (end - start) * a if a > 0.0 else start
            hi = end if b >= 1.0 else start + (end - start) * b
            shares.append(dataclasses.replace(share, db_range=(lo, hi)))
        return shares


MODE = DB()
