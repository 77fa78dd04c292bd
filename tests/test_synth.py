"""Procedural models: determinism, counts, topology, winding, and the spec parser."""

from __future__ import annotations

import time

import numpy as np
import pytest

from parrender.mesh import synth
from parrender.mesh.mesh import Mesh

CLOSED = ("sphere", "torus_knot", "blob", "asteroid")


def _signed_volume(mesh: Mesh) -> float:
    p = mesh.positions[mesh.triangles]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


def _is_watertight(mesh: Mesh) -> bool:
    """Every directed edge appears once and its reverse exists: closed, consistently wound manifold.

    Checked by sorting the undirected edges: each must occur exactly twice, once in each direction
    (a sort, not ``np.isin``, which took seconds on the 500k-triangle default model).
    """
    t = mesh.triangles.astype(np.int64)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    key = np.minimum(e[:, 0], e[:, 1]) * mesh.vertex_count + np.maximum(e[:, 0], e[:, 1])
    order = np.argsort(key, kind="stable")
    k, forward = key[order], (e[:, 0] < e[:, 1])[order]
    if k.size % 2 or (e[:, 0] == e[:, 1]).any():
        return False
    paired = (k[0::2] == k[1::2]).all() and (k[1:-1:2] != k[2::2]).all()
    return bool(paired and (forward[0::2] != forward[1::2]).all())


@pytest.mark.parametrize("name", sorted(synth.SYNTH_MODELS))
def test_types_and_ranges(name):
    mesh = synth.SYNTH_MODELS[name](2000)
    assert isinstance(mesh, Mesh)
    assert mesh.positions.dtype == np.float64 and mesh.positions.shape[1] == 3
    assert mesh.triangles.dtype == np.int32 and mesh.triangles.shape[1] == 3
    assert mesh.normals is None
    assert mesh.triangles.min() >= 0 and mesh.triangles.max() < mesh.vertex_count
    assert np.isfinite(mesh.positions).all()
    assert np.unique(mesh.triangles).size == mesh.vertex_count  # no unused vertices


@pytest.mark.parametrize("name", sorted(synth.SYNTH_MODELS))
@pytest.mark.parametrize("count", [1000, 5000, 20000, 123457])
def test_count_close_to_request(name, count):
    mesh = synth.SYNTH_MODELS[name](count)
    assert abs(mesh.triangle_count - count) <= 0.03 * count


@pytest.mark.parametrize("name", sorted(synth.SYNTH_MODELS))
def test_tiny_requests_still_give_a_mesh(name):
    for count in (1, 2, 7):
        mesh = synth.SYNTH_MODELS[name](count)
        assert mesh.triangle_count >= 1 and np.isfinite(mesh.positions).all()


@pytest.mark.parametrize("name", sorted(synth.SYNTH_MODELS))
def test_deterministic_by_seed(name):
    fn = synth.SYNTH_MODELS[name]
    a, b, c = fn(3000, seed=5), fn(3000, seed=5), fn(3000, seed=6)
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.triangles, b.triangles)
    assert a.name == b.name
    if a.colors is not None:
        assert np.array_equal(a.colors, b.colors)
    assert not np.array_equal(a.positions, c.positions)
    assert a.name != c.name  # names are cache keys: they must tell seeds apart


@pytest.mark.parametrize("name", CLOSED)
def test_closed_and_outward(name):
    mesh = synth.SYNTH_MODELS[name](4000, seed=2)
    assert _is_watertight(mesh)
    assert _signed_volume(mesh) > 0  # counter-clockwise seen from outside


def test_terrain_faces_up_with_colors():
    mesh = synth.terrain(5000, seed=1)
    p = mesh.positions[mesh.triangles]
    nz = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])[:, 2]
    assert (nz > 0).all()
    assert (
        mesh.colors is not None
        and mesh.colors.dtype == np.uint8
        and mesh.colors.shape == (mesh.vertex_count, 4)
    )
    assert (mesh.colors[:, 3] == 255).all()
    low = mesh.positions[:, 2] < np.quantile(mesh.positions[:, 2], 0.05)
    assert mesh.colors[low, 2].mean() > mesh.colors[low, 1].mean()  # lowest ground is water-blue


def test_sphere_is_unit():
    mesh = synth.sphere(10000)
    assert np.allclose(np.linalg.norm(mesh.positions, axis=1), 1.0)


