"""Read a config's ``[compound]`` table into the compound tree, validating every key.

``reader`` is the config's key-path-aware reader (``fail``, ``table``, ``integer``, ``choice``,
``numbers``): every problem is a one-line ``ConfigError`` naming the file and the key path. The
keys each mode takes, and what they must satisfy, come from the mode (``decomp.registry``).
"""

from __future__ import annotations

from typing import Any

from parrender.decomp.modes.base import join_path
from parrender.decomp.nodes import CompoundSpec, TaskSpec
from parrender.decomp.registry import MODES

HARD_MAX_WORKERS = 64
"""Most worker tasks a compound may have, whatever the machine."""

MAX_NODE = 65535
"""Largest ``node`` (MPI rank) a compound or task may name."""

MAX_COMPOUND_DEPTH = 32
"""Deepest compound nesting accepted (a deeper file would otherwise end in a RecursionError)."""

_COMMON_KEYS = ("mode", "workers", "children", "device", "balance", "node")
"""Keys of any node; ``balance`` (a compound's own balance table) is read by ``config``, which owns
its settings type, after the tree is read."""
_NODE_KEYS = (
    set(_COMMON_KEYS)
    | {m.child_key for m in MODES.values()}
    | {k for m in MODES.values() for k in m.place_keys}
    | {k for m in MODES.values() for k in m.own_keys}
)


def read_compound(reader, value: Any, path: str = "compound") -> CompoundSpec | TaskSpec:
    """The root of the compound tree."""
    return _read_node(reader, value, path, None)


def _read_node(
    reader, value: Any, path: str, parent_mode: str | None, depth: int = 0
) -> CompoundSpec | TaskSpec:
    if depth > MAX_COMPOUND_DEPTH:
        raise reader.fail(path, f"compounds nest deeper than {MAX_COMPOUND_DEPTH} levels")
    table = reader.table(value, path, _NODE_KEYS)
    place = None
    for mode in MODES.values():
        given = mode.read_place(reader, table, path)
        if given is None:
            continue
        if parent_mode != mode.name:
            raise reader.fail(
                join_path(path, mode.child_key),
                f"only children of a '{mode.name}' compound take {mode.child_key_phrase}",
            )
        place = given
    name = reader.choice(table, "mode", path, tuple(MODES), None)
    rank = reader.integer(table, "node", path, None, 0, MAX_NODE)  # an MPI rank: see cluster.config
    if name is None:
        for key in ("workers", "children", "balance", *(k for m in MODES.values() for k in m.own_keys)):
            if key in table:
                raise reader.fail(join_path(path, key), "a worker task (no 'mode') cannot have this key")
        device = reader.integer(table, "device", path, None, 0, 1024)
        return TaskSpec(place=place, device=device, node=rank)
    mode = MODES[name]
    if "device" in table:
        raise reader.fail(join_path(path, "device"), "only worker tasks take a device")
    for other in MODES.values():
        for key in other.own_keys:
            if key in table and other is not mode:
                raise reader.fail(join_path(path, key), f"only '{other.name}' compounds take a {key}")
    params = mode.read_params(reader, table, path)
    if "workers" in table and "children" in table:
        raise reader.fail(path, "give either 'workers' or 'children', not both")
    if "workers" in table:
        count = reader.integer(table, "workers", path, None, 1, HARD_MAX_WORKERS)
        mode.check_count(reader, params, path, count, from_workers=True)
        children: tuple = mode.even_children(count)
    elif "children" in table:
        raw_children = table["children"]
        if not isinstance(raw_children, list) or not raw_children:
            raise reader.fail(join_path(path, "children"), "must be a non-empty array of tables")
        if len(raw_children) > HARD_MAX_WORKERS:
            # each child needs a worker at least; checked now, before the quadratic tiling check
            raise reader.fail(
                join_path(path, "children"),
                f"{len(raw_children)} children, more than the "
                f"{HARD_MAX_WORKERS} workers any machine may start",
            )
        children = tuple(
            _read_node(reader, child, join_path(join_path(path, "children"), i), name, depth + 1)
            for i, child in enumerate(raw_children)
        )
        mode.check_count(reader, params, path, len(children), from_workers=False)
    else:
        raise reader.fail(path, "a compound needs 'workers' or 'children'")
    node = CompoundSpec(mode=name, children=children, place=place, params=params, node=rank)
    mode.check_children(reader, node, path)
    return node
