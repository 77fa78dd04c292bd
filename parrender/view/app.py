"""Running the view: the engine host, the server on its address, until Ctrl-C / SIGTERM (or a measurement ends)."""

from __future__ import annotations

import asyncio
import logging
import signal
import sys
from collections.abc import Awaitable, Callable

from aiohttp import web

from parrender.text import printable
from parrender.view.gate import Gate
from parrender.view.host import EngineHost
from parrender.view.server import ViewOptions, ViewServer
from parrender.view.throttle import LOG_INTERVAL_S, ThrottledLog, flush_all

LOOPBACK = ("127.0.0.1", "localhost", "::1")
LIBRARY_LOGGERS = ("aiohttp", "asyncio")
"""Loggers of the libraries under the view, whose records go through ``_LibraryLines``."""


class _LineFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        prefix = "parrender: warning: " if record.levelno >= logging.WARNING else "parrender view: "
        return prefix + record.getMessage()


class _LibraryLines(logging.Handler):
    """aiohttp's and asyncio's own records (a malformed request's traceback, a failed accept) as the
    view's warnings: one line each, at most one a second per logger (``throttle``)."""

    def __init__(self, view_log: logging.Logger):
        super().__init__()
        self.throttle = ThrottledLog(view_log)

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = record.getMessage().strip().splitlines()[0] if record.getMessage().strip() else ""
            if record.exc_info and record.exc_info[1] is not None:
                reason = " ".join(str(record.exc_info[1]).split()) or type(record.exc_info[1]).__name__
                text = f"{text}: {reason}" if text else reason
            self.throttle.warning(record.name, f"{record.name}: {printable(text, 300)}")
        except Exception:  # noqa: BLE001 - logging must never raise into the server
            self.handleError(record)


def setup_logging() -> None:
    """The view's log lines on stderr (``parrender view: ...``, warnings as the CLI prints them);
    aiohttp's and asyncio's records become throttled one-line warnings there too."""
    log = logging.getLogger("parrender.view")
    if not log.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(_LineFormatter())
        log.addHandler(handler)
        log.setLevel(logging.INFO)
        log.propagate = False
        for name in LIBRARY_LOGGERS:
            library = logging.getLogger(name)
            library.addHandler(_LibraryLines(log))
            library.setLevel(logging.WARNING)
            library.propagate = False


def url_of(bind: str, port: int, token: str | None) -> str:
    """The URL to open (IPv6 addresses in brackets, the token in the query)."""
    name = f"[{bind}]" if ":" in bind else bind
    return f"http://{name}:{port}/" + (f"?token={token}" if token else "")


async def serve(
    host: EngineHost,
    options: ViewOptions,
    bind: str,
    port: int,
    until: Callable[[ViewServer, str], Awaitable[None]] | None = None,
) -> None:
    """Serve the view on ``bind``:``port`` (0: any free port) until Ctrl-C / SIGTERM, or until
    ``until(server, url)`` returns. A port that cannot be bound is a one-line ``ValueError``.

    Ctrl-C and SIGTERM are taken by the event loop while it serves, so they stop it between
    callbacks instead of raising ``KeyboardInterrupt`` inside whatever task runs (a frame being
    written, which would leave a task with an exception nobody retrieves); once the server is
    closed, the signal is raised again for the command line's own handler (exit 130 / 143).
    """
    server = ViewServer(host, options)
    runner = web.AppRunner(server.app, handle_signals=False, access_log=None, shutdown_timeout=2.0)
    received: list[int] = []
    stop = asyncio.Event()
    restore = _take_stop_signals(received, stop)
    await runner.setup()
    gate = Gate(runner.server, options.limits)
    flusher = None
    try:
        try:
            await gate.start(bind, port)
        except OSError as exc:
            raise ValueError(
                f"--host {bind} --port {port}: cannot listen there ({exc.strerror or exc})"
            ) from None
        server.gate = gate
        flusher = asyncio.ensure_future(_flush_logs())
        url = url_of(bind, gate.port, options.token)
        if until is None:
            print(f"parrender view: serving {url} (Ctrl-C stops)", flush=True)
            await stop.wait()
        else:
            work = asyncio.ensure_future(until(server, url))
            stopping = asyncio.ensure_future(stop.wait())
            await asyncio.wait({work, stopping}, return_when=asyncio.FIRST_COMPLETED)
            stopping.cancel()
            if not work.done():
                work.cancel()
                await asyncio.gather(work, return_exceptions=True)
            else:
                work.result()
    finally:
        if flusher is not None:
            flusher.cancel()
        await gate.close()
        await runner.cleanup()
        restore()
    if received:
        signal.raise_signal(received[0])  # the command line's handler: KeyboardInterrupt, exit 130 / 143


async def _flush_logs() -> None:
    """Once a second, the counts the throttled logs still hold (``throttle.flush_all``)."""
    while True:
        await asyncio.sleep(LOG_INTERVAL_S)
        flush_all()


def _take_stop_signals(received: list[int], stop: asyncio.Event) -> Callable[[], None]:
    """Route SIGINT and SIGTERM to ``stop`` while the loop serves; returns what puts the previous
    handlers back. Outside the main thread (tests) signals stay as they are."""
    loop = asyncio.get_running_loop()
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            handler = signal.getsignal(sig)
            loop.add_signal_handler(sig, lambda s=sig: (received.append(s), stop.set()))
            previous[sig] = handler
        except (RuntimeError, ValueError, NotImplementedError):
            continue

    def restore() -> None:
        for sig, handler in previous.items():
            loop.remove_signal_handler(sig)
            signal.signal(sig, handler)  # remove_signal_handler alone would leave SIGTERM at SIG_DFL

    return restore
