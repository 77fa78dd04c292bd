"""Dynamic frame resolution (DFR): Equalizer's DFR equalizer, as a pure controller.

Each frame the resolution scale ``s`` (the ``resolution_scale`` knob: render at ``round(s * size)``
and upscale) is moved toward the scale at which the frame rate meets a target::

    s_next = clamp(s * ((sqrt(fps / target_fps) - 1) * damping + 1), min_scale, max_scale)

Why the square root: the scale applies to both sides of the image, so the pixel count goes with
``s**2``; for a purely fill-bound frame ``fps ~ 1 / s**2`` and ``s * sqrt(fps / target)`` is the
scale that hits the target exactly (``damping = 1`` then gets there in one frame). Real frames
also have a fixed cost (vertex work, compositing, the per-frame round trip) that does not shrink
with the scale, so one step under-corrects and the controller approaches the target from one
side over a few frames; ``damping`` < 1 slows each step (less reaction to a noisy frame), 0
freezes the scale. The clamp keeps the scale inside the knob's range ``(0, 1]``: never above the
full size (DFR never renders more pixels than the output has; ``max_scale``, default 1, may
lower that ceiling), never below ``min_scale``.

Inputs at the edges: an ``fps`` of 0 (a frame that never finished) shrinks as far as one step can
(by ``1 - damping``), ``inf`` (a frame timed at 0 s) goes straight to the full size, NaN (no
measurement) keeps the scale; a negative ``fps`` and a target that is not a positive finite number
are refused. The controller is pure numpy and knows nothing about the engine: it is fed each
frame's measured rate and returns the next frame's scale. The engine (``parallel.engine``) drives
it with each frame's wall time, from ``[balance] target_fps``, ``dfr_damping`` and ``min_scale``,
with ``[engine] resolution_scale`` as the first and largest scale.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from parrender import knobs

DEFAULT_DAMPING = 0.5
"""Share of the full correction applied each frame (0.5, the default of Equalizer's load equalizer)."""
DEFAULT_MIN_SCALE = 0.25
"""Smallest scale DFR goes to: a quarter of each side, 1/16 of the pixels. Below it the upscaled
image loses most detail, and on a vertex-bound frame fewer pixels buy almost nothing."""


def _scale_knob() -> knobs.Range:
    # the one definition of the scale's range: DFR must never produce a value the knob refuses
    knob = knobs.BY_NAME["resolution_scale"]
    assert isinstance(knob, knobs.Range)
    return knob


def check_target_fps(target_fps) -> float:
    """``target_fps`` as a float when it is a positive finite number; ``ValueError`` otherwise."""
    if isinstance(target_fps, bool) or not isinstance(target_fps, numbers.Real):
        raise ValueError(f"target_fps must be a positive number, got {target_fps!r}")
    value = float(target_fps)
    if not (math.isfinite(value) and value > 0.0):  # NaN fails too
        raise ValueError(f"target_fps must be a positive finite number, got {target_fps!r}")
    return value


def check_damping(damping) -> float:
    """``damping`` as a float in ``[0, 1]``; ``ValueError`` otherwise.

    Above 1 a slow frame would give a negative factor (``(sqrt(0) - 1) * d + 1 < 0``) and the
    controller would overshoot and oscillate, so it is refused rather than clamped.
    """
    if isinstance(damping, bool) or not isinstance(damping, numbers.Real):
        raise ValueError(f"damping must be a number in [0, 1], got {damping!r}")
    value = float(damping)
    if not 0.0 <= value <= 1.0:  # NaN fails too
        raise ValueError(f"damping must be a number in [0, 1], got {damping!r}")
    return value


def check_min_scale(min_scale) -> float:
    """``min_scale`` as a float inside the ``resolution_scale`` knob's range; ``ValueError`` otherwise."""
    knob = _scale_knob()
    try:
        return knob.check(min_scale)
    except ValueError as exc:
        raise ValueError(f"min_scale {exc}") from None


def check_max_scale(max_scale, min_scale: float) -> float:
    """``max_scale`` as a float, a ``resolution_scale`` value not below ``min_scale``; ``ValueError`` otherwise."""
    try:
        value = _scale_knob().check(max_scale)
    except ValueError as exc:
        raise ValueError(f"max_scale {exc}") from None
    if value < min_scale:
        raise ValueError(f"max_scale {value:g} is below min_scale {min_scale:g}")
    return value


def next_scale(
    scale,
    fps,
    target_fps: float,
    damping: float = DEFAULT_DAMPING,
    min_scale: float = DEFAULT_MIN_SCALE,
    max_scale: float = 1.0,
):
    """The next frame's resolution scale after a frame at ``scale`` ran at ``fps`` (see the module docstring).

    ``scale`` and ``fps`` broadcast against each other (numpy arrays or numbers): one call can
    step many independent controllers, e.g. a sweep over cost models. Scalars in give a float
    out, arrays an ndarray. Every result lies in ``[min_scale, 1]``. A ``scale`` outside that
    interval (a config's fixed scale below ``min_scale``, say) is clamped into it first; a scale
    that is not a positive finite number, a negative ``fps``, and invalid parameters raise
    ``ValueError``.
    """
    target = check_target_fps(target_fps)
    damp = check_damping(damping)
    lo = check_min_scale(min_scale)
    hi = check_max_scale(max_scale, lo)
    s = np.asarray(scale, dtype=np.float64)
    rate = np.asarray(fps, dtype=np.float64)
    if not np.all(np.isfinite(s) & (s > 0.0)):
        raise ValueError(f"scale must be positive finite numbers, got {scale!r}")
    if np.any(rate < 0.0):  # NaN compares False: it is handled below, not refused
        raise ValueError(f"fps must be >= 0 (or NaN for no measurement), got {fps!r}")
    s = np.clip(s, lo, hi)
    with np.errstate(invalid="ignore", over="ignore"):
        root = np.sqrt(rate / target)  # inf for fps = inf, NaN for NaN
        # damping 0 must freeze even at fps = inf, where (inf - 1) * 0 would be NaN
        factor = (root - 1.0) * damp + 1.0 if damp > 0.0 else np.ones_like(root)
        stepped = s * factor  # >= 0: factor >= 1 - damp >= 0
    # no measurement (NaN): keep the scale; inf goes to the clip's upper end like any large value
    out = np.clip(np.where(np.isnan(rate), s, stepped), lo, hi)
    return float(out) if out.ndim == 0 else out


class DFRController:
    """Stateful DFR: holds the current scale and steps it with each frame's measured rate.

    ``target_fps`` is the frame rate to hold; ``damping``, ``min_scale`` and ``max_scale`` as in
    ``next_scale``; ``scale`` is the first frame's scale (default the full size, clamped into
    ``[min_scale, max_scale]``).
    Parameters are checked here, once, so a bad config value fails before any frame runs.
    """

    def __init__(
        self,
        target_fps: float,
        damping: float = DEFAULT_DAMPING,
        min_scale: float = DEFAULT_MIN_SCALE,
        scale: float = 1.0,
        max_scale: float = 1.0,
    ) -> None:
        self.target_fps = check_target_fps(target_fps)
        self.damping = check_damping(damping)
        self.min_scale = check_min_scale(min_scale)
        self.max_scale = check_max_scale(max_scale, self.min_scale)
        self._scale = 1.0
        self.reset(scale)

    @property
    def scale(self) -> float:
        """The scale the next frame renders at (always a valid ``resolution_scale``)."""
        return self._scale

    def reset(self, scale: float = 1.0) -> float:
        """Start again from ``scale`` (a ``resolution_scale`` value, clamped into ``[min_scale, max_scale]``); returns it."""
        s = _scale_knob().check(scale)  # a starting scale is a resolution_scale value: (0, 1]
        self._scale = min(max(s, self.min_scale), self.max_scale)
        return self._scale

    def update(self, fps: float) -> float:
        """Feed the rate of the frame just rendered at ``scale``; returns (and keeps) the next frame's scale."""
        self._scale = next_scale(
            self._scale, fps, self.target_fps, self.damping, self.min_scale, self.max_scale
        )
        return self._scale

    def update_frame_time(self, seconds: float) -> float:
        """``update`` from a frame time in seconds (0 s counts as an infinite rate, NaN as no measurement)."""
        t = float(seconds)
        if t < 0.0:
            raise ValueError(f"frame time must be >= 0 seconds, got {seconds!r}")
        return self.update(math.inf if t == 0.0 else 1.0 / t)  # NaN stays NaN

    def __repr__(self) -> str:
        return (
            f"DFRController(target_fps={self.target_fps:g}, damping={self.damping:g}, "
            f"min_scale={self.min_scale:g}, max_scale={self.max_scale:g}, scale={self._scale:.6g})"
        )
