"""``parrender trade``: the knob study's JSON, table and plot on a tiny model."""

from __future__ import annotations

import json
import multiprocessing as mp

import pytest

from parrender import knobs
from parrender.cli import main
from parrender.measure import trade
from parrender.measure.quality import image_error, pooled_error

MODEL = "synth:sphere:2000"
ARGS = ["--size", "64x48", "--frames", "2", "--warmup", "1"]


@pytest.fixture(autouse=True)
def cache_dir(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("PARRENDER_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "trade-cache"))


def test_trade_json_table_and_plot(egl, tmp_path, capsys):
    out_json, out_png = tmp_path / "t.json", tmp_path / "t.png"
    chosen = ["scale 0.5", "positions unorm16", "flat", "depth transfer unorm16"]
    argv = ["trade", MODEL, "-c", "2d-2", *ARGS, "--json", str(out_json), "--plot", str(out_png)]
    for name in chosen:
        argv += ["--setting", name]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "full precision" in text and "n/a" in text  # 2d-2 composites nothing by depth
    doc = json.loads(out_json.read_text())
    assert doc["schema"] == trade.SCHEMA and doc["complete"] is True
    names = [s["name"] for s in doc["settings"]]
    assert names == ["full precision", *chosen]
    by_name = {s["name"]: s for s in doc["settings"]}
    assert "not_applicable" in by_name["depth transfer unorm16"]
    full = by_name["full precision"]
    # the full-precision engine run equals the full-precision single-context reference (2D is exact)
    assert full["error"]["max_diff"] == 0 and full["error"]["psnr"] is None
    assert full["speedup"] == pytest.approx(1.0) and full["max_position_error"] == 0.0
    assert full["vertex_bytes"] > 0 and full["transfer_bytes_per_frame"] > 0
    half = by_name["scale 0.5"]
    assert (
        half["error"]["max_diff"] > 0 and half["transfer_bytes_per_frame"] < full["transfer_bytes_per_frame"]
    )
    quant = by_name["positions unorm16"]
    assert 0.0 < quant["max_position_error"] and quant["vertex_bytes"] < full["vertex_bytes"]
    assert by_name["flat"]["error"]["max_diff"] > 0
    assert out_png.stat().st_size > 1000
    assert not mp.active_children()


def test_unknown_setting_is_one_line_error(capsys):
    assert main(["trade", MODEL, "--setting", "warp speed"]) == 2
    err = capsys.readouterr().err
    assert "warp speed" in err and "Traceback" not in err


def test_pooled_error():
    import numpy as np

    a = np.zeros((2, 2, 4), np.uint8)
    b = a.copy()
    b[0, 0, 0] = 10
    e = image_error(b, a)
    assert e.max_diff == 10 and e.off_fraction == 0.25
    pooled = pooled_error([e, image_error(a, a)])
    assert pooled.max_diff == 10 and pooled.off_fraction == 0.125
    assert pooled.psnr == pytest.approx(10 * np.log10(255**2 / (100 / 12 / 2)))
    assert trade.error_json(pooled_error([image_error(a, a)]))["psnr"] is None
    assert trade.error_json(None) == {"max_diff": None, "psnr": None, "off_fraction": None}


def test_settings_come_from_the_knob_registry():
    names = [s.name for s in trade.SETTINGS]
    assert names[:2] == [trade.FULL, "defaults"]
    assert len(names) == len(set(names))
    # every cheaper value the registry lists is measured, changing that knob alone
    for knob in knobs.TRADED:
        for name, value in knob.trade:
            (s,) = [s for s in trade.SETTINGS if s.name == name]
            assert {**s.render, **s.engine} == {knob.name: value} and s.knob == knob.trade_label
    defaults = trade.SETTINGS[1]
    assert {**defaults.render, **defaults.engine} == {"draw_order": "front-to-back", "cull_closed": True}
    # a combination follows its label's last single-knob setting
    quant = [s.name for s in trade.SETTINGS if s.knob == "vertex quantization"]
    assert quant[-1] == "unorm16 + oct8" and names.index("unorm16 + oct8") == names.index(quant[-2]) + 1
    assert names[-1] == "all fast"
    with pytest.raises(ValueError, match="upscale_filter"):
        trade.make_setting("x", "y", {"upscale_filter": "nearest"})  # trade leaves that knob alone
    with pytest.raises(ValueError, match="must be a number"):
        trade.make_setting("x", "y", {"resolution_scale": 2.0})


def test_full_precision_unpins_the_config_and_sets_every_traded_knob():
    from parrender.config import parse_config
    from parrender.render.renderer import RenderSettings

    config = parse_config(
        {
            "render": {"shading": "flat", "readback": "pbo"},
            "engine": {"resolution_scale": 0.5, "upscale_filter": "nearest"},
            "compound": {"mode": "db", "workers": 2},
        },
        "t.toml",
    )
    render, full = trade.full_precision(RenderSettings(draw_mode="base_vertex"), config)
    for knob in knobs.TRADED:
        owner = render if knob.section == knobs.RENDER else full.engine
        assert getattr(owner, knob.name) == knob.full, knob.name
    assert render.draw_mode == "base_vertex" and full.engine.upscale_filter == "nearest"
    assert full.render.shading is None and full.render.readback is None


def test_knob_flags_are_refused(capsys):
    assert main(["trade", MODEL, "--shading", "flat"]) == 2
    assert "--shading" in capsys.readouterr().err


def test_compare_includes_the_trade_section(egl, tmp_path):
    out = tmp_path / "report"
    argv = [
        "compare",
        MODEL,
        "-c",
        "db-2",
        *ARGS,
        "--picture-frame",
        "1",
        "--rounds",
        "1",
        "-o",
        str(out),
        "--trade",
        "db-2",
        "--trade-frames",
        "1",
        "--trade-setting",
        "scale 0.5",
    ]
    assert main(argv) == 0
    doc = json.loads((out / "results.json").read_text())
    assert [s["name"] for s in doc["trade"]["settings"]] == ["full precision", "scale 0.5"]
    html = (out / "index.html").read_text()
    assert "Speed vs accuracy" in html and doc["trade"]["plot"] in html
    assert (out / doc["trade"]["plot"]).is_file()
    assert "Speed vs accuracy" in (out / "summary.md").read_text()
