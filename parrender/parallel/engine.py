"""The engine: N workers render their shares of each frame into shared frame buffers; then they or
the master composite.

Usage::

    with Engine(config, model, size=(1280, 720)) as engine:
        image = engine.render(camera)       # (H, W, 4) uint8, rows top-down
        engine.last_timings                 # FrameTimings of that frame
        engine.submit(camera)               # the same in two steps: send the frame's draws ...
        image = engine.collect()            # ... then wait, composite and return it

``submit`` returns as soon as the workers have their ``Draw`` messages, so a caller can keep other
engines busy meanwhile (``parallel.pipeline`` runs one engine per phase of a time-multiplex
compound that way); one frame per engine is in flight. Callers open engines through
``parallel.pipeline.open_engine``, which returns an ``Engine`` or, for a ``dplex`` root, a pipeline
of them with the same interface.

Per frame the master computes each task's matrices (near/far fitted once to the model's bounding
sphere, so every DB worker's depth is comparable) and sends every worker a message carrying them
and every task's share of the frame (``render_with_shares`` moves shares between frames, as a
load balancer would, without restarting anyone). It then waits for every worker's reply, and the
compositing strategy (``parallel.compositing``) says who composites which output rows: the master
(``serial``), each worker its own band (``direct-send``), through the same kernel. The engine never
asks which strategy or which decomposition mode it runs. The strategy is consulted per frame, so
``use_strategy`` switches it between frames without restarting anyone.

The parts: ``transport.local`` starts the workers and owns the shared memory; ``supervisor`` holds
the failure policy (the config's ``on_worker_failure``: fail, or restart a worker and redo its part
of the frame) on top of the transport's events; ``worker`` is the worker process.

Frame-level speed/accuracy knobs (the config's ``[engine]`` table): ``depth_transfer = "unorm16"``
has DB workers quantise their depth to uint16 slots (half the bytes written, read and composited;
the kernel is the same, specialised for uint16). ``resolution_scale`` < 1 renders the plan at
``scaled_size`` and the master upscales the composited frame (``upscale_filter``, bilinear or
nearest) into a full-size array of its own (``_upscale`` says why the master and not the workers);
``engine.plan`` is then the scaled plan the workers run and ``engine.output_plan`` the full-size one
the output shows (the same object when nothing is scaled).

Load balancing (the config's ``[balance]``): the equalizer attached to the root compound
(``balance.load``) holds the shares ``render`` uses and moves them after each frame from that
frame's busy times; ``freeze_balance()`` holds them where they are. Callers render the same way
whatever the balance mode.

The tile queue (``[balance] mode = "tiles"``, ``parallel.tiling``): each frame the master resets
the shared counter, sends every worker the whole eye image's matrices and the frame's chunks, and
the workers pull chunks until none are left; the replies say who drew which, 2D tiles are copied
from their owners' slots through per-frame region tables and DB chunks depth-composite as usual.

Dynamic frame resolution (``[balance] target_fps``): ``render`` feeds each frame's wall time to a
``balance.dfr.DFRController`` (``engine.dfr``), whose scale (between ``min_scale`` and
``resolution_scale``, where it starts) the next frame renders at: ``engine.plan`` then changes
between frames, to ``compile_plan`` at ``scaled_size`` of that scale. The frame buffers are laid
out for the full size once, so every scale fits without new memory or a worker restart; each
render size's plan, region tables and upscale tables are built the first time it comes and kept
(the rounded size repeats: a settled scale moves by fractions of a pixel). A scale that rounds to
the full size skips the upscale. The load equalizer keeps its shares in plan pixels (its
``boundary``, ``resistance`` and per-pixel cost model are in pixels); when the render size changes
they are carried to the new size (``decomp.compound.rescale_shares``: viewport edges scaled and
rounded, still a tiling; DB ranges unchanged), so what it learnt survives the change.
``freeze_balance()`` holds the scale too.
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field
from typing import Self

import numpy as np

from parrender.balance.dfr import DFRController
from parrender.balance.load import equalizer_for
from parrender.config import Config, ConfigError
from parrender.decomp.compound import Plan, compile_plan, rescale_shares, scaled_size, upscale_pairs
from parrender.decomp.share import CompositeOp
from parrender.parallel.compositing.registry import STRATEGIES
from parrender.parallel.compositing.strategy import CompositingStrategy
from parrender.parallel.compositing.tables import FrameComposite
from parrender.parallel.messages import Composite, Composited, Draw, Drawn, Ping, Pong
from parrender.parallel.pixels import color_pixel
from parrender.parallel.shm import BufferLayout
from parrender.parallel.stats import TaskFrameStats
from parrender.parallel.supervisor import EngineError, Supervisor, WorkerError
from parrender.parallel.tiling import TileScheduler
from parrender.parallel.transport.base import Transport
from parrender.parallel.transport.local import LocalTransport
from parrender.parallel.worker import WorkerSpec

__all__ = [
    "Engine",
    "EngineError",
    "FrameTimings",
    "WorkerError",
    "lp_threads_per_worker",
    "render_reference",
]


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
    scale: float = 1.0  # the resolution scale this frame rendered at (DFR moves it between frames)
    render_size: tuple[int, int] | None = None  # the size the workers rendered at (None: the output's)
    restarts: int = 0  # workers replaced during this frame (its time includes their start-up)
    samples: int = 1  # jittered frames averaged into the output (anti-aliasing; measure.antialias)
    workers: list[TaskFrameStats | None] = field(default_factory=list)  # None: a task with nothing to do
    shares: list[dict] = field(default_factory=list)  # each task's viewport and DB range this frame
    chunks: list[int] | None = None  # the tile queue: how many chunks each task drew (None: no tile queue)
    chunk_owners: list[int] | None = None  # the tile queue: the task that drew each chunk, in chunk order
    phase: int | None = None  # under a dplex root: the child that rendered this frame (None: no dplex)
    phase_tasks: list[int] | None = None  # under dplex: that child's tasks (the others drew other frames)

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


@dataclass(frozen=True)
class _FrameJobs:
    """A plan of some shares and the compositing of its frames: all regions (what workers run)
    and the regions of each operation (what the master runs, timed apart)."""

    plan: Plan
    all: FrameComposite
    depth: FrameComposite
    copy: FrameComposite

    @classmethod
    def for_plan(cls, plan: Plan, background: int) -> _FrameJobs:
        """Build the compositing of ``plan``'s regions."""
        combining = tuple(op for op in CompositeOp if op is not CompositeOp.COPY)
        return cls(
            plan,
            FrameComposite.for_plan(plan, background),
            FrameComposite.for_plan(plan, background, combining),
            FrameComposite.for_plan(plan, background, CompositeOp.COPY),
        )


