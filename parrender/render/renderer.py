"""The rendering core: what one worker does for one task (cull, draw, read back).

All GL state lives here. Decisions:

* **Rows come out top-down.** The renderer multiplies every projection by ``diag(1, -1, 1, 1)``,
  so GL's bottom-up memory order *is* the image's top-down order: ``read_into`` copies straight
  into the caller's buffer, and an ROI's ``y`` (from the top) is also GL's ``y``. The flip
  mirrors the winding, so the front face is declared clockwise.
* **Back faces are drawn by default** (``backface_cull=False``) with two-sided lighting: scans
  are open surfaces, and culling back faces shows holes and the wrong side through them. eqPly
  culled back faces (sparser DB images); set ``backface_cull=True`` for that.
* **Phong is the default shading**: the accurate reference (eqPly's default was Gouraud).
* **Depth is DEPTH32F by default**; read back as float32 in [0, 1] (1 = background). With the
  same near/far (``frame_matrices`` fits them to the whole model) every worker writes the same
  depth for the same surface, so z-compositing is exact.
* **Draw mode**: 'indirect' issues one ``glMultiDrawElementsIndirect`` for all visible leaves
  (20-byte commands: count, instanceCount, firstIndex, baseVertex, baseInstance); 'base_vertex'
  issues one single-command indirect draw per leaf (the equivalent of one
  ``glDrawElementsBaseVertex`` per leaf, which moderngl does not expose). See
  ``scripts/bench_draw.py`` for the measured difference. Every command's ``baseInstance`` is its
  leaf's index in the upload, so per-leaf data can be fetched as an instanced attribute (GL 4.2
  core; no ``gl_DrawID``, which a per-leaf draw would reset to 0): unorm16's boxes, and under
  ``color_mode = 'levels'`` each item's colour.
* **Leaves are drawn front to back** (nearest bounding-sphere point first): the depth test then
  rejects most hidden fragments before shading. The order is a function of the view alone, so
  every tile draws its leaves in the full frame's order and 2D stays bit-exact. DB compositing
  keeps the lower range where two workers' depths are exactly equal, while one context keeps the
  leaf drawn first: the two can differ only where two different leaves hold coincident triangles
  that shade differently (exact duplicates shade alike). ``draw_order='tree'`` restores leaf order
  for data that has them.
* **Speed-vs-accuracy knobs, full precision by default**: ``position_format='unorm16'`` stores
  positions as 16-bit offsets in each leaf's box (decoded in the vertex shader from the leaf's
  ``lo``/``step``, an instanced attribute), ``normal_format='oct16'|'oct8'`` as octahedral snorm
  pairs (see ``quantize``); ``min_leaf_pixels`` drops leaves whose bounding sphere projects
  smaller than that many pixels (``culling.SmallFeatureTest``, judged on the full frame so every
  DB part and tile agrees); ``lod_error`` draws, per branch of the tree, the coarsest node of the
  detail hierarchy whose error projects to at most that many pixels (``culling.LodCut``, also
  judged on the full frame; the coarse nodes a renderer holds are uploaded after its leaves, as
  draw items ``leaf_count + node``, see ``mesh.lod.draw_geometry``). Vertex bytes: float32/float32
  24, unorm16/oct16 12, unorm16/oct8 8 (the oct8 normal lives in the position record's padding),
  plus 4 for colors (only when drawn with). Flat shading takes face normals from the positions' screen derivatives, so no normals
  are uploaded for it.
"""

from __future__ import annotations

import itertools
import time
import weakref
from dataclasses import dataclass, field
from functools import cache
from importlib import resources

import numpy as np

from parrender import knobs
from parrender.mesh.lod import draw_geometry, draw_geometry_sizes
from parrender.mesh.tree import node_depths

from .camera import FrameMatrices
from .context import make_current, raw_gl
from .culling import CullResult, LodCut, SmallFeatureTest, cull_arrays, item_nodes, screen_roi_arrays
from .levels import level_colors, level_counts
from .quantize import (
    OCT_MAX,
    encode_octahedral,
    leaf_boxes,
    normal_bytes,
    position_bytes,
    quantize_positions,
    vertex_bytes,
)

_GL_RENDERBUFFER = 0x8D41
_GL_DEPTH_COMPONENT32F = 0x8CAC
_GL_RENDERBUFFER_INTERNAL_FORMAT = 0x8D44
_Y_FLIP = np.diag([1.0, -1.0, 1.0, 1.0])

COLOR_MODES = ("model", "white", "demo", "levels")


