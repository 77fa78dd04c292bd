"""The messages between the engine and its workers, whatever carries them (see ``transport``).

Requests go master to worker; every request but ``Stop`` is answered by one reply, and a worker
that fails answers ``Failed`` instead and exits. Replies name their ``kind`` for messages to people
("waiting for 'done' of frame 3").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from parrender.balance.tiles import TileFrame
from parrender.decomp.share import Share
from parrender.parallel.stats import TaskFrameStats


@dataclass(frozen=True)
class Draw:
    """Draw frame ``frame_id``: ``matrices`` for the receiving worker, every task's share of the frame.

    With ``tiles`` (``[balance] mode = "tiles"``) the worker draws the chunks it pulls from the
    tile queue (``parallel.tilequeue``) instead of its share; ``matrices`` are then the whole eye
    image's.
    """

    frame_id: int
    matrices: Any  # render.camera.FrameMatrices
    shares: tuple[Share, ...]
    tiles: TileFrame | None = None


@dataclass(frozen=True)
class Composite:
    """Composite output rows ``rows`` of frame ``frame_id``: ``job`` (``compositing.tables.FrameComposite``)
    with the ROIs every task read back (``rois``, (T, 4) int64)."""

    frame_id: int
    job: Any
    rois: np.ndarray
    rows: tuple[int, int]


@dataclass(frozen=True)
class Ping:
    """Answer at once (measures the bare synchronisation cost)."""

    frame_id: int


@dataclass(frozen=True)
class Stop:
    """Exit."""


@dataclass(frozen=True)
class Ready:
    """The worker started: its figures (pid, uploads, GL, start-up times)."""

    kind: ClassVar[str] = "ready"
    info: dict
    frame_id: None = None


@dataclass(frozen=True)
class Drawn:
    """Frame drawn: the ROI read back (eye-image pixels) and the task's figures; under the tile
    queue also the ``chunks`` it drew (indices into the ``Draw``'s ``tiles``)."""

    kind: ClassVar[str] = "done"
    frame_id: int
    roi: tuple[int, int, int, int]
    stats: TaskFrameStats
    chunks: tuple[int, ...] = ()


@dataclass(frozen=True)
class Composited:
    """Rows composited, in ``seconds``."""

    kind: ClassVar[str] = "composited"
    frame_id: int
    seconds: float


@dataclass(frozen=True)
class Pong:
    """The answer to a ``Ping``."""

    kind: ClassVar[str] = "pong"
    frame_id: int


@dataclass(frozen=True)
class Failed:
    """The worker failed (``frame_id`` -1: outside a frame) and exits; ``text`` says how."""

    kind: ClassVar[str] = "error"
    frame_id: int
    text: str
