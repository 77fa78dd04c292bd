#!/usr/bin/env python
"""Compare the two draw modes (one multi-draw-indirect call vs one draw per leaf) on a big model.

    python scripts/bench_draw.py [MODEL] [--size 1280x720] [--frames 20] [--shading phong]
                                 [--view whole|close|both] [--leaf-triangles N]

MODEL defaults to ../shared/models/happy_scans_2m.ply (or a synthetic spec such as
``synth:blob:2m``). Each mode renders the same spin frames (whole model in view, plus a close-up
where culling removes leaves), the two modes interleaved frame by frame; the script prints the
median and mean cull/draw/readback times per frame, the process CPU time of a render, the
triangles drawn and the renderer. Draw time includes glFinish, so it is the real cost.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

DEFAULT_MODEL = ROOT.parent / "shared" / "models" / "happy_scans_2m.ply"


def _size(text: str) -> tuple[int, int]:
    w, _, h = text.lower().partition("x")
    return int(w), int(h)


def run_modes(ctx, tree, modes, shading, cameras, size, frames):
    """Render ``frames`` frames with each draw mode, interleaved frame by frame (so load from other
    processes hits both modes alike); returns {mode: timing lists} and {mode: upload seconds}."""
    from parrender.render.camera import frame_matrices
    from parrender.render.renderer import Renderer, RenderSettings

    renderers, uploads = {}, {}
    for mode in modes:
        t0 = time.perf_counter()
        renderers[mode] = Renderer(ctx, tree, RenderSettings(shading=shading, draw_mode=mode))
        uploads[mode] = time.perf_counter() - t0
    color = np.empty(size[0] * size[1] * 4, dtype=np.uint8)
    depth = np.empty(size[0] * size[1], dtype=np.float32)
    out = {mode: {"cull": [], "draw": [], "cpu": [], "read": [], "tris": [], "leaves": []} for mode in modes}
    for r in renderers.values():
        r.render(frame_matrices(cameras[0], tree, *size))  # warm-up: shader compilation, first touch
    for i in range(frames):
        m = frame_matrices(cameras[i % len(cameras)], tree, *size)
        for mode, r in renderers.items():
            c0 = time.process_time()  # all threads of the process, llvmpipe's rasterizer threads included
            res = r.render(m)
            cpu = time.process_time() - c0
            t = time.perf_counter()
            r.read_into(color, depth)
            o = out[mode]
            o["read"].append(time.perf_counter() - t)
            o["cull"].append(res.timings["cull"])
            o["draw"].append(res.timings["draw"] + res.timings.get("clear", 0.0))
            o["cpu"].append(cpu)
            o["tris"].append(res.triangle_count)
            o["leaves"].append(res.leaf_count)
    for r in renderers.values():
        r.release()
    return out, uploads


def main(argv=None) -> int:
    """Parse arguments, load the model, time both draw modes, print a table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("model", nargs="?", default=str(DEFAULT_MODEL))
    ap.add_argument("--size", type=_size, default=(1280, 720))
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--shading", default="phong", choices=["flat", "gouraud", "phong"])
    ap.add_argument("--view", default="both", choices=["whole", "close", "both"])
    ap.add_argument(
        "--leaf-triangles",
        type=int,
        default=None,
        help="kd-tree leaf cap (default eqPly's 21845); small caps mean many leaves, i.e. many draws",
    )
    args = ap.parse_args(argv)

    from parrender.mesh.model import load_model
    from parrender.mesh.tree import BuildParams
    from parrender.render.camera import Camera, spin_camera
    from parrender.render.context import context_info, create_context

    t = time.perf_counter()
    params = (
        BuildParams() if args.leaf_triangles is None else BuildParams(max_leaf_triangles=args.leaf_triangles)
    )
    loaded = load_model(args.model, params)
    tree = loaded.tree
    print(
        f"model {loaded.name}: {tree.triangle_count:,} triangles, {tree.vertex_count:,} vertices, "
        f"{tree.leaf_count} leaves (load {time.perf_counter() - t:.2f} s, cache hit {loaded.cache_hit})"
    )
    ctx = create_context()
    info = context_info(ctx)
    print(f"GL: {info['renderer']} | {info['version']} | software={info['software']}")
    cameras = []
    if args.view in ("whole", "both"):
        cameras += [spin_camera(i * 15, 360) for i in range(4)]
    if args.view in ("close", "both"):
        cameras += [Camera.orbit(30 + 20 * i, 10, 1.0, target=(0.2, 0.3, 0.0)) for i in range(4)]
    print(
        f"size {args.size[0]}x{args.size[1]}, shading {args.shading}, {args.frames} frames, view {args.view}"
    )
    print(
        f"{'mode':<12} {'upload s':>9} {'cull ms':>8} {'draw ms':>9} {'(mean)':>8} {'cpu ms':>8} "
        f"{'read ms':>8} {'Mtri/s':>7} {'leaves':>7} {'tris/frame':>11}"
    )
    modes = ("indirect", "base_vertex")
    out, uploads = run_modes(ctx, tree, modes, args.shading, cameras, args.size, args.frames)
    for mode in modes:
        o = out[mode]
        draw_med = statistics.median(o["draw"])
        tris = statistics.mean(o["tris"])
        print(
            f"{mode:<12} {uploads[mode]:9.2f} {1e3 * statistics.median(o['cull']):8.2f} {1e3 * draw_med:9.1f} "
            f"{1e3 * statistics.mean(o['draw']):8.1f} {1e3 * statistics.median(o['cpu']):8.1f} "
            f"{1e3 * statistics.median(o['read']):8.2f} {tris / draw_med / 1e6:7.1f} "
            f"{statistics.mean(o['leaves']):7.1f} {tris:11,.0f}"
        )
    print(f"load average during the run: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
