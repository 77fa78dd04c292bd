"""Synthetic rank images and their reference composite, shared by the in-process tests
(``test_cluster_compositing.py``) and the MPI matrix (``mpi_composite_matrix.py``): no GL, built
from the serial kernel's rule (``parallel/compositing/reference``)."""

from __future__ import annotations

import numpy as np

from parrender.cluster.compositing import RankImage, roi_of
from parrender.parallel.compositing.reference import composite_reference
from parrender.parallel.pixels import UNORM16_FAR

MODES = ("db", "2d", "2d-db")
"""IceT's matrix: sort-last ranges, screen tiles, tiles each split over two ranks."""


BG = 0xFF201008


def synthetic_ranks(n: int, h: int, w: int, mode: str, dtype, seed: int = 0) -> list[RankImage]:
    """Rank images built like rendered parts: random blobs with random depths (DB), tiles (2D), or
    tiles each split DB over two ranks (2D over DB); quantised depth ties are kept on purpose."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    images = []
    for r in range(n):
        color = rng.integers(0, 2**32, size=(h, w), dtype=np.uint32)
        depth = np.ones((h, w), np.float32)
        for _ in range(3):
            cx, cy = rng.uniform(0, w), rng.uniform(0, h)
            rad = rng.uniform(0.1, 0.4) * min(h, w)
            inside = (xx - cx) ** 2 + (yy - cy) ** 2 < rad**2
            z = (rng.uniform(0.2, 0.8) + 0.1 * (xx / w)).astype(np.float32)
            depth = np.where(inside & (z < depth), z, depth).astype(np.float32)
        if mode == "db":
            pass
        else:
            tiles = n if mode == "2d" else (n + 1) // 2
            tile = r if mode == "2d" else r // 2
            x0, x1 = (w * tile) // tiles, (w * (tile + 1)) // tiles
            band = (xx >= x0) & (xx < x1)
            if mode == "2d":
                depth = np.where(band, np.where(depth < 1, depth, np.float32(0.5)), np.float32(1.0))
            else:
                depth = np.where(band, depth, np.float32(1.0)).astype(np.float32)
        if dtype == np.uint16:
            q = np.minimum(np.floor(depth * 65535 + 0.5), UNORM16_FAR - 1).astype(np.uint16)
            depth = np.where(depth < 1, q, np.uint16(UNORM16_FAR)).astype(np.uint16)
        depth = depth.astype(dtype)
        images.append(RankImage(color, depth, roi_of(depth), BG))
    return images


def reference_frame(images: list[RankImage]) -> np.ndarray:
    """The serial kernel's semantics (numpy reference) over the ranks' images as DB layers."""
    h, w = images[0].shape
    n = len(images)
    out = np.zeros((h, w), np.uint32)
    composite_reference(
        out,
        np.stack([im.color.reshape(-1) for im in images]),
        np.stack([im.depth.reshape(-1) for im in images]),
        np.array([[0, 0, w, h]], np.int64),
        np.zeros((1, 2), np.int64),
        np.array([0xFFFFFFFF], np.uint32),
        np.array([0, n], np.int64),
        np.arange(n, dtype=np.int64),
        np.arange(n, dtype=np.int64),
        np.array([[0, 0, w, h]] * n, np.int64),
        BG,
        0,
        h,
    )
    return out
