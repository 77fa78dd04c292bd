"""Compositing kernel: 2D tile assembly, DB depth compositing, stereo side-by-side and anaglyph;
plus the frame knobs' kernels: unorm16 depth quantisation and the upscaling of scaled renders.

One numba kernel, :func:`composite_rows`, serves every compound: it is fed only plain arrays so the
engine can call it from the master (strategy ``"serial"``) or from each worker on its own band of
output rows (strategy ``"direct-send"``), with no Python objects crossing process boundaries.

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
* Regions (fixed per config, see :class:`CompositeTables`): region r is the eye-image rectangle
  ``region_rects[r] = (x, y, w, h)``, placed at output pixel ``(ox + x, oy + y)`` with
  ``region_offsets[r] = (ox, oy)``, written through channel mask ``region_masks[r]``
  (``out = (out & ~mask) | (c & mask)``); its tasks are
  ``region_tasks[region_task_ptr[r]:region_task_ptr[r + 1]]`` in worker order.

Semantics per region pixel: start from ``background`` at the far depth (1.0, or 65535 for uint16
depth); each task in order replaces the
pixel where its depth is STRICTLY smaller than the best so far (equal depth: the earlier task
wins); a task without depth must be alone in its region and its ROI pixels are copied verbatim.

Race freedom: regions that overlap in the output must have disjoint channel masks (checked by
:class:`CompositeTables`), and every output row is owned by exactly one caller, so any split of the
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

The kernel trusts its inputs (no bounds checks in the hot loops); :func:`composite` validates them
first, and :func:`composite_reference` is a slow pure-numpy statement of the same semantics for
tests.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numba as nb
import numpy as np
from numba import types
from numba.extending import overload

__all__ = [
    "ANAGLYPH_LEFT_MASK",
    "ANAGLYPH_RIGHT_MASK",
    "FULL_MASK",
    "CompositeTables",
    "composite",
    "composite_reference",
    "composite_rows",
    "pack_rgba",
    "quantize_depth_unorm16",
    "split_rows",
    "unpack_rgba",
    "upscale",
    "upscale_rows",
    "upscale_tables",
    "warmup",
]

DEPTH_DTYPES = ("float32", "uint16")
"""Depth layer dtypes the kernel composites (one numba specialisation each)."""
UNORM16_FAR = 65535
"""unorm16 depth of the background (the cleared far plane); geometry quantises to at most 65534."""

FULL_MASK = 0xFFFFFFFF
"""Channel mask that writes the whole RGBA pixel."""

# Kernel argument names of the region tables, in call order.
_TABLE_KEYS = ("region_rects", "region_offsets", "region_masks", "region_task_ptr", "region_tasks")

# Anaglyph masks for the usual red/cyan glasses: left eye gives R (and A), right eye G and B.
ANAGLYPH_LEFT_MASK = 0xFF0000FF
ANAGLYPH_RIGHT_MASK = 0x00FFFF00


def pack_rgba(r: int, g: int, b: int, a: int = 255) -> np.uint32:
    """Pack 8-bit channels into one RGBA8 pixel as little-endian uint32 (R in the low byte)."""
    for name, v in (("r", r), ("g", g), ("b", b), ("a", a)):
        if not 0 <= int(v) <= 255:
            raise ValueError(f"channel {name}={v} outside 0..255")
    return np.uint32(int(r) | (int(g) << 8) | (int(b) << 16) | (int(a) << 24))


def unpack_rgba(pixel: int) -> tuple[int, int, int, int]:
    """Inverse of :func:`pack_rgba`: ``(r, g, b, a)`` of one uint32 pixel."""
    p = int(pixel)
    return p & 0xFF, (p >> 8) & 0xFF, (p >> 16) & 0xFF, (p >> 24) & 0xFF


def split_rows(height: int, n: int) -> list[tuple[int, int]]:
    """Split ``[0, height)`` into ``n`` contiguous bands ``[i*height//n, (i+1)*height//n)``.

    This is the direct-send ownership rule (worker i composites band i); bands differ in size by at
    most one row and may be empty when ``n > height``.
    """
    if height < 0 or n < 1:
        raise ValueError(f"split_rows needs height >= 0 and n >= 1, got {height}, {n}")
    return [(i * height // n, (i + 1) * height // n) for i in range(n)]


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
def composite_rows(out, layers_color, layers_depth, region_rects, region_offsets, region_masks,
                   region_task_ptr, region_tasks, task_depth_slot, rois, background, row_start,
                   row_end):
    """Composite output rows ``[row_start, row_end)`` of every region into ``out`` (in place).

    Arguments are the plain arrays described in the module docstring: ``out`` (H, W) uint32,
    ``layers_color`` (T, S) uint32, ``layers_depth`` (D, S) float32 or uint16 (D may be 0), ``region_rects``
    (R, 4) int64, ``region_offsets`` (R, 2) int64, ``region_masks`` (R,) uint32,
    ``region_task_ptr`` (R + 1,) int64, ``region_tasks`` (M,) int64, ``task_depth_slot`` (T,)
    int64, ``rois`` (T, 4) int64, ``background`` uint32 pixel, and the output row range.

    Only the output rows in the range are written (and within them only region pixels and only
    the masked channels), so disjoint row ranges may run concurrently. Inputs are NOT validated
    here; use :func:`composite` unless the caller has checked them once already.
    """
    n_regions = region_rects.shape[0]
    bg = np.uint32(background)
    full_mask = np.uint32(0xFFFFFFFF)
    far = _far_depth(layers_depth)

    # Scratch sized once per call for the widest region and the most tasks per region.
    max_w = 0
    max_k = 0
    for r in range(n_regions):
        if region_rects[r, 2] > max_w:
            max_w = region_rects[r, 2]
        k = region_task_ptr[r + 1] - region_task_ptr[r]
        if k > max_k:
            max_k = k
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
                _fill(outrow[x0:x0 + rw], bg, mask, inv, full)
                continue

            t = act_t[0]
            if task_depth_slot[t] < 0:
                # Copy task: validated to be the region's only task.
                a = act_a[0]
                b = act_b[0]
                s0 = (y - rois[t, 1]) * rois[t, 2] + (rx + a - rois[t, 0])
                _fill(outrow[x0:x0 + a], bg, mask, inv, full)
                _copy(outrow[x0 + a:x0 + b], layers_color[t, s0:s0 + b - a], mask, inv, full)
                _fill(outrow[x0 + b:x0 + rw], bg, mask, inv, full)
                continue

            dst = outrow[x0:x0 + rw]
            scr = sc[:rw]
            sdr = sd[:rw]
            written = False
            for j in range(n):
                t = act_t[j]
                a = act_a[j]
                b = act_b[j]
                s0 = (y - rois[t, 1]) * rois[t, 2] + (rx + a - rois[t, 0])
                col = layers_color[t, s0:s0 + b - a]
                dep = layers_depth[task_depth_slot[t], s0:s0 + b - a]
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


# ----------------------------------------------------------------------------------------------
# unorm16 depth transfer and resolution upscaling
# ----------------------------------------------------------------------------------------------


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


@nb.njit(cache=True, nogil=True)
def _axis_table(n_dst, n_src, bilinear, i0, i1, w):
    # Destination pixel x samples the source at u = (x + 0.5) * n_src / n_dst - 0.5 (pixel centres
    # aligned, as GL's linear texture filter with clamp-to-edge), in 8.8 fixed point computed in
    # integers so that any implementation of the same rule gets the same bits. Nearest: the
    # source pixel whose span holds the destination pixel's centre.
    for x in range(n_dst):
        if bilinear:
            u = ((2 * x + 1) * n_src - n_dst) * 128 // n_dst
            u = min(max(u, 0), (n_src - 1) * 256)
            a = u >> 8
            i0[x] = a
            i1[x] = min(a + 1, n_src - 1)
            w[x] = u & 255
        else:
            a = ((2 * x + 1) * n_src) // (2 * n_dst)
            i0[x] = a
            i1[x] = a
            w[x] = 0


@nb.njit(cache=True, nogil=True)
def _horizontal(h, srow, g0, g1, i0, i1, wa4, wb4):
    # One source row filtered to the destination width, per channel c0 * (256 - w) + c1 * w, stored
    # flat (4 values a pixel) for the vertical pass. The taps are gathered as whole pixels first so
    # that the blend is a flat byte loop LLVM vectorises (a per-pixel, per-channel gather does not).
    n = i0.shape[0]
    for x in range(n):
        g0[x] = srow[i0[x]]
        g1[x] = srow[i1[x]]
    b0 = g0.view(np.uint8)
    b1 = g1.view(np.uint8)
    for i in range(h.shape[0]):
        h[i] = np.int32(b0[i]) * wa4[i] + np.int32(b1[i]) * wb4[i]


@nb.njit(cache=True, nogil=True)
def _vertical(drow8, h0, h1, wy):
    # Blend two filtered rows byte by byte: (h0 * (256 - wy) + h1 * wy + 2^15) >> 16, i.e. rounded
    # to 8 bits. A flat loop over bytes so LLVM vectorises it.
    n = drow8.shape[0]
    b = np.int32(wy)
    a = np.int32(256) - b
    r = np.int32(32768)
    for i in range(n):
        drow8[i] = np.uint8((h0[i] * a + h1[i] * b + r) >> 16)


@nb.njit(cache=True, nogil=True)
def upscale_rows(dst, src, src_rects, dst_rects, bilinear, row_start, row_end):
    """Resample rectangles of ``src`` (h, w) uint32 RGBA8 into ``dst`` (H, W), output rows ``[row_start, row_end)``.

    Rectangle e maps ``src_rects[e] = (x, y, w, h)`` onto ``dst_rects[e]`` (both (E, 4) int64),
    filtered per channel, ``bilinear`` (pixel centres aligned, edges clamped to the rectangle, so
    side-by-side eyes never bleed into each other) or nearest. Fixed-point weights: destination
    pixel x samples ``u = (x + 0.5) * w_src / w_dst - 0.5`` rounded down to 1/256 pixel, taps
    ``floor(u)`` and the next (clamped), weights in 1/256; each channel is
    ``(row0 * (256 - wy) + row1 * wy + 2^15) >> 16`` of the horizontally filtered rows
    ``c0 * (256 - wx) + c1 * wx``. Nearest takes source pixel ``floor((x + 0.5) * w_src / w_dst)``.

    Only destination rows in the range are written, and they read any source rows, so bands of
    rows may run concurrently once the whole source is complete. Inputs are not validated here
    (see :func:`upscale`). Each horizontally filtered source row is computed once per call.
    """
    for e in range(src_rects.shape[0]):
        sx = src_rects[e, 0]
        sy = src_rects[e, 1]
        sw = src_rects[e, 2]
        sh = src_rects[e, 3]
        dx = dst_rects[e, 0]
        dy = dst_rects[e, 1]
        dw = dst_rects[e, 2]
        dh = dst_rects[e, 3]
        y_lo = max(row_start, dy)
        y_hi = min(row_end, dy + dh, dst.shape[0])
        if y_lo >= y_hi or dw <= 0 or sw <= 0 or sh <= 0:
            continue
        xi0 = np.empty(dw, dtype=np.int64)
        xi1 = np.empty(dw, dtype=np.int64)
        xw = np.empty(dw, dtype=np.int64)
        _axis_table(dw, sw, bilinear, xi0, xi1, xw)
        if not bilinear:
            for oy in range(y_lo, y_hi):
                y = ((2 * (oy - dy) + 1) * sh) // (2 * dh)
                srow = src[sy + y, sx:sx + sw]
                drow = dst[oy, dx:dx + dw]
                for x in range(dw):
                    drow[x] = srow[xi0[x]]
            continue
        rows = np.empty((2, 4 * dw), dtype=np.int32)  # two filtered source rows, reused downwards
        g0 = np.empty(dw, dtype=np.uint32)
        g1 = np.empty(dw, dtype=np.uint32)
        wb4 = np.empty(4 * dw, dtype=np.int32)
        for i in range(4 * dw):
            wb4[i] = xw[i >> 2]
        wa4 = np.int32(256) - wb4
        tags = np.full(2, -1, dtype=np.int64)
        for oy in range(y_lo, y_hi):
            v = ((2 * (oy - dy) + 1) * sh - dh) * 128 // dh
            v = min(max(v, 0), (sh - 1) * 256)
            y0 = v >> 8
            y1 = min(y0 + 1, sh - 1)
            if tags[0] == y0:
                b0 = 0
            elif tags[1] == y0:
                b0 = 1
            else:
                b0 = 1 if tags[0] == y1 else 0  # keep y1 if it is already filtered
                _horizontal(rows[b0], src[sy + y0, sx:sx + sw], g0, g1, xi0, xi1, wa4, wb4)
                tags[b0] = y0
            if y1 == y0:
                b1 = b0
            elif tags[1 - b0] == y1:
                b1 = 1 - b0
            else:
                b1 = 1 - b0
                _horizontal(rows[b1], src[sy + y1, sx:sx + sw], g0, g1, xi0, xi1, wa4, wb4)
                tags[b1] = y1
            _vertical(dst[oy, dx:dx + dw].view(np.uint8), rows[b0], rows[b1], v & 255)


def upscale_tables(pairs, src_size: tuple[int, int], dst_size: tuple[int, int]) -> dict[str, np.ndarray]:
    """Validated rectangle tables for :func:`upscale_rows` from ``pairs`` of ``(src_rect, dst_rect)``.

    Sizes are (width, height). Duplicate pairs collapse to one (anaglyph eyes share one rectangle);
    every rectangle must be non-empty and inside its image, and destination rectangles must not
    overlap, so that any split of the output rows writes disjoint pixels. Returns
    ``{"upscale_src_rects": (E, 4) int64, "upscale_dst_rects": (E, 4) int64}``, read-only.
    """
    unique = list(dict.fromkeys((tuple(int(v) for v in a), tuple(int(v) for v in b)) for a, b in pairs))
    src = np.array([a for a, _ in unique], dtype=np.int64).reshape(-1, 4)
    dst = np.array([b for _, b in unique], dtype=np.int64).reshape(-1, 4)
    for name, rects, (W, H) in (("source", src, src_size), ("destination", dst, dst_size)):
        for x, y, w, h in rects:
            if w < 1 or h < 1 or x < 0 or y < 0 or x + w > W or y + h > H:
                raise ValueError(f"{name} rectangle {(x, y, w, h)} is empty or outside the {W}x{H} image")
    for i in range(len(dst)):
        for j in range(i + 1, len(dst)):
            (ax, ay, aw, ah), (bx, by, bw, bh) = dst[i], dst[j]
            if ax < bx + bw and bx < ax + aw and ay < by + bh and by < ay + ah:
                raise ValueError(f"destination rectangles {tuple(dst[i])} and {tuple(dst[j])} overlap")
    return {"upscale_src_rects": _frozen(src), "upscale_dst_rects": _frozen(dst)}


def upscale(dst: np.ndarray, src: np.ndarray, tables: dict, bilinear: bool = True,
            rows: tuple[int, int] | None = None) -> None:
    """Checked entry to :func:`upscale_rows`: ``tables`` from :func:`upscale_tables`, ``rows`` of ``dst``."""
    for name, a in (("dst", dst), ("src", src)):
        if not (isinstance(a, np.ndarray) and a.dtype == np.uint32 and a.ndim == 2 and a.flags.c_contiguous):
            raise ValueError(f"{name} must be a C-contiguous (H, W) uint32 array")
    if not dst.flags.writeable:
        raise ValueError("dst must be writeable")
    src_rects, dst_rects = tables["upscale_src_rects"], tables["upscale_dst_rects"]
    for name, rects, a in (("source", src_rects, src), ("destination", dst_rects, dst)):
        outside = (rects[:, 0] + rects[:, 2] > a.shape[1]) | (rects[:, 1] + rects[:, 3] > a.shape[0])
        if np.any(outside):
            raise ValueError(f"a {name} rectangle lies outside the {a.shape[1]}x{a.shape[0]} image")
    r0, r1 = (0, dst.shape[0]) if rows is None else (int(rows[0]), int(rows[1]))
    upscale_rows(dst, src, src_rects, dst_rects, bool(bilinear), r0, r1)


# ----------------------------------------------------------------------------------------------
# Python-side tables and validation
# ----------------------------------------------------------------------------------------------


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class CompositeTables:
    """The per-config region tables of :func:`composite_rows`, validated once.

    Fields: ``rects`` (R, 4) int64 ``(x, y, w, h)`` in eye-image coordinates, ``offsets`` (R, 2)
    int64 ``(ox, oy)`` output placement, ``masks`` (R,) uint32 channel masks, ``task_ptr`` (R + 1,)
    int64 and ``tasks`` (M,) int64 (CSR list of contributing tasks per region, in worker order),
    ``n_tasks`` (T), and optionally ``out_shape`` (H, W) to bounds-check placement.

    Construction checks that regions have non-negative sizes, task indices are in ``[0, T)``,
    placed regions lie inside ``out_shape`` (when given) and regions overlapping in the output have
    disjoint masks (which makes any row split race-free). Arrays are stored read-only. Build with
    :meth:`from_lists` for convenience.
    """

    rects: np.ndarray
    offsets: np.ndarray
    masks: np.ndarray
    task_ptr: np.ndarray
    tasks: np.ndarray
    n_tasks: int
    out_shape: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        rects = np.asarray(self.rects)
        R = rects.shape[0] if rects.ndim == 2 else -1
        if rects.ndim != 2 or rects.shape[1] != 4:
            raise ValueError(f"rects must be (R, 4), got shape {rects.shape}")
        offsets = np.asarray(self.offsets)
        if offsets.shape != (R, 2):
            raise ValueError(f"offsets must be ({R}, 2), got shape {offsets.shape}")
        masks = np.asarray(self.masks)
        if masks.shape != (R,):
            raise ValueError(f"masks must be ({R},), got shape {masks.shape}")
        if masks.size and (masks.min() < 0 or masks.max() > FULL_MASK):
            raise ValueError("masks must be uint32 values")
        ptr = np.asarray(self.task_ptr)
        tasks = np.asarray(self.tasks)
        if ptr.shape != (R + 1,) or ptr[0] != 0 or np.any(np.diff(ptr) < 0) or ptr[-1] != tasks.size:
            raise ValueError("task_ptr must be a non-decreasing (R + 1,) CSR pointer from 0 to len(tasks)")
        if tasks.ndim != 1:
            raise ValueError("tasks must be 1-D")
        n_tasks = int(self.n_tasks)
        if tasks.size and (tasks.min() < 0 or tasks.max() >= n_tasks):
            raise ValueError(f"region task indices must lie in [0, {n_tasks})")
        if np.any(rects[:, 2:] < 0):
            raise ValueError("region sizes must be >= 0")
        out_x0 = offsets[:, 0] + rects[:, 0]
        out_y0 = offsets[:, 1] + rects[:, 1]
        out_x1 = out_x0 + rects[:, 2]
        out_y1 = out_y0 + rects[:, 3]
        if self.out_shape is not None:
            H, W = (int(v) for v in self.out_shape)
            bad = (out_x0 < 0) | (out_y0 < 0) | (out_x1 > W) | (out_y1 > H)
            nonempty = (rects[:, 2] > 0) & (rects[:, 3] > 0)
            if np.any(bad & nonempty):
                r = int(np.flatnonzero(bad & nonempty)[0])
                raise ValueError(f"region {r} placed at x {out_x0[r]}..{out_x1[r]}, "
                                 f"y {out_y0[r]}..{out_y1[r]} outside the {W}x{H} output")
            object.__setattr__(self, "out_shape", (H, W))
        # Overlapping placed regions must not share channels: otherwise the result would depend on
        # region order and concurrent row owners would race on the same bytes.
        ov = ((out_x0[:, None] < out_x1[None, :]) & (out_x0[None, :] < out_x1[:, None])
              & (out_y0[:, None] < out_y1[None, :]) & (out_y0[None, :] < out_y1[:, None]))
        np.fill_diagonal(ov, False)
        shared = (masks.astype(np.uint64)[:, None] & masks.astype(np.uint64)[None, :]) != 0
        if np.any(ov & shared):
            i, j = (int(v) for v in np.argwhere(ov & shared)[0])
            raise ValueError(f"regions {i} and {j} overlap in the output with intersecting masks")
        object.__setattr__(self, "rects", _frozen(rects.astype(np.int64)))
        object.__setattr__(self, "offsets", _frozen(offsets.astype(np.int64)))
        object.__setattr__(self, "masks", _frozen(masks.astype(np.uint32)))
        object.__setattr__(self, "task_ptr", _frozen(ptr.astype(np.int64)))
        object.__setattr__(self, "tasks", _frozen(tasks.astype(np.int64)))
        object.__setattr__(self, "n_tasks", n_tasks)

    @classmethod
    def from_lists(
        cls,
        rects: Sequence[Sequence[int]],
        tasks: Sequence[Sequence[int]],
        offsets: Sequence[Sequence[int]] | None = None,
        masks: Sequence[int] | None = None,
        *,
        n_tasks: int | None = None,
        out_shape: tuple[int, int] | None = None,
        task_depth_slot: Sequence[int] | None = None,
    ) -> "CompositeTables":
        """Build tables from per-region lists: ``rects[r] = (x, y, w, h)``, ``tasks[r]`` = task
        indices in worker order, ``offsets[r] = (ox, oy)`` (default (0, 0)), ``masks[r]`` (default
        :data:`FULL_MASK`).

        ``n_tasks`` defaults to ``max task + 1``. When ``task_depth_slot`` is given, the
        no-depth rule is checked too (see :meth:`check_depth_rule`).
        """
        R = len(rects)
        if len(tasks) != R:
            raise ValueError(f"{R} rects but {len(tasks)} task lists")
        offsets = [(0, 0)] * R if offsets is None else offsets
        masks = [FULL_MASK] * R if masks is None else masks
        ptr = np.zeros(R + 1, dtype=np.int64)
        ptr[1:] = np.cumsum([len(t) for t in tasks])
        flat = np.array([int(t) for ts in tasks for t in ts], dtype=np.int64)
        if n_tasks is None:
            n_tasks = int(flat.max()) + 1 if flat.size else 0
        tables = cls(
            rects=np.array(rects, dtype=np.int64).reshape(R, 4),
            offsets=np.array(offsets, dtype=np.int64).reshape(R, 2),
            masks=np.array([int(m) for m in masks], dtype=np.uint64).reshape(R),
            task_ptr=ptr,
            tasks=flat,
            n_tasks=n_tasks,
            out_shape=out_shape,
        )
        if task_depth_slot is not None:
            tables.check_depth_rule(task_depth_slot)
        return tables

    def __reduce__(self):
        # Rebuild through the constructor so an unpickled copy (e.g. sent to a spawned worker) is
        # validated and read-only again: writable arrays would be a different numba signature and
        # cost the worker a fresh compile instead of a cache load.
        return (type(self), (np.array(self.rects), np.array(self.offsets), np.array(self.masks),
                             np.array(self.task_ptr), np.array(self.tasks), self.n_tasks, self.out_shape))

    def kernel_arrays(self) -> dict[str, np.ndarray]:
        """The tables under :func:`composite_rows`'s argument names (``region_rects``,
        ``region_offsets``, ``region_masks``, ``region_task_ptr``, ``region_tasks``)."""
        return dict(zip(_TABLE_KEYS, (self.rects, self.offsets, self.masks, self.task_ptr, self.tasks)))

    @property
    def n_regions(self) -> int:
        """Number of regions R."""
        return int(self.rects.shape[0])

    def region_task_list(self, r: int) -> np.ndarray:
        """Tasks contributing to region ``r``, in compositing order."""
        return self.tasks[self.task_ptr[r]:self.task_ptr[r + 1]]

    def check_depth_rule(self, task_depth_slot: Sequence[int] | np.ndarray) -> None:
        """Raise ValueError unless every task without depth (slot -1) is the only task of each
        region it appears in, and ``task_depth_slot`` has one entry per task."""
        slots = np.asarray(task_depth_slot)
        if slots.shape != (self.n_tasks,):
            raise ValueError(f"task_depth_slot must have shape ({self.n_tasks},), got {slots.shape}")
        if self.tasks.size == 0:
            return
        counts = np.diff(self.task_ptr)
        region_of = np.repeat(np.arange(self.n_regions), counts)
        bad = (slots[self.tasks] < 0) & (counts[region_of] > 1)
        if np.any(bad):
            k = int(np.flatnonzero(bad)[0])
            raise ValueError(f"task {int(self.tasks[k])} has no depth but shares region {int(region_of[k])} "
                             "with other tasks")


def _check_inputs(tables: CompositeTables, out, layers_color, layers_depth, task_depth_slot, rois):
    if not (isinstance(out, np.ndarray) and out.dtype == np.uint32 and out.ndim == 2
            and out.flags.c_contiguous and out.flags.writeable):
        raise ValueError("out must be a writeable C-contiguous (H, W) uint32 array")
    if tables.out_shape is not None and out.shape != tables.out_shape:
        raise ValueError(f"out has shape {out.shape}, tables were built for {tables.out_shape}")
    if tables.out_shape is None and tables.n_regions:
        H, W = out.shape
        x0 = tables.offsets[:, 0] + tables.rects[:, 0]
        y0 = tables.offsets[:, 1] + tables.rects[:, 1]
        nonempty = (tables.rects[:, 2] > 0) & (tables.rects[:, 3] > 0)
        bad = (x0 < 0) | (y0 < 0) | (x0 + tables.rects[:, 2] > W) | (y0 + tables.rects[:, 3] > H)
        if np.any(bad & nonempty):
            raise ValueError(f"a region is placed outside the {W}x{H} output")
    T = tables.n_tasks
    if not (isinstance(layers_color, np.ndarray) and layers_color.dtype == np.uint32
            and layers_color.ndim == 2 and layers_color.flags.c_contiguous and layers_color.shape[0] == T):
        raise ValueError(f"layers_color must be a C-contiguous ({T}, S) uint32 array")
    if not (isinstance(layers_depth, np.ndarray) and layers_depth.dtype.name in DEPTH_DTYPES
            and layers_depth.ndim == 2 and layers_depth.flags.c_contiguous):
        raise ValueError("layers_depth must be a C-contiguous (D, S) float32 or uint16 array")
    if task_depth_slot.shape != (T,):
        raise ValueError(f"task_depth_slot must have shape ({T},)")
    D = layers_depth.shape[0]
    if T and (task_depth_slot.min() < -1 or task_depth_slot.max() >= D):
        raise ValueError(f"task depth slots must lie in [-1, {D})")
    if rois.shape != (T, 4):
        raise ValueError(f"rois must have shape ({T}, 4)")
    if T:
        if np.any(rois[:, 2:] < 0):
            raise ValueError("ROI sizes must be >= 0")
        area = rois[:, 2] * rois[:, 3]
        if np.any(area > layers_color.shape[1]):
            raise ValueError(f"a ROI holds more pixels than a colour slot ({layers_color.shape[1]})")
        has_depth = task_depth_slot >= 0
        if np.any(has_depth & (area > layers_depth.shape[1])):
            raise ValueError(f"a ROI holds more pixels than a depth slot ({layers_depth.shape[1]})")
    tables.check_depth_rule(task_depth_slot)


def composite(
    tables: CompositeTables,
    out: np.ndarray,
    layers_color: np.ndarray,
    layers_depth: np.ndarray | None,
    task_depth_slot,
    rois,
    background: int = 0,
    rows: tuple[int, int] | None = None,
    *,
    check: bool = True,
) -> None:
    """Composite output rows ``rows = (r0, r1)`` (default: all) of ``out`` in place.

    Coerces the per-frame ``task_depth_slot`` and ``rois`` to int64, validates every input against
    ``tables`` (shapes, dtypes, slot and ROI sizes, the no-depth rule, output placement) unless
    ``check=False``, and calls :func:`composite_rows`. ``layers_depth=None`` means no depth slots.
    Releases the GIL inside the kernel, so threads may share one frame by row bands.
    """
    if layers_depth is None:
        layers_depth = np.zeros((0, 1), dtype=np.float32)
    task_depth_slot = np.ascontiguousarray(task_depth_slot, dtype=np.int64)
    rois = np.ascontiguousarray(rois, dtype=np.int64).reshape(-1, 4)
    if check:
        _check_inputs(tables, out, layers_color, layers_depth, task_depth_slot, rois)
    r0, r1 = (0, out.shape[0]) if rows is None else (int(rows[0]), int(rows[1]))
    composite_rows(out, layers_color, layers_depth, tables.rects, tables.offsets, tables.masks,
                   tables.task_ptr, tables.tasks, task_depth_slot, rois, np.uint32(background), r0, r1)


def warmup(tables=None, *, readonly_layers: bool = False, depth_dtype: str = "float32") -> None:
    """Compile, or load from numba's on-disk cache, the kernel specialisation a caller will use,
    so its first real frame does not pay for it (importing the module loads nothing: numba looks
    up the cache on the first call with each new argument type signature).

    ``tables`` is a :class:`CompositeTables` (default: the read-only arrays :func:`composite`
    passes) or a mapping with the keys ``region_rects``, ``region_offsets``, ``region_masks``,
    ``region_task_ptr``, ``region_tasks`` (and optionally ``task_depth_slot``) holding the very
    arrays the caller will pass to :func:`composite_rows`; numba specialises on dtype, layout and
    writeability, so warming up with the caller's own arrays is what guarantees a hit.
    ``readonly_layers`` selects read-only ``layers_color``/``layers_depth`` views instead of
    writable ones (call twice for both), ``depth_dtype`` the depth layers' dtype (``"float32"`` or
    ``"uint16"``, another specialisation). The call composites an empty row range, so nothing is
    written. About 2 s the first time on a machine, a fraction of a second from the cache after.
    """
    if tables is None:
        tables = CompositeTables.from_lists([(0, 0, 1, 1)], [[0]], out_shape=(1, 1))
    if isinstance(tables, CompositeTables):
        arrays = [tables.rects, tables.offsets, tables.masks, tables.task_ptr, tables.tasks]
        slots = np.zeros(tables.n_tasks, dtype=np.int64)
    else:
        arrays = [tables[k] for k in _TABLE_KEYS]
        slots = tables["task_depth_slot"] if "task_depth_slot" in tables else None
        if slots is None:
            slots = np.zeros(int(arrays[4].max()) + 1 if len(arrays[4]) else 0, dtype=np.int64)
    T = len(slots)
    rois = np.zeros((T, 4), dtype=np.int64)
    color = np.zeros((T, 1), dtype=np.uint32)
    depth = np.zeros((max(T, 1), 1), dtype=np.dtype(depth_dtype))
    if readonly_layers:
        color.setflags(write=False)
        depth.setflags(write=False)
    composite_rows(np.zeros((1, 1), dtype=np.uint32), color, depth, *arrays, slots, rois,
                   np.uint32(0), 0, 0)


# ----------------------------------------------------------------------------------------------
# Reference
# ----------------------------------------------------------------------------------------------


def composite_reference(out, layers_color, layers_depth, region_rects, region_offsets, region_masks,
                        region_task_ptr, region_tasks, task_depth_slot, rois, background, row_start,
                        row_end) -> None:
    """Pure-numpy statement of :func:`composite_rows` (same arguments, same in-place result).

    Slow and straightforward: each region is composited as a whole image with ``np.where`` and
    then the requested rows are written through the mask. For tests only.
    """
    bg = np.uint32(background)
    far = UNORM16_FAR if layers_depth.dtype == np.uint16 else 1.0
    for r in range(len(region_rects)):
        x, y, w, h = (int(v) for v in region_rects[r])
        ox, oy = (int(v) for v in region_offsets[r])
        m = np.uint32(region_masks[r])
        col = np.full((h, w), bg, dtype=np.uint32)
        dep = np.full((h, w), far, dtype=layers_depth.dtype)
        for t in region_tasks[region_task_ptr[r]:region_task_ptr[r + 1]]:
            tx, ty, tw, th = (int(v) for v in rois[t])
            x0, x1 = max(x, tx), min(x + w, tx + tw)
            y0, y1 = max(y, ty), min(y + h, ty + th)
            if tw == 0 or th == 0 or x0 >= x1 or y0 >= y1:
                continue
            src = layers_color[t, :tw * th].reshape(th, tw)[y0 - ty:y1 - ty, x0 - tx:x1 - tx]
            dst = (slice(y0 - y, y1 - y), slice(x0 - x, x1 - x))
            slot = int(task_depth_slot[t])
            if slot < 0:
                col[dst] = src
                continue
            sdep = layers_depth[slot, :tw * th].reshape(th, tw)[y0 - ty:y1 - ty, x0 - tx:x1 - tx]
            take = sdep < dep[dst]
            col[dst] = np.where(take, src, col[dst])
            dep[dst] = np.where(take, sdep, dep[dst])
        a = max(int(row_start), oy + y)
        b = min(int(row_end), oy + y + h, out.shape[0])
        if a >= b or w == 0:
            continue
        target = out[a:b, ox + x:ox + x + w]
        target[...] = (target & ~m) | (col[a - oy - y:b - oy - y] & m)
