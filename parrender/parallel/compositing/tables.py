"""The validated region tables of the compositing kernel, and the one place that calls it.

:class:`CompositeTables` holds a frame's regions as the kernel's flat arrays, checked once;
:class:`FrameComposite` adds the tasks' depth slots and runs the kernel on a band of output rows
(:meth:`FrameComposite.run`, what master and workers alike call); :func:`composite` is the
checked entry for callers that have not validated their inputs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from parrender.decomp.share import FULL_MASK
from parrender.parallel.compositing.kernels import AVERAGE_MAX_GROUPS, composite_lattice_rows, composite_rows
from parrender.parallel.pixels import DEPTH_DTYPES

KERNEL_ARGUMENTS = ("region_rects", "region_offsets", "region_masks", "region_task_ptr", "region_tasks")
"""The kernel's names of the region tables, in call order (see :meth:`CompositeTables.kernel_arrays`)."""


def frozen(a: np.ndarray) -> np.ndarray:
    """``a`` as a C-contiguous read-only array."""
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class CompositeTables:
    """A frame's region tables of the kernel (``kernels.composite_rows``), validated once.

    Fields: ``rects`` (R, 4) int64 ``(x, y, w, h)`` in eye-image coordinates, ``offsets`` (R, 2)
    int64 ``(ox, oy)`` output placement, ``masks`` (R,) uint32 channel masks, ``task_ptr`` (R + 1,)
    int64 and ``tasks`` (M,) int64 (CSR list of contributing tasks per region, in worker order),
    ``n_tasks`` (T), and optionally ``out_shape`` (H, W) to bounds-check placement. Pixel and
    subpixel compounds add ``lattice`` (T, 4) int64 ``(sx, sy, px, py)``, each task's pixel lattice
    (None: every task owns every pixel of its regions), and ``groups`` (T,) int64, each task's
    sample group (None: one group); the regions they make strided or multi-group run
    ``kernels.composite_lattice_rows``, the others ``kernels.composite_rows`` (``split``, derived).

    Construction checks that regions have non-negative sizes, task indices are in ``[0, T)``,
    placed regions lie inside ``out_shape`` (when given) and regions overlapping in the output have
    disjoint masks (which makes any row split race-free). Arrays are stored read-only. Build with
    :meth:`from_lists` for convenience.
    """

    rects: np.ndarray
    offsets: np.ndarray
    masks: np.ndarray
    task_ptr: np.ndarray
    tasks: np.ndarray
    n_tasks: int
    out_shape: tuple[int, int] | None = None
    lattice: np.ndarray | None = None
    groups: np.ndarray | None = None
    split: _Split | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        rects = np.asarray(self.rects)
        R = rects.shape[0] if rects.ndim == 2 else -1
        if rects.ndim != 2 or rects.shape[1] != 4:
            raise ValueError(f"rects must be (R, 4), got shape {rects.shape}")
        offsets = np.asarray(self.offsets)
        if offsets.shape != (R, 2):
            raise ValueError(f"offsets must be ({R}, 2), got shape {offsets.shape}")
        masks = np.asarray(self.masks)
        if masks.shape != (R,):
            raise ValueError(f"masks must be ({R},), got shape {masks.shape}")
        if masks.size and (masks.min() < 0 or masks.max() > FULL_MASK):
            raise ValueError("masks must be uint32 values")
        ptr = np.asarray(self.task_ptr)
        tasks = np.asarray(self.tasks)
        if ptr.shape != (R + 1,) or ptr[0] != 0 or np.any(np.diff(ptr) < 0) or ptr[-1] != tasks.size:
            raise ValueError("task_ptr must be a non-decreasing (R + 1,) CSR pointer from 0 to len(tasks)")
        if tasks.ndim != 1:
            raise ValueError("tasks must be 1-D")
        n_tasks = int(self.n_tasks)
        if tasks.size and (tasks.min() < 0 or tasks.max() >= n_tasks):
            raise ValueError(f"region task indices must lie in [0, {n_tasks})")
        if np.any(rects[:, 2:] < 0):
            raise ValueError("region sizes must be >= 0")
        out_x0 = offsets[:, 0] + rects[:, 0]
        out_y0 = offsets[:, 1] + rects[:, 1]
        out_x1 = out_x0 + rects[:, 2]
        out_y1 = out_y0 + rects[:, 3]
        if self.out_shape is not None:
            H, W = (int(v) for v in self.out_shape)
            bad = (out_x0 < 0) | (out_y0 < 0) | (out_x1 > W) | (out_y1 > H)
            nonempty = (rects[:, 2] > 0) & (rects[:, 3] > 0)
            if np.any(bad & nonempty):
                r = int(np.flatnonzero(bad & nonempty)[0])
                raise ValueError(
                    f"region {r} placed at x {out_x0[r]}..{out_x1[r]}, "
                    f"y {out_y0[r]}..{out_y1[r]} outside the {W}x{H} output"
                )
            object.__setattr__(self, "out_shape", (H, W))
        # Overlapping placed regions must not share channels: otherwise the result would depend on
        # region order and concurrent row owners would race on the same bytes.
        ov = (
            (out_x0[:, None] < out_x1[None, :])
            & (out_x0[None, :] < out_x1[:, None])
            & (out_y0[:, None] < out_y1[None, :])
            & (out_y0[None, :] < out_y1[:, None])
        )
        np.fill_diagonal(ov, False)
        shared = (masks.astype(np.uint64)[:, None] & masks.astype(np.uint64)[None, :]) != 0
        if np.any(ov & shared):
            i, j = (int(v) for v in np.argwhere(ov & shared)[0])
            raise ValueError(f"regions {i} and {j} overlap in the output with intersecting masks")
        object.__setattr__(self, "rects", frozen(rects.astype(np.int64)))
        object.__setattr__(self, "offsets", frozen(offsets.astype(np.int64)))
        object.__setattr__(self, "masks", frozen(masks.astype(np.uint32)))
        object.__setattr__(self, "task_ptr", frozen(ptr.astype(np.int64)))
        object.__setattr__(self, "tasks", frozen(tasks.astype(np.int64)))
        object.__setattr__(self, "n_tasks", n_tasks)
        if self.lattice is not None:
            lattice = np.asarray(self.lattice)
            if lattice.shape != (n_tasks, 4):
                raise ValueError(f"lattice must be ({n_tasks}, 4), got shape {lattice.shape}")
            if n_tasks and (
                np.any(lattice[:, :2] < 1)
                or np.any(lattice[:, 2:] < 0)
                or np.any(lattice[:, 2:] >= lattice[:, :2])
            ):
                raise ValueError(
                    "lattice rows must be (sx, sy, px, py) with strides >= 1 and 0 <= offset < stride"
                )
            object.__setattr__(self, "lattice", frozen(lattice.astype(np.int64)))
        if self.groups is not None:
            groups = np.asarray(self.groups)
            if groups.shape != (n_tasks,):
                raise ValueError(f"groups must be ({n_tasks},), got shape {groups.shape}")
            object.__setattr__(self, "groups", frozen(groups.astype(np.int64)))
        object.__setattr__(self, "split", _Split.of(self))

    @classmethod
    def from_lists(
        cls,
        rects: Sequence[Sequence[int]],
        tasks: Sequence[Sequence[int]],
        offsets: Sequence[Sequence[int]] | None = None,
        masks: Sequence[int] | None = None,
        *,
        n_tasks: int | None = None,
        out_shape: tuple[int, int] | None = None,
        task_depth_slot: Sequence[int] | None = None,
        lattice: Sequence[Sequence[int]] | None = None,
        groups: Sequence[int] | None = None,
    ) -> CompositeTables:
        """Build tables from per-region lists: ``rects[r] = (x, y, w, h)``, ``tasks[r]`` = task
        indices in worker order, ``offsets[r] = (ox, oy)`` (default (0, 0)), ``masks[r]`` (default
        :data:`FULL_MASK`).

        ``n_tasks`` defaults to ``max task + 1``. When ``task_depth_slot`` is given, the
        no-depth rule is checked too (see :meth:`check_depth_rule`).
        """
        R = len(rects)
        if len(tasks) != R:
            raise ValueError(f"{R} rects but {len(tasks)} task lists")
        offsets = [(0, 0)] * R if offsets is None else offsets
        masks = [FULL_MASK] * R if masks is None else masks
        ptr = np.zeros(R + 1, dtype=np.int64)
        ptr[1:] = np.cumsum([len(t) for t in tasks])
        flat = np.array([int(t) for ts in tasks for t in ts], dtype=np.int64)
        if n_tasks is None:
            n_tasks = int(flat.max()) + 1 if flat.size else 0
        tables = cls(
            rects=np.array(rects, dtype=np.int64).reshape(R, 4),
            offsets=np.array(offsets, dtype=np.int64).reshape(R, 2),
            masks=np.array([int(m) for m in masks], dtype=np.uint64).reshape(R),
            task_ptr=ptr,
            tasks=flat,
            n_tasks=n_tasks,
            out_shape=out_shape,
            lattice=None if lattice is None else np.array(lattice, dtype=np.int64).reshape(-1, 4),
            groups=None if groups is None else np.array(groups, dtype=np.int64),
        )
        if task_depth_slot is not None:
            tables.check_depth_rule(task_depth_slot)
        return tables

    def __reduce__(self):
        # An unpickled copy (a worker's, with every frame's message) comes from validated tables: it
        # is rebuilt read-only without checking again (the checks would cost more than the frame's
        # whole message). Read-only matters: writable arrays would be another numba signature, and
        # a worker would compile afresh instead of loading the cached kernel.
        return (
            _rebuilt,
            (
                type(self),
                {
                    "rects": self.rects,
                    "offsets": self.offsets,
                    "masks": self.masks,
                    "task_ptr": self.task_ptr,
                    "tasks": self.tasks,
                    "n_tasks": self.n_tasks,
                    "out_shape": self.out_shape,
                    "lattice": self.lattice,
                    "groups": self.groups,
                    "split": self.split,
                },
            ),
        )

    def with_tasks(self, tasks: np.ndarray) -> CompositeTables:
        """These tables with the regions' task list replaced by ``tasks`` (the same length; the caller
        checked the indices), without validating the regions again: the tile queue's per-frame owners
        of tiles checked once. The kernel split is derived again from the new tasks."""
        tasks = np.asarray(tasks, dtype=np.int64)
        if tasks.shape != self.tasks.shape:
            raise ValueError(f"tasks must have shape {self.tasks.shape}, got {tasks.shape}")
        _, (cls, fields) = self.__reduce__()
        tables = _rebuilt(cls, dict(fields, tasks=tasks, split=None))
        object.__setattr__(tables, "split", _Split.of(tables))
        return tables

    def kernel_arrays(self) -> dict[str, np.ndarray]:
        """The tables under :func:`composite_rows`'s argument names (``region_rects``,
        ``region_offsets``, ``region_masks``, ``region_task_ptr``, ``region_tasks``)."""
        return dict(zip(KERNEL_ARGUMENTS, (self.rects, self.offsets, self.masks, self.task_ptr, self.tasks)))

    @property
    def n_regions(self) -> int:
        """Number of regions R."""
        return int(self.rects.shape[0])

    def region_task_list(self, r: int) -> np.ndarray:
        """Tasks contributing to region ``r``, in compositing order."""
        return self.tasks[self.task_ptr[r] : self.task_ptr[r + 1]]

    def check_depth_rule(self, task_depth_slot: Sequence[int] | np.ndarray) -> None:
        """Raise ValueError unless every task without depth (slot -1) is the only task of each
        region it appears in, and ``task_depth_slot`` has one entry per task."""
        slots = np.asarray(task_depth_slot)
        if slots.shape != (self.n_tasks,):
            raise ValueError(f"task_depth_slot must have shape ({self.n_tasks},), got {slots.shape}")
        if self.tasks.size == 0:
            return
        counts = np.diff(self.task_ptr)
        region_of = np.repeat(np.arange(self.n_regions), counts)
        bad = (slots[self.tasks] < 0) & (counts[region_of] > 1) & ~self.split.general[region_of]
        if np.any(bad):
            k = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"task {int(self.tasks[k])} has no depth but shares region {int(region_of[k])} "
                "with other tasks"
            )
        # lattice regions: a task without depth may share the region, not a pixel of its sample group
        for r in np.flatnonzero(self.split.general):
            tasks = self.region_task_list(int(r))
            for i, a in enumerate(tasks):
                for b in tasks[i + 1 :]:
                    if (
                        (slots[a] < 0 or slots[b] < 0)
                        and self._same_group(a, b)
                        and self._lattices_meet(a, b)
                    ):
                        lacking = int(a if slots[a] < 0 else b)
                        raise ValueError(
                            f"task {lacking} has no depth but shares pixels of region {int(r)} "
                            "with another task of its sample group"
                        )

    def _same_group(self, a: int, b: int) -> bool:
        return self.groups is None or self.groups[a] == self.groups[b]

    def _lattices_meet(self, a: int, b: int) -> bool:
        if self.lattice is None:
            return True
        (sa, ta, pa, qa), (sb, tb, pb, qb) = self.lattice[a], self.lattice[b]
        return (pa - pb) % math.gcd(int(sa), int(sb)) == 0 and (qa - qb) % math.gcd(int(ta), int(tb)) == 0


