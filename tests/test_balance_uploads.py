"""DB leaf uploads: the policy a worker starts with, re-uploads under a memory budget, their figures
in the frame stats, the bench summary and the text report."""

from __future__ import annotations

import dataclasses
import json

import pytest

from parrender.measure.bench_text import format_report
from parrender.measure.benchmark import BenchResult, upload_summary
from parrender.measure.summary import FrameRecord
from parrender.mesh.tree import BuildParams
from parrender.parallel.stats import TaskFrameStats
from parrender.parallel.worker import initial_leaves
from parrender.render.renderer import RenderSettings, upload_bytes

MODEL = "synth:asteroid:6000"
PARAMS = BuildParams(max_leaf_triangles=200)


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from conftest import cached_model

    return cached_model(tmp_path_factory, MODEL, PARAMS)


def test_start_up_upload_follows_the_policy_and_the_budget(model):
    tree = model.tree
    assert tree.leaf_count >= 8
    half = (0.0, 0.5)
    own = tree.leaf_block(half)
    assert initial_leaves(tree, half, RenderSettings()) == (0, tree.leaf_count)  # the default: the whole tree
    assert initial_leaves(tree, half, RenderSettings(leaf_upload="range")) == own
    whole_mb = upload_bytes(tree, RenderSettings(), 0, tree.leaf_count) / 2**20
    # a budget the whole tree does not fit keeps the worker to its own leaves
    assert initial_leaves(tree, half, RenderSettings(leaf_budget_mb=whole_mb * 0.9)) == own
    assert initial_leaves(tree, half, RenderSettings(leaf_budget_mb=whole_mb * 1.1)) == (0, tree.leaf_count)


@pytest.mark.parametrize(
    "settings",
    [
        RenderSettings(),
        RenderSettings(position_format="unorm16", normal_format="oct8"),
        RenderSettings(shading="flat", normal_format="oct16"),
    ],
)
def test_upload_bytes_is_what_the_renderer_allocates(ctx, model, settings):
    from parrender.render.renderer import Renderer

    tree = model.tree
    for first, end in ((0, tree.leaf_count), (2, 5), (3, 3)):
        renderer = Renderer(ctx, tree, settings, leaf_range=(first, end))
        try:
            assert (
                renderer.bytes_for(first, end)
                == renderer.gpu_bytes
                == upload_bytes(tree, settings, first, end)
            )
        finally:
            renderer.release()


def worker_state(ctx, model, settings, db_range):
    """A worker's ``_State`` started on ``db_range``'s upload (no process, no frame buffers)."""
    from parrender.parallel.worker import WorkerSpec, _State
    from parrender.render.renderer import Renderer

    spec = WorkerSpec(
        index=0,
        task=None,
        depth_slot=-1,
        cache_path=str(model.cache_path),
        cache_file_id=None,
        layout=None,
        settings=settings,
        lp_num_threads=1,
    )
    held = initial_leaves(model.tree, db_range, settings)
    return _State(spec, None, model.tree, Renderer(ctx, model.tree, settings, leaf_range=held), ctx, {})


def test_a_growing_range_re_uploads_the_union_once(ctx, model):
    tree = model.tree
    state = worker_state(ctx, model, RenderSettings(leaf_upload="range"), (0.0, 0.25))
    first = state.renderer.leaf_range
    assert state.take_upload() == (0.0, 0, 0)
    state.renderer_for((0.5, 0.75))  # beyond what it holds: the union of both
    assert state.renderer.leaf_range == (first[0], tree.leaf_block((0.5, 0.75))[1])
    seconds, size, resident = state.take_upload()
    assert seconds > 0 and size == state.renderer.gpu_bytes and resident > 0
    state.renderer_for((0.1, 0.6))  # inside the union: nothing to upload
    assert state.take_upload() == (0.0, 0, 0)


def test_over_the_budget_a_worker_holds_only_its_range(ctx, model):
    tree = model.tree
    quarter = upload_bytes(tree, RenderSettings(), *tree.leaf_block((0.0, 0.3))) / 2**20
    state = worker_state(ctx, model, RenderSettings(leaf_upload="range", leaf_budget_mb=quarter), (0.0, 0.25))
    state.renderer_for((0.5, 0.75))  # the union would exceed the budget: page the new range in alone
    assert state.renderer.leaf_range == tree.leaf_block((0.5, 0.75))
    assert state.renderer.gpu_bytes <= quarter * 2**20
    state.renderer_for((0.0, 0.25))  # and back: another upload, never over the budget
    assert state.renderer.leaf_range == tree.leaf_block((0.0, 0.25))
    assert state.take_upload()[1] == state.renderer.gpu_bytes
    state.renderer.release()


