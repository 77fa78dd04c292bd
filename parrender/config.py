"""Decomposition configs: TOML files loaded into validated, frozen dataclasses.

A config says *who renders what* (the compound tree, after Equalizer) and a few engine settings;
*how* a task is rendered lives in ``render.renderer.RenderSettings``. Example::

    name = "db-2"
    [output]
    size = [1280, 720]
    [engine]
    compositing = "direct-send"
    [compound]
    mode = "db"
    workers = 2

``[engine]`` keys: ``compositing`` (``serial`` | ``direct-send``), ``frame_timeout_s``,
``startup_timeout_s``, ``lp_num_threads`` (an integer or ``"auto"``), ``on_worker_failure`` and
``max_restarts``: under ``"fail"`` (the default) a worker that dies, hangs past the frame timeout (the
first frame, still start-up, has the start-up timeout: a fresh install compiles the workers' kernels
in it) or reports an error raises ``WorkerError``; under ``"restart"`` the engine replaces it and redoes its
part of the frame, at most ``max_restarts`` times (default 3) over the engine's life.
Frame-level speed/accuracy knobs: ``depth_transfer`` (``"float32"``, the default, or ``"unorm16"``:
DB workers hand their depth to compositing quantised to 16 bits, half the bytes),
``resolution_scale`` (in (0, 1], default 1: the workers render at ``round(scale * size)``, at least
1 pixel, and the result is upscaled to the output size, Equalizer's DFR) and ``upscale_filter``
(``"bilinear"``, the default, or ``"nearest"``).

``[render]`` keys pin render settings (see ``render.renderer.RenderSettings``): ``shading``,
``depth_format``, ``backface_cull``, ``draw_mode``, and the speed-vs-accuracy knobs
``position_format`` (``float32`` | ``unorm16``), ``normal_format`` (``float32`` | ``oct16`` |
``oct8``), ``min_leaf_pixels`` (a number in [0, 16384]; 0 keeps every leaf), ``lod_error`` (pixels
in [0, 16384]: the detail cut, ``render.culling.LodCut``; 0 draws full detail), ``readback``
(``direct`` | ``pbo``), ``draw_order`` (``front-to-back`` | ``tree``) and ``cull_closed`` (a boolean).
Both knob lists, their choices and ranges come from ``parrender.knobs``.

A compound has a ``mode`` (``2d``, ``db`` or ``eye``) and either ``workers = N`` (an even split
over N worker tasks) or a ``[[...children]]`` array whose entries are worker tasks (no ``mode``)
or nested compounds. Children of a ``2d`` compound may give ``viewport = [x, y, w, h]`` as
fractions of the parent's rectangle (y from the top); children of a ``db`` compound may give
``range = [start, end]`` within the parent's range; children of an ``eye`` compound give
``eye = "left" | "right"``. Explicit values must be given for all children or for none. Each mode
is a module of ``decomp/modes`` that reads and checks its own keys (``decomp.reading``).

``[balance]`` attaches a load equalizer to every ``2d`` and ``db`` compound of the tree, nested
ones included (``BalanceSettings``). Any compound may carry its own table (``[compound.balance]``,
``balance = {...}`` in a ``[[compound.children]]`` entry), read into ``CompoundSpec.balance``: its
keys override those of its nearest ancestor's table (the top-level ``[balance]`` at the root), its
``usage`` weighs its own workers (one weight each) and the DFR keys stay top-level only;
``Config.with_balance_mode`` (``--balance MODE``) sets the mode of every table. Keys: ``mode`` (``"none"`` |
``"load"`` | ``"tiles"``: the tile queue, ``balance.tiles``, top-level only, with ``tile_size = [w, h]``
for a ``2d`` root and ``leaves_per_chunk`` for a ``db`` root),
``damping`` in [0, 1] (default 0.5), ``boundary`` (an integer >= 1: pixels for ``2d``, kd-tree
leaves for ``db``; default 1), ``resistance`` (same units, default 0) and ``usage`` (one positive
weight per worker). ``target_fps`` (a positive finite number; absent: off) turns on dynamic frame
resolution: every frame's resolution scale follows ``balance.dfr`` toward that rate, between
``min_scale`` and ``[engine] resolution_scale`` (the first frame's scale), stepped with
``dfr_damping``. It works with any compound and with or without ``mode = "load"``.

A **cluster config** (``[cluster]``, or any ``node = R`` key on a compound or task) runs its parts
on MPI ranks (``parrender.cluster``): ``[cluster]`` keys ``compositing`` (the strategy between
ranks), ``k`` (radix-k's radix), ``interlace`` (IceT's image interlacing, a boolean) and
``frame_timeout_s`` (``ClusterSettings``).

Every error is a ``ConfigError`` naming the file and the key path.
"""

