"""The failure policy, on top of a transport's events: deadlines, ``fail`` or ``restart``.

Under ``on_worker_failure = "fail"`` a worker that dies, reports an error or misses its deadline
raises ``WorkerError`` (naming the worker, its task and exit code). Under ``"restart"`` the
supervisor has the transport replace it from the same spec and sends the replacement the message
the old one failed on, while the wait for the other workers goes on: only the failed worker's
part is redone, which is correct because every worker writes only its own colour/depth slot while
drawing and only its own band of output rows while compositing, and compositing reads slots that
are complete once their reply has arrived. Past ``max_restarts`` a failure raises as under
``fail``; a failure during start-up always raises (a config naming a missing EGL device would fail
again).
"""

from __future__ import annotations

import dataclasses
import signal
import time
from collections.abc import Callable

from parrender.parallel.messages import Failed, Ready
from parrender.parallel.transport.base import STOP_GRACE_S, Died, Transport, WorkerGone


class EngineError(RuntimeError):
    """The engine cannot start or was used after closing."""


class WorkerError(EngineError):
    """A worker failed: it died, timed out, or reported an error. Names the worker and its task."""

    def __init__(self, message: str, worker: int | None = None, exitcode: int | None = None):
        super().__init__(message)
        self.worker = worker
        self.exitcode = exitcode


class Supervisor:
    """Sends, waits and recovers for one engine's workers (see the module docstring).

    ``settings`` is the config's ``EngineSettings``; ``specs`` the workers' start-up specs (a
    replacement starts from its slot's, one generation on); ``describe(index)`` names a worker and
    its task for messages.
    """

    def __init__(self, transport: Transport, settings, specs: list, describe: Callable[[int], str]):
        self.transport = transport
        self.settings = settings
        self.specs = specs
        self.describe = describe
        self.worker_info: list[dict] = []
        self.restarts = 0
        self.restart_events: list[dict] = []  # which worker, when (engine frame id), why, how long it took
        self.frame_id = 0  # the engine's current frame, for the restart events

    def start(self) -> list[dict]:
        """Start every worker and wait until each is ready; returns their ``Ready`` figures."""
        for index, spec in enumerate(self.specs):
            self.transport.start(index, spec)
        replies = self.collect(Ready, None, range(len(self.specs)), self.settings.startup_timeout_s)
        self.worker_info = [replies[i].info for i in range(len(self.specs))]
        return self.worker_info

    def deliver(self, index: int, message) -> None:
        """Send ``message``; a worker found gone is replaced first under the restart policy."""
        try:
            self._send(index, message)
        except WorkerError as exc:
            self._recover(index, str(exc), exc.exitcode)
            self._send(index, message)

    def broadcast(self, messages: dict, reply, frame_id, timeout: float) -> dict:
        """Deliver ``messages`` (worker index -> message), then collect one ``reply`` from each."""
        for index, message in messages.items():
            self.deliver(index, message)
        return self.collect(reply, frame_id, list(messages), timeout, resend=messages)

    def _send(self, index: int, message) -> None:
        try:
            self.transport.send(index, message)
        except WorkerGone as gone:
            raise WorkerError(
                f"{self.describe(index)} is gone (exit code {exit_text(gone.exitcode)})", index, gone.exitcode
            ) from None

    def _recover(self, index: int, failure: str, exitcode: int | None) -> None:
        """Replace the failed worker ``index`` when the policy allows another restart; else raise ``failure``."""
        settings = self.settings
        if settings.on_worker_failure != "restart":
            raise WorkerError(failure, index, exitcode)
        if self.restarts >= settings.max_restarts:
            raise WorkerError(
                f"{failure}; not restarted: this engine already replaced {self.restarts} "
                f"worker(s) (max_restarts = {settings.max_restarts})",
                index,
                exitcode,
            )
        t0 = time.perf_counter()
        self.restarts += 1
        spec = dataclasses.replace(self.specs[index], generation=self.specs[index].generation + 1)
        self.specs[index] = spec
        self.transport.start(index, spec)
        try:
            reply = self.collect(Ready, None, [index], settings.startup_timeout_s)
        except WorkerError as exc:
            raise WorkerError(f"{failure}; its replacement failed too: {exc}", index, exc.exitcode) from None
        self.worker_info[index] = reply[index].info
        self.restart_events.append({
            "worker": index, "frame_id": self.frame_id, "generation": spec.generation,
            "pid": self.worker_info[index].get("pid"), "failure": failure, "exitcode": exitcode,
            "restart_s": time.perf_counter() - t0,
        })  # fmt: skip

    def collect(self, reply, frame_id, indices, timeout: float, resend: dict | None = None) -> dict:
        """Wait for one ``reply`` (a message class) from each worker in ``indices``.

        A worker that dies, reports an error or misses the deadline has failed. With ``resend``
        (the message each worker was sent) ``_recover`` may replace it and the replacement gets its
        message again, with a fresh deadline; otherwise, and always during start-up,
        ``WorkerError`` is raised.
        """
        kind = reply.kind
        pending = set(indices)
        replies: dict = {}
        deadline = time.monotonic() + timeout
        of_frame = "" if frame_id is None or kind == "pong" else f" of frame {frame_id}"

        def fail(index: int, failure: str, exitcode: int | None) -> None:
            if resend is None:
                raise WorkerError(failure, index, exitcode)
            self._recover(index, failure, exitcode)
            self._send(index, resend[index])

        while pending:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                late = sorted(pending)
                names = ", ".join(self.describe(i) for i in late)
                failure = f"timed out after {timeout:g} s waiting for '{kind}'{of_frame} from {names}"
                for index in late:
                    # A hung worker would not answer "stop" either: kill it now rather than after the grace.
                    self.transport.kill(index)
                for index in late:
                    fail(index, failure, None)
                deadline = time.monotonic() + timeout
                continue
            for event in self.transport.wait(sorted(pending), remaining):
                index = event.index
                message = None if isinstance(event, Died) else event.message
                if message is not None and not isinstance(message, (Failed, reply)):
                    raise WorkerError(
                        f"{self.describe(index)} sent {message.kind!r} "
                        f"(frame {message.frame_id}) while '{kind}'{of_frame} was expected",
                        index,
                    )
                if isinstance(message, reply):
                    if frame_id is not None and message.frame_id != frame_id:
                        raise WorkerError(
                            f"{self.describe(index)} sent '{kind}' of frame {message.frame_id} "
                            f"while '{kind}'{of_frame} was expected",
                            index,
                        )
                    replies[index] = message
                    pending.discard(index)
                    continue
                # a worker exits right after reporting an error; a dead one is reaped
                exitcode = self.transport.exitcode(index, STOP_GRACE_S)
                if message is None:  # end of file or a dead process: the worker is gone
                    failure = (
                        f"{self.describe(index)} died with exit code {exit_text(exitcode)} "
                        f"while the master waited for '{kind}'{of_frame}"
                    )
                else:
                    failure = f"{self.describe(index)} {message.text} (exit code {exit_text(exitcode)})"
                fail(index, failure, exitcode)
                deadline = time.monotonic() + timeout
        return replies


def exit_text(exitcode: int | None) -> str:
    """An exit code as people read it: ``-11 (SIGSEGV)`` for a signal, ``None`` while still running."""
    if exitcode is None or exitcode >= 0:
        return str(exitcode)
    try:
        return f"{exitcode} ({signal.Signals(-exitcode).name})"
    except ValueError:
        return str(exitcode)
