#!/usr/bin/env python
"""Benchmark the kd-tree build: numba compile cost, a real 2M-triangle scan, a 10M synthetic model,
and the ``longest`` vs ``rotate`` axis rules (build time, shape, culling tightness).

Usage (from the repository root)::

    python scripts/bench_kdtree.py [--model ../shared/models/happy_scans_2m.ply]
                                   [--synth-triangles 10000000] [--runs 3] [--skip-compile]

Build times are the median of ``--runs`` runs after a warm-up build (tree build only: the
normalization and normals are timed separately), with the default thread count and, for the PLY
model, with one thread. Quality metrics, smaller = tighter culling:
the sum over leaves of bounding-sphere surface area (4 pi r^2) and the mean leaf box volume, in
normalized units (the model box spans [-1, 1] on its longest side).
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

from parrender.mesh import synth
from parrender.mesh.geometry import choose_normals, normalize
from parrender.mesh.kdtree import build_kdtree, default_threads
from parrender.mesh.mesh import Mesh
from parrender.mesh.tree import BuildParams

DEFAULT_MODEL = ROOT.parent / "shared" / "models" / "happy_scans_2m.ply"

_COMPILE_PROBE = """
import time
t0 = time.perf_counter()
import numpy as np
from parrender.mesh.geometry import normalize, vertex_normals
from parrender.mesh.kdtree import build_kdtree
from parrender.mesh.tree import BuildParams
rng = np.random.default_rng(0)
pos, norm = normalize(rng.random((50, 3)))
tri = rng.integers(0, 50, (100, 3)).astype(np.int32)
build_kdtree(pos, tri, vertex_normals(pos, tri), np.zeros((50, 4), np.uint8), norm, BuildParams(max_leaf_triangles=4))
print(time.perf_counter() - t0)
"""


def _compile_times() -> tuple[float, float]:
    """(cold, warm) seconds for import + a tiny build in a fresh process: empty vs filled numba cache."""
    with tempfile.TemporaryDirectory() as cache_dir:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir, PYTHONPATH=str(ROOT))
        runs = []
        for _ in range(2):
            cmd = [sys.executable, "-c", _COMPILE_PROBE]
            out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            runs.append(float(out.stdout.strip().splitlines()[-1]))
    return runs[0], runs[1]


def _read_model(path: Path) -> tuple[Mesh, str]:
    """The model via the project reader if it works, else via plyfile (triangles only)."""
    try:
        from parrender.mesh.ply import read_ply

        return read_ply(path), "parrender.mesh.ply.read_ply"
    except Exception as exc:  # noqa: BLE001 - the project reader may not exist yet or may reject the file
        import plyfile

        print(f"  (read_ply unavailable: {type(exc).__name__}: {exc}; using plyfile)")
        data = plyfile.PlyData.read(str(path), mmap=True)
        v = data["vertex"]
        positions = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
        faces = data["face"]["vertex_indices"]
        triangles = np.stack(faces).astype(np.int32) if faces.dtype == object else np.asarray(faces, np.int32)
        return Mesh(positions=positions, triangles=triangles, name=path.stem), "plyfile"


def _prepare(mesh: Mesh) -> tuple[tuple, dict[str, float]]:
    t = time.perf_counter()
    positions, norm = normalize(mesh.positions)
    t_norm = time.perf_counter() - t
    t = time.perf_counter()
    normals = choose_normals(mesh, positions, mesh.triangles)
    t_normals = time.perf_counter() - t
    return (positions, mesh.triangles, normals, mesh.colors, norm), {
        "normalize": t_norm,
        "normals": t_normals,
    }


def _time_build(args: tuple, params: BuildParams, runs: int, threads: int | None = None):
    build_kdtree(*args, params, threads=threads)  # warm-up: compile/cache load and page faults
    times = []
    tree = None
    for _ in range(runs):
        t = time.perf_counter()
        tree = build_kdtree(*args, params, threads=threads)
        times.append(time.perf_counter() - t)
    return tree, times


def _quality(tree) -> dict[str, float]:
    leaves = tree.leaf_node
    r = tree.node_radius[leaves].astype(np.float64)
    ext = (tree.node_hi[leaves] - tree.node_lo[leaves]).astype(np.float64)
    return {
        "leaves": tree.leaf_count,
        "depth": tree.depth(),
        "sphere_area_sum": float((4.0 * np.pi * r * r).sum()),
        "mean_leaf_box_volume": float(ext.prod(axis=1).mean()),
        "mean_leaf_radius": float(r.mean()),
    }


def _report_build(label: str, tree, times: list[float], n_source_vertices: int) -> None:
    print(
        f"  {label}: build median {statistics.median(times):.3f} s (runs: {', '.join(f'{t:.3f}' for t in times)}), "
        f"{tree.triangle_count:,} triangles, {tree.leaf_count} leaves, depth {tree.depth()}, "
        f"{tree.vertex_count:,} leaf vertices ({tree.vertex_count / n_source_vertices:.3f}x source)"
    )


def _compare_rules(args: tuple, runs: int) -> None:
    print(f"  {'rule':8s} {'build s':>8s} {'leaves':>7s} {'depth':>6s} "
          f"{'sum 4pi r^2':>12s} {'mean box vol':>13s} {'mean r':>8s}")  # fmt: skip
    for rule in ("longest", "rotate"):
        tree, times = _time_build(args, BuildParams(axis_rule=rule), runs)
        q = _quality(tree)
        print(
            f"  {rule:8s} {statistics.median(times):8.3f} {q['leaves']:7d} {q['depth']:6d} "
            f"{q['sphere_area_sum']:12.4f} {q['mean_leaf_box_volume']:13.6f} {q['mean_leaf_radius']:8.4f}"
        )


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="PLY model (default: happy_scans_2m)")
    ap.add_argument("--synth-triangles", type=int, default=10_000_000, help="synthetic blob size (0: skip)")
    ap.add_argument("--runs", type=int, default=3, help="timed runs per build (median reported)")
    ap.add_argument("--skip-compile", action="store_true", help="skip the cold/warm numba compile probe")
    opts = ap.parse_args(argv)

    print(f"numpy {np.__version__}, {os.cpu_count()} CPUs")
    if not opts.skip_compile:
        cold, warm = _compile_times()
        print(f"numba compile: cold (empty cache) {cold:.2f} s, warm (cached) {warm:.2f} s "
              "[import + tiny build, fresh process]")  # fmt: skip

    if opts.model.exists():
        t = time.perf_counter()
        mesh, reader = _read_model(opts.model)
        print(f"{opts.model.name}: read {time.perf_counter() - t:.2f} s via {reader}: "
              f"{mesh.vertex_count:,} vertices, {mesh.triangle_count:,} triangles")  # fmt: skip
        args, prep = _prepare(mesh)
        print(f"  normalize {prep['normalize']:.3f} s, normals {prep['normals']:.3f} s")
        tree, times = _time_build(args, BuildParams(), opts.runs)
        _report_build(f"longest (default), {default_threads()} threads", tree, times, mesh.vertex_count)
        tree, times = _time_build(args, BuildParams(), opts.runs, threads=1)
        _report_build("longest (default), 1 thread", tree, times, mesh.vertex_count)
        print("  axis rules:")
        _compare_rules(args, opts.runs)
        del mesh, args, tree
    else:
        print(f"{opts.model}: not found, skipped")

    if opts.synth_triangles > 0:
        t = time.perf_counter()
        mesh = synth.blob(opts.synth_triangles, seed=0)
        print(f"synthetic {mesh.name}: generated in {time.perf_counter() - t:.2f} s: "
              f"{mesh.vertex_count:,} vertices, {mesh.triangle_count:,} triangles")  # fmt: skip
        args, prep = _prepare(mesh)
        print(f"  normalize {prep['normalize']:.3f} s, normals {prep['normals']:.3f} s")
        runs = max(1, min(opts.runs, 2))  # 10M builds take seconds each
        tree, times = _time_build(args, BuildParams(), runs)
        _report_build(f"longest (default), {default_threads()} threads", tree, times, mesh.vertex_count)
        print("  axis rules:")
        _compare_rules(args, 1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
