"""Mapping a cache file back into a ``KdTree`` of read-only views, verified and validated.

Verification
------------
``verify="header"`` checks magic, version, header crc and JSON, field names, dtypes, shapes,
offsets (inside the data, 64-byte aligned, no two arrays sharing a byte) and the exact file size,
and computes no checksum. ``verify="full"`` additionally crc32s every array (about 2 GB/s), which
pages the whole file in. Either mode then validates the content (``validate.py``).

Why header-only is sound for most loads: ``save_tree`` (``write.py``) writes a temp file, fsyncs it and
``os.replace``-s it into place, so a reader never sees a partially written cache at the final
name; a cache is never modified in place. What the header check cannot see is bytes changed
behind our back (disk corruption, someone editing the file) — the array checksums exist for
that. ``model.load_model`` therefore verifies fully the first time it meets a given cache file
and records that (keyed by inode, size, mtime and ctime, which any rewrite changes), and uses
header verification afterwards; DB workers map the very file the master has just verified, by
descriptor (:class:`CacheFile`, handed over when they are spawned, like the frame buffers'
segment), with ``verify="header"`` and ``Expect(file_id=...)`` (``LoadedModel.cache_file_id``).

Concurrency
-----------
Any number of processes may build, read and replace one cache at once. Each build writes its own
temp file and renames it into place, so the name always holds some complete cache; each run uses
one file from start to end, because everything after the first open goes through that open's
descriptor: :func:`open_cache` keeps a duplicate (``LoadedCache.file``), the master passes it to
its workers, and a worker maps ``fd`` instead of opening the name again. A cache replaced at the
name meanwhile (another process's equivalent build, or a build from a changed model) is then
invisible to the run, which finishes on the file it validated; the next run picks up the new one.
The master holds the descriptor for as long as the model lives, so the old file's inode cannot be
reused while a worker may still ask for it.

Never rewrite a cache in place (``cp`` over it, truncating editors): processes that have it mapped
would see the new bytes, or die of SIGBUS on pages past a shortened end. Replace it with a rename,
as ``save_tree`` does; mappings of the old file stay valid until they are dropped.

Partial paging for DB workers
-----------------------------
Arrays come back as read-only ``np.memmap`` views of one shared mapping. Nothing is read until
touched, and the leaf-ordered layout means a DB range ``[leaf_start, leaf_end)`` is one contiguous
slice of ``positions``/``normals``/``colors`` (``leaf_vertex_start``..) and of ``indices``
(``leaf_index_start``..) and ``triangle_ids``; slicing those (see :func:`leaf_range_views`) and
reading the slices faults in only those pages, so a worker pays memory and I/O for its share
only, and all workers on a host share one page cache. (The kernel maps a little around each
fault: its fault-around window, or a whole page-cache folio, up to 2 MiB on ext4 with large
folios; measured in ``tests/test_cache.py::test_worker_pages_in_only_its_share``.) The slices
are C-contiguous, so handing them to a GPU upload copies nothing on the way.
"""

from __future__ import annotations

import os
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing import reduction
from pathlib import Path
from typing import Any

import numpy as np

from parrender.mesh.tree import KdTree

from .format import CacheError, CacheHeader, Expect, Verify, crc_many, file_id
from .header import check_expect, read_header_from
from .validate import validate_leaf_geometry, validate_tables


class CacheFile:
    """A read-only descriptor of one cache file, kept open so that the file outlives a replacement.

    Pickling it while spawning a process hands the child a duplicate of the descriptor (as
    ``parallel.shm.Segment`` does), so a worker maps exactly the file its master validated, not
    whatever the name holds by then. The descriptor closes when the object is garbage-collected or
    :meth:`close` is called.
    """

    def __init__(self, fd: int, path: str):
        self.path = path
        self._fd = fd
        self._closer = weakref.finalize(self, os.close, fd)

    def fileno(self) -> int:
        """The descriptor in this process (-1 once closed)."""
        return self._fd if self._closer.alive else -1

    def close(self) -> None:
        """Close the descriptor (mappings made from it stay valid)."""
        self._closer()

    def __reduce__(self):
        if not self._closer.alive:
            raise ValueError(f"{self.path}: cache file descriptor already closed")
        return _rebuild_cache_file, (reduction.DupFd(self._fd), self.path)

    def __repr__(self) -> str:
        return f"CacheFile({self.path!r}, fd={self.fileno()})"


