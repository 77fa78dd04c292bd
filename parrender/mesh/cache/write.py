"""Writing a kd-tree cache file (``save_tree``), atomically and durably."""

from __future__ import annotations

import json
import os
import zlib
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import numpy as np

from parrender.fileio import atomic_write
from parrender.mesh.tree import KdTree

from .format import FORMAT_VERSION, MAGIC, PREFIX, align, crc_many, little_endian, producer_info


def save_tree(
    path: str | os.PathLike,
    tree: KdTree,
    source_info: dict[str, Any],
    *,
    on_written: Callable[[int], None] | None = None,
) -> int:
    """Write ``tree`` to ``path`` atomically; return the file size in bytes.

    ``source_info`` must be JSON-serializable; it is stored verbatim as the header's ``source``
    section (identity plus whatever model metadata the caller wants back on a cache hit).

    The file replaces ``path`` through ``fileio.atomic_write`` with ``durable=True`` (fsynced, then
    renamed): concurrent writers of the same cache each produce a complete file and the last
    rename wins; readers see either the old or a new complete file. Nothing is left behind on an
    error. A cache is never modified in place, and is writable by its owner only.

    ``on_written`` is called with the new file's descriptor once every byte is written, before the
    rename: a caller that ``os.dup``-s it holds the very file it wrote, whatever another process
    renames over ``path`` afterwards.
    """
    items = [(name, little_endian(np.asarray(array))) for name, array in tree.array_items()]
    arrays = [a for _, a in items]
    entries, offset = [], 0
    for (name, a), crc in zip(items, crc_many(arrays)):
        entries.append(
            {"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "offset": offset,
             "nbytes": int(a.nbytes), "crc32": crc}
        )  # fmt: skip
        offset = align(offset + a.nbytes)
    data_size = (entries[-1]["offset"] + entries[-1]["nbytes"]) if entries else 0
    header = {
        "format": "parrender-kdtree",
        "format_version": FORMAT_VERSION,
        "producer": producer_info(),
        "params": asdict(tree.params),
        "normalization": {
            "center": [float(c) for c in tree.normalization.center],
            "scale": float(tree.normalization.scale),
        },
        "closed_surface": int(tree.closed_surface),
        "lod_build_s": float(tree.lod_build_s),
        "source": source_info,
        "counts": {"nodes": tree.node_count, "leaves": tree.leaf_count, "triangles": tree.triangle_count,
                   "vertices": tree.vertex_count},
        "data_size": data_size,
        "arrays": entries,
    }  # fmt: skip
    hbytes = json.dumps(header, separators=(",", ":"), allow_nan=False).encode("utf-8")
    data_start = align(PREFIX.size + len(hbytes))

    with atomic_write(path, durable=True) as f:
        f.write(PREFIX.pack(MAGIC, FORMAT_VERSION, zlib.crc32(hbytes), len(hbytes)))
        f.write(hbytes)
        pos = PREFIX.size + len(hbytes)
        for entry, a in zip(entries, arrays):
            target = data_start + entry["offset"]
            f.write(b"\0" * (target - pos))
            if a.nbytes:
                f.write(memoryview(a).cast("B"))
            pos = target + a.nbytes
        if on_written is not None:
            f.flush()
            on_written(f.fileno())
    return data_start + data_size
