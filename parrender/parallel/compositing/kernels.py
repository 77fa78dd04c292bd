"""The compositing kernels (2D tile assembly, DB depth compositing, stereo side-by-side and
anaglyph; pixel-lattice interleaving and sub-pixel averaging) and the unorm16 depth quantisation DB
workers run before them.

Regions whose tasks are all unstrided and of one sample group run :func:`composite_rows`; regions
of pixel or subpixel compounds run :func:`composite_lattice_rows` (see its docstring for what it
adds); ``tables.CompositeTables`` splits a frame's regions between the two.

One numba kernel, :func:`composite_rows`, serves every compound and every compositing strategy: it
is fed only plain arrays and writes only the output rows it is given, so the master and each
worker can run it on their own bands of rows (``tables.FrameComposite.run``).

Data model
----------
* ``out`` (H, W) uint32: RGBA8 pixels viewed as little-endian uint32 (R in the low byte), rows
  top-down.
* ``layers_color`` (T, S) uint32 and ``layers_depth`` (D, S) float32 or uint16: one colour slot per
  task and one depth slot per depth-compositing task (``task_depth_slot[t]``, -1 = no depth).
  float32 depth lies in [0, 1]; uint16 depth is the same quantised to unorm16
  (:func:`quantize_depth_unorm16`: 65535 means background, geometry is at most 65534). A task's pixels
  are PACKED for its ROI ``rois[t] = (x, y, w, h)`` (eye-image coordinates, top-down): eye pixel
  (x, y) lives at ``(y - roi_y) * roi_w + (x - roi_x)``. Outside its ROI a task contributes nothing.
* Regions (per frame's shares, see ``tables.CompositeTables``): region r is the eye-image rectangle
  ``region_rects[r] = (x, y, w, h)``, placed at output pixel ``(ox + x, oy + y)`` with
  ``region_offsets[r] = (ox, oy)``, written through channel mask ``region_masks[r]``
  (``out = (out & ~mask) | (c & mask)``); its tasks are
  ``region_tasks[region_task_ptr[r]:region_task_ptr[r + 1]]`` in worker order.

Semantics per region pixel: start from ``background`` at the far depth (1.0, or 65535 for uint16
depth); each task in order replaces the
pixel where its depth is STRICTLY smaller than the best so far (equal depth: the earlier task
wins); a task without depth must be alone in its region and its ROI pixels are copied verbatim.

Race freedom: regions that overlap in the output must have disjoint channel masks (checked by
``tables.CompositeTables``), and every output row is owned by exactly one caller, so any split of the
rows between processes or threads writes disjoint bytes.

Performance
-----------
Work is done region by region, row by row: the row's running best colour/depth live in two scratch
arrays of the widest region's width (a 1920-pixel row is 15 KiB, L1/L2 resident) while the layers
stream through exactly once. The first layer that covers the whole row initialises the scratch
without a separate background fill, and the last full-row layer writes straight to ``out``, so two
full-frame layers cost one scratch pass and one output pass. The compare/select loops are written
branch-free so LLVM vectorises them. The kernel is ``cache=True`` (spawned workers load machine code
instead of recompiling) and ``nogil=True`` (callers may split rows across threads).

The kernel trusts its inputs (no bounds checks in the hot loops); ``tables.composite`` validates
them first, and ``reference.composite_reference`` is a slow pure-numpy statement of the same
semantics for tests.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numba import types
from numba.extending import overload

from parrender.decomp.share import FULL_MASK
from parrender.parallel.pixels import UNORM16_FAR

# ----------------------------------------------------------------------------------------------
# numba kernel
# ----------------------------------------------------------------------------------------------


# The helpers below take pre-sliced 1-D views and index them only with a range() counter from 0:
# numba then drops its negative-index wraparound code, which otherwise turns every load into a
# masked gather and blocks contiguous vector loads/stores. Every operand is loaded into a local
# and every select is bound to a local before the store: numba lowers ``a[i] = x if c else y`` (or
# a load inside one arm) as a branch around separate stores/loads, and that loop does not vectorise
# (measured 5-8x slower in L1).


def _far_depth(layers_depth):
    """The background depth of a depth-layer array's dtype (numba-only; see the overload)."""
    raise NotImplementedError("only callable from numba-compiled code")


