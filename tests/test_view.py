"""``parrender view``: the protocol's validation, the trackball, and the server through aiohttp's test client
with a real engine (frames, pacing, limits, token, Origin, live config switches), plus Ctrl-C / SIGTERM."""

from __future__ import annotations

import asyncio
import io
import json
import logging
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

aiohttp = pytest.importorskip("aiohttp", reason="the view needs aiohttp (pip install -e '.[view]')")
from aiohttp.test_utils import TestClient, TestServer
from conftest import cached_model

from parrender.view.protocol import (
    MAX_FRAME_BYTES,
    MAX_MESSAGE_BYTES,
    Ack,
    Key,
    Pointer,
    ProtocolError,
    SelectConfig,
    Wheel,
    parse_message,
    unpack_frame,
)
from parrender.view.trackball import MAX_DISTANCE, MIN_DISTANCE, Trackball

MODEL = "synth:sphere:2000"
SIZE = (64, 48)
REPO = Path(__file__).resolve().parent.parent
TIMEOUT = 30.0


# -- protocol ---------------------------------------------------------------------------------------
def test_valid_messages_parse_into_their_types():
    assert parse_message('{"type":"pointer","action":"move","x":3.5,"y":4,"buttons":1,"seq":7}') == Pointer(
        "move", 3.5, 4.0, 1, 7
    )
    assert parse_message('{"type":"wheel","dy":-100,"seq":1}') == Wheel(-100.0, 1)
    assert parse_message('{"type":"key","key":" ","seq":2}') == Key(" ", 2)
    assert parse_message('{"type":"config","name":"db-2"}') == SelectConfig("db-2")
    assert parse_message('{"type":"ack","frame":3,"latency_ms":null}') == Ack(3, None)


@pytest.mark.parametrize(
    "text",
    [
        "not json",
        "[1, 2]",
        '"pointer"',
        "{}",
        '{"type": "launch"}',
        '{"type": 5}',
        '{"type":"pointer","action":"move","x":1,"y":2,"buttons":1}',  # no seq
        '{"type":"pointer","action":"move","x":"1","y":2,"buttons":1,"seq":1}',  # a string coordinate
        '{"type":"pointer","action":"move","x":1,"y":2,"buttons":true,"seq":1}',  # bool is no count
        '{"type":"pointer","action":"fly","x":1,"y":2,"buttons":1,"seq":1}',
        '{"type":"pointer","action":"move","x":NaN,"y":2,"buttons":1,"seq":1}',
        '{"type":"pointer","action":"move","x":1e300,"y":2,"buttons":1,"seq":1}',
        '{"type":"pointer","action":"move","x":1,"y":2,"buttons":64,"seq":1}',
        '{"type":"wheel","dy":Infinity,"seq":1}',
        '{"type":"wheel","dy":1,"seq":-1}',
        '{"type":"key","key":"x","seq":1}',
        '{"type":"key","key":"ss","seq":1}',
        '{"type":"key","key":"s","seq":1,"file":"/etc/passwd"}',  # unknown key
        '{"type":"config","name":""}',
        '{"type":"config","name":"' + "a" * 65 + '"}',
        '{"type":"config","name":["db-2"]}',
        '{"type":"ack","frame":1.5,"latency_ms":null}',
        "[" * 5000 + "]" * 5000,
    ],
)
def test_malformed_messages_are_refused_with_a_reason(text):
    with pytest.raises(ProtocolError) as info:
        parse_message(text)
    assert str(info.value) and "\n" not in str(info.value)


def test_long_and_binary_messages_are_refused():
    with pytest.raises(ProtocolError, match="longer than"):
        parse_message('{"type":"config","name":"' + "x" * MAX_MESSAGE_BYTES + '"}')
    with pytest.raises(ProtocolError, match="binary"):
        parse_message(b'{"type":"key","key":"s","seq":1}')


