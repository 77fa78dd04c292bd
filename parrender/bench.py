"""``parrender bench``: frame-rate benchmark of one (model, config), after eqPly's statistics line.

Every measured frame moves the camera (the eqPly-style spin, one degree a frame, or a camera path
file), renders through the engine and composites; nothing is skipped or cached. The command prints
eqPly's line ``<ms> ms for <n> frames @ <fps> FPS`` (wall time of the measured frames, so its FPS
is a mean) and then medians and 95th percentiles per stage and per worker, taken from the engine's
``FrameTimings``.

Definitions (all times wall-clock seconds in JSON, milliseconds on screen):

* frame: the wall time of one ``engine.render`` call as seen by the benchmark loop;
* cull / draw / readback: per frame, the slowest worker's value of that stage (the critical path);
* sync wait: master time beyond the slowest worker's busy time until its last "done"
  (messaging and scheduling, ``FrameTimings.sync``);
* composite / assemble: the master's depth-compositing / tile-copy time (direct send: the wall time
  of the parallel composite step, which includes the 2D assembly);
* overhead: ``1 - median(slowest worker's draw) / median(frame)``, i.e. the share of a typical
  frame spent outside drawing: culling, readback, messaging, compositing, assembly.

``--no-engine`` renders whole frames in this process with one reused context through
``render_frame`` (no workers, no shared memory, no compositing) so that the engine's own cost shows.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime as _dt
import json
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from parrender.cli import (
    add_camera_arguments,
    add_model_arguments,
    add_render_arguments,
    load_model_from_args,
    parse_size,
    read_camera_path,
    render_settings_from_args,
)
from parrender.parallel.engine import WorkerError
from parrender.measure.stats import TaskFrameStats

SCHEMA = "parrender-bench"
# 2: "failure" (the worker failure that ended a run early); settings gained readback, draw_order, cull_closed
SCHEMA_VERSION = 2
DEFAULT_SIZE = (1280, 720)
DEFAULT_FRAMES = 100
DEFAULT_WARMUP = 3
WORKER_STAGES = ("cull", "draw", "readback")
MASTER_STAGES = ("sync", "composite", "assemble", "upscale")
STAGES = WORKER_STAGES + MASTER_STAGES
STAGE_LABELS = {
    "frame": "frame",
    "cull": "cull",
    "draw": "draw",
    "readback": "readback",
    "sync": "sync wait",
    "composite": "composite",
    "assemble": "assemble",
    "upscale": "upscale",
}
WORKER_COLUMNS = ("cull", "draw", "readback", "composite", "busy")
CSV_COLUMNS = (
    "frame", "config", "mode", "workers", "width", "height", "total_ms", "wall_ms", "send_ms", "cull_ms",
    "draw_ms", "readback_ms", "render_wait_ms", "sync_ms", "composite_ms", "assemble_ms", "upscale_ms", "triangles",
    "roi_pixels",
)  # fmt: skip
OVERHEAD_DEFINITION = "1 - median(slowest worker's draw) / median(frame): share of a frame spent outside drawing"
INTERRUPTED_EXIT = 130
PING_ROUNDS = 20
LABEL_W = 27


# -- progress --------------------------------------------------------------------------------------
class Progress:
    """A one-line progress bar on stderr that stays silent when stderr is not a terminal.

    Piped or captured output (CI logs, ``2> file``) gets no carriage-return noise at all.
    """

    WIDTH = 28
    INTERVAL_S = 0.1

    def __init__(self, stream=None, enabled: bool | None = None):
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            isatty = getattr(self.stream, "isatty", None)
            enabled = bool(isatty and isatty())
        self.enabled = enabled
        self._shown = 0
        self._last = 0.0

    def status(self, text: str) -> None:
        """Show ``text`` alone on the line (for steps without a count, such as a tree build)."""
        self._write(text)

    def update(self, label: str, done: int, total: int) -> None:
        """Show ``label [#####     ] done/total``; redraws at most ten times a second."""
        if not self.enabled:
            return
        now = time.monotonic()
        if done < total and now - self._last < self.INTERVAL_S:
            return
        self._last = now
        filled = int(self.WIDTH * done / total) if total else self.WIDTH
        self._write(f"{label} [{'#' * filled}{' ' * (self.WIDTH - filled)}] {done}/{total}")

    def clear(self) -> None:
        """Erase the line, so that the next output starts clean."""
        if self.enabled and self._shown:
            self.stream.write("\r" + " " * self._shown + "\r")
            self.stream.flush()
            self._shown = 0

    def _write(self, text: str) -> None:
        if not self.enabled:
            return
        pad = max(0, self._shown - len(text))
        self.stream.write("\r" + text + " " * pad)
        self.stream.flush()
        self._shown = len(text)


# -- machine ---------------------------------------------------------------------------------------
def cpu_model() -> str:
    """The CPU model name from ``/proc/cpuinfo`` (falls back to ``platform.processor()``)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() in ("model name", "Hardware", "Processor", "cpu model") and value.strip():
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info(gl: dict | None = None) -> dict:
    """The machine a run measured: CPU, cores, memory, OS, Python and the GL renderer."""
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count() or 1
    memory = 0
    try:
        memory = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        pass
    return {
        "hostname": platform.node(),
        "cpu_model": cpu_model(),
        "cores": os.cpu_count() or 1,
        "usable_cores": usable,
        "memory_bytes": int(memory),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "gl": dict(gl or {}),
    }


# -- cameras ---------------------------------------------------------------------------------------
def camera_sequence(camera_path=None, view=None, start: int = 0, fit=None) -> tuple[Callable[[int], object], str]:
    """``(frame -> Camera, description)``: the eqPly spin, a spin from ``view``, or a camera path.

    Frame numbers may be negative (warm-up frames run before frame 0), so the measured frames are
    the same whatever the warm-up. ``fit = (tree, (width, height))`` puts the default spin at the
    distance where the model's bounding sphere fills the view (``camera.fit_distance``); ``view``
    and camera paths keep their own distances.
    """
    from parrender.render.camera import (DEFAULT_DISTANCE, Camera, CameraPath, fit_distance, load_camera_path,
                                         spin_camera)

    first = f", first frame {start}" if start else ""
    if camera_path is not None:
        # a loaded path is used as it is: callers that check the file early do not read it twice
        path = camera_path if isinstance(camera_path, CameraPath) else load_camera_path(camera_path)
        camera_path = path.source
        return (lambda f: path.camera_at(start + f)), f"path {camera_path} ({path.loop_frames} frames a loop{first})"
    if view is not None:
        azimuth, elevation, distance = view
        return (
            lambda f: Camera.orbit(azimuth + (start + f) % 360, elevation, distance)
        ), f"spin from azimuth {azimuth:g}, elevation {elevation:g}, distance {distance:g}, 1 deg a frame{first}"
    if fit is None:
        return (lambda f: spin_camera(start + f)), f"spin, 1 deg a frame{first}"
    tree, (width, height) = fit
    distance = fit_distance(tree, width / height) if tree is not None else DEFAULT_DISTANCE
    return (lambda f: spin_camera(start + f, distance=distance)), \
        f"spin at distance {distance:.4g} (bounding sphere fitted to the view), 1 deg a frame{first}"


# -- in-process target -----------------------------------------------------------------------------
class InProcessTarget:
    """``--no-engine``: whole frames rendered in this process with one context and one reused renderer.

    Looks like an ``Engine`` to the frame loop (``render``, ``last_timings``, ``startup_s``). Like
    a single engine worker it reads back only colour, into one preallocated frame (nothing
    composites by depth here); the pseudo-worker's readback is the rest of the call beyond cull,
    clear and draw, so it also holds the (tiny) matrix set-up.
    """

    def __init__(self, tree, size: tuple[int, int], settings):
        from parrender.render.context import context_info
        from parrender.render.renderer import Renderer
        from parrender.render.single import default_context

        self.tree = tree
        self.size = size
        self.settings = settings
        t0 = time.perf_counter()
        self.ctx = default_context()
        self.renderer = Renderer(self.ctx, tree, settings)
        self.startup_s = time.perf_counter() - t0
        self.gl = context_info(self.ctx)
        self.last_timings = None
        self._frame_id = 0
        self._color = np.zeros((size[1], size[0], 4), dtype=np.uint8)

    def __enter__(self) -> InProcessTarget:
        return self

    def __exit__(self, *exc) -> None:
        self.renderer.release()

    def render(self, camera, copy: bool = True) -> np.ndarray:
        """Render one whole frame; returns its (H, W, 4) uint8 color (a view of a reused buffer if not ``copy``)."""
        from parrender.parallel.engine import FrameTimings
        from parrender.render.camera import frame_matrices

        self._frame_id += 1
        t0 = time.perf_counter()
        width, height = self.size
        result = self.renderer.render(frame_matrices(camera, self.tree, width, height), size=self.size)
        self.renderer.read_into(self._color)
        total = time.perf_counter() - t0
        t = result.timings
        cull, clear, draw = (float(t.get(k, 0.0)) for k in ("cull", "clear", "draw"))
        _, _, w, h = result.roi
        worker = TaskFrameStats(
            cull=cull, clear=clear, draw=draw, readback=max(0.0, total - cull - clear - draw), busy=total,
            leaves=int(result.leaf_count), triangles=int(result.triangle_count), roi_pixels=int(w * h),
        )
        self.last_timings = FrameTimings(self._frame_id, total=total, render_wait=total, workers=[worker])
        return self._color.copy() if copy else self._color


# -- results ---------------------------------------------------------------------------------------
@dataclass
class BenchResult:
    """What one benchmark run measured, plus everything needed to compare it with other runs later."""

    config: dict
    model: dict
    settings: dict
    size: tuple[int, int]
    frames_requested: int
    warmup: int
    camera: str
    engine: bool
    demo_colors: bool = False
    frames: list[dict] = field(default_factory=list)
    startup_s: float = 0.0
    worker_info: list[dict] = field(default_factory=list)
    gl: dict = field(default_factory=dict)
    ping_s: list[float] = field(default_factory=list)
    complete: bool = False
    interrupted: bool = False
    failure: str | None = None  # the worker failure that ended the run early, if one did
    started: str = ""
    restarts: int = 0  # workers the engine replaced (on_worker_failure = "restart")
    restart_events: list[dict] = field(default_factory=list)

    def summary(self) -> dict:
        """Medians and percentiles of the measured frames (see :func:`summarize`) and of the pings."""
        summary = summarize(self.frames)
        summary["ping_ms"] = _stats_ms(self.ping_s) if self.ping_s else None
        return summary

    def to_json(self, command_line: list[str] | None = None) -> dict:
        """The JSON document: schema, run identity, every frame and the summary."""
        return {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "complete": self.complete,
            "failure": self.failure,
            "started": self.started,
            "command_line": list(command_line if command_line is not None else sys.argv),
            "units": "seconds (keys ending in _ms: milliseconds)",
            "machine": machine_info(self.gl),
            "config": self.config,
            "model": self.model,
            "settings": self.settings,
            "size": list(self.size),
            "frames_requested": self.frames_requested,
            "frames_measured": len(self.frames),
            "warmup": self.warmup,
            "camera": self.camera,
            "engine": self.engine,
            "demo_colors": self.demo_colors,
            "startup_s": self.startup_s,
            "ping_s": self.ping_s,
            "restarts": self.restarts,
            "restart_events": self.restart_events,
            "workers": self.worker_info,
            "overhead_definition": OVERHEAD_DEFINITION,
            "summary": self.summary(),
            "frames": self.frames,
        }


def model_info(model, load_s: float) -> dict:
    """The JSON description of a ``LoadedModel``."""
    tree = model.tree
    return {
        "name": model.name,
        "source": model.source,
        "triangles": int(model.source_triangles),
        "tree_triangles": int(tree.triangle_count),
        "leaves": int(tree.leaf_count),
        "content_hash": model.content_hash,
        "comments": list(getattr(model, "comments", []) or []),
        "cache_path": str(model.cache_path) if model.cache_path else None,
        "cache_hit": bool(getattr(model, "cache_hit", False)),
        "load_s": load_s,
        "timings_s": dict(model.timings),
    }


def config_info(config, plan=None, engine: bool = True) -> dict:
    """The JSON description of a config as run (``engine=False``: the in-process path)."""
    if not engine:
        return {"name": "no-engine", "mode": "in-process", "workers": 0, "compositing": "none",
                "source": config.source, "lp_num_threads": None, "tasks": []}
    return {
        "name": config.name,
        "mode": plan.mode,
        "workers": plan.worker_count,
        "compositing": config.engine.compositing,
        "source": config.source,
        "eye_layout": config.eye_layout,
        **frame_knobs(config, plan.output_size),
        "lp_num_threads": None,  # filled in once the engine has chosen
        "tasks": [
            {"index": t.index, "eye": t.share.eye, "viewport": list(t.share.viewport), "db_range": list(t.share.db_range),
             "needs_depth": t.needs_depth}
            for t in plan.tasks
        ],
    }


def frame_knobs(config, size) -> dict:
    """The config's frame-level speed/accuracy knobs as run, and the size the workers render at."""
    from parrender.decomp.compound import scaled_size

    engine = config.engine
    return {
        "depth_transfer": engine.depth_transfer,
        "resolution_scale": engine.resolution_scale,
        "upscale_filter": engine.upscale_filter,
        "render_size": list(scaled_size(config, size, engine.resolution_scale)),
    }


def frame_record(index: int, timings, wall: float) -> dict:
    """One measured frame: the engine's ``FrameTimings`` plus its number and the loop's wall time."""
    record = timings.as_dict()
    record["frame"] = index
    record["wall"] = wall
    return record


def stage_series(frames: list[dict]) -> dict[str, np.ndarray]:
    """Per-frame seconds of every stage: ``frame`` (wall), worker stages as the slowest worker's value."""
    series: dict[str, list[float]] = {name: [] for name in ("frame", "total", "send", "render_wait") + STAGES}
    for rec in frames:
        workers = [w for w in rec.get("workers", []) if w]
        series["frame"].append(rec.get("wall", rec.get("total", 0.0)))
        for key in ("total", "send", "render_wait") + MASTER_STAGES:
            series[key].append(float(rec.get(key, 0.0)))
        for key in WORKER_STAGES:
            series[key].append(max((float(w.get(key, 0.0)) for w in workers), default=0.0))
    return {k: np.asarray(v, dtype=np.float64) for k, v in series.items()}


def _stats_ms(values) -> dict:
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return {"median": None, "p95": None, "min": None, "max": None, "mean": None}
    ms = values * 1000.0
    return {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "min": float(ms.min()),
            "max": float(ms.max()), "mean": float(ms.mean())}


def summarize(frames: list[dict]) -> dict:
    """Summary of measured frames, in ms: per stage and per worker median/p95, FPS and overhead.

    ``fps_median`` is ``1000 / median frame ms``; ``fps_mean`` is eqPly's figure (frames over their
    summed wall time); ``overhead`` follows ``OVERHEAD_DEFINITION``.
    """
    n = len(frames)
    series = stage_series(frames)
    wall_total = float(series["frame"].sum()) if n else 0.0
    frame_ms = _stats_ms(series["frame"])
    summary = {
        "frames": n,
        "wall_total_ms": wall_total * 1000.0,
        "fps_mean": n / wall_total if wall_total > 0 else None,
        "fps_median": 1000.0 / frame_ms["median"] if n and frame_ms["median"] > 0 else None,
        "frame_ms": frame_ms,
        "stages_ms": {k: _stats_ms(series[k]) for k in ("total", "send", "render_wait") + STAGES},
        "overhead": None,
        "workers": [],
    }
    if n and frame_ms["median"] > 0:
        summary["overhead"] = max(0.0, 1.0 - summary["stages_ms"]["draw"]["median"] / frame_ms["median"])
    worker_count = max((len(rec.get("workers", [])) for rec in frames), default=0)
    for i in range(worker_count):
        per = [rec["workers"][i] for rec in frames if i < len(rec.get("workers", [])) and rec["workers"][i]]
        entry = {"index": i, "frames": len(per)}
        for key in WORKER_COLUMNS:
            entry[key] = _stats_ms([float(w.get(key, 0.0)) for w in per])
        for key in ("triangles", "leaves", "roi_pixels"):
            entry[f"{key}_median"] = float(np.median([w.get(key, 0) for w in per])) if per else None
        summary["workers"].append(entry)
    return summary


# -- measuring ------------------------------------------------------------------------------------
def run_benchmark(model, config, size, settings, frames: int, warmup: int, camera_at, camera_desc: str,
                  *, engine: bool = True, demo_colors: bool = False, progress: Progress | None = None,
                  load_s: float = 0.0, after=None, label: str = "") -> BenchResult:
    """Start the engine (or the in-process target), run ``warmup`` then ``frames`` frames, and stop.

    ``camera_at(frame)`` gives each frame's camera (warm-up frames are ``-warmup .. -1``).
    ``after(target)``, if given, runs while the workers are still up (the report renders its
    pictures there). Ctrl-C anywhere stops the run cleanly: the result comes back with
    ``interrupted=True`` and ``complete=False`` holding the frames measured so far.
    """
    from parrender.decomp.compound import compile_plan
    from parrender.parallel.engine import Engine, apply_overrides

    progress = progress or Progress(enabled=False)
    prefix = f"{label} " if label else ""
    if demo_colors:  # each engine task then shows its own colour
        settings = dataclasses.replace(settings, color_mode="demo")
    if engine:
        plan = compile_plan(config, size)
        run_settings = apply_overrides(settings, config)
    else:
        plan = None
        run_settings = settings
    out_size = plan.output_size if plan is not None else tuple(size)
    result = BenchResult(
        config=config_info(config, plan, engine=engine), model=model_info(model, load_s),
        settings=dict(plain(dataclasses.asdict(run_settings)), **(frame_knobs(config, out_size) if engine else {})),
        size=out_size, frames_requested=frames,
        warmup=warmup, camera=camera_desc, engine=engine, demo_colors=demo_colors,
        started=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    )  # fmt: skip
    target = None
    try:
        progress.status(f"{prefix}starting {'engine' if engine else 'context'}...")
        if engine:
            target = Engine(config, model, size=size, settings=settings)
        else:
            target = InProcessTarget(model.tree, out_size, run_settings)
        with target:
            result.startup_s = target.startup_s
            if engine:
                result.worker_info = list(target.worker_info)
                result.gl = dict(target.worker_info[0].get("gl", {})) if target.worker_info else {}
                result.config["lp_num_threads"] = target.lp_num_threads
            else:
                result.gl = dict(target.gl)
            for k in range(warmup):
                progress.update(f"{prefix}warm-up", k, warmup)
                target.render(camera_at(k - warmup), copy=False)
            for i in range(frames):
                progress.update(f"{prefix}frames ", i, frames)
                camera = camera_at(i)
                t0 = time.perf_counter()
                target.render(camera, copy=False)
                wall = time.perf_counter() - t0
                result.frames.append(frame_record(i, target.last_timings, wall))
            progress.update(f"{prefix}frames ", frames, frames)
            if engine:
                # the bare message round trip to every worker: the floor under "sync wait"
                result.ping_s = target.ping(PING_ROUNDS)
            result.complete = True
            if after is not None:
                after(target)
    except KeyboardInterrupt:
        result.complete = False
        result.interrupted = True
    except WorkerError as exc:
        # the frames measured so far are kept: the caller may write them before it reports the failure
        result.complete = False
        result.failure = str(exc)
        exc.partial_result = result
        raise
    finally:
        progress.clear()
        result.restarts = int(getattr(target, "restarts", 0))
        result.restart_events = plain(list(getattr(target, "restart_events", [])))
    return result


def plain(value):
    """JSON-friendly copy: tuples to lists, numpy scalars to Python numbers."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


# -- output ---------------------------------------------------------------------------------------
def eqply_line(summary: dict) -> str:
    """eqPly's statistics line: ``<ms> ms for <n> frames @ <fps> FPS`` (wall time, mean FPS)."""
    fps = summary["fps_mean"] or 0.0
    return f"{summary['wall_total_ms']:.1f} ms for {summary['frames']} frames @ {fps:.2f} FPS"


def _ms(value) -> str:
    return "-" if value is None else f"{value:.2f}"


def _task_text(task: dict) -> str:
    parts = []
    if task["eye"] != "mono":
        parts.append(task["eye"])
    x, y, w, h = task["viewport"]
    parts.append(f"{w}x{h}+{x}+{y}")
    a, b = task["db_range"]
    if (a, b) != (0.0, 1.0):
        parts.append(f"range [{a:.3g}, {b:.3g})")
    return " ".join(parts)


def format_report(result: BenchResult) -> str:
    """The text printed after a run: eqPly's line, the run's identity, the stage and worker tables."""
    s = result.summary()
    cfg, mdl = result.config, result.model
    lines = [eqply_line(s), ""]
    where = f"{cfg['workers']} worker{'' if cfg['workers'] == 1 else 's'}" if result.engine else "no engine"
    lines.append(f"config     {cfg['name']}  ({cfg['mode']}, {where}, compositing {cfg['compositing']})")
    lines.append(f"model      {mdl['name']}  ({mdl['triangles']:,} triangles, {mdl['leaves']} leaves)")
    lines.append(f"output     {result.size[0]}x{result.size[1]}, {result.settings.get('shading')} shading, "
                 f"camera {result.camera}")
    renderer = result.gl.get("renderer", "?")
    lines.append(f"GL         {renderer}")
    hit = "cache hit" if mdl.get("cache_hit") else "built"
    lines.append(f"model load {mdl['load_s']:.2f} s ({hit})    "
                 f"{'engine start-up' if result.engine else 'context'} {result.startup_s:.2f} s    "
                 f"warm-up {result.warmup} frames" + (f"    worker restarts {result.restarts}" if result.engine else ""))
    if not s["frames"]:
        lines.append("")
        lines.append("no frames measured")
        return "\n".join(lines)
    lines.append("")
    lines.append(f"{'stage':<{LABEL_W}}{'median ms':>11}{'p95 ms':>10}")
    rows = [("frame", s["frame_ms"])]
    for key in STAGES:
        label = STAGE_LABELS[key] + (" (slowest worker)" if key in WORKER_STAGES and result.engine else "")
        rows.append((label, s["stages_ms"][key]))
    for label, st in rows:
        lines.append(f"{label:<{LABEL_W}}{_ms(st['median']):>11}{_ms(st['p95']):>10}")
    fps = s["fps_median"]
    overhead = s["overhead"]
    if fps:
        lines.append(f"{'FPS (median frame)':<{LABEL_W}}{fps:>11.2f}")
    if overhead is not None:
        lines.append(f"{'overhead':<{LABEL_W}}{overhead * 100:>10.1f}%   (time outside the slowest worker's draw)")
    if result.ping_s:
        ping = _stats_ms(result.ping_s)
        lines.append(f"{'ping (all workers)':<{LABEL_W}}{_ms(ping['median']):>11}{_ms(ping['p95']):>10}"
                     f"   (bare message round trip, {len(result.ping_s)} rounds)")
    lines.append("")
    tasks = cfg.get("tasks") or []
    header = f"{'worker':<8}{'task':<30}{'triangles':>11}" + "".join(f"{c:>17}" for c in WORKER_COLUMNS)
    lines.append(header)
    lines.append(f"{'':<49}" + "".join(f"{'median / p95':>17}" for _ in WORKER_COLUMNS))
    for w in s["workers"]:
        task = _task_text(tasks[w["index"]]) if w["index"] < len(tasks) else "whole frame, in-process"
        tris = "-" if w["triangles_median"] is None else f"{w['triangles_median']:,.0f}"
        cells = "".join(f"{_ms(w[c]['median']) + ' / ' + _ms(w[c]['p95']):>17}" for c in WORKER_COLUMNS)
        lines.append(f"{w['index']:<8}{task[:29]:<30}{tris:>11}{cells}")
    if not result.complete:
        lines.append("")
        lines.append(f"incomplete: {len(result.frames)} of {result.frames_requested} frames measured")
    return "\n".join(lines)


def write_json(path, result: BenchResult, command_line: list[str] | None = None) -> None:
    """Write the run's JSON document (atomically: a partial file never replaces a good one)."""
    path = Path(path)
    doc = result.to_json(command_line)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1, allow_nan=False, default=json_default) + "\n")
    os.replace(tmp, path)


