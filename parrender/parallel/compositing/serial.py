"""Strategy ``serial``: the master composites the whole frame from every worker's layer."""

from __future__ import annotations

from parrender.parallel.compositing.strategy import NO_ROWS, CompositingStrategy


class Serial(CompositingStrategy):
    """One compositor, no second round of messages."""

    name = "serial"

    def worker_rows(self, worker: int, workers: int, height: int) -> tuple[int, int]:
        """No worker composites."""
        return NO_ROWS

    def master_rows(self, workers: int, height: int) -> tuple[int, int]:
        """Every row."""
        return (0, height)


STRATEGY = Serial()
