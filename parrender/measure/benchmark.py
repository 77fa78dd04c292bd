"""One benchmark run: start the engine (or the in-process target), render warm-up and measured frames, stop.

Every measured frame moves the camera (``camera_at(frame)``), renders and composites; nothing is
skipped or cached. The run's identity (config as run, model, settings, machine) and every frame's
``FrameTimings`` go into a ``BenchResult``, whose JSON document is schema ``parrender-bench``.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import os
import sys
import time
from dataclasses import dataclass, field

from parrender import knobs
from parrender.config import DFR_KEYS, TILE_KEYS
from parrender.measure.run import Progress, machine_info, plain
from parrender.measure.summary import (
    INTERVAL_DEFINITION,
    JITTER_DEFINITION,
    LATENCY_DEFINITION,
    OVERHEAD_DEFINITION,
    THROUGHPUT_DEFINITION,
    FrameRecord,
    stats_ms,
    summarize,
)

SCHEMA = "parrender-bench"
# 2: "failure" (the worker failure that ended a run early); settings gained readback, draw_order, cull_closed
# 3: config gained "balance" (the [balance] table as run, with "frozen"); every frame gained "shares"
#    (each task's viewport and db_range), "imbalance" and "idle_share"; the summary gained
#    "imbalance_median" and "idle_share_median"
#    Dynamic frame resolution added optional keys without a bump (readers of 3 ignore what they do
#    not know, and nothing existing changed meaning): every frame's "scale" and "render_size", the
#    summary's "scale_median", and in "balance" the DFR keys, present only when target_fps is set.
#    Per-compound balance tables and leaf uploads too: "balance"'s "nodes" (compounds with their own
#    table), every worker's frame stats' "upload", "upload_bytes" and "resident_bytes", and the
#    summary's "uploads" (per worker: start-up upload and re-uploads; ``upload_summary``)
#    Time-multiplexing (dplex) added optional keys without a bump, for every config: each frame's
#    "latency" (= "wall") and "interval" (null with one frame in flight: read it as "wall"), "phase"
#    and "phase_tasks" (null outside dplex); the summary's "throughput_fps", "latency_ms",
#    "interval_ms" and "jitter_ms"; the run's "frames_in_flight" and "delivery_definitions"
# 4: repeated rounds (``--rounds``): "rounds_requested", "rounds" (each round's frame times and
#    start-up), every frame's "round", "statistics" (``statistics.SettingFigures``: median, 95%
#    intervals, spread), "noise" (``noise.NoiseRecord``), "verdict" and, against a baseline file,
#    "baseline" (``baseline.BaselineCheck``); version 2 and 3 files are still read as baselines
#    The detail cut's levels added optional keys without a bump (nothing existing changed meaning):
#    every worker's frame stats' "level_nodes" and "level_triangles" (per tree depth, 0 the root) and
#    the summary's "levels" (``summary.level_summary``; null in a run without them); the settings'
#    "color_mode" may be "levels" (``--demo-colors levels``, "demo_colors" is then true)
SCHEMA_VERSION = 4
PING_ROUNDS = 20
PLANTED_SLOWDOWN_ENV = "PARRENDER_PLANTED_SLOWDOWN"
"""A test aid, off by default: a share (``0.3``) of each frame's own time slept after it is collected
and inside its measured time, so every frame is that much slower whatever the model, machine or
config (``scripts/check_baseline.py`` plants a 30% slowdown with it to prove ``--baseline`` sees one)."""


def planted_slowdown() -> float:
    """The share ``PARRENDER_PLANTED_SLOWDOWN`` asks for (0: unset); ``ValueError`` for a bad value."""
    raw = os.environ.get(PLANTED_SLOWDOWN_ENV, "").strip()
    if not raw:
        return 0.0
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"{PLANTED_SLOWDOWN_ENV}={raw!r}: expected a share such as 0.3") from None
    if not (0.0 <= value <= 100.0):
        raise ValueError(f"{PLANTED_SLOWDOWN_ENV}={raw!r}: expected a share from 0 to 100")
    return value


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
    demo_colors: bool | str = False  # True or 'workers': each task's tint; 'levels': each tree depth's
    frames: list[FrameRecord] = field(default_factory=list)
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
    frames_in_flight: int = 1  # frames the loop kept submitted (a dplex pipeline's child count)
    # repeated rounds (``combine_rounds``): what each round measured, and each frame's round
    rounds_requested: int = 1
    rounds: list[dict] = field(default_factory=list)
    frame_rounds: list[int] = field(default_factory=list)
    statistics: dict | None = None  # ``statistics.SettingFigures.to_json``
    noise: dict | None = None  # ``noise.NoiseRecord.to_json``
    verdict: dict | None = None  # ``{"text": ..., "sentences": [...]}``
    baseline: dict | None = None  # ``baseline.BaselineCheck.to_json``

    def rounds_ms(self) -> list[list[float]]:
        """Each round's frame times in ms (one round when the run was not repeated)."""
        if self.rounds:
            return [list(r["frames_ms"]) for r in self.rounds]
        return [[1000.0 * rec.delivered_every for rec in self.frames]]

    def summary(self) -> dict:
        """Medians and percentiles of the measured frames (``summary.summarize``) and of the pings."""
        summary = summarize(self.frames)
        summary["ping_ms"] = stats_ms(self.ping_s) if self.ping_s else None
        summary["uploads"] = upload_summary(self.frames, self.worker_info)
        return summary

    def frames_json(self) -> list[dict]:
        """Every measured frame as its JSON record (with its ``round`` when the run was repeated)."""
        records = [rec.to_json() for rec in self.frames]
        for record, r in zip(records, self.frame_rounds):
            record["round"] = r
        return records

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
            "demo_colors": bool(self.demo_colors),
            "startup_s": self.startup_s,
            "ping_s": self.ping_s,
            "restarts": self.restarts,
            "restart_events": self.restart_events,
            "workers": self.worker_info,
            "overhead_definition": OVERHEAD_DEFINITION,
            "frames_in_flight": self.frames_in_flight,
            "delivery_definitions": {
                "latency": LATENCY_DEFINITION,
                "interval": INTERVAL_DEFINITION,
                "throughput": THROUGHPUT_DEFINITION,
                "jitter": JITTER_DEFINITION,
            },
            "rounds_requested": self.rounds_requested,
            "rounds": self.rounds or [_round_json(0, self)],
            "statistics": self.statistics,
            "noise": self.noise,
            "verdict": self.verdict,
            "baseline": self.baseline,
            "summary": self.summary(),
            "frames": self.frames_json(),
        }


