"""The strategies between ranks by name. A new one is one module in this package and one entry here.

Importing this module loads no numba kernel (the executor loads on the first ``composite``), so
configs can offer the names.
"""

from __future__ import annotations

from parrender.cluster.compositing import binary_swap, direct_send, radix_k
from parrender.cluster.compositing.base import Strategy

STRATEGIES: dict[str, Strategy] = {s.STRATEGY.name: s.STRATEGY for s in (direct_send, binary_swap, radix_k)}
DEFAULT_STRATEGY = "radix-k"
"""What a cluster run uses unless its config names another (IceT's default is also radix-k)."""
