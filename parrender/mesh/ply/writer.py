"""``write_ply``: a triangle mesh as binary (either byte order) or ascii PLY, replaced atomically."""

from __future__ import annotations

import numpy as np

from ...fileio import atomic_write
from ..mesh import Mesh
from .types import ALIASES, CANON, FORMATS, PLY_NAME


def write_ply(
    path,
    mesh_or_positions,
    triangles=None,
    *,
    normals=None,
    colors=None,
    comments=None,
    format: str = "binary_little_endian",
    position_type: str = "float32",
) -> None:
    """Write a triangle mesh as PLY.

    ``mesh_or_positions`` is a ``Mesh`` or an (N, 3) position array (then ``triangles`` is the
    (M, 3) index array, default none). ``normals`` (N, 3), ``colors`` (N, 3|4, uint8, or floats in
    [0, 1]) and ``comments`` replace the Mesh's when given. ``format`` is ``binary_little_endian``
    (default), ``binary_big_endian`` or ``ascii``; ``position_type`` ``float32`` (default) or
    ``float64``. Faces are written as ``list uchar int vertex_indices`` (``uint`` indices beyond
    2**31 vertices). Alpha is written only when some alpha is not 255. The file replaces ``path``
    atomically (``fileio.atomic_write``): a reader sees the old file or the new one, never a part.
    """
    if isinstance(mesh_or_positions, Mesh):
        m = mesh_or_positions
        if triangles is not None:
            raise TypeError("pass triangles either in the Mesh or as an argument, not both")
        positions, triangles = m.positions, m.triangles
        normals = m.normals if normals is None else normals
        colors = m.colors if colors is None else colors
        comments = m.comments if comments is None else comments
    else:
        positions = mesh_or_positions
    if format not in FORMATS:
        raise ValueError(f"unknown PLY format {format!r}")
    ptype = ALIASES.get(position_type)
    if ptype not in ("float32", "float64"):
        raise ValueError(f"position_type must be float32 or float64, not {position_type!r}")
    positions = np.asarray(positions)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions must be (N, 3), got {positions.shape}")
    n = positions.shape[0]
    if not np.isfinite(positions).all():
        raise ValueError("positions must be finite (read_ply rejects NaN/Inf coordinates)")
    if ptype == "float32" and n:
        with np.errstate(over="ignore"):
            if not np.isfinite(positions.astype(np.float32)).all():
                raise ValueError("positions exceed the float32 range; use position_type='float64'")
    tris = np.zeros((0, 3), np.int64) if triangles is None else np.asarray(triangles)
    if tris.ndim != 2 or tris.shape[1] != 3 or not np.issubdtype(tris.dtype, np.integer):
        raise ValueError(f"triangles must be an integer (M, 3) array, got {tris.dtype} {tris.shape}")
    if tris.size and (tris.min() < 0 or tris.max() >= n):
        raise ValueError(f"triangle indices must lie in [0, {n})")
    if normals is not None:
        normals = np.asarray(normals)
        if normals.shape != (n, 3):
            raise ValueError(f"normals must be ({n}, 3), got {normals.shape}")
    if colors is not None:
        colors = np.asarray(colors)
        if colors.ndim != 2 or colors.shape[0] != n or colors.shape[1] not in (3, 4):
            raise ValueError(f"colors must be ({n}, 3) or ({n}, 4), got {colors.shape}")
        if colors.dtype != np.uint8:
            c = colors.astype(np.float64)
            if np.issubdtype(colors.dtype, np.floating):
                c = np.nan_to_num(c) * 255.0
            colors = np.clip(np.rint(c), 0, 255).astype(np.uint8)
        if colors.shape[1] == 4 and (colors[:, 3] == 255).all():
            colors = colors[:, :3]
    itype = "int32" if n < 2**31 else "uint32"

    bo = {"binary_big_endian": ">"}.get(format, "<")
    vfields = [(c, bo + CANON[ptype][1]) for c in "xyz"]
    if normals is not None:
        vfields += [(c, bo + "f4") for c in ("nx", "ny", "nz")]
    if colors is not None:
        vfields += [(c, "u1") for c in ("red", "green", "blue", "alpha")[: colors.shape[1]]]
    vdt = np.dtype(vfields)
    vert = np.empty(n, vdt)
    for k, c in enumerate("xyz"):
        vert[c] = positions[:, k]
    if normals is not None:
        for k, c in enumerate(("nx", "ny", "nz")):
            vert[c] = normals[:, k]
    if colors is not None:
        for k, c in enumerate(("red", "green", "blue", "alpha")[: colors.shape[1]]):
            vert[c] = colors[:, k]

    lines = ["ply", f"format {format} 1.0"]
    for c in comments or ():
        c = " ".join(str(c).split())  # a newline in a comment would end the header line
        if c.startswith("obj_info "):
            lines.append(c)
        else:
            lines.append(f"comment {c}" if c else "comment")
    lines.append(f"element vertex {n}")
    lines += [f"property {PLY_NAME[ALIASES[dt.base.name]]} {name}" for name, (dt, _) in vdt.fields.items()]
    lines.append(f"element face {tris.shape[0]}")
    lines.append(f"property list uchar {PLY_NAME[itype]} vertex_indices")
    lines.append("end_header")
    header = ("\n".join(lines) + "\n").encode("ascii", "replace")

    with atomic_write(path, durable=False) as f:
        f.write(header)
        if format == "ascii":
            _write_ascii_body(f, vert, tris)
        else:
            f.write(vert.tobytes())
            fdt = np.dtype([("n", "u1"), ("v", bo + CANON[itype][1], (3,))])
            faces = np.empty(tris.shape[0], fdt)
            faces["n"] = 3
            faces["v"] = tris
            f.write(faces.tobytes())


def _write_ascii_body(f, vert: np.ndarray, tris: np.ndarray) -> None:
    """Vertex records (floats with round-trip precision) and triangle records, in chunks."""
    fmts = []
    for dt, _ in vert.dtype.fields.values():
        fmts.append("%d" if dt.kind == "u" else ("%.9g" if dt.itemsize == 4 else "%.17g"))
    row = " ".join(fmts) + "\n"
    cols = [vert[name].tolist() for name in vert.dtype.names]
    chunk = 65536
    for s in range(0, vert.shape[0], chunk):
        part = list(zip(*(c[s : s + chunk] for c in cols)))
        f.write("".join(row % r for r in part).encode())
    for s in range(0, tris.shape[0], chunk):
        f.write("".join("3 {} {} {}\n".format(*t) for t in tris[s : s + chunk].tolist()).encode())
