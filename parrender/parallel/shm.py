"""Shared memory for one engine: every worker's colour (and, where needed, depth) slot and the output.

One segment holds all buffers, laid out once from the plan, so there is a single thing to hand to
workers and a single thing to release. Only what the compound needs is allocated: a depth slot
exists only for tasks whose pixels are depth-composited, and a slot is as large as an eye image, so
that a task's share may move or grow from frame to frame (a balancer) without new memory. Depth slots hold float32 or, with ``depth_transfer = "unorm16"``,
uint16 values (half the bytes). The output is the composited plan-size image; with
``resolution_scale`` < 1 the master upscales it into a private array of its own. Under dynamic
frame resolution the engine lays the buffers out for the full size and each frame's image takes
the start of the output buffer (``FrameMemory.shape_output``).

Lifetime: the segment is anonymous memory (``memfd_create``), not a file in ``/dev/shm``. Workers
receive its file descriptor when they are spawned (passed like the spawn pipe itself), so no name
exists that another process could open, and the kernel frees the memory when the last process
holding it ends, however every process ends: a clean ``close()``, a killed master, or SIGKILL to
the whole process group (an OOM killer, ``timeout -s KILL``, a batch scheduler). No resource
tracker is involved, so killing multiprocessing's tracker cannot disturb it either. The segment's
label, ``parrender-<uid>-<pid>-<random>``, shows in ``/proc/<pid>/maps`` as ``/memfd:<label>``.

Versions before anonymous segments left named ones in ``/dev/shm`` after a group kill
(``parrender-<uid>-<pid>-<start time>-<random>``); every new engine still unlinks those whose
owner no longer runs (``reclaim_orphans``): never another user's, never a live process's.
"""

from __future__ import annotations

import mmap
import os
import re
import secrets
from dataclasses import dataclass
from multiprocessing import reduction
from pathlib import Path

import numpy as np

from parrender.parallel.pixels import DEPTH_DTYPES

SHM_DIR = Path("/dev/shm")
SEGMENT_PREFIX = "parrender"
_SEGMENT_NAME = re.compile(rf"^{SEGMENT_PREFIX}-(\d+)-(\d+)-(\d+)-[0-9a-f]+$")

ALIGN = 64


@dataclass(frozen=True)
class BufferLayout:
    """Byte layout of the engine's shared segment (picklable, sent to every worker)."""

    task_count: int
    slot_pixels: int
    depth_slots: int
    depth_dtype: str  # "float32" or "uint16"
    output_size: tuple[int, int]
    color_offset: int
    depth_offset: int
    output_offset: int
    nbytes: int

    @staticmethod
    def for_plan(plan, depth_dtype: str = "float32") -> BufferLayout:
        """Lay out the buffers ``plan`` needs, depth slots of ``depth_dtype`` ("float32" or "uint16")."""
        if depth_dtype not in DEPTH_DTYPES:
            raise ValueError(f"depth_dtype must be one of {', '.join(DEPTH_DTYPES)}, got {depth_dtype!r}")
        # a slot holds a whole eye image, so a task's viewport may move and grow from frame to frame;
        # a pixel compound's task fills only its compact image (Share.compact_size) of it
        slot_pixels = max([eye.size[0] * eye.size[1] for eye in plan.eyes] + [1])
        depth_slots = len(plan.depth_tasks)
        width, height = plan.output_size
        itemsize = np.dtype(depth_dtype).itemsize
        color_offset = 0
        depth_offset = _align(color_offset + plan.worker_count * slot_pixels * 4)
        output_offset = _align(depth_offset + depth_slots * slot_pixels * itemsize)
        nbytes = _align(output_offset + width * height * 4)
        return BufferLayout(
            plan.worker_count, slot_pixels, depth_slots, depth_dtype, (width, height),
            color_offset, depth_offset, output_offset, nbytes,
        )  # fmt: skip

    @property
    def depth_bytes(self) -> int:
        """Bytes of all depth slots together."""
        return self.depth_slots * self.slot_pixels * np.dtype(self.depth_dtype).itemsize


def _align(offset: int) -> int:
    return (offset + ALIGN - 1) // ALIGN * ALIGN


def process_start_time(pid: int) -> int | None:
    """The kernel start time of process ``pid`` (clock ticks since boot), or None if it does not run."""
    try:
        stat = (Path("/proc") / str(pid) / "stat").read_text()
    except OSError:
        return None
    # the command name (field 2) may hold spaces and parentheses: count from the last ')'
    fields = stat.rsplit(")", 1)[1].split()
    return int(fields[19]) if len(fields) > 19 else None


def segment_label() -> str:
    """A fresh label for a segment, saying whose it is (it shows in ``/proc/<pid>/maps``)."""
    return f"{SEGMENT_PREFIX}-{os.getuid()}-{os.getpid()}-{secrets.token_hex(8)}"


def segment_holders(label: str) -> list[int]:
    """Pids of the processes that still map or hold the segment ``label`` (Linux ``/proc``; those this user may read).

    The memory of an anonymous segment exists exactly as long as this list is not empty.
    """
    target = f"/memfd:{label} (deleted)"
    holders = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if any(line.rstrip("\n").endswith(target) for line in (entry / "maps").open()):
                holders.append(int(entry.name))
                continue
            for fd in (entry / "fd").iterdir():
                if os.readlink(fd) == target:
                    holders.append(int(entry.name))
                    break
        except OSError:
            continue
    return holders


