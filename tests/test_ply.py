"""PLY reader/writer: agreement with plyfile on real and generated files, roundtrips, bad input."""

from __future__ import annotations

import struct
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

plyfile = pytest.importorskip("plyfile")
from conftest import MODELS
from plyfile import PlyData, PlyElement
from test_ply_layouts import strip_reference

from parrender.mesh.mesh import Mesh
from parrender.mesh.ply import PlyError, read_ply, read_ply_header, write_ply

MODEL_FILES = sorted(MODELS.glob("*.ply")) if MODELS.is_dir() else []


# --------------------------------------------------------------------------------------------
# Reference: what plyfile says the mesh is


def _fan(lists) -> np.ndarray:
    """Fan-triangulate a sequence of index lists, grouped by length so no per-face loop."""
    lists = list(lists)
    if not lists:
        return np.zeros((0, 3), np.int64)
    lens = np.array([len(x) for x in lists])
    out = [None] * len(lists)
    for n in np.unique(lens):
        sel = np.flatnonzero(lens == n)
        a = np.array([lists[i] for i in sel], dtype=np.int64).reshape(len(sel), n)
        t = np.empty((len(sel), n - 2, 3), np.int64)
        t[:, :, 0] = a[:, :1]
        t[:, :, 1] = a[:, 1:-1]
        t[:, :, 2] = a[:, 2:]
        for i, rows in zip(sel, t):
            out[i] = rows
    return np.concatenate(out)


def _reference(path: Path, uniform_faces: int | None = None) -> dict:
    if uniform_faces:
        ply = PlyData.read(str(path), mmap=True, known_list_len={"face": {"vertex_indices": uniform_faces}})
    else:
        ply = PlyData.read(str(path))
    v = ply["vertex"]
    names = v.data.dtype.names
    ref = {"positions": np.column_stack([np.asarray(v[c], np.float64) for c in "xyz"])}
    ref["normals"] = (
        np.column_stack([np.asarray(v[c], np.float32) for c in ("nx", "ny", "nz")])
        if {"nx", "ny", "nz"} <= set(names)
        else None
    )
    cols = None
    for prefix in ("", "diffuse_"):
        if all(prefix + c in names for c in ("red", "green", "blue")):
            cols = [prefix + c for c in ("red", "green", "blue", "alpha") if prefix + c in names]
            break
    if cols:
        rgba = np.full((len(v.data), 4), 255, np.uint8)
        for k, c in enumerate(cols):
            a = np.asarray(v[c])
            if a.dtype.kind == "f":
                a = np.clip(np.rint(a.astype(np.float64) * 255), 0, 255)
            rgba[:, k] = a
        ref["colors"] = rgba
    else:
        ref["colors"] = None
    tris = np.zeros((0, 3), np.int64)
    if "face" in ply:
        f = ply["face"]
        fnames = f.data.dtype.names
        key = "vertex_indices" if "vertex_indices" in fnames else "vertex_index"
        if uniform_faces == 3:
            tris = np.asarray(f[key]).astype(np.int64).reshape(-1, 3)
        else:
            tris = _fan(f[key])
    if "tristrips" in ply:
        # faces first, then the strips, wherever the elements are in the file
        s = ply["tristrips"]
        key = "vertex_indices" if "vertex_indices" in s.data.dtype.names else "vertex_index"
        tris = np.concatenate([tris, strip_reference(s[key])])
    ref["triangles"] = tris
    ref["comments"] = list(ply.comments) + [f"obj_info {o}" for o in ply.obj_info]
    return ref


def _assert_matches(mesh: Mesh, ref: dict, path: Path) -> None:
    assert mesh.positions.dtype == np.float64 and mesh.positions.shape == ref["positions"].shape
    np.testing.assert_array_equal(mesh.positions, ref["positions"])
    assert mesh.triangles.dtype == np.int32 and mesh.triangles.shape[1] == 3
    np.testing.assert_array_equal(mesh.triangles, ref["triangles"])
    if ref["normals"] is None:
        assert mesh.normals is None
    else:
        assert mesh.normals.dtype == np.float32
        np.testing.assert_array_equal(mesh.normals, ref["normals"])
    if ref["colors"] is None:
        assert mesh.colors is None
    else:
        assert mesh.colors.dtype == np.uint8
        np.testing.assert_array_equal(mesh.colors, ref["colors"])
    assert mesh.name == path.stem


# --------------------------------------------------------------------------------------------
# The shared real models

_UNIFORM = {"dragon_scans_890k.ply": 3, "happy_scans_2m.ply": 3}


