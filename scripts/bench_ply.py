"""Benchmark parrender's PLY reader against plyfile, in one run on the same machine.

Usage: python scripts/bench_ply.py [--runs N] [--models DIR]

Reports medians of N warm runs (after one warm-up call each), the ratio, and the cold first call
of our reader in fresh processes: once with an empty numba cache (JIT compile included) and once
with the cache filled (the usual case after the first run on a machine).

The plyfile side does what a plyfile user needs to get arrays: ``PlyData.read`` plus extracting
x, y, z as an (N, 3) array and the faces as an (M, 3) index array. For binary it is timed both
with plain ``mmap=True`` (lists then go through plyfile's per-face Python loop) and with
``known_list_len`` (the fastest plyfile can be, usable only when the caller already knows every
face is a triangle); our target is the faster of the two.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from parrender.mesh.ply import read_ply


def _interleaved(fns: dict, runs: int) -> dict:
    """Median seconds per function; runs alternate between the functions so that drift in the
    machine's state (page cache, frequency, other load) hits all of them alike."""
    for fn in fns.values():
        fn()  # warm-up: page cache, numba dispatch
    times = {k: [] for k in fns}
    for _ in range(runs):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) for k, v in times.items()}


def _once(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def plyfile_arrays(path: Path, known_len: int | None) -> tuple[np.ndarray, np.ndarray]:
    """What a plyfile user writes to get positions (N, 3) and triangles (M, 3)."""
    from plyfile import PlyData

    if known_len:
        ply = PlyData.read(str(path), mmap=True, known_list_len={"face": {"vertex_indices": known_len}})
    else:
        ply = PlyData.read(str(path), mmap=True)
    v = ply["vertex"]
    pos = np.column_stack([v["x"], v["y"], v["z"]])
    faces = ply["face"]["vertex_indices"]
    if faces.dtype == object:
        faces = np.vstack(faces)
    return pos, np.ascontiguousarray(faces)


_COLD = """
import sys, time
sys.path.insert(0, {root!r})
t = time.perf_counter()
from parrender.mesh.ply import read_ply
t1 = time.perf_counter()
read_ply({path!r})
t2 = time.perf_counter()
print(t1 - t, t2 - t1)
"""


def cold_call(path: Path, cache_dir: str) -> tuple[float, float]:
    """(import seconds, first read_ply seconds) in a fresh interpreter with the given cache."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run(
        [sys.executable, "-c", _COLD.format(root=str(ROOT), path=str(path))],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    return float(out[0]), float(out[1])


def main() -> int:
    """Run the comparisons and print one line per figure."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=9)
    ap.add_argument("--models", type=Path, default=ROOT.parent / "shared" / "models")
    args = ap.parse_args()
    binary = args.models / "happy_scans_2m.ply"
    ascii_ = args.models / "bunny.ply"
    for p in (binary, ascii_):
        if not p.exists():
            print(f"missing {p}", file=sys.stderr)
            return 1

    print(
        f"median of {args.runs} interleaved runs per figure (ascii: {max(3, args.runs // 2)}), after one warm-up"
    )
    ok = True

    m = read_ply(binary)
    pos, tri = plyfile_arrays(binary, 3)
    assert np.array_equal(m.positions, pos) and np.array_equal(m.triangles, tri)
    t = _interleaved({"ours": lambda: read_ply(binary), "fast": lambda: plyfile_arrays(binary, 3)}, args.runs)
    ours, theirs_fast = t["ours"], t["fast"]
    # plain plyfile walks 2M faces in Python (~10 s): one run is enough to make the point
    theirs_plain = _once(lambda: plyfile_arrays(binary, None))
    ratio = ours / theirs_fast
    print(f"binary {binary.name} ({m.vertex_count} vertices, {m.triangle_count} triangles)")
    print(f"  parrender read_ply                          {ours * 1e3:9.1f} ms")
    print(f"  plyfile mmap + known_list_len + arrays      {theirs_fast * 1e3:9.1f} ms")
    print(f"  plyfile mmap (plain) + arrays, single run   {theirs_plain * 1e3:9.1f} ms")
    print(
        f"  ratio ours / plyfile-fastest                {ratio:9.2f}x   (target <= 1.25x)"
        f"  {'OK' if ratio <= 1.25 else 'MISSED'}"
    )
    print(f"  speedup vs plyfile plain mmap               {theirs_plain / ours:9.1f}x")
    ok &= ratio <= 1.25

    from plyfile import PlyData

    def plyfile_ascii():
        ply = PlyData.read(str(ascii_))
        v = ply["vertex"]
        np.column_stack([v["x"], v["y"], v["z"]])
        np.vstack(ply["face"]["vertex_indices"])

    m = read_ply(ascii_)
    t = _interleaved({"ours": lambda: read_ply(ascii_), "plyfile": plyfile_ascii}, max(3, args.runs // 2))
    ours, theirs = t["ours"], t["plyfile"]
    speedup = theirs / ours
    print(f"ascii {ascii_.name} ({m.vertex_count} vertices, {m.triangle_count} triangles)")
    print(f"  parrender read_ply                          {ours * 1e3:9.1f} ms")
    print(f"  plyfile read + arrays                       {theirs * 1e3:9.1f} ms")
    print(
        f"  speedup                                     {speedup:9.1f}x   (target >= 5x)"
        f"  {'OK' if speedup >= 5 else 'MISSED'}"
    )
    ok &= speedup >= 5

    with tempfile.TemporaryDirectory() as cache:
        for label, path in (("binary", binary), ("ascii", ascii_)):
            imp, first = cold_call(path, cache)
            print(
                f"cold {label:6s} empty numba cache: import {imp * 1e3:7.0f} ms, first read_ply "
                f"{first * 1e3:7.0f} ms (JIT compile)"
            )
        for label, path in (("binary", binary), ("ascii", ascii_)):
            imp, first = cold_call(path, cache)
            print(
                f"cold {label:6s} filled numba cache: import {imp * 1e3:6.0f} ms, first read_ply "
                f"{first * 1e3:7.0f} ms"
            )
    return 0 if ok else 2


if __name__ == "__main__":
    sys.exit(main())
