"""The worker process: one EGL context, one task, rendering into shared memory every frame.

Started by the engine with the ``spawn`` method (EGL contexts and fork do not mix). The worker
loads the tree from the memory-mapped cache, uploads only the leaves its DB range can draw, and
then serves messages from the master over a pipe:

``("frame", frame_id, matrices)``
    cull, draw, read the ROI back into its shared-memory slot;
    replies ``("done", frame_id, roi_in_eye_image, stats)``.
``("composite", frame_id, rois, rows)``
    direct-send: composite output rows ``rows`` from every task's layer; replies ``("composited", ...)``.
``("ping", n)``
    replies ``("pong", n)`` (measures the bare synchronisation cost).
``("stop",)``
    exits.

A worker never outlives its master: a closed pipe (the master died) ends the loop. SIGINT is
ignored so that Ctrl-C reaches only the master, which then stops the workers in order.
"""

from __future__ import annotations

import os
import signal
import time
import traceback
from dataclasses import dataclass


@dataclass(frozen=True)
class WorkerSpec:
    """Everything a worker needs at start-up (picklable; sent once)."""

    index: int
    task: object  # decomp.compound.Task
    cache_path: str
    cache_file_id: tuple | None  # the exact cache file the master loaded (a rebuilt one is refused)
    segment_name: str
    layout: object  # parallel.shm.BufferLayout
    settings: object  # render.renderer.RenderSettings
    lp_num_threads: int
    region_tables: dict  # numpy arrays for direct-send compositing (all regions)
    background: int  # packed RGBA of the clear colour
    worker_count: int
    demo: bool


def leaf_share(tree, db_range: tuple[float, float]) -> tuple[int, int]:
    """The contiguous leaf block a DB range draws: leaves whose range start lies in [start, end).

    This is eqPly's rule (a leaf is drawn by the range holding its start), so the shares of a
    partition of [0, 1) are disjoint and together hold every leaf.
    """
    import numpy as np

    starts = np.asarray(tree.node_range[tree.leaf_node, 0])
    first = int(np.searchsorted(starts, db_range[0], side="left"))
    end = int(np.searchsorted(starts, db_range[1], side="left")) if db_range[1] < 1.0 else len(starts)
    return first, max(first, end)


