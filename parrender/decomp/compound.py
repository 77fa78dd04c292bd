"""Compile a compound tree (a config, :class:`PlanConfig`) into a flat frame plan for one output size.

The plan is data the engine and the compositor run without knowing which modes made it:

* ``tasks``: one per worker: its ``Share`` (which eye, which pixel viewport of that eye's image,
  which DB range), whether its depth is needed, on which EGL device, and the compounds above it;
* ``eyes``: the eye images (``mono``, or ``left``/``right``) and where each lands in the output
  (side by side, or the same place through disjoint channel masks for anaglyph);
* ``regions``: the eye images cut into rectangles, each listing the tasks that cover it in worker
  order and the ``CompositeOp`` that combines them (``decomp.regions``).

Pixel compounds give tasks pixel lattices inside their viewports and subpixel compounds give each
child a sample group (``Task.group``): over any pixel, the tasks whose lattice holds it fall into
groups (one per subpixel child, or a single one), and within each group their ranges partition
[0, 1). A task's depth is transferred only where another task of its group shares a pixel with it.

Each mode (``decomp.registry``) divides its parent's share among its children; ``compile_plan``
walks the tree and knows no mode by name. Because tiling children tile their parent and DB
children partition its range, the tasks over any pixel always hold ranges that partition [0, 1):
every leaf is drawn exactly once per pixel. :meth:`Plan.with_shares` gives the same plan with
other shares (a balancer's per-frame move), checked to keep that promise.

With ``resolution_scale`` below 1 the engine compiles the plan at :func:`scaled_size` and upscales
each eye image of it onto the same eye of the full-size plan (:func:`upscale_pairs`).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass
from typing import Protocol

from parrender import knobs
from parrender.decomp.modes.base import Mode
from parrender.decomp.nodes import CompoundSpec, TaskSpec
from parrender.decomp.regions import Lineage, Region, cut_regions
from parrender.decomp.registry import MODES
from parrender.decomp.share import FULL_MASK, CompositeOp, EyeImage, Share, lattices_meet
from parrender.errors import ConfigError


class PlanConfig(Protocol):
    """What the plan compiler reads of a config (``config.Config``, which sits above the
    decompositions and is read into this shape there)."""

    name: str
    compound: CompoundSpec | TaskSpec
    size: tuple[int, int] | None
    eye_layout: str
    source: str  # the config's file, named in every error


DEFAULT_SIZE = (1280, 720)
"""The output size when neither the caller nor the config gives one."""

DEMO_PALETTE = (
    (0.90, 0.30, 0.25), (0.25, 0.60, 0.90), (0.35, 0.80, 0.35), (0.95, 0.75, 0.20),
    (0.70, 0.40, 0.85), (0.20, 0.80, 0.80), (0.95, 0.50, 0.70), (0.60, 0.60, 0.60),
)  # fmt: skip


@dataclass(frozen=True)
class Task:
    """One worker: its share of the frame and what stays fixed while shares move."""

    index: int
    share: Share
    needs_depth: bool
    device: int | None
    demo_color: tuple[float, float, float]
    lineage: Lineage
    group: int = -1
    """The sample group: one number per child of a subpixel compound above (-1: none above)."""


@dataclass(frozen=True)
class Plan:
    """A compiled compound: the flat description of a frame."""

    config_name: str
    output_size: tuple[int, int]
    tasks: tuple[Task, ...]
    eyes: tuple[EyeImage, ...]
    regions: tuple[Region, ...]
    mode: str  # e.g. "single", "db", "2d", "eye/db"

    @property
    def worker_count(self) -> int:
        """Number of worker processes."""
        return len(self.tasks)

    @property
    def depth_tasks(self) -> tuple[int, ...]:
        """Indices of the tasks whose depth buffer is transferred for compositing."""
        return tuple(t.index for t in self.tasks if t.needs_depth)

    @property
    def shares(self) -> tuple[Share, ...]:
        """Every task's share, in worker order."""
        return tuple(t.share for t in self.tasks)

    def with_shares(self, shares) -> Plan:
        """This plan with the tasks' shares replaced (same task count, same eyes); ``ValueError`` unless
        the new shares still cover every pixel with ranges partitioning [0, 1), and tasks meet only
        where their depth is transferred."""
        shares = tuple(shares)
        if len(shares) != len(self.tasks):
            raise ValueError(f"{len(shares)} shares for a plan of {len(self.tasks)} tasks")
        for task, share in zip(self.tasks, shares):
            _check_share(task, share, self.eyes)
        groups = tuple(t.group for t in self.tasks)
        regions = cut_regions(self.eyes, shares, tuple(t.lineage for t in self.tasks))
        check_pixel_owners(regions, shares, groups)
        lacking = sorted(depth_tasks(regions, shares, groups) - set(self.depth_tasks))
        if lacking:
            raise ValueError(
                f"task {lacking[0]} shares pixels with other tasks, but its plan transfers no depth for it"
            )
        tasks = tuple(dataclasses.replace(t, share=s) for t, s in zip(self.tasks, shares))
        return dataclasses.replace(self, tasks=tasks, regions=regions)


