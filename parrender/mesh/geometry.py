"""Geometry preparation before the kd-tree: normalization to the unit box and vertex normals.

Both steps work in float64 and only produce float32 at the very end: a scan stored in metres far
from the origin (say at 1e7) has sub-millimetre detail that float32 cannot hold in world
coordinates, but holds easily once the model is recentred and scaled to [-1, 1].
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .tree import Normalization

FALLBACK_NORMAL = (0.0, 0.0, 1.0)
"""Normal given to vertices with no usable geometry (only degenerate or no triangles): +z.

A zero normal would shade black and normalizing it in a shader yields NaN; +z is an arbitrary but
valid unit vector, so such vertices shade like a surface facing the default camera.
"""


def _as_positions(positions: np.ndarray) -> np.ndarray:
    positions = np.asarray(positions)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions must have shape (N, 3), got {positions.shape}")
    return positions


def normalization_for(positions: np.ndarray) -> Normalization:
    """The :class:`Normalization` that maps the bounding box of ``positions`` onto [-1, 1].

    The box centre goes to the origin and the longest side spans [-1, 1]. A degenerate box (one
    point, all points equal, or zero extent on every axis) gets ``scale = 1.0``: there is nothing
    to scale and dividing by the zero extent would produce inf/NaN.

    Raises ``ValueError`` for an empty array or non-finite coordinates.
    """
    positions = _as_positions(positions)
    if positions.shape[0] == 0:
        raise ValueError("cannot normalize an empty mesh (no vertices)")
    lo = positions.min(axis=0).astype(np.float64)
    hi = positions.max(axis=0).astype(np.float64)
    # min/max propagate NaN and inf, so checking the box checks every coordinate.
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise ValueError("positions contain non-finite coordinates (NaN or inf)")
    # Halves first: lo + hi or hi - lo could overflow for coordinates near the float64 limit.
    center = lo * 0.5 + hi * 0.5
    half = float((hi * 0.5 - lo * 0.5).max())
    scale = 1.0 / half if half > 0.0 else 1.0
    if not (np.isfinite(scale) and scale > 0.0):  # a denormal half-extent: nothing sensible to scale
        scale = 1.0
    return Normalization(center=(float(center[0]), float(center[1]), float(center[2])), scale=float(scale))


def normalize(positions: np.ndarray) -> tuple[np.ndarray, Normalization]:
    """Recentre and scale ``positions`` (float64, (N, 3)) to the unit box; return float32 and the transform.

    The subtraction and scaling happen in float64 and only the result is cast to float32, so
    detail far below float32 resolution of the *world* coordinates survives (see module
    docstring). ``Normalization.to_world`` undoes the transform in float64.
    """
    positions = _as_positions(positions)
    norm = normalization_for(positions)
    out = np.asarray(positions, dtype=np.float64) - np.asarray(norm.center, dtype=np.float64)
    out *= norm.scale
    return out.astype(np.float32), norm


@nb.njit(cache=True, nogil=True)
def _accumulate_normals(positions, triangles, out):
    # Unnormalized cross products weigh each face by twice its area, which is the classic
    # area-weighted vertex normal; float64 keeps many tiny faces from losing precision.
    n_vertices = positions.shape[0]
    acc = np.zeros((n_vertices, 3), dtype=np.float64)
    for t in range(triangles.shape[0]):
        a = triangles[t, 0]
        b = triangles[t, 1]
        c = triangles[t, 2]
        ax = np.float64(positions[a, 0])
        ay = np.float64(positions[a, 1])
        az = np.float64(positions[a, 2])
        ux = np.float64(positions[b, 0]) - ax
        uy = np.float64(positions[b, 1]) - ay
        uz = np.float64(positions[b, 2]) - az
        vx = np.float64(positions[c, 0]) - ax
        vy = np.float64(positions[c, 1]) - ay
        vz = np.float64(positions[c, 2]) - az
        nx = uy * vz - uz * vy
        ny = uz * vx - ux * vz
        nz = ux * vy - uy * vx
        # A non-finite face (inf/NaN coordinates) would poison all three vertices: skip it.
        if not (np.isfinite(nx) and np.isfinite(ny) and np.isfinite(nz)):
            continue
        for v in (a, b, c):
            acc[v, 0] += nx
            acc[v, 1] += ny
            acc[v, 2] += nz
    for v in range(n_vertices):
        x = acc[v, 0]
        y = acc[v, 1]
        z = acc[v, 2]
        length = np.sqrt(x * x + y * y + z * z)
        if length > 0.0 and np.isfinite(length):
            out[v, 0] = x / length
            out[v, 1] = y / length
            out[v, 2] = z / length
        else:
            out[v, 0] = 0.0
            out[v, 1] = 0.0
            out[v, 2] = 1.0


def _as_triangles(triangles: np.ndarray, n_vertices: int) -> np.ndarray:
    triangles = np.asarray(triangles)
    if triangles.ndim != 2 or triangles.shape[1] != 3:
        raise ValueError(f"triangles must have shape (M, 3), got {triangles.shape}")
    if not np.issubdtype(triangles.dtype, np.integer):
        raise ValueError(f"triangles must be integers, got {triangles.dtype}")
    if triangles.size and (int(triangles.min()) < 0 or int(triangles.max()) >= n_vertices):
        raise ValueError(f"triangle indices out of range [0, {n_vertices})")
    if triangles.dtype not in (np.int32, np.int64):
        triangles = triangles.astype(np.int64)
    return np.ascontiguousarray(triangles)


def vertex_normals(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, float32 (N, 3).

    Each vertex gets the normalized sum of the unnormalized cross products of its faces (counter-
    clockwise winding faces outward). Degenerate triangles contribute nothing; vertices whose sum
    is zero (isolated, only degenerate faces, or faces cancelling out) get
    :data:`FALLBACK_NORMAL` ``(0, 0, 1)``. The result never contains NaN.
    """
    positions = _as_positions(positions)
    triangles = _as_triangles(triangles, positions.shape[0])
    if positions.dtype not in (np.float32, np.float64):
        positions = positions.astype(np.float64)
    out = np.empty((positions.shape[0], 3), dtype=np.float32)
    _accumulate_normals(np.ascontiguousarray(positions), triangles, out)
    return out


