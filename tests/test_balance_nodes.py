"""Per-compound balance tables: reading, inheritance, errors naming the key path, ``--balance``
overriding every node, and each node's equalizer using its own settings (no GL)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
from test_balance import even_starts, imbalance, nested_times, off_centre_field

from parrender.balance.load import BalanceNode, LoadEqualizer, balance_tree, equalizer_for, task_weights
from parrender.config import BalanceSettings, ConfigError, parse_config
from parrender.decomp.compound import compile_plan
from parrender.decomp.share import Share

W, H = 320, 180


def nested(
    first: dict | None = None, second: dict | None = None, root: dict | None = None, top: dict | None = None
):
    """A ``2d`` of two ``db`` pairs; each part may carry a balance table."""
    children = []
    for table in (first, second):
        child = {"mode": "db", "workers": 2}
        if table is not None:
            child["balance"] = table
        children.append(child)
    compound = {"mode": "2d", "children": children}
    if root is not None:
        compound["balance"] = root
    data = {"compound": compound}
    if top is not None:
        data["balance"] = top
    return data


def test_node_tables_inherit_from_the_nearest_ancestor():
    config = parse_config(
        nested(
            first={"damping": 0.9},
            second={"mode": "none"},
            root={"boundary": 4},
            top={"mode": "load", "damping": 0.2, "resistance": 3},
        )
    )
    node = BalanceNode.of(config.compound, config.balance)
    first, second = node.children
    assert (node.settings.mode, node.settings.damping, node.settings.boundary, node.settings.resistance) == (
        "load",
        0.2,
        4,
        3.0,
    )
    # the first pair: its own damping, the root's boundary, the top's resistance
    assert (
        first.settings.mode,
        first.settings.damping,
        first.settings.boundary,
        first.settings.resistance,
    ) == ("load", 0.9, 4, 3.0)
    assert (second.settings.mode, second.settings.damping, second.settings.boundary) == ("none", 0.2, 4)
    assert config.balances()


def test_a_node_may_balance_when_the_top_level_does_not():
    config = parse_config(nested(second={"mode": "load"}))
    assert config.balance.mode == "none" and config.balances()
    assert not parse_config(nested()).balances()


@pytest.mark.parametrize("data, where", [
    (nested(second={"damping": 2}), "compound.children[1].balance.damping"),
    (nested(root={"boundary": 0}), "compound.balance.boundary"),
    (nested(first={"mode": "fast"}), "compound.children[0].balance.mode"),
    (nested(first={"speed": 1}), "compound.children[0].balance.speed"),
    (nested(first={"target_fps": 30}), "compound.children[0].balance.target_fps"),
    (nested(second={"usage": [1, 2, 3]}), "compound.children[1].balance.usage"),
    (nested(second={"usage": [1, -2]}), "compound.children[1].balance.usage"),
    (nested(root="load"), "compound.balance"),
    ({"compound": {"mode": "db", "children": [{"balance": {"mode": "load"}}, {}]}},
     "compound.children[0].balance"),
    ({"compound": {"mode": "eye", "balance": {"mode": "load"},
                   "children": [{"eye": "left"}, {"eye": "right"}]}}, "compound.balance.mode"),
    ({"compound": {"mode": "2d", "children": [{"mode": "db", "workers": 1, "balance": {"mode": "load"}}, {}]}},
     "compound.children[0].balance.mode"),
])  # fmt: skip
def test_bad_node_tables_are_one_line_errors_naming_the_key_path(data, where):
    with pytest.raises(ConfigError) as info:
        parse_config(data, "cfg.toml")
    message = str(info.value)
    assert message.startswith(f"cfg.toml: {where}"), message
    assert "\n" not in message


def test_an_eye_compound_passes_its_table_on():
    config = parse_config(
        {
            "compound": {
                "mode": "eye",
                "balance": {"mode": "load", "damping": 0.7},
                "children": [
                    {"eye": "left", "mode": "db", "workers": 2},
                    {"eye": "right", "mode": "db", "workers": 2},
                ],
            }
        }
    )
    node = BalanceNode.of(config.compound, config.balance)
    assert [c.settings.damping for c in node.children] == [0.7, 0.7]
    assert config.balances()


def test_balance_flag_overrides_every_node():
    from parrender.commands.args import apply_balance_arguments

    config = parse_config(nested(first={"mode": "load", "damping": 0.9}, second={"mode": "none"}))
    static = apply_balance_arguments(config, argparse.Namespace(balance="none"))
    assert not static.balances() and equalizer_for(static, compile_plan(static, (W, H)), None) is None
    balanced = apply_balance_arguments(config, argparse.Namespace(balance="load"))
    node = BalanceNode.of(balanced.compound, balanced.balance)
    assert [c.settings.mode for c in node.walk()] == ["load", "load", "load"]
    assert node.children[0].settings.damping == 0.9  # the node's other keys stay
    with pytest.raises(ConfigError, match="balance.mode"):
        parse_config(
            {"compound": {"mode": "eye", "children": [{"eye": "left"}, {"eye": "right"}]}}
        ).with_balance_mode("load")


def run_nested(config, frames: int = 11):
    """Shares and per-frame times of ``config``'s tree over a separable off-centre cost field."""
    plan = compile_plan(config, (W, H))
    starts = even_starts(256)
    cost = np.ones(256)
    cost[:64] = 6.0
    equalizer = LoadEqualizer(
        config.balance,
        BalanceNode.of(config.compound, config.balance),
        Share("mono", 0, (0, 0, W, H)),
        plan.shares,
        starts,
    )
    history = []
    for _ in range(frames):
        times = nested_times(equalizer.shares, off_centre_field(), cost, starts)
        history.append(times)
        equalizer.observe(times)
        plan.with_shares(equalizer.shares)  # still a partition of the screen and of [0, 1)
    return plan, equalizer.shares, history


