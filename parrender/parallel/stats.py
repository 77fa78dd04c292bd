"""Typed per-task statistics of one frame: what a worker (or the in-process target) reports.

Times are seconds on the reporting process's clock. The engine fills in ``composite`` for
direct-send (the rows that worker composited); ``quantize`` is set only when the worker
quantizes its depth to unorm16 (that pass's share of ``readback``); ``upload`` and its bytes only
when a worker re-uploaded leaves before the frame's draw (``parallel.worker``). ``level_nodes`` and
``level_triangles`` count what the task drew per tree depth (``render.levels``: index 0 the root),
so the detail cut shows per task; under DB each node is drawn by one task only, so the tasks' counts
add up to the single context's.
"""

from __future__ import annotations

from dataclasses import dataclass

TIME_FIELDS = ("cull", "clear", "draw", "readback", "busy", "composite", "quantize")
"""The per-task time figures (seconds), in pipeline order."""


@dataclass
class TaskFrameStats:
    """One task's figures for one frame."""

    cull: float = 0.0
    clear: float = 0.0
    draw: float = 0.0
    readback: float = 0.0
    busy: float = 0.0  # draw start to readback end, as seen by the task itself
    leaves: int = 0
    triangles: int = 0
    roi_pixels: int = 0
    composite: float = 0.0
    quantize: float | None = None
    # a DB worker's re-upload before this frame's draw (its range reached leaves it did not hold):
    # seconds, GPU bytes uploaded and the process's resident bytes after it; 0 when none
    upload: float = 0.0
    upload_bytes: int = 0
    resident_bytes: int = 0
    # per tree depth (0 = the root): draw items (coarse nodes or leaves) and their triangles drawn
    level_nodes: tuple[int, ...] = ()
    level_triangles: tuple[int, ...] = ()

    def get(self, key: str, default=0.0):
        """The figure ``key`` (``default`` when it is unset), for code that reads figures by name."""
        value = getattr(self, key, None)
        return default if value is None else value
