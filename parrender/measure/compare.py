"""Several configs on several models: every run benchmarked, pictured and checked against the reference.

For every model, every config runs through ``benchmark.run_benchmark`` (its workers started once),
with ``single`` added as the baseline when it is not listed. After the timed frames each config
renders one more frame (the picture frame) that is compared with the single-context reference of
the same frame (``measure.quality``, IceT's rule), and a second engine renders that frame with
demo colours to show who drew what. The result is the ``results.json`` document (schema
``parrender-compare``); ``measure.report`` turns it into the report folder.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
from pathlib import Path

from parrender.measure.benchmark import model_info, run_benchmark
from parrender.measure.images import slug, write_image
from parrender.measure.quality import ICET_BAD_FRACTION, OFF_THRESHOLD, diff_heatmap, image_error
from parrender.measure.run import Progress, command_line, machine_info
from parrender.measure.summary import OVERHEAD_DEFINITION

SCHEMA = "parrender-compare"
# 2: each model entry has its own "camera" (the default spin is fitted to each model)
SCHEMA_VERSION = 2
BASELINE = "single"
DEFAULT_FRAMES = 30
DEFAULT_PICTURE_FRAME = 30


def with_baseline(configs: list) -> tuple[list, bool]:
    """The configs with ``single`` first if it is not already listed; and whether it was added."""
    from parrender.config import resolve_config

    if any(c.name == BASELINE for c in configs):
        return configs, False
    return [resolve_config(BASELINE)] + configs, True


def run_pair(model, load_s: float, config, size, settings, frames: int, warmup: int, camera_at, camera_desc: str,
             picture_frame: int, image_dir: Path, stem: str, progress: Progress, label: str,
             freeze_balance: bool = False) -> dict:
    """Benchmark one (model, config), then render its picture, demo picture and diff heatmap
    (``freeze_balance``: see ``run_benchmark``; the demo picture's own engine shows the plan's split).

    Returns the run's entry for ``results.json`` (image paths relative to the report folder); the
    entry's ``interrupted`` is True when Ctrl-C stopped it.
    """
    from parrender.parallel.engine import Engine, render_reference

    pictures: dict = {}
    camera = camera_at(picture_frame)

    def pictures_while_running(engine) -> None:
        progress.status(f"{label} picture and reference...")
        image = engine.render(camera, copy=True)
        reference = render_reference(engine.output_plan, model.tree, camera, engine.settings, eye_base=config.eye_base)
        heat, top = diff_heatmap(image, reference)
        write_image(image_dir / f"{stem}-frame.png", image)
        write_image(image_dir / f"{stem}-diff.png", heat)
        pictures["error"] = image_error(image, reference)
        pictures["diff_scale_max"] = top

    result = run_benchmark(
        model, config, size, settings, frames, warmup, camera_at, camera_desc, engine=True, progress=progress,
        load_s=load_s, after=pictures_while_running, label=label, freeze_balance=freeze_balance,
    )  # fmt: skip
    entry = {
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
        "images": {},
        "image_error": None,
    }
    if result.interrupted or "error" not in pictures:
        return entry
    error = pictures["error"]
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
        with Engine(config, model, size=size, settings=demo_settings) as demo_engine:
            demo = demo_engine.render(camera, copy=True)
        write_image(image_dir / f"{stem}-demo.png", demo)
        entry["images"]["demo"] = f"images/{stem}-demo.png"
    except KeyboardInterrupt:
        entry["interrupted"] = True
    finally:
        progress.clear()
    return entry


def add_derived(runs: list[dict]) -> None:
    """Fill each run's headline figures: FPS, p95 frame time, speedup vs the baseline, overhead."""
    base = next((r for r in runs if r["config"]["name"] == BASELINE), None)
    base_fps = base["summary"]["fps_median"] if base else None
    for run in runs:
        s = run["summary"]
        run["fps_median"] = s["fps_median"]
        run["frame_p95_ms"] = s["frame_ms"]["p95"]
        run["overhead"] = s["overhead"]
        run["speedup"] = (s["fps_median"] / base_fps) if (base_fps and s["fps_median"]) else None


def compare(models: list, configs: list, size, settings, frames: int, warmup: int, cameras,
            picture_frame: int, out_dir: Path, progress: Progress | None = None, freeze_balance: bool = False) -> dict:
    """Run every (model, config) pair and return the ``results.json`` document (not yet written).

    ``models`` holds ``(LoadedModel, load_s)`` pairs; ``cameras(model)`` gives that model's
    ``(frame -> Camera, description)`` (the default spin is fitted to each model). Images are
    written to ``out_dir/images`` as they are made. The document's ``complete`` is False when
    Ctrl-C stopped the runs. ``freeze_balance`` holds each balanced run's split after its warm-up.
    """
    progress = progress or Progress(enabled=False)
    image_dir = out_dir / "images"
    image_dir.mkdir(parents=True, exist_ok=True)
    configs, added = with_baseline(list(configs))
    doc = {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "complete": False,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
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
    total = len(models) * len(configs)
    done = 0
    for mi, (model, load_s) in enumerate(models):
        entry = {"model": model_info(model, load_s), "runs": [], "plots": {}}
        camera_at, camera_desc = cameras(model)
        entry["camera"] = camera_desc
        doc["models"].append(entry)
        for ci, config in enumerate(configs):
            done += 1
            label = f"[{done}/{total}] {model.name} {config.name}"
            stem = f"m{mi}-c{ci}-{slug(model.name, 24)}-{slug(config.name, 24)}"
            run = run_pair(model, load_s, config, size, settings, frames, warmup, camera_at, camera_desc,
                           picture_frame, image_dir, stem, progress, label, freeze_balance)
            entry["runs"].append(run)
            if doc["machine"]["gl"] == {} and run["gl"]:
                doc["machine"]["gl"] = run["gl"]
            if run["interrupted"]:
                add_derived(entry["runs"])
                return doc
        add_derived(entry["runs"])
    doc["complete"] = True
    return doc
