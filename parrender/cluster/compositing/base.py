"""The interface of a compositing strategy between ranks (types in ``image``, schedules in ``schedule``).

A strategy is a *schedule*: rounds of groups. In a group every member holds a sparse image of the
same pixel range (of the frame flattened row-major); the range is cut into ``keepers`` pieces, member
``j < keepers`` receives piece ``j`` from every other member and composites them in member order,
members past ``keepers`` only send (IceT's radix-kr remainder ranks, binary-swap's folded ranks).
After the last round every rank that still holds an image owns a disjoint piece of the frame, and
root gathers the pieces. Members are listed in ascending rank and every piece a member holds is the
composite of a contiguous block of ranks, so compositing in member order with the front image
winning ties equals the serial kernel's rule (depth-min, ties to the lower rank).

Strategies differ only in the schedule, which is a pure function of the rank count and the pixel
count (``Strategy.schedule``), so tests and ``scripts/model_cluster.py`` read message patterns without
running anything.
"""

from __future__ import annotations

import abc

import numpy as np

from parrender.cluster.comm import Communicator
from parrender.cluster.compositing.image import CompositeStats, RankImage, roi_of
from parrender.cluster.compositing.schedule import Group, Schedule, even_bounds, radix_schedule

# the interface as first committed defined these here; they stay importable from this module
__all__ = [
    "CompositeStats",
    "Group",
    "RankImage",
    "Schedule",
    "Strategy",
    "even_bounds",
    "radix_schedule",
    "roi_of",
]


class Strategy(abc.ABC):
    """A compositing strategy between ranks: its schedule, run by one shared executor."""

    name: str
    help: str

    @abc.abstractmethod
    def schedule(self, ranks: int, pixels: int, **options) -> Schedule:
        """The rounds for ``ranks`` ranks and a frame of ``pixels`` pixels."""

    def composite(
        self, comm: Communicator, image: RankImage, root: int = 0, **options
    ) -> tuple[np.ndarray | None, CompositeStats]:
        """Composite every rank's ``image`` (a collective: every rank calls it with its own).

        Root gets the (H, W) uint32 frame (depth-min over all ranks, ties to the lower rank, the
        serial kernel's rule), the others None; every rank gets its :class:`CompositeStats`.
        Options: ``color_transfer`` (``knobs.COLOR_TRANSFERS``: lossless or JPEG for the final
        gather), ``out`` (root only: an (H, W) uint32 array to write the frame into and return, so a
        frame loop reuses one buffer), ``interlace`` (IceT's image interlacing: pieces cut from
        bit-reversed rows, so every rank's share of the geometry evens out; the same frame) and the
        strategy's own (radix-k: ``k``).
        """
        from parrender.cluster.compositing.exchange import run  # numba kernels load on first use only

        color_transfer = options.pop("color_transfer", None)
        out = options.pop("out", None)
        interlace = bool(options.pop("interlace", False))
        sched = self.schedule(comm.size, image.color.size, **options)
        return run(comm, image, sched, self.name, root, color_transfer, out, interlace)
