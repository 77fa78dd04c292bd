"""Mutation fuzzer for the PLY reader: every input must read cleanly or raise ``PlyError``.

Usage::

    python scripts/fuzz_ply.py [--iterations N] [--seed S] [--time-budget SECONDS]
                               [--timeout SECONDS] [--models DIR] [--save DIR] [--no-boundscheck]

Inputs are mutations of real files (the small models in ``../shared/models``, when present) and of
small files written here in every format (by ``write_ply`` and by hand, with polygons, extra
elements and list properties), so the fuzzer also runs without the shared folder. First a
systematic pass (every seed truncated at every header line boundary, every header line deleted,
every element count and the first list counts set to each special value, ...), then ``--iterations``
random mutations: byte flips, body truncation, header line edits (counts huge, negative or not
numbers; types swapped to unknown or other valid types; format and version changed; properties
duplicated, removed or renamed; element order changed), binary list counts set to 0/1/2/255/huge,
ascii body tokens replaced, header/body splices across seeds, headers with thousands of
properties, elements or comment lines (a reader quadratic in them shows up as a slow read), and
stacks of these. Input files live on /dev/shm where it exists (creating a file on an overlay
/tmp costs about 1 ms, most of a small read's time).

Every input is read by ``read_ply`` in a separate child process, so that a hang (a numba loop
cannot be interrupted) or a crash is caught and attributed to its input; the child is restarted
after either. By default the child compiles the reader's numba kernels with bounds checking
(``NUMBA_BOUNDSCHECK=1``, into a private numba cache), so a kernel reading past a buffer raises
IndexError instead of silently reading neighbouring memory. Each read is measured with
``time.perf_counter`` and ``tracemalloc`` (which sees numpy and numba-runtime allocations).

An input fails when reading it
  * raises anything but ``PlyError`` (or kills the child, or takes longer than ``--timeout``);
  * issues a warning other than the reader's own ``PlyWarning`` (numpy's overflow warnings, say:
    a reader returns, warns about what it ignored, or raises, nothing else), or a ``PlyWarning``
    whose message does not start with the file's path;
  * returns a mesh that breaks the documented contract (float64 finite positions, int32
    triangles in range, float32 normals / uint8 RGBA colors of the right shape);
  * allocates more than ``MEMORY_FACTOR * file size + MEMORY_SLACK`` bytes at its peak.

Why 64x + 1 MiB: a valid file legitimately expands, most for polygon fans. An ascii index ``"0 "``
is 2 bytes of file and one triangle: 24 bytes in the kernel's int64 buffer, which grows by
doubling, then 12 bytes of int32 output; a binary 1-byte index gives 12 bytes of triangle plus
the gathered index rows. Measured peaks (tracemalloc, valid 200-400 KB files): one ascii
200k-gon 23.6x, ascii 255-gons 17.9x, binary 1-byte-index polygons 16.0x, ascii vertices with
ten columns 7.0x, ascii triangles 4.5x. 64x leaves more than 2.5x headroom over the worst of
those and still catches what matters: an allocation sized by a count the file cannot back, which
is unbounded in the file size. The 1 MiB covers the fixed costs of a read that do not scale with
the file (the 64 KiB header read, dtype and error objects, small scratch arrays), which dominate
for the few-hundred-byte inputs fuzzing produces. Reads are timed under tracemalloc, which slows
allocation-heavy Python code several-fold: the worst time printed is an upper bound.

Failing inputs are saved to ``--save`` (default ``fuzz-failures``) as ``<kind>-<n>.ply`` with a
``.txt`` holding the mutation and the error. Exit status 1 if anything failed.
"""

from __future__ import annotations

import argparse
import functools
import multiprocessing as mp
import os
import struct
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

SHARED_MODELS = ROOT.parent / "shared" / "models"
SMALL_MODELS = ("bunny_res4.ply", "box_mixed_faces.ply", "suzanne_quads.ply", "shark_polygons.ply")
MEMORY_FACTOR = 64
MEMORY_SLACK = 1 << 20

PLY_TYPES = (
    "char",
    "uchar",
    "short",
    "ushort",
    "int",
    "uint",
    "float",
    "double",
    "int8",
    "uint8",
    "int16",
    "uint16",
    "int32",
    "uint32",
    "float32",
    "float64",
)
BAD_TYPES = ("flaot", "int64", "uint64", "float16", "", "list", "string", "int32x", "UCHAR")
COUNT_VALUES = (
    "0",
    "1",
    "2",
    "3",
    "255",
    "65536",
    "2147483647",
    "2147483648",
    "4294967295",
    "4294967296",
    "9223372036854775807",
    "9223372036854775808",
    "18446744073709551617",
    "1" + "0" * 30,
    "9" * 400,
    "9" * 5000,
    "0" * 30 + "7",
    "-1",
    "-2147483648",
    "abc",
    "1e3",
    "0x10",
    "3.0",
    "+5",
    "",
    "1_000",
    "\xb2",
    "\xb9\xb2",
)  # latin-1 superscripts: str.isdigit() says yes, int() says no
FORMAT_LINES = (
    "format ascii 1.0",
    "format binary_little_endian 1.0",
    "format binary_big_endian 1.0",
    "format binary_middle_endian 1.0",
    "format ascii 2.0",
    "format ascii 1",
    "format ascii nan",
    "format ascii inf",
    "format ascii",
    "format ascii 1.0 extra",
    "format binary_little_endian 1e0",
    "format",
)
ASCII_TOKENS = (
    "-1",
    "0",
    "1",
    "2",
    "255",
    "256",
    "65535",
    "4294967296",
    "-2147483649",
    "1e400",
    "-1e400",
    "1e-400",
    "nan",
    "-inf",
    "inf",
    "infinity",
    "NaN",
    "abc",
    "3.5",
    "3.0",
    "9" * 400,
    "1" + "0" * 30,
    "0." + "1" * 40,
    "1" * 20 + "e-22",
    "0x1F",
    "+",
    "-",
    ".",
    "e5",
    "1e",
    "1e+",
    "--1",
    "1.2.3",
    "\x00",
    "\xff",
)


