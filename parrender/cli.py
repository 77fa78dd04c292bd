"""The ``parrender`` command line: ``info``, ``render`` and ``devices`` here; ``bench``, ``compare`` and ``trade`` next to their code.

Every expected failure (bad PLY, bad config, no EGL, a worker dying) prints one line
``parrender: error: ...`` and exits 2; Ctrl-C exits 130, SIGTERM 143 (both after writing partial results). Set ``PARRENDER_DEBUG=1`` for tracebacks.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

from parrender.text import printable

MODEL_HELP = (
    "PLY file, or 'synth:NAME[:TRIANGLES][:key=value...]' (asteroid, sphere, torus_knot, blob, terrain); "
    "default: the built-in ~500k-triangle model"
)


def parse_size(text: str) -> tuple[int, int]:
    """Parse ``WIDTHxHEIGHT``."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if not (1 <= w <= 16384 and 1 <= h <= 16384):
        raise argparse.ArgumentTypeError(f"width and height must be in [1, 16384], got {text!r}")
    return w, h


SURFACE_NAMES = {0: "open", 1: "closed", -1: "closed (wound clockwise)"}
"""``KdTree.closed_surface`` as ``info`` reports it."""


def parse_view(text: str) -> tuple[float, float, float]:
    """Parse ``azimuth,elevation,distance`` (degrees, degrees, model radii)."""
    try:
        a, e, d = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected AZIMUTH,ELEVATION,DISTANCE, got {printable(text)!r}") from None
    if not all(math.isfinite(v) for v in (a, e, d)):
        raise argparse.ArgumentTypeError(f"expected finite numbers, got {printable(text)!r}")
    if d <= 0:
        raise argparse.ArgumentTypeError(f"distance must be positive, got {d:g}")
    return a, e, d


