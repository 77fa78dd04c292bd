"""The DFR controller (``parrender.balance.dfr``): Equalizer's update rule, its bounds and its edges.

The synthetic cost model is what DFR assumes plus what it does not: a frame takes
``fixed + per_pixel_full * scale**2`` seconds (the pixel count goes with the square of the scale,
the fixed part is vertex work and the frame's round trip), so the scale that meets a target rate
is known in closed form and convergence can be checked against it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from parrender import knobs
from parrender.balance import dfr
from parrender.balance.dfr import DFRController, next_scale

SCALE_KNOB = knobs.BY_NAME["resolution_scale"]


def frame_time(scale, fixed: float, per_pixel_full: float):
    """Seconds a frame takes at ``scale``: a fixed part plus a part proportional to the pixel count."""
    return fixed + per_pixel_full * np.square(scale)


def exact_scale(target_fps: float, fixed: float, per_pixel_full: float) -> float:
    """The scale at which the cost model runs at exactly ``target_fps``."""
    return math.sqrt((1.0 / target_fps - fixed) / per_pixel_full)


def run(
    controller: DFRController, frames: int, fixed: float, per_pixel_full: float, noise=None
) -> np.ndarray:
    """The scales of ``frames`` consecutive frames (the first is the controller's starting scale)."""
    scales = [controller.scale]
    for i in range(frames - 1):
        t = frame_time(controller.scale, fixed, per_pixel_full)
        if noise is not None:
            t *= noise[i]
        scales.append(controller.update_frame_time(t))
    return np.array(scales)


# --------------------------------------------------------------------------- the rule itself


def test_update_is_equalizers_formula():
    # zoom *= (sqrt(current / target) - 1) * damping + 1, inside the clamp
    assert next_scale(0.8, 20.0, 30.0, 0.5, 0.1) == pytest.approx(0.8 * ((math.sqrt(20 / 30) - 1) * 0.5 + 1))
    assert next_scale(0.5, 45.0, 30.0, 0.3, 0.1) == pytest.approx(0.5 * ((math.sqrt(1.5) - 1) * 0.3 + 1))
    assert next_scale(0.6, 30.0, 30.0) == 0.6  # on target: no change


def test_fill_bound_frame_reaches_the_target_in_one_step_without_damping():
    # fps ~ 1 / scale**2: s * sqrt(fps / target) is exactly the scale that hits the target
    c = DFRController(target_fps=40.0, damping=1.0, min_scale=0.1)
    c.update_frame_time(frame_time(c.scale, 0.0, 0.05))  # 20 FPS at full size
    assert c.scale == pytest.approx(exact_scale(40.0, 0.0, 0.05))
    assert 1.0 / frame_time(c.scale, 0.0, 0.05) == pytest.approx(40.0)


@pytest.mark.parametrize("damping", [0.25, 0.5, 0.75, 1.0])
@pytest.mark.parametrize("start", [1.0, 0.25])
def test_converges_to_the_target_with_a_fixed_cost(damping, start):
    fixed, per_pixel = 0.010, 0.040  # 20 FPS at full size, 100 FPS at most
    target = 40.0
    c = DFRController(target, damping=damping, min_scale=0.25, scale=start)
    scales = run(c, 80, fixed, per_pixel)
    want = exact_scale(target, fixed, per_pixel)
    assert scales[-1] == pytest.approx(want, rel=1e-3)
    assert 1.0 / frame_time(scales[-1], fixed, per_pixel) == pytest.approx(target, rel=2e-3)
    # approaching from one side, never overshooting: the fixed part makes each step under-correct
    steps = np.diff(scales)
    if start > want:
        assert np.all(steps <= 1e-15) and np.all(scales >= want - 1e-9)
    else:
        assert np.all(steps >= -1e-15) and np.all(scales <= want + 1e-9)


def test_less_damping_converges_faster():
    fixed, per_pixel, target = 0.010, 0.040, 40.0
    want = exact_scale(target, fixed, per_pixel)

    def frames_to_settle(damping):
        scales = run(DFRController(target, damping=damping), 200, fixed, per_pixel)
        inside = np.abs(scales / want - 1.0) < 0.01
        return int(np.argmax(inside)) if inside.any() else 10**6

    n = [frames_to_settle(d) for d in (1.0, 0.5, 0.25, 0.1)]
    assert n[0] < n[1] < n[2] < n[3] < 10**6, n
    assert n[1] <= 12  # the default settles within 1% in 11 frames here (20% of the full frame is fixed cost)


def test_zero_damping_freezes_the_scale():
    for fps in (0.0, 1.0, 30.0, 1e9, math.inf, math.nan):
        assert next_scale(0.7, fps, 30.0, damping=0.0) == 0.7


def test_unreachable_target_rests_at_min_scale_and_easy_target_at_full_size():
    # the fixed part alone is slower than the target: the controller goes to min_scale and stays
    c = DFRController(target_fps=200.0, min_scale=0.3)
    scales = run(c, 40, 0.010, 0.040)
    assert scales[-1] == 0.3 and np.all(scales[-10:] == 0.3)
    # full size is already faster than the target: the scale climbs back to 1 and stays
    c = DFRController(target_fps=10.0, scale=0.3)
    scales = run(c, 40, 0.010, 0.040)
    assert scales[-1] == 1.0 and np.all(scales[-10:] == 1.0)


def test_follows_a_jump_in_cost():
    target, fixed = 30.0, 0.005
    c = DFRController(target)
    run(c, 40, fixed, 0.020)
    before = c.scale
    assert before == 1.0  # 40 FPS at full size: no reason to drop pixels
    scales = run(c, 15, fixed, 0.080)  # the model now fills 4x the pixels
    want = exact_scale(target, fixed, 0.080)
    assert abs(scales[-1] / want - 1.0) < 0.01
    assert np.all(np.diff(scales) <= 1e-15)


def test_noisy_timings_stay_near_the_target():
    rng = np.random.default_rng(7)
    fixed, per_pixel, target = 0.010, 0.040, 40.0
    noise = rng.uniform(0.85, 1.15, size=400)  # llvmpipe's frame-to-frame noise is about +-15%
    scales = run(DFRController(target), 400, fixed, per_pixel, noise)
    want = exact_scale(target, fixed, per_pixel)
    assert abs(np.median(scales[50:]) / want - 1.0) < 0.05
    # damping smooths the noise: smaller damping, steadier scale
    calm = run(DFRController(target, damping=0.1), 400, fixed, per_pixel, noise)
    assert np.std(calm[100:]) < np.std(scales[100:])


# --------------------------------------------------------------------------- bounds


def test_never_leaves_min_scale_to_full_size_vectorized():
    rng = np.random.default_rng(3)
    n = 20000
    min_scale = 0.2
    scale = rng.uniform(min_scale, 1.0, n)
    fps = np.exp(rng.uniform(math.log(1e-6), math.log(1e6), n))
    fps[:50] = 0.0
    fps[50:100] = math.inf
    fps[100:150] = math.nan
    for damping in (0.0, 0.3, 1.0):
        out = next_scale(scale, fps, 30.0, damping, min_scale)
        assert out.shape == (n,) and np.all(np.isfinite(out))
        assert out.min() >= min_scale and out.max() <= 1.0
        # and every one is a value the resolution_scale knob accepts
        for s in (out.min(), out.max()):
            assert SCALE_KNOB.check(float(s)) == s


def test_vectorized_matches_scalar_calls():
    scale = np.array([0.25, 0.5, 0.9, 1.0])
    fps = np.array([5.0, 30.0, 120.0, 0.0])
    out = next_scale(scale, fps, 30.0, 0.5, 0.25)
    assert isinstance(out, np.ndarray)
    assert out.tolist() == [next_scale(float(s), float(f), 30.0, 0.5, 0.25) for s, f in zip(scale, fps)]
    assert isinstance(next_scale(0.5, 30.0, 30.0), float)


def test_a_scale_outside_the_range_is_clamped_first():
    assert next_scale(0.1, 30.0, 30.0, min_scale=0.25) == 0.25
    assert next_scale(3.0, 30.0, 30.0) == 1.0
    assert DFRController(30.0, min_scale=0.5, scale=0.2).scale == 0.5


def test_min_scale_is_checked_against_the_knob():
    assert dfr.check_min_scale(1.0) == 1.0
    for bad in (0.0, -0.1, 1.5, math.nan, "0.5", True):
        with pytest.raises(ValueError, match=r"min_scale must be a number in \(0, 1\]"):
            DFRController(30.0, min_scale=bad)
    assert DFRController(30.0, min_scale=1.0).update(1.0) == 1.0  # min_scale 1: DFR is off


# --------------------------------------------------------------------------- edges


def test_extreme_rates():
    # fps 0 (a frame that never finished): the largest single step down, by 1 - damping
    assert next_scale(0.8, 0.0, 30.0, 0.5, 0.1) == pytest.approx(0.4)
    assert next_scale(0.8, 0.0, 30.0, 1.0, 0.1) == 0.1  # undamped: straight to the floor
    # fps inf (a frame timed at 0 s): full size
    assert next_scale(0.3, math.inf, 30.0) == 1.0
    assert next_scale(0.3, 1e308, 30.0) == 1.0  # no overflow warning turns into a wrong value
    # NaN: no measurement, no change
    assert next_scale(0.3, math.nan, 30.0) == 0.3


def test_frame_time_edges():
    c = DFRController(30.0, scale=0.5)
    assert c.update_frame_time(math.nan) == 0.5
    assert c.update_frame_time(0.0) == 1.0
    with pytest.raises(ValueError, match="frame time"):
        c.update_frame_time(-0.01)
    assert c.scale == 1.0  # a refused input leaves the state alone


@pytest.mark.parametrize("target", [0.0, -30.0, math.nan, math.inf, -math.inf, "30", None, True])
def test_bad_target_is_refused(target):
    with pytest.raises(ValueError, match="target_fps"):
        DFRController(target)
    with pytest.raises(ValueError, match="target_fps"):
        next_scale(0.5, 30.0, target)


@pytest.mark.parametrize("damping", [-0.1, 1.01, math.nan, "0.5", None])
def test_bad_damping_is_refused(damping):
    with pytest.raises(ValueError, match="damping"):
        DFRController(30.0, damping=damping)


def test_negative_rate_and_bad_scale_are_refused():
    with pytest.raises(ValueError, match="fps"):
        next_scale(0.5, -1.0, 30.0)
    with pytest.raises(ValueError, match="fps"):
        next_scale(np.array([0.5, 0.5]), np.array([30.0, -1e-9]), 30.0)
    for bad in (0.0, -0.5, math.nan, math.inf):
        with pytest.raises(ValueError, match="scale"):
            next_scale(bad, 30.0, 30.0)
    with pytest.raises(ValueError):
        DFRController(30.0, scale=0.0)


def test_reset_and_repr():
    c = DFRController(30.0, damping=0.5, min_scale=0.25)
    c.update(5.0)
    assert c.scale < 1.0
    assert c.reset() == 1.0 and c.scale == 1.0
    assert c.reset(0.1) == 0.25
    assert "target_fps=30" in repr(c) and "scale=0.25" in repr(c)