@dataclass(frozen=True, eq=False)
class _Split:
    """The regions of a ``CompositeTables`` per kernel: ``classic`` (rects, offsets, masks, task_ptr,
    tasks) for ``composite_rows``; ``lattice`` (the same plus each entry's group within its region
    and each region's group count) for ``composite_lattice_rows``, None when no region needs it;
    ``general`` (R,) bool, which regions went there."""

    general: np.ndarray
    classic: tuple
    lattice: tuple | None

    def __reduce__(self):
        # read-only again when unpickled (see CompositeTables.__reduce__: the kernels' cached signatures)
        return (_rebuilt_split, (self.general, self.classic, self.lattice))

    @classmethod
    def of(cls, tables: CompositeTables) -> _Split:
        """Sort ``tables``' regions: strided tasks or several sample groups make a region a lattice region."""
        R, ptr, tasks = tables.n_regions, tables.task_ptr, tables.tasks
        general = np.zeros(R, dtype=bool)
        whole = (tables.rects, tables.offsets, tables.masks, tables.task_ptr, tables.tasks)
        if tables.lattice is None and tables.groups is None:
            # no strides and one sample group: every region is classic, without a walk over them (the
            # tile queue derives the split again every frame)
            return cls(frozen(general), whole, None)
        strided = (
            np.zeros(tables.n_tasks, dtype=bool)
            if tables.lattice is None
            else np.any(tables.lattice[:, :2] != 1, axis=1)
        )
        local = np.zeros(tasks.size, dtype=np.int64)
        count = np.ones(R, dtype=np.int64)
        for r in range(R):
            members = tasks[ptr[r] : ptr[r + 1]]
            if tables.groups is not None and members.size:
                _, inverse = np.unique(tables.groups[members], return_inverse=True)
                local[ptr[r] : ptr[r + 1]] = inverse
                count[r] = int(inverse.max()) + 1
            general[r] = bool(np.any(strided[members])) or count[r] > 1
        if np.any(count > AVERAGE_MAX_GROUPS):
            raise ValueError(f"a region averages more than {AVERAGE_MAX_GROUPS} sample groups")
        if not general.any():
            return cls(frozen(general), whole, None)
        return cls(
            frozen(general),
            _subset(tables, ~general),
            _subset(tables, general)
            + (
                frozen(np.concatenate([local[ptr[r] : ptr[r + 1]] for r in np.flatnonzero(general)])),
                frozen(count[general]),
                tables.lattice
                if tables.lattice is not None
                else frozen(np.tile(np.array([1, 1, 0, 0]), (tables.n_tasks, 1))),
            ),
        )


