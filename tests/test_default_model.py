"""The default model is worth looking at: shading modes, culling and DB halves differ visibly on it.

Rendered through EGL at 480x270 (skips, with the reason, where no EGL context can be made).
Measured with Mesa llvmpipe on eqPly's spin frames 0 / 45 / 90 (``spin_camera``):

- flat vs Gouraud, max channel difference: asteroid-500k (default) 104 / 106 / 102 grey levels,
  blob-500k (the old default) 7 / 11 / 11;
- flat vs Gouraud, pixels off by more than 8: asteroid 4.3 / 4.7 / 4.2% of the frame (31 / 38 / 44%
  of the model's pixels), blob 0 / 0 / 0.01%;
- Gouraud vs Phong, max: asteroid 33 / 46 / 38, blob 1 / 2 / 6.

The thresholds below are a third or less of those, so that lighting changes (the shaders' light
model is tuned independently) do not break them; tests/test_synth.py checks the same roughness
on the geometry alone (normal variation at several scales), without any lighting.
"""

from __future__ import annotations

import numpy as np
import pytest

from parrender.mesh import synth
from parrender.mesh.kdtree import build_kdtree_from_mesh
from parrender.mesh.tree import BuildParams
from parrender.render.camera import Camera, spin_camera
from parrender.render.renderer import RenderSettings

SIZE = (480, 270)


@pytest.fixture(scope="module")
def tree(ctx):
    # default build parameters, as `parrender render` without a model uses them
    return build_kdtree_from_mesh(synth.default_model(), BuildParams())


def _render(tree, cam, **kw):
    from parrender.render.single import render_frame

    settings = RenderSettings(shading=kw.pop("shading", "phong"), cull_closed=kw.pop("cull_closed", True))
    return render_frame(tree, cam, SIZE, settings, **kw)


@pytest.mark.parametrize("frame", [0, 90])
def test_shading_modes_differ_visibly(tree, frame):
    cam = spin_camera(frame)
    frames = {s: _render(tree, cam, shading=s) for s in ("flat", "gouraud", "phong")}
    covered = frames["phong"].depth < 1.0
    assert covered.mean() > 0.05  # the model is in view
    color = {s: f.color[..., :3].astype(np.int16) for s, f in frames.items()}
    for s, f in frames.items():
        np.testing.assert_array_equal(f.depth < 1.0, covered, err_msg=s)  # same coverage in every mode

    flat_vs_gouraud = np.abs(color["flat"] - color["gouraud"]).max(axis=2)
    off = flat_vs_gouraud > 8
    assert flat_vs_gouraud.max() >= 40, flat_vs_gouraud.max()
    assert off[covered].mean() >= 0.08, off[covered].mean()  # measured 0.31 / 0.44
    assert off.mean() >= 0.015, off.mean()  # of the whole frame; measured 0.043 / 0.042

    # Per-pixel lighting differs from per-vertex lighting too, if less (triangles are ~pixel-sized)
    gouraud_vs_phong = np.abs(color["gouraud"] - color["phong"]).max(axis=2)
    assert gouraud_vs_phong.max() >= 8, gouraud_vs_phong.max()  # measured 33 / 38


def test_zoomed_in_view_culls_leaves(tree):
    # close to the big lobe: the frame is full and a good share of the leaves is outside the frustum
    cam = Camera.orbit(0, 20, 0.7, target=(0.5, 0.0, 0.0))
    frame = _render(tree, cam)
    assert (frame.depth < 1.0).mean() > 0.9
    assert frame.result.triangle_count < 0.85 * tree.triangle_count  # measured 62%


def test_db_halves_overlap_on_screen(tree):
    # seen obliquely the two kd-tree halves cover common pixels (depth compositing has work to do)
    # and together exactly the full frame's; with both sides drawn the whole surface counts
    cam = spin_camera(45)
    for cull_closed, share in ((False, 0.1), (True, 0.002)):  # measured 26%, 0.6%
        full = _render(tree, cam, cull_closed=cull_closed).depth < 1.0
        near = _render(tree, cam, db_range=(0.0, 0.5), cull_closed=cull_closed).depth < 1.0
        far = _render(tree, cam, db_range=(0.5, 1.0), cull_closed=cull_closed).depth < 1.0
        np.testing.assert_array_equal(near | far, full)
        assert (near & far).sum() > share * full.sum()


@pytest.mark.parametrize("shading", ["flat", "gouraud", "phong"])
def test_highlights_do_not_clip_on_the_default_model(tree, shading):
    # the framing the CLI uses by default: the bounding sphere fitted to the view
    from parrender.render.camera import fit_distance

    cam = spin_camera(30, distance=fit_distance(tree, SIZE[0] / SIZE[1]))
    frame = _render(tree, cam, shading=shading)
    lit = frame.depth < 1.0
    assert lit.mean() > 0.15  # fitted framing: the model fills a good part of the frame
    clipped = np.all(frame.color[..., :3] == 255, axis=2)
    assert clipped[lit].mean() < 0.005
