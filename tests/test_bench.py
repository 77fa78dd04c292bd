"""``parrender bench``: output formats (eqPly line, JSON schema, CSV), the in-process path and Ctrl-C."""

from __future__ import annotations

import csv
import io
import json
import multiprocessing as mp
import re

import pytest

from parrender.cli import main
from parrender.commands import bench as bench_command
from parrender.measure import bench_text, benchmark, summary
from parrender.measure.run import Progress
from parrender.measure.summary import FrameRecord
from parrender.parallel.stats import TaskFrameStats

MODEL = "synth:sphere:2000"
SIZE = "64x48"
FRAMES = 3
EQPLY_LINE = re.compile(r"^\d+\.\d ms for \d+ frames @ \d+\.\d\d FPS$")
FRAME_KEYS = {
    "frame_id",
    "frame",
    "wall",
    "total",
    "send",
    "render_wait",
    "composite",
    "assemble",
    "sync",
    "workers",
}


@pytest.fixture(autouse=True)
def cache_dir(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("PARRENDER_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "bench-cache"))


def run_cli(args, capsys) -> tuple[int, str]:
    rc = main(args)
    return rc, capsys.readouterr().out


def check_document(doc: dict, frames: int, complete: bool, workers: int) -> None:
    assert doc["schema"] == benchmark.SCHEMA and doc["schema_version"] == benchmark.SCHEMA_VERSION
    assert doc["complete"] is complete
    for key, kind in (("machine", dict), ("config", dict), ("model", dict), ("settings", dict), ("summary", dict),
                      ("frames", list), ("command_line", list), ("workers", list), ("startup_s", float),
                      ("camera", str), ("size", list), ("engine", bool)):  # fmt: skip
        assert isinstance(doc[key], kind), key
    machine = doc["machine"]
    assert isinstance(machine["cpu_model"], str) and machine["cpu_model"]
    assert isinstance(machine["cores"], int) and machine["cores"] >= 1
    assert isinstance(machine["gl"].get("renderer"), str)
    assert {"name", "mode", "workers", "compositing", "source"} <= set(doc["config"])
    assert doc["config"]["workers"] == workers
    assert doc["model"]["name"] == "sphere-2k" and doc["model"]["triangles"] == 2000
    assert "content_hash" in doc["model"]
    assert doc["size"] == [64, 48]
    assert len(doc["frames"]) == frames == doc["frames_measured"]
    for rec in doc["frames"]:
        assert FRAME_KEYS <= set(rec)
        assert rec["total"] > 0 and rec["wall"] > 0
        assert all(isinstance(rec[k], float) for k in ("total", "send", "render_wait", "composite", "sync"))
        assert len(rec["workers"]) == max(workers, 1)
        assert {"cull", "draw", "readback", "busy", "triangles"} <= set(rec["workers"][0])
    assert [rec["frame"] for rec in doc["frames"]] == list(range(frames))
    s = doc["summary"]
    assert s["frames"] == frames
    if frames:
        assert s["frame_ms"]["median"] > 0 and s["frame_ms"]["p95"] >= s["frame_ms"]["median"]
        assert 0.0 <= s["overhead"] <= 1.0
        assert set(summary.STAGES) <= set(s["stages_ms"])


def check_csv(path, frames: int, config: str) -> None:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == frames
    assert list(rows[0]) == list(bench_text.CSV_COLUMNS)
    assert all(r["config"] == config and r["width"] == "64" and r["height"] == "48" for r in rows)
    assert all(float(r["total_ms"]) > 0 for r in rows)


def test_bench_engine_json_csv_and_eqply_line(egl, tmp_path, capsys):
    out_json, out_csv = tmp_path / "run.json", tmp_path / "run.csv"
    rc, out = run_cli(["bench", MODEL, "-c", "db-2", "--frames", str(FRAMES), "--warmup", "1", "--size", SIZE,
                       "--json", str(out_json), "--csv", str(out_csv)], capsys)  # fmt: skip
    assert rc == 0
    lines = out.splitlines()
    assert lines[0].startswith("verdict: db-2 renders at ") and "95% CI" in lines[0], lines[0]
    first = lines[2]
    assert EQPLY_LINE.match(first), first
    for label in ("cull", "draw", "readback", "sync wait", "composite", "assemble", "overhead", "engine start-up",
                  "model load"):  # fmt: skip
        assert label in out
    doc = json.loads(out_json.read_text())
    check_document(doc, FRAMES, complete=True, workers=2)
    assert doc["config"]["name"] == "db-2" and doc["config"]["mode"] == "db"
    assert doc["config"]["compositing"] == "direct-send" and len(doc["config"]["tasks"]) == 2
    assert len(doc["workers"]) == 2 and all("pid" in w for w in doc["workers"])
    assert doc["summary"]["workers"][1]["draw"]["median"] is not None
    check_csv(out_csv, FRAMES, "db-2")
    assert not mp.active_children()


def test_bench_no_engine(egl, tmp_path, capsys):
    out_json, out_csv = tmp_path / "run.json", tmp_path / "run.csv"
    rc, out = run_cli(["bench", MODEL, "--no-engine", "--frames", str(FRAMES), "--warmup", "1", "--size", SIZE,
                       "--json", str(out_json), "--csv", str(out_csv)], capsys)  # fmt: skip
    assert rc == 0
    assert EQPLY_LINE.match(out.splitlines()[2])
    doc = json.loads(out_json.read_text())
    check_document(doc, FRAMES, complete=True, workers=0)
    assert doc["engine"] is False and doc["config"]["mode"] == "in-process"
    check_csv(out_csv, FRAMES, "no-engine")


def test_no_engine_rejects_parallel_config(egl, capsys):
    rc = main(["bench", MODEL, "--no-engine", "-c", "db-2", "--frames", "1", "--size", SIZE])
    assert rc == 2
    assert "--no-engine" in capsys.readouterr().err


def test_ctrl_c_writes_partial_json_and_exits_130(egl, tmp_path, capsys, monkeypatch):
    real = bench_command.camera_sequence

    def interrupting(*args, **kwargs):
        camera_at, desc = real(*args, **kwargs)

        def at(frame):
            if frame == 2:
                raise KeyboardInterrupt
            return camera_at(frame)

        return at, desc

    monkeypatch.setattr(bench_command, "camera_sequence", interrupting)
    out_json = tmp_path / "partial.json"
    rc, out = run_cli(["bench", MODEL, "-c", "single", "--frames", "10", "--warmup", "1", "--size", SIZE,
                       "--json", str(out_json)], capsys)  # fmt: skip
    assert rc == 130
    doc = json.loads(out_json.read_text())
    check_document(doc, 2, complete=False, workers=1)
    assert doc["frames_requested"] == 10
    assert "incomplete" in out
    assert not mp.active_children(), "the engine stopped its workers"


# -- no GL needed ---------------------------------------------------------------------------------
def fake_frame(i: int, wall: float, draws: list[float]) -> FrameRecord:
    from parrender.parallel.engine import FrameTimings

    workers = [TaskFrameStats(cull=0.001, draw=d, readback=0.002, busy=d + 0.003, composite=0.001, triangles=10,
                              leaves=1, roi_pixels=100) for d in draws]  # fmt: skip
    timings = FrameTimings(i + 1, total=wall, render_wait=wall, composite=0.001, sync=0.0005, workers=workers)
    return FrameRecord(i, wall, timings)


def test_summary_uses_medians_and_defines_overhead():
    frames = [fake_frame(0, 0.010, [0.004, 0.006]), fake_frame(1, 0.020, [0.008, 0.005]),
              fake_frame(2, 1.000, [0.500, 0.001])]  # fmt: skip
    s = summary.summarize(frames)
    assert s["frame_ms"]["median"] == pytest.approx(20.0)  # the 1 s outlier does not move a median
    assert s["stages_ms"]["draw"]["median"] == pytest.approx(8.0)  # slowest worker per frame: 6, 8, 500
    assert s["overhead"] == pytest.approx(1 - 8.0 / 20.0)
    assert s["fps_median"] == pytest.approx(50.0)
    assert s["fps_mean"] == pytest.approx(3 / 1.03)
    assert [w["draw"]["median"] for w in s["workers"]] == pytest.approx([8.0, 5.0])
    assert frames[0].to_json()["frame"] == 0 and frames[0].to_json()["workers"][1]["draw"] == 0.006
    assert EQPLY_LINE.match(summary.eqply_line(s))


def test_progress_is_silent_without_a_terminal():
    stream = io.StringIO()
    progress = Progress(stream)
    progress.status("loading")
    progress.update("frames", 3, 10)
    progress.clear()
    assert stream.getvalue() == ""
    shown = Progress(stream, enabled=True)
    shown.update("frames", 10, 10)
    shown.clear()
    assert "10/10" in stream.getvalue() and stream.getvalue().endswith("\r")
