"""Run by ``tests/test_cluster_mpi.py`` under ``mpiexec``: frames of cluster configs, saved by rank 0.

``python tests/cluster_driver.py OUT MODEL CACHE_DIR WxH FRAMES STRATEGIES DEPTHS CONFIG...`` runs
every config with every strategy (comma-separated) and depth transfer (comma-separated) for FRAMES
frames of the default spin through the real cluster path (``cluster.launch.started`` and
``cluster.rank.RankLoop``), and rank 0 writes each composited frame as
``OUT/<config>-<depth>-<strategy>-<frame>.npy`` and the cameras as ``OUT/cameras.pkl``; the test
compares them with the single-context reference.
"""

from __future__ import annotations

import dataclasses
import pickle
import sys
from pathlib import Path

import numpy as np


def main(argv: list[str]) -> int:
    from parrender.cluster.compositing.registry import STRATEGIES
    from parrender.cluster.launch import started, strategy_options
    from parrender.cluster.rank import RankLoop
    from parrender.config import load_config
    from parrender.mesh.model import load_model
    from parrender.render.camera import spin_camera
    from parrender.render.renderer import RenderSettings

    out, spec, cache_dir, size, frames, strategies, depths, *paths = argv
    out = Path(out)
    width, height = (int(v) for v in size.split("x"))
    frames = int(frames)
    loaded = {}

    def load():
        if "model" not in loaded:
            loaded["model"] = load_model(spec, cache_dir=cache_dir)
        return loaded["model"], 0.0

    cameras = [spin_camera(30 + 25 * i, elevation=10.0 + 15.0 * i) for i in range(frames)]
    for path in paths:
        base = load_config(path)
        for depth in depths.split(","):
            config = dataclasses.replace(base, engine=dataclasses.replace(base.engine, depth_transfer=depth))
            settings = config.render.apply(RenderSettings())
            with started(config, (width, height), settings, load) as setup:
                for name in strategies.split(","):
                    strategy = STRATEGIES[name]
                    loop = RankLoop(
                        setup.comm, setup.renderer, strategy, strategy_options(strategy, config), 30.0, 120.0
                    )
                    if setup.comm.rank != 0:
                        loop.follow()
                        continue

                    def save(index, image, tag=f"{base.name}-{depth}-{name}"):
                        np.save(out / f"{tag}-{index}.npy", image)

                    run = loop.drive(frames, 0, lambda i: cameras[i], on_image=save)
                    assert run.complete
    if loaded and _rank() == 0:
        with open(out / "cameras.pkl", "wb") as f:
            pickle.dump(cameras, f)
    return 0


def _rank() -> int:
    from parrender.cluster.launch import launched_rank

    launched = launched_rank()
    return 0 if launched is None else launched[0]


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
