"""Direct-send between ranks (IceT's ``ICET_STRATEGY_DIRECT`` for one tile): one round, every rank
keeps 1/N of the frame and receives that piece from each of the others (N - 1 messages per rank)."""

from __future__ import annotations

from parrender.cluster.compositing.base import Strategy
from parrender.cluster.compositing.schedule import Group, Schedule, even_bounds


class DirectSend(Strategy):
    """Every rank sends piece j of its image straight to rank j."""

    name = "direct-send"
    help = "one round: each rank owns 1/N of the frame and receives it from all others"

    def schedule(self, ranks: int, pixels: int, **options) -> Schedule:
        """One group of every rank, N keepers."""
        if options:
            raise ValueError(f"direct-send takes no options, got {sorted(options)}")
        if ranks == 1:
            return Schedule(1, pixels, (), ((0, 0, pixels),))
        bounds = even_bounds(0, pixels, ranks)
        group = Group(tuple(range(ranks)), ranks, bounds)
        pieces = tuple((r, bounds[r], bounds[r + 1]) for r in range(ranks))
        return Schedule(ranks, pixels, ((group,),), pieces)


STRATEGY = DirectSend()
