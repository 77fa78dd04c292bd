"""A slow pure-numpy statement of the compositing kernel's semantics, for tests."""

from __future__ import annotations

import numpy as np

from parrender.parallel.pixels import UNORM16_FAR

# ----------------------------------------------------------------------------------------------
# Reference
# ----------------------------------------------------------------------------------------------


def composite_reference(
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
) -> None:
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
        for t in region_tasks[region_task_ptr[r] : region_task_ptr[r + 1]]:
            tx, ty, tw, th = (int(v) for v in rois[t])
            x0, x1 = max(x, tx), min(x + w, tx + tw)
            y0, y1 = max(y, ty), min(y + h, ty + th)
            if tw == 0 or th == 0 or x0 >= x1 or y0 >= y1:
                continue
            window = (slice(y0 - ty, y1 - ty), slice(x0 - tx, x1 - tx))
            _merge_layer(
                col,
                dep,
                (slice(y0 - y, y1 - y), slice(x0 - x, x1 - x)),
                layers_color,
                layers_depth,
                t,
                int(task_depth_slot[t]),
                (tw, th),
                window,
            )
        a = max(int(row_start), oy + y)
        b = min(int(row_end), oy + y + h, out.shape[0])
        if a >= b or w == 0:
            continue
        target = out[a:b, ox + x : ox + x + w]
        target[...] = (target & ~m) | (col[a - oy - y : b - oy - y] & m)


def composite_lattice_reference(
    out,
    layers_color,
    layers_depth,
    region_rects,
    region_offsets,
    region_masks,
    region_task_ptr,
    region_tasks,
    region_groups,
    task_lattice,
    task_depth_slot,
    rois,
    background,
    row_start,
    row_end,
) -> None:
    """Pure-numpy statement of ``kernels.composite_lattice_rows`` (the same arguments but the
    group counts, which it derives; the same in-place result). For tests only.

    Each region is composited per sample group as a whole image (the tasks' lattices scattered with
    strided slices, nearest depth winning), then the groups whose lattices hold a pixel are
    averaged per channel, ``(sum + n // 2) // n``.
    """
    bg = np.uint32(background)
    far = UNORM16_FAR if layers_depth.dtype == np.uint16 else 1.0
    for r in range(len(region_rects)):
        x, y, w, h = (int(v) for v in region_rects[r])
        ox, oy = (int(v) for v in region_offsets[r])
        m = np.uint32(region_masks[r])
        entries = range(int(region_task_ptr[r]), int(region_task_ptr[r + 1]))
        total = np.zeros((h, w, 4), dtype=np.int64)
        count = np.zeros((h, w), dtype=np.int64)
        for g in sorted({int(region_groups[k]) for k in entries}):
            col = np.full((h, w), bg, dtype=np.uint32)
            dep = np.full((h, w), far, dtype=layers_depth.dtype)
            own = np.zeros((h, w), dtype=bool)
            for k in entries:
                if int(region_groups[k]) != g:
                    continue
                t = int(region_tasks[k])
                sx, sy, px, py = (int(v) for v in task_lattice[t])
                cx, cy = (px - x) % sx, (py - y) % sy  # the region's first lattice column and row
                own[cy::sy, cx::sx] = True
                # lattice indices of those: i of eye column px + i * sx
                i0, j0 = (x + cx - px) // sx, (y + cy - py) // sy
                n_i, n_j = len(range(cx, w, sx)), len(range(cy, h, sy))
                tx, ty, tw, th = (int(v) for v in rois[t])
                a, b = max(i0, tx), min(i0 + n_i, tx + tw)
                c, d = max(j0, ty), min(j0 + n_j, ty + th)
                if tw == 0 or th == 0 or a >= b or c >= d:
                    continue
                dst = (
                    slice(cy + (c - j0) * sy, cy + (d - j0 - 1) * sy + 1, sy),
                    slice(cx + (a - i0) * sx, cx + (b - i0 - 1) * sx + 1, sx),
                )
                _merge_layer(
                    col,
                    dep,
                    dst,
                    layers_color,
                    layers_depth,
                    t,
                    int(task_depth_slot[t]),
                    (tw, th),
                    (slice(c - ty, d - ty), slice(a - tx, b - tx)),
                )
            total += np.where(own[..., None], col.view(np.uint8).reshape(h, w, 4), 0)
            count += own
        n = np.maximum(count, 1)[..., None]
        mean = ((total + n // 2) // n).astype(np.uint8)
        pixels = np.where(count > 0, np.ascontiguousarray(mean).view(np.uint32).reshape(h, w), bg)
        a = max(int(row_start), oy + y)
        b = min(int(row_end), oy + y + h, out.shape[0])
        if a >= b or w == 0:
            continue
        target = out[a:b, ox + x : ox + x + w]
        target[...] = (target & ~m) | (pixels[a - oy - y : b - oy - y] & m)


def _merge_layer(col, dep, dst, layers_color, layers_depth, task: int, slot: int, roi_size, window) -> None:
    """Merge ``window`` of ``task``'s layer (its ROI is ``roi_size = (w, h)``) into ``col[dst]``: a copy
    when its depth does not travel (``slot < 0``), else where it is strictly nearer than ``dep[dst]``
    (ties keep the earlier task, the kernels' rule)."""
    tw, th = roi_size
    src = layers_color[task, : tw * th].reshape(th, tw)[window]
    if slot < 0:
        col[dst] = src
        return
    sdep = layers_depth[slot, : tw * th].reshape(th, tw)[window]
    take = sdep < dep[dst]
    col[dst] = np.where(take, src, col[dst])
    dep[dst] = np.where(take, sdep, dep[dst])
