"""Building the balanced kd-tree (:class:`~parrender.mesh.tree.KdTree`) from a normalized mesh.

The build follows eqPly's ``VertexBufferNode::setupTree``:

* a node's triangles are split at the median of their centroids, the left child getting
  ``n // 2`` triangles and the right child the rest, so the tree is balanced by triangle count
  (siblings differ by at most one triangle) and its shape depends only on the triangle count;
* the split axis is the longest side of the node's box (``axis_rule="longest"``, eqPly since
  2009) or x, y, z rotating with depth (``axis_rule="rotate"``, the 2007 thesis);
* ties in the centroid coordinate are broken by the other two centroid coordinates and then by
  the source triangle id, a strict total order, so the same input always gives the same tree;
* a node is split while it has more than ``max_leaf_triangles`` triangles or is shallower than
  ``min_depth``, but never when it has 0 or 1 triangles (so a tiny mesh gives a shallow tree);
* a node's box is the box of its triangles' vertices, with a padded bounding sphere around it
  (``bounds.py``).

Inside a leaf, triangles follow a Morton curve over their centroids and index the leaf's own
vertices with uint16 (``leaves.py``).

Centroids are float32 (the float64 mean of the three float32 vertices, rounded), turned into
order-preserving uint32 so that (primary, secondary) coordinates pack into one uint64 key.

Everything runs in numba kernels (``cache=True``), with no Python loop over nodes or triangles.
Median selection is an O(n) quickselect per node on a contiguous copy of the node's uint64 keys
(the third axis and the id are only read on ties), so the build is O(triangles * depth). (Keeping
per-triangle records physically in tree order instead of indirecting through the permutation was
tried and measured slower on the real scans, whose source order is already spatially coherent.)

A mesh without triangles is rejected with ``ValueError``: an empty tree has no meaningful DB
ranges or bounds, and callers should not render such a model.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numba as nb
import numpy as np

from .bounds import node_bounds
from .geometry import closed_surface
from .leaves import leaf_vertices, order_leaf_triangles
from .tree import BuildParams, KdTree, Normalization

# --------------------------------------------------------------------------- kernels


@nb.njit(cache=True, nogil=True)
def _triangle_data(positions, triangles, centroids, tri_lo, tri_hi):
    # Per-triangle centroid and box, once, so that the per-level passes read 9 floats per
    # triangle instead of chasing three vertex indices. Returns False on non-finite geometry,
    # which would break the strict ordering the median selection relies on.
    ok = True
    for t in range(triangles.shape[0]):
        for d in range(3):
            a = positions[triangles[t, 0], d]
            b = positions[triangles[t, 1], d]
            c = positions[triangles[t, 2], d]
            s = np.float64(a) + np.float64(b) + np.float64(c)
            centroids[t, d] = np.float32(s / 3.0)
            lo = min(a, min(b, c))
            hi = max(a, max(b, c))
            tri_lo[t, d] = lo
            tri_hi[t, d] = hi
            if not (np.isfinite(s)):
                ok = False
    return ok


@nb.njit(cache=True, nogil=True)
def _must_split(count, depth, max_leaf, min_depth):
    if count <= 1:
        return False
    return count > max_leaf or depth < min_depth


@nb.njit(cache=True, nogil=True)
def _tree_shape(n_triangles, max_leaf, min_depth):
    # The shape depends only on the triangle count, so it is laid out before any geometry is
    # touched: first count the nodes, then assign preorder ids with an explicit stack.
    n_nodes = 0
    stack_n = np.empty(256, dtype=np.int64)
    stack_d = np.empty(256, dtype=np.int64)
    top = 0
    stack_n[0] = n_triangles
    stack_d[0] = 0
    top = 1
    while top > 0:
        top -= 1
        n = stack_n[top]
        d = stack_d[top]
        n_nodes += 1
        if _must_split(n, d, max_leaf, min_depth):
            stack_n[top] = n - n // 2
            stack_d[top] = d + 1
            stack_n[top + 1] = n // 2
            stack_d[top + 1] = d + 1
            top += 2

    tri_start = np.empty(n_nodes, dtype=np.int64)
    tri_count = np.empty(n_nodes, dtype=np.int64)
    depth = np.empty(n_nodes, dtype=np.int32)
    left = np.full(n_nodes, -1, dtype=np.int32)
    right = np.full(n_nodes, -1, dtype=np.int32)
    s_start = np.empty(256, dtype=np.int64)
    s_parent = np.empty(256, dtype=np.int64)
    s_right = np.empty(256, dtype=np.bool_)
    s_start[0] = 0
    s_parent[0] = -1
    s_right[0] = False
    stack_n[0] = n_triangles
    stack_d[0] = 0
    top = 1
    next_id = 0
    n_leaves = 0
    while top > 0:
        top -= 1
        node = next_id
        next_id += 1
        n = stack_n[top]
        d = stack_d[top]
        s = s_start[top]
        p = s_parent[top]
        if p >= 0:
            if s_right[top]:
                right[p] = node
            else:
                left[p] = node
        tri_start[node] = s
        tri_count[node] = n
        depth[node] = d
        if _must_split(n, d, max_leaf, min_depth):
            half = n // 2
            # Push right first so the left child is popped next: preorder, leaves left to right.
            stack_n[top] = n - half
            stack_d[top] = d + 1
            s_start[top] = s + half
            s_parent[top] = node
            s_right[top] = True
            stack_n[top + 1] = half
            stack_d[top + 1] = d + 1
            s_start[top + 1] = s
            s_parent[top + 1] = node
            s_right[top + 1] = False
            top += 2
        else:
            n_leaves += 1

    node_end = np.empty(n_nodes, dtype=np.int32)
    leaf_start = np.empty(n_nodes, dtype=np.int32)
    leaf_end = np.empty(n_nodes, dtype=np.int32)
    leaf_node = np.empty(n_leaves, dtype=np.int32)
    leaf = 0
    for node in range(n_nodes):  # preorder visits leaves left to right
        if left[node] < 0:
            leaf_node[leaf] = node
            leaf_start[node] = leaf
            leaf_end[node] = leaf + 1
            leaf += 1
    for node in range(n_nodes - 1, -1, -1):  # children have larger ids than their parent
        if left[node] < 0:
            node_end[node] = node + 1
        else:
            node_end[node] = node_end[right[node]]
            leaf_start[node] = leaf_start[left[node]]
            leaf_end[node] = leaf_end[right[node]]
    return tri_start, tri_count, depth, left, right, node_end, leaf_start, leaf_end, leaf_node


def _orderable_u32(values: np.ndarray) -> np.ndarray:
    """Map float32 values to uint32 with the same order (IEEE trick: flip negatives, set sign bit).

    Integer keys make the hot comparisons single instructions and let two coordinates share one
    uint64 key. NaN is excluded earlier; -0.0 sorts just before +0.0, which only refines ties.
    """
    bits = np.ascontiguousarray(values, dtype=np.float32).view(np.uint32)
    return np.where(bits & np.uint32(0x80000000), ~bits, bits | np.uint32(0x80000000)).astype(np.uint32)


@nb.njit(cache=True, nogil=True, inline="always")
def _less(ka, ia, kb, ib, okeys, ax2):
    # ka/kb hold (primary << 32 | secondary); equal ones fall back to the third axis, then the
    # triangle id, completing a strict total order.
    if ka != kb:
        return ka < kb
    a2 = okeys[ia, ax2]
    b2 = okeys[ib, ax2]
    if a2 != b2:
        return a2 < b2
    return ia < ib


@nb.njit(cache=True, nogil=True)
def _select(keys, perm, okeys, ax2, lo, hi, k):
    # Quickselect (Hoare partition, median-of-three pivot) on the pair arrays (keys, perm) over
    # [lo, hi] inclusive, so that position k holds the k-th element in the strict order of
    # `_less`, everything before it is smaller and everything after larger. The keys are a
    # contiguous copy of the node's composite keys: the hot loop then never chases perm.
    # After many rounds (adversarial input) the pivot is drawn by a fixed LCG instead, keeping
    # the expected cost O(n) and the result deterministic.
    rng = np.uint64(0x9E3779B97F4A7C15)
    rounds = 0
    while hi - lo > 16:
        rounds += 1
        if rounds > 64:
            rng = rng * np.uint64(6364136223846793005) + np.uint64(1442695040888963407)
            mid = lo + np.int64((rng >> np.uint64(33)) % np.uint64(hi - lo + 1))
            if mid == hi:
                mid = hi - 1
        else:
            mid = (lo + hi) // 2
            # Median of three moved to mid: fewer bad pivots on presorted (scanline) data.
            if _less(keys[mid], perm[mid], keys[lo], perm[lo], okeys, ax2):
                keys[mid], keys[lo] = keys[lo], keys[mid]
                perm[mid], perm[lo] = perm[lo], perm[mid]
            if _less(keys[hi], perm[hi], keys[lo], perm[lo], okeys, ax2):
                keys[hi], keys[lo] = keys[lo], keys[hi]
                perm[hi], perm[lo] = perm[lo], perm[hi]
            if _less(keys[hi], perm[hi], keys[mid], perm[mid], okeys, ax2):
                keys[hi], keys[mid] = keys[mid], keys[hi]
                perm[hi], perm[mid] = perm[mid], perm[hi]
        pk = keys[mid]
        pi = perm[mid]
        i = lo - 1
        j = hi + 1
        while True:
            i += 1
            while keys[i] < pk or (keys[i] == pk and _less(keys[i], perm[i], pk, pi, okeys, ax2)):
                i += 1
            j -= 1
            while pk < keys[j] or (keys[j] == pk and _less(pk, pi, keys[j], perm[j], okeys, ax2)):
                j -= 1
            if i >= j:
                break
            keys[i], keys[j] = keys[j], keys[i]
            perm[i], perm[j] = perm[j], perm[i]
        # Hoare: [lo, j] <= pivot <= [j + 1, hi], and lo <= j < hi since the pivot is not at hi.
        if k <= j:
            hi = j
        else:
            lo = j + 1
    # Small range: insertion sort puts every element, k included, in place.
    for a in range(lo + 1, hi + 1):
        ka = keys[a]
        ia = perm[a]
        b = a - 1
        while b >= lo and _less(ka, ia, keys[b], perm[b], okeys, ax2):
            keys[b + 1] = keys[b]
            perm[b + 1] = perm[b]
            b -= 1
        keys[b + 1] = ka
        perm[b + 1] = ia


@nb.njit(cache=True, nogil=True)
def _split_nodes(perm, keys, okeys, tri_lo, tri_hi, nodes, tri_start, tri_count, depth, rotate):
    # Splits the given inner nodes in order. A parent must be split before its children (which
    # only reorder inside their own halves); nodes of one level touch disjoint ranges of perm
    # and keys, so one level's nodes may run in concurrent calls (the kernel releases the GIL).
    for node in nodes:
        s = tri_start[node]
        n = tri_count[node]
        e = s + n
        if rotate:
            axis = depth[node] % 3
        else:
            lo0 = np.inf
            lo1 = np.inf
            lo2 = np.inf
            hi0 = -np.inf
            hi1 = -np.inf
            hi2 = -np.inf
            for i in range(s, e):
                t = perm[i]
                lo0 = min(lo0, tri_lo[t, 0])
                lo1 = min(lo1, tri_lo[t, 1])
                lo2 = min(lo2, tri_lo[t, 2])
                hi0 = max(hi0, tri_hi[t, 0])
                hi1 = max(hi1, tri_hi[t, 1])
                hi2 = max(hi2, tri_hi[t, 2])
            e0 = hi0 - lo0
            e1 = hi1 - lo1
            e2 = hi2 - lo2
            # Ties go to the lower axis: deterministic.
            axis = 0
            if e1 > e0:
                axis = 1
            if e2 > max(e0, e1):
                axis = 2
        ax1 = (axis + 1) % 3
        for i in range(s, e):
            t = perm[i]
            keys[i] = (np.uint64(okeys[t, axis]) << np.uint64(32)) | np.uint64(okeys[t, ax1])
        _select(keys, perm, okeys, (axis + 2) % 3, s, e - 1, s + n // 2)


def tree_shape(n_triangles: int, params: BuildParams) -> dict[str, np.ndarray]:
    """The node layout for ``n_triangles`` under ``params`` (independent of geometry).

    Returns preorder arrays ``tri_start``, ``tri_count``, ``depth``, ``left``, ``right``,
    ``node_end``, ``leaf_start``, ``leaf_end`` and the leaf array ``leaf_node``.
    """
    if n_triangles < 1:
        raise ValueError("a kd-tree needs at least one triangle")
    names = (
        "tri_start",
        "tri_count",
        "depth",
        "left",
        "right",
        "node_end",
        "leaf_start",
        "leaf_end",
        "leaf_node",
    )
    arrays = _tree_shape(int(n_triangles), int(params.max_leaf_triangles), int(params.min_depth))
    return dict(zip(names, arrays))


def leaf_ranges(leaf_tri_start: np.ndarray, n_triangles: int) -> np.ndarray:
    """(L, 2) float64 DB ranges of leaves with the given first-triangle offsets (left to right).

    A leaf's end is computed by the very same expression as the next leaf's start, so the ranges
    partition [0, 1) exactly, in order; the last leaf ends at exactly 1.0.
    """
    bounds = np.append(np.asarray(leaf_tri_start, dtype=np.int64), np.int64(n_triangles))
    edges = bounds.astype(np.float64) / np.float64(n_triangles)
    return np.stack([edges[:-1], edges[1:]], axis=1)


PARALLEL_MIN_TRIANGLES = 200_000
"""Below this many triangles the split runs on one thread: thread hand-offs would cost more."""


def default_threads() -> int:
    """Threads for the split: the CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _split(perm, okeys, tri_lo, tri_hi, shape, rotate: bool, threads: int) -> None:
    # Level by level, each level's nodes cut into one contiguous chunk per thread: nodes of a
    # level hold equal triangle counts (+-1), so equal chunks balance. The result does not depend
    # on the thread count: every node's selection is a deterministic function of its range.
    keys = np.empty(perm.shape[0], dtype=np.uint64)
    inner = np.flatnonzero(shape["left"] >= 0).astype(np.int64)  # preorder
    args = (shape["tri_start"], shape["tri_count"], shape["depth"], rotate)
    if threads <= 1 or perm.shape[0] < PARALLEL_MIN_TRIANGLES or inner.size == 0:
        _split_nodes(perm, keys, okeys, tri_lo, tri_hi, inner, *args)
        return
    level_of = shape["depth"][inner]
    with ThreadPoolExecutor(max_workers=threads) as pool:
        for level in range(int(level_of.max()) + 1):
            nodes = inner[level_of == level]
            chunks = np.array_split(nodes, min(threads, nodes.size))
            futures = [pool.submit(_split_nodes, perm, keys, okeys, tri_lo, tri_hi, c, *args) for c in chunks]
            for f in futures:
                f.result()


