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
from parrender.measure.run import write_json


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


REPORT_FILES = ("index.html", "results.json", "summary.md")
"""The files a report folder holds at its top (``fileio.check_output_dir`` checks them before a run)."""
REPORT_FOLDERS = ("images",)
"""The folders inside a report folder."""


def check_report_dir(out_dir: Path, what: str = "-o") -> None:
    """Refuse, before any run, a report folder whose own entries could not be written (one line)."""
    from parrender import fileio

    fileio.check_output_dir(out_dir, files=REPORT_FILES, folders=REPORT_FOLDERS, what=what)


def make_report_dirs(out_dir: Path) -> Path:
    """Create ``out_dir`` and ``out_dir/images`` (checked first; one-line errors); returns the images folder."""
    from parrender import fileio

    check_report_dir(out_dir)
    fileio.make_output_dir(out_dir)
    return fileio.make_output_dir(out_dir / "images")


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
