"""The tile queue in the engine (``[balance] mode = "tiles"``): workers pull chunks, the master assembles.

Worker side (:func:`draw_chunks`, called for a ``Draw`` that carries ``tiles``): the worker first
takes the chunks its task already owns in this frame (a killed predecessor's claims; none
otherwise), then claims one chunk at a time from the shared counter (``parallel.tilequeue``) and
draws it, until none are left. Each draw ends with the renderer's ``finish``, so a worker claims its
next chunk only when the last one is done: the faster worker takes more.

* ``2d``: every tile is drawn exactly as a ``2d`` task draws its viewport (the full frame's
  projection in a full-size framebuffer, scissored: bit-identical to the single context), read
  back and copied to its own place in the worker's colour slot, which is laid out as the whole eye
  image. The reply's ROI is then the whole eye image and ``chunks`` says which tiles the slot
  holds; the master's region tables (one region per tile, its owner the one task: :func:`tile_composite`)
  copy each tile from its owner's slot through the ordinary compositing kernel, so no Python loop
  runs per tile on the master and direct send works unchanged.
* ``db``: all the worker's leaf chunks are drawn into one framebuffer (cleared once) and read back
  once, the union of their ROIs; depth compositing across workers stays as it is, and every leaf
  is drawn exactly once per frame.

Master side (:class:`TileScheduler`): the chunks of each render size, the queue, the reset before
each frame and the check that the replies name every chunk exactly once.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from parrender.balance.tiles import TileChunks, TileFrame, chunks_for, near_order
from parrender.parallel.compositing.tables import CompositeTables, FrameComposite
from parrender.parallel.faults import check_faults
from parrender.parallel.messages import Drawn
from parrender.parallel.pixels import color_pixel
from parrender.parallel.stats import TaskFrameStats
from parrender.parallel.tilequeue import TileQueue
from parrender.render.levels import sum_levels


def tile_matrices(full, rect) -> object:
    """The matrices of tile ``rect = (x, y, w, h)`` of the eye image whose whole-frame matrices are
    ``full`` (``render.camera.FrameMatrices`` with no viewport): what ``frame_matrices(...,
    viewport=rect)`` returns, without recomputing the view and near/far (the frame's jitter included)."""
    from parrender.render.camera import jitter_projection, sub_frustum

    width, height = full.size
    vp = tuple(int(v) for v in rect)
    frustum = sub_frustum(full.frustum, width, height, vp)
    projection = jitter_projection(frustum.matrix(), full.jitter, (vp[2], vp[3]))
    return dataclasses.replace(
        full,
        projection=projection,
        frustum=frustum,
        size=(vp[2], vp[3]),
        viewport=vp,
        full_size=(width, height),
        full_projection=full.projection,
    )


def _chunk_order(queue: TileQueue, task: int, frame_id: int, order: np.ndarray):
    """The chunks this worker draws: those its task owns already, then each newly claimed one (the
    queue counts claims; the frame's ``order`` says which chunk the k-th claim is)."""
    yield from (int(order[k]) for k in queue.adopt(task, frame_id))
    while True:
        k = queue.claim(task, frame_id)
        if k < 0:
            return
        yield int(order[k])


def draw_chunks(state, spec, message, demo_color, depth_scratch, faults) -> Drawn:
    """Draw the chunks this worker pulls for ``message`` (a ``Draw`` with ``tiles``) into its slots."""
    tiles: TileChunks = message.tiles.chunks
    frame_id, full = message.frame_id, message.matrices
    queue: TileQueue = spec.tile_queue
    if queue is None:
        raise RuntimeError("a tile-queue frame reached a worker started without the queue")
    t0 = time.perf_counter()
    stats = TaskFrameStats()
    drawn: list[int] = []
    width, height = full.size
    renderer = (
        state.renderer_for((float(tiles.ranges[:, 0].min()), float(tiles.ranges[:, 1].max())))
        if tiles.count
        else state.renderer
    )
    union = [width, height, 0, 0]  # x0, y0, x1, y1 of the DB chunks' ROIs
    if tiles.mode == "2d":
        slot = state.memory.layers_color[spec.index, : width * height].reshape(height, width)
        tile_px = int((tiles.rects[:, 2] * tiles.rects[:, 3]).max()) if tiles.count else 0
        scratch = np.empty(tile_px, np.uint32)
        background = np.uint32(color_pixel(spec.settings.background))
    for chunk in _chunk_order(queue, spec.index, frame_id, message.tiles.order):
        if tiles.mode == "2d":
            x, y, w, h = (int(v) for v in tiles.rects[chunk])
            result = renderer.render(
                tile_matrices(full, (x, y, w, h)),
                size=(w, h),
                db_range=tuple(tiles.ranges[chunk]),
                demo_color=demo_color,
            )
            t_read = time.perf_counter()
            if result.leaf_count:
                pixels = scratch[: w * h]
                renderer.read_into(pixels.view(np.uint8))
                slot[y : y + h, x : x + w] = pixels.reshape(h, w)
            else:  # nothing in this tile: the background, without a readback
                slot[y : y + h, x : x + w] = background
            stats.readback += time.perf_counter() - t_read
            stats.roi_pixels += w * h
        else:
            result = renderer.render(
                full,
                size=(width, height),
                db_range=tuple(tiles.ranges[chunk]),
                demo_color=demo_color,
                clear=not drawn,
            )
            rx, ry, rw, rh = result.roi
            if rw and rh:
                union = [min(union[0], rx), min(union[1], ry), max(union[2], rx + rw), max(union[3], ry + rh)]
        drawn.append(chunk)
        stats.cull += result.timings.get("cull", 0.0)
        stats.clear += result.timings.get("clear", 0.0)
        stats.draw += result.timings.get("draw", 0.0)
        stats.leaves += int(result.leaf_count)
        stats.triangles += int(result.triangle_count)
        stats.level_nodes = sum_levels((stats.level_nodes, result.level_nodes))
        stats.level_triangles = sum_levels((stats.level_triangles, result.level_triangles))
        if len(drawn) == 1:
            # a test's fault here kills the worker holding a drawn chunk it has not reported
            check_faults(faults, spec, "tile", frame_id)
    if tiles.mode == "2d":
        roi = (0, 0, width, height) if drawn else (0, 0, 0, 0)
    else:
        x0, y0, x1, y1 = union
        roi = (x0, y0, x1 - x0, y1 - y0) if drawn and x1 > x0 and y1 > y0 else (0, 0, 0, 0)
        t_read = time.perf_counter()
        stats.quantize = _read_depth_chunks(renderer, state.memory, spec, roi, depth_scratch)
        stats.readback = time.perf_counter() - t_read
        stats.roi_pixels = roi[2] * roi[3]
    stats.busy = time.perf_counter() - t0
    return Drawn(frame_id, roi, stats, tuple(drawn))


def _read_depth_chunks(renderer, memory, spec, roi, depth_scratch) -> float | None:
    """Read the DB chunks' ROI into the task's colour and depth slots (unorm16: through the float
    scratch, then quantised); the quantising seconds, or None without unorm16."""
    pixels = roi[2] * roi[3]
    if not pixels:
        return None if depth_scratch is None else 0.0
    color = memory.color_slot(spec.index, pixels)
    if spec.depth_slot < 0:
        renderer.read_into(color, None, roi=roi)
        return None
    if depth_scratch is None:
        renderer.read_into(color, memory.depth_slot(spec.depth_slot, pixels), roi=roi)
        return None
    from parrender.parallel.compositing.kernels import quantize_depth_unorm16

    renderer.read_into(color, depth_scratch[:pixels], roi=roi)
    t0 = time.perf_counter()
    quantize_depth_unorm16(depth_scratch[:pixels], memory.depth_slot(spec.depth_slot, pixels))
    return time.perf_counter() - t0


def tile_composite(
    chunks: TileChunks, owners: np.ndarray, base: CompositeTables, depth_slots, background: int
) -> FrameComposite:
    """The region tables of a 2D tile frame: one region per tile, copied from its owner's slot.

    ``base`` holds the same tiles, validated once for the size (:meth:`TileScheduler.tables`); only
    the owners change from frame to frame, so the per-frame tables take them without the
    validation's all-pairs overlap test.
    """
    owners = np.asarray(owners, dtype=np.int64)
    if owners.shape != (chunks.count,) or (
        owners.size and (owners.min() < 0 or owners.max() >= base.n_tasks)
    ):
        raise ValueError(f"owners must be {chunks.count} task indices in [0, {base.n_tasks})")
    return FrameComposite(base.with_tasks(owners), depth_slots, background)


class TileScheduler:
    """The master's half of the tile queue for one engine: chunks per render size, the shared queue."""

    def __init__(self, config, tree):
        self.settings = config.balance
        self.mode = config.compound.mode
        self.leaf_starts = np.asarray(tree.leaf_starts, dtype=np.float64)
        self.leaf_node = np.asarray(tree.leaf_node)
        self.node_center = np.asarray(tree.node_center, dtype=np.float64)
        self.node_radius = np.asarray(tree.node_radius, dtype=np.float64)
        self.queue: TileQueue | None = None
        self.last: TileFrame | None = None  # the frame last begun
        self._sized: dict[tuple[int, int], tuple[TileChunks, CompositeTables | None]] = {}

    def chunks(self, plan) -> TileChunks:
        """The chunks of ``plan``'s (mono) eye image at its size, built once per size."""
        return self._for(plan)[0]

    def _for(self, plan):
        eye = plan.eyes[0]
        key = tuple(eye.size)
        if key not in self._sized:
            chunks = chunks_for(
                self.mode,
                (0, 0, *eye.size),
                (0.0, 1.0),
                self.leaf_starts,
                self.settings.tile_size,
                self.settings.leaves_per_chunk,
            )
            tables = None
            if self.mode == "2d":
                width, height = plan.output_size
                tables = CompositeTables.from_lists(
                    [tuple(r) for r in chunks.rects],
                    [[0]] * chunks.count,
                    [eye.offset] * chunks.count,
                    [eye.mask] * chunks.count,
                    n_tasks=len(plan.tasks),
                    out_shape=(height, width),
                )
            self._sized[key] = (chunks, tables)
        return self._sized[key]

    def open(self) -> TileQueue:
        """Create the shared queue (the engine's start, before any worker spawns)."""
        if self.queue is None:
            self.queue = TileQueue.create()
        return self.queue

    def begin(self, frame_id: int, plan, view) -> TileFrame:
        """Reset the queue for frame ``frame_id`` (no worker is drawing); the frame's chunks and their order.

        DB chunks go out nearest first (``view``: the frame's view matrix; a chunk is as near as its
        nearest leaf's bounding sphere, the renderer's own front-to-back measure), so every worker
        draws its chunks roughly front to back and the depth test rejects what they hide, as one
        context drawing its leaves front to back does. Tiles go out row-major.
        """
        chunks = self.chunks(plan)
        if chunks.mode == "db" and chunks.count:
            view = np.asarray(view, dtype=np.float64)
            nodes = self.leaf_node
            near = -(self.node_center[nodes] @ view[2, :3] + view[2, 3]) - self.node_radius[nodes]
            order = near_order(np.minimum.reduceat(near, chunks.blocks[:, 0]))
        else:
            order = np.arange(chunks.count, dtype=np.int64)
        self.queue.reset(frame_id, chunks.count)
        self.last = TileFrame(chunks, order)
        return self.last

    def owners(self, chunks: TileChunks, replies: dict) -> np.ndarray:
        """Each chunk's task from the workers' replies; ``RuntimeError`` unless every chunk is named exactly once."""
        owners = np.full(chunks.count, -1, dtype=np.int64)
        for index, reply in replies.items():
            drawn = np.asarray(reply.chunks, dtype=np.int64)
            if drawn.size and (
                drawn.min() < 0
                or drawn.max() >= chunks.count
                or np.any(owners[drawn] >= 0)
                or len(np.unique(drawn)) != drawn.size
            ):
                raise RuntimeError(
                    f"tile queue: worker {index} reports chunks another worker drew, or none that exist"
                )
            owners[drawn] = index
        missing = np.flatnonzero(owners < 0)
        if missing.size:
            raise RuntimeError(
                f"tile queue: {missing.size} of {chunks.count} chunks drawn by no worker "
                f"(first: {int(missing[0])})"
            )
        return owners

    def jobs_2d(
        self, plan, chunks: TileChunks, owners: np.ndarray, depth_slots, background: int
    ) -> FrameComposite:
        """The copy regions of a 2D tile frame (every tile from its owner's slot)."""
        return tile_composite(chunks, owners, self._for(plan)[1], depth_slots, background)

    def close(self) -> None:
        """Release the queue's memory (this process's hold on it)."""
        if self.queue is not None:
            self.queue.close()
