"""Frame-level speed/accuracy knobs: unorm16 depth transfer and resolution scaling (DFR).

Kernel tests run everywhere; engine tests need EGL and skip cleanly without it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import cached_model

from parrender.config import ConfigError, parse_config, resolve_config
from parrender.decomp.compound import compile_plan, scaled_size, upscale_pairs
from parrender.parallel.compositing.direct_send import split_rows
from parrender.parallel.compositing.kernels import quantize_depth_unorm16
from parrender.parallel.compositing.reference import composite_reference
from parrender.parallel.compositing.tables import CompositeTables, composite
from parrender.parallel.compositing.upscale import upscale, upscale_rows, upscale_tables
from parrender.parallel.shm import BufferLayout, FrameMemory

SIZE = (128, 96)

# PSNR floor of a 0.5-scale bilinear render of synth:sphere:2000 at 128x96 against the full-size
# reference. Measured over spin angles 0, 20, 45, 90: 28.5-28.7 dB; the same upscale misregistered
# by one output pixel gives 25.3-25.7 dB and nearest filtering 26.3-26.4 dB, so 27 dB passes only
# a correctly aligned bilinear upscale of the right image (a blank frame scores 5.7 dB).
HALF_SCALE_MIN_PSNR = 27.0


# ----------------------------------------------------------------------------------------------
# independent numpy statements of the documented rules
# ----------------------------------------------------------------------------------------------


def numpy_quantize(depth: np.ndarray) -> np.ndarray:
    """unorm16 as documented: floor(d * 65535 + 0.5) in float32, clamped to 65534; d >= 1 -> 65535."""
    q = np.floor(depth.astype(np.float32) * np.float32(65535.0) + np.float32(0.5))
    q = np.clip(q, 0, 65534)
    return np.where(depth < 1.0, q, 65535).astype(np.uint16)


def _taps(n_dst: int, n_src: int):
    x = np.arange(n_dst, dtype=np.int64)
    u = np.clip(((2 * x + 1) * n_src - n_dst) * 128 // n_dst, 0, (n_src - 1) * 256)
    return u >> 8, np.minimum((u >> 8) + 1, n_src - 1), u & 255


def numpy_upscale(src: np.ndarray, width: int, height: int, bilinear: bool = True) -> np.ndarray:
    """Resample (h, w) uint32 RGBA8 to (height, width): whole-image numpy version of the kernel's rule."""
    sh, sw = src.shape
    if not bilinear:
        xs = ((2 * np.arange(width) + 1) * sw) // (2 * width)
        ys = ((2 * np.arange(height) + 1) * sh) // (2 * height)
        return np.ascontiguousarray(src[ys][:, xs])
    x0, x1, wx = _taps(width, sw)
    y0, y1, wy = _taps(height, sh)
    ch = np.ascontiguousarray(src).view(np.uint8).reshape(sh, sw, 4).astype(np.int64)
    rows = ch[:, x0] * (256 - wx)[None, :, None] + ch[:, x1] * wx[None, :, None]
    out = (rows[y0] * (256 - wy)[:, None, None] + rows[y1] * wy[:, None, None] + 32768) >> 16
    return np.ascontiguousarray(out.astype(np.uint8)).reshape(height, width * 4).view(np.uint32)


def as_pixels(image: np.ndarray) -> np.ndarray:
    """(H, W, 4) uint8 as (H, W) uint32."""
    return np.ascontiguousarray(image).view(np.uint32).reshape(image.shape[:2])


# ----------------------------------------------------------------------------------------------
# config and plan
# ----------------------------------------------------------------------------------------------


def _engine_config(**engine):
    return parse_config({"engine": engine, "compound": {"mode": "db", "workers": 2}}, "knobs.toml")


def test_config_keys_parse_and_default():
    default = _engine_config()
    assert (
        default.engine.depth_transfer,
        default.engine.resolution_scale,
        default.engine.upscale_filter,
    ) == ("float32", 1.0, "bilinear")
    cfg = _engine_config(depth_transfer="unorm16", resolution_scale=0.5, upscale_filter="nearest")
    assert (cfg.engine.depth_transfer, cfg.engine.resolution_scale, cfg.engine.upscale_filter) == (
        "unorm16",
        0.5,
        "nearest",
    )
    assert _engine_config(resolution_scale=1).engine.resolution_scale == 1.0


@pytest.mark.parametrize("key, value", [
    ("depth_transfer", "float16"), ("depth_transfer", 16), ("resolution_scale", 0), ("resolution_scale", -0.5),
    ("resolution_scale", 1.01), ("resolution_scale", "half"), ("resolution_scale", True),
    ("upscale_filter", "bicubic"),
])  # fmt: skip
def test_config_rejects_bad_values_naming_the_key(key, value):
    with pytest.raises(ConfigError, match=rf"knobs\.toml: engine\.{key}: "):
        _engine_config(**{key: value})


