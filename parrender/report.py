"""``parrender compare``: benchmark several configs on several models and write a comparison report.

For every model, every config runs through :func:`parrender.bench.run_benchmark` (its workers
started once), with ``single`` added as the baseline when it is not listed. After the timed frames
each config renders one more frame (``--picture-frame``) that is compared with the single-context
reference of the same frame (``render_reference``, IceT's rule: a pixel is off when a channel
differs by 5 or more), and a second engine renders that frame with demo colours to show who drew
what.

Output, in ``-o DIR``:

* ``index.html``: self-contained (inline CSS, no script, no network); images are files next to it;
* ``images/``: the frames, decomposition pictures, diff heatmaps and the plots (matplotlib, Agg);
* ``results.json``: schema ``parrender-compare`` with every run's summary and frames;
* ``summary.md``: the per-model tables in Markdown.

Every string that comes from a file (model names, PLY comments, config names and paths) is
HTML-escaped.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import datetime as _dt
import html
import json
import math
import re
import sys
import time
from pathlib import Path

import numpy as np

from parrender.bench import (
    OVERHEAD_DEFINITION,
    STAGE_LABELS,
    STAGES,
    Progress,
    add_bench_arguments,
    apply_engine_arguments,
    camera_sequence,
    check_frame_counts,
    json_default,
    machine_info,
    run_benchmark,
)
from parrender.cli import (add_camera_arguments, add_model_arguments, load_model_from_args, read_camera_path,
                           render_settings_from_args)

SCHEMA = "parrender-compare"
# 2: each model entry has its own "camera" (the default spin is fitted to each model)
SCHEMA_VERSION = 2
BASELINE = "single"
DEFAULT_FRAMES = 30
DEFAULT_PICTURE_FRAME = 30
ICET_THRESHOLD = 5
ICET_BAD_FRACTION = 0.001
"""IceT's test rule: a run fails when more than 0.1% of the pixels are off (edge rasterization jitter)."""
STAGE_COLORS = {
    "cull": "#8c6bb1", "draw": "#2c7fb8", "readback": "#41b6c4", "sync": "#fdae61",
    "composite": "#d7191c", "assemble": "#f768a1", "upscale": "#a6d96a", "other": "#bdbdbd",
}  # fmt: skip


def esc(value) -> str:
    """HTML-escape any value (quotes included, so it is safe in attributes too)."""
    return html.escape(str(value), quote=True)


def slug(text: str, limit: int = 40) -> str:
    """A file-name-safe form of ``text`` (letters, digits, ``._-``), never empty."""
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "_", str(text)).strip("._")
    return (cleaned or "x")[:limit]


def _mpl_text(text: str) -> str:
    # '$' would switch matplotlib into mathtext, which may fail on arbitrary names
    return str(text).replace("$", r"\$")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# -- images ---------------------------------------------------------------------------------------
def write_image(path: Path, rgba: np.ndarray) -> None:
    """Write an (H, W, 3|4) uint8 image as PNG, opaque (the report shows frames on white)."""
    from PIL import Image

    arr = np.ascontiguousarray(rgba[..., :3], dtype=np.uint8)
    Image.fromarray(arr, "RGB").save(str(path))


