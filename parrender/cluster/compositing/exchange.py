"""The one executor of every strategy's :class:`~base.Schedule` on a :class:`~parrender.cluster.comm.Communicator`.

Per round a rank splits its sparse image at its group's bounds, starts sending every piece to the
member that keeps it (non-blocking, so no pair of ranks waits on each other), receives its own piece
from every other member and merges them in member order; then the final owners send their pieces to
root, which writes them into the frame. Everything on the wire is a sparse image (``sparse``), or, for
a lossy colour transfer, the gather's JPEG piece (``lossy``).
"""

from __future__ import annotations

import time

import numpy as np

from parrender import knobs
from parrender.cluster import sparse
from parrender.cluster.comm import Communicator, Request
from parrender.cluster.compositing.image import CompositeStats, RankImage
from parrender.cluster.compositing.lossy import decode_piece, encode_piece
from parrender.cluster.compositing.schedule import Schedule

ROUND_TAG = 7100
"""Tag of round i's pieces: ``ROUND_TAG + i`` (a pair of ranks meets at most once per round)."""
GATHER_TAG = 7099
"""Tag of the final pieces sent to root."""


def run(
    comm: Communicator,
    image: RankImage,
    sched: Schedule,
    name: str,
    root: int = 0,
    color_transfer: str | None = None,
    out: np.ndarray | None = None,
    interlace: bool = False,
) -> tuple[np.ndarray | None, CompositeStats]:
    """Run ``sched`` for this rank's ``image``; root returns the frame (see ``Strategy.composite``)."""
    transfer = knobs.BY_NAME["color_transfer"].default if color_transfer is None else color_transfer
    try:
        knobs.BY_NAME["color_transfer"].check(transfer)
    except ValueError as exc:
        raise ValueError(f"color_transfer: {exc}") from None
    if not 0 <= root < comm.size:
        raise ValueError(f"root {root} is not a rank of {comm.size}")
    if out is not None and (out.shape != image.shape or out.dtype != np.uint32 or not out.flags.c_contiguous):
        raise ValueError(f"out must be a C-contiguous {image.shape} uint32 array")
    t_start = time.perf_counter()
    me = comm.rank
    stats = CompositeStats(
        rank=me,
        strategy=name,
        ranks=comm.size,
        raw_bytes=image.raw_bytes,
        rounds=len(sched.rounds),
        color_transfer=transfer,
    )
    h, w = image.shape

    t0 = time.perf_counter()
    order = sparse.interlace_order(h) if interlace else None
    held = sparse.encode(image.color, image.depth, image.roi, row_order=order)
    stats.encode_s = time.perf_counter() - t0
    stats.encoded_bytes = held.nbytes
    stats.active_pixels = held.active

    for index in range(len(sched.rounds)):
        group = sched.group_of(index, me)
        if group is None or held is None:
            continue
        tag = ROUND_TAG + index
        pos = group.ranks.index(me)
        t0 = time.perf_counter()
        parts = sparse.split(held, group.bounds)
        stats.merge_s += time.perf_counter() - t0
        requests: list[Request] = []
        for j in range(group.keepers):
            dest = group.ranks[j]
            if dest != me:
                data = parts[j].to_bytes()
                requests.append(comm.isend_bytes(data, dest, tag))
                stats.bytes_sent += data.size
                stats.messages += 1
        if pos < group.keepers:
            acc = None
            for member in group.ranks:
                if member == me:
                    piece = parts[pos]
                else:
                    t0 = time.perf_counter()
                    data = comm.recv_bytes(member, tag)
                    stats.wait_s += time.perf_counter() - t0
                    stats.bytes_received += len(data)
                    piece = _received(data, group.bounds[pos], group.bounds[pos + 1], member)
                t0 = time.perf_counter()
                acc = piece if acc is None else sparse.merge(acc, piece)
                stats.merge_s += time.perf_counter() - t0
            held = acc
        else:
            held = None
        t0 = time.perf_counter()
        for req in requests:
            req.wait()
        stats.wait_s += time.perf_counter() - t0

    frame = _gather(comm, held, sched, root, image, transfer, stats, w, out if order is None else None)
    if frame is not None and order is not None:
        t0 = time.perf_counter()
        target = np.empty(image.shape, np.uint32) if out is None else out
        target[order] = frame  # the interlaced rows back in frame order
        frame = target
        stats.decode_s += time.perf_counter() - t0
    stats.seconds = time.perf_counter() - t_start
    return frame, stats


def _gather(
    comm: Communicator,
    held,
    sched: Schedule,
    root: int,
    image: RankImage,
    transfer: str,
    stats: CompositeStats,
    width: int,
    out: np.ndarray | None,
) -> np.ndarray | None:
    me = comm.rank
    quality = knobs.JPEG_QUALITY.get(transfer)
    if me != root:
        if held is not None:
            data = (
                held.to_bytes() if quality is None else encode_piece(held, width, image.background, quality)
            )
            t0 = time.perf_counter()
            comm.send_bytes(data, root, GATHER_TAG)  # blocks until root takes it (rendezvous)
            stats.wait_s += time.perf_counter() - t0
            stats.gather_bytes_sent += len(data)
            stats.gather_messages += 1
        return None
    frame = np.empty(image.shape, np.uint32) if out is None else out
    for owner, start, end in sched.pieces:
        if owner == me:
            t0 = time.perf_counter()
            sparse.decode_into(held, frame, image.background)
            stats.decode_s += time.perf_counter() - t0
            continue
        t0 = time.perf_counter()
        data = comm.recv_bytes(owner, GATHER_TAG)
        stats.wait_s += time.perf_counter() - t0
        stats.gather_bytes_received += len(data)
        t0 = time.perf_counter()
        if quality is None:
            sparse.decode_into(_received(data, start, end, owner), frame, image.background)
        else:
            piece_start, piece_end = decode_piece(data, frame, image.background)
            if (piece_start, piece_end) != (start, end):
                raise ValueError(
                    f"rank {owner} sent pixels [{piece_start}, {piece_end}), expected [{start}, {end})"
                )
        stats.decode_s += time.perf_counter() - t0
    return frame


def _received(data, start: int, end: int, source: int) -> sparse.SparseImage:
    """A received piece, checked before any kernel trusts its runs (ValueError naming the sender)."""
    piece = sparse.SparseImage.from_bytes(data)
    if (piece.start, piece.end) != (start, end):
        raise ValueError(f"rank {source} sent pixels [{piece.start}, {piece.end}), expected [{start}, {end})")
    try:
        piece.check()
    except ValueError as exc:
        raise ValueError(f"rank {source}: {exc}") from None
    return piece