def test_engine_settings_built_in_code_reject_bad_knobs():
    base = resolve_config("db-2")
    for change, key in (
        ({"depth_transfer": "f16"}, "depth_transfer"),
        ({"resolution_scale": 0.0}, "resolution_scale"),
        ({"upscale_filter": "x"}, "upscale_filter"),
        ({"resolution_scale": "1"}, "resolution_scale"),
    ):
        with pytest.raises(ConfigError, match=rf"^engine\.{key}: "):
            dataclasses.replace(base.engine, **change)
    assert dataclasses.replace(base.engine, resolution_scale=1).resolution_scale == 1.0  # canonical float


def test_command_line_flags_override_the_config_and_show_in_the_bench_record(tmp_path):
    import argparse

    from parrender.commands.args import add_run_arguments, apply_engine_arguments
    from parrender.measure.benchmark import config_info
    from parrender.parallel.engine import Engine

    class Model:  # constructing an engine reads no more of the model than this
        tree = None
        cache_path = tmp_path / "x.cache"

    parser = argparse.ArgumentParser()
    add_run_arguments(parser)
    config = resolve_config("db-2")
    assert apply_engine_arguments(config, parser.parse_args([])) is config
    args = parser.parse_args(
        ["--depth-transfer", "unorm16", "--resolution-scale", "0.75", "--upscale-filter", "nearest"]
    )
    changed = apply_engine_arguments(config, args)
    assert (
        changed.engine.depth_transfer,
        changed.engine.resolution_scale,
        changed.engine.upscale_filter,
    ) == ("unorm16", 0.75, "nearest")
    assert changed.engine.compositing == config.engine.compositing
    info = config_info(changed, Engine(changed, Model(), size=(1280, 720)))
    assert info["depth_transfer"] == "unorm16" and info["resolution_scale"] == 0.75
    assert info["upscale_filter"] == "nearest" and info["render_size"] == [960, 540]
    assert [t["viewport"] for t in info["tasks"]] == [[0, 0, 1280, 720]] * 2  # the output plan's tasks
    for bad in ("0", "1.5", "x", "nan"):
        with pytest.raises(SystemExit):
            parser.parse_args(["--resolution-scale", bad])


def test_scaled_size_rounds_half_up_and_clamps_to_one_pixel():
    cfg = resolve_config("db-2")
    assert scaled_size(cfg, (1280, 720), 1.0) == (1280, 720)
    assert scaled_size(cfg, (1280, 720), 0.75) == (960, 540)
    assert scaled_size(cfg, (1280, 720), 0.5) == (640, 360)
    assert scaled_size(cfg, (5, 3), 0.5) == (3, 2)  # 2.5 -> 3 and 1.5 -> 2, not banker's rounding
    assert scaled_size(cfg, (64, 48), 0.001) == (1, 1)
    assert scaled_size(cfg, (1, 1), 0.5) == (1, 1)
    assert scaled_size(cfg, (96, 64), 0.999) == (96, 64)
    side_by_side = resolve_config("eye-2")
    assert side_by_side.eye_layout == "side-by-side"
    assert scaled_size(side_by_side, (64, 48), 0.001) == (2, 1)  # one pixel per eye
    with pytest.raises(ConfigError, match="resolution_scale"):
        scaled_size(cfg, (64, 48), 0.0)


def test_upscale_pairs_map_each_eye_onto_its_full_size_place():
    cfg = resolve_config("eye-2")
    full, low = compile_plan(cfg, (101, 40)), compile_plan(cfg, scaled_size(cfg, (101, 40), 0.5))
    pairs = upscale_pairs(low, full)
    assert pairs == [((0, 0, 25, 20), (0, 0, 50, 40)), ((25, 0, 26, 20), (50, 0, 51, 40))]


# ----------------------------------------------------------------------------------------------
# unorm16 depth: quantisation, layout, compositing kernel
# ----------------------------------------------------------------------------------------------


