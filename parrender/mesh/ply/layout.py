"""What of a PLY file makes the mesh, decided from the header alone, and what a body reader returns.

The ``vertex`` element must have scalar x/y/z; nx/ny/nz are used when all three are present, and
the first complete color set (``red green blue [alpha]``, else ``diffuse_*``). Triangles come from
the ``vertex_indices`` (or ``vertex_index``) list of a ``face`` element and of a ``tristrips``
element; ``tristrips`` is held to the rules of ``face``: records but no index list, a scalar or a
float list are errors. Everything else (extra properties, extra elements anywhere in the file, with
or without lists) is skipped; the body readers validate skipped elements only as far as reading
past them requires (binary) or as far as their tokens are numbers of the declared types (ascii).
No face or tristrips element gives a point cloud with 0 triangles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import PlyError
from .header import PlyElementInfo, PlyHeader, PlyPropertyInfo

FACE_LISTS = ("vertex_indices", "vertex_index")
"""Names of the vertex index list of a ``face`` or ``tristrips`` element, in order of preference."""


@dataclass(frozen=True)
class MeshLayout:
    """Which parts of a file make the mesh, as ``read_ply`` will read them."""

    vertex: PlyElementInfo
    face: PlyElementInfo | None
    face_list: int  # index of the vertex_indices property in face.properties, -1 if none
    columns: dict  # property name -> output column (ascii) / field to extract (binary)
    normals: tuple | None
    colors: tuple | None
    strips: PlyElementInfo | None = None
    strip_list: int = -1  # as face_list, for the tristrips element


def _index_list(p: str, el: PlyElementInfo | None) -> int:
    """Index of ``el``'s vertex index list property (-1 if none), checked to be an integer list."""
    if el is None:
        return -1
    k = next((k for want in FACE_LISTS for k, prop in enumerate(el.properties) if prop.name == want), -1)
    if k < 0:
        if el.count:
            raise PlyError(
                p, f"{el.name} element has no 'vertex_indices' or 'vertex_index' property", line=el.line
            )
        return -1
    prop = el.properties[k]
    if not prop.is_list:
        raise PlyError(p, f"{el.name} property {prop.name!r} must be a list", line=prop.line)
    if prop.type.startswith("float"):
        raise PlyError(p, f"{el.name} indices have non-integer type {prop.type!r}", line=prop.line)
    return k


def mesh_layout(h: PlyHeader) -> MeshLayout:
    """The layout ``read_ply`` reads from a file with header ``h``; ``PlyError`` if it holds no mesh."""
    p = h.path
    v = h.element("vertex")
    if v is None:
        raise PlyError(p, "no 'vertex' element in the header (missing x/y/z)", line=h.header_lines)
    for prop in v.properties:
        if prop.is_list:
            raise PlyError(
                p,
                f"vertex property {prop.name!r} is a list; vertex properties must be scalars",
                line=prop.line,
            )
    missing = [c for c in "xyz" if v.prop(c) is None]
    if missing:
        raise PlyError(p, f"vertex element lacks {'/'.join(missing)}", line=v.line)
    columns = {"x": 0, "y": 1, "z": 2}
    normals = None
    if all(v.prop(c) is not None for c in ("nx", "ny", "nz")):
        normals = ("nx", "ny", "nz")
    colors = None
    for prefix in ("", "diffuse_"):
        names = [prefix + c for c in ("red", "green", "blue")]
        if all(v.prop(c) is not None for c in names):
            if v.prop(prefix + "alpha") is not None:
                names.append(prefix + "alpha")
            colors = tuple(names)
            break
    for name in (normals or ()) + (colors or ()):
        columns[name] = len(columns)
    face = h.element("face")
    strips = h.element("tristrips")
    return MeshLayout(v, face, _index_list(p, face), columns, normals, colors, strips, _index_list(p, strips))


@dataclass(frozen=True)
class PlyUnused:
    """What ``read_ply`` skips in a file: whole elements, and properties of the elements it reads.

    ``properties`` holds (element name, property) pairs in file order.
    """

    elements: tuple[PlyElementInfo, ...]
    properties: tuple[tuple[str, PlyPropertyInfo], ...]

    def __bool__(self) -> bool:
        """Whether anything is skipped."""
        return bool(self.elements or self.properties)


def unused_parts(header: PlyHeader) -> PlyUnused:
    """The elements and properties of ``header`` that ``read_ply`` does not use.

    Decided from the header alone (the same layout ``read_ply`` chooses), so it also answers for a
    model whose kd-tree comes from the cache. Used: x/y/z, nx/ny/nz when all three are present,
    the first complete color set (red/green/blue[/alpha], else diffuse_*), the index list of
    ``face`` and of ``tristrips``. Raises ``PlyError`` where ``read_ply`` would refuse the header.
    """
    lay = mesh_layout(header)
    used = {lay.vertex.name: set(lay.columns)}
    for el, k in ((lay.face, lay.face_list), (lay.strips, lay.strip_list)):
        if el is not None:
            used[el.name] = {el.properties[k].name} if k >= 0 else set()
    return PlyUnused(
        elements=tuple(e for e in header.elements if e.name not in used),
        properties=tuple(
            (e.name, q)
            for e in header.elements
            if e.name in used
            for q in e.properties
            if q.name not in used[e.name]
        ),
    )


@dataclass(frozen=True)
class PlyBody:
    """What a body reader (binary or ascii) read for a ``MeshLayout``.

    ``positions`` float64 (N, 3); ``faces`` and ``strips`` the triangles of the ``face`` and the
    ``tristrips`` element (int32, int64 from 2**31 vertices), each (M, 3); ``normals`` float32
    (N, 3) or None; ``color_columns`` the layout's color properties as read (declared types),
    or None; ``tail_offset`` (and for ascii ``tail_line``) where data after the last element
    would start.
    """

    positions: np.ndarray
    faces: np.ndarray
    strips: np.ndarray
    normals: np.ndarray | None
    color_columns: list[np.ndarray] | None
    tail_offset: int
    tail_line: int | None
