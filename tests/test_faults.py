"""Reliability of the multiprocess engine: dying, crashing and hung workers, a killed master, Ctrl-C.

Faults are injected through the worker's ``PARRENDER_FAULT`` hook (see ``parallel/faults.py``).
Every test checks that no worker process and no process holding the shared memory of *its* engine
is left (other tests may create segments at the same time, so only the engine's own label is checked).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import pty
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from procs import process_alive

from parrender.config import ConfigError, load_config
from parrender.parallel.engine import Engine, WorkerError
from parrender.parallel.faults import FAULT_ENV, FAULT_EXIT_CODE, Fault, parse_faults

MODEL = "synth:sphere:2000"
SIZE = (64, 48)
REPO = Path(__file__).resolve().parent.parent
DETECTION_BOUND_S = 5.0  # the issue asks for 2 s; the margin absorbs a loaded 2-core machine


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("faults-cache")


@pytest.fixture(scope="module")
def model(cache_dir):
    from parrender.mesh.model import load_model

    old = os.environ.get("PARRENDER_CACHE_DIR")
    os.environ["PARRENDER_CACHE_DIR"] = str(cache_dir)
    try:
        return load_model(MODEL)
    finally:
        if old is None:
            os.environ.pop("PARRENDER_CACHE_DIR", None)
        else:
            os.environ["PARRENDER_CACHE_DIR"] = old


def write_config(tmp_path, engine: str, compound: str = 'mode = "db"\nworkers = 2') -> Path:
    path = tmp_path / "faults.toml"
    path.write_text(f'name = "faults"\n[engine]\n{engine}\n[compound]\n{compound}\n')
    return path


def segment_exists(label: str) -> bool:
    """Whether any process still maps or holds the anonymous segment ``label`` (its memory exists)."""
    from parrender.parallel.shm import segment_holders

    return bool(segment_holders(label))


def wait_until(predicate, timeout: float, step: float = 0.01) -> float | None:
    """Seconds until ``predicate()`` held, or None if it did not within ``timeout``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if predicate():
            return time.monotonic() - t0
        time.sleep(step)
    return None


def assert_nothing_left(pids, segment: str) -> None:
    assert not any(process_alive(pid) for pid in pids), "no worker outlives its engine"
    assert not segment_exists(segment), "nothing holds the engine's segment any more"
    assert not mp.active_children()


def cameras():
    """Eight views that differ even for a sphere (the distance changes), so a stale pixel would show."""
    from parrender.render.camera import DEFAULT_DISTANCE, spin_camera

    return [spin_camera(7 * k, distance=DEFAULT_DISTANCE * (1.0 + 0.08 * k)) for k in range(8)]


# -- the fault hook itself (no GL) ----------------------------------------------------------------
def test_fault_spec_parsing():
    faults = parse_faults("worker=1,frame=3,kind=segv; worker=0,kind=hang,phase=composite,generation=any")
    assert faults == [Fault(1, "segv", "frame", 3, 0), Fault(0, "hang", "composite", 1, None)]
    assert parse_faults("") == []
    for bad, words in (("worker=1", "lacks kind"), ("worker=1,kind=melt", "kind must be"),
                       ("worker=x,kind=exit", "integers"), ("worker=1,kind=exit,when=3", "KEY=VALUE"),
                       ("worker=1,kind=exit,phase=draw", "phase must be")):  # fmt: skip
        with pytest.raises(ValueError, match=words):
            parse_faults(bad)


def test_engine_failure_settings_are_validated(tmp_path):
    config = load_config(write_config(tmp_path, 'on_worker_failure = "restart"\nmax_restarts = 5'))
    assert config.engine.on_worker_failure == "restart" and config.engine.max_restarts == 5
    assert load_config(write_config(tmp_path, "")).engine.max_restarts == 3
    for engine, key in (
        ('on_worker_failure = "retry"', "engine.on_worker_failure"),
        ("max_restarts = -1", "engine.max_restarts"),
        ('max_restarts = "3"', "engine.max_restarts"),
    ):
        with pytest.raises(ConfigError, match=key) as err:
            load_config(write_config(tmp_path, engine))
        assert "faults.toml" in str(err.value)


