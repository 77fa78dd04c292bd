"""Hostile input: fuzzed PLY files, damaged or forged kd-tree caches, fuzzed configs, and the
privacy of shared-memory segments.

What the neighbouring test files already cover is not repeated here: test_ply.py checks the
reader's messages for hand-made bad files and flips body bytes of one file; test_cache.py damages
cache files at the ``load_tree`` level; test_model.py covers stale versions/producers/params and
one flipped byte through ``load_model``; test_config.py fuzzes ``parse_config`` with small dicts.
This file adds the structure-aware PLY mutation fuzzer (``scripts/fuzz_ply.py``, a short run),
regression tests for what it found, damage to every region of a cache file through ``load_model``,
forged cache headers, pickle payloads, TOML text fuzzing and mutations of the shipped configs.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import re
import shutil
import struct
import sys
import threading
import time
import tomllib
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest
from conftest import MODELS
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from parrender.config import ConfigError, load_config, resolve_config, shipped_config_dir
from parrender.decomp.compound import compile_plan
from parrender.mesh import cache, model
from parrender.mesh.cache import CacheError, CacheWarning, load_tree, read_header
from parrender.mesh.model import load_model
from parrender.mesh.ply import PlyError, read_ply, write_ply
from parrender.mesh.synth import sphere

ROOT = Path(__file__).resolve().parents[1]
SHARED_MODELS = MODELS

sys.path.insert(0, str(ROOT / "scripts"))
import fuzz_ply

# --------------------------------------------------------------------------------------------
# PLY: a short run of the mutation fuzzer


def test_fuzzer_short_run_only_reads_or_raises_ply_error():
    # The systematic pass (every header line boundary truncated, every line deleted, counts set
    # to huge / negative / non-numeric values, list counts set to 0/1/2/255/max, ...) plus 300
    # random mutations; each read in a child process, so a hang or crash is attributed to its
    # input instead of stopping the test run. Bounds-checked kernels are for the script's long
    # runs: compiling them costs more than this whole test.
    summary = fuzz_ply.fuzz(300, seed=0, models=SHARED_MODELS, boundscheck=False, grow_sizes=(100, 1000))
    report = "\n".join(f"{r.status}: {r.label}\n{(r.detail or '')[-600:]}" for r in summary.failures[:10])
    assert not summary.failures, report
    labels = [r.label for r in summary.results]
    for needle in (
        "truncate after header line",
        "count ->",
        "list count at",
        "without properties",
        "\\0n after",
    ):
        assert any(needle in label for label in labels), needle
    assert summary.count("ok") > 0 and summary.count("PlyError") > 0
    assert len(summary.results) == summary.systematic + 300
    bound = max(r.peak / (fuzz_ply.MEMORY_FACTOR * r.size + fuzz_ply.MEMORY_SLACK) for r in summary.results)
    assert bound <= 1.0  # (also a failure above; stated here so the criterion is visible)


def test_fuzzer_attributes_hangs_crashes_and_broken_meshes(tmp_path):
    # The harness must notice what it is there to notice. A zero time bound makes any read a
    # "hang" (the child is killed and replaced); killing the child makes the next read a "crash".
    from parrender.mesh.mesh import Mesh

    good = fuzz_ply.generated_seeds(tmp_path)[1].data
    runner = fuzz_ply.Runner(tmp_path, timeout=600, boundscheck=False)
    try:
        assert runner.run("good", good).status == "ok"
        runner.timeout = 0
        assert runner.run("hang", good).status == "hang" and runner.proc is None
        runner.timeout = 600
        assert runner.run("restarted", good).status == "ok"
        runner.proc.kill()
        runner.proc.join()
        assert runner.run("crash", good).status == "crash"
        assert runner.run("after the crash", good).status == "ok"
    finally:
        runner.close()
    out_of_range = Mesh(positions=np.zeros((3, 3)), triangles=np.array([[0, 1, 3]], np.int32))
    assert "out of" in fuzz_ply._check_mesh(out_of_range, 100)
    nan = Mesh(positions=np.full((3, 3), np.nan), triangles=np.zeros((0, 3), np.int32))
    assert "non-finite" in fuzz_ply._check_mesh(nan, 100)
    for status in ("error", "warning", "invalid", "memory", "hang", "crash"):
        assert fuzz_ply.Result("x", 1, status, None, 0.0, 0).failed
    assert not fuzz_ply.Result("x", 1, "PlyError", None, 0.0, 0).failed


# --------------------------------------------------------------------------------------------
# PLY: regressions the fuzzer found


HEAD = [
    "ply",
    "format binary_little_endian 1.0",
    "element vertex 3",
    "property float x",
    "property float y",
    "property float z",
]
FACE = ["element face 1", "property list uchar int vertex_indices"]
VERTS = np.eye(3, dtype="<f4").tobytes()
ONE_FACE = bytes([3]) + np.array([0, 1, 2], "<i4").tobytes()


def _ply(tmp_path: Path, lines: list[str | bytes], body: bytes, name: str = "h.ply") -> Path:
    text = b"".join((line if isinstance(line, bytes) else line.encode()) + b"\n" for line in lines)
    path = tmp_path / name
    path.write_bytes(text + b"end_header\n" + body)
    return path


@pytest.mark.parametrize("count", ["\xb2", "\xb9\xb2"])
def test_superscript_digit_count_is_ply_error(tmp_path, count):
    # latin-1 0xB2 is '²': str.isdigit() accepts it and int() does not
    lines = HEAD[:2] + [b"element vertex " + count.encode("latin-1")] + HEAD[3:] + FACE
    with pytest.raises(PlyError, match="not a non-negative integer") as info:
        read_ply(_ply(tmp_path, lines, VERTS + ONE_FACE))
    assert info.value.line == 3


def test_count_beyond_int_conversion_limit_is_ply_error(tmp_path):
    lines = HEAD + ["element face " + "9" * 5000, FACE[1]]
    with pytest.raises(PlyError, match="5000 digits") as info:
        read_ply(_ply(tmp_path, lines, VERTS + ONE_FACE))
    assert info.value.line == 7 and len(str(info.value)) < 300
    # leading zeros do not make a number large
    lines = HEAD + ["element face " + "0" * 40 + "1", FACE[1]]
    assert read_ply(_ply(tmp_path, lines, VERTS + ONE_FACE)).triangle_count == 1


@pytest.mark.parametrize("count", [2**62, 2**63 + 5, 10**19 - 1])
def test_element_without_properties_and_huge_count(tmp_path, count):
    # zero-byte records: nothing to read, whatever the count says (numpy refuses such a shape)
    lines = HEAD + [f"element marker {count}"] + FACE
    mesh = read_ply(_ply(tmp_path, lines, VERTS + ONE_FACE))
    assert mesh.vertex_count == 3 and mesh.triangle_count == 1


def test_property_named_like_the_internal_count_field(tmp_path):
    lines = HEAD + FACE + [b"property uchar vertex_indices\x00n"]
    with pytest.raises(PlyError, match="control character") as info:
        read_ply(_ply(tmp_path, lines, VERTS + ONE_FACE + b"\x07"))
    assert info.value.line == 9


def test_many_properties_still_checked_for_duplicates(tmp_path):
    # the duplicate check is a set lookup now (it was a scan: 20000 properties took 11 s)
    extra = [f"property uchar a{k}" for k in range(20000)]
    lines = HEAD + ["element extra 1"] + extra + FACE
    mesh = read_ply(_ply(tmp_path, lines, VERTS + bytes(20000) + ONE_FACE))
    assert mesh.triangle_count == 1
    with pytest.raises(PlyError, match="duplicate property 'a19998'") as info:
        read_ply(_ply(tmp_path, HEAD + ["element extra 1"] + extra + ["property uchar a19998"] + FACE, b""))
    assert info.value.line == 8 + 20000


def test_float_color_overflow_is_silent(tmp_path):
    lines = [
        "ply",
        "format ascii 1.0",
        "element vertex 3",
        "property float x",
        "property float y",
        "property float z",
        "property double red",
        "property double green",
        "property double blue",
    ]
    path = _ply(tmp_path, lines, b"0 0 0 1e300 -1e300 inf\n1 0 0 nan 0 0\n0 1 0 1 1 1\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mesh = read_ply(path)
    np.testing.assert_array_equal(mesh.colors[:, :3], [[255, 0, 255], [0, 0, 0], [255, 255, 255]])


def test_fifo_and_directory_are_refused_without_blocking(tmp_path):
    fifo = tmp_path / "model.ply"
    os.mkfifo(fifo)
    outcome = []

    def read():
        try:
            read_ply(fifo)
        except PlyError as e:
            outcome.append(str(e))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    reader.join(60)
    if reader.is_alive():  # unblock the stuck open() so the test run can go on, then fail
        os.close(os.open(fifo, os.O_WRONLY))
        pytest.fail("read_ply blocked opening a FIFO")
    assert outcome and "not a regular file" in outcome[0]
    with pytest.raises(PlyError, match="not a regular file"):
        read_ply(tmp_path)


def test_file_gone_before_mapping_is_ply_error(tmp_path, monkeypatch):
    from parrender.mesh.ply import reader

    path = _ply(tmp_path, HEAD + FACE, VERTS + ONE_FACE)

    def vanished(p):
        raise FileNotFoundError(2, "No such file or directory")

    monkeypatch.setattr(reader, "_map", vanished)
    with pytest.raises(PlyError, match="cannot map"):
        read_ply(path)


# --------------------------------------------------------------------------------------------
# Caches through load_model: every kind of damage is detected and rebuilt


@pytest.fixture(autouse=True)
def isolated_cache(tmp_path, monkeypatch):
    """No test touches the real user cache."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv(model.ENV_CACHE_DIR, raising=False)
    return tmp_path / "xdg" / "parrender"