def json_default(value):
    """``json.dumps`` fallback for numpy scalars and arrays and paths."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


def csv_rows(result: BenchResult) -> list[dict]:
    """One row a frame, IceT SimpleTiming-style: run identity columns then per-stage milliseconds."""
    series = stage_series(result.frames)
    cfg = result.config
    rows = []
    for i, rec in enumerate(result.frames):
        workers = [w for w in rec.get("workers", []) if w]
        row = {"frame": rec["frame"], "config": cfg["name"], "mode": cfg["mode"], "workers": cfg["workers"],
               "width": result.size[0], "height": result.size[1]}
        for key in ("total", "send", "render_wait") + STAGES:
            row[f"{key}_ms"] = f"{series[key][i] * 1000:.4f}"
        row["wall_ms"] = f"{series['frame'][i] * 1000:.4f}"
        row["triangles"] = sum(int(w.get("triangles", 0)) for w in workers)
        row["roi_pixels"] = sum(int(w.get("roi_pixels", 0)) for w in workers)
        rows.append(row)
    return rows


def write_csv(path, result: BenchResult) -> None:
    """Write one CSV row per measured frame, with a header (columns: ``CSV_COLUMNS``)."""
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        writer.writerows(csv_rows(result))


# -- command --------------------------------------------------------------------------------------
def check_frame_counts(args) -> None:
    """Refuse ``--frames`` < 1 and ``--warmup`` < 0, and output paths that cannot be written
    (shared by bench, compare and trade: a bad path fails before the run, not after it)."""
    from parrender.cli import check_writable

    for name, flag in (("json", "--json"), ("csv", "--csv"), ("plot", "--plot")):
        check_writable(getattr(args, name, None), flag)
    if getattr(args, "output", None) is not None:
        check_writable(args.output, "-o", directory=True)
    if args.frames < 1:
        raise ValueError(f"--frames must be at least 1, got {args.frames}")
    if args.warmup < 0:
        raise ValueError(f"--warmup must be >= 0, got {args.warmup}")


def cmd_bench(args) -> int:
    """Run the benchmark the arguments describe; print the figures; write JSON/CSV if asked."""
    from parrender.config import resolve_config

    progress = Progress()
    check_frame_counts(args)
    config = apply_engine_arguments(resolve_config(args.config), args)
    if args.no_engine and any(getattr(args, k, None) is not None for k in ENGINE_FLAGS):
        raise ValueError("--no-engine renders in this process: --depth-transfer, --resolution-scale and "
                         "--upscale-filter apply only to the engine")
    if args.no_engine and config.worker_count() != 1:
        raise ValueError(f"--no-engine renders the whole frame in one context; it cannot run config "
                         f"{config.name!r} ({config.worker_count()} workers): drop -c or use -c single")
    size = args.size or config.size or DEFAULT_SIZE
    settings = render_settings_from_args(args)
    camera_path = read_camera_path(args)  # a bad camera path fails before the model loads

    try:
        progress.status("loading model (building the kd-tree if it is not cached)...")
        t0 = time.perf_counter()
        model = load_model_from_args(args)
        load_s = time.perf_counter() - t0
    finally:
        progress.clear()
    camera_at, camera_desc = camera_sequence(camera_path, args.view, args.frame, fit=(model.tree, size))
    try:
        result = run_benchmark(
            model, config, size, settings, args.frames, args.warmup, camera_at, camera_desc,
            engine=not args.no_engine, demo_colors=args.demo_colors, progress=progress, load_s=load_s,
        )  # fmt: skip
    except WorkerError as exc:
        # a worker died mid-run: keep what was measured, as Ctrl-C does, then fail with its message
        # (a run that never measured a frame, e.g. one whose workers failed to start, writes nothing)
        partial = getattr(exc, "partial_result", None)
        if partial is not None and partial.frames:
            _write_outputs(args, partial)
        raise
    print(format_report(result))
    _write_outputs(args, result)
    if result.interrupted:
        print("parrender: interrupted", file=sys.stderr)
        return INTERRUPTED_EXIT
    return 0


def _write_outputs(args, result: BenchResult) -> None:
    """The ``--json`` and ``--csv`` files of a run (complete or not)."""
    if args.json is not None:
        write_json(args.json, result, [Path(sys.argv[0]).name] + sys.argv[1:])
        print(f"\nwrote {args.json}")
    if args.csv is not None:
        write_csv(args.csv, result)
        print(f"wrote {args.csv}")


def add_bench_arguments(parser: argparse.ArgumentParser) -> None:
    """Frame count, warm-up, size, camera and render options (shared with ``compare``)."""
    parser.add_argument("--frames", type=int, default=DEFAULT_FRAMES,
                        help=f"frames to measure (default {DEFAULT_FRAMES})")
    parser.add_argument("--warmup", type=int, default=DEFAULT_WARMUP,
                        help=f"frames rendered before measuring (JIT, shader and cache warm-up; default {DEFAULT_WARMUP})")
    parser.add_argument("--size", type=parse_size, default=None,
                        help="WIDTHxHEIGHT (default: the config's size, else 1280x720)")
    add_render_arguments(parser)
    parser.add_argument("--depth-transfer", choices=("float32", "unorm16"), default=None,
                        help="depth DB workers hand to compositing (default: the config's, else float32)")
    parser.add_argument("--resolution-scale", type=parse_resolution_scale, default=None, metavar="S",
                        help="render at round(S * size), 0 < S <= 1, and upscale (default: the config's, else 1)")
    parser.add_argument("--upscale-filter", choices=("bilinear", "nearest"), default=None,
                        help="filter of the upscale when S < 1 (default: the config's, else bilinear)")


ENGINE_FLAGS = ("depth_transfer", "resolution_scale", "upscale_filter")
"""``add_bench_arguments`` destinations that override the config's ``[engine]`` table."""


