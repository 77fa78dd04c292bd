"""Time-multiplexing (``dplex``): the config's period/phase checks, frames in order and equal to the
single-context frame of their own camera, worker failures in one phase, the frame-rate equalizer,
the bench's throughput/latency figures, and a stopped pipelined bench leaving nothing behind."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import pty
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from procs import process_alive
from test_faults import MEASURED, children_of, mapped_segment, segment_exists, wait_until

from parrender.balance.framerate import SLOWDOWN, FramerateEqualizer
from parrender.config import ConfigError, load_config, parse_config, resolve_config
from parrender.decomp.modes.dplex import child_for_frame, schedule
from parrender.parallel.engine import Engine, EngineError, WorkerError, render_reference
from parrender.parallel.faults import FAULT_ENV
from parrender.parallel.pipeline import Pipeline, open_engine

MODEL = "synth:sphere:2000"
SIZE = (64, 48)
REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("dplex-cache")


@pytest.fixture(scope="module")
def model(cache_dir):
    from parrender.mesh.model import load_model

    return load_model(MODEL, cache_dir=cache_dir)


def dplex_config(children: str, top: str = "", engine: str = "") -> dict:
    """A parsed dplex config document: ``children`` is the TOML of the compound's body."""
    import tomllib

    text = f'name = "t"\n[engine]\n{engine}\n[compound]\nmode = "dplex"\n{top}\n{children}'
    return tomllib.loads(text)


def child(body: str) -> str:
    return f"[[compound.children]]\n{body}\n"


def cameras(n: int):
    """Views that differ even for a sphere (the distance changes), so a frame of another camera would show."""
    from parrender.render.camera import DEFAULT_DISTANCE, spin_camera

    return [spin_camera(7 * k, distance=DEFAULT_DISTANCE * (1.0 + 0.06 * k)) for k in range(n)]


def pipelined(engine, views, copy=True):
    """Every view through ``engine`` with up to ``frames_in_flight`` submitted; (images, phases)."""
    images, phases, submitted = [], [], 0
    while len(images) < len(views):
        while submitted < len(views) and submitted - len(images) < engine.frames_in_flight:
            engine.submit(views[submitted])
            submitted += 1
        images.append(engine.collect(copy=copy))
        phases.append(engine.last_timings.phase)
    return images, phases


# -- the config (no GL) -----------------------------------------------------------------------------
def test_defaults_and_explicit_schedules():
    config = resolve_config("dplex-2")
    assert schedule(config.compound) == [(2, 0), (2, 1)]
    assert [child_for_frame(schedule(config.compound), f) for f in range(5)] == [0, 1, 0, 1, 0]
    uneven = parse_config(
        dplex_config(
            child("period = 2\nphase = 0") + child("period = 4\nphase = 1") + child("period = 4\nphase = 3")
        )
    )
    slots = schedule(uneven.compound)
    assert [child_for_frame(slots, f) for f in range(8)] == [0, 1, 0, 2, 0, 1, 0, 2]
    nested = resolve_config("dplex-db-4")
    assert nested.worker_count() == 4 and [c.mode for c in nested.compound.children] == ["db", "db"]
    # a phase alone takes the default period (the child count)
    given = parse_config(dplex_config(child("phase = 1") + child("phase = 0")))
    assert schedule(given.compound) == [(2, 1), (2, 0)]


@pytest.mark.parametrize("children, key, words", [
    (child("period = 0") + child(""), "compound.children[0].period", "must be in [1,"),
    (child("period = 2.5") + child(""), "compound.children[0].period", "must be an integer"),
    (child('phase = "1"') + child(""), "compound.children[0].phase", "must be an integer"),
    (child("phase = -1") + child(""), "compound.children[0].phase", "must be in [0,"),
    (child("period = 2\nphase = 2") + child(""), "compound.children[0].phase", "must be in [0, period)"),
    (child("phase = 0") + child("phase = 0"), "compound.children[1].phase", "frame 0 would be rendered by both"),
    (child("period = 3\nphase = 0") + child("period = 3\nphase = 1"), "compound.children",
     "no child renders frame 2"),
    (child("period = 2\nphase = 0") + child("period = 4\nphase = 2"), "compound.children[1].phase",
     "frame 2 would be rendered by both"),
])  # fmt: skip
def test_bad_period_and_phase_are_one_line_config_errors(children, key, words):
    with pytest.raises(ConfigError) as err:
        parse_config(dplex_config(children), "bad.toml")
    message = str(err.value)
    assert message.startswith(f"bad.toml: {key}: "), message
    assert words in message and "\n" not in message, message


