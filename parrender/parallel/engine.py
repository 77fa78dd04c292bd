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

Frame-level speed/accuracy knobs (the config's ``[engine]`` table): ``depth_transfer = "unorm16"``
has DB workers quantise their depth to uint16 slots (half the bytes written, read and composited;
the master-side kernel is the same, specialised for uint16). ``resolution_scale`` < 1 renders the
plan at ``scaled_size`` and the master upscales the composited frame (``upscale_filter``, bilinear
or nearest) into a full-size array of its own (``_upscale`` says why the master and not the workers);
``engine.plan`` is then the scaled plan the workers run and ``engine.output_plan`` the full-size one
the output shows (the same object when nothing is scaled).

Failures follow the config's ``on_worker_failure``. ``fail`` raises ``WorkerError`` (naming the
worker, its task and exit code) and stops the engine. ``restart`` kills the failed worker (a hung
one included), starts a replacement from the same spec and sends it the message it failed on
again, while the wait for the other workers goes on: only the failed worker's part is redone,
which is correct because every worker writes only its own colour/depth slot while rendering and
only its own stripe of output rows while compositing, and compositing reads slots that are
complete once their "done" has arrived. ``Engine.restarts`` counts replacements (each is also in
``restart_events``); past ``max_restarts`` a failure raises as under ``fail``. A worker that fails
during start-up always raises: a config naming a missing EGL device would fail again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import multiprocessing as mp
import os
import signal
import threading
import time
import weakref
from dataclasses import dataclass, field
from multiprocessing.connection import wait

import numpy as np

