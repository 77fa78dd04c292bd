"""The tile queue's chunks (after Equalizer's tile equalizer): a ``2d`` compound's area cut into
screen tiles, or a ``db`` compound's kd-tree range cut into blocks of leaves, that the compound's
workers pull from a shared counter each frame until none are left (``parallel.tilequeue``).

Pure functions of a region and the ``[balance]`` knobs, so they are tested without GL:

* :func:`tile_grid`: ``(x, y, w, h)`` cut into row-major tiles of ``tile_size`` pixels, the last
  column and row clipped to the region (every pixel in exactly one tile);
* :func:`leaf_chunks`: the leaf block ``[first, end)`` cut into blocks of ``leaves_per_chunk``
  leaves, and the DB range of each (``leaf_block`` of a chunk's range gives back exactly that
  block, so a worker draws it through the ordinary culling with eqPly's range rule);
* :func:`chunks_for`: the :class:`TileChunks` of one compound, what every frame's ``Draw`` carries.

Row-major order matters for 2D: workers pull neighbouring tiles one after the other, so the
screen-space ROI of the leaves and llvmpipe's binning stay local. The defaults were chosen by
measurement (see the README's "Tile queue" section).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from parrender.mesh.tree import leaf_block

DEFAULT_TILE_SIZE = (640, 360)
"""Default ``balance.tile_size`` in pixels: 4 tiles of a 1280x720 frame. Every tile re-culls and
re-draws each leaf it touches, and on a geometry-bound model that costs more than finer tiles
gain (measured, README "Tile queue")."""

DEFAULT_LEAVES_PER_CHUNK = 2
"""Default ``balance.leaves_per_chunk``: 16 chunks of the default model's 32 leaves (measured, README)."""

MAX_TILE_SIDE = 16384
"""Largest tile side (the largest output side)."""

MAX_CHUNKS = 1 << 16
"""Most chunks of one frame: bounds the shared owner table (``parallel.tilequeue``)."""

TILE_MODES = ("2d", "db")
"""Compound modes the tile queue cuts: screen tiles, or blocks of kd-tree leaves."""


@dataclass(frozen=True, eq=False)
class TileChunks:
    """One compound's chunks for one frame size.

    ``mode`` is ``"2d"`` or ``"db"``. For ``2d``, ``rects`` is (N, 4) int64 ``(x, y, w, h)`` in
    eye-image pixels and ``ranges`` the compound's DB range repeated; for ``db``, ``ranges`` is
    (N, 2) float64 DB ranges, ``blocks`` their (N, 2) leaf blocks and ``rects`` the compound's
    viewport repeated. Every chunk is drawn by exactly one worker per frame.
    """

    mode: str
    rects: np.ndarray
    ranges: np.ndarray
    blocks: np.ndarray

    @property
    def count(self) -> int:
        """Number of chunks."""
        return int(self.rects.shape[0])


@dataclass(frozen=True, eq=False)
class TileFrame:
    """One frame's tile queue, as every ``Draw`` carries it: the ``chunks`` and the ``order`` (a
    permutation of their indices) the counter hands them out in: the k-th claim gets chunk ``order[k]``."""

    chunks: TileChunks
    order: np.ndarray


def near_order(chunk_near: np.ndarray) -> np.ndarray:
    """Chunk indices nearest first (``chunk_near``: each chunk's nearest eye depth; ties: index)."""
    return np.argsort(np.asarray(chunk_near, dtype=np.float64), kind="stable").astype(np.int64)


def check_tile_size(value) -> tuple[int, int]:
    """``value`` as a ``(width, height)`` of positive integers up to ``MAX_TILE_SIDE``; ``ValueError`` saying what is wrong."""
    if not (
        isinstance(value, (list, tuple))
        and len(value) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) for v in value)
    ):
        raise ValueError(f"must be [width, height] integers, got {value!r}")
    if not all(1 <= v <= MAX_TILE_SIDE for v in value):
        raise ValueError(f"width and height must be in [1, {MAX_TILE_SIDE}], got {list(value)!r}")
    return int(value[0]), int(value[1])


def check_leaves_per_chunk(value) -> int:
    """``value`` as a positive integer (at most ``MAX_CHUNKS``); ``ValueError`` saying what is wrong."""
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_CHUNKS:
        raise ValueError(f"must be an integer in [1, {MAX_CHUNKS}], got {value!r}")
    return int(value)


