"""Compositing between MPI ranks, measured: bytes, messages, compression and time per strategy.

Usage (every rank renders its DB part of the model with ``render_frame``, then each strategy
composites the same images, interleaved frame by frame)::

    mpiexec -n 4 python scripts/cluster_bench.py [MODEL] [--size 1920x1080] [--frames 5]
        [--strategies direct-send,binary-swap,radix-k] [--k 8] [--depth float32|uint16] [--json out.json]

Rank 0 prints, per strategy, the slowest rank's compositing time (median over frames), the most any
rank sent and received in the compositing rounds (MB and image-sizes, one image-size being the dense
colour + depth of the frame) against binary-swap's bound 2(1 - 1/N) and against the dense pattern
of the strategy's schedule, messages per rank and the gather's bytes; then each rank's run-length
compression of its own image; the same split composited by the shared-memory engine's kernel
(``parallel/compositing``, one thread, on ROI-packed layers as the engine's workers hand them
over); and the JPEG gather levels (``color_transfer``) with their bytes and image error against the
lossless frame. Every composite is checked against the kernel's frame (``exact`` column).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from parrender import knobs
from parrender.cluster.comm import MPICommunicator, MPIUnavailable
from parrender.cluster.compositing import STRATEGIES, RankImage

MB = 1e6


def parse_args(argv=None) -> argparse.Namespace:
    """The command line (argparse: a bad value is one error line, exit 2)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("model", nargs="?", default=None, help="model (default: the built-in asteroid)")
    p.add_argument("--size", default="1920x1080", help="frame WxH (default 1920x1080)")
    p.add_argument(
        "--frames", type=int, default=5, help="frames (camera spin steps of 30 degrees), default 5"
    )
    p.add_argument("--strategies", default=",".join(STRATEGIES), help="comma-separated strategy names")
    p.add_argument("--k", type=int, default=None, help="radix-k's target k (default: the strategy's)")
    p.add_argument("--depth", choices=("float32", "uint16"), default="float32", help="depth transferred")
    p.add_argument("--no-lossy", action="store_true", help="skip the JPEG gather levels")
    p.add_argument(
        "--interlace",
        action="store_true",
        help="also run every strategy with interlaced images (rows named 'NAME+interlace')",
    )
    p.add_argument("--json", default=None, help="write every rank's per-frame stats here (rank 0)")
    args = p.parse_args(argv)
    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
        if w <= 0 or h <= 0:
            raise ValueError
        args.size = (w, h)
    except ValueError:
        p.error(f"--size: expected WIDTHxHEIGHT, got {args.size!r}")
    names = [s for s in args.strategies.split(",") if s]
    bad = [s for s in names if s not in STRATEGIES]
    if bad or not names:
        p.error(f"--strategies: unknown {bad} (known: {', '.join(STRATEGIES)})")
    args.strategies = names
    if args.frames < 1:
        p.error("--frames: must be at least 1")
    if args.k is not None and args.k < 2:
        p.error("--k: must be at least 2")
    return args


def render_part(comm, model, size, frame: int, depth_dtype: str):
    """This rank's DB part of frame ``frame`` as a RankImage, and its ROI-packed layer for the kernel baseline."""
    from parrender.parallel.compositing.kernels import quantize_depth_unorm16
    from parrender.parallel.pixels import color_pixel
    from parrender.render.camera import fit_distance, spin_camera
    from parrender.render.renderer import RenderSettings
    from parrender.render.single import render_frame

    settings = RenderSettings()
    camera = spin_camera(30 * frame, distance=fit_distance(model.tree, size[0] / size[1]))
    n, me = comm.size, comm.rank
    part = render_frame(model.tree, camera, size, settings, db_range=(me / n, (me + 1) / n))
    color = np.ascontiguousarray(part.color).view(np.uint32).reshape(size[1], size[0])
    depth = np.ascontiguousarray(part.depth, np.float32)
    if depth_dtype == "uint16":
        q = np.empty(depth.size, np.uint16)
        quantize_depth_unorm16(depth.reshape(-1), q)
        depth = q.reshape(depth.shape)
    return RankImage(color, depth, part.result.roi, int(color_pixel(settings.background)))


def quiet_barrier(comm) -> None:
    """A barrier that sleeps instead of spinning: MPI's blocking waits poll a core each, which on an
    oversubscribed machine would steal the cores rank 0's kernel baseline is timed on."""
    request = comm.mpi_comm.Ibarrier()
    while not request.Test():
        time.sleep(0.0005)