def _model_ply(directory: Path, seed: int = 0) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / "ball.ply"
    write_ply(path, sphere(600, seed=seed), comments=["hostile test model"])
    return path


@pytest.fixture
def ply(tmp_path) -> Path:
    return _model_ply(tmp_path / "models")


def _same_tree(a, b) -> bool:
    return all(np.array_equal(x, getattr(b, name)) for name, x in a.array_items()) and (
        a.normalization == b.normalization and a.params == b.params
    )


def _rebuilt(ply: Path, reference, match: str = "rebuilding", **kwargs):
    """load_model must warn, rebuild, return the fresh tree, and leave a valid cache behind."""
    with pytest.warns(CacheWarning, match=match):
        m = load_model(ply, **kwargs)
    assert not m.cache_hit
    assert _same_tree(m.tree, reference)
    load_tree(m.cache_path, verify="full")  # the file left behind is whole
    with warnings.catch_warnings():
        warnings.simplefilter("error", CacheWarning)
        again = load_model(ply, **kwargs)
    assert again.cache_hit and _same_tree(again.tree, reference)
    return m


def _after_the_file_clock_passes(path: Path) -> None:
    """Return once a file written beside ``path`` gets a later ctime than ``path`` has.

    File times come from the kernel's coarse clock: an edit within the tick of the rebuild that was
    just stamped would keep its ctime (the verification stamp's known blind spot,
    docs/reliability-files.md). A fixed sleep is not enough on a VM whose clock ticks late under
    load, so this watches the clock that stamps the files."""
    stamped = path.stat().st_ctime_ns
    probe = path.with_name(path.name + ".clock-probe")
    deadline = time.monotonic() + 10.0
    try:
        while True:
            probe.write_bytes(b"")
            if probe.stat().st_ctime_ns > stamped or time.monotonic() > deadline:
                return
            time.sleep(0.005)
    finally:
        probe.unlink(missing_ok=True)


