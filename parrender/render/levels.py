"""The detail cut made visible: what a frame drew per level of the tree, and a colour per level.

A level is a depth of the kd-tree: 0 is the root (the coarsest surface of the hierarchy,
``mesh.lod``), the leaves are the deepest. A frame's draw items (``render.culling``: leaves, and
under ``lod_error`` > 0 the coarse nodes of the cut) are counted per level with ``np.bincount``
over their depths (``level_counts``); every ``DrawResult`` and every task's frame figures carry
those counts, and ``color_mode = 'levels'`` paints each item in ``level_color`` of its depth.

The palette is fixed: ``LEVEL_PALETTE_SIZE`` hues around the colour wheel, visited in steps of
7/16 of a turn so that a level and the next differ by 157.5 degrees of hue (a coarse node beside
its finer neighbour stands out); a tree deeper than the palette reuses it from the start. Shading
scales a colour and adds white highlights, neither of which turns its hue, so a picture's hue
tells the level of every lit pixel (``tests/test_lod_report.py`` reads it back that way).
"""

from __future__ import annotations

import colorsys

import numpy as np

LEVEL_PALETTE_SIZE = 16
LEVEL_HUE_STEP = 7
"""Consecutive levels are ``LEVEL_HUE_STEP / LEVEL_PALETTE_SIZE`` of a turn apart in hue (coprime:
every hue is used once before the palette repeats)."""
LEVEL_PALETTE: tuple[tuple[float, float, float], ...] = tuple(
    tuple(round(c, 3) for c in colorsys.hsv_to_rgb(((i * LEVEL_HUE_STEP) % LEVEL_PALETTE_SIZE) / LEVEL_PALETTE_SIZE,
                                                   0.75, 0.95))
    for i in range(LEVEL_PALETTE_SIZE)
)  # fmt: skip
"""RGB in [0, 1] of level ``d`` at ``LEVEL_PALETTE[d % LEVEL_PALETTE_SIZE]``."""


DEMO_COLORS = {"workers": "demo", "levels": "levels"}
"""``--demo-colors [WHAT]`` (``render``, ``bench``): the ``RenderSettings.color_mode`` of each choice;
the flag alone is ``workers``, each task's own tint."""


def demo_color_mode(choice: bool | str) -> str:
    """The colour mode of a ``--demo-colors`` choice (True: ``workers``)."""
    return DEMO_COLORS["workers" if choice is True else choice]


def level_color(depth: int) -> tuple[float, float, float]:
    """The colour ``color_mode = 'levels'`` gives the draw items at tree depth ``depth``."""
    return LEVEL_PALETTE[int(depth) % LEVEL_PALETTE_SIZE]


def level_colors(depths) -> np.ndarray:
    """(n, 3) float32: ``level_color`` of each of ``depths``."""
    palette = np.asarray(LEVEL_PALETTE, dtype=np.float32)
    return palette[np.asarray(depths, dtype=np.int64) % LEVEL_PALETTE_SIZE]


def hex_color(rgb) -> str:
    """``#rrggbb`` of an RGB triple in [0, 1]."""
    return "#" + "".join(f"{round(float(c) * 255):02x}" for c in rgb[:3])


def level_counts(item_depth: np.ndarray, item_triangles: np.ndarray, ids: np.ndarray, levels: int):
    """(nodes, triangles) per level, each a tuple of ``levels`` ints, of the draw items ``ids``
    (``item_depth`` and ``item_triangles`` indexed by item id)."""
    ids = np.asarray(ids, dtype=np.int64)
    if levels <= 0:
        return (), ()
    depth = item_depth[ids]
    nodes = np.bincount(depth, minlength=levels)
    # float64 weights hold triangle sums exactly far beyond any model's (2**53)
    triangles = np.bincount(depth, weights=item_triangles[ids].astype(np.float64), minlength=levels)
    return tuple(int(v) for v in nodes), tuple(int(v) for v in np.rint(triangles))


def sum_levels(rows) -> tuple[int, ...]:
    """Level by level sum of per-level count tuples of any lengths (a missing level counts 0)."""
    rows = [tuple(r) for r in rows if r is not None]
    width = max((len(r) for r in rows), default=0)
    return tuple(sum(r[d] for r in rows if d < len(r)) for d in range(width))


def legend_lines(level_nodes, level_triangles, lod_error: float, what: str = "drawn") -> list[str]:
    """The legend of a level-coloured picture: per level that drew anything, its colour, nodes and
    triangles (``what`` says whose counts these are)."""
    detail = f"lod_error {lod_error:g} px" if lod_error > 0 else "lod_error 0: full detail, leaves only"
    lines = [
        f"levels       colour per tree depth (0 = the root, coarsest; {detail}), nodes and triangles {what}:"
    ]
    for depth, nodes in enumerate(level_nodes):
        if nodes:
            triangles = level_triangles[depth] if depth < len(level_triangles) else 0
            colour = hex_color(level_color(depth))
            lines.append(f"  depth {depth:<3} {colour}  {nodes:>6,} nodes  {triangles:>12,} triangles")
    lines.append(f"  total              {sum(level_nodes):>6,} nodes  {sum(level_triangles):>12,} triangles")
    return lines