@pytest.mark.skipif(not MODEL_FILES, reason=f"no shared models at {MODELS}")
@pytest.mark.parametrize("path", MODEL_FILES, ids=lambda p: p.name)
def test_real_models_match_plyfile(path: Path):
    # the two big scans are all triangles; plyfile's per-face Python loop would take ~10 s there
    ref = _reference(path, _UNIFORM.get(path.name))
    mesh = read_ply(path)
    _assert_matches(mesh, ref, path)
    if path.name in _UNIFORM:
        return
    assert mesh.comments == ref["comments"]


@pytest.mark.skipif(not (MODELS / "box_mixed_faces.ply").exists(), reason="no shared models")
def test_box_mixed_header_info():
    h = read_ply_header(MODELS / "box_mixed_faces.ply")
    assert h.format == "binary_little_endian" and h.line_ending == "\r"
    assert [e.name for e in h.elements] == ["vertex", "face", "material"]
    assert h.element("face").prop("vertex_index").count_type == "uint8"
    assert h.element("material").count == 1
    assert h.comments and h.header_length < h.file_size


# --------------------------------------------------------------------------------------------
# Generated variants, written by plyfile, compared with plyfile's reading


def _polys(rng, nverts, nfaces, sizes):
    return [
        rng.choice(nverts, size=int(rng.choice(sizes)), replace=False).astype(np.int64) for _ in range(nfaces)
    ]


def _extra_elements():
    mat = np.array(
        [(1, 2, 3, 0.5), (4, 5, 6, 0.25)],
        dtype=[("ambient_red", "u1"), ("ambient_green", "u1"), ("ambient_blue", "u1"), ("shine", "f8")],
    )
    strips = np.empty(3, dtype=[("vertex_indices", object), ("flag", "i2")])
    strips["vertex_indices"] = [
        np.arange(5, dtype=np.int32),
        np.arange(1, dtype=np.int32),
        np.arange(8, dtype=np.int32),
    ]
    strips["flag"] = [1, -2, 3]
    edge = np.empty(2, dtype=[("w", "f4"), ("ids", object), ("k", "u2"), ("more", object)])
    edge["w"] = [1.5, 2.5]
    edge["ids"] = [np.array([1, 2], np.uint8), np.array([], np.uint8)]
    edge["k"] = [7, 8]
    edge["more"] = [np.array([0.5], np.float64), np.array([1.0, 2.0, 3.0], np.float64)]
    return [
        PlyElement.describe(mat, "material"),
        PlyElement.describe(
            strips, "tristrips", len_types={"vertex_indices": "i4"}, val_types={"vertex_indices": "i4"}
        ),
        PlyElement.describe(
            edge, "edge", len_types={"ids": "u1", "more": "u2"}, val_types={"ids": "u1", "more": "f8"}
        ),
    ]


def _make(
    tmp_path: Path,
    *,
    fmt: str,
    xyz: str = "f4",
    count: str = "u1",
    index: str = "i4",
    sizes=(3,),
    colors: str | None = None,
    alpha: bool = False,
    normals: bool = False,
    extras: str | None = None,
    face_list: str = "vertex_indices",
    nverts: int = 40,
    nfaces: int = 30,
    seed: int = 0,
    face_extra: bool = False,
) -> Path:
    rng = np.random.default_rng(seed)
    fields = [(c, xyz) for c in "xyz"] + [("confidence", "f4")]
    if normals:
        fields += [(c, "f4") for c in ("nx", "ny", "nz")]
    if colors:
        fields += [(c, colors) for c in ("red", "green", "blue", "alpha")[: 4 if alpha else 3]]
    v = np.empty(nverts, dtype=fields)
    info = np.iinfo(xyz) if np.dtype(xyz).kind in "iu" else None
    for c in "xyz":
        v[c] = rng.integers(info.min, info.max, nverts, endpoint=True) if info else rng.normal(0, 10, nverts)
    v["confidence"] = rng.random(nverts)
    if normals:
        for c in ("nx", "ny", "nz"):
            v[c] = rng.normal(size=nverts)
    if colors:
        for c in ("red", "green", "blue", "alpha")[: 4 if alpha else 3]:
            v[c] = rng.integers(0, 256, nverts) if colors == "u1" else rng.uniform(-0.1, 1.1, nverts)
    ffields = [(face_list, object)] + ([("flags", "i2"), ("tex", object)] if face_extra else [])
    f = np.empty(nfaces, dtype=ffields)
    f[face_list] = _polys(rng, nverts, nfaces, sizes)
    len_types, val_types = {face_list: count}, {face_list: index}
    if face_extra:
        f["flags"] = rng.integers(-5, 5, nfaces)
        f["tex"] = [rng.random(int(rng.integers(0, 4))).astype(np.float32) for _ in range(nfaces)]
        len_types["tex"], val_types["tex"] = "u1", "f4"
    vert = PlyElement.describe(v, "vertex")
    face = PlyElement.describe(f, "face", len_types=len_types, val_types=val_types)
    ex = _extra_elements()
    order = {
        None: [vert, face],
        "before": ex + [vert, face],
        "between": [vert] + ex + [face],
        "after": [vert, face] + ex,
        "everywhere": [ex[0], vert, ex[1], face, ex[2]],
    }[extras]
    text = fmt == "ascii"
    byte_order = {"ascii": "=", "le": "<", "be": ">"}[fmt]
    path = tmp_path / f"gen_{fmt}.ply"
    PlyData(
        order,
        text=text,
        byte_order=byte_order,
        comments=["generated", "second comment"],
        obj_info=["by test_ply"],
    ).write(str(path))
    return path


