"""``trade``'s second reference: the ground truth, errors against both, aa and DFR rows, the Pareto front, recommendations."""

from __future__ import annotations

import json
import multiprocessing as mp

import pytest

from parrender import knobs
from parrender.cli import main
from parrender.measure import trade
from parrender.measure.plots import plot_trade
from parrender.measure.tables import TRADE_COLUMNS, trade_rows

MODEL = "synth:sphere:2000"
ARGS = ["--size", "48x36", "--frames", "2", "--warmup", "1", "--truth-samples", "16"]


@pytest.fixture(autouse=True)
def cache_dir(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("PARRENDER_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "trade-truth-cache"))


def _entry(name, ms, psnr):
    return {
        "name": name,
        "knob": "k",
        "render": {},
        "engine": {},
        "frame_ms_median": ms,
        "error": {"max_diff": 0, "psnr": psnr, "off_fraction": 0.0},
        "error_truth": {"max_diff": 1, "psnr": psnr, "off_fraction": 0.0},
    }


def _doc(entries):
    return {"settings": entries, "ground_truth": {"samples": 64}}


def test_pareto_front():
    entries = [
        _entry("a", 10.0, 30.0),
        _entry("b", 20.0, 40.0),
        _entry("c", 25.0, 35.0),  # c: b beats it
        _entry("d", 5.0, 20.0),
        _entry("e", 10.0, 29.0),  # e: a is as fast and more accurate
        _entry("f", 50.0, None),  # identical to the truth: infinitely accurate
        {"name": "n/a", "knob": "k", "not_applicable": "why"},
    ]
    assert trade.pareto_front(entries) == [True, True, False, True, False, True, False]
    assert trade.pareto_front([_entry("x", 1.0, 9.0), _entry("y", 1.0, 9.0)]) == [True, True]  # ties stay


def test_recommend():
    doc = _doc(
        [
            _entry("slow exact", 100.0, 50.0),
            _entry("mid", 40.0, 38.0),
            _entry("fast", 10.0, 25.0),
            _entry("fast too", 10.0, 26.0),
        ]
    )
    assert trade.recommend(doc, target_ms=50)["name"] == "mid"
    assert trade.recommend(doc, target_ms=10)["name"] == "fast too"  # most accurate within the time
    assert trade.recommend(doc, target_ms=1000)["name"] == "slow exact"
    assert trade.recommend(doc, min_psnr=30)["name"] == "mid"
    assert trade.recommend(doc, min_psnr=25.5)["name"] == "fast too"
    rec = trade.recommend(doc, min_psnr=45)
    assert rec["name"] == "slow exact" and rec["psnr_truth"] == 50.0 and rec["min_psnr"] == 45
    with pytest.raises(ValueError, match=r"--target-ms 5: no setting .*'fast'"):
        trade.recommend(doc, target_ms=5)
    with pytest.raises(ValueError, match=r"--min-psnr 60: no setting .*64-sample.*'slow exact'"):
        trade.recommend(doc, min_psnr=60)
    with pytest.raises(ValueError, match="not both"):
        trade.recommend(doc, target_ms=5, min_psnr=60)


def test_aa_and_dfr_rows_are_settings():
    names = [s.name for s in trade.SETTINGS]
    aa = [s for s in trade.SETTINGS if s.knob == knobs.BY_NAME["aa"].trade_label]
    assert [s.name for s in aa] == ["aa 4", "aa 8", "aa 16"] and [s.render["aa"] for s in aa] == [4, 8, 16]
    dfr = [s for s in trade.SETTINGS if s.knob == trade.DFR_LABEL]
    assert [s.dfr_speedup for s in dfr] == [1.5, 2.0]
    assert names.index("DFR 1.5x") == names.index("scale 0.5") + 1  # after the resolution rows


def test_table_and_plot_mark_the_front(tmp_path):
    entries = [_entry("a", 10.0, 30.0), _entry("b", 20.0, 25.0)]
    for e in entries:
        e.update(speedup=1.0, vertex_bytes=1, transfer_bytes_per_frame=1, max_position_error=0.0)
    doc = {
        "settings": entries,
        "model": {"name": "m"},
        "config": {"name": "c"},
        "size": [4, 4],
        "ground_truth": {"samples": 64},
    }
    for e, front in zip(entries, trade.pareto_front(entries)):
        e["pareto"] = front
    rows = trade_rows(doc)
    col = TRADE_COLUMNS.index("pareto")
    assert [r[col] for r in rows] == ["*", ""]
    assert [r[TRADE_COLUMNS.index("PSNR truth dB")] for r in rows] == ["30.0", "25.0"]
    doc["recommendation"] = trade.recommend(doc, target_ms=15)
    plot_trade(tmp_path / "p.png", doc)
    assert (tmp_path / "p.png").stat().st_size > 1000


def test_trade_with_ground_truth_aa_and_dfr_rows(egl, tmp_path, capsys):
    out_json = tmp_path / "t.json"
    argv = [
        "trade",
        MODEL,
        "-c",
        "2d-2",
        *ARGS,
        "--json",
        str(out_json),
        "--plot",
        str(tmp_path / "t.png"),
        "--setting",
        "aa 4",
        "--setting",
        "scale 0.5",
        "--setting",
        "DFR 2x",
        "--target-ms",
        "1e6",
    ]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert (
        "ground truth: 16 jittered samples" in text and "recommended (most accurate within 1e+06 ms" in text
    )
    doc = json.loads(out_json.read_text())
    assert doc["schema_version"] == trade.SCHEMA_VERSION >= 3
    by_name = {s["name"]: s for s in doc["settings"]}
    full, aa4, half, dfr = (by_name[n] for n in ("full precision", "aa 4", "scale 0.5", "DFR 2x"))
    # the aliased reference is off the ground truth; the 2D engine equals the aliased reference
    assert doc["ground_truth"]["samples"] == 16 and doc["ground_truth"]["reference_error"]["max_diff"] > 0
    assert full["error"]["max_diff"] == 0 and full["error_truth"] == doc["ground_truth"]["reference_error"]
    # 4 samples are closer to the truth than 1, further from the aliased reference than 0
    assert aa4["error_truth"]["psnr"] > full["error_truth"]["psnr"] and aa4["error"]["max_diff"] > 0
    assert aa4["samples"] == 4 and aa4["transfer_bytes_per_frame"] == 4 * full["transfer_bytes_per_frame"]
    assert half["error_truth"]["psnr"] < full["error_truth"]["psnr"]
    assert dfr["target_fps"] == pytest.approx(2e3 / full["frame_ms_median"]) and "error_truth" in dfr
    front = [s["name"] for s in doc["settings"] if s["pareto"]]
    assert "aa 4" in front  # nothing measured is more accurate
    # with an unlimited time the most accurate setting wins
    assert doc["recommendation"]["name"] == "aa 4"
    assert not mp.active_children()


def test_nothing_qualifies_is_one_line_error_after_the_table(egl, tmp_path, capsys):
    out_json = tmp_path / "t.json"
    argv = [
        "trade",
        MODEL,
        "-c",
        "single",
        *ARGS,
        "--setting",
        "flat",
        "--min-psnr",
        "500",
        "--json",
        str(out_json),
    ]
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert "flat" in captured.out and out_json.is_file()  # the figures are kept
    # a loaded machine adds its one busy-machine warning line before the error
    err = "\n".join(
        x for x in captured.err.strip().splitlines() if not x.startswith("parrender: warning: busy")
    )
    assert (
        err.startswith("parrender: error: --min-psnr 500: no setting reached") and len(err.splitlines()) == 1
    )


@pytest.mark.parametrize(
    "extra",
    [
        ["--target-ms", "10", "--min-psnr", "30"],
        ["--target-ms", "-1"],
        ["--min-psnr", "nan"],
        ["--truth-samples", "0"],
    ],
)
def test_bad_recommendation_arguments(extra, capsys):
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(main(["trade", MODEL, *extra]))
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "error" in err.splitlines()[-1]
