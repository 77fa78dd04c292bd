"""Command-line behaviour that no subcommand's own tests cover."""

from __future__ import annotations

import os
import subprocess
import sys


def test_closed_stdout_pipe_is_quiet():
    # `parrender info | head -1`: the reader leaves early; no traceback, exit 141 like other tools
    read_end, write_end = os.pipe()
    os.close(read_end)
    proc = subprocess.run(
        [sys.executable, "-m", "parrender.cli", "info", "synth:sphere:500", "--no-cache"],
        stdout=write_end,
        stderr=subprocess.PIPE,
        text=True,
        timeout=120,
    )
    os.close(write_end)
    assert "Traceback" not in proc.stderr, proc.stderr
    assert proc.returncode == 141


def test_info_reports_whether_the_surface_is_closed():
    import json

    def surface(model):
        proc = subprocess.run(
            [sys.executable, "-m", "parrender.cli", "info", model, "--no-cache", "--json"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout)["surface"]

    assert surface("synth:sphere:500") == "closed"
    assert surface("synth:terrain:500") == "open"


def _cli(*args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "parrender.cli", *args], capture_output=True, text=True, timeout=120, **kw
    )


def test_non_finite_view_is_a_plain_one_line_error():
    proc = _cli("render", "synth:sphere:500", "-o", os.devnull, "--view", "nan,0,1")
    assert proc.returncode == 2
    assert "expected finite numbers, got 'nan,0,1'" in proc.stderr and "np.float64" not in proc.stderr


def test_cache_warnings_are_one_line(tmp_path):
    from pathlib import Path

    from parrender.mesh import ply, synth

    model = tmp_path / "m.ply"
    mesh = synth.sphere(500)
    ply.write_ply(model, mesh.positions, mesh.triangles)
    env = dict(os.environ, PARRENDER_CACHE_DIR=str(tmp_path / "cache"))
    assert _cli("info", str(model), env=env).returncode == 0
    (cache,) = Path(tmp_path / "cache").rglob("*.prcache")
    data = cache.read_bytes()
    cache.write_bytes(data[:-10])  # truncated: rebuilt with a warning
    proc = _cli("info", str(model), env=env)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("parrender: warning: rebuilding"), proc.stderr
    assert "cli.py" not in proc.stderr


def test_unwritable_outputs_fail_before_the_run(tmp_path):
    missing = tmp_path / "no" / "such" / "run.json"
    for args, flag in (
        (["bench", "synth:sphere:500", "--frames", "1", "--json", str(missing)], "--json"),
        (["bench", "synth:sphere:500", "--frames", "1", "--csv", str(tmp_path)], "--csv"),
        (["render", "synth:sphere:500", "-o", str(missing)], "-o"),
        (["trade", "synth:sphere:500", "-c", "single", "--json", str(missing)], "--json"),
    ):
        proc = _cli(*args)
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.startswith(f"parrender: error: {flag} "), proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1 and "wrote" not in proc.stdout
    (tmp_path / "file").write_text("")
    proc = _cli("compare", "synth:sphere:500", "-c", "single", "--frames", "1", "-o", str(tmp_path / "file"))
    assert proc.returncode == 2 and "exists and is not a folder" in proc.stderr, proc.stderr
