"""The statistics of repeated measurements: medians, 95% confidence intervals, ratios to a baseline,
a significance test and the order in which repeated rounds run.

A study runs every setting once per **round**, in an order that rotates from round to round
(``rotation``: A B C, B C A, C A B), each run in a fresh engine, so that drift on a shared machine
(load coming and going, a frequency change) reaches every setting alike. What it reports:

* a setting's **median** frame time: the median over rounds of each round's median frame time
  (one round: the median frame time);
* its **95% confidence interval**, from ``scipy.stats.bootstrap`` (percentile method) of the
  median: over the rounds' medians when there are two rounds or more, else over the frames of
  the one round (``Interval.over`` says which; frames of one run follow each other and share the
  machine's state, so that interval is the narrower and the less trustworthy of the two);
* a setting's **ratio** to the baseline (its speed over the baseline's: > 1 is faster): the median
  of the per-round ratios, with the bootstrap interval of that median over the rounds; with one
  round, the ratio of the medians with the two-sample bootstrap interval over both runs' frames;
* **within noise**: the ratio's interval contains 1;
* the **Mann-Whitney U** test (``scipy.stats.mannwhitneyu``, two-sided) of two settings' frame
  times, where each has at least ``MIN_TEST_SAMPLES`` of them: the p-value goes beside the
  interval, the interval decides.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

CONFIDENCE = 0.95
"""The confidence level of every interval."""
RESAMPLES = 4000
"""Bootstrap resamples: the interval's ends move by well under 1% between seeds at this count."""
SEED = 20261222
"""The bootstrap's random seed: the same figures give the same interval."""
MIN_TEST_SAMPLES = 3
"""Fewest values a side for the Mann-Whitney test (with fewer no p-value can fall below 0.1)."""
OVER_ROUNDS = "rounds"
OVER_FRAMES = "frames"
OVER_NONE = "none"
"""What an interval was resampled over; ``none``: a single value, no interval."""


@dataclass(frozen=True)
class Interval:
    """A confidence interval: ``low`` .. ``high`` at ``level``, resampled over ``over`` (``n`` values)."""

    low: float
    high: float
    level: float
    over: str
    n: int

    def contains(self, value: float) -> bool:
        """Whether ``value`` lies within the interval (ends included)."""
        return self.low <= value <= self.high

    def to_json(self) -> dict:
        """Plain data for a JSON document."""
        return {"low": self.low, "high": self.high, "level": self.level, "over": self.over, "n": self.n}

    @classmethod
    def from_json(cls, data: dict) -> Interval:
        """The interval ``to_json`` wrote."""
        return cls(
            float(data["low"]), float(data["high"]), float(data["level"]), data["over"], int(data["n"])
        )


@dataclass(frozen=True)
class Estimate:
    """A median with its confidence interval (None where there was nothing to resample)."""

    value: float
    interval: Interval | None

    def to_json(self) -> dict:
        """Plain data for a JSON document."""
        return {"value": self.value, "interval": None if self.interval is None else self.interval.to_json()}

    @classmethod
    def from_json(cls, data: dict) -> Estimate:
        """The estimate ``to_json`` wrote."""
        interval = data.get("interval")
        return cls(float(data["value"]), None if interval is None else Interval.from_json(interval))

    @property
    def low(self) -> float:
        """The interval's low end (the value itself without an interval)."""
        return self.value if self.interval is None else self.interval.low

    @property
    def high(self) -> float:
        """The interval's high end (the value itself without an interval)."""
        return self.value if self.interval is None else self.interval.high

    def within_noise_of(self, value: float = 1.0) -> bool:
        """Whether the interval contains ``value`` (an estimate without an interval never does: it
        has no noise figure, so ``value`` itself is the only thing it cannot tell apart)."""
        return self.low <= value <= self.high

    def text(self, fmt: str = ".2f", suffix: str = "") -> str:
        """``1.23x (95% CI 1.10-1.31x, over rounds)``-style text."""
        if self.interval is None:
            return f"{self.value:{fmt}}{suffix}"
        i = self.interval
        return (
            f"{self.value:{fmt}}{suffix} ({i.level * 100:g}% CI {i.low:{fmt}}-{i.high:{fmt}}{suffix}, "
            f"over {i.n} {i.over})"
        )


