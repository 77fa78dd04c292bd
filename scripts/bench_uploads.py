#!/usr/bin/env python3
"""DB leaf uploads compared: what each worker uploads at start and re-uploads while a balanced
range moves, under each upload policy, in interleaved rounds on the shipped stress paths.

    python scripts/bench_uploads.py                       # db-2, the three shipped paths, 3 rounds
    python scripts/bench_uploads.py -c db-4 --paths configs/paths/close-up.path --rounds 5 \\
        --policies all range range:4            # range:4 = 'range' under a 4 MB leaf budget

Policies: ``all`` (the whole tree at start, ``leaf_upload = "all"``), ``range`` (each worker its
range's leaves, the union re-uploaded when the range grows) and ``range:MB`` / ``all:MB`` (the same
under ``leaf_budget_mb = MB``: a union over the budget is replaced by the range's own leaves, a
worker pages its leaves in). Every run is ``bench`` with ``--balance load``; re-uploads are
counted over the measured frames (not the warm-up). Printed per policy and path, medians
over the rounds: FPS (median frame), the worst frame (a re-upload is a hitch: it sits outside the
balancer's busy time but inside the frame), start-up upload seconds and GPU/resident MB of the
busiest worker, and the re-uploads of all workers together (count, seconds, MB) with the largest
resident size after one.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from parrender.commands.args import parse_size
from parrender.commands.cameras import camera_sequence
from parrender.config import resolve_config
from parrender.measure.benchmark import run_benchmark
from parrender.mesh.model import load_model
from parrender.render.renderer import RenderSettings

MB = 2**20


def policy_settings(text: str) -> RenderSettings:
    """``all``, ``range`` or either with ``:MB`` (a leaf budget) as render settings."""
    upload, _, budget = text.partition(":")
    try:
        return RenderSettings(leaf_upload=upload, leaf_budget_mb=float(budget or 0.0))
    except ValueError as exc:
        raise SystemExit(f"bench_uploads: --policies: {text!r}: {exc}") from None


def measure(model, config, size, settings, path: str, frames: int, warmup: int) -> dict:
    """One run's figures (see the module docstring)."""
    camera_at, desc = camera_sequence(path, None, 0, fit=(model.tree, size))
    result = run_benchmark(model, config, size, settings, frames, warmup, camera_at, desc)
    summary = result.summary()
    uploads = summary["uploads"]  # the measured frames' re-uploads (warm-up ones are not counted)
    busiest = max(uploads, key=lambda u: u["startup_gpu_bytes"] or 0)
    return {
        "fps": summary["fps_median"],
        "worst_ms": summary["frame_ms"]["max"],
        "p95_ms": summary["frame_ms"]["p95"],
        "startup_upload_ms": 1000 * busiest["startup_upload_s"],
        "startup_gpu_mb": busiest["startup_gpu_bytes"] / MB,
        "startup_resident_mb": busiest["startup_resident_bytes"] / MB,
        "reuploads": sum(u["reuploads"] for u in uploads),
        "reupload_ms": 1000 * sum(u["reupload_s"] for u in uploads),
        "reupload_max_ms": 1000 * max(u["reupload_max_s"] for u in uploads),
        "reupload_mb": sum(u["reupload_bytes"] for u in uploads) / MB,
        "resident_max_mb": max(u["resident_bytes_max"] for u in uploads) / MB,
    }


def main(argv=None) -> int:
    """Run the rounds and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-c", "--config", default="db-2")
    parser.add_argument("--model", default=None, help="model source (default: the default model)")
    parser.add_argument("--size", type=parse_size, default=(1280, 720))
    parser.add_argument(
        "--paths", nargs="+", default=sorted(str(p) for p in (ROOT / "configs" / "paths").glob("*.path"))
    )
    parser.add_argument("--policies", nargs="+", default=["all", "range"])
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args(argv)
    config = resolve_config(args.config).with_balance_mode("load")
    settings = {p: policy_settings(p) for p in args.policies}
    model = load_model(args.model)
    runs: dict[tuple[str, str], list[dict]] = {}
    for r in range(args.rounds):
        # A B A B: every round runs each path under every policy, the policy order alternating
        order = args.policies if r % 2 == 0 else args.policies[::-1]
        for path in args.paths:
            for policy in order:
                figures = measure(
                    model,
                    config,
                    args.size,
                    dataclasses.replace(settings[policy]),
                    path,
                    args.frames,
                    args.warmup,
                )
                runs.setdefault((path, policy), []).append(figures)
                # each run's row as it ends: an interrupted study still leaves its figures
                print(f"round {r + 1}: " + _row(path, policy, figures), flush=True)
    print(
        f"\n{args.config}, {model.name} ({model.tree.leaf_count} leaves), {args.size[0]}x{args.size[1]}, balance "
        f"load, {args.frames} frames after {args.warmup}, medians of {args.rounds} interleaved rounds"
    )
    print(_row("path", "policy", {k: k for k in KEYS}))
    print("|" + "---|" * (len(KEYS) + 2))
    for (path, policy), figures in runs.items():
        print(_row(path, policy, {k: statistics.median(f[k] for f in figures) for k in KEYS}))
    return 0


KEYS = (
    "fps",
    "worst_ms",
    "p95_ms",
    "startup_upload_ms",
    "startup_gpu_mb",
    "startup_resident_mb",
    "reuploads",
    "reupload_ms",
    "reupload_max_ms",
    "reupload_mb",
    "resident_max_mb",
)
"""The printed figures, in column order (``measure``'s keys)."""


def _row(path: str, policy: str, figures: dict) -> str:
    """One Markdown table row of ``figures`` (numbers to two decimals)."""
    cells = [figures[k] for k in KEYS]
    return (
        f"| {Path(path).stem} | {policy} | "
        + " | ".join(f"{c:.2f}" if isinstance(c, float) else str(c) for c in cells)
        + " |"
    )


if __name__ == "__main__":
    sys.exit(main())
