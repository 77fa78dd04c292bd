"""The interface every decomposition mode implements (one module per mode, registered in
``decomp.modes``).

A mode reads and validates its config keys (through the config reader, so every problem is a
one-line ``ConfigError`` naming the key path), says how a compound of it divides its share among
its children, and which ``CompositeOp`` combines the children's pixels again.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

from parrender.decomp.nodes import CompoundSpec, TaskSpec
from parrender.decomp.share import CompositeOp, EyeImage, Share


def is_integer(value) -> bool:
    """A TOML integer (``bool`` is an ``int`` subclass in Python, and ``true`` is no stride or index)."""
    return isinstance(value, int) and not isinstance(value, bool)


def join_path(path: str, key: str | int) -> str:
    """A config key path one level down: ``a.b`` for a key, ``a[3]`` for an index."""
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


class Mode(ABC):
    """One decomposition mode. ``reader`` arguments are the config's key-path-aware reader."""

    name: str
    op: CompositeOp
    child_key: str
    """The key a child of this mode's compound may give: its explicit part of the share."""
    child_key_phrase: str
    """``child_key`` with its article, for messages ("a viewport")."""
    place_keys: tuple[str, ...] = ()
    """Every key a child may give for its place, when there are several (empty: ``child_key`` alone)."""
    own_keys: tuple[str, ...] = ()
    """Keys of the compound itself besides mode, workers and children."""
    root_only: bool = False

    @abstractmethod
    def read_place(self, reader, table: dict, path: str) -> Any:
        """The validated ``child_key`` value of a child's ``table``, or None when it gives none."""

    def read_params(self, reader, table: dict, path: str) -> Any:
        """The compound's own settings from ``own_keys`` (None when the mode has none)."""
        return None

    def check_count(self, reader, params: Any, path: str, count: int, from_workers: bool) -> None:
        """Refuse a child count this compound cannot divide into (``from_workers``: given as ``workers``)."""

    def even_children(self, count: int) -> tuple[TaskSpec, ...]:
        """The worker tasks of ``workers = count``."""
        return tuple(TaskSpec() for _ in range(count))

    def check_children(self, reader, node: CompoundSpec, path: str) -> None:
        """Explicit places must be given for all children or none, and then fit together."""
        given = [child.place is not None for child in node.children]
        if any(given) and not all(given):
            missing = given.index(False)
            raise reader.fail(
                join_path(join_path(path, "children"), missing),
                f"'{self.child_key}' is given for some siblings but not this one",
            )
        if all(given):
            self.check_places(reader, [child.place for child in node.children], join_path(path, "children"))

    def check_places(self, reader, places: list, path: str) -> None:
        """Refuse explicit places that do not divide the parent's share exactly."""

    def eye_images(self, layout: str, width: int, height: int) -> tuple[EyeImage, ...] | None:
        """The eye images a root compound of this mode cuts the output into (None: one mono image)."""
        return None

    def min_width(self, layout: str) -> tuple[int, str]:
        """The narrowest output a root compound of this mode can divide, and what to say below it."""
        return 1, ""

    @abstractmethod
    def divide(self, node: CompoundSpec, share: Share, eyes: tuple[EyeImage, ...]) -> list[Share]:
        """Each child's share of ``share``, in child order."""
