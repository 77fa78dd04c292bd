"""Command-line behaviour that no subcommand's own tests cover."""

from __future__ import annotations

import os
import subprocess
import sys


def test_closed_stdout_pipe_is_quiet():
    # `parrender info | head -1`: the reader leaves early; no traceback, exit 141 like other tools
    read_end, write_end = os.pipe()
    os.close(read_end)
    proc = subprocess.run([sys.executable, "-m", "parrender.cli", "info", "synth:sphere:500", "--no-cache"],
                          stdout=write_end, stderr=subprocess.PIPE, text=True, timeout=120)
    os.close(write_end)
    assert "Traceback" not in proc.stderr, proc.stderr
    assert proc.returncode == 141


def test_info_reports_whether_the_surface_is_closed():
    import json

    def surface(model):
        proc = subprocess.run([sys.executable, "-m", "parrender.cli", "info", model, "--no-cache", "--json"],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout)["surface"]

    assert surface("synth:sphere:500") == "closed"
    assert surface("synth:terrain:500") == "open"
