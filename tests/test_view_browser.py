"""``parrender view`` in a real browser: headless Chromium (driven over the DevTools protocol) opens
the page, shows the first frame, is dragged, and its screenshots are checked against the engine's frame."""

from __future__ import annotations

import asyncio
import io

import numpy as np
import pytest

pytest.importorskip("aiohttp", reason="the view needs aiohttp (pip install -e '.[view]')")
from aiohttp.test_utils import TestServer
from conftest import cached_model

from parrender.view.cdp import Browser, find_browser

MODEL = "synth:asteroid:20000"  # lumps and craters: a turn shows (a head-lit sphere looks the same from everywhere)
SIZE = (160, 120)

pytestmark = pytest.mark.skipif(
    find_browser() is None, reason="no Chromium on PATH (apt-get install chromium)"
)


@pytest.fixture(scope="module")
def host(tmp_path_factory, egl):
    from parrender.commands.view import make_engine
    from parrender.config import resolve_config
    from parrender.render.renderer import RenderSettings
    from parrender.view.host import EngineChoice, EngineHost

    model = cached_model(tmp_path_factory, MODEL)
    host = EngineHost(
        model,
        SIZE,
        RenderSettings(),
        {"db-2": resolve_config("db-2")},
        EngineChoice("db-2", "phong", False),
        make_engine,
    )
    host.start()
    yield host
    host.close()


def image(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def test_the_page_shows_frames_follows_a_drag_and_matches_the_engine(host):
    from parrender.render.camera import fit_distance
    from parrender.view.server import ViewOptions, ViewServer

    server = ViewServer(
        host,
        ViewOptions(token=None, jpeg_quality=80, distance=fit_distance(host.model.tree, SIZE[0] / SIZE[1])),
    )

    async def scenario():
        web = TestServer(server.app, host="127.0.0.1")
        await web.start_server()
        browser = await Browser.launch(400, 360)
        try:
            await browser.goto(f"http://127.0.0.1:{web.port}/")
            await browser.wait_for("window.parrenderView && window.parrenderView.frames > 0", 60)
            left, top = await browser.evaluate(
                "(() => { const r = document.getElementById('frame').getBoundingClientRect(); return [r.left, r.top]; })()"
            )
            # the still (PNG) of the first view: lossless, so the canvas must be the engine's frame
            await browser.wait_for("window.parrenderView.last.format === 'png'", 30)
            (session,) = server.sessions
            start = session.trackball.camera()
            first = image(await browser.screenshot(left, top, *SIZE))
            engine_first = session.last_image.image[..., :3].astype(np.int16)
            lit = (first.max(axis=2) > 20).mean()
            assert 0.05 < lit < 0.95 and first.std() > 10, f"the canvas is blank or flat ({lit:.1%} lit)"
            assert np.abs(first - engine_first).max() <= 2, "the displayed frame is the engine's"

            await browser.drag(left + 40, top + 60, left + 120, top + 70, steps=8, delay=0.02)
            await browser.wait_for(
                f"window.parrenderView.last.seq >= {9} && window.parrenderView.last.format === 'png'", 30
            )
            after = image(await browser.screenshot(left, top, *SIZE))
            engine_after = session.last_image.image[..., :3].astype(np.int16)
            assert np.abs(after - first).mean() > 5, "the view turned with the drag"
            assert np.abs(after - engine_after).max() <= 2
            assert session.trackball.camera().position != start.position

            # a moving frame (JPEG) is the engine's frame as the encoder sent it: decoders differ by
            # rounding only (should the still have replaced it before the screenshot, it is lossless)
            from parrender.view.encode import encode_jpeg

            jpegs = await browser.evaluate("window.parrenderView.counts.jpeg")
            await browser.drag(left + 100, top + 60, left + 80, top + 50, steps=2)
            await browser.wait_for(f"window.parrenderView.counts.jpeg > {jpegs}", 30)
            for _ in range(50):  # a screenshot of the frame the server sent last (not of one before it)
                shown = await browser.evaluate(
                    "[window.parrenderView.last.frame, window.parrenderView.last.format]"
                )
                moving = image(await browser.screenshot(left, top, *SIZE))
                if (
                    shown
                    == await browser.evaluate(
                        "[window.parrenderView.last.frame, window.parrenderView.last.format]"
                    )
                    and shown[0] == session.frame
                ):
                    break
            else:
                pytest.fail("the page never settled on the server's last frame")
            engine_frame = session.last_image.image
            lossless = engine_frame[..., :3].astype(np.int16)
            sent = image(encode_jpeg(engine_frame, session.quality)) if shown[1] == "jpeg" else lossless
            jpeg_error = np.abs(image(encode_jpeg(engine_frame, session.quality)) - lossless)
            diff = np.abs(moving - sent)
            assert diff.mean() < 1.5 and np.percentile(diff, 99.9) <= 16, (
                diff.mean(),
                np.percentile(diff, 99.9),
            )
            assert diff.mean() < jpeg_error.mean() + 0.5, "within what JPEG itself loses"
        finally:
            await browser.close()
            await web.close()

    asyncio.run(asyncio.wait_for(scenario(), 180))
