"""The compositing strategies by name (``engine.compositing`` in a config).

A new strategy is one module in this package and one entry here. Importing this module loads
neither numba nor a kernel, so ``parrender.config`` can offer the names.
"""

from __future__ import annotations

from parrender.parallel.compositing import direct_send, serial
from parrender.parallel.compositing.strategy import CompositingStrategy

STRATEGIES: dict[str, CompositingStrategy] = {s.name: s for s in (serial.STRATEGY, direct_send.STRATEGY)}
