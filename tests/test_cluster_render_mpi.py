"""``parrender render`` on a cluster config under ``mpiexec``: the ranks render their parts, composite
between them, and rank 0 writes the PNG. Skipped with the reason where mpi4py or mpiexec is missing."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("mpi4py", reason="mpi4py is not installed (pip install 'parrender[mpi]')")

from mpi_launcher import program_lines
from test_cluster_mpi import CONFIGS, MODEL, MPIEXEC, REPO, env, mpiexec

pytestmark = pytest.mark.skipif(
    MPIEXEC is None, reason="no mpiexec (pip install 'parrender[mpi]' ships mpich's)"
)
SIZE = "200x120"


def render_args(*extra: str) -> tuple[str, ...]:
    return ("-m", "parrender.cli", "render", MODEL, "--size", SIZE, *extra)


def read_png(path):
    from PIL import Image

    return np.asarray(Image.open(path))


@pytest.mark.parametrize("config", ["cluster-db-2", "cluster-2d-db-4"])
def test_render_across_ranks_equals_one_context(config, tmp_path):
    ranks = 2 if config.endswith("-2") else 4
    cache = {"PARRENDER_CACHE_DIR": str(tmp_path / "cache")}
    single = subprocess.run(
        [sys.executable, *render_args("-o", str(tmp_path / "one.png"))],
        cwd=REPO,
        env={**env(), **cache},
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert single.returncode == 0, single.stderr
    result = mpiexec(
        ranks,
        *render_args(
            "-c", str(CONFIGS / f"{config}.toml"), "-o", str(tmp_path / "ranks.png"), "--frame", "5"
        ),
        extra_env=cache,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert f"{ranks} ranks" in result.stdout and result.stdout.count("wrote ") == 1, result.stdout
    rotated = subprocess.run(
        [sys.executable, *render_args("-o", str(tmp_path / "one-turned.png"), "--frame", "5")],
        cwd=REPO,
        env={**env(), **cache},
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert rotated.returncode == 0, rotated.stderr
    across, alone = read_png(tmp_path / "ranks.png"), read_png(tmp_path / "one-turned.png")
    assert across.shape == alone.shape == (120, 200, 4)
    assert (across == alone).all()  # float32 depth between ranks, ties to the lower rank: the serial rule
    assert (across != read_png(tmp_path / "one.png")).any()  # the camera reached the ranks


@pytest.mark.parametrize(
    "extra, message",
    [
        (
            ("-c", "cluster-db-2", "--demo-colors"),
            "--demo-colors does not apply to cluster config 'cluster-db-2'",
        ),
        (("-c", "db-2"), "places no part on a node"),
    ],
)
def test_bad_render_requests_are_one_line_on_rank_0_only(extra, message, tmp_path):
    result = mpiexec(
        2,
        *render_args(*extra, "-o", str(tmp_path / "x.png")),
        timeout=120,
        extra_env={"PARRENDER_CACHE_DIR": str(tmp_path / "cache")},
    )
    assert result.returncode == 2, result.stderr
    lines = [line for line in program_lines(result.stderr) if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("parrender: error: ") and message in lines[0], (
        result.stderr
    )
    assert not (tmp_path / "x.png").exists()
