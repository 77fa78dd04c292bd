"""Memory budget of making a model: refuse, before allocating, what the machine cannot hold.

Generated meshes (``synth``) and PLY files (``ply``, ``model.load_model``) estimate their peak
memory from counts alone and compare it with :func:`available_memory_bytes` (the engines size their
worker counts and leaf budgets with the same figure, through ``parrender.config``); the refusal is
one line naming the estimate and the limit.
"""

from __future__ import annotations

import os

BUILD_BYTES_PER_TRIANGLE = 250
"""Peak memory per triangle of generating a model (or reading its PLY) and building its kd-tree and
detail hierarchy, with a third of margin over the largest measured slope (docs/lod.md, "Scale"), so
a count the machine cannot hold is refused before anything is allocated."""


def memory_refusal(need: int, doing: str) -> str | None:
    """``"need about X GiB <doing>; this machine has Y GiB available"`` when ``need`` bytes exceed
    the memory available now, else None (the caller names what needs it and raises)."""
    available = available_memory_bytes()
    if need <= available:
        return None
    return f"need about {_size(need)} {doing}; this machine has {_size(available)} available"


def available_memory_bytes() -> int:
    """Memory a new allocation can get without swapping: Linux's MemAvailable (free memory plus
    reclaimable caches), else the free physical pages, else 8 GiB when the system does not say."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        return 8 * 2**30


def _size(n: int) -> str:
    # GiB for what this is about (big models); MiB keeps a small limit from reading "0.0 GiB"
    return f"{n / 2**30:,.1f} GiB" if n >= 2**30 else f"{n / 2**20:,.1f} MiB"
