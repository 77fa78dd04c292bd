"""Anti-aliasing: the accumulation rule, idle AA, the ``aa`` knob, and AA through the engine and bench."""

from __future__ import annotations

import json
import multiprocessing as mp
from pathlib import Path

import numpy as np
import pytest
from conftest import cached_model

from parrender import knobs
from parrender.cli import main
from parrender.render import accumulate, samples
from parrender.render.accumulate import Accumulator, IdleAA, average, resolve, same_camera
from parrender.render.camera import Camera, load_camera_path

HOLD_PATH = Path(__file__).resolve().parents[1] / "configs" / "paths" / "hold.path"
SIZE = (64, 48)


# -- the rule, without GL ------------------------------------------------------------------------
def test_resolve_is_round_half_up_for_every_count_and_sum():
    for n in range(1, samples.MAX_SAMPLES + 1):
        sums = np.arange(255 * n + 1, dtype=np.uint32)
        got = resolve(sums, n).astype(np.int64)
        want = np.floor(sums.astype(np.float64) / n + 0.5).astype(np.int64)
        assert np.array_equal(got, want), n
        assert np.array_equal(got, (sums + n // 2) // n), n


def test_accumulator_gives_the_frame_back_and_rounds_halves_up():
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 256, (5, 7, 4), dtype=np.uint8)
    assert np.array_equal(average([frame]), frame)
    assert np.array_equal(average([frame] * 9), frame)
    ones, twos = np.ones((1, 1, 4), np.uint8), np.full((1, 1, 4), 2, np.uint8)
    assert average([ones, twos]).ravel().tolist() == [2, 2, 2, 2]  # 1.5 -> 2
    assert average([ones, ones, twos]).ravel().tolist() == [1, 1, 1, 1]  # 1.33 -> 1
    assert average([np.full((1, 1, 4), 255, np.uint8)] * samples.MAX_SAMPLES).ravel().tolist() == [255] * 4
    acc = Accumulator(frame.shape)
    acc.add(frame)
    acc.add(np.zeros_like(frame))
    assert np.array_equal(acc.image(), (frame.astype(np.uint32) + 1) // 2)
    acc.reset()
    acc.add(frame)
    assert acc.count == 1 and np.array_equal(acc.image(), frame)
    with pytest.raises(ValueError, match="expected"):
        acc.add(frame[:, :3])
    with pytest.raises(ValueError):
        resolve(np.zeros(4, np.uint32), 0)


def test_render_accumulated_walks_the_sample_pattern():
    seen = []

    def render(jitter):
        seen.append(jitter)
        return np.full((2, 2, 4), len(seen) * 10, np.uint8), len(seen)

    image, extras = accumulate.render_accumulated(render, 4)
    assert seen == [tuple(o) for o in samples.sample_offsets(4)] and seen[0] == (0.0, 0.0)
    assert extras == [1, 2, 3, 4] and image.ravel()[0] == 25  # (10 + 20 + 30 + 40) / 4


def test_idle_aa_accumulates_while_still_and_restarts_on_a_change():
    still = Camera(position=(0.0, 0.0, 3.0))
    moved = Camera(position=(0.0, 0.1, 3.0))
    idle = IdleAA(4)
    offsets = [tuple(o) for o in samples.sample_offsets(4)]
    frames = [np.full((1, 2, 4), v, np.uint8) for v in (10, 20, 30, 40)]
    for k in range(4):
        assert idle.begin(still) == offsets[k]
        idle.add(frames[k])
        assert idle.count == k + 1
        assert np.array_equal(idle.image(), average(frames[: k + 1]))
    assert idle.done and idle.begin(still) is None  # final: nothing more to render
    assert np.array_equal(idle.image(), average(frames))
    with pytest.raises(RuntimeError):
        idle.add(frames[0])
    assert idle.begin(moved) == offsets[0]  # any change restarts at the centre sample
    idle.add(frames[3])
    assert idle.count == 1 and np.array_equal(idle.image(), frames[3]) and idle.views == 2


def test_a_held_path_step_is_still_and_a_moving_one_is_not():
    path = load_camera_path(HOLD_PATH)
    cams = [path.camera_at(i) for i in range(path.loop_frames + 1)]
    changed = [i for i in range(1, len(cams)) if not same_camera(cams[i], cams[i - 1])]
    # still for 40 frames, 20 moving, 40 still, 20 moving (back to the start)
    assert changed == list(range(41, 61)) + list(range(101, 121))
    base = Camera(position=(0.0, 0.0, 3.0))
    assert same_camera(base, Camera(position=(0.0, 0.0, 3.0 + 3e-16)))  # an ulp moves no pixel
    assert not same_camera(base, Camera(position=(0.0, 0.0, 3.0001)))
    assert not same_camera(base, None)


def test_the_aa_knob():
    knob = knobs.BY_NAME["aa"]
    assert knobs.MAX_AA_SAMPLES == samples.MAX_SAMPLES
    assert knob.check(16) == 16 and knob.full == 1 and knob.default == 1
    for bad in (0, samples.MAX_SAMPLES + 1, 2.5, True, "4"):
        with pytest.raises(ValueError, match="whole number"):
            knob.check(bad)
    from parrender.config import ConfigError, parse_config

    with pytest.raises(ConfigError, match=r"render\.aa"):
        parse_config({"render": {"aa": 0}, "compound": {"mode": "db", "workers": 2}}, "t.toml")
    assert (
        parse_config({"render": {"aa": 8}, "compound": {"mode": "db", "workers": 2}}, "t.toml").render.aa == 8
    )


@pytest.mark.parametrize("argv, needle", [
    (["render", "synth:sphere:200", "--aa", "0"], "--aa"),
    (["render", "synth:sphere:200", "--aa", "1.5"], "--aa"),
    (["bench", "synth:sphere:200", "--no-engine", "--idle-aa"], "--idle-aa"),
])  # fmt: skip
def test_bad_aa_arguments_are_one_line_errors(argv, needle, capsys):
    with pytest.raises(SystemExit) as exc:
        code = main(argv)
        raise SystemExit(code)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    # argparse prints its usage above the error line, as for every flag
    assert needle in err.splitlines()[-1] and "Traceback" not in err


# -- with GL -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return cached_model(tmp_path_factory, "synth:sphere:4000")


def _one_context(model, camera, n):
    from parrender.render.single import render_frame

    image, _ = accumulate.render_accumulated(
        lambda j: render_frame(model.tree, camera, size=SIZE, jitter=j).color, n
    )
    return image.copy()


@pytest.mark.parametrize(
    "config_name, balance",
    [("single", None), ("2d-2", None), ("db-2", None), ("2d-2", "tiles"), ("db-2", "tiles")],
)
def test_engine_aa_equals_one_context_accumulation(egl, model, config_name, balance):
    from parrender.config import resolve_config
    from parrender.measure.antialias import AntiAliased
    from parrender.parallel.engine import Engine
    from parrender.render.camera import spin_camera
    from parrender.render.renderer import RenderSettings

    camera = spin_camera(30, distance=2.8)
    want = _one_context(model, camera, 4)
    aliased = _one_context(model, camera, 1)
    assert not np.array_equal(want, aliased)  # the jitter changed the edges
    config = resolve_config(config_name)
    config = config if balance is None else config.with_balance_mode(balance)  # the tile queue jitters too
    with Engine(config, model, size=SIZE, settings=RenderSettings(aa=4)) as engine:
        target = AntiAliased(engine, engine.settings.aa)
        got = target.render(camera)
        timings = target.last_timings
    assert np.array_equal(got, want)
    assert timings.samples == 4 and timings.total > 0
    assert sum(w.triangles for w in timings.workers if w is not None) > 0
    assert not mp.active_children()


def test_idle_aa_in_one_context_reaches_the_full_average(egl, model):
    from parrender.measure.antialias import AntiAliased
    from parrender.measure.inprocess import InProcessTarget
    from parrender.render.camera import spin_camera
    from parrender.render.renderer import RenderSettings

    camera = spin_camera(10, distance=2.8)
    with AntiAliased(InProcessTarget(model.tree, SIZE, RenderSettings(aa=3)), 3, idle=True) as target:
        counts, images = [], []
        for _ in range(5):
            images.append(target.render(camera))
            counts.append(target.last_timings.samples)
        rendered = [any(w is not None for w in target.last_timings.workers)]
        target.render(spin_camera(11, distance=2.8))
        after_move = target.last_timings.samples
    assert counts == [1, 2, 3, 3, 3] and rendered == [False] and after_move == 1
    assert np.array_equal(images[0], _one_context(model, camera, 1))
    assert np.array_equal(images[2], _one_context(model, camera, 3)) and np.array_equal(images[4], images[2])


def test_bench_idle_aa_reports_the_samples(egl, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("PARRENDER_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "b.json"
    argv = [
        "bench",
        "synth:sphere:2000",
        "--no-engine",
        "--size",
        "64x48",
        "--frames",
        "6",
        "--warmup",
        "0",
        "--aa",
        "4",
        "--idle-aa",
        "--camera-path",
        str(HOLD_PATH),
        "--json",
        str(out),
    ]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "idle anti-aliasing (up to 4 samples)" in text and "3 of 6 had all 4; 4 rendered a sample" in text
    doc = json.loads(out.read_text())
    assert [f["samples"] for f in doc["frames"]] == [1, 2, 3, 4, 4, 4]
    assert doc["settings"]["aa"] == 4 and doc["settings"]["idle_aa"] is True


def test_a_jitter_moves_the_whole_sample_pattern(egl, model):
    """``AntiAliased.render(jitter=j)`` (the view refining an N-sample frame) averages the pattern moved by j."""
    from parrender.commands.view import make_engine
    from parrender.measure.antialias import AntiAliased
    from parrender.measure.inprocess import InProcessTarget
    from parrender.render.camera import spin_camera
    from parrender.render.renderer import RenderSettings
    from parrender.render.single import render_frame

    camera, shift = spin_camera(20, distance=2.8), (0.25, -0.125)
    with AntiAliased(InProcessTarget(model.tree, SIZE, RenderSettings(aa=2)), 2) as target:
        got = target.render(camera, jitter=shift)
    acc = Accumulator((SIZE[1], SIZE[0], 4))
    for dx, dy in samples.sample_offsets(2):
        acc.add(render_frame(model.tree, camera, size=SIZE, jitter=(dx + shift[0], dy + shift[1])).color)
    assert np.array_equal(got, acc.image())
    with AntiAliased(InProcessTarget(model.tree, SIZE, RenderSettings(aa=2)), 2, idle=True) as idle:
        with pytest.raises(ValueError, match="own jitter"):
            idle.render(camera, jitter=shift)
    from parrender.config import resolve_config

    assert isinstance(make_engine(resolve_config("single"), model, SIZE, RenderSettings(aa=2)), AntiAliased)
