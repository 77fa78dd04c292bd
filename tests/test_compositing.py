"""Tests for parrender.parallel.compositing: the numba kernel against the numpy reference, the
tables, and the strategies' row ownership."""

from __future__ import annotations

import itertools
import pickle
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from parrender.decomp.share import ANAGLYPH_LEFT_MASK, ANAGLYPH_RIGHT_MASK, FULL_MASK
from parrender.parallel.compositing.direct_send import split_rows
from parrender.parallel.compositing.kernels import composite_rows
from parrender.parallel.compositing.reference import composite_reference
from parrender.parallel.compositing.registry import STRATEGIES
from parrender.parallel.compositing.tables import CompositeTables, FrameComposite, composite
from parrender.parallel.pixels import pack_rgba, unpack_rgba

REPO = Path(__file__).resolve().parents[1]
BG = int(pack_rgba(10, 20, 30, 255))


def run_both(tables, out0, color, depth, slots, rois, bg=BG, rows=None):
    """Composite with the kernel (through ``composite``) and the reference; return both images."""
    slots = np.asarray(slots, dtype=np.int64)
    rois = np.asarray(rois, dtype=np.int64).reshape(-1, 4)
    got = out0.copy()
    composite(tables, got, color, depth, slots, rois, bg, rows)
    want = out0.copy()
    r0, r1 = (0, out0.shape[0]) if rows is None else rows
    d = np.zeros((0, 1), np.float32) if depth is None else depth
    composite_reference(
        want,
        color,
        d,
        tables.rects,
        tables.offsets,
        tables.masks,
        tables.task_ptr,
        tables.tasks,
        slots,
        rois,
        bg,
        r0,
        r1,
    )
    return got, want


def pack_layer(full_image: np.ndarray, roi, size: int, fill) -> np.ndarray:
    """Pack the ROI of an eye-sized image into a slot of ``size`` entries, garbage after it."""
    x, y, w, h = roi
    slot = np.full(size, fill, dtype=full_image.dtype)
    slot[: w * h] = full_image[y : y + h, x : x + w].ravel()
    return slot


# ----------------------------------------------------------------------------------------------
# random cases
# ----------------------------------------------------------------------------------------------


@st.composite
def cuts(draw, n: int) -> list[int]:
    """Sorted cut points 0 = c0 < c1 < ... < ck = n."""
    inner = draw(st.sets(st.integers(1, n - 1), max_size=min(3, n - 1))) if n > 1 else set()
    return [0, *sorted(inner), n]


@st.composite
def scenes(draw):
    """A random compositing case: regions tiling one or two eye images, 1..8 tasks with random
    (possibly empty or 1-pixel) ROIs, depths drawn from a tiny set so ties are common, random
    offsets (mono, side-by-side) or anaglyph masks, and a random prior output image."""
    W = draw(st.integers(1, 12))
    H = draw(st.integers(1, 9))
    T = draw(st.integers(1, 8))
    layout = draw(st.sampled_from(["mono", "side-by-side", "anaglyph"]))
    eyes = 1 if layout == "mono" else 2
    has_depth = draw(st.lists(st.booleans(), min_size=T, max_size=T))
    depth_tasks = [t for t in range(T) if has_depth[t]]
    copy_tasks = [t for t in range(T) if not has_depth[t]]

    rects, offsets, masks, tasks = [], [], [], []
    for eye in range(eyes):
        xs, ys = draw(cuts(W)), draw(cuts(H))
        for y0, y1 in itertools.pairwise(ys):
            for x0, x1 in itertools.pairwise(xs):
                rects.append((x0, y0, x1 - x0, y1 - y0))
                offsets.append((eye * W, 0) if layout == "side-by-side" else (0, 0))
                masks.append(
                    {
                        "mono": FULL_MASK,
                        "side-by-side": FULL_MASK,
                        "anaglyph": (ANAGLYPH_LEFT_MASK, ANAGLYPH_RIGHT_MASK)[eye],
                    }[layout]
                )
                kind = draw(st.sampled_from(["depth", "copy", "none"]))
                if kind == "copy" and copy_tasks:
                    tasks.append([draw(st.sampled_from(copy_tasks))])
                elif kind != "none" and depth_tasks:
                    sub = draw(st.lists(st.sampled_from(depth_tasks), unique=True, max_size=len(depth_tasks)))
                    tasks.append(sub)
                else:
                    tasks.append([])
    # Output a little larger than needed, so untouched pixels are checked too.
    used_w = W * (2 if layout == "side-by-side" else 1)
    out_w = used_w + draw(st.integers(0, 2))
    out_h = H + draw(st.integers(0, 2))
    # Optionally shift everything inside the larger output.
    dx, dy = draw(st.integers(0, out_w - used_w)), draw(st.integers(0, out_h - H))
    offsets = [(ox + dx, oy + dy) for ox, oy in offsets]
    tables = CompositeTables.from_lists(
        rects,
        tasks,
        offsets,
        masks,
        n_tasks=T,
        out_shape=(out_h, out_w),
        task_depth_slot=[-1 if not d else 0 for d in has_depth],
    )

    rois = []
    for _ in range(T):
        kind = draw(st.sampled_from(["full", "random", "empty", "pixel"]))
        if kind == "full":
            rois.append((0, 0, W, H))
        elif kind == "empty":
            size = draw(st.sampled_from([(0, 0), (0, 1), (1, 0)]))
            rois.append((draw(st.integers(0, W)), draw(st.integers(0, H)), *size))
        elif kind == "pixel":
            rois.append((draw(st.integers(0, W - 1)), draw(st.integers(0, H - 1)), 1, 1))
        else:
            x0 = draw(st.integers(0, W - 1))
            y0 = draw(st.integers(0, H - 1))
            rois.append((x0, y0, draw(st.integers(1, W - x0)), draw(st.integers(1, H - y0))))
    seed = draw(st.integers(0, 2**32 - 1))
    bg = draw(st.sampled_from([0, BG, 0xFFFFFFFF]))
    return tables, np.array(rois, dtype=np.int64), has_depth, seed, bg


