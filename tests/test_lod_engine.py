"""The detail cut through the engine: every shipped config x compositing strategy at ``lod_error > 0``
against the single-context reference with the same setting (tests/test_engine.py's rule: exact
where no depth is composited, IceT's rule where it is), and a DB worker's uploads under the cut."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import cached_model, egl_or_skip

from parrender.config import COMPOSITING, load_config, shipped_config_dir
from parrender.measure.quality import image_error
from parrender.parallel.engine import render_reference
from parrender.render.renderer import RenderSettings

SIZE = (96, 64)
SHIPPED = sorted(shipped_config_dir().glob("*.toml"))
LOD = RenderSettings(lod_error=1.0)


@pytest.fixture(scope="module")
def gl():
    return egl_or_skip()


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from parrender.mesh.tree import BuildParams

    # small leaves: DB splits have many leaves, and coarse nodes that span several workers' ranges
    return cached_model(tmp_path_factory, "synth:torus_knot:30000", BuildParams(max_leaf_triangles=1000))


@pytest.fixture(scope="module")
def camera():
    from parrender.render.camera import spin_camera

    return spin_camera(25)


def test_the_cut_coarsens_this_view(model, camera, gl):
    from parrender.render.single import render_frame

    frame = render_frame(model.tree, camera, SIZE, LOD, ctx=gl)
    assert frame.result.cull.lod_count > 0
    assert frame.result.triangle_count < model.tree.triangle_count // 2


@pytest.mark.parametrize(
    "path, strategy", [pytest.param(p, s, id=f"{p.stem}-{s}") for p in SHIPPED for s in COMPOSITING]
)
def test_shipped_config_with_lod_matches_reference(path, strategy, model, camera, gl, engine_shelf):
    from parrender.parallel.pipeline import open_engine

    config = load_config(path)
    # one engine per config, switched to each strategy (tests/test_engine.py pins a switched engine's
    # frames to a fresh engine's)
    engine = engine_shelf.get(path, lambda: open_engine(config, model, size=SIZE, settings=LOD), strategy)
    image = engine.render(camera)
    plan = engine.plan
    settings = engine.settings
    assert settings.lod_error == LOD.lod_error
    reference = render_reference(plan, model.tree, camera, settings, eye_base=config.eye_base, ctx=gl)
    diff = image_error(image, reference)
    if any(t.needs_depth for t in plan.tasks):
        assert diff.passes_icet_rule, diff
    else:
        assert diff.max_diff == 0, diff
    assert image[..., :3].max() > 0


def test_db_workers_upload_their_share_of_the_coarse_nodes(model, gl):
    from parrender.mesh.lod import node_block
    from parrender.parallel.engine import Engine

    config = load_config(shipped_config_dir() / "db-2.toml")
    settings = dataclasses.replace(LOD, leaf_upload="range")
    with Engine(config, model, size=SIZE, settings=settings) as engine:
        infos = engine.worker_info
    tree = model.tree
    total_coarse = int((np.asarray(tree.node_lod_index_count) > 0).sum())
    held = 0
    for info in infos:
        first, end = info["leaf_range"]
        assert end - first < tree.leaf_count
        n0, n1 = node_block(tree, first, end)
        coarse = np.asarray(tree.node_lod_index_count[n0:n1], np.int64)
        leaf_tris = int(np.asarray(tree.leaf_index_count[first:end], np.int64).sum()) // 3
        assert info["uploaded_triangles"] == leaf_tris + int(coarse.sum()) // 3
        held += int((coarse > 0).sum())
    assert held == total_coarse  # every coarse node held by exactly one worker
