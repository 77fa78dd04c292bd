"""The load equalizer between ranks under ``mpiexec`` (``cluster.balance``): a flat ``db`` or ``2d``
root of one task per rank (2 and 4 ranks), with the model off to one side so that an even split
gives some ranks most of the work.

One launch per config runs it unbalanced and balanced, interleaved, twice
(``tests/cluster_balance_driver.py``). Every frame of both must equal the single-context reference
under IceT's rule; the balanced runs must move the split toward the loaded rank, and their median
per-rank render-time imbalance (max / mean) must be below the unbalanced runs' over 2 ranks. That
comparison is the only timing check: 2 ranks share 2 cores with whatever else runs here, and 4
ranks time mostly their waits for a core, so over 4 ranks only the split's direction is checked.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import test_cluster_mpi
from mpi_launcher import program_lines
from test_cluster_mpi import CONFIGS, mpiexec

pytestmark = test_cluster_mpi.pytestmark  # skipped without mpi4py or mpiexec, as those launches are

DRIVER = Path(__file__).resolve().parent / "cluster_balance_driver.py"
MODEL = "synth:asteroid"  # 32 kd-tree leaves: enough for a DB split to move in small steps
SIZE = (320, 180)
FRAMES, WARMUP, ROUNDS = 10, 3, 2
SIDE_PATH = "0 0 0\n0   -0.8 0 -0.5   0 0 0\n100 -0.8 0 -0.5   0 0 0\n"
"""A held camera close to the model's +x end (the model off to the left): its -x half is culled,
and most of the covered pixels lie in the left half of the screen."""


def twod_2(tmp_path) -> Path:
    path = tmp_path / "gen-2d-2.toml"
    path.write_text("name = 'gen-2d-2'\n[compound]\nmode = '2d'\nchildren = [{ node = 0 }, { node = 1 }]\n")
    return path


@pytest.mark.parametrize(
    "which, ranks", [("cluster-db-2", 2), ("gen-2d-2", 2), ("cluster-db-4", 4), ("cluster-2d-4", 4)]
)
def test_balancing_between_ranks_evens_their_render_times_and_keeps_every_frame_exact(
    which, ranks, tmp_path, ctx
):
    from parrender.config import load_config
    from parrender.decomp.compound import compile_plan
    from parrender.measure.quality import image_error
    from parrender.mesh.model import load_model
    from parrender.parallel.engine import render_reference
    from parrender.render.renderer import RenderSettings

    config_path = CONFIGS / f"{which}.toml" if which.startswith("cluster-") else twod_2(tmp_path)
    camera_path = tmp_path / "side.path"
    camera_path.write_text(SIDE_PATH)
    out = tmp_path / "frames"
    out.mkdir()
    cache = tmp_path / "cache"
    result = mpiexec(
        ranks,
        str(DRIVER),
        str(out),
        MODEL,
        str(cache),
        f"{SIZE[0]}x{SIZE[1]}",
        str(FRAMES),
        str(WARMUP),
        str(ROUNDS),
        str(config_path),
        str(camera_path),
        timeout=400,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    runs = json.loads((out / "runs.json").read_text())
    assert [r["mode"] for r in runs] == ["none", "load"] * ROUNDS

    config = load_config(config_path)
    plan = compile_plan(config, SIZE)
    planned = [[list(s.viewport), list(s.db_range)] for s in plan.shares]
    # the split moved (during the warm-up already) and is what each balanced frame recorded
    for run in runs:
        shares = [f["shares"] for f in run["frames"]]
        if run["mode"] == "none":
            assert shares == [None] * FRAMES
        else:
            assert all(s is not None for s in shares) and any(s != planned for s in shares), shares
            split = [s[0][1][1] if config.compound.mode == "db" else s[0][0][2] for s in shares]
            even = planned[0][1][1] if config.compound.mode == "db" else planned[0][0][2]
            # DB: the first task's range (in the culled half) grows; 2D: the first (loaded) tile narrows
            assert (np.median(split) > even) if config.compound.mode == "db" else (np.median(split) < even), (
                split
            )

    def imbalance(mode):
        ratios = [
            max(f["render_s"]) / np.mean(f["render_s"])
            for r in runs
            if r["mode"] == mode
            for f in r["frames"]
        ]
        return float(np.median(ratios))

    unbalanced, balanced = imbalance("none"), imbalance("load")
    assert unbalanced > 1.2, f"the camera does not unbalance the even split: {unbalanced:.2f}"
    if ranks == 2:  # 4 ranks on 2 shared cores: each rank's time is mostly its wait for a core
        assert balanced < unbalanced, f"balanced {balanced:.2f} vs unbalanced {unbalanced:.2f}"

    cameras = pickle.loads((out / "cameras.pkl").read_bytes())
    model = load_model(MODEL, cache_dir=cache)
    settings = config.render.apply(RenderSettings())
    failures = []
    for index, camera in enumerate(cameras):
        reference = render_reference(plan, model.tree, camera, settings, config.eye_base, ctx=ctx)
        for run in runs:
            tag = f"{run['mode']}-{run['round']}-{index}"
            image = np.load(out / f"{tag}.npy").view(np.uint8).reshape(SIZE[1], SIZE[0], 4)
            error = image_error(image, reference)
            if not error.passes_icet_rule:
                failures.append(f"{tag}: max diff {error.max_diff}, {error.off_fraction:.2%} off")
    assert not failures, "; ".join(failures)


def test_a_balance_the_ranks_do_not_run_is_one_line_on_rank_0_saying_what_they_do(tmp_path):
    from test_cluster_mpi import bench_args

    path = tmp_path / "nested.toml"
    path.write_text(
        "name = 'nested'\n[balance]\nmode = 'load'\n[compound]\nmode = 'db'\n"
        "children = [{ node = 0 }, { node = 1, mode = 'db', workers = 2 }]\n"
    )
    result = mpiexec(2, *bench_args(path), timeout=120)
    assert result.returncode == 2, result.stderr
    lines = [line for line in program_lines(result.stderr) if line.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("parrender: error: ") and "compound.children[1]: a nested compound" in lines[0]
    assert "one task on its own rank" in lines[0], lines[0]
