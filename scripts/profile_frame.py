"""Where the time of one frame goes: the plain moderngl peer, ``--no-engine``, and engine configs side by side.

Usage::

    python scripts/profile_frame.py MODEL [--targets peer,no-engine,single,db-2] [--size 1280x720]
        [--view 0,0,2.613] [--shading phong] [--frames 10] [--warmup 3] [--peer PEER_SCRIPT]
        [--env KEY=VALUE ...] [--json out.json]

Each target runs in a fresh child process (as ``bench_peer.py`` runs them), renders ``--warmup``
then ``--frames`` frames, and reports per frame. A parrender target is ``no-engine`` or a config,
optionally followed by render knobs: ``single+draw_batches=8+draw_order=tree``. The frames are the peer's (one model revolution
over ``--frames``, framed by the peer's bounding sphere: ``bench_peer.py --camera peer``), or with
``--camera view`` the ``--view`` spin (1 degree a frame):

* **wall time per stage**: the frame, and the stages the engine records (``FrameTimings``: send,
  render wait, composite, assemble, sync; each task's ``TaskFrameStats``: cull, clear, draw,
  readback, busy), medians over the measured frames;
* **CPU time per thread**, from ``/proc/<pid>/task/<tid>/schedstat`` (nanoseconds on a CPU; the
  ``stat`` utime + stime ticks where schedstat is missing) read just before the first and just
  after the last measured frame, for the master and every worker: each process's main thread
  (where llvmpipe runs vertex processing and the GL calls), its ``llvmpipe-N`` rasterizer threads
  and its other threads. ``cores busy`` is the CPU time of all of them over the wall time;
* **what the GPU was given and did**, from one more frame drawn under GL queries in the child's
  own context, per task with the task's own share (the counts are a function of what is drawn,
  not of timing): triangles the renderer drew, vertices uploaded, and, where the driver has
  ``GL_ARB_pipeline_statistics_query``, vertices and primitives submitted, vertex-shader
  invocations, clipping primitives and fragment-shader invocations; ``samples passed`` (depth-test
  passes, each of which writes depth under ``GL_LESS``) and ``primitives generated`` through
  moderngl's ``Query``; covered pixels (depth < 1 in the frame read back); overdraw = depth passes
  over covered pixels.

The peer target imports the peer script (``../shared/peers/peer_moderngl.py`` by default) for its
shaders and helpers and draws exactly its frame (one interleaved VBO, uint32 indices, one
``glDrawElements``, RGB read-back), with a ``finish`` after the draw so its draw and read-back times
split. ``--env KEY=VALUE`` sets variables in every child (e.g. ``LP_NUM_THREADS``).

Prints one table, figures as rows and targets as columns; ``--json`` writes the same figures.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PEER = ROOT / ".." / "shared" / "peers" / "peer_moderngl.py"
SAME_COVERAGE_VIEW = "0,0,2.613"  # r / sin(22.5 deg) in model radii: the peer's r / sin(15 deg) framing
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")

_GL_SAMPLES_PASSED = 0x8914
_PIPELINE_STATISTICS = {
    # GL_ARB_pipeline_statistics_query targets, in pipeline order
    "GL vertices submitted": 0x82EE,
    "GL primitives submitted": 0x82EF,
    "GL vertex shader invocations": 0x82F0,
    "GL clipping input primitives": 0x82F6,
    "GL clipping output primitives": 0x82F7,
    "GL fragment shader invocations": 0x82F4,
}
_GL_QUERY_RESULT = 0x8866


# ---------------------------------------------------------------- threads


def thread_cpu_ns(pid: int) -> dict[int, tuple[str, int]]:
    """``{tid: (name, CPU nanoseconds so far)}`` of every thread of process ``pid`` ({} once it is gone)."""
    out = {}
    base = Path("/proc") / str(pid) / "task"
    try:
        tids = [int(t) for t in os.listdir(base)]
    except OSError:
        return out
    for tid in tids:
        try:
            name = (base / str(tid) / "comm").read_text().strip()
            try:
                ns = int((base / str(tid) / "schedstat").read_text().split()[0])
            except (OSError, ValueError, IndexError):
                fields = (base / str(tid) / "stat").read_text().rsplit(")", 1)[1].split()
                ns = (int(fields[11]) + int(fields[12])) * 1_000_000_000 // CLOCK_TICKS
        except OSError:
            continue  # the thread ended between the listing and the read
        out[tid] = (name, ns)
    return out


def thread_groups(pid: int, before: dict, after: dict) -> dict[str, tuple[int, float]]:
    """CPU seconds between two ``thread_cpu_ns`` snapshots of ``pid``, by role: ``main`` (the process's
    first thread: GL calls and llvmpipe's vertex processing), ``rasterizers`` (``llvmpipe-*``) and
    ``other``; each as (thread count, seconds). A thread born in between counts from zero."""
    groups = {"main": [0, 0.0], "rasterizers": [0, 0.0], "other": [0, 0.0]}
    for tid, (name, ns) in after.items():
        spent = (ns - before.get(tid, (name, 0))[1]) / 1e9
        role = "main" if tid == pid else "rasterizers" if name.startswith("llvmpipe") else "other"
        groups[role][0] += 1
        groups[role][1] += spent
    return {k: (v[0], v[1]) for k, v in groups.items()}


# ---------------------------------------------------------------- GL counters


class Counters:
    """GL queries around one draw: moderngl's samples-passed / primitives-generated ``Query`` plus the
    pipeline-statistics queries (raw GL through ``render.context.raw_gl``) where the driver has them."""

    def __init__(self, ctx):
        from parrender.render.context import raw_gl

        self.ctx = ctx
        self.query = ctx.query(samples=True, primitives=True)
        self.gl = raw_gl()
        self.stats = "GL_ARB_pipeline_statistics_query" in ctx.extensions
        self.ids = []
        if self.stats:
            import ctypes

            ids = (ctypes.c_uint * len(_PIPELINE_STATISTICS))()
            self.gl.glGenQueries(len(ids), ids)
            self.ids = list(ids)

    def __enter__(self):
        for qid, target in zip(self.ids, _PIPELINE_STATISTICS.values()):
            self.gl.glBeginQuery(target, qid)
        self.query.__enter__()
        return self

    def __exit__(self, *exc):
        self.query.__exit__(*exc)
        for target in _PIPELINE_STATISTICS.values():
            if self.stats:
                self.gl.glEndQuery(target)

    def figures(self) -> dict[str, int]:
        """The counts of the last bracketed draw."""
        import ctypes

        out = {
            "GL primitives generated": int(self.query.primitives),
            "GL samples passed": int(self.query.samples),
        }
        for qid, name in zip(self.ids, _PIPELINE_STATISTICS):
            value = ctypes.c_uint64(0)
            self.gl.glGetQueryObjectui64v(qid, _GL_QUERY_RESULT, ctypes.byref(value))
            out[name] = int(value.value)
        return out


def add_counts(total: dict, part: dict) -> None:
    """Sum ``part``'s figures into ``total``."""
    for key, value in part.items():
        total[key] = total.get(key, 0) + value


# ---------------------------------------------------------------- children


def _median(values) -> float:
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else float("nan")


def _thread_rows(
    rows: dict, label: str, pid: int, before: dict, after: dict, frames: int, wall: float
) -> float:
    groups = thread_groups(pid, before, after)
    rows[f"cpu {label} threads main/rasterizers/other"] = "/".join(str(c) for c, _ in groups.values())
    for role, (_, seconds) in groups.items():
        rows[f"cpu {label} {role} ms"] = 1e3 * seconds / frames
    rows[f"cpu {label} busy / wall"] = sum(s for _, s in groups.values()) / wall
    return sum(s for _, s in groups.values())


def child_peer(args) -> dict:
    """The peer's frame, drawn here with the peer script's own shaders and helpers."""
    import numpy as np

    peer_path = Path(args.peer).resolve()
    sys.path.insert(0, str(peer_path.parent))
    spec = importlib.util.spec_from_file_location("peer_under_profile", peer_path)
    peer = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(peer)
    common = peer.common
    import moderngl

    w, h = args.size
    pos, nrm, faces = common.read_ply_numpy(args.model)
    if nrm is None:
        nrm = common.vertex_normals(pos, faces)
    center, radius = common.bounding_sphere(pos)
    ctx = moderngl.create_context(standalone=True, backend="egl")
    prog = ctx.program(vertex_shader=peer.VS, fragment_shader=peer.FS)
    vbo = ctx.buffer(np.hstack([pos, nrm]).astype("f4").tobytes())
    ibo = ctx.buffer(faces.astype("u4").tobytes())
    vao = ctx.vertex_array(
        prog, [(vbo, "3f 3f", "in_pos", "in_norm")], index_buffer=ibo, index_element_size=4
    )
    fbo = ctx.framebuffer(
        color_attachments=[ctx.renderbuffer((w, h))], depth_attachment=ctx.depth_renderbuffer((w, h))
    )
    fbo.use()
    ctx.viewport = (0, 0, w, h)
    ctx.enable(moderngl.DEPTH_TEST)
    if os.environ.get("PEER_CULL"):
        ctx.enable(moderngl.CULL_FACE)
    dist = common.camera_distance(radius, w, h)
    proj = common.perspective(
        common.FOVY_DEG, w / h, max(dist - 1.1 * radius, 1e-3 * dist), dist + 1.1 * radius
    )
    view = np.linalg.inv(common.camera_pose(center, dist))
    stages = {"clear": [], "draw": [], "readback": [], "frame": []}

    def frame(deg, counters=None):
        t0 = time.perf_counter()
        mv = view @ common.model_matrix(center, deg)
        prog["u_mvp"].write((proj @ mv).T.astype("f4").tobytes())
        prog["u_nrm"].write(mv[:3, :3].T.astype("f4").tobytes())
        fbo.clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
        t1 = time.perf_counter()
        if counters is not None:
            with counters:
                vao.render(moderngl.TRIANGLES)
        else:
            vao.render(moderngl.TRIANGLES)
        ctx.finish()
        t2 = time.perf_counter()
        img = np.frombuffer(fbo.read(components=3, alignment=1), np.uint8)
        t3 = time.perf_counter()
        for key, value in (("clear", t1 - t0), ("draw", t2 - t1), ("readback", t3 - t2), ("frame", t3 - t0)):
            stages[key].append(value)
        return img

    step = 360.0 / max(args.frames, 1)  # the peer's own spin: one revolution over the measured frames
    for i in range(args.warmup):
        frame(-step * (args.warmup - i))
    for values in stages.values():
        values.clear()
    pid = os.getpid()
    before, t0 = thread_cpu_ns(pid), time.perf_counter()
    for i in range(args.frames):
        frame(step * i)
    wall, after = time.perf_counter() - t0, thread_cpu_ns(pid)
    rows = {"frame wall ms": 1e3 * wall / args.frames, "FPS": args.frames / wall}
    for key in ("clear", "draw", "readback"):
        rows[f"w0 {key} ms"] = 1e3 * _median(stages[key])
    total = _thread_rows(rows, "w0", pid, before, after, args.frames, wall)
    rows["cpu total ms"] = 1e3 * total / args.frames
    rows["cores busy"] = total / wall
    counters = Counters(ctx)
    frame(0.0, counters)
    counts = counters.figures()
    depth = np.frombuffer(fbo.read(components=1, attachment=-1, dtype="f4"), np.float32)
    rows["triangles drawn"] = len(faces)
    rows["vertices uploaded"] = len(pos)
    rows.update(counts)
    rows["covered pixels"] = int((depth < 1.0).sum())
    return rows


def _plan_matrices(engine_like, camera, tree, size):
    """``[(share, matrices)]`` of every live task of the frame ``camera``, as the engine builds them."""
    from parrender.render.camera import frame_matrices

    if engine_like is None:
        return [(None, frame_matrices(camera, tree, size[0], size[1]))]
    plan, config = engine_like.plan, engine_like.config
    out = []
    for task in plan.tasks:
        share = plan.shares[task.index]
        if share.is_empty:
            continue
        eye = plan.eyes[share.eye_index]
        matrices = frame_matrices(
            camera, tree, eye.size[0], eye.size[1], viewport=share.viewport, eye=share.eye,
            eye_base=config.eye_base, jitter=share.jitter,
        )  # fmt: skip
        out.append((share, matrices))
    return out


def _count_frame(tree, settings, camera, size, engine_like) -> dict:
    """GL counts of one frame, every task's share drawn in this process's context under queries."""
    import numpy as np

    from parrender.render.renderer import Renderer
    from parrender.render.single import default_context

    ctx = default_context()
    counters = Counters(ctx)
    renderer = Renderer(ctx, tree, settings)
    totals: dict = {}
    covered = None
    for share, matrices in _plan_matrices(engine_like, camera, tree, size):
        db_range = (0.0, 1.0) if share is None else share.db_range
        task_size = size if share is None else share.viewport[2:]
        with counters:
            result = renderer.render(matrices, size=task_size, db_range=db_range)
        part = counters.figures()
        part["triangles drawn"] = int(result.triangle_count)
        part["leaves drawn"] = int(result.leaf_count)
        add_counts(totals, part)
        _, depth = renderer.read()
        if share is None or tuple(share.viewport[2:]) == tuple(size):
            covered = depth < 1.0 if covered is None else covered | (depth < 1.0)
        else:  # a tile: its pixels are its own
            covered = np.zeros((size[1], size[0]), bool) if covered is None else covered
            x, y, w, h = share.viewport
            covered[y : y + h, x : x + w] |= depth < 1.0
    renderer.release()
    totals["vertices uploaded"] = int(tree.leaf_vertex_count.sum())
    totals["covered pixels"] = int(covered.sum()) if covered is not None else 0
    return totals


def render_overrides(items: list[str]) -> dict:
    """``["draw_batches=8", ...]`` as RenderSettings fields, each value parsed by its knob's flag parser."""
    from parrender import knobs

    out = {}
    for item in items:
        name, _, text = item.partition("=")
        knob = knobs.BY_NAME.get(name)
        if knob is None or knob.section != knobs.RENDER:
            raise SystemExit(f"profile_frame: {name!r} is not a render knob")
        parse = knob.cli_options().get("type")
        if isinstance(knob, knobs.Switch):
            out[name] = text.lower() in ("1", "true", "yes", "on")
        else:
            out[name] = parse(text) if parse is not None else text
    return out


def child_parrender(args) -> dict:
    """``--no-engine`` (one context in this process) or an engine config's frames."""
    from parrender.commands.cameras import camera_sequence
    from parrender.config import resolve_config
    from parrender.decomp.compound import output_size
    from parrender.mesh.model import load_model
    from parrender.render.renderer import RenderSettings

    target, *overrides = args.child.split("+")
    no_engine = target == "no-engine"
    config = resolve_config(None if no_engine else target)
    size = output_size(config, args.size)
    model = load_model(args.model)
    settings = RenderSettings(shading=args.shading, **render_overrides(overrides))
    if args.camera == "peer":
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        import bench_peer

        camera_at = bench_peer.peer_cameras(
            bench_peer.peer_distance(Path(args.peer), Path(args.model)), args.frames
        )
    else:
        camera_at, _ = camera_sequence(None, args.view, 0, fit=(model.tree, size))
    from parrender.measure.inprocess import InProcessTarget
    from parrender.parallel.pipeline import open_engine

    engine = (
        InProcessTarget(model.tree, size, settings)
        if no_engine
        else open_engine(config, model, size, settings)
    )
    samples: dict = {}
    frames = []
    with engine:
        # the process ids are known once the workers run; snapshots bracket the measured frames only
        pids = {"master": os.getpid()}
        if not no_engine:
            pids.update({f"w{i}": int(info["pid"]) for i, info in enumerate(engine.worker_info)})
        for f in range(-args.warmup, args.frames):
            if f == 0:
                samples["before"] = ({k: thread_cpu_ns(p) for k, p in pids.items()}, time.perf_counter())
            engine.submit(camera_at(f))
            engine.collect(copy=False)
            if f >= 0:
                frames.append(engine.last_timings)
        samples["after"] = ({k: thread_cpu_ns(p) for k, p in pids.items()}, time.perf_counter())
        run_settings = engine.settings
        lp = getattr(engine, "lp_num_threads", None)
    (snap0, t0), (snap1, t1) = samples["before"], samples["after"]
    wall = t1 - t0
    n = args.frames
    rows = {"frame wall ms": 1e3 * wall / n, "FPS": n / wall}
    if not no_engine:
        for key in ("send", "render_wait", "composite", "assemble", "sync"):
            rows[f"master {key} ms"] = 1e3 * _median([getattr(t, key) for t in frames])
        rows["lp_num_threads per worker"] = lp
    workers = max(len(t.workers) for t in frames)
    for i in range(workers):
        stats = [t.workers[i] for t in frames if i < len(t.workers) and t.workers[i] is not None]
        for key in ("cull", "clear", "draw", "readback", "composite", "busy"):
            rows[f"w{i} {key} ms"] = 1e3 * _median([s.get(key) for s in stats])
    total = 0.0
    for label, pid in pids.items():
        if no_engine and label != "master":
            continue
        total += _thread_rows(rows, "w0" if no_engine else label, pid, snap0[label], snap1[label], n, wall)
    rows["cpu total ms"] = 1e3 * total / n
    rows["cores busy"] = total / wall
    rows.update(_count_frame(model.tree, run_settings, camera_at(0), size, None if no_engine else engine))
    return rows


# ---------------------------------------------------------------- the table


def _format(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        if math.isnan(value):
            return "-"
        return f"{value:.2f}" if abs(value) < 1000 else f"{value:,.0f}"
    return f"{value:,}" if isinstance(value, int) else str(value)


def derived_rows(rows: dict) -> None:
    """Ratios the table shows beside the counts: overdraw, shading per depth pass, vertices per triangle."""
    passes, covered = rows.get("GL samples passed"), rows.get("covered pixels")
    if passes is not None and covered:
        rows["overdraw (depth passes / covered px)"] = passes / covered
    shaded = rows.get("GL fragment shader invocations")
    if shaded and passes:
        rows["fragments shaded / depth passes"] = shaded / passes
    # what a quiet 2-core machine could at best do with this work: both cores busy, or the busiest
    # thread's own time (each process's main thread runs its draw's vertex work and binning serially)
    threads = []
    for key, value in rows.items():
        if key.startswith("cpu ") and key.endswith(" main ms"):
            threads.append(value)
        elif key.startswith("cpu ") and key.endswith(" rasterizers ms"):
            counts = rows.get(key.replace(" rasterizers ms", " threads main/rasterizers/other"), "0/0/0")
            n = int(counts.split("/")[1])
            threads.append(value / n if n else 0.0)
    if threads and "cpu total ms" in rows:
        rows["busiest thread ms"] = max(threads)
        rows["2-core bound ms (max(cpu total / 2, busiest))"] = max(rows["cpu total ms"] / 2, max(threads))
    vs, tris = rows.get("GL vertex shader invocations"), rows.get("triangles drawn")
    if vs and tris:
        rows["vertex shader runs / triangle"] = vs / tris


_SECTIONS = (
    "frame",
    "FPS",
    "lp_",
    "master ",
    "w",
    "cpu master",
    "cpu w",
    "cpu total",
    "cores",
    "busiest",
    "2-core",
    "triangles",
    "leaves",
    "vertices",
    "GL",
    "covered",
    "overdraw",
    "fragments",
    "vertex shader",
)


def _section(key: str) -> int:
    return max(
        (i for i, p in enumerate(_SECTIONS) if key.startswith(p)),
        key=lambda i: len(_SECTIONS[i]),
        default=len(_SECTIONS),
    )


def table(results: dict[str, dict]) -> str:
    """Figures as rows (grouped: frame, master stages, task stages, CPU per thread, counts), targets as columns."""
    keys: list[str] = []
    for rows in results.values():
        keys += [k for k in rows if k not in keys]
    keys.sort(key=_section)  # stable: within a group, the order of first appearance
    names = list(results)
    width = max(len(k) for k in keys) + 2
    cols = [max(14, len(n)) + 2 for n in names]
    lines = [f"{'figure (per frame)':{width}s}" + "".join(f"{n:>{c}s}" for n, c in zip(names, cols))]
    for key in keys:
        cells = (f"{_format(results[n].get(key)):>{c}s}" for n, c in zip(names, cols))
        lines.append(f"{key:{width}s}" + "".join(cells))
    return "\n".join(lines)


def _size(text: str) -> tuple[int, int]:
    w, h = (int(v) for v in text.lower().split("x"))
    return w, h


def _view(text: str) -> tuple[float, float, float]:
    a, e, d = (float(v) for v in text.split(","))
    return a, e, d


def parse_args(argv=None):
    """The command line (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model")
    ap.add_argument("--targets", default="peer,no-engine,single,db-2")
    ap.add_argument("--size", type=_size, default=(1280, 720))
    ap.add_argument("--view", type=_view, default=_view(SAME_COVERAGE_VIEW))
    ap.add_argument("--shading", default="phong")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--peer", default=str(DEFAULT_PEER))
    ap.add_argument(
        "--camera",
        choices=("peer", "view"),
        default="peer",
        help="peer: parrender draws the peer's frames (bench_peer.py's cameras; default); view: the --view spin",
    )
    ap.add_argument("--env", action="append", default=[], help="KEY=VALUE for every child process")
    ap.add_argument("--json", default=None)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.frames < 1 or args.warmup < 0:
        ap.error("--frames must be >= 1 and --warmup >= 0")
    return args


def main(argv=None) -> int:
    """Run every target in its own process and print the table."""
    args = parse_args(argv)
    if args.child is not None:
        rows = child_peer(args) if args.child == "peer" else child_parrender(args)
        print(json.dumps(rows))
        return 0
    targets = args.targets.split(",")
    needs = [] if args.model.startswith("synth:") else [(Path(args.model), "model")]
    if "peer" in targets or args.camera == "peer":
        needs.append((Path(args.peer), "peer script"))
    for path, what in needs:
        if not path.is_file():
            print(f"profile_frame: error: {path}: {what} not found", file=sys.stderr)
            return 2
    env = dict(os.environ)
    for item in args.env:
        key, sep, value = item.partition("=")
        if not sep or not key:
            print(f"profile_frame: error: --env {item!r}: expected KEY=VALUE", file=sys.stderr)
            return 2
        env[key] = value
    results = {}
    for target in targets:
        cmd = [sys.executable, __file__, *(argv if argv is not None else sys.argv[1:]), "--child", target]
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if proc.returncode != 0:
            tail = (proc.stderr.strip().splitlines() or ["(no message)"])[-1]
            print(f"profile_frame: error: {args.model}: target {target} failed: {tail}", file=sys.stderr)
            return 2
        rows = json.loads(proc.stdout.strip().splitlines()[-1])
        derived_rows(rows)
        results[target] = rows
    load = os.getloadavg()
    print(
        f"{Path(args.model).name} {args.size[0]}x{args.size[1]} "
        + (
            f"--view {','.join(f'{v:g}' for v in args.view)} "
            if args.camera == "view"
            else "the peer's frames "
        )
        + f"--shading {args.shading}, {args.frames} frames after {args.warmup} warm-up; "
        f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
    )
    print(table(results))
    if args.json:
        Path(args.json).write_text(json.dumps({"load": load, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
