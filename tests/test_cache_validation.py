"""Forged kd-tree caches: self-consistent files (valid checksums) whose content is out of bounds.

Every forgery here is written by ``save_tree`` (or has its header crc recomputed), so checksums
cannot catch it; the content validation in ``cache.open_cache`` must, for both verify modes, with
a message naming the array and the first bad entry. ``load_model`` must then rebuild a tree that
culls without error. Nothing here needs a GPU.
"""

from __future__ import annotations

import json
import struct
import warnings
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from parrender.mesh import cache
from parrender.mesh.cache import (
    CacheError,
    CacheWarning,
    Expect,
    load_tree,
    read_header,
    save_tree,
    validate_leaf_geometry,
    validate_tables,
)
from parrender.mesh.kdtree import build_kdtree_from_mesh
from parrender.mesh.model import load_model
from parrender.mesh.synth import parse_synth_spec
from parrender.mesh.tree import BuildParams, KdTree

PARAMS = BuildParams(max_leaf_triangles=64)
SPEC = "synth:sphere:3000"
SOURCE = {"kind": "test", "spec": "validation", "triangles": 0}  # "triangles" is filled in by the fixture


@pytest.fixture(scope="module")
def tree() -> KdTree:
    """A real tree with many leaves (~64), so that forgeries can hit inner nodes and middle leaves."""
    built = build_kdtree_from_mesh(parse_synth_spec(SPEC), PARAMS)
    assert built.leaf_count >= 32
    return built


def _source(tree: KdTree) -> dict:
    return {**SOURCE, "triangles": tree.triangle_count}


def _edit(tree: KdTree, name: str, edit) -> KdTree:
    """``tree`` with a writable copy of array ``name`` changed in place by ``edit(array, tree)``."""
    array = np.array(getattr(tree, name))
    edit(array, tree)
    return replace(tree, **{name: array})


def _inner(tree: KdTree, k: int = 0) -> int:
    return int(np.flatnonzero(np.asarray(tree.node_left) >= 0)[k])


def _set(index, value):
    """An edit setting ``array[index(tree)] = value(tree)``."""
    return lambda a, t: a.__setitem__(index(t), value(t))


