"""The rank's image and the per-rank statistics every strategy returns (the types across the cluster boundary)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RankImage:
    """One rank's rendered part of the frame.

    ``color`` (H, W) uint32 RGBA8 of the whole frame (rows top-down); ``depth`` (H, W) float32 in
    [0, 1] or uint16 unorm, background 1.0 / 65535; ``roi`` ``(x, y, w, h)`` bounds every pixel that
    is not background (may be empty, w or h 0); ``background`` the uint32 background pixel. A 2D
    part is the same: outside its tile the rank's pixels are background at the far depth.
    """

    color: np.ndarray
    depth: np.ndarray
    roi: tuple[int, int, int, int]
    background: int

    def __post_init__(self) -> None:
        if self.color.dtype != np.uint32 or self.color.ndim != 2:
            raise ValueError(
                f"RankImage.color must be (H, W) uint32, got {self.color.shape} {self.color.dtype}"
            )
        if self.depth.shape != self.color.shape or self.depth.dtype not in (np.float32, np.uint16):
            raise ValueError(
                f"RankImage.depth must be {self.color.shape} float32 or uint16, got "
                f"{self.depth.shape} {self.depth.dtype}"
            )
        if len(self.roi) != 4 or min(self.roi[2], self.roi[3]) < 0:
            raise ValueError(f"RankImage.roi must be (x, y, w, h) with w, h >= 0, got {self.roi}")

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)``."""
        return self.color.shape

    @property
    def raw_bytes(self) -> int:
        """One image-size: the dense colour and depth of the whole frame."""
        return self.color.nbytes + self.depth.nbytes


def roi_of(depth: np.ndarray) -> tuple[int, int, int, int]:
    """The smallest ``(x, y, w, h)`` holding every pixel nearer than the far depth ((0, 0, 0, 0) if none)."""
    far = 1.0 if depth.dtype == np.float32 else np.iinfo(np.uint16).max
    active = depth < far
    rows = np.flatnonzero(active.any(axis=1))
    if rows.size == 0:
        return (0, 0, 0, 0)
    cols = np.flatnonzero(active[rows[0] : rows[-1] + 1].any(axis=0))
    return (int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1))


@dataclass
class CompositeStats:
    """What one rank did in one ``composite`` call.

    Bytes and messages are the compositing rounds' (``bytes_sent``/``bytes_received``/``messages``)
    and the final gather's (``gather_*``) as they went on the wire. ``raw_bytes`` is one image-size
    (dense colour + depth of the frame) and ``encoded_bytes`` the rank's own image run-length encoded
    (``compression_ratio`` = raw / encoded). Seconds: ``seconds`` the whole call; ``encode_s``,
    ``merge_s`` (splitting and compositing), ``decode_s`` (root writing the frame, JPEG included),
    ``wait_s`` (blocked in a receive, a send or a request's wait: time the rank waited for others).
    """

    rank: int
    strategy: str
    ranks: int
    raw_bytes: int = 0
    encoded_bytes: int = 0
    active_pixels: int = 0
    bytes_sent: int = 0
    bytes_received: int = 0
    messages: int = 0
    gather_bytes_sent: int = 0
    gather_bytes_received: int = 0
    gather_messages: int = 0
    rounds: int = 0
    seconds: float = 0.0
    encode_s: float = 0.0
    merge_s: float = 0.0
    decode_s: float = 0.0
    wait_s: float = 0.0
    color_transfer: str = "lossless"

    @property
    def compression_ratio(self) -> float:
        """Raw image-size over the rank's encoded image (inf for an empty image's tiny header)."""
        return self.raw_bytes / self.encoded_bytes if self.encoded_bytes else float("inf")

    @property
    def image_sizes_exchanged(self) -> float:
        """Compositing bytes sent plus received, in image-sizes (the 2(1 - 1/N) target's unit)."""
        return (self.bytes_sent + self.bytes_received) / self.raw_bytes if self.raw_bytes else 0.0