@overload(_far_depth)
def _far_depth_impl(layers_depth):
    # Resolved at compile time per specialisation, so the hot loops compare against a constant of
    # the layers' own type (no float/int conversions inside them).
    if isinstance(layers_depth.dtype, types.Float):
        return lambda layers_depth: np.float32(1.0)
    return lambda layers_depth: np.uint16(UNORM16_FAR)


@nb.njit(cache=True, nogil=True)
def _fill(dst, value, mask, inv, full):
    n = dst.shape[0]
    if full:
        for i in range(n):
            dst[i] = value
    else:
        v = value & mask
        for i in range(n):
            dst[i] = (dst[i] & inv) | v


@nb.njit(cache=True, nogil=True)
def _copy(dst, src, mask, inv, full):
    n = dst.shape[0]
    if full:
        for i in range(n):
            dst[i] = src[i]
    else:
        for i in range(n):
            dst[i] = (dst[i] & inv) | (src[i] & mask)


@nb.njit(cache=True, nogil=True)
def _first_direct(dst, col, dep, bg, one, mask, inv, full):
    # The only layer of the row covers it all: compare against the implicit background depth
    # ``one`` (the far plane) and write the output directly, with no scratch traffic at all.
    n = dst.shape[0]
    if full:
        for i in range(n):
            c = col[i]
            c = c if dep[i] < one else bg
            dst[i] = c
    else:
        for i in range(n):
            c = col[i]
            o = dst[i]
            c = c if dep[i] < one else bg
            dst[i] = (o & inv) | (c & mask)


@nb.njit(cache=True, nogil=True)
def _first_scratch(sc, sd, col, dep, bg, one):
    # Fuses the background fill with the first full-row layer: one pass over the scratch instead
    # of two.
    n = sc.shape[0]
    for i in range(n):
        d = dep[i]
        c = col[i]
        take = d < one
        c = c if take else bg
        d = d if take else one
        sc[i] = c
        sd[i] = d


@nb.njit(cache=True, nogil=True)
def _update(sc, sd, col, dep):
    n = sc.shape[0]
    for i in range(n):
        d = dep[i]
        s = sd[i]
        c = col[i]
        o = sc[i]
        take = d < s
        s = d if take else s
        o = c if take else o
        sd[i] = s
        sc[i] = o


@nb.njit(cache=True, nogil=True)
def _last_direct(dst, sc, sd, col, dep, mask, inv, full):
    # The last layer covers the whole row: select against the scratch and store the result in the
    # output, saving the scratch write-back and its re-read.
    n = dst.shape[0]
    if full:
        for i in range(n):
            c = col[i]
            o = sc[i]
            c = c if dep[i] < sd[i] else o
            dst[i] = c
    else:
        for i in range(n):
            c = col[i]
            o = sc[i]
            p = dst[i]
            c = c if dep[i] < sd[i] else o
            dst[i] = (p & inv) | (c & mask)


