"""The tile queue in the engine: every tile-queued frame equals the single-context reference (IceT's
rule), every chunk is drawn exactly once, a worker killed mid-frame still yields a complete frame,
bench JSON says who drew how many chunks."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import cached_model

from parrender.config import parse_config
from parrender.measure.quality import image_error
from parrender.parallel.engine import Engine, render_reference
from parrender.parallel.faults import FAULT_ENV

SIZE = (160, 90)
FRAMES = 6


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from parrender.mesh.tree import BuildParams

    # many small leaves, so that DB chunks are many and culling drops some of them
    return cached_model(tmp_path_factory, "synth:torus_knot:30000", BuildParams(max_leaf_triangles=1000))


def cameras(count: int):
    """A close view turning about a point beside the model, so tiles and chunks differ in cost."""
    from parrender.render.camera import Camera

    return [Camera.orbit(30.0 + 7 * k, 10.0, 2.5, target=(0.6, 0.0, 0.0)) for k in range(count)]


def tile_config(mode: str, workers: int = 2, compositing: str = "direct-send", **balance):
    return parse_config({"engine": {"compositing": compositing, "frame_timeout_s": 30},
                         "balance": {"mode": "tiles", **balance},
                         "compound": {"mode": mode, "workers": workers}})  # fmt: skip


@pytest.mark.parametrize(
    "mode,workers,compositing,knob",
    [
        ("2d", 2, "direct-send", {"tile_size": [32, 24]}),
        ("2d", 3, "serial", {"tile_size": [50, 90]}),
        ("db", 2, "direct-send", {"leaves_per_chunk": 2}),
        ("db", 3, "serial", {"leaves_per_chunk": 5}),
    ],
)
def test_every_tile_frame_equals_the_reference_and_draws_each_chunk_once(
    mode, workers, compositing, knob, model, ctx
):
    config = tile_config(mode, workers, compositing, **knob)
    with Engine(config, model, size=SIZE) as engine:
        plan = engine.plan
        chunks = engine.tiles.chunks(plan)
        assert chunks.count > workers
        for k, camera in enumerate(cameras(FRAMES)):
            image = engine.render(camera)
            timings = engine.last_timings
            owners = np.array(timings.chunk_owners)
            # every chunk drawn by exactly one worker; the reply counts agree with the owners
            assert owners.shape == (chunks.count,) and owners.min() >= 0 and owners.max() < workers
            assert timings.chunks == np.bincount(owners, minlength=workers).tolist()
            # the shared table (by claim) says the same as the replies (by chunk)
            order = engine.tiles.last.order
            assert sorted(order.tolist()) == list(range(chunks.count))
            assert np.array_equal(engine.tiles.queue.owner_table(), owners[order])
            reference = render_reference(plan, model.tree, camera, engine.settings, ctx=ctx)
            error = image_error(image, reference)
            assert error.passes_icet_rule, f"frame {k}: {error}"
            if mode == "2d":  # a tile is bit-identical to that region of the single context
                assert error.max_diff == 0, f"frame {k}: {error}"


def test_a_worker_killed_mid_frame_still_yields_a_complete_frame(model, ctx, monkeypatch):
    # worker 1 dies after drawing the first chunk it pulled in frame 2, before reporting it
    monkeypatch.setenv(FAULT_ENV, "worker=1,phase=tile,frame=2,kind=kill")
    config = parse_config({"engine": {"on_worker_failure": "restart", "frame_timeout_s": 30},
                           "balance": {"mode": "tiles", "tile_size": [40, 30]},
                           "compound": {"mode": "2d", "workers": 2}})  # fmt: skip
    with Engine(config, model, size=SIZE) as engine:
        plan = engine.plan
        count = engine.tiles.chunks(plan).count
        results = []
        for camera in cameras(4):
            image = engine.render(camera)
            results.append((camera, image, engine.last_timings.restarts, engine.last_timings.chunk_owners))
        assert engine.restart_events[0]["frame_id"] == 2
    assert [r[2] for r in results] == [0, 1, 0, 0]
    for k, (camera, image, _, owners) in enumerate(results):
        assert len(owners) == count and min(owners) >= 0
        reference = render_reference(plan, model.tree, camera, engine.settings, ctx=ctx)
        error = image_error(image, reference)
        assert error.max_diff == 0, f"frame {k}: {error}"


def test_a_db_worker_killed_mid_frame_still_yields_a_complete_frame(model, ctx, monkeypatch):
    monkeypatch.setenv(FAULT_ENV, "worker=0,phase=tile,frame=1,kind=segv")
    config = parse_config({"engine": {"on_worker_failure": "restart", "frame_timeout_s": 30},
                           "balance": {"mode": "tiles", "leaves_per_chunk": 3},
                           "compound": {"mode": "db", "workers": 2}})  # fmt: skip
    with Engine(config, model, size=SIZE) as engine:
        camera = cameras(1)[0]
        image = engine.render(camera)
        assert engine.last_timings.restarts == 1
        reference = render_reference(engine.plan, model.tree, camera, engine.settings, ctx=ctx)
    assert image_error(image, reference).passes_icet_rule


def test_bench_json_says_how_many_chunks_each_worker_drew(tmp_path):
    import os
    import subprocess
    import sys

    out = tmp_path / "bench.json"
    proc = subprocess.run([sys.executable, "-m", "parrender.cli", "bench", "synth:sphere:4000", "-c", "2d-2",
                           "--balance", "tiles", "--frames", "3", "--warmup", "1", "--size", "96x64",
                           "--view", "20,10,2", "--json", str(out)],
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PARRENDER_CACHE_DIR": str(tmp_path)})  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    balance = doc["config"]["balance"]
    assert balance["mode"] == "tiles" and "tile_size" in balance and "leaves_per_chunk" in balance
    from parrender.balance.tiles import tile_grid

    count = len(tile_grid((0, 0, 96, 64), balance["tile_size"]))
    assert len(doc["frames"]) == 3
    for frame in doc["frames"]:
        assert len(frame["chunks"]) == 2 and sum(frame["chunks"]) == count
        assert len(frame["chunk_owners"]) == count and set(frame["chunk_owners"]) <= {0, 1}


def test_tiles_at_a_resolution_scale_give_the_static_split_s_frames(model):
    # the chunks are cut at the render size and the upscale is the engine's: a 2D tile frame equals
    # the static 2D frame at the same scale, pixel for pixel
    def run(balance: dict):
        config = parse_config({"engine": {"resolution_scale": 0.5, "frame_timeout_s": 30}, "balance": balance,
                               "compound": {"mode": "2d", "workers": 2}})  # fmt: skip
        with Engine(config, model, size=SIZE) as engine:
            return [engine.render(camera) for camera in cameras(2)], engine.last_timings

    static, _ = run({"mode": "none"})
    tiled, timings = run({"mode": "tiles", "tile_size": [16, 15]})
    assert timings.render_size == (80, 45) and sum(timings.chunks) == 5 * 3
    for a, b in zip(static, tiled):
        assert np.array_equal(a, b)
