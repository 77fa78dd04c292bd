"""The frame-rate equalizer (after Equalizer's ``framerateEqualizer.cpp``): paces a time-multiplexed
pipeline's output at one smoothed interval instead of in bursts.

Without it a DPlex pipeline delivers frames as its phases finish: two phases that started close
together finish close together, then nothing comes for most of a frame time. Equalizer's equalizer
takes each child's frame time divided by its period (a child of period N contributes one frame in
every N), keeps the last ``max(period)`` samples (at most 100), averages them and caps the
compound's frame rate at ``1 / (average * 1.05)``. Here the cap is applied where the pipeline hands
a frame to its caller: a frame is released no earlier than the previous release plus that interval,
so frames come out evenly, just below the rate the phases sustain (the 5 % slowdown keeps the pacer
from falling behind the pipeline and bunching frames again). Equalizer drops the cap above 60 Hz
(vsync paces such rates anyway); nothing here is vsynced, so the cap always applies.

Pure arithmetic on times given by the caller; ``pipeline`` sleeps for ``wait``.
"""

from __future__ import annotations

from collections import deque

SLOWDOWN = 1.05
"""The paced interval over the measured one (Equalizer's ``SLOWDOWN``)."""

MAX_SAMPLES = 100
"""Most frame-time samples averaged (Equalizer's cap)."""


class FramerateEqualizer:
    """Smoothed release interval of a pipeline whose children have the given ``periods``."""

    def __init__(self, periods: list[int]):
        """One child per period; the average spans ``max(periods)`` samples, as Equalizer's does."""
        if not periods or any(int(p) < 1 for p in periods):
            raise ValueError(f"periods must be integers >= 1, got {periods!r}")
        self.samples: deque[float] = deque(maxlen=min(MAX_SAMPLES, max(int(p) for p in periods)))
        self.last_release: float | None = None
        self.frozen = False

    def observe(self, frame_seconds: float, period: int) -> None:
        """A child of ``period`` took ``frame_seconds`` (its submit to its image) for one frame."""
        if not self.frozen:
            self.samples.append(float(frame_seconds) / int(period))

    @property
    def interval(self) -> float | None:
        """The paced interval between two released frames (None before the first sample)."""
        if not self.samples:
            return None
        return SLOWDOWN * sum(self.samples) / len(self.samples)

    def wait(self, now: float) -> float:
        """Seconds to hold the frame ready at ``now`` before releasing it (0: release now)."""
        interval = self.interval
        if interval is None or self.last_release is None:
            return 0.0
        return max(0.0, self.last_release + interval - now)

    def released(self, at: float) -> None:
        """The frame went out at ``at`` (the next one is paced from here)."""
        self.last_release = at
