"""Serves the view's page (no engine: a stand-in host) through ``view.app.serve`` for the connection
tests, under a lowered file descriptor limit.

Usage: ``python tests/view_gate_driver.py NOFILE HEADER_TIMEOUT_S MAX_PENDING PER_PEER``; prints
``serving http://127.0.0.1:PORT/`` when it listens, serves until SIGTERM, and logs as the command does.
"""

from __future__ import annotations

import asyncio
import resource
import sys
from pathlib import Path
from types import SimpleNamespace

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    nofile, timeout, pending, per_peer = (
        int(sys.argv[1]),
        float(sys.argv[2]),
        int(sys.argv[3]),
        int(sys.argv[4]),
    )
    from parrender.view.app import serve, setup_logging
    from parrender.view.gate import ConnectionLimits
    from parrender.view.server import ViewOptions

    setup_logging()
    host = SimpleNamespace(listeners=[], configs={}, size=(64, 48))  # the page needs no engine
    options = ViewOptions(
        token=None, jpeg_quality=80, distance=3.0, limits=ConnectionLimits(timeout, pending, per_peer)
    )
    # lowered after the imports (which open files of their own), as a busy server would have it
    resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, resource.getrlimit(resource.RLIMIT_NOFILE)[1]))
    try:
        asyncio.run(serve(host, options, "127.0.0.1", 0))
    except KeyboardInterrupt:
        return 143
    return 0


if __name__ == "__main__":
    sys.exit(main())