def materialize(tables, rois, has_depth, seed):
    """Random layer contents for a scene: packed colour slots with garbage past each ROI, depth
    slots (in a shuffled slot order) with values in {0, .25, .5, 1} so ties are frequent, and a
    random prior output image."""
    rng = np.random.default_rng(seed)
    T = len(rois)
    W = max(int(r[0] + r[2]) for r in list(rois) + [np.array([0, 0, 1, 1])]) + 1
    H = max(int(r[1] + r[3]) for r in list(rois) + [np.array([0, 0, 1, 1])]) + 1
    S = W * H + 3
    color = np.empty((T, S), dtype=np.uint32)
    depth_tasks = [t for t in range(T) if has_depth[t]]
    perm = rng.permutation(len(depth_tasks))
    slots = np.full(T, -1, dtype=np.int64)
    for i, t in enumerate(depth_tasks):
        slots[t] = perm[i]
    depth = np.empty((len(depth_tasks), S), dtype=np.float32)
    for t in range(T):
        img = rng.integers(0, 2**32, size=(H, W), dtype=np.uint32)
        color[t] = pack_layer(img, rois[t], S, 0xDEADBEEF)
        if slots[t] >= 0:
            dimg = rng.choice(np.float32([0.0, 0.25, 0.5, 1.0]), size=(H, W)).astype(np.float32)
            depth[slots[t]] = pack_layer(dimg, rois[t], S, -5.0)  # garbage that would always win
    out0 = rng.integers(0, 2**32, size=tables.out_shape, dtype=np.uint32)
    return color, (depth if depth_tasks else None), slots, out0


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes())
def test_random_scenes_match_reference(scene):
    tables, rois, has_depth, seed, bg = scene
    color, depth, slots, out0 = materialize(tables, rois, has_depth, seed)
    got, want = run_both(tables, out0, color, depth, slots, rois, bg)
    np.testing.assert_array_equal(got, want)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes(), st.data())
def test_row_splits_in_any_order_equal_one_call(scene, data):
    tables, rois, has_depth, seed, bg = scene
    color, depth, slots, out0 = materialize(tables, rois, has_depth, seed)
    whole = out0.copy()
    composite(tables, whole, color, depth, slots, rois, bg)
    H = out0.shape[0]
    inner = data.draw(st.lists(st.integers(0, H), max_size=4))
    edges = sorted({0, H, *inner})
    bands = list(itertools.pairwise(edges))
    order = data.draw(st.permutations(bands))
    split = out0.copy()
    for band in order:
        composite(tables, split, color, depth, slots, rois, bg, band)
    np.testing.assert_array_equal(split, whole)


# ----------------------------------------------------------------------------------------------
# targeted cases
# ----------------------------------------------------------------------------------------------


