"""PLY reading and writing: fast, validating, without a per-triangle Python loop.

Public API
----------
``read_ply(path) -> Mesh``
    ascii, binary_little_endian and binary_big_endian files; any PLY scalar type (and the
    ``int8``..``float64`` aliases) for every property; optional ``nx ny nz`` normals; optional
    ``red green blue [alpha]`` colors (``diffuse_*`` accepted too) as integers or floats in [0, 1];
    faces from a ``vertex_indices`` or ``vertex_index`` list with any integer count and index
    types, polygons fan-triangulated as ``(v0, vi, vi+1)``; triangle strips from a ``tristrips``
    element's list of the same name; extra properties and extra elements (with or without list
    properties, anywhere in the file) are skipped. No face or tristrips element gives a point
    cloud with 0 triangles.
``read_ply_header(path) -> PlyHeader``
    the parsed header only (format, elements with counts and properties, comments, header length).
``unused_parts(header) -> PlyUnused``
    the elements and properties ``read_ply`` skips, decided from the header alone.
``write_ply(path, mesh | positions, triangles=None, ...)``
    binary little-endian by default (also big-endian and ascii), written atomically.
``PlyError``
    every malformed-input failure, and a file the machine's memory cannot hold; the message
    names the file, what is wrong and where.
``PlyWarning``
    a ``UserWarning`` for what a readable file holds that is ignored (data after the last
    element); the message names the file, how many bytes and where they start.

Modules, one job each
---------------------
``header``   the header's parsed form and its parser.
``layout``   which elements and properties make the mesh (from the header alone), and
             ``PlyBody``, what a body reader returns.
``limits``   counts the file or the machine's memory cannot hold, refused before allocating.
``binary``   the binary body: fixed-stride views over the mapped file, numba walks otherwise.
``ascii``    the ascii body: a numba tokenizer straight from the mapped bytes.
``reader``   ``read_ply``: the steps above in order, assembled into a ``Mesh``.
``writer``   ``write_ply``.
``errors``, ``types``   the error and warning classes; the scalar type tables.
Each module's docstring holds the design decisions of its part.
"""

from .errors import PlyError, PlyWarning
from .header import PlyElementInfo, PlyHeader, PlyPropertyInfo, read_ply_header
from .layout import PlyUnused, unused_parts
from .reader import read_ply
from .writer import write_ply

__all__ = [
    "PlyElementInfo",
    "PlyError",
    "PlyHeader",
    "PlyPropertyInfo",
    "PlyUnused",
    "PlyWarning",
    "read_ply",
    "read_ply_header",
    "unused_parts",
    "write_ply",
]