def valid_normal_mask(normals: np.ndarray) -> np.ndarray:
    """Boolean (N,) mask of normals that are finite and of nonzero length (usable after renormalizing)."""
    normals = np.asarray(normals, dtype=np.float64)
    length2 = np.einsum("ij,ij->i", normals, normals)
    # A finite squared length that is not tiny rules out NaN, inf and denormal-length vectors.
    return np.isfinite(length2) & (length2 > 1e-30)


def choose_normals(mesh, positions_f32: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Per-vertex unit normals for the tree, float32 (N, 3).

    The file's normals (``mesh.normals``) are preferred when present: they are renormalized, and
    each invalid one (non-finite or zero length) is replaced by the computed area-weighted normal
    of that vertex. Without file normals, all normals are computed from ``positions_f32`` (the
    normalized positions: a uniform scale and shift leave normal directions unchanged).
    """
    n_vertices = np.asarray(positions_f32).shape[0]
    file_normals = getattr(mesh, "normals", None)
    if file_normals is None:
        return vertex_normals(positions_f32, triangles)
    file_normals = np.asarray(file_normals)
    if file_normals.shape != (n_vertices, 3):
        raise ValueError(f"mesh.normals must have shape ({n_vertices}, 3), got {file_normals.shape}")
    valid = valid_normal_mask(file_normals)
    out = np.empty((n_vertices, 3), dtype=np.float32)
    good = file_normals[valid].astype(np.float64)
    good /= np.sqrt(np.einsum("ij,ij->i", good, good))[:, None]
    out[valid] = good
    if not valid.all():
        computed = vertex_normals(positions_f32, triangles)
        out[~valid] = computed[~valid]
    return out


SURFACE_OPEN = 0
SURFACE_CLOSED_CCW = 1
SURFACE_CLOSED_CW = -1
"""``closed_surface`` values: open, closed with counter-clockwise (outward) winding, closed with clockwise winding."""


@nb.njit(cache=True, nogil=True)
def _edges_pair_up(tris, n_vertices):
    # Directed edges grouped by their start vertex (counting sort), each group sorted: then "every
    # directed edge once" is "no equal neighbours in a group" and "its reverse exists" a binary
    # search in the end vertex's group. O(E log degree), whatever the degrees (a hostile fan too).
    m = tris.shape[0]
    start = np.zeros(n_vertices + 1, dtype=np.int64)
    for t in range(m):
        for c in range(3):
            start[tris[t, c] + 1] += 1
    for v in range(n_vertices):
        start[v + 1] += start[v]
    fill = start[:-1].copy()
    ends = np.empty(3 * m, dtype=np.int64)
    for t in range(m):
        for c in range(3):
            a = tris[t, c]
            b = tris[t, (c + 1) % 3]
            if a == b:
                return False  # a collapsed edge
            ends[fill[a]] = b
            fill[a] += 1
    for v in range(n_vertices):
        lo, hi = start[v], start[v + 1]
        if hi - lo > 32:
            ends[lo:hi].sort()
            continue
        for i in range(lo + 1, hi):  # a handful of edges a vertex: insertion sort beats a sort call
            x = ends[i]
            j = i - 1
            while j >= lo and ends[j] > x:
                ends[j + 1] = ends[j]
                j -= 1
            ends[j + 1] = x
    for a in range(n_vertices):
        for i in range(start[a], start[a + 1]):
            b = ends[i]
            if i > start[a] and ends[i - 1] == b:
                return False  # an edge traversed twice the same way
            lo, hi = start[b], start[b + 1]
            while lo < hi:  # binary search for a among b's sorted ends
                mid = (lo + hi) // 2
                if ends[mid] < a:
                    lo = mid + 1
                else:
                    hi = mid
            if lo >= start[b + 1] or ends[lo] != a:
                return False  # a boundary edge (or a neighbour wound the other way)
    return True


@nb.njit(cache=True, nogil=True)
def _signed_volume(positions, tris):
    # six times the enclosed volume, about the vertices' mean: no cancellation far from the origin
    centre = np.zeros(3)
    for v in range(positions.shape[0]):
        for d in range(3):
            centre[d] += positions[v, d]
    centre /= max(positions.shape[0], 1)
    cx, cy, cz = centre[0], centre[1], centre[2]
    total = 0.0
    for t in range(tris.shape[0]):
        i, j, k = tris[t, 0], tris[t, 1], tris[t, 2]
        ax, ay, az = positions[i, 0] - cx, positions[i, 1] - cy, positions[i, 2] - cz
        bx, by, bz = positions[j, 0] - cx, positions[j, 1] - cy, positions[j, 2] - cz
        qx, qy, qz = positions[k, 0] - cx, positions[k, 1] - cy, positions[k, 2] - cz
        total += ax * (by * qz - bz * qy) + ay * (bz * qx - bx * qz) + az * (bx * qy - by * qx)
    return total


def closed_surface(positions: np.ndarray, triangles: np.ndarray) -> int:
    """Whether the mesh bounds a volume with consistent winding, and which way it is wound.

    Closed means every directed edge occurs exactly once and its reverse exactly once (each edge is
    shared by two triangles that traverse it in opposite directions: a closed, consistently
    oriented 2-manifold, given by shared vertex indices). The winding then follows from the sign
    of the enclosed volume (positive: counter-clockwise seen from outside). Seen from outside such
    a surface, the nearest hit of every view ray faces the viewer, so back faces never show: the
    renderer may skip them (``RenderSettings.cull_closed``). Returns one of ``SURFACE_OPEN``,
    ``SURFACE_CLOSED_CCW``, ``SURFACE_CLOSED_CW``. Indices must lie in ``[0, len(positions))``.
    """
    tris = np.ascontiguousarray(triangles)
    if tris.ndim != 2 or tris.shape[0] < 4:
        return SURFACE_OPEN
    if not _edges_pair_up(tris, int(tris.max()) + 1):
        return SURFACE_OPEN
    volume = _signed_volume(np.ascontiguousarray(positions, dtype=np.float64), tris)
    if not np.isfinite(volume) or volume == 0.0:
        return SURFACE_OPEN
    return SURFACE_CLOSED_CCW if volume > 0.0 else SURFACE_CLOSED_CW