def full_frame_db(W, H, depths, colors):
    """K full-frame depth layers in one region covering a W x H image."""
    K = len(depths)
    tables = CompositeTables.from_lists([(0, 0, W, H)], [list(range(K))], out_shape=(H, W))
    color = np.stack(
        [np.full(W * H, c, np.uint32) if np.isscalar(c) else np.asarray(c, np.uint32).ravel() for c in colors]
    )
    depth = np.stack(
        [
            np.full(W * H, d, np.float32) if np.isscalar(d) else np.asarray(d, np.float32).ravel()
            for d in depths
        ]
    )
    rois = np.tile([0, 0, W, H], (K, 1))
    return tables, color, depth, np.arange(K), rois


@pytest.mark.parametrize("K", [2, 3, 5])
def test_tie_break_earlier_task_wins(K):
    W, H = 7, 3
    tables, color, depth, slots, rois = full_frame_db(W, H, [0.5] * K, [100 + k for k in range(K)])
    out = np.zeros((H, W), np.uint32)
    composite(tables, out, color, depth, slots, rois, BG)
    assert np.all(out == 100)
    # Reversing the region's task order makes the other end win.
    rev = CompositeTables.from_lists([(0, 0, W, H)], [list(range(K))[::-1]], out_shape=(H, W))
    composite(rev, out, color, depth, slots, rois, BG)
    assert np.all(out == 100 + K - 1)


def test_strictly_nearer_wins_and_far_plane_is_background():
    W, H = 5, 2
    d0 = np.array([[0.2, 0.5, 1.0, 0.7, 1.0], [0.1, 0.9, 0.3, 0.3, 1.0]])
    d1 = np.array([[0.3, 0.4, 1.0, 0.6, 0.999], [0.1, 0.8, 0.2, 0.4, 1.0]])
    tables, color, depth, slots, rois = full_frame_db(W, H, [d0, d1], [1, 2])
    out = np.zeros((H, W), np.uint32)
    composite(tables, out, color, depth, slots, rois, BG)
    want = np.array([[1, 2, BG, 2, 2], [1, 2, 2, 1, BG]], dtype=np.uint32)
    np.testing.assert_array_equal(out, want)


def test_single_depth_layer_far_pixels_become_background():
    W, H = 4, 1
    tables, color, depth, slots, rois = full_frame_db(W, H, [np.array([0.0, 1.0, 0.5, 1.0])], [7])
    out = np.zeros((H, W), np.uint32)
    composite(tables, out, color, depth, slots, rois, BG)
    np.testing.assert_array_equal(out[0], [7, BG, 7, BG])


def test_background_outside_rois():
    W, H = 6, 5
    tables = CompositeTables.from_lists([(0, 0, W, H)], [[0, 1]], out_shape=(H, W))
    rois = np.array([[1, 1, 2, 2], [4, 3, 1, 1]])
    color = np.zeros((2, W * H), np.uint32)
    color[0, :4] = [11, 12, 13, 14]
    color[1, :1] = [21]
    depth = np.zeros((2, W * H), np.float32)
    out = np.full((H, W), 999, np.uint32)
    composite(tables, out, color, depth, [0, 1], rois, BG)
    want = np.full((H, W), BG, np.uint32)
    want[1:3, 1:3] = [[11, 12], [13, 14]]
    want[3, 4] = 21
    np.testing.assert_array_equal(out, want)
    # Empty ROIs: the whole region is background.
    composite(tables, out, color, depth, [0, 1], np.array([[0, 0, 0, 3], [2, 2, 4, 0]]), BG)
    assert np.all(out == BG)


def test_2d_tile_assembly_copies_each_tile():
    W, H = 8, 6
    rng = np.random.default_rng(3)
    img = rng.integers(0, 2**32, size=(H, W), dtype=np.uint32)
    xs, ys = split_rows(W, 2), split_rows(H, 3)
    rects = [(x0, y0, x1 - x0, y1 - y0) for (y0, y1) in ys for (x0, x1) in xs]
    tables = CompositeTables.from_lists(
        rects, [[i] for i in range(len(rects))], out_shape=(H, W), task_depth_slot=[-1] * len(rects)
    )
    S = max(w * h for (_, _, w, h) in rects)
    color = np.stack([pack_layer(img, r, S, 0) for r in rects])
    out = np.zeros((H, W), np.uint32)
    composite(tables, out, color, None, [-1] * len(rects), rects, BG)
    np.testing.assert_array_equal(out, img)


