"""The shipped stress camera paths (``configs/paths/``) do what their comments claim.

Every claim is measured with the real code and no timing: the paths are read by
``load_camera_path``, each frame's matrices come from ``frame_matrices`` and the leaves kept by
``culling.cull``, on the default model (``synth:asteroid``) at the size the paths are designed for
(1280x720). Screen coverage is the share of cells of a 64x36 grid that the model's projected
vertices fall into (the model has ~250k vertices, so every covered cell gets some); the projected
bounding sphere gives the model's on-screen centre.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from parrender.render.camera import fit_distance, frame_matrices, load_camera_path
from parrender.render.culling import cull

PATHS_DIR = Path(__file__).resolve().parent.parent / "configs" / "paths"
PATH_NAMES = ("zoom-side", "fly-past", "close-up")
SIZE = (1280, 720)
GRID = (64, 36)  # coverage cells: 20x20 pixels at 1280x720


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    """Where this module's kd-tree cache lives (the bench runs reuse what the tree fixture built)."""
    return tmp_path_factory.mktemp("paths-cache")


@pytest.fixture(scope="module")
def tree(cache_dir):
    """The default model's kd-tree, built once for the module."""
    from parrender.mesh.model import load_model

    return load_model(None, cache_dir=cache_dir).tree


def load(name: str):
    """The shipped path ``name``."""
    return load_camera_path(PATHS_DIR / f"{name}.path")


def view_proj(path, frame: int, tree) -> np.ndarray:
    """``projection @ view`` of the path's frame, exactly as the renderer makes it."""
    return frame_matrices(path.camera_at(frame), tree, *SIZE).view_proj


def coverage(vp: np.ndarray, tree) -> float:
    """Share of the screen's grid cells that hold at least one projected vertex of the model."""
    homo = np.c_[tree.positions.astype(np.float64), np.ones(tree.vertex_count)] @ vp.T
    w = homo[:, 3]
    front = w > 1e-9  # vertices behind the eye do not project onto the screen
    ndc = homo[front, :2] / w[front, None]
    on = np.all(np.abs(ndc) <= 1.0, axis=1)
    hist, _, _ = np.histogram2d(ndc[on, 0], ndc[on, 1], bins=GRID, range=((-1, 1), (-1, 1)))
    return float((hist > 0).mean())


def sphere_centre_ndc(vp: np.ndarray, tree) -> np.ndarray:
    """NDC (x, y) of the projected bounding-sphere centre (the model's on-screen centre)."""
    c = vp @ np.append(np.asarray(tree.node_center[0], dtype=np.float64), 1.0)
    assert c[3] > 0.0, "the model's centre is behind the camera"
    return c[:2] / c[3]


def kept_leaves(vp: np.ndarray, tree) -> int:
    """Leaves frustum culling keeps for the whole frame."""
    return cull(tree, vp).leaf_count


# --------------------------------------------------------------------------- every path


@pytest.mark.parametrize("name", PATH_NAMES)
def test_path_parses_and_loops_without_a_jump(name):
    path = load(name)
    assert len(path.frames) >= 3 and path.loop_frames >= 60  # long enough for a balancer to act on
    # the loop wraps: frame loop_frames is frame 0 again
    np.testing.assert_allclose(path.view_at(path.loop_frames), path.view_at(0), atol=1e-12)
    np.testing.assert_allclose(path.view_at(path.loop_frames + 7), path.view_at(7), atol=1e-12)
    # the last step is the first, so the wrap moves the camera no more than an ordinary frame does
    np.testing.assert_allclose(path.translations[-1], path.translations[0])
    np.testing.assert_allclose(path.rotations_deg[-1], path.rotations_deg[0])
    steps = [np.linalg.norm(path.pose_at(f + 1)[0] - path.pose_at(f)[0]) for f in range(path.loop_frames)]
    assert max(steps) > 0.0  # the camera moves
    assert steps[-1] <= max(steps[:-1]) + 1e-12


@pytest.mark.parametrize("name", PATH_NAMES)
def test_the_model_stays_in_front_of_the_camera(name, tree):
    path = load(name)
    for frame in range(0, path.loop_frames, 5):
        fm = frame_matrices(path.camera_at(frame), tree, *SIZE)
        centre_eye = fm.view @ np.append(np.asarray(tree.node_center[0], dtype=np.float64), 1.0)
        assert centre_eye[2] < 0.0, f"{name} frame {frame}: the model is behind the camera"


# --------------------------------------------------------------------------- (a) zoom onto one side


def test_zoom_side_grows_and_moves_off_centre(tree):
    path = load("zoom-side")
    end = int(path.frames[1] - path.frames[0])
    frames = list(range(0, end + 1, 6))
    covs = [coverage(view_proj(path, f, tree), tree) for f in frames]
    xs = [float(sphere_centre_ndc(view_proj(path, f, tree), tree)[0]) for f in frames]
    # the first frame is the fitted framing of the default spin: the sphere fills the view's height
    assert np.linalg.norm(path.translations[0]) == pytest.approx(
        fit_distance(tree, SIZE[0] / SIZE[1]), abs=0.01
    )
    assert abs(xs[0]) < 0.01
    # over the zoom the model covers more of the screen at every sampled frame, ending at over 3x
    assert all(b > a for a, b in itertools.pairwise(covs)), covs
    assert covs[-1] > 0.8 and covs[-1] > 3.0 * covs[0], covs
    # and its centre moves steadily away from the screen's centre, far to the left
    assert all(b < a for a, b in itertools.pairwise(xs)), xs
    assert xs[-1] < -0.7
    # an even left/right split now sees very different loads: far more of the model on the left half
    vp = view_proj(path, end, tree)
    homo = np.c_[tree.positions.astype(np.float64), np.ones(tree.vertex_count)] @ vp.T
    x = homo[:, 0] / homo[:, 3]
    on = np.abs(x) <= 1.0
    left, right = int((on & (x < 0)).sum()), int((on & (x >= 0)).sum())
    assert left > 1.5 * right
    # and an even DB split loses leaves of its first half (the -x side) to culling, none of the second
    first_half, second_half = (cull(tree, vp, db_range=r).leaf_count for r in ((0.0, 0.5), (0.5, 1.0)))
    assert first_half < second_half == tree.leaf_count // 2