def test_dplex_keys_elsewhere_are_refused(tmp_path):
    import tomllib

    for text, key in (
        (
            '[compound]\nmode = "db"\n[[compound.children]]\nperiod = 2\n[[compound.children]]\n',
            "compound.children[0].phase",
        ),
        ('[compound]\nmode = "dplex"\nworkers = 2\nframerate = 1\n', "compound.framerate"),
        ('[compound]\nmode = "db"\nworkers = 2\nframerate = true\n', "compound.framerate"),
    ):
        with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
            parse_config(tomllib.loads(text), "bad.toml")
    # not below the root: compile_plan refuses it for a non-dplex root, the pipeline for a dplex one
    from parrender.decomp.compound import compile_plan

    inner = parse_config(
        tomllib.loads(
            '[compound]\nmode = "db"\n[[compound.children]]\nmode = "dplex"\n'
            "workers = 2\n[[compound.children]]\n"
        ),
        "bad.toml",
    )
    with pytest.raises(ConfigError, match="allowed only at the root"):
        compile_plan(inner)
    twice = parse_config(dplex_config(child('mode = "dplex"\nworkers = 2') + child("")), "bad.toml")
    with pytest.raises(
        ConfigError, match=r"compound.children\[0\]: a 'dplex' compound is allowed only at the root"
    ):
        Pipeline(twice, model=None)


def test_framerate_equalizer_paces_at_the_smoothed_interval():
    pacer = FramerateEqualizer([2, 2])
    assert pacer.interval is None and pacer.wait(10.0) == 0.0
    pacer.observe(0.20, 2)
    pacer.observe(0.30, 2)
    assert pacer.interval == pytest.approx(SLOWDOWN * 0.125)
    pacer.observe(0.10, 2)  # the window is max(period) samples: the first one drops out
    assert pacer.interval == pytest.approx(SLOWDOWN * 0.10)
    pacer.released(1.0)
    assert pacer.wait(1.02) == pytest.approx(1.0 + SLOWDOWN * 0.10 - 1.02)
    assert pacer.wait(2.0) == 0.0  # late frames go at once: the pacer never holds back a slow pipeline
    pacer.frozen = True
    pacer.observe(5.0, 1)
    assert pacer.interval == pytest.approx(SLOWDOWN * 0.10)
    with pytest.raises(ValueError):
        FramerateEqualizer([0])


# -- frames through the pipeline ----------------------------------------------------------------------
@pytest.mark.parametrize("name_or_children", ["dplex-2", "dplex-db-4", "uneven"])
def test_frames_come_back_in_order_each_the_single_context_frame_of_its_camera(egl, model, name_or_children):
    if name_or_children == "uneven":
        config = parse_config(
            dplex_config(
                child("period = 2\nphase = 0")
                + child('period = 4\nphase = 1\nmode = "2d"\nworkers = 2')
                + child("period = 4\nphase = 3")
            )
        )
        expected = [0, 1, 0, 2, 0, 1, 0, 2]
    else:
        config = resolve_config(name_or_children)
        expected = [0, 1] * 4
    views = cameras(8)
    engine = open_engine(config, model, SIZE)
    assert isinstance(engine, Pipeline) and engine.frames_in_flight == len(config.compound.children)
    with engine:
        images, phases = pipelined(engine, views)
        one = engine.render(views[3])  # one frame alone: submit + collect
    assert phases == expected
    for k, (image, camera) in enumerate(zip(images, views)):
        reference = render_reference(engine.output_plan, model.tree, camera, engine.settings)
        assert np.array_equal(image, reference), f"frame {k} is not the single-context frame of its camera"
    assert np.array_equal(one, images[3])
    assert not np.array_equal(images[0], images[1])
    assert engine.output_plan.worker_count == config.worker_count()


def test_open_engine_gives_a_plain_engine_outside_dplex_and_submit_collect_equal_render(egl, model):
    engine = open_engine(resolve_config("db-2"), model, SIZE)
    assert isinstance(engine, Engine) and engine.frames_in_flight == 1
    views = cameras(3)
    with engine:
        rendered = [engine.render(v) for v in views]
        engine.submit(views[0])
        with pytest.raises(EngineError, match="already in flight"):
            engine.submit(views[1])
        split = engine.collect()
        with pytest.raises(EngineError, match="no frame in flight"):
            engine.collect()
    assert np.array_equal(split, rendered[0])


def test_views_stay_valid_until_the_next_collect(egl, model):
    # copy=False hands out each phase's own output buffer; the next frame of the same phase must not
    # overwrite it before the caller has moved on
    views = cameras(6)
    with open_engine(resolve_config("dplex-2"), model, SIZE) as engine:
        got = []
        submitted = 0
        for k in range(len(views)):
            while submitted < len(views) and submitted - k < 2:
                engine.submit(views[submitted])
                submitted += 1
            image = engine.collect(copy=False)
            got.append(image.copy())
        references = [render_reference(engine.output_plan, model.tree, v, engine.settings) for v in views]
    assert all(np.array_equal(a, b) for a, b in zip(got, references))


