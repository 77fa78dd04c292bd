"""The tile queue against the load equalizer and the static split, and its chunk-size sweep, interleaved.

Usage::

    python scripts/bench_tiles.py [--model M] [-c 2d-2 db-2] [--paths zoom-side close-up]
        [--runs none load tiles tiles:320x180 tiles:4] [--size 1280x720] [--frames 120] [--warmup 5]
        [--rounds 3] [--json out.json]

Each ``--runs`` entry is a ``[balance]`` setting: ``none``, ``load``, ``tiles`` (the defaults),
``tiles:WxH`` (``tile_size``, run on ``2d`` configs only) or ``tiles:N`` (``leaves_per_chunk``, on
``db`` configs only). Every round runs, per path and config, every entry once, each in a fresh
``parrender bench`` process (the config written to a temporary file with that ``[balance]``), so
entries compare back to back (A B A B across rounds). Prints per (path, config, entry) the FPS of
the median frame in every round, the median over rounds, the median of the per-round ratios to the
first entry, the median imbalance (max/min worker busy) and, for tile runs, the chunks a frame and
each worker's median share of them.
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


def balance_table(entry: str, mode: str) -> str | None:
    """The ``[balance]`` TOML of a ``--runs`` entry for a compound of ``mode``; None: not for that mode."""
    name, _, knob = entry.partition(":")
    if name not in ("none", "load", "tiles") or (knob and name != "tiles"):
        raise SystemExit(f"bench_tiles: --runs: {entry!r} is not none, load, tiles, tiles:WxH or tiles:N")
    lines = ["[balance]", f'mode = "{name}"']
    if knob:
        if "x" in knob:
            if mode != "2d":
                return None
            w, _, h = knob.partition("x")
            lines.append(f"tile_size = [{int(w)}, {int(h)}]")
        else:
            if mode != "db":
                return None
            lines.append(f"leaves_per_chunk = {int(knob)}")
    return "\n".join(lines) + "\n"


def run_one(args, config_path: Path, path: str, out: Path) -> dict:
    """One ``bench`` run; its JSON."""
    cmd = [
        sys.executable,
        "-m",
        "parrender.cli",
        "bench",
        *([args.model] if args.model else []),
        "-c",
        str(config_path),
        "--size",
        args.size,
        "--frames",
        str(args.frames),
        "--warmup",
        str(args.warmup),
        "--camera-path",
        str(ROOT / "configs" / "paths" / f"{path}.path"),
        "--json",
        str(out),
    ]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"bench_tiles: {' '.join(cmd)} failed:\n{proc.stderr}")
    return json.loads(out.read_text())


def main(argv=None) -> int:
    """Run the rounds and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=None)
    parser.add_argument("-c", "--configs", nargs="+", default=["2d-2", "db-2"])
    parser.add_argument("--paths", nargs="+", default=["zoom-side", "close-up"])
    parser.add_argument("--runs", nargs="+", default=["none", "load", "tiles"])
    parser.add_argument("--size", default="1280x720")
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    results: dict[tuple[str, str, str], list[dict]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-tiles-") as tmp:
        tmp = Path(tmp)
        configs = {}
        for name in args.configs:
            text = (ROOT / "configs" / f"{name}.toml").read_text()
            if "[balance]" in text:
                raise SystemExit(f"bench_tiles: configs/{name}.toml has a [balance] table already")
            mode = next(
                line.split("=")[1].strip().strip('"')
                for line in text.splitlines()
                if line.strip().startswith("mode")
            )
            for entry in args.runs:
                table = balance_table(entry, mode)
                if table is not None:
                    path = tmp / f"{name}-{entry.replace(':', '_')}.toml"
                    path.write_text(text + "\n" + table)
                    configs[(name, entry)] = path
        for r in range(args.rounds):
            for path in args.paths:
                for (name, entry), config_path in configs.items():
                    doc = run_one(args, config_path, path, tmp / "run.json")
                    summary = doc["summary"]
                    chunks = [f["chunks"] for f in doc["frames"] if f.get("chunks") is not None]
                    record = {
                        "round": r,
                        "fps": summary["fps_median"],
                        "imbalance": summary["imbalance_median"],
                        "chunks": chunks,
                    }
                    results.setdefault((path, name, entry), []).append(record)
                    print(
                        f"round {r + 1} {path} {name} {entry}: {record['fps']:.2f} FPS, "
                        f"imbalance {record['imbalance']:.2f}",
                        flush=True,
                    )
    print()
    print(
        f"{args.size}, {args.frames} frames after {args.warmup} warm-up, {args.rounds} interleaved rounds; "
        "FPS of the median frame; ratio = median of per-round ratios to the first entry"
    )
    print(
        "| path | config | balance | FPS per round | FPS median | ratio | imbalance | chunks/frame, worker shares |"
    )
    print("|---|---|---|---|---:|---:|---:|---|")
    for path in args.paths:
        for name in args.configs:
            entries = [e for e in args.runs if (path, name, e) in results]
            if not entries:
                continue
            first = results[(path, name, entries[0])]
            for entry in entries:
                runs = results[(path, name, entry)]
                fps = [x["fps"] for x in runs]
                ratio = statistics.median(x["fps"] / y["fps"] for x, y in zip(runs, first))
                imbalance = statistics.median(x["imbalance"] for x in runs)
                chunk_text = ""
                frames = [c for x in runs for c in x["chunks"]]
                if frames:
                    total = frames[0] and sum(frames[0])
                    shares = [
                        statistics.median(c[i] / max(sum(c), 1) for c in frames)
                        for i in range(len(frames[0]))
                    ]
                    chunk_text = f"{total}, " + " / ".join(f"{s:.2f}" for s in shares)
                print(
                    f"| {path} | {name} | {entry} | {' / '.join(f'{v:.2f}' for v in fps)} | "
                    f"{statistics.median(fps):.2f} | {ratio:.2f}x | {imbalance:.2f} | {chunk_text} |"
                )
    if args.json:
        Path(args.json).write_text(json.dumps({" ".join(k): v for k, v in results.items()}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
