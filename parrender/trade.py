"""``parrender trade``: every speed knob's cost and error, measured against a full-precision reference.

One knob at a time (and one "all fast" combination) is changed from full precision and the same
camera path is rendered through the engine with the chosen config. Each setting is compared with:

* the **reference**: the full-precision single-context render of every frame (DEPTH32F, float32
  positions and normals, Phong, no small-leaf culling, scale 1, float32 depth transfer), made
  in this process before any engine starts, so its images come from the code path every
  decomposition test is checked against;
* the **full-precision run** of the same config through the engine: speedup = its median frame
  time / the setting's median frame time, measured in the same invocation.

Per setting: frame time median and p95, speedup, vertex bytes on the GPUs (all workers), bytes
moved through shared memory per frame (colour + depth of the ROIs), and the error against the
reference over all frames: max channel difference, PSNR (of the pooled squared error), the share
of pixels off by more than 4 in a channel, and for geometry knobs the max position error in model
units. Settings that cannot matter for the config (depth transfer where nothing composites by
depth) are listed as not applicable instead of being measured.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from parrender.bench import (
    Progress,
    add_bench_arguments,
    camera_sequence,
    check_frame_counts,
    json_default,
    machine_info,
    model_info,
    plain,
)
from parrender.cli import (add_camera_arguments, add_model_arguments, load_model_from_args, read_camera_path,
                           render_settings_from_args)

SCHEMA = "parrender-trade"
# 2: the reference draws both sides in tree order; rows for the defaults, draw order and closed models
SCHEMA_VERSION = 2
DEFAULT_FRAMES = 20
OFF_THRESHOLD = 5
"""A pixel is 'off' when a channel differs by more than 4 (the issue's rule; IceT's threshold)."""
FULL = "full precision"


@dataclass(frozen=True)
class Setting:
    """One knob setting: render-settings and engine-settings fields changed from full precision."""

    name: str
    knob: str
    render: dict = field(default_factory=dict)
    engine: dict = field(default_factory=dict)


FULL_RENDER = {"shading": "phong", "depth_format": "depth32f", "position_format": "float32",
               "normal_format": "float32", "min_leaf_pixels": 0.0, "cull_closed": False,
               "draw_order": "tree"}  # fmt: skip
FULL_ENGINE = {"depth_transfer": "float32", "resolution_scale": 1.0}
KNOB_FLAGS = {"shading": "--shading", "depth_format": "--depth-format", "position_format": "--position-format",
              "normal_format": "--normal-format", "min_leaf_pixels": "--min-leaf-pixels",
              "depth_transfer": "--depth-transfer", "resolution_scale": "--resolution-scale",
              "cull_closed": "--cull-closed", "draw_order": "--draw-order"}  # fmt: skip
"""Command-line flags of the knobs ``trade`` varies itself (``--upscale-filter`` is kept: it picks the filter)."""

SETTINGS: tuple[Setting, ...] = (
    Setting(FULL, "reference"),
    Setting("defaults", "defaults", render={"cull_closed": True, "draw_order": "front-to-back"}),
    Setting("front to back", "draw order", render={"draw_order": "front-to-back"}),
    Setting("skip closed back faces", "closed models", render={"cull_closed": True}),
    Setting("depth24", "depth buffer", render={"depth_format": "depth24"}),
    Setting("depth transfer unorm16", "depth transfer", engine={"depth_transfer": "unorm16"}),
    Setting("scale 0.75", "resolution", engine={"resolution_scale": 0.75}),
    Setting("scale 0.5", "resolution", engine={"resolution_scale": 0.5}),
    Setting("cull leaves < 1 px", "small leaves", render={"min_leaf_pixels": 1.0}),
    Setting("cull leaves < 2 px", "small leaves", render={"min_leaf_pixels": 2.0}),
    Setting("cull leaves < 4 px", "small leaves", render={"min_leaf_pixels": 4.0}),
    Setting("positions unorm16", "vertex quantization", render={"position_format": "unorm16"}),
    Setting("normals oct16", "vertex quantization", render={"normal_format": "oct16"}),
    Setting("normals oct8", "vertex quantization", render={"normal_format": "oct8"}),
    Setting("unorm16 + oct8", "vertex quantization", render={"position_format": "unorm16", "normal_format": "oct8"}),
    Setting("gouraud", "shading", render={"shading": "gouraud"}),
    Setting("flat", "shading", render={"shading": "flat"}),
    Setting("all fast", "combined", render={"shading": "gouraud", "position_format": "unorm16",
                                            "normal_format": "oct8", "min_leaf_pixels": 2.0},
            engine={"depth_transfer": "unorm16", "resolution_scale": 0.75}),
)  # fmt: skip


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
    """``(render settings, config)`` with every knob at full precision (the CLI's other choices kept)."""
    render = dataclasses.replace(settings, **FULL_RENDER)
    engine = dataclasses.replace(config.engine, **FULL_ENGINE)
    # a config's pinned render values would silently undo the knob under study: unpin them all
    return render, dataclasses.replace(config, engine=engine, render=type(config.render)())


def applicable(setting: Setting, plan) -> str | None:
    """None when ``setting`` can change this plan's output or cost, else the reason it cannot."""
    if "depth_transfer" in setting.engine and not any(t.needs_depth for t in plan.tasks):
        return "nothing composites by depth in this config"
    return None


def pooled_error(errors: list[dict]) -> dict:
    """Combine per-frame errors: max of max differences, PSNR of the pooled MSE, mean share off."""
    if not errors:
        return {"max_diff": None, "psnr": None, "off_fraction": None}
    mse = float(np.mean([e["mse"] for e in errors]))
    return {
        "max_diff": int(max(e["max_diff"] for e in errors)),
        "psnr": None if mse == 0 else 10.0 * math.log10(255.0**2 / mse),  # None: identical images
        "off_fraction": float(np.mean([e["off_fraction"] for e in errors])),
    }


def frame_error(image: np.ndarray, reference: np.ndarray) -> dict:
    """Max channel difference, MSE and share of pixels off by more than 4 of one frame (RGB only)."""
    diff = np.abs(image[..., :3].astype(np.int16) - reference[..., :3].astype(np.int16))
    return {
        "max_diff": int(diff.max()) if diff.size else 0,
        "mse": float(np.mean(np.square(diff, dtype=np.float64))) if diff.size else 0.0,
        "off_fraction": float(np.mean(diff.max(axis=-1) >= OFF_THRESHOLD)) if diff.size else 0.0,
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


def run_trade(model, config, size, base_settings, frames: int, warmup: int, camera_at, camera_desc: str,
              chosen: list[Setting] | None = None, progress: Progress | None = None) -> dict:
    """Measure every setting of ``chosen`` (default: all) on ``config``; returns the ``trade`` document.

    Ctrl-C stops the study: the document then has ``complete: False`` and the finished settings.
    """
    from parrender.decomp.compound import compile_plan
    from parrender.parallel.engine import Engine, apply_overrides, render_reference

    progress = progress or Progress(enabled=False)
    chosen = list(chosen or SETTINGS)
    full_render, full_config = full_precision(base_settings, config)
    plan = compile_plan(full_config, size)
    doc = {
        "schema": SCHEMA, "schema_version": SCHEMA_VERSION, "complete": False,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command_line": [Path(sys.argv[0]).name] + sys.argv[1:], "machine": machine_info(),
        "model": model_info(model, 0.0), "config": {"name": config.name, "mode": plan.mode,
                                                    "workers": plan.worker_count},
        "size": list(plan.output_size), "frames": frames, "warmup": warmup, "camera": camera_desc,
        "off_threshold": OFF_THRESHOLD, "reference": None, "settings": [],
    }  # fmt: skip
    try:
        progress.status("rendering the full-precision single-context reference...")
        ref_settings = apply_overrides(full_render, full_config)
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
            with Engine(run_config, model, size=size, settings=render) as engine:
                depth_bytes = 2 if run_config.engine.depth_transfer == "unorm16" else 4
                for k in range(warmup):
                    engine.render(camera_at(k - warmup), copy=False)
                for i in range(frames):
                    progress.update(label, i, frames)
                    t0 = time.perf_counter()
                    image = engine.render(camera_at(i), copy=False)
                    times.append(time.perf_counter() - t0)
                    errors.append(frame_error(image, references[i]))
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
                "error": pooled_error(errors),
                "max_position_error": position_error(model.tree, render),
            })  # fmt: skip
            doc["settings"].append(entry)
        doc["complete"] = True
    except KeyboardInterrupt:
        doc["interrupted"] = True
    finally:
        progress.clear()
    return doc


