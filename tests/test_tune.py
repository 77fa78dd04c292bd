"""``parrender tune``: the written config loads and names a measured candidate, the JSON holds every
run, the plan fits the budget, and bad budgets and arguments are one-line errors (exit 2)."""

from __future__ import annotations

import json
import tomllib

import pytest

from parrender.cli import main
from parrender.config import BALANCE_MODES, load_config, shipped_config_dir
from parrender.measure import tune

MODEL = "synth:sphere:2000"
SIZE = "64x48"
BUDGET = "30"  # seconds of wall time: the probe alone can take 10 s on a cold numba cache


@pytest.fixture(autouse=True)
def cache_dir(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("PARRENDER_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "tune-cache"))


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """One small study: its exit code, output, written config and JSON document."""
    folder = tmp_path_factory.mktemp("tune")
    out, doc = folder / "tuned.toml", folder / "tune.json"
    mp = pytest.MonkeyPatch()
    mp.setenv("PARRENDER_CACHE_DIR", str(folder / "cache"))
    try:
        rc = main(["tune", MODEL, "--size", SIZE, "--budget", BUDGET, "-o", str(out), "--json", str(doc)])
    finally:
        mp.undo()
    return rc, out, json.loads(doc.read_text())


def test_tune_writes_a_loadable_config_naming_a_measured_candidate(tuned):
    rc, out, doc = tuned
    assert rc == 0
    measured = {c["label"] for c in doc["candidates"] if any(r["complete"] for r in c["rounds"])}
    assert tune.BASELINE in measured and len(measured) >= 2
    assert doc["recommended"] in measured
    text = out.read_text()
    assert text.startswith("# parrender tune ") and doc["recommended"] in text.splitlines()[0]
    config = load_config(out)
    name, _, mode = doc["recommended"].partition("+")
    assert config.name == name
    assert config.balance.mode == (mode or "none")
    shipped = load_config(shipped_config_dir() / f"{name}.toml")
    assert config.worker_count() == shipped.worker_count()
    # the recommendation is the fastest, or the simplest candidate within noise of the fastest
    fastest = doc["verdict"]["fastest"]
    assert doc["recommended"] == fastest or doc["recommended"] in doc["verdict"]["within_noise_of_fastest"]


def test_tuned_config_loads_in_bench(tuned, tmp_path, capsys):
    _, out, _ = tuned
    bench_json = tmp_path / "bench.json"
    assert (
        main(
            [
                "bench",
                MODEL,
                "-c",
                str(out),
                "--size",
                SIZE,
                "--frames",
                "2",
                "--warmup",
                "1",
                "--json",
                str(bench_json),
            ]
        )
        == 0
    )
    doc = json.loads(bench_json.read_text())
    assert doc["config"]["source"] == str(out)
    assert doc["config"]["balance"]["mode"] == load_config(out).balance.mode


def test_tune_json_holds_every_candidates_rounds(tuned):
    _, _, doc = tuned
    assert doc["schema"] == tune.SCHEMA and doc["schema_version"] == tune.SCHEMA_VERSION
    plan = doc["plan"]
    assert [c["label"] for c in doc["candidates"]] == plan["candidates"]
    assert plan["candidates"][0] == tune.BASELINE
    # every candidate is in the plan, left out by it, or refused by its config (no compound to balance)
    refused = {f"{u['name']}+{u['balance']}" for u in doc["not_balanceable"]}
    assert "single+load" in refused and "eye-2+load" in refused
    shipped = {p.stem for p in shipped_config_dir().glob("*.toml") if load_config(p).cluster is None}
    every = {s for s in shipped} | {
        f"{s}+{mode}" for s in shipped for mode in BALANCE_MODES if mode != "none"
    }
    assert set(plan["candidates"]) | set(plan["left_out"]) | refused == every
    for cand in doc["candidates"]:
        rounds = [r["round"] for r in cand["rounds"]]
        assert rounds == sorted(set(rounds)) and all(
            0 <= r < plan["rounds_run"] <= tune.ROUNDS for r in rounds
        )
        for run in cand["rounds"]:
            assert run["label"] == cand["label"]
            assert run["frames"] == plan["frames"] and run["fps_median"] > 0 and run["wall_s"] > 0
        if not cand["rounds"] or not all(r["complete"] for r in cand["rounds"]):
            assert cand["label"] in doc["skipped"]
        assert len(cand["ratios"]) == len([r for r in cand["rounds"] if r["complete"]])
    baseline = doc["candidates"][0]
    assert baseline["ratios"] and all(r == pytest.approx(1.0) for r in baseline["ratios"])
    for label in plan["left_out"]:
        assert label in doc["skipped"]
    # the plan fits what the probe left of the budget
    assert doc["probe"]["wall_s"] + plan["estimate_s"] <= doc["budget_s"]


def test_too_small_a_budget_is_a_one_line_error(tmp_path, capsys):
    out = tmp_path / "tuned.toml"
    assert main(["tune", MODEL, "--size", SIZE, "--budget", "0.2", "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("parrender: error: --budget") and "too small" in err[0]
    assert not out.exists()


def exit_code(argv: list[str]) -> int:
    """``main``'s exit code, whether argparse exits (SystemExit) or the command returns it."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


@pytest.mark.parametrize("argv, words", [
    (["--budget", "0"], "--budget must be a positive number"),
    (["--budget", "nan"], "--budget must be a positive number"),
    (["--budget", "soon"], "--budget"),
    (["--size", "64by48"], "--size"),
    (["--view", "0,0,2", "--camera-path", "configs/paths/zoom-side.path"], "not allowed with"),
    (["-o", "/nonexistent-folder/tuned.toml"], "does not exist"),
    (["--json", "/nonexistent-folder/t.json"], "does not exist"),
    (["--camera-path", "/nonexistent-folder/p.path"], "p.path"),
])  # fmt: skip
def test_bad_arguments_exit_2(argv, words, tmp_path, capsys):
    out = [] if "-o" in argv else ["-o", str(tmp_path / "tuned.toml")]
    assert exit_code(["tune", MODEL, *out, *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert words in err[-1] and err[-1].startswith(("parrender: error:", "parrender tune: error:"))
    assert not (tmp_path / "tuned.toml").exists()


def test_plan_fits_the_budget_and_leaves_out_the_last_candidates():
    candidates, _ = tune.shipped_candidates(shipped_config_dir())
    probe = tune.Probe(wall_s=1.0, startup_s=0.8, frame_s=0.01)
    roomy = tune.plan_runs(candidates, probe, 1e6)
    assert roomy.rounds == tune.ROUNDS and roomy.frames == tune.MAX_FRAMES and not roomy.left_out
    tight = tune.plan_runs(candidates, probe, 15.0)
    assert tight.estimate_s <= 15.0 and tight.frames >= tune.MIN_FRAMES
    assert tight.candidates[0].label == tune.BASELINE
    assert list(tight.candidates) + list(tight.left_out) == candidates and tight.left_out
    with pytest.raises(ValueError, match="too small"):
        tune.plan_runs(candidates, probe, 0.5)


def test_balanced_config_text_sets_the_mode_and_keeps_the_compound():
    candidates, refused = tune.shipped_candidates(shipped_config_dir())
    balanced = next(c for c in candidates if c.label == "2d-db-4+load")
    text = tune.tuned_config_text(balanced, ["measured here"])
    assert text.startswith("# measured here\n")
    data = tomllib.loads(text)
    assert data["balance"]["mode"] == "load" and data["compound"]["mode"] == "2d"
    static = next(c for c in candidates if c.label == "2d-db-4")
    assert "balance" not in tomllib.loads(tune.tuned_config_text(static, ["x"]))
    # the load equalizer moves 2d and db compounds: a root of one task, eyes, lattices or samples has
    # nothing to move; the tile queue cuts a flat 2d or db root only
    assert {(u.name, u.balance) for u in refused} == {
        ("single", "load"),
        ("eye-2", "load"),
        ("pixel-2", "load"),
        ("subpixel-4", "load"),
        ("single", "tiles"),
        ("eye-2", "tiles"),
        ("2d-db-4", "tiles"),
        ("eye-db-4", "tiles"),
        ("pixel-2", "tiles"),
        ("subpixel-4", "tiles"),
        ("2d-pixel-4", "tiles"),
        ("subpixel-db-4", "tiles"),
        ("dplex-2", "load"),
        ("dplex-2-paced", "load"),
        ("dplex-2", "tiles"),
        ("dplex-2-paced", "tiles"),
        ("dplex-db-4", "tiles"),
    }


class FakeRun:
    """What ``run_tune`` reads of a ``BenchResult``: the frame-time medians, startup and how it ended."""

    def __init__(self, frame_ms: float, interrupted: bool = False):
        self.frame_ms, self.interrupted, self.complete, self.startup_s = (
            frame_ms,
            interrupted,
            not interrupted,
            0.01,
        )

    def summary(self) -> dict:
        return {
            "frames": 5,
            "frame_ms": {"median": self.frame_ms},
            "fps_median": 1000.0 / self.frame_ms,
            "imbalance_median": 1.0,
            "idle_share_median": 0.0,
        }


def test_ctrl_c_stops_with_what_was_measured(tmp_path, capsys, monkeypatch):
    """The third run is interrupted: the two before it are compared, written, and the exit is 130."""
    calls = []

    def fake_run_benchmark(model, config, *args, label="", **kwargs):
        calls.append(label)
        # the probe and single run at 4 ms a frame, the next candidate at 2 ms, then Ctrl-C
        return FakeRun({1: 4.0, 2: 4.0, 3: 2.0}.get(len(calls), 1.0), interrupted=len(calls) == 4)

    monkeypatch.setattr("parrender.measure.benchmark.run_benchmark", fake_run_benchmark)
    out, doc_path = tmp_path / "tuned.toml", tmp_path / "t.json"
    assert (
        main(["tune", MODEL, "--size", SIZE, "--budget", "1000", "-o", str(out), "--json", str(doc_path)])
        == 130
    )
    assert len(calls) == 4 and calls[0] == "probe"
    doc = json.loads(doc_path.read_text())
    assert doc["interrupted"] is True and doc["complete"] is False
    first, second, third = doc["candidates"][:3]
    assert [len(c["rounds"]) for c in (first, second, third)] == [1, 1, 1]
    assert third["rounds"][0]["complete"] is False and third["ratio_median"] is None
    assert second["ratio_median"] == pytest.approx(2.0)
    assert doc["recommended"] == second["label"]
    assert load_config(out).name == second["label"].partition("+")[0]
    assert "(interrupted)" in out.read_text().splitlines()[0]
    assert "parrender: interrupted" in capsys.readouterr().err


def test_ctrl_c_between_runs_keeps_the_runs_before_it(tmp_path, capsys, monkeypatch):
    """Ctrl-C outside a run's frames (say, while an engine starts) ends the study as cleanly."""
    calls = []

    def fake_run_benchmark(model, config, *args, label="", **kwargs):
        calls.append(label)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return FakeRun({3: 2.0}.get(len(calls), 4.0))

    monkeypatch.setattr("parrender.measure.benchmark.run_benchmark", fake_run_benchmark)
    doc_path = tmp_path / "t.json"
    out = tmp_path / "tuned.toml"
    assert (
        main(["tune", MODEL, "--size", SIZE, "--budget", "1000", "-o", str(out), "--json", str(doc_path)])
        == 130
    )
    doc = json.loads(doc_path.read_text())
    assert doc["interrupted"] is True
    assert [len(c["rounds"]) for c in doc["candidates"][:3]] == [1, 1, 0]
    assert doc["recommended"] == doc["candidates"][1]["label"]
