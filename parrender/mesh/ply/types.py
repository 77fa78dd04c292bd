"""PLY scalar types: the canonical names, the spellings a header may use, sizes and kernel codes.

A header may name a type the PLY 1.0 way (``char`` .. ``double``) or by its size (``int8`` ..
``float64``); both map to one canonical name, which the writer turns back into the PLY 1.0
spelling. The body kernels take property types as small integer codes (``CANON[name][0]``), which
index their per-type tables.
"""

from __future__ import annotations

CANON = {
    "int8": (0, "i1", 1),
    "uint8": (1, "u1", 1),
    "int16": (2, "i2", 2),
    "uint16": (3, "u2", 2),
    "int32": (4, "i4", 4),
    "uint32": (5, "u4", 4),
    "float32": (6, "f4", 4),
    "float64": (7, "f8", 8),
}
"""Canonical name -> (kernel type code, numpy type char, size in bytes), in code order."""

ALIASES = {
    "char": "int8",
    "uchar": "uint8",
    "short": "int16",
    "ushort": "uint16",
    "int": "int32",
    "uint": "uint32",
    "float": "float32",
    "double": "float64",
    **{k: k for k in CANON},
}
"""Every type name a header may use -> its canonical name."""

PLY_NAME = {
    "int8": "char",
    "uint8": "uchar",
    "int16": "short",
    "uint16": "ushort",
    "int32": "int",
    "uint32": "uint",
    "float32": "float",
    "float64": "double",
}
"""Canonical name -> the PLY 1.0 spelling the writer uses."""

FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
"""The ``format`` values of a PLY header."""