# (array, edit, expected message): each edit leaves everything else of the tree valid
FORGERIES = {
    "index past its leaf's vertex count": (
        "indices",
        _set(lambda t: int(t.leaf_index_start[5]) + 7, lambda t: int(t.leaf_vertex_count[5])),
        r"invalid array indices \(index (\d+) at position \d+ exceeds leaf 5's \1 vertices\)",
    ),
    "index into the next leaf's vertices": (
        "indices",
        _set(lambda t: int(t.leaf_index_start[0]), lambda t: int(t.leaf_vertex_count[0]) + 3),
        r"invalid array indices \(index \d+ at position 0 exceeds leaf 0's",
    ),
    "index past every vertex (last leaf)": (
        "indices",
        _set(lambda t: -1, lambda t: 65535),
        r"invalid array indices \(index 65535 at position",
    ),
    "leaf_vertex_start past V": (
        "leaf_vertex_start",
        _set(lambda t: -1, lambda t: t.vertex_count + 10),
        r"invalid array leaf_vertex_start \(leaf \d+ starts at \d+, expected",
    ),
    "leaf_vertex_start not starting at 0": (
        "leaf_vertex_start",
        _set(lambda t: 0, lambda t: 1),
        r"invalid array leaf_vertex_start \(leaf 0 starts at 1",
    ),
    "leaf_index_start overlapping the previous leaf": (
        "leaf_index_start",
        _set(lambda t: 3, lambda t: int(t.leaf_index_start[3]) - 3),
        r"invalid array leaf_index_start \(leaf 3 ",
    ),
    "negative vertex count": (
        "leaf_vertex_count",
        _set(lambda t: 2, lambda t: -1),
        r"invalid array leaf_vertex_count \(leaf 2 has count -1: must be >= 0",
    ),
    "negative index count": (
        "leaf_index_count",
        _set(lambda t: 4, lambda t: -3),
        r"invalid array leaf_index_count \(leaf 4 has count -3",
    ),
    "index count not whole triangles": (
        "leaf_index_count",
        _set(lambda t: 4, lambda t: int(t.leaf_index_count[4]) - 1),
        r"invalid array leaf_index_count \(leaf 4 .* multiple of 3",
    ),
    "more than 65535 vertices in a leaf": (
        "leaf_vertex_count",
        _set(lambda t: 0, lambda t: 70000),
        r"invalid array leaf_vertex_count \(leaf 0 .*<= 65535",
    ),
    "leaf counts short of the arrays": (
        "leaf_vertex_count",
        _set(lambda t: -1, lambda t: int(t.leaf_vertex_count[-1]) - 1),
        r"invalid array leaf_vertex_count \(leaves hold \d+ vertex entries, the array has",
    ),
    "node_left out of range": (
        "node_left",
        _set(lambda t: 0, lambda t: t.node_count + 5),
        r"invalid array node_left \(node 0 has left child",
    ),
    "node_left backwards (cycle to the root)": (
        "node_left",
        _set(lambda t: _inner(t, 3), lambda t: 0),
        r"invalid array node_left \(node \d+ has left child 0",
    ),
    "node_right backwards (self loop)": (
        "node_right",
        _set(lambda t: 0, lambda t: 0),
        r"invalid array node_right \(node 0 has right child 0",
    ),
    "node_right shared with the left child (a DAG)": (
        "node_right",
        _set(lambda t: 0, lambda t: 1),
        r"invalid array node_right \(node 0 has right child 1",
    ),
    "node_right out of range": (
        "node_right",
        _set(lambda t: _inner(t, 2), lambda t: 2**31 - 1),
        r"invalid array node_right",
    ),
    "one child missing": (
        "node_right",
        _set(lambda t: _inner(t, 1), lambda t: -1),
        r"invalid array node_right \(node \d+ has children",
    ),
    "a leaf turned into an inner node": (
        "node_left",
        _set(lambda t: int(t.leaf_node[-1]), lambda t: int(t.leaf_node[-1]) + 1),
        r"invalid array node_",
    ),
    "node_end past n": (
        "node_end",
        _set(lambda t: 1, lambda t: t.node_count + 1),
        r"invalid array node_end \(node 1 has subtree end",
    ),
    "leaf_node naming an inner node": (
        "leaf_node",
        _set(lambda t: 3, lambda t: 0),
        r"invalid array leaf_node \(leaf 3 is node 0",
    ),
    "leaf_node out of range": (
        "leaf_node",
        _set(lambda t: 0, lambda t: -7),
        r"invalid array leaf_node \(leaf 0 is node -7",
    ),
    "node_leaf_start inconsistent with leaf_node": (
        "node_leaf_start",
        _set(lambda t: int(t.leaf_node[6]), lambda t: 7),
        r"invalid array node_leaf_start",
    ),
    "node_leaf_end past L": (
        "node_leaf_end",
        _set(lambda t: 0, lambda t: t.leaf_count + 1),
        r"invalid array node_leaf_end \(node 0 says",
    ),
    "NaN in node_lo": (
        "node_lo",
        _set(lambda t: (4, 1), lambda t: np.nan),
        r"invalid array node_lo \(non-finite value at node 4",
    ),
    "infinite node_hi": (
        "node_hi",
        _set(lambda t: (0, 2), lambda t: np.inf),
        r"invalid array node_hi \(non-finite value at node 0",
    ),
    "NaN node_center": (
        "node_center",
        _set(lambda t: (2, 0), lambda t: np.nan),
        r"invalid array node_center",
    ),
    "negative radius": (
        "node_radius",
        _set(lambda t: 3, lambda t: -1.0),
        r"invalid array node_radius \(negative radius -1.0 at node 3",
    ),
    "node_range beyond 1": (
        "node_range",
        _set(lambda t: (2, 1), lambda t: 1.5),
        r"invalid array node_range \(node 2 has range",
    ),
    "node_range reversed": (
        "node_range",
        _set(lambda t: 2, lambda t: [0.5, 0.25]),
        r"invalid array node_range \(node 2",
    ),
    "NaN node_range": (
        "node_range",
        _set(lambda t: (1, 0), lambda t: np.nan),
        r"invalid array node_range \(node 1",
    ),
    "leaf ranges out of order": (
        "node_range",
        _set(lambda t: int(t.leaf_node[2]), lambda t: [0.0, float(t.node_range[t.leaf_node[2], 1])]),
        r"invalid array node_range \(leaf 2 starts at 0.0, before leaf 1",
    ),
    "negative triangle id": (
        "triangle_ids",
        _set(lambda t: 17, lambda t: -1),
        r"invalid array triangle_ids \(id -1 at position 17 is ",
    ),
    "triangle id past the source": (
        "triangle_ids",
        _set(lambda t: -1, lambda t: t.triangle_count),
        r"invalid array triangle_ids \(id \d+ at position \d+ is outside \[0, \d+\)\)",
    ),
}
TABLE_ARRAYS = {
    "indices",
    "triangle_ids",
}  # checked by validate_leaf_geometry; everything else by validate_tables


def _forge(tmp_path: Path, tree: KdTree, forgery: str, source: dict | None = None) -> Path:
    name, edit, _ = FORGERIES[forgery]
    path = tmp_path / "forged.prcache"
    save_tree(path, _edit(tree, name, edit), _source(tree) if source is None else source)
    return path


