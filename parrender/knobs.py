"""The knob registry: every render and frame-level engine knob, once.

A knob is a setting a run may change without changing what it renders: a ``RenderSettings`` field
(section ``render``: it applies in the renderer, in-process and in every engine worker) or an
``EngineSettings`` field (section ``engine``: it applies only through the engine). Each entry says
its name (the dataclass field and the config key), its choices or range, its default, its
command-line flag, its help text, and, for the knobs ``trade`` studies, its full-precision value
and the cheaper values it measures. From this table come the command-line flags
(``commands.args``), the validation of ``[render]``/``[engine]`` in a config and of both settings
dataclasses, the fields of a config's ``[render]`` pins (``config.RenderOverrides``), and
``trade``'s settings (``measure.trade``).

Adding a knob: one entry here (with its choices constant if code switches on them), the field in
``RenderSettings`` or ``EngineSettings``, and the code that uses it.

This module imports neither numba nor moderngl: loading a config stays light.
"""

from __future__ import annotations

import abc
import argparse
import math
import numbers
from dataclasses import dataclass
from typing import Any

RENDER = "render"
"""Section of the knobs that are ``RenderSettings`` fields (config table ``[render]``)."""
ENGINE = "engine"
"""Section of the knobs that are ``EngineSettings`` fields (config table ``[engine]``)."""

SHADINGS = ("flat", "gouraud", "phong")
DEPTH_FORMATS = ("depth24", "depth32f")
DRAW_MODES = ("indirect", "base_vertex")
READBACK_MODES = ("direct", "pbo")
DRAW_ORDERS = ("front-to-back", "tree")
POSITION_FORMATS = ("float32", "unorm16")
NORMAL_FORMATS = ("float32", "oct16", "oct8")
DEPTH_TRANSFERS = ("float32", "unorm16")
UPSCALE_FILTERS = ("bilinear", "nearest")
MAX_AA_SAMPLES = 256
"""Most ``aa`` samples: ``render.samples.MAX_SAMPLES`` (that module needs numpy; this one loads
light; ``tests/test_aa.py`` checks the two agree)."""
JPEG_QUALITY = {"jpeg95": 95, "jpeg85": 85, "jpeg70": 70}
"""The JPEG levels of ``color_transfer``: name -> Pillow quality."""
COLOR_TRANSFERS = ("lossless", *JPEG_QUALITY)
LEAF_UPLOADS = ("all", "range")
MAX_DRAW_BATCHES = 64
MAX_LEAF_BUDGET_MB = 1e6
"""Largest ``leaf_budget_mb``: about 1 TB (the default 0 sizes the budget from the available memory)."""
MAX_LOD_ERROR = 16384.0
"""Largest ``lod_error``: the largest output side (beyond it the coarsest level is drawn anyway)."""
MAX_MIN_LEAF_PIXELS = 16384.0
"""Largest ``min_leaf_pixels``: the largest output side (beyond it every leaf goes anyway)."""


@dataclass(frozen=True)
class Knob(abc.ABC):
    """What every knob has; the subclasses say what values it takes.

    ``full`` is the full-precision value ``trade`` starts every setting from (None: ``trade``
    leaves the knob as the command line and config set it); ``trade`` lists the cheaper
    ``(setting name, value)`` pairs it measures, under the label ``trade_label``.
    """

    name: str
    section: str
    default: Any
    help: str
    full: Any = None
    trade: tuple[tuple[str, Any], ...] = ()
    trade_label: str = ""

    @property
    def flag(self) -> str:
        """The command-line flag: ``--`` and the name with dashes."""
        return "--" + self.name.replace("_", "-")

    @property
    def key(self) -> str:
        """The config key path, ``section.name``."""
        return f"{self.section}.{self.name}"

    @abc.abstractmethod
    def check(self, value: Any) -> Any:
        """``value`` in its canonical type; ``ValueError`` (the reason, without the knob's name) if invalid."""

    @abc.abstractmethod
    def cli_options(self) -> dict:
        """Keyword arguments of ``argparse.add_argument`` for the flag (default None: not given)."""


@dataclass(frozen=True)
class Choice(Knob):
    """A knob that takes one of a few names."""

    choices: tuple[str, ...] = ()

    def check(self, value: Any) -> str:
        """The name itself when it is one of ``choices``."""
        if not isinstance(value, str) or value not in self.choices:
            raise ValueError(f"must be one of {', '.join(repr(c) for c in self.choices)}, got {value!r}")
        return value

    def cli_options(self) -> dict:
        """``choices=`` the names."""
        return {"choices": self.choices, "default": None, "help": self.help}