def fake_result(with_upload: bool, scales=(1.0, 1.0)) -> BenchResult:
    from parrender.parallel.engine import FrameTimings

    frames = []
    for i, scale in enumerate(scales):
        workers = [TaskFrameStats(busy=0.01, draw=0.01, triangles=5), TaskFrameStats(busy=0.012, draw=0.012)]
        if with_upload and i == 1:
            workers[1] = dataclasses.replace(
                workers[1], upload=0.004, upload_bytes=3 * 2**20, resident_bytes=200 * 2**20
            )
        frames.append(FrameRecord(i, 0.02, FrameTimings(i + 1, total=0.02, workers=workers, scale=scale)))
    info = [
        {
            "leaf_range": (0, 4),
            "gpu_bytes": 2**20,
            "resident_bytes": 150 * 2**20,
            "startup": {"upload_s": 0.002},
        },
        {
            "leaf_range": (4, 8),
            "gpu_bytes": 2**20,
            "resident_bytes": 150 * 2**20,
            "startup": {"upload_s": 0.003},
        },
    ]
    balance = {"mode": "load", "frozen": False}
    if len(set(scales)) > 1:
        balance["target_fps"] = 30.0
    config = {
        "name": "db-2",
        "mode": "db",
        "workers": 2,
        "compositing": "serial",
        "balance": balance,
        "tasks": [
            {"index": i, "eye": "mono", "viewport": [0, 0, 8, 8], "db_range": [i / 2, (i + 1) / 2]}
            for i in range(2)
        ],
    }
    return BenchResult(
        config=config,
        model={"name": "m", "triangles": 10, "leaves": 8, "load_s": 0.1},
        settings={"shading": "phong"},
        size=(8, 8),
        frames_requested=len(scales),
        warmup=0,
        camera="spin",
        engine=True,
        frames=frames,
        worker_info=info,
        complete=True,
    )


def test_re_uploads_reach_the_summary_the_json_and_the_text():
    result = fake_result(True)
    uploads = upload_summary(result.frames, result.worker_info)
    assert [u["reuploads"] for u in uploads] == [0, 1]
    assert uploads[1]["reupload_s"] == pytest.approx(0.004) and uploads[1]["reupload_bytes"] == 3 * 2**20
    assert uploads[1]["resident_bytes_max"] == 200 * 2**20 and uploads[0]["resident_bytes_max"] == 150 * 2**20
    assert uploads[1]["gpu_bytes_last"] == 3 * 2**20 and uploads[0]["gpu_bytes_last"] == 2**20
    doc = json.loads(json.dumps(result.to_json([])))
    assert doc["summary"]["uploads"][1]["reuploads"] == 1
    assert doc["frames"][1]["workers"][1]["upload_bytes"] == 3 * 2**20
    text = format_report(result)
    assert "re-uploads" in text
    row = next(line for line in text.splitlines() if line.startswith("1 ") and "[4, 8)" in line)
    assert row.split()[-4:] == ["1", "4.0", "3.0", "200"]
    assert "resolution scale" not in text  # full size, no DFR


def test_text_report_prints_the_dfr_scale():
    text = format_report(fake_result(False, scales=(0.5, 0.75, 0.6)))
    line = next(line for line in text.splitlines() if line.startswith("resolution scale"))
    assert "0.600" in line and "30 FPS" in line and "min 0.500" in line and "max 0.750" in line


def test_the_default_budget_is_a_share_of_the_available_memory(model, monkeypatch):
    import parrender.config
    from parrender.parallel.worker import AUTO_BUDGET_FRACTION, budget_bytes

    tree = model.tree
    whole = upload_bytes(tree, RenderSettings(), 0, tree.leaf_count)
    monkeypatch.setattr(parrender.config, "available_memory_bytes", lambda: whole * AUTO_BUDGET_FRACTION * 2)
    assert budget_bytes(RenderSettings()) == 2 * whole
    assert initial_leaves(tree, (0.0, 0.5), RenderSettings()) == (0, tree.leaf_count)
    # a machine with little memory left: the whole tree would take more than its share of it
    monkeypatch.setattr(parrender.config, "available_memory_bytes", lambda: whole * AUTO_BUDGET_FRACTION // 2)
    assert initial_leaves(tree, (0.0, 0.5), RenderSettings()) == tree.leaf_block((0.0, 0.5))
    assert budget_bytes(RenderSettings(leaf_budget_mb=3.0)) == 3 * 2**20