@dataclass(frozen=True)
class _Pending:
    """A submitted frame not yet collected: what its collection needs."""

    frame_id: int
    jobs: _FrameJobs
    live: list[int]  # the tasks drawing (not empty)
    draws: dict  # task index -> its Draw (resent to a replaced worker)
    t0: float  # submit's start (the frame's time starts there)
    t_sent: float
    restarts_before: int
    balanced: bool  # the equalizer's shares: their busy times go back to it
    scaled: bool  # a frame of the engine's own choosing (not render_with_shares): its time goes to DFR
    tiles: object = None  # the tile queue's frame (``parallel.tiling.TileFrame``; None: no tile queue)


@dataclass(frozen=True)
class _SizedFrame:
    """What one render size needs: its plan's compositing and, below the full size, the upscale tables."""

    jobs: _FrameJobs
    upscale_tables: dict | None  # None: the render size is the output size (nothing to upscale)


class Engine:
    """Workers plus shared frame buffers for one (config, model, size); see the module docstring.

    ``restarts`` counts the workers replaced under ``on_worker_failure = "restart"``;
    ``restart_events`` says which, when (engine frame id), why and how long the replacement took.
    """

    def __init__(
        self,
        config: Config,
        model,
        size: tuple[int, int] | None = None,
        settings=None,
        transport: Transport | None = None,
        plan: Plan | None = None,
    ):
        """``transport`` carries the workers and their frame buffers (default: local processes and
        shared memory, ``LocalTransport``); the supervisor and the strategies work with any.
        ``plan`` replaces the config's compiled plan (a cluster rank's part of a larger compound,
        ``cluster.part``: unscaled, unbalanced)."""
        from parrender.render.renderer import RenderSettings

        self.config = config
        self.model = model
        self.tree = model.tree
        # output_plan is what the output shows; plan is what the workers render: the same plan,
        # unless resolution_scale shrinks it and an upscaling pass joins the two (see _upscale).
        self.output_plan: Plan = plan if plan is not None else compile_plan(config, size)
        self.depth_dtype = _depth_slot_dtype(config)
        self.strategy: CompositingStrategy = _strategy_named(config.engine.compositing, config.source)
        self.settings = config.render.apply(settings or RenderSettings())
        self.background = color_pixel(getattr(self.settings, "background", (0.0, 0.0, 0.0, 1.0)))
        balance = config.balance
        # resolution_scale is DFR's first and largest scale (the config checked min_scale <= it)
        self.dfr: DFRController | None = (
            None
            if balance.target_fps is None
            else DFRController(
                balance.target_fps,
                balance.dfr_damping,
                balance.min_scale,
                scale=config.engine.resolution_scale,
                max_scale=config.engine.resolution_scale,
            )
        )
        self._scale_frozen = False
        self._sized: dict[tuple[int, int], _SizedFrame] = {}  # by render size; see the module docstring
        self.scale = self.dfr.scale if self.dfr is not None else config.engine.resolution_scale
        self.plan: Plan = self._sized_frame(self._render_size(self.scale)).jobs.plan
        self.upscaling = self.plan.output_size != self.output_plan.output_size
        cache_file = getattr(model, "cache_file", None)
        if model.cache_path is None and cache_file is None:
            raise EngineError(
                "the engine's workers map the kd-tree cache file, and this model was loaded without one "
                "(--no-cache, load_model(cache=False), or no cache file could be written: see the warning "
                "above): keep the cache, or use bench --no-engine or render without -c"
            )
        # under DFR the buffers fit the full size, so that any frame's scale fits them
        self.layout = BufferLayout.for_plan(
            self.output_plan if self.dfr is not None else self.plan, self.depth_dtype
        )
        _check_footprint(self.output_plan if self.dfr is not None else self.plan, self.layout)
        self.lp_num_threads = (
            config.engine.lp_num_threads
            if config.engine.lp_num_threads is not None
            else lp_threads_per_worker(self.plan.worker_count)
        )
        # the tile queue (balance.mode "tiles"), or the root compound's equalizer (None: static shares,
        # or tiles); the equalizer works in engine.plan's pixels
        self.tiles = TileScheduler(config, self.tree) if balance.mode == "tiles" else None
        self.equalizer = None if self.tiles is not None else equalizer_for(config, self.plan, self.tree)
        self._base = self._sized[self.plan.output_size].jobs
        self._moved: _FrameJobs | None = None  # the last frame's jobs when its shares differ from the plan's
        self._frame = self._base  # the frame in flight (its shares name the workers in messages)
        depth_slots = self._base.all.depth_slots
        specs = [
            WorkerSpec(
                index=task.index, task=task, depth_slot=int(depth_slots[task.index]),
                cache_path=str(model.cache_path or cache_file.path), cache_file=cache_file,
                cache_file_id=getattr(model, "cache_file_id", None),
                layout=self.layout, settings=self.settings, lp_num_threads=self.lp_num_threads,
            )
            for task in self.plan.tasks
        ]  # fmt: skip
        self.transport = transport if transport is not None else LocalTransport()
        self._supervisor = Supervisor(self.transport, config.engine, specs, self._describe_task)
        self.startup_s = 0.0
        self.last_timings: FrameTimings | None = None
        self.last_rois: np.ndarray | None = None  # (T, 4) what each task read back in the last frame
        self._frame_id = 0
        self._pending: _Pending | None = None  # the frame submitted and not yet collected
        self._closed = False
        self._started = False
        self._final = None  # the upscaled frame (the master's own memory; workers never see it)
        if self.upscaling or (self.dfr is not None and self.dfr.min_scale < 1.0):
            width, height = self.output_plan.output_size
            self._final = np.zeros((height, width), dtype=np.uint32)

    def _render_size(self, scale: float) -> tuple[int, int]:
        """The size the workers render a frame of resolution scale ``scale`` at."""
        return scaled_size(self.config, self.output_plan.output_size, scale)

    def _sized_frame(self, size: tuple[int, int]) -> _SizedFrame:
        """The plan's compositing and upscale tables at render size ``size``, built once per size."""
        sized = self._sized.get(size)
        if sized is not None:
            return sized
        full = size == self.output_plan.output_size
        plan = self.output_plan if full else compile_plan(self.config, size)
        tables = None
        if not full:
            from parrender.parallel.compositing.upscale import upscale_tables

            tables = upscale_tables(
                upscale_pairs(plan, self.output_plan), plan.output_size, self.output_plan.output_size
            )
        sized = _SizedFrame(_FrameJobs.for_plan(plan, self.background), tables)
        first = next(iter(self._sized.values()), sized)
        if not np.array_equal(sized.jobs.all.depth_slots, first.jobs.all.depth_slots):
            # the workers were given their depth slots once, at start-up
            raise EngineError(f"the plan at {size[0]}x{size[1]} gives the tasks other depth slots")
        self._sized[size] = sized
        return sized

    @property
    def memory(self):
        """The shared frame buffers (``FrameMemory``; None before ``start``)."""
        return self.transport.memory

    @property
    def processes(self) -> list:
        """The worker processes, in task order."""
        return self.transport.processes

    @property
    def worker_info(self) -> list[dict]:
        """Each worker's start-up figures (pid, uploads, GL, times), in task order."""
        return self._supervisor.worker_info

    @property
    def restarts(self) -> int:
        """Workers replaced so far."""
        return self._supervisor.restarts

    @property
    def restart_events(self) -> list[dict]:
        """One entry per replaced worker."""
        return self._supervisor.restart_events

    # -- lifecycle -------------------------------------------------------------------------------
    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> Engine:
        """Create the shared memory, start the workers and wait until every one is ready."""
        if self._started:
            return self
        self._started = True
        t0 = time.perf_counter()
        try:
            self.transport.open(self.layout)
            if self.tiles is not None:  # the queue's memfd goes to every worker (and replacement) at spawn
                queue = self.tiles.open()
                self._supervisor.specs[:] = [
                    dataclasses.replace(s, tile_queue=queue) for s in self._supervisor.specs
                ]
            self._supervisor.start()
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
        self.transport.close()
        if self.tiles is not None:
            self.tiles.close()

    # -- frames ----------------------------------------------------------------------------------
    frames_in_flight = 1
    """Frames a caller may ``submit`` before it must ``collect`` (a pipeline of several engines has more)."""

    def render(self, camera, copy: bool = True, jitter=(0.0, 0.0)) -> np.ndarray:
        """Render one frame of ``camera``; returns the (H, W, 4) uint8 output (a view if ``copy`` is
        False, valid only until the next frame or ``close``). The same as ``submit`` then ``collect``.

        The shares are the plan's, or with balancing on the equalizer's, which then moves them from
        this frame's busy times. A frame in which a worker was replaced is not used to move them:
        its busy time is a fresh process's first draw. ``jitter`` (pixels, ``frame_matrices``)
        moves every task's sample points; anti-aliasing averages jittered frames (``render.accumulate``).
        """
        self.submit(camera, jitter=jitter)
        return self.collect(copy)

    def submit(self, camera, shares=None, jitter=(0.0, 0.0)) -> int:
        """Send the workers the frame of ``camera`` and return at once (its engine frame id); the
        workers draw while the caller does something else (in a pipeline: another engine's frame).

        ``shares``: as ``render_with_shares`` (None: the plan's or the equalizer's); ``jitter``: as
        ``render``'s. One frame may be in flight: ``collect`` it before the next ``submit``.
        """
        self._check_open()
        if self._pending is not None:
            raise EngineError("a frame is already in flight: collect() it before the next submit()")
        t0 = time.perf_counter()
        balanced = shares is None and self.equalizer is not None
        if shares is None and not balanced:
            jobs = self._base
        else:
            jobs = self._jobs_for(self.equalizer.shares if balanced else shares)
        self._frame = jobs
        try:
            self._pending = self._send_draws(camera, jobs, t0, balanced, shares is None, jitter)
        except WorkerError:
            self.close()
            raise
        return self._pending.frame_id

    def collect(self, copy: bool = True) -> np.ndarray:
        """Wait for the frame in flight, composite it and return the output (see ``render``)."""
        self._check_open()
        pending = self._pending
        if pending is None:
            raise EngineError("no frame in flight: submit() one first")
        self._pending = None
        self._frame = pending.jobs
        try:
            image = self._finish(pending, copy)
        except WorkerError:
            # The frame protocol's state is unknown after a failure: stop everything now.
            self.close()
            raise
        timings = self.last_timings
        if pending.balanced and timings.restarts == 0:
            self.equalizer.observe([None if w is None else w.busy for w in timings.workers])
        # a frame with a replaced worker timed a fresh process's start-up, not the scale's cost
        if pending.scaled and self.dfr is not None and not self._scale_frozen and timings.restarts == 0:
            self._use_scale(self.dfr.update_frame_time(time.perf_counter() - pending.t0))
        return image

    def _use_scale(self, scale: float) -> None:
        """Render the frames from the next one on at ``scale``: its plan, and the equalizer's shares carried to it."""
        self.scale = scale
        plan = self._sized_frame(self._render_size(scale)).jobs.plan
        if plan.output_size == self.plan.output_size:
            return
        if self.equalizer is not None:
            moved = equalizer_for(self.config, plan, self.tree)
            moved.shares = rescale_shares(self.equalizer.shares, self.plan, plan)
            moved.frozen = self.equalizer.frozen
            self.equalizer = moved
        self.plan = plan
        self.upscaling = plan.output_size != self.output_plan.output_size
        self._base = self._sized[plan.output_size].jobs
        self._moved = None

    def use_strategy(self, name: str) -> None:
        """Composite the frames from the next one on with the strategy ``name`` (a key of
        ``compositing.registry.STRATEGIES``); the workers keep running.

        The strategy only says who composites which output rows, and the workers composite whatever
        rows a frame's ``Composite`` message gives them, so nothing restarts: a frame after the
        switch has the pixels a fresh engine started with that strategy gives. ``ConfigError`` for
        an unknown name and ``EngineError`` while a frame is in flight (its compositing was
        settled when it was submitted); either way the engine keeps its strategy and runs on.
        """
        strategy = _strategy_named(name, "use_strategy")
        if self._pending is not None:
            raise EngineError("a frame is in flight: collect() it before switching the strategy")
        self.strategy = strategy

    def freeze_balance(self, frozen: bool = True) -> None:
        """Hold the balanced shares and the DFR scale where they are (``frozen``) or let them move again."""
        if self.equalizer is None and self.dfr is None:
            raise EngineError(
                "this engine does not balance (its config's balance.mode is 'none' "
                "and it sets no balance.target_fps)"
            )
        if self.equalizer is not None:
            self.equalizer.frozen = frozen
        self._scale_frozen = frozen

    def render_with_shares(self, camera, shares, copy: bool = True, jitter=(0.0, 0.0)) -> np.ndarray:
        """Render one frame with each task's share replaced by ``shares`` (one ``Share`` per task,
        in plan-pixel coordinates of ``engine.plan``); the workers keep running.

        ``ValueError`` (the engine stays usable) unless the shares cover every pixel with ranges
        partitioning [0, 1) and meet only where the plan transfers depth (``Plan.with_shares``).
        """
        self.submit(camera, shares=shares, jitter=jitter)
        return self.collect(copy)

    def _jobs_for(self, shares) -> _FrameJobs:
        """The compositing of a frame of ``shares`` (the plan's, the last moved ones', or built now)."""
        shares = tuple(shares)
        if shares == self.plan.shares:
            return self._base
        if self._moved is not None and shares == self._moved.plan.shares:
            return self._moved
        self._moved = _FrameJobs.for_plan(self.plan.with_shares(shares), self.background)
        return self._moved

    def _send_draws(
        self, camera, jobs: _FrameJobs, t0: float, balanced: bool, scaled: bool, jitter=(0.0, 0.0)
    ) -> _Pending:
        """Every live task's ``Draw`` of the next frame, sent; what ``_finish`` needs to complete it."""
        from parrender.render.camera import frame_matrices

        self._frame_id += 1
        frame_id = self._frame_id
        supervisor = self._supervisor
        supervisor.frame_id = frame_id
        restarts_before = supervisor.restarts
        plan = jobs.plan
        shares = plan.shares
        tile_frame = None
        if self.tiles is not None:
            # every worker pulls chunks of the whole eye image (a mono root: the config checked it)
            eye = plan.eyes[0]
            matrices = frame_matrices(
                camera,
                self.tree,
                eye.size[0],
                eye.size[1],
                eye=eye.eye,
                eye_base=self.config.eye_base,
                jitter=jitter,
            )
            tile_frame = self.tiles.begin(frame_id, plan, matrices.view)
            live = [t.index for t in plan.tasks]
            draws = {index: Draw(frame_id, matrices, shares, tiles=tile_frame) for index in live}
        else:
            live = [t.index for t in plan.tasks if not t.share.is_empty]
            draws = {}
            for index in live:
                share = shares[index]
                eye = plan.eyes[share.eye_index]
                matrices = frame_matrices(
                    camera, self.tree, eye.size[0], eye.size[1], viewport=share.viewport, eye=share.eye,
                    eye_base=self.config.eye_base, jitter=(jitter[0] + share.jitter[0], jitter[1] + share.jitter[1]),
                )  # fmt: skip  # the frame's (anti-aliasing) plus the task's own (a subpixel compound's sample)
                draws[index] = Draw(frame_id, matrices, shares)
        for index in live:
            supervisor.deliver(index, draws[index])
        return _Pending(
            frame_id,
            jobs,
            live,
            draws,
            t0,
            time.perf_counter(),
            restarts_before,
            balanced,
            scaled,
            tile_frame,
        )

    def _finish(self, pending: _Pending, copy: bool) -> np.ndarray:
        """Wait for the pending frame's draws, composite it, time it (``last_timings``), return its output."""
        frame_id, jobs, t0, t_sent = pending.frame_id, pending.jobs, pending.t0, pending.t_sent
        supervisor = self._supervisor
        supervisor.frame_id = frame_id
        timings = FrameTimings(frame_id)
        plan, memory, timeout = jobs.plan, self.memory, self.config.engine.frame_timeout_s
        if frame_id == 1:
            # the first frame is still start-up: after a fresh install nothing is in numba's cache, so
            # the workers compile their culling and compositing kernels while drawing and compositing it
            timeout = max(timeout, self.config.engine.startup_timeout_s)
        shares = plan.shares
        replies = supervisor.collect(Drawn, frame_id, pending.live, timeout, resend=pending.draws)
        t_done = time.perf_counter()
        memory.shape_output((plan.output_size[1], plan.output_size[0]))
        rois = np.zeros((plan.worker_count, 4), dtype=np.int64)
        stats: list[TaskFrameStats | None] = [None for _ in plan.tasks]
        for index, reply in replies.items():
            rois[index] = reply.roi
            stats[index] = reply.stats
        self.last_rois = rois
        if pending.tiles is not None:
            chunks = pending.tiles.chunks
            try:
                owners = self.tiles.owners(chunks, replies)
            except RuntimeError as exc:
                raise EngineError(f"frame {frame_id}: {exc}") from None
            timings.chunks = [len(replies[i].chunks) if i in replies else 0 for i in range(plan.worker_count)]
            timings.chunk_owners = owners.tolist()
            if (
                chunks.mode == "2d"
            ):  # each tile copied from its owner's slot (the plan's 2D regions have no depth)
                tile_copy = self.tiles.jobs_2d(plan, chunks, owners, jobs.all.depth_slots, self.background)
                jobs = dataclasses.replace(jobs, all=tile_copy, copy=tile_copy)
        workers, height = plan.worker_count, plan.output_size[1]
        if self.strategy.worker_round(workers, height):
            rounds = {
                i: Composite(frame_id, jobs.all, rois, self.strategy.worker_rows(i, workers, height))
                for i in range(workers)
            }
            composited = supervisor.broadcast(rounds, Composited, frame_id, timeout)
            timings.composite = time.perf_counter() - t_done
            for index, reply in composited.items():
                if stats[index] is None:  # an empty task still composites its share of rows
                    stats[index] = TaskFrameStats()
                stats[index].composite = reply.seconds
        rows = self.strategy.master_rows(workers, height)
        timings.composite += jobs.depth.run(memory, rois, rows)
        timings.assemble = jobs.copy.run(memory, rois, rows)
        upscale_tables = self._sized[plan.output_size].upscale_tables
        if upscale_tables is not None:
            timings.upscale = self._upscale(upscale_tables)
        timings.send = t_sent - t0
        timings.render_wait = t_done - t_sent
        slowest = max((s.busy for s in stats if s is not None), default=0.0)
        timings.sync = max(0.0, (t_done - t0) - slowest)
        timings.total = time.perf_counter() - t0
        timings.restarts = supervisor.restarts - pending.restarts_before
        timings.workers = stats
        timings.shares = [{"viewport": list(s.viewport), "db_range": list(s.db_range)} for s in shares]
        timings.scale = self.scale
        timings.render_size = plan.output_size
        self.last_timings = timings
        if upscale_tables is not None:
            image = self._final.view(np.uint8).reshape(self._final.shape[0], self._final.shape[1], 4)
        else:
            image = memory.output_rgba()
        return image.copy() if copy else image

    def _upscale(self, tables: dict) -> float:
        """Resample the composited scaled frame into the full-size output; the seconds it took.

        The master does it, for direct send too. Splitting it over the workers by output row bands
        needs a second round of messages (a band's filter reads scaled rows that neighbouring
        workers composite, so no band may start before every worker has finished compositing),
        and that round costs more than it saves here. Measured A/B on the same frames (2 cores,
        blob-500k, 1280x720, bilinear, medians of 30 frames; loaded machine, noisy): db-2 at
        scale 0.5 / 0.75 took 2.0 / 2.35 ms as worker bands (slowest band busy 0.86 / 1.04 ms)
        against 1.6 / 2.0 ms in the master alone; db-4 2.75 / 2.9 ms against 1.7 / 2.1 ms.
        """
        from parrender.parallel.compositing.upscale import upscale_rows

        t0 = time.perf_counter()
        upscale_rows(
            self._final,
            self.memory.output,
            tables["upscale_src_rects"],
            tables["upscale_dst_rects"],
            self.config.engine.upscale_filter == "bilinear",
            0,
            self._final.shape[0],
        )
        return time.perf_counter() - t0

    def composited_depth(self, out: np.ndarray) -> np.ndarray:
        """The last frame's composited depth into ``out`` ((H, W) of the slots' dtype): the nearest
        depth of the tasks over each output pixel, far (1.0 or 65535) where none drew.

        Only tasks with a depth slot count, so a plan whose every task needs depth (a cluster rank's
        part, whose pixels are depth-composited with other ranks') gives the whole frame's depth.
        """
        from parrender.parallel.compositing.depth import composite_depth

        self._check_open()
        plan = self._frame.plan
        offsets = [plan.eyes[t.share.eye_index].offset for t in plan.tasks]
        return composite_depth(
            out, self.memory.layers_depth, self._frame.all.depth_slots, self.last_rois, offsets
        )

    def ping(self, rounds: int = 100) -> list[float]:
        """Round-trip times (s) of an empty message to every worker and back: the bare sync cost per frame."""
        self._check_open()
        times = []
        for n in range(rounds):
            t0 = time.perf_counter()
            pings = {index: Ping(n) for index in range(self.plan.worker_count)}
            self._supervisor.broadcast(pings, Pong, n, self.config.engine.frame_timeout_s)
            times.append(time.perf_counter() - t0)
        return times

    def _check_open(self) -> None:
        if self._closed or not self._started:
            raise EngineError("the engine is not running (use it as a context manager or call start())")

    def _describe_task(self, index: int) -> str:
        task = self._frame.plan.tasks[index]
        share = task.share
        device = "" if task.device is None else f", EGL device {task.device}"
        return (
            f"worker {index} (eye {share.eye}, viewport {share.viewport}, "
            f"range [{share.db_range[0]:.6g}, {share.db_range[1]:.6g}){device})"
        )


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
        raise EngineError(
            f"{plan.worker_count} workers at {width}x{height} need about {need / 2**30:,.1f} GiB "
            f"(shared memory {layout.nbytes / 2**30:,.1f} GiB, {framebuffer / 2**30:,.2f} GiB of "
            f"framebuffer and {MEMORY_PER_WORKER_BYTES / 2**20:.0f} MiB of process per worker); "
            f"this machine has {available / 2**30:,.1f} GiB available"
        )