def tile_grid(region: tuple[int, int, int, int], tile_size: tuple[int, int]) -> np.ndarray:
    """Row-major tiles ``(x, y, w, h)`` (N, 4) int64 covering ``region`` exactly; the last column and
    row are clipped to it. An empty region has no tiles."""
    x, y, w, h = (int(v) for v in region)
    tw, th = check_tile_size(tuple(tile_size))
    if w <= 0 or h <= 0:
        return np.zeros((0, 4), dtype=np.int64)
    xs = np.arange(x, x + w, tw, dtype=np.int64)
    ys = np.arange(y, y + h, th, dtype=np.int64)
    gx, gy = np.meshgrid(xs, ys)  # rows of y, columns of x: row-major when flattened
    gx, gy = gx.ravel(), gy.ravel()
    return np.stack([gx, gy, np.minimum(gx + tw, x + w) - gx, np.minimum(gy + th, y + h) - gy], axis=1)


def leaf_chunks(
    leaf_starts: np.ndarray, first: int, end: int, leaves_per_chunk: int
) -> tuple[np.ndarray, np.ndarray]:
    """Leaf block ``[first, end)`` cut into blocks of about ``leaves_per_chunk`` leaves: their
    ``(first, end)`` blocks (N, 2) int64 and DB ranges (N, 2) float64.

    A cut may only sit where the range start strictly grows (a leaf sharing its predecessor's start
    could not be told apart by a range), so a block may hold a few more leaves than asked. The last
    chunk's range ends at the block's own range end (1.0 for the last leaf of the tree).
    """
    starts = np.asarray(leaf_starts, dtype=np.float64)
    per = check_leaves_per_chunk(leaves_per_chunk)
    first, end = int(first), int(end)
    if not 0 <= first <= end <= len(starts):
        raise ValueError(f"leaf block [{first}, {end}) outside [0, {len(starts)}]")
    if end == first:
        return np.zeros((0, 2), dtype=np.int64), np.zeros((0, 2), dtype=np.float64)
    leaves = np.arange(first + 1, end)
    cuttable = leaves[starts[leaves] > starts[leaves - 1]]
    # walk the wanted cuts (every per leaves) onto the next cuttable leaf, without duplicates
    wanted = np.arange(first + per, end, per)
    at = np.searchsorted(cuttable, wanted, side="left")
    cuts = np.unique(cuttable[at[at < len(cuttable)]])
    edges = np.concatenate([[first], cuts, [end]]).astype(np.int64)
    blocks = np.stack([edges[:-1], edges[1:]], axis=1)
    last = 1.0 if end == len(starts) else float(starts[end])
    range_edges = np.concatenate([starts[edges[:-1]], [last]])
    ranges = np.stack([range_edges[:-1], range_edges[1:]], axis=1)
    return blocks, ranges


def chunks_for(
    mode: str,
    viewport: tuple[int, int, int, int],
    db_range: tuple[float, float],
    leaf_starts: np.ndarray,
    tile_size: tuple[int, int],
    leaves_per_chunk: int,
) -> TileChunks:
    """The chunks of a compound of ``mode`` holding ``viewport`` (eye pixels) and ``db_range``."""
    if mode not in TILE_MODES:
        raise ValueError(f"the tile queue cuts {' and '.join(TILE_MODES)} compounds, not {mode!r}")
    starts = np.asarray(leaf_starts, dtype=np.float64)
    if mode == "2d":
        rects = tile_grid(viewport, tile_size)
        n = len(rects)
        ranges = np.tile(np.asarray(db_range, dtype=np.float64), (n, 1))
        first, end = leaf_block(starts, db_range)
        blocks = np.tile(np.array([first, end], dtype=np.int64), (n, 1))
    else:
        blocks, ranges = leaf_chunks(starts, *leaf_block(starts, db_range), leaves_per_chunk)
        rects = np.tile(np.asarray(viewport, dtype=np.int64), (len(blocks), 1))
    if len(rects) > MAX_CHUNKS:
        raise ValueError(
            f"{len(rects)} chunks a frame, more than the queue's {MAX_CHUNKS}: use larger chunks"
        )
    return TileChunks(
        mode, rects.astype(np.int64).reshape(-1, 4), ranges.reshape(-1, 2), blocks.reshape(-1, 2)
    )