def test_default_model_is_fast_asteroid():
    cpu, wall = time.process_time(), time.perf_counter()
    mesh = synth.default_model()
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    assert mesh.name == "asteroid-500k"
    assert abs(mesh.triangle_count - 500_000) <= 5000
    # ~0.4 s of CPU here; CPU time because other processes on a busy machine stretch the wall
    # clock (the generator itself is single-threaded: no BLAS). Wall only guards against a hang.
    assert cpu < 1.5
    assert wall < 10.0


# --------------------------------------------------------------------------- asteroid


def _edge_use_counts(mesh: Mesh) -> np.ndarray:
    """How many triangles use each undirected edge."""
    t = mesh.triangles.astype(np.int64)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    key = np.minimum(e[:, 0], e[:, 1]) * mesh.vertex_count + np.maximum(e[:, 0], e[:, 1])
    return np.unique(key, return_counts=True)[1]


def _face_normals(mesh: Mesh) -> np.ndarray:
    p = mesh.positions[mesh.triangles]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _normal_variation(mesh: Mesh, rounds=(1, 4, 16)) -> dict[int, float]:
    """Median angle (degrees) between each face normal and the normal field smoothed over ``k``
    rounds of face -> vertex -> face averaging (a patch ~sqrt(k) triangles across): the surface's
    bumpiness at scales up to that patch, independent of any lighting."""
    t = mesh.triangles
    faces = _face_normals(mesh)
    n, done, out = faces, 0, {}
    for k in rounds:
        for _ in range(k - done):
            vertex = np.stack(
                [np.bincount(t.ravel(), np.repeat(n[:, c], 3), mesh.vertex_count) for c in range(3)], 1
            )
            n = vertex[t].sum(axis=1)
            n /= np.linalg.norm(n, axis=1, keepdims=True)
        done = k
        out[k] = float(np.median(np.degrees(np.arccos(np.clip((faces * n).sum(axis=1), -1.0, 1.0)))))
    return out


def _waist(mesh: Mesh) -> float:
    """Narrowest mean distance from the x axis in the middle 60% of the length (40 slabs along x),
    over the smaller of the two widest slabs on either side: < 1 for a body with a neck."""
    p = mesh.positions
    x, ryz = p[:, 0], np.hypot(p[:, 1], p[:, 2])
    slab = np.clip(((x - x.min()) / np.ptp(x) * 40).astype(int), 0, 39)
    profile = np.bincount(slab, ryz, 40) / np.maximum(np.bincount(slab, None, 40), 1)
    j = 8 + int(np.argmin(profile[8:32]))
    return float(profile[j] / min(profile[:j].max(), profile[j + 1 :].max()))


@pytest.fixture(scope="module")
def default_mesh():
    return synth.default_model()


def test_default_model_is_a_closed_welded_surface(default_mesh):
    mesh = default_mesh
    assert (_edge_use_counts(mesh) == 2).all()  # every edge shared by exactly two triangles
    assert _is_watertight(mesh) and _signed_volume(mesh) > 0
    assert np.unique(mesh.positions, axis=0).shape[0] == mesh.vertex_count  # no duplicate (unwelded) vertices
    assert np.unique(mesh.triangles).size == mesh.vertex_count
    p = mesh.positions[mesh.triangles]
    area2 = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    assert area2.min() > 1e-4 * np.median(area2)  # no degenerate triangles


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_asteroid_bounded_star_shaped(seed):
    mesh = synth.asteroid(20_000, seed=seed)
    assert np.isfinite(mesh.positions).all()
    r = np.linalg.norm(mesh.positions, axis=1)
    assert 0.3 < r.min() and r.max() < 1.8
    extent = np.ptp(mesh.positions, axis=0)
    assert (
        2.3 < extent[0] < 3.4 and extent[0] > 1.5 * extent[1] and extent[1] >= extent[2] * 0.95
    )  # lobes along x
    # star-shaped around the origin: every face sees the origin from its back (radial displacement
    # of a sphere with r > 0), so no part of the surface folds over another
    centroids = mesh.positions[mesh.triangles].mean(axis=1)
    assert ((_face_normals(mesh) * centroids).sum(axis=1) > 0).all()


def test_asteroid_seeds_and_counts():
    a, b = synth.asteroid(20_000, seed=0), synth.asteroid(20_000, seed=1)
    assert a.name == "asteroid-20k" and b.name == "asteroid-20k-s1"
    assert np.array_equal(a.triangles, b.triangles)  # same grid, different body
    assert np.abs(a.positions - b.positions).max() > 0.05
    # the body does not depend on the triangle count, only the finest roughness does
    for count in (5_000, 200_000):
        c = synth.asteroid(count, seed=0)
        assert np.allclose(c.positions.min(axis=0), a.positions.min(axis=0), atol=0.03)
        assert np.allclose(c.positions.max(axis=0), a.positions.max(axis=0), atol=0.03)


