"""The ascii body of a PLY file, tokenized by a numba kernel straight from the mapped bytes.

Strips and fans are triangulated as the tokens go by, by the rules the binary body follows
(``binary.py``: fans ``(v0, vi, vi+1)``; strips restarted by -1 and by each record, odd triangles
flipped, triangles with a repeated vertex dropped).

Decisions
---------
* One record per line (as the spec and plyfile have it); blank lines between records are
  tolerated. Numbers for integer-typed properties must be integer tokens ("3.5" or "3.0" as a
  list count is an error); ``nan``/``inf`` tokens parse, and are then rejected if they land in
  x/y/z. Values are rounded to the declared type (a ``float`` property gives float32 precision,
  as plyfile does), then widened to float64.
* Numbers are converted in numba with Clinger's exact fast path (up to 15-16 significant digits,
  exponents within +-22), and float32 properties also exactly from longer mantissas unless a
  value lies within a few double ulp of a float32 rounding boundary; the remaining values
  (typically full-precision ``%.17g`` doubles) are redone by Python's ``float()``, exact but at
  about a microsecond each.
* After the last element, whitespace (space, tab, CR, LF, and VT and FF, which the tokenizer
  treats as blanks) is skipped; where other bytes start (offset and line) is returned for the
  reader's trailing-data warning.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .errors import (
    E_EXTRA,
    E_FEW,
    E_INDEX,
    E_NEGCOUNT,
    E_NONFINITE,
    E_NOTINT,
    E_NUM,
    E_RANGE,
    E_SHORT,
    E_TRUNC,
    PlyError,
    index_message,
)
from .header import PlyElementInfo, PlyHeader
from .layout import MeshLayout, PlyBody

_INT_LO = np.array([-128, 0, -32768, 0, -(2**31), 0, 0, 0], dtype=np.int64)
_INT_HI = np.array([127, 255, 32767, 65535, 2**31 - 1, 2**32 - 1, 0, 0], dtype=np.int64)
"""Range of each integer kernel type code (float codes 6 and 7 are never range-checked)."""
_P10 = np.array([10.0**k for k in range(23)], dtype=np.float64)
"""The powers of ten that are exact in float64: Clinger's fast path multiplies or divides by one."""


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
            v = v * 10.0**exp10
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
def _ascii_element(buf, pos, line, count, pkind, ptype, pctype, dest, finite, cap, strip, nverts, out, err):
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
            err[0] = E_TRUNC
            err[1] = line
            err[2] = r
            return pos, line, tris, ntri, fb, nfb
        for p in range(nprop):
            nitems = 1
            is_list = pkind[p] == 1
            j = -1  # -1: the scalar or the list count; then list items 0..nitems-1
            while j < nitems:
                while pos < n and _is_sp(buf[pos]):
                    pos += 1
                if pos >= n or _is_eol(buf[pos]):
                    err[0] = E_FEW
                    err[1] = line
                    err[2] = r
                    err[3] = p
                    err[4] = j
                    return pos, line, tris, ntri, fb, nfb
                s = pos
                while pos < n and not (_is_sp(buf[pos]) or _is_eol(buf[pos])):
                    pos += 1
                e = pos
                t = pctype[p] if (is_list and j == -1) else ptype[p]
                if t >= 6:
                    st, v, exact = _parse_float(buf, s, e)
                    if st != 0:
                        err[0] = E_NUM
                        err[1] = line
                        err[2] = r
                        err[3] = p
                        err[5] = s
                        err[6] = e
                        return pos, line, tris, ntri, fb, nfb
                    keep = (not is_list) and dest[p] >= 0
                    if keep:
                        if t == 6:
                            v, ok = _as_f32(v)
                            exact = exact or ok
                        if not exact:
                            if nfb == fb.shape[0]:
                                fb = _grow_rows(fb, nfb)
                            fb[nfb, 0] = r
                            fb[nfb, 1] = dest[p]
                            fb[nfb, 2] = s
                            fb[nfb, 3] = e
                            fb[nfb, 4] = line
                            fb[nfb, 5] = t
                            nfb += 1
                        elif finite[p] and not np.isfinite(v):
                            err[0] = E_NONFINITE
                            err[1] = line
                            err[2] = r
                            err[3] = p
                            err[5] = s
                            err[6] = e
                            return pos, line, tris, ntri, fb, nfb
                        out[r, dest[p]] = v
                else:
                    st, iv = _parse_int(buf, s, e)
                    if st == 1:
                        st2, v, exact = _parse_float(buf, s, e)
                        err[0] = E_NOTINT if st2 == 0 else E_NUM
                        err[1] = line
                        err[2] = r
                        err[3] = p
                        err[4] = j
                        err[5] = s
                        err[6] = e
                        return pos, line, tris, ntri, fb, nfb
                    if st == 2 or iv < _INT_LO[t] or iv > _INT_HI[t]:
                        err[0] = E_RANGE
                        err[1] = line
                        err[2] = r
                        err[3] = p
                        err[4] = j
                        err[5] = s
                        err[6] = e
                        return pos, line, tris, ntri, fb, nfb
                    if is_list and j == -1:
                        nitems = iv
                        if iv < 0:
                            err[0] = E_NEGCOUNT
                            err[1] = line
                            err[2] = r
                            err[3] = p
                            err[4] = iv
                            return pos, line, tris, ntri, fb, nfb
                        if p == cap and iv < 3 and not strip:
                            err[0] = E_SHORT
                            err[1] = line
                            err[2] = r
                            err[3] = p
                            err[4] = iv
                            return pos, line, tris, ntri, fb, nfb
                        k = 0  # every record starts a new strip
                    elif is_list:
                        if p == cap and strip:
                            if iv == -1:
                                k = 0
                            elif iv < 0 or iv >= nverts:
                                err[0] = E_INDEX
                                err[1] = line
                                err[2] = r
                                err[3] = p
                                err[4] = iv
                                err[5] = s
                                err[6] = e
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
                                err[0] = E_INDEX
                                err[1] = line
                                err[2] = r
                                err[3] = p
                                err[4] = iv
                                err[5] = s
                                err[6] = e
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
            err[0] = E_EXTRA
            err[1] = line
            err[2] = r
            err[5] = s
            err[6] = pos
            return pos, line, tris, ntri, fb, nfb
        if pos < n:
            if buf[pos] == 13 and pos + 1 < n and buf[pos + 1] == 10:
                pos += 1
            pos += 1
            line += 1
    return pos, line, tris, ntri, fb, nfb


