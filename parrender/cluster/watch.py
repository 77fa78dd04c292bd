"""Naming a rank that vanished: one killed by a signal (SIGKILL, SIGSEGV, the OOM killer) says nothing.

What MPICH's hydra does then (measured with the mpich 5 wheel, hydra 5.0.2, Linux 6.18): as soon as
the dead rank's PMI socket closes, its proxy sends SIGKILL to every other rank's process group
(``kill(-pgid, SIGKILL)``, within milliseconds, no SIGTERM before it) and prints ``BAD TERMINATION
... PID 1234 ... KILLED BY SIGNAL: 9``, which names a pid only. No rank can catch a SIGKILL or outrun
it, so no rank can say which rank died. A process outside the ranks' process groups can: rank 0
starts a watcher (``python -m parrender.cluster.watch``) in a session of its own once it knows every
rank's pid and host (the start-up gather), and every rank on its host hands the watcher the read end
of a pipe whose write end only that rank holds (:func:`join`).

A rank that ends knowingly writes a word into its pipe first (:func:`say`): ``end`` at a normal exit,
``abort`` before it reports its own failure and ``MPI_Abort``s the job. A rank that vanishes closes
its pipe without a word. Which rank went first is read from the order of the pipes' events in one
epoll set (the kernel queues ready events in the order they happen, so a watcher that runs late
still reads them in order). Not from the ranks' exits (pidfds): a dying rank closes its files before
it becomes a zombie, hydra acts on the PMI socket's close, and a survivor with less to tear down was
measured gone before the victim (2 runs in 25, with 3 ranks). Files are released highest descriptor first (measured
here), so a write end placed above every descriptor the rank holds, the launcher's PMI socket
included, closes before the PMI socket does: before hydra can act at all. The first rank whose pipe
closes without a word, with no ``abort`` before it, is the one that vanished; the watcher prints one
line on rank 0's stderr and exits (after an ``abort``, or once every pipe is closed, it exits quietly).
Hydra's proxy forwards the line: it waits for every holder of the ranks' stderr pipes to close them,
so the line comes before ``mpiexec`` returns. Rank 0 waits for the watcher to be up before it tells
the others where it listens (``control.Watch``), so no rank joins a watcher that is not reading.

A rank on another host cannot hand its pipe over: where there are such ranks, the line says which
ranks ran where and that the launcher's report names the pid.
"""

from __future__ import annotations

import atexit
import fcntl
import json
import os
import secrets
import select
import socket
import subprocess
import sys

ADDRESS_PREFIX = "parrender-watch-"
"""Abstract unix socket names (no file to leave behind: the name goes with the watcher)."""
WORDS = (b"end", b"abort")
READY_S = 5.0
"""How long rank 0 waits for its watcher to be up before sending the address to the others."""

_word_fd: int | None = None  # the write end of this rank's pipe to the watcher
_end_at_exit = False


