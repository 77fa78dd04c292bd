"""Accumulating jittered frames: the one averaging rule of anti-aliasing and subpixel compounds.

Every place that averages sub-pixel samples (``--aa N`` in one context or through the engine,
idle anti-aliasing, the trade study's ground truth, and the subpixel compound's parent) uses this
module, so the same samples give the same bytes wherever they were rendered:

* each RGBA8 channel is **summed in uint32** (exact: 256 samples of 255 are 65,280), in the order
  the samples come (integer sums do not depend on it);
* the displayed value is the mean **rounded half up**: ``(sum + n // 2) // n``, which equals
  ``floor(sum / n + 1/2)`` for every ``n`` (for odd ``n`` no integer lies between the two
  numerators), so one sample gives the frame itself back and n equal frames give that frame.

``Accumulator`` holds one running sum; ``average`` is the one-shot form. ``IdleAA`` is eqPly's
idle anti-aliasing as an object a frame loop (``bench``, later the live viewer) drives: feed it
the camera, render at the jitter it gives, add the image, show ``image()`` with ``count``
samples; a camera that changes restarts the sum.
"""

from __future__ import annotations

from dataclasses import astuple, is_dataclass

import numba
import numpy as np

from .samples import MAX_SAMPLES, sample_offsets

CAMERA_TOLERANCE = 1e-9
"""Relative change of any camera number below which the camera counts as still. Camera paths
interpolate a held step as ``p * (1 - a) + p * a``, which may differ from ``p`` by an ulp; a
change that small moves no pixel, so it must not restart the accumulation."""


