"""Config loading, validation errors, and compilation of compounds into frame plans."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from parrender.config import ConfigError, load_config, parse_config, shipped_config_dir
from parrender.decomp.compound import compile_plan
from parrender.decomp.modes.two_d import even_grid

SHIPPED = sorted(shipped_config_dir().glob("*.toml"))


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "c.toml"
    path.write_text(text)
    return path


def coverage(plan):
    """Per eye image: an array counting, per pixel, the DB-range measure of the tasks covering it
    (on a pixel compound's task's lattice only; divided by the sample groups of subpixel compounds)."""
    import numpy as np

    out = []
    groups = max(1, len({t.group for t in plan.tasks if t.group >= 0}))
    for eye_index, eye in enumerate(plan.eyes):
        w, h = eye.size
        acc = np.zeros((h, w))
        for t in plan.tasks:
            if t.share.eye_index == eye_index:
                x, y, tw, th = t.share.viewport
                (sx, sy), (px, py) = t.share.pixel_stride, t.share.pixel_offset
                tile = acc[y : y + th, x : x + tw]
                tile[(py - y) % sy :: sy, (px - x) % sx :: sx] += (
                    t.share.db_range[1] - t.share.db_range[0]
                ) / groups
        out.append(acc)
    return out


def test_shipped_configs_exist():
    names = {p.stem for p in SHIPPED}
    assert {"single", "2d-2", "2d-4", "db-2", "db-4", "eye-2"} <= names
    assert any("-db-" in n or n.startswith(("eye-db", "2d-db")) for n in names), "a nested compound"


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
@pytest.mark.parametrize("size", [(64, 48), (7, 5), (1, 1), (2, 3)])
def test_shipped_configs_compile_to_full_coverage(path, size):
    from parrender.parallel.pipeline import child_configs, is_dplex

    config = load_config(path)
    # a dplex root is no frame's plan: each of its children is one, run by its own engine
    for one in [p.config for p in child_configs(config)] if is_dplex(config) else [config]:
        _check_full_coverage(one, size)


def _check_full_coverage(config, size):
    if config.compound.__class__.__name__ == "CompoundSpec" and config.compound.mode == "eye" and size[0] < 2:
        with pytest.raises(ConfigError):
            compile_plan(config, size)
        return
    plan = compile_plan(config, size)
    assert plan.worker_count == config.worker_count()
    for acc in coverage(plan):
        assert abs(acc - 1.0).max() < 1e-12, "every pixel is covered by ranges summing to exactly 1"
    # Regions tile each eye image exactly once.
    import numpy as np

    for eye_index, eye in enumerate(plan.eyes):
        hits = np.zeros((eye.size[1], eye.size[0]), dtype=int)
        for r in plan.regions:
            if r.eye_index == eye_index:
                x, y, w, h = r.rect
                hits[y : y + h, x : x + w] += 1
        assert (hits == 1).all()


def test_depth_only_where_composited():
    assert not any(t.needs_depth for t in compile_plan(load_config(shipped_config_dir() / "2d-4.toml")).tasks)
    assert not any(
        t.needs_depth for t in compile_plan(load_config(shipped_config_dir() / "eye-2.toml")).tasks
    )
    assert all(t.needs_depth for t in compile_plan(load_config(shipped_config_dir() / "db-2.toml")).tasks)
    assert compile_plan(load_config(shipped_config_dir() / "single.toml")).mode == "single"


def test_db_ranges_partition_exactly():
    plan = compile_plan(parse_config({"compound": {"mode": "db", "workers": 3}}))
    ranges = [t.share.db_range for t in plan.tasks]
    assert ranges[0][0] == 0.0 and ranges[-1][1] == 1.0
    assert all(a[1] == b[0] for a, b in itertools.pairwise(ranges))


def test_even_grid_prefers_square_tiles():
    assert even_grid(2, 1280, 720) == (2, 1)
    assert even_grid(4, 1280, 720) == (2, 2)
    assert even_grid(3, 100, 1000) == (1, 3)


@pytest.mark.parametrize(
    "text, where",
    [
        ("[compound]\nmode = 'db'\nworkers = 2\nbogus = 1\n", "compound.bogus"),
        ("[compound]\nmode = 'xx'\nworkers = 2\n", "compound.mode"),
        ("[compound]\nmode = 'db'\nworkers = 'two'\n", "compound.workers"),
        ("[compound]\nmode = 'db'\nchildren = [{range = [0.0, 0.6]}, {range = [0.5, 1.0]}]\n", "overlap"),
        ("[compound]\nmode = 'db'\nchildren = [{range = [0.0, 0.4]}, {range = [0.5, 1.0]}]\n", "gap"),
        ("[compound]\nmode = 'db'\nchildren = [{range = [0.0, 0.5]}, {}]\n", "compound.children[1]"),
        (
            "[compound]\nmode = '2d'\nchildren = [{viewport = [0, 0, 0.6, 1]}, {viewport = [0.5, 0, 0.5, 1]}]\n",
            "overlap",
        ),
        (
            "[compound]\nmode = '2d'\nchildren = [{viewport = [0, 0, 0.5, 1]}, {viewport = [0.5, 0, 0.4, 1]}]\n",
            "cover",
        ),
        ("[compound]\nmode = '2d'\nchildren = [{range = [0, 1]}]\n", "compound.children[0].range"),
        ("[compound]\nmode = 'eye'\nworkers = 3\n", "compound.workers"),
        ("[compound]\nmode = 'db'\nworkers = 2\n[engine]\ncompositing = 'magic'\n", "engine.compositing"),
        ("[compound]\nmode = 'db'\nworkers = 2\n[engine]\nframe_timeout_s = -1\n", "engine.frame_timeout_s"),
        ("[output]\nsize = [0, 10]\n[compound]\nmode = 'db'\nworkers = 2\n", "output.size"),
        ("[compound]\nmode = 'db'\nworkers = 60\n", "at most"),
        ("name = 'x'\n", "compound"),
        ("[compound\n", "invalid TOML"),
    ],
)
def test_config_errors_name_file_and_key(tmp_path, text, where, monkeypatch):
    import parrender.config as config_module

    monkeypatch.setattr(config_module, "max_workers", lambda: 16)
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(path) in str(err.value)
    assert where in str(err.value)


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "absent.toml")


toml_scalars = st.one_of(
    st.integers(-5, 70), st.floats(-2, 2, allow_nan=False), st.text(max_size=6), st.booleans()
)
toml_values = st.recursive(
    toml_scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(
            st.sampled_from(
                [
                    "mode",
                    "workers",
                    "children",
                    "range",
                    "viewport",
                    "eye",
                    "device",
                    "grid",
                    "size",
                    "compositing",
                    "x",
                ]
            ),
            inner,
            max_size=4,
        ),
    ),
    max_leaves=12,
)


@settings(max_examples=200, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["name", "output", "engine", "render", "compound", "junk"]), toml_values, max_size=4
    )
)
def test_fuzzed_documents_raise_only_config_error(doc):
    try:
        config = parse_config(doc, "fuzz.toml")
    except ConfigError:
        return
    plan = compile_plan(config, (16, 9))
    assert plan.worker_count >= 1


def test_config_name_with_control_characters_is_echoed_escaped(tmp_path):
    # a name is echoed in tables, reports, JSON and file names: escape codes and newlines from a
    # config file must not reach a terminal raw
    import os
    import subprocess
    import sys

    path = write(
        tmp_path, 'name = "evil\\u001b[31mRED\\nline2\\u0007"\n[compound]\nmode = "db"\nworkers = 2\n'
    )
    config = load_config(path)
    assert config.name == "evil\\x1b[31mRED\\nline2\\x07" and config.name.isprintable()
    out_json = tmp_path / "b.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "parrender.cli",
            "bench",
            "synth:sphere:500",
            "-c",
            str(path),
            "--frames",
            "2",
            "--size",
            "32x24",
            "--json",
            str(out_json),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, PARRENDER_CACHE_DIR=str(tmp_path / "cache")),
    )
    assert proc.returncode == 0, proc.stderr
    assert "\x1b" not in proc.stdout + proc.stderr and "\x07" not in proc.stdout + proc.stderr
    assert "evil\\x1b[31mRED\\nline2\\x07" in proc.stdout
    import json

    assert json.loads(out_json.read_text())["config"]["name"] == config.name


def test_region_operations_follow_the_compounds():
    from parrender.decomp.share import CompositeOp
    from parrender.parallel.pipeline import is_dplex

    configs = {p.stem: load_config(p) for p in SHIPPED}
    # a dplex root has no frame plan of its own (test_shipped_configs_compile_to_full_coverage checks its children)
    ops = {
        name: {r.op for r in compile_plan(c, (64, 48)).regions}
        for name, c in configs.items()
        if not is_dplex(c)
    }
    assert ops["2d-4"] == ops["eye-2"] == ops["single"] == {CompositeOp.COPY}
    assert ops["db-2"] == ops["2d-db-4"] == ops["eye-db-4"] == {CompositeOp.DEPTH_MIN}


def test_moved_shares_are_checked():
    import dataclasses

    plan = compile_plan(load_config(shipped_config_dir() / "2d-db-4.toml"), (64, 48))
    a, b, c, d = plan.shares
    # the left tile's DB split moves and the tile edge moves: still every pixel drawn once
    moved = plan.with_shares([
        dataclasses.replace(a, viewport=(0, 0, 20, 48), db_range=(0.0, 0.25)),
        dataclasses.replace(b, viewport=(0, 0, 20, 48), db_range=(0.25, 1.0)),
        dataclasses.replace(c, viewport=(20, 0, 44, 48)), dataclasses.replace(d, viewport=(20, 0, 44, 48)),
    ])  # fmt: skip
    assert [t.share.viewport[2] for t in moved.tasks] == [20, 20, 44, 44]
    assert {r.tasks for r in moved.regions} == {(0, 1), (2, 3)} and moved.eyes == plan.eyes
    assert [t.needs_depth for t in moved.tasks] == [t.needs_depth for t in plan.tasks]
    bad = {
        "3 shares": [a, b, c],
        "covered by no task": [dataclasses.replace(s, viewport=(0, 0, 30, 48)) if i < 2 else s
                               for i, s in enumerate((a, b, c, d))],
        "partition": [dataclasses.replace(a, db_range=(0.0, 0.3)), b, c, d],
        "not inside the 64x48": [dataclasses.replace(a, viewport=(0, 0, 65, 48)), b, c, d],
        "jitter": [dataclasses.replace(a, jitter=(0.5, 0.0)), b, c, d],
        "eye": [dataclasses.replace(a, eye="left"), b, c, d],
    }  # fmt: skip
    for words, shares in bad.items():
        with pytest.raises(ValueError, match=words):
            plan.with_shares(shares)
    # tiles of a 2d compound meet nowhere, so they transfer no depth and may not overlap
    tiles = compile_plan(load_config(shipped_config_dir() / "2d-2.toml"), (64, 48))
    left, right = tiles.shares
    with pytest.raises(ValueError, match="copies pixels"):
        tiles.with_shares([dataclasses.replace(left, viewport=(0, 0, 40, 48)), right])


def test_compositing_choices_come_from_the_strategy_registry_without_numba():
    import subprocess
    import sys

    code = (
        "import sys; import parrender.config as c; "
        "from parrender.parallel.compositing.registry import STRATEGIES; "
        "print(c.COMPOSITING == tuple(STRATEGIES), 'numba' in sys.modules, 'moderngl' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert out.stdout.split() == ["True", "False", "False"], out.stderr