def _flip(path: Path, offset: int, restore_mtime: bool = False) -> None:
    """XOR one byte of ``path`` in place, leaving it with a ctime other than the one it had.

    The ctime is what the verification stamp trusts; the edit itself is what is under test, so where
    the kernel's clock has not moved past the old ctime (a blind spot of file times, not of the
    cache), the file is touched again until its ctime differs."""
    _after_the_file_clock_passes(path)
    st = path.stat()
    with open(path, "r+b") as f:
        f.seek(offset)
        byte = f.read(1)[0]
        f.seek(offset)
        f.write(bytes([byte ^ 0x24]))
    after = path.stat()
    deadline = time.monotonic() + 10.0
    while after.st_ctime_ns == st.st_ctime_ns and time.monotonic() < deadline:
        time.sleep(0.005)
        os.utime(path, ns=(after.st_atime_ns, after.st_mtime_ns))  # sets the ctime to now
        after = path.stat()
    if restore_mtime:
        os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert path.stat().st_ctime_ns != st.st_ctime_ns, f"{path}: the file clock never moved past its ctime"


def _regions(path: Path) -> dict[str, int]:
    """One offset inside every field of the prefix, the header JSON and every array."""
    header = read_header(path)
    hlen = struct.unpack_from("<Q", path.read_bytes(), 16)[0]
    regions = {
        "magic": 3,
        "version": 8,
        "header crc": 13,
        "header length": 16,
        "header start": 24,
        "header middle": 24 + hlen // 2,
        "header end": 24 + hlen - 1,
    }
    for e in header.arrays:
        if e.nbytes:
            regions[f"array {e.name}"] = header.data_start + e.offset + e.nbytes // 2
    return regions


