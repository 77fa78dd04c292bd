"""``parrender trade``: every speed knob's frame time, memory and image error against two references.

The study itself is ``measure.trade``; its settings come from the knob registry, so the flags of
the knobs it varies (``knobs.TRADED``) are refused here: it sets them itself. The references are
the full-precision aliased single-context frame and a ``--truth-samples`` (64) sample ground
truth; the table marks the Pareto front, and ``--target-ms`` / ``--min-psnr`` recommend a setting.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from parrender import knobs
from parrender.commands.args import (
    add_camera_arguments,
    add_model_arguments,
    add_run_arguments,
    apply_engine_arguments,
    check_run_arguments,
    given_knobs,
    load_model_showing_progress,
    render_settings_from_args,
)
from parrender.commands.cameras import camera_sequence, read_camera_path
from parrender.commands.repeat import add_rounds_argument, check_rounds_arguments
from parrender.measure.trade import DEFAULT_FRAMES, DEFAULT_ROUNDS, FULL, GROUND_TRUTH_SAMPLES, SETTINGS
from parrender.stopping import report_stopped

NAME = "trade"
RENDERS = True


def _positive(text: str) -> float:
    """argparse type: a positive finite number."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def _truth_samples(text: str) -> int:
    """argparse type of ``--truth-samples``: the ``aa`` knob's range."""
    return knobs.BY_NAME["aa"].parse(text)


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``trade`` to the command line."""
    parser = subparsers.add_parser(
        "trade", help="speed vs accuracy: every knob's frame time, memory and image error",
        description="Render the camera path through the engine with each speed knob setting and compare "
                    "every frame with the full-precision single-context reference and with a "
                    f"{GROUND_TRUTH_SAMPLES}-sample anti-aliased ground truth; mark the Pareto front "
                    "(time against error vs the ground truth) and, if asked, recommend a setting.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="settings: " + ", ".join(s.name for s in SETTINGS) + f"\nspeedup = median frame time of "
               f"'{FULL}' (same config, same run) / the setting's\npareto (*): no other setting is both at "
               "least as fast and at least as accurate against the ground truth (and better in one)",
    )  # fmt: skip
    add_model_arguments(parser)
    parser.add_argument("-c", "--config", default="db-2", help="decomposition config (default db-2)")
    add_run_arguments(parser)
    add_camera_arguments(parser)
    parser.add_argument(
        "--setting",
        action="append",
        default=None,
        metavar="NAME",
        help="measure only these settings (repeatable; full precision is always measured)",
    )
    parser.add_argument(
        "--truth-samples",
        type=_truth_samples,
        default=GROUND_TRUTH_SAMPLES,
        metavar="N",
        help=f"jittered samples a pixel of the ground truth (default {GROUND_TRUTH_SAMPLES})",
    )
    pick = parser.add_mutually_exclusive_group()
    pick.add_argument(
        "--target-ms",
        type=_positive,
        default=None,
        metavar="T",
        help="recommend the most accurate setting (PSNR vs the ground truth) within T ms a frame",
    )
    pick.add_argument(
        "--min-psnr",
        type=_positive,
        default=None,
        metavar="P",
        help="recommend the fastest setting with PSNR >= P dB against the ground truth",
    )
    parser.add_argument("--json", type=Path, default=None, help="write the settings' figures and errors")
    parser.add_argument("--plot", type=Path, default=None, help="write the time-vs-error scatter plot (PNG)")
    add_rounds_argument(parser, DEFAULT_ROUNDS)
    parser.set_defaults(frames=DEFAULT_FRAMES)
    return parser


def run(args) -> int:
    """Run the trade study the arguments describe; print the table; write JSON and the plot if asked."""
    from parrender.config import resolve_config
    from parrender.decomp.compound import output_size
    from parrender.measure.plots import plot_trade
    from parrender.measure.run import Progress, write_json
    from parrender.measure.tables import trade_text_table
    from parrender.measure.trade import recommend, run_trade, settings_by_name

    check_run_arguments(args)
    check_rounds_arguments(args)
    given = [knobs.BY_NAME[name].flag for name in given_knobs(args, knobs.TRADED)]
    if given:
        raise ValueError(
            f"trade sets the knobs itself, starting from full precision; drop {', '.join(given)} "
            "(use --setting NAME to choose settings)"
        )
    chosen = settings_by_name(args.setting) if args.setting else list(SETTINGS)
    config = apply_engine_arguments(
        resolve_config(args.config), args
    )  # the knobs trade leaves (upscale filter)
    size = output_size(config, args.size)
    settings = render_settings_from_args(args)
    camera_path = read_camera_path(args)  # a bad camera path fails before the model loads
    progress = Progress()
    model, _ = load_model_showing_progress(args, progress)
    camera_at, camera_desc = camera_sequence(camera_path, args.view, args.frame, fit=(model.tree, size))
    doc = run_trade(
        model,
        config,
        size,
        settings,
        args.frames,
        args.warmup,
        camera_at,
        camera_desc,
        chosen,
        progress,
        truth_samples=args.truth_samples,
        rounds=args.rounds,
    )
    print(
        f"{doc['model']['name']} ({doc['model']['triangles']:,} triangles), config {config.name}, "
        f"{doc['size'][0]}x{doc['size'][1]}, {args.frames} frames"
    )
    if doc["reference"]:
        print(
            f"reference: full-precision single context, {doc['reference']['frame_ms_median']:.1f} ms a frame "
            f"in-process; speedup is against '{FULL}' through the same config"
        )
    if doc["ground_truth"]:
        truth = doc["ground_truth"]
        print(
            f"ground truth: {truth['samples']} jittered samples a pixel in one context "
            f"({truth['frame_ms']:.0f} ms a frame); '*' marks the Pareto front against it"
        )
    print(trade_text_table(doc))
    noisy = [e["name"] for e in doc["settings"] if e.get("within_noise")]
    rounds = doc.get("rounds", 1)
    basis = f"the per-round ratios of {rounds} rounds" if rounds > 1 else "the frames of one round"
    print(f"speedup: [95% interval over {basis}]; ~ marks a gain within noise (interval contains 1)"
          + (f": {', '.join(noisy)}" if noisy else ""))  # fmt: skip
    failure = None
    if doc["complete"] and (args.target_ms is not None or args.min_psnr is not None):
        try:
            doc["recommendation"] = recommend(doc, args.target_ms, args.min_psnr)
        except ValueError as exc:
            failure = exc  # the study's figures are still printed and written first
        else:
            rec = doc["recommendation"]
            psnr = "inf" if rec["psnr_truth"] is None else f"{rec['psnr_truth']:.1f}"
            print(
                f"\nrecommended ({rec['criterion']}): {rec['name']!r}, {rec['frame_ms_median']:.1f} ms a frame, "
                f"{psnr} dB against the ground truth"
            )
            if rec["within_noise_set_aside"]:
                print(f"not recommended, within noise of {FULL}: {', '.join(rec['within_noise_set_aside'])}")
    if args.json is not None:
        write_json(args.json, doc)
        print(f"\nwrote {args.json}")
    if args.plot is not None and any("frame_ms_median" in e for e in doc["settings"]):
        plot_trade(args.plot, doc)
        print(f"wrote {args.plot}")
    from parrender.measure.noise import warn_if_busy

    warn_if_busy(doc.get("noise"))
    if doc.get("failure"):
        print(f"parrender: error: {doc['failure']} (the settings measured so far are written, marked incomplete)",
              file=sys.stderr)  # fmt: skip
        return 2
    if not doc["complete"]:
        report_stopped()
        return 130
    if failure is not None:
        raise failure
    return 0
