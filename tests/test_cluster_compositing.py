"""Compositing between ranks without MPI: sparse-image kernels, schedules, and every strategy on the
in-process communicator against the serial kernel's rule (``parallel/compositing/reference``)."""

from __future__ import annotations

import numpy as np
import pytest
from mpi_images import BG, reference_frame, synthetic_ranks

from parrender import knobs
from parrender.cluster import sparse
from parrender.cluster.comm import CommAborted, run_threads
from parrender.cluster.compositing import STRATEGIES, RankImage
from parrender.cluster.compositing.radix_k import choose_k
from parrender.measure.quality import image_error


def composite_threads(name: str, images: list[RankImage], root: int = 0, **options):
    """Run a strategy on one in-process rank per image; (root's frame, every rank's stats)."""
    results = run_threads(
        len(images), lambda comm: STRATEGIES[name].composite(comm, images[comm.rank], root, **options)
    )
    frames = [f for f, _ in results]
    assert all(f is None for i, f in enumerate(frames) if i != root)
    return frames[root], [s for _, s in results]


# ---------------------------------------------------------------------------------------------- sparse


@pytest.mark.parametrize("dtype", [np.float32, np.uint16])
def test_encode_decode_round_trip_and_roi(dtype):
    (im,) = synthetic_ranks(1, 37, 53, "db", dtype, seed=3)
    enc = sparse.encode(im.color, im.depth, im.roi)
    enc.check()
    assert enc.active == int((im.depth < sparse.far_value(dtype)).sum())
    out = np.zeros(im.shape, np.uint32)
    sparse.decode_into(enc, out, BG)
    expect = np.where(im.depth < sparse.far_value(dtype), im.color, np.uint32(BG))
    assert np.array_equal(out, expect)
    # a sub-range starting and ending mid-row, and a ROI that is too small drops what lies outside it
    part = sparse.encode(im.color, im.depth, im.roi, 100, 1500)
    assert np.array_equal(sparse.dense(part, BG)[0], expect.reshape(-1)[100:1500])
    tight = sparse.encode(im.color, im.depth, (10, 5, 20, 10))
    assert tight.active == int((im.depth[5:15, 10:30] < sparse.far_value(dtype)).sum())


def test_wire_format_round_trips_and_refuses_garbage():
    (im,) = synthetic_ranks(1, 20, 30, "db", np.uint16, seed=1)
    enc = sparse.encode(im.color, im.depth, im.roi)
    back = sparse.SparseImage.from_bytes(enc.to_bytes().tobytes())
    assert (back.start, back.end) == (enc.start, enc.end)
    assert np.array_equal(back.runs, enc.runs) and np.array_equal(back.color, enc.color)
    assert np.array_equal(back.depth, enc.depth) and back.depth.dtype == np.uint16
    with pytest.raises(ValueError, match="not a sparse image"):
        sparse.SparseImage.from_bytes(enc.to_bytes().tobytes()[:-2])
    with pytest.raises(ValueError, match="shorter than its header"):
        sparse.SparseImage.from_bytes(b"abc")


@pytest.mark.parametrize("dtype", [np.float32, np.uint16])
def test_split_then_merge_equals_dense_depth_min(dtype):
    a, b = synthetic_ranks(2, 41, 47, "db", dtype, seed=5)
    ea = sparse.encode(a.color, a.depth, a.roi)
    eb = sparse.encode(b.color, b.depth, b.roi)
    bounds = [0, 1, 300, 301, 999, 41 * 47]
    for pa, pb in zip(sparse.split(ea, bounds), sparse.split(eb, bounds)):
        pa.check()
        m = sparse.merge(pa, pb)
        m.check()
        ca, da = sparse.dense(pa, BG)
        cb, db = sparse.dense(pb, BG)
        take = db < da  # ties stay with the front image
        cm, dm = sparse.dense(m, BG)
        assert np.array_equal(cm, np.where(take, cb, ca)) and np.array_equal(dm, np.where(take, db, da))
    with pytest.raises(ValueError, match="cannot merge"):
        sparse.merge(sparse.split(ea, bounds)[0], sparse.split(eb, bounds)[1])


