"""IceT's matrix under real MPI: one ``mpiexec -n N`` launch per rank count (launches are slow) runs
``mpi_composite_matrix.py``, every strategy x {db, 2d, 2d over db} x {float32, unorm16} plus the GL case.

Oversubscribed on this machine (N may exceed the cores; Open MPI's launcher is told so:
``mpi_launcher.launcher_env``): correctness only. Skipped, with the reason, where mpi4py or mpiexec
is missing (``pip install 'parrender[mpi]'``).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from mpi_launcher import launcher_env

HERE = Path(__file__).resolve().parent
SCRIPT = HERE / "mpi_composite_matrix.py"
TIMEOUT_S = 240


def mpiexec_or_skip() -> str:
    """The ``mpiexec`` next to this Python (the mpich wheel's) or on PATH; skips without it or mpi4py."""
    import importlib.util

    if importlib.util.find_spec("mpi4py") is None:
        pytest.skip("mpi4py is not installed (pip install 'parrender[mpi]')")
    found = Path(sys.executable).parent / "mpiexec"
    path = str(found) if found.exists() else shutil.which("mpiexec")
    if path is None:
        pytest.skip("no mpiexec (pip install 'parrender[mpi]' brings mpich's)")
    return path


def run_matrix(ranks: int, *args: str) -> dict:
    """Launch the matrix on ``ranks`` ranks; rank 0's JSON summary (the whole group is killed on a timeout)."""
    mpiexec = mpiexec_or_skip()
    env = launcher_env(dict(os.environ, LP_NUM_THREADS="1", PYTHONUNBUFFERED="1"))
    proc = subprocess.Popen(
        [mpiexec, "-n", str(ranks), sys.executable, str(SCRIPT), *args],
        cwd=HERE.parent,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"mpiexec -n {ranks} did not finish in {TIMEOUT_S} s: {err[-2000:]}")
    lines = [line for line in out.splitlines() if line.startswith("{")]
    assert lines, f"no summary from mpiexec -n {ranks} (exit {proc.returncode}): {err[-3000:]}"
    summary = json.loads(lines[-1])
    summary["returncode"] = proc.returncode
    return summary


@pytest.mark.parametrize("ranks", [2, 3, 4, 5])
def test_icet_matrix_under_mpiexec(ranks):
    summary = run_matrix(ranks, "--gl")
    assert summary["ranks"] == ranks
    assert not summary["failed"], summary["failed"]
    assert summary["returncode"] == 0
    expected_synthetic = 3 * 3 * 2 + 4
    assert len([p for p in summary["passed"] if not p.startswith("gl/")]) == expected_synthetic
    if not summary["skipped"]:
        assert len([p for p in summary["passed"] if p.startswith("gl/")]) == 3 * 2