def _rebuilt_split(general, classic, lattice) -> _Split:
    """A ``_Split`` from unpickled arrays, made read-only."""
    return _Split(
        frozen(general),
        tuple(frozen(a) for a in classic),
        None if lattice is None else tuple(frozen(a) for a in lattice),
    )


def _subset(tables: CompositeTables, keep: np.ndarray) -> tuple:
    """(rects, offsets, masks, task_ptr, tasks) of the regions ``keep`` selects."""
    rows = np.flatnonzero(keep)
    lists = [tables.tasks[tables.task_ptr[r] : tables.task_ptr[r + 1]] for r in rows]
    ptr = np.zeros(rows.size + 1, dtype=np.int64)
    ptr[1:] = np.cumsum([len(t) for t in lists])
    flat = np.concatenate(lists).astype(np.int64) if lists else np.zeros(0, dtype=np.int64)
    return (
        frozen(tables.rects[rows]),
        frozen(tables.offsets[rows]),
        frozen(tables.masks[rows]),
        frozen(ptr),
        frozen(flat),
    )


def _rebuilt(cls, fields: dict):
    """An instance of the frozen dataclass ``cls`` from already validated ``fields``, arrays made read-only."""
    obj = object.__new__(cls)
    for name, value in fields.items():
        object.__setattr__(obj, name, frozen(value) if isinstance(value, np.ndarray) else value)
    return obj