def rotation(items: Sequence, round_index: int) -> list:
    """The order of ``items`` in round ``round_index`` (0-based): rotated left by the round's
    number, so every item runs in every position once in ``len(items)`` rounds (A B C, B C A, C A B)."""
    n = len(items)
    if n == 0:
        return []
    k = round_index % n
    return list(items[k:]) + list(items[:k])


def _or_empty(values):
    return [] if values is None else values


def _finite(values) -> np.ndarray:
    array = np.asarray([v for v in values if v is not None], dtype=np.float64)
    return array[np.isfinite(array)]


def _median_stat(sample, axis=-1):
    return np.median(sample, axis=axis)


def _ratio_of_medians(numerator, denominator, axis=-1):
    return np.median(numerator, axis=axis) / np.median(denominator, axis=axis)


def _bootstrap(data: tuple, statistic) -> tuple[float, float]:
    from scipy.stats import bootstrap

    result = bootstrap(
        data,
        statistic,
        n_resamples=RESAMPLES,
        confidence_level=CONFIDENCE,
        method="percentile",
        vectorized=True,
        rng=np.random.default_rng(SEED),
    )
    low, high = result.confidence_interval
    return float(low), float(high)


def median_interval(values, over: str) -> Interval | None:
    """The bootstrap ``CONFIDENCE`` interval of the median of ``values`` (None for fewer than two);
    ``over`` names what the values are (``OVER_ROUNDS`` or ``OVER_FRAMES``)."""
    sample = _finite(values)
    if sample.size < 2:
        return None
    if np.all(sample == sample[0]):
        # every resample is the same value (scipy would warn of a degenerate distribution)
        return Interval(float(sample[0]), float(sample[0]), CONFIDENCE, over, int(sample.size))
    low, high = _bootstrap((sample,), _median_stat)
    return Interval(low, high, CONFIDENCE, over, int(sample.size))


def estimate(round_medians, frames_of_one_round=None) -> Estimate | None:
    """The median of a setting's figure with its interval: over ``round_medians`` (one figure per
    round) when there are two or more, else over ``frames_of_one_round`` (the one round's frames).
    None when there is nothing."""
    rounds = _finite(round_medians)
    if rounds.size >= 2:
        return Estimate(float(np.median(rounds)), median_interval(rounds, OVER_ROUNDS))
    frames = _finite(_or_empty(frames_of_one_round))
    if frames.size:
        return Estimate(float(np.median(frames)), median_interval(frames, OVER_FRAMES))
    if rounds.size:
        return Estimate(float(rounds[0]), None)
    return None


def ratio_estimate(
    setting_rounds, baseline_rounds, setting_frames=None, baseline_frames=None
) -> Estimate | None:
    """The ratio of a setting to the baseline with its interval.

    ``setting_rounds`` and ``baseline_rounds``: one figure per round, aligned (None where a round
    has no figure); the ratio of each round where both have one is taken, and with two such rounds
    or more the estimate is their median with its bootstrap interval over the rounds. Otherwise the
    ratio of the medians of ``setting_frames`` over ``baseline_frames`` (one round's per-frame
    figures) with its two-sample bootstrap interval over the frames. Figures are oriented by the
    caller: pass FPS for a speedup, or the baseline's frame times as ``setting_*`` for the same.
    """
    ratios = [
        s / b
        for s, b in zip(setting_rounds, baseline_rounds)
        if s is not None and b is not None and math.isfinite(s) and math.isfinite(b) and b > 0
    ]
    if len(ratios) >= 2:
        return Estimate(float(np.median(ratios)), median_interval(ratios, OVER_ROUNDS))
    a, b = _finite(_or_empty(setting_frames)), _finite(_or_empty(baseline_frames))
    if a.size >= 2 and b.size >= 2 and np.median(b) > 0:
        value = float(np.median(a) / np.median(b))
        if np.all(a == a[0]) and np.all(b == b[0]):
            return Estimate(value, Interval(value, value, CONFIDENCE, OVER_FRAMES, int(min(a.size, b.size))))
        low, high = _bootstrap((a, b), _ratio_of_medians)
        return Estimate(value, Interval(low, high, CONFIDENCE, OVER_FRAMES, int(min(a.size, b.size))))
    if ratios:
        return Estimate(float(ratios[0]), None)
    return None


