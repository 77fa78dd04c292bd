"""Headless OpenGL contexts through EGL.

Nothing here touches GL at import time: ``moderngl`` is imported inside the functions, because a
context (or even a loaded GL driver) inherited across ``fork`` makes worker processes hang. Create
contexts only in the process that renders.

An explicit ``device_index`` always wins over ``GLCONTEXT_DEVICE_INDEX`` (which glcontext would
otherwise let replace it), and ``PARRENDER_REQUIRE_GPU`` (``--require-gpu``) makes every context
refuse a software rasterizer. ``devices.py`` lists the EGL devices.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os

MIN_GL_VERSION = 430
"""GL 4.3 core: ``glMultiDrawElementsIndirect`` (one draw call for all visible leaves)."""

INSTALL_HINT = (
    "install the Mesa EGL/GL drivers (Debian/Ubuntu: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri) "
    "or a vendor driver that provides EGL"
)

_SOFTWARE_RENDERERS = ("llvmpipe", "softpipe", "swrast", "software rasterizer", "lavapipe")

DEVICE_INDEX_ENV = "GLCONTEXT_DEVICE_INDEX"
"""glcontext 3.x's EGL backend lets this variable replace an explicit ``device_index``."""

REQUIRE_GPU_ENV = "PARRENDER_REQUIRE_GPU"
"""Set (to anything but ``""``/``0``) by ``--require-gpu``: every context this process or its spawned
workers create must come from a GPU, not a software rasterizer. An environment variable because
it is the one channel that reaches every worker without touching the engine's protocol."""


class ContextError(RuntimeError):
    """No usable EGL/OpenGL 4.3 context on this machine; the message says what to install."""


class SoftwareRendererError(ContextError):
    """``--require-gpu`` was given and the context's GL_RENDERER is a software rasterizer."""


def is_software_renderer(renderer: str) -> bool:
    """True when a GL_RENDERER string names one of Mesa's CPU rasterizers (llvmpipe, softpipe, ...)."""
    renderer = renderer.lower()
    return any(name in renderer for name in _SOFTWARE_RENDERERS)


def gpu_required() -> bool:
    """Whether ``--require-gpu`` is in force for this process (``PARRENDER_REQUIRE_GPU``)."""
    return os.environ.get(REQUIRE_GPU_ENV, "") not in ("", "0")


def check_gpu(info: dict, where: str = "") -> None:
    """Raise ``SoftwareRendererError`` naming the renderer when ``info`` (``context_info``) is software.

    ``where`` says whose context it is (``" of worker 1"``, ``" on EGL device 0"``).
    """
    if info.get("software") or is_software_renderer(str(info.get("renderer", ""))):
        raise SoftwareRendererError(
            f"--require-gpu: the OpenGL renderer{where} is {info.get('renderer', '?')!r}, a software rasterizer, "
            "not a GPU; see 'parrender devices' and pick a GPU with a config's device key, or drop --require-gpu"
        )


@contextlib.contextmanager
def _device_index_env(device_index: int | None):
    """Pin ``GLCONTEXT_DEVICE_INDEX`` to ``device_index`` for the duration of one context creation.

    glcontext 3.x (``glcontext/__init__.py``, ``_egl().create``) reads the variable at every
    ``create_context`` call, and when it is set it *replaces* the ``device_index`` argument: a
    value inherited from the environment would silently move an explicitly placed context to
    another GPU, or to a missing device. Setting it to the requested index (rather than deleting
    it) is right whichever of the two glcontext lets win. Not thread-safe, like ``os.environ``.
    """
    if device_index is None:
        yield
        return
    saved = os.environ.get(DEVICE_INDEX_ENV)
    os.environ[DEVICE_INDEX_ENV] = str(device_index)
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop(DEVICE_INDEX_ENV, None)
        else:
            os.environ[DEVICE_INDEX_ENV] = saved


def create_context(device_index: int | None = None):
    """Create a standalone EGL OpenGL (4.3+ core) context and return the ``moderngl.Context``.

    ``device_index`` picks the EGL device (``eglQueryDevicesEXT`` order, which is not CUDA's
    order; ``parrender devices`` lists both) on multi-GPU machines, whatever
    ``GLCONTEXT_DEVICE_INDEX`` holds; ``None`` lets glcontext choose (device 0, or
    ``GLCONTEXT_DEVICE_INDEX``). Raises ``ContextError`` with a one-line explanation when EGL or
    GL 4.3 is not available, and ``SoftwareRendererError`` when ``--require-gpu``
    (``PARRENDER_REQUIRE_GPU``) is in force and the context is a software rasterizer.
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
        with _device_index_env(kwargs.get("device_index")):
            ctx = moderngl.create_context(**kwargs)
    except Exception as exc:  # noqa: BLE001 - glcontext raises bare Exceptions with driver messages
        msg = " ".join(str(exc).split()) or type(exc).__name__
        from_env = os.environ.get(DEVICE_INDEX_ENV, "") if device_index is None else ""
        if device_index is not None:
            where = f" on EGL device {device_index}"
        elif from_env:
            where = f" on EGL device {from_env} ({DEVICE_INDEX_ENV}={from_env})"
        else:
            where = ""
        version = f"{MIN_GL_VERSION // 100}.{MIN_GL_VERSION // 10 % 10}"
        if where and "found" in msg and "device" in msg:
            # the drivers work, the index does not: installing packages would not help
            raise ContextError(
                f"cannot create an EGL OpenGL {version} core context{where} ({msg}); "
                "choose an existing EGL device index"
            ) from None
        raise ContextError(
            f"cannot create an EGL OpenGL {version} core context{where} ({msg}): {INSTALL_HINT}"
        ) from None
    if gpu_required():
        try:
            check_gpu(context_info(ctx), "" if device_index is None else f" on EGL device {device_index}")
        except SoftwareRendererError:
            ctx.release()
            raise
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
        "software": is_software_renderer(renderer),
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
