"""The report folder of a comparison: plots, ``index.html``, ``results.json`` and ``summary.md``."""

from __future__ import annotations

from pathlib import Path

from parrender.measure.compare import BalancePair, DFRRun
from parrender.measure.html import render_html
from parrender.measure.images import slug
from parrender.measure.markdown import summary_markdown
from parrender.measure.plots import (
    plot_balance_busy,
    plot_balance_split,
    plot_delivery,
    plot_dfr_scale,
    plot_fps,
    plot_scaling,
    plot_stages,
    plot_trade,
)
from parrender.measure.report_dir import REPORT_FILES, REPORT_FOLDERS, check_report_dir, make_report_dirs
from parrender.measure.run import write_json

__all__ = [
    "REPORT_FILES",
    "REPORT_FOLDERS",
    "check_report_dir",
    "make_plots",
    "make_report_dirs",
    "write_report",
]


def make_plots(doc: dict, out_dir: Path) -> None:
    """Draw every model's plots (and the trade plot) into ``out_dir/images`` and record their paths in ``doc``."""
    for mi, entry in enumerate(doc["models"]):
        runs = [r for r in entry["runs"] if r["summary"]["frames"]]
        if not runs:
            continue
        name = entry["model"]["name"]
        stem = f"m{mi}-{slug(name, 24)}"
        plots = {
            "fps": f"images/{stem}-fps.png",
            "stages": f"images/{stem}-stages.png",
            "delivery": f"images/{stem}-delivery.png",
        }
        plot_fps(out_dir / plots["fps"], name, runs)
        plot_delivery(out_dir / plots["delivery"], name, runs)
        plot_stages(out_dir / plots["stages"], name, runs)
        scaling = f"images/{stem}-scaling.png"
        if plot_scaling(out_dir / scaling, name, runs):
            plots["scaling"] = scaling
        dfr = [DFRRun.from_json(d) for d in entry.get("dfr_runs", [])]
        if dfr:
            plots["dfr"] = f"images/{stem}-dfr.png"
            plot_dfr_scale(out_dir / plots["dfr"], name, dfr)
        entry["plots"] = plots
        for pi, data in enumerate(entry["balance_pairs"]):
            pair = BalancePair.from_json(data)
            pair_stem = f"{stem}-p{pi}-{slug(pair.config, 24)}"
            data["plots"] = {"split": f"images/{pair_stem}-split.png", "busy": f"images/{pair_stem}-busy.png"}
            plot_balance_split(out_dir / data["plots"]["split"], name, pair)
            plot_balance_busy(out_dir / data["plots"]["busy"], name, pair)
    trade = doc.get("trade")
    if trade and any("error" in t for t in trade["settings"]):
        trade["plot"] = "images/trade.png"
        plot_trade(out_dir / trade["plot"], trade)


def write_report(doc: dict, out_dir: Path) -> dict[str, Path]:
    """Draw the plots and write ``index.html``, ``results.json`` and ``summary.md``; returns their paths."""
    from parrender import fileio

    make_report_dirs(out_dir)
    make_plots(doc, out_dir)
    paths = {"html": out_dir / "index.html", "json": out_dir / "results.json", "md": out_dir / "summary.md"}
    write_json(paths["json"], doc)
    fileio.write_text(paths["md"], summary_markdown(doc))
    fileio.write_text(paths["html"], render_html(doc))
    return paths