def test_zoom_side_holds_then_returns(tree):
    path = load("zoom-side")
    hold0, hold1 = int(path.frames[1] - path.frames[0]), int(path.frames[2] - path.frames[0])
    np.testing.assert_allclose(path.view_at(hold0), path.view_at(hold1))
    mid_in = coverage(view_proj(path, hold0 // 2, tree), tree)
    back = coverage(view_proj(path, (hold1 + path.loop_frames) // 2, tree), tree)
    full = coverage(view_proj(path, hold0, tree), tree)
    assert back < full and mid_in < full


# --------------------------------------------------------------------------- (b) fly-past


def test_fly_past_crosses_the_screen(tree):
    path = load("fly-past")
    end = int(path.frames[1] - path.frames[0])
    xs = np.array([sphere_centre_ndc(view_proj(path, f, tree), tree)[0] for f in range(0, end + 1, 4)])
    ys = np.array([sphere_centre_ndc(view_proj(path, f, tree), tree)[1] for f in range(0, end + 1, 4)])
    # from past the left edge to past the right edge, always moving right, at a steady height
    assert xs[0] < -1.0 and xs[-1] > 1.0
    assert np.all(np.diff(xs) > 0.0)
    assert np.all(np.abs(ys) < 0.05)
    # the model is on screen in between: at the ends only a sliver shows, mid-way a large part
    ends = max(coverage(view_proj(path, 0, tree), tree), coverage(view_proj(path, end, tree), tree))
    middle = coverage(view_proj(path, end // 2, tree), tree)
    assert ends < 0.1 and middle > 0.25
    # culling follows: leaves leave the frustum at the ends, all are kept mid-way
    assert kept_leaves(view_proj(path, 0, tree), tree) < tree.leaf_count // 4
    assert kept_leaves(view_proj(path, end // 2, tree), tree) == tree.leaf_count
    # and the way back crosses again, right to left
    back = [
        sphere_centre_ndc(view_proj(path, f, tree), tree)[0]
        for f in (end, (end + path.loop_frames) // 2, path.loop_frames - 1)
    ]
    assert back[0] > 1.0 and abs(back[1]) < 0.05 and back[2] < -1.0


# --------------------------------------------------------------------------- (c) close-up


def test_close_up_culls_most_leaves(tree):
    path = load("close-up")
    first, last = int(path.frames[1] - path.frames[0]), int(path.frames[-2] - path.frames[0])
    # every close-up frame (from arriving at the surface to leaving it) keeps well under half the leaves
    kept = np.array([kept_leaves(view_proj(path, f, tree), tree) for f in range(first, last + 1, 3)])
    assert kept.max() <= 0.375 * tree.leaf_count, kept
    assert np.median(kept) <= 0.25 * tree.leaf_count, kept
    # while the model fills most of the screen: a close-up, not a camera looking away
    covs = [coverage(view_proj(path, f, tree), tree) for f in range(first, last + 1, 15)]
    assert min(covs) > 0.5, covs
    # from the far start the same view direction keeps most leaves: culling, not the angle, does it
    far = kept_leaves(view_proj(path, 0, tree), tree)
    assert far >= 0.75 * tree.leaf_count and far >= 2.5 * kept.max()


def test_close_up_starves_one_half_of_an_even_db_split(tree):
    path = load("close-up")
    first, last = int(path.frames[1] - path.frames[0]), int(path.frames[-2] - path.frames[0])
    for frame in range(first, last + 1, 10):
        vp = view_proj(path, frame, tree)
        # db-2's even split: [0, 0.5) draws nothing, [0.5, 1) every kept leaf
        assert cull(tree, vp, db_range=(0.0, 0.5)).leaf_count == 0, frame
        assert cull(tree, vp, db_range=(0.5, 1.0)).leaf_count == kept_leaves(vp, tree) > 0


def test_close_up_views_from_near_the_surface(tree):
    path = load("close-up")
    first = int(path.frames[1] - path.frames[0])
    cam = path.camera_at(first)
    distances = np.linalg.norm(tree.positions.astype(np.float64) - np.asarray(cam.position), axis=1)
    assert distances.min() < 0.3  # normalized units, against the model's 2-unit length
    assert math.dist(cam.position, (0.0, 0.0, 0.0)) < tree.node_radius[0]  # inside the bounding sphere


# --------------------------------------------------------------------------- bench


@pytest.mark.parametrize("name", PATH_NAMES)
def test_bench_runs_each_path(name, egl, tree, cache_dir, tmp_path, capsys, monkeypatch):
    from parrender.cli import main

    monkeypatch.setenv("PARRENDER_CACHE_DIR", str(cache_dir))  # the default model's tree, already built
    out_json = tmp_path / "run.json"
    path = PATHS_DIR / f"{name}.path"
    rc = main(
        [
            "bench",
            "--camera-path",
            str(path),
            "--frames",
            "5",
            "--warmup",
            "1",
            "--size",
            "160x90",
            "--json",
            str(out_json),
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0, out
    assert " ms for 5 frames @ " in out
    doc = json.loads(out_json.read_text())
    assert doc["complete"] is True and len(doc["frames"]) == 5
    loops = load(name).loop_frames
    assert f"{name}.path ({loops} frames a loop" in doc["camera"]
