"""Rank 0's watcher (``cluster.watch``) without MPI: a script plays rank 0 and a child plays rank 1.

As under hydra, the watcher writes on rank 0's stderr, so reading that pipe to its end waits for the
watcher too; the script ends its child and itself as hydra would (SIGKILL), or says its word first.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from parrender.cluster.watch import vanished_line

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the watcher runs on Linux only")

REPO = Path(__file__).resolve().parents[1]
RANK_1 = """
import sys
from parrender.cluster.watch import join, say

join(sys.stdin.readline().strip(), 1)
print("joined", flush=True)
if sys.stdin.readline().strip() == "abort":
    say("abort")
    print("said", flush=True)
    sys.stdin.readline()
"""
RANK_0 = """
import os, signal, socket, subprocess, sys, time
from parrender.cluster.watch import start_watcher

story, rank_1 = sys.argv[1:]
child = subprocess.Popen([sys.executable, "-c", rank_1], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
host = socket.gethostname()
address = start_watcher([{"rank": 0, "pid": os.getpid(), "host": host}, {"rank": 1, "pid": child.pid, "host": host}])
child.stdin.write(address + "\\n")
child.stdin.flush()
child.stdout.readline()
time.sleep(0.2)  # the watcher reads the pipe handed over (in a run it has a frame's time and more)
print(child.pid, flush=True)
if story == "rank 1 killed":
    child.kill()
    child.wait()
    os.kill(os.getpid(), signal.SIGKILL)
if story == "rank 0 killed":
    os.kill(os.getpid(), signal.SIGKILL)
if story == "rank 1 aborts":  # its word, then hydra's cleanup ends rank 0 first
    child.stdin.write("abort\\n")
    child.stdin.flush()
    child.stdout.readline()
    os.kill(os.getpid(), signal.SIGKILL)
child.stdin.write("end\\n")  # the normal end: rank 1 exits, then rank 0
child.stdin.flush()
child.wait()
"""


def rank_0(story: str) -> tuple[int, str]:
    """Rank 1's pid and rank 0's stderr (read to its end: the watcher's end included)."""
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p),
    }
    result = subprocess.run(
        [sys.executable, "-c", RANK_0, story, RANK_1],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        cwd=REPO,
    )
    return int(result.stdout.split()[0]), result.stderr


def test_a_rank_killed_first_is_named():
    pid, stderr = rank_0("rank 1 killed")
    assert stderr.splitlines() == [
        (
            f"parrender: cluster: rank 1 (pid {pid} on {socket.gethostname()}) ended "
            "without a word (killed by a signal?); stopping every rank"
        )
    ], stderr


def test_rank_0_killed_is_named_too():
    _, stderr = rank_0("rank 0 killed")
    assert stderr.startswith("parrender: cluster: rank 0 (pid ") and "ended without a word" in stderr, stderr


@pytest.mark.parametrize("story", ["rank 1 aborts", "normal end"])
def test_ranks_that_end_knowingly_leave_the_watcher_quiet(story):
    _, stderr = rank_0(story)
    assert stderr == "", stderr


def test_ranks_on_other_hosts_are_listed_with_the_pid_left_to_the_launcher():
    ranks = [
        {"rank": 0, "pid": 10, "host": "a"},
        {"rank": 1, "pid": 11, "host": "a"},
        {"rank": 2, "pid": 12, "host": "b"},
        {"rank": 3, "pid": 13, "host": "b"},
    ]
    line = vanished_line(1, ranks)
    assert line.startswith(
        "parrender: cluster: rank 1 (pid 11 on a) was the first rank on a to end, without a word"
    )
    assert "b: rank 2 = pid 12, rank 3 = pid 13" in line and "the launcher's report names the pid" in line
    assert "\n" not in line
