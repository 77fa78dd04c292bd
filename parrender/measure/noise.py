"""The machine's state around a measured run: load average, CPU frequency, and whether it was too busy.

Every study records ``machine_state()`` before its first run and after its last, and the spread of
its rounds (``statistics.relative_spread`` of each setting's per-round frame times; with one round
the frames' interquartile spread). A machine is **busy** when the load average (1 minute) before
or after exceeds the usable cores, or a setting's rounds spread more than ``SPREAD_THRESHOLD``
(its frames more than ``FRAME_SPREAD_THRESHOLD`` with one round): the run then prints one
``parrender: warning:`` line and its JSON carries ``"busy": true`` with the reasons, as pyperf
warns of an unstable system.
"""

from __future__ import annotations

import glob
import os
import sys
from dataclasses import dataclass, field

BUSY_WARNING = "parrender: warning: busy machine, figures may be unreliable: "
SPREAD_THRESHOLD = 0.25
"""Rounds of one setting further apart than this share of their median: the machine moved under the run."""
FRAME_SPREAD_THRESHOLD = 0.25
"""One round's frames with an interquartile range above this share of their median."""


def usable_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def cpu_mhz() -> list[float] | None:
    """Each CPU's current frequency in MHz where the system tells it (cpufreq, else /proc/cpuinfo);
    None where it does not (virtual machines often do not)."""
    values = []
    for path in sorted(glob.glob("/sys/devices/system/cpu/cpu[0-9]*/cpufreq/scaling_cur_freq")):
        try:
            with open(path) as f:
                values.append(int(f.read().strip()) / 1000.0)
        except (OSError, ValueError):
            continue
    if values:
        return values
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "cpu MHz":
                    try:
                        values.append(float(value))
                    except ValueError:
                        pass
    except OSError:
        return None
    return values or None


def machine_state() -> dict:
    """The load average (1, 5, 15 minutes; None where unreadable) and the CPU frequencies now."""
    try:
        load = [float(x) for x in os.getloadavg()]
    except OSError:
        load = None
    return {"load_average": load, "cpu_mhz": cpu_mhz()}


@dataclass
class NoiseRecord:
    """What a study recorded of the machine's noise, and its judgement (``busy`` with ``reasons``)."""

    before: dict
    after: dict
    cores: int
    spreads: dict[str, float | None] = field(default_factory=dict)  # setting -> its rounds' spread
    spread_over: str = "rounds"  # or "frames": one round, the frames' interquartile spread
    busy: bool = False
    reasons: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        """Plain data for a JSON document."""
        return {
            "load_before": self.before.get("load_average"),
            "load_after": self.after.get("load_average"),
            "cpu_mhz_before": self.before.get("cpu_mhz"),
            "cpu_mhz_after": self.after.get("cpu_mhz"),
            "cores": self.cores,
            "spreads": dict(self.spreads),
            "spread_over": self.spread_over,
            "spread_threshold": SPREAD_THRESHOLD if self.spread_over == "rounds" else FRAME_SPREAD_THRESHOLD,
            "busy": self.busy,
            "reasons": list(self.reasons),
        }

    def warning(self) -> str | None:
        """The one warning line for a busy machine (None when it was not)."""
        if not self.busy:
            return None
        return BUSY_WARNING + "; ".join(self.reasons)


def judge(before: dict, after: dict, spreads: dict[str, float | None], over: str = "rounds") -> NoiseRecord:
    """The ``NoiseRecord`` of a study: busy when a load average exceeds the usable cores or a
    setting's spread exceeds its threshold (``over``: what the spreads are of)."""
    cores = usable_cores()
    record = NoiseRecord(before, after, cores, dict(spreads), over)
    for when, state in (("before", before), ("after", after)):
        load = state.get("load_average")
        if load and load[0] > cores:
            record.reasons.append(
                f"load average {load[0]:.2f} {when} the run, above the {cores} usable cores"
            )
    threshold = SPREAD_THRESHOLD if over == "rounds" else FRAME_SPREAD_THRESHOLD
    wide = {k: v for k, v in spreads.items() if v is not None and v > threshold}
    if wide:
        worst = max(wide, key=wide.get)
        what = "rounds" if over == "rounds" else "frames (interquartile)"
        record.reasons.append(
            f"{worst}'s {what} spread {wide[worst] * 100:.0f}% of their median (threshold {threshold * 100:.0f}%)"
            + (f", {len(wide) - 1} more setting(s) too" if len(wide) > 1 else "")
        )
    record.busy = bool(record.reasons)
    return record


def warn(record: NoiseRecord, stream=None) -> None:
    """Print the record's warning line to stderr when the machine was busy."""
    line = record.warning()
    if line:
        print(line, file=stream or sys.stderr)


def warn_if_busy(record_json: dict | None, stream=None) -> None:
    """Print the one warning line of a recorded study (``NoiseRecord.to_json``) that found the machine busy."""
    if record_json and record_json.get("busy"):
        print(
            BUSY_WARNING + "; ".join(record_json["reasons"]),
            file=stream or sys.stderr,
        )