from __future__ import annotations

import dataclasses
import math
import os
import stat
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from parrender import knobs
from parrender.balance import dfr, tiles
from parrender.balance.load import BALANCED_MODES
from parrender.decomp.modes.base import join_path
from parrender.decomp.nodes import CompoundSpec, TaskSpec, count_tasks, names_nodes
from parrender.decomp.reading import HARD_MAX_WORKERS, read_compound
from parrender.errors import ConfigError
from parrender.mesh.budget import available_memory_bytes
from parrender.text import printable

COMPOSITING = ("serial", "direct-send")
"""The compositing strategies a config may name (``[engine] compositing``);
``parallel.compositing.registry.STRATEGIES`` implements exactly these (tests/test_architecture.py)."""

EYE_LAYOUTS = ("side-by-side", "anaglyph")
FAILURE_POLICIES = ("fail", "restart")
BALANCE_MODES = ("none", "load", "tiles")

MEMORY_PER_WORKER_BYTES = 160 * 2**20
"""Rough resident cost of one worker (Python, numpy, numba, an llvmpipe context) used to cap the count."""

MAX_CONFIG_BYTES = 1 << 20
"""Largest config file read: the shipped ones are a few hundred bytes; a path to a device or a huge
file is refused instead of read into memory."""


def _finite_number(value: Any) -> bool:
    # math.isfinite(int) converts to float and raises OverflowError beyond ~1.8e308; such an int is
    # no usable number either, so it counts as not finite
    if isinstance(value, int):
        return abs(value) <= sys.float_info.max
    return math.isfinite(value)


@dataclass(frozen=True)
class EngineSettings:
    """How the engine runs its workers; the frame-level knobs (``knobs.ENGINE_KNOBS``) are checked on creation."""

    compositing: str = "direct-send"
    frame_timeout_s: float = 30.0
    startup_timeout_s: float = 120.0
    on_worker_failure: str = "fail"  # "fail": raise WorkerError; "restart": replace the worker, redo its part
    max_restarts: int = 3  # restarts one engine may make before a failure raises anyway
    lp_num_threads: int | None = None  # None: derived from the cores and the worker count
    depth_transfer: str = knobs.BY_NAME["depth_transfer"].default
    resolution_scale: float = knobs.BY_NAME["resolution_scale"].default
    upscale_filter: str = knobs.BY_NAME["upscale_filter"].default
    color_transfer: str = knobs.BY_NAME["color_transfer"].default  # between MPI ranks (parrender.cluster)

    def __post_init__(self) -> None:
        # a config built in code is held to the same rule as a file
        knobs.check_fields(self, knobs.ENGINE_KNOBS, ConfigError, f"{knobs.ENGINE}.")


@dataclass(frozen=True)
class BalanceSettings:
    """The compounds' equalizers (``[balance]``), after Equalizer's load equalizer.

    ``mode``: ``"none"`` keeps the plan's shares; ``"load"`` moves them every frame from the last
    frame's per-worker busy time (``balance.load``). ``damping`` in [0, 1]: how much of the old
    split each move keeps (0 jumps to the measured split, 1 never moves; Equalizer's default 0.5).
    ``boundary``: splits sit on multiples of this many units, pixels for ``2d`` and kd-tree leaves
    for ``db``. ``resistance``: a split that would move by fewer units than this stays (reused
    culling, no flicker between neighbouring pixels). ``usage``: one positive weight per worker,
    the share of the work it is meant to take relative to the others (None: all equal).
    """

    mode: str = "none"
    damping: float = 0.5
    boundary: int = 1
    resistance: float = 0.0
    usage: tuple[float, ...] | None = None
    target_fps: float | None = None
    dfr_damping: float = dfr.DEFAULT_DAMPING
    min_scale: float = dfr.DEFAULT_MIN_SCALE
    tile_size: tuple[int, int] = tiles.DEFAULT_TILE_SIZE
    leaves_per_chunk: int = tiles.DEFAULT_LEAVES_PER_CHUNK

    def __post_init__(self) -> None:
        # a config built in code is held to the same rules as a file
        for key in TILE_KEYS:
            object.__setattr__(self, key, _tile_check(key, getattr(self, key)))
        for key, value in ((k, getattr(self, k)) for k in DFR_KEYS):
            if key != "target_fps" or value is not None:
                object.__setattr__(self, key, _dfr_check(key, value))
        if self.mode not in BALANCE_MODES:
            raise ConfigError(
                f"balance.mode: must be one of {', '.join(repr(m) for m in BALANCE_MODES)}, got {self.mode!r}"
            )
        if isinstance(self.damping, bool) or not (
            isinstance(self.damping, (int, float)) and 0.0 <= self.damping <= 1.0
        ):
            raise ConfigError(f"balance.damping: must be in [0, 1], got {self.damping!r}")
        if (
            isinstance(self.boundary, bool)
            or not isinstance(self.boundary, int)
            or not 1 <= self.boundary <= MAX_BALANCE_BOUNDARY
        ):
            raise ConfigError(
                f"balance.boundary: must be an integer in [1, {MAX_BALANCE_BOUNDARY}], got {self.boundary!r}"
            )
        if isinstance(self.resistance, bool) or not (
            isinstance(self.resistance, (int, float)) and 0.0 <= self.resistance <= MAX_BALANCE_BOUNDARY
        ):
            raise ConfigError(
                f"balance.resistance: must be in [0, {MAX_BALANCE_BOUNDARY}], got {self.resistance!r}"
            )
        if self.usage is not None and not (
            self.usage
            and all(
                isinstance(u, (int, float)) and not isinstance(u, bool) and 0 < u <= MAX_USAGE_WEIGHT
                for u in self.usage
            )
        ):
            raise ConfigError(
                f"balance.usage: must be a list of positive numbers up to {MAX_USAGE_WEIGHT:g}, got {self.usage!r}"
            )