def test_copy_task_partial_roi_and_region_clipping():
    # A copy task whose ROI overhangs the region on the left and stops short on the right.
    W, H = 10, 3
    rng = np.random.default_rng(4)
    img = rng.integers(0, 2**32, size=(H, W), dtype=np.uint32)
    roi = (1, 0, 6, 2)
    tables = CompositeTables.from_lists([(3, 0, 6, 3)], [[0]], out_shape=(H, W))
    color = pack_layer(img, roi, 20, 0)[None]
    out0 = np.full((H, W), 5, np.uint32)
    got, want = run_both(tables, out0, color, None, [-1], [roi])
    np.testing.assert_array_equal(got, want)
    assert np.all(got[:, :3] == 5) and np.all(got[:, 9:] == 5)
    np.testing.assert_array_equal(got[:2, 3:7], img[:2, 3:7])
    assert np.all(got[:2, 7:9] == BG) and np.all(got[2, 3:9] == BG)


def test_side_by_side_offsets():
    W, H = 5, 4
    rng = np.random.default_rng(5)
    left, right = (rng.integers(0, 2**32, size=(H, W), dtype=np.uint32) for _ in range(2))
    tables = CompositeTables.from_lists(
        [(0, 0, W, H), (0, 0, W, H)],
        [[0], [1]],
        [(0, 0), (W, 0)],
        out_shape=(H, 2 * W),
        task_depth_slot=[-1, -1],
    )
    color = np.stack([left.ravel(), right.ravel()])
    out = np.zeros((H, 2 * W), np.uint32)
    composite(tables, out, color, None, [-1, -1], [(0, 0, W, H)] * 2, BG)
    np.testing.assert_array_equal(out[:, :W], left)
    np.testing.assert_array_equal(out[:, W:], right)


def test_anaglyph_masks_merge_channels():
    W, H = 4, 3
    L = int(pack_rgba(200, 1, 2, 255))
    R = int(pack_rgba(3, 150, 160, 7))
    tables = CompositeTables.from_lists(
        [(0, 0, W, H), (0, 0, W, H)],
        [[0], [1]],
        [(0, 0), (0, 0)],
        [ANAGLYPH_LEFT_MASK, ANAGLYPH_RIGHT_MASK],
        out_shape=(H, W),
    )
    color = np.array([[L] * (W * H), [R] * (W * H)], np.uint32)
    depth = np.zeros((2, W * H), np.float32)
    out = np.zeros((H, W), np.uint32)
    composite(tables, out, color, depth, [0, 1], [(0, 0, W, H)] * 2, BG)
    assert {unpack_rgba(p) for p in out.ravel()} == {(200, 150, 160, 255)}
    # Rows split between two callers, right eye first: same image.
    out2 = np.zeros((H, W), np.uint32)
    for rows in ((2, 3), (0, 2)):
        composite(tables, out2, color, depth, [0, 1], [(0, 0, W, H)] * 2, BG, rows)
    np.testing.assert_array_equal(out2, out)


def test_mask_preserves_other_channels_of_prior_output():
    W, H = 3, 2
    tables = CompositeTables.from_lists([(0, 0, W, H)], [[]], masks=[0x0000FF00], out_shape=(H, W))
    out = np.full((H, W), 0x11223344, np.uint32)
    composite(
        tables, out, np.zeros((0, 1), np.uint32), None, np.zeros(0, np.int64), np.zeros((0, 4)), 0xAABBCCDD
    )
    assert np.all(out == 0x1122CC44)


def test_one_pixel_wide_regions():
    W, H = 5, 4
    rects = [(x, 0, 1, H) for x in range(W)]
    tables = CompositeTables.from_lists(rects, [[0, 1]] * W, out_shape=(H, W))
    rng = np.random.default_rng(6)
    rois = np.array([[0, 0, W, H], [2, 1, 3, 2]])
    color = rng.integers(0, 2**32, size=(2, W * H), dtype=np.uint32)
    depth = rng.choice(np.float32([0, 0.5, 1]), size=(2, W * H)).astype(np.float32)
    got, want = run_both(tables, np.zeros((H, W), np.uint32), color, depth, [0, 1], rois)
    np.testing.assert_array_equal(got, want)


def test_rows_outside_output_are_clamped():
    W, H = 3, 3
    tables, color, depth, slots, rois = full_frame_db(W, H, [0.5], [9])
    out = np.zeros((H, W), np.uint32)
    composite(tables, out, color, depth, slots, rois, BG, (-5, 100))
    assert np.all(out == 9)
    out[:] = 0
    composite(tables, out, color, depth, slots, rois, BG, (2, 2))
    assert np.all(out == 0)


