"""One call into meshoptimizer's simplifier: ``meshopt_simplifyWithAttributes`` with locked vertices.

The detail hierarchy (``lod.py``) simplifies each kd-tree node's surface with zeux's
meshoptimizer, the simplifier Nanite-like cluster pipelines use: edge collapses onto existing
vertices (so every output vertex is an input vertex and keeps its normal and colour), a per-vertex
lock (the vertices a node shares with the rest of the model stay, so neighbours drawn at other
levels meet without cracks) and the error it reports, here in absolute units
(``meshopt_SimplifyErrorAbsolute``). docs/lod.md holds the measurements behind the choice.

The Python package ``meshoptimizer`` ships the library and a ctypes wrapper; its wrapper of
``meshopt_simplifyWithAttributes`` declares no argument types (a Python float cannot be passed),
so this module binds that one C function itself, on its own library handle (the package's shared
function objects are left alone). ctypes releases the GIL for the call, so threads simplify in
parallel.
"""

from __future__ import annotations

import ctypes
from functools import cache

import numpy as np

LOCK_BORDER = 1 << 0
"""``meshopt_SimplifyLockBorder``: keep every vertex on an edge that only one triangle uses."""
ERROR_ABSOLUTE = 1 << 2
"""``meshopt_SimplifyErrorAbsolute``: target and result errors in position units, not relative ones."""


@cache
def _simplify_fn():
    from meshoptimizer import _loader

    lib = ctypes.CDLL(_loader.lib_path)
    fn = lib.meshopt_simplifyWithAttributes
    u32p = np.ctypeslib.ndpointer(np.uint32, flags="C_CONTIGUOUS")
    f32p = np.ctypeslib.ndpointer(np.float32, flags="C_CONTIGUOUS")
    u8p = np.ctypeslib.ndpointer(np.uint8, flags="C_CONTIGUOUS")
    size = ctypes.c_size_t
    fn.argtypes = [
        u32p, u32p, size,  # destination, indices, index_count
        f32p, size, size,  # vertex_positions, vertex_count, vertex_positions_stride
        f32p, size, f32p, size,  # vertex_attributes, stride, attribute_weights, attribute_count
        u8p,  # vertex_lock
        size, ctypes.c_float, ctypes.c_uint,  # target_index_count, target_error, options
        ctypes.POINTER(ctypes.c_float),  # result_error
    ]  # fmt: skip
    fn.restype = size
    return fn


def simplify(
    indices: np.ndarray,
    positions: np.ndarray,
    lock: np.ndarray,
    target_triangles: int,
    *,
    normals: np.ndarray | None = None,
    normal_weight: float = 0.0,
    options: int = ERROR_ABSOLUTE,
) -> tuple[np.ndarray, float]:
    """Simplify the triangles ``indices`` (3M,) uint32 over ``positions`` (V, 3) float32 toward
    ``target_triangles``; ``lock`` (V,) uint8 marks vertices that must stay.

    Returns the kept triangles' indices (into the same vertices) and the error meshoptimizer
    reports (absolute, in position units, under the default ``options``). With ``normals`` and a
    positive ``normal_weight`` the normals join the error metric, so shading edges survive longer.
    No target error bound: the triangle count alone decides where it stops (or where the locks
    and the topology stop it).
    """
    idx = np.ascontiguousarray(indices, dtype=np.uint32)
    pos = np.ascontiguousarray(positions, dtype=np.float32)
    lk = np.ascontiguousarray(lock, dtype=np.uint8)
    if lk.shape[0] != pos.shape[0]:
        raise ValueError(f"lock has {lk.shape[0]} entries for {pos.shape[0]} vertices")
    if normals is not None and normal_weight > 0.0:
        attrs = np.ascontiguousarray(normals, dtype=np.float32)
        weights = np.full(3, normal_weight, dtype=np.float32)
    else:
        attrs = np.zeros(1, dtype=np.float32)
        weights = np.zeros(1, dtype=np.float32)
    count = 3 if weights.size == 3 and normal_weight > 0.0 else 0
    dest = np.empty(max(idx.shape[0], 3), dtype=np.uint32)
    err = ctypes.c_float(0.0)
    n = _simplify_fn()(
        dest, idx, idx.shape[0], pos, pos.shape[0], 12, attrs, 12 if count else 4, weights, count, lk,
        3 * max(int(target_triangles), 0), ctypes.c_float(3.0e38), options, ctypes.byref(err),
    )  # fmt: skip
    return dest[:n].copy(), float(err.value)
