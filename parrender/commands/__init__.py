"""The subcommands of ``parrender``, one module each.

Every command module has ``NAME``, ``RENDERS`` (True: it creates GL contexts, so it takes
``--require-gpu``), ``register(subparsers)`` (adds its parser and returns it) and ``run(args)``
(its exit code). ``COMMANDS`` is the order ``parrender --help`` lists them in.
"""

from __future__ import annotations

from parrender.commands import bench, compare, devices, info, render, trade, tune, view

COMMANDS = (info, render, bench, compare, trade, tune, devices, view)
