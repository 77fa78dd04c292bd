"""Binary kd-tree cache: one portable file per built tree, mapped back with zero copies.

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

Verification
------------
``verify="header"`` checks magic, version, header crc and JSON, field names, dtypes, shapes,
offsets (inside the data, 64-byte aligned, no two arrays sharing a byte) and the exact file size,
and computes no checksum. ``verify="full"`` additionally crc32s every array (about 2 GB/s), which
pages the whole file in. Either mode then validates the content (next section).

Why header-only is sound for most loads: :func:`save_tree` writes a temp file, fsyncs it and
``os.replace``-s it into place, so a reader never sees a partially written cache at the final
name; a cache is never modified in place. What the header check cannot see is bytes changed
behind our back (disk corruption, someone editing the file) — the array checksums exist for
that. ``model.load_model`` therefore verifies fully the first time it meets a given cache file
and records that (keyed by inode, size, mtime and ctime, which any rewrite changes), and uses
header verification afterwards; DB workers open the file the master has just verified with
``verify="header"`` and ``Expect(file_id=...)`` (``LoadedModel.cache_file_id``), which fails if
another process has replaced the cache since the master mapped it.

Never rewrite a cache in place (``cp`` over it, truncating editors): processes that have it mapped
would see the new bytes, or die of SIGBUS on pages past a shortened end. Replace it with a rename,
as :func:`save_tree` does; mappings of the old file stay valid until they are dropped.

Content validation
------------------
A checksum proves only that bytes are as their writer meant them, and whoever can put a file into
a cache directory can write valid checksums (and a verification stamp next to it, see
``model.load_model``). The numbers in the tree are indices that unchecked code follows: the numba
culling kernels walk ``node_left``/``node_right`` and read the node arrays at ``leaf_node`` and
``node_leaf_start``..``node_leaf_end`` without bounds checks, and the GPU fetches vertex
``baseVertex + index`` from a buffer sized by ``leaf_vertex_start``/``leaf_vertex_count``. So
every load validates the content, whatever the verify mode, in two parts:

* :func:`validate_tables`: the node and leaf tables describe exactly the tree ``tree.py`` lays
  out (preorder children and subtree ends, which also rules out cycles and shared children; the
  leaf list and blocks; per-leaf vertex and index runs that tile ``positions`` and ``indices``
  exactly, at most 65535 vertices and whole triangles per leaf), with finite boxes and spheres and
  DB ranges in [0, 1]. It reads O(nodes + leaves) bytes, all at the start of the data, and runs
  on every load.
* :func:`validate_leaf_geometry`: every uint16 index below its own leaf's vertex count (so an index
  cannot reach another leaf's vertices, nor past the uploaded buffer), and triangle ids in range.
  It reads all of ``indices`` and ``triangle_ids``, in one vectorised reduction per array, and runs
  on every load except a pinned one (``Expect(file_id=...)``).

Why the geometry pass runs on header-only loads too: header-only mode exists to skip checksums,
which a forger defeats anyway, not to skip safety; and the pass is cheap next to what a load leads
to (it is a single streaming read of 2 bytes per index and 4 per triangle id).

Why a pinned load skips it: a pinned load is a DB worker mapping the very file whose id the master
took from its own unpinned, hence fully validated, open (``LoadedModel.cache_file_id``); a replaced
file fails the pin, and the master keeps the file mapped, so its inode cannot be reused meanwhile.
Re-reading every index in every worker would page the whole index array into each of them, which
the leaf-ordered layout exists to avoid (next section). A worker that wants its own check calls
``validate_leaf_geometry(tree, first_leaf, end_leaf)`` over its share, which reads only pages it
is about to upload anyway.

What no check at load time can prevent: the arrays are shared mappings, so whoever can write the
mapped file itself (not merely the directory) can change it after it was validated. ``save_tree``
never modifies a file in place and creates caches writable by their owner only; but a file planted
by someone else stays writable by them.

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

import glob
import json
import math
import os
import struct
import tempfile
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np

from parrender.mesh.tree import MAX_LEAF_VERTICES, BuildParams, KdTree, Normalization

MAGIC = b"PRKDTREE"
FORMAT_VERSION = 2  # 2: the header records closed_surface
ALIGN = 64
_PREFIX = struct.Struct("<8sIIQ")  # magic, version, header crc32, header length
_MAX_HEADER = 64 << 20  # a sane bound, so a garbage length cannot make us allocate gigabytes
_OPTIONAL_ARRAYS = frozenset({"colors"})
# dtype and shape of every array, in the sizes n (nodes), L (leaves), V (vertices), T (triangles)
# and I (= 3T, indices): checked from the header alone, so that even a file with valid checksums
# cannot hand the renderer float64 positions or a leaf table shorter than the node table.
_ARRAY_SPECS = {
    "node_lo": ("<f4", ("n", 3)), "node_hi": ("<f4", ("n", 3)), "node_center": ("<f4", ("n", 3)),
    "node_radius": ("<f4", ("n",)), "node_range": ("<f8", ("n", 2)), "node_left": ("<i4", ("n",)),
    "node_right": ("<i4", ("n",)), "node_end": ("<i4", ("n",)), "node_leaf_start": ("<i4", ("n",)),
    "node_leaf_end": ("<i4", ("n",)), "leaf_node": ("<i4", ("L",)), "leaf_vertex_start": ("<i8", ("L",)),
    "leaf_vertex_count": ("<i4", ("L",)), "leaf_index_start": ("<i8", ("L",)),
    "leaf_index_count": ("<i4", ("L",)), "positions": ("<f4", ("V", 3)), "normals": ("<f4", ("V", 3)),
    "colors": ("|u1", ("V", 4)), "indices": ("<u2", ("I",)), "triangle_ids": ("<i4", ("T",)),
}  # fmt: skip
# Files whose code determines the bytes of a built tree: an edit to any of them invalidates caches
# even when nobody remembered to bump the package version (the usual case during development).
_FINGERPRINT_MODULES = ("tree.py", "kdtree.py", "geometry.py", "synth.py", "ply.py")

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
    # that open ran (see "Content validation" in the module docstring).
    file_id: tuple[int, int, int, int] | None = None


def file_id(st: os.stat_result) -> tuple[int, int, int, int]:
    """(device, inode, size, mtime_ns): names one version of a cache file (``os.replace`` makes a new inode)."""
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


def _align(n: int) -> int:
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
        here = Path(__file__).resolve().parent
        for name in _FINGERPRINT_MODULES:
            try:
                h.update(name.encode() + b"\0" + (here / name).read_bytes() + b"\0")
            except OSError:
                h.update(name.encode() + b"\0<missing>\0")
        _fingerprint = h.hexdigest()[:16]
    from parrender import __version__

    return {"parrender": __version__, "code": _fingerprint}


def _le(array: np.ndarray) -> np.ndarray:
    """C-contiguous and explicitly little-endian; a no-op (no copy) for native arrays on x86/ARM."""
    dt = array.dtype if array.dtype.byteorder == "|" else array.dtype.newbyteorder("<")
    return np.ascontiguousarray(array, dtype=dt)


def _crc(buf: np.ndarray) -> int:
    return zlib.crc32(memoryview(buf).cast("B")) if buf.nbytes else 0


def save_tree(path: str | os.PathLike, tree: KdTree, source_info: dict[str, Any]) -> int:
    """Write ``tree`` to ``path`` atomically; return the file size in bytes.

    ``source_info`` must be JSON-serializable; it is stored verbatim as the header's ``source``
    section (identity plus whatever model metadata the caller wants back on a cache hit).

    The file is written to a unique temp file in the same directory, fsynced and moved over
    ``path`` with ``os.replace``: concurrent writers of the same cache each produce a complete
    file and the last rename wins; readers see either the old or a new complete file. The temp
    file is removed on any error.
    """
    path = Path(path)
    items = [(name, _le(np.asarray(array))) for name, array in tree.array_items()]
    arrays = [a for _, a in items]
    entries, offset = [], 0
    for (name, a), crc in zip(items, _crc_many(arrays)):
        entries.append(
            {"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "offset": offset,
             "nbytes": int(a.nbytes), "crc32": crc}
        )  # fmt: skip
        offset = _align(offset + a.nbytes)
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
        "source": source_info,
        "counts": {"nodes": tree.node_count, "leaves": tree.leaf_count, "triangles": tree.triangle_count,
                   "vertices": tree.vertex_count},
        "data_size": data_size,
        "arrays": entries,
    }  # fmt: skip
    hbytes = json.dumps(header, separators=(",", ":"), allow_nan=False).encode("utf-8")
    data_start = _align(_PREFIX.size + len(hbytes))

    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(_PREFIX.pack(MAGIC, FORMAT_VERSION, zlib.crc32(hbytes), len(hbytes)))
            f.write(hbytes)
            pos = _PREFIX.size + len(hbytes)
            for entry, a in zip(entries, arrays):
                target = data_start + entry["offset"]
                f.write(b"\0" * (target - pos))
                if a.nbytes:
                    f.write(memoryview(a).cast("B"))
                pos = target + a.nbytes
            f.flush()
            # mkstemp makes 0600; a cache is as readable as any file this process would create.
            os.fchmod(f.fileno(), 0o644 & ~_umask())
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(path.parent)
    _remove_abandoned_temps(path)
    return data_start + data_size


_ABANDONED_AFTER_S = 3600.0


def _remove_abandoned_temps(path: Path) -> None:
    # A writer killed with SIGKILL cannot clean up; its temp file is recognizable by name. An
    # hour is far longer than any write takes, so a temp that old belongs to no live writer.
    now = time.time()
    for tmp in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        try:
            if now - tmp.stat().st_mtime > _ABANDONED_AFTER_S:
                tmp.unlink()
        except OSError:
            pass


def _umask() -> int:
    # os.umask can only be read by setting it, which races with other threads creating files;
    # Linux reports it in /proc instead. Elsewhere assume the common 022.
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o022


def _fsync_dir(directory: Path) -> None:
    # Makes the rename itself durable; best effort (not every platform/file system allows it).
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def read_header(path: str | os.PathLike) -> CacheHeader:
    """Read and validate the header of a cache file (no array bytes are read).

    Checks magic, format version, header crc, JSON, array names/dtypes/shapes/offsets and that the
    file is exactly as long as the header says. Raises :class:`CacheError`.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return _read_header(f, path, os.fstat(f.fileno()).st_size)
    except FileNotFoundError:
        raise CacheError(path, "missing") from None
    except OSError as e:
        raise CacheError(path, "unreadable", str(e)) from e


