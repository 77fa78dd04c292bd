"""The statistics of repeated runs (``measure.statistics``) against scipy on known samples, the
rotation order of rounds, and the machine-noise record (``measure.noise``)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as sps

from parrender.measure import noise, statistics


def scipy_median_ci(sample):
    result = sps.bootstrap(
        (np.asarray(sample, dtype=float),),
        np.median,
        n_resamples=statistics.RESAMPLES,
        confidence_level=statistics.CONFIDENCE,
        method="percentile",
        rng=np.random.default_rng(statistics.SEED),
    )
    return result.confidence_interval


def test_rotation_runs_every_setting_in_every_position():
    items = ["A", "B", "C"]
    orders = [statistics.rotation(items, r) for r in range(4)]
    assert orders == [["A", "B", "C"], ["B", "C", "A"], ["C", "A", "B"], ["A", "B", "C"]]
    for position in range(3):
        assert sorted(o[position] for o in orders[:3]) == items
    assert statistics.rotation([], 2) == []


def test_median_interval_is_scipys_percentile_bootstrap():
    sample = [10.2, 11.0, 9.7, 10.5, 12.1, 10.0, 10.8, 9.9, 11.4, 10.3]
    interval = statistics.median_interval(sample, statistics.OVER_FRAMES)
    low, high = scipy_median_ci(sample)
    assert interval.low == pytest.approx(low) and interval.high == pytest.approx(high)
    assert interval.over == "frames" and interval.n == 10 and interval.level == 0.95
    assert interval.contains(float(np.median(sample)))


def test_estimate_says_what_it_resampled_over():
    over_rounds = statistics.estimate([10.0, 11.0, 12.0], [1.0, 2.0])
    assert over_rounds.value == 11.0 and over_rounds.interval.over == "rounds"
    one_round = statistics.estimate([10.0], [9.0, 10.0, 11.0, 12.0])
    assert one_round.value == 10.5 and one_round.interval.over == "frames"
    single = statistics.estimate([10.0], [])
    assert single.value == 10.0 and single.interval is None
    assert statistics.estimate([], []) is None


def test_ratio_comes_from_per_round_ratios():
    # the second setting is 2x as fast in every round though the rounds drift by 50%
    setting = [20.0, 30.0, 40.0, 25.0]
    baseline = [10.0, 15.0, 20.0, 12.5]
    ratio = statistics.ratio_estimate(setting, baseline)
    assert ratio.value == pytest.approx(2.0)
    assert ratio.interval.low == pytest.approx(2.0) and ratio.interval.high == pytest.approx(2.0)
    assert ratio.interval.over == "rounds"
    # the ratio of the pooled medians would have seen the drift as noise
    ratios = [1.9, 2.1, 2.0, 2.3, 1.8]
    est = statistics.ratio_estimate([r * 10 for r in ratios], [10.0] * 5)
    low, high = scipy_median_ci(ratios)
    assert est.value == pytest.approx(2.0)
    assert est.interval.low == pytest.approx(low) and est.interval.high == pytest.approx(high)


def test_one_round_ratio_is_the_two_sample_bootstrap_over_frames():
    a = [21.0, 19.0, 20.5, 20.0, 22.0, 19.5]
    b = [10.0, 10.5, 9.5, 10.2, 9.8, 10.1]
    est = statistics.ratio_estimate([20.0], [10.0], a, b)
    ref = sps.bootstrap(
        (np.array(a), np.array(b)),
        lambda x, y, axis=-1: np.median(x, axis=axis) / np.median(y, axis=axis),
        n_resamples=statistics.RESAMPLES,
        confidence_level=statistics.CONFIDENCE,
        method="percentile",
        vectorized=True,
        rng=np.random.default_rng(statistics.SEED),
    )
    assert est.value == pytest.approx(np.median(a) / np.median(b))
    assert est.interval.over == "frames"
    assert est.interval.low == pytest.approx(ref.confidence_interval.low)
    assert est.interval.high == pytest.approx(ref.confidence_interval.high)


def test_mann_whitney_is_scipys():
    a, b = [1.0, 2.0, 3.0, 4.0, 5.0], [3.5, 6.0, 7.0, 8.0, 9.0]
    assert statistics.mann_whitney(a, b) == pytest.approx(sps.mannwhitneyu(a, b).pvalue)
    assert statistics.mann_whitney([1.0, 2.0], b) is None
    assert statistics.mann_whitney([2.0] * 4, [2.0] * 4) is None


def test_setting_figures_from_frame_times():
    rounds = [[10.0, 10.0, 10.0], [20.0, 20.0, 20.0], [10.0, 11.0, 9.0]]
    base = [[20.0, 20.0, 20.0], [40.0, 40.0, 40.0], [20.0, 22.0, 18.0]]
    fig = statistics.setting_figures("db-2", rounds, base)
    assert fig.rounds == 3 and fig.frame_ms.value == 10.0 and fig.frame_ms.interval.over == "rounds"
    assert fig.speedup.value == pytest.approx(2.0) and not fig.within_noise
    assert fig.spread == pytest.approx((20 - 10) / 10)
    same = statistics.SettingFigures.from_json(fig.to_json())
    assert same == fig
    # a round that did not measure the setting is skipped, not counted
    fig = statistics.setting_figures("db-2", [[10.0, 10.0], None], [[10.0, 12.0], [10.0, 11.0]])
    assert fig.rounds == 1 and fig.spread_over == "frames"


def test_noise_flags_a_busy_machine_by_load_and_by_spread():
    quiet = {"load_average": [0.1, 0.1, 0.1], "cpu_mhz": None}
    busy = {"load_average": [noise.usable_cores() + 3.0, 1.0, 1.0], "cpu_mhz": [2400.0]}
    record = noise.judge(quiet, quiet, {"single": 0.05})
    assert not record.busy and record.warning() is None
    record = noise.judge(quiet, busy, {"single": 0.05})
    assert record.busy and "after" in record.reasons[0]
    assert record.warning().startswith("parrender: warning: ") and "\n" not in record.warning()
    record = noise.judge(quiet, quiet, {"single": 0.05, "db-2": 0.4, "2d-2": 0.3})
    assert record.busy and "db-2" in record.reasons[0] and "1 more" in record.reasons[0]
    doc = record.to_json()
    assert doc["busy"] is True and doc["spread_threshold"] == noise.SPREAD_THRESHOLD
    state = noise.machine_state()
    assert set(state) == {"load_average", "cpu_mhz"}


def test_a_balance_pair_rotates_as_one_unit():
    from parrender.measure.compare import run_units

    runs_of = [
        ("single", None),
        ("2d-2 (static)", {"config": "2d-2", "side": "static"}),
        ("2d-2 (balanced)", {"config": "2d-2", "side": "balanced"}),
        ("eye-2", None),
    ]
    units = run_units(runs_of)
    assert units == [[0], [1, 2], [3]]
    orders = [[i for unit in statistics.rotation(units, r) for i in unit] for r in range(3)]
    assert orders == [[0, 1, 2, 3], [1, 2, 3, 0], [3, 0, 1, 2]]
