"""Where the kd-tree cache goes: the user cache folder, keyed by the model's content, never beside
the model unless asked; a cache folder that cannot be written gives one warning and the run still works."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from mounts import fill, small_tmpfs

from parrender.mesh import model, synth
from parrender.mesh.cache import CacheWarning
from parrender.mesh.model import cache_path_for, load_model
from parrender.mesh.ply import write_ply


@pytest.fixture(autouse=True)
def no_override(tmp_path, monkeypatch):
    """The user cache folder is a temp folder; no PARRENDER_CACHE_DIR unless a test sets one."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv(model.ENV_CACHE_DIR, raising=False)
    return tmp_path / "xdg" / "parrender"


@pytest.fixture
def ply(tmp_path) -> Path:
    folder = tmp_path / "models"
    folder.mkdir()
    mesh = synth.sphere(800)
    path = folder / "ball.ply"
    write_ply(path, mesh.positions, mesh.triangles)
    return path


def _cli(*args, env=None):
    return subprocess.run(
        [sys.executable, "-m", "parrender.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, **(env or {})},
    )


def test_the_root_is_the_argument_then_the_variable_then_the_user_cache(tmp_path, monkeypatch, no_override):
    assert model.cache_root() == no_override
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert model.cache_root() == tmp_path / "home" / ".cache" / "parrender"
    monkeypatch.setenv(model.ENV_CACHE_DIR, str(tmp_path / "env"))
    assert model.cache_root() == tmp_path / "env"
    assert model.cache_root(tmp_path / "arg") == tmp_path / "arg"


def test_never_beside_the_model_and_keyed_by_content(ply, tmp_path, no_override):
    m = load_model(ply)
    assert sorted(p.name for p in ply.parent.iterdir()) == ["ball.ply"]  # a writable folder, left alone
    digest = model.hash_file(ply).split(":")[1]
    assert m.cache_path == no_override / f"ball.ply-{digest[:16]}.prcache" == cache_path_for(ply)
    # the same bytes elsewhere (a copy, a moved model) find the same cache
    copy = tmp_path / "elsewhere" / "ball.ply"
    copy.parent.mkdir()
    shutil.copy(ply, copy)
    moved = load_model(copy)
    assert moved.cache_hit and moved.cache_path == m.cache_path
    # other bytes are another model, under another name
    mesh = synth.sphere(900)
    write_ply(ply, mesh.positions, mesh.triangles)
    with warnings.catch_warnings():
        warnings.simplefilter("error", CacheWarning)
        edited = load_model(ply)
    assert not edited.cache_hit and edited.cache_path != m.cache_path and m.cache_path.exists()


def test_beside_the_model_only_when_asked(ply):
    m = load_model(ply, cache_dir=ply.parent)
    assert m.cache_path.parent == ply.parent
    assert load_model(ply, cache_dir=ply.parent).cache_hit


def test_cache_dir_flag(ply, tmp_path, no_override):
    folder = tmp_path / "chosen"
    proc = _cli("info", str(ply), "--cache-dir", str(folder))
    assert proc.returncode == 0, proc.stderr
    assert [p.name for p in folder.glob("*.prcache")] == [cache_path_for(ply).name]
    assert not no_override.exists() and sorted(p.name for p in ply.parent.iterdir()) == ["ball.ply"]
    again = _cli("info", str(ply), "--cache-dir", str(folder))
    assert again.returncode == 0 and f"{cache_path_for(ply, cache_dir=folder)} (hit" in again.stdout


def test_stat_check_remembers_the_hash_until_the_file_changes(ply, monkeypatch):
    calls = []
    real = model.hash_file
    monkeypatch.setattr(model, "hash_file", lambda p: (calls.append(p), real(p))[1])
    first = load_model(ply, source_check="stat")
    assert len(calls) == 1 and not first.cache_hit
    again = load_model(ply, source_check="stat")
    assert again.cache_hit and again.cache_path == first.cache_path and len(calls) == 1  # no hash
    st = ply.stat()
    os.utime(ply, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # touched: hashed again, same content
    with pytest.warns(CacheWarning, match="stale.*mtime_ns"):
        touched = load_model(ply, source_check="stat")
    assert len(calls) == 2 and touched.cache_path == first.cache_path


def _assert_private_copy(m, root: Path, record) -> None:
    messages = [str(w.message) for w in record if issubclass(w.category, CacheWarning)]
    assert len(messages) == 1, messages
    assert messages[0].startswith(f"kd-tree cache folder {root}: ")
    assert "private copy" in messages[0] and "--no-cache" not in messages[0] and "corrupt" not in messages[0]
    assert m.cache_path is None and m.cache_file is not None and isinstance(m.tree.positions, np.memmap)
    assert m.tree.triangle_count == m.source_triangles > 0


def test_a_file_as_cache_folder_gives_one_warning_and_a_private_copy(ply, tmp_path):
    root = tmp_path / "not-a-folder"
    root.write_text("a file")
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        m = load_model(ply, cache_dir=root)
    _assert_private_copy(m, root, record)
    assert root.read_text() == "a file"


@pytest.mark.parametrize("state", ["read-only", "full"])
def test_a_read_only_or_full_cache_folder_gives_one_warning_and_a_private_copy(ply, tmp_path, state):
    with small_tmpfs(tmp_path / "mnt", read_only=state == "read-only") as root:
        if state == "full":
            fill(root)
        before = sorted(p.name for p in root.iterdir())
        with warnings.catch_warnings(record=True) as record:
            warnings.simplefilter("always")
            m = load_model(ply, cache_dir=root)
        _assert_private_copy(m, root, record)
        assert sorted(p.name for p in root.iterdir()) == before  # no temp left behind


def test_engine_command_on_an_unusable_cache_folder_still_runs(ply, tmp_path, egl):
    root = tmp_path / "not-a-folder"
    root.write_text("a file")
    out = tmp_path / "frame.png"
    proc = _cli(
        "render",
        "-c",
        "db-2",
        str(ply),
        "-o",
        str(out),
        "--size",
        "64x48",
        env={model.ENV_CACHE_DIR: str(root)},
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"parrender: warning: kd-tree cache folder {root}: "), (
        lines
    )
    assert "--no-cache" not in proc.stderr and "corrupt" not in proc.stderr
    assert out.stat().st_size > 0 and root.read_text() == "a file"
