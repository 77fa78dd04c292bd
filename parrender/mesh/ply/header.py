"""The PLY header: its parsed form (``PlyHeader`` and its elements and properties) and the parser.

Hostile headers (see ``scripts/fuzz_ply.py``): an element count of more than 19 digits is a header
error (no file holds 10**19 records), so is a property name with a control character (a NUL could
forge the binary reader's internal ``name\\0n`` count fields); a path that is not a regular file
(a FIFO would block the open) is refused. A header is looked for in the first 16 MiB only.
"""

from __future__ import annotations

import os
import stat
from dataclasses import dataclass

import numpy as np

from .errors import PlyError
from .types import ALIASES, CANON, FORMATS

_MAX_HEADER = 1 << 24  # a header is a few KiB; scanning further for end_header is pointless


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
        return CANON[self.type][2]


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

    def kernel_tables(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The properties as the body kernels take them, int64 per property: kind (1 list, 0
        scalar), size (of a list's item), count type code (lists) and type code (of a list's item)."""
        props = self.properties
        pkind = np.array([1 if p.is_list else 0 for p in props], np.int64)
        psize = np.array([p.size for p in props], np.int64)
        pctype = np.array([CANON[p.count_type][0] if p.is_list else 0 for p in props], np.int64)
        pitype = np.array([CANON[p.type][0] for p in props], np.int64)
        return pkind, psize, pctype, pitype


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
    """The canonical name of type ``tok`` on header line ``line``, or a ``PlyError``."""
    t = ALIASES.get(tok)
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
        f = open(path, "rb")  # noqa: SIM115 - its errors are told apart here; the with below closes it
    except OSError as e:
        raise PlyError(path_s, f"cannot open: {e.strerror or e}") from None
    with f:
        data = f.read(min(size, 65536))
        if not data.startswith(b"ply"):
            raise PlyError(path_s, f"not a PLY file: starts with {data[:16]!r}, expected 'ply'", line=1)
        i = 3
        while i < len(data) and data[i] in b" \t":
            i += 1
        if data[i : i + 2] == b"\r\n":
            term = b"\r\n"
        elif data[i : i + 1] == b"\n":
            term = b"\n"
        elif data[i : i + 1] == b"\r":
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
                    raise PlyError(
                        path_s,
                        f"missing end_header: the header never ends (read {len(data)} bytes, {lineno} lines)",
                        line=lineno + 1,
                    )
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
                rest = text.strip()[len(kw) :].strip()
                (comments if kw == "comment" else obj_info).append(rest)
                continue
            if kw == "format":
                if fmt is not None:
                    raise PlyError(path_s, "second format line", line=lineno)
                if len(toks) != 3:
                    raise PlyError(path_s, f"malformed format line {text.strip()!r}", line=lineno)
                if toks[1] not in FORMATS:
                    raise PlyError(
                        path_s,
                        f"unknown format {toks[1]!r} (expected one of {', '.join(FORMATS)})",
                        line=lineno,
                    )
                try:
                    ok = float(toks[2]) == 1.0
                except ValueError:
                    ok = False
                if not ok:
                    raise PlyError(
                        path_s, f"unsupported PLY version {toks[2]!r} (only 1.0 exists)", line=lineno
                    )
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
                    raise PlyError(
                        path_s, f"element {name!r} count {shown} is not a non-negative integer", line=lineno
                    )
                if len(cnt.lstrip("0")) > 19:
                    # no file holds 10**19 records, and int() refuses more than 4300 digits
                    raise PlyError(
                        path_s,
                        f"element {name!r} count {cnt[:24]}... ({len(cnt)} digits) "
                        "is larger than any file can hold",
                        line=lineno,
                    )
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
                        raise PlyError(path_s, f"malformed list property line {text.strip()!r}", line=lineno)
                    ct = _canon_type(path_s, toks[2], lineno, "list count")
                    it = _canon_type(path_s, toks[3], lineno, "list item")
                    if ct.startswith("float"):
                        raise PlyError(
                            path_s,
                            f"non-integer list count type {toks[2]!r} for property {toks[4]!r}",
                            line=lineno,
                        )
                    prop = PlyPropertyInfo(toks[4], it, ct, lineno)
                else:
                    if len(toks) != 3:
                        raise PlyError(path_s, f"malformed property line {text.strip()!r}", line=lineno)
                    prop = PlyPropertyInfo(
                        toks[2], _canon_type(path_s, toks[1], lineno, "property"), None, lineno
                    )
                if prop.name in elements[-1][4]:
                    raise PlyError(
                        path_s,
                        f"duplicate property {prop.name!r} in element {elements[-1][0]!r}",
                        line=lineno,
                    )
                if any(ord(ch) < 32 for ch in prop.name):
                    # a NUL could collide with the reader's own list count fields ('name\0n')
                    raise PlyError(
                        path_s, f"property name {prop.name!r} contains a control character", line=lineno
                    )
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
