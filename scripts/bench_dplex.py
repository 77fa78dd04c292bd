"""Time-multiplexing against one context: throughput, latency and delivery jitter, interleaved.

Usage::

    python scripts/bench_dplex.py [MODEL] [--configs single,dplex-2,dplex-2-paced] [--size 1280x720]
        [--frames 40] [--warmup 6] [--rounds 3] [--json out.json] [-- extra bench flags]

Each round runs every config once, each in a fresh ``parrender bench`` process (A B C A B C ...), so
every ratio compares runs taken back to back on the same machine state. Per run it reads the bench
JSON's ``throughput_fps`` (frames delivered per second), median and p95 ``latency_ms`` (submit to
image) and ``jitter_ms`` (standard deviation of the intervals between delivered frames); it prints
every round, then per config the medians over the rounds and the median of the per-round
throughput ratios to the first config. ``MODEL`` defaults to ``synth:sphere:1000000``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_bench(
    model: str, config: str, size: str, frames: int, warmup: int, extra: list[str], out: Path
) -> dict:
    """One ``parrender bench`` run in a fresh process; its figures from the JSON it writes."""
    cmd = [
        sys.executable,
        "-m",
        "parrender.cli",
        "bench",
        model,
        "-c",
        config,
        "--size",
        size,
        "--frames",
        str(frames),
        "--warmup",
        str(warmup),
        "--json",
        str(out),
        *extra,
    ]
    proc = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if proc.returncode != 0:
        raise SystemExit(
            f"bench_dplex: {config}: bench exited {proc.returncode}: {proc.stderr.strip()[-400:]}"
        )
    doc = json.loads(out.read_text())
    s = doc["summary"]
    return {
        "throughput_fps": s["throughput_fps"],
        "latency_median_ms": s["latency_ms"]["median"],
        "latency_p95_ms": s["latency_ms"]["p95"],
        "jitter_ms": s["jitter_ms"],
        "in_flight": doc["frames_in_flight"],
        "workers": doc["config"]["workers"],
    }


def main(argv=None) -> int:
    """Run the interleaved rounds and print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model", nargs="?", default="synth:sphere:1000000")
    parser.add_argument("--configs", default="single,dplex-2,dplex-2-paced")
    parser.add_argument("--size", default="1280x720")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--warmup", type=int, default=6)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", type=Path, default=None)
    args, extra = parser.parse_known_args(argv)
    extra = [a for a in extra if a != "--"]
    configs = [c for c in args.configs.split(",") if c]
    rounds: list[dict[str, dict]] = []
    with tempfile.TemporaryDirectory(prefix="bench-dplex-") as tmp:
        for r in range(args.rounds):
            figures = {}
            for i, config in enumerate(configs):
                figures[config] = run_bench(
                    args.model,
                    config,
                    args.size,
                    args.frames,
                    args.warmup,
                    extra,
                    Path(tmp) / f"r{r}-c{i}.json",
                )
                f = figures[config]
                ratio = f["throughput_fps"] / figures[configs[0]]["throughput_fps"]
                jitter = "-" if f["jitter_ms"] is None else f"{f['jitter_ms']:.2f}"
                print(
                    f"round {r + 1}  {config:<18} throughput {f['throughput_fps']:7.2f} FPS ({ratio:4.2f}x)  "
                    f"latency {f['latency_median_ms']:7.1f} / p95 {f['latency_p95_ms']:7.1f} ms  "
                    f"jitter {jitter} ms",
                    flush=True,
                )
            rounds.append(figures)
    print(
        f"\nmedians over {args.rounds} rounds ({args.model}, {args.size}, {args.frames} frames after "
        f"{args.warmup} warm-up):"
    )
    summary = {}
    for config in configs:
        per = [rnd[config] for rnd in rounds]
        ratios = [rnd[config]["throughput_fps"] / rnd[configs[0]]["throughput_fps"] for rnd in rounds]
        jitters = [p["jitter_ms"] for p in per if p["jitter_ms"] is not None]
        summary[config] = {
            "throughput_fps": statistics.median(p["throughput_fps"] for p in per),
            "throughput_ratio": statistics.median(ratios),
            "latency_median_ms": statistics.median(p["latency_median_ms"] for p in per),
            "jitter_ms": statistics.median(jitters) if jitters else None,
        }
        s = summary[config]
        jitter = "-" if s["jitter_ms"] is None else f"{s['jitter_ms']:.2f}"
        print(
            f"  {config:<18} throughput {s['throughput_fps']:7.2f} FPS  ratio to {configs[0]} "
            f"{s['throughput_ratio']:4.2f}x  latency {s['latency_median_ms']:7.1f} ms  jitter {jitter} ms"
        )
    if args.json is not None:
        args.json.write_text(
            json.dumps(
                {"args": vars(args) | {"json": str(args.json)}, "rounds": rounds, "summary": summary},
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
