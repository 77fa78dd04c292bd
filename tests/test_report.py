"""``parrender compare``: the report folder, its links, its JSON schema and HTML escaping."""

from __future__ import annotations

import json
import multiprocessing as mp
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from parrender.cli import main
from parrender.measure import compare
from parrender.measure.html import esc
from parrender.measure.images import slug

MODEL = "synth:sphere:2000"
SIZE = ["--size", "64x48", "--frames", "3", "--warmup", "1", "--picture-frame", "5", "--rounds", "1"]
HOSTILE_COMMENT = '<script>alert("x")</script>'


@pytest.fixture(autouse=True)
def cache_dir(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("PARRENDER_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "report-cache"))


class Links(HTMLParser):
    """Collects every src/href attribute and every tag name."""

    def __init__(self):
        super().__init__()
        self.links: list[str] = []
        self.tags: set[str] = set()

    def handle_starttag(self, tag, attrs):
        self.tags.add(tag)
        self.links += [value for name, value in attrs if name in ("src", "href") and value]


def check_links(out: Path) -> Links:
    parser = Links()
    parser.feed((out / "index.html").read_text(encoding="utf-8"))
    assert parser.links
    for link in parser.links:
        assert "://" not in link and not link.startswith(("/", "//", "data:")), link
        assert (out / link).is_file(), f"index.html links to a missing file: {link}"
    assert "script" not in parser.tags, "the report has no scripts"
    return parser


@pytest.fixture(scope="module")
def compared(egl, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    mp_env = pytest.MonkeyPatch()
    mp_env.setenv("PARRENDER_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "report-cache"))
    try:
        rc = main(["compare", MODEL, "-c", "db-2", "2d-2", *SIZE, "-o", str(out)])
    finally:
        mp_env.undo()
    return rc, out


def test_compare_writes_a_linked_report(compared):
    rc, out = compared
    assert rc == 0
    for name in ("index.html", "results.json", "summary.md"):
        assert (out / name).is_file()
    links = check_links(out)
    assert any(link.endswith("-fps.png") for link in links.links)
    assert any(link.endswith("-stages.png") for link in links.links)
    assert any(link.endswith("-scaling.png") for link in links.links), "1 and 2 workers: a scaling plot"
    for kind in ("frame", "demo", "diff"):
        assert sum(link.endswith(f"-{kind}.png") for link in links.links) >= 3  # <a href> and <img src>
    assert not mp.active_children()


def test_results_json_schema(compared):
    _, out = compared
    doc = json.loads((out / "results.json").read_text())
    assert doc["schema"] == compare.SCHEMA and doc["schema_version"] == compare.SCHEMA_VERSION
    assert doc["complete"] is True and doc["baseline_added"] is True
    assert doc["size"] == [64, 48] and doc["frames"] == 3
    assert isinstance(doc["machine"]["cpu_model"], str) and doc["machine"]["gl"]["renderer"]
    (entry,) = doc["models"]
    assert entry["model"]["name"] == "sphere-2k" and entry["model"]["triangles"] == 2000
    assert [r["config"]["name"] for r in entry["runs"]] == ["single", "db-2", "2d-2"]
    for run in entry["runs"]:
        assert run["complete"] is True and len(run["frames"]) == 3
        assert run["fps_median"] > 0 and run["frame_p95_ms"] > 0
        assert 0.0 <= run["overhead"] <= 1.0 and run["speedup"] > 0
        err = run["image_error"]
        assert set(err) >= {"max_diff", "psnr", "bad_fraction", "passes_icet_rule"}
        assert err["passes_icet_rule"], err  # each decomposition matches the single-context reference
        assert set(run["images"]) == {"frame", "demo", "diff"}
        assert all((out / p).is_file() for p in run["images"].values())
    assert entry["runs"][0]["speedup"] == pytest.approx(1.0)
    assert entry["runs"][1]["config"]["mode"] == "db" and entry["runs"][1]["config"]["workers"] == 2
    assert set(entry["plots"]) == {"fps", "stages", "delivery", "scaling"}


def test_demo_picture_shows_the_decomposition(compared):
    from PIL import Image

    _, out = compared
    doc = json.loads((out / "results.json").read_text())
    run = next(r for r in doc["models"][0]["runs"] if r["config"]["name"] == "2d-2")
    demo = np.asarray(Image.open(out / run["images"]["demo"]))
    frame = np.asarray(Image.open(out / run["images"]["frame"]))
    assert demo.shape == frame.shape == (48, 64, 3)
    assert not np.array_equal(demo, frame), "the demo picture is tinted per worker"
    left, right = demo[:, :32].reshape(-1, 3), demo[:, 32:].reshape(-1, 3)
    lit_l, lit_r = left[left.sum(1) > 60], right[right.sum(1) > 60]
    assert lit_l.size and lit_r.size
    assert np.abs(np.median(lit_l, 0) - np.median(lit_r, 0)).max() > 40, "two tiles, two colours"


def test_hostile_model_name_and_comment_are_escaped(egl, tmp_path):
    from parrender.mesh.ply import write_ply
    from parrender.mesh.synth import sphere

    ply = tmp_path / 'evil<b>&"x.ply'
    write_ply(ply, sphere(500), comments=[HOSTILE_COMMENT])
    out = tmp_path / "report"
    rc = main(["compare", str(ply), "-c", "single", *SIZE, "-o", str(out)])
    assert rc == 0
    text = (out / "index.html").read_text(encoding="utf-8")
    assert "<script" not in text and "<b>" not in text
    assert "&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt;" in text
    assert "evil&lt;b&gt;&amp;&quot;x" in text
    md = (out / "summary.md").read_text()
    assert "<b>" not in md and "evil&lt;b&gt;" in md
    doc = json.loads((out / "results.json").read_text())
    assert doc["models"][0]["model"]["name"] == 'evil<b>&"x'  # JSON keeps the raw text
    assert doc["baseline_added"] is False
    check_links(out)


def test_escape_and_slug_helpers():
    assert esc('<a href="x">') == "&lt;a href=&quot;x&quot;&gt;"
    assert slug('evil<b>&"x/../y') == "evil_b_x_.._y"
    assert slug("") == "x"
