"""What one task renders in one frame (its ``Share``), the eye images shares live in, and how a
compound composites its children (``CompositeOp``).

These are the data a decomposition mode produces and the engine ships to the workers every frame;
nothing here knows a mode by name.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class CompositeOp(Enum):
    """How a compound combines its children's pixels.

    ``COPY``: the children cover disjoint pixels and each pixel is copied from the one that covers
    it (screen tiles, eyes). ``DEPTH_MIN``: the children draw the same pixels and the nearest depth
    wins, ties to the earlier child (kd-tree ranges). An averaging (sub-pixel) or interleaving
    (pixel) compound adds its value here and its kernel branch in ``parallel.compositing``.
    """

    COPY = "copy"
    DEPTH_MIN = "depth-min"


@dataclass(frozen=True)
class Share:
    """One task's part of a frame.

    ``viewport`` is ``(x, y, w, h)`` in pixels of its eye image (y from the top); ``db_range`` the
    part of the kd-tree's [0, 1) range it draws. ``pixel_stride`` (every n-th column and row) and
    ``jitter`` (a sub-pixel offset of the projection, in pixels) are where pixel and sub-pixel
    compounds plug in; no mode sets them yet, and the engine accepts only the neutral values.
    """

    eye: str  # "mono", "left" or "right"
    eye_index: int
    viewport: tuple[int, int, int, int]
    db_range: tuple[float, float] = (0.0, 1.0)
    pixel_stride: tuple[int, int] = (1, 1)
    jitter: tuple[float, float] = (0.0, 0.0)

    @property
    def is_empty(self) -> bool:
        """A share without pixels (more tiles than pixels)."""
        return self.viewport[2] == 0 or self.viewport[3] == 0


@dataclass(frozen=True)
class EyeImage:
    """One eye's image and its place in the output: ``offset`` in output pixels, channel ``mask``."""

    eye: str
    size: tuple[int, int]
    offset: tuple[int, int]
    mask: int
