"""PLY layouts beyond face lists: triangle strips, bytes after the last element, and what
``parrender info`` says about the parts of a file the reader skips or files with nothing to draw.

The strip reference (``strip_reference``, also used by test_ply.py's plyfile comparisons) is a
plain loop over the definition, so the reader's kernels are checked against something that
shares no code with them.
"""

from __future__ import annotations

import functools
import json
import operator
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from parrender.mesh.ply import PlyError, PlyWarning, read_ply, read_ply_header, unused_parts, write_ply

FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
_NP = {
    "char": "i1",
    "uchar": "u1",
    "short": "i2",
    "ushort": "u2",
    "int": "i4",
    "uint": "u4",
    "float": "f4",
    "double": "f8",
    "int8": "i1",
    "uint8": "u1",
    "int16": "i2",
    "uint16": "u2",
    "int32": "i4",
    "uint32": "u4",
}


def _write(
    path: Path,
    fmt: str,
    verts,
    *,
    strips=None,
    faces=None,
    count: str = "uchar",
    index: str = "int",
    name: str = "vertex_indices",
    strips_first: bool = False,
    strip_flag: bool = False,
    vertex_extra: bool = False,
    tail: bytes = b"",
) -> Path:
    """A PLY written here (independently of write_ply): float x/y/z vertices (plus ``confidence``
    with ``vertex_extra``), then a face and/or a tristrips element with the given list types
    (a scalar ``flag`` after the strip list with ``strip_flag``)."""
    # float32 values first, so that ascii text and binary hold exactly the same numbers
    verts = np.asarray(verts, np.float64).astype(np.float32).astype(np.float64)
    bo = {"binary_big_endian": ">"}.get(fmt, "<")
    head = [
        "ply",
        f"format {fmt} 1.0",
        f"element vertex {len(verts)}",
        "property float x",
        "property float y",
        "property float z",
    ] + (["property float confidence"] if vertex_extra else [])
    blocks = []  # (header lines, records: [(list, scalar or None)])
    if faces is not None:
        blocks.append(
            (
                [f"element face {len(faces)}", f"property list uchar int {name}"],
                [(f, None, "uchar", "int") for f in faces],
            )
        )
    if strips is not None:
        lines = [f"element tristrips {len(strips)}", f"property list {count} {index} {name}"]
        lines += ["property short flag"] if strip_flag else []
        block = (
            lines,
            [(s, (k * 7 - 3) if strip_flag else None, count, index) for k, s in enumerate(strips)],
        )
        blocks.insert(0 if strips_first else len(blocks), block)
    header = head + [line for b in blocks for line in b[0]] + ["end_header"]
    out = [("\n".join(header) + "\n").encode()]
    ncol = 4 if vertex_extra else 3
    rows = np.column_stack([verts, np.linspace(0, 1, len(verts))])[:, :ncol]
    if fmt == "ascii":
        out.append("".join(" ".join(f"{v:.9g}" for v in r) + "\n" for r in rows).encode())
    else:
        out.append(rows.astype(bo + "f4").tobytes())
    for _, records in blocks:
        for lst, flag, ct, it in records:
            if fmt == "ascii":
                text = " ".join(
                    [str(len(lst))] + [str(int(v)) for v in lst] + ([str(flag)] if flag is not None else [])
                )
                out.append((text + "\n").encode())
            else:
                out.append(np.array([len(lst)], bo + _NP[ct]).tobytes())
                out.append(np.array(lst, np.int64).astype(bo + _NP[it]).tobytes())
                if flag is not None:
                    out.append(np.array([flag], bo + "i2").tobytes())
    path.write_bytes(b"".join(out) + tail)
    return path


def strip_reference(lists) -> np.ndarray:
    """Triangles of triangle-strip index lists by the definition, in a plain loop (independent of
    the reader): -1 and each new list restart; triangle i is (s[i], s[i+1], s[i+2]) with the first
    two swapped for odd i; triangles with a repeated vertex are dropped."""
    out = []
    for lst in lists:
        strip = []
        for v in [int(x) for x in lst] + [-1]:
            if v != -1:
                strip.append(v)
                continue
            for i in range(len(strip) - 2):
                a, b, c = strip[i : i + 3]
                t = (a, b, c) if i % 2 == 0 else (b, a, c)
                if len(set(t)) == 3:
                    out.append(t)
            strip = []
    return np.array(out, np.int64).reshape(-1, 3)


