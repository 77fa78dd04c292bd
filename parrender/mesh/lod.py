"""The detail hierarchy: a simplified surface on every inner kd-tree node, with its geometric error.

Every inner node holds a simplified version of its subtree's surface, in the leaves' vertex
layout (positions, normals, colours when the model has them; at most the leaf cap in triangles,
so uint16 node-local indices), and a conservative geometric error in normalized model units.
A frame then draws, per branch, the coarsest node whose error projects to at most
``lod_error`` pixels (``render.culling``: the cut).

Build, bottom-up
----------------
A node's input is its two children's geometry: a leaf's own triangles, or an inner child's
simplified ones (Nanite's way: each level simplifies the level below, not the source). Vertices
are welded across the children by exact identity (position, normal and colour bytes: the
duplicates a leaf border makes), and meshoptimizer (``lod_simplify``) collapses edges toward
half the children's triangles (at most the leaf cap). Every output vertex is an input vertex, so
colours and normals follow, and positions never move.

No cracks: a vertex whose position also occurs in a leaf outside the node's subtree is locked, so
the node's border with the rest of the model keeps exactly the leaves' border vertices and edges
at every level, and any cut of the hierarchy closes: neighbours drawn at different levels share
their border. A position held by vertices that differ in normal or colour (a shading seam) is
locked too, so a seam cannot open inside a node either. What stays locked is only the border of
the node's own region: a kd split plane is locked below the split and simplified above it. (The
measured reduction this leaves is in docs/lod.md.)

Errors: a node's error is meshoptimizer's reported absolute error for its own step, times
``ERROR_MARGIN`` (the reported error is an estimate; the margin makes it bound the measured
deviation), plus the largest of its children's (a leaf's is 0): never below any descendant's, so
the cut is monotone up the tree. A node whose simplification cannot get under the leaf cap (too much of it locked)
gets no geometry (index count 0) and the cut descends through it; its reduced surface is still
its parent's input, where its split border is interior and can go.

Parallelism: nodes of one depth are independent; each depth runs on a thread pool (the
simplifier is a C call that releases the GIL, and numpy releases it in the sorts and gathers).

Layout: node geometry is stored in node (preorder) order, node after node, in ``lod_positions``,
``lod_normals``, ``lod_colors`` and ``lod_indices``, with per-node runs
``node_lod_vertex_start/count`` and ``node_lod_index_start/count`` (leaves: empty runs). Nodes
are in preorder and a node's first leaf never decreases along it, so the nodes whose first leaf
lies in a DB range's leaf block are one contiguous node block, and their geometry one slice.
"""

from __future__ import annotations

import dataclasses
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numba as nb
import numpy as np

from .tree import MAX_LEAF_VERTICES, KdTree, node_depths

LOD_ARRAY_FIELDS = (
    "node_error", "node_lod_vertex_start", "node_lod_vertex_count", "node_lod_index_start",
    "node_lod_index_count", "lod_positions", "lod_normals", "lod_colors", "lod_indices",
)  # fmt: skip
"""The ``KdTree`` fields the hierarchy fills (all None on a tree built without it)."""


@nb.njit(cache=True, nogil=True)
def _group_rows(words):
    # Rows of equal uint32 words get one id, numbered in order of first appearance: an
    # open-addressing hash table of row indices (O(rows), no sort).
    n, k = words.shape
    size = 1
    while size < 2 * n:
        size *= 2
    table = np.full(size, -1, dtype=np.int64)
    ids = np.empty(n, dtype=np.int64)
    next_id = 0
    for i in range(n):
        h = np.uint64(0xCBF29CE484222325)
        for j in range(k):
            h = (h ^ np.uint64(words[i, j])) * np.uint64(0x100000001B3)
        h ^= h >> np.uint64(29)
        slot = np.int64(h & np.uint64(size - 1))
        while True:
            r = table[slot]
            if r < 0:
                table[slot] = i
                ids[i] = next_id
                next_id += 1
                break
            same = True
            for j in range(k):
                if words[r, j] != words[i, j]:
                    same = False
                    break
            if same:
                ids[i] = ids[r]
                break
            slot = (slot + 1) & (size - 1)
    return ids, next_id


