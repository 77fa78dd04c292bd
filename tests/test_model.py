"""Tests for the model entry point (parrender.mesh.model.load_model) and its cache policy."""

from __future__ import annotations

import multiprocessing as mp
import os
import shutil
import struct
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import MODELS

from parrender import fileio
from parrender.mesh import cache, model, synth
from parrender.mesh.cache import CacheWarning, load_tree, read_header
from parrender.mesh.model import cache_path_for, load_model
from parrender.mesh.tree import BuildParams

SHARED = MODELS
SPEC = "synth:sphere:3000"


def write_ply(path: Path, triangles: int = 3000, seed: int = 0) -> Path:
    """A small binary PLY (a sphere) with a comment, written with plyfile."""
    from plyfile import PlyData, PlyElement

    mesh = synth.sphere(triangles, seed=seed)
    vertex = np.empty(mesh.vertex_count, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    for i, axis in enumerate("xyz"):
        vertex[axis] = mesh.positions[:, i]
    face = np.empty(mesh.triangle_count, dtype=[("vertex_indices", "i4", (3,))])
    face["vertex_indices"] = mesh.triangles
    PlyData(
        [PlyElement.describe(vertex, "vertex"), PlyElement.describe(face, "face")],
        comments=["made by test_model"],
    ).write(str(path))
    return path


@pytest.fixture(autouse=True)
def isolated_cache(tmp_path, monkeypatch):
    """No test touches the real user cache: XDG_CACHE_HOME is a temp dir, no override by default."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv(model.ENV_CACHE_DIR, raising=False)
    return tmp_path / "xdg" / "parrender"


@pytest.fixture
def ply(tmp_path) -> Path:
    d = tmp_path / "models"
    d.mkdir()
    return write_ply(d / "ball.ply")


def assert_same_tree(a, b) -> None:
    for name, x in a.array_items():
        assert np.array_equal(x, getattr(b, name)), name
    assert a.normalization == b.normalization and a.params == b.params


def test_ply_miss_then_hit_in_the_user_cache(ply, isolated_cache):
    with warnings.catch_warnings():
        warnings.simplefilter("error", CacheWarning)
        first = load_model(ply)
        second = load_model(str(ply))
    assert first.cache_path == cache_path_for(ply) == second.cache_path
    assert first.cache_path.parent == isolated_cache and sorted(p.name for p in ply.parent.iterdir()) == [
        "ball.ply"
    ]
    assert not first.cache_hit and second.cache_hit
    assert set(first.timings) == set(second.timings) == set(model.TIMING_KEYS)
    assert all(first.timings[k] > 0 for k in model.TIMING_KEYS)
    assert second.timings["build_s"] == second.timings["read_s"] == 0.0 < second.timings["cache_load_s"]
    for m in (first, second):
        assert m.name == "ball" and m.source == str(ply)
        assert m.source_triangles == m.tree.triangle_count
        assert m.source_vertices > 0 and "made by test_model" in m.comments
        assert m.content_hash is not None and m.content_hash.startswith("sha256:")
        assert isinstance(m.tree.positions, np.memmap)  # even a fresh build is served from the file
    assert first.content_hash == second.content_hash == model.hash_file(ply)
    assert first.cache_file_id == second.cache_file_id == cache.file_id(first.cache_path.stat())
    load_tree(second.cache_path, cache.Expect(file_id=second.cache_file_id))  # what a worker does
    assert_same_tree(first.tree, second.tree)
    nocache = load_model(ply, cache=False)
    assert nocache.cache_path is None and not nocache.cache_hit
    assert_same_tree(nocache.tree, second.tree)


def test_synth_and_default_go_to_user_cache(isolated_cache):
    m = load_model(SPEC)
    assert m.cache_path.parent == isolated_cache and not m.cache_hit
    again = load_model(SPEC)
    assert again.cache_hit and again.name == m.name and again.source_triangles == m.source_triangles
    assert again.verified == "header"  # this process wrote it: recorded as verified
    assert m.content_hash is None
    assert cache_path_for(None) == cache_path_for("default") != cache_path_for(SPEC)
    assert cache_path_for(None).parent == isolated_cache


def test_env_and_argument_override(ply, tmp_path, monkeypatch):
    env_dir = tmp_path / "env"
    monkeypatch.setenv(model.ENV_CACHE_DIR, str(env_dir))
    m = load_model(ply)
    assert m.cache_path.parent == env_dir and not (ply.parent / "ball.ply.prcache").exists()
    arg_dir = tmp_path / "arg"
    m2 = load_model(ply, cache_dir=arg_dir)
    assert m2.cache_path.parent == arg_dir and not m2.cache_hit
    assert load_model(ply, cache_dir=arg_dir).cache_hit


def test_read_only_model_dir_uses_user_cache(ply, isolated_cache):
    ply.parent.chmod(0o555)
    try:
        m = load_model(ply)
        assert m.cache_path.parent == isolated_cache
        assert sorted(p.name for p in ply.parent.iterdir()) == ["ball.ply"]
        assert load_model(ply).cache_hit
    finally:
        ply.parent.chmod(0o755)


@pytest.mark.skipif(not (SHARED / "bunny_res4.ply").exists(), reason="shared models absent")
def test_shared_models_cache_in_user_dir(isolated_cache):
    before = sorted(p.name for p in SHARED.iterdir())
    m = load_model(SHARED / "bunny_res4.ply")
    assert m.cache_path.parent == isolated_cache
    assert m.source_triangles == 948 and m.tree.triangle_count == 948
    assert load_model(SHARED / "bunny_res4.ply").cache_hit
    assert sorted(p.name for p in SHARED.iterdir()) == before


def test_params_are_part_of_the_key(ply):
    small = BuildParams(max_leaf_triangles=100)
    a = load_model(ply)
    with warnings.catch_warnings():
        warnings.simplefilter("error", CacheWarning)
        b = load_model(ply, params=small)
    assert not b.cache_hit and b.cache_path != a.cache_path and b.tree.params == small
    assert b.tree.leaf_count > a.tree.leaf_count
    assert load_model(ply, params=small).cache_hit and load_model(ply).cache_hit
    # A file under the wrong key (e.g. copied) is caught by the header's params.
    shutil.copy(a.cache_path, b.cache_path)
    with pytest.warns(CacheWarning, match="stale.*param mismatch"):
        c = load_model(ply, params=small)
    assert not c.cache_hit and c.tree.params == small
    assert load_model(ply, params=small).cache_hit


def test_touch_keeps_cache_under_hash_rebuilds_under_stat(ply):
    load_model(ply)
    st = ply.stat()
    os.utime(ply, ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000_000))
    with warnings.catch_warnings():
        warnings.simplefilter("error", CacheWarning)
        assert load_model(ply).cache_hit  # same bytes: still valid
    with pytest.warns(CacheWarning, match="stale.*source mismatch.*mtime_ns"):
        m = load_model(ply, source_check="stat")
    assert not m.cache_hit
    assert load_model(ply, source_check="stat").cache_hit


def test_same_size_content_change_detected(ply):
    first = load_model(ply)
    st = ply.stat()
    data = bytearray(ply.read_bytes())
    data[data.index(b"end_header\n") + len(b"end_header\n")] ^= 0x01  # lowest mantissa bit of vertex 0's x
    ply.write_bytes(bytes(data))
    os.utime(ply, ns=(st.st_atime_ns, st.st_mtime_ns))  # even with the old mtime restored
    assert ply.stat().st_size == st.st_size and ply.stat().st_mtime_ns == st.st_mtime_ns
    with warnings.catch_warnings():
        warnings.simplefilter("error", CacheWarning)
        m = load_model(ply)  # other content, so another cache (keyed by content): a plain miss
    assert not m.cache_hit and m.content_hash != first.content_hash and m.cache_path != first.cache_path
    assert load_model(ply).cache_hit


def test_older_format_version_rebuilds(ply):
    m = load_model(ply)
    with open(m.cache_path, "r+b") as f:
        f.seek(8)
        f.write(struct.pack("<I", cache.FORMAT_VERSION - 1))  # format 0 never existed: still "older"
    with pytest.warns(CacheWarning, match="stale.*version mismatch"):
        assert not load_model(ply).cache_hit
    assert load_model(ply).cache_hit


def test_other_producer_rebuilds(ply, monkeypatch):
    load_model(ply)
    monkeypatch.setattr(cache.format, "_fingerprint", "new")  # as if the code had changed
    with pytest.warns(CacheWarning, match="stale.*producer mismatch"):
        assert not load_model(ply).cache_hit
    assert load_model(ply).cache_hit


def _flip_in_array(path: Path, name: str) -> None:
    header = read_header(path)
    e = next(e for e in header.arrays if e.name == name)
    with open(path, "r+b") as f:
        f.seek(header.data_start + e.offset + e.nbytes // 3)
        b = f.read(1)
        f.seek(-1, os.SEEK_CUR)
        f.write(bytes([b[0] ^ 0x40]))


@pytest.mark.parametrize("verify", ["auto", "full"])
def test_flipped_byte_rebuilds(ply, verify):
    m = load_model(ply)
    assert load_model(ply).verified == "header"  # recorded as verified
    _flip_in_array(m.cache_path, "positions")
    # The edit changed mtime/ctime, so "auto" no longer trusts its record and verifies fully.
    with pytest.warns(CacheWarning, match="corrupt.*checksum mismatch at array positions"):
        rebuilt = load_model(ply, verify=verify)
    assert not rebuilt.cache_hit
    load_tree(rebuilt.cache_path, verify="full")
    assert load_model(ply).cache_hit


def test_unrecorded_cache_is_verified_once(ply, isolated_cache):
    m = load_model(ply)
    shutil.rmtree(isolated_cache / "verified")  # e.g. a cache copied from elsewhere
    assert load_model(ply).verified == "full"
    assert load_model(ply).verified == "header"
    assert load_model(ply, verify="full").verified == "full"
    assert m.cache_path.exists()


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty"])
def test_truncated_or_garbage_cache_rebuilds(ply, damage):
    m = load_model(ply)
    raw = m.cache_path.read_bytes()
    m.cache_path.write_bytes(
        {"truncate": raw[: len(raw) - 100], "garbage": os.urandom(4096), "empty": b""}[damage]
    )
    with pytest.warns(CacheWarning, match="corrupt"):
        assert not load_model(ply, verify="header").cache_hit
    assert load_model(ply, verify="header").cache_hit


def test_failed_write_leaves_no_temp_and_still_returns(ply, monkeypatch):
    monkeypatch.setattr(
        fileio.os, "fsync", lambda fd: (_ for _ in ()).throw(OSError("injected fsync failure"))
    )
    with pytest.warns(CacheWarning, match="cannot write"):
        m = load_model(ply, cache_dir=ply.parent)
    assert m.cache_path is None and m.tree.triangle_count > 0
    assert [p.name for p in ply.parent.iterdir() if p.name != "ball.ply"] == []


def _build_in_child(spec: str, cache_dir: str, start) -> None:
    start.wait()
    m = load_model(spec, cache_dir=cache_dir)
    load_tree(m.cache_path, verify="full")


def test_concurrent_builders_spawn(tmp_path, monkeypatch):
    ctx = mp.get_context("spawn")
    start = ctx.Event()
    procs = [ctx.Process(target=_build_in_child, args=(SPEC, str(tmp_path / "c"), start)) for _ in range(2)]
    for p in procs:
        p.start()
    start.set()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    files = sorted(p.name for p in (tmp_path / "c").iterdir())
    assert files == [cache_path_for(SPEC, cache_dir=tmp_path / "c").name, "verified"]
    # The children fingerprinted the code files as they are now; so must we, in case someone
    # edited one since this process first did (see cache.format.producer_info).
    monkeypatch.setattr(cache.format, "_fingerprint", None)
    m = load_model(SPEC, cache_dir=tmp_path / "c", verify="full")
    assert m.cache_hit
    assert_same_tree(m.tree, load_model(SPEC, cache=False).tree)


def test_bad_arguments(ply, tmp_path):
    with pytest.raises(ValueError):
        load_model(ply, verify="sometimes")
    with pytest.raises(ValueError):
        load_model(ply, source_check="vibes")
    with pytest.raises(FileNotFoundError):
        load_model(tmp_path / "missing.ply")


def test_files_without_triangles_are_refused_naming_what_they_hold(tmp_path):
    from parrender.mesh.model import load_model

    cloud = tmp_path / "cloud.ply"
    cloud.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n"
    )
    with pytest.raises(
        ValueError, match=r"cloud\.ply: 3 vertices and no triangles to draw \(elements: vertex \(3\)\)"
    ):
        load_model(cloud, cache=False)
    # a Stanford range scan: a range_grid element and no faces (the element is named, not dropped silently)
    scan = tmp_path / "scan.ply"
    scan.write_text(
        "ply\nformat ascii 1.0\nobj_info num_cols 2\nobj_info num_rows 2\nelement vertex 3\n"
        "property float x\nproperty float y\nproperty float z\nelement range_grid 4\n"
        "property list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n1 0\n1 1\n1 2\n0\n"
    )
    with pytest.raises(
        ValueError, match=r"scan\.ply: 3 vertices .* \(elements: vertex \(3\), range_grid \(4\)\)"
    ):
        load_model(scan, cache=False)