def _round_json(index: int, result: BenchResult) -> dict:
    return {
        "round": index,
        "complete": result.complete,
        "startup_s": result.startup_s,
        # the time each frame took to deliver (one frame in flight: its wall time), so FPS from it
        # is the throughput even for a pipelined config
        "frames_ms": [1000.0 * rec.delivered_every for rec in result.frames],
    }


def combine_rounds(results: list[BenchResult], requested: int) -> BenchResult:
    """One ``BenchResult`` of ``results`` (one per round, in order, each from its own engine): every
    round's frames in ``frames`` (``frame_rounds`` says whose), the rounds' own figures in
    ``rounds``; complete when all ``requested`` rounds completed. The identity, machine and worker
    figures are the first round's (the rounds share config, model and settings)."""
    first = results[0]
    combined = dataclasses.replace(
        first,
        frames=[rec for r in results for rec in r.frames],
        frame_rounds=[i for i, r in enumerate(results) for _ in r.frames],
        rounds=[_round_json(i, r) for i, r in enumerate(results)],
        rounds_requested=requested,
        complete=len(results) == requested and all(r.complete for r in results),
        interrupted=any(r.interrupted for r in results),
        failure=next((r.failure for r in results if r.failure), None),
        restarts=sum(r.restarts for r in results),
        restart_events=[e for r in results for e in r.restart_events],
        ping_s=[p for r in results for p in r.ping_s],
    )
    return combined


