"""Pixel compounds: interleaved pixel lattices, bit for bit the single-context frame.

Config checks (every bad ``pixel`` value is a one-line error naming the key), the lattice
arithmetic of shares, the lattice compositing kernel against its numpy statement, and the engine
against ``render_reference`` for several kernels, odd sizes, and nested inside and around 2d and db.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import cached_model, egl_or_skip

from parrender.config import COMPOSITING, ConfigError, load_config, parse_config, shipped_config_dir
from parrender.decomp.compound import compile_plan
from parrender.decomp.share import CompositeOp, Share, lattices_meet


def pixel_compound(kernel, size=None, **extra):
    """A config document: a pixel compound of the ``kernel = (w, h)`` lattices, explicit children."""
    w, h = kernel
    doc = {
        "compound": {
            "mode": "pixel",
            "children": [{"pixel": [x, y, w, h]} for y in range(h) for x in range(w)],
        }
    }
    doc["compound"].update(extra)
    if size is not None:
        doc["output"] = {"size": list(size)}
    return doc


@pytest.mark.parametrize("children, where, words", [
    ([{"pixel": [0, 0, 0, 1]}], "compound.children[0].pixel", "at least 1"),
    ([{"pixel": [0, 0, -2, 1]}, {"pixel": [1, 0, -2, 1]}], "compound.children[0].pixel", "at least 1"),
    ([{"pixel": [2, 0, 2, 1]}, {"pixel": [1, 0, 2, 1]}], "compound.children[0].pixel", "0 <= x < w"),
    ([{"pixel": [0, -1, 1, 2]}, {"pixel": [0, 1, 1, 2]}], "compound.children[0].pixel", "0 <= y < h"),
    ([{"pixel": [0.0, 0, 2, 1]}, {"pixel": [1, 0, 2, 1]}], "compound.children[0].pixel", "four integers"),
    ([{"pixel": [0, 0, 2]}, {"pixel": [1, 0, 2, 1]}], "compound.children[0].pixel", "four integers"),
    ([{"pixel": [0, 0, True, 1]}], "compound.children[0].pixel", "four integers"),
    ([{"pixel": "0 0 2 1"}], "compound.children[0].pixel", "four integers"),
    ([{"pixel": [0, 0, 2, 1]}, {"pixel": [0, 0, 2, 1]}], "compound.children[1].pixel", "also child 0"),
    ([{"pixel": [0, 0, 2, 1]}, {"pixel": [1, 0, 3, 1]}], "compound.children", "differ"),
    ([{"pixel": [0, 0, 2, 1]}, {"pixel": [1, 0, 2, 1]}, {"pixel": [0, 0, 3, 1]}], "compound.children", "differ"),
    ([{"pixel": [0, 0, 3, 1]}, {"pixel": [1, 0, 3, 1]}], "compound.children", "needs 3 children"),
    ([{"pixel": [0, 0, 2, 1]}, {}], "compound.children[1]", "not this one"),
])  # fmt: skip
def test_bad_pixel_kernels_are_config_errors_naming_the_key(children, where, words):
    with pytest.raises(ConfigError) as err:
        parse_config({"compound": {"mode": "pixel", "children": children}}, "p.toml")
    message = str(err.value)
    assert message.startswith(f"p.toml: {where}:") and words in message and "\n" not in message, message


def test_pixel_key_only_under_a_pixel_compound_and_kernels_must_fit():
    with pytest.raises(ConfigError, match=r"compound.children\[0\].pixel: only children of a 'pixel'"):
        parse_config({"compound": {"mode": "db", "children": [{"pixel": [0, 0, 1, 1]}]}}, "p.toml")
    # a kernel wider than the output is refused at the config's own size ...
    config = parse_config(pixel_compound((5, 1), size=(4, 3)), "p.toml")
    with pytest.raises(
        ConfigError, match=r"p.toml: compound.children: at 4x3, a 5 x 1 pixel kernel does not fit"
    ):
        compile_plan(config)
    with pytest.raises(ConfigError, match="does not fit"):
        compile_plan(parse_config(pixel_compound((1, 4), size=(4, 3)), "p.toml"))
    # ... while a smaller render of it (resolution scale, a test size) leaves the missed children empty
    plan = compile_plan(config, (3, 3))
    assert [t.share.is_empty for t in plan.tasks] == [False, False, False, True, True]


def test_lattice_arithmetic_of_odd_areas():
    share = Share("mono", 0, (3, 1, 6, 5), pixel_stride=(2, 3), pixel_offset=(0, 2))
    # columns 4, 6, 8 of 3..8 and rows 2, 5 of 1..5
    assert share.lattice_span(0, 3, 6) == (2, 5) and share.lattice_span(1, 1, 5) == (0, 2)
    assert share.compact_size() == (3, 2) and not share.is_empty
    assert Share("mono", 0, (0, 0, 1, 4), pixel_stride=(2, 1), pixel_offset=(1, 0)).is_empty
    a, b = (
        Share("mono", 0, (0, 0, 8, 8), pixel_stride=s, pixel_offset=o)
        for s, o in (((2, 1), (0, 0)), ((4, 1), (2, 0)))
    )
    assert lattices_meet(a, b) and not lattices_meet(a, dataclasses.replace(b, pixel_offset=(1, 0)))


def test_kernels_compose_with_the_parents_lattice_and_area():
    doc = {"compound": {"mode": "2d", "children": [
        {"viewport": [0.0, 0.0, 0.5, 1.0], "mode": "pixel", "workers": 2},
        {"viewport": [0.5, 0.0, 0.5, 1.0], "mode": "pixel", "children": [
            {"pixel": [0, 0, 2, 1], "mode": "pixel", "children": [{"pixel": [0, 0, 1, 2]}, {"pixel": [0, 1, 1, 2]}]},
            {"pixel": [1, 0, 2, 1]}]}]}}  # fmt: skip
    plan = compile_plan(parse_config(doc), (9, 5))
    lattices = [(t.share.viewport, t.share.pixel_stride, t.share.pixel_offset) for t in plan.tasks]
    # the right tile starts at column 5 (odd): its kernel counts from there
    assert lattices == [((0, 0, 5, 5), (2, 1), (0, 0)), ((0, 0, 5, 5), (2, 1), (1, 0)),
                        ((5, 0, 4, 5), (2, 2), (1, 0)), ((5, 0, 4, 5), (2, 2), (1, 1)),
                        ((5, 0, 4, 5), (2, 1), (0, 0))]  # fmt: skip
    assert {r.op for r in plan.regions} == {CompositeOp.INTERLEAVE}
    assert not any(t.needs_depth for t in plan.tasks), "disjoint lattices meet nowhere: no depth"


def test_pixel_plans_transfer_depth_only_where_lattices_meet():
    pixel_of_db = compile_plan(
        parse_config(
            {
                "compound": {
                    "mode": "pixel",
                    "children": [
                        {"pixel": [0, 0, 2, 1], "mode": "db", "workers": 2},
                        {"pixel": [1, 0, 2, 1]},
                    ],
                }
            }
        ),
        (8, 4),
    )
    assert [t.needs_depth for t in pixel_of_db.tasks] == [True, True, False]
    db_of_pixel = compile_plan(
        parse_config(
            {
                "compound": {
                    "mode": "db",
                    "children": [{"mode": "pixel", "workers": 2}, {"mode": "pixel", "workers": 2}],
                }
            }
        ),
        (8, 4),
    )
    assert all(t.needs_depth for t in db_of_pixel.tasks)
    assert {r.op for r in db_of_pixel.regions} == {CompositeOp.DEPTH_MIN}


def test_moved_pixel_shares_are_checked():
    plan = compile_plan(load_config(shipped_config_dir() / "pixel-2.toml"), (64, 48))
    a, b = plan.shares
    assert plan.with_shares([a, b]).shares == plan.shares
    for words, shares in {
        "pixel stride": [dataclasses.replace(a, pixel_stride=(1, 1), pixel_offset=(0, 0)), b],
        "offset": [a, dataclasses.replace(b, pixel_offset=(0, 0))],
        "not 1": [dataclasses.replace(a, db_range=(0.0, 0.5)), b],
    }.items():
        with pytest.raises(ValueError, match=words):
            plan.with_shares(shares)


def test_random_nestings_compile_or_refuse_in_one_line():
    import random

    from parrender.parallel.compositing.tables import FrameComposite

    rng = random.Random(7)

    def node(depth):
        if depth > 2 or rng.random() < 0.3:
            return {}
        return {
            "mode": rng.choice(["2d", "db", "pixel", "subpixel"]),
            "children": [node(depth + 1) for _ in range(rng.randint(1, 3))],
        }

    compiled = 0
    for _ in range(600):
        doc = node(0) or {"mode": "pixel", "workers": 2}
        try:
            plan = compile_plan(parse_config({"compound": doc}), (rng.randint(1, 9), rng.randint(1, 9)))
        except ConfigError as exc:
            assert "\n" not in str(exc) and "cannot lie inside" in str(exc), exc
            continue
        # compile_plan checked every pixel's owners; the compositing tables accept the depth plan
        FrameComposite.for_plan(plan, 0)
        compiled += 1
    assert compiled > 200


# ---------------------------------------------------------------------------------- the kernel


def random_lattice_frame(rng, depth_dtype, kind="depth"):
    """Random tasks on random lattices over random regions, sample groups and ROIs: the kernel's inputs.

    ``kind``: "depth" (every task has depth), "groups" (no depth, every task its own sample group,
    some unstrided) or "interleave" (no depth, one group, the disjoint lattices of a 3 x 2 kernel).
    """
    from parrender.parallel.compositing.tables import CompositeTables

    T = 7 if kind != "interleave" else 6
    S = 40 * 30
    strides = rng.integers(1, 4, size=(T, 2))
    if kind == "groups":
        strides[: T // 2] = 1
    offsets = np.stack([rng.integers(0, s) for s in strides.ravel()]).reshape(T, 2)
    if kind == "interleave":
        strides[:] = (3, 2)
        offsets = np.array([(x, y) for y in range(2) for x in range(3)])
    lattice = np.concatenate([strides, offsets], axis=1)
    groups = {"depth": rng.integers(0, 3, size=T), "groups": np.arange(T), "interleave": np.zeros(T, int)}[
        kind
    ]
    rects = [(0, 0, 17, 11), (17, 0, 13, 11), (0, 11, 30, 9)]
    tasks = [sorted(rng.choice(T, size=rng.integers(1, T + 1), replace=False).tolist()) for _ in rects]
    color = rng.integers(0, 2**32, size=(T, S), dtype=np.uint64).astype(np.uint32)
    if depth_dtype == "uint16":
        depth = rng.integers(0, 65536, size=(T, S)).astype(np.uint16)
    else:
        depth = rng.uniform(0.0, 1.2, size=(T, S)).astype(np.float32).clip(0.0, 1.0)
    rois = np.zeros((T, 4), dtype=np.int64)
    for t in range(T):
        w, h = int(rng.integers(0, 20)), int(rng.integers(0, 20))
        rois[t] = (rng.integers(-2, 10), rng.integers(-2, 10), w, h)
    tables = CompositeTables.from_lists(
        rects,
        tasks,
        offsets=[(3, 2)] * 3,
        masks=[0xFFFFFFFF, 0x00FF00FF, 0xFFFFFFFF],
        n_tasks=T,
        out_shape=(24, 36),
        lattice=lattice,
        groups=groups,
    )
    slots = np.arange(T, dtype=np.int64) if kind == "depth" else np.full(T, -1, dtype=np.int64)
    return tables, color, depth, slots, rois


@pytest.mark.parametrize("kind, depth_dtype", [("depth", "float32"), ("depth", "uint16"), ("groups", "float32"),
                                               ("interleave", "float32")])  # fmt: skip
@pytest.mark.parametrize("seed", range(5))
def test_lattice_kernel_matches_its_numpy_statement(seed, kind, depth_dtype):
    from parrender.parallel.compositing.reference import composite_lattice_reference, composite_reference
    from parrender.parallel.compositing.tables import composite

    rng = np.random.default_rng(seed)
    tables, color, depth, slots, rois = random_lattice_frame(rng, depth_dtype, kind)
    split = tables.split
    rects, offsets, masks, ptr, tasks, local, _, lattice = split.lattice
    out = rng.integers(0, 2**32, size=(24, 36), dtype=np.uint64).astype(np.uint32)
    expected = out.copy()
    composite_lattice_reference(
        expected,
        color,
        depth,
        rects,
        offsets,
        masks,
        ptr,
        tasks,
        local,
        lattice,
        slots,
        rois,
        0xFF102030,
        0,
        24,
    )
    # regions of one unstrided group run the other kernel
    composite_reference(expected, color, depth, *split.classic, slots, rois, 0xFF102030, 0, 24)
    composite(tables, out, color, depth, slots, rois, background=0xFF102030, rows=(0, 10))
    composite(tables, out, color, depth, slots, rois, background=0xFF102030, rows=(10, 24))
    assert np.array_equal(out, expected)


def test_tasks_without_depth_may_share_a_region_not_a_pixel_of_their_group():
    from parrender.parallel.compositing.tables import CompositeTables

    def tables(lattice, groups=None):
        return CompositeTables.from_lists([(0, 0, 4, 4)], [[0, 1]], n_tasks=2, lattice=lattice, groups=groups)

    tables([(2, 1, 0, 0), (2, 1, 1, 0)]).check_depth_rule([-1, -1])
    tables([(1, 1, 0, 0), (1, 1, 0, 0)], groups=[0, 1]).check_depth_rule([-1, -1])
    with pytest.raises(ValueError, match="no depth but shares pixels"):
        tables([(2, 1, 0, 0), (4, 1, 2, 0)]).check_depth_rule([0, -1])
    with pytest.raises(ValueError, match="0 <= offset < stride"):
        tables([(2, 1, 2, 0), (2, 1, 1, 0)])


# ---------------------------------------------------------------------------------- the engine


def warm_lattice_kernel():
    """Compile (or load) the lattice kernel here, with the types workers call it with: a cold numba
    cache would otherwise have every worker compile it at once, past the frame timeout on a busy machine."""
    import types

    from parrender.parallel.compositing.tables import FrameComposite

    plan = compile_plan(
        parse_config(
            {
                "compound": {
                    "mode": "pixel",
                    "children": [
                        {"pixel": [0, 0, 2, 1], "mode": "db", "workers": 2},
                        {"pixel": [1, 0, 2, 1]},
                    ],
                }
            }
        ),
        (8, 4),
    )
    job = FrameComposite.for_plan(plan, 0)
    for dtype in ("float32", "uint16"):
        memory = types.SimpleNamespace(
            output=np.zeros((4, 8), np.uint32),
            layers_color=np.zeros((3, 32), np.uint32),
            layers_depth=np.zeros((2, 32), dtype),
        )
        job.run(memory, np.zeros((3, 4), np.int64), (0, 4))


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    warm_lattice_kernel()
    from parrender.mesh.tree import BuildParams

    return cached_model(tmp_path_factory, "synth:torus_knot:20000", BuildParams(max_leaf_triangles=1000))


@pytest.fixture(scope="module")
def gl():
    return egl_or_skip()


@pytest.fixture(scope="module")
def camera():
    from parrender.render.camera import spin_camera

    return spin_camera(40)


def engine_and_reference(doc, model, camera, gl, size, strategy="serial"):
    """The engine's frame of config ``doc`` and the single-context reference of its plan."""
    from parrender.parallel.engine import Engine, render_reference

    config = parse_config({**doc, "engine": {"compositing": strategy, **doc.get("engine", {})}})
    with Engine(config, model, size=size) as engine:
        image = engine.render(camera)
        plan, settings = engine.plan, engine.settings
    return image, render_reference(plan, model.tree, camera, settings, ctx=gl), plan