def test_merge_keeps_the_front_image_on_equal_depth():
    color_a = np.full((4, 4), 1, np.uint32)
    color_b = np.full((4, 4), 2, np.uint32)
    depth = np.full((4, 4), 7, np.uint16)
    m = sparse.merge(sparse.encode(color_a, depth, (0, 0, 4, 4)), sparse.encode(color_b, depth, (0, 0, 4, 4)))
    assert set(m.color.tolist()) == {1}


def test_rle_shrinks_a_sparse_frame():
    (im,) = synthetic_ranks(1, 120, 160, "2d", np.float32, seed=2)
    enc = sparse.encode(im.color, im.depth, im.roi)
    assert enc.nbytes < im.raw_bytes * (enc.active / im.color.size) * 1.1 + 1024


# ---------------------------------------------------------------------------------------------- schedules


@pytest.mark.parametrize("name", sorted(STRATEGIES))
@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 6, 7, 8, 12, 13, 16, 33])
def test_schedules_partition_the_frame(name, n):
    pixels = 10007
    sched = STRATEGIES[name].schedule(n, pixels)
    starts = [p[1] for p in sched.pieces]
    ends = [p[2] for p in sched.pieces]
    assert starts[0] == 0 and ends[-1] == pixels and starts[1:] == ends[:-1]
    assert len({p[0] for p in sched.pieces}) == len(sched.pieces)
    if name == "direct-send" or n & (n - 1) == 0 or (name == "radix-k" and n <= 8):
        assert len(sched.pieces) == n  # every rank owns a piece (folded and radix-kr remainder ranks do not)
    assert len(sched.pieces) <= n


@pytest.mark.parametrize("name", ["binary-swap", "radix-k"])
@pytest.mark.parametrize("n", [2, 3, 4, 5, 6, 7, 8, 12, 13, 16, 64, 100])
def test_swap_strategies_send_at_most_two_image_sizes(name, n):
    sent, recv, _ = STRATEGIES[name].schedule(n, 1 << 20).traffic()
    assert np.all(sent <= 2 * (1 - 1 / n) + 1e-9)
    if n & (n - 1) == 0:  # no folded or remainder ranks: sent and received together stay within it too
        assert np.all(sent + recv <= 2 * (1 - 1 / n) + 1e-9)


def test_message_patterns_differ_as_they_should():
    n = 16
    msgs = {name: STRATEGIES[name].schedule(n, 1 << 20).traffic()[2] for name in STRATEGIES}
    assert msgs["direct-send"].max() == n - 1
    assert msgs["binary-swap"].max() == 4
    assert msgs["radix-k"].max() == (8 - 1) + (2 - 1)  # 16 = 8 x 2
    assert len(STRATEGIES["radix-k"].schedule(n, 1 << 20, k=4).rounds) == 2


def test_choose_k_follows_icet():
    assert choose_k(5) == 5 and choose_k(16) == 8 and choose_k(24) == 8
    assert choose_k(18) == 6  # 18 % 8 = 2, 18 % 6 = 0
    assert choose_k(13, target=4) == 4  # remainder 1 is the best below 4 too (radix-kr)


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match="k must be an integer"):
        STRATEGIES["radix-k"].schedule(4, 100, k=1)
    with pytest.raises(ValueError, match="takes no options"):
        STRATEGIES["direct-send"].schedule(4, 100, k=3)


# ---------------------------------------------------------------------------------------------- strategies


@pytest.mark.parametrize("name", sorted(STRATEGIES))
@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
@pytest.mark.parametrize("mode", ["db", "2d", "2d-db"])
@pytest.mark.parametrize("dtype", [np.float32, np.uint16])
def test_strategies_equal_the_serial_rule(name, n, mode, dtype):
    images = synthetic_ranks(n, 31, 45, mode, dtype, seed=n)
    frame, stats = composite_threads(name, images, root=n - 1)
    assert np.array_equal(frame, reference_frame(images))
    assert sum(s.bytes_sent for s in stats) == sum(s.bytes_received for s in stats)


