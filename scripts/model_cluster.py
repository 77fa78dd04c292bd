"""Predict compositing time between ranks for 2 to 4096 nodes, from this machine's measured per-pixel
costs and each strategy's message pattern; check the model against Kendall et al. (EGPGV 2010).

Usage::

    python scripts/model_cluster.py [--bandwidth 1.25e9] [--latency 1e-5] [--coverage 0.2] [--depth float32]
        [--sizes 1080p,4k,64mp] [--plot model.png] [--costs-from-run] [--bgp-slowdown 8]

Model, per frame (all ranks are equal, so one rank's critical path is the frame's):

* Rank r of N holds a DB part whose screen footprint (active pixels) is ``a(m)`` of the frame for the
  union of m consecutive parts: ``a(m) = coverage * (m / N) ** (2/3)`` (parts are kd-tree / volume cells,
  whose projected area shrinks as the 2/3 power of their volume), capped at ``coverage``.
* Encode: a rank scans its ROI, taken as twice its footprint, at the measured encode cost per pixel.
* Each round of the strategy's schedule (``Strategy.schedule``: binary-swap's fold, radix-kr groups,
  direct-send's one round) costs, in its largest group (g members, k keepers, range S pixels, each
  member holding the union of m parts): latency x (g - 1) messages, plus the larger of the bytes sent and
  received over the link bandwidth, ``(g - 1) * S / k * a(m) * bytes_per_pixel`` (run-length encoded:
  only active pixels travel, 8 run bytes per run neglected), plus the measured merge cost per active
  pixel received. Links are full duplex; the network is not a bottleneck beyond each rank's link.
* Gather: root receives the final pieces, ``coverage * P * bytes_per_pixel`` over its link, and latency x (owners - 1);
  decode at the measured cost per pixel of the frame.

Per-pixel costs come from this machine's numba kernels (``cluster/sparse``), measured at start-up on a
synthetic 1080p image (encode per scanned pixel, merge per active pixel, decode per frame pixel), in
thread CPU time (robust to other load on the machine).

Check: Kendall et al. composited 64-megapixel images with radix-k in about 0.08 s on 32K processes
of Intrepid (Blue Gene/P). The script prints the model's prediction for that run under two footprint
assumptions, sparse (the 2/3 law above) and dense (every rank covers the frame), which bracket it.
Assumed for that machine: 425 MB/s per torus link, 6 links driven at once, 3 microseconds MPI
latency, RGBA pixels without depth (their volume renderer blends) of 4 bytes (RGBA8) or 16 bytes (float
RGBA; the script prints both, the paper's format being the one assumption it cannot pin), the image fully
covered by the volume,
per-pixel costs ``--bgp-slowdown`` (default 8) times this machine's (an 850 MHz PowerPC 450 core
against this Xeon core running vectorised kernels), and the time to a distributed image (no gather).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from parrender.cluster.compositing import STRATEGIES  # noqa: E402

SIZES = {"1080p": (1920, 1080), "4k": (3840, 2160), "64mp": (8192, 8192)}
NODES = (2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096)
KENDALL = {"ranks": 32768, "size": (8192, 8192), "seconds": 0.08, "bandwidth": 425e6, "latency": 3e-6,
           "bytes_per_pixel": (4, 16), "coverage": 1.0, "ports": 6}
"""The published point and the machine assumed for it (Intrepid, Blue Gene/P)."""


@dataclass(frozen=True)
class PixelCosts:
    """Seconds per pixel of this machine's sparse kernels."""

    encode: float  # per ROI pixel scanned
    merge: float  # per active pixel merged
    decode: float  # per frame pixel written

    def scaled(self, factor: float) -> PixelCosts:
        """The same costs on a machine ``factor`` times slower."""
        return PixelCosts(self.encode * factor, self.merge * factor, self.decode * factor)


