"""Mode ``subpixel`` (Equalizer's ``subpixel [index size]``): the children average jittered frames.

Child ``k`` gives ``subpixel = [index, size]`` (integers, ``0 <= index < size``): it renders the
parent's whole area with its sample points moved by ``render.samples.sample_offsets(size)[index]``
(sample 0 is the pixel centre). All children share one ``size``, equal to their count, and hold
each index once; ``workers = n`` means ``[k, n]``. The parent averages them
(``CompositeOp.AVERAGE``: per channel, the sum of the children's 8-bit values, divided rounding
half up), which is the ``size``-sample anti-aliased image.

A child may be a whole decomposition (``db``, ``2d``, ``pixel``): its pixels are composited
first (nearest depth, tiles, lattices) and then averaged with its siblings'. The other way round
is refused: a ``subpixel`` compound below a ``db`` compound would hand depth compositing averaged
colours whose depth means nothing, and one below another ``subpixel`` would round twice (give the
outer one more children instead).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from parrender.decomp.modes.base import Mode, is_integer, join_path
from parrender.decomp.nodes import CompoundSpec, TaskSpec
from parrender.decomp.share import CompositeOp, EyeImage, Share
from parrender.render.samples import MAX_SAMPLES, sample_offsets


class Subpixel(Mode):
    """Jittered full frames, averaged."""

    name = "subpixel"
    op = CompositeOp.AVERAGE
    child_key = "subpixel"
    child_key_phrase = "a sample index"

    def read_place(self, reader, table: dict, path: str) -> Any:
        """``subpixel = [index, size]``: integers with ``1 <= size <= MAX_SAMPLES`` and ``0 <= index < size``."""
        if "subpixel" not in table:
            return None
        raw = table["subpixel"]
        where = join_path(path, "subpixel")
        if not (isinstance(raw, list) and len(raw) == 2 and all(is_integer(v) for v in raw)):
            raise reader.fail(where, f"must be [index, size], two integers, got {raw!r}")
        index, size = raw
        if not 1 <= size <= MAX_SAMPLES:
            raise reader.fail(where, f"size must be from 1 to {MAX_SAMPLES}, got {raw!r}")
        if not 0 <= index < size:
            raise reader.fail(where, f"index must satisfy 0 <= index < size, got {raw!r}")
        return (index, size)

    def even_children(self, count: int) -> tuple[TaskSpec, ...]:
        """``workers = n``: sample k of n."""
        return tuple(TaskSpec(place=(k, count)) for k in range(count))

    def check_places(self, reader, places: list, path: str) -> None:
        """One size for all children, equal to their count, each index once."""
        sizes = {size for _, size in places}
        if len(sizes) > 1:
            raise reader.fail(path, f"the children's subpixel sizes differ: {sorted(sizes)}")
        (size,) = sizes
        if size != len(places):
            raise reader.fail(path, f"subpixel size {size} needs {size} children, got {len(places)}")
        seen: dict[int, int] = {}
        for i, (index, _) in enumerate(places):
            if index in seen:
                raise reader.fail(
                    join_path(join_path(path, i), "subpixel"), f"index {index} is also child {seen[index]}'s"
                )
            seen[index] = i

    def divide(self, node: CompoundSpec, share: Share, eyes: tuple[EyeImage, ...]) -> list[Share]:
        """Each child: the parent's share, its sample point moved by its offset of the pattern
        (children without a ``subpixel`` key: sample k of their count)."""
        places = _places(node)
        offsets = sample_offsets(places[0][1])
        return [
            dataclasses.replace(share, jitter=(float(offsets[index][0]), float(offsets[index][1])))
            for index, _ in places
        ]


def _places(node: CompoundSpec) -> list[tuple[int, int]]:
    """The children's ``[index, size]``: as given (all or none, checked on reading), else ``[k, n]``."""
    if all(c.place is not None for c in node.children):
        return [c.place for c in node.children]
    return [(k, len(node.children)) for k in range(len(node.children))]


MODE = Subpixel()
