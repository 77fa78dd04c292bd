"""Log lines a flood cannot multiply: at most one line per kind of event per interval, with a count.

The first event of a kind is logged at once; the ones after it within ``LOG_INTERVAL_S`` are only
counted, and the next line that kind gets says how many there were (``(and 718 more since the last
such line)``). A peer that sends a thousand bad requests a second therefore costs one line a second.
"""

from __future__ import annotations

import logging
import time

LOG_INTERVAL_S = 1.0
"""At most one log line per kind of event in this many seconds."""


class ThrottledLog:
    """``warning(kind, text)``: ``text`` logged on ``logger`` unless a line of ``kind`` was logged
    less than ``interval_s`` ago (then only counted, and the count goes with the next line)."""

    def __init__(self, logger: logging.Logger, interval_s: float = LOG_INTERVAL_S):
        self.logger = logger
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}
        self.counts: dict[str, int] = {}  # every event of each kind, logged or held

    def warning(self, kind: str, text: str, level: int = logging.WARNING) -> bool:
        """Log (or count) one event of ``kind``; True when a line was written."""
        self.counts[kind] = self.counts.get(kind, 0) + 1
        now = time.monotonic()
        last = self._last.get(kind)
        if last is not None and now - last < self.interval_s:
            self._held[kind] = self._held.get(kind, 0) + 1
            return False
        held = self._held.pop(kind, 0)
        suffix = f" (and {held} more since the last such line)" if held else ""
        self.logger.log(level, "%s%s", text, suffix)
        self._last[kind] = now
        return True
