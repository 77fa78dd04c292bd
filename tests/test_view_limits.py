"""The view under hostile or unlucky load: numbers beyond float range, half-open connections, a
process out of file descriptors, floods of refused requests, an engine whose worker was killed.

The connection tests run the server in a subprocess (``view_gate_driver.py``: the page, no engine)
and talk to it over real sockets from this process."""

from __future__ import annotations

import asyncio
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("aiohttp", reason="the view needs aiohttp (pip install -e '.[view]')")
from conftest import cached_model

from parrender.view.protocol import ProtocolError, parse_message

HERE = Path(__file__).resolve().parent
DRIVER = HERE / "view_gate_driver.py"
GOOD_REQUEST = b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"
HALF_OPEN = b"GET /ws HTTP/1.1\r\nHost: x\r\n"  # the head never ends
WAIT_S = 30.0  # how long a test waits for what must happen (never a measured threshold)


# -- protocol: every number within bounds ------------------------------------------------------------
HUGE = "1" + "0" * 400  # an integer literal beyond float range (JSON allows it)


@pytest.mark.parametrize(
    "text",
    [
        '{"type":"wheel","dy":HUGE,"seq":1}',
        '{"type":"wheel","dy":-HUGE,"seq":1}',
        '{"type":"pointer","action":"move","x":HUGE,"y":2,"buttons":1,"seq":1}',
        '{"type":"pointer","action":"move","x":1,"y":HUGE,"buttons":1,"seq":1}',
        '{"type":"ack","frame":1,"latency_ms":HUGE}',
        '{"type":"ack","frame":HUGE,"latency_ms":null}',
        '{"type":"wheel","dy":1,"seq":HUGE}',
        '{"type":"pointer","action":"move","x":1,"y":2,"buttons":HUGE,"seq":1}',
        '{"type":"wheel","dy":LONG,"seq":1}',  # past Python's int-parsing digit limit
        '{"type":"wheel","dy":1e999,"seq":1}',  # a float literal that parses to inf
        '{"type":"ack","frame":1,"latency_ms":-Infinity}',
        '{"type":"ack","frame":1,"latency_ms":NaN}',
    ],
)
def test_numbers_beyond_float_range_or_not_finite_are_protocol_errors(text):
    with pytest.raises(ProtocolError) as info:
        parse_message(text.replace("HUGE", HUGE).replace("LONG", "9" * 4000))
    assert "\n" not in str(info.value) and len(str(info.value)) < 200


def test_numbers_at_the_bounds_still_parse():
    assert parse_message('{"type":"wheel","dy":100000,"seq":9007199254740991}').dy == 100000.0
    assert parse_message('{"type":"ack","frame":0,"latency_ms":3600000}').latency_ms == 3600000.0


# -- connections --------------------------------------------------------------------------------------
class Served:
    """The driver's process, its port and its stderr (read at the end)."""

    def __init__(self, tmp_path, nofile=1024, timeout=60.0, pending=256, per_peer=256):
        self.log = tmp_path / "stderr.txt"
        with open(self.log, "w") as err:
            self.proc = subprocess.Popen(
                [sys.executable, str(DRIVER), str(nofile), str(timeout), str(pending), str(per_peer)],
                stdout=subprocess.PIPE,
                stderr=err,
                text=True,
                start_new_session=True,
            )
        line = self.proc.stdout.readline()
        match = re.search(r"serving http://127\.0\.0\.1:(\d+)/", line)
        assert match, line + self.log.read_text()
        self.port = int(match.group(1))

    def stop(self) -> str:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        return self.log.read_text()


@pytest.fixture
def served(tmp_path):
    started = []

    def start(**kw) -> Served:
        started.append(Served(tmp_path, **kw))
        return started[-1]

    yield start
    for s in started:
        s.stop()


def connect(port: int, send: bytes = b"") -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=WAIT_S)
    if send:
        sock.sendall(send)
    return sock


def fetch(port: int, request: bytes = GOOD_REQUEST) -> bytes:
    """The whole answer to ``request`` (the server closes the connection after it)."""
    with connect(port, request) as sock:
        chunks = []
        while chunk := sock.recv(65536):
            chunks.append(chunk)
    return b"".join(chunks)


def closed_by_server(sock: socket.socket) -> bool:
    """True once the server has closed ``sock`` (EOF or reset); False while it stays open."""
    sock.setblocking(False)
    try:
        return sock.recv(1) == b""
    except BlockingIOError:
        return False
    except ConnectionResetError:
        return True
    finally:
        sock.setblocking(True)


