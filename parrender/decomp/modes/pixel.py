"""Mode ``pixel`` (Equalizer's ``pixel [x y w h]``): the children interleave the parent's pixels.

Child ``k`` gives ``pixel = [x, y, w, h]`` (integers, ``0 <= x < w``, ``0 <= y < h``): it renders
every ``w``-th column and every ``h``-th row of its parent's pixels, starting ``x`` columns and
``y`` rows into the parent's area. All children share one kernel ``[w, h]`` and hold its ``w * h``
offsets once each, so every pixel is rendered by exactly one child; ``workers = n`` means
``[k, 0, n, 1]`` (columns interleaved, as Equalizer does). The parent interleaves
(``CompositeOp.INTERLEAVE``). A child's share keeps the parent's viewport and gets a lattice
(``Share.pixel_stride``/``pixel_offset``, composed with the parent's own lattice, so pixel
compounds nest); what a worker renders for it is the parent's pixels at the same sample positions,
so the interleaved image equals the single-context one bit for bit (see ``render.renderer``'s
lattice readback for how).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from parrender.decomp.modes.base import Mode, is_integer, join_path
from parrender.decomp.nodes import CompoundSpec, TaskSpec
from parrender.decomp.share import CompositeOp, EyeImage, Share


class Pixel(Mode):
    """Interleaved pixel lattices."""

    name = "pixel"
    op = CompositeOp.INTERLEAVE
    child_key = "pixel"
    child_key_phrase = "a pixel kernel"

    def read_place(self, reader, table: dict, path: str) -> Any:
        """``pixel = [x, y, w, h]``: integers with ``w, h >= 1``, ``0 <= x < w`` and ``0 <= y < h``."""
        if "pixel" not in table:
            return None
        raw = table["pixel"]
        where = join_path(path, "pixel")
        if not (isinstance(raw, list) and len(raw) == 4 and all(is_integer(v) for v in raw)):
            raise reader.fail(where, f"must be [x, y, w, h], four integers, got {raw!r}")
        x, y, w, h = raw
        if w < 1 or h < 1:
            raise reader.fail(where, f"the stride [w, h] must be at least 1, got {raw!r}")
        if not (0 <= x < w and 0 <= y < h):
            raise reader.fail(where, f"the offset [x, y] must satisfy 0 <= x < w and 0 <= y < h, got {raw!r}")
        return (x, y, w, h)

    def even_children(self, count: int) -> tuple[TaskSpec, ...]:
        """``workers = n``: child k takes every n-th column from column k."""
        return tuple(TaskSpec(place=(k, 0, count, 1)) for k in range(count))

    def check_places(self, reader, places: list, path: str) -> None:
        """One kernel for all children, each of its offsets held by exactly one child."""
        strides = {(w, h) for _, _, w, h in places}
        if len(strides) > 1:
            raise reader.fail(path, f"the children's pixel kernels differ in [w, h]: {sorted(strides)}")
        ((w, h),) = strides
        if w * h != len(places):
            raise reader.fail(path, f"a {w} x {h} pixel kernel needs {w * h} children, got {len(places)}")
        seen: dict[tuple[int, int], int] = {}
        for i, (x, y, _, _) in enumerate(places):
            if (x, y) in seen:
                raise reader.fail(
                    join_path(join_path(path, i), "pixel"),
                    f"offset [{x}, {y}] is also child {seen[(x, y)]}'s",
                )
            seen[(x, y)] = i

    def divide(self, node: CompoundSpec, share: Share, eyes: tuple[EyeImage, ...]) -> list[Share]:
        """Each child's lattice: the parent's, every w-th of its columns and h-th of its rows.

        A kernel wider or taller than the parent's area leaves the children whose offsets lie
        beyond it without pixels (empty shares, as a 2d compound's tiles beyond a tiny output);
        ``check_fits`` says so where that is a configuration error.
        """
        vx, vy, vw, vh = share.viewport
        (sx, sy), (px, py) = share.pixel_stride, share.pixel_offset
        # the parent's first lattice column and row inside its viewport: child offsets count from there
        i0, j0 = share.lattice_span(0, vx, vw)[0], share.lattice_span(1, vy, vh)[0]
        shares = []
        for x, y, w, h in _places(node):
            stride = (sx * w, sy * h)
            offset = ((px + sx * (i0 + x)) % stride[0], (py + sy * (j0 + y)) % stride[1])
            shares.append(dataclasses.replace(share, pixel_stride=stride, pixel_offset=offset))
        return shares

    def check_fits(self, node: CompoundSpec, share: Share) -> str | None:
        """Why ``node``'s kernel does not fit ``share``'s area (None: it fits)."""
        columns, rows = share.compact_size()
        _x, _y, w, h = _places(node)[0]
        if w > columns or h > rows:
            return (
                f"a {w} x {h} pixel kernel does not fit the {columns} x {rows} pixels of its area "
                "(some children would render nothing)"
            )
        return None


def _places(node: CompoundSpec) -> list[tuple[int, int, int, int]]:
    """The children's ``[x, y, w, h]``: as given (all or none, checked on reading), else ``[k, 0, n, 1]``."""
    if all(c.place is not None for c in node.children):
        return [c.place for c in node.children]
    n = len(node.children)
    return [(k, 0, n, 1) for k in range(n)]


MODE = Pixel()
