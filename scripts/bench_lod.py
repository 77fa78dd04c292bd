#!/usr/bin/env python
"""Level of detail against full detail: FPS ratio and image error, interleaved rounds.

Usage::

    python scripts/bench_lod.py [MODEL] [--size 1280x720] [--errors 1] [--runs single,db-2]
        [--frames 5] [--rounds 3] [--path configs/paths/fly-in.path --path-step 10] [--json out.json]
    python scripts/bench_lod.py --survey [--errors 0.5,1]     # every PLY next to MODEL: image error only
    python scripts/bench_lod.py [MODEL] --build-rate [--rounds 2]  # the hierarchy's build rate

For each run (``single``: one in-process context; a config name such as ``db-2``: the engine
with that shipped config) every round renders ``--frames`` frames of the default view (the
model fitted to the view, as ``bench`` frames it) at ``lod_error`` 0 and at each ``--errors``
value, back to back (A B A B), and takes each value's FPS ratio to that round's full-detail FPS;
the medians of those per-round ratios are printed. Image error against the full-detail frame of
one context (the reference every decomposition must match): the share of pixels off by 5 or more
in a channel (IceT's rule allows 0.1 %), PSNR, and holes: background pixels more than 2 pixels
inside the full-detail silhouette.

``--path`` also walks a camera path (every ``--path-step``-th frame) at each error value, once per
round: per frame the error figures and the single-context FPS (the median over the rounds); it
prints the worst frame and the slowest frame's FPS as a share of the first (whole-model) frame's.

``--against OTHER`` (single context) also renders OTHER's default view in every round, right after
MODEL's, at each value, and prints MODEL's FPS as a share of OTHER's (median of per-round ratios):
``synth:asteroid:20000000 --against synth:asteroid:1000000`` asks whether the frame's cost follows
the screen or the model.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OFF_THRESHOLD = 5
HOLE_MARGIN = 2


def image_figures(image: np.ndarray, reference: np.ndarray, ref_background: np.ndarray, background) -> dict:
    """Pixels off (share, >= 5 in a channel), PSNR (dB) and holes of ``image`` against ``reference``.

    ``ref_background`` marks the reference's background pixels, ``background`` the image's.
    """
    diff = np.abs(image[..., :3].astype(np.int16) - reference[..., :3].astype(np.int16))
    off = float(np.mean(diff.max(axis=-1) >= OFF_THRESHOLD))
    mse = float(np.mean(diff.astype(np.float64) ** 2))
    psnr = float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)
    inside = ~ref_background
    # the silhouette eroded by HOLE_MARGIN pixels: pixels whose whole (2m+1)^2 neighbourhood is covered
    m = HOLE_MARGIN
    padded = np.pad(inside, m, constant_values=False)
    h, w = inside.shape
    deep = np.ones_like(inside)
    for dy in range(2 * m + 1):
        for dx in range(2 * m + 1):
            deep &= padded[dy : dy + h, dx : dx + w]
    holes = int((deep & background).sum())
    return {"off": off, "psnr": psnr, "holes": holes}


def _background(color: np.ndarray) -> np.ndarray:
    return (color[..., :3] == 0).all(axis=-1)


class SingleRun:
    """One in-process context rendering every error value (one renderer each, uploaded once)."""

    def __init__(self, model, size, errors):
        from parrender.render.context import create_context
        from parrender.render.renderer import Renderer, RenderSettings

        self.ctx = create_context()
        self.size = size
        self.tree = model.tree
        self.renderers = {e: Renderer(self.ctx, model.tree, RenderSettings(lod_error=e)) for e in errors}

    def frame(self, error, camera):
        """(colour, depth, DrawResult) of one frame."""
        from parrender.render.camera import frame_matrices

        r = self.renderers[error]
        res = r.render(frame_matrices(camera, self.tree, *self.size), size=self.size)
        color, depth = r.read()
        return color, depth, res

    def fps(self, error, camera, frames):
        """Frames per second over ``frames`` frames (after one warm-up frame)."""
        from parrender.render.camera import frame_matrices

        r = self.renderers[error]
        m = frame_matrices(camera, self.tree, *self.size)
        r.render(m, size=self.size)
        t0 = time.perf_counter()
        for _ in range(frames):
            r.render(m, size=self.size)
        return frames / (time.perf_counter() - t0)

    def close(self):
        """Release the renderers and the context."""
        for r in self.renderers.values():
            r.release()
        self.ctx.release()


class EngineRun:
    """One engine per error value for a shipped config."""

    def __init__(self, model, size, errors, config_name):
        from parrender.config import load_config, shipped_config_dir
        from parrender.parallel.pipeline import open_engine
        from parrender.render.renderer import RenderSettings

        config = load_config(shipped_config_dir() / f"{config_name}.toml")
        self.engines = {}
        for e in errors:
            eng = open_engine(config, model, size=size, settings=RenderSettings(lod_error=e))
            self.engines[e] = eng.__enter__()

    def frame(self, error, camera):
        """The colour of one frame."""
        return self.engines[error].render(camera)

    def fps(self, error, camera, frames):
        """Frames per second over ``frames`` frames (after one warm-up frame)."""
        eng = self.engines[error]
        eng.render(camera, copy=False)
        t0 = time.perf_counter()
        for _ in range(frames):
            eng.render(camera, copy=False)
        return frames / (time.perf_counter() - t0)

    def close(self):
        """Stop every engine."""
        for eng in self.engines.values():
            eng.__exit__(None, None, None)


def build_rate(args) -> int:
    """Wall and CPU seconds of ``build_lod`` on the model's tree, threads 1 and 2 interleaved over
    ``--rounds`` rounds after a warm-up; source triangles per second of each (median)."""
    from parrender.mesh.lod import build_lod
    from parrender.mesh.model import load_model

    tree = load_model(args.model).tree
    build_lod(tree, threads=1)  # warm-up: numba kernels loaded, pages faulted in
    rates: dict[int, list[tuple[float, float]]] = {1: [], 2: []}
    for rnd in range(args.rounds):
        for threads in (1, 2):
            c0, w0 = time.process_time(), time.perf_counter()
            build_lod(tree, threads=threads)
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            rates[threads].append((wall, cpu))
            print(f"round {rnd} threads {threads}: wall {wall:.2f} s, cpu {cpu:.2f} s", flush=True)
    n = tree.triangle_count
    for threads, rows in rates.items():
        wall = statistics.median(r[0] for r in rows)
        cpu = statistics.median(r[1] for r in rows)
        print(f"threads {threads}: {n / wall / 1e6:.2f}M source triangles/s wall, {n / cpu / 1e6:.2f}M per CPU second "
              f"({n} triangles, median of {args.rounds})")  # fmt: skip
    return 0


def survey(args) -> int:
    """Image error of each ``--errors`` value against full detail on every PLY next to the model
    (the default view, one context): the figures that decide ``lod_error``'s default."""
    from parrender.mesh.model import load_model
    from parrender.render.camera import fit_distance, spin_camera

    w, h = (int(v) for v in args.size.lower().split("x"))
    errors = [float(v) for v in args.errors.split(",")]
    for ply in sorted(Path(args.model).parent.glob("*.ply")):
        model = load_model(str(ply))
        run = SingleRun(model, (w, h), [0.0, *errors])
        camera = spin_camera(0, distance=fit_distance(model.tree, w / h))
        ref_c, ref_d, ref_r = run.frame(0.0, camera)
        for e in errors:
            c, d, r = run.frame(e, camera)
            q = image_figures(c, ref_c, ref_d >= 1.0, d >= 1.0)
            verdict = "ok" if q["off"] <= 0.001 and q["holes"] == 0 else "FAILS"
            print(f"{ply.name}: lod {e:g}: {100 * q['off']:.3f}% off, PSNR {q['psnr']:.1f} dB, {q['holes']} holes, "
                  f"{r.triangle_count} of {ref_r.triangle_count} triangles ({r.cull.lod_count} coarse nodes): "
                  f"{verdict}", flush=True)  # fmt: skip
        run.close()
    return 0


