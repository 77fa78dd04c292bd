"""Radix-k (Peterka et al. 2009, IceT's radix-kr for rank counts without a factorisation into k's).

Each round, groups of k ranks split what they hold into k pieces and direct-send them within the
group; k = 2 every round is binary-swap, k = N is direct-send. k is chosen per round as IceT does:
the target k (``DEFAULT_K``, IceT's ``ICET_MAGIC_K``) when it divides the ranks left, else the k below
it with the smallest remainder; the remainder ranks join the last group and only send (radix-kr).
"""

from __future__ import annotations

from functools import partial

from parrender.cluster.compositing.base import Strategy
from parrender.cluster.compositing.schedule import Schedule, radix_schedule

DEFAULT_K = 8
"""The target group size (IceT's default magic k)."""


def choose_k(n: int, target: int = DEFAULT_K) -> int:
    """The group size for a round of ``n`` ranks: IceT's rule (see the module docstring)."""
    if n <= target:
        return n
    best_k, best_r = target, n % target
    for k in range(target - 1, 1, -1):
        if best_r == 0:
            break
        r = n % k
        if r < best_r:
            best_k, best_r = k, r
    return best_k


class RadixK(Strategy):
    """Rounds of direct-send within groups of about k ranks."""

    name = "radix-k"
    help = (
        f"rounds of direct-send in groups of k ranks (option k, default {DEFAULT_K}; remainders as radix-kr)"
    )

    def schedule(self, ranks: int, pixels: int, k: int = DEFAULT_K, **options) -> Schedule:
        """The rounds for the target group size ``k`` (at least 2)."""
        if options:
            raise ValueError(f"radix-k takes only the option k, got {sorted(options)}")
        if isinstance(k, bool) or not isinstance(k, int) or k < 2:
            raise ValueError(f"radix-k: k must be an integer of at least 2, got {k!r}")
        return radix_schedule(ranks, pixels, partial(choose_k, target=k))


STRATEGY = RadixK()