def _rebuild_cache_file(dup, path: str) -> CacheFile:
    return CacheFile(dup.detach(), path)


@dataclass(frozen=True)
class LoadedCache:
    """What :func:`open_cache` found: the tree, its header, the file's stat and the check applied,
    and ``file``, the open descriptor of the very file mapped (hand it to processes that must map
    the same file: ``open_cache(..., fd=file.fileno())``)."""

    tree: KdTree
    header: CacheHeader
    stat: os.stat_result
    verified: Verify
    file: CacheFile | None = None


def load_tree(
    path: str | os.PathLike, expect: Expect | None = None, verify: Verify = "header", *, fd: int | None = None
) -> KdTree:
    """Map a cache file back into a :class:`KdTree` whose arrays are read-only ``np.memmap`` views.

    ``verify="header"`` (default) validates the header and exact file size but computes no
    checksum; ``verify="full"`` also checks every array's crc32, which reads the whole file. Both
    then validate the content: the node and leaf tables always, the indices and triangle ids
    unless ``expect`` pins a ``file_id`` (``validate.py``; DB workers load
    the file the master has verified that way). ``expect`` rejects a cache built from another
    source, with other parameters or by other code (a stale :class:`CacheError`). ``fd`` maps
    that open file instead of opening ``path`` (which then only names it in messages). Raises
    :class:`CacheError`; a content error's reason is ``"invalid array <name>"``.
    """
    return open_cache(path, expect, verify, fd=fd).tree


def open_cache(
    path: str | os.PathLike,
    expect: Expect | None = None,
    verify: Verify | Callable[[os.stat_result], Verify] = "header",
    *,
    fd: int | None = None,
) -> LoadedCache:
    """Like :func:`load_tree`, also returning header, stat and the open file; ``verify`` may be
    chosen from the stat.

    Header, stat and mapping all come from one open file descriptor, so a concurrent writer's
    ``os.replace`` cannot make them disagree, and a ``verify`` callable (given the ``os.fstat`` of
    that descriptor) decides about exactly the file that is mapped. With ``fd`` that descriptor is
    a new open of the file ``fd`` refers to (a :class:`CacheFile` handed over by another process),
    and ``path`` is not opened at all.
    """
    path = Path(path)
    try:
        if fd is not None:
            f = _reopen(fd)
        else:
            f = open(path, "rb")  # noqa: SIM115 - its errors are told apart here; the with below closes it
    except FileNotFoundError:
        raise CacheError(path, "missing") from None
    except OSError as e:
        raise CacheError(path, "unreadable", str(e)) from e
    with f:
        st = os.fstat(f.fileno())
        if expect is not None and expect.file_id is not None and file_id(st) != tuple(expect.file_id):
            detail = f"expected file {tuple(expect.file_id)}, found {file_id(st)}"
            raise CacheError(path, "file replaced", detail, stale=True)
        header = read_header_from(f, path, st.st_size)
        if expect is not None:
            check_expect(path, header, expect)
        mode = verify(st) if callable(verify) else verify
        if mode not in ("full", "header"):
            raise ValueError(f"verify must be 'full' or 'header', got {mode!r}")
        try:
            whole = np.memmap(f, dtype=np.uint8, mode="r")  # maps this descriptor; it may close afterwards
            held = CacheFile(os.dup(f.fileno()), str(path))
        except (OSError, ValueError) as e:
            raise CacheError(path, "unreadable", str(e)) from e
    views: dict[str, np.ndarray] = {}
    for e in header.arrays:
        start = header.data_start + e.offset
        # Slicing keeps the np.memmap subclass and the one shared mapping: no copy, nothing read yet.
        views[e.name] = whole[start : start + e.nbytes].view(np.dtype(e.dtype)).reshape(e.shape)
    if mode == "full":
        # checksums first: plain corruption is then reported as such, not as a structural oddity
        _verify_arrays(path, header, views)
    tree = KdTree(
        **{name: views.get(name) for name in KdTree.ARRAY_FIELDS},
        normalization=header.normalization,
        params=header.params,
        closed_surface=header.closed_surface,
        lod_build_s=header.lod_build_s,
    )
    validate_tables(tree, path)
    if expect is None or expect.file_id is None:
        # A pinned load maps the very file whose unpinned open ran this pass (``validate.py``).
        validate_leaf_geometry(tree, source_triangles=_source_triangles(header), path=path)
    return LoadedCache(tree=tree, header=header, stat=st, verified=mode, file=held)