def check_writable(path, flag: str, directory: bool = False) -> None:
    """Refuse, before any work, an output ``path`` that cannot be written (``ValueError``, one line).

    A file needs an existing, writable folder and must not be a folder itself; an output folder
    (``directory``) is created later, so its nearest existing ancestor must be writable.
    """
    if path is None:
        return
    target = Path(path)
    if directory:
        if target.exists() and not target.is_dir():
            raise ValueError(f"{flag} {printable(str(target))}: exists and is not a folder")
        probe = target
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
        if not os.access(probe, os.W_OK | os.X_OK):
            raise ValueError(f"{flag} {printable(str(target))}: cannot create or write there ({probe} is not writable)")
        return
    if target.is_dir():
        raise ValueError(f"{flag} {printable(str(target))}: is a folder, expected a file name")
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise ValueError(f"{flag} {printable(str(target))}: folder {printable(str(folder))} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK) or (target.exists() and not os.access(target, os.W_OK)):
        raise ValueError(f"{flag} {printable(str(target))}: not writable")


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings as one line, ``parrender: warning: ...`` (no source line of parrender's own code)."""
    text = str(message).strip().splitlines()[0] if str(message).strip() else category.__name__
    print(f"parrender: warning: {printable(text)}", file=sys.stderr if file is None else file)


def parse_min_leaf_pixels(text: str) -> float:
    """Parse ``--min-leaf-pixels``: a finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of pixels, got {text!r}") from None
    if not (value >= 0.0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """The model argument and the kd-tree build options shared by every command that takes a model."""
    parser.add_argument("model", nargs="?", default=None, help=MODEL_HELP)
    parser.add_argument("--leaf-triangles", type=int, default=None, help="kd-tree leaf cap (default 21845)")
    parser.add_argument("--axis-rule", choices=("longest", "rotate"), default=None,
                        help="kd-tree split axis: longest box side (default) or rotating x, y, z")
    parser.add_argument("--no-cache", action="store_true", help="build the tree without reading or writing the cache")


def add_render_arguments(parser: argparse.ArgumentParser) -> None:
    """Shading and framebuffer options shared by render, bench and compare."""
    from parrender.config import DRAW_ORDERS, READBACK_MODES

    parser.add_argument("--shading", choices=("flat", "gouraud", "phong"), default=None)
    parser.add_argument("--depth-format", choices=("depth24", "depth32f"), default=None)
    parser.add_argument("--backface-cull", action=argparse.BooleanOptionalAction, default=None,
                        help="cull back faces (default off: scans are open surfaces)")
    parser.add_argument("--draw-mode", choices=("indirect", "base_vertex"), default=None)
    parser.add_argument("--cull-closed", action=argparse.BooleanOptionalAction, default=None,
                        help="skip the never-visible back faces of closed models seen from outside (default on)")
    parser.add_argument("--draw-order", choices=DRAW_ORDERS, default=None,
                        help="visible leaves nearest first (default: early depth rejection) or in leaf order")
    parser.add_argument("--readback", choices=READBACK_MODES, default=None,
                        help="pixels straight into shared memory (default) or through pixel-buffer objects")
    parser.add_argument("--position-format", choices=("float32", "unorm16"), default=None,
                        help="vertex positions: float32 (default) or 16 bits relative to each leaf's box")
    parser.add_argument("--normal-format", choices=("float32", "oct16", "oct8"), default=None,
                        help="vertex normals: float32 (default) or octahedral 2 x 16 / 2 x 8 bits")
    parser.add_argument("--min-leaf-pixels", type=parse_min_leaf_pixels, default=None, metavar="K",
                        help="skip leaves whose bounding sphere projects under K pixels (default 0: none)")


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

    return load_model(args.model, build_params(args), cache=not args.no_cache)


def render_settings_from_args(args, **extra):
    """RenderSettings with the command-line choices applied."""
    import dataclasses

    from parrender.render.renderer import RenderSettings

    chosen = {
        "shading": args.shading, "depth_format": args.depth_format,
        "backface_cull": args.backface_cull, "draw_mode": args.draw_mode,
        # getattr: commands built without add_render_arguments' newer flags still work
        "position_format": getattr(args, "position_format", None),
        "normal_format": getattr(args, "normal_format", None),
        "min_leaf_pixels": getattr(args, "min_leaf_pixels", None),
        "readback": getattr(args, "readback", None),
        "draw_order": getattr(args, "draw_order", None),
        "cull_closed": getattr(args, "cull_closed", None),
    }  # fmt: skip
    chosen.update(extra)
    return dataclasses.replace(RenderSettings(), **{k: v for k, v in chosen.items() if v is not None})


# -- info ----------------------------------------------------------------------------------------
def cmd_info(args) -> int:
    """Print counts, bounds, normalization, tree shape and timings of a model, and what of a PLY file
    the reader skipped; for a PLY with nothing to draw (a point cloud), what the file holds."""
    import numpy as np

    from parrender.mesh.model import NoTrianglesError

    try:
        model = load_model_from_args(args)
    except NoTrianglesError as e:
        return _info_without_triangles(args, e)
    tree = model.tree
    tris = tree.leaf_index_count // 3
    verts = tree.leaf_vertex_count
    lo = tree.normalization.to_world(np.asarray(tree.node_lo[0], dtype=np.float64))
    hi = tree.normalization.to_world(np.asarray(tree.node_hi[0], dtype=np.float64))
    info = {
        "model": model.name,
        "source": model.source,
        "source_vertices": model.source_vertices,
        "source_triangles": model.source_triangles,
        "drawable": True,
        "tree_vertices": tree.vertex_count,
        "tree_triangles": tree.triangle_count,
        "has_colors": tree.has_colors,
        "surface": SURFACE_NAMES[tree.closed_surface],
        "world_bounds": [lo.tolist(), hi.tolist()],
        "normalization": {"center": list(tree.normalization.center), "scale": tree.normalization.scale},
        "tree": {
            "nodes": tree.node_count,
            "leaves": tree.leaf_count,
            "depth": tree.depth(),
            "axis_rule": tree.params.axis_rule,
            "max_leaf_triangles": tree.params.max_leaf_triangles,
            "leaf_triangles": _stats(tris),
            "leaf_vertices": _stats(verts),
            "vertex_duplication": tree.vertex_count / max(model.source_vertices, 1),
        },
        "timings_s": model.timings,
        "cache": {"path": str(model.cache_path) if model.cache_path else None, "hit": model.cache_hit,
                  "verified": model.verified},
        "content_hash": model.content_hash,
        "comments": model.comments,
        "skipped": _skipped_json(_ply_header(model.source)),
    }
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    t = info["tree"]
    print(f"model        {info['model']}  ({printable(info['source'])})")
    print(f"source       {model.source_vertices:,} vertices, {model.source_triangles:,} triangles"
          f"{', colors' if tree.has_colors else ''}, {info['surface']} surface"
          f"{' (back faces skipped when seen from outside)' if tree.closed_surface else ''}")
    print(f"tree         {tree.vertex_count:,} vertices ({t['vertex_duplication']:.3f}x, duplicated at leaf borders), "
          f"{tree.triangle_count:,} triangles")
    print(f"bounds       min {_fmt3(lo)}  max {_fmt3(hi)}")
    print(f"normalized   center {_fmt3(tree.normalization.center)}  scale {tree.normalization.scale:.9g}")
    print(f"kd-tree      {t['nodes']} nodes, {t['leaves']} leaves, depth {t['depth']}, axis {t['axis_rule']}, "
          f"leaf cap {t['max_leaf_triangles']:,} triangles")
    for label, key in (("leaf tris", "leaf_triangles"), ("leaf verts", "leaf_vertices")):
        s = t[key]
        print(f"{label:<12} min {s['min']:,}  median {s['median']:,.0f}  mean {s['mean']:,.1f}  max {s['max']:,}")
    times = "  ".join(f"{k.removesuffix('_s')} {v * 1000:.1f} ms" for k, v in model.timings.items())
    print(f"timings      {times}")
    hit = "hit" if model.cache_hit else "built"
    print(f"cache        {model.cache_path or 'disabled'} ({hit}{', verified ' + model.verified if model.verified else ''})")
    _print_skipped(info["skipped"])
    for comment in model.comments[:5]:
        print(f"comment      {printable(comment)}")
    return 0


def _ply_header(source: str):
    """The header of the PLY file a loaded model came from (None for a synthetic model).

    Read again rather than kept from loading: on a cache hit the PLY body is never read, and the
    header (a few KiB) is all that what-was-skipped needs.
    """
    from parrender.mesh.ply import read_ply_header

    if source == "default" or source.startswith("synth:"):
        return None
    return read_ply_header(source)


def _skipped_json(header) -> dict:
    """``{"elements": [{name, count}], "properties": [{element, name, type}]}``: what the PLY reader
    does not use (both lists empty for a synthetic model or a file it uses whole)."""
    from parrender.mesh.ply import unused_parts

    if header is None:
        return {"elements": [], "properties": []}
    unused = unused_parts(header)
    return {
        "elements": [{"name": e.name, "count": e.count} for e in unused.elements],
        "properties": [{"element": el, "name": p.name, "type": ("list " if p.is_list else "") + p.type}
                       for el, p in unused.properties],
    }


def _print_skipped(skipped: dict) -> None:
    """The ``skipped`` line of ``info``'s text (none when nothing is skipped)."""
    parts = []
    if skipped["elements"]:
        parts.append("elements " + ", ".join(f"{e['name']} ({e['count']:,})" for e in skipped["elements"]))
    by_element: dict[str, list[str]] = {}
    for p in skipped["properties"]:
        by_element.setdefault(p["element"], []).append(p["name"])
    parts += [f"{el} properties {', '.join(names)}" for el, names in by_element.items()]
    if parts:
        print(f"skipped      {printable('; '.join(parts), 2000)}")


def _info_without_triangles(args, error) -> int:
    """``info`` for a PLY that holds no triangles: what is in it (exit 0, where render and bench refuse)."""
    import numpy as np

    mesh, header = error.mesh, error.header
    lo = hi = None
    if mesh.vertex_count:
        lo, hi = np.min(mesh.positions, axis=0), np.max(mesh.positions, axis=0)
    skipped = _skipped_json(header)
    skipped_names = {e["name"] for e in skipped["elements"]}
    info = {
        "model": mesh.name,
        "source": str(error.path),
        "source_vertices": mesh.vertex_count,
        "source_triangles": 0,
        "drawable": False,
        "elements": [{"name": e.name, "count": e.count} for e in header.elements],
        "world_bounds": None if lo is None else [lo.tolist(), hi.tolist()],
        "comments": mesh.comments,
        "skipped": skipped,
    }
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    used = ", ".join(f"{e.name} ({e.count:,})" for e in header.elements if e.name not in skipped_names)
    print(f"model        {info['model']}  ({printable(info['source'])})")
    print(f"source       {mesh.vertex_count:,} vertices, no triangles: nothing to draw "
          "(render and bench need triangles: faces or tristrips)")
    print(f"used         {printable(used, 2000)}")
    if lo is not None:
        print(f"bounds       min {_fmt3(lo)}  max {_fmt3(hi)}")
    _print_skipped(skipped)
    for comment in mesh.comments[:5]:
        print(f"comment      {printable(comment)}")
    return 0


def _stats(values) -> dict:
    import numpy as np

    values = np.asarray(values)
    if values.size == 0:
        return {"min": 0, "median": 0, "mean": 0.0, "max": 0}
    return {"min": int(values.min()), "median": float(np.median(values)), "mean": float(values.mean()),
            "max": int(values.max())}


def _fmt3(v) -> str:
    return "(" + ", ".join(f"{float(x):.6g}" for x in v) + ")"


# -- render --------------------------------------------------------------------------------------
def read_camera_path(args):
    """The ``--camera-path`` file, loaded (None without one); read once, before the model, so a bad file fails first."""
    from parrender.render.camera import load_camera_path

    return load_camera_path(args.camera_path) if args.camera_path is not None else None


def camera_from_args(args, tree=None, camera_path=None):
    """The camera of ``--view`` or the loaded ``camera_path`` at ``--frame`` (default: the spin's
    frame, with the bounding sphere of ``tree`` fitted to the ``--size`` view)."""
    from parrender.render.camera import Camera, fit_distance, spin_camera

    if camera_path is not None:
        return camera_path.camera_at(args.frame)
    if args.view is not None:
        azimuth, elevation, distance = args.view
        return Camera.orbit(azimuth, elevation, distance)
    if tree is None:
        return spin_camera(args.frame)
    return spin_camera(args.frame, distance=fit_distance(tree, args.size[0] / args.size[1]))


def cmd_render(args) -> int:
    """Render one frame to a PNG, in-process or (with -c) through the engine."""
    import numpy as np

    from parrender.render.single import render_frame, write_png

    check_writable(args.output, "-o")
    check_writable(args.depth, "--depth")
    camera_path = read_camera_path(args)  # a bad camera path fails before the model loads
    model = load_model_from_args(args)
    camera = camera_from_args(args, model.tree, camera_path)
    settings = render_settings_from_args(args, **({"color_mode": "demo"} if args.demo_colors else {}))
    if args.config is None:
        frame = render_frame(model.tree, camera, size=args.size, settings=settings)
        write_png(args.output, frame.color)
        if args.depth is not None:
            np.save(args.depth, frame.depth)
        print(f"wrote {args.output} ({args.size[0]}x{args.size[1]}, {frame.result.triangle_count:,} triangles drawn)")
        return 0
    from parrender.config import resolve_config
    from parrender.parallel.engine import Engine

    if args.depth is not None:
        raise SystemExit("parrender: error: --depth is only available without -c (the engine outputs colour)")
    config = resolve_config(args.config)
    with Engine(config, model, size=args.size, settings=settings) as engine:
        image = engine.render(camera)
        timings = engine.last_timings
    write_png(args.output, image)
    print(f"wrote {args.output} ({args.size[0]}x{args.size[1]}, config {config.name}, "
          f"{engine.plan.worker_count} workers, frame {timings.total * 1000:.1f} ms, start-up {engine.startup_s:.2f} s)")
    return 0


# -- devices -------------------------------------------------------------------------------------
def cmd_devices(args) -> int:
    """List the EGL devices (GPUs and software rasterizers) with their DRM nodes, CUDA ids and GL strings."""
    from parrender.render.devices import format_listing, list_devices

    listing = list_devices(probe=not args.no_gl)
    if args.json:
        print(json.dumps(listing.to_json(), indent=2))
    else:
        print(format_listing(listing))
    return 0


REQUIRE_GPU_COMMANDS = ("render", "bench", "compare", "trade")
REQUIRE_GPU_HELP = ("refuse to run (exit 2) when a context is a software rasterizer (llvmpipe, softpipe, ...): "
                    "timings then measure the CPU, not a GPU")


def add_require_gpu_argument(subparsers) -> None:
    """Give every rendering subcommand ``--require-gpu`` (also those defined in other modules)."""
    for name in REQUIRE_GPU_COMMANDS:
        parser = subparsers.choices.get(name)
        if parser is not None:
            parser.add_argument("--require-gpu", action="store_true", help=REQUIRE_GPU_HELP)


def apply_require_gpu(args) -> None:
    """Put ``--require-gpu`` in force: through the environment, so spawned workers check their contexts too."""
    if getattr(args, "require_gpu", False):
        from parrender.render.context import REQUIRE_GPU_ENV

        os.environ[REQUIRE_GPU_ENV] = "1"


def add_camera_arguments(parser: argparse.ArgumentParser) -> None:
    """Camera selection shared by render, bench and compare."""
    parser.add_argument("--view", type=parse_view, default=None, metavar="AZ,EL,DIST",
                        help="orbit camera: azimuth and elevation in degrees, distance in model radii")
    parser.add_argument("--camera-path", type=Path, default=None, help="eqPly camera path file")
    parser.add_argument("--frame", type=int, default=0, help="frame of the camera path or spin (default 0)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(prog="parrender", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    info = sub.add_parser("info", help="model, kd-tree and cache statistics",
                          description="Load (or build and cache) a model and print its statistics.")
    add_model_arguments(info)
    info.add_argument("--json", action="store_true", help="print JSON instead of text")
    info.set_defaults(func=cmd_info)

    render = sub.add_parser("render", help="render one frame to a PNG",
                            description="Render one frame, in-process, or through the engine with -c CONFIG.")
    add_model_arguments(render)
    render.add_argument("-o", "--output", type=Path, default=Path("frame.png"), help="PNG to write")
    render.add_argument("-c", "--config", default=None, help="decomposition config (file or shipped name, e.g. db-2)")
    render.add_argument("--size", type=parse_size, default=(1280, 720), help="WIDTHxHEIGHT (default 1280x720)")
    render.add_argument("--depth", type=Path, default=None, help="also write the depth buffer as .npy (no -c)")
    render.add_argument("--demo-colors", action="store_true", help="tint each worker's part with its own colour")
    add_camera_arguments(render)
    add_render_arguments(render)
    render.set_defaults(func=cmd_render)

    for register in _extra_commands():
        register(sub)

    devices = sub.add_parser(
        "devices", help="list the EGL devices (GPUs, software rasterizers)",
        description="List the EGL devices a context can be created on (EGL_EXT_device_enumeration): index "
                    "(a config's device key), extensions, DRM nodes, CUDA device id, and GL vendor/renderer/version "
                    "from a context made on each in a fresh process.",
    )  # fmt: skip
    devices.add_argument("--json", action="store_true", help="print JSON instead of the table")
    devices.add_argument("--no-gl", action="store_true",
                         help="only ask EGL; create no GL context (no renderer strings)")
    devices.set_defaults(func=cmd_devices)
    add_require_gpu_argument(sub)
    return parser


def _extra_commands():
    """Subcommands defined next to the code they drive (imported only when the parser is built)."""
    from parrender import bench, report, trade

    return [bench.register_cli, report.register_cli, trade.register_cli]


def expected_errors() -> tuple[type[BaseException], ...]:
    """Exceptions that mean bad input or environment, reported in one line."""
    from parrender.config import ConfigError
    from parrender.mesh.cache import CacheError
    from parrender.mesh.ply import PlyError
    from parrender.parallel.engine import EngineError
    from parrender.render.camera import CameraPathError
    from parrender.render.context import ContextError
    from parrender.render.devices import DeviceError

    return (PlyError, ConfigError, CacheError, EngineError, CameraPathError, ContextError, DeviceError,
            FileNotFoundError, PermissionError, IsADirectoryError, ValueError)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``parrender`` console script."""
    import warnings

    shown, warnings.showwarning = warnings.showwarning, _show_warning
    try:
        return _run(argv)
    finally:
        warnings.showwarning = shown


class _Termination:
    """SIGTERM (a job scheduler, ``timeout``, ``kill``) stops a run as Ctrl-C does, then exits 143.

    The handler raises ``KeyboardInterrupt``, so every command's interrupt path (stop the workers,
    release shared memory, write the partial results with ``complete: false``) runs unchanged;
    ``main`` then reports 143 instead of 130.
    """

    def __init__(self) -> None:
        self.received = False

    def __call__(self, signum, frame) -> None:
        self.received = True
        raise KeyboardInterrupt

    def exit_code(self, code: int) -> int:
        if self.received and code == 130:
            print("parrender: terminated", file=sys.stderr)
            return 143
        return code


def _run(argv: list[str] | None) -> int:
    import signal
    import threading

    termination = _Termination()
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, termination)
    try:
        return termination.exit_code(_run_command(argv))
    finally:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, previous)


def _run_command(argv: list[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        apply_require_gpu(args)
        code = args.func(args)
        sys.stdout.flush()  # a closed pipe shows up here, not in the interpreter's exit
        return code
    except KeyboardInterrupt:
        print("parrender: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (``parrender info | head``): stop quietly, as cat does; point stdout
        # at /dev/null so the interpreter's final flush does not raise again
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return 141
    except Exception as exc:  # noqa: BLE001 - filtered just below
        if os.environ.get("PARRENDER_DEBUG") or not isinstance(exc, expected_errors()):
            raise
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"parrender: error: {printable(message, 1000)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
