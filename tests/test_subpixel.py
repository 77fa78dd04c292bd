"""Subpixel compounds: jittered frames averaged, equal to the same jittered frames averaged in one context.

Config checks (every bad ``subpixel`` value is a one-line error naming the key, and the nestings
that are not sound are refused), the averaging's rounding, and the engine against frames rendered
here with ``render_frame(..., jitter=...)`` and averaged with the rounding defined once
(``CompositeOp.AVERAGE``: per channel ``(sum + n // 2) // n``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import test_pixel

from parrender.config import COMPOSITING, ConfigError, load_config, parse_config, shipped_config_dir
from parrender.decomp.compound import compile_plan
from parrender.decomp.share import CompositeOp
from parrender.render.samples import sample_offsets


@pytest.mark.parametrize("children, where, words", [
    ([{"subpixel": [0, 0]}], "compound.children[0].subpixel", "size must be from 1"),
    ([{"subpixel": [-1, 2]}, {"subpixel": [1, 2]}], "compound.children[0].subpixel", "0 <= index < size"),
    ([{"subpixel": [2, 2]}, {"subpixel": [1, 2]}], "compound.children[0].subpixel", "0 <= index < size"),
    ([{"subpixel": [0, 2.0]}, {"subpixel": [1, 2]}], "compound.children[0].subpixel", "two integers"),
    ([{"subpixel": [0]}], "compound.children[0].subpixel", "two integers"),
    ([{"subpixel": [0, 1000]}], "compound.children[0].subpixel", "size must be from 1 to 256"),
    ([{"subpixel": [0, 2]}, {"subpixel": [0, 2]}], "compound.children[1].subpixel", "also child 0"),
    ([{"subpixel": [0, 2]}, {"subpixel": [1, 3]}], "compound.children", "sizes differ"),
    ([{"subpixel": [0, 3]}, {"subpixel": [1, 3]}], "compound.children", "needs 3 children"),
])  # fmt: skip
def test_bad_subpixel_parameters_are_config_errors_naming_the_key(children, where, words):
    with pytest.raises(ConfigError) as err:
        parse_config({"compound": {"mode": "subpixel", "children": children}}, "s.toml")
    message = str(err.value)
    assert message.startswith(f"s.toml: {where}:") and words in message and "\n" not in message, message


@pytest.mark.parametrize("workers", [0, -1, 65, 1.5, "4"])
def test_bad_worker_counts_are_config_errors(workers):
    with pytest.raises(ConfigError, match=r"s.toml: compound.workers"):
        parse_config({"compound": {"mode": "subpixel", "workers": workers}}, "s.toml")


def test_averaging_inside_depth_compositing_or_averaging_is_refused():
    for outer in ("db", "subpixel"):
        doc = {
            "compound": {
                "mode": outer,
                "children": [{"mode": "subpixel", "workers": 2}, {"mode": "subpixel", "workers": 2}],
            }
        }
        config = parse_config(doc, "s.toml")
        with pytest.raises(
            ConfigError,
            match=r"s.toml: compound.children\[0\]: an averaging 'subpixel' compound "
            r"cannot lie inside",
        ):
            compile_plan(config, (16, 8))


def test_sample_groups_jitters_and_depth():
    plan = compile_plan(load_config(shipped_config_dir() / "subpixel-db-4.toml"), (16, 8))
    offsets = sample_offsets(2)
    assert [t.group for t in plan.tasks] == [0, 0, 1, 1]
    assert [t.share.jitter for t in plan.tasks] == [tuple(offsets[0])] * 2 + [tuple(offsets[1])] * 2
    assert all(t.needs_depth for t in plan.tasks) and {r.op for r in plan.regions} == {CompositeOp.AVERAGE}
    plain = compile_plan(load_config(shipped_config_dir() / "subpixel-4.toml"), (16, 8))
    assert not any(t.needs_depth for t in plain.tasks), "different samples never depth-composite"
    assert [t.share.jitter for t in plain.tasks] == [tuple(o) for o in sample_offsets(4)]
    with pytest.raises(ValueError, match="jitter"):
        plain.with_shares([dataclasses.replace(plain.shares[0], jitter=(0.0, 0.25)), *plain.shares[1:]])


def test_average_rounds_half_up_per_channel():
    from parrender.parallel.compositing.tables import CompositeTables, composite

    # three samples of pixel 0, per channel: 0+0+1 (1/3 -> 0), 1+1+0 (2/3 -> 1), 255*3, 1+2+2 (5/3 -> 2);
    # two samples of pixel 1: 1+2 (1.5 -> 2: half up) in red, 0 elsewhere
    rgba = np.zeros((3, 2, 4), dtype=np.uint8)
    rgba[:, 0] = [[0, 1, 255, 1], [0, 1, 255, 2], [1, 0, 255, 2]]
    rgba[0, 1, 0], rgba[1, 1, 0] = 1, 2
    color = np.ascontiguousarray(rgba).view(np.uint32).reshape(3, 2)
    tables = CompositeTables.from_lists(
        [(0, 0, 1, 1), (1, 0, 1, 1)], [[0, 1, 2], [0, 1]], n_tasks=3, groups=[0, 1, 2]
    )
    rois = np.array([[0, 0, 2, 1]] * 3)
    out = np.zeros((1, 2), dtype=np.uint32)
    composite(tables, out, color, None, [-1, -1, -1], rois)
    assert out.view(np.uint8).reshape(2, 4).tolist() == [[0, 1, 255, 2], [2, 0, 0, 0]]


# ---------------------------------------------------------------------------------- the engine


# the same model (warm lattice kernel), context and camera as the pixel tests, one instance per module
model, gl, camera = test_pixel.model, test_pixel.gl, test_pixel.camera


def jittered_average(model, camera, gl, size, n, settings):
    """The n-sample image rendered here: one ``render_frame`` per sample offset, summed in uint32,
    divided rounding half up."""
    from parrender.render.single import render_frame

    total = np.zeros((size[1], size[0], 4), dtype=np.uint32)
    for offset in sample_offsets(n):
        total += render_frame(
            model.tree, camera, size=size, settings=settings, ctx=gl, jitter=tuple(offset)
        ).color
    return ((total + n // 2) // n).astype(np.uint8)


def render(config, model, camera, size, strategy):
    from parrender.parallel.engine import Engine

    config = dataclasses.replace(config, engine=dataclasses.replace(config.engine, compositing=strategy))
    with Engine(config, model, size=size) as engine:
        return engine.render(camera), engine.settings


@pytest.mark.parametrize("strategy", COMPOSITING)
def test_subpixel_4_is_the_average_of_the_jittered_frames(strategy, model, camera, gl, engine_shelf):
    from parrender.parallel.engine import Engine

    size = (83, 59)
    config = load_config(shipped_config_dir() / "subpixel-4.toml")
    # one engine, switched to each strategy (test_engine pins a switch to a fresh engine's frames)
    engine = engine_shelf.get("subpixel-4", lambda: Engine(config, model, size=size), strategy)
    image, settings = engine.render(camera), engine.settings
    expected = jittered_average(model, camera, gl, size, 4, settings)
    assert np.array_equal(image, expected)
    # and it is anti-aliased: not the centre sample's frame
    assert not np.array_equal(image, jittered_average(model, camera, gl, size, 1, settings))


def test_subpixel_of_2d_and_of_pixel_is_the_same_average(model, camera, gl):
    size = (61, 45)
    for child in ({"mode": "2d", "workers": 2}, {"mode": "pixel", "workers": 2}):
        config = parse_config(
            {
                "compound": {
                    "mode": "subpixel",
                    "children": [dict(child, subpixel=[0, 2]), dict(child, subpixel=[1, 2])],
                }
            }
        )
        image, settings = render(config, model, camera, size, "direct-send")
        assert np.array_equal(image, jittered_average(model, camera, gl, size, 2, settings)), child


def test_pixel_of_subpixel_and_2d_of_subpixel(model, camera, gl):
    size = (61, 45)
    for outer in ("pixel", "2d"):
        config = parse_config(
            {"compound": {"mode": outer, "children": [{"mode": "subpixel", "workers": 2}] * 2}}
        )
        image, settings = render(config, model, camera, size, "serial")
        assert np.array_equal(image, jittered_average(model, camera, gl, size, 2, settings)), outer


def test_subpixel_of_db_is_the_average_within_icet_rule(model, camera, gl):
    from parrender.measure.quality import image_error

    size = (61, 45)
    image, settings = render(
        load_config(shipped_config_dir() / "subpixel-db-4.toml"), model, camera, size, "serial"
    )
    # depth compositing breaks exact depth ties between leaves otherwise than one context
    assert image_error(image, jittered_average(model, camera, gl, size, 2, settings)).passes_icet_rule