def test_flipped_byte_in_every_region_rebuilds(ply):
    reference = load_model(ply, cache=False).tree
    first = load_model(ply)
    regions = _regions(first.cache_path)
    assert len([k for k in regions if k.startswith("array")]) == len(read_header(first.cache_path).arrays)
    del first
    for where, offset in regions.items():
        # the stamp recorded by the previous (re)build trusts this exact file: an in-place edit
        # changes its ctime, so "auto" verifies fully again, even with the mtime put back
        _flip(model.cache_path_for(ply), offset, restore_mtime=where == "array positions")
        try:
            _rebuilt(ply, reference)
        except (AssertionError, pytest.fail.Exception) as e:
            raise AssertionError(f"byte {offset} ({where}) flipped: {e}") from e


@pytest.mark.parametrize("where", ["prefix", "header", "data start", "arrays", "last byte", "appended"])
def test_truncated_or_extended_cache_rebuilds(ply, where):
    reference = load_model(ply, cache=False).tree
    path = load_model(ply).cache_path
    raw = path.read_bytes()
    header = read_header(path)
    middle = next(e for e in header.arrays if e.name == "positions")
    cut = {
        "prefix": 20,
        "header": 24 + (header.data_start - 24) // 2,
        "data start": header.data_start,
        "arrays": header.data_start + middle.offset + 5,
        "last byte": len(raw) - 1,
    }
    tmp = path.with_suffix(".damaged")
    tmp.write_bytes(raw + b"\0" if where == "appended" else raw[: cut[where]])
    os.replace(tmp, path)  # as a copy tool would leave it
    _rebuilt(ply, reference, match="corrupt")


@pytest.mark.parametrize("field", ["prefix", "json"])
def test_cache_from_a_newer_format_version_rebuilds(ply, field):
    reference = load_model(ply, cache=False).tree
    path = load_model(ply).cache_path
    if field == "prefix":
        with open(path, "r+b") as f:
            f.seek(8)
            f.write(struct.pack("<I", cache.FORMAT_VERSION + 1))
    else:
        _rewrite_header(path, lambda h: {**h, "format_version": cache.FORMAT_VERSION + 1})
    _rebuilt(ply, reference, match="stale.*version mismatch")


def test_cache_of_another_model_with_the_same_size_rebuilds(ply, tmp_path):
    reference = load_model(ply, cache=False).tree
    load_model(ply)
    other = _model_ply(tmp_path / "other", seed=1)
    assert other.stat().st_size == ply.stat().st_size and other.read_bytes() != ply.read_bytes()
    foreign = load_model(other).cache_path
    shutil.copy(foreign, model.cache_path_for(ply))
    m = _rebuilt(ply, reference, match="stale.*source mismatch.*sha256")
    # under the cheaper stat check the (differing) mtime gives the foreign cache away
    shutil.copy(foreign, m.cache_path)
    os.utime(ply, ns=(ply.stat().st_atime_ns, other.stat().st_mtime_ns + 10**9))
    _rebuilt(ply, reference, match="stale.*source mismatch.*mtime_ns", source_check="stat")


