"""The docs site stays true: the knob reference is what knobs.py generates, the nav names real pages."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from parrender import knobs

ROOT = Path(__file__).resolve().parents[1]


def load_script(name: str):
    """A script under scripts/ as a module (scripts/ is not a package)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_knob_page_is_what_the_registry_generates():
    gen = load_script("gen_knob_docs")
    committed = (ROOT / "docs" / "knobs.md").read_text()
    assert committed == gen.render_page(), "docs/knobs.md is stale: run python scripts/gen_knob_docs.py"


def test_knob_page_names_every_knob_with_its_flag_and_default():
    gen = load_script("gen_knob_docs")
    page = gen.render_page()
    for knob in knobs.KNOBS:
        assert f"### {knob.name}\n" in page
        assert f"`[{knob.section}] {knob.name}`" in page
        assert knob.flag in page
        assert f"- default: {gen.literal(knob.default)}" in page


def test_knob_page_follows_a_changed_registry():
    gen = load_script("gen_knob_docs")
    extra = knobs.Count("test_only_samples", knobs.RENDER, 3, lo=1, hi=9, help="a knob for this test")
    page = gen.render_page((*knobs.KNOBS, extra))
    assert "### test_only_samples" in page and "a whole number from 1 to 9" in page
    assert page != gen.render_page()


def test_check_mode_reports_a_stale_page(tmp_path, monkeypatch):
    gen = load_script("gen_knob_docs")
    stale = tmp_path / "knobs.md"
    stale.write_text("# out of date\n")
    monkeypatch.setattr(gen, "PAGE", stale)
    monkeypatch.setattr(gen, "ROOT", tmp_path)
    assert gen.main(["--check"]) == 1
    assert gen.main([]) == 0
    assert gen.main(["--check"]) == 0


def test_nav_names_only_pages_that_exist():
    nav = (ROOT / "mkdocs.yml").read_text()
    pages = re.findall(r":\s*([\w/.-]+\.md)\s*$", nav, re.MULTILINE)
    assert pages, "mkdocs.yml has no nav"
    missing = [p for p in pages if not (ROOT / "docs" / p).is_file()]
    assert not missing, f"nav names missing pages: {missing}"


def test_readme_is_short_and_links_into_the_docs():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 250
    for target in re.findall(r"\]\((docs/[^)#]+)", readme):
        assert (ROOT / target).exists(), f"README links to a missing file: {target}"


def test_site_builds_strictly(tmp_path):
    pytest.importorskip("mkdocs", reason="the docs extra is not installed (pip install -e '.[docs]')")
    pytest.importorskip("material", reason="the docs extra is not installed (pip install -e '.[docs]')")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    done = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "site" / "knobs" / "index.html").is_file()


def test_cli_page_is_what_the_parser_generates():
    gen = load_script("gen_cli_docs")
    committed = (ROOT / "docs" / "cli.md").read_text()
    assert committed == gen.render_page(), "docs/cli.md is stale: run python scripts/gen_cli_docs.py"


def test_cli_page_names_every_command_and_option():
    from parrender.cli import build_parser

    gen = load_script("gen_cli_docs")
    parser = build_parser()
    page = gen.render_page(parser)
    for name, sub in gen.subcommands(parser).items():
        assert f"## {name}\n" in page
        for action in sub._actions:
            if action.dest == "help":
                continue
            # knob flags link to the knob reference under their positive spelling
            options = (
                [knobs.BY_NAME[action.dest].flag] if action.dest in knobs.BY_NAME else action.option_strings
            )
            for option in options:
                assert option in page, f"{name} {option} missing from docs/cli.md"


def test_cli_page_follows_a_new_option():
    from parrender.cli import build_parser

    gen = load_script("gen_cli_docs")
    parser = build_parser()
    before = gen.render_page(parser)
    gen.subcommands(parser)["info"].add_argument("--test-only-flag", help="a flag for this test")
    after = gen.render_page(parser)
    assert "--test-only-flag" in after and "--test-only-flag" not in before
