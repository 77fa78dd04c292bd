"""Rendering through EGL: golden images, tile and DB equivalence, culling, orientation, readback.

Every test that needs GL skips (with the reason) when no EGL context can be created.

Golden images (tests/golden/*.png) were made by Mesa llvmpipe; regenerate them with
``python scripts/update_golden.py``. Tolerance: on a software rasterizer at most 0.1 % of the
pixels may differ by more than 2 in any channel. llvmpipe itself is deterministic (run to run the
images are bit-identical), but another Mesa/LLVM version or a CPU with another SIMD width may round
lighting differently (1-2 levels) and flip the coverage of a few edge pixels. On a hardware GPU the
rule is relaxed to 1 % of pixels differing by more than 8 (different rasterizer precision).
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from parrender.mesh import synth
from parrender.mesh.kdtree import build_kdtree_from_mesh
from parrender.mesh.mesh import Mesh
from parrender.mesh.tree import BuildParams
from parrender.render.camera import Camera, frame_matrices
from parrender.render.context import ContextError, context_info, create_context
from parrender.render.renderer import Renderer, RenderSettings

GOLDEN_DIR = Path(__file__).parent / "golden"
UPDATE_GOLDEN = os.environ.get("PARRENDER_UPDATE_GOLDEN") == "1"
PARAMS = BuildParams(max_leaf_triangles=400)


def _tree(name, triangles, seed=0):
    return build_kdtree_from_mesh(getattr(synth, name)(triangles, seed=seed), PARAMS)


@pytest.fixture(scope="module")
def trees():
    return {
        "sphere": _tree("sphere", 8000),
        "torus_knot": _tree("torus_knot", 20000),
        "terrain": _tree("terrain", 8000),
        "blob": _tree("blob", 20000, seed=1),
    }


def _render(tree, cam, size, settings=None, **kw):
    from parrender.render.single import render_frame

    return render_frame(tree, cam, size, settings or RenderSettings(), **kw)


def _split(n, k):
    edges = np.linspace(0, n, k + 1).round().astype(int)
    return [(int(a), int(b - a)) for a, b in itertools.pairwise(edges) if b > a]


TERRAIN_CAM = Camera.orbit(30, 40, 3.0, model_rotation_deg=(-90, 0, 0))  # terrain faces +z: make it face up
CAM = Camera.orbit(30, 20, 3.2)

# --------------------------------------------------------------------------- golden images

GOLDEN = {
    "sphere_phong": ("sphere", CAM, (96, 64), RenderSettings(shading="phong")),
    "torus_knot_gouraud": ("torus_knot", CAM, (128, 96), RenderSettings(shading="gouraud")),
    "terrain_flat_colors": (
        "terrain",
        TERRAIN_CAM,
        (128, 96),
        RenderSettings(shading="flat", color_mode="model"),
    ),
}


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_golden(ctx, golden_tolerance, trees, name):
    from PIL import Image

    from parrender.render.single import write_png

    model, cam, size, settings = GOLDEN[name]
    color = _render(trees[model], cam, size, settings).color
    path = GOLDEN_DIR / f"{name}.png"
    if UPDATE_GOLDEN:
        GOLDEN_DIR.mkdir(exist_ok=True)
        write_png(path, color)
        return
    if not path.exists():
        pytest.fail(f"{path} missing: run scripts/update_golden.py")
    expected = np.asarray(Image.open(path).convert("RGBA"))
    assert expected.shape == color.shape
    diff = np.abs(expected.astype(np.int16) - color.astype(np.int16)).max(axis=2)
    threshold, max_bad = golden_tolerance
    bad = float(np.mean(diff > threshold))
    assert bad <= max_bad, (
        f"{name}: {bad:.3%} of pixels differ by more than {threshold} (max diff {diff.max()})"
    )
    assert (color[..., :3].max(axis=2) > 0).mean() > 0.1  # something was drawn


# --------------------------------------------------------------------------- tiles


@pytest.mark.parametrize("shading", ["phong", "gouraud", "flat"])
@pytest.mark.parametrize("tiling", [(2, 2), (3, 1), (7, 5), (96, 1)], ids=["2x2", "3x1", "7x5", "1px-wide"])
def test_tiles_assemble_to_the_full_frame_exactly(ctx, trees, shading, tiling):
    # Exact: a tile is drawn with the full frame's projection and viewport into a full-size
    # framebuffer, scissored (see Renderer._draw_setup), so rasterization is bit-identical.
    w, h = 96, 64
    settings = RenderSettings(shading=shading)
    tree = trees["torus_knot"] if shading != "flat" else trees["terrain"]
    cam = CAM if shading != "flat" else TERRAIN_CAM
    full = _render(tree, cam, (w, h), settings)
    color = np.zeros_like(full.color)
    depth = np.full_like(full.depth, -1.0)
    for x, tw in _split(w, tiling[0]):
        for y, th in _split(h, tiling[1]):
            tile = _render(tree, cam, (w, h), settings, viewport=(x, y, tw, th))
            assert tile.color.shape == (th, tw, 4)
            color[y : y + th, x : x + tw] = tile.color
            depth[y : y + th, x : x + tw] = tile.depth
    np.testing.assert_array_equal(color, full.color)
    np.testing.assert_array_equal(depth, full.depth)


def test_tile_with_tile_sized_framebuffer_fallback_is_close(ctx, trees):
    # Beyond the driver's size limits the renderer falls back to the tile's own projection; that
    # re-rounds vertices, so only nearly-equal is promised there.
    tree, w, h = trees["torus_knot"], 96, 64
    full = _render(tree, CAM, (w, h))
    r = Renderer(ctx, tree, RenderSettings())
    r._limits = (1, 1)  # force the fallback
    x, y, tw, th = 30, 10, 40, 37
    r.render(frame_matrices(CAM, tree, w, h, viewport=(x, y, tw, th)))
    color, depth = r.read()
    diff = np.abs(color.astype(int) - full.color[y : y + th, x : x + tw]).max(axis=2)
    assert np.mean(diff > 2) < 0.01
    assert np.abs(depth - full.depth[y : y + th, x : x + tw])[diff <= 2].max() < 1e-4
    r.release()


# --------------------------------------------------------------------------- culling and DB ranges


@pytest.mark.parametrize(
    "cam",
    [CAM, Camera.orbit(60, 10, 1.1, target=(0.3, 0, 0)), Camera.orbit(200, -30, 0.4)],
    ids=["whole", "close", "inside"],
)
def test_culling_is_conservative(ctx, trees, cam):
    tree = trees["blob"]
    on = _render(tree, cam, (96, 64))
    off = _render(tree, cam, (96, 64), RenderSettings(frustum_cull=False))
    np.testing.assert_array_equal(on.color, off.color)
    np.testing.assert_array_equal(on.depth, off.depth)
    assert on.result.leaf_count <= off.result.leaf_count == tree.leaf_count


def test_zooming_in_culls_leaves(ctx, trees):
    tree = trees["blob"]
    far = _render(tree, Camera.orbit(30, 10, 4.0), (64, 64)).result
    near = _render(tree, Camera.orbit(30, 10, 0.9, target=(0.4, 0, 0)), (64, 64)).result
    assert near.leaf_count < far.leaf_count and near.triangle_count < far.triangle_count
    assert near.cull.culled > far.cull.culled


def _zcomposite(frames):
    color, depth = frames[0].color.copy(), frames[0].depth.copy()
    for f in frames[1:]:
        closer = f.depth < depth
        color[closer] = f.color[closer]
        depth[closer] = f.depth[closer]
    return color, depth


@pytest.mark.parametrize("cuts", [(0.5,), (0.13,), (0.3, 0.31, 0.77), (0.1, 0.2, 0.4, 0.6, 0.8, 0.9)])
def test_db_ranges_composite_to_the_full_frame(ctx, trees, cuts):
    tree = trees["blob"]
    cam = Camera.orbit(75, 25, 2.4)
    full = _render(tree, cam, (96, 64))
    bounds = np.r_[0.0, cuts, 1.0]
    parts = [_render(tree, cam, (96, 64), db_range=(a, b)) for a, b in itertools.pairwise(bounds)]
    assert sum(p.result.leaf_count for p in parts) == full.result.leaf_count
    color, depth = _zcomposite(parts)
    np.testing.assert_array_equal(depth, full.depth)
    np.testing.assert_array_equal(color, full.color)


def test_db_worker_uploads_and_touches_only_its_leaves(ctx, trees):
    tree = trees["blob"]
    cam = Camera.orbit(75, 25, 2.4)
    starts = tree.node_range[tree.leaf_node, 0]
    a, b = 0.25, 0.6
    first, end = int(np.searchsorted(starts, a)), int(np.searchsorted(starts, b))
    # poison every other leaf's geometry: a renderer that read it would draw garbage
    v0 = int(tree.leaf_vertex_start[first])
    v1 = int(tree.leaf_vertex_start[end - 1] + tree.leaf_vertex_count[end - 1])
    i0 = int(tree.leaf_index_start[first])
    i1 = int(tree.leaf_index_start[end - 1] + tree.leaf_index_count[end - 1])
    pos, nrm, idx = tree.positions.copy(), tree.normals.copy(), tree.indices.copy()
    for arr in (pos, nrm):
        arr[:v0], arr[v1:] = np.nan, np.nan
    idx[:i0], idx[i1:] = 65535, 65535
    poisoned = dataclasses.replace(tree, positions=pos, normals=nrm, indices=idx)
    r = Renderer(ctx, poisoned, RenderSettings(), leaf_range=(first, end))
    assert r.uploaded_triangles == int(tree.leaf_index_count[first:end].sum()) // 3 < tree.triangle_count
    assert r.uploaded_vertices == v1 - v0
    assert r.gpu_bytes >= r.uploaded_vertices * 24 + r.uploaded_triangles * 6
    m = frame_matrices(cam, tree, 96, 64)
    expected = _render(tree, cam, (96, 64), db_range=(a, b))
    # even when asked for the whole range it draws only its leaves
    res = r.render(m, db_range=(0.0, 1.0))
    color, depth = r.read()
    assert res.leaf_count == expected.result.leaf_count
    np.testing.assert_array_equal(color, expected.color)
    np.testing.assert_array_equal(depth, expected.depth)
    r.release()


# --------------------------------------------------------------------------- precision


def test_far_offset_model_renders_the_same(ctx):
    mesh = synth.blob(20000, seed=3)
    far = dataclasses.replace(mesh, positions=mesh.positions + np.array([1e7, -2e7, 5e6]))
    a = build_kdtree_from_mesh(mesh, PARAMS)
    b = build_kdtree_from_mesh(far, PARAMS)
    fa, fb = _render(a, CAM, (128, 96)), _render(b, CAM, (128, 96))
    diff = np.abs(fa.color.astype(int) - fb.color.astype(int)).max(axis=2)
    # float64 normalization leaves at most 1-ulp float32 differences in a few vertices
    assert np.mean(diff > 1) <= 0.001, f"max diff {diff.max()}"
    assert np.abs(fa.depth - fb.depth).max() < 1e-5


# --------------------------------------------------------------------------- orientation and readback


@pytest.fixture(scope="module")
def marker_tree():
    """A blue square with a red bar at the top and a green bar on the right (all facing +z)."""

    def quad(x0, y0, x1, y1, z, rgb):
        p = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], dtype=np.float64)
        c = np.tile(np.array([*rgb, 255], dtype=np.uint8), (4, 1))
        return p, np.array([[0, 1, 2], [0, 2, 3]]), c

    parts = [
        quad(-1, -1, 1, 1, 0.0, (0, 0, 255)),
        quad(-0.9, 0.6, 0.9, 0.9, 0.05, (255, 0, 0)),
        quad(0.6, -0.3, 0.9, 0.3, 0.05, (0, 255, 0)),
    ]
    pos = np.concatenate([p for p, _, _ in parts])
    tris = np.concatenate([t + 4 * i for i, (_, t, _) in enumerate(parts)]).astype(np.int32)
    cols = np.concatenate([c for _, _, c in parts])
    mesh = Mesh(pos, tris, colors=cols, name="markers")
    return build_kdtree_from_mesh(mesh, BuildParams(max_leaf_triangles=1, min_depth=0))


def _dominant(pixels):
    return int(np.argmax(pixels[..., :3].reshape(-1, 3).astype(int).sum(axis=0)))


@pytest.mark.parametrize("shading", ["phong", "flat"])
def test_readback_is_top_down_and_not_mirrored(ctx, marker_tree, shading):
    cam = Camera(position=(0, 0, 3.0), target=(0, 0, 0), up=(0, 1, 0))
    f = _render(marker_tree, cam, (80, 60), RenderSettings(shading=shading))
    c = f.color
    # 45 deg at distance 3: the model plane spans +-1.243 vertically, rows = (1 - y / 1.243) * 30
    assert _dominant(c[10:14, 20:60]) == 0  # red at the top of the image
    assert _dominant(c[27:33, 56:61]) == 1  # green on the right
    assert _dominant(c[45:50, 15:22]) == 2  # blue bottom left
    assert _dominant(c[27:33, 19:24]) == 2  # and nothing green on the left
    assert _dominant(c[46:50, 20:60]) == 2  # nor red at the bottom


def test_read_into_roi_and_foreign_buffers(ctx, trees):
    tree = trees["blob"]
    r = Renderer(ctx, tree, RenderSettings())
    res = r.render(frame_matrices(CAM, tree, 96, 64))
    color, depth = r.read()
    x, y, w, h = res.roi
    assert 0 < w * h < 96 * 64
    covered = depth < 1.0
    ys, xs = np.nonzero(covered)
    assert xs.min() >= x and xs.max() < x + w and ys.min() >= y and ys.max() < y + h  # ROI is conservative
    assert depth[~covered].min() == 1.0 and 0.0 <= depth.min() < 1.0
    cbuf = bytearray(w * h * 4)
    dbuf = np.zeros(w * h + 5, dtype=np.float32)  # bigger than needed is fine
    r.read_into(memoryview(cbuf), dbuf, roi=res.roi)
    np.testing.assert_array_equal(np.frombuffer(cbuf, np.uint8).reshape(h, w, 4), color[y : y + h, x : x + w])
    np.testing.assert_array_equal(dbuf[: w * h].reshape(h, w), depth[y : y + h, x : x + w])
    with pytest.raises(ValueError):
        r.read_into(bytearray(10), roi=res.roi)
    with pytest.raises(ValueError):
        r.read_into(cbuf, roi=(90, 0, 10, 10))
    r.read_into(bytearray(0), roi=(0, 0, 0, 0))  # empty ROI reads nothing
    assert set(res.timings) >= {"cull", "draw"}
    r.release()


def test_tile_roi_is_relative_to_the_tile(ctx, trees):
    tree = trees["blob"]
    w, h = 96, 64
    full = _render(tree, CAM, (w, h))
    r = Renderer(ctx, tree, RenderSettings())
    x0, y0, tw, th = 40, 20, 50, 40
    res = r.render(frame_matrices(CAM, tree, w, h, viewport=(x0, y0, tw, th)))
    assert r.size == (tw, th)
    x, y, rw, rh = res.roi
    assert x + rw <= tw and y + rh <= th
    buf = np.zeros((rh, rw, 4), np.uint8)
    r.read_into(buf, roi=res.roi)
    np.testing.assert_array_equal(buf, full.color[y0 + y : y0 + y + rh, x0 + x : x0 + x + rw])
    covered = full.depth[y0 : y0 + th, x0 : x0 + tw] < 1
    ys, xs = np.nonzero(covered)
    assert xs.min() >= x and xs.max() < x + rw and ys.min() >= y and ys.max() < y + rh
    r.release()


def test_resize_between_frames(ctx, trees):
    tree = trees["sphere"]
    r = Renderer(ctx, tree, RenderSettings())
    outs = []
    for size in [(64, 48), (32, 16), (64, 48)]:
        r.render(frame_matrices(CAM, tree, *size))
        outs.append(r.read()[0])
    assert outs[1].shape == (16, 32, 4)
    np.testing.assert_array_equal(outs[0], outs[2])
    r.release()


def test_another_context_created_and_released_does_not_break_rendering(ctx, trees):
    # creating a context makes it current and releasing it leaves none current: a renderer
    # must not draw into whatever context happens to be current
    tree = trees["sphere"]
    r = Renderer(ctx, tree, RenderSettings())
    r.render(frame_matrices(CAM, tree, 64, 48))
    before = r.read()[0]
    assert before[..., :3].any()
    create_context().release()
    other = create_context()
    r.render(frame_matrices(CAM, tree, 64, 48))
    np.testing.assert_array_equal(r.read()[0], before)
    other.release()
    r.release()


# --------------------------------------------------------------------------- settings


def test_draw_modes_and_depth_formats_agree(ctx, trees):
    tree = trees["torus_knot"]
    base = _render(tree, CAM, (96, 64))
    bv = _render(tree, CAM, (96, 64), RenderSettings(draw_mode="base_vertex"))
    np.testing.assert_array_equal(bv.color, base.color)
    np.testing.assert_array_equal(bv.depth, base.depth)
    d24 = _render(tree, CAM, (96, 64), RenderSettings(depth_format="depth24"))
    assert np.mean(np.any(d24.color != base.color, axis=2)) < 0.002
    assert np.abs(d24.depth - base.depth).max() < 1e-6


def test_pbo_readback_equals_direct_readback(ctx, trees):
    tree = trees["torus_knot"]
    cam = frame_matrices(CAM, tree, 96, 64)
    frames = []
    for readback in ("direct", "pbo"):
        r = Renderer(ctx, tree, RenderSettings(readback=readback))
        result = r.render(cam)
        whole = r.read()
        part = r.read(roi=result.roi)
        colour_only = np.zeros((64, 96, 4), np.uint8)
        r.read_into(colour_only)
        frames.append((*whole, *part, colour_only))
        r.release()
    for direct, pbo in zip(*frames):
        np.testing.assert_array_equal(pbo, direct)
    assert frames[0][0].any()


def test_shader_variants_carry_only_what_is_drawn(ctx, trees):
    # a colourless model gets no colour attribute; a coloured one drawn white uploads no colours
    sphere, terrain = trees["sphere"], trees["terrain"]
    assert not sphere.has_colors and terrain.has_colors
    plain = Renderer(ctx, sphere, RenderSettings())
    assert not plain.uses_vertex_colors and "in_color" not in plain._program
    coloured = Renderer(ctx, terrain, RenderSettings())
    white = Renderer(ctx, terrain, RenderSettings(color_mode="white"))
    assert coloured.uses_vertex_colors and "in_color" in coloured._program
    assert not white.uses_vertex_colors and "in_color" not in white._program
    assert coloured.vertex_buffer_bytes - white.vertex_buffer_bytes == 4 * terrain.vertex_count
    # flat shading takes its face normals from positions: no normal attribute, no normals uploaded
    flat = Renderer(ctx, sphere, RenderSettings(shading="flat"))
    assert "in_normal" not in flat._program and flat.bytes_per_vertex == 12
    for r in (plain, coloured, white, flat):
        r.release()


@pytest.mark.parametrize(
    "cam", [CAM, Camera.orbit(200, -30, 2.0), Camera.orbit(60, 10, 0.6)], ids=["whole", "near", "inside"]
)
def test_closed_models_skip_back_faces_without_changing_the_image(ctx, trees, cam):
    from parrender.render.single import render_frame

    for name in ("sphere", "torus_knot"):
        tree = trees[name]
        assert tree.closed_surface == 1
        r = Renderer(ctx, tree, RenderSettings())
        m = frame_matrices(cam, tree, 160, 120)
        inside = cam.position == Camera.orbit(60, 10, 0.6).position
        assert r.skipped_faces(m) == (None if inside else "back")  # never from inside the bounding sphere
        r.release()
        skipped = render_frame(tree, cam, (160, 120), RenderSettings())
        both = render_frame(tree, cam, (160, 120), RenderSettings(cull_closed=False))
        # only a sample exactly on a silhouette edge can tell (GL's fill rule gives it to the back face)
        off = np.any(skipped.color != both.color, axis=2)
        assert off.mean() <= 0.0005, name
        np.testing.assert_array_equal(skipped.depth[~off], both.depth[~off])
    # an inside-out closed model (clockwise seen from outside) skips GL's front faces instead
    sphere = synth.sphere(8000)
    flipped = build_kdtree_from_mesh(Mesh(sphere.positions, sphere.triangles[:, ::-1]), PARAMS)
    assert flipped.closed_surface == -1
    r = Renderer(ctx, flipped, RenderSettings())
    assert r.skipped_faces(frame_matrices(CAM, flipped, 160, 120)) == "front"
    r.release()
    a = render_frame(flipped, CAM, (160, 120), RenderSettings()).depth
    b = render_frame(flipped, CAM, (160, 120), RenderSettings(cull_closed=False)).depth
    assert np.mean(a != b) <= 0.0005 and (a < 1).mean() > 0.2


def test_lighting_never_clips_large_regions(ctx, trees):
    # ambient + diffuse + specular sum to 1: a white surface reaches pure white only where its
    # normal points exactly at the head light
    for name in ("sphere", "blob"):
        color = _render(trees[name], CAM, (240, 180), RenderSettings(color_mode="white")).color[..., :3]
        lit = color.max(axis=2) > 0
        clipped = np.all(color == 255, axis=2)
        assert lit.mean() > 0.2
        assert clipped[lit].mean() < 0.005, name


def test_backface_culling_and_two_sided_lighting(ctx, trees):
    sphere = trees["sphere"]
    np.testing.assert_array_equal(
        _render(sphere, CAM, (64, 48), RenderSettings(backface_cull=True)).color,
        _render(sphere, CAM, (64, 48)).color,
    )  # closed surface: no difference
    terrain = trees["terrain"]
    below = Camera.orbit(30, -40, 3.0, model_rotation_deg=(-90, 0, 0))
    two_sided = _render(terrain, below, (96, 64), RenderSettings(color_mode="white"))
    culled = _render(terrain, below, (96, 64), RenderSettings(color_mode="white", backface_cull=True))
    covered = two_sided.depth < 1
    assert covered.mean() > 0.1 and (culled.depth < 1).mean() < covered.mean() / 4
    # seen from below the open surface is lit like its top (normals flipped towards the viewer)
    above = _render(terrain, TERRAIN_CAM, (96, 64), RenderSettings(color_mode="white"))
    lit_below = two_sided.color[covered][:, 0].mean()
    lit_above = above.color[above.depth < 1][:, 0].mean()
    assert lit_below > 0.6 * lit_above


def test_color_modes(ctx, trees):
    terrain = trees["terrain"]
    model = _render(terrain, TERRAIN_CAM, (64, 48)).color
    white = _render(terrain, TERRAIN_CAM, (64, 48), RenderSettings(color_mode="white")).color
    demo = _render(
        terrain, TERRAIN_CAM, (64, 48), RenderSettings(color_mode="demo", demo_color=(0.0, 1.0, 0.0))
    ).color
    drawn = white[..., 0] > 0
    assert np.any(model[drawn, 0] != model[drawn, 1])  # colored
    np.testing.assert_array_equal(white[drawn, 0], white[drawn, 1])  # grey
    assert demo[drawn, 0].max() <= 64 and demo[drawn, 1].mean() > 100  # green (specular adds a little red)
    r = Renderer(ctx, terrain, RenderSettings(color_mode="demo"))
    r.render(frame_matrices(TERRAIN_CAM, terrain, 64, 48), demo_color=(1.0, 0.0, 0.0))
    red = r.read()[0]
    assert red[drawn, 0].mean() > 100 and red[drawn, 1].max() <= 64
    r.release()
    with pytest.raises(ValueError):
        RenderSettings(shading="toon")
    with pytest.raises(ValueError):
        RenderSettings(demo_color=(2.0, 0, 0))


def test_stereo_eyes_differ(ctx, trees):
    tree = trees["torus_knot"]
    left = _render(tree, CAM, (96, 64), eye="left", eye_base=0.2).color
    right = _render(tree, CAM, (96, 64), eye="right", eye_base=0.2).color
    mono = _render(tree, CAM, (96, 64)).color
    assert np.any(left != right) and np.any(left != mono)
    assert (left[..., 0] > 0).mean() > 0.1 and (right[..., 0] > 0).mean() > 0.1


def test_orthographic(ctx, trees):
    cam = Camera.orbit(30, 20, 3.0, projection="orthographic", ortho_height=2.4)
    f = _render(trees["sphere"], cam, (64, 64))
    covered = f.depth < 1
    # the unit sphere seen orthographically: a disc of diameter ~2/2.4 of the image
    assert covered.mean() == pytest.approx(np.pi * (64 / 2.4) ** 2 / 64**2, rel=0.05)


# --------------------------------------------------------------------------- context


def test_context_info(ctx):
    info = context_info(ctx)
    assert set(info) == {"renderer", "vendor", "version", "software"} and info["version"]
    assert ctx.version_code >= 430


def test_context_error_is_one_clear_line(monkeypatch):
    import moderngl

    def broken(**kwargs):
        raise Exception("eglInitialize failed\n(0x3001)")  # noqa: TRY002 - what glcontext raises

    monkeypatch.setattr(moderngl, "create_context", broken)
    with pytest.raises(ContextError) as info:
        create_context()
    msg = str(info.value)
    assert "\n" not in msg and "apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri" in msg
    assert "eglInitialize failed" in msg


def test_missing_device_index_is_a_context_error(ctx):
    with pytest.raises(ContextError, match="device 99"):
        create_context(device_index=99)


def test_no_gl_at_import_time():
    code = (
        "import sys, parrender.render.context, parrender.render.camera, parrender.render.culling, "
        "parrender.render.renderer, parrender.render.single; "
        "bad = [m for m in ('moderngl', 'glcontext') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