def _check_inputs(positions, triangles, normals, colors):
    positions = np.asarray(positions)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions must have shape (V, 3), got {positions.shape}")
    n_vertices = positions.shape[0]
    triangles = np.asarray(triangles)
    if triangles.ndim != 2 or triangles.shape[1] != 3 or not np.issubdtype(triangles.dtype, np.integer):
        raise ValueError(
            f"triangles must be integers of shape (M, 3), got {triangles.dtype} {triangles.shape}"
        )
    if triangles.shape[0] == 0:
        raise ValueError("cannot build a kd-tree for a mesh without triangles")
    if triangles.shape[0] >= 2**31:
        raise ValueError("more than 2**31 - 1 triangles are not supported (int32 triangle ids)")
    if int(triangles.min()) < 0 or int(triangles.max()) >= n_vertices:
        raise ValueError(f"triangle indices out of range [0, {n_vertices})")
    normals = np.asarray(normals)
    if normals.shape != (n_vertices, 3):
        raise ValueError(f"normals must have shape ({n_vertices}, 3), got {normals.shape}")
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != (n_vertices, 4) or colors.dtype != np.uint8:
            raise ValueError(
                f"colors must be uint8 of shape ({n_vertices}, 4), got {colors.dtype} {colors.shape}"
            )
        colors = np.ascontiguousarray(colors)
    if triangles.dtype not in (np.int32, np.int64):
        triangles = triangles.astype(np.int64)
    positions = np.ascontiguousarray(positions, dtype=np.float32)
    normals = np.ascontiguousarray(normals, dtype=np.float32)
    return positions, np.ascontiguousarray(triangles), normals, colors


