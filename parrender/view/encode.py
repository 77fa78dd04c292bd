"""Frame encoders: JPEG while the camera moves, lossless PNG once it stops.

The JPEG encoder is chosen by measured encode time per frame (``view --measure`` prints it; see the
README): libjpeg-turbo through ``simplejpeg`` encodes a 1280x720 RGBA frame straight from the
engine's array, Pillow needs an RGB copy first and its own slower path; PyTurboJPEG has no wheel
carrying the library (it needs a system ``libturbojpeg``). So ``simplejpeg`` when it is installed
(the ``view`` extra), Pillow otherwise.
"""

from __future__ import annotations

import functools
import io
import time
from collections.abc import Callable

import numpy as np

DEFAULT_JPEG_QUALITY = 80
"""JPEG quality of moving frames: visually clean on shaded surfaces at about 48 kB per 1280x720 frame."""
MIN_JPEG_QUALITY, MAX_JPEG_QUALITY = 10, 95
"""The range ``--jpeg-quality`` and the ``q`` / ``Q`` keys may set (above 95 the size grows with no visible gain)."""
QUALITY_STEP = 10
"""What one ``q`` / ``Q`` press changes."""
PNG_COMPRESS_LEVEL = 1
"""zlib level of the still frame: level 1 is 2.5x faster than 6 for 6% more bytes (1280x720, measured)."""


def _pillow_jpeg(image: np.ndarray, quality: int) -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image[..., :3])).save(out, "JPEG", quality=int(quality))
    return out.getvalue()


def _simplejpeg(image: np.ndarray, quality: int) -> bytes:
    import simplejpeg

    return simplejpeg.encode_jpeg(
        np.ascontiguousarray(image), quality=int(quality), colorspace="RGBA", colorsubsampling="420"
    )


def _available_jpeg() -> dict[str, Callable[[np.ndarray, int], bytes]]:
    import importlib.util

    encoders = {}
    if importlib.util.find_spec("simplejpeg") is not None:
        encoders["simplejpeg"] = _simplejpeg
    encoders["pillow"] = _pillow_jpeg
    return encoders


JPEG_ENCODERS = _available_jpeg()
"""Every JPEG encoder installed here, fastest first (the first is the one used)."""
JPEG_ENCODER = next(iter(JPEG_ENCODERS))


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    """``image`` ((H, W, 4) uint8 RGBA, rows top-down) as JPEG of ``quality``."""
    return JPEG_ENCODERS[JPEG_ENCODER](image, quality)


def encode_png(image: np.ndarray) -> bytes:
    """``image`` as a lossless RGB PNG (alpha is always opaque in engine frames)."""
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image[..., :3])).save(out, "PNG", compress_level=PNG_COMPRESS_LEVEL)
    return out.getvalue()


def time_encoders(
    image: np.ndarray, quality: int = DEFAULT_JPEG_QUALITY, rounds: int = 9
) -> dict[str, tuple[float, int]]:
    """Median encode seconds and bytes of each installed encoder on ``image``, interleaved round by round."""
    encoders = {f"jpeg {name}": functools.partial(fn, image, quality) for name, fn in JPEG_ENCODERS.items()}
    encoders["png"] = lambda: encode_png(image)
    times: dict[str, list[float]] = {name: [] for name in encoders}
    sizes: dict[str, int] = {}
    for _ in range(rounds):
        for name, fn in encoders.items():
            t0 = time.perf_counter()
            sizes[name] = len(fn())
            times[name].append(time.perf_counter() - t0)
    return {name: (float(np.median(times[name])), sizes[name]) for name in encoders}
