"""How often ``parrender bench --baseline`` raises a false alarm, and how often it catches a real slowdown.

Runs PAIRS real pairs of ``bench`` invocations on this checkout. Each pair is a baseline run
(``--json``), then an unchanged run against it (``--baseline``: exit 1 is a false alarm), then a run
with a planted slowdown against the same baseline (``PARRENDER_PLANTED_SLOWDOWN``, the test aid that
sleeps that share of each frame's time inside the frame loop: exit 1 is a detection). Prints both
counts and exits 0 when false alarms are at most ``--max-false-alarms`` and every slowdown was caught.

    python scripts/check_baseline.py [--model synth:sphere:200000] [--size 640x360] [--frames 80] [--rounds 5]

Extra ``bench`` arguments go after ``--`` (e.g. ``-- --no-engine``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PLANTED_SLOWDOWN_ENV = "PARRENDER_PLANTED_SLOWDOWN"
CLI = "import sys; from parrender.cli import main; sys.exit(main(sys.argv[1:]))"


def bench(args, extra: list[str], out_json: Path | None, baseline: Path | None, slowdown: float) -> tuple:
    """One ``parrender bench`` run; returns (exit code, the baseline sentence or the error)."""
    cmd = [sys.executable, "-c", CLI, "bench", args.model, "-c", args.config,
           "--frames", str(args.frames), "--warmup", str(args.warmup), "--size", args.size,
           "--rounds", str(args.rounds), *extra]  # fmt: skip
    if out_json is not None:
        cmd += ["--json", str(out_json)]
    if baseline is not None:
        cmd += ["--baseline", str(baseline), "--max-slowdown", args.max_slowdown]
    env = dict(os.environ)
    env.pop(PLANTED_SLOWDOWN_ENV, None)
    if slowdown:
        env[PLANTED_SLOWDOWN_ENV] = str(slowdown)
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=args.timeout)
    line = next((x for x in proc.stdout.splitlines() if x.startswith("baseline ")), "")
    if proc.returncode not in (0, 1) or (baseline is None and proc.returncode):
        tail = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "no message"
        line = f"exit {proc.returncode}: {tail}"
    return proc.returncode, line.removeprefix("baseline").strip()


def main(argv: list[str] | None = None) -> int:
    """Run the pairs and print the counts."""
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="synth:sphere:200000")
    parser.add_argument("-c", "--config", default="single")
    parser.add_argument("--size", default="640x360")
    parser.add_argument("--frames", type=int, default=80)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--pairs", type=int, default=10)
    parser.add_argument("--slowdown", type=float, default=0.3, help="planted slowdown (default 0.3: 30%%)")
    parser.add_argument("--max-slowdown", default="5%", help="bench --max-slowdown (default 5%%)")
    parser.add_argument("--max-false-alarms", type=int, default=1)
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds per bench run")
    args = parser.parse_args(argv)
    false_alarms = detected = 0
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="check-baseline-") as tmp:
        for i in range(args.pairs):
            base = Path(tmp) / f"base-{i}.json"
            rc, why = bench(args, extra, base, None, 0.0)
            if rc != 0:
                print(f"pair {i + 1}: the baseline run failed: {why}", file=sys.stderr)
                return 2
            fps = json.loads(base.read_text())["statistics"]["fps"]["value"]
            rc_same, same = bench(args, extra, None, base, 0.0)
            rc_slow, slow = bench(args, extra, None, base, args.slowdown)
            if rc_same not in (0, 1) or rc_slow not in (0, 1):
                print(
                    f"pair {i + 1}: a run failed: {same if rc_same not in (0, 1) else slow}", file=sys.stderr
                )
                return 2
            false_alarms += rc_same == 1
            detected += rc_slow == 1
            print(
                f"pair {i + 1:2d}: baseline {fps:7.1f} FPS | unchanged: {'ALARM' if rc_same else 'ok   '} {same}"
            )
            print(f"         {'':19} | slowed:    {'caught' if rc_slow else 'MISSED'} {slow}", flush=True)
    load = os.getloadavg()[0]
    print(
        f"\nfalse alarms (unchanged): {false_alarms} of {args.pairs}; slowdowns caught "
        f"({args.slowdown * 100:g}% planted): {detected} of {args.pairs}; "
        f"{time.monotonic() - t0:.0f} s, load average {load:.2f}"
    )
    return 0 if false_alarms <= args.max_false_alarms and detected == args.pairs else 1


if __name__ == "__main__":
    sys.exit(main())