def _read_header(f, path: Path, size: int) -> CacheHeader:
    prefix = f.read(_PREFIX.size)
    if len(prefix) < _PREFIX.size:
        raise CacheError(path, "truncated", f"file is {size} bytes, shorter than the fixed prefix")
    magic, version, hcrc, hlen = _PREFIX.unpack(prefix)
    if magic != MAGIC:
        raise CacheError(path, "bad magic", repr(magic))
    if version != FORMAT_VERSION:
        raise CacheError(path, "version mismatch", f"file has format {version}, expected {FORMAT_VERSION}", stale=True)
    if hlen > _MAX_HEADER or _PREFIX.size + hlen > size:
        raise CacheError(path, "truncated", f"header length {hlen} exceeds file size {size}")
    hbytes = f.read(hlen)
    if len(hbytes) != hlen:
        raise CacheError(path, "truncated", "file shrank while reading the header")
    if zlib.crc32(hbytes) != hcrc:
        raise CacheError(path, "checksum mismatch at header")
    try:
        raw = json.loads(hbytes.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:  # "[[[[..." nests too deep
        raise CacheError(path, "header JSON invalid", str(e)) from e
    try:
        header = _decode_header(path, raw, _align(_PREFIX.size + hlen))
    except CacheError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as e:  # int(Infinity) overflows
        raise CacheError(path, "header JSON invalid", f"{type(e).__name__}: {e}") from e
    expected = header.data_start + header.data_size
    if size != expected:
        reason = "truncated" if size < expected else "size mismatch"
        raise CacheError(path, reason, f"file is {size} bytes, header says {expected}")
    return header


def _decode_header(path: Path, raw: dict[str, Any], data_start: int) -> CacheHeader:
    if raw.get("format_version") != FORMAT_VERSION:
        raise CacheError(path, "version mismatch", f"header says {raw.get('format_version')}", stale=True)
    data_size = _int(raw["data_size"], "data_size")
    arrays, seen = [], set()
    allowed = set(KdTree.ARRAY_FIELDS)
    for e in raw["arrays"]:
        name = str(e["name"])
        if name not in allowed or name in seen:
            raise CacheError(path, "header JSON invalid", f"unexpected array {name!r}")
        seen.add(name)
        dt = np.dtype(str(e["dtype"]))
        # Only plain numeric dtypes with an explicit byte order: never object or structured ones.
        if dt.kind not in "biuf" or dt.str != str(e["dtype"]) or dt.str[0] not in "<|":
            raise CacheError(path, "header JSON invalid", f"array {name}: unsupported dtype {e['dtype']!r}")
        shape = tuple(_int(s, f"array {name}: shape") for s in e["shape"])
        offset, nbytes = _int(e["offset"], f"array {name}: offset"), _int(e["nbytes"], f"array {name}: nbytes")
        # math.prod in Python integers: np.prod in int64 wraps, and a wrapped product of 0 would pass
        if any(s < 0 for s in shape) or nbytes != math.prod(shape) * dt.itemsize:
            raise CacheError(path, "header JSON invalid", f"array {name}: shape {shape} does not match {nbytes} bytes")
        if offset < 0 or offset % ALIGN or offset + nbytes > data_size:
            raise CacheError(path, "header JSON invalid", f"array {name}: offset {offset} out of range")
        arrays.append(ArrayEntry(name, dt.str, shape, offset, nbytes, _int(e["crc32"], f"array {name}: crc32")))
    missing = allowed - _OPTIONAL_ARRAYS - seen
    if missing:
        raise CacheError(path, "header JSON invalid", f"missing arrays {sorted(missing)}")
    _check_no_overlap(path, arrays)
    _check_array_shapes(path, arrays)
    norm = raw["normalization"]
    center = tuple(float(c) for c in norm["center"])
    if len(center) != 3:
        raise ValueError("normalization center must have 3 components")
    scale = float(norm["scale"])
    if not (all(math.isfinite(c) for c in center) and math.isfinite(scale) and scale > 0):
        raise ValueError(f"normalization must be finite with a positive scale, got {norm!r}")
    closed = raw["closed_surface"]
    if isinstance(closed, bool) or closed not in (-1, 0, 1):
        raise ValueError(f"closed_surface must be -1, 0 or 1, got {closed!r}")
    return CacheHeader(
        format_version=int(raw["format_version"]),
        producer=dict(raw["producer"]),
        params=BuildParams(**raw["params"]),
        normalization=Normalization(center=center, scale=scale),  # type: ignore[arg-type]
        closed_surface=int(closed),
        source=dict(raw["source"]),
        arrays=tuple(arrays),
        data_start=data_start,
        data_size=data_size,
        raw=raw,
    )


def _int(value: Any, what: str) -> int:
    """``value`` if it is a JSON integer; a float, string or bool would otherwise be coerced silently."""
    if type(value) is not int:
        raise ValueError(f"{what}: expected an integer, got {value!r}")
    return value


def _check_no_overlap(path: Path, arrays: list[ArrayEntry]) -> None:
    """No two arrays share a byte: otherwise a write-once file could alias, say, indices onto positions."""
    placed = sorted((e for e in arrays if e.nbytes), key=lambda e: e.offset)
    for before, after in zip(placed, placed[1:]):
        if after.offset < before.offset + before.nbytes:
            raise CacheError(path, "header JSON invalid", f"array {after.name} at offset {after.offset} overlaps "
                             f"array {before.name} ({before.offset}..{before.offset + before.nbytes})")  # fmt: skip


def _check_array_shapes(path: Path, arrays: list[ArrayEntry]) -> None:
    """Every array has its field's dtype and rank, and the shared sizes (n, L, V, T) agree."""
    sizes: dict[str, int] = {}
    for e in arrays:
        dtype, dims = _ARRAY_SPECS[e.name]
        if e.dtype != dtype or len(e.shape) != len(dims):
            raise CacheError(path, "header JSON invalid", f"array {e.name}: {e.dtype} {list(e.shape)}, expected {dtype} "
                             f"of shape ({', '.join(map(str, dims))})")  # fmt: skip
        for dim, size in zip(dims, e.shape):
            if isinstance(dim, int):
                if size != dim:
                    raise CacheError(path, "header JSON invalid", f"array {e.name}: shape {list(e.shape)}")
            elif sizes.setdefault(dim, size) != size:
                raise CacheError(path, "header JSON invalid", f"array {e.name}: {dim} = {size}, other arrays say {sizes[dim]}")
    if "I" in sizes and "T" in sizes and sizes["I"] != 3 * sizes["T"]:
        raise CacheError(path, "header JSON invalid", f"{sizes['I']} indices for {sizes['T']} triangles")


def check_expect(path: str | os.PathLike, header: CacheHeader, expect: Expect) -> None:
    """Raise a stale :class:`CacheError` when ``header`` does not describe what ``expect`` asks for."""
    if expect.producer:
        current = producer_info()
        if header.producer != current:
            raise CacheError(path, "producer mismatch", f"file by {header.producer}, running {current}", stale=True)
    if expect.params is not None and header.params != expect.params:
        raise CacheError(path, "param mismatch", f"file built with {header.params}, wanted {expect.params}", stale=True)
    if expect.source is not None:
        diff = {k: (header.source.get(k), v) for k, v in expect.source.items() if header.source.get(k) != v}
        if diff:
            detail = ", ".join(f"{k}: cached {a!r} != current {b!r}" for k, (a, b) in sorted(diff.items()))
            raise CacheError(path, "source mismatch", detail, stale=True)


@dataclass(frozen=True)
class LoadedCache:
    """What :func:`open_cache` found: the tree, its header, the file's stat and the check applied."""

    tree: KdTree
    header: CacheHeader
    stat: os.stat_result
    verified: Verify


def load_tree(path: str | os.PathLike, expect: Expect | None = None, verify: Verify = "header") -> KdTree:
    """Map a cache file back into a :class:`KdTree` whose arrays are read-only ``np.memmap`` views.

    ``verify="header"`` (default) validates the header and exact file size but computes no
    checksum; ``verify="full"`` also checks every array's crc32, which reads the whole file. Both
    then validate the content: the node and leaf tables always, the indices and triangle ids
    unless ``expect`` pins a ``file_id`` (module docstring, "Content validation"; DB workers load
    the file the master has verified that way). ``expect`` rejects a cache built from another
    source, with other parameters or by other code (a stale :class:`CacheError`). Raises
    :class:`CacheError`; a content error's reason is ``"invalid array <name>"``.
    """
    return open_cache(path, expect, verify).tree


def open_cache(
    path: str | os.PathLike,
    expect: Expect | None = None,
    verify: Verify | Callable[[os.stat_result], Verify] = "header",
) -> LoadedCache:
    """Like :func:`load_tree`, also returning header and stat; ``verify`` may be chosen from the stat.

    Header, stat and mapping all come from one open file descriptor, so a concurrent writer's
    ``os.replace`` cannot make them disagree, and a ``verify`` callable (given the ``os.fstat`` of
    that descriptor) decides about exactly the file that is mapped.
    """
    path = Path(path)
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise CacheError(path, "missing") from None
    except OSError as e:
        raise CacheError(path, "unreadable", str(e)) from e
    with f:
        st = os.fstat(f.fileno())
        if expect is not None and expect.file_id is not None and file_id(st) != tuple(expect.file_id):
            detail = f"expected file {tuple(expect.file_id)}, found {file_id(st)}"
            raise CacheError(path, "file replaced", detail, stale=True)
        header = _read_header(f, path, st.st_size)
        if expect is not None:
            check_expect(path, header, expect)
        mode = verify(st) if callable(verify) else verify
        if mode not in ("full", "header"):
            raise ValueError(f"verify must be 'full' or 'header', got {mode!r}")
        try:
            whole = np.memmap(f, dtype=np.uint8, mode="r")  # maps this descriptor; it may close afterwards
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
    )
    validate_tables(tree, path)
    if expect is None or expect.file_id is None:
        # A pinned load maps the very file whose unpinned open ran this pass (module docstring).
        validate_leaf_geometry(tree, source_triangles=_source_triangles(header), path=path)
    return LoadedCache(tree=tree, header=header, stat=st, verified=mode)


