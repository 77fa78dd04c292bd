"""Cut eye images into regions: rectangles each listing the tasks whose shares cover them.

Every task edge cuts its eye image, so within a region each covering task covers it whole. A
region's operation is that of the deepest compound above all of its tasks (its tasks' lowest
common ancestor): one task is copied, several are combined by that compound's ``CompositeOp``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

from parrender.decomp.share import CompositeOp, EyeImage, Share

Lineage = tuple[tuple[int, CompositeOp], ...]
"""The compounds above a task, root first: (the compound's number in the tree, its operation)."""


@dataclass(frozen=True)
class Region:
    """A rectangle of one eye image, the tasks (in worker order) that cover it, and how they combine."""

    eye_index: int
    rect: tuple[int, int, int, int]
    tasks: tuple[int, ...]
    op: CompositeOp


def cut_regions(
    eyes: tuple[EyeImage, ...], shares: tuple[Share, ...], lineages: tuple[Lineage, ...]
) -> tuple[Region, ...]:
    """The regions of every eye image; ``ValueError`` when a pixel is covered by no task, or when
    tasks overlap under a compound that copies pixels."""
    regions: list[Region] = []
    for eye_index, eye in enumerate(eyes):
        live = [i for i, s in enumerate(shares) if s.eye_index == eye_index and not s.is_empty]
        rects = {i: shares[i].viewport for i in live}
        xs = sorted(
            {0, eye.size[0]} | {rects[i][0] for i in live} | {rects[i][0] + rects[i][2] for i in live}
        )
        ys = sorted(
            {0, eye.size[1]} | {rects[i][1] for i in live} | {rects[i][1] + rects[i][3] for i in live}
        )
        for y0, y1 in itertools.pairwise(ys):
            for x0, x1 in itertools.pairwise(xs):
                covering = tuple(
                    i for i in live
                    if rects[i][0] <= x0 and x1 <= rects[i][0] + rects[i][2]
                    and rects[i][1] <= y0 and y1 <= rects[i][1] + rects[i][3]
                )  # fmt: skip
                where = f"pixels {x0}..{x1} x {y0}..{y1} of eye image {eye_index}"
                if not covering:
                    raise ValueError(f"{where} are covered by no task")
                op = _operation(covering, lineages)
                if op is None:
                    raise ValueError(
                        f"{where} are covered by tasks {list(covering)} whose compound copies pixels"
                    )
                regions.append(Region(eye_index, (x0, y0, x1 - x0, y1 - y0), covering, op))
    return tuple(regions)


def _operation(tasks: tuple[int, ...], lineages: tuple[Lineage, ...]) -> CompositeOp | None:
    """How the region's tasks combine; None where that operation cannot combine several."""
    if len(tasks) == 1:
        return CompositeOp.COPY
    common = lineages[tasks[0]]
    for t in tasks[1:]:
        n = 0
        while n < min(len(common), len(lineages[t])) and common[n] == lineages[t][n]:
            n += 1
        common = common[:n]
    if not common or common[-1][1] is CompositeOp.COPY:
        return None
    return common[-1][1]