@dataclass(frozen=True)
class Switch(Knob):
    """A knob that is on or off."""

    def check(self, value: Any) -> bool:
        """``value`` when it is a bool (a config's ``true``/``false``)."""
        if not isinstance(value, bool):
            raise ValueError(f"must be true or false, got {value!r}")
        return value

    def cli_options(self) -> dict:
        """``--flag`` / ``--no-flag``."""
        return {"action": argparse.BooleanOptionalAction, "default": None, "help": self.help}


@dataclass(frozen=True)
class Range(Knob):
    """A knob that takes a finite number in ``[lo, hi]`` (``(lo, hi]`` when ``lo_open``)."""

    lo: float = 0.0
    hi: float = math.inf
    lo_open: bool = False
    metavar: str = "X"

    def describe(self) -> str:
        """The range as people write it: ``(0, 1]``, ``[0, 16384]``."""
        return f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}]"

    def check(self, value: Any) -> float:
        """``value`` as a float when it is a number inside the range (bools and strings are not numbers)."""
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ValueError(f"must be a number in {self.describe()}, got {value!r}")
        # compared before float(): an int past float's range is refused, not an OverflowError
        above_lo = value > self.lo if self.lo_open else value >= self.lo
        if not (above_lo and value <= self.hi):  # NaN fails both
            raise ValueError(f"must be a number in {self.describe()}, got {value!r}")
        return float(value)

    def parse(self, text: str) -> float:
        """argparse type of the flag: the text as a number in range (``ArgumentTypeError`` otherwise)."""
        try:
            return self.check(float(text))
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number in {self.describe()}, got {text!r}") from None

    def cli_options(self) -> dict:
        """``type=`` the range check."""
        return {"type": self.parse, "default": None, "metavar": self.metavar, "help": self.help}


@dataclass(frozen=True)
class Count(Knob):
    """A knob that takes a whole number in ``[lo, hi]``."""

    lo: int = 1
    hi: int = 1
    metavar: str = "N"

    def check(self, value: Any) -> int:
        """``value`` as an int when it is a whole number inside the range (bools and floats are not)."""
        if (
            isinstance(value, bool)
            or not isinstance(value, numbers.Integral)
            or not self.lo <= value <= self.hi
        ):
            raise ValueError(f"must be a whole number from {self.lo} to {self.hi}, got {value!r}")
        return int(value)

    def parse(self, text: str) -> int:
        """argparse type of the flag: the text as a whole number in range (``ArgumentTypeError`` otherwise)."""
        try:
            return self.check(int(text))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be a whole number from {self.lo} to {self.hi}, got {text!r}"
            ) from None

    def cli_options(self) -> dict:
        """``type=`` the range check."""
        return {"type": self.parse, "default": None, "metavar": self.metavar, "help": self.help}


