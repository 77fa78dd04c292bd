"""Medians and percentiles of measured frames: per stage (the critical path) and per worker.

Definitions (all times wall-clock seconds in records, milliseconds in summaries):

* frame: the wall time of one ``render`` call as seen by the measuring loop;
* cull / draw / readback: per frame, the slowest worker's value of that stage (the critical path);
* sync wait: master time beyond the slowest worker's busy time until its last "done"
  (messaging and scheduling, ``FrameTimings.sync``);
* composite / assemble: the master's depth-compositing / tile-copy time (direct send: the wall time
  of the parallel composite step, which includes the 2D assembly);
* overhead: ``OVERHEAD_DEFINITION``;
* imbalance: ``IMBALANCE_DEFINITION``; idle share: ``IDLE_DEFINITION`` (what load balancing removes);
* detail levels: ``LEVELS_DEFINITION`` (``level_summary``, ``level_table``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from parrender.render.levels import sum_levels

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
SERIES = ("total", "send", "render_wait") + STAGES
"""The per-frame series besides the wall time: the engine's own figures, then the stages."""
WORKER_COLUMNS = ("cull", "draw", "readback", "composite", "busy")
OVERHEAD_DEFINITION = (
    "1 - median(slowest worker's draw) / median(frame): share of a frame spent outside drawing"
)
LATENCY_DEFINITION = (
    "time from a frame's submit (its camera) to its image; with one frame in flight its frame time"
)
INTERVAL_DEFINITION = "time between the delivery of a frame and of the frame before it"
THROUGHPUT_DEFINITION = "frames delivered / their summed intervals (frames per second)"
JITTER_DEFINITION = "standard deviation of the intervals between delivered frames"
IMBALANCE_DEFINITION = "max / min busy (draw start to readback end) over the tasks that drew, per frame"
LEVELS_DEFINITION = (
    "per tree depth (0: the root, the coarsest level; the leaves are the deepest), the draw items "
    "(coarse nodes of the detail cut, or leaves) drawn and their triangles: medians over the measured "
    "frames, per worker and for all workers (each frame's workers summed: a DB split draws every node "
    "once, 2D tiles each draw the nodes they show)"
)
IDLE_DEFINITION = (
    "mean over the tasks of (slowest busy - own busy) / slowest busy, per frame (a task with "
    "nothing to do idles the whole frame): the share of worker time spent waiting"
)


def frame_balance(workers: list, tasks: list[int] | None = None) -> tuple[float | None, float | None]:
    """(imbalance, idle share) of one frame's per-task ``TaskFrameStats`` (None: nothing to do), after
    ``IMBALANCE_DEFINITION`` and ``IDLE_DEFINITION``; None where fewer than two tasks make it meaningless.
    ``tasks``: the tasks that belonged to the frame (a dplex phase's; None: all)."""
    if tasks is not None:
        workers = [workers[i] for i in tasks]
    busy = np.array([0.0 if w is None else float(w.busy) for w in workers], dtype=np.float64)
    drew = busy[busy > 0.0]
    if len(busy) < 2 or drew.size == 0:
        return None, None
    slowest = float(drew.max())
    imbalance = slowest / float(drew.min()) if drew.size >= 2 else None
    return imbalance, float(np.mean((slowest - busy) / slowest))


@dataclass
class FrameRecord:
    """One measured frame: its number, the loop's wall time and the target's ``FrameTimings``.

    ``timings`` is a ``parallel.engine.FrameTimings`` (not imported here: the engine imports this
    package); its ``workers`` hold one ``TaskFrameStats`` per task (None: nothing to do).
    ``wall`` is the frame's latency (``LATENCY_DEFINITION``); ``interval`` the time since the frame
    before it was delivered (``INTERVAL_DEFINITION``; None: not measured, read as ``wall``).
    """

    frame: int
    wall: float
    timings: object
    interval: float | None = None

    @property
    def latency(self) -> float:
        """Seconds from the frame's submit (its camera) to its image."""
        return self.wall

    @property
    def delivered_every(self) -> float:
        """The frame's interval, or its wall time where none was measured (one frame in flight)."""
        return self.wall if self.interval is None else self.interval

    def to_json(self) -> dict:
        """The frame as it appears in a run's JSON: the timings' fields plus ``frame``, ``wall``
        (= ``latency``) and ``interval``."""
        record = self.timings.as_dict()
        record["frame"] = self.frame
        record["wall"] = self.wall
        record["latency"] = self.wall
        record["interval"] = self.interval
        record["imbalance"], record["idle_share"] = _balance_of(self.timings)
        return record

    def workers(self) -> list:
        """The ``TaskFrameStats`` of the tasks that drew this frame."""
        return [w for w in self.timings.workers if w is not None]


