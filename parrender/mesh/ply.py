"""PLY reading and writing: fast, validating, without a per-triangle Python loop.

Public API
----------
``read_ply(path) -> Mesh``
    ascii, binary_little_endian and binary_big_endian files; any PLY scalar type (and the
    ``int8``..``float64`` aliases) for every property; optional ``nx ny nz`` normals; optional
    ``red green blue [alpha]`` colors (``diffuse_*`` accepted too) as integers or floats in [0, 1];
    faces from a ``vertex_indices`` or ``vertex_index`` list with any integer count and index
    types, polygons fan-triangulated as ``(v0, vi, vi+1)``; triangle strips from a ``tristrips``
    element's list of the same name (see Decisions); extra properties and extra elements (with
    or without list properties, anywhere in the file) are skipped. No face or tristrips element
    gives a point cloud with 0 triangles.
``read_ply_header(path) -> PlyHeader``
    the parsed header only (format, elements with counts and properties, comments, header length).
``unused_parts(header) -> PlyUnused``
    the elements and properties ``read_ply`` skips, decided from the header alone.
``write_ply(path, mesh | positions, triangles=None, ...)``
    binary little-endian by default (also big-endian and ascii), written atomically.
``PlyError``
    every malformed-input failure; the message names the file, what is wrong and where.
``PlyWarning``
    a ``UserWarning`` for what a readable file holds that is ignored (data after the last
    element); the message names the file, how many bytes and where they start.

How the body is read
--------------------
Binary elements whose records have a fixed size (only scalars, or lists that all have the same
length) are viewed in place through a structured numpy dtype over the memory-mapped file. A list
element is first *assumed* fixed-stride with the counts found in its first record; the guess is
verified by comparing every count field against it in one vectorized pass, which is exact (record
k starts where the guess says iff records 0..k-1 all had the guessed counts). Only when that fails
does a numba kernel walk the records, in two passes for faces (count the triangles, then fill).
Triangle strips are always walked that way (a strip file typically holds a single record with one
long list, and which strip triangles survive depends on the indices). ASCII bodies are tokenized
by a numba kernel straight from the bytes, strips and fans triangulated as the tokens go by.

Decisions
---------
* ASCII: one record per line (as the spec and plyfile have it); blank lines between records are
  tolerated. Numbers for integer-typed properties must be integer tokens ("3.5" or "3.0" as a
  list count is an error); ``nan``/``inf`` tokens parse, and are then
  rejected if they land in x/y/z. Values are rounded to the declared type (a ``float`` property
  gives float32 precision, as plyfile does), then widened to float64.
* ASCII numbers are converted in numba with Clinger's exact fast path (up to 15-16 significant
  digits, exponents within +-22), and float32 properties also exactly from longer mantissas unless
  a value lies within a few double ulp of a float32 rounding boundary; the remaining values
  (typically full-precision ``%.17g`` doubles) are redone by Python's ``float()``, exact but at
  about a microsecond each.
* After the last declared element, whitespace (space, tab, CR, LF; in ascii also VT and FF, which
  the tokenizer treats as blanks; in binary also NUL padding) is ignored silently: exporters
  often add a newline or pad. Any other trailing bytes, ascii or binary alike, are ignored with a
  ``PlyWarning`` naming the file, the number of bytes from the first non-whitespace one and its
  byte offset (ascii: and line), rather than a ``PlyError``: everything the header declared was
  read and checked, so the mesh is whole, and refusing it would make a model unusable for junk
  that a reader cannot interpret anyway. ``read_ply`` warns on every read of such a file; through
  ``load_model`` that is on a kd-tree cache miss only.
* ``tristrips`` (the Cyberware/Stanford convention): each record's ``vertex_indices`` (or
  ``vertex_index``) list holds strips separated by -1, and each record starts a new strip.
  Triangle i of a strip is ``(s[i], s[i+1], s[i+2])``, the first two swapped for odd i so that
  all keep the strip's orientation; triangles with a repeated vertex (the joints chaining strips)
  are dropped, strips of fewer than 3 indices give none. Other indices are checked as face
  indices are; a negative index other than -1 is an error. An unsigned list cannot hold -1, so
  all its values are indices (4294967295 is out of range, not a restart). With both elements,
  face triangles come first, then strip triangles, whatever their order in the file. The
  element is held to the rules of ``face``: records but no index list, a scalar or a float list
  are errors.
* Extra elements are validated only as far as reading past them requires (binary) or as far as
  their tokens are numbers of the declared types (ascii).
* Header errors report the 1-based header line; binary body errors report the absolute byte
  offset; ascii body errors report the 1-based file line.
* Hostile input (``scripts/fuzz_ply.py`` mutates real files and checks that every read returns,
  with at most a ``PlyWarning``, or raises ``PlyError``, within time and 64x-the-file-size memory
  bounds): an element count of more than 19 digits is a header error (no file holds 10**19
  records), so is a property name with a control character (a NUL could forge the reader's
  internal ``name\\0n`` count fields); a path that is not a regular file (a FIFO would block the
  open) is refused.
* ``Mesh.comments`` holds the header's ``comment`` texts followed by its ``obj_info`` texts, the
  latter prefixed ``"obj_info "`` so that ``write_ply`` writes them back as obj_info lines.
"""

from __future__ import annotations

import dataclasses
import mmap
import os
import stat
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from .mesh import Mesh

__all__ = [
    "PlyError",
    "PlyWarning",
    "PlyHeader",
    "PlyElementInfo",
    "PlyPropertyInfo",
    "PlyUnused",
    "read_ply",
    "read_ply_header",
    "unused_parts",
    "write_ply",
]


MAX_MESSAGE_CHARS = 240
"""Longest error text quoted from a file before it is cut."""


def _where(line: int | None, offset: int | None) -> str:
    """`` (at line L, byte offset P)``, or empty when neither is known."""
    where = []
    if line is not None:
        where.append(f"line {line}")
    if offset is not None:
        where.append(f"byte offset {offset}")
    return f" (at {', '.join(where)})" if where else ""


class PlyWarning(UserWarning):
    """A PLY file was read, but part of it was ignored (so far: data after the last element).

    ``path``, ``line`` (1-based file line, ascii) and ``offset`` (absolute byte offset) are kept as
    attributes; the message repeats them, as ``PlyError``'s does.
    """

    def __init__(self, path, what: str, *, line: int | None = None, offset: int | None = None):
        self.path = str(path)
        self.what = what
        self.line = line
        self.offset = offset
        super().__init__(f"{self.path}: {what}{_where(line, offset)}")


class PlyError(ValueError):
    """A PLY file is malformed or cannot be read as a mesh.

    ``path``, ``line`` (1-based file line, header or ascii body) and ``offset`` (absolute byte
    offset, binary body) are kept as attributes; the message repeats them.
    """

    def __init__(self, path, what: str, *, line: int | None = None, offset: int | None = None):
        self.path = str(path)
        if len(what) > MAX_MESSAGE_CHARS:
            # a hostile file can put a megabyte on one header line: quote the start, not all of it
            what = f"{what[:MAX_MESSAGE_CHARS]}... ({len(what):,} characters in all)"
        self.what = what
        self.line = line
        self.offset = offset
        super().__init__(f"{self.path}: {what}{_where(line, offset)}")


# --------------------------------------------------------------------------------------------
# Types

# canonical name -> (kernel type code, numpy type char, size). The codes index the numba tables.
_CANON = {
    "int8": (0, "i1", 1),
    "uint8": (1, "u1", 1),
    "int16": (2, "i2", 2),
    "uint16": (3, "u2", 2),
    "int32": (4, "i4", 4),
    "uint32": (5, "u4", 4),
    "float32": (6, "f4", 4),
    "float64": (7, "f8", 8),
}
_ALIASES = {
    "char": "int8",
    "uchar": "uint8",
    "short": "int16",
    "ushort": "uint16",
    "int": "int32",
    "uint": "uint32",
    "float": "float32",
    "double": "float64",
}
_ALIASES.update({k: k for k in _CANON})
_PLY_NAME = {"int8": "char", "uint8": "uchar", "int16": "short", "uint16": "ushort",
             "int32": "int", "uint32": "uint", "float32": "float", "float64": "double"}

