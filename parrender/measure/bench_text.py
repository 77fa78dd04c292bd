"""What a benchmark run prints and writes besides its JSON: the text report and the per-frame CSV."""

from __future__ import annotations

import csv
import io

from parrender.measure.benchmark import BenchResult
from parrender.measure.summary import (
    STAGE_LABELS,
    STAGES,
    WORKER_COLUMNS,
    WORKER_STAGES,
    eqply_line,
    level_table,
    stage_series,
    stats_ms,
)

CSV_COLUMNS = (
    "frame", "config", "mode", "workers", "width", "height", "total_ms", "wall_ms", "interval_ms", "phase", "send_ms", "cull_ms",
    "draw_ms", "readback_ms", "render_wait_ms", "sync_ms", "composite_ms", "assemble_ms", "upscale_ms", "triangles",
    "roi_pixels",
)  # fmt: skip
LABEL_W = 27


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
    lines = []
    if result.verdict:
        lines += [f"verdict: {result.verdict['text']}", ""]
    lines += [eqply_line(s), ""]
    where = f"{cfg['workers']} worker{'' if cfg['workers'] == 1 else 's'}" if result.engine else "no engine"
    balance = cfg.get("balance") or {}
    balanced = ""
    if balance.get("mode", "none") != "none":
        balanced = f", balance {balance['mode']}{' (frozen after warm-up)' if balance.get('frozen') else ''}"
    lines.append(
        f"config     {cfg['name']}  ({cfg['mode']}, {where}, compositing {cfg['compositing']}{balanced})"
    )
    lines.append(f"model      {mdl['name']}  ({mdl['triangles']:,} triangles, {mdl['leaves']} leaves)")
    lines.append(
        f"output     {result.size[0]}x{result.size[1]}, {result.settings.get('shading')} shading, "
        f"camera {result.camera}"
    )
    renderer = result.gl.get("renderer", "?")
    lines.append(f"GL         {renderer}")
    hit = "cache hit" if mdl.get("cache_hit") else "built"
    lines.append(
        f"model load {mdl['load_s']:.2f} s ({hit})    "
        f"{'engine start-up' if result.engine else 'context'} {result.startup_s:.2f} s    "
        f"warm-up {result.warmup} frames"
        + (f"    worker restarts {result.restarts}" if result.engine else "")
    )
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
    lines.extend(delivery_lines(s, result.frames_in_flight))
    if overhead is not None:
        lines.append(
            f"{'overhead':<{LABEL_W}}{overhead * 100:>10.1f}%   (time outside the slowest worker's draw)"
        )
    if s["imbalance_median"] is not None:
        lines.append(
            f"{'imbalance (median)':<{LABEL_W}}{s['imbalance_median']:>11.3f}   (max / min worker busy)"
        )
    if s["idle_share_median"] is not None:
        lines.append(
            f"{'idle share (median)':<{LABEL_W}}{s['idle_share_median'] * 100:>10.1f}%   "
            "(worker time spent waiting for the slowest)"
        )
    scales = [rec.timings.scale for rec in result.frames if getattr(rec.timings, "scale", None) is not None]
    if "target_fps" in balance or (scales and min(scales) < 1.0):
        # DFR moves the scale every frame; a fixed resolution_scale shows as one value
        dfr = f"DFR toward {balance['target_fps']:g} FPS, " if "target_fps" in balance else ""
        lines.append(
            f"{'resolution scale (median)':<{LABEL_W}}{s['scale_median']:>11.3f}   "
            f"({dfr}min {min(scales):.3f}, max {max(scales):.3f})"
        )
    if result.ping_s:
        ping = stats_ms(result.ping_s)
        lines.append(
            f"{'ping (all workers)':<{LABEL_W}}{_ms(ping['median']):>11}{_ms(ping['p95']):>10}"
            f"   (bare message round trip, {len(result.ping_s)} rounds)"
        )
    lines.append("")
    tasks = cfg.get("tasks") or []
    task_label = "task"
    last_shares = result.frames[-1].timings.shares if balanced else []
    if len(last_shares) == len(tasks):
        # balanced shares move: show where the last measured frame had them
        tasks = [{**task, **share} for task, share in zip(tasks, last_shares)]
        task_label = "task (last frame)"
    header = f"{'worker':<8}{task_label:<30}{'triangles':>11}" + "".join(f"{c:>17}" for c in WORKER_COLUMNS)
    lines.append(header)
    lines.append(f"{'':<49}" + "".join(f"{'median / p95':>17}" for _ in WORKER_COLUMNS))
    for w in s["workers"]:
        task = _task_text(tasks[w["index"]]) if w["index"] < len(tasks) else "whole frame, in-process"
        tris = "-" if w["triangles_median"] is None else f"{w['triangles_median']:,.0f}"
        cells = "".join(f"{_ms(w[c]['median']) + ' / ' + _ms(w[c]['p95']):>17}" for c in WORKER_COLUMNS)
        lines.append(f"{w['index']:<8}{task[:29]:<30}{tris:>11}{cells}")
    if s.get("uploads"):
        lines.append("")
        lines.extend(upload_lines(s["uploads"]))
    lines.extend(detail_lines(result.settings.get("lod_error") or 0.0, s.get("levels")))
    lines.extend(rounds_lines(result))
    if not result.complete:
        lines.append("")
        requested = result.frames_requested * max(1, result.rounds_requested)
        lines.append(f"incomplete: {len(result.frames)} of {requested} frames measured")
    return "\n".join(lines)