def _check_share(task: Task, share: Share, eyes: tuple[EyeImage, ...]) -> None:
    where = f"share of task {task.index}"
    if not isinstance(share, Share):
        raise ValueError(f"{where}: expected a Share, got {type(share).__name__}")
    if (share.eye, share.eye_index) != (task.share.eye, task.share.eye_index):
        raise ValueError(
            f"{where}: eye {share.eye!r} ({share.eye_index}), but the task renders "
            f"{task.share.eye!r} ({task.share.eye_index})"
        )
    x, y, w, h = share.viewport
    width, height = eyes[share.eye_index].size
    if min(x, y, w, h) < 0 or x + w > width or y + h > height:
        raise ValueError(f"{where}: viewport {share.viewport} is not inside the {width}x{height} eye image")
    start, end = share.db_range
    if not 0.0 <= start <= end <= 1.0:
        raise ValueError(f"{where}: range {share.db_range} is not inside [0, 1]")
    if (share.pixel_stride, share.pixel_offset, share.jitter) != (
        task.share.pixel_stride,
        task.share.pixel_offset,
        task.share.jitter,
    ):
        # they are the compound's structure, not a balancer's to move
        raise ValueError(
            f"{where}: pixel stride {share.pixel_stride}, offset {share.pixel_offset} and jitter "
            f"{share.jitter} differ from the plan's {task.share.pixel_stride}, "
            f"{task.share.pixel_offset} and {task.share.jitter}"
        )


def _owners(x: int, y: int, tasks, shares) -> list[int]:
    """The tasks of ``tasks`` whose pixel lattice holds eye pixel ``(x, y)``."""
    return [
        t
        for t in tasks
        if all((v - shares[t].pixel_offset[k]) % shares[t].pixel_stride[k] == 0 for k, v in enumerate((x, y)))
    ]


def check_pixel_owners(regions, shares, groups) -> None:
    """``ValueError`` unless over every pixel of every region some task's lattice holds it and, per
    sample group, the DB ranges of the tasks holding it partition [0, 1).

    A lattice repeats with its stride, so each region is checked over one period of its tasks'
    strides (one pixel where nothing is strided).
    """
    for region in regions:
        x0, y0, w, h = region.rect
        period_x = math.lcm(*(shares[t].pixel_stride[0] for t in region.tasks))
        period_y = math.lcm(*(shares[t].pixel_stride[1] for t in region.tasks))
        where = f"{region.rect} of eye image {region.eye_index}"
        for y in range(y0, y0 + min(h, period_y)):
            for x in range(x0, x0 + min(w, period_x)):
                owners = _owners(x, y, region.tasks, shares)
                if not owners:
                    raise ValueError(f"pixel ({x}, {y}) of region {where} lies on no task's pixel lattice")
                for group in sorted({groups[t] for t in owners}):
                    ranges = sorted(shares[t].db_range for t in owners if groups[t] == group)
                    edge = 0.0
                    for start, end in ranges:
                        if start != edge:
                            raise ValueError(f"the ranges over {where} do not partition [0, 1): {ranges}")
                        edge = end
                    if edge != 1.0:
                        raise ValueError(f"the ranges over {where} end at {edge}, not 1")