def _token(buf, s, e) -> str:
    t = bytes(buf[s : min(e, s + 40)]).decode("latin-1")
    return t + ("..." if e - s > 40 else "")


def _ascii_error(h: PlyHeader, el: PlyElementInfo, err, buf) -> PlyError:
    code, line, rec, prop, val, s, e = (int(x) for x in err[:7])
    pname = el.properties[prop].name if el.properties else "?"
    tok = _token(buf, s, e) if e > s else ""
    where = f"element {el.name!r} record {rec}"
    is_list = el.properties[prop].is_list if el.properties else False
    if code == E_TRUNC:
        what = (
            f"unexpected end of file: element {el.name!r} declares {el.count} records but "
            f"only {rec} are present"
        )
    elif code == E_FEW:
        what = f"line ends early: {where} lacks property {pname!r}" + (
            f" (list item {val})" if is_list and val >= 0 else ""
        )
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
        what = index_message(el.name, rec, val, h.element("vertex").count)
    elif code == E_NONFINITE:
        what = f"vertex {rec} has a non-finite {pname} coordinate {tok!r}"
    else:
        what = f"bad data in {where} (code {code})"
    return PlyError(h.path, what, line=line)


def read_ascii(path, h: PlyHeader, lay: MeshLayout, buf: np.ndarray) -> PlyBody:
    """Read the ascii body of ``h`` from the mapped file ``buf`` (see the module docstring)."""
    pos = h.header_length
    line = h.header_lines + 1
    nverts = lay.vertex.count
    idx_dtype = np.int32 if nverts < 2**31 else np.int64
    vals = None
    tris = strip_tris = np.empty((0, 3), idx_dtype)
    for el in h.elements:
        if not el.properties:
            continue
        pkind, _, pctype, ptype = el.kernel_tables()
        is_vertex = el is lay.vertex
        dest = np.array([lay.columns.get(p.name, -1) if is_vertex else -1 for p in el.properties], np.int64)
        finite = np.array([is_vertex and p.name in ("x", "y", "z") for p in el.properties], np.bool_)
        strip = el is lay.strips
        cap = lay.face_list if el is lay.face else (lay.strip_list if strip else -1)
        out = np.empty((el.count, len(lay.columns)) if is_vertex else (0, 0), np.float64)
        err = np.zeros(8, np.int64)
        pos, line, t, nt, fb, nfb = _ascii_element(
            buf, pos, line, el.count, pkind, ptype, pctype, dest, finite, cap, strip, nverts, out, err
        )
        if err[0]:
            raise _ascii_error(h, el, err, buf)
        for r, col, s, e, ln, typ in fb[:nfb].tolist():
            # rare: long mantissas or huge exponents; Python's float() rounds exactly
            v = float(bytes(buf[s:e]))
            if typ == 6:
                with np.errstate(over="ignore"):
                    v = float(np.float32(v))
            if col < 3 and not np.isfinite(v):
                raise PlyError(
                    path,
                    f"vertex {r} has a non-finite {'xyz'[col]} coordinate {_token(buf, s, e)!r}",
                    line=ln,
                )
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
    colors = [vals[:, lay.columns[c]] for c in lay.colors] if lay.colors else None
    return PlyBody(positions, tris, strip_tris, normals, colors, int(pos), int(line))
