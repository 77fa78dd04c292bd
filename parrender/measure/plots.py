"""The plots of a comparison and of a trade study (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from parrender.measure.compare import BASELINE, PAIR_SIDES, BalancePair, DFRRun
from parrender.measure.summary import STAGE_LABELS, STAGES

STAGE_COLORS = {
    "cull": "#8c6bb1", "draw": "#2c7fb8", "readback": "#41b6c4", "sync": "#fdae61",
    "composite": "#d7191c", "assemble": "#f768a1", "upscale": "#a6d96a", "other": "#bdbdbd",
}  # fmt: skip


def mpl_text(text: str) -> str:
    """``text`` safe for a matplotlib label: '$' would switch to mathtext, which may fail on arbitrary names."""
    return str(text).replace("$", r"\$")


def save_figure(fig, path: Path) -> None:
    """Write ``fig`` to ``path`` through the one output writer (rendered in memory, then replaced
    atomically: ``fileio.write_figure``)."""
    from parrender import fileio

    fileio.write_figure(path, fig)


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_fps(path: Path, model_name: str, runs: list[dict]) -> None:
    """Horizontal bars of the median FPS of each config."""
    plt = pyplot()
    names = [mpl_text(r["config"]["name"]) for r in runs]
    fps, low, high = [], [], []
    for r in runs:
        est = (r.get("statistics") or {}).get("fps") or {}
        value = est.get("value", r["fps_median"]) or 0.0
        interval = est.get("interval")
        fps.append(value)
        low.append(value - interval["low"] if interval else 0.0)
        high.append(interval["high"] - value if interval else 0.0)
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(runs) + 1.2), dpi=100)
    bars = ax.barh(
        names, fps, color=["#7f7f7f" if r["config"]["name"] == BASELINE else "#2c7fb8" for r in runs],
        xerr=[low, high], error_kw={"ecolor": "black", "capsize": 3, "lw": 1},
    )  # fmt: skip
    ax.invert_yaxis()
    ax.bar_label(bars, labels=[f"{v:.1f}" for v in fps], padding=3, fontsize=8)
    over = next((((r.get("statistics") or {}).get("fps") or {}).get("interval") or {} for r in runs), {}).get(
        "over"
    )
    ax.set_xlabel("frames per second (median)" + (f"; bars: 95% interval over {over}" if over else ""))
    ax.set_title(mpl_text(f"{model_name}: frame rate"), fontsize=10)
    ax.margins(x=0.15)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def plot_delivery(path: Path, model_name: str, runs: list[dict]) -> None:
    """Throughput against latency, one point per config: time-multiplexing buys the first with the second
    (one frame in flight sits on the curve throughput = 1000 / latency, drawn dashed)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=100)
    latency = np.array([r.get("latency_ms") or 0.0 for r in runs], dtype=np.float64)
    fps = np.array([r.get("throughput_fps") or 0.0 for r in runs], dtype=np.float64)
    for r, x, y in zip(runs, latency, fps):
        base = r["config"]["name"] == BASELINE
        ax.scatter([x], [y], color="#7f7f7f" if base else "#2c7fb8", zorder=3)
        ax.annotate(
            mpl_text(r["config"]["name"]), (x, y), textcoords="offset points", xytext=(5, 4), fontsize=8
        )
    if latency.max(initial=0.0) > 0:
        xs = np.linspace(max(latency[latency > 0].min() * 0.7, 1e-3), latency.max() * 1.3, 100)
        ax.plot(xs, 1000.0 / xs, "--", color="#bdbdbd", lw=1, label="one frame in flight (1000 / latency)")
        ax.legend(fontsize=8, loc="upper right")
    ax.set_xlabel("latency, ms (median, submit to image)")
    ax.set_ylabel("throughput, frames per second delivered")
    ax.set_title(mpl_text(f"{model_name}: throughput and latency"), fontsize=10)
    ax.set_ylim(bottom=0)
    ax.set_xlim(left=0)
    ax.margins(x=0.2, y=0.2)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def plot_stages(path: Path, model_name: str, runs: list[dict]) -> None:
    """Stacked bars of the median time per stage; 'other' is the rest of the median frame."""
    plt = pyplot()
    names = [mpl_text(r["config"]["name"]) for r in runs]
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(runs) + 2.0), dpi=100)
    left = np.zeros(len(runs))
    for key in STAGES + ("other",):
        if key == "other":
            values = np.array(
                [max(0.0, (r["summary"]["frame_ms"]["median"] or 0.0) - used) for r, used in zip(runs, left)]
            )
        else:
            values = np.array([r["summary"]["stages_ms"][key]["median"] or 0.0 for r in runs])
        ax.barh(names, values, left=left, color=STAGE_COLORS[key], label=STAGE_LABELS.get(key, key))
        left += values
    ax.invert_yaxis()
    ax.set_xlabel("milliseconds (median per stage; worker stages: slowest worker)")
    ax.set_title(mpl_text(f"{model_name}: where the frame time goes"), fontsize=10)
    ax.legend(fontsize=7, ncol=7, loc="upper center", bbox_to_anchor=(0.5, -0.22), frameon=False)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def plot_scaling(path: Path, model_name: str, runs: list[dict]) -> bool:
    """Workers vs FPS, one line per mode, starting at the baseline; False (no file) with one worker count."""
    counts = {r["config"]["workers"] for r in runs if r["fps_median"]}
    if len(counts) < 2:
        return False
    plt = pyplot()
    base = next((r for r in runs if r["config"]["name"] == BASELINE and r["fps_median"]), None)
    by_mode: dict[str, list[tuple[int, float]]] = {}
    for r in runs:
        if r is base or not r["fps_median"]:
            continue
        by_mode.setdefault(r["config"]["mode"], []).append((r["config"]["workers"], r["fps_median"]))
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    top = max(counts)
    if base:
        ax.plot(
            [1, top],
            [base["fps_median"], base["fps_median"] * top],
            "--",
            color="#bdbdbd",
            label="linear from single",
        )
    for mode, points in sorted(by_mode.items()):
        points = sorted(points)
        if base:
            points = [(1, base["fps_median"])] + points
        xs, ys = zip(*points)
        ax.plot(xs, ys, "o-", label=mpl_text(mode))
    ax.set_xlabel("workers")
    ax.set_ylabel("frames per second (median frame)")
    ax.set_xticks(sorted(counts | {1}))
    ax.set_title(mpl_text(f"{model_name}: scaling"), fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return True


SPLIT_LABELS = {
    "x": "first cut, x (pixels)",
    "y": "first cut, y (pixels)",
    "db": "first range end (of [0, 1))",
}
"""The split plot's axis label, by the pair's ``axis``."""
SIDE_STYLES = {
    "static": {"color": "#7f7f7f", "linestyle": "--"},
    "balanced": {"color": "#2c7fb8", "linestyle": "-"},
}
"""How each side of a balance pair is drawn in its split plot."""


def plot_balance_split(path: Path, model_name: str, pair: BalancePair) -> None:
    """The split position over the frames, static and balanced on one axis."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=100)
    for side in PAIR_SIDES:
        split = getattr(pair, side).split
        ax.plot(np.arange(len(split)), split, marker=".", label=side, **SIDE_STYLES[side])
    ax.set_xlabel("measured frame")
    ax.set_ylabel(SPLIT_LABELS[pair.axis])
    ax.set_title(mpl_text(f"{model_name}, {pair.config}: split position"), fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def plot_balance_busy(path: Path, model_name: str, pair: BalancePair) -> None:
    """Each worker's busy time over the frames: static and balanced side by side, one y scale."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(PAIR_SIDES), figsize=(9, 3.6), dpi=100, sharey=True, squeeze=False)
    cmap = plt.get_cmap("tab10")
    for ax, side in zip(axes[0], PAIR_SIDES):
        for task, busy in enumerate(getattr(pair, side).busy_ms):
            ax.plot(np.arange(len(busy)), busy, marker=".", color=cmap(task % 10), label=f"task {task}")
        ax.set_title(side, fontsize=9)
        ax.set_xlabel("measured frame")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("busy ms (draw start to readback end)")
    axes[0][-1].legend(fontsize=7)
    fig.suptitle(mpl_text(f"{model_name}, {pair.config}: worker busy time"), fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def plot_dfr_scale(path: Path, model_name: str, runs: list[DFRRun]) -> None:
    """The resolution scale DFR chose over the frames, one line per run (its target in the legend)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=100)
    for run in runs:
        ax.plot(
            np.arange(len(run.scale)),
            run.scale,
            marker=".",
            label=mpl_text(f"{run.run} (target {run.target_fps:g} FPS)"),
        )
    ax.set_xlabel("measured frame")
    ax.set_ylabel("resolution scale (1 = full size)")
    ax.set_ylim(0.0, 1.05)
    ax.set_title(mpl_text(f"{model_name}: DFR resolution scale"), fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def _frame_ms_error(entry: dict) -> tuple[float, float]:
    """A trade setting's frame time interval as (below, above) its median (0, 0: none)."""
    est = (entry.get("statistics") or {}).get("frame_ms") or {}
    interval = est.get("interval")
    if not interval:
        return 0.0, 0.0
    value = entry["frame_ms_median"]
    return max(0.0, value - interval["low"]), max(0.0, interval["high"] - value)


def _annotate_apart(ax, points: list[tuple[float, float, str]]) -> None:
    """Label each point, moving a label down a line when it would overlap one already placed
    (points on top of each other, such as "defaults" and "full precision", get stacked labels)."""
    fig = ax.figure
    fig.canvas.draw()
    placed = []
    for x, y, text in sorted(points, key=lambda p: (-p[1], p[0])):
        offset = 3
        for _ in range(12):
            label = ax.annotate(
                mpl_text(text), (x, y), textcoords="offset points", xytext=(4, offset), fontsize=7
            )
            box = label.get_window_extent(fig.canvas.get_renderer())
            if not any(box.overlaps(other) for other in placed):
                placed.append(box)
                break
            label.remove()
            offset -= 9
        else:
            placed.append(box)
            ax.annotate(mpl_text(text), (x, y), textcoords="offset points", xytext=(4, offset), fontsize=7)


def plot_trade(path: Path, doc: dict) -> None:
    """Frame time against PSNR versus the ground truth, one colour per knob; the Pareto front joined
    by a line, the recommended setting (if any) ringed."""
    import math

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4.8), dpi=100)
    measured = [s for s in doc["settings"] if "error" in s and s.get("error_truth")]
    finite = [s["error_truth"]["psnr"] for s in measured if s["error_truth"]["psnr"] is not None]
    # identical to the ground truth (no trade setting is): drawn just right of the best finite PSNR
    cap = (max(finite) if finite else 60.0) + 3.0

    def x_of(s):
        psnr = s["error_truth"]["psnr"]
        return cap if psnr is None else psnr

    labels = sorted({s["knob"] for s in measured})
    cmap = plt.get_cmap("tab20")
    for k, label in enumerate(labels):
        pts = [s for s in measured if s["knob"] == label]
        xs, ys = [x_of(s) for s in pts], [s["frame_ms_median"] for s in pts]
        err = [_frame_ms_error(s) for s in pts]
        ax.errorbar(xs, ys, yerr=np.array(err).T, fmt="o", color=cmap(k % 20), label=mpl_text(label),
                    capsize=3, lw=1, zorder=3)  # fmt: skip
    _annotate_apart(ax, [(x_of(s), s["frame_ms_median"], s["name"]) for s in measured])
    front = sorted((s for s in measured if s.get("pareto")), key=lambda s: s["frame_ms_median"])
    if front:
        ax.plot(
            [x_of(s) for s in front],
            [s["frame_ms_median"] for s in front],
            color="black",
            lw=1,
            ls="--",
            zorder=2,
            label="Pareto front",
        )
    rec = doc.get("recommendation")
    chosen = [s for s in measured if rec and s["name"] == rec["name"]]
    if chosen:
        ax.scatter(
            [x_of(chosen[0])],
            [chosen[0]["frame_ms_median"]],
            s=200,
            facecolors="none",
            edgecolors="red",
            lw=1.5,
            zorder=4,
            label=mpl_text(f"recommended ({rec['criterion']})"),
        )
    if rec and rec.get("target_ms") is not None:
        ax.axhline(rec["target_ms"], color="red", lw=0.8, ls=":", zorder=1,
                   label=f"--target-ms {rec['target_ms']:g}")  # fmt: skip
    if rec and rec.get("min_psnr") is not None and math.isfinite(rec["min_psnr"]):
        ax.axvline(rec["min_psnr"], color="red", lw=0.8, ls=":", zorder=1,
                   label=f"--min-psnr {rec['min_psnr']:g} dB")  # fmt: skip
    truth = (doc.get("ground_truth") or {}).get("samples", "?")
    ax.set_xlabel(f"PSNR against the {truth}-sample ground truth (dB; higher is more accurate)")
    ax.set_yscale("log")  # aa N costs N frames: a linear axis squeezes every other setting into a line
    # plain numbers on the log axis (matplotlib's default reads "6x10^1")
    from matplotlib.ticker import FuncFormatter, LogLocator

    plain_ms = FuncFormatter(lambda v, _pos: f"{v:g}")
    ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(plain_ms)
    ax.yaxis.set_minor_formatter(FuncFormatter(lambda v, _pos: ""))
    ax.set_ylabel("frame time, median (ms, log; bars: 95% interval)")
    ax.set_title(
        mpl_text(
            f"{doc['model']['name']}, {doc['config']['name']}, "
            f"{doc['size'][0]}x{doc['size'][1]}: time vs error"
        )
    )
    ax.grid(True, alpha=0.3, zorder=0)
    ax.legend(fontsize=6, loc="best")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