def test_paced_pipeline_renders_the_same_frames(egl, model):
    config = parse_config(dplex_config("workers = 2", top="framerate = true"))
    views = cameras(6)
    with open_engine(config, model, SIZE) as engine:
        images, phases = pipelined(engine, views)
        assert engine.pacer is not None and engine.pacer.interval > 0
        engine.freeze_balance()
        assert engine.pacer.frozen
    assert phases == [0, 1] * 3
    for image, camera in zip(images, views):
        assert np.array_equal(
            image, render_reference(engine.output_plan, model.tree, camera, engine.settings)
        )


# -- failures ---------------------------------------------------------------------------------------
MIXED = child("period = 2\nphase = 0") + child('period = 2\nphase = 1\nmode = "db"\nworkers = 2')
"""Phase 0 one worker, phase 1 two: ``worker=1`` of the fault hook names a worker of phase 1 only."""


def test_a_worker_failure_in_one_phase_stops_the_pipeline_and_names_the_phase(egl, model, monkeypatch):
    monkeypatch.setenv(FAULT_ENV, "worker=1,frame=2,kind=exit")
    config = parse_config(dplex_config(MIXED, engine="frame_timeout_s = 30"))
    views = cameras(6)
    engine = open_engine(config, model, SIZE).start()
    pids = [w["pid"] for w in engine.worker_info]
    segments = [e.memory.name for e in engine.engines]
    try:
        with pytest.raises(WorkerError) as err:
            pipelined(engine, views)  # phase 1's second frame is pipeline frame 3
    finally:
        engine.close()
    message = str(err.value)
    assert message.startswith("dplex phase 1 (compound.children[1]): worker 1 (eye mono"), message
    assert "exit code 3" in message and err.value.worker == 1
    assert not any(process_alive(pid) for pid in pids)
    assert not any(segment_exists(s) for s in segments)
    assert not mp.active_children()
    with pytest.raises(EngineError, match="closed"):
        engine.submit(views[0])


def test_restart_in_one_phase_keeps_every_frame_right(egl, model, monkeypatch):
    monkeypatch.setenv(FAULT_ENV, "worker=1,frame=2,kind=segv")
    config = parse_config(dplex_config(MIXED, engine='on_worker_failure = "restart"\nframe_timeout_s = 10'))
    views = cameras(6)
    with open_engine(config, model, SIZE) as engine:
        images, phases = pipelined(engine, views)
        events = engine.restart_events
        restarts = engine.restarts
    assert restarts == 1 and [(e["phase"], e["worker"], e["frame_id"]) for e in events] == [(1, 1, 2)]
    assert phases == [0, 1] * 3
    for image, camera in zip(images, views):
        assert np.array_equal(
            image, render_reference(engine.output_plan, model.tree, camera, engine.settings)
        )


# -- the benchmark ----------------------------------------------------------------------------------
def test_bench_reports_throughput_latency_and_jitter(egl, model, tmp_path):
    from parrender.measure.bench_text import format_report, write_csv
    from parrender.measure.benchmark import run_benchmark
    from parrender.render.renderer import RenderSettings

    views = cameras(12)
    results = {}
    for name in ("single", "dplex-2"):
        results[name] = run_benchmark(
            model, resolve_config(name), SIZE, RenderSettings(), 8, 2, lambda f: views[f + 2], "views"
        )
    single, dplex = (results[n] for n in ("single", "dplex-2"))
    assert single.frames_in_flight == 1 and dplex.frames_in_flight == 2
    for result in results.values():
        doc = result.to_json([])
        s = doc["summary"]
        frames = doc["frames"]
        assert doc["frames_measured"] == 8 and doc["schema_version"] >= 3
        latencies = [f["latency"] for f in frames]
        assert latencies == [f["wall"] for f in frames]
        assert s["latency_ms"]["median"] == pytest.approx(1000 * float(np.median(latencies)))
        delivered = [f["interval"] if f["interval"] is not None else f["wall"] for f in frames]
        assert s["throughput_fps"] == pytest.approx(len(frames) / sum(delivered))
        assert s["jitter_ms"] == pytest.approx(1000 * float(np.std(delivered)))
        assert s["fps_mean"] == pytest.approx(s["throughput_fps"])
        text = format_report(result)
        assert "throughput (FPS)" in text and "latency" in text
    # one frame in flight: latency is the frame time and nothing else is measured
    assert all(f["interval"] is None and f["phase"] is None for f in single.to_json([])["frames"])
    frames = dplex.to_json([])["frames"]
    assert [f["phase"] for f in frames] == [0, 1] * 4  # warm-up frames 0, 1 went to phases 0, 1
    assert all(f["interval"] > 0 for f in frames) and all(f["phase_tasks"] == [f["phase"]] for f in frames)
    # a phase's other worker drew another frame: it is neither idle nor counted
    assert all(f["idle_share"] is None for f in frames)
    write_csv(tmp_path / "d.csv", dplex)
    rows = (tmp_path / "d.csv").read_text().splitlines()
    assert len(rows) == 9 and "interval_ms" in rows[0] and "phase" in rows[0]


