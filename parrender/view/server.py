"""The view's web server (aiohttp): the page, its three static files, and one WebSocket per client.

Security: the command binds 127.0.0.1 unless told otherwise, and any other address needs a token
(``--token``), which every request must carry (``?token=``; compared in constant time). Without a
token only loopback ``Host`` names are served, so a web page that rebinds its DNS name to
127.0.0.1 gets nothing. The WebSocket refuses an ``Origin`` other than the page's own (a browser
always sends one; other clients may omit it). Client messages are limited in size (a longer one is
dropped; one beyond ``MAX_FRAME_BYTES`` closes that connection) and in rate (a token bucket per
connection); whatever is malformed or over a limit is logged (at most one line a second per
connection, with a count) and dropped before it reaches the session, never the engine. The
client never names a file: the static files are a fixed table read at start-up, and the config
menu offers the shipped configs by name.
"""

from __future__ import annotations

import asyncio
import hmac
import importlib.resources
import json
import logging
import re
import secrets
import time
from dataclasses import dataclass, field

from aiohttp import WSMsgType, web

from parrender.text import printable
from parrender.view.gate import ConnectionLimits
from parrender.view.host import EngineHost, one_line
from parrender.view.keys import KEY_TABLE, help_lines
from parrender.view.protocol import MAX_FRAME_BYTES, ProtocolError, parse_message
from parrender.view.session import Session
from parrender.view.throttle import LOG_INTERVAL_S, ThrottledLog

log = logging.getLogger("parrender.view")

STATIC = {"view.js": "application/javascript", "view.css": "text/css"}
"""The static files besides the page (package data in ``parrender/view/static``)."""
RATE_PER_S = 300.0
BURST = 600.0
"""Messages a connection may send per second, and in one burst: pointer moves come at the screen's
rate (60-240 Hz) plus one ack per frame; a flood beyond that is dropped."""
MAX_CLIENTS = 8
"""WebSockets served at once; each renders its own frames through the one engine."""
TOKEN_PATTERN = re.compile(r"[A-Za-z0-9_-]{16,128}")
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")


def new_token() -> str:
    """A random token for ``--token`` (URL-safe, 128 bits)."""
    return secrets.token_urlsafe(16)


def check_token(token: str | None) -> None:
    """``ValueError`` (one line) unless ``token`` is None or 16-128 URL-safe characters."""
    if token is not None and not TOKEN_PATTERN.fullmatch(token):
        raise ValueError("--token: must be 16 to 128 characters of A-Z a-z 0-9 _ - (or 'random')")


@dataclass(frozen=True)
class ViewOptions:
    """How the server serves: the token (None: loopback only), the first JPEG quality, the orbit
    distance, and the limits on connections before their request is in (``gate``)."""

    token: str | None
    jpeg_quality: int
    distance: float
    limits: ConnectionLimits = field(default_factory=ConnectionLimits)


class _Limiter:
    """Token bucket plus the throttled log of what one connection had dropped."""

    def __init__(self, peer: str):
        self.peer = peer
        self.tokens = BURST
        self.stamp = time.monotonic()
        self.dropped = 0
        self.logged = 0.0
        self.reason = ""

    def allow(self) -> bool:
        now = time.monotonic()
        self.tokens = min(BURST, self.tokens + (now - self.stamp) * RATE_PER_S)
        self.stamp = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True

    def drop(self, reason: str) -> None:
        self.dropped += 1
        self.reason = reason
        now = time.monotonic()
        if now - self.logged >= LOG_INTERVAL_S:
            log.warning(
                "%s: dropped %d message%s (last: %s)",
                self.peer,
                self.dropped,
                "" if self.dropped == 1 else "s",
                printable(reason, 200),
            )
            self.logged, self.dropped = now, 0


def _static_files() -> dict[str, bytes]:
    root = importlib.resources.files("parrender.view") / "static"
    return {name: (root / name).read_bytes() for name in ["index.html", *STATIC]}


