"""Time-multiplexing (Equalizer's DPlex): one engine per child of a ``dplex`` root, frames in turn,
several in flight, returned in frame order; and ``open_engine``, the one factory callers use.

Usage (the same whatever the config's root mode)::

    with open_engine(config, model, size, settings) as engine:
        for camera in cameras[:engine.frames_in_flight]:
            engine.submit(camera)
        image = engine.collect()            # the first frame; then submit the next, collect ...
        image = engine.render(camera)       # submit + collect, one frame at a time

``open_engine`` returns a plain ``Engine`` (``frames_in_flight`` 1) for every other config, and for
a ``dplex`` root a ``Pipeline``: child k of the compound (any compound: a task, a ``db``, a
``2d`` ...) becomes an engine of its own, with its own workers and shared memory, compiled from a
config whose root is that child. Frame n (counted from the pipeline's first ``submit``) goes to the
child whose ``n % period == phase`` (``decomp.modes.dplex``). ``submit`` sends that child's Draw
messages and returns; if the child still has an earlier frame in flight, the frames before it are
collected first and held (their images stay valid: a child's output is rewritten only when its next
frame is collected, which comes after them). ``collect`` returns the oldest frame. A caller keeping
``frames_in_flight`` (the child count) frames submitted keeps every child drawing.

llvmpipe threads: unless the config pins ``lp_num_threads``, each child's engine picks them as if
it had the machine alone (``lp_threads_per_worker`` of its own worker count), not of the pipeline's
total. The phases oversubscribe the cores, and that fills the gaps where one frame's rasterizer
threads wait on its serial vertex and binning stage: on 2 cores, 1M triangles, 1280x720, dplex-2
with 2 threads per worker delivered 1.21x single's throughput against 1.04x with 1 (medians of 4
interleaved rounds of ``scripts/bench_dplex.py``, loaded machine).

With ``framerate = true`` on the dplex compound, ``collect`` paces the frames it returns with the
frame-rate equalizer (``balance.framerate``), fed each delivered frame's service time (its slowest
worker's busy time plus the master's compositing) and its child's period.

Failures: each child's supervisor applies the config's ``on_worker_failure``; a ``WorkerError`` that
reaches the pipeline closes every child (the frames in flight are lost with their protocol state)
and is raised again naming the phase. ``close`` stops every child whatever happens.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from dataclasses import dataclass
from typing import Self

from parrender.balance.framerate import FramerateEqualizer
from parrender.config import Config, ConfigError
from parrender.decomp.compound import Plan
from parrender.decomp.modes import dplex
from parrender.decomp.nodes import CompoundSpec, count_tasks
from parrender.parallel.engine import Engine, EngineError, FrameTimings, WorkerError

__all__ = ["Pipeline", "child_configs", "is_dplex", "open_engine"]


def is_dplex(config: Config) -> bool:
    """Whether ``config``'s root is a time-multiplex compound (run by a ``Pipeline``)."""
    return isinstance(config.compound, CompoundSpec) and config.compound.mode == dplex.MODE.name


def open_engine(config: Config, model, size: tuple[int, int] | None = None, settings=None):
    """The engine for ``config`` (not started; a context manager): an ``Engine``, or a ``Pipeline``
    for a ``dplex`` root. Both have ``submit``/``collect``/``render`` and ``frames_in_flight``."""
    if is_dplex(config):
        return Pipeline(config, model, size, settings)
    return Engine(config, model, size=size, settings=settings)


@dataclass(frozen=True)
class Phase:
    """One child of the dplex root: its config, its frames (``period``, ``phase``) and its first task's global index."""

    config: Config
    period: int
    phase: int
    first_task: int


def child_configs(config: Config) -> list[Phase]:
    """Each child of ``config``'s dplex root as a config of its own (one-line ``ConfigError`` where a
    setting cannot be split over the children)."""
    root = config.compound
    slots = dplex.schedule(root)
    if config.balance.target_fps is not None:
        raise ConfigError(
            f"{config.source}: balance.target_fps: dynamic frame resolution is not supported under "
            "a 'dplex' root (each phase's frame time is not the delivered frame rate)"
        )
    engine = config.engine  # lp_num_threads: each child's own rule (see the module docstring)
    phases, first = [], 0
    for k, (child, (period, phase)) in enumerate(zip(root.children, slots)):
        where = f"compound.children[{k}]"
        if isinstance(child, CompoundSpec) and child.mode == dplex.MODE.name:
            raise ConfigError(f"{config.source}: {where}: a 'dplex' compound is allowed only at the root")
        count = count_tasks(child)
        balance = config.balance
        if balance.usage is not None:
            balance = dataclasses.replace(balance, usage=balance.usage[first : first + count])
        try:
            child_config = Config(
                name=f"{config.name}[{k}]",
                compound=child,
                size=config.size,
                eye_layout=config.eye_layout,
                eye_base=config.eye_base,
                engine=engine,
                render=config.render,
                balance=balance,
                source=config.source,
            )
        except ConfigError:
            # the config has something to balance, but not in this child: it runs static
            child_config = Config(
                name=f"{config.name}[{k}]",
                compound=child,
                size=config.size,
                eye_layout=config.eye_layout,
                eye_base=config.eye_base,
                engine=engine,
                render=config.render,
                balance=dataclasses.replace(balance, mode="none", usage=None),
                source=config.source,
            )
        phases.append(Phase(child_config, period, phase, first))
        first += count
    return phases


