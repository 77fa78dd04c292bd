"""The load equalizer in the engine: balanced frames over a moving camera against the single-context
reference (IceT's rule), and a worker replaced mid-run carrying on with the balanced share."""

from __future__ import annotations

import dataclasses
import os

import pytest
from conftest import cached_model

from parrender.config import BalanceSettings, load_config, parse_config, shipped_config_dir
from parrender.measure.quality import image_error
from parrender.parallel.engine import Engine, render_reference
from parrender.parallel.faults import FAULT_ENV

SIZE = (128, 72)
FRAMES = 12


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from parrender.mesh.tree import BuildParams

    # small leaves, so that DB splits have many leaf starts to move over
    return cached_model(tmp_path_factory, "synth:torus_knot:30000", BuildParams(max_leaf_triangles=1000))


def off_centre_cameras(count: int):
    """A close view turning three degrees a frame about a point beside the model (it sits off to one side)."""
    from parrender.render.camera import Camera

    return [Camera.orbit(30.0 + 3 * k, 10.0, 2.5, target=(0.7, 0.0, 0.0)) for k in range(count)]


def balanced(name: str, **changes):
    config = load_config(shipped_config_dir() / f"{name}.toml")
    return dataclasses.replace(config, balance=BalanceSettings(mode="load", **changes))


@pytest.mark.parametrize("name", ["db-2", "2d-2", "2d-db-4", "eye-db-4"])
def test_every_balanced_frame_equals_the_reference(name, model, ctx):
    config = balanced(name)
    cameras = off_centre_cameras(FRAMES)
    with Engine(config, model, size=SIZE) as engine:
        plan = engine.plan
        frames, shares = [], []
        for camera in cameras:
            shares.append(engine.equalizer.shares)
            frames.append(engine.render(camera))
    assert any(s != plan.shares for s in shares), "the equalizer never moved the split"
    for k, (camera, image, used) in enumerate(zip(cameras, frames, shares)):
        reference = render_reference(plan.with_shares(used), model.tree, camera, engine.settings, ctx=ctx)
        error = image_error(image, reference)
        assert error.passes_icet_rule, f"frame {k}: {error}"


def test_a_worker_restarted_mid_run_gets_a_valid_share(model, ctx, monkeypatch):
    monkeypatch.setenv(FAULT_ENV, "worker=1,frame=6,kind=kill")
    config = parse_config({"engine": {"on_worker_failure": "restart", "frame_timeout_s": 20},
                           # uneven usage: the split surely moves before the restart
                           "balance": {"mode": "load", "usage": [1, 3]}, "compound": {"mode": "db", "workers": 2}})  # fmt: skip
    cameras = off_centre_cameras(10)
    with Engine(config, model, size=SIZE) as engine:
        images, restarts, used = [], [], []
        for camera in cameras:
            used.append(engine.equalizer.shares)
            images.append(engine.render(camera))
            restarts.append(engine.last_timings.restarts)
            if restarts[-1]:
                held = engine.equalizer.shares
        plan = engine.plan
    assert restarts == [0, 0, 0, 0, 0, 1, 0, 0, 0, 0]
    # the frame with the restart moved nothing (a new process's first draw is no measure of its share)
    assert held == used[5] == used[6]
    assert used[5] != plan.shares, "the replacement must take over a balanced share, not the plan's"
    for k, (camera, image, shares) in enumerate(zip(cameras, images, used)):
        reference = render_reference(plan.with_shares(shares), model.tree, camera, engine.settings, ctx=ctx)
        assert image_error(image, reference).passes_icet_rule, f"frame {k}"


def test_freezing_holds_the_split(model):
    config = balanced("2d-2")
    cameras = off_centre_cameras(8)
    with Engine(config, model, size=SIZE) as engine:
        for camera in cameras[:4]:
            engine.render(camera, copy=False)
        engine.freeze_balance()
        frozen = engine.equalizer.shares
        for camera in cameras[4:]:
            engine.render(camera, copy=False)
            assert [s["viewport"] for s in engine.last_timings.shares] == [list(s.viewport) for s in frozen]
    assert frozen != engine.plan.shares


def test_bench_json_records_each_frames_shares_and_balance(tmp_path):
    import json
    import subprocess
    import sys

    out = tmp_path / "bench.json"
    proc = subprocess.run([sys.executable, "-m", "parrender.cli", "bench", "synth:sphere:4000", "-c", "2d-2",
                           "--balance", "load", "--freeze-balance", "--frames", "4", "--warmup", "4",
                           "--size", "96x64", "--view", "20,10,2", "--json", str(out)],
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PARRENDER_CACHE_DIR": str(tmp_path)})  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "imbalance (median)" in proc.stdout and "balance load (frozen after warm-up)" in proc.stdout
    doc = json.loads(out.read_text())
    assert doc["schema_version"] >= 3
    assert doc["config"]["balance"] == {"mode": "load", "damping": 0.5, "boundary": 1, "resistance": 0.0,
                                        "usage": None, "frozen": True}  # fmt: skip
    frames = doc["frames"]
    assert all(
        len(f["shares"]) == 2 and f["imbalance"] >= 1.0 and 0.0 <= f["idle_share"] < 1.0 for f in frames
    )
    assert len({tuple(f["shares"][0]["viewport"]) for f in frames}) == 1  # frozen
    assert doc["summary"]["imbalance_median"] >= 1.0