FORMATS = ["ascii", "le", "be"]
VARIANTS = {
    **{f"xyz_{t}": {"xyz": t} for t in ("f4", "f8", "i1", "u1", "i2", "u2", "i4", "u4")},
    **{
        f"count_{c}_index_{i}": {"count": c, "index": i}
        for c, i in [
            ("u1", "i4"),
            ("u1", "u4"),
            ("i1", "i2"),
            ("u2", "u2"),
            ("i2", "i1"),
            ("i4", "u1"),
            ("u4", "i4"),
            ("u1", "u2"),
        ]
    },
    "colors_u1": {"colors": "u1"},
    "colors_u1_alpha_normals": {"colors": "u1", "alpha": True, "normals": True},
    "colors_f4": {"colors": "f4"},
    "colors_f8_alpha": {"colors": "f8", "alpha": True},
    "quads": {"sizes": (4,)},
    "polygons": {"sizes": (3, 4, 5, 6, 9)},
    "mixed_tri_quad": {"sizes": (3, 4)},
    "vertex_index_name": {"face_list": "vertex_index", "sizes": (3, 4)},
    "extras_before": {"extras": "before"},
    "extras_between": {"extras": "between", "sizes": (3, 4)},
    "extras_after": {"extras": "after", "colors": "u1"},
    "extras_everywhere_polys": {"extras": "everywhere", "sizes": (3, 5), "count": "u2", "index": "u4"},
    "face_extra_props_fixed": {"face_extra": True},
    "face_extra_props_polys": {"face_extra": True, "sizes": (3, 4, 7)},
    "no_faces": {"nfaces": 0},
}


@pytest.mark.filterwarnings("ignore:loadtxt")  # plyfile reading an empty list
@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_generated_matches_plyfile(tmp_path, fmt, variant):
    path = _make(tmp_path, fmt=fmt, **VARIANTS[variant])
    mesh = read_ply(path)
    ref = _reference(path)
    _assert_matches(mesh, ref, path)
    assert mesh.comments == ["generated", "second comment", "obj_info by test_ply"]


