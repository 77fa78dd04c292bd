"""Headless OpenGL contexts through EGL.

Nothing here touches GL at import time: ``moderngl`` is imported inside the functions, because a
context (or even a loaded GL driver) inherited across ``fork`` makes worker processes hang. Create
contexts only in the process that renders.
"""

from __future__ import annotations

import ctypes
import ctypes.util

MIN_GL_VERSION = 430
"""GL 4.3 core: ``glMultiDrawElementsIndirect`` (one draw call for all visible leaves)."""

INSTALL_HINT = (
    "install the Mesa EGL/GL drivers (Debian/Ubuntu: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri) "
    "or a vendor driver that provides EGL"
)

_SOFTWARE_RENDERERS = ("llvmpipe", "softpipe", "swrast", "software rasterizer", "lavapipe")


class ContextError(RuntimeError):
    """No usable EGL/OpenGL 4.3 context on this machine; the message says what to install."""


def create_context(device_index: int | None = None):
    """Create a standalone EGL OpenGL (4.3+ core) context and return the ``moderngl.Context``.

    ``device_index`` picks the EGL device (``eglQueryDevicesEXT`` order, which is not CUDA's
    order) on multi-GPU machines; ``None`` lets glcontext choose (device 0, or
    ``GLCONTEXT_DEVICE_INDEX``). Raises ``ContextError`` with a one-line explanation when EGL or
    GL 4.3 is not available.
    """
    try:
        import moderngl
    except ImportError as exc:  # pragma: no cover - moderngl is a hard dependency
        raise ContextError(f"moderngl is not importable ({exc}); pip install moderngl") from None
    if ctypes.util.find_library("EGL") is None:
        raise ContextError(f"no EGL library (libEGL.so.1) found: {INSTALL_HINT}")
    kwargs = {"standalone": True, "backend": "egl", "require": MIN_GL_VERSION}
    if device_index is not None:
        if device_index < 0:
            raise ValueError(f"device_index must be >= 0, got {device_index}")
        kwargs["device_index"] = int(device_index)
    try:
        ctx = moderngl.create_context(**kwargs)
    except Exception as exc:  # glcontext raises bare Exceptions with driver messages
        msg = " ".join(str(exc).split()) or type(exc).__name__
        where = "" if device_index is None else f" on EGL device {device_index}"
        version = f"{MIN_GL_VERSION // 100}.{MIN_GL_VERSION // 10 % 10}"
        if device_index is not None and "found" in msg and "device" in msg:
            # the drivers work, the index does not: installing packages would not help
            raise ContextError(f"cannot create an EGL OpenGL {version} core context{where} ({msg}); "
                               "choose an existing EGL device index") from None
        raise ContextError(f"cannot create an EGL OpenGL {version} core context{where} ({msg}): {INSTALL_HINT}") from None
    return ctx


def make_current(ctx) -> None:
    """Make ``ctx`` the current context of this thread (about 1 us; cheap when it already is).

    GL calls go to whatever context is current, and creating or releasing *another* context
    (a second renderer, a probe in a test) changes that: every entry point that touches GL
    calls this first instead of trusting that the last context made current is still current.
    """
    enter = getattr(ctx.mglo, "__enter__", None)  # absent once the context was released
    if enter is not None:
        enter()


def context_info(ctx) -> dict:
    """Describe a context: ``renderer``, ``vendor``, ``version`` strings and ``software`` (bool).

    ``software`` is True for Mesa's CPU rasterizers (llvmpipe, softpipe, swrast): timings from
    them measure CPU rasterization, not a GPU.
    """
    info = ctx.info
    renderer = str(info.get("GL_RENDERER", ""))
    return {
        "renderer": renderer,
        "vendor": str(info.get("GL_VENDOR", "")),
        "version": str(info.get("GL_VERSION", "")),
        "software": any(name in renderer.lower() for name in _SOFTWARE_RENDERERS),
    }


_LIBGL = None


def raw_gl():
    """The process's libGL via ctypes, for the few calls moderngl does not expose.

    glcontext's EGL backend loads the same ``libGL`` (libglvnd dispatches to the current
    context), so these calls act on the context that is current in this thread.
    """
    global _LIBGL
    if _LIBGL is None:
        name = ctypes.util.find_library("GL")
        if name is None:
            raise ContextError(f"no libGL found: {INSTALL_HINT}")
        _LIBGL = ctypes.CDLL(name)
    return _LIBGL
