"""The load equalizer without GL: shares moved against synthetic cost fields.

A 2D field is a cost per pixel (a worker's busy time is the sum over its tile), a DB field a cost
per kd-tree leaf (the sum over the leaves its range draws, eqPly's rule); frames are simulated by
feeding those sums back into ``balance_shares``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from parrender.balance.load import balance_shares
from parrender.config import BalanceSettings, ConfigError, parse_config
from parrender.decomp.compound import compile_plan
from parrender.decomp.share import Share
from parrender.mesh.tree import leaf_block

W, H = 320, 180
LOAD = BalanceSettings(mode="load")


def plan_of(mode: str, workers: int, size=(W, H)):
    """The compiled plan of a root compound of ``workers`` tasks (checks shares with ``with_shares``)."""
    return compile_plan(parse_config({"compound": {"mode": mode, "workers": workers}}), size)


def root_of(plan) -> Share:
    return Share("mono", 0, (0, 0, *plan.output_size))


def tile_times(shares, field: np.ndarray) -> list[float]:
    """Busy time per tile: the field summed over it."""
    return [float(field[y : y + h, x : x + w].sum()) for x, y, w, h in (s.viewport for s in shares)]


def leaf_times(shares, cost: np.ndarray, starts: np.ndarray) -> list[float]:
    """Busy time per range: the cost of the leaves it draws."""
    return [float(cost[slice(*leaf_block(starts, s.db_range))].sum()) for s in shares]


def even_starts(leaves: int) -> np.ndarray:
    return np.arange(leaves) / leaves


def off_centre_field(right: int = 70, seed: int = 0) -> np.ndarray:
    """A model from column 10 to ``right`` (default: the left fifth of the screen) over a faint background."""
    rng = np.random.default_rng(seed)
    field = np.full((H, W), 0.01)
    field[20:160, 10:right] += rng.uniform(0.5, 1.5, (140, right - 10))
    return field


def imbalance(times) -> float:
    return max(times) / min(times)


def run_2d(shares, field, frames: int, settings=LOAD, root=None):
    root = root or Share("mono", 0, (0, 0, W, H))
    history = []
    for _ in range(frames):
        times = tile_times(shares, field)
        history.append(times)
        shares = balance_shares(shares, times, settings, "2d", root)
    return shares, history


@pytest.mark.parametrize("workers, right", [(2, 70), (3, 70), (4, 140)])
def test_2d_converges_within_ten_frames_after_a_jump(workers, right):
    # Four workers split the model's side again, so a model on the left fifth takes them ~12
    # frames (30x imbalance at the jump, each damped move estimating from the tiles before it);
    # on the left 40% of the screen, 10.
    plan = plan_of("2d", workers)
    shares, _ = run_2d(plan.shares, np.ones((H, W)), 10)  # settle on an even field
    assert imbalance(tile_times(shares, np.ones((H, W)))) < 1.05
    shares, history = run_2d(shares, off_centre_field(right), 11)  # the model jumps to one side
    assert imbalance(history[0]) > 3
    assert imbalance(history[10]) < 1.10, history[10]
    plan.with_shares(shares)


def test_db_converges_within_ten_frames_after_a_jump():
    leaves = 256
    starts = even_starts(leaves)
    plan = plan_of("db", 2)
    root = root_of(plan)
    cost = np.ones(leaves)
    cost[:40] = 20.0  # most of the model's visible triangles sit in the first leaves
    shares, history = plan.shares, []
    for _ in range(11):
        history.append(leaf_times(shares, cost, starts))
        shares = balance_shares(shares, history[-1], LOAD, "db", root, starts)
    assert imbalance(history[0]) > 3
    assert imbalance(history[10]) < 1.10, history[10]
    # every split sits on a leaf start
    assert all(s.db_range[0] in starts or s.db_range[0] == 0.0 for s in shares)


def coverage(shares, size=(W, H)) -> np.ndarray:
    count = np.zeros((size[1], size[0]), dtype=np.int64)
    for x, y, w, h in (s.viewport for s in shares):
        count[y : y + h, x : x + w] += 1
    return count


@pytest.mark.parametrize("seed", range(12))
def test_shares_always_partition_the_screen_and_the_leaves(seed):
    rng = np.random.default_rng(seed)
    workers = int(rng.integers(1, 9))
    settings = BalanceSettings(mode="load", damping=float(rng.uniform(0, 1)), boundary=int(rng.integers(1, 9)),
                               resistance=float(rng.uniform(0, 4)),
                               usage=tuple(rng.uniform(0.2, 3.0, workers)))  # fmt: skip
    plan2d = plan_of("2d", workers)
    shares = plan2d.shares
    leaves = int(rng.integers(1, 80))
    starts = np.sort(rng.choice(np.arange(1, 10_000), leaves - 1, replace=False)) / 10_000
    starts = np.concatenate(([0.0], starts))
    plandb = plan_of("db", workers)
    ranges = plandb.shares
    for _ in range(15):
        times = rng.exponential(1.0, workers) * rng.integers(0, 2, workers)  # some workers report 0
        shares = balance_shares(shares, times, settings, "2d", root_of(plan2d))
        assert (coverage(shares) == 1).all()
        plan2d.with_shares(shares)
        ranges = balance_shares(ranges, times, settings, "db", root_of(plandb), starts)
        plandb.with_shares(ranges)  # partitions [0, 1)
        blocks = sorted(leaf_block(starts, s.db_range) for s in ranges)
        drawn = np.concatenate([np.arange(a, b) for a, b in blocks])
        assert np.array_equal(drawn, np.arange(leaves))  # every leaf exactly once


def test_damping_blends_the_old_split_with_the_measured_one():
    plan = plan_of("2d", 2)
    _left, _right = plan.shares
    root = root_of(plan)
    field = np.ones((H, W))
    field[:, : W // 4] = 3.0
    times = tile_times(plan.shares, field)
    edge = {d: balance_shares(plan.shares, times, dataclasses.replace(LOAD, damping=d), "2d", root)[0].viewport[2]
            for d in (0.0, 0.5, 1.0)}  # fmt: skip
    # uniform cost inside each old tile: per row the left tile 0..160 costs 320 (2 per column), the
    # right 160 (1 per column); half of the 480 lies left of column 120
    assert edge[0.0] == 120
    assert edge[1.0] == W // 2
    assert edge[0.5] == 140


def test_resistance_holds_a_small_move_and_lets_a_large_one_through():
    plan = plan_of("2d", 2)
    root = root_of(plan)
    times = [1.05, 1.0]  # the measured split moves by about 4 pixels, damped to 2
    held = balance_shares(plan.shares, times, dataclasses.replace(LOAD, resistance=3), "2d", root)
    assert held == plan.shares
    moved = balance_shares(plan.shares, times, dataclasses.replace(LOAD, resistance=1), "2d", root)
    assert moved[0].viewport[2] < W // 2
    big = balance_shares(plan.shares, [3.0, 1.0], dataclasses.replace(LOAD, resistance=3), "2d", root)
    assert big[0].viewport[2] < W // 2 - 3


def test_boundary_snaps_the_split():
    plan = plan_of("2d", 2)
    shares = balance_shares(
        plan.shares, [1.3, 1.0], dataclasses.replace(LOAD, boundary=16), "2d", root_of(plan)
    )
    assert shares[0].viewport[2] % 16 == 0 and shares[0].viewport[2] < W // 2


def test_usage_weights_set_each_workers_part_of_the_time():
    plan = plan_of("2d", 2)
    settings = dataclasses.replace(LOAD, usage=(1.0, 3.0), damping=0.0)
    shares, _history = run_2d(plan.shares, np.ones((H, W)), 6, settings)
    times = tile_times(shares, np.ones((H, W)))
    assert times[1] / times[0] == pytest.approx(3.0, rel=0.02)


def test_degenerate_inputs_keep_the_shares_sound():
    plan = plan_of("2d", 2)
    root = root_of(plan)
    assert balance_shares(plan.shares, [0.0, 0.0], LOAD, "2d", root) == plan.shares  # nothing measured
    assert balance_shares(plan.shares, [None, float("nan")], LOAD, "2d", root) == plan.shares
    single = plan_of("2d", 1)
    assert balance_shares(single.shares, [1.0], LOAD, "2d", root_of(single)) == single.shares
    # a worker with an empty share (it reported nothing) gets pixels back
    left, right = plan.shares
    empty = (
        dataclasses.replace(left, viewport=(0, 0, 0, 0)),
        dataclasses.replace(right, viewport=(0, 0, W, H)),
    )
    moved = balance_shares(empty, [None, 1.0], dataclasses.replace(LOAD, damping=0.0), "2d", root)
    assert moved[0].viewport[2] == W // 2 and (coverage(moved) == 1).all()
    # one leaf: one range draws it, the other nothing, and both stay valid
    db = plan_of("db", 2)
    ranges = balance_shares(db.shares, [1.0, 0.0], LOAD, "db", root_of(db), np.array([0.0]))
    db.with_shares(ranges)
    assert sorted(leaf_block(np.array([0.0]), r.db_range) for r in ranges) in (
        [(0, 0), (0, 1)],
        [(0, 1), (1, 1)],
    )
    with pytest.raises(ValueError, match="busy times"):
        balance_shares(plan.shares, [1.0], LOAD, "2d", root)


def test_balance_config_is_checked_key_by_key():
    base = {"compound": {"mode": "db", "workers": 2}}
    config = parse_config({**base, "balance": {"mode": "load", "damping": 0.25, "boundary": 2, "resistance": 1,
                                               "usage": [1, 2]}})  # fmt: skip
    assert config.balance == BalanceSettings("load", 0.25, 2, 1.0, (1.0, 2.0))
    for table, key in (({"mode": "tiling"}, "balance.mode"), ({"damping": 1.5}, "balance.damping"),
                       ({"boundary": 0}, "balance.boundary"), ({"boundary": 1.5}, "balance.boundary"),
                       ({"resistance": -1}, "balance.resistance"), ({"usage": [1]}, "balance.usage"),
                       ({"usage": [1, 0]}, "balance.usage"), ({"usage": "1,2"}, "balance.usage"),
                       ({"speed": 1}, "balance.speed")):  # fmt: skip
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")) as err:
            parse_config({**base, "balance": {"mode": "load", **table}})
        assert "\n" not in str(err.value)
    with pytest.raises(
        ConfigError, match=r"balance\.mode: 'load' balances '2d' and 'db' compounds, and this config has none"
    ):
        parse_config(
            {
                "balance": {"mode": "load"},
                "compound": {"mode": "eye", "children": [{"eye": "left"}, {"eye": "right"}]},
            }
        )
    with pytest.raises(ConfigError, match="balance.damping"):
        BalanceSettings(damping=-0.1)


def test_frame_imbalance_and_idle_share():
    from parrender.measure.summary import frame_balance
    from parrender.parallel.stats import TaskFrameStats

    imbalance_, idle = frame_balance([TaskFrameStats(busy=0.02), TaskFrameStats(busy=0.01)])
    assert imbalance_ == pytest.approx(2.0) and idle == pytest.approx(0.25)
    # a task with nothing to do idles the whole frame but has no ratio
    imbalance_, idle = frame_balance([TaskFrameStats(busy=0.02), None])
    assert imbalance_ is None and idle == pytest.approx(0.5)
    assert frame_balance([TaskFrameStats(busy=0.02)]) == (None, None)


def test_balance_flags_replace_the_mode_and_refuse_what_cannot_balance():
    import argparse

    from parrender.commands.args import add_balance_arguments, apply_balance_arguments
    from parrender.config import resolve_config

    parser = argparse.ArgumentParser()
    add_balance_arguments(parser)
    args = parser.parse_args(["--balance", "load", "--freeze-balance"])
    assert args.freeze_balance
    assert apply_balance_arguments(resolve_config("db-2"), args).balance.mode == "load"
    assert apply_balance_arguments(resolve_config("db-2"), parser.parse_args([])).balance.mode == "none"
    assert (
        apply_balance_arguments(resolve_config("eye-db-4"), args).balance.mode == "load"
    )  # its db compounds
    with pytest.raises(ConfigError, match=r"eye-2\.toml: balance\.mode: .* and this config has none"):
        apply_balance_arguments(resolve_config("eye-2"), args)


def nested_times(shares, field: np.ndarray, cost: np.ndarray, starts: np.ndarray) -> list[float]:
    """A task's time in a separable cost model: its pixels' share of the screen's cost times its
    leaves' share of the model's."""
    pixels = tile_times(shares, field)
    leaves = leaf_times(shares, cost, starts)
    return [p * lv / (field.sum() * cost.sum()) for p, lv in zip(pixels, leaves)]


@pytest.mark.parametrize("name", ["2d-db-4", "eye-db-4"])
def test_nested_compounds_balance_each_node_and_stay_a_partition(name):
    from parrender.balance.load import BalanceNode, balance_tree
    from parrender.config import resolve_config

    config = dataclasses.replace(resolve_config(name), balance=LOAD)
    plan = compile_plan(config, (W, H))
    starts = even_starts(256)
    cost = np.ones(256)
    cost[:64] = 6.0  # the first leaves hold most of the visible triangles
    node = BalanceNode.of(config.compound)
    assert node.tasks == (0, 1, 2, 3)
    eye = plan.eyes[0]
    field = off_centre_field()[:, : eye.size[0]]
    shares, history = plan.shares, []
    for _ in range(11):
        times = nested_times(shares, field, cost, starts)
        history.append(times)
        shares = balance_tree(
            node, Share(eye.eye, 0, (0, 0, *eye.size)), shares, times, LOAD, starts, plan.shares
        )
        plan.with_shares(shares)  # tiles cover every pixel, ranges partition [0, 1) under every pixel
    if name == "eye-db-4":
        # an eye compound moves nothing: each eye keeps its image, its two workers split its range
        assert [s.viewport for s in shares] == [s.viewport for s in plan.shares]
        assert all(imbalance(history[10][i : i + 2]) < 1.10 for i in (0, 2))
    else:  # converged within 10 frames: tiles against tiles, and the ranges inside each tile
        assert imbalance(history[0]) > 3
        assert imbalance(history[10]) < 1.10, history[10]
        assert shares[0].viewport == shares[1].viewport and shares[0].viewport != plan.shares[0].viewport


NESTED = {
    "2d of db": {"mode": "2d", "children": [{"mode": "db", "workers": 2}, {"mode": "db", "workers": 3}]},
    "db of 2d": {"mode": "db", "children": [{"mode": "2d", "workers": 2}, {"mode": "2d", "workers": 2}, {}]},
    "2d of 2d": {"mode": "2d", "children": [{"mode": "2d", "workers": 3}, {}, {"mode": "2d", "workers": 2}]},
    "db of db": {"mode": "db", "children": [{"mode": "db", "workers": 2}, {"mode": "db", "workers": 2}]},
    "eye of 2d": {"mode": "eye", "children": [{"eye": "left", "mode": "2d", "workers": 2},
                                              {"eye": "right", "mode": "2d", "workers": 2}]},
}  # fmt: skip


@pytest.mark.parametrize("size", [(W, H), (5, 3)])
@pytest.mark.parametrize("tree", sorted(NESTED))
def test_nested_shares_always_partition(tree, size):
    from parrender.balance.load import BalanceNode, balance_tree

    config = parse_config({"balance": {"mode": "load", "damping": 0.3}, "compound": NESTED[tree]})
    plan = compile_plan(config, size)
    node = BalanceNode.of(config.compound)
    rng = np.random.default_rng(len(tree))
    starts = np.concatenate(([0.0], np.sort(rng.uniform(0, 1, 40))))
    eye = plan.eyes[0]
    shares = plan.shares
    for _ in range(15):
        times = rng.exponential(1.0, len(shares)) * rng.integers(0, 2, len(shares))
        shares = balance_tree(node, Share(eye.eye, 0, (0, 0, *eye.size)), shares, times, config.balance, starts,
                              plan.shares)  # fmt: skip
        plan.with_shares(shares)  # every pixel covered, ranges partitioning [0, 1) under each
