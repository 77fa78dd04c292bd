"""The lossy colour transfer of the final gather: a piece's active pixels as JPEG, its runs exact.

The runs (which pixels are background) travel losslessly, so the background and the silhouettes stay
exact; the colour of the row band holding the piece is JPEG-compressed (Pillow's default 4:2:0 chroma), inactive pixels as the
background colour. Root decodes the band and writes the JPEG colour only where a pixel is active. Alpha
is not sent: the frames are opaque, so active pixels come back with alpha 255.
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from parrender.cluster import sparse

_HEADER = 4  # int64 words: start, end, run count, width


def encode_piece(piece: sparse.SparseImage, width: int, background: int, quality: int) -> np.ndarray:
    """The wire bytes of ``piece`` with its colour as JPEG at ``quality`` (see the module docstring)."""
    row0 = piece.start // width
    row1 = -(-piece.end // width) if piece.end > piece.start else row0
    band = np.full((row1 - row0) * width, np.uint32(background), np.uint32)
    off = piece.start - row0 * width
    shifted = sparse.SparseImage(off, off + piece.pixels, piece.runs, piece.color, piece.depth)
    sparse.decode_into(shifted, band, background)
    jpeg = b""
    if piece.active and row1 > row0:
        rgb = band.view(np.uint8).reshape(row1 - row0, width, 4)[..., :3]
        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(rgb), "RGB").save(buf, format="JPEG", quality=int(quality))
        jpeg = buf.getvalue()
    header = np.array([piece.start, piece.end, piece.runs.shape[0], width], np.int64)
    return np.concatenate(
        [header.view(np.uint8), piece.runs.reshape(-1).view(np.uint8), np.frombuffer(jpeg, np.uint8)]
    )


def decode_piece(data, frame: np.ndarray, background: int) -> tuple[int, int]:
    """Write a piece made by :func:`encode_piece` into the (H, W) uint32 ``frame``; its ``(start, end)``."""
    buf = np.frombuffer(data, np.uint8)
    start, end, n_runs, width = (int(v) for v in buf[: 8 * _HEADER].view(np.int64))
    if width != frame.shape[1] or not 0 <= start <= end <= frame.size or n_runs < 0:
        raise ValueError("message is not a JPEG piece of this frame (bad header)")
    runs = buf[8 * _HEADER : 8 * _HEADER + 8 * n_runs].view(np.int32).reshape(n_runs, 2)
    jpeg = buf[8 * _HEADER + 8 * n_runs :]
    row0 = start // width
    rows = (-(-end // width) - row0) if end > start else 0
    lengths = runs.astype(np.int64).reshape(-1)
    active = np.repeat(np.tile([False, True], n_runs), lengths)
    if active.size != end - start:
        raise ValueError("JPEG piece runs do not add up to its range")
    flat = frame.reshape(-1)
    seg = flat[start:end]
    seg[:] = np.uint32(background)
    if jpeg.size and active.any():
        rgb = np.asarray(Image.open(io.BytesIO(jpeg.tobytes())).convert("RGB"))
        if rgb.shape != (rows, width, 3):
            raise ValueError(f"JPEG piece is {rgb.shape}, expected {(rows, width, 3)}")
        rgba = np.empty((rows * width, 4), np.uint8)
        rgba[:, :3] = rgb.reshape(-1, 3)
        rgba[:, 3] = 255
        band = rgba.view(np.uint32).reshape(-1)
        off = start - row0 * width
        seg[active] = band[off : off + (end - start)][active]
    return start, end