def _grid(w: int, h: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.column_stack([u.ravel(), v.ravel(), np.sin(u.ravel()) * np.cos(v.ravel())])


def _read_quiet(path):
    """read_ply, failing on any warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return read_ply(path)


# --------------------------------------------------------------------------------------------
# Triangle strips

# restarts at the start and the end, consecutive -1s, strips of 0, 1 and 2 indices, degenerate
# joints (a repeated index inside a strip), a strip ending right at the record's end, empty records
EDGE_STRIPS = [
    [-1, 0, 1, 2, 3, -1],
    [-1, -1, -1],
    [],
    [4],
    [4, 5],
    [0, 1, -1, 2, 3, 4, -1, -1, 5, 6, 7, 8],
    [0, 1, 2, 2, 3, 4, 5, 5, 6, 6, 7, 8],  # joints: repeated vertices give degenerate triangles
    [1, 1, 1, 2, -1, 3, 3],
    [8, 7, 6, 5, 4, 3, 2, 1, 0],
    [2, 4, 2, 4, 6],  # (2,4,2), (2,4,4)... repeated in other positions
]


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize(
    "count,index",
    [
        ("uchar", "int"),
        ("int", "int"),
        ("ushort", "short"),
        ("char", "char"),
        ("uint", "int32"),
        ("int16", "int8"),
    ],
)
def test_strips_match_the_definition(tmp_path, fmt, count, index):
    verts = np.random.default_rng(0).normal(size=(9, 3))
    p = _write(tmp_path / "s.ply", fmt, verts, strips=EDGE_STRIPS, count=count, index=index)
    m = _read_quiet(p)
    want = strip_reference(EDGE_STRIPS)
    assert len(want) > 10  # the reference is not vacuous
    assert m.triangles.dtype == np.int32
    np.testing.assert_array_equal(m.triangles, want)
    np.testing.assert_array_equal(m.positions, verts.astype(np.float32))


@pytest.mark.parametrize("fmt", FORMATS)
def test_random_strips_with_extra_property_and_vertex_index_name(tmp_path, fmt):
    # many records of random length with -1s sprinkled in (often several in a row) and repeated
    # indices; a scalar after the list makes records of differing size the kernel must step over
    rng = np.random.default_rng(1)
    nv = 12
    strips = []
    for _ in range(200):
        s = rng.integers(-1, nv, size=int(rng.integers(0, 40)))
        s[rng.random(s.size) < 0.1] = -1
        strips.append(s.tolist())
    p = _write(
        tmp_path / "r.ply",
        fmt,
        rng.normal(size=(nv, 3)),
        strips=strips,
        name="vertex_index",
        count="ushort",
        strip_flag=True,
    )
    np.testing.assert_array_equal(_read_quiet(p).triangles, strip_reference(strips))


@pytest.mark.parametrize("fmt", FORMATS)
def test_unsigned_indices_have_no_restart(tmp_path, fmt):
    # -1 cannot be written in an unsigned list: every value is an index, each record one strip
    strips = [[0, 1, 2, 3], [3, 2, 1]]
    p = _write(tmp_path / "u.ply", fmt, np.eye(4, 3), strips=strips, index="ushort")
    np.testing.assert_array_equal(_read_quiet(p).triangles, [[0, 1, 2], [2, 1, 3], [3, 2, 1]])


def _grid_strips(w: int, h: int):
    """Row strips of a w x h vertex grid (top, bottom interleaved) and the same triangles as a list."""
    rows = [
        np.column_stack([r * w + np.arange(w), (r + 1) * w + np.arange(w)]).ravel().tolist()
        for r in range(h - 1)
    ]
    tris = []
    for r in range(h - 1):
        for c in range(w - 1):
            t0, t1, b0, b1 = r * w + c, r * w + c + 1, (r + 1) * w + c, (r + 1) * w + c + 1
            tris += [(t0, b0, t1), (t1, b0, b1)]
    return rows, np.array(tris, np.int64)


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("layout", ["record_per_row", "restarts", "degenerate_joints"])
def test_grid_strips_equal_the_same_mesh_as_faces(tmp_path, fmt, layout):
    w, h = 7, 5
    verts = _grid(w, h)
    rows, tris = _grid_strips(w, h)
    if layout == "record_per_row":
        strips = rows
    elif layout == "restarts":
        strips = [functools.reduce(operator.iadd, ([-1] + r for r in rows), [])[1:]]
    else:
        # one strip: each row joined to the next by repeating its last and the next row's first
        # index (rows have an even length, so the next row keeps the winding)
        joined = rows[0]
        for r in rows[1:]:
            joined = joined + [joined[-1], r[0]] + r
        strips = [joined]
    strip_mesh = _read_quiet(_write(tmp_path / "strips.ply", fmt, verts, strips=strips))
    face_file = tmp_path / "faces.ply"
    write_ply(face_file, verts, tris, format=fmt)
    face_mesh = _read_quiet(face_file)
    np.testing.assert_array_equal(strip_mesh.triangles, face_mesh.triangles)
    np.testing.assert_array_equal(strip_mesh.positions, face_mesh.positions)
    # every triangle faces the same way (the odd ones were swapped back)
    p = verts[strip_mesh.triangles]
    nz = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])[:, 2]
    assert len(nz) == 2 * (w - 1) * (h - 1) and (nz < 0).all()


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("strips_first", [False, True])
def test_faces_and_strips_together_faces_first(tmp_path, fmt, strips_first):
    faces = [[0, 1, 2], [1, 2, 3, 4]]
    strips = [[4, 3, 2, 1, -1, 0, 2, 4]]
    p = _write(
        tmp_path / "both.ply",
        fmt,
        np.random.default_rng(2).normal(size=(5, 3)),
        faces=faces,
        strips=strips,
        strips_first=strips_first,
    )
    want = np.concatenate([[[0, 1, 2], [1, 2, 3], [1, 3, 4]], strip_reference(strips)])
    np.testing.assert_array_equal(_read_quiet(p).triangles, want)


def test_strip_index_errors_name_file_and_place(tmp_path):
    verts = np.eye(4, 3)
    strips = [[0, 1, 2], [-1, 3, 2, 4]]
    for fmt in ("binary_little_endian", "binary_big_endian"):
        p = _write(tmp_path / f"bad_{fmt}.ply", fmt, verts, strips=strips)
        header_length = read_ply_header(p).header_length
        with pytest.raises(PlyError, match="tristrips record 1 has vertex index 4 out of range") as e:
            read_ply(p)
        # vertices, record 0 (1 + 3*4 bytes), record 1's count and its first three indices
        assert e.value.offset == header_length + 4 * 12 + 13 + 1 + 3 * 4
        assert str(p) in str(e.value) and f"byte offset {e.value.offset}" in str(e.value)
    p = _write(tmp_path / "bad.ply", "ascii", verts, strips=strips)
    with pytest.raises(PlyError, match=r"tristrips record 1 has vertex index 4 out of range \[0, 4\)") as e:
        read_ply(p)
    assert e.value.line == read_ply_header(p).header_lines + 4 + 2 and str(p) in str(e.value)
    # a negative index other than -1 is no restart
    for fmt in FORMATS:
        p = _write(tmp_path / f"neg_{fmt}.ply", fmt, verts, strips=[[0, 1, 2, -2]])
        with pytest.raises(PlyError, match="tristrips record 0 has negative vertex index -2") as e:
            read_ply(p)
        assert (e.value.line if fmt == "ascii" else e.value.offset) is not None
    # the unsigned all-ones value is an index, and out of range
    p = _write(tmp_path / "u.ply", "binary_little_endian", verts, strips=[[0, 1, 2, 65535]], index="ushort")
    with pytest.raises(PlyError, match="vertex index 65535 out of range"):
        read_ply(p)


def test_strip_element_held_to_the_face_rules(tmp_path):
    base = [
        "ply",
        "format ascii 1.0",
        "element vertex 3",
        "property float x",
        "property float y",
        "property float z",
        "element tristrips 1",
    ]
    body = "0 0 0\n1 0 0\n0 1 0\n"
    cases = [
        (
            ["property list uchar float vertex_indices"],
            "3 0 1 2\n",
            "tristrips indices have non-integer type",
            8,
        ),
        (["property int vertex_indices"], "0\n", "tristrips property 'vertex_indices' must be a list", 8),
        (["property list uchar int other"], "3 0 1 2\n", "tristrips element has no 'vertex_indices'", 7),
    ]
    for extra, records, message, line in cases:
        p = tmp_path / "t.ply"
        p.write_text("\n".join(base + extra + ["end_header"]) + "\n" + body + records)
        with pytest.raises(PlyError, match=message) as e:
            read_ply(p)
        assert e.value.line == line and str(p) in str(e.value)
    # truncated inside a strip, binary
    p = _write(tmp_path / "cut.ply", "binary_little_endian", np.eye(3), strips=[[0, 1, 2, -1, 2, 1, 0]])
    p.write_bytes(p.read_bytes()[:-3])
    with pytest.raises(PlyError, match="truncated.*'tristrips'"):
        read_ply(p)


def test_one_record_holding_a_large_grid_as_strips(tmp_path):
    # a Cyberware-style file: one record holding every row of a large grid, -1 between rows
    w, h = 300, 200
    rows, tris = _grid_strips(w, h)
    strip = np.concatenate([np.r_[r, -1] for r in rows])[:-1]
    p = _write(
        tmp_path / "big.ply", "binary_little_endian", _grid(w, h), strips=[strip.tolist()], count="int"
    )
    np.testing.assert_array_equal(_read_quiet(p).triangles, tris)


# --------------------------------------------------------------------------------------------
# Bytes after the last element


@pytest.mark.parametrize("fmt", FORMATS)
def test_trailing_bytes_warn_alike_in_every_format(tmp_path, fmt):
    verts = np.eye(3)
    clean = _write(tmp_path / "c.ply", fmt, verts, faces=[[0, 1, 2]])
    size = clean.stat().st_size
    padding = b"\n \t\r\n" + (b"\0\0\0" if fmt != "ascii" else b"")
    assert (
        _read_quiet(_write(tmp_path / "pad.ply", fmt, verts, faces=[[0, 1, 2]], tail=padding)).triangle_count
        == 1
    )
    p = _write(tmp_path / "junk.ply", fmt, verts, faces=[[0, 1, 2]], tail=b"\n\nEXTRA data\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = read_ply(p)
    assert m.triangle_count == 1
    (w,) = [c.message for c in caught]
    assert isinstance(w, PlyWarning) and isinstance(w, UserWarning)
    assert w.offset == size + 2 and w.path == str(p)
    assert str(w).startswith(
        f"{p}: ignored 11 trailing bytes after the last element, starting 'EXTRA data\\n'"
    )
    assert f"byte offset {size + 2})" in str(w)
    if fmt == "ascii":
        # body lines: 3 vertices, 1 face, 2 empty lines, then the junk
        line = read_ply_header(p).header_lines + 7
        assert w.line == line and f"(at line {line}, byte offset" in str(w)
    else:
        assert w.line is None and "line" not in str(w).removeprefix(str(p))


# --------------------------------------------------------------------------------------------
# What the reader skips


def test_unused_parts_from_the_header(tmp_path):
    p = tmp_path / "u.ply"
    p.write_text(
        "\n".join(
            [
                "ply",
                "format ascii 1.0",
                "element vertex 1",
                "property float x",
                "property float y",
                "property float z",
                "property float confidence",
                "property float nx",
                "property float ny",
                "property uchar red",
                "property uchar green",
                "property uchar blue",
                "property uchar diffuse_red",
                "property uchar diffuse_green",
                "property uchar diffuse_blue",
                "property uchar alpha",
                "element edge 12",
                "property int vertex1",
                "property int vertex2",
                "element face 0",
                "property list uchar int vertex_indices",
                "property list uchar int vertex_index",
                "property uchar flags",
                "element tristrips 0",
                "property list int int vertex_indices",
                "property float weight",
                "element material 1",
                "property uchar ambient_red",
                "end_header",
                "0 0 0 1 0 0 1 2 3 4 5 6 7",
            ]
            + ["0 1"] * 12
            + ["9"]
        )
        + "\n"
    )
    unused = unused_parts(read_ply_header(p))
    assert [(e.name, e.count) for e in unused.elements] == [("edge", 12), ("material", 1)]
    assert [(el, q.name) for el, q in unused.properties] == [
        ("vertex", "confidence"),
        ("vertex", "nx"),
        ("vertex", "ny"),
        ("vertex", "diffuse_red"),
        ("vertex", "diffuse_green"),
        ("vertex", "diffuse_blue"),
        ("face", "vertex_index"),
        ("face", "flags"),
        ("tristrips", "weight"),
    ]
    assert unused
    m = read_ply(p)  # the reader agrees: red/green/blue/alpha are the colors it used
    np.testing.assert_array_equal(m.colors, [[1, 2, 3, 7]])
    assert m.normals is None
    clean = tmp_path / "clean.ply"
    write_ply(clean, np.eye(3), [[0, 1, 2]], normals=np.eye(3), colors=np.full((3, 3), 9, np.uint8))
    assert not unused_parts(read_ply_header(clean))


def _cli(*args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "parrender.cli", *args], capture_output=True, text=True, timeout=120, **kw
    )


def _extras_ply(tmp_path: Path) -> Path:
    """A small mesh with vertex properties and elements the reader skips."""
    p = tmp_path / "extras.ply"
    p.write_text(
        "\n".join(
            [
                "ply",
                "format ascii 1.0",
                "element vertex 4",
                "property float x",
                "property float y",
                "property float z",
                "property float confidence",
                "property float intensity",
                "element face 2",
                "property list uchar int vertex_indices",
                "property uchar flags",
                "element edge 12",
                "property int vertex1",
                "property int vertex2",
                "element material 1",
                "property uchar id",
                "end_header",
                "0 0 0 1 1",
                "1 0 0 1 1",
                "0 1 0 1 1",
                "1 1 1 1 1",
                "3 0 1 2 0",
                "3 1 3 2 0",
            ]
            + ["0 1"] * 12
            + ["5"]
        )
        + "\n"
    )
    return p


def test_info_lists_what_was_skipped_also_on_a_cache_hit(tmp_path):
    p = _extras_ply(tmp_path)
    env = dict(os.environ, PARRENDER_CACHE_DIR=str(tmp_path / "cache"))
    for hit in (False, True):
        proc = _cli("info", str(p), env=env)
        assert proc.returncode == 0, proc.stderr
        (line,) = [ln for ln in proc.stdout.splitlines() if ln.startswith("skipped")]
        assert line == (
            "skipped      elements edge (12), material (1); vertex properties confidence, intensity; "
            "face properties flags"
        ), line
        assert f"({'hit' if hit else 'built'}" in proc.stdout
        proc = _cli("info", str(p), "--json", env=env)
        assert proc.returncode == 0, proc.stderr
        info = json.loads(proc.stdout)
        assert info["cache"]["hit"] and info["drawable"] and info["source_triangles"] == 2
        assert info["skipped"] == {
            "elements": [{"name": "edge", "count": 12}, {"name": "material", "count": 1}],
            "properties": [
                {"element": "vertex", "name": "confidence", "type": "float32"},
                {"element": "vertex", "name": "intensity", "type": "float32"},
                {"element": "face", "name": "flags", "type": "uint8"},
            ],
        }


def test_info_lists_nothing_when_nothing_is_skipped(tmp_path):
    p = tmp_path / "clean.ply"
    write_ply(p, np.eye(3), [[0, 1, 2]])
    for model in (str(p), "synth:sphere:500"):
        proc = _cli("info", model, "--no-cache")
        assert proc.returncode == 0, proc.stderr
        assert proc.stdout.count("\nskipped ") == 0 and "\ncache " in proc.stdout
        proc = _cli("info", model, "--no-cache", "--json")
        assert json.loads(proc.stdout)["skipped"] == {"elements": [], "properties": []}


def test_info_warns_in_one_line_about_trailing_bytes(tmp_path):
    p = _write(
        tmp_path / "junk.ply", "binary_little_endian", np.eye(3), faces=[[0, 1, 2]], tail=b"\0\0GARBAGE"
    )
    proc = _cli("info", str(p), "--no-cache")
    assert proc.returncode == 0, proc.stderr
    offset = p.stat().st_size - 7
    assert proc.stderr == (
        f"parrender: warning: {p}: ignored 7 trailing bytes after the last element, "
        f"starting 'GARBAGE' (at byte offset {offset})\n"
    ), proc.stderr


POINT_CLOUDS = {
    "cloud": [
        "element vertex 3",
        "property float x",
        "property float y",
        "property float z",
        "property float intensity",
        "end_header",
        "0 0 0 1",
        "2 0 -1 1",
        "0 3 0.5 1",
    ],
    "no_faces": [
        "element vertex 3",
        "property float x",
        "property float y",
        "property float z",
        "property float intensity",
        "element face 0",
        "property list uchar int vertex_indices",
        "end_header",
        "0 0 0 1",
        "2 0 -1 1",
        "0 3 0.5 1",
    ],
    "range_grid": [
        "obj_info num_cols 2",
        "obj_info num_rows 2",
        "element range_grid 4",
        "property list uchar int vertex_indices",
        "element vertex 3",
        "property float x",
        "property float y",
        "property float z",
        "property float intensity",
        "end_header",
        "1 0",
        "1 1",
        "0",
        "1 2",
        "0 0 0 1",
        "2 0 -1 1",
        "0 3 0.5 1",
    ],
}


@pytest.mark.parametrize("kind", list(POINT_CLOUDS))
def test_info_describes_a_file_with_nothing_to_draw(tmp_path, kind):
    p = tmp_path / "m.ply"  # (a name that mentions no element)
    p.write_text("\n".join(["ply", "format ascii 1.0"] + POINT_CLOUDS[kind]) + "\n")
    proc = _cli("info", str(p))
    assert proc.returncode == 0 and not proc.stderr, proc.stderr
    out = proc.stdout
    assert "3 vertices, no triangles: nothing to draw" in out
    assert "bounds       min (0, 0, -1)  max (2, 3, 0.5)" in out
    used = {"cloud": "vertex (3)", "no_faces": "vertex (3), face (0)", "range_grid": "vertex (3)"}[kind]
    assert f"used         {used}\n" in out
    skipped = "elements range_grid (4); " if kind == "range_grid" else ""
    assert f"skipped      {skipped}vertex properties intensity\n" in out
    assert out.count("range_grid") == (kind == "range_grid")  # each element named once
    info = json.loads(_cli("info", str(p), "--json").stdout)
    assert info["drawable"] is False and info["source_vertices"] == 3 and info["source_triangles"] == 0
    assert info["world_bounds"] == [[0, 0, -1], [2, 3, 0.5]]
    assert [e["name"] for e in info["elements"]] == [e.name for e in read_ply_header(p).elements]
    assert [e["name"] for e in info["skipped"]["elements"]] == (
        ["range_grid"] if kind == "range_grid" else []
    )
    assert not list(tmp_path.glob("*.prcache"))  # nothing was built, nothing cached
    # render and bench still refuse, in the one line that names what the file holds
    for args in (
        ["render", str(p), "-o", str(tmp_path / "x.png")],
        ["bench", str(p), "--frames", "1", "--no-engine"],
    ):
        proc = _cli(*args)
        assert proc.returncode == 2, (args, proc.stderr)
        (line,) = proc.stderr.strip().splitlines()
        assert line.startswith(f"parrender: error: {p}: 3 vertices and no triangles to draw (elements: "), (
            line
        )
        assert not (tmp_path / "x.png").exists()


def test_info_on_an_empty_vertex_element(tmp_path):
    p = tmp_path / "empty.ply"
    write_ply(p, np.zeros((0, 3)))
    proc = _cli("info", str(p), "--json")
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert info["source_vertices"] == 0 and info["world_bounds"] is None


def test_tristrips_only_file_loads_and_renders(tmp_path, egl):
    w, h = 6, 4
    rows, tris = _grid_strips(w, h)
    p = _write(tmp_path / "strips.ply", "binary_little_endian", _grid(w, h), strips=rows)
    info = json.loads(_cli("info", str(p), "--no-cache", "--json").stdout)
    assert info["source_triangles"] == len(tris) and info["skipped"]["elements"] == []
    proc = _cli("render", str(p), "--no-cache", "-o", str(tmp_path / "s.png"), "--size", "64x48")
    assert proc.returncode == 0, proc.stderr
    assert f"{len(tris)} triangles drawn" in proc.stdout and (tmp_path / "s.png").stat().st_size > 0
