"""``parrender tune``: measure the shipped configs and balance modes within a time budget and write
the fastest for this model, size and camera as a config file (``measure.tune`` runs the study)."""

from __future__ import annotations

import argparse
from pathlib import Path

from parrender.commands.args import (
    CAMERA_PATH_HELP,
    VIEW_HELP,
    add_model_arguments,
    check_writable,
    load_model_showing_progress,
    parse_size,
    parse_view,
)
from parrender.commands.cameras import camera_sequence, read_camera_path
from parrender.commands.repeat import add_rounds_argument, check_rounds_arguments
from parrender.measure.tune import BASELINE, DEFAULT_BUDGET_S, ROUNDS, WARMUP
from parrender.stopping import report_stopped

NAME = "tune"
RENDERS = True
INTERRUPTED_EXIT = 130
DEFAULT_OUTPUT = Path("tuned.toml")

EPILOG = f"""\
Every shipped config runs with balance none and, where it has a 2d or db compound, load.
A probe run of {BASELINE} sizes the frames per run so that up to {ROUNDS} interleaved rounds
(A B C, B C A, ...; --rounds N) fit the budget; a run that would pass the budget is not started, and
the table says which were skipped. Each run warms up {WARMUP} frames first.
x single     median over rounds of the candidate's FPS / {BASELINE}'s FPS in the same round
FPS          1000 / median frame ms (median over rounds)
imbalance    median over frames of max/min worker busy time
Ctrl-C stops the study, prints and writes what was measured and exits {INTERRUPTED_EXIT}.
"""


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``tune`` to the command line."""
    parser = subparsers.add_parser(
        "tune", help="measure the shipped configs and balance modes; write the fastest as a config",
        description="Benchmark every shipped config, static and load-balanced, in interleaved rounds "
                    "within a time budget, recommend the fastest for this model, size and camera, and "
                    "write it as a config file.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    add_model_arguments(parser)
    from parrender.decomp.compound import DEFAULT_SIZE

    parser.add_argument(
        "--size",
        type=parse_size,
        default=DEFAULT_SIZE,
        help=f"WIDTHxHEIGHT (default {DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]})",
    )
    cameras = parser.add_mutually_exclusive_group()
    cameras.add_argument("--camera-path", type=Path, default=None, help=CAMERA_PATH_HELP)
    cameras.add_argument(
        "--view",
        type=parse_view,
        default=None,
        metavar="AZ,EL,DIST",
        help=f"spin from this {VIEW_HELP}",
    )
    parser.add_argument(
        "--budget",
        type=float,
        default=DEFAULT_BUDGET_S,
        metavar="SECONDS",
        help=f"wall time for the whole study, probe included (default {DEFAULT_BUDGET_S:g})",
    )
    parser.add_argument(
        "-o",
        "--output",
        type=Path,
        default=DEFAULT_OUTPUT,
        help=f"the chosen config (default {DEFAULT_OUTPUT})",
    )
    parser.add_argument("--json", type=Path, default=None, help="write the plan and every candidate's rounds")
    add_rounds_argument(parser, ROUNDS)
    return parser


def run(args) -> int:
    """Run the study the arguments describe; print the table; write the chosen config and the JSON."""
    import math

    from parrender.config import shipped_config_dir
    from parrender.measure.run import Progress, command_line, write_json
    from parrender.measure.tune import run_tune, text_table
    from parrender.render.renderer import RenderSettings

    if not (math.isfinite(args.budget) and args.budget > 0):
        raise ValueError(f"--budget must be a positive number of seconds, got {args.budget:g}")
    check_writable(args.output, "-o")
    check_writable(args.json, "--json")
    check_rounds_arguments(args)
    camera_path = read_camera_path(args)  # a bad camera path fails before the model loads
    progress = Progress()
    model, load_s = load_model_showing_progress(args, progress)
    camera_at, camera_desc = camera_sequence(camera_path, args.view, 0, fit=(model.tree, args.size))
    result = run_tune(
        model,
        args.size,
        RenderSettings(),
        camera_at,
        camera_desc,
        args.budget,
        shipped_config_dir(),
        progress=progress,
        load_s=load_s,
        rounds=args.rounds,
    )
    print(
        f"{model.name}  ({model.source_triangles:,} triangles), {args.size[0]}x{args.size[1]}, {camera_desc}"
    )
    print(
        f"{result.plan.frames} frames after {result.plan.warmup} of warm-up, {result.rounds_run} interleaved "
        f"round(s) ({result.plan.rounds} planned), {result.elapsed_s:.1f} s of a {result.budget_s:g} s budget"
    )
    best, verdict = result.verdict()
    if verdict.sentences:
        print(f"verdict: {verdict.text()}")
    print(text_table(result))
    if best is not None:
        _write_config(args, result, best, model, camera_desc)
    if args.json is not None:
        from parrender.measure.benchmark import model_info

        write_json(
            args.json, result.to_json(command_line(), model_info(model, load_s), args.size, camera_desc)
        )
        print(f"wrote {args.json}")
    from parrender.measure.noise import warn_if_busy

    warn_if_busy(result.noise)
    if result.interrupted:
        report_stopped()
        return INTERRUPTED_EXIT
    if best is None:
        raise ValueError(
            "no candidate was measured against single within the budget: nothing to recommend "
            "(raise --budget)"
        )
    return 0


def _write_config(args, result, best, model, camera_desc: str) -> None:
    """Write the recommended config to ``-o`` with a comment saying what was measured."""
    from parrender.measure.tune import tuned_config_text

    figures = next(f for f in result.figures() if f.label == best.label)
    ratios = ", ".join(f"{r:.2f}" for r in figures.ratios)
    comment = [
        (
            f"parrender tune {result.started}: {best.label} was the fastest of {len(result.plan.candidates)} "
            f"candidates measured{' (interrupted)' if result.interrupted else ''}"
        ),
        f"model {model.name} ({model.source_triangles:,} triangles), {args.size[0]}x{args.size[1]}, {camera_desc}",
        (
            f"{figures.ratio_median:.2f}x {BASELINE} (median of per-round FPS ratios: {ratios}); "
            f"{result.plan.frames} frames after {result.plan.warmup} of warm-up per run"
        ),
    ]
    from parrender import fileio

    fileio.write_text(args.output, tuned_config_text(best, comment))
    print(f"recommended {best.label}: {figures.ratio_median:.2f}x {BASELINE}; wrote {args.output}")