# --------------------------------------------------------------------------------------------
# Seeds


@dataclass
class Seed:
    """A valid PLY file split for mutation: header lines, body, and where its list counts are."""

    name: str
    data: bytes
    term: bytes
    lines: list[bytes]  # header lines, terminators stripped, "ply" .. "end_header"
    line_ends: list[int]  # byte offset just after each header line
    header_length: int
    binary: bool
    big: bool
    # (offset, size, signed) of the first list count fields of binary list elements
    list_counts: list[tuple[int, int, bool]] = field(default_factory=list)
    # (start, end) of the first ascii body tokens
    tokens: list[tuple[int, int]] = field(default_factory=list)

    @property
    def body(self) -> bytes:
        """The bytes after the header."""
        return self.data[self.header_length :]


_SIZES = {
    "char": 1,
    "uchar": 1,
    "short": 2,
    "ushort": 2,
    "int": 4,
    "uint": 4,
    "float": 4,
    "double": 8,
    "int8": 1,
    "uint8": 1,
    "int16": 2,
    "uint16": 2,
    "int32": 4,
    "uint32": 4,
    "float32": 4,
    "float64": 8,
}


def _split(name: str, data: bytes) -> Seed:
    """Split a valid PLY file into a Seed (the header is parsed here, independently of the reader)."""
    first = data.index(b"ply") + 3
    term = b"\r\n" if data[first : first + 2] == b"\r\n" else data[first : first + 1]
    if term not in (b"\r\n", b"\n", b"\r"):
        raise ValueError(f"{name}: no line terminator after 'ply'")
    lines, ends, pos = [], [], 0
    while True:
        j = data.index(term, pos)
        lines.append(data[pos:j])
        pos = j + len(term)
        ends.append(pos)
        if lines[-1].strip() == b"end_header":
            break
    fmt = next(l.split()[1] for l in lines if l.startswith(b"format"))
    seed = Seed(name, data, term, lines, ends, pos, fmt != b"ascii", fmt == b"binary_big_endian")
    elements: list[tuple[int, list[list[bytes]]]] = []
    for line in lines:
        toks = line.split()
        if toks and toks[0] == b"element":
            elements.append((int(toks[2]), []))
        elif toks and toks[0] == b"property":
            elements[-1][1].append([t.decode() for t in toks[1:]])
    if seed.binary:
        # walk the first records of every element to find list count fields (seed set-up only)
        pos = seed.header_length
        for count, props in elements:
            if not any(p[0] == "list" for p in props):
                pos += count * sum(_SIZES[p[0]] for p in props)
                continue
            for r in range(count):
                if pos >= len(data):  # a mutated count may promise more than the file holds
                    break
                for p in props:
                    if p[0] == "list":
                        cs = _SIZES[p[1]]
                        signed = not p[1].startswith("u")
                        if r < 8:
                            seed.list_counts.append((pos, cs, signed))
                        n = int.from_bytes(
                            data[pos : pos + cs], "big" if seed.big else "little", signed=signed
                        )
                        pos += cs + max(n, 0) * _SIZES[p[2]]
                    else:
                        pos += _SIZES[p[0]]
    else:
        pos = seed.header_length
        while pos < len(data) and len(seed.tokens) < 400:
            while pos < len(data) and data[pos] in b" \t\r\n":
                pos += 1
            s = pos
            while pos < len(data) and data[pos] not in b" \t\r\n":
                pos += 1
            if pos > s:
                seed.tokens.append((s, pos))
    return seed


