"""Boxes and bounding spheres of the kd-tree's vertex runs.

A leaf's vertices are one contiguous run of the tree's vertex array, and a node's are the runs of
its leaves, again contiguous; so a box is a min/max over one slice. ``vertex_run_boxes`` is that
for any list of runs (the tree's leaves, or a slice of them with its own starts: the unorm16
position encoding in ``render/quantize.py`` boxes each leaf with it). ``node_bounds`` gives every
node the box of its triangles' vertices (as in eqPly, not of the centroids: culling needs to
contain the geometry) and a bounding sphere centred on the box centre with the exact maximum
vertex distance as radius, padded by a few float32 ulps so containment survives the float32
rounding of centre and radius.
"""

from __future__ import annotations

import numba as nb
import numpy as np

_FLOAT32_EPS = float(np.finfo(np.float32).eps)
RADIUS_PAD = 4.0 * _FLOAT32_EPS
"""Relative radius padding: covers the float32 rounding of the radius (<= eps/2) with margin, so a
vertex stays inside even when a consumer recomputes distances in float32."""


@nb.njit(cache=True, nogil=True)
def _run_boxes(positions, starts, counts, lo, hi):
    # one sequential pass per run; an empty run gets the zero box, so every box stays finite
    for run in range(starts.shape[0]):
        s = starts[run]
        n = counts[run]
        for a in range(3):
            lo[run, a] = 0.0
            hi[run, a] = 0.0
        if n == 0:
            continue
        for a in range(3):
            lo[run, a] = positions[s, a]
            hi[run, a] = positions[s, a]
        for v in range(s + 1, s + n):
            for a in range(3):
                p = positions[v, a]
                lo[run, a] = min(lo[run, a], p)
                hi[run, a] = max(hi[run, a], p)


def vertex_run_boxes(positions, starts, counts) -> tuple[np.ndarray, np.ndarray]:
    """Float32 boxes ``(lo, hi)``, each (L, 3), of the vertex runs ``positions[starts[i]:starts[i] +
    counts[i]]``; an empty run gets the zero box."""
    positions = np.ascontiguousarray(positions, dtype=np.float32)
    starts = np.ascontiguousarray(starts, dtype=np.int64)
    counts = np.ascontiguousarray(counts, dtype=np.int64)
    lo = np.empty((starts.shape[0], 3), dtype=np.float32)
    hi = np.empty_like(lo)
    _run_boxes(positions, starts, counts, lo, hi)
    return lo, hi


@nb.njit(cache=True, nogil=True)
def _node_bounds(positions, left, right, leaf_node, leaf_lo, leaf_hi, leaf_vertex_start, leaf_vertex_count,
                 node_leaf_start, node_leaf_end, radius_pad):  # fmt: skip
    # Leaf vertices are unique within a leaf and contiguous per subtree, so a node's vertices are
    # one contiguous slice of the output positions: spheres read it sequentially.
    n_nodes = left.shape[0]
    lo = np.empty((n_nodes, 3), dtype=np.float32)
    hi = np.empty((n_nodes, 3), dtype=np.float32)
    center = np.empty((n_nodes, 3), dtype=np.float32)
    radius = np.empty(n_nodes, dtype=np.float32)
    for leaf in range(leaf_node.shape[0]):
        for d in range(3):
            lo[leaf_node[leaf], d] = leaf_lo[leaf, d]
            hi[leaf_node[leaf], d] = leaf_hi[leaf, d]
    for node in range(n_nodes - 1, -1, -1):
        if left[node] >= 0:
            a = left[node]
            b = right[node]
            for d in range(3):
                lo[node, d] = min(lo[a, d], lo[b, d])
                hi[node, d] = max(hi[a, d], hi[b, d])
    for node in range(n_nodes):
        cx = np.float32((np.float64(lo[node, 0]) + np.float64(hi[node, 0])) * 0.5)
        cy = np.float32((np.float64(lo[node, 1]) + np.float64(hi[node, 1])) * 0.5)
        cz = np.float32((np.float64(lo[node, 2]) + np.float64(hi[node, 2])) * 0.5)
        center[node, 0] = cx
        center[node, 1] = cy
        center[node, 2] = cz
        # Distances from the float32 centre that is actually stored, in float64.
        fx = np.float64(cx)
        fy = np.float64(cy)
        fz = np.float64(cz)
        first = node_leaf_start[node]
        last = node_leaf_end[node] - 1
        s = leaf_vertex_start[first]
        e = leaf_vertex_start[last] + leaf_vertex_count[last]
        r2 = 0.0
        for v in range(s, e):
            dx = np.float64(positions[v, 0]) - fx
            dy = np.float64(positions[v, 1]) - fy
            dz = np.float64(positions[v, 2]) - fz
            q = dx * dx + dy * dy + dz * dz
            r2 = max(r2, q)
        radius[node] = np.float32(np.sqrt(r2) * (1.0 + radius_pad))
    return lo, hi, center, radius


def node_bounds(
    positions, left, right, leaf_node, leaf_vertex_start, leaf_vertex_count, node_leaf_start, node_leaf_end
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Float32 ``(lo, hi, center, radius)`` of every node of a tree in preorder (see the module
    docstring): leaf boxes from their vertex runs, inner boxes from their children's, spheres
    from the vertices under each node."""
    leaf_lo, leaf_hi = vertex_run_boxes(positions, leaf_vertex_start, leaf_vertex_count)
    return _node_bounds(positions, left, right, leaf_node, leaf_lo, leaf_hi, leaf_vertex_start, leaf_vertex_count,
                        node_leaf_start, node_leaf_end, RADIUS_PAD)  # fmt: skip