def aliasing(args) -> int:
    """How far the full-detail frame is from itself moved by a fraction of a pixel, and how far each
    ``--errors`` value and full detail are from a supersampled truth (the mean of a 4x4 grid of
    jittered full-detail frames): the scale against which a level of detail's image error reads."""
    from parrender.mesh.model import load_model
    from parrender.render.camera import fit_distance, frame_matrices, spin_camera

    w, h = (int(v) for v in args.size.lower().split("x"))
    errors = [float(v) for v in args.errors.split(",")]
    model = load_model(args.model)
    run = SingleRun(model, (w, h), [0.0, *errors])
    camera = spin_camera(0, distance=fit_distance(model.tree, w / h))

    def frame(error, jitter=(0.0, 0.0)):
        r = run.renderers[error]
        r.render(frame_matrices(camera, run.tree, w, h, jitter=jitter), size=(w, h))
        return r.read()

    ref_c, ref_d = frame(0.0)
    ref_bg = ref_d >= 1.0
    print(
        f"{model.name}: {run.tree.triangle_count:,} triangles, {int((~ref_bg).sum()):,} covered pixels at {w}x{h}"
    )
    for shift in (0.125, 0.25, 0.5):
        c, d = frame(0.0, (shift, 0.0))
        q = image_figures(c, ref_c, ref_bg, d >= 1.0)
        print(f"full detail moved {shift:g} px against full detail: {100 * q['off']:.3f}% off, "
              f"PSNR {q['psnr']:.1f} dB")  # fmt: skip
    grid = (np.arange(4) + 0.5) / 4 - 0.5
    truth = np.mean([frame(0.0, (dx, dy))[0].astype(np.float64) for dx in grid for dy in grid], axis=0)
    truth = np.round(truth).astype(np.uint8)
    for e in [0.0, *errors]:
        c, d = frame(e)
        q = image_figures(c, truth, ref_bg, d >= 1.0)
        name = "full detail" if e == 0.0 else f"lod {e:g}"
        print(f"{name} against the 16-sample truth: {100 * q['off']:.3f}% off, PSNR {q['psnr']:.1f} dB")
    run.close()
    return 0