def wait_until(condition, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def test_half_open_connections_are_closed_after_the_header_timeout_and_others_are_served(served):
    server = served(timeout=1.0)
    held = [connect(server.port, HALF_OPEN) for _ in range(50)]
    try:
        answer = fetch(server.port)  # while the 50 are held
        assert answer.startswith(b"HTTP/1.1 200"), answer[:200]
        assert b"connection: close" in answer.lower(), "one request per connection"
        wait_until(lambda: all(closed_by_server(s) for s in held), "the server closed every half-open one")
        silent = connect(server.port)  # one that sends nothing at all is closed the same way
        wait_until(lambda: closed_by_server(silent), "the server closed the silent one")
        silent.close()
    finally:
        for s in held:
            s.close()
    log = server.stop()
    assert "sent no complete request within 1 s" in log
    assert len(log.splitlines()) <= 10, log  # 51 closes, logged at most once a second


def test_pending_connections_are_capped_per_peer_oldest_first(served):
    server = served(timeout=600.0, per_peer=10)
    held = [connect(server.port, HALF_OPEN) for _ in range(50)]
    try:
        wait_until(lambda: sum(closed_by_server(s) for s in held) >= 40, "40 of 50 closed")
        still = [s for s in held if not closed_by_server(s)]
        assert len(still) == 10 and still == held[-10:], "the 10 newest wait; the oldest were closed"
        answer = fetch(server.port)  # a newcomer gets in (the oldest waiting one makes room)
        assert answer.startswith(b"HTTP/1.1 200"), answer[:200]
    finally:
        for s in held:
            s.close()
    log = server.stop()
    assert "more than 10 connections waiting" in log and "Traceback" not in log


def test_out_of_file_descriptors_the_server_backs_off_frees_the_oldest_and_answers(served):
    server = served(nofile=48)
    held = [connect(server.port, HALF_OPEN) for _ in range(100)]  # more than the process can hold
    try:
        for _ in range(3):
            answer = fetch(server.port)
            assert answer.startswith(b"HTTP/1.1 200"), answer[:200]
    finally:
        for s in held:
            s.close()
    time.sleep(1.0)
    assert server.proc.poll() is None, "still serving"
    log = server.stop()
    assert "out of file descriptors" in log, log[-2000:]
    assert len(log.splitlines()) <= 20 and len(log) < 10_000, log[-2000:]
    assert "Traceback" not in log and "socket.accept() out of system resource" not in log


def test_refused_requests_are_logged_at_most_once_a_second_with_a_count(served):
    server = served()
    refused = 0
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.5 or refused < 20:
        answer = fetch(server.port, b"GET / HTTP/1.1\r\nHost: evil.example\r\n\r\n")
        assert answer.startswith(b"HTTP/1.1 403"), answer[:200]
        refused += 1
    answer = fetch(server.port, b"GET / HTTP/1.1\r\n\r\n")  # no Host at all
    assert answer.split(b" ", 2)[1] == b"400", answer[:200]
    time.sleep(2.5)  # the counts still held are written once their second has passed
    log = server.stop()
    lines = [line for line in log.splitlines() if "refused Host" in line]
    assert 2 <= len(lines) <= 4, log[-3000:]
    counted = sum(
        int(n) for n in re.findall(r"\((?:and )?(\d+) (?:more|like it) since the last such line\)", log)
    )
    logged = sum(1 for line in lines if "like it since" not in line)  # lines that were one refusal each
    assert logged + counted == refused, log[-3000:]  # every refusal is in the log, as a line or a count
    assert "Missing 'Host' header" in log  # aiohttp's own refusal: one line, the reason in it
    assert "Traceback" not in log and len(log.splitlines()) <= 7, log[-3000:]


def test_a_throttled_log_writes_what_it_held_once_its_interval_has_passed(caplog):
    from parrender.view.throttle import ThrottledLog

    log = logging.getLogger("parrender.view.test-throttle")
    throttle = ThrottledLog(log, interval_s=0.2)
    with caplog.at_level(logging.WARNING, logger=log.name):
        assert [throttle.warning("k", f"event {n}") for n in range(5)] == [True, False, False, False, False]
        assert throttle.flush() == 0  # within the interval: still held
        time.sleep(0.3)
        assert throttle.flush() == 1 and throttle.flush() == 0
    assert [r.getMessage() for r in caplog.records] == [
        "event 0",
        "event 4 (4 like it since the last such line)",
    ]


# -- a dead engine --------------------------------------------------------------------------------------
@pytest.fixture
def engine_host(tmp_path_factory, egl):
    from parrender.commands.view import make_engine
    from parrender.config import resolve_config
    from parrender.render.renderer import RenderSettings
    from parrender.view.host import EngineChoice, EngineHost

    model = cached_model(tmp_path_factory, "synth:asteroid:2000")

    def factory(config, model, size, settings):
        factory.calls += 1
        if factory.fail:
            raise RuntimeError("no workers today")
        return make_engine(config, model, size, settings)

    factory.calls, factory.fail = 0, False
    host = EngineHost(
        model,
        (64, 48),
        RenderSettings(),
        {"db-2": resolve_config("db-2")},
        EngineChoice("db-2", "phong", False),
        factory,
    )
    host.factory = factory
    host.start()
    yield host
    host.close()


def kill_a_worker(host) -> None:
    pid = host._engine.processes[1].pid
    os.kill(pid, signal.SIGKILL)
    wait_until(lambda: not os.path.exists(f"/proc/{pid}") or _zombie(pid), "the worker is gone")


def _zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def test_an_engine_whose_worker_was_killed_restarts_by_itself_and_says_so_once(engine_host):
    from parrender.render.camera import spin_camera

    heard = []
    engine_host.listeners.append(heard.append)

    async def scenario():
        first = await engine_host.render(spin_camera(0))
        kill_a_worker(engine_host)
        again = await engine_host.render(spin_camera(0))  # restarted on the way: no error reaches here
        await asyncio.sleep(0.1)  # the notice comes through the loop
        return first, again

    first, again = asyncio.run(scenario())
    assert (first.image == again.image).all()
    assert engine_host.restarts == 1 and engine_host.factory.calls == 2
    assert [m["type"] for m in heard] == ["status"] and "restarted it" in heard[0]["text"], heard


def test_an_engine_that_cannot_restart_costs_one_log_line_a_second_not_one_per_input(engine_host, caplog):
    from parrender.view.host import RESTART_INTERVAL_S
    from parrender.view.session import Session

    sent = []

    async def send_json(message):
        sent.append(message)

    async def send_bytes(data):
        pass

    async def scenario():
        session = Session(engine_host, send_bytes, send_json, 80, 3.0)
        await session._prepare()
        assert session.prepared is not None
        engine_host.factory.fail = True
        kill_a_worker(engine_host)
        for _ in range(200):  # a stream of input, each a frame
            session.dirty = True
            await session._prepare()

    with caplog.at_level(logging.WARNING, logger="parrender.view"):
        asyncio.run(scenario())
    failed = [r for r in caplog.records if "frame failed" in r.getMessage()]
    assert 1 <= len(failed) <= 3, [r.getMessage() for r in failed]
    errors = [m for m in sent if m.get("type") == "error"]
    assert 1 <= len(errors) <= 3, errors  # the page hears each new reason once
    assert "could not restart: no workers today" in errors[0]["text"]
    assert engine_host.factory.calls <= 3, f"restarts are tried at most every {RESTART_INTERVAL_S:g} s"


def test_a_message_whose_handling_fails_is_dropped_and_the_connection_stays(engine_host, monkeypatch, caplog):
    import json

    import aiohttp
    from aiohttp.test_utils import TestClient, TestServer

    from parrender.view.protocol import Wheel, unpack_frame
    from parrender.view.server import ViewOptions, ViewServer
    from parrender.view.session import Session

    handle = Session.handle

    async def failing(self, message):
        if isinstance(message, Wheel):
            raise OverflowError("math range error")
        await handle(self, message)

    monkeypatch.setattr(Session, "handle", failing)
    server = ViewServer(engine_host, ViewOptions(token=None, jpeg_quality=80, distance=3.0))

    async def next_frame(ws) -> dict:
        while True:
            msg = await asyncio.wait_for(ws.receive(), WAIT_S)
            if msg.type == aiohttp.WSMsgType.BINARY:
                return unpack_frame(msg.data)[0]
            assert msg.type == aiohttp.WSMsgType.TEXT, msg

    async def scenario():
        client = TestClient(TestServer(server.app, host="127.0.0.1"))
        await client.start_server()
        try:
            ws = await client.ws_connect("/ws")
            header = await next_frame(ws)
            await ws.send_str(json.dumps({"type": "ack", "frame": header["frame"], "latency_ms": None}))
            for seq in range(1, 6):
                await ws.send_str(json.dumps({"type": "wheel", "dy": 1.0, "seq": seq}))
            await ws.send_str('{"type":"key","key":" ","seq":9}')
            while header["seq"] != 9:  # the connection still serves: the reset camera's frame comes
                await ws.send_str(json.dumps({"type": "ack", "frame": header["frame"], "latency_ms": None}))
                header = await next_frame(ws)
            await ws.close()
        finally:
            await client.close()

    with caplog.at_level(logging.WARNING, logger="parrender.view"):
        asyncio.run(asyncio.wait_for(scenario(), 120))
    failed = [r.getMessage() for r in caplog.records if "wheel failed: math range error" in r.getMessage()]
    assert 1 <= len(failed) <= 2, failed  # five failures, logged at most once a second