def _color3(value, name: str) -> tuple[float, ...]:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape not in ((3,), (4,)) or not np.all((arr >= 0.0) & (arr <= 1.0)):
        raise ValueError(f"{name} must be 3 or 4 floats in [0, 1], got {value!r}")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class RenderSettings:
    """How to draw (see the module docstring for the defaults' reasons).

    ``color_mode``: 'model' uses the vertex colors (white when the model has none), 'white'
    ignores them, 'demo' paints everything in ``demo_color`` (or the colour a task passes to
    ``Renderer.render``), eqPly's way of showing which channel drew what; 'levels' paints every
    draw item in the colour of its tree depth (``render.levels``), which shows the detail cut.
    ``background`` is RGBA in [0, 1]. ``finish`` makes ``render`` wait for the GPU so the 'draw'
    timing is real.
    ``frustum_cull=False`` draws every leaf of the DB range (reference and benchmarks).
    ``position_format`` ('float32' | 'unorm16'), ``normal_format`` ('float32' | 'oct16' | 'oct8')
    and ``min_leaf_pixels`` (>= 0; 0 keeps every leaf) trade accuracy for memory and speed.
    ``readback``: 'direct' reads pixels straight into the caller's buffer; 'pbo' queues colour and
    depth reads into two pixel-buffer objects and copies out of them once both are queued (the
    asynchronous DMA path of GPU drivers; an extra copy on a software rasterizer).
    ``draw_order``: 'front-to-back' draws the visible leaves nearest first, so the depth test
    rejects hidden fragments before they are shaded; 'tree' draws them in leaf order, which is
    also the order in which DB compositing breaks exact depth ties (the module docstring says
    when that matters). ``cull_closed`` skips the faces of a closed model that cannot be seen
    (``Renderer.skipped_faces``); the image stays the two-sided one. ``leaf_upload`` and
    ``leaf_budget_mb`` say which leaves an engine worker holds (``parallel.worker``): 'all' the
    whole tree, 'range' its DB range's, grown on demand; the budget caps the GPU bytes of what it
    holds (over it, only the range's own leaves; 0: an eighth of the memory available at start).
    ``draw_batches`` splits the visible leaves' draw into that many draws (in the same order) with a
    ``glFlush`` after each but the last: llvmpipe then rasterizes one batch's binned scene while the
    calling thread bins the next; the pixels are the one draw's, bit for bit.
    """

    shading: str = "phong"
    depth_format: str = "depth32f"
    backface_cull: bool = False
    draw_mode: str = "indirect"
    color_mode: str = "model"
    demo_color: tuple[float, float, float] = (1.0, 0.6, 0.2)
    background: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    finish: bool = True
    frustum_cull: bool = True
    position_format: str = "float32"
    normal_format: str = "float32"
    min_leaf_pixels: float = 0.0
    readback: str = "direct"
    draw_order: str = "front-to-back"
    cull_closed: bool = True
    aa: int = 1  # samples per displayed frame: the frame loops accumulate them (render.accumulate)
    leaf_upload: str = "all"
    leaf_budget_mb: float = 0.0
    draw_batches: int = 1
    lod_error: float = 0.0  # the detail cut's pixels (render.culling.LodCut); 0 draws every leaf

    def __post_init__(self) -> None:
        knobs.check_fields(self, knobs.RENDER_KNOBS)
        if self.color_mode not in COLOR_MODES:
            raise ValueError(f"color_mode must be one of {COLOR_MODES}, got {self.color_mode!r}")
        demo = _color3(self.demo_color, "demo_color")
        if len(demo) != 3:
            raise ValueError(f"demo_color must be 3 floats, got {self.demo_color!r}")
        object.__setattr__(self, "demo_color", demo)
        bg = _color3(self.background, "background")
        object.__setattr__(self, "background", bg if len(bg) == 4 else bg + (1.0,))


@dataclass(frozen=True, eq=False)
class DrawResult:
    """What one ``render`` call drew: leaves, triangles, the screen ROI (x, y, w, h; y from the top;
    (0, 0, 0, 0) when nothing was drawn) and timings in seconds ('cull', 'clear', 'draw').
    ``small_leaves_dropped`` / ``small_triangles_dropped``: visible leaves (and their triangles)
    that ``min_leaf_pixels`` kept from being drawn. ``level_nodes`` / ``level_triangles``: per tree
    depth (0 = the root), the items drawn and their triangles (``render.levels.level_counts``)."""

    leaf_count: int
    triangle_count: int
    roi: tuple[int, int, int, int]
    timings: dict = field(default_factory=dict)
    cull: CullResult | None = None
    size: tuple[int, int] = (0, 0)
    small_leaves_dropped: int = 0
    small_triangles_dropped: int = 0
    level_nodes: tuple[int, ...] = ()
    level_triangles: tuple[int, ...] = ()


@cache
def _shader_source(name: str) -> str:
    text = resources.files("parrender.render").joinpath("shaders", name).read_text()
    out = []
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("#include"):
            out.append(_shader_source(stripped.split('"')[1]))
        else:
            out.append(line)
    return "\n".join(out)


def _program_sources(
    shading: str,
    position_format: str = "float32",
    normal_format: str = "float32",
    vertex_color: bool = False,
    item_color: bool = False,
) -> dict[str, str]:
    header = f"#version 430 core\n#define SHADING_{shading.upper()} 1\n"
    if position_format == "unorm16":
        header += "#define POSITION_UNORM16 1\n"
    if normal_format in OCT_MAX:
        header += f"#define NORMAL_OCT 1\n#define NORMAL_OCT_MAX {OCT_MAX[normal_format]:.1f}\n"
    if vertex_color:
        header += "#define VERTEX_COLOR 1\n"
    if item_color:
        header += "#define ITEM_COLOR 1\n"
    src = {
        "vertex_shader": header + _shader_source("mesh.vert.glsl"),
        "fragment_shader": header + _shader_source("mesh.frag.glsl"),
    }
    return src


