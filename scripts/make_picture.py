"""Make docs/picture.png: a frame of the default model and two of its decompositions in demo colours.

Each panel is a real ``parrender render`` run (one context, then ``db-4`` and ``2d-4`` with
``--demo-colors``), so the picture shows what the code draws today whenever it is rerun:

    python scripts/make_picture.py                  # docs/picture.png, three 480x270 panels
    python scripts/make_picture.py --size 640x360 -o /tmp/picture.png
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

from PIL import Image, ImageDraw

ROOT = Path(__file__).resolve().parents[1]
PANELS = (
    ("one context", []),
    ("db-4: kd-tree ranges, depth-composited", ["-c", "db-4", "--demo-colors"]),
    ("2d-4: 2x2 screen tiles", ["-c", "2d-4", "--demo-colors"]),
)
FRAME = "40"
"""Frame of the default spin (one degree a frame): turned, so the kd-tree blocks show in depth."""
LABEL_HEIGHT = 22


def render_panel(args: list[str], size: str, out: Path, model: str | None) -> Image.Image:
    """One ``parrender render`` of the model to ``out``, read back as an RGB image."""
    cmd = [sys.executable, "-m", "parrender.cli", "render", *([model] if model else [])]
    cmd += [*args, "--size", size, "--frame", FRAME, "-o", str(out)]
    done = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL)
    if done.returncode != 0:  # render has printed its one-line reason on stderr
        raise SystemExit(f"make_picture: {' '.join(cmd[2:])} failed (exit {done.returncode})")
    with Image.open(out) as image:
        return image.convert("RGB")


def compose(panels: list[tuple[str, Image.Image]]) -> Image.Image:
    """The panels side by side, each with its caption in a strip above it."""
    width, height = panels[0][1].size
    sheet = Image.new("RGB", (width * len(panels), height + LABEL_HEIGHT), "white")
    draw = ImageDraw.Draw(sheet)
    for i, (caption, image) in enumerate(panels):
        sheet.paste(image, (i * width, LABEL_HEIGHT))
        draw.text((i * width + 8, 5), caption, fill="black")
    return sheet


def main(argv: list[str] | None = None) -> int:
    """Render the panels and write the picture."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output", type=Path, default=ROOT / "docs" / "picture.png")
    parser.add_argument("--size", default="480x270", help="WIDTHxHEIGHT of each panel (default 480x270)")
    parser.add_argument("--model", default=None, help="model to render (default: the built-in one)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        panels = [
            (caption, render_panel(extra, args.size, Path(tmp) / f"panel{i}.png", args.model))
            for i, (caption, extra) in enumerate(PANELS)
        ]
    compose(panels).save(args.output, optimize=True)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