def kernel_baseline(images: list[RankImage], repeats: int = 5):
    """The shared-memory engine's compositing kernel on the same layers, one thread: (frame, median ms)."""
    from parrender.parallel.compositing.tables import CompositeTables, composite

    h, w = images[0].shape
    n = len(images)
    rois = np.array([im.roi for im in images], np.int64)
    size = max(1, int(max(r[2] * r[3] for r in rois)))
    color = np.zeros((n, size), np.uint32)
    depth = np.zeros((n, size), images[0].depth.dtype)
    for i, (im, (x, y, rw, rh)) in enumerate(zip(images, rois)):
        color[i, : rw * rh] = im.color[y : y + rh, x : x + rw].reshape(-1)
        depth[i, : rw * rh] = im.depth[y : y + rh, x : x + rw].reshape(-1)
    tables = CompositeTables.from_lists([(0, 0, w, h)], [list(range(n))], out_shape=(h, w))
    slots = np.arange(n, dtype=np.int64)
    out = np.zeros((h, w), np.uint32)
    bg = images[0].background
    composite(tables, out, color, depth, slots, rois, bg)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        composite(tables, out, color, depth, slots, rois, bg, check=False)
        times.append(time.perf_counter() - t0)
    return out.copy(), statistics.median(times) * 1e3


def main(argv=None) -> int:
    """Run the benchmark on every rank; rank 0 prints the tables."""
    args = parse_args(argv)
    try:
        comm = MPICommunicator()
    except MPIUnavailable as exc:
        print(f"cluster_bench: error: {exc}", file=sys.stderr)
        return 2
    from parrender.measure.quality import image_error
    from parrender.mesh.model import load_model

    # rank 0 builds (or validates) the cache first, so the others do not race to write it
    model = load_model(args.model) if comm.rank == 0 else None
    comm.barrier()
    model = model or load_model(args.model)
    n, me = comm.size, comm.rank
    options = {"radix-k": {"k": args.k}} if args.k else {}
    lossy = () if args.no_lossy else tuple(knobs.JPEG_QUALITY)
    runs = [(name, name, {}) for name in args.strategies]
    if args.interlace:
        runs += [(f"{name}+interlace", name, {"interlace": True}) for name in args.strategies]
    records: dict[str, list] = {label: [] for label, _, _ in runs}
    lossy_records: dict[str, list] = {q: [] for q in lossy}
    baseline, compress = [], []
    exact = {label: True for label, _, _ in runs}
    frame_out = (
        np.empty((args.size[1], args.size[0]), np.uint32) if me == 0 else None
    )  # reused, as a frame loop does
    for frame in range(args.frames):
        image = render_part(comm, model, args.size, frame, args.depth)
        everything = comm.gather_object(image)
        reference = None
        if me == 0:
            reference, ms = kernel_baseline(everything)
            baseline.append(ms)
        quiet_barrier(comm)
        for label, name, extra in runs:
            quiet_barrier(comm)
            out, stats = STRATEGIES[name].composite(
                comm, image, 0, out=frame_out, **options.get(name, {}), **extra
            )
            if me == 0:
                exact[label] &= bool(np.array_equal(out, reference))
            records[label].append(comm.gather_object(stats))
        compress.append(comm.gather_object((stats.raw_bytes, stats.encoded_bytes, stats.active_pixels)))
        for level in lossy:
            quiet_barrier(comm)
            out, stats = STRATEGIES["radix-k"].composite(comm, image, 0, color_transfer=level)
            gathered = comm.gather_object(stats)
            if me == 0:
                shape = (args.size[1], args.size[0], 4)
                err = image_error(out.view(np.uint8).reshape(shape), reference.view(np.uint8).reshape(shape))
                lossy_records[level].append((gathered, err))
    if me == 0:
        report(args, n, records, exact, baseline, compress, lossy_records)
    return 0


