"""Cluster runs under ``mpiexec`` (IceT's test matrix, faults, Ctrl-C, bad configs).

Slow by nature (every launch starts MPI, a GL context per rank and, for engine parts, workers), so
each launch covers a lot: one launch per rank count runs every config of that count with every
strategy and both depth transfers (``tests/cluster_driver.py``). Oversubscribed on this machine:
correctness only, no timings. Under MPICH (hydra) or Open MPI (prterun): ``mpi_launcher`` says which
and what each launcher needs and reports. Skipped with the reason where mpi4py or mpiexec is missing.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mpi_launcher import (
    is_open_mpi,
    launcher_env,
    mpi_leftovers,
    mpi_segments,
    program_lines,
    reports_killed_rank,
)
from procs import process_alive

pytest.importorskip("mpi4py", reason="mpi4py is not installed (pip install 'parrender[mpi]')")

BIN = Path(sys.executable).parent
MPIEXEC = shutil.which("mpiexec", path=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
pytestmark = pytest.mark.skipif(
    MPIEXEC is None, reason="no mpiexec (pip install 'parrender[mpi]' ships mpich's)"
)

REPO = Path(__file__).resolve().parents[1]
CTRL_C_WRITES_RESULTS = MPIEXEC is not None and not is_open_mpi()
"""Whether rank 0 gets to write its partial results after Ctrl-C on mpiexec (hydra: yes; Open MPI: racy)."""
CONFIGS = REPO / "configs"
DRIVER = Path(__file__).resolve().parent / "cluster_driver.py"
MODEL = "synth:asteroid:20000"
SIZE = (160, 96)
FRAMES = 2
DEPTHS = ("float32", "unorm16")


def strategies() -> tuple[str, ...]:
    """Every strategy icet's registry ships."""
    from parrender.cluster.compositing.registry import STRATEGIES

    return tuple(STRATEGIES)


