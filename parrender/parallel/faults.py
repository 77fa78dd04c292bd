"""Fault injection for the tests of the failure policy: a worker fails on purpose, the way real ones do.

``PARRENDER_FAULT`` holds ``;``-separated entries of ``key=value``
pairs, read once when a worker starts, e.g. ``worker=1,frame=3,kind=segv``:

``worker``      the task index that fails (required);
``kind``        ``raise`` (an exception, reported as an error), ``exit`` (``os._exit(FAULT_EXIT_CODE)``),
                ``kill`` (SIGKILL itself), ``segv`` (SIGSEGV itself, as a crashing driver would; no
                core file), ``hang`` (sleep forever in Python, as an endless loop would) or
                ``stall`` (block forever in C *holding the GIL*, as a deadlocked driver call would:
                no Python thread of the worker runs again);
``phase``       ``frame`` (default: on receiving the frame message), ``composite`` (direct-send
                compositing), ``start`` (after the GL context is created) or ``tile`` (the tile
                queue: after drawing the first chunk it pulled, before reporting it);
``frame``       the frame id (1 = the engine's first ``render``) for ``frame``/``composite``/``tile``, default 1;
``generation``  which incarnation fails: 0 (default) the original worker, 1 its first replacement,
                ..., or ``any`` for every one (a worker that always crashes).
"""

from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass

FAULT_ENV = "PARRENDER_FAULT"
FAULT_KINDS = ("raise", "exit", "kill", "segv", "hang", "stall")
FAULT_PHASES = ("start", "frame", "composite", "tile")
FAULT_EXIT_CODE = 3


class InjectedFault(RuntimeError):
    """The failure a ``PARRENDER_FAULT`` entry of kind ``raise`` asks for."""


@dataclass(frozen=True)
class Fault:
    """One injected failure (see the module docstring): ``worker`` fails with ``kind`` in ``phase``."""

    worker: int
    kind: str
    phase: str = "frame"
    frame: int = 1
    generation: int | None = 0  # None: every incarnation

    def applies(self, spec, phase: str, frame_id: int | None = None) -> bool:
        """Whether this fault fires in ``spec``'s worker (a ``WorkerSpec``) now."""
        if self.worker != spec.index or self.phase != phase:
            return False
        if self.generation is not None and self.generation != spec.generation:
            return False
        return phase == "start" or frame_id == self.frame

    def fire(self) -> None:
        """Fail the way ``kind`` says; only ``raise`` returns control (as an exception)."""
        if self.kind == "raise":
            raise InjectedFault(f"injected fault: {self}")
        if self.kind == "exit":
            os._exit(FAULT_EXIT_CODE)
        if self.kind == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        if self.kind == "segv":
            import resource

            resource.setrlimit(resource.RLIMIT_CORE, (0, 0))  # a test crash leaves no core file
            os.kill(os.getpid(), signal.SIGSEGV)
        if self.kind == "stall":
            import ctypes

            pause = ctypes.PyDLL(None).pause  # PyDLL: the call keeps the GIL
            while True:
                pause()
        while True:  # "hang" (and a safety net should a signal above be blocked)
            time.sleep(1.0)


def parse_faults(text: str) -> list[Fault]:
    """Parse a ``PARRENDER_FAULT`` value; a malformed one raises ``ValueError`` saying what is wrong."""
    faults = []
    keys = ("worker", "kind", "phase", "frame", "generation")
    for entry in filter(None, (part.strip() for part in text.split(";"))):
        fields: dict[str, str] = {}
        for item in filter(None, (part.strip() for part in entry.split(","))):
            key, sep, value = (x.strip() for x in item.partition("="))
            if not sep or key not in keys:
                raise ValueError(
                    f"{FAULT_ENV}: {item!r} in {entry!r} is not KEY=VALUE with KEY one of {', '.join(keys)}"
                )
            fields[key] = value
        for key in ("worker", "kind"):
            if key not in fields:
                raise ValueError(f"{FAULT_ENV}: {entry!r} lacks {key}=")
        kind, phase = fields["kind"], fields.get("phase", "frame")
        if kind not in FAULT_KINDS:
            raise ValueError(f"{FAULT_ENV}: kind must be one of {', '.join(FAULT_KINDS)}, got {kind!r}")
        if phase not in FAULT_PHASES:
            raise ValueError(f"{FAULT_ENV}: phase must be one of {', '.join(FAULT_PHASES)}, got {phase!r}")
        try:
            worker = int(fields["worker"])
            frame = int(fields.get("frame", "1"))
            raw_generation = fields.get("generation", "0")
            generation = None if raw_generation == "any" else int(raw_generation)
        except ValueError:
            raise ValueError(
                f"{FAULT_ENV}: worker, frame and generation take integers (generation also 'any'), "
                f"got {entry!r}"
            ) from None
        faults.append(Fault(worker=worker, kind=kind, phase=phase, frame=frame, generation=generation))
    return faults


def check_faults(faults: list[Fault], spec, phase: str, frame_id: int | None = None) -> None:
    """Fire every fault of ``faults`` that applies to ``spec``'s worker (a ``WorkerSpec``) now."""
    for fault in faults:
        if fault.applies(spec, phase, frame_id):
            fault.fire()
