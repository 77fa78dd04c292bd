"""Atomic file replacement: a reader of the target name sees the old file or the new one, whole.

The new content goes to a unique temp file in the target's folder (so the rename cannot cross a
file system), named ``.<name>.<random>.tmp``; on success it is renamed over the target with
``os.replace``, on any error or interrupt (``BaseException``) it is removed. Concurrent writers
of one target each produce a complete file and the last rename wins. A writer killed with
SIGKILL cannot clean up; its temp file is recognizable by name and removed by a later write of
the same target once it is an hour old, far longer than any write takes.
"""

from __future__ import annotations

import glob
import os
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

ABANDONED_AFTER_S = 3600.0
"""Age after which a temp file belongs to no live writer."""


@contextmanager
def atomic_write(path: str | os.PathLike, *, durable: bool) -> Iterator[BinaryIO]:
    """Write ``path`` through the binary file this yields; it replaces ``path`` when the block ends.

    The file gets the permissions any file this process creates would (0644 less the umask;
    ``mkstemp`` alone would make it 0600). With ``durable`` the file is fsynced before the rename
    and the folder after it, so the new content survives a crash once this returns; without, the
    write is atomic but may be lost to a crash (what an exported PLY needs, not a cache that
    other processes map). The temp file is removed on any error, the target left as it was.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fchmod(f.fileno(), 0o644 & ~_umask())
            if durable:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    if durable:
        _fsync_dir(path.parent)
    _remove_abandoned_temps(path)


def _remove_abandoned_temps(path: Path) -> None:
    """Remove temp files of ``path`` older than ``ABANDONED_AFTER_S`` (their writer is dead)."""
    now = time.time()
    for tmp in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        try:
            if now - tmp.stat().st_mtime > ABANDONED_AFTER_S:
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
