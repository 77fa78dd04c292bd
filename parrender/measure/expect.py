"""``render --expect golden.png``: an image regression test with the one image-error definition
(``measure.quality``: a pixel is off when a channel differs by ``OFF_THRESHOLD`` or more).

The frame fails when more than ``--max-off`` of its pixels are off (default IceT's 0.1%); it then
exits 1 and a diff heat map (``quality.diff_heatmap``) is written beside the output as
``<output stem>-diff.png``. A golden image that cannot be read, or of another size, is bad input
(one line naming the file, exit 2), refused before anything renders where it can be.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from parrender.measure.quality import ICET_BAD_FRACTION, OFF_THRESHOLD, diff_heatmap, image_error

DEFAULT_MAX_OFF = ICET_BAD_FRACTION
OFF_EXIT = 1


def load_golden(path) -> np.ndarray:
    """The golden image at ``path`` as (H, W, 3) uint8; ``ValueError`` (one line) when unreadable."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    try:
        with Image.open(path) as img:
            return np.asarray(img.convert("RGB"), dtype=np.uint8).copy()
    except FileNotFoundError:
        raise ValueError(f"{path}: golden image not found") from None
    except (OSError, UnidentifiedImageError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable image ({exc})") from None


def diff_path(output) -> Path:
    """Where the heat map of a failed comparison goes: beside ``output``, ``<stem>-diff.png``."""
    output = Path(output)
    return output.with_name(f"{output.stem}-diff.png")


@dataclass(frozen=True)
class Expectation:
    """The outcome of one comparison with a golden image."""

    off_fraction: float
    max_diff: int
    psnr: float
    max_off: float
    heatmap: Path | None  # written when the frame is off

    @property
    def passed(self) -> bool:
        """At most ``max_off`` of the pixels are off."""
        return self.off_fraction <= self.max_off

    def text(self, golden) -> str:
        """One line: the pixels off against the limit, the largest difference and the PSNR."""
        psnr = "inf" if self.psnr == float("inf") else f"{self.psnr:.1f} dB"
        head = (
            f"{'matches' if self.passed else 'differs from'} {golden}: {self.off_fraction * 100:.3f}% of the "
            f"pixels off by >= {OFF_THRESHOLD} (limit {self.max_off * 100:g}%), max diff {self.max_diff}, PSNR {psnr}"
        )
        return head + (f"; heat map {self.heatmap}" if self.heatmap else "")


def compare_with_golden(
    image: np.ndarray, golden: np.ndarray, golden_path, output, max_off: float
) -> Expectation:
    """Compare the rendered ``image`` with ``golden``; on failure write the heat map beside ``output``."""
    from parrender import fileio

    if image.shape[:2] != golden.shape[:2]:
        raise ValueError(
            f"{golden_path}: golden image is {golden.shape[1]}x{golden.shape[0]}, the frame "
            f"{image.shape[1]}x{image.shape[0]} (give --size to match)"
        )
    error = image_error(image, golden)
    heat = None
    if error.off_fraction > max_off:
        heat = diff_path(output)
        fileio.write_png(heat, diff_heatmap(image, golden)[0])
    return Expectation(error.off_fraction, error.max_diff, error.psnr, max_off, heat)
