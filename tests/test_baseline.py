"""Regression checks against a baseline (``measure.baseline``) on fixed timings, the JUnit output,
and ``bench --baseline`` / ``--junit`` end to end on a tiny model."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import pytest

from parrender.measure import baseline, junit
from parrender.measure.statistics import OVER_FRAMES, OVER_ROUNDS

MODEL = "synth:sphere:2000"
SIZE = "64x48"


def rounds(medians, spread=0.01, frames=8):
    """Per round, ``frames`` frame times spread evenly +-``spread`` around each median."""
    return [[m * (1.0 + spread * (2 * k / (frames - 1) - 1)) for k in range(frames)] for m in medians]


BASE = rounds([20.0, 20.4, 19.8, 20.1, 20.2])


def test_unchanged_run_is_within_noise():
    c = baseline.check(rounds([20.1, 19.9, 20.3, 20.0, 20.2]), BASE, 0.05, "old.json")
    assert not c.regressed and not c.slower_beyond_noise
    assert c.change.interval.over == OVER_ROUNDS and c.change.interval.contains(1.0)
    assert "within noise" in c.text() and c.text().startswith("against old.json: frame time ")


def test_slower_beyond_threshold_and_noise_regresses():
    c = baseline.check(rounds([26.0, 26.5, 25.8, 26.2, 26.1]), BASE, 0.05)
    assert c.regressed and c.change.value == pytest.approx(26.1 / 20.1)
    assert c.change.low > 1.05 and "regression" in c.text()


def test_slower_beyond_noise_but_within_threshold_passes():
    c = baseline.check(rounds([20.6, 20.7, 20.5, 20.6, 20.8]), BASE, 0.05)
    assert c.slower_beyond_noise and not c.regressed
    assert "within the 5% threshold" in c.text()


def test_slower_beyond_threshold_but_within_noise_passes():
    noisy = rounds([14.0, 30.0, 22.0, 18.0, 27.0])
    c = baseline.check(noisy, BASE, 0.05)
    assert c.change.value > 1.05 and not c.slower_beyond_noise and not c.regressed


def test_faster_run_is_said_and_passes():
    c = baseline.check(rounds([15.0, 15.2, 14.9, 15.1, 15.0]), BASE, 0.05)
    assert c.faster_beyond_noise and not c.regressed and "faster beyond noise" in c.text()


def test_one_round_each_compares_frames():
    c = baseline.check(rounds([30.0], spread=0.02, frames=20), rounds([20.0], spread=0.02, frames=20), 0.05)
    assert c.change.interval.over == OVER_FRAMES and c.regressed


def v2_doc(**changes):
    doc = {
        "schema": "parrender-bench", "schema_version": 2,
        "model": {"name": "sphere-2k", "content_hash": "abc"},
        "config": {"name": "db-2", "mode": "db", "workers": 2},
        "size": [64, 48], "settings": {"shading": "phong", "aa": 1},
        "frames": [{"wall": 0.02}, {"wall": 0.021}, {"wall": 0.019}],
    }  # fmt: skip
    doc.update(changes)
    return doc


def test_version_2_files_are_read_as_one_round(tmp_path):
    path = tmp_path / "old.json"
    path.write_text(json.dumps(v2_doc()))
    doc = baseline.load_baseline(path)
    assert baseline.rounds_ms(doc) == [[20.0, 21.0, 19.0]]


@pytest.mark.parametrize(
    "content, words",
    [
        ("{", "not a readable bench JSON file"),
        ('{"schema": "parrender-compare"}', "not a parrender bench JSON file"),
        ('{"schema": "parrender-bench", "schema_version": 1, "frames": [1]}', "version 1 cannot be read"),
        ('{"schema": "parrender-bench", "schema_version": 3, "frames": []}', "measured no frames"),
    ],
)
def test_bad_baselines_are_refused_in_one_line(tmp_path, content, words):
    path = tmp_path / "old.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=words) as info:
        baseline.load_baseline(path)
    assert str(info.value).startswith(str(path)) and "\n" not in str(info.value)


def test_a_baseline_of_anything_else_is_refused():
    base = v2_doc()
    assert baseline.mismatch(v2_doc(), base) is None
    assert "config" in baseline.mismatch(v2_doc(config={"name": "2d-2", "mode": "2d", "workers": 2}), base)
    assert "size differs: 32x24" in baseline.mismatch(v2_doc(size=[32, 24]), base)
    assert "model" in baseline.mismatch(v2_doc(model={"name": "x", "content_hash": "def"}), base)
    why = baseline.mismatch(v2_doc(settings={"shading": "flat", "aa": 1}), base)
    assert why.startswith("setting shading differs: flat")
    # a knob the older file does not record is no difference
    assert baseline.mismatch(v2_doc(settings={"shading": "phong", "aa": 1, "new_knob": 3}), base) is None


def test_shares_parse():
    assert baseline.parse_share("5%") == pytest.approx(0.05)
    assert baseline.parse_share("0.05") == pytest.approx(0.05)
    assert baseline.parse_share("10") == pytest.approx(0.10)
    for bad in ("-1%", "five", "nan"):
        with pytest.raises(ValueError):
            baseline.parse_share(bad)


def test_junit_parses_and_carries_failures():
    cases = [
        junit.Case("db-2 vs old.json", "parrender.bench.bunny", 1.5, "db-2 renders at 40 FPS.", None),
        junit.Case("2d-2 vs old.json", "parrender.bench.bunny", 2.0, "slower", "frame time +30% <&>"),
    ]
    root = ET.fromstring(junit.junit_xml("parrender compare", cases))
    suite = root.find("testsuite")
    assert suite.get("tests") == "2" and suite.get("failures") == "1"
    got = suite.findall("testcase")
    assert [c.get("name") for c in got] == ["db-2 vs old.json", "2d-2 vs old.json"]
    assert got[0].find("failure") is None and got[0].find("system-out").text == "db-2 renders at 40 FPS."
    assert got[1].find("failure").get("message") == "frame time +30% <&>"


def test_bench_baseline_and_junit_end_to_end(egl, tmp_path, capsys, monkeypatch):
    from parrender.cli import main

    monkeypatch.setenv("PARRENDER_CACHE_DIR", str(tmp_path))
    old, xml = tmp_path / "old.json", tmp_path / "bench.xml"
    args = ["bench", MODEL, "--no-engine", "--frames", "4", "--warmup", "1", "--size", SIZE, "--rounds", "2"]
    assert main([*args, "--json", str(old)]) == 0
    doc = json.loads(old.read_text())
    assert doc["schema_version"] == 4 and len(doc["rounds"]) == 2 and doc["frames_measured"] == 8
    assert doc["statistics"]["fps"]["interval"]["over"] == "rounds" and "text" in doc["verdict"]
    assert set(doc["noise"]) >= {"load_before", "load_after", "cpu_mhz_before", "busy", "reasons"}
    capsys.readouterr()
    rc = main([*args, "--baseline", str(old), "--junit", str(xml)])
    out = capsys.readouterr().out
    assert rc in (0, 1)  # which one is the machine's business; the decision's logic is tested above
    assert "Against " in out.splitlines()[0]
    case = ET.parse(xml).getroot().find("testsuite/testcase")
    assert case.get("name") == f"no-engine vs {old.name}"
    assert (case.find("failure") is not None) == (rc == 1)
    # another size is refused before anything runs, in one line
    rc = main(["bench", MODEL, "--no-engine", "--frames", "4", "--size", "32x24", "--baseline", str(old)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "not a baseline of this run: size differs" in err[0], err


def test_planted_slowdown_is_off_by_default_and_checked(monkeypatch):
    from parrender.measure.benchmark import PLANTED_SLOWDOWN_ENV, planted_slowdown

    monkeypatch.delenv(PLANTED_SLOWDOWN_ENV, raising=False)
    assert planted_slowdown() == 0.0
    monkeypatch.setenv(PLANTED_SLOWDOWN_ENV, "0.3")
    assert planted_slowdown() == pytest.approx(0.3)
    monkeypatch.setenv(PLANTED_SLOWDOWN_ENV, "lots")
    with pytest.raises(ValueError, match=PLANTED_SLOWDOWN_ENV):
        planted_slowdown()


def test_render_expect_passes_fails_with_a_heat_map_and_refuses_bad_goldens(
    egl, tmp_path, capsys, monkeypatch
):
    from parrender.cli import main

    monkeypatch.setenv("PARRENDER_CACHE_DIR", str(tmp_path))
    golden, out = tmp_path / "golden.png", tmp_path / "frame.png"
    args = ["render", MODEL, "--size", SIZE]
    assert main([*args, "-o", str(golden)]) == 0
    assert main([*args, "-o", str(out), "--expect", str(golden)]) == 0
    assert not (tmp_path / "frame-diff.png").exists()
    capsys.readouterr()
    # flat shading against a Phong golden: off beyond 0.1%, exit 1 with the heat map beside the output
    assert main([*args, "-o", str(out), "--expect", str(golden), "--shading", "flat"]) == 1
    err = capsys.readouterr().err
    assert "differs from" in err and (tmp_path / "frame-diff.png").exists()
    # ...and within a generous limit
    assert (
        main([*args, "-o", str(out), "--expect", str(golden), "--shading", "flat", "--max-off", "90%"]) == 0
    )
    capsys.readouterr()
    bad = tmp_path / "bad.png"
    bad.write_text("not a png")
    assert main([*args, "-o", str(out), "--expect", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"parrender: error: {bad}: not a readable image"), err


def compare_doc(medians, settings=None, size=(64, 48)):
    """A crafted compare results.json: one model, single and db-2 with the given round medians."""

    def run(name, ms):
        rs = rounds(ms)
        return {
            "config": {"name": name, "mode": "db" if name != "single" else "single", "workers": 2},
            "settings": settings or {"shading": "phong"},
            "rounds": [{"round": i, "frames_ms": r} for i, r in enumerate(rs)],
            "frames": [{"wall": t / 1000.0} for r in rs for t in r],
        }

    return {
        "schema": "parrender-compare", "size": list(size),
        "models": [{"model": {"name": "bunny", "content_hash": "h1"},
                    "runs": [run("single", [20.0] * 3), run("db-2", medians)]}],
    }  # fmt: skip


def test_compare_baseline_checks_every_config(tmp_path):
    from types import SimpleNamespace

    from parrender.measure import compare_baseline as cb

    folder = tmp_path / "old"
    folder.mkdir()
    (folder / "results.json").write_text(json.dumps(compare_doc([10.0, 10.1, 9.9])))
    base = cb.load_compare_baseline(folder)
    doc = compare_doc([14.0, 14.2, 13.9])
    cb.check_compare(doc, base, "old", 0.05)
    single, db2 = doc["models"][0]["runs"]
    assert not single["baseline"]["regressed"] and db2["baseline"]["regressed"]
    cases = cb.compare_junit_cases(doc)
    assert [c.failure is not None for c in cases] == [False, True]
    root = ET.fromstring(junit.junit_xml("parrender compare", cases))
    assert root.find("testsuite").get("failures") == "1"
    # other settings: not comparable, which fails too
    doc = compare_doc([10.0, 10.1, 9.9], settings={"shading": "flat"})
    cb.check_compare(doc, base, "old", 0.05)
    assert "setting shading differs" in doc["models"][0]["runs"][1]["baseline"]["mismatch"]
    # a config or size the baseline does not hold is refused before any run
    model = SimpleNamespace(name="bunny", content_hash="h1")
    cb.refuse_other_models("old", base, [model], [SimpleNamespace(name="db-2")], (64, 48))
    with pytest.raises(ValueError, match="no measured run of config '2d-2'"):
        cb.refuse_other_models("old", base, [model], [SimpleNamespace(name="2d-2")], (64, 48))
    with pytest.raises(ValueError, match="size differs"):
        cb.refuse_other_models("old", base, [model], [SimpleNamespace(name="db-2")], (32, 24))
    (folder / "results.json").write_text('{"schema": "parrender-bench"}')
    with pytest.raises(ValueError, match="not a parrender compare results.json"):
        cb.load_compare_baseline(folder)