_INT_LO = np.array([-128, 0, -32768, 0, -(2**31), 0, 0, 0], dtype=np.int64)
_INT_HI = np.array([127, 255, 32767, 65535, 2**31 - 1, 2**32 - 1, 0, 0], dtype=np.int64)
_SIZE = np.array([1, 1, 2, 2, 4, 4, 4, 8], dtype=np.int64)
_P10 = np.array([10.0**k for k in range(23)], dtype=np.float64)

_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
_MAX_HEADER = 1 << 24  # a header is a few KiB; scanning further for end_header is pointless
_FACE_LISTS = ("vertex_indices", "vertex_index")


# --------------------------------------------------------------------------------------------
# Header


@dataclass(frozen=True)
class PlyPropertyInfo:
    """One ``property`` line: ``type`` is the canonical name (``float32``...), for a list the
    item type, with ``count_type`` the list's count type (``None`` for scalars)."""

    name: str
    type: str
    count_type: str | None = None
    line: int = 0

    @property
    def is_list(self) -> bool:
        """Whether this is a ``property list``."""
        return self.count_type is not None

    @property
    def size(self) -> int:
        """Byte size of the scalar, or of one list item."""
        return _CANON[self.type][2]


@dataclass(frozen=True)
class PlyElementInfo:
    """One ``element`` with its declared record count and properties in file order."""

    name: str
    count: int
    properties: tuple[PlyPropertyInfo, ...]
    line: int = 0

    def prop(self, name: str) -> PlyPropertyInfo | None:
        """The property called ``name``, or None."""
        for p in self.properties:
            if p.name == name:
                return p
        return None

    @property
    def has_lists(self) -> bool:
        """Whether any property is a list (records then may differ in size)."""
        return any(p.is_list for p in self.properties)


@dataclass(frozen=True)
class PlyHeader:
    """The parsed header of a PLY file.

    ``header_length`` is the byte offset where the body starts, ``header_lines`` the number of
    header lines (so the ascii body starts on line ``header_lines + 1``).
    """

    path: str
    format: str
    version: str
    elements: tuple[PlyElementInfo, ...]
    comments: tuple[str, ...]
    obj_info: tuple[str, ...]
    header_length: int
    header_lines: int
    file_size: int
    line_ending: str

    @property
    def is_binary(self) -> bool:
        """True for both binary formats."""
        return self.format != "ascii"

    @property
    def byte_order(self) -> str:
        """numpy byte-order character: ``<``, ``>``, or ``=`` for ascii."""
        return {"ascii": "=", "binary_little_endian": "<", "binary_big_endian": ">"}[self.format]

    def element(self, name: str) -> PlyElementInfo | None:
        """The element called ``name``, or None."""
        for e in self.elements:
            if e.name == name:
                return e
        return None


def _canon_type(path, tok: str, line: int, what: str) -> str:
    t = _ALIASES.get(tok)
    if t is None:
        raise PlyError(path, f"unknown {what} type {tok!r}", line=line)
    return t


def read_ply_header(path) -> PlyHeader:
    """Parse only the header of the PLY file at ``path``.

    Checks the header's own syntax (magic, format and version, element and property lines, type
    names, list count types, ``end_header``); does not check that the body fits or that the
    elements describe a mesh (``read_ply`` does). Raises ``PlyError`` with the header line.
    """
    path_s = str(path)
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            # opening a FIFO blocks until someone writes to it; a directory or device is no PLY
            raise PlyError(path_s, "not a regular file")
        size = st.st_size
        f = open(path, "rb")
    except OSError as e:
        raise PlyError(path_s, f"cannot open: {e.strerror or e}") from None
    with f:
        data = f.read(min(size, 65536))
        if not data.startswith(b"ply"):
            raise PlyError(path_s, f"not a PLY file: starts with {data[:16]!r}, expected 'ply'", line=1)
        i = 3
        while i < len(data) and data[i] in b" \t":
            i += 1
        if data[i:i + 2] == b"\r\n":
            term = b"\r\n"
        elif data[i:i + 1] == b"\n":
            term = b"\n"
        elif data[i:i + 1] == b"\r":
            term = b"\r"
        else:
            raise PlyError(path_s, f"not a PLY file: first line starts with {data[:16]!r}", line=1)
        pos = i + len(term)
        lineno = 1
        fmt = version = None
        # (name, count, properties, line, property names: a set, so that a header with
        # thousands of properties is not checked for duplicates in quadratic time)
        elements: list[tuple[str, int, list, int, set]] = []
        comments: list[str] = []
        obj_info: list[str] = []
        names: set[str] = set()
        while True:
            j = data.find(term, pos)
            if j < 0:
                # the header may go on beyond what was read; read more, but never without bound
                if len(data) >= size or len(data) >= _MAX_HEADER:
                    raise PlyError(path_s, "missing end_header: the header never ends "
                                   f"(read {len(data)} bytes, {lineno} lines)", line=lineno + 1)
                more = f.read(min(len(data), _MAX_HEADER - len(data)))
                if not more:
                    raise PlyError(path_s, "missing end_header", line=lineno + 1)
                data += more
                continue
            raw = data[pos:j]
            pos = j + len(term)
            lineno += 1
            text = raw.decode("latin-1")
            toks = text.split()
            if not toks:
                continue
            kw = toks[0]
            if kw == "comment" or kw == "obj_info":
                rest = text.strip()[len(kw):].strip()
                (comments if kw == "comment" else obj_info).append(rest)
                continue
            if kw == "format":
                if fmt is not None:
                    raise PlyError(path_s, "second format line", line=lineno)
                if len(toks) != 3:
                    raise PlyError(path_s, f"malformed format line {text.strip()!r}", line=lineno)
                if toks[1] not in _FORMATS:
                    raise PlyError(path_s, f"unknown format {toks[1]!r} (expected one of "
                                   f"{', '.join(_FORMATS)})", line=lineno)
                try:
                    ok = float(toks[2]) == 1.0
                except ValueError:
                    ok = False
                if not ok:
                    raise PlyError(path_s, f"unsupported PLY version {toks[2]!r} (only 1.0 exists)",
                                   line=lineno)
                fmt, version = toks[1], toks[2]
                continue
            if fmt is None and kw != "end_header":
                raise PlyError(path_s, f"expected a format line before {kw!r}", line=lineno)
            if kw == "element":
                if len(toks) != 3:
                    raise PlyError(path_s, f"malformed element line {text.strip()!r}", line=lineno)
                name, cnt = toks[1], toks[2]
                if not (cnt.isascii() and cnt.isdigit()):  # int() refuses '²', isdigit() does not
                    shown = repr(cnt) if len(cnt) <= 40 else f"{cnt[:40]!r}... ({len(cnt)} characters)"
                    raise PlyError(path_s, f"element {name!r} count {shown} is not a non-negative "
                                   "integer", line=lineno)
                if len(cnt.lstrip("0")) > 19:
                    # no file holds 10**19 records, and int() refuses more than 4300 digits
                    raise PlyError(path_s, f"element {name!r} count {cnt[:24]}... ({len(cnt)} digits) "
                                   "is larger than any file can hold", line=lineno)
                if name in names:
                    raise PlyError(path_s, f"duplicate element {name!r}", line=lineno)
                names.add(name)
                elements.append((name, int(cnt), [], lineno, set()))
                continue
            if kw == "property":
                if not elements:
                    raise PlyError(path_s, "property line before any element line", line=lineno)
                props = elements[-1][2]
                if len(toks) >= 2 and toks[1] == "list":
                    if len(toks) != 5:
                        raise PlyError(path_s, f"malformed list property line {text.strip()!r}",
                                       line=lineno)
                    ct = _canon_type(path_s, toks[2], lineno, "list count")
                    it = _canon_type(path_s, toks[3], lineno, "list item")
                    if ct.startswith("float"):
                        raise PlyError(path_s, f"non-integer list count type {toks[2]!r} for "
                                       f"property {toks[4]!r}", line=lineno)
                    prop = PlyPropertyInfo(toks[4], it, ct, lineno)
                else:
                    if len(toks) != 3:
                        raise PlyError(path_s, f"malformed property line {text.strip()!r}",
                                       line=lineno)
                    prop = PlyPropertyInfo(toks[2], _canon_type(path_s, toks[1], lineno, "property"),
                                           None, lineno)
                if prop.name in elements[-1][4]:
                    raise PlyError(path_s, f"duplicate property {prop.name!r} in element "
                                   f"{elements[-1][0]!r}", line=lineno)
                if any(ord(ch) < 32 for ch in prop.name):
                    # a NUL could collide with the reader's own list count fields ('name\0n')
                    raise PlyError(path_s, f"property name {prop.name!r} contains a control "
                                   "character", line=lineno)
                elements[-1][4].add(prop.name)
                props.append(prop)
                continue
            if kw == "end_header":
                if fmt is None:
                    raise PlyError(path_s, "no format line in the header", line=lineno)
                break
            raise PlyError(path_s, f"unknown header keyword {kw!r}", line=lineno)
    return PlyHeader(
        path=path_s,
        format=fmt,
        version=version,
        elements=tuple(PlyElementInfo(n, c, tuple(p), ln) for n, c, p, ln, _ in elements),
        comments=tuple(comments),
        obj_info=tuple(obj_info),
        header_length=pos,
        header_lines=lineno,
        file_size=size,
        line_ending=term.decode(),
    )


