"""What stands before aiohttp: the listening socket, its accept loop, and a guard on each connection
until its request head (request line and headers) is in.

Why not aiohttp's own site: a client that opens a connection and sends its head slowly, or never
finishes it, holds a file descriptor for as long as it likes, and nothing in aiohttp limits how
many such connections there are; once the descriptors run out, asyncio's accept loop logs every
failed ``accept()`` (``EMFILE``), several thousand lines a second, while nobody else gets in. So:

* **Accept loop**: one ``sock_accept`` after the other; out of descriptors (``EMFILE``, ``ENFILE``,
  ``ENOBUFS``, ``ENOMEM``) it first closes the oldest connection still waiting for its head, if
  any, and otherwise backs off (``ACCEPT_BACKOFF_MIN_S`` doubling up to ``ACCEPT_BACKOFF_MAX_S``),
  logging at most one line a second.
* **Head guard**: a new connection must send a complete head within ``header_timeout_s``, or it is
  closed. Until then it counts as *pending*; at most ``max_pending_per_peer`` per peer address and
  ``max_pending`` in all: a new connection over either cap closes the oldest pending one (of that
  peer, or of all), so a flood of half-open connections cannot keep a well-formed client out: its
  head comes right behind its connection and is handed on at once.
* A connection's first bytes are read right after its ``accept()``: a well-formed client has sent
  its whole head by then (it waited in the listen queue), so it goes on at once and never sits
  among the pending ones a flood pushes out.
* Once the head is in, the connection is handed to aiohttp's protocol (``transport.set_protocol``)
  with the bytes read so far, and the guard is out of the way. The server answers one request per
  HTTP connection (``ViewServer`` closes each after its response), so every request head of the
  server is read under this guard; a WebSocket stays open, under aiohttp's heartbeat.

All of this happens before the token check: the token is in the request line, which the guard only
waits for. The limits are data (``ConnectionLimits``), the defaults below.
"""

from __future__ import annotations

import asyncio
import collections
import errno
import logging
import socket
from collections.abc import Callable
from dataclasses import dataclass

from parrender.view.throttle import ThrottledLog

HEADER_TIMEOUT_S = 10.0
"""Seconds a new connection has to send its request head (a browser sends it within milliseconds)."""
MAX_PENDING = 256
"""Connections waiting for their request head, from every peer together."""
MAX_PENDING_PER_PEER = 32
"""Connections waiting for their request head from one address (a browser opens about six)."""
MAX_HEAD_BYTES = 32768
"""Longest request head; aiohttp's own limits (8190 bytes a line) refuse less than this."""
ACCEPT_BACKOFF_MIN_S = 0.01
ACCEPT_BACKOFF_MAX_S = 1.0
"""Pauses of the accept loop while the process is out of file descriptors (doubling)."""
LISTEN_BACKLOG = 1024
"""Connections the kernel queues before their accept (Linux caps it at net.core.somaxconn): a flood
that outruns the accept loop fills it, and then new connections wait for SYN retries."""
RESOURCE_ERRNOS = frozenset({errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM})
"""``accept()`` failures that say the process or machine is out of something, not the peer."""

log = logging.getLogger("parrender.view")


@dataclass(frozen=True)
class ConnectionLimits:
    """How long a connection may take to send its request head, and how many may wait for theirs."""

    header_timeout_s: float = HEADER_TIMEOUT_S
    max_pending: int = MAX_PENDING
    max_pending_per_peer: int = MAX_PENDING_PER_PEER

    def __post_init__(self) -> None:
        if not 0.0 < self.header_timeout_s <= 3600.0:
            raise ValueError(f"header timeout: must be in (0, 3600] seconds, got {self.header_timeout_s!r}")
        if not 1 <= self.max_pending_per_peer <= self.max_pending:
            raise ValueError("pending connections: need 1 <= per peer <= in all")


class _HeadGuard(asyncio.Protocol):
    """A connection's protocol until its request head is in; then aiohttp's (``Gate.handler_factory``)."""

    def __init__(self, gate: Gate, peer: str, early: bytes | None = None):
        self.gate = gate
        self.peer = peer
        self.transport: asyncio.Transport | None = None
        self.buffer = bytearray()
        self.early = early  # bytes read at the accept, before the transport existed
        self.timer: asyncio.TimerHandle | None = None
        self.done = False  # handed on, or closed

    def connection_made(self, transport) -> None:
        self.transport = transport
        if self.early and self.early.find(b"\r\n\r\n") >= 0:
            self.buffer += self.early
            self.gate.hand_on(self)
            return
        self.timer = asyncio.get_running_loop().call_later(
            self.gate.limits.header_timeout_s, self.gate.expire, self
        )
        self.gate.enter(self)
        if self.early:
            self.data_received(self.early)

    def data_received(self, data: bytes) -> None:
        if self.done:
            return
        start = max(0, len(self.buffer) - 3)
        self.buffer += data
        if self.buffer.find(b"\r\n\r\n", start) >= 0:
            self.gate.hand_on(self)
        elif len(self.buffer) > MAX_HEAD_BYTES:
            self.gate.drop(self, "head", f"request head longer than {MAX_HEAD_BYTES} bytes")

    def eof_received(self) -> bool:
        self.gate.drop(self, None, "")  # gone before its request: nothing to say
        return False

    def connection_lost(self, exc) -> None:
        if not self.done:
            self.gate.leave(self)
            self.done = True


