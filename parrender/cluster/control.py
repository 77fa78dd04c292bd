"""The control messages of a cluster run, each received before a deadline (MPI detects no failure).

Per frame rank 0 sends every rank a command (``Frame``: the frame's number and camera, and the
tasks' shares when the load equalizer between ranks moved them, ``cluster.balance``; or ``Stop``)
and every rank answers with a ``Status`` (its part rendered, with its figures); before the first
frame rank 0 may send a ``Watch`` (where its host's watcher listens: ``cluster.watch``). A message that is
not there by its deadline raises :class:`RankTimeout` naming the rank it waited for; the caller
stops its own part and aborts the job (``comm.abort``), so a rank that died or hangs ends the run
within the timeout instead of leaving the others blocked for ever.

Messages are JSON (never pickles: nothing in the package unpickles) in fixed-size buffers, so that
each is one non-blocking ``Irecv`` into a buffer posted in advance and polled (``Test``) against
the deadline. Compositing itself (the
strategies' blocking sends and receives) runs under a :class:`Watchdog` with the same timeout.
"""

from __future__ import annotations

import dataclasses
import json
import os
import threading
import time
from dataclasses import dataclass, field

import numpy as np

MESSAGE_BYTES = 16384
"""Room for one control message as JSON (a camera, or a rank's figures for a frame)."""
TAG_FRAME = 30001
TAG_STATUS = 30002
POLL_MIN_S = 2e-5
POLL_MAX_S = 1e-3


class RankTimeout(RuntimeError):
    """A rank did not send what it had to within the frame timeout; the message names it."""


class RankTerminated(RuntimeError):
    """Rank 0 heard from another rank that it received SIGTERM (its ``Status`` says ``terminated``)."""


class StopRequested(RuntimeError):
    """A rank other than 0 received SIGTERM while it waited for rank 0's next command."""


@dataclass(frozen=True)
class Frame:
    """Rank 0's command: render frame ``number`` (``measured``: it counts; warm-up frames do not)."""

    number: int
    camera: object
    measured: bool
    shares: tuple | None = (
        None  # every task's Share from this frame on (the load equalizer moved them); None: as before
    )


@dataclass(frozen=True)
class Stop:
    """Rank 0's command: the run is over (``interrupted``: by Ctrl-C)."""

    interrupted: bool = False


@dataclass(frozen=True)
class Watch:
    """Rank 0's note, once before the frames: its host's watcher listens at ``address``
    (``cluster.watch``), where a rank says a word before it ends knowingly."""

    address: str


@dataclass
class Status:
    """A rank's answer: frame ``number`` rendered; its part's figures and the previous frame's compositing."""

    rank: int
    number: int
    render_s: float = 0.0
    depth_s: float = 0.0
    previous_composite: object = None  # the CompositeStats of the frame before (None for the first)
    info: dict = field(default_factory=dict)  # start-up figures, sent with the first status
    terminated: bool = False  # the rank received SIGTERM: rank 0 is to write what it has and end the job


def _encode(message) -> dict:
    """A control message as plain JSON data."""
    if isinstance(message, Frame):
        return {
            "kind": "frame",
            "number": message.number,
            "measured": message.measured,
            "camera": dataclasses.asdict(message.camera),
            "shares": None if message.shares is None else [dataclasses.asdict(s) for s in message.shares],
        }
    if isinstance(message, Stop):
        return {"kind": "stop", "interrupted": message.interrupted}
    if isinstance(message, Watch):
        return {"kind": "watch", "address": message.address}
    previous = message.previous_composite
    return {
        "kind": "status",
        "rank": message.rank,
        "number": message.number,
        "render_s": message.render_s,
        "depth_s": message.depth_s,
        "info": message.info,
        "previous_composite": None if previous is None else dataclasses.asdict(previous),
        "terminated": message.terminated,
    }


def _tuples(fields: dict) -> dict:
    """JSON lists back to the tuples of a frozen dataclass's fields."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}


def _decode(data: dict):
    """The control message of ``_encode``'s data."""
    if data["kind"] == "frame":
        from parrender.render.camera import Camera

        camera = Camera(**_tuples(data["camera"]))
        shares = data.get("shares")
        if shares is not None:
            from parrender.decomp.share import Share

            shares = tuple(Share(**_tuples(s)) for s in shares)
        return Frame(data["number"], camera, data["measured"], shares)
    if data["kind"] == "stop":
        return Stop(data["interrupted"])
    if data["kind"] == "watch":
        return Watch(str(data["address"]))
    from parrender.cluster.compositing.image import CompositeStats

    previous = data["previous_composite"]
    return Status(
        data["rank"],
        data["number"],
        data["render_s"],
        data["depth_s"],
        None if previous is None else CompositeStats(**previous),
        data["info"],
        bool(data.get("terminated", False)),
    )


def _pack(message, buf: np.ndarray) -> np.ndarray:
    data = json.dumps(_encode(message)).encode()
    if len(data) + 8 > buf.size:
        raise ValueError(f"control message of {len(data)} bytes exceeds {buf.size - 8}")
    buf[:8] = np.frombuffer(np.int64(len(data)).tobytes(), np.uint8)
    buf[8 : 8 + len(data)] = np.frombuffer(data, np.uint8)
    return buf


