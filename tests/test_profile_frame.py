"""scripts/profile_frame.py: the breakdown table's structure and the consistency of its figures."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "profile_frame.py"
PEER = ROOT / ".." / "shared" / "peers" / "peer_moderngl.py"
TRIANGLES = 4000


@pytest.fixture(scope="module")
def profile(tmp_path_factory, egl_module):
    """The profile of a tiny sphere (the peer too where its script exists): (targets, json, stdout).

    Without the peer script the frames are the ``--view`` spin: the peer's framing reads the script."""
    from parrender.mesh import synth
    from parrender.mesh.ply.writer import write_ply

    tmp = tmp_path_factory.mktemp("profile")
    mesh = tmp / "sphere.ply"
    write_ply(mesh, synth.sphere(TRIANGLES))
    targets = (["peer"] if PEER.is_file() else []) + ["no-engine", "db-2"]
    out = tmp / "profile.json"
    env = dict(os.environ, PARRENDER_CACHE_DIR=str(tmp / "cache"))
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), str(mesh), "--size", "160x90", "--frames", "2", "--warmup", "1",
         "--targets", ",".join(targets), *(["--peer", str(PEER)] if PEER.is_file() else ["--camera", "view"]),
         "--json", str(out)],
        capture_output=True, text=True, env=env, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return targets, json.loads(out.read_text())["results"], proc.stdout


@pytest.fixture(scope="module")
def egl_module():
    """Skip where no EGL OpenGL 4.3 context can be made."""
    from parrender.render.context import ContextError, create_context

    try:
        create_context().release()
    except ContextError as exc:
        pytest.skip(f"no EGL: {exc}")


def test_table_has_a_column_per_target_and_a_cell_per_row(profile):
    targets, results, stdout = profile
    lines = stdout.strip().splitlines()
    header = lines[1].split()
    assert header[-len(targets) :] == targets
    keys = {k for rows in results.values() for k in rows}
    body = lines[2:]
    assert len(body) == len(keys)
    for line in body:
        # the figure's name, then exactly one cell per target (a figure a target lacks shows '-')
        words = line.split()
        assert " ".join(words[: -len(targets)]) in keys, line


def test_every_triangle_is_drawn_once_and_the_decompositions_cover_the_same_pixels(profile):
    targets, results, _ = profile
    for target in targets:
        rows = results[target]
        # the whole sphere is in view: every triangle once, across the DB ranges too
        assert rows["triangles drawn"] == pytest.approx(TRIANGLES, rel=0.02), target
        assert rows["GL primitives generated"] == rows["triangles drawn"], target
        # every covered pixel passed the depth test at least once
        assert rows["GL samples passed"] >= rows["covered pixels"] > 0, target
        assert rows["overdraw (depth passes / covered px)"] >= 1.0
    # the engine's parts draw the image of one context: the same pixels
    assert results["db-2"]["covered pixels"] == results["no-engine"]["covered pixels"]
    if "peer" in results:
        assert results["peer"]["vertices uploaded"] <= results["no-engine"]["vertices uploaded"]


def test_cpu_rows_add_up_per_process_and_name_the_rasterizer_threads(profile):
    _, results, _ = profile
    for target, rows in results.items():
        labels = {k.split()[1] for k in rows if k.startswith("cpu ") and k.endswith(" main ms")}
        assert labels == ({"w0"} if target in ("peer", "no-engine") else {"master", "w0", "w1"}), target
        total = sum(
            rows[f"cpu {label} {role} ms"] for label in labels for role in ("main", "rasterizers", "other")
        )
        assert rows["cpu total ms"] == pytest.approx(total, rel=1e-6)
        assert rows["cores busy"] == pytest.approx(rows["cpu total ms"] / rows["frame wall ms"], rel=1e-6)
        assert rows["FPS"] == pytest.approx(1e3 / rows["frame wall ms"], rel=1e-6)
    db = results["db-2"]
    for worker in ("w0", "w1"):
        main, rasterizers, _ = (int(c) for c in db[f"cpu {worker} threads main/rasterizers/other"].split("/"))
        # each worker is one llvmpipe context with LP_NUM_THREADS rasterizer threads beside its main thread
        assert (main, rasterizers) == (1, db["lp_num_threads per worker"])
        assert db[f"{worker} draw ms"] > 0


def test_ab_renderer_prints_a_row_per_variant(tmp_path, egl_module):
    if not PEER.is_file():
        pytest.skip("the peer's helpers frame the cameras; ../shared/peers is missing")
    from parrender.mesh import synth
    from parrender.mesh.ply.writer import write_ply

    mesh = tmp_path / "sphere.ply"
    write_ply(mesh, synth.sphere(TRIANGLES))
    env = dict(os.environ, PARRENDER_CACHE_DIR=str(tmp_path / "cache"))
    variants = ["default", "draw_order=tree", "draw_batches=3+depth_format=depth24"]
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "ab_renderer.py"), str(mesh), *variants,
         "--frames", "2", "--size", "96x64", "--peer", str(PEER)],
        capture_output=True, text=True, env=env, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    rows = {line.split()[0]: line.split()[1:] for line in proc.stdout.strip().splitlines()[2:]}
    assert list(rows) == variants
    first_speed = float(rows["default"][1])
    assert first_speed == 1.0  # the first variant against itself
    for cells in rows.values():
        wall, _, main, rast, total = (float(c) for c in cells)
        assert wall > 0 and main > 0 and total == pytest.approx(main + rast, abs=0.11)


def test_a_missing_model_is_one_line_and_exit_2(tmp_path):
    missing = tmp_path / "nothing.ply"
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), str(missing), "--targets", "no-engine"], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"profile_frame: error: {missing}: model not found"
