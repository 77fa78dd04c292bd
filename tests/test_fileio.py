"""The atomic-write helper both the PLY writer and the kd-tree cache use (parrender.fileio)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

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


# --------------------------------------------------------------------------------------------
# Every output: refused targets, unpredictable temps, concurrent writers, full disks


def _cli(*args, cwd=None, env=None):
    import subprocess
    import sys

    return subprocess.run(
        [sys.executable, "-m", "parrender.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd,
        env={**os.environ, **(env or {})},
    )


def _special(tmp_path, kind: str):
    """A target that is not a regular file: (its path, a check that it is still what it was)."""
    path = tmp_path / f"target-{kind}"
    if kind == "fifo":
        os.mkfifo(path)
        return path, lambda: stat.S_ISFIFO(os.lstat(path).st_mode)
    if kind == "device":
        try:  # the numbers of /dev/full, made here so that a bug could never replace the real one
            os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, 7))
        except PermissionError:
            pytest.skip("making a device node needs root")
        return path, lambda: stat.S_ISCHR(os.lstat(path).st_mode)
    if kind == "folder":
        path.mkdir()
        return path, lambda: path.is_dir() and not path.is_symlink()
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    path.symlink_to(victim)
    return path, lambda: path.is_symlink() and victim.read_text() == "keep me"


KINDS = ["device", "fifo", "folder", "symlink"]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(
    "write",
    [
        lambda p: fileio.write_json(p, {"a": 1}),
        lambda p: fileio.write_text(p, "x,y\n"),
        lambda p: fileio.write_png(p, np.zeros((2, 2, 3), np.uint8)),
        lambda p: fileio.write_npy(p, np.zeros(3)),
    ],
    ids=["json", "text", "png", "npy"],
)
def test_a_target_that_is_not_a_regular_file_is_refused_untouched(tmp_path, kind, write):
    path, unchanged = _special(tmp_path, kind)
    with pytest.raises(fileio.OutputError) as info:
        write(path)
    assert str(info.value).startswith(f"{path}: ") and "\n" not in str(info.value)
    assert unchanged()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


@pytest.mark.parametrize("kind", ["device", "fifo", "symlink"])
@pytest.mark.parametrize("flag", ["--json", "--csv"])
def test_bench_refuses_such_a_target_in_one_line_before_any_work(tmp_path, kind, flag):
    path, unchanged = _special(tmp_path, kind)
    cache = tmp_path / "cache"
    proc = _cli("bench", "synth:sphere:500", "--frames", "1", "--no-engine", flag, str(path),
                env={"PARRENDER_CACHE_DIR": str(cache)})  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()] and proc.stderr.startswith(
        f"parrender: error: {flag} {path}: "
    )
    assert unchanged() and not cache.exists()  # refused before the model was even loaded


def test_planted_temp_names_are_never_followed(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    target = tmp_path / "run.json"
    for name in ("run.json.tmp", ".run.json.tmp", "run.json~", ".run.json.0.tmp"):
        (tmp_path / name).symlink_to(victim)
    fileio.write_json(target, {"new": True})
    assert victim.read_text() == "keep me"
    assert not target.is_symlink() and target.read_text() == '{\n "new": true\n}\n'


def test_temp_names_are_unpredictable(tmp_path, monkeypatch):
    used = []
    real = os.replace
    monkeypatch.setattr(fileio.os, "replace", lambda a, b: (used.append(Path(a).name), real(a, b))[1])
    for _ in range(3):
        fileio.write_json(tmp_path / "run.json", {})
    assert len(set(used)) == 3
    assert all(
        n.startswith(".run.json.") and n.endswith(".tmp") and len(n) > len(".run.json..tmp") for n in used
    )


WRITER = """
import sys
from parrender import fileio
path, me = sys.argv[1], int(sys.argv[2])
for i in range(100):
    fileio.write_json(path, {"writer": me, "i": i, "pad": "x" * (1000 * me)})
