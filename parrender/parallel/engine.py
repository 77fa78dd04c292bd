"""The engine: N spawned worker processes render their tasks into shared memory; the master composites.

Usage::

    with Engine(config, model, size=(1280, 720)) as engine:
        image = engine.render(camera)       # (H, W, 4) uint8, rows top-down
        engine.last_timings                 # FrameTimings of that frame

Per frame the master computes each task's matrices (near/far fitted once to the model's bounding
sphere, so every DB worker's depth is comparable), sends them, and waits for every worker's
``done`` with a timeout while watching the process sentinels: a worker that dies is noticed at
once, a hung one when the frame timeout trips, and neither can hang the master. Compositing then
runs either in the master (``serial``) or in every worker on its own stripe of output rows
(``direct-send``), through the same kernel.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing as mp
import os
import time
import weakref
from dataclasses import dataclass, field
from multiprocessing.connection import wait

import numpy as np

from parrender.config import Config
from parrender.decomp.compound import Plan, compile_plan
from parrender.parallel.shm import BufferLayout, FrameMemory
from parrender.parallel.worker import WorkerSpec, worker_main

STOP_GRACE_S = 2.0


class EngineError(RuntimeError):
    """The engine cannot start or was used after closing."""


class WorkerError(EngineError):
    """A worker failed: it died, timed out, or reported an error. Names the worker and its task."""

    def __init__(self, message: str, worker: int | None = None, exitcode: int | None = None):
        super().__init__(message)
        self.worker = worker
        self.exitcode = exitcode


@dataclass
class FrameTimings:
    """Where the time of one frame went, in seconds (master clock), plus each worker's own figures."""

    frame_id: int
    total: float = 0.0
    send: float = 0.0
    render_wait: float = 0.0  # from the last send until the last worker's "done"
    composite: float = 0.0  # depth compositing (DB regions)
    assemble: float = 0.0  # copying single-task regions (2D tiles, eyes)
    sync: float = 0.0  # master-side cost beyond the slowest worker: messaging and scheduling
    workers: list[dict] = field(default_factory=list)

    def as_dict(self) -> dict:
        """Plain data for JSON."""
        return dataclasses.asdict(self)


