"""``parrender bench``: frame-rate benchmark of one (model, config), after eqPly's statistics line.

The command prints eqPly's line ``<ms> ms for <n> frames @ <fps> FPS`` (wall time of the measured
frames, so its FPS is a mean) and then medians and 95th percentiles per stage and per worker
(``measure.summary`` defines them), taken from the engine's ``FrameTimings``. ``--no-engine``
renders whole frames in this process with one reused context (``measure.inprocess``: no workers,
no shared memory, no compositing) so that the engine's own cost shows.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from parrender import knobs
from parrender.commands.args import (
    add_balance_arguments,
    add_camera_arguments,
    add_demo_colors_argument,
    add_model_arguments,
    add_run_arguments,
    apply_balance_arguments,
    apply_engine_arguments,
    check_run_arguments,
    given_knobs,
    load_model_showing_progress,
    render_settings_from_args,
)
from parrender.commands.cameras import camera_sequence, read_camera_path
from parrender.commands.repeat import add_junit_argument, add_rounds_argument, check_rounds_arguments
from parrender.measure.baseline import DEFAULT_MAX_SLOWDOWN, parse_share
from parrender.measure.summary import OVERHEAD_DEFINITION
from parrender.stopping import report_stopped

NAME = "bench"
RENDERS = True
INTERRUPTED_EXIT = 130
REGRESSION_EXIT = 1
DEFAULT_ROUNDS = 1

EPILOG = f"""\
figures:
  eqPly line   wall time of the measured frames, their count and mean FPS
  frame        wall time of one render call; FPS (median frame) = 1000 / median frame ms
  cull, draw, readback
               per frame the slowest worker's value (the critical path)
  sync wait    master time beyond the slowest worker's busy time (messaging, scheduling)
  composite    depth compositing (direct send: the whole parallel composite step)
  assemble     copying 2D tiles and eyes into the output (serial compositing only)
  upscale      resampling the scaled render to the output size (--resolution-scale < 1)
  overhead     {OVERHEAD_DEFINITION}