def _check_inputs(tables: CompositeTables, out, layers_color, layers_depth, task_depth_slot, rois):
    if not (
        isinstance(out, np.ndarray)
        and out.dtype == np.uint32
        and out.ndim == 2
        and out.flags.c_contiguous
        and out.flags.writeable
    ):
        raise ValueError("out must be a writeable C-contiguous (H, W) uint32 array")
    if tables.out_shape is not None and out.shape != tables.out_shape:
        raise ValueError(f"out has shape {out.shape}, tables were built for {tables.out_shape}")
    if tables.out_shape is None and tables.n_regions:
        H, W = out.shape
        x0 = tables.offsets[:, 0] + tables.rects[:, 0]
        y0 = tables.offsets[:, 1] + tables.rects[:, 1]
        nonempty = (tables.rects[:, 2] > 0) & (tables.rects[:, 3] > 0)
        bad = (x0 < 0) | (y0 < 0) | (x0 + tables.rects[:, 2] > W) | (y0 + tables.rects[:, 3] > H)
        if np.any(bad & nonempty):
            raise ValueError(f"a region is placed outside the {W}x{H} output")
    T = tables.n_tasks
    if not (
        isinstance(layers_color, np.ndarray)
        and layers_color.dtype == np.uint32
        and layers_color.ndim == 2
        and layers_color.flags.c_contiguous
        and layers_color.shape[0] == T
    ):
        raise ValueError(f"layers_color must be a C-contiguous ({T}, S) uint32 array")
    if not (
        isinstance(layers_depth, np.ndarray)
        and layers_depth.dtype.name in DEPTH_DTYPES
        and layers_depth.ndim == 2
        and layers_depth.flags.c_contiguous
    ):
        raise ValueError("layers_depth must be a C-contiguous (D, S) float32 or uint16 array")
    if task_depth_slot.shape != (T,):
        raise ValueError(f"task_depth_slot must have shape ({T},)")
    D = layers_depth.shape[0]
    if T and (task_depth_slot.min() < -1 or task_depth_slot.max() >= D):
        raise ValueError(f"task depth slots must lie in [-1, {D})")
    if rois.shape != (T, 4):
        raise ValueError(f"rois must have shape ({T}, 4)")
    if T:
        if np.any(rois[:, 2:] < 0):
            raise ValueError("ROI sizes must be >= 0")
        area = rois[:, 2] * rois[:, 3]
        if np.any(area > layers_color.shape[1]):
            raise ValueError(f"a ROI holds more pixels than a colour slot ({layers_color.shape[1]})")
        has_depth = task_depth_slot >= 0
        if np.any(has_depth & (area > layers_depth.shape[1])):
            raise ValueError(f"a ROI holds more pixels than a depth slot ({layers_depth.shape[1]})")
    tables.check_depth_rule(task_depth_slot)