# --------------------------------------------------------------------------------------------
# Numba kernels. Error reporting: the kernels fill ``err`` = [code, where, record, property,
# value, token start, token end] and return early; Python turns it into a PlyError. Codes:
E_TRUNC, E_FEW, E_EXTRA, E_NUM, E_NOTINT, E_RANGE, E_NEGCOUNT, E_SHORT, E_INDEX, E_NONFINITE = range(1, 11)


@njit(cache=True, inline="always")
def _rd_int(buf, p, code, big):
    # assembled by hand: unaligned, either byte order, no temporary views
    if code <= 1:
        v = np.int64(buf[p])
        if code == 0 and v >= 128:
            v -= 256
    elif code <= 3:
        if big:
            v = (np.int64(buf[p]) << 8) | np.int64(buf[p + 1])
        else:
            v = np.int64(buf[p]) | (np.int64(buf[p + 1]) << 8)
        if code == 2 and v >= 32768:
            v -= 65536
    else:
        if big:
            v = ((np.int64(buf[p]) << 24) | (np.int64(buf[p + 1]) << 16)
                 | (np.int64(buf[p + 2]) << 8) | np.int64(buf[p + 3]))
        else:
            v = (np.int64(buf[p]) | (np.int64(buf[p + 1]) << 8)
                 | (np.int64(buf[p + 2]) << 16) | (np.int64(buf[p + 3]) << 24))
        if code == 4 and v >= 2147483648:
            v -= 4294967296
    return v


@njit(cache=True)
def _bin_strip(buf, pos, c, it, isz, big, nverts, r, p, fill, tris, ntri, err):
    """Triangles of one binary strip list of ``c`` items at ``pos`` (record ``r``, property ``p``).

    -1 restarts the strip; triangle i of a strip is (s[i], s[i+1], s[i+2]), the first two swapped
    for odd i so that every triangle keeps the strip's orientation; triangles with a repeated
    vertex (the joints that chain strips) are dropped. Counts them, and with ``fill`` writes them
    to ``tris`` from row ``ntri``; returns the new ``ntri`` (``err`` set on a bad index).
    """
    k = 0  # position in the current strip
    a = np.int64(0)  # s[k-2] and s[k-1]
    b = np.int64(0)
    for j in range(c):
        q = pos + j * isz
        v = _rd_int(buf, q, it, big)
        if v == -1:
            k = 0
            continue
        if v < 0 or v >= nverts:
            err[0] = E_INDEX; err[1] = q; err[2] = r; err[3] = p; err[4] = v
            return ntri
        if k >= 2 and a != b and b != v and a != v:
            if fill:
                if k % 2 == 0:
                    tris[ntri, 0] = a
                    tris[ntri, 1] = b
                else:
                    tris[ntri, 0] = b
                    tris[ntri, 1] = a
                tris[ntri, 2] = v
            ntri += 1
        a = b
        b = v
        k += 1
    return ntri


@njit(cache=True)
def _bin_walk(buf, pos, count, pkind, psize, pctype, pitype, big, cap, nverts, fill, strip, tris, err):
    """Walk ``count`` variable-size binary records from ``pos``; return (end, triangles).

    With ``fill`` the triangles of list property ``cap`` (fans of a face list, or with ``strip``
    a triangle strip list, see ``_bin_strip``) are written to ``tris`` and their indices checked
    against ``nverts``; without, only counted (first pass; strips are then checked too, since
    which of their triangles are dropped depends on the indices).
    """
    n = buf.shape[0]
    nprop = pkind.shape[0]
    ntri = 0
    for r in range(count):
        for p in range(nprop):
            if pkind[p] == 0:
                if pos + psize[p] > n:
                    err[0] = E_TRUNC; err[1] = pos; err[2] = r; err[3] = p
                    return pos, ntri
                pos += psize[p]
                continue
            cs = _SIZE[pctype[p]]
            if pos + cs > n:
                err[0] = E_TRUNC; err[1] = pos; err[2] = r; err[3] = p
                return pos, ntri
            c = _rd_int(buf, pos, pctype[p], big)
            if c < 0:
                err[0] = E_NEGCOUNT; err[1] = pos; err[2] = r; err[3] = p; err[4] = c
                return pos, ntri
            if p == cap and c < 3 and not strip:
                err[0] = E_SHORT; err[1] = pos; err[2] = r; err[3] = p; err[4] = c
                return pos, ntri
            pos += cs
            isz = psize[p]
            if pos + c * isz > n:
                err[0] = E_TRUNC; err[1] = pos; err[2] = r; err[3] = p
                return pos, ntri
            if p == cap and strip:
                ntri = _bin_strip(buf, pos, c, pitype[p], isz, big, nverts, r, p, fill, tris, ntri, err)
                if err[0]:
                    return pos, ntri
            elif p == cap:
                if fill:
                    it = pitype[p]
                    a = _rd_int(buf, pos, it, big)
                    b = _rd_int(buf, pos + isz, it, big)
                    if a < 0 or a >= nverts:
                        err[0] = E_INDEX; err[1] = pos; err[2] = r; err[3] = p; err[4] = a
                        return pos, ntri
                    if b < 0 or b >= nverts:
                        err[0] = E_INDEX; err[1] = pos + isz; err[2] = r; err[3] = p; err[4] = b
                        return pos, ntri
                    for j in range(2, c):
                        q = pos + j * isz
                        v = _rd_int(buf, q, it, big)
                        if v < 0 or v >= nverts:
                            err[0] = E_INDEX; err[1] = q; err[2] = r; err[3] = p; err[4] = v
                            return pos, ntri
                        tris[ntri, 0] = a
                        tris[ntri, 1] = b
                        tris[ntri, 2] = v
                        b = v
                        ntri += 1
                else:
                    ntri += c - 2
            pos += c * isz
    return pos, ntri


