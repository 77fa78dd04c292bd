"""Why a run stopped early, Ctrl-C or SIGTERM, and the one line on stderr that says so.

The command line turns SIGTERM into ``KeyboardInterrupt`` (``cli``), so every command stops through
its Ctrl-C path (stop the workers, release shared memory, write partial results). Whichever code
reports the stop calls ``report_stopped``: the line is ``parrender: terminated`` after a SIGTERM and
``parrender: interrupted`` after Ctrl-C, and a stop is reported once.
"""

from __future__ import annotations

import sys

_state = {"terminated": False, "reported": False}


def reset() -> None:
    """Forget an earlier stop (``cli.main`` starts each run so; tests call ``main`` many times)."""
    _state.update(terminated=False, reported=False)


def mark_terminated() -> None:
    """Record that a SIGTERM asked this run to stop (the SIGTERM handler calls it)."""
    _state["terminated"] = True


def terminated() -> bool:
    """True when a SIGTERM stopped this run."""
    return _state["terminated"]


def reported() -> bool:
    """True when the stop was reported already (``report_stopped``)."""
    return _state["reported"]


def stop_line(detail: str = "") -> str:
    """``parrender: terminated`` or ``parrender: interrupted``, with `` (detail)`` when given."""
    word = "terminated" if _state["terminated"] else "interrupted"
    return f"parrender: {word}" + (f" ({detail})" if detail else "")


def report_stopped(detail: str = "") -> None:
    """Print ``stop_line(detail)`` on stderr, once per run."""
    if not _state["reported"]:
        _state["reported"] = True
        print(stop_line(detail), file=sys.stderr)
