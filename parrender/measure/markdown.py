"""``summary.md`` of a comparison: the machine, the settings, one table per model and the trade table."""

from __future__ import annotations

import html

from parrender.measure.compare import DFR_COLUMNS, BalancePair, DFRRun
from parrender.measure.quality import OFF_THRESHOLD
from parrender.measure.summary import LEVELS_DEFINITION, OVERHEAD_DEFINITION, level_table
from parrender.measure.tables import (
    BALANCE_COLUMNS,
    COMPARE_COLUMNS,
    STAGE_COLUMNS,
    balance_cells,
    compare_cells,
    stage_cells,
    trade_markdown_table,
)


def _md(text: str) -> str:
    # angle brackets and ampersands escaped (Markdown renders raw HTML); quotes are harmless there
    return html.escape(str(text), quote=False).replace("|", "\\|")


def _md_alt(text: str) -> str:
    # an image's alt text: brackets escaped too, so a name cannot close it early
    return _md(text).replace("[", "\\[").replace("]", "\\]")


def _balance_markdown(model_name: str, pairs: list[BalancePair]) -> list[str]:
    out = ["", "Static vs balanced (ratio = balanced / static):", ""]
    out.append("| " + " | ".join(BALANCE_COLUMNS) + " |")
    out.append("|---|" + "---:|" * (len(BALANCE_COLUMNS) - 1))
    for pair in pairs:
        out.append("| " + " | ".join(_md(c) for c in balance_cells(pair)) + " |")
    for pair in pairs:
        if pair.plots:
            out.append("")
            out += [
                f"![{_md_alt(f'{model_name}, {pair.config}: {what}')}]({_md(pair.plots[key])})"
                for key, what in (("split", "split position"), ("busy", "worker busy time"))
            ]
    return out


def _dfr_markdown(model_name: str, runs: list[DFRRun], plot: str | None) -> list[str]:
    out = [
        "",
        (
            "Dynamic frame resolution (scale per frame; the picture frame's error against the full-resolution "
            "reference):"
        ),
        "",
    ]
    out.append("| " + " | ".join(DFR_COLUMNS) + " |")
    out.append("|---|" + "---:|" * (len(DFR_COLUMNS) - 1))
    for run in runs:
        out.append("| " + " | ".join(_md(c) for c in run.cells()) + " |")
    if plot:
        out += ["", f"![{_md_alt(f'{model_name}: DFR resolution scale')}]({_md(plot)})"]
    return out


def _levels_markdown(model_name: str, runs: list[dict]) -> list[str]:
    """Under the detail cut (``lod_error`` > 0): per run, what it drew per tree depth and its
    level-coloured picture."""
    from parrender.render.levels import hex_color, level_color

    shown = [r for r in runs if (r.get("settings") or {}).get("lod_error")]
    if not shown:
        return []
    out = ["", f"Detail cut: {_md(LEVELS_DEFINITION)}."]
    for run in shown:
        header, rows = level_table((run.get("summary") or {}).get("levels"))
        name = run["config"]["name"]
        if not rows:
            continue
        out += ["", f"{_md(name)} (lod_error {run['settings']['lod_error']:g} px):", ""]
        out.append("| colour | " + " | ".join(_md(c) for c in header) + " |")
        out.append("|---|---|" + "---:|" * (len(header) - 1))
        for row in rows:
            colour = hex_color(level_color(int(row[0]))) if row[0].isdigit() else ""
            out.append(f"| {colour} | " + " | ".join(_md(c) for c in row) + " |")
        picture = (run.get("images") or {}).get("levels")
        if picture:
            out += [
                "",
                f"![{_md_alt(f'{model_name}, {name}: each drawn node in its depth colour')}]({_md(picture)})",
            ]
    return out


def study_lines(doc: dict) -> list[str]:
    """The rounds, the intervals' basis and the machine's noise of a comparison, as plain lines."""
    rounds = doc.get("rounds", 1)
    lines = [
        f"{rounds} round(s), every config once a round in a rotating order, each in a fresh engine; "
        + (
            "intervals: 95% bootstrap over the rounds (speedups: over the per-round ratios)"
            if rounds > 1
            else "intervals: 95% bootstrap over the frames of the one round (they share the machine's "
            "state: read them as a lower bound of the noise)"
        )
    ]
    lines.append(
        "speedup: x single with its 95% interval in brackets; ~ marks an interval that contains 1 (within noise)"
    )
    nz = doc.get("noise")
    if nz:
        load = [x[0] for x in (nz.get("load_before"), nz.get("load_after")) if x]
        text = (
            "load average " + " / ".join(f"{x:.2f}" for x in load) + f" (before / after, {nz['cores']} cores)"
        )
        if nz.get("busy"):
            text += "; **busy machine**: " + "; ".join(nz["reasons"])
        lines.append(text)
    return lines