def composite(
    tables: CompositeTables,
    out: np.ndarray,
    layers_color: np.ndarray,
    layers_depth: np.ndarray | None,
    task_depth_slot,
    rois,
    background: int = 0,
    rows: tuple[int, int] | None = None,
    *,
    check: bool = True,
) -> None:
    """Composite output rows ``rows = (r0, r1)`` (default: all) of ``out`` in place.

    Coerces the per-frame ``task_depth_slot`` and ``rois`` to int64, validates every input against
    ``tables`` (shapes, dtypes, slot and ROI sizes, the no-depth rule, output placement) unless
    ``check=False``, and runs the kernel. ``layers_depth=None`` means no depth slots. Releases the
    GIL inside the kernel, so threads may share one frame by row bands.
    """
    if layers_depth is None:
        layers_depth = np.zeros((0, 1), dtype=np.float32)
    task_depth_slot = np.ascontiguousarray(task_depth_slot, dtype=np.int64)
    rois = np.ascontiguousarray(rois, dtype=np.int64).reshape(-1, 4)
    if check:
        _check_inputs(tables, out, layers_color, layers_depth, task_depth_slot, rois)
    r0, r1 = (0, out.shape[0]) if rows is None else (int(rows[0]), int(rows[1]))
    run_kernel(tables, out, layers_color, layers_depth, task_depth_slot, rois, background, r0, r1)


