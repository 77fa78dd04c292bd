"""``view --measure``: event-to-displayed-frame latency and frame rate, through a real browser.

Headless Chromium opens the page and is dragged over the frame for the given time (one mouse
move every ``MOVE_INTERVAL_S``, orbiting). The page measures each frame's latency itself: from the
moment it sent the newest input event the frame shows to the moment the frame is drawn on its
canvas, and reports it with the frame's ack; frames per second count the frames displayed. Then
the JPEG encoders are timed on the last frame (interleaved rounds) and everything is printed.
"""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np

from parrender.view import encode
from parrender.view.app import serve
from parrender.view.cdp import Browser, find_browser
from parrender.view.host import EngineHost
from parrender.view.server import ViewOptions, ViewServer

MOVE_INTERVAL_S = 1.0 / 120.0
"""A 120 Hz mouse: faster than any frame rate here, so the pointer never waits for frames."""
SETTLE_S = 1.0
"""Dragging before measuring (the first frames include JIT and cache warm-up)."""


def _percentile(values, q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if len(values) else math.nan


async def measure_view(host: EngineHost, options: ViewOptions, seconds: float, port: int = 0) -> dict:
    """Serve on a free loopback port, drag a headless browser for ``seconds``, print and return the figures."""
    if find_browser() is None:
        raise ValueError(
            "--measure drives headless Chromium, and there is none on PATH (apt-get install chromium)"
        )
    figures: dict = {}

    async def scenario(server: ViewServer, url: str) -> None:
        width, height = host.size
        browser = await Browser.launch(width + 80, height + 160)
        try:
            await browser.goto(url)
            await browser.wait_for("window.parrenderView && window.parrenderView.frames > 0", 60.0)
            rect = await browser.evaluate(
                "(() => { const r = document.getElementById('frame').getBoundingClientRect();"
                " return [r.left, r.top, r.width, r.height]; })()"
            )
            session = next(iter(server.sessions))
            cx, cy = rect[0] + rect[2] / 2, rect[1] + rect[3] / 2
            radius = min(rect[2], rect[3]) / 4
            await browser.mouse("mousePressed", cx + radius, cy)
            loop = asyncio.get_running_loop()
            start = loop.time()
            measured_from = None
            step = 0
            while loop.time() - start < SETTLE_S + seconds:
                if measured_from is None and loop.time() - start >= SETTLE_S:
                    measured_from = (session.frames_displayed, len(session.latencies), time.monotonic())
                angle = step * 0.05
                step += 1
                await browser.mouse(
                    "mouseMoved", cx + radius * math.cos(angle), cy + radius * math.sin(angle)
                )
                await asyncio.sleep(MOVE_INTERVAL_S)
            frames0, latencies0, t0 = measured_from
            elapsed = time.monotonic() - t0
            await browser.mouse("mouseReleased", cx, cy, buttons=0)
            latencies = list(session.latencies)[latencies0:]
            engine_ms = list(session.engine_ms)[-(session.frames_displayed - frames0) :] or list(
                session.engine_ms
            )
            figures.update(
                frames=session.frames_displayed - frames0,
                seconds=elapsed,
                fps=(session.frames_displayed - frames0) / elapsed,
                latency_median_ms=_percentile(latencies, 50),
                latency_p95_ms=_percentile(latencies, 95),
                engine_frame_median_ms=_percentile(engine_ms, 50),
                moves=step,
            )
            figures["encoders"] = encode.time_encoders(session.last_image.image, session.quality)
        finally:
            await browser.close()

    await serve(host, options, "127.0.0.1", port, until=scenario)
    width, height = host.size
    print(
        f"view: {width}x{height}, config {host.choice.config}, {host.choice.shading}, JPEG {encode.JPEG_ENCODER} "
        f"q{options.jpeg_quality}, headless Chromium dragged for {figures['seconds']:.1f} s "
        f"({figures['moves']} mouse moves)"
    )
    print(f"  displayed frames      {figures['frames']} ({figures['fps']:.2f} FPS)")
    print(
        f"  event -> displayed    median {figures['latency_median_ms']:.1f} ms, p95 {figures['latency_p95_ms']:.1f} ms"
    )
    print(f"  engine frame          median {figures['engine_frame_median_ms']:.1f} ms")
    for name, (secs, size) in figures["encoders"].items():
        print(f"  encode {name:<16}median {secs * 1000:.1f} ms, {size / 1024:.0f} KiB")
    return figures
