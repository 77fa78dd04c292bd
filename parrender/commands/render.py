"""``parrender render``: one frame to a PNG, in-process or (with ``-c``) through the engine."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from parrender.commands.args import (
    add_balance_arguments,
    add_camera_arguments,
    add_demo_colors_argument,
    add_model_arguments,
    add_render_arguments,
    apply_balance_arguments,
    check_writable,
    load_model_from_args,
    parse_size,
    render_settings_from_args,
)
from parrender.commands.cameras import camera_from_args, read_camera_path
from parrender.measure.baseline import parse_share
from parrender.measure.expect import DEFAULT_MAX_OFF
from parrender.measure.quality import OFF_THRESHOLD
from parrender.stopping import report_stopped

NAME = "render"
RENDERS = True
DEFAULT_OUTPUT = Path("frame.png")
"""The PNG written without ``-o`` (in the current folder); the line printed says so."""
BALANCE_SETTLE_FRAMES = 10
"""Frames of the same camera rendered before the written one when the config balances: the load
equalizer's tests converge within 10 frames, so the picture shows the settled split."""


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``render`` to the command line."""
    from parrender.decomp.compound import DEFAULT_SIZE

    parser = subparsers.add_parser(
        "render",
        help="render one frame to a PNG",
        description="Render one frame, in-process, or through the engine with -c CONFIG.",
    )
    add_model_arguments(parser)
    parser.add_argument(
        "-o",
        "--output",
        type=Path,
        default=None,
        help=f"PNG to write (default: {DEFAULT_OUTPUT} in the current folder); the path written is printed",
    )
    parser.add_argument(
        "-c", "--config", default=None, help="decomposition config (file or shipped name, e.g. db-2)"
    )
    parser.add_argument(
        "--size",
        type=parse_size,
        default=DEFAULT_SIZE,
        help=f"WIDTHxHEIGHT (default {DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]})",
    )
    parser.add_argument(
        "--depth", type=Path, default=None, help="also write the depth buffer as .npy (no -c)"
    )
    add_demo_colors_argument(parser)
    add_camera_arguments(parser)
    add_render_arguments(parser)
    # one frame: the balancer settles over BALANCE_SETTLE_FRAMES of the same camera first, so
    # there is no warm-up after which to freeze it
    add_balance_arguments(parser, freeze=False)
    parser.add_argument(
        "--expect",
        type=Path,
        default=None,
        metavar="GOLDEN.png",
        help="compare the frame with a golden image; exit 1 (with a diff heat map beside -o) when off",
    )
    parser.add_argument(
        "--max-off",
        type=parse_share,
        default=DEFAULT_MAX_OFF,
        metavar="SHARE",
        help=f"share of pixels allowed off (a channel differs by >= {OFF_THRESHOLD}) for --expect "
        f"(default {DEFAULT_MAX_OFF * 100:g}%%)",
    )
    return parser


def _expect(args, image) -> int:
    """With ``--expect``: compare the written frame with the golden image (0 matches, 1 off)."""
    if args.expect is None:
        return 0
    from parrender.measure.expect import OFF_EXIT, compare_with_golden

    outcome = compare_with_golden(image[..., :3], args.golden, args.expect, args.output, args.max_off)
    print(outcome.text(args.expect))
    if not outcome.passed:
        print(f"parrender: frame off: {outcome.text(args.expect)}", file=sys.stderr)
        return OFF_EXIT
    return 0


def run(args) -> int:
    """Render one frame to a PNG, in-process or (with -c) through the engine, or with a cluster config
    under ``mpiexec`` across the ranks (rank 0 writes it; only rank 0 reports a bad input)."""
    from parrender.cluster.launch import quiet_off_root

    return quiet_off_root(_run, args)


def wrote_line(args, details: str) -> str:
    """The line ``render`` prints once the PNG is written: its path (absolute when ``-o`` was left
    out, with a note that it is the default) and ``details`` of the frame."""
    if args.output_is_default:
        return f"wrote {args.output.absolute()} ({details}; the default output: -o PATH writes elsewhere)"
    return f"wrote {args.output} ({details})"


def _run(args) -> int:
    from parrender.render.accumulate import render_accumulated
    from parrender.render.levels import demo_color_mode, sum_levels
    from parrender.render.single import render_frame, write_png

    args.output_is_default = args.output is None
    if args.output_is_default:
        args.output = DEFAULT_OUTPUT
    if args.depth is not None and args.depth.suffix != ".npy":
        args.depth = args.depth.with_name(args.depth.name + ".npy")  # the name np.save would have used
    check_writable(args.output, "-o")
    check_writable(args.depth, "--depth")
    if args.expect is not None:
        from parrender.measure.expect import diff_path, load_golden

        check_writable(diff_path(args.output), "--expect (its heat map)")
        args.golden = load_golden(args.expect)  # a bad golden fails before the model loads
    if args.balance is not None and args.config is None:
        raise ValueError("--balance balances the engine's workers: give a config with -c")
    camera_path = read_camera_path(args)  # a bad camera path fails before the model loads
    if args.config is not None:
        from parrender.cluster.launch import launched_rank, refuse_mpi_for_plain_config
        from parrender.config import resolve_config

        config = apply_balance_arguments(resolve_config(args.config), args)
        refuse_mpi_for_plain_config(config)
        if config.cluster is not None and launched_rank() is not None:
            if args.expect is not None:
                raise ValueError(
                    "--expect compares a frame of this process: it does not apply across MPI ranks"
                )
            return _render_across_ranks(args, config, camera_path)
    model = load_model_from_args(args)
    camera = camera_from_args(args, model.tree, camera_path)
    color_mode = {"color_mode": demo_color_mode(args.demo_colors)} if args.demo_colors else {}
    settings = render_settings_from_args(args, **color_mode)
    if args.config is None:
        if settings.aa > 1:
            if args.depth is not None:
                raise ValueError("--depth writes one sample's depth: it cannot go with --aa > 1")

            def sample(jitter):
                frame = render_frame(model.tree, camera, size=args.size, settings=settings, jitter=jitter)
                return frame.color, frame.result

            color, results = render_accumulated(sample, settings.aa)
            write_png(args.output, color)
            print(wrote_line(args, f"{args.size[0]}x{args.size[1]}, {settings.aa} samples a pixel"))
            drawn = results[0]  # the legend counts the first sample's draw
            _print_legend(settings, drawn.level_nodes, drawn.level_triangles, "drawn (first sample)")
            return _expect(args, color)
        frame = render_frame(model.tree, camera, size=args.size, settings=settings)
        write_png(args.output, frame.color)
        if args.depth is not None:
            from parrender import fileio

            fileio.write_npy(args.depth, frame.depth)
        print(
            wrote_line(
                args, f"{args.size[0]}x{args.size[1]}, {frame.result.triangle_count:,} triangles drawn"
            )
        )
        _print_legend(settings, frame.result.level_nodes, frame.result.level_triangles, "drawn")
        return _expect(args, frame.color)
    from parrender.measure.antialias import AntiAliased
    from parrender.parallel.pipeline import open_engine

    if args.depth is not None:
        raise SystemExit("parrender: error: --depth is only available without -c (the engine outputs colour)")
    with open_engine(config, model, size=args.size, settings=settings) as engine:
        if engine.equalizer is not None:
            for _ in range(BALANCE_SETTLE_FRAMES):
                engine.render(camera, copy=False)
        # the master averages the engine's jittered frames (the config may pin [render] aa)
        target = AntiAliased(engine, engine.settings.aa) if engine.settings.aa > 1 else engine
        image = target.render(camera)
        timings = target.last_timings
    write_png(args.output, image)
    print(
        wrote_line(
            args,
            f"{args.size[0]}x{args.size[1]}, config {config.name}, {engine.plan.worker_count} workers, "
            f"{timings.samples} sample{'s' if timings.samples > 1 else ''} a pixel, "
            f"frame {timings.total * 1000:.1f} ms, start-up {engine.startup_s:.2f} s",
        )
    )
    drew = [w for w in timings.workers if w is not None]
    whose = f"drawn, summed over the {engine.plan.worker_count} workers' tasks" + (
        f" and {timings.samples} samples" if timings.samples > 1 else ""
    )
    _print_legend(
        engine.settings,
        sum_levels(w.level_nodes for w in drew),
        sum_levels(w.level_triangles for w in drew),
        whose,
    )
    return _expect(args, image)


def _print_legend(settings, level_nodes, level_triangles, whose: str) -> None:
    """Under ``--demo-colors levels``: which colour each tree depth has, and what the frame drew there."""
    if settings.color_mode != "levels":
        return
    from parrender.render.levels import legend_lines

    print("\n".join(legend_lines(level_nodes, level_triangles, settings.lod_error, whose)))


def _render_across_ranks(args, config, camera_path) -> int:
    """A cluster config under ``mpiexec``: every rank renders its part, the ranks composite with the
    config's strategy, and rank 0 writes the PNG (``cluster.launch``, ``cluster.rank``)."""
    import sys
    import time

    import numpy as np

    from parrender.cluster.launch import started
    from parrender.cluster.rank import INTERRUPTED_EXIT, RankLoop
    from parrender.decomp.compound import output_size
    from parrender.render.single import write_png

    settings = render_settings_from_args(args)
    for flag, given in (
        ("--depth", args.depth is not None),
        ("--demo-colors", args.demo_colors),
        ("--aa N > 1", config.render.apply(settings).aa > 1),
    ):
        if given:
            raise ValueError(
                f"{flag} does not apply to cluster config {config.name!r} (its parts run on MPI ranks)"
            )

    def load():
        t0 = time.perf_counter()
        return load_model_from_args(args), time.perf_counter() - t0

    size = output_size(config, args.size)
    with started(config, size, settings, load) as setup:
        loop = RankLoop.for_setup(config, setup)  # its load equalizer settles first, as the engine's
        if setup.comm.rank != 0:
            return loop.follow()
        camera = camera_from_args(args, setup.model.tree, camera_path)
        frames = []
        run = loop.drive(
            1,
            BALANCE_SETTLE_FRAMES if loop.balancer is not None else 0,
            lambda index: camera,
            on_image=lambda index, image: frames.append(image.copy()),
        )
        if run.interrupted or not frames:
            report_stopped()
            sys.stdout.flush()
            loop.end_interrupted()
            return INTERRUPTED_EXIT
        height, width = frames[0].shape
        write_png(args.output, frames[0].view(np.uint8).reshape(height, width, 4))
        print(
            wrote_line(
                args,
                f"{width}x{height}, config {config.name}, {setup.comm.size} ranks, "
                f"{setup.strategy_name} between them, frame {run.frames[0].wall * 1000:.1f} ms",
            )
        )
    return 0
