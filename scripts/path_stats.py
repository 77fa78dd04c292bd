#!/usr/bin/env python3
"""Per-frame geometry of camera paths: what a balancer will face, measured without rendering.

    python scripts/path_stats.py                                  # the shipped configs/paths/*.path
    python scripts/path_stats.py my.path --model synth:torus_knot --size 1920x1080 --step 5

For every ``--step``-th frame of each path: the model's screen coverage (share of 20x20-pixel
cells holding a projected vertex), the projected bounding-sphere centre (NDC x, y), the share
of on-screen vertices in the left half of the screen (what an even 2D split of two sees), and the
leaves frustum culling keeps, in all and in each half of the DB range (what db-2 sees). Use it to
retune a path for another model or size: the shipped paths are designed for the default model at
1280x720 (``tests/test_paths.py`` checks their claims with the same measures).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from parrender.commands.args import parse_size
from parrender.mesh.model import load_model
from parrender.render.camera import frame_matrices, load_camera_path
from parrender.render.culling import cull

CELL_PIXELS = 20


def frame_stats(tree, camera, size: tuple[int, int]) -> dict:
    """Coverage, projected centre, left-half vertex share and kept leaves of one frame."""
    width, height = size
    vp = frame_matrices(camera, tree, width, height).view_proj
    homo = np.c_[tree.positions.astype(np.float64), np.ones(tree.vertex_count)] @ vp.T
    w = homo[:, 3]
    front = w > 1e-9  # behind the eye: not on screen
    ndc = homo[front, :2] / w[front, None]
    on = np.all(np.abs(ndc) <= 1.0, axis=1)
    bins = (max(width // CELL_PIXELS, 1), max(height // CELL_PIXELS, 1))
    hist, _, _ = np.histogram2d(ndc[on, 0], ndc[on, 1], bins=bins, range=((-1, 1), (-1, 1)))
    centre = vp @ np.append(np.asarray(tree.node_center[0], dtype=np.float64), 1.0)
    result = cull(tree, vp)
    # the leaf whose range holds 0.5 starts db-2's second half (eqPly's ownership rule)
    half = int(np.searchsorted(tree.node_range[tree.leaf_node, 0], 0.5, side="left"))
    on_count = int(on.sum())
    return {
        "coverage": float((hist > 0).mean()),
        "centre": (centre[:2] / centre[3]) if centre[3] > 0 else np.array([np.nan, np.nan]),
        "left_share": float((ndc[on, 0] < 0).sum() / on_count) if on_count else float("nan"),
        "kept": result.leaf_count,
        "kept_first_half": int((result.leaf_ids < half).sum()),
    }


def main(argv=None) -> int:
    """Print the per-frame table of each path."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "paths", nargs="*", type=Path, help="camera path files (default: configs/paths/*.path)"
    )
    parser.add_argument("--model", default=None, help="model (default: the built-in default model)")
    parser.add_argument(
        "--size", type=parse_size, default=(1280, 720), help="WIDTHxHEIGHT (default 1280x720)"
    )
    parser.add_argument("--step", type=int, default=10, help="print every N-th frame (default 10)")
    args = parser.parse_args(argv)
    if args.step < 1:
        parser.error("--step must be at least 1")
    paths = args.paths or sorted((ROOT / "configs" / "paths").glob("*.path"))
    tree = load_model(args.model).tree
    for path_file in paths:
        path = load_camera_path(path_file)
        print(f"\n{path_file.name}: {path.loop_frames} frames a loop, {tree.leaf_count} leaves")
        print(
            f"{'frame':>5} {'coverage':>8} {'centre x':>8} {'centre y':>8} {'left %':>6} {'kept':>4} {'db 1st/2nd':>10}"
        )
        for frame in range(0, path.loop_frames, args.step):
            s = frame_stats(tree, path.camera_at(frame), args.size)
            split = f"{s['kept_first_half']}/{s['kept'] - s['kept_first_half']}"
            print(
                f"{frame:5d} {s['coverage']:8.3f} {s['centre'][0]:8.3f} {s['centre'][1]:8.3f} "
                f"{100 * s['left_share']:6.1f} {s['kept']:4d} {split:>10}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
