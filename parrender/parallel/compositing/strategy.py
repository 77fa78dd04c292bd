"""The interface of a compositing strategy (one module per strategy, registered in ``registry``).

After every worker has drawn its share into its layer, the frame's layers are composited into the
output by the master, by the workers, or both, each on its own band of output rows (the kernel
writes only the rows it is given, so disjoint bands never race). A strategy says who composites
which rows; the engine and the workers then run the same ``FrameComposite.run`` on those rows and
never ask which strategy they run.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

NO_ROWS = (0, 0)


class CompositingStrategy(ABC):
    """Who composites which output rows of a frame."""

    name: str

    @abstractmethod
    def worker_rows(self, worker: int, workers: int, height: int) -> tuple[int, int]:
        """The rows ``[start, end)`` worker ``worker`` of ``workers`` composites (``NO_ROWS``: none)."""

    @abstractmethod
    def master_rows(self, workers: int, height: int) -> tuple[int, int]:
        """The rows the master composites itself once the workers are done."""

    def worker_round(self, workers: int, height: int) -> bool:
        """Whether the workers composite at all (the master then sends every one of them a round)."""
        return any(self.worker_rows(i, workers, height) != NO_ROWS for i in range(workers))