def stage_series(frames: list[FrameRecord]) -> dict[str, np.ndarray]:
    """Per-frame seconds of every stage: ``frame`` (wall), worker stages as the slowest worker's value."""
    series: dict[str, list[float]] = {name: [] for name in ("frame",) + SERIES}
    for rec in frames:
        workers = rec.workers()
        series["frame"].append(rec.wall)
        for key in ("total", "send", "render_wait") + MASTER_STAGES:
            series[key].append(float(getattr(rec.timings, key)))
        for key in WORKER_STAGES:
            series[key].append(max((float(getattr(w, key)) for w in workers), default=0.0))
    return {k: np.asarray(v, dtype=np.float64) for k, v in series.items()}


def stats_ms(values) -> dict:
    """Median, 95th percentile, min, max and mean of ``values`` (seconds) in milliseconds (None when empty)."""
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return {"median": None, "p95": None, "min": None, "max": None, "mean": None}
    ms = values * 1000.0
    return {
        "median": float(np.median(ms)),
        "p95": float(np.percentile(ms, 95)),
        "min": float(ms.min()),
        "max": float(ms.max()),
        "mean": float(ms.mean()),
    }


def summarize(frames: list[FrameRecord]) -> dict:
    """Summary of measured frames, in ms: per stage and per worker median/p95, FPS and overhead.

    ``fps_median`` is ``1000 / median frame ms`` (the frame's latency); ``fps_mean`` is eqPly's
    figure (frames over their summed wall time: the summed intervals, so with several frames in
    flight it is ``throughput_fps``); ``overhead`` follows ``OVERHEAD_DEFINITION``.
    """
    n = len(frames)
    series = stage_series(frames)
    # the frames' summed intervals: with several in flight their latencies overlap
    wall_total = float(sum(rec.delivered_every for rec in frames)) if n else 0.0
    frame_ms = stats_ms(series["frame"])
    summary = {
        "frames": n,
        "wall_total_ms": wall_total * 1000.0,
        "fps_mean": n / wall_total if wall_total > 0 else None,
        "fps_median": 1000.0 / frame_ms["median"] if n and frame_ms["median"] > 0 else None,
        "frame_ms": frame_ms,
        **delivery_summary(frames),
        "stages_ms": {k: stats_ms(series[k]) for k in SERIES},
        "overhead": None,
        "imbalance_median": _median_of([_balance_of(rec.timings)[0] for rec in frames]),
        "idle_share_median": _median_of([_balance_of(rec.timings)[1] for rec in frames]),
        # the resolution scale DFR settled on (a fixed resolution_scale, or 1, without DFR)
        "scale_median": _median_of([getattr(rec.timings, "scale", None) for rec in frames]),
        "levels": level_summary(frames),
        "workers": [],
    }
    if n and frame_ms["median"] > 0:
        summary["overhead"] = max(0.0, 1.0 - summary["stages_ms"]["draw"]["median"] / frame_ms["median"])
    worker_count = max((len(rec.timings.workers) for rec in frames), default=0)
    for i in range(worker_count):
        per = [
            rec.timings.workers[i]
            for rec in frames
            if i < len(rec.timings.workers) and rec.timings.workers[i] is not None
        ]
        entry = {"index": i, "frames": len(per)}
        for key in WORKER_COLUMNS:
            entry[key] = stats_ms([float(getattr(w, key)) for w in per])
        for key in ("triangles", "leaves", "roi_pixels"):
            entry[f"{key}_median"] = float(np.median([getattr(w, key) for w in per])) if per else None
        summary["workers"].append(entry)
    return summary


def _level_medians(rows: list[tuple[tuple[int, ...], tuple[int, ...]]], width: int) -> dict:
    """Per depth medians (and of the totals) of ``(nodes, triangles)`` count tuples, one per frame."""
    nodes = np.zeros((len(rows), width), dtype=np.int64)
    triangles = np.zeros((len(rows), width), dtype=np.int64)
    for i, (n, t) in enumerate(rows):
        nodes[i, : len(n)] = n
        triangles[i, : len(t)] = t
    if not rows:
        return {
            "nodes": [0.0] * width,
            "triangles": [0.0] * width,
            "nodes_total": 0.0,
            "triangles_total": 0.0,
        }
    return {
        "nodes": np.median(nodes, axis=0).tolist(),
        "triangles": np.median(triangles, axis=0).tolist(),
        "nodes_total": float(np.median(nodes.sum(axis=1))),
        "triangles_total": float(np.median(triangles.sum(axis=1))),
    }


