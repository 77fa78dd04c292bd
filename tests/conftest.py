"""Fixtures shared by the test modules."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def egl():
    """Skip (with the reason) where no EGL OpenGL 4.3 context can be made; the probe context is released."""
    from parrender.render.context import ContextError, create_context

    try:
        create_context().release()
    except ContextError as exc:
        pytest.skip(f"no EGL: {exc}")


@pytest.fixture(scope="session")
def ctx():
    """This process's shared EGL context (``render.single.default_context``), or a skip with the reason."""
    from parrender.render.context import ContextError
    from parrender.render.single import default_context

    try:
        return default_context()
    except ContextError as exc:
        pytest.skip(f"no EGL OpenGL context: {exc}")


@pytest.fixture(scope="session")
def software(ctx):
    """True on a software rasterizer (llvmpipe): golden-image tolerances depend on it."""
    from parrender.render.context import context_info

    return context_info(ctx)["software"]