@nb.njit(cache=True, nogil=True)
def composite_rows(
    out,
    layers_color,
    layers_depth,
    region_rects,
    region_offsets,
    region_masks,
    region_task_ptr,
    region_tasks,
    task_depth_slot,
    rois,
    background,
    row_start,
    row_end,
):
    """Composite output rows ``[row_start, row_end)`` of every region into ``out`` (in place).

    Arguments are the plain arrays described in the module docstring: ``out`` (H, W) uint32,
    ``layers_color`` (T, S) uint32, ``layers_depth`` (D, S) float32 or uint16 (D may be 0), ``region_rects``
    (R, 4) int64, ``region_offsets`` (R, 2) int64, ``region_masks`` (R,) uint32,
    ``region_task_ptr`` (R + 1,) int64, ``region_tasks`` (M,) int64, ``task_depth_slot`` (T,)
    int64, ``rois`` (T, 4) int64, ``background`` uint32 pixel, and the output row range.

    Only the output rows in the range are written (and within them only region pixels and only
    the masked channels), so disjoint row ranges may run concurrently. Inputs are NOT validated
    here; use ``tables.composite`` unless the caller has checked them once already.
    """
    n_regions = region_rects.shape[0]
    bg = np.uint32(background)
    full_mask = np.uint32(FULL_MASK)
    far = _far_depth(layers_depth)

    # Scratch sized once per call for the widest region and the most tasks per region.
    max_w = 0
    max_k = 0
    for r in range(n_regions):
        max_w = max(max_w, region_rects[r, 2])
        k = region_task_ptr[r + 1] - region_task_ptr[r]
        max_k = max(max_k, k)
    sc = np.empty(max_w, dtype=np.uint32)
    sd = np.empty(max_w, dtype=layers_depth.dtype)
    act_t = np.empty(max_k, dtype=np.int64)
    act_a = np.empty(max_k, dtype=np.int64)
    act_b = np.empty(max_k, dtype=np.int64)

    r0 = max(row_start, 0)
    r1 = min(row_end, out.shape[0])

    for r in range(n_regions):
        rx = region_rects[r, 0]
        ry = region_rects[r, 1]
        rw = region_rects[r, 2]
        rh = region_rects[r, 3]
        ox = region_offsets[r, 0]
        oy = region_offsets[r, 1]
        mask = np.uint32(region_masks[r])
        inv = full_mask ^ mask
        full = mask == full_mask
        y_lo = max(r0, oy + ry)
        y_hi = min(r1, oy + ry + rh)
        if rw <= 0 or y_lo >= y_hi:
            continue
        k0 = region_task_ptr[r]
        k1 = region_task_ptr[r + 1]
        x0 = ox + rx  # output column of the region's first pixel

        for orow in range(y_lo, y_hi):
            y = orow - oy
            outrow = out[orow]

            # Tasks whose ROI meets this row of the region, with their span [a, b) relative to rx.
            n = 0
            for k in range(k0, k1):
                t = region_tasks[k]
                tx = rois[t, 0]
                ty = rois[t, 1]
                tw = rois[t, 2]
                th = rois[t, 3]
                if tw <= 0 or th <= 0 or y < ty or y >= ty + th:
                    continue
                a = max(rx, tx)
                b = min(rx + rw, tx + tw)
                if a >= b:
                    continue
                act_t[n] = t
                act_a[n] = a - rx
                act_b[n] = b - rx
                n += 1

            if n == 0:
                _fill(outrow[x0 : x0 + rw], bg, mask, inv, full)
                continue

            t = act_t[0]
            if task_depth_slot[t] < 0:
                # Copy task: validated to be the region's only task.
                a = act_a[0]
                b = act_b[0]
                s0 = (y - rois[t, 1]) * rois[t, 2] + (rx + a - rois[t, 0])
                _fill(outrow[x0 : x0 + a], bg, mask, inv, full)
                _copy(outrow[x0 + a : x0 + b], layers_color[t, s0 : s0 + b - a], mask, inv, full)
                _fill(outrow[x0 + b : x0 + rw], bg, mask, inv, full)
                continue

            dst = outrow[x0 : x0 + rw]
            scr = sc[:rw]
            sdr = sd[:rw]
            written = False
            for j in range(n):
                t = act_t[j]
                a = act_a[j]
                b = act_b[j]
                s0 = (y - rois[t, 1]) * rois[t, 2] + (rx + a - rois[t, 0])
                col = layers_color[t, s0 : s0 + b - a]
                dep = layers_depth[task_depth_slot[t], s0 : s0 + b - a]
                covers = a == 0 and b == rw
                last = j == n - 1
                if j == 0:
                    if covers:
                        if last:
                            _first_direct(dst, col, dep, bg, far, mask, inv, full)
                            written = True
                        else:
                            _first_scratch(scr, sdr, col, dep, bg, far)
                        continue
                    scr[:] = bg
                    sdr[:] = far
                if last and covers:
                    _last_direct(dst, scr, sdr, col, dep, mask, inv, full)
                    written = True
                else:
                    _update(sc[a:b], sd[a:b], col, dep)
            if not written:
                _copy(dst, scr, mask, inv, full)


