"""A minimal Chrome DevTools Protocol client: headless Chromium, one page, commands over its WebSocket.

Enough for the browser test and ``view --measure`` (navigate, evaluate, mouse events, screenshots)
without Selenium or Playwright: Chromium is started with ``--remote-debugging-port=0``, prints the
browser's DevTools address, and the page target is driven over aiohttp's WebSocket client. The
browser runs in its own process group and a throw-away profile, both removed by ``close``.
"""

from __future__ import annotations

import asyncio
import base64
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import tempfile
from typing import Self

import aiohttp

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "chrome")
LISTENING = re.compile(r"DevTools listening on (ws://\S+)")
START_TIMEOUT_S = 30.0


def find_browser() -> str | None:
    """Path of a Chromium-family browser on PATH (None when there is none)."""
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    return None


class Browser:
    """Headless Chromium with one page; use ``async with Browser.launch(w, h) as b``."""

    def __init__(self, proc: subprocess.Popen, profile: str, session: aiohttp.ClientSession, ws):
        self.proc, self.profile, self.session, self.ws = proc, profile, session, ws
        self._ids = itertools.count(1)
        self._target_session: str | None = None

    @classmethod
    async def launch(cls, width: int, height: int) -> Browser:
        """Start the browser with a ``width`` x ``height`` window and attach to a blank page."""
        path = find_browser()
        if path is None:
            raise RuntimeError("no Chromium browser on PATH (apt-get install chromium)")
        profile = tempfile.mkdtemp(prefix="parrender-chromium-")
        args = [
            path,
            "--headless=new",
            "--remote-debugging-port=0",
            f"--user-data-dir={profile}",
            f"--window-size={width},{height}",
            "--force-device-scale-factor=1",
            "--no-first-run",
            "--no-default-browser-check",
            "--disable-gpu",
            "--disable-extensions",
            "--mute-audio",
            "--disable-background-timer-throttling",
            "--disable-renderer-backgrounding",
            "about:blank",
        ]
        if os.geteuid() == 0:
            args.insert(1, "--no-sandbox")  # Chromium refuses to run its sandbox as root
        proc = subprocess.Popen(  # noqa: ASYNC220 - Popen returns at once; the wait runs in an executor
            args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True
        )
        session = None
        try:
            address = await asyncio.wait_for(
                asyncio.get_running_loop().run_in_executor(None, _read_address, proc), START_TIMEOUT_S
            )
            session = aiohttp.ClientSession()
            ws = await session.ws_connect(address, max_msg_size=0)
            browser = cls(proc, profile, session, ws)
            targets = await browser.call("Target.getTargets")
            page = next(t for t in targets["targetInfos"] if t["type"] == "page")
            attached = await browser.call("Target.attachToTarget", targetId=page["targetId"], flatten=True)
            browser._target_session = attached["sessionId"]
            await browser.call("Page.enable")
            return browser
        except BaseException:
            if session is not None:
                await session.close()
            _stop(proc, profile)
            raise

    async def call(self, method: str, **params) -> dict:
        """Send one DevTools command (to the page once attached) and return its result."""
        ident = next(self._ids)
        message = {"id": ident, "method": method, "params": params}
        if self._target_session is not None and not method.startswith("Target."):
            message["sessionId"] = self._target_session
        await self.ws.send_str(json.dumps(message))
        while True:
            reply = await self.ws.receive_json()
            if reply.get("id") == ident:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error'].get('message')}")
                return reply.get("result", {})

    async def goto(self, url: str) -> None:
        """Navigate the page to ``url``."""
        await self.call("Page.navigate", url=url)

    async def evaluate(self, expression: str):
        """The value of a JavaScript expression in the page (awaited if it is a promise)."""
        result = await self.call(
            "Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True
        )
        if "exceptionDetails" in result:
            raise RuntimeError(f"page: {result['exceptionDetails'].get('text')}")
        return result["result"].get("value")

    async def wait_for(self, expression: str, timeout: float = 30.0, poll: float = 0.05):
        """Poll ``expression`` until it is truthy; its value (``TimeoutError`` after ``timeout``)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            value = await self.evaluate(expression)
            if value:
                return value
            if loop.time() > deadline:
                raise TimeoutError(f"page: {expression} still false after {timeout:g} s")
            await asyncio.sleep(poll)

    async def mouse(self, kind: str, x: float, y: float, button: str = "left", buttons: int = 1) -> None:
        """One mouse event (``mousePressed`` / ``mouseMoved`` / ``mouseReleased``) at page pixel (x, y)."""
        await self.call(
            "Input.dispatchMouseEvent",
            type=kind,
            x=x,
            y=y,
            button=button,
            buttons=buttons,
            clickCount=1 if kind != "mouseMoved" else 0,
        )

    async def drag(
        self, x0: float, y0: float, x1: float, y1: float, steps: int = 10, delay: float = 0.0
    ) -> None:
        """A left-button drag from (x0, y0) to (x1, y1) in ``steps`` moves."""
        await self.mouse("mousePressed", x0, y0)
        for i in range(1, steps + 1):
            t = i / steps
            await self.mouse("mouseMoved", x0 + (x1 - x0) * t, y0 + (y1 - y0) * t)
            if delay:
                await asyncio.sleep(delay)
        await self.mouse("mouseReleased", x1, y1, buttons=0)

    async def screenshot(self, x: int, y: int, width: int, height: int) -> bytes:
        """PNG of the page rectangle (CSS pixels, device scale 1)."""
        result = await self.call(
            "Page.captureScreenshot",
            format="png",
            clip={"x": x, "y": y, "width": width, "height": height, "scale": 1},
        )
        return base64.b64decode(result["data"])

    async def close(self) -> None:
        """Close the connection, end the browser's process group, remove its profile."""
        try:
            await self.ws.close()
            await self.session.close()
        finally:
            _stop(self.proc, self.profile)

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()


def _read_address(proc: subprocess.Popen) -> str:
    for line in proc.stderr:
        match = LISTENING.search(line)
        if match:
            # keep draining stderr so the browser never blocks on a full pipe
            import threading

            threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()
            return match.group(1)
    raise RuntimeError(f"the browser exited ({proc.wait()}) before it opened its DevTools port")


def _stop(proc: subprocess.Popen, profile: str) -> None:
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(10)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(10)
    shutil.rmtree(profile, ignore_errors=True)