@njit(cache=True, inline="always")
def _is_sp(c):
    return c == 32 or c == 9 or c == 11 or c == 12


@njit(cache=True, inline="always")
def _is_eol(c):
    return c == 10 or c == 13


@njit(cache=True)
def _parse_int(buf, s, e):
    """(status, value): status 0 ok, 1 not an integer token, 2 too large."""
    i = s
    neg = False
    if buf[i] == 43 or buf[i] == 45:
        neg = buf[i] == 45
        i += 1
    if i >= e:
        return 1, 0
    v = 0
    nd = 0
    while i < e:
        d = np.int64(buf[i]) - 48
        if d < 0 or d > 9:
            return 1, 0
        if nd < 18:
            v = v * 10 + d
        if v != 0:
            nd += 1
        i += 1
    if nd >= 18:
        return 2, 0
    return 0, -v if neg else v


@njit(cache=True)
def _match_word(buf, i, e, word):
    # case-insensitive match of buf[i:e] against the lowercase ascii codes in ``word``
    if e - i != len(word):
        return False
    for k in range(len(word)):
        if (buf[i + k] | 32) != word[k]:
            return False
    return True


_NAN = (110, 97, 110)
_INF = (105, 110, 102)
_INFINITY = (105, 110, 102, 105, 110, 105, 116, 121)


@njit(cache=True)
def _parse_float(buf, s, e):
    """(status, value, exact) for the token buf[s:e]: status 0 ok, 1 not a number.

    ``exact`` is False when the value is only an approximation within a few ulp (more than
    about 17 significant digits, or an exponent outside Clinger's fast-path range); the caller
    then decides whether that is good enough for the declared type.
    """
    i = s
    neg = False
    if buf[i] == 43 or buf[i] == 45:
        neg = buf[i] == 45
        i += 1
    mant = np.int64(0)
    exp10 = 0
    nd = 0
    exact = True
    while i < e:
        d = np.int64(buf[i]) - 48
        if d < 0 or d > 9:
            break
        if mant < 100000000000000000:
            mant = mant * 10 + d
        else:
            exp10 += 1
            if d != 0:
                exact = False
        nd += 1
        i += 1
    if i < e and buf[i] == 46:
        i += 1
        while i < e:
            d = np.int64(buf[i]) - 48
            if d < 0 or d > 9:
                break
            if mant < 100000000000000000:
                mant = mant * 10 + d
                exp10 -= 1
            elif d != 0:
                exact = False
            nd += 1
            i += 1
    if nd == 0:
        if _match_word(buf, i, e, _NAN):
            return 0, np.nan, True
        if _match_word(buf, i, e, _INF) or _match_word(buf, i, e, _INFINITY):
            return 0, -np.inf if neg else np.inf, True
        return 1, 0.0, True
    if i < e and (buf[i] == 101 or buf[i] == 69):
        i += 1
        eneg = False
        if i < e and (buf[i] == 43 or buf[i] == 45):
            eneg = buf[i] == 45
            i += 1
        ev = 0
        ed = 0
        while i < e:
            d = np.int64(buf[i]) - 48
            if d < 0 or d > 9:
                break
            if ev < 100000:
                ev = ev * 10 + d
            ed += 1
            i += 1
        if ed == 0:
            return 1, 0.0, True
        exp10 += -ev if eneg else ev
    if i != e:
        return 1, 0.0, True
    if mant == 0:
        return 0, -0.0 if neg else 0.0, True
    v = np.float64(mant)
    if exact and mant <= 9007199254740992 and -22 <= exp10 <= 22:
        # Clinger's fast path: both operands exact, so one correctly rounded operation
        if exp10 >= 0:
            v = v * _P10[exp10]
        else:
            v = v / _P10[-exp10]
    else:
        exact = False
        if -300 < exp10 < 300:
            v = v * 10.0 ** exp10
        else:
            v = 0.0  # far out of float range: only the Python fallback gets this right
    return 0, -v if neg else v, exact


@njit(cache=True)
def _as_f32(v):
    """(``v`` rounded to float32 and widened back, ok): ok is False when an approximate ``v``
    lies so close to a float32 rounding boundary that the exact decimal might round otherwise."""
    f = np.float64(np.float32(v))
    lo = np.float64(np.float32(v * (1.0 - 2e-15)))
    hi = np.float64(np.float32(v * (1.0 + 2e-15)))
    ok = lo == f and hi == f and np.abs(v) > 1e-37 and np.abs(v) < 3e38
    return f, ok


@njit(cache=True)
def _grow_rows(a, n):
    b = np.empty((max(2 * a.shape[0], 16), a.shape[1]), a.dtype)
    b[:n] = a[:n]
    return b


_BINARY_PADDING = np.zeros(256, np.bool_)
_BINARY_PADDING[[0, 9, 10, 13, 32]] = True  # what exporters append: newlines, blanks, NUL padding


@njit(cache=True)
def _skip_table(buf, pos, table):
    """First offset from ``pos`` whose byte is not marked in ``table`` (or the buffer's end)."""
    n = buf.shape[0]
    while pos < n and table[buf[pos]]:
        pos += 1
    return pos


@njit(cache=True)
def _ascii_skip_ws(buf, pos, line):
    n = buf.shape[0]
    while pos < n:
        c = buf[pos]
        if _is_sp(c):
            pos += 1
        elif c == 10:
            pos += 1
            line += 1
        elif c == 13:
            pos += 1
            line += 1
            if pos < n and buf[pos] == 10:
                pos += 1
        else:
            break
    return pos, line