# -- on_worker_failure = "fail" ---------------------------------------------------------------------
# (kill: see the SIGKILL test below)
@pytest.mark.parametrize("kind,exit_text", [("raise", "exit code 1"), ("exit", f"exit code {FAULT_EXIT_CODE}"),
                                            ("segv", "exit code -11 (SIGSEGV)")])  # fmt: skip
def test_fail_policy_names_worker_task_and_exit_code(kind, exit_text, egl, model, tmp_path, monkeypatch):
    monkeypatch.setenv(FAULT_ENV, f"worker=1,frame=2,kind={kind}")
    config = load_config(write_config(tmp_path, "frame_timeout_s = 30"))
    views = cameras()
    engine = Engine(config, model, size=SIZE).start()
    pids, segment = [w["pid"] for w in engine.worker_info], engine.memory.name
    try:
        engine.render(views[0])
        t0 = time.monotonic()
        with pytest.raises(WorkerError) as err:
            engine.render(views[1])
        detected = time.monotonic() - t0
    finally:
        engine.close()
    message = str(err.value)
    assert err.value.worker == 1
    assert "worker 1 (eye mono" in message and "range [0.5, 1)" in message, message
    assert exit_text in message, message
    assert ("InjectedFault" in message) == (kind == "raise")
    assert detected < DETECTION_BOUND_S, f"took {detected:.2f} s; the frame timeout is 30 s"
    assert_nothing_left(pids, segment)


@pytest.mark.parametrize("frame, waited", [(1, 20), (2, 1)])
def test_hung_worker_trips_frame_timeout(egl, model, tmp_path, monkeypatch, frame, waited):
    # the first frame is start-up (a fresh install compiles the workers' kernels in it): it may take
    # the start-up timeout; every later frame the frame timeout
    monkeypatch.setenv(FAULT_ENV, f"worker=0,frame={frame},kind=hang")
    config = load_config(write_config(tmp_path, "frame_timeout_s = 1\nstartup_timeout_s = 20"))
    engine = Engine(config, model, size=SIZE).start()
    pids, segment = [w["pid"] for w in engine.worker_info], engine.memory.name
    with pytest.raises(
        WorkerError, match=rf"timed out after {waited} s waiting for 'done' of frame {frame} from worker 0 "
    ):
        for camera in cameras()[:frame]:
            engine.render(camera)
    assert engine._closed, "a failed frame stops the engine"
    assert_nothing_left(pids, segment)


def test_sigkill_is_detected_by_sentinel_not_timeout(egl, model, tmp_path, monkeypatch):
    # Worker 1 hangs in frame 1, so nothing but its death can end the wait before the 30 s timeout.
    monkeypatch.setenv(FAULT_ENV, "worker=1,frame=1,kind=hang")
    config = load_config(write_config(tmp_path, "frame_timeout_s = 30"))
    engine = Engine(config, model, size=SIZE).start()
    pids, segment = [w["pid"] for w in engine.worker_info], engine.memory.name
    killed_at, detected_at = [], []
    real_close = engine.close

    def close_when_detected():  # render() closes the engine as soon as the WorkerError is raised
        detected_at.append(time.monotonic())
        real_close()

    monkeypatch.setattr(engine, "close", close_when_detected)

    def kill_victim():
        killed_at.append(time.monotonic())
        os.kill(pids[1], signal.SIGKILL)

    timer = threading.Timer(0.5, kill_victim)
    timer.start()
    try:
        with pytest.raises(WorkerError, match=r"worker 1 .* died with exit code -9 \(SIGKILL\)"):
            engine.render(cameras()[0])
        latency = detected_at[0] - killed_at[0]
    finally:
        timer.cancel()
        engine.close()
    print(f"SIGKILL detection latency: {latency * 1000:.1f} ms")
    assert latency < DETECTION_BOUND_S
    assert_nothing_left(pids, segment)


