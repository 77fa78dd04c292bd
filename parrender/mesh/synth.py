"""Procedural test models of any size, deterministic by seed, all built with vectorized numpy.

Each generator takes a requested triangle count and returns a :class:`~parrender.mesh.mesh.Mesh`
(float64 positions, int32 triangles, no normals) whose count is close to the request: the
models are regular grids, so the count is rounded to the nearest grid that fits (within 3% from
1000 triangles up, typically well under 1%; see each function; tiny requests are clamped to the
smallest grid). Sphere, torus knot, blob and asteroid are closed, welded (watertight) surfaces
wound counter-clockwise seen from outside; the terrain is an open height field facing +z and the
only model with colors. The mesh name encodes every geometry parameter (callers may key caches
on it): ``asteroid-500k``, ``sphere-10k-s3``, ``torus_knot-200k-p3-q5``.

The default model (:func:`default_model`) is the asteroid: detail at every scale from its two
lobes down to the triangle size, so flat, Gouraud and Phong shading, culling and decompositions
all look different on it. The blob is its smooth predecessor (flat and Gouraud differ by a few
grey levels on it), kept for tests and comparisons.

CLIs take models as specs: ``synth:NAME[:TRIANGLES][:key=value...]``, e.g.
``synth:torus_knot:200000:p=3:q=5`` or ``asteroid:100k:seed=3`` (see :func:`parse_synth_spec`).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable

import numpy as np

from .budget import BUILD_BYTES_PER_TRIANGLE, memory_refusal
from .mesh import Mesh

DEFAULT_TRIANGLES = 500_000
"""Triangle count used when a spec names no count, and by :func:`default_model`."""


# --------------------------------------------------------------------------- helpers


def _check_count(triangles: int, minimum: int) -> int:
    if isinstance(triangles, bool) or not isinstance(triangles, (int, np.integer)):
        raise ValueError(f"triangle count must be an integer, got {triangles!r}")
    triangles = int(triangles)
    if triangles < 1:
        raise ValueError(f"triangle count must be positive, got {triangles}")
    refusal = memory_refusal(max(triangles, minimum) * BUILD_BYTES_PER_TRIANGLE, "to generate and build")
    if refusal:
        raise ValueError(f"{triangles:,} triangles {refusal}")
    return max(triangles, minimum)


def _human(n: int) -> str:
    if n >= 1_000_000 and n % 1_000_000 == 0:
        return f"{n // 1_000_000}m"
    if n >= 1000 and n % 1000 == 0:
        return f"{n // 1000}k"
    return str(n)


def _name(model: str, triangles: int, **extra) -> str:
    # Every parameter that changes the geometry appears in the name, which callers may use as a
    # cache key.
    parts = [f"{model}-{_human(triangles)}"] + [f"{k}{v}" for k, v in extra.items() if v is not None]
    return "-".join(parts)


def _grid_quads(rows: int, cols: int, wrap_cols: bool, wrap_rows: bool = False) -> np.ndarray:
    """Two triangles per cell of a rows x cols vertex grid (vertex id = r * cols + c), int64.

    With ``wrap_cols`` the last column connects to the first (a cylinder), with ``wrap_rows``
    also the last row to the first (a torus).
    """
    r_cells = rows if wrap_rows else rows - 1
    c_cells = cols if wrap_cols else cols - 1
    r = np.arange(r_cells)[:, None]
    c = np.arange(c_cells)[None, :]
    r1 = (r + 1) % rows
    c1 = (c + 1) % cols
    a = (r * cols + c).ravel()
    b = (r * cols + c1).ravel()
    d = (r1 * cols + c).ravel()
    e = (r1 * cols + c1).ravel()
    t = np.empty((a.size * 2, 3), dtype=np.int64)
    t[0::2] = np.stack([a, d, e], axis=1)
    t[1::2] = np.stack([a, e, b], axis=1)
    return t


def _plane_wave_noise(
    points: np.ndarray, rng: np.random.Generator, waves: int, f0: float, octaves: int
) -> np.ndarray:
    """Smooth pseudo-random scalar field at ``points`` (N, D): sums of random plane waves, ~[-1, 1].

    Each octave doubles the frequency and halves the amplitude (fBm-like); vectorized as one
    matrix product per octave and chunk. The sines run in float32 (about 10x faster than
    float64 in numpy, and 1e-7 relative error is far below any triangle size); the sum is float64.
    """
    d = points.shape[1]
    mats, phases, amps = [], [], []
    for octave in range(octaves):
        dirs = rng.normal(size=(d, waves))
        dirs /= np.linalg.norm(dirs, axis=0, keepdims=True)
        mats.append(dirs * (f0 * 2.0**octave))
        phases.append(rng.uniform(0.0, 2.0 * np.pi, size=waves))
        amps.append(np.full(waves, 0.5**octave / np.sqrt(waves)))
    mat = np.concatenate(mats, axis=1).astype(np.float32)
    phase = np.concatenate(phases).astype(np.float32)
    amp = np.concatenate(amps).astype(np.float32)
    out = np.empty(points.shape[0], dtype=np.float64)
    chunk = 1 << 18  # keeps the (chunk, waves) temporaries in cache-sized pieces
    for s in range(0, points.shape[0], chunk):
        arg = points[s : s + chunk].astype(np.float32) @ mat
        arg += phase
        np.sin(arg, out=arg)
        out[s : s + chunk] = arg @ amp
    return out / sum(0.5**o for o in range(octaves))


def _mesh(positions: np.ndarray, triangles: np.ndarray, name: str, colors: np.ndarray | None = None) -> Mesh:
    return Mesh(
        positions=np.ascontiguousarray(positions, dtype=np.float64),
        triangles=np.ascontiguousarray(triangles, dtype=np.int32),
        colors=colors,
        name=name,
        comments=[f"parrender.mesh.synth {name}"],
    )


# --------------------------------------------------------------------------- sphere


def _uv_counts(triangles: int) -> tuple[int, int]:
    """(slices k, vertex rings b) with ``2 k b`` closest to ``triangles``, then squarest cells."""
    ks = np.arange(3, 2 * int(np.sqrt(triangles)) + 4)
    rings = np.maximum(1, np.rint(triangles / (2.0 * ks))).astype(np.int64)
    err = np.abs(2 * ks * rings - triangles)
    # Among counts within 0.5% of the best, prefer k ~ 2 (b + 1): square cells at the equator.
    near = err <= err.min() + 0.005 * triangles
    aspect = np.abs(np.log(ks / (2.0 * (rings + 1))))
    best = np.flatnonzero(near)[np.argmin(aspect[near])]
    return int(ks[best]), int(rings[best])


def _uv_sphere(triangles: int) -> tuple[np.ndarray, np.ndarray]:
    # k slices and b vertex rings (b + 1 latitude bands) give 2 k b triangles: two pole fans of k
    # plus b - 1 bands of k quads.
    k, b = _uv_counts(triangles)
    theta = np.pi * np.arange(1, b + 1) / (b + 1)  # ring latitudes, poles excluded
    phi = 2.0 * np.pi * np.arange(k) / k
    st = np.sin(theta)[:, None]
    ct = np.broadcast_to(np.cos(theta)[:, None], (b, k))
    ring = np.stack([st * np.cos(phi), st * np.sin(phi), ct], axis=-1).reshape(-1, 3)
    north = ring.shape[0]
    south = north + 1
    positions = np.concatenate([ring, [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])
    c = np.arange(k)
    c1 = (c + 1) % k
    # Rings run north to south with columns eastward: grid quads face outward.
    bands = _grid_quads(b, k, wrap_cols=True)
    top = np.stack([np.full(k, north), c, c1], axis=1)
    base = (b - 1) * k
    bottom = np.stack([np.full(k, south), base + c1, base + c], axis=1)
    return positions, np.concatenate([bands, top, bottom])


def sphere(triangles: int = DEFAULT_TRIANGLES, seed: int = 0) -> Mesh:
    """Unit UV sphere with about ``triangles`` triangles (exact count ``2 k b``, >= 6).

    ``k`` slices and ``b`` vertex rings are the pair whose count is closest to the request (within
    0.5% of the best, the one with the squarest cells); typically within 1% of the request. ``seed`` rotates the sphere
    randomly (seed 0: no rotation) so that different seeds exercise different split axes.
    """
    triangles = _check_count(triangles, 6)
    positions, tris = _uv_sphere(triangles)
    if seed:
        q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
        if np.linalg.det(q) < 0:  # a reflection would flip the winding
            q[:, 0] = -q[:, 0]
        positions = positions @ q.T
    return _mesh(positions, tris, _name("sphere", triangles, s=seed or None))


# --------------------------------------------------------------------------- torus knot


def torus_knot(triangles: int = DEFAULT_TRIANGLES, p: int = 2, q: int = 3, seed: int = 0) -> Mesh:
    """A tube around the (p, q) torus knot, ``2 * n_u * n_v`` triangles (>= 2 * 12 * 3).

    ``n_v`` (around the tube) ~ sqrt(triangles / 2 / 16), ``n_u`` (along the knot) = 16 ``n_v``
    so the cells are roughly square; the count is within ``n_v`` (<1%) of the request above ~10k.
    ``seed`` adds a deterministic random phase to the tube's frame twist (seed 0: none).
    """
    triangles = _check_count(triangles, 72)
    p, q = int(p), int(q)
    if p < 1 or q < 1 or np.gcd(p, q) != 1:
        raise ValueError(f"torus knot needs coprime positive p, q, got p={p}, q={q}")
    nv = max(3, int(round(np.sqrt(triangles / 32.0))))
    nu = max(12, int(round(triangles / (2.0 * nv))))
    t = 2.0 * np.pi * np.arange(nu) / nu

    def curve(t):
        r = 2.0 + np.cos(q * t)
        return np.stack([r * np.cos(p * t), r * np.sin(p * t), -np.sin(q * t)], axis=-1)

    h = 1e-4
    c = curve(t)
    d1 = (curve(t + h) - curve(t - h)) / (2 * h)
    d2 = (curve(t + h) - 2 * c + curve(t - h)) / (h * h)
    tangent = d1 / np.linalg.norm(d1, axis=1, keepdims=True)
    normal = d2 - (d2 * tangent).sum(axis=1, keepdims=True) * tangent
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    binormal = np.cross(tangent, normal)
    twist = np.random.default_rng(seed).uniform(0, 2 * np.pi) if seed else 0.0
    a = 2.0 * np.pi * np.arange(nv) / nv + twist
    radius = 0.4
    ring = np.cos(a)[None, :, None] * normal[:, None, :] + np.sin(a)[None, :, None] * binormal[:, None, :]
    positions = (c[:, None, :] + radius * ring).reshape(-1, 3)
    # Rows follow the curve, columns go around the tube; (a, e, d) faces outward here.
    tris = _grid_quads(nu, nv, wrap_cols=True, wrap_rows=True)[:, [0, 2, 1]]
    return _mesh(positions, tris, _name("torus_knot", triangles, p=p, q=q, s=seed or None))


# --------------------------------------------------------------------------- blob


_BLOB_STRETCH = np.array([1.4, 1.0, 0.8])


def _box_counts(triangles: int, stretch: np.ndarray = _BLOB_STRETCH) -> tuple[int, int, int]:
    """Cells (a, b, c) along x, y, z with ``4 (ab + bc + ca)`` closest to ``triangles``.

    Among near-best choices (within 0.5%) the one closest to ``stretch`` (x : y : z, y = 1; the
    blob's 1.4 : 1 : 0.8 by default) is taken, so cells end up roughly square after stretching.
    """
    sx, sy, sz = stretch
    s0 = np.sqrt(triangles / (4.0 * (sx * sy + sy * sz + sz * sx)))
    b = np.arange(1, int(1.3 * s0) + 3)
    a = np.concatenate([np.maximum(1, np.rint(sx * b) + d) for d in (-1, 0, 1)]).astype(np.int64)
    b = np.tile(b, 3)
    c = np.maximum(1, np.rint((triangles / 4.0 - a * b) / (a + b))).astype(np.int64)
    err = np.abs(4 * (a * b + b * c + c * a) - triangles)
    near = err <= err.min() + 0.005 * triangles
    aspect = np.abs(np.log(a / (sx * b))) + np.abs(np.log(c / (sz * b)))
    best = np.flatnonzero(near)[np.argmin(aspect[near])]
    return int(a[best]), int(b[best]), int(c[best])


def _box_sphere(cells: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Unit sphere from a box subdivided into ``cells`` (a, b, c): ``4 (ab + bc + ca)`` triangles.

    Each face is a grid over two box axes ordered so that (u x v) is the outward normal, which
    makes the grid quads wind outward. Seams are welded through integer lattice coordinates.
    """
    cells = np.asarray(cells, dtype=np.int64)
    # (fixed axis, side, u axis, v axis) with u x v = side * fixed axis
    faces = [(0, 1, 1, 2), (0, 0, 2, 1), (1, 1, 2, 0), (1, 0, 0, 2), (2, 1, 0, 1), (2, 0, 1, 0)]
    lattices, tris, borders = [], [], []
    offset = 0
    for fixed, side, u, v in faces:
        nu, nv = cells[u], cells[v]
        iu, iv = np.divmod(np.arange((nu + 1) * (nv + 1)), nv + 1)
        lat = np.empty((iu.size, 3), dtype=np.int64)
        lat[:, fixed] = side * cells[fixed]
        lat[:, u] = iu
        lat[:, v] = iv
        lattices.append(lat)
        tris.append(_grid_quads(nu + 1, nv + 1, wrap_cols=False) + offset)
        borders.append(offset + np.flatnonzero((iu == 0) | (iu == nu) | (iv == 0) | (iv == nv)))
        offset += iu.size
    lattice = np.concatenate(lattices)
    tris = np.concatenate(tris)
    # Only face-border vertices can be duplicates, so only they are sorted.
    border = np.concatenate(borders)
    lb = lattice[border]
    key = (lb[:, 0] * (cells[1] + 1) + lb[:, 1]) * (cells[2] + 1) + lb[:, 2]
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    representative = np.arange(lattice.shape[0])
    representative[border] = border[first][inverse.ravel()]
    keep = representative == np.arange(lattice.shape[0])
    new_id = np.cumsum(keep) - 1
    positions = lattice[keep] * (2.0 / cells) - 1.0
    positions /= np.linalg.norm(positions, axis=1, keepdims=True)
    return positions, new_id[representative][tris]


def blob(triangles: int = DEFAULT_TRIANGLES, seed: int = 0) -> Mesh:
    """A lumpy, scan-like closed surface: a noise-displaced sphere stretched to 1.4 : 1 : 0.8.

    Built from a subdivided box (``4 (ab + bc + ca)`` triangles, >= 24, cell counts chosen to
    match the request: typically within 0.5%, within 3% from 1000 triangles up). The
    displacement is a few octaves of seeded random plane waves: bumps and ridges like a scan,
    with a well-defined longest axis for the kd-tree.
    """
    triangles = _check_count(triangles, 24)
    unit, tris = _box_sphere(_box_counts(triangles))
    rng = np.random.default_rng(seed)
    coarse = _plane_wave_noise(unit, rng, waves=8, f0=1.5, octaves=2)
    fine = _plane_wave_noise(unit, rng, waves=16, f0=6.0, octaves=3)
    radius = 1.0 + 0.25 * coarse + 0.06 * fine
    positions = unit * radius[:, None] * _BLOB_STRETCH
    return _mesh(positions, tris, _name("blob", triangles, s=seed or None))


# --------------------------------------------------------------------------- asteroid

_U32 = np.uint32
_HASH_PRIMES = (_U32(0x8DA6B343), _U32(0xD8163841), _U32(0xCB1AB31F))

_ASTEROID_STRETCH = np.array([1.75, 1.0, 0.88])
"""The asteroid's extent x : y : z (y = 1), so that the box-sphere cells come out roughly square."""

_ASTEROID_AREA = 11.2
"""Surface area of the asteroid's base shape (model units): sets the grid spacing ``h`` that the
finest detail follows (``h = sqrt(2 area / triangles)``, the leg of an average triangle)."""

# Crater levels: (cell size, share of cells with a crater, depth / radius). The crater, rim
# included, lies inside its (randomly rotated and shifted) cube cell, so each level needs one
# lookup per vertex; levels overlap freely, as craters on a real asteroid do.
_CRATER_LEVELS = ((0.9, 0.8, 0.5), (0.45, 0.8, 0.6), (0.22, 0.8, 0.7), (0.11, 0.8, 0.8), (0.055, 0.8, 0.8))
_CRATER_RIM = 0.6  # rim width, in crater radii
_CRATER_RIM_K = 1.2  # rim steepness: rim height ~0.27 crater depths


def _fmix32(h: np.ndarray) -> np.ndarray:
    """MurmurHash3's finalizer on uint32 arrays (wrapping arithmetic): a well-mixed hash."""
    h = h ^ (h >> _U32(16))
    h = h * _U32(0x85EBCA6B)
    h = h ^ (h >> _U32(13))
    h = h * _U32(0xC2B2AE35)
    return h ^ (h >> _U32(16))


def _lattice_hash(cells: np.ndarray, salt: int) -> np.ndarray:
    """uint32 hash of integer lattice points (N, 3) and a salt; the same on every platform."""
    c = cells.astype(np.uint32)  # negative coordinates wrap, which keeps them distinct
    h = (c[:, 0] * _HASH_PRIMES[0]) ^ (c[:, 1] * _HASH_PRIMES[1]) ^ (c[:, 2] * _HASH_PRIMES[2]) ^ _U32(salt)
    return _fmix32(h)


def _hash_unit(h: np.ndarray, k: int) -> np.ndarray:
    """The ``k``-th independent uniform [0, 1) float64 drawn from hashes ``h``."""
    mixed = _fmix32(h ^ _U32((0x9E3779B9 * (k + 1)) & 0xFFFFFFFF))
    return (mixed >> _U32(8)).astype(np.float64) * (1.0 / (1 << 24))


def _value_noise(
    points: np.ndarray, cell: float, salt: int, octaves: int = 1, gain: float = 0.5
) -> np.ndarray:
    """fBm of hash-lattice value noise at ``points`` (N, 3), float64 in about [-1, 1].

    Octave ``o`` has lattice spacing ``cell / 2**o`` and weight ``gain**o``; values at the lattice
    points come from :func:`_lattice_hash`, interpolated trilinearly with smoothstep weights.
    Unlike sums of plane waves it has no quasi-periodic pattern, which matters for fine detail
    spread over hundreds of wavelengths. float32 throughout (the noise only needs ~1e-5).
    """
    pts = points.astype(np.float32)
    out = np.zeros(pts.shape[0], dtype=np.float32)
    amp, total = 1.0, 0.0
    for octave in range(octaves):
        q = pts * np.float32(1.0 / (cell * 0.5**octave))
        q += np.float32(1 << 12)  # positive lattice coordinates for the uint32 cast
        i0 = np.floor(q)
        f = q - i0
        f = f * f * (np.float32(3.0) - np.float32(2.0) * f)
        i0 = i0.astype(np.uint32)
        s = _U32((int(salt) * 0x27D4EB2F + octave * 0x165667B1) & 0xFFFFFFFF)
        hx = [i0[:, 0] * _HASH_PRIMES[0], (i0[:, 0] + _U32(1)) * _HASH_PRIMES[0]]
        hy = [i0[:, 1] * _HASH_PRIMES[1], (i0[:, 1] + _U32(1)) * _HASH_PRIMES[1]]
        hz = [(i0[:, 2] * _HASH_PRIMES[2]) ^ s, ((i0[:, 2] + _U32(1)) * _HASH_PRIMES[2]) ^ s]
        fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
        along_y = []
        for dz in (0, 1):
            along_x = []
            for dy in (0, 1):
                hyz = hy[dy] ^ hz[dz]
                v0 = _fmix32(hx[0] ^ hyz).astype(np.float32)
                v1 = _fmix32(hx[1] ^ hyz).astype(np.float32)
                along_x.append(v0 + (v1 - v0) * fx)
            along_y.append(along_x[0] + (along_x[1] - along_x[0]) * fy)
        acc = along_y[0] + (along_y[1] - along_y[0]) * fz  # in [0, 2**32)
        out += np.float32(amp * 2.0 / 4294967296.0) * acc - np.float32(amp)
        total += amp
        amp *= gain
    return out.astype(np.float64) / total


def _smin(a, b, k: float):
    """Polynomial smooth minimum (blend width ``k``)."""
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * (k * 0.25)


def _smax(a, b, k: float):
    return -_smin(-a, -b, k)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _sq_norm(v: np.ndarray) -> np.ndarray:
    # Column sums: much faster than v.sum(axis=1) or einsum for (N, 3).
    return v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2]


