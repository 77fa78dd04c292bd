"""Started engines shared by the tests of a module that only render and compare.

Starting an engine spawns its workers (a fresh interpreter each, importing numpy and numba, making
an EGL context, mapping the cache, uploading the tree): about a second of CPU per worker, against a
few milliseconds per small frame. Tests that do not start, stop or break workers, and leave an
engine as they found it, can share one: ``EngineShelf`` keeps one started engine at a time, by key,
and opens the next only when a test asks for another key (so parametrizations ordered with the key
outermost start each engine once, and never hold more than one engine's workers).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable


class EngineShelf:
    """One started engine (``Engine`` or ``Pipeline``) at a time, by key; see the module docstring."""

    def __init__(self):
        self._key: Hashable | None = None
        self._engine = None

    def get(self, key: Hashable, open_engine: Callable[[], object], strategy: str | None = None):
        """The started engine of ``key`` (``open_engine()``, started, the first time the key comes
        after another one; the other's engine is closed first), switched to compositing ``strategy``
        when one is given."""
        # a test that broke the engine (a worker error closes it) leaves nothing for the next one
        if self._engine is None or self._key != key or self._engine._closed:
            self.close()
            self._engine = open_engine().start()
            self._key = key
        if strategy is not None:
            self._engine.use_strategy(strategy)
        return self._engine

    def close(self) -> None:
        """Close the engine held, if any."""
        engine, self._engine, self._key = self._engine, None, None
        if engine is not None:
            engine.close()
