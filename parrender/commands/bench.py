"""``parrender bench``: frame-rate benchmark of one (model, config), after eqPly's statistics line.

The command prints eqPly's line ``<ms> ms for <n> frames @ <fps> FPS`` (wall time of the measured
frames, so its FPS is a mean) and then medians and 95th percentiles per stage and per worker
(``measure.summary`` defines them), taken from the engine's ``FrameTimings``. ``--no-engine``
renders whole frames in this process with one reused context (``measure.inprocess``: no workers,
no shared memory, no compositing) so that the engine's own cost shows.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from parrender import knobs
from parrender.commands.args import (
    add_balance_arguments,
    add_camera_arguments,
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
from parrender.measure.summary import OVERHEAD_DEFINITION
from parrender.stopping import report_stopped

NAME = "bench"
RENDERS = True
INTERRUPTED_EXIT = 130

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
    parser.add_argument(
        "--demo-colors", action="store_true", help="tint each worker's part with its own colour"
    )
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
    from parrender.measure.bench_text import format_report
    from parrender.measure.benchmark import run_benchmark
    from parrender.measure.run import Progress
    from parrender.parallel.engine import WorkerError

    progress = Progress()
    check_run_arguments(args)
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

    model, load_s = load_model_showing_progress(args, progress)
    camera_at, camera_desc = camera_sequence(camera_path, args.view, args.frame, fit=(model.tree, size))
    try:
        result = run_benchmark(
            model, config, size, settings, args.frames, args.warmup, camera_at, camera_desc,
            engine=not args.no_engine, demo_colors=args.demo_colors, progress=progress, load_s=load_s,
            freeze_balance=args.freeze_balance, idle_aa=args.idle_aa,
        )  # fmt: skip
    except WorkerError as exc:
        # a worker died mid-run: keep what was measured, as Ctrl-C does, then fail with its message
        # (a run that never measured a frame, e.g. one whose workers failed to start, writes nothing)
        partial = getattr(exc, "partial_result", None)
        if partial is not None and partial.frames:
            _write_outputs(args, partial)
        raise
    print(format_report(result))
    _print_samples(result, args.idle_aa)
    _write_outputs(args, result)
    if result.interrupted:
        report_stopped()
        return INTERRUPTED_EXIT
    return 0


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