@njit(cache=True)
def _ascii_element(buf, pos, line, count, pkind, ptype, pctype, dest, finite, cap, strip, nverts, out,
                   err):
    """Parse ``count`` ascii records from ``pos`` (file line ``line``).

    Scalars with ``dest[p] >= 0`` go to ``out[:, dest[p]]`` rounded to their declared type; the
    list property ``cap`` is fan-triangulated, or with ``strip`` read as triangle strips (as
    ``_bin_strip`` does). Returns (pos, line, triangles, n_triangles, fallback rows, n_fallback);
    a fallback row (record, column, start, end, line, type) marks a value whose exact rounding
    Python must redo.
    """
    n = buf.shape[0]
    nprop = pkind.shape[0]
    tris = np.empty((count if cap >= 0 else 0, 3), np.int64)
    ntri = 0
    fb = np.empty((0, 6), np.int64)
    nfb = 0
    # fan: apex and previous index of the current polygon; strip: s[k-2] and s[k-1], with k the
    # position in the current strip
    a = np.int64(0)
    b = np.int64(0)
    k = 0
    for r in range(count):
        pos, line = _ascii_skip_ws(buf, pos, line)
        if pos >= n:
            err[0] = E_TRUNC; err[1] = line; err[2] = r
            return pos, line, tris, ntri, fb, nfb
        for p in range(nprop):
            nitems = 1
            is_list = pkind[p] == 1
            j = -1  # -1: the scalar or the list count; then list items 0..nitems-1
            while j < nitems:
                while pos < n and _is_sp(buf[pos]):
                    pos += 1
                if pos >= n or _is_eol(buf[pos]):
                    err[0] = E_FEW; err[1] = line; err[2] = r; err[3] = p; err[4] = j
                    return pos, line, tris, ntri, fb, nfb
                s = pos
                while pos < n and not (_is_sp(buf[pos]) or _is_eol(buf[pos])):
                    pos += 1
                e = pos
                t = pctype[p] if (is_list and j == -1) else ptype[p]
                if t >= 6:
                    st, v, exact = _parse_float(buf, s, e)
                    if st != 0:
                        err[0] = E_NUM; err[1] = line; err[2] = r; err[3] = p; err[5] = s; err[6] = e
                        return pos, line, tris, ntri, fb, nfb
                    keep = (not is_list) and dest[p] >= 0
                    if keep:
                        if t == 6:
                            v, ok = _as_f32(v)
                            exact = exact or ok
                        if not exact:
                            if nfb == fb.shape[0]:
                                fb = _grow_rows(fb, nfb)
                            fb[nfb, 0] = r; fb[nfb, 1] = dest[p]; fb[nfb, 2] = s
                            fb[nfb, 3] = e; fb[nfb, 4] = line; fb[nfb, 5] = t
                            nfb += 1
                        elif finite[p] and not np.isfinite(v):
                            err[0] = E_NONFINITE; err[1] = line; err[2] = r; err[3] = p
                            err[5] = s; err[6] = e
                            return pos, line, tris, ntri, fb, nfb
                        out[r, dest[p]] = v
                else:
                    st, iv = _parse_int(buf, s, e)
                    if st == 1:
                        st2, v, exact = _parse_float(buf, s, e)
                        err[0] = E_NOTINT if st2 == 0 else E_NUM
                        err[1] = line; err[2] = r; err[3] = p; err[4] = j; err[5] = s; err[6] = e
                        return pos, line, tris, ntri, fb, nfb
                    if st == 2 or iv < _INT_LO[t] or iv > _INT_HI[t]:
                        err[0] = E_RANGE; err[1] = line; err[2] = r; err[3] = p; err[4] = j
                        err[5] = s; err[6] = e
                        return pos, line, tris, ntri, fb, nfb
                    if is_list and j == -1:
                        nitems = iv
                        if iv < 0:
                            err[0] = E_NEGCOUNT; err[1] = line; err[2] = r; err[3] = p; err[4] = iv
                            return pos, line, tris, ntri, fb, nfb
                        if p == cap and iv < 3 and not strip:
                            err[0] = E_SHORT; err[1] = line; err[2] = r; err[3] = p; err[4] = iv
                            return pos, line, tris, ntri, fb, nfb
                        k = 0  # every record starts a new strip
                    elif is_list:
                        if p == cap and strip:
                            if iv == -1:
                                k = 0
                            elif iv < 0 or iv >= nverts:
                                err[0] = E_INDEX; err[1] = line; err[2] = r; err[3] = p
                                err[4] = iv; err[5] = s; err[6] = e
                                return pos, line, tris, ntri, fb, nfb
                            else:
                                if k >= 2 and a != b and b != iv and a != iv:
                                    if ntri == tris.shape[0]:
                                        tris = _grow_rows(tris, ntri)
                                    if k % 2 == 0:
                                        tris[ntri, 0] = a
                                        tris[ntri, 1] = b
                                    else:
                                        tris[ntri, 0] = b
                                        tris[ntri, 1] = a
                                    tris[ntri, 2] = iv
                                    ntri += 1
                                a = b
                                b = iv
                                k += 1
                        elif p == cap:
                            if iv < 0 or iv >= nverts:
                                err[0] = E_INDEX; err[1] = line; err[2] = r; err[3] = p
                                err[4] = iv; err[5] = s; err[6] = e
                                return pos, line, tris, ntri, fb, nfb
                            if j == 0:
                                a = iv
                            elif j == 1:
                                b = iv
                            else:
                                if ntri == tris.shape[0]:
                                    tris = _grow_rows(tris, ntri)
                                tris[ntri, 0] = a
                                tris[ntri, 1] = b
                                tris[ntri, 2] = iv
                                b = iv
                                ntri += 1
                    elif dest[p] >= 0:
                        out[r, dest[p]] = np.float64(iv)
                j += 1
                if not is_list:
                    break
        while pos < n and _is_sp(buf[pos]):
            pos += 1
        if pos < n and not _is_eol(buf[pos]):
            s = pos
            while pos < n and not (_is_sp(buf[pos]) or _is_eol(buf[pos])):
                pos += 1
            err[0] = E_EXTRA; err[1] = line; err[2] = r; err[5] = s; err[6] = pos
            return pos, line, tris, ntri, fb, nfb
        if pos < n:
            if buf[pos] == 13 and pos + 1 < n and buf[pos + 1] == 10:
                pos += 1
            pos += 1
            line += 1
    return pos, line, tris, ntri, fb, nfb


@njit(cache=True)
def _minmax_i32(a):
    # one pass instead of separate min() and max()
    lo = np.int64(2**62)
    hi = -lo
    flat = a.reshape(-1)
    for k in range(flat.shape[0]):
        v = np.int64(flat[k])
        if v < lo:
            lo = v
        if v > hi:
            hi = v
    return lo, hi


@njit(cache=True)
def _gather_xyz(x, y, z, out):
    """Widen three (strided, native-order) columns into out (N, 3) float64 in one pass; return
    the first vertex with a non-finite coordinate, or -1."""
    bad = -1
    for i in range(out.shape[0]):
        a = np.float64(x[i])
        b = np.float64(y[i])
        c = np.float64(z[i])
        out[i, 0] = a
        out[i, 1] = b
        out[i, 2] = c
        if bad < 0 and not (np.isfinite(a) and np.isfinite(b) and np.isfinite(c)):
            bad = i
    return bad


@njit(cache=True)
def _gather_faces(cnt, raw, expected, out):
    """Copy fixed-length face lists (native order, strided) into out, checking in the same pass
    that every count equals ``expected``. Returns (first record whose count differs or -1,
    min index, max index)."""
    lo = np.int64(2**62)
    hi = -lo
    c = raw.shape[1]
    for i in range(raw.shape[0]):
        if cnt[i] != expected:
            return i, lo, hi
        for j in range(c):
            v = np.int64(raw[i, j])
            if v < lo:
                lo = v
            if v > hi:
                hi = v
            out[i, j] = v
    return -1, lo, hi


# --------------------------------------------------------------------------------------------
# Reading


@dataclass
class _Layout:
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
    k = next((k for want in _FACE_LISTS for k, prop in enumerate(el.properties) if prop.name == want), -1)
    if k < 0:
        if el.count:
            raise PlyError(p, f"{el.name} element has no 'vertex_indices' or 'vertex_index' property",
                           line=el.line)
        return -1
    prop = el.properties[k]
    if not prop.is_list:
        raise PlyError(p, f"{el.name} property {prop.name!r} must be a list", line=prop.line)
    if prop.type.startswith("float"):
        raise PlyError(p, f"{el.name} indices have non-integer type {prop.type!r}", line=prop.line)
    return k


def _mesh_layout(h: PlyHeader) -> _Layout:
    p = h.path
    v = h.element("vertex")
    if v is None:
        raise PlyError(p, "no 'vertex' element in the header (missing x/y/z)", line=h.header_lines)
    for prop in v.properties:
        if prop.is_list:
            raise PlyError(p, f"vertex property {prop.name!r} is a list; vertex properties must be "
                           "scalars", line=prop.line)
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
    return _Layout(v, face, _index_list(p, face), columns, normals, colors, strips, _index_list(p, strips))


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
    lay = _mesh_layout(header)
    used = {lay.vertex.name: set(lay.columns)}
    for el, k in ((lay.face, lay.face_list), (lay.strips, lay.strip_list)):
        if el is not None:
            used[el.name] = {el.properties[k].name} if k >= 0 else set()
    return PlyUnused(
        elements=tuple(e for e in header.elements if e.name not in used),
        properties=tuple((e.name, q) for e in header.elements if e.name in used
                         for q in e.properties if q.name not in used[e.name]),
    )


