"""Binary-swap (Ma et al. 1994): log2 N rounds of pairs, each keeping half of what it holds.

Rank counts that are not powers of two are folded first, as IceT's binary-swap does: with
N = 2^m + e, ranks 2i + 1 (i < e) send their whole image to rank 2i, which leaves 2^m ranks, each
holding the composite of a block of consecutive ranks (so the lower-rank tie rule still holds).
"""

from __future__ import annotations

from parrender.cluster.compositing.base import Strategy
from parrender.cluster.compositing.schedule import Group, Schedule, radix_schedule


def _two(n: int) -> int:
    return 2


class BinarySwap(Strategy):
    """Pairwise halving: radix-k with k = 2 after folding to a power of two."""

    name = "binary-swap"
    help = "log2 N rounds of pairwise swaps of half images (non-powers of two folded first)"

    def schedule(self, ranks: int, pixels: int, **options) -> Schedule:
        """The fold round (if any), then k = 2 rounds."""
        if options:
            raise ValueError(f"binary-swap takes no options, got {sorted(options)}")
        power = 1 << (ranks.bit_length() - 1)
        extra = ranks - power
        before = ()
        members = tuple(range(ranks))
        if extra:
            fold = tuple(Group((2 * i, 2 * i + 1), 1, (0, pixels)) for i in range(extra))
            before = (fold,)
            members = tuple(2 * i for i in range(extra)) + tuple(range(2 * extra, ranks))
        return radix_schedule(ranks, pixels, _two, members, before)


STRATEGY = BinarySwap()
