"""The one entry point every command uses to get a kd-tree: :func:`load_model`.

Sources
-------
``None`` or ``"default"``
    ``synth.default_model()`` (the built-in ~500k-triangle model).
``"synth:..."``
    a synthetic model spec, e.g. ``"synth:sphere:10000"`` (see ``parrender.mesh.synth``).
anything else
    a PLY file path.

Pipeline: read/generate -> normalize (float64) -> normals -> ``build_kdtree`` -> ``save_tree``;
or, on a cache hit, ``open_cache`` (memory-mapped, zero copy).

Cache location
--------------
Every cache goes to one folder, the *cache root*: the ``cache_dir`` argument (``--cache-dir DIR``),
else the ``PARRENDER_CACHE_DIR`` environment variable, else the user cache folder
``$XDG_CACHE_HOME/parrender`` or ``~/.cache/parrender``. Nothing is ever written beside a model
unless its folder is named as the cache root. A cache is keyed by the model's *content*:

* a PLY: ``<file name>-<first 16 hex digits of the SHA-256 of its bytes>[.<params>].prcache``, so a
  model copied or moved elsewhere finds its cache, and an edited model gets a new one. Under
  ``source_check="hash"`` (the default) the hash is computed on every load anyway (to check the
  cache's identity); under ``source_check="stat"`` it is remembered in ``<cache root>/hashes/``
  keyed by the file's device, inode, size, mtime and ctime, and computed again only when one of
  them changes.
* a synthetic model: ``synth-<spec>-<hash of the spec>[.<params>].prcache``.

``[.<params>]`` is empty for the default :class:`BuildParams` and a short hash of the parameters
otherwise, so trees built with different parameters coexist instead of evicting each other; the
header records the parameters too and is checked on load.

A cache root that is not a folder, cannot be created, is read-only or full gives one
:class:`~parrender.mesh.cache.CacheWarning` naming the folder; the run still works, on a *private
copy*: the tree is written to a temporary file that is unlinked at once and used through its open
descriptor (engine workers need a file to map), so nothing is left behind.

Concurrency
-----------
Any number of processes may build, read and replace one cache at once. A build writes a temp file
created exclusively (``mkstemp``) and renames it into place (``fileio.atomic_write``), so the name
always holds some complete cache; a load keeps the descriptor of the file it validated (or the one
it wrote) in ``LoadedModel.cache_file``, and the engine's workers map that very file through it,
so a run uses one file from start to end whatever is renamed over the name meanwhile.

Validity
--------
A cache is used only when its header matches the current format version, producer (package
version and code fingerprint, see ``cache.producer_info``), build parameters and source identity.
For a PLY the identity is size + SHA-256 of the file contents (``source_check="hash"``, the
default; about 35 ms for a 40 MB file) or size + mtime (``source_check="stat"``: trusts
timestamps, skips the hash). Touching a file without changing it therefore keeps the cache under
``"hash"``. A stale or corrupt cache is rebuilt with a :class:`~parrender.mesh.cache.CacheWarning`.

Verification policy (``verify="auto"``, the default): the first time a cache file is loaded its
array checksums are verified and that fact is recorded in ``<cache root>/verified/`` keyed by the
file's device, inode, size, mtime and ctime (any rewrite, rename-over or edit changes at least one);
later loads of the same unchanged file check the header only. A cache this process just wrote is
recorded as verified (its checksums were computed from the bytes written). ``"full"`` and
``"header"`` force one mode.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import mmap
import os
import re
import stat as stat_mod
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

from parrender.fileio import atomic_write
from parrender.mesh.budget import BUILD_BYTES_PER_TRIANGLE
from parrender.mesh.cache import CacheError, CacheWarning, Expect, file_id, open_cache, save_tree
from parrender.mesh.tree import BuildParams, KdTree
from parrender.text import printable

log = logging.getLogger(__name__)

CACHE_SUFFIX = ".prcache"
ENV_CACHE_DIR = "PARRENDER_CACHE_DIR"

TIMING_KEYS = ("hash_s", "read_s", "normals_s", "build_s", "cache_load_s", "cache_write_s")
"""Keys of ``LoadedModel.timings``, always all present (0.0 for a step not taken)."""

SourceCheck = Literal["hash", "stat"]
VerifyPolicy = Literal["auto", "full", "header"]


@dataclass
class LoadedModel:
    """A kd-tree ready to render, with where it came from and what getting it cost."""

    tree: KdTree
    name: str
    source: str  # human-readable description: the absolute PLY path or the synthetic spec
    source_triangles: int  # of the source mesh (after polygon triangulation)
    source_vertices: int
    timings: dict[str, float]  # seconds per step, see TIMING_KEYS (normals_s includes normalization)
    cache_path: Path | None
    cache_hit: bool
    comments: list[str] = field(default_factory=list)  # PLY header comments
    content_hash: str | None = None  # "sha256:<hex>" of the PLY file; None for synthetic models
    verified: str | None = None  # "full" or "header": the check the loaded cache passed
    # cache.file_id of the mapped file: give it to workers as Expect(file_id=...) so that they
    # map exactly this version of the cache.
    cache_file_id: tuple[int, int, int, int] | None = None
    # The open descriptor of that very file (cache.CacheFile), held as long as the model: workers
    # map it through this, never through cache_path, which another process may have replaced.
    cache_file: Any = None


@dataclass(frozen=True)
class _Source:
    kind: Literal["ply", "synth"]
    spec: str  # "default", "synth:...", or the absolute path
    path: Path | None = None


def _resolve(source: str | os.PathLike | None) -> _Source:
    if source is None or (isinstance(source, str) and source == "default"):
        return _Source("synth", "default")
    if isinstance(source, str) and source.startswith("synth:"):
        return _Source("synth", source)
    path = Path(source).expanduser().absolute()
    return _Source("ply", str(path), path)


# --------------------------------------------------------------------------- locations


def user_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/parrender`` or ``~/.cache/parrender`` (not created)."""
    base = os.environ.get("XDG_CACHE_HOME")
    return (Path(base) if base else Path.home() / ".cache") / "parrender"