MAX_USAGE_WEIGHT = 1e6
"""Largest ``[balance] usage`` weight: the weights are summed, so unbounded ones overflow to inf."""
MAX_BALANCE_BOUNDARY = 16384
"""Largest ``boundary`` and ``resistance``: the largest output side, in pixels."""

TILE_KEYS = ("tile_size", "leaves_per_chunk")
"""The ``[balance]`` keys of the tile queue (``mode = "tiles"``; the bench JSON shows them only then):
``tile_size = [w, h]`` pixels for ``2d``, ``leaves_per_chunk`` kd-tree leaves for ``db``."""

DFR_KEYS = ("target_fps", "dfr_damping", "min_scale")
"""The ``[balance]`` keys of dynamic frame resolution (``BalanceSettings``; the bench JSON shows them
only when ``target_fps`` turns it on)."""

NODE_BALANCE_KEYS = {f.name for f in dataclasses.fields(BalanceSettings)} - set(DFR_KEYS)
"""The keys a compound's own balance table takes: the equalizer's (the DFR keys are the frame's)."""


def _dfr_check(key: str, value) -> float:
    """``value`` of the DFR key ``key`` checked by the controller's own rule; a ``ConfigError`` naming the key."""
    check = {
        "target_fps": dfr.check_target_fps,
        "dfr_damping": dfr.check_damping,
        "min_scale": dfr.check_min_scale,
    }[key]
    try:
        return check(value)
    except ValueError as exc:
        raise ConfigError(f"balance.{key}: {exc}") from None


def _tile_check(key: str, value):
    """``value`` of the tile-queue key ``key`` checked by ``balance.tiles``' rule; a ``ConfigError`` naming the key."""
    check = {"tile_size": tiles.check_tile_size, "leaves_per_chunk": tiles.check_leaves_per_chunk}[key]
    try:
        return check(value)
    except ValueError as exc:
        raise ConfigError(f"balance.{key}: {exc}") from None


def _check_overrides(self) -> None:
    knobs.check_fields(self, knobs.RENDER_KNOBS, ConfigError, f"{knobs.RENDER}.")


def _apply_overrides(self, settings):
    """``settings`` (a ``RenderSettings``) with every pinned value replacing its own."""
    pinned = {k: v for k, v in dataclasses.asdict(self).items() if v is not None}
    return dataclasses.replace(settings, **pinned) if pinned else settings


RenderOverrides = dataclasses.make_dataclass(
    "RenderOverrides",
    [(k.name, f"{type(k.default).__name__} | None", field(default=None)) for k in knobs.RENDER_KNOBS],
    frozen=True,
    namespace={
        "__doc__": "The render knobs a config pins (``[render]``): one optional field per render knob "
                   "of ``knobs.KNOBS``; None leaves the renderer's default (or the command line's choice).",
        "__post_init__": _check_overrides,
        "apply": _apply_overrides,
        "__module__": __name__,  # pickles by name (make_dataclass's module= needs Python 3.12)
    },
)  # fmt: skip