def diff_heatmap(image: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, int]:
    """(RGB heatmap of the largest per-channel difference, the scale's top value).

    Black means identical; the colour scale ('inferno') tops out at max(difference, IceT's
    threshold), so a few rounding differences do not light up like real errors.
    """
    from matplotlib import colormaps

    diff = np.abs(image[..., :3].astype(np.int16) - reference[..., :3].astype(np.int16)).max(axis=-1)
    top = max(int(diff.max()) if diff.size else 0, ICET_THRESHOLD)
    lut = (colormaps["inferno"](np.linspace(0.0, 1.0, 256))[:, :3] * 255).astype(np.uint8)
    index = np.clip(diff.astype(np.int32) * 255 // top, 0, 255)
    return lut[index], top


# -- measuring ------------------------------------------------------------------------------------
def with_baseline(configs: list) -> tuple[list, bool]:
    """The configs with ``single`` first if it is not already listed; and whether it was added."""
    from parrender.config import resolve_config

    if any(c.name == BASELINE for c in configs):
        return configs, False
    return [resolve_config(BASELINE)] + configs, True


def run_pair(model, load_s: float, config, size, settings, frames: int, warmup: int, camera_at, camera_desc: str,
             picture_frame: int, image_dir: Path, stem: str, progress: Progress, label: str) -> dict:
    """Benchmark one (model, config), then render its picture, demo picture and diff heatmap.

    Returns the run's entry for ``results.json`` (image paths relative to the report folder); the
    entry's ``interrupted`` is True when Ctrl-C stopped it.
    """
    from parrender.parallel.engine import Engine, image_difference, render_reference

    pictures: dict = {}
    camera = camera_at(picture_frame)

    def pictures_while_running(engine) -> None:
        progress.status(f"{label} picture and reference...")
        image = engine.render(camera, copy=True)
        reference = render_reference(engine.output_plan, model.tree, camera, engine.settings, eye_base=config.eye_base)
        error = image_difference(image, reference, threshold=ICET_THRESHOLD)
        heat, top = diff_heatmap(image, reference)
        write_image(image_dir / f"{stem}-frame.png", image)
        write_image(image_dir / f"{stem}-diff.png", heat)
        pictures["error"] = error
        pictures["diff_scale_max"] = top

    result = run_benchmark(
        model, config, size, settings, frames, warmup, camera_at, camera_desc, engine=True, progress=progress,
        load_s=load_s, after=pictures_while_running, label=label,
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
        "frames": result.frames,
        "picture_frame": picture_frame,
        "images": {},
        "image_error": None,
    }
    if result.interrupted or "error" not in pictures:
        return entry
    error = pictures["error"]
    entry["image_error"] = {
        "max_diff": error["max_diff"],
        "psnr": None if math.isinf(error["psnr"]) else error["psnr"],  # null: identical images
        "bad_fraction": error["bad_fraction"],
        "threshold": ICET_THRESHOLD,
        "passes_icet_rule": error["bad_fraction"] <= ICET_BAD_FRACTION,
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
            picture_frame: int, out_dir: Path, progress: Progress | None = None) -> dict:
    """Run every (model, config) pair and return the ``results.json`` document (not yet written).

    ``models`` holds ``(LoadedModel, load_s)`` pairs; ``cameras(model)`` gives that model's
    ``(frame -> Camera, description)`` (``bench.camera_sequence``: the default spin is fitted to
    each model). Images are written to ``out_dir/images`` as
    they are made. The document's ``complete`` is False when Ctrl-C stopped the runs.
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
        "command_line": [Path(sys.argv[0]).name] + sys.argv[1:],
        "machine": machine_info(),
        "size": list(size) if size else None,
        "frames": frames,
        "warmup": warmup,
        "camera": cameras(models[0][0])[1] if models else None,
        "picture_frame": picture_frame,
        "baseline": BASELINE,
        "baseline_added": added,
        "overhead_definition": OVERHEAD_DEFINITION,
        "icet_rule": {"threshold": ICET_THRESHOLD, "max_bad_fraction": ICET_BAD_FRACTION},
        "models": [],
    }
    from parrender.bench import model_info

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
                           picture_frame, image_dir, stem, progress, label)
            entry["runs"].append(run)
            if doc["machine"]["gl"] == {} and run["gl"]:
                doc["machine"]["gl"] = run["gl"]
            if run["interrupted"]:
                add_derived(entry["runs"])
                return doc
        add_derived(entry["runs"])
    doc["complete"] = True
    return doc


# -- plots ----------------------------------------------------------------------------------------
def plot_fps(path: Path, model_name: str, runs: list[dict]) -> None:
    """Horizontal bars of the median FPS of each config."""
    plt = _pyplot()
    names = [_mpl_text(r["config"]["name"]) for r in runs]
    fps = [r["fps_median"] or 0.0 for r in runs]
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(runs) + 1.2), dpi=100)
    bars = ax.barh(names, fps, color=["#7f7f7f" if r["config"]["name"] == BASELINE else "#2c7fb8" for r in runs])
    ax.invert_yaxis()
    ax.bar_label(bars, labels=[f"{v:.1f}" for v in fps], padding=3, fontsize=8)
    ax.set_xlabel("frames per second (median frame)")
    ax.set_title(_mpl_text(f"{model_name}: frame rate"), fontsize=10)
    ax.margins(x=0.15)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_stages(path: Path, model_name: str, runs: list[dict]) -> None:
    """Stacked bars of the median time per stage; 'other' is the rest of the median frame."""
    plt = _pyplot()
    names = [_mpl_text(r["config"]["name"]) for r in runs]
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(runs) + 2.0), dpi=100)
    left = np.zeros(len(runs))
    for key in STAGES + ("other",):
        if key == "other":
            values = np.array([max(0.0, (r["summary"]["frame_ms"]["median"] or 0.0) - used)
                               for r, used in zip(runs, left)])
        else:
            values = np.array([r["summary"]["stages_ms"][key]["median"] or 0.0 for r in runs])
        ax.barh(names, values, left=left, color=STAGE_COLORS[key], label=STAGE_LABELS.get(key, key))
        left += values
    ax.invert_yaxis()
    ax.set_xlabel("milliseconds (median per stage; worker stages: slowest worker)")
    ax.set_title(_mpl_text(f"{model_name}: where the frame time goes"), fontsize=10)
    ax.legend(fontsize=7, ncol=7, loc="upper center", bbox_to_anchor=(0.5, -0.22), frameon=False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_scaling(path: Path, model_name: str, runs: list[dict]) -> bool:
    """Workers vs FPS, one line per mode, starting at the baseline; False (no file) with one worker count."""
    counts = {r["config"]["workers"] for r in runs if r["fps_median"]}
    if len(counts) < 2:
        return False
    plt = _pyplot()
    base = next((r for r in runs if r["config"]["name"] == BASELINE and r["fps_median"]), None)
    by_mode: dict[str, list[tuple[int, float]]] = {}
    for r in runs:
        if r is base or not r["fps_median"]:
            continue
        by_mode.setdefault(r["config"]["mode"], []).append((r["config"]["workers"], r["fps_median"]))
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    top = max(counts)
    if base:
        ax.plot([1, top], [base["fps_median"], base["fps_median"] * top], "--", color="#bdbdbd",
                label="linear from single")
    for mode, points in sorted(by_mode.items()):
        points = sorted(points)
        if base:
            points = [(1, base["fps_median"])] + points
        xs, ys = zip(*points)
        ax.plot(xs, ys, "o-", label=_mpl_text(mode))
    ax.set_xlabel("workers")
    ax.set_ylabel("frames per second (median frame)")
    ax.set_xticks(sorted(counts | {1}))
    ax.set_title(_mpl_text(f"{model_name}: scaling"), fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def make_plots(doc: dict, out_dir: Path) -> None:
    """Draw every model's plots into ``out_dir/images`` and record their paths in ``doc``."""
    for mi, entry in enumerate(doc["models"]):
        runs = [r for r in entry["runs"] if r["summary"]["frames"]]
        if not runs:
            continue
        name = entry["model"]["name"]
        stem = f"m{mi}-{slug(name, 24)}"
        plots = {"fps": f"images/{stem}-fps.png", "stages": f"images/{stem}-stages.png"}
        plot_fps(out_dir / plots["fps"], name, runs)
        plot_stages(out_dir / plots["stages"], name, runs)
        scaling = f"images/{stem}-scaling.png"
        if plot_scaling(out_dir / scaling, name, runs):
            plots["scaling"] = scaling
        entry["plots"] = plots
    trade = doc.get("trade")
    if trade and any("error" in t for t in trade["settings"]):
        from parrender.trade import plot_trade

        trade["plot"] = "images/trade.png"
        plot_trade(out_dir / trade["plot"], trade)


# -- tables ---------------------------------------------------------------------------------------
TABLE_COLUMNS = ("config", "workers", "mode", "strategy", "FPS median", "p95 frame ms", "speedup", "overhead %",
                 "max diff", "PSNR dB", "% px off")  # fmt: skip


def table_cells(run: dict) -> list[str]:
    """The headline figures of a run as display strings, in ``TABLE_COLUMNS`` order."""
    cfg = run["config"]
    err = run.get("image_error")

    def num(value, fmt):
        return "-" if value is None else format(value, fmt)

    if err is None:
        err_cells = ["-", "-", "-"]
    else:
        psnr = "inf" if err["psnr"] is None else f"{err['psnr']:.1f}"
        err_cells = [str(err["max_diff"]), psnr, f"{err['bad_fraction'] * 100:.3f}"]
    return [
        cfg["name"], str(cfg["workers"]), cfg["mode"], cfg["compositing"], num(run.get("fps_median"), ".2f"),
        num(run.get("frame_p95_ms"), ".2f"), num(run.get("speedup"), ".2f") + ("x" if run.get("speedup") else ""),
        num(None if run.get("overhead") is None else run["overhead"] * 100, ".1f"), *err_cells,
    ]  # fmt: skip


STAGE_COLUMNS = ("config", "frame ms") + tuple(f"{STAGE_LABELS[k]} ms" for k in STAGES) + ("start-up s", "ping ms")


def stage_cells(run: dict) -> list[str]:
    """Median milliseconds of the frame and of every stage, the start-up time and the ping, as strings."""
    s = run["summary"]

    def ms(value):
        return "-" if value is None else f"{value:.2f}"

    ping = (s.get("ping_ms") or {}).get("median")
    return [run["config"]["name"], ms(s["frame_ms"]["median"]),
            *(ms(s["stages_ms"][k]["median"]) for k in STAGES), f"{run['startup_s']:.2f}", ms(ping)]


def text_table(runs: list[dict]) -> str:
    """The per-model table as aligned plain text (printed at the end of ``compare``)."""
    rows = [list(TABLE_COLUMNS)] + [table_cells(r) for r in runs]
    widths = [max(len(row[i]) for row in rows) for i in range(len(TABLE_COLUMNS))]
    lines = []
    for n, row in enumerate(rows):
        cells = [c.ljust(w) if i < 4 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths))]
        lines.append("  ".join(cells).rstrip())
        if n == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _md(text: str) -> str:
    # angle brackets and ampersands escaped (Markdown renders raw HTML); quotes are harmless there
    return html.escape(str(text), quote=False).replace("|", "\\|")