def _reopen(fd: int):
    """A new, independent open of the file behind ``fd`` (even if its name now holds another file).

    Not ``os.dup``: a duplicate shares the file offset with every other duplicate, in every
    process that got one, and header reads are sequential; workers starting together would read
    each other's positions. ``/proc/self/fd/N`` opens the same inode with an offset of its own.
    """
    try:
        return open(f"/proc/self/fd/{fd}", "rb")
    except FileNotFoundError:
        if not os.path.isdir("/proc/self/fd"):  # no procfs: a duplicate, read from its start
            f = os.fdopen(os.dup(fd), "rb")
            f.seek(0)
            return f
        raise


def _source_triangles(header: CacheHeader) -> int | None:
    # model.load_model records the source mesh's triangle count; other callers may not
    count = header.source.get("triangles")
    return count if type(count) is int and count >= 0 else None


def _verify_arrays(path: Path, header: CacheHeader, views: dict[str, np.ndarray]) -> None:
    values = crc_many([views[e.name] for e in header.arrays])
    for e, value in zip(header.arrays, values):
        if value != e.crc32:
            raise CacheError(
                path, f"checksum mismatch at array {e.name}", f"crc32 {value:#010x} != {e.crc32:#010x}"
            )


def leaf_range_views(tree: KdTree, leaf_start: int, leaf_end: int) -> dict[str, np.ndarray]:
    """Views of the geometry of leaves ``[leaf_start, leaf_end)``: the only pages a DB worker needs.

    Returns ``positions``, ``normals``, ``colors`` (if any), ``indices`` and ``triangle_ids``
    slices plus ``vertex_base``/``index_base`` (the global offsets of the slices, to rebase
    ``leaf_vertex_start``/``leaf_index_start``). On a memmapped tree the slices are views: only
    the pages actually read are faulted in.
    """
    if not 0 <= leaf_start <= leaf_end <= tree.leaf_count:
        raise ValueError(f"leaf range [{leaf_start}, {leaf_end}) outside [0, {tree.leaf_count})")
    if leaf_start == leaf_end:
        v0 = v1 = i0 = i1 = 0
    else:
        last = leaf_end - 1
        v0 = int(tree.leaf_vertex_start[leaf_start])
        v1 = int(tree.leaf_vertex_start[last] + tree.leaf_vertex_count[last])
        i0 = int(tree.leaf_index_start[leaf_start])
        i1 = int(tree.leaf_index_start[last] + tree.leaf_index_count[last])
    out: dict[str, Any] = {
        "positions": tree.positions[v0:v1],
        "normals": tree.normals[v0:v1],
        "indices": tree.indices[i0:i1],
        "triangle_ids": tree.triangle_ids[i0 // 3 : i1 // 3],
        "vertex_base": v0,
        "index_base": i0,
    }
    if tree.colors is not None:
        out["colors"] = tree.colors[v0:v1]
    return out