_PROGRAMS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _program(
    ctx,
    shading: str,
    position_format: str = "float32",
    normal_format: str = "float32",
    vertex_color: bool = False,
    item_color: bool = False,
):
    # programs are per context and immutable: share them between the renderers of one context
    programs = _PROGRAMS.setdefault(ctx, {})
    key = (shading, position_format, normal_format, vertex_color, item_color)
    if key not in programs:
        programs[key] = ctx.program(**_program_sources(*key))
    return programs[key]


def _mat4_bytes(m: np.ndarray) -> bytes:
    return np.ascontiguousarray(np.asarray(m, dtype=np.float64).T, dtype=np.float32).tobytes()


def upload_bytes(tree, settings: RenderSettings, first: int, end: int) -> int:
    """GPU bytes of the leaves ``first .. end`` of ``tree`` under ``settings`` (the ``gpu_bytes`` of a
    ``Renderer`` holding them): its vertices, uint16 indices, and under unorm16 positions the
    24-byte box of each leaf."""
    per_vertex = vertex_bytes(
        settings.position_format,
        settings.normal_format,
        tree.colors is not None and settings.color_mode == "model",
        settings.shading != "flat",
    )
    geo = draw_geometry_sizes(tree, first, end, settings.lod_error > 0.0)
    boxes = 24 * max(geo[2], 1) if settings.position_format == "unorm16" else 0
    boxes += 12 * max(geo[2], 1) if settings.color_mode == "levels" else 0  # the per-item colours
    if geo[2] == 0:  # GL buffers must not be empty: one vertex, one box and a 4-byte index buffer
        return per_vertex + 4 + boxes
    return per_vertex * geo[0] + 2 * geo[1] + boxes


