"""The decomposition modes by name. A new mode is one module in ``decomp/modes`` and one entry here."""

from __future__ import annotations

from parrender.decomp.modes import db, dplex, eye, pixel, subpixel, two_d
from parrender.decomp.modes.base import Mode

MODES: dict[str, Mode] = {
    mode.name: mode for mode in (two_d.MODE, db.MODE, eye.MODE, pixel.MODE, subpixel.MODE, dplex.MODE)
}