def upload_summary(frames: list[FrameRecord], worker_info: list[dict]) -> list[dict]:
    """Per worker: what it uploaded at start (``worker_info``: leaves, seconds, GPU and resident
    bytes) and its re-uploads during the measured frames (count, seconds, bytes, the largest
    resident size after one), so upload policies compare on one record."""
    out = []
    for i, info in enumerate(worker_info):
        uploads = [
            rec.timings.workers[i]
            for rec in frames
            if i < len(rec.timings.workers)
            and rec.timings.workers[i] is not None
            and rec.timings.workers[i].upload_bytes > 0
        ]
        out.append(
            {
                "index": i,
                "leaf_range": list(info.get("leaf_range", ())),
                "startup_upload_s": info.get("startup", {}).get("upload_s"),
                "startup_gpu_bytes": info.get("gpu_bytes"),
                "startup_resident_bytes": info.get("resident_bytes"),
                "reuploads": len(uploads),
                "reupload_s": float(sum(w.upload for w in uploads)),
                "reupload_bytes": int(sum(w.upload_bytes for w in uploads)),
                "reupload_max_s": float(max((w.upload for w in uploads), default=0.0)),
                "gpu_bytes_last": int(uploads[-1].upload_bytes) if uploads else info.get("gpu_bytes"),
                "resident_bytes_max": max(
                    [info.get("resident_bytes") or 0] + [w.resident_bytes for w in uploads]
                ),
            }
        )
    return out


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


def engine_knobs_info(config, engine) -> dict:
    """The config's frame-level knobs as run, and the size the workers render at (``engine.plan``)."""
    info = {k.name: getattr(config.engine, k.name) for k in knobs.ENGINE_KNOBS}
    info["render_size"] = list(engine.plan.output_size)
    return info


def config_info(config, engine) -> dict:
    """The JSON description of ``config`` as the (constructed, not necessarily started) ``engine`` runs it."""
    plan = engine.output_plan
    return {
        "name": config.name,
        "mode": plan.mode,
        "workers": plan.worker_count,
        "compositing": config.engine.compositing,
        "source": config.source,
        "eye_layout": config.eye_layout,
        **engine_knobs_info(config, engine),
        "lp_num_threads": None,  # filled in once the engine has chosen
        "balance": {**balance_info(config), "frozen": False},
        "tasks": [
            {
                "index": t.index,
                "eye": t.share.eye,
                "viewport": list(t.share.viewport),
                "db_range": list(t.share.db_range),
                "needs_depth": t.needs_depth,
            }
            for t in plan.tasks
        ],
    }


def balance_info(config) -> dict:
    """The config's ``[balance]`` as run; the DFR keys only when ``target_fps`` turns DFR on, the tile
    queue's only under ``mode = "tiles"``; and, when compounds carry their own balance tables,
    ``nodes``: each one's key path and settings."""
    table = plain(dataclasses.asdict(config.balance))
    if config.balance.target_fps is None:
        for key in DFR_KEYS:
            del table[key]
    if config.balance.mode != "tiles":
        for key in TILE_KEYS:
            del table[key]
    nodes = [
        {
            "path": path,
            **{
                k: v
                for k, v in plain(dataclasses.asdict(own)).items()
                if k not in DFR_KEYS and k not in TILE_KEYS
            },
        }
        for path, own in config.node_balance_tables()
    ]
    if nodes:
        table["nodes"] = nodes
    return table


def in_process_config_info(config) -> dict:
    """The JSON description of the in-process path (``--no-engine``)."""
    return {
        "name": "no-engine",
        "mode": "in-process",
        "workers": 0,
        "compositing": "none",
        "source": config.source,
        "lp_num_threads": None,
        "balance": {"mode": "none", "frozen": False},
        "tasks": [],
    }