@pytest.mark.parametrize("kernel, size", [((2, 1), (97, 63)), ((1, 2), (96, 61)), ((2, 2), (95, 65)),
                                          ((3, 2), (61, 43))])  # fmt: skip
def test_pixel_compound_is_the_single_context_image_bit_for_bit(kernel, size, model, camera, gl):
    image, reference, plan = engine_and_reference(pixel_compound(kernel), model, camera, gl, size)
    assert plan.worker_count == kernel[0] * kernel[1]
    assert np.array_equal(image, reference)
    assert (image[..., :3].max(axis=2) > 0).mean() > 0.05, "something was drawn"


@pytest.mark.parametrize(
    "name, strategy",
    [pytest.param(n, s, id=f"{n}-{s}") for n in ("pixel-2", "2d-pixel-4") for s in COMPOSITING],
)
def test_shipped_pixel_configs_bit_for_bit_with_every_strategy(
    name, strategy, model, camera, gl, engine_shelf
):
    from parrender.parallel.engine import Engine, render_reference

    config = load_config(shipped_config_dir() / f"{name}.toml")
    size = (83, 57)
    # one engine per config, switched to each strategy (test_engine pins a switch to a fresh engine)
    engine = engine_shelf.get(name, lambda: Engine(config, model, size=size), strategy)
    image = engine.render(camera)
    reference = render_reference(engine.plan, model.tree, camera, engine.settings, ctx=gl)
    assert np.array_equal(image, reference)


@pytest.mark.parametrize("depth_transfer", ["float32", "unorm16"])
def test_pixel_and_db_nest_both_ways(depth_transfer, model, camera, gl):
    from parrender.measure.quality import image_error

    engine = {"depth_transfer": depth_transfer}
    for doc in (
        {
            "compound": {
                "mode": "pixel",
                "children": [{"pixel": [0, 0, 2, 1], "mode": "db", "workers": 2}, {"pixel": [1, 0, 2, 1]}],
            }
        },
        {
            "compound": {
                "mode": "db",
                "children": [
                    {"mode": "pixel", "workers": 2},
                    {"mode": "pixel", "children": [{"pixel": [0, 0, 1, 2]}, {"pixel": [0, 1, 1, 2]}]},
                ],
            }
        },
    ):
        image, reference, _ = engine_and_reference(
            {**doc, "engine": engine}, model, camera, gl, (75, 49), "direct-send"
        )
        # depth compositing breaks exact depth ties between leaves otherwise than one context: IceT's rule
        assert image_error(image, reference).passes_icet_rule
