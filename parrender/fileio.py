"""The one way parrender writes a file: checked first, written aside, fsynced, renamed into place.

Every output (JSON, CSV, PNG, NPY, TOML, report pages and plots, exported PLY, the kd-tree cache)
goes through :func:`atomic_write` or one of the ``write_*`` helpers built on it, so one rule holds
for all of them:

* **The target is checked first** (:func:`check_output`): it must be absent or a regular file, and
  not a symbolic link; its folder must exist and be writable. A device node, FIFO, socket, folder
  or symlink at the path is refused in one line (:class:`OutputError`) before anything is written,
  so ``--json /dev/full`` can never replace a device with a file, nor a link be silently replaced
  or followed. Commands run the same check on every output path before their run starts
  (``commands.args.check_writable``).
* **The content goes to a temp file created exclusively in the target's folder** with an
  unpredictable name (``tempfile.mkstemp``: ``O_CREAT | O_EXCL``, ``.<name>.<random>.tmp``), so a
  planted ``run.json.tmp`` symlink is never followed and two writers of one path never share a
  temp. The rename stays on one file system.
* **It is fsynced and renamed over the target with ``os.replace``**: a reader sees the old file or
  the new one, whole; concurrent writers each produce a complete file and the last rename wins.
* **On any error or interrupt the temp is removed and the old file is left as it was.** A write
  that fails (``ENOSPC``, ``EIO``, ``EDQUOT``, a read-only file system) raises :class:`OutputError`
  naming the file: ``PATH: cannot write: No space left on device``; the command line prints it as
  ``parrender: error: ...`` and exits 2.

A writer killed with SIGKILL cannot clean up; its temp file is recognizable by name and removed by
a later write of the same target once it is an hour old, far longer than any write takes.

The check and the rename are two steps, so a process that swaps a device node in between can
still win that race; what the rule guarantees is that parrender never *chooses* to replace or
follow anything but a regular file of its own, and never writes through a predictable name.
"""

from __future__ import annotations

import errno
import glob
import io
import json
import os
import stat
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

from parrender.text import printable

ABANDONED_AFTER_S = 3600.0
"""Age after which a temp file belongs to no live writer."""


class OutputError(OSError, ValueError):
    """An output file that is refused or could not be written; ``str()`` is the one line to print.

    An ``OSError`` (so code that tolerates failed writes, like the kd-tree cache, keeps doing so)
    and a ``ValueError`` (so the command line reports it as bad input in one line, exit 2).
    """

    def __init__(
        self, path: str | os.PathLike, reason: str, err: int | None = None, label: str | None = None
    ):
        self.path = Path(path)
        self.reason = reason
        message = f"{label or printable(str(path))}: {reason}"
        super().__init__(err if err is not None else errno.EINVAL, message)

    def __str__(self) -> str:
        return str(self.strerror)


def _kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISREG, "a regular file"),
        (stat.S_ISDIR, "a folder"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def check_output(path: str | os.PathLike, what: str | None = None) -> Path:
    """Refuse an output ``path`` that must not be written (:class:`OutputError`); return it as a ``Path``.

    Allowed: a path that does not exist yet, or an existing regular file, in an existing folder
    this process may write. Refused: a symbolic link (to anything, even a regular file), a device,
    FIFO, socket or folder, a missing or unwritable folder, a file without write permission.
    ``what`` (e.g. ``"--json"``) goes before the path in the message.
    """
    target = Path(path)
    label = f"{what} {printable(str(target))}" if what else printable(str(target))

    def refuse(reason: str, err: int = errno.EINVAL) -> OutputError:
        return OutputError(target, reason, err, label)

    try:
        st = os.lstat(target)
    except FileNotFoundError:
        st = None
    except OSError as e:
        raise refuse(f"cannot check it: {e.strerror or e}", e.errno or errno.EINVAL) from None
    if st is not None:
        if stat.S_ISLNK(st.st_mode):
            raise refuse("is a symbolic link; outputs are written only as regular files (give the real path)")
        if not stat.S_ISREG(st.st_mode):
            raise refuse(f"is {_kind(st.st_mode)}, not a regular file; refusing to replace it")
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise refuse(f"folder {printable(str(folder))} does not exist", errno.ENOENT)
    if not os.access(folder, os.W_OK | os.X_OK):
        raise refuse(f"folder {printable(str(folder))} is not writable", errno.EACCES)
    if st is not None and not os.access(target, os.W_OK):
        raise refuse("not writable", errno.EACCES)
    return target


def check_output_dir(
    path: str | os.PathLike,
    files: tuple[str, ...] = (),
    folders: tuple[str, ...] = (),
    what: str | None = None,
) -> Path:
    """Refuse an output folder ``path`` (and its ``files`` and ``folders`` entries) that cannot be written.

    The folder may not exist yet (its nearest existing ancestor must then be writable); if it
    exists it must be a real folder (not a symlink). Each entry of ``files`` must pass
    :func:`check_output` inside it; each of ``folders`` must be absent or a real folder. Raises
    :class:`OutputError` before anything is created.
    """
    target = Path(path)
    label = f"{what} {printable(str(target))}" if what else printable(str(target))

    def refuse(reason: str, err: int = errno.EINVAL) -> OutputError:
        return OutputError(target, reason, err, label)

    def check_folder(folder: Path, entry: str) -> bool:
        try:
            st = os.lstat(folder)
        except FileNotFoundError:
            return False
        if stat.S_ISLNK(st.st_mode):
            raise refuse(f"{entry}is a symbolic link; refusing to write through it")
        if not stat.S_ISDIR(st.st_mode):
            raise refuse(f"{entry}exists and is not a folder ({_kind(st.st_mode)})")
        return True

    if check_folder(target, ""):
        if not os.access(target, os.W_OK | os.X_OK):
            raise refuse("not writable", errno.EACCES)
        for name in folders:
            sub = target / name
            if check_folder(sub, f"its entry {name} ") and not os.access(sub, os.W_OK | os.X_OK):
                raise refuse(f"its entry {name} is not writable", errno.EACCES)
        for name in files:
            try:
                check_output(target / name)
            except OutputError as e:
                raise refuse(f"its entry {name} {e.reason}", e.errno) from None
        return target
    probe = target
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise refuse(f"cannot create it ({printable(str(probe))} is not a writable folder)", errno.EACCES)
    return target


def make_output_dir(path: str | os.PathLike, what: str | None = None) -> Path:
    """Create output folder ``path`` (and parents) after :func:`check_output_dir`; one-line errors."""
    target = check_output_dir(path, what=what)
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(target, f"cannot create folder: {e.strerror or e}", e.errno) from None
    return target


@contextmanager
def atomic_write(path: str | os.PathLike, *, durable: bool) -> Iterator[BinaryIO]:
    """Write ``path`` through the binary file this yields; it replaces ``path`` when the block ends.

    ``path`` is checked first (:func:`check_output`). The file gets the permissions any file this
    process creates would (0644 less the umask; ``mkstemp`` alone would make it 0600). With
    ``durable`` the file is fsynced before the rename and the folder after it, so the new content
    survives a crash once this returns; without, the write is atomic but may be lost to a crash.
    The temp file is removed on any error, the target left as it was; a failed write raises
    :class:`OutputError` naming ``path``.
    """
    path = check_output(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name[:200]}.", suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise _write_error(path, e) from None
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fchmod(f.fileno(), 0o644 & ~_umask())
            if durable:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError) and not isinstance(e, OutputError):
            raise _write_error(path, e) from e
        raise
    if durable:
        _fsync_dir(path.parent)
    _remove_abandoned_temps(path)


