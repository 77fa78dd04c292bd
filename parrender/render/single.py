"""The single-context reference renderer: one process, one context, one frame at a time.

Used by the tests, by ``parrender render`` and as the reference every decomposition is compared
against. It goes through exactly the same code as a worker (``frame_matrices`` + ``Renderer``).
"""

from __future__ import annotations

import os
import weakref
from dataclasses import dataclass

import numpy as np

from .camera import DEFAULT_EYE_BASE, Camera, frame_matrices
from .renderer import DrawResult, Renderer, RenderSettings

_CONTEXT = None
_CONTEXT_PID = None
_RENDERERS: list = []  # [(weakref(tree), id(ctx), settings, renderer)], most recent last
_MAX_RENDERERS = 4


@dataclass(frozen=True, eq=False)
class Frame:
    """A rendered frame (or tile): color (h, w, 4) uint8 top-down, depth (h, w) float32 in [0, 1]."""

    color: np.ndarray
    depth: np.ndarray
    result: DrawResult


def default_context():
    """This process's shared context, created on first use (and again after a fork)."""
    global _CONTEXT, _CONTEXT_PID
    if _CONTEXT is None or _CONTEXT_PID != os.getpid():
        from .context import create_context

        _RENDERERS.clear()
        _CONTEXT = create_context()
        _CONTEXT_PID = os.getpid()
    return _CONTEXT


def _renderer_for(ctx, tree, settings: RenderSettings) -> Renderer:
    # uploading a big tree costs far more than a frame: keep the last few renderers around
    for i, (ref, ctx_id, s, r) in enumerate(_RENDERERS):
        if ref() is tree and ctx_id == id(ctx) and s == settings:
            _RENDERERS.append(_RENDERERS.pop(i))
            return r
    alive = [e for e in _RENDERERS if e[0]() is not None]
    _RENDERERS[:] = alive
    while len(_RENDERERS) >= _MAX_RENDERERS:
        _RENDERERS.pop(0)[3].release()
    renderer = Renderer(ctx, tree, settings)
    _RENDERERS.append((weakref.ref(tree), id(ctx), settings, renderer))
    return renderer


def render_frame(
    tree,
    camera: Camera,
    size=(640, 480),
    settings: RenderSettings | None = None,
    ctx=None,
    viewport=None,
    eye: str = "mono",
    db_range=(0.0, 1.0),
    eye_base: float = DEFAULT_EYE_BASE,
    jitter=(0.0, 0.0),
) -> Frame:
    """Render ``tree`` seen by ``camera`` into a ``size = (w, h)`` frame and read it back.

    ``viewport = (x, y, w, h)`` (pixels of the full frame, y from the top) renders only that tile
    (the result then has the tile's size and equals that region of the full frame); ``eye`` picks
    a stereo eye; ``db_range`` draws only the leaves whose range starts inside it; ``jitter`` moves
    the sample points by sub-pixel offsets (``frame_matrices``). ``ctx`` defaults to a per-process
    context created on first use.
    """
    settings = settings if settings is not None else RenderSettings()
    ctx = default_context() if ctx is None else ctx
    width, height = int(size[0]), int(size[1])
    matrices = frame_matrices(
        camera, tree, width, height, viewport=viewport, eye=eye, eye_base=eye_base, jitter=jitter
    )
    renderer = _renderer_for(ctx, tree, settings)
    result = renderer.render(matrices, size=matrices.size, db_range=db_range)
    color, depth = renderer.read()
    return Frame(color=color, depth=depth, result=result)


def write_png(path, color) -> None:
    """Write an (h, w, 4) or (h, w, 3) uint8 top-down image as PNG (``fileio.write_png``: checked,
    atomic, durable)."""
    from parrender import fileio

    fileio.write_png(path, color)
