"""Load balancing between ranks (Equalizer's load equalizer across nodes), for a flat root compound.

The case run across ranks: the root compound is ``2d`` or ``db`` and each of its children is one
task on a rank of its own (every rank's part is of kind ``task``: it renders in-process). Rank 0
holds a :class:`RankBalancer`: the engine's ``balance.load.LoadEqualizer`` over the global plan
(``balance.load.equalizer_for``, the same one an engine attaches to its compound tree), fed each
frame with every task's rank's render time (``Status.render_s``: the rank's part rendered and
placed, its busy time, no waits; the first frame's, which time every rank's start-up, are left
out). The next frame's shares go to every rank with that frame's ``Frame`` command
(``Frame.shares``: every task's share, None while nothing moved; the command's fixed JSON buffer
holds the shares of the most tasks a config may have, ``decomp.reading.HARD_MAX_WORKERS``), and
each rank applies its task's share before rendering (``PartRenderer.apply_shares``). A ``db``
split sits on a kd-tree leaf start, and every rank loads the whole model (and its renderer uploads
the whole tree), so any range it is given is one ``render_frame`` draws. A rank's image stays the
whole frame at depth-min, so the compositing between ranks is unchanged.

What else a config asks to balance is refused in one line by :func:`check_rank_balance` (called
from ``cluster.launch.check_cluster_config``), saying what is supported: nested compounds, several
tasks on one rank (a local engine part), the tile queue.
"""

from __future__ import annotations

import numpy as np

SUPPORTED = (
    "balance.mode = 'load' moves shares between ranks only for a flat '2d' or 'db' root compound "
    "whose children are each one task on its own rank"
)
"""What the refusals say is supported."""


def check_rank_balance(config) -> None:
    """Refuse, as a one-line ``ValueError`` naming the file and key, a balance the ranks do not run
    (see the module docstring); nothing for a config whose compounds do not balance."""
    from parrender.cluster.config import task_nodes
    from parrender.decomp.nodes import CompoundSpec, TaskSpec

    source, root = config.source, config.compound
    if config.balance.mode == "tiles":
        raise ValueError(f"{source}: balance.mode: the tile queue does not run across ranks; {SUPPORTED}")
    if not config.balances():
        return
    where = (
        "compound.balance.mode"
        if isinstance(root, CompoundSpec) and root.balance is not None
        else "balance.mode"
    )
    if not isinstance(root, CompoundSpec) or root.mode not in ("2d", "db"):
        kind = "a single task" if not isinstance(root, CompoundSpec) else f"a {root.mode!r} compound"
        raise ValueError(f"{source}: {where}: the root is {kind}; {SUPPORTED}")
    for i, child in enumerate(root.children):
        if not isinstance(child, TaskSpec):
            raise ValueError(
                f"{source}: compound.children[{i}]: a nested compound is not balanced across ranks; "
                f"{SUPPORTED}"
            )
    seen: dict[int, int] = {}
    for i, node in enumerate(task_nodes(root)):
        if node.rank in seen:
            raise ValueError(
                f"{source}: compound.children[{i}].node: rank {node.rank} also runs "
                f"compound.children[{seen[node.rank]}] (a local engine part is not balanced across "
                f"ranks); {SUPPORTED}"
            )
        seen[node.rank] = i


class RankBalancer:
    """Rank 0's equalizer of the ranks' tasks (see the module docstring).

    ``plan``: the global plan; ``ranks[t]``: the rank task ``t`` runs on; ``tree``: the model's
    kd-tree (its leaf starts are where a ``db`` split may sit). ``shares`` are the current ones
    (the next frame's); :meth:`observe` moves them from one frame's render times (except the
    first frame's: a task part makes its context and uploads the model then, ``cluster.part``);
    :meth:`take` hands them out once after each move (None while they stay).
    """

    def __init__(self, config, plan, ranks, tree):
        from parrender.balance.load import equalizer_for

        self.ranks = tuple(ranks)
        self.equalizer = equalizer_for(config, plan, tree)
        if self.equalizer is None:
            raise ValueError(f"{config.source}: nothing to balance")
        self._sent = self.equalizer.shares
        self.observed = 0  # frames whose times reached observe, the first one included

    @property
    def shares(self):
        """Every task's share for the next frame, in plan order."""
        return self.equalizer.shares

    def busy(self, render_s: dict[int, float]) -> list[float]:
        """Each task's busy seconds: the render time of its rank (``render_s[rank]``)."""
        return [float(render_s[r]) for r in self.ranks]

    def observe(self, render_s: dict[int, float]) -> None:
        """One frame's render seconds per rank, rendered with the shares :meth:`take` last gave."""
        self.observed += 1
        if self.observed > 1:  # the first frame timed every rank's start-up, not its share
            self.equalizer.observe(self.busy(render_s))

    def take(self):
        """The shares to send with the next frame, or None when they are those sent last."""
        shares = self.equalizer.shares
        if shares == self._sent:
            return None
        self._sent = shares
        return shares


def imbalance(render_s) -> float | None:
    """A frame's render-time imbalance between the ranks ``render_s`` lists (those with a part to
    render): the slowest over the mean (1 is even; None without a time)."""
    times = np.asarray([t for t in render_s if t is not None], dtype=np.float64)
    if not len(times) or times.mean() <= 0.0:
        return None
    return float(times.max() / times.mean())


def share_json(share) -> dict:
    """A share as its JSON record (viewport, DB range)."""
    return {"viewport": list(share.viewport), "db_range": list(share.db_range)}


def balancer_for(config, setup) -> RankBalancer | None:
    """Rank 0's balancer of a started rank (``cluster.launch.ClusterSetup``), None on the other ranks
    or when no compound of ``config`` balances."""
    if setup.comm.rank != 0 or not config.balances():
        return None
    return RankBalancer(config, setup.plan, setup.ranks, setup.model.tree)