def level_summary(frames: list[FrameRecord]) -> dict | None:
    """What the measured frames drew per tree depth (``LEVELS_DEFINITION``): medians per depth of the
    draw items and triangles, for all workers (``nodes``, ``triangles``, their ``*_total``) and per
    worker (``workers``); None when no frame carries the figures (a run without them)."""
    width = max(
        (len(w.level_nodes) for rec in frames for w in rec.workers() if getattr(w, "level_nodes", ())),
        default=0,
    )
    if width == 0:
        return None
    every = [
        (
            sum_levels(getattr(w, "level_nodes", ()) for w in rec.workers()),
            sum_levels(getattr(w, "level_triangles", ()) for w in rec.workers()),
        )
        for rec in frames
    ]
    out = {"definition": LEVELS_DEFINITION, "depths": width, **_level_medians(every, width), "workers": []}
    worker_count = max((len(rec.timings.workers) for rec in frames), default=0)
    for i in range(worker_count):
        per = [
            (tuple(getattr(w, "level_nodes", ())), tuple(getattr(w, "level_triangles", ())))
            for rec in frames
            if i < len(rec.timings.workers) and (w := rec.timings.workers[i]) is not None
        ]
        out["workers"].append({"index": i, "frames": len(per), **_level_medians(per, width)})
    return out


def _count_text(value: float) -> str:
    # medians of an even number of frames can fall between two counts
    return f"{value:,.0f}" if float(value).is_integer() else f"{value:,.1f}"


def level_table(levels: dict | None, per_worker: bool = True) -> tuple[list[str], list[list[str]]]:
    """The detail table of a ``level_summary``: header and rows of ``depth``, ``all`` and (with
    ``per_worker`` and more than one worker) each worker's ``nodes / triangles``, one row per depth
    that drew anything and a ``total`` row; empty when there is nothing to show."""
    if not levels:
        return [], []
    workers = levels["workers"] if per_worker and len(levels["workers"]) > 1 else []
    header = ["depth", "all: nodes / triangles"] + [f"worker {w['index']}" for w in workers]

    def cell(figures: dict, depth: int | None) -> str:
        if depth is None:
            nodes, triangles = figures["nodes_total"], figures["triangles_total"]
        else:
            nodes, triangles = figures["nodes"][depth], figures["triangles"][depth]
        return "-" if not nodes and not triangles else f"{_count_text(nodes)} / {_count_text(triangles)}"

    rows = []
    for depth in range(levels["depths"]):
        if levels["nodes"][depth] or any(w["nodes"][depth] for w in levels["workers"]):
            rows.append([str(depth), cell(levels, depth)] + [cell(w, depth) for w in workers])
    rows.append(["total", cell(levels, None)] + [cell(w, None) for w in workers])
    return header, rows


def delivery_summary(frames: list[FrameRecord]) -> dict:
    """Throughput, latency, intervals and their jitter (``THROUGHPUT_DEFINITION`` ...) of measured frames."""
    intervals = np.array([rec.delivered_every for rec in frames], dtype=np.float64)
    total = float(intervals.sum())
    return {
        "throughput_fps": len(frames) / total if total > 0 else None,
        "latency_ms": stats_ms([rec.latency for rec in frames]),
        "interval_ms": stats_ms(intervals),
        "jitter_ms": float(np.std(intervals) * 1000.0) if len(frames) > 1 else None,
    }


def _balance_of(timings) -> tuple[float | None, float | None]:
    """``frame_balance`` of a frame's timings, over its dplex phase's tasks where it has one."""
    return frame_balance(timings.workers, getattr(timings, "phase_tasks", None))


def _median_of(values: list) -> float | None:
    """Median of the values that are not None (None when there are none)."""
    known = [v for v in values if v is not None]
    return float(np.median(known)) if known else None


def eqply_line(summary: dict) -> str:
    """eqPly's statistics line: ``<ms> ms for <n> frames @ <fps> FPS`` (wall time, mean FPS)."""
    fps = summary["fps_mean"] or 0.0
    return f"{summary['wall_total_ms']:.1f} ms for {summary['frames']} frames @ {fps:.2f} FPS"