def main() -> int:
    """Parse the flags, run the rounds, print and optionally save the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", nargs="?", default=str(ROOT.parent / "shared" / "models" / "happy_scans_2m.ply"))
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--errors", default="1", help="comma-separated lod_error values (pixels) against 0")
    ap.add_argument("--runs", default="single,db-2")
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--path", default=None, help="a camera path to walk (single context)")
    ap.add_argument("--path-step", type=int, default=10)
    ap.add_argument(
        "--against", default=None, help="a second model whose FPS each round is held against (single)"
    )
    ap.add_argument("--json", default=None)
    ap.add_argument(
        "--survey",
        action="store_true",
        help="instead: every PLY in the model's folder, default view, image error only (single context)",
    )
    ap.add_argument(
        "--build-rate",
        action="store_true",
        help="instead: time the hierarchy's build on the model's tree, 1 and 2 threads interleaved",
    )
    ap.add_argument(
        "--aliasing",
        action="store_true",
        help="instead: full detail against itself moved by 1/8-1/2 px, and each error value and full detail "
        "against a 16-sample truth (single context, default view)",
    )
    args = ap.parse_args()
    if args.aliasing:
        return aliasing(args)
    if args.survey:
        return survey(args)
    if args.build_rate:
        return build_rate(args)

    from parrender.mesh.model import load_model
    from parrender.render.camera import fit_distance, load_camera_path, spin_camera

    w, h = (int(v) for v in args.size.lower().split("x"))
    size = (w, h)
    errors = [float(v) for v in args.errors.split(",")]
    values = [0.0, *errors]
    t0 = time.perf_counter()
    model = load_model(args.model)
    tree = model.tree
    print(f"model {model.name}: {tree.triangle_count} triangles, {tree.leaf_count} leaves, load "
          f"{time.perf_counter() - t0:.1f} s, hierarchy {'yes' if tree.has_lod else 'no'} "
          f"(built in {tree.lod_build_s:.2f} s)", flush=True)  # fmt: skip
    camera = spin_camera(0, distance=fit_distance(tree, w / h))
    out: dict = {"model": model.name, "size": size, "runs": {}}

    single = SingleRun(model, size, values)
    other = None
    if args.against:
        other_model = load_model(args.against)
        other_camera = spin_camera(0, distance=fit_distance(other_model.tree, w / h))
        other = SingleRun(other_model, size, values)
        print(f"against {other_model.name}: {other_model.tree.triangle_count} triangles", flush=True)
        against: dict = {e: [] for e in values}
    ref_color, ref_depth, ref_res = single.frame(0.0, camera)
    ref_bg = ref_depth >= 1.0
    for run_name in args.runs.split(","):
        run = single if run_name == "single" else EngineRun(model, size, values, run_name)
        try:
            quality = {}
            for e in errors:
                if run is single:
                    color, depth, res = single.frame(e, camera)
                    fig = image_figures(color, ref_color, ref_bg, depth >= 1.0)
                    fig.update(triangles=res.triangle_count, items=res.leaf_count, coarse=res.cull.lod_count)
                else:
                    color = run.frame(e, camera)
                    fig = image_figures(color, ref_color, ref_bg, _background(color))
                quality[e] = fig
            if run is not single:
                full = run.frame(0.0, camera)
                quality[0.0] = image_figures(full, ref_color, ref_bg, _background(full))
            ratios = {e: [] for e in errors}
            fps = {e: [] for e in values}
            for rnd in range(args.rounds):
                base = run.fps(0.0, camera, args.frames)
                fps[0.0].append(base)
                line = [f"round {rnd}: lod 0 {base:.2f} FPS"]
                for e in errors:
                    f = run.fps(e, camera, args.frames)
                    fps[e].append(f)
                    ratios[e].append(f / base)
                    line.append(f"lod {e:g} {f:.2f} FPS ({f / base:.2f}x)")
                if other is not None and run is single:
                    for e in values:
                        f = other.fps(e, other_camera, args.frames)
                        against[e].append(fps[e][-1] / f)
                        line.append(f"{args.against} lod {e:g} {f:.2f} FPS")
                print(f"{run_name} " + ", ".join(line), flush=True)
            result = {}
            for e in errors:
                q = quality[e]
                result[e] = {"fps_ratio_median": statistics.median(ratios[e]),
                             "fps_median": statistics.median(fps[e]), **q}  # fmt: skip
                extra = (
                    f", {q['triangles']} triangles ({q['coarse']} coarse nodes)" if "triangles" in q else ""
                )
                print(f"{run_name} lod {e:g}: {result[e]['fps_ratio_median']:.2f}x the FPS of lod 0 (median of "
                      f"{args.rounds}), {100 * q['off']:.3f}% pixels off, PSNR {q['psnr']:.1f} dB, "
                      f"{q['holes']} hole pixels{extra}", flush=True)  # fmt: skip
            if 0.0 in quality:
                q = quality[0.0]
                print(f"{run_name} lod 0 against one context: {100 * q['off']:.3f}% off, {q['holes']} holes")
            result[0.0] = {"fps_median": statistics.median(fps[0.0]), "triangles": ref_res.triangle_count}
            if other is not None and run is single:
                for e in values:
                    share = statistics.median(against[e])
                    result[e]["fps_share_of_against"] = share
                    print(f"single lod {e:g}: {share:.2f}x the FPS of {args.against} at lod {e:g} "
                          f"(median of {args.rounds} per-round ratios)", flush=True)  # fmt: skip
            out["runs"][run_name] = {str(k): v for k, v in result.items()}
        finally:
            if run is not single:
                run.close()

    if args.path:
        path = load_camera_path(args.path)
        rows = []
        frames = list(range(0, path.loop_frames + 1, max(1, args.path_step)))
        for frame in frames:
            cam = path.camera_at(frame)
            ref_c, ref_d, ref_r = single.frame(0.0, cam)
            row = {"frame": frame, "fps": {}, "triangles": {0.0: ref_r.triangle_count}}
            for e in errors:
                c, d, r = single.frame(e, cam)
                row[e] = image_figures(c, ref_c, ref_d >= 1.0, d >= 1.0)
                row["triangles"][e] = r.triangle_count
            rows.append(row)
        # the FPS of each frame and value is the median over rounds, each round walking the whole
        # path (A B A B over the values at every frame), so one slow second cannot make a frame slow
        samples = {(i, e): [] for i in range(len(rows)) for e in values}
        for _ in range(args.rounds):
            for i, frame in enumerate(frames):
                cam = path.camera_at(frame)
                for e in values:
                    samples[i, e].append(single.fps(e, cam, max(1, args.frames // 2)))
        for i, row in enumerate(rows):
            row["fps"] = {e: statistics.median(samples[i, e]) for e in values}
            frame = row["frame"]
            print(f"path frame {frame}: " + ", ".join(
                f"lod {e:g} {row['fps'][e]:.2f} FPS {row['triangles'][e]} tris"
                + (f" off {100 * row[e]['off']:.3f}% PSNR {row[e]['psnr']:.1f} holes {row[e]['holes']}" if e else "")
                for e in values), flush=True)  # fmt: skip
        for e in errors:
            worst_off = max(r[e]["off"] for r in rows)
            worst_psnr = min(r[e]["psnr"] for r in rows)
            holes = max(r[e]["holes"] for r in rows)
            slowest = min(r["fps"][e] for r in rows) / rows[0]["fps"][e]
            print(f"path lod {e:g}: worst {100 * worst_off:.3f}% off, worst PSNR {worst_psnr:.1f} dB, most holes "
                  f"{holes}; slowest frame {slowest:.2f}x the whole-model frame's FPS")  # fmt: skip
        out["path"] = [{str(k): v for k, v in r.items()} for r in rows]
    single.close()
    if other is not None:
        other.close()
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
