"""Speed versus accuracy: every knob's cost and error, measured against a full-precision reference.

One knob at a time (and a few combinations) is changed from full precision and the same camera
path is rendered through the engine with the chosen config. Each setting is compared with:

* the **reference**: the full-precision single-context render of every frame (every traded knob at
  its ``full`` value: DEPTH32F, float32 positions and normals, Phong, no small-leaf culling, scale
  1, float32 depth transfer, both sides in tree order), made in this process before any engine
  starts, so its images come from the code path every decomposition test is checked against;
* the **full-precision run** of the same config through the engine: speedup = its median frame
  time / the setting's median frame time, measured in the same invocation.

Per setting: frame time median and p95, speedup, vertex bytes on the GPUs (all workers), bytes
moved through shared memory per frame (colour + depth of the ROIs), and the error against the
reference over all frames (``measure.quality``: max channel difference, PSNR of the pooled squared
error, the share of pixels off), and for geometry knobs the max position error in model units.
Settings that cannot matter for the config (depth transfer where nothing composites by depth) are
listed as not applicable instead of being measured. The single-knob settings come from the knob
registry (``knobs.KNOBS``: each knob's ``full`` value and its ``trade`` values).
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
from parrender.measure.quality import OFF_THRESHOLD, ImageError, image_error, pooled_error
from parrender.measure.run import Progress, command_line, machine_info, plain

SCHEMA = "parrender-trade"
# 2: the reference draws both sides in tree order; rows for the defaults, draw order and closed models
SCHEMA_VERSION = 2
DEFAULT_FRAMES = 20
FULL = "full precision"


@dataclass(frozen=True)
class Setting:
    """One trade setting: the knob values it changes from full precision, by section, under a label."""

    name: str
    knob: str
    render: dict = field(default_factory=dict)
    engine: dict = field(default_factory=dict)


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


def _all_settings() -> tuple[Setting, ...]:
    chosen = [make_setting(FULL, "reference", {}),
              make_setting("defaults", "defaults", {k.name: k.default for k in knobs.TRADED if k.default != k.full})]
    chosen += [make_setting(name, k.trade_label, {k.name: value}) for k in knobs.TRADED for name, value in k.trade]
    for combo in COMBINATIONS:
        same = [i for i, s in enumerate(chosen) if s.knob == combo.knob]
        chosen.insert(same[-1] + 1 if same else len(chosen), combo)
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
    render = dataclasses.replace(settings, **{k: v for k, v in full.items() if knobs.BY_NAME[k].section == knobs.RENDER})
    engine = dataclasses.replace(config.engine, **{k: v for k, v in full.items()
                                                   if knobs.BY_NAME[k].section == knobs.ENGINE})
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
    return {"max_diff": error.max_diff, "psnr": None if math.isinf(error.psnr) else error.psnr,
            "off_fraction": error.off_fraction}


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


def run_trade(model, config, size, base_settings, frames: int, warmup: int, camera_at, camera_desc: str,
              chosen: list[Setting] | None = None, progress: Progress | None = None) -> dict:
    """Measure every setting of ``chosen`` (default: all) on ``config``; returns the ``trade`` document.

    Ctrl-C stops the study: the document then has ``complete: False`` and the finished settings.
    """
    from parrender.parallel.engine import render_reference
    from parrender.parallel.pipeline import open_engine

    progress = progress or Progress(enabled=False)
    chosen = list(chosen or SETTINGS)
    full_render, full_config = full_precision(base_settings, config)
    # constructed, never started: the full-precision plan and settings as the engine would run them
    full_engine = open_engine(full_config, model, size=size, settings=full_render)
    plan, ref_settings = full_engine.output_plan, full_engine.settings
    doc = {
        "schema": SCHEMA, "schema_version": SCHEMA_VERSION, "complete": False,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command_line": command_line(), "machine": machine_info(),
        "model": model_info(model, 0.0), "config": {"name": config.name, "mode": plan.mode,
                                                    "workers": plan.worker_count},
        "size": list(plan.output_size), "frames": frames, "warmup": warmup, "camera": camera_desc,
        "off_threshold": OFF_THRESHOLD, "reference": None, "settings": [],
    }  # fmt: skip
    try:
        progress.status("rendering the full-precision single-context reference...")
        references = []
        t_ref = []
        for i in range(frames):
            progress.update("reference", i, frames)
            t0 = time.perf_counter()
            references.append(render_reference(plan, model.tree, camera_at(i), ref_settings, eye_base=config.eye_base))
            t_ref.append(time.perf_counter() - t0)
        doc["reference"] = {"renderer": "single context, in-process", "frame_ms_median": 1e3 * float(np.median(t_ref)),
                            "settings": plain(dataclasses.asdict(ref_settings))}
        base_ms = None
        for n, setting in enumerate(chosen):
            label = f"[{n + 1}/{len(chosen)}] {setting.name}"
            entry = {"name": setting.name, "knob": setting.knob, "render": setting.render, "engine": setting.engine}
            reason = applicable(setting, plan)
            if reason is not None:
                entry["not_applicable"] = reason
                doc["settings"].append(entry)
                continue
            render = dataclasses.replace(full_render, **setting.render)
            run_config = dataclasses.replace(full_config, engine=dataclasses.replace(full_config.engine, **setting.engine))
            progress.status(f"{label}: starting the engine...")
            times, errors, transfers = [], [], []
            with open_engine(run_config, model, size=size, settings=render) as engine:
                depth_bytes = 2 if run_config.engine.depth_transfer == "unorm16" else 4
                for k in range(warmup):
                    engine.render(camera_at(k - warmup), copy=False)
                for i in range(frames):
                    progress.update(label, i, frames)
                    t0 = time.perf_counter()
                    image = engine.render(camera_at(i), copy=False)
                    times.append(time.perf_counter() - t0)
                    errors.append(image_error(image, references[i]))
                    transfers.append(transfer_bytes(engine.plan, engine.last_timings.workers, depth_bytes))
                vertex_bytes = sum(int(w.get("vertex_bytes", w.get("gpu_bytes", 0))) for w in engine.worker_info)
            median_ms = 1e3 * float(np.median(times))
            if setting.name == FULL:
                base_ms = median_ms
            entry.update({
                "frame_ms_median": median_ms,
                "frame_ms_p95": 1e3 * float(np.percentile(times, 95)),
                "speedup": (base_ms / median_ms) if base_ms else None,
                "vertex_bytes": vertex_bytes,
                "transfer_bytes_per_frame": int(np.median(transfers)),
                "error": error_json(pooled_error(errors)),
                "max_position_error": position_error(model.tree, render),
            })  # fmt: skip
            doc["settings"].append(entry)
        doc["complete"] = True
    except KeyboardInterrupt:
        doc["interrupted"] = True
    finally:
        progress.clear()
    return doc