AVERAGE_MAX_GROUPS = 256
"""Most sample groups one pixel averages: their 8-bit channel sums must fit 16 bits (256 * 255)."""


@nb.njit(cache=True, nogil=True, inline="always")
def _spread(c):
    # RGBA8 in a uint32 to four 16-bit lanes of a uint64: up to 256 pixels add without carries
    c = np.uint64(c)
    return (
        (c & np.uint64(0xFF))
        | ((c & np.uint64(0xFF00)) << np.uint64(8))
        | ((c & np.uint64(0xFF0000)) << np.uint64(16))
        | ((c & np.uint64(0xFF000000)) << np.uint64(24))
    )


@nb.njit(cache=True, nogil=True)
def composite_lattice_rows(
    out,
    layers_color,
    layers_depth,
    region_rects,
    region_offsets,
    region_masks,
    region_task_ptr,
    region_tasks,
    region_groups,
    region_group_count,
    task_lattice,
    task_depth_slot,
    rois,
    background,
    row_start,
    row_end,
):
    """Composite output rows ``[row_start, row_end)`` of pixel-lattice and sample-group regions.

    As :func:`composite_rows`, plus: ``task_lattice`` (T, 4) int64 ``(sx, sy, px, py)``: task t owns
    the eye pixels with ``x = px (mod sx)`` and ``y = py (mod sy)`` of the regions it is listed in,
    and its slot is its compact image: its ROI ``rois[t]`` counts lattice columns and rows (lattice
    column ``i`` is eye column ``px + i * sx``). ``region_groups`` (M,) int64 is each region task's
    sample group, numbered ``0 .. region_group_count[r] - 1`` within its region.

    Per pixel: within each group, the tasks whose lattice holds it composite as in
    :func:`composite_rows` (background at the far depth, nearest strictly wins, a task without depth
    is copied: validated to share no pixel with its group); a group none of whose tasks' lattices
    holds the pixel does not count. The pixel is the mean of the ``n`` counted groups, per 8-bit
    channel ``(sum + n // 2) // n`` (the rounding, half up, of ``CompositeOp.AVERAGE``), so one
    group is copied exactly; no group at all gives the background.
    """
    n_regions = region_rects.shape[0]
    bg = np.uint32(background)
    full_mask = np.uint32(FULL_MASK)
    far = _far_depth(layers_depth)
    max_w = 1
    max_g = 1
    for r in range(n_regions):
        max_w = max(max_w, region_rects[r, 2])
        max_g = max(max_g, region_group_count[r])
    gc = np.empty(max_w, dtype=np.uint32)
    gd = np.empty(max_w, dtype=layers_depth.dtype)
    own = np.empty(max_w, dtype=np.uint8)
    sums = np.empty(max_w, dtype=np.uint64)
    counts = np.empty(max_w, dtype=np.int64)
    # exact reciprocals: floor(x * ceil(2^32 / n) / 2^32) == x // n for x < 2^17, n <= 256
    recip = np.zeros(max_g + 1, dtype=np.uint64)
    for n in range(1, max_g + 1):
        recip[n] = np.uint64((2**32 + n - 1) // n)
    lane = np.uint64(0xFFFF)
    r0 = max(row_start, 0)
    r1 = min(row_end, out.shape[0])
    for r in range(n_regions):
        rx = region_rects[r, 0]
        ry = region_rects[r, 1]
        rw = region_rects[r, 2]
        rh = region_rects[r, 3]
        ox = region_offsets[r, 0]
        oy = region_offsets[r, 1]
        mask = np.uint32(region_masks[r])
        inv = full_mask ^ mask
        full = mask == full_mask
        n_groups = region_group_count[r]
        y_lo = max(r0, oy + ry)
        y_hi = min(r1, oy + ry + rh)
        if rw <= 0 or y_lo >= y_hi:
            continue
        k0 = region_task_ptr[r]
        k1 = region_task_ptr[r + 1]
        x0 = ox + rx
        # no task of a one-group region has depth: its lattices are disjoint, scatter straight to the output
        scatter = n_groups == 1
        for k in range(k0, k1):
            if task_depth_slot[region_tasks[k]] >= 0:
                scatter = False
        for orow in range(y_lo, y_hi):
            y = orow - oy
            dst = out[orow, x0 : x0 + rw]
            if scatter:
                _fill(dst, bg, mask, inv, full)
                for k in range(k0, k1):
                    t = region_tasks[k]
                    sx = task_lattice[t, 0]
                    sy = task_lattice[t, 1]
                    px = task_lattice[t, 2]
                    py = task_lattice[t, 3]
                    if (y - py) % sy != 0:
                        continue
                    j = (y - py) // sy
                    tx = rois[t, 0]
                    ty = rois[t, 1]
                    tw = rois[t, 2]
                    th = rois[t, 3]
                    if tw <= 0 or th <= 0 or j < ty or j >= ty + th:
                        continue
                    a = max(-((px - rx) // sx), tx)
                    b = min(-((px - rx - rw) // sx), tx + tw)
                    if a >= b:
                        continue
                    s0 = (j - ty) * tw + (a - tx)
                    c0 = px + a * sx - rx
                    col = layers_color[t, s0 : s0 + b - a]
                    if full:
                        for n in range(b - a):
                            dst[c0 + n * sx] = col[n]
                    else:
                        for n in range(b - a):
                            c = c0 + n * sx
                            dst[c] = (dst[c] & inv) | (col[n] & mask)
                continue
            if n_groups > 1:
                for i in range(rw):
                    sums[i] = 0
                    counts[i] = 0
            for g in range(n_groups):
                # a group of one whole-pixel task without depth: add its row (background off its ROI) directly
                only = -1
                members = 0
                for k in range(k0, k1):
                    if region_groups[k] == g:
                        members += 1
                        only = region_tasks[k]
                if (
                    n_groups > 1
                    and members == 1
                    and task_lattice[only, 0] == 1
                    and task_lattice[only, 1] == 1
                    and task_depth_slot[only] < 0
                ):
                    t = only
                    tx = rois[t, 0]
                    ty = rois[t, 1]
                    tw = rois[t, 2]
                    th = rois[t, 3]
                    a = rw
                    b = rw
                    if tw > 0 and th > 0 and ty <= y < ty + th:
                        a = min(max(tx - rx, 0), rw)
                        b = max(min(tx + tw - rx, rw), a)
                    spread_bg = _spread(bg)
                    for i in range(a):
                        sums[i] += spread_bg
                    for i in range(b, rw):
                        sums[i] += spread_bg
                    if a < b:
                        s0 = (y - ty) * tw + (rx + a - tx)
                        col = layers_color[t, s0 : s0 + b - a]
                        seg = sums[a:b]
                        for n in range(b - a):
                            seg[n] += _spread(col[n])
                    for i in range(rw):
                        counts[i] += 1
                    continue
                for i in range(rw):
                    gc[i] = bg
                    gd[i] = far
                if n_groups > 1:
                    for i in range(rw):
                        own[i] = 0
                owned = False
                for k in range(k0, k1):
                    if region_groups[k] != g:
                        continue
                    t = region_tasks[k]
                    sx = task_lattice[t, 0]
                    sy = task_lattice[t, 1]
                    px = task_lattice[t, 2]
                    py = task_lattice[t, 3]
                    if (y - py) % sy != 0:
                        continue
                    j = (y - py) // sy
                    ia = -((px - rx) // sx)
                    ib = -((px - rx - rw) // sx)
                    if ia >= ib:
                        continue
                    owned = True
                    if n_groups > 1:
                        for i in range(ia, ib):
                            own[px + i * sx - rx] = 1
                    tx = rois[t, 0]
                    ty = rois[t, 1]
                    tw = rois[t, 2]
                    th = rois[t, 3]
                    if tw <= 0 or th <= 0 or j < ty or j >= ty + th:
                        continue
                    a = max(ia, tx)
                    b = min(ib, tx + tw)
                    if a >= b:
                        continue
                    s0 = (j - ty) * tw + (a - tx)
                    c0 = px + a * sx - rx
                    col = layers_color[t, s0 : s0 + b - a]
                    slot = task_depth_slot[t]
                    if slot < 0:
                        for n in range(b - a):
                            gc[c0 + n * sx] = col[n]
                    else:
                        dep = layers_depth[slot, s0 : s0 + b - a]
                        for n in range(b - a):
                            c = c0 + n * sx
                            d = dep[n]
                            if d < gd[c]:
                                gd[c] = d
                                gc[c] = col[n]
                if n_groups == 1:
                    break
                if owned:
                    for i in range(rw):
                        o = np.int64(own[i])
                        sums[i] += _spread(gc[i]) * np.uint64(o)
                        counts[i] += o
            if n_groups == 1:
                # one group: its pixels as they are (a pixel on no lattice kept the background)
                if full:
                    for i in range(rw):
                        dst[i] = gc[i]
                else:
                    for i in range(rw):
                        dst[i] = (dst[i] & inv) | (gc[i] & mask)
                continue
            for i in range(rw):
                n = counts[i]
                v = bg
                if n > 0:
                    m = recip[n]
                    half = np.uint64(n // 2)
                    s = sums[i]
                    red = (((s & lane) + half) * m) >> np.uint64(32)
                    green = ((((s >> np.uint64(16)) & lane) + half) * m) >> np.uint64(32)
                    blue = ((((s >> np.uint64(32)) & lane) + half) * m) >> np.uint64(32)
                    alpha = ((((s >> np.uint64(48)) & lane) + half) * m) >> np.uint64(32)
                    v = np.uint32(
                        red | (green << np.uint64(8)) | (blue << np.uint64(16)) | (alpha << np.uint64(24))
                    )
                dst[i] = (dst[i] & inv) | (v & mask)


@nb.njit(cache=True, nogil=True)
def quantize_depth_unorm16(src, dst):
    """Quantise float32 depth ``src`` (in [0, 1]) into uint16 ``dst`` of the same length, in place.

    ``q = floor(d * 65535 + 0.5)`` clamped to [0, 65534] for ``d < 1`` and 65535 (the background
    value :data:`UNORM16_FAR`) for ``d >= 1``. The clamp is the point of doing this here instead of
    letting GL convert (``read_into(dtype='u2')``): geometry within half a step of the far plane
    would round to 65535 there and vanish as background in compositing. The order of depths is
    kept (ties can appear where float32 depths differ by less than a step: compositing then keeps
    the earlier task, as for equal float depths). One branch-free pass that LLVM vectorises.
    """
    n = src.shape[0]
    scale = np.float32(65535.0)
    half = np.float32(0.5)
    zero = np.float32(0.0)
    top = np.float32(UNORM16_FAR - 1)
    far = np.float32(UNORM16_FAR)
    one = np.float32(1.0)
    for i in range(n):
        d = src[i]
        q = d * scale + half
        q = max(q, zero)
        q = min(q, top)
        q = q if d < one else far
        dst[i] = np.uint16(q)
