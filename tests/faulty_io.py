"""A file wrapper for tests that inject a write failure (a full disk mid-file, or Ctrl-C)."""

from __future__ import annotations


class FailingFile:
    """Wraps an open file so that its ``n``-th write raises ``exc``."""

    def __init__(self, f, n: int, exc: type[BaseException]):
        self._f, self._n, self._exc = f, n, exc

    def write(self, b):
        self._n -= 1
        if self._n == 0:
            raise self._exc("injected write failure")
        return self._f.write(b)

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return self._f.__exit__(*exc)