# -- output ---------------------------------------------------------------------------------------
TABLE_COLUMNS = ("setting", "knob", "ms median", "speedup", "vertex MB", "transfer MB/frame", "max diff",
                 "PSNR dB", "% off > 4", "max pos err")  # fmt: skip


def table_rows(doc: dict) -> list[list[str]]:
    """The trade table as strings (one row per setting)."""
    rows = []
    for s in doc["settings"]:
        if "not_applicable" in s:
            rows.append([s["name"], s["knob"], "n/a: " + s["not_applicable"]] + [""] * (len(TABLE_COLUMNS) - 3))
            continue
        err = s["error"]
        rows.append([
            s["name"], s["knob"], f"{s['frame_ms_median']:.1f}",
            f"{s['speedup']:.2f}x" if s["speedup"] else "-",
            f"{s['vertex_bytes'] / 1e6:.2f}", f"{s['transfer_bytes_per_frame'] / 1e6:.2f}",
            str(err["max_diff"]), "inf" if err["psnr"] is None else f"{err['psnr']:.1f}",
            f"{100 * err['off_fraction']:.3f}", f"{s['max_position_error']:.3g}",
        ])  # fmt: skip
    return rows


def text_table(doc: dict) -> str:
    """The trade table as aligned text."""
    rows = [list(TABLE_COLUMNS)] + table_rows(doc)
    widths = [max(len(r[i]) for r in rows if len(r) > i and not r[i].startswith("n/a")) for i in range(len(TABLE_COLUMNS))]
    lines = []
    for r in rows:
        if len(r) > 2 and r[2].startswith("n/a"):
            lines.append(f"{r[0]:<{widths[0]}}  {r[1]:<{widths[1]}}  {r[2]}")
            continue
        lines.append("  ".join(c.ljust(widths[i]) if i < 2 else c.rjust(widths[i]) for i, c in enumerate(r)))
    return "\n".join(lines)


