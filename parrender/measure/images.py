"""Image files of a report: PNG writing and file-name-safe stems."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np


def write_image(path: Path, rgba: np.ndarray) -> None:
    """Write an (H, W, 3|4) uint8 image as PNG, opaque (the report shows frames on white), through
    the one output writer (``fileio.write_png``)."""
    from parrender import fileio

    fileio.write_png(path, np.ascontiguousarray(rgba[..., :3], dtype=np.uint8))


def slug(text: str, limit: int = 40) -> str:
    """A file-name-safe form of ``text`` (letters, digits, ``._-``), never empty."""
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "_", str(text)).strip("._")
    return (cleaned or "x")[:limit]
