"""Argument helpers shared by the subcommands: model, size, view, knobs, output paths, ``--require-gpu``.

The knob flags come from the knob registry (``parrender.knobs``): each knob's flag, choices or
range and help text are defined there once.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
from pathlib import Path

from parrender import knobs
from parrender.text import printable

MODEL_HELP = (
    "PLY file, or 'synth:NAME[:TRIANGLES][:key=value...]' (asteroid, sphere, torus_knot, blob, terrain); "
    "default: the built-in ~500k-triangle model"
)
MAX_SIDE = 16384
"""Largest output width or height."""
DEFAULT_FRAMES = 100
DEFAULT_WARMUP = 3
VIEW_DISTANCE = (
    "distance from the model's centre in normalized model units, in which the model's longest side "
    "spans 2 (without --view the camera stands where the bounding sphere just fills the view: "
    "2.6 to 4.5 at 16:9, as bench prints)"
)
"""What ``--view``'s distance means, written once: the mesh is normalized so its bounding box is
centred on the origin with the longest side from -1 to 1 (``mesh.geometry.normalization_for``),
and the orbit camera stands that far from the origin (``render.camera.Camera.orbit``)."""
VIEW_HELP = f"orbit camera AZIMUTH,ELEVATION,DISTANCE: azimuth and elevation in degrees, {VIEW_DISTANCE}"
CAMERA_PATH_HELP = "eqPly camera path file, or a shipped path's name (fly-past; parrender --help lists them)"
REQUIRE_GPU_HELP = (
    "refuse to run (exit 2) when a context is a software rasterizer (llvmpipe, softpipe, ...): "
    "timings then measure the CPU, not a GPU"
)


def parse_size(text: str) -> tuple[int, int]:
    """Parse ``WIDTHxHEIGHT``."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if not (1 <= w <= MAX_SIDE and 1 <= h <= MAX_SIDE):
        raise argparse.ArgumentTypeError(f"width and height must be in [1, {MAX_SIDE}], got {text!r}")
    return w, h


def bounded(number, lo, hi, expected: str, unit: str = ""):
    """An argparse ``type`` reading a ``number`` (``int`` or ``float``) in ``[lo, hi]``; its errors say
    what was ``expected`` (e.g. "a port number") and the range, with ``unit`` after it."""

    def parse(text: str):
        try:
            value = number(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {printable(text)!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be in [{lo:g}, {hi:g}]{unit}, got {printable(text)}")
        return value

    return parse


def parse_view(text: str) -> tuple[float, float, float]:
    """Parse ``azimuth,elevation,distance`` (degrees, degrees, ``VIEW_DISTANCE``)."""
    try:
        a, e, d = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected AZIMUTH,ELEVATION,DISTANCE, got {printable(text)!r}"
        ) from None
    if not all(math.isfinite(v) for v in (a, e, d)):
        raise argparse.ArgumentTypeError(f"expected finite numbers, got {printable(text)!r}")
    if d <= 0:
        raise argparse.ArgumentTypeError(f"distance must be positive, got {d:g}")
    return a, e, d


def check_writable(path, flag: str, directory: bool = False) -> None:
    """Refuse, before any work, an output ``path`` that cannot be written (``fileio.OutputError``, a
    ``ValueError``: one line, exit 2).

    The same rule the writer applies (``fileio.check_output``): a file must be absent or a regular
    file (never a symlink, device, FIFO or folder) in an existing, writable folder. An output
    folder (``directory``: a report folder) is checked with its own entries
    (``measure.report.check_report_dir``): it may not exist yet, but ``images`` in it must be a
    folder and ``results.json`` etc. regular files.
    """
    if path is None:
        return
    if directory:
        from parrender.measure.report import check_report_dir

        check_report_dir(Path(path), flag)
        return
    from parrender import fileio

    fileio.check_output(path, flag)


# -- model ---------------------------------------------------------------------------------------
def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """The model argument and the kd-tree build options shared by every command that takes a model."""
    parser.add_argument("model", nargs="?", default=None, help=MODEL_HELP)
    parser.add_argument("--leaf-triangles", type=int, default=None, help="kd-tree leaf cap (default 21845)")
    parser.add_argument(
        "--axis-rule",
        choices=("longest", "rotate"),
        default=None,
        help="kd-tree split axis: longest box side (default) or rotating x, y, z",
    )
    parser.add_argument(
        "--no-cache", action="store_true", help="build the tree without reading or writing the cache"
    )
    parser.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="keep the kd-tree cache in DIR (default: $PARRENDER_CACHE_DIR, else $XDG_CACHE_HOME/parrender "
        "or ~/.cache/parrender); never beside the model unless DIR is its folder",
    )


