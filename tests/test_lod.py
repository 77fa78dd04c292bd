"""The detail hierarchy (mesh/lod.py) and the detail cut (render/culling.py, ``lod_error``)."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from parrender.mesh import synth
from parrender.mesh.cache import CacheError, load_tree, save_tree
from parrender.mesh.kdtree import build_kdtree_from_mesh
from parrender.mesh.lod import build_lod, draw_geometry, level_table, lod_bytes, node_block
from parrender.mesh.tree import BuildParams
from parrender.render.camera import Camera, frame_matrices
from parrender.render.culling import LodCut, cull
from parrender.render.renderer import RenderSettings

SIZE = (128, 96)
CAM = Camera.orbit(40, 20, 2.6)


@pytest.fixture(scope="module")
def knot():
    """A closed torus knot in 64 leaves of <= 160 triangles: a deep hierarchy over a watertight surface."""
    return build_kdtree_from_mesh(synth.torus_knot(10000), BuildParams(max_leaf_triangles=160))


@pytest.fixture(scope="module")
def colored():
    """A model with per-vertex colours (synth.terrain carries them), small leaves."""
    mesh = synth.terrain(6000)
    assert mesh.colors is not None
    return build_kdtree_from_mesh(mesh, BuildParams(max_leaf_triangles=200))


def _node_triangles(tree, node) -> np.ndarray:
    """(M, 3, 3) float32 corner positions of a node's own geometry (a leaf's, or its simplified one)."""
    if tree.node_left[node] < 0:
        leaf = int(tree.node_leaf_start[node])
        i0, ic = int(tree.leaf_index_start[leaf]), int(tree.leaf_index_count[leaf])
        v0 = int(tree.leaf_vertex_start[leaf])
        idx = np.asarray(tree.indices[i0 : i0 + ic], np.int64) + v0
        return np.asarray(tree.positions)[idx].reshape(-1, 3, 3)
    j0, jc = int(tree.node_lod_index_start[node]), int(tree.node_lod_index_count[node])
    w0 = int(tree.node_lod_vertex_start[node])
    idx = np.asarray(tree.lod_indices[j0 : j0 + jc], np.int64) + w0
    return np.asarray(tree.lod_positions)[idx].reshape(-1, 3, 3)


def _edge_uses(corners: np.ndarray) -> np.ndarray:
    """How many triangles use each undirected edge, edges welded by exact position."""
    flat = corners.reshape(-1, 3)
    _, pid = np.unique(flat, axis=0, return_inverse=True)
    tri = pid.reshape(-1, 3)
    tri = tri[(tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])]
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return counts


def _random_cut(tree, rng) -> list[int]:
    """A random cut below the root: every leaf covered exactly once by a node drawn as itself."""
    out, stack = [], [int(tree.node_left[0]), int(tree.node_right[0])]
    while stack:
        node = stack.pop()
        leaf = tree.node_left[node] < 0
        if leaf or (tree.node_lod_index_count[node] > 0 and rng.random() < 0.15):
            out.append(node)
        else:
            stack += [int(tree.node_right[node]), int(tree.node_left[node])]
    return out


def test_every_inner_node_holds_a_capped_simplified_surface(knot):
    tree = knot
    assert tree.has_lod
    inner = np.flatnonzero(tree.node_left >= 0)
    tris = tree.node_lod_index_count // 3
    assert np.all(tris[inner] <= tree.params.max_leaf_triangles)
    # a node over the cap (its region's locked border is too long for it) has none; the root has one
    assert tris[0] > 0 and (tris[inner] > 0).mean() > 0.8
    assert np.all(tree.node_lod_vertex_count <= 65535)
    # strictly fewer triangles than the subtree's leaves, and the root far fewer
    cum = np.r_[0, np.cumsum(tree.leaf_index_count // 3)]
    leaf_tris = cum[tree.node_leaf_end[inner]] - cum[tree.node_leaf_start[inner]]
    assert np.all(tris[inner] < leaf_tris)
    # errors: 0 on leaves, positive above, never below a child's
    err = tree.node_error
    assert np.all(err[tree.leaf_node] == 0) and np.all(err[inner] > 0)
    assert np.all(err[inner] >= err[tree.node_left[inner]]) and np.all(
        err[inner] >= err[tree.node_right[inner]]
    )
    # every node vertex is one of its subtree's leaf vertices, attributes included
    for node in inner[:: max(1, len(inner) // 7)]:
        w0, wc = int(tree.node_lod_vertex_start[node]), int(tree.node_lod_vertex_count[node])
        leaf0, leaf1 = tree.node_leaf_start[node], tree.node_leaf_end[node]
        v0 = int(tree.leaf_vertex_start[leaf0])
        v1 = int(tree.leaf_vertex_start[leaf1 - 1] + tree.leaf_vertex_count[leaf1 - 1])
        rows = lambda p, n: np.concatenate([p, n], axis=1).view(np.dtype((np.void, 24))).ravel()
        mine = rows(tree.lod_positions[w0 : w0 + wc], tree.lod_normals[w0 : w0 + wc])
        subtree = rows(tree.positions[v0:v1], tree.normals[v0:v1])
        assert np.isin(mine, subtree).all()


def test_the_hierarchy_does_not_depend_on_the_thread_count(knot):
    flat = dataclasses.replace(knot, **{f: None for f in ("node_error", "node_lod_vertex_start",
                               "node_lod_vertex_count", "node_lod_index_start", "node_lod_index_count",
                               "lod_positions", "lod_normals", "lod_colors", "lod_indices")})  # fmt: skip
    one, two = build_lod(flat, threads=1), build_lod(flat, threads=2)
    for name in ("node_error", "node_lod_index_count", "lod_positions", "lod_normals", "lod_indices"):
        np.testing.assert_array_equal(getattr(one, name), getattr(two, name))
        np.testing.assert_array_equal(getattr(one, name), getattr(knot, name))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_any_cut_of_a_closed_model_stays_closed(knot, seed):
    # no cracks: whatever level each branch is drawn at, no edge is left with one triangle (an open
    # edge; simplification may fold a thin part so that an edge has four)
    tree = knot
    assert tree.closed_surface != 0
    assert np.all(_edge_uses(np.concatenate([_node_triangles(tree, int(n)) for n in tree.leaf_node])) == 2)
    cut = _random_cut(tree, np.random.default_rng(seed))
    assert any(tree.node_left[n] >= 0 for n in cut) and any(tree.node_left[n] < 0 for n in cut)
    uses = _edge_uses(np.concatenate([_node_triangles(tree, n) for n in cut]))
    assert np.all(uses % 2 == 0), np.unique(uses, return_counts=True)
    assert (uses == 2).mean() > 0.99


def test_colours_follow_the_simplified_vertices(colored):
    tree = colored
    assert tree.lod_colors is not None and tree.lod_colors.shape == (tree.lod_positions.shape[0], 4)
    key = lambda p: np.ascontiguousarray(p).view(np.dtype((np.void, 12))).ravel()
    src = dict(zip(key(tree.positions).tolist(), map(tuple, np.asarray(tree.colors))))
    got = [src[k] for k in key(tree.lod_positions).tolist()]
    np.testing.assert_array_equal(np.array(got, np.uint8), tree.lod_colors)


def test_a_tree_built_without_the_hierarchy_has_none(knot):
    tree = build_kdtree_from_mesh(synth.torus_knot(2000), BuildParams(max_leaf_triangles=160, lod=False))
    assert not tree.has_lod and lod_bytes(tree) == 0 and level_table(tree) == []
    with pytest.raises(ValueError, match="lod"):
        BuildParams(lod=1)


def test_level_table_counts_every_node(knot):
    rows = level_table(knot)
    assert sum(r["nodes"] for r in rows) == knot.node_count
    assert rows[-1]["triangles"] == knot.triangle_count  # the deepest level: the leaves (balanced tree)
    assert all(a["max_error"] >= b["max_error"] for a, b in itertools.pairwise(rows))
    assert all(a["triangles"] <= b["triangles"] for a, b in itertools.pairwise(rows))


# --------------------------------------------------------------------------- cache


def test_the_cache_keeps_the_hierarchy(tmp_path, colored):
    path = tmp_path / "t.prcache"
    save_tree(path, colored, {"kind": "test"})
    back = load_tree(path, verify="full")
    assert back.has_lod and back.lod_build_s == pytest.approx(colored.lod_build_s)
    for name in ("node_error", "node_lod_vertex_start", "node_lod_index_count", "lod_positions", "lod_colors",
                 "lod_indices"):  # fmt: skip
        np.testing.assert_array_equal(getattr(back, name), getattr(colored, name))


def _broken(tree, **arrays):
    return dataclasses.replace(tree, **arrays)


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda t: {"node_error": np.where(np.arange(t.node_count) == 1, t.node_error * 0, t.node_error)},
         "node_error"),
        (lambda t: {"node_error": np.where(np.arange(t.node_count) == 0, np.float32("nan"), t.node_error)},
         "node_error"),
        (lambda t: {"lod_indices": np.full_like(t.lod_indices, 65535)}, "lod_indices"),
        (lambda t: {"node_lod_index_count": t.node_lod_index_count + 3}, "node_lod_index"),
        (lambda t: {"lod_normals": None}, "lod_normals"),
    ],
    ids=["error below a child", "nan error", "index out of bounds", "runs off", "incomplete"],
)  # fmt: skip
def test_a_damaged_hierarchy_is_refused_on_load(tmp_path, knot, damage, message):
    path = tmp_path / "bad.prcache"
    save_tree(path, _broken(knot, **damage(knot)), {"kind": "test"})
    with pytest.raises(CacheError, match=message):
        load_tree(path)


# --------------------------------------------------------------------------- the cut


def _cut(tree, cam, px, db_range=(0.0, 1.0), size=SIZE):
    m = frame_matrices(cam, tree, *size)
    return cull(tree, m.view_proj, db_range, lod=LodCut.for_frame(px, m.view, m.full_projection, m.full_size))


def test_the_cut_draws_the_coarsest_nodes_within_the_error(knot):
    tree = knot
    m = frame_matrices(CAM, tree, *SIZE)
    for px in (0.5, 2.0, 8.0):
        lod = LodCut.for_frame(px, m.view, m.full_projection, m.full_size)
        res = cull(tree, m.view_proj, frustum_cull=False, lod=lod)
        nodes = np.where(res.leaf_ids >= tree.leaf_count, res.leaf_ids - tree.leaf_count,
                         tree.leaf_node[np.minimum(res.leaf_ids, tree.leaf_count - 1)])  # fmt: skip
        projected = lod.projected_errors(tree.node_center, tree.node_radius, tree.node_error)
        assert np.all(projected[nodes] <= px)
        # coarsest: no drawn node's parent with geometry was within the error
        parent = np.full(tree.node_count, -1)
        inner = np.flatnonzero(tree.node_left >= 0)
        parent[tree.node_left[inner]] = inner
        parent[tree.node_right[inner]] = inner
        up = parent[nodes]
        up = up[(up >= 0)]
        up = up[tree.node_lod_index_count[up] > 0]
        assert np.all(projected[up] > px)
        # every leaf covered exactly once
        covered = np.concatenate([np.arange(tree.node_leaf_start[n], tree.node_leaf_end[n]) for n in nodes])
        np.testing.assert_array_equal(np.sort(covered), np.arange(tree.leaf_count))
    assert res.lod_count > 0


def test_a_coarse_node_across_db_ranges_is_drawn_once_by_the_range_of_its_first_leaf(knot):
    tree = knot
    cam = Camera.orbit(40, 20, 6.0)  # far: coarse nodes spanning many leaves
    whole = _cut(tree, cam, 2.0)
    assert whole.lod_count > 0
    spans = [n - tree.leaf_count for n in whole.leaf_ids if n >= tree.leaf_count]
    # a cut inside the first coarse node's leaf block
    node = max(spans, key=lambda n: tree.node_leaf_end[n] - tree.node_leaf_start[n])
    inside = float(tree.node_range[tree.leaf_node[tree.node_leaf_start[node] + 1], 0])
    for cuts in ((inside,), (0.3, inside, 0.9) if inside < 0.9 and inside > 0.3 else (inside,)):
        bounds = np.r_[0.0, cuts, 1.0]
        parts = [_cut(tree, cam, 2.0, (a, b)) for a, b in itertools.pairwise(bounds)]
        drawn = np.concatenate([p.leaf_ids for p in parts])
        assert sorted(drawn.tolist()) == sorted(whole.leaf_ids.tolist())  # each item once, by one range
        owner = [i for i, p in enumerate(parts) if tree.leaf_count + node in p.leaf_ids]
        start = tree.node_range[node, 0]
        assert len(owner) == 1 and bounds[owner[0]] <= start < bounds[owner[0] + 1]


def test_db_uploads_hold_the_coarse_nodes_their_range_draws(knot):
    tree = knot
    for first, end in ((0, 10), (10, 37), (37, tree.leaf_count)):
        geo = draw_geometry(tree, first, end, with_lod=True)
        n0, n1 = node_block(tree, first, end)
        nodes = geo.items[geo.items >= tree.leaf_count] - tree.leaf_count
        assert np.all((tree.node_leaf_start[nodes] >= first) & (tree.node_leaf_start[nodes] < end))
        assert set(nodes.tolist()) == {n for n in range(n0, n1) if tree.node_lod_index_count[n] > 0}
        assert (
            geo.indices.shape[0] == geo.index_count.sum() and geo.positions.shape[0] == geo.vertex_count.sum()
        )
    plain = draw_geometry(tree, 3, 9, with_lod=False)
    assert plain.items.tolist() == list(range(3, 9)) and plain.positions.base is not None  # views


# --------------------------------------------------------------------------- frames


def _render(tree, cam=CAM, size=SIZE, settings=None, **kw):
    from parrender.render.single import render_frame

    return render_frame(tree, cam, size, settings or RenderSettings(), **kw)


def test_lod_error_zero_is_the_full_detail_frame_bit_for_bit(ctx, knot):
    flat = build_kdtree_from_mesh(synth.torus_knot(10000), BuildParams(max_leaf_triangles=160, lod=False))
    a = _render(knot, settings=RenderSettings(lod_error=0.0))
    b = _render(flat)
    np.testing.assert_array_equal(a.color, b.color)
    np.testing.assert_array_equal(a.depth, b.depth)
    assert a.result.triangle_count == knot.triangle_count and a.result.cull.lod_count == 0


def test_lod_error_draws_fewer_triangles_and_stays_close(ctx, knot):
    from parrender.measure.quality import image_error

    full = _render(knot)
    errors, triangles = [], []
    for px in (0.5, 2.0, 8.0):
        coarse = _render(knot, cam=CAM, settings=RenderSettings(lod_error=px))
        assert coarse.result.cull.lod_count > 0
        errors.append(image_error(coarse.color, full.color).mse)
        triangles.append(coarse.result.triangle_count)
    assert full.result.triangle_count > triangles[0] > triangles[1] > triangles[2]
    assert 0 < errors[0] < errors[2]  # the image error grows with the knob


@pytest.mark.parametrize(
    "extra",
    [{}, {"position_format": "unorm16"}, {"min_leaf_pixels": 30.0}],
    ids=["plain", "unorm16", "small"],
)
@pytest.mark.parametrize("cuts", [(0.5,), (0.2, 0.45, 0.8)])
def test_db_split_with_lod_error_composites_to_the_single_frame(ctx, knot, cuts, extra):
    settings = RenderSettings(lod_error=2.0, **extra)
    cam = Camera.orbit(40, 20, 4.0)
    full = _render(knot, cam, settings=settings)
    assert full.result.cull.lod_count > 0
    if "min_leaf_pixels" in extra:
        assert full.result.small_leaves_dropped > 0  # small-feature culling drops some items too
    bounds = np.r_[0.0, cuts, 1.0]
    parts = [_render(knot, cam, settings=settings, db_range=(a, b)) for a, b in itertools.pairwise(bounds)]
    assert sum(p.result.leaf_count for p in parts) == full.result.leaf_count
    assert sum(p.result.triangle_count for p in parts) == full.result.triangle_count
    assert sum(p.result.small_triangles_dropped for p in parts) == full.result.small_triangles_dropped
    color, depth = parts[0].color.copy(), parts[0].depth.copy()
    for p in parts[1:]:
        closer = p.depth < depth
        color[closer], depth[closer] = p.color[closer], p.depth[closer]
    np.testing.assert_array_equal(depth, full.depth)
    np.testing.assert_array_equal(color, full.color)


def test_tiles_with_lod_error_assemble_to_the_full_frame(ctx, knot):
    settings = RenderSettings(lod_error=2.0)
    cam = Camera.orbit(40, 20, 4.0)
    w, h = SIZE
    full = _render(knot, cam, settings=settings)
    assert full.result.cull.lod_count > 0
    color = np.zeros_like(full.color)
    for x, tw in ((0, 50), (50, w - 50)):
        for y, th in ((0, 37), (37, h - 37)):
            color[y : y + th, x : x + tw] = _render(
                knot, cam, settings=settings, viewport=(x, y, tw, th)
            ).color
    np.testing.assert_array_equal(color, full.color)


def test_the_knob_is_in_config_and_command_line():
    from parrender import knobs
    from parrender.config import ConfigError, parse_config

    assert knobs.BY_NAME["lod_error"].default == 0.0
    config = parse_config({"compound": {"mode": "2d", "workers": 1}, "render": {"lod_error": 1.5}})
    assert config.render.lod_error == 1.5
    with pytest.raises(ConfigError, match="lod_error"):
        parse_config({"compound": {"mode": "2d", "workers": 1}, "render": {"lod_error": -1}})
    with pytest.raises(ValueError, match="lod_error"):
        RenderSettings(lod_error=float("nan"))


def test_info_shows_the_hierarchy():
    import json
    import subprocess
    import sys

    def info(*extra):
        proc = subprocess.run([sys.executable, "-m", "parrender.cli", "info", "synth:sphere:20000", "--no-cache",
                               *extra], capture_output=True, text=True, timeout=300)  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        return proc.stdout

    text = info()
    assert "detail       " in text and "levels, built in" in text and "extra bytes" in text
    data = json.loads(info("--json"))
    lod = data["lod"]
    assert [r["depth"] for r in lod["levels"]] == list(range(len(lod["levels"])))
    assert lod["levels"][-1]["triangles"] == data["tree_triangles"]  # min_depth 3: all 8 leaves at depth 3
    assert lod["levels"][0]["triangles"] < data["tree_triangles"] / 4
    assert lod["build_s"] > 0 and 0 < lod["extra_ratio"] < 1.2


def _point_triangle_distance(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(N,) distance from each point (N, 3) to the nearest of the triangles (M, 3, 3), float64."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac = b - a, c - a
    n = np.cross(ab, ac)
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-300
    ap = p[:, None, :] - a[None]
    d1, d2 = (ab[None] * ap).sum(-1), (ac[None] * ap).sum(-1)
    bp = p[:, None, :] - b[None]
    d3, d4 = (ab[None] * bp).sum(-1), (ac[None] * bp).sum(-1)
    cp = p[:, None, :] - c[None]
    d5, d6 = (ab[None] * cp).sum(-1), (ac[None] * cp).sum(-1)
    # the projection lies inside when all three barycentric numerators are >= 0 (Ericson)
    inside = (d3 * d6 - d5 * d4 >= 0) & (d5 * d2 - d1 * d6 >= 0) & (d1 * d4 - d3 * d2 >= 0)
    plane = np.abs((ap * n[None]).sum(-1))

    def segment(p0, p1):
        d = p1 - p0
        t = np.clip(((p[:, None, :] - p0[None]) * d[None]).sum(-1) / ((d * d).sum(-1)[None] + 1e-300), 0, 1)
        return np.linalg.norm(p[:, None, :] - (p0[None] + t[..., None] * d[None]), axis=-1)

    edges = np.minimum(np.minimum(segment(a, b), segment(b, c)), segment(c, a))
    return np.where(inside, plane, edges).min(axis=1)


def test_the_stored_error_bounds_the_deviation(knot):
    # every source vertex under a node lies within the node's error of its simplified surface
    tree = knot
    rng = np.random.default_rng(0)
    for node in np.flatnonzero((tree.node_left >= 0) & (tree.node_lod_index_count > 0)):
        tri = _node_triangles(tree, int(node)).astype(np.float64)
        l0, l1 = tree.node_leaf_start[node], tree.node_leaf_end[node]
        v0 = int(tree.leaf_vertex_start[l0])
        v1 = int(tree.leaf_vertex_start[l1 - 1] + tree.leaf_vertex_count[l1 - 1])
        pts = np.asarray(tree.positions[v0:v1], np.float64)
        pts = pts[rng.choice(pts.shape[0], min(pts.shape[0], 400), replace=False)]
        assert _point_triangle_distance(pts, tri).max() <= float(tree.node_error[node]), node
