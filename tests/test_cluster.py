"""Cluster configs without MPI: node keys, which rank runs which task, a rank's part plan, the part's
composited depth, and the one-line errors (no mpi4py, ranks not started)."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from parrender.cluster.config import check_ranks, task_nodes
from parrender.cluster.part import part_plan, rank_part
from parrender.config import ConfigError, parse_config
from parrender.decomp.compound import compile_plan
from parrender.decomp.share import CompositeOp
from parrender.parallel.compositing.depth import composite_depth

REPO = Path(__file__).resolve().parents[1]


def config_of(compound: str, extra: str = ""):
    import tomllib

    return parse_config(tomllib.loads(f"name = 't'\n{extra}\n[compound]\n{compound}\n"), "t.toml")


def test_node_keys_are_inherited_and_the_root_defaults_to_rank_0():
    config = config_of(
        "mode = '2d'\n[[compound.children]]\nmode = 'db'\nnode = 2\nworkers = 2\n"
        "[[compound.children]]\nmode = 'db'\nchildren = [{}, { node = 1 }]\n"
    )
    nodes = task_nodes(config.compound)
    assert [n.rank for n in nodes] == [2, 2, 0, 1]
    assert [n.path for n in nodes] == [
        "compound.children[0].node",
        "compound.children[0].node",
        "compound",
        "compound.children[1].children[1].node",
    ]
    assert config.cluster is not None  # node keys alone make a cluster config


def test_a_config_without_nodes_or_cluster_table_is_not_a_cluster_config():
    assert config_of("mode = 'db'\nworkers = 2").cluster is None
    assert (
        config_of("mode = 'db'\nworkers = 2", "[cluster]\ncompositing = 'binary-swap'\nk = 4").cluster.k == 4
    )


def test_cluster_interlace_is_off_by_default_and_reaches_the_strategy_options():
    from parrender.cluster.compositing.registry import STRATEGIES
    from parrender.cluster.launch import strategy_options

    off = config_of("mode = 'db'\nchildren = [{ node = 0 }, { node = 1 }]")
    on = config_of("mode = 'db'\nworkers = 2", "[cluster]\ninterlace = true")
    assert off.cluster.interlace is False and on.cluster.interlace is True
    for name, strategy in STRATEGIES.items():
        assert strategy_options(strategy, off)["interlace"] is False, name
        assert strategy_options(strategy, on)["interlace"] is True, name


def test_bench_json_and_text_record_whether_interlacing_was_on():
    from types import SimpleNamespace

    from parrender.cluster.compositing.registry import STRATEGIES
    from parrender.cluster.launch import strategy_options
    from parrender.cluster.rank import ClusterRun
    from parrender.measure.cluster_bench import ClusterBenchResult, config_info, format_report

    lines = {}
    for flag in ("false", "true"):
        config = config_of(
            "mode = 'db'\nchildren = [{ node = 0 }, { node = 1 }]",
            f"[cluster]\ncompositing = 'binary-swap'\ninterlace = {flag}",
        )
        plan = compile_plan(config, (64, 32))
        setup = SimpleNamespace(
            plan=plan,
            comm=SimpleNamespace(size=2),
            strategy_name="binary-swap",
            ranks=(0, 1),
            options=strategy_options(STRATEGIES["binary-swap"], config),
        )
        info = config_info(config, setup)
        assert info["options"]["interlace"] is (flag == "true")
        result = ClusterBenchResult(
            config=info,
            model={},
            settings={},
            size=(64, 32),
            ranks=2,
            frames_requested=0,
            warmup=0,
            camera="",
            run=ClusterRun(),
        )
        lines[flag] = format_report(result).splitlines()[1]
    assert lines["false"].startswith("config t over 2 ranks (db), compositing binary-swap, depth")
    assert lines["true"].startswith("config t over 2 ranks (db), compositing binary-swap interlaced, depth")


@pytest.mark.parametrize(
    "compound, extra, message",
    [
        (
            "mode = 'db'\nchildren = [{ node = 'x' }, {}]",
            "",
            "t.toml: compound.children[0].node: must be an integer, got 'x'",
        ),
        (
            "mode = 'db'\nchildren = [{ node = -1 }, {}]",
            "",
            "compound.children[0].node: must be in [0, 65535], got -1",
        ),
        ("mode = 'db'\nnode = 1.5\nworkers = 2", "", "compound.node: must be an integer, got 1.5"),
        ("mode = 'db'\nworkers = 2", "[cluster]\nk = 1", "t.toml: cluster.k: must be in [2, 1024], got 1"),
        ("mode = 'db'\nworkers = 2", "[cluster]\nranks = 3", "t.toml: cluster.ranks: unknown key"),
        (
            "mode = 'db'\nworkers = 2",
            "[cluster]\ninterlace = 1",
            "t.toml: cluster.interlace: must be true or false, got 1",
        ),
        (
            "mode = 'db'\nworkers = 2",
            "[cluster]\ninterlace = 'yes'",
            "t.toml: cluster.interlace: must be true or false, got 'yes'",
        ),
        (
            "mode = 'db'\nworkers = 2",
            "[cluster]\nframe_timeout_s = 0",
            "cluster.frame_timeout_s: must be in [0.1, 3600.0]",
        ),
    ],
)
def test_bad_node_and_cluster_keys_name_the_file_and_key(compound, extra, message):
    with pytest.raises(ConfigError) as info:
        config_of(compound, extra)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_ranks_not_started_are_refused_naming_the_key_and_the_count():
    config = config_of("mode = 'db'\nchildren = [{ node = 0 }, { node = 1 }, { node = 3 }]")
    nodes = task_nodes(config.compound)
    check_ranks("t.toml", nodes, 4)
    with pytest.raises(ValueError) as info:
        check_ranks("t.toml", nodes, 2)
    assert str(info.value) == (
        "t.toml: compound.children[2].node: rank 3 does not exist: 2 ranks (0-1) started, "
        "and the config names 3 ranks (0, 1, 3): start it with mpiexec -n 4"
    )


def test_a_part_plan_keeps_the_rank_s_tasks_with_depth_and_covers_the_frame():
    config = config_of(
        "mode = '2d'\n[[compound.children]]\nmode = 'db'\nchildren = [{ node = 0 }, { node = 1 }]\n"
        "[[compound.children]]\nmode = 'db'\nnode = 1\nworkers = 2\n"
    )
    plan = compile_plan(config, (64, 32))
    ranks = tuple(n.rank for n in task_nodes(config.compound))
    part = rank_part(plan, ranks, 1)
    assert part.tasks == (1, 2, 3) and part.kind == "engine"
    assert [t.share for t in part.plan.tasks] == [plan.tasks[i].share for i in (1, 2, 3)]
    assert all(t.needs_depth for t in part.plan.tasks)
    assert [t.index for t in part.plan.tasks] == [0, 1, 2]
    # left tile: rank 1 holds one of two ranges (copied); right tile: both of its tasks (depth-min)
    by_rect = {r.rect: r for r in part.plan.regions}
    assert by_rect[(0, 0, 32, 32)].tasks == (0,) and by_rect[(0, 0, 32, 32)].op is CompositeOp.COPY
    assert by_rect[(32, 0, 32, 32)].tasks == (1, 2) and by_rect[(32, 0, 32, 32)].op is CompositeOp.DEPTH_MIN
    assert rank_part(plan, ranks, 0).kind == "task"
    empty = rank_part(plan, ranks, 2)
    assert empty.kind == "empty" and all(r.tasks == () for r in empty.plan.regions)
    assert part_plan(plan, tuple(range(4))).regions[0].rect == plan.regions[0].rect


def test_composited_depth_is_the_minimum_over_the_tasks_rois_and_far_elsewhere():
    layers = np.ones((2, 16), np.float32)
    layers[0, :4] = [0.5, 0.2, 0.9, 0.1]  # task 0: 2x2 ROI at (1, 1)
    layers[1, :6] = [0.3, 0.3, 0.3, 0.6, 0.6, 0.6]  # task 1: 3x2 ROI at (0, 1), second eye offset (0, 0)
    out = np.empty((4, 4), np.float32)
    composite_depth(out, layers, [0, 1], np.array([[1, 1, 2, 2], [0, 1, 3, 2]]), [(0, 0), (0, 0)])
    expected = np.ones((4, 4), np.float32)
    expected[1, 0:3] = [0.3, 0.3, 0.2]
    expected[2, 0:3] = [0.6, 0.6, 0.1]
    np.testing.assert_array_equal(out, expected)
    as16 = np.empty((4, 4), np.uint16)
    composite_depth(as16, np.full((1, 16), 65535, np.uint16), [0], np.array([[0, 0, 4, 4]]), [(0, 0)])
    assert (as16 == 65535).all()
    with pytest.raises(ValueError):
        composite_depth(out, layers, [0], np.array([[3, 3, 2, 2]]), [(0, 0)])


def run_cli(*args: str, front: Path | None = None) -> subprocess.CompletedProcess:
    """``parrender ARGS`` in a fresh process outside any MPI launcher (``front``: a folder put first on the path)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PMI_", "OMPI_", "PMIX_", "SLURM_"))}
    env["PYTHONPATH"] = os.pathsep.join(str(p) for p in (front, REPO, env.get("PYTHONPATH")) if p)
    return subprocess.run(
        [sys.executable, "-m", "parrender.cli", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_without_mpi4py_a_cluster_config_fails_in_one_line_saying_what_to_install(tmp_path):
    fake = tmp_path / "mpi4py"
    fake.mkdir()
    (fake / "__init__.py").write_text("raise ImportError('mpi4py is not installed')\n")
    result = run_cli(
        "bench", "synth:sphere:2000", "-c", "configs/cluster-db-4.toml", "--frames", "1", front=tmp_path
    )
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install 'parrender[mpi]'" in lines[0], result.stderr


def test_a_cluster_config_started_without_mpiexec_says_how_to_start_it():
    pytest.importorskip("mpi4py", reason="mpi4py is not installed (pip install 'parrender[mpi]')")
    result = run_cli("bench", "synth:sphere:2000", "-c", "configs/cluster-db-4.toml", "--frames", "1")
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert (
        "configs/cluster-db-4.toml: compound.children[1].node: rank 1 does not exist: 1 rank (0) started"
        in lines[0]
    )
    assert "mpiexec -n 4" in lines[0]


@pytest.mark.parametrize(
    "compound, path, mode",
    [
        ("mode = 'pixel'\nchildren = [{ node = 0 }, { node = 1 }]", "compound", "pixel"),
        (
            "mode = 'db'\nchildren = [{ node = 0 }, { node = 1, mode = 'subpixel', workers = 2 }]",
            "compound.children[1]",
            "subpixel",
        ),
    ],
)
def test_pixel_and_subpixel_compounds_are_refused_across_ranks(compound, path, mode):
    import re

    from parrender.cluster.launch import check_cluster_config

    with pytest.raises(
        ValueError, match=re.escape(f"t.toml: {path}.mode: a '{mode}' compound does not run across ranks")
    ):
        check_cluster_config(config_of(compound))


# -- the load equalizer between ranks (cluster.balance) -------------------------------------------
@pytest.mark.parametrize(
    "compound",
    [
        "mode = 'db'\nchildren = [{ node = 0 }, { node = 1 }]",
        "mode = '2d'\nchildren = [{ node = 0 }, { node = 1 }, { node = 2 }, { node = 3 }]",
        "mode = 'db'\nchildren = [{ node = 1 }, { node = 0 }, { node = 2 }]",
    ],
)
def test_a_flat_root_of_one_task_per_rank_may_balance_across_ranks(compound):
    from parrender.cluster.launch import check_cluster_config

    check_cluster_config(config_of(compound, "[balance]\nmode = 'load'"))
    check_cluster_config(config_of(compound + "\nbalance = { mode = 'load', damping = 0.3 }"))


@pytest.mark.parametrize(
    "compound, extra, message",
    [
        (
            "mode = 'db'\nchildren = [{ node = 0 }, { node = 0 }, { node = 1 }]",
            "[balance]\nmode = 'load'",
            "t.toml: compound.children[1].node: rank 0 also runs compound.children[0] (a local engine part",
        ),
        (
            "mode = 'db'\nchildren = [{ node = 0 }, { node = 1, mode = 'db', workers = 2 }]",
            "[balance]\nmode = 'load'",
            "t.toml: compound.children[1]: a nested compound is not balanced across ranks",
        ),
        (
            (
                "mode = '2d'\n[[compound.children]]\nmode = 'db'\nchildren = [{ node = 0 }, { node = 1 }]\n"
                "[[compound.children]]\nnode = 2\n"
            ),
            "[balance]\nmode = 'load'",
            "t.toml: compound.children[0]: a nested compound is not balanced across ranks",
        ),
        (
            "mode = 'db'\nchildren = [{ node = 0 }, { node = 1 }]",
            "[balance]\nmode = 'tiles'",
            "t.toml: balance.mode: the tile queue does not run across ranks",
        ),
    ],
)
def test_what_does_not_balance_across_ranks_is_one_line_saying_what_does(compound, extra, message):
    from parrender.cluster.balance import SUPPORTED
    from parrender.cluster.launch import check_cluster_config

    with pytest.raises(ValueError) as info:
        check_cluster_config(config_of(compound, extra))
    text = str(info.value)
    assert message in text and text.endswith(SUPPORTED) and "\n" not in text, text


def test_a_frame_command_carries_the_moved_shares_exactly():
    import json

    from parrender.cluster.control import Frame, _decode, _encode
    from parrender.decomp.share import Share
    from parrender.render.camera import spin_camera

    shares = (
        Share("mono", 0, (0, 0, 64, 32), (0.0, 0.1 + 0.2)),
        Share("mono", 0, (0, 0, 64, 32), (0.1 + 0.2, 1.0)),
    )
    for frame in (Frame(3, spin_camera(5), True, shares), Frame(4, spin_camera(6), False)):
        back = _decode(json.loads(json.dumps(_encode(frame))))
        assert back == frame


def test_the_shares_of_the_most_tasks_a_config_may_have_fit_one_frame_command():
    from parrender.cluster.control import MESSAGE_BYTES, Frame, _pack, _unpack
    from parrender.decomp.reading import HARD_MAX_WORKERS
    from parrender.decomp.share import Share
    from parrender.render.camera import Camera

    worst = Share("right", 1, (16383, 16383, 16383, 16383), (0.12345678901234568, 0.9876543210987654))
    long = -1.2345678901234567
    camera = Camera(
        (long,) * 3,
        (-long,) * 3,
        (long, -long, long),
        44.44444444444444,
        "orthographic",
        2.3456789012345678,
        (-123.45678901234568,) * 3,
    )
    frame = Frame(123456, camera, True, (worst,) * HARD_MAX_WORKERS)
    assert _unpack(_pack(frame, np.zeros(MESSAGE_BYTES, np.uint8))) == frame


def leaf_costs(shares, leaf_starts, cost):
    """A DB task's render time: the cost of the leaves its range draws, plus a fixed overhead."""
    from parrender.mesh.tree import leaf_block

    return [0.001 + cost[slice(*leaf_block(leaf_starts, s.db_range))].sum() for s in shares]


def test_rank_balancer_evens_db_ranks_whose_even_split_is_unbalanced():
    from types import SimpleNamespace

    from parrender.cluster.balance import RankBalancer, imbalance

    config = config_of(
        "mode = 'db'\nchildren = [{ node = 2 }, { node = 0 }, { node = 1 }]", "[balance]\nmode = 'load'"
    )
    plan = compile_plan(config, (64, 32))
    tree = SimpleNamespace(leaf_starts=np.arange(64) / 64.0)
    cost = np.where(np.arange(64) < 32, 0.0001, 0.004)  # the first half nearly culled
    balancer = RankBalancer(config, plan, (2, 0, 1), tree)
    assert balancer.take() is None  # nothing moved yet: the plan's shares
    balancer.observe({0: 9.0, 1: 0.1, 2: 0.1})  # the first frame (every rank's start-up) moves nothing
    assert balancer.take() is None and balancer.shares == plan.shares
    first = imbalance(leaf_costs(balancer.shares, tree.leaf_starts, cost))
    ratios = []
    for _ in range(12):
        shares = balancer.take() or balancer.shares
        times = leaf_costs(shares, tree.leaf_starts, cost)
        ratios.append(imbalance(times))
        balancer.observe({rank: times[t] for t, rank in enumerate((2, 0, 1))})  # by rank, as the statuses say
    final = balancer.shares
    assert final[0].db_range[0] == 0.0 and final[-1].db_range[1] == 1.0
    assert all(a.db_range[1] == b.db_range[0] for a, b in itertools.pairwise(final))
    assert final[0].db_range[1] > 0.5  # the cheap half went to the first task
    assert first > 1.5 and ratios[-1] < 1.2, ratios
    # once settled (a split sits on a leaf start: the next move rounds back), no shares go out
    balancer.observe({rank: t for rank, t in zip((2, 0, 1), leaf_costs(final, tree.leaf_starts, cost))})
    assert balancer.shares == final and balancer.take() is None


def test_a_task_part_takes_its_own_moved_share_and_an_engine_part_refuses():
    import dataclasses

    from parrender.cluster.part import PartRenderer

    config = config_of("mode = 'db'\nchildren = [{ node = 0 }, { node = 1 }, { node = 1 }]")
    plan = compile_plan(config, (64, 32))
    moved = tuple(
        dataclasses.replace(s, db_range=r) for s, r in zip(plan.shares, ((0, 0.5), (0.5, 0.75), (0.75, 1)))
    )
    task = PartRenderer(rank_part(plan, (0, 1, 1), 0), config, None, None, 0, "float32")
    assert task.share == plan.shares[0]
    task.apply_shares(moved)
    assert task.share == moved[0]
    engine = PartRenderer(rank_part(plan, (0, 1, 1), 1), config, None, None, 0, "float32")
    with pytest.raises(ValueError, match="local engine"):
        engine.apply_shares(moved)
    empty = PartRenderer(rank_part(plan, (0, 1, 1), 2), config, None, None, 0, "float32")
    empty.apply_shares(moved)


def test_cluster_bench_reports_the_render_imbalance_and_the_final_split():
    from types import SimpleNamespace

    from parrender.cluster.compositing.registry import STRATEGIES
    from parrender.cluster.launch import strategy_options
    from parrender.cluster.rank import ClusterFrame, ClusterRun, RankFrameStats
    from parrender.measure.cluster_bench import ClusterBenchResult, config_info, format_report

    config = config_of("mode = 'db'\nchildren = [{ node = 0 }, { node = 1 }]", "[balance]\nmode = 'load'")
    plan = compile_plan(config, (64, 32))
    setup = SimpleNamespace(
        plan=plan,
        comm=SimpleNamespace(size=3),
        strategy_name="binary-swap",
        ranks=(0, 1),
        options=strategy_options(STRATEGIES["binary-swap"], config),
    )
    import dataclasses

    moved = tuple(dataclasses.replace(s, db_range=r) for s, r in zip(plan.shares, ((0.0, 0.75), (0.75, 1.0))))
    frames = [
        ClusterFrame(
            0,
            0.01,
            0.004,
            0.0,
            0.001,
            [RankFrameStats(0, 0.001), RankFrameStats(1, 0.003), RankFrameStats(2, 0.0)],
            plan.shares,
        ),
        ClusterFrame(
            1,
            0.01,
            0.002,
            0.0,
            0.001,
            [RankFrameStats(0, 0.002), RankFrameStats(1, 0.002), RankFrameStats(2, 0.0)],
            moved,
        ),
    ]
    run = ClusterRun(
        frames,
        [{"rank": 0, "kind": "task"}, {"rank": 1, "kind": "task"}, {"rank": 2, "kind": "empty"}],
        complete=True,
    )
    result = ClusterBenchResult(
        config=config_info(config, setup),
        model={},
        settings={},
        size=(64, 32),
        ranks=3,
        frames_requested=2,
        warmup=0,
        camera="",
        run=run,
    )
    doc = result.to_json([])
    assert doc["config"]["balance"] == "load"
    assert [f["render_imbalance"] for f in doc["frames"]] == [1.5, 1.0]  # rank 2 composites only: not counted
    assert doc["frames"][1]["shares"][0]["db_range"] == [0.0, 0.75]
    assert doc["summary"]["render_imbalance"]["median"] == 1.25
    assert doc["summary"]["final_shares"][1]["db_range"] == [0.75, 1.0]
    text = format_report(result)
    assert "render imbalance between ranks (max / mean): median 1.25" in text
    assert "balance load, final split [0.000, 0.750) | [0.750, 1.000)" in text


def _crafted_cluster_result(walls_per_round, name="cluster-db-2"):
    """A ``ClusterBenchResult`` of crafted rounds (per round, each frame's wall seconds; rank 0's part
    half of the frame), combined and judged as ``bench --rounds`` does on rank 0."""
    from types import SimpleNamespace

    from parrender.cluster.compositing.registry import STRATEGIES
    from parrender.cluster.launch import strategy_options
    from parrender.cluster.rank import ClusterFrame, ClusterRun, RankFrameStats
    from parrender.measure.cluster_bench import ClusterBenchResult, combine_runs, config_info

    config = config_of("mode = 'db'\nchildren = [{ node = 0 }, { node = 1 }]")
    plan = compile_plan(config, (64, 32))
    setup = SimpleNamespace(
        plan=plan,
        comm=SimpleNamespace(size=2),
        strategy_name="radix-k",
        ranks=(0, 1),
        options=strategy_options(STRATEGIES["radix-k"], config),
    )
    info = [{"rank": 0, "kind": "task", "startup_s": 0.1}, {"rank": 1, "kind": "task", "startup_s": 0.2}]
    runs = [
        ClusterRun(
            [
                ClusterFrame(i, w, w / 2, w / 10, w / 5, [RankFrameStats(0, w / 2), RankFrameStats(1, w / 2)])
                for i, w in enumerate(walls)
            ],
            info,
            complete=True,
        )
        for walls in walls_per_round
    ]
    combined = combine_runs(runs, len(runs))
    described = dict(config_info(config, setup), name=name)
    return ClusterBenchResult(
        config=described,
        model={"name": "m", "content_hash": "abc"},
        settings={"shading": "phong"},
        size=(64, 32),
        ranks=2,
        frames_requested=len(walls_per_round[0]),
        warmup=0,
        camera="",
        run=combined.run,
        rounds_requested=len(runs),
        rounds=combined.rounds,
        frame_rounds=combined.frame_rounds,
    )


def _judge(result, base_doc=None):
    from parrender.measure.benchmark import assess_rounds
    from parrender.measure.cluster_bench import VERDICT_STAGES

    state = {"load_average": [0.5, 0.5, 0.5], "cpu_mhz": None}
    judged = assess_rounds(
        result.config["name"], result.rounds_ms(), result.stage_medians(), state, state, base_doc,
        "base.json", 0.05, stages=tuple(VERDICT_STAGES.values()),
    )  # fmt: skip
    result.statistics, result.noise, result.verdict, result.baseline = (
        judged.statistics,
        judged.noise,
        judged.verdict,
        judged.baseline,
    )
    return result


def test_cluster_bench_rounds_are_judged_by_the_shared_statistics_and_read_back_as_a_baseline(tmp_path):
    from parrender.measure import baseline
    from parrender.measure.cluster_bench import SCHEMA, SCHEMA_VERSION, format_report

    assert baseline.CLUSTER_SCHEMA == SCHEMA and SCHEMA_VERSION in baseline.CLUSTER_READABLE_VERSIONS
    result = _judge(_crafted_cluster_result([[0.010, 0.011, 0.012], [0.020, 0.021, 0.022]]))
    doc = result.to_json([])
    assert doc["schema_version"] == 2 and doc["rounds_requested"] == 2
    assert np.allclose([r["frames_ms"] for r in doc["rounds"]], [[10, 11, 12], [20, 21, 22]])
    assert doc["rounds"][0]["startup_s"] == 0.2  # the slowest rank's part start-up
    assert [f["round"] for f in doc["frames"]] == [0, 0, 0, 1, 1, 1]
    interval = doc["statistics"]["fps"]["interval"]
    assert interval["over"] == "rounds" and interval["n"] == 2 and interval["low"] < interval["high"]
    assert doc["noise"]["load_before"] == [0.5, 0.5, 0.5] and doc["baseline"] is None
    # the verdict names a cluster stage: rank 0's part is half of every frame
    assert doc["verdict"]["text"].startswith("cluster-db-2 renders at ")
    assert "rank 0's part takes 50% of its median frame" in doc["verdict"]["text"]
    text = format_report(result)
    assert text.startswith("verdict: cluster-db-2 renders at ")
    assert "(each in a fresh part on every rank; FPS per round: 90.91, 47.62)" in text
    # the document is a baseline for a later cluster run: read back, the same rounds
    path = tmp_path / "base.json"
    path.write_text(json.dumps(doc))
    base_doc = baseline.load_baseline(path)
    assert np.allclose(baseline.rounds_ms(base_doc), result.rounds_ms())
    assert baseline.mismatch(doc, base_doc) is None
    slower = _judge(_crafted_cluster_result([[0.030, 0.031, 0.032], [0.040, 0.041, 0.042]]), base_doc)
    assert slower.baseline["regressed"] and "regression" in slower.verdict["text"]
    same = _judge(_crafted_cluster_result([[0.010, 0.011, 0.012], [0.020, 0.021, 0.022]]), base_doc)
    assert not same.baseline["regressed"]
    assert "ranks" in format_report(same) and "against base.json" in format_report(same)


def test_a_cluster_baseline_is_refused_for_a_run_elsewhere_in_one_line():
    from parrender.measure import baseline

    doc = _crafted_cluster_result([[0.01, 0.011]]).to_json([])
    one_machine = {k: v for k, v in doc.items() if k != "ranks"}
    why = baseline.mismatch(one_machine, doc)
    assert why == "where it ran differs: one machine in this run, 2 MPI ranks in the baseline"
    assert baseline.mismatch(dict(doc, ranks=4), doc).startswith("where it ran differs: 4 MPI ranks")
    assert "\n" not in why


def test_a_cluster_bench_document_of_version_1_reads_as_one_round(tmp_path):
    from parrender.measure import baseline

    path = tmp_path / "v1.json"
    path.write_text(
        json.dumps(
            {
                "schema": "parrender-cluster-bench",
                "schema_version": 1,
                "frames": [{"wall_s": 0.01}, {"wall_s": 0.02}],
            }
        )
    )
    assert np.allclose(baseline.rounds_ms(baseline.load_baseline(path)), [[10.0, 20.0]])
    path.write_text(json.dumps({"schema": "parrender-cluster-bench", "schema_version": 9, "frames": [{}]}))
    with pytest.raises(ValueError, match="parrender-cluster-bench schema version 9 cannot be read"):
        baseline.load_baseline(path)