# -- trackball --------------------------------------------------------------------------------------
def test_the_trackball_starts_at_the_spin_camera_and_orbits_at_constant_distance():
    from parrender.render.camera import spin_camera

    ball = Trackball(distance=3.0)
    assert np.allclose(ball.camera().position, spin_camera(0, distance=3.0).position)
    assert np.allclose(ball.camera().up, spin_camera(0, distance=3.0).up)
    ball.orbit(100, 0)
    moved = np.array(ball.camera().position)
    assert np.linalg.norm(moved) == pytest.approx(3.0)
    assert not np.allclose(moved, spin_camera(0, distance=3.0).position)
    for _ in range(2000):  # far over the poles: no flip, no drift, still a rotation
        ball.orbit(3, 7)
    rotation = ball.rotation
    assert np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-9)
    assert np.linalg.norm(ball.camera().position) == pytest.approx(3.0)
    ball.reset()
    assert np.allclose(ball.camera().position, spin_camera(0, distance=3.0).position)


def test_pan_moves_the_target_and_zoom_stays_within_its_limits():
    ball = Trackball(distance=3.0)
    ball.pan(48, 0, view_height_px=480)  # a tenth of the view's height, to the right
    assert ball.target[0] == pytest.approx(-ball.view_height() / 10)
    ball.zoom(1e6)
    assert ball.distance == MAX_DISTANCE
    ball.zoom(-1e6)
    assert ball.distance == MIN_DISTANCE
    ball.orthographic = True
    camera = ball.camera()
    assert camera.orthographic and camera.ortho_height == pytest.approx(ball.view_height())


# -- the server ---------------------------------------------------------------------------------------
class BrokenStart(RuntimeError):
    """What the test factory raises for the config named ``broken``."""


@pytest.fixture(scope="module")
def host(tmp_path_factory, egl):
    from parrender.commands.view import make_engine
    from parrender.config import resolve_config
    from parrender.render.renderer import RenderSettings
    from parrender.view.host import EngineChoice, EngineHost

    model = cached_model(tmp_path_factory, MODEL)
    configs = {name: resolve_config(name) for name in ("db-2", "single")}
    configs["broken"] = configs["single"]

    def factory(config, model, size, settings):
        if factory.fail:
            raise BrokenStart("the workers could not start: out of llamas\nsecond line")
        return make_engine(config, model, size, settings)

    factory.fail = False
    host = EngineHost(model, SIZE, RenderSettings(), configs, EngineChoice("db-2", "phong", False), factory)
    host.factory = factory
    host.start()
    yield host
    host.close()


def serve(host, token=None):
    from parrender.view.server import ViewOptions, ViewServer

    return ViewServer(host, ViewOptions(token=token, jpeg_quality=80, distance=3.0))


async def client_for(server) -> TestClient:
    client = TestClient(TestServer(server.app, host="127.0.0.1"))
    await client.start_server()
    return client


async def next_frame(ws, texts: list | None = None) -> tuple[dict, bytes]:
    """The next binary frame, collecting the JSON messages before it into ``texts``."""
    while True:
        msg = await asyncio.wait_for(ws.receive(), TIMEOUT)
        if msg.type == aiohttp.WSMsgType.BINARY:
            return unpack_frame(msg.data)
        assert msg.type == aiohttp.WSMsgType.TEXT, msg
        if texts is not None:
            texts.append(json.loads(msg.data))


async def next_text(ws, kind: str) -> dict:
    """The next JSON message of ``kind``; frames before it are acknowledged (a displaying page)."""
    while True:
        msg = await asyncio.wait_for(ws.receive(), TIMEOUT)
        if msg.type == aiohttp.WSMsgType.BINARY:
            await ack(ws, unpack_frame(msg.data)[0])
            continue
        assert msg.type == aiohttp.WSMsgType.TEXT, msg
        doc = json.loads(msg.data)
        if doc["type"] == kind:
            return doc


def decode(image: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(image)).convert("RGB"), dtype=np.int16)


async def ack(ws, header: dict) -> None:
    await ws.send_str(json.dumps({"type": "ack", "frame": header["frame"], "latency_ms": 1.0}))