def env() -> dict:
    """The ranks' environment: this interpreter's folder first (mpiexec finds hydra_pmi_proxy there),
    and this checkout's package ahead of any installed one."""
    out = dict(os.environ)
    out["PATH"] = f"{BIN}{os.pathsep}{out.get('PATH', '')}"
    out["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), out.get("PYTHONPATH")) if p)
    out.pop("PARRENDER_DEBUG", None)
    return launcher_env(out)


def mpiexec(
    n: int, *args: str, timeout: float = 240, extra_env: dict | None = None, flags: tuple[str, ...] = ()
) -> subprocess.CompletedProcess:
    """``mpiexec [flags] -n n python ARGS`` from the repository root; stdout and stderr captured."""
    return subprocess.run(
        [MPIEXEC, *flags, "-n", str(n), sys.executable, *args],
        cwd=REPO,
        env={**env(), **(extra_env or {})},
        capture_output=True,
        text=True,
        timeout=timeout,
    )


# -- configs of every shape for any rank count ---------------------------------------------------
def db_config(n: int) -> str:
    """DB over n ranks; with 3 ranks the middle one runs a local engine of 2 workers on its range."""
    children = ", ".join(
        "{ node = 1, mode = 'db', workers = 2 }" if n == 3 and r == 1 else f"{{ node = {r} }}"
        for r in range(n)
    )
    return f"name = 'gen-db-{n}'\n[cluster]\n[compound]\nmode = 'db'\nchildren = [{children}]\n"


def twod_config(n: int) -> str:
    """n screen tiles on n ranks."""
    children = ", ".join(f"{{ node = {r} }}" for r in range(n))
    return f"name = 'gen-2d-{n}'\n[compound]\nmode = '2d'\nchildren = [{children}]\n"


def twod_db_config(n: int) -> str:
    """Two tiles, each DB: over ranks split between the tiles, or (a tile with one rank) that rank's
    local engine of 2 workers."""
    halves = [list(range((n + 1) // 2)), list(range((n + 1) // 2, n))]
    text = f"name = 'gen-2d-db-{n}'\n[compound]\nmode = '2d'\n"
    for ranks in halves:
        text += "[[compound.children]]\nmode = 'db'\n"
        if len(ranks) == 1:
            text += f"node = {ranks[0]}\nworkers = 2\n"
        else:
            text += "children = [" + ", ".join(f"{{ node = {r} }}" for r in ranks) + "]\n"
    return text


def db_interlace_config(n: int) -> str:
    """:func:`db_config` with ``[cluster] interlace = true`` (IceT's image interlacing, from the config)."""
    return db_config(n).replace(
        f"name = 'gen-db-{n}'\n[cluster]\n", f"name = 'gen-db-interlace-{n}'\n[cluster]\ninterlace = true\n"
    )


LAUNCHES = {
    2: ["gen:db", "gen:2d", "gen:2d-db", "cluster-db-2x2"],
    3: ["gen:db", "gen:2d", "gen:2d-db", "gen:db-interlace"],
    4: ["cluster-db-4", "cluster-2d-4", "cluster-2d-db-4"],
    5: ["gen:db", "gen:2d", "gen:2d-db", "cluster-db-4"],  # rank 4 of cluster-db-4 has no part
}
GENERATORS = {
    "db": db_config,
    "2d": twod_config,
    "2d-db": twod_db_config,
    "db-interlace": db_interlace_config,
}


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    """One kd-tree cache for every launch (rank 0 builds it in the first one)."""
    return tmp_path_factory.mktemp("cluster-cache")


@pytest.mark.parametrize("ranks", sorted(LAUNCHES))
def test_every_config_strategy_and_depth_equals_the_single_context_reference(ranks, tmp_path, cache_dir, ctx):
    from parrender.config import load_config
    from parrender.decomp.compound import compile_plan
    from parrender.measure.quality import image_error
    from parrender.mesh.model import load_model
    from parrender.parallel.engine import render_reference
    from parrender.render.renderer import RenderSettings

    paths = []
    for entry in LAUNCHES[ranks]:
        if entry.startswith("gen:"):
            path = tmp_path / f"{entry[4:]}-{ranks}.toml"
            path.write_text(GENERATORS[entry[4:]](ranks))
        else:
            path = CONFIGS / f"{entry}.toml"
        paths.append(path)
    out = tmp_path / "frames"
    out.mkdir()
    names = strategies()
    result = mpiexec(
        ranks,
        str(DRIVER),
        str(out),
        MODEL,
        str(cache_dir),
        f"{SIZE[0]}x{SIZE[1]}",
        str(FRAMES),
        ",".join(names),
        ",".join(DEPTHS),
        *map(str, paths),
    )
    assert result.returncode == 0, result.stderr[-3000:]
    cameras = pickle.loads((out / "cameras.pkl").read_bytes())
    model = load_model(MODEL, cache_dir=cache_dir)
    failures, checked = [], 0
    for path in paths:
        config = load_config(path)
        plan = compile_plan(config, SIZE)
        settings = config.render.apply(RenderSettings())
        for index, camera in enumerate(cameras):
            reference = render_reference(plan, model.tree, camera, settings, config.eye_base, ctx=ctx)
            for depth in DEPTHS:
                for name in names:
                    frame = np.load(out / f"{config.name}-{depth}-{name}-{index}.npy")
                    image = frame.view(np.uint8).reshape(SIZE[1], SIZE[0], 4)
                    error = image_error(image, reference)
                    checked += 1
                    if not error.passes_icet_rule:
                        failures.append(
                            f"{config.name} {depth} {name} frame {index}: max diff {error.max_diff}, "
                            f"{error.off_fraction:.2%} off"
                        )
    assert checked == len(paths) * len(cameras) * len(DEPTHS) * len(names)
    assert not failures, "; ".join(failures)


# -- faults ------------------------------------------------------------------------------------
def marked_processes(mark: str) -> list[int]:
    """Live processes whose environment holds ``PARRENDER_TEST_MARK=mark`` (ranks, their workers, mpiexec)."""
    needle = f"PARRENDER_TEST_MARK={mark}".encode()
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/environ", "rb") as f:
                if needle in f.read().split(b"\0") and process_alive(int(entry)):
                    found.append(int(entry))
        except OSError:
            continue
    return found


def assert_nothing_left(mark: str, grace_s: float = 10.0, segments_before: set[str] | None = None) -> None:
    """Every process of the run is gone within ``grace_s`` (no rank, no worker), and with
    ``segments_before`` (``mpi_leftovers()`` before the run) no MPI segment in /dev/shm or Open MPI
    session folder is left that was not there before the run."""
    deadline = time.monotonic() + grace_s
    while marked_processes(mark) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not marked_processes(mark), f"left behind: {marked_processes(mark)}"
    if segments_before is not None:
        deadline = time.monotonic() + grace_s  # the launcher removes its session folder as it exits
        while mpi_leftovers() - segments_before and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not mpi_leftovers() - segments_before, (
            f"left behind: {sorted(mpi_leftovers() - segments_before)}"
        )


def cluster_config(tmp_path, timeout_s: float, body: str = "") -> Path:
    """DB over 2 ranks, each a local engine of 2 workers (so workers and shared memory exist on every rank)."""
    path = tmp_path / "faulty.toml"
    path.write_text(
        f"name = 'faulty'\n[cluster]\nframe_timeout_s = {timeout_s}\n[engine]\nframe_timeout_s = {timeout_s}\n"
        "[compound]\nmode = 'db'\nchildren = [{ node = 0, mode = 'db', workers = 2 }, "
        "{ node = 1, mode = 'db', workers = 2 }]\n" + body
    )
    return path


def bench_args(config: Path, frames: int = 6, *extra: str) -> list[str]:
    return [
        "-m",
        "parrender.cli",
        "bench",
        MODEL,
        "-c",
        str(config),
        "--size",
        "128x96",
        "--frames",
        str(frames),
        "--warmup",
        "1",
        *extra,
    ]


SIGNALS = {"kill": int(signal.SIGKILL), "segv": int(signal.SIGSEGV)}


@pytest.mark.parametrize(
    "kind, flags, names",
    [
        ("hang", (), "rank 1 sent no status for frame 3 within 4 s"),
        ("raise", (), "rank 1: frame 3: injected fault"),
        ("kill", (), None),  # hydra ends the others at once and names a pid; rank 0's watcher names the rank
        ("segv", (), None),
    ],
)
def test_a_rank_that_dies_or_hangs_ends_every_rank_in_bounded_time_naming_it(
    kind, flags, names, tmp_path, cache_dir
):
    mark = f"{os.getpid()}-{kind}-{len(flags)}"
    config = cluster_config(tmp_path, 4.0)
    segments = mpi_leftovers()
    t0 = time.monotonic()
    result = mpiexec(
        2,
        *bench_args(config),
        timeout=120,
        flags=flags,
        extra_env={
            "PARRENDER_RANK_FAULT": "rank=1,frame=3,kind=" + kind,
            "PARRENDER_TEST_MARK": mark,
            "PARRENDER_CACHE_DIR": str(cache_dir),
        },
    )
    elapsed = time.monotonic() - t0
    assert result.returncode != 0
    output = result.stdout + result.stderr
    if names is not None:
        assert names in result.stderr, output[-2000:]
        assert "ended without a word" not in result.stderr, (
            result.stderr
        )  # it said why: the watcher stays quiet
    else:  # the launcher ends every rank at once (hydra's report gives a pid); rank 0's watcher names the rank
        assert reports_killed_rank(output, 1, SIGNALS[kind]), output[-2000:]
        pids = [
            re.findall(r"rank (\d+) = pid (\d+)", line)
            for line in result.stderr.splitlines()
            if line.startswith("parrender: cluster: rank 0 = pid ")
        ]
        assert len(pids) == 1 and len(pids[0]) == 2, result.stderr
        named = [line for line in result.stderr.splitlines() if "ended without a word" in line]
        assert named == [
            (
                f"parrender: cluster: rank 1 (pid {dict(pids[0])['1']} on {socket.gethostname()}) "
                "ended without a word (killed by a signal?); stopping every rank"
            )
        ], result.stderr
    assert elapsed < 60, f"took {elapsed:.1f} s"
    assert "Traceback" not in result.stderr, result.stderr[-2000:]
    assert_nothing_left(mark, segments_before=segments)  # MPI_Abort and SIGKILL leave no named segment


def test_ctrl_c_on_mpiexec_ends_every_rank_and_worker(tmp_path, cache_dir):
    mark = f"{os.getpid()}-sigint"
    config = cluster_config(tmp_path, 30.0)
    log = tmp_path / "stderr.txt"
    written = tmp_path / "run.json"
    segments = mpi_leftovers()
    with open(log, "w") as err:
        proc = subprocess.Popen(
            [MPIEXEC, "-n", "2", sys.executable, *bench_args(config, 100000, "--json", str(written))],
            cwd=REPO,
            env={**env(), "PARRENDER_TEST_MARK": mark, "PARRENDER_CACHE_DIR": str(cache_dir)},
            stdout=subprocess.DEVNULL,
            stderr=err,
            text=True,
            start_new_session=True,
        )
    try:
        # frames run once rank 0 has heard from every rank (its start-up line)
        deadline = time.monotonic() + 90
        while (
            "parrender: cluster: " not in log.read_text()
            and time.monotonic() < deadline
            and proc.poll() is None
        ):
            time.sleep(0.2)
        assert proc.poll() is None, log.read_text()[-2000:]
        time.sleep(6.0)  # past the warm-up frame (the first composite loads the sparse kernels)
        assert len(marked_processes(mark)) >= 6  # mpiexec, its proxy, 2 ranks, 4 workers at least
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    stderr = log.read_text()
    assert proc.returncode != 0
    assert "Traceback" not in stderr, stderr[-3000:]
    assert_nothing_left(mark, segments_before=segments)
    # rank 0 wrote what it measured before it ended the others. Open MPI's mpiexec turns Ctrl-C into
    # SIGTERM to every rank (each in its own process group) and SIGKILL about 0.25 s later, which
    # often comes before the file (CTRL_C_WRITES_RESULTS): there it is checked when written
    if CTRL_C_WRITES_RESULTS or written.exists():
        doc = json.loads(written.read_text())
        assert doc["complete"] is False and doc["interrupted"] is True and doc["frames_measured"] >= 1
        assert len(doc["frames"][0]["ranks"]) == 2


# -- bad configs: one line on rank 0, exit 2 -------------------------------------------------------
@pytest.mark.parametrize(
    "compound, ranks, message",
    [
        (
            "children = [{ node = 0 }, { node = 'one' }]",
            2,
            "compound.children[1].node: must be an integer, got 'one'",
        ),
        (
            "children = [{ node = 0 }, { node = 7 }]",
            4,
            "compound.children[1].node: rank 7 does not exist: 4 ranks (0-3)",
        ),
        (
            "children = [{ node = 0 }, { node = 1 }, { node = 2 }]",
            2,
            "compound.children[2].node: rank 2 does not exist: 2 ranks (0-1) started, and the config names 3 ranks",
        ),
        (
            "children = [{ node = 0 }, { node = 1 }]\n[cluster]\ninterlace = 'yes'",
            2,
            "bad.toml: cluster.interlace: must be true or false, got 'yes'",
        ),
    ],
)
def test_bad_cluster_configs_are_one_line_on_rank_0_only(compound, ranks, message, tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(f"name = 'bad'\n[compound]\nmode = 'db'\n{compound}\n")
    result = mpiexec(ranks, *bench_args(path), timeout=120)
    assert result.returncode == 2, result.stderr
    lines = [line for line in program_lines(result.stderr) if line.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("parrender: error: ") and message in lines[0], lines[0]


def test_a_plain_config_under_mpiexec_is_refused_once(tmp_path):
    result = mpiexec(2, *bench_args(CONFIGS / "db-2.toml"), timeout=120)
    assert result.returncode == 2
    lines = [line for line in program_lines(result.stderr) if line.strip()]
    assert len(lines) == 1 and "places no part on a node" in lines[0], result.stderr


def test_a_cluster_config_without_mpiexec_leaves_no_shared_memory():
    """A singleton (one rank, no launcher) refuses a 4-rank config; Open MPI's would leave its 16 MiB
    segment in /dev/shm even on this clean exit (no launcher cleans up), unless the rank unlinked it
    (``comm.forget_mpi_shared_memory_names``). Open MPI's empty session folder
    (``ompi.HOST.UID/jf.0/JOB``) stays: no memory, and not checked."""
    before = mpi_segments()
    out = {k: v for k, v in env().items() if not k.startswith(("PMI_", "OMPI_COMM_", "PMIX_", "SLURM_"))}
    result = subprocess.run(
        [sys.executable, *bench_args(CONFIGS / "cluster-db-4.toml", 1)],
        cwd=REPO,
        env=out,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2 and "1 rank (0) started" in result.stderr, result.stderr
    assert not mpi_segments() - before, f"left in /dev/shm: {sorted(mpi_segments() - before)}"


# -- rounds, baselines and JUnit across ranks ------------------------------------------------------
def test_bench_rounds_baseline_and_junit_across_ranks(tmp_path, cache_dir):
    """``--rounds 2`` gives two rounds and an interval over them; the JSON is a baseline for a later
    cluster run, which passes unchanged and fails (exit 1 from mpiexec) with a planted slowdown far
    beyond the threshold (a twentyfold frame time against a 400% threshold, so that neither outcome
    hangs on the machine's load); a baseline of another size, or given to a run on one machine, is
    one line and exit 2. One test, few launches: each starts MPI and a context on every rank."""
    import xml.etree.ElementTree as ET

    from parrender.measure.benchmark import PLANTED_SLOWDOWN_ENV

    args = [
        "-m", "parrender.cli", "bench", MODEL, "-c", str(CONFIGS / "cluster-db-2.toml"),
        "--frames", "3", "--warmup", "1", "--rounds", "2", "--max-slowdown", "400%",
    ]  # fmt: skip
    tiny = ["--size", "64x48"]
    base, again, passed, failed = (tmp_path / n for n in ("base.json", "again.json", "ok.xml", "slow.xml"))
    cache = {"PARRENDER_CACHE_DIR": str(cache_dir)}

    first = mpiexec(2, *args, *tiny, "--json", str(base), extra_env=cache)
    assert first.returncode == 0, first.stderr[-3000:]
    doc = json.loads(base.read_text())
    assert doc["schema"] == "parrender-cluster-bench" and doc["rounds_requested"] == 2
    assert [len(r["frames_ms"]) for r in doc["rounds"]] == [3, 3]
    assert [f["round"] for f in doc["frames"]] == [0, 0, 0, 1, 1, 1]
    interval = doc["statistics"]["fps"]["interval"]
    assert interval["over"] == "rounds" and interval["n"] == 2
    assert doc["noise"]["load_before"] is not None and "busy" in doc["noise"]
    assert first.stdout.startswith("verdict: cluster-db-2 renders at "), first.stdout[:500]
    announced = [
        line for line in first.stderr.splitlines() if line.startswith("parrender: cluster: rank 0 = pid")
    ]
    assert len(announced) == 1, first.stderr  # the ranks stay the same processes from round to round

    same = mpiexec(
        2, *args, *tiny, "--baseline", str(base), "--junit", str(passed), "--json", str(again), extra_env=cache
    )  # fmt: skip
    assert same.returncode == 0, same.stderr[-3000:]
    check = json.loads(again.read_text())["baseline"]
    assert check["regressed"] is False and check["change"]["interval"]["over"] == "rounds"
    case = ET.parse(passed).getroot().find("testsuite/testcase")
    assert case.get("name") == "cluster-db-2 vs base.json" and case.find("failure") is None

    slow = mpiexec(
        2, *args, *tiny, "--baseline", str(base), "--junit", str(failed),
        extra_env={**cache, PLANTED_SLOWDOWN_ENV: "19"},
    )  # fmt: skip
    assert slow.returncode == 1, slow.stderr[-3000:]
    assert "parrender: regression: against " in slow.stderr
    suite = ET.parse(failed).getroot().find("testsuite")
    assert suite.get("failures") == "1" and "regression" in suite.find("testcase/failure").get("message")

    other = mpiexec(2, *args, "--size", "32x24", "--baseline", str(base), extra_env=cache)
    assert other.returncode == 2, other.stderr
    lines = [line for line in program_lines(other.stderr) if line.strip()]
    assert len(lines) == 1 and "not a baseline of this run: size differs: 32x24" in lines[0], other.stderr

    alone = {k: v for k, v in env().items() if not k.startswith(("PMI_", "OMPI_COMM_", "PMIX_", "SLURM_"))}
    single = subprocess.run(
        [sys.executable, "-m", "parrender.cli", "bench", MODEL, *tiny, "--frames", "3", "--baseline", str(base)],
        cwd=REPO, env={**alone, **cache}, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    lines = [line for line in single.stderr.splitlines() if line.strip()]
    assert single.returncode == 2 and len(lines) == 1, single.stderr
    assert "where it ran differs: one machine in this run, 2 MPI ranks in the baseline" in lines[0]