print("ok")
"""


def test_concurrent_writers_of_one_path_never_collide(tmp_path):
    import json
    import subprocess
    import sys

    target = tmp_path / "run.json"
    procs = [
        subprocess.Popen([sys.executable, "-c", WRITER, str(target), str(me)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
        for me in range(4)
    ]  # fmt: skip
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0 and out.strip() == "ok", err
    doc = json.loads(target.read_text())
    assert doc["i"] == 99 and doc["pad"] == "x" * (1000 * doc["writer"])
    assert _names(tmp_path) == ["run.json"]


def test_enospc_mid_write_names_the_file_keeps_the_old_and_removes_the_temp(tmp_path, monkeypatch):
    import errno

    target = tmp_path / "run.json"
    target.write_text("old")
    real_fdopen = os.fdopen

    def full(*a):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(
        fileio.os, "fdopen", lambda fd, *a, **k: FailingFile(real_fdopen(fd, *a, **k), 1, full)
    )
    with pytest.raises(fileio.OutputError) as info:
        fileio.write_json(target, {"new": 1})
    assert str(info.value) == f"{target}: cannot write: No space left on device"
    assert target.read_text() == "old" and _names(tmp_path) == ["run.json"]


@pytest.mark.parametrize(
    "write",
    [
        lambda p: fileio.write_json(p, {"pad": "x" * 100_000}),
        lambda p: fileio.write_png(
            p, np.random.default_rng(0).integers(0, 255, (200, 200, 3), dtype=np.uint8)
        ),
        lambda p: fileio.write_npy(p, np.ones(100_000)),
    ],
    ids=["json", "png", "npy"],
)
def test_a_full_file_system_keeps_the_old_file_and_leaves_no_temp(tmp_path, write):
    from mounts import fill, small_tmpfs

    with small_tmpfs(tmp_path / "mnt") as mnt:
        target = mnt / "out"
        target.write_bytes(b"old")
        fill(mnt)
        with pytest.raises(fileio.OutputError) as info:
            write(target)
        assert str(info.value) == f"{target}: cannot write: No space left on device"
        assert target.read_bytes() == b"old" and _names(mnt) == ["filler", "out"]


def test_render_onto_a_full_disk_is_one_line_and_the_old_frame_survives(tmp_path):
    from mounts import fill, small_tmpfs

    with small_tmpfs(tmp_path / "mnt") as mnt:
        frame = mnt / "frame.png"
        frame.write_bytes(b"old frame")
        fill(mnt)
        proc = _cli("render", "synth:sphere:500", "-o", str(frame), "--size", "320x180")
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.strip() == f"parrender: error: {frame}: cannot write: No space left on device"
        assert frame.read_bytes() == b"old frame" and _names(mnt) == ["filler", "frame.png"]


@pytest.mark.parametrize(
    "entry, make, complaint",
    [
        ("images", lambda p: p.write_text("a file"), "its entry images exists and is not a folder"),
        ("results.json", lambda p: p.mkdir(), "its entry results.json is a folder"),
        (
            "summary.md",
            lambda p: p.symlink_to(p.parent.parent / "victim.txt"),
            "its entry summary.md is a symbolic link",
        ),
    ],
)
def test_compare_refuses_a_report_folder_with_bad_entries_before_the_run(tmp_path, entry, make, complaint):
    (tmp_path / "victim.txt").write_text("keep me")
    out = tmp_path / "report"
    out.mkdir()
    make(out / entry)
    cache = tmp_path / "cache"
    proc = _cli("compare", "synth:sphere:500", "-c", "db-2", "--frames", "1", "-o", str(out),
                env={"PARRENDER_CACHE_DIR": str(cache)})  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip() == proc.stderr.strip().splitlines()[0]
    assert proc.stderr.startswith(f"parrender: error: -o {out}: {complaint}")
    assert not cache.exists() and _names(out) == [entry]  # refused before any model was loaded
    assert (tmp_path / "victim.txt").read_text() == "keep me"
