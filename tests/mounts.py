"""A small tmpfs mounted for a test (a full or read-only file system for real), or a skip saying why."""

from __future__ import annotations

import contextlib
import os
import subprocess
from pathlib import Path

import pytest


@contextlib.contextmanager
def small_tmpfs(where: Path, size: str = "256k", read_only: bool = False):
    """Mount a ``size`` tmpfs at ``where`` (created), ``read_only`` if asked; unmounted afterwards.

    Needs root (or CAP_SYS_ADMIN) and ``mount``; otherwise the test is skipped with the reason.
    """
    if os.geteuid() != 0:
        pytest.skip(
            "mounting a small tmpfs needs root; a full or read-only file system cannot be made otherwise"
        )
    where.mkdir(parents=True, exist_ok=True)
    options = f"size={size}" + (",ro" if read_only else "")
    proc = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], capture_output=True, text=True
    )
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip() or proc.returncode}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


def fill(folder: Path) -> None:
    """Fill the file system of ``folder`` to the last byte (a file named ``filler``)."""
    fd = os.open(folder / "filler", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        for chunk in (65536, 4096, 1):
            with contextlib.suppress(OSError):
                while os.write(fd, b"\0" * chunk) == chunk:
                    pass
    finally:
        os.close(fd)
