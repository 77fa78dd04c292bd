"""parrender against a plain moderngl peer: the same mesh, size and screen coverage, interleaved.

Usage::

    python scripts/bench_peer.py [PEER_SCRIPT] [--triangles 1000000 100000] [--mesh M.ply ...]
        [--size 1280x720] [--frames 30] [--rounds 3] [--runs no-engine,single,db-2,2d-2]
        [--shading phong,gouraud] [--json out.json]

``PEER_SCRIPT`` defaults to ``../shared/peers/peer_moderngl.py`` (relative to the repository
root); the meshes are that folder's ``make_mesh.py`` output for each ``--triangles`` count
(written once under ``$PARRENDER_CACHE_DIR`` or ``~/.cache/parrender/peer-meshes``), or the
``--mesh`` files. Each round runs, per mesh: the peer, then every parrender run (each run is a
``--runs`` entry: ``no-engine`` or a config name plus any ``bench`` flags, crossed with every
``--shading``), each in a fresh
process, so every ratio compares runs taken back to back (A B A B across rounds). The peer's
figure is its own FPS (frames over the wall time of one revolution); parrender's is eqPly's FPS
line (frames over their summed wall time), both after warm-up. Coverage: the peer frames the
bounding sphere in a 30-degree view; ``--view 0,0,2.613`` puts parrender's 45-degree camera at
the distance that gives the same coverage.

Prints per round each run's FPS and its ratio to that round's peer, then the medians.
"""

from __future__ import annotations

import argparse
import json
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


def run_parrender(mesh: Path, run: str, shading: str, size: tuple[int, int], frames: int) -> float:
    """eqPly FPS of one ``parrender bench`` run (``run``: ``no-engine`` or a config, then any bench flags)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.json"
        target, *flags = shlex.split(run)
        mode = (["--no-engine"] if target == "no-engine" else ["-c", target]) + flags
        cmd = [
            sys.executable,
            "-m",
            "parrender.cli",
            "bench",
            str(mesh),
            *mode,
            "--frames",
            str(frames),
            "--size",
            f"{size[0]}x{size[1]}",
            "--shading",
            shading,
            "--view",
            SAME_COVERAGE_VIEW,
            "--json",
            str(out),
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise SystemExit(f"bench_peer: {' '.join(cmd)} failed: {proc.stderr.strip()}")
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
    ap.add_argument("--json", default=None, help="write every round's figures here")
    args = ap.parse_args(argv)
    peer = Path(args.peer).resolve()
    if not peer.is_file():
        raise SystemExit(f"bench_peer: peer script {peer} not found")
    width, height = (int(v) for v in args.size.lower().split("x"))
    size = (width, height)
    meshes = [Path(m) for m in args.mesh] if args.mesh else [generated_mesh(peer, n) for n in args.triangles]
    variants = [(run, shading) for run in args.runs.split(",") for shading in args.shading.split(",")]
    results: dict = {str(m): {"peer": [], **{f"{r} {s}": [] for r, s in variants}} for m in meshes}
    for round_no in range(1, args.rounds + 1):
        for mesh in meshes:
            row = results[str(mesh)]
            peer_fps = run_peer(peer, mesh, size, args.frames)
            row["peer"].append(peer_fps)
            line = [f"round {round_no} {mesh.name}: peer {peer_fps:.2f}"]
            for run, shading in variants:
                fps = run_parrender(mesh, run, shading, size, args.frames)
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
                    "results": results,
                },
                indent=1,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
