"""DFR in the compare report: each DFR run's resolution scale per frame, and its picture's error
against the full-resolution reference, in results.json, index.html, summary.md and a plot."""

from __future__ import annotations

import json

import pytest
from test_report import check_links
from test_report_balance import Tables

from parrender.cli import main
from parrender.measure.compare import DFR_COLUMNS, DFRRun

MODEL = "synth:sphere:2000"
FRAMES = 6
DFR_CONFIG = """
name = "db2-dfr"
[compound]
mode = "db"
workers = 2
[balance]
target_fps = 100000   # out of reach: the scale walks down to min_scale
min_scale = 0.5
dfr_damping = 1.0
"""


@pytest.fixture(scope="module")
def report(egl, tmp_path_factory):
    out = tmp_path_factory.mktemp("dfr-report")
    config = out.parent / "db2-dfr.toml"
    config.write_text(DFR_CONFIG)
    mp_env = pytest.MonkeyPatch()
    mp_env.setenv("PARRENDER_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "report-cache"))
    try:
        rc = main(
            [
                "compare",
                MODEL,
                "-c",
                "db-2",
                str(config),
                "--size",
                "64x48",
                "--frames",
                str(FRAMES),
                "--warmup",
                "1",
                "--picture-frame",
                "2",
                "--rounds",
                "1",
                "-o",
                str(out),
            ]
        )
    finally:
        mp_env.undo()
    return rc, out, json.loads((out / "results.json").read_text())


def test_dfr_runs_record_their_scale_and_error_against_full_size(report):
    rc, out, doc = report
    assert rc == 0
    entry = doc["models"][0]
    runs = {r["config"]["name"]: r for r in entry["runs"]}
    assert runs["db-2"]["picture_scale"] == 1.0
    assert [d["run"] for d in entry["dfr_runs"]] == ["db2-dfr"]  # only the run with target_fps
    dfr = DFRRun.from_json(entry["dfr_runs"][0])
    assert len(dfr.scale) == FRAMES and all(0.5 <= s <= 1.0 for s in dfr.scale)
    assert dfr.scale[-1] == pytest.approx(0.5)  # an unreachable target drives the scale to min_scale
    assert dfr.picture_scale == pytest.approx(0.5)
    assert dfr.target_fps == 100000
    # the error is the picture's against the full-resolution single-context reference
    err = runs["db2-dfr"]["image_error"]
    assert (dfr.psnr, dfr.off_fraction) == (err["psnr"], err["bad_fraction"])
    assert err["max_diff"] > 0
    assert (out / entry["plots"]["dfr"]).is_file()


def test_dfr_table_in_the_html_and_markdown(report):
    _, out, doc = report
    check_links(out)
    parser = Tables()
    parser.feed((out / "index.html").read_text(encoding="utf-8"))
    table = next(t for t in parser.tables if t and tuple(t[0]) == DFR_COLUMNS)
    assert len(table) == 2 and table[1][0] == "db2-dfr" and table[1][5] == "0.500"
    md = (out / "summary.md").read_text()
    assert "| " + " | ".join(DFR_COLUMNS) + " |" in md
    assert doc["models"][0]["plots"]["dfr"] in md
