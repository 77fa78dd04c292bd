"""Content validation of a kd-tree: the tables and indices that unchecked code follows.

A checksum proves only that bytes are as their writer meant them, and whoever can put a file into
a cache directory can write valid checksums (and a verification stamp next to it, see
``model.load_model``). The numbers in the tree are indices that unchecked code follows: the numba
culling kernels walk ``node_left``/``node_right`` and read the node arrays at ``leaf_node`` and
``node_leaf_start``..``node_leaf_end`` without bounds checks, and the GPU fetches vertex
``baseVertex + index`` from a buffer sized by ``leaf_vertex_start``/``leaf_vertex_count``. So
every load validates the content, whatever the verify mode, in two parts:

* :func:`validate_tables`: the node and leaf tables describe exactly the tree ``tree.py`` lays
  out (preorder children and subtree ends, which also rules out cycles and shared children; the
  leaf list and blocks; per-leaf vertex and index runs that tile ``positions`` and ``indices``
  exactly, at most 65535 vertices and whole triangles per leaf), with finite boxes and spheres and
  DB ranges in [0, 1]. It reads O(nodes + leaves) bytes, all at the start of the data, and runs
  on every load. The detail hierarchy (``mesh/lod.py``), when present, is checked the same way:
  all of its arrays or none, errors finite, >= 0, 0 on leaves and never below a child's (the cut
  relies on that), per-node runs tiling its arrays with at most 65535 vertices and the leaf cap in
  whole triangles per node, empty on leaves.
* :func:`validate_leaf_geometry`: every uint16 index below its own leaf's vertex count (so an index
  cannot reach another leaf's vertices, nor past the uploaded buffer), and triangle ids in range.
  It reads all of ``indices`` and ``triangle_ids``, in one vectorised reduction per array, and runs
  on every load except a pinned one (``Expect(file_id=...)``). It also checks the hierarchy's indices of the nodes whose
  first leaf lies in the range (``validate_lod_geometry``): the coarse nodes a DB worker holding
  those leaves uploads.

Why the geometry pass runs on header-only loads too: header-only mode exists to skip checksums,
which a forger defeats anyway, not to skip safety; and the pass is cheap next to what a load leads
to (it is a single streaming read of 2 bytes per index and 4 per triangle id).

Why a pinned load skips it: a pinned load is a DB worker mapping the very file whose id the master
took from its own unpinned, hence fully validated, open (``LoadedModel.cache_file_id``); a replaced
file fails the pin, and the master keeps the file mapped, so its inode cannot be reused meanwhile.
Re-reading every index in every worker would page the whole index array into each of them, which
the leaf-ordered layout exists to avoid (next section). A worker that wants its own check calls
``validate_leaf_geometry(tree, first_leaf, end_leaf)`` over its share, which reads only pages it
is about to upload anyway.

What no check at load time can prevent: the arrays are shared mappings, so whoever can write the
mapped file itself (not merely the directory) can change it after it was validated. ``save_tree``
never modifies a file in place and creates caches writable by their owner only; but a file planted
by someone else stays writable by them.
"""

from __future__ import annotations

import os

import numpy as np

from parrender.mesh.tree import MAX_LEAF_VERTICES, KdTree

from .format import CacheError


def _bad(path: str | os.PathLike, name: str, detail: str) -> CacheError:
    return CacheError(path, f"invalid array {name}", detail)


def _first(mask: np.ndarray) -> int:
    """Position of the first True in ``mask``, or -1 (``argmax`` alone cannot tell "none" from 0)."""
    return int(np.argmax(mask)) if mask.any() else -1


