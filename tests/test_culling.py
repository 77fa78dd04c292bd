"""Frustum/DB-range culling and the screen ROI (no GL needed)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from parrender.mesh import synth
from parrender.mesh.kdtree import build_kdtree_from_mesh
from parrender.mesh.tree import BuildParams
from parrender.render.camera import Camera, frame_matrices
from parrender.render.culling import cull, frustum_planes, screen_roi


@pytest.fixture(scope="module")
def blob_tree():
    return build_kdtree_from_mesh(synth.blob(20000, seed=2), BuildParams(max_leaf_triangles=300))


def _clip(tree, view_proj):
    h = np.c_[tree.positions.astype(np.float64), np.ones(tree.vertex_count)] @ np.asarray(view_proj).T
    return h


def _inside(h):
    w = h[:, 3:4]
    return np.all(np.abs(h[:, :3]) <= w, axis=1) & (w[:, 0] > 0)


CAMERAS = [
    Camera.orbit(0, 0, 3.2),
    Camera.orbit(40, 30, 1.6),
    Camera.orbit(200, -20, 0.9),
    Camera.orbit(90, 60, 0.3),  # inside the model
    Camera(position=(0.9, 0.2, 0.3), target=(2.0, 0.3, 0.3)),  # on the edge, looking out
    Camera.orbit(10, 5, 2.0, projection="orthographic", ortho_height=0.8),
]


@pytest.mark.parametrize("cam", CAMERAS)
def test_culled_leaves_have_no_vertex_in_the_frustum(blob_tree, cam):
    tree = blob_tree
    m = frame_matrices(cam, tree, 120, 80)
    res = cull(tree, m.view_proj)
    drawn = np.zeros(tree.leaf_count, bool)
    drawn[res.leaf_ids] = True
    assert np.all(np.diff(res.leaf_ids) > 0)  # ascending, no duplicates
    inside = _inside(_clip(tree, m.view_proj))
    vert_leaf = np.repeat(np.arange(tree.leaf_count), tree.leaf_vertex_count)
    assert not np.any(inside & ~drawn[vert_leaf]), "a culled leaf has a vertex inside the frustum"
    assert res.visited <= tree.node_count


def test_all_visible_emits_whole_blocks_without_descending(blob_tree):
    tree = blob_tree
    res = cull(tree, frame_matrices(Camera.orbit(0, 0, 6.0), tree, 64, 64).view_proj)
    np.testing.assert_array_equal(res.leaf_ids, np.arange(tree.leaf_count))
    assert res.visited == 1 and res.culled == 0


def test_zooming_in_culls_more(blob_tree):
    tree = blob_tree
    counts = []
    for distance in (4.0, 1.8, 1.2, 0.6):
        res = cull(
            tree,
            frame_matrices(Camera.orbit(30, 10, distance, target=(0.3, 0.0, 0.0)), tree, 64, 64).view_proj,
        )
        counts.append((res.leaf_count, res.culled))
    drawn = [c[0] for c in counts]
    assert drawn[0] == tree.leaf_count
    assert drawn == sorted(drawn, reverse=True) and drawn[-1] < drawn[0] // 2
    assert counts[-1][1] > 0


def test_frustum_cull_off_keeps_everything(blob_tree):
    tree = blob_tree
    vp = frame_matrices(Camera.orbit(90, 60, 0.3), tree, 64, 64).view_proj
    res = cull(tree, vp, frustum_cull=False)
    np.testing.assert_array_equal(res.leaf_ids, np.arange(tree.leaf_count))


@pytest.mark.parametrize("cam", CAMERAS[:4])
def test_every_leaf_drawn_exactly_once_across_db_splits(blob_tree, cam):
    tree = blob_tree
    vp = frame_matrices(cam, tree, 64, 64).view_proj
    whole = cull(tree, vp).leaf_ids
    rng = np.random.default_rng(7)
    leaf_starts = tree.node_range[tree.leaf_node, 0]
    for trial in range(60):
        k = int(rng.integers(1, 8))
        cuts = np.sort(rng.uniform(0, 1, k - 1))
        if trial % 3 == 0:  # split points exactly on leaf borders are the delicate case
            cuts = np.sort(rng.choice(leaf_starts, k - 1))
        bounds = np.r_[0.0, cuts, 1.0]
        parts = [cull(tree, vp, (a, b)).leaf_ids for a, b in itertools.pairwise(bounds)]
        merged = np.concatenate(parts)
        assert len(merged) == len(np.unique(merged)), "a leaf was drawn by two ranges"
        np.testing.assert_array_equal(np.sort(merged), whole)
        for (a, b), ids in zip(itertools.pairwise(bounds), parts):
            s = leaf_starts[ids]
            assert np.all((s >= a) & (s < b))  # eqPly's rule: the range holding the leaf's start


def test_db_range_validation(blob_tree):
    vp = np.eye(4)
    with pytest.raises(ValueError):
        cull(blob_tree, vp, (0.6, 0.4))
    with pytest.raises(ValueError):
        cull(blob_tree, vp, (-0.1, 0.4))
    assert cull(blob_tree, vp, (0.5, 0.5)).leaf_count == 0


def test_frustum_planes_point_inwards():
    m = frame_matrices(Camera.orbit(0, 0, 3.0), ((0, 0, 0), 1.0), 64, 64)
    planes = frustum_planes(m.view_proj)
    assert np.all(planes @ [0, 0, 0, 1] > 0)  # the model centre is inside all six
    np.testing.assert_allclose(np.linalg.norm(planes[:, :3], axis=1), 1.0)


@pytest.mark.parametrize("cam", CAMERAS)
def test_screen_roi_covers_every_drawn_vertex(blob_tree, cam):
    tree = blob_tree
    w, h = 120, 80
    m = frame_matrices(cam, tree, w, h)
    res = cull(tree, m.view_proj)
    x, y, rw, rh = screen_roi(tree, res.leaf_ids, m.view_proj, w, h)
    assert 0 <= x and 0 <= y and x + rw <= w and y + rh <= h
    clip = _clip(tree, m.view_proj)
    vis = _inside(clip)
    if not vis.any():
        return
    ndc = clip[vis, :2] / clip[vis, 3:4]
    px = (ndc[:, 0] + 1) * 0.5 * w
    py = (1 - ndc[:, 1]) * 0.5 * h
    assert px.min() >= x and px.max() <= x + rw and py.min() >= y and py.max() <= y + rh


def test_screen_roi_tight_empty_and_behind_eye(blob_tree):
    tree = blob_tree
    w, h = 200, 100
    m = frame_matrices(Camera.orbit(0, 0, 8.0), tree, w, h)
    res = cull(tree, m.view_proj)
    _x, _y, rw, rh = screen_roi(tree, res.leaf_ids, m.view_proj, w, h)
    assert 0 < rw * rh < w * h / 2  # far away: a small rectangle, not the viewport
    assert screen_roi(tree, np.zeros(0, np.int32), m.view_proj, w, h) == (0, 0, 0, 0)
    inside = frame_matrices(Camera.orbit(0, 0, 0.2), tree, w, h)
    res = cull(tree, inside.view_proj)
    assert screen_roi(tree, res.leaf_ids, inside.view_proj, w, h) == (0, 0, w, h)