def summary_markdown(doc: dict) -> str:
    """``summary.md``: the machine, the settings and one table per model."""
    m = doc["machine"]
    out = ["# parrender decomposition comparison", ""]
    out.append(f"- machine: {_md(m['cpu_model'])}, {m['cores']} cores, GL {_md(m['gl'].get('renderer', '?'))}")
    out.append(f"- size {_md('x'.join(map(str, doc['size'] or ['config'])))}, {doc['frames']} frames "
               f"(+{doc['warmup']} warm-up), camera: {_md(doc['camera'])}; created {_md(doc['created'])}")
    out.append(f"- overhead = {_md(OVERHEAD_DEFINITION)}")
    out.append(f"- image error: against the single-context reference of frame {doc['picture_frame']}; "
               f"a pixel is off when a channel differs by >= {ICET_THRESHOLD}")
    if not doc["complete"]:
        out.append("- **incomplete**: interrupted before every run finished")
    for entry in doc["models"]:
        mdl = entry["model"]
        out += ["", f"## {_md(mdl['name'])}", "", f"{_md(mdl['source'])}, {mdl['triangles']:,} triangles", ""]
        out.append("| " + " | ".join(TABLE_COLUMNS) + " |")
        out.append("|" + "|".join("---" if i < 4 else "---:" for i in range(len(TABLE_COLUMNS))) + "|")
        for run in entry["runs"]:
            out.append("| " + " | ".join(_md(c) for c in table_cells(run)) + " |")
        out += ["", "Median per stage (worker stages: the slowest worker):", ""]
        out.append("| " + " | ".join(STAGE_COLUMNS) + " |")
        out.append("|---|" + "---:|" * (len(STAGE_COLUMNS) - 1))
        for run in entry["runs"]:
            out.append("| " + " | ".join(_md(c) for c in stage_cells(run)) + " |")
    trade = doc.get("trade")
    if trade:
        from parrender.trade import markdown_table

        out += ["", f"## Speed vs accuracy: {_md(trade['model']['name'])}, {_md(trade['config']['name'])}", "",
                "Each knob changed alone from full precision; error against the full-precision single-context "
                "reference over every frame; speedup against full precision through the same config.", ""]
        out.append(markdown_table(trade))
    return "\n".join(out) + "\n"


