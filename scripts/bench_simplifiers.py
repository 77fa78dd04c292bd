#!/usr/bin/env python
"""Compare the two simplifier candidates of the detail hierarchy on real meshes; prints one row each.

For each model and simplifier: the time to halve the triangle count (median of ``--rounds``), the
source triangles per second, the triangles reached, the fraction of the mesh's border vertices
(edges used by one triangle: scan holes and outer rims) left exactly in place, whether colours and
normals can follow (the output reuses input vertices), the error the simplifier reports, and the
measured one-sided surface error: the largest and mean distance from a sample of the source
vertices to the simplified surface (sampled densely), in normalized model units (longest side 2).

    python scripts/bench_simplifiers.py [--rounds 3] [MODEL.ply ...]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

from parrender.mesh.geometry import normalize
from parrender.mesh.ply import read_ply

MODELS = Path(__file__).resolve().parent.parent.parent / "shared" / "models"
DEFAULT = ("bunny.ply", "scan_colors_frag115.ply", "box_mixed_faces.ply", "dragon_scans_890k.ply")


def border_vertices(triangles: np.ndarray) -> np.ndarray:
    """Vertex ids on an edge that only one triangle uses."""
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    e = np.sort(e, axis=1)
    _, inv, counts = np.unique(e, axis=0, return_inverse=True, return_counts=True)
    return np.unique(e[counts[inv.ravel()] == 1])


def surface_samples(positions: np.ndarray, triangles: np.ndarray, per_triangle: int = 3) -> np.ndarray:
    """Points on the triangles: their vertices and ``per_triangle`` fixed barycentric points each."""
    rng = np.random.default_rng(0)
    bary = rng.dirichlet((1.0, 1.0, 1.0), size=per_triangle)
    corners = positions[triangles]  # (M, 3, 3)
    inner = np.einsum("kc,mcd->mkd", bary, corners).reshape(-1, 3)
    return np.concatenate([positions[np.unique(triangles)], inner])


def one_sided_error(src: np.ndarray, samples: np.ndarray, count: int = 400) -> tuple[float, float]:
    """(max, mean) distance from ``count`` random source vertices to the nearest sample point."""
    rng = np.random.default_rng(1)
    pick = src[rng.choice(src.shape[0], size=min(count, src.shape[0]), replace=False)]
    best = np.full(pick.shape[0], np.inf)
    for s in range(0, samples.shape[0], 20000):
        chunk = samples[s : s + 20000]
        d = ((pick[:, None, :] - chunk[None, :, :]) ** 2).sum(axis=2).min(axis=1)
        best = np.minimum(best, d)
    dist = np.sqrt(best)
    return float(dist.max()), float(dist.mean())


def run_meshopt(positions, triangles, lock):
    """meshoptimizer's simplify (parrender's binding) with the given vertices locked, absolute error."""
    from parrender.mesh.lod_simplify import simplify

    out, err = simplify(triangles.reshape(-1), positions, lock, triangles.shape[0] // 2)
    return positions, out.reshape(-1, 3).astype(np.int64), err


def run_fast(positions, triangles, lock):
    """fast-simplification (PyVista's quadric decimation) to half the triangles."""
    import fast_simplification as fs

    p, t = fs.simplify(positions, triangles.astype(np.int64), target_reduction=0.5)
    return np.asarray(p, np.float32), np.asarray(t, np.int64), float("nan")


def main() -> None:
    """Measure both simplifiers on each model and print a table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="*", default=[str(MODELS / m) for m in DEFAULT])
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    print("model | simplifier | triangles in | out | ms (median) | Mtri/s | border kept | "
          "attributes follow | reported error | max error | mean error")  # fmt: skip
    for path in args.models:
        mesh = read_ply(path)
        positions, _ = normalize(mesh.positions)
        positions = np.ascontiguousarray(positions, np.float32)
        tris = np.asarray(mesh.triangles, np.int64)
        border = border_vertices(tris)
        lock = np.zeros(positions.shape[0], np.uint8)
        for name, fn, mode in (("meshoptimizer", run_meshopt, "free"),
                               ("meshoptimizer", run_meshopt, "border locked"),
                               ("fast-simplification", run_fast, "")):  # fmt: skip
            lk = lock.copy()
            if mode == "border locked":
                lk[border] = 1
            times = []
            for _ in range(args.rounds):
                t0 = time.perf_counter()
                out_p, out_t, reported = fn(positions, tris, lk)
                times.append(time.perf_counter() - t0)
            ms = 1e3 * statistics.median(times)
            if out_p is positions:
                kept = 1.0 if border.size == 0 else np.isin(border, out_t).mean()
                follows = "yes (input vertices)"
            else:
                # a border vertex is kept when some output vertex sits exactly on it
                view = lambda a: np.ascontiguousarray(a).view(np.dtype((np.void, 12))).ravel()
                kept = 1.0 if border.size == 0 else np.isin(view(positions[border]), view(out_p)).mean()
                follows = "no (new vertices)"
            emax, emean = one_sided_error(positions, surface_samples(out_p, out_t)) if len(out_t) else (0, 0)
            label = f"{name} {mode}".strip()
            print(f"{Path(path).name} | {label} | {tris.shape[0]} | {out_t.shape[0]} | {ms:.1f} | "
                  f"{tris.shape[0] / ms / 1e3:.2f} | {kept:.3f} | {follows} | {reported:.2e} | "
                  f"{emax:.2e} | {emean:.2e}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