def measure_costs(repeats: int = 7) -> PixelCosts:
    """Time the kernels on a synthetic 1080p frame (half of it covered by geometry) and one merge of two
    fully active images."""
    from parrender.cluster import sparse

    rng = np.random.default_rng(0)
    h, w = 1080, 1920
    color = rng.integers(0, 2**32, (h, w), dtype=np.uint32)
    yy, xx = np.mgrid[0:h, 0:w]
    depth = np.where((xx - w / 2) ** 2 + (yy - h / 2) ** 2 < (0.4 * h) ** 2, rng.uniform(0, 0.9, (h, w)),
                     1.0).astype(np.float32)
    full = rng.uniform(0, 0.9, (h, w)).astype(np.float32)
    roi = (0, 0, w, h)

    def median(fn):
        # CPU time of this thread, not wall time: on a shared, loaded machine wall time counts the other
        # processes' turns on the core, which no node of a cluster would pay
        fn()
        ts = []
        for _ in range(repeats):
            t0 = time.thread_time()
            fn()
            ts.append(time.thread_time() - t0)
        return statistics.median(ts)

    t_enc = median(lambda: sparse.encode(color, depth, roi))
    a = sparse.encode(color, full, roi)
    b = sparse.encode(color, rng.uniform(0, 0.9, (h, w)).astype(np.float32), roi)
    t_merge = median(lambda: sparse.merge(a, b))
    out = np.empty((h, w), np.uint32)
    img = sparse.encode(color, depth, roi)
    t_dec = median(lambda: sparse.decode_into(img, out, 0))
    return PixelCosts(t_enc / (h * w), t_merge / (h * w), t_dec / (h * w))


FOOTPRINT_EXPONENT = 2.0 / 3.0
"""How a DB part's screen footprint shrinks with its share of the model (projected area of a 3D cell)."""


def footprint(m: float, n: int, coverage: float, exponent: float = FOOTPRINT_EXPONENT) -> float:
    """Active share of the frame of the union of m of n DB parts (see the module docstring); exponent 0:
    every part covers the whole ``coverage`` (dense images)."""
    return min(coverage, coverage * (m / n) ** exponent)


@dataclass(frozen=True)
class Prediction:
    """One predicted frame: seconds by phase and what one rank moved."""

    encode: float
    rounds: float
    gather: float
    bytes_per_rank: float
    messages_per_rank: int

    @property
    def composite(self) -> float:
        """Encode and rounds: the time to a distributed image."""
        return self.encode + self.rounds

    @property
    def total(self) -> float:
        """With the gather to root."""
        return self.composite + self.gather


def predict(name: str, ranks: int, size: tuple[int, int], bandwidth: float, latency: float, bpp: float,
            coverage: float, costs: PixelCosts, ports: int = 1, exponent: float = FOOTPRINT_EXPONENT) -> Prediction:
    """The model's frame for one strategy (see the module docstring); ``ports``: links a rank drives at
    once (1 for one NIC; a torus node reaches up to 6 partners concurrently)."""
    pixels = size[0] * size[1]
    sched = STRATEGIES[name].schedule(ranks, pixels)
    encode = costs.encode * min(pixels, 2 * footprint(1, ranks, coverage, exponent) * pixels)
    rounds = 0.0
    moved = 0.0
    messages = 0
    m = 1.0
    for groups in sched.rounds:
        g = max(groups, key=lambda gr: len(gr.ranks))
        members, k = len(g.ranks), g.keepers
        span = g.bounds[-1] - g.bounds[0]
        active = footprint(m, ranks, coverage, exponent)
        piece_px = span / k * active
        recv_px = (members - 1) * piece_px
        send_px = (k - 1) * piece_px if members == k else k * piece_px  # remainder ranks send all k
        wire = max(recv_px, send_px) * bpp
        rounds += latency * (members - 1) + wire / (bandwidth * min(ports, max(members - 1, 1))) \
            + costs.merge * recv_px
        moved += (recv_px + min(send_px, (k - 1) * piece_px)) * bpp
        messages += max(members - 1, 1)
        m *= members
    owners = len(sched.pieces)
    gather = latency * (owners - 1) + coverage * pixels * bpp / bandwidth + costs.decode * pixels
    return Prediction(encode, rounds, gather, moved, messages)