def _source_triangles(header: CacheHeader) -> int | None:
    # model.load_model records the source mesh's triangle count; other callers may not
    count = header.source.get("triangles")
    return count if type(count) is int and count >= 0 else None


def _crc_many(arrays: list[np.ndarray]) -> list[int]:
    # zlib.crc32 releases the GIL on large buffers, so big arrays are checksummed in parallel
    # (the four geometry arrays are of similar size, which balances well).
    workers = min(len(arrays), os.cpu_count() or 1, 4)
    if workers < 2 or sum(a.nbytes for a in arrays) < (4 << 20):
        return [_crc(a) for a in arrays]
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(_crc, arrays))


def _verify_arrays(path: Path, header: CacheHeader, views: dict[str, np.ndarray]) -> None:
    values = _crc_many([views[e.name] for e in header.arrays])
    for e, value in zip(header.arrays, values):
        if value != e.crc32:
            raise CacheError(path, f"checksum mismatch at array {e.name}", f"crc32 {value:#010x} != {e.crc32:#010x}")


def _bad(path: str | os.PathLike, name: str, detail: str) -> CacheError:
    return CacheError(path, f"invalid array {name}", detail)


def _first(mask: np.ndarray) -> int:
    """Position of the first True in ``mask``, or -1 (``argmax`` alone cannot tell "none" from 0)."""
    return int(np.argmax(mask)) if mask.any() else -1


