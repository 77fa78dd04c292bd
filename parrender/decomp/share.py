"""What one task renders in one frame (its ``Share``), the eye images shares live in, and how a
compound composites its children (``CompositeOp``).

These are the data a decomposition mode produces and the engine ships to the workers every frame;
nothing here knows a mode by name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

FULL_MASK = 0xFFFFFFFF
"""Channel mask that writes the whole RGBA pixel (an ``EyeImage``'s ``mask``; a pixel is RGBA8 as
one little-endian uint32, R in the low byte, ``parallel.pixels``)."""

ANAGLYPH_LEFT_MASK = 0xFF0000FF
"""Red/cyan glasses: the left eye gives R (and A)."""
ANAGLYPH_RIGHT_MASK = 0x00FFFF00
"""Red/cyan glasses: the right eye gives G and B (anaglyph stereo merges the eyes through
disjoint masks)."""


class CompositeOp(Enum):
    """How a compound combines its children's pixels.

    ``COPY``: the children cover disjoint pixels and each pixel is copied from the one that covers
    it (screen tiles, eyes). ``DEPTH_MIN``: the children draw the same pixels and the nearest depth
    wins, ties to the earlier child (kd-tree ranges). ``INTERLEAVE``: the children cover the same
    rectangle on disjoint pixel lattices (``Share.pixel_stride``/``pixel_offset``) and each pixel
    comes from the child whose lattice holds it (pixel compounds). ``AVERAGE``: every child covers
    every pixel with its own sub-pixel ``jitter`` and the pixel is the rounded mean of the
    children's (subpixel compounds).
    """

    COPY = "copy"
    DEPTH_MIN = "depth-min"
    INTERLEAVE = "interleave"
    AVERAGE = "average"


@dataclass(frozen=True)
class Share:
    """One task's part of a frame.

    ``viewport`` is ``(x, y, w, h)`` in pixels of its eye image (y from the top); ``db_range`` the
    part of the kd-tree's [0, 1) range it draws. ``pixel_stride = (sx, sy)`` and ``pixel_offset =
    (px, py)`` make it own only the pixels of its viewport on the lattice ``x = px (mod sx)``, ``y =
    py (mod sy)`` (eye-image coordinates, so the lattice stays put when a 2d compound below cuts
    the viewport): a pixel compound's child. Its image is then *compact*: :meth:`compact_size`
    pixels, lattice column ``i`` being eye column ``px + i * sx``. ``jitter`` moves its sample points
    by a sub-pixel offset (pixels, x right, y down): a subpixel compound's child.
    """

    eye: str  # "mono", "left" or "right"
    eye_index: int
    viewport: tuple[int, int, int, int]
    db_range: tuple[float, float] = (0.0, 1.0)
    pixel_stride: tuple[int, int] = (1, 1)
    jitter: tuple[float, float] = (0.0, 0.0)
    pixel_offset: tuple[int, int] = (0, 0)

    @property
    def strided(self) -> bool:
        """Whether the share owns a pixel lattice rather than every pixel of its viewport."""
        return self.pixel_stride != (1, 1)

    def lattice_span(self, axis: int, start: int, length: int) -> tuple[int, int]:
        """Lattice indices ``[i0, i1)`` whose eye coordinate along ``axis`` (0: x, 1: y) lies in
        ``[start, start + length)``; empty (``i0 >= i1``) when none does."""
        stride, offset = self.pixel_stride[axis], self.pixel_offset[axis]
        return -((offset - start) // stride), -((offset - start - length) // stride)

    def compact_size(self) -> tuple[int, int]:
        """``(w, h)`` of the task's image: its viewport's size, or the lattice points inside it."""
        x, y, w, h = self.viewport
        i0, i1 = self.lattice_span(0, x, w)
        j0, j1 = self.lattice_span(1, y, h)
        return max(0, i1 - i0), max(0, j1 - j0)

    @property
    def is_empty(self) -> bool:
        """A share without pixels (more tiles than pixels, or a lattice missing a small viewport)."""
        if self.viewport[2] == 0 or self.viewport[3] == 0:
            return True
        return self.strided and 0 in self.compact_size()


def lattices_meet(a: Share, b: Share) -> bool:
    """Whether the pixel lattices of ``a`` and ``b`` share a point (they meet wherever their
    viewports overlap): per axis, the offsets agree modulo the strides' gcd."""
    return all(
        (a.pixel_offset[k] - b.pixel_offset[k]) % math.gcd(a.pixel_stride[k], b.pixel_stride[k]) == 0
        for k in (0, 1)
    )


@dataclass(frozen=True)
class EyeImage:
    """One eye's image and its place in the output: ``offset`` in output pixels, channel ``mask``."""

    eye: str
    size: tuple[int, int]
    offset: tuple[int, int]
    mask: int
