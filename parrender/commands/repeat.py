"""Command-line flags of repeated, judged runs shared by bench, compare, trade and tune:
``--rounds N`` and ``--junit FILE``."""

from __future__ import annotations

import argparse
from pathlib import Path

MAX_ROUNDS = 1000


def add_rounds_argument(parser: argparse.ArgumentParser, default: int) -> None:
    """``--rounds N``: every setting once per round, in an order that rotates, each in a fresh engine."""
    parser.add_argument(
        "--rounds",
        type=int,
        default=default,
        metavar="N",
        help="repeat the measurement N times, every setting once a round in an order that rotates "
        "from round to round, each in a fresh engine; intervals are then over rounds, not frames "
        f"(default {default})",
    )


def add_junit_argument(parser: argparse.ArgumentParser) -> None:
    """``--junit FILE``: the verdicts as JUnit XML for a CI system."""
    parser.add_argument(
        "--junit",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the verdicts (and baseline checks) as JUnit XML, for a CI system to show",
    )


def check_rounds_arguments(args) -> None:
    """Refuse ``--rounds`` outside 1..MAX_ROUNDS and an unwritable ``--junit`` path, before any run."""
    from parrender.commands.args import check_writable

    rounds = getattr(args, "rounds", 1)
    if not 1 <= rounds <= MAX_ROUNDS:
        raise ValueError(f"--rounds must be from 1 to {MAX_ROUNDS}, got {rounds}")
    check_writable(getattr(args, "junit", None), "--junit")
