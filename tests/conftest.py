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