def run_kernel(
    tables: CompositeTables,
    out,
    layers_color,
    layers_depth,
    task_depth_slot,
    rois,
    background: int,
    row_start: int,
    row_end: int,
) -> None:
    """The kernel call itself, on inputs already checked: the one place its arguments are spelled out."""
    split = tables.split
    rects, offsets, masks, task_ptr, tasks = split.classic
    if rects.shape[0]:
        composite_rows(
            out,
            layers_color,
            layers_depth,
            rects,
            offsets,
            masks,
            task_ptr,
            tasks,
            task_depth_slot,
            rois,
            np.uint32(background),
            row_start,
            row_end,
        )
    if split.lattice is not None:
        rects, offsets, masks, task_ptr, tasks, groups, group_count, lattice = split.lattice
        composite_lattice_rows(
            out,
            layers_color,
            layers_depth,
            rects,
            offsets,
            masks,
            task_ptr,
            tasks,
            groups,
            group_count,
            lattice,
            task_depth_slot,
            rois,
            np.uint32(background),
            row_start,
            row_end,
        )


@dataclass(frozen=True, eq=False)
class FrameComposite:
    """What compositing one frame needs besides the pixels and the ROIs: the regions of the frame's
    shares, each task's depth slot (-1: none) and the background pixel. Validated on construction;
    it travels in every frame's message, and a copy unpickled there is trusted (read-only arrays).
    """

    tables: CompositeTables
    depth_slots: np.ndarray
    background: int

    def __post_init__(self) -> None:
        slots = frozen(np.asarray(self.depth_slots, dtype=np.int64))
        self.tables.check_depth_rule(slots)
        object.__setattr__(self, "depth_slots", slots)
        object.__setattr__(self, "background", int(self.background))

    def __reduce__(self):
        # see CompositeTables.__reduce__
        return (
            _rebuilt,
            (
                type(self),
                {"tables": self.tables, "depth_slots": self.depth_slots, "background": self.background},
            ),
        )

    @classmethod
    def for_plan(cls, plan, background: int, op=None) -> FrameComposite:
        """The regions of ``plan`` (a ``decomp.compound.Plan``), all of them or those of ``op`` (a
        ``CompositeOp`` or a collection of them)."""
        ops = None if op is None else {op} if not isinstance(op, (set, frozenset, tuple, list)) else set(op)
        regions = [r for r in plan.regions if ops is None or r.op in ops]
        shares = plan.shares
        lattice = None
        if any(s.strided for s in shares):
            lattice = [(*s.pixel_stride, *s.pixel_offset) for s in shares]
        groups = [t.group for t in plan.tasks] if any(t.group >= 0 for t in plan.tasks) else None
        slots = np.full(len(plan.tasks), -1, dtype=np.int64)
        for slot, task in enumerate(plan.depth_tasks):
            slots[task] = slot
        width, height = plan.output_size
        tables = CompositeTables.from_lists(
            [r.rect for r in regions], [r.tasks for r in regions],
            [plan.eyes[r.eye_index].offset for r in regions], [plan.eyes[r.eye_index].mask for r in regions],
            n_tasks=len(plan.tasks), out_shape=(height, width), lattice=lattice, groups=groups,
        )  # fmt: skip
        return cls(tables, slots, background)

    def run(self, memory, rois: np.ndarray, rows: tuple[int, int]) -> float:
        """Composite output rows ``rows`` of ``memory`` (a ``FrameMemory``) from its layers; the seconds it took.

        ``rois`` is the (T, 4) int64 array of what each task read back this frame.
        """
        if self.tables.n_regions == 0 or rows[0] >= rows[1]:
            return 0.0
        t0 = time.perf_counter()
        run_kernel(
            self.tables,
            memory.output,
            memory.layers_color,
            memory.layers_depth,
            self.depth_slots,
            rois,
            self.background,
            rows[0],
            rows[1],
        )
        return time.perf_counter() - t0
