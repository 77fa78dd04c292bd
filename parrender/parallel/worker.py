"""The worker process: one EGL context, one task, rendering into shared memory every frame.

Started by the engine with the ``spawn`` method (EGL contexts and fork do not mix). The worker
loads the tree from the memory-mapped cache, uploads only the leaves its DB range can draw, and
then serves the master's messages (``parallel.messages``) over a pipe:

``Draw``
    cull, draw its own share of the frame (the message carries every task's share), read the ROI
    back into its shared-memory slot; replies ``Drawn`` (the ROI in eye-image pixels, its figures).
    Under ``leaf_upload = 'all'`` (the default) the worker holds the whole tree from the start.
    Under ``'range'`` (or when the whole tree exceeds the ``leaf_budget_mb`` budget, by default an
    eighth of the memory available at start: ``budget_bytes``) it holds its range's
    leaves, and a share whose DB range reaches leaves it has not uploaded makes it upload the union
    of what it holds and what it now needs, once, before drawing (a balancer moving ranges pays one
    upload when a range grows, none when it shrinks or comes back); a union over the budget is
    replaced by the range's own leaves. The frame's figures carry that upload (``upload``,
    ``upload_bytes``, ``resident_bytes``); it is outside ``busy``, which the balancer reads.
``Composite``
    composite the rows it is given from every task's layer; replies ``Composited``.
``Ping``
    replies ``Pong`` (measures the bare synchronisation cost).
``Stop``
    exits.

A worker never outlives its master. A closed pipe (the master died) ends the loop; a watchdog
thread waits on the spawn pipe's parent sentinel and exits the process as soon as the master is
gone, even while the main thread is busy or hung in Python code; and where the master spawned the
worker from its main thread, Linux's ``PR_SET_PDEATHSIG`` kills the worker even when it is stuck in
the GL driver holding the GIL. (Only then: the kernel sends that signal when the *thread* that
spawned the worker ends, not the process.) The shared memory is anonymous: the kernel frees it once
the master and every worker are gone (see ``parallel.shm``). SIGINT and SIGTERM are ignored so
that a Ctrl-C or a scheduler's SIGTERM to the process group reaches only the master, which then
stops the workers in order. A worker that reports an error
exits with ``ERROR_EXIT_CODE``. Tests inject failures through ``parallel.faults``.
"""

from __future__ import annotations

import os
import signal
import threading
import time
import traceback
from dataclasses import dataclass

from parrender.parallel.faults import FAULT_ENV, Fault, check_faults, parse_faults
from parrender.parallel.messages import Composite, Composited, Draw, Drawn, Failed, Ping, Pong, Ready, Stop
from parrender.parallel.stats import TaskFrameStats

ERROR_EXIT_CODE = 1
MASTER_GONE_EXIT_CODE = 4
PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


@dataclass(frozen=True)
class WorkerSpec:
    """Everything a worker needs at start-up (picklable; sent once)."""

    index: int
    task: object  # decomp.compound.Task: its device and demo colour, and the share it uploads for first
    depth_slot: int  # its depth slot in the frame buffers, -1: its depth is not transferred
    cache_path: str
    cache_file_id: tuple | None  # the exact cache file the master loaded (a rebuilt one is refused)
    layout: object  # parallel.shm.BufferLayout
    settings: object  # render.renderer.RenderSettings
    lp_num_threads: int
    segment: object = (
        None  # parallel.shm.Segment, set by the transport (its descriptor is handed over at spawn)
    )
    generation: int = 0  # 0 for the original worker, n for its n-th replacement
    die_with_spawning_thread: bool = (
        False  # the master spawned it from its main thread: PR_SET_PDEATHSIG is safe
    )
    tile_queue: object = (
        None  # parallel.tilequeue.TileQueue under [balance] mode = "tiles" (its memfd goes at spawn)
    )
    cache_file: object = (
        None  # mesh.cache.CacheFile: the master's open cache file (its descriptor goes at spawn)
    )


def leaf_share(tree, db_range: tuple[float, float]) -> tuple[int, int]:
    """The contiguous leaf block a DB range draws (``KdTree.leaf_block``: eqPly's rule, a leaf is
    drawn by the range holding its start)."""
    return tree.leaf_block(db_range)


AUTO_BUDGET_FRACTION = 8
"""``leaf_budget_mb = 0`` gives each worker this fraction (1/8) of the memory available when it
starts: up to eight workers each at its budget cannot exhaust it, and a model whose whole tree is
far below it (the default model's 9 MB against gigabytes) is uploaded whole."""


