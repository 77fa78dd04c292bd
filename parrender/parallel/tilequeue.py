"""The tile queue's shared counter: which chunk a compound's workers draw next, and who drew which.

One small anonymous segment (``shm.Segment``, ``memfd_create``) per engine, handed to every worker
at spawn inside its ``WorkerSpec`` like the frame buffers. It holds a header (the frame id the
counter belongs to, the next chunk, the chunk count) and an owner table (one int32 per chunk: the
task that claimed it, -1 for none). The master resets it before it sends a frame's ``Draw``s (no
worker touches it between frames); the workers then claim chunks with no master round trip.

Mutual exclusion is a POSIX record lock (``fcntl.lockf``) on the segment's first bytes: record
locks belong to a *process* (not to the descriptor, which the master and every worker share
through the duplicated memfd), the kernel drops a process's locks when it ends however it ends,
and taking and releasing one is two system calls (a few microseconds against a chunk's
milliseconds of drawing). A ``multiprocessing.Lock`` was the alternative; under the spawn method it
is a named POSIX semaphore in ``/dev/shm`` that only multiprocessing's resource tracker removes, so
a SIGKILL to the process group (tracker included) would leave it behind. The lock's system calls
also order the memory accesses: what one worker wrote under the lock, the next one reads.

A claim writes the owner before it moves the counter, under the lock: a worker killed between the
two leaves the chunk unclaimed for the others, one killed after leaves it owned by its task, and
its replacement (the supervisor resends it the same ``Draw``) first adopts every chunk its task
owns in this frame (:meth:`TileQueue.adopt`) and then pulls on. So every chunk is drawn by exactly
one live worker's reply, whatever is killed.
"""

from __future__ import annotations

import fcntl
import os

import numpy as np

from parrender.balance.tiles import MAX_CHUNKS
from parrender.parallel.shm import Segment

HEADER_WORDS = 4  # frame id, next chunk, chunk count, spare
_FRAME, _NEXT, _COUNT = 0, 1, 2
NO_OWNER = -1


class TileQueue:
    """The shared counter and owner table of up to ``capacity`` chunks (see the module docstring).

    Picklable while a process is spawned (the segment's descriptor goes with it).
    """

    def __init__(self, segment: Segment, capacity: int):
        self.segment = segment
        self.capacity = int(capacity)
        self.header = np.ndarray((HEADER_WORDS,), np.int64, segment.buf, 0)
        self.owners = np.ndarray((self.capacity,), np.int32, segment.buf, HEADER_WORDS * 8)

    @classmethod
    def create(cls, capacity: int = MAX_CHUNKS) -> TileQueue:
        """A new queue of ``capacity`` chunks, owned by no one."""
        if not 1 <= capacity <= MAX_CHUNKS:
            raise ValueError(f"capacity must be in [1, {MAX_CHUNKS}], got {capacity}")
        queue = cls(Segment.create(HEADER_WORDS * 8 + 4 * capacity), capacity)
        queue.header[:] = 0
        queue.owners[:] = NO_OWNER
        return queue

    def __reduce__(self):
        return TileQueue, (self.segment, self.capacity)

    # -- master --------------------------------------------------------------------------------
    def reset(self, frame_id: int, count: int) -> None:
        """Start frame ``frame_id`` with ``count`` chunks, none claimed (master, between frames)."""
        if not 0 <= count <= self.capacity:
            raise ValueError(f"{count} chunks, the queue holds {self.capacity}")
        with self._locked():
            self.owners[:count] = NO_OWNER
            self.header[_NEXT] = 0
            self.header[_COUNT] = count
            self.header[_FRAME] = frame_id

    def owner_table(self) -> np.ndarray:
        """A copy of this frame's owners (one task index per chunk, -1: unclaimed)."""
        with self._locked():
            return self.owners[: int(self.header[_COUNT])].copy()

    # -- workers -------------------------------------------------------------------------------
    def adopt(self, task: int, frame_id: int) -> np.ndarray:
        """The chunks ``task`` already owns in frame ``frame_id`` (a predecessor's claims), in order."""
        with self._locked():
            self._check_frame(frame_id)
            count = int(self.header[_COUNT])
            return np.flatnonzero(self.owners[:count] == task).astype(np.int64)

    def claim(self, task: int, frame_id: int) -> int:
        """The next unclaimed chunk of frame ``frame_id``, now owned by ``task``; -1 when none are left."""
        with self._locked():
            self._check_frame(frame_id)
            nxt, count = int(self.header[_NEXT]), int(self.header[_COUNT])
            if nxt >= count:
                return -1
            self.owners[nxt] = task  # the owner before the counter: see the module docstring
            self.header[_NEXT] = nxt + 1
            return nxt

    def _check_frame(self, frame_id: int) -> None:
        if int(self.header[_FRAME]) != frame_id:
            raise RuntimeError(f"the tile queue holds frame {int(self.header[_FRAME])}, not frame {frame_id}")

    def _locked(self):
        return _RecordLock(self.segment)

    def close(self) -> None:
        """Drop the views and close this process's descriptor and mapping."""
        self.header = self.owners = None  # type: ignore[assignment]
        try:
            self.segment.close()
        except BufferError:
            pass


class _RecordLock:
    """An exclusive POSIX record lock on the first byte of a segment, for a ``with`` block."""

    def __init__(self, segment: Segment):
        self.fd = segment.fileno()

    def __enter__(self):
        fcntl.lockf(self.fd, fcntl.LOCK_EX, 1, 0, os.SEEK_SET)
        return self

    def __exit__(self, *exc) -> None:
        fcntl.lockf(self.fd, fcntl.LOCK_UN, 1, 0, os.SEEK_SET)
