"""Benchmark the compositing kernel against memcpy bandwidth measured in the same run.

Usage::

    python scripts/bench_compositing.py [--width 1920] [--height 1080] [--repeats 15] [--depth float32|uint16|both]

Cases (all at the given frame size, medians of ``--repeats`` runs after one warm-up):

* DB depth compositing of K = 2, 4, 8 full-frame layers (ROI = whole frame, random depths),
  single-threaded, with float32 depth and/or unorm16 (uint16) depth (``--depth``; the engine's
  ``depth_transfer``). The kernel must read K * (4 + d) * W * H bytes (colour + depth of every
  layer, d = 4 or 2 bytes); the baseline is ``np.copyto`` of a buffer of exactly that many bytes.
  GB/s is those bytes over the time, and the ratio is kernel GB/s / memcpy GB/s (target >= 70%).
* 2D assembly of 4 tiles (2 x 2, copy only): 4 * W * H bytes read, against memcpy of as many.
* Upscaling (``resolution_scale``) of a render at 0.75 and 0.5 of the frame size to the frame,
  bilinear and nearest: 4 * W * H bytes written, against memcpy of as many.
* The same cases split between two pooled Python threads by row halves (the kernel releases the
  GIL), with the speed-up over one thread, next to the same split of the memcpy (what the machine's
  memory system allows two threads).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from parrender.parallel.compositing.direct_send import split_rows
from parrender.parallel.compositing.kernels import quantize_depth_unorm16
from parrender.parallel.compositing.tables import CompositeTables, composite
from parrender.parallel.compositing.upscale import upscale, upscale_tables
from parrender.parallel.pixels import pack_rgba


def median_times(fns, repeats: int) -> list[float]:
    """Median wall time of each of ``fns`` over ``repeats`` rounds, after one untimed warm-up.

    The callables run interleaved, round by round, so that load from other processes on a shared
    machine hits kernel and baseline alike and the ratio stays meaningful.
    """
    for fn in fns:
        fn()
    times = [[] for _ in fns]
    for _ in range(repeats):
        for fn, ts in zip(fns, times):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
    return [statistics.median(ts) for ts in times]


_POOL = ThreadPoolExecutor(max_workers=2)


def threaded(fn_rows, height: int, n_threads: int = 2):
    """A callable running ``fn_rows((r0, r1))`` on ``n_threads`` pooled threads, one row band each
    (a persistent pool, so thread start-up is not timed)."""
    bands = split_rows(height, n_threads)

    def run():
        for f in [_POOL.submit(fn_rows, b) for b in bands]:
            f.result()

    return run


def memcpy_rows_fn(nbytes: int):
    """``fn_rows`` for a memcpy split like an image: copies the byte range of each row band."""
    src = np.ones(nbytes, dtype=np.uint8)
    dst = np.ones(nbytes, dtype=np.uint8)

    def fn_rows(rows, height):
        a, b = (0, height) if rows is None else rows
        lo, hi = a * nbytes // height, b * nbytes // height
        np.copyto(dst[lo:hi], src[lo:hi])

    return fn_rows


def gbs(nbytes: int, seconds: float) -> float:
    return nbytes / seconds / 1e9


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--width", type=int, default=1920)
    p.add_argument("--height", type=int, default=1080)
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument(
        "--depth",
        choices=("float32", "uint16", "both"),
        default="both",
        help="depth layer dtype of the DB cases (default both)",
    )
    args = p.parse_args(argv)
    W, H, R = args.width, args.height, args.repeats
    if R < 5:
        p.error("--repeats must be >= 5")
    rng = np.random.default_rng(1)
    bg = pack_rgba(0, 0, 0, 255)
    out = np.zeros((H, W), dtype=np.uint32)
    print(
        f"frame {W}x{H}, median of {R} runs after warm-up; {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.2f} (other processes skew the 2-thread figures)"
    )
    print(
        "GB/s = bytes the kernel must read / time; memcpy = np.copyto of that many bytes (reads and "
        "writes them)"
    )
    print(
        f"{'case':<24}{'MB':>6}{'kernel ms':>10}{'GB/s':>7}{'memcpy':>8}{'ratio':>7}"
        f"{'2thr ms':>9}{'speedup':>8}{'memcpy 2thr':>12}"
    )

    def report(name, nbytes, fn_rows):
        mc = memcpy_rows_fn(nbytes)
        t1, tm, t2, tm2 = median_times(
            [
                lambda: fn_rows(None),
                lambda: mc(None, H),
                threaded(fn_rows, H),
                threaded(lambda rows: mc(rows, H), H),
            ],
            R,
        )
        k, m = gbs(nbytes, t1), gbs(nbytes, tm)
        print(
            f"{name:<24}{nbytes / 1e6:>6.0f}{t1 * 1e3:>10.2f}{k:>7.2f}{m:>8.2f}{k / m:>7.0%}"
            f"{t2 * 1e3:>9.2f}{t1 / t2:>7.2f}x{tm / tm2:>11.2f}x"
        )

    dtypes = ("float32", "uint16") if args.depth == "both" else (args.depth,)
    for K in (2, 4, 8):
        for dtype in dtypes:
            tables = CompositeTables.from_lists([(0, 0, W, H)], [list(range(K))], out_shape=(H, W))
            color = rng.integers(0, 2**32, size=(K, W * H), dtype=np.uint32)
            depth = rng.random(size=(K, W * H), dtype=np.float32)
            if dtype == "uint16":
                quantized = np.empty((K, W * H), dtype=np.uint16)
                for k in range(K):
                    quantize_depth_unorm16(depth[k], quantized[k])
                depth = quantized
            slots = np.arange(K, dtype=np.int64)
            rois = np.tile(np.array([0, 0, W, H], dtype=np.int64), (K, 1))
            composite(tables, out, color, depth, slots, rois, bg)  # compile + validate once

            def fn_rows(rows, tables=tables, color=color, depth=depth, slots=slots, rois=rois):
                composite(tables, out, color, depth, slots, rois, bg, rows, check=False)

            name = f"DB {'f32' if dtype == 'float32' else 'u16'}, {K} layers"
            report(name, K * (4 + depth.itemsize) * W * H, fn_rows)
            del color, depth

    # 2D: 2 x 2 tiles, each its own task without depth, ROI = its tile.
    xs, ys = split_rows(W, 2), split_rows(H, 2)
    rects = [(x0, y0, x1 - x0, y1 - y0) for (y0, y1) in ys for (x0, x1) in xs]
    tables = CompositeTables.from_lists(rects, [[i] for i in range(4)], out_shape=(H, W))
    S = max(w * h for (_, _, w, h) in rects)
    color = rng.integers(0, 2**32, size=(4, S), dtype=np.uint32)
    slots = np.full(4, -1, dtype=np.int64)
    rois = np.array(rects, dtype=np.int64)
    composite(tables, out, color, None, slots, rois, bg)

    def fn_rows_2d(rows):
        composite(tables, out, color, None, slots, rois, bg, rows, check=False)

    report("2D assembly, 4 tiles", 4 * W * H, fn_rows_2d)

    final = np.zeros((H, W), dtype=np.uint32)
    for scale in (0.75, 0.5):
        sw, sh = max(1, int(scale * W + 0.5)), max(1, int(scale * H + 0.5))
        src = rng.integers(0, 2**32, size=(sh, sw), dtype=np.uint32)
        up = upscale_tables([((0, 0, sw, sh), (0, 0, W, H))], (sw, sh), (W, H))
        for bilinear in (True, False):
            upscale(final, src, up, bilinear)  # compile once

            def fn_rows_up(rows, src=src, up=up, bilinear=bilinear):
                upscale(final, src, up, bilinear, rows)

            report(f"upscale {scale:g} {'bilinear' if bilinear else 'nearest'}", 4 * W * H, fn_rows_up)


if __name__ == "__main__":
    main()
