"""``scripts/model_cluster.py``'s model agrees with the schedules it reads (no timing: costs are given)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from parrender.cluster.compositing import STRATEGIES

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "model_cluster.py"


@pytest.fixture(scope="module")
def model():
    spec = importlib.util.spec_from_file_location("model_cluster", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["model_cluster"] = module  # its dataclasses look their module up while being defined
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop("model_cluster", None)


def test_dense_bytes_equal_the_schedule_traffic(model):
    free = model.PixelCosts(0.0, 0.0, 0.0)
    size = (640, 400)
    for name in STRATEGIES:
        for n in (2, 4, 8, 16):
            p = model.predict(name, n, size, 1e9, 0.0, 8, 1.0, free, exponent=0.0)
            sent, recv, _ = STRATEGIES[name].schedule(n, size[0] * size[1]).traffic(size[0] * size[1] * 8)
            assert p.bytes_per_rank == pytest.approx(float((sent + recv).max()))


def test_latency_counts_messages_and_bandwidth_counts_bytes(model):
    free = model.PixelCosts(0.0, 0.0, 0.0)
    size = (256, 256)
    direct = model.predict("direct-send", 64, size, np.inf, 1e-3, 8, 1.0, free, exponent=0.0)
    assert direct.rounds == pytest.approx(63e-3)
    swap = model.predict("binary-swap", 64, size, np.inf, 1e-3, 8, 1.0, free, exponent=0.0)
    assert swap.rounds == pytest.approx(6e-3)
    slow = model.predict("binary-swap", 2, size, 1e6, 0.0, 8, 1.0, free, exponent=0.0)
    assert slow.rounds == pytest.approx(256 * 256 / 2 * 8 / 1e6)


def test_sparse_footprints_shrink_with_the_share(model):
    assert model.footprint(1, 8, 1.0) == pytest.approx(0.25)
    assert model.footprint(8, 8, 0.2) == pytest.approx(0.2)
    assert model.footprint(1, 8, 0.5, exponent=0.0) == 0.5