def prepare_target(model, config, size, settings, *, engine=True, demo_colors=False, idle_aa=False):
    """The target a run renders through, constructed but not started (nothing is spawned), with
    what the run's JSON records of it: ``(target, output size, config as run, settings as run)``.
    A baseline check compares these before any frame is rendered."""
    from parrender.measure.inprocess import InProcessTarget
    from parrender.parallel.pipeline import open_engine

    if demo_colors:  # each engine task then shows its own colour, or each drawn node its level's
        from parrender.render.levels import demo_color_mode

        settings = dataclasses.replace(settings, color_mode=demo_color_mode(demo_colors))
    # constructing spawns nothing: the plan and the settings as run are read off the target
    if engine:
        target = open_engine(config, model, size=size, settings=settings)
        out_size = target.output_plan.output_size
        described = config_info(config, target)
        run_settings = dict(plain(dataclasses.asdict(target.settings)), **engine_knobs_info(config, target))
    else:
        target = InProcessTarget(model.tree, size, settings)
        out_size = target.size
        described = in_process_config_info(config)
        run_settings = plain(dataclasses.asdict(target.settings))
    if idle_aa or target.settings.aa > 1:
        from parrender.measure.antialias import AntiAliased

        target = AntiAliased(target, target.settings.aa, idle=idle_aa)
        run_settings["idle_aa"] = idle_aa
    return target, out_size, described, run_settings


def run_benchmark(
    model,
    config,
    size,
    settings,
    frames: int,
    warmup: int,
    camera_at,
    camera_desc: str,
    *,
    engine: bool = True,
    demo_colors: bool = False,
    progress: Progress | None = None,
    load_s: float = 0.0,
    after=None,
    label: str = "",
    freeze_balance: bool = False,
    idle_aa: bool = False,
) -> BenchResult:
    """Start the engine (or the in-process target), run ``warmup`` then ``frames`` frames, and stop.

    ``camera_at(frame)`` gives each frame's camera (warm-up frames are ``-warmup .. -1``).
    ``freeze_balance``: the equalizer balances the warm-up frames only and holds that split (and
    DFR its scale) for the measured ones (eqPly's freeze key; no effect without ``[balance]``).
    ``after(target)``, if given, runs while the workers are still up (the report renders its
    pictures there). ``settings.aa`` > 1 averages that many jittered frames per frame, or with
    ``idle_aa`` adds one per frame while the camera holds (``measure.antialias``). Ctrl-C anywhere stops the run cleanly: the result comes back with
    ``interrupted=True`` and ``complete=False`` holding the frames measured so far.
    """
    from parrender.parallel.engine import WorkerError

    progress = progress or Progress(enabled=False)
    prefix = f"{label} " if label else ""
    target, out_size, described, run_settings = prepare_target(
        model, config, size, settings, engine=engine, demo_colors=demo_colors, idle_aa=idle_aa
    )
    result = BenchResult(
        config=described, model=model_info(model, load_s), settings=run_settings, size=out_size,
        frames_requested=frames, warmup=warmup, camera=camera_desc, engine=engine, demo_colors=demo_colors,
        started=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        frames_in_flight=int(getattr(target, "frames_in_flight", 1)),
    )  # fmt: skip
    try:
        progress.status(f"{prefix}starting {'engine' if engine else 'context'}...")
        with target:
            result.startup_s = target.startup_s
            if engine:
                result.worker_info = list(target.worker_info)
                result.gl = dict(target.worker_info[0].get("gl", {})) if target.worker_info else {}
                result.config["lp_num_threads"] = target.lp_num_threads
            else:
                result.gl = dict(target.gl)

            def freeze() -> None:
                target.freeze_balance()
                result.config["balance"]["frozen"] = True

            freezing = engine and freeze_balance and (target.equalizer is not None or target.dfr is not None)
            _run_frames(
                target, result, warmup, frames, camera_at, progress, prefix, freeze if freezing else None
            )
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


