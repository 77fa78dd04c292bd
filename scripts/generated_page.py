"""Writing or checking a docs page generated from the code (scripts/gen_knob_docs.py, gen_cli_docs.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def write_or_check(page: Path, text: str, script: str, argv: list[str] | None, description: str) -> int:
    """The main of a page generator: write ``text`` to ``page``, or with ``--check`` exit 1 when the
    committed page differs from it (naming ``script``, the command that regenerates it)."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--check", action="store_true", help=f"exit 1 if {page.name} is out of date")
    args = parser.parse_args(argv)
    shown = page.relative_to(ROOT) if page.is_relative_to(ROOT) else page
    if args.check:
        current = page.read_text() if page.exists() else ""
        if current != text:
            print(f"{shown} is out of date: run python scripts/{script}", file=sys.stderr)
            return 1
        return 0
    page.write_text(text)
    print(f"wrote {shown}")
    return 0