def _check_capacity(h: PlyHeader, lay: _Layout) -> None:
    """Refuse counts the file cannot hold, before allocating anything for them."""
    avail = h.file_size - h.header_length
    need = 0
    for el in h.elements:
        per = 0
        # lists count as empty, so that a face list shorter than 3 gets its own, precise error;
        # an ascii value needs at least a digit and a separator (the last line may lack its newline)
        for prop in el.properties:
            if h.is_binary:
                per += _CANON[prop.count_type][2] if prop.is_list else prop.size
            else:
                per += 2
        need += el.count * per - (1 if (not h.is_binary and el.count and per) else 0)
        if need > avail:
            unit = "bytes" if h.is_binary else "characters"
            raise PlyError(h.path, f"truncated, or a count the file cannot hold: element {el.name!r} "
                           f"declares {el.count} records, which with the elements before it need "
                           f"at least {need} {unit}, but only {avail} bytes follow the header",
                           line=el.line, offset=h.file_size if h.is_binary else None)


def _map(path) -> np.ndarray:
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            return np.zeros(0, np.uint8)
        # the array keeps the mapping alive; it is read-only, and everything returned is a copy
        m = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    return np.frombuffer(m, dtype=np.uint8)


def _prop_arrays(el: PlyElementInfo):
    pkind = np.array([1 if p.is_list else 0 for p in el.properties], np.int64)
    psize = np.array([p.size for p in el.properties], np.int64)
    pctype = np.array([_CANON[p.count_type][0] if p.is_list else 0 for p in el.properties], np.int64)
    pitype = np.array([_CANON[p.type][0] for p in el.properties], np.int64)
    return pkind, psize, pctype, pitype


def _to_uint8_colors(raw: list[np.ndarray], types: list[str], n: int) -> np.ndarray:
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


def _bin_error(h: PlyHeader, el: PlyElementInfo, err: np.ndarray) -> PlyError:
    code, off, rec, prop, val = (int(x) for x in err[:5])
    pname = el.properties[prop].name
    if code == E_TRUNC:
        what = f"truncated: element {el.name!r} record {rec} (property {pname!r}) runs past the end of the file ({h.file_size} bytes)"
    elif code == E_NEGCOUNT:
        what = f"negative list count {val} in element {el.name!r} record {rec} property {pname!r}"
    elif code == E_SHORT:
        what = f"face {rec} has {val} indices; a face needs at least 3"
    elif code == E_INDEX:
        what = _index_what(el, rec, val, h.element("vertex").count)
    else:
        what = f"bad data in element {el.name!r} record {rec} (code {code})"
    return PlyError(h.path, what, offset=off)


def _index_what(el: PlyElementInfo, rec: int, val: int, nverts: int) -> str:
    """The message for a bad vertex index ``val`` in record ``rec`` of a face or tristrips element."""
    who = "face" if el.name == "face" else f"{el.name} record"
    if val >= 0:
        return f"{who} {rec} has vertex index {val} out of range [0, {nverts})"
    if el.name == "tristrips":
        return f"{who} {rec} has negative vertex index {val} (only -1, a strip restart, may be negative)"
    return f"{who} {rec} has negative vertex index {val}"


def _fixed_dtype(el: PlyElementInfo, bo: str, counts: list[int]) -> np.dtype:
    fields = []
    k = 0
    for p in el.properties:
        if p.is_list:
            fields.append((p.name + "\0n", bo + _CANON[p.count_type][1]))
            fields.append((p.name, bo + _CANON[p.type][1], (counts[k],)))
            k += 1
        else:
            fields.append((p.name, bo + _CANON[p.type][1]))
    return np.dtype(fields)


def _first_counts(buf, pos, el: PlyElementInfo, big: bool) -> list[int] | None:
    """List counts of the first record, or None if it does not fit in the file."""
    counts = []
    n = buf.shape[0]
    for p in el.properties:
        if p.is_list:
            cs = _CANON[p.count_type][2]
            if pos + cs > n:
                return None
            c = int.from_bytes(bytes(buf[pos:pos + cs]), "big" if big else "little",
                               signed=p.count_type.startswith("int"))
            if c < 0:
                return None
            counts.append(c)
            pos += cs + c * p.size
            if pos > n:  # also keeps a wild count out of the dtype built from these
                return None
        else:
            pos += p.size
    return counts


def _try_fixed(buf, pos, el: PlyElementInfo, bo: str, big: bool):
    """A structured view of ``el`` if every record has the first record's list counts."""
    if not el.has_lists:
        dt = _fixed_dtype(el, bo, [])
    else:
        counts = _first_counts(buf, pos, el, big)
        if counts is None:
            return None
        dt = _fixed_dtype(el, bo, counts)
    if pos + el.count * dt.itemsize > buf.shape[0]:
        return None
    if el.count == 0 or dt.itemsize == 0:
        # records of no bytes need no view: the caller only advances by count * itemsize = 0
        # (and numpy refuses a shape beyond 2**63, which the header's count may well be)
        return np.empty(0, dt)
    view = np.ndarray((el.count,), dt, buffer=buf, offset=pos)
    if el.has_lists:
        k = 0
        for p in el.properties:
            if p.is_list:
                if not (view[p.name + "\0n"] == counts[k]).all():
                    return None
                k += 1
    return view


def _read_binary(path, h: PlyHeader, lay: _Layout, buf: np.ndarray):
    big = h.format == "binary_big_endian"
    bo = ">" if big else "<"
    nverts = lay.vertex.count
    idx_dtype = np.int32 if nverts < 2**31 else np.int64
    pos = h.header_length
    vert = None
    vert_pos = 0
    tris = strip_tris = np.empty((0, 3), idx_dtype)
    for el in h.elements:
        if el is lay.face and lay.face_list >= 0:
            tris, pos = _read_binary_faces(path, h, el, lay.face_list, buf, pos, big, nverts,
                                           idx_dtype)
            continue
        if el is lay.strips and lay.strip_list >= 0:
            strip_tris, pos = _read_binary_strips(h, el, lay.strip_list, buf, pos, big, nverts,
                                                  idx_dtype)
            continue
        view = _try_fixed(buf, pos, el, bo, big)
        if el is lay.vertex:
            if view is None:
                dt = _fixed_dtype(el, bo, [])
                rec = (buf.shape[0] - pos) // max(dt.itemsize, 1)
                raise PlyError(path, f"truncated: the vertex element needs {el.count * dt.itemsize} "
                               f"bytes but the file ends after vertex {rec}",
                               offset=pos + rec * dt.itemsize)
            vert, vert_pos = view, pos
            pos += el.count * view.dtype.itemsize
            continue
        if view is not None:
            pos += el.count * view.dtype.itemsize
            continue
        err = np.zeros(8, np.int64)
        pkind, psize, pctype, pitype = _prop_arrays(el)
        pos, _ = _bin_walk(buf, pos, el.count, pkind, psize, pctype, pitype, big, -1, nverts, False,
                           False, np.empty((0, 3), np.int32), err)
        if err[0]:
            raise _bin_error(h, el, err)
        pos = int(pos)

    positions = np.empty((nverts, 3), np.float64)
    cols = [vert[c] for c in "xyz"]
    if all(c.dtype.isnative for c in cols):
        bad = int(_gather_xyz(cols[0], cols[1], cols[2], positions))
    else:
        for k in range(3):
            positions[:, k] = cols[k]
        bad = -1
        # a sum is finite iff every term is (float32 data cannot overflow a float64 sum of this
        # size), so the common case costs one pass and no temporary
        with np.errstate(over="ignore", invalid="ignore"):
            total = positions.sum()
        if not np.isfinite(total):
            rows = np.flatnonzero(~np.isfinite(positions).all(axis=1))
            bad = int(rows[0]) if rows.size else -1
    if bad >= 0:
        c = "xyz"[int(np.flatnonzero(~np.isfinite(positions[bad]))[0])]
        raise PlyError(path, f"vertex {bad} has a non-finite {c} coordinate ({positions[bad].tolist()})",
                       offset=vert_pos + bad * vert.dtype.itemsize + vert.dtype.fields[c][1])
    normals = None
    if lay.normals:
        normals = np.empty((nverts, 3), np.float32)
        for k, c in enumerate(lay.normals):
            normals[:, k] = vert[c]
    colors = None
    if lay.colors:
        colors = _to_uint8_colors([vert[c] for c in lay.colors],
                                  [lay.vertex.prop(c).type for c in lay.colors], nverts)
    tail = int(_skip_table(buf, pos, _BINARY_PADDING))
    return positions, _faces_then_strips(tris, strip_tris), normals, colors, (tail, None)