@numba.njit(cache=True, nogil=True)
def _resolve_kernel(total, count, out):  # pragma: no cover - compiled
    # exact division by multiply and shift (Granlund-Montgomery): with m = ceil(2^32 / n), the
    # numerators (< 2^17) times m fit in uint64 and (x * m) >> 32 == x // n for every n <= 2^15;
    # the hardware divide it replaces took 4x as long (10 vs 2.5 ms at 1280x720)
    half = np.uint64(count // 2)
    m = np.uint64(((1 << 32) + count - 1) // count)
    shift = np.uint64(32)
    for i in range(total.size):
        out[i] = np.uint8(((np.uint64(total[i]) + half) * m) >> shift)


@numba.njit(cache=True, nogil=True)
def _add_kernel(total, image):  # pragma: no cover - compiled
    for i in range(total.size):
        total[i] += image[i]


def resolve(total: np.ndarray, count: int, out: np.ndarray | None = None) -> np.ndarray:
    """The uint8 mean of ``count`` summed frames ``total`` (uint32), rounded half up, into ``out``.

    ``(total + count // 2) // count`` for every channel; ``count`` from 1 to ``MAX_SAMPLES``.
    """
    if not 1 <= count <= MAX_SAMPLES:
        raise ValueError(f"the sample count must be from 1 to {MAX_SAMPLES}, got {count}")
    if total.dtype != np.uint32 or not total.flags.c_contiguous:
        raise ValueError("the sum must be a C-contiguous uint32 array")
    result = np.empty(total.shape, dtype=np.uint8) if out is None else out
    if result.shape != total.shape or result.dtype != np.uint8 or not result.flags.c_contiguous:
        raise ValueError(f"the output must be a C-contiguous {total.shape} uint8 array")
    _resolve_kernel(total.reshape(-1), int(count), result.reshape(-1))
    return result


class Accumulator:
    """A running per-channel uint32 sum of RGBA8 frames of one shape, and its rounded mean."""

    def __init__(self, shape: tuple[int, ...]):
        """An empty sum for frames of ``shape`` (``(H, W, 4)``)."""
        self.shape = tuple(int(s) for s in shape)
        self.total = np.zeros(self.shape, dtype=np.uint32)
        self.count = 0
        self._image = np.empty(self.shape, dtype=np.uint8)

    def reset(self) -> None:
        """Forget every frame added."""
        self.total.fill(0)
        self.count = 0

    def add(self, image: np.ndarray) -> None:
        """Add one uint8 frame of the accumulator's shape to the sum."""
        if image.shape != self.shape or image.dtype != np.uint8:
            raise ValueError(f"expected a {self.shape} uint8 frame, got {image.shape} {image.dtype}")
        if self.count >= MAX_SAMPLES:
            raise ValueError(f"an accumulator holds at most {MAX_SAMPLES} samples")
        if self.count == 0:
            self.total[...] = image  # saves a fill and an add on the first sample
        else:
            _add_kernel(self.total.reshape(-1), np.ascontiguousarray(image).reshape(-1))
        self.count += 1

    def image(self, copy: bool = True) -> np.ndarray:
        """The mean of the frames added, rounded half up (a reused buffer when not ``copy``)."""
        resolve(self.total, self.count, out=self._image)
        return self._image.copy() if copy else self._image


def average(images) -> np.ndarray:
    """The rounded-half-up mean of a sequence of equally shaped uint8 frames."""
    images = list(images)
    if not images:
        raise ValueError("average of no frames")
    acc = Accumulator(images[0].shape)
    for image in images:
        acc.add(image)
    return acc.image(copy=False)


def render_accumulated(render, samples: int) -> tuple[np.ndarray, list]:
    """Accumulate ``samples`` frames of ``render(jitter) -> uint8 frame`` at ``sample_offsets(samples)``.

    Returns the averaged frame and what each ``render`` call returned besides its image when it
    returns ``(image, extra)`` (else None each): callers keep per-sample timings that way.
    """
    acc = None
    extras = []
    for offset in sample_offsets(samples):
        out = render((float(offset[0]), float(offset[1])))
        image, extra = out if isinstance(out, tuple) else (out, None)
        if acc is None:
            acc = Accumulator(image.shape)
        acc.add(image)
        extras.append(extra)
    return acc.image(copy=False), extras


def _camera_numbers(camera) -> np.ndarray | None:
    """Every number of a camera (a dataclass of floats and tuples), flattened; None if it has others."""
    values = astuple(camera) if is_dataclass(camera) else tuple(camera)
    flat: list[float] = []
    for value in values:
        if isinstance(value, str):
            flat.append(float(hash(value)))  # projection names: any change is a change
        elif isinstance(value, (tuple, list, np.ndarray)):
            flat.extend(float(v) for v in np.ravel(value))
        else:
            flat.append(float(value))
    return np.asarray(flat, dtype=np.float64)


def same_camera(a, b, tolerance: float = CAMERA_TOLERANCE) -> bool:
    """Whether cameras ``a`` and ``b`` show the same view (every number within ``tolerance``, relative)."""
    if a is None or b is None or type(a) is not type(b):
        return False
    if a == b:
        return True
    x, y = _camera_numbers(a), _camera_numbers(b)
    return x.shape == y.shape and bool(np.all(np.abs(x - y) <= tolerance * np.maximum(1.0, np.abs(y))))


class IdleAA:
    """eqPly's idle anti-aliasing: while the camera holds still, each frame adds one jittered sample, up to N.

    Per frame: ``jitter = idle.begin(camera)`` (the sub-pixel offset to render this frame at; a
    camera different from the last one restarts the sum at sample 0, the unjittered centre),
    render, ``idle.add(image)``, then show ``idle.image()``, the mean of ``idle.count`` samples.
    Once N samples are in, ``done`` is true: the image is final and ``begin`` keeps returning
    None (nothing new to render) until the camera moves. The samples follow ``sample_offsets``,
    whose every prefix is spread evenly over the pixel, so a sum stopped early is still unbiased.
    """

    def __init__(self, samples: int, tolerance: float = CAMERA_TOLERANCE):
        """Accumulate up to ``samples`` (1 to ``MAX_SAMPLES``) per still view."""
        self.offsets = sample_offsets(samples)
        self.samples = int(samples)
        self.tolerance = tolerance
        self.camera = None
        self.views = 0  # still views started (the first camera is one)
        self._acc: Accumulator | None = None
        self._pending = False

    @property
    def count(self) -> int:
        """Samples in the displayed image (0 before the first frame)."""
        return 0 if self._acc is None else self._acc.count

    @property
    def done(self) -> bool:
        """True when the still view has all its samples."""
        return self.count >= self.samples

    def begin(self, camera) -> tuple[float, float] | None:
        """The jitter to render this frame of ``camera`` at, or None when its image is already final."""
        if not same_camera(camera, self.camera, self.tolerance):
            self.camera = camera
            if self._acc is not None:
                self._acc.reset()
            self.views += 1
        if self.done:
            self._pending = False
            return None
        self._pending = True
        dx, dy = self.offsets[self.count]
        return float(dx), float(dy)

    def add(self, image: np.ndarray) -> None:
        """Add the frame rendered at the jitter ``begin`` gave."""
        if not self._pending:
            raise RuntimeError("IdleAA.add without a begin() that asked for a frame")
        if self._acc is None or self._acc.shape != image.shape:
            self._acc = Accumulator(image.shape)
        self._acc.add(image)
        self._pending = False

    def image(self, copy: bool = True) -> np.ndarray:
        """The displayed frame: the mean of the samples of the current view."""
        if self._acc is None or self._acc.count == 0:
            raise RuntimeError("IdleAA.image before any frame was added")
        return self._acc.image(copy=copy)
