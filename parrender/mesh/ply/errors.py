"""What the PLY reader reports: ``PlyError`` for a malformed file, ``PlyWarning`` for ignored data.

Where errors point: header errors report the 1-based header line; binary body errors report the
absolute byte offset; ascii body errors report the 1-based file line. A message quotes at most
``MAX_MESSAGE_CHARS`` of what the file holds.
"""

from __future__ import annotations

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


# The body kernels report an error by filling ``err`` = [code, where, record, property, value,
# token start, token end] and returning early; the body reader turns it into a PlyError. Codes:
E_TRUNC, E_FEW, E_EXTRA, E_NUM, E_NOTINT, E_RANGE, E_NEGCOUNT, E_SHORT, E_INDEX, E_NONFINITE = range(1, 11)


def index_message(element: str, rec: int, val: int, nverts: int) -> str:
    """The message for a bad vertex index ``val`` in record ``rec`` of a face or tristrips element."""
    who = "face" if element == "face" else f"{element} record"
    if val >= 0:
        return f"{who} {rec} has vertex index {val} out of range [0, {nverts})"
    if element == "tristrips":
        return f"{who} {rec} has negative vertex index {val} (only -1, a strip restart, may be negative)"
    return f"{who} {rec} has negative vertex index {val}"
