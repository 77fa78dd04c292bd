"""The frame buffers' pixel formats, shared by the compositor, the engine and the reference.

Colour is RGBA8 viewed as one little-endian uint32 per pixel (R in the low byte); the channel
masks that say which bytes of a pixel an eye image writes belong to the plan
(``decomp.share.FULL_MASK`` and the anaglyph masks). Depth is float32 in [0, 1] or the same
quantised to unorm16, where ``UNORM16_FAR`` is the background.
"""

from __future__ import annotations

import numpy as np

DEPTH_DTYPES = ("float32", "uint16")
"""Depth buffer dtypes a frame may hand to compositing (one kernel specialisation each)."""
UNORM16_FAR = 65535
"""unorm16 depth of the background (the cleared far plane); geometry quantises to at most 65534."""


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


def color_pixel(rgba) -> np.uint32:
    """A float RGBA colour (each channel clamped to [0, 1]) as the pixel GL's RGBA8 buffer holds."""
    return pack_rgba(*(int(round(min(max(float(c), 0.0), 1.0) * 255)) for c in rgba))