def validate_tables(tree: KdTree, path: str | os.PathLike = "<tree>") -> None:
    """Check that the node and leaf tables of ``tree`` describe a well-formed tree; raise :class:`CacheError`.

    Everything that culling kernels and the renderer index with is checked, so that no value
    read from these tables can send them outside an array: the preorder structure (children,
    subtree ends, leaf blocks, the leaf list), finite boxes and spheres, DB ranges in [0, 1] with
    ascending leaf starts, and contiguous per-leaf vertex and index runs that exactly cover
    ``positions`` and ``indices`` with at most 65535 vertices and whole triangles per leaf. Costs
    O(nodes + leaves) and reads nothing else. The error names the array and the first bad entry.
    """
    n, n_leaves = tree.node_count, tree.leaf_count
    if n == 0 or n_leaves == 0:
        raise _bad(path, "node_left", f"{n} nodes and {n_leaves} leaves: a tree has at least one of each")
    if n >= _INT32_END:  # node ids are int32; below this bound id + 1 cannot wrap either
        raise _bad(path, "node_left", f"{n} nodes do not fit int32 node ids")
    # Each test is a whole-array reduction first; the first bad entry is looked up only on failure.
    for name in ("node_lo", "node_hi", "node_center", "node_radius"):
        values = np.asarray(getattr(tree, name))
        if not np.isfinite(values).all():
            at = _first(~np.isfinite(values.reshape(n, -1)).all(axis=1))
            raise _bad(path, name, f"non-finite value at node {at}: {values[at].tolist()}")
    radius = np.asarray(tree.node_radius)
    if radius.min() < 0:
        at = _first(radius < 0)
        raise _bad(path, "node_radius", f"negative radius {radius[at]} at node {at}")
    ranges = np.asarray(tree.node_range)
    r0, r1 = ranges[:, 0], ranges[:, 1]
    # min/max propagate NaN, and NaN fails the comparison: no separate finiteness test needed
    if not (ranges.min() >= 0.0 and ranges.max() <= 1.0) or (r0 > r1).any():
        at = _first(~((r0 >= 0.0) & (r0 <= r1) & (r1 <= 1.0)))
        raise _bad(path, "node_range", f"node {at} has range {ranges[at].tolist()}, not 0 <= start <= end <= 1")

    # Preorder: node i's subtree is [i, node_end[i]); an inner node's left child is i + 1 and its
    # right child starts where the left subtree ends. Checking exactly that (rather than "children
    # have larger ids") also rules out shared children, whose DAG a culling walk would expand
    # exponentially. (int32 throughout: n < 2**31 was checked, so nothing wraps.)
    left, right = np.asarray(tree.node_left), np.asarray(tree.node_right)
    end = np.asarray(tree.node_end)
    ids = np.arange(n, dtype=np.int32)
    is_leaf = left == -1
    at = _first(is_leaf != (right == -1))
    if at >= 0:
        raise _bad(path, "node_right", f"node {at} has children {left[at]} and {right[at]}: both or neither must be -1")
    at = _first((end <= ids) | (end > n))
    if at >= 0:
        raise _bad(path, "node_end", f"node {at} has subtree end {end[at]}, outside ({at}, {n}]")
    inner = ~is_leaf
    at = _first(is_leaf & (end != ids + 1))
    if at >= 0:
        raise _bad(path, "node_end", f"leaf node {at} has subtree end {end[at]}, expected {at + 1}")
    if end[0] != n:
        raise _bad(path, "node_end", f"root subtree ends at {end[0]}, expected {n}: nodes unreachable")
    at = _first(inner & (left != ids + 1))
    if at >= 0:
        raise _bad(path, "node_left", f"node {at} has left child {left[at]}, expected {at + 1} in preorder")
    if inner[-1]:  # the last node's left child would be n
        raise _bad(path, "node_left", f"node {n - 1}, the last one, has children {left[-1]} and {right[-1]}")
    # inner nodes now have left = i + 1 < n, whose subtree ends at end[i + 1]
    at = _first(inner[:-1] & ((right[:-1] != end[1:]) | (right[:-1] >= n)))
    if at >= 0:
        raise _bad(path, "node_right", f"node {at} has right child {right[at]}, expected {end[at + 1]}, "
                   "where its left subtree ends")  # fmt: skip
    # inner nodes now have 0 < right < n; leaves' -1 is clipped to 0 and masked
    at = _first(inner & (end != end.take(right, mode="clip")))
    if at >= 0:
        raise _bad(path, "node_end", f"node {at} has subtree end {end[at]}, its right child's ends at {end[right[at]]}")

    # Leaves are numbered in preorder, so the leaves under node i are those among nodes [i, end[i]).
    leaf_ids = np.flatnonzero(is_leaf)
    leaf_node = np.asarray(tree.leaf_node)
    if leaf_ids.shape[0] != n_leaves:
        raise _bad(path, "leaf_node", f"{n_leaves} leaves listed, the node table has {leaf_ids.shape[0]}")
    at = _first(leaf_node != leaf_ids)
    if at >= 0:
        raise _bad(path, "leaf_node", f"leaf {at} is node {leaf_node[at]}, expected node {leaf_ids[at]} in preorder")
    upto = np.cumsum(is_leaf, dtype=np.int32)  # leaves among nodes [0, i]
    leaf_start = upto - is_leaf
    leaf_end = upto.take(end - 1)  # end is in (i, n], so end - 1 is a node id
    for name, want in (("node_leaf_start", leaf_start), ("node_leaf_end", leaf_end)):
        got = np.asarray(getattr(tree, name))
        at = _first(got != want)
        if at >= 0:
            raise _bad(path, name, f"node {at} says {got[at]}, its subtree's leaves are "
                       f"[{leaf_start[at]}, {leaf_end[at]})")  # fmt: skip
    starts = r0[leaf_ids]
    at = _first(starts[1:] < starts[:-1])
    if at >= 0:
        raise _bad(path, "node_range", f"leaf {at + 1} starts at {starts[at + 1]}, before leaf {at} ({starts[at]})")

    # Per-leaf runs: counts bounded first, so their int64 prefix sums cannot overflow and every
    # start that equals a prefix sum lies in [0, total].
    for kind, total, limit, multiple in (("vertex", tree.vertex_count, MAX_LEAF_VERTICES, 1),
                                         ("index", int(tree.indices.shape[0]), None, 3)):  # fmt: skip
        counts = np.asarray(getattr(tree, f"leaf_{kind}_count"))
        bad = counts < 0
        if multiple != 1:
            bad |= counts % multiple != 0
        if limit is not None:
            bad |= counts > limit
        at = _first(bad)
        if at >= 0:
            rule = f"<= {limit}" if limit is not None else f"a multiple of {multiple}"
            raise _bad(path, f"leaf_{kind}_count", f"leaf {at} has count {counts[at]}: must be >= 0 and {rule}")
        ends = np.cumsum(counts, dtype=np.int64)
        want = ends - counts  # each run starts where the previous one ends, the first at 0
        got = np.asarray(getattr(tree, f"leaf_{kind}_start"))
        at = _first(got != want)
        if at >= 0:
            raise _bad(path, f"leaf_{kind}_start", f"leaf {at} starts at {got[at]}, expected {want[at]}, "
                       "where the previous leaf ends")  # fmt: skip
        if ends[-1] != total:
            raise _bad(path, f"leaf_{kind}_count", f"leaves hold {ends[-1]} {kind} entries, the array has {total}")