# --------------------------------------------------------------------------- build


def build_kdtree(
    positions: np.ndarray,
    triangles: np.ndarray,
    normals: np.ndarray,
    colors: np.ndarray | None,
    normalization: Normalization,
    params: BuildParams | None = None,
    *,
    threads: int | None = None,
) -> KdTree:
    """Build the kd-tree over normalized float32 ``positions`` (V, 3) and ``triangles`` (M, 3).

    ``normals`` (V, 3) float32 and ``colors`` (V, 4) uint8 (or ``None``) are gathered into the
    leaf vertex array alongside the positions; ``normalization`` is recorded for provenance. See
    the module docstring for the split rules. Every source triangle (degenerate ones included)
    ends up in exactly one leaf; ``triangle_ids`` maps tree order back to source ids.

    ``threads`` (default: the CPUs available) parallelizes the median splits level by level for
    meshes of at least :data:`PARALLEL_MIN_TRIANGLES`, and the detail hierarchy (``params.lod``,
    ``lod.build_lod``) depth by depth; the tree is identical for any value.

    Raises ``ValueError`` on malformed input, an empty triangle list or non-finite positions.
    """
    params = params if params is not None else BuildParams()
    positions, triangles, normals, colors = _check_inputs(positions, triangles, normals, colors)
    n_tri = triangles.shape[0]

    centroids = np.empty((n_tri, 3), dtype=np.float32)
    tri_lo = np.empty((n_tri, 3), dtype=np.float32)
    tri_hi = np.empty((n_tri, 3), dtype=np.float32)
    if not _triangle_data(positions, triangles, centroids, tri_lo, tri_hi):
        raise ValueError("triangles reference non-finite vertex positions (NaN or inf)")

    okeys = _orderable_u32(centroids)
    shape = tree_shape(n_tri, params)
    perm = np.arange(n_tri, dtype=np.int32)
    _split(perm, okeys, tri_lo, tri_hi, shape, params.axis_rule == "rotate",
           default_threads() if threads is None else int(threads))  # fmt: skip
    del okeys, tri_lo, tri_hi
    order_leaf_triangles(perm, centroids, shape)
    del centroids
    leaves = leaf_vertices(perm, triangles, positions, normals, colors, shape)

    leaf_node = shape["leaf_node"]
    node_lo, node_hi, node_center, node_radius = node_bounds(
        leaves.positions, shape["left"], shape["right"], leaf_node, leaves.leaf_vertex_start,
        leaves.leaf_vertex_count, shape["leaf_start"], shape["leaf_end"],
    )  # fmt: skip

    leaf_tri_start = shape["tri_start"][leaf_node]
    ranges = leaf_ranges(leaf_tri_start, n_tri)
    node_range = np.stack([ranges[shape["leaf_start"], 0], ranges[shape["leaf_end"] - 1, 1]], axis=1)

    tree = KdTree(
        node_lo=node_lo,
        node_hi=node_hi,
        node_center=node_center,
        node_radius=node_radius,
        node_range=node_range,
        node_left=shape["left"],
        node_right=shape["right"],
        node_end=shape["node_end"],
        node_leaf_start=shape["leaf_start"],
        node_leaf_end=shape["leaf_end"],
        leaf_node=leaf_node,
        leaf_vertex_start=leaves.leaf_vertex_start,
        leaf_vertex_count=leaves.leaf_vertex_count,
        leaf_index_start=(3 * leaf_tri_start).astype(np.int64),
        leaf_index_count=(3 * shape["tri_count"][leaf_node]).astype(np.int32),
        positions=leaves.positions,
        normals=leaves.normals,
        colors=leaves.colors,
        indices=leaves.indices,
        triangle_ids=perm,
        normalization=normalization,
        params=params,
        closed_surface=closed_surface(positions, triangles),
    )
    if params.lod:
        from .lod import build_lod

        tree = build_lod(tree, threads=threads)
    return tree


def build_kdtree_from_mesh(mesh, params: BuildParams | None = None) -> KdTree:
    """Normalize ``mesh``, choose its normals and build the tree: the whole pipeline in one call."""
    from .geometry import choose_normals, normalize

    positions, normalization = normalize(mesh.positions)
    normals = choose_normals(mesh, positions, mesh.triangles)
    return build_kdtree(positions, mesh.triangles, normals, mesh.colors, normalization, params)
