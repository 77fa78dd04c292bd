"""The kd-tree as data: a few flat numpy arrays indexed by node id or leaf id.

This module only describes the layout; ``kdtree.build_kdtree`` fills it and ``cache`` stores it.
Everything downstream (culling, drawing, DB workers) reads these arrays and nothing else.

Layout
------
Nodes are stored in depth-first preorder, so the subtree of node ``i`` is the contiguous node
block ``[i, node_end[i])`` and the leaves under it are the contiguous leaf block
``[node_leaf_start[i], node_leaf_end[i])``. Leaves are numbered left to right, which is also the
order of their triangles in ``indices`` and of their vertices in ``positions``: a DB range
therefore maps to one contiguous slice of every geometry array, which lets a DB worker touch and
upload only its own share.

Each leaf owns ``leaf_vertex_count[l] <= 65535`` vertices starting at ``leaf_vertex_start[l]``
and ``leaf_index_count[l]`` uint16 indices (3 per triangle) starting at ``leaf_index_start[l]``;
the indices are local to the leaf (add ``leaf_vertex_start`` to get a global vertex id), as
``glDrawElementsBaseVertex`` expects.

Ranges follow eqPly: a leaf covers ``[index_start / total, (index_start + count) / total)`` and
an inner node the union of its children.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

MAX_LEAF_VERTICES = 65535
"""Unique vertices a leaf may hold so that its local indices fit uint16."""

DEFAULT_MAX_LEAF_TRIANGLES = 21845
"""eqPly's leaf cap (65535 // 3): a leaf can then never exceed uint16 indices."""


@dataclass(frozen=True)
class Normalization:
    """The float64 transform from world (file) coordinates to the normalized model box.

    ``normalized = (world - center) * scale``; the model's bounding box is centred on the origin
    with its longest side spanning [-1, 1] (eqPly's ``scale``).
    """

    center: tuple[float, float, float]
    scale: float

    def to_world(self, normalized: np.ndarray) -> np.ndarray:
        """Map normalized coordinates back to world coordinates, in float64."""
        return np.asarray(normalized, dtype=np.float64) / self.scale + np.asarray(
            self.center, dtype=np.float64
        )

    def to_normalized(self, world: np.ndarray) -> np.ndarray:
        """Map world coordinates to normalized coordinates, in float64."""
        return (np.asarray(world, dtype=np.float64) - np.asarray(self.center, dtype=np.float64)) * self.scale


@dataclass(frozen=True)
class BuildParams:
    """Everything that changes the tree a build produces (recorded in the cache header)."""

    max_leaf_triangles: int = DEFAULT_MAX_LEAF_TRIANGLES
    axis_rule: str = "longest"  # "longest" (eqPly since 2009) or "rotate" (x, y, z by depth: the 2007 thesis)
    min_depth: int = 3  # eqPly forces depth >= 3 so DB splits have at least 8 leaves to share
    lod: bool = True  # build the detail hierarchy (``lod.py``): a simplified surface on every inner node

    def __post_init__(self) -> None:
        if not 1 <= self.max_leaf_triangles <= DEFAULT_MAX_LEAF_TRIANGLES:
            raise ValueError(
                f"max_leaf_triangles must be in [1, {DEFAULT_MAX_LEAF_TRIANGLES}], got {self.max_leaf_triangles}"
            )
        if self.axis_rule not in ("longest", "rotate"):
            raise ValueError(f"axis_rule must be 'longest' or 'rotate', got {self.axis_rule!r}")
        if not 0 <= self.min_depth <= 20:
            raise ValueError(f"min_depth must be in [0, 20], got {self.min_depth}")
        if not isinstance(self.lod, bool):
            raise ValueError(f"lod must be true or false, got {self.lod!r}")