def _unpack(buf: np.ndarray):
    n = int(buf[:8].view(np.int64)[0])
    return _decode(json.loads(buf[8 : 8 + n].tobytes()))


class Control:
    """Deadline-guarded control messages over an mpi4py communicator (``MPICommunicator.mpi_comm``)."""

    def __init__(self, mpi_comm, timeout_s: float):
        self.comm = mpi_comm
        self.rank = mpi_comm.Get_rank()
        self.size = mpi_comm.Get_size()
        self.timeout_s = float(timeout_s)
        self._out = np.zeros(MESSAGE_BYTES, np.uint8)
        self._in = [np.zeros(MESSAGE_BYTES, np.uint8) for _ in range(self.size)]
        self.stop_requested = False  # set by a SIGTERM handler: a wait for a command ends (StopRequested)

    def _wait(self, requests: dict, what: str, stoppable: bool = False) -> None:
        """Poll ``{rank: request}`` until all complete; ``RankTimeout`` naming the missing ranks at the
        deadline; with ``stoppable``, ``StopRequested`` as soon as ``stop_requested`` is set."""
        deadline = time.monotonic() + self.timeout_s
        pause = POLL_MIN_S
        pending = dict(requests)
        while pending:
            for rank in [r for r, req in pending.items() if req.Test()]:
                del pending[rank]
            if not pending:
                return
            if stoppable and self.stop_requested:
                for req in pending.values():
                    req.Cancel()
                raise StopRequested(f"{what}: stopped by SIGTERM")
            if time.monotonic() > deadline:
                for req in pending.values():
                    req.Cancel()
                late = sorted(pending)
                names = ", ".join(map(str, late))
                raise RankTimeout(
                    f"rank {names} sent no {what} within {self.timeout_s:g} s "
                    f"(it died or hangs; cluster.frame_timeout_s)"
                )
            time.sleep(pause)
            pause = min(POLL_MAX_S, pause * 2)

    def command(self, message) -> None:
        """Rank 0: send ``message`` (a ``Frame``, ``Stop`` or ``Watch``) to every other rank."""
        _pack(message, self._out)
        requests = [self.comm.Isend(self._out, dest=r, tag=TAG_FRAME) for r in range(1, self.size)]
        for req in requests:  # a small message is buffered eagerly: this returns at once
            req.Wait()

    def next_command(self):
        """Other ranks: rank 0's next command, before the deadline."""
        buf = self._in[0]
        self._wait({0: self.comm.Irecv(buf, source=0, tag=TAG_FRAME)}, "frame command", stoppable=True)
        return _unpack(buf)

    def report_terminated(self, rank: int) -> list:
        """Other ranks, after SIGTERM: tell rank 0 in place of the next status, and take the command
        rank 0 may be sending meanwhile (a large message waits for its receive: without one, rank 0
        would block in ``command`` and never read the status). Returns the pending requests: the
        caller polls nothing and waits for rank 0 to end the job."""
        _pack(Status(rank, -1, terminated=True), self._out)
        return [
            self.comm.Irecv(self._in[0], source=0, tag=TAG_FRAME),
            self.comm.Isend(self._out, dest=0, tag=TAG_STATUS),
        ]

    def report(self, status: Status) -> None:
        """Other ranks: send this rank's status to rank 0."""
        _pack(status, self._out)
        self.comm.Isend(self._out, dest=0, tag=TAG_STATUS).Wait()

    def statuses(self, number: int) -> dict[int, Status]:
        """Rank 0: every other rank's status for frame ``number``, before the deadline."""
        requests = {r: self.comm.Irecv(self._in[r], source=r, tag=TAG_STATUS) for r in range(1, self.size)}
        self._wait(requests, f"status for frame {number}")
        statuses = {r: _unpack(self._in[r]) for r in requests}
        stopped = sorted(r for r, status in statuses.items() if status.terminated)
        if stopped:
            raise RankTerminated(f"rank {', '.join(map(str, stopped))} received SIGTERM")
        return statuses


class Watchdog:
    """Calls ``expire(label)`` from a thread when an armed phase lasts longer than ``timeout_s``.

    The strategies' sends and receives block in MPI, where no Python signal or exception reaches
    them; the watchdog's thread can still stop the rank's part and ``MPI_Abort`` the job.
    """

    def __init__(self, timeout_s: float, expire):
        self.timeout_s = float(timeout_s)
        self._expire = expire
        self._lock = threading.Condition()
        self._armed: tuple[float, str] | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="parrender-watchdog", daemon=True)
        self._thread.start()

    def arm(self, label: str) -> None:
        """Start timing a phase called ``label``."""
        with self._lock:
            self._armed = (time.monotonic() + self.timeout_s, label)
            self._lock.notify()

    def disarm(self) -> None:
        """The phase finished in time."""
        with self._lock:
            self._armed = None

    def close(self) -> None:
        """Stop the thread."""
        with self._lock:
            self._closed = True
            self._lock.notify()
        self._thread.join(timeout=1.0)

    def _run(self) -> None:
        with self._lock:
            while not self._closed:
                if self._armed is None:
                    self._lock.wait()
                    continue
                deadline, label = self._armed
                left = deadline - time.monotonic()
                if left > 0:
                    self._lock.wait(left)
                    continue
                break
            else:
                return
        try:
            self._expire(label)
        finally:
            os._exit(2)  # expire aborts the job; should it return, this rank must not go on
