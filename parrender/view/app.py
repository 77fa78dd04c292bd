"""Running the view: the engine host, the server on its address, until Ctrl-C / SIGTERM (or a measurement ends)."""

from __future__ import annotations

import asyncio
import logging
import sys
from typing import Awaitable, Callable

from aiohttp import web

from parrender.view.host import EngineHost
from parrender.view.server import ViewOptions, ViewServer

LOOPBACK = ("127.0.0.1", "localhost", "::1")


class _LineFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        prefix = "parrender: warning: " if record.levelno >= logging.WARNING else "parrender view: "
        return prefix + record.getMessage()


def setup_logging() -> None:
    """The view's log lines on stderr (``parrender view: ...``, warnings as the CLI prints them)."""
    log = logging.getLogger("parrender.view")
    if not log.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(_LineFormatter())
        log.addHandler(handler)
        log.setLevel(logging.INFO)
        log.propagate = False


def url_of(bind: str, port: int, token: str | None) -> str:
    """The URL to open (IPv6 addresses in brackets, the token in the query)."""
    name = f"[{bind}]" if ":" in bind else bind
    return f"http://{name}:{port}/" + (f"?token={token}" if token else "")


async def serve(host: EngineHost, options: ViewOptions, bind: str, port: int,
                until: Callable[[ViewServer, str], Awaitable[None]] | None = None) -> None:
    """Serve the view on ``bind``:``port`` (0: any free port) until cancelled (Ctrl-C, SIGTERM), or
    until ``until(server, url)`` returns. A port that cannot be bound is a one-line ``ValueError``."""
    server = ViewServer(host, options)
    runner = web.AppRunner(server.app, handle_signals=False, access_log=None, shutdown_timeout=2.0)
    await runner.setup()
    try:
        site = web.TCPSite(runner, bind, port)
        try:
            await site.start()
        except OSError as exc:
            raise ValueError(f"--host {bind} --port {port}: cannot listen there ({exc.strerror or exc})") from None
        actual = runner.addresses[0][1] if runner.addresses else port
        url = url_of(bind, actual, options.token)
        if until is None:
            print(f"parrender view: serving {url} (Ctrl-C stops)", flush=True)
            await asyncio.Event().wait()
        else:
            await until(server, url)
    finally:
        await runner.cleanup()
