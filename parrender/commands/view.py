"""``parrender view``: watch and steer the engine live in a browser (``parrender.view``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from parrender.commands.args import (
    add_model_arguments,
    add_render_arguments,
    bounded,
    check_writable,
    load_model_from_args,
    parse_size,
    render_settings_from_args,
)

NAME = "view"
RENDERS = True
DEFAULT_PORT = 8000
DEFAULT_VIEW_SIZE = (1280, 720)
DEFAULT_MEASURE_S = 10.0


def _quality(text: str) -> int:
    from parrender.view.encode import (
        MAX_JPEG_QUALITY,
        MIN_JPEG_QUALITY,
    )  # the view's modules load only when it runs

    return bounded(int, MIN_JPEG_QUALITY, MAX_JPEG_QUALITY, "an integer")(text)


_port = bounded(int, 0, 65535, "a port number")
_seconds = bounded(float, 1.0, 3600.0, "seconds", " seconds")


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``view`` to the command line."""
    from parrender.view.encode import DEFAULT_JPEG_QUALITY

    parser = subparsers.add_parser(
        "view",
        help="watch and steer the engine live in a browser",
        description="Start the engine and a web server with one page: frames stream over a WebSocket; "
        "drag to orbit, right/middle drag to pan, wheel to zoom, h for the keys.",
    )
    add_model_arguments(parser)
    parser.add_argument(
        "-c", "--config", default="db-2", help="first decomposition (file or shipped name; default db-2)"
    )
    parser.add_argument(
        "--size",
        type=parse_size,
        default=DEFAULT_VIEW_SIZE,
        help=f"frame WIDTHxHEIGHT (default {DEFAULT_VIEW_SIZE[0]}x{DEFAULT_VIEW_SIZE[1]})",
    )
    parser.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; others need --token)"
    )
    parser.add_argument(
        "--port", type=_port, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT}; 0: any free one)"
    )
    parser.add_argument(
        "--token",
        nargs="?",
        const="random",
        default=None,
        help="require this token on every request (no value: a random one, printed in the URL)",
    )
    parser.add_argument(
        "--jpeg-quality",
        type=_quality,
        default=DEFAULT_JPEG_QUALITY,
        help=f"JPEG quality of moving frames (default {DEFAULT_JPEG_QUALITY}; q / Q change it live)",
    )
    shots = parser.add_mutually_exclusive_group()
    shots.add_argument(
        "--screenshot",
        type=Path,
        default=None,
        metavar="PNG",
        help="take a picture instead of serving: headless Chromium opens the page, waits until the "
        "first frame is painted, and the header bar and frame are written to PNG",
    )
    shots.add_argument(
        "--measure",
        type=_seconds,
        nargs="?",
        const=DEFAULT_MEASURE_S,
        default=None,
        metavar="SECONDS",
        help="measure instead of serving: drag headless Chromium over the page for SECONDS "
        f"(default {DEFAULT_MEASURE_S:g}) and print event-to-displayed-frame latency, "
        "frame rate and JPEG encode times",
    )
    add_render_arguments(parser)
    return parser


def make_engine(config, model, size, settings):
    """The engine the view serves a config with (the one place that constructs it): an ``Engine``,
    or for a dplex root a ``Pipeline`` (``parallel.pipeline.open_engine``); with ``--aa N`` every
    frame the averaged N jittered frames (``measure.antialias.AntiAliased``)."""
    from parrender.measure.antialias import AntiAliased
    from parrender.parallel.pipeline import open_engine

    engine = open_engine(config, model, size=size, settings=settings)
    return AntiAliased(engine, settings.aa) if settings.aa > 1 else engine


def menu_configs(first: str) -> tuple[dict, str]:
    """The config menu (shipped configs by name, plus ``first`` when it is a file) and ``first``'s entry in it."""
    import warnings

    from parrender.config import ConfigError, load_config, resolve_config, shipped_config_dir
    from parrender.text import printable

    configs = {}
    for path in sorted(shipped_config_dir().glob("*.toml")):
        try:
            config = load_config(path)
        except ConfigError as exc:  # a shipped config this machine cannot run stays out of the menu
            warnings.warn(f"config menu: {exc}")
            continue
        if config.cluster is None:  # cluster configs run across MPI ranks, not in one view
            configs[path.stem] = config
    if first in configs:
        return configs, first
    config = resolve_config(first)
    entry = config.name if config.name not in configs else f"{config.name} ({Path(first).name})"
    configs[printable(entry, 64)[:64]] = config
    return configs, printable(entry, 64)[:64]


def run(args) -> int:
    """Serve the view (or measure it) until Ctrl-C / SIGTERM."""
    import asyncio
    import importlib.util

    if importlib.util.find_spec("aiohttp") is None:
        raise ValueError("parrender view needs aiohttp: pip install -e '.[view]'")
    from parrender.render.camera import fit_distance
    from parrender.view.app import LOOPBACK, serve, setup_logging
    from parrender.view.host import EngineChoice, EngineHost
    from parrender.view.server import ViewOptions, check_token, new_token

    token = new_token() if args.token == "random" else args.token
    check_token(token)
    if args.host not in LOOPBACK and token is None:
        raise ValueError(
            f"--host {args.host}: serving beyond this machine needs --token (a random one: --token alone)"
        )
    if args.screenshot is not None:
        from parrender.view.screenshot import require_browser

        check_writable(args.screenshot, "--screenshot")
        require_browser()  # before the model loads and the engine starts
    configs, first = menu_configs(args.config)
    model = load_model_from_args(args)
    settings = render_settings_from_args(args)
    choice = EngineChoice(config=first, shading=settings.shading, demo=settings.color_mode == "demo")
    setup_logging()
    host = EngineHost(model, args.size, settings, configs, choice, make_engine)
    options = ViewOptions(
        token=token,
        jpeg_quality=args.jpeg_quality,
        distance=fit_distance(model.tree, args.size[0] / args.size[1]),
    )
    try:
        host.start()
        if args.screenshot is not None:
            from parrender.view.screenshot import screenshot_view

            width, height = asyncio.run(screenshot_view(host, options, args.screenshot))
            print(f"wrote {args.screenshot} ({width}x{height}: the page with its first frame)")
        elif args.measure is None:
            asyncio.run(serve(host, options, args.host, args.port))
        else:
            from parrender.view.measure import measure_view

            asyncio.run(measure_view(host, options, args.measure))
    finally:
        host.close()
    return 0
