"""``index.html`` of a comparison: self-contained (inline CSS, no script, no network), every string escaped.

Images are files next to it (relative links); every string that comes from a file (model names,
PLY comments, config names and paths) goes through ``esc``.
"""

from __future__ import annotations

import html

from parrender.measure.compare import BASELINE, DFR_COLUMNS, BalancePair, DFRRun
from parrender.measure.quality import ICET_BAD_FRACTION, OFF_THRESHOLD
from parrender.measure.summary import (
    IDLE_DEFINITION,
    IMBALANCE_DEFINITION,
    LEVELS_DEFINITION,
    OVERHEAD_DEFINITION,
    level_table,
)
from parrender.measure.tables import (
    BALANCE_COLUMNS,
    COMPARE_COLUMNS,
    STAGE_COLUMNS,
    TRADE_COLUMNS,
    balance_cells,
    compare_cells,
    stage_cells,
    trade_rows,
)


def esc(value) -> str:
    """HTML-escape any value (quotes included, so it is safe in attributes too)."""
    return html.escape(str(value), quote=True)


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
.run table { font-size: 0.85em; margin: 0.3em 0; } .swatch { display: inline-block; width: 0.9em; height: 0.9em; vertical-align: middle; }
.verdict { font-size: 1.1em; background: #f6f8ff; border-left: 4px solid #46c; padding: 0.5em 0.8em; }
"""


def _img(src: str, alt: str) -> str:
    return f'<a href="{esc(src)}"><img src="{esc(src)}" alt="{esc(alt)}"></a>'


def render_html(doc: dict) -> str:
    """``index.html``: self-contained (inline CSS, no scripts, relative image paths), every string escaped."""
    m = doc["machine"]
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        "<title>parrender decomposition comparison</title>",
        f"<style>{CSS}</style></head><body>",
        "<h1>parrender decomposition comparison</h1>",
    ]
    for entry in doc["models"]:
        if entry.get("verdict"):
            parts.append(
                f'<p class="verdict"><strong>{esc(entry["model"]["name"])}</strong>: {esc(entry["verdict"]["text"])}</p>'
            )
    if not doc.get("complete", True):
        why = f"a worker failed ({doc['failure']})" if doc.get("failure") else "interrupted"
        parts.append(
            f'<p class="verdict"><strong>incomplete</strong>: {esc(why)}; the finished runs are kept.</p>'
        )
    gl = m["gl"].get("renderer", "?")
    size = "x".join(map(str, doc["size"])) if doc["size"] else "each config's own size"
    parts.append('<p class="meta">')
    parts.append(
        f"{esc(m['cpu_model'])}, {esc(m['cores'])} cores ({esc(m['usable_cores'])} usable), "
        f"GL {esc(gl)}; {esc(m['platform'])}<br>"
    )
    parts.append(
        f"output {esc(size)}, {esc(doc['frames'])} measured frames"
        f"{' a round' if doc.get('rounds', 1) > 1 else ''} after {esc(doc['warmup'])} warm-up "
        f"frames, camera: {esc(doc['camera'])}; created {esc(doc['created'])}<br>"
    )
    parts.append(f"command: <code>{esc(' '.join(doc['command_line']))}</code><br>")
    from parrender.measure.markdown import study_lines

    parts.extend(f"{esc(line)}<br>" for line in study_lines(doc))
    parts.append(
        f"overhead = {esc(OVERHEAD_DEFINITION)}; speedup = median over rounds of FPS / FPS of "
        f"<code>{esc(BASELINE)}</code>{' (added as the baseline)' if doc['baseline_added'] else ''}; "
        f"image error: frame {esc(doc['picture_frame'])} of the camera path (measured: frames 0-"
        f"{esc(doc['frames'] - 1)}) against the single-context reference, a pixel "
        f"is off when a channel differs by &ge; {OFF_THRESHOLD} (IceT; red above "
        f"{ICET_BAD_FRACTION * 100:g}% of the pixels).<br>"
    )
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
    out = [
        f"<h2>Speed vs accuracy: {esc(trade['model']['name'])}, {esc(trade['config']['name'])}</h2>",
        (
            '<p class="meta">Each knob changed alone from full precision (plus the defaults and the combinations), '
            f"{esc(trade['frames'])} frames at {esc('x'.join(map(str, trade['size'])))}; error against the "
            "full-precision single-context reference over every frame (a pixel is off when a channel differs by "
            f"{OFF_THRESHOLD} or more); the truth columns against the "
            f"{esc((trade.get('ground_truth') or {}).get('samples', '?'))}-sample anti-aliased ground truth, on which "
            "the Pareto front (*) is drawn; speedup = median frame time of full precision through the same config / "
            "the setting's.</p>"
        ),
    ]
    if not trade.get("complete"):
        out.append('<p class="bad"><b>Incomplete:</b> interrupted.</p>')
    out.append(
        "<table><thead><tr>"
        + "".join(
            f'<th class="t">{esc(c)}</th>' if i < 2 else f"<th>{esc(c)}</th>"
            for i, c in enumerate(TRADE_COLUMNS)
        )
        + "</tr></thead><tbody>"
    )
    for row in trade_rows(trade):
        out.append(
            "<tr>"
            + "".join(
                f'<td class="t">{esc(c)}</td>' if i < 2 else f"<td>{esc(c)}</td>" for i, c in enumerate(row)
            )
            + "</tr>"
        )
    out.append("</tbody></table>")
    if trade.get("plot"):
        out.append(
            '<div class="plots">'
            + _img(trade["plot"], "frame time against image error per setting")
            + "</div>"
        )
    return out


def _balance_section(model_name: str, pairs: list[BalancePair]) -> list[str]:
    out = [
        "<h3>Static vs balanced</h3>",
        (
            '<p class="meta">Each config run with its static split (balance none) and then with the load '
            f"equalizer (balance load); ratio = balanced / static; imbalance = {esc(IMBALANCE_DEFINITION)}; "
            f"idle share = {esc(IDLE_DEFINITION)}. Split position: the far edge of the first task's tile (2D, "
            "pixels) or the end of its kd-tree range (DB).</p>"
        ),
    ]
    out.append(
        "<table><thead><tr>"
        + "".join(
            f'<th class="t">{esc(c)}</th>' if i == 0 else f"<th>{esc(c)}</th>"
            for i, c in enumerate(BALANCE_COLUMNS)
        )
        + "</tr></thead><tbody>"
    )
    for pair in pairs:
        out.append(
            "<tr>"
            + "".join(
                f'<td class="t">{esc(c)}</td>' if i == 0 else f"<td>{esc(c)}</td>"
                for i, c in enumerate(balance_cells(pair))
            )
            + "</tr>"
        )
    out.append("</tbody></table>")
    for pair in pairs:
        if pair.plots:
            out.append('<div class="plots">')
            out.append(
                _img(pair.plots["split"], f"{model_name}, {pair.config}: split position, static and balanced")
            )
            out.append(
                _img(
                    pair.plots["busy"], f"{model_name}, {pair.config}: worker busy time, static and balanced"
                )
            )
            out.append("</div>")
    return out


def _dfr_section(model_name: str, runs: list[DFRRun], plot: str | None) -> list[str]:
    out = [
        "<h3>Dynamic frame resolution</h3>",
        (
            '<p class="meta">Runs with <code>[balance] target_fps</code>: the resolution scale DFR chose per frame '
            "(median, smallest and largest over the measured frames), and the picture frame's scale and its error "
            "against the full-resolution single-context reference: the detail the lower scale gave up. Any scale "
            "below 1 loses detail, so these runs rarely pass IceT's rule.</p>"
        ),
    ]
    out.append(
        "<table><thead><tr>"
        + "".join(
            f'<th class="t">{esc(c)}</th>' if i == 0 else f"<th>{esc(c)}</th>"
            for i, c in enumerate(DFR_COLUMNS)
        )
        + "</tr></thead><tbody>"
    )
    for run in runs:
        out.append(
            "<tr>"
            + "".join(
                f'<td class="t">{esc(c)}</td>' if i == 0 else f"<td>{esc(c)}</td>"
                for i, c in enumerate(run.cells())
            )
            + "</tr>"
        )
    out.append("</tbody></table>")
    if plot:
        out.append(
            '<div class="plots">' + _img(plot, f"{model_name}: DFR resolution scale per frame") + "</div>"
        )
    return out


def _levels_table(run: dict) -> list[str]:
    """Under the detail cut (``lod_error`` > 0): what the run drew per tree depth, with each depth's
    colour in the level-coloured picture."""
    from parrender.render.levels import hex_color, level_color

    if not (run.get("settings") or {}).get("lod_error"):
        return []
    header, rows = level_table((run.get("summary") or {}).get("levels"))
    if not rows:
        return []
    out = [
        "<table><thead><tr><th></th>" + "".join(f"<th>{esc(c)}</th>" for c in header) + "</tr></thead><tbody>"
    ]
    for row in rows:
        swatch = ""
        if row[0].isdigit():
            swatch = f'<span class="swatch" style="background:{hex_color(level_color(int(row[0])))}"></span>'
        out.append(f"<tr><td>{swatch}</td>" + "".join(f"<td>{esc(c)}</td>" for c in row) + "</tr>")
    out.append("</tbody></table>")
    lod = run["settings"]["lod_error"]
    out.append(f'<div class="cap">lod_error {esc(f"{lod:g}")} px: {esc(LEVELS_DEFINITION)}</div>')
    return out


def _model_section(entry: dict) -> list[str]:
    mdl = entry["model"]
    out = [f"<h2>{esc(mdl['name'])}</h2>", '<p class="meta">']
    out.append(
        f"source <code>{esc(mdl['source'])}</code>, {mdl['triangles']:,} triangles, "
        f"{esc(mdl['leaves'])} kd-tree leaves"
    )
    if mdl.get("content_hash"):
        out.append(f", <code>{esc(mdl['content_hash'][:23])}</code>")
    for comment in mdl.get("comments", [])[:8]:
        out.append(f"<br>comment: {esc(comment)}")
    out.append("</p>")
    out.append(
        "<table><thead><tr>"
        + "".join(
            f'<th class="t">{esc(c)}</th>' if i < 4 else f"<th>{esc(c)}</th>"
            for i, c in enumerate(COMPARE_COLUMNS)
        )
        + "</tr></thead><tbody>"
    )
    for run in entry["runs"]:
        cells = compare_cells(run)
        err = run.get("image_error")
        bad = err is not None and not err["passes_icet_rule"]
        tds = []
        for i, c in enumerate(cells):
            cls = "t" if i < 4 else ("bad" if bad and i == len(cells) - 1 else "")
            tds.append(f'<td class="{cls}">{esc(c)}</td>' if cls else f"<td>{esc(c)}</td>")
        row_cls = ' class="base"' if run["config"]["name"] == BASELINE else ""
        out.append(f"<tr{row_cls}>" + "".join(tds) + "</tr>")
    out.append("</tbody></table>")
    out.append(
        "<table><thead><tr>"
        + "".join(
            f'<th class="t">{esc(c)}</th>' if i == 0 else f"<th>{esc(c)}</th>"
            for i, c in enumerate(STAGE_COLUMNS)
        )
        + "</tr></thead><tbody>"
    )
    for run in entry["runs"]:
        cells = stage_cells(run)
        out.append(
            "<tr>"
            + "".join(
                f'<td class="t">{esc(c)}</td>' if i == 0 else f"<td>{esc(c)}</td>"
                for i, c in enumerate(cells)
            )
            + "</tr>"
        )
    out.append("</tbody></table>")
    plots = entry.get("plots", {})
    if plots:
        out.append('<div class="plots">')
        for key, alt in (
            ("fps", "FPS per config"),
            ("stages", "time per stage"),
            ("delivery", "throughput and latency per config"),
            ("scaling", "scaling"),
        ):
            if key in plots:
                out.append(_img(plots[key], f"{mdl['name']}: {alt}"))
        out.append("</div>")
    if entry["balance_pairs"]:
        out.extend(_balance_section(mdl["name"], [BalancePair.from_json(p) for p in entry["balance_pairs"]]))
    if entry.get("dfr_runs"):
        out.extend(
            _dfr_section(mdl["name"], [DFRRun.from_json(d) for d in entry["dfr_runs"]], plots.get("dfr"))
        )
    out.append('<div class="grid">')
    for run in entry["runs"]:
        cfg = run["config"]
        images = run.get("images", {})
        out.append('<div class="run">')
        plural = "" if cfg["workers"] == 1 else "s"
        out.append(
            f"<h3>{esc(cfg['name'])} <small>({esc(cfg['mode'])}, {esc(cfg['workers'])} worker{plural}, "
            f"{esc(cfg['compositing'])})</small></h3>"
        )
        captions = {
            "frame": f"frame {run.get('picture_frame')} as rendered",
            "demo": "decomposition: each worker's part in its own colour",
            "levels": "detail cut: each drawn node in the colour of its kd-tree depth (table below)",
            "diff": "difference to the single-context reference (black = equal, brightest = "
                    f"{(run.get('image_error') or {}).get('diff_scale_max', OFF_THRESHOLD)})",
        }  # fmt: skip
        for key in ("frame", "demo", "levels", "diff"):
            if key in images:
                out.append(_img(images[key], f"{cfg['name']}: {captions[key]}"))
                out.append(f'<div class="cap">{esc(captions[key])}</div>')
        out.extend(_levels_table(run))
        if not images:
            out.append('<div class="cap">no pictures (the run did not finish)</div>')
        out.append("</div>")
    out.append("</div>")
    return out
