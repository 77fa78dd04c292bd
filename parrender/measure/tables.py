"""The figures of a comparison and of a trade study as display strings (text, Markdown and HTML tables share them)."""

from __future__ import annotations

from parrender.measure.compare import BalancePair
from parrender.measure.summary import STAGE_LABELS, STAGES

COMPARE_COLUMNS = ("config", "workers", "mode", "strategy", "FPS median", "p95 frame ms", "throughput FPS",
                   "latency ms", "speedup", "overhead %",
                   "max diff", "PSNR dB", "% px off")  # fmt: skip
STAGE_COLUMNS = (
    ("config", "frame ms") + tuple(f"{STAGE_LABELS[k]} ms" for k in STAGES) + ("start-up s", "ping ms")
)
BALANCE_FIGURES = (
    ("FPS", "fps_median", 1.0, ".2f"),
    ("imbalance", "imbalance_median", 1.0, ".3f"),
    ("idle %", "idle_share_median", 100.0, ".1f"),
)
"""The figures of a balance pair's row: label, ``BalanceSide`` field, display scale, format."""
BALANCE_COLUMNS = ("config",) + tuple(
    f"{label} {part}" for label, *_ in BALANCE_FIGURES for part in ("static", "balanced", "ratio")
)
TRADE_COLUMNS = ("setting", "knob", "ms median", "speedup", "vertex MB", "transfer MB/frame", "max diff",
                 "PSNR dB", "% off > 4", "PSNR truth dB", "% off truth", "pareto", "max pos err")  # fmt: skip
"""``max diff``, ``PSNR dB`` and ``% off > 4``: against the full-precision aliased reference; the
``truth`` columns against the anti-aliased ground truth, which ``pareto`` (``*``) is measured on."""


def compare_cells(run: dict) -> list[str]:
    """The headline figures of a comparison run, in ``COMPARE_COLUMNS`` order."""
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
        num(run.get("frame_p95_ms"), ".2f"), num(run.get("throughput_fps"), ".2f"), num(run.get("latency_ms"), ".1f"),
        speedup_text(run),
        num(None if run.get("overhead") is None else run["overhead"] * 100, ".1f"), *err_cells,
    ]  # fmt: skip


def speedup_text(run: dict) -> str:
    """``1.23x [1.10-1.31]`` (the 95% interval; ``~`` marks one that contains 1: within noise)."""
    speed = run.get("speedup")
    if not speed:
        return "-"
    interval = ((run.get("statistics") or {}).get("speedup") or {}).get("interval")
    if not interval:
        return f"{speed:.2f}x"
    noise = "~" if interval["low"] <= 1.0 <= interval["high"] else ""
    return f"{noise}{speed:.2f}x [{interval['low']:.2f}-{interval['high']:.2f}]"


def stage_cells(run: dict) -> list[str]:
    """Median milliseconds of the frame and of every stage, the start-up time and the ping, in ``STAGE_COLUMNS`` order."""
    s = run["summary"]

    def ms(value):
        return "-" if value is None else f"{value:.2f}"

    ping = (s.get("ping_ms") or {}).get("median")
    return [
        run["config"]["name"],
        ms(s["frame_ms"]["median"]),
        *(ms(s["stages_ms"][k]["median"]) for k in STAGES),
        f"{run['startup_s']:.2f}",
        ms(ping),
    ]


def balance_cells(pair: BalancePair) -> list[str]:
    """A balance pair's row, in ``BALANCE_COLUMNS`` order: per figure static, balanced and
    balanced / static."""
    cells = [pair.config]
    for _, key, scale, fmt in BALANCE_FIGURES:
        for value in (getattr(pair.static, key), getattr(pair.balanced, key)):
            cells.append("-" if value is None else format(value * scale, fmt))
        ratio = pair.ratio(key)
        cells.append("-" if ratio is None else f"{ratio:.2f}x")
    return cells


def _text_table(columns: tuple[str, ...], rows: list[list[str]], text_columns: int) -> str:
    """Rows under their column names as aligned plain text; the first ``text_columns`` left-aligned."""
    rows = [list(columns)] + rows
    widths = [max(len(row[i]) for row in rows) for i in range(len(columns))]
    lines = []
    for n, row in enumerate(rows):
        cells = [c.ljust(w) if i < text_columns else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths))]
        lines.append("  ".join(cells).rstrip())
        if n == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def compare_text_table(runs: list[dict]) -> str:
    """One model's comparison table as aligned plain text (printed at the end of ``compare``)."""
    return _text_table(COMPARE_COLUMNS, [compare_cells(r) for r in runs], 4)


def balance_text_table(pairs: list[BalancePair]) -> str:
    """One model's static-vs-balanced table as aligned plain text (printed at the end of ``compare``)."""
    return _text_table(BALANCE_COLUMNS, [balance_cells(p) for p in pairs], 1)


def trade_speedup_text(entry: dict) -> str:
    """A trade setting's speedup with its 95% interval; ``~`` (within noise) when it contains 1."""
    speed = entry.get("speedup")
    if not speed:
        return "-"
    interval = ((entry.get("statistics") or {}).get("speedup") or {}).get("interval")
    mark = "~" if entry.get("within_noise") else ""
    if not interval:
        return f"{mark}{speed:.2f}x"
    return f"{mark}{speed:.2f}x [{interval['low']:.2f}-{interval['high']:.2f}]"


def trade_rows(doc: dict) -> list[list[str]]:
    """The trade table (one row per setting), in ``TRADE_COLUMNS`` order."""

    def psnr(e):
        return "-" if e is None else "inf" if e["psnr"] is None else f"{e['psnr']:.1f}"

    rows = []
    for s in doc["settings"]:
        if "not_applicable" in s:
            rows.append(
                [s["name"], s["knob"], "n/a: " + s["not_applicable"]] + [""] * (len(TRADE_COLUMNS) - 3)
            )
            continue
        err, truth = s["error"], s.get("error_truth")
        rows.append([
            s["name"], s["knob"], f"{s['frame_ms_median']:.1f}",
            trade_speedup_text(s),
            f"{s['vertex_bytes'] / 1e6:.2f}", f"{s['transfer_bytes_per_frame'] / 1e6:.2f}",
            str(err["max_diff"]), psnr(err), f"{100 * err['off_fraction']:.3f}",
            psnr(truth), "-" if truth is None else f"{100 * truth['off_fraction']:.3f}",
            "*" if s.get("pareto") else "", f"{s['max_position_error']:.3g}",
        ])  # fmt: skip
    return rows


def trade_text_table(doc: dict) -> str:
    """The trade table as aligned text."""
    rows = [list(TRADE_COLUMNS)] + trade_rows(doc)
    widths = [
        max(len(r[i]) for r in rows if len(r) > i and not r[i].startswith("n/a"))
        for i in range(len(TRADE_COLUMNS))
    ]
    lines = []
    for r in rows:
        if len(r) > 2 and r[2].startswith("n/a"):
            lines.append(f"{r[0]:<{widths[0]}}  {r[1]:<{widths[1]}}  {r[2]}")
            continue
        lines.append("  ".join(c.ljust(widths[i]) if i < 2 else c.rjust(widths[i]) for i, c in enumerate(r)))
    return "\n".join(lines)


def trade_markdown_table(doc: dict) -> str:
    """The trade table in Markdown."""
    out = ["| " + " | ".join(TRADE_COLUMNS) + " |", "|" + "---|" * len(TRADE_COLUMNS)]
    for r in trade_rows(doc):
        out.append("| " + " | ".join(c.replace("|", "/") for c in r) + " |")
    return "\n".join(out)
