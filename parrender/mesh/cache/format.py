"""The kd-tree cache file format: layout, constants, the header's typed form, errors, checksums.

File layout (all integers little-endian)
----------------------------------------
::

    offset  size  field
    0       8     magic  b"PRKDTREE"
    8       4     uint32 format version (FORMAT_VERSION; bumped on any layout change)
    12      4     uint32 crc32 of the header bytes
    16      8     uint64 header length H in bytes
    24      H     header: JSON, utf-8 (never pickle: loading a cache must not run code)
    D       ...   array data, D = align64(24 + H); every array starts on a 64-byte boundary

The header holds ``format_version``, ``producer`` (parrender version and a fingerprint of the
code that shapes the tree), ``params`` (BuildParams fields), ``normalization``, ``closed_surface``, ``source`` (the
caller's ``source_info``: identity such as path/size/mtime_ns/sha256 plus model metadata),
``data_size`` (bytes from D to the end of the file: the file must be exactly ``D + data_size``
long, which catches truncation and appended garbage) and ``arrays``: for each array its
``name``, explicit little-endian ``dtype`` (e.g. ``"<f4"``), ``shape``, ``offset`` (relative to
D), ``nbytes`` and ``crc32``.

A cache records who made it (``producer_info``: the package version and a fingerprint of the code
that shapes a tree), so that a cache written by other code is stale, never silently reused.
"""

from __future__ import annotations

import os
import struct
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from parrender.mesh.lod import LOD_ARRAY_FIELDS
from parrender.mesh.tree import BuildParams, Normalization

MAGIC = b"PRKDTREE"
FORMAT_VERSION = 3  # 2: the header records closed_surface; 3: the detail hierarchy (mesh/lod.py)
ALIGN = 64
PREFIX = struct.Struct("<8sIIQ")  # magic, version, header crc32, header length
MAX_HEADER = 64 << 20  # a sane bound, so a garbage length cannot make us allocate gigabytes
OPTIONAL_ARRAYS = frozenset({"colors", *LOD_ARRAY_FIELDS})
"""Arrays a cache may lack: colours (a model without them) and the detail hierarchy (a tree built
without it; ``validate.py`` requires all of it or none)."""
# dtype and shape of every array, in the sizes n (nodes), L (leaves), V (vertices), T (triangles)
# I (= 3T, indices), W and J (the detail hierarchy's vertices and indices): checked from the header alone, so that even a file with valid checksums
# cannot hand the renderer float64 positions or a leaf table shorter than the node table.
ARRAY_SPECS = {
    "node_lo": ("<f4", ("n", 3)), "node_hi": ("<f4", ("n", 3)), "node_center": ("<f4", ("n", 3)),
    "node_radius": ("<f4", ("n",)), "node_range": ("<f8", ("n", 2)), "node_left": ("<i4", ("n",)),
    "node_right": ("<i4", ("n",)), "node_end": ("<i4", ("n",)), "node_leaf_start": ("<i4", ("n",)),
    "node_leaf_end": ("<i4", ("n",)), "leaf_node": ("<i4", ("L",)), "leaf_vertex_start": ("<i8", ("L",)),
    "leaf_vertex_count": ("<i4", ("L",)), "leaf_index_start": ("<i8", ("L",)),
    "leaf_index_count": ("<i4", ("L",)), "positions": ("<f4", ("V", 3)), "normals": ("<f4", ("V", 3)),
    "colors": ("|u1", ("V", 4)), "indices": ("<u2", ("I",)), "triangle_ids": ("<i4", ("T",)),
    "node_error": ("<f4", ("n",)), "node_lod_vertex_start": ("<i8", ("n",)),
    "node_lod_vertex_count": ("<i4", ("n",)), "node_lod_index_start": ("<i8", ("n",)),
    "node_lod_index_count": ("<i4", ("n",)), "lod_positions": ("<f4", ("W", 3)), "lod_normals": ("<f4", ("W", 3)),
    "lod_colors": ("|u1", ("W", 4)), "lod_indices": ("<u2", ("J",)),
}  # fmt: skip
# Sources whose code determines the bytes of a built tree (a folder: every module in it): an edit
# to any of them invalidates caches even when nobody remembered to bump the package version (the
# usual case during development).
_FINGERPRINT_SOURCES = (
    "tree.py",
    "kdtree.py",
    "leaves.py",
    "bounds.py",
    "geometry.py",
    "synth.py",
    "ply",
    "lod.py",
    "lod_simplify.py",
)

Verify = Literal["full", "header"]


class CacheWarning(UserWarning):
    """Issued when a cache is stale, corrupt or cannot be written and the tree is rebuilt instead."""