def test_point_cloud_without_face_element(tmp_path):
    v = np.array([(0.0, 1.0, 2.0), (3.0, 4.0, 5.0)], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    for text in (True, False):
        p = tmp_path / f"cloud_{text}.ply"
        PlyData([PlyElement.describe(v, "vertex")], text=text).write(str(p))
        m = read_ply(p)
        assert m.triangle_count == 0 and m.vertex_count == 2 and m.triangles.dtype == np.int32
        np.testing.assert_array_equal(m.positions, [[0, 1, 2], [3, 4, 5]])


def test_diffuse_colors_and_crlf_ascii(tmp_path):
    body = (
        "ply\r\nformat ascii 1.0\r\ncomment crlf\r\nelement vertex 3\r\nproperty float x\r\n"
        "property float y\r\nproperty float z\r\nproperty uchar diffuse_red\r\n"
        "property uchar diffuse_green\r\nproperty uchar diffuse_blue\r\nelement face 1\r\n"
        "property list uchar int vertex_indices\r\nend_header\r\n"
        "0 0 0 255 0 0\r\n1 0 0 0 255 0\r\n\r\n0 1 0 0 0 255\r\n3 0 1 2\r\n\r\n  \r\n"
    )
    p = tmp_path / "crlf.ply"
    p.write_bytes(body.encode())
    m = read_ply(p)
    np.testing.assert_array_equal(m.colors, [[255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 255, 255]])
    np.testing.assert_array_equal(m.triangles, [[0, 1, 2]])
    assert m.comments == ["crlf"]


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # plyfile's own float32 overflow
def test_ascii_float_parsing_exact(tmp_path):
    # long mantissas and extreme exponents take the slow path; results must equal float()
    toks = [
        "0.1",
        "-0.0",
        "1e-5",
        "123456789012345678901234567890",
        "4.9e-324",
        "1.7976931348623157e308",
        "+2.5E+3",
        ".5",
        "5.",
        "0.30000000000000004",
        "2.2250738585072014e-308",
        "1e22",
        "1e23",
        "9007199254740993",
        "3.14159265358979323846264338327950288",
    ]
    n = len(toks)
    lines = [f"{t} {t} {t} {t}" for t in toks]
    text = (
        (
            f"ply\nformat ascii 1.0\nelement vertex {n}\nproperty double x\nproperty double y\n"
            "property double z\nproperty float w\nend_header\n"
        )
        + "\n".join(lines)
        + "\n"
    )
    p = tmp_path / "floats.ply"
    p.write_text(text)
    m = read_ply(p)
    np.testing.assert_array_equal(m.positions[:, 0], [float(t) for t in toks])
    ref = PlyData.read(str(p))["vertex"]
    np.testing.assert_array_equal(m.positions[:, 1], ref["y"])


# --------------------------------------------------------------------------------------------
# Writer


@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian", "ascii"])
@pytest.mark.parametrize("ptype", ["float32", "float64"])
def test_writer_readable_by_plyfile(tmp_path, fmt, ptype):
    rng = np.random.default_rng(1)
    pos = rng.normal(size=(25, 3)) * 1e3
    tris = rng.integers(0, 25, size=(40, 3))
    normals = rng.normal(size=(25, 3)).astype(np.float32)
    colors = rng.integers(0, 256, size=(25, 4)).astype(np.uint8)
    p = tmp_path / "w.ply"
    write_ply(
        p,
        pos,
        tris,
        normals=normals,
        colors=colors,
        comments=["hi", "obj_info made here"],
        format=fmt,
        position_type=ptype,
    )
    ref = _reference(p)
    want = pos.astype(np.float32).astype(np.float64) if ptype == "float32" else pos
    np.testing.assert_array_equal(ref["positions"], want)
    np.testing.assert_array_equal(ref["triangles"], tris)
    np.testing.assert_array_equal(ref["normals"], normals)
    np.testing.assert_array_equal(ref["colors"], colors)
    m = read_ply(p)
    _assert_matches(m, ref, p)
    assert m.comments == ["hi", "obj_info made here"]
    assert read_ply_header(p).format == fmt
    assert not list(tmp_path.glob(".*tmp"))


def test_writer_mesh_and_float_colors(tmp_path):
    mesh = Mesh(
        positions=np.eye(3),
        triangles=np.array([[0, 1, 2]], np.int32),
        colors=np.array([[0.0, 0.5, 1.0]] * 3),
        name="m",
    )
    p = tmp_path / "m.ply"
    write_ply(p, mesh)
    m = read_ply(p)
    np.testing.assert_array_equal(m.colors, [[0, 128, 255, 255]] * 3)
    assert "alpha" not in [q.name for q in read_ply_header(p).element("vertex").properties]
    with pytest.raises(ValueError):
        write_ply(p, np.zeros((2, 3)), np.array([[0, 1, 2]]))


_finite32 = st.floats(allow_nan=False, allow_infinity=False, width=32)
_finite64 = st.floats(allow_nan=False, allow_infinity=False)


@st.composite
def _meshes(draw):
    n = draw(st.integers(1, 30))
    ptype = draw(st.sampled_from(["float32", "float64"]))
    coord = _finite32 if ptype == "float32" else _finite64
    pos = np.array(draw(st.lists(st.tuples(coord, coord, coord), min_size=n, max_size=n)), np.float64)
    m = draw(st.integers(0, 40))
    tris = np.array(
        draw(st.lists(st.tuples(*[st.integers(0, n - 1)] * 3), min_size=m, max_size=m)), np.int64
    ).reshape(m, 3)
    normals = None
    if draw(st.booleans()):
        normals = np.array(
            draw(st.lists(st.tuples(_finite32, _finite32, _finite32), min_size=n, max_size=n)), np.float32
        )
    colors = None
    if draw(st.booleans()):
        k = draw(st.sampled_from([3, 4]))
        colors = np.array(
            draw(st.lists(st.lists(st.integers(0, 255), min_size=k, max_size=k), min_size=n, max_size=n)),
            np.uint8,
        )
    fmt = draw(st.sampled_from(["binary_little_endian", "binary_big_endian", "ascii"]))
    return pos, tris, normals, colors, fmt, ptype


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_meshes())
def test_roundtrip_property(case):
    pos, tris, normals, colors, fmt, ptype = case
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "rt.ply"
        write_ply(p, pos, tris, normals=normals, colors=colors, format=fmt, position_type=ptype)
        m = read_ply(p)
    np.testing.assert_array_equal(m.positions, pos)
    np.testing.assert_array_equal(m.triangles, tris)
    assert m.triangles.dtype == np.int32
    if normals is None:
        assert m.normals is None
    else:
        np.testing.assert_array_equal(m.normals, normals)
    if colors is None:
        assert m.colors is None
    else:
        want = np.full((len(pos), 4), 255, np.uint8)
        want[:, : colors.shape[1]] = colors
        np.testing.assert_array_equal(m.colors, want)


