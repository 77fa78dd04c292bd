"""``view --screenshot``: the page as a browser shows it, taken by the view's own headless Chromium.

A headless browser pointed at the view by hand takes its picture when the page has loaded, before
the first frame has come over the WebSocket (the shot shows the header bar alone). Here the
browser (``view.cdp``) opens the page on a free loopback port, waits until the page has drawn the
lossless still of the first view (a PNG frame, after the moving JPEG ones) and the browser has
painted it, then captures the header bar and the frame and writes the PNG.
"""

from __future__ import annotations

from pathlib import Path

from parrender import fileio
from parrender.view.app import serve
from parrender.view.cdp import Browser, find_browser
from parrender.view.host import EngineHost
from parrender.view.server import ViewOptions, ViewServer

FIRST_FRAME_TIMEOUT_S = 120.0
"""How long the page may take to show its first still (engine start-up and JIT warm-up included)."""
STILL_SHOWN = (
    "window.parrenderView && window.parrenderView.last && window.parrenderView.last.format === 'png'"
)
"""True once the page has drawn a lossless still (``view.js`` counts a frame after drawing it)."""
PAINTED = "new Promise((done) => requestAnimationFrame(() => requestAnimationFrame(() => done(true))))"
"""Resolves after two animation frames: the canvas drawn by then is on screen, so in the capture."""
PAGE_BOX = (
    "(() => { const r = document.getElementById('stage').getBoundingClientRect();"
    " return [Math.round(r.right), Math.round(r.bottom)]; })()"
)
"""Width and height of the page down to the frame's bottom edge (header bar and frame)."""
MARGIN = (40, 120)
"""Browser window beyond the frame size: room for the header bar, so nothing is cut."""


NO_BROWSER = "--screenshot drives headless Chromium, and there is none on PATH (apt-get install chromium)"


def require_browser() -> None:
    """Refuse (a one-line ``ValueError``) when there is no Chromium to take the picture with."""
    if find_browser() is None:
        raise ValueError(NO_BROWSER)


async def viewport(browser: Browser, width: int, height: int) -> None:
    """Set the page's viewport to ``width`` x ``height``: a headless window's viewport is smaller
    than the window by the browser's own bars, and nothing outside the viewport is painted."""
    await browser.call(
        "Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False
    )


async def screenshot_view(
    host: EngineHost, options: ViewOptions, path: Path, timeout: float = FIRST_FRAME_TIMEOUT_S
) -> tuple[int, int]:
    """Serve the view on a free loopback port, take the page's picture once its first still is
    painted, write it to ``path`` (PNG) and return its size (width, height)."""
    require_browser()
    taken: list[tuple[int, int]] = []

    async def scenario(server: ViewServer, url: str) -> None:
        width, height = host.size
        window = (width + MARGIN[0], height + MARGIN[1])
        browser = await Browser.launch(*window)
        try:
            await viewport(browser, *window)
            await browser.goto(url)
            await browser.wait_for(STILL_SHOWN, timeout)
            box_width, box_height = await browser.evaluate(PAGE_BOX)
            if box_height > window[1]:  # a narrow window wraps the header bar onto more lines
                await viewport(browser, window[0], box_height)
                box_width, box_height = await browser.evaluate(PAGE_BOX)
            await browser.evaluate(PAINTED)
            png = await browser.screenshot(0, 0, box_width, box_height)
        finally:
            await browser.close()
        fileio.write_bytes(path, png)
        taken.append((box_width, box_height))

    await serve(host, options, "127.0.0.1", 0, until=scenario)
    return taken[0]