@pytest.mark.parametrize("kind", ["kill", "raise"])
def test_death_during_startup_is_detected(kind, egl, model, tmp_path, monkeypatch):
    monkeypatch.setenv(FAULT_ENV, f"worker=0,kind={kind},phase=start")
    config = load_config(write_config(tmp_path, 'startup_timeout_s = 60\non_worker_failure = "restart"'))
    engine = Engine(config, model, size=SIZE)
    t0 = time.monotonic()
    with pytest.raises(WorkerError, match="worker 0 ") as err:
        engine.start()
    assert time.monotonic() - t0 < 30, "the sentinel, not the 60 s start-up timeout, ended the wait"
    assert ("failed to start" in str(err.value)) == (kind == "raise")
    assert engine.restarts == 0, "start-up failures are not restarted"
    assert engine._closed and not segment_exists(engine.memory.name)
    assert not mp.active_children()


def test_missing_egl_device_is_reported_once_with_the_driver_error(egl, model, tmp_path):
    config = load_config(write_config(tmp_path, "", 'mode = "db"\n[[compound.children]]\ndevice = 99\n'
                                                    '[[compound.children]]\ndevice = 99'))  # fmt: skip
    engine = Engine(config, model, size=SIZE)
    with pytest.raises(WorkerError) as err:
        engine.start()
    message = str(err.value)
    assert "EGL device 99" in message and "failed to start: ContextError" in message, message
    assert message.count("cannot create an EGL") == 1, message  # one worker's report, not every worker's
    # the driver's own words (glcontext: "requested device index 99, but found N devices")
    assert "99" in message.split("cannot create an EGL", 1)[1].split("(", 1)[1]
    assert "\n" not in message
    assert not segment_exists(engine.memory.name) and not mp.active_children()


# -- on_worker_failure = "restart" --------------------------------------------------------------------
def test_restart_replaces_every_kind_of_failure_and_frames_stay_right(egl, model, tmp_path, monkeypatch):
    # One engine, one failure per frame (an exception, SIGKILL, SIGSEGV, a hang) in both phases;
    # later faults name the generation of the replacement that holds the slot by then.
    # (exit under restart: see test_restart_gives_up_after_max_restarts)
    faults = [
        "worker=0,frame=2,kind=raise",
        "worker=1,frame=3,kind=kill,phase=composite",
        "worker=0,frame=4,kind=segv,generation=1",
        "worker=1,frame=5,kind=hang,phase=composite,generation=1",
    ]
    monkeypatch.setenv(FAULT_ENV, ";".join(faults))
    # The timeout leaves room for a replacement's first frame (shader compilation) on a loaded machine.
    config = load_config(write_config(tmp_path, 'on_worker_failure = "restart"\nmax_restarts = 4\n'
                                                'frame_timeout_s = 5\ncompositing = "direct-send"'))  # fmt: skip
    views = cameras()[:6]
    with Engine(config, model, size=SIZE) as engine:
        segment = engine.memory.name
        first_pids = [w["pid"] for w in engine.worker_info]
        images, per_frame = [], []
        for camera in views:
            images.append(engine.render(camera))
            per_frame.append(engine.last_timings.restarts)
        # No fault is left to fire: the same cameras again give the fault-free frames.
        again = [engine.render(camera) for camera in views]
        events = list(engine.restart_events)
        restarts = engine.restarts
        last_pids = [w["pid"] for w in engine.worker_info]
    assert restarts == 4 and per_frame == [0, 1, 1, 1, 1, 0]
    for k, (image, clean) in enumerate(zip(images, again)):
        assert np.array_equal(image, clean), f"frame {k + 1} differs from its fault-free render"
    assert not np.array_equal(images[1], images[2]), "the cameras differ, so a stale stripe would show"
    assert [(e["worker"], e["frame_id"], e["generation"]) for e in events] == [
        (0, 2, 1), (1, 3, 1), (0, 4, 2), (1, 5, 2)]  # fmt: skip
    assert [e["exitcode"] for e in events] == [1, -9, -11, None]
    assert "timed out after 5 s waiting for 'composited' of frame 5 from worker 1 " in events[-1]["failure"]
    assert all(e["pid"] not in first_pids for e in events)
    assert_nothing_left(first_pids + last_pids + [e["pid"] for e in events], segment)