@nb.njit(cache=True, nogil=True)
def _position_facts(pos_id, weld, n_pos, leaf_vertex_count):
    # per position: first and last leaf holding it, and whether distinct vertices share it (a seam)
    lo = np.full(n_pos, np.iinfo(np.int64).max, dtype=np.int64)
    hi = np.full(n_pos, -1, dtype=np.int64)
    first_weld = np.full(n_pos, -1, dtype=np.int64)
    seam = np.zeros(n_pos, dtype=np.bool_)
    v = 0
    for leaf in range(leaf_vertex_count.shape[0]):
        for _ in range(leaf_vertex_count[leaf]):
            p = pos_id[v]
            lo[p] = min(lo[p], leaf)
            hi[p] = max(hi[p], leaf)
            if first_weld[p] < 0:
                first_weld[p] = weld[v]
            elif first_weld[p] != weld[v]:
                seam[p] = True
            v += 1
    return lo, hi, seam


def _vertex_ids(tree: KdTree) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per leaf vertex: its weld id (exact vertex identity: position, normal and colour bytes) and
    its position id; per position id the first and last leaf holding it, and whether vertices with
    different attributes share it (a seam)."""
    n = tree.vertex_count
    pos = np.ascontiguousarray(tree.positions, dtype=np.float32).view(np.uint32).reshape(n, 3)
    nrm = np.ascontiguousarray(tree.normals, dtype=np.float32).view(np.uint32).reshape(n, 3)
    pos_id, n_pos = _group_rows(pos)
    parts = [pos, nrm]
    if tree.colors is not None:
        parts.append(np.ascontiguousarray(tree.colors).view(np.uint32).reshape(n, 1))
    weld, _ = _group_rows(np.ascontiguousarray(np.concatenate(parts, axis=1)))
    lo, hi, seam = _position_facts(pos_id, weld, n_pos, np.asarray(tree.leaf_vertex_count, np.int64))
    return weld, pos_id, np.stack([lo, hi], axis=1), seam


@dataclass
class _NodeGeometry:
    origin: np.ndarray  # int64 leaf-vertex id of each node vertex
    indices: np.ndarray  # uint32 node-local, 3 per triangle
    error: float
    ok: bool


def _leaf_geometry(tree: KdTree, leaf: int) -> _NodeGeometry:
    v0 = int(tree.leaf_vertex_start[leaf])
    vc = int(tree.leaf_vertex_count[leaf])
    i0 = int(tree.leaf_index_start[leaf])
    ic = int(tree.leaf_index_count[leaf])
    return _NodeGeometry(
        np.arange(v0, v0 + vc, dtype=np.int64), np.asarray(tree.indices[i0 : i0 + ic], np.uint32), 0.0, True
    )


def _simplify_node(tree, node, children, ids, cap, normal_weight) -> _NodeGeometry:
    from .lod_simplify import simplify

    weld, pos_id, pos_leaves, seam = ids
    a, b = children
    origin = np.concatenate([a.origin, b.origin])
    tris = np.concatenate([a.indices, b.indices + np.uint32(a.origin.shape[0])])
    # weld the children's copies of one vertex (a leaf border duplicates it)
    _, first, inverse = np.unique(weld[origin], return_index=True, return_inverse=True)
    rep = origin[first]
    local = inverse.reshape(-1).astype(np.uint32)[tris]
    leaf_lo, leaf_hi = int(tree.node_leaf_start[node]), int(tree.node_leaf_end[node])
    pid = pos_id[rep]
    lock = seam[pid] | (pos_leaves[pid, 0] < leaf_lo) | (pos_leaves[pid, 1] >= leaf_hi)
    n_in = local.shape[0] // 3
    target = min(cap, max(1, n_in // 2))
    positions = np.asarray(tree.positions)[rep]
    normals = np.asarray(tree.normals)[rep] if normal_weight > 0.0 else None
    out, own = simplify(local, positions, lock.astype(np.uint8), target, normals=normals,
                        normal_weight=normal_weight)  # fmt: skip
    error = max(a.error, b.error) + ERROR_MARGIN * (max(float(own), 0.0) if np.isfinite(own) else 0.0)
    # compact the kept vertices, numbered in order of first use (as a leaf numbers its own)
    used, first_use = np.unique(out, return_index=True)
    by_use = used[np.argsort(first_use, kind="stable")]
    remap = np.empty(rep.shape[0], dtype=np.uint32)
    remap[by_use] = np.arange(by_use.shape[0], dtype=np.uint32)
    # Over the cap (too much of it locked: the borders of a small region), the node is not drawable,
    # but its reduced surface is still its parent's input: there its split border is interior.
    ok = out.shape[0] // 3 <= cap and by_use.shape[0] <= MAX_LEAF_VERTICES and np.isfinite(own)
    return _NodeGeometry(rep[by_use], remap[out], error, bool(ok))


def default_threads() -> int:
    """Threads for the build: the CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