# -- HTML -----------------------------------------------------------------------------------------
CSS = """
body { font: 14px/1.45 system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; padding: 0 1em; }
h1 { font-size: 1.6em; } h2 { margin-top: 2em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 1em 0; font-variant-numeric: tabular-nums; }
th, td { padding: 3px 9px; border-bottom: 1px solid #e4e4e4; text-align: right; white-space: nowrap; }
th { background: #f3f3f3; } td.t, th.t { text-align: left; }
tr.base td { color: #555; } td.bad { color: #b00; font-weight: bold; }
.meta { color: #555; } .meta code { font-size: 0.95em; }
.plots img { max-width: 100%; margin: 0.5em 1em 0.5em 0; vertical-align: top; border: 1px solid #eee; }
.grid { display: grid; grid-template-columns: repeat(auto-fill, minmax(330px, 1fr)); gap: 1em; }
.run { border: 1px solid #ddd; padding: 0.5em; } .run h3 { margin: 0 0 0.3em; font-size: 1em; }
.run img { width: 100%; image-rendering: pixelated; display: block; margin-bottom: 0.3em; background: #000; }
.run .cap { font-size: 0.85em; color: #555; margin-bottom: 0.6em; }
"""


def _img(src: str, alt: str) -> str:
    return f'<a href="{esc(src)}"><img src="{esc(src)}" alt="{esc(alt)}"></a>'