def test_restart_gives_up_after_max_restarts(egl, model, tmp_path, monkeypatch):
    monkeypatch.setenv(FAULT_ENV, "worker=1,frame=1,kind=exit,generation=any")  # a worker that always crashes
    config = load_config(write_config(tmp_path, 'on_worker_failure = "restart"\nmax_restarts = 1'))
    engine = Engine(config, model, size=SIZE).start()
    segment = engine.memory.name
    with pytest.raises(WorkerError, match=r"not restarted: .*\(max_restarts = 1\)") as err:
        engine.render(cameras()[0])
    assert engine.restarts == 1 and err.value.worker == 1
    assert f"exit code {FAULT_EXIT_CODE}" in str(err.value)
    pids = [e["pid"] for e in engine.restart_events]
    assert len(pids) == 1
    assert_nothing_left(pids, segment)


def test_restart_replaces_a_worker_killed_between_frames(egl, model, tmp_path):
    config = load_config(write_config(tmp_path, 'on_worker_failure = "restart"\ncompositing = "serial"',
                                      'mode = "2d"\nworkers = 2'))  # fmt: skip
    views = cameras()
    with Engine(config, model, size=SIZE) as engine:
        segment = engine.memory.name
        engine.render(views[0])
        victim = engine.worker_info[0]["pid"]
        os.kill(victim, signal.SIGKILL)
        assert wait_until(lambda: not process_alive(victim), 5.0) is not None
        image = engine.render(views[1])
        assert engine.restarts == 1 and engine.worker_info[0]["pid"] != victim
        assert np.array_equal(image, engine.render(views[1]))
        pids = [w["pid"] for w in engine.worker_info]
    assert_nothing_left(pids + [victim], segment)


def test_bench_reports_restarts(egl, model, cache_dir, tmp_path, monkeypatch, capsys):
    from parrender.cli import main

    monkeypatch.setenv("PARRENDER_CACHE_DIR", str(cache_dir))
    monkeypatch.setenv(FAULT_ENV, "worker=0,frame=3,kind=segv")
    config = write_config(tmp_path, 'on_worker_failure = "restart"', 'mode = "db"\nworkers = 1')
    out_json = tmp_path / "run.json"
    rc = main(["bench", MODEL, "-c", str(config), "--frames", "4", "--warmup", "1", "--size", "64x48",
               "--json", str(out_json)])  # fmt: skip
    out = capsys.readouterr().out
    assert rc == 0
    assert "worker restarts 1" in out
    doc = json.loads(out_json.read_text())
    assert doc["complete"] is True and doc["restarts"] == 1
    assert doc["restart_events"][0]["worker"] == 0 and doc["restart_events"][0]["exitcode"] == -11
    assert [rec["restarts"] for rec in doc["frames"]] == [
        0,
        1,
        0,
        0,
    ]  # frame 3 of the engine: measured frame 1
    assert not mp.active_children()


