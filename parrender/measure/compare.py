"""Several configs on several models: every run benchmarked, pictured and checked against the reference.

For every model, every config runs through ``benchmark.run_benchmark`` (its workers started once),
with ``single`` added as the baseline when it is not listed. After the timed frames each config
renders one more frame (the picture frame) that is compared with the single-context reference of
the same frame (``measure.quality``, IceT's rule), and a second engine renders that frame with
demo colours to show who drew what. The result is the ``results.json`` document (schema
``parrender-compare``); ``measure.report`` turns it into the report folder.

With ``balance_pairs`` every config that has a ``2d`` or ``db`` compound runs twice, static
(``balance.mode = "none"``) then balanced (``"load"``, the config's other ``[balance]`` values
kept), one right after the other so that both see the same machine state; each model entry's
``balance_pairs`` then holds one ``BalancePair`` per such config: the split position and every
worker's busy time over the frames, and the headline figures of both sides with their ratios.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import itertools
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from parrender.measure.benchmark import combine_rounds, model_info, run_benchmark, stage_medians
from parrender.measure.images import slug, write_image
from parrender.measure.noise import judge, machine_state, usable_cores
from parrender.measure.quality import ICET_BAD_FRACTION, OFF_THRESHOLD, diff_heatmap, image_error
from parrender.measure.run import Progress, command_line, machine_info
from parrender.measure.statistics import rotation, setting_figures
from parrender.measure.summary import OVERHEAD_DEFINITION
from parrender.measure.verdict import Contender, compare_verdict
from parrender.render.levels import sum_levels

SCHEMA = "parrender-compare"
# 2: each model entry has its own "camera" (the default spin is fitted to each model)
# 3: runs of a static/balanced pair carry "pair"; each model entry gained "balance_pairs"
#    Optional keys since, without a bump (nothing existing changed meaning): each run's
#    "picture_scale" (the resolution scale of its picture frame) and each model entry's "dfr_runs"
#    (one ``DFRRun`` per run with [balance] target_fps) and its plots' "dfr"
#    Time-multiplexing added, without a bump, each run's "throughput_fps", "latency_ms",
#    "latency_p95_ms" and "jitter_ms"; "speedup" is now the throughput's (for one frame in flight
#    throughput is eqPly's mean FPS, which the older median-frame speedup approximated)
# 4: repeated rounds: the document's "rounds", "noise" (``noise.NoiseRecord``), "failure" (a worker's
#    message when one died) and "interrupted"; each model entry's "run_order" (per round) and
#    "verdict"; each run's "rounds" (per round its frame times), "statistics"
#    (``statistics.SettingFigures``, speedup interval included), "failure", each frame's "round";
#    "speedup" is the median of the per-round ratios of median-interval FPS
#    The detail cut added, without a bump, under lod_error > 0: each run's "images" "levels" (the
#    level-coloured picture) and "picture_levels" (what it drew per tree depth, summed over the
#    tasks); each run's "summary" carries "levels" (``summary.level_summary``) at any lod_error
SCHEMA_VERSION = 4
BASELINE = "single"
DEFAULT_FRAMES = 10
"""Measured frames per run and round: with ``DEFAULT_ROUNDS`` the 30 frames a config had in one run."""
DEFAULT_ROUNDS = 3
"""Rounds of a compare: three rounds give an interval over rounds, and a default compare of three
configs (four with single) ends within about two minutes on the default model."""
PAIR_SIDES = {"static": "none", "balanced": "load"}
"""The two runs of a balance pair, in the order they run, and the ``balance.mode`` of each."""


def with_baseline(configs: list) -> tuple[list, bool]:
    """The configs with ``single`` first if it is not already listed; and whether it was added."""
    from parrender.config import resolve_config

    if any(c.name == BASELINE for c in configs):
        return configs, False
    return [resolve_config(BASELINE)] + configs, True


def paired_configs(config) -> list[tuple[object, dict | None]]:
    """``config`` as its static and its balanced run, each with the run entry's ``pair`` tag; or
    ``config`` alone (tag None) when it has no ``2d`` or ``db`` compound to balance."""
    from parrender.config import ConfigError

    out = []
    for side, mode in PAIR_SIDES.items():
        try:
            # Config checks there is something to balance, so its own rule decides who pairs
            paired = dataclasses.replace(config.with_balance_mode(mode), name=f"{config.name} ({side})")
        except ConfigError:
            return [(config, None)]
        out.append((paired, {"config": config.name, "side": side}))
    return out


def run_pair(
    model,
    load_s: float,
    config,
    size,
    settings,
    frames: int,
    warmup: int,
    camera_at,
    camera_desc: str,
    picture_frame: int,
    image_dir: Path,
    stem: str,
    progress: Progress,
    label: str,
    freeze_balance: bool = False,
    pictures_too: bool = True,
) -> tuple[dict, object]:
    """Benchmark one (model, config), then (``pictures_too``) render its picture, demo picture and
    diff heatmap (``freeze_balance``: see ``run_benchmark``; the demo picture's own engine shows the
    plan's split).

    Returns the run's entry for ``results.json`` (image paths relative to the report folder) and its
    ``BenchResult``; the entry's ``interrupted`` is True when Ctrl-C stopped it. A worker failure
    raises ``WorkerError`` with the frames measured so far in its ``partial_result``.
    """
    from parrender.parallel.engine import render_reference
    from parrender.parallel.pipeline import open_engine

    pictures: dict = {}
    camera = camera_at(picture_frame)

    def pictures_while_running(engine) -> None:
        progress.status(f"{label} picture and reference...")
        image = engine.render(camera, copy=True)
        reference = render_reference(
            engine.output_plan, model.tree, camera, engine.settings, eye_base=config.eye_base
        )
        heat, top = diff_heatmap(image, reference)
        write_image(image_dir / f"{stem}-frame.png", image)
        write_image(image_dir / f"{stem}-diff.png", heat)
        pictures["error"] = image_error(image, reference)
        pictures["diff_scale_max"] = top
        # under DFR the picture renders at the scale the controller had reached: its error above is
        # against the full-resolution reference, the detail the scale gave up
        pictures["scale"] = float(getattr(engine.last_timings, "scale", 1.0))

    result = run_benchmark(
        model, config, size, settings, frames, warmup, camera_at, camera_desc, engine=True, progress=progress,
        load_s=load_s, after=pictures_while_running if pictures_too else None, label=label,
        freeze_balance=freeze_balance,
    )  # fmt: skip
    entry = run_entry(result, picture_frame)
    if result.interrupted or "error" not in pictures:
        return entry, result
    error = pictures["error"]
    entry["picture_scale"] = pictures["scale"]
    entry["image_error"] = {
        "max_diff": error.max_diff,
        "psnr": None if math.isinf(error.psnr) else error.psnr,  # null: identical images
        "bad_fraction": error.off_fraction,
        "threshold": OFF_THRESHOLD,
        "passes_icet_rule": error.passes_icet_rule,
        "diff_scale_max": pictures["diff_scale_max"],
    }
    entry["images"] = {"frame": f"images/{stem}-frame.png", "diff": f"images/{stem}-diff.png"}
    try:
        progress.status(f"{label} demo-colour picture...")
        # the colour mode is fixed when the workers start, hence a second, short-lived engine
        demo_settings = dataclasses.replace(settings, color_mode="demo")
        with open_engine(config, model, size=size, settings=demo_settings) as demo_engine:
            demo = demo_engine.render(camera, copy=True)
        write_image(image_dir / f"{stem}-demo.png", demo)
        entry["images"]["demo"] = f"images/{stem}-demo.png"
        if (result.settings.get("lod_error") or 0.0) > 0.0:
            # the detail cut: every drawn node in its tree depth's colour (render.levels), and what
            # that frame drew per depth (the legend of the picture)
            progress.status(f"{label} level-colour picture...")
            level_settings = dataclasses.replace(settings, color_mode="levels")
            with open_engine(config, model, size=size, settings=level_settings) as level_engine:
                levels = level_engine.render(camera, copy=True)
                drew = [w for w in level_engine.last_timings.workers if w is not None]
            write_image(image_dir / f"{stem}-levels.png", levels)
            entry["images"]["levels"] = f"images/{stem}-levels.png"
            entry["picture_levels"] = {
                "nodes": list(sum_levels(w.level_nodes for w in drew)),
                "triangles": list(sum_levels(w.level_triangles for w in drew)),
            }
    except KeyboardInterrupt:
        entry["interrupted"] = True
    finally:
        progress.clear()
    return entry, result


PICTURE_KEYS = ("picture_scale", "images", "image_error", "picture_levels")
"""A run entry's picture figures: made in the config's first round only."""


def run_entry(result, picture_frame: int) -> dict:
    """The ``results.json`` entry of a run (one round or several combined: ``combine_rounds``),
    without its pictures."""
    return {
        "config": result.config,
        "complete": result.complete,
        "interrupted": result.interrupted,
        "startup_s": result.startup_s,
        "ping_s": result.ping_s,
        "settings": result.settings,
        "workers": result.worker_info,
        "gl": result.gl,
        "summary": result.summary(),
        "frames": result.frames_json(),
        "picture_frame": picture_frame,
        "picture_scale": None,
        "images": {},
        "image_error": None,
        "picture_levels": None,
        "failure": result.failure,
        "rounds": [dict(r) for r in (result.rounds or [])],
    }


@dataclass(frozen=True)
class BalanceSide:
    """One side (static or balanced) of a balance pair, per measured frame and in medians."""

    run: str  # the run's config name, as in the tables
    split: tuple[float, ...]  # the split position per frame (``BalancePair.axis`` says in what)
    busy_ms: tuple[tuple[float, ...], ...]  # per task, its busy time per frame (0: nothing to do)
    fps_median: float | None
    imbalance_median: float | None
    idle_share_median: float | None

    @classmethod
    def of_run(cls, run: dict, axis: str) -> BalanceSide:
        """The side a ``results.json`` run entry measured (its frames need not be complete)."""
        frames = run["frames"]
        busy = np.array(
            [[0.0 if w is None else w["busy"] for w in f["workers"]] for f in frames], dtype=np.float64
        ).reshape(len(frames), -1)
        s = run["summary"]
        return cls(
            run=run["config"]["name"],
            split=tuple(split_series(frames, axis).tolist()),
            busy_ms=tuple(map(tuple, (busy.T * 1000.0).tolist())),
            fps_median=s["fps_median"],
            imbalance_median=s["imbalance_median"],
            idle_share_median=s["idle_share_median"],
        )


@dataclass(frozen=True)
class BalancePair:
    """One config run static and balanced: what the report's "static vs balanced" section shows.

    ``axis``: ``"x"`` or ``"y"``, the pixel coordinate of the first cut of a ``2d`` root (the far
    edge of the first task's tile), or ``"db"``, the end of the first task's kd-tree range.
    ``plots``: the report's plot files (``measure.report`` fills them in).
    """

    config: str
    mode: str
    axis: str
    static: BalanceSide
    balanced: BalanceSide
    plots: dict[str, str] = field(default_factory=dict)

    def ratio(self, figure: str) -> float | None:
        """Balanced over static of ``figure`` (a ``BalanceSide`` median); None where either is unknown or 0."""
        static, balanced = getattr(self.static, figure), getattr(self.balanced, figure)
        return None if static is None or balanced is None or static == 0 else balanced / static

    def to_json(self) -> dict:
        """Plain data for ``results.json``."""
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> BalancePair:
        """The pair ``to_json`` wrote."""
        sides = {
            k: BalanceSide(
                **{
                    **data[k],
                    "split": tuple(data[k]["split"]),
                    "busy_ms": tuple(map(tuple, data[k]["busy_ms"])),
                }
            )
            for k in PAIR_SIDES
        }
        return cls(
            config=data["config"],
            mode=data["mode"],
            axis=data["axis"],
            plots=dict(data.get("plots", {})),
            **sides,
        )


DFR_COLUMNS = ("config", "target FPS", "FPS median", "scale median", "scale min / max", "picture scale",
               "PSNR vs full dB", "% px off vs full")  # fmt: skip


@dataclass(frozen=True)
class DFRRun:
    """A run with dynamic frame resolution (``[balance] target_fps``): its resolution scale per
    measured frame and its picture frame's error against the full-resolution single-context
    reference (what the scale cost in detail)."""

    run: str  # the run's config name, as in the tables
    target_fps: float
    scale: tuple[float, ...]  # per measured frame
    fps_median: float | None
    scale_median: float | None
    picture_scale: float | None  # the scale the picture frame rendered at
    psnr: (
        float | None
    )  # of the picture frame against the full-resolution reference (None: identical or no picture)
    off_fraction: float | None

    @classmethod
    def of_run(cls, run: dict) -> DFRRun | None:
        """The DFR figures of a ``results.json`` run entry, or None when the run had no DFR."""
        target = (run["config"].get("balance") or {}).get("target_fps")
        if target is None:
            return None
        err = run.get("image_error") or {}
        return cls(
            run=run["config"]["name"],
            target_fps=float(target),
            scale=tuple(float(f.get("scale", 1.0)) for f in run["frames"]),
            fps_median=run["summary"]["fps_median"],
            scale_median=run["summary"].get("scale_median"),
            picture_scale=run.get("picture_scale"),
            psnr=err.get("psnr"),
            off_fraction=err.get("bad_fraction"),
        )

    def cells(self) -> list[str]:
        """The run's row, in ``DFR_COLUMNS`` order."""

        def num(value, fmt: str, scale: float = 1.0) -> str:
            return "-" if value is None else format(value * scale, fmt)

        spread = f"{min(self.scale):.3f} / {max(self.scale):.3f}" if self.scale else "-"
        psnr = "inf" if self.psnr is None and self.off_fraction is not None else num(self.psnr, ".1f")
        return [
            self.run,
            f"{self.target_fps:g}",
            num(self.fps_median, ".2f"),
            num(self.scale_median, ".3f"),
            spread,
            num(self.picture_scale, ".3f"),
            psnr,
            num(self.off_fraction, ".3f", 100.0),
        ]

    def to_json(self) -> dict:
        """Plain data for ``results.json``."""
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> DFRRun:
        """The run ``to_json`` wrote."""
        return cls(**{**data, "scale": tuple(data["scale"])})


def split_axis(mode: str, frames: list[dict]) -> str:
    """The axis a pair's split position is read along (``BalancePair.axis``): the first balanced
    compound from the root (``mode`` as in ``Plan.mode``, e.g. ``"2d/db"``) decides between a pixel
    cut and a range end; a 2D cut is along x when another task's tile starts where the first one's
    ends in the first frame, else along y."""
    from parrender.config import BALANCED_MODES

    first = next(m for m in re.split(r"[/+]", mode) if m in BALANCED_MODES)
    if first == "db":
        return "db"
    tiles = np.array([s["viewport"] for s in frames[0]["shares"]], dtype=np.float64)
    return "x" if np.any(tiles[1:, 0] == tiles[0, 0] + tiles[0, 2]) else "y"


def split_series(frames: list[dict], axis: str) -> np.ndarray:
    """The split position of every frame along ``axis`` (``BalancePair.axis``)."""
    if axis == "db":
        return np.array([f["shares"][0]["db_range"][1] for f in frames], dtype=np.float64)
    first = np.array([f["shares"][0]["viewport"] for f in frames], dtype=np.float64).reshape(len(frames), 4)
    return first[:, 0] + first[:, 2] if axis == "x" else first[:, 1] + first[:, 3]


def pairs_of(runs: list[dict]) -> list[BalancePair]:
    """The pairs among ``runs``, in run order: each static run followed by its balanced run, both
    with measured frames (an interrupted compare may leave the balanced side out)."""
    static, balanced = PAIR_SIDES
    pairs = []
    for first, second in itertools.pairwise(runs):
        tags = first.get("pair"), second.get("pair")
        if not (
            tags[0]
            and tags[1]
            and tags[0]["side"] == static
            and tags[1]["side"] == balanced
            and tags[0]["config"] == tags[1]["config"]
            and first["frames"]
            and second["frames"]
        ):
            continue
        mode = first["config"]["mode"]
        axis = split_axis(mode, first["frames"])
        pairs.append(
            BalancePair(
                config=tags[0]["config"],
                mode=mode,
                axis=axis,
                static=BalanceSide.of_run(first, axis),
                balanced=BalanceSide.of_run(second, axis),
            )
        )
    return pairs


def delivery_figures(summary: dict) -> dict:
    """A run's throughput (FPS), median and p95 latency (ms) and jitter (ms) from its bench summary;
    a summary from before time-multiplexing gives eqPly's mean FPS and the frame time instead."""
    latency = summary.get("latency_ms") or summary["frame_ms"]
    throughput = summary["throughput_fps"] if "throughput_fps" in summary else summary.get("fps_mean")
    return {
        "throughput_fps": throughput,
        "latency_ms": latency["median"],
        "latency_p95_ms": latency["p95"],
        "jitter_ms": summary.get("jitter_ms"),
    }


def add_derived(entry: dict) -> None:
    """Fill a model entry's derived figures: each run's FPS, p95 frame time, throughput and latency,
    speedup (throughput) vs the baseline and overhead, and the entry's ``balance_pairs``."""
    runs = entry["runs"]
    base = next((r for r in runs if r["config"]["name"] == BASELINE), None)
    base_fps = delivery_figures(base["summary"])["throughput_fps"] if base else None
    rounds = max([len(r.get("rounds") or [0]) for r in runs], default=1)
    base_rounds = rounds_ms_of(base, rounds) if base else None
    for run in runs:
        s = run["summary"]
        run["fps_median"] = s["fps_median"]
        run["frame_p95_ms"] = s["frame_ms"]["p95"]
        run["overhead"] = s["overhead"]
        run.update(delivery_figures(s))
        fps = run["throughput_fps"]
        run["speedup"] = (fps / base_fps) if (base_fps and fps) else None
        if run["frames"]:
            is_base = run is base
            figures = setting_figures(
                run["config"]["name"], rounds_ms_of(run, rounds), None if is_base else base_rounds
            )
            run["statistics"] = figures.to_json()
            if figures.speedup is not None:
                # the median of the per-round ratios (one round: of the medians): the interval's centre
                run["speedup"] = figures.speedup.value
    if base is not None and base.get("statistics"):
        entry["verdict"] = compare_verdict(contenders(runs, rounds), BASELINE, usable_cores()).to_json()
    entry["balance_pairs"] = [p.to_json() for p in pairs_of(runs)]
    entry["dfr_runs"] = [
        d.to_json() for d in (DFRRun.of_run(r) for r in runs if r["frames"]) if d is not None
    ]


def run_units(runs_of: list) -> list[list[int]]:
    """The indices of ``runs_of`` grouped into what rotates as one: a balance pair's static and
    balanced runs stay together (one right after the other), every other run is its own unit."""
    units: list[list[int]] = []
    for ci, (_, pair) in enumerate(runs_of):
        if pair and pair["side"] != next(iter(PAIR_SIDES)) and units:
            units[-1].append(ci)
        else:
            units.append([ci])
    return units


def _fill_runs(entry, runs_of, results, pictures, rounds: int, picture_frame: int) -> None:
    """A model entry's ``runs``: each config's rounds combined, in config order, with its pictures."""
    entry["runs"] = []
    for ci, (_, pair) in enumerate(runs_of):
        if not results[ci]:
            continue
        run = run_entry(combine_rounds(results[ci], rounds), picture_frame)
        run.update(pictures[ci])
        if pair:
            run["pair"] = pair
        entry["runs"].append(run)


def rounds_ms_of(run: dict, rounds: int) -> list:
    """A run entry's frame times in ms per round, ``rounds`` long (None: not measured that round)."""
    out: list = [None] * rounds
    for r in run.get("rounds") or []:
        if r["round"] < rounds and r["frames_ms"]:
            out[r["round"]] = list(r["frames_ms"])
    if not run.get("rounds") and run.get("frames"):
        out[0] = [
            1000.0 * (f["interval"] if f.get("interval") is not None else f["wall"]) for f in run["frames"]
        ]
    return out


def contenders(runs: list[dict], rounds: int) -> list[Contender]:
    """The verdict's view of a model entry's runs (their ``statistics`` filled in by ``add_derived``)."""
    from parrender.measure.statistics import SettingFigures

    out = []
    for run in runs:
        if not run.get("statistics"):
            continue
        s = run["summary"]
        draws = tuple(
            w["draw"]["median"]
            for w in s.get("workers") or []
            if (w.get("draw") or {}).get("median") is not None
        )
        out.append(Contender(
            run["config"]["name"], int(run["config"]["workers"]), SettingFigures.from_json(run["statistics"]),
            tuple(rounds_ms_of(run, rounds)), stage_medians(s), draws, (int(run["config"]["workers"]),),
        ))  # fmt: skip
    return out


def judge_doc(doc: dict, before: dict, after: dict) -> None:
    """The study's noise record (``noise.judge`` over every run's spread) into ``doc["noise"]``."""
    spreads, over = {}, "rounds"
    for entry in doc["models"]:
        for run in entry["runs"]:
            st = run.get("statistics") or {}
            spreads[f"{entry['model']['name']}/{run['config']['name']}"] = st.get("spread")
            over = st.get("spread_over", over)
    doc["noise"] = judge(before, after, spreads, over).to_json()


def compare(
    models: list,
    configs: list,
    size,
    settings,
    frames: int,
    warmup: int,
    cameras,
    picture_frame: int,
    out_dir: Path,
    progress: Progress | None = None,
    freeze_balance: bool = False,
    balance_pairs: bool = False,
    rounds: int = 1,
) -> dict:
    """Run every (model, config) pair and return the ``results.json`` document (not yet written).

    ``rounds``: every config runs once a round, in an order that rotates from round to round
    (``statistics.rotation``; a balance pair's two sides stay together), each run in a fresh
    engine; pictures are made in the first round. A worker failure or Ctrl-C ends the study with
    what finished: the document's ``failure`` (the worker's message) or ``interrupted``, and
    ``complete`` False.

    ``models`` holds ``(LoadedModel, load_s)`` pairs; ``cameras(model)`` gives that model's
    ``(frame -> Camera, description)`` (the default spin is fitted to each model). Images are
    written to ``out_dir/images`` as they are made. The document's ``complete`` is False when
    Ctrl-C stopped the runs. ``freeze_balance`` holds each balanced run's split after its warm-up.
    ``balance_pairs``: each config with something to balance runs static, then balanced
    (``paired_configs``), and each model entry's ``balance_pairs`` holds their ``BalancePair``.
    """
    progress = progress or Progress(enabled=False)
    from parrender.measure.report_dir import make_report_dirs
    from parrender.parallel.engine import WorkerError

    image_dir = make_report_dirs(out_dir)
    configs, added = with_baseline(list(configs))
    runs_of = [one for c in configs for one in (paired_configs(c) if balance_pairs else [(c, None)])]
    doc = {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "complete": False,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "command_line": command_line(),
        "machine": machine_info(),
        "size": list(size) if size else None,
        "frames": frames,
        "warmup": warmup,
        "camera": cameras(models[0][0])[1] if models else None,
        "picture_frame": picture_frame,
        "baseline": BASELINE,
        "baseline_added": added,
        "overhead_definition": OVERHEAD_DEFINITION,
        "icet_rule": {"threshold": OFF_THRESHOLD, "max_bad_fraction": ICET_BAD_FRACTION},
        "models": [],
    }
    doc["rounds"] = rounds
    before = machine_state()
    units = run_units(runs_of)
    total = len(models) * len(runs_of) * rounds
    done = 0
    try:
        for mi, (model, load_s) in enumerate(models):
            entry = {"model": model_info(model, load_s), "runs": [], "plots": {}, "balance_pairs": []}
            camera_at, camera_desc = cameras(model)
            entry["camera"] = camera_desc
            doc["models"].append(entry)
            results: list[list] = [[] for _ in runs_of]
            pictures: list[dict] = [{} for _ in runs_of]
            entry["run_order"] = []
            for r in range(rounds):
                order = [ci for unit in rotation(units, r) for ci in unit]
                entry["run_order"].append([runs_of[ci][0].name for ci in order])
                for ci in order:
                    config = runs_of[ci][0]
                    done += 1
                    label = f"[{done}/{total}] {model.name} {config.name}"
                    if rounds > 1:
                        label += f" (round {r + 1}/{rounds})"
                    stem = f"m{mi}-c{ci}-{slug(model.name, 24)}-{slug(config.name, 24)}"
                    try:
                        run, result = run_pair(
                            model, load_s, config, size, settings, frames, warmup, camera_at, camera_desc,
                            picture_frame, image_dir, stem, progress, label, freeze_balance,
                            pictures_too=r == 0,
                        )  # fmt: skip
                    except WorkerError as exc:
                        # the finished runs are kept and the failed one's frames too: the report is
                        # written marked incomplete, then the command fails with the worker's message
                        partial = getattr(exc, "partial_result", None)
                        if partial is not None and partial.frames:
                            results[ci].append(partial)
                        doc["failure"] = f"{config.name}: {exc}"
                        _fill_runs(entry, runs_of, results, pictures, rounds, picture_frame)
                        add_derived(entry)
                        return doc
                    if r == 0:
                        pictures[ci] = {k: run[k] for k in PICTURE_KEYS}
                    results[ci].append(result)
                    if doc["machine"]["gl"] == {} and run["gl"]:
                        doc["machine"]["gl"] = run["gl"]
                    if run["interrupted"]:
                        doc["interrupted"] = True
                        _fill_runs(entry, runs_of, results, pictures, rounds, picture_frame)
                        add_derived(entry)
                        return doc
            _fill_runs(entry, runs_of, results, pictures, rounds, picture_frame)
            add_derived(entry)
        doc["complete"] = True
        return doc
    finally:
        judge_doc(doc, before, machine_state())
