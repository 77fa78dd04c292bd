"""Anti-aliasing around a frame target: ``--aa N`` as N jittered frames accumulated, or idle AA.

``AntiAliased(target, samples, idle)`` wraps an ``Engine`` or an ``InProcessTarget`` and looks
like one to a frame loop (``run_benchmark``, ``trade``, ``render -c``): ``render(camera)`` returns
the displayed frame and ``last_timings`` its ``FrameTimings``, with ``samples`` the number of
jittered frames averaged into it; everything else is the wrapped target's.

* ``idle=False``: every frame renders all ``samples`` jittered frames (``render.samples``; sample 0
  the pixel centre) through the target and the master averages them (``render.accumulate``: uint32
  sums, rounded half up). The frame's timings are the sums over its samples (each stage and each
  worker's figures), so the cost of accuracy shows per stage; the frame's ``total`` is the whole
  call, accumulation included.
* ``idle=True``: eqPly's idle anti-aliasing (``render.accumulate.IdleAA``): one sample per frame,
  accumulated while the camera holds still; any camera change restarts at the aliased centre
  sample. Once the view has all its samples, frames render nothing and show the final image: their
  timings have no worker figures (every task None) and ``total`` is the time to hand the image out.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Self

import numpy as np

from parrender.measure.inprocess import OneFrameInFlight
from parrender.parallel.stats import TIME_FIELDS, TaskFrameStats
from parrender.render.levels import sum_levels

FRAME_TIME_FIELDS = ("send", "render_wait", "composite", "assemble", "sync", "upscale")
"""The ``FrameTimings`` stages summed over a frame's samples (``total`` is the wrapper's own wall time)."""
COUNT_FIELDS = ("leaves", "triangles", "roi_pixels")
"""The per-task counts summed over a frame's samples: the work (and the bytes) of the displayed frame."""
LEVEL_FIELDS = ("level_nodes", "level_triangles")
"""The per-task counts per tree depth, summed level by level over a frame's samples likewise."""


def combine_timings(parts: list, total: float, samples: int):
    """One ``FrameTimings`` for a displayed frame made of the sub-frames ``parts`` (in order).

    Stages and each task's time figures and counts are summed; the rest (frame id, scale, render
    size, shares) is the last sub-frame's; ``samples`` and ``total`` are the displayed frame's.
    """
    last = parts[-1]
    sums = {key: float(sum(getattr(p, key) for p in parts)) for key in FRAME_TIME_FIELDS}
    workers: list[TaskFrameStats | None] = []
    for index in range(len(last.workers)):
        stats = [p.workers[index] for p in parts if index < len(p.workers) and p.workers[index] is not None]
        if not stats:
            workers.append(None)
            continue
        fields = {key: float(sum(s.get(key) for s in stats)) for key in TIME_FIELDS if key != "quantize"}
        fields.update({key: int(sum(getattr(s, key) for s in stats)) for key in COUNT_FIELDS})
        for key in LEVEL_FIELDS:
            fields[key] = sum_levels(getattr(s, key) for s in stats)
        quantize = [s.quantize for s in stats if s.quantize is not None]
        workers.append(TaskFrameStats(**fields, quantize=float(sum(quantize)) if quantize else None))
    restarts = int(sum(getattr(p, "restarts", 0) for p in parts))
    return dataclasses.replace(last, total=total, samples=samples, restarts=restarts, workers=workers, **sums)


class AntiAliased(OneFrameInFlight):
    """A frame target whose frames average ``samples`` jittered renders (see the module docstring).

    One displayed frame is in flight at a time (``OneFrameInFlight``): it waits for all its samples,
    which go through the wrapped target (a pipeline's too) one after another."""

    def __init__(self, target, samples: int, idle: bool = False):
        """Wrap ``target`` (started or not); ``samples`` from 1 to ``render.samples.MAX_SAMPLES``."""
        from parrender.render.accumulate import Accumulator, IdleAA
        from parrender.render.samples import sample_offsets

        self.target = target
        self.samples = int(samples)
        self.idle = IdleAA(self.samples) if idle else None
        self.offsets = [(float(dx), float(dy)) for dx, dy in sample_offsets(self.samples)]
        self._accumulator_type = Accumulator
        self._acc = None
        self.last_timings = None

    def __getattr__(self, name):
        # everything a frame loop reads besides render/last_timings is the wrapped target's
        if name == "target":
            raise AttributeError(name)
        return getattr(self.target, name)

    def start(self) -> AntiAliased:
        """Start the wrapped target."""
        self.target.start()
        return self

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.target.__exit__(*exc)

    def render(self, camera, copy: bool = True, jitter=(0.0, 0.0)) -> np.ndarray:
        """The displayed frame of ``camera`` (a reused buffer unless ``copy``); ``last_timings`` says its cost.

        ``jitter`` moves the whole sample pattern (the view's idle anti-aliasing refines an N-sample
        frame this way); it must be zero under idle AA, which picks its own offsets."""
        t0 = time.perf_counter()
        if self.idle is not None:
            if tuple(jitter) != (0.0, 0.0):
                raise ValueError("idle anti-aliasing chooses its own jitter")
            return self._render_idle(camera, copy, t0)
        parts = []
        for dx, dy in self.offsets:
            image = self.target.render(camera, copy=False, jitter=(dx + jitter[0], dy + jitter[1]))
            parts.append(self.target.last_timings)
            if self._acc is None or self._acc.shape != image.shape:
                self._acc = self._accumulator_type(image.shape)
            if len(parts) == 1:
                self._acc.reset()
            self._acc.add(image)
        out = self._acc.image(copy=copy)
        self.last_timings = combine_timings(parts, time.perf_counter() - t0, self.samples)
        return out

    def _render_idle(self, camera, copy: bool, t0: float) -> np.ndarray:
        idle = self.idle
        jitter = idle.begin(camera)
        if jitter is None:
            # the still view is final: nothing to render, the frame shows the finished average
            out = idle.image(copy=copy)
            last = self.last_timings
            self.last_timings = dataclasses.replace(
                last,
                total=time.perf_counter() - t0,
                samples=idle.count,
                restarts=0,
                workers=[None] * len(last.workers),
                **{key: 0.0 for key in FRAME_TIME_FIELDS},
            )
            return out
        image = self.target.render(camera, copy=False, jitter=jitter)
        part = self.target.last_timings
        idle.add(image)
        out = idle.image(copy=copy)
        self.last_timings = dataclasses.replace(part, total=time.perf_counter() - t0, samples=idle.count)
        return out


def sample_counts(frames) -> dict:
    """What the displayed frames of a run had: per-frame samples, their median/min/max, frames that rendered."""
    counts = [int(getattr(rec.timings, "samples", 1)) for rec in frames]
    rendered = sum(1 for rec in frames if any(w is not None for w in rec.timings.workers))
    if not counts:
        return {"samples": [], "median": None, "min": None, "max": None, "rendered_frames": 0}
    return {
        "samples": counts,
        "median": float(np.median(counts)),
        "min": min(counts),
        "max": max(counts),
        "rendered_frames": rendered,
    }
