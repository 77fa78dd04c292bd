"""Inputs are bounded: camera paths (size, steps, frame counts), non-regular files as models and
camera paths (refused in one line, never a hang), and ``[balance] usage`` weights."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from parrender.config import MAX_USAGE_WEIGHT, ConfigError, load_config
from parrender.render.camera import (
    MAX_CAMERA_PATH_BYTES,
    MAX_CAMERA_PATH_STEPS,
    MAX_CAMERA_STEP_FRAMES,
    CameraPathError,
    load_camera_path,
)

REPO = Path(__file__).resolve().parents[1]
MODEL = "synth:asteroid:2000"


def cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "parrender.cli", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,  # a hang fails the test instead of blocking the suite
        env={k: v for k, v in os.environ.items() if k != "PARRENDER_DEBUG"},
    )


def assert_one_line(result: subprocess.CompletedProcess, *words: str) -> None:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("parrender: error: "), result.stderr
    for word in words:
        assert word in lines[0], lines[0]


# -- camera paths --------------------------------------------------------------------------------
@pytest.mark.parametrize("count", ["9223372036854775808", "1e30", str(MAX_CAMERA_STEP_FRAMES + 1)])
def test_a_huge_frame_count_is_one_line_naming_the_limit(tmp_path, count):
    path = tmp_path / "big.path"
    path.write_text(f"0 0 0\n1 0 0 -3 0 0 0\n{count} 0 0 -3 0 0 0\n")
    with pytest.raises(CameraPathError, match=rf"big\.path:3: .*up to {MAX_CAMERA_STEP_FRAMES}"):
        load_camera_path(path)


def test_the_largest_frame_counts_load_and_their_total_fits(tmp_path):
    path = tmp_path / "ok.path"
    path.write_text("0 0 0\n" + f"{MAX_CAMERA_STEP_FRAMES} 0 0 -3 0 0 0\n" * 3)
    loaded = load_camera_path(path)
    assert loaded.frames.tolist() == [MAX_CAMERA_STEP_FRAMES * k for k in (1, 2, 3)]


def test_a_camera_path_beyond_the_size_cap_is_refused_before_parsing(tmp_path):
    path = tmp_path / "long.path"
    path.write_text("0 0 0\n1 0 0 -3 0 0 0\n" + "#" * MAX_CAMERA_PATH_BYTES)
    with pytest.raises(CameraPathError, match=rf"larger than {MAX_CAMERA_PATH_BYTES} bytes"):
        load_camera_path(path)


def test_a_camera_path_beyond_the_step_cap_is_refused_with_the_limit(tmp_path):
    path = tmp_path / "many.path"
    path.write_text("0 0 0\n" + "1 0 0 0 0 0 0\n" * (MAX_CAMERA_PATH_STEPS + 1))
    assert path.stat().st_size <= MAX_CAMERA_PATH_BYTES  # the step cap, not the size cap, refuses it
    with pytest.raises(CameraPathError, match=f"more than {MAX_CAMERA_PATH_STEPS} camera steps"):
        load_camera_path(path)
    path.write_text("0 0 0\n" + "1 0 0 0 0 0 0\n" * MAX_CAMERA_PATH_STEPS)
    assert len(load_camera_path(path).frames) == MAX_CAMERA_PATH_STEPS


def test_a_fifo_or_device_as_camera_path_is_refused_without_waiting(tmp_path):
    fifo = tmp_path / "path.fifo"
    os.mkfifo(fifo)
    for path in (fifo, Path(os.devnull)):
        with pytest.raises(CameraPathError, match="not a regular file"):
            load_camera_path(path)


def test_the_command_line_refuses_a_fifo_camera_path_and_a_huge_count_in_one_line(tmp_path):
    fifo = tmp_path / "cam.fifo"
    os.mkfifo(fifo)
    out = tmp_path / "out.png"
    result = cli("render", MODEL, "--camera-path", str(fifo), "-o", str(out), "--size", "32x24")
    assert_one_line(result, "cam.fifo", "not a regular file")
    big = tmp_path / "big.path"
    big.write_text("0 0 0\n9223372036854775808 0 0 -3 0 0 0\n")
    result = cli("render", MODEL, "--camera-path", str(big), "-o", str(out), "--size", "32x24")
    assert_one_line(result, "big.path:2", "frame count")
    assert not out.exists()


# -- models --------------------------------------------------------------------------------------
def test_a_fifo_or_device_as_model_is_refused_in_one_line_without_waiting(tmp_path):
    fifo = tmp_path / "model.ply"
    os.mkfifo(fifo)
    for model in (str(fifo), os.devnull):
        result = cli("info", model, timeout=30)
        assert_one_line(result, model, "not a regular file")


# -- [balance] usage ------------------------------------------------------------------------------
def usage_config(tmp_path, usage: str) -> Path:
    path = tmp_path / "usage.toml"
    path.write_text(
        f'name = "usage"\n[balance]\nmode = "load"\nusage = {usage}\n[compound]\nmode = "db"\nworkers = 2\n'
    )
    return path


@pytest.mark.parametrize("usage", ["[1e308, 1e308]", "[1.0, 1e7]", f"[{MAX_USAGE_WEIGHT * 2}, 1]"])
def test_usage_weights_beyond_the_bound_are_refused_naming_it(tmp_path, usage):
    with pytest.raises(
        ConfigError, match=r"usage\.toml: balance\.usage: values must be in \[0\.0, 1000000\.0\]"
    ):
        load_config(usage_config(tmp_path, usage))


def test_usage_weights_within_the_bound_load(tmp_path):
    config = load_config(usage_config(tmp_path, f"[{MAX_USAGE_WEIGHT}, 1e-3]"))
    assert config.balance.usage == (MAX_USAGE_WEIGHT, 1e-3)


def test_balance_settings_themselves_refuse_an_unbounded_weight():
    import dataclasses

    from parrender.config import BalanceSettings

    with pytest.raises(ConfigError, match="balance.usage"):
        dataclasses.replace(BalanceSettings(), usage=(1e308, 1e308))
