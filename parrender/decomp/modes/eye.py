"""Mode ``eye`` (stereo): the root compound's two children render the left and the right eye.

The output's ``eye_layout`` places the eye images side by side or merges them through disjoint
channel masks (anaglyph). Children give ``eye = "left" | "right"``; ``workers = 2`` means one each.
"""

from __future__ import annotations

from typing import Any

from parrender.decomp.modes.base import Mode, join_path
from parrender.decomp.nodes import CompoundSpec, TaskSpec
from parrender.decomp.share import (
    ANAGLYPH_LEFT_MASK,
    ANAGLYPH_RIGHT_MASK,
    FULL_MASK,
    CompositeOp,
    EyeImage,
    Share,
)

EYES = ("left", "right")
ANAGLYPH_MASKS = {"left": ANAGLYPH_LEFT_MASK, "right": ANAGLYPH_RIGHT_MASK}


class Eye(Mode):
    """Left and right eye."""

    name = "eye"
    op = CompositeOp.COPY
    child_key = "eye"
    child_key_phrase = "an eye"
    root_only = True

    def read_place(self, reader, table: dict, path: str) -> Any:
        """``eye = "left" | "right"``."""
        return reader.choice(table, "eye", path, EYES, None)

    def check_count(self, reader, params: Any, path: str, count: int, from_workers: bool) -> None:
        """``workers`` must be 2 (the children's count is checked with their eyes)."""
        if from_workers and count != 2:
            raise reader.fail(
                join_path(path, "workers"), "an 'eye' compound has exactly 2 workers (left, right)"
            )

    def even_children(self, count: int) -> tuple[TaskSpec, ...]:
        """One worker per eye."""
        return tuple(TaskSpec(place=eye) for eye in EYES)

    def check_children(self, reader, node: CompoundSpec, path: str) -> None:
        """Exactly one 'left' and one 'right' child."""
        if len(node.children) != 2 or not all(c.place is not None for c in node.children):
            raise reader.fail(path, "an 'eye' compound needs 2 children with eye = 'left' and eye = 'right'")
        if {c.place for c in node.children} != set(EYES):
            raise reader.fail(path, "an 'eye' compound needs one 'left' and one 'right' child")

    def eye_images(self, layout: str, width: int, height: int) -> tuple[EyeImage, ...]:
        """Side by side (the left half, the right half) or anaglyph (both whole, masked)."""
        if layout == "side-by-side":
            half = width // 2
            return (
                EyeImage("left", (half, height), (0, 0), FULL_MASK),
                EyeImage("right", (width - half, height), (half, 0), FULL_MASK),
            )
        return tuple(EyeImage(e, (width, height), (0, 0), ANAGLYPH_MASKS[e]) for e in EYES)

    def min_width(self, layout: str) -> tuple[int, str]:
        """Side by side needs a pixel column per eye."""
        if layout == "side-by-side":
            return 2, "side-by-side stereo needs an output at least 2 pixels wide"
        return 1, ""

    def divide(self, node: CompoundSpec, share: Share, eyes: tuple[EyeImage, ...]) -> list[Share]:
        """Each child gets its eye's whole image."""
        names = [e.eye for e in eyes]
        shares = []
        for child in node.children:
            index = names.index(child.place)
            shares.append(Share(child.place, index, (0, 0, *eyes[index].size), share.db_range))
        return shares


MODE = Eye()