def test_bench_keeps_the_frames_measured_before_a_worker_died(
    egl, model, cache_dir, tmp_path, monkeypatch, capsys
):
    from parrender.cli import main

    monkeypatch.setenv("PARRENDER_CACHE_DIR", str(cache_dir))
    monkeypatch.setenv(FAULT_ENV, "worker=1,frame=5,kind=segv")  # engine frame 5: measured frame 3
    out_json, out_csv = tmp_path / "run.json", tmp_path / "run.csv"
    rc = main(["bench", MODEL, "-c", "db-2", "--frames", "10", "--warmup", "1", "--size", "64x48",
               "--json", str(out_json), "--csv", str(out_csv)])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("parrender: error: worker 1 ") and "SIGSEGV" in lines[0], (
        err
    )
    doc = json.loads(out_json.read_text())
    assert doc["complete"] is False and doc["frames_measured"] == 3 and "worker 1" in doc["failure"]
    assert len(out_csv.read_text().splitlines()) == 1 + 3
    assert not mp.active_children()


# -- the master's side: SIGKILL and Ctrl-C ------------------------------------------------------------
def children_of(pid: int) -> list[int]:
    """Live processes whose parent is ``pid`` (from /proc; no psutil)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            fields = stat.rsplit(")", 1)[1].split()
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(entry.name))
    return out


def mapped_segment(pid: int) -> str | None:
    """The label of the parrender segment ``pid`` maps, if any: how a worker shows its engine's segment."""
    try:
        maps = Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return None
    match = re.search(r"/memfd:(parrender-[0-9a-f-]+) \(deleted\)$", maps, re.MULTILINE)
    return match.group(1) if match else None


def engine_workers(master: int, count: int) -> tuple[list[int], str]:
    """The pids of the ``count`` running workers of process ``master`` and the segment they share."""
    found: dict[int, str] = {}

    def ready() -> bool:
        for pid in children_of(master):
            segment = mapped_segment(pid)
            if segment is not None:
                found[pid] = segment
        return len(found) >= count

    assert wait_until(ready, 10.0, 0.05) is not None, f"the engine's workers are not running ({found})"
    segments = set(found.values())
    assert len(segments) == 1, segments
    return sorted(found), segments.pop()


MASTER_SCRIPT = """
import json, os, threading
from parrender.config import load_config
from parrender.mesh.model import load_model
from parrender.parallel.engine import Engine
from parrender.render.camera import spin_camera

model, config, size = load_model({model!r}), load_config({config!r}), {size!r}
# Engine A, started on the main thread (PR_SET_PDEATHSIG armed): worker 1 stalls in C holding the GIL.
os.environ["{env}"] = "worker=1,frame=2,kind=stall"
a = Engine(config, model, size=size).start()
# Engine B, started from a thread that then ends (no death signal, or that thread's end would kill
# its workers): worker 1 hangs in Python, so only its watchdog thread can notice the master's death.
os.environ["{env}"] = "worker=1,frame=2,kind=hang"
b = []
spawner = threading.Thread(target=lambda: b.append(Engine(config, model, size=size).start()))
spawner.start()
spawner.join()
b = b[0]
a.render(spin_camera(1))
b.render(spin_camera(1))  # B's workers outlived the thread that spawned them
print(json.dumps({{"pids": [w["pid"] for e in (a, b) for w in e.worker_info],
                  "segments": [a.memory.name, b.memory.name]}}), flush=True)
threading.Thread(target=a.render, args=(spin_camera(2),), daemon=True).start()
b.render(spin_camera(2))
"""


