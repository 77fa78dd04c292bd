"""Dynamic frame resolution in the engine: ``[balance] target_fps`` drives the resolution scale of
every frame. Config and share-carrying tests run everywhere; engine tests need EGL and skip without it."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import cached_model

from parrender.config import BalanceSettings, ConfigError, parse_config, resolve_config
from parrender.decomp.compound import compile_plan, rescale_shares, scaled_size, upscale_pairs

SIZE = (128, 96)
FRAMES = 8
UNREACHABLE_FPS = 1e6  # no frame of any size runs a microsecond
EASY_FPS = 0.001  # every frame here runs far faster than 1,000 s, a cold cache's kernel compiles included


def dfr_config(name: str, target_fps: float, mode: str = "none", **engine):
    base = resolve_config(name)
    return dataclasses.replace(
        base,
        balance=BalanceSettings(mode=mode, target_fps=target_fps),
        engine=dataclasses.replace(base.engine, **engine),
    )


# ----------------------------------------------------------------------------------------------
# config and shares (no GL)
# ----------------------------------------------------------------------------------------------


def _parse(balance: dict, **engine):
    return parse_config(
        {"balance": balance, "engine": engine, "compound": {"mode": "2d", "workers": 2}}, "dfr.toml"
    )


def test_dfr_keys_parse_with_defaults_and_dfr_stays_off_without_a_target():
    assert _parse({}).balance.target_fps is None
    settings = _parse({"target_fps": 30, "dfr_damping": 0.25, "min_scale": 0.5}).balance
    assert (settings.target_fps, settings.dfr_damping, settings.min_scale) == (30.0, 0.25, 0.5)
    assert isinstance(settings.target_fps, float)


@pytest.mark.parametrize("key, value", [
    ("target_fps", 0), ("target_fps", -5), ("target_fps", math.inf), ("target_fps", math.nan),
    ("target_fps", "fast"), ("target_fps", True), ("dfr_damping", 1.5), ("min_scale", 0.0), ("min_scale", 2.0),
])  # fmt: skip
def test_bad_dfr_values_are_one_line_errors_naming_the_key(key, value):
    balance = {"target_fps": 30, key: value}
    with pytest.raises(ConfigError, match=rf"^dfr\.toml: balance\.{key}: ") as info:
        _parse(balance)
    assert "\n" not in str(info.value)
    with pytest.raises(ConfigError, match=rf"balance\.{key}"):  # built in code: the same rule
        BalanceSettings(**balance)


def test_min_scale_above_the_resolution_scale_is_refused():
    with pytest.raises(ConfigError, match=r"balance\.min_scale: 0\.6 is above engine\.resolution_scale 0\.5"):
        _parse({"target_fps": 30, "min_scale": 0.6}, resolution_scale=0.5)
    assert _parse({"min_scale": 0.6}, resolution_scale=0.5).balance.min_scale == 0.6  # DFR off: no range


def _coverage(plan, shares) -> list[np.ndarray]:
    """Per eye, the summed DB range length of the shares covering each pixel (a tiling: exactly 1)."""
    grids = []
    for index, eye in enumerate(plan.eyes):
        grid = np.zeros((eye.size[1], eye.size[0]), np.float64)
        for s in shares:
            if s.eye_index == index:
                x, y, w, h = s.viewport
                grid[y : y + h, x : x + w] += s.db_range[1] - s.db_range[0]
        grids.append(grid)
    return grids


@pytest.mark.parametrize("name", ["2d-4", "2d-db-4", "eye-2", "db-2"])
@pytest.mark.parametrize("size", [(37, 23), (2, 1), (96, 64)])
def test_rescaled_shares_still_tile_every_eye(name, size):
    config = resolve_config(name)
    full, small = compile_plan(config, SIZE), compile_plan(config, size)
    carried = rescale_shares(full.shares, full, small)
    assert all(np.allclose(grid, 1.0) for grid in _coverage(small, carried))
    assert [s.db_range for s in carried] == [s.db_range for s in full.shares]
    small.with_shares(carried)  # the engine's own check accepts them
    assert rescale_shares(full.shares, full, full) == full.shares


def test_rescaled_edges_round_half_up_and_may_empty_a_tile():
    config = resolve_config("2d-2")
    full, small = compile_plan(config, (128, 96)), compile_plan(config, (5, 3))
    left, right = full.shares
    # a balancer's uneven split: the edge at 64 of 128 lands at 2.5 of 5 -> 3; one at 12 -> 0.47 -> 0
    split = (
        dataclasses.replace(left, viewport=(0, 0, 64, 96)),
        dataclasses.replace(right, viewport=(64, 0, 64, 96)),
    )
    assert [s.viewport for s in rescale_shares(split, full, small)] == [(0, 0, 3, 3), (3, 0, 2, 3)]
    split = (
        dataclasses.replace(left, viewport=(0, 0, 12, 96)),
        dataclasses.replace(right, viewport=(12, 0, 116, 96)),
    )
    assert [s.viewport for s in rescale_shares(split, full, small)] == [(0, 0, 0, 3), (0, 0, 5, 3)]


# ----------------------------------------------------------------------------------------------
# the engine (EGL)
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def model(tmp_path_factory, ctx):
    return cached_model(tmp_path_factory, "synth:sphere:2000")


def cameras(count: int):
    from parrender.render.camera import spin_camera

    return [spin_camera(20 + 7 * k) for k in range(count)]


def expected_frame(engine, model, camera, ctx, render_size) -> np.ndarray:
    """The single-context reference at ``render_size``, upscaled to the output as the engine does."""
    from parrender.parallel.compositing.upscale import upscale, upscale_tables
    from parrender.parallel.engine import render_reference

    low_plan = compile_plan(engine.config, render_size)
    low = render_reference(
        low_plan, model.tree, camera, engine.settings, eye_base=engine.config.eye_base, ctx=ctx
    )
    full = engine.output_plan
    if render_size == full.output_size:
        return low
    width, height = full.output_size
    out = np.zeros((height, width), np.uint32)
    tables = upscale_tables(upscale_pairs(low_plan, full), render_size, full.output_size)
    src = np.ascontiguousarray(low).view(np.uint32).reshape(render_size[1], render_size[0])
    upscale(out, src, tables, engine.config.engine.upscale_filter == "bilinear")
    return out.view(np.uint8).reshape(height, width, 4)


def run_frames(engine, model, ctx, frames: int):
    """Render ``frames`` frames; check each against its reference (IceT's rule); each frame's (scale, size)."""
    from parrender.measure.quality import image_error

    seen = []
    for camera in cameras(frames):
        image = engine.render(camera)
        timings = engine.last_timings
        size = tuple(timings.render_size)
        assert size == scaled_size(engine.config, engine.output_plan.output_size, timings.scale)
        assert (timings.upscale > 0.0) == (size != engine.output_plan.output_size)
        error = image_error(image, expected_frame(engine, model, camera, ctx, size))
        assert error.passes_icet_rule, (timings.scale, size, error)
        seen.append((timings.scale, size))
    return seen


@pytest.mark.parametrize("name, mode, compositing", [
    ("2d-2", "load", "direct-send"), ("db-2", "none", "serial"), ("2d-db-4", "load", "serial"), ("eye-2", "none", "serial"),
])  # fmt: skip
def test_unreachable_target_falls_to_min_scale_and_an_easy_one_returns_to_full_size(
    name, mode, compositing, model, ctx
):
    from parrender.parallel.engine import Engine

    config = dfr_config(name, UNREACHABLE_FPS, mode, compositing=compositing)
    low = config.balance.min_scale
    with Engine(config, model, size=SIZE) as engine:
        assert engine.layout.output_size == SIZE  # laid out for the full size: every scale fits
        falling = run_frames(engine, model, ctx, FRAMES)
        scales = [s for s, _ in falling]
        assert scales[0] == 1.0 and all(b <= a for a, b in itertools.pairwise(scales))
        assert scales[-3:] == [low] * 3  # at the floor, and held there
        assert engine.plan.output_size == scaled_size(config, SIZE, low)
        if engine.equalizer is not None:  # the balanced shares follow the render size
            engine.plan.with_shares(engine.equalizer.shares)
        engine.dfr.target_fps = EASY_FPS
        rising = run_frames(engine, model, ctx, 4)
        assert rising[-1] == (1.0, SIZE) and rising[-2] == (1.0, SIZE)
        assert engine.last_timings.upscale == 0.0  # the full size skips the upscale


def test_resolution_scale_is_the_first_and_largest_scale(model, ctx):
    from parrender.parallel.engine import Engine

    config = dfr_config("2d-2", EASY_FPS, resolution_scale=0.5)
    with Engine(config, model, size=SIZE) as engine:
        seen = run_frames(engine, model, ctx, 3)
    assert seen == [(0.5, (64, 48))] * 3  # an easy target never goes above the configured scale


def test_freeze_balance_holds_the_scale(model, ctx):
    from parrender.parallel.engine import Engine

    with Engine(dfr_config("db-2", UNREACHABLE_FPS), model, size=SIZE) as engine:
        engine.render(cameras(1)[0])
        engine.freeze_balance()
        held = engine.scale
        assert held < 1.0
        for camera in cameras(3):
            engine.render(camera)
            assert engine.last_timings.scale == held
        engine.freeze_balance(False)
        engine.render(cameras(1)[0])
        assert engine.scale < held


def test_bench_json_records_each_frames_scale_and_bad_targets_exit_2(tmp_path):
    env = {**os.environ, "PARRENDER_CACHE_DIR": str(tmp_path)}
    bad = tmp_path / "bad.toml"
    bad.write_text('[compound]\nmode = "2d"\nworkers = 2\n[balance]\ntarget_fps = 0\n')
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "parrender.cli",
            "bench",
            "synth:sphere:2000",
            "-c",
            str(bad),
            "--frames",
            "2",
            "--size",
            "96x64",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert proc.returncode == 2
    assert "balance.target_fps" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr

    good = tmp_path / "dfr.toml"
    good.write_text(
        f'[compound]\nmode = "2d"\nworkers = 2\n[balance]\ntarget_fps = {UNREACHABLE_FPS:g}\nmin_scale = 0.5\n'
    )
    out = tmp_path / "bench.json"
    proc = subprocess.run([sys.executable, "-m", "parrender.cli", "bench", "synth:sphere:2000", "-c", str(good),
                           "--frames", "6", "--warmup", "0", "--size", "96x64", "--json", str(out)],
                          capture_output=True, text=True, timeout=300, env=env)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    assert doc["schema_version"] >= 3
    assert (
        doc["config"]["balance"]["target_fps"] == UNREACHABLE_FPS
        and doc["config"]["balance"]["min_scale"] == 0.5
    )
    frames = doc["frames"]
    assert frames[0]["scale"] == 1.0 and frames[0]["render_size"] == [96, 64]
    assert frames[-1]["scale"] == 0.5 and frames[-1]["render_size"] == [48, 32]
    assert doc["summary"]["scale_median"] < 1.0