@pytest.mark.parametrize("name", sorted(STRATEGIES))
@pytest.mark.parametrize("n", [2, 3, 4, 5])
def test_interlaced_images_give_the_same_frame(name, n):
    images = synthetic_ranks(n, 29, 37, "2d-db", np.uint16, seed=20 + n)
    out = np.zeros((29, 37), np.uint32)
    frame, _ = composite_threads(name, images, root=n // 2, interlace=True)
    assert np.array_equal(frame, reference_frame(images))
    frame2, _ = composite_threads(name, images, out=out, interlace=True, color_transfer="lossless")
    assert frame2 is out and np.array_equal(out, frame)


def test_interlace_order_spreads_rows_and_encode_follows_it():
    order = sparse.interlace_order(10)
    assert sorted(order.tolist()) == list(range(10)) and order[:4].tolist() == [0, 8, 4, 2]
    (im,) = synthetic_ranks(1, 10, 7, "db", np.float32, seed=8)
    enc = sparse.encode(im.color, im.depth, im.roi, row_order=order)
    color, _ = sparse.dense(enc, BG)
    expect = np.where(im.depth < 1, im.color, np.uint32(BG))[order]
    assert np.array_equal(color.reshape(10, 7), expect)
    with pytest.raises(ValueError, match="permutation"):
        sparse.encode(im.color, im.depth, im.roi, row_order=np.zeros(10, np.int64))


def test_interlacing_evens_out_the_pieces():
    # one rank's geometry in a band of rows: without interlacing one piece gets it all
    h, w, n = 64, 64, 4
    depth = np.ones((h, w), np.float32)
    depth[16:32] = 0.5
    color = np.full((h, w), 7, np.uint32)
    bounds = [h * w * i // n for i in range(n + 1)]
    plain = [p.active for p in sparse.split(sparse.encode(color, depth, (0, 16, w, 16)), bounds)]
    mixed = [
        p.active
        for p in sparse.split(
            sparse.encode(color, depth, (0, 16, w, 16), row_order=sparse.interlace_order(h)), bounds
        )
    ]
    assert plain == [0, 16 * w, 0, 0] and mixed == [4 * w] * 4


def test_root_writes_into_the_buffer_it_is_given():
    images = synthetic_ranks(3, 19, 23, "2d-db", np.float32, seed=4)
    out = np.zeros((19, 23), np.uint32)
    results = run_threads(
        3,
        lambda comm: STRATEGIES["binary-swap"].composite(
            comm, images[comm.rank], 1, out=out if comm.rank == 1 else None
        ),
    )
    assert results[1][0] is out and np.array_equal(out, reference_frame(images))
    with pytest.raises(ValueError, match="out must be"):
        composite_threads("direct-send", images[:1], out=np.zeros((19, 23), np.uint16))


def test_radix_k_with_small_k_on_odd_counts():
    for n, k in ((5, 2), (7, 3), (6, 4)):
        images = synthetic_ranks(n, 23, 29, "db", np.uint16, seed=k)
        frame, _ = composite_threads("radix-k", images, k=k)
        assert np.array_equal(frame, reference_frame(images))


def test_full_images_stay_within_the_traffic_target():
    # fully covered frames: the run-length encoding is as large as the dense image, the worst case
    n = 4
    h, w = 32, 48
    rng = np.random.default_rng(0)
    images = [
        RankImage(
            rng.integers(0, 2**32, (h, w), dtype=np.uint32),
            rng.uniform(0, 0.9, (h, w)).astype(np.float32),
            (0, 0, w, h),
            BG,
        )
        for _ in range(n)
    ]
    for name in ("binary-swap", "radix-k"):
        _, stats = composite_threads(name, images)
        header_slack = 256 / images[0].raw_bytes * 4
        assert max(s.image_sizes_exchanged for s in stats) <= 2 * (1 - 1 / n) + header_slack


def test_lossy_gather_keeps_background_exact_and_measures_its_error():
    images = synthetic_ranks(3, 64, 80, "db", np.float32, seed=9)
    # smooth colours, as rendered frames are (random noise is JPEG's worst case)
    yy, xx = np.mgrid[0:64, 0:80]
    smooth = (0xFF << 24) | ((xx * 3) << 16) | ((yy * 3) << 8) | 0x40
    images = [RankImage(smooth.astype(np.uint32), im.depth, im.roi, BG) for im in images]
    exact = reference_frame(images)
    frame, stats = composite_threads("radix-k", images, color_transfer="jpeg85")
    assert stats[0].color_transfer == "jpeg85"
    background = exact == BG
    assert np.array_equal(frame[background], exact[background])
    err = image_error(frame.view(np.uint8).reshape(64, 80, 4), exact.view(np.uint8).reshape(64, 80, 4))
    assert 0 < err.max_diff < 64 and err.psnr > 30
    with pytest.raises(ValueError, match="color_transfer"):
        composite_threads("radix-k", images, color_transfer="jpeg1")


def test_knob_lists_the_lossy_levels():
    knob = knobs.BY_NAME["color_transfer"]
    assert knob.default == "lossless" and set(knobs.JPEG_QUALITY) < set(knob.choices)


def test_a_failing_rank_aborts_the_others():
    def body(comm):
        if comm.rank == 1:
            raise RuntimeError("rank 1 broke")
        comm.recv_bytes(1, 5)

    with pytest.raises(RuntimeError, match="rank 1 broke"):
        run_threads(3, body, timeout_s=20)
    with pytest.raises(CommAborted):
        run_threads(2, lambda comm: comm.abort(3, "stop") if comm.rank == 0 else comm.barrier())


def test_without_mpi4py_the_error_is_one_line_saying_what_to_install(monkeypatch):
    import sys

    from parrender.cluster.comm import MPICommunicator, MPIUnavailable

    monkeypatch.setitem(sys.modules, "mpi4py", None)  # import mpi4py now raises ImportError
    with pytest.raises(MPIUnavailable) as info:
        MPICommunicator()
    assert "pip install 'parrender[mpi]'" in str(info.value) and "\n" not in str(info.value)


def test_in_process_sends_copy_and_check_sizes():
    def body(comm):
        if comm.rank == 0:
            a = np.arange(6, dtype=np.int32)
            comm.send(a, 1, 3)
            a[:] = -1  # the receiver must see the values at the time of the send
            comm.isend(np.zeros(2, np.float64), 1, 4).wait()
            return None
        got = np.empty(6, np.int32)
        comm.recv(got, 0, 3)
        req = comm.irecv(np.empty(3, np.float64), 0, 4)
        with pytest.raises(ValueError, match="has 16 bytes, buffer 24"):
            req.wait()
        return got

    assert run_threads(2, body)[1].tolist() == list(range(6))


def test_a_received_piece_with_bad_runs_is_refused_before_any_kernel_reads_it():
    from parrender.cluster.compositing.exchange import _received

    (im,) = synthetic_ranks(1, 8, 9, "db", np.float32, seed=2)
    enc = sparse.encode(im.color, im.depth, im.roi)
    good = enc.to_bytes()
    assert _received(good.tobytes(), 0, 72, 3).active == enc.active
    with pytest.raises(ValueError, match="rank 3 sent pixels"):
        _received(good.tobytes(), 0, 50, 3)
    bad = good.copy()
    bad[48:52] = np.frombuffer(np.int32(1000).tobytes(), np.uint8)  # first run's background length
    with pytest.raises(ValueError, match="rank 3: sparse image runs do not add up"):
        _received(bad.tobytes(), 0, 72, 3)