def validate_tables(tree: KdTree, path: str | os.PathLike = "<tree>") -> None:
    """Check that the node and leaf tables of ``tree`` describe a well-formed tree; raise :class:`CacheError`.

    Everything that culling kernels and the renderer index with is checked, so that no value
    read from these tables can send them outside an array: the preorder structure (children,
    subtree ends, leaf blocks, the leaf list), finite boxes and spheres, DB ranges in [0, 1] with
    ascending leaf starts, and contiguous per-leaf vertex and index runs that exactly cover
    ``positions`` and ``indices`` with at most 65535 vertices and whole triangles per leaf. Costs
    O(nodes + leaves) and reads nothing else. The error names the array and the first bad entry.
    """
    n, n_leaves = tree.node_count, tree.leaf_count
    if n == 0 or n_leaves == 0:
        raise _bad(path, "node_left", f"{n} nodes and {n_leaves} leaves: a tree has at least one of each")
    if n >= _INT32_END:  # node ids are int32; below this bound id + 1 cannot wrap either
        raise _bad(path, "node_left", f"{n} nodes do not fit int32 node ids")
    # Each test is a whole-array reduction first; the first bad entry is looked up only on failure.
    for name in ("node_lo", "node_hi", "node_center", "node_radius"):
        values = np.asarray(getattr(tree, name))
        if not np.isfinite(values).all():
            at = _first(~np.isfinite(values.reshape(n, -1)).all(axis=1))
            raise _bad(path, name, f"non-finite value at node {at}: {values[at].tolist()}")
    radius = np.asarray(tree.node_radius)
    if radius.min() < 0:
        at = _first(radius < 0)
        raise _bad(path, "node_radius", f"negative radius {radius[at]} at node {at}")
    ranges = np.asarray(tree.node_range)
    r0, r1 = ranges[:, 0], ranges[:, 1]
    # min/max propagate NaN, and NaN fails the comparison: no separate finiteness test needed
    if not (ranges.min() >= 0.0 and ranges.max() <= 1.0) or (r0 > r1).any():
        at = _first(~((r0 >= 0.0) & (r0 <= r1) & (r1 <= 1.0)))
        raise _bad(
            path, "node_range", f"node {at} has range {ranges[at].tolist()}, not 0 <= start <= end <= 1"
        )

    # Preorder: node i's subtree is [i, node_end[i]); an inner node's left child is i + 1 and its
    # right child starts where the left subtree ends. Checking exactly that (rather than "children
    # have larger ids") also rules out shared children, whose DAG a culling walk would expand
    # exponentially. (int32 throughout: n < 2**31 was checked, so nothing wraps.)
    left, right = np.asarray(tree.node_left), np.asarray(tree.node_right)
    end = np.asarray(tree.node_end)
    ids = np.arange(n, dtype=np.int32)
    is_leaf = left == -1
    at = _first(is_leaf != (right == -1))
    if at >= 0:
        raise _bad(
            path,
            "node_right",
            f"node {at} has children {left[at]} and {right[at]}: both or neither must be -1",
        )
    at = _first((end <= ids) | (end > n))
    if at >= 0:
        raise _bad(path, "node_end", f"node {at} has subtree end {end[at]}, outside ({at}, {n}]")
    inner = ~is_leaf
    at = _first(is_leaf & (end != ids + 1))
    if at >= 0:
        raise _bad(path, "node_end", f"leaf node {at} has subtree end {end[at]}, expected {at + 1}")
    if end[0] != n:
        raise _bad(path, "node_end", f"root subtree ends at {end[0]}, expected {n}: nodes unreachable")
    at = _first(inner & (left != ids + 1))
    if at >= 0:
        raise _bad(path, "node_left", f"node {at} has left child {left[at]}, expected {at + 1} in preorder")
    if inner[-1]:  # the last node's left child would be n
        raise _bad(path, "node_left", f"node {n - 1}, the last one, has children {left[-1]} and {right[-1]}")
    # inner nodes now have left = i + 1 < n, whose subtree ends at end[i + 1]
    at = _first(inner[:-1] & ((right[:-1] != end[1:]) | (right[:-1] >= n)))
    if at >= 0:
        raise _bad(path, "node_right", f"node {at} has right child {right[at]}, expected {end[at + 1]}, "
                   "where its left subtree ends")  # fmt: skip
    # inner nodes now have 0 < right < n; leaves' -1 is clipped to 0 and masked
    at = _first(inner & (end != end.take(right, mode="clip")))
    if at >= 0:
        raise _bad(
            path,
            "node_end",
            f"node {at} has subtree end {end[at]}, its right child's ends at {end[right[at]]}",
        )

    # Leaves are numbered in preorder, so the leaves under node i are those among nodes [i, end[i]).
    leaf_ids = np.flatnonzero(is_leaf)
    leaf_node = np.asarray(tree.leaf_node)
    if leaf_ids.shape[0] != n_leaves:
        raise _bad(path, "leaf_node", f"{n_leaves} leaves listed, the node table has {leaf_ids.shape[0]}")
    at = _first(leaf_node != leaf_ids)
    if at >= 0:
        raise _bad(
            path, "leaf_node", f"leaf {at} is node {leaf_node[at]}, expected node {leaf_ids[at]} in preorder"
        )
    upto = np.cumsum(is_leaf, dtype=np.int32)  # leaves among nodes [0, i]
    leaf_start = upto - is_leaf
    leaf_end = upto.take(end - 1)  # end is in (i, n], so end - 1 is a node id
    for name, want in (("node_leaf_start", leaf_start), ("node_leaf_end", leaf_end)):
        got = np.asarray(getattr(tree, name))
        at = _first(got != want)
        if at >= 0:
            raise _bad(path, name, f"node {at} says {got[at]}, its subtree's leaves are "
                       f"[{leaf_start[at]}, {leaf_end[at]})")  # fmt: skip
    starts = r0[leaf_ids]
    at = _first(starts[1:] < starts[:-1])
    if at >= 0:
        raise _bad(
            path, "node_range", f"leaf {at + 1} starts at {starts[at + 1]}, before leaf {at} ({starts[at]})"
        )

    # Per-leaf runs: counts bounded first, so their int64 prefix sums cannot overflow and every
    # start that equals a prefix sum lies in [0, total].
    for kind, total, limit, multiple in (("vertex", tree.vertex_count, MAX_LEAF_VERTICES, 1),
                                         ("index", int(tree.indices.shape[0]), None, 3)):  # fmt: skip
        counts = np.asarray(getattr(tree, f"leaf_{kind}_count"))
        bad = counts < 0
        if multiple != 1:
            bad |= counts % multiple != 0
        if limit is not None:
            bad |= counts > limit
        at = _first(bad)
        if at >= 0:
            rule = f"<= {limit}" if limit is not None else f"a multiple of {multiple}"
            raise _bad(
                path, f"leaf_{kind}_count", f"leaf {at} has count {counts[at]}: must be >= 0 and {rule}"
            )
        ends = np.cumsum(counts, dtype=np.int64)
        want = ends - counts  # each run starts where the previous one ends, the first at 0
        got = np.asarray(getattr(tree, f"leaf_{kind}_start"))
        at = _first(got != want)
        if at >= 0:
            raise _bad(path, f"leaf_{kind}_start", f"leaf {at} starts at {got[at]}, expected {want[at]}, "
                       "where the previous leaf ends")  # fmt: skip
        if ends[-1] != total:
            raise _bad(
                path, f"leaf_{kind}_count", f"leaves hold {ends[-1]} {kind} entries, the array has {total}"
            )

    _validate_lod_tables(tree, path, is_leaf)


