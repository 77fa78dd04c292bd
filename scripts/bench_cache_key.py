"""What keying the kd-tree cache by content costs: hashing a model against its remembered hash.

Usage::

    python scripts/bench_cache_key.py [MODEL.ply] [--rounds 7] [--hits]

Prints, as medians of ``--rounds`` interleaved rounds, the SHA-256 of the whole file
(``model.hash_file``, what ``source_check="hash"`` computes on every load) and the stat plus
remembered hash (``source_check="stat"``), and their ratio. With ``--hits`` it also builds the
model's cache once in a temporary folder and times whole cache hits (``load_model``) under both
checks, interleaved. Default model: the 2M-triangle scan in ``/work/shared/models``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

DEFAULT = Path("/work/shared/models/happy_scans_2m.ply")


def timed(fn) -> float:
    """Seconds one call of ``fn`` takes."""
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main(argv: list[str] | None = None) -> int:
    """Measure and print."""
    from parrender.mesh import model

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model", nargs="?", type=Path, default=DEFAULT)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--hits", action="store_true", help="also time whole cache hits")
    args = parser.parse_args(argv)
    path = args.model.resolve()
    root = Path(tempfile.mkdtemp(prefix="parrender-bench-key-"))
    print(f"{path} ({path.stat().st_size / 1e6:.1f} MB), load average {os.getloadavg()[0]:.1f}")
    model._remembered_hash(path, path.stat(), root)  # recorded once
    hashed, remembered = [], []
    for _ in range(args.rounds):
        hashed.append(timed(lambda: model.hash_file(path)))
        remembered.append(timed(lambda: model._remembered_hash(path, path.stat(), root)))
    ratio = statistics.median(h / r for h, r in zip(hashed, remembered))
    print(
        f"sha256 of the file {1e3 * statistics.median(hashed):.1f} ms; stat + remembered hash "
        f"{1e3 * statistics.median(remembered):.2f} ms; median ratio {ratio:.0f}x"
    )
    if args.hits:
        built = timed(lambda: model.load_model(path, cache_dir=root))
        print(f"first load (read + build + write): {built:.1f} s")
        by_hash, by_stat = [], []
        for _ in range(args.rounds):
            by_hash.append(timed(lambda: model.load_model(path, cache_dir=root)))
            by_stat.append(timed(lambda: model.load_model(path, cache_dir=root, source_check="stat")))
        ratio = statistics.median(h / s for h, s in zip(by_hash, by_stat))
        print(
            f"cache hit: source_check=hash {1e3 * statistics.median(by_hash):.0f} ms, "
            f"stat {1e3 * statistics.median(by_stat):.1f} ms; median ratio {ratio:.1f}x"
        )
    print(f"load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
