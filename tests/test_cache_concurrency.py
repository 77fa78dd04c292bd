"""The kd-tree cache under concurrency: real processes building, reading and replacing one cache.

Every run uses one consistent file from start to end: the engine's workers map the very file the
master validated (handed over by descriptor), whatever another process renames over the cache's
name meanwhile, and a long-lived process (the viewer restarting its engine) keeps working.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import egl_or_skip

from parrender.config import resolve_config
from parrender.mesh import cache
from parrender.mesh.model import load_model
from parrender.parallel.engine import Engine

SPEC = "synth:sphere:6000"
OTHER = "synth:torus_knot:4000"
SIZE = (64, 48)


def _python(code: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=timeout
    )


def _replace_with_another_build(cache_path: Path, spec: str) -> None:
    """Another process renames a complete cache built from ``spec`` over ``cache_path``."""
    proc = _python(
        f"""
        from parrender.mesh.cache import save_tree
        from parrender.mesh.model import load_model
        m = load_model({spec!r}, cache=False)
        save_tree({str(cache_path)!r}, m.tree, {{"kind": "synth", "spec": {spec!r}, "name": "x",
                   "triangles": m.source_triangles, "vertices": m.source_vertices, "comments": []}})
        """
    )
    assert proc.returncode == 0, proc.stderr


@pytest.fixture(scope="module")
def gl():
    return egl_or_skip()


@pytest.mark.parametrize("replacement", [SPEC, OTHER], ids=["equivalent-build", "other-model"])
def test_engine_maps_the_file_its_master_validated_after_another_process_replaces_it(
    tmp_path, gl, replacement
):
    from parrender.render.camera import spin_camera

    model = load_model(SPEC, cache_dir=tmp_path)
    before = cache.file_id(model.cache_path.stat())
    config = resolve_config("db-2")
    # a shared 2-core machine can take a while for a frame; the point here is which file is mapped
    config = dataclasses.replace(config, engine=dataclasses.replace(config.engine, frame_timeout_s=600.0))
    camera = spin_camera(30)
    with Engine(config, model, size=SIZE) as engine:
        first = engine.render(camera).copy()
    _replace_with_another_build(model.cache_path, replacement)
    assert cache.file_id(model.cache_path.stat()) != before  # the name now holds another file
    # what the viewer does on "r" or a config switch: a new engine from the model it holds
    for _ in range(2):
        with Engine(config, model, size=SIZE) as engine:
            again = engine.render(camera)
        assert np.array_equal(again, first)
    # the next run picks up what the name holds now: the equivalent build, or (another model's) a rebuild
    if replacement == SPEC:
        assert load_model(SPEC, cache_dir=tmp_path).cache_hit
    else:
        with pytest.warns(cache.CacheWarning, match="stale.*source mismatch"):
            assert not load_model(SPEC, cache_dir=tmp_path).cache_hit


def test_the_file_handed_over_outlives_its_name(tmp_path):
    model = load_model(SPEC, cache_dir=tmp_path)
    held = model.cache_file
    model.cache_path.unlink()  # even gone from the folder, the run's file stays readable
    tree = cache.load_tree(
        model.cache_path, cache.Expect(file_id=model.cache_file_id), verify="header", fd=held.fileno()
    )
    assert np.array_equal(tree.positions, model.tree.positions)
    with pytest.raises(cache.CacheError, match="missing"):
        cache.load_tree(model.cache_path, cache.Expect(file_id=model.cache_file_id))


BUILDER = """
import os, sys, warnings
from pathlib import Path
import numpy as np
from parrender.mesh import cache
from parrender.mesh.model import load_model
warnings.simplefilter("error")  # a cache seen as corrupt would warn: fail instead
folder, rounds, rebuild = Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3] == "1"
for i in range(rounds):
    if rebuild:
        for p in folder.glob("*.prcache"):
            p.unlink(missing_ok=True)
    m = load_model("{spec}", cache_dir=folder)
    assert m.tree.triangle_count == m.source_triangles > 0
    # what a worker does: map the very file through the master's descriptor, pinned to its identity
    t = cache.load_tree(m.cache_path, cache.Expect(file_id=m.cache_file_id), fd=m.cache_file.fileno())
    assert np.array_equal(t.indices, m.tree.indices)
print("ok")
"""


def test_concurrent_builders_and_readers_each_get_one_whole_cache(tmp_path):
    script = tmp_path / "builder.py"
    script.write_text(BUILDER.replace("{spec}", SPEC))
    folder = tmp_path / "cache"
    procs = [
        subprocess.Popen(
            [sys.executable, str(script), str(folder), "6", "1" if i % 2 == 0 else "0"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(4)
    ]
    results = [p.communicate(timeout=300) for p in procs]
    for p, (out, err) in zip(procs, results):
        assert p.returncode == 0 and out.strip() == "ok", err
    leftovers = [p.name for p in folder.iterdir() if p.name.endswith(".tmp")]
    assert leftovers == []
    assert load_model(SPEC, cache_dir=folder).cache_hit


def test_concurrent_engine_commands_on_a_fresh_model(tmp_path, gl):
    env = dict(os.environ, PARRENDER_CACHE_DIR=str(tmp_path / "cache"), LP_NUM_THREADS="0")
    small = ["--size", "64x48"]
    commands = [
        ["bench", "-c", "db-2", SPEC, "--frames", "2", *small],
        ["bench", "-c", "db-2", SPEC, "--frames", "2", *small],
        ["info", SPEC],
        ["render", "-c", "db-2", SPEC, "-o", str(tmp_path / "frame.png"), *small],
    ]
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "parrender.cli", *c],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        for c in commands
    ]
    for c, p in zip(commands, procs):
        _, err = p.communicate(timeout=400)
        assert p.returncode == 0, (c, err.decode(errors="replace"))
