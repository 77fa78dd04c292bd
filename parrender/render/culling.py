"""View-frustum and DB-range culling over the kd-tree, the detail cut, and the drawn leaves' screen region.

The detail cut (``LodCut``, with ``lod_error`` > 0 on a tree that has the hierarchy of
``mesh.lod``): walking down, a node whose error projects to at most ``lod_error`` pixels is drawn
as itself (its simplified surface) and its subtree is not entered. The decision is made from the
*full* frame's view, projection and size (never a tile's or a DB range's), so every task of a
frame picks the same cut; frustum culling then drops the cut nodes a task cannot see. Under DB a
cut node is drawn by the range that holds its first leaf's start (eqPly's rule for a straddling
leaf, applied to the node): exactly once over any partition of [0, 1). Draw items are numbered
``leaf`` for a leaf and ``leaf_count + node`` for a coarse node (``item_nodes``).

The kernels are numba functions over plain arrays (no KdTree inside numba); small Python wrappers
unpack the tree. Culling is conservative: a rejected node's box lies entirely outside one frustum
plane (with a small tolerance in the model's favour), so no pixel of it could be drawn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

PLANE_EPSILON = 1e-5
"""A box counts as outside a plane only beyond this distance (normalized model units, model spans 2):
float32 vertex transforms in GL can place a vertex a hair inside where float64 says outside."""


@dataclass(frozen=True, eq=False)
class CullResult:
    """The draw items (leaves, and under the detail cut ``leaf_count + node`` for a coarse node), in
    walk order (leaves ascending), plus statistics.

    ``visited``: nodes popped from the stack; ``culled``: nodes rejected by the frustum;
    ``range_skipped``: nodes rejected because no leaf under them starts in the DB range;
    ``small_leaf_ids``: leaves inside the frustum and the range that a ``SmallFeatureTest`` dropped.
    """

    leaf_ids: np.ndarray  # int32
    visited: int
    culled: int
    range_skipped: int = 0
    small_leaf_ids: np.ndarray | None = None  # int32, ascending: visible leaves dropped as too small
    lod_count: int = 0  # items that are coarse nodes (ids >= leaf_count)

    @property
    def leaf_count(self) -> int:
        """Number of leaves to draw."""
        return int(self.leaf_ids.shape[0])

    @property
    def small_count(self) -> int:
        """Number of visible leaves dropped by small-feature culling."""
        return 0 if self.small_leaf_ids is None else int(self.small_leaf_ids.shape[0])


@dataclass(frozen=True, eq=False)
class SmallFeatureTest:
    """Small-feature culling: drop a leaf whose bounding sphere projects under ``min_pixels``.

    The projected size is the classic screen-space LOD estimate, on the generous side:
    ``2 r s / w_near`` with ``w_near`` the clip-space w of the sphere's nearest point (its eye depth
    under perspective, 1 under orthographic projection) and ``s`` the pixels per eye unit at w = 1
    along the finer screen axis. It is exact for a sphere on the view axis seen from afar; off axis
    a perspective image stretches radially by 1 / cos(angle off axis), which it ignores (about 30 %
    in the corners of a 16:9 frame with a 45-degree vertical field of view). A sphere reaching the eye plane (``w_near <= 0``) is never dropped. ``w_row`` and
    ``s`` come from the *full* frame (``for_frame``), never a tile's or a DB range's: every task of
    a frame then drops the same leaves, so tiles and DB parts still assemble to the single-context
    frame with the same setting.
    """

    min_pixels: float
    w_row: np.ndarray  # (4,) float64: the 4th row of full_projection @ view (a point's clip w)
    pixels_per_radius: float  # 2 * s * (eye units per model unit)

    @classmethod
    def for_frame(cls, min_pixels: float, view, full_projection, full_size) -> SmallFeatureTest:
        """The test for a frame: ``view`` and ``full_projection`` (4x4, float64) and ``full_size`` (w, h)."""
        view = np.asarray(view, dtype=np.float64)
        proj = np.asarray(full_projection, dtype=np.float64)
        width, height = float(full_size[0]), float(full_size[1])
        s = max(abs(proj[0, 0]) * width / 2.0, abs(proj[1, 1]) * height / 2.0)
        # a view with a scale (none is made today) would grow radii by its largest singular value
        stretch = float(np.linalg.svd(view[:3, :3], compute_uv=False).max())
        return cls(float(min_pixels), (proj @ view)[3].copy(), 2.0 * s * stretch)

    def projected_diameters(self, node_center, node_radius) -> np.ndarray:
        """The estimated on-screen diameter in pixels of each node's sphere (inf when it reaches the eye)."""
        c = np.asarray(node_center, dtype=np.float64)
        r = np.asarray(node_radius, dtype=np.float64)
        w_near = c @ self.w_row[:3] + self.w_row[3] - r * np.linalg.norm(self.w_row[:3])
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(
                w_near > 0.0, r * self.pixels_per_radius / np.where(w_near > 0.0, w_near, 1.0), np.inf
            )


