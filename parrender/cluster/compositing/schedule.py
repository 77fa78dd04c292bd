"""Schedules: a strategy as rounds of groups (see ``base``), pure functions of the rank and pixel counts.

In a group every member holds a sparse image of the same pixel range (of the frame flattened
row-major); the range is cut into ``keepers`` pieces, member ``j < keepers`` receives piece ``j`` from
every other member and composites them in member order, members past ``keepers`` only send (IceT's
radix-kr remainder ranks, binary-swap's folded ranks). After the last round every rank that still
holds an image owns a disjoint piece of the frame, and root gathers the pieces.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Group:
    """Ranks that exchange pieces of one pixel range in one round (see the module docstring).

    ``bounds`` has ``keepers + 1`` ascending pixel offsets: piece j is ``[bounds[j], bounds[j + 1])``
    and goes to ``ranks[j]``.
    """

    ranks: tuple[int, ...]
    keepers: int
    bounds: tuple[int, ...]

    def __post_init__(self) -> None:
        if not 1 <= self.keepers <= len(self.ranks) or len(self.bounds) != self.keepers + 1:
            raise ValueError(f"bad group {self}")
        if list(self.ranks) != sorted(set(self.ranks)):
            raise ValueError(f"group ranks must ascend: {self.ranks}")


@dataclass(frozen=True)
class Schedule:
    """A strategy's rounds for a rank count and pixel count, and who owns which piece at the end.

    ``pieces``: ``(rank, start, end)`` of every final owner in pixel order (they partition the frame).
    """

    ranks: int
    pixels: int
    rounds: tuple[tuple[Group, ...], ...]
    pieces: tuple[tuple[int, int, int], ...] = field(default=())

    def group_of(self, round_index: int, rank: int) -> Group | None:
        """The group ``rank`` belongs to in a round (None: it sits the round out)."""
        for g in self.rounds[round_index]:
            if rank in g.ranks:
                return g
        return None

    def traffic(self, image_bytes: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per rank: dense bytes sent, bytes received and messages sent in the rounds (no gather),
        when every piece is ``image_bytes`` per frame pixel share (1.0: in image-sizes)."""
        sent = np.zeros(self.ranks)
        recv = np.zeros(self.ranks)
        msgs = np.zeros(self.ranks, np.int64)
        per_px = image_bytes / self.pixels if self.pixels else 0.0
        for groups in self.rounds:
            for g in groups:
                for j in range(g.keepers):
                    size = (g.bounds[j + 1] - g.bounds[j]) * per_px
                    for m in g.ranks:
                        if m != g.ranks[j]:
                            sent[m] += size
                            msgs[m] += 1
                            recv[g.ranks[j]] += size
        return sent, recv, msgs


def even_bounds(lo: int, hi: int, k: int) -> tuple[int, ...]:
    """``k + 1`` offsets cutting ``[lo, hi)`` into ``k`` pieces of equal pixel counts (within one)."""
    n = hi - lo
    return tuple(lo + (n * i) // k for i in range(k + 1))


def radix_schedule(
    ranks: int,
    pixels: int,
    choose_k,
    members: tuple[int, ...] | None = None,
    before: tuple[tuple[Group, ...], ...] = (),
) -> Schedule:
    """Radix-k with IceT's radix-kr remainders: ``choose_k(n)`` picks each round's k for n ranks.

    Round structure (as IceT's radix-kr): the n ranks holding one range form ``n // k`` groups of k
    consecutive members (the last also takes the ``n % k`` remainder ranks, which only send); member
    j of every group receives piece j; the ranks holding piece j form the next round's set, ranks in
    the same order. Sets shrink by k per round until one rank holds each piece. ``members`` (default
    all ranks) start with the whole frame after the rounds ``before`` (binary-swap's fold).
    """
    start = tuple(range(ranks)) if members is None else tuple(members)
    sets: list[tuple[tuple[int, ...], int, int]] = [(start, 0, pixels)]
    rounds = list(before)
    while any(len(s) > 1 for s, _, _ in sets):
        groups = []
        next_sets = []
        for holders, lo, hi in sets:
            n = len(holders)
            if n == 1:
                next_sets.append((holders, lo, hi))
                continue
            k = choose_k(n)
            if not 2 <= k <= n:
                raise ValueError(f"k={k} for {n} ranks")
            m = n // k
            bounds = even_bounds(lo, hi, k)
            for gi in range(m):
                stop = (gi + 1) * k if gi < m - 1 else n
                groups.append(Group(holders[gi * k : stop], k, bounds))
            for j in range(k):
                next_sets.append((tuple(holders[gi * k + j] for gi in range(m)), bounds[j], bounds[j + 1]))
        rounds.append(tuple(groups))
        sets = next_sets
    pieces = tuple(sorted(((s[0], lo, hi) for s, lo, hi in sets), key=lambda p: p[1]))
    return Schedule(ranks, pixels, tuple(rounds), pieces)
