"""``bench --no-engine``: whole frames rendered in this process, to show what the engine itself costs."""

from __future__ import annotations

import time
from typing import Self

import numpy as np

from parrender.parallel.stats import TaskFrameStats


class OneFrameInFlight:
    """The frame loop's ``submit``/``collect`` for a target that renders only when asked: ``submit``
    holds the camera, ``collect`` renders it with the subclass's ``render(camera, copy)``."""

    frames_in_flight = 1
    _camera = None

    def submit(self, camera) -> None:
        """Hold ``camera`` for the next ``collect`` (nothing runs ahead)."""
        self._camera = camera

    def collect(self, copy: bool = True) -> np.ndarray:
        """Render the submitted camera's frame (see ``render``)."""
        camera, self._camera = self._camera, None
        if camera is None:
            raise RuntimeError("no frame submitted")
        return self.render(camera, copy)


class InProcessTarget(OneFrameInFlight):
    """Whole frames rendered in this process with one context and one reused renderer.

    Looks like an ``Engine`` to the frame loop (``settings``, ``start``/``with``, ``render``,
    ``last_timings``, ``startup_s``); as with the engine, construction is cheap and ``start``
    makes the context. Like a single engine worker it reads back only colour, into one
    preallocated frame (nothing composites by depth here); the pseudo-worker's readback is the
    rest of the call beyond cull, clear and draw, so it also holds the (tiny) matrix set-up.
    """

    def __init__(self, tree, size: tuple[int, int], settings):
        self.tree = tree
        self.size = tuple(size)
        self.settings = settings
        self.startup_s = 0.0
        self.gl: dict = {}
        self.last_timings = None
        self.ctx = None
        self.renderer = None
        self._frame_id = 0
        self._color = np.zeros((self.size[1], self.size[0], 4), dtype=np.uint8)

    def start(self) -> InProcessTarget:
        """Create the context and the renderer (uploads the model)."""
        from parrender.render.context import context_info
        from parrender.render.renderer import Renderer
        from parrender.render.single import default_context

        t0 = time.perf_counter()
        self.ctx = default_context()
        self.renderer = Renderer(self.ctx, self.tree, self.settings)
        self.startup_s = time.perf_counter() - t0
        self.gl = context_info(self.ctx)
        return self

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc) -> None:
        if self.renderer is not None:
            self.renderer.release()

    def render(self, camera, copy: bool = True, jitter=(0.0, 0.0)) -> np.ndarray:
        """Render one whole frame at sub-pixel ``jitter``; returns its (H, W, 4) uint8 color (a view
        of a reused buffer if not ``copy``)."""
        from parrender.parallel.engine import FrameTimings
        from parrender.render.camera import frame_matrices

        self._frame_id += 1
        t0 = time.perf_counter()
        width, height = self.size
        result = self.renderer.render(
            frame_matrices(camera, self.tree, width, height, jitter=jitter), size=self.size
        )
        self.renderer.read_into(self._color)
        total = time.perf_counter() - t0
        t = result.timings
        cull, clear, draw = (float(t.get(k, 0.0)) for k in ("cull", "clear", "draw"))
        _, _, w, h = result.roi
        worker = TaskFrameStats(
            cull=cull,
            clear=clear,
            draw=draw,
            readback=max(0.0, total - cull - clear - draw),
            busy=total,
            leaves=int(result.leaf_count),
            triangles=int(result.triangle_count),
            roi_pixels=int(w * h),
            level_nodes=result.level_nodes,
            level_triangles=result.level_triangles,
        )
        self.last_timings = FrameTimings(self._frame_id, total=total, render_wait=total, workers=[worker])
        return self._color.copy() if copy else self._color