def test_cache_whose_source_section_has_wrong_types_rebuilds(ply):
    reference = load_model(ply, cache=False).tree
    path = load_model(ply).cache_path
    _rewrite_header(path, lambda h: {**h, "source": {**h["source"], "triangles": "many"}})
    _rebuilt(ply, reference, match="corrupt.*source section")


# --------------------------------------------------------------------------------------------
# Caches: forged headers (valid checksums, hostile content) and pickle payloads


def _rewrite_header(path: Path, edit, arrays: dict[str, bytes] | None = None) -> None:
    """Replace the header JSON, with a valid crc and the data left where it is; ``arrays`` also
    overwrites the start of named arrays (the header's crc32 entries are updated to match)."""
    raw = bytearray(path.read_bytes())
    hlen = struct.unpack_from("<Q", raw, 16)[0]
    data_start = (24 + hlen + 63) // 64 * 64
    header = json.loads(raw[24 : 24 + hlen])
    for name, payload in (arrays or {}).items():
        e = next(e for e in header["arrays"] if e["name"] == name)
        start = data_start + e["offset"]
        raw[start : start + len(payload)] = payload
        e["crc32"] = zlib.crc32(bytes(raw[start : start + e["nbytes"]]))
    new = edit(header)
    hbytes = new if isinstance(new, bytes) else json.dumps(new, separators=(",", ":")).encode()
    if len(hbytes) <= data_start - 24:
        hbytes = hbytes.ljust(data_start - 24, b" ")  # trailing spaces are valid JSON
        body = raw[data_start:]
    else:  # a bigger header moves the data; the forged offsets stay relative to it
        body = bytes((-(24 + len(hbytes))) % 64) + raw[data_start:]
    path.write_bytes(
        struct.pack("<8sIIQ", b"PRKDTREE", cache.FORMAT_VERSION, zlib.crc32(hbytes), len(hbytes))
        + hbytes
        + body
    )


def _arrays(h, name, **changes):
    return {**h, "arrays": [{**e, **changes} if e["name"] == name else e for e in h["arrays"]]}


