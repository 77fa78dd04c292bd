"""Compile a compound tree (a ``Config``) into a flat frame plan for a given output size.

The plan is data the engine and the compositor run without knowing which modes made it:

* ``tasks``: one per worker — which eye, which pixel viewport of that eye's image, which DB range,
  whether its depth is needed, and on which EGL device;
* ``eyes``: the eye images (``mono``, or ``left``/``right``) and where each lands in the output
  (side by side, or the same place through disjoint channel masks for anaglyph);
* ``regions``: the eye images cut into rectangles, each listing the tasks that cover it in worker
  order. One task → its pixels are copied (2D tiles); several → they are depth-composited (DB).

Because 2D children tile their parent and DB children partition its range, the tasks over any
pixel always hold ranges that partition [0, 1): every leaf is drawn exactly once per pixel.

With ``resolution_scale`` below 1 the engine compiles the plan at :func:`scaled_size` and upscales
each eye image of it onto the same eye of the full-size plan (:func:`upscale_pairs`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from parrender.config import CompoundSpec, Config, ConfigError, TaskSpec

FULL_MASK = 0xFFFFFFFF
# RGBA8 pixels are uint32 little-endian: R is the low byte.
ANAGLYPH_MASKS = {"left": 0xFF0000FF, "right": 0x00FFFF00}  # left gives red (and alpha), right green and blue

DEMO_PALETTE = (
    (0.90, 0.30, 0.25), (0.25, 0.60, 0.90), (0.35, 0.80, 0.35), (0.95, 0.75, 0.20),
    (0.70, 0.40, 0.85), (0.20, 0.80, 0.80), (0.95, 0.50, 0.70), (0.60, 0.60, 0.60),
)  # fmt: skip


@dataclass(frozen=True)
class Task:
    """What one worker renders every frame."""

    index: int
    eye: str  # "mono", "left" or "right"
    eye_index: int
    viewport: tuple[int, int, int, int]  # x, y (from the top), w, h in pixels of the eye image
    db_range: tuple[float, float]
    needs_depth: bool
    device: int | None
    demo_color: tuple[float, float, float]

    @property
    def is_empty(self) -> bool:
        """A task whose viewport has no pixels (more tiles than pixels)."""
        return self.viewport[2] == 0 or self.viewport[3] == 0


@dataclass(frozen=True)
class EyeImage:
    """One eye's image and its place in the output."""

    eye: str
    size: tuple[int, int]
    offset: tuple[int, int]
    mask: int


@dataclass(frozen=True)
class Region:
    """A rectangle of one eye image and the tasks (in worker order) that cover it."""

    eye_index: int
    rect: tuple[int, int, int, int]
    tasks: tuple[int, ...]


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

    def region_arrays(self, kind: str = "all") -> dict[str, np.ndarray]:
        """The regions as the flat arrays the compositing kernel takes.

        ``kind`` selects ``"all"`` regions, only ``"depth"`` ones (several tasks, depth-composited)
        or only ``"copy"`` ones (one task, assembled by copying), so the two can be timed apart.
        """
        if kind not in ("all", "depth", "copy"):
            raise ValueError(f"kind must be 'all', 'depth' or 'copy', got {kind!r}")
        regions = [
            r for r in self.regions
            if kind == "all" or (kind == "depth") == (len(r.tasks) > 1)
        ]  # fmt: skip
        rects = np.array([r.rect for r in regions], dtype=np.int64).reshape(-1, 4)
        offsets = np.array([self.eyes[r.eye_index].offset for r in regions], dtype=np.int64).reshape(-1, 2)
        masks = np.array([self.eyes[r.eye_index].mask for r in regions], dtype=np.uint32)
        ptr = np.zeros(len(regions) + 1, dtype=np.int64)
        ptr[1:] = np.cumsum([len(r.tasks) for r in regions])
        tasks = np.array([t for r in regions for t in r.tasks], dtype=np.int64)
        slots = -np.ones(len(self.tasks), dtype=np.int64)
        for slot, task in enumerate(self.depth_tasks):
            slots[task] = slot
        return {
            "region_rects": rects, "region_offsets": offsets, "region_masks": masks,
            "region_task_ptr": ptr, "region_tasks": tasks, "task_depth_slot": slots,
        }  # fmt: skip


def even_grid(count: int, width: int, height: int) -> tuple[int, int]:
    """(columns, rows) with columns * rows == count whose tiles are closest to square."""
    best = (count, 1)
    best_score = math.inf
    for rows in range(1, count + 1):
        if count % rows:
            continue
        cols = count // rows
        tile_aspect = (width / cols) / max(height / rows, 1e-9)
        score = abs(math.log(max(tile_aspect, 1e-9)))
        if score < best_score - 1e-12:
            best, best_score = (cols, rows), score
    return best