def test_killed_master_takes_its_workers_and_segment_along(egl, cache_dir, tmp_path):
    config = write_config(tmp_path, "frame_timeout_s = 600")
    script = MASTER_SCRIPT.format(model=MODEL, config=str(config), size=SIZE, env=FAULT_ENV)
    env = dict(os.environ, PARRENDER_CACHE_DIR=str(cache_dir))
    env.pop(FAULT_ENV, None)
    master = subprocess.Popen(
        [sys.executable, "-c", script],
        env=env,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    pids: list[int] = []
    try:
        line = master.stdout.readline()
        assert line, master.communicate(timeout=30)[1]
        started = json.loads(line)
        pids, segments = started["pids"], started["segments"]
        time.sleep(0.3)  # frame 2 reaches the workers: one stalls, one hangs, two wait in recv
        assert all(process_alive(pid) for pid in pids) and all(segment_exists(s) for s in segments)
        t0 = time.monotonic()
        master.kill()
        master.wait(10)
        workers_gone = wait_until(lambda: not any(process_alive(p) for p in pids), 10.0)
        survivors = [p for p in pids if process_alive(p)]
        segments_gone = wait_until(lambda: not any(segment_exists(s) for s in segments), 10.0)
        total = time.monotonic() - t0
    finally:
        if master.poll() is None:
            master.kill()
        for pid in pids:
            if process_alive(pid):
                os.kill(pid, signal.SIGKILL)  # the test failed: leave no hung worker (it holds our pipes)
        master.communicate(timeout=10)
    print(
        f"after SIGKILL of the master: workers gone in {workers_gone} s, segments gone within {total:.3f} s"
    )
    assert workers_gone is not None and workers_gone < DETECTION_BOUND_S, f"still running: {survivors}"
    assert segments_gone is not None and total < 2 * DETECTION_BOUND_S, total


MEASURED = re.compile(rb"frames +\[[# ]*\] [1-9][0-9]*/")  # the progress bar once a frame is measured


def interrupt_cli(
    args: list[str], workers: int, cache_dir, sig: int = signal.SIGINT
) -> tuple[subprocess.CompletedProcess, list[int], str]:
    """Run ``parrender ARGS``, send ``sig`` (Ctrl-C's SIGINT) to its process group once it has
    measured a frame; (result, worker pids, segment).

    Its stderr is a pseudo-terminal, so the progress bar shows when measuring has begun.
    """
    env = dict(os.environ, PARRENDER_CACHE_DIR=str(cache_dir))
    env.pop(FAULT_ENV, None)
    pty_master, pty_slave = pty.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "parrender.cli", *args],
        env=env,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=pty_slave,
        start_new_session=True,
    )
    os.close(pty_slave)
    err = bytearray()
    measuring = threading.Event()

    def drain() -> None:  # also keeps the child from blocking on a full terminal buffer
        while True:
            try:
                chunk = os.read(pty_master, 65536)
            except OSError:  # EIO: every holder of the terminal has exited
                break
            if not chunk:
                break
            err.extend(chunk)
            if MEASURED.search(err):
                measuring.set()

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    pids, segment = [], ""
    try:
        assert measuring.wait(60), f"no frame measured: {bytes(err)!r}"
        pids, segment = engine_workers(proc.pid, workers)
        os.killpg(proc.pid, sig)  # as a terminal's Ctrl-C or a scheduler's SIGTERM: to the whole group
        out, _ = proc.communicate(timeout=60)
        reader.join(10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=10)
        reader.join(10)
        os.close(pty_master)
    text = bytes(err).decode(errors="replace")
    return subprocess.CompletedProcess(proc.args, proc.returncode, out.decode(), text), pids, segment


def test_ctrl_c_during_bench_stops_workers_and_releases_memory(egl, cache_dir, tmp_path):
    out_json = tmp_path / "partial.json"
    result, pids, segment = interrupt_cli(
        ["bench", MODEL, "-c", "db-2", "--frames", "1000000", "--warmup", "1", "--size", "64x48",
         "--json", str(out_json)], 2, cache_dir)  # fmt: skip
    assert result.returncode == 130, result.stderr
    assert "interrupted" in result.stderr and "Traceback" not in result.stderr, result.stderr
    doc = json.loads(out_json.read_text())
    assert doc["complete"] is False and doc["frames_requested"] == 1000000
    assert 1 <= doc["frames_measured"] == len(doc["frames"]) < 1000000
    assert_nothing_left(pids, segment)


