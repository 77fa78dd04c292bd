"""The detail cut made visible: per-level counts (renderer, engine, bench text and JSON), the
level-coloured picture (``--demo-colors levels``) and the compare report's detail table."""

from __future__ import annotations

import collections
import dataclasses
import json

import numpy as np
import pytest
from conftest import cached_model

from parrender.config import load_config, shipped_config_dir
from parrender.mesh.tree import node_depths
from parrender.render.camera import frame_matrices
from parrender.render.culling import LodCut, cull, screen_roi_arrays
from parrender.render.levels import LEVEL_PALETTE
from parrender.render.renderer import RenderSettings

SIZE = (96, 64)
LOD = RenderSettings(lod_error=1.0)
LEVELS = dataclasses.replace(LOD, color_mode="levels")


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from parrender.mesh.tree import BuildParams

    # tests/test_lod_engine.py's model: small leaves, so the cut holds coarse nodes across DB ranges
    return cached_model(tmp_path_factory, "synth:torus_knot:30000", BuildParams(max_leaf_triangles=1000))


@pytest.fixture(scope="module")
def camera():
    from parrender.render.camera import Camera

    # close up: at 1 px the cut stops at depths 3 and 4 and reaches the leaves (depth 5) nearby
    return Camera.orbit(40, 20, 1.2)


def _walk_depths(tree) -> np.ndarray:
    """Every node's depth by walking down from the root (independent of ``node_depths``)."""
    depth = np.full(tree.node_count, -1)
    stack = [(0, 0)]
    while stack:
        node, d = stack.pop()
        depth[node] = d
        if tree.node_left[node] >= 0:
            stack += [(int(tree.node_left[node]), d + 1), (int(tree.node_right[node]), d + 1)]
    return depth


def _direct_cut(tree, camera, settings, size=SIZE) -> tuple[dict, dict]:
    """(nodes, triangles) per depth of the frame's cut, from the tree's arrays alone."""
    m = frame_matrices(camera, tree, *size)
    lod = LodCut.for_frame(settings.lod_error, m.view, m.full_projection, m.full_size)
    ids = cull(tree, m.view_proj, lod=lod if settings.lod_error > 0 else None).leaf_ids
    depth = _walk_depths(tree)
    nodes, triangles = collections.Counter(), collections.Counter()
    for item in ids.tolist():
        if item < tree.leaf_count:
            d, t = depth[tree.leaf_node[item]], tree.leaf_index_count[item] // 3
        else:
            d, t = depth[item - tree.leaf_count], tree.node_lod_index_count[item - tree.leaf_count] // 3
        nodes[int(d)] += 1
        triangles[int(d)] += int(t)
    return dict(nodes), dict(triangles)


def _as_dict(counts) -> dict:
    return {d: int(c) for d, c in enumerate(counts) if c}


def test_node_depths_are_the_walks(model):
    tree = model.tree
    np.testing.assert_array_equal(node_depths(tree.node_end), _walk_depths(tree))


@pytest.mark.parametrize("lod_error", [0.0, 1.0])
def test_level_counts_sum_to_the_draw_and_match_the_cut(model, camera, ctx, lod_error):
    from parrender.render.single import render_frame

    settings = dataclasses.replace(LOD, lod_error=lod_error)
    result = render_frame(model.tree, camera, SIZE, settings, ctx=ctx).result
    assert sum(result.level_triangles) == result.triangle_count
    assert sum(result.level_nodes) == result.leaf_count
    nodes, triangles = _direct_cut(model.tree, camera, settings)
    assert _as_dict(result.level_nodes) == nodes
    assert _as_dict(result.level_triangles) == triangles
    leaf_depth = int(_walk_depths(model.tree)[model.tree.leaf_node].min())
    coarse = [d for d in nodes if d < leaf_depth]
    assert bool(coarse) == (lod_error > 0)  # the cut shows above the leaves only when it is on


def test_db2_workers_draw_each_node_once(model, camera, ctx):
    from parrender.parallel.pipeline import open_engine
    from parrender.render.levels import sum_levels
    from parrender.render.single import render_frame

    single = render_frame(model.tree, camera, SIZE, LOD, ctx=ctx).result
    config = load_config(shipped_config_dir() / "db-2.toml")
    with open_engine(config, model, size=SIZE, settings=LOD) as engine:
        engine.render(camera)
        workers = [w for w in engine.last_timings.workers if w is not None]
    assert len(workers) == 2 and all(sum(w.level_nodes) > 0 for w in workers)
    assert sum_levels(w.level_nodes for w in workers) == single.level_nodes
    assert sum_levels(w.level_triangles for w in workers) == single.level_triangles
    assert sum(w.triangles for w in workers) == single.triangle_count