def _faces_then_strips(faces: np.ndarray, strips: np.ndarray) -> np.ndarray:
    # the usual file has one of the two: return it as it is rather than copy it
    if not strips.shape[0]:
        return faces
    if not faces.shape[0]:
        return strips
    return np.concatenate([faces, strips])


def _index_error(path, nverts, rec, v, off) -> PlyError:
    what = f"negative vertex index {v}" if v < 0 else f"vertex index {v} out of range [0, {nverts})"
    return PlyError(path, f"face {rec} has {what}", offset=off)


def _read_binary_faces(path, h, el, k, buf, pos, big, nverts, idx_dtype):
    """Triangles of the face element at ``pos`` and the offset after it."""
    prop = el.properties[k]
    if el.count == 0:
        return np.empty((0, 3), idx_dtype), pos
    counts = _first_counts(buf, pos, el, big)
    view = None
    if counts is not None:
        dt = _fixed_dtype(el, ">" if big else "<", counts)
        if pos + el.count * dt.itemsize <= buf.shape[0]:
            view = np.ndarray((el.count,), dt, buffer=buf, offset=pos)
    if view is not None:
        stride = view.dtype.itemsize
        cname = prop.name + "\0n"
        raw = view[prop.name]
        c = raw.shape[1]
        isz = prop.size
        base = pos + view.dtype.fields[prop.name][1]
        cnt_off = pos + view.dtype.fields[cname][1]
        if c < 3:
            raise PlyError(path, f"face 0 has {c} indices; a face needs at least 3", offset=cnt_off)
        others = [p for p in el.properties if p.is_list and p is not prop]
        idx = np.empty((el.count, c), idx_dtype)
        if not others and raw.dtype.isnative and view[cname].dtype.isnative:
            # the usual file: one pass checks the counts, copies and finds the index range
            mismatch, lo, hi = _gather_faces(view[cname], raw, c, idx)
            fixed = mismatch < 0
        else:
            fixed = all((view[p.name + "\0n"] == n).all()
                        for p, n in zip([q for q in el.properties if q.is_list], counts))
            if fixed:
                if prop.type == "uint32" and nverts < 2**31 and raw.max() >= nverts:
                    # values >= 2**31 would wrap in the cast below; report them unwrapped
                    j = int(np.flatnonzero(raw.reshape(-1) >= nverts)[0])
                    raise _index_error(path, nverts, j // c, int(raw.reshape(-1)[j]),
                                       base + (j // c) * stride + (j % c) * isz)
                idx[:] = raw
                lo, hi = _minmax_i32(idx)
        if fixed:
            if lo < 0 or hi >= nverts:
                flat = raw.reshape(-1).astype(np.int64)
                j = int(np.flatnonzero((flat < 0) | (flat >= nverts))[0])
                raise _index_error(path, nverts, j // c, int(flat[j]),
                                   base + (j // c) * stride + (j % c) * isz)
            end = pos + el.count * stride
            if c == 3:
                return idx, end
            tris = np.empty((el.count, c - 2, 3), idx_dtype)
            tris[:, :, 0] = idx[:, :1]
            tris[:, :, 1] = idx[:, 1:-1]
            tris[:, :, 2] = idx[:, 2:]
            return tris.reshape(-1, 3), end
    # variable-length lists: count the triangles, then fill them
    err = np.zeros(8, np.int64)
    pkind, psize, pctype, pitype = _prop_arrays(el)
    args = (pkind, psize, pctype, pitype, big, k, nverts)
    end, ntri = _bin_walk(buf, pos, el.count, *args, False, False, np.empty((0, 3), idx_dtype), err)
    if err[0]:
        raise _bin_error(h, el, err)
    tris = np.empty((ntri, 3), idx_dtype)
    _bin_walk(buf, pos, el.count, *args, True, False, tris, err)
    if err[0]:
        raise _bin_error(h, el, err)
    return tris, int(end)


def _read_binary_strips(h, el, k, buf, pos, big, nverts, idx_dtype):
    """Triangles of the tristrips element at ``pos`` and the offset after it.

    Always walked by the kernel, in two passes (count, then fill): a strip file usually holds one
    record with one long list, which the fixed-stride view would not make any faster, and which
    triangles survive depends on the indices themselves.
    """
    err = np.zeros(8, np.int64)
    pkind, psize, pctype, pitype = _prop_arrays(el)
    args = (pkind, psize, pctype, pitype, big, k, nverts)
    end, ntri = _bin_walk(buf, pos, el.count, *args, False, True, np.empty((0, 3), idx_dtype), err)
    if err[0]:
        raise _bin_error(h, el, err)
    tris = np.empty((ntri, 3), idx_dtype)
    _bin_walk(buf, pos, el.count, *args, True, True, tris, err)
    if err[0]:
        raise _bin_error(h, el, err)
    return tris, int(end)


def _token(buf, s, e) -> str:
    t = bytes(buf[s:min(e, s + 40)]).decode("latin-1")
    return t + ("..." if e - s > 40 else "")


def _ascii_error(h: PlyHeader, el: PlyElementInfo, err, buf) -> PlyError:
    code, line, rec, prop, val, s, e = (int(x) for x in err[:7])
    pname = el.properties[prop].name if el.properties else "?"
    tok = _token(buf, s, e) if e > s else ""
    where = f"element {el.name!r} record {rec}"
    is_list = el.properties[prop].is_list if el.properties else False
    if code == E_TRUNC:
        what = (f"unexpected end of file: element {el.name!r} declares {el.count} records but "
                f"only {rec} are present")
    elif code == E_FEW:
        what = (f"line ends early: {where} lacks property {pname!r}"
                + (f" (list item {val})" if is_list and val >= 0 else ""))
    elif code == E_EXTRA:
        what = f"extra value {tok!r} at the end of {where}"
    elif code == E_NUM:
        what = f"malformed number {tok!r} for property {pname!r} in {where}"
    elif code == E_NOTINT:
        kind = "list count" if (is_list and val == -1) else "value"
        what = f"non-integer {kind} {tok!r} for integer property {pname!r} in {where}"
    elif code == E_RANGE:
        t = el.properties[prop].count_type if (is_list and val == -1) else el.properties[prop].type
        what = f"value {tok!r} out of range for {t} (property {pname!r} in {where})"
    elif code == E_SHORT:
        what = f"face {rec} has {val} indices; a face needs at least 3"
    elif code == E_NEGCOUNT:
        what = f"negative list count {val} for property {pname!r} in {where}"
    elif code == E_INDEX:
        what = _index_what(el, rec, val, h.element("vertex").count)
    elif code == E_NONFINITE:
        what = f"vertex {rec} has a non-finite {pname} coordinate {tok!r}"
    else:
        what = f"bad data in {where} (code {code})"
    return PlyError(h.path, what, line=line)


def _read_ascii(path, h: PlyHeader, lay: _Layout, buf: np.ndarray):
    pos = h.header_length
    line = h.header_lines + 1
    nverts = lay.vertex.count
    idx_dtype = np.int32 if nverts < 2**31 else np.int64
    vals = None
    tris = strip_tris = np.empty((0, 3), idx_dtype)
    for el in h.elements:
        if not el.properties:
            continue
        pkind, _, pctype, ptype = _prop_arrays(el)
        is_vertex = el is lay.vertex
        dest = np.array([lay.columns.get(p.name, -1) if is_vertex else -1 for p in el.properties],
                        np.int64)
        finite = np.array([is_vertex and p.name in ("x", "y", "z") for p in el.properties],
                          np.bool_)
        strip = el is lay.strips
        cap = lay.face_list if el is lay.face else (lay.strip_list if strip else -1)
        out = np.empty((el.count, len(lay.columns)) if is_vertex else (0, 0), np.float64)
        err = np.zeros(8, np.int64)
        pos, line, t, nt, fb, nfb = _ascii_element(buf, pos, line, el.count, pkind, ptype, pctype,
                                                   dest, finite, cap, strip, nverts, out, err)
        if err[0]:
            raise _ascii_error(h, el, err, buf)
        for r, col, s, e, ln, typ in fb[:nfb].tolist():
            # rare: long mantissas or huge exponents; Python's float() rounds exactly
            v = float(bytes(buf[s:e]))
            if typ == 6:
                with np.errstate(over="ignore"):
                    v = float(np.float32(v))
            if col < 3 and not np.isfinite(v):
                raise PlyError(path, f"vertex {r} has a non-finite {'xyz'[col]} coordinate "
                               f"{_token(buf, s, e)!r}", line=ln)
            out[r, col] = v
        if is_vertex:
            vals = out
        if cap >= 0 and strip:
            strip_tris = t[:nt].astype(idx_dtype)
        elif cap >= 0:
            tris = t[:nt].astype(idx_dtype)
    pos, line = _ascii_skip_ws(buf, pos, line)
    positions = np.ascontiguousarray(vals[:, :3])
    normals = None
    if lay.normals:
        normals = vals[:, [lay.columns[c] for c in lay.normals]].astype(np.float32)
    colors = None
    if lay.colors:
        colors = _to_uint8_colors([vals[:, lay.columns[c]] for c in lay.colors],
                                  [lay.vertex.prop(c).type for c in lay.colors], nverts)
    return positions, _faces_then_strips(tris, strip_tris), normals, colors, (int(pos), int(line))


def _warn_trailing(h: PlyHeader, buf: np.ndarray, start: int, line: int | None) -> None:
    """Warn (``PlyWarning``, naming the file) about bytes from ``start`` that no element holds."""
    n = buf.shape[0] - start
    if n <= 0:
        return
    sample = bytes(buf[start:start + 20]).decode("latin-1") + ("..." if n > 20 else "")
    warnings.warn(PlyWarning(h.path, f"ignored {n:,} trailing byte{'s' if n != 1 else ''} after the "
                             f"last element, starting {sample!r}", line=line, offset=start),
                  stacklevel=3)


def read_ply(path) -> Mesh:
    """Read a PLY file into a ``Mesh``.

    Positions come back float64 (N, 3), triangles int32 (M, 3) (int64 when N >= 2**31), normals
    float32 (N, 3) if the file has nx/ny/nz, colors uint8 (N, 4) RGBA if it has red/green/blue
    (alpha 255 when absent; float colors scaled from [0, 1] with rounding and clipping). Polygons
    are fan-triangulated; a ``tristrips`` element's strips follow the faces' triangles. Raises
    ``PlyError`` for any malformed input, warns (``PlyWarning``) about non-whitespace bytes after
    the last element (see the module docstring for what is accepted).
    """
    h = read_ply_header(path)
    lay = _mesh_layout(h)
    _check_capacity(h, lay)
    try:
        buf = _map(path)
    except (OSError, ValueError) as e:  # removed since the header was read, or not mappable
        raise PlyError(h.path, f"cannot map the file: {e}") from None
    h = dataclasses.replace(h, file_size=int(buf.shape[0]))
    if h.is_binary:
        positions, tris, normals, colors, tail = _read_binary(h.path, h, lay, buf)
    else:
        positions, tris, normals, colors, tail = _read_ascii(h.path, h, lay, buf)
    _warn_trailing(h, buf, *tail)
    comments = list(h.comments) + [f"obj_info {o}" for o in h.obj_info]
    return Mesh(positions=positions, triangles=tris, normals=normals, colors=colors,
                name=Path(path).stem, comments=comments)


# --------------------------------------------------------------------------------------------
# Writing


def write_ply(path, mesh_or_positions, triangles=None, *, normals=None, colors=None, comments=None,
              format: str = "binary_little_endian", position_type: str = "float32") -> None:
    """Write a triangle mesh as PLY.

    ``mesh_or_positions`` is a ``Mesh`` or an (N, 3) position array (then ``triangles`` is the
    (M, 3) index array, default none). ``normals`` (N, 3), ``colors`` (N, 3|4, uint8, or floats in
    [0, 1]) and ``comments`` replace the Mesh's when given. ``format`` is ``binary_little_endian``
    (default), ``binary_big_endian`` or ``ascii``; ``position_type`` ``float32`` (default) or
    ``float64``. Faces are written as ``list uchar int vertex_indices`` (``uint`` indices beyond
    2**31 vertices). Alpha is written only when some alpha is not 255. The file is written to a
    temporary name next to ``path`` and renamed into place.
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
    if format not in _FORMATS:
        raise ValueError(f"unknown PLY format {format!r}")
    ptype = _ALIASES.get(position_type)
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
    vfields = [(c, bo + _CANON[ptype][1]) for c in "xyz"]
    if normals is not None:
        vfields += [(c, bo + "f4") for c in ("nx", "ny", "nz")]
    if colors is not None:
        vfields += [(c, "u1") for c in ("red", "green", "blue", "alpha")[:colors.shape[1]]]
    vdt = np.dtype(vfields)
    vert = np.empty(n, vdt)
    for k, c in enumerate("xyz"):
        vert[c] = positions[:, k]
    if normals is not None:
        for k, c in enumerate(("nx", "ny", "nz")):
            vert[c] = normals[:, k]
    if colors is not None:
        for k, c in enumerate(("red", "green", "blue", "alpha")[:colors.shape[1]]):
            vert[c] = colors[:, k]

    lines = ["ply", f"format {format} 1.0"]
    for c in comments or ():
        c = " ".join(str(c).split())  # a newline in a comment would end the header line
        if c.startswith("obj_info "):
            lines.append(c)
        else:
            lines.append(f"comment {c}" if c else "comment")
    lines.append(f"element vertex {n}")
    lines += [f"property {_PLY_NAME[_ALIASES[dt.base.name]]} {name}"
              for name, (dt, _) in vdt.fields.items()]
    lines.append(f"element face {tris.shape[0]}")
    lines.append(f"property list uchar {_PLY_NAME[itype]} vertex_indices")
    lines.append("end_header")
    header = ("\n".join(lines) + "\n").encode("ascii", "replace")

    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(header)
            if format == "ascii":
                _write_ascii_body(f, vert, tris)
            else:
                f.write(vert.tobytes())
                fdt = np.dtype([("n", "u1"), ("v", bo + _CANON[itype][1], (3,))])
                faces = np.empty(tris.shape[0], fdt)
                faces["n"] = 3
                faces["v"] = tris
                f.write(faces.tobytes())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _write_ascii_body(f, vert: np.ndarray, tris: np.ndarray) -> None:
    fmts = []
    for name, (dt, _) in vert.dtype.fields.items():
        fmts.append("%d" if dt.kind == "u" else ("%.9g" if dt.itemsize == 4 else "%.17g"))
    row = " ".join(fmts) + "\n"
    cols = [vert[name].tolist() for name in vert.dtype.names]
    chunk = 65536
    for s in range(0, vert.shape[0], chunk):
        part = list(zip(*(c[s:s + chunk] for c in cols)))
        f.write("".join(row % r for r in part).encode())
    for s in range(0, tris.shape[0], chunk):
        f.write("".join("3 %d %d %d\n" % tuple(t) for t in tris[s:s + chunk].tolist()).encode())