def models_given_as_configs(args) -> None:
    """Apply the "model after -c" rule: where ``-c`` takes several configs (``compare -c db-2 2d-2
    my.ply``), the values that name models (``config.looks_like_model``: a ``.ply`` name, a
    ``synth:`` spec, a file that starts as a PLY) are the command's models, after those given
    before ``-c``. A command with one ``-c`` value refuses a model there (``config.resolve_config``).
    """
    from parrender.config import models_among

    configs = getattr(args, "config", None)
    if not isinstance(configs, list) or not isinstance(getattr(args, "model", None), list):
        return
    args.config, models = models_among(configs)
    args.model = [*args.model, *models]
    if not args.config:
        raise ValueError(
            "-c: no config given, only models (" + ", ".join(printable(m) for m in models) + "): "
            "give the models first, then -c CONFIG..."
        )


def build_params(args):
    """BuildParams from the command line."""
    from parrender.mesh.tree import BuildParams

    kwargs = {}
    if args.leaf_triangles is not None:
        kwargs["max_leaf_triangles"] = args.leaf_triangles
    if args.axis_rule is not None:
        kwargs["axis_rule"] = args.axis_rule
    return BuildParams(**kwargs)


def load_model_from_args(args):
    """Load (or build and cache) the model the arguments name."""
    from parrender.mesh.model import load_model

    return load_model(
        args.model, build_params(args), cache=not args.no_cache, cache_dir=getattr(args, "cache_dir", None)
    )


def load_model_showing_progress(args, progress) -> tuple:
    """``load_model_from_args`` with a status line on ``progress`` (a ``measure.run.Progress``)
    while it runs; returns the model and the seconds loading took."""
    import time

    try:
        progress.status("loading model (building the kd-tree if it is not cached)...")
        t0 = time.perf_counter()
        model = load_model_from_args(args)
        return model, time.perf_counter() - t0
    finally:
        progress.clear()


# -- knobs ---------------------------------------------------------------------------------------
def add_knob_arguments(parser: argparse.ArgumentParser, section: str) -> None:
    """One flag per knob of ``section`` (``knobs.RENDER`` or ``knobs.ENGINE``); None means not given."""
    for knob in knobs.KNOBS:
        if knob.section == section:
            parser.add_argument(knob.flag, dest=knob.name, **knob.cli_options())


def add_render_arguments(parser: argparse.ArgumentParser) -> None:
    """The render knobs' flags (shading, formats, culling, readback...), shared by render, bench, compare, trade."""
    add_knob_arguments(parser, knobs.RENDER)


def given_knobs(args, entries: tuple[knobs.Knob, ...]) -> dict:
    """The values the command line gave for the knobs ``entries`` (those left out are not in the dict)."""
    return {k.name: getattr(args, k.name) for k in entries if getattr(args, k.name, None) is not None}


def render_settings_from_args(args, **extra):
    """RenderSettings with the command-line choices (and ``extra`` fields) applied."""
    from parrender.render.renderer import RenderSettings

    chosen = given_knobs(args, knobs.RENDER_KNOBS)
    chosen.update(extra)
    return dataclasses.replace(RenderSettings(), **chosen)


def apply_engine_arguments(config, args):
    """``config`` with the engine knobs the command line gave replacing its ``[engine]`` values."""
    changes = given_knobs(args, knobs.ENGINE_KNOBS)
    if not changes:
        return config
    return dataclasses.replace(config, engine=dataclasses.replace(config.engine, **changes))


# -- balance -------------------------------------------------------------------------------------
def _demo_colors_choice(text: str) -> str:
    from parrender.render.levels import DEMO_COLORS

    if text not in DEMO_COLORS:
        raise argparse.ArgumentTypeError(
            f"expected {' or '.join(DEMO_COLORS)}, got {text!r} (the flag alone means workers; "
            "give the model before it, or write --demo-colors=workers)"
        )
    return text


