"""``draw_batches``: the visible leaves' draw split into flushed batches draws the same pixels, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from parrender.mesh import synth
from parrender.mesh.kdtree import build_kdtree_from_mesh
from parrender.mesh.tree import BuildParams
from parrender.render.camera import Camera, frame_matrices
from parrender.render.renderer import Renderer, RenderSettings

SIZE = (160, 96)
CAM = Camera.orbit(30.0, 20.0, 2.8)


@pytest.fixture(scope="module")
def tree():
    # an open, self-overlapping surface of many leaves: depth ties and overdraw between batches
    return build_kdtree_from_mesh(synth.torus_knot(20000), BuildParams(max_leaf_triangles=500))


class _CountingDraws:
    """The renderer's vertex array, counting its indirect draws (each batch is one)."""

    def __init__(self, vao):
        self.vao, self.draws = vao, []

    def render_indirect(self, buffer, mode, count, first=0):
        self.draws.append((first, count))
        self.vao.render_indirect(buffer, mode, count=count, first=first)

    def __getattr__(self, name):
        return getattr(self.vao, name)


def _draw(ctx, tree, settings, matrices, db_range=(0.0, 1.0), size=SIZE):
    renderer = Renderer(ctx, tree, settings)
    counting = renderer._vao = _CountingDraws(renderer._vao)
    result = renderer.render(matrices, size=size, db_range=db_range)
    color, depth = renderer.read()
    renderer._vao = counting.vao
    renderer.release()
    return result, color, depth, counting.draws


@pytest.mark.parametrize("shading", ["phong", "gouraud"])
@pytest.mark.parametrize("batches", [2, 7, 64])
def test_batches_draw_the_one_draws_pixels(ctx, tree, shading, batches):
    matrices = frame_matrices(CAM, tree, *SIZE)
    one, color, depth, draws = _draw(ctx, tree, RenderSettings(shading=shading), matrices)
    assert one.leaf_count > 7, "the test needs more visible leaves than batches"
    assert draws == [(0, one.leaf_count)]
    split, color_b, depth_b, draws = _draw(
        ctx, tree, RenderSettings(shading=shading, draw_batches=batches), matrices
    )
    assert split.triangle_count == one.triangle_count
    # every visible leaf's command once, in order, in min(batches, leaves) draws
    assert len(draws) == min(batches, one.leaf_count)
    assert [f for f, _ in draws] == list(np.cumsum([0] + [c for _, c in draws])[:-1])
    assert sum(c for _, c in draws) == one.leaf_count
    np.testing.assert_array_equal(color_b, color)
    np.testing.assert_array_equal(depth_b, depth)


def test_batches_keep_db_parts_and_tiles_exact(ctx, tree):
    full = frame_matrices(CAM, tree, *SIZE)
    for db_range in ((0.0, 0.4), (0.4, 1.0)):
        _, color, depth, _ = _draw(ctx, tree, RenderSettings(), full, db_range)
        _, color_b, depth_b, draws = _draw(ctx, tree, RenderSettings(draw_batches=5), full, db_range)
        assert len(draws) == 5
        np.testing.assert_array_equal(color_b, color)
        np.testing.assert_array_equal(depth_b, depth)
    tile = frame_matrices(CAM, tree, *SIZE, viewport=(40, 16, 80, 64))
    _, color, depth, _ = _draw(ctx, tree, RenderSettings(), tile, size=(80, 64))
    _, color_b, depth_b, draws = _draw(ctx, tree, RenderSettings(draw_batches=3), tile, size=(80, 64))
    assert len(draws) == 3
    np.testing.assert_array_equal(color_b, color)
    np.testing.assert_array_equal(depth_b, depth)


def test_batches_is_a_checked_knob():
    with pytest.raises(ValueError, match="draw_batches"):
        RenderSettings(draw_batches=0)
    with pytest.raises(ValueError, match="draw_batches"):
        RenderSettings(draw_batches=1.5)
