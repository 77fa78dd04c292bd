"""parrender as a package and a command line a newcomer meets: shipped data inside the package,
``python -m parrender``, one version, the top-level help, a model given after ``-c``, what
``--view``'s distance means, the path ``render`` wrote, one line on SIGTERM, the test models folder."""

from __future__ import annotations

import os
import pty
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import tomllib
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_MODELS_ENV

import parrender
from parrender.cli import build_parser, main

REPO = Path(__file__).resolve().parents[1]
PACKAGE_DIR = Path(parrender.__file__).resolve().parent
SMALL_MODEL = "synth:sphere:500"


def env_with(**changes) -> dict:
    return {**os.environ, **changes}


# -- package data ---------------------------------------------------------------------------------
def test_shipped_configs_and_paths_are_package_data():
    from parrender.config import resolve_config, shipped_camera_path, shipped_config_dir, shipped_paths_dir

    folder = shipped_config_dir()
    assert folder == Path(str(files("parrender").joinpath("configs")))
    assert folder.resolve().parent == PACKAGE_DIR  # inside the package, so a wheel carries it
    assert {"single", "db-2", "2d-2"} <= {p.stem for p in folder.glob("*.toml")}
    assert resolve_config("db-2").name == "db-2"
    assert shipped_camera_path("fly-past") == shipped_paths_dir() / "fly-past.path"
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    data = pyproject["tool"]["setuptools"]["package-data"]["parrender"]
    assert "configs/*.toml" in data and "configs/paths/*.path" in data


def test_an_unknown_shipped_path_lists_the_shipped_ones():
    from parrender.config import ConfigError, shipped_camera_path

    with pytest.raises(ConfigError, match=r"no-such: no such camera path file.*fly-past"):
        shipped_camera_path("no-such")


def test_camera_path_takes_a_shipped_name_or_a_file(tmp_path):
    from parrender.commands.cameras import camera_path_file
    from parrender.config import shipped_paths_dir

    assert camera_path_file("zoom-side") == shipped_paths_dir() / "zoom-side.path"
    own = tmp_path / "mine.path"
    assert camera_path_file(str(own)) == own  # a path stays a path, missing or not