async def drag(ws, seq0: int, steps: int, dx: float = 5.0) -> int:
    await ws.send_str(
        json.dumps({"type": "pointer", "action": "down", "x": 10, "y": 10, "buttons": 1, "seq": seq0})
    )
    for i in range(1, steps + 1):
        await ws.send_str(
            json.dumps(
                {
                    "type": "pointer",
                    "action": "move",
                    "x": 10 + dx * i,
                    "y": 10,
                    "buttons": 1,
                    "seq": seq0 + i,
                }
            )
        )
    return seq0 + steps


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 120))


def test_an_orbit_changes_the_camera_and_yields_a_new_frame(host):
    server = serve(host)

    async def scenario():
        client = await client_for(server)
        try:
            ws = await client.ws_connect("/ws")
            hello = await next_text(ws, "hello")
            assert hello["configs"] == ["broken", "db-2", "single"] and hello["size"] == list(SIZE)
            assert hello["help"] is False and hello["help_lines"][0] == "left drag: orbit (trackball)"
            assert (
                any(line.startswith("i: idle anti-aliasing") for line in hello["help_lines"])
                and " " in hello["keys"]
            )
            header, image = await next_frame(ws)
            assert (header["format"], header["width"], header["height"], header["config"]) == (
                "jpeg",
                64,
                48,
                "db-2",
            )
            assert len(header["workers"]) == 2 and header["workers"][0]["draw"] > 0
            (session,) = server.sessions
            before = session.trackball.camera()
            last = await drag(ws, 1, 5, dx=8.0)
            await asyncio.sleep(0.2)
            await ack(ws, header)
            moved, moved_image = await next_frame(ws)
            if (
                moved["seq"] != last
            ):  # the frame rendered ahead while the first was in flight, then the newest
                await ack(ws, moved)
                moved, moved_image = await next_frame(ws)
            assert (
                moved["frame"] <= header["frame"] + 2 and moved["seq"] == last
            )  # the moves folded into 1-2 frames
            assert session.trackball.camera().position != before.position
            assert np.abs(decode(moved_image) - decode(image)).max() > 30, "the sphere turned: shading moved"
            await ws.close()
        finally:
            await client.close()

    run(scenario())


def test_a_pause_sends_the_same_frame_as_lossless_png(host):
    server = serve(host)

    async def scenario():
        client = await client_for(server)
        try:
            ws = await client.ws_connect("/ws")
            header, jpeg = await next_frame(ws)
            await ack(ws, header)
            still, png = await next_frame(ws)
            assert (
                still["format"] == "png"
                and still["quality"] is None
                and still["frame"] == header["frame"] + 1
            )
            (session,) = server.sessions
            assert np.array_equal(decode(png), session.last_image.image[..., :3])
            assert np.abs(decode(jpeg) - decode(png)).mean() < 8  # the JPEG was the same picture
            await ack(ws, still)
            with pytest.raises(asyncio.TimeoutError):  # nothing changed: nothing more is sent
                await asyncio.wait_for(ws.receive(), 0.8)
            await ws.close()
        finally:
            await client.close()

    run(scenario())


def test_a_slow_client_gets_one_frame_in_flight_and_no_queue(host):
    server = serve(host)

    async def scenario():
        client = await client_for(server)
        try:
            ws = await client.ws_connect("/ws")
            header, _ = await next_frame(ws)
            (session,) = server.sessions
            last = 1
            for _ in range(20):  # 400 moves over a second, never acknowledging the frame
                last = await drag(ws, last + 1, 19)
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.5)
            assert session.frame == 1 and session.in_flight, "nothing more is sent while a frame is in flight"
            assert session.prepared is not None and session.prepared.seq < last, (
                "one frame was rendered ahead"
            )
            with pytest.raises(asyncio.TimeoutError):
                await asyncio.wait_for(ws.receive(), 0.3)
            await ack(ws, header)
            ahead, _ = await next_frame(ws)  # the frame rendered ahead, then one of the newest state
            assert ahead["seq"] < last and session.frame == 2
            await ack(ws, ahead)
            newest, _ = await next_frame(ws)
            assert newest["seq"] == last and session.frame == 3
            transport = ws._response.connection.transport if ws._response.connection else None
            assert transport is None or transport.get_write_buffer_size() == 0
            await ws.close()
        finally:
            await client.close()

    run(scenario())