def test_asteroid_has_a_neck():
    # non-convex at the largest scale: two lobes joined by a neck (the blob has none)
    for seed in range(4):
        assert _waist(synth.asteroid(50_000, seed=seed)) < 0.95
    assert _waist(synth.blob(50_000)) > 1.0


def test_asteroid_detail_at_several_scales():
    # Measured at 100k triangles (degrees, median): asteroid 5.4 / 7.6 / 9.5 at 1 / 4 / 16 rounds,
    # blob 0.5 / 0.8 / 2.1. Lighting-independent: what makes flat and smooth shading differ.
    rock, blob = _normal_variation(synth.asteroid(100_000)), _normal_variation(synth.blob(100_000))
    for k, minimum in ((1, 3.0), (4, 4.0), (16, 5.0)):
        assert rock[k] > minimum, (k, rock, blob)
        assert rock[k] > 2.5 * blob[k], (k, rock, blob)
    assert rock[16] > rock[1] + 2.0  # detail beyond the triangle scale too
    # the finest roughness follows the triangle size: as rough at 500k as at 100k (per triangle)
    assert _normal_variation(synth.default_model(), rounds=(1,))[1] > 3.0


def test_torus_knot_needs_coprime():
    with pytest.raises(ValueError, match="coprime"):
        synth.torus_knot(1000, p=2, q=4)
    assert synth.torus_knot(1000, p=3, q=5).name == "torus_knot-1k-p3-q5"


# --------------------------------------------------------------------------- specs


@pytest.mark.parametrize(
    "spec, name, count",
    [
        ("synth:torus_knot:20000", "torus_knot", 20000),
        ("sphere:10000:seed=3", "sphere", 10000),
        ("synth:blob:12k", "blob", 12000),
        ("asteroid:30k:seed=4", "asteroid", 30000),
        ("terrain:triangles=4000:seed=2", "terrain", 4000),
        ("SYNTH:Sphere:1000", "sphere", 1000),
    ],
)
def test_parse_spec(spec, name, count):
    mesh = synth.parse_synth_spec(spec)
    assert mesh.name.startswith(name)
    assert abs(mesh.triangle_count - count) <= 0.03 * count
    assert synth.is_synth_spec(spec)


def test_parse_spec_passes_options():
    a = synth.parse_synth_spec("synth:torus_knot:3000:p=3:q=5:seed=1")
    b = synth.torus_knot(3000, p=3, q=5, seed=1)
    assert np.array_equal(a.positions, b.positions)
    assert synth.parse_synth_spec("sphere:1000:seed=3").name == synth.sphere(1000, seed=3).name


@pytest.mark.parametrize(
    "spec, message",
    [
        ("", "empty"),
        ("synth:", "names no model"),
        ("synth:cube:100", "unknown synthetic model"),
        ("sphere:abc", "bad triangle count"),
        ("sphere:1.5k0", "bad triangle count"),
        ("sphere:0", "positive"),
        ("sphere:-5", "positive"),
        ("sphere:100:colour=1", "unknown option"),
        ("sphere:100:seed=x", "needs an integer"),
        ("sphere:100:200", "key=value"),
        ("torus_knot:1000:p=2:q=2", "coprime"),
    ],
)
def test_bad_specs(spec, message):
    with pytest.raises(ValueError, match=message):
        synth.parse_synth_spec(spec)


def test_is_synth_spec():
    assert not synth.is_synth_spec("../shared/models/bunny.ply")
    assert synth.is_synth_spec("blob") and synth.is_synth_spec("synth:anything")
    assert synth.is_synth_spec("asteroid:100k")


def test_a_count_the_machine_cannot_hold_is_refused_before_allocating(monkeypatch):
    from parrender.mesh import budget

    monkeypatch.setattr(budget, "available_memory_bytes", lambda: 1 << 30)  # a 1 GiB machine
    need = 10_000_000 * budget.BUILD_BYTES_PER_TRIANGLE / 2**30
    with pytest.raises(
        ValueError,
        match=rf"synth:sphere:10000000: 10,000,000 triangles need about {need:.1f} GiB .* 1\.0 GiB available",
    ):
        synth.parse_synth_spec("synth:sphere:10000000")
    assert synth.parse_synth_spec("synth:sphere:1000").triangle_count > 0  # small ones still build
