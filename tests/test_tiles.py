"""The tile queue without GL: chunking (``balance.tiles``), the shared counter across spawned
processes (``parallel.tilequeue``), the 2D assembly tables, and the config's one-line errors."""

from __future__ import annotations

import multiprocessing as mp
import subprocess
import sys

import numpy as np
import pytest

from parrender.balance.tiles import MAX_CHUNKS, chunks_for, leaf_chunks, tile_grid
from parrender.config import ConfigError, parse_config
from parrender.mesh.tree import leaf_block
from parrender.parallel.tilequeue import TileQueue


# -- chunking -------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "region,size",
    [
        ((0, 0, 1280, 720), (320, 180)),
        ((7, 3, 101, 57), (16, 10)),
        ((0, 0, 5, 5), (64, 64)),
        ((10, 20, 33, 1), (1, 1)),
    ],
)
def test_tiles_cover_the_region_exactly_once_in_row_major_order(region, size):
    x, y, w, h = region
    tiles = tile_grid(region, size)
    cover = np.zeros((y + h + 1, x + w + 1), dtype=np.int64)
    for tx, ty, tw, th in tiles:
        assert 0 < tw <= size[0] and 0 < th <= size[1]
        cover[ty : ty + th, tx : tx + tw] += 1
    assert (cover[y : y + h, x : x + w] == 1).all() and cover.sum() == w * h
    order = tiles[:, 1] * (x + w) + tiles[:, 0]
    assert (np.diff(order) > 0).all()  # rows top-down, left to right within a row


def test_an_empty_region_has_no_tiles():
    assert tile_grid((3, 3, 0, 10), (4, 4)).shape == (0, 4)


