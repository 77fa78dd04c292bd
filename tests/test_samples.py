"""Sub-pixel sample offsets and the jitter they drive through ``frame_matrices``."""

import numpy as np
import pytest

from parrender.mesh import synth
from parrender.mesh.kdtree import build_kdtree_from_mesh
from parrender.mesh.tree import BuildParams
from parrender.render.camera import Camera, frame_matrices
from parrender.render.samples import MAX_SAMPLES, sample_offsets
from parrender.render.single import render_frame

pytest.importorskip("moderngl")


def test_offsets_start_at_the_centre_and_stay_inside_the_pixel():
    offsets = sample_offsets(64)
    assert offsets.shape == (64, 2)
    assert tuple(offsets[0]) == (0.0, 0.0)
    assert offsets.min() >= -0.5 and offsets.max() < 0.5
    assert len({tuple(o) for o in offsets}) == 64
    # a prefix of 2^k samples puts one sample in each of 2^k equal columns of the pixel
    columns = np.floor((sample_offsets(16)[:, 0] + 0.5) * 16).astype(int)
    assert sorted(columns) == list(range(16))
    # the mean of many samples is the pixel centre (a box filter, not a shifted one)
    assert np.abs(sample_offsets(MAX_SAMPLES).mean(axis=0)).max() < 0.02


@pytest.mark.parametrize("bad", [0, -1, MAX_SAMPLES + 1, 2.0, True, "4"])
def test_bad_sample_counts_are_refused(bad):
    with pytest.raises(ValueError, match="number of samples"):
        sample_offsets(bad)


def test_zero_jitter_leaves_the_matrices_unchanged_and_jitter_translates_ndc():
    camera = Camera()
    sphere = (np.zeros(3), 1.0)
    plain = frame_matrices(camera, sphere, 64, 48, viewport=(16, 8, 32, 24))
    same = frame_matrices(camera, sphere, 64, 48, viewport=(16, 8, 32, 24), jitter=(0.0, 0.0))
    assert np.array_equal(plain.projection, same.projection)
    assert np.array_equal(plain.full_projection, same.full_projection)
    moved = frame_matrices(camera, sphere, 64, 48, jitter=(0.25, -0.5))
    point = plain.full_projection @ plain.view @ np.array([0.3, 0.2, 0.1, 1.0])
    shifted = moved.full_projection @ moved.view @ np.array([0.3, 0.2, 0.1, 1.0])
    ndc, ndc_moved = point[:2] / point[3], shifted[:2] / shifted[3]
    # sampling 0.25 px to the right moves the image 0.25 px left; sampling 0.5 px up (dy < 0) moves it down
    assert np.allclose(ndc_moved - ndc, [-2 * 0.25 / 64, 2 * -0.5 / 48])
    with pytest.raises(ValueError, match="jitter"):
        frame_matrices(camera, sphere, 64, 48, jitter=(float("nan"), 0.0))


def test_a_whole_pixel_of_jitter_shifts_the_image_by_one_pixel():
    tree = build_kdtree_from_mesh(synth.sphere(20_000), BuildParams(max_leaf_triangles=400))
    camera = Camera()
    base = render_frame(tree, camera, size=(96, 64)).color
    right = render_frame(tree, camera, size=(96, 64), jitter=(1.0, 0.0)).color
    down = render_frame(tree, camera, size=(96, 64), jitter=(0.0, 1.0)).color
    # sampling one pixel further right shows at x what the plain frame shows at x + 1
    assert np.array_equal(right[:, :-1], base[:, 1:])
    assert np.array_equal(down[:-1, :], base[1:, :])
    half = render_frame(tree, camera, size=(96, 64), jitter=(0.5, 0.0)).color
    assert not np.array_equal(half, base)