class CacheError(Exception):
    """A cache file that cannot be used; ``reason`` is a short code, ``stale`` tells why.

    ``stale`` is True when the file is intact but describes something else (other format or
    producer version, other build parameters, other source) and False when it is missing,
    truncated or corrupt. Either way the remedy is the same: rebuild.
    """

    def __init__(self, path: str | os.PathLike, reason: str, detail: str = "", *, stale: bool = False):
        self.path = Path(path)
        self.reason = reason
        self.detail = detail
        self.stale = stale
        super().__init__(f"{self.path}: {reason}" + (f" ({detail})" if detail else ""))


@dataclass(frozen=True)
class ArrayEntry:
    """Where one array lives in the file."""

    name: str
    dtype: str
    shape: tuple[int, ...]
    offset: int  # relative to the data start
    nbytes: int
    crc32: int


@dataclass(frozen=True)
class CacheHeader:
    """The decoded header of a cache file."""

    format_version: int
    producer: dict[str, Any]
    params: BuildParams
    normalization: Normalization
    closed_surface: int
    source: dict[str, Any]
    arrays: tuple[ArrayEntry, ...]
    data_start: int
    data_size: int
    lod_build_s: float = 0.0  # seconds the detail hierarchy took to build (0: none, or not recorded)
    raw: dict[str, Any] = field(repr=False, default_factory=dict)


@dataclass(frozen=True)
class Expect:
    """What a cache must describe to be used (``None`` fields are not checked).

    ``source`` is compared key by key against the header's source section, so the caller decides
    which keys form the identity (``model.load_model`` uses kind, size and sha256 for a PLY and
    kind and spec for a synthetic model).
    """

    params: BuildParams | None = None
    source: dict[str, Any] | None = None
    producer: bool = True  # compare against producer_info() of the running code
    # file_id(stat) of the exact file the caller means: DB workers pass the master's, so a cache
    # replaced in between (another process rebuilt it) is an error, not a silently different tree.
    # Pass only an id that an earlier open_cache returned: a pinned load skips the geometry pass
    # that open ran (see ``validate.py``).
    file_id: tuple[int, int, int, int] | None = None


def file_id(st: os.stat_result) -> tuple[int, int, int, int]:
    """(device, inode, size, mtime_ns): names one version of a cache file (``os.replace`` makes a new inode)."""
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


def align(n: int) -> int:
    """``n`` rounded up to the next multiple of ``ALIGN``."""
    return (n + ALIGN - 1) // ALIGN * ALIGN


_fingerprint: str | None = None


def producer_info() -> dict[str, Any]:
    """The producer identity recorded in (and required of) every cache: package version and code fingerprint.

    The fingerprint hashes the source files of the modules that shape a tree, read the first
    time it is needed in a process; a file edited while a process runs can therefore make that
    process's fingerprint describe code it has not loaded (harmless: at worst one extra rebuild).
    """
    global _fingerprint
    if _fingerprint is None:
        import hashlib

        h = hashlib.sha256()
        mesh = Path(__file__).resolve().parent.parent
        for name in _FINGERPRINT_SOURCES:
            files = sorted((mesh / name).glob("*.py")) if (mesh / name).is_dir() else [mesh / name]
            for path in files:
                label = path.relative_to(mesh).as_posix().encode()
                try:
                    h.update(label + b"\0" + path.read_bytes() + b"\0")
                except OSError:
                    h.update(label + b"\0<missing>\0")
        _fingerprint = h.hexdigest()[:16]
    from parrender import __version__

    return {"parrender": __version__, "code": _fingerprint}


def little_endian(array: np.ndarray) -> np.ndarray:
    """C-contiguous and explicitly little-endian; a no-op (no copy) for native arrays on x86/ARM."""
    dt = array.dtype if array.dtype.byteorder == "|" else array.dtype.newbyteorder("<")
    return np.ascontiguousarray(array, dtype=dt)


def crc(buf: np.ndarray) -> int:
    """crc32 of an array's bytes (0 for an empty one)."""
    return zlib.crc32(memoryview(buf).cast("B")) if buf.nbytes else 0


def crc_many(arrays: list[np.ndarray]) -> list[int]:
    """crc32 of each array, big ones in parallel."""
    # zlib.crc32 releases the GIL on large buffers, so big arrays are checksummed in parallel
    # (the four geometry arrays are of similar size, which balances well).
    workers = min(len(arrays), os.cpu_count() or 1, 4)
    if workers < 2 or sum(a.nbytes for a in arrays) < (4 << 20):
        return [crc(a) for a in arrays]
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(crc, arrays))