ERROR_MARGIN = 2.0
"""Factor on meshoptimizer's reported error of each step. Its error is a quadric estimate, not a
bound: the largest distance from a node's source vertices to its simplified surface was measured
up to 1.7x the summed reported errors (``tests/test_lod.py::test_the_stored_error_bounds_the_deviation``,
docs/lod.md); with this margin the stored error bounds it on every node measured."""

NORMAL_WEIGHT = 0.0
"""Weight of the normals in the simplifier's metric (0: positions alone decide; the reported error
then stays a purely geometric one, which is what the cut projects)."""


def build_lod(tree: KdTree, threads: int | None = None, *, normal_weight: float = NORMAL_WEIGHT) -> KdTree:
    """``tree`` with the detail hierarchy filled in (see the module docstring); ``threads``
    defaults to the CPUs available. The result does not depend on the thread count."""
    t0 = time.perf_counter()
    threads = default_threads() if threads is None else max(1, int(threads))
    n = tree.node_count
    cap = int(tree.params.max_leaf_triangles)
    left, right = np.asarray(tree.node_left), np.asarray(tree.node_right)
    depth = node_depths(tree.node_end)
    ids = _vertex_ids(tree)
    geo: dict[int, _NodeGeometry] = {}
    leaf_of_node = {int(nd): i for i, nd in enumerate(np.asarray(tree.leaf_node))}
    inner = np.flatnonzero(left >= 0)
    with ThreadPoolExecutor(max_workers=threads) as pool:
        for level in range(int(depth.max()) if n else 0, -1, -1):
            nodes = [int(x) for x in inner[depth[inner] == level]]

            def child(c):
                c = int(c)
                return geo[c] if c in geo else _leaf_geometry(tree, leaf_of_node[c])

            jobs = [(nd, (child(left[nd]), child(right[nd]))) for nd in nodes]
            results = pool.map(
                lambda job: _simplify_node(tree, job[0], job[1], ids, cap, normal_weight), jobs
            )
            for (nd, _), res in zip(jobs, results):
                geo[nd] = res
    error = np.zeros(n, dtype=np.float32)
    v_count = np.zeros(n, dtype=np.int32)
    i_count = np.zeros(n, dtype=np.int32)
    for nd, g in geo.items():
        # float32 rounded up, so the stored error never falls below the float64 sum
        e = np.float32(g.error)
        error[nd] = e if float(e) >= g.error else np.nextafter(e, np.float32(np.inf))
        if g.ok:
            v_count[nd] = g.origin.shape[0]
            i_count[nd] = g.indices.shape[0]
    # errors never decrease upward, even past nodes without geometry (children first: reverse preorder)
    for nd in inner[::-1]:
        error[nd] = max(error[nd], error[left[nd]], error[right[nd]])
    v_start = np.concatenate([[0], np.cumsum(v_count, dtype=np.int64)[:-1]])
    i_start = np.concatenate([[0], np.cumsum(i_count, dtype=np.int64)[:-1]])
    order = [nd for nd in range(n) if nd in geo and geo[nd].ok and v_count[nd] > 0]
    origin = np.concatenate([geo[nd].origin for nd in order]) if order else np.empty(0, np.int64)
    indices = (
        np.concatenate([geo[nd].indices for nd in order]).astype(np.uint16)
        if order
        else np.empty(0, np.uint16)
    )
    build_s = time.perf_counter() - t0
    return dataclasses.replace(
        tree,
        node_error=error,
        node_lod_vertex_start=v_start,
        node_lod_vertex_count=v_count,
        node_lod_index_start=i_start,
        node_lod_index_count=i_count,
        lod_positions=np.ascontiguousarray(np.asarray(tree.positions)[origin]),
        lod_normals=np.ascontiguousarray(np.asarray(tree.normals)[origin]),
        lod_colors=None if tree.colors is None else np.ascontiguousarray(np.asarray(tree.colors)[origin]),
        lod_indices=indices,
        lod_build_s=float(build_s),
    )


