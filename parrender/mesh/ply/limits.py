"""What a header's counts demand, checked before anything is allocated for them.

Two refusals, both from the header alone: counts the file cannot hold (``check_capacity``: a
truncated file, or a hostile count that would make the reader allocate gigabytes for a small
file), and counts the machine cannot hold (``check_memory``: a 20 GB scan on a 24 GB machine),
refused with one line naming the file, the estimate and the memory available
(``budget.memory_refusal``). Memory is estimated from the vertex count and the triangles the
header implies: one per face at least, and for ``tristrips`` one per list item after a strip's
first two, with the items counted from the bytes the element can occupy.
"""

from __future__ import annotations

import numpy as np

from ..budget import memory_refusal
from .errors import PlyError
from .header import PlyElementInfo, PlyHeader
from .layout import MeshLayout
from .types import CANON


def _min_record_size(h: PlyHeader, el: PlyElementInfo) -> int:
    """Bytes (binary) or characters (ascii) a record needs at least, with every list empty."""
    if not h.is_binary:
        # an ascii value needs at least a digit and a separator
        return 2 * len(el.properties)
    return sum(CANON[p.count_type][2] if p.is_list else p.size for p in el.properties)


def check_capacity(h: PlyHeader) -> None:
    """Refuse counts the file cannot hold, before allocating anything for them."""
    avail = h.file_size - h.header_length
    need = 0
    for el in h.elements:
        # lists count as empty, so that a face list shorter than 3 gets its own, precise error;
        # the last ascii line may lack its newline
        per = _min_record_size(h, el)
        need += el.count * per - (1 if (not h.is_binary and el.count and per) else 0)
        if need > avail:
            unit = "bytes" if h.is_binary else "characters"
            raise PlyError(
                h.path,
                f"truncated, or a count the file cannot hold: element {el.name!r} "
                f"declares {el.count} records, which with the elements before it need "
                f"at least {need} {unit}, but only {avail} bytes follow the header",
                line=el.line,
                offset=h.file_size if h.is_binary else None,
            )


def triangle_estimate(h: PlyHeader, lay: MeshLayout) -> int:
    """Triangles the file's faces and strips give: a face at least one, a strip list item after
    the strip's first two at most one (items counted from the bytes the element can occupy,
    which in a strip file are nearly all of the file)."""
    triangles = lay.face.count if lay.face is not None and lay.face_list >= 0 else 0
    el = lay.strips
    if el is None or lay.strip_list < 0 or not el.count:
        return triangles
    others = sum(e.count * _min_record_size(h, e) for e in h.elements if e is not el)
    room = h.file_size - h.header_length - others - el.count * _min_record_size(h, el)
    if h.is_binary:
        item = el.properties[lay.strip_list].size
    else:
        # a strip index is a token of up to the digits of the largest index, plus a separator
        item = len(str(max(lay.vertex.count - 1, 0))) + 1
    return triangles + max(0, room // item - 2 * el.count)


def read_bytes(h: PlyHeader, lay: MeshLayout) -> int:
    """Bytes of the arrays ``read_ply`` returns for this header: float64 positions, float32
    normals, RGBA colors per vertex, and three indices per estimated triangle."""
    nverts = lay.vertex.count
    per_vertex = 24 + (12 if lay.normals else 0) + (4 if lay.colors else 0)
    index = np.dtype(np.int32 if nverts < 2**31 else np.int64).itemsize
    return nverts * per_vertex + 3 * index * triangle_estimate(h, lay)


def check_memory(h: PlyHeader, lay: MeshLayout, need: int, doing: str) -> None:
    """Refuse the file when ``need`` bytes (estimated from ``h``) exceed the memory available;
    ``doing`` says what for (``"to read"``). One line: the file, its counts, the estimate, the limit."""
    refusal = memory_refusal(need, doing)
    if refusal:
        raise PlyError(
            h.path,
            f"{lay.vertex.count:,} vertices and about {triangle_estimate(h, lay):,} triangles {refusal}",
        )
