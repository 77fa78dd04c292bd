"""Compositing between 2 MPI ranks against the shared-memory engine's compositing, same split, interleaved.

    python scripts/bench_cluster_engine.py [--model M] [--size 1280x720] [--frames 20] [--rounds 3]

Per round it runs ``parrender bench -c db-2`` (two workers of one engine, direct send through shared
memory) and then, for every strategy between ranks, ``mpiexec -n 2 parrender bench -c cluster-db-2``
with that strategy (two ranks, each rendering the same half of the kd-tree in its own context; the
strategies' order turns every round), all in fresh processes, and reads each run's JSON: the engine's ``composite`` stage median against rank
0's compositing call median (sparse encoding, the strategy's exchanges and the gather included).
Prints each round's figures, the medians over the rounds and their ratio (the issue's target: the
ranks under twice the engine). Also per strategy: bytes rank 0 sent and received per frame and its
image's run-length compression ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def bench(command: list[str], out: Path) -> dict:
    """Run one benchmark command writing ``out``; its JSON document."""
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)
    )
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    done = subprocess.run(
        command + ["--json", str(out)],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    if done.returncode != 0:
        sys.stderr.write(done.stderr)
        raise SystemExit(f"bench_cluster_engine: {' '.join(command)} failed ({done.returncode})")
    return json.loads(out.read_text())


def main(argv: list[str] | None = None) -> int:
    """Run the interleaved rounds and print the figures."""
    from parrender.cluster.compositing.registry import STRATEGIES

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=None, help="model (default: the built-in asteroid-500k)")
    parser.add_argument("--size", default="1280x720")
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--strategies", default=",".join(STRATEGIES))
    args = parser.parse_args(argv)
    mpiexec = shutil.which(
        "mpiexec", path=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
    )
    if mpiexec is None:
        print("bench_cluster: no mpiexec: pip install 'parrender[mpi]'", file=sys.stderr)
        return 2
    strategies = args.strategies.split(",")
    common = ([args.model] if args.model else []) + [
        "--size",
        args.size,
        "--frames",
        str(args.frames),
        "--warmup",
        "3",
    ]
    engine_ms: list[float] = []
    ranks_ms: dict[str, list[float]] = {s: [] for s in strategies}
    traffic: dict[str, list[tuple[float, float, float]]] = {s: [] for s in strategies}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base = (REPO / "configs" / "cluster-db-2.toml").read_text()
        configs = {}
        for name in strategies:
            configs[name] = tmp / f"cluster-db-2-{name}.toml"
            configs[name].write_text(base.replace('compositing = "radix-k"', f'compositing = "{name}"'))
        for r in range(args.rounds):
            doc = bench(
                [sys.executable, "-m", "parrender.cli", "bench", "-c", "db-2", *common], tmp / "engine.json"
            )
            engine_ms.append(doc["summary"]["stages_ms"]["composite"]["median"])
            line = [f"round {r + 1}: engine db-2 composite {engine_ms[-1]:.2f} ms"]
            # the strategies' order turns every round, so none always runs right after the engine
            for name in strategies[r % len(strategies) :] + strategies[: r % len(strategies)]:
                doc = bench(
                    [
                        mpiexec,
                        "-n",
                        "2",
                        sys.executable,
                        "-m",
                        "parrender.cli",
                        "bench",
                        "-c",
                        str(configs[name]),
                        *common,
                    ],
                    tmp / "ranks.json",
                )
                summary = doc["summary"]
                ranks_ms[name].append(summary["composite_ms"]["median"])
                rank0 = summary["ranks"][0]
                traffic[name].append(
                    (
                        rank0["bytes_sent_median"],
                        rank0["bytes_received_median"],
                        rank0["compression_ratio_median"] or float("nan"),
                    )
                )
                line.append(f"{name} {ranks_ms[name][-1]:.2f} ms")
            print(", ".join(line), flush=True)
    engine = float(np.median(engine_ms))
    print(f"\n{args.size}, {args.frames} frames, {args.rounds} interleaved rounds; medians over the rounds")
    print(
        f"{'run':<28} {'composite ms':>12} {'x engine':>9} {'rank 0 sent KiB':>16} {'recv KiB':>9} {'RLE x':>6}"
    )
    print(f"{'engine db-2 (shared memory)':<28} {engine:>12.2f} {1.0:>9.2f}")
    for name in strategies:
        ms = float(np.median(ranks_ms[name]))
        sent, recv, ratio = (float(np.median([t[i] for t in traffic[name]])) for i in range(3))
        print(
            f"{'2 ranks ' + name:<28} {ms:>12.2f} {ms / engine:>9.2f} {sent / 1024:>16,.1f} {recv / 1024:>9,.1f} "
            f"{ratio:>6.1f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
