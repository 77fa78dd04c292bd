"""Shared memory for one engine: every worker's colour (and, where needed, depth) slot and the output.

One segment holds all buffers, laid out once from the plan, so there is a single name to hand to
workers and a single thing to unlink. Python gives the segment an unpredictable name and creates it
with owner-only permissions (mode 0600). Only what the compound needs is allocated: a depth slot
exists only for tasks whose pixels are depth-composited, and a slot is as large as the biggest task
viewport, not the whole frame. Depth slots hold float32 or, with ``depth_transfer = "unorm16"``,
uint16 values (half the bytes). The output is the composited plan-size image; with
``resolution_scale`` < 1 the master upscales it into a private array of its own.

Cleanup: the master unlinks the segment in ``close()``; if the master is killed, multiprocessing's
resource tracker (shared by the spawned workers) unlinks it once every process has exited.
"""

from __future__ import annotations

from dataclasses import dataclass
from multiprocessing import shared_memory

import numpy as np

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
        """Create a new segment (master side)."""
        segment = shared_memory.SharedMemory(create=True, size=max(layout.nbytes, 1))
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