def resident_bytes() -> int:
    """This process's resident set size in bytes (Linux ``/proc``), or 0 where unavailable."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def worker_main(spec: WorkerSpec, conn) -> None:
    """Entry point of a worker process."""
    # Before the GL driver loads: llvmpipe reads its thread count once, at context creation.
    os.environ["LP_NUM_THREADS"] = str(spec.lp_num_threads)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        state = _start(spec)
    except BaseException as exc:  # noqa: BLE001 - every start-up failure is reported to the master
        _send(conn, ("error", -1, f"worker {spec.index} failed to start: {_describe(exc)}"))
        return
    _send(conn, ("ready", state.info))
    try:
        _serve(spec, state, conn)
    except (EOFError, BrokenPipeError, ConnectionResetError):
        pass  # the master is gone: exit quietly, it owns the cleanup
    finally:
        state.close()


def _describe(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}"
    if os.environ.get("PARRENDER_DEBUG"):
        text += "\n" + traceback.format_exc()
    return text


def _send(conn, message) -> None:
    try:
        conn.send(message)
    except (BrokenPipeError, EOFError, OSError):
        pass


class _State:
    def __init__(self, memory, tree, renderer, ctx, info, leaf_range):
        self.memory = memory
        self.tree = tree
        self.renderer = renderer
        self.ctx = ctx
        self.info = info
        self.leaf_range = leaf_range

    def close(self) -> None:
        self.renderer = None
        if self.ctx is not None:
            try:
                self.ctx.release()
            except Exception:  # noqa: BLE001 - best effort at exit
                pass
        self.memory.close()


def _start(spec: WorkerSpec) -> _State:
    t0 = time.perf_counter()
    from parrender.mesh.cache import Expect, load_tree
    from parrender.parallel.compositing import composite_rows  # noqa: F401 - loads the cached kernel now
    from parrender.parallel.shm import FrameMemory
    from parrender.render.context import context_info, create_context
    from parrender.render.renderer import Renderer

    t_import = time.perf_counter()
    memory = FrameMemory.attach(spec.segment_name, spec.layout)
    # The master verified this file; the worker checks only that it is that very file, intact in length.
    tree = load_tree(spec.cache_path, expect=Expect(producer=False, file_id=spec.cache_file_id), verify="header")
    leaf_range = leaf_share(tree, spec.task.db_range)
    t_load = time.perf_counter()
    ctx = create_context(spec.task.device)
    t_ctx = time.perf_counter()
    renderer = Renderer(ctx, tree, spec.settings, leaf_range=leaf_range)
    t_upload = time.perf_counter()
    gl = context_info(ctx)
    info = {
        "pid": os.getpid(),
        "index": spec.index,
        "leaf_range": leaf_range,
        "uploaded_triangles": int(renderer.uploaded_triangles),
        "uploaded_vertices": int(renderer.uploaded_vertices),
        "gpu_bytes": int(renderer.gpu_bytes),
        "resident_bytes": resident_bytes(),
        "gl": gl,
        "lp_num_threads": spec.lp_num_threads,
        "startup": {
            "import_s": t_import - t0,
            "load_s": t_load - t_import,
            "context_s": t_ctx - t_load,
            "upload_s": t_upload - t_ctx,
        },
    }
    return _State(memory, tree, renderer, ctx, info, leaf_range)


def _serve(spec: WorkerSpec, state: _State, conn) -> None:
    import numpy as np

    from parrender.parallel.compositing import composite_rows, split_rows

    task = spec.task
    memory = state.memory
    renderer = state.renderer
    depth_slot = int(spec.region_tables["task_depth_slot"][spec.index])
    tables = spec.region_tables
    rows = split_rows(spec.layout.output_size[1], spec.worker_count)[spec.index]
    demo_color = task.demo_color if spec.demo else None
    vx, vy = task.viewport[:2]
    while True:
        message = conn.recv()
        kind = message[0]
        if kind == "frame":
            _, frame_id, matrices = message
            try:
                stats, roi = _render(renderer, memory, spec, matrices, depth_slot, demo_color)
            except Exception as exc:  # noqa: BLE001 - reported, then the worker exits
                _send(conn, ("error", frame_id, f"worker {spec.index} failed in frame {frame_id}: {_describe(exc)}"))
                return
            x, y, w, h = roi
            conn.send(("done", frame_id, (vx + x, vy + y, w, h), stats))
        elif kind == "composite":
            _, frame_id, rois = message
            t0 = time.perf_counter()
            try:
                composite_rows(
                    memory.output, memory.layers_color, memory.layers_depth, tables["region_rects"],
                    tables["region_offsets"], tables["region_masks"], tables["region_task_ptr"],
                    tables["region_tasks"], tables["task_depth_slot"], rois, np.uint32(spec.background),
                    rows[0], rows[1],
                )  # fmt: skip
            except Exception as exc:  # noqa: BLE001
                _send(conn, ("error", frame_id, f"worker {spec.index} failed compositing frame {frame_id}: {_describe(exc)}"))
                return
            conn.send(("composited", frame_id, time.perf_counter() - t0))
        elif kind == "ping":
            conn.send(("pong", message[1]))
        elif kind == "stop":
            return
        else:
            _send(conn, ("error", -1, f"worker {spec.index}: unknown message {kind!r}"))
            return


def _render(renderer, memory, spec: WorkerSpec, matrices, depth_slot: int, demo_color):
    """Draw one frame of the task and read its ROI straight into the shared slots."""
    t0 = time.perf_counter()
    _, _, vw, vh = spec.task.viewport
    result = renderer.render(matrices, size=(vw, vh), db_range=spec.task.db_range, demo_color=demo_color)
    t_draw = time.perf_counter()
    x, y, w, h = result.roi
    pixels = w * h
    if pixels:
        color = memory.color_slot(spec.index, pixels)
        depth = memory.depth_slot(depth_slot, pixels) if depth_slot >= 0 else None
        renderer.read_into(color, depth, roi=result.roi)
    t_read = time.perf_counter()
    stats = {
        "cull": result.timings.get("cull", 0.0),
        "draw": result.timings.get("draw", t_draw - t0),
        "readback": t_read - t_draw,
        "busy": t_read - t0,
        "leaves": result.leaf_count,
        "triangles": result.triangle_count,
        "roi_pixels": pixels,
    }
    return stats, result.roi
