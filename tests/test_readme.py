"""The README's first two commands stay true: CI runs the second, the CLI accepts the first."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def first_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```sh\n(.*?)```", text, re.DOTALL)
    assert block, "README.md must open with a sh code block"
    return [line for line in block.group(1).splitlines() if line.strip()]


def test_readme_opens_with_install_and_test_commands():
    install, test = first_commands()[:2]
    assert "pip install -e '.[test]'" in install and "parrender " in install
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert test in ci, f"CI must run the README's test command exactly: {test!r}"


def test_readme_main_job_parses():
    from parrender.cli import build_parser

    install = first_commands()[0]
    job = install.split("&&")[-1].strip()
    argv = shlex.split(job)
    assert argv[0].endswith("parrender")
    args = build_parser().parse_args(argv[1:])
    assert callable(args.func)
