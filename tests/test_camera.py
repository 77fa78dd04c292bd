"""Camera math: frusta, tiling, stereo, near/far fitting, camera paths (no GL needed)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from parrender.render.camera import (
    DEFAULT_FOV_Y_DEG,
    Camera,
    CameraPathError,
    Frustum,
    euler_matrix,
    fit_near_far,
    frame_frustum,
    frame_matrices,
    load_camera_path,
    spin_camera,
    stereo_eye,
    sub_frustum,
)


def _split(n: int, k: int) -> list[tuple[int, int]]:
    edges = np.linspace(0, n, k + 1).round().astype(int)
    return [(int(a), int(b - a)) for a, b in itertools.pairwise(edges) if b > a]


def _to_pixels(proj: np.ndarray, points_eye: np.ndarray, width: int, height: int) -> np.ndarray:
    """Eye-space points -> (x, y-from-top) pixel coordinates of a width x height output."""
    h = np.c_[points_eye, np.ones(len(points_eye))] @ proj.T
    ndc = h[:, :3] / h[:, 3:4]
    return np.c_[(ndc[:, 0] + 1) * 0.5 * width, (1 - ndc[:, 1]) * 0.5 * height]


# --------------------------------------------------------------------------- camera basics


def test_orbit_looks_at_target_from_distance():
    cam = Camera.orbit(37.0, 25.0, distance=4.0, target=(0.1, -0.2, 0.3))
    v = cam.view_matrix()
    target_eye = v @ np.array([0.1, -0.2, 0.3, 1.0])
    np.testing.assert_allclose(target_eye[:3], [0, 0, -4.0], atol=1e-12)
    np.testing.assert_allclose(v[:3, :3] @ v[:3, :3].T, np.eye(3), atol=1e-12)  # rigid
    assert cam.focal_distance == pytest.approx(4.0)


@pytest.mark.parametrize("elevation", [90.0, -90.0])
def test_orbit_poles_stay_well_defined(elevation):
    v = Camera.orbit(10.0, elevation, 3.0).view_matrix()
    assert np.all(np.isfinite(v))
    np.testing.assert_allclose(v[:3, :3] @ v[:3, :3].T, np.eye(3), atol=1e-12)


def test_camera_validates():
    with pytest.raises(ValueError):
        Camera(projection="fisheye")
    with pytest.raises(ValueError):
        Camera(position=(0, 0, 0), target=(0, 0, 0))
    with pytest.raises(ValueError):
        Camera(fov_y_deg=0.0)


def test_model_matrix_order():
    # Rx(90) @ Rz(90): z-rotation first, then x
    m = Camera(model_rotation_deg=(90, 0, 90)).model_matrix()
    np.testing.assert_allclose(
        m[:3, :3] @ [1, 0, 0], euler_matrix((90, 0, 0))[:3, :3] @ [0, 1, 0], atol=1e-12
    )


def test_frustum_matrix_maps_corners_to_ndc_cube():
    f = Frustum(-0.3, 0.5, -0.2, 0.4, 1.0, 10.0)
    m = f.matrix()
    for x, y, z in [(f.left, f.bottom, -f.near), (f.right, f.top, -f.near)]:
        c = m @ [x, y, z, 1.0]
        ndc = c[:3] / c[3]
        np.testing.assert_allclose(np.abs(ndc[:2]), 1.0, atol=1e-12)
        assert ndc[2] == pytest.approx(-1.0)
    c = m @ [0, 0, -10.0, 1]
    assert c[2] / c[3] == pytest.approx(1.0)
    o = Frustum(-1, 1, -1, 1, -2.0, 3.0, orthographic=True).matrix()
    assert (o @ [0, 0, 2.0, 1])[2] == pytest.approx(-1.0)
    assert (o @ [0, 0, -3.0, 1])[2] == pytest.approx(1.0)


# --------------------------------------------------------------------------- tiling


@settings(max_examples=40, deadline=None)
@given(
    w=st.integers(1, 400),
    h=st.integers(1, 300),
    nx=st.integers(1, 9),
    ny=st.integers(1, 9),
    ortho=st.booleans(),
    eye=st.floats(-0.1, 0.1),
)
def test_sub_frusta_tile_the_frustum_exactly(w, h, nx, ny, ortho, eye):
    cam = Camera.orbit(20, 10, projection="orthographic" if ortho else "perspective")
    full = frame_frustum(cam, w, h, 0.5 if not ortho else -1.0, 5.0, eye=eye)
    xs, ys = _split(w, min(nx, w)), _split(h, min(ny, h))
    tiles = {(x, y): sub_frustum(full, w, h, (x, y, tw, th)) for x, tw in xs for y, th in ys}
    # neighbours share their edges bit for bit, and the outer edges are the full frustum's
    for (x, y), t in tiles.items():
        assert (t.near, t.far, t.orthographic) == (full.near, full.far, full.orthographic)
        if x == 0:
            assert t.left == full.left
        if y == 0:
            assert t.top == full.top
        right_n = [v for (xx, yy), v in tiles.items() if yy == y and xx > x]
        if right_n:
            assert min(right_n, key=lambda v: v.left).left == t.right
        else:
            assert t.right == full.right
        below = [v for (xx, yy), v in tiles.items() if xx == x and yy > y]
        if below:
            assert max(below, key=lambda v: v.top).top == t.bottom
        else:
            assert t.bottom == full.bottom
    # a point projects to the same pixel through the full frustum and through its tile
    rng = np.random.default_rng(w * 1000 + h)
    pts = np.c_[rng.uniform(-1, 1, (50, 2)), -rng.uniform(1.0, 4.0, 50)]
    full_px = _to_pixels(full.matrix(), pts, w, h)
    for (x, y), t in tiles.items():
        tw = round((t.right - t.left) / (full.right - full.left) * w)
        th = round((t.top - t.bottom) / (full.top - full.bottom) * h)
        tile_px = _to_pixels(t.matrix(), pts, tw, th) + [x, y]
        np.testing.assert_allclose(tile_px, full_px, rtol=0, atol=1e-6 * max(w, h))


def test_sub_frustum_rejects_outside_viewport():
    full = frame_frustum(Camera(), 100, 50, 1.0, 10.0)
    for vp in [(0, 0, 101, 50), (-1, 0, 10, 10), (0, 45, 10, 10), (0, 0, 0, 5)]:
        with pytest.raises(ValueError):
            sub_frustum(full, 100, 50, vp)


def test_frame_matrices_tile_shares_near_far_and_matches_sub_frustum():
    cam = Camera.orbit(30, 20, 3.0)
    sphere = ((0.0, 0.0, 0.0), 1.0)
    full = frame_matrices(cam, sphere, 160, 90)
    tile = frame_matrices(cam, sphere, 160, 90, viewport=(40, 10, 30, 50))
    assert (tile.near, tile.far) == (full.near, full.far)
    np.testing.assert_array_equal(tile.view, full.view)
    np.testing.assert_array_equal(
        tile.projection, sub_frustum(full.frustum, 160, 90, (40, 10, 30, 50)).matrix()
    )
    np.testing.assert_array_equal(tile.full_projection, full.projection)
    assert tile.size == (30, 50) and tile.full_size == (160, 90) and tile.viewport == (40, 10, 30, 50)


# --------------------------------------------------------------------------- stereo


def test_stereo_frusta_converge_at_focal_distance():
    cam = Camera.orbit(0, 0, 3.0)  # focal distance 3
    base = 0.1
    windows = {}
    for eye in ("left", "right", "mono"):
        view, shift = stereo_eye(cam, eye, base)
        assert shift == {"left": -0.05, "right": 0.05, "mono": 0.0}[eye]
        # the eye's view is the mono view translated along the camera's x axis
        np.testing.assert_allclose(view[:3, 3] - cam.view_matrix()[:3, 3], [-shift, 0, 0], atol=1e-12)
        f = frame_frustum(cam, 200, 100, 0.5, 10.0, eye=shift)
        scale = 3.0 / f.near  # the window on the focal plane, in mono-camera coordinates
        windows[eye] = (f.left * scale + shift, f.right * scale + shift, f.bottom * scale, f.top * scale)
        if eye != "mono":
            assert f.left != -f.right  # asymmetric (off-axis)
    np.testing.assert_allclose(windows["left"], windows["mono"], atol=1e-12)
    np.testing.assert_allclose(windows["right"], windows["mono"], atol=1e-12)
    with pytest.raises(ValueError):
        stereo_eye(cam, "center", base)


def test_stereo_left_right_disparity_sign():
    cam = Camera.orbit(0, 0, 3.0)
    sphere = ((0, 0, 0), 1.0)
    near_point = np.array([0.0, 0.0, 1.0, 1.0])  # in front of the focal plane: crossed disparity
    px = {}
    for eye in ("left", "right"):
        m = frame_matrices(cam, sphere, 200, 100, eye=eye, eye_base=0.1)
        c = m.projection @ m.view @ near_point
        px[eye] = c[0] / c[3]
    assert px["left"] > px["right"]


# --------------------------------------------------------------------------- near / far


@pytest.mark.parametrize("distance", [10.0, 3.0, 1.5, 0.5, 0.0])
def test_near_far_encloses_the_sphere(distance):
    view = Camera.orbit(15, 10, max(distance, 1e-3), target=(0.2, 0.1, 0.0)).view_matrix()
    center, radius = np.array([0.2, 0.1, 0.0]), 1.0
    near, far = fit_near_far(view, center, radius)
    assert 0 < near < far
    rng = np.random.default_rng(1)
    d = rng.normal(size=(2000, 3))
    pts = center + radius * d / np.linalg.norm(d, axis=1, keepdims=True)
    depth = -(pts @ view[:3, :3].T + view[:3, 3])[:, 2]
    assert depth.max() <= far
    in_front = depth[depth > 0]
    if distance > radius:
        assert depth.min() >= near
        assert near == pytest.approx(distance - radius, rel=0.01)  # tight, not a fixed 0.01
    else:
        assert near == pytest.approx(far * 1e-3)  # camera inside the sphere
        assert np.mean(in_front >= near) > 0.99


def test_near_far_sphere_behind_camera_and_ortho():
    view = Camera(position=(0, 0, -5), target=(0, 0, -10)).view_matrix()  # the origin is behind
    near, far = fit_near_far(view, (0, 0, 0), 1.0)
    assert 0 < near < far
    onear, ofar = fit_near_far(Camera(position=(0, 0, 0.5)).view_matrix(), (0, 0, 0), 1.0, orthographic=True)
    assert onear < 0 < ofar  # orthographic volumes may extend behind the camera


# --------------------------------------------------------------------------- camera paths


def _write(tmp_path, text):
    p = tmp_path / "path.txt"
    p.write_text(text)
    return p


def test_camera_path_parsing_and_interpolation(tmp_path):
    path = load_camera_path(
        _write(
            tmp_path,
            "10 20 30\n"
            "0  0 0 -3   0 0 0\n"
            "# a comment line\n"
            "10 1 0 -3   90 0 0\n"
            "10 1 2 -3   90 0 30  # trailing comment\n",
        )
    )
    assert path.model_rotation_deg == (10.0, 20.0, 30.0)
    np.testing.assert_array_equal(path.frames, [1, 11, 21])  # counts of 0 count as 1, like eqPly
    assert path.loop_frames == 20
    t, r = path.pose_at(0)
    np.testing.assert_allclose(t, [0, 0, -3])
    t, r = path.pose_at(5)
    np.testing.assert_allclose(t, [0.5, 0, -3])
    np.testing.assert_allclose(r, [0, 45, 0])  # file (rx, ry, rz) -> (-ry, rx, rz), as eqPly reads it
    t, r = path.pose_at(15)
    np.testing.assert_allclose(t, [1, 1, -3])
    np.testing.assert_allclose(r, [0, 90, 15])
    np.testing.assert_allclose(path.pose_at(20)[0], path.pose_at(0)[0])  # loops
    np.testing.assert_allclose(path.pose_at(27)[0], path.pose_at(7)[0])
    cam = path.camera_at(5)
    assert cam.model_rotation_deg == (10.0, 20.0, 30.0)
    np.testing.assert_allclose(cam.view_matrix(), path.view_at(5), atol=1e-12)


def test_camera_path_single_step_is_static(tmp_path):
    path = load_camera_path(_write(tmp_path, "0 0 0\n1 0 0 -2 0 0 0\n"))
    np.testing.assert_allclose(path.camera_at(0).view_matrix(), path.camera_at(99).view_matrix())
    np.testing.assert_allclose(path.camera_at(3).view_matrix() @ [0, 0, 0, 1], [0, 0, -2, 1], atol=1e-12)


@pytest.mark.parametrize(
    "text, line, fragment",
    [
        ("0 0 0\n1 0 0 -3 0 0 0\n1 0 x -3 0 0 0\n", 3, "not a number"),
        ("0 0 0\n1 0 0 -3 0 0 0\n1 0 0\n", 3, "incomplete step"),
        ("0 0 0\n-2 0 0 -3 0 0 0\n", 2, "non-negative integer"),
        ("0 0 0\n1.5 0 0 -3 0 0 0\n", 2, "non-negative integer"),
        ("0 0\n", 1, "pre-rotation"),
        ("0 0 0\n", 1, "no camera steps"),
        ("0 0 0\n1 0 0 nan 0 0 0\n", 2, "finite"),
    ],
)
def test_camera_path_errors_name_file_and_line(tmp_path, text, line, fragment):
    p = _write(tmp_path, text)
    with pytest.raises(CameraPathError) as info:
        load_camera_path(p)
    msg = str(info.value)
    assert msg.startswith(f"{p}:{line}:") and fragment in msg


def test_camera_path_missing_file(tmp_path):
    with pytest.raises(CameraPathError, match="cannot read"):
        load_camera_path(tmp_path / "nope.txt")


def test_spin_camera_orbits():
    a, b = spin_camera(0, 100), spin_camera(25, 100)
    assert np.linalg.norm(a.position) == pytest.approx(np.linalg.norm(b.position))
    assert np.dot(a.position, b.position) < np.dot(a.position, a.position)
    np.testing.assert_allclose(spin_camera(100, 100).position, a.position, atol=1e-12)


@pytest.mark.parametrize("aspect", [16 / 9, 1.0, 0.5])
def test_fit_distance_puts_the_bounding_sphere_on_the_narrower_side(aspect):
    from parrender.render.camera import fit_distance

    center, radius = (0.0, 0.0, 0.0), 1.3
    d = fit_distance((center, radius), aspect)
    half_y = math.radians(DEFAULT_FOV_Y_DEG) / 2
    half_x = math.atan(math.tan(half_y) * aspect)
    # the sphere's angular radius seen from d is exactly the narrower half field of view
    assert math.asin(radius / d) == pytest.approx(min(half_x, half_y), rel=1e-12)
    # an off-centre sphere is pushed back by its offset, never cut
    assert fit_distance(((0.0, 0.0, 0.01), radius), aspect) == pytest.approx(d + 0.01)


def test_binary_camera_path_is_an_error_naming_the_file(tmp_path):
    from parrender.render.camera import CameraPathError

    path = tmp_path / "path.bin"
    path.write_bytes(b"0 0 0\n\xff\xfe\x00binary")
    with pytest.raises(CameraPathError, match=r"path\.bin: not a text camera path \(byte 6 is not UTF-8\)"):
        load_camera_path(path)