def depth_tasks(regions, shares, groups) -> set[int]:
    """The tasks whose depth compositing needs: those sharing a pixel with another task of their sample group."""
    need: set[int] = set()
    for region in regions:
        for i, a in enumerate(region.tasks):
            for b in region.tasks[i + 1 :]:
                if groups[a] == groups[b] and lattices_meet(shares[a], shares[b]):
                    need |= {a, b}
    return need


def output_size(config: PlanConfig, size: tuple[int, int] | None = None) -> tuple[int, int]:
    """The output size a plan of ``config`` gets: ``size``, else the config's own, else ``DEFAULT_SIZE``."""
    width, height = size or config.size or DEFAULT_SIZE
    return int(width), int(height)


def _root_mode(config: PlanConfig) -> Mode | None:
    root = config.compound
    return MODES[root.mode] if isinstance(root, CompoundSpec) else None


def scaled_size(config: PlanConfig, size: tuple[int, int] | None, scale: float) -> tuple[int, int]:
    """The size the workers render at for ``resolution_scale = scale``: ``round(scale * size)`` per axis.

    Rounded half up (not to even, so 0.5 * 5 gives 3), never below 1 pixel (nor below the width
    the root mode needs, such as a pixel per eye side by side) and never above the output size.
    """
    try:
        scale = knobs.BY_NAME["resolution_scale"].check(scale)  # the registry holds the one range check
    except ValueError as exc:
        raise ConfigError(f"{config.source}: engine.resolution_scale: {exc}") from None
    width, height = output_size(config, size)
    mode = _root_mode(config)
    needed = mode.min_width(config.eye_layout)[0] if mode is not None else 1
    min_width = needed if width >= needed else 1
    w = min(width, max(min_width, int(math.floor(scale * width + 0.5))))
    h = min(height, max(1, int(math.floor(scale * height + 0.5))))
    return w, h


def upscale_pairs(low: Plan, full: Plan) -> list[tuple[tuple[int, int, int, int], tuple[int, int, int, int]]]:
    """``(source rect, destination rect)`` per eye: where each eye image of ``low`` lies in its
    output and where the same eye lies in ``full``'s (``(x, y, w, h)``, output pixels).

    Eyes are resampled one by one so that filtering never mixes the two halves of a side-by-side
    frame; anaglyph eyes share one rectangle (the pair repeats, and the caller keeps one: the
    channel-wise filter of the merged image equals the merge of the filtered eyes).
    """
    if [e.eye for e in low.eyes] != [e.eye for e in full.eyes]:
        raise ValueError("plans of different eye layouts")
    return [((*a.offset, *a.size), (*b.offset, *b.size)) for a, b in zip(low.eyes, full.eyes)]


def rescale_shares(shares, old: Plan, new: Plan) -> tuple[Share, ...]:
    """``shares`` (in ``old``'s eye-image pixels) carried to ``new``, the same compound at another size.

    Every viewport edge ``e`` of an eye ``W`` pixels wide goes to ``round(e * W' / W)`` (half up,
    as ``scaled_size`` rounds; exact integer arithmetic). One monotone map per eye and axis sends
    0 to 0 and ``W`` to ``W'``, and edges two tiles share to one edge, so shares that tiled an eye
    still tile it; a tile may become empty, never overlap. DB ranges are fractions and stay.
    """
    if [e.eye for e in old.eyes] != [e.eye for e in new.eyes]:
        raise ValueError("plans of different eye layouts")

    def edge(e: int, old_n: int, new_n: int) -> int:
        return (2 * e * new_n + old_n) // (2 * old_n)

    out = []
    for share in shares:
        (ow, oh), (nw, nh) = old.eyes[share.eye_index].size, new.eyes[share.eye_index].size
        x, y, w, h = share.viewport
        x0, x1 = edge(x, ow, nw), edge(x + w, ow, nw)
        y0, y1 = edge(y, oh, nh), edge(y + h, oh, nh)
        out.append(dataclasses.replace(share, viewport=(x0, y0, x1 - x0, y1 - y0)))
    return tuple(out)


