"""The transport interface: how the engine reaches its workers and their frame buffers.

A transport starts and replaces workers, sends them messages (``parallel.messages``), waits for
what they send back or for their death with a timeout, ends them, and owns the frame buffers
every worker renders into (``FrameMemory``). It decides nothing: the failure policy (fail or
restart, the deadlines) lives in ``parallel.supervisor``, on top of the events a transport reports.
Local processes with pipes and shared memory are one implementation (``transport.local``); one
across machines (MPI) implements the same methods.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

STOP_GRACE_S = 2.0
"""How long a worker gets to exit on its own (after ``Stop``, or after reporting a failure)."""


class WorkerGone(Exception):
    """A message could not be sent: the worker is gone (``exitcode`` as far as known)."""

    def __init__(self, exitcode: int | None):
        super().__init__(exitcode)
        self.exitcode = exitcode


@dataclass(frozen=True)
class Received:
    """Worker ``index`` sent ``message``."""

    index: int
    message: Any


@dataclass(frozen=True)
class Died:
    """Worker ``index`` is gone without a word (its process ended, or its channel closed)."""

    index: int


class Transport(ABC):
    """Workers and frame buffers, addressed by worker index."""

    @abstractmethod
    def open(self, layout) -> Any:
        """Create the frame buffers for ``layout`` (a ``BufferLayout``); returns the master's ``FrameMemory``."""

    @abstractmethod
    def start(self, index: int, spec) -> None:
        """Start worker ``index`` from ``spec`` (a ``WorkerSpec``), or replace a failed one in that slot."""

    @abstractmethod
    def send(self, index: int, message) -> None:
        """Send ``message`` to worker ``index``; ``WorkerGone`` when it is gone."""

    @abstractmethod
    def wait(self, indices, timeout: float) -> list[Received | Died]:
        """What the workers ``indices`` sent, or that they died, within ``timeout`` seconds
        (an empty list when nothing came); at most one event per worker."""

    @abstractmethod
    def kill(self, index: int) -> None:
        """End worker ``index`` now, whatever it is doing."""

    @abstractmethod
    def exitcode(self, index: int, grace: float) -> int | None:
        """Worker ``index``'s exit code once it has exited, waiting at most ``grace`` seconds (None: still running)."""

    @abstractmethod
    def close(self) -> None:
        """Stop every worker (politely, then by force) and release the frame buffers. Idempotent."""