_INT32_END = 1 << 31


_NO_SOURCE_BOUND = _INT32_END  # triangle_ids are int32: without a known source size, only negatives are wrong


def validate_leaf_geometry(
    tree: KdTree,
    leaf_start: int = 0,
    leaf_end: int | None = None,
    *,
    source_triangles: int | None = None,
    path: str | os.PathLike = "<tree>",
) -> None:
    """Check the indices and triangle ids of leaves ``[leaf_start, leaf_end)``; raise :class:`CacheError`.

    Every uint16 index must be below its leaf's ``leaf_vertex_count`` (so ``baseVertex + index``
    stays inside the leaf's vertices on the GPU), and every triangle id in ``[0,
    source_triangles)`` (or merely non-negative when the source size is unknown). Requires tables
    that passed :func:`validate_tables`. Reads only the given leaves' slices of ``indices`` and
    ``triangle_ids``, in a few vectorised passes: a DB worker can check exactly its share.
    """
    leaf_end = tree.leaf_count if leaf_end is None else leaf_end
    if not 0 <= leaf_start <= leaf_end <= tree.leaf_count:
        raise ValueError(f"leaf range [{leaf_start}, {leaf_end}) outside [0, {tree.leaf_count}]")
    counts = np.asarray(tree.leaf_index_count[leaf_start:leaf_end], np.int64)
    starts = np.asarray(tree.leaf_index_start[leaf_start:leaf_end], np.int64)
    nonempty = np.flatnonzero(counts)
    if nonempty.size == 0:
        return
    i0, i1 = int(starts[nonempty[0]]), int(starts[nonempty[-1]] + counts[nonempty[-1]])
    indices = np.asarray(tree.indices, np.uint16)[i0:i1]
    # Leaves are contiguous (validate_tables), so the segments between consecutive non-empty
    # starts are exactly those leaves' indices: one reduceat gives every leaf's largest index.
    largest = np.maximum.reduceat(indices, starts[nonempty] - i0)
    vertices = np.asarray(tree.leaf_vertex_count[leaf_start:leaf_end], np.int64)[nonempty]
    at = _first(largest >= vertices)
    if at >= 0:
        k = int(nonempty[at])
        s = int(starts[k])
        local = np.asarray(tree.indices[s : s + counts[k]])
        pos = _first(local >= vertices[at])
        raise _bad(path, "indices", f"index {local[pos]} at position {s + pos} exceeds leaf {leaf_start + k}'s "
                   f"{vertices[at]} vertices")  # fmt: skip
    bound = _NO_SOURCE_BOUND if source_triangles is None else int(source_triangles)
    ids = np.asarray(tree.triangle_ids, np.int32)[i0 // 3 : i1 // 3]
    # As uint32 a negative id is >= 2**31, so one max pass catches both ends of the range.
    if ids.size and int(ids.view(np.uint32).max()) >= bound:
        pos = _first((ids < 0) | (ids >= bound))
        rule = f"outside [0, {bound})" if source_triangles is not None else "negative"
        raise _bad(path, "triangle_ids", f"id {ids[pos]} at position {i0 // 3 + pos} is {rule}")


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
