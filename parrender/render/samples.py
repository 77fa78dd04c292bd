"""Sub-pixel sample positions: the one pattern anti-aliasing and subpixel compounds share.

``sample_offsets(n)`` gives ``n`` offsets (in pixels, each component in ``[-0.5, 0.5)``, x right,
y down) for ``frame_matrices(..., jitter=offset)``. Sample 0 is the pixel centre, so one sample is
the ordinary aliased frame; the rest follow the Halton (2, 3) sequence, whose every prefix is
spread evenly over the pixel: idle anti-aliasing that stops after k of N samples has still
sampled the pixel evenly, and the N-sample average of a frame converges to the box-filtered image.
"""

from __future__ import annotations

import numpy as np

MAX_SAMPLES = 256
"""The most samples one frame accumulates (``--aa``); the 64-sample ground truth is well inside."""


def _radical_inverse(index: np.ndarray, base: int) -> np.ndarray:
    """Van der Corput radical inverse of each index in ``base``, vectorized over indices."""
    result = np.zeros(index.shape, dtype=np.float64)
    scale = 1.0 / base
    remaining = index.astype(np.int64)
    while np.any(remaining):
        result += (remaining % base) * scale
        remaining //= base
        scale /= base
    return result


def sample_offsets(n: int) -> np.ndarray:
    """``(n, 2)`` float64 sub-pixel offsets for ``n`` samples per pixel (``1 <= n <= MAX_SAMPLES``)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= MAX_SAMPLES:
        raise ValueError(f"the number of samples must be an integer from 1 to {MAX_SAMPLES}, got {n!r}")
    index = np.arange(n)
    # Halton index 0 is (0, 0), i.e. offset (-0.5, -0.5); shifting by 0.5 makes sample 0 the centre
    offsets = np.stack([_radical_inverse(index, 2), _radical_inverse(index, 3)], axis=1)
    return (offsets + 0.5) % 1.0 - 0.5
