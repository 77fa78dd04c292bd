"""Predict compositing time between ranks for 2 to 4096 nodes from this machine's measured per-pixel
costs and each strategy's real schedule (``parrender.cluster.model``); check the model against
Kendall et al. (EGPGV 2010).

Usage::

    python scripts/model_cluster.py [--bandwidth 1.25e9] [--latency 1e-5] [--coverage 0.2]
        [--depth float32] [--sizes 1080p,4k,64mp] [--nodes 2,4,...] [--plot model.png]
        [--bgp-slowdown 8] [--check-only | --no-check]

The table: every rank's DB part is a block of a kd-tree over a box seen face-on that covers
``--coverage`` of the frame (the default model covers about 20% at 1080p); a cluster of nodes on
a full-bisection switch, one rank per node, each with one link of ``--bandwidth`` and ``--latency``
per message; colour and depth travel (8 or 6 bytes per active pixel); pieces cut in frame order (the
strategies' default), and for radix-k also from interlaced rows (the ``interlace`` option).

Per-pixel costs come from this machine's numba kernels (``cluster/sparse``), measured at start-up on
a synthetic 1080p image in thread CPU time (robust to other load on the machine).

The check (printed last; exit status 1 when it fails): Kendall et al. composited 64-megapixel images
with radix-k in about 0.08 s on 32K processes of Intrepid, a Blue Gene/P. The model passes when its
prediction under the assumptions below is within a factor of 2 of that figure; it also prints how
each assumption moves the prediction. Assumed, from the machine's published specifications and the
paper's setting: a 3D torus of 8x32x32 quad-core nodes (8192 nodes, 4 ranks per node, Blue Gene's
default XYZT rank mapping), 425 MB/s per link and direction, 6 links driven at once by each node, 3
microseconds per message; a volume renderer's 32x32x32 blocks in rank order (x fastest) filling the
frame face-on; float RGBA pixels (16 bytes) without depth; the load balanced across each group's
pieces (the paper balances it at run time; here interlaced rows); per-pixel costs ``--bgp-slowdown``
(default 8) times this machine's (an 850 MHz PowerPC 450 core against this x86 core running
vectorised kernels); the time to a distributed image (no gather).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from parrender.cluster import model
from parrender.cluster.compositing import STRATEGIES

SIZES = {"1080p": (1920, 1080), "4k": (3840, 2160), "64mp": (8192, 8192)}
NODES = (2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096)
PUBLISHED_SECONDS = 0.08
"""Kendall et al. (EGPGV 2010): radix-k, 64 MP, 32K processes of Intrepid."""
CHECK_FACTOR = 2.0
"""How far the prediction may be from the published figure for the check to pass."""
KENDALL_RANKS = 32768
KENDALL_SIZE = (8192, 8192)
KENDALL_GRID = (32, 32, 32)
INTERLACED = "radix-k interlaced"
BLUE_GENE_P = model.Network(bandwidth=425e6, latency=3e-6, ports=6, ranks_per_node=4, torus=(8, 32, 32))
"""Intrepid as the check assumes it (see the module docstring)."""


def measure_costs(repeats: int = 7) -> model.PixelCosts:
    """Time the kernels on a synthetic 1080p frame (a disc of geometry over half of it) and one merge
    of two fully active images."""
    from parrender.cluster import sparse

    rng = np.random.default_rng(0)
    h, w = 1080, 1920
    color = rng.integers(0, 2**32, (h, w), dtype=np.uint32)
    yy, xx = np.mgrid[0:h, 0:w]
    depth = np.where(
        (xx - w / 2) ** 2 + (yy - h / 2) ** 2 < (0.4 * h) ** 2, rng.uniform(0, 0.9, (h, w)), 1.0
    ).astype(np.float32)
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
    # a merge of two full images walks 2 h w pixels
    return model.PixelCosts(t_enc / (h * w), t_merge / (2 * h * w), t_dec / (h * w))


def predict_table(
    name: str,
    nodes: int,
    size: tuple[int, int],
    network: model.Network,
    bpp: int,
    coverage: float,
    costs: model.PixelCosts,
    interlace: bool,
) -> model.Prediction:
    """One cell of the scaling table: ``nodes`` kd-tree parts of a box covering ``coverage``."""
    w, h = size
    sched = STRATEGIES[name].schedule(nodes, w * h)
    return model.predict(
        sched, model.block_footprints(nodes, w, h, coverage, "kd"), costs, network, bpp, interlace
    )


def predict_kendall(
    costs: model.PixelCosts,
    network: model.Network = BLUE_GENE_P,
    bpp: int = 16,
    order: str = "row",
    interlace: bool = True,
    dense: bool = False,
) -> model.Prediction:
    """The check's run (see the module docstring), with one assumption changed where asked."""
    w, h = KENDALL_SIZE
    sched = STRATEGIES["radix-k"].schedule(KENDALL_RANKS, w * h)
    fp = (
        model.dense_footprints(KENDALL_RANKS, w, h)
        if dense
        else model.block_footprints(KENDALL_RANKS, w, h, 1.0, order, KENDALL_GRID)
    )
    return model.predict(sched, fp, costs, network, bpp, interlace)