def _validate_lod_tables(tree: KdTree, path, is_leaf: np.ndarray) -> None:
    """The detail hierarchy: all of it or none; errors finite, >= 0, 0 on leaves and never below a
    child's; per-node runs that tile the hierarchy's arrays in node order, empty on leaves, at most
    65535 vertices and the leaf cap in whole triangles per node."""
    from parrender.mesh.lod import LOD_ARRAY_FIELDS

    present = {name for name in LOD_ARRAY_FIELDS if getattr(tree, name) is not None}
    want = set(LOD_ARRAY_FIELDS) - (set() if tree.colors is not None else {"lod_colors"})
    if not present:
        return
    if present != want:
        missing = sorted(want - present) or sorted(present - want)
        raise _bad(path, missing[0], f"the detail hierarchy is incomplete: {sorted(want ^ present)}")
    n = tree.node_count
    err = np.asarray(tree.node_error)
    if not np.isfinite(err).all() or err.min() < 0:
        at = _first(~(np.isfinite(err) & (err >= 0)))
        raise _bad(path, "node_error", f"node {at} has error {err[at]}: must be finite and >= 0")
    at = _first(is_leaf & (err != 0))
    if at >= 0:
        raise _bad(path, "node_error", f"leaf node {at} has error {err[at]}: a leaf is the source itself")
    left, right = np.asarray(tree.node_left), np.asarray(tree.node_right)
    inner = np.flatnonzero(~is_leaf)
    bad = (err[inner] < err[left[inner]]) | (err[inner] < err[right[inner]])
    at = _first(bad)
    if at >= 0:
        nd = int(inner[at])
        raise _bad(path, "node_error", f"node {nd} has error {err[nd]}, below a child's "
                   f"({err[left[nd]]}, {err[right[nd]]}): errors must not decrease upward")  # fmt: skip
    cap = int(tree.params.max_leaf_triangles)
    for kind, array, limit, multiple in (("vertex", tree.lod_positions, MAX_LEAF_VERTICES, 1),
                                         ("index", tree.lod_indices, 3 * cap, 3)):  # fmt: skip
        counts = np.asarray(getattr(tree, f"node_lod_{kind}_count"))
        bad = (counts < 0) | (counts > limit) | (counts % multiple != 0) | (is_leaf & (counts != 0))
        at = _first(bad)
        if at >= 0:
            raise _bad(path, f"node_lod_{kind}_count", f"node {at} has count {counts[at]}: must be in "
                       f"[0, {limit}], a multiple of {multiple}, and 0 on a leaf")  # fmt: skip
        ends = np.cumsum(counts, dtype=np.int64)
        got = np.asarray(getattr(tree, f"node_lod_{kind}_start"))
        at = _first(got != ends - counts)
        if at >= 0:
            raise _bad(path, f"node_lod_{kind}_start", f"node {at} starts at {got[at]}, expected "
                       f"{(ends - counts)[at]}, where the previous node's run ends")  # fmt: skip
        total = int(np.asarray(array).shape[0])
        if (ends[-1] if n else 0) != total:
            raise _bad(
                path, f"node_lod_{kind}_count", f"nodes hold {ends[-1]} {kind} entries, the array has {total}"
            )
    vc, ic = np.asarray(tree.node_lod_vertex_count), np.asarray(tree.node_lod_index_count)
    at = _first((vc == 0) != (ic == 0))
    if at >= 0:
        raise _bad(path, "node_lod_index_count", f"node {at} has {vc[at]} vertices and {ic[at]} indices")
    for name in ("lod_positions", "lod_normals"):
        values = np.asarray(getattr(tree, name))
        if values.size and not np.isfinite(values).all():
            raise _bad(path, name, "non-finite value")