def summary_markdown(doc: dict) -> str:
    """``summary.md``: the machine, the settings and one table per model."""
    m = doc["machine"]
    out = ["# parrender decomposition comparison", ""]
    for entry in doc["models"]:
        if entry.get("verdict"):
            out.append(f"**{_md(entry['model']['name'])}**: {_md(entry['verdict']['text'])}")
            out.append("")
    out += [f"- {_md(line)}" for line in study_lines(doc)]
    out.append(
        f"- machine: {_md(m['cpu_model'])}, {m['cores']} cores, GL {_md(m['gl'].get('renderer', '?'))}"
    )
    out.append(
        f"- size {_md('x'.join(map(str, doc['size'] or ['config'])))}, {doc['frames']} frames "
        f"{'a round ' if doc.get('rounds', 1) > 1 else ''}(+{doc['warmup']} warm-up), camera: {_md(doc['camera'])}; created {_md(doc['created'])}"
    )
    out.append(f"- overhead = {_md(OVERHEAD_DEFINITION)}")
    out.append(
        f"- image error: against the single-context reference of frame {doc['picture_frame']} of the camera "
        f"path (the measured frames are 0-{doc['frames'] - 1}); "
        f"a pixel is off when a channel differs by >= {OFF_THRESHOLD}"
    )
    if not doc["complete"]:
        why = f"a worker failed ({doc['failure']})" if doc.get("failure") else "interrupted"
        out.append(f"- **incomplete**: {_md(why)} before every run finished; the finished runs are kept")
    for entry in doc["models"]:
        mdl = entry["model"]
        out += ["", f"## {_md(mdl['name'])}", "", f"{_md(mdl['source'])}, {mdl['triangles']:,} triangles", ""]
        out.append("| " + " | ".join(COMPARE_COLUMNS) + " |")
        out.append("|" + "|".join("---" if i < 4 else "---:" for i in range(len(COMPARE_COLUMNS))) + "|")
        for run in entry["runs"]:
            out.append("| " + " | ".join(_md(c) for c in compare_cells(run)) + " |")
        out += [
            "",
            (
                "Throughput: frames delivered per second; latency: median ms from a frame's submit to its "
                "image (one frame in flight: its frame time; dplex keeps several in flight)."
            ),
            "",
        ]
        if entry.get("plots", {}).get("delivery"):
            out += [
                f"![{_md_alt(mdl['name'] + ': throughput and latency')}]({_md(entry['plots']['delivery'])})",
                "",
            ]
        out += ["", "Median per stage (worker stages: the slowest worker):", ""]
        out.append("| " + " | ".join(STAGE_COLUMNS) + " |")
        out.append("|---|" + "---:|" * (len(STAGE_COLUMNS) - 1))
        for run in entry["runs"]:
            out.append("| " + " | ".join(_md(c) for c in stage_cells(run)) + " |")
        out += _levels_markdown(mdl["name"], entry["runs"])
        if entry["balance_pairs"]:
            out += _balance_markdown(mdl["name"], [BalancePair.from_json(p) for p in entry["balance_pairs"]])
        if entry.get("dfr_runs"):
            out += _dfr_markdown(
                mdl["name"],
                [DFRRun.from_json(d) for d in entry["dfr_runs"]],
                entry.get("plots", {}).get("dfr"),
            )
    trade = doc.get("trade")
    if trade:
        out += [
            "",
            f"## Speed vs accuracy: {_md(trade['model']['name'])}, {_md(trade['config']['name'])}",
            "",
            (
                "Each knob changed alone from full precision; error against the full-precision single-context "
                "reference over every frame; speedup against full precision through the same config."
            ),
            "",
        ]
        out.append(trade_markdown_table(trade))
    return "\n".join(out) + "\n"