FORGED = {
    "nested JSON": lambda h: b"[" * 100000 + b"]" * 100000,
    "Infinity offset": lambda h: json.dumps(_arrays(h, "normals", offset=math.inf)).encode(),
    "Infinity data size": lambda h: json.dumps({**h, "data_size": math.inf}).encode(),
    "shape product wraps int64": lambda h: _arrays(h, "node_radius", shape=[2**32, 2**32, 1], nbytes=0),
    "shape beyond int64": lambda h: _arrays(h, "node_radius", shape=[2**70], nbytes=0),
    "float64 positions": lambda h: _arrays(
        h,
        "positions",
        dtype="<f8",
        shape=[next(e for e in h["arrays"] if e["name"] == "positions")["nbytes"] // 24, 3],
    ),
    "leaf table shorter than the nodes'": lambda h: _arrays(h, "node_right", shape=[1], nbytes=4),
    "NaN scale": lambda h: json.dumps(
        {**h, "normalization": {"center": [0, 0, 0], "scale": math.nan}}
    ).encode(),
    "object dtype": lambda h: _arrays(h, "positions", dtype="|O"),
}


@pytest.mark.parametrize("forgery", FORGED)
def test_forged_header_is_cache_error_and_rebuilt(ply, forgery):
    reference = load_model(ply, cache=False).tree
    path = load_model(ply).cache_path
    _rewrite_header(path, FORGED[forgery])
    for verify in ("header", "full"):
        with pytest.raises(CacheError) as info:
            load_tree(path, verify=verify)
        assert info.value.reason in ("header JSON invalid", "truncated", "size mismatch"), info.value
    _rebuilt(ply, reference, match="corrupt")


class _Armed:
    """Unpickling this creates a directory: proof that a payload ran."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


def test_pickle_payload_in_a_cache_is_data_never_code(ply, tmp_path):
    marker = tmp_path / "payload-ran"
    payload = pickle.dumps(_Armed(str(marker)))
    reference = load_model(ply, cache=False).tree
    path = load_model(ply).cache_path
    original = path.read_bytes()
    # 1. the payload over the positions, checksums untouched: corrupt, rebuilt
    start = (
        read_header(path).data_start
        + next(e for e in read_header(path).arrays if e.name == "positions").offset
    )
    path.write_bytes(original[:start] + payload + original[start + len(payload) :])
    _rebuilt(ply, reference, match="corrupt.*checksum mismatch at array positions")
    # 2. declared an object array, checksums forged to match: refused by the dtype check
    _rewrite_header(path, lambda h: _arrays(h, "positions", dtype="|O"), arrays={"positions": payload})
    _rebuilt(ply, reference, match="corrupt.*unsupported dtype")
    # 3. checksums forged, dtype left alone: the file is self-consistent and the payload comes
    #    back as plain float32 numbers; nothing is ever unpickled
    _rewrite_header(path, lambda h: h, arrays={"positions": payload})
    m = load_model(ply)
    assert m.cache_hit and m.tree.positions.reshape(-1).view(np.uint8)[: len(payload)].tobytes() == payload
    assert not marker.exists()
    pickle.loads(payload)  # the payload was live all along
    assert marker.is_dir()


def test_nothing_in_the_package_unpickles():
    # the cache is raw little-endian arrays behind a JSON header; keep it that way
    patterns = [
        r"\bpickle\.loads?\(",
        r"allow_pickle\s*=\s*True",
        r"\b(np|numpy)\.load\(",
        r"\bmarshal\.loads?\(",
        r"^\s*import (shelve|dill|joblib)",
        r"\bUnpickler\b",
    ]
    hits = []
    for path in sorted((ROOT / "parrender").rglob("*.py")):
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if any(re.search(p, line) for p in patterns):
                hits.append(f"{path.relative_to(ROOT)}:{lineno}: {line.strip()}")
    assert not hits, "\n".join(hits)


# --------------------------------------------------------------------------------------------
# Configs: fuzzed TOML text and mutated shipped configs raise ConfigError and nothing else


KEYS = [
    "name",
    "description",
    "output",
    "engine",
    "render",
    "compound",
    "size",
    "eye_layout",
    "eye_base",
    "compositing",
    "frame_timeout_s",
    "startup_timeout_s",
    "on_worker_failure",
    "lp_num_threads",
    "mode",
    "workers",
    "children",
    "viewport",
    "range",
    "eye",
    "device",
    "grid",
    "shading",
    "depth_format",
    "backface_cull",
    "draw_mode",
    "junk",
    "ключ",
]
STRINGS = [
    "db",
    "2d",
    "eye",
    "left",
    "right",
    "serial",
    "direct-send",
    "auto",
    "anaglyph",
    "fail",
    "phong",
    "depth24",
    "indirect",
    "",
    "<script>",
    "x" * 300,
]
scalars = st.one_of(
    st.integers(-3, 70),
    st.integers(),
    st.sampled_from([10**400, -(10**400), 2**63, 2**64]),
    st.floats(),
    st.floats(0, 1),
    st.sampled_from(STRINGS),
    st.text(max_size=8),
    st.booleans(),
    st.datetimes(),
    st.dates(),
    st.times(),
)
values = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=5), st.dictionaries(st.sampled_from(KEYS), inner, max_size=5)
    ),
    max_leaves=25,
)


def toml_value(v) -> str:
    """TOML text for a value (inline tables and arrays; hypothesis makes the values)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return (
            "{"
            + ", ".join(f"{json.dumps(str(k), ensure_ascii=False)} = {toml_value(x)}" for k, x in v.items())
            + "}"
        )
    return v.isoformat()  # datetime, date, time


def toml_document(doc: dict) -> str:
    """A whole document: one ``key = value`` line per top-level key."""
    return "".join(f"{json.dumps(str(k), ensure_ascii=False)} = {toml_value(v)}\n" for k, v in doc.items())


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("configs")


def _load_only_config_error(path: Path) -> None:
    """load_config either succeeds (and the plan compiles) or raises ConfigError naming the file."""
    try:
        config = load_config(path)
    except ConfigError as e:
        assert str(path) in str(e)
        return
    from parrender.parallel.pipeline import child_configs, is_dplex

    # a dplex root is one plan per child (its pipeline's phases), each compiled as the engine does
    parts = [p.config for p in child_configs(config)] if is_dplex(config) else [config]
    workers = sum(compile_plan(part, (16, 9)).worker_count for part in parts)
    assert workers == config.worker_count() >= 1


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.sampled_from(KEYS), values, max_size=6))
def test_fuzzed_toml_text_raises_only_config_error(scratch, doc):
    text = toml_document(doc)
    path = scratch / "fuzz.toml"
    path.write_text(text, encoding="utf-8")
    _load_only_config_error(path)


