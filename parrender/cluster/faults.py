"""Fault injection for the cluster tests: a rank fails on purpose at a given frame, as real ones do.

``PARRENDER_RANK_FAULT`` is ``rank=R,frame=F,kind=K`` (read by every rank when its run starts):
at the start of frame ``F`` (0 = the first frame, warm-up included) rank ``R``

``kill``   SIGKILLs itself (a crashed node, the OOM killer: MPI sees the process vanish);
``segv``   SIGSEGVs itself (a crash in native code: it vanishes too, by another signal);
``hang``   sleeps for ever in Python (a stuck node: nothing is sent, nothing fails);
``raise``  raises ``InjectedRankFault`` (an error the rank reports itself).
"""

from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass

RANK_FAULT_ENV = "PARRENDER_RANK_FAULT"
RANK_FAULT_KINDS = ("kill", "segv", "hang", "raise")


class InjectedRankFault(RuntimeError):
    """The failure a ``kind=raise`` entry asks for."""


@dataclass(frozen=True)
class RankFault:
    """Rank ``rank`` fails with ``kind`` at the start of frame ``frame``."""

    rank: int
    frame: int
    kind: str


def parse_rank_fault(text: str | None) -> RankFault | None:
    """The fault ``text`` describes (None for none); ``ValueError`` naming the variable when malformed."""
    if not text:
        return None
    try:
        fields = dict(item.split("=", 1) for item in text.split(","))
        fault = RankFault(int(fields["rank"]), int(fields.get("frame", 0)), fields["kind"])
    except (KeyError, ValueError):
        raise ValueError(f"{RANK_FAULT_ENV}: expected rank=R,frame=F,kind=K, got {text!r}") from None
    if fault.kind not in RANK_FAULT_KINDS:
        raise ValueError(
            f"{RANK_FAULT_ENV}: kind must be one of {', '.join(RANK_FAULT_KINDS)}, got {fault.kind!r}"
        )
    return fault


def rank_fault() -> RankFault | None:
    """This run's injected fault, from the environment."""
    return parse_rank_fault(os.environ.get(RANK_FAULT_ENV))


def check_rank_fault(fault: RankFault | None, rank: int, frame: int) -> None:
    """Fail here if ``fault`` is this rank's at this frame."""
    if fault is None or fault.rank != rank or fault.frame != frame:
        return
    if fault.kind == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    elif fault.kind == "segv":
        signal.signal(signal.SIGSEGV, signal.SIG_DFL)  # no faulthandler report: a native crash says nothing
        os.kill(os.getpid(), signal.SIGSEGV)
    elif fault.kind == "hang":
        while True:
            time.sleep(3600)
    raise InjectedRankFault(f"injected fault at frame {frame}")
