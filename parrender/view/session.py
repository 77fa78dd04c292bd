"""One client of the view: its camera, its keys, and the pacing of its frames.

Pacing: a session has at most one frame in flight. Input only changes the session's state (the
trackball, the newest event's sequence number) and marks it dirty; the frame loop renders the
state as it is, and sends the frame when the previous one has been acknowledged (``ack``: the
page has drawn it). While a frame is in flight the next one is rendered and encoded ahead (one,
``prepared``), so the engine does not idle during the transfer, the decode and the ack's way
back. A slow client therefore gets fewer frames and nothing queues up: at most one frame on the
wire and one prepared; the events between two frames are folded into one camera. When no input has come for
``STILL_SECONDS`` after a JPEG frame, the same image is sent again as lossless PNG. With idle
anti-aliasing on (``i``), the still view is instead refined: one jittered sample per frame
(``render.accumulate.IdleAA``), each sent as JPEG, the last (all ``IDLE_AA_SAMPLES``) as PNG; any
input restarts it.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, replace

from parrender.render.accumulate import IdleAA
from parrender.view import encode
from parrender.view.host import EngineHost, RenderedFrame, next_shading, one_line
from parrender.view.keys import IDLE_AA_SAMPLES, KEY_TABLE
from parrender.view.protocol import (
    Ack,
    FrameHeader,
    Key,
    Message,
    Pointer,
    SelectConfig,
    Wheel,
    WorkerBar,
    pack_frame,
)
from parrender.view.throttle import ThrottledLog
from parrender.view.trackball import Trackball

log = logging.getLogger("parrender.view")

STILL_SECONDS = 0.25
"""Quiet time after the last input before the still frame is sent as PNG (a pause, not a drag's jitter)."""
FPS_WINDOW_S = 1.0
"""The overlay's frame rate counts the frames displayed over this last stretch of time."""
LEFT, RIGHT, MIDDLE = 1, 2, 4
"""DOM ``buttons`` bits."""
FAILURES = ThrottledLog(log)
"""Failed frames of every session: a dead engine under a stream of input costs one line a second."""
LATENCY_SAMPLES = 10_000
"""Latencies kept per session for ``view --measure`` (a bounded ring)."""


@dataclass(frozen=True)
class PreparedFrame:
    """A frame rendered and encoded, waiting for the previous one's acknowledgement."""

    rendered: RenderedFrame
    seq: int
    format: str
    quality: int | None
    data: bytes
    encode_ms: float


class Session:
    """One WebSocket client. ``send_bytes`` / ``send_json`` write to it (awaitable)."""

    def __init__(
        self,
        host: EngineHost,
        send_bytes: Callable[[bytes], Awaitable[None]],
        send_json: Callable[[dict], Awaitable[None]],
        jpeg_quality: int,
        distance: float,
    ):
        self.host = host
        self._send_bytes = send_bytes
        self.send_json = send_json
        self.quality = jpeg_quality
        self.trackball = Trackball(distance=distance)
        self.overlay = False
        self.help = False
        self.seq = 0  # newest input event folded into the state
        self.frame = 0  # frames sent
        self.in_flight = False
        self.dirty = True  # the first frame
        self.still_sent = False
        self.last_input = 0.0
        self.last_image = None  # the RenderedFrame sent last (the PNG still re-encodes it)
        self.prepared: PreparedFrame | None = None  # the next frame, rendered while the previous is in flight
        self.last_sent_format = ""
        self._drag: tuple[float, float, int] | None = None  # last pointer x, y and buttons of a drag
        self._wake = asyncio.Event()
        self._wake.set()  # the first frame
        self._closed = False
        self._tasks: set[asyncio.Task] = set()  # engine switches this session asked for, in progress
        self.displayed: collections.deque[float] = collections.deque()
        self.latencies: collections.deque[float] = collections.deque(maxlen=LATENCY_SAMPLES)
        self.frames_displayed = 0
        self.engine_ms: collections.deque[float] = collections.deque(maxlen=LATENCY_SAMPLES)
        self.idle: IdleAA | None = None  # idle anti-aliasing (``i``): None while off
        self.last_error = ""  # the failed frame's reason the page was told last ("": the last frame worked)

    # -- input -------------------------------------------------------------------------------------
    def _changed(self, seq: int | None = None) -> None:
        if seq is not None:
            self.seq = max(self.seq, seq)
        self.dirty = True
        self.still_sent = False
        self.last_input = time.monotonic()
        self._wake.set()

    async def handle(self, message: Message) -> None:
        """Apply one validated message."""
        if isinstance(message, Ack):
            self._ack(message)
        elif isinstance(message, Pointer):
            self._pointer(message)
        elif isinstance(message, Wheel):
            self.trackball.zoom(message.dy)
            self._changed(message.seq)
        elif isinstance(message, Key):
            self.seq = max(self.seq, message.seq)
            try:
                await getattr(self, KEY_TABLE[message.key].method)()
            except Exception as exc:  # noqa: BLE001 - e.g. f on an engine that does not balance: the page says why
                await self.send_json({"type": "error", "text": one_line(exc), **self.state()})
        elif isinstance(message, SelectConfig):
            await self.select_config(message.name)

    def _pointer(self, event: Pointer) -> None:
        if event.action == "down":
            self._drag = (event.x, event.y, event.buttons)
            return
        if event.action == "up" or self._drag is None:
            self._drag = None
            return
        x0, y0, _ = self._drag
        self._drag = (event.x, event.y, event.buttons)
        dx, dy = event.x - x0, event.y - y0
        if event.buttons & LEFT:
            self.trackball.orbit(dx, dy)
        elif event.buttons & (RIGHT | MIDDLE):
            self.trackball.pan(dx, dy, self.host.size[1])
        else:  # a move after the button went up outside the page
            self._drag = None
            return
        self._changed(event.seq)

    def _ack(self, ack: Ack) -> None:
        if not self.in_flight or ack.frame != self.frame:
            return  # a stale or invented ack frees nothing
        now = time.monotonic()
        self.in_flight = False
        self.frames_displayed += 1
        self.displayed.append(now)
        while self.displayed and self.displayed[0] < now - FPS_WINDOW_S:
            self.displayed.popleft()
        if ack.latency_ms is not None:
            self.latencies.append(ack.latency_ms)
        self._wake.set()

    # -- keys --------------------------------------------------------------------------------------
    async def _status(self, text: str) -> None:
        await self.send_json({"type": "status", "text": text, **self.state()})

    def state(self) -> dict:
        """The session's visible state (the page mirrors it: overlay, help, quality...)."""
        choice = self.host.choice
        return {
            "overlay": self.overlay,
            "help": self.help,
            "quality": self.quality,
            "config": choice.config,
            "shading": choice.shading,
            "demo": choice.demo,
            "orthographic": self.trackball.orthographic,
            "balance_frozen": self.host.balance_frozen,
            "idle_aa": self.idle is not None,
            "samples": 0 if self.idle is None else self.idle.count,
        }

    async def toggle_overlay(self) -> None:
        """``s``."""
        self.overlay = not self.overlay
        await self._status(f"statistics {'on' if self.overlay else 'off'}")

    async def toggle_help(self) -> None:
        """``h``."""
        self.help = not self.help
        await self._status("help")

    async def toggle_demo(self) -> None:
        """``d``: a new engine with (or without) demo colours, started in the background."""
        choice = self.host.starting or self.host.choice
        self._background(self.host.switch(replace(choice, demo=not choice.demo)))

    async def cycle_shading(self) -> None:
        """``r``: the next shading, in a new engine started in the background."""
        choice = self.host.starting or self.host.choice
        self._background(self.host.switch(replace(choice, shading=next_shading(choice.shading))))

    async def select_config(self, name: str) -> None:
        """The config menu: only the names the server offered are accepted."""
        if name not in self.host.configs:
            log.warning("dropped a config request for an unknown name (%d characters)", len(name))
            await self.send_json({"type": "error", "text": "no such config in the menu"})
            return
        self._background(self.host.switch(replace(self.host.choice, config=name)))

    def _background(self, coro) -> None:
        """Run an engine switch beside the message loop, so acks and input keep flowing while it starts."""
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def freeze_balance(self) -> None:
        """``f``."""
        await self.host.freeze_balance(True)
        await self._status("load balancing frozen")

    async def unfreeze_balance(self) -> None:
        """``F``."""
        await self.host.freeze_balance(False)
        await self._status("load balancing running")

    async def reset_camera(self) -> None:
        """``space``."""
        self.trackball.reset()
        self._changed()

    async def toggle_ortho(self) -> None:
        """``o``."""
        self.trackball.orthographic = not self.trackball.orthographic
        self._changed()
        await self._status("orthographic" if self.trackball.orthographic else "perspective")

    async def lower_quality(self) -> None:
        """``q``."""
        self.quality = max(encode.MIN_JPEG_QUALITY, self.quality - encode.QUALITY_STEP)
        self._changed()
        await self._status(f"JPEG quality {self.quality}")

    async def raise_quality(self) -> None:
        """``Q``."""
        self.quality = min(encode.MAX_JPEG_QUALITY, self.quality + encode.QUALITY_STEP)
        self._changed()
        await self._status(f"JPEG quality {self.quality}")

    async def idle_antialiasing(self) -> None:
        """``i``: idle anti-aliasing on (the still view gains samples) or off."""
        self.idle = IdleAA(IDLE_AA_SAMPLES) if self.idle is None else None
        self._changed()  # the view is redrawn plain, then refined while it holds still
        await self._status(f"idle anti-aliasing {'on' if self.idle is not None else 'off'}")

    # -- frames ------------------------------------------------------------------------------------
    def engine_changed(self) -> None:
        """A new engine serves: render the current state through it."""
        self._changed()

    def fps(self) -> float:
        """Frames displayed over the last ``FPS_WINDOW_S``."""
        now = time.monotonic()
        return sum(1 for t in self.displayed if t >= now - FPS_WINDOW_S) / FPS_WINDOW_S

    async def run(self) -> None:
        """The frame loop: prepare the next frame when the state changed (while the previous one may
        still be in flight), send it once the previous is acknowledged; the PNG still after a pause."""
        while not self._closed:
            timeout = None
            if self._still_due_in() is not None:
                timeout = self._still_due_in()
            elif (self.dirty and self.prepared is None) or (self.prepared is not None and not self.in_flight):
                timeout = 0.0  # render (ahead, if a frame is in flight) or send now
            if timeout != 0.0:
                try:
                    await asyncio.wait_for(self._wake.wait(), timeout)
                except TimeoutError:
                    pass
                self._wake.clear()
            if self._closed:
                break
            if self.prepared is not None:
                if not self.in_flight:
                    prepared, self.prepared = self.prepared, None
                    await self._send(prepared)
                continue
            if self.dirty:
                await self._prepare()
            elif not self.in_flight and self._still_due_in() == 0.0:
                if self.idle is not None:
                    await self._refine()
                else:
                    self.still_sent = True
                    await self._send(await self._encode(self.last_image, self.seq, "png", None))

    def _still_due_in(self) -> float | None:
        """Seconds until the PNG still is due (0: now); None when none is due (moving, sent, or in flight)."""
        if (
            self.in_flight
            or self.dirty
            or self.prepared is not None
            or self.still_sent
            or self.last_image is None
        ):
            return None
        return max(0.0, self.last_input + STILL_SECONDS - time.monotonic())

    async def _refine(self) -> None:
        """Idle anti-aliasing: render the still view's next jittered sample and send the mean so far
        (JPEG), the final mean as PNG; ``still_sent`` once every sample is in."""
        camera, seq = self.trackball.camera(), self.seq
        jitter = self.idle.begin(camera)
        if jitter is None:  # every sample is in and was sent
            self.still_sent = True
            return
        try:
            rendered = await self.host.render(camera, jitter)
        except Exception as exc:  # noqa: BLE001 - as in _prepare: the page shows why
            await self._frame_failed(exc)
            self.still_sent = True
            return
        if self.dirty or self.idle is None:  # input came while it rendered: that view is gone
            return
        self.idle.add(rendered.image)
        refined = replace(rendered, image=self.idle.image())
        final = self.idle.done
        self.still_sent = final
        await self._send(
            await self._encode(refined, seq, "png" if final else "jpeg", None if final else self.quality)
        )

    async def _frame_failed(self, exc: Exception) -> None:
        """A frame failed: logged at most once a second for all sessions together (``FAILURES``);
        the page hears each new reason once (the next input retries)."""
        text = f"frame failed: {one_line(exc)}"
        FAILURES.warning("frame", text)
        if text != self.last_error:
            self.last_error = text
            await self.send_json({"type": "error", "text": text, **self.state()})

    async def _prepare(self) -> None:
        """Render and encode the current state into ``prepared`` (at most one frame waits there)."""
        self.dirty = False
        seq, quality = self.seq, self.quality
        try:
            rendered = await self.host.render(self.trackball.camera())
        except Exception as exc:  # noqa: BLE001 - a failed frame (a worker died) is shown; the next input retries
            await self._frame_failed(exc)
            return
        self.last_error = ""
        self.engine_ms.append(float(getattr(rendered.timings, "total", 0.0)) * 1000.0)
        self.prepared = await self._encode(rendered, seq, "jpeg", quality)

    async def _encode(self, rendered, seq: int, fmt: str, quality: int | None) -> PreparedFrame:
        loop = asyncio.get_running_loop()
        t0 = time.perf_counter()
        if fmt == "jpeg":
            data = await loop.run_in_executor(None, encode.encode_jpeg, rendered.image, quality)
        else:
            data = await loop.run_in_executor(None, encode.encode_png, rendered.image)
        return PreparedFrame(rendered, seq, fmt, quality, data, (time.perf_counter() - t0) * 1000.0)

    async def _send(self, prepared: PreparedFrame) -> None:
        rendered, timings = prepared.rendered, prepared.rendered.timings
        bars = tuple(
            WorkerBar(
                draw=w.draw * 1000.0,
                readback=w.readback * 1000.0,
                composite=w.composite * 1000.0,
                busy=w.busy * 1000.0,
            )
            for w in (getattr(timings, "workers", None) or [])
            if w is not None
        )
        height, width = rendered.image.shape[:2]
        self.frame += 1
        header = FrameHeader(
            frame=self.frame,
            seq=prepared.seq,
            format=prepared.format,
            width=width,
            height=height,
            quality=prepared.quality,
            config=rendered.choice.config,
            shading=rendered.choice.shading,
            frame_ms=float(getattr(timings, "total", 0.0)) * 1000.0,
            encode_ms=prepared.encode_ms,
            fps=self.fps(),
            workers=bars,
        )
        self.in_flight = True
        self.last_image = rendered  # what the page shows next: the still re-encodes it
        self.last_sent_format = prepared.format
        await self._send_bytes(pack_frame(header, prepared.data))

    def close(self) -> None:
        """Stop the frame loop."""
        self._closed = True
        self._wake.set()