def start_watcher(rank_info: list[dict]) -> str | None:
    """Rank 0: start the watcher of the ranks on this host (``rank_info``: every rank's ``rank``,
    ``pid`` and ``host``, in rank order) and hand it this rank's pipe; the address the other ranks
    :func:`join`, or None where it cannot start (not Linux: the run goes on without it)."""
    if not hasattr(select, "epoll") or not sys.platform.startswith("linux"):
        return None
    address = ADDRESS_PREFIX + secrets.token_hex(8)
    inbox = read_end = None
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
            sock.bind("\0" + address)
            sock.setblocking(False)
            inbox = sock.detach()
        read_end = _own_pipe()
        ranks = [{key: info[key] for key in ("rank", "pid", "host")} for info in rank_info]
        table = {"inbox": inbox, "pipes": {str(read_end): rank_info[0]["rank"]}, "ranks": ranks}
        # its own session: out of the process groups hydra kills, and out of the terminal's Ctrl-C
        watcher = subprocess.Popen(
            [sys.executable, "-m", "parrender.cluster.watch", json.dumps(table)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            pass_fds=(inbox, read_end),
            start_new_session=True,
        )
        # up before any rank joins (a rank killed before the watcher reads its pipe could not be ordered)
        with watcher.stdout:
            select.select([watcher.stdout], [], [], READY_S)
    except OSError:
        return None
    finally:  # the watcher holds them now
        for fd in (inbox, read_end):
            if fd is not None:
                os.close(fd)
    return address


def join(address: str, rank: int) -> None:
    """Hand the watcher at ``address`` this rank's pipe (a rank on another host reaches no watcher:
    it is then left out, quietly)."""
    try:
        read_end = _own_pipe()
    except OSError:
        return
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as out:
            out.connect("\0" + address)
            socket.send_fds(out, [str(rank).encode()], [read_end])
    except OSError:
        pass
    finally:
        os.close(read_end)


def say(word: str) -> None:
    """Tell the watcher this rank ends knowingly (``word``: ``end`` or ``abort``); never fails."""
    if _word_fd is None:
        return
    try:
        os.write(_word_fd, word.encode())
    except OSError:
        pass


def leave() -> None:
    """This rank's run is over: say ``end`` and close its pipe (the watcher ends with the last one)."""
    global _word_fd
    if _word_fd is not None:
        say("end")
        os.close(_word_fd)
        _word_fd = None


def _own_pipe() -> int:
    """A pipe to the watcher: its read end (the caller hands it over); this process keeps the write end,
    above every descriptor it holds (see the module docstring: it must close before the PMI socket),
    closed on exec (so no child holds it), and says ``end`` there when the interpreter exits normally
    (a rank killed by a signal or ended by ``MPI_Abort`` runs no exit handler, which is the point)."""
    global _word_fd, _end_at_exit
    leave()  # a run before this one in the same process (tests run several)
    read_end, write_end = os.pipe()
    highest = max(int(fd) for fd in os.listdir("/proc/self/fd"))
    _word_fd = fcntl.fcntl(write_end, fcntl.F_DUPFD_CLOEXEC, highest + 1)
    os.close(write_end)
    if not _end_at_exit:
        atexit.register(leave)
        _end_at_exit = True
    return read_end


def vanished_line(rank: int, rank_info: list[dict]) -> str:
    """The line the watcher prints for ``rank``, first gone from its host without a word."""
    by_rank = {info["rank"]: info for info in rank_info}
    host = by_rank[rank]["host"]
    gone = f"parrender: cluster: rank {rank} (pid {by_rank[rank]['pid']} on {host})"
    elsewhere: dict[str, list[dict]] = {}
    for info in rank_info:
        if info["host"] != host:
            elsewhere.setdefault(info["host"], []).append(info)
    if not elsewhere:
        return f"{gone} ended without a word (killed by a signal?); stopping every rank"
    where = "; ".join(
        f"{other}: " + ", ".join(f"rank {i['rank']} = pid {i['pid']}" for i in infos)
        for other, infos in elsewhere.items()
    )
    return (
        f"{gone} was the first rank on {host} to end, without a word (killed by a signal, or stopped "
        f"because a rank on another host ended); ranks elsewhere, which {host} cannot watch ({where}): "
        "the launcher's report names the pid that ended first; stopping every rank"
    )


def watch(table: dict, ready=lambda: None) -> str | None:
    """The watcher's loop over the fds ``table`` names (see the module docstring), calling ``ready()``
    once it listens; the line to print for the rank that vanished, or None when every rank ended
    knowingly (or one aborted the job)."""
    epoll = select.epoll()
    inbox = socket.socket(fileno=table["inbox"])
    epoll.register(inbox.fileno(), select.EPOLLIN)
    pipes: dict[int, int] = {}

    def add(fd: int, rank: int) -> None:
        os.set_blocking(fd, False)
        pipes[fd] = rank
        epoll.register(fd, select.EPOLLIN)

    for fd, rank in table["pipes"].items():
        add(int(fd), rank)
    ready()
    ended: set[int] = set()
    while pipes:
        for fd, _ in epoll.poll():  # in the order the kernel queued them
            if fd == inbox.fileno():
                for rank, fds in _joined(inbox):
                    for extra in fds[1:]:
                        os.close(extra)
                    if fds:
                        add(fds[0], rank)
                continue
            if fd not in pipes:
                continue
            words, closed = _read(fd)
            if b"abort" in words:
                return None  # that rank reports its failure itself; the pipes closing after it are hydra's
            if words:
                ended.add(pipes[fd])
            if closed:
                rank = pipes.pop(fd)
                epoll.unregister(fd)
                os.close(fd)
                if rank not in ended:
                    return vanished_line(rank, table["ranks"])
    return None


def _joined(inbox: socket.socket) -> list[tuple[int, list[int]]]:
    """Every pipe handed over on the watcher's socket, as ``(rank, fds)``."""
    joined = []
    while True:
        try:
            data, fds, _, _ = socket.recv_fds(inbox, 64, 4)
        except BlockingIOError:
            return joined
        text = data.decode(errors="replace")
        if text.isdigit():
            joined.append((int(text), fds))
        else:
            for fd in fds:
                os.close(fd)


def _read(fd: int) -> tuple[list[bytes], bool]:
    """The words waiting in a rank's pipe, and whether its write end is closed."""
    data = b""
    while True:
        try:
            chunk = os.read(fd, 256)
        except BlockingIOError:
            return [w for w in WORDS if w in data], False
        if not chunk:
            return [w for w in WORDS if w in data], True
        data += chunk


def _ready() -> None:
    """Tell rank 0 (the pipe on stdout) that the watcher listens, then let go of the pipe."""
    try:
        os.write(1, b"ready\n")
    except OSError:
        pass  # rank 0 stopped waiting: it goes on without knowing, and so does the watcher
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.close(devnull)


def main(argv: list[str]) -> int:
    """The watcher process: ``python -m parrender.cluster.watch TABLE`` (started by :func:`start_watcher`)."""
    try:
        line = watch(json.loads(argv[0]), _ready)
    except Exception:  # noqa: BLE001 - a watcher that fails must not add a traceback to a failing job
        return 0
    if line:
        print(line, file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