def _hand_polygons(fmt: str) -> bytes:
    """A small file with what write_ply never writes: polygons of mixed size, a ushort list count,
    double positions, float diffuse colors, a scalar after the face list, extra elements with
    and without lists before and after the faces, and triangle strips (restarts, a degenerate
    joint, a strip too short for a triangle) next to the faces."""
    rng = np.random.default_rng(3)
    nv = 9
    pos = rng.normal(size=(nv, 3))
    col = rng.random((nv, 3))
    polys = [[0, 1, 2], [2, 3, 4, 5], [5, 6, 7, 8, 0], [1, 3, 5, 7, 8, 4], [8, 7, 6]]
    extra = [[1, 2], [], [3, 4, 5]]
    strips = [[-1, 0, 1, 2, 3, 3, 4, 5, -1, 6], [7, 8, 0, -1, -1]]
    header = [
        "ply",
        f"format {fmt} 1.0",
        "comment hand-built polygons",
        "obj_info fuzz seed",
        "element material 2",
        "property uchar id",
        "property list uchar short tags",
        f"element vertex {nv}",
        "property double x",
        "property double y",
        "property double z",
        "property float diffuse_red",
        "property float diffuse_green",
        "property float diffuse_blue",
        "property int16 confidence",
        f"element face {len(polys)}",
        "property list ushort uint vertex_index",
        "property uchar flags",
        f"element edge {len(extra)}",
        "property list int uint8 items",
        f"element tristrips {len(strips)}",
        "property list uint8 int vertex_indices",
        "end_header",
    ]
    out = [("\n".join(header) + "\n").encode()]
    if fmt == "ascii":
        out.append(b"0 2 7 -7\n1 0\n")
        for p, c in zip(pos, col):
            out.append(
                (" ".join(f"{v:.17g}" for v in p) + " " + " ".join(f"{v:.9g}" for v in c) + " -3\n").encode()
            )
        for k, poly in enumerate(polys):
            out.append(f"{len(poly)} {' '.join(map(str, poly))} {k}\n".encode())
        for items in extra + strips:
            out.append(f"{len(items)} {' '.join(map(str, items))}\n".encode())
        return b"".join(out)
    bo = ">" if fmt == "binary_big_endian" else "<"
    out.append(struct.pack(bo + "BBhh", 0, 2, 7, -7) + struct.pack(bo + "BB", 1, 0))
    for p, c in zip(pos, col):
        out.append(struct.pack(bo + "3d3fh", *p, *c, -3))
    for k, poly in enumerate(polys):
        out.append(struct.pack(bo + f"H{len(poly)}IB", len(poly), *poly, k))
    for items in extra:
        out.append(struct.pack(bo + f"i{len(items)}B", len(items), *items))
    for items in strips:
        out.append(struct.pack(bo + f"B{len(items)}i", len(items), *items))
    return b"".join(out)


def generated_seeds(directory: Path) -> list[Seed]:
    """Small files in all three formats, written by ``write_ply`` and by hand (no shared folder needed)."""
    from parrender.mesh.ply import write_ply

    # a 4 x 4 vertex grid: 18 triangles, with normals and RGBA colors
    u, v = np.meshgrid(np.arange(4.0), np.arange(4.0))
    positions = np.column_stack([u.ravel(), v.ravel(), np.sin(u.ravel() + v.ravel())])
    quads = np.array(
        [[r * 4 + c, r * 4 + c + 1, (r + 1) * 4 + c + 1, (r + 1) * 4 + c] for r in range(3) for c in range(3)]
    )
    triangles = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    normals = np.tile(np.array([0.0, 0.0, 1.0], np.float32), (16, 1))
    colors = np.column_stack(
        [np.arange(16) * 16, np.full(16, 200), np.arange(16)[::-1] * 8, np.arange(16) * 10]
    ).astype(np.uint8)
    seeds = []
    for fmt in ("ascii", "binary_little_endian", "binary_big_endian"):
        path = directory / f"grid_{fmt}.ply"
        write_ply(
            path, positions, triangles, normals=normals, colors=colors, comments=["fuzz seed"], format=fmt
        )
        seeds.append(_split(path.name, path.read_bytes()))
        seeds.append(_split(f"polygons_{fmt}.ply", _hand_polygons(fmt)))
    return seeds


def shared_seeds(models: Path) -> list[Seed]:
    """The small real models, where the shared folder exists."""
    return [_split(name, (models / name).read_bytes()) for name in SMALL_MODELS if (models / name).is_file()]


# --------------------------------------------------------------------------------------------
# Mutations: each takes (rng, seed, all seeds) and returns (label, bytes)


def _show(value) -> str:
    """repr for a label, clipped: some mutated values are thousands of characters long."""
    text = repr(value)
    return text if len(text) <= 60 else f"{text[:40]}...({len(text)} chars)"


def _header(seed: Seed, lines: list[bytes], body: bytes | None = None) -> bytes:
    return seed.term.join(lines) + seed.term + (seed.body if body is None else body)


def _elements(lines: list[bytes]) -> list[int]:
    return [i for i, l in enumerate(lines) if l.split()[:1] == [b"element"]]


def _properties(lines: list[bytes]) -> list[int]:
    return [i for i, l in enumerate(lines) if l.split()[:1] == [b"property"]]


def _blocks(lines: list[bytes]) -> tuple[list[bytes], list[list[bytes]], list[bytes]]:
    """(lines before the first element, element blocks, end_header line and after)."""
    els = _elements(lines)
    end = len(lines) - 1
    if not els:
        return lines[:end], [], lines[end:]
    blocks = [lines[a:b] for a, b in zip(els, els[1:] + [end])]
    return lines[: els[0]], blocks, lines[end:]


def mut_flip(rng, seed, seeds):
    data = bytearray(seed.data)
    where = []
    for _ in range(int(rng.integers(1, 9))):
        if rng.random() < 0.4:
            i = int(rng.integers(0, seed.header_length))
        else:
            i = int(rng.integers(0, len(data)))
        if rng.random() < 0.5:
            data[i] ^= 1 << int(rng.integers(0, 8))
        else:
            data[i] = int(rng.integers(0, 256))
        where.append(i)
    return f"flip bytes at {where}", bytes(data)


def mut_truncate(rng, seed, seeds):
    cut = int(rng.integers(seed.header_length, len(seed.data) + 1))
    return f"truncate body at {cut}", seed.data[:cut]


def mut_count(rng, seed, seeds):
    lines = list(seed.lines)
    i = int(rng.choice(_elements(lines)))
    toks = lines[i].split()
    value = str(rng.choice(COUNT_VALUES))
    if rng.random() < 0.3:
        value = str(int(toks[2]) + int(rng.integers(-3, 4)))
    lines[i] = b" ".join(toks[:2] + [value.encode("latin-1")])
    return f"line {i + 1} count -> {_show(value)}", _header(seed, lines)