def test_quantize_matches_the_documented_rule_and_keeps_geometry_off_the_background():
    rng = np.random.default_rng(3)
    depth = np.concatenate([
        rng.random(5000, dtype=np.float32), np.float32([0.0, 1.0, 1.0, np.nextafter(np.float32(1), np.float32(0))]),
        np.float32([65534.5 / 65535, 0.5 / 65535, 1.5 / 65535]),
    ])  # fmt: skip
    out = np.empty(depth.size, np.uint16)
    quantize_depth_unorm16(depth, out)
    np.testing.assert_array_equal(out, numpy_quantize(depth))
    assert np.all(out[depth >= 1.0] == 65535)
    assert out[depth < 1.0].max() == 65534, "geometry just short of the far plane must not become background"
    order = np.argsort(depth, kind="stable")
    assert np.all(np.diff(out[order].astype(np.int64)) >= 0), "quantisation keeps the depth order"


def _db_plan(workers: int, size=SIZE):
    return compile_plan(parse_config({"compound": {"mode": "db", "workers": workers}}, "db.toml"), size)


@pytest.mark.parametrize("workers", [2, 4])
def test_uint16_layout_halves_the_depth_bytes(workers):
    plan = _db_plan(workers)
    f32 = BufferLayout.for_plan(plan, "float32")
    u16 = BufferLayout.for_plan(plan, "uint16")
    assert f32.depth_slots == u16.depth_slots == workers
    assert u16.depth_bytes * 2 == f32.depth_bytes == workers * f32.slot_pixels * 4
    assert f32.nbytes - u16.nbytes >= u16.depth_bytes - 64  # the rest of the segment is unchanged
    memory = FrameMemory.create(u16)
    try:
        assert memory.layers_depth.dtype == np.uint16 and memory.layers_depth.nbytes == u16.depth_bytes
        assert memory.depth_slot(1, 10).dtype == np.uint16
    finally:
        memory.close()
    with pytest.raises(ValueError, match="depth_dtype"):
        BufferLayout.for_plan(plan, "float16")


def _random_db_scene(rng, K, W, H, ties: bool):
    rects = [(0, 0, W, H)]
    tables = CompositeTables.from_lists(rects, [list(range(K))], out_shape=(H, W))
    color = rng.integers(0, 2**32, size=(K, W * H), dtype=np.uint32)
    if ties:  # few distinct depths: many exact ties, which the earlier task must win
        depth = rng.choice(np.float32([0.1, 0.3, 0.30000001, 0.7, 1.0]), size=(K, W * H)).astype(np.float32)
    else:
        depth = rng.random(size=(K, W * H), dtype=np.float32)
        depth[:, ::7] = 1.0
    # partial ROIs so the kernel's scratch paths (not only the full-row shortcuts) run
    rois = np.array(
        [[0, 0, W, H]] + [[k, k % H, W - 2 * k, H - (k % H)] for k in range(1, K)], dtype=np.int64
    )
    packed = np.empty_like(depth)
    for k in range(K):
        x, y, w, h = rois[k]
        packed[k, : w * h] = depth[k].reshape(H, W)[y : y + h, x : x + w].ravel()
    return tables, color, packed, np.arange(K, dtype=np.int64), rois


@pytest.mark.parametrize("K, ties", [(2, False), (2, True), (4, True), (8, False)])
def test_uint16_compositing_equals_float32_compositing_of_the_same_quantized_depths(K, ties):
    rng = np.random.default_rng(K * 10 + ties)
    W, H = 37, 23
    tables, color, depth, slots, rois = _random_db_scene(rng, K, W, H, ties)
    quantized = np.empty(depth.shape, np.uint16)
    for k in range(K):
        quantize_depth_unorm16(depth[k], quantized[k])
    # the same quantised values as float32 (q / 65535 is strictly increasing in q; 65535 -> 1.0)
    as_float = (quantized.astype(np.float64) / 65535.0).astype(np.float32)
    bg = 0xFF102030
    out_u16 = np.zeros((H, W), np.uint32)
    out_f32 = np.zeros((H, W), np.uint32)
    composite(tables, out_u16, color, quantized, slots, rois, bg)
    composite(tables, out_f32, color, as_float, slots, rois, bg)
    np.testing.assert_array_equal(out_u16, out_f32)
    expected = np.zeros((H, W), np.uint32)
    arrays = tables.kernel_arrays()
    composite_reference(expected, color, quantized, *arrays.values(), slots, rois, bg, 0, H)
    np.testing.assert_array_equal(out_u16, expected)
    # row bands (direct send) give the same bytes with uint16 depth too
    banded = np.zeros((H, W), np.uint32)
    for band in split_rows(H, 3):
        composite(tables, banded, color, quantized, slots, rois, bg, band)
    np.testing.assert_array_equal(banded, out_u16)