class Segment:
    """Anonymous shared memory of a fixed size, mapped read-write.

    Pickling a segment while spawning a process hands the child a duplicate of its file descriptor
    (as multiprocessing does for a pipe); the child maps the same memory. See the module docstring
    for its lifetime.
    """

    def __init__(self, fd: int, size: int, label: str):
        self.size = size
        self.label = label
        self._fd = fd
        self._map = mmap.mmap(fd, size)
        self.buf = memoryview(self._map)

    @classmethod
    def create(cls, size: int) -> Segment:
        """A new zero-filled segment of ``size`` bytes."""
        label = segment_label()
        fd = os.memfd_create(label, os.MFD_CLOEXEC)
        try:
            os.ftruncate(fd, size)
            return cls(fd, size, label)
        except BaseException:
            os.close(fd)
            raise

    def fileno(self) -> int:
        """The segment's descriptor in this process (for record locks on it: ``parallel.tilequeue``)."""
        return self._fd

    def __reduce__(self):
        return _rebuild_segment, (reduction.DupFd(self._fd), self.size, self.label)

    def close(self) -> None:
        """Close the descriptor and unmap; raises ``BufferError`` (keeping the mapping) while a view is held."""
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        if self._map is None:
            return
        self.buf.release()
        self._map.close()
        self._map = None


def _rebuild_segment(dup, size: int, label: str) -> Segment:
    return Segment(dup.detach(), size, label)


def reclaim_orphans() -> list[str]:
    """Unlink this user's parrender segments whose owning master no longer runs; returns their names.

    A segment counts as orphaned only when its name parses, the file belongs to this user, and no
    process with the recorded pid *and* start time exists. Linux only (``/dev/shm``); elsewhere a
    no-op.
    """
    if not SHM_DIR.is_dir() or not hasattr(os, "getuid"):
        return []
    uid = os.getuid()
    reclaimed = []
    for entry in SHM_DIR.iterdir():
        match = _SEGMENT_NAME.match(entry.name)
        if match is None or int(match.group(1)) != uid:
            continue
        try:
            if entry.lstat().st_uid != uid:
                continue
        except OSError:
            continue
        pid, started = int(match.group(2)), int(match.group(3))
        if process_start_time(pid) == started:
            continue  # its master runs
        try:
            entry.unlink()
            reclaimed.append(entry.name)
        except OSError:
            pass
    return reclaimed


class FrameMemory:
    """Numpy views over the engine's shared segment."""

    def __init__(self, segment: Segment, layout: BufferLayout):
        self.segment = segment
        self.layout = layout
        buf = segment.buf
        lay = layout
        width, height = lay.output_size
        self.layers_color = np.ndarray((lay.task_count, lay.slot_pixels), np.uint32, buf, lay.color_offset)
        self.layers_depth = np.ndarray(
            (lay.depth_slots, lay.slot_pixels), np.dtype(lay.depth_dtype), buf, lay.depth_offset
        )
        self.output = np.ndarray((height, width), np.uint32, buf, lay.output_offset)

    @classmethod
    def create(cls, layout: BufferLayout) -> FrameMemory:
        """Create a new segment (master side), after reclaiming the named ones dead masters left."""
        reclaim_orphans()
        return cls(Segment.create(max(layout.nbytes, 1)), layout)

    @property
    def name(self) -> str:
        """The segment's label (``/memfd:<label>`` in ``/proc/<pid>/maps``)."""
        return self.segment.label

    def shape_output(self, shape: tuple[int, int]) -> np.ndarray:
        """Make ``output`` the ``shape`` (H, W) image at the start of the output buffer; returns it.

        Dynamic frame resolution renders each frame at its own size into a buffer laid out for the
        full size: the frame's pixels are packed row after row (not a window of the full-size
        rows), so the kernel and the upscaler see one C-contiguous image whatever the size.
        """
        height, width = (int(v) for v in shape)
        full_w, full_h = self.layout.output_size
        if not (0 < width and 0 < height and width * height <= full_w * full_h):
            raise ValueError(
                f"an output of {width}x{height} does not fit the {full_w}x{full_h} output buffer"
            )
        if self.output.shape != (height, width):
            self.output = np.ndarray((height, width), np.uint32, self.segment.buf, self.layout.output_offset)
        return self.output

    def output_rgba(self) -> np.ndarray:
        """The output image as (H, W, 4) uint8, rows top-down (a view, no copy)."""
        return self.output.view(np.uint8).reshape(self.output.shape[0], self.output.shape[1], 4)

    def color_slot(self, task: int, pixels: int) -> np.ndarray:
        """The first ``pixels`` pixels of a task's colour slot, as a writable uint8 view."""
        return self.layers_color[task, :pixels].view(np.uint8)

    def depth_slot(self, slot: int, pixels: int) -> np.ndarray:
        """The first ``pixels`` values of a depth slot (a view)."""
        return self.layers_depth[slot, :pixels]

    def close(self) -> None:
        """Drop the views and unmap (the memory goes when no process holds it any more)."""
        self.layers_color = self.layers_depth = self.output = None  # type: ignore[assignment]
        try:
            self.segment.close()
        except BufferError:
            # A caller still holds a view into the buffers; the mapping goes when that view does.
            pass
