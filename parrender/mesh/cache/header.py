"""Reading and checking a cache file's header: structure, sizes, and whether it describes what the caller wants.

Everything here is decided from the fixed prefix and the JSON header alone, without reading an
array byte: magic, version, header crc and JSON, field names, dtypes, shapes, offsets (inside the
data, 64-byte aligned, no two arrays sharing a byte), the exact file size, and (``check_expect``)
producer, build parameters and source identity.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from parrender.mesh.tree import BuildParams, KdTree, Normalization

from .format import (
    ALIGN,
    ARRAY_SPECS,
    FORMAT_VERSION,
    MAGIC,
    MAX_HEADER,
    OPTIONAL_ARRAYS,
    PREFIX,
    ArrayEntry,
    CacheError,
    CacheHeader,
    Expect,
    align,
    producer_info,
)


def read_header(path: str | os.PathLike) -> CacheHeader:
    """Read and validate the header of a cache file (no array bytes are read).

    Checks magic, format version, header crc, JSON, array names/dtypes/shapes/offsets and that the
    file is exactly as long as the header says. Raises :class:`CacheError`.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return read_header_from(f, path, os.fstat(f.fileno()).st_size)
    except FileNotFoundError:
        raise CacheError(path, "missing") from None
    except OSError as e:
        raise CacheError(path, "unreadable", str(e)) from e


def read_header_from(f, path: Path, size: int) -> CacheHeader:
    """The header of the open cache file ``f`` of ``size`` bytes (see ``read_header``)."""
    prefix = f.read(PREFIX.size)
    if len(prefix) < PREFIX.size:
        raise CacheError(path, "truncated", f"file is {size} bytes, shorter than the fixed prefix")
    magic, version, hcrc, hlen = PREFIX.unpack(prefix)
    if magic != MAGIC:
        raise CacheError(path, "bad magic", repr(magic))
    if version != FORMAT_VERSION:
        raise CacheError(
            path, "version mismatch", f"file has format {version}, expected {FORMAT_VERSION}", stale=True
        )
    if hlen > MAX_HEADER or PREFIX.size + hlen > size:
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
        header = _decode_header(path, raw, align(PREFIX.size + hlen))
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
        offset, nbytes = (
            _int(e["offset"], f"array {name}: offset"),
            _int(e["nbytes"], f"array {name}: nbytes"),
        )
        # math.prod in Python integers: np.prod in int64 wraps, and a wrapped product of 0 would pass
        if any(s < 0 for s in shape) or nbytes != math.prod(shape) * dt.itemsize:
            raise CacheError(
                path, "header JSON invalid", f"array {name}: shape {shape} does not match {nbytes} bytes"
            )
        if offset < 0 or offset % ALIGN or offset + nbytes > data_size:
            raise CacheError(path, "header JSON invalid", f"array {name}: offset {offset} out of range")
        arrays.append(
            ArrayEntry(name, dt.str, shape, offset, nbytes, _int(e["crc32"], f"array {name}: crc32"))
        )
    missing = allowed - OPTIONAL_ARRAYS - seen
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
        lod_build_s=_seconds(raw.get("lod_build_s", 0.0)),
        source=dict(raw["source"]),
        arrays=tuple(arrays),
        data_start=data_start,
        data_size=data_size,
        raw=raw,
    )


def _seconds(value: Any) -> float:
    """A recorded duration: a finite, non-negative JSON number."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
        raise ValueError(f"lod_build_s must be a non-negative number of seconds, got {value!r}")
    return float(value)


def _int(value: Any, what: str) -> int:
    """``value`` if it is a JSON integer; a float, string or bool would otherwise be coerced silently."""
    if type(value) is not int:
        raise ValueError(f"{what}: expected an integer, got {value!r}")
    return value


def _check_no_overlap(path: Path, arrays: list[ArrayEntry]) -> None:
    """No two arrays share a byte: otherwise a write-once file could alias, say, indices onto positions."""
    placed = sorted((e for e in arrays if e.nbytes), key=lambda e: e.offset)
    for before, after in itertools.pairwise(placed):
        if after.offset < before.offset + before.nbytes:
            raise CacheError(path, "header JSON invalid", f"array {after.name} at offset {after.offset} overlaps "
                             f"array {before.name} ({before.offset}..{before.offset + before.nbytes})")  # fmt: skip


def _check_array_shapes(path: Path, arrays: list[ArrayEntry]) -> None:
    """Every array has its field's dtype and rank, and the shared sizes (n, L, V, T) agree."""
    sizes: dict[str, int] = {}
    for e in arrays:
        dtype, dims = ARRAY_SPECS[e.name]
        if e.dtype != dtype or len(e.shape) != len(dims):
            raise CacheError(path, "header JSON invalid", f"array {e.name}: {e.dtype} {list(e.shape)}, expected {dtype} "
                             f"of shape ({', '.join(map(str, dims))})")  # fmt: skip
        for dim, size in zip(dims, e.shape):
            if isinstance(dim, int):
                if size != dim:
                    raise CacheError(path, "header JSON invalid", f"array {e.name}: shape {list(e.shape)}")
            elif sizes.setdefault(dim, size) != size:
                raise CacheError(
                    path,
                    "header JSON invalid",
                    f"array {e.name}: {dim} = {size}, other arrays say {sizes[dim]}",
                )
    if "I" in sizes and "T" in sizes and sizes["I"] != 3 * sizes["T"]:
        raise CacheError(path, "header JSON invalid", f"{sizes['I']} indices for {sizes['T']} triangles")


def check_expect(path: str | os.PathLike, header: CacheHeader, expect: Expect) -> None:
    """Raise a stale :class:`CacheError` when ``header`` does not describe what ``expect`` asks for."""
    if expect.producer:
        current = producer_info()
        if header.producer != current:
            raise CacheError(
                path, "producer mismatch", f"file by {header.producer}, running {current}", stale=True
            )
    if expect.params is not None and header.params != expect.params:
        raise CacheError(
            path, "param mismatch", f"file built with {header.params}, wanted {expect.params}", stale=True
        )
    if expect.source is not None:
        diff = {k: (header.source.get(k), v) for k, v in expect.source.items() if header.source.get(k) != v}
        if diff:
            detail = ", ".join(f"{k}: cached {a!r} != current {b!r}" for k, (a, b) in sorted(diff.items()))
            raise CacheError(path, "source mismatch", detail, stale=True)