def test_raw_kernel_entry_point():
    W, H = 4, 2
    tables, color, depth, slots, rois = full_frame_db(W, H, [0.5, 0.25], [1, 2])
    out = np.zeros((H, W), np.uint32)
    composite_rows(
        out,
        color,
        depth,
        tables.rects,
        tables.offsets,
        tables.masks,
        tables.task_ptr,
        tables.tasks,
        slots.astype(np.int64),
        rois.astype(np.int64),
        np.uint32(BG),
        0,
        H,
    )
    assert np.all(out == 2)


# ----------------------------------------------------------------------------------------------
# validation and helpers
# ----------------------------------------------------------------------------------------------


def test_tables_validation():
    with pytest.raises(ValueError, match="outside"):
        CompositeTables.from_lists([(0, 0, 5, 5)], [[0]], [(1, 0)], out_shape=(5, 5))
    with pytest.raises(ValueError, match="overlap"):
        CompositeTables.from_lists([(0, 0, 4, 4), (2, 2, 4, 4)], [[0], [1]], out_shape=(8, 8))
    # Overlap with disjoint masks is the anaglyph case and is fine.
    CompositeTables.from_lists(
        [(0, 0, 4, 4), (0, 0, 4, 4)],
        [[0], [1]],
        masks=[ANAGLYPH_LEFT_MASK, ANAGLYPH_RIGHT_MASK],
        out_shape=(4, 4),
    )
    with pytest.raises(ValueError, match="no depth"):
        CompositeTables.from_lists([(0, 0, 4, 4)], [[0, 1]], task_depth_slot=[-1, 0])
    with pytest.raises(ValueError, match="task indices"):
        CompositeTables.from_lists([(0, 0, 4, 4)], [[2]], n_tasks=2)
    with pytest.raises(ValueError, match=">= 0"):
        CompositeTables.from_lists([(0, 0, -1, 4)], [[0]])
    with pytest.raises(ValueError, match="uint32"):
        CompositeTables.from_lists([(0, 0, 4, 4)], [[0]], masks=[1 << 32])
    t = CompositeTables.from_lists([(0, 0, 4, 4)], [[1, 0]])
    assert t.n_tasks == 2 and list(t.region_task_list(0)) == [1, 0] and t.n_regions == 1
    assert not t.rects.flags.writeable
    assert list(t.kernel_arrays()) == [
        "region_rects",
        "region_offsets",
        "region_masks",
        "region_task_ptr",
        "region_tasks",
    ]


def test_tables_pickle_round_trip_stays_read_only():
    t = CompositeTables.from_lists(
        [(0, 0, 4, 4), (0, 0, 4, 4)], [[0, 1], [2]], [(0, 0), (4, 0)], out_shape=(4, 8)
    )
    u = pickle.loads(pickle.dumps(t))
    for name in ("rects", "offsets", "masks", "task_ptr", "tasks"):
        np.testing.assert_array_equal(getattr(u, name), getattr(t, name))
        assert getattr(u, name).dtype == getattr(t, name).dtype
        assert not getattr(u, name).flags.writeable
    assert (u.n_tasks, u.out_shape) == (t.n_tasks, t.out_shape)


def test_two_threads_on_row_halves_equal_one_call():
    W, H, K = 64, 50, 3
    rng = np.random.default_rng(7)
    tables = CompositeTables.from_lists([(0, 0, W, H)], [list(range(K))], out_shape=(H, W))
    color = rng.integers(0, 2**32, size=(K, W * H), dtype=np.uint32)
    depth = rng.random(size=(K, W * H), dtype=np.float32)
    rois = np.tile([0, 0, W, H], (K, 1))
    whole = np.zeros((H, W), np.uint32)
    composite(tables, whole, color, depth, np.arange(K), rois, BG)
    out = np.zeros((H, W), np.uint32)
    ths = [
        threading.Thread(target=composite, args=(tables, out, color, depth, np.arange(K), rois, BG, band))
        for band in split_rows(H, 2)
    ]
    for t in ths:
        t.start()
    for t in ths:
        t.join()
    np.testing.assert_array_equal(out, whole)


