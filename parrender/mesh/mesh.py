"""An indexed triangle mesh as it comes from a file or a generator, before the kd-tree."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(eq=False)
class Mesh:
    """Triangles over a vertex array, in world (file) coordinates.

    ``positions`` stay float64 until normalization so that a model far from the origin keeps
    its detail; ``triangles`` are validated in range ``[0, len(positions))``.
    """

    positions: np.ndarray  # (N, 3) float64
    triangles: np.ndarray  # (M, 3) int32 (int64 only if N >= 2**31)
    normals: np.ndarray | None = None  # (N, 3) float32 from the file, if it had nx/ny/nz
    colors: np.ndarray | None = None  # (N, 4) uint8 RGBA, if the file had red/green/blue
    name: str = "mesh"
    comments: list[str] = field(default_factory=list)

    @property
    def vertex_count(self) -> int:
        """Number of vertices."""
        return int(self.positions.shape[0])

    @property
    def triangle_count(self) -> int:
        """Number of triangles (after fan triangulation of polygons and splitting of triangle strips)."""
        return int(self.triangles.shape[0])