# --------------------------------------------------------------------------------------------
# Bad input: each class raises PlyError naming the file and the place


def _ascii(tmp_path, header_lines, body, name="bad.ply"):
    p = tmp_path / name
    p.write_bytes(("\n".join(header_lines) + "\n").encode() + body)
    return p


HDR = [
    "ply",
    "format ascii 1.0",
    "element vertex 3",
    "property float x",
    "property float y",
    "property float z",
    "element face 1",
    "property list uchar int vertex_indices",
    "end_header",
]
GOOD_VERTS = b"0 0 0\n1 0 0\n0 1 0\n"  # lines 10-12


def _bin(tmp_path, verts, faces, *, header=None, name="bad_bin.ply", fmt="binary_little_endian", tail=b""):
    """A binary file: verts (float32 triples) and faces (lists of int32, uchar count)."""
    bo = "<" if fmt == "binary_little_endian" else ">"
    hdr = header or [
        "ply",
        f"format {fmt} 1.0",
        f"element vertex {len(verts)}",
        "property float x",
        "property float y",
        "property float z",
        f"element face {len(faces)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    head = ("\n".join(hdr) + "\n").encode()
    body = b"".join(struct.pack(bo + "3f", *v) for v in verts)
    vend = len(head) + len(body)
    for f in faces:
        body += struct.pack(bo + "B", len(f)) + struct.pack(bo + f"{len(f)}i", *f)
    p = tmp_path / name
    p.write_bytes(head + body + tail)
    return p, len(head), vend


VERTS = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0)]


def _raises(path, *needles):
    with pytest.raises(PlyError) as ei:
        read_ply(path)
    msg = str(ei.value)
    assert str(path) in msg, msg
    for n in needles:
        assert n in msg, (n, msg)
    return ei.value


def test_bad_truncated_binary(tmp_path):
    p, h, vend = _bin(tmp_path, VERTS, [[0, 1, 2], [0, 2, 3]])
    data = p.read_bytes()
    p.write_bytes(data[:-3])
    e = _raises(p, "truncated", "byte offset")
    assert vend <= e.offset < len(data) - 3
    p.write_bytes(data[: h + 20])  # inside the vertices
    _raises(p, "truncated", "byte offset")
    # mixed list lengths take the numba walker; truncate inside the second polygon
    p, h, vend = _bin(tmp_path, VERTS, [[0, 1, 2], [0, 1, 2, 3]], name="var.ply")
    p.write_bytes(p.read_bytes()[:-2])
    e = _raises(p, "truncated", "record 1", "byte offset")
    assert e.offset == vend + 13 + 1


def test_bad_truncated_ascii(tmp_path):
    # so short that the header's counts alone rule it out: reported at the element's header line
    p = _ascii(tmp_path, HDR, b"0 0 0\n1 0 0\n")
    _raises(p, "truncated", "'vertex'", "line 3")
    # plausible length but records missing: reported where the file ends
    p = _ascii(tmp_path, HDR, b"0.000 0.000 0.000\n1.000 0.000 0.000\n")
    e = _raises(p, "end of file", "'vertex'", "line 12")
    assert e.line == 12
    p = _ascii(tmp_path, HDR, GOOD_VERTS + b"3 0 1\n")
    _raises(p, "line ends early", "line 13")