def budget_bytes(settings) -> int:
    """The settings' ``leaf_budget_mb`` in bytes; 0 there means ``AUTO_BUDGET_FRACTION`` of the
    memory available now (``config.available_memory_bytes``)."""
    if settings.leaf_budget_mb > 0:
        return int(settings.leaf_budget_mb * 2**20)
    from parrender.config import available_memory_bytes

    return available_memory_bytes() // AUTO_BUDGET_FRACTION


def initial_leaves(tree, db_range: tuple[float, float], settings) -> tuple[int, int]:
    """The leaves a worker uploads at start: the whole tree under ``leaf_upload = 'all'`` when it
    fits the settings' budget (``budget_bytes``), else its range's own."""
    from parrender.render.renderer import upload_bytes

    own = leaf_share(tree, db_range)
    if settings.leaf_upload != "all":
        return own
    whole = (0, tree.leaf_count)
    return own if upload_bytes(tree, settings, *whole) > budget_bytes(settings) else whole


def resident_bytes() -> int:
    """This process's resident set size in bytes (Linux ``/proc``), or 0 where unavailable."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _watch_master(spec: WorkerSpec) -> None:
    """Make this process exit as soon as the master does (see the module docstring)."""
    import multiprocessing

    parent = multiprocessing.parent_process()
    if parent is None:  # not started by multiprocessing (a direct call in a test): nothing to watch
        return
    if spec.die_with_spawning_thread:
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass  # not Linux: the watchdog thread below still covers a master that dies
    if os.getppid() != parent.pid:  # the master died before the death signal was armed
        os._exit(MASTER_GONE_EXIT_CODE)

    def watch() -> None:
        # The sentinel is the read end of the spawn pipe, whose write end only the master holds:
        # it turns readable when the master exits, however it exits.
        parent.join()
        os._exit(MASTER_GONE_EXIT_CODE)

    threading.Thread(target=watch, name="parrender-master-watchdog", daemon=True).start()


def worker_main(spec: WorkerSpec, conn) -> None:
    """Entry point of a worker process."""
    # Before the GL driver loads: llvmpipe reads its thread count once, at context creation.
    os.environ["LP_NUM_THREADS"] = str(spec.lp_num_threads)
    # Ctrl-C and a group's SIGTERM are the master's to handle (it stops the workers in order): ignore
    # them, discarding any that arrived while this process started with them blocked (see
    # engine._stop_signals_blocked_in_children), then unblock them. The engine's clean-up still
    # ends a stuck worker with SIGKILL.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    _watch_master(spec)
    try:
        faults = parse_faults(os.environ.get(FAULT_ENV, ""))
        state = _start(spec, faults)
    except BaseException as exc:  # noqa: BLE001 - every start-up failure is reported to the master
        _send(conn, Failed(-1, f"failed to start: {_describe(exc)}"))
        raise SystemExit(ERROR_EXIT_CODE) from None
    _send(conn, Ready(state.info))
    try:
        failed = _serve(spec, state, conn, faults)
    except (EOFError, BrokenPipeError, ConnectionResetError):
        failed = False  # the master is gone: exit quietly, it owns the cleanup
    finally:
        state.close()
    if failed:
        raise SystemExit(ERROR_EXIT_CODE)


def _describe(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}"
    if os.environ.get("PARRENDER_DEBUG"):
        text += "\n" + traceback.format_exc()
    return text


def _send(conn, message) -> None:
    try:
        conn.send(message)
    except (BrokenPipeError, EOFError, OSError):
        pass


class _State:
    """What a started worker holds: its frame buffers, tree, renderer and GL context."""

    def __init__(self, spec: WorkerSpec, memory, tree, renderer, ctx, info):
        self.spec = spec
        self.memory = memory
        self.tree = tree
        self.renderer = renderer
        self.ctx = ctx
        self.info = info
        self.uploaded: tuple[float, int] | None = None  # (seconds, bytes) of this frame's re-upload
        self.budget = budget_bytes(spec.settings)  # fixed at start: the memory available then

    def renderer_for(self, db_range: tuple[float, float]):
        """The renderer, holding every leaf ``db_range`` draws. The first time the range reaches
        beyond what it holds, it uploads afresh the union of both, or, when that would take more
        than the settings' ``leaf_budget_mb``, only the range's own leaves (the rest is dropped).
        The upload's seconds and bytes wait in ``uploaded`` for the frame's figures."""
        from parrender.mesh.cache import validate_leaf_geometry
        from parrender.render.renderer import Renderer

        first, end = leaf_share(self.tree, db_range)
        held = self.renderer.leaf_range
        if first == end or (held[0] <= first and end <= held[1]):
            return self.renderer
        t0 = time.perf_counter()
        grown = (min(first, held[0]), max(end, held[1])) if held[0] < held[1] else (first, end)
        if self.renderer.bytes_for(*grown) > self.budget:
            grown = (first, end)
        validate_leaf_geometry(self.tree, *grown, path=self.spec.cache_path)
        self.renderer.release()
        self.renderer = Renderer(self.ctx, self.tree, self.spec.settings, leaf_range=grown)
        self.uploaded = (time.perf_counter() - t0, int(self.renderer.gpu_bytes))
        return self.renderer

    def take_upload(self) -> tuple[float, int, int]:
        """(seconds, bytes, resident bytes after it) of the upload ``renderer_for`` made for this
        frame, and forget it; (0, 0, 0) when it made none."""
        if self.uploaded is None:
            return 0.0, 0, 0
        (seconds, size), self.uploaded = self.uploaded, None
        return seconds, size, resident_bytes()

    def close(self) -> None:
        """Release the GL context and unmap the frame buffers (and the tile queue)."""
        self.renderer = None
        if self.spec.tile_queue is not None:
            self.spec.tile_queue.close()
        if self.ctx is not None:
            try:
                self.ctx.release()
            except Exception:  # noqa: BLE001, S110 - best effort at exit
                pass
        self.memory.close()


def _start(spec: WorkerSpec, faults: list[Fault]) -> _State:
    t0 = time.perf_counter()
    from parrender.mesh.cache import Expect, load_tree, validate_leaf_geometry
    from parrender.parallel.shm import FrameMemory
    from parrender.render.context import context_info, create_context
    from parrender.render.renderer import Renderer

    memory = FrameMemory(spec.segment, spec.layout)
    t_import = time.perf_counter()
    # The master verified this file; the worker maps it through the master's descriptor (the
    # name may hold another process's rebuild by now) and checks that it is that very file.
    fd = spec.cache_file.fileno() if spec.cache_file is not None else None
    tree = load_tree(
        spec.cache_path, expect=Expect(producer=False, file_id=spec.cache_file_id), verify="header", fd=fd
    )
    leaf_range = initial_leaves(tree, spec.task.share.db_range, spec.settings)
    # the pinned load skips the index pass the master ran; re-check just this worker's share (cheap)
    validate_leaf_geometry(tree, *leaf_range, path=spec.cache_path)
    t_load = time.perf_counter()
    # A task without a device key gets device 0, never the GLCONTEXT_DEVICE_INDEX this process
    # inherited from the master: where a worker renders is the config's decision alone.
    device = 0 if spec.task.device is None else spec.task.device
    ctx = create_context(device)
    t_ctx = time.perf_counter()
    check_faults(faults, spec, "start")
    renderer = Renderer(ctx, tree, spec.settings, leaf_range=leaf_range)
    t_upload = time.perf_counter()
    gl = context_info(ctx)
    info = {
        "pid": os.getpid(),
        "index": spec.index,
        "leaf_range": leaf_range,
        "uploaded_triangles": int(renderer.uploaded_triangles),
        "uploaded_vertices": int(renderer.uploaded_vertices),
        "gpu_bytes": int(renderer.gpu_bytes),
        "vertex_bytes": int(renderer.vertex_buffer_bytes),
        "resident_bytes": resident_bytes(),
        "gl": gl,
        "egl_device": device,
        "lp_num_threads": spec.lp_num_threads,
        "startup": {
            "import_s": t_import - t0,
            "load_s": t_load - t_import,
            "context_s": t_ctx - t_load,
            "upload_s": t_upload - t_ctx,
        },
    }
    return _State(spec, memory, tree, renderer, ctx, info)


def _serve(spec: WorkerSpec, state: _State, conn, faults: list[Fault]) -> bool:
    """Answer the master's messages until ``Stop``; True when it stopped on an error it reported."""
    import numpy as np

    memory = state.memory
    # unorm16 depth transfer: GL reads float32 here (its fastest path for DEPTH32F, measured), and one
    # pass quantises it into the uint16 slot
    depth_scratch = (
        np.empty(spec.layout.slot_pixels, np.float32)
        if spec.depth_slot >= 0 and spec.layout.depth_dtype == "uint16"
        else None
    )
    # under color_mode 'demo' each task shows its own colour, so the decomposition is visible
    demo_color = spec.task.demo_color if spec.settings.color_mode == "demo" else None
    while True:
        message = conn.recv()
        if isinstance(message, Draw):
            frame_id = message.frame_id
            share = message.shares[spec.index]
            try:
                check_faults(faults, spec, "frame", frame_id)
                if message.tiles is not None:  # the tile queue: pull chunks instead of drawing the share
                    from parrender.parallel.tiling import draw_chunks

                    conn.send(draw_chunks(state, spec, message, demo_color, depth_scratch, faults))
                    continue
                renderer = state.renderer_for(share.db_range)
                stats, roi = _render(
                    renderer, memory, spec, share, message.matrices, demo_color, depth_scratch
                )
                stats.upload, stats.upload_bytes, stats.resident_bytes = state.take_upload()
            except Exception as exc:  # noqa: BLE001 - reported, then the worker exits
                _send(conn, Failed(frame_id, f"failed in frame {frame_id}: {_describe(exc)}"))
                return True
            conn.send(Drawn(frame_id, roi, stats))
        elif isinstance(message, Composite):
            frame_id = message.frame_id
            try:
                check_faults(faults, spec, "composite", frame_id)
                # Unpickling the job imported the kernels module, which loads no machine code; this first
                # call loads the cached kernel. Not earlier on purpose: numba initialising its LLVM before
                # llvmpipe compiles its first shaders made every later draw of the worker ~25% slower
                # (measured, db-2 at 1280x720: 66 against 53 ms).
                # the frame's render size (dynamic frame resolution changes it between frames)
                memory.shape_output(message.job.tables.out_shape)
                seconds = message.job.run(memory, message.rois, message.rows)
            except Exception as exc:  # noqa: BLE001
                _send(conn, Failed(frame_id, f"failed compositing frame {frame_id}: {_describe(exc)}"))
                return True
            conn.send(Composited(frame_id, seconds))
        elif isinstance(message, Ping):
            conn.send(Pong(message.frame_id))
        elif isinstance(message, Stop):
            return False
        else:
            _send(conn, Failed(-1, f"got an unknown message {type(message).__name__}"))
            return True


