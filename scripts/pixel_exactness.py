#!/usr/bin/env python
"""Does a compact, rescaled viewport render a pixel lattice bit for bit? Prints the pixels that differ.

A pixel compound's task could render only its lattice: a viewport of ``ceil(W / sx)`` x
``ceil(H / sy)`` pixels with the projection pre-multiplied by the NDC scale and offset that puts
compact pixel ``i``'s centre on full-frame pixel ``px + i * sx``'s centre. This renders that and the
full frame in one context and counts the lattice pixels that differ (the engine ships the exact
alternative: the full area rendered, the lattice read back; see ``Renderer.read_lattice_into``).

    python scripts/pixel_exactness.py [MODEL]
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np

from parrender.mesh.model import load_model
from parrender.render.camera import frame_matrices, spin_camera
from parrender.render.context import create_context
from parrender.render.renderer import Renderer, RenderSettings


def main() -> None:
    """Render three views whole and as compact lattices of four kernels; print the differences."""
    model = load_model(sys.argv[1] if len(sys.argv) > 1 else "synth:torus_knot:20000")
    ctx = create_context()
    r = Renderer(ctx, model.tree, RenderSettings())
    W, H = 320, 240
    for deg in (10, 40, 77):
        cam = spin_camera(deg)
        m = frame_matrices(cam, model.tree, W, H)
        r.render(m, size=(W, H))
        full, _ = r.read()
        for sx, sy in ((2, 1), (1, 2), (2, 2), (3, 3)):
            for px, py in ((0, 0), (sx - 1, sy - 1)):
                cw, ch = -(-(W - px) // sx), -(-(H - py) // sy)
                # x: window u = (ndc + 1) W / 2, compact c = (u - px - 0.5) / sx + 0.5, ndc' = 2 c / cw - 1
                ax = W / (sx * cw)
                bx = (2.0 / cw) * ((W / 2 - px - 0.5) / sx + 0.5) - 1
                # y (NDC before the renderer's flip, +1 = the top row): v = (1 - ndc) H / 2, likewise
                ay = H / (sy * ch)
                by = 1 - (2.0 / ch) * ((H / 2 - py - 0.5) / sy + 0.5)
                M = np.eye(4)
                M[0, 0], M[0, 3] = ax, bx
                M[1, 1], M[1, 3] = ay, by
                mc = dataclasses.replace(
                    m, projection=M @ m.projection, full_projection=None, full_size=None, size=(cw, ch)
                )
                r.render(mc, size=(cw, ch))
                compact, _ = r.read()
                ref = full[py::sy, px::sx]
                d = np.abs(compact.astype(int) - ref.astype(int)).max(axis=2)
                lit = (ref[..., :3].max(axis=2) > 0).sum()
                print(
                    f"deg {deg} stride {sx}x{sy} offset {px},{py}: {int((d > 0).sum())} of {lit} lit pixels differ, "
                    f"{int((d > 8).sum())} by more than 8, max {d.max()}"
                )


if __name__ == "__main__":
    main()