@dataclass(frozen=True)
class ClusterSettings:
    """A cluster config's ``[cluster]`` table (``parrender.cluster`` runs it over MPI ranks).

    ``compositing``: the strategy between ranks (a name of ``cluster.compositing``'s registry, checked
    when the ranks start, since nothing below ``cluster`` imports it; None: its default, radix-k);
    ``k``: radix-k's radix (IceT's default 8); ``interlace``: IceT's image interlacing (the strategy
    cuts its pieces from the rows in bit-reversed order, so each rank's piece holds an even share of
    the geometry; the same frame); ``frame_timeout_s``: how long a rank waits for another before the
    run is aborted naming the late rank (MPI detects no failure).
    """

    compositing: str | None = None
    k: int = 8
    interlace: bool = False
    frame_timeout_s: float = 60.0


CLUSTER_MAX_K = 1024


def _read_cluster(reader: _Reader, raw: Any) -> ClusterSettings:
    """``[cluster]``: every problem names the file and the key."""
    table = reader.table(raw, "cluster", {f.name for f in dataclasses.fields(ClusterSettings)})
    compositing = table.get("compositing")
    if compositing is not None and (not isinstance(compositing, str) or not compositing):
        raise reader.fail("cluster.compositing", f"must be a strategy name, got {compositing!r}")
    return ClusterSettings(
        compositing=compositing,
        k=reader.integer(table, "k", "cluster", ClusterSettings.k, 2, CLUSTER_MAX_K),
        interlace=reader.boolean(table, "interlace", "cluster", ClusterSettings.interlace),
        frame_timeout_s=reader.number(
            table, "frame_timeout_s", "cluster", ClusterSettings.frame_timeout_s, 0.1, 3600.0
        ),
    )


@dataclass(frozen=True)
class Config:
    """A validated decomposition config."""

    name: str
    compound: CompoundSpec | TaskSpec
    size: tuple[int, int] | None = None
    eye_layout: str = "side-by-side"
    eye_base: float = 0.05
    engine: EngineSettings = field(default_factory=EngineSettings)
    render: RenderOverrides = field(default_factory=RenderOverrides)
    balance: BalanceSettings = field(default_factory=BalanceSettings)
    source: str = "<memory>"
    cluster: ClusterSettings | None = None  # a cluster config's [cluster] (MPI ranks; None: one machine)

    def __post_init__(self) -> None:
        if self.balance.target_fps is not None and self.balance.min_scale > self.engine.resolution_scale:
            # resolution_scale is DFR's largest scale: a range from above it to below it is empty
            raise ConfigError(
                f"{self.source}: balance.min_scale: {self.balance.min_scale:g} is above "
                f"engine.resolution_scale {self.engine.resolution_scale:g}, DFR's largest scale"
            )
        # here and not in the reader, so that a --balance flag replacing the mode is checked too
        for path, own in self.node_balance_tables():
            if own.mode == "tiles" and self.balance.mode != "tiles":
                raise ConfigError(
                    f"{self.source}: {path}.balance.mode: the tile queue cuts the root compound: "
                    "set mode = 'tiles' in the top-level [balance] table"
                )
        if self.balance.mode == "none":
            return
        if not _has_balanced_compound(self.compound):
            raise ConfigError(
                f"{self.source}: balance.mode: {self.balance.mode!r} balances "
                f"{' and '.join(repr(m) for m in BALANCED_MODES)} compounds, and this config has none"
            )
        if self.balance.mode == "tiles" and not _tile_queue_root(self.compound):
            raise ConfigError(
                f"{self.source}: balance.mode: 'tiles' cuts the root compound, which must be "
                f"{' or '.join(repr(m) for m in tiles.TILE_MODES)} with two or more worker children "
                "(no nested compounds)"
            )
        if self.balance.usage is not None and len(self.balance.usage) != self.worker_count():
            raise ConfigError(
                f"{self.source}: balance.usage: {len(self.balance.usage)} weights for "
                f"{self.worker_count()} workers"
            )

    def worker_count(self) -> int:
        """Number of worker processes the compound tree needs."""
        return count_tasks(self.compound)

    def node_balance_tables(self) -> list[tuple[str, BalanceSettings]]:
        """(key path, settings) of every compound that carries its own balance table, in tree order."""

        def walk(node, path: str) -> list:
            if not isinstance(node, CompoundSpec):
                return []
            own = [(path, node.balance)] if node.balance is not None else []
            return own + [t for i, c in enumerate(node.children) for t in walk(c, f"{path}.children[{i}]")]

        return walk(self.compound, "compound")

    def with_balance_mode(self, mode: str) -> Config:
        """This config with every compound balanced by ``mode``: the top-level ``[balance]`` and each
        compound's own table (``--balance MODE`` overrides all nodes); their other keys stay."""
        if mode not in BALANCE_MODES:
            raise ConfigError(
                f"{self.source}: balance.mode: must be one of "
                f"{', '.join(repr(m) for m in BALANCE_MODES)}, got {mode!r}"
            )

        def walk(node):
            if not isinstance(node, CompoundSpec):
                return node
            own = node.balance if node.balance is None else dataclasses.replace(node.balance, mode=mode)
            return dataclasses.replace(node, children=tuple(walk(c) for c in node.children), balance=own)

        return dataclasses.replace(
            self, balance=dataclasses.replace(self.balance, mode=mode), compound=walk(self.compound)
        )

    def balances(self) -> bool:
        """Whether any compound's equalizer moves its split (a mode other than ``"none"``, its own or inherited)."""

        def walk(node, settings: BalanceSettings) -> bool:
            if not isinstance(node, CompoundSpec):
                return False
            settings = settings if node.balance is None else node.balance
            here = settings.mode != "none" and node.mode in BALANCED_MODES and len(node.children) > 1
            return here or any(walk(c, settings) for c in node.children)

        return walk(self.compound, self.balance)