def _render(renderer, memory, spec: WorkerSpec, share, matrices, demo_color, depth_scratch=None):
    """Draw the task's ``share`` of one frame and read its ROI straight into the shared slots; the
    stats and the ROI in eye-image pixels (a pixel compound's task: in its lattice's columns and rows).

    With ``depth_scratch`` (unorm16 depth transfer) the depth goes there first and is quantised
    into the slot; ``stats.quantize`` is that pass's share of ``readback``.
    """
    t0 = time.perf_counter()
    vx, vy, vw, vh = share.viewport
    depth_slot = spec.depth_slot
    result = renderer.render(matrices, size=(vw, vh), db_range=share.db_range, demo_color=demo_color)
    t_draw = time.perf_counter()
    x, y, w, h = result.roi
    read = None  # the framebuffer rectangle a lattice share reads (its ROI's lattice points)
    if share.strided:
        (i0, i1), (j0, j1) = share.lattice_span(0, vx + x, w), share.lattice_span(1, vy + y, h)
        (sx, sy), (px, py) = share.pixel_stride, share.pixel_offset
        x, y, w, h = i0, j0, max(0, i1 - i0), max(0, j1 - j0)
        read = (px + i0 * sx - vx, py + j0 * sy - vy, (w - 1) * sx + 1, (h - 1) * sy + 1)
    else:
        x, y = vx + x, vy + y
    pixels = w * h
    quantize = 0.0
    if pixels:
        color = memory.color_slot(spec.index, pixels)
        if depth_slot < 0:
            depth = None
        else:
            depth = memory.depth_slot(depth_slot, pixels) if depth_scratch is None else depth_scratch[:pixels]
        if read is None:
            renderer.read_into(color, depth, roi=result.roi)
        else:
            renderer.read_lattice_into(color, depth, read, share.pixel_stride)
        if depth_slot >= 0 and depth_scratch is not None:
            from parrender.parallel.compositing.kernels import quantize_depth_unorm16

            t_q = time.perf_counter()
            quantize_depth_unorm16(depth, memory.depth_slot(depth_slot, pixels))
            quantize = time.perf_counter() - t_q
    t_read = time.perf_counter()
    stats = TaskFrameStats(
        cull=result.timings.get("cull", 0.0),
        draw=result.timings.get("draw", t_draw - t0),
        readback=t_read - t_draw,
        busy=t_read - t0,
        leaves=int(result.leaf_count),
        triangles=int(result.triangle_count),
        roi_pixels=int(pixels),
        quantize=quantize if depth_scratch is not None else None,
        level_nodes=result.level_nodes,
        level_triangles=result.level_triangles,
    )
    return stats, (x, y, w, h)