def test_top_level_configs_is_a_link_to_the_package_folder():
    link = REPO / "configs"
    assert link.is_symlink() and os.readlink(link) == "parrender/configs"
    assert (link / "db-2.toml").read_bytes() == (PACKAGE_DIR / "configs" / "db-2.toml").read_bytes()
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout: how git stores the link cannot be checked")
    listed = subprocess.run(
        ["git", "ls-files", "-s", "configs"], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.split()
    assert listed and listed[0] == "120000", f"git stores configs as {listed}: not a symlink"


# -- the entry points and the version ---------------------------------------------------------------
def test_python_dash_m_parrender_runs_the_command_line(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "parrender", "--version"], cwd=tmp_path, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"parrender {parrender.__version__}"


def test_the_version_is_written_once():
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert "version" not in pyproject["project"] and "version" in pyproject["project"]["dynamic"]
    assert pyproject["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "parrender.__version__"}
    assert re.fullmatch(r"\d+\.\d+\.\d+", parrender.__version__)
    changelog = (REPO / "CHANGELOG.md").read_text()
    assert f"## {parrender.__version__}" in changelog, "the CHANGELOG has a section for this version"


def test_metadata_has_urls_classifiers_and_the_readme():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert project["readme"] == "README.md"
    assert {"Homepage", "Source", "Changelog"} <= set(project["urls"])
    assert "Programming Language :: Python :: 3.11" in project["classifiers"]
    assert any(c.startswith("Topic :: ") for c in project["classifiers"])


# -- help -------------------------------------------------------------------------------------------
def help_text(argv, capsys) -> str:
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 0
    return " ".join(capsys.readouterr().out.split())  # argparse wraps lines: compare words


def test_top_level_help_lists_every_command_with_its_summary_in_plain_text(capsys):
    from parrender.commands import COMMANDS

    text = help_text(["--help"], capsys)
    summaries = {
        action.dest: " ".join(action.help.split())
        for group in build_parser()._subparsers._group_actions
        for action in group._choices_actions
    }
    assert set(summaries) == {command.NAME for command in COMMANDS}
    for name, summary in summaries.items():
        assert f"{name} {summary}" in text, name
    assert "`" not in text, "reST markup in the help"
    from parrender.config import shipped_config_dir

    for config in shipped_config_dir().glob("*.toml"):
        assert re.search(rf"[ (]{re.escape(config.stem)}[,.]", text), f"{config.stem} not named"


def test_the_view_distance_is_defined_once_and_true(capsys):
    from parrender.commands.args import VIEW_DISTANCE
    from parrender.mesh.geometry import normalize
    from parrender.render.camera import Camera

    wording = " ".join(VIEW_DISTANCE.split())
    for command in ("render", "bench", "compare", "trade", "tune"):
        text = help_text([command, "--help"], capsys)
        assert wording in text, command
        assert "radii" not in text, command
    # what the words say: the model's longest side spans 2 about the origin, and the orbit camera
    # stands DISTANCE from that origin
    box = np.array([[0, 0, 0], [8, 0, 0], [0, 3, 0], [0, 0, 1], [8, 3, 1]], dtype=np.float64) + 5.0
    positions, _ = normalize(box)
    extent = positions.max(axis=0) - positions.min(axis=0)
    assert extent.max() == pytest.approx(2.0) and np.allclose(positions.max(axis=0), -positions.min(axis=0))
    camera = Camera.orbit(60.0, 20.0, 3.0)
    assert np.linalg.norm(camera.position) == pytest.approx(3.0)


# -- a model given after -c -------------------------------------------------------------------------
def parsed(argv):
    from parrender.commands.args import models_given_as_configs

    args = build_parser().parse_args(argv)
    models_given_as_configs(args)
    return args


def test_compare_takes_models_given_after_its_configs(tmp_path):
    ply = tmp_path / "my.ply"
    ply.write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    no_suffix = tmp_path / "scan"  # a PLY by its first line, whatever its name
    no_suffix.write_bytes(b"ply\r\nformat ascii 1.0\r\nend_header\r\n")
    args = parsed(["compare", "-c", "db-2", "2d-2", str(ply), str(no_suffix), SMALL_MODEL])
    assert args.config == ["db-2", "2d-2"]
    assert args.model == [str(ply), str(no_suffix), SMALL_MODEL]
    args = parsed(["compare", "first.ply", "-c", "db-2", "second.ply", "--frames", "3"])
    assert args.config == ["db-2"] and args.model == ["first.ply", "second.ply"] and args.frames == 3
    toml = tmp_path / "mine.toml"
    toml.write_text('name = "mine"\n')
    assert parsed(["compare", "-c", str(toml), "db-2"]).config == [str(toml), "db-2"]


def test_compare_with_models_only_after_c_says_where_they_go(capsys):
    assert main(["compare", "-c", "a.ply", "b.ply"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("parrender: error: -c: no config given, only models")
    assert "models first, then -c" in err[0]


@pytest.mark.parametrize("command", ["render", "bench", "trade"])
def test_a_model_where_the_one_config_goes_is_refused_saying_where_models_go(
    command, tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    ply = tmp_path / "bunny.ply"
    ply.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n" + b"x" * 2_000_000)
    assert main([command, "-c", str(ply)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    expected = f"parrender: error: {ply}: a model, not a config: give the model before -c "
    assert err == [expected + "(parrender COMMAND MODEL -c CONFIG)"]


def test_compare_runs_a_model_given_after_c(egl, tmp_path):
    out = tmp_path / "report"
    result = subprocess.run(
        [sys.executable, "-m", "parrender", "compare", "-c", "single", SMALL_MODEL, "--frames", "1",
         "--warmup", "0", "--size", "32x24", "-o", str(out)],
        cwd=tmp_path, env=env_with(PARRENDER_CACHE_DIR=str(tmp_path / "cache")),
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    import json

    doc = json.loads((out / "results.json").read_text())
    assert [entry["model"]["triangles"] for entry in doc["models"]] == [500]


# -- render's output line ---------------------------------------------------------------------------
def test_render_says_the_path_it_wrote_and_that_frame_png_is_the_default(egl, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("PARRENDER_CACHE_DIR", str(tmp_path / "cache"))
    assert main(["render", SMALL_MODEL, "--size", "32x24"]) == 0
    out = capsys.readouterr().out.strip()
    assert (tmp_path / "frame.png").is_file()
    assert out.startswith(f"wrote {tmp_path / 'frame.png'} (32x24, "), out
    assert "the default output: -o PATH writes elsewhere" in out
    assert main(["render", SMALL_MODEL, "--size", "32x24", "-o", "x.png"]) == 0
    out = capsys.readouterr().out.strip()
    assert (tmp_path / "x.png").is_file() and out.startswith("wrote x.png (32x24, ") and "default" not in out


# -- stopping ---------------------------------------------------------------------------------------
def test_a_stop_is_reported_once_naming_its_cause(capsys):
    from parrender import stopping

    stopping.reset()
    stopping.report_stopped()
    stopping.report_stopped()
    assert capsys.readouterr().err == "parrender: interrupted\n"
    stopping.reset()
    stopping.mark_terminated()
    stopping.report_stopped("report holds the finished runs")
    assert capsys.readouterr().err == "parrender: terminated (report holds the finished runs)\n"
    stopping.reset()


def sigterm_caught(pid: int) -> bool:
    """True once process ``pid`` has a SIGTERM handler (the command line installed its own)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    caught = int(re.search(r"^SigCgt:\s*([0-9a-f]+)", status, re.MULTILINE).group(1), 16)
    return bool(caught & (1 << (signal.SIGTERM - 1)))


MEASURING = re.compile(rb"frames +\[[# ]*\] [1-9][0-9]*/")  # the progress bar once a frame is measured


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc to see signal handlers")
def test_sigterm_during_a_run_prints_one_line(egl, tmp_path):
    # stderr on a terminal, so the progress bar shows when frames are being measured: the SIGTERM
    # then lands where the command reports the stop itself (the command line must not add a line)
    master, slave = pty.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "parrender", "bench", SMALL_MODEL, "-c", "single", "--frames", "1000000",
         "--warmup", "0", "--size", "32x24"],
        cwd=tmp_path, env=env_with(PARRENDER_CACHE_DIR=str(tmp_path / "cache")),
        stdout=subprocess.DEVNULL, stderr=slave, start_new_session=True,
    )  # fmt: skip
    os.close(slave)
    err = bytearray()
    measuring = threading.Event()

    def drain() -> None:
        while True:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO: the process and its workers have exited
                break
            if not chunk:
                break
            err.extend(chunk)
            if MEASURING.search(err):
                measuring.set()

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        assert measuring.wait(180), f"no frame measured: {bytes(err)!r}"
        assert sigterm_caught(proc.pid)
        time.sleep(0.5)
        os.kill(proc.pid, signal.SIGTERM)  # as `kill` or `timeout` send it: to the process
        assert proc.wait(60) == 143
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        reader.join(10)
        os.close(master)
    text = bytes(err).decode(errors="replace")
    assert text.count("parrender: terminated") == 1 and "interrupted" not in text, text
    assert "Traceback" not in text, text


# -- the models folder of the tests -----------------------------------------------------------------
def test_parrender_test_models_points_the_tests_at_a_models_folder(tmp_path):
    probe = (
        "import conftest, sys; print(conftest.models_dir()); "
        "import test_ply; print(test_ply.MODELS); print(len(test_ply.MODEL_FILES))"
    )
    (tmp_path / "bunny.ply").write_bytes(b"ply\n")
    for given, expected in ((str(tmp_path), tmp_path), ("", REPO.parent / "shared" / "models")):
        result = subprocess.run(
            [sys.executable, "-c", probe],
            cwd=REPO / "tests",
            env=env_with(**{TEST_MODELS_ENV: given}, PYTHONPATH=str(REPO / "tests")),
            capture_output=True,
            text=True,
        )
        assert result.returncode == 0, result.stderr
        conftest_dir, ply_dir, count = result.stdout.split()
        assert Path(conftest_dir) == Path(ply_dir) == expected
        if given:
            assert count == "1"