def validate_lod_geometry(tree: KdTree, leaf_start: int, leaf_end: int, path="<tree>") -> None:
    """Every hierarchy index of the nodes whose first leaf lies in ``[leaf_start, leaf_end)`` (the
    nodes a DB worker holding those leaves draws) is below its node's vertex count."""
    if tree.node_error is None:
        return
    first_leaf = np.asarray(tree.node_leaf_start)
    n0 = int(np.searchsorted(first_leaf, leaf_start, side="left"))
    n1 = int(np.searchsorted(first_leaf, leaf_end, side="left"))
    counts = np.asarray(tree.node_lod_index_count[n0:n1], np.int64)
    nonempty = np.flatnonzero(counts)
    if nonempty.size == 0:
        return
    starts = np.asarray(tree.node_lod_index_start[n0:n1], np.int64)
    i0, i1 = int(starts[nonempty[0]]), int(starts[nonempty[-1]] + counts[nonempty[-1]])
    indices = np.asarray(tree.lod_indices, np.uint16)[i0:i1]
    largest = np.maximum.reduceat(indices, starts[nonempty] - i0)
    vertices = np.asarray(tree.node_lod_vertex_count[n0:n1], np.int64)[nonempty]
    at = _first(largest >= vertices)
    if at >= 0:
        raise _bad(path, "lod_indices", f"node {n0 + int(nonempty[at])} has index {largest[at]}, "
                   f"beyond its {vertices[at]} vertices")  # fmt: skip


