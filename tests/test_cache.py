"""Tests for the binary kd-tree cache (parrender.mesh.cache)."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import struct
import sys
import time
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from faulty_io import FailingFile

from parrender import fileio
from parrender.mesh import cache
from parrender.mesh.cache import CacheError, Expect, load_tree, open_cache, read_header, save_tree
from parrender.mesh.tree import BuildParams, KdTree, Normalization


def make_tree(
    colors: bool = True,
    seed: int = 0,
    params: BuildParams = BuildParams(),
    scale: int = 1,
    leaf_vertices: tuple[int, int] = (4, 3),
    leaf_triangles: tuple[int, int] = (2, 1),
) -> KdTree:
    """A valid 3-node tree (root + 2 leaves); ``scale`` multiplies the geometry of every leaf.

    The cache validates the tables on load, so leaves must stay within 65535 vertices: use
    :func:`make_wide_tree` for big geometry.
    """
    rng = np.random.default_rng(seed)
    f32 = np.float32
    lo = rng.random((3, 3)).astype(f32)
    hi = lo + 1
    nv = np.array(leaf_vertices) * scale
    nt = np.array(leaf_triangles) * scale
    vstart = np.array([0, nv[0]], np.int64)
    istart = np.array([0, 3 * nt[0]], np.int64)
    local = [rng.integers(0, min(nv[leaf], 65536), 3 * nt[leaf]).astype(np.uint16) for leaf in (0, 1)]
    return KdTree(
        node_lo=lo, node_hi=hi, node_center=(lo + hi) / 2, node_radius=rng.random(3).astype(f32),
        node_range=np.array([[0, 1], [0, 2 / 3], [2 / 3, 1]], np.float64),
        node_left=np.array([1, -1, -1], np.int32), node_right=np.array([2, -1, -1], np.int32),
        node_end=np.array([3, 2, 3], np.int32), node_leaf_start=np.array([0, 0, 1], np.int32),
        node_leaf_end=np.array([2, 1, 2], np.int32), leaf_node=np.array([1, 2], np.int32),
        leaf_vertex_start=vstart, leaf_vertex_count=nv.astype(np.int32),
        leaf_index_start=istart, leaf_index_count=(3 * nt).astype(np.int32),
        positions=rng.random((nv.sum(), 3)).astype(f32), normals=rng.random((nv.sum(), 3)).astype(f32),
        colors=rng.integers(0, 256, (nv.sum(), 4)).astype(np.uint8) if colors else None,
        indices=np.concatenate(local), triangle_ids=rng.permutation(nt.sum()).astype(np.int32),
        normalization=Normalization(center=(0.1, 1e7 + 0.3, -2.5), scale=1 / 3), params=params,
    )  # fmt: skip


def make_wide_tree(
    leaf_vertices: list[int], leaf_triangles: list[int], seed: int = 0, colors: bool = True
) -> KdTree:
    """A valid balanced tree over the given leaves (preorder, halving the leaf list at every node)."""
    rng = np.random.default_rng(seed)
    nv, nt = np.asarray(leaf_vertices, np.int64), np.asarray(leaf_triangles, np.int64)
    n_leaves = len(nv)
    tri_edges = np.concatenate([[0], np.cumsum(nt)]) / nt.sum()
    left, right, end, lstart, lend, rng_lo, rng_hi, leaf_node = [], [], [], [], [], [], [], [0] * n_leaves

    def build(a: int, b: int) -> int:
        node = len(left)
        for column in (left, right, end, lstart, lend, rng_lo, rng_hi):
            column.append(-1)
        lstart[node], lend[node], rng_lo[node], rng_hi[node] = a, b, tri_edges[a], tri_edges[b]
        if b - a == 1:
            leaf_node[a] = node
        else:
            m = (a + b) // 2
            left[node], right[node] = build(a, m), build(m, b)
        end[node] = len(left)
        return node

    build(0, n_leaves)
    n = len(left)
    i32 = lambda v: np.asarray(v, np.int32)
    lo = rng.random((n, 3)).astype(np.float32)
    v_total, t_total = int(nv.sum()), int(nt.sum())
    # leaf-local indices below each leaf's vertex count
    indices = (rng.random(3 * t_total) * np.repeat(nv, 3 * nt)).astype(np.uint16)
    return KdTree(
        node_lo=lo, node_hi=lo + 1, node_center=lo + 0.5, node_radius=np.ones(n, np.float32),
        node_range=np.stack([rng_lo, rng_hi], axis=1).astype(np.float64), node_left=i32(left), node_right=i32(right),
        node_end=i32(end), node_leaf_start=i32(lstart), node_leaf_end=i32(lend), leaf_node=i32(leaf_node),
        leaf_vertex_start=np.concatenate([[0], np.cumsum(nv)[:-1]]).astype(np.int64), leaf_vertex_count=i32(nv),
        leaf_index_start=np.concatenate([[0], np.cumsum(3 * nt)[:-1]]).astype(np.int64), leaf_index_count=i32(3 * nt),
        positions=rng.random((v_total, 3), np.float32), normals=rng.random((v_total, 3), np.float32),
        colors=rng.integers(0, 256, (v_total, 4), np.uint8) if colors else None,
        indices=indices, triangle_ids=rng.permutation(t_total).astype(np.int32),
        normalization=Normalization(center=(0.0, 0.0, 0.0), scale=1.0), params=BuildParams(),
    )  # fmt: skip


SOURCE = {"kind": "test", "spec": "unit", "comments": ["héllo"]}


def assert_same(a: KdTree, b: KdTree) -> None:
    """Every array equal in dtype, shape and value; metadata equal."""
    assert [n for n, _ in a.array_items()] == [n for n, _ in b.array_items()]
    for name, x in a.array_items():
        y = getattr(b, name)
        assert y.dtype == x.dtype and y.shape == x.shape, name
        assert np.array_equal(x, y), name
    assert a.normalization == b.normalization
    assert a.params == b.params


@pytest.fixture
def saved(tmp_path: Path) -> tuple[Path, KdTree]:
    tree = make_tree()
    path = tmp_path / "t.prcache"
    save_tree(path, tree, SOURCE)
    return path, tree


@pytest.mark.parametrize("colors", [True, False])
@pytest.mark.parametrize("verify", ["full", "header"])
def test_roundtrip(tmp_path, colors, verify):
    tree = make_tree(colors=colors, params=BuildParams(max_leaf_triangles=7, axis_rule="rotate", min_depth=0))
    path = tmp_path / "t.prcache"
    size = save_tree(path, tree, SOURCE)
    assert size == path.stat().st_size
    loaded = open_cache(path, verify=verify)
    assert_same(tree, loaded.tree)
    assert loaded.tree.has_colors == colors
    assert loaded.header.source == SOURCE
    assert loaded.header.producer == cache.producer_info()
    assert loaded.verified == verify


def test_memmap_zero_copy(saved):
    path, _ = saved
    tree = load_tree(path)
    bases = set()
    for name, a in tree.array_items():
        assert isinstance(a, np.memmap), name
        assert not a.flags.owndata and not a.flags.writeable, name
        assert a.ctypes.data % cache.ALIGN == 0 or a.nbytes == 0, name  # 64-byte aligned in memory too
        base = a
        while isinstance(base.base, np.ndarray):
            base = base.base
        bases.add(id(base))
    assert len(bases) == 1  # all arrays are views of one mapping of the file


def test_layout(saved):
    path, tree = saved
    raw = path.read_bytes()
    magic, version, hcrc, hlen = struct.unpack_from("<8sIIQ", raw)
    assert magic == b"PRKDTREE" and version == cache.FORMAT_VERSION
    header = json.loads(raw[24 : 24 + hlen])
    assert zlib.crc32(raw[24 : 24 + hlen]) == hcrc
    assert header["params"] == {
        "max_leaf_triangles": 21845,
        "axis_rule": "longest",
        "min_depth": 3,
        "lod": True,
    }
    data_start = (24 + hlen + 63) // 64 * 64
    for e in header["arrays"]:
        assert e["dtype"][0] in "<|"
        assert (data_start + e["offset"]) % 64 == 0
        a = getattr(tree, e["name"])
        chunk = raw[data_start + e["offset"] : data_start + e["offset"] + e["nbytes"]]
        assert chunk == a.astype(a.dtype.newbyteorder("<")).tobytes()
        assert zlib.crc32(chunk) == e["crc32"]
    assert len(raw) == data_start + header["data_size"]


def test_big_endian_input_is_stored_little_endian(tmp_path):
    tree = make_tree()
    be = replace(tree, positions=tree.positions.astype(">f4"), triangle_ids=tree.triangle_ids.astype(">i4"))
    save_tree(tmp_path / "t.prcache", be, SOURCE)
    loaded = load_tree(tmp_path / "t.prcache", verify="full")
    assert loaded.positions.dtype.str == "<f4" and loaded.triangle_ids.dtype.str == "<i4"
    assert_same(tree, loaded)


def _flip(path: Path, offset: int) -> None:
    with open(path, "r+b") as f:
        f.seek(offset)
        byte = f.read(1)
        f.seek(offset)
        f.write(bytes([byte[0] ^ 0x10]))


@pytest.mark.parametrize("name", ["node_lo", "node_range", "positions", "colors", "indices", "triangle_ids"])
def test_flipped_array_byte(saved, name):
    path, _ = saved
    header = read_header(path)
    entry = next(e for e in header.arrays if e.name == name)
    _flip(path, header.data_start + entry.offset + entry.nbytes // 2)
    with pytest.raises(CacheError, match=f"checksum mismatch at array {name}") as info:
        load_tree(path, verify="full")
    assert not info.value.stale and info.value.path == path
    if name == "indices":
        # the flip pushes an index past its leaf's vertices: content validation sees that without checksums
        with pytest.raises(CacheError, match="invalid array indices"):
            load_tree(path, verify="header")
    else:
        load_tree(path, verify="header")  # by design: header mode computes no checksums
    # a load pinned to a file id (a DB worker's) checks only the node and leaf tables
    load_tree(path, Expect(producer=False, file_id=cache.file_id(path.stat())), verify="header")


def test_flipped_header_byte(saved):
    path, _ = saved
    _flip(path, 24 + 10)
    for verify in ("header", "full"):
        with pytest.raises(CacheError, match="checksum mismatch at header"):
            load_tree(path, verify=verify)


def test_truncation_detected_in_header_mode(saved):
    path, _ = saved
    raw = path.read_bytes()
    for length in (0, 5, 23, 40, len(raw) // 2, len(raw) - 1):
        path.write_bytes(raw[:length])
        with pytest.raises(CacheError) as info:
            load_tree(path, verify="header")
        assert info.value.reason in ("truncated", "bad magic") and not info.value.stale, length
    path.write_bytes(raw + b"\0")
    with pytest.raises(CacheError, match="size mismatch"):
        load_tree(path, verify="header")


@pytest.mark.parametrize("content", [b"", b"garbage" * 100, b"ply\nformat ascii 1.0\n", os.urandom(5000)])
def test_garbage(tmp_path, content):
    path = tmp_path / "g.prcache"
    path.write_bytes(content)
    with pytest.raises(CacheError) as info:
        load_tree(path)
    assert info.value.reason in ("bad magic", "truncated")


def _rewrite_header(path: Path, edit) -> None:
    """Replace the header JSON (with a valid crc) while keeping the data where it is."""
    raw = path.read_bytes()
    _, version, _, hlen = struct.unpack_from("<8sIIQ", raw)
    new = edit(json.loads(raw[24 : 24 + hlen]))
    hbytes = new if isinstance(new, bytes) else json.dumps(new, separators=(",", ":")).encode()
    data_start = (24 + hlen + 63) // 64 * 64
    assert len(hbytes) <= data_start - 24, "edited header must still fit"
    hbytes = hbytes.ljust(data_start - 24, b" ")  # trailing whitespace is valid JSON; keeps the data offset
    prefix = struct.pack("<8sIIQ", b"PRKDTREE", version, zlib.crc32(hbytes), len(hbytes))
    path.write_bytes(prefix + hbytes + raw[data_start:])


def test_header_json_invalid(saved):
    path, _ = saved
    _rewrite_header(path, lambda h: b"{not json")
    with pytest.raises(CacheError, match="header JSON invalid"):
        load_tree(path)


@pytest.mark.parametrize(
    "edit",
    [
        lambda h: {
            **h,
            "arrays": [{**e, "dtype": "|O"} if e["name"] == "positions" else e for e in h["arrays"]],
        },
        lambda h: {
            **h,
            "arrays": [{**e, "shape": [99, 3]} if e["name"] == "positions" else e for e in h["arrays"]],
        },
        lambda h: {**h, "arrays": [{**e, "offset": 8} if e["name"] == "normals" else e for e in h["arrays"]]},
        lambda h: {**h, "arrays": [e for e in h["arrays"] if e["name"] != "indices"]},
        lambda h: {
            **h,
            "arrays": [{**e, "name": "evil"} if e["name"] == "node_lo" else e for e in h["arrays"]],
        },
        lambda h: {
            **h,
            "arrays": [{**e, "name": "node_lo"} if e["name"] == "node_hi" else e for e in h["arrays"]],
        },
        lambda h: {k: v for k, v in h.items() if k != "params"},
        lambda h: {**h, "params": {"max_leaf_triangles": 0, "axis_rule": "longest", "min_depth": 3}},
        lambda h: [1, 2, 3],
    ],
)
def test_header_semantics_invalid(saved, edit):
    path, _ = saved
    _rewrite_header(path, edit)
    with pytest.raises(CacheError, match="header JSON invalid"):
        load_tree(path)


def test_version_mismatch_is_stale(saved):
    path, _ = saved
    with open(path, "r+b") as f:
        f.seek(8)
        f.write(struct.pack("<I", cache.FORMAT_VERSION - 1 if cache.FORMAT_VERSION > 1 else 999))
    with pytest.raises(CacheError, match="version mismatch") as info:
        load_tree(path)
    assert info.value.stale


def test_expect(saved, monkeypatch):
    path, _ = saved
    load_tree(path, Expect(params=BuildParams(), source={"kind": "test", "spec": "unit"}))
    with pytest.raises(CacheError, match="param mismatch") as info:
        load_tree(path, Expect(params=BuildParams(max_leaf_triangles=100)))
    assert info.value.stale
    with pytest.raises(CacheError, match="source mismatch.*spec") as info:
        load_tree(path, Expect(source={"spec": "other"}))
    assert info.value.stale
    monkeypatch.setattr(cache.format, "_fingerprint", "old")  # as if other code wrote the file
    with pytest.raises(CacheError, match="producer mismatch") as info:
        load_tree(path, Expect())
    assert info.value.stale
    load_tree(path, Expect(producer=False))


def test_file_id_pins_one_version(saved):
    path, tree = saved
    pinned = cache.file_id(open_cache(path).stat)
    load_tree(path, Expect(file_id=pinned, producer=False))
    save_tree(path, tree, SOURCE)  # same content, rebuilt by someone else: a new file
    with pytest.raises(CacheError, match="file replaced") as info:
        load_tree(path, Expect(file_id=pinned, producer=False))
    assert info.value.stale


def test_missing(tmp_path):
    with pytest.raises(CacheError, match="missing") as info:
        load_tree(tmp_path / "nope.prcache")
    assert info.value.reason == "missing"


def _leftovers(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if p.name.endswith(".tmp"))


def test_atomic_success_leaves_no_temp(tmp_path):
    save_tree(tmp_path / "a.prcache", make_tree(), SOURCE)
    save_tree(tmp_path / "a.prcache", make_tree(seed=1), SOURCE)  # overwrite
    assert _leftovers(tmp_path) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.prcache"]
    assert_same(make_tree(seed=1), load_tree(tmp_path / "a.prcache", verify="full"))
    assert (tmp_path / "a.prcache").stat().st_mode & 0o044  # readable by others, unlike mkstemp's 0600


@pytest.mark.parametrize("where", ["write", "fsync", "replace", "interrupt"])
def test_atomic_failure_keeps_old_cache(tmp_path, monkeypatch, where):
    path = tmp_path / "a.prcache"
    save_tree(path, make_tree(), SOURCE)
    before = path.read_bytes()
    exc: type[BaseException] = KeyboardInterrupt if where == "interrupt" else OSError
    if where in ("write", "interrupt"):
        real_fdopen = os.fdopen
        monkeypatch.setattr(
            fileio.os, "fdopen", lambda fd, *a, **k: FailingFile(real_fdopen(fd, *a, **k), 8, exc)
        )
    elif where == "fsync":
        monkeypatch.setattr(
            fileio.os, "fsync", lambda fd: (_ for _ in ()).throw(OSError("injected fsync failure"))
        )
    else:
        monkeypatch.setattr(
            fileio.os, "replace", lambda a, b: (_ for _ in ()).throw(OSError("injected replace"))
        )
    with pytest.raises(exc, match="injected"):
        save_tree(path, make_tree(seed=5), SOURCE)
    monkeypatch.undo()
    assert _leftovers(tmp_path) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.prcache"]
    assert path.read_bytes() == before
    load_tree(path, verify="full")


def test_abandoned_temp_files_are_cleaned(tmp_path):
    old = tmp_path / ".a.prcache.x1y2.tmp"  # left by a writer killed with SIGKILL
    young = tmp_path / ".a.prcache.z3w4.tmp"  # a writer still at work
    other = tmp_path / ".b.prcache.q5r6.tmp"
    for p in (old, young, other):
        p.write_bytes(b"partial")
    os.utime(old, (1, 1))
    os.utime(other, (1, 1))
    save_tree(tmp_path / "a.prcache", make_tree(), SOURCE)
    assert not old.exists() and young.exists() and other.exists()


def _writer(path: str, seed: int, rounds: int, start) -> None:
    start.wait()
    for i in range(rounds):
        # Different sizes per writer, so a torn mix of two files could not pass the size check.
        save_tree(path, make_tree(seed=seed + i, scale=1 + seed % 2), {"kind": "test", "writer": seed})


def test_concurrent_writers_spawn(tmp_path):
    path = tmp_path / "c.prcache"
    ctx = mp.get_context("spawn")
    start = ctx.Event()
    procs = [ctx.Process(target=_writer, args=(str(path), seed, 25, start)) for seed in (0, 1)]
    for p in procs:
        p.start()
    start.set()
    while any(p.is_alive() for p in procs):
        # A reader racing the writers must only ever see complete files (or none yet).
        try:
            loaded = open_cache(path, verify="full")
        except CacheError as e:
            assert e.reason == "missing", e
            continue
        writer = loaded.header.source["writer"]
        assert loaded.tree.vertex_count == 7 * (1 + writer % 2)
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    loaded = open_cache(path, verify="full")
    assert loaded.header.source["writer"] in (0, 1)
    assert _leftovers(tmp_path) == []


def _rss_of_mapping(path: Path) -> int:
    """Resident bytes of this process's mappings of ``path`` (Linux /proc/self/smaps)."""
    total, inside = 0, False
    target = str(path.resolve())
    with open("/proc/self/smaps") as f:
        for line in f:
            first = line.split(maxsplit=1)[0]
            if "-" in first and not first.endswith(":"):
                inside = line.rstrip("\n").endswith(target)
            elif inside and first == "Rss:":
                total += int(line.split()[1]) * 1024
    return total


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="needs /proc/self/smaps")
def test_worker_pages_in_only_its_share(tmp_path):
    # Leaves 25..27 are a DB worker's share: ~5 MB of a ~63 MB file.
    tree = make_wide_tree([60_000] * 25 + [50_000] * 3, [60_000] * 25 + [50_000] * 3)
    path = tmp_path / "big.prcache"
    save_tree(path, tree, SOURCE)
    del tree
    t = time.perf_counter()
    # as a worker loads: pinned to the file the master opened (and fully validated), so tables only
    loaded = load_tree(path, Expect(producer=False, file_id=cache.file_id(path.stat())), verify="header")
    assert time.perf_counter() - t < 0.05  # size-independent: ~0.6 ms measured, generous for busy CI
    # loading read only the node and leaf tables (5 KB at the file's start): the kernel maps one
    # fault-around window (64 KiB) or one large folio around them, far below any geometry array
    assert _rss_of_mapping(path) <= 2 * 1024 * 1024
    share = cache.leaf_range_views(loaded, 25, 28)
    assert share["vertex_base"] == 1_500_000 and share["positions"].shape == (150_000, 3)
    geometry = ("positions", "normals", "colors", "indices", "triangle_ids")
    for key in geometry:
        np.asarray(share[key]).sum(dtype=np.float64)  # read every byte of the share
    share_bytes = sum(share[k].nbytes for k in geometry)
    rss = _rss_of_mapping(path)
    # The kernel maps whole page-cache folios (up to 2 MiB on ext4 with large folios) around each
    # fault, so allow a few MiB of slack per array edge; still far below the file.
    assert share_bytes <= rss < share_bytes + len(geometry) * 4 * 1024 * 1024, (rss, share_bytes)
    assert rss < 0.5 * path.stat().st_size


def test_leaf_range_views_small(saved):
    path, tree = saved
    loaded = load_tree(path)
    whole = cache.leaf_range_views(loaded, 0, 2)
    assert np.array_equal(whole["positions"], tree.positions) and np.array_equal(
        whole["indices"], tree.indices
    )
    second = cache.leaf_range_views(loaded, 1, 2)
    assert second["index_base"] == 6 and np.array_equal(second["triangle_ids"], tree.triangle_ids[2:])
    assert cache.leaf_range_views(loaded, 1, 1)["positions"].shape == (0, 3)
    with pytest.raises(ValueError):
        cache.leaf_range_views(loaded, 1, 3)


def test_fingerprint_covers_every_module_that_shapes_a_tree():
    mesh = Path(cache.__file__).resolve().parent.parent
    for name in cache.format._FINGERPRINT_SOURCES:
        assert (mesh / name).exists(), name  # a renamed module would silently drop out
    assert (mesh / "ply").is_dir() and len(list((mesh / "ply").glob("*.py"))) > 1