def _edges(origin: int, length: int, fractions: list[float]) -> list[int]:
    # Shared fractional edges round to the same pixel, so neighbouring tiles never gap or overlap.
    return [origin + int(math.floor(f * length + 0.5)) for f in fractions]


VIEWPORT_EDGE_TOLERANCE = 1e-9
"""Explicit viewport edges closer than this (fractions) are one edge: the config check accepts
tilings off by that much, and unsnapped they could round to different pixels (a gap or overlap)."""


def _snap_ranges(ranges: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Explicit DB child ranges made an exact partition of [0, 1): each starts where the previous ends.

    The config check accepts ranges that gap or overlap by up to 1e-12; a leaf starting inside such
    a gap would be drawn by nobody (and one in an overlap twice).
    """
    order = sorted(range(len(ranges)), key=lambda i: ranges[i])
    snapped = list(ranges)
    edge = 0.0
    for k, i in enumerate(order):
        end = 1.0 if k == len(order) - 1 else ranges[i][1]
        snapped[i] = (edge, end)
        edge = end
    return snapped


def _snap_fractions(values: list[float], tolerance: float = VIEWPORT_EDGE_TOLERANCE) -> dict[float, float]:
    """Map each value to one representative of its cluster (values within ``tolerance`` of a
    neighbour); clusters touching 0 or 1 snap to exactly 0.0 or 1.0."""
    mapping: dict[float, float] = {}
    cluster: list[float] = []
    for v in sorted(set(values) | {0.0, 1.0}):
        if cluster and v - cluster[-1] > tolerance:
            _close_cluster(cluster, mapping)
            cluster = []
        cluster.append(v)
    _close_cluster(cluster, mapping)
    return mapping


def _close_cluster(cluster: list[float], mapping: dict[float, float]) -> None:
    rep = 0.0 if 0.0 in cluster else 1.0 if 1.0 in cluster else cluster[0]
    for v in cluster:
        mapping[v] = rep


DEFAULT_SIZE = (1280, 720)


def output_size(config: Config, size: tuple[int, int] | None = None) -> tuple[int, int]:
    """The output size a plan of ``config`` gets: ``size``, else the config's own, else 1280x720."""
    width, height = size or config.size or DEFAULT_SIZE
    return int(width), int(height)


def scaled_size(config: Config, size: tuple[int, int] | None, scale: float) -> tuple[int, int]:
    """The size the workers render at for ``resolution_scale = scale``: ``round(scale * size)`` per axis.

    Rounded half up (not to even, so 0.5 * 5 gives 3), never below 1 pixel (2 pixels wide for
    side-by-side stereo, which needs a pixel per eye) and never above the output size.
    """
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0.0 < scale <= 1.0:
        raise ConfigError(f"{config.source}: engine.resolution_scale: must be in (0, 1], got {scale!r}")
    width, height = output_size(config, size)
    min_width = 2 if _side_by_side(config) and width >= 2 else 1
    w = min(width, max(min_width, int(math.floor(scale * width + 0.5))))
    h = min(height, max(1, int(math.floor(scale * height + 0.5))))
    return w, h


def _side_by_side(config: Config) -> bool:
    root = config.compound
    return isinstance(root, CompoundSpec) and root.mode == "eye" and config.eye_layout == "side-by-side"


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


def compile_plan(config: Config, size: tuple[int, int] | None = None) -> Plan:
    """Compile ``config`` for an output of ``size`` (default: the config's own size, else 1280x720)."""
    width, height = output_size(config, size)
    if width < 1 or height < 1:
        raise ConfigError(f"{config.source}: output size must be at least 1x1, got {width}x{height}")
    root = config.compound
    if isinstance(root, CompoundSpec) and root.mode == "eye":
        if config.eye_layout == "side-by-side":
            if width < 2:
                raise ConfigError(f"{config.source}: side-by-side stereo needs an output at least 2 pixels wide")
            half = width // 2
            eyes = (
                EyeImage("left", (half, height), (0, 0), FULL_MASK),
                EyeImage("right", (width - half, height), (half, 0), FULL_MASK),
            )
        else:
            eyes = tuple(EyeImage(e, (width, height), (0, 0), ANAGLYPH_MASKS[e]) for e in ("left", "right"))
        eye_roots = [(child, eyes[0 if child.eye == "left" else 1]) for child in root.children]
    else:
        eyes = (EyeImage("mono", (width, height), (0, 0), FULL_MASK),)
        eye_roots = [(root, eyes[0])]

    raw_tasks: list[dict] = []
    for node, eye in eye_roots:
        eye_index = eyes.index(eye)
        _walk(config, node, (0, 0, eye.size[0], eye.size[1]), (0.0, 1.0), eye.eye, eye_index, raw_tasks, "compound")

    regions: list[Region] = []
    for eye_index, eye in enumerate(eyes):
        members = [i for i, t in enumerate(raw_tasks) if t["eye_index"] == eye_index]
        regions.extend(_regions(eye_index, eye.size, members, raw_tasks))
    shared = {t for r in regions if len(r.tasks) > 1 for t in r.tasks}
    tasks = tuple(
        Task(
            index=i, eye=t["eye"], eye_index=t["eye_index"], viewport=t["viewport"], db_range=t["range"],
            needs_depth=i in shared, device=t["device"], demo_color=DEMO_PALETTE[i % len(DEMO_PALETTE)],
        )
        for i, t in enumerate(raw_tasks)
    )  # fmt: skip
    mode = "single" if len(tasks) == 1 else _summary(root)
    return Plan(config.name, (width, height), tasks, eyes, tuple(regions), mode)


def _summary(node: CompoundSpec | TaskSpec) -> str:
    if isinstance(node, TaskSpec):
        return "single"
    inner = {_summary(c) for c in node.children} - {"single"}
    return node.mode + ("/" + "+".join(sorted(inner)) if inner else "")


def _walk(config, node, rect, db_range, eye, eye_index, out, path) -> None:
    """Depth-first: hand each child its share of the rectangle or of the range."""
    if isinstance(node, TaskSpec):
        out.append({"eye": eye, "eye_index": eye_index, "viewport": rect, "range": db_range, "device": node.device})
        return
    if node.mode == "eye":
        raise ConfigError(f"{config.source}: {path}: an 'eye' compound is allowed only at the root")
    children = node.children
    x, y, w, h = rect
    if node.mode == "db":
        start, end = db_range
        if all(c.range is not None for c in children):
            fractions = _snap_ranges([c.range for c in children])
        else:
            n = len(children)
            fractions = [(i / n, (i + 1) / n) for i in range(n)]
        for i, (child, (a, b)) in enumerate(zip(children, fractions)):
            # The last child ends exactly at the parent's end, so ranges partition it with no float gap.
            lo = start + (end - start) * a if a > 0.0 else start
            hi = end if b >= 1.0 else start + (end - start) * b
            _walk(config, child, rect, (lo, hi), eye, eye_index, out, f"{path}.children[{i}]")
        return
    # 2d
    if all(c.viewport is not None for c in children):
        fracs = [c.viewport for c in children]
    else:
        cols, rows = node.grid or even_grid(len(children), w, h)
        fracs = [((i % cols) / cols, (i // cols) / rows, 1.0 / cols, 1.0 / rows) for i in range(len(children))]
    # each tile edge as a (start, end) fraction pair per axis, near-equal edges snapped to one value
    x_edges = [(fx, min(fx + fw, 1.0)) for fx, _, fw, _ in fracs]
    y_edges = [(fy, min(fy + fh, 1.0)) for _, fy, _, fh in fracs]
    snap_x = _snap_fractions([v for pair in x_edges for v in pair])
    snap_y = _snap_fractions([v for pair in y_edges for v in pair])
    for i, child in enumerate(children):
        x0, x1 = _edges(x, w, [snap_x[v] for v in x_edges[i]])
        y0, y1 = _edges(y, h, [snap_y[v] for v in y_edges[i]])
        _walk(config, child, (x0, y0, x1 - x0, y1 - y0), db_range, eye, eye_index, out, f"{path}.children[{i}]")


def _regions(eye_index: int, size: tuple[int, int], members: list[int], raw_tasks: list[dict]) -> list[Region]:
    """Cut the eye image along every task edge; each cell lists the tasks covering it."""
    live = [i for i in members if raw_tasks[i]["viewport"][2] > 0 and raw_tasks[i]["viewport"][3] > 0]
    xs = sorted({0, size[0]} | {raw_tasks[i]["viewport"][0] for i in live} | {raw_tasks[i]["viewport"][0] + raw_tasks[i]["viewport"][2] for i in live})
    ys = sorted({0, size[1]} | {raw_tasks[i]["viewport"][1] for i in live} | {raw_tasks[i]["viewport"][1] + raw_tasks[i]["viewport"][3] for i in live})
    regions = []
    for y0, y1 in zip(ys, ys[1:]):
        for x0, x1 in zip(xs, xs[1:]):
            covering = tuple(
                i for i in live
                if raw_tasks[i]["viewport"][0] <= x0 and x1 <= raw_tasks[i]["viewport"][0] + raw_tasks[i]["viewport"][2]
                and raw_tasks[i]["viewport"][1] <= y0 and y1 <= raw_tasks[i]["viewport"][1] + raw_tasks[i]["viewport"][3]
            )  # fmt: skip
            if not covering:
                raise ConfigError(f"pixels {x0}..{x1} x {y0}..{y1} of eye image {eye_index} are covered by no task")
            regions.append(Region(eye_index, (x0, y0, x1 - x0, y1 - y0), covering))
    return regions
