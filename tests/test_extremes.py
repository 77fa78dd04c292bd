"""Numerical extremes: far-off, tiny and huge models, degenerate geometry, extreme cameras and
outputs, extreme decompositions and depth ties.

Every render goes through ``checked_matrices`` first: whatever the case, ``frame_matrices`` must
give finite matrices with ``near < far`` (and ``near > 0`` for perspective). Every frame is checked
for NaN depth. Where a reference exists the image is compared with the IceT rule (at most 0.1 % of
the pixels off by 5 or more) or exactly when rasterization is bit-identical by construction (tiles
of one frame, culling on/off, DB parts of one frame).

Engine tests are few and small (2-4 workers, tiny outputs): they exist where the case is about the
decomposition itself. Tests that need EGL skip when no context can be created.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from parrender.mesh import synth
from parrender.mesh.kdtree import build_kdtree_from_mesh
from parrender.mesh.mesh import Mesh
from parrender.mesh.tree import BuildParams
from parrender.render.camera import MAX_GL_COORDINATE, Camera, fit_near_far, frame_matrices, look_at
from parrender.render.renderer import RenderSettings

PARAMS = BuildParams(max_leaf_triangles=128)
CAM = Camera.orbit(30, 20, 3.2)
SIZE = (64, 48)


# --------------------------------------------------------------------------- helpers


def checked_matrices(cam, tree, width, height, viewport=None):
    """``frame_matrices`` plus the invariants every case must keep."""
    m = frame_matrices(cam, tree, width, height, viewport=viewport)
    for name in ("view", "projection", "full_projection"):
        value = getattr(m, name)
        assert np.all(np.isfinite(value)), f"{name} is not finite"
        assert np.all(np.isfinite(value.astype(np.float32))), f"{name} overflows float32"
    assert math.isfinite(m.near) and math.isfinite(m.far) and m.near < m.far, (m.near, m.far)
    if not cam.orthographic:
        assert m.near > 0.0, m.near
    return m


def render(tree, cam, size=SIZE, settings=None, viewport=None, **kw):
    """A single-context frame, with the matrix invariants checked and no NaN depth."""
    from parrender.render.single import render_frame

    checked_matrices(cam, tree, size[0], size[1], viewport)
    frame = render_frame(tree, cam, size, settings or RenderSettings(), viewport=viewport, **kw)
    assert not np.isnan(frame.depth).any()
    assert frame.depth.min() >= 0.0 and frame.depth.max() <= 1.0
    return frame


def assert_icet(image, reference, max_bad=0.001):
    from parrender.measure.quality import image_error

    diff = image_error(image, reference)
    assert diff.off_fraction <= max_bad, diff


def split(n: int, k: int) -> list[tuple[int, int]]:
    edges = np.linspace(0, n, k + 1).round().astype(int)
    return [(int(a), int(b - a)) for a, b in itertools.pairwise(edges) if b > a]


def assert_tiles_match(tree, cam, size, xs, ys, settings=None):
    """Render the frame whole and as the given tiles: the assembly must equal it bit for bit."""
    settings = settings or RenderSettings()
    full = render(tree, cam, size, settings)
    color = np.zeros_like(full.color)
    depth = np.full_like(full.depth, -1.0)
    for x, tw in xs:
        for y, th in ys:
            tile = render(tree, cam, size, settings, viewport=(x, y, tw, th))
            color[y : y + th, x : x + tw] = tile.color
            depth[y : y + th, x : x + tw] = tile.depth
    np.testing.assert_array_equal(color, full.color)
    np.testing.assert_array_equal(depth, full.depth)
    return full


def assert_culling_conservative(tree, cam, size=SIZE, settings=None):
    settings = settings or RenderSettings()
    on = render(tree, cam, size, settings)
    off = render(tree, cam, size, dataclasses.replace(settings, frustum_cull=False))
    np.testing.assert_array_equal(on.color, off.color)
    np.testing.assert_array_equal(on.depth, off.depth)
    return on


def covered(frame) -> float:
    return float((frame.depth < 1.0).mean())


def quad_grid(x0, y0, x1, y1, z, cells, rgb=None):
    """A flat quad facing +z made of ``cells x cells`` squares (two triangles each)."""
    xs, ys = np.meshgrid(np.linspace(x0, x1, cells + 1), np.linspace(y0, y1, cells + 1), indexing="ij")
    pos = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, float(z))])
    ids = np.arange((cells + 1) ** 2).reshape(cells + 1, cells + 1)
    a, b, c, d = ids[:-1, :-1].ravel(), ids[1:, :-1].ravel(), ids[1:, 1:].ravel(), ids[:-1, 1:].ravel()
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int32)
    colors = None if rgb is None else np.tile(np.array([*rgb, 255], np.uint8), (len(pos), 1))
    return pos, tris, colors


def join(*parts):
    """Concatenate (positions, triangles, colors) parts into one Mesh."""
    pos, tris, cols, base = [], [], [], 0
    for p, t, c in parts:
        pos.append(p)
        tris.append(t + base)
        cols.append(c)
        base += len(p)
    colors = None if any(c is None for c in cols) else np.concatenate(cols)
    return Mesh(np.concatenate(pos).astype(np.float64), np.concatenate(tris).astype(np.int32), colors=colors)


# --------------------------------------------------------------------------- far offsets and scales


def _shrunk(mesh: Mesh) -> Mesh:
    return dataclasses.replace(mesh, positions=mesh.positions * 5e-4)


SMALL = {
    # size 1e-3: detail float32 could not hold next to a large offset, float64 can
    "sphere": lambda: _shrunk(synth.sphere(2000)),
    "terrain": lambda: _shrunk(synth.terrain(2000)),
}
TERRAIN_CAM = Camera.orbit(30, 40, 3.0, model_rotation_deg=(-90, 0, 0))


@pytest.fixture(scope="module")
def small_references(ctx):
    out = {}
    for name, make in SMALL.items():
        tree = build_kdtree_from_mesh(make(), PARAMS)
        cam = TERRAIN_CAM if name == "terrain" else CAM
        out[name] = render(tree, cam)
    return out


@pytest.mark.parametrize("offset", [1e3, 1e6, 1e7, 1e9])
@pytest.mark.parametrize("name", sorted(SMALL))
def test_far_offset_small_model_renders_like_at_the_origin(ctx, small_references, name, offset):
    mesh = SMALL[name]()
    shift = np.array([offset, -0.7 * offset, 0.3 * offset])
    far = dataclasses.replace(mesh, positions=mesh.positions + shift)
    tree = build_kdtree_from_mesh(far, PARAMS)
    box_centre = (mesh.positions.min(axis=0) + mesh.positions.max(axis=0)) / 2
    np.testing.assert_allclose(tree.normalization.center, shift + box_centre, rtol=1e-12)
    # float64 normalization: the normalized model is the origin one up to the input's own rounding
    # (at 1e9 float64 holds 1e-3 detail to 1.2e-7, a 1e-4 wobble of the vertices)
    lo, hi = tree.node_lo[0].astype(np.float64), tree.node_hi[0].astype(np.float64)
    assert np.abs(hi - lo).max() == pytest.approx(2.0, abs=1e-6)
    cam = TERRAIN_CAM if name == "terrain" else CAM
    frame = render(tree, cam)
    ref = small_references[name]
    assert covered(ref) > 0.1
    assert_icet(frame.color, ref.color)
    both = (frame.depth < 1) & (ref.depth < 1)
    assert np.mean((frame.depth < 1) != (ref.depth < 1)) <= 0.001
    # the depth moves with the input's rounding: the box (and the fitted near/far) shift by it
    input_precision = np.finfo(np.float64).eps * offset / 1e-3
    assert np.median(np.abs(frame.depth - ref.depth)[both]) < 1e-5 + 2 * input_precision


def test_far_offset_ply_through_the_loader(ctx, tmp_path, small_references):
    from parrender.mesh.model import load_model
    from parrender.mesh.ply import write_ply

    mesh = SMALL["sphere"]()
    shift = np.array([1e9, 2e9, -3e9])
    path = tmp_path / "far.ply"
    write_ply(path, dataclasses.replace(mesh, positions=mesh.positions + shift), position_type="float64")
    model = load_model(path, PARAMS, cache_dir=tmp_path)
    assert model.cache_path is not None
    np.testing.assert_allclose(model.tree.normalization.center, shift, rtol=1e-12)
    assert_icet(render(model.tree, CAM).color, small_references["sphere"].color)
    again = load_model(path, PARAMS, cache_dir=tmp_path)  # the cache keeps the float64 normalization
    assert again.cache_hit and again.tree.normalization == model.tree.normalization


@pytest.mark.parametrize("scale", [1e-8, 1e-4, 1e4, 1e8])
def test_scaled_model_renders_the_same(ctx, scale):
    mesh = synth.torus_knot(3000)
    ref_tree = build_kdtree_from_mesh(mesh, PARAMS)
    tree = build_kdtree_from_mesh(dataclasses.replace(mesh, positions=mesh.positions * scale), PARAMS)
    assert tree.normalization.scale == pytest.approx(ref_tree.normalization.scale / scale, rel=1e-12)
    assert np.abs(tree.positions - ref_tree.positions).max() <= 1e-6
    ref, frame = render(ref_tree, CAM), render(tree, CAM)
    assert covered(ref) > 0.1
    assert_icet(frame.color, ref.color)
    assert np.abs(frame.depth - ref.depth).max() < 1e-5


# --------------------------------------------------------------------------- tiny and degenerate models


def test_one_triangle_model(ctx):
    mesh = Mesh(
        np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [-1.0, 1.0, 0.0]]), np.array([[0, 1, 2]], np.int32)
    )
    tree = build_kdtree_from_mesh(mesh)  # default params: min_depth 3 never splits a single triangle
    assert (tree.node_count, tree.leaf_count, tree.triangle_count) == (1, 1, 1)
    np.testing.assert_allclose(tree.normals, [[0, 0, 1]] * 3, atol=1e-7)
    # orthographic, straight on, the [-1, 1] square filling the 64x64 frame: the triangle is the
    # lower-left half; pixels whose centre lies on the diagonal are the rasterizer's tie rule
    cam = Camera(position=(0, 0, 3), target=(0, 0, 0), projection="orthographic", ortho_height=2.0)
    frame = assert_culling_conservative(tree, cam, (64, 64))
    ys, xs = np.mgrid[0:64, 0:64]
    inside, diagonal = xs < ys, xs == ys
    np.testing.assert_array_equal((frame.depth < 1)[~diagonal], inside[~diagonal])
    assert frame.result.leaf_count == 1 and frame.result.triangle_count == 1
    assert_tiles_match(tree, cam, (64, 64), split(64, 5), split(64, 3))


DEGENERATE = {
    # every triangle has zero area
    "collinear": lambda: Mesh(
        np.column_stack([np.linspace(-1, 1, 30), np.linspace(0, 2, 30), np.zeros(30)]),
        np.arange(30, dtype=np.int32).reshape(10, 3),
    ),
    "repeated-vertex": lambda: Mesh(
        np.array([[0.0, 0, 0], [1, 2, 3], [-1, 0.5, 2]]),
        np.array([[0, 0, 1], [1, 1, 1], [2, 0, 2], [1, 2, 1]], np.int32),
    ),
    "one-point": lambda: Mesh(np.full((4, 3), 1e9), np.array([[0, 1, 2], [1, 2, 3], [3, 3, 3]], np.int32)),
}


@pytest.mark.parametrize("name", sorted(DEGENERATE))
def test_all_degenerate_model_loads_and_renders_an_empty_frame(ctx, tmp_path, name):
    from parrender.mesh.model import load_model
    from parrender.mesh.ply import write_ply

    path = tmp_path / f"{name}.ply"
    write_ply(path, DEGENERATE[name](), position_type="float64")
    for params in (BuildParams(), BuildParams(max_leaf_triangles=1, min_depth=0)):
        tree = load_model(path, params, cache_dir=tmp_path).tree
        assert np.all(np.isfinite(tree.normals))
        np.testing.assert_allclose(np.linalg.norm(tree.normals, axis=1), 1.0, atol=1e-6)
        assert np.all(np.isfinite(tree.node_radius)) and np.all(np.isfinite(tree.node_lo))
        settings = RenderSettings(background=(0.1, 0.2, 0.3, 1.0))
        for cam in (CAM, Camera.orbit(100, -60, 0.5), Camera(position=(0, 0, 0.01), target=(0, 0, 0))):
            for shading in ("phong", "flat"):
                frame = render(tree, cam, (32, 24), dataclasses.replace(settings, shading=shading))
                # GL rasterizes no zero-area triangle: the background everywhere
                assert covered(frame) <= 0.001
                bg = np.array([26, 51, 76, 255], np.uint8)
                assert np.mean(np.any(frame.color != bg, axis=2)) <= 0.001


def test_duplicate_vertices(ctx):
    mesh = synth.sphere(2000, seed=2)
    welded = build_kdtree_from_mesh(mesh, PARAMS)
    # every triangle with vertices of its own (an unwelded "triangle soup"), and unused duplicates
    soup_positions = np.concatenate([mesh.positions[mesh.triangles.ravel()], mesh.positions[::3]])
    soup = Mesh(soup_positions, np.arange(3 * mesh.triangle_count, dtype=np.int32).reshape(-1, 3))
    unwelded = build_kdtree_from_mesh(soup, PARAMS)
    assert unwelded.triangle_count == welded.triangle_count
    assert np.all(np.isfinite(unwelded.normals))
    np.testing.assert_allclose(np.linalg.norm(unwelded.normals, axis=1), 1.0, atol=1e-6)
    # flat shading does not see vertex normals: the same triangles give the same pixels (both
    # two-sided: only the welded sphere is a closed surface whose back faces could be skipped)
    assert welded.closed_surface == 1 and unwelded.closed_surface == 0
    flat = RenderSettings(shading="flat", cull_closed=False)
    a, b = render(welded, CAM, settings=flat), render(unwelded, CAM, settings=flat)
    np.testing.assert_array_equal(a.color, b.color)
    np.testing.assert_array_equal(a.depth, b.depth)
    # unused copies of existing vertices change nothing at all, vertex normals included
    extra = Mesh(np.concatenate([mesh.positions, mesh.positions[::2]]), mesh.triangles)
    c, d = render(welded, CAM), render(build_kdtree_from_mesh(extra, PARAMS), CAM)
    np.testing.assert_array_equal(c.color, d.color)


def _needles(count: int, length: float, aspect: float, seed: int = 0):
    """``count`` triangles ``length`` long and ``length / aspect`` wide in the z = 0 plane, random
    directions, centred in [-0.5, 0.5]^2, counter-clockwise seen from +z."""
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0, np.pi, count)
    d = np.column_stack([np.cos(angle), np.sin(angle), np.zeros(count)]) * length
    n = np.column_stack([-np.sin(angle), np.cos(angle), np.zeros(count)]) * (length / aspect)
    c = np.column_stack([rng.uniform(-0.5, 0.5, (count, 2)) * 0.5, np.zeros(count)])
    pos = np.stack([c - d / 2, c + d / 2, c + n], axis=1).reshape(-1, 3)
    return pos, np.arange(3 * count, dtype=np.int32).reshape(-1, 3), None


def test_needle_triangles(ctx):
    needles = _needles(300, 0.9, 1e6)
    tree = build_kdtree_from_mesh(join(needles), BuildParams(max_leaf_triangles=16))
    assert np.all(np.isfinite(tree.normals))
    np.testing.assert_allclose(np.abs(tree.normals[:, 2]), 1.0, atol=1e-6)  # the plane's normal, either side
    # every needle vertex inside its leaf's box: the build's bounds survive aspect 1e6
    leaf_of_vertex = np.repeat(np.arange(tree.leaf_count), tree.leaf_vertex_count)
    node = tree.leaf_node[leaf_of_vertex]
    assert np.all(tree.positions >= tree.node_lo[node]) and np.all(tree.positions <= tree.node_hi[node])
    assert_culling_conservative(tree, CAM)
    # lying inside a square of the same plane and colour, the needles change (almost) nothing
    square = quad_grid(-1, -1, 1, 1, 0.0, 1)
    plain = build_kdtree_from_mesh(join(square), BuildParams(max_leaf_triangles=16))
    with_needles = build_kdtree_from_mesh(join(square, needles), BuildParams(max_leaf_triangles=16))
    cam = Camera.orbit(20, 35, 3.0)
    a, b = render(plain, cam), render(with_needles, cam)
    assert covered(a) > 0.2
    assert_icet(b.color, a.color)
    np.testing.assert_array_equal(a.depth < 1, b.depth < 1)
    assert np.abs(a.depth - b.depth).max() < 1e-6


# --------------------------------------------------------------------------- cameras


@pytest.fixture(scope="module")
def knot():
    return build_kdtree_from_mesh(synth.torus_knot(4000), PARAMS)


@pytest.fixture(scope="module")
def sphere_tree():
    return build_kdtree_from_mesh(synth.sphere(2000), PARAMS)


@pytest.mark.parametrize("distance", [0.5, 1e-3, 1e-9])
def test_camera_inside_a_closed_model(ctx, sphere_tree, distance):
    cam = Camera.orbit(40, 25, distance)
    frame = assert_culling_conservative(sphere_tree, cam)
    assert covered(frame) == 1.0  # the inside of a closed sphere everywhere
    assert frame.result.roi == (0, 0) + SIZE
    assert_tiles_match(sphere_tree, cam, SIZE, split(SIZE[0], 3), split(SIZE[1], 2))


def test_camera_inside_the_bounding_sphere_outside_the_model(ctx, knot):
    centre = tuple(float(v) for v in knot.node_center[0])
    for cam in (Camera(position=centre, target=(1.0, 0.2, 0.1)), Camera.orbit(200, -30, 0.4)):
        m = checked_matrices(cam, knot, *SIZE)
        assert m.near == pytest.approx(m.far * 1e-3)
        frame = assert_culling_conservative(knot, cam)
        assert covered(frame) > 0.05
        assert_tiles_match(knot, cam, SIZE, split(SIZE[0], 4), split(SIZE[1], 3))


@pytest.mark.parametrize("distance", [1e3, 1e6, 1e12, 1e17, 1e20])
def test_very_far_camera_renders_a_dot(ctx, knot, distance):
    cam = Camera.orbit(30, 20, distance)
    m = checked_matrices(cam, knot, *SIZE)
    assert m.near < distance < m.far
    frame = render(knot, cam)
    assert (frame.depth < 1).sum() <= 2  # under a pixel
    x, y, w, h = frame.result.roi
    assert w <= 5 and h <= 5 and abs(x + w / 2 - SIZE[0] / 2) <= 3 and abs(y + h / 2 - SIZE[1] / 2) <= 3


def test_near_far_stay_ordered_however_far():
    for distance in [1e15, 1e16, 1e17, 1e19, 1e22]:
        for radius in (1.0, 1e-12, 0.0):
            near, far = fit_near_far(look_at((0, 0, distance), (0, 0, 0), (0, 1, 0)), (0, 0, 0), radius)
            assert 0.0 < near < distance < far and math.isfinite(far)


def test_camera_too_far_for_float32_is_a_clear_error(knot):
    for cam in (Camera.orbit(30, 20, 1e26), Camera.orbit(30, 20, 1e300)):
        with pytest.raises(ValueError, match="overflow GL's float32"):
            frame_matrices(cam, knot, *SIZE)
    assert MAX_GL_COORDINATE < float(np.finfo(np.float32).max)


def test_camera_a_hair_from_its_target():
    view = look_at((1e-300, 0, 0), (0, 0, 0), (0, 1, 0))
    assert np.all(np.isfinite(view))
    np.testing.assert_allclose(view[:3, :3] @ view[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.all(np.isfinite(look_at((0, 0, 3), (0, 0, 0), (0, 1e-300, 0))))


@pytest.mark.parametrize(
    "cam",
    [Camera(position=(0, 0, 3), target=(0, 0, 6)), Camera(position=(1.5, 0.2, 0.1), target=(5, 0.3, 0.2))],
    ids=["behind", "edge-looking-out"],
)
def test_looking_away_draws_nothing(ctx, knot, cam):
    settings = RenderSettings(background=(0.2, 0.4, 0.6, 1.0))
    frame = render(knot, cam, settings=settings)
    assert frame.result.leaf_count == 0 and frame.result.triangle_count == 0
    assert frame.result.roi == (0, 0, 0, 0)
    assert np.all(frame.depth == 1.0)
    assert np.all(frame.color == np.array([51, 102, 153, 255], np.uint8))


@pytest.mark.parametrize(
    "narrow_fov, wide_fov, factor, distance, narrow_size",
    [
        (1.0, 2 * math.degrees(math.atan(10 * math.tan(math.radians(0.5)))), 10, 137.5, (64, 48)),
        (2 * math.degrees(math.atan(math.tan(math.radians(85.0)) / 8)), 170.0, 8, 1.0, (32, 24)),
    ],
    ids=["1deg", "170deg"],
)
def test_extreme_fov_matches_the_centre_crop_of_a_wider_view(
    ctx, knot, narrow_fov, wide_fov, factor, distance, narrow_size
):
    # The centre (w, h) crop of a k*w x k*h frame whose tan(fov/2) is k times larger sees exactly
    # the narrow frame's window: the same rays, up to rounding of the window edges.
    w, h = narrow_size
    narrow_cam = Camera.orbit(30, 20, distance, fov_y_deg=narrow_fov)
    wide_cam = dataclasses.replace(narrow_cam, fov_y_deg=wide_fov)
    narrow = assert_culling_conservative(knot, narrow_cam, narrow_size)
    wide = render(knot, wide_cam, (factor * w, factor * h))
    x0, y0 = (factor - 1) * w // 2, (factor - 1) * h // 2
    crop = wide.color[y0 : y0 + h, x0 : x0 + w]
    assert covered(narrow) > 0.1
    assert_icet(narrow.color, crop, max_bad=0.005)  # 0.5 %: a few edge pixels of a small frame
    assert_tiles_match(knot, narrow_cam, narrow_size, split(w, 3), split(h, 2))
    assert_tiles_match(knot, wide_cam, (3 * w, 3 * h), split(3 * w, 4), split(3 * h, 3))


@pytest.mark.parametrize("fov", [0.01, 0.001])
@pytest.mark.parametrize("shading", ["phong", "gouraud", "flat"])
def test_telephoto_approaches_orthographic(ctx, knot, shading, fov):
    # at 0.01 degrees from 1.4e4 units the perspective is orthographic to within 1e-4; at 0.001
    # degrees (1.4e5 units) flat shading once lost its face normals to the view's translation
    settings = RenderSettings(shading=shading)
    tele = Camera.orbit(30, 20, 1.2 / math.tan(math.radians(fov / 2)), fov_y_deg=fov)
    ortho = Camera.orbit(30, 20, 3.0, projection="orthographic", ortho_height=2.4)
    a = assert_culling_conservative(knot, tele, settings=settings)
    b = render(knot, ortho, settings=settings)
    assert covered(a) > 0.1
    assert_icet(a.color, b.color)


def test_wide_aspect_4096x1(ctx, knot):
    # one row: the vertical field of view is tiny, so that horizontally it is 60 degrees
    fov_y = 2 * math.degrees(math.atan(math.tan(math.radians(30)) / 4096))
    cam = Camera.orbit(30, 20, 3.2, fov_y_deg=fov_y)
    full = assert_tiles_match(knot, cam, (4096, 1), [(x, 1) for x in range(4096)], [(0, 1)])
    assert 0.1 < covered(full) < 0.9
    # the same rays are the middle row of a 4096x3 frame with three times the vertical extent
    fov_y3 = 2 * math.degrees(math.atan(3 * math.tan(math.radians(fov_y / 2))))
    three = render(knot, dataclasses.replace(cam, fov_y_deg=fov_y3), (4096, 3))
    assert_icet(full.color, three.color[1:2])


def test_tall_aspect_1x4096(ctx, knot):
    cam = Camera.orbit(30, 20, 3.2)
    full = assert_tiles_match(knot, cam, (1, 4096), [(0, 1)], split(4096, 97))  # uneven row tiles
    assert 0.05 < covered(full) < 0.95
    # the same rays are the middle column of a 3x4096 frame (same vertical field of view)
    three = render(knot, cam, (3, 4096))
    assert_icet(full.color, three.color[:, 1:2])
    # and 1-row tiles over the part where the model's silhouette is
    ys = np.flatnonzero(full.depth[:, 0] < 1)
    lo = max(int(ys.min()) - 2, 1)
    hi = lo + 40
    assert_tiles_match(
        knot, cam, (1, 4096), [(0, 1)], [(0, lo)] + [(y, 1) for y in range(lo, hi)] + [(hi, 4096 - hi)]
    )


def test_one_pixel_output(ctx, sphere_tree):
    cam = Camera.orbit(30, 20, 3.2)
    one = render(sphere_tree, cam, (1, 1))
    assert one.result.roi == (0, 0, 1, 1) and covered(one) == 1.0
    # the one pixel samples the central ray: the centre pixel of any odd square frame
    centre = render(sphere_tree, cam, (33, 33))
    assert np.abs(one.color[0, 0].astype(int) - centre.color[16, 16].astype(int)).max() <= 2
    assert one.depth[0, 0] == pytest.approx(centre.depth[16, 16], abs=1e-6)
    assert_tiles_match(sphere_tree, cam, (1, 1), [(0, 1)], [(0, 1)])
    away = render(sphere_tree, Camera(position=(0, 0, 3), target=(0, 0, 5)), (1, 1))
    assert away.result.roi == (0, 0, 0, 0) and covered(away) == 0.0


# --------------------------------------------------------------------------- plan-level splits (no GL)


def _tree_with_leaves(n_leaves: int):
    mesh = synth.sphere(2000)
    return build_kdtree_from_mesh(
        mesh, BuildParams(max_leaf_triangles=math.ceil(mesh.triangle_count / n_leaves), min_depth=0)
    )


def _leaf_owners(plan, tree):
    from parrender.parallel.worker import leaf_share

    owners = np.zeros(tree.leaf_count, dtype=int)
    for task in plan.tasks:
        first, end = leaf_share(tree, task.share.db_range)
        owners[first:end] += 1
    return owners


@pytest.mark.parametrize("gap", [5e-13, -5e-13, 0.0])
def test_near_contiguous_db_ranges_still_draw_every_leaf_once(gap):
    from parrender.config import parse_config
    from parrender.decomp.compound import compile_plan

    tree = _tree_with_leaves(4)
    cut = float(tree.node_range[tree.leaf_node[2], 0])  # a leaf starts exactly here
    # the config check accepts ranges that gap or overlap by up to 1e-12, children in any order
    config = parse_config(
        {"compound": {"mode": "db", "children": [{"range": [cut + gap, 1.0]}, {"range": [0.0, cut]}]}}
    )
    plan = compile_plan(config, (8, 8))
    assert plan.tasks[0].share.db_range[0] == plan.tasks[1].share.db_range[1]
    np.testing.assert_array_equal(_leaf_owners(plan, tree), 1)


@pytest.mark.parametrize("nudge", [4e-10, -4e-10])
def test_near_contiguous_viewports_neither_gap_nor_overlap(nudge):
    from parrender.config import parse_config
    from parrender.decomp.compound import compile_plan

    x = 0.25 + nudge
    config = parse_config(
        {
            "compound": {
                "mode": "2d",
                "children": [{"viewport": [0.0, 0.0, 0.25, 1.0]}, {"viewport": [x, 0.0, 1.0 - x, 1.0]}],
            }
        }
    )
    for width in (2, 4, 6, 1000):
        plan = compile_plan(config, (width, 3))
        a, b = plan.tasks[0].share.viewport, plan.tasks[1].share.viewport
        assert a[0] == 0 and a[0] + a[2] == b[0] and b[0] + b[2] == width
        assert not any(t.needs_depth for t in plan.tasks)  # pure 2D: no pixel shared


def test_tiny_db_ranges_and_more_workers_than_leaves_plan():
    from parrender.config import parse_config
    from parrender.decomp.compound import compile_plan

    tree = _tree_with_leaves(2)
    assert tree.leaf_count == 2
    edges = [0.0, 1e-9, 0.5, 0.5 + 1e-9, 1.0 - 1e-9, 1.0]
    config = parse_config(
        {"compound": {"mode": "db", "children": [{"range": [a, b]} for a, b in itertools.pairwise(edges)]}}
    )
    plan = compile_plan(config, (8, 8))
    assert [t.share.db_range for t in plan.tasks] == list(itertools.pairwise(edges))
    np.testing.assert_array_equal(_leaf_owners(plan, tree), 1)


# --------------------------------------------------------------------------- engine: extreme splits


def _write_config(tmp_path, name: str, text: str):
    from parrender.config import load_config

    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return load_config(path)


@pytest.fixture(scope="module")
def two_leaf_model(tmp_path_factory):
    from parrender.mesh.model import load_model
    from parrender.mesh.ply import write_ply

    folder = tmp_path_factory.mktemp("two-leaves")
    mesh = synth.torus_knot(2000)
    assert mesh.triangle_count % 2 == 0  # so that the second leaf starts at exactly 0.5
    write_ply(folder / "knot.ply", mesh)
    model = load_model(
        folder / "knot.ply",
        BuildParams(max_leaf_triangles=mesh.triangle_count // 2, min_depth=0),
        cache_dir=folder,
    )
    np.testing.assert_array_equal(model.tree.node_range[model.tree.leaf_node, 0], [0.0, 0.5])
    return model


def test_engine_tiny_db_ranges_more_workers_than_leaves_and_looking_away(ctx, tmp_path, two_leaf_model):
    from parrender.parallel.engine import Engine, render_reference

    # 3 workers, 2 leaves (starting at 0 and 0.5), the first range 1e-9 wide: worker 1 owns no leaf
    config = _write_config(
        tmp_path,
        "tiny-ranges",
        """