def test_bad_messages_are_dropped_and_the_server_keeps_serving(host, caplog):
    server = serve(host)
    caplog.set_level(logging.WARNING, logger="parrender.view")

    async def scenario():
        client = await client_for(server)
        try:
            ws = await client.ws_connect("/ws")
            header, _ = await next_frame(ws)
            (session,) = server.sessions
            camera = session.trackball.camera()
            for bad in [
                "not json",
                "[]",
                '{"type":"pointer","action":"move","x":"a","y":1,"buttons":1,"seq":1}',
                '{"type":"config","name":"../../etc/passwd"}',
                '{"type":"key","key":"s","seq":1,"x":1}',
                "x" * (MAX_MESSAGE_BYTES * 4),
            ]:
                await ws.send_str(bad)
            await ws.send_bytes(b"\x00" * 100)
            error = await next_text(ws, "error")  # the unknown config name is answered, never opened
            assert "no such config" in error["text"]
            await ws.send_str('{"type":"key","key":"s","seq":2}')
            status = await next_text(ws, "status")
            assert status["overlay"] is True
            assert session.trackball.camera() == camera, "no bad message moved the camera"
            await ack(ws, header)
            assert (await next_frame(ws))[0]["frame"] == 2
            await ws.close()
            # beyond the WebSocket's own limit the connection closes; the server does not
            ws = await client.ws_connect("/ws")
            await ws.send_str("x" * (MAX_FRAME_BYTES + 1))
            while (await asyncio.wait_for(ws.receive(), TIMEOUT)).type not in (
                aiohttp.WSMsgType.CLOSE,
                aiohttp.WSMsgType.CLOSED,
            ):
                pass
            ws = await client.ws_connect("/ws")
            await next_frame(ws)
            await ws.close()
        finally:
            await client.close()

    run(scenario())
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "not JSON" in text or "dropped" in text, text


def test_a_flood_is_cut_by_the_rate_limit_and_logged_briefly(host, caplog, monkeypatch):
    # A bucket that refills once in 100 s: the flood is cut after its burst however slowly this
    # machine's one event loop sends it (at the real 300 a second, a loaded machine's ~340 messages
    # a second let the last one through)
    import parrender.view.server as view_server
    from parrender.view.throttle import LOG_INTERVAL_S

    monkeypatch.setattr(view_server, "RATE_PER_S", 0.01)
    monkeypatch.setattr(view_server, "BURST", 100.0)
    server = serve(host)
    caplog.set_level(logging.WARNING, logger="parrender.view")

    async def scenario():
        client = await client_for(server)
        try:
            ws = await client.ws_connect("/ws")
            await next_frame(ws)
            (session,) = server.sessions
            started = time.monotonic()
            for i in range(5000):
                await ws.send_str(json.dumps({"type": "wheel", "dy": 1.0, "seq": i + 1}))
            await ws.send_str('{"type":"key","key":"h","seq":9999}')
            await asyncio.sleep(1.0)
            return session.seq, time.monotonic() - started
        finally:
            await client.close()

    seq, lasted = run(scenario())
    assert seq <= 100, "the session saw the flood beyond its burst"
    floods = [r for r in caplog.records if "rate limit" in r.getMessage()]
    assert 1 <= len(floods) <= 1 + lasted / LOG_INTERVAL_S, "the drops are logged, a line a second at most"


