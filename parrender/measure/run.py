"""The context of a measured run: a progress line, the machine it ran on, and JSON that strict readers accept."""

from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path

import numpy as np


class Progress:
    """A one-line progress bar on stderr that stays silent when stderr is not a terminal.

    Piped or captured output (CI logs, ``2> file``) gets no carriage-return noise at all.
    """

    WIDTH = 28
    INTERVAL_S = 0.1

    def __init__(self, stream=None, enabled: bool | None = None):
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            isatty = getattr(self.stream, "isatty", None)
            enabled = bool(isatty and isatty())
        self.enabled = enabled
        self._shown = 0
        self._last = 0.0

    def status(self, text: str) -> None:
        """Show ``text`` alone on the line (for steps without a count, such as a tree build)."""
        self._write(text)

    def update(self, label: str, done: int, total: int) -> None:
        """Show ``label [#####     ] done/total``; redraws at most ten times a second."""
        if not self.enabled:
            return
        now = time.monotonic()
        if done < total and now - self._last < self.INTERVAL_S:
            return
        self._last = now
        filled = int(self.WIDTH * done / total) if total else self.WIDTH
        self._write(f"{label} [{'#' * filled}{' ' * (self.WIDTH - filled)}] {done}/{total}")

    def clear(self) -> None:
        """Erase the line, so that the next output starts clean."""
        if self.enabled and self._shown:
            self.stream.write("\r" + " " * self._shown + "\r")
            self.stream.flush()
            self._shown = 0

    def _write(self, text: str) -> None:
        if not self.enabled:
            return
        pad = max(0, self._shown - len(text))
        self.stream.write("\r" + text + " " * pad)
        self.stream.flush()
        self._shown = len(text)


def cpu_model() -> str:
    """The CPU model name from ``/proc/cpuinfo`` (falls back to ``platform.processor()``)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() in ("model name", "Hardware", "Processor", "cpu model") and value.strip():
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info(gl: dict | None = None) -> dict:
    """The machine a run measured: CPU, cores, memory, OS, Python and the GL renderer."""
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count() or 1
    memory = 0
    try:
        memory = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        pass
    return {
        "hostname": platform.node(),
        "cpu_model": cpu_model(),
        "cores": os.cpu_count() or 1,
        "usable_cores": usable,
        "memory_bytes": int(memory),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "gl": dict(gl or {}),
    }


def command_line() -> list[str]:
    """This process's command line as a run records it (program name without its folder)."""
    return [Path(sys.argv[0]).name] + sys.argv[1:]


def plain(value):
    """JSON-friendly copy: tuples to lists, numpy scalars to Python numbers."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def json_default(value):
    """``json.dumps`` fallback for numpy scalars and arrays and paths."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


def write_json(path, doc: dict) -> None:
    """Write ``doc`` as strict JSON (no NaN) through the one output writer (``fileio.write_json``):
    checked, atomic and durable; a partial file never replaces a good one."""
    from parrender import fileio

    fileio.write_json(path, doc, default=json_default)


def write_outputs(result, json_path, csv_path, write_csv) -> None:
    """A run's ``--json`` (``result.to_json`` with this command line) and ``--csv`` (``write_csv(path,
    result)``) files, where asked, each announced on stdout."""
    if json_path is not None:
        write_json(json_path, result.to_json(command_line()))
        print(f"\nwrote {json_path}")
    if csv_path is not None:
        write_csv(csv_path, result)
        print(f"wrote {csv_path}")
