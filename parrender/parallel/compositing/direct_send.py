"""Strategy ``direct-send``: every worker composites its own band of output rows from every layer.

All layers live in memory every worker maps, so "sending" a band's pixels to its owner is the
owner reading them; the master only waits for the bands.
"""

from __future__ import annotations

from parrender.parallel.compositing.strategy import NO_ROWS, CompositingStrategy


def split_rows(height: int, n: int) -> list[tuple[int, int]]:
    """Split ``[0, height)`` into ``n`` contiguous bands ``[i*height//n, (i+1)*height//n)``.

    Worker i composites band i; bands differ in size by at most one row and may be empty when
    ``n > height``.
    """
    if height < 0 or n < 1:
        raise ValueError(f"split_rows needs height >= 0 and n >= 1, got {height}, {n}")
    return [(i * height // n, (i + 1) * height // n) for i in range(n)]


class DirectSend(CompositingStrategy):
    """Row bands, one per worker."""

    name = "direct-send"

    def worker_rows(self, worker: int, workers: int, height: int) -> tuple[int, int]:
        """Band ``worker`` of :func:`split_rows`."""
        return split_rows(height, workers)[worker]

    def master_rows(self, workers: int, height: int) -> tuple[int, int]:
        """None: the workers did it all."""
        return NO_ROWS


STRATEGY = DirectSend()