def test_uint16_ties_keep_the_earlier_task_and_far_plane_is_background():
    W, H = 4, 1
    tables = CompositeTables.from_lists([(0, 0, W, H)], [[0, 1]], out_shape=(H, W))
    color = np.array([[1, 1, 1, 1], [2, 2, 2, 2]], np.uint32)
    depth = np.array([[100, 100, 65535, 7], [100, 99, 65535, 65535]], np.uint16)
    out = np.zeros((H, W), np.uint32)
    composite(tables, out, color, depth, [0, 1], np.array([[0, 0, W, H]] * 2), 9)
    assert out.ravel().tolist() == [1, 2, 9, 1]


# ----------------------------------------------------------------------------------------------
# upscaling kernel
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "src_size, dst_size",
    [
        ((64, 48), (128, 96)),
        ((96, 72), (128, 96)),
        ((7, 5), (23, 11)),
        ((1, 1), (9, 4)),
        ((3, 1), (10, 6)),
        ((16, 9), (16, 9)),
    ],
)
@pytest.mark.parametrize("bilinear", [True, False])
def test_upscale_kernel_equals_numpy(src_size, dst_size, bilinear):
    rng = np.random.default_rng(sum(src_size) + sum(dst_size))
    (sw, sh), (dw, dh) = src_size, dst_size
    src = rng.integers(0, 2**32, size=(sh, sw), dtype=np.uint32)
    tables = upscale_tables([((0, 0, sw, sh), (0, 0, dw, dh))], src_size, dst_size)
    out = np.zeros((dh, dw), np.uint32)
    upscale(out, src, tables, bilinear)
    np.testing.assert_array_equal(out, numpy_upscale(src, dw, dh, bilinear))
    banded = np.zeros((dh, dw), np.uint32)
    for band in split_rows(dh, 4)[::-1]:  # any order, as direct-send workers finish
        upscale(banded, src, tables, bilinear, band)
    np.testing.assert_array_equal(banded, out)


def test_upscale_constant_image_stays_constant_and_identity_is_a_copy():
    src = np.full((5, 7), 0x80FF4001, np.uint32)
    out = np.zeros((31, 17), np.uint32)
    upscale(out, src, upscale_tables([((0, 0, 7, 5), (0, 0, 17, 31))], (7, 5), (17, 31)))
    assert np.all(out == 0x80FF4001)
    rng = np.random.default_rng(0)
    src = rng.integers(0, 2**32, size=(9, 13), dtype=np.uint32)
    same = np.zeros_like(src)
    upscale(same, src, upscale_tables([((0, 0, 13, 9), (0, 0, 13, 9))], (13, 9), (13, 9)))
    np.testing.assert_array_equal(same, src)


def test_upscale_side_by_side_eyes_do_not_bleed():
    left, right = 0xFF0000FF, 0xFFFF0000
    src = np.empty((4, 6), np.uint32)
    src[:, :3], src[:, 3:] = left, right
    pairs = [((0, 0, 3, 4), (0, 0, 7, 8)), ((3, 0, 3, 4), (7, 0, 7, 8))]
    out = np.zeros((8, 14), np.uint32)
    upscale(out, src, upscale_tables(pairs + pairs[:1], (6, 4), (14, 8)))  # a repeated pair counts once
    assert np.all(out[:, :7] == left) and np.all(out[:, 7:] == right)


def test_upscale_tables_validation():
    with pytest.raises(ValueError, match="outside"):
        upscale_tables([((0, 0, 5, 4), (0, 0, 8, 8))], (4, 4), (8, 8))
    with pytest.raises(ValueError, match="empty"):
        upscale_tables([((0, 0, 0, 4), (0, 0, 8, 8))], (4, 4), (8, 8))
    with pytest.raises(ValueError, match="overlap"):
        upscale_tables([((0, 0, 2, 4), (0, 0, 5, 8)), ((2, 0, 2, 4), (4, 0, 4, 8))], (4, 4), (8, 8))
    tables = upscale_tables([((0, 0, 4, 4), (0, 0, 8, 8))], (4, 4), (8, 8))
    with pytest.raises(ValueError, match="src"):
        upscale(np.zeros((8, 8), np.uint32), np.zeros((4, 4), np.int32), tables)
    with pytest.raises(ValueError, match="outside"):
        upscale(np.zeros((8, 7), np.uint32), np.zeros((4, 4), np.uint32), tables)
    assert upscale_rows.targetoptions.get("nogil") is True


# ----------------------------------------------------------------------------------------------
# the engine (EGL)
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def model(tmp_path_factory, ctx):
    return cached_model(tmp_path_factory, "synth:sphere:2000")


@pytest.fixture(scope="module")
def camera():
    from parrender.render.camera import spin_camera

    return spin_camera(20)


