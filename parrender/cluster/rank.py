"""The frame loop every rank of a cluster run executes (see ``cluster.control`` for the messages).

Rank 0 drives: per frame it sends the camera to every rank, renders its own part, waits (with a
deadline) for every rank's status, then all ranks composite with the configured strategy and rank 0
keeps the frame. The other ranks wait (with a deadline) for the command, render their part, report,
composite. Each status carries the previous frame's compositing figures, so rank 0 ends with every
rank's figures of every frame without an extra round.

Any failure stops this rank's part (its workers and shared memory) first and then aborts the whole
job with one line naming the rank (``MPI_Abort``: the only way to end ranks blocked in MPI calls):
a rank whose part raised reports itself; a rank that hangs is named by the rank that waited for it
(``RankTimeout``), or, inside compositing, by the watchdog. A rank killed by a signal is named by
rank 0's watcher (``cluster.watch``): MPICH's hydra SIGKILLs the others within milliseconds, before
any deadline; every rank therefore tells the watcher when it ends knowingly.

SIGTERM (what ``timeout`` and batch schedulers send; MPICH's mpiexec passes it on to every rank)
ends the job with status 143 after rank 0 has written what was measured, whichever rank gets it:
rank 0 stops at once (as on Ctrl-C), writes, and aborts the job with 143; any other rank finishes
the frame it is in, tells rank 0 in place of its next status (``Status.terminated``), and waits for
rank 0 to do the same (ending the job itself with 143 only if rank 0 does not within the frame
timeout plus ``TERMINATE_GRACE_S``). Ctrl-C is rank 0's alone (the others ignore SIGINT).
"""

from __future__ import annotations

import dataclasses
import os
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field

from parrender.cluster.control import (
    Control,
    Frame,
    RankTerminated,
    RankTimeout,
    Status,
    Stop,
    StopRequested,
    Watch,
    Watchdog,
)
from parrender.cluster.faults import check_rank_fault, rank_fault
from parrender.cluster.watch import join, leave, say, start_watcher

INTERRUPTED_EXIT = 130
TERMINATED_EXIT = 143
FAILED_EXIT = 2
TERMINATE_GRACE_S = 10.0
"""A rank other than 0 that received SIGTERM waits this long past the frame timeout for rank 0 to
write its results and end the job, before it ends the job itself."""


@dataclass
class RankFrameStats:
    """One rank's figures for one frame (seconds; bytes as on the wire)."""

    rank: int
    render_s: float = 0.0
    depth_s: float = 0.0
    composite: object = None  # cluster.compositing.CompositeStats


@dataclass
class ClusterFrame:
    """One measured frame as rank 0 saw it: wall time, its own waits, and every rank's figures."""

    index: int
    wall: float
    render: float  # rank 0's own part
    status_wait: float  # rank 0 waiting for the other ranks' parts after its own
    composite: float  # the strategy's call on rank 0
    ranks: list[RankFrameStats] = field(default_factory=list)
    shares: tuple | None = None  # every task's Share this frame, when the load equalizer moves them


@dataclass
class ClusterRun:
    """What a run measured on rank 0 (the other ranks return an empty one)."""

    frames: list[ClusterFrame] = field(default_factory=list)
    rank_info: list[dict] = field(default_factory=list)  # per rank: part kind, tasks, start-up, workers
    complete: bool = False
    interrupted: bool = False


