"""SIGTERM to ``mpiexec`` or to any rank (what ``timeout`` and batch schedulers send) ends every rank
with status 143 after rank 0 has written what was measured: real processes under MPICH's hydra.

Skipped with the reason where mpi4py or mpiexec is missing, and under Open MPI, whose launcher
SIGKILLs the ranks shortly after forwarding SIGTERM (docs/reliability-limits.md says what it does).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip("mpi4py", reason="mpi4py is not installed (pip install 'parrender[mpi]')")
from mpi_launcher import is_open_mpi, mpi_leftovers
from test_cluster_mpi import MPIEXEC, REPO, assert_nothing_left, bench_args, cluster_config, env

pytestmark = [
    pytest.mark.skipif(MPIEXEC is None, reason="no mpiexec (pip install 'parrender[mpi]' ships mpich's)"),
    pytest.mark.skipif(
        MPIEXEC is not None and is_open_mpi(),
        reason="Open MPI's mpiexec SIGKILLs the ranks soon after SIGTERM (see docs/reliability-limits.md)",
    ),
]


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("signal-cache")


def rank_pids(stderr: str) -> dict[int, int]:
    """Rank -> pid from rank 0's ``parrender: cluster: rank 0 = pid ...`` line."""
    for line in stderr.splitlines():
        if line.startswith("parrender: cluster: rank 0 = pid "):
            return {int(r): int(p) for r, p in re.findall(r"rank (\d+) = pid (\d+)", line)}
    return {}


@pytest.mark.parametrize("target", ["mpiexec", "rank 0", "rank 1"])
def test_sigterm_ends_every_rank_with_143_after_rank_0_wrote_its_results(target, tmp_path, cache_dir):
    mark = f"{os.getpid()}-sigterm-{target.replace(' ', '')}"
    config = cluster_config(tmp_path, 30.0)
    log = tmp_path / "stderr.txt"
    written = tmp_path / "run.json"
    segments = mpi_leftovers()
    with open(log, "w") as err:
        proc = subprocess.Popen(
            [MPIEXEC, "-n", "2", sys.executable, *bench_args(config, 100000, "--json", str(written))],
            cwd=REPO,
            env={**env(), "PARRENDER_TEST_MARK": mark, "PARRENDER_CACHE_DIR": str(cache_dir)},
            stdout=subprocess.DEVNULL,
            stderr=err,
            text=True,
            start_new_session=True,
        )
    try:
        deadline = time.monotonic() + 120
        while not rank_pids(log.read_text()) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        pids = rank_pids(log.read_text())
        assert proc.poll() is None and len(pids) == 2, log.read_text()[-2000:]
        time.sleep(10.0)  # past the warm-up frame, as a rule (the first composite compiles its kernels)
        os.kill(proc.pid if target == "mpiexec" else pids[int(target[-1])], signal.SIGTERM)
        proc.wait(timeout=90)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    stderr = log.read_text()
    assert proc.returncode == 143, stderr[-3000:]
    assert "parrender: terminated" in stderr and "Traceback" not in stderr, stderr[-3000:]
    doc = json.loads(written.read_text())
    assert doc["complete"] is False and doc["interrupted"] is True
    assert doc["frames_measured"] == len(doc["frames"])  # what was measured, however little on a busy machine
    assert all(len(frame["ranks"]) == 2 for frame in doc["frames"])
    assert_nothing_left(mark, segments_before=segments)  # every rank and worker ended