class Renderer:
    """Draws the leaves ``leaf_range = (first_leaf, end_leaf)`` of a kd-tree into its own framebuffer.

    The constructor uploads, once, only that range's contiguous slices of positions, normals,
    colors (when the tree has them) and uint16 indices: a DB worker never touches the other
    leaves' memory. ``render`` culls, clears and draws; ``read_into`` copies color/depth into
    caller-supplied buffers. One Renderer per (context, tree share); not thread-safe.
    After upload: ``bytes_per_vertex`` (in the chosen formats), ``vertex_buffer_bytes`` (vertex
    attributes plus unorm16's per-leaf boxes) and ``gpu_bytes`` (that plus the index buffer).
    """

    def __init__(self, ctx, tree, settings: RenderSettings | None = None, leaf_range=None):
        self.ctx = ctx
        self.tree = tree
        self.settings = settings if settings is not None else RenderSettings()
        first, end = (0, tree.leaf_count) if leaf_range is None else (int(leaf_range[0]), int(leaf_range[1]))
        if not 0 <= first <= end <= tree.leaf_count:
            raise ValueError(f"leaf_range {leaf_range} outside [0, {tree.leaf_count}]")
        self.leaf_range = (first, end)
        # the detail cut needs the hierarchy's nodes uploaded too: only when it is on and the tree has one
        self.uses_lod = self.settings.lod_error > 0.0 and tree.has_lod
        make_current(ctx)
        # a shader variant carries only what this model and these settings draw with
        self.uses_vertex_colors = tree.colors is not None and self.settings.color_mode == "model"
        self._program = _program(
            ctx,
            self.settings.shading,
            self.settings.position_format,
            self.settings.normal_format,
            self.uses_vertex_colors,
            self.settings.color_mode == "levels",
        )
        self._upload(first, end)
        self._indirect = None
        self._pbos = [None, None]  # colour, depth: pixel-buffer objects of the 'pbo' readback
        self._fbo = None
        self._color_rb = None
        self._depth_rb = None
        self._size = (0, 0)  # the last task's size (a tile's, for a tile)
        self._fb_size = (0, 0)
        self._origin = (0, 0)  # the last task's origin in the framebuffer
        self.last_timings: dict = {}

    # ------------------------------------------------------------------ upload

    def bytes_for(self, first: int, end: int) -> int:
        """GPU bytes the leaves ``first .. end`` would take in this renderer's formats (``gpu_bytes``
        of a renderer holding them), to decide an upload before making it."""
        return upload_bytes(self.tree, self.settings, first, end)

    def _upload(self, first: int, end: int) -> None:
        tree, ctx = self.tree, self.ctx
        geo = draw_geometry(tree, first, end, self.uses_lod)
        v0, v1, i0, i1 = 0, geo.positions.shape[0], 0, geo.indices.shape[0]
        self.uploaded_vertices = v1 - v0
        self.uploaded_triangles = (i1 - i0) // 3
        nv = max(self.uploaded_vertices, 1)  # GL buffers must not be empty
        settings, prog = self.settings, self._program
        pos_fmt, nrm_fmt = settings.position_format, settings.normal_format
        has_colors = self.uses_vertex_colors  # colours nothing draws with are not uploaded
        # flat shading lights the face normal made from positions: vertex normals would be dead weight
        with_normals = settings.shading != "flat"
        normal_in_record = with_normals and pos_fmt == "unorm16" and nrm_fmt == "oct8"
        # one buffer, attribute blocks back to back: each block is written from the tree's slice
        # (no interleaving copy beyond the encoding), and the slices are all a worker ever reads
        pos_stride = position_bytes(pos_fmt)
        nrm_stride = normal_bytes(pos_fmt, nrm_fmt) if with_normals else 0
        pos_bytes, nrm_bytes = pos_stride * nv, nrm_stride * nv
        col_bytes = 4 * nv if has_colors else 0
        self._vbo = ctx.buffer(reserve=pos_bytes + nrm_bytes + col_bytes)
        self._leaf_vbo = None
        positions, normals = geo.positions, geo.normals
        if pos_fmt == "unorm16":
            # item-relative starts: the slice's own vertex numbering; the box depends on the item only
            starts = geo.vertex_start
            counts = geo.vertex_count
            lo, step = leaf_boxes(positions, starts, counts)
            record = quantize_positions(positions, starts, counts, lo, step)
            if normal_in_record:
                record.view(np.int8).reshape(-1, 8)[:, 6:8] = encode_octahedral(normals, "oct8")
            if v1 > v0:
                self._vbo.write(record, offset=0)
            boxes = np.ascontiguousarray(np.hstack([lo, step]), dtype=np.float32)
            self._leaf_vbo = ctx.buffer(boxes.tobytes() if boxes.size else bytes(24))
        elif v1 > v0:
            self._vbo.write(np.ascontiguousarray(positions, dtype=np.float32), offset=0)
        if v1 > v0 and nrm_bytes:
            if nrm_fmt == "float32":
                self._vbo.write(np.ascontiguousarray(normals, dtype=np.float32), offset=pos_bytes)
            else:
                self._vbo.write(encode_octahedral(normals, nrm_fmt), offset=pos_bytes)
        if v1 > v0 and has_colors:
            self._vbo.write(np.ascontiguousarray(geo.colors, dtype=np.uint8), offset=pos_bytes + nrm_bytes)
        self._ibo = ctx.buffer(reserve=max(2 * (i1 - i0), 4))
        if i1 > i0:
            self._ibo.write(np.ascontiguousarray(geo.indices, dtype=np.uint16), offset=0)
        self._vao = ctx.vertex_array(self._program, [], index_buffer=self._ibo, index_element_size=2)
        # (name, buffer, format, offset, stride, divisor). Integer formats are bound raw (moderngl
        # 5.13's VertexArray.bind rejects normalize=True): the shader scales them
        normal_fmt = {"float32": "3f", "oct16": "2i2", "oct8": "2i1"}[nrm_fmt]
        bindings = [("in_position", self._vbo, "3f" if pos_fmt == "float32" else "3u2", 0, pos_stride, 0)]
        if normal_in_record:
            bindings.append(("in_normal", self._vbo, normal_fmt, 6, pos_stride, 0))
        elif with_normals:
            bindings.append(("in_normal", self._vbo, normal_fmt, pos_bytes, nrm_stride, 0))
        if has_colors:
            bindings.append(("in_color", self._vbo, "4f1", pos_bytes + nrm_bytes, 4, 0))
        if self._leaf_vbo is not None:
            # one element per leaf, fetched at the draw command's baseInstance (= the leaf's index here)
            bindings += [
                ("in_leaf_lo", self._leaf_vbo, "3f", 0, 24, 1),
                ("in_leaf_step", self._leaf_vbo, "3f", 12, 24, 1),
            ]
        # every item's tree depth: the frame's per-level counts, and under 'levels' its colour
        self._item_node = item_nodes(tree.leaf_node, tree.node_count)[: geo.item_space]
        depths = node_depths(tree.node_end)
        self._item_depth = depths[self._item_node].astype(np.int64)
        self._levels = int(depths.max()) + 1 if depths.size else 0
        self._item_color_vbo = None
        if settings.color_mode == "levels":
            # uniform per item, and multi-draw keeps it: like the boxes, fetched at the command's
            # baseInstance (its row here), which gl_DrawID would not survive in per-item draws
            colors = level_colors(self._item_depth[geo.items]) if geo.items.size else np.zeros((1, 3))
            self._item_color_vbo = ctx.buffer(np.ascontiguousarray(colors, dtype=np.float32).tobytes())
            bindings.append(("in_item_color", self._item_color_vbo, "3f", 0, 12, 1))
        for name, buffer, fmt, offset, stride, divisor in bindings:
            if name not in prog:
                continue  # optimized out (e.g. colors under color_mode 'white' on some drivers)
            self._vao.bind(
                prog[name].location, "f", buffer, fmt, offset=offset, stride=stride, divisor=divisor
            )
        self.has_colors = has_colors
        self.bytes_per_vertex = pos_stride + nrm_stride + (4 if has_colors else 0)
        # vertex data on the GPU: attributes plus the per-leaf boxes unorm16 decodes with (and the
        # per-item colours of 'levels')
        self.vertex_buffer_bytes = int(
            self._vbo.size
            + (self._leaf_vbo.size if self._leaf_vbo else 0)
            + (self._item_color_vbo.size if self._item_color_vbo else 0)
        )
        self.gpu_bytes = self.vertex_buffer_bytes + int(self._ibo.size)
        # per-item draw parameters relative to the uploaded slices, for building commands
        items = geo.items
        self._cmd_table = np.zeros((geo.item_space, 5), dtype=np.uint32)
        self._cmd_table[items, 0] = geo.index_count
        self._cmd_table[items, 1] = 1
        self._cmd_table[items, 2] = geo.index_start
        self._cmd_table[items, 3] = geo.vertex_start
        # baseInstance: the item's row of the box buffer
        self._cmd_table[items, 4] = np.arange(items.shape[0])
        self._held = np.zeros(geo.item_space, dtype=bool)  # the items this renderer can draw
        self._held[items] = True
        self._item_triangles = np.zeros(geo.item_space, dtype=np.int64)
        self._item_triangles[items] = geo.index_count // 3

    # ------------------------------------------------------------------ framebuffer

    def _ensure_framebuffer(self, size: tuple[int, int]) -> None:
        # kept across frames while the size holds: a tiling that changes every frame (load
        # balancing) renders into the same full-size framebuffer without reallocating
        if self._fbo is not None and self._fb_size == size:
            return
        for obj in (self._fbo, self._color_rb, self._depth_rb):
            if obj is not None:
                obj.release()
        ctx = self.ctx
        self._color_rb = ctx.renderbuffer(size, components=4)
        self._depth_rb = ctx.depth_renderbuffer(size)  # DEPTH_COMPONENT24
        if self.settings.depth_format == "depth32f":
            self._respecify_depth32f(size)
        self._fbo = ctx.framebuffer(color_attachments=[self._color_rb], depth_attachment=self._depth_rb)
        self._fb_size = size

    def _respecify_depth32f(self, size: tuple[int, int]) -> None:
        # moderngl only makes 24-bit depth attachments; re-specify the storage as DEPTH32F
        import ctypes

        from .context import raw_gl

        gl = raw_gl()
        gl.glBindRenderbuffer(_GL_RENDERBUFFER, self._depth_rb.glo)
        gl.glRenderbufferStorage(_GL_RENDERBUFFER, _GL_DEPTH_COMPONENT32F, int(size[0]), int(size[1]))
        fmt = ctypes.c_int(0)
        gl.glGetRenderbufferParameteriv(_GL_RENDERBUFFER, _GL_RENDERBUFFER_INTERNAL_FORMAT, ctypes.byref(fmt))
        gl.glBindRenderbuffer(_GL_RENDERBUFFER, 0)
        if fmt.value != _GL_DEPTH_COMPONENT32F:
            raise RuntimeError(
                f"the GL driver refused a DEPTH32F renderbuffer (got format {fmt.value:#x}); "
                "use RenderSettings(depth_format='depth24')"
            )

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the last rendered task ((0, 0) before the first render)."""
        return self._size

    # ------------------------------------------------------------------ drawing

    def small_feature_test(self, matrices: FrameMatrices) -> SmallFeatureTest | None:
        """The ``min_leaf_pixels`` test for this frame (None when it is off), from the *full*
        frame's view, projection and size so that every tile and DB part drops the same leaves."""
        k = self.settings.min_leaf_pixels
        if k <= 0.0:
            return None
        full_proj = matrices.full_projection if matrices.full_projection is not None else matrices.projection
        full_size = matrices.full_size if matrices.full_size is not None else matrices.size
        if full_size is None:
            raise ValueError("min_leaf_pixels needs matrices with a size")
        return SmallFeatureTest.for_frame(k, matrices.view, full_proj, full_size)

    def lod_cut(self, matrices: FrameMatrices) -> LodCut | None:
        """The ``lod_error`` detail cut for this frame (None when it is off or the tree has no
        hierarchy), from the *full* frame like ``small_feature_test``."""
        if not self.uses_lod:
            return None
        full_proj = matrices.full_projection if matrices.full_projection is not None else matrices.projection
        full_size = matrices.full_size if matrices.full_size is not None else matrices.size
        if full_size is None:
            raise ValueError("lod_error needs matrices with a size")
        return LodCut.for_frame(self.settings.lod_error, matrices.view, full_proj, full_size)

    def visible_leaves(self, matrices: FrameMatrices, db_range=(0.0, 1.0)) -> CullResult:
        """Cull for ``matrices`` and the DB range, restricted to this renderer's leaf range."""
        tree = self.tree
        res = cull_arrays(
            tree.node_lo,
            tree.node_hi,
            tree.node_range,
            tree.node_left,
            tree.node_right,
            tree.node_leaf_start,
            tree.node_leaf_end,
            tree.leaf_count,
            matrices.view_proj,
            db_range,
            self.settings.frustum_cull,
            small=self.small_feature_test(matrices),
            leaf_node=tree.leaf_node,
            node_center=tree.node_center,
            node_radius=tree.node_radius,
            lod=self.lod_cut(matrices),
            node_error=tree.node_error,
            node_lod_index_count=tree.node_lod_index_count,
        )
        first, end = self.leaf_range
        ids, small = res.leaf_ids, res.small_leaf_ids
        if first > 0 or end < tree.leaf_count:
            # a DB worker never draws (nor counts) items it did not upload
            ids = ids[self._held[ids]]
            small = small[self._held[small]]
        lod_count = int((ids >= tree.leaf_count).sum()) if self.uses_lod else 0
        return CullResult(ids, res.visited, res.culled, res.range_skipped, small, lod_count)

    def skipped_faces(self, matrices: FrameMatrices) -> str | None:
        """'back' or 'front': the faces GL skips for this frame (None: it draws both sides).

        ``backface_cull`` skips back faces always. ``cull_closed`` skips the faces that look away
        from a viewer outside a closed, consistently wound model (``KdTree.closed_surface``), and
        only while the model's bounding sphere lies wholly beyond the near plane: the eye is then
        outside the surface and nothing is cut open, so every pixel's nearest surface faces the
        viewer and the image is the two-sided one. The test uses the whole tree's sphere and the
        frame's near plane, which every task of a frame shares, so DB parts and tiles all agree.
        """
        settings, tree = self.settings, self.tree
        if settings.backface_cull:
            return "back"
        if not settings.cull_closed or tree.closed_surface == 0 or tree.node_count == 0:
            return None
        view = np.asarray(matrices.view, dtype=np.float64)
        depth = -(view[2, :3] @ np.asarray(tree.node_center[0], dtype=np.float64) + view[2, 3])
        if not depth - float(tree.node_radius[0]) > matrices.near:
            return None
        # the Y-flipped projection makes GL see a model-space counter-clockwise face as clockwise
        return "back" if tree.closed_surface > 0 else "front"

    def _front_to_back(self, ids: np.ndarray, view) -> np.ndarray:
        """``ids`` ordered by the eye depth of their bounding spheres' nearest points (ties: leaf id).

        The order depends only on the view, never on the tile or the DB range, so every task of a
        frame draws its leaves in the single context's relative order.
        """
        tree = self.tree
        nodes = self._item_node[ids]
        view = np.asarray(view, dtype=np.float64)
        centers = np.asarray(tree.node_center[nodes], dtype=np.float64)
        near = -(centers @ view[2, :3] + view[2, 3]) - tree.node_radius[nodes]
        return ids[np.argsort(near, kind="stable")]

    def _draw_setup(self, matrices: FrameMatrices, w: int, h: int):
        # A tile is drawn into a framebuffer of the *full* frame's size, with the full frame's
        # projection and viewport, scissored to the tile. Every vertex, edge equation and
        # interpolation plane is then computed exactly as for the full frame (rasterizers
        # evaluate attribute planes relative to the framebuffer origin, so even an integer
        # viewport shift changes the rounding), and the tile's pixels are bit-identical to that
        # region of the full frame. The Y flip makes the tile's top-origin y GL's y. Beyond the
        # driver's size limits it falls back to a tile-sized framebuffer and the tile projection.
        vp, full = matrices.viewport, matrices.full_size
        if (
            vp is not None
            and full is not None
            and matrices.full_projection is not None
            and (w, h) == (vp[2], vp[3])
        ):
            max_w, max_h = self._size_limits()
            if full[0] <= max_w and full[1] <= max_h:
                return (
                    np.asarray(matrices.full_projection, dtype=np.float64),
                    (int(full[0]), int(full[1])),
                    (int(vp[0]), int(vp[1])),
                )
        return np.asarray(matrices.projection, dtype=np.float64), (w, h), (0, 0)

    def _size_limits(self) -> tuple[int, int]:
        if not hasattr(self, "_limits"):
            info = self.ctx.info
            dims = info.get("GL_MAX_VIEWPORT_DIMS", (8192, 8192))
            rb = int(info.get("GL_MAX_RENDERBUFFER_SIZE", 8192))
            self._limits = (min(int(dims[0]), rb), min(int(dims[1]), rb))
        return self._limits

    def render(
        self, matrices: FrameMatrices, size=None, db_range=(0.0, 1.0), demo_color=None, clear: bool = True
    ) -> DrawResult:
        """Cull, clear and draw one task; returns what was drawn and the timings.

        ``size`` defaults to ``matrices.size``; the framebuffer is resized when it changes.
        ``demo_color`` (r, g, b) overrides ``settings.demo_color`` under color_mode 'demo'.
        ``clear=False`` draws over what the framebuffer holds (the tile queue's DB chunks of one
        worker go into one framebuffer, read back once).
        """
        if size is None:
            size = matrices.size
        if size is None:
            raise ValueError("render needs a size (matrices carry none)")
        w, h = int(size[0]), int(size[1])
        if w <= 0 or h <= 0:
            raise ValueError(f"size must be positive, got {size}")
        settings, ctx, prog = self.settings, self.ctx, self._program
        import moderngl

        make_current(ctx)
        t0 = time.perf_counter()
        culled = self.visible_leaves(matrices, db_range)
        ids = culled.leaf_ids
        commands = self._cmd_table[
            ids if settings.draw_order == "tree" else self._front_to_back(ids, matrices.view)
        ]
        commands = commands[commands[:, 0] > 0]
        tree = self.tree
        roi = screen_roi_arrays(tree.node_lo, tree.node_hi, self._item_node, ids, matrices.view_proj, w, h)
        t1 = time.perf_counter()

        projection, fb_size, origin = self._draw_setup(matrices, w, h)
        self._ensure_framebuffer(fb_size)
        self._origin, self._size = origin, (w, h)
        self._fbo.use()
        ctx.viewport = (0, 0, fb_size[0], fb_size[1])
        skipped_faces = self.skipped_faces(matrices)
        ctx.enable_only(moderngl.DEPTH_TEST | (moderngl.CULL_FACE if skipped_faces else 0))
        ctx.depth_func = "<"
        ctx.front_face = "cw"  # the Y flip mirrors the winding of counter-clockwise front faces
        ctx.cull_face = skipped_faces or "back"
        tile = (origin[0], origin[1], w, h)
        ctx.scissor = None if fb_size == (w, h) else tile
        if clear:
            self._fbo.clear(*settings.background, depth=1.0, viewport=tile)
        t2 = time.perf_counter()

        if len(commands):
            view = np.asarray(matrices.view, dtype=np.float64)
            # one float64 product rounded once: as exact as two float32 products, at half the vertex work
            prog["u_mvp"].write(_mat4_bytes(_Y_FLIP @ projection @ view))
            if "u_normal_matrix" in prog:
                nm = np.linalg.inv(view[:3, :3]).T
                prog["u_normal_matrix"].write(np.ascontiguousarray(nm.T, dtype=np.float32).tobytes())
            if settings.color_mode == "demo":
                base = settings.demo_color if demo_color is None else _color3(demo_color, "demo_color")[:3]
            else:
                base = (1.0, 1.0, 1.0)
            if "u_base_color" in prog:
                prog["u_base_color"].value = tuple(base)
            data = np.ascontiguousarray(commands, dtype=np.uint32)
            if self._indirect is None or self._indirect.size < data.nbytes:
                if self._indirect is not None:
                    self._indirect.release()
                self._indirect = ctx.buffer(reserve=max(data.nbytes, 20 * 64), dynamic=True)
            self._indirect.write(data)
            if settings.draw_mode == "indirect":
                # batches: a flush after each hands the binned scene to the rasterizer threads while
                # this thread goes on binning the next (llvmpipe); the draws and their order are unchanged
                bounds = np.linspace(0, len(data), min(settings.draw_batches, len(data)) + 1).astype(int)
                for a, b in itertools.pairwise(bounds):
                    self._vao.render_indirect(
                        self._indirect, moderngl.TRIANGLES, count=int(b - a), first=int(a)
                    )
                    if b < len(data):
                        raw_gl().glFlush()  # moderngl exposes finish, not flush
            else:
                for i in range(len(data)):
                    self._vao.render_indirect(self._indirect, moderngl.TRIANGLES, count=1, first=i)
        ctx.scissor = None
        if settings.finish:
            ctx.finish()
        t3 = time.perf_counter()
        timings = {"cull": t1 - t0, "clear": t2 - t1, "draw": t3 - t2}
        self.last_timings = timings
        triangles = int(commands[:, 0].sum()) // 3 if len(commands) else 0
        small = culled.small_leaf_ids
        small_triangles = int(self._item_triangles[small].sum()) if culled.small_count else 0
        level_nodes, level_triangles = level_counts(self._item_depth, self._item_triangles, ids, self._levels)
        return DrawResult(
            leaf_count=len(ids),
            triangle_count=triangles,
            roi=roi,
            timings=timings,
            cull=culled,
            size=(w, h),
            small_leaves_dropped=culled.small_count,
            small_triangles_dropped=small_triangles,
            level_nodes=level_nodes,
            level_triangles=level_triangles,
        )

    # ------------------------------------------------------------------ readback

    def _check_roi(self, roi):
        w, h = self._size
        if roi is None:
            return (0, 0, w, h)
        x, y, rw, rh = (int(v) for v in roi)
        if rw < 0 or rh < 0 or x < 0 or y < 0 or x + rw > w or y + rh > h:
            raise ValueError(f"roi {tuple(roi)} is not inside the {w}x{h} framebuffer")
        return (x, y, rw, rh)

    def read_into(self, color_out, depth_out=None, roi=None) -> None:
        """Copy the last frame's color (and depth) into caller-supplied writable buffers.

        ``color_out`` receives uint8 RGBA, ``depth_out`` float32 depth in [0, 1] (1 = background);
        any writable buffer works (a numpy array, a ``SharedMemory.buf`` slice). With ``roi`` =
        (x, y, w, h) (y from the top) only that rectangle is read, packed as w*h pixels; rows are
        top-down, written straight by GL without an intermediate copy.
        """
        if self._fbo is None:
            raise RuntimeError("read_into before the first render")
        x, y, w, h = self._check_roi(roi)
        if w == 0 or h == 0:
            return
        make_current(self.ctx)
        t0 = time.perf_counter()
        need_c, need_d = w * h * 4, w * h * 4
        if memoryview(color_out).nbytes < need_c:
            raise ValueError(f"color_out holds {memoryview(color_out).nbytes} bytes, needs {need_c}")
        # the Y-flipped projection makes GL's bottom-up row order the image's top-down order,
        # so the image-space rectangle (shifted to the task's origin) is also the GL rectangle
        rect = (self._origin[0] + x, self._origin[1] + y, w, h)
        if depth_out is not None and memoryview(depth_out).nbytes < need_d:
            raise ValueError(f"depth_out holds {memoryview(depth_out).nbytes} bytes, needs {need_d}")
        reads = [(color_out, 4, 0, "f1", need_c)]
        if depth_out is not None:
            reads.append((depth_out, 1, -1, "f4", need_d))
        if self.settings.readback == "pbo":
            # queue every read before the first copy-out, so the driver can overlap their transfers
            staged = []
            for slot, (out, components, attachment, dtype, nbytes) in enumerate(reads):
                pbo = self._pbo(slot, nbytes)
                self._fbo.read_into(
                    pbo, viewport=rect, components=components, attachment=attachment, dtype=dtype
                )
                staged.append((pbo, out, nbytes))
            for pbo, out, nbytes in staged:
                pbo.read_into(out, size=nbytes)
        else:
            for out, components, attachment, dtype, _ in reads:
                self._fbo.read_into(
                    out, viewport=rect, components=components, attachment=attachment, dtype=dtype
                )
        self.last_timings = dict(self.last_timings, readback=time.perf_counter() - t0)

    def read_lattice_into(self, color_out, depth_out, rect, stride) -> None:
        """Read every ``stride = (sx, sy)``-th pixel of ``rect = (x, y, w, h)`` (framebuffer pixels
        of the last task, y from the top, starting at its corner) packed into the caller's buffers,
        as :meth:`read_into` packs a rectangle: ``ceil(w / sx) * ceil(h / sy)`` pixels.

        A pixel compound's task renders its whole area at the full frame's sample positions (the
        only way its pixels are bit for bit the single context's: rasterizing a compact,
        rescaled viewport snaps vertices to a different sub-pixel grid) and keeps its lattice:
        the rectangle is read into a scratch buffer and subsampled into the outputs.
        """
        x, y, w, h = (int(v) for v in rect)
        sx, sy = (int(v) for v in stride)
        cw, ch = -(-w // sx), -(-h // sy)
        if cw == 0 or ch == 0:
            return
        need = w * h
        scratch = getattr(self, "_lattice_scratch", None)
        if scratch is None or scratch[0].shape[0] < need:
            scratch = self._lattice_scratch = (np.empty((need, 4), np.uint8), np.empty(need, np.float32))
        color = scratch[0][:need]
        depth = scratch[1][:need] if depth_out is not None else None
        self.read_into(color, depth, roi=(x, y, w, h))
        out = np.frombuffer(color_out, dtype=np.uint8, count=cw * ch * 4).reshape(ch, cw, 4)
        np.copyto(out, color.reshape(h, w, 4)[::sy, ::sx])
        if depth_out is not None:
            dout = np.frombuffer(depth_out, dtype=np.float32, count=cw * ch).reshape(ch, cw)
            np.copyto(dout, depth.reshape(h, w)[::sy, ::sx])

    def _pbo(self, slot: int, nbytes: int):
        pbo = self._pbos[slot]
        if pbo is None or pbo.size < nbytes:
            if pbo is not None:
                pbo.release()
            pbo = self._pbos[slot] = self.ctx.buffer(reserve=nbytes, dynamic=True)
        return pbo

    def read(self, roi=None, depth: bool = True):
        """Convenience: (color (h, w, 4) uint8, depth (h, w) float32 or None) of the last frame (or an roi)."""
        x, y, w, h = self._check_roi(roi)
        color = np.zeros((h, w, 4), dtype=np.uint8)
        dep = np.ones((h, w), dtype=np.float32) if depth else None
        self.read_into(color, dep, (x, y, w, h))
        return color, dep

    def release(self) -> None:
        """Free the GL objects (buffers, vertex array, framebuffer)."""
        make_current(self.ctx)
        for obj in (
            self._vao,
            self._vbo,
            self._leaf_vbo,
            self._item_color_vbo,
            self._ibo,
            self._indirect,
            self._fbo,
            self._color_rb,
            self._depth_rb,
            *self._pbos,
        ):
            if obj is not None:
                obj.release()
        self._fbo = self._indirect = self._color_rb = self._depth_rb = None
        self._pbos = [None, None]
        self._size = self._fb_size = (0, 0)
