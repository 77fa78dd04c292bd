"""The verdict rules (``measure.verdict``) on crafted results: a clear winner, a tie within noise, a
loss explained by draw time and one by compositing, and tune's simplest-within-noise pick."""

from __future__ import annotations

import numpy as np

from parrender.measure import verdict
from parrender.measure.statistics import setting_figures

ROUNDS = 5


def frames_ms(median: float, jitter: float, seed: int) -> list[list[float]]:
    """Per round, eight frame times around ``median`` (the round's own drift included)."""
    rng = np.random.default_rng(seed)
    out = []
    for r in range(ROUNDS):
        drift = 1.0 + 0.02 * np.sin(r)
        out.append(list(median * drift * (1.0 + jitter * rng.standard_normal(8))))
    return out


def contender(name, workers, rounds, base_rounds, stages, worker_draw=(), simplicity=()):
    figures = setting_figures(name, rounds, None if name == "single" else base_rounds)
    return verdict.Contender(
        name, workers, figures, tuple(rounds), {"frame": float(np.median(rounds)), **stages},
        tuple(worker_draw), simplicity,
    )  # fmt: skip


BASE_STAGES = {"draw": 16.7, "cull": 0.2, "readback": 1.0, "sync": 0.1, "composite": 0.0, "assemble": 0.0}


def test_clear_winner_is_named_with_its_interval():
    base = frames_ms(20.0, 0.01, 1)
    fast = frames_ms(10.0, 0.01, 2)
    cs = [
        contender("single", 1, base, base, BASE_STAGES),
        contender("db-2", 2, fast, base, {**BASE_STAGES, "draw": 8.0}, (8.0, 7.9)),
    ]
    v = verdict.compare_verdict(cs, "single")
    assert v.fastest == "db-2" and v.within_noise == [] and v.losses == {}
    assert v.text().startswith("db-2 is the fastest: 2.0")
    assert "95% CI" in v.text() and "over 5 rounds" in v.text()


def test_tie_within_noise_is_said():
    base = frames_ms(20.0, 0.01, 1)
    a = frames_ms(10.0, 0.08, 3)
    b = [[t * 1.01 for t in r] for r in frames_ms(10.0, 0.08, 4)]
    cs = [
        contender("single", 1, base, base, BASE_STAGES),
        contender("2d-2", 2, a, base, {**BASE_STAGES, "draw": 8.0}),
        contender("db-2", 2, b, base, {**BASE_STAGES, "draw": 8.0}),
    ]
    v = verdict.compare_verdict(cs, "single")
    assert v.fastest in ("2d-2", "db-2")
    other = {"2d-2", "db-2"} - {v.fastest}
    assert v.within_noise == list(other)
    assert "within noise of it" in v.text()


def test_loss_explained_by_draw_time():
    base = frames_ms(20.0, 0.01, 1)
    slow = frames_ms(30.0, 0.01, 5)
    cs = [
        contender("single", 1, base, base, BASE_STAGES),
        contender("db-2", 2, slow, base, {**BASE_STAGES, "draw": 25.0}, (24.0, 26.0)),
    ]
    v = verdict.compare_verdict(cs, "single", cores=2)
    assert v.fastest == "single"
    reason = v.losses["db-2"]
    assert "takes longer than single's whole draw" in reason and "share the cores" in reason
    assert "26.0 ms" in reason and "16.7 ms" in reason
    assert "Slower than single beyond noise: db-2" in v.text()


def test_loss_explained_by_compositing():
    base = frames_ms(20.0, 0.01, 1)
    slow = frames_ms(26.0, 0.01, 6)
    stages = {**BASE_STAGES, "draw": 9.0, "composite": 9.5}
    cs = [
        contender("single", 1, base, base, BASE_STAGES),
        contender("db-2", 2, slow, base, stages, (9.0, 8.5)),
    ]
    v = verdict.compare_verdict(cs, "single")
    assert v.losses["db-2"].startswith("compositing is ")
    share = round(9.5 / np.median(slow) * 100)
    assert f"compositing is {share}% of the frame" in v.losses["db-2"]


def test_a_config_within_noise_of_single_is_no_loss():
    base = frames_ms(20.0, 0.05, 1)
    same = frames_ms(20.0, 0.05, 7)
    cs = [
        contender("single", 1, base, base, BASE_STAGES),
        contender("db-2", 2, same, base, {**BASE_STAGES, "draw": 25.0}, (25.0,)),
    ]
    v = verdict.compare_verdict(cs, "single")
    assert v.losses == {}


def test_tune_picks_the_simplest_within_noise_else_the_fastest():
    base = frames_ms(20.0, 0.01, 1)
    two = frames_ms(10.0, 0.08, 8)
    three = [[t * 0.99 for t in r] for r in frames_ms(10.0, 0.08, 9)]
    cs = [
        contender("single", 1, base, base, BASE_STAGES, simplicity=(1,)),
        contender("db-2", 2, two, base, BASE_STAGES, simplicity=(2,)),
        contender("db-3", 3, three, base, BASE_STAGES, simplicity=(3,)),
    ]
    pick, v = verdict.simplest_within_noise(cs, "single")
    assert pick.name == "db-2"
    faster = frames_ms(5.0, 0.01, 10)
    cs[2] = contender("db-3", 3, faster, base, BASE_STAGES, simplicity=(3,))
    pick, v = verdict.simplest_within_noise(cs, "single")
    assert pick.name == "db-3" and "beyond noise" in v.text()
