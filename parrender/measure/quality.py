"""Image quality against a reference: the one definition of "a pixel is off", PSNR and diff heat maps.

IceT's test rule: a pixel is off when one of its colour channels differs by ``OFF_THRESHOLD`` (5)
or more, and an image passes when at most ``ICET_BAD_FRACTION`` of its pixels are off (edge
rasterization jitter). Only RGB is compared: alpha is always opaque in the outputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

OFF_THRESHOLD = 5
"""A pixel is off when a channel differs by this much or more (IceT's threshold)."""
ICET_BAD_FRACTION = 0.001
"""IceT's test rule: an image fails when more than 0.1% of its pixels are off."""


@dataclass(frozen=True)
class ImageError:
    """How far an image is from its reference: largest channel difference, mean squared error
    (over the RGB channels) and the share of pixels off (``OFF_THRESHOLD``)."""

    max_diff: int
    mse: float
    off_fraction: float

    @property
    def psnr(self) -> float:
        """Peak signal-to-noise ratio in dB (``math.inf`` for identical images)."""
        return math.inf if self.mse == 0 else 10.0 * math.log10(255.0**2 / self.mse)

    @property
    def passes_icet_rule(self) -> bool:
        """At most ``ICET_BAD_FRACTION`` of the pixels are off."""
        return self.off_fraction <= ICET_BAD_FRACTION


def _channel_diff(image: np.ndarray, reference: np.ndarray) -> np.ndarray:
    return np.abs(image[..., :3].astype(np.int16) - reference[..., :3].astype(np.int16))


def image_error(image: np.ndarray, reference: np.ndarray) -> ImageError:
    """The ``ImageError`` of one (H, W, 3|4) uint8 image against its reference."""
    diff = _channel_diff(image, reference)
    if diff.size == 0:
        return ImageError(0, 0.0, 0.0)
    return ImageError(
        max_diff=int(diff.max()),
        mse=float(np.mean(np.square(diff, dtype=np.float64))),
        off_fraction=float(np.mean(diff.max(axis=-1) >= OFF_THRESHOLD)),
    )


def pooled_error(errors: list[ImageError]) -> ImageError | None:
    """Several frames' errors as one: the largest difference, the mean MSE (so PSNR is that of the
    pooled squared error) and the mean share off; None for no frames."""
    if not errors:
        return None
    return ImageError(
        max_diff=max(e.max_diff for e in errors),
        mse=float(np.mean([e.mse for e in errors])),
        off_fraction=float(np.mean([e.off_fraction for e in errors])),
    )


def diff_heatmap(image: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, int]:
    """(RGB heat map of the largest per-channel difference, the scale's top value).

    Black means identical; the colour scale ('inferno') tops out at max(difference,
    ``OFF_THRESHOLD``), so a few rounding differences do not light up like real errors.
    """
    from matplotlib import colormaps

    diff = _channel_diff(image, reference).max(axis=-1)
    top = max(int(diff.max()) if diff.size else 0, OFF_THRESHOLD)
    lut = (colormaps["inferno"](np.linspace(0.0, 1.0, 256))[:, :3] * 255).astype(np.uint8)
    index = np.clip(diff.astype(np.int32) * 255 // top, 0, 255)
    return lut[index], top