class Pipeline:
    """One engine per dplex child; see the module docstring. The same interface as ``Engine``."""

    def __init__(self, config: Config, model, size: tuple[int, int] | None = None, settings=None):
        """Construct (spawn nothing) every child's engine for ``config`` (a dplex root) at ``size``."""
        if not is_dplex(config):
            raise EngineError(f"config {config.name!r} has no 'dplex' root: use open_engine")
        self.config = config
        self.model = model
        self.phases = child_configs(config)
        self.slots = [(p.period, p.phase) for p in self.phases]
        self.engines = [Engine(p.config, model, size=size, settings=settings) for p in self.phases]
        first = self.engines[0]
        for k, engine in enumerate(self.engines[1:], start=1):
            if [e.eye for e in engine.output_plan.eyes] != [e.eye for e in first.output_plan.eyes]:
                raise ConfigError(
                    f"{config.source}: compound.children[{k}]: renders other eye images than "
                    "children[0]; every phase must output the same frame"
                )
        self.frames_in_flight = len(self.engines)
        self.settings = first.settings
        self.lp_num_threads = max(e.lp_num_threads for e in self.engines)
        self.output_plan = _joined_plan(config, [e.output_plan for e in self.engines], self.phases)
        params = config.compound.params
        self.pacer = FramerateEqualizer([p.period for p in self.phases]) if params.framerate else None
        self.dfr = None  # refused by child_configs
        self.startup_s = 0.0
        self.last_timings: FrameTimings | None = None
        self._next = 0  # the pipeline frame number of the next submit
        self._queue: deque = deque()  # (frame, child) submitted, not yet collected, oldest first
        self._ready: deque = deque()  # (frame, child, image, timings) collected early, oldest first
        self._closed = False

    # -- what callers read off an engine ---------------------------------------------------------
    @property
    def plan(self) -> Plan:
        """Every child's plan (as its workers run it now) joined: all tasks, numbered across the children."""
        return _joined_plan(self.config, [e.plan for e in self.engines], self.phases)

    @property
    def equalizer(self):
        """The children's load equalizers (None when no child balances)."""
        found = [e.equalizer for e in self.engines if e.equalizer is not None]
        return found or None

    @property
    def worker_info(self) -> list[dict]:
        """Every worker's start-up figures in global task order, each with its ``phase``."""
        return [{**info, "phase": k} for k, e in enumerate(self.engines) for info in e.worker_info]

    @property
    def processes(self) -> list:
        """Every worker process, in global task order."""
        return [p for e in self.engines for p in e.processes]

    @property
    def restarts(self) -> int:
        """Workers replaced so far, over all children."""
        return sum(e.restarts for e in self.engines)

    @property
    def restart_events(self) -> list[dict]:
        """One entry per replaced worker, with its ``phase``."""
        return [{**ev, "phase": k} for k, e in enumerate(self.engines) for ev in e.restart_events]

    # -- lifecycle -------------------------------------------------------------------------------
    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> Pipeline:
        """Start every child's workers (one after the other); any failure stops all of them."""
        t0 = time.perf_counter()
        try:
            for engine in self.engines:
                engine.start()
        except BaseException:
            self.close()
            raise
        self.startup_s = time.perf_counter() - t0
        return self

    def close(self) -> None:
        """Stop every child's workers and release their memory, whatever fails on the way. Idempotent."""
        if self._closed:
            return
        self._closed = True
        errors = []
        for engine in self.engines:
            try:
                engine.close()
            except BaseException as exc:  # noqa: BLE001 - the others are still closed; the first error is raised after
                errors.append(exc)
        self._queue.clear()
        self._ready.clear()
        if errors:
            raise errors[0]

    def freeze_balance(self, frozen: bool = True) -> None:
        """Hold the balancing children's shares (and the pacer's interval) where they are."""
        balancing = [e for e in self.engines if e.equalizer is not None]
        if not balancing and self.pacer is None:
            raise EngineError(
                "this pipeline does not balance (no child has a load equalizer, and framerate is off)"
            )
        for engine in balancing:
            engine.freeze_balance(frozen)
        if self.pacer is not None:
            self.pacer.frozen = frozen

    def use_strategy(self, name: str) -> None:
        """Composite every child's frames from the next submitted one on with the strategy ``name``
        (``Engine.use_strategy``). ``EngineError`` while frames are in flight; every child keeps its
        strategy then, and for an unknown name (``ConfigError``)."""
        self._check_open()
        if self._queue:
            raise EngineError("frames are in flight: collect() them before switching the strategy")
        for engine in self.engines:
            engine.use_strategy(name)  # the first refuses an unknown name before any child has switched

    def ping(self, rounds: int = 100) -> list[float]:
        """Round-trip times (s) to every worker of every child, the children one after the other."""
        self._check_open()
        per = [e.ping(rounds) for e in self.engines]
        return [sum(times) for times in zip(*per)]

    # -- frames ----------------------------------------------------------------------------------
    def render(self, camera, copy: bool = True, jitter=(0.0, 0.0)):
        """``submit`` then ``collect``: one frame, nothing else in flight (returns the oldest if others are)."""
        self.submit(camera, jitter)
        return self.collect(copy)

    def submit(self, camera, jitter=(0.0, 0.0)) -> int:
        """Send the next frame to the child whose phase it is; returns the frame's pipeline number.
        ``jitter``: the frame's sub-pixel offset (``Engine.render``).

        Waits only when that child still has an earlier frame in flight: the frames up to it are
        collected (in order) and held for ``collect``.
        """
        self._check_open()
        frame = self._next
        child = dplex.child_for_frame(self.slots, frame)
        while any(k == child for _, k in self._queue):
            self._ready.append(self._collect_oldest())
        self._guard(child, lambda: self.engines[child].submit(camera, jitter=jitter))
        self._queue.append((frame, child))
        self._next += 1
        return frame

    def collect(self, copy: bool = True):
        """The oldest frame in flight: its (H, W, 4) uint8 image (a view if ``copy`` is False, valid
        until the next ``collect``); ``last_timings`` is its child's timings on global task indices."""
        self._check_open()
        if self._ready:
            _frame, child, image, timings = self._ready.popleft()
        elif self._queue:
            _frame, child, image, timings = self._collect_oldest()
        else:
            raise EngineError("no frame in flight: submit() one first")
        if self.pacer is not None:
            self.pacer.observe(_service_time(timings), self.slots[child][0])
            hold = self.pacer.wait(time.perf_counter())
            if hold > 0:
                time.sleep(hold)
            self.pacer.released(time.perf_counter())
        self.last_timings = timings
        return image.copy() if copy else image

    def _collect_oldest(self):
        frame, child = self._queue.popleft()
        engine = self.engines[child]
        image = self._guard(child, lambda: engine.collect(copy=False))
        return frame, child, image, self._global_timings(child, engine.last_timings)

    def _guard(self, child: int, step):
        """Run one child's ``step``; a worker failure stops the whole pipeline and names the phase."""
        try:
            return step()
        except WorkerError as exc:
            self.close()
            raise WorkerError(
                f"dplex phase {child} (compound.children[{child}]): {exc}", exc.worker, exc.exitcode
            ) from exc

    def _global_timings(self, child: int, timings: FrameTimings) -> FrameTimings:
        """A child's frame timings with its tasks placed among all the pipeline's tasks (others None)."""
        first = self.phases[child].first_task
        total = self.output_plan.worker_count
        workers = [None] * total
        workers[first : first + len(timings.workers)] = timings.workers
        shares = [
            {"viewport": list(t.share.viewport), "db_range": list(t.share.db_range)}
            for t in self.output_plan.tasks
        ]
        shares[first : first + len(timings.shares)] = timings.shares
        return dataclasses.replace(
            timings,
            workers=workers,
            shares=shares,
            phase=child,
            phase_tasks=list(range(first, first + len(timings.workers))),
        )

    def _check_open(self) -> None:
        if self._closed:
            raise EngineError("the pipeline is closed")


def _service_time(timings: FrameTimings) -> float:
    """What one frame cost its child, independent of how long it waited to be collected: the
    slowest worker's busy time plus the master's compositing, assembly and upscaling."""
    busy = max((w.busy for w in timings.workers if w is not None), default=0.0)
    return busy + timings.composite + timings.assemble + timings.upscale


def _joined_plan(config: Config, plans: list[Plan], phases: list[Phase]) -> Plan:
    """The children's plans as one (tasks renumbered across the children; no regions: nothing is
    composited across phases); ``mode`` is ``dplex`` over the children's modes."""
    tasks = []
    for plan, phase in zip(plans, phases):
        tasks.extend(dataclasses.replace(t, index=phase.first_task + t.index) for t in plan.tasks)
    inner = sorted({p.mode for p in plans} - {"single"})
    mode = dplex.MODE.name + ("/" + "+".join(inner) if inner else "")
    first = plans[0]
    return Plan(config.name, first.output_size, tuple(tasks), first.eyes, (), mode)