def _run_frames(
    target, result: BenchResult, warmup: int, frames: int, camera_at, progress: Progress, prefix: str, freeze
) -> None:
    """Warm-up then measured frames through ``target``, ``result.frames_in_flight`` of them submitted
    at a time (one: submit, collect, as ``render`` does); each measured frame is recorded with its
    latency (submit to image) and, with several in flight, its interval since the previous delivery.

    The warm-up and the measured frames are one stream, so the first measured frames find the
    pipeline full. ``freeze()`` (None: nothing to freeze) runs once the last warm-up frame is
    delivered, and then no measured frame is submitted before it, so every one renders frozen.
    """
    depth = result.frames_in_flight
    slowdown = planted_slowdown()
    total = warmup + frames
    submitted_at: dict[int, float] = {}
    submitted = 0
    last_delivery = None
    if freeze is not None and warmup == 0:
        freeze()
    for n in range(total):
        limit = warmup if (freeze is not None and n < warmup) else total
        while submitted < limit and submitted - n < depth:
            camera = camera_at(submitted - warmup)
            submitted_at[submitted] = time.perf_counter()
            target.submit(camera)
            submitted += 1
        if n < warmup:
            progress.update(f"{prefix}warm-up", n, warmup)
        else:
            progress.update(f"{prefix}frames ", n - warmup, frames)
        target.collect(copy=False)
        now = time.perf_counter()
        if slowdown:
            time.sleep(slowdown * (now - submitted_at[n]))
            now = time.perf_counter()
        if n >= warmup:
            interval = None if depth == 1 or last_delivery is None else now - last_delivery
            result.frames.append(
                FrameRecord(n - warmup, now - submitted_at.pop(n), target.last_timings, interval)
            )
        else:
            submitted_at.pop(n)
        last_delivery = now
        if freeze is not None and n == warmup - 1:
            freeze()
    progress.update(f"{prefix}frames ", frames, frames)


def stage_medians(summary: dict) -> dict:
    """A run's median ms per stage and of the frame (``summary()``'s ``stages_ms`` and ``frame_ms``)."""
    stages = {k: v["median"] for k, v in (summary.get("stages_ms") or {}).items()}
    stages["frame"] = (summary.get("frame_ms") or {}).get("median")
    return stages


@dataclass(frozen=True)
class Assessment:
    """A repeated run judged, as plain JSON data: its statistics over the rounds
    (``statistics.SettingFigures.to_json``), the machine's noise (``noise.NoiseRecord.to_json``),
    the verdict, and the check against a baseline file (None: none was given)."""

    statistics: dict
    noise: dict
    verdict: dict
    baseline: dict | None


def assess_rounds(name: str, rounds_ms, stages_ms: dict, before: dict, after: dict, base_doc: dict | None = None,
                  base_name: str = "baseline", max_slowdown: float = 0.05, stages=None) -> Assessment:  # fmt: skip
    """The ``Assessment`` of a run called ``name`` from its frame times in ms per round (each round
    in a fresh engine, or on a cluster a fresh part on every rank), its stage medians (``stages_ms``,
    "frame" included; ``stages``: the keys the verdict may name, default the engine's), the
    ``noise.machine_state()`` before and after the rounds, and ``base_doc`` (a bench document; None:
    no baseline). One judgement for every bench, on one machine or across MPI ranks."""
    from parrender.measure import baseline as baselines
    from parrender.measure.noise import judge
    from parrender.measure.statistics import setting_figures
    from parrender.measure.verdict import FRAME_STAGES, bench_verdict

    figures = setting_figures(name, rounds_ms)
    record = judge(before, after, {name: figures.spread}, figures.spread_over)
    check = None
    if base_doc is not None:
        check = baselines.check(rounds_ms, baselines.rounds_ms(base_doc), max_slowdown, base_name)
    verdict = bench_verdict(
        name, figures, stages_ms, None if check is None else check.text(), stages=stages or FRAME_STAGES
    )
    return Assessment(
        figures.to_json(), record.to_json(), verdict.to_json(), None if check is None else check.to_json()
    )


def assess(result: BenchResult, before: dict, after: dict, base_doc: dict | None = None,
           base_name: str = "baseline", max_slowdown: float = 0.05) -> None:  # fmt: skip
    """Fill ``result``'s statistics (over its rounds), noise record, baseline check (against
    ``base_doc``, a bench document; None: none) and verdict (``assess_rounds``); ``before``/``after``:
    ``noise.machine_state()`` around the rounds."""
    judged = assess_rounds(
        result.config.get("name", "run"), result.rounds_ms(), stage_medians(summarize(result.frames)),
        before, after, base_doc, base_name, max_slowdown,
    )  # fmt: skip
    result.statistics = judged.statistics
    result.noise = judged.noise
    result.baseline = judged.baseline
    result.verdict = judged.verdict