def render_html(doc: dict) -> str:
    """``index.html``: self-contained (inline CSS, no scripts, relative image paths), every string escaped."""
    m = doc["machine"]
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             "<title>parrender decomposition comparison</title>", f"<style>{CSS}</style></head><body>",
             "<h1>parrender decomposition comparison</h1>"]
    gl = m["gl"].get("renderer", "?")
    size = "x".join(map(str, doc["size"])) if doc["size"] else "each config's own size"
    parts.append('<p class="meta">')
    parts.append(f"{esc(m['cpu_model'])}, {esc(m['cores'])} cores ({esc(m['usable_cores'])} usable), "
                 f"GL {esc(gl)}; {esc(m['platform'])}<br>")
    parts.append(f"output {esc(size)}, {esc(doc['frames'])} measured frames after {esc(doc['warmup'])} warm-up "
                 f"frames, camera: {esc(doc['camera'])}; created {esc(doc['created'])}<br>")
    parts.append(f"command: <code>{esc(' '.join(doc['command_line']))}</code><br>")
    parts.append(f"overhead = {esc(OVERHEAD_DEFINITION)}; speedup = median FPS / median FPS of "
                 f"<code>{esc(BASELINE)}</code>{' (added as the baseline)' if doc['baseline_added'] else ''}; "
                 f"image error: frame {esc(doc['picture_frame'])} against the single-context reference, a pixel "
                 f"is off when a channel differs by &ge; {ICET_THRESHOLD} (IceT; red above "
                 f"{ICET_BAD_FRACTION * 100:g}% of the pixels).<br>")
    parts.append('data: <a href="results.json">results.json</a>, <a href="summary.md">summary.md</a></p>')
    if not doc["complete"]:
        parts.append('<p class="bad"><b>Incomplete:</b> interrupted before every run finished.</p>')
    for entry in doc["models"]:
        parts.extend(_model_section(entry))
    if doc.get("trade"):
        parts.extend(_trade_section(doc["trade"]))
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def _trade_section(trade: dict) -> list[str]:
    from parrender.trade import TABLE_COLUMNS as TRADE_COLUMNS
    from parrender.trade import table_rows

    out = [f"<h2>Speed vs accuracy: {esc(trade['model']['name'])}, {esc(trade['config']['name'])}</h2>",
           '<p class="meta">Each knob changed alone from full precision (plus one combination), '
           f"{esc(trade['frames'])} frames at {esc('x'.join(map(str, trade['size'])))}; error against the "
           "full-precision single-context reference over every frame (a pixel is off when a channel differs by "
           "more than 4); speedup = median frame time of full precision through the same config / the setting's.</p>"]
    if not trade.get("complete"):
        out.append('<p class="bad"><b>Incomplete:</b> interrupted.</p>')
    out.append("<table><thead><tr>" + "".join(
        f'<th class="t">{esc(c)}</th>' if i < 2 else f"<th>{esc(c)}</th>" for i, c in enumerate(TRADE_COLUMNS)
    ) + "</tr></thead><tbody>")
    for row in table_rows(trade):
        out.append("<tr>" + "".join(f'<td class="t">{esc(c)}</td>' if i < 2 else f"<td>{esc(c)}</td>"
                                    for i, c in enumerate(row)) + "</tr>")
    out.append("</tbody></table>")
    if trade.get("plot"):
        out.append('<div class="plots">' + _img(trade["plot"], "frame time against image error per setting") + "</div>")
    return out


