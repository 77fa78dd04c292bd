"""``parrender compare``: benchmark several configs on several models and write a comparison report.

Output, in ``-o DIR`` (``measure.report``): ``index.html`` (self-contained: inline CSS, no script,
no network; images are files next to it), ``images/`` (frames, decomposition pictures, diff heat
maps, plots), ``results.json`` (schema ``parrender-compare``) and ``summary.md``. With ``--trade``
the speed-vs-accuracy study of ``parrender trade`` joins the report. With ``--balance-pairs``
every config with a ``2d`` or ``db`` compound runs static and balanced, and the report compares
the two (split position and worker busy times over the frames, FPS, imbalance, idle share).
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

from parrender.commands.args import (
    add_balance_arguments,
    add_camera_arguments,
    add_model_arguments,
    add_run_arguments,
    apply_balance_arguments,
    apply_engine_arguments,
    check_run_arguments,
    load_model_from_args,
    render_settings_from_args,
)
from parrender.commands.cameras import camera_sequence, read_camera_path
from parrender.commands.repeat import add_junit_argument, add_rounds_argument, check_rounds_arguments
from parrender.measure.baseline import DEFAULT_MAX_SLOWDOWN, parse_share
from parrender.measure.compare import BASELINE, DEFAULT_FRAMES, DEFAULT_ROUNDS
from parrender.measure.summary import OVERHEAD_DEFINITION
from parrender.stopping import report_stopped

NAME = "compare"
RENDERS = True
DEFAULT_TRADE_FRAMES = 10


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``compare`` to the command line."""
    parser = subparsers.add_parser(
        "compare", help="benchmark configs on models and write an HTML comparison report",
        description="Benchmark every config on every model (single is added as the baseline) and write "
                    "index.html, results.json and summary.md. Give the models first, then -c CONFIG...",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=f"overhead = {OVERHEAD_DEFINITION}\nspeedup  = median over rounds of (FPS / FPS of {BASELINE} "
               "in the same round), with its 95% bootstrap interval (one round: ratio of the medians, "
               "interval over the frames)",
    )  # fmt: skip
    add_model_arguments(parser)
    for action in parser._actions:
        # the shared model argument takes one model; compare takes any number
        if action.dest == "model":
            action.nargs = "*"
            action.default = []
            action.help = "PLY files or synth specs (default: the built-in model)"
    parser.add_argument(
        "-c",
        "--config",
        action="extend",
        nargs="+",
        required=True,
        metavar="CONFIG",
        help=f"configs to compare (files or shipped names); {BASELINE} is added as the baseline",
    )
    add_run_arguments(parser)
    add_balance_arguments(parser)
    parser.add_argument(
        "--balance-pairs",
        action="store_true",
        help="run each config that has a 2d or db compound twice, static (balance none) and "
        "balanced (balance load), and compare the two in the report",
    )
    add_camera_arguments(parser)
    parser.add_argument(
        "--picture-frame",
        type=int,
        default=None,
        help="frame shown and checked against the reference (default: the last measured frame)",
    )
    add_rounds_argument(parser, DEFAULT_ROUNDS)
    parser.add_argument(
        "--baseline",
        type=Path,
        default=None,
        metavar="DIR",
        help="an earlier compare report folder (its results.json): every config is checked against its "
        "run there; exit 1 when one is slower beyond both --max-slowdown and the noise",
    )
    parser.add_argument(
        "--max-slowdown",
        type=parse_share,
        default=DEFAULT_MAX_SLOWDOWN,
        metavar="SHARE",
        help=f"slowdown against --baseline that fails (default {DEFAULT_MAX_SLOWDOWN * 100:g}%%)",
    )
    add_junit_argument(parser)
    parser.add_argument(
        "-o", "--output", type=Path, default=Path("report"), help="report folder (default report/)"
    )
    parser.add_argument(
        "--trade",
        nargs="?",
        const="db-2",
        default=None,
        metavar="CONFIG",
        help="add the speed-vs-accuracy section (parrender trade) for the first model and CONFIG "
        "(default db-2)",
    )
    parser.add_argument(
        "--trade-frames",
        type=int,
        default=DEFAULT_TRADE_FRAMES,
        help=f"frames per trade setting (default {DEFAULT_TRADE_FRAMES})",
    )
    parser.add_argument(
        "--trade-setting",
        action="append",
        default=None,
        metavar="NAME",
        help="only these trade settings (repeatable; see parrender trade --help)",
    )
    parser.set_defaults(frames=DEFAULT_FRAMES)
    return parser