def parse_args(argv=None) -> argparse.Namespace:
    """The command line."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--bandwidth", type=float, default=1.25e9, help="link bytes/s (default 1.25e9: 10 GbE)")
    p.add_argument("--latency", type=float, default=1e-5, help="message latency in s (default 1e-5)")
    p.add_argument("--coverage", type=float, default=0.2,
                   help="share of the frame the model covers (default 0.2: the default model at 1080p)")
    p.add_argument("--depth", choices=("float32", "uint16"), default="float32", help="depth transferred")
    p.add_argument("--sizes", default="1080p,4k,64mp", help=f"comma-separated of {', '.join(SIZES)}")
    p.add_argument("--bgp-slowdown", type=float, default=8.0, help="per-pixel cost factor for Blue Gene/P")
    p.add_argument("--plot", default=None, help="write the scaling plot (PNG) here")
    args = p.parse_args(argv)
    if args.bandwidth <= 0 or args.latency < 0 or not 0 < args.coverage <= 1 or args.bgp_slowdown <= 0:
        p.error("--bandwidth must be > 0, --latency >= 0, --coverage in (0, 1], --bgp-slowdown > 0")
    sizes = [s for s in args.sizes.lower().split(",") if s]
    if not sizes or any(s not in SIZES for s in sizes):
        p.error(f"--sizes: expected names from {', '.join(SIZES)}, got {args.sizes!r}")
    args.sizes = sizes
    return args


def main(argv=None) -> int:
    """Print the table and the check; write the plot."""
    args = parse_args(argv)
    costs = measure_costs()
    bpp = 4 + (4 if args.depth == "float32" else 2)
    print(f"per-pixel costs measured here: encode {costs.encode * 1e9:.2f} ns/px scanned, merge "
          f"{costs.merge * 1e9:.2f} ns/active px, decode {costs.decode * 1e9:.2f} ns/px")
    print(f"link {args.bandwidth / 1e9:.3g} GB/s, latency {args.latency * 1e6:.3g} us, coverage {args.coverage:g}, "
          f"{bpp} bytes per active pixel (colour + {args.depth} depth)")
    print()
    names = list(STRATEGIES)
    results = {}
    for size_name in args.sizes:
        size = SIZES[size_name]
        print(f"**{size_name}** ({size[0]}x{size[1]}): predicted ms to a distributed image (+ gather to root)")
        print()
        print("| nodes | " + " | ".join(names) + " | radix-k MB/rank | radix-k messages/rank |")
        print("|---:|" + "---:|" * (len(names) + 2))
        for n in NODES:
            preds = {name: predict(name, n, size, args.bandwidth, args.latency, bpp, args.coverage, costs)
                     for name in names}
            results[(size_name, n)] = preds
            cells = [f"{p.composite * 1e3:.2f} (+{p.gather * 1e3:.1f})" for p in preds.values()]
            rk = preds["radix-k"]
            print(f"| {n} | " + " | ".join(cells) + f" | {rk.bytes_per_rank / 1e6:.3f} | {rk.messages_per_rank} |")
        print()

    k = KENDALL
    bgp = costs.scaled(args.bgp_slowdown)
    print(f"check against Kendall et al. (EGPGV 2010): radix-k, {k['ranks']} ranks, 64 MP in {k['seconds']} s on "
          f"Blue Gene/P, assumed {k['bandwidth'] / 1e6:.0f} MB/s per torus link, {k['ports']} links at once, "
          f"{k['latency'] * 1e6:.0f} us latency, RGBA without depth, per-pixel costs x{args.bgp_slowdown:g}:")
    for label, exponent in (("sparse (footprints shrink as (m/N)^(2/3))", FOOTPRINT_EXPONENT),
                            ("dense (every rank covers the frame)", 0.0)):
        for bpp_k in k["bytes_per_pixel"]:
            check = predict("radix-k", k["ranks"], k["size"], k["bandwidth"], k["latency"], bpp_k, k["coverage"],
                            bgp, ports=k["ports"], exponent=exponent)
            print(f"  {label}, {bpp_k} bytes/pixel: predicted {check.composite:.3f} s (encode {check.encode:.3f}, "
                  f"rounds {check.rounds:.3f}), {check.composite / k['seconds']:.2f}x the published figure")
    if args.plot:
        plot(args, names, results)
        print(f"plot: {args.plot}")
    return 0


def plot(args, names, results) -> None:
    """Predicted time to a distributed image against node count, one panel per frame size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(args.sizes), figsize=(5 * len(args.sizes), 4), squeeze=False)
    for ax, size_name in zip(axes[0], args.sizes):
        for name in names:
            ax.plot(NODES, [results[(size_name, n)][name].composite * 1e3 for n in NODES], marker="o", label=name)
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("nodes")
        ax.set_ylabel("ms to a distributed image")
        ax.set_title(f"{size_name}, {args.bandwidth / 1e9:.3g} GB/s, {args.latency * 1e6:.3g} us")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(args.plot, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