def test_compare_report_shows_throughput_and_latency(egl, model, tmp_path):
    from parrender.measure.compare import compare
    from parrender.measure.report import write_report
    from parrender.render.renderer import RenderSettings

    views = cameras(12)
    doc = compare(
        [(model, 0.0)],
        [resolve_config("dplex-2")],
        SIZE,
        RenderSettings(),
        4,
        2,
        lambda m: (lambda f: views[f + 2], "views"),
        3,
        tmp_path,
    )
    runs = {r["config"]["name"]: r for r in doc["models"][0]["runs"]}
    assert set(runs) == {"single", "dplex-2"}
    for run in runs.values():
        assert run["throughput_fps"] == pytest.approx(run["summary"]["throughput_fps"])
        assert run["latency_ms"] == pytest.approx(run["summary"]["latency_ms"]["median"])
        assert run["image_error"]["max_diff"] == 0
    assert runs["single"]["speedup"] == pytest.approx(1.0)
    # one round: the speedup is the ratio of the two runs' median-interval FPS (measure.statistics),
    # the interval's centre, not the ratio of the mean throughputs
    figures = {name: run["statistics"] for name, run in runs.items()}
    assert runs["dplex-2"]["speedup"] == pytest.approx(figures["dplex-2"]["speedup"]["value"])
    assert runs["dplex-2"]["speedup"] == pytest.approx(
        figures["dplex-2"]["fps"]["value"] / figures["single"]["fps"]["value"]
    )
    paths = write_report(doc, tmp_path)
    html, md = paths["html"].read_text(), paths["md"].read_text()
    assert "throughput FPS" in html and "latency ms" in html and "throughput FPS" in md
    delivery = doc["models"][0]["plots"]["delivery"]
    assert (tmp_path / delivery).stat().st_size > 0 and delivery in html and delivery in md
    assert runs["dplex-2"]["config"]["mode"] == "dplex"


# -- stopping a pipelined bench ---------------------------------------------------------------------
@pytest.mark.parametrize(
    "sig, code, word", [(signal.SIGTERM, 143, "terminated"), (signal.SIGINT, 130, "interrupted")]
)
def test_stopping_a_pipelined_bench_leaves_nothing_behind(egl, cache_dir, tmp_path, sig, code, word):
    out_json = tmp_path / "partial.json"
    env = dict(os.environ, PARRENDER_CACHE_DIR=str(cache_dir))
    env.pop(FAULT_ENV, None)
    pty_master, pty_slave = pty.openpty()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "parrender.cli",
            "bench",
            MODEL,
            "-c",
            "dplex-db-4",
            "--frames",
            "1000000",
            "--warmup",
            "1",
            "--size",
            "64x48",
            "--json",
            str(out_json),
        ],
        env=env,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=pty_slave,
        start_new_session=True,
    )
    os.close(pty_slave)
    err = bytearray()
    measuring = threading.Event()

    def drain() -> None:
        while True:
            try:
                chunk = os.read(pty_master, 65536)
            except OSError:
                break
            if not chunk:
                break
            err.extend(chunk)
            if MEASURED.search(err):
                measuring.set()

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    found: dict[int, str] = {}
    try:
        assert measuring.wait(60), f"no frame measured: {bytes(err)!r}"

        def ready() -> bool:
            for pid in children_of(proc.pid):
                segment = mapped_segment(pid)
                if segment is not None:
                    found[pid] = segment
            return len(found) >= 4

        assert wait_until(ready, 10.0, 0.05) is not None, found
        assert len(set(found.values())) == 2, "two phases, each with its own segment"
        os.killpg(proc.pid, sig)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=10)
        reader.join(10)
        os.close(pty_master)
    text = bytes(err).decode(errors="replace")
    assert proc.returncode == code, text
    assert word in text and "Traceback" not in text, text
    doc = json.loads(out_json.read_text())
    assert doc["complete"] is False and 1 <= doc["frames_measured"] < 1000000
    assert doc["frames_in_flight"] == 2
    assert not any(process_alive(pid) for pid in found)
    assert not any(segment_exists(s) for s in set(found.values()))


def test_shipped_dplex_configs_load():
    for name in ("dplex-2", "dplex-2-paced", "dplex-db-4"):
        config = load_config(REPO / "configs" / f"{name}.toml")
        assert config.compound.mode == "dplex"
    assert load_config(REPO / "configs" / "dplex-2-paced.toml").compound.params.framerate is True
