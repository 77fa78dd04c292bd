"""Regression checks against an earlier bench run (``bench --baseline old.json``, ``compare --baseline DIR``).

A baseline is a ``parrender-bench`` JSON document (schema version 2 and later; 2 and 3 hold one
round, 4 its ``rounds``) or a ``parrender-cluster-bench`` one (a run across MPI ranks: version 1
holds one round, 2 its ``rounds``). It is compared only with a run of the same kind (on one machine,
or over the same number of MPI ranks), model (content hash), config (name, mode, workers), output
size and settings; anything else is refused in one line naming the first difference. The change is the ratio of the run's frame time to the baseline's (> 1: slower),
each run's figure the median over its rounds of each round's lower quartile (``ROUND_QUANTILE``),
with its 95% bootstrap interval (``statistics.independent_ratio``: over both runs' rounds when each
has two rounds or more, else over their frames' lower quartiles). The run **regresses**
when it is slower beyond both the threshold and the noise: the ratio exceeds ``1 + max_slowdown``
and the interval lies wholly above 1.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from parrender.measure.statistics import Estimate, independent_ratio

BENCH_SCHEMA = "parrender-bench"
READABLE_VERSIONS = (2, 3, 4)
CLUSTER_SCHEMA = "parrender-cluster-bench"
"""``bench`` across MPI ranks (``measure.cluster_bench.SCHEMA``)."""
CLUSTER_READABLE_VERSIONS = (1, 2)
READABLE = {BENCH_SCHEMA: READABLE_VERSIONS, CLUSTER_SCHEMA: CLUSTER_READABLE_VERSIONS}
"""Every schema a baseline may have, with its readable versions."""
DEFAULT_MAX_SLOWDOWN = 0.05
"""``--max-slowdown`` when not given: slower by more than 5% (and beyond noise) fails."""
ROUND_QUANTILE = 0.25
"""The figure of a round a baseline check compares: its frames' lower quartile. Another process's
load only ever adds time to a frame, so on a shared machine the faster frames move far less from
run to run than the median does, while a slowdown of the code moves every frame alike."""
IGNORED_SETTINGS = ("lp_num_threads",)
"""Settings that describe how the machine ran the config, not what was asked of it."""


def parse_share(text: str) -> float:
    """``5%``, ``5`` (percent) or ``0.05x``-free fractions below 1 such as ``0.05``, as a fraction >= 0."""
    raw = str(text).strip()
    try:
        value = float(raw[:-1]) / 100.0 if raw.endswith("%") else float(raw)
    except ValueError:
        raise ValueError(f"expected a share such as 5% or 0.05, got {text!r}") from None
    if not raw.endswith("%") and value >= 1.0:
        value /= 100.0  # "5" means 5%
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"expected a share of 0% or more, got {text!r}")
    return value


def load_baseline(path) -> dict:
    """The bench document at ``path``; ``ValueError`` (one line naming the file) when it is not one."""
    path = Path(path)
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise ValueError(f"{path}: baseline not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable bench JSON file ({exc})") from None
    if not isinstance(doc, dict) or doc.get("schema") not in READABLE:
        raise ValueError(
            f"{path}: not a parrender bench JSON file (schema {BENCH_SCHEMA!r} or {CLUSTER_SCHEMA!r} expected)"
        )
    versions = READABLE[doc["schema"]]
    if doc.get("schema_version") not in versions:
        raise ValueError(
            f"{path}: {doc['schema']} schema version {doc.get('schema_version')!r} cannot be read as a "
            f"baseline (readable: {', '.join(map(str, versions))})"
        )
    if not doc.get("frames") and not doc.get("rounds"):
        raise ValueError(f"{path}: the baseline measured no frames")
    return doc


def identity(doc: dict) -> dict:
    """What must match between a run and its baseline: where it ran (``ranks``: the MPI ranks of a
    cluster run, None on one machine), model, config, size and settings."""
    model, config = doc.get("model") or {}, doc.get("config") or {}
    settings = {k: v for k, v in (doc.get("settings") or {}).items() if k not in IGNORED_SETTINGS}
    return {
        "ranks": doc.get("ranks"),
        "model": model.get("content_hash") or model.get("name"),
        "config": (config.get("name"), config.get("mode"), config.get("workers")),
        "size": list(doc.get("size") or []),
        "settings": settings,
    }


def mismatch(run: dict, base: dict) -> str | None:
    """The first difference between two documents' identities (None: comparable). Settings are
    compared on the keys both record, so an older baseline without a newer knob still compares."""
    a, b = identity(run), identity(base)
    if a["ranks"] != b["ranks"]:
        return f"where it ran differs: {_where(a['ranks'])} in this run, {_where(b['ranks'])} in the baseline"
    names = {"model": "model", "config": "config (name, mode, workers)", "size": "size"}
    for key, name in names.items():
        if a[key] != b[key]:
            return f"{name} differs: {_show(a[key])} in this run, {_show(b[key])} in the baseline"
    for key in sorted(set(a["settings"]) & set(b["settings"])):
        if a["settings"][key] != b["settings"][key]:
            return (
                f"setting {key} differs: {_show(a['settings'][key])} in this run, "
                f"{_show(b['settings'][key])} in the baseline"
            )
    return None


def _where(ranks) -> str:
    return "one machine" if ranks is None else f"{ranks} MPI ranks"


def _show(value) -> str:
    if isinstance(value, tuple):
        return "/".join(map(str, value))
    if isinstance(value, list):
        return "x".join(map(str, value))
    return str(value)


def rounds_ms(doc: dict) -> list[list[float]]:
    """A bench document's frame times in ms per round (a bench version 2 or 3 file, or a cluster
    version 1 file: one round, whose frames say ``wall`` or, across ranks, ``wall_s``)."""
    rounds = doc.get("rounds")
    if rounds:
        return [list(map(float, r["frames_ms"])) for r in rounds if r.get("frames_ms")]
    return [[1000.0 * float(f["wall"] if "wall" in f else f["wall_s"]) for f in doc.get("frames") or []]]


@dataclass(frozen=True)
class BaselineCheck:
    """A run against its baseline: the frame-time ratio with its interval and the decision."""

    baseline: str  # the baseline file
    change: Estimate | None  # run / baseline median frame time (> 1: slower)
    max_slowdown: float
    regressed: bool
    slower_beyond_noise: bool
    faster_beyond_noise: bool

    def text(self) -> str:
        """One sentence: the change with its interval and what it means."""
        if self.change is None:
            return f"against {self.baseline}: too few frames to compare"
        c = self.change
        pct = (c.value - 1.0) * 100.0
        interval = (
            ""
            if c.interval is None
            else f" (95% CI {(c.low - 1) * 100:+.1f}% to {(c.high - 1) * 100:+.1f}%, over {c.interval.over})"
        )
        head = f"against {self.baseline}: frame time {pct:+.1f}%{interval}"
        limit = f"{self.max_slowdown * 100:g}%"
        if self.regressed:
            return f"{head}: slower beyond noise and beyond the {limit} threshold (regression)"
        if self.slower_beyond_noise:
            return f"{head}: slower beyond noise but within the {limit} threshold"
        if self.faster_beyond_noise:
            return f"{head}: faster beyond noise"
        return f"{head}: within noise"

    def to_json(self) -> dict:
        """Plain data for a JSON document."""
        return {
            "baseline": self.baseline,
            "change": None if self.change is None else self.change.to_json(),
            "max_slowdown": self.max_slowdown,
            "regressed": self.regressed,
            "slower_beyond_noise": self.slower_beyond_noise,
            "faster_beyond_noise": self.faster_beyond_noise,
            "text": self.text(),
        }


def check(run_rounds_ms, base_rounds_ms, max_slowdown: float, baseline: str = "baseline") -> BaselineCheck:
    """Compare per-round frame times (ms) of a run with its baseline's (``BaselineCheck``)."""
    import numpy as np

    def figure(rounds):
        return [float(np.percentile(r, ROUND_QUANTILE * 100)) for r in rounds if len(r)]

    def pooled(rounds):
        return [t for r in rounds for t in r]

    change = independent_ratio(
        figure(run_rounds_ms), figure(base_rounds_ms), pooled(run_rounds_ms), pooled(base_rounds_ms),
        quantile=ROUND_QUANTILE,
    )  # fmt: skip
    if change is None:
        return BaselineCheck(baseline, None, max_slowdown, False, False, False)
    slower = change.low > 1.0
    faster = change.high < 1.0
    regressed = slower and change.value > 1.0 + max_slowdown
    return BaselineCheck(baseline, change, max_slowdown, regressed, slower, faster)