def level_table(tree: KdTree) -> list[dict]:
    """Per depth of the tree: nodes, nodes with geometry, triangles held (leaves: their own), and the
    largest error there (normalized units). Empty for a tree without the hierarchy."""
    if tree.node_error is None:
        return []
    depth = node_depths(tree.node_end)
    tris = np.asarray(tree.node_lod_index_count, np.int64) // 3
    leaf_tris = np.asarray(tree.leaf_index_count, np.int64) // 3
    tris[np.asarray(tree.leaf_node)] = leaf_tris
    has = tris > 0
    err = np.asarray(tree.node_error, np.float64)
    rows = []
    for d in range(int(depth.max()) + 1):
        m = depth == d
        rows.append({"depth": d, "nodes": int(m.sum()), "with_geometry": int((m & has).sum()),
                     "triangles": int(tris[m].sum()), "max_error": float(err[m].max())})  # fmt: skip
    return rows


def lod_bytes(tree: KdTree) -> int:
    """Bytes the hierarchy adds to a tree (its arrays)."""
    return sum(
        int(np.asarray(getattr(tree, f)).nbytes) for f in LOD_ARRAY_FIELDS if getattr(tree, f) is not None
    )


def leaf_geometry_bytes(tree: KdTree) -> int:
    """Bytes of the leaves' geometry (positions, normals, colours, indices)."""
    return sum(int(np.asarray(a).nbytes) for a in (tree.positions, tree.normals, tree.colors, tree.indices)
               if a is not None)  # fmt: skip


def node_block(tree: KdTree, leaf_first: int, leaf_end: int) -> tuple[int, int]:
    """The contiguous node block ``[first, end)`` whose first leaf lies in ``[leaf_first, leaf_end)``:
    the coarse nodes a renderer holding those leaves can draw (module docstring: Layout)."""
    first_leaf = np.asarray(tree.node_leaf_start)
    n0 = int(np.searchsorted(first_leaf, leaf_first, side="left"))
    n1 = int(np.searchsorted(first_leaf, leaf_end, side="left"))
    return n0, max(n0, n1)


@dataclass(frozen=True, eq=False)
class DrawGeometry:
    """What one renderer uploads: vertices and uint16 indices, and per draw item its runs in them.

    ``items`` are draw item ids (``culling``: a leaf id, or ``leaf_count + node`` for a coarse
    node); ``vertex_start``/``index_start`` are relative to these arrays. Without coarse nodes the
    arrays are views of the tree's leaf slices (nothing copied); with them, the leaves' slices
    followed by the nodes' (one copy, at upload time).
    """

    positions: np.ndarray
    normals: np.ndarray
    colors: np.ndarray | None
    indices: np.ndarray
    items: np.ndarray  # int64
    vertex_start: np.ndarray  # int64
    vertex_count: np.ndarray  # int64
    index_start: np.ndarray  # int64
    index_count: np.ndarray  # int64
    item_space: int  # ids are below this: leaf_count, or leaf_count + node_count with coarse nodes