@dataclass(frozen=True, eq=False)
class LodCut:
    """The detail cut of a frame: draw a node coarse when its error projects to <= ``lod_error`` pixels.

    A node's error ``e`` (normalized model units) projects to ``e s / w_near`` pixels, with the
    projection rules of ``SmallFeatureTest`` (``w_near`` the clip w of the nearest point of the
    node's bounding sphere, ``s`` the pixels per eye unit at w = 1 along the finer axis, from the
    full frame); a sphere reaching the eye plane never goes coarse.
    """

    lod_error: float
    w_row: np.ndarray  # (4,) float64: the 4th row of full_projection @ view
    pixels_per_unit: float  # s * (eye units per model unit)

    @classmethod
    def for_frame(cls, lod_error: float, view, full_projection, full_size) -> LodCut:
        """The cut for a frame: ``view`` and ``full_projection`` (4x4, float64) and ``full_size`` (w, h)."""
        small = SmallFeatureTest.for_frame(lod_error, view, full_projection, full_size)
        return cls(float(lod_error), small.w_row, small.pixels_per_radius / 2.0)

    def projected_errors(self, node_center, node_radius, node_error) -> np.ndarray:
        """Each node's error in pixels on screen (inf where its sphere reaches the eye plane)."""
        c = np.asarray(node_center, dtype=np.float64)
        r = np.asarray(node_radius, dtype=np.float64)
        w_near = c @ self.w_row[:3] + self.w_row[3] - r * np.linalg.norm(self.w_row[:3])
        e = np.asarray(node_error, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(
                w_near > 0.0, e * self.pixels_per_unit / np.where(w_near > 0.0, w_near, 1.0), np.inf
            )


def item_nodes(leaf_node: np.ndarray, node_count: int) -> np.ndarray:
    """(L + n,) int32: the node of every draw item id (leaf ``l`` -> ``leaf_node[l]``, ``L + k`` -> k)."""
    return np.concatenate([np.asarray(leaf_node, dtype=np.int32), np.arange(node_count, dtype=np.int32)])


def frustum_planes(view_proj) -> np.ndarray:
    """(6, 4) float64 planes ``(a, b, c, d)``, inside where ``a x + b y + c z + d >= 0``, unit normals.

    Gribb/Hartmann extraction from a GL projection-times-view matrix (left, right, bottom, top, near, far).
    """
    m = np.asarray(view_proj, dtype=np.float64)
    planes = np.stack([m[3] + m[0], m[3] - m[0], m[3] + m[1], m[3] - m[1], m[3] + m[2], m[3] - m[2]])
    norms = np.linalg.norm(planes[:, :3], axis=1)
    norms[norms == 0.0] = 1.0
    return planes / norms[:, None]


@njit(cache=True, nogil=True, inline="always")
def _too_small(node, node_center, node_radius, w_row, w_norm, pixels_per_radius, min_px):
    r = np.float64(node_radius[node])
    w_near = (
        w_row[0] * node_center[node, 0]
        + w_row[1] * node_center[node, 1]
        + w_row[2] * node_center[node, 2]
        + w_row[3]
        - r * w_norm
    )
    # same expression as SmallFeatureTest.projected_diameters < min_px, without the division
    return w_near > 0.0 and r * pixels_per_radius < min_px * w_near


@njit(cache=True, nogil=True, inline="always")
def _box_against_planes(planes, node_lo, node_hi, node, eps):
    """(outside, fully inside) of a node's box against the six frustum planes: the farthest corner
    along a plane's normal decides "outside", the nearest one "partly inside"."""
    fully = True
    for p in range(6):
        far_d = planes[p, 3]
        near_d = planes[p, 3]
        for axis in range(3):
            a = planes[p, axis]
            if a >= 0.0:
                far_d += a * node_hi[node, axis]
                near_d += a * node_lo[node, axis]
            else:
                far_d += a * node_lo[node, axis]
                near_d += a * node_hi[node, axis]
        if far_d < -eps:
            return True, False
        if near_d < eps:
            fully = False
    return False, fully


@njit(cache=True, nogil=True, inline="always")
def _coarse_enough(node, node_center, node_radius, node_error, w_row, w_norm, ppu, lod_px):
    r = np.float64(node_radius[node])
    w_near = (
        w_row[0] * node_center[node, 0]
        + w_row[1] * node_center[node, 1]
        + w_row[2] * node_center[node, 2]
        + w_row[3]
        - r * w_norm
    )
    # same expression as LodCut.projected_errors <= lod_px, without the division
    return w_near > 0.0 and np.float64(node_error[node]) * ppu <= lod_px * w_near


@njit(cache=True, nogil=True)
def _walk_kernel(
    node_lo, node_hi, node_range, node_left, node_right, node_leaf_start, node_leaf_end, planes, r0, r1, eps,
    out, leaf_node, node_center, node_radius, w_row, pixels_per_radius, min_px, small_out, node_error,
    lod_index_count, lod_w_row, ppu, lod_px, leaf_count,
):  # fmt: skip
    n_nodes = node_lo.shape[0]
    if n_nodes == 0:
        return 0, 0, 0, 0, 0, 0
    test_small = min_px > 0.0
    # lod_px > 0 applies the detail cut: a node coarse enough is an item of its own, so a fully
    # visible subtree can no longer be emitted as its leaf block without descending
    cut = lod_px > 0.0
    w_norm = math.sqrt(w_row[0] * w_row[0] + w_row[1] * w_row[1] + w_row[2] * w_row[2])
    lod_norm = math.sqrt(lod_w_row[0] ** 2 + lod_w_row[1] ** 2 + lod_w_row[2] ** 2)
    # a DFS stack never holds more entries than there are nodes
    stack = np.empty(n_nodes + 1, dtype=np.int64)
    inside = np.empty(n_nodes + 1, dtype=np.bool_)
    stack[0] = 0
    inside[0] = False
    top = 1
    count = visited = culled = skipped = small = coarse = 0
    while top > 0:
        top -= 1
        node = stack[top]
        fully = inside[top]
        visited += 1
        ns = node_range[node, 0]
        ne = node_range[node, 1]
        # no leaf under this node can start inside [r0, r1)
        if ns >= r1 or ne <= r0:
            skipped += 1
            continue
        if not fully:
            outside, fully = _box_against_planes(planes, node_lo, node_hi, node, eps)
            if outside:
                culled += 1
                continue
        is_leaf = node_left[node] < 0
        if not cut and fully and ns >= r0 and ne <= r1:
            # whole subtree visible and inside the range: emit its leaf block without descending
            for leaf in range(node_leaf_start[node], node_leaf_end[node]):
                if test_small and _too_small(
                    leaf_node[leaf], node_center, node_radius, w_row, w_norm, pixels_per_radius, min_px
                ):
                    small_out[small] = leaf
                    small += 1
                else:
                    out[count] = leaf
                    count += 1
        elif is_leaf or (
            cut
            and lod_index_count[node] > 0
            and _coarse_enough(node, node_center, node_radius, node_error, lod_w_row, lod_norm, ppu, lod_px)
        ):
            # eqPly's rule: an item straddling a range border belongs to the range holding its start
            if ns >= r0 and ns < r1:
                item = node_leaf_start[node] if is_leaf else leaf_count + node
                if test_small and _too_small(
                    node, node_center, node_radius, w_row, w_norm, pixels_per_radius, min_px
                ):
                    small_out[small] = item
                    small += 1
                else:
                    out[count] = item
                    count += 1
                    if not is_leaf:
                        coarse += 1
        else:
            # right first so the left subtree pops first: items come out in ascending leaf order
            stack[top] = node_right[node]
            inside[top] = fully
            top += 1
            stack[top] = node_left[node]
            inside[top] = fully
            top += 1
    return count, visited, culled, skipped, small, coarse


def cull_arrays(
    node_lo,
    node_hi,
    node_range,
    node_left,
    node_right,
    node_leaf_start,
    node_leaf_end,
    leaf_count: int,
    view_proj,
    db_range=(0.0, 1.0),
    frustum_cull: bool = True,
    *,
    small: SmallFeatureTest | None = None,
    leaf_node=None,
    node_center=None,
    node_radius=None,
    lod: LodCut | None = None,
    node_error=None,
    node_lod_index_count=None,
) -> CullResult:
    """``cull`` on plain node arrays (what a worker holding only shared-memory arrays calls).

    ``frustum_cull=False`` keeps every leaf of the DB range (the reference for conservativeness tests).
    ``small`` (with ``min_pixels > 0``) also drops the visible leaves it finds too small; it needs
    ``leaf_node``, ``node_center`` and ``node_radius``. ``lod`` (with ``lod_error > 0``) applies the
    detail cut (module docstring); it needs ``node_center``, ``node_radius``, ``node_error`` and
    ``node_lod_index_count`` too, and the items it returns may be coarse nodes.
    """
    r0, r1 = float(db_range[0]), float(db_range[1])
    if not (0.0 <= r0 <= r1 <= 1.0):
        raise ValueError(f"db_range must satisfy 0 <= start <= end <= 1, got {tuple(db_range)}")
    use_small = small is not None and small.min_pixels > 0.0
    use_cut = lod is not None and lod.lod_error > 0.0
    if use_small and (leaf_node is None or node_center is None or node_radius is None):
        raise ValueError("small-feature culling needs leaf_node, node_center and node_radius")
    if use_cut and (
        node_center is None or node_radius is None or node_error is None or node_lod_index_count is None
    ):
        raise ValueError("the detail cut needs node_center, node_radius, node_error and node_lod_index_count")
    if frustum_cull:
        planes = frustum_planes(view_proj)
    else:
        planes = np.tile(np.array([0.0, 0.0, 0.0, 1.0]), (6, 1))  # every box fully inside
    # placeholders of the right types where a test is off: one compiled kernel serves every case
    if not (use_small or use_cut):
        node_center = np.zeros((1, 3), dtype=np.float32)
        node_radius = np.zeros(1, dtype=np.float32)
    if not use_small:
        leaf_node = np.zeros(1, dtype=np.int32)
    if not use_cut:
        node_error = np.zeros(1, dtype=np.float32)
        node_lod_index_count = np.zeros(1, dtype=np.int32)
    w_row = np.ascontiguousarray(small.w_row, np.float64) if use_small else np.zeros(4, dtype=np.float64)
    ppr, min_px = (float(small.pixels_per_radius), float(small.min_pixels)) if use_small else (0.0, 0.0)
    lod_w_row = np.ascontiguousarray(lod.w_row, np.float64) if use_cut else np.zeros(4, dtype=np.float64)
    ppu, lod_px = (float(lod.pixels_per_unit), float(lod.lod_error)) if use_cut else (0.0, 0.0)
    # an item is a leaf or, under the cut, a coarse node: never more of them than nodes
    capacity = int(np.asarray(node_lo).shape[0]) if use_cut else int(leaf_count)
    out = np.empty(max(capacity, 1), dtype=np.int32)
    small_out = np.empty_like(out) if use_small else np.empty(1, dtype=np.int32)
    count, visited, culled, skipped, n_small, coarse = _walk_kernel(
        node_lo, node_hi, node_range, node_left, node_right, node_leaf_start, node_leaf_end, planes, r0, r1,
        PLANE_EPSILON, out, leaf_node, node_center, node_radius, w_row, ppr, min_px, small_out, node_error,
        node_lod_index_count, lod_w_row, ppu, lod_px, int(leaf_count),
    )  # fmt: skip
    # both lists ascending: emitted in the walk's DFS order
    return CullResult(
        out[:count].copy(), int(visited), int(culled), int(skipped), small_out[:n_small].copy(), int(coarse)
    )


def cull(
    tree,
    view_proj,
    db_range=(0.0, 1.0),
    frustum_cull: bool = True,
    small: SmallFeatureTest | None = None,
    lod: LodCut | None = None,
) -> CullResult:
    """The leaves of ``tree`` to draw for ``view_proj`` (4x4 float64, projection @ view) and a DB range.

    Explicit stack walk over the preorder nodes: nodes whose range holds no leaf start in
    ``[db_range[0], db_range[1])`` are dropped, each remaining node's box is tested against the six
    frustum planes (outside: dropped; fully inside: its whole leaf block is emitted; partial:
    descend). A leaf that straddles a range border is drawn only by the range that holds its
    start, so for any split of [0, 1) into ranges every leaf is drawn exactly once. ``small``
    drops, among the leaves left, those whose bounding sphere projects too small (see
    ``SmallFeatureTest``); they are listed in ``small_leaf_ids``. ``lod`` applies the detail cut
    (module docstring) on a tree with the hierarchy.
    """
    if lod is not None and lod.lod_error > 0.0 and not tree.has_lod:
        lod = None  # a tree without the hierarchy draws full detail
    return cull_arrays(
        tree.node_lo,
        tree.node_hi,
        tree.node_range,
        tree.node_left,
        tree.node_right,
        tree.node_leaf_start,
        tree.node_leaf_end,
        tree.leaf_count,
        view_proj,
        db_range,
        frustum_cull,
        small=small,
        leaf_node=tree.leaf_node,
        node_center=tree.node_center,
        node_radius=tree.node_radius,
        lod=lod,
        node_error=tree.node_error,
        node_lod_index_count=tree.node_lod_index_count,
    )


@njit(cache=True, nogil=True)
def _roi_kernel(node_lo, node_hi, leaf_node, leaf_ids, m, width, height):
    xmin = math.inf
    xmax = -math.inf
    ymin = math.inf
    ymax = -math.inf
    for i in range(leaf_ids.shape[0]):
        node = leaf_node[leaf_ids[i]]
        for corner in range(8):
            x = node_hi[node, 0] if corner & 1 else node_lo[node, 0]
            y = node_hi[node, 1] if corner & 2 else node_lo[node, 1]
            z = node_hi[node, 2] if corner & 4 else node_lo[node, 2]
            cx = m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3]
            cy = m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3]
            cw = m[3, 0] * x + m[3, 1] * y + m[3, 2] * z + m[3, 3]
            if cw <= 1e-12:
                # corner at or behind the eye: the projection wraps around, the box may cover anything
                return 0.0, 0.0, float(width), float(height), True
            px = (cx / cw + 1.0) * 0.5 * width
            py = (1.0 - cy / cw) * 0.5 * height
            xmin = min(xmin, px)
            xmax = max(xmax, px)
            ymin = min(ymin, py)
            ymax = max(ymax, py)
    return xmin, ymin, xmax, ymax, False


