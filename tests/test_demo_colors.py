"""``--demo-colors`` shows the decomposition: each engine task's part in its own colour."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from parrender.decomp.compound import DEMO_PALETTE


def _render(tmp_path, *args) -> np.ndarray:
    from PIL import Image

    out = tmp_path / f"{len(list(tmp_path.iterdir()))}.png"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "parrender.cli",
            "render",
            "synth:sphere:4000",
            "--size",
            "96x64",
            "-o",
            str(out),
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, PARRENDER_CACHE_DIR=str(tmp_path / "cache")),
    )
    assert proc.returncode == 0, proc.stderr
    return np.asarray(Image.open(out).convert("RGB")).astype(np.float64)


def _hue_share(image: np.ndarray, color) -> float:
    """Share of lit pixels whose RGB direction is that of ``color`` (shading scales, tint stays)."""
    lit = image.sum(axis=-1) > 30
    unit = image[lit] / np.linalg.norm(image[lit], axis=-1, keepdims=True)
    want = np.asarray(color) / np.linalg.norm(color)
    return float(np.mean(unit @ want > 0.995))


@pytest.mark.parametrize("config", ["db-2", "2d-2"])
def test_render_through_the_engine_tints_each_workers_part(tmp_path, config):
    # looking across the first split plane, so that both halves of the DB range face the camera
    tinted = _render(tmp_path, "-c", config, "--demo-colors", "--view", "90,0,3")
    shares = [_hue_share(tinted, DEMO_PALETTE[k]) for k in range(2)]
    assert all(share > 0.2 for share in shares), shares  # both workers' parts show, each in its colour
    plain = _render(tmp_path, "-c", config, "--view", "90,0,3")
    assert max(_hue_share(plain, DEMO_PALETTE[k]) for k in range(2)) < 0.01
