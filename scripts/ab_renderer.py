"""Render-knob variants side by side in one context: CPU per thread per frame, frames interleaved.

Usage::

    python scripts/ab_renderer.py MODEL VARIANT [VARIANT ...] [--shading phong] [--frames 10]
        [--size 1280x720] [--peer PEER_SCRIPT]

A variant is ``default`` or render knobs joined by ``+`` (``draw_order=tree``,
``draw_batches=8+depth_format=depth24``). Each variant gets its own ``Renderer`` (its own upload) in
this process's context; every frame (the peer's frames, as ``bench_peer.py --camera peer``) is drawn
by each variant in turn, A B C A B C, after two warm-up frames. Printed per variant: the median
wall time and its median per-frame ratio to the first variant, and the CPU time per frame of this
process's main thread (GL calls, llvmpipe's vertex work, setup and binning) and of its ``llvmpipe-N``
rasterizer threads, from ``/proc/self/task/*/schedstat`` (``profile_frame.thread_cpu_ns``). The CPU
figures are the ones to decide by on a shared machine.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bench_peer
import profile_frame


def main(argv=None) -> int:
    """Draw every variant's frames interleaved and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model")
    ap.add_argument("variants", nargs="+")
    ap.add_argument("--shading", default="phong")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--size", type=profile_frame._size, default=(1280, 720))
    ap.add_argument("--peer", default=str(profile_frame.DEFAULT_PEER))
    args = ap.parse_args(argv)
    import numpy as np

    from parrender.mesh.model import load_model
    from parrender.render.camera import frame_matrices
    from parrender.render.renderer import Renderer, RenderSettings
    from parrender.render.single import default_context

    tree = load_model(args.model).tree
    cameras = bench_peer.peer_cameras(
        bench_peer.peer_distance(Path(args.peer), Path(args.model)), args.frames
    )
    ctx = default_context()
    renderers = {}
    for name in args.variants:
        knobs = profile_frame.render_overrides([] if name == "default" else name.split("+"))
        renderers[name] = Renderer(ctx, tree, RenderSettings(shading=args.shading, **knobs))
    width, height = args.size
    color = np.zeros((height, width, 4), np.uint8)
    pid = os.getpid()
    wall = {n: [] for n in renderers}
    cpu = {n: {"main": 0.0, "rasterizers": 0.0} for n in renderers}
    for f in range(-2, args.frames):
        matrices = frame_matrices(cameras(f), tree, width, height)
        for name, renderer in renderers.items():
            before, t0 = profile_frame.thread_cpu_ns(pid), time.perf_counter()
            renderer.render(matrices, size=(width, height))
            renderer.read_into(color)
            t1, after = time.perf_counter(), profile_frame.thread_cpu_ns(pid)
            if f >= 0:
                wall[name].append(t1 - t0)
                groups = profile_frame.thread_groups(pid, before, after)
                for role in cpu[name]:
                    cpu[name][role] += groups[role][1]
    first = args.variants[0]
    load = os.getloadavg()
    print(
        f"{Path(args.model).name} {width}x{height} --shading {args.shading}, {args.frames} frames "
        f"interleaved; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
    )
    print(
        f"{'variant':32s} {'wall ms':>9s} {'x ' + first[:10]:>13s} {'cpu main':>9s} {'cpu rast':>9s} {'total':>9s}"
    )
    for name in renderers:
        speed = statistics.median(a / b for a, b in zip(wall[first], wall[name]))
        main_ms, rast_ms = (1e3 * cpu[name][r] / args.frames for r in ("main", "rasterizers"))
        print(
            f"{name:32s} {1e3 * statistics.median(wall[name]):9.1f} {speed:13.3f} {main_ms:9.1f} {rast_ms:9.1f} "
            f"{main_ms + rast_ms:9.1f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