_INT32_END = 1 << 31


_NO_SOURCE_BOUND = _INT32_END  # triangle_ids are int32: without a known source size, only negatives are wrong


def validate_leaf_geometry(
    tree: KdTree,
    leaf_start: int = 0,
    leaf_end: int | None = None,
    *,
    source_triangles: int | None = None,
    path: str | os.PathLike = "<tree>",
) -> None:
    """Check the indices and triangle ids of leaves ``[leaf_start, leaf_end)``; raise :class:`CacheError`.

    Every uint16 index must be below its leaf's ``leaf_vertex_count`` (so ``baseVertex + index``
    stays inside the leaf's vertices on the GPU), and every triangle id in ``[0,
    source_triangles)`` (or merely non-negative when the source size is unknown). Requires tables
    that passed :func:`validate_tables`. Reads only the given leaves' slices of ``indices`` and
    ``triangle_ids``, in a few vectorised passes: a DB worker can check exactly its share.
    """
    leaf_end = tree.leaf_count if leaf_end is None else leaf_end
    if not 0 <= leaf_start <= leaf_end <= tree.leaf_count:
        raise ValueError(f"leaf range [{leaf_start}, {leaf_end}) outside [0, {tree.leaf_count}]")
    validate_lod_geometry(tree, leaf_start, leaf_end, path)
    counts = np.asarray(tree.leaf_index_count[leaf_start:leaf_end], np.int64)
    starts = np.asarray(tree.leaf_index_start[leaf_start:leaf_end], np.int64)
    nonempty = np.flatnonzero(counts)
    if nonempty.size == 0:
        return
    i0, i1 = int(starts[nonempty[0]]), int(starts[nonempty[-1]] + counts[nonempty[-1]])
    indices = np.asarray(tree.indices, np.uint16)[i0:i1]
    # Leaves are contiguous (validate_tables), so the segments between consecutive non-empty
    # starts are exactly those leaves' indices: one reduceat gives every leaf's largest index.
    largest = np.maximum.reduceat(indices, starts[nonempty] - i0)
    vertices = np.asarray(tree.leaf_vertex_count[leaf_start:leaf_end], np.int64)[nonempty]
    at = _first(largest >= vertices)
    if at >= 0:
        k = int(nonempty[at])
        s = int(starts[k])
        local = np.asarray(tree.indices[s : s + counts[k]])
        pos = _first(local >= vertices[at])
        raise _bad(path, "indices", f"index {local[pos]} at position {s + pos} exceeds leaf {leaf_start + k}'s "
                   f"{vertices[at]} vertices")  # fmt: skip
    bound = _NO_SOURCE_BOUND if source_triangles is None else int(source_triangles)
    ids = np.asarray(tree.triangle_ids, np.int32)[i0 // 3 : i1 // 3]
    # As uint32 a negative id is >= 2**31, so one max pass catches both ends of the range.
    if ids.size and int(ids.view(np.uint32).max()) >= bound:
        pos = _first((ids < 0) | (ids >= bound))
        rule = f"outside [0, {bound})" if source_triangles is not None else "negative"
        raise _bad(path, "triangle_ids", f"id {ids[pos]} at position {i0 // 3 + pos} is {rule}")
