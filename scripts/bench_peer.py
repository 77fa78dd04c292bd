"""parrender against a plain moderngl peer: the same mesh, size and screen coverage, interleaved.

Usage::

    python scripts/bench_peer.py [PEER_SCRIPT] [--triangles 1000000 100000] [--mesh M.ply ...]
        [--size 1280x720] [--frames 30] [--rounds 3] [--runs no-engine,single,db-2,2d-2]
        [--shading phong,gouraud] [--camera peer|view] [--json out.json]

``PEER_SCRIPT`` defaults to ``../shared/peers/peer_moderngl.py`` (relative to the repository
root); the meshes are that folder's ``make_mesh.py`` output for each ``--triangles`` count
(written once under ``$PARRENDER_CACHE_DIR`` or ``~/.cache/parrender/peer-meshes``), or the
``--mesh`` files. Each round runs, per mesh: the peer, then every parrender run (each run is a
``--runs`` entry: ``no-engine`` or a config name plus any ``bench`` flags, crossed with every
``--shading``), each in a fresh
process, so every ratio compares runs taken back to back (A B A B across rounds). The peer's
figure is its own FPS (frames over the wall time of one revolution); parrender's is eqPly's FPS
line (frames over their summed wall time), both after warm-up. Coverage: the peer frames the
bounding sphere (about the bounding-box centre, to the farthest vertex) in a 30-degree view and
turns the model by 360/FRAMES degrees a frame, one revolution over the measured frames.

``--camera peer`` (the default) gives parrender the same frames: its 45-degree camera orbits the
box centre by the peer's angles (``Camera.orbit(-360 i / FRAMES)``, the inverse of the peer's model
turn) at ``r / sin(22.5 deg)``, with ``r`` the peer's radius in parrender's normalized units (the
box's longest half-side is 1). Each run then goes through ``measure.benchmark.run_benchmark`` in a
child process, with the configuration, settings and flags parsed by ``parrender bench``'s own
parser. ``--camera view`` runs ``parrender bench --view 0,0,2.613`` instead (1 degree a frame from
azimuth 0): the same coverage only where the farthest vertex is at the longest half-side (a sphere,
a cube's face centres do not count), otherwise a closer camera, and a 30-degree arc, not a turn.

Prints per round each run's FPS and its ratio to that round's peer, then the medians.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PEER = ROOT / ".." / "shared" / "peers" / "peer_moderngl.py"
SAME_COVERAGE_VIEW = "0,0,2.613"  # r / sin(22.5 deg) in model radii: the peer's r / sin(15 deg) framing


def mesh_dir() -> Path:
    """Where generated peer meshes are kept between runs."""
    base = os.environ.get("PARRENDER_CACHE_DIR") or str(Path.home() / ".cache" / "parrender")
    return Path(base) / "peer-meshes"


def generated_mesh(peer: Path, triangles: int) -> Path:
    """The peer folder's ``make_mesh.py`` mesh of ``triangles`` triangles, written on first use."""
    maker = peer.parent / "make_mesh.py"
    if not maker.is_file():
        raise SystemExit(
            f"bench_peer: {maker} not found (needed to generate the peer meshes; or pass --mesh)"
        )
    out = mesh_dir() / f"peer-mesh-{triangles}.ply"
    if not out.is_file():
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(".tmp.ply")
        subprocess.run(
            [sys.executable, str(maker), str(triangles), str(tmp)], check=True, stdout=subprocess.DEVNULL
        )
        os.replace(tmp, out)
    return out


def run_peer(peer: Path, mesh: Path, size: tuple[int, int], frames: int) -> float:
    """FPS of one peer run."""
    proc = subprocess.run(
        [sys.executable, str(peer), str(mesh), str(size[0]), str(size[1]), str(frames)],
        capture_output=True,
        text=True,
    )
    if proc.returncode != 0:
        raise SystemExit(f"bench_peer: the peer failed: {proc.stderr.strip().splitlines()[-1:]}")
    return float(json.loads(proc.stdout.strip().splitlines()[-1])["fps"])


def peer_distance(peer: Path, mesh: Path) -> float:
    """parrender's orbit distance (normalized units) that frames ``mesh`` as the peer does: the peer's
    bounding sphere (box centre to the farthest vertex, its own reader) over the box's longest half-side
    (parrender's unit), at ``r / sin(22.5 deg)`` for the 45-degree view."""
    import numpy as np

    sys.path.insert(0, str(peer.parent))
    import common  # the peer folder's helpers: its PLY reader and bounding sphere

    positions, _, _ = common.read_ply_numpy(str(mesh))
    _, radius = common.bounding_sphere(positions)
    lo, hi = positions.min(axis=0).astype(np.float64), positions.max(axis=0).astype(np.float64)
    half = float((hi * 0.5 - lo * 0.5).max())
    return (radius / half) / math.sin(math.radians(22.5))


def peer_cameras(distance: float, frames: int):
    """frame -> the parrender camera of the peer's frame: the orbit that undoes its model turn."""
    from parrender.render.camera import Camera

    return lambda f: Camera.orbit(-360.0 * f / frames, 0.0, distance)


