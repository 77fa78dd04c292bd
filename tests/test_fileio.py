"""The atomic-write helper both the PLY writer and the kd-tree cache use (parrender.fileio)."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest
from faulty_io import FailingFile

from parrender import fileio
from parrender.mesh.ply import read_ply, write_ply


def _names(folder) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


@pytest.mark.parametrize("durable", [True, False])
def test_replaces_whole_with_ordinary_permissions(tmp_path, monkeypatch, durable):
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(fileio.os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd))[1])
    target = tmp_path / "a.bin"
    target.write_bytes(b"old")
    with fileio.atomic_write(target, durable=durable) as f:
        f.write(b"new ")
        f.write(b"content")
        assert target.read_bytes() == b"old"  # nothing visible until the block ends
    assert target.read_bytes() == b"new content"
    assert _names(tmp_path) == ["a.bin"]
    assert stat.S_IMODE(target.stat().st_mode) == 0o644 & ~fileio._umask()
    assert len(synced) == (2 if durable else 0)  # the file, then its folder


@pytest.mark.parametrize("exc", [OSError, KeyboardInterrupt])
def test_failure_or_interrupt_leaves_the_old_file_and_no_temp(tmp_path, exc):
    target = tmp_path / "a.bin"
    target.write_bytes(b"old")
    with pytest.raises(exc), fileio.atomic_write(target, durable=True) as f:
        f.write(b"half")
        raise exc("injected")
    assert target.read_bytes() == b"old"
    assert _names(tmp_path) == ["a.bin"]


@pytest.mark.parametrize("where", ["write", "replace", "interrupt"])
def test_write_ply_failure_keeps_the_old_file(tmp_path, monkeypatch, where):
    path = tmp_path / "m.ply"
    write_ply(path, np.eye(3), np.array([[0, 1, 2]]))
    before = path.read_bytes()
    if where == "replace":
        monkeypatch.setattr(
            fileio.os, "replace", lambda a, b: (_ for _ in ()).throw(OSError("injected replace"))
        )
    else:
        exc = KeyboardInterrupt if where == "interrupt" else OSError
        real_fdopen = os.fdopen
        # the second write is the body, after the header
        monkeypatch.setattr(
            fileio.os, "fdopen", lambda fd, *a, **k: FailingFile(real_fdopen(fd, *a, **k), 2, exc)
        )
    with pytest.raises((OSError, KeyboardInterrupt), match="injected"):
        write_ply(path, np.eye(3) * 2, np.array([[0, 1, 2]]))
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert _names(tmp_path) == ["m.ply"]
    assert read_ply(path).positions.tolist() == np.eye(3).tolist()


def test_abandoned_temps_of_the_same_target_only_are_removed(tmp_path):
    old = tmp_path / ".m.ply.x1y2.tmp"  # left by a writer killed with SIGKILL
    young = tmp_path / ".m.ply.z3w4.tmp"  # a writer still at work
    other = tmp_path / ".n.ply.q5r6.tmp"
    for p in (old, young, other):
        p.write_bytes(b"partial")
    os.utime(old, (1, 1))
    os.utime(other, (1, 1))
    write_ply(tmp_path / "m.ply", np.eye(3), np.array([[0, 1, 2]]))
    assert not old.exists() and young.exists() and other.exists()
