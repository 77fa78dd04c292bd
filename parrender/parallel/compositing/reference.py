"""A slow pure-numpy statement of the compositing kernel's semantics, for tests."""

from __future__ import annotations

import numpy as np

from parrender.parallel.pixels import UNORM16_FAR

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

