"""EGL device listing, ``--require-gpu`` and device selection that no inherited environment can move.

No GPU is needed: on Mesa's llvmpipe the listing holds one software device, ``--require-gpu``
must refuse it, and ``GLCONTEXT_DEVICE_INDEX=5`` (a device that does not exist here) shows
whether an explicit device index is honoured or silently replaced.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from parrender.render.context import (
    DEVICE_INDEX_ENV,
    REQUIRE_GPU_ENV,
    ContextError,
    SoftwareRendererError,
    check_gpu,
    context_info,
    create_context,
)

ROOT = Path(__file__).resolve().parents[1]
LLVMPIPE = "llvmpipe (LLVM 15.0.6, 256 bits)"


def _env(**changes) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in (REQUIRE_GPU_ENV, DEVICE_INDEX_ENV)}
    env.update(changes)
    return env


def _cli(*args, env=None, cwd=None, timeout=180):
    return subprocess.run(
        [sys.executable, "-m", "parrender.cli", *args],
        capture_output=True,
        text=True,
        env=env or _env(),
        cwd=cwd,
        timeout=timeout,
    )


def _one_error_line(proc) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("parrender: error: "), proc.stderr
    return lines[0]


@pytest.fixture(scope="module")
def listing(egl):
    from parrender.render.devices import DeviceError, list_devices

    try:
        return list_devices()
    except DeviceError as exc:
        pytest.skip(f"no EGL device enumeration: {exc}")


@pytest.fixture(scope="module")
def device_count(listing):
    return len(listing.devices)


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch):
    # a developer's shell (or a GPU check script) may hold these; every test sets what it needs
    monkeypatch.delenv(REQUIRE_GPU_ENV, raising=False)
    monkeypatch.delenv(DEVICE_INDEX_ENV, raising=False)


# -- listing ---------------------------------------------------------------------------------------
def test_listing_has_a_device_with_gl_strings(listing, software):
    assert listing.devices and [d.index for d in listing.devices] == list(range(len(listing.devices)))
    usable = [d for d in listing.devices if d.usable]
    assert usable, [d.gl_error for d in listing.devices]
    for device in usable:
        assert device.gl["renderer"] and device.gl["version"] and device.gl["vendor"]
        assert device.software == device.gl["software"] or "EGL_MESA_device_software" in device.extensions
    if software:  # llvmpipe here: the device that made the test context is marked software
        assert listing.devices[0].software and listing.devices[0].gl["software"]


def test_devices_json_parses(egl):
    proc = _cli("devices", "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["schema"] == "parrender-devices" and doc["devices"]
    first = doc["devices"][0]
    assert set(first) >= {
        "index",
        "extensions",
        "drm_device",
        "drm_render_node",
        "cuda_device",
        "gl",
        "software",
        "usable",
    }
    assert isinstance(first["extensions"], list) and first["gl"]["renderer"]


def test_devices_table(egl, ctx):
    proc = _cli("devices")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert "EGL device" in lines[0] and lines[1].split()[:2] == ["index", "type"]
    assert context_info(ctx)["renderer"] in proc.stdout
    assert "extensions" in proc.stdout


def test_devices_without_gl_makes_no_context(egl):
    from parrender.render.devices import list_devices

    listing = list_devices(probe=False)
    assert listing.devices and all(d.gl is None and d.gl_error is None for d in listing.devices)


def test_no_egl_is_one_line_exit_2(monkeypatch, capsys):
    from parrender import cli
    from parrender.render import devices

    def missing():
        raise devices.DeviceError("no EGL library (libEGL.so.1) could be loaded (test)")

    monkeypatch.setattr(devices, "_load_egl", missing)
    assert cli.main(["devices"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err == "parrender: error: no EGL library (libEGL.so.1) could be loaded (test)\n"


def test_failing_device_probe_is_reported_not_raised(device_count):
    from parrender.render.devices import _parse_probe, probe_gl

    index = device_count + 2  # no such device: its probe fails like a broken driver would
    gl, error = probe_gl([index])[index]
    assert gl is None and f"device {index}" in error and "\n" not in error
    gl, error = _parse_probe(-11, "", "Segmentation fault\n")
    assert gl is None and "signal 11" in error and "Segmentation fault" in error


# -- --require-gpu ---------------------------------------------------------------------------------
def test_check_gpu_names_the_renderer():
    check_gpu({"renderer": "NVIDIA H100 80GB HBM3/PCIe/SSE2", "software": False})
    with pytest.raises(SoftwareRendererError, match=r"llvmpipe \(LLVM 15\.0\.6, 256 bits\)") as info:
        check_gpu({"renderer": LLVMPIPE, "software": True}, " of worker 0")
    assert "\n" not in str(info.value) and "worker 0" in str(info.value)
    with pytest.raises(SoftwareRendererError):  # the string alone decides, whatever "software" says
        check_gpu({"renderer": "softpipe"})


def test_require_gpu_refuses_software_in_process(ctx, software, monkeypatch):
    if not software:
        pytest.skip("a GPU renders here")
    monkeypatch.setenv(REQUIRE_GPU_ENV, "1")
    with pytest.raises(SoftwareRendererError, match="llvmpipe"):
        create_context()
    monkeypatch.setenv(REQUIRE_GPU_ENV, "0")
    create_context().release()


def test_render_require_gpu_exits_2_naming_llvmpipe(ctx, software, tmp_path):
    if not software:
        pytest.skip("a GPU renders here")
    out = tmp_path / "x.png"
    proc = _cli(
        "render",
        "synth:sphere:2000",
        "-o",
        str(out),
        "--size",
        "64x48",
        "--require-gpu",
        cwd=tmp_path,
        env=_env(PARRENDER_CACHE_DIR=str(tmp_path)),
    )
    line = _one_error_line(proc)
    assert "llvmpipe" in line and "--require-gpu" in line
    assert not out.exists()


def test_bench_engine_require_gpu_exits_2_naming_llvmpipe(ctx, software, tmp_path):
    if not software:
        pytest.skip("a GPU renders here")
    proc = _cli(
        "bench",
        "synth:sphere:2000",
        "-c",
        "db-2",
        "--frames",
        "1",
        "--warmup",
        "0",
        "--size",
        "64x48",
        "--require-gpu",
        "--json",
        str(tmp_path / "b.json"),
        cwd=tmp_path,
        env=_env(PARRENDER_CACHE_DIR=str(tmp_path)),
    )
    line = _one_error_line(proc)
    assert "llvmpipe" in line and "worker" in line
    assert not (tmp_path / "b.json").exists()


def test_require_gpu_flag_on_every_rendering_command():
    from parrender.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for name in ("render", "bench", "compare", "trade"):
        assert "--require-gpu" in sub.choices[name].format_help(), name
    for name in ("info", "devices"):
        assert "--require-gpu" not in sub.choices[name].format_help(), name


# -- GLCONTEXT_DEVICE_INDEX --------------------------------------------------------------------------
def test_explicit_device_index_beats_the_environment(egl, device_count, monkeypatch):
    if device_count > 5:
        pytest.skip("EGL device 5 exists here: the override would not show")
    monkeypatch.setenv(DEVICE_INDEX_ENV, "5")
    # the variable is live: left to glcontext, it picks the missing device 5 ...
    with pytest.raises(ContextError, match=f"{DEVICE_INDEX_ENV}=5"):
        create_context()
    # ... but an explicit index wins, and the variable is back as it was afterwards
    created = create_context(device_index=0)
    try:
        assert created.version_code >= 430
    finally:
        created.release()
    assert os.environ[DEVICE_INDEX_ENV] == "5"


def test_missing_device_7_is_a_one_line_context_error(egl, device_count, monkeypatch):
    if device_count > 7:
        pytest.skip("EGL device 7 exists here")
    monkeypatch.setenv(DEVICE_INDEX_ENV, "0")  # must not rescue the bad index either
    with pytest.raises(ContextError) as info:
        create_context(device_index=7)
    msg = str(info.value)
    assert "device 7" in msg and "\n" not in msg and "choose an existing EGL device index" in msg
    assert os.environ[DEVICE_INDEX_ENV] == "0"


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    from parrender.mesh.model import load_model
    from parrender.mesh.tree import BuildParams

    return load_model(
        "synth:sphere:2000",
        BuildParams(max_leaf_triangles=500),
        cache_dir=tmp_path_factory.mktemp("devices-cache"),
    )


@pytest.mark.parametrize("device", [None, 0], ids=["no-device-key", "device-0"])
def test_engine_worker_device_comes_from_the_config_only(egl, device_count, small_model, monkeypatch, device):
    from parrender.config import parse_config
    from parrender.parallel.engine import Engine
    from parrender.render.camera import spin_camera

    if device_count > 5:
        pytest.skip("EGL device 5 exists here: the override would not show")
    child = {"range": [0.0, 1.0]} if device is None else {"range": [0.0, 1.0], "device": device}
    config = parse_config({"name": "dev", "compound": {"mode": "db", "children": [child]}})
    monkeypatch.setenv(DEVICE_INDEX_ENV, "5")  # inherited by the spawned worker
    with Engine(config, small_model, size=(64, 48)) as engine:
        image = engine.render(spin_camera(0))
        assert engine.worker_info[0]["egl_device"] == 0
    assert (image[..., :3].max(axis=2) > 0).mean() > 0.05


# -- scripts/gpu_check.sh ----------------------------------------------------------------------------
def test_gpu_check_script_parses():
    script = ROOT / "scripts" / "gpu_check.sh"
    subprocess.run(["bash", "-n", str(script)], check=True, timeout=30)
    assert os.access(script, os.X_OK)
