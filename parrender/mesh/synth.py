"""Procedural test models of any size, deterministic by seed, all built with vectorized numpy.

Each generator takes a requested triangle count and returns a :class:`~parrender.mesh.mesh.Mesh`
(float64 positions, int32 triangles, no normals) whose count is close to the request: the
models are regular grids, so the count is rounded to the nearest grid that fits (within 3% from
1000 triangles up, typically well under 1%; see each function; tiny requests are clamped to the
smallest grid). Sphere, torus knot and blob are closed, welded (watertight) surfaces wound
counter-clockwise seen from outside; the terrain is an open height field facing +z and the
only model with colors. The mesh name encodes every geometry parameter (callers may key caches
on it): ``blob-500k``, ``sphere-10k-s3``, ``torus_knot-200k-p3-q5``.

CLIs take models as specs: ``synth:NAME[:TRIANGLES][:key=value...]``, e.g.
``synth:torus_knot:200000:p=3:q=5`` or ``sphere:10k:seed=3`` (see :func:`parse_synth_spec`).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable

import numpy as np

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


def _plane_wave_noise(points: np.ndarray, rng: np.random.Generator, waves: int, f0: float, octaves: int) -> np.ndarray:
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


def _box_counts(triangles: int) -> tuple[int, int, int]:
    """Cells (a, b, c) along x, y, z with ``4 (ab + bc + ca)`` closest to ``triangles``.

    Among near-best choices (within 0.5%) the one closest to the blob's 1.4 : 1 : 0.8 stretch is
    taken, so cells end up roughly square after stretching.
    """
    sx, sy, sz = _BLOB_STRETCH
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
    "terrain": terrain,
}
"""Generator by name, for specs like ``synth:blob:500000``."""


def default_model() -> Mesh:
    """The default model when none is given: ``blob`` at ~500k triangles, named ``blob-500k``.

    A blob is scan-like (irregular, closed, non-cubic box), which exercises culling and DB
    decomposition better than a sphere; it generates in well under a second.
    """
    mesh = blob(DEFAULT_TRIANGLES, seed=0)
    mesh.name = "blob-500k"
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
    ``sphere:10000:seed=3``, ``synth:blob``.

    Raises ``ValueError`` naming the problem for an unknown model, a bad count or an unknown or
    malformed key.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"empty synthetic model spec: {spec!r}")
    parts = [p.strip() for p in spec.strip().split(":")]
    if parts[0].lower() == "synth":
        parts = parts[1:]
    if not parts or not parts[0]:
        raise ValueError(f"synthetic model spec {spec!r} names no model; choose one of {sorted(SYNTH_MODELS)}")
    name = parts[0].lower()
    if name not in SYNTH_MODELS:
        raise ValueError(f"unknown synthetic model {parts[0]!r} in {spec!r}; choose one of {sorted(SYNTH_MODELS)}")
    fn = SYNTH_MODELS[name]
    allowed = [p for p in inspect.signature(fn).parameters if p != "triangles"]
    kwargs: dict[str, int] = {}
    count = DEFAULT_TRIANGLES
    for i, part in enumerate(parts[1:]):
        if "=" in part:
            key, _, value = part.partition("=")
            key = key.strip()
            if key not in allowed and key != "triangles":
                raise ValueError(f"unknown option {key!r} for {name} in {spec!r}; allowed: {['triangles'] + allowed}")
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
    return fn(count, **kwargs)
