"""Shared memory for one engine: every worker's colour (and, where needed, depth) slot and the output.

One segment holds all buffers, laid out once from the plan, so there is a single name to hand to
workers and a single thing to unlink. Python gives the segment an unpredictable name and creates it
with owner-only permissions (mode 0600). Only what the compound needs is allocated: a depth slot
exists only for tasks whose pixels are depth-composited, and a slot is as large as the biggest task
viewport, not the whole frame. Depth slots hold float32 or, with ``depth_transfer = "unorm16"``,
uint16 values (half the bytes). The output is the composited plan-size image; with
``resolution_scale`` < 1 the master upscales it into a private array of its own.

Cleanup: the master unlinks the segment in ``close()``; if the master is killed, multiprocessing's
resource tracker (shared by the spawned workers) unlinks it once every process has exited. When
the whole process group is killed (an OOM killer, ``timeout -s KILL``, a batch scheduler), the
tracker dies too and nothing unlinks the segment. Segments are therefore named
``parrender-<uid>-<pid>-<start time>-<random>`` after the master that owns them (its pid and its
kernel start time, so a reused pid does not pass for the owner), and every new engine first
unlinks the segments of this user whose owner no longer runs (``reclaim_orphans``): never another
user's, never a live process's.
"""

from __future__ import annotations

import os
import re
import secrets
from dataclasses import dataclass
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

SHM_DIR = Path("/dev/shm")
SEGMENT_PREFIX = "parrender"
_SEGMENT_NAME = re.compile(rf"^{SEGMENT_PREFIX}-(\d+)-(\d+)-(\d+)-[0-9a-f]+$")

ALIGN = 64
DEPTH_DTYPES = ("float32", "uint16")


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
        slot_pixels = max([t.viewport[2] * t.viewport[3] for t in plan.tasks] + [1])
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


def segment_name() -> str:
    """A fresh segment name that says whose it is (see the module docstring)."""
    pid = os.getpid()
    return f"{SEGMENT_PREFIX}-{os.getuid()}-{pid}-{process_start_time(pid) or 0}-{secrets.token_hex(8)}"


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

    def __init__(self, segment: shared_memory.SharedMemory, layout: BufferLayout, owner: bool):
        self.segment = segment
        self.layout = layout
        self.owner = owner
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
        """Create a new segment (master side), after reclaiming those of dead masters."""
        reclaim_orphans()
        segment = shared_memory.SharedMemory(name=segment_name(), create=True, size=max(layout.nbytes, 1))
        return cls(segment, layout, owner=True)

    @classmethod
    def attach(cls, name: str, layout: BufferLayout) -> FrameMemory:
        """Map an existing segment (worker side)."""
        return cls(shared_memory.SharedMemory(name=name), layout, owner=False)

    @property
    def name(self) -> str:
        """The segment's name, for workers to attach."""
        return self.segment.name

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
        """Drop the views and unmap; the owner also unlinks, first, so a lingering view cannot leak the name."""
        self.layers_color = self.layers_depth = self.output = None  # type: ignore[assignment]
        if self.owner:
            try:
                self.segment.unlink()
            except FileNotFoundError:
                pass
        try:
            self.segment.close()
        except BufferError:
            # A caller still holds a view into the buffers; the mapping goes when that view does.
            pass