def test_composite_validation():
    W, H = 4, 4
    tables, color, depth, slots, rois = full_frame_db(W, H, [0.5, 0.5], [1, 2])
    out = np.zeros((H, W), np.uint32)
    with pytest.raises(ValueError, match="out"):
        composite(tables, out.astype(np.int32), color, depth, slots, rois)
    with pytest.raises(ValueError, match="out has shape"):
        composite(tables, np.zeros((H, W + 1), np.uint32), color, depth, slots, rois)
    with pytest.raises(ValueError, match="colour slot"):
        composite(tables, out, color, depth, slots, np.tile([0, 0, W + 1, H], (2, 1)))
    with pytest.raises(ValueError, match="depth slots"):
        composite(tables, out, color, depth, [0, 2], rois)
    with pytest.raises(ValueError, match="layers_depth"):
        composite(tables, out, color, depth.astype(np.float64), slots, rois)
    with pytest.raises(ValueError, match="no depth"):
        composite(tables, out, color, depth, [-1, 0], rois)


def test_pack_and_split_helpers():
    p = pack_rgba(1, 2, 3, 4)
    assert p.dtype == np.uint32 and int(p) == 0x04030201
    assert unpack_rgba(p) == (1, 2, 3, 4)
    # Little-endian view: R is the first byte in memory.
    assert bytes(np.array([p]).view(np.uint8)) == b"\x01\x02\x03\x04"
    with pytest.raises(ValueError):
        pack_rgba(256, 0, 0)
    assert split_rows(10, 3) == [(0, 3), (3, 6), (6, 10)]
    assert split_rows(2, 4) == [(0, 0), (0, 1), (1, 1), (1, 2)]
    for h in range(20):
        for n in range(1, 6):
            bands = split_rows(h, n)
            assert bands[0][0] == 0 and bands[-1][1] == h
            assert all(a[1] == b[0] for a, b in itertools.pairwise(bands))


# ----------------------------------------------------------------------------------------------
# numba compilation
# ----------------------------------------------------------------------------------------------


class _Memory:
    """The three arrays of a ``FrameMemory`` that compositing reads and writes."""

    def __init__(self, output, layers_color, layers_depth):
        self.output, self.layers_color, self.layers_depth = output, layers_color, layers_depth


def test_frame_composite_round_trip_and_bands():
    W, H = 6, 5
    tables, color, depth, slots, rois = full_frame_db(W, H, [0.5, 0.25], [1, 2])
    job = pickle.loads(pickle.dumps(FrameComposite(tables, slots, BG)))
    assert not job.depth_slots.flags.writeable and not job.tables.rects.flags.writeable
    with pytest.raises(ValueError, match="no depth"):
        FrameComposite(tables, [-1, 0], BG)
    memory = _Memory(np.zeros((H, W), np.uint32), color, depth)
    rois = rois.astype(np.int64)
    # every strategy's split of the rows between workers and master composites each row once
    for strategy in STRATEGIES.values():
        memory.output[...] = 0
        for worker in range(3):
            job.run(memory, rois, strategy.worker_rows(worker, 3, H))
        job.run(memory, rois, strategy.master_rows(3, H))
        assert np.all(memory.output == 2), strategy.name
    assert job.run(memory, rois, (2, 2)) == 0.0


def test_kernel_is_cached_and_nogil():
    from numba.core.caching import NullCache

    assert composite_rows.targetoptions.get("nogil") is True
    assert not isinstance(composite_rows._cache, NullCache)
    tables, color, depth, slots, rois = full_frame_db(2, 2, [0.5], [1])
    composite(tables, np.zeros((2, 2), np.uint32), color, depth, slots, rois)
    assert composite_rows.signatures


def test_fresh_process_loads_kernel_from_cache():
    # What a spawned worker does: import, call, and find machine code in the on-disk cache.
    tables, color, depth, slots, rois = full_frame_db(2, 2, [0.5], [1])
    composite(tables, np.zeros((2, 2), np.uint32), color, depth, slots, rois)  # ensure cache written
    code = textwrap.dedent("""
        import numpy as np
        from parrender.parallel.compositing.kernels import composite_rows
        from parrender.parallel.compositing.tables import CompositeTables, composite
        t = CompositeTables.from_lists([(0, 0, 2, 2)], [[0]], out_shape=(2, 2))
        composite(t, np.zeros((2, 2), np.uint32), np.ones((1, 4), np.uint32), np.zeros((1, 4), np.float32),
                  [0], [(0, 0, 2, 2)])
        print(sum(composite_rows.stats.cache_hits.values()), sum(composite_rows.stats.cache_misses.values()))
    """)
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    hits, misses = (int(v) for v in res.stdout.split())
    assert hits >= 1 and misses == 0