def add_demo_colors_argument(parser: argparse.ArgumentParser) -> None:
    """``--demo-colors [workers|levels]``: each worker's part in its own colour (the flag alone), or
    each drawn node in the colour of its tree depth, which shows the detail cut."""
    parser.add_argument(
        "--demo-colors",
        nargs="?",
        const="workers",
        default=None,
        type=_demo_colors_choice,
        metavar="workers|levels",
        help="tint each worker's part with its own colour (alone or 'workers'), or with 'levels' paint "
        "every drawn node in the colour of its kd-tree depth: the detail cut of --lod-error made visible",
    )


def add_balance_arguments(parser: argparse.ArgumentParser, freeze: bool = True) -> None:
    """``--balance MODE`` (replaces the config's ``balance.mode``) and, for runs of many frames,
    ``--freeze-balance`` (the split moves during the warm-up only)."""
    from parrender.config import BALANCE_MODES

    parser.add_argument(
        "--balance",
        choices=BALANCE_MODES,
        default=None,
        help="load balancing of the root compound: none (the config's static split), load "
        "(Equalizer's load equalizer, from each frame's worker times) or tiles (the tile "
        "queue: workers pull screen tiles or kd-tree chunks each frame); default: the config's",
    )
    if freeze:
        parser.add_argument(
            "--freeze-balance",
            action="store_true",
            help="balance during the warm-up frames, then hold that split for the measured ones",
        )


def apply_balance_arguments(config, args):
    """``config`` with ``--balance`` replacing the ``balance.mode`` of its top-level ``[balance]`` and of
    every compound's own table (a ``ConfigError`` if the config cannot be balanced so)."""
    mode = getattr(args, "balance", None)
    if mode is None:
        return config
    return config.with_balance_mode(mode)


# -- runs ----------------------------------------------------------------------------------------
def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Frame count, warm-up, size and every knob's flag: what bench, compare and trade runs share."""
    parser.add_argument(
        "--frames", type=int, default=DEFAULT_FRAMES, help=f"frames to measure (default {DEFAULT_FRAMES})"
    )
    parser.add_argument(
        "--warmup",
        type=int,
        default=DEFAULT_WARMUP,
        help=f"frames rendered before measuring (JIT, shader and cache warm-up; default {DEFAULT_WARMUP})",
    )
    from parrender.decomp.compound import DEFAULT_SIZE

    parser.add_argument(
        "--size",
        type=parse_size,
        default=None,
        help=f"WIDTHxHEIGHT (default: the config's size, else {DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]})",
    )
    add_render_arguments(parser)
    add_knob_arguments(parser, knobs.ENGINE)


def check_run_arguments(args) -> None:
    """Refuse ``--frames`` < 1 and ``--warmup`` < 0, and output paths that cannot be written
    (shared by bench, compare and trade: a bad path fails before the run, not after it)."""
    for name, flag in (("json", "--json"), ("csv", "--csv"), ("plot", "--plot")):
        check_writable(getattr(args, name, None), flag)
    if getattr(args, "output", None) is not None:
        check_writable(args.output, "-o", directory=True)
    if args.frames < 1:
        raise ValueError(f"--frames must be at least 1, got {args.frames}")
    if args.warmup < 0:
        raise ValueError(f"--warmup must be >= 0, got {args.warmup}")


# -- camera --------------------------------------------------------------------------------------
def add_camera_arguments(parser: argparse.ArgumentParser) -> None:
    """Camera selection shared by render, bench, compare and trade."""
    parser.add_argument(
        "--view",
        type=parse_view,
        default=None,
        metavar="AZ,EL,DIST",
        help=VIEW_HELP,
    )
    parser.add_argument("--camera-path", type=Path, default=None, help=CAMERA_PATH_HELP)
    parser.add_argument("--frame", type=int, default=0, help="frame of the camera path or spin (default 0)")


# -- GPU -----------------------------------------------------------------------------------------
def add_require_gpu_argument(parser: argparse.ArgumentParser) -> None:
    """``--require-gpu`` (every command that renders has it)."""
    parser.add_argument("--require-gpu", action="store_true", help=REQUIRE_GPU_HELP)


def apply_require_gpu(args) -> None:
    """Put ``--require-gpu`` in force: through the environment, so spawned workers check their contexts too."""
    if getattr(args, "require_gpu", False):
        from parrender.render.context import REQUIRE_GPU_ENV

        os.environ[REQUIRE_GPU_ENV] = "1"