def test_bad_huge_count_fails_fast(tmp_path):
    hdr = list(HDR)
    hdr[2] = "element vertex 1000000000000000"
    p = _ascii(tmp_path, hdr, GOOD_VERTS + b"3 0 1 2\n")
    t = time.perf_counter()
    _raises(p, "1000000000000000", "line 3")
    bhdr = [
        "ply",
        "format binary_little_endian 1.0",
        "element vertex 1000000000000000",
        "property float x",
        "property float y",
        "property float z",
        "end_header",
    ]
    pb, _, _ = _bin(tmp_path, VERTS, [], header=bhdr, name="huge.ply")
    _raises(pb, "1000000000000000", "line 3")
    bhdr = [
        "ply",
        "format binary_little_endian 1.0",
        "element vertex 4",
        "property float x",
        "property float y",
        "property float z",
        "element face 999999999999",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    pb, _, _ = _bin(tmp_path, VERTS, [[0, 1, 2]], header=bhdr, name="huge2.ply")
    _raises(pb, "999999999999", "line 7")
    assert time.perf_counter() - t < 2.0


def test_bad_index_out_of_range_or_negative(tmp_path):
    p, _h, vend = _bin(tmp_path, VERTS, [[0, 1, 2], [0, 2, 4]])
    e = _raises(p, "face 1", "vertex index 4", "byte offset")
    assert e.offset == vend + 13 + 1 + 8
    p, _h, vend = _bin(tmp_path, VERTS, [[0, 1, 2], [-1, 2, 3]], name="neg.ply")
    e = _raises(p, "negative vertex index -1", "face 1")
    assert e.offset == vend + 13 + 1
    # big-endian and variable-length (numba) paths
    p, _h, vend = _bin(tmp_path, VERTS, [[0, 1, 2], [0, 2, 3, 9]], name="var.ply", fmt="binary_big_endian")
    e = _raises(p, "vertex index 9", "face 1")
    assert e.offset == vend + 13 + 1 + 12
    p = _ascii(tmp_path, HDR, GOOD_VERTS + b"3 0 1 3\n")
    _raises(p, "vertex index 3 out of range", "line 13")
    p = _ascii(tmp_path, HDR, GOOD_VERTS + b"3 0 -1 2\n")
    _raises(p, "negative vertex index -1", "line 13")


def test_bad_nonfinite_coordinates(tmp_path):
    p, h, _vend = _bin(tmp_path, VERTS[:2] + [(0, float("nan"), 0)] + VERTS[3:], [[0, 1, 2]])
    e = _raises(p, "vertex 2", "non-finite y", "byte offset")
    assert e.offset == h + 2 * 12 + 4
    p, h, _vend = _bin(
        tmp_path, [(0, 0, float("inf"))] + VERTS[1:], [[0, 1, 2]], name="be.ply", fmt="binary_big_endian"
    )
    _raises(p, "vertex 0", "non-finite z")
    p = _ascii(tmp_path, HDR, b"0 0 0\n1 nan 0\n0 1 0\n3 0 1 2\n")
    _raises(p, "vertex 1", "non-finite", "line 11")
    p = _ascii(tmp_path, HDR, b"0 0 0\n1 0 0\n0 1 1e39\n3 0 1 2\n")  # overflows float32
    _raises(p, "vertex 2", "non-finite", "line 12")


def test_bad_short_face(tmp_path):
    p, _h, vend = _bin(tmp_path, VERTS, [[0, 1]])
    e = _raises(p, "2 indices", "at least 3", "byte offset")
    assert e.offset == vend
    p, _h, vend = _bin(tmp_path, VERTS, [[0, 1, 2], [0, 1, 2, 3], [1, 2]], name="var.ply")
    e = _raises(p, "face 2 has 2 indices")
    assert e.offset == vend + 13 + 17
    p = _ascii(tmp_path, HDR, GOOD_VERTS + b"2 0 1\n")
    _raises(p, "2 indices", "line 13")


def test_bad_non_integer_list_count(tmp_path):
    hdr = list(HDR)
    hdr[7] = "property list float int vertex_indices"
    p = _ascii(tmp_path, hdr, GOOD_VERTS + b"3 0 1 2\n")
    _raises(p, "non-integer list count type", "line 8")
    p = _ascii(tmp_path, HDR, GOOD_VERTS + b"3.5 0 1 2\n")
    _raises(p, "non-integer list count '3.5'", "line 13")
    hdr[7] = "property list uchar float vertex_indices"
    p = _ascii(tmp_path, hdr, GOOD_VERTS + b"3 0 1 2\n")
    _raises(p, "non-integer type", "line 8")


def test_bad_unknown_type_or_format(tmp_path):
    hdr = list(HDR)
    hdr[4] = "property flaot y"
    _raises(_ascii(tmp_path, hdr, GOOD_VERTS), "unknown property type 'flaot'", "line 5")
    hdr = list(HDR)
    hdr[7] = "property list uchar int64 vertex_indices"
    _raises(_ascii(tmp_path, hdr, GOOD_VERTS), "unknown list item type 'int64'", "line 8")
    hdr = list(HDR)
    hdr[1] = "format binary_middle_endian 1.0"
    _raises(_ascii(tmp_path, hdr, GOOD_VERTS), "unknown format 'binary_middle_endian'", "line 2")
    hdr = list(HDR)
    hdr.insert(3, "frobnicate 3")
    _raises(_ascii(tmp_path, hdr, GOOD_VERTS), "unknown header keyword 'frobnicate'", "line 4")


def test_bad_missing_end_header(tmp_path):
    _raises(_ascii(tmp_path, HDR[:-1], b""), "missing end_header")
    p = tmp_path / "noend.ply"
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n" + b"\x00\xff" * 5000)
    _raises(p, "missing end_header")


def test_bad_list_on_vertex(tmp_path):
    hdr = list(HDR)
    hdr.insert(6, "property list uchar float extra")
    _raises(_ascii(tmp_path, hdr, GOOD_VERTS), "vertex property 'extra' is a list", "line 7")


def test_bad_missing_xyz(tmp_path):
    hdr = [h for h in HDR if h != "property float y"]
    _raises(_ascii(tmp_path, hdr, b"0 0\n1 0\n0 1\n3 0 1 2\n"), "lacks y", "line 3")
    hdr = ["ply", "format ascii 1.0", "element point 1", "property float x", "end_header"]
    _raises(_ascii(tmp_path, hdr, b"0\n"), "no 'vertex' element")


def test_bad_magic(tmp_path):
    p = tmp_path / "notply.ply"
    p.write_bytes(b"OFF\n3 1 0\n")
    _raises(p, "not a PLY file", "line 1")
    p.write_bytes(b"")
    _raises(p, "not a PLY file")
    p.write_bytes(b"plyx\nformat ascii 1.0\n")
    _raises(p, "not a PLY file")


def test_bad_version(tmp_path):
    hdr = list(HDR)
    hdr[1] = "format ascii 2.0"
    _raises(_ascii(tmp_path, hdr, GOOD_VERTS), "unsupported PLY version '2.0'", "line 2")


def test_bad_ascii_garbage_numbers(tmp_path):
    _raises(
        _ascii(tmp_path, HDR, b"0 0 0\n1 abc 0\n0 1 0\n3 0 1 2\n"), "malformed number 'abc'", "'y'", "line 11"
    )
    _raises(_ascii(tmp_path, HDR, b"0 0 0\n1 0 0\n0 1 0x1F\n3 0 1 2\n"), "malformed number '0x1F'", "line 12")
    _raises(_ascii(tmp_path, HDR, GOOD_VERTS + b"3 0 1 2z\n"), "malformed number '2z'", "line 13")
    _raises(_ascii(tmp_path, HDR, GOOD_VERTS + b"3 0 1 2 7\n"), "extra value '7'", "line 13")
    _raises(_ascii(tmp_path, HDR, GOOD_VERTS + b"300 0 1 2\n"), "out of range for uint8", "line 13")


def _read_warned(path):
    """read_ply, returning (mesh, the PlyWarnings it issued)."""
    import warnings

    from parrender.mesh.ply import PlyWarning

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mesh = read_ply(path)
    assert all(issubclass(w.category, PlyWarning) for w in caught), [str(w.message) for w in caught]
    return mesh, [w.message for w in caught]


def test_trailing_data(tmp_path):
    # whitespace after the last element is ignored silently (and NUL padding in binary); anything
    # else is ignored with a warning naming the file, how many bytes and where they start, alike
    # in ascii and binary
    m, warned = _read_warned(_ascii(tmp_path, HDR, GOOD_VERTS + b"3 0 1 2\n\n \t\r\n", name="ok.ply"))
    assert m.triangle_count == 1 and not warned
    body = GOOD_VERTS + b"3 0 1 2\n\njunk\n"
    p = _ascii(tmp_path, HDR, body)
    m, (w,) = _read_warned(p)
    assert m.triangle_count == 1
    start = p.stat().st_size - len(b"junk\n")
    assert (w.path, w.line, w.offset) == (str(p), 15, start)
    for needle in (str(p), "5 trailing bytes", "'junk\\n'", "line 15", f"byte offset {start}"):
        assert needle in str(w), (needle, str(w))
    p, _, _ = _bin(tmp_path, VERTS, [[0, 1, 2]], tail=b"\n\0\0 \t\r")
    m, warned = _read_warned(p)
    assert m.triangle_count == 1 and not warned
    p, _, _ = _bin(tmp_path, VERTS, [[0, 1, 2]], tail=b"\n\0\x07\xff\0")
    m, (w,) = _read_warned(p)
    start = p.stat().st_size - 3
    assert m.triangle_count == 1 and (w.line, w.offset) == (None, start)
    assert "3 trailing bytes" in str(w) and f"byte offset {start}" in str(w) and str(p) in str(w), str(w)


def test_errors_are_plyerror_and_valueerror(tmp_path):
    assert issubclass(PlyError, ValueError)
    with pytest.raises(PlyError, match="cannot open"):
        read_ply(tmp_path / "missing.ply")


@pytest.mark.parametrize("cut", range(0, 140, 7))
def test_any_truncation_is_plyerror(tmp_path, cut):
    # every prefix of a valid file must fail cleanly (never a numpy traceback, never a hang)
    for fmt in ("binary_little_endian", "ascii"):
        p = tmp_path / f"t_{fmt}.ply"
        write_ply(p, np.array(VERTS, float), np.array([[0, 1, 2], [0, 2, 3]]), format=fmt)
        data = p.read_bytes()
        if cut >= len(data) - (1 if fmt == "ascii" else 0):
            continue
        p.write_bytes(data[:cut])
        with pytest.raises(PlyError):
            read_ply(p)


def test_fuzz_bytes_never_crash(tmp_path):
    rng = np.random.default_rng(7)
    p0 = tmp_path / "f.ply"
    write_ply(p0, np.array(VERTS, float), np.array([[0, 1, 2], [0, 2, 3]]))
    base = bytearray(p0.read_bytes())
    h = read_ply_header(p0).header_length
    for i in range(300):
        data = bytearray(base)
        for _ in range(int(rng.integers(1, 4))):
            data[int(rng.integers(h, len(data)))] = int(rng.integers(0, 256))
        p = tmp_path / f"fz{i % 3}.ply"
        p.write_bytes(bytes(data))
        try:
            m = read_ply(p)
        except PlyError:
            continue
        assert np.isfinite(m.positions).all()
        assert m.triangles.size == 0 or (m.triangles.min() >= 0 and m.triangles.max() < m.vertex_count)


# --------------------------------------------------------------------------------------------
# Memory: counts that fit the file but not the machine are refused before anything is allocated


def _no_mapping(path):
    raise AssertionError("the file was mapped: the refusal came after allocating")


@pytest.mark.parametrize("fmt", ["binary_little_endian", "ascii"])
def test_a_file_the_memory_cannot_hold_is_refused_before_allocating(tmp_path, monkeypatch, fmt):
    from parrender.mesh import budget
    from parrender.mesh.ply import reader
    from parrender.mesh.synth import sphere

    path = tmp_path / "big.ply"
    mesh = sphere(200_000)
    write_ply(path, mesh, format=fmt)
    need = mesh.vertex_count * 24 + mesh.triangle_count * 12  # float64 positions, int32 triangles
    monkeypatch.setattr(budget, "available_memory_bytes", lambda: need - 1)
    monkeypatch.setattr(reader, "_map", _no_mapping)
    with pytest.raises(PlyError) as info:
        read_ply(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(
        f"{path}: {mesh.vertex_count:,} vertices and about {mesh.triangle_count:,} "
        f"triangles need about {need / 2**20:.1f} MiB to read; this machine has "
        f"{(need - 1) / 2**20:.1f} MiB available"
    )
    monkeypatch.undo()
    monkeypatch.setattr(budget, "available_memory_bytes", lambda: need)  # exactly enough
    assert read_ply(path).triangle_count == mesh.triangle_count


def test_strip_triangles_are_estimated_from_the_bytes_the_element_holds(tmp_path, monkeypatch):
    from parrender.mesh import budget

    strip = np.arange(10_000, dtype="<i4")  # one strip: 9,998 triangles
    header = (
        b"ply\nformat binary_little_endian 1.0\nelement vertex 10000\nproperty float x\n"
        b"property float y\nproperty float z\nelement tristrips 1\n"
        b"property list int int vertex_indices\nend_header\n"
    )
    rng = np.random.default_rng(0)
    path = tmp_path / "strip.ply"
    path.write_bytes(
        header
        + rng.random((10_000, 3)).astype("<f4").tobytes()
        + struct.pack("<i", strip.size)
        + strip.tobytes()
    )
    assert read_ply(path).triangle_count == 9_998
    monkeypatch.setattr(budget, "available_memory_bytes", lambda: 1000)
    with pytest.raises(PlyError, match=r"10,000 vertices and about 9,998 triangles need about"):
        read_ply(path)


def test_load_model_refuses_what_it_could_read_but_not_build(tmp_path, monkeypatch):
    from parrender.mesh import budget
    from parrender.mesh.budget import BUILD_BYTES_PER_TRIANGLE
    from parrender.mesh.model import load_model
    from parrender.mesh.synth import sphere

    path = tmp_path / "ball.ply"
    mesh = sphere(20_000)
    write_ply(path, mesh)
    read_need = mesh.vertex_count * 24 + mesh.triangle_count * 12
    monkeypatch.setattr(budget, "available_memory_bytes", lambda: read_need + mesh.triangle_count * 100)
    assert read_ply(path).triangle_count == mesh.triangle_count  # reading alone fits
    build_need = read_need + mesh.triangle_count * BUILD_BYTES_PER_TRIANGLE
    with pytest.raises(
        PlyError, match=rf"^{path}: .* need about {build_need / 2**20:.1f} MiB to read and build; "
    ):
        load_model(path, cache=False)
