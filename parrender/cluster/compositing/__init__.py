"""Compositing between ranks (IceT's strategies): ``STRATEGIES[name].composite(comm, RankImage(...))``.

``base`` holds the shared types (``RankImage``, ``CompositeStats``, ``Schedule``, ``Strategy``), one
module per strategy (``direct_send``, ``binary_swap``, ``radix_k``), ``exchange`` the one executor of
their schedules, ``lossy`` the JPEG gather, ``registry`` the names.
"""

from parrender.cluster.compositing.base import Strategy
from parrender.cluster.compositing.image import CompositeStats, RankImage, roi_of
from parrender.cluster.compositing.registry import DEFAULT_STRATEGY, STRATEGIES
from parrender.cluster.compositing.schedule import Group, Schedule

__all__ = [
    "DEFAULT_STRATEGY",
    "STRATEGIES",
    "CompositeStats",
    "Group",
    "RankImage",
    "Schedule",
    "Strategy",
    "roi_of",
]