def _ratio_of_quantiles(q: float):
    def statistic(numerator, denominator, axis=-1):
        return np.quantile(numerator, q, axis=axis) / np.quantile(denominator, q, axis=axis)

    return statistic


def independent_ratio(
    numerator_rounds, denominator_rounds, numerator_frames=None, denominator_frames=None, quantile=None
):
    """The ratio of the medians of two independent runs (a run and its baseline file, which share no
    rounds) with the two-sample bootstrap interval: over the rounds' figures when both have two or
    more, else over the frames (of whose ``quantile`` the ratio is then taken, when one is given,
    to match what each round's figure is). None when either side has too little."""
    a, b = _finite(numerator_rounds), _finite(denominator_rounds)
    over = OVER_ROUNDS
    statistic = _ratio_of_medians
    if a.size < 2 or b.size < 2:
        a, b = _finite(_or_empty(numerator_frames)), _finite(_or_empty(denominator_frames))
        over = OVER_FRAMES
        if quantile is not None:
            statistic = _ratio_of_quantiles(quantile)
    if a.size < 2 or b.size < 2 or np.median(b) <= 0:
        return None
    value = float(statistic(a, b))
    n = int(min(a.size, b.size))
    if np.all(a == a[0]) and np.all(b == b[0]):
        return Estimate(value, Interval(value, value, CONFIDENCE, over, n))
    low, high = _bootstrap((a, b), statistic)
    return Estimate(value, Interval(low, high, CONFIDENCE, over, n))


def mann_whitney(a, b) -> float | None:
    """The two-sided Mann-Whitney U p-value of samples ``a`` and ``b`` (None where either has fewer
    than ``MIN_TEST_SAMPLES`` values, or every value is the same)."""
    from scipy.stats import mannwhitneyu

    x, y = _finite(a), _finite(b)
    if x.size < MIN_TEST_SAMPLES or y.size < MIN_TEST_SAMPLES:
        return None
    if np.all(np.concatenate([x, y]) == x[0]):
        return None
    return float(mannwhitneyu(x, y, alternative="two-sided").pvalue)


def relative_spread(values) -> float | None:
    """(max - min) / median of ``values`` (None for fewer than two or a zero median): how far apart
    a setting's rounds fell."""
    sample = _finite(values)
    if sample.size < 2 or np.median(sample) <= 0:
        return None
    return float((sample.max() - sample.min()) / np.median(sample))


def quartile_spread(values) -> float | None:
    """Interquartile range / median of ``values`` (None for fewer than four or a zero median): the
    spread of one round's frames."""
    sample = _finite(values)
    if sample.size < 4 or np.median(sample) <= 0:
        return None
    q1, q3 = np.percentile(sample, [25, 75])
    return float((q3 - q1) / np.median(sample))


def _fps_of(frames_ms) -> np.ndarray:
    sample = _finite(frames_ms)
    return 1000.0 / sample[sample > 0]


def _round_median(frames_ms) -> float | None:
    sample = _finite(_or_empty(frames_ms))
    return float(np.median(sample)) if sample.size else None


