"""The layout inside the kd-tree's leaves: triangle order and leaf-local vertices.

Inside a leaf, triangles follow a Morton curve over their centroids (ties: source id), so that
any run of consecutive triangles is a compact surface patch whose vertices the rasterizer shades
once for the whole run (see ``_sort_leaf_triangles``). Each leaf's triangles are then re-indexed
to uint16 leaf-local indices over the leaf's unique vertices (in order of first use), which are
appended to one global vertex array: vertices are shared inside a leaf and duplicated only across
leaf borders. The re-indexing uses a global "last seen in leaf" stamp array: one pass over all
indices, no per-leaf hash.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from .tree import MAX_LEAF_VERTICES

MORTON_BITS = 10
"""Bits per axis of the Morton code that orders triangles inside a leaf (a 1024^3 grid over the leaf's centroids)."""


@nb.njit(cache=True, nogil=True, inline="always")
def _spread_bits(v):
    # the low 10 bits of v, two zero bits between each: one axis of a 30-bit Morton code
    v &= np.uint64(0x3FF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x30000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x300F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x9249249)
    return v


@nb.njit(cache=True, nogil=True)
def _sort_leaf_triangles(perm, centroids, leaf_node, tri_start, tri_count):
    # The median splits leave a leaf's triangles in quickselect's scrambled order. Rasterizers
    # shade a vertex once per batch of triangles that use it (a GPU's post-transform cache,
    # llvmpipe's per-segment vertex map), so what counts is how few distinct vertices each run of
    # a few hundred consecutive triangles touches. Ordering a leaf along a Morton curve over its
    # centroids makes every such run a compact surface patch; ties (one Morton cell) fall back to
    # the source id, so the order is a strict, deterministic function of the input.
    scale = np.float64((1 << MORTON_BITS) - 1)
    for leaf in range(leaf_node.shape[0]):
        node = leaf_node[leaf]
        s = tri_start[node]
        n = tri_count[node]
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        for i in range(s, s + n):
            for d in range(3):
                c = np.float64(centroids[perm[i], d])
                lo[d] = min(lo[d], c)
                hi[d] = max(hi[d], c)
        keys = np.empty(n, dtype=np.uint64)
        for i in range(n):
            t = perm[s + i]
            code = np.uint64(0)
            for d in range(3):
                extent = hi[d] - lo[d]
                q = (np.float64(centroids[t, d]) - lo[d]) / extent * scale if extent > 0.0 else 0.0
                code |= _spread_bits(np.uint64(q)) << np.uint64(d)
            keys[i] = (code << np.uint64(32)) | np.uint64(t)
        keys.sort()
        for i in range(n):
            perm[s + i] = np.int32(keys[i] & np.uint64(0xFFFFFFFF))


@nb.njit(cache=True, nogil=True)
def _reindex_leaves(perm, triangles, n_vertices, leaf_node, tri_start, tri_count):
    # One pass over all indices: stamp[v] == leaf means v already has a local id in this leaf.
    n_leaves = leaf_node.shape[0]
    n_tri = perm.shape[0]
    stamp = np.full(n_vertices, -1, dtype=np.int32)
    local = np.empty(n_vertices, dtype=np.int32)
    vertex_src = np.empty(3 * n_tri, dtype=np.int64)
    indices = np.empty(3 * n_tri, dtype=np.uint16)
    leaf_vertex_start = np.empty(n_leaves, dtype=np.int64)
    leaf_vertex_count = np.empty(n_leaves, dtype=np.int32)
    max_count = 0
    nv = 0
    for leaf in range(n_leaves):
        node = leaf_node[leaf]
        s = tri_start[node]
        e = s + tri_count[node]
        count = 0
        for i in range(s, e):
            t = perm[i]
            for c in range(3):
                v = triangles[t, c]
                if stamp[v] != leaf:
                    stamp[v] = leaf
                    local[v] = count
                    vertex_src[nv + count] = v
                    count += 1
                indices[3 * i + c] = local[v]  # would wrap past 65535: the caller checks max_count
        leaf_vertex_start[leaf] = nv
        leaf_vertex_count[leaf] = count
        max_count = max(max_count, count)
        nv += count
    return vertex_src[:nv], indices, leaf_vertex_start, leaf_vertex_count, max_count


@nb.njit(cache=True, nogil=True)
def _gather_rows_f32(src, rows, out):
    for i in range(rows.shape[0]):
        r = rows[i]
        out[i, 0] = src[r, 0]
        out[i, 1] = src[r, 1]
        out[i, 2] = src[r, 2]


@nb.njit(cache=True, nogil=True)
def _gather_rows_u8x4(src, rows, out):
    for i in range(rows.shape[0]):
        r = rows[i]
        for c in range(4):
            out[i, c] = src[r, c]


def order_leaf_triangles(perm: np.ndarray, centroids: np.ndarray, shape: dict[str, np.ndarray]) -> None:
    """Reorder each leaf's run of ``perm`` (tree order -> source triangle) along a Morton curve
    over the triangles' float32 ``centroids``; ``shape`` is ``kdtree.tree_shape``'s layout."""
    _sort_leaf_triangles(perm, centroids, shape["leaf_node"], shape["tri_start"], shape["tri_count"])


@dataclass(frozen=True)
class LeafVertices:
    """Each leaf's vertices and its triangles' uint16 indices into them, in tree order.

    ``positions``/``normals`` float32 (V, 3) and ``colors`` uint8 (V, 4) or None are the leaves'
    vertices, leaf after leaf; leaf i owns rows ``leaf_vertex_start[i]`` (int64) ..
    + ``leaf_vertex_count[i]`` (int32); ``indices`` (3M,) uint16 are leaf-local.
    """

    positions: np.ndarray
    normals: np.ndarray
    colors: np.ndarray | None
    indices: np.ndarray
    leaf_vertex_start: np.ndarray
    leaf_vertex_count: np.ndarray


def leaf_vertices(perm, triangles, positions, normals, colors, shape: dict[str, np.ndarray]) -> LeafVertices:
    """Gather every leaf's unique vertices (in order of first use) and re-index its triangles.

    ``perm`` is the tree order of the source ``triangles``; ``positions``/``normals`` (float32)
    and ``colors`` (uint8 RGBA or None) are the source's per-vertex attributes, C-contiguous.
    """
    vertex_src, indices, leaf_vertex_start, leaf_vertex_count, max_count = _reindex_leaves(
        perm, triangles, positions.shape[0], shape["leaf_node"], shape["tri_start"], shape["tri_count"]
    )
    if max_count > MAX_LEAF_VERTICES:
        # Cannot happen with max_leaf_triangles <= 21845 (3 * 21845 = 65535); guard the contract anyway.
        raise RuntimeError(f"a leaf has {max_count} unique vertices, more than {MAX_LEAF_VERTICES}")
    out_positions = np.empty((vertex_src.shape[0], 3), dtype=np.float32)
    _gather_rows_f32(positions, vertex_src, out_positions)
    out_normals = np.empty((vertex_src.shape[0], 3), dtype=np.float32)
    _gather_rows_f32(normals, vertex_src, out_normals)
    out_colors = None
    if colors is not None:
        out_colors = np.empty((vertex_src.shape[0], 4), dtype=np.uint8)
        _gather_rows_u8x4(colors, vertex_src, out_colors)
    return LeafVertices(out_positions, out_normals, out_colors, indices, leaf_vertex_start, leaf_vertex_count)
