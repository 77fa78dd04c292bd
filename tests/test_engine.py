"""The multiprocess engine against the single-context reference, plus process and memory hygiene."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from parrender.config import load_config, parse_config, shipped_config_dir
from parrender.parallel.engine import Engine, WorkerError, image_difference, render_reference
from procs import process_alive

SIZE = (96, 64)
SHIPPED = sorted(shipped_config_dir().glob("*.toml"))


def egl_or_skip():
    from parrender.render.context import ContextError, create_context

    try:
        ctx = create_context()
    except ContextError as exc:
        pytest.skip(f"no EGL: {exc}")
    return ctx


@pytest.fixture(scope="module")
def gl():
    return egl_or_skip()


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from parrender.mesh.model import load_model
    from parrender.mesh.tree import BuildParams

    os.environ["PARRENDER_CACHE_DIR"] = str(tmp_path_factory.mktemp("cache"))
    # Small leaves so that DB splits have many leaves to share.
    return load_model("synth:torus_knot:30000", BuildParams(max_leaf_triangles=1000))


@pytest.fixture(scope="module")
def camera():
    from parrender.render.camera import spin_camera

    return spin_camera(25)


def segment_alive(label: str) -> bool:
    from parrender.parallel.shm import segment_holders

    return bool(segment_holders(label))


def assert_icet_rule(image, reference, exact=False):
    diff = image_difference(image, reference)
    if exact:
        assert diff["max_diff"] == 0, diff
    else:
        assert diff["bad_fraction"] < 0.001, diff


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_config_matches_reference(path, model, camera, gl):
    from parrender.render.renderer import RenderSettings

    config = load_config(path)
    settings = RenderSettings()
    with Engine(config, model, size=SIZE, settings=settings) as engine:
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


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_splits_match_reference(seed, model, camera, gl):
    rng = np.random.default_rng(seed)
    cuts = np.sort(rng.uniform(0.05, 0.95, size=2))
    db = {"mode": "db", "children": [{"range": [0.0, cuts[0]]}, {"range": [cuts[0], cuts[1]]}, {"range": [cuts[1], 1.0]}]}
    x = float(np.round(rng.uniform(0.1, 0.9), 3))
    tiles = {"mode": "2d", "children": [{"viewport": [0.0, 0.0, x, 1.0]}, {"viewport": [x, 0.0, 1.0 - x, 1.0]}]}
    for doc in ({"compound": db}, {"compound": tiles}):
        config = parse_config({**doc, "engine": {"compositing": ["serial", "direct-send"][seed % 2]}})
        with Engine(config, model, size=SIZE) as engine:
            image = engine.render(camera)
            settings = engine.settings
            plan = engine.plan
        reference = render_reference(plan, model.tree, camera, settings, ctx=gl)
        assert_icet_rule(image, reference, exact=doc is not None and doc["compound"]["mode"] == "2d")


def test_db_workers_upload_only_their_share(model, gl):
    config = load_config(shipped_config_dir() / "db-4.toml")
    with Engine(config, model, size=SIZE) as engine:
        uploaded = [info["uploaded_triangles"] for info in engine.worker_info]
        leaf_ranges = [tuple(info["leaf_range"]) for info in engine.worker_info]
    tree = model.tree
    assert sum(uploaded) == tree.triangle_count
    assert all(0 < u < tree.triangle_count for u in uploaded)
    assert leaf_ranges[0][0] == 0 and leaf_ranges[-1][1] == tree.leaf_count
    assert all(a[1] == b[0] for a, b in zip(leaf_ranges, leaf_ranges[1:]))


def test_2d_has_no_depth_and_db_has_depth(model):
    from parrender.decomp.compound import compile_plan
    from parrender.parallel.shm import BufferLayout

    two_d = BufferLayout.for_plan(compile_plan(load_config(shipped_config_dir() / "2d-4.toml"), SIZE))
    db = BufferLayout.for_plan(compile_plan(load_config(shipped_config_dir() / "db-2.toml"), SIZE))
    assert two_d.depth_slots == 0 and two_d.slot_pixels == SIZE[0] * SIZE[1] // 4
    assert db.depth_slots == 2 and db.slot_pixels == SIZE[0] * SIZE[1]


def test_more_workers_than_leaves(tmp_path, camera, gl):
    from parrender.mesh.model import load_model

    tiny = load_model("synth:sphere:200")
    config = parse_config({"compound": {"mode": "db", "workers": tiny.tree.leaf_count + 3}})
    with Engine(config, tiny, size=(32, 24)) as engine:
        image = engine.render(camera)
        uploaded = [info["uploaded_triangles"] for info in engine.worker_info]
        plan, settings = engine.plan, engine.settings
    assert uploaded.count(0) >= 3
    assert_icet_rule(image, render_reference(plan, tiny.tree, camera, settings, ctx=gl))


def test_sync_cost_is_measured(model):
    config = load_config(shipped_config_dir() / "db-4.toml")
    with Engine(config, model, size=SIZE) as engine:
        times = engine.ping(50)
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
    with pytest.raises(EngineError, match=r"^2 workers at 8192x8192 need about .* GiB .* 1\.0 GiB available$"):
        Engine(resolve_config("db-2"), model, size=(8192, 8192))
    Engine(resolve_config("db-2"), model, size=(64, 48)).close()  # a small frame still fits
