"""Mode ``dplex`` (Equalizer's time-multiplex, ``period`` / ``phase``): child k renders the frames
``f`` with ``f % period == phase``, whole, while its siblings render the frames before and after.

Root only. Each child is any compound (a worker task, a ``db``, a ``2d`` ...); it is not a part of
one frame but a whole frame pipeline of its own: ``parallel.pipeline`` runs one engine per child
and keeps up to one frame per child in flight, returned in frame order. So a dplex compound never
reaches ``compile_plan`` (``divide`` refuses); ``schedule`` gives each child's ``(period, phase)``.

Children give ``period`` (an integer >= 1, default the child count N) and ``phase`` (an integer in
``[0, period)``, default the child's index); every frame must be rendered by exactly one child.
``workers = N`` means N single-worker children with the defaults. ``framerate = true`` on the
compound paces the output with the frame-rate equalizer (``balance.framerate``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

from parrender.decomp.modes.base import Mode, join_path
from parrender.decomp.nodes import CompoundSpec
from parrender.decomp.share import CompositeOp, EyeImage, Share

MAX_PERIOD = 1024
"""Largest ``period``: far beyond any frame pipeline's depth, small enough that checks stay cheap."""

GAP_SCAN_FRAMES = 100_000
"""Frames scanned for the first one no child renders, to name it in the error."""


@dataclass(frozen=True)
class DplexPlace:
    """A child's ``period`` and ``phase`` as given (None: the default)."""

    period: int | None = None
    phase: int | None = None


@dataclass(frozen=True)
class DplexParams:
    """The dplex compound's own keys."""

    framerate: bool = False


class Dplex(Mode):
    """Time-multiplex: whole frames in turn."""

    name = "dplex"
    op = CompositeOp.COPY  # never composited: each frame comes whole from one child
    child_key = "phase"
    place_keys = ("period", "phase")
    child_key_phrase = "a period or a phase"
    own_keys = ("framerate",)
    root_only = True

    def read_place(self, reader, table: dict, path: str) -> Any:
        """``period`` and ``phase`` (either may be absent); phase < period is checked with the siblings."""
        period = reader.integer(table, "period", path, None, 1, MAX_PERIOD)
        phase = reader.integer(table, "phase", path, None, 0, MAX_PERIOD - 1)
        if period is None and phase is None:
            return None
        return DplexPlace(period, phase)

    def read_params(self, reader, table: dict, path: str) -> Any:
        """``framerate = true | false`` (default false)."""
        value = table.get("framerate", False)
        if not isinstance(value, bool):
            raise reader.fail(join_path(path, "framerate"), f"must be true or false, got {value!r}")
        return DplexParams(framerate=value)

    def check_children(self, reader, node: CompoundSpec, path: str) -> None:
        """Each phase below its period, and every frame rendered by exactly one child."""
        children = join_path(path, "children")
        slots = schedule(node)
        for i, (period, phase) in enumerate(slots):
            if phase >= period:
                raise reader.fail(
                    join_path(join_path(children, i), "phase"),
                    f"must be in [0, period) = [0, {period}), got {phase}",
                )
        # residue classes a mod p and b mod q share a frame iff a = b mod gcd(p, q)
        for i, (p, a) in enumerate(slots):
            for j in range(i):
                q, b = slots[j]
                if (a - b) % math.gcd(p, q) == 0:
                    first = next(a + p * t for t in range(q) if (a + p * t) % q == b)
                    raise reader.fail(
                        join_path(join_path(children, i), "phase"),
                        f"frame {first} would be rendered by both children[{j}] and children[{i}]",
                    )
        # disjoint classes cover every frame iff their densities 1/p sum to 1
        covered = sum((Fraction(1, p) for p, _ in slots), Fraction(0))
        if covered != 1:
            # the gaps repeat every lcm of the periods; look for the first one within a bounded scan
            span = min(math.lcm(*(p for p, _ in slots)), GAP_SCAN_FRAMES)
            first = next((f for f in range(span) if not any(f % p == a for p, a in slots)), None)
            which = f"frame {first}" if first is not None else "some frames"
            raise reader.fail(
                children,
                f"no child renders {which} (the periods and phases leave {1 - covered} of the frames out)",
            )

    def divide(self, node: CompoundSpec, share: Share, eyes: tuple[EyeImage, ...]) -> list[Share]:
        """Never called: a dplex compound is not one frame's plan but one pipeline per child."""
        raise ValueError(
            "a 'dplex' compound has no single-frame plan: each child is compiled and run on its own "
            "(parallel.pipeline.open_engine)"
        )


def schedule(node: CompoundSpec) -> list[tuple[int, int]]:
    """Each child's ``(period, phase)``, defaults filled in (period N, phase the child's index)."""
    count = len(node.children)
    out = []
    for i, child in enumerate(node.children):
        place = child.place if isinstance(child.place, DplexPlace) else DplexPlace()
        out.append(
            (count if place.period is None else place.period, i if place.phase is None else place.phase)
        )
    return out


def child_for_frame(slots: list[tuple[int, int]], frame: int) -> int:
    """The index of the child that renders ``frame`` (``schedule``'s slots; exactly one matches)."""
    return next(i for i, (period, phase) in enumerate(slots) if frame % period == phase)


MODE = Dplex()
