"""Fixtures shared by the test modules."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

TEST_MODELS_ENV = "PARRENDER_TEST_MODELS"
"""The models folder the tests read real scans from, when it is not ``../shared/models`` beside the clone."""


def models_dir() -> Path:
    """The folder of real PLY models for the tests: ``$PARRENDER_TEST_MODELS`` when set (a leading
    ``~`` expanded), else ``shared/models`` beside the repository. Tests that need a model skip
    when it is not there."""
    given = os.environ.get(TEST_MODELS_ENV, "").strip()
    if given:
        return Path(given).expanduser()
    return Path(__file__).resolve().parents[1].parent / "shared" / "models"


MODELS = models_dir()
"""``models_dir()``, read once when the tests are collected."""

# kd-tree caches go to the user cache folder unless told otherwise: point every test (and every
# process a test starts, which inherits the environment) at a throw-away folder instead, so the
# suite never writes into ~/.cache/parrender nor reads a cache a user built.
_SESSION_CACHE = tempfile.mkdtemp(prefix="parrender-test-cache-")
os.environ["PARRENDER_CACHE_DIR"] = _SESSION_CACHE


def pytest_unconfigure(config):
    shutil.rmtree(_SESSION_CACHE, ignore_errors=True)


GOLDEN_TOLERANCES = {
    # (threshold, max_bad): a pixel is off when a channel differs by more than threshold; the image
    # fails when more than max_bad of its pixels are off
    "software": (2, 0.001),  # llvmpipe renders the goldens bit-for-bit but for rounding
    "auto-gpu": (8, 0.01),  # what a GPU gets by default: fused multiply-adds, other rasterization rules
    "gpu": (4, 0.001),  # IceT's regression-test rule: every channel within < 5, at most 0.1% of pixels off
}
GOLDEN_TOLERANCE_ENV = "PARRENDER_GOLDEN_TOLERANCE"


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


@pytest.fixture(scope="session")
def golden_tolerance(software):
    """``(threshold, max_bad)`` of the golden-image comparisons.

    ``PARRENDER_GOLDEN_TOLERANCE`` picks a rule by name (``software``, ``gpu`` = IceT's rule, or
    ``auto``); unset or ``auto`` follows the renderer: strict on a software rasterizer, looser on a GPU.
    """
    name = os.environ.get(GOLDEN_TOLERANCE_ENV, "auto").strip().lower() or "auto"
    if name == "auto":
        name = "software" if software else "auto-gpu"
    if name not in GOLDEN_TOLERANCES:
        pytest.fail(f"{GOLDEN_TOLERANCE_ENV}={name!r}: expected auto, software or gpu")
    return GOLDEN_TOLERANCES[name]


_SESSION_MODELS: dict = {}


def cached_model(tmp_path_factory, spec: str, params=None):
    """``load_model(spec)`` with its kd-tree cache in a temporary folder of this session (engine
    workers map the cache file, so engine tests need one), leaving ``PARRENDER_CACHE_DIR`` untouched.

    Built once per session for each ``(spec, params)``: the modules that ask for the same model
    share one build and one cache file (a model is read-only to the tests that use it)."""
    from parrender.mesh.model import load_model
    from parrender.mesh.tree import BuildParams

    params = params or BuildParams()
    key = (spec, params)
    if key not in _SESSION_MODELS:
        _SESSION_MODELS[key] = load_model(spec, params, cache_dir=tmp_path_factory.mktemp("cache"))
    return _SESSION_MODELS[key]


def egl_or_skip():
    """A fresh EGL context of this process, or a skip with the reason (module fixtures that want a
    context of their own, not the shared ``ctx``)."""
    from parrender.render.context import ContextError, create_context

    try:
        return create_context()
    except ContextError as exc:
        pytest.skip(f"no EGL: {exc}")


@pytest.fixture(scope="module")
def engine_shelf():
    """A module's shelf of started engines (``tests/engines.py``), closed when the module is done."""
    from engines import EngineShelf

    shelf = EngineShelf()
    yield shelf
    shelf.close()