def _model_section(entry: dict) -> list[str]:
    mdl = entry["model"]
    out = [f"<h2>{esc(mdl['name'])}</h2>", '<p class="meta">']
    out.append(f"source <code>{esc(mdl['source'])}</code>, {mdl['triangles']:,} triangles, "
               f"{esc(mdl['leaves'])} kd-tree leaves")
    if mdl.get("content_hash"):
        out.append(f", <code>{esc(mdl['content_hash'][:23])}</code>")
    for comment in mdl.get("comments", [])[:8]:
        out.append(f"<br>comment: {esc(comment)}")
    out.append("</p>")
    out.append("<table><thead><tr>" + "".join(
        f'<th class="t">{esc(c)}</th>' if i < 4 else f"<th>{esc(c)}</th>" for i, c in enumerate(TABLE_COLUMNS)
    ) + "</tr></thead><tbody>")
    for run in entry["runs"]:
        cells = table_cells(run)
        err = run.get("image_error")
        bad = err is not None and not err["passes_icet_rule"]
        tds = []
        for i, c in enumerate(cells):
            cls = "t" if i < 4 else ("bad" if bad and i == len(cells) - 1 else "")
            tds.append(f'<td class="{cls}">{esc(c)}</td>' if cls else f"<td>{esc(c)}</td>")
        row_cls = ' class="base"' if run["config"]["name"] == BASELINE else ""
        out.append(f"<tr{row_cls}>" + "".join(tds) + "</tr>")
    out.append("</tbody></table>")
    out.append('<table><thead><tr>' + "".join(
        f'<th class="t">{esc(c)}</th>' if i == 0 else f"<th>{esc(c)}</th>" for i, c in enumerate(STAGE_COLUMNS)
    ) + "</tr></thead><tbody>")
    for run in entry["runs"]:
        cells = stage_cells(run)
        out.append("<tr>" + "".join(f'<td class="t">{esc(c)}</td>' if i == 0 else f"<td>{esc(c)}</td>"
                                    for i, c in enumerate(cells)) + "</tr>")
    out.append("</tbody></table>")
    plots = entry.get("plots", {})
    if plots:
        out.append('<div class="plots">')
        for key, alt in (("fps", "FPS per config"), ("stages", "time per stage"), ("scaling", "scaling")):
            if key in plots:
                out.append(_img(plots[key], f"{mdl['name']}: {alt}"))
        out.append("</div>")
    out.append('<div class="grid">')
    for run in entry["runs"]:
        cfg = run["config"]
        images = run.get("images", {})
        out.append('<div class="run">')
        plural = "" if cfg["workers"] == 1 else "s"
        out.append(f"<h3>{esc(cfg['name'])} <small>({esc(cfg['mode'])}, {esc(cfg['workers'])} worker{plural}, "
                   f"{esc(cfg['compositing'])})</small></h3>")
        captions = {
            "frame": f"frame {run.get('picture_frame')} as rendered",
            "demo": "decomposition: each worker's part in its own colour",
            "diff": "difference to the single-context reference (black = equal, brightest = "
                    f"{(run.get('image_error') or {}).get('diff_scale_max', ICET_THRESHOLD)})",
        }  # fmt: skip
        for key in ("frame", "demo", "diff"):
            if key in images:
                out.append(_img(images[key], f"{cfg['name']}: {captions[key]}"))
                out.append(f'<div class="cap">{esc(captions[key])}</div>')
        if not images:
            out.append('<div class="cap">no pictures (the run did not finish)</div>')
        out.append("</div>")
    out.append("</div>")
    return out


