#!/usr/bin/env python
"""Regenerate the golden images in tests/golden/ (after an intended change to shading or cameras).

The scenes are defined once, in tests/test_render.py (GOLDEN: single-context renders) and
tests/test_engine_golden.py (every shipped config through the engine, demo colours); this runs
those tests in "write" mode. Review the new PNGs before committing them: they are the reference for everyone.

    python scripts/update_golden.py
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    """Run the golden tests with PARRENDER_UPDATE_GOLDEN=1 and list the files written."""
    env = dict(os.environ, PARRENDER_UPDATE_GOLDEN="1")
    tests = [str(ROOT / "tests" / "test_render.py"), str(ROOT / "tests" / "test_engine_golden.py")]
    rc = subprocess.call([sys.executable, "-m", "pytest", "-q", "-k", "golden", *tests], cwd=ROOT, env=env)
    for path in sorted((ROOT / "tests" / "golden").glob("*.png")):
        print(f"{path.relative_to(ROOT)}  {path.stat().st_size} bytes")
    return rc


if __name__ == "__main__":
    sys.exit(main())