def cache_root(cache_dir: str | os.PathLike | None = None) -> Path:
    """The folder kd-tree caches go to: ``cache_dir``, else ``$PARRENDER_CACHE_DIR``, else :func:`user_cache_dir`."""
    if cache_dir is not None:
        return Path(cache_dir).expanduser()
    env = os.environ.get(ENV_CACHE_DIR)
    return Path(env).expanduser() if env else user_cache_dir()


def _params_suffix(params: BuildParams) -> str:
    if params == BuildParams():
        return ""
    digest = hashlib.sha256(json.dumps(asdict(params), sort_keys=True).encode()).hexdigest()
    return "." + digest[:10]


def _short_hash(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8", "surrogateescape")).hexdigest()[:16]


def _keyed_name(src: _Source, params: BuildParams, content_hash: str | None) -> str:
    if src.kind == "ply":
        assert src.path is not None and content_hash is not None
        stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", src.path.name)[:64]
        return f"{stem}-{content_hash.split(':')[-1][:16]}{_params_suffix(params)}{CACHE_SUFFIX}"
    label = re.sub(r"[^A-Za-z0-9_.-]+", "_", src.spec)[:64]
    return f"synth-{label}-{_short_hash(src.spec)}{_params_suffix(params)}{CACHE_SUFFIX}"


def cache_path_for(
    source: str | os.PathLike | None,
    params: BuildParams = BuildParams(),
    cache_dir: str | os.PathLike | None = None,
    content_hash: str | None = None,
) -> Path:
    """Where :func:`load_model` keeps the cache for ``source`` built with ``params`` (module docstring).

    For a PLY the name holds its content hash: ``content_hash`` (``hash_file``'s result) or, when
    not given, the file is hashed here.
    """
    src = _resolve(source)
    if src.kind == "ply" and content_hash is None:
        assert src.path is not None
        content_hash = hash_file(src.path)
    return cache_root(cache_dir) / _keyed_name(src, params, content_hash)


# --------------------------------------------------------------------------- identity


def hash_file(path: str | os.PathLike) -> str:
    """``"sha256:<hex>"`` of a file's contents.

    SHA-256 rather than BLAKE2b because it is hardware-accelerated (SHA-NI) on current x86 and
    ARM CPUs: ~1.2 GB/s against ~0.7 GB/s here. Hashes an mmap in one call, which also releases
    the GIL for the whole file.
    """
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            return "sha256:" + hashlib.sha256(b"").hexdigest()
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
            return "sha256:" + hashlib.sha256(m).hexdigest()


def _remembered_hash(path: Path, st: os.stat_result, root: Path) -> str:
    """``hash_file(path)``, remembered in ``root/hashes/`` under the file's stat (``source_check="stat"``).

    Keyed by device, inode, size, mtime and ctime: rewriting, replacing or editing the file changes
    at least one of them (ctime cannot be set back), so a remembered hash is the file's own.
    """
    memo = root / "hashes" / (_short_hash(str(path)) + ".json")
    recorded = _read_stamp(memo)
    current = _stamp_of(st)
    if (
        recorded is not None
        and all(recorded.get(k) == v for k, v in current.items())
        and isinstance(recorded.get("sha256"), str)
    ):
        return recorded["sha256"]
    content_hash = hash_file(path)
    try:  # best effort, like the verification stamps
        memo.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(memo, durable=False) as f:
            f.write(json.dumps({"path": str(path), **current, "sha256": content_hash}).encode())
    except OSError as e:
        log.debug("could not remember the hash of %s: %s", path, e)
    return content_hash


def _identity(src: _Source, st: os.stat_result | None, content_hash: str | None) -> dict[str, Any]:
    if src.kind == "synth":
        return {"kind": "synth", "spec": src.spec}
    assert st is not None
    return {
        "kind": "ply",
        "path": src.spec,
        "size": st.st_size,
        "mtime_ns": st.st_mtime_ns,
        "sha256": content_hash,
    }


def _identity_keys(src: _Source, source_check: SourceCheck) -> tuple[str, ...]:
    # The path is deliberately not part of the check: a model moved together with its cache is
    # the same model. (Caches under a cache root are keyed by path through their file name.)
    if src.kind == "synth":
        return ("kind", "spec")
    return ("kind", "size", "sha256") if source_check == "hash" else ("kind", "size", "mtime_ns")


# --------------------------------------------------------------------------- verification stamps


def _stamp_path(cache_path: Path, cache_dir: str | os.PathLike | None) -> Path:
    return cache_root(cache_dir) / "verified" / (_short_hash(str(cache_path.absolute())) + ".json")


def _stamp_of(st: os.stat_result) -> dict[str, int]:
    return {
        "dev": st.st_dev, "ino": st.st_ino, "size": st.st_size, "mtime_ns": st.st_mtime_ns, "ctime_ns": st.st_ctime_ns,
    }  # fmt: skip


def _read_stamp(stamp: Path) -> dict[str, Any] | None:
    try:
        return json.loads(stamp.read_text())
    except (OSError, ValueError):
        return None


def _write_stamp(stamp: Path, cache_path: Path, st: os.stat_result) -> None:
    # Best effort: losing a stamp only costs one more full verification.
    try:
        stamp.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(stamp, durable=False) as f:
            f.write(json.dumps({"path": str(cache_path.absolute()), **_stamp_of(st)}).encode())
    except OSError as e:
        log.debug("could not record verification of %s: %s", cache_path, e)


# --------------------------------------------------------------------------- building


def _generate(spec: str):
    from parrender.mesh import synth

    if spec == "default":
        return synth.default_model()
    return synth.parse_synth_spec(spec)


class NoTrianglesError(ValueError):
    """A PLY file read without error holds no triangles to draw (a point cloud, a range scan, zero faces).

    The message is the one line ``render`` and ``bench`` print (see ``_no_triangles``); ``mesh``
    (what was read, vertices only) and ``header`` (its ``PlyHeader``) let ``info`` describe the
    file without reading it again.
    """

    def __init__(self, path: Path, mesh, header) -> None:
        self.path = path
        self.mesh = mesh
        self.header = header
        super().__init__(_no_triangles(path, mesh, header))


def _no_triangles(path: Path, mesh, header=None) -> str:
    """What a PLY file without drawable triangles holds, in one line (it cannot be rendered)."""
    from parrender.mesh.ply import read_ply_header

    header = read_ply_header(path) if header is None else header
    elements = ", ".join(f"{e.name} ({e.count:,})" for e in header.elements)
    return (
        f"{path}: {mesh.vertex_count:,} vertices and no triangles to draw (elements: {elements or 'none'}); "
        "parrender renders triangle meshes (faces or tristrips), not point clouds"
    )


def _build(mesh, params: BuildParams, timings: dict[str, float]) -> KdTree:
    from parrender.mesh.geometry import choose_normals, normalize
    from parrender.mesh.kdtree import build_kdtree

    t = time.perf_counter()
    positions, normalization = normalize(mesh.positions)
    normals = choose_normals(mesh, positions, mesh.triangles)
    timings["normals_s"] = time.perf_counter() - t
    t = time.perf_counter()
    tree = build_kdtree(positions, mesh.triangles, normals, mesh.colors, normalization, params)
    timings["build_s"] = time.perf_counter() - t
    return tree


def _save(path: Path, tree: KdTree, info: dict[str, Any], held: list[int]) -> None:
    """Write the cache at ``path``, appending to ``held`` a descriptor of the very file written."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        save_tree(path, tree, info, on_written=lambda fd: held.append(os.dup(fd)))
    except BaseException:
        while held:  # a descriptor kept before a failed rename names no file of ours
            os.close(held.pop())
        raise


def _why_unwritable(e: OSError) -> str:
    """What a failed cache write says about its folder, in a few words."""
    if not e.errno:
        return f"cannot write there ({e})"
    reason = os.strerror(e.errno)
    if e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"not writable ({reason})"
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        return f"full ({reason})"
    return f"cannot write there ({reason})"


def _save_private(tree: KdTree, info: dict[str, Any], name: str, held: list[int]) -> Path | None:
    """Write the cache to a temporary file, unlinked at once and kept through ``held`` (None: failed too)."""
    import tempfile

    try:
        folder = Path(tempfile.mkdtemp(prefix="parrender-cache-"))
    except OSError as e:
        log.debug("no private kd-tree cache either: %s", e)
        return None
    path = folder / name
    try:
        _save(path, tree, info, held)
    except OSError as e:
        log.debug("no private kd-tree cache either: %s", e)
        return None
    finally:
        for leftover in (path, folder):
            try:
                leftover.unlink() if leftover is path else leftover.rmdir()
            except OSError:
                pass
    return path


def _cached_metadata(path: Path, info: dict[str, Any]) -> tuple[str, int, int, list[str], str | None]:
    """(name, triangles, vertices, comments, sha256) from a cache's source section.

    The header checksum only proves the bytes are as written; a section of the wrong types (a
    hand-made or foreign file) is treated like corruption, so the caller rebuilds.
    """
    name, comments = info.get("name", "model"), info.get("comments", [])
    triangles, vertices, sha = info.get("triangles", -1), info.get("vertices", -1), info.get("sha256")
    counts_ok = all(isinstance(v, int) and not isinstance(v, bool) for v in (triangles, vertices))
    if not (
        isinstance(name, str)
        and counts_ok
        and isinstance(comments, list)
        and all(isinstance(c, str) for c in comments)
        and (sha is None or isinstance(sha, str))
    ):
        raise CacheError(path, "header JSON invalid", "source section has values of the wrong type")
    return name, triangles, vertices, comments, sha


def load_model(
    source: str | os.PathLike | None = None,
    params: BuildParams = BuildParams(),
    cache: bool = True,
    cache_dir: str | os.PathLike | None = None,
    verify: VerifyPolicy = "auto",
    source_check: SourceCheck = "hash",
) -> LoadedModel:
    """Get the kd-tree for ``source`` (see module docstring), from the cache when valid.

    ``cache=False`` builds in memory and neither reads nor writes a cache. ``cache_dir`` (or
    ``PARRENDER_CACHE_DIR``) overrides where caches live. ``verify`` and ``source_check`` choose
    how much checking a cache hit gets (module docstring). A stale or corrupt cache is rebuilt
    with a :class:`~parrender.mesh.cache.CacheWarning`; a cache that cannot be written is only a
    warning too. Errors reading or building the model itself propagate (``PlyError``,
    ``ValueError``; :class:`NoTrianglesError` for a PLY that holds nothing to draw); a PLY whose
    header counts need more memory to read and build than the machine has is refused with a
    ``PlyError`` before it is read (``budget.BUILD_BYTES_PER_TRIANGLE``).
    """
    if verify not in ("auto", "full", "header"):
        raise ValueError(f"verify must be 'auto', 'full' or 'header', got {verify!r}")
    if source_check not in ("hash", "stat"):
        raise ValueError(f"source_check must be 'hash' or 'stat', got {source_check!r}")
    src = _resolve(source)
    timings = dict.fromkeys(TIMING_KEYS, 0.0)

    st = content_hash = None
    if src.kind == "ply":
        assert src.path is not None
        st = src.path.stat()  # a missing model is the caller's error: FileNotFoundError
        if not stat_mod.S_ISREG(st.st_mode):  # hashing a FIFO would wait for a writer for ever
            from parrender.mesh.ply.errors import PlyError

            raise PlyError(src.path, "not a regular file")
        t = time.perf_counter()
        if source_check == "hash" or not cache:
            content_hash = hash_file(src.path)
        else:
            content_hash = _remembered_hash(src.path, st, cache_root(cache_dir))
        timings["hash_s"] = time.perf_counter() - t
    identity = _identity(src, st, content_hash)

    root = cache_root(cache_dir) if cache else None
    path = root / _keyed_name(src, params, content_hash) if root is not None else None
    if path is not None and root.is_dir():

        def chooser(candidate: Path):
            def choose(file_st: os.stat_result) -> str:
                if verify != "auto":
                    return verify
                recorded = _read_stamp(_stamp_path(candidate, cache_dir))
                current = _stamp_of(file_st)
                trusted = recorded is not None and all(recorded.get(k) == v for k, v in current.items())
                return "header" if trusted else "full"

            return choose

        expect = Expect(params=params, source={k: identity[k] for k in _identity_keys(src, source_check)})
        t = time.perf_counter()
        hit, problem = None, None
        try:
            hit = open_cache(path, expect, chooser(path))
            meta = _cached_metadata(path, hit.header.source)
        except CacheError as e:
            hit = None
            if e.reason != "missing":
                problem = e
        if hit is None and problem is not None:
            kind = "stale" if problem.stale else "corrupt"
            warnings.warn(f"rebuilding {kind} kd-tree cache: {problem}", CacheWarning, stacklevel=2)
        if hit is not None:
            timings["cache_load_s"] = time.perf_counter() - t
            if hit.verified == "full" and verify == "auto":
                _write_stamp(_stamp_path(path, cache_dir), path, hit.stat)
            name, triangles, vertices, comments, _ = meta
            log.info(
                "kd-tree cache hit %s (%s check, %.1f ms)", path, hit.verified, 1e3 * timings["cache_load_s"]
            )
            return LoadedModel(
                tree=hit.tree, name=printable(name, 200), source=src.spec, source_triangles=triangles,
                source_vertices=vertices, timings=timings, cache_path=path, cache_hit=True, comments=comments,
                content_hash=content_hash, verified=hit.verified, cache_file_id=file_id(hit.stat),
                cache_file=hit.file,
            )  # fmt: skip

    t = time.perf_counter()
    if src.kind == "ply":
        from parrender.mesh.ply import read_ply

        assert src.path is not None
        mesh = read_ply(src.path, reserve_bytes_per_triangle=BUILD_BYTES_PER_TRIANGLE)
        timings["read_s"] = time.perf_counter() - t
        if mesh.triangle_count == 0:
            from parrender.mesh.ply import read_ply_header

            raise NoTrianglesError(src.path, mesh, read_ply_header(src.path))
        name = printable(
            getattr(mesh, "name", None) or src.path.stem, 200
        )  # a file name may hold escape codes
        after = src.path.stat()
        unchanged = (after.st_size, after.st_mtime_ns) == (st.st_size, st.st_mtime_ns)
    else:
        mesh = _generate(src.spec)
        timings["read_s"] = time.perf_counter() - t
        name = getattr(mesh, "name", None) or src.spec
        unchanged = True
    tree = _build(mesh, params, timings)

    info = {
        **identity,
        "name": name,
        "triangles": int(mesh.triangle_count),
        "vertices": int(mesh.vertex_count),
        "comments": [str(c) for c in getattr(mesh, "comments", [])],
    }
    loaded = LoadedModel(
        tree=tree, name=name, source=src.spec, source_triangles=info["triangles"], source_vertices=info["vertices"],
        timings=timings, cache_path=None, cache_hit=False, comments=info["comments"], content_hash=content_hash,
    )  # fmt: skip
    if path is None:
        return loaded
    if not unchanged:
        # The file changed while we read it: the hash may not describe what we built from.
        warnings.warn(
            f"{src.spec} changed while being read; not caching its kd-tree", CacheWarning, stacklevel=2
        )
        return loaded
    held: list[int] = []  # the descriptor of the very file this build wrote
    written = _keep(path, root, tree, info, timings, held)
    if written is None:
        return loaded
    # Serve the mapped file, not the build's heap arrays, so a fresh build behaves exactly like a
    # later cache hit (and workers spawned later map the same pages). It is mapped through the
    # descriptor kept while writing: another process may have renamed its own build over the name
    # since, and this run must use the file it built from start to end.
    t = time.perf_counter()
    try:
        fresh = open_cache(written, None, "header", fd=held[0])
    except CacheError as e:
        msg = f"kd-tree cache just written is unreadable, using the in-memory tree: {e}"
        warnings.warn(msg, CacheWarning, stacklevel=2)
        return loaded
    finally:
        for fd in held:
            os.close(fd)
    timings["cache_load_s"] = time.perf_counter() - t
    loaded.tree = fresh.tree
    loaded.cache_file_id = file_id(fresh.stat)
    loaded.cache_file = fresh.file
    if written != path:  # a private copy: gone from every folder, held by its descriptor only
        return loaded
    _write_stamp(_stamp_path(written, cache_dir), written, fresh.stat)
    loaded.cache_path = written
    loaded.verified = "header"
    return loaded


def _keep(path: Path, root: Path, tree: KdTree, info: dict[str, Any], timings: dict[str, float],
          held: list[int]) -> Path | None:  # fmt: skip
    """Write the cache at ``path``; where the cache root refuses it, one warning and a private copy.

    Returns the path written (``path``, or the private copy's, already unlinked), or None when no
    file could be written at all; ``held`` gets the descriptor of the file written.
    """
    t = time.perf_counter()
    problem = None
    if root.exists() and not root.is_dir():
        problem = "is not a folder"
    else:
        try:
            _save(path, tree, info, held)
        except OSError as e:
            problem = _why_unwritable(e)
    if problem is None:
        timings["cache_write_s"] = time.perf_counter() - t
        return path
    private = _save_private(tree, info, path.name, held)
    then = "this run uses a private copy" if private is not None else "this run goes without a cache file"
    warnings.warn(
        f"kd-tree cache folder {printable(str(root))}: {problem}; {then} "
        f"(set {ENV_CACHE_DIR} or --cache-dir to a writable folder to keep it)",
        CacheWarning,
        stacklevel=3,
    )
    timings["cache_write_s"] = time.perf_counter() - t
    return private
