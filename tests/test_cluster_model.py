"""The compositing model (``parrender.cluster.model``) against brute force, the schedules' traffic and
closed forms; ``scripts/model_cluster.py``'s check and its argument errors. No timing: costs are given."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from parrender.cluster import model
from parrender.cluster.compositing import STRATEGIES

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "model_cluster.py"
FREE = model.PixelCosts(0.0, 0.0, 0.0)


@pytest.mark.parametrize("interlace", [False, True])
def test_pixels_of_a_rectangle_in_a_range_match_brute_force(interlace):
    rng = np.random.default_rng(7)
    width, height = 37, 29
    order, inverse = model.row_order(height, interlace)
    n = 1500
    x0, y0 = rng.integers(0, width, n), rng.integers(0, height, n)
    rects = np.stack(
        [
            x0,
            np.minimum(x0 + rng.integers(0, width, n), width),
            y0,
            np.minimum(y0 + rng.integers(0, height, n), height),
        ],
        axis=1,
    )
    lo = rng.integers(0, width * height, n)
    hi = np.minimum(lo + rng.integers(0, width * height, n), width * height)
    got = model.count_in_range(rects, lo, hi, width, order, inverse)
    position = np.arange(width * height)
    x, y = position % width, order[position // width]
    for i in range(n):
        inside = (x >= rects[i, 0]) & (x < rects[i, 1]) & (y >= rects[i, 2]) & (y < rects[i, 3])
        assert got[i] == inside[lo[i] : hi[i]].sum()


def brute_force_received(schedule, footprints, interlace):
    """Per round, per rank: active pixels received, playing the schedule on boolean masks (exact unions)."""
    width = footprints.width
    order, _ = model.row_order(footprints.height, interlace)
    position = np.arange(schedule.pixels)
    x, y = position % width, order[position // width]
    masks = [(x >= r[0]) & (x < r[1]) & (y >= r[2]) & (y < r[3]) for r in footprints.rects]
    rounds = []
    for groups in schedule.rounds:
        received = np.zeros(schedule.ranks, np.int64)
        after = list(masks)
        for g in groups:
            for j in range(g.keepers):
                a, b, keeper = g.bounds[j], g.bounds[j + 1], g.ranks[j]
                union = np.zeros(schedule.pixels, bool)
                for m in g.ranks:
                    piece = np.zeros(schedule.pixels, bool)
                    piece[a:b] = masks[m][a:b]
                    if m != keeper:
                        received[keeper] += piece.sum()
                    union |= piece
                after[keeper] = union
            for m in g.ranks[g.keepers :]:
                after[m] = np.zeros(schedule.pixels, bool)
        masks = after
        rounds.append(received)
    return rounds


@pytest.mark.parametrize("name", list(STRATEGIES))
@pytest.mark.parametrize("interlace", [False, True])
def test_received_pixels_equal_brute_force_for_bricks_and_bound_it_otherwise(name, interlace):
    network = model.Network(1e9, 0.0)
    for ranks in (2, 3, 4, 5, 6, 8, 12, 16, 27, 32):
        for order in ("kd", "row"):
            fp = model.block_footprints(ranks, 40, 24, 0.7, order)
            sched = STRATEGIES[name].schedule(ranks, 40 * 24)
            got = [r.received_px for r in model.predict(sched, fp, FREE, network, 4, interlace).rounds]
            want = brute_force_received(sched, fp, interlace)
            assert len(got) == len(want)
            for g, w in zip(got, want):
                assert (g >= w).all(), (ranks, order)
            if ranks & (ranks - 1) == 0 and order == "kd":  # powers of two: kd siblings tile bricks
                assert all((g == w).all() for g, w in zip(got, want)), (ranks, order)


@pytest.mark.parametrize("name", list(STRATEGIES))
def test_dense_bytes_are_the_schedule_traffic_plus_headers_and_runs(name):
    width, height, bpp = 64, 40, 8
    for ranks in (2, 3, 4, 8, 16):
        sched = STRATEGIES[name].schedule(ranks, width * height)
        p = model.predict(
            sched, model.dense_footprints(ranks, width, height), FREE, model.Network(1e9, 0.0), bpp
        )
        sent, _recv, msgs = sched.traffic(width * height * bpp)
        overhead = msgs * (model.MESSAGE_HEADER_BYTES + model.RUN_BYTES * (height + 2))
        assert (p.sent_bytes >= sent - 1e-6).all() and (p.sent_bytes <= sent + overhead + 1e-6).all()
        assert (p.messages == msgs).all()
        assert p.received_bytes.sum() == pytest.approx(p.sent_bytes.sum())


def test_latency_counts_messages_and_bandwidth_counts_bytes():
    width, height = 256, 256
    dense = model.dense_footprints(64, width, height)
    direct = model.predict(
        STRATEGIES["direct-send"].schedule(64, width * height), dense, FREE, model.Network(np.inf, 1e-3), 8
    )
    assert direct.composite == pytest.approx(63e-3)
    swap = model.predict(
        STRATEGIES["binary-swap"].schedule(64, width * height), dense, FREE, model.Network(np.inf, 1e-3), 8
    )
    assert swap.composite == pytest.approx(6e-3)
    two = model.dense_footprints(2, width, height)
    slow = model.predict(
        STRATEGIES["binary-swap"].schedule(2, width * height), two, FREE, model.Network(1e6, 0.0), 8
    )
    wire = width * height / 2 * 8 + model.MESSAGE_HEADER_BYTES + model.RUN_BYTES * height / 2
    assert slow.composite == pytest.approx(wire / 1e6, rel=1e-3)


def test_torus_contention_is_byte_hops_over_the_dimension_links():
    ring = model.Network(1e6, 0.0, ports=2, torus=(8,))
    width, height = 64, 8
    sched = STRATEGIES["direct-send"].schedule(8, width * height)
    p = model.predict(sched, model.dense_footprints(8, width, height), FREE, ring, 4)
    piece = width * height // 8
    message = piece * 4 + model.MESSAGE_HEADER_BYTES + model.RUN_BYTES * 1
    hops = sum(min(d, 8 - d) for d in range(1, 8))  # from one rank to the 7 others
    assert p.rounds[0].contention == pytest.approx(8 * hops * message / (2 * 8 * 1e6))
    assert p.composite == pytest.approx(p.rounds[0].contention)  # links, not injection, bound it


def test_a_slow_rank_delays_the_ranks_that_wait_for_it():
    width, height = 64, 64
    fp = model.block_footprints(4, width, height, 1.0, "kd")
    rects = fp.rects.copy()
    rects[1:] = (0, 0, 0, 0)  # only rank 0 has pixels: only its encode takes time
    costs = model.PixelCosts(1e-3, 0.0, 0.0)
    p = model.predict(
        STRATEGIES["binary-swap"].schedule(4, width * height),
        model.Footprints(width, height, rects),
        costs,
        model.Network(np.inf, 0.0),
        8,
    )
    area = (rects[0, 1] - rects[0, 0]) * (rects[0, 3] - rects[0, 2])
    assert p.encode == pytest.approx(area * 1e-3)
    assert p.composite == pytest.approx(area * 1e-3)  # every later round waits for rank 0, none adds


def test_kd_order_places_siblings_next_to_each_other():
    assert (
        model.grid_for(8) == (2, 2, 2) and model.grid_for(12) == (3, 2, 2) and model.grid_for(5) == (5, 1, 1)
    )
    coords = model.block_order((4, 2, 2), "kd")
    assert len({tuple(c) for c in coords}) == 16
    assert set(coords[:8, 0]) == {0, 1} and set(coords[8:, 0]) == {2, 3}  # the first split halves x
    assert (model.block_order((4, 2, 2), "row")[:4, 0] == np.arange(4)).all()


def run_script(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=600)


def test_the_script_checks_itself_against_the_published_figure():
    result = run_script("--check-only")
    assert result.returncode == 0, result.stdout + result.stderr
    line = next(line for line in result.stdout.splitlines() if "the published figure" in line)
    ratio = float(line.split("s to a distributed image, ")[1].split("x")[0])
    assert 0.5 <= ratio <= 2.0 and "within a factor of 2" in line


def test_the_script_prints_a_table_for_the_nodes_asked(tmp_path):
    result = run_script(
        "--sizes", "1080p", "--nodes", "2,8", "--no-check", "--plot", str(tmp_path / "model.png")
    )
    assert result.returncode == 0, result.stdout + result.stderr
    rows = [line for line in result.stdout.splitlines() if line.startswith(("| 2 |", "| 8 |"))]
    assert len(rows) == 2 and all(line.count("|") == len(STRATEGIES) + 5 for line in rows)
    assert (tmp_path / "model.png").stat().st_size > 0 and "check against" not in result.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (("--nodes", "1"), "--nodes: each must be 2 to 4096"),
        (("--sizes", "8k"), "--sizes: expected names from"),
        (("--coverage", "0"), "--coverage in (0, 1]"),
    ],
)
def test_bad_arguments_are_one_line_errors(args, message):
    result = run_script(*args)
    assert result.returncode == 2 and message in result.stderr and "Traceback" not in result.stderr
