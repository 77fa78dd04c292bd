"""``parrender devices``: the EGL devices (GPUs and software rasterizers) a context can be created on."""

from __future__ import annotations

import argparse
import json

NAME = "devices"
RENDERS = False


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``devices`` to the command line."""
    parser = subparsers.add_parser(
        "devices", help="list the EGL devices (GPUs, software rasterizers)",
        description="List the EGL devices a context can be created on (EGL_EXT_device_enumeration): index "
                    "(a config's device key), extensions, DRM nodes, CUDA device id, and GL vendor/renderer/version "
                    "from a context made on each in a fresh process.",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print JSON instead of the table")
    parser.add_argument(
        "--no-gl", action="store_true", help="only ask EGL; create no GL context (no renderer strings)"
    )
    return parser


def run(args) -> int:
    """List the EGL devices with their DRM nodes, CUDA ids and GL strings."""
    from parrender.render.devices import format_listing, list_devices

    listing = list_devices(probe=not args.no_gl)
    if args.json:
        print(json.dumps(listing.to_json(), indent=2))
    else:
        print(format_listing(listing))
    return 0