name = "tiny-ranges"
[engine]
compositing = "serial"
[compound]
mode = "db"
children = [{ range = [0.0, 1e-9] }, { range = [1e-9, 0.5] }, { range = [0.5, 1.0] }]
""",
    )
    model, tree = two_leaf_model, two_leaf_model.tree
    # workers upload only their ranges' leaves (the default uploads the whole tree)
    settings = RenderSettings(background=(0.2, 0.4, 0.6, 1.0), leaf_upload="range")
    away = Camera(position=(0, 0, 3), target=(0, 0, 6))
    with Engine(config, model, size=SIZE, settings=settings) as engine:
        image = engine.render(CAM)
        busy = [dataclasses.asdict(w) for w in engine.last_timings.workers]
        empty = engine.render(away)
        idle = [dataclasses.asdict(w) for w in engine.last_timings.workers]
        info = engine.worker_info
        plan, used = engine.plan, engine.settings
    uploaded = [i["uploaded_triangles"] for i in info]
    assert uploaded[1] == 0 and uploaded[0] + uploaded[2] == tree.triangle_count
    for w in (1,):  # nothing to draw: nothing uploaded, drawn or read back
        assert info[w]["gpu_bytes"] < 256
        assert busy[w]["triangles"] == 0 and busy[w]["roi_pixels"] == 0 and busy[w]["leaves"] == 0
    reference = render_reference(plan, tree, CAM, used)
    assert_icet(image, reference)
    assert (image[..., :3] != [51, 102, 153]).any(axis=2).mean() > 0.1
    # looking away: every worker draws nothing, the output is the background everywhere
    assert all(w["roi_pixels"] == 0 and w["triangles"] == 0 for w in idle)
    assert np.all(empty == np.array([51, 102, 153, 255], np.uint8))


def test_engine_one_pixel_wide_and_empty_tiles(ctx, tmp_path, two_leaf_model):
    from parrender.parallel.engine import Engine, render_reference

    # a 2x3 output cut into 3 columns: widths 1, 0, 1 (the middle tile has no pixels at all)
    config = _write_config(
        tmp_path,
        "pixel-tiles",
        """
