"""Speed-vs-accuracy render knobs: compact vertex formats and small-feature culling.

Error bounds are analytic (see ``parrender.render.quantize``); images are compared with the
float32 / no-culling reference. GL tests skip when no EGL context can be created.

PSNR thresholds: a unorm16 position moves by at most half a step of its leaf's box (about 1e-5
of the model here, a few thousandths of a pixel at these sizes), so only pixels whose coverage
sits on a silhouette or depth tie flip; each flip may cost up to 255 in a channel, so the image
PSNR is bounded by the number of flips, not their size. 40 dB (the usual "visually lossless"
level) allows 0.16 % of full-scale flips; llvmpipe measures 86-89 dB for these views (about 57 dB
at another size where one silhouette pixel flips). Normals change shading smoothly: oct8's
1-degree worst case moves a Phong highlight by a level or two (measured 60 dB), oct16 by at
most one level (measured: identical here): thresholds 45 and 60 dB.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools

import numpy as np
import pytest

from parrender import knobs
from parrender.config import ConfigError, parse_config
from parrender.mesh import synth
from parrender.mesh.kdtree import build_kdtree_from_mesh
from parrender.mesh.tree import BuildParams
from parrender.render import quantize as Q
from parrender.render.camera import Camera, frame_matrices
from parrender.render.culling import SmallFeatureTest, cull
from parrender.render.renderer import Renderer, RenderSettings

CAM = Camera.orbit(30, 20, 3.2)
SIZE = (128, 96)


@pytest.fixture(scope="module")
def knot():
    return build_kdtree_from_mesh(synth.torus_knot(20000, seed=0), BuildParams(max_leaf_triangles=400))


@pytest.fixture(scope="module")
def fine_blob():
    """512 leaves of <= 64 triangles: leaf spheres project to 1-17 pixels at these sizes."""
    return build_kdtree_from_mesh(synth.blob(20000, seed=1), BuildParams(max_leaf_triangles=64))


@pytest.fixture(scope="module")
def flat_tree():
    """A colored plane z = 0 scaled by 1000 and offset: every leaf box is flat in z."""
    mesh = synth.terrain(4000, seed=2)
    pos = mesh.positions.copy()
    pos[:, 2] = 0.0
    mesh = dataclasses.replace(mesh, positions=pos * 1000.0 + np.array([5e4, -3e3, 7.0]))
    return build_kdtree_from_mesh(mesh, BuildParams(max_leaf_triangles=300))


def _render(tree, cam=CAM, size=SIZE, settings=None, **kw):
    from parrender.render.single import render_frame

    return render_frame(tree, cam, size, settings or RenderSettings(), **kw)


def _psnr(a, b) -> float:
    mse = np.mean((a[..., :3].astype(np.float64) - b[..., :3].astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else float(10.0 * np.log10(255.0**2 / mse))


def _close(a, b, software, max_bad_sw=0.0005):
    """The golden-image rule: pixels off by more than 2 (8 on a GPU: fused multiply-adds) are rare."""
    diff = np.abs(a.astype(np.int16) - b.astype(np.int16)).max(axis=2)
    threshold, max_bad = (2, max_bad_sw) if software else (8, 0.01)
    return float(np.mean(diff > threshold)) <= max_bad


def _decoded_positions(tree):
    lo, step = Q.leaf_boxes(tree.positions, tree.leaf_vertex_start, tree.leaf_vertex_count)
    codes = Q.quantize_positions(tree.positions, tree.leaf_vertex_start, tree.leaf_vertex_count, lo, step)
    return codes, lo, step, Q.decode_positions(codes, lo, step, tree.leaf_vertex_count)


# --------------------------------------------------------------------------- settings


def test_settings_defaults_and_validation():
    s = RenderSettings()
    assert (s.position_format, s.normal_format, s.min_leaf_pixels) == ("float32", "float32", 0.0)
    assert RenderSettings(min_leaf_pixels=2).min_leaf_pixels == 2.0
    for bad in (
        {"position_format": "unorm8"},
        {"normal_format": "oct4"},
        {"min_leaf_pixels": -1.0},
        {"min_leaf_pixels": float("nan")},
        {"min_leaf_pixels": float("inf")},
        {"min_leaf_pixels": True},
        {"min_leaf_pixels": "2"},
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            RenderSettings(**bad)
    assert Q.POSITION_FORMATS is knobs.POSITION_FORMATS and Q.NORMAL_FORMATS is knobs.NORMAL_FORMATS


# --------------------------------------------------------------------------- positions (no GL)


def test_unorm16_positions_within_half_a_step(knot, flat_tree):
    for tree in (knot, flat_tree):
        codes, lo, step, drawn = _decoded_positions(tree)
        assert codes.dtype == np.uint16 and codes.shape == (tree.vertex_count, 4) and not codes[:, 3].any()
        vertex_leaf = np.repeat(np.arange(tree.leaf_count), tree.leaf_vertex_count)
        p = tree.positions.astype(np.float64)
        err = np.abs(drawn.astype(np.float64) - p)
        extent = np.zeros_like(lo, dtype=np.float64)
        for leaf in range(tree.leaf_count):  # reference box from the leaf's own vertices (test only)
            s, n = tree.leaf_vertex_start[leaf], tree.leaf_vertex_count[leaf]
            extent[leaf] = p[s : s + n].max(axis=0) - p[s : s + n].min(axis=0)
        # extent / 65535 / 2 per axis, plus the float32 decode's two roundings (half an ulp of
        # q * step and of the sum: at most one ulp of the largest magnitude in the box)
        largest = np.maximum(np.abs(lo.astype(np.float64)), np.abs(lo + extent)) + extent
        bound = (
            extent[vertex_leaf] / 65535 / 2 * (1 + 2**-22)
            + np.spacing(largest.astype(np.float32))[vertex_leaf]
        )
        assert np.all(err <= bound), f"worst {np.max(err / bound):.3f} of the bound"
        assert np.all(np.isfinite(drawn))
        assert np.max(err / (extent[vertex_leaf] / 131070 + 1e-30)) > 0.5  # the bound is nearly reached
    # the flat axis: step 0 and exact (no division by zero)
    _, lo, step, drawn = _decoded_positions(flat_tree)
    flat = np.ptp(flat_tree.positions[:, 2]) == 0.0
    assert flat and np.all(step[:, 2] == 0.0)
    np.testing.assert_array_equal(drawn[:, 2], flat_tree.positions[:, 2])


def test_max_position_error_in_model_units(knot, flat_tree):
    assert Q.max_position_error(knot, "float32") == 0.0 == Q.position_error_bound(knot, "float32")
    for tree in (knot, flat_tree):
        measured, bound = Q.max_position_error(tree, "unorm16"), Q.position_error_bound(tree, "unorm16")
        assert 0.0 < measured <= bound < 2 * measured
    # flat_tree is the same plane 1000x larger (and offset): the same normalized tree, so its
    # model-unit error is 1000x the unit plane's
    mesh = synth.terrain(4000, seed=2)
    pos = mesh.positions.copy()
    pos[:, 2] = 0.0
    unit = build_kdtree_from_mesh(
        dataclasses.replace(mesh, positions=pos), BuildParams(max_leaf_triangles=300)
    )
    ratio = Q.max_position_error(flat_tree, "unorm16") / Q.max_position_error(unit, "unorm16")
    assert ratio == pytest.approx(1000.0, rel=0.05)
    _, _, _, drawn = _decoded_positions(flat_tree)
    world_err = np.abs(
        flat_tree.normalization.to_world(drawn) - flat_tree.normalization.to_world(flat_tree.positions)
    )
    measured = Q.max_position_error(flat_tree, "unorm16")
    assert np.linalg.norm(world_err, axis=1).max() == pytest.approx(measured, rel=1e-6)
    with pytest.raises(ValueError, match="position_format"):
        Q.max_position_error(knot, "half")


# --------------------------------------------------------------------------- normals (no GL)


@pytest.mark.parametrize("fmt", ["oct16", "oct8"])
def test_octahedral_normals_within_the_angular_bound(knot, fmt):
    rng = np.random.default_rng(7)
    rand = rng.normal(size=(50000, 3))
    special = np.array(
        [
            [1, 0, 0],
            [-1, 0, 0],
            [0, 1, 0],
            [0, -1, 0],
            [0, 0, 1],
            [0, 0, -1],
            [1, 1, 1],
            [-1, -1, -1],
            [1, -1, -1e-9],
            [3e-20, 0, -1e-19],
        ],
        dtype=np.float64,
    )
    normals = np.concatenate([rand / np.linalg.norm(rand, axis=1)[:, None], special, knot.normals])
    codes = Q.encode_octahedral(normals, fmt)
    assert codes.dtype == Q.OCT_DTYPE[fmt] and codes.shape == (len(normals), 2)
    decoded = Q.decode_octahedral(codes, fmt)
    unit = normals / np.linalg.norm(normals, axis=1)[:, None]
    err = Q.angular_error(unit, decoded)
    bound = Q.octahedral_error_bound(fmt) + 1e-6  # + float32 decode rounding
    assert err.max() <= bound, f"{np.degrees(err.max()):.4f} deg > {np.degrees(bound):.4f} deg"
    assert err.max() > 0.3 * bound  # a real quantization, not a float path in disguise
    np.testing.assert_allclose(np.linalg.norm(decoded, axis=1), 1.0, atol=1e-6)
    # the poles and axes are exact
    np.testing.assert_array_equal(decoded[50000:50006], special[:6].astype(np.float32))


@pytest.mark.parametrize("fmt", ["oct16", "oct8"])
def test_zero_and_non_finite_normals_stay_zero(fmt):
    normals = np.array([[0, 0, 0], [np.nan, 1, 0], [np.inf, 0, 0], [0, 0, 1]], dtype=np.float32)
    codes = Q.encode_octahedral(normals, fmt)
    assert np.all(codes[:3] == Q.oct_zero_code(fmt)) and np.all(codes[3] > Q.oct_zero_code(fmt))
    decoded = Q.decode_octahedral(codes, fmt)
    assert np.all(np.isfinite(decoded))
    np.testing.assert_array_equal(decoded[:3], 0.0)
    np.testing.assert_array_equal(decoded[3], [0, 0, 1])


def test_vertex_bytes_halve_or_better():
    assert Q.vertex_bytes("float32", "float32") == 24
    assert Q.vertex_bytes("unorm16", "oct16") == 12
    assert Q.vertex_bytes("unorm16", "oct8") == 8
    assert Q.vertex_bytes("float32", "oct8") == 14 and Q.vertex_bytes("unorm16", "float32") == 20
    assert Q.vertex_bytes("unorm16", "oct8", has_colors=True) == 12
    assert Q.vertex_bytes("float32", "float32", with_normals=False) == 12


# --------------------------------------------------------------------------- rendering


def test_defaults_upload_the_float32_arrays_verbatim(ctx, knot):
    # full precision by default: the vertex buffer holds the tree's own bytes (the golden tests in
    # test_render.py check the pictures did not change)
    r = Renderer(ctx, knot, RenderSettings())
    data = r._vbo.read()
    n = knot.vertex_count
    assert data[: 12 * n] == knot.positions.tobytes() and data[12 * n : 24 * n] == knot.normals.tobytes()
    assert r._leaf_vbo is None and r.bytes_per_vertex == 24
    r.release()
    # and the compact record is exactly what quantize computes
    r = Renderer(ctx, knot, RenderSettings(position_format="unorm16", normal_format="oct8"))
    record = np.frombuffer(r._vbo.read(), dtype=np.uint16).reshape(n, 4)
    codes, lo, step, _ = _decoded_positions(knot)
    np.testing.assert_array_equal(record[:, :3], codes[:, :3])
    np.testing.assert_array_equal(record.view(np.int8)[:, 6:8], Q.encode_octahedral(knot.normals, "oct8"))
    np.testing.assert_array_equal(
        np.frombuffer(r._leaf_vbo.read(), np.float32).reshape(-1, 6), np.hstack([lo, step])
    )
    r.release()


@pytest.mark.parametrize("shading", ["phong", "flat"])
@pytest.mark.parametrize("draw_mode", ["indirect", "base_vertex"])
def test_unorm16_render_draws_the_numpy_decoded_positions(ctx, software, knot, shading, draw_mode):
    # the shader's decode equals quantize.decode_positions: a float32 tree holding the numpy-decoded
    # positions renders the same picture (bit-identical on llvmpipe, which does not fuse the
    # multiply-add; a GPU may round one ulp differently)
    _, _, _, drawn = _decoded_positions(knot)
    as_float = _render(dataclasses.replace(knot, positions=drawn), settings=RenderSettings(shading=shading))
    packed = _render(
        knot, settings=RenderSettings(shading=shading, position_format="unorm16", draw_mode=draw_mode)
    )
    assert _close(packed.color, as_float.color, software, max_bad_sw=0.0)
    assert np.abs(packed.depth - as_float.depth).max() < (1e-7 if software else 1e-5)


@pytest.mark.parametrize("fmt", ["oct16", "oct8"])
def test_octahedral_render_draws_the_numpy_decoded_normals(ctx, software, knot, fmt):
    decoded = Q.decode_octahedral(Q.encode_octahedral(knot.normals, fmt), fmt)
    as_float = _render(dataclasses.replace(knot, normals=decoded))
    packed = _render(knot, settings=RenderSettings(normal_format=fmt))
    assert _close(packed.color, as_float.color, software)
    np.testing.assert_array_equal(packed.depth, as_float.depth)  # normals never move geometry


@pytest.mark.parametrize("fmt", ["float32", "oct16", "oct8"])
def test_zero_normals_render_like_float32_zero_normals(ctx, software, knot, fmt):
    normals = knot.normals.copy()
    normals[::7] = 0.0  # many vertices with zero normals (isolated degenerate geometry)
    zeroed = dataclasses.replace(knot, normals=normals)
    ref = _render(zeroed)
    got = _render(zeroed, settings=RenderSettings(normal_format=fmt, position_format="unorm16"))
    assert np.all(got.color[..., 3] == 255)  # no NaN turned into garbage
    assert _psnr(got.color, ref.color) > 40.0


KNOB_PSNR = [
    (RenderSettings(position_format="unorm16"), 40.0),
    (RenderSettings(normal_format="oct16"), 60.0),
    (RenderSettings(normal_format="oct8"), 45.0),
    (RenderSettings(position_format="unorm16", normal_format="oct16"), 40.0),
    (RenderSettings(position_format="unorm16", normal_format="oct8"), 40.0),
    (RenderSettings(shading="gouraud", position_format="unorm16", normal_format="oct8"), 40.0),
]


@pytest.mark.parametrize(
    "settings,min_psnr",
    KNOB_PSNR,
    ids=[f"{s.shading}-{s.position_format}-{s.normal_format}" for s, _ in KNOB_PSNR],
)
def test_knob_images_stay_close_to_full_precision(ctx, knot, settings, min_psnr):
    ref = _render(knot, settings=RenderSettings(shading=settings.shading))
    got = _render(knot, settings=settings)
    assert _psnr(got.color, ref.color) > min_psnr
    off = np.abs(got.color.astype(int) - ref.color.astype(int)).max(axis=2) > 4
    assert off.mean() < 0.002  # only silhouette flips go beyond a few levels
    assert got.result.triangle_count == ref.result.triangle_count


def test_flat_leaf_boxes_render(ctx, software, flat_tree):
    cam = Camera.orbit(20, 50, 3.0, model_rotation_deg=(-90, 0, 0))
    ref = _render(flat_tree, cam, settings=RenderSettings(shading="flat"))
    got = _render(
        flat_tree,
        cam,
        settings=RenderSettings(shading="flat", position_format="unorm16", normal_format="oct8"),
    )
    assert (ref.depth < 1).mean() > 0.2
    assert _psnr(got.color, ref.color) > 40.0 and np.all(np.isfinite(got.depth))


@pytest.mark.parametrize("cuts", [(0.5,), (0.13, 0.4, 0.77)])
def test_db_workers_upload_compact_slices_that_composite_exactly(ctx, fine_blob, cuts):
    # each DB worker quantizes its own slice; the boxes depend only on the leaf, so the parts
    # composite to the single-context frame with the same formats, bit for bit
    tree = fine_blob
    settings = RenderSettings(position_format="unorm16", normal_format="oct8")
    cam = Camera.orbit(75, 25, 2.4)
    m = frame_matrices(cam, tree, *SIZE)
    full = _render(tree, cam, settings=settings)
    starts = tree.node_range[tree.leaf_node, 0]
    bounds = np.r_[0.0, cuts, 1.0]
    color, depth = None, None
    for a, b in itertools.pairwise(bounds):
        first, end = int(np.searchsorted(starts, a)), int(np.searchsorted(starts, b))
        r = Renderer(ctx, tree, settings, leaf_range=(first, end))
        r.render(m, db_range=(a, b))
        c, d = r.read()
        r.release()
        if color is None:
            color, depth = c.copy(), d.copy()
        else:
            closer = d < depth
            color[closer], depth[closer] = c[closer], d[closer]
    np.testing.assert_array_equal(depth, full.depth)
    np.testing.assert_array_equal(color, full.color)


def test_gpu_bytes_shrink_as_the_formats_say(ctx, knot):
    terrain = build_kdtree_from_mesh(synth.terrain(3000, seed=1), BuildParams(max_leaf_triangles=400))
    assert terrain.has_colors
    for tree in (knot, terrain):
        index_bytes = max(2 * 3 * tree.triangle_count, 4)
        sizes = {}
        for shading in ("phong", "flat"):
            for pf in Q.POSITION_FORMATS:
                for nf in Q.NORMAL_FORMATS:
                    r = Renderer(
                        ctx, tree, RenderSettings(shading=shading, position_format=pf, normal_format=nf)
                    )
                    per_vertex = Q.vertex_bytes(pf, nf, tree.has_colors, with_normals=shading != "flat")
                    boxes = 24 * tree.leaf_count if pf == "unorm16" else 0
                    assert r.bytes_per_vertex == per_vertex
                    assert r.vertex_buffer_bytes == tree.vertex_count * per_vertex + boxes
                    assert r.gpu_bytes == r.vertex_buffer_bytes + index_bytes
                    sizes[shading, pf, nf] = r.gpu_bytes - index_bytes
                    r.release()
        full = sizes["phong", "float32", "float32"]
        colors = 4 * tree.vertex_count if tree.has_colors else 0
        assert sizes["phong", "unorm16", "oct16"] - colors <= (full - colors) / 2 + 24 * tree.leaf_count
        assert sizes["phong", "unorm16", "oct8"] - colors <= (full - colors) / 3 + 24 * tree.leaf_count
        assert (
            sizes["flat", "float32", "oct8"] == sizes["flat", "float32", "float32"]
        )  # flat uploads no normals


# --------------------------------------------------------------------------- small-feature culling


def _small_test(tree, cam, k, size=SIZE):
    m = frame_matrices(cam, tree, *size)
    return m, SmallFeatureTest.for_frame(k, m.view, m.full_projection, m.full_size)


def test_min_leaf_pixels_zero_draws_what_frustum_culling_draws(ctx, fine_blob):
    tree = fine_blob
    cam = Camera.orbit(60, 10, 1.1, target=(0.3, 0, 0))
    m, test = _small_test(tree, cam, 0.0)
    plain = cull(tree, m.view_proj)
    with_zero = cull(tree, m.view_proj, small=test)
    np.testing.assert_array_equal(with_zero.leaf_ids, plain.leaf_ids)
    assert with_zero.small_count == 0 and (with_zero.visited, with_zero.culled) == (
        plain.visited,
        plain.culled,
    )
    res = _render(tree, cam, settings=RenderSettings(min_leaf_pixels=0.0)).result
    np.testing.assert_array_equal(res.cull.leaf_ids, plain.leaf_ids)
    assert res.small_leaves_dropped == 0 == res.small_triangles_dropped


@pytest.mark.parametrize("distance", [2.4, 8.0])
def test_min_leaf_pixels_drops_exactly_the_small_visible_leaves(ctx, fine_blob, distance):
    tree = fine_blob
    cam = Camera.orbit(75, 25, distance)
    visible = cull(tree, frame_matrices(cam, tree, *SIZE).view_proj).leaf_ids
    previous = -1
    for k in (1.0, 2.0, 4.0, 8.0):
        _m, test = _small_test(tree, cam, k)
        diameters = test.projected_diameters(
            tree.node_center[tree.leaf_node], tree.node_radius[tree.leaf_node]
        )
        expected_small = visible[diameters[visible] < k]
        res = _render(tree, cam, settings=RenderSettings(min_leaf_pixels=k)).result
        np.testing.assert_array_equal(res.cull.small_leaf_ids, expected_small)
        np.testing.assert_array_equal(res.cull.leaf_ids, np.setdiff1d(visible, expected_small))
        assert res.small_leaves_dropped == len(expected_small) >= previous
        assert res.small_triangles_dropped == tree.leaf_index_count[expected_small].sum() // 3
        assert res.triangle_count + res.small_triangles_dropped == tree.leaf_index_count[visible].sum() // 3
        previous = res.small_leaves_dropped
    assert previous > 0  # the camera distances were chosen so that k = 8 drops something


def test_huge_min_leaf_pixels_draws_nothing(ctx, fine_blob):
    tree = fine_blob
    res = _render(tree, settings=RenderSettings(min_leaf_pixels=knobs.MAX_MIN_LEAF_PIXELS))
    assert res.result.leaf_count == 0 and res.result.triangle_count == 0
    assert res.result.small_leaves_dropped == tree.leaf_count
    assert res.result.small_triangles_dropped == tree.triangle_count
    assert np.all(res.depth == 1.0) and np.all(res.color == np.array([0, 0, 0, 255], np.uint8))


def test_a_sphere_reaching_the_eye_is_never_dropped(fine_blob):
    tree = fine_blob
    leaf = 200
    eye = tree.node_center[tree.leaf_node[leaf]].astype(np.float64)
    inside = Camera(position=tuple(eye), target=tuple(eye * 0.5), up=(0, 1, 0))  # from inside a leaf's sphere
    m, test = _small_test(tree, inside, 1e6)
    kept = cull(tree, m.view_proj, small=test)
    diameters = test.projected_diameters(tree.node_center[tree.leaf_node], tree.node_radius[tree.leaf_node])
    assert leaf in kept.leaf_ids and np.all(np.isinf(diameters[kept.leaf_ids]))
    assert kept.small_count > 0  # everything farther away went


@pytest.mark.parametrize("cuts", [(0.5,), (0.2, 0.45, 0.8)])
def test_db_split_with_min_leaf_pixels_composites_to_the_single_frame(ctx, fine_blob, cuts):
    tree = fine_blob
    cam = Camera.orbit(75, 25, 2.4)
    settings = RenderSettings(min_leaf_pixels=4.0)
    full = _render(tree, cam, settings=settings)
    assert 0 < full.result.small_leaves_dropped < tree.leaf_count
    bounds = np.r_[0.0, cuts, 1.0]
    parts = [_render(tree, cam, settings=settings, db_range=(a, b)) for a, b in itertools.pairwise(bounds)]
    assert sum(p.result.small_leaves_dropped for p in parts) == full.result.small_leaves_dropped
    assert sum(p.result.leaf_count for p in parts) == full.result.leaf_count
    color, depth = parts[0].color.copy(), parts[0].depth.copy()
    for p in parts[1:]:
        closer = p.depth < depth
        color[closer], depth[closer] = p.color[closer], p.depth[closer]
    np.testing.assert_array_equal(depth, full.depth)
    np.testing.assert_array_equal(color, full.color)


def test_tiles_with_min_leaf_pixels_assemble_to_the_full_frame(ctx, fine_blob):
    # the decision uses the full frame's matrices: a tile's own projection and size give the same
    # pixel scale only up to rounding, and a leaf on the threshold could then differ between tiles
    tree = fine_blob
    cam = Camera.orbit(75, 25, 2.4)
    settings = RenderSettings(min_leaf_pixels=4.0)
    w, h = SIZE
    full = _render(tree, cam, settings=settings)
    color = np.zeros_like(full.color)
    dropped = set()
    for x, tw in ((0, 50), (50, w - 50)):
        for y, th in ((0, 37), (37, h - 37)):
            tile = _render(tree, cam, settings=settings, viewport=(x, y, tw, th))
            color[y : y + th, x : x + tw] = tile.color
            dropped.update(tile.result.cull.small_leaf_ids.tolist())
    np.testing.assert_array_equal(color, full.color)
    # tiles drop every leaf the frame drops (tile culling may also see leaves the frame culls)
    assert dropped >= set(full.result.cull.small_leaf_ids.tolist())
    assert not dropped & set(full.result.cull.leaf_ids.tolist())  # and none that the frame draws


# --------------------------------------------------------------------------- config and command line


def test_config_render_knobs(tmp_path):
    from parrender.config import load_config

    config = parse_config(
        {
            "render": {"position_format": "unorm16", "normal_format": "oct8", "min_leaf_pixels": 2},
            "compound": {"mode": "db", "workers": 2},
        },
        "k.toml",
    )
    assert (config.render.position_format, config.render.normal_format, config.render.min_leaf_pixels) == (
        "unorm16",
        "oct8",
        2.0,
    )
    settings = config.render.apply(RenderSettings())
    assert (settings.position_format, settings.normal_format, settings.min_leaf_pixels) == (
        "unorm16",
        "oct8",
        2.0,
    )
    plain = parse_config({"compound": {"mode": "db", "workers": 2}})
    assert plain.render.apply(RenderSettings()) == RenderSettings()
    for key, value in (
        ("position_format", "float16"),
        ("normal_format", "oct12"),
        ("normal_format", 8),
        ("min_leaf_pixels", -1),
        ("min_leaf_pixels", "4"),
        ("min_leaf_pixels", True),
        ("min_leaf_pixels", 1e9),
    ):
        path = tmp_path / "bad.toml"
        text = f'{key} = "{value}"' if isinstance(value, str) else f"{key} = {str(value).lower()}"
        path.write_text(f"[render]\n{text}\n[compound]\nmode = 'db'\nworkers = 2\n")
        with pytest.raises(ConfigError) as err:
            load_config(path)
        assert str(path) in str(err.value) and f"render.{key}" in str(err.value)


def test_command_line_knobs():
    from parrender.commands.args import add_render_arguments, render_settings_from_args

    parser = argparse.ArgumentParser()
    add_render_arguments(parser)
    args = parser.parse_args(
        ["--position-format", "unorm16", "--normal-format", "oct16", "--min-leaf-pixels", "1.5"]
    )
    s = render_settings_from_args(args)
    assert (s.position_format, s.normal_format, s.min_leaf_pixels) == ("unorm16", "oct16", 1.5)
    assert render_settings_from_args(parser.parse_args([])) == RenderSettings()
    for bad in (
        ["--min-leaf-pixels", "-1"],
        ["--min-leaf-pixels", "inf"],
        ["--min-leaf-pixels", "x"],
        ["--normal-format", "oct4"],
    ):
        with pytest.raises(SystemExit):
            parser.parse_args(bad)


# --------------------------------------------------------------------------- the registry


def test_registry_defaults_are_the_settings_defaults():
    from parrender.config import EngineSettings, RenderOverrides

    render, engine = RenderSettings(), EngineSettings()
    for knob in knobs.KNOBS:
        owner = render if knob.section == knobs.RENDER else engine
        assert getattr(owner, knob.name) == knob.default, knob.name
        assert knob.check(knob.default) == knob.default
    assert [f.name for f in dataclasses.fields(RenderOverrides)] == [k.name for k in knobs.RENDER_KNOBS]
    assert RenderOverrides() == RenderOverrides(**{k.name: None for k in knobs.RENDER_KNOBS})


def _bad_value(knob):
    if isinstance(knob, knobs.Choice):
        return "no-such-choice"
    if isinstance(knob, knobs.Switch):
        return 1
    return knob.hi * 2 + 1


@pytest.mark.parametrize("knob", knobs.KNOBS, ids=lambda k: k.name)
def test_every_knob_is_a_flag_and_a_checked_config_key(knob, tmp_path):
    from parrender.commands.args import add_run_arguments
    from parrender.config import load_config

    parser = argparse.ArgumentParser()
    add_run_arguments(parser)
    assert parser.parse_args([]).__dict__[knob.name] is None  # not given: the config's or the default
    value = knob.trade[0][1] if knob.trade else knob.default
    if isinstance(knob, knobs.Switch):
        argv = [knob.flag if value else "--no-" + knob.flag[2:]]
    else:
        argv = [knob.flag, str(value)]
    assert getattr(parser.parse_args(argv), knob.name) == value
    if not isinstance(knob, knobs.Switch):
        with pytest.raises(SystemExit):
            parser.parse_args([knob.flag, str(_bad_value(knob))])
    path = tmp_path / "k.toml"
    bad = _bad_value(knob)
    path.write_text(
        f"[{knob.section}]\n{knob.name} = {bad!r}\n[compound]\nmode = 'db'\nworkers = 2\n".replace("'", '"')
    )
    with pytest.raises(ConfigError, match=rf"k\.toml: {knob.section}\.{knob.name}: "):
        load_config(path)
    good = parse_config({knob.section: {knob.name: value}, "compound": {"mode": "db", "workers": 2}})
    assert getattr(getattr(good, knob.section), knob.name) == value
    if knob.section == knobs.RENDER:
        with pytest.raises(ValueError, match=knob.name):
            RenderSettings(**{knob.name: bad})
