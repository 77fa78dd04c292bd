"""Procedural models: determinism, counts, topology, winding, and the spec parser."""

from __future__ import annotations

import time

import numpy as np
import pytest

from parrender.mesh import synth
from parrender.mesh.mesh import Mesh

CLOSED = ("sphere", "torus_knot", "blob")


def _signed_volume(mesh: Mesh) -> float:
    p = mesh.positions[mesh.triangles]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


def _is_watertight(mesh: Mesh) -> bool:
    """Every directed edge appears once and its reverse exists: closed, consistently wound manifold."""
    t = mesh.triangles.astype(np.int64)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    n = mesh.vertex_count
    fwd = e[:, 0] * n + e[:, 1]
    rev = e[:, 1] * n + e[:, 0]
    return np.unique(fwd).size == fwd.size and bool(np.isin(fwd, rev).all())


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
    assert mesh.colors is not None and mesh.colors.dtype == np.uint8 and mesh.colors.shape == (mesh.vertex_count, 4)
    assert (mesh.colors[:, 3] == 255).all()
    low = mesh.positions[:, 2] < np.quantile(mesh.positions[:, 2], 0.05)
    assert mesh.colors[low, 2].mean() > mesh.colors[low, 1].mean()  # lowest ground is water-blue


def test_sphere_is_unit():
    mesh = synth.sphere(10000)
    assert np.allclose(np.linalg.norm(mesh.positions, axis=1), 1.0)


def test_default_model_is_fast_blob():
    t = time.perf_counter()
    mesh = synth.default_model()
    elapsed = time.perf_counter() - t
    assert mesh.name == "blob-500k"
    assert abs(mesh.triangle_count - 500_000) <= 5000
    assert elapsed < 2.0  # < 1 s on an idle machine; slack for a loaded one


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
