"""kd-tree build: the KdTree contract checked on random meshes (hypothesis) and on edge cases."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import MODELS
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from parrender.mesh import synth
from parrender.mesh.geometry import normalize, vertex_normals
from parrender.mesh.kdtree import build_kdtree, build_kdtree_from_mesh, leaf_ranges, tree_shape
from parrender.mesh.tree import MAX_LEAF_VERTICES, BuildParams, KdTree


def _centroids_f32(p32: np.ndarray) -> np.ndarray:
    """Centroids exactly as the build computes them: float64 sum / 3, rounded to float32."""
    return (p32.astype(np.float64).sum(axis=1) / 3.0).astype(np.float32)


def _leaf_morton_keys(cent, tri_leaf, n_leaves, bits=10):
    """30-bit Morton code of each centroid, quantized over its own leaf's centroid box (bit by bit)."""
    c = cent.astype(np.float64)
    lo = np.full((n_leaves, 3), np.inf)
    hi = np.full((n_leaves, 3), -np.inf)
    np.minimum.at(lo, tri_leaf, c)
    np.maximum.at(hi, tri_leaf, c)
    extent = (hi - lo)[tri_leaf]
    with np.errstate(invalid="ignore", divide="ignore"):
        q = np.where(extent > 0, (c - lo[tri_leaf]) / extent * float((1 << bits) - 1), 0.0).astype(np.uint64)
    code = np.zeros(len(c), np.uint64)
    for bit in range(bits):
        for axis in range(3):
            code |= ((q[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return code


def check_tree(tree: KdTree, positions, triangles, normals, colors, params: BuildParams) -> None:
    """Assert every invariant of the KdTree contract against the source mesh."""
    m = triangles.shape[0]
    n = tree.node_count
    n_leaves = tree.leaf_count

    # dtypes and shapes
    assert tree.indices.dtype == np.uint16 and tree.indices.shape == (3 * m,)
    assert tree.positions.dtype == np.float32 and tree.normals.dtype == np.float32
    assert tree.triangle_ids.dtype == np.int32
    assert tree.node_range.dtype == np.float64
    for name in ("node_left", "node_right", "node_end", "node_leaf_start", "node_leaf_end", "leaf_node"):
        assert getattr(tree, name).dtype == np.int32 and getattr(tree, name).shape[0] in (n, n_leaves)
    assert tree.leaf_vertex_start.dtype == np.int64 and tree.leaf_index_start.dtype == np.int64

    # every source triangle exactly once
    assert np.array_equal(np.sort(tree.triangle_ids), np.arange(m))
    # inside a leaf, triangles follow a Morton curve over the leaf's centroid box, ties by source id
    tri_leaf = np.repeat(np.arange(n_leaves), tree.leaf_index_count // 3)
    same_leaf = tri_leaf[1:] == tri_leaf[:-1]
    keys = _leaf_morton_keys(_centroids_f32(positions[triangles])[tree.triangle_ids], tri_leaf, n_leaves)
    step, id_step = np.diff(keys.astype(np.int64)), np.diff(tree.triangle_ids)
    assert np.all(~same_leaf | (step > 0) | ((step == 0) & (id_step > 0)))

    # preorder structure: left = i + 1, right = end of left subtree, node_end, leaf blocks
    left, right = tree.node_left, tree.node_right
    is_leaf = left < 0
    assert np.array_equal(is_leaf, right < 0)
    inner = np.flatnonzero(~is_leaf)
    assert np.array_equal(left[inner], inner + 1)
    assert np.array_equal(right[inner], tree.node_end[left[inner]])
    assert np.array_equal(tree.node_end[inner], tree.node_end[right[inner]])
    assert np.array_equal(tree.node_end[is_leaf], np.flatnonzero(is_leaf) + 1)
    assert tree.node_end[0] == n
    assert np.array_equal(tree.leaf_node, np.flatnonzero(is_leaf))
    for i in range(n):
        under = np.flatnonzero((tree.leaf_node >= i) & (tree.leaf_node < tree.node_end[i]))
        assert tree.node_leaf_start[i] == under[0] and tree.node_leaf_end[i] == under[-1] + 1
        assert under.size == tree.node_leaf_end[i] - tree.node_leaf_start[i]

    # contiguous leaf blocks
    tri_counts = tree.leaf_index_count // 3
    assert np.array_equal(tree.leaf_index_count % 3, np.zeros(n_leaves, dtype=np.int32))
    assert np.array_equal(tree.leaf_index_start, np.concatenate([[0], np.cumsum(tree.leaf_index_count)[:-1]]))
    assert np.array_equal(
        tree.leaf_vertex_start, np.concatenate([[0], np.cumsum(tree.leaf_vertex_count)[:-1]])
    )
    assert tree.leaf_vertex_count.sum() == tree.vertex_count
    assert tree.leaf_index_count.sum() == 3 * m

    # uint16 leaf-local indices, unique vertices per leaf
    assert tree.leaf_vertex_count.max() <= MAX_LEAF_VERTICES
    tri_leaf = np.repeat(np.arange(n_leaves), tri_counts)
    local = tree.indices.reshape(-1, 3)
    assert (local < tree.leaf_vertex_count[tri_leaf][:, None]).all()
    src_tris = triangles[tree.triangle_ids]
    for leaf in range(n_leaves):
        s = tree.leaf_index_start[leaf] // 3
        used = np.unique(src_tris[s : s + tri_counts[leaf]])
        assert used.size == tree.leaf_vertex_count[leaf]  # shared within the leaf, no waste
        assert np.unique(local[s : s + tri_counts[leaf]]).size == used.size

    # geometry equals the source after de-indexing
    g = tree.leaf_triangles_global()
    assert np.array_equal(tree.positions[g], positions[src_tris])
    assert np.array_equal(tree.normals[g], normals[src_tris])
    if colors is None:
        assert tree.colors is None
    else:
        assert np.array_equal(tree.colors[g], colors[src_tris])

    # counts per node, balance and split rule
    node_tris = np.zeros(n, dtype=np.int64)
    node_tris[tree.leaf_node] = tri_counts
    for i in range(n - 1, -1, -1):
        if left[i] >= 0:
            node_tris[i] = node_tris[left[i]] + node_tris[right[i]]
    assert node_tris[0] == m
    depth = np.zeros(n, dtype=np.int64)
    for i in inner:
        depth[left[i]] = depth[right[i]] = depth[i] + 1
    assert np.array_equal(node_tris[left[inner]], node_tris[inner] // 2)  # eqPly: left gets n // 2
    assert (np.abs(node_tris[left[inner]] - node_tris[right[inner]]) <= 1).all()
    assert (node_tris[inner] >= 2).all()
    assert ((node_tris[inner] > params.max_leaf_triangles) | (depth[inner] < params.min_depth)).all()
    leaves = tree.leaf_node
    done = (node_tris[leaves] <= params.max_leaf_triangles) & (depth[leaves] >= params.min_depth)
    assert (done | (node_tris[leaves] <= 1)).all()

    # DB ranges: leaves partition [0, 1) in order, inner = union of children
    r = tree.node_range
    assert r[0, 0] == 0.0 and r[0, 1] == 1.0
    lr = r[leaves]
    assert lr[0, 0] == 0.0 and lr[-1, 1] == 1.0
    assert np.array_equal(lr[1:, 0], lr[:-1, 1])
    assert (lr[:, 1] > lr[:, 0]).all()
    assert np.array_equal(lr[:, 0], tree.leaf_index_start / (3.0 * m))
    assert np.array_equal(r[inner, 0], r[left[inner], 0]) and np.array_equal(r[inner, 1], r[right[inner], 1])
    assert np.array_equal(r[left[inner], 1], r[right[inner], 0])

    # bounds: exact box of the node's triangles' vertices, sphere containing them
    first_tri = tree.leaf_index_start[tree.node_leaf_start] // 3
    for i in range(n):
        verts = tree.positions[g[first_tri[i] : first_tri[i] + node_tris[i]].ravel()]
        assert np.array_equal(tree.node_lo[i], verts.min(axis=0))
        assert np.array_equal(tree.node_hi[i], verts.max(axis=0))
        center = tree.node_center[i].astype(np.float64)
        assert np.allclose(
            center, (tree.node_lo[i].astype(np.float64) + tree.node_hi[i]) / 2, rtol=0, atol=1e-6
        )
        dist = np.linalg.norm(verts.astype(np.float64) - center, axis=1)
        assert dist.max() <= float(tree.node_radius[i])
        # containment also when a consumer computes in float32
        dist32 = np.linalg.norm(verts - tree.node_center[i], axis=1)
        assert (dist32 <= tree.node_radius[i]).all()

    # median split: the left child's centroids come first along the split axis
    cent = _centroids_f32(tree.positions[g])
    for i in inner:
        if params.axis_rule == "rotate":
            axis = depth[i] % 3
        else:
            # extents in float64 of the float32 box, first maximum on ties: as the build does
            ext = tree.node_hi[i].astype(np.float64) - tree.node_lo[i]
            axis = int(np.argmax(ext))
        a = first_tri[left[i]]
        b = first_tri[right[i]]
        c = first_tri[i] + node_tris[i]
        assert cent[a:b, axis].max() <= cent[b:c, axis].min()


def _prepare(positions, triangles, colors=None):
    p32, norm = normalize(positions)
    normals = vertex_normals(p32, triangles)
    return p32, normals, norm


@st.composite
def random_meshes(draw):
    """Small meshes with repeated coordinates, degenerate, duplicate and collinear triangles."""
    n_vertices = draw(st.integers(1, 40))
    coords = draw(st.sampled_from([np.array([0.0, 1.0]), np.array([-1.0, 0.0, 0.5, 2.0]), None]))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    if coords is None:
        positions = rng.normal(size=(n_vertices, 3)) * rng.choice([1e-3, 1.0, 1e4])
    else:
        positions = rng.choice(coords, size=(n_vertices, 3))  # lots of exact ties
    n_tri = draw(st.integers(1, 150))
    triangles = rng.integers(0, n_vertices, size=(n_tri, 3)).astype(np.int32)
    if n_tri > 2 and draw(st.booleans()):
        triangles[: n_tri // 3] = triangles[0]  # duplicates, all with the same centroid
    with_colors = draw(st.booleans())
    colors = rng.integers(0, 256, size=(n_vertices, 4)).astype(np.uint8) if with_colors else None
    params = BuildParams(
        max_leaf_triangles=draw(st.integers(1, 8)),
        axis_rule=draw(st.sampled_from(["longest", "rotate"])),
        min_depth=draw(st.integers(0, 4)),
    )
    return positions, triangles, colors, params


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(random_meshes())
def test_contract_on_random_meshes(case):
    positions, triangles, colors, params = case
    p32, normals, norm = _prepare(positions, triangles)
    tree = build_kdtree(p32, triangles, normals, colors, norm, params)
    check_tree(tree, p32, triangles, normals, colors, params)
    assert tree.params == params and tree.normalization == norm


def test_deterministic_with_ties():
    # All triangles share one centroid: only the tie-break (other axes, then id) orders them.
    rng = np.random.default_rng(1)
    positions = rng.normal(size=(30, 3))
    triangles = np.tile(np.array([[0, 1, 2], [2, 1, 0], [1, 2, 0]], dtype=np.int32), (50, 1))
    p32, normals, norm = _prepare(positions, triangles)
    params = BuildParams(max_leaf_triangles=4)
    a = build_kdtree(p32, triangles, normals, None, norm, params)
    b = build_kdtree(p32, triangles, normals, None, norm, params)
    check_tree(a, p32, triangles, normals, None, params)
    for name, arr in a.array_items():
        assert np.array_equal(arr, getattr(b, name)), name


def test_single_triangle_is_one_leaf():
    positions = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    triangles = np.array([[0, 1, 2]], dtype=np.int32)
    p32, normals, norm = _prepare(positions, triangles)
    tree = build_kdtree(p32, triangles, normals, None, norm)  # min_depth 3 cannot split 1 triangle
    assert tree.node_count == 1 and tree.leaf_count == 1 and tree.depth() == 0
    assert tree.node_range.tolist() == [[0.0, 1.0]]
    check_tree(tree, p32, triangles, normals, None, BuildParams())


def test_tiny_mesh_reaches_min_depth_where_it_can():
    positions = np.random.default_rng(2).normal(size=(20, 3))
    triangles = np.arange(15, dtype=np.int32).reshape(5, 3)
    p32, normals, norm = _prepare(positions, triangles)
    tree = build_kdtree(p32, triangles, normals, None, norm)
    # 5 -> 2 + 3 -> (1, 1) + (1, 2) -> the last 2 splits at depth 2: 5 one-triangle leaves
    assert tree.leaf_count == 5 and (tree.leaf_index_count == 3).all() and tree.depth() == 3
    check_tree(tree, p32, triangles, normals, None, BuildParams())


def test_no_triangles_is_an_error():
    p32 = np.zeros((3, 3), dtype=np.float32)
    with pytest.raises(ValueError, match="without triangles"):
        build_kdtree(p32, np.zeros((0, 3), np.int32), p32, None, normalize(p32.astype(np.float64))[1])
    with pytest.raises(ValueError):
        tree_shape(0, BuildParams())


def test_bad_inputs_are_errors():
    p32 = np.zeros((3, 3), dtype=np.float32)
    norm = normalize(p32.astype(np.float64))[1]
    tri = np.array([[0, 1, 2]], dtype=np.int32)
    with pytest.raises(ValueError, match="out of range"):
        build_kdtree(p32, tri + 1, p32, None, norm)
    with pytest.raises(ValueError, match="normals"):
        build_kdtree(p32, tri, p32[:2], None, norm)
    with pytest.raises(ValueError, match="colors"):
        build_kdtree(p32, tri, p32, np.zeros((3, 3), np.uint8), norm)
    bad = p32.copy()
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        build_kdtree(bad, tri, p32, None, norm)


def test_leaf_vertex_cap_with_unshared_vertices():
    # A triangle soup at exactly the leaf cap: 21845 triangles per leaf -> 65535 unique vertices.
    m = 2 * 21845
    rng = np.random.default_rng(3)
    positions = rng.random((3 * m, 3))
    triangles = np.arange(3 * m, dtype=np.int32).reshape(m, 3)
    p32, normals, norm = _prepare(positions, triangles)
    tree = build_kdtree(p32, triangles, normals, None, norm, BuildParams(min_depth=1))
    assert tree.leaf_count == 2
    assert tree.leaf_vertex_count.tolist() == [MAX_LEAF_VERTICES, MAX_LEAF_VERTICES]
    assert int(tree.indices.max()) == MAX_LEAF_VERTICES - 1
    g = tree.leaf_triangles_global()
    assert np.array_equal(tree.positions[g], p32[triangles[tree.triangle_ids]])


@pytest.mark.parametrize("name", sorted(synth.SYNTH_MODELS))
@pytest.mark.parametrize("axis_rule", ["longest", "rotate"])
def test_synth_models_default_params(name, axis_rule):
    mesh = synth.SYNTH_MODELS[name](3000, seed=1)
    params = BuildParams(max_leaf_triangles=200, axis_rule=axis_rule)
    tree = build_kdtree_from_mesh(mesh, params)
    p32, _norm = normalize(mesh.positions)
    normals = vertex_normals(p32, mesh.triangles)
    check_tree(tree, p32, mesh.triangles, normals, mesh.colors, params)
    assert tree.has_colors == (mesh.colors is not None)


def test_leaf_ranges_partition_exactly():
    starts = np.array([0, 7, 14, 21])
    r = leaf_ranges(starts, 29)
    assert r[0, 0] == 0.0 and r[-1, 1] == 1.0 and np.array_equal(r[1:, 0], r[:-1, 1])


def test_shape_depends_only_on_count():
    params = BuildParams(max_leaf_triangles=100)
    shape = tree_shape(1000, params)
    assert shape["leaf_node"].size == 16  # 1000 -> 500 -> 250 -> 125 -> 62/63
    assert shape["tri_count"][shape["leaf_node"]].sum() == 1000


def test_int64_triangles_and_float64_positions_are_accepted():
    mesh = synth.sphere(500)
    p32, norm = normalize(mesh.positions)
    normals = vertex_normals(p32, mesh.triangles)
    a = build_kdtree(p32, mesh.triangles, normals, None, norm, BuildParams(max_leaf_triangles=50))
    b = build_kdtree(p32.astype(np.float64), mesh.triangles.astype(np.int64), normals, None, norm,
                     BuildParams(max_leaf_triangles=50))  # fmt: skip
    for name, arr in a.array_items():
        assert np.array_equal(arr, getattr(b, name)), name


REAL_MODEL = MODELS / "bunny_res2.ply"


@pytest.mark.skipif(not REAL_MODEL.exists(), reason="shared models not available")
def test_real_scan_contract():
    plyfile = pytest.importorskip("plyfile")
    data = plyfile.PlyData.read(str(REAL_MODEL))
    v = data["vertex"]
    positions = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
    triangles = np.stack(data["face"]["vertex_indices"]).astype(np.int32)
    p32, normals, norm = _prepare(positions, triangles)
    params = BuildParams(max_leaf_triangles=600)
    tree = build_kdtree(p32, triangles, normals, None, norm, params)
    check_tree(tree, p32, triangles, normals, None, params)


def test_threads_do_not_change_the_tree():
    from parrender.mesh.kdtree import PARALLEL_MIN_TRIANGLES

    mesh = synth.blob(PARALLEL_MIN_TRIANGLES + 10_000, seed=4)
    p32, normals, norm = _prepare(mesh.positions, mesh.triangles)
    params = BuildParams(max_leaf_triangles=5000)
    a = build_kdtree(p32, mesh.triangles, normals, None, norm, params, threads=1)
    b = build_kdtree(p32, mesh.triangles, normals, None, norm, params, threads=3)
    for name, arr in a.array_items():
        assert np.array_equal(arr, getattr(b, name)), name


def test_leaf_boxes_are_one_computation_for_the_tree_and_the_quantizer():
    from parrender.mesh.bounds import vertex_run_boxes
    from parrender.render.quantize import leaf_boxes

    tree = build_kdtree_from_mesh(synth.blob(20_000), BuildParams(max_leaf_triangles=500))
    lo, hi = vertex_run_boxes(tree.positions, tree.leaf_vertex_start, tree.leaf_vertex_count)
    for leaf in (0, tree.leaf_count // 2, tree.leaf_count - 1):  # against a plain min/max
        s, n = int(tree.leaf_vertex_start[leaf]), int(tree.leaf_vertex_count[leaf])
        assert np.array_equal(lo[leaf], tree.positions[s : s + n].min(axis=0))
        assert np.array_equal(hi[leaf], tree.positions[s : s + n].max(axis=0))
    assert np.array_equal(np.asarray(tree.node_lo)[tree.leaf_node], lo)
    assert np.array_equal(np.asarray(tree.node_hi)[tree.leaf_node], hi)
    assert np.array_equal(leaf_boxes(tree.positions, tree.leaf_vertex_start, tree.leaf_vertex_count)[0], lo)
    empty_lo, empty_hi = vertex_run_boxes(tree.positions, np.array([5]), np.array([0]))
    assert not empty_lo.any() and not empty_hi.any()  # an empty run: the zero box