def test_each_node_balances_with_its_own_settings():
    # the second pair is pinned static: its ranges stay at the plan's split while the first pair's move
    config = parse_config(nested(second={"mode": "none"}, top={"mode": "load"}))
    plan, shares, history = run_nested(config)
    assert [s.db_range for s in shares[2:]] == [s.db_range for s in plan.shares[2:]]
    assert shares[0].db_range != plan.shares[0].db_range
    assert shares[0].viewport != plan.shares[0].viewport  # the root still moves the tiles
    assert imbalance(history[-1][:2]) < 1.10
    # a node with damping 1 never moves, the others converge as before
    frozen = parse_config(nested(first={"damping": 1.0}, top={"mode": "load"}))
    plan, shares, history = run_nested(frozen)
    assert [s.db_range for s in shares[:2]] == [s.db_range for s in plan.shares[:2]]
    assert shares[2].db_range != plan.shares[2].db_range


def test_a_static_root_keeps_its_tiles_while_its_children_balance():
    config = parse_config(nested(root={"mode": "none"}, first={"mode": "load"}, second={"mode": "load"}))
    plan, shares, history = run_nested(config)
    assert [s.viewport for s in shares] == [s.viewport for s in plan.shares]
    assert imbalance(history[-1][:2]) < 1.10 and imbalance(history[-1][2:]) < 1.10
    assert imbalance(history[0][:2]) > 1.5


def test_node_usage_weighs_that_nodes_workers():
    config = parse_config(nested(first={"usage": [1, 3]}, top={"mode": "load", "usage": [1, 1, 2, 2]}))
    node = BalanceNode.of(config.compound, config.balance)
    assert task_weights(node, config.balance.usage).tolist() == [1.0, 3.0, 2.0, 2.0]
    _, _shares, history = run_nested(config, 20)
    first = history[-1][:2]
    assert first[1] / first[0] == pytest.approx(3.0, rel=0.15)  # the second worker takes three times the work


def test_node_tables_leave_balance_tree_without_settings_as_before():
    # a tree read without settings balances every node with the ones balance_tree is given
    config = parse_config(nested(top={"mode": "load"}))
    plan = compile_plan(config, (W, H))
    node = BalanceNode.of(config.compound)
    assert node.settings is None
    shares = balance_tree(
        node,
        Share("mono", 0, (0, 0, W, H)),
        plan.shares,
        [4.0, 1.0, 1.0, 1.0],
        BalanceSettings(mode="load"),
        even_starts(64),
        plan.shares,
    )
    assert shares != plan.shares
    plan.with_shares(shares)


def test_bench_json_lists_the_node_tables():
    from parrender.measure.benchmark import balance_info

    info = balance_info(parse_config(nested(second={"mode": "none", "damping": 0.8}, top={"mode": "load"})))
    assert info["mode"] == "load"
    assert [(n["path"], n["mode"], n["damping"]) for n in info["nodes"]] == [
        ("compound.children[1]", "none", 0.8)
    ]
    assert "target_fps" not in info["nodes"][0]
    assert "nodes" not in balance_info(parse_config(nested(top={"mode": "load"})))


def test_a_node_table_cannot_start_the_tile_queue():
    data = {"compound": {"mode": "2d", "balance": {"mode": "tiles"}, "workers": 2}}
    with pytest.raises(ConfigError, match=r"cfg.toml: compound.balance.mode: the tile queue cuts the root"):
        parse_config(data, "cfg.toml")
    data["balance"] = {"mode": "tiles"}
    assert parse_config(data, "cfg.toml").balance.mode == "tiles"
