"""``parrender compare --balance-pairs``: static and balanced runs side by side in the report."""

from __future__ import annotations

import json
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from test_report import check_links

from parrender.cli import main
from parrender.measure import compare
from parrender.measure.compare import BalancePair, BalanceSide
from parrender.measure.html import render_html
from parrender.measure.markdown import summary_markdown
from parrender.measure.tables import BALANCE_COLUMNS, balance_cells

MODEL = "synth:sphere:2000"
FRAMES = 6
WIDTH, HEIGHT = 64, 48
PATH = str(Path(__file__).resolve().parents[1] / "configs" / "paths" / "zoom-side.path")
ARGS = ["--size", f"{WIDTH}x{HEIGHT}", "--frames", str(FRAMES), "--warmup", "1", "--picture-frame", "2", "--rounds", "1",
        "--camera-path", PATH]  # fmt: skip
HOSTILE = '<script>alert("x")</script>'


@pytest.fixture(autouse=True)
def cache_dir(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("PARRENDER_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "report-cache"))


@pytest.fixture(scope="module")
def paired(egl, tmp_path_factory):
    out = tmp_path_factory.mktemp("balance-report")
    mp_env = pytest.MonkeyPatch()
    mp_env.setenv("PARRENDER_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "report-cache"))
    try:
        rc = main(["compare", MODEL, "-c", "2d-2", "db-2", "eye-2", "--balance-pairs", *ARGS, "-o", str(out)])
    finally:
        mp_env.undo()
    return rc, out, json.loads((out / "results.json").read_text())


class Tables(HTMLParser):
    """Every table's rows, as lists of cell texts."""

    def __init__(self):
        super().__init__()
        self.tables: list[list[list[str]]] = []
        self._cell: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        if tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self.tables[-1][-1].append("".join(self._cell))
            self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)


def test_each_balanceable_config_runs_static_then_balanced(paired):
    rc, _, doc = paired
    assert rc == 0
    assert doc["schema_version"] == compare.SCHEMA_VERSION >= 3
    runs = doc["models"][0]["runs"]
    assert [r["config"]["name"] for r in runs] == [
        "single",
        "2d-2 (static)",
        "2d-2 (balanced)",
        "db-2 (static)",
        "db-2 (balanced)",
        "eye-2",
    ]
    assert [r["config"]["balance"]["mode"] for r in runs] == ["none", "none", "load", "none", "load", "none"]
    assert [r.get("pair") for r in runs] == [
        None,
        {"config": "2d-2", "side": "static"},
        {"config": "2d-2", "side": "balanced"},
        {"config": "db-2", "side": "static"},
        {"config": "db-2", "side": "balanced"},
        None,
    ]
    for run in runs:
        assert run["complete"] and len(run["frames"]) == FRAMES
        assert run["image_error"]["passes_icet_rule"], (run["config"]["name"], run["image_error"])


def test_split_series_has_a_value_per_frame_and_moves_when_balanced(paired):
    _, _, doc = paired
    entry = doc["models"][0]
    pairs = [BalancePair.from_json(p) for p in entry["balance_pairs"]]
    assert [(p.config, p.axis) for p in pairs] == [("2d-2", "x"), ("db-2", "db")]
    runs = {r["config"]["name"]: r for r in entry["runs"]}
    for pair in pairs:
        for side in ("static", "balanced"):
            got = getattr(pair, side)
            assert got.run == f"{pair.config} ({side})"
            assert len(got.split) == FRAMES
            assert np.shape(got.busy_ms) == (2, FRAMES)
            assert np.all(np.asarray(got.busy_ms) >= 0) and np.any(np.asarray(got.busy_ms) > 0)
            frames = runs[got.run]["frames"]
            # the series is read from the shares the engine reported, frame by frame
            if pair.axis == "db":
                assert list(got.split) == [f["shares"][0]["db_range"][1] for f in frames]
            else:
                assert list(got.split) == [
                    f["shares"][0]["viewport"][0] + f["shares"][0]["viewport"][2] for f in frames
                ]
                widths = [sum(s["viewport"][2] for s in f["shares"]) for f in frames]
                assert widths == [WIDTH] * FRAMES, "the two tiles still cover the width"
            assert got.fps_median == runs[got.run]["summary"]["fps_median"]
            assert got.imbalance_median == runs[got.run]["summary"]["imbalance_median"]
    two_d, db = pairs
    assert set(two_d.static.split) == {WIDTH / 2} and set(db.static.split) == {0.5}, (
        "static: the plan's split"
    )
    assert len(set(two_d.balanced.split)) > 1, (
        "the zoom moves the model to one side: the balanced cut follows"
    )
    assert all(0.0 < v < 1.0 for v in db.balanced.split)


def test_report_shows_both_plots_and_the_table_row_of_each_pair(paired):
    from PIL import Image

    _, out, doc = paired
    links = check_links(out).links
    pairs = doc["models"][0]["balance_pairs"]
    for pair in pairs:
        assert set(pair["plots"]) == {"split", "busy"}
        for path in pair["plots"].values():
            assert path in links
            with Image.open(out / path) as image:
                assert image.format == "PNG" and image.width > 300
    html_tables = Tables()
    html_tables.feed((out / "index.html").read_text(encoding="utf-8"))
    (table,) = [t for t in html_tables.tables if t and tuple(t[0]) == BALANCE_COLUMNS]
    rows = {row[0]: row for row in table[1:]}
    assert set(rows) == {"2d-2", "db-2"}
    for data in pairs:
        pair = BalancePair.from_json(data)
        row = rows[pair.config]
        assert row == balance_cells(pair)
        assert float(row[1]) == pytest.approx(pair.static.fps_median, abs=0.01)
        assert float(row[2]) == pytest.approx(pair.balanced.fps_median, abs=0.01)
        assert float(row[3].rstrip("x")) == pytest.approx(
            pair.balanced.fps_median / pair.static.fps_median, abs=0.01
        )
    md = (out / "summary.md").read_text()
    for name in ("2d-2", "db-2"):
        assert re.search(rf"^\| {name} \| [0-9.]+ \| [0-9.]+ \| [0-9.]+x \|", md, re.MULTILINE), name
    for data in pairs:
        assert f"]({data['plots']['split']})" in md and f"]({data['plots']['busy']})" in md


def test_pair_names_are_escaped(paired):
    _, _out, doc = paired
    doc = json.loads(json.dumps(doc))
    doc["models"][0]["balance_pairs"][0]["config"] = HOSTILE + "]("
    text = render_html(doc)
    assert "<script" not in text and "&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt;" in text
    md = summary_markdown(doc)
    assert "<script" not in md and "&lt;script&gt;" in md
    images = [line for line in md.splitlines() if line.startswith("![sphere-2k, &lt;script")]
    assert len(images) == 2 and all("&gt;\\](:" in line for line in images), "a name cannot close an alt text"


def test_ratio_is_balanced_over_static():
    def side(fps, imbalance, idle):
        return BalanceSide(
            run="x",
            split=(1.0,),
            busy_ms=((1.0,), (2.0,)),
            fps_median=fps,
            imbalance_median=imbalance,
            idle_share_median=idle,
        )

    pair = BalancePair(
        config="c", mode="2d", axis="x", static=side(10.0, 2.0, 0.0), balanced=side(15.0, 1.0, None)
    )
    assert pair.ratio("fps_median") == pytest.approx(1.5)
    assert pair.ratio("imbalance_median") == pytest.approx(0.5)
    assert pair.ratio("idle_share_median") is None
    assert balance_cells(pair) == ["c", "10.00", "15.00", "1.50x", "2.000", "1.000", "0.50x", "0.0", "-", "-"]
    assert BalancePair.from_json(json.loads(json.dumps(pair.to_json()))) == pair


def test_interrupted_balanced_run_keeps_a_working_report(egl, tmp_path, monkeypatch):
    real = compare.run_benchmark

    def ctrl_c_in_the_balanced_run(model, config, *args, **kwargs):
        if config.name == "2d-2 (balanced)":
            camera_at = args[4]

            def stop_at_frame_2(frame):
                if frame == 2:
                    raise KeyboardInterrupt
                return camera_at(frame)

            args = args[:4] + (stop_at_frame_2,) + args[5:]
        return real(model, config, *args, **kwargs)

    monkeypatch.setattr(compare, "run_benchmark", ctrl_c_in_the_balanced_run)
    out = tmp_path / "report"
    rc = main(["compare", MODEL, "-c", "2d-2", "db-2", "--balance-pairs", *ARGS, "-o", str(out)])
    assert rc == 130
    doc = json.loads((out / "results.json").read_text())
    assert doc["complete"] is False
    runs = doc["models"][0]["runs"]
    assert [r["config"]["name"] for r in runs] == ["single", "2d-2 (static)", "2d-2 (balanced)"]
    assert runs[-1]["interrupted"] is True and len(runs[-1]["frames"]) == 2
    (pair,) = doc["models"][0]["balance_pairs"]
    assert len(pair["static"]["split"]) == FRAMES and len(pair["balanced"]["split"]) == 2
    check_links(out)
    assert "Incomplete" in (out / "index.html").read_text(encoding="utf-8")


@pytest.mark.parametrize("extra, words", [
    (["-c", "2d-2", "--balance", "load"], "leave out --balance"),
    (["-c", "single", "eye-2"], "none of the configs has a 2d or db compound"),
])  # fmt: skip
def test_balance_pairs_refuses_what_it_cannot_pair(extra, words, capsys, tmp_path):
    rc = main(["compare", MODEL, *extra, "--balance-pairs", "-o", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert rc == 2 and words in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "r").exists()
