"""Normalization (float64 first, detail preserved) and vertex normals (area weighted, never NaN)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from parrender.mesh.geometry import (
    FALLBACK_NORMAL,
    choose_normals,
    normalize,
    valid_normal_mask,
    vertex_normals,
)
from parrender.mesh.mesh import Mesh

# --------------------------------------------------------------------------- normalize


def test_far_offset_keeps_millimetre_detail():
    # A 10 x 10 x 10 lattice of 1e-3 spacing at 1e7: float32 world coordinates would collapse it
    # (float32 spacing at 1e7 is 1.0), normalized float32 keeps it.
    g = np.arange(10) * 1e-3
    lattice = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    positions = lattice + np.array([1e7, -2e7, 3e7])
    assert np.unique(positions.astype(np.float32), axis=0).shape[0] < 10  # what we avoid
    p32, norm = normalize(positions)
    assert p32.dtype == np.float32
    assert np.unique(p32, axis=0).shape[0] == 1000
    assert np.allclose(norm.center, [1e7 + 4.5e-3, -2e7 + 4.5e-3, 3e7 + 4.5e-3], rtol=0, atol=1e-9)
    assert norm.scale == pytest.approx(2.0 / 9e-3, rel=1e-6)  # world coordinates carry ~1e-9 error at 1e7
    step = np.diff(np.unique(p32[:, 0]).astype(np.float64))
    assert np.allclose(step, 2.0 / 9.0, rtol=1e-5)  # the float64 input itself is only ~1e-6 exact here
    back = norm.to_world(p32)
    assert np.abs(back - positions).max() < 1e-6  # a thousandth of the detail


def test_box_is_centred_and_longest_side_spans_unit():
    rng = np.random.default_rng(0)
    positions = rng.random((500, 3)) * [4.0, 1.0, 2.0] + [10.0, -5.0, 3.0]
    p32, norm = normalize(positions)
    lo, hi = p32.min(axis=0), p32.max(axis=0)
    assert lo[0] == -1.0 and hi[0] == 1.0
    assert np.allclose(lo + hi, 0.0, atol=1e-6)
    assert np.allclose(norm.to_normalized(positions), p32, atol=1e-6)


@pytest.mark.parametrize(
    "positions",
    [
        np.array([[3.0, -4.0, 5.0]]),  # one point
        np.full((7, 3), 1e7),  # all equal
        np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]]),
    ],
)
def test_degenerate_box_scale_one(positions):
    p32, norm = normalize(positions)
    assert norm.scale == 1.0
    assert np.array_equal(p32, np.zeros_like(p32))
    assert np.isfinite(p32).all()


def test_flat_box_uses_longest_side():
    positions = np.array([[0.0, 0.0, 5.0], [2.0, 1.0, 5.0], [1.0, 0.5, 5.0]])
    p32, norm = normalize(positions)
    assert norm.scale == 1.0 and np.isfinite(p32).all()
    assert p32[:, 2].tolist() == [0.0, 0.0, 0.0]


def test_empty_and_non_finite_are_errors():
    with pytest.raises(ValueError, match="empty"):
        normalize(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        normalize(np.array([[0.0, np.nan, 0.0], [1.0, 1.0, 1.0]]))
    with pytest.raises(ValueError, match="non-finite"):
        normalize(np.array([[0.0, np.inf, 0.0]]))
    with pytest.raises(ValueError, match="shape"):
        normalize(np.zeros((4, 2)))


@settings(max_examples=60, deadline=None)
@given(hnp.arrays(np.float64, st.tuples(st.integers(1, 30), st.just(3)),
                  elements=st.floats(-1e12, 1e12, allow_nan=False, allow_infinity=False)))  # fmt: skip
def test_normalize_property(positions):
    p32, norm = normalize(positions)
    assert np.isfinite(p32).all() and np.isfinite(norm.scale) and norm.scale > 0
    assert (np.abs(p32) <= 1.0 + 1e-6).all()
    extent = (p32.max(axis=0).astype(np.float64) - p32.min(axis=0)).max()
    assert extent == 0.0 or abs(extent - 2.0) < 1e-5


# --------------------------------------------------------------------------- vertex normals


def test_area_weighting_on_hand_mesh():
    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 3, 0], [0, 0, 1]], dtype=np.float32)
    # face A: area 0.5 facing +z; face B: area 1.5 facing +x; both share vertex 0.
    triangles = np.array([[0, 1, 2], [0, 3, 4]], dtype=np.int32)
    n = vertex_normals(positions, triangles)
    assert n.dtype == np.float32 and n.shape == (5, 3)
    assert np.allclose(n[0], np.array([3.0, 0.0, 1.0]) / np.sqrt(10.0), atol=1e-6)  # not (1, 0, 1) / sqrt 2
    assert np.allclose(n[1], [0, 0, 1]) and np.allclose(n[3], [1, 0, 0])


def test_degenerate_and_isolated_vertices_get_fallback():
    positions = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [5, 5, 5], [0, 1, 0]], dtype=np.float64)
    triangles = np.array([[0, 1, 2], [1, 1, 4], [0, 0, 0]], dtype=np.int32)  # collinear, repeated ids
    n = vertex_normals(positions, triangles)
    assert np.isfinite(n).all()
    assert np.array_equal(n, np.tile(np.array(FALLBACK_NORMAL, np.float32), (5, 1)))


def test_cancelling_faces_get_fallback():
    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float32)
    triangles = np.array([[0, 1, 2], [0, 2, 1]], dtype=np.int32)  # double-sided: normals cancel
    assert np.array_equal(vertex_normals(positions, triangles), np.tile([0, 0, 1], (3, 1)).astype(np.float32))


def test_degenerate_triangle_does_not_perturb_neighbours():
    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.5, 0, 0]], dtype=np.float32)
    triangles = np.array([[0, 1, 2], [0, 3, 1]], dtype=np.int32)  # second is a sliver of zero area
    n = vertex_normals(positions, triangles)
    assert np.allclose(n[:3], [0, 0, 1]) and np.allclose(n[3], FALLBACK_NORMAL)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 30), st.integers(0, 60), st.integers(0, 2**31 - 1))
def test_normals_unit_and_finite(n_vertices, n_triangles, seed):
    rng = np.random.default_rng(seed)
    positions = rng.choice([0.0, 1.0, 1e-20, 3.0], size=(n_vertices, 3)).astype(np.float32)
    triangles = rng.integers(0, n_vertices, size=(n_triangles, 3)).astype(np.int32)
    n = vertex_normals(positions, triangles)
    assert np.isfinite(n).all()
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)


def test_bad_triangles_are_errors():
    positions = np.zeros((3, 3), dtype=np.float32)
    with pytest.raises(ValueError, match="out of range"):
        vertex_normals(positions, np.array([[0, 1, 3]]))
    with pytest.raises(ValueError, match="shape"):
        vertex_normals(positions, np.array([0, 1, 2]))


# --------------------------------------------------------------------------- choose_normals


def _square():
    positions = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.float64)
    triangles = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    return positions, triangles


def test_choose_normals_prefers_valid_file_normals():
    positions, triangles = _square()
    file_normals = np.array([[0, 2, 0], [np.nan, 0, 0], [0, 0, 0], [3, 0, 4]], dtype=np.float32)
    mesh = Mesh(positions=positions, triangles=triangles, normals=file_normals)
    p32, _ = normalize(positions)
    n = choose_normals(mesh, p32, triangles)
    assert n.dtype == np.float32
    assert np.allclose(n[0], [0, 1, 0])  # renormalized
    assert np.allclose(n[1], [0, 0, 1]) and np.allclose(n[2], [0, 0, 1])  # replaced by computed
    assert np.allclose(n[3], [0.6, 0, 0.8])
    assert valid_normal_mask(file_normals).tolist() == [True, False, False, True]


def test_choose_normals_without_file_normals_computes():
    positions, triangles = _square()
    mesh = Mesh(positions=positions, triangles=triangles)
    p32, _ = normalize(positions)
    assert np.array_equal(choose_normals(mesh, p32, triangles), vertex_normals(p32, triangles))


def test_closed_surface_detects_closed_consistent_winding():
    from parrender.mesh import synth
    from parrender.mesh.geometry import SURFACE_CLOSED_CCW, SURFACE_CLOSED_CW, SURFACE_OPEN, closed_surface

    sphere = synth.sphere(2000, seed=1)
    p, t = sphere.positions, sphere.triangles
    assert closed_surface(p, t) == SURFACE_CLOSED_CCW
    assert closed_surface(p, t[:, ::-1]) == SURFACE_CLOSED_CW  # every face flipped: inside out
    assert closed_surface(p + 1e6, t) == SURFACE_CLOSED_CCW  # far from the origin: no cancellation
    assert closed_surface(p, t[1:]) == SURFACE_OPEN  # a hole
    one_flipped = t.copy()
    one_flipped[5] = one_flipped[5, ::-1]
    assert closed_surface(p, one_flipped) == SURFACE_OPEN  # inconsistent winding
    assert closed_surface(p, np.concatenate([t, t[:1]])) == SURFACE_OPEN  # a duplicated face
    soup = np.arange(3 * len(t)).reshape(-1, 3)
    assert closed_surface(p[t.ravel()], soup) == SURFACE_OPEN  # unwelded: no shared edges
    terrain = synth.terrain(2000)
    assert closed_surface(terrain.positions, terrain.triangles) == SURFACE_OPEN
