"""Process checks shared by the tests that verify nothing outlives an engine."""

from __future__ import annotations

import os


def process_alive(pid: int) -> bool:
    """True while ``pid`` runs; a zombie counts as dead (it only waits to be reaped)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            # the state follows the command name in parentheses, which may itself hold spaces
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:  # gone between the two calls
        return False