name = "pixel-tiles"
[compound]
mode = "2d"
workers = 3
grid = [3, 1]
""",
    )
    cam = Camera.orbit(30, 20, 1.5)
    with Engine(config, two_leaf_model, size=(2, 3)) as engine:
        widths = [t.share.viewport[2] for t in engine.plan.tasks]
        image = engine.render(cam)
        plan, used = engine.plan, engine.settings
    assert widths == [1, 0, 1]
    reference = render_reference(plan, two_leaf_model.tree, cam, used)
    np.testing.assert_array_equal(image, reference)  # 2D tiles are exact
    assert image[..., :3].max() > 0


# --------------------------------------------------------------------------- engine: depth ties

RED, GREEN = (230, 40, 30), (30, 200, 60)


@pytest.fixture(scope="module")
def coplanar_model(tmp_path_factory):
    """Two overlapping quads in the plane z = 0, red on the left and green on the right.

    Two triangles each, one triangle per leaf: the kd-tree's x split puts the red quad's two
    leaves in [0, 0.5) and the green quad's in [0.5, 1), so a DB split at 0.5 gives each quad to
    another worker, and where they overlap the depths tie.
    """
    from parrender.mesh.model import load_model
    from parrender.mesh.ply import write_ply

    folder = tmp_path_factory.mktemp("coplanar")
    mesh = join(quad_grid(-1.0, -0.6, 0.3, 0.6, 0.0, 1, RED), quad_grid(-0.3, -0.6, 1.0, 0.6, 0.0, 1, GREEN))
    write_ply(folder / "coplanar.ply", mesh)
    model = load_model(
        folder / "coplanar.ply", BuildParams(max_leaf_triangles=1, min_depth=0), cache_dir=folder
    )
    tree = model.tree
    leaf_of_triangle = np.repeat(np.arange(tree.leaf_count), tree.leaf_index_count // 3)
    source = tree.triangle_ids
    starts = tree.node_range[tree.leaf_node, 0]
    assert tree.leaf_count == 4
    assert np.all(starts[leaf_of_triangle[source < 2]] < 0.5) and np.all(
        starts[leaf_of_triangle[source >= 2]] >= 0.5
    )
    return model


FRONT = Camera(position=(0, 0, 3), target=(0, 0, 0))  # straight on: constant depth, exact ties
OBLIQUE = Camera.orbit(25, 30, 3.0)  # coplanar but sloped: near-ties decided by rounding


def _overlap_mask(tree, cam, size):
    # pixel centres whose ray meets z = 0 inside both quads (|x| < 0.3 - margin, |y| < 0.6 - margin)
    m = frame_matrices(cam, tree, *size)
    inv = np.linalg.inv(m.full_projection @ m.view)
    ys, xs = np.mgrid[0 : size[1], 0 : size[0]] + 0.5
    ndc = np.stack([2 * xs / size[0] - 1, 1 - 2 * ys / size[1]], axis=-1)

    def unproject(z):
        p = np.concatenate([ndc, np.full(ndc.shape[:2] + (1,), z), np.ones(ndc.shape[:2] + (1,))], -1) @ inv.T
        return p[..., :3] / p[..., 3:]

    a, b = unproject(-1.0), unproject(1.0)
    t = a[..., 2] / (a[..., 2] - b[..., 2])
    hit = a + t[..., None] * (b - a)
    world = tree.normalization.to_world(hit)
    return (np.abs(world[..., 0]) < 0.27) & (np.abs(world[..., 1]) < 0.57)


def _dominant(pixels):
    return np.argmax(pixels[..., :3].astype(int), axis=-1)  # 0 red, 1 green


def test_coplanar_ties_across_db_workers_are_deterministic(ctx, tmp_path, coplanar_model):
    from parrender.config import resolve_config
    from parrender.parallel.engine import Engine, render_reference
    from parrender.render.single import render_frame

    tree, size = coplanar_model.tree, SIZE
    overlap = _overlap_mask(tree, FRONT, size)
    assert overlap.mean() > 0.05
    # a true tie: the two halves' depths are bit-identical over the overlap
    left = render_frame(tree, FRONT, size, RenderSettings(), db_range=(0.0, 0.5))
    right = render_frame(tree, FRONT, size, RenderSettings(), db_range=(0.5, 1.0))
    np.testing.assert_array_equal(left.depth[overlap], right.depth[overlap])
    assert np.all(left.depth[overlap] < 1.0)

    reversed_ranges = _write_config(
        tmp_path,
        "db-2-reversed",
        """