@pytest.mark.parametrize("per", [1, 2, 3, 7, 32, 100])
def test_leaf_chunks_partition_the_block_and_each_range_draws_exactly_its_block(per):
    rng = np.random.default_rng(per)
    starts = np.concatenate([[0.0], np.sort(rng.uniform(0, 1, 31))])
    starts[5] = starts[4]  # a leaf sharing its predecessor's start cannot begin a chunk
    blocks, ranges = leaf_chunks(starts, 0, len(starts), per)
    assert blocks[0, 0] == 0 and blocks[-1, 1] == len(starts) and (blocks[1:, 0] == blocks[:-1, 1]).all()
    assert (blocks[:, 1] > blocks[:, 0]).all() and 5 not in blocks[:, 0]
    assert ranges[0, 0] == 0.0 and ranges[-1, 1] == 1.0 and (ranges[1:, 0] == ranges[:-1, 1]).all()
    for block, rng_ in zip(blocks, ranges):
        assert leaf_block(starts, tuple(rng_)) == tuple(block)
    expected = -(-len(starts) // per)
    assert len(blocks) in (expected, expected - 1)  # the shared start may merge two chunks


def test_leaf_chunks_of_a_sub_block_end_at_the_next_leaf_start():
    starts = np.linspace(0.0, 1.0, 10, endpoint=False)
    blocks, ranges = leaf_chunks(starts, 2, 7, 2)
    assert blocks.tolist() == [[2, 4], [4, 6], [6, 7]]
    assert ranges[-1, 1] == starts[7]


def test_chunks_for_each_mode():
    starts = np.linspace(0.0, 1.0, 32, endpoint=False)
    two_d = chunks_for("2d", (0, 0, 1280, 720), (0.0, 1.0), starts, (320, 180), 2)
    assert two_d.count == 16 and (two_d.ranges == (0.0, 1.0)).all()
    db = chunks_for("db", (0, 0, 1280, 720), (0.0, 1.0), starts, (320, 180), 4)
    assert db.count == 8 and (db.rects == (0, 0, 1280, 720)).all() and db.blocks[-1, 1] == 32
    with pytest.raises(ValueError, match="eye"):
        chunks_for("eye", (0, 0, 4, 4), (0.0, 1.0), starts, (1, 1), 1)
    with pytest.raises(ValueError, match="larger chunks"):
        chunks_for("2d", (0, 0, 1280, 720), (0.0, 1.0), starts, (1, 1), 1)
    assert MAX_CHUNKS >= 1280 * 720 // (16 * 16)


# -- the shared counter ---------------------------------------------------------------------------
def _pull(queue: TileQueue, task: int, frame_id: int, out) -> None:
    claimed = []
    while (chunk := queue.claim(task, frame_id)) >= 0:
        claimed.append(chunk)
    out.put((task, claimed))


def test_workers_pulling_from_the_counter_claim_every_chunk_exactly_once():
    queue = TileQueue.create(5000)
    try:
        queue.reset(3, 5000)
        ctx = mp.get_context("spawn")
        out = ctx.Queue()
        procs = [ctx.Process(target=_pull, args=(queue, task, 3, out)) for task in range(3)]
        for p in procs:
            p.start()
        results = dict(out.get(timeout=120) for _ in procs)
        for p in procs:
            p.join(60)
        claimed = np.concatenate([results[t] for t in range(3)])
        assert sorted(claimed.tolist()) == list(range(5000))
        owners = queue.owner_table()
        for task, chunks in results.items():
            assert (owners[chunks] == task).all()
            assert queue.adopt(task, 3).tolist() == sorted(chunks)
        assert queue.claim(0, 3) == -1
    finally:
        queue.close()


def test_a_claim_of_another_frame_is_refused_and_reset_clears_the_owners():
    queue = TileQueue.create(8)
    try:
        queue.reset(1, 4)
        assert [queue.claim(0, 1), queue.claim(1, 1)] == [0, 1]
        with pytest.raises(RuntimeError, match="frame 1, not frame 2"):
            queue.claim(0, 2)
        queue.reset(2, 3)
        assert queue.owner_table().tolist() == [-1, -1, -1] and queue.adopt(0, 2).size == 0
        with pytest.raises(ValueError):
            queue.reset(3, 9)
    finally:
        queue.close()


def test_a_process_killed_holding_claims_leaves_them_to_its_task():
    # the owner is written before the counter moves: a killed claimer's chunks stay its task's
    queue = TileQueue.create(4)
    try:
        queue.reset(5, 4)
        ctx = mp.get_context("spawn")
        proc = ctx.Process(target=_claim_then_die, args=(queue,))
        proc.start()
        proc.join(60)
        assert proc.exitcode == -9
        assert queue.adopt(1, 5).tolist() == [0, 1]  # its replacement redraws them
        assert queue.claim(0, 5) == 2  # the lock died with it
    finally:
        queue.close()


def _claim_then_die(queue: TileQueue) -> None:
    import os
    import signal

    queue.claim(1, 5)
    queue.claim(1, 5)
    os.kill(os.getpid(), signal.SIGKILL)


# -- the 2D assembly ------------------------------------------------------------------------------
def test_the_tile_copy_tables_take_each_tile_from_its_owners_slot():
    from parrender.parallel.compositing.tables import CompositeTables
    from parrender.parallel.tiling import tile_composite

    chunks = chunks_for("2d", (0, 0, 10, 6), (0.0, 1.0), np.zeros(1), (4, 4), 1)
    base = CompositeTables.from_lists(
        [tuple(r) for r in chunks.rects], [[0]] * chunks.count, n_tasks=2, out_shape=(6, 10)
    )
    owners = np.array([1, 0, 1, 0, 0, 1])
    job = tile_composite(chunks, owners, base, np.full(2, -1), 0)
    assert job.tables.tasks.tolist() == owners.tolist() and not job.tables.tasks.flags.writeable

    class Memory:  # the two slots laid out as the whole eye image, as the workers write them
        output = np.zeros((6, 10), np.uint32)
        layers_color = np.stack([np.full(60, 100, np.uint32), np.full(60, 200, np.uint32)])
        layers_depth = np.zeros((0, 60), np.float32)

    job.run(Memory, np.array([[0, 0, 10, 6]] * 2, dtype=np.int64), (0, 6))
    expected = np.zeros((6, 10), np.uint32)
    for (x, y, w, h), owner in zip(chunks.rects, owners):
        expected[y : y + h, x : x + w] = 100 if owner == 0 else 200
    assert np.array_equal(Memory.output, expected)
    with pytest.raises(ValueError):
        tile_composite(chunks, np.array([0, 1, 2, 0, 0, 1]), base, np.full(2, -1), 0)


# -- config ---------------------------------------------------------------------------------------
def config(balance: dict, compound: dict | None = None):
    return parse_config({"balance": balance, "compound": compound or {"mode": "2d", "workers": 2}}, "t.toml")


def test_tile_knobs_are_read_and_kept():
    assert config({"mode": "tiles", "tile_size": [64, 32]}).balance.tile_size == (64, 32)
    db = config({"mode": "tiles", "leaves_per_chunk": 3}, {"mode": "db", "workers": 3})
    assert db.balance.leaves_per_chunk == 3


@pytest.mark.parametrize(
    "balance,compound,message",
    [
        (
            {"mode": "tiles", "tile_size": [0, 10]},
            None,
            "t.toml: balance.tile_size: width and height must be in",
        ),
        (
            {"mode": "tiles", "tile_size": [10]},
            None,
            "t.toml: balance.tile_size: must be [width, height] integers",
        ),
        ({"mode": "tiles", "tile_size": "big"}, None, "t.toml: balance.tile_size: must be [width, height]"),
        (
            {"mode": "tiles", "tile_size": [1.5, 2]},
            None,
            "t.toml: balance.tile_size: must be [width, height]",
        ),
        (
            {"mode": "tiles", "leaves_per_chunk": 0},
            None,
            "t.toml: balance.leaves_per_chunk: must be an integer in",
        ),
        (
            {"mode": "tiles", "leaves_per_chunk": True},
            None,
            "t.toml: balance.leaves_per_chunk: must be an integer",
        ),
        (
            {"mode": "tiles"},
            {"mode": "eye", "children": [{"eye": "left"}, {"eye": "right"}]},
            "t.toml: balance.mode",
        ),
        (
            {"mode": "tiles"},
            {"mode": "2d", "children": [{"mode": "db", "workers": 2}, {}]},
            "t.toml: balance.mode: 'tiles' cuts the root compound",
        ),
        ({"mode": "tiling"}, None, "t.toml: balance.mode"),
    ],
)
def test_bad_tile_settings_are_one_line_config_errors(balance, compound, message):
    with pytest.raises(ConfigError) as err:
        config(balance, compound)
    assert str(err.value).startswith(message) and "\n" not in str(err.value)


def test_the_cli_says_a_bad_tile_knob_in_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[balance]\nmode = "tiles"\ntile_size = [64, -1]\n[compound]\nmode = "2d"\nworkers = 2\n')
    proc = subprocess.run(
        [sys.executable, "-m", "parrender.cli", "bench", "synth:sphere:100", "-c", str(bad), "--frames", "1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "bad.toml" in lines[0] and "balance.tile_size" in lines[0], proc.stderr


def test_balance_tiles_on_the_command_line_is_checked_against_the_config(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "parrender.cli",
            "bench",
            "synth:sphere:100",
            "-c",
            "eye-2",
            "--balance",
            "tiles",
            "--frames",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert (
        proc.returncode == 2 and "balance.mode" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    )