def lp_threads_per_worker(workers: int, cores: int | None = None) -> int:
    """llvmpipe threads (``LP_NUM_THREADS``) for each of ``workers`` processes sharing ``cores`` cores.

    Never 0: ``LP_NUM_THREADS=0`` does rasterize on the calling thread alone, but it also drops
    llvmpipe's binned, threaded scene path and is 2-3x slower per triangle. Measured on 2 cores
    (blob-500k, 1280x720, phong, 30 frames): db-2 at 9.9 FPS with 0 threads per worker against
    13-16 with 1, 2 or 4 (no clear winner among those); 4 workers the same. So each worker gets
    its fair share of the cores, at least one rasterizer thread.
    """
    cores = cores or len(os.sched_getaffinity(0))
    return max(1, cores // max(workers, 1))


def pack_rgba(rgba) -> int:
    """Pack float RGBA in [0, 1] into the uint32 a little-endian RGBA8 pixel reads as."""
    r, g, b, a = (int(round(min(max(float(c), 0.0), 1.0) * 255)) for c in rgba)
    return r | (g << 8) | (b << 16) | (a << 24)


def apply_overrides(settings, config: Config):
    """The render settings with the config's pinned values applied."""
    pinned = {k: v for k, v in dataclasses.asdict(config.render).items() if v is not None}
    return dataclasses.replace(settings, **pinned) if pinned else settings


class Engine:
    """Worker processes plus shared memory for one (config, model, size); see the module docstring."""

    def __init__(self, config: Config, model, size: tuple[int, int] | None = None, settings=None,
                 demo_colors: bool = False):
        from parrender.render.renderer import RenderSettings

        self.config = config
        self.model = model
        self.tree = model.tree
        self.plan: Plan = compile_plan(config, size)
        self.settings = apply_overrides(settings or RenderSettings(), config)
        self.demo_colors = demo_colors
        if model.cache_path is None:
            raise EngineError("the engine needs a model with a cache file (workers map it); load it with cache=True")
        self.layout = BufferLayout.for_plan(self.plan)
        self.background = pack_rgba(getattr(self.settings, "background", (0.0, 0.0, 0.0, 1.0)))
        self.lp_num_threads = (
            config.engine.lp_num_threads
            if config.engine.lp_num_threads is not None
            else lp_threads_per_worker(self.plan.worker_count)
        )
        self.memory: FrameMemory | None = None
        self.processes: list = []
        self.conns: list = []
        self.worker_info: list[dict] = []
        self.startup_s = 0.0
        self.last_timings: FrameTimings | None = None
        self._frame_id = 0
        self._closed = False
        self._started = False
        self._tables = {kind: self.plan.region_arrays(kind) for kind in ("all", "depth", "copy")}
        self._finalizer = None

    # -- lifecycle -------------------------------------------------------------------------------
    def __enter__(self) -> Engine:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> Engine:
        """Create the shared memory, spawn the workers and wait until every one is ready."""
        if self._started:
            return self
        self._started = True
        t0 = time.perf_counter()
        ctx = mp.get_context("spawn")
        try:
            self.memory = FrameMemory.create(self.layout)
            self._finalizer = weakref.finalize(self, _cleanup, self.processes, self.conns, self.memory)
            for task in self.plan.tasks:
                spec = WorkerSpec(
                    index=task.index, task=task, cache_path=str(self.model.cache_path),
                    cache_file_id=getattr(self.model, "cache_file_id", None),
                    segment_name=self.memory.name, layout=self.layout, settings=self.settings,
                    lp_num_threads=self.lp_num_threads, region_tables=self._tables["all"],
                    background=self.background, worker_count=self.plan.worker_count, demo=self.demo_colors,
                )  # fmt: skip
                parent_conn, child_conn = ctx.Pipe(duplex=True)
                process = ctx.Process(
                    target=worker_main, args=(spec, child_conn), name=f"parrender-worker-{task.index}", daemon=True
                )
                process.start()
                child_conn.close()  # only the worker holds its end: EOF then means the worker is gone
                self.processes.append(process)
                self.conns.append(parent_conn)
            replies = self._collect("ready", None, range(self.plan.worker_count), self.config.engine.startup_timeout_s)
            self.worker_info = [replies[i][1] for i in range(self.plan.worker_count)]
        except BaseException:
            self.close()
            raise
        self.startup_s = time.perf_counter() - t0
        return self

    def close(self) -> None:
        """Stop every worker (gracefully, then by force) and release the shared memory. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._finalizer is not None:
            self._finalizer()
        elif self.memory is not None:
            self.memory.close()

    # -- frames ----------------------------------------------------------------------------------
    def render(self, camera, copy: bool = True) -> np.ndarray:
        """Render one frame of ``camera``; returns the (H, W, 4) uint8 output (a view if ``copy`` is False).

        A view stays valid only until the next ``render`` or ``close``.
        """
        self._check_open()
        try:
            return self._render(camera, copy)
        except WorkerError:
            # The frame protocol's state is unknown after a failure: stop everything now.
            self.close()
            raise

    def _render(self, camera, copy: bool) -> np.ndarray:
        from parrender.render.camera import frame_matrices

        t0 = time.perf_counter()
        self._frame_id += 1
        frame_id = self._frame_id
        timings = FrameTimings(frame_id)
        live = [t.index for t in self.plan.tasks if not t.is_empty]
        for index in live:
            task = self.plan.tasks[index]
            eye = self.plan.eyes[task.eye_index]
            matrices = frame_matrices(
                camera, self.tree, eye.size[0], eye.size[1], viewport=task.viewport, eye=task.eye,
                eye_base=self.config.eye_base,
            )  # fmt: skip
            self._send(index, ("frame", frame_id, matrices))
        t_sent = time.perf_counter()
        replies = self._collect("done", frame_id, live, self.config.engine.frame_timeout_s)
        t_done = time.perf_counter()
        rois = np.zeros((self.plan.worker_count, 4), dtype=np.int64)
        stats = [{} for _ in self.plan.tasks]
        for index, reply in replies.items():
            rois[index] = reply[2]
            stats[index] = reply[3]
        if self.config.engine.compositing == "direct-send":
            for index in range(self.plan.worker_count):
                self._send(index, ("composite", frame_id, rois))
            composited = self._collect("composited", frame_id, range(self.plan.worker_count),
                                       self.config.engine.frame_timeout_s)
            worker_composite = {i: r[2] for i, r in composited.items()}
            t_comp = time.perf_counter()
            timings.composite = t_comp - t_done
            for index, seconds in worker_composite.items():
                stats[index]["composite"] = seconds
        else:
            timings.composite = self._composite_serial("depth", rois)
            timings.assemble = self._composite_serial("copy", rois)
            t_comp = time.perf_counter()
        timings.send = t_sent - t0
        timings.render_wait = t_done - t_sent
        slowest = max((s.get("busy", 0.0) for s in stats if s), default=0.0)
        timings.sync = max(0.0, (t_done - t0) - slowest)
        timings.total = time.perf_counter() - t0
        timings.workers = stats
        self.last_timings = timings
        image = self.memory.output_rgba()
        return image.copy() if copy else image

    def _composite_serial(self, kind: str, rois: np.ndarray) -> float:
        from parrender.parallel.compositing import composite_rows

        tables = self._tables[kind]
        if len(tables["region_rects"]) == 0:
            return 0.0
        t0 = time.perf_counter()
        memory = self.memory
        composite_rows(
            memory.output, memory.layers_color, memory.layers_depth, tables["region_rects"],
            tables["region_offsets"], tables["region_masks"], tables["region_task_ptr"], tables["region_tasks"],
            tables["task_depth_slot"], rois, np.uint32(self.background), 0, self.plan.output_size[1],
        )  # fmt: skip
        return time.perf_counter() - t0

    def ping(self, rounds: int = 100) -> list[float]:
        """Round-trip times (s) of an empty message to every worker and back: the bare sync cost per frame."""
        self._check_open()
        times = []
        for n in range(rounds):
            t0 = time.perf_counter()
            for index in range(self.plan.worker_count):
                self._send(index, ("ping", n))
            self._collect("pong", n, range(self.plan.worker_count), self.config.engine.frame_timeout_s)
            times.append(time.perf_counter() - t0)
        return times

    # -- messaging -------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed or not self._started:
            raise EngineError("the engine is not running (use it as a context manager or call start())")

    def _describe_task(self, index: int) -> str:
        task = self.plan.tasks[index]
        return f"worker {index} (eye {task.eye}, viewport {task.viewport}, range [{task.db_range[0]:.6g}, {task.db_range[1]:.6g}))"

    def _send(self, index: int, message) -> None:
        try:
            self.conns[index].send(message)
        except (BrokenPipeError, OSError):
            process = self.processes[index]
            process.join(0.5)
            raise WorkerError(
                f"{self._describe_task(index)} is gone (exit code {process.exitcode})", index, process.exitcode
            ) from None

    def _collect(self, kind: str, frame_id, indices, timeout: float) -> dict[int, tuple]:
        """Wait for one ``kind`` reply from each worker in ``indices``; any death, error or timeout raises."""
        pending = {self.conns[i]: i for i in indices}
        sentinels = {self.processes[i].sentinel: i for i in indices}
        replies: dict[int, tuple] = {}
        deadline = time.monotonic() + timeout
        while pending:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                late = ", ".join(self._describe_task(i) for i in sorted(pending.values()))
                raise WorkerError(f"timed out after {timeout:g} s waiting for '{kind}' from {late}",
                                  min(pending.values()))
            ready = wait(list(pending) + list(sentinels), timeout=remaining)
            # A worker may report an error and exit at once: read what its pipe holds before judging its death.
            for obj in ready:
                index = pending.get(obj, sentinels.get(obj))
                if index is None or self.conns[index] not in pending:
                    continue
                conn = self.conns[index]
                message = None
                if conn.poll(0):
                    try:
                        message = conn.recv()
                    except (EOFError, OSError):
                        message = None
                if message is None:  # end of file or a dead process: the worker is gone
                    process = self.processes[index]
                    process.join(1.0)
                    raise WorkerError(
                        f"{self._describe_task(index)} died with exit code {process.exitcode} "
                        f"while the master waited for '{kind}'", index, process.exitcode
                    )  # fmt: skip
                if message[0] == "error":
                    raise WorkerError(message[2], index, None)
                if message[0] != kind or (frame_id is not None and message[1] != frame_id):
                    raise WorkerError(f"{self._describe_task(index)} sent {message[0]!r} "
                                      f"(frame {message[1]}) while '{kind}' of frame {frame_id} was expected", index)
                replies[index] = message
                del pending[conn]
                sentinels.pop(self.processes[index].sentinel, None)
        return replies


def _cleanup(processes: list, conns: list, memory: FrameMemory | None) -> None:
    """Stop workers politely, then terminate and kill stragglers; unlink the shared memory."""
    for conn in conns:
        try:
            conn.send(("stop",))
        except (BrokenPipeError, OSError):
            pass
    deadline = time.monotonic() + STOP_GRACE_S
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))
    for process in processes:
        if process.is_alive():
            process.terminate()
            process.join(1.0)
        if process.is_alive():
            process.kill()
            process.join(1.0)
    for conn in conns:
        conn.close()
    for process in processes:
        try:
            process.close()
        except ValueError:
            pass
    if memory is not None:
        memory.close()


def render_reference(plan: Plan, tree, camera, settings, eye_base: float = 0.05, ctx=None) -> np.ndarray:
    """The single-context reference of what ``plan`` outputs: each eye image rendered whole, then placed.

    Mono plans give exactly ``single.render_frame``; stereo plans are placed side by side or merged
    through the anaglyph channel masks, as the engine does.
    """
    from parrender.render.single import render_frame

    width, height = plan.output_size
    out = np.full((height, width), pack_rgba(getattr(settings, "background", (0, 0, 0, 1))), dtype=np.uint32)
    for eye in plan.eyes:
        frame = render_frame(tree, camera, size=eye.size, settings=settings, ctx=ctx, eye=eye.eye, eye_base=eye_base)
        pixels = np.ascontiguousarray(frame.color).view(np.uint32).reshape(eye.size[1], eye.size[0])
        ox, oy = eye.offset
        target = out[oy:oy + eye.size[1], ox:ox + eye.size[0]]
        mask = np.uint32(eye.mask)
        target[...] = (target & ~mask) | (pixels & mask)
    return out.view(np.uint8).reshape(height, width, 4)


def image_difference(image: np.ndarray, reference: np.ndarray, threshold: int = 5) -> dict:
    """IceT-style comparison: max channel difference, PSNR and the share of pixels off by ``threshold`` or more."""
    diff = np.abs(image[..., :3].astype(np.int16) - reference[..., :3].astype(np.int16))
    max_diff = int(diff.max()) if diff.size else 0
    mse = float(np.mean(diff.astype(np.float64) ** 2)) if diff.size else 0.0
    psnr = math.inf if mse == 0 else 10.0 * math.log10(255.0**2 / mse)
    bad = float(np.mean(diff.max(axis=-1) >= threshold)) if diff.size else 0.0
    return {"max_diff": max_diff, "psnr": psnr, "bad_fraction": bad}