def detail_lines(lod_error: float, levels: dict | None) -> list[str]:
    """The detail table (``summary.level_table``): what the measured frames drew per tree depth, per
    worker and for all; only under the detail cut (``lod_error`` > 0: at 0 every item is a leaf)."""
    header, rows = level_table(levels)
    if lod_error <= 0 or not rows:
        return []
    widths = [max(len(r[c]) for r in [header, *rows]) for c in range(len(header))]
    lines = [
        "",
        (
            f"detail     lod_error {lod_error:g} px: nodes / triangles drawn per tree depth (0 = the root, "
            "coarsest), medians over the measured frames"
        ),
    ]
    for row in [header, *rows]:
        cells = [f"{row[0]:<{max(widths[0], 6)}}"] + [f"{c:>{w + 3}}" for c, w in zip(row[1:], widths[1:])]
        lines.append("".join(cells).rstrip())
    return lines


def rounds_lines(result: BenchResult) -> list[str]:
    """The repeated rounds (each in a fresh engine), the interval's basis and the machine's noise."""
    return judged_lines(
        result.statistics, len(result.rounds or [0]), "engine" if result.engine else "context",
        result.noise, result.baseline,
    )  # fmt: skip


def judged_lines(statistics, rounds: int, fresh: str, noise, baseline) -> list[str]:
    """The lines of a judged run (``benchmark.Assessment``'s data; on one machine or across MPI
    ranks): its ``rounds``, each in a fresh ``fresh`` (``engine``, ``context``, ...), their FPS and
    the interval's basis, the spread, the machine's load and the baseline check."""
    lines = []
    st = statistics
    if st and st.get("fps"):
        fps = st["fps"]
        interval = fps.get("interval")
        lines.append("")
        per_round = [f"{1000.0 / m:.2f}" if m else "-" for m in st["round_frame_ms"]]
        lines.append(
            f"{'rounds':<{LABEL_W}}{rounds:>11}   (each in a fresh {fresh}; FPS per round: {', '.join(per_round)})"
        )
        if interval:
            lines.append(
                f"{'FPS, 95% CI':<{LABEL_W}}{interval['low']:>11.2f}{interval['high']:>10.2f}   "
                f"(bootstrap of the median over {interval['n']} {interval['over']})"
            )
        if st.get("spread") is not None:
            what = "rounds' range" if st["spread_over"] == "rounds" else "frames' interquartile range"
            lines.append(f"{'spread':<{LABEL_W}}{st['spread'] * 100:>10.1f}%   ({what} / median)")
    nz = noise
    if nz:
        load = [x for x in (nz.get("load_before"), nz.get("load_after")) if x]
        if load:
            lines.append(
                f"{'load average':<{LABEL_W}}{load[0][0]:>11.2f}{load[-1][0]:>10.2f}   (before / after, "
                f"{nz['cores']} usable cores{'; busy' if nz['busy'] else ''})"
            )
    if baseline:
        lines.append(f"{'baseline':<{LABEL_W}}   {baseline['text']}")
    return lines


