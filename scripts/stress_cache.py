"""Stress the kd-tree cache: 4 parrender processes at once on a model with no cache yet, many times.

Usage::

    python scripts/stress_cache.py [--rounds 20] [--processes 4] [--model PLY] [--triangles 20000]
                                   [--size 64x48] [--frames 2] [--keep DIR]

Each round starts ``--processes`` commands at the same moment, mixed from ``bench -c db-2``,
``info``, ``render -c db-2`` and ``compare -c db-2``, on a model whose cache does not exist yet:
by default a fresh PLY per round (a synthetic sphere with a seed of its own, so its content, and
hence its cache's name, is new), or with ``--model`` the given PLY with a fresh cache folder per
round. They all build, write, rename and map that one cache concurrently. A round fails when any
command exits non-zero or leaves a temp file in the cache folder. Prints one line per round and
``failures: N`` at the end; exits 1 if N > 0.

The cache folder is a temporary folder (``PARRENDER_CACHE_DIR``), removed at the end unless
``--keep`` names one; nothing is written into the user's cache.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

COMMANDS = ("bench", "info", "render", "compare")


def command(kind: str, model: Path, work: Path, size: str, frames: int) -> list[str]:
    """The parrender command line of one ``kind`` (one of COMMANDS) on ``model``."""
    small = ["--size", size]
    if kind == "bench":
        return ["bench", "-c", "db-2", str(model), "--frames", str(frames), *small]
    if kind == "info":
        return ["info", str(model)]
    if kind == "render":
        return ["render", "-c", "db-2", str(model), "-o", str(work / "frame.png"), *small]
    return ["compare", str(model), "-c", "db-2", "--frames", str(frames), *small, "-o", str(work / "report")]


def fresh_model(folder: Path, triangles: int, seed: int) -> Path:
    """A PLY sphere of about ``triangles`` triangles whose bytes no earlier round has had."""
    from parrender.mesh import synth
    from parrender.mesh.ply import write_ply

    mesh = synth.sphere(triangles, seed=seed)
    path = folder / f"sphere-{seed}.ply"
    write_ply(path, mesh.positions, mesh.triangles)
    return path


def run_round(index: int, args, root: Path) -> tuple[bool, str]:
    """One round: the commands started together; (passed, one line describing it)."""
    work = root / f"round-{index}"
    work.mkdir()
    cache_dir = root / ("cache" if args.model is None else f"cache-{index}")
    model = args.model or fresh_model(work, args.triangles, seed=index)
    kinds = [COMMANDS[(index + i) % len(COMMANDS)] for i in range(args.processes)]
    env = dict(os.environ, PARRENDER_CACHE_DIR=str(cache_dir), LP_NUM_THREADS="0")
    t0 = time.perf_counter()
    procs = []
    for i, kind in enumerate(kinds):
        slot = work / f"p{i}"
        slot.mkdir()
        line = [sys.executable, "-m", "parrender.cli", *command(kind, model, slot, args.size, args.frames)]
        procs.append(
            subprocess.Popen(line, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        )
    problems = []
    for kind, proc in zip(kinds, procs):
        _, err = proc.communicate(timeout=args.timeout)
        if proc.returncode != 0:
            last = (err.strip().splitlines() or ["(no output)"])[-1]
            problems.append(f"{kind} rc {proc.returncode}: {last[:300]}")
    temps = [p.name for p in cache_dir.glob(".*.tmp")] if cache_dir.is_dir() else []
    if temps:
        problems.append(f"temp files left: {temps}")
    caches = len(list(cache_dir.glob("*.prcache"))) if cache_dir.is_dir() else 0
    took = time.perf_counter() - t0
    status = "ok" if not problems else "FAIL " + "; ".join(problems)
    return (
        not problems,
        f"round {index + 1:>2}: {' '.join(kinds):<32} {took:6.1f} s  caches {caches}  {status}",
    )


def main(argv: list[str] | None = None) -> int:
    """Run the rounds; print one line each and the failure count."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--processes", type=int, default=4)
    parser.add_argument("--model", type=Path, default=None, help="a PLY (default: a fresh sphere per round)")
    parser.add_argument("--triangles", type=int, default=20000, help="size of the generated spheres")
    parser.add_argument("--size", default="64x48")
    parser.add_argument("--frames", type=int, default=2)
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds one command may take")
    parser.add_argument("--keep", type=Path, default=None, help="work in this folder and keep it")
    args = parser.parse_args(argv)
    if args.model is not None:
        args.model = args.model.resolve()
    root = args.keep or Path(tempfile.mkdtemp(prefix="parrender-stress-cache-"))
    root.mkdir(parents=True, exist_ok=True)
    print(f"{args.processes} processes x {args.rounds} rounds, model {args.model or f'fresh {args.triangles}-triangle PLY'}, "
          f"load average {os.getloadavg()[0]:.1f}")  # fmt: skip
    failures = 0
    try:
        for index in range(args.rounds):
            passed, line = run_round(index, args, root)
            failures += not passed
            print(line, flush=True)
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    print(f"failures: {failures} of {args.rounds} rounds (load average {os.getloadavg()[0]:.1f})")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