def test_the_unforged_tree_is_valid(tree, tmp_path):
    validate_tables(tree)
    validate_leaf_geometry(tree, source_triangles=tree.triangle_count)
    path = tmp_path / "ok.prcache"
    save_tree(path, tree, _source(tree))
    for verify in ("header", "full"):
        load_tree(path, verify=verify)


@pytest.mark.parametrize("forgery", FORGERIES)
def test_forged_content_is_rejected(tree, tmp_path, forgery):
    path = _forge(tmp_path, tree, forgery)
    pattern = FORGERIES[forgery][2]
    for verify in ("header", "full"):
        with pytest.raises(CacheError, match=pattern) as info:
            load_tree(path, verify=verify)
        assert not info.value.stale and info.value.reason.startswith("invalid array "), info.value


@pytest.mark.parametrize("forgery", FORGERIES)
def test_pinned_load_checks_the_tables(tree, tmp_path, forgery):
    # How a DB worker loads (worker._start): pinned to the master's file id, header verification.
    # The tables are checked on every load; the O(triangles) pass ran in the master's unpinned open
    # of that very file, so a pinned load skips it and a worker pages in only its own share.
    path = _forge(tmp_path, tree, forgery)
    pinned = Expect(producer=False, file_id=cache.file_id(path.stat()))
    name, _, pattern = FORGERIES[forgery]
    if name in TABLE_ARRAYS:
        forged = load_tree(path, pinned, verify="header")
        with pytest.raises(CacheError, match=pattern):
            validate_leaf_geometry(forged, source_triangles=tree.triangle_count, path=path)
    else:
        with pytest.raises(CacheError, match=pattern):
            load_tree(path, pinned, verify="header")


def test_share_check_reads_only_its_share(tree, tmp_path):
    # a bad index in leaf 5 fails the shares holding leaf 5 and no other
    path = _forge(tmp_path, tree, "index past its leaf's vertex count")
    forged = load_tree(path, Expect(producer=False, file_id=cache.file_id(path.stat())))
    validate_leaf_geometry(forged, 0, 5)
    validate_leaf_geometry(forged, 6, forged.leaf_count)
    validate_leaf_geometry(forged, 5, 5)
    with pytest.raises(CacheError, match="exceeds leaf 5's"):
        validate_leaf_geometry(forged, 4, 6)
    with pytest.raises(ValueError):
        validate_leaf_geometry(forged, 3, forged.leaf_count + 1)


def test_unknown_source_size_still_rejects_negative_ids(tree, tmp_path):
    unknown = {"kind": "test"}
    path = _forge(tmp_path, tree, "triangle id past the source", source=unknown)
    load_tree(path)  # without the source's triangle count, any non-negative id is plausible
    path = _forge(tmp_path, tree, "negative triangle id", source=unknown)
    with pytest.raises(CacheError, match=r"id -1 at position 17 is negative"):
        load_tree(path)


def test_empty_tables_are_rejected(tree, tmp_path):
    empty = replace(tree, **{name: np.asarray(getattr(tree, name))[:0] for name in KdTree.ARRAY_FIELDS
                             if name.startswith(("node_", "leaf_"))})  # fmt: skip
    with pytest.raises(CacheError, match="invalid array node_left .*at least one"):
        validate_tables(empty)


# ------------------------------------------------------------------ forged headers (crc recomputed)


def _rewrite_header(path: Path, edit) -> None:
    """Replace the header JSON with ``edit(header)`` and a matching crc; the data stays where it is."""
    raw = path.read_bytes()
    hlen = struct.unpack_from("<Q", raw, 16)[0]
    data_start = (24 + hlen + 63) // 64 * 64
    hbytes = json.dumps(edit(json.loads(raw[24 : 24 + hlen])), separators=(",", ":")).encode()
    assert len(hbytes) <= data_start - 24
    hbytes = hbytes.ljust(data_start - 24, b" ")
    path.write_bytes(struct.pack("<8sIIQ", b"PRKDTREE", cache.FORMAT_VERSION, zlib.crc32(hbytes), len(hbytes))
                     + hbytes + raw[data_start:])  # fmt: skip


def _with(h: dict, name: str, **changes) -> dict:
    return {**h, "arrays": [{**e, **changes} if e["name"] == name else e for e in h["arrays"]]}


def _entry(h: dict, name: str) -> dict:
    return next(e for e in h["arrays"] if e["name"] == name)