def run(args) -> int:
    """Run the comparison the arguments describe and write the report folder."""
    from parrender.config import resolve_config
    from parrender.decomp.compound import DEFAULT_SIZE
    from parrender.measure.compare import BalancePair, compare, paired_configs
    from parrender.measure.compare_baseline import check_compare, load_compare_baseline, refuse_other_models
    from parrender.measure.noise import warn_if_busy
    from parrender.measure.report import write_report
    from parrender.measure.run import Progress
    from parrender.measure.tables import balance_text_table, compare_text_table

    check_run_arguments(args)
    check_rounds_arguments(args)
    if args.picture_frame is None:
        args.picture_frame = args.frames - 1
    base_doc = load_compare_baseline(args.baseline) if args.baseline is not None else None
    if args.balance_pairs and args.balance is not None:
        raise ValueError("--balance-pairs runs each config with both balance modes: leave out --balance")
    progress = Progress()
    configs = [
        apply_balance_arguments(apply_engine_arguments(resolve_config(name), args), args)
        for name in args.config
    ]
    if args.balance_pairs and all(paired_configs(c)[0][1] is None for c in configs):
        raise ValueError("--balance-pairs: none of the configs has a 2d or db compound to balance")
    settings = render_settings_from_args(args)
    camera_path = read_camera_path(args)  # a bad camera path fails before the models load
    size = args.size or DEFAULT_SIZE
    out_dir = Path(args.output)
    models = []
    try:
        for spec in args.model or [None]:
            progress.status(
                f"loading {spec or 'the default model'} (building the kd-tree if it is not cached)..."
            )
            one = copy.copy(args)
            one.model = spec
            t0 = time.perf_counter()
            model = load_model_from_args(one)
            models.append((model, time.perf_counter() - t0))
    except KeyboardInterrupt:
        progress.clear()
        report_stopped()
        return 130
    progress.clear()
    if base_doc is not None:
        refuse_other_models(args.baseline, base_doc, [m for m, _ in models], configs, size)

    def cameras(model):
        return camera_sequence(camera_path, args.view, args.frame, fit=(model.tree, size))

    doc = compare(
        models,
        configs,
        size,
        settings,
        args.frames,
        args.warmup,
        cameras,
        args.picture_frame,
        out_dir,
        progress,
        freeze_balance=args.freeze_balance,
        balance_pairs=args.balance_pairs,
        rounds=args.rounds,
    )
    if base_doc is not None:
        check_compare(doc, base_doc, str(args.baseline), args.max_slowdown)
    if args.trade is not None and doc["complete"]:
        from parrender.measure.trade import SETTINGS as TRADE_SETTINGS
        from parrender.measure.trade import run_trade, settings_by_name

        trade_config = resolve_config(args.trade)
        chosen = settings_by_name(args.trade_setting) if args.trade_setting else list(TRADE_SETTINGS)
        doc["trade"] = run_trade(
            models[0][0],
            trade_config,
            size,
            settings,
            args.trade_frames,
            args.warmup,
            *cameras(models[0][0]),
            chosen,
            progress=progress,
            rounds=args.rounds,
        )
        if not doc["trade"]["complete"]:
            doc["complete"] = False
            if doc["trade"].get("failure"):
                doc["failure"] = f"trade: {doc['trade']['failure']}"
    paths = write_report(doc, out_dir)
    for entry in doc["models"]:
        mdl = entry["model"]
        rounds = f" x {args.rounds} rounds" if args.rounds > 1 else ""
        print(
            f"{mdl['name']}  ({mdl['triangles']:,} triangles), {size[0]}x{size[1]}, {args.frames} frames{rounds}"
        )
        if entry.get("verdict"):
            print(f"verdict: {entry['verdict']['text']}")
        print(compare_text_table(entry["runs"]))
        if entry["balance_pairs"]:
            print()
            print(balance_text_table([BalancePair.from_json(p) for p in entry["balance_pairs"]]))
        print()
    for entry in doc["models"]:
        for run in entry["runs"]:
            if run.get("baseline"):
                print(f"{entry['model']['name']} {run['config']['name']}: {run['baseline']['text']}")
    print(f"wrote {paths['html']}, {paths['json'].name}, {paths['md'].name}")
    if args.junit is not None:
        from parrender.measure.compare_baseline import compare_junit_cases
        from parrender.measure.junit import write_junit

        write_junit(args.junit, "parrender compare", compare_junit_cases(doc))
        print(f"wrote {args.junit}")
    warn_if_busy(doc.get("noise"))
    if doc.get("failure"):
        # a worker died: the report holds every finished run, marked incomplete
        print(f"parrender: error: {doc['failure']} (the report holds the finished runs, marked incomplete)",
              file=sys.stderr)  # fmt: skip
        return 2
    if not doc["complete"]:
        report_stopped("report holds the finished runs")
        return 130
    if any(run.get("baseline", {}).get("regressed") for entry in doc["models"] for run in entry["runs"]):
        print("parrender: regression against the baseline (see above)", file=sys.stderr)
        return 1
    return 0
