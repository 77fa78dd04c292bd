"""``parrender view --screenshot``: the page with its first frame, taken by the view's own headless
Chromium (a browser pointed at the page by hand shoots before the first frame arrives)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("aiohttp", reason="the view needs aiohttp (pip install -e '.[view]')")

from parrender.cli import main
from parrender.view.cdp import find_browser

MODEL = "synth:asteroid:20000"
SIZE = (160, 120)


def test_screenshot_without_a_browser_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PATH", str(tmp_path))  # no chromium on it
    assert main(["view", MODEL, "--screenshot", str(tmp_path / "shot.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    from parrender.view.screenshot import NO_BROWSER

    assert err == [f"parrender: error: {NO_BROWSER}"]
    assert not (tmp_path / "shot.png").exists()


def test_screenshot_and_measure_do_not_go_together(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["view", "--screenshot", str(tmp_path / "shot.png"), "--measure", "2"])
    assert stop.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


@pytest.mark.skipif(find_browser() is None, reason="no Chromium on PATH (apt-get install chromium)")
def test_screenshot_shows_the_header_and_the_first_frame(egl, tmp_path):
    from PIL import Image

    shot = tmp_path / "shot.png"
    result = subprocess.run(
        [sys.executable, "-m", "parrender", "view", MODEL, "-c", "db-2", "--size", f"{SIZE[0]}x{SIZE[1]}",
         "--screenshot", str(shot)],
        cwd=tmp_path, env=dict(os.environ, PARRENDER_CACHE_DIR=str(tmp_path / "cache")),
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().startswith(f"wrote {shot} ("), result.stdout
    image = np.asarray(Image.open(shot).convert("RGB"), dtype=np.int16)
    height, width, _ = image.shape
    assert width >= SIZE[0] and height > SIZE[1], "the header bar above the frame"
    frame = image[height - SIZE[1] :, : SIZE[0]]  # the frame ends the page's bottom edge
    page = np.array([0x11, 0x11, 0x11])  # view.css: the page background, never the frame's
    assert not (frame == page).all(axis=(1, 2)).any(), "part of the frame is not painted"
    lit = (frame.max(axis=2) > 20).mean()
    assert 0.05 < lit < 0.95 and frame.std() > 10, f"the frame is blank or flat ({lit:.1%} lit)"