HEADER_FORGERIES = {
    "offset past the file end": (
        lambda h: _with(h, "normals", offset=h["data_size"] + 64),
        "offset .* out of range",
    ),
    "offset not aligned": (
        lambda h: _with(h, "normals", offset=_entry(h, "normals")["offset"] + 4),
        "out of range",
    ),
    "arrays overlapping": (
        lambda h: _with(h, "normals", offset=_entry(h, "positions")["offset"]),
        "array normals at offset \\d+ overlaps array positions",
    ),
    "indices aliased onto the positions' tail": (
        lambda h: _with(h, "indices", offset=_entry(h, "normals")["offset"] - 64),
        "overlaps array positions",
    ),
    "float offset": (
        lambda h: _with(h, "normals", offset=float(_entry(h, "normals")["offset"])),
        "offset: expected an integer",
    ),
    "string shape": (
        lambda h: _with(h, "node_radius", shape=[str(_entry(h, "node_radius")["shape"][0])]),
        "shape: expected an integer",
    ),
    "boolean data size": (lambda h: {**h, "data_size": True}, "data_size: expected an integer"),
    "nbytes larger than the shape": (
        lambda h: _with(h, "triangle_ids", nbytes=_entry(h, "triangle_ids")["nbytes"] + 4),
        "does not match",
    ),
}


@pytest.mark.parametrize("forgery", HEADER_FORGERIES)
def test_forged_header_layout_is_rejected(tree, tmp_path, forgery):
    path = tmp_path / "forged.prcache"
    save_tree(path, tree, _source(tree))
    edit, pattern = HEADER_FORGERIES[forgery]
    _rewrite_header(path, edit)
    for verify in ("header", "full"):
        with pytest.raises(CacheError, match=pattern) as info:
            load_tree(path, verify=verify)
        assert info.value.reason == "header JSON invalid"


# ------------------------------------------------------------------ through load_model: rebuilt, never trusted

LOAD_MODEL_FORGERIES = ["index past every vertex (last leaf)", "leaf_vertex_start past V",
                        "node_left backwards (cycle to the root)", "node_right shared with the left child (a DAG)",
                        "negative vertex count", "NaN in node_lo", "leaf_node out of range"]  # fmt: skip


@pytest.fixture(scope="module")
def reference() -> KdTree:
    return load_model(SPEC, PARAMS, cache=False).tree


def _same_tree(a: KdTree, b: KdTree) -> bool:
    return all(np.array_equal(x, getattr(b, name)) for name, x in a.array_items())


def _cullable(tree: KdTree) -> None:
    """What a frame does with the node tables: numba culling over every node, then the DB shares."""
    from parrender.render.culling import cull

    result = cull(tree, np.eye(4), frustum_cull=False)
    assert result.leaf_count == tree.leaf_count
    assert cull(tree, np.eye(4), db_range=(0.25, 0.75)).leaf_count > 0


@pytest.mark.parametrize("verify", ["auto", "header"])
@pytest.mark.parametrize("forgery", LOAD_MODEL_FORGERIES)
def test_load_model_rebuilds_a_forged_cache(tmp_path, reference, forgery, verify):
    # "header" is what a forged verification stamp would also get: the content checks still run
    first = load_model(SPEC, PARAMS, cache_dir=tmp_path)
    path, source = first.cache_path, read_header(first.cache_path).source
    del first
    name, edit, pattern = FORGERIES[forgery]
    save_tree(
        path, _edit(reference, name, edit), source
    )  # same identity and producer: only the content is bad
    with pytest.warns(CacheWarning, match="rebuilding corrupt kd-tree cache: .*" + pattern):
        m = load_model(SPEC, PARAMS, cache_dir=tmp_path, verify=verify)
    assert not m.cache_hit and _same_tree(m.tree, reference)
    _cullable(m.tree)
    with warnings.catch_warnings():
        warnings.simplefilter("error", CacheWarning)
        again = load_model(SPEC, PARAMS, cache_dir=tmp_path, verify=verify)
    assert again.cache_hit and _same_tree(again.tree, reference)
    _cullable(again.tree)


def test_worker_load_of_a_forged_cache_is_a_clean_cache_error(tmp_path, reference):
    # worker._start's call, on a file swapped under the master's pin: refused as replaced; and on
    # the pinned file itself, forged tables are refused before any kernel sees them
    m = load_model(SPEC, PARAMS, cache_dir=tmp_path)
    path, source = m.cache_path, read_header(m.cache_path).source
    save_tree(path, _edit(reference, *FORGERIES["node_left out of range"][:2]), source)
    with pytest.raises(CacheError, match="file replaced"):
        load_tree(path, expect=Expect(producer=False, file_id=m.cache_file_id), verify="header")
    with pytest.raises(CacheError, match=r"invalid array node_left \(node 0 has left child") as info:
        load_tree(path, expect=Expect(producer=False, file_id=cache.file_id(path.stat())), verify="header")
    assert str(path) in str(info.value) and "\n" not in str(info.value)