def screen_roi(tree, leaf_ids, view_proj, width: int, height: int) -> tuple[int, int, int, int]:
    """Conservative pixel rectangle ``(x, y, w, h)`` (y from the top) covering the drawn leaves.

    Projects the 8 corners of each drawn leaf's box; pads by 1 pixel and clips to the viewport;
    ``(0, 0, 0, 0)`` when nothing is drawn. When a corner lies at or behind the eye plane
    (w <= 0) the projection is not convex-preserving and the full viewport is returned; corners
    merely in front of the near plane are fine (clipping only removes pixels from the hull).
    """
    return screen_roi_arrays(tree.node_lo, tree.node_hi, tree.leaf_node, leaf_ids, view_proj, width, height)


def screen_roi_arrays(node_lo, node_hi, leaf_node, leaf_ids, view_proj, width: int, height: int):
    """``screen_roi`` on plain arrays."""
    width, height = int(width), int(height)
    leaf_ids = np.asarray(leaf_ids, dtype=np.int32)
    if leaf_ids.shape[0] == 0 or width <= 0 or height <= 0:
        return (0, 0, 0, 0)
    m = np.ascontiguousarray(view_proj, dtype=np.float64)
    x0, y0, x1, y1, full = _roi_kernel(node_lo, node_hi, leaf_node, leaf_ids, m, width, height)
    if full:
        return (0, 0, width, height)
    ix0 = max(int(math.floor(x0)) - 1, 0)
    iy0 = max(int(math.floor(y0)) - 1, 0)
    ix1 = min(int(math.ceil(x1)) + 1, width)
    iy1 = min(int(math.ceil(y1)) + 1, height)
    if ix1 <= ix0 or iy1 <= iy0:
        return (0, 0, 0, 0)
    return (ix0, iy0, ix1 - ix0, iy1 - iy0)