def parse_resolution_scale(text: str) -> float:
    """argparse type of ``--resolution-scale``: a number in (0, 1]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1], got {text!r}") from None
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {text!r}")
    return value


def apply_engine_arguments(config, args):
    """``config`` with the command line's ``--depth-transfer``/``--resolution-scale``/``--upscale-filter``
    (those given) replacing its ``[engine]`` values."""
    changes = {k: getattr(args, k) for k in ENGINE_FLAGS if getattr(args, k, None) is not None}
    if not changes:
        return config
    return dataclasses.replace(config, engine=dataclasses.replace(config.engine, **changes))


BENCH_EPILOG = f"""\
figures:
  eqPly line   wall time of the measured frames, their count and mean FPS
  frame        wall time of one render call; FPS (median frame) = 1000 / median frame ms
  cull, draw, readback
               per frame the slowest worker's value (the critical path)
  sync wait    master time beyond the slowest worker's busy time (messaging, scheduling)
  composite    depth compositing (direct send: the whole parallel composite step)
  assemble     copying 2D tiles and eyes into the output (serial compositing only)
  upscale      resampling the scaled render to the output size (--resolution-scale < 1)
  overhead     {OVERHEAD_DEFINITION}
All statistics are medians and 95th percentiles over the measured frames, never means.
The camera spins one degree a frame (eqPly's default); --view sets the spin's start and
distance, --camera-path replays an eqPly path, --frame offsets the first frame.
Ctrl-C stops the run, writes what was measured (JSON "complete": false) and exits 130.
"""


def register_cli(subparsers) -> None:
    """Add ``bench`` to the ``parrender`` command line."""
    parser = subparsers.add_parser(
        "bench", help="frame-rate benchmark of one config (eqPly's statistics)",
        description="Render a spinning (or path-driven) camera through the engine and report frame "
                    "times per stage and per worker.",
        epilog=BENCH_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    add_model_arguments(parser)
    parser.add_argument("-c", "--config", default=None,
                        help="decomposition config (file or shipped name, e.g. db-2; default single)")
    add_bench_arguments(parser)
    add_camera_arguments(parser)
    parser.add_argument("--demo-colors", action="store_true", help="tint each worker's part with its own colour")
    parser.add_argument("--no-engine", action="store_true",
                        help="render in this process with one context (no workers) to show the engine's cost")
    parser.add_argument("--json", type=Path, default=None, help="write every frame's timings and the run's identity")
    parser.add_argument("--csv", type=Path, default=None, help="write one row per frame (IceT SimpleTiming style)")
    parser.set_defaults(func=cmd_bench)
