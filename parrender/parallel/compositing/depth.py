"""The composited depth of a frame: the nearest depth over every pixel of the tasks' depth slots.

The colour kernel (``kernels.composite_rows``) writes colour only; a frame whose depth is composited
again elsewhere (a cluster rank's part, depth-composited with the other ranks' parts) needs the
depth too. Depth-min is order-free (ties pick a colour, not a depth), so this is one vectorised
``np.minimum`` per task over its ROI, independent of the regions.
"""

from __future__ import annotations

import numpy as np

from parrender.parallel.pixels import UNORM16_FAR


def far_value(dtype) -> float | int:
    """The background depth of a depth dtype: 1.0 for float32, ``UNORM16_FAR`` for uint16."""
    return UNORM16_FAR if np.dtype(dtype) == np.uint16 else 1.0


def composite_depth(out: np.ndarray, layers_depth: np.ndarray, depth_slots, rois, offsets) -> np.ndarray:
    """Fill ``out`` (H, W) with the per-pixel minimum of every task's packed depth slot over its ROI.

    ``depth_slots[t]`` is task t's slot (-1: none, skipped), ``rois[t] = (x, y, w, h)`` its ROI in
    eye-image pixels (the slot holds ``w * h`` values, row by row), ``offsets[t]`` its eye image's
    place in the output. Pixels no ROI covers get the far depth. Returns ``out``.
    """
    if out.dtype != layers_depth.dtype:
        raise ValueError(f"out is {out.dtype}, the depth slots are {layers_depth.dtype}")
    out.fill(far_value(out.dtype))
    height, width = out.shape
    for t, slot in enumerate(np.asarray(depth_slots)):
        x, y, w, h = (int(v) for v in rois[t])
        if slot < 0 or w <= 0 or h <= 0:
            continue
        ox, oy = offsets[t]
        x0, y0 = x + ox, y + oy
        if x0 < 0 or y0 < 0 or x0 + w > width or y0 + h > height or w * h > layers_depth.shape[1]:
            raise ValueError(
                f"task {t}'s ROI {x, y, w, h} does not fit the {width}x{height} output or its slot"
            )
        target = out[y0 : y0 + h, x0 : x0 + w]
        np.minimum(target, layers_depth[slot, : w * h].reshape(h, w), out=target)
    return out
