"""Soak test: render many frames through the Engine and watch for memory or shared-memory growth.

Usage::

    python scripts/soak.py [--frames 10000] [--configs db-2,2d-2] [--size 320x180]
                           [--model synth:blob:100k] [--every 1000] [--tolerance 0.05]

Each config runs ``--frames`` frames of the default spinning camera in its own Engine, one config
after the other. Every ``--every`` frames it prints the resident set size (``VmRSS`` from
``/proc/<pid>/status``) of the master and of each worker, the shared memory the engine's
processes map (the parrender segments, ``/memfd:parrender-...``, and any ``/dev/shm`` files in
their ``/proc/<pid>/maps``, each counted once), and ``/dev/shm`` usage as a whole (every process on the machine: informative only, other programs
create segments too). After the last frame it prints the growth from the first report, which
is taken after ``--every`` frames of warm-up (allocator pools, numba dispatch caches and the
pages of the model a worker sees fill up during the first turn of the camera), to the last,
and exits 1 if the master's or any worker's RSS, or the engine's mapped shared memory, grew by
more than ``--tolerance`` (5 %), or if a worker process or the segment outlives the engine.

Defaults: 320x180 and ``synth:blob:100k`` (a 100k-triangle version of the default model), so
that 2 x 10,000 frames take a few minutes on two cores with llvmpipe; the model is what the
workers keep mapped, so any model shows a leak in the same way, and a smaller one shows it in
fewer minutes. This is a long-running check, not part of the test suite.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

STATUS_FIELDS = ("VmRSS", "RssAnon", "RssFile", "RssShmem")


def proc_status(pid: int) -> dict[str, int]:
    """The memory fields of ``/proc/<pid>/status``, in bytes (empty if the process is gone)."""
    out = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key in STATUS_FIELDS:
                    out[key] = int(value.split()[0]) * 1024
    except OSError:
        pass
    return out


def mapped_shm(pids: list[int]) -> dict[str, int]:
    """Shared memory mapped by any of ``pids`` (``/dev/shm`` files and parrender's anonymous segments).

    Returns path -> mapped bytes (the largest mapping of each).
    """
    seen: dict[str, int] = {}
    for pid in pids:
        try:
            with open(f"/proc/{pid}/maps") as f:
                for line in f:
                    parts = line.split(maxsplit=5)
                    if len(parts) == 6 and parts[5].startswith(("/dev/shm/", "/memfd:parrender")):
                        lo, hi = (int(x, 16) for x in parts[0].split("-"))
                        path = parts[5].strip()
                        seen[path] = max(seen.get(path, 0), hi - lo)
        except OSError:
            pass
    return seen


def dev_shm_used() -> int:
    """Bytes in use on the /dev/shm file system (all processes)."""
    try:
        st = os.statvfs("/dev/shm")
    except OSError:
        return 0
    return (st.f_blocks - st.f_bfree) * st.f_frsize


def _mb(n: int) -> str:
    return f"{n / 2**20:7.1f}"


class Probe:
    """One report: RSS of master and workers, mapped shm, /dev/shm in use."""

    def __init__(self, frame: int, engine):
        self.frame = frame
        self.master = proc_status(os.getpid())
        self.pids = [p.pid for p in engine.processes]
        self.workers = [proc_status(pid) for pid in self.pids]
        self.shm = mapped_shm([os.getpid()] + self.pids)
        self.shm_bytes = sum(self.shm.values())
        self.dev_shm = dev_shm_used()
        self.time = time.perf_counter()

    def line(self, previous: Probe | None) -> str:
        """A printable report line."""
        fps = ""
        if previous is not None:
            fps = f"{(self.frame - previous.frame) / (self.time - previous.time):6.1f} fps"
        workers = " ".join(_mb(w.get("VmRSS", 0)).strip() for w in self.workers)
        total = self.master.get("VmRSS", 0) + sum(w.get("VmRSS", 0) for w in self.workers)
        return (
            f"frame {self.frame:6d} {fps:>10}  master {_mb(self.master.get('VmRSS', 0))} MB "
            f"(anon {_mb(self.master.get('RssAnon', 0)).strip()})  workers [{workers}] MB  "
            f"total {_mb(total)} MB  engine shm {len(self.shm)} seg {_mb(self.shm_bytes).strip()} MB  "
            f"/dev/shm used {_mb(self.dev_shm).strip()} MB"
        )


def growth(first: Probe, last: Probe) -> list[tuple[str, int, int]]:
    """(what, first bytes, last bytes) for every quantity that must not grow."""
    rows = [("master RSS", first.master.get("VmRSS", 0), last.master.get("VmRSS", 0))]
    for k, (a, b) in enumerate(zip(first.workers, last.workers)):
        rows.append((f"worker {k} RSS", a.get("VmRSS", 0), b.get("VmRSS", 0)))
    rows.append(("engine shm mapped", first.shm_bytes, last.shm_bytes))
    return rows


def soak_config(name: str, model, size, frames: int, every: int, tolerance: float, settings) -> bool:
    """Run one config; print its reports and verdict; True if nothing grew."""
    from parrender.config import resolve_config
    from parrender.parallel.pipeline import open_engine
    from parrender.parallel.shm import segment_holders
    from parrender.render.camera import spin_camera

    config = resolve_config(name)
    print(
        f"== {config.name}: {config.worker_count()} workers, {size[0]}x{size[1]}, {frames} frames, "
        f"model {model.name} ({model.tree.triangle_count} triangles)",
        flush=True,
    )
    probes: list[Probe] = []
    t0 = time.perf_counter()
    with open_engine(config, model, size, settings) as engine:
        pids = [p.pid for p in engine.processes]
        segment = engine.memory.name
        start = Probe(0, engine)
        print(start.line(None), " (after start-up)", flush=True)
        for frame in range(1, frames + 1):
            engine.render(spin_camera(frame), copy=False)
            if frame % every == 0 or frame == frames:
                probes.append(Probe(frame, engine))
                print(probes[-1].line(probes[-2] if len(probes) > 1 else start), flush=True)
        restarts = engine.restarts
    elapsed = time.perf_counter() - t0
    ok = True
    if len(probes) < 2:
        print("too few reports to measure growth (raise --frames or lower --every)")
        return False
    first, last = probes[0], probes[-1]
    print(
        f"growth from frame {first.frame} to frame {last.frame} ({elapsed:.0f} s in all, "
        f"{restarts} worker restarts):"
    )
    for what, a, b in growth(first, last):
        change = (b - a) / a if a else 0.0
        bad = change > tolerance
        ok &= not bad
        print(f"  {what:18s} {_mb(a)} -> {_mb(b)} MB  {100 * change:+6.2f} %{'  TOO MUCH' if bad else ''}")
    # what the engine owned must be gone now that it is closed
    time.sleep(0.2)
    alive = [pid for pid in pids if os.path.exists(f"/proc/{pid}") and _not_zombie(pid)]
    leftover = bool(segment_holders(segment))
    print(
        f"  after close: {len(alive)} worker processes alive, segment {segment} "
        f"{'STILL PRESENT' if leftover else 'removed'}"
    )
    return ok and not alive and not leftover


def _not_zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def main(argv=None) -> int:
    """CLI entry point; see the module docstring."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=10000, help="frames per config")
    ap.add_argument("--configs", default="db-2,2d-2", help="comma-separated config names or paths")
    ap.add_argument("--size", default="320x180", help="WIDTHxHEIGHT")
    ap.add_argument(
        "--model", default="synth:blob:100k", help="model source (load_model): 'default', synth:..., a PLY"
    )
    ap.add_argument(
        "--every", type=int, default=1000, help="frames between reports (the first one is the baseline)"
    )
    ap.add_argument("--tolerance", type=float, default=0.05, help="allowed growth, as a fraction")
    args = ap.parse_args(argv)
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        ap.error(f"--size must be WIDTHxHEIGHT, got {args.size!r}")
    if args.frames < 2 * args.every:
        ap.error("--frames must be at least twice --every (a baseline report and a later one)")

    from parrender.mesh.model import load_model
    from parrender.render.renderer import RenderSettings

    model = load_model(None if args.model == "default" else args.model)
    ok = True
    for name in [c.strip() for c in args.configs.split(",") if c.strip()]:
        ok &= soak_config(
            name, model, (width, height), args.frames, args.every, args.tolerance, RenderSettings()
        )
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