def test_the_token_is_required_on_every_request_and_origin_and_host_are_checked(host):
    token = "t0ken-" + "x" * 20

    async def scenario():
        client = await client_for(serve(host, token=token))
        try:
            for path in ("/", "/view.js", "/ws"):
                assert (await client.get(path)).status == 403
                assert (await client.get(path + "?token=wrong-" + "y" * 20)).status == 403
            page = await client.get(f"/?token={token}")
            assert page.status == 200
            html = await page.text()
            assert f"view.js?token={token}" in html
            assert (await client.get(f"/view.js?token={token}")).status == 200
            ws = await client.ws_connect(f"/ws?token={token}")
            await next_frame(ws)
            await ws.close()
        finally:
            await client.close()
        client = await client_for(serve(host))
        try:
            assert (await client.get("/")).status == 200
            assert (
                await client.get("/", headers={"Host": "evil.example:8000"})
            ).status == 403  # DNS rebinding
            assert (await client.get("/nothing")).status == 404
            assert (await client.get("/../configs/db-2.toml")).status in (403, 404)
            with pytest.raises(aiohttp.WSServerHandshakeError) as info:
                await client.ws_connect("/ws", headers={"Origin": "http://evil.example"})
            assert info.value.status == 403
            port = client.server.port
            ws = await client.ws_connect("/ws", headers={"Origin": f"http://127.0.0.1:{port}"})
            await next_frame(ws)
            await ws.close()
        finally:
            await client.close()

    run(scenario())


def test_keys_change_the_view(host):
    server = serve(host)

    async def scenario():
        client = await client_for(server)
        try:
            ws = await client.ws_connect("/ws")
            header, _ = await next_frame(ws)
            await ws.send_str('{"type":"key","key":"h","seq":1}')
            assert (await next_text(ws, "status"))["help"] is True
            await ws.send_str('{"type":"key","key":"q","seq":2}')
            assert (await next_text(ws, "status"))["quality"] == 70
            await ws.send_str('{"type":"key","key":"o","seq":3}')
            assert (await next_text(ws, "status"))["orthographic"] is True
            await ws.send_str('{"type":"key","key":"f","seq":4}')  # db-2 does not balance: nothing to freeze
            error = await next_text(ws, "error")
            assert "does not balance" in error["text"] and error["balance_frozen"] is False
            await ws.send_str('{"type":"key","key":"F","seq":5}')
            assert (await next_text(ws, "error"))["balance_frozen"] is False
            await ack(ws, header)
            frame, _ = await next_frame(ws)
            while frame["seq"] < 3:  # a frame rendered ahead after q, before o
                await ack(ws, frame)
                frame, _ = await next_frame(ws)
            assert frame["quality"] == 70 and frame["format"] == "jpeg"
            (session,) = server.sessions
            assert session.trackball.camera().orthographic
            await ws.close()
        finally:
            await client.close()

    run(scenario())


def test_a_config_switch_starts_in_the_background_and_a_failed_one_keeps_the_old(host):
    server = serve(host)

    async def scenario():
        client = await client_for(server)
        try:
            ws = await client.ws_connect("/ws")
            header, _ = await next_frame(ws)
            await ack(ws, header)
            await ws.send_str('{"type":"config","name":"single"}')
            await ws.send_str('{"type":"key","key":" ","seq":1}')  # input while single starts
            texts, served_meanwhile = [], []
            while True:
                header, _ = await next_frame(ws, texts)
                await ack(ws, header)
                if header["config"] == "single":
                    break
                if "switched" not in [t["type"] for t in texts]:
                    served_meanwhile.append(header["seq"])
            kinds = [t["type"] for t in texts]
            assert "switched" in kinds and kinds.index("status") < kinds.index("switched")
            assert 1 in served_meanwhile, "the old engine served the input while the new one started"
            assert len(header["workers"]) == 1
            host.factory.fail = True
            try:
                await ws.send_str('{"type":"config","name":"broken"}')
                error = await next_text(ws, "error")
                assert error["text"] == "broken: the workers could not start: out of llamas"
                assert host.choice.config == "single"
                await ws.send_str('{"type":"key","key":" ","seq":2}')
                header, _ = await next_frame(ws)
                assert header["config"] == "single"
            finally:
                host.factory.fail = False
            await ack(ws, header)
            await ws.send_str('{"type":"key","key":"r","seq":3}')  # shading: also a new engine
            while True:
                header, _ = await next_frame(ws)
                await ack(ws, header)
                if header["shading"] != "phong":
                    break
            assert header["shading"] == "flat"
            await ws.send_str('{"type":"config","name":"db-2"}')
            while header["config"] != "db-2":
                header, _ = await next_frame(ws)
                await ack(ws, header)
            await ws.close()
        finally:
            await client.close()

    run(scenario())
    assert host.choice.config == "db-2" and len(host._alive) == 1, "each replaced engine was closed"