def test_sigterm_during_bench_stops_like_ctrl_c_and_exits_143(egl, cache_dir, tmp_path):
    out_json, out_csv = tmp_path / "partial.json", tmp_path / "partial.csv"
    result, pids, segment = interrupt_cli(
        ["bench", MODEL, "-c", "db-2", "--frames", "1000000", "--warmup", "1", "--size", "64x48",
         "--json", str(out_json), "--csv", str(out_csv)], 2, cache_dir, signal.SIGTERM)  # fmt: skip
    assert result.returncode == 143, result.stderr
    assert "terminated" in result.stderr and "Traceback" not in result.stderr, result.stderr
    doc = json.loads(out_json.read_text())
    assert doc["complete"] is False and 1 <= doc["frames_measured"] < 1000000
    assert len(out_csv.read_text().splitlines()) == doc["frames_measured"] + 1  # header + a row per frame
    assert_nothing_left(pids, segment)


def test_ctrl_c_during_compare_writes_an_incomplete_report(egl, cache_dir, tmp_path):
    out_dir = tmp_path / "report"
    result, pids, segment = interrupt_cli(
        ["compare", MODEL, "-c", "db-2", "--frames", "1000000", "--warmup", "1", "--size", "64x48",
         "--rounds", "1", "-o", str(out_dir)], 1, cache_dir)  # single, the baseline, runs first  # fmt: skip
    assert result.returncode == 130, result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    doc = json.loads((out_dir / "results.json").read_text())
    assert doc["complete"] is False
    runs = doc["models"][0]["runs"]
    assert runs and runs[-1]["interrupted"] is True and runs[-1]["complete"] is False
    assert runs[-1]["frames"], "the frames measured before Ctrl-C are kept"
    assert (out_dir / "index.html").exists() and (out_dir / "summary.md").exists()
    assert_nothing_left(pids, segment)


@pytest.mark.parametrize(
    "sig, code, word", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")]
)
def test_stop_signal_while_workers_start_is_quiet(egl, cache_dir, sig, code, word):
    # Ctrl-C (or SIGTERM) the moment the workers exist, while their interpreters still import numpy
    # and numba: they must leave the signal to the master (no traceback per worker, no worker
    # reported dead)
    env = dict(os.environ, PARRENDER_CACHE_DIR=str(cache_dir))
    env.pop(FAULT_ENV, None)
    for _ in range(2):
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "parrender.cli",
                "bench",
                MODEL,
                "-c",
                "db-2",
                "--frames",
                "1000000",
                "--size",
                "64x48",
            ],
            env=env,
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )

        def workers_started(proc=proc) -> bool:
            found = 0
            for pid in children_of(proc.pid):
                try:
                    cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
                except OSError:
                    continue
                found += b"spawn_main" in cmdline and b"resource_tracker" not in cmdline
            return found > 0

        try:
            assert wait_until(workers_started, 60.0, 0.002) is not None, "no worker started"
            os.killpg(proc.pid, sig)  # to the whole process group
            _, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.communicate(timeout=10)
        assert proc.returncode == code, err
        assert "Traceback" not in err and "KeyboardInterrupt" not in err and "error" not in err, err
        assert err.strip().splitlines()[-1] == f"parrender: {word}", err