def mut_type(rng, seed, seeds):
    lines = list(seed.lines)
    i = int(rng.choice(_properties(lines)))
    toks = lines[i].split()
    pool = BAD_TYPES if rng.random() < 0.3 else PLY_TYPES
    new = str(rng.choice(pool)).encode()
    if toks[1] == b"list":
        k = int(rng.integers(2, 4))  # count type or item type
        if rng.random() < 0.2:  # a list turned into a scalar, or the reverse below
            toks = [b"property", new, toks[-1]]
        else:
            toks[k] = new
    elif rng.random() < 0.2:
        toks = [b"property", b"list", str(rng.choice(PLY_TYPES)).encode(), new, toks[-1]]
    else:
        toks[1] = new
    lines[i] = b" ".join(toks)
    return f"line {i + 1} -> {_show(lines[i])}", _header(seed, lines)


def mut_format(rng, seed, seeds):
    lines = list(seed.lines)
    i = next(k for k, l in enumerate(lines) if l.startswith(b"format"))
    new = str(rng.choice(FORMAT_LINES)).encode()
    if rng.random() < 0.15:
        lines.insert(i + 1, new)  # a second format line
    else:
        lines[i] = new
    return f"format -> {new!r}", _header(seed, lines)


def mut_structure(rng, seed, seeds):
    lines = list(seed.lines)
    props = _properties(lines)
    pre, blocks, post = _blocks(lines)
    op = int(rng.integers(0, 10))
    if op == 0 and props:  # duplicate a property
        i = int(rng.choice(props))
        lines.insert(i, lines[i])
        what = f"duplicate line {i + 1}"
    elif op == 1 and props:  # remove a property
        i = int(rng.choice(props))
        del lines[i]
        what = f"remove line {i + 1}"
    elif op == 2 and len(blocks) > 1:  # element order changed
        order = rng.permutation(len(blocks))
        lines = pre + [l for k in order for l in blocks[k]] + post
        what = f"element order {order.tolist()}"
    elif op == 3 and blocks:  # an element block duplicated or removed
        k = int(rng.integers(0, len(blocks)))
        if rng.random() < 0.5:
            blocks.insert(k, blocks[k])
            what = f"duplicate element block {k}"
        else:
            del blocks[k]
            what = f"remove element block {k}"
        lines = pre + [l for b in blocks for l in b] + post
    elif op == 4 and props:  # rename a property
        i = int(rng.choice(props))
        toks = lines[i].split()
        toks[-1] = str(
            rng.choice(
                [
                    "x",
                    "y",
                    "z",
                    "nx",
                    "red",
                    "alpha",
                    "vertex_indices",
                    "vertex_index",
                    "vertex_indices\0n",
                    "x\0n",
                    "diffuse_red",
                    "",
                    "é",
                    "x y",
                    "\x01",
                ]
            )
        ).encode("latin-1")
        lines[i] = b" ".join(toks)
        what = f"rename on line {i + 1}: {lines[i]!r}"
    elif op == 5 and props:  # move a property into another element
        i = int(rng.choice(props))
        line = lines.pop(i)
        els = _elements(lines)
        j = int(rng.choice(els)) + 1
        lines.insert(j, line)
        what = f"move line {i + 1} to {j + 1}"
    elif op == 6:  # rename an element
        els = _elements(lines)
        i = int(rng.choice(els))
        toks = lines[i].split()
        toks[1] = str(rng.choice(["vertex", "face", "edge", "vertices", "faces", ""])).encode()
        lines[i] = b" ".join(t for t in toks if t)
        what = f"element renamed: {lines[i]!r}"
    elif op == 7:  # junk line somewhere in the header
        i = int(rng.integers(1, len(lines)))
        junk = bytes(
            rng.choice(
                [
                    b"frobnicate 3",
                    b"element",
                    b"property",
                    b"property float",
                    b"comment \xff\xfe",
                    b"end_header",
                    b"ply",
                    b"\x00\x01",
                    b"   ",
                    b"property list uchar int",
                    b"element vertex 1 2",
                ]
            )
        )
        lines.insert(i, junk)
        what = f"insert {junk!r} at line {i + 1}"
    elif op == 8:  # end_header removed or mangled
        lines[-1] = bytes(rng.choice([b"end_headerx", b"end header", b"", b"END_HEADER"]))
        what = f"end_header -> {lines[-1]!r}"
    else:  # other line terminators for some lines
        term = bytes(rng.choice([b"\r\n", b"\r", b"\n", b"\n\r"]))
        k = int(rng.integers(1, len(lines)))
        data = seed.term.join(lines[:k]) + term + term.join(lines[k:]) + term + seed.body
        return f"terminator {term!r} from line {k + 1}", data
    return what, _header(seed, lines)


def _count_bytes(value: int, size: int, signed: bool, big: bool) -> bytes:
    return (value % (1 << (8 * size))).to_bytes(size, "big" if big else "little")