name = "db-2-reversed"
[compound]
mode = "db"
children = [{ range = [0.5, 1.0] }, { range = [0.0, 0.5] }]
""",
    )
    tree_order = RenderSettings(draw_order="tree")
    for config, winner, settings in (
        (resolve_config("db-2"), 0, tree_order),
        (reversed_ranges, 1, tree_order),
        (resolve_config("db-2"), 0, RenderSettings()),
    ):
        images = {}
        with Engine(config, coplanar_model, size=size, settings=settings) as engine:
            for cam in (FRONT, OBLIQUE, FRONT, OBLIQUE, FRONT):
                images.setdefault(id(cam), []).append(engine.render(cam))
            plan, used = engine.plan, engine.settings
        for frames in images.values():  # the same frame every time
            for frame in frames[1:]:
                np.testing.assert_array_equal(frame, frames[0])
        front = images[id(FRONT)][0]
        # the earlier worker wins a tie: worker 0 holds red under db-2, green when reversed
        assert np.all(_dominant(front[overlap]) == winner), np.unique(
            _dominant(front[overlap]), return_counts=True
        )
        if winner == 0 and settings.draw_order == "tree":
            # db-2's worker order is the kd-tree order, which the single context also draws in
            # under draw_order 'tree' (front to back, one context keeps whichever leaf is nearer)
            for cam in (FRONT, OBLIQUE):
                np.testing.assert_array_equal(images[id(cam)][0], render_reference(plan, tree, cam, used))
