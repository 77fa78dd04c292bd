"""The local transport: spawned worker processes, a duplex pipe each, and one shared-memory segment.

Workers are started with the ``spawn`` method (EGL contexts and fork do not mix), with SIGINT and
SIGTERM blocked from their first instruction on (:func:`_stop_signals_blocked_in_children`). A
worker's death shows at once: its process sentinel turns ready, and so does its pipe (end of
file), since only the worker holds the child end. The frame buffers are one anonymous segment
(``parallel.shm``) whose descriptor each worker receives at spawn. A finalizer stops every worker
and releases the segment even when the engine is dropped without ``close``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing as mp
import signal
import threading
import time
import weakref
from multiprocessing import resource_tracker
from multiprocessing.connection import wait

from parrender.parallel.messages import Stop
from parrender.parallel.shm import FrameMemory
from parrender.parallel.transport.base import STOP_GRACE_S, Died, Received, Transport, WorkerGone
from parrender.parallel.worker import worker_main

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""What a terminal (Ctrl-C) or a job scheduler sends a whole process group; the master alone acts on them."""


class LocalTransport(Transport):
    """Worker processes on this machine; see the module docstring."""

    def __init__(self):
        # These three lists are shared with the finalizer: replace items in place, never rebind them.
        self.processes: list = []
        self.conns: list = []
        self._retired: list = []  # replaced workers that would not die at once; the cleanup tries again
        self.memory: FrameMemory | None = None
        self._finalizer = None

    def open(self, layout) -> FrameMemory:
        """Create the shared segment; from now on the finalizer owns it and the workers."""
        self.memory = FrameMemory.create(layout)
        self._finalizer = weakref.finalize(
            self, _cleanup, self.processes, self.conns, self.memory, self._retired
        )
        return self.memory

    def start(self, index: int, spec) -> None:
        """Spawn a worker for ``spec`` in slot ``index`` (appended, or replacing the slot's failed one)."""
        old = self.processes[index] if index < len(self.processes) else None
        if old is not None:
            if old.is_alive():
                old.kill()  # hung, or still exiting after its error report: nothing it holds is worth waiting for
            old.join(STOP_GRACE_S)
            self.conns[index].close()
        # The kernel's parent-death signal follows the spawning *thread*: safe only from the main thread.
        spec = dataclasses.replace(
            spec,
            segment=self.memory.segment,
            die_with_spawning_thread=threading.current_thread() is threading.main_thread(),
        )
        ctx = mp.get_context("spawn")
        parent_conn, child_conn = ctx.Pipe(duplex=True)
        process = ctx.Process(
            target=worker_main, args=(spec, child_conn), name=f"parrender-worker-{index}", daemon=True
        )
        try:
            with _stop_signals_blocked_in_children():
                process.start()
        except BaseException:
            parent_conn.close()
            raise
        finally:
            child_conn.close()  # only the worker holds its end: EOF then means the worker is gone
        # The old process leaves its slot only once the new one holds it, so the cleanup sees one of them.
        if old is None:
            self.processes.append(process)
            self.conns.append(parent_conn)
            return
        self.processes[index] = process
        self.conns[index] = parent_conn
        if old.is_alive():
            self._retired.append(old)  # stuck in the kernel; the cleanup tries again
        else:
            old.close()

    def send(self, index: int, message) -> None:
        """Write ``message`` to the worker's pipe."""
        try:
            self.conns[index].send(message)
        except (BrokenPipeError, OSError):
            process = self.processes[index]
            process.join(0.5)
            raise WorkerGone(process.exitcode) from None

    def wait(self, indices, timeout: float) -> list[Received | Died]:
        """Wait on the workers' pipes and process sentinels together."""
        conns = {self.conns[i]: i for i in indices}
        sentinels = {self.processes[i].sentinel: i for i in indices}
        events: dict[int, Received | Died] = {}
        for obj in wait(list(conns) + list(sentinels), timeout=max(timeout, 0.0)):
            index = conns.get(obj, sentinels.get(obj))
            if index is None or index in events:
                continue
            # A worker may report an error and exit at once: read what its pipe holds before judging its death.
            conn = self.conns[index]
            message = None
            if conn.poll(0):
                try:
                    message = conn.recv()
                except (EOFError, OSError):
                    message = None
            events[index] = Died(index) if message is None else Received(index, message)
        return list(events.values())

    def kill(self, index: int) -> None:
        """SIGKILL the worker."""
        self.processes[index].kill()

    def exitcode(self, index: int, grace: float) -> int | None:
        """Join the worker for up to ``grace`` seconds (a dead one is reaped)."""
        process = self.processes[index]
        process.join(grace)
        return process.exitcode

    def close(self) -> None:
        """Run the finalizer now (it runs once)."""
        if self._finalizer is not None:
            self._finalizer()
        elif self.memory is not None:
            self.memory.close()


@contextlib.contextmanager
def _stop_signals_blocked_in_children():
    """Create processes with SIGINT and SIGTERM blocked from their first instruction on; defer the master's.

    Ctrl-C (and a scheduler's SIGTERM) goes to the whole process group. A spawned worker sets these
    signals aside in ``worker_main``, but only after its interpreter has started and unpickled its
    spec, which imports numpy and numba: a Ctrl-C in that second printed a ``KeyboardInterrupt``
    traceback per worker (and a SIGTERM killed the worker, which the master then reported as a
    failure). The signal mask of the forking thread survives ``fork`` and ``exec``, so blocking
    them here while a child is created makes the child hold them pending until ``worker_main``
    ignores them (which discards them) and unblocks. The master must not be interrupted in those
    moments either: ``Process.start`` writes the child's pickled spec, and a write cut short makes
    the child die on a truncated pickle. Another thread of the master can still take a signal, so
    in the main thread one is recorded and raised again once the child has its spec.

    multiprocessing's resource tracker is started first, outside the block: a spawn start launches
    it when it is not yet running, and it unblocks both signals in the calling thread afterwards
    (``SIG_UNBLOCK``, not the previous mask), which let the first worker of a process start with
    them deliverable.
    """
    resource_tracker.ensure_running()
    main = threading.current_thread() is threading.main_thread()
    deferred: list[int] = []
    previous = (
        {sig: signal.signal(sig, lambda signum, frame: deferred.append(signum)) for sig in STOP_SIGNALS}
        if main
        else {}
    )
    previous_mask = signal.pthread_sigmask(signal.SIG_BLOCK, set(STOP_SIGNALS))
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous_mask)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for sig in dict.fromkeys(deferred):
            signal.raise_signal(sig)


def _cleanup(processes: list, conns: list, memory: FrameMemory | None, retired: list = ()) -> None:
    """Stop workers politely, then terminate and kill stragglers; release the shared memory."""
    for conn in conns:
        try:
            conn.send(Stop())
        except (BrokenPipeError, OSError):
            pass
    deadline = time.monotonic() + STOP_GRACE_S
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))
    for process in processes:
        if process.is_alive():
            process.terminate()
            process.join(1.0)
        if process.is_alive():
            process.kill()
            process.join(1.0)
    for conn in conns:
        conn.close()
    for process in retired:
        process.kill()
        process.join(1.0)
    for process in list(processes) + list(retired):
        try:
            process.close()
        except ValueError:
            pass
    if memory is not None:
        memory.close()