def report(args, n, records, exact, baseline, compress, lossy_records) -> None:
    """Print the tables (and write the JSON)."""
    raw = records[args.strategies[0]][0][0].raw_bytes
    bound = 2 * (1 - 1 / n)
    pixels = args.size[0] * args.size[1]
    print(
        f"{n} ranks, {args.size[0]}x{args.size[1]}, depth {args.depth}, {args.frames} frames, "
        f"image-size {raw / MB:.2f} MB (colour + depth), model {args.model or 'default (asteroid-500k)'}"
    )
    print()
    print(
        "| strategy | ms median (slowest rank) | sent MB/rank max | recv MB/rank max | exchanged image-sizes "
        "max (measured) | dense pattern: sent / sent + recv image-sizes max | bound 2(1-1/N) | messages/rank max "
        "| gather MB to root | exact |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for name, frames in records.items():
        ms = statistics.median(max(s.seconds for s in f) for f in frames) * 1e3
        sent = statistics.median(max(s.bytes_sent for s in f) for f in frames)
        recv = statistics.median(max(s.bytes_received for s in f) for f in frames)
        exch = statistics.median(max(s.image_sizes_exchanged for s in f) for f in frames)
        base_name = name.split("+")[0]
        opts = {"k": args.k} if args.k and base_name == "radix-k" else {}
        s_, r_, _m = STRATEGIES[base_name].schedule(n, pixels, **opts).traffic()
        gather = statistics.median(sum(s.gather_bytes_received for s in f) for f in frames)
        msgs = max(max(s.messages for s in f) for f in frames)
        print(
            f"| {name} | {ms:.2f} | {sent / MB:.3f} | {recv / MB:.3f} | {exch:.3f} | {s_.max():.3f} / {(s_ + r_).max():.3f} | "
            f"{bound:.3f} | {msgs} | {gather / MB:.3f} | {'yes' if exact[name] else 'NO'} |"
        )
    print()
    print(
        "| strategy | busy ms (not waiting) | encode ms | split + merge ms | decode ms (root) | "
        "waiting for other ranks ms |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for name, frames in records.items():
        # each: the median over frames of the largest rank's value
        busy = statistics.median(max(s.seconds - s.wait_s for s in f) for f in frames) * 1e3
        cols = [
            statistics.median(max(getattr(s, k) for s in f) for f in frames) * 1e3
            for k in ("encode_s", "merge_s", "decode_s", "wait_s")
        ]
        print(f"| {name} | {busy:.2f} | " + " | ".join(f"{c:.2f}" for c in cols) + " |")
    print()
    print(
        f"shared-memory engine kernel, same {n} layers (ROI-packed, one thread): "
        f"{statistics.median(baseline):.2f} ms"
    )
    print()
    print("| rank | active pixels % | raw MB | RLE MB | compression ratio |")
    print("|---:|---:|---:|---:|---:|")
    ratios = []
    for rank in range(n):
        raw_b = statistics.median(c[rank][0] for c in compress)
        enc_b = statistics.median(c[rank][1] for c in compress)
        act = statistics.median(c[rank][2] for c in compress)
        ratios.append(raw_b / enc_b)
        print(
            f"| {rank} | {100 * act / pixels:.1f} | {raw_b / MB:.2f} | {enc_b / MB:.3f} | {raw_b / enc_b:.1f}x |"
        )
    print(f"smallest compression ratio: {min(ratios):.1f}x")
    if lossy_records:
        print()
        print("| gather (radix-k) | gather MB to root | max diff | PSNR dB | % px off >= 5 | IceT rule |")
        print("|---|---:|---:|---:|---:|---|")
        lossless = (
            statistics.median(sum(s.gather_bytes_received for s in f) for f in records.get("radix-k", []))
            if "radix-k" in records
            else float("nan")
        )
        print(f"| lossless | {lossless / MB:.3f} | 0 | inf | 0.000 | yes |")
        for level, rows in lossy_records.items():
            gb = statistics.median(sum(s.gather_bytes_received for s in g) for g, _ in rows)
            md = max(e.max_diff for _, e in rows)
            psnr = min(e.psnr for _, e in rows)
            off = max(e.off_fraction for _, e in rows)
            ok = all(e.passes_icet_rule for _, e in rows)
            print(
                f"| {level} | {gb / MB:.3f} | {md} | {psnr:.1f} | {100 * off:.3f} | {'yes' if ok else 'no'} |"
            )
    if args.json:
        doc = {
            "ranks": n,
            "size": list(args.size),
            "depth": args.depth,
            "model": args.model,
            "strategies": {name: [[vars(s) for s in f] for f in frames] for name, frames in records.items()},
            "kernel_ms": baseline,
            "exact": exact,
        }
        Path(args.json).write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    sys.exit(main())