KNOBS: tuple[Knob, ...] = (
    # trade measures the knobs in this order (its table groups them by trade_label)
    Choice("draw_order", RENDER, "front-to-back", choices=DRAW_ORDERS, full="tree",
           trade=(("front to back", "front-to-back"),), trade_label="draw order",
           help="visible leaves nearest first (default: early depth rejection) or in leaf order"),
    Switch("cull_closed", RENDER, True, full=False,
           trade=(("skip closed back faces", True),), trade_label="closed models",
           help="skip the never-visible back faces of closed models seen from outside (default on)"),
    Choice("depth_format", RENDER, "depth32f", choices=DEPTH_FORMATS, full="depth32f",
           trade=(("depth24", "depth24"),), trade_label="depth buffer",
           help="depth buffer: 32-bit float (default) or 24-bit fixed point"),
    Choice("depth_transfer", ENGINE, "float32", choices=DEPTH_TRANSFERS, full="float32",
           trade=(("depth transfer unorm16", "unorm16"),), trade_label="depth transfer",
           help="depth DB workers hand to compositing (default: the config's, else float32)"),
    Range("resolution_scale", ENGINE, 1.0, lo=0.0, hi=1.0, lo_open=True, metavar="S", full=1.0,
          trade=(("scale 0.75", 0.75), ("scale 0.5", 0.5)), trade_label="resolution",
          help="render at round(S * size), 0 < S <= 1, and upscale (default: the config's, else 1)"),
    Choice("color_transfer", ENGINE, "lossless", choices=COLOR_TRANSFERS,
           help="colour of the final gather between MPI ranks: run-length encoded (default) or JPEG at "
                "quality 95/85/70 (background and silhouettes stay exact; cluster runs only)"),
    Choice("upscale_filter", ENGINE, "bilinear", choices=UPSCALE_FILTERS,
           help="filter of the upscale when S < 1 (default: the config's, else bilinear)"),
    Range("min_leaf_pixels", RENDER, 0.0, lo=0.0, hi=MAX_MIN_LEAF_PIXELS, metavar="K", full=0.0,
          trade=(("cull leaves < 1 px", 1.0), ("cull leaves < 2 px", 2.0), ("cull leaves < 4 px", 4.0)),
          trade_label="small leaves",
          help="skip leaves whose bounding sphere projects under K pixels (default 0: none)"),
    Range("lod_error", RENDER, 0.0, lo=0.0, hi=MAX_LOD_ERROR, metavar="PX", full=0.0,
          trade=(("detail 0.5 px", 0.5), ("detail 1 px", 1.0), ("detail 2 px", 2.0), ("detail 4 px", 4.0),
                 ("detail 8 px", 8.0)),
          trade_label="level of detail",
          help="draw each part of the model at the coarsest level of detail whose geometric error projects to at "
               "most PX pixels (default 0: full detail)"),
    Choice("position_format", RENDER, "float32", choices=POSITION_FORMATS, full="float32",
           trade=(("positions unorm16", "unorm16"),), trade_label="vertex quantization",
           help="vertex positions: float32 (default) or 16 bits relative to each leaf's box"),
    Choice("normal_format", RENDER, "float32", choices=NORMAL_FORMATS, full="float32",
           trade=(("normals oct16", "oct16"), ("normals oct8", "oct8")), trade_label="vertex quantization",
           help="vertex normals: float32 (default) or octahedral 2 x 16 / 2 x 8 bits"),
    Choice("shading", RENDER, "phong", choices=SHADINGS, full="phong",
           trade=(("gouraud", "gouraud"), ("flat", "flat")), trade_label="shading",
           help="per-pixel Phong (default), per-vertex Gouraud or flat faces"),
    # the frame loops (render, bench, trade) accumulate the samples (render.accumulate); one
    # sample is the aliased frame itself, so 1 is both the default and full precision's value
    Count("aa", RENDER, 1, lo=1, hi=MAX_AA_SAMPLES, full=1,
          trade=(("aa 4", 4), ("aa 8", 8), ("aa 16", 16)), trade_label="anti-aliasing",
          help=f"anti-aliasing: average N jittered samples per pixel, 1 to {MAX_AA_SAMPLES} (default 1: aliased)"),
    Switch("backface_cull", RENDER, False,
           help="cull back faces (default off: scans are open surfaces)"),
    Choice("draw_mode", RENDER, "indirect", choices=DRAW_MODES,
           help="one multi-draw-indirect call for all visible leaves (default) or one draw per leaf"),
    Count("draw_batches", RENDER, 1, lo=1, hi=MAX_DRAW_BATCHES,
          help="split the visible leaves' draw into N batches with a flush after each (default 1: one draw)"),
    Choice("readback", RENDER, "direct", choices=READBACK_MODES,
           help="pixels straight into shared memory (default) or through pixel-buffer objects"),
    Choice("leaf_upload", RENDER, "all", choices=LEAF_UPLOADS,
           help="what a DB worker uploads at start: the whole tree (default, no re-upload when a balanced "
                "range grows) or its own range's leaves (grown on demand)"),
    Range("leaf_budget_mb", RENDER, 0.0, lo=0.0, hi=MAX_LEAF_BUDGET_MB, metavar="MB",
          help="GPU memory a DB worker's leaves may take (default 0: an eighth of the memory available when it "
               "starts); over it the worker holds only its range's leaves and swaps them when the range moves"),
)  # fmt: skip

BY_NAME: dict[str, Knob] = {k.name: k for k in KNOBS}
RENDER_KNOBS: tuple[Knob, ...] = tuple(k for k in KNOBS if k.section == RENDER)
ENGINE_KNOBS: tuple[Knob, ...] = tuple(k for k in KNOBS if k.section == ENGINE)
TRADED: tuple[Knob, ...] = tuple(k for k in KNOBS if k.full is not None)
"""The knobs ``trade`` sets itself (starting from ``full``); their flags are refused there."""


def check_fields(obj, knobs: tuple[Knob, ...], error=ValueError, prefix: str = "") -> None:
    """Validate and canonicalize the knob fields of a frozen dataclass (its ``__post_init__``).

    A field that is None stays None (an unpinned override); an invalid one raises ``error`` naming
    ``prefix`` + the field.
    """
    for knob in knobs:
        value = getattr(obj, knob.name)
        if value is None:
            continue
        try:
            object.__setattr__(obj, knob.name, knob.check(value))
        except ValueError as exc:
            raise error(f"{prefix}{knob.name}: {exc}") from None