def compile_plan(config: PlanConfig, size: tuple[int, int] | None = None) -> Plan:
    """Compile ``config`` for an output of ``size`` (default: the config's own size, else ``DEFAULT_SIZE``)."""
    width, height = output_size(config, size)
    if width < 1 or height < 1:
        raise ConfigError(f"{config.source}: output size must be at least 1x1, got {width}x{height}")
    root = config.compound
    mode = _root_mode(config)
    eyes = None
    if mode is not None:
        needed, why = mode.min_width(config.eye_layout)
        if width < needed:
            raise ConfigError(f"{config.source}: {why}")
        eyes = mode.eye_images(config.eye_layout, width, height)
    eyes = eyes or (EyeImage("mono", (width, height), (0, 0), FULL_MASK),)

    found: list[tuple[Share, int | None, Lineage, int]] = []
    # at the config's own size a kernel that cannot fit is a mistake; scaled plans (resolution_scale,
    # DFR) and other sizes leave the children it misses empty
    strict = (width, height) == output_size(config)
    _walk(
        config,
        root,
        Share(eyes[0].eye, 0, (0, 0, *eyes[0].size)),
        eyes,
        "compound",
        (),
        found,
        itertools.count(),
        -1,
        itertools.count(),
        strict,
    )
    shares = tuple(share for share, _, _, _ in found)
    lineages = tuple(lineage for _, _, lineage, _ in found)
    groups = tuple(group for _, _, _, group in found)
    try:
        regions = cut_regions(eyes, shares, lineages)
        check_pixel_owners(regions, shares, groups)
    except ValueError as exc:
        raise ConfigError(f"{config.source}: {exc}") from None
    shared = depth_tasks(regions, shares, groups)
    tasks = tuple(
        Task(index=i, share=share, needs_depth=i in shared, device=device,
             demo_color=DEMO_PALETTE[i % len(DEMO_PALETTE)], lineage=lineage, group=group)
        for i, (share, device, lineage, group) in enumerate(found)
    )  # fmt: skip
    summary = "single" if len(tasks) == 1 else _summary(root)
    return Plan(config.name, (width, height), tasks, eyes, regions, summary)


def _summary(node: CompoundSpec | TaskSpec) -> str:
    if isinstance(node, TaskSpec):
        return "single"
    inner = {_summary(c) for c in node.children} - {"single"}
    return node.mode + ("/" + "+".join(sorted(inner)) if inner else "")


def _walk(
    config: PlanConfig,
    node,
    share: Share,
    eyes,
    path: str,
    lineage: Lineage,
    out: list,
    numbers,
    group: int,
    group_numbers,
    strict: bool,
) -> None:
    """Depth-first: each mode hands its children their shares of its own."""
    if isinstance(node, TaskSpec):
        out.append((share, node.device, lineage, group))
        return
    mode = MODES[node.mode]
    if mode.root_only and lineage:
        raise ConfigError(f"{config.source}: {path}: an '{mode.name}' compound is allowed only at the root")
    averaging = mode.op is CompositeOp.AVERAGE
    if averaging:
        # depth compositing cannot combine averaged colours, and averaging twice would round twice
        above = {op for _, op in lineage} & {CompositeOp.DEPTH_MIN, CompositeOp.AVERAGE}
        if above:
            outer = "a 'db'" if CompositeOp.DEPTH_MIN in above else "another averaging"
            raise ConfigError(
                f"{config.source}: {path}: an averaging '{mode.name}' compound cannot lie inside "
                f"{outer} compound (put the db inside it, or give the outer one more children)"
            )
    check_fits = getattr(mode, "check_fits", None)
    why = check_fits(node, share) if strict and check_fits is not None and not share.is_empty else None
    if why is not None:
        width, height = output_size(config)
        raise ConfigError(f"{config.source}: {path}.children: at {width}x{height}, {why}")
    below = lineage + ((next(numbers), mode.op),)
    for i, (child, part) in enumerate(zip(node.children, mode.divide(node, share, eyes))):
        _walk(
            config,
            child,
            part,
            eyes,
            f"{path}.children[{i}]",
            below,
            out,
            numbers,
            next(group_numbers) if averaging else group,
            group_numbers,
            strict,
        )