# -- writing --------------------------------------------------------------------------------------
def write_report(doc: dict, out_dir: Path) -> dict[str, Path]:
    """Draw the plots and write ``index.html``, ``results.json`` and ``summary.md``; returns their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "images").mkdir(exist_ok=True)
    make_plots(doc, out_dir)
    paths = {"html": out_dir / "index.html", "json": out_dir / "results.json", "md": out_dir / "summary.md"}
    paths["json"].write_text(json.dumps(doc, indent=1, allow_nan=False, default=json_default) + "\n")
    paths["md"].write_text(summary_markdown(doc))
    paths["html"].write_text(render_html(doc), encoding="utf-8")
    return paths


# -- command --------------------------------------------------------------------------------------
def cmd_compare(args) -> int:
    """Run the comparison the arguments describe and write the report folder."""
    from parrender.config import resolve_config

    check_frame_counts(args)
    progress = Progress()
    configs = [apply_engine_arguments(resolve_config(name), args) for name in args.config]
    settings = render_settings_from_args(args)
    camera_path = read_camera_path(args)  # a bad camera path fails before the models load
    size = args.size or (1280, 720)
    out_dir = Path(args.output)
    models = []
    try:
        for spec in args.model or [None]:
            progress.status(f"loading {spec or 'the default model'} (building the kd-tree if it is not cached)...")
            one = copy.copy(args)
            one.model = spec
            t0 = time.perf_counter()
            model = load_model_from_args(one)
            models.append((model, time.perf_counter() - t0))
    except KeyboardInterrupt:
        progress.clear()
        print("parrender: interrupted", file=sys.stderr)
        return 130
    progress.clear()
    def cameras(model):
        return camera_sequence(camera_path, args.view, args.frame, fit=(model.tree, size))

    doc = compare(models, configs, size, settings, args.frames, args.warmup, cameras, args.picture_frame,
                  out_dir, progress)
    if args.trade is not None and doc["complete"]:
        from parrender.trade import SETTINGS as TRADE_SETTINGS
        from parrender.trade import run_trade, settings_by_name

        trade_config = resolve_config(args.trade)
        chosen = settings_by_name(args.trade_setting) if args.trade_setting else list(TRADE_SETTINGS)
        doc["trade"] = run_trade(models[0][0], trade_config, size, settings, args.trade_frames, args.warmup,
                                 *cameras(models[0][0]), chosen, progress=progress)
        if not doc["trade"]["complete"]:
            doc["complete"] = False
    paths = write_report(doc, out_dir)
    for entry in doc["models"]:
        mdl = entry["model"]
        print(f"{mdl['name']}  ({mdl['triangles']:,} triangles), {size[0]}x{size[1]}, {args.frames} frames")
        print(text_table(entry["runs"]))
        print()
    print(f"wrote {paths['html']}, {paths['json'].name}, {paths['md'].name}")
    if not doc["complete"]:
        print("parrender: interrupted (report holds the finished runs)", file=sys.stderr)
        return 130
    return 0


def register_cli(subparsers) -> None:
    """Add ``compare`` to the ``parrender`` command line."""
    parser = subparsers.add_parser(
        "compare", help="benchmark configs on models and write an HTML comparison report",
        description="Benchmark every config on every model (single is added as the baseline) and write "
                    "index.html, results.json and summary.md. Give the models first, then -c CONFIG...",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=f"overhead = {OVERHEAD_DEFINITION}\nspeedup  = median FPS / median FPS of single",
    )  # fmt: skip
    add_model_arguments(parser)
    for action in parser._actions:
        # the shared model argument takes one model; compare takes any number
        if action.dest == "model":
            action.nargs = "*"
            action.default = []
            action.help = "PLY files or synth specs (default: the built-in model)"
    parser.add_argument("-c", "--config", action="extend", nargs="+", required=True, metavar="CONFIG",
                        help="configs to compare (files or shipped names); single is added as the baseline")
    add_bench_arguments(parser)
    add_camera_arguments(parser)
    parser.add_argument("--picture-frame", type=int, default=DEFAULT_PICTURE_FRAME,
                        help=f"frame shown and checked against the reference (default {DEFAULT_PICTURE_FRAME})")
    parser.add_argument("-o", "--output", type=Path, default=Path("report"), help="report folder (default report/)")
    parser.add_argument("--trade", nargs="?", const="db-2", default=None, metavar="CONFIG",
                        help="add the speed-vs-accuracy section (parrender trade) for the first model and CONFIG "
                             "(default db-2)")
    parser.add_argument("--trade-frames", type=int, default=10, help="frames per trade setting (default 10)")
    parser.add_argument("--trade-setting", action="append", default=None, metavar="NAME",
                        help="only these trade settings (repeatable; see parrender trade --help)")
    parser.set_defaults(func=cmd_compare, frames=DEFAULT_FRAMES)
