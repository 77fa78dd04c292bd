"""A performance model of compositing between ranks: a strategy's real schedule, played rank by rank.

What it takes (all typed, all data):

* the strategy's :class:`~parrender.cluster.compositing.schedule.Schedule` (its rounds and groups);
* where every rank's part lands on screen, :class:`Footprints`: one rectangle of active pixels per
  rank. :func:`block_footprints` derives them from a regular block decomposition of a box seen
  face-on (a volume renderer's bricks; kd-tree DB parts, which are boxes too), so parts in one
  column of the box overlap on screen and neighbours tile it;
* the row order the pieces are cut from (frame order, or IceT's interlaced order,
  ``sparse.interlace_order``);
* :class:`PixelCosts` (seconds per pixel of the encode, merge and decode kernels) and a
  :class:`Network` (link bandwidth and latency, links a node drives at once, ranks sharing a node,
  and for a torus its shape, for link contention).

What it does, per round, for every rank (vectorised; exact counting, no averages):

* A rank holds the pixels of a rectangle (the bounding box of the union of the parts it has
  composited so far) inside its pixel range (a slice of the row order). Every group member sends
  each keeper the active pixels of its rectangle inside that keeper's piece (run-length encoded:
  only active pixels travel); the counts come from :func:`count_in_range`. The bounding box is
  exact when the composited parts tile a rectangle (face-on bricks in kd-tree or row order with
  group sizes that follow the grid); otherwise it is an upper bound.
* A keeper's round costs ``latency x messages + max(bytes sent, bytes received) / its bandwidth``
  (its node's links shared by the ranks on the node), or on a torus the round's link contention if
  longer (every message's bytes times its hops per dimension, spread over that dimension's links:
  dimension-ordered routing, the average link), plus the merge work of the pairwise kernel
  (every merge walks the accumulated image and the incoming one).
* Rounds are played as a dependency graph: a keeper starts a round when every member of its group
  finished the previous one, so one slow rank delays exactly the ranks that wait for it.

The frame's compositing time is the last keeper's finish (the image is then distributed); the
gather to root is reported apart (:attr:`Prediction.gather`). ``scripts/model_cluster.py`` drives
this for 2 to 4096 nodes and checks it against a published figure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from parrender.cluster.compositing.schedule import Schedule
from parrender.cluster.sparse import interlace_order

MESSAGE_HEADER_BYTES = 48
"""Bytes every sparse-image message carries besides its pixels (``sparse.SparseImage.to_bytes``)."""
RUN_BYTES = 8
"""Bytes of one (inactive, active) run pair on the wire."""


@dataclass(frozen=True)
class PixelCosts:
    """Seconds per pixel of the sparse kernels (``cluster/sparse``)."""

    encode: float  # per ROI pixel scanned
    merge: float  # per pixel walked by a pairwise merge (accumulated + incoming)
    decode: float  # per frame pixel written

    def scaled(self, factor: float) -> PixelCosts:
        """The same costs on a machine ``factor`` times slower."""
        return PixelCosts(self.encode * factor, self.merge * factor, self.decode * factor)


@dataclass(frozen=True)
class Network:
    """The interconnect as the model sees it.

    ``bandwidth`` bytes/s per link and direction; ``latency`` seconds per message (software
    overhead included); ``ports`` links a node drives at once; ``ranks_per_node`` ranks sharing
    them; ``torus`` the node grid of a torus network (None: a full-bisection switch, where only
    each node's links limit).
    """

    bandwidth: float
    latency: float
    ports: int = 1
    ranks_per_node: int = 1
    torus: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if not self.bandwidth > 0 or self.latency < 0 or self.ports < 1 or self.ranks_per_node < 1:
            raise ValueError(f"bad network {self}")
        if self.torus is not None and (not self.torus or min(self.torus) < 1):
            raise ValueError(f"bad torus shape {self.torus}")

    def rank_bandwidth(self, partners: np.ndarray) -> np.ndarray:
        """Bytes/s one rank moves when it talks to ``partners`` ranks at once."""
        share = self.ports / self.ranks_per_node
        return self.bandwidth * np.minimum(np.maximum(partners, 1), share)

    def node_coordinates(self, ranks: int) -> np.ndarray:
        """(ranks, dims) torus coordinates of every rank's node: ranks fill the nodes in order, x
        fastest, then the next core of every node (Blue Gene's default XYZT mapping)."""
        if self.torus is None:
            raise ValueError("not a torus")
        nodes = int(np.prod(self.torus))
        if ranks > nodes * self.ranks_per_node:
            raise ValueError(f"{ranks} ranks do not fit {nodes} nodes x {self.ranks_per_node}")
        node = np.arange(ranks) % nodes
        coords = np.empty((ranks, len(self.torus)), np.int64)
        for d, size in enumerate(self.torus):
            coords[:, d] = node % size
            node = node // size
        return coords


@dataclass(frozen=True)
class Footprints:
    """Every rank's active pixels on a ``width`` x ``height`` frame: ``rects[r] = (x0, x1, y0, y1)``
    (half-open; empty when x0 >= x1 or y0 >= y1)."""

    width: int
    height: int
    rects: np.ndarray

    @property
    def pixels(self) -> int:
        """The frame's pixel count."""
        return self.width * self.height


def grid_for(parts: int, dims: int = 3) -> tuple[int, ...]:
    """Blocks per axis of a balanced kd-tree of ``parts`` leaves: median splits cycle x, y, z, so
    every axis gets the prime factors in turn, largest first."""
    factors = []
    n, f = parts, 2
    while n > 1:
        while n % f == 0:
            factors.append(f)
            n //= f
        f += 1
    grid = [1] * dims
    for i, p in enumerate(sorted(factors, reverse=True)):
        grid[i % dims] *= p
    return tuple(grid)


def block_order(grid: tuple[int, int, int], order: str) -> np.ndarray:
    """(parts, 3) block coordinates in rank order: ``"row"`` x fastest (a volume renderer's blocks),
    ``"kd"`` the kd-tree's leaf order (the first split halves x, and so on: siblings are neighbours)."""
    gx, gy, gz = grid
    n = gx * gy * gz
    if order == "row":
        r = np.arange(n)
        return np.stack([r % gx, (r // gx) % gy, r // (gx * gy)], axis=1)
    if order != "kd":
        raise ValueError(f"block order must be 'row' or 'kd', got {order!r}")
    coords = np.zeros((n, 3), np.int64)
    sizes = [gx, gy, gz]

    def split(lo: int, hi: int, box: list[tuple[int, int]], axis: int) -> None:
        widths = [b - a for a, b in box]
        if hi - lo == 1:
            coords[lo] = [a for a, _ in box]
            return
        for step in range(3):  # the next axis (cyclically) still wider than one block
            ax = (axis + step) % 3
            if widths[ax] > 1:
                break
        w = widths[ax]
        p = min(f for f in range(2, w + 1) if w % f == 0)  # smallest prime factor: a balanced cut
        chunk = (hi - lo) // p
        for i in range(p):
            sub = list(box)
            a = box[ax][0] + i * w // p
            sub[ax] = (a, a + w // p)
            split(lo + i * chunk, lo + (i + 1) * chunk, sub, (ax + 1) % 3)

    split(0, n, [(0, s) for s in sizes], 0)
    return coords


def block_footprints(
    ranks: int,
    width: int,
    height: int,
    coverage: float = 1.0,
    order: str = "kd",
    grid: tuple[int, int, int] | None = None,
) -> Footprints:
    """The screen rectangles of ``ranks`` blocks of a box seen face-on and centred, whose projection
    covers ``coverage`` of the frame (the same share of width and height); block ``rank`` is the
    rank's part (:func:`block_order`). Parts one behind the other share a rectangle."""
    if not 0 < coverage <= 1:
        raise ValueError(f"coverage must be in (0, 1], got {coverage}")
    gx, gy, gz = grid or grid_for(ranks)
    if gx * gy * gz != ranks:
        raise ValueError(f"grid {grid} does not hold {ranks} parts")
    side = coverage**0.5
    bw, bh = width * side, height * side
    left, top = (width - bw) / 2, (height - bh) / 2
    xs = np.round(left + bw * np.arange(gx + 1) / gx).astype(np.int64)
    ys = np.round(top + bh * np.arange(gy + 1) / gy).astype(np.int64)
    c = block_order((gx, gy, gz), order)
    rects = np.stack([xs[c[:, 0]], xs[c[:, 0] + 1], ys[c[:, 1]], ys[c[:, 1] + 1]], axis=1)
    return Footprints(width, height, rects)


def dense_footprints(ranks: int, width: int, height: int, coverage: float = 1.0) -> Footprints:
    """Every rank covers the whole covered area (replicated or worst-case parts)."""
    one = block_footprints(1, width, height, coverage, grid=(1, 1, 1)).rects
    return Footprints(width, height, np.repeat(one, ranks, axis=0))


@nb.njit(cache=True, nogil=True)
def _count_one(x0, x1, y0, y1, a, b, width, order, inverse):
    """(pixels, row slots with any) of rectangle [x0, x1) x [y0, y1) at flattened positions [a, b)."""
    if x0 >= x1 or y0 >= y1 or a >= b:
        return 0, 0
    qa, qb = a // width, (b - 1) // width
    pixels = 0
    slots = 0
    if qb - qa + 1 <= y1 - y0:  # walk the range's row slots
        for q in range(qa, qb + 1):
            y = order[q]
            if y0 <= y < y1:
                e = min(b - q * width, x1) - max(a - q * width, x0)
                if e > 0:
                    pixels += e
                    slots += 1
    else:  # walk the rectangle's rows
        for y in range(y0, y1):
            q = inverse[y]
            if qa <= q <= qb:
                e = min(b - q * width, x1) - max(a - q * width, x0)
                if e > 0:
                    pixels += e
                    slots += 1
    return pixels, slots


@nb.njit(cache=True, nogil=True)
def _count_kernel(rects, lo, hi, width, order, inverse, out):
    for i in range(rects.shape[0]):
        out[i] = _count_one(
            rects[i, 0], rects[i, 1], rects[i, 2], rects[i, 3], lo[i], hi[i], width, order, inverse
        )[0]


@nb.njit(cache=True, nogil=True)
def _pair_kernel(rects, lo, hi, holds, senders, piece_lo, piece_hi, width, order, inverse, counts, runs):
    for i in range(senders.shape[0]):
        r = senders[i]
        if not holds[r]:
            counts[i] = 0
            runs[i] = 0
            continue
        counts[i], runs[i] = _count_one(
            rects[r, 0],
            rects[r, 1],
            rects[r, 2],
            rects[r, 3],
            max(piece_lo[i], lo[r]),
            min(piece_hi[i], hi[r]),
            width,
            order,
            inverse,
        )


def row_order(height: int, interlace: bool) -> tuple[np.ndarray, np.ndarray]:
    """The frame row at every row slot of the flattened order, and its inverse."""
    order = interlace_order(height) if interlace else np.arange(height, dtype=np.int64)
    inverse = np.empty(height, np.int64)
    inverse[order] = np.arange(height)
    return order.astype(np.int64), inverse


def count_in_range(
    rects: np.ndarray, lo: np.ndarray, hi: np.ndarray, width: int, order: np.ndarray, inverse: np.ndarray
) -> np.ndarray:
    """Per query i: the pixels of rectangle ``rects[i]`` at flattened positions ``[lo[i], hi[i])``
    of a frame ``width`` wide whose row slots hold the rows ``order`` (:func:`row_order`)."""
    out = np.empty(len(lo), np.int64)
    _count_kernel(
        np.ascontiguousarray(rects, np.int64),
        np.asarray(lo, np.int64),
        np.asarray(hi, np.int64),
        int(width),
        order,
        inverse,
        out,
    )
    return out


@dataclass(frozen=True)
class Round:
    """What one round cost: the slowest keeper's parts, and the round's traffic."""

    seconds: float  # the round's share of the critical path (finish after it minus before)
    bytes_moved: float  # every message's bytes, summed
    contention: float  # the torus links' time for the round (0 on a switch)
    received_px: np.ndarray  # per rank: active pixels received (0 for the ranks that only send)
    keepers: np.ndarray  # the ranks that receive

    @property
    def imbalance(self) -> float:
        """The most pixels one keeper received over the keepers' mean (1.0: even)."""
        got = self.received_px[self.keepers]
        return float(got.max() / got.mean()) if got.size and got.mean() > 0 else 1.0


@dataclass(frozen=True)
class Prediction:
    """One predicted frame of compositing between ranks."""

    encode: float  # the slowest rank's scan of its ROI
    composite: float  # to a distributed image: the last keeper's finish
    gather: float  # then root collects the pieces and decodes the frame
    rounds: tuple[Round, ...]
    sent_bytes: np.ndarray  # per rank, rounds only
    received_bytes: np.ndarray
    messages: np.ndarray  # per rank, sent

    @property
    def total(self) -> float:
        """Compositing and gather."""
        return self.composite + self.gather

    @property
    def max_sent_bytes(self) -> float:
        """The most bytes one rank sent."""
        return float(self.sent_bytes.max()) if self.sent_bytes.size else 0.0


def _torus_hops(coords: np.ndarray, shape: tuple[int, ...], a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(pairs, dims) hops per dimension between the nodes of ranks a and b (shortest way round)."""
    d = np.abs(coords[a] - coords[b])
    size = np.asarray(shape)
    return np.minimum(d, size - d)


@dataclass
class _Holdings:
    """Per rank (structure of arrays): what it holds (a rectangle inside the pixel range [lo, hi);
    ``holds`` False once it handed everything on) and when it finished its last round."""

    rects: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    holds: np.ndarray
    finish: np.ndarray

    @classmethod
    def start(cls, footprints: Footprints, encode_cost: float) -> _Holdings:
        """Every rank holds its footprint over the whole frame, once it has encoded its ROI."""
        rects = footprints.rects.astype(np.int64).copy()
        n = len(rects)
        area = np.maximum(rects[:, 1] - rects[:, 0], 0) * np.maximum(rects[:, 3] - rects[:, 2], 0)
        return cls(
            rects,
            np.zeros(n, np.int64),
            np.full(n, footprints.pixels, np.int64),
            np.ones(n, bool),
            encode_cost * area.astype(float),
        )


@dataclass(frozen=True)
class _Pairs:
    """One round's (sender, keeper) pairs over every group, members in order within each keeper's
    block, with the keeper's piece; and the groups' members and keepers, flat."""

    senders: np.ndarray
    keepers: np.ndarray
    piece_lo: np.ndarray
    piece_hi: np.ndarray
    members: np.ndarray  # every group's members, group after group
    group_starts: np.ndarray  # where each group's members start in ``members``
    kept: np.ndarray  # every group's keepers, group after group

    @classmethod
    def of(cls, groups) -> _Pairs:
        """The pairs of one round's groups."""
        senders, keepers, piece_lo, piece_hi, members, kept = [], [], [], [], [], []
        for g in groups:
            m = np.asarray(g.ranks, np.int64)
            bounds = np.asarray(g.bounds, np.int64)
            senders.append(np.tile(m, g.keepers))
            keepers.append(np.repeat(m[: g.keepers], len(m)))
            piece_lo.append(np.repeat(bounds[:-1], len(m)))
            piece_hi.append(np.repeat(bounds[1:], len(m)))
            members.append(m)
            kept.append(m[: g.keepers])
        sizes = np.array([len(m) for m in members])
        return cls(
            np.concatenate(senders),
            np.concatenate(keepers),
            np.concatenate(piece_lo),
            np.concatenate(piece_hi),
            np.concatenate(members),
            np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64),
            np.concatenate(kept),
        )


def _hand_over(held: _Holdings, groups, pairs: _Pairs, work: np.ndarray, width: int, interlace: bool) -> None:
    """After a round: every keeper holds its piece of the bounding box of what its group held and
    finishes ``work`` after the last member of its group finished the round before; members past
    the keepers hold nothing and finish when their pieces are out."""
    starts = np.maximum.reduceat(held.finish[pairs.members], pairs.group_starts)
    old_rects, old_holds = held.rects.copy(), held.holds.copy()
    for gi, g in enumerate(groups):
        members = np.asarray(g.ranks, np.int64)
        had = members[old_holds[members]]
        box = (
            np.array(
                [
                    old_rects[had, 0].min(),
                    old_rects[had, 1].max(),
                    old_rects[had, 2].min(),
                    old_rects[had, 3].max(),
                ]
            )
            if had.size
            else np.zeros(4, np.int64)
        )
        held.finish[members] = starts[gi] + work[members]
        held.holds[members] = False
        for j, r in enumerate(members[: g.keepers]):
            held.holds[r] = had.size > 0
            held.rects[r] = box
            held.lo[r], held.hi[r] = g.bounds[j], g.bounds[j + 1]
    if not interlace:  # frame order: a piece's rows bound what it can hold
        k = pairs.kept
        held.rects[k, 2] = np.maximum(held.rects[k, 2], held.lo[k] // width)
        held.rects[k, 3] = np.minimum(held.rects[k, 3], (held.hi[k] + width - 1) // width)


def predict(
    schedule: Schedule,
    footprints: Footprints,
    costs: PixelCosts,
    network: Network,
    bytes_per_pixel: float,
    interlace: bool = False,
) -> Prediction:
    """Play ``schedule`` over ``footprints`` (see the module docstring)."""
    ranks = schedule.ranks
    if footprints.rects.shape != (ranks, 4) or footprints.pixels != schedule.pixels:
        raise ValueError("footprints do not match the schedule's ranks and pixels")
    width = footprints.width
    order, inverse = row_order(footprints.height, interlace)
    held = _Holdings.start(footprints, costs.encode)
    encode = float(held.finish.max())
    sent, received = np.zeros(ranks), np.zeros(ranks)
    messages = np.zeros(ranks, np.int64)
    coords = network.node_coordinates(ranks) if network.torus is not None else None
    nodes = int(np.prod(network.torus)) if network.torus is not None else ranks
    rounds = []
    for groups in schedule.rounds:
        if not groups:
            continue
        pairs = _Pairs.of(groups)
        s, kp = pairs.senders, pairs.keepers
        counts = np.empty(len(s), np.int64)
        runs = np.empty(len(s), np.int64)  # one run of active pixels per row slot that has any
        _pair_kernel(
            held.rects,
            held.lo,
            held.hi,
            held.holds,
            s,
            pairs.piece_lo,
            pairs.piece_hi,
            width,
            order,
            inverse,
            counts,
            runs,
        )
        wire = s != kp
        msg_bytes = np.where(wire, counts * bytes_per_pixel + runs * RUN_BYTES + MESSAGE_HEADER_BYTES, 0.0)
        send_b, recv_b = np.bincount(s, msg_bytes, ranks), np.bincount(kp, msg_bytes, ranks)
        send_m, recv_m = np.bincount(s[wire], minlength=ranks), np.bincount(kp[wire], minlength=ranks)
        recv_px = np.bincount(kp[wire], counts[wire], ranks)
        sent += send_b
        received += recv_b
        messages += send_m

        contention = 0.0
        if coords is not None and wire.any():
            hops = _torus_hops(coords, network.torus, s[wire], kp[wire])
            load = (msg_bytes[wire, None] * hops).sum(axis=0)  # byte-hops per dimension
            contention = float((load / (2 * nodes * network.bandwidth)).max())
        partners = np.maximum(send_m, recv_m)
        comm = network.latency * partners + np.maximum(
            np.maximum(send_b, recv_b) / network.rank_bandwidth(partners), contention
        )
        work = comm + costs.merge * _merge_walk(counts, kp, pairs.piece_hi - pairs.piece_lo, ranks)

        before = float(held.finish.max())
        _hand_over(held, groups, pairs, work, width, interlace)
        rounds.append(
            Round(float(held.finish.max()) - before, float(msg_bytes.sum()), contention, recv_px, pairs.kept)
        )
    composite = float(held.finish.max())

    owners = np.array([p[0] for p in schedule.pieces if p[0] != 0], np.int64)
    gather = 0.0
    if owners.size:
        held_px = count_in_range(held.rects[owners], held.lo[owners], held.hi[owners], width, order, inverse)
        held_px[~held.holds[owners]] = 0
        gather_bytes = float(held_px.sum()) * bytes_per_pixel + owners.size * MESSAGE_HEADER_BYTES
        root_bandwidth = float(network.rank_bandwidth(np.array([owners.size]))[0])
        gather = network.latency * owners.size + gather_bytes / root_bandwidth
    gather += costs.decode * schedule.pixels
    return Prediction(encode, composite, gather, tuple(rounds), sent, received, messages)


def _merge_walk(counts: np.ndarray, keepers: np.ndarray, piece_px: np.ndarray, ranks: int) -> np.ndarray:
    """Per rank: pixels walked by merging its pieces pairwise in member order (``counts`` per pair,
    pairs grouped by keeper in member order): every merge reads the accumulated image (at most the
    piece) and the incoming one."""
    out = np.zeros(ranks)
    _merge_walk_kernel(counts.astype(np.int64), keepers.astype(np.int64), piece_px.astype(np.int64), out)
    return out


@nb.njit(cache=True, nogil=True)
def _merge_walk_kernel(counts, keepers, piece_px, out):
    i = 0
    n = counts.shape[0]
    while i < n:
        k = keepers[i]
        acc = counts[i]
        j = i + 1
        while j < n and keepers[j] == k:
            out[k] += min(acc, piece_px[j]) + counts[j]
            acc = min(acc + counts[j], piece_px[j])
            j += 1
        i = j