@dataclass(frozen=True, eq=False)
class KdTree:
    """A balanced kd-tree over a triangle mesh, structure of arrays (see module docstring)."""

    # --- nodes (preorder), n = node count
    node_lo: np.ndarray  # (n, 3) float32, box min
    node_hi: np.ndarray  # (n, 3) float32, box max
    node_center: np.ndarray  # (n, 3) float32, bounding sphere centre
    node_radius: np.ndarray  # (n,) float32, bounding sphere radius
    node_range: np.ndarray  # (n, 2) float64, DB range [start, end) in [0, 1]
    node_left: np.ndarray  # (n,) int32, left child or -1 for a leaf
    node_right: np.ndarray  # (n,) int32, right child or -1 for a leaf
    node_end: np.ndarray  # (n,) int32, one past the last node of the subtree
    node_leaf_start: np.ndarray  # (n,) int32, first leaf of the subtree
    node_leaf_end: np.ndarray  # (n,) int32, one past the last leaf of the subtree
    # --- leaves (left to right), L = leaf count
    leaf_node: np.ndarray  # (L,) int32, node id of each leaf
    leaf_vertex_start: np.ndarray  # (L,) int64
    leaf_vertex_count: np.ndarray  # (L,) int32, <= 65535
    leaf_index_start: np.ndarray  # (L,) int64
    leaf_index_count: np.ndarray  # (L,) int32, 3 * triangles
    # --- geometry, V = leaf vertices (shared ones duplicated only across leaf borders)
    positions: np.ndarray  # (V, 3) float32, normalized coordinates
    normals: np.ndarray  # (V, 3) float32, unit length (or zero for isolated degenerate geometry)
    colors: np.ndarray | None  # (V, 4) uint8 RGBA, only when the model has colors
    indices: np.ndarray  # (3 * T,) uint16, leaf-local
    triangle_ids: np.ndarray  # (T,) int32, source triangle of each tree triangle (tree order)
    # --- provenance
    normalization: Normalization
    params: BuildParams
    # geometry.closed_surface of the source mesh: 0 open, +1 closed and wound counter-clockwise
    # seen from outside, -1 closed and wound clockwise (back faces of a closed model never show)
    closed_surface: int = 0
    # --- detail hierarchy (``lod.py``; all None on a tree built without it), n nodes, W/J its vertices/indices
    node_error: np.ndarray | None = None  # (n,) float32, conservative geometric error (normalized units)
    node_lod_vertex_start: np.ndarray | None = None  # (n,) int64 into lod_positions
    node_lod_vertex_count: np.ndarray | None = None  # (n,) int32, <= 65535; 0 for leaves
    node_lod_index_start: np.ndarray | None = None  # (n,) int64 into lod_indices
    node_lod_index_count: np.ndarray | None = None  # (n,) int32, 3 * triangles; 0: none (the cut descends)
    lod_positions: np.ndarray | None = None  # (W, 3) float32
    lod_normals: np.ndarray | None = None  # (W, 3) float32
    lod_colors: np.ndarray | None = None  # (W, 4) uint8, only when the model has colors
    lod_indices: np.ndarray | None = None  # (J,) uint16, node-local
    lod_build_s: float = 0.0  # seconds the hierarchy took to build (provenance, shown by ``info``)

    ARRAY_FIELDS = (
        "node_lo", "node_hi", "node_center", "node_radius", "node_range", "node_left", "node_right",
        "node_end", "node_leaf_start", "node_leaf_end", "leaf_node", "leaf_vertex_start",
        "leaf_vertex_count", "leaf_index_start", "leaf_index_count", "positions", "normals", "colors",
        "indices", "triangle_ids", "node_error", "node_lod_vertex_start", "node_lod_vertex_count",
        "node_lod_index_start", "node_lod_index_count", "lod_positions", "lod_normals", "lod_colors",
        "lod_indices",
    )  # fmt: skip

    @property
    def node_count(self) -> int:
        """Number of nodes."""
        return int(self.node_lo.shape[0])

    @property
    def leaf_count(self) -> int:
        """Number of leaves."""
        return int(self.leaf_node.shape[0])

    @property
    def triangle_count(self) -> int:
        """Number of triangles held by the leaves."""
        return int(self.indices.shape[0] // 3)

    @property
    def vertex_count(self) -> int:
        """Number of vertices in the leaf-ordered vertex array."""
        return int(self.positions.shape[0])

    @property
    def has_colors(self) -> bool:
        """True when the model carries per-vertex colors."""
        return self.colors is not None

    @property
    def has_lod(self) -> bool:
        """True when the tree carries the detail hierarchy (``lod.py``)."""
        return self.node_error is not None

    @property
    def leaf_starts(self) -> np.ndarray:
        """(L,) float64, each leaf's DB range start, increasing: the points a DB split can sit on."""
        return np.asarray(self.node_range[self.leaf_node, 0])

    def depth(self) -> int:
        """Depth of the tree (a single leaf has depth 0)."""
        return int(node_depths(self.node_end).max()) if self.node_count else 0

    def leaf_block(self, db_range: tuple[float, float]) -> tuple[int, int]:
        """The contiguous leaf block ``[first, end)`` a DB range draws: leaves whose range start lies
        in [start, end).

        This is eqPly's rule (a leaf is drawn by the range holding its start), so the blocks of a
        partition of [0, 1) are disjoint and together hold every leaf.
        """
        return leaf_block(self.leaf_starts, db_range)

    def leaf_triangles_global(self) -> np.ndarray:
        """(T, 3) int64 global vertex ids of every tree triangle, in tree order (de-indexed view)."""
        tri_leaf = np.repeat(np.arange(self.leaf_count), self.leaf_index_count // 3)
        local = self.indices.reshape(-1, 3).astype(np.int64)
        return local + self.leaf_vertex_start[tri_leaf][:, None]

    def array_items(self) -> list[tuple[str, np.ndarray]]:
        """(name, array) for every array field that is present (``colors`` may be absent)."""
        return [(name, getattr(self, name)) for name in self.ARRAY_FIELDS if getattr(self, name) is not None]


assert {f.name for f in fields(KdTree)} >= set(KdTree.ARRAY_FIELDS)


def leaf_block(leaf_starts: np.ndarray, db_range: tuple[float, float]) -> tuple[int, int]:
    """``KdTree.leaf_block`` from the leaves' range starts alone (what a balancer holds of a tree)."""
    first = int(np.searchsorted(leaf_starts, db_range[0], side="left"))
    end = (
        int(np.searchsorted(leaf_starts, db_range[1], side="left")) if db_range[1] < 1.0 else len(leaf_starts)
    )
    return first, max(first, end)


def node_depths(node_end) -> np.ndarray:
    """(n,) int32: every node's depth (0 for the root) from the preorder subtree ends ``node_end``.

    In preorder node ``j`` lies under node ``i`` exactly when ``i < j < node_end[i]``, so a node's
    depth counts the intervals ``(i, node_end[i])`` that hold it: one +1 at ``i + 1`` and one -1 at
    ``node_end[i]`` per node, summed up (a leaf's interval is empty and adds nothing).
    """
    ends = np.asarray(node_end, dtype=np.int64)
    n = ends.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int32)
    delta = np.bincount(np.arange(1, n + 1), minlength=n + 1) - np.bincount(ends, minlength=n + 1)
    return np.cumsum(delta[:n]).astype(np.int32)