def upload_lines(uploads: list[dict]) -> list[str]:
    """The workers' leaf uploads (``benchmark.upload_summary``): at start-up, and re-uploads during the
    measured frames (a DB worker whose balanced range grew past the leaves it held)."""
    mb = 2.0**20
    lines = [
        (
            f"{'worker':<8}{'leaves held':>13}{'start-up upload':>17}{'GPU MB held':>13}{'resident MB':>13}"
            f"{'re-uploads':>12}{'re-upload ms':>14}{'re-upload MB':>14}{'max resident MB':>17}"
        )
    ]
    for u in uploads:
        held = u["leaf_range"]
        held = f"[{held[0]}, {held[1]})" if len(held) == 2 else "-"
        start = "-" if u["startup_upload_s"] is None else f"{u['startup_upload_s'] * 1000:.1f} ms"
        gpu = "-" if u["gpu_bytes_last"] is None else f"{u['gpu_bytes_last'] / mb:.1f}"
        resident = "-" if not u["startup_resident_bytes"] else f"{u['startup_resident_bytes'] / mb:.0f}"
        lines.append(
            f"{u['index']:<8}{held:>13}{start:>17}{gpu:>13}{resident:>13}{u['reuploads']:>12}"
            f"{u['reupload_s'] * 1000:>14.1f}{u['reupload_bytes'] / mb:>14.1f}"
            f"{(u['resident_bytes_max'] or 0) / mb:>17.0f}"
        )
    return lines


def delivery_lines(s: dict, in_flight: int) -> list[str]:
    """Throughput, latency and the intervals' jitter (``summary.delivery_summary``) as report lines."""
    lines = []
    if s.get("throughput_fps"):
        lines.append(
            f"{'throughput (FPS)':<{LABEL_W}}{s['throughput_fps']:>11.2f}   "
            f"(frames delivered per second, {in_flight} in flight)"
        )
    latency = s.get("latency_ms") or {}
    if latency.get("median") is not None:
        lines.append(
            f"{'latency':<{LABEL_W}}{_ms(latency['median']):>11}{_ms(latency['p95']):>10}   (submit to image)"
        )
    if in_flight > 1 and s.get("jitter_ms") is not None:
        interval = s["interval_ms"]
        lines.append(
            f"{'interval':<{LABEL_W}}{_ms(interval['median']):>11}{_ms(interval['p95']):>10}   "
            f"(between deliveries; jitter {s['jitter_ms']:.2f} ms std dev)"
        )
    return lines


def csv_rows(result: BenchResult) -> list[dict]:
    """One row a frame, IceT SimpleTiming-style: run identity columns then per-stage milliseconds."""
    series = stage_series(result.frames)
    cfg = result.config
    rows = []
    for i, rec in enumerate(result.frames):
        workers = rec.workers()
        row = {
            "frame": rec.frame,
            "config": cfg["name"],
            "mode": cfg["mode"],
            "workers": cfg["workers"],
            "width": result.size[0],
            "height": result.size[1],
        }
        for key in ("total", "send", "render_wait") + STAGES:
            row[f"{key}_ms"] = f"{series[key][i] * 1000:.4f}"
        row["wall_ms"] = f"{series['frame'][i] * 1000:.4f}"
        row["interval_ms"] = f"{rec.delivered_every * 1000:.4f}"
        row["phase"] = "" if getattr(rec.timings, "phase", None) is None else rec.timings.phase
        row["triangles"] = sum(int(w.triangles) for w in workers)
        row["roi_pixels"] = sum(int(w.roi_pixels) for w in workers)
        rows.append(row)
    return rows


def write_csv(path, result: BenchResult) -> None:
    """Write one CSV row per measured frame, with a header (columns: ``CSV_COLUMNS``)."""
    from parrender import fileio

    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=CSV_COLUMNS)
    writer.writeheader()
    writer.writerows(csv_rows(result))
    fileio.write_text(path, text.getvalue())