SHIPPED = {p.stem: tomllib.loads(p.read_text()) for p in sorted(shipped_config_dir().glob("*.toml"))}


def _key_paths(node, prefix=()):
    """Every (path to a value) in a parsed document, through tables and arrays."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield prefix + (k,)
            yield from _key_paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield prefix + (i,)
            yield from _key_paths(v, prefix + (i,))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(sorted(SHIPPED)), st.data())
def test_mutated_shipped_configs_raise_only_config_error(scratch, name, data):
    doc = json.loads(json.dumps(SHIPPED[name]))  # a deep copy of plain data
    for _ in range(data.draw(st.integers(1, 3))):
        paths = list(_key_paths(doc))
        if not paths:
            break
        where = data.draw(st.sampled_from(paths))
        parent = doc
        for step in where[:-1]:
            parent = parent[step]
        key = where[-1]
        op = data.draw(st.sampled_from(["replace", "delete", "sibling", "wrap", "duplicate"]))
        if op == "replace":
            parent[key] = data.draw(values)
        elif op == "delete":
            del parent[key]
        elif op == "sibling" and isinstance(parent, dict):
            parent[data.draw(st.sampled_from(KEYS))] = data.draw(values)
        elif op == "wrap":
            parent[key] = [parent[key]]
        elif isinstance(parent, list):
            parent.insert(key, parent[key])
    path = scratch / f"{name}.toml"
    path.write_text(toml_document(doc), encoding="utf-8")
    _load_only_config_error(path)


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from(sorted(SHIPPED)),
    st.lists(st.tuples(st.floats(0, 1), st.binary(max_size=4)), max_size=4),
    st.floats(0, 1),
)
def test_byte_mutated_shipped_configs_raise_only_config_error(scratch, name, edits, keep):
    data = bytearray((shipped_config_dir() / f"{name}.toml").read_bytes())
    for where, new in edits:
        i = int(where * len(data))
        data[i : i + 1] = new
    path = scratch / f"bytes-{name}.toml"
    path.write_bytes(bytes(data[: max(1, int(keep * len(data)))]))
    _load_only_config_error(path)


BASE = "[compound]\nmode = 'db'\nworkers = 2\n"


@pytest.mark.parametrize(
    "text, where",
    [
        ("[engine]\nframe_timeout_s = " + "9" * 400 + "\n" + BASE, "engine.frame_timeout_s"),  # OverflowError
        ("[output]\neye_base = 1" + "0" * 320 + "\n" + BASE, "output.eye_base"),
        (
            "[compound]\nmode = 'db'\nchildren = [{range = [0, 1" + "0" * 400 + "]}]\n",
            "compound.children[0].range",
        ),
        ("[compound]\nmode = '2d'\nchildren = [{viewport = [0, 0, 1, 1" + "0" * 400 + "]}]\n", "viewport"),
        ("[engine]\nmax_restarts = " + "9" * 5000 + "\n" + BASE, "invalid TOML"),  # int() digit limit
        ("x = " + "[" * 50000 + "]" * 50000 + "\n" + BASE, "nest too deeply"),  # RecursionError in tomllib
        ("compound = " + "{mode = 'db', children = [" * 2000 + "{}" + "]}" * 2000 + "\n", "nest too deeply"),
        (
            "[compound]\nmode = 'db'\nchildren = ["
            + "{mode = 'db', children = [" * 40
            + "{}"
            + "]}" * 40
            + "]\n",
            "deeper than",
        ),
        ("[compound]\nmode = '2d'\nchildren = [" + ", ".join(["{}"] * 5000) + "]\n", "5000 children"),
    ],
)
def test_config_regressions(tmp_path, text, where):
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(path) in str(info.value) and where in str(info.value), info.value


def test_config_path_to_fifo_device_or_huge_file(tmp_path):
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    huge = tmp_path / "huge.toml"
    huge.write_bytes(b"# " + b"x" * (2 << 20) + b"\n" + BASE.encode())
    for path, where in (
        (fifo, "not a regular file"),
        (Path("/dev/zero"), "not a regular file"),
        (huge, "larger than"),
    ):
        with pytest.raises(ConfigError, match=where):
            resolve_config(str(path))


# --------------------------------------------------------------------------------------------
# Shared memory: private, unpredictable segment names


def test_shared_memory_segments_are_anonymous_and_private():
    # no name in any file system that another process could open or squat; only a descriptor,
    # handed to the workers at spawn, and the memory goes with its last holder
    from parrender.parallel.shm import BufferLayout, FrameMemory, segment_holders

    before = set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()
    layout = BufferLayout.for_plan(compile_plan(resolve_config("db-2"), (32, 16)))
    segments = [FrameMemory.create(layout) for _ in range(12)]
    try:
        labels = [m.name for m in segments]
        assert len(set(labels)) == len(labels)
        after = set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()
        assert not [n for n in after - before if n.startswith("parrender")]
        for label in labels:
            assert segment_holders(label) == [os.getpid()]
            assert re.fullmatch(rf"parrender-{os.getuid()}-{os.getpid()}-[0-9a-f]{{16}}", label), label
        mine = {}
        for fd in os.listdir("/proc/self/fd"):
            try:
                target = os.readlink(f"/proc/self/fd/{fd}")
            except FileNotFoundError:
                continue
            if target.startswith("/memfd:parrender"):
                mine[int(fd)] = target[len("/memfd:") :].removesuffix(" (deleted)")
        assert set(mine.values()) == set(labels)
        assert not any(os.get_inheritable(fd) for fd in mine), (
            "a segment descriptor leaks into unrelated children"
        )
    finally:
        for m in segments:
            m.close()
    assert not any(segment_holders(label) for label in labels)


def test_error_messages_do_not_repeat_a_huge_hostile_line(tmp_path):
    from parrender.mesh.ply import PlyError, read_ply

    path = tmp_path / "long.ply"
    path.write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x " + b"y " * 500_000 + b"\nend_header\n0\n"
    )
    with pytest.raises(PlyError) as info:
        read_ply(path)
    assert len(str(info.value)) < 1000 and "characters in all" in str(info.value)
    cfg = tmp_path / "long.toml"
    cfg.write_text('[compound]\nmode = "db"\nworkers = ' + "9" * 4000 + "\n")
    with pytest.raises(ConfigError) as info:
        load_config(cfg)
    assert len(str(info.value)) < 1000 and str(cfg) in str(info.value) and "characters cut" in str(info.value)


def test_escape_codes_from_a_ply_file_name_and_comment_are_echoed_escaped(tmp_path):
    # a model's name comes from its file name and its comments from the header: neither may reach
    # a terminal as raw escape codes (info, bench tables, reports)
    import subprocess
    import sys

    path = tmp_path / "evil\x1b[31mred.ply"
    path.write_bytes(
        b"ply\nformat ascii 1.0\ncomment hi \x1b]0;owned\x07 there\nelement vertex 3\n"
        b"property float x\nproperty float y\nproperty float z\nelement face 1\n"
        b"property list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    )
    env = dict(os.environ, PARRENDER_CACHE_DIR=str(tmp_path / "cache"))
    outputs = []
    for args in (
        ["info", str(path)],
        ["info", str(path)],  # built, then from the cache
        ["bench", str(path), "--no-engine", "--frames", "1", "--size", "16x16"],
    ):
        proc = subprocess.run(
            [sys.executable, "-m", "parrender.cli", *args],
            capture_output=True,
            text=True,
            timeout=300,
            env=env,
        )
        assert proc.returncode == 0, proc.stderr
        assert "\x1b" not in proc.stdout + proc.stderr and "\x07" not in proc.stdout, proc.stdout
        assert "evil\\x1b[31mred" in proc.stdout
        outputs.append(proc.stdout)
    assert all("comment      hi \\x1b]0;owned\\x07 there" in out for out in outputs[:2]), outputs[0]