All statistics are medians and 95th percentiles over the measured frames, never means.
The camera spins one degree a frame (eqPly's default); --view sets the spin's start and
distance, --camera-path replays an eqPly path, --frame offsets the first frame.
Ctrl-C stops the run, writes what was measured (JSON "complete": false) and exits 130.

--rounds N runs the benchmark N times, each in a fresh engine; the verdict's 95% interval is a
bootstrap of the median over the rounds (one round: over its frames, which share the machine's
state and so understate the noise). --baseline OLD.json compares with an earlier run: the frame
time's change with its interval, exit 1 when slower beyond both --max-slowdown and the noise.
Under mpiexec (a cluster config) the same: each round starts every rank's part afresh, and rank 0
prints, writes and decides the exit status every rank returns.
"""


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``bench`` to the command line."""
    parser = subparsers.add_parser(
        "bench", help="frame-rate benchmark of one config (eqPly's statistics)",
        description="Render a spinning (or path-driven) camera through the engine and report frame "
                    "times per stage and per worker.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    add_model_arguments(parser)
    parser.add_argument(
        "-c",
        "--config",
        default=None,
        help="decomposition config (file or shipped name, e.g. db-2; default single)",
    )
    add_run_arguments(parser)
    add_balance_arguments(parser)
    add_camera_arguments(parser)
    add_demo_colors_argument(parser)
    parser.add_argument(
        "--no-engine",
        action="store_true",
        help="render in this process with one context (no workers) to show the engine's cost",
    )
    parser.add_argument(
        "--idle-aa",
        action="store_true",
        help="idle anti-aliasing: one jittered sample a frame, accumulated up to --aa N while "
        "the camera holds still (a camera change restarts; see configs/paths/hold.path)",
    )
    add_rounds_argument(parser, DEFAULT_ROUNDS)
    parser.add_argument(
        "--baseline",
        type=Path,
        default=None,
        metavar="OLD.json",
        help="compare with an earlier bench --json of the same model, config, size and settings; "
        "exit 1 when this run is slower beyond both --max-slowdown and the noise",
    )
    parser.add_argument(
        "--max-slowdown",
        type=parse_share,
        default=DEFAULT_MAX_SLOWDOWN,
        metavar="SHARE",
        help=f"slowdown against --baseline that fails the run, when beyond noise too (e.g. 5%% or 0.05; "
        f"default {DEFAULT_MAX_SLOWDOWN * 100:g}%%)",
    )
    add_junit_argument(parser)
    parser.add_argument(
        "--json", type=Path, default=None, help="write every frame's timings and the run's identity"
    )
    parser.add_argument(
        "--csv", type=Path, default=None, help="write one row per frame (IceT SimpleTiming style)"
    )
    return parser


def run(args) -> int:
    """Run the benchmark the arguments describe; print the figures; write JSON/CSV if asked.

    Under ``mpiexec`` every rank runs this; only rank 0 reports a bad input (``cluster.launch``)."""
    from parrender.cluster.launch import quiet_off_root

    return quiet_off_root(_run, args)


def _run(args) -> int:
    from parrender.cluster.launch import refuse_mpi_for_plain_config
    from parrender.config import resolve_config
    from parrender.decomp.compound import output_size
    from parrender.measure.baseline import load_baseline
    from parrender.measure.bench_text import format_report
    from parrender.measure.benchmark import assess, combine_rounds, planted_slowdown, run_benchmark
    from parrender.measure.noise import machine_state
    from parrender.measure.run import Progress
    from parrender.parallel.engine import WorkerError

    progress = Progress()
    check_run_arguments(args)
    check_rounds_arguments(args)
    config = apply_balance_arguments(apply_engine_arguments(resolve_config(args.config), args), args)
    engine_only = given_knobs(args, knobs.ENGINE_KNOBS)
    if args.no_engine and engine_only:
        flags = ", ".join(knobs.BY_NAME[name].flag for name in engine_only)
        raise ValueError(f"--no-engine renders in this process: {flags} apply only to the engine")
    if args.no_engine and config.worker_count() != 1:
        raise ValueError(
            f"--no-engine renders the whole frame in one context; it cannot run config "
            f"{config.name!r} ({config.worker_count()} workers): drop -c or use -c single"
        )
    size = output_size(config, args.size)
    settings = render_settings_from_args(args)
    if args.idle_aa and (args.aa if args.aa is not None else config.render.apply(settings).aa) < 2:
        raise ValueError(
            "--idle-aa accumulates up to --aa N samples while the camera holds: give --aa 2 or more"
        )
    camera_path = read_camera_path(args)  # a bad camera path fails before the model loads
    refuse_mpi_for_plain_config(config)
    if config.cluster is not None:
        return _run_cluster(args, config, size, settings, camera_path, progress)

    base_doc = load_baseline(args.baseline) if args.baseline is not None else None
    planted_slowdown()  # a bad test-aid value fails before the model loads
    model, load_s = load_model_showing_progress(args, progress)
    camera_at, camera_desc = camera_sequence(camera_path, args.view, args.frame, fit=(model.tree, size))
    if base_doc is not None:
        _refuse_other_baseline(args, base_doc, model, config, size, settings, load_s)
    rounds = []
    before = machine_state()
    try:
        for r in range(args.rounds):
            result = run_benchmark(
                model, config, size, settings, args.frames, args.warmup, camera_at, camera_desc,
                engine=not args.no_engine, demo_colors=args.demo_colors, progress=progress, load_s=load_s,
                freeze_balance=args.freeze_balance, idle_aa=args.idle_aa,
                label=f"round {r + 1}/{args.rounds}" if args.rounds > 1 else "",
            )  # fmt: skip
            rounds.append(result)
            if result.interrupted:
                break
    except WorkerError as exc:
        # a worker died mid-run: keep what was measured, as Ctrl-C does, then fail with its message
        # (a run that never measured a frame, e.g. one whose workers failed to start, writes nothing)
        partial = getattr(exc, "partial_result", None)
        if partial is not None and partial.frames:
            rounds.append(partial)
        if rounds:
            combined = combine_rounds(rounds, args.rounds)
            assess(combined, before, machine_state(), base_doc, str(args.baseline), args.max_slowdown)
            _write_outputs(args, combined)
        raise
    result = combine_rounds(rounds, args.rounds)
    assess(result, before, machine_state(), base_doc, str(args.baseline), args.max_slowdown)
    print(format_report(result))
    _print_samples(result, args.idle_aa)
    _write_outputs(args, result)
    code = _judged_exit(args, result, sum(rec.wall for rec in result.frames), result.interrupted)
    if result.interrupted:
        report_stopped()
        return INTERRUPTED_EXIT
    return code


def _judged_exit(args, result, measured_s: float, interrupted: bool) -> int:
    """What every bench does once its report and files are out, on one machine or on rank 0 of a
    cluster run: the busy-machine warning, ``--junit``, and the exit status (1 on a regression
    against ``--baseline``, else 0; an interrupted run's status is the interruption's).
    ``result``: a ``BenchResult`` or ``ClusterBenchResult``."""
    from parrender.measure.noise import warn_if_busy

    warn_if_busy(result.noise)
    if args.junit is not None:
        _write_junit(args.junit, result, measured_s)
    if result.baseline and result.baseline["regressed"] and not interrupted:
        print(f"parrender: regression: {result.baseline['text']}", file=sys.stderr)
        return REGRESSION_EXIT
    return 0


def _refuse_other_baseline(args, base_doc, model, config, size, settings, load_s) -> None:
    """Refuse (one line, before any frame) a baseline of another model, config, size or settings."""
    from parrender.measure.baseline import mismatch
    from parrender.measure.benchmark import model_info, prepare_target

    _, out_size, described, run_settings = prepare_target(
        model, config, size, settings, engine=not args.no_engine, demo_colors=args.demo_colors,
        idle_aa=args.idle_aa,
    )  # fmt: skip
    here = {
        "model": model_info(model, load_s),
        "config": described,
        "size": list(out_size),
        "settings": run_settings,
    }
    why = mismatch(here, base_doc)
    if why is not None:
        raise ValueError(f"{args.baseline}: not a baseline of this run: {why}")


def _write_junit(path, result, measured_s: float) -> None:
    """The run's verdict (and its baseline check) as JUnit XML."""
    from parrender.measure.junit import Case, write_junit

    name = result.config.get("name", "run")
    base = result.baseline
    case = Case(
        name=f"{name} vs {Path(base['baseline']).name}" if base else f"{name}",
        classname=f"parrender.bench.{result.model.get('name', 'model')}",
        time_s=measured_s,
        output=result.verdict["text"] if result.verdict else "",
        failure=base["text"] if base and base["regressed"] else None,
    )
    write_junit(path, "parrender bench", [case])
    print(f"wrote {path}")


def _run_cluster(args, config, size, settings, camera_path, progress) -> int:
    """A cluster config: this process is one MPI rank of the run (``cluster.launch``)."""
    from parrender.measure.cluster_bench import BenchRequest, run_cluster_bench

    for flag, given in (
        ("--no-engine", args.no_engine),
        ("--demo-colors", args.demo_colors),
        ("--freeze-balance", args.freeze_balance),
        ("--idle-aa", args.idle_aa),
        ("--aa N > 1", config.render.apply(settings).aa > 1),
    ):
        if given:
            raise ValueError(
                f"{flag} does not apply to cluster config {config.name!r} (its parts run on MPI ranks)"
            )
    return run_cluster_bench(BenchRequest(
        config, size, settings, args.frames, args.warmup,
        load_model=lambda: load_model_showing_progress(args, progress),
        cameras=lambda model: camera_sequence(camera_path, args.view, args.frame, fit=(model.tree, size)),
        json=args.json, csv=args.csv, progress=progress,
        rounds=args.rounds, baseline=args.baseline, max_slowdown=args.max_slowdown,
        finish=lambda result: _judged_exit(args, result, result.measured_s(), result.run.interrupted),
    ))  # fmt: skip


def _print_samples(result, idle: bool) -> None:
    """How many samples the displayed frames had (anti-aliasing only)."""
    from parrender.measure.antialias import sample_counts

    aa = result.settings.get("aa", 1)
    if aa < 2 or not result.frames:
        return
    counts = sample_counts(result.frames)
    if idle:
        full = sum(1 for n in counts["samples"] if n >= aa)
        print(
            f"idle anti-aliasing (up to {aa} samples): displayed frames had median {counts['median']:g} samples "
            f"(min {counts['min']}, max {counts['max']}); {full} of {len(result.frames)} had all {aa}; "
            f"{counts['rendered_frames']} rendered a sample"
        )
    else:
        print(
            f"anti-aliasing: every displayed frame averages {counts['median']:g} jittered samples "
            "(frame and stage times are per displayed frame)"
        )


def _write_outputs(args, result) -> None:
    """The ``--json`` and ``--csv`` files of a run (complete or not)."""
    from parrender.measure.bench_text import write_csv
    from parrender.measure.run import write_outputs

    write_outputs(result, args.json, args.csv, write_csv)
