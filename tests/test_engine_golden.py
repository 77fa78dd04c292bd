"""Golden images through the engine: every shipped config, a small synthetic model, demo colours.

Demo colours paint each worker's share in its own colour, so these images pin down both the
pixels and the decomposition (which worker drew what). ``test_engine.py`` checks the same configs
against the single-context reference; this catches changes that keep engine and reference equal
but alter both (or the split). Regenerate with ``python scripts/update_golden.py`` and review the
PNGs. Tolerance as in ``tests/test_render.py``: on a software rasterizer at most 0.1% of the
pixels may differ by more than 2 in a channel; on a GPU 1% by more than 8.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from parrender.config import load_config, shipped_config_dir

GOLDEN_DIR = Path(__file__).parent / "golden"
UPDATE_GOLDEN = os.environ.get("PARRENDER_UPDATE_GOLDEN") == "1"
SIZE = (96, 64)
SHIPPED = sorted(shipped_config_dir().glob("*.toml"))


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from parrender.mesh.model import load_model
    from parrender.mesh.tree import BuildParams

    return load_model(
        "synth:torus_knot:12000",
        BuildParams(max_leaf_triangles=500),
        cache_dir=tmp_path_factory.mktemp("golden-cache"),
    )


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_engine_golden(path, model, golden_tolerance):
    from PIL import Image

    from parrender.parallel.pipeline import open_engine
    from parrender.render.camera import spin_camera
    from parrender.render.renderer import RenderSettings
    from parrender.render.single import write_png

    config = load_config(path)
    settings = RenderSettings(color_mode="demo")
    with open_engine(config, model, size=SIZE, settings=settings) as engine:
        image = engine.render(spin_camera(25))
    golden = GOLDEN_DIR / f"engine-{path.stem}.png"
    if UPDATE_GOLDEN:
        write_png(golden, image)
        return
    if not golden.exists():
        pytest.fail(f"{golden} missing: run scripts/update_golden.py")
    expected = np.asarray(Image.open(golden).convert("RGBA"))
    assert expected.shape == image.shape, (expected.shape, image.shape)
    diff = np.abs(expected.astype(np.int16) - image.astype(np.int16)).max(axis=2)
    threshold, max_bad = golden_tolerance
    bad = float(np.mean(diff > threshold))
    assert bad <= max_bad, (
        f"{path.stem}: {bad:.3%} of pixels differ by more than {threshold} (max {diff.max()})"
    )
    assert (image[..., :3].max(axis=2) > 0).mean() > 0.05  # something was drawn