def _times3(v: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``v @ m`` for (N, 3) @ (3, K) without BLAS (einsum's own loop). The asteroid avoids BLAS for
    its skinny products: a multi-threaded BLAS on a busy machine made them up to 5x slower."""
    return np.einsum("ij,jk->ik", v, m)


def _waves(
    points: np.ndarray, rng: np.random.Generator, waves: int, f0: float, octaves: int = 1
) -> np.ndarray:
    """Like :func:`_plane_wave_noise` (sums of random plane waves, ~[-1, 1]), one wave at a time
    without BLAS (see :func:`_times3`); float32 sines, float64 sum."""
    pts = points.astype(np.float32)
    out = np.zeros(pts.shape[0])
    for octave in range(octaves):
        dirs = rng.normal(size=(3, waves))
        dirs *= (f0 * 2.0**octave) / np.linalg.norm(dirs, axis=0, keepdims=True)
        phase = rng.uniform(0.0, 2.0 * np.pi, size=waves)
        amp = 0.5**octave / np.sqrt(waves)
        d = dirs.astype(np.float32)
        for w in range(waves):
            arg = pts[:, 0] * d[0, w] + pts[:, 1] * d[1, w]
            arg += pts[:, 2] * d[2, w] + np.float32(phase[w])
            np.sin(arg, out=arg)
            out += amp * arg
    return out / sum(0.5**o for o in range(octaves))


def _craters(
    points: np.ndarray, rng: np.random.Generator, cell: float, share: float, depth: float
) -> np.ndarray:
    """Radial displacement of one level of bowl craters with raised rims at ``points`` (N, 3) float32.

    Space is cut into cubes of side ``cell`` (randomly rotated and shifted); a cube holds a crater
    with probability ``share``: a ball (radius 0.12-0.28 cells, rim included inside the cube) whose
    intersection with the surface is the crater, so where the ball grazes the surface the crater is
    smaller and shallower. Profile in crater radii ``d``: bowl ``d^2 - 1`` smoothly limited by a
    flat floor and joined to a rim falling to zero at ``1 + rim``. Each cube's crater comes from
    :func:`_lattice_hash` of the cube, so craters do not depend on the triangle count.
    """
    q = _times3(points, (_random_rotation(rng) / cell).astype(np.float32))
    q += rng.uniform(0.0, 1.0, 3).astype(np.float32)
    salt = int(rng.integers(0, 2**32))
    cube = np.floor(q)
    q -= cube  # position inside the cube, [0, 1)^3
    h = _lattice_hash(cube.astype(np.int32), salt)
    radius = (0.12 + 0.16 * _hash_unit(h, 0)).astype(np.float32)
    radius[_hash_unit(h, 5) >= share] = 0.0  # an empty cube
    outer = radius * np.float32(1.0 + _CRATER_RIM)
    d2 = np.zeros(h.shape[0], dtype=np.float32)
    for a in range(3):
        centre = outer + (np.float32(1.0) - np.float32(2.0) * outer) * _hash_unit(h, 1 + a).astype(np.float32)
        d2 += (q[:, a] - centre) ** 2
    near = np.flatnonzero(d2 < outer * outer)
    rn = radius[near].astype(np.float64)
    d = np.sqrt(d2[near].astype(np.float64)) / rn
    rim = np.minimum(d - 1.0 - _CRATER_RIM, 0.0)
    shape = _smin(d * d - 1.0, _CRATER_RIM_K * rim * rim, 0.3)
    shape = _smax(shape, -0.45 - 0.4 * _hash_unit(h[near], 4), 0.3)  # a flat floor
    out = np.zeros(points.shape[0])
    out[near] = shape * (depth * cell) * rn
    return out


def _ray_ellipsoid(u: np.ndarray, centre: np.ndarray, semi: np.ndarray) -> np.ndarray:
    """Distance from the origin along unit rays ``u`` to an axis-aligned ellipsoid containing the origin."""
    us = u / semi
    cs = centre / semi
    a = _sq_norm(us)
    b = us[:, 0] * cs[0] + us[:, 1] * cs[1] + us[:, 2] * cs[2]
    c = cs @ cs - 1.0  # < 0: the origin is inside
    return (b + np.sqrt(b * b - a * c)) / a


def asteroid(triangles: int = DEFAULT_TRIANGLES, seed: int = 0) -> Mesh:
    """A cratered contact-binary asteroid, about 2.8 x 1.6 x 1.4 model units: the default model.

    A closed, welded, star-shaped surface ``r(u) u`` over the unit directions ``u`` of a subdivided
    box (equiangular cube map: cells within a factor ~2 in size; ``4 (ab + bc + ca)`` triangles,
    >= 24, as for :func:`blob`). ``r`` adds detail at every scale:

    - **shape**: two overlapping ellipsoids (lobes of unequal size, seeded jitter) joined by a
      smooth maximum into a neck, times a lopsided low-frequency plane-wave factor (+-12%);
    - **mid scale**: domain-warped value-noise fBm (lumps, 5 octaves from 0.35 model units) and a
      ridged plane-wave term (sharp crests and grooves);
    - **craters**: five levels, radii from 0.25 down to 0.007 units, bowls with flat floors and
      raised rims (:func:`_craters`), independent of the triangle count;
    - **fine roughness**: two octaves of value noise at 2 and 1 grid spacings ``h`` (amplitude
      0.4 ``h``, at most 0.012), i.e. at the triangle size, like scanner noise on regolith.

    Everything up to the fine roughness is independent of the triangle count, so ``asteroid:50k``
    and ``asteroid:2m`` are the same body. Displacements are radial and take at most ~20% of the
    base radius (clamped at 75% to be safe), so ``r > 0``: the surface is star-shaped around the
    origin and cannot fold over itself. The lobes lie along x (the kd-tree's first split cuts near
    the neck). About 0.4 s of CPU for 500k triangles (no BLAS calls: see :func:`_times3`).
    """
    triangles = _check_count(triangles, 24)
    unit, tris = _box_sphere(_box_counts(triangles, _ASTEROID_STRETCH))
    # Equiangular cube map: a face coordinate q in [-1, 1] goes to tan(pi/4 q), which evens out
    # the cells' solid angles (the largest face point stays +-1, so seams stay welded).
    m = np.abs(unit).max(axis=1, keepdims=True)
    unit = np.tan((np.pi / 4.0) * (unit / m))
    unit /= np.sqrt(_sq_norm(unit))[:, None]

    rng = np.random.default_rng(seed)
    j = rng.uniform(-1.0, 1.0, 8)
    big_semi = np.array([0.90, 0.78, 0.68]) * (1.0 + 0.05 * j[0])
    big = _ray_ellipsoid(unit, np.array([0.5 + 0.04 * j[1], 0.0, 0.04 * j[2]]), big_semi)
    small_semi = np.array([0.75, 0.62, 0.56]) * (1.0 + 0.05 * j[3])
    # The origin must lie inside both lobes (|centre / semi| < 1) for the surface to be star-shaped:
    # the small lobe's centre sits at 0.87-0.93 of its x semi-axis, within 0.96 overall.
    small_centre = np.array([-(0.90 + 0.03 * j[4]) * small_semi[0], 0.04 * j[5], 0.08 + 0.03 * j[6]])
    small = _ray_ellipsoid(unit, small_centre, small_semi)
    base = _smax(big, small, 0.15)  # the neck
    base *= 1.0 + 0.12 * _waves(unit, rng, waves=8, f0=1.2, octaves=2)
    p0 = unit * base[:, None]

    salts = rng.integers(0, 2**31, 2)
    warp = np.stack([_waves(p0, rng, waves=6, f0=1.5) for _ in range(3)], axis=1)
    warped = _times3(p0, _random_rotation(rng)) + 0.3 * warp
    r = base + 0.06 * _value_noise(warped, 0.35, salts[0], octaves=5)
    r += 0.03 * (1.0 - np.abs(_waves(warped, rng, waves=12, f0=2.5))) ** 2
    p32 = p0.astype(np.float32)
    for cell, share, depth in _CRATER_LEVELS:
        r += _craters(p32, rng, cell, share, depth)
    h = np.sqrt(2.0 * _ASTEROID_AREA / triangles)
    r += (
        0.4
        * min(h, 0.03)
        * _value_noise(_times3(p0, _random_rotation(rng)), 2.0 * h, salts[1], octaves=2, gain=0.6)
    )
    r = np.maximum(r, 0.25 * base)
    return _mesh(unit * r[:, None], tris, _name("asteroid", triangles, s=seed or None))


# --------------------------------------------------------------------------- terrain

_TERRAIN_STOPS = np.array([0.0, 0.30, 0.36, 0.55, 0.78, 1.0])
_TERRAIN_COLORS = np.array(
    [[20, 50, 140], [40, 110, 190], [200, 190, 130], [60, 140, 50], [120, 110, 100], [250, 250, 250]],
    dtype=np.float64,
)  # deep water, shallow water, sand, grass, rock, snow


def terrain(triangles: int = DEFAULT_TRIANGLES, seed: int = 0) -> Mesh:
    """A height field over [-1, 1]^2 with per-vertex RGBA colors by height, ``2 nx ny`` triangles.

    ``nx x ny`` cells with ``nx = round(sqrt(triangles / 2))`` and ``ny`` matched to the request
    (cells are nearly square): within ``nx`` triangles of the request, under 1% above ~5k.
    Heights are fBm-like plane-wave noise in [0, 0.5]; colors run water, sand, grass, rock, snow.
    The surface is open (not closed); it faces +z.
    """
    triangles = _check_count(triangles, 2)
    nx = max(1, int(round(np.sqrt(triangles / 2.0))))
    ny = max(1, int(round(triangles / (2.0 * nx))))
    x, y = np.meshgrid(np.linspace(-1.0, 1.0, nx + 1), np.linspace(-1.0, 1.0, ny + 1), indexing="ij")
    xy = np.stack([x.ravel(), y.ravel()], axis=1)
    h = _plane_wave_noise(xy, np.random.default_rng(seed), waves=12, f0=1.5, octaves=5)
    h = (h - h.min()) / max(h.max() - h.min(), 1e-12)
    positions = np.column_stack([xy, 0.5 * h])
    rgb = np.stack([np.interp(h, _TERRAIN_STOPS, _TERRAIN_COLORS[:, c]) for c in range(3)], axis=1)
    colors = np.empty((h.size, 4), dtype=np.uint8)
    colors[:, :3] = np.rint(rgb).astype(np.uint8)
    colors[:, 3] = 255
    # Rows along x, columns along y (vertex id = ix * (ny + 1) + iy): grid quads then face +z.
    tris = _grid_quads(nx + 1, ny + 1, wrap_cols=False)
    return _mesh(positions, tris, _name("terrain", triangles, s=seed or None), colors=colors)


# --------------------------------------------------------------------------- registry and specs

SYNTH_MODELS: dict[str, Callable[..., Mesh]] = {
    "sphere": sphere,
    "torus_knot": torus_knot,
    "blob": blob,
    "asteroid": asteroid,
    "terrain": terrain,
}
"""Generator by name, for specs like ``synth:blob:500000``."""


def default_model() -> Mesh:
    """The default model when none is given: ``asteroid`` at ~500k triangles, named ``asteroid-500k``.

    Scan-like (irregular, closed, non-convex, with a well-defined longest axis) and rough down to
    the triangle size, so shading modes differ visibly (flat vs Gouraud: >100 grey levels at
    480x270, against 7 on the smooth ``blob``), which also exercises culling and DB decomposition
    better than a sphere; it generates in about half a second.
    """
    mesh = asteroid(DEFAULT_TRIANGLES, seed=0)
    mesh.name = "asteroid-500k"
    return mesh


def _parse_int(text: str) -> int:
    t = text.strip().lower().replace("_", "")
    mult = 1
    if t.endswith("k"):
        mult, t = 1000, t[:-1]
    elif t.endswith("m"):
        mult, t = 1_000_000, t[:-1]
    try:
        value = float(t) * mult if mult != 1 else int(t)
    except ValueError:
        raise ValueError(f"not an integer: {text!r}") from None
    if value != int(value):
        raise ValueError(f"not an integer: {text!r}")
    return int(value)


def is_synth_spec(spec: str) -> bool:
    """True when ``spec`` names a synthetic model (``synth:...`` or a bare generator name)."""
    head = spec.split(":", 1)[0].strip().lower()
    return head == "synth" or head in SYNTH_MODELS


def parse_synth_spec(spec: str) -> Mesh:
    """Generate the model a spec names: ``[synth:]NAME[:TRIANGLES][:key=value...]``.

    ``TRIANGLES`` is an integer, optionally with a ``k`` or ``m`` suffix (``200k``, ``2m``);
    it defaults to 500k. Keys are the generator's keyword arguments (``seed``, and ``p``, ``q``
    for the torus knot), integer valued. Examples: ``synth:torus_knot:200000``,
    ``sphere:10000:seed=3``, ``synth:blob``, ``asteroid:200k:seed=2``.

    Raises ``ValueError`` naming the problem for an unknown model, a bad count or an unknown or
    malformed key.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"empty synthetic model spec: {spec!r}")
    parts = [p.strip() for p in spec.strip().split(":")]
    if parts[0].lower() == "synth":
        parts = parts[1:]
    if not parts or not parts[0]:
        raise ValueError(
            f"synthetic model spec {spec!r} names no model; choose one of {sorted(SYNTH_MODELS)}"
        )
    name = parts[0].lower()
    if name not in SYNTH_MODELS:
        raise ValueError(
            f"unknown synthetic model {parts[0]!r} in {spec!r}; choose one of {sorted(SYNTH_MODELS)}"
        )
    fn = SYNTH_MODELS[name]
    allowed = [p for p in inspect.signature(fn).parameters if p != "triangles"]
    kwargs: dict[str, int] = {}
    count = DEFAULT_TRIANGLES
    for i, part in enumerate(parts[1:]):
        if "=" in part:
            key, _, value = part.partition("=")
            key = key.strip()
            if key not in allowed and key != "triangles":
                raise ValueError(
                    f"unknown option {key!r} for {name} in {spec!r}; allowed: {['triangles'] + allowed}"
                )
            try:
                parsed = _parse_int(value)
            except ValueError:
                raise ValueError(f"option {key!r} in {spec!r} needs an integer, got {value!r}") from None
            if key == "triangles":
                count = parsed
            else:
                kwargs[key] = parsed
        elif i == 0:
            try:
                count = _parse_int(part)
            except ValueError:
                raise ValueError(f"bad triangle count {part!r} in {spec!r}") from None
        else:
            raise ValueError(f"unexpected {part!r} in {spec!r}: options must be key=value")
    if count < 1:
        raise ValueError(f"triangle count must be positive in {spec!r}")
    try:
        return fn(count, **kwargs)  # checks the count (and its memory bound) before allocating anything
    except ValueError as exc:
        raise ValueError(f"{spec}: {exc}") from None
