"""Log lines a flood cannot multiply: at most one line per kind of event per interval, with a count.

The first event of a kind is logged at once; the ones after it within ``LOG_INTERVAL_S`` are only
counted, and the next line that kind gets says how many there were (``(and 718 more since the last
such line)``). A peer that sends a thousand bad requests a second therefore costs one line a second.
``flush`` writes what is still held once its interval has passed (the view calls ``flush_all`` once
a second while it serves), so the count of a flood that stopped is not lost.
"""

from __future__ import annotations

import logging
import time
import weakref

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
        self._texts: dict[str, str] = {}  # the last held text of each kind
        self.counts: dict[str, int] = {}  # every event of each kind, logged or held
        _ALL.add(self)

    def warning(self, kind: str, text: str, level: int = logging.WARNING) -> bool:
        """Log (or count) one event of ``kind``; True when a line was written."""
        self.counts[kind] = self.counts.get(kind, 0) + 1
        now = time.monotonic()
        last = self._last.get(kind)
        if last is not None and now - last < self.interval_s:
            self._held[kind] = self._held.get(kind, 0) + 1
            self._texts[kind] = text
            return False
        held = self._held.pop(kind, 0)
        suffix = f" (and {held} more since the last such line)" if held else ""
        self.logger.log(level, "%s%s", text, suffix)
        self._last[kind] = now
        return True

    def flush(self) -> int:
        """Log the events still held of each kind whose interval has passed (one line per kind, the
        last text and the count); returns the lines written."""
        now = time.monotonic()
        written = 0
        for kind in [k for k in self._held if now - self._last.get(k, 0.0) >= self.interval_s]:
            held = self._held.pop(kind)
            text = self._texts.pop(kind, "")
            self.logger.warning("%s (%d like it since the last such line)", text, held)
            self._last[kind] = now
            written += 1
        return written


_ALL: weakref.WeakSet[ThrottledLog] = weakref.WeakSet()


def flush_all() -> None:
    """``flush`` every ``ThrottledLog`` there is."""
    for throttle in list(_ALL):
        throttle.flush()
