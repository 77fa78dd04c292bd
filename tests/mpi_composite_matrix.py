"""IceT's test matrix under ``mpiexec -n N python tests/mpi_composite_matrix.py [--gl]``: one launch runs every
strategy x {db, 2d, 2d over db} x {float32, unorm16 depth} (plus radix-k with small k and interlaced images)
on synthetic rank images, and with ``--gl`` ranks rendering DB ranges with ``render_frame`` against the
single-context frame. Root prints one JSON line (``{"ranks": N, "passed": [...], "failed": [...],
"skipped": [...]}``) and the launch exits 1 if anything failed. Driven by ``test_cluster_compositing_mpi.py``.
"""

from __future__ import annotations

import json
import sys
import traceback
from pathlib import Path

import numpy as np

# this checkout's package and the tests' helpers, whatever is installed (the script runs as a file)
sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parent)]

from mpi_images import MODES, reference_frame, synthetic_ranks

from parrender.cluster.comm import MPICommunicator
from parrender.cluster.compositing import STRATEGIES, RankImage, roi_of

H, W = 47, 61  # odd sizes: pieces start and end mid-row


def synthetic_cases(comm, passed, failed):
    """Every strategy x mode x depth dtype, and a few options, on synthetic images."""
    n = comm.size
    cases = [
        (name, mode, dtype, {})
        for name in sorted(STRATEGIES)
        for mode in MODES
        for dtype in (np.float32, np.uint16)
    ]
    cases += [
        ("radix-k", "db", np.uint16, {"k": 2}),
        ("radix-k", "2d-db", np.float32, {"k": 3}),
        ("binary-swap", "2d-db", np.uint16, {"interlace": True}),
        ("radix-k", "db", np.float32, {"interlace": True}),
    ]
    for index, (name, mode, dtype, options) in enumerate(cases):
        label = f"{name}{options or ''}/{mode}/{np.dtype(dtype).name}"
        root = index % n  # every rank takes a turn as root
        images = synthetic_ranks(n, H, W, mode, dtype, seed=100 * n + index)
        frame, stats = STRATEGIES[name].composite(comm, images[comm.rank], root, **options)
        ok = frame is None if comm.rank != root else np.array_equal(frame, reference_frame(images))
        # every rank's verdict and byte counts to rank 0, which keeps the record whoever was root
        results = comm.gather_object((ok, stats.bytes_sent, stats.bytes_received))
        if comm.rank == 0:
            good = all(o for o, _, _ in results) and sum(r[1] for r in results) == sum(r[2] for r in results)
            (passed if good else failed).append(label)


def gl_case(comm, passed, failed, skipped):
    """Ranks render DB ranges of one model with ``render_frame``; the composite equals the single-context frame."""
    from parrender.measure.quality import image_error
    from parrender.mesh.model import load_model
    from parrender.mesh.tree import BuildParams
    from parrender.parallel.compositing.kernels import quantize_depth_unorm16
    from parrender.parallel.pixels import color_pixel
    from parrender.render.camera import spin_camera
    from parrender.render.context import ContextError
    from parrender.render.renderer import RenderSettings
    from parrender.render.single import default_context, render_frame

    try:
        default_context()
        ok = True
    except ContextError as exc:
        ok = str(exc)
    oks = comm.gather_object(ok)
    verdict = comm.bcast_object(None if comm.rank else next((o for o in oks if o is not True), True))
    if verdict is not True:
        skipped.append(f"gl: no EGL ({verdict})")
        return
    model = load_model("synth:torus_knot:30000", BuildParams(max_leaf_triangles=1000), cache=False)
    settings = RenderSettings()
    camera = spin_camera(25)
    size = (160, 96)
    n, me = comm.size, comm.rank
    part = render_frame(model.tree, camera, size, settings, db_range=(me / n, (me + 1) / n))
    color = np.ascontiguousarray(part.color).view(np.uint32).reshape(size[1], size[0])
    bg = int(color_pixel(settings.background))
    inside = _roi_contains(part.result.roi, roi_of(part.depth))
    reference = render_frame(model.tree, camera, size, settings).color if me == 0 else None
    for dtype in (np.float32, np.uint16):
        depth = np.ascontiguousarray(part.depth, np.float32)
        if dtype == np.uint16:
            q = np.empty(depth.size, np.uint16)
            quantize_depth_unorm16(depth.reshape(-1), q)
            depth = q.reshape(depth.shape)
        for name in sorted(STRATEGIES):
            frame, _ = STRATEGIES[name].composite(comm, RankImage(color, depth, part.result.roi, bg))
            rois = comm.gather_object(inside)
            if me == 0:
                image = frame.view(np.uint8).reshape(size[1], size[0], 4)
                err = image_error(image, reference)
                label = f"gl/{name}/{np.dtype(dtype).name}"
                good = err.passes_icet_rule and all(rois) and image[..., :3].max() > 0
                (passed if good else failed).append(label if good else f"{label}: {err}, rois {rois}")


def _roi_contains(outer, inner) -> bool:
    if inner[2] == 0 or inner[3] == 0:
        return True
    return (
        outer[0] <= inner[0]
        and outer[1] <= inner[1]
        and inner[0] + inner[2] <= outer[0] + outer[2]
        and inner[1] + inner[3] <= outer[1] + outer[3]
    )


def main() -> int:
    """Run the matrix on every rank; root prints the JSON summary."""
    comm = MPICommunicator()
    passed: list[str] = []
    failed: list[str] = []
    skipped: list[str] = []
    try:
        synthetic_cases(comm, passed, failed)
        if "--gl" in sys.argv[1:]:
            gl_case(comm, passed, failed, skipped)
    except Exception:  # noqa: BLE001
        # one rank failing would leave the others waiting: end them all with the traceback
        comm.abort(3, f"rank {comm.rank}: " + traceback.format_exc())
    if comm.rank == 0:
        print(
            json.dumps({"ranks": comm.size, "passed": passed, "failed": failed, "skipped": skipped}),
            flush=True,
        )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
