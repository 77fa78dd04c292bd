"""Mode ``2d`` (sort-first): the children tile the parent's viewport; each pixel is copied from its tile.

Children give ``viewport = [x, y, w, h]`` as fractions of the parent's rectangle (y from the top),
all of them or none; with none, ``grid = [columns, rows]`` or :func:`even_grid` cuts even tiles.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from parrender.decomp.modes.base import Mode, is_integer, join_path
from parrender.decomp.nodes import CompoundSpec
from parrender.decomp.share import CompositeOp, EyeImage, Share

VIEWPORT_EDGE_TOLERANCE = 1e-9
"""Explicit viewport edges closer than this (fractions) are one edge: the config check accepts
tilings off by that much, and unsnapped they could round to different pixels (a gap or overlap)."""


def even_grid(count: int, width: int, height: int) -> tuple[int, int]:
    """(columns, rows) with columns * rows == count whose tiles are closest to square."""
    best = (count, 1)
    best_score = math.inf
    for rows in range(1, count + 1):
        if count % rows:
            continue
        cols = count // rows
        tile_aspect = (width / cols) / max(height / rows, 1e-9)
        score = abs(math.log(max(tile_aspect, 1e-9)))
        if score < best_score - 1e-12:
            best, best_score = (cols, rows), score
    return best


def _edges(origin: int, length: int, fractions: list[float]) -> list[int]:
    # Shared fractional edges round to the same pixel, so neighbouring tiles never gap or overlap.
    return [origin + int(math.floor(f * length + 0.5)) for f in fractions]


def _snap_fractions(values: list[float], tolerance: float = VIEWPORT_EDGE_TOLERANCE) -> dict[float, float]:
    """Map each value to one representative of its cluster (values within ``tolerance`` of a
    neighbour); clusters touching 0 or 1 snap to exactly 0.0 or 1.0."""
    mapping: dict[float, float] = {}
    cluster: list[float] = []
    for v in sorted(set(values) | {0.0, 1.0}):
        if cluster and v - cluster[-1] > tolerance:
            _close_cluster(cluster, mapping)
            cluster = []
        cluster.append(v)
    _close_cluster(cluster, mapping)
    return mapping


def _close_cluster(cluster: list[float], mapping: dict[float, float]) -> None:
    rep = 0.0 if 0.0 in cluster else 1.0 if 1.0 in cluster else cluster[0]
    for v in cluster:
        mapping[v] = rep


class TwoD(Mode):
    """Screen tiles."""

    name = "2d"
    op = CompositeOp.COPY
    child_key = "viewport"
    child_key_phrase = "a viewport"
    own_keys = ("grid",)

    def read_place(self, reader, table: dict, path: str) -> Any:
        """``viewport = [x, y, w, h]``: fractions inside [0, 1] with w, h > 0."""
        viewport = reader.numbers(table, "viewport", path, 4, 0.0, 1.0)
        if viewport is not None:
            x, y, w, h = viewport
            if w <= 0 or h <= 0 or x + w > 1.0 + 1e-9 or y + h > 1.0 + 1e-9:
                raise reader.fail(
                    join_path(path, "viewport"),
                    f"[x, y, w, h] must lie inside [0, 1] with w, h > 0, got {list(viewport)}",
                )
        return viewport

    def read_params(self, reader, table: dict, path: str) -> Any:
        """``grid = [columns, rows]`` of an even split, or None."""
        if "grid" not in table:
            return None
        raw = table["grid"]
        if not (isinstance(raw, list) and len(raw) == 2 and all(is_integer(v) and v >= 1 for v in raw)):
            raise reader.fail(
                join_path(path, "grid"), f"must be [columns, rows] of positive integers, got {raw!r}"
            )
        return (raw[0], raw[1])

    def check_count(self, reader, params: Any, path: str, count: int, from_workers: bool) -> None:
        """A grid must have one tile per child."""
        if params is not None and params[0] * params[1] != count:
            what = f"workers = {count}" if from_workers else f"{count} children"
            raise reader.fail(join_path(path, "grid"), f"{params[0]} x {params[1]} tiles do not match {what}")

    def check_places(self, reader, places: list, path: str) -> None:
        """Viewports (fractions) must cover the unit square exactly once: area sums to 1, no pair overlaps."""
        eps = 1e-9
        for i, (xa, ya, wa, ha) in enumerate(places):
            for j in range(i + 1, len(places)):
                xb, yb, wb, hb = places[j]
                overlap_w = min(xa + wa, xb + wb) - max(xa, xb)
                overlap_h = min(ya + ha, yb + hb) - max(ya, yb)
                if overlap_w > eps and overlap_h > eps:
                    raise reader.fail(path, f"viewports {i} and {j} overlap")
        area = sum(w * h for _, _, w, h in places)
        if abs(area - 1.0) > 1e-6:
            raise reader.fail(path, f"viewports cover {area:.6g} of the parent, not all of it")

    def divide(self, node: CompoundSpec, share: Share, eyes: tuple[EyeImage, ...]) -> list[Share]:
        """Cut the parent's viewport along the children's (snapped) fractional edges."""
        children = node.children
        x, y, w, h = share.viewport
        if all(c.place is not None for c in children):
            fracs = [c.place for c in children]
        else:
            cols, rows = node.params or even_grid(len(children), w, h)
            fracs = [
                ((i % cols) / cols, (i // cols) / rows, 1.0 / cols, 1.0 / rows) for i in range(len(children))
            ]
        # each tile edge as a (start, end) fraction pair per axis, near-equal edges snapped to one value
        x_edges = [(fx, min(fx + fw, 1.0)) for fx, _, fw, _ in fracs]
        y_edges = [(fy, min(fy + fh, 1.0)) for _, fy, _, fh in fracs]
        snap_x = _snap_fractions([v for pair in x_edges for v in pair])
        snap_y = _snap_fractions([v for pair in y_edges for v in pair])
        shares = []
        for i in range(len(children)):
            x0, x1 = _edges(x, w, [snap_x[v] for v in x_edges[i]])
            y0, y1 = _edges(y, h, [snap_y[v] for v in y_edges[i]])
            shares.append(dataclasses.replace(share, viewport=(x0, y0, x1 - x0, y1 - y0)))
        return shares


MODE = TwoD()