def _write_error(path: Path, e: OSError) -> OutputError:
    return OutputError(path, f"cannot write: {e.strerror or e}", e.errno)


def write_bytes(
    path: str | os.PathLike, data: bytes | bytearray | memoryview, *, durable: bool = True
) -> None:
    """Replace ``path`` with ``data`` atomically (:func:`atomic_write`)."""
    with atomic_write(path, durable=durable) as f:
        f.write(data)


def write_text(path: str | os.PathLike, text: str, *, encoding: str = "utf-8") -> None:
    """Replace ``path`` with ``text`` atomically and durably."""
    write_bytes(path, text.encode(encoding))


def write_json(path: str | os.PathLike, doc: Any, *, default: Callable[[Any], Any] | None = None) -> None:
    """Replace ``path`` with ``doc`` as strict JSON (no NaN, indent 1, trailing newline)."""
    write_text(path, json.dumps(doc, indent=1, allow_nan=False, default=default) + "\n")


def write_with(path: str | os.PathLike, fill: Callable[[io.BytesIO], Any]) -> None:
    """Replace ``path`` with what ``fill(buffer)`` writes into an in-memory buffer.

    For encoders that want a file object (PIL's ``Image.save``, ``np.save``, matplotlib's
    ``savefig``, ``csv.writer`` through a text wrapper): the content is made in memory first, so
    an encoder error leaves nothing behind either.
    """
    buffer = io.BytesIO()
    fill(buffer)
    write_bytes(path, buffer.getbuffer())


def write_png(path: str | os.PathLike, image) -> None:
    """Replace ``path`` with an (h, w, 3|4) uint8 image encoded as PNG."""
    import numpy as np
    from PIL import Image

    arr = np.ascontiguousarray(image, dtype=np.uint8)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4):
        raise ValueError(f"expected an (h, w, 3|4) uint8 image, got shape {arr.shape}")
    picture = Image.fromarray(arr, "RGBA" if arr.shape[2] == 4 else "RGB")
    write_with(path, lambda f: picture.save(f, format="PNG"))


def write_npy(path: str | os.PathLike, array) -> None:
    """Replace ``path`` with ``array`` in NumPy's ``.npy`` format (no pickles)."""
    import numpy as np

    write_with(path, lambda f: np.save(f, array, allow_pickle=False))


def write_figure(path: str | os.PathLike, figure, **savefig_options) -> None:
    """Replace ``path`` with a matplotlib ``figure`` (format from the suffix, PNG by default)."""
    fmt = Path(path).suffix.lstrip(".").lower() or "png"
    write_with(path, lambda f: figure.savefig(f, format=fmt, **savefig_options))


def _remove_abandoned_temps(path: Path) -> None:
    """Remove temp files of ``path`` older than ``ABANDONED_AFTER_S`` (their writer is dead)."""
    now = time.time()
    for tmp in path.parent.glob(f".{glob.escape(path.name[:200])}.*.tmp"):
        try:
            st = os.lstat(tmp)
            if stat.S_ISREG(st.st_mode) and now - st.st_mtime > ABANDONED_AFTER_S:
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
