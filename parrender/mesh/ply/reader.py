"""``read_ply``: header, layout and limits, then the binary or ascii body, assembled into a ``Mesh``.

Decisions
---------
* After the last declared element, whitespace (in ascii also VT and FF, in binary also NUL
  padding) is ignored silently: exporters often add a newline or pad. Any other trailing bytes,
  ascii or binary alike, are ignored with a ``PlyWarning`` naming the file, the number of bytes
  from the first non-whitespace one and its byte offset (ascii: and line), rather than a
  ``PlyError``: everything the header declared was read and checked, so the mesh is whole, and
  refusing it would make a model unusable for junk that a reader cannot interpret anyway.
  ``read_ply`` warns on every read of such a file; through ``load_model`` that is on a kd-tree
  cache miss only.
* With both a ``face`` and a ``tristrips`` element, face triangles come first, then strip
  triangles, whatever their order in the file.
* Colors become RGBA uint8: integers as they are (uint16 scaled), floats scaled from [0, 1] with
  rounding and clipping (NaN as 0); alpha 255 when the file has none.
* ``Mesh.comments`` holds the header's ``comment`` texts followed by its ``obj_info`` texts, the
  latter prefixed ``"obj_info "`` so that ``write_ply`` writes them back as obj_info lines.
* Hostile input (``scripts/fuzz_ply.py`` mutates real files and checks that every read returns,
  with at most a ``PlyWarning``, or raises ``PlyError``, within time and 64x-the-file-size memory
  bounds): counts are checked against the file size and the machine's memory before anything is
  allocated (``limits.py``).
"""

from __future__ import annotations

import dataclasses
import mmap
import os
import warnings
from pathlib import Path

import numpy as np

from ..mesh import Mesh
from .ascii import read_ascii
from .binary import read_binary
from .errors import PlyError, PlyWarning
from .header import PlyHeader, read_ply_header
from .layout import mesh_layout
from .limits import check_capacity, check_memory, read_bytes, triangle_estimate


def _map(path) -> np.ndarray:
    """The whole file as a uint8 array over a read-only mapping (empty for an empty file)."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            return np.zeros(0, np.uint8)
        # the array keeps the mapping alive; it is read-only, and everything returned is a copy
        m = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    return np.frombuffer(m, dtype=np.uint8)


def _to_uint8_colors(raw: list[np.ndarray], types: list[str], n: int) -> np.ndarray:
    """RGBA uint8 (n, 4) from color columns of the declared ``types`` (alpha 255 when absent)."""
    out = np.empty((n, 4), np.uint8)
    out[:, 3] = 255
    for k, (a, t) in enumerate(zip(raw, types)):
        if t == "uint8":
            out[:, k] = a
            continue
        a = np.asarray(a, dtype=np.float64)
        # a huge float color overflows to inf when scaled; the clip makes it 255 as intended
        with np.errstate(over="ignore", invalid="ignore"):
            if t.startswith("float"):
                a = np.nan_to_num(a, nan=0.0) * 255.0
            elif t == "uint16":
                a = a * (255.0 / 65535.0)
            out[:, k] = np.clip(np.rint(a), 0, 255)
    return out


def _faces_then_strips(faces: np.ndarray, strips: np.ndarray) -> np.ndarray:
    """Face triangles first, then strip triangles, whatever their order in the file."""
    # the usual file has one of the two: return it as it is rather than copy it
    if not strips.shape[0]:
        return faces
    if not faces.shape[0]:
        return strips
    return np.concatenate([faces, strips])


def _warn_trailing(h: PlyHeader, buf: np.ndarray, start: int, line: int | None) -> None:
    """Warn (``PlyWarning``, naming the file) about bytes from ``start`` that no element holds."""
    n = buf.shape[0] - start
    if n <= 0:
        return
    sample = bytes(buf[start : start + 20]).decode("latin-1") + ("..." if n > 20 else "")
    warnings.warn(
        PlyWarning(
            h.path,
            f"ignored {n:,} trailing byte{'s' if n != 1 else ''} after the last element, starting {sample!r}",
            line=line,
            offset=start,
        ),
        stacklevel=3,
    )


def read_ply(path, *, reserve_bytes_per_triangle: int = 0) -> Mesh:
    """Read a PLY file into a ``Mesh``.

    Positions come back float64 (N, 3), triangles int32 (M, 3) (int64 when N >= 2**31), normals
    float32 (N, 3) if the file has nx/ny/nz, colors uint8 (N, 4) RGBA if it has red/green/blue
    (alpha 255 when absent; float colors scaled from [0, 1] with rounding and clipping). Polygons
    are fan-triangulated; a ``tristrips`` element's strips follow the faces' triangles. Raises
    ``PlyError`` for any malformed input, warns (``PlyWarning``) about non-whitespace bytes after
    the last element (see the module docstring for what is accepted).

    Before anything is allocated, a file is refused (``PlyError``, one line) when the arrays it
    would be read into, plus ``reserve_bytes_per_triangle`` per triangle for what the caller does
    next (``model.load_model`` builds a kd-tree), need more memory than the machine has available.
    """
    h = read_ply_header(path)
    lay = mesh_layout(h)
    check_capacity(h)
    then = reserve_bytes_per_triangle * triangle_estimate(h, lay)
    check_memory(h, lay, read_bytes(h, lay) + then, "to read and build" if then else "to read")
    try:
        buf = _map(path)
    except (OSError, ValueError) as e:  # removed since the header was read, or not mappable
        raise PlyError(h.path, f"cannot map the file: {e}") from None
    h = dataclasses.replace(h, file_size=int(buf.shape[0]))
    body = (read_binary if h.is_binary else read_ascii)(h.path, h, lay, buf)
    _warn_trailing(h, buf, body.tail_offset, body.tail_line)
    colors = None
    if body.color_columns is not None:
        colors = _to_uint8_colors(
            body.color_columns, [lay.vertex.prop(c).type for c in lay.colors], lay.vertex.count
        )
    comments = list(h.comments) + [f"obj_info {o}" for o in h.obj_info]
    return Mesh(
        positions=body.positions,
        triangles=_faces_then_strips(body.faces, body.strips),
        normals=body.normals,
        colors=colors,
        name=Path(path).stem,
        comments=comments,
    )