def draw_geometry(tree: KdTree, first: int, end: int, with_lod: bool) -> DrawGeometry:
    """The geometry of leaves ``[first, end)``, plus (``with_lod`` on a tree with the hierarchy) the
    coarse nodes whose first leaf lies among them."""
    if end > first:
        v0 = int(tree.leaf_vertex_start[first])
        v1 = int(tree.leaf_vertex_start[end - 1]) + int(tree.leaf_vertex_count[end - 1])
        i0 = int(tree.leaf_index_start[first])
        i1 = int(tree.leaf_index_start[end - 1]) + int(tree.leaf_index_count[end - 1])
    else:
        v0 = v1 = i0 = i1 = 0
    items = np.arange(first, end, dtype=np.int64)
    vs = np.asarray(tree.leaf_vertex_start[first:end], np.int64) - v0
    vc = np.asarray(tree.leaf_vertex_count[first:end], np.int64)
    is_ = np.asarray(tree.leaf_index_start[first:end], np.int64) - i0
    ic = np.asarray(tree.leaf_index_count[first:end], np.int64)
    positions, normals = tree.positions[v0:v1], tree.normals[v0:v1]
    colors = None if tree.colors is None else tree.colors[v0:v1]
    indices = tree.indices[i0:i1]
    if not (with_lod and tree.has_lod):
        return DrawGeometry(positions, normals, colors, indices, items, vs, vc, is_, ic, tree.leaf_count)
    n0, n1 = node_block(tree, first, end)
    counts = np.asarray(tree.node_lod_index_count[n0:n1], np.int64)
    held = np.flatnonzero(counts > 0) + n0
    if n1 > n0:
        w0 = int(tree.node_lod_vertex_start[n0])
        w1 = int(tree.node_lod_vertex_start[n1 - 1]) + int(tree.node_lod_vertex_count[n1 - 1])
        j0 = int(tree.node_lod_index_start[n0])
        j1 = int(tree.node_lod_index_start[n1 - 1]) + int(tree.node_lod_index_count[n1 - 1])
    else:
        w0 = w1 = j0 = j1 = 0
    nv, ni = v1 - v0, i1 - i0
    return DrawGeometry(
        positions=np.concatenate([positions, tree.lod_positions[w0:w1]]),
        normals=np.concatenate([normals, tree.lod_normals[w0:w1]]),
        colors=None if colors is None else np.concatenate([colors, tree.lod_colors[w0:w1]]),
        indices=np.concatenate([indices, tree.lod_indices[j0:j1]]),
        items=np.concatenate([items, tree.leaf_count + held]),
        vertex_start=np.concatenate([vs, np.asarray(tree.node_lod_vertex_start[held], np.int64) - w0 + nv]),
        vertex_count=np.concatenate([vc, np.asarray(tree.node_lod_vertex_count[held], np.int64)]),
        index_start=np.concatenate([is_, np.asarray(tree.node_lod_index_start[held], np.int64) - j0 + ni]),
        index_count=np.concatenate([ic, np.asarray(tree.node_lod_index_count[held], np.int64)]),
        item_space=tree.leaf_count + tree.node_count,
    )


def draw_geometry_sizes(tree: KdTree, first: int, end: int, with_lod: bool) -> tuple[int, int, int]:
    """(vertices, indices, items) that ``draw_geometry`` would return, without gathering anything."""
    if end <= first:
        return 0, 0, 0
    last = end - 1
    vertices = (
        int(tree.leaf_vertex_start[last])
        + int(tree.leaf_vertex_count[last])
        - int(tree.leaf_vertex_start[first])
    )
    indices = (
        int(tree.leaf_index_start[last])
        + int(tree.leaf_index_count[last])
        - int(tree.leaf_index_start[first])
    )
    items = end - first
    if with_lod and tree.has_lod:
        n0, n1 = node_block(tree, first, end)
        vertices += int(np.asarray(tree.node_lod_vertex_count[n0:n1], np.int64).sum())
        indices += int(np.asarray(tree.node_lod_index_count[n0:n1], np.int64).sum())
        items += int((np.asarray(tree.node_lod_index_count[n0:n1]) > 0).sum())
    return vertices, indices, items
