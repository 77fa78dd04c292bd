"""Anti-aliasing in one context: cost and error of N jittered samples, and where the ground truth converges.

For each N the frame is rendered N times at ``sample_offsets(N)`` and accumulated
(``render.accumulate``), exactly as ``parrender render --aa N`` does; the error is against a
``--truth`` sample (default 256) accumulation of the same camera, the time is per displayed frame
(median over ``--rounds`` interleaved rounds: N = 1, 4, ... then again). It also times the
accumulator itself (add one frame, resolve the mean) at the frame size.

    python scripts/bench_aa.py [MODEL] [--size 1280x720] [--rounds 3] [--truth 256] [--frames 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from parrender.commands.args import parse_size
from parrender.measure.quality import image_error, pooled_error
from parrender.mesh.model import load_model
from parrender.render.accumulate import Accumulator, render_accumulated
from parrender.render.camera import fit_distance, spin_camera
from parrender.render.single import render_frame

COUNTS = (1, 2, 4, 8, 16, 32, 64)


def main() -> None:
    """Print per-N frame time and PSNR against the truth, then the accumulator's own cost."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", nargs="?", default=None, help="model (default: the default asteroid)")
    parser.add_argument("--size", type=parse_size, default=(1280, 720))
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--truth", type=int, default=256)
    parser.add_argument("--frames", type=int, default=3, help="cameras (spin frames 0, 30, 60, ...)")
    args = parser.parse_args()
    model = load_model(args.model)
    tree = model.tree
    distance = fit_distance(tree, args.size[0] / args.size[1])
    cameras = [spin_camera(30 * k, distance=distance) for k in range(args.frames)]

    def accumulated(camera, n):
        image, _ = render_accumulated(lambda j: render_frame(tree, camera, size=args.size, jitter=j).color, n)
        return image.copy()

    render_frame(tree, cameras[0], size=args.size)  # context, upload, shader compile
    truths = [accumulated(c, args.truth) for c in cameras]
    times = {n: [] for n in COUNTS}
    errors = {n: [] for n in COUNTS}
    for _ in range(args.rounds):
        for n in COUNTS:
            per_frame = []
            for camera, truth in zip(cameras, truths):
                t0 = time.perf_counter()
                image = accumulated(camera, n)
                per_frame.append(time.perf_counter() - t0)
                errors[n].append(image_error(image, truth))
            times[n].append(float(np.median(per_frame)))
    print(
        f"{model.name} ({tree.triangle_count:,} triangles), {args.size[0]}x{args.size[1]}, one context, "
        f"{args.frames} cameras, {args.rounds} interleaved rounds, truth {args.truth} samples"
    )
    print(f"{'N':>4} {'ms/frame':>9} {'x N=1':>6} {'PSNR dB':>8} {'% off > 4':>9} {'max diff':>8}")
    base = float(np.median(times[1]))
    for n in COUNTS:
        ms = float(np.median(times[n]))
        err = pooled_error(errors[n])
        print(
            f"{n:>4} {ms * 1e3:>9.1f} {ms / base:>6.2f} {err.psnr:>8.2f} {100 * err.off_fraction:>9.3f} "
            f"{err.max_diff:>8}"
        )
    acc = Accumulator((args.size[1], args.size[0], 4))
    frame = truths[0]
    add, res = [], []
    for _ in range(20):
        t0 = time.perf_counter()
        acc.add(frame)
        t1 = time.perf_counter()
        acc.image(copy=False)
        add.append(t1 - t0)
        res.append(time.perf_counter() - t1)
        if acc.count >= 16:
            acc.reset()
    print(
        f"accumulator at {args.size[0]}x{args.size[1]}: add {1e3 * np.median(add):.2f} ms, "
        f"resolve {1e3 * np.median(res):.2f} ms (medians of 20)"
    )


if __name__ == "__main__":
    main()