def _has_balanced_compound(node: CompoundSpec | TaskSpec) -> bool:
    """Whether a compound the load equalizer can split lies in the tree under ``node``."""
    return isinstance(node, CompoundSpec) and (
        (node.mode in BALANCED_MODES and len(node.children) > 1)
        or any(_has_balanced_compound(c) for c in node.children)
    )


def _tile_queue_root(node: CompoundSpec | TaskSpec) -> bool:
    """Whether the tile queue can cut ``node``: a ``2d`` or ``db`` compound of two or more worker tasks."""
    return (
        isinstance(node, CompoundSpec)
        and node.mode in tiles.TILE_MODES
        and len(node.children) > 1
        and all(isinstance(c, TaskSpec) for c in node.children)
    )


def max_workers() -> int:
    """How many workers this machine can start: bounded by available memory and a hard cap."""
    return max(1, min(HARD_MAX_WORKERS, int(available_memory_bytes() // MEMORY_PER_WORKER_BYTES)))


class _Reader:
    """Walks a parsed TOML table, checking keys and types, and names the key path on errors."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, path: str, message: str) -> ConfigError:
        return ConfigError(f"{self.source}: {path}: {message}" if path else f"{self.source}: {message}")

    def table(self, value: Any, path: str, allowed: set[str]) -> dict:
        if not isinstance(value, dict):
            raise self.fail(path, f"expected a table, got {type(value).__name__}")
        unknown = sorted(set(value) - allowed)
        if unknown:
            raise self.fail(
                join_path(path, unknown[0]), f"unknown key (allowed: {', '.join(sorted(allowed))})"
            )
        return value

    def choice(
        self, table: dict, key: str, path: str, choices: tuple[str, ...], default: str | None
    ) -> str | None:
        if key not in table:
            return default
        value = table[key]
        if not isinstance(value, str) or value not in choices:
            raise self.fail(
                join_path(path, key), f"must be one of {', '.join(repr(c) for c in choices)}, got {value!r}"
            )
        return value

    def knob_values(self, table: dict, entries: tuple[knobs.Knob, ...]) -> dict:
        """The values ``table`` gives for the knobs ``entries``, each checked by its registry entry."""
        values = {}
        for knob in entries:
            if knob.name in table:
                try:
                    values[knob.name] = knob.check(table[knob.name])
                except ValueError as exc:
                    raise self.fail(knob.key, str(exc)) from None
        return values

    def boolean(self, table: dict, key: str, path: str, default: bool) -> bool:
        if key not in table:
            return default
        value = table[key]
        if not isinstance(value, bool):
            raise self.fail(join_path(path, key), f"must be true or false, got {value!r}")
        return value

    def number(
        self, table: dict, key: str, path: str, default: float | None, lo: float, hi: float
    ) -> float | None:
        if key not in table:
            return default
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not _finite_number(value):
            raise self.fail(join_path(path, key), f"must be a finite number, got {value!r}")
        if not lo <= value <= hi:
            raise self.fail(join_path(path, key), f"must be in [{lo}, {hi}], got {value!r}")
        return float(value)

    def integer(self, table: dict, key: str, path: str, default: int | None, lo: int, hi: int) -> int | None:
        if key not in table:
            return default
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(join_path(path, key), f"must be an integer, got {value!r}")
        if not lo <= value <= hi:
            raise self.fail(join_path(path, key), f"must be in [{lo}, {hi}], got {value}")
        return value

    def numbers(
        self, table: dict, key: str, path: str, count: int, lo: float, hi: float
    ) -> tuple[float, ...] | None:
        if key not in table:
            return None
        value = table[key]
        where = join_path(path, key)
        if not isinstance(value, list) or len(value) != count:
            raise self.fail(where, f"must be a list of {count} numbers, got {value!r}")
        out = []
        for item in value:
            if isinstance(item, bool) or not isinstance(item, (int, float)) or not _finite_number(item):
                raise self.fail(where, f"must hold finite numbers, got {item!r}")
            if not lo <= item <= hi:
                raise self.fail(where, f"values must be in [{lo}, {hi}], got {item!r}")
            out.append(float(item))
        return tuple(out)


_TOP_KEYS = {"name", "description", "output", "engine", "render", "balance", "compound", "cluster"}


def parse_config(data: dict, source: str = "<memory>") -> Config:
    """Validate an already-parsed TOML document into a ``Config``."""
    reader = _Reader(source)
    top = reader.table(data, "", _TOP_KEYS)
    name = top.get("name", Path(source).stem if source != "<memory>" else "config")
    if not isinstance(name, str) or not name:
        raise reader.fail("name", "must be a non-empty string")
    name = printable(name, 200)  # echoed in tables, reports and file names: no escape codes or newlines
    if "description" in top and not isinstance(top["description"], str):
        raise reader.fail("description", "must be a string")

    output = reader.table(top.get("output", {}), "output", {"size", "eye_layout", "eye_base"})
    size = None
    if "size" in output:
        raw = output["size"]
        if not (
            isinstance(raw, list)
            and len(raw) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) for v in raw)
        ):
            raise reader.fail("output.size", f"must be [width, height] integers, got {raw!r}")
        if not (1 <= raw[0] <= 16384 and 1 <= raw[1] <= 16384):
            raise reader.fail("output.size", f"width and height must be in [1, 16384], got {raw!r}")
        size = (raw[0], raw[1])
    eye_layout = reader.choice(output, "eye_layout", "output", EYE_LAYOUTS, "side-by-side")
    eye_base = reader.number(output, "eye_base", "output", 0.05, 0.0, 10.0)

    engine_keys = {k.name for k in knobs.ENGINE_KNOBS}
    raw_engine = reader.table(
        top.get("engine", {}), "engine",
        {"compositing", "frame_timeout_s", "startup_timeout_s", "on_worker_failure", "max_restarts",
         "lp_num_threads"} | engine_keys,
    )  # fmt: skip
    lp = raw_engine.get("lp_num_threads", "auto")
    if lp == "auto":
        lp_threads = None
    else:
        lp_threads = reader.integer(raw_engine, "lp_num_threads", "engine", None, 0, 256)
    engine = EngineSettings(
        compositing=reader.choice(
            raw_engine, "compositing", "engine", COMPOSITING, EngineSettings.compositing
        ),
        frame_timeout_s=reader.number(
            raw_engine, "frame_timeout_s", "engine", EngineSettings.frame_timeout_s, 0.01, 3600.0
        ),
        startup_timeout_s=reader.number(
            raw_engine, "startup_timeout_s", "engine", EngineSettings.startup_timeout_s, 1.0, 3600.0
        ),
        on_worker_failure=reader.choice(
            raw_engine, "on_worker_failure", "engine", FAILURE_POLICIES, EngineSettings.on_worker_failure
        ),
        max_restarts=reader.integer(
            raw_engine, "max_restarts", "engine", EngineSettings.max_restarts, 0, 1000
        ),
        lp_num_threads=lp_threads,
        **reader.knob_values(raw_engine, knobs.ENGINE_KNOBS),
    )
    raw_render = reader.table(top.get("render", {}), "render", {k.name for k in knobs.RENDER_KNOBS})
    render = RenderOverrides(**reader.knob_values(raw_render, knobs.RENDER_KNOBS))

    balance = _read_balance(reader, top.get("balance", {}))

    if "compound" not in top:
        raise reader.fail("compound", "missing: every config needs a [compound] table")
    compound = _attach_balance(reader, top["compound"], read_compound(reader, top["compound"]), balance)
    # node keys alone make a cluster config too (with the [cluster] defaults): see cluster.config
    cluster = (
        _read_cluster(reader, top["cluster"])
        if "cluster" in top
        else (ClusterSettings() if names_nodes(compound) else None)
    )
    config = Config(
        name=name, compound=compound, size=size, eye_layout=eye_layout, eye_base=eye_base,
        engine=engine, render=render, balance=balance, source=source, cluster=cluster,
    )  # fmt: skip
    workers = config.worker_count()
    limit = max_workers()
    if workers > limit:
        raise reader.fail("compound", f"needs {workers} workers, but this machine can start at most {limit}")
    return config


def _read_balance(
    reader: _Reader,
    raw: Any,
    path: str = "balance",
    inherited: BalanceSettings | None = None,
    tasks: int | None = None,
) -> BalanceSettings:
    """A balance table at ``path``: the top-level ``[balance]`` (``inherited`` None: the defaults), or a
    compound's own (``inherited``: the settings it inherits, ``tasks``: how many workers it holds, the
    length its ``usage`` must have). Types and ranges are checked here, so each error names the file
    and the key path. A compound's table holds the equalizer's keys only (``NODE_BALANCE_KEYS``):
    the DFR keys steer the whole frame's resolution."""
    node = inherited is not None
    allowed = NODE_BALANCE_KEYS if node else {f.name for f in dataclasses.fields(BalanceSettings)}
    if node and isinstance(raw, dict):
        for key in DFR_KEYS:
            if key in raw:
                raise reader.fail(
                    join_path(path, key),
                    "DFR sets the whole frame's resolution: give it in the top-level [balance] table",
                )
    table = reader.table(raw, path, allowed)
    # a compound's usage weighs its own workers: the list it inherits counts another set of workers
    defaults = BalanceSettings() if not node else dataclasses.replace(inherited, usage=None)
    usage = None
    if "usage" in table:
        where = join_path(path, "usage")
        value = table["usage"]
        if not isinstance(value, list) or not value:
            raise reader.fail(where, f"must be a list of positive numbers, one per worker, got {value!r}")
        usage = reader.numbers(table, "usage", path, len(value), 0.0, MAX_USAGE_WEIGHT)
        if min(usage) <= 0:
            raise reader.fail(where, f"weights must be positive, got {list(usage)}")
        if tasks is not None and len(usage) != tasks:
            raise reader.fail(where, f"{len(usage)} weights for the {tasks} workers of this compound")
    return dataclasses.replace(
        defaults,
        mode=reader.choice(table, "mode", path, BALANCE_MODES, defaults.mode),
        damping=reader.number(table, "damping", path, defaults.damping, 0.0, 1.0),
        boundary=reader.integer(table, "boundary", path, defaults.boundary, 1, MAX_BALANCE_BOUNDARY),
        resistance=reader.number(table, "resistance", path, defaults.resistance, 0.0, MAX_BALANCE_BOUNDARY),
        usage=usage,
        **{key: _read_dfr(reader, table, key) for key in DFR_KEYS + TILE_KEYS if key in table},
    )


def _attach_balance(
    reader: _Reader,
    raw: Any,
    node: CompoundSpec | TaskSpec,
    inherited: BalanceSettings,
    path: str = "compound",
) -> CompoundSpec | TaskSpec:
    """``node`` (read from the ``[compound]`` table ``raw``) with every compound's own ``balance``
    table read into its ``balance`` field, inheriting from its nearest ancestor's (the top-level
    ``[balance]`` at the root). ``read_compound`` has checked that only compounds carry one."""
    if not isinstance(node, CompoundSpec):
        return node
    own = None
    if "balance" in raw:
        own = _read_balance(reader, raw["balance"], join_path(path, "balance"), inherited, count_tasks(node))
        if own.mode != "none" and not _has_balanced_compound(node):
            raise reader.fail(
                join_path(join_path(path, "balance"), "mode"),
                f"{own.mode!r} balances {' and '.join(repr(m) for m in BALANCED_MODES)} compounds "
                "of two or more children, and this compound has none",
            )
    below = inherited if own is None else own
    raw_children = raw.get("children") if isinstance(raw.get("children"), list) else [{}] * len(node.children)
    children = tuple(
        _attach_balance(reader, r, c, below, join_path(join_path(path, "children"), i))
        for i, (r, c) in enumerate(zip(raw_children, node.children))
    )
    if own is None and children == node.children:
        return node
    return dataclasses.replace(node, children=children, balance=own)


def _read_dfr(reader: _Reader, table: dict, key: str):
    """A DFR or tile-queue key of ``[balance]``, checked by its module's rule; the error names the file and the key."""
    try:
        return (_tile_check if key in TILE_KEYS else _dfr_check)(key, table[key])
    except ConfigError as exc:
        raise reader.fail("", str(exc)) from None


def load_config(path: str | Path) -> Config:
    """Read and validate a TOML config file; every problem is a ``ConfigError`` naming the file."""
    path = Path(path)
    try:
        # O_NONBLOCK: opening a FIFO must not wait for a writer (it is then refused as not regular)
        with os.fdopen(os.open(path, os.O_RDONLY | os.O_NONBLOCK), "rb") as f:
            if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
                raise ConfigError(f"{path}: cannot read config: not a regular file")
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config: {exc.strerror or exc}") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{path}: larger than {MAX_CONFIG_BYTES} bytes; not a config")
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except RecursionError:
        raise ConfigError(f"{path}: invalid TOML: arrays or tables nest too deeply") from None
    except ValueError as exc:  # TOMLDecodeError, and int()'s refusal of integers over 4300 digits
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    return parse_config(data, str(path))


def single_config() -> Config:
    """The one-worker config used when no config is given."""
    return Config(name="single", compound=TaskSpec())


def resolve_config(name_or_path: str | Path | None) -> Config:
    """A config by path, or by the name of a shipped one (``db-2`` means the package's ``configs/db-2.toml``).

    A model given where a config goes (``render -c my.ply``) is refused with a line saying where
    models go; ``compare``'s ``-c`` takes several configs, and the models among them count as
    models (``models_among``, applied by ``commands.args.models_given_as_configs``).
    """
    if name_or_path is None:
        return load_config(shipped_config_path("single"))
    if looks_like_model(name_or_path):
        raise ConfigError(
            f"{printable(str(name_or_path))}: a model, not a config: give the model before -c "
            f"(parrender COMMAND MODEL -c CONFIG)"
        )
    path = Path(name_or_path)
    if path.exists() or path.suffix == ".toml" or os.sep in str(name_or_path):
        return load_config(path)
    return load_config(shipped_config_path(str(name_or_path)))


PLY_MAGIC = b"ply"
"""The first bytes of every PLY file (the format's header line)."""
MODEL_SUFFIX = ".ply"


def looks_like_model(value: str | Path) -> bool:
    """True when ``value`` names a model rather than a config: a ``synth:`` spec, a name ending in
    ``.ply`` (whether or not the file exists: the model loader then says it is missing), or an
    existing regular file that starts as a PLY does (``ply`` then a line end)."""
    text = str(value)
    if text.startswith("synth:") or Path(text).suffix.lower() == MODEL_SUFFIX:
        return True
    path = Path(text)
    try:
        if not path.is_file():  # a FIFO or a device is nobody's model: never opened here
            return False
        with path.open("rb") as f:
            head = f.read(len(PLY_MAGIC) + 1)
    except OSError:
        return False
    return head[: len(PLY_MAGIC)] == PLY_MAGIC and head[len(PLY_MAGIC) :] in (b"\n", b"\r")


def models_among(values) -> tuple[list, list]:
    """Split ``-c`` values into ``(configs, models)``: ``compare -c db-2 2d-2 my.ply`` means the
    configs db-2 and 2d-2 and the model my.ply (``looks_like_model``)."""
    configs, models = [], []
    for value in values:
        (models if looks_like_model(value) else configs).append(value)
    return configs, models


SHIPPED_DATA = "configs"
"""The package folder holding the shipped configs (``*.toml``) and, in ``paths/``, the camera paths;
the repository's top-level ``configs`` is a link to it."""


def shipped_data_dir() -> Path:
    """The package's folder of shipped configs and camera paths, found through ``importlib.resources``
    (the same folder for a wheel install and an editable one)."""
    from importlib.resources import files

    folder = files("parrender").joinpath(SHIPPED_DATA)
    # parrender installs as plain files (a wheel unpacks, an editable install points at the source),
    # so the resource is a real folder that Path globbing and os.open can use
    return Path(str(folder))


def shipped_config_dir() -> Path:
    """The folder of shipped configs (``shipped_data_dir``)."""
    return shipped_data_dir()


def shipped_paths_dir() -> Path:
    """The folder of shipped camera paths (``paths/`` of ``shipped_data_dir``)."""
    return shipped_data_dir() / "paths"


def shipped_camera_path(name: str) -> Path:
    """Path of a shipped camera path by name (``fly-past`` means ``paths/fly-past.path``); a
    ``ConfigError`` lists the shipped names when unknown."""
    path = shipped_paths_dir() / f"{name}.path"
    if not path.is_file():
        names = ", ".join(sorted(p.stem for p in shipped_paths_dir().glob("*.path")))
        raise ConfigError(
            f"{printable(name)}: no such camera path file, and not a shipped path (shipped: {names})"
        )
    return path


def shipped_config_path(name: str) -> Path:
    """Path of a shipped config by name; a ConfigError lists the shipped names when unknown."""
    path = shipped_config_dir() / f"{name}.toml"
    if not path.exists():
        names = ", ".join(sorted(p.stem for p in shipped_config_dir().glob("*.toml")))
        raise ConfigError(
            f"{printable(name)}: no such config file, and not a shipped config (shipped: {names})"
        )
    return path