class RankLoop:
    """One rank's side of a run: ``comm`` (a ``Communicator`` over MPI), its ``PartRenderer`` (started),
    the strategy and its options, and the frame timeout; on rank 0 ``balancer`` (a
    ``cluster.balance.RankBalancer``, None: the shares stay) moves the tasks' shares between frames."""

    def __init__(
        self,
        comm,
        renderer,
        strategy,
        options: dict,
        timeout_s: float,
        startup_timeout_s: float,
        balancer=None,
    ):
        self.comm = comm
        self.rank = comm.rank
        self.size = comm.size
        self.renderer = renderer
        self.strategy = strategy
        self.options = options
        self.control = Control(comm.mpi_comm, timeout_s)
        self.startup_timeout_s = startup_timeout_s
        self.fault = rank_fault()
        self.watchdog = Watchdog(timeout_s, self._watchdog_expired)
        self.balancer = balancer
        self.terminated = False  # SIGTERM reached this rank, or (rank 0) another rank said so

    # -- failure ---------------------------------------------------------------------------------

    @classmethod
    def for_setup(cls, config, setup) -> RankLoop:
        """The loop of a started rank (``cluster.launch.ClusterSetup``) under ``config``: its timeouts,
        and on rank 0 the load equalizer between ranks where a compound balances."""
        from parrender.cluster.balance import balancer_for

        return cls(
            setup.comm,
            setup.renderer,
            setup.strategy,
            setup.options,
            config.cluster.frame_timeout_s,
            config.engine.startup_timeout_s,
            balancer=balancer_for(config, setup),
        )

    def fail(self, message: str, code: int = FAILED_EXIT) -> None:
        """Stop this rank's part, then end every rank with ``code`` after printing ``message``."""
        say("abort")  # first: the watcher then knows that the ranks ending after this are hydra's cleanup
        self.renderer.close()
        if message:
            self.comm.abort(code, f"parrender: error: {message}")
        else:
            sys.stderr.flush()
            self.comm.mpi_comm.Abort(code)

    def _watchdog_expired(self, label: str) -> None:
        self.fail(
            f"rank {self.rank}: {label} did not finish within {self.watchdog.timeout_s:g} s "
            "(a rank stopped during compositing; cluster.frame_timeout_s)"
        )

    def _composite(self, image, number: int):
        self.watchdog.arm(f"compositing frame {number}")
        try:
            return self.strategy.composite(self.comm, image, root=0, **self.options)
        except KeyboardInterrupt:
            raise
        except Exception as exc:  # noqa: BLE001 - the others are inside the same collective: end them all
            self.fail(f"rank {self.rank}: compositing frame {number}: {exc}")
        finally:
            self.watchdog.disarm()

    def _render(self, camera, number: int, shares=None):
        try:
            check_rank_fault(self.fault, self.rank, number)
            if shares is not None:
                self.renderer.apply_shares(shares)
            return self.renderer.render(camera)
        except KeyboardInterrupt:
            raise
        except Exception as exc:  # noqa: BLE001 - any failure of the part ends the job, naming this rank
            self.fail(
                f"rank {self.rank}: frame {number}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
            )

    def _startup_info(self) -> dict:
        part = self.renderer.part
        return {
            "rank": self.rank,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "kind": part.kind,
            "tasks": list(part.tasks),
            "startup_s": self.renderer.startup_s,
            "workers": len(self.renderer.worker_pids),
            "worker_pids": self.renderer.worker_pids,
        }

    # -- rank 0 ----------------------------------------------------------------------------------
    def drive(
        self,
        frames: int,
        warmup: int,
        camera_at,
        on_image=None,
        progress=None,
        *,
        label: str = "",
        announce: bool = True,
        slowdown: float = 0.0,
    ) -> ClusterRun:
        """Rank 0: run ``warmup`` then ``frames`` frames; ``on_image(index, frame)`` sees each measured
        (H, W) uint32 frame. Ctrl-C ends the run early (``interrupted``); the caller then calls
        :meth:`end_interrupted` once it has written what was measured. ``label`` prefixes the
        progress line (``round 2/3``); ``announce``: print the line mapping ranks to pids (a repeated
        run prints it in its first round only: the ranks stay the same processes). ``slowdown``: the
        planted-slowdown test aid (``measure.benchmark.planted_slowdown``), that share of each frame's
        time slept inside its measured wall time."""
        run = ClusterRun()
        prefix = f"{label} " if label else ""
        restore = _take_sigterm(self._rank0_sigterm)
        try:
            self.control.timeout_s, timeout = self.startup_timeout_s, self.control.timeout_s
            statuses = self.control.statuses(-1)
            self.control.timeout_s = timeout
            run.rank_info = [self._startup_info()] + [statuses[r].info for r in sorted(statuses)]
            # MPI launchers report a vanished rank by its pid and host: this line says which rank that was
            if announce:
                print(
                    "parrender: cluster: "
                    + ", ".join(f"rank {i['rank']} = pid {i['pid']} on {i['host']}" for i in run.rank_info),
                    file=sys.stderr,
                    flush=True,
                )
            watcher = start_watcher(run.rank_info)
            if watcher is not None:
                self.control.command(Watch(watcher))
            previous: ClusterFrame | None = None
            for number in range(warmup + frames):
                measured = number >= warmup
                index = number - warmup
                if progress is not None:
                    progress.update(
                        prefix + ("frames " if measured else "warm-up"),
                        index if measured else number,
                        frames if measured else warmup,
                    )
                camera = camera_at(index)
                t0 = time.perf_counter()
                shares = None if self.balancer is None else self.balancer.take()
                self.control.command(Frame(number, camera, measured, shares))
                image = self._render(camera, number, shares)
                t1 = time.perf_counter()
                statuses = self.control.statuses(number)
                t2 = time.perf_counter()
                out, stats = self._composite(image, number)
                t3 = time.perf_counter()
                end = t3
                if slowdown:
                    time.sleep(slowdown * (t3 - t0))
                    end = time.perf_counter()
                if previous is not None:
                    for r, status in statuses.items():
                        previous.ranks[r].composite = status.previous_composite
                mine = self.renderer.last
                record = ClusterFrame(
                    index,
                    end - t0,
                    t1 - t0,
                    t2 - t1,
                    t3 - t2,
                    [RankFrameStats(0, mine.render, mine.depth, stats)]
                    + [
                        RankFrameStats(r, statuses[r].render_s, statuses[r].depth_s) for r in sorted(statuses)
                    ],
                )
                if self.balancer is not None:  # the next frame's shares, from this one's render times
                    record.shares = self.balancer.shares
                    self.balancer.observe({r.rank: r.render_s for r in record.ranks})
                previous = record if measured else None
                if measured:
                    run.frames.append(record)
                    if on_image is not None:
                        on_image(index, out)
            self.control.command(Stop())
            statuses = self.control.statuses(warmup + frames)
            if previous is not None:
                for r, status in statuses.items():
                    previous.ranks[r].composite = status.previous_composite
            run.complete = True
            leave()  # the ranks end now, knowingly (after Ctrl-C, end_interrupted says so instead)
        except KeyboardInterrupt:
            run.interrupted = True
        except RankTerminated:  # another rank received SIGTERM: end as if this one had
            run.interrupted = self.terminated = True
        except RankTimeout as exc:
            self.fail(str(exc))
        finally:
            restore()
            if progress is not None:
                progress.clear()
        # the frame whose compositing was cut short has no figures from the others: drop it
        if run.interrupted and run.frames and any(r.composite is None for r in run.frames[-1].ranks):
            run.frames.pop()
        self.watchdog.close()
        return run

    def end_interrupted(self) -> None:
        """After Ctrl-C or SIGTERM: stop this rank's part, then end every rank (those blocked in MPI
        included) with 130, or 143 after SIGTERM to any rank (said as ``parrender: terminated``)."""
        if self.terminated:
            print("parrender: terminated", file=sys.stderr, flush=True)
        self.fail("", TERMINATED_EXIT if self.terminated else INTERRUPTED_EXIT)

    def _rank0_sigterm(self, previous, signum, frame) -> None:
        self.terminated = True
        if callable(previous):
            previous(signum, frame)  # the command line's handler: KeyboardInterrupt, and 143 noted
        raise KeyboardInterrupt

    def _follower_sigterm(self, previous, signum, frame) -> None:
        self.terminated = self.control.stop_requested = True  # acted on between frames (follow)

    def _hand_over_termination(self) -> None:
        """A rank other than 0 received SIGTERM: tell rank 0 in place of a status, then wait for it to
        write its results and end every rank; end them itself if rank 0 does not in time."""
        requests = self.control.report_terminated(self.rank)
        deadline = time.monotonic() + self.control.timeout_s + TERMINATE_GRACE_S
        while time.monotonic() < deadline:  # rank 0's MPI_Abort ends this process during the wait
            for request in requests:
                request.Test()  # progress for the sends and receives under way
            time.sleep(0.01)
        self.fail("", TERMINATED_EXIT)

    # -- other ranks -----------------------------------------------------------------------------
    def follow(self) -> int:
        """Every rank but 0: serve rank 0's commands until it stops the run; the exit status.

        Ctrl-C is left to rank 0: it reaches every rank of the launcher's process group at once, and
        rank 0 must write what was measured before it ends the others (``end_interrupted``)."""
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        restore = _take_sigterm(self._follower_sigterm)
        try:
            self.control.report(Status(self.rank, -1, info=self._startup_info()))
            previous = None
            while True:
                if self.control.stop_requested:
                    raise StopRequested("SIGTERM between frames")
                command = self.control.next_command()
                if isinstance(command, Watch):
                    join(command.address, self.rank)
                    continue
                if isinstance(command, Stop):
                    self.control.report(Status(self.rank, -1, previous_composite=previous))
                    leave()
                    break
                image = self._render(command.camera, command.number, command.shares)
                mine = self.renderer.last
                self.control.report(Status(self.rank, command.number, mine.render, mine.depth, previous))
                _, stats = self._composite(image, command.number)
                previous = dataclasses.replace(stats) if stats is not None else None
        except StopRequested:
            self._hand_over_termination()
        except KeyboardInterrupt:
            self.fail("", INTERRUPTED_EXIT)
        except RankTimeout as exc:
            self.fail(f"rank {self.rank}: {exc}")
        finally:
            restore()
        self.watchdog.close()
        return 0


def _take_sigterm(handler):
    """Route SIGTERM to ``handler(previous, signum, frame)`` (``previous``: the handler it replaces)
    while a run's frames go; returns what puts ``previous`` back. Off the main thread: nothing."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, lambda signum, frame: handler(previous, signum, frame))
    return lambda: signal.signal(signal.SIGTERM, previous)
