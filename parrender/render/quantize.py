"""Compact vertex formats: 16-bit leaf-relative positions and octahedral normals.

The renderer uploads these instead of float32 attributes when ``RenderSettings.position_format``
or ``normal_format`` ask for it; the vertex shader (``mesh.vert.glsl``) decodes them. The
``decode_*`` functions here repeat the shader's formulas in float32 numpy, so tests and the
``trade`` report measure exactly what the GPU draws.

Positions (``unorm16``)
    Each leaf gets a box ``lo`` / ``step`` (float32, from its own vertices); a vertex is stored as
    ``q = round((p - lo) / step)`` in 0..65535 per axis and drawn at ``lo + q * step``. ``step`` is
    the box extent / 65535, rounded *up* to float32 so ``q`` never needs clipping: the error per
    axis is at most ``step / 2`` (plus float32 rounding of the decode). A flat box axis (zero
    extent) has ``step = 0`` and every ``q = 0``: no division by zero. The record is 4 x uint16
    (8 bytes, aligned); its fourth slot carries the oct8 normal when ``normal_format='oct8'``.
    The quantization depends only on the leaf, so every DB worker and tile decodes the same
    vertices as the single-context frame.

Normals (``oct16``, ``oct8``)
    Octahedral encoding (Meyer et al. 2010, "precise" variant of Cigolle et al. 2014: of the four
    neighbouring grid points the one decoding closest to the normal is kept) as 2 snorm integers
    of 16 or 8 bits. Zero normals (isolated degenerate geometry) get the reserved code
    ``(-2**(bits-1), -2**(bits-1))``, outside the snorm range the encoder otherwise uses, and decode
    back to a zero vector, which the lighting already handles (no NaN).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from parrender.knobs import NORMAL_FORMATS, POSITION_FORMATS
from parrender.mesh.bounds import vertex_run_boxes

UNORM16_MAX = 65535
OCT_MAX = {"oct16": 32767, "oct8": 127}
"""Largest snorm code: code / OCT_MAX is the octahedral coordinate in [-1, 1]."""
OCT_DTYPE = {"oct16": np.int16, "oct8": np.int8}


def oct_zero_code(normal_format: str) -> int:
    """The reserved code (both components) that marks a zero normal."""
    return -OCT_MAX[normal_format] - 1


# ------------------------------------------------------------------------ sizes


def position_bytes(position_format: str) -> int:
    """Bytes per vertex of the position record (unorm16 is padded to 4 x uint16 for alignment)."""
    return {"float32": 12, "unorm16": 8}[_check(position_format, POSITION_FORMATS, "position_format")]


def normal_bytes(position_format: str, normal_format: str) -> int:
    """Bytes per vertex the normals add on top of the position record.

    oct8 under unorm16 costs nothing: it lives in the position record's padding slot.
    """
    _check(position_format, POSITION_FORMATS, "position_format")
    _check(normal_format, NORMAL_FORMATS, "normal_format")
    if normal_format == "float32":
        return 12
    if normal_format == "oct16":
        return 4
    return 0 if position_format == "unorm16" else 2


def vertex_bytes(
    position_format: str = "float32",
    normal_format: str = "float32",
    has_colors: bool = False,
    with_normals: bool = True,
) -> int:
    """GPU bytes per vertex: position + normal (when drawn) + RGBA8 color (when the model has colors)."""
    size = position_bytes(position_format)
    if with_normals:
        size += normal_bytes(position_format, normal_format)
    return size + (4 if has_colors else 0)


def _check(value: str, allowed: tuple[str, ...], name: str) -> str:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
    return value


# ------------------------------------------------------------------------ positions


def leaf_boxes(positions, leaf_vertex_start, leaf_vertex_count) -> tuple[np.ndarray, np.ndarray]:
    """Per-leaf float32 ``(lo, step)`` of the unorm16 encoding, each (L, 3).

    ``leaf_vertex_start`` indexes ``positions`` (pass a slice's own starts for a slice). A leaf
    without vertices gets a zero box.
    """
    lo, hi = vertex_run_boxes(positions, leaf_vertex_start, leaf_vertex_count)
    extent = hi.astype(np.float64) - lo.astype(np.float64)
    step = (extent / UNORM16_MAX).astype(np.float32)
    # round up so that lo + 65535 * step reaches hi: no code needs clipping, error <= step / 2
    short = step.astype(np.float64) * UNORM16_MAX < extent
    step[short] = np.nextafter(step[short], np.float32(np.inf))
    return lo, step


@njit(cache=True, nogil=True)
def _quantize_kernel(positions, starts, counts, lo, step, out):
    for leaf in range(starts.shape[0]):
        for v in range(starts[leaf], starts[leaf] + counts[leaf]):
            for a in range(3):
                st = np.float64(step[leaf, a])
                if st > 0.0:
                    q = math.floor((np.float64(positions[v, a]) - np.float64(lo[leaf, a])) / st + 0.5)
                    out[v, a] = np.uint16(min(max(q, 0.0), 65535.0))
                else:
                    out[v, a] = 0
            out[v, 3] = 0


def quantize_positions(positions, leaf_vertex_start, leaf_vertex_count, lo=None, step=None) -> np.ndarray:
    """(V, 4) uint16 records (x, y, z, pad) of ``positions`` relative to each leaf's box.

    ``lo``/``step`` default to ``leaf_boxes`` of the same arrays.
    """
    positions = np.ascontiguousarray(positions, dtype=np.float32)
    starts = np.ascontiguousarray(leaf_vertex_start, dtype=np.int64)
    counts = np.ascontiguousarray(leaf_vertex_count, dtype=np.int64)
    if lo is None or step is None:
        lo, step = leaf_boxes(positions, starts, counts)
    out = np.zeros((positions.shape[0], 4), dtype=np.uint16)
    _quantize_kernel(
        positions,
        starts,
        counts,
        np.ascontiguousarray(lo, np.float32),
        np.ascontiguousarray(step, np.float32),
        out,
    )
    return out


def decode_positions(codes, lo, step, leaf_vertex_count) -> np.ndarray:
    """(V, 3) float32 positions the vertex shader draws: ``lo + float(q) * step``, in float32.

    A GPU may fuse the multiply-add (one rounding instead of two): at most 1 ulp apart.
    """
    vertex_leaf = np.repeat(np.arange(len(leaf_vertex_count)), np.asarray(leaf_vertex_count, dtype=np.int64))
    q = np.asarray(codes)[:, :3].astype(np.float32)
    return np.asarray(lo, np.float32)[vertex_leaf] + q * np.asarray(step, np.float32)[vertex_leaf]


def position_error_bound(tree, position_format: str) -> float:
    """Analytic worst-case distance, in model (world) units, between a vertex as drawn under
    ``position_format`` and its float32 position (0 for float32).

    Per axis: half a quantization step plus the float32 decode's two roundings (half an ulp of
    ``q * step`` and of the sum, so at most one ulp of the largest coordinate or box extent); the
    distance bound is the norm over the axes, maximized over the leaves, converted with
    ``tree.normalization``.
    """
    if _check(position_format, POSITION_FORMATS, "position_format") == "float32" or tree.vertex_count == 0:
        return 0.0
    _, step = leaf_boxes(tree.positions, tree.leaf_vertex_start, tree.leaf_vertex_count)
    largest = max(float(np.abs(tree.positions).max()), float(step.max()) * UNORM16_MAX)
    rounding = float(np.spacing(np.float32(largest)))
    per_axis = step.astype(np.float64) / 2.0 + rounding
    return float(np.linalg.norm(per_axis, axis=1).max() / tree.normalization.scale)


def max_position_error(tree, position_format: str) -> float:
    """Measured largest distance, in model (world) units, between a vertex as drawn under
    ``position_format`` and its float32 position in the tree (0 for float32).

    Decodes the way the shader does (``decode_positions``) and converts normalized units back to
    the model's with ``tree.normalization`` (a uniform scale, so distances scale by 1 / scale).
    """
    if _check(position_format, POSITION_FORMATS, "position_format") == "float32" or tree.vertex_count == 0:
        return 0.0
    lo, step = leaf_boxes(tree.positions, tree.leaf_vertex_start, tree.leaf_vertex_count)
    codes = quantize_positions(tree.positions, tree.leaf_vertex_start, tree.leaf_vertex_count, lo, step)
    drawn = decode_positions(codes, lo, step, tree.leaf_vertex_count).astype(np.float64)
    dist = np.linalg.norm(drawn - tree.positions.astype(np.float64), axis=1)
    return float(dist.max() / tree.normalization.scale)


# ------------------------------------------------------------------------ normals


@njit(cache=True, nogil=True)
def _oct_encode_kernel(normals, m, zero_code, out):
    for i in range(normals.shape[0]):
        x = np.float64(normals[i, 0])
        y = np.float64(normals[i, 1])
        z = np.float64(normals[i, 2])
        l1 = abs(x) + abs(y) + abs(z)
        if not (l1 > 1e-30) or not math.isfinite(l1):
            out[i, 0] = zero_code
            out[i, 1] = zero_code
            continue
        length = math.sqrt(x * x + y * y + z * z)
        u = x / l1
        v = y / l1
        if z < 0.0:
            # lower hemisphere: fold over the diagonals of the square
            fu = (1.0 - abs(v)) * (1.0 if u >= 0.0 else -1.0)
            fv = (1.0 - abs(u)) * (1.0 if v >= 0.0 else -1.0)
            u = fu
            v = fv
        gu = math.floor(u * m)
        gv = math.floor(v * m)
        best_dot = -2.0
        best_u = 0.0
        best_v = 0.0
        for du in range(2):
            cu = min(max(gu + du, -m), m)
            for dv in range(2):
                cv = min(max(gv + dv, -m), m)
                # decode the candidate (float64) and keep the one closest in angle
                eu = cu / m
                ev = cv / m
                dz = 1.0 - abs(eu) - abs(ev)
                t = max(-dz, 0.0)
                dx = eu - t if eu >= 0.0 else eu + t
                dy = ev - t if ev >= 0.0 else ev + t
                dot = (dx * x + dy * y + dz * z) / (math.sqrt(dx * dx + dy * dy + dz * dz) * length)
                if dot > best_dot:
                    best_dot = dot
                    best_u = cu
                    best_v = cv
        out[i, 0] = int(best_u)
        out[i, 1] = int(best_v)


def encode_octahedral(normals, normal_format: str) -> np.ndarray:
    """(V, 2) int16 (oct16) or int8 (oct8) octahedral codes of (V, 3) normals (any length)."""
    _check(normal_format, ("oct16", "oct8"), "normal_format")
    n = np.ascontiguousarray(np.asarray(normals).reshape(-1, 3), dtype=np.float32)
    out = np.empty((n.shape[0], 2), dtype=OCT_DTYPE[normal_format])
    _oct_encode_kernel(n, float(OCT_MAX[normal_format]), oct_zero_code(normal_format), out)
    return out


def decode_octahedral(codes, normal_format: str) -> np.ndarray:
    """(V, 3) float32 unit normals (zero for the reserved code), as the vertex shader decodes them."""
    _check(normal_format, ("oct16", "oct8"), "normal_format")
    m = np.float32(OCT_MAX[normal_format])
    c = np.asarray(codes).astype(np.float32)
    zero = c[:, 0] < -m - np.float32(0.5)
    e = np.clip(c * (np.float32(1.0) / m), np.float32(-1.0), np.float32(1.0))
    z = np.float32(1.0) - np.abs(e[:, 0]) - np.abs(e[:, 1])
    t = np.maximum(-z, np.float32(0.0))
    x = e[:, 0] + np.where(e[:, 0] >= 0, -t, t)
    y = e[:, 1] + np.where(e[:, 1] >= 0, -t, t)
    n = np.stack([x, y, z], axis=1).astype(np.float32)
    length = np.linalg.norm(n, axis=1).astype(np.float32)
    out = n / np.where(zero, np.float32(1.0), length)[:, None]
    out[zero] = 0.0
    return out


def octahedral_error_bound(normal_format: str) -> float:
    """Analytic worst-case angle (radians) between a unit normal and its decoded code.

    Rounding moves the octahedral point by at most ``sqrt(2) / 2`` grid steps (1 / OCT_MAX each);
    the decode (fold, then normalize) is Lipschitz with constant 3 (each linear piece has operator
    norm sqrt(3), and normalizing a point of the L1 sphere, |p| >= 1 / sqrt(3), stretches by at
    most sqrt(3)), so the angle is at most ``3 / (sqrt(2) * OCT_MAX)``: 0.96 deg for oct8, 0.0037 deg
    for oct16. Choosing the best of the four neighbours only lowers it.
    """
    _check(normal_format, ("oct16", "oct8"), "normal_format")
    return 3.0 / (math.sqrt(2.0) * OCT_MAX[normal_format])


def angular_error(a, b) -> np.ndarray:
    """Angle in radians between rows of ``a`` and ``b`` (atan2 form: accurate near zero)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b))