def test_the_first_worker_of_a_process_starts_with_the_stop_signals_blocked():
    # multiprocessing's resource tracker is launched by the first spawn start of a process and then
    # unblocks SIGINT and SIGTERM in the launching thread: started inside the block, it left the
    # first worker's interpreter open to a Ctrl-C before worker_main could set the signals aside
    # ("Fatal Python error: init_sys_streams ... KeyboardInterrupt" in a bench's stderr)
    code = textwrap.dedent(
        """
        import multiprocessing, signal, time
        from parrender.parallel.transport.local import _stop_signals_blocked_in_children

        process = multiprocessing.get_context("spawn").Process(target=time.sleep, args=(60,), daemon=True)
        with _stop_signals_blocked_in_children():
            process.start()
        status = open(f"/proc/{process.pid}/status").read()
        process.kill()
        process.join()
        blocked = int(next(line for line in status.splitlines() if line.startswith("SigBlk:")).split()[1], 16)
        print(sorted(int(s) for s in (signal.SIGINT, signal.SIGTERM) if blocked >> (s - 1) & 1))
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split("\n")[0] == f"[{int(signal.SIGINT)}, {int(signal.SIGTERM)}]", proc.stdout


def test_a_group_kill_leaves_no_shared_memory(egl, cache_dir, model):
    # SIGKILL to the whole group (OOM killer, timeout -s KILL, a scheduler) kills master, workers and
    # multiprocessing's resource tracker at once: the anonymous segment goes with its last holder,
    # and nothing was ever put in /dev/shm
    before = set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()
    env = dict(os.environ, PARRENDER_CACHE_DIR=str(cache_dir))
    env.pop(FAULT_ENV, None)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "parrender.cli",
            "bench",
            MODEL,
            "-c",
            "db-2",
            "--frames",
            "1000000",
            "--size",
            "64x48",
        ],
        env=env,
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        pids, segment = engine_workers(proc.pid, 2)
        assert segment_exists(segment)
        during = set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()
        # only this run's processes count (other test sessions on the machine may create files there)
        ours = {str(proc.pid), *map(str, pids)}
        created = [n for n in during - before if n.startswith("parrender") and set(n.split("-")) & ours]
        assert not created, f"a named segment was created: {created}"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
    assert wait_until(lambda: not any(process_alive(p) for p in pids), 10.0) is not None
    assert wait_until(lambda: not segment_exists(segment), 10.0) is not None, "the segment outlived the group"


def test_killing_the_resource_tracker_is_harmless(egl, cache_dir):
    # the tracker is multiprocessing's, started with the first spawned worker; parrender's memory
    # does not depend on it, so its death changes nothing (no KeyError traceback at exit)
    env = dict(os.environ, PARRENDER_CACHE_DIR=str(cache_dir))
    env.pop(FAULT_ENV, None)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "parrender.cli",
            "bench",
            MODEL,
            "-c",
            "db-2",
            "--frames",
            "40",
            "--size",
            "64x48",
        ],
        env=env,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        _pids, _ = engine_workers(proc.pid, 2)
        trackers = []
        for pid in children_of(proc.pid):
            try:
                if b"resource_tracker" in Path(f"/proc/{pid}/cmdline").read_bytes():
                    trackers.append(pid)
            except OSError:
                pass
        assert trackers, "no resource tracker found to kill"
        for pid in trackers:
            os.kill(pid, signal.SIGKILL)
        _out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "KeyError" not in err and "resource_tracker" not in err, err


def test_named_segments_of_dead_masters_are_reclaimed(egl, model):
    # versions before anonymous segments named them in /dev/shm after their master; a start unlinks
    # those whose owner is dead, never a live owner's, another user's or a reused pid's
    from parrender.config import resolve_config
    from parrender.parallel.shm import SHM_DIR, process_start_time, reclaim_orphans

    if not SHM_DIR.is_dir():
        pytest.skip("no /dev/shm")
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    dead_pid = int(dead.stdout)
    orphan = SHM_DIR / f"parrender-{os.getuid()}-{dead_pid}-12345-00cc"
    live = SHM_DIR / f"parrender-{os.getuid()}-{os.getpid()}-{process_start_time(os.getpid())}-00aa"
    foreign = SHM_DIR / "parrender-not-ours"
    reused_pid = SHM_DIR / f"parrender-{os.getuid()}-{os.getpid()}-1-00bb"  # this pid, another start time
    for path in (orphan, live, foreign, reused_pid):
        path.write_bytes(b"x")
    try:
        with Engine(resolve_config("db-2"), model, size=SIZE) as engine:
            engine.render(cameras()[0])
        assert not orphan.exists() and not reused_pid.exists()
        assert live.exists() and foreign.exists()
        assert reclaim_orphans() == []
    finally:
        for path in (orphan, live, foreign, reused_pid):
            path.unlink(missing_ok=True)
