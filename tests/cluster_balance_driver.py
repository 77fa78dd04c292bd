"""Run by ``tests/test_cluster_balance_mpi.py`` under ``mpiexec``: one cluster config, unbalanced and
balanced, along a camera path; rank 0 saves every frame, the ranks' render times and the shares.

``python tests/cluster_balance_driver.py OUT MODEL CACHE_DIR WxH FRAMES WARMUP ROUNDS CONFIG PATH`` runs
CONFIG through the real cluster path (``cluster.launch.started``, ``cluster.rank.RankLoop`` with
rank 0's ``cluster.balance.RankBalancer``) with ``balance.mode`` ``none`` then ``load``, ROUNDS
times interleaved, for WARMUP + FRAMES frames of the camera path PATH each. Rank 0 writes each
measured frame as ``OUT/<mode>-<round>-<frame>.npy``, the runs' figures as ``OUT/runs.json``
(per run: mode, per frame the ranks' render seconds and the shares) and the cameras as
``OUT/cameras.pkl``.
"""

from __future__ import annotations

import json
import pickle
import sys
from pathlib import Path

import numpy as np


def main(argv: list[str]) -> int:
    from parrender.cluster.balance import balancer_for
    from parrender.cluster.launch import started
    from parrender.cluster.rank import RankLoop
    from parrender.commands.cameras import camera_sequence
    from parrender.config import load_config
    from parrender.mesh.model import load_model
    from parrender.render.renderer import RenderSettings

    out, spec, cache_dir, size, frames, warmup, rounds, config_path, camera_path = argv
    out = Path(out)
    width, height = (int(v) for v in size.split("x"))
    frames, warmup, rounds = int(frames), int(warmup), int(rounds)
    loaded = {}

    def load():
        if "model" not in loaded:
            loaded["model"] = load_model(spec, cache_dir=cache_dir)
        return loaded["model"], 0.0

    camera_at, _ = camera_sequence(camera_path)
    base = load_config(config_path)
    runs = []
    for round_ in range(rounds):
        for mode in ("none", "load"):
            config = base.with_balance_mode(mode)
            settings = config.render.apply(RenderSettings())
            with started(config, (width, height), settings, load) as setup:
                loop = RankLoop(
                    setup.comm,
                    setup.renderer,
                    setup.strategy,
                    setup.options,
                    30.0,
                    120.0,
                    balancer=balancer_for(config, setup),
                )
                if setup.comm.rank != 0:
                    loop.follow()
                    continue

                def save(index, image, tag=f"{mode}-{round_}"):
                    np.save(out / f"{tag}-{index}.npy", image)

                run = loop.drive(frames, warmup, camera_at, on_image=save)
                assert run.complete
                runs.append(
                    {
                        "mode": mode,
                        "round": round_,
                        "frames": [
                            {
                                "render_s": [r.render_s for r in f.ranks],
                                "shares": None
                                if f.shares is None
                                else [[list(s.viewport), list(s.db_range)] for s in f.shares],
                            }
                            for f in run.frames
                        ],
                    }
                )
    if runs:
        (out / "runs.json").write_text(json.dumps(runs))
        with open(out / "cameras.pkl", "wb") as f:
            pickle.dump([camera_at(i) for i in range(frames)], f)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
