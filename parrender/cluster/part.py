"""One rank's part of a cluster frame: which tasks it runs, and how it renders them into a ``RankImage``.

Every rank compiles the same plan of the whole compound (``compile_plan``), then keeps the tasks
whose node is its rank (``cluster.config.task_nodes``). Its part is

* nothing: the rank takes part in compositing with an empty image (background at the far depth);
* one task: the rank renders it itself, in its own context (``render.single.render_frame``, the
  same code as a worker), and places the tile in a whole-frame image;
* several tasks: the rank runs the local engine on them (its own workers and shared memory), on
  :func:`part_plan`, the global plan restricted to its tasks, in which every task transfers depth
  and the regions nobody on this rank covers are background; the engine's colour and its composited
  depth (``Engine.composited_depth``) make the image.

Either way the rank's image is the whole output frame with its part's colour and depth, so
depth-min over all ranks' images (the inter-rank strategies) is the frame: 2D tiles do not overlap
(elsewhere a rank holds the far depth), DB ranges meet by depth, as inside one engine.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Self

import numpy as np

from parrender.decomp.compound import Plan
from parrender.decomp.regions import Region
from parrender.decomp.share import CompositeOp


@dataclass(frozen=True)
class RankPart:
    """The tasks one rank runs (indices into the global plan) and the plan of just those tasks."""

    rank: int
    tasks: tuple[int, ...]
    plan: Plan

    @property
    def kind(self) -> str:
        """``empty`` (composites only), ``task`` (renders in-process) or ``engine`` (local workers)."""
        return "empty" if not self.tasks else "task" if len(self.tasks) == 1 else "engine"


def part_plan(plan: Plan, tasks: tuple[int, ...]) -> Plan:
    """``plan`` restricted to ``tasks`` (renumbered 0..n-1 in order), every one transferring depth.

    The regions are the global plan's, each listing only the kept tasks that cover it: several are
    depth-composited (they came from one depth-composited region: a copying compound's children
    never cover the same pixel), one is copied, none leaves the region background. So the part
    plan's output covers the whole frame, as the engine's kernel expects.
    """
    renumber = {old: new for new, old in enumerate(tasks)}
    kept = tuple(
        dataclasses.replace(plan.tasks[old], index=new, needs_depth=True) for new, old in enumerate(tasks)
    )
    regions = []
    for region in plan.regions:
        mine = tuple(renumber[t] for t in region.tasks if t in renumber)
        op = CompositeOp.DEPTH_MIN if len(mine) > 1 else CompositeOp.COPY
        regions.append(Region(region.eye_index, region.rect, mine, op))
    return dataclasses.replace(plan, tasks=kept, regions=tuple(regions))


def rank_part(plan: Plan, ranks: tuple[int, ...], rank: int) -> RankPart:
    """The part of ``rank`` given every task's rank (``ranks[t]``, in the plan's task order)."""
    tasks = tuple(t for t, r in enumerate(ranks) if r == rank)
    return RankPart(rank, tasks, part_plan(plan, tasks))


@dataclass
class PartTimings:
    """What rendering one rank's part of one frame took (seconds, this rank's clock)."""

    render: float = 0.0  # the whole part: draw, readback, and for an engine part its compositing
    depth: float = 0.0  # the part's composited depth (engine parts) or placing the tile (task parts)
    workers: list = dataclasses.field(default_factory=list)  # an engine part's FrameTimings.workers


class PartRenderer:
    """Renders one rank's part of every frame into a whole-frame ``RankImage`` (see the module docstring).

    ``depth_dtype`` is the depth the ranks exchange (``float32`` or ``uint16``, the config's
    ``depth_transfer``). Use as a context manager: ``close`` stops an engine part's workers and
    releases its shared memory.
    """

    def __init__(self, part: RankPart, config, model, settings, background: int, depth_dtype: str):
        self.part = part
        self.config = config
        self.model = model
        self.settings = settings
        self.background = int(background)
        self.depth_dtype = np.dtype(depth_dtype)
        width, height = part.plan.output_size
        self.color = np.full((height, width), self.background, dtype=np.uint32)
        from parrender.parallel.compositing.depth import far_value

        self.far = far_value(self.depth_dtype)
        self.depth = np.full((height, width), self.far, dtype=self.depth_dtype)
        self.engine = None
        self.share = part.plan.tasks[0].share if part.kind == "task" else None  # a task part's current share
        self.startup_s = 0.0
        self.last = PartTimings()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        """Start an engine part's workers (a task part makes its context on its first frame)."""
        t0 = time.perf_counter()
        if self.part.kind == "engine":
            from parrender.parallel.engine import Engine

            self.engine = Engine(
                self.config,
                self.model,
                size=self.part.plan.output_size,
                settings=self.settings,
                plan=self.part.plan,
            )
            self.engine.start()
        self.startup_s = time.perf_counter() - t0

    def close(self) -> None:
        """Stop the local engine, if any (idempotent)."""
        if self.engine is not None:
            self.engine.close()

    @property
    def worker_pids(self) -> list[int]:
        """This rank's engine workers (empty for a task or empty part)."""
        if self.engine is None:
            return []
        return [p.pid for p in self.engine.processes if p is not None]

    def apply_shares(self, shares) -> None:
        """Render the next frames with every task's share replaced by ``shares`` (the global plan's
        tasks, in plan order: the load equalizer between ranks); this rank keeps its task's. Only a
        task part takes a moved share (``cluster.balance``); an empty part has none."""
        if self.part.kind == "engine":
            raise ValueError(
                "a rank running a local engine does not take shares from the equalizer between ranks"
            )
        if self.part.kind == "task":
            self.share = shares[self.part.tasks[0]]

    def render(self, camera):
        """This rank's ``RankImage`` of ``camera``'s frame (its arrays are reused by the next frame)."""
        from parrender.cluster.compositing.base import RankImage

        t0 = time.perf_counter()
        timings = PartTimings()
        if self.part.kind == "engine":
            rgba = self.engine.render(camera, copy=False)
            self.color = rgba.view(np.uint32).reshape(rgba.shape[0], rgba.shape[1])
            t1 = time.perf_counter()
            self.engine.composited_depth(self.depth)
            timings.depth = time.perf_counter() - t1
            timings.workers = list(self.engine.last_timings.workers)
            roi = self._engine_roi()
        elif self.part.kind == "task":
            roi, timings.depth = self._render_task(camera)
        else:
            roi = (0, 0, 0, 0)
        timings.render = time.perf_counter() - t0
        self.last = timings
        return RankImage(self.color, self.depth, roi, self.background)

    def _engine_roi(self) -> tuple[int, int, int, int]:
        """The union of the engine tasks' ROIs, in output pixels."""
        plan = self.part.plan
        boxes = []
        for t, (x, y, w, h) in zip(plan.tasks, self.engine.last_rois):
            if w > 0 and h > 0:
                ox, oy = plan.eyes[t.share.eye_index].offset
                boxes.append((x + ox, y + oy, x + ox + w, y + oy + h))
        return _union(boxes)

    def _render_task(self, camera) -> tuple[tuple[int, int, int, int], float]:
        """Render the one task in this process; place its tile; (its ROI in output pixels, placing seconds)."""
        from parrender.render.single import render_frame

        share = self.share
        eye = self.part.plan.eyes[share.eye_index]
        frame = render_frame(
            self.model.tree,
            camera,
            size=eye.size,
            settings=self.settings,
            viewport=share.viewport,
            eye=share.eye,
            db_range=share.db_range,
            eye_base=self.config.eye_base,
        )
        t0 = time.perf_counter()
        x, y, w, h = frame.result.roi  # tile pixels; outside it the tile is background
        vx, vy = share.viewport[:2]
        ox, oy = eye.offset
        x0, y0 = ox + vx + x, oy + vy + y
        self.color.fill(self.background)
        self.depth.fill(self.far)
        if w > 0 and h > 0:
            tile = np.ascontiguousarray(frame.color).view(np.uint32).reshape(frame.color.shape[:2])
            self.color[y0 : y0 + h, x0 : x0 + w] = tile[y : y + h, x : x + w]
            depth = frame.depth[y : y + h, x : x + w]
            if self.depth_dtype == np.uint16:
                from parrender.parallel.compositing.kernels import quantize_depth_unorm16

                quantized = np.empty(depth.size, np.uint16)
                quantize_depth_unorm16(np.ascontiguousarray(depth).reshape(-1), quantized)
                self.depth[y0 : y0 + h, x0 : x0 + w] = quantized.reshape(h, w)
            else:
                self.depth[y0 : y0 + h, x0 : x0 + w] = depth
        return (x0, y0, max(w, 0), max(h, 0)) if w > 0 and h > 0 else (0, 0, 0, 0), time.perf_counter() - t0


def _union(boxes) -> tuple[int, int, int, int]:
    """The bounding ``(x, y, w, h)`` of ``(x0, y0, x1, y1)`` boxes ((0, 0, 0, 0) for none)."""
    if not boxes:
        return (0, 0, 0, 0)
    x0 = min(b[0] for b in boxes)
    y0 = min(b[1] for b in boxes)
    x1 = max(b[2] for b in boxes)
    y1 = max(b[3] for b in boxes)
    return (x0, y0, x1 - x0, y1 - y0)