def child_run(argv: list[str]) -> int:
    """``--child DISTANCE FRAMES -- BENCH ARGS``: one run with the peer's cameras; prints its eqPly FPS."""
    from parrender.cli import build_parser
    from parrender.commands.args import (
        apply_engine_arguments,
        load_model_from_args,
        render_settings_from_args,
    )
    from parrender.config import resolve_config
    from parrender.decomp.compound import output_size
    from parrender.measure.benchmark import run_benchmark

    distance, frames = float(argv[0]), int(argv[1])
    args = build_parser().parse_args(["bench", *argv[3:]])
    config = apply_engine_arguments(resolve_config(args.config), args)
    size = output_size(config, args.size)
    model = load_model_from_args(args)
    result = run_benchmark(
        model, config, size, render_settings_from_args(args), frames, args.warmup,
        peer_cameras(distance, frames), f"the peer's turn at distance {distance:.4g}", engine=not args.no_engine,
    )  # fmt: skip
    print(json.dumps({"fps": result.summary()["fps_mean"], "distance": distance}))
    return 0


def run_parrender(
    mesh: Path, run: str, shading: str, size: tuple[int, int], frames: int, distance: float | None = None
) -> float:
    """eqPly FPS of one run (``run``: ``no-engine`` or a config, then any bench flags): with the peer's
    cameras at ``distance`` (a child of this script), or ``parrender bench --view`` when it is None."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.json"
        target, *flags = shlex.split(run)
        mode = (["--no-engine"] if target == "no-engine" else ["-c", target]) + flags
        common = [
            str(mesh),
            *mode,
            "--frames",
            str(frames),
            "--size",
            f"{size[0]}x{size[1]}",
            "--shading",
            shading,
        ]
        if distance is not None:
            cmd = [sys.executable, __file__, "--child", repr(distance), str(frames), "--", *common]
        else:
            cmd = [sys.executable, "-m", "parrender.cli", "bench", *common, "--view", SAME_COVERAGE_VIEW]
            cmd += ["--json", str(out)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise SystemExit(f"bench_peer: {' '.join(cmd)} failed: {proc.stderr.strip()}")
        if distance is not None:
            return float(json.loads(proc.stdout.strip().splitlines()[-1])["fps"])
        return float(json.loads(out.read_text())["summary"]["fps_mean"])


def main(argv=None) -> int:
    """Run the interleaved comparison and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("peer", nargs="?", default=str(DEFAULT_PEER), help="peer script (default: %(default)s)")
    ap.add_argument(
        "--triangles",
        type=int,
        nargs="+",
        default=[1_000_000, 100_000],
        help="make_mesh.py triangle counts (default: 1000000 100000)",
    )
    ap.add_argument("--mesh", nargs="+", default=None, help="PLY files instead of generated meshes")
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument(
        "--runs",
        default="no-engine,single,db-2,2d-2",
        help="comma-separated: no-engine or a config name, each optionally followed by bench flags "
        "(e.g. 'db-2 --no-cull-closed')",
    )
    ap.add_argument("--shading", default="phong,gouraud", help="comma-separated shading modes for parrender")
    ap.add_argument(
        "--camera",
        choices=("peer", "view"),
        default="peer",
        help="peer: parrender renders the peer's frames (default); view: bench --view 0,0,2.613",
    )
    ap.add_argument("--json", default=None, help="write every round's figures here")
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        return child_run(argv[1:])
    args = ap.parse_args(argv)
    peer = Path(args.peer).resolve()
    if not peer.is_file():
        raise SystemExit(f"bench_peer: peer script {peer} not found")
    width, height = (int(v) for v in args.size.lower().split("x"))
    size = (width, height)
    meshes = [Path(m) for m in args.mesh] if args.mesh else [generated_mesh(peer, n) for n in args.triangles]
    variants = [(run, shading) for run in args.runs.split(",") for shading in args.shading.split(",")]
    distances = {m: peer_distance(peer, m) if args.camera == "peer" else None for m in meshes}
    for mesh, distance in distances.items():
        if distance is not None:
            print(f"{mesh.name}: the peer's framing is parrender's orbit distance {distance:.4f}", flush=True)
    results: dict = {str(m): {"peer": [], **{f"{r} {s}": [] for r, s in variants}} for m in meshes}
    for round_no in range(1, args.rounds + 1):
        for mesh in meshes:
            row = results[str(mesh)]
            peer_fps = run_peer(peer, mesh, size, args.frames)
            row["peer"].append(peer_fps)
            line = [f"round {round_no} {mesh.name}: peer {peer_fps:.2f}"]
            for run, shading in variants:
                fps = run_parrender(mesh, run, shading, size, args.frames, distances[mesh])
                row[f"{run} {shading}"].append(fps)
                line.append(f"{run} {shading} {fps:.2f} ({fps / peer_fps:.2f}x)")
            print(" | ".join(line), flush=True)
    print(
        f"\nmedians over {args.rounds} rounds ({args.size}, {args.frames} frames; ratio = median of the "
        "per-round ratios to the peer)"
    )
    print(f"{'mesh':24s} {'run':24s} {'FPS':>8s} {'x peer':>8s}")
    for mesh, row in results.items():
        peer_fps = row["peer"]
        print(f"{Path(mesh).name:24s} {'peer':24s} {statistics.median(peer_fps):8.2f} {1.0:8.2f}")
        for key, values in row.items():
            if key == "peer":
                continue
            ratios = [v / p for v, p in zip(values, peer_fps)]
            print(
                f"{Path(mesh).name:24s} {key:24s} {statistics.median(values):8.2f} {statistics.median(ratios):8.2f}"
            )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "size": args.size,
                    "frames": args.frames,
                    "rounds": args.rounds,
                    "peer": str(peer),
                    "camera": args.camera,
                    "distances": {str(m): d for m, d in distances.items()},
                    "results": results,
                },
                indent=1,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