def with_engine(name: str, **engine):
    base = resolve_config(name)
    return dataclasses.replace(base, engine=dataclasses.replace(base.engine, **engine))


def reference(engine, model, camera, ctx, plan=None):
    from parrender.parallel.engine import render_reference

    plan = plan or engine.output_plan
    return render_reference(
        plan, model.tree, camera, engine.settings, eye_base=engine.config.eye_base, ctx=ctx
    )


def test_engine_unorm16_depth_db2_matches_reference(model, camera, ctx):
    from parrender.measure.quality import image_error
    from parrender.parallel.engine import Engine

    with Engine(with_engine("db-2"), model, size=SIZE) as plain, \
         Engine(with_engine("db-2", depth_transfer="unorm16"), model, size=SIZE) as quantized:  # fmt: skip
        image_f32 = plain.render(camera)
        image_u16 = quantized.render(camera)
        assert quantized.memory.layers_depth.dtype == np.uint16
        assert quantized.layout.depth_bytes * 2 == plain.layout.depth_bytes
        stats = quantized.last_timings.workers
        assert all(s.quantize is not None for s in stats)
        assert all(s.quantize is None for s in plain.last_timings.workers)
        ref = reference(quantized, model, camera, ctx)
    assert image_u16.shape == (SIZE[1], SIZE[0], 4)
    error = image_error(image_u16, ref)
    assert error.passes_icet_rule, error
    assert image_error(image_u16, image_f32).passes_icet_rule


def test_engine_scale_one_is_the_unscaled_engine(model, camera, ctx):
    from parrender.parallel.engine import Engine

    # 0.999 rounds back to the full size: nothing may change, not even the layout
    with Engine(with_engine("single", resolution_scale=0.999), model, size=(96, 64)) as engine:
        assert not engine.upscaling and engine.plan is engine.output_plan
        assert engine.layout == BufferLayout.for_plan(compile_plan(engine.config, (96, 64)))
        image = engine.render(camera)
        assert engine.last_timings.upscale == 0.0
        ref = reference(engine, model, camera, ctx)
    np.testing.assert_array_equal(image, ref)  # one worker: exactly the single-context frame


@pytest.mark.parametrize("name, compositing", [("2d-2", "direct-send"), ("eye-2", "serial")])
def test_engine_half_scale_is_the_upscaled_half_size_render(name, compositing, model, camera, ctx):
    from parrender.measure.quality import image_error
    from parrender.parallel.engine import Engine

    with Engine(with_engine(name, resolution_scale=0.5, compositing=compositing), model, size=SIZE) as engine:
        assert engine.upscaling and engine.plan.output_size == (SIZE[0] // 2, SIZE[1] // 2)
        image = engine.render(camera)
        assert engine.last_timings.upscale > 0.0
        low = as_pixels(reference(engine, model, camera, ctx, plan=engine.plan))
        full = reference(engine, model, camera, ctx)
    assert image.shape == (SIZE[1], SIZE[0], 4)
    expected = np.empty((SIZE[1], SIZE[0]), np.uint32)
    for (sx, sy, sw, sh), (dx, dy, dw, dh) in upscale_pairs(engine.plan, engine.output_plan):
        expected[dy : dy + dh, dx : dx + dw] = numpy_upscale(low[sy : sy + sh, sx : sx + sw], dw, dh)
    np.testing.assert_array_equal(as_pixels(image), expected)
    if name == "2d-2":
        assert image_error(image, full).psnr > HALF_SCALE_MIN_PSNR


def test_engine_half_scale_db2_upscales_the_composited_frame(model, camera, ctx):
    from parrender.measure.quality import image_error
    from parrender.parallel.engine import Engine

    config = with_engine("db-2", resolution_scale=0.5, depth_transfer="unorm16")
    with Engine(config, model, size=SIZE) as engine:
        image = engine.render(camera)
        low = engine.memory.output.copy()  # the composited half-size frame the master upscaled
        assert engine.last_timings.upscale > 0.0
        full = reference(engine, model, camera, ctx)
    np.testing.assert_array_equal(as_pixels(image), numpy_upscale(low, *SIZE))
    assert image_error(image, full).psnr > HALF_SCALE_MIN_PSNR


def test_engine_scale_down_to_one_pixel(model, camera, ctx):
    from parrender.parallel.engine import Engine

    with Engine(with_engine("db-2", resolution_scale=0.01), model, size=(64, 48)) as engine:
        assert engine.plan.output_size == (1, 1)
        image = engine.render(camera)
        pixel = engine.memory.output[0, 0]
    assert image.shape == (48, 64, 4)
    assert np.all(as_pixels(image) == pixel)  # a 1x1 image upscales to a flat one