def markdown_table(doc: dict) -> str:
    """The trade table in Markdown."""
    out = ["| " + " | ".join(TABLE_COLUMNS) + " |", "|" + "---|" * len(TABLE_COLUMNS)]
    for r in table_rows(doc):
        out.append("| " + " | ".join(c.replace("|", "/") for c in r) + " |")
    return "\n".join(out)


def plot_trade(path: Path, doc: dict) -> None:
    """Scatter of frame time against error (share of pixels off), one colour per knob."""
    from parrender.report import _mpl_text, _pyplot

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4.8), dpi=100)
    knobs = sorted({s["knob"] for s in doc["settings"] if "error" in s})
    cmap = plt.get_cmap("tab10")
    for k, knob in enumerate(knobs):
        pts = [s for s in doc["settings"] if s["knob"] == knob and "error" in s]
        xs = [max(100 * s["error"]["off_fraction"], 1e-4) for s in pts]
        ys = [s["frame_ms_median"] for s in pts]
        ax.scatter(xs, ys, color=cmap(k % 10), label=_mpl_text(knob), zorder=3)
        for s, x, y in zip(pts, xs, ys):
            ax.annotate(_mpl_text(s["name"]), (x, y), textcoords="offset points", xytext=(4, 3), fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("pixels off by > 4 vs the full-precision reference (%; 1e-4 = none)")
    ax.set_ylabel("frame time, median (ms)")
    ax.set_title(_mpl_text(f"{doc['model']['name']}, {doc['config']['name']}, "
                           f"{doc['size'][0]}x{doc['size'][1]}: time vs error"))
    ax.grid(True, alpha=0.3, zorder=0)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_json(path: Path, doc: dict) -> None:
    """Write the trade document (strict JSON: no NaN)."""
    Path(path).write_text(json.dumps(doc, indent=1, allow_nan=False, default=json_default) + "\n")


# -- command --------------------------------------------------------------------------------------
def cmd_trade(args) -> int:
    """Run the trade study the arguments describe; print the table; write JSON and the plot if asked."""
    from parrender.config import resolve_config

    check_frame_counts(args)
    given = [flag for dest, flag in KNOB_FLAGS.items() if getattr(args, dest, None) is not None]
    if given:
        raise ValueError(f"trade sets the knobs itself, starting from full precision; drop {', '.join(given)} "
                         "(use --setting NAME to choose settings)")
    chosen = settings_by_name(args.setting) if args.setting else list(SETTINGS)
    config = resolve_config(args.config)
    if args.upscale_filter is not None:
        config = dataclasses.replace(config, engine=dataclasses.replace(config.engine, upscale_filter=args.upscale_filter))
    size = args.size or config.size or (1280, 720)
    settings = render_settings_from_args(args)
    camera_path = read_camera_path(args)  # a bad camera path fails before the model loads
    progress = Progress()
    try:
        progress.status("loading model (building the kd-tree if it is not cached)...")
        model = load_model_from_args(args)
    finally:
        progress.clear()
    camera_at, camera_desc = camera_sequence(camera_path, args.view, args.frame, fit=(model.tree, size))
    doc = run_trade(model, config, size, settings, args.frames, args.warmup, camera_at, camera_desc, chosen, progress)
    print(f"{doc['model']['name']} ({doc['model']['triangles']:,} triangles), config {config.name}, "
          f"{doc['size'][0]}x{doc['size'][1]}, {args.frames} frames")
    if doc["reference"]:
        print(f"reference: full-precision single context, {doc['reference']['frame_ms_median']:.1f} ms a frame "
              "in-process; speedup is against 'full precision' through the same config")
    print(text_table(doc))
    if args.json is not None:
        write_json(args.json, doc)
        print(f"\nwrote {args.json}")
    if args.plot is not None:
        plot_trade(args.plot, doc)
        print(f"wrote {args.plot}")
    if not doc["complete"]:
        print("parrender: interrupted", file=sys.stderr)
        return 130
    return 0


def register_cli(subparsers) -> None:
    """Add ``trade`` to the ``parrender`` command line."""
    parser = subparsers.add_parser(
        "trade", help="speed vs accuracy: every knob's frame time, memory and image error",
        description="Render the camera path through the engine with each speed knob setting and compare "
                    "every frame with the full-precision single-context reference.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="settings: " + ", ".join(s.name for s in SETTINGS) + "\nspeedup = median frame time of "
               "'full precision' (same config, same run) / the setting's",
    )  # fmt: skip
    add_model_arguments(parser)
    parser.add_argument("-c", "--config", default="db-2", help="decomposition config (default db-2)")
    add_bench_arguments(parser)
    add_camera_arguments(parser)
    parser.add_argument("--setting", action="append", default=None, metavar="NAME",
                        help="measure only these settings (repeatable; full precision is always measured)")
    parser.add_argument("--json", type=Path, default=None, help="write the settings' figures and errors")
    parser.add_argument("--plot", type=Path, default=None, help="write the time-vs-error scatter plot (PNG)")
    parser.set_defaults(func=cmd_trade, frames=DEFAULT_FRAMES)