class Gate:
    """Listens on ``bind``:``port`` and hands each connection whose request head came in time to a
    protocol from ``handler_factory`` (aiohttp's ``web.Server``)."""

    def __init__(self, handler_factory: Callable[[], asyncio.Protocol], limits: ConnectionLimits):
        self.handler_factory = handler_factory
        self.limits = limits
        self.throttle = ThrottledLog(log)
        self.pending: dict[_HeadGuard, None] = {}  # in order of arrival (dicts keep it)
        self.by_peer: dict[str, collections.OrderedDict] = {}
        self.sockets: list[socket.socket] = []
        self._tasks: list[asyncio.Task] = []
        self.accepted = 0
        self.handed_on = 0
        self.port = 0

    # -- listening ---------------------------------------------------------------------------------
    async def start(self, bind: str, port: int) -> None:
        """Bind and listen (``OSError`` when the address cannot be had), then accept in the background."""
        loop = asyncio.get_running_loop()
        infos = await loop.getaddrinfo(bind, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        family, kind, proto, _, address = infos[0]
        sock = socket.socket(family, kind, proto)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if family == socket.AF_INET6:
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            sock.bind(address)
            sock.listen(LISTEN_BACKLOG)
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self.sockets.append(sock)
        self.port = sock.getsockname()[1]
        self._tasks.append(asyncio.ensure_future(self._accept_loop(sock)))

    async def close(self) -> None:
        """Stop accepting, close the listening socket and every connection still pending."""
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        for sock in self.sockets:
            sock.close()
        self.sockets.clear()
        for guard in list(self.pending):
            self.drop(guard, None, "")

    async def _accept_loop(self, sock: socket.socket) -> None:
        loop = asyncio.get_running_loop()
        backoff = ACCEPT_BACKOFF_MIN_S
        while True:
            try:
                conn, address = await loop.sock_accept(sock)
            except OSError as exc:
                if exc.errno in (errno.ECONNABORTED, errno.EPROTO):
                    continue  # the peer gave up before the accept
                if (
                    exc.errno in RESOURCE_ERRNOS and self.pending
                ):  # the oldest waiting one gives up its descriptor
                    self.drop(
                        next(iter(self.pending)),
                        "descriptors",
                        f"out of file descriptors ({exc.strerror}): closing the oldest connections "
                        "that have not sent their request",
                    )
                    await asyncio.sleep(0)
                    continue
                self.throttle.warning(
                    "accept", f"cannot accept connections: {exc.strerror}; retrying in up to {backoff:g} s"
                )
                await asyncio.sleep(backoff)
                backoff = min(ACCEPT_BACKOFF_MAX_S, backoff * 2)
                continue
            backoff = ACCEPT_BACKOFF_MIN_S
            self.accepted += 1
            peer = address[0] if isinstance(address, tuple) else str(address)
            try:
                conn.setblocking(False)
                try:
                    # what came while the connection waited to be accepted: a well-formed client's
                    # whole head, as a rule, which then goes on at once and never waits among the pending
                    early = conn.recv(MAX_HEAD_BYTES + 1)
                except BlockingIOError:
                    early = None
                if early == b"":  # gone already
                    conn.close()
                    continue
                await loop.connect_accepted_socket(
                    lambda peer=peer, early=early: _HeadGuard(self, peer, early), sock=conn
                )
            except OSError as exc:  # reset before the transport was made
                conn.close()
                self.throttle.warning("setup", f"{peer}: connection failed at once ({exc.strerror or exc})")

    # -- connections -------------------------------------------------------------------------------
    def enter(self, guard: _HeadGuard) -> None:
        """A new connection waits for its head: make room under both caps (oldest first)."""
        mine = self.by_peer.setdefault(guard.peer, collections.OrderedDict())
        if len(mine) >= self.limits.max_pending_per_peer:
            self.drop(
                next(iter(mine)),
                "peer cap",
                f"{guard.peer}: more than {self.limits.max_pending_per_peer} connections waiting to send "
                "their request; closing the oldest",
            )
        if len(self.pending) >= self.limits.max_pending:
            oldest = next(iter(self.pending))
            self.drop(
                oldest,
                "cap",
                f"more than {self.limits.max_pending} connections waiting to send their request; "
                f"closing the oldest (from {oldest.peer})",
            )
        self.pending[guard] = None
        mine[guard] = None

    def leave(self, guard: _HeadGuard) -> None:
        """``guard`` no longer waits (handed on, closed, or gone)."""
        if guard.timer is not None:
            guard.timer.cancel()
        self.pending.pop(guard, None)
        mine = self.by_peer.get(guard.peer)
        if mine is not None:
            mine.pop(guard, None)
            if not mine:
                del self.by_peer[guard.peer]

    def expire(self, guard: _HeadGuard) -> None:
        """The head did not come in time."""
        self.drop(
            guard,
            "timeout",
            f"{guard.peer}: closed a connection that sent no complete request within "
            f"{self.limits.header_timeout_s:g} s",
        )

    def drop(self, guard: _HeadGuard, kind: str | None, text: str) -> None:
        """Close ``guard``'s connection at once (``abort``: its descriptor is free now); log ``text``
        (throttled per ``kind``; None: silently)."""
        if guard.done:
            return
        guard.done = True
        self.leave(guard)
        if kind is not None:
            self.throttle.warning(kind, text)
        if guard.transport is not None:
            guard.transport.abort()

    def hand_on(self, guard: _HeadGuard) -> None:
        """The head is in: aiohttp's protocol takes the connection with the bytes read so far."""
        guard.done = True
        self.leave(guard)  # (a head read at the accept never entered the pending ones: nothing to leave)
        self.handed_on += 1
        handler = self.handler_factory()
        transport = guard.transport
        transport.set_protocol(handler)
        handler.connection_made(transport)
        data, guard.buffer = bytes(guard.buffer), bytearray()
        handler.data_received(data)
