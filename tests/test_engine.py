"""The multiprocess engine against the single-context reference, plus process and memory hygiene.

Scenario tests cross every shipped config with every registered compositing strategy (IceT's rule
against one context rendering each eye image whole), and move shares between frames. Tests that only
render and compare share one started engine per config (``engine_shelf``), switched between the
strategies (``Engine.use_strategy``; the switch tests pin it to a fresh engine's frames).
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import signal
import time

import numpy as np
import pytest
from conftest import cached_model, egl_or_skip
from procs import process_alive

from parrender.config import COMPOSITING, load_config, parse_config, shipped_config_dir
from parrender.measure.quality import image_error
from parrender.parallel.engine import Engine, WorkerError, render_reference
from parrender.render.renderer import RenderSettings

RANGE_UPLOAD = RenderSettings(leaf_upload="range")
"""Workers that upload their own leaves at start (``leaf_upload = "range"``), for the tests of that path."""

SIZE = (96, 64)
SHIPPED = sorted(shipped_config_dir().glob("*.toml"))


def with_strategy(config, strategy: str):
    """``config`` composited by ``strategy``."""
    return dataclasses.replace(config, engine=dataclasses.replace(config.engine, compositing=strategy))


@pytest.fixture(scope="module")
def gl():
    return egl_or_skip()


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from parrender.mesh.tree import BuildParams

    # Small leaves so that DB splits have many leaves to share.
    return cached_model(tmp_path_factory, "synth:torus_knot:30000", BuildParams(max_leaf_triangles=1000))


@pytest.fixture(scope="module")
def camera():
    from parrender.render.camera import spin_camera

    return spin_camera(25)


def segment_alive(label: str) -> bool:
    from parrender.parallel.shm import segment_holders

    return bool(segment_holders(label))


def assert_icet_rule(image, reference, exact=False):
    diff = image_error(image, reference)
    if exact:
        assert diff.max_diff == 0, diff
    else:
        assert diff.passes_icet_rule, diff


def config_then_strategy(paths) -> list:
    """Every (config, strategy) case, the strategies of one config next to each other: each config's
    engine then starts once (``engine_shelf``) and switches strategy between its cases."""
    return [pytest.param(p, s, id=f"{p.stem}-{s}") for p in paths for s in COMPOSITING]


@pytest.mark.parametrize("path, strategy", config_then_strategy(SHIPPED))
def test_shipped_config_matches_reference(path, strategy, model, camera, gl, engine_shelf):
    from parrender.parallel.pipeline import open_engine

    config = load_config(path)
    # one engine per config, switched to each strategy in turn: a switched engine renders what a
    # fresh one started with that strategy does (test_switching_strategy_between_frames_...)
    engine = engine_shelf.get(
        path, lambda: open_engine(config, model, size=SIZE, settings=RenderSettings()), strategy
    )
    image = engine.render(camera)
    image2 = engine.render(camera)
    pids = {info["pid"] for info in engine.worker_info}
    plan = engine.plan
    reference = render_reference(plan, model.tree, camera, engine.settings, eye_base=config.eye_base, ctx=gl)
    assert image.shape == (SIZE[1], SIZE[0], 4)
    assert np.array_equal(image, image2), "the same frame twice gives the same pixels"
    assert len(pids) == plan.worker_count and os.getpid() not in pids
    has_depth = any(t.needs_depth for t in plan.tasks)
    assert_icet_rule(image, reference, exact=not has_depth)
    assert image[..., :3].max() > 0, "something was drawn"


def random_splits(seed: int) -> dict[str, dict]:
    """A random three-way ``db`` split and a random two-tile ``2d`` split, by compound mode."""
    rng = np.random.default_rng(seed)
    cuts = np.sort(rng.uniform(0.05, 0.95, size=2))
    db = {
        "mode": "db",
        "children": [{"range": [0.0, cuts[0]]}, {"range": [cuts[0], cuts[1]]}, {"range": [cuts[1], 1.0]}],
    }
    x = float(np.round(rng.uniform(0.1, 0.9), 3))
    tiles = {
        "mode": "2d",
        "children": [{"viewport": [0.0, 0.0, x, 1.0]}, {"viewport": [x, 0.0, 1.0 - x, 1.0]}],
    }
    return {"db": db, "2d": tiles}


@pytest.mark.parametrize(
    "mode, strategy", [pytest.param(m, s, id=f"{m}-{s}") for m in ("db", "2d") for s in COMPOSITING]
)
def test_random_splits_match_reference(mode, strategy, model, camera, gl, engine_shelf):
    from parrender.decomp.compound import compile_plan

    # one engine per mode, switched to each strategy: the first seed's split is the config it starts
    # with, the second seed's (compiled from its own config) is moved in before the next frame
    configs = [parse_config({"compound": random_splits(seed)[mode]}) for seed in (1, 2)]
    engine = engine_shelf.get(("random", mode), lambda: Engine(configs[0], model, size=SIZE), strategy)
    first = engine.plan
    second = compile_plan(configs[1], SIZE)
    assert second.shares != first.shares
    images = [engine.render(camera), engine.render_with_shares(camera, second.shares)]
    settings = engine.settings
    assert engine.restarts == 0
    for plan, image in zip((first, first.with_shares(second.shares)), images):
        reference = render_reference(plan, model.tree, camera, settings, ctx=gl)
        assert_icet_rule(image, reference, exact=mode == "2d")


@pytest.mark.parametrize("strategy", COMPOSITING)
def test_db_split_moves_between_frames_without_restarting(strategy, model, camera, gl, engine_shelf):
    config = load_config(shipped_config_dir() / "db-2.toml")
    # each worker starts with its range's leaves only (the default uploads the whole tree); one
    # engine, switched to each strategy (the first strategy's frames make the uploads)
    engine = engine_shelf.get(
        ("db-2", "range"), lambda: Engine(config, model, size=SIZE, settings=RANGE_UPLOAD), strategy
    )
    plan, settings = engine.plan, engine.settings
    first, second = plan.shares
    start = [tuple(info["leaf_range"]) for info in engine.worker_info]
    pids = [info["pid"] for info in engine.worker_info]
    images, triangles = {}, {}
    for cut in (0.5, 0.3, 0.7, 0.5):
        moved = [
            dataclasses.replace(first, db_range=(0.0, cut)),
            dataclasses.replace(second, db_range=(cut, 1.0)),
        ]
        images[cut] = engine.render_with_shares(camera, moved)
        triangles[cut] = [w.triangles for w in engine.last_timings.workers]
    with pytest.raises(ValueError, match="partition"):  # a gap in the ranges: refused, the engine runs on
        engine.render_with_shares(camera, [dataclasses.replace(second, db_range=(0.6, 1.0)), second][::-1])
    again = engine.render(camera)
    assert engine.restarts == 0 and [info["pid"] for info in engine.worker_info] == pids
    # at 0.3 worker 1 draws leaves below 0.5 it did not upload at start, at 0.7 worker 0 those above
    tree = model.tree
    assert start[0][1] < tree.leaf_count * 0.6 and start[1][0] > tree.leaf_count * 0.4
    assert triangles[0.3][0] < triangles[0.5][0] < triangles[0.7][0]
    assert triangles[0.3][1] > triangles[0.5][1] > triangles[0.7][1]
    reference = render_reference(plan, tree, camera, settings, ctx=gl)
    for image in images.values():
        assert_icet_rule(image, reference)
    assert np.array_equal(again, images[0.5])


@pytest.mark.parametrize("strategy", COMPOSITING)
def test_2d_tile_edge_moves_between_frames(strategy, model, camera, gl, engine_shelf):
    config = load_config(shipped_config_dir() / "2d-2.toml")
    width, height = SIZE
    engine = engine_shelf.get("2d-2", lambda: Engine(config, model, size=SIZE), strategy)
    plan, settings = engine.plan, engine.settings
    left, right = plan.shares
    assert left.viewport == (0, 0, width // 2, height)
    images = []
    for edge in (29, 71, 1):
        moved = [
            dataclasses.replace(left, viewport=(0, 0, edge, height)),
            dataclasses.replace(right, viewport=(edge, 0, width - edge, height)),
        ]
        images.append(engine.render_with_shares(camera, moved))
        assert engine.last_timings.workers[1].roi_pixels > 0
    with pytest.raises(ValueError, match="copies pixels"):  # overlapping tiles have no depth to compose by
        engine.render_with_shares(camera, [dataclasses.replace(left, viewport=(0, 0, 60, height)), right])
    engine.render(camera)
    reference = render_reference(plan, model.tree, camera, settings, ctx=gl)
    for image in images:
        np.testing.assert_array_equal(image, reference)  # 2D tiles are exact wherever the edge lies


@pytest.fixture(scope="module")
def db4_range_upload(model):
    """A started db-4 engine whose workers upload their own ranges, for the tests that only look at it."""
    with Engine(
        load_config(shipped_config_dir() / "db-4.toml"), model, size=SIZE, settings=RANGE_UPLOAD
    ) as engine:
        yield engine


def test_db_workers_upload_only_their_share(model, db4_range_upload):
    uploaded = [info["uploaded_triangles"] for info in db4_range_upload.worker_info]
    leaf_ranges = [tuple(info["leaf_range"]) for info in db4_range_upload.worker_info]
    tree = model.tree
    assert sum(uploaded) == tree.triangle_count
    assert all(0 < u < tree.triangle_count for u in uploaded)
    assert leaf_ranges[0][0] == 0 and leaf_ranges[-1][1] == tree.leaf_count
    assert all(a[1] == b[0] for a, b in itertools.pairwise(leaf_ranges))


def test_2d_has_no_depth_and_db_has_depth(model):
    from parrender.decomp.compound import compile_plan
    from parrender.parallel.shm import BufferLayout

    two_d = BufferLayout.for_plan(compile_plan(load_config(shipped_config_dir() / "2d-4.toml"), SIZE))
    db = BufferLayout.for_plan(compile_plan(load_config(shipped_config_dir() / "db-2.toml"), SIZE))
    # slots hold a whole eye image, so shares may grow between frames
    assert two_d.depth_slots == 0 and two_d.slot_pixels == SIZE[0] * SIZE[1]
    assert db.depth_slots == 2 and db.slot_pixels == SIZE[0] * SIZE[1]


def test_more_workers_than_leaves(tmp_path, camera, gl):
    from parrender.mesh.model import load_model

    tiny = load_model("synth:sphere:200")
    config = parse_config({"compound": {"mode": "db", "workers": tiny.tree.leaf_count + 3}})
    with Engine(config, tiny, size=(32, 24), settings=RANGE_UPLOAD) as engine:
        image = engine.render(camera)
        uploaded = [info["uploaded_triangles"] for info in engine.worker_info]
        plan, settings = engine.plan, engine.settings
    assert uploaded.count(0) >= 3
    assert_icet_rule(image, render_reference(plan, tiny.tree, camera, settings, ctx=gl))


def test_sync_cost_is_measured(db4_range_upload):
    times = db4_range_upload.ping(50)
    assert len(times) == 50 and all(t > 0 for t in times)


def test_close_leaves_nothing_behind(model, camera):
    engine = Engine(load_config(shipped_config_dir() / "db-2.toml"), model, size=SIZE).start()
    processes = list(engine.processes)
    name = engine.memory.name
    assert segment_alive(name)
    engine.render(camera)
    engine.close()
    engine.close()  # idempotent
    assert all(p._closed or not p.is_alive() for p in processes)
    assert not segment_alive(name)


def test_exception_in_with_block_cleans_up(model, camera):
    with pytest.raises(RuntimeError, match="boom"):
        with Engine(load_config(shipped_config_dir() / "2d-2.toml"), model, size=SIZE) as engine:
            pids = [info["pid"] for info in engine.worker_info]
            name = engine.memory.name
            raise RuntimeError("boom")
    assert not any(process_alive(pid) for pid in pids)
    assert not segment_alive(name)


def test_killed_worker_is_reported_and_cleaned_up(model, camera):
    with Engine(load_config(shipped_config_dir() / "db-2.toml"), model, size=SIZE) as engine:
        name = engine.memory.name
        engine.render(camera)
        victim = engine.worker_info[1]["pid"]
        pids = [info["pid"] for info in engine.worker_info]
        os.kill(victim, signal.SIGKILL)
        t0 = time.monotonic()
        with pytest.raises(WorkerError) as err:
            engine.render(camera)
        assert time.monotonic() - t0 < 2.0
        assert "worker 1" in str(err.value)
        assert err.value.worker == 1
    assert not any(process_alive(pid) for pid in pids)
    assert not segment_alive(name)


def test_llvmpipe_threads_per_worker_never_zero():
    from parrender.parallel.engine import lp_threads_per_worker

    assert lp_threads_per_worker(1, cores=2) == 2
    assert lp_threads_per_worker(2, cores=2) == 1
    assert lp_threads_per_worker(8, cores=2) == 1  # 0 would drop llvmpipe's threaded path
    assert lp_threads_per_worker(2, cores=16) == 8


def test_a_plan_that_does_not_fit_in_memory_is_refused_before_starting(model, monkeypatch):
    import parrender.config as config_module
    from parrender.config import resolve_config
    from parrender.parallel.engine import Engine, EngineError

    monkeypatch.setattr(config_module, "available_memory_bytes", lambda: 1 << 30)  # a 1 GiB machine
    with pytest.raises(
        EngineError, match=r"^2 workers at 8192x8192 need about .* GiB .* 1\.0 GiB available$"
    ):
        Engine(resolve_config("db-2"), model, size=(8192, 8192))
    Engine(resolve_config("db-2"), model, size=(64, 48)).close()  # a small frame still fits


def recording_transport():
    """A local transport that records the type of every message it sends and receives, by worker."""
    from parrender.parallel.transport.local import LocalTransport

    class Recording(LocalTransport):
        def __init__(self):
            super().__init__()
            self.sent, self.received = [], []

        def send(self, index, message):
            self.sent.append((index, type(message).__name__))
            super().send(index, message)

        def wait(self, indices, timeout):
            events = super().wait(indices, timeout)
            self.received += [(e.index, type(getattr(e, "message", e)).__name__) for e in events]
            return events

    return Recording()


@pytest.mark.parametrize("strategy", COMPOSITING)
def test_the_engine_runs_on_the_transport_it_is_given(strategy, model, camera, gl):
    # a second transport (MPI later) plugs in without touching the engine: everything the engine
    # and its supervisor say to workers and hear back goes through the Transport interface
    transport = recording_transport()
    config = with_strategy(load_config(shipped_config_dir() / "db-2.toml"), strategy)
    with Engine(config, model, size=SIZE, transport=transport) as engine:
        assert engine.transport is transport
        images = [engine.render(camera) for _ in range(3)]
        plan = engine.plan
    reference = render_reference(plan, model.tree, camera, engine.settings, ctx=gl)
    for image in images:
        assert_icet_rule(image, reference)
    draws = [s for s in transport.sent if s[1] == "Draw"]
    assert sorted(draws) == sorted([(i, "Draw") for i in range(2)] * 3)
    assert sum(r[1] == "Drawn" for r in transport.received) == 6
    assert sum(r[1] == "Ready" for r in transport.received) == 2


def fresh_frames(config, model, camera, frames: int = 1) -> dict[str, list[np.ndarray]]:
    """Per strategy, the first ``frames`` frames of a fresh engine (or pipeline) started with it."""
    from parrender.parallel.pipeline import open_engine

    fresh = {}
    for strategy in COMPOSITING:
        with open_engine(with_strategy(config, strategy), model, size=SIZE) as engine:
            fresh[strategy] = [engine.render(camera) for _ in range(frames)]
    return fresh


def test_switching_strategy_between_frames_gives_a_fresh_engines_frames(model, camera):
    from parrender.errors import ConfigError
    from parrender.parallel.engine import EngineError

    config = load_config(shipped_config_dir() / "db-2.toml")  # depth-composited
    fresh = fresh_frames(config, model, camera)
    transport = recording_transport()
    with Engine(config, model, size=SIZE, transport=transport) as engine:
        pids = [info["pid"] for info in engine.worker_info]
        workers = engine.plan.worker_count
        # every strategy after every other one, and after itself
        for strategy in [*COMPOSITING, *reversed(COMPOSITING), COMPOSITING[0]]:
            engine.use_strategy(strategy)
            sent = len(transport.sent)
            image = engine.render(camera)
            np.testing.assert_array_equal(image, fresh[strategy][0], err_msg=f"switched to {strategy}")
            rounds = sum(kind == "Composite" for _, kind in transport.sent[sent:])
            # the switch took: direct send gives every worker its band to composite, serial none
            assert rounds == (workers if strategy == "direct-send" else 0), (strategy, rounds)
        with pytest.raises(ConfigError, match="must be one of 'serial', 'direct-send', got 'binary-swap'"):
            engine.use_strategy("binary-swap")
        engine.submit(camera)
        with pytest.raises(EngineError, match="in flight"):
            engine.use_strategy(COMPOSITING[1])
        engine.collect()
        assert engine.strategy.name == COMPOSITING[0]  # the refusals kept it
        assert engine.restarts == 0 and [info["pid"] for info in engine.worker_info] == pids


def test_a_pipeline_switches_every_phase_between_frames(model, camera):
    from parrender.errors import ConfigError
    from parrender.parallel.engine import EngineError
    from parrender.parallel.pipeline import open_engine

    config = load_config(shipped_config_dir() / "dplex-2.toml")
    fresh = fresh_frames(config, model, camera, frames=2)  # a frame of each phase
    with open_engine(config, model, size=SIZE) as pipeline:
        for strategy in [*COMPOSITING, *reversed(COMPOSITING)]:
            pipeline.use_strategy(strategy)
            assert [e.strategy.name for e in pipeline.engines] == [strategy] * len(pipeline.engines)
            for phase, expected in enumerate(fresh[strategy]):
                np.testing.assert_array_equal(
                    pipeline.render(camera), expected, err_msg=f"{strategy} {phase}"
                )
        with pytest.raises(ConfigError, match="got 'binary-swap'"):
            pipeline.use_strategy("binary-swap")
        assert [e.strategy.name for e in pipeline.engines] == [COMPOSITING[0]] * len(pipeline.engines)
        pipeline.submit(camera)
        with pytest.raises(EngineError, match="in flight"):
            pipeline.use_strategy(COMPOSITING[1])
        pipeline.collect()
        assert pipeline.restarts == 0