def mut_list_count(rng, seed, seeds):
    if not seed.list_counts:
        return mut_ascii_token(rng, seed, seeds)
    data = bytearray(seed.data)
    where = []
    for _ in range(int(rng.integers(1, 3))):
        off, size, signed = seed.list_counts[int(rng.integers(0, len(seed.list_counts)))]
        top = (1 << (8 * size)) - 1
        value = int(rng.choice([0, 1, 2, 3, 4, 255, top, top // 2, top // 2 + 1, 65535, -1]))
        data[off : off + size] = _count_bytes(value, size, signed, seed.big)
        where.append((off, value))
    return f"list counts {where}", bytes(data)


def mut_ascii_token(rng, seed, seeds):
    if not seed.tokens:
        return mut_list_count(rng, seed, seeds) if seed.list_counts else mut_flip(rng, seed, seeds)
    s, e = seed.tokens[int(rng.integers(0, len(seed.tokens)))]
    op = rng.random()
    if op < 0.7:
        new = str(rng.choice(ASCII_TOKENS)).encode("latin-1")
    elif op < 0.8:
        new = b""
    elif op < 0.9:
        new = seed.data[s:e] + b" " + str(rng.choice(ASCII_TOKENS)).encode("latin-1")
    else:
        new = seed.data[s:e] + bytes(rng.choice([b"\n", b"\r", b"\r\n", b"\n\n"]))
    return f"token {seed.data[s:e]!r} at {s} -> {new!r}", seed.data[:s] + new + seed.data[e:]


def mut_splice(rng, seed, seeds):
    other = seeds[int(rng.integers(0, len(seeds)))]
    return f"header of {seed.name} + body of {other.name}", seed.data[: seed.header_length] + other.body


GROW_SIZES = (100, 2000, 20000)


def mut_grow(rng, seed, seeds, sizes=GROW_SIZES):
    """Headers and tokens far larger than usual: a reader that is quadratic in the number of
    properties or elements, or in a token's length, shows up as a slow read of a small file."""
    lines = list(seed.lines)
    n = int(rng.choice(sizes))
    op = int(rng.integers(0, 5))
    if op == 0:  # many properties in one element
        i = int(rng.choice(_elements(lines))) + 1
        kind = rng.choice([b"uchar", b"list uchar uchar"])
        lines[i:i] = [b"property %s extra%d" % (kind, k) for k in range(n)]
        what = f"{n} '{kind.decode()}' properties at line {i + 1}"
    elif op == 1:  # many elements (count 0: the body stays as it is)
        i = int(rng.choice(_elements(lines)))
        block = []
        for k in range(n):
            block += [b"element extra%d 0" % k, b"property uchar a"]
        lines[i:i] = block
        what = f"{n} empty elements before line {i + 1}"
    elif op == 2:  # one very long comment line
        lines.insert(2, b"comment " + b"x" * (n * 50))
        what = f"comment of {n * 50} bytes"
    elif op == 3 and seed.tokens:  # one very long number token
        s, e = seed.tokens[int(rng.integers(0, len(seed.tokens)))]
        token = rng.choice([b"1" * (n * 10), b"0." + b"3" * (n * 10), b"1e" + b"9" * n])
        return f"token at {s} -> {len(token)}-byte number", seed.data[:s] + token + seed.data[e:]
    else:  # many comment lines
        lines[2:2] = [b"comment %d" % k for k in range(n)]
        what = f"{n} comment lines"
    return what, _header(seed, lines)


MUTATORS = (
    mut_flip,
    mut_truncate,
    mut_count,
    mut_type,
    mut_format,
    mut_structure,
    mut_list_count,
    mut_ascii_token,
    mut_splice,
    mut_grow,
)


def random_input(rng, seeds: list[Seed], mutators=MUTATORS) -> tuple[str, bytes]:
    """One random mutation, or a stack of two or three applied one after another."""
    seed = seeds[int(rng.integers(0, len(seeds)))]
    depth = 1 if rng.random() < 0.7 else int(rng.integers(2, 4))
    labels = []
    data = seed.data
    for _ in range(depth):
        fn = mutators[int(rng.integers(0, len(mutators)))]
        try:
            current = seed if data is seed.data else _split(seed.name, data)
        except Exception:  # noqa: BLE001 - the seed parser is not the code under test
            current = None  # already too broken to parse as a seed: only byte-level mutations
        if current is None:
            fn = mut_flip if rng.random() < 0.5 else mut_truncate
            current = Seed(
                seed.name, data, seed.term, [], [], min(seed.header_length, len(data)), seed.binary, seed.big
            )
        label, data = fn(rng, current, seeds)
        labels.append(label)
    return f"{seed.name}: " + " | ".join(labels), data


def systematic_inputs(seeds: list[Seed]):
    """Deterministic inputs: for every seed, truncation at every header line boundary (and at the
    end of the magic, mid-line), every header line deleted, every element count set to each
    special value, every element stripped of its properties, a scalar named like the reader's
    internal count field next to every list, and the first list counts set to 0/1/2/255/max."""
    for seed in seeds:
        for k, end in enumerate(seed.line_ends):
            yield f"{seed.name}: truncate after header line {k + 1}", seed.data[:end]
            yield (
                f"{seed.name}: truncate before the terminator of header line {k + 1}",
                seed.data[: end - len(seed.term)],
            )
        yield f"{seed.name}: truncate mid-line 2", seed.data[: seed.line_ends[0] + 3]
        for k in range(1, len(seed.lines)):
            lines = seed.lines[:k] + seed.lines[k + 1 :]
            yield f"{seed.name}: delete header line {k + 1}", _header(seed, lines)
        for i in _elements(seed.lines):
            for value in COUNT_VALUES:
                lines = list(seed.lines)
                toks = lines[i].split()
                lines[i] = b" ".join(toks[:2] + [value.encode("latin-1")])
                yield f"{seed.name}: line {i + 1} count -> {_show(value)}", _header(seed, lines)
        for i in _elements(seed.lines):
            # the element keeps its count but loses its properties: records of zero bytes
            end = next(
                (k for k in range(i + 1, len(seed.lines)) if not seed.lines[k].startswith(b"property")),
                len(seed.lines) - 1,
            )
            for value in ("0", "5", "9223372036854775808", "18446744073709551617"):
                lines = (
                    seed.lines[:i]
                    + [b" ".join(seed.lines[i].split()[:2] + [value.encode()])]
                    + seed.lines[end:]
                )
                yield (
                    f"{seed.name}: element on line {i + 1} without properties, count {value}",
                    _header(seed, lines),
                )
        for i in _properties(seed.lines):
            toks = seed.lines[i].split()
            if toks[1] == b"list":
                # a scalar whose name is the reader's internal name for this list's count field
                lines = seed.lines[: i + 1] + [b"property uchar " + toks[-1] + b"\0n"] + seed.lines[i + 1 :]
                yield (
                    f"{seed.name}: property {toks[-1].decode('latin-1')}\\0n after line {i + 1}",
                    _header(seed, lines),
                )
        for off, size, signed in seed.list_counts[:4]:
            top = (1 << (8 * size)) - 1
            for value in sorted({0, 1, 2, 255, top, top // 2 + 1}):
                data = bytearray(seed.data)
                data[off : off + size] = _count_bytes(value, size, signed, seed.big)
                yield f"{seed.name}: list count at {off} -> {value}", bytes(data)


# --------------------------------------------------------------------------------------------
# Reading in a child process


def _check_mesh(mesh, size: int) -> str | None:
    """What is wrong with a mesh read_ply returned, or None."""
    n = mesh.positions.shape[0]
    if mesh.positions.dtype != np.float64 or mesh.positions.shape != (n, 3):
        return f"positions {mesh.positions.dtype} {mesh.positions.shape}"
    if not np.isfinite(mesh.positions).all():
        return "non-finite positions"
    t = mesh.triangles
    if t.dtype != np.int32 or t.ndim != 2 or t.shape[1] != 3:
        return f"triangles {t.dtype} {t.shape}"
    if t.size and (t.min() < 0 or t.max() >= n):
        return f"triangle index out of [0, {n})"
    if mesh.normals is not None and (mesh.normals.dtype != np.float32 or mesh.normals.shape != (n, 3)):
        return f"normals {mesh.normals.dtype} {mesh.normals.shape}"
    if mesh.colors is not None and (mesh.colors.dtype != np.uint8 or mesh.colors.shape != (n, 4)):
        return f"colors {mesh.colors.dtype} {mesh.colors.shape}"
    return None


def _kernels(package) -> list:
    """The numba dispatchers defined in the modules of ``package``."""
    import importlib
    import pkgutil

    found = {}
    for info in pkgutil.iter_modules(package.__path__):
        module = importlib.import_module(f"{package.__name__}.{info.name}")
        for obj in vars(module).values():
            if hasattr(obj, "overloads") and hasattr(obj, "py_func"):
                found[id(obj)] = obj
    return list(found.values())


def _compiled_signatures(kernels: list) -> int:
    """How many type signatures these numba kernels have compiled (or loaded) so far."""
    return sum(len(k.overloads) for k in kernels)


def _read_measured(read_ply, PlyError, path: Path):
    """(mesh, status, detail, seconds, peak bytes, PlyWarnings issued) of one read."""
    import traceback
    import tracemalloc
    import warnings

    from parrender.mesh.ply import PlyWarning

    base = tracemalloc.get_traced_memory()[0]
    tracemalloc.reset_peak()
    mesh = None
    t = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            mesh = read_ply(path)
            status, detail = "ok", None
        except PlyError as e:
            status, detail = "PlyError", str(e)
        except BaseException as e:  # noqa: BLE001 - exactly what the fuzzer is looking for
            status, detail = "error", "".join(traceback.format_exception(e))
    seconds = time.perf_counter() - t
    peak = tracemalloc.get_traced_memory()[1] - base
    # the reader's own warning (data it ignored, e.g. bytes after the last element) is part of
    # its contract when it names the file; anything else (numpy's "overflow encountered") is not
    own = [w for w in caught if issubclass(w.category, PlyWarning) and str(w.message).startswith(f"{path}: ")]
    other = [w for w in caught if w not in own]
    if other and status != "error":
        status, detail = "warning", "; ".join(f"{w.category.__name__}: {w.message}" for w in other)
    return mesh, status, detail, seconds, peak, len(own)


def _child(conn, workdir: str, boundscheck: bool) -> None:
    """Read every input sent over ``conn``; answer (status, detail, seconds, peak bytes, compiled)."""
    if boundscheck:
        os.environ["NUMBA_BOUNDSCHECK"] = "1"
        os.environ["NUMBA_CACHE_DIR"] = os.path.join(
            tempfile.gettempdir(), "parrender-fuzz-numba-boundscheck"
        )
    import tracemalloc

    from parrender.mesh import ply
    from parrender.mesh.ply import PlyError, read_ply, write_ply

    path = Path(workdir) / "input.ply"
    # compile / load the usual kernels before measuring: binary fixed and variable faces, ascii
    write_ply(path, np.eye(3), np.array([[0, 1, 2]]))
    read_ply(path)
    path.write_bytes(_hand_polygons("binary_little_endian"))
    read_ply(path)
    path.write_bytes(_hand_polygons("ascii"))
    read_ply(path)
    kernels = _kernels(ply)
    tracemalloc.start()
    conn.send("ready")
    while True:
        data = conn.recv()
        if data is None:
            return
        path.write_bytes(data)
        before = _compiled_signatures(kernels)
        mesh, status, detail, seconds, peak, warned = _read_measured(read_ply, PlyError, path)
        compiled = _compiled_signatures(kernels) > before
        if compiled:
            # A kernel met new argument types (e.g. an int16 list count) and numba compiled, or
            # loaded from its cache, a specialization: that costs time and memory once per type
            # combination, not per input. Measure the read again, now compiled.
            del mesh
            mesh, status, detail, seconds, peak, warned = _read_measured(read_ply, PlyError, path)
        if mesh is not None:
            problem = _check_mesh(mesh, len(data))
            if problem:
                status, detail = "invalid", problem
        del mesh
        conn.send((status, detail, seconds, peak, compiled, warned))


@dataclass
class Result:
    """What reading one input did."""

    label: str
    size: int
    status: str  # ok, PlyError; failures: error, warning, invalid, memory, hang, crash
    detail: str | None
    seconds: float
    peak: int
    compiled: bool = False  # the read compiled a kernel specialization (then measured again)
    data: bytes = field(default=b"", repr=False)  # kept for failures only, to save them
    warned: int = 0  # PlyWarnings the read issued (expected, e.g. for junk after the last element)

    @property
    def failed(self) -> bool:
        """Anything but a clean read or a PlyError."""
        return self.status not in ("ok", "PlyError")


class Runner:
    """A child process that reads inputs one at a time; restarted after a hang or a crash."""

    def __init__(self, workdir: Path, timeout: float, boundscheck: bool):
        self.workdir = workdir
        self.timeout = timeout
        self.boundscheck = boundscheck
        self.ctx = mp.get_context("spawn")
        self.proc = None
        self.conn = None

    def _start(self) -> None:
        parent, child = self.ctx.Pipe()
        self.proc = self.ctx.Process(
            target=_child, args=(child, str(self.workdir), self.boundscheck), daemon=True
        )
        self.proc.start()
        child.close()
        self.conn = parent
        # compiling the kernels with bounds checks takes a while the first time
        if not parent.poll(600) or parent.recv() != "ready":
            raise RuntimeError("fuzz child did not start")

    def _stop(self) -> None:
        if self.proc is not None:
            if self.proc.is_alive():
                self.proc.kill()
            self.proc.join(10)
            self.conn.close()
        self.proc = self.conn = None

    def run(self, label: str, data: bytes) -> Result:
        """Read ``data`` in the child under the time bound."""
        if self.proc is None:
            self._start()
        t = time.perf_counter()
        try:
            self.conn.send(data)
            if not self.conn.poll(self.timeout):
                self._stop()
                return Result(
                    label, len(data), "hang", f"no answer within {self.timeout} s", time.perf_counter() - t, 0
                )
            status, detail, seconds, peak, compiled, warned = self.conn.recv()
        except (EOFError, OSError, BrokenPipeError):
            code = self.proc.exitcode if self.proc is not None else None
            self._stop()
            return Result(
                label, len(data), "crash", f"child died (exit code {code})", time.perf_counter() - t, 0
            )
        if status in ("ok", "PlyError") and peak > MEMORY_FACTOR * len(data) + MEMORY_SLACK:
            detail = f"allocated {peak} bytes for a {len(data)}-byte file ({status}: {detail})"
            status = "memory"
        return Result(label, len(data), status, detail, seconds, peak, compiled, warned=warned)

    def close(self) -> None:
        """Stop the child."""
        if self.conn is not None:
            try:
                self.conn.send(None)
            except (OSError, BrokenPipeError):
                pass
        self._stop()


@dataclass
class Summary:
    """Counts and extremes of one fuzzing run."""

    results: list[Result]
    systematic: int
    elapsed: float

    def count(self, status: str) -> int:
        """How many inputs ended with ``status``."""
        return sum(r.status == status for r in self.results)

    @property
    def failures(self) -> list[Result]:
        """Inputs that did anything but read or raise PlyError."""
        return [r for r in self.results if r.failed]

    @property
    def worst_time(self) -> Result:
        """The slowest read."""
        return max(self.results, key=lambda r: r.seconds)

    @property
    def worst_ratio(self) -> Result:
        """The read with the largest peak allocation per byte of input."""
        return max(self.results, key=lambda r: r.peak / max(r.size, 1))

    def worst_ratio_from(self, size: int) -> Result | None:
        """Like ``worst_ratio`` among inputs of at least ``size`` bytes (where fixed costs no longer dominate)."""
        big = [r for r in self.results if r.size >= size]
        return max(big, key=lambda r: r.peak / r.size) if big else None

    @property
    def worst_bound_use(self) -> Result:
        """The read closest to the allocation bound."""
        return max(self.results, key=lambda r: r.peak / (MEMORY_FACTOR * r.size + MEMORY_SLACK))


def fuzz(
    iterations: int,
    seed: int = 0,
    time_budget: float | None = None,
    timeout: float = 10.0,
    models: Path | None = SHARED_MODELS,
    boundscheck: bool = True,
    systematic: bool = True,
    save: Path | None = None,
    progress=None,
    grow_sizes=GROW_SIZES,
) -> Summary:
    """Run the systematic pass and ``iterations`` random mutations; return the results.

    ``time_budget`` (seconds) stops the run early, after the systematic pass at the earliest if
    that alone exceeds it. Failing inputs are written to ``save`` when given. ``grow_sizes``
    are the line counts the header-growing mutation picks from (smaller: a quicker run).
    """
    mutators = tuple(functools.partial(mut_grow, sizes=grow_sizes) if m is mut_grow else m for m in MUTATORS)
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    results: list[Result] = []
    # on tmpfs where there is one: creating and truncating a file there costs 20 us, on an
    # overlay /tmp about 1 ms, which would be most of a small read's time
    shm = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
    with tempfile.TemporaryDirectory(prefix="parrender-fuzz-", dir=shm) as tmp:
        tmp_path = Path(tmp)
        seeds = generated_seeds(tmp_path)
        if models is not None and Path(models).is_dir():
            seeds += shared_seeds(Path(models))
        runner = Runner(tmp_path, timeout, boundscheck)
        try:
            fixed = list(systematic_inputs(seeds)) if systematic else []
            for label, data in fixed:
                results.append(_keep(runner.run(label, data), data))
            for k in range(iterations):
                if time_budget is not None and time.perf_counter() - t0 > time_budget:
                    break
                label, data = random_input(rng, seeds, mutators)
                results.append(_keep(runner.run(label, data), data))
                if progress and (k + 1) % 1000 == 0:
                    progress(f"{k + 1} random inputs, {sum(r.failed for r in results)} failures")
            summary = Summary(results, len(fixed), time.perf_counter() - t0)
        finally:
            runner.close()
    if save is not None:
        _save_failures(summary, Path(save))
    return summary


def _keep(result: Result, data: bytes) -> Result:
    if result.failed:
        result.data = data
    return result


def _save_failures(summary: Summary, folder: Path) -> None:
    """Write each failing input and what went wrong with it."""
    failures = summary.failures
    if not failures:
        return
    folder.mkdir(parents=True, exist_ok=True)
    for n, r in enumerate(failures):
        stem = f"{r.status}-{n:04d}"
        (folder / f"{stem}.ply").write_bytes(r.data)
        (folder / f"{stem}.txt").write_text(f"{r.label}\n\n{r.detail}\n", encoding="utf-8")


def main(argv=None) -> int:
    """CLI entry point; see the module docstring."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--iterations", type=int, default=5000, help="random mutations after the systematic pass")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-budget", type=float, default=None, help="stop after this many seconds")
    ap.add_argument(
        "--timeout", type=float, default=10.0, help="seconds one read may take before it counts as a hang"
    )
    ap.add_argument("--models", type=Path, default=SHARED_MODELS, help="folder with the small real models")
    ap.add_argument("--save", type=Path, default=Path("fuzz-failures"), help="folder for failing inputs")
    ap.add_argument("--no-boundscheck", action="store_true", help="run the kernels as compiled normally")
    ap.add_argument("--no-systematic", action="store_true", help="only the random mutations")
    args = ap.parse_args(argv)
    s = fuzz(
        args.iterations,
        args.seed,
        args.time_budget,
        args.timeout,
        args.models,
        not args.no_boundscheck,
        not args.no_systematic,
        args.save,
        progress=lambda m: print(m, flush=True),
    )
    n = len(s.results)
    print(
        f"inputs: {n} ({s.systematic} systematic, {n - s.systematic} random, seed {args.seed}) "
        f"in {s.elapsed:.1f} s, bounds checks {'off' if args.no_boundscheck else 'on'}"
    )
    print(
        f"kernel specializations compiled during the run: {sum(r.compiled for r in s.results)} "
        "(those reads measured a second time)"
    )
    print(
        f"ok: {s.count('ok')} ({sum(r.warned > 0 for r in s.results)} with a PlyWarning)  "
        f"PlyError: {s.count('PlyError')}  failures: {len(s.failures)} "
        + " ".join(
            f"{k}: {s.count(k)}"
            for k in ("error", "warning", "invalid", "memory", "hang", "crash")
            if s.count(k)
        )
    )
    w = s.worst_time
    print(f"worst time: {w.seconds * 1e3:.1f} ms ({w.size} bytes; {w.label})")
    w = s.worst_ratio
    print(
        f"worst allocation ratio: {w.peak / max(w.size, 1):.1f}x ({w.peak} bytes peak for {w.size} bytes; {w.label})"
    )
    w = s.worst_ratio_from(16384)
    if w is not None:
        print(
            f"worst allocation ratio among inputs of 16 KiB or more: {w.peak / w.size:.1f}x "
            f"({w.peak} bytes peak for {w.size} bytes; {w.label})"
        )
    w = s.worst_bound_use
    bound = MEMORY_FACTOR * w.size + MEMORY_SLACK
    print(
        f"closest to the allocation bound ({MEMORY_FACTOR}x size + {MEMORY_SLACK >> 20} MiB): "
        f"{100 * w.peak / bound:.1f}% ({w.peak} of {bound} bytes; {w.label})"
    )
    for r in s.failures[:20]:
        print(
            f"FAIL {r.status}: {r.label}\n    {(r.detail or '').strip().splitlines()[-1] if r.detail else ''}"
        )
    if s.failures:
        print(f"{len(s.failures)} failing inputs saved to {args.save}/")
    return 1 if s.failures else 0


if __name__ == "__main__":
    sys.exit(main())
