"""Repeated studies end to end on a tiny model: compare's rotating rounds, its verdict and intervals,
and partial results kept when a worker dies (a real SIGKILL, through the worker's fault hook) in
compare and in trade."""

from __future__ import annotations

import json
import multiprocessing as mp
import xml.etree.ElementTree as ET

from parrender.parallel.faults import FAULT_ENV

MODEL = "synth:sphere:2000"
ARGS = ["--size", "64x48", "--frames", "3", "--warmup", "1"]


def test_compare_rounds_rotate_and_the_report_opens_with_a_verdict(egl, tmp_path, monkeypatch, capsys):
    from parrender.cli import main

    monkeypatch.setenv("PARRENDER_CACHE_DIR", str(tmp_path))
    out, xml = tmp_path / "report", tmp_path / "compare.xml"
    rc = main(
        ["compare", MODEL, "-c", "db-2", "2d-2", *ARGS, "--rounds", "3", "-o", str(out), "--junit", str(xml)]
    )
    assert rc == 0
    doc = json.loads((out / "results.json").read_text())
    entry = doc["models"][0]
    assert doc["schema_version"] == 4 and doc["rounds"] == 3 and doc["complete"]
    assert entry["run_order"] == [
        ["single", "db-2", "2d-2"],
        ["db-2", "2d-2", "single"],
        ["2d-2", "single", "db-2"],
    ]
    for run in entry["runs"]:
        assert [r["round"] for r in run["rounds"]] == [0, 1, 2] and len(run["frames"]) == 9
        assert {f["round"] for f in run["frames"]} == {0, 1, 2}
        st = run["statistics"]
        assert st["fps"]["interval"]["over"] == "rounds" and st["rounds"] == 3
        if run["config"]["name"] != "single":
            assert st["speedup"]["interval"]["over"] == "rounds"
            assert run["speedup"] == st["speedup"]["value"]
    verdict = entry["verdict"]
    assert verdict["fastest"] in ("single", "db-2", "2d-2") and "95% CI" in verdict["text"]
    md = (out / "summary.md").read_text()
    assert md.splitlines()[2].startswith(f"**{entry['model']['name']}**: {verdict['fastest']}")
    html = (out / "index.html").read_text()
    assert '<p class="verdict">' in html and html.index('class="verdict"') < html.index("<table")
    assert "frame 2 of the camera path" in md  # the picture is the last measured frame by default
    assert set(doc["noise"]) >= {"load_before", "load_after", "busy", "spreads"}
    cases = ET.parse(xml).getroot().findall("testsuite/testcase")
    assert [c.get("name") for c in cases] == ["single", "db-2", "2d-2"]
    text = capsys.readouterr().out
    assert "verdict: " in text


def test_a_killed_worker_in_compare_keeps_the_finished_runs(egl, tmp_path, monkeypatch, capsys):
    from parrender.cli import main

    monkeypatch.setenv("PARRENDER_CACHE_DIR", str(tmp_path))
    # single has no worker 1: db-2, the second config, loses its worker 1 to SIGKILL at its third frame
    monkeypatch.setenv(FAULT_ENV, "worker=1,frame=3,kind=kill")
    out = tmp_path / "report"
    rc = main(["compare", MODEL, "-c", "db-2", "2d-2", *ARGS, "--rounds", "1", "-o", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert err[-1].startswith("parrender: error: db-2: worker 1") and "SIGKILL" in err[-1], err
    assert "marked incomplete" in err[-1]
    doc = json.loads((out / "results.json").read_text())
    assert doc["complete"] is False and "SIGKILL" in doc["failure"]
    runs = {r["config"]["name"]: r for r in doc["models"][0]["runs"]}
    assert set(runs) == {"single", "db-2"}
    assert runs["single"]["complete"] and len(runs["single"]["frames"]) == 3 and runs["single"]["images"]
    assert runs["db-2"]["complete"] is False and len(runs["db-2"]["frames"]) == 1
    assert "SIGKILL" in runs["db-2"]["failure"]
    assert "**incomplete**: a worker failed" in (out / "summary.md").read_text()
    assert "incomplete" in (out / "index.html").read_text()
    assert (out / "images" / "m0-sphere-2k-fps.png").exists()
    assert not mp.active_children()


def test_a_killed_worker_in_trade_keeps_the_measured_settings(egl, tmp_path, monkeypatch, capsys):
    from parrender.cli import main

    monkeypatch.setenv("PARRENDER_CACHE_DIR", str(tmp_path))
    # full precision renders 1 + 3 frames; aa 4 renders 4 engine frames a frame and reaches frame 6
    monkeypatch.setenv(FAULT_ENV, "worker=1,frame=6,kind=kill")
    out_json, plot = tmp_path / "trade.json", tmp_path / "trade.png"
    rc = main(["trade", MODEL, "-c", "db-2", *ARGS, "--setting", "aa 4", "--truth-samples", "2",
               "--json", str(out_json), "--plot", str(plot)])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("parrender: error: worker 1") and "SIGKILL" in err[-1], err
    doc = json.loads(out_json.read_text())
    assert doc["complete"] is False and "SIGKILL" in doc["failure"]
    assert [s["name"] for s in doc["settings"]] == ["full precision"]
    assert doc["settings"][0]["frame_ms_median"] > 0 and plot.exists()
    assert not mp.active_children()
