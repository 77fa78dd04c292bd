"""Speed versus accuracy: every knob's cost and error, measured against two references.

One knob at a time (and a few combinations) is changed from full precision and the same camera
path is rendered through the engine with the chosen config. Each setting is compared with:

* the **reference**: the full-precision single-context render of every frame (every traded knob at
  its ``full`` value: DEPTH32F, float32 positions and normals, Phong, no small-leaf culling, scale
  1, float32 depth transfer, both sides in tree order), made in this process before any engine
  starts, so its images come from the code path every decomposition test is checked against;
* the **ground truth**: the same reference with ``GROUND_TRUTH_SAMPLES`` (64) jittered samples a
  pixel accumulated in one context (``render.accumulate``), i.e. the box-filtered image the
  aliased reference only approximates: anti-aliasing rows (``aa N``) approach it, and every fast
  row's distance from it says how much of the picture it loses;
* the **full-precision run** of the same config through the engine: speedup = its median frame
  time / the setting's median frame time, measured in the same invocation.

Per setting: frame time median and p95, speedup, vertex bytes on the GPUs (all workers), bytes
moved through shared memory per frame (colour + depth of the ROIs), and the error against the
reference over all frames (``measure.quality``: max channel difference, PSNR of the pooled squared
error, the share of pixels off), and for geometry knobs the max position error in model units.
Settings that cannot matter for the config (depth transfer where nothing composites by depth) are
listed as not applicable instead of being measured. The single-knob settings come from the knob
registry (``knobs.KNOBS``: each knob's ``full`` value and its ``trade`` values); ``aa N`` rows
average N jittered frames through the engine (``measure.antialias``); DFR rows turn on
``[balance] target_fps`` at a multiple of the full-precision frame rate measured just before.

The **Pareto front** (``pareto_front``) is the settings no other setting beats on both frame time
and error against the ground truth; ``recommend`` picks the most accurate setting within a frame
time or the fastest with at least a PSNR against the ground truth.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
import time
from dataclasses import dataclass, field

import numpy as np

from parrender import knobs
from parrender.measure.benchmark import model_info
from parrender.measure.noise import judge, machine_state
from parrender.measure.quality import OFF_THRESHOLD, ImageError, image_error, pooled_error
from parrender.measure.run import Progress, command_line, machine_info, plain
from parrender.measure.statistics import rotation, setting_figures

SCHEMA = "parrender-trade"
# 2: the reference draws both sides in tree order; rows for the defaults, draw order and closed models
# 3: "ground_truth" (the 64-sample reference), every setting's "error_truth" and "pareto", DFR rows
#    ("dfr_speedup", "target_fps", "scale_median"), aa rows, "recommendation"
# 4: repeated rounds: "rounds"; every measured setting's "statistics" (``statistics.SettingFigures``),
#    "within_noise" (its speedup's interval contains 1), "round_frame_ms"; "speedup" is the median
#    of the per-round ratios (full precision: 1.0); a worker failure's "failure"
SCHEMA_VERSION = 4
DEFAULT_FRAMES = 20
DEFAULT_ROUNDS = 1
"""Rounds of a trade study: one (every setting's interval then over its frames); ``--rounds 3``
gives intervals over rounds at three times the time."""
FULL = "full precision"
GROUND_TRUTH_SAMPLES = 64
"""Jittered samples a pixel of the ground truth. Against 256 samples, 64 are at 64.5 dB PSNR with
0.006% of the pixels off by more than 4 (IceT's rule allows 0.1%), where 16 are at 55 dB and 0.2%
(``scripts/bench_aa.py``, asteroid-50k, 640x360): a truth for every error trade can tell apart."""
DFR_LABEL = "DFR"
DFR_SETTLE_FRAMES = 10
"""Warm-up frames of a DFR row at least: its controller settles within about 10 frames (``balance.dfr``)."""


@dataclass(frozen=True)
class Setting:
    """One trade setting: the knob values it changes from full precision, by section, under a label."""

    name: str
    knob: str
    render: dict = field(default_factory=dict)
    engine: dict = field(default_factory=dict)
    dfr_speedup: float | None = None  # DFR rows: target_fps = this x the full-precision frame rate


def make_setting(name: str, label: str, changes: dict) -> Setting:
    """The ``Setting`` that changes the traded knobs ``changes`` (each value checked by its knob)."""
    split: dict[str, dict] = {knobs.RENDER: {}, knobs.ENGINE: {}}
    for key, value in changes.items():
        knob = knobs.BY_NAME[key]
        if knob not in knobs.TRADED:
            raise ValueError(f"trade setting {name!r}: {key} is not a knob trade varies")
        split[knob.section][key] = knob.check(value)
    return Setting(name, label, render=split[knobs.RENDER], engine=split[knobs.ENGINE])


COMBINATIONS: tuple[Setting, ...] = (
    make_setting("unorm16 + oct8", "vertex quantization", {"position_format": "unorm16", "normal_format": "oct8"}),
    make_setting("all fast", "combined", {"shading": "gouraud", "position_format": "unorm16", "normal_format": "oct8",
                                     "min_leaf_pixels": 2.0, "depth_transfer": "unorm16", "resolution_scale": 0.75}),
)  # fmt: skip
"""Settings that change several knobs: each is measured after the last single-knob setting with its label."""


DFR_SETTINGS: tuple[Setting, ...] = tuple(
    Setting(f"DFR {speedup:g}x", DFR_LABEL, dfr_speedup=speedup) for speedup in (1.5, 2.0)
)
"""DFR toward 1.5x and 2x the full-precision frame rate: measured after the resolution rows."""


def _all_settings() -> tuple[Setting, ...]:
    chosen = [
        make_setting(FULL, "reference", {}),
        make_setting(
            "defaults", "defaults", {k.name: k.default for k in knobs.TRADED if k.default != k.full}
        ),
    ]
    chosen += [
        make_setting(name, k.trade_label, {k.name: value}) for k in knobs.TRADED for name, value in k.trade
    ]
    for combo in COMBINATIONS:
        same = [i for i, s in enumerate(chosen) if s.knob == combo.knob]
        chosen.insert(same[-1] + 1 if same else len(chosen), combo)
    after = [i for i, s in enumerate(chosen) if s.knob == knobs.BY_NAME["resolution_scale"].trade_label]
    at = after[-1] + 1 if after else len(chosen)
    chosen[at:at] = DFR_SETTINGS
    return tuple(chosen)


SETTINGS: tuple[Setting, ...] = _all_settings()
"""Every setting ``trade`` measures by default, full precision first."""


def settings_by_name(names) -> list[Setting]:
    """The settings called ``names`` (full precision always first); unknown names raise ValueError."""
    known = {s.name: s for s in SETTINGS}
    chosen = [SETTINGS[0]]
    for name in names:
        if name not in known:
            raise ValueError(f"unknown trade setting {name!r}; choose from: {', '.join(known)}")
        if known[name] not in chosen:
            chosen.append(known[name])
    return chosen


def full_precision(settings, config):
    """``(render settings, config)`` with every traded knob at full precision (the CLI's other choices kept)."""
    from parrender.config import RenderOverrides

    full = {k.name: k.full for k in knobs.TRADED}
    render = dataclasses.replace(
        settings, **{k: v for k, v in full.items() if knobs.BY_NAME[k].section == knobs.RENDER}
    )
    engine = dataclasses.replace(
        config.engine, **{k: v for k, v in full.items() if knobs.BY_NAME[k].section == knobs.ENGINE}
    )
    # a config's pinned render values would silently undo the knob under study: unpin them all
    return render, dataclasses.replace(config, engine=engine, render=RenderOverrides())


def applicable(setting: Setting, plan) -> str | None:
    """None when ``setting`` can change this plan's output or cost, else the reason it cannot."""
    if "depth_transfer" in setting.engine and not any(t.needs_depth for t in plan.tasks):
        return "nothing composites by depth in this config"
    return None


def error_json(error: ImageError | None) -> dict:
    """A setting's pooled error as ``trade`` JSON records it (psnr null: identical images)."""
    if error is None:
        return {"max_diff": None, "psnr": None, "off_fraction": None}
    return {
        "max_diff": error.max_diff,
        "psnr": None if math.isinf(error.psnr) else error.psnr,
        "off_fraction": error.off_fraction,
    }


def transfer_bytes(plan, worker_stats: list, depth_bytes: int) -> int:
    """Bytes workers wrote to shared memory in one frame: RGBA8 of each ROI, plus depth where composited."""
    total = 0
    for task, stats in zip(plan.tasks, worker_stats):
        pixels = stats.roi_pixels if stats is not None else 0
        total += pixels * (4 + (depth_bytes if task.needs_depth else 0))
    return total


def position_error(tree, render_settings) -> float:
    """Max position error in model units that the setting's vertex format introduces (0 for float32)."""
    from parrender.render.quantize import max_position_error

    return float(max_position_error(tree, render_settings.position_format))


def pareto_front(entries: list[dict]) -> list[bool]:
    """For each measured setting, whether it is on the front of frame time against error vs the ground truth.

    A setting is off the front when another is at least as fast and at least as accurate (PSNR
    against the ground truth; identical images count as infinitely accurate) and better in one of
    the two. Entries without figures (not applicable) are never on it.
    """
    points = [(e["frame_ms_median"], _truth_psnr(e)) if "frame_ms_median" in e else None for e in entries]
    front = []
    for i, p in enumerate(points):
        if p is None:
            front.append(False)
            continue
        dominated = any(
            q is not None and j != i and q[0] <= p[0] and q[1] >= p[1] and (q[0] < p[0] or q[1] > p[1])
            for j, q in enumerate(points)
        )
        front.append(not dominated)
    return front


def _truth_psnr(entry: dict) -> float:
    """A measured setting's PSNR against the ground truth (inf for identical images)."""
    psnr = entry["error_truth"]["psnr"]
    return math.inf if psnr is None else float(psnr)


def recommend(doc: dict, target_ms: float | None = None, min_psnr: float | None = None) -> dict:
    """The setting ``trade`` recommends: the most accurate (PSNR vs the ground truth) within
    ``target_ms`` a frame, or the fastest with PSNR >= ``min_psnr``; ties go to the faster / the more
    accurate. Settings whose speedup is within noise of full precision (``within_noise``) are set
    aside (``within_noise_set_aside``). ``ValueError`` (one line) when both or neither are given or
    no setting qualifies.
    """
    if (target_ms is None) == (min_psnr is None):
        raise ValueError("give one of --target-ms and --min-psnr, not both")
    # a setting whose speedup's interval contains 1 is not measurably faster than full precision:
    # it is never recommended (full precision itself stays a candidate)
    every = [e for e in doc["settings"] if "frame_ms_median" in e]
    measured = [e for e in every if not e.get("within_noise")]
    set_aside = [e["name"] for e in every if e.get("within_noise")]
    if target_ms is not None:
        within = [e for e in measured if e["frame_ms_median"] <= target_ms]
        if not within:
            fastest = min(measured, key=lambda e: e["frame_ms_median"], default=None)
            best = (
                ""
                if fastest is None
                else f" (the fastest, {fastest['name']!r}, took {fastest['frame_ms_median']:.1f} ms)"
            )
            raise ValueError(
                f"--target-ms {target_ms:g}: no setting rendered within {target_ms:g} ms a frame{best}"
            )
        chosen = max(within, key=lambda e: (_truth_psnr(e), -e["frame_ms_median"]))
        criterion = f"most accurate within {target_ms:g} ms a frame"
    else:
        good = [e for e in measured if _truth_psnr(e) >= min_psnr]
        if not good:
            best = max(measured, key=_truth_psnr, default=None)
            most = (
                ""
                if best is None
                else f" (the most accurate, {best['name']!r}, reached {_truth_psnr(best):.1f} dB)"
            )
            raise ValueError(
                f"--min-psnr {min_psnr:g}: no setting reached {min_psnr:g} dB against the "
                f"{doc['ground_truth']['samples']}-sample ground truth{most}"
            )
        chosen = min(good, key=lambda e: (e["frame_ms_median"], -_truth_psnr(e)))
        criterion = f"fastest with PSNR >= {min_psnr:g} dB against the ground truth"
    return {
        "criterion": criterion,
        "within_noise_set_aside": set_aside,
        "target_ms": target_ms,
        "min_psnr": min_psnr,
        "name": chosen["name"],
        "frame_ms_median": chosen["frame_ms_median"],
        "psnr_truth": chosen["error_truth"]["psnr"],
        "render": chosen["render"],
        "engine": chosen["engine"],
        "dfr_speedup": chosen.get("dfr_speedup"),
    }


def _truth_frames(
    plan, tree, camera_at, settings, eye_base: float, frames: int, samples: int, progress
) -> list:
    """The ground truth of every frame: ``samples`` jittered full-precision references averaged."""
    from parrender.parallel.engine import render_reference
    from parrender.render.accumulate import render_accumulated

    truths = []
    for i in range(frames):
        progress.update(f"ground truth ({samples} samples)", i, frames)
        image, _ = render_accumulated(
            lambda jitter, i=i: render_reference(
                plan, tree, camera_at(i), settings, eye_base=eye_base, jitter=jitter
            ),
            samples,
        )
        truths.append(image.copy())
    return truths


def _measure_setting(setting, entry, model, size, full_render, full_config, warmup, frames, camera_at,
                     references, truths, base_ms, label, progress) -> dict:  # fmt: skip
    """One run of ``setting`` in a fresh engine: its frame times (``times``, seconds) and, where
    ``references`` are given (its first round), its image errors, bytes and scales."""
    from parrender.measure.antialias import AntiAliased
    from parrender.parallel.pipeline import open_engine

    render = dataclasses.replace(full_render, **setting.render)
    run_config = dataclasses.replace(
        full_config, engine=dataclasses.replace(full_config.engine, **setting.engine)
    )
    settle = warmup
    if setting.dfr_speedup is not None:
        if "target_fps" not in entry:
            entry["target_fps"] = setting.dfr_speedup * 1e3 / base_ms
        run_config = dataclasses.replace(
            run_config, balance=dataclasses.replace(run_config.balance, target_fps=entry["target_fps"])
        )
        settle = max(warmup, DFR_SETTLE_FRAMES)
    progress.status(f"{label}: starting the engine...")
    times, errors, truth_errors, transfers, scales = [], [], [], [], []
    with open_engine(run_config, model, size=size, settings=render) as engine:
        # aa N: the engine renders N jittered frames and the master averages them
        target = AntiAliased(engine, render.aa) if render.aa > 1 else engine
        depth_bytes = 2 if run_config.engine.depth_transfer == "unorm16" else 4
        for k in range(settle):
            target.render(camera_at(k - settle), copy=False)
        for i in range(frames):
            progress.update(label, i, frames)
            t0 = time.perf_counter()
            image = target.render(camera_at(i), copy=False)
            times.append(time.perf_counter() - t0)
            if references is not None:
                errors.append(image_error(image, references[i]))
                truth_errors.append(image_error(image, truths[i]))
            transfers.append(transfer_bytes(engine.plan, target.last_timings.workers, depth_bytes))
            scales.append(target.last_timings.scale)
        vertex_bytes = sum(int(w.get("vertex_bytes", w.get("gpu_bytes", 0))) for w in engine.worker_info)
    figures = {"times": times}
    if references is not None:
        figures.update({
            "vertex_bytes": vertex_bytes,
            "transfer_bytes_per_frame": int(np.median(transfers)),
            "error": error_json(pooled_error(errors)),
            "error_truth": error_json(pooled_error(truth_errors)),
            "max_position_error": position_error(model.tree, render),
            "samples": render.aa,
            "scale_median": float(np.median(scales)),
        })  # fmt: skip
    return figures


def _fill_trade_figures(measurable, measured: dict, times_of: dict, rounds: int) -> None:
    """Each measured setting's entry: its first round's figures, its frame times over the rounds
    (median of the round medians, p95 of all frames) and its speedup over full precision with the
    interval of the per-round ratios (``statistics.setting_figures``)."""
    base = [None if t is None else [1e3 * x for x in t] for t in _aligned(times_of.get(FULL), rounds)]
    has_base = any(base)
    for setting, entry in measurable:
        if setting.name not in measured or not times_of.get(setting.name):
            continue
        ms = [None if t is None else [1e3 * x for x in t] for t in _aligned(times_of[setting.name], rounds)]
        is_base = setting.name == FULL
        figures = setting_figures(setting.name, ms, None if (is_base or not has_base) else base)
        pooled = [x for t in ms if t for x in t]
        entry.update(measured[setting.name])
        entry["frame_ms_median"] = figures.frame_ms.value
        entry["frame_ms_p95"] = float(np.percentile(pooled, 95))
        entry["speedup"] = 1.0 if is_base else (None if figures.speedup is None else figures.speedup.value)
        entry["within_noise"] = (not is_base) and figures.speedup is not None and figures.within_noise
        entry["statistics"] = figures.to_json()
        entry["round_frame_ms"] = [None if t is None else float(np.median(t)) for t in ms]


def _aligned(times: list | None, rounds: int) -> list:
    """A setting's per-round times padded with None to ``rounds`` (an interrupted study ran fewer)."""
    times = list(times or [])
    return times + [None] * (rounds - len(times))


def run_trade(
    model,
    config,
    size,
    base_settings,
    frames: int,
    warmup: int,
    camera_at,
    camera_desc: str,
    chosen: list[Setting] | None = None,
    progress: Progress | None = None,
    truth_samples: int = GROUND_TRUTH_SAMPLES,
    rounds: int = 1,
) -> dict:
    """Measure every setting of ``chosen`` (default: all) on ``config``; returns the ``trade`` document.

    ``rounds``: every setting once a round, in an order that rotates (``statistics.rotation``), each
    in a fresh engine; the image errors come from each setting's first round, the frame times from
    all, and the speedup over full precision is the median of the per-round ratios with its 95%
    interval (``within_noise`` when it contains 1). Ctrl-C or a worker failure stops the study: the
    document then has ``complete: False`` (with ``interrupted`` or ``failure``) and the settings
    measured so far.
    """
    from parrender.parallel.engine import WorkerError, render_reference
    from parrender.parallel.pipeline import open_engine

    progress = progress or Progress(enabled=False)
    chosen = list(chosen or SETTINGS)
    measurable, measured, times_of = [], {}, {}
    before = machine_state()
    full_render, full_config = full_precision(base_settings, config)
    # constructed, never started: the full-precision plan and settings as the engine would run them
    full_engine = open_engine(full_config, model, size=size, settings=full_render)
    plan, ref_settings = full_engine.output_plan, full_engine.settings
    doc = {
        "schema": SCHEMA, "schema_version": SCHEMA_VERSION, "complete": False,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "command_line": command_line(), "machine": machine_info(),
        "model": model_info(model, 0.0), "config": {"name": config.name, "mode": plan.mode,
                                                    "workers": plan.worker_count},
        "size": list(plan.output_size), "frames": frames, "warmup": warmup, "camera": camera_desc,
        "off_threshold": OFF_THRESHOLD, "reference": None, "ground_truth": None, "settings": [],
    }  # fmt: skip
    try:
        progress.status("rendering the full-precision single-context reference...")
        references = []
        t_ref = []
        for i in range(frames):
            progress.update("reference", i, frames)
            t0 = time.perf_counter()
            references.append(
                render_reference(plan, model.tree, camera_at(i), ref_settings, eye_base=config.eye_base)
            )
            t_ref.append(time.perf_counter() - t0)
        doc["reference"] = {
            "renderer": "single context, in-process",
            "frame_ms_median": 1e3 * float(np.median(t_ref)),
            "settings": plain(dataclasses.asdict(ref_settings)),
        }
        t0 = time.perf_counter()
        truths = _truth_frames(
            plan, model.tree, camera_at, ref_settings, config.eye_base, frames, truth_samples, progress
        )
        doc["ground_truth"] = {
            "renderer": f"single context, in-process, {truth_samples} jittered samples a pixel "
            "averaged (render.accumulate)",
            "samples": truth_samples,
            "frame_ms": 1e3 * (time.perf_counter() - t0) / max(frames, 1),
            "reference_error": error_json(
                pooled_error([image_error(r, t) for r, t in zip(references, truths)])
            ),
        }
        entries = []
        measurable = []  # (setting, its entry)
        for setting in chosen:
            entry = {
                "name": setting.name,
                "knob": setting.knob,
                "render": setting.render,
                "engine": setting.engine,
            }
            if setting.dfr_speedup is not None:
                entry["dfr_speedup"] = setting.dfr_speedup
            reason = applicable(setting, plan)
            if reason is None and setting.dfr_speedup is not None and not any(c.name == FULL for c in chosen):
                reason = "DFR aims at a multiple of the full-precision frame rate, which was not measured"
            if reason is not None:
                entry["not_applicable"] = reason
            else:
                measurable.append((setting, entry))
            entries.append(entry)
        doc["settings"] = entries
        doc["rounds"] = rounds
        times_of: dict[str, list] = {setting.name: [] for setting, _ in measurable}
        measured: dict[str, dict] = {}
        base_ms = None
        done, total = 0, len(measurable) * rounds
        for r in range(rounds):
            order = rotation(measurable, r)
            # a DFR row aims at a multiple of full precision's frame rate: it waits for that figure
            order = [o for o in order if o[0].dfr_speedup is None or base_ms] + [
                o for o in order if o[0].dfr_speedup is not None and not base_ms
            ]
            for setting, entry in order:
                done += 1
                label = f"[{done}/{total}] {setting.name}"
                first = setting.name not in measured
                figures = _measure_setting(
                    setting, entry, model, size, full_render, full_config, warmup, frames, camera_at,
                    references if first else None, truths if first else None, base_ms, label, progress,
                )  # fmt: skip
                times_of[setting.name].append(figures.pop("times"))
                if first:
                    measured[setting.name] = figures
                if setting.name == FULL and base_ms is None:
                    base_ms = 1e3 * float(np.median(times_of[FULL][0]))
        _fill_trade_figures(measurable, measured, times_of, rounds)
        doc["complete"] = True
    except KeyboardInterrupt:
        doc["interrupted"] = True
        _fill_trade_figures(measurable, measured, times_of, rounds)
    except WorkerError as exc:
        # the settings measured so far are kept and written, marked incomplete
        doc["failure"] = str(exc)
        _fill_trade_figures(measurable, measured, times_of, rounds)
    finally:
        progress.clear()
        # a stopped study lists what it measured (and what could not apply), nothing unmeasured
        doc["settings"] = [e for e in doc["settings"] if "not_applicable" in e or "frame_ms_median" in e]
        for entry, on_front in zip(doc["settings"], pareto_front(doc["settings"])):
            entry["pareto"] = on_front
        spreads = {e["name"]: (e.get("statistics") or {}).get("spread") for e in doc["settings"]}
        over = next(
            (e["statistics"]["spread_over"] for e in doc["settings"] if e.get("statistics")), "rounds"
        )
        doc["noise"] = judge(before, machine_state(), spreads, over).to_json()
    return doc