@dataclass(frozen=True)
class SettingFigures:
    """One setting of a study over its rounds: its frame time and FPS with intervals, its speedup
    over the baseline with its interval, the Mann-Whitney p-value of its frame times against the
    baseline's, and its rounds' spread (``spread_over``: ``rounds`` or, with one round, ``frames``)."""

    name: str
    rounds: int  # rounds that measured it
    frame_ms: Estimate | None
    fps: Estimate | None
    speedup: Estimate | None  # None for the baseline itself, or with no baseline to divide by
    p_value: float | None
    spread: float | None
    spread_over: str
    round_frame_ms: tuple[float | None, ...]  # median frame ms of each round (None: not measured)

    @property
    def within_noise(self) -> bool:
        """The speedup's interval contains 1 (no speedup, or the baseline: True)."""
        return self.speedup is None or self.speedup.within_noise_of(1.0)

    def to_json(self) -> dict:
        """Plain data for a JSON document."""

        def est(e):
            return None if e is None else e.to_json()

        return {
            "name": self.name,
            "rounds": self.rounds,
            "frame_ms": est(self.frame_ms),
            "fps": est(self.fps),
            "speedup": est(self.speedup),
            "within_noise": self.within_noise,
            "p_value": self.p_value,
            "spread": self.spread,
            "spread_over": self.spread_over,
            "round_frame_ms": list(self.round_frame_ms),
        }

    @classmethod
    def from_json(cls, data: dict) -> SettingFigures:
        """The figures ``to_json`` wrote."""

        def est(e):
            return None if e is None else Estimate.from_json(e)

        return cls(
            data["name"], int(data["rounds"]), est(data["frame_ms"]), est(data["fps"]), est(data["speedup"]),
            data["p_value"], data["spread"], data["spread_over"], tuple(data["round_frame_ms"]),
        )  # fmt: skip


def fps_ratio(rounds_ms, baseline_rounds_ms) -> Estimate | None:
    """The FPS of one setting over another's, from their per-round frame times in ms (aligned lists,
    None where a round did not measure it): per-round ratios over the rounds both measured, or with
    fewer than two such rounds the frames of the first of them (``ratio_estimate``)."""
    fps = [None if r is None or not len(r) else 1000.0 / _round_median(r) for r in rounds_ms]
    base = [None if r is None or not len(r) else 1000.0 / _round_median(r) for r in baseline_rounds_ms]
    shared = [i for i, (a, b) in enumerate(zip(fps, base)) if a is not None and b is not None]
    first = shared[0] if shared else None
    return ratio_estimate(
        fps, base,
        None if first is None else _fps_of(rounds_ms[first]),
        None if first is None else _fps_of(baseline_rounds_ms[first]),
    )  # fmt: skip


def setting_figures(name: str, rounds_ms, baseline_rounds_ms=None) -> SettingFigures:
    """The ``SettingFigures`` of a setting from its frames' times in ms per round (a list per
    round; None or empty where the round did not measure it) and the baseline's, aligned by round
    (None: this is the baseline, or there is none)."""
    rounds_ms = [list(r) if r is not None else None for r in rounds_ms]
    medians = [_round_median(r) for r in rounds_ms]
    measured = [i for i, m in enumerate(medians) if m is not None and m > 0]
    one = rounds_ms[measured[0]] if measured else []
    frame_ms = estimate([medians[i] for i in measured], one)
    fps = estimate([1000.0 / medians[i] for i in measured], _fps_of(one))
    speedup = p_value = None
    if baseline_rounds_ms is not None:
        speedup = fps_ratio(rounds_ms, baseline_rounds_ms)
        pooled = [t for r in rounds_ms if r for t in r]
        base_pooled = [t for r in baseline_rounds_ms if r for t in r]
        p_value = mann_whitney(pooled, base_pooled)
    if len(measured) >= 2:
        spread, over = relative_spread([medians[i] for i in measured]), OVER_ROUNDS
    else:
        spread, over = quartile_spread(one), OVER_FRAMES
    return SettingFigures(name, len(measured), frame_ms, fps, speedup, p_value, spread, over, tuple(medians))