def _strategy_named(name: str, where: str) -> CompositingStrategy:
    """The registered compositing strategy ``name``, or a one-line ``ConfigError`` that starts with ``where``."""
    if name not in STRATEGIES:
        raise ConfigError(
            f"{where}: engine.compositing: must be one of "
            f"{', '.join(repr(c) for c in STRATEGIES)}, got {name!r}"
        )
    return STRATEGIES[name]


def _depth_slot_dtype(config: Config) -> str:
    """The dtype of the depth slots for the config's ``depth_transfer`` (validated by ``EngineSettings``)."""
    return "uint16" if config.engine.depth_transfer == "unorm16" else "float32"


def render_reference(
    plan: Plan, tree, camera, settings, eye_base: float = 0.05, ctx=None, jitter=(0.0, 0.0)
) -> np.ndarray:
    """The single-context reference of what ``plan`` outputs: each eye image rendered whole, then placed.

    Mono plans give exactly ``single.render_frame``; stereo plans are placed side by side or merged
    through the anaglyph channel masks, as the engine does. A plan whose tasks carry sub-pixel
    jitters (subpixel compounds) gets, per eye, the mean of one frame per distinct jitter, per
    channel ``(sum + n // 2) // n`` (``CompositeOp.AVERAGE``'s rounding). ``jitter``: as
    ``Engine.render``'s, added to every task's own.
    """
    from parrender.render.single import render_frame

    width, height = plan.output_size
    out = np.full(
        (height, width), color_pixel(getattr(settings, "background", (0, 0, 0, 1))), dtype=np.uint32
    )
    for index, eye in enumerate(plan.eyes):
        jitters = sorted({t.share.jitter for t in plan.tasks if t.share.eye_index == index}) or [(0.0, 0.0)]
        total = np.zeros((eye.size[1], eye.size[0], 4), dtype=np.uint32)
        for sample in jitters:
            frame = render_frame(
                tree,
                camera,
                size=eye.size,
                settings=settings,
                ctx=ctx,
                eye=eye.eye,
                eye_base=eye_base,
                jitter=(sample[0] + jitter[0], sample[1] + jitter[1]),
            )
            total += frame.color
        n = len(jitters)
        mean = ((total + n // 2) // n).astype(np.uint8)
        pixels = np.ascontiguousarray(mean).view(np.uint32).reshape(eye.size[1], eye.size[0])
        ox, oy = eye.offset
        target = out[oy : oy + eye.size[1], ox : ox + eye.size[0]]
        mask = np.uint32(eye.mask)
        target[...] = (target & ~mask) | (pixels & mask)
    return out.view(np.uint8).reshape(height, width, 4)