def parse_args(argv=None) -> argparse.Namespace:
    """The command line."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--bandwidth", type=float, default=1.25e9, help="link bytes/s (default 1.25e9: 10 GbE)")
    p.add_argument("--latency", type=float, default=1e-5, help="seconds per message (default 1e-5)")
    p.add_argument(
        "--coverage",
        type=float,
        default=0.2,
        help="share of the frame the model covers (default 0.2: the default model at 1080p)",
    )
    p.add_argument("--depth", choices=("float32", "uint16"), default="float32", help="depth transferred")
    p.add_argument("--sizes", default="1080p,4k,64mp", help=f"comma-separated of {', '.join(SIZES)}")
    p.add_argument("--nodes", default=",".join(map(str, NODES)), help="comma-separated node counts (2-4096)")
    p.add_argument("--bgp-slowdown", type=float, default=8.0, help="per-pixel cost factor for Blue Gene/P")
    p.add_argument("--plot", default=None, help="write the scaling plot (PNG) here")
    which = p.add_mutually_exclusive_group()
    which.add_argument(
        "--check-only", action="store_true", help="only the check against the published figure"
    )
    which.add_argument("--no-check", action="store_true", help="only the table")
    args = p.parse_args(argv)
    if args.bandwidth <= 0 or args.latency < 0 or not 0 < args.coverage <= 1 or args.bgp_slowdown <= 0:
        p.error("--bandwidth must be > 0, --latency >= 0, --coverage in (0, 1], --bgp-slowdown > 0")
    sizes = [s for s in args.sizes.lower().split(",") if s]
    if not sizes or any(s not in SIZES for s in sizes):
        p.error(f"--sizes: expected names from {', '.join(SIZES)}, got {args.sizes!r}")
    args.sizes = sizes
    try:
        args.nodes = [int(n) for n in args.nodes.split(",") if n]
    except ValueError:
        p.error(f"--nodes: expected comma-separated integers, got {args.nodes!r}")
    if not args.nodes or any(not 2 <= n <= 4096 for n in args.nodes):
        p.error(f"--nodes: each must be 2 to 4096, got {args.nodes}")
    return args


def print_table(args, costs: model.PixelCosts) -> dict:
    """The scaling table per frame size; returns the predictions by (size, nodes)."""
    network = model.Network(args.bandwidth, args.latency)
    bpp = 4 + (4 if args.depth == "float32" else 2)
    print(
        f"link {args.bandwidth / 1e9:.3g} GB/s, {args.latency * 1e6:.3g} us per message, one rank per node on a "
        f"switch, coverage {args.coverage:g}, {bpp} bytes per active pixel (colour + {args.depth} depth)"
    )
    print()
    names = list(STRATEGIES)
    results = {}
    for size_name in args.sizes:
        size = SIZES[size_name]
        print(
            f"**{size_name}** ({size[0]}x{size[1]}): predicted ms to a distributed image (+ gather to root); "
            "radix-k's most bytes sent by one rank, and its worst round's imbalance (most pixels received by "
            "one rank over the mean) in frame order / interlaced"
        )
        print()
        print(
            "| nodes | "
            + " | ".join(names)
            + " | radix-k interlaced | radix-k MB sent/rank | radix-k imbalance |"
        )
        print("|---:|" + "---:|" * (len(names) + 3))
        for n in args.nodes:
            preds = {
                name: predict_table(name, n, size, network, bpp, args.coverage, costs, False)
                for name in names
            }
            preds[INTERLACED] = predict_table("radix-k", n, size, network, bpp, args.coverage, costs, True)
            results[(size_name, n)] = preds
            cells = [f"{p.composite * 1e3:.2f} (+{p.gather * 1e3:.1f})" for p in preds.values()]
            worst = [
                max((r.imbalance for r in preds[k].rounds), default=1.0) for k in ("radix-k", INTERLACED)
            ]
            print(
                f"| {n} | " + " | ".join(cells) + f" | {preds['radix-k'].max_sent_bytes / 1e6:.3f} | "
                f"{worst[0]:.1f} / {worst[1]:.1f} |"
            )
        print()
    return results


def check(costs: model.PixelCosts, slowdown: float) -> bool:
    """Print the prediction for the published run and how each assumption moves it; True if it passes."""
    bgp = costs.scaled(slowdown)
    central = predict_kendall(bgp)
    ratio = central.composite / PUBLISHED_SECONDS
    ok = 1 / CHECK_FACTOR <= ratio <= CHECK_FACTOR
    print(
        f"check against Kendall et al. (EGPGV 2010): radix-k, {KENDALL_RANKS} ranks, 64 MP in "
        f"{PUBLISHED_SECONDS} s on Blue Gene/P (assumptions: scripts/model_cluster.py's docstring)"
    )
    print(
        f"  predicted {central.composite:.3f} s to a distributed image, {ratio:.2f}x the published figure: "
        + ("within" if ok else "NOT within")
        + f" a factor of {CHECK_FACTOR:g}"
    )
    print(
        "  rounds (ms on the critical path / of it the torus links' contention):",
        ", ".join(f"{r.seconds * 1e3:.1f}/{r.contention * 1e3:.1f}" for r in central.rounds),
    )
    print("  one assumption changed at a time:")
    variants = [
        ("RGBA8 pixels (4 bytes)", {"bpp": 4}),
        ("pieces cut in frame order (no load balancing)", {"interlace": False}),
        ("blocks in kd-tree order", {"order": "kd"}),
        ("a 16x16x32 torus", {"network": replace(BLUE_GENE_P, torus=(16, 16, 32))}),
        ("no link contention (a full-bisection network)", {"network": replace(BLUE_GENE_P, torus=None)}),
        (
            "one rank per node (32K nodes on a switch)",
            {"network": replace(BLUE_GENE_P, ranks_per_node=1, torus=None)},
        ),
        ("every rank covering the frame (dense)", {"dense": True}),
    ]
    for label, change in variants:
        p = predict_kendall(bgp, **change)
        print(f"    {label}: {p.composite:.3f} s ({p.composite / PUBLISHED_SECONDS:.2f}x)")
    for factor in (slowdown / 2, slowdown * 2):
        p = predict_kendall(costs.scaled(factor))
        print(
            f"    per-pixel costs x{factor:g}: {p.composite:.3f} s ({p.composite / PUBLISHED_SECONDS:.2f}x)"
        )
    return ok


def main(argv=None) -> int:
    """Print the table and the check; write the plot."""
    args = parse_args(argv)
    costs = measure_costs()
    print(
        f"per-pixel costs measured here: encode {costs.encode * 1e9:.2f} ns/px scanned, merge "
        f"{costs.merge * 1e9:.2f} ns/px walked, decode {costs.decode * 1e9:.2f} ns/px"
    )
    print()
    if not args.check_only:
        results = print_table(args, costs)
        if args.plot:
            plot(args, list(STRATEGIES) + [INTERLACED], results)
            print(f"plot: {args.plot}")
            print()
    return 0 if args.no_check or check(costs, args.bgp_slowdown) else 1


def plot(args, names, results) -> None:
    """Predicted time to a distributed image against node count, one panel per frame size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(args.sizes), figsize=(5 * len(args.sizes), 4), squeeze=False)
    for ax, size_name in zip(axes[0], args.sizes):
        for name in names:
            ax.plot(
                args.nodes,
                [results[(size_name, n)][name].composite * 1e3 for n in args.nodes],
                marker="o",
                label=name,
            )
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
