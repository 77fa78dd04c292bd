"""Text from input files made safe to echo: one definition used by every output (terminal, JSON, reports)."""

from __future__ import annotations


def printable(text: str, limit: int = 300) -> str:
    """``text`` safe to echo to a terminal: control characters (escape codes, newlines) shown as
    ``\\xNN`` escapes, and cut to ``limit`` characters."""
    out = "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))
    return out if len(out) <= limit else out[: limit - 3] + "..."