# -- the command --------------------------------------------------------------------------------------
def cli(*args, timeout=60):
    return subprocess.run(
        [sys.executable, "-m", "parrender.cli", "view", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.parametrize(
    "args, message",
    [
        (["--host", "0.0.0.0"], "--host 0.0.0.0: serving beyond this machine needs --token"),
        (["--token", "short"], "--token: must be 16 to 128 characters"),
        (["-c", "nonesuch"], "nonesuch: no such config file"),
    ],
)
def test_bad_command_lines_are_one_line_and_exit_2(args, message):
    result = cli(MODEL, *args)
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().splitlines() == [
        f"parrender: error: {result.stderr.split('error: ', 1)[1].strip()}"
    ]
    assert message in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize(
    "sig, code, word", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")]
)
def test_ctrl_c_and_sigterm_stop_the_view_and_leave_nothing(egl, tmp_path, sig, code, word):
    from test_faults import engine_workers, process_alive, segment_exists

    env = dict(os.environ, PARRENDER_CACHE_DIR=str(tmp_path))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "parrender.cli",
            "view",
            MODEL,
            "-c",
            "db-2",
            "--size",
            "64x48",
            "--port",
            "0",
        ],
        env=env,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        line = proc.stdout.readline()
        match = re.search(r"serving (http://127\.0\.0\.1:(\d+)/)", line)
        assert match, line + proc.stderr.read() if proc.poll() is not None else line
        pids, segment = engine_workers(proc.pid, 2)

        async def watch():  # a viewer is connected and receiving when the signal comes
            async with aiohttp.ClientSession() as http:
                async with http.ws_connect(f"ws://127.0.0.1:{match.group(2)}/ws") as ws:
                    await next_frame(ws)
                    os.killpg(proc.pid, sig)
                    async for _ in ws:
                        pass

        threading.Thread(target=lambda: asyncio.run(watch()), daemon=True).start()
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=10)
    assert proc.returncode == code, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == f"parrender: {word}", err
    # (not test_faults.assert_nothing_left: this module's own host keeps workers of this process alive)
    assert not any(process_alive(pid) for pid in pids), "no worker outlives the view"
    assert not segment_exists(segment), "nothing holds the engine's segment any more"


# -- encoders and failures ------------------------------------------------------------------------------
def test_every_jpeg_encoder_and_the_png_round_trip_an_engine_sized_frame():
    from parrender.view import encode

    rng = np.random.default_rng(5)
    frame = np.zeros((48, 64, 4), dtype=np.uint8)
    frame[..., :3] = np.linspace(0, 255, 64, dtype=np.uint8)[None, :, None]  # a smooth ramp: JPEG keeps it
    frame[10:20, 10:30, :3] = rng.integers(0, 255, 3, dtype=np.uint8)
    frame[..., 3] = 255
    assert encode.JPEG_ENCODER == next(iter(encode.JPEG_ENCODERS)) and "pillow" in encode.JPEG_ENCODERS
    for name, encoder in encode.JPEG_ENCODERS.items():
        decoded = decode(encoder(frame, 90))
        assert decoded.shape == (48, 64, 3), name
        assert np.abs(decoded - frame[..., :3]).mean() < 4, name
    assert np.array_equal(decode(encode.encode_png(frame)), frame[..., :3])
    timed = encode.time_encoders(frame, rounds=1)
    assert set(timed) == {f"jpeg {n}" for n in encode.JPEG_ENCODERS} | {"png"}