def _hue(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Degrees of hue, with the chroma: a colour scaled by shading and lifted by white highlights
    (``k c + s (1, 1, 1)``, k > 0) keeps its hue."""
    rgb = np.asarray(rgb, dtype=np.float64)
    x = rgb[..., 0] - (rgb[..., 1] + rgb[..., 2]) / 2.0
    y = np.sqrt(3.0) / 2.0 * (rgb[..., 1] - rgb[..., 2])
    return np.degrees(np.arctan2(y, x)), np.hypot(x, y)


def _classify(image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every clearly coloured pixel: its mask, the nearest level of the palette by hue, and the
    hue's distance to that level's colour."""
    palette_hue, _ = _hue(np.asarray(LEVEL_PALETTE) * 255.0)
    hue, chroma = _hue(image[..., :3])
    lit = chroma > 12.0
    gap = np.abs((hue[lit][:, None] - palette_hue[None, :] + 180.0) % 360.0 - 180.0)
    return lit, gap.argmin(axis=1), gap.min(axis=1)


def test_the_palette_hues_are_apart():
    hue, _ = _hue(np.asarray(LEVEL_PALETTE))
    gaps = np.abs((hue[:, None] - hue[None, :] + 180.0) % 360.0 - 180.0)
    assert gaps[~np.eye(len(hue), dtype=bool)].min() > 15.0
    steps = np.abs((np.diff(hue) + 180.0) % 360.0 - 180.0)
    assert steps.min() > 120.0  # a level and the next stand far apart


def test_the_level_coloured_frame_has_one_colour_per_level_where_the_cut_draws(model, camera, ctx):
    from parrender.render.single import render_frame

    tree = model.tree
    frame = render_frame(tree, camera, SIZE, LEVELS, ctx=ctx)
    result = frame.result
    lit, level, gap = _classify(frame.color)
    assert lit.sum() > 0.05 * lit.size  # the model shows
    assert gap.max() < 6.0, gap.max()  # every lit pixel carries exactly a palette colour
    drawn = {d for d, n in enumerate(result.level_nodes) if n}
    shown = set(np.unique(level).tolist())
    assert len(shown) >= 2 and shown <= drawn, (shown, drawn)
    # each pixel lies on a drawn item of its level: inside the screen box of one of them
    m = frame_matrices(camera, tree, *SIZE)
    ids = result.cull.leaf_ids
    depth = _walk_depths(tree)
    from parrender.render.culling import item_nodes

    nodes = item_nodes(tree.leaf_node, tree.node_count)
    covered = np.zeros((len(LEVEL_PALETTE), SIZE[1], SIZE[0]), dtype=bool)
    for item in ids.tolist():
        x, y, w, h = screen_roi_arrays(tree.node_lo, tree.node_hi, nodes, [item], m.view_proj, *SIZE)
        covered[depth[nodes[item]] % len(LEVEL_PALETTE), y : y + h, x : x + w] = True
    rows, cols = np.nonzero(lit)
    assert covered[level, rows, cols].all()
    # plain colours are untouched: the same frame in 'model' colours shows none of the palette
    plain = render_frame(tree, camera, SIZE, LOD, ctx=ctx)
    assert not _hue(plain.color[..., :3])[1].max() > 12.0
    np.testing.assert_array_equal(plain.depth, frame.depth)


def test_per_item_draws_and_the_engine_colour_the_same(model, camera, ctx):
    from parrender.measure.quality import image_error
    from parrender.parallel.pipeline import open_engine
    from parrender.render.single import render_frame

    multi = render_frame(model.tree, camera, SIZE, LEVELS, ctx=ctx).color
    per_item = render_frame(
        model.tree, camera, SIZE, dataclasses.replace(LEVELS, draw_mode="base_vertex"), ctx=ctx
    ).color
    np.testing.assert_array_equal(multi, per_item)
    with open_engine(load_config(shipped_config_dir() / "db-2.toml"), model, size=SIZE, settings=LEVELS) as e:
        engine = e.render(camera)
    assert image_error(engine, multi).passes_icet_rule


def test_render_prints_the_legend_and_refuses_a_bad_choice(capsys, tmp_path, ctx):
    from parrender.cli import main

    out = tmp_path / "levels.png"
    rc = main(["render", "synth:torus_knot:30000", "--leaf-triangles", "1000", "--size", "96x64",
               "--lod-error", "1", "--demo-colors", "levels", "-o", str(out)])  # fmt: skip
    text = capsys.readouterr().out
    assert rc == 0 and out.is_file()
    assert "levels       colour per tree depth" in text and "#" in text
    legend = [line for line in text.splitlines() if line.startswith("  depth ")]
    assert legend and "  total " in text
    with pytest.raises(SystemExit) as stop:
        main(["render", "--demo-colors", "rainbow", "-o", str(tmp_path / "x.png")])
    assert stop.value.code == 2
    assert "expected workers or levels" in capsys.readouterr().err


def _bench(model, camera, config_name: str, settings, engine: bool = True):
    from parrender.measure.benchmark import run_benchmark

    config = load_config(shipped_config_dir() / f"{config_name}.toml")
    return run_benchmark(model, config, SIZE, settings, 3, 1, lambda i: camera, "fixed", engine=engine)


def test_bench_json_and_text_carry_the_levels(model, camera, ctx):
    from parrender.measure.bench_text import format_report

    result = _bench(model, camera, "db-2", LOD)
    doc = json.loads(json.dumps(result.to_json([])))
    for frame, rec in zip(doc["frames"], result.frames):
        for stored, stats in zip(frame["workers"], rec.timings.workers):
            assert stored["level_nodes"] == list(stats.level_nodes)
            assert stored["level_triangles"] == list(stats.level_triangles)
            assert sum(stored["level_triangles"]) == stored["triangles"]
    levels = doc["summary"]["levels"]
    assert len(levels["workers"]) == 2
    assert levels["triangles_total"] == pytest.approx(
        np.median([sum(w["triangles"] for w in f["workers"]) for f in doc["frames"]])
    )
    text = format_report(result)
    assert "detail     lod_error 1 px" in text
    assert "worker 0" in text.split("detail")[1] and "total" in text.split("detail")[1]
    plain = _bench(model, camera, "single", RenderSettings(), engine=False)
    assert "detail     " not in format_report(plain)  # full detail: no table
    assert plain.to_json([])["summary"]["levels"]["workers"][0]["frames"] == 3


def test_a_file_without_levels_still_reads_as_a_baseline(model, camera, tmp_path, ctx):
    from parrender.measure.baseline import load_baseline
    from parrender.measure.bench_text import detail_lines

    doc = _bench(model, camera, "single", LOD, engine=False).to_json([])
    del doc["summary"]["levels"]
    for frame in doc["frames"]:
        for worker in frame["workers"]:
            del worker["level_nodes"], worker["level_triangles"]
    path = tmp_path / "old.json"
    path.write_text(json.dumps(doc))
    assert load_baseline(path)["frames"]
    assert detail_lines(1.0, None) == []


def test_the_compare_report_shows_the_cut(tmp_path, monkeypatch, egl):
    from PIL import Image

    from parrender.cli import main

    monkeypatch.setenv("PARRENDER_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "report"
    rc = main(["compare", "synth:torus_knot:30000", "--leaf-triangles", "1000", "-c", "db-2",
               "--size", "96x64", "--frames", "2", "--warmup", "1", "--rounds", "1", "--lod-error", "1",
               "-o", str(out)])  # fmt: skip
    assert rc == 0
    doc = json.loads((out / "results.json").read_text())
    runs = doc["models"][0]["runs"]
    assert [r["config"]["name"] for r in runs] == ["single", "db-2"]
    for run in runs:
        assert set(run["images"]) == {"frame", "demo", "levels", "diff"}
        picture = np.asarray(Image.open(out / run["images"]["levels"]).convert("RGB"))
        lit, level, gap = _classify(picture)
        assert lit.any() and gap.max() < 6.0
        assert set(level.tolist()) <= {d for d, n in enumerate(run["picture_levels"]["nodes"]) if n}
        assert run["summary"]["levels"]["nodes_total"] > 0
    assert runs[0]["picture_levels"] == runs[1]["picture_levels"]  # db-2 draws the single context's cut
    html = (out / "index.html").read_text()
    assert html.count("-levels.png") >= 4  # a picture per run, linked and shown
    assert "all: nodes / triangles" in html and 'class="swatch"' in html
    md = (out / "summary.md").read_text()
    assert "Detail cut:" in md and "db-2 (lod_error 1 px):" in md and "| total |" in md
