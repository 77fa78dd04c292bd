"""Make the standard decomposition comparison report.

Usage::

    python scripts/make_report.py [-o report/] [--frames 60] [--size 1280x720] [--dry-run]

Runs ``parrender compare`` with every shipped config (``configs/*.toml``) on the built-in default
model and on ``../shared/models/dragon_scans_890k.ply`` (relative to the repository root; skipped
with a message when absent) at 1280x720, plus the speed-vs-accuracy section (``--trade db-2``), and writes ``index.html``, ``results.json`` and
``summary.md`` into the output folder. ``--dry-run`` prints the command without running it.
Extra arguments after ``--`` go to ``parrender compare`` unchanged (e.g. ``-- --shading gouraud``).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from parrender.config import load_config

ROOT = Path(__file__).resolve().parents[1]
DRAGON = ROOT / ".." / "shared" / "models" / "dragon_scans_890k.ply"


def compare_arguments(output: Path, frames: int, size: str, extra: list[str]) -> list[str]:
    """The ``parrender compare`` argument list for the standard report (the dragon only if present)."""
    # the baseline first, so every table reads from it
    # cluster configs run across MPI ranks; on one machine they repeat the plain configs they mirror
    configs = sorted(
        (p.stem for p in (ROOT / "configs").glob("*.toml") if load_config(p).cluster is None),
        key=lambda name: (name != "single", name),
    )
    if not configs:
        raise SystemExit(f"make_report: no configs in {ROOT / 'configs'}")
    models = ["default"]
    dragon = DRAGON.resolve()
    if dragon.is_file():
        models.append(str(dragon))
    else:
        print(f"make_report: {dragon} not found; the report covers the default model only", file=sys.stderr)
    # the speed-vs-accuracy section: every knob on the default model through db-2
    return [
        "compare",
        *models,
        "-c",
        *configs,
        "--frames",
        str(frames),
        "--size",
        size,
        "-o",
        str(output),
        "--trade",
        "db-2",
        *extra,
    ]


def main(argv: list[str] | None = None) -> int:
    """Build the arguments and run ``parrender compare`` in this process."""
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, extra = argv[:cut], argv[cut + 1 :]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "-o", "--output", type=Path, default=ROOT / "report", help="report folder (default report/)"
    )
    parser.add_argument("--frames", type=int, default=60, help="measured frames per config (default 60)")
    parser.add_argument("--size", default="1280x720", help="WIDTHxHEIGHT (default 1280x720)")
    parser.add_argument("--dry-run", action="store_true", help="print the command instead of running it")
    args = parser.parse_args(argv)
    command = compare_arguments(args.output, args.frames, args.size, extra)
    print("parrender " + shlex.join(command), file=sys.stderr)
    if args.dry_run:
        return 0
    sys.path.insert(0, str(ROOT))
    from parrender.cli import main as parrender_main

    return parrender_main(command)


if __name__ == "__main__":
    sys.exit(main())