def test_a_failed_frame_is_reported_and_the_next_input_renders_again(host):
    server = serve(host)
    real_render = host._render
    failures = []

    def failing_render(camera, jitter=(0.0, 0.0)):
        if not failures:
            failures.append(camera)
            from parrender.parallel.engine import EngineError

            raise EngineError("worker 1 (db range [0.5, 1)) died: exit code -9")
        return real_render(camera, jitter)

    async def scenario():
        client = await client_for(server)
        try:
            ws = await client.ws_connect("/ws")
            error = await next_text(ws, "error")
            assert error["text"] == "frame failed: worker 1 (db range [0.5, 1)) died: exit code -9"
            await ws.send_str('{"type":"key","key":" ","seq":1}')
            header, _ = await next_frame(ws)
            assert header["seq"] == 1
            await ws.close()
        finally:
            await client.close()

    host._render = failing_render
    try:
        run(scenario())
    finally:
        host._render = real_render


def segment_holders_of(master: int) -> list[int]:
    """Processes that still map a shared-memory segment master ``master`` created (its label names its pid)."""
    mark = f"/memfd:parrender-{os.getuid()}-{master}-"
    holders = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if mark in (entry / "maps").read_text():
                    holders.append(int(entry.name))
            except OSError:
                continue
    return holders


def test_sigterm_while_a_new_engine_starts_leaves_neither_engine_behind(egl, tmp_path):
    from test_faults import engine_workers, process_alive

    env = dict(os.environ, PARRENDER_CACHE_DIR=str(tmp_path))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "parrender.cli",
            "view",
            MODEL,
            "-c",
            "db-2",
            "--size",
            "64x48",
            "--port",
            "0",
        ],
        env=env,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        match = re.search(r"serving http://127\.0\.0\.1:(\d+)/", proc.stdout.readline())
        assert match
        pids, _ = engine_workers(proc.pid, 2)

        async def switch_then_stop():
            async with aiohttp.ClientSession() as http:
                async with http.ws_connect(f"ws://127.0.0.1:{match.group(1)}/ws") as ws:
                    await next_frame(ws)
                    await ws.send_str('{"type":"config","name":"db-4"}')
                    while True:  # until the new engine is starting in the background
                        msg = await asyncio.wait_for(ws.receive(), TIMEOUT)
                        if msg.type == aiohttp.WSMsgType.TEXT and json.loads(msg.data)["type"] == "status":
                            break
                    os.killpg(proc.pid, signal.SIGTERM)
                    async for _ in ws:
                        pass

        threading.Thread(target=lambda: asyncio.run(switch_then_stop()), daemon=True).start()
        _, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=10)
    assert proc.returncode == 143, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "parrender: terminated", err
    assert not any(process_alive(pid) for pid in pids)
    assert segment_holders_of(proc.pid) == [], "no worker of either engine holds its segment"


def test_idle_antialiasing_refines_the_still_view_up_to_its_samples(host):
    """``i``: while the camera holds still, frames add jittered samples; the last is the PNG mean of
    all of them, equal to accumulating the same jittered frames of the engine directly."""
    from parrender.render.accumulate import render_accumulated
    from parrender.view.keys import IDLE_AA_SAMPLES

    server = serve(host)

    async def scenario():
        client = await client_for(server)
        try:
            ws = await client.ws_connect("/ws")
            header, plain = await next_frame(ws)
            await ws.send_str('{"type":"key","key":"i","seq":1}')
            status = await next_text(ws, "status")
            assert status["idle_aa"] is True and status["text"] == "idle anti-aliasing on"
            frame, data = header, plain
            formats = []
            (session,) = server.sessions
            while not (frame["format"] == "png" and session.idle.done):
                await ack(ws, frame)
                frame, data = await next_frame(ws)
                formats.append(frame["format"])
            assert session.idle.count == IDLE_AA_SAMPLES
            assert formats.count("jpeg") >= IDLE_AA_SAMPLES - 1 and formats[-1] == "png"
            camera = session.trackball.camera()
            await ws.close()
        finally:
            await client.close()
        return camera, decode(data)

    camera, shown = run(scenario())
    engine = host._engine
    expected, _ = render_accumulated(lambda jitter: engine.render(camera, jitter=jitter), IDLE_AA_SAMPLES)
    assert np.array_equal(shown, expected[..., :3].astype(np.int16))