class ViewServer:
    """The application: ``app`` to run, ``sessions`` being served."""

    def __init__(self, host: EngineHost, options: ViewOptions):
        self.host = host
        self.options = options
        self.files = _static_files()
        self.sessions: set[Session] = set()
        self.refusals = ThrottledLog(log)  # refused requests: at most one line a second per kind
        self.gate = None  # the serving Gate (app.serve sets it)
        self._notices: set[asyncio.Task] = set()  # sends in progress (held so they are not collected mid-way)
        self.app = web.Application(middlewares=[self._guard], client_max_size=MAX_FRAME_BYTES)
        self.app.router.add_get("/", self._page)
        self.app.router.add_get("/ws", self._websocket)
        for name in STATIC:
            self.app.router.add_get(f"/{name}", self._static)
        self.app.on_shutdown.append(self._on_shutdown)
        host.listeners.append(self._engine_message)

    # -- HTTP --------------------------------------------------------------------------------------
    @web.middleware
    async def _guard(self, request: web.Request, handler):
        """The token on every request; without one, loopback Host names only. Every answer but a
        WebSocket closes its connection, so each request head is read under the gate's timeout."""
        response = self._refusal(request)
        if response is None:
            try:
                response = await handler(request)
            except web.HTTPException as exc:
                response = web.Response(status=exc.status, text=exc.text, headers=_NO_CACHE)
        if not isinstance(response, web.WebSocketResponse):
            response.force_close()
        return response

    def _refuse(self, kind: str, text: str, status: int, body: str) -> web.Response:
        self.refusals.warning(kind, text)
        return web.Response(status=status, text=body, headers=_NO_CACHE)

    def _refusal(self, request: web.Request) -> web.Response | None:
        """The answer to a request without the token (or, without one, with a foreign Host); None: serve it."""
        token = self.options.token
        if token is not None:
            given = request.query.get("token", "")
            if not hmac.compare_digest(given.encode(), token.encode()):
                return self._refuse(
                    "token",
                    f"{request.remote}: refused {printable(request.path, 100)} (missing or wrong token)",
                    403,
                    "missing or wrong token\n",
                )
            return None
        host = request.headers.get("Host", "")
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        if name not in LOOPBACK_NAMES:
            return self._refuse(
                "host",
                f"{request.remote}: refused Host {printable(host, 100) or '(none)'} "
                "(not loopback; serve other names with --token)",
                403,
                "this server answers loopback names only\n",
            )
        return None

    def _suffix(self) -> str:
        return f"?token={self.options.token}" if self.options.token else ""

    async def _page(self, request: web.Request) -> web.Response:
        html = self.files["index.html"].decode().replace("{{SUFFIX}}", self._suffix())
        return web.Response(text=html, content_type="text/html", headers=_NO_CACHE)

    async def _static(self, request: web.Request) -> web.Response:
        name = request.path.lstrip("/")
        return web.Response(body=self.files[name], content_type=STATIC[name], headers=_NO_CACHE)

    # -- WebSocket ---------------------------------------------------------------------------------
    def _origin_ok(self, request: web.Request) -> bool:
        origin = request.headers.get("Origin")
        return origin is None or origin in (f"http://{request.host}", f"https://{request.host}")

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        if not self._origin_ok(request):
            return self._refuse(
                "origin",
                f"{request.remote}: refused a WebSocket from Origin "
                f"{printable(request.headers.get('Origin', ''), 100)}",
                403,
                "cross-origin WebSocket refused\n",
            )
        if len(self.sessions) >= MAX_CLIENTS:
            return self._refuse(
                "full",
                f"{request.remote}: refused a WebSocket: {MAX_CLIENTS} viewers already",
                503,
                f"at most {MAX_CLIENTS} viewers at once\n",
            )
        ws = web.WebSocketResponse(max_msg_size=MAX_FRAME_BYTES, heartbeat=30.0)
        await ws.prepare(request)
        peer = f"viewer {request.remote}"
        limiter = _Limiter(peer)

        async def send_json(message: dict) -> None:
            if not ws.closed:
                await ws.send_str(json.dumps(message))

        async def send_bytes(data: bytes) -> None:
            if not ws.closed:
                await ws.send_bytes(data)

        session = Session(self.host, send_bytes, send_json, self.options.jpeg_quality, self.options.distance)
        self.sessions.add(session)
        log.info("%s connected (%d viewing)", peer, len(self.sessions))
        await send_json(
            {
                "type": "hello",
                "configs": sorted(self.host.configs),
                "keys": sorted(KEY_TABLE),
                "help_lines": help_lines(),
                "size": list(self.host.size),
                **session.state(),
            }
        )
        frames = asyncio.create_task(self._frames(session, peer))
        try:
            async for msg in ws:
                if msg.type == WSMsgType.ERROR:
                    break
                if not limiter.allow():
                    limiter.drop("over the rate limit")
                    continue
                if msg.type != WSMsgType.TEXT:
                    limiter.drop("binary message")
                    continue
                try:
                    message = parse_message(msg.data)
                except ProtocolError as exc:
                    limiter.drop(str(exc))
                    continue
                try:
                    await session.handle(message)
                except Exception as exc:  # noqa: BLE001 - one message's failure must not end the connection
                    limiter.drop(f"{type(message).__name__.lower()} failed: {one_line(exc)}")
        finally:
            session.close()
            self.sessions.discard(session)
            frames.cancel()
            await asyncio.gather(frames, return_exceptions=True)
            if ws.close_code and ws.close_code != 1000:
                log.info("%s: connection closed (code %s)", peer, ws.close_code)
            log.info("%s left (%d viewing)", peer, len(self.sessions))
        return ws

    async def _frames(self, session: Session, peer: str) -> None:
        try:
            await session.run()
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        except Exception as exc:  # noqa: BLE001 - a failed frame is reported to that viewer; the server stays up
            log.warning("%s: frames stopped: %s", peer, one_line(exc))
            try:
                await session.send_json({"type": "error", "text": f"frames stopped: {one_line(exc)}"})
            except Exception:  # noqa: BLE001, S110 - the connection may be gone already
                pass

    def _engine_message(self, message: dict) -> None:
        """A host event (engine starting, switched, failed) goes to every viewer."""
        for session in list(self.sessions):
            if message["type"] == "switched":
                session.engine_changed()
            payload = dict(message, **session.state())
            payload.pop("choice", None)
            if message["type"] == "switched":
                payload["text"] = f"now {session.host.choice.config}, {session.host.choice.shading}"
            task = asyncio.ensure_future(session.send_json(payload))
            self._notices.add(task)
            task.add_done_callback(self._notices.discard)

    async def _on_shutdown(self, app) -> None:
        for session in list(self.sessions):
            session.close()


_NO_CACHE = {
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
}
