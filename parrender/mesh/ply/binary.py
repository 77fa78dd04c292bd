"""The binary body of a PLY file (either byte order), read from the memory-mapped file.

Elements whose records have a fixed size (only scalars, or lists that all have the same length)
are viewed in place through a structured numpy dtype over the mapping. A list element is first
*assumed* fixed-stride with the counts found in its first record; the guess is verified by
comparing every count field against it in one vectorized pass, which is exact (record k starts
where the guess says iff records 0..k-1 all had the guessed counts). Only when that fails does a
numba kernel walk the records, in two passes for faces (count the triangles, then fill).

Triangle strips (``tristrips``) are always walked that way: a strip file typically holds a single
record with one long list, and which strip triangles survive depends on the indices. Each record's
list holds strips separated by -1, and each record starts a new strip. Triangle i of a strip is
``(s[i], s[i+1], s[i+2])``, the first two swapped for odd i so that all keep the strip's
orientation; triangles with a repeated vertex (the joints chaining strips) are dropped, strips of
fewer than 3 indices give none. Other indices are checked as face indices are; a negative index
other than -1 is an error. An unsigned list cannot hold -1, so all its values are indices
(4294967295 is out of range, not a restart). The ascii body (``ascii.py``) triangulates strips by
the same rules.

After the last element, NUL padding and whitespace (space, tab, CR, LF) are what exporters append;
where other bytes start is returned for the reader's trailing-data warning.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .errors import E_INDEX, E_NEGCOUNT, E_SHORT, E_TRUNC, PlyError, index_message
from .header import PlyElementInfo, PlyHeader
from .layout import MeshLayout, PlyBody
from .types import CANON

_SIZE = np.array([size for _, _, size in CANON.values()], dtype=np.int64)
"""Byte size per kernel type code."""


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
            v = (
                (np.int64(buf[p]) << 24)
                | (np.int64(buf[p + 1]) << 16)
                | (np.int64(buf[p + 2]) << 8)
                | np.int64(buf[p + 3])
            )
        else:
            v = (
                np.int64(buf[p])
                | (np.int64(buf[p + 1]) << 8)
                | (np.int64(buf[p + 2]) << 16)
                | (np.int64(buf[p + 3]) << 24)
            )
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
            err[0] = E_INDEX
            err[1] = q
            err[2] = r
            err[3] = p
            err[4] = v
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
                    err[0] = E_TRUNC
                    err[1] = pos
                    err[2] = r
                    err[3] = p
                    return pos, ntri
                pos += psize[p]
                continue
            cs = _SIZE[pctype[p]]
            if pos + cs > n:
                err[0] = E_TRUNC
                err[1] = pos
                err[2] = r
                err[3] = p
                return pos, ntri
            c = _rd_int(buf, pos, pctype[p], big)
            if c < 0:
                err[0] = E_NEGCOUNT
                err[1] = pos
                err[2] = r
                err[3] = p
                err[4] = c
                return pos, ntri
            if p == cap and c < 3 and not strip:
                err[0] = E_SHORT
                err[1] = pos
                err[2] = r
                err[3] = p
                err[4] = c
                return pos, ntri
            pos += cs
            isz = psize[p]
            if pos + c * isz > n:
                err[0] = E_TRUNC
                err[1] = pos
                err[2] = r
                err[3] = p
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
                        err[0] = E_INDEX
                        err[1] = pos
                        err[2] = r
                        err[3] = p
                        err[4] = a
                        return pos, ntri
                    if b < 0 or b >= nverts:
                        err[0] = E_INDEX
                        err[1] = pos + isz
                        err[2] = r
                        err[3] = p
                        err[4] = b
                        return pos, ntri
                    for j in range(2, c):
                        q = pos + j * isz
                        v = _rd_int(buf, q, it, big)
                        if v < 0 or v >= nverts:
                            err[0] = E_INDEX
                            err[1] = q
                            err[2] = r
                            err[3] = p
                            err[4] = v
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
def _minmax_i32(a):
    # one pass instead of separate min() and max()
    lo = np.int64(2**62)
    hi = -lo
    flat = a.reshape(-1)
    for k in range(flat.shape[0]):
        v = np.int64(flat[k])
        lo = min(lo, v)
        hi = max(hi, v)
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
            lo = min(lo, v)
            hi = max(hi, v)
            out[i, j] = v
    return -1, lo, hi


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
        what = index_message(el.name, rec, val, h.element("vertex").count)
    else:
        what = f"bad data in element {el.name!r} record {rec} (code {code})"
    return PlyError(h.path, what, offset=off)


def _fixed_dtype(el: PlyElementInfo, bo: str, counts: list[int]) -> np.dtype:
    fields = []
    k = 0
    for p in el.properties:
        if p.is_list:
            fields.append((p.name + "\0n", bo + CANON[p.count_type][1]))
            fields.append((p.name, bo + CANON[p.type][1], (counts[k],)))
            k += 1
        else:
            fields.append((p.name, bo + CANON[p.type][1]))
    return np.dtype(fields)


def _first_counts(buf, pos, el: PlyElementInfo, big: bool) -> list[int] | None:
    """List counts of the first record, or None if it does not fit in the file."""
    counts = []
    n = buf.shape[0]
    for p in el.properties:
        if p.is_list:
            cs = CANON[p.count_type][2]
            if pos + cs > n:
                return None
            c = int.from_bytes(
                bytes(buf[pos : pos + cs]), "big" if big else "little", signed=p.count_type.startswith("int")
            )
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


def read_binary(path, h: PlyHeader, lay: MeshLayout, buf: np.ndarray) -> PlyBody:
    """Read the binary body of ``h`` from the mapped file ``buf`` (see the module docstring)."""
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
            tris, pos = _read_binary_faces(path, h, el, lay.face_list, buf, pos, big, nverts, idx_dtype)
            continue
        if el is lay.strips and lay.strip_list >= 0:
            strip_tris, pos = _read_binary_strips(h, el, lay.strip_list, buf, pos, big, nverts, idx_dtype)
            continue
        view = _try_fixed(buf, pos, el, bo, big)
        if el is lay.vertex:
            if view is None:
                dt = _fixed_dtype(el, bo, [])
                rec = (buf.shape[0] - pos) // max(dt.itemsize, 1)
                raise PlyError(
                    path,
                    f"truncated: the vertex element needs {el.count * dt.itemsize} "
                    f"bytes but the file ends after vertex {rec}",
                    offset=pos + rec * dt.itemsize,
                )
            vert, vert_pos = view, pos
            pos += el.count * view.dtype.itemsize
            continue
        if view is not None:
            pos += el.count * view.dtype.itemsize
            continue
        err = np.zeros(8, np.int64)
        pkind, psize, pctype, pitype = el.kernel_tables()
        pos, _ = _bin_walk(
            buf,
            pos,
            el.count,
            pkind,
            psize,
            pctype,
            pitype,
            big,
            -1,
            nverts,
            False,
            False,
            np.empty((0, 3), np.int32),
            err,
        )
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
        raise PlyError(
            path,
            f"vertex {bad} has a non-finite {c} coordinate ({positions[bad].tolist()})",
            offset=vert_pos + bad * vert.dtype.itemsize + vert.dtype.fields[c][1],
        )
    normals = None
    if lay.normals:
        normals = np.empty((nverts, 3), np.float32)
        for k, c in enumerate(lay.normals):
            normals[:, k] = vert[c]
    colors = [vert[c] for c in lay.colors] if lay.colors else None
    tail = int(_skip_table(buf, pos, _BINARY_PADDING))
    return PlyBody(positions, tris, strip_tris, normals, colors, tail, None)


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
            fixed = all(
                (view[p.name + "\0n"] == n).all()
                for p, n in zip([q for q in el.properties if q.is_list], counts)
            )
            if fixed:
                if prop.type == "uint32" and nverts < 2**31 and raw.max() >= nverts:
                    # values >= 2**31 would wrap in the cast below; report them unwrapped
                    j = int(np.flatnonzero(raw.reshape(-1) >= nverts)[0])
                    raise _index_error(
                        path,
                        nverts,
                        j // c,
                        int(raw.reshape(-1)[j]),
                        base + (j // c) * stride + (j % c) * isz,
                    )
                idx[:] = raw
                lo, hi = _minmax_i32(idx)
        if fixed:
            if lo < 0 or hi >= nverts:
                flat = raw.reshape(-1).astype(np.int64)
                j = int(np.flatnonzero((flat < 0) | (flat >= nverts))[0])
                raise _index_error(
                    path, nverts, j // c, int(flat[j]), base + (j // c) * stride + (j % c) * isz
                )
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
    pkind, psize, pctype, pitype = el.kernel_tables()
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
    pkind, psize, pctype, pitype = el.kernel_tables()
    args = (pkind, psize, pctype, pitype, big, k, nverts)
    end, ntri = _bin_walk(buf, pos, el.count, *args, False, True, np.empty((0, 3), idx_dtype), err)
    if err[0]:
        raise _bin_error(h, el, err)
    tris = np.empty((ntri, 3), idx_dtype)
    _bin_walk(buf, pos, el.count, *args, True, True, tris, err)
    if err[0]:
        raise _bin_error(h, el, err)
    return tris, int(end)
