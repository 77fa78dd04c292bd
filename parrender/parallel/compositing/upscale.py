"""Upscaling of a scaled render (``resolution_scale`` < 1) to the output size: bilinear or nearest,
per eye rectangle, in fixed point so any implementation of the same rule gets the same bits."""

from __future__ import annotations

import numba as nb
import numpy as np

from parrender.parallel.compositing.tables import frozen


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
                srow = src[sy + y, sx : sx + sw]
                drow = dst[oy, dx : dx + dw]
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
                _horizontal(rows[b0], src[sy + y0, sx : sx + sw], g0, g1, xi0, xi1, wa4, wb4)
                tags[b0] = y0
            if y1 == y0:
                b1 = b0
            elif tags[1 - b0] == y1:
                b1 = 1 - b0
            else:
                b1 = 1 - b0
                _horizontal(rows[b1], src[sy + y1, sx : sx + sw], g0, g1, xi0, xi1, wa4, wb4)
                tags[b1] = y1
            _vertical(dst[oy, dx : dx + dw].view(np.uint8), rows[b0], rows[b1], v & 255)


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
    return {"upscale_src_rects": frozen(src), "upscale_dst_rects": frozen(dst)}


def upscale(
    dst: np.ndarray, src: np.ndarray, tables: dict, bilinear: bool = True, rows: tuple[int, int] | None = None
) -> None:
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