from parrender.config import Config, ConfigError
from parrender.knobs import DEPTH_TRANSFERS, UPSCALE_FILTERS
from parrender.decomp.compound import Plan, compile_plan, scaled_size, upscale_pairs
from parrender.measure.stats import TaskFrameStats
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
    upscale: float = 0.0  # resampling the scaled render to the output size (resolution_scale < 1)
    restarts: int = 0  # workers replaced during this frame (its time includes their start-up)
    workers: list[TaskFrameStats | None] = field(default_factory=list)  # None: a task with nothing to do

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
    """Worker processes plus shared memory for one (config, model, size); see the module docstring.

    ``restarts`` counts the workers replaced under ``on_worker_failure = "restart"``;
    ``restart_events`` says which, when (engine frame id), why and how long the replacement took.
    """

    def __init__(self, config: Config, model, size: tuple[int, int] | None = None, settings=None):
        from parrender.render.renderer import RenderSettings

        self.config = config
        self.model = model
        self.tree = model.tree
        # output_plan is what the output shows; plan is what the workers render: the same plan,
        # unless resolution_scale shrinks it and an upscaling pass joins the two (see _upscale).
        self.output_plan: Plan = compile_plan(config, size)
        self.depth_dtype = _frame_knobs(config)
        render_size = scaled_size(config, self.output_plan.output_size, config.engine.resolution_scale)
        self.upscaling = render_size != self.output_plan.output_size
        self.plan: Plan = compile_plan(config, render_size) if self.upscaling else self.output_plan
        self.settings = apply_overrides(settings or RenderSettings(), config)
        if model.cache_path is None:
            raise EngineError("the engine's workers map the kd-tree cache file, and this model was loaded without one "
                              "(--no-cache, or load_model(cache=False)): keep the cache, or use bench --no-engine or render without -c")
        self.layout = BufferLayout.for_plan(self.plan, self.depth_dtype)
        _check_footprint(self.plan, self.layout)
        self.background = pack_rgba(getattr(self.settings, "background", (0.0, 0.0, 0.0, 1.0)))
        self.lp_num_threads = (
            config.engine.lp_num_threads
            if config.engine.lp_num_threads is not None
            else lp_threads_per_worker(self.plan.worker_count)
        )
        self.memory: FrameMemory | None = None
        # These three lists are shared with the finalizer: replace items in place, never rebind them.
        self.processes: list = []
        self.conns: list = []
        self._retired: list = []  # replaced workers that would not die at once; the cleanup tries again
        self.specs: list[WorkerSpec] = []
        self.worker_info: list[dict] = []
        self.restarts = 0
        self.restart_events: list[dict] = []
        self.startup_s = 0.0
        self.last_timings: FrameTimings | None = None
        self._frame_id = 0
        self._closed = False
        self._started = False
        self._tables = {kind: self.plan.region_arrays(kind) for kind in ("all", "depth", "copy")}
        self._upscale_tables = None
        self._final = None  # the upscaled frame (the master's own memory; workers never see it)
        if self.upscaling:
            from parrender.parallel.compositing import upscale_tables

            self._upscale_tables = upscale_tables(
                upscale_pairs(self.plan, self.output_plan), self.plan.output_size, self.output_plan.output_size
            )
            width, height = self.output_plan.output_size
            self._final = np.zeros((height, width), dtype=np.uint32)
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
        try:
            self.memory = FrameMemory.create(self.layout)
            self._finalizer = weakref.finalize(
                self, _cleanup, self.processes, self.conns, self.memory, self._retired
            )
            for task in self.plan.tasks:
                spec = WorkerSpec(
                    index=task.index, task=task, cache_path=str(self.model.cache_path),
                    cache_file_id=getattr(self.model, "cache_file_id", None),
                    segment=self.memory.segment, layout=self.layout, settings=self.settings,
                    lp_num_threads=self.lp_num_threads, region_tables=self._tables["all"],
                    background=self.background, worker_count=self.plan.worker_count,
                )  # fmt: skip
                self._spawn(task.index, spec)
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
        restarts_before = self.restarts
        timings = FrameTimings(frame_id)
        live = [t.index for t in self.plan.tasks if not t.is_empty]
        frames = {}
        for index in live:
            task = self.plan.tasks[index]
            eye = self.plan.eyes[task.eye_index]
            matrices = frame_matrices(
                camera, self.tree, eye.size[0], eye.size[1], viewport=task.viewport, eye=task.eye,
                eye_base=self.config.eye_base,
            )  # fmt: skip
            frames[index] = ("frame", frame_id, matrices)
            self._deliver(index, frames[index])
        t_sent = time.perf_counter()
        replies = self._collect("done", frame_id, live, self.config.engine.frame_timeout_s, resend=frames)
        t_done = time.perf_counter()
        rois = np.zeros((self.plan.worker_count, 4), dtype=np.int64)
        stats: list[TaskFrameStats | None] = [None for _ in self.plan.tasks]
        for index, reply in replies.items():
            rois[index] = reply[2]
            stats[index] = reply[3]
        if self.config.engine.compositing == "direct-send":
            composites = {index: ("composite", frame_id, rois) for index in range(self.plan.worker_count)}
            for index, message in composites.items():
                self._deliver(index, message)
            composited = self._collect("composited", frame_id, range(self.plan.worker_count),
                                       self.config.engine.frame_timeout_s, resend=composites)
            worker_composite = {i: r[2] for i, r in composited.items()}
            t_comp = time.perf_counter()
            timings.composite = t_comp - t_done
            for index, seconds in worker_composite.items():
                if stats[index] is None:  # an empty task still composites its share of rows
                    stats[index] = TaskFrameStats()
                stats[index].composite = seconds
        else:
            timings.composite = self._composite_serial("depth", rois)
            timings.assemble = self._composite_serial("copy", rois)
            t_comp = time.perf_counter()
        if self.upscaling:
            timings.upscale = self._upscale()
        timings.send = t_sent - t0
        timings.render_wait = t_done - t_sent
        slowest = max((s.busy for s in stats if s is not None), default=0.0)
        timings.sync = max(0.0, (t_done - t0) - slowest)
        timings.total = time.perf_counter() - t0
        timings.restarts = self.restarts - restarts_before
        timings.workers = stats
        self.last_timings = timings
        if self.upscaling:
            image = self._final.view(np.uint8).reshape(self._final.shape[0], self._final.shape[1], 4)
        else:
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

    def _upscale(self) -> float:
        """Resample the composited scaled frame into the full-size output; the seconds it took.

        The master does it, for direct send too. Splitting it over the workers by output row bands
        needs a second round of messages (a band's filter reads scaled rows that neighbouring
        workers composite, so no band may start before every worker has finished compositing),
        and that round costs more than it saves here. Measured A/B on the same frames (2 cores,
        blob-500k, 1280x720, bilinear, medians of 30 frames; loaded machine, noisy): db-2 at
        scale 0.5 / 0.75 took 2.0 / 2.35 ms as worker bands (slowest band busy 0.86 / 1.04 ms)
        against 1.6 / 2.0 ms in the master alone; db-4 2.75 / 2.9 ms against 1.7 / 2.1 ms.
        """
        from parrender.parallel.compositing import upscale_rows

        t0 = time.perf_counter()
        tables = self._upscale_tables
        upscale_rows(self._final, self.memory.output, tables["upscale_src_rects"], tables["upscale_dst_rects"],
                     self.config.engine.upscale_filter == "bilinear", 0, self._final.shape[0])
        return time.perf_counter() - t0

    def ping(self, rounds: int = 100) -> list[float]:
        """Round-trip times (s) of an empty message to every worker and back: the bare sync cost per frame."""
        self._check_open()
        times = []
        for n in range(rounds):
            t0 = time.perf_counter()
            pings = {index: ("ping", n) for index in range(self.plan.worker_count)}
            for index, message in pings.items():
                self._deliver(index, message)
            self._collect("pong", n, range(self.plan.worker_count), self.config.engine.frame_timeout_s, resend=pings)
            times.append(time.perf_counter() - t0)
        return times

    # -- messaging -------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed or not self._started:
            raise EngineError("the engine is not running (use it as a context manager or call start())")

    def _describe_task(self, index: int) -> str:
        task = self.plan.tasks[index]
        device = "" if task.device is None else f", EGL device {task.device}"
        return (f"worker {index} (eye {task.eye}, viewport {task.viewport}, "
                f"range [{task.db_range[0]:.6g}, {task.db_range[1]:.6g}){device})")

    def _spawn(self, index: int, spec: WorkerSpec) -> None:
        """Start a worker process for ``spec`` in slot ``index`` (appended, or replacing the slot's old one)."""
        ctx = mp.get_context("spawn")
        # The kernel's parent-death signal follows the spawning *thread*: safe only from the main thread.
        spec = dataclasses.replace(spec, die_with_spawning_thread=threading.current_thread() is threading.main_thread())
        parent_conn, child_conn = ctx.Pipe(duplex=True)
        process = ctx.Process(
            target=worker_main, args=(spec, child_conn), name=f"parrender-worker-{index}", daemon=True
        )
        try:
            with _stop_signals_blocked_in_children():
                process.start()
        except BaseException:
            parent_conn.close()
            raise
        finally:
            child_conn.close()  # only the worker holds its end: EOF then means the worker is gone
        if index == len(self.processes):
            self.processes.append(process)
            self.conns.append(parent_conn)
            self.specs.append(spec)
        else:
            self.processes[index] = process
            self.conns[index] = parent_conn
            self.specs[index] = spec

    def _send(self, index: int, message) -> None:
        try:
            self.conns[index].send(message)
        except (BrokenPipeError, OSError):
            process = self.processes[index]
            process.join(0.5)
            raise WorkerError(
                f"{self._describe_task(index)} is gone (exit code {_exit_text(process.exitcode)})",
                index, process.exitcode,
            ) from None

    def _deliver(self, index: int, message) -> None:
        """Send ``message``; a worker found dead is replaced first under the restart policy."""
        try:
            self._send(index, message)
        except WorkerError as exc:
            self._recover(index, str(exc), exc.exitcode)
            self._send(index, message)

    def _recover(self, index: int, failure: str, exitcode: int | None) -> None:
        """Replace the failed worker ``index`` when the policy allows another restart; else raise ``failure``."""
        engine = self.config.engine
        if engine.on_worker_failure != "restart":
            raise WorkerError(failure, index, exitcode)
        if self.restarts >= engine.max_restarts:
            raise WorkerError(f"{failure}; not restarted: this engine already replaced {self.restarts} "
                              f"worker(s) (max_restarts = {engine.max_restarts})", index, exitcode)
        t0 = time.perf_counter()
        old = self.processes[index]
        if old.is_alive():
            old.kill()  # hung, or still exiting after its error report: nothing it holds is worth waiting for
        old.join(STOP_GRACE_S)
        self.conns[index].close()
        self.restarts += 1
        old_spec = self.specs[index]
        # The old process leaves its slot only once the new one holds it, so the cleanup sees one of them.
        self._spawn(index, dataclasses.replace(old_spec, generation=old_spec.generation + 1))
        if old.is_alive():
            self._retired.append(old)  # stuck in the kernel; the engine's cleanup tries again
        else:
            old.close()
        try:
            reply = self._collect("ready", None, [index], engine.startup_timeout_s)
        except WorkerError as exc:
            raise WorkerError(f"{failure}; its replacement failed too: {exc}", index, exc.exitcode) from None
        self.worker_info[index] = reply[index][1]
        self.restart_events.append({
            "worker": index, "frame_id": self._frame_id, "generation": old_spec.generation + 1,
            "pid": self.worker_info[index].get("pid"), "failure": failure, "exitcode": exitcode,
            "restart_s": time.perf_counter() - t0,
        })  # fmt: skip

    def _collect(self, kind: str, frame_id, indices, timeout: float, resend: dict | None = None) -> dict[int, tuple]:
        """Wait for one ``kind`` reply from each worker in ``indices``.

        A worker that dies (its sentinel turns ready), reports an error or misses the deadline has
        failed. With ``resend`` (the message each worker was sent) ``_recover`` may replace it and
        the replacement gets its message again, with a fresh deadline; otherwise, and always
        during start-up, ``WorkerError`` is raised.
        """
        pending = {self.conns[i]: i for i in indices}
        sentinels = {self.processes[i].sentinel: i for i in indices}
        replies: dict[int, tuple] = {}
        deadline = time.monotonic() + timeout
        of_frame = "" if frame_id is None or kind == "pong" else f" of frame {frame_id}"

        def fail(index: int, failure: str, exitcode: int | None) -> None:
            if resend is None:
                raise WorkerError(failure, index, exitcode)
            # Forget the old process's conn and sentinel first: a new one may reuse the fd number.
            pending.pop(self.conns[index], None)
            sentinels.pop(self.processes[index].sentinel, None)
            self._recover(index, failure, exitcode)
            self._send(index, resend[index])
            pending[self.conns[index]] = index
            sentinels[self.processes[index].sentinel] = index

        while pending:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                late = sorted(pending.values())
                names = ", ".join(self._describe_task(i) for i in late)
                failure = f"timed out after {timeout:g} s waiting for '{kind}'{of_frame} from {names}"
                for index in late:
                    # A hung worker would not answer "stop" either: kill it now rather than after the grace.
                    self.processes[index].kill()
                for index in late:
                    fail(index, failure, None)
                deadline = time.monotonic() + timeout
                continue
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
                if message is not None and message[0] not in ("error", kind):
                    raise WorkerError(f"{self._describe_task(index)} sent {message[0]!r} "
                                      f"(frame {message[1]}) while '{kind}'{of_frame} was expected", index)
                if message is not None and message[0] == kind:
                    if frame_id is not None and message[1] != frame_id:
                        raise WorkerError(f"{self._describe_task(index)} sent '{kind}' of frame {message[1]} "
                                          f"while '{kind}'{of_frame} was expected", index)
                    replies[index] = message
                    del pending[conn]
                    sentinels.pop(self.processes[index].sentinel, None)
                    continue
                process = self.processes[index]
                process.join(STOP_GRACE_S)  # a worker exits right after reporting an error; a dead one is reaped
                if message is None:  # end of file or a dead process: the worker is gone
                    failure = (f"{self._describe_task(index)} died with exit code {_exit_text(process.exitcode)} "
                               f"while the master waited for '{kind}'{of_frame}")
                else:
                    failure = f"{self._describe_task(index)} {message[2]} (exit code {_exit_text(process.exitcode)})"
                fail(index, failure, process.exitcode)
                deadline = time.monotonic() + timeout
                break  # the ready list may name the replaced worker's closed objects: wait afresh
        return replies


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""What a terminal (Ctrl-C) or a job scheduler sends a whole process group; the master alone acts on them."""


@contextlib.contextmanager
def _stop_signals_blocked_in_children():
    """Create processes with SIGINT and SIGTERM blocked from their first instruction on; defer the master's.

    Ctrl-C (and a scheduler's SIGTERM) goes to the whole process group. A spawned worker sets these
    signals aside in ``worker_main``, but only after its interpreter has started and unpickled its
    spec, which imports numpy and numba: a Ctrl-C in that second printed a ``KeyboardInterrupt``
    traceback per worker (and a SIGTERM killed the worker, which the master then reported as a
    failure). The signal mask of the forking thread survives ``fork`` and ``exec``, so blocking
    them here while a child is created makes the child hold them pending until ``worker_main``
    ignores them (which discards them) and unblocks. The master must not be interrupted in those
    moments either: ``Process.start`` writes the child's pickled spec, and a write cut short makes
    the child die on a truncated pickle. Another thread of the master can still take a signal, so
    in the main thread one is recorded and raised again once the child has its spec.
    """
    main = threading.current_thread() is threading.main_thread()
    deferred: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, frame: deferred.append(signum)) for sig in STOP_SIGNALS} \
        if main else {}
    previous_mask = signal.pthread_sigmask(signal.SIG_BLOCK, set(STOP_SIGNALS))
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous_mask)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for sig in dict.fromkeys(deferred):
            signal.raise_signal(sig)


FRAMEBUFFER_BYTES_PER_PIXEL = 8
"""A worker's RGBA8 colour plus 32-bit depth renderbuffer, per pixel of the full frame (tiles draw into
a full-frame framebuffer: see ``Renderer._draw_setup``)."""


def _check_footprint(plan: Plan, layout: BufferLayout) -> None:
    """Refuse, in one line, a plan whose shared memory and workers would not fit in the memory available."""
    from parrender.config import MEMORY_PER_WORKER_BYTES, available_memory_bytes

    framebuffer = max(eye.size[0] * eye.size[1] for eye in plan.eyes) * FRAMEBUFFER_BYTES_PER_PIXEL
    need = layout.nbytes + plan.worker_count * (MEMORY_PER_WORKER_BYTES + framebuffer)
    available = available_memory_bytes()
    if need > available:
        width, height = plan.output_size
        raise EngineError(f"{plan.worker_count} workers at {width}x{height} need about {need / 2**30:,.1f} GiB "
                          f"(shared memory {layout.nbytes / 2**30:,.1f} GiB, {framebuffer / 2**30:,.2f} GiB of "
                          f"framebuffer and {MEMORY_PER_WORKER_BYTES / 2**20:.0f} MiB of process per worker); "
                          f"this machine has {available / 2**30:,.1f} GiB available")


def _frame_knobs(config: Config) -> str:
    """Check the config's frame-level knobs (it may be built in code); returns the depth slots' dtype."""
    engine = config.engine
    if engine.depth_transfer not in DEPTH_TRANSFERS:
        raise ConfigError(f"{config.source}: engine.depth_transfer: must be one of "
                          f"{', '.join(repr(c) for c in DEPTH_TRANSFERS)}, got {engine.depth_transfer!r}")
    if engine.upscale_filter not in UPSCALE_FILTERS:
        raise ConfigError(f"{config.source}: engine.upscale_filter: must be one of "
                          f"{', '.join(repr(c) for c in UPSCALE_FILTERS)}, got {engine.upscale_filter!r}")
    return "uint16" if engine.depth_transfer == "unorm16" else "float32"


def _exit_text(exitcode: int | None) -> str:
    """An exit code as people read it: ``-11 (SIGSEGV)`` for a signal, ``None`` while still running."""
    if exitcode is None or exitcode >= 0:
        return str(exitcode)
    try:
        return f"{exitcode} ({signal.Signals(-exitcode).name})"
    except ValueError:
        return str(exitcode)


def _cleanup(processes: list, conns: list, memory: FrameMemory | None, retired: list = ()) -> None:
    """Stop workers politely, then terminate and kill stragglers; release the shared memory."""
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
    for process in retired:
        process.kill()
        process.join(1.0)
    for process in list(processes) + list(retired):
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
