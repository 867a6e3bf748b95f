"""busmap report: run.json with every stage's figures and a self-contained report.html."""
from __future__ import annotations

import json
import re
from html.parser import HTMLParser
from pathlib import Path

import pytest

from acquisition.errors import InputError
from acquisition.settings import Settings

from test_maps import ROOT, _doc, make_run_folder


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    from identification.maps import build_maps
    from identification.report import build_report

    settings = Settings.load(ROOT / "pipeline.toml")
    out = make_run_folder(tmp_path_factory.mktemp("report") / "run")
    # a stage that could not identify something, and one that never ran
    (out / "points").mkdir()
    (out / "points" / "points.json").write_text(json.dumps(_doc(
        "points", {"steady_samples": 1234}, "partial",
        [{"what": "fuel-rate bins", "why": "no LFE frames (PGN 65266)"}])))
    (out / "run_log.json").write_text(json.dumps({
        "recording": "some.mcap", "dem": "tiles/", "config": "pipeline.toml",
        "stages": [{"stage": "points", "status": "partial", "elapsed_s": 0.5},
                   {"stage": "outliers", "status": "error",
                    "error": "clean.parquet: not a readable parquet table"}]}))
    build_maps(out, settings)
    run = build_report(out, settings)
    return out, run


class _Refs(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.refs: list[str] = []
        self.images = 0

    def handle_starttag(self, tag, attrs):
        for name, value in attrs:
            if name in ("src", "href") and value is not None:
                self.refs.append(value)
        self.images += tag == "img"


def test_run_json_has_every_stage_and_the_common_keys(report):
    out, run = report
    on_disk = json.loads((out / "run.json").read_text())
    assert on_disk["recording"] == "some.mcap" and on_disk["dem"] == "tiles/"
    stages = on_disk["stages"]
    for name in ("decode", "align", "points", "outliers", "torque", "fuelmap", "driveline",
                 "converter", "maps"):
        assert name in stages
        for key in ("status", "identified", "not_identified", "counts", "plots", "elapsed_s"):
            assert key in stages[name], (name, key)
    assert stages["maps"]["status"] == "ok"
    assert stages["points"]["wall_s"] == 0.5
    assert stages["outliers"]["status"] == "error"
    assert stages["decode"]["status"] == "not_run"  # the fixture has no decoded/ folder
    assert stages["fuelmap"]["identified"]["cv"]["median_abs_pct"] == 1.0
    whys = {(m["stage"], m["why"]) for m in on_disk["not_identified"]}
    assert ("points", "no LFE frames (PGN 65266)") in whys
    assert ("outliers", "clean.parquet: not a readable parquet table") in whys
    titles = {p["title"] for p in on_disk["report"]["plots"]}
    assert {"BSFC contour with measured points and hull", "Full-load and motoring curves",
            "Torque-converter curves"} <= titles
    skipped = {s["plot"] for s in on_disk["report"]["skipped_plots"]}
    assert "Outliers" in skipped  # no outliers/clean.parquet in the fixture: said, not drawn


def test_html_is_self_contained_and_says_what_is_missing_first(report):
    out, run = report
    page = (out / "report.html").read_text()
    refs = _Refs()
    refs.feed(page)
    assert refs.images >= 3
    assert refs.refs and all(r.startswith("data:image/png;base64,") for r in refs.refs), \
        [r[:40] for r in refs.refs if not r.startswith("data:")]
    assert not re.search(r"url\(|@import|<script", page)
    missing_at = page.index("What could not be identified")
    assert missing_at < page.index("<h2>Stages</h2>") < page.index("<h2>Plots</h2>")
    assert "no LFE frames (PGN 65266)" in page[missing_at:page.index("<h2>Stages</h2>")]
    assert "stage time s" in page


def test_report_cli_on_a_missing_folder(tmp_path):
    import subprocess

    res = subprocess.run([str(ROOT / ".venv" / "bin" / "busmap"), "report",
                          str(tmp_path / "nope")], capture_output=True, text=True)
    assert res.returncode == 2 and "not a run folder" in res.stderr
    assert "Traceback" not in res.stderr


def test_bad_stage_json_is_an_input_error(tmp_path):
    from identification.report import build_report

    (tmp_path / "torque").mkdir()
    (tmp_path / "torque" / "torque.json").write_text("[1, 2")
    with pytest.raises(InputError, match="torque.json"):
        build_report(tmp_path, Settings.load(ROOT / "pipeline.toml"))


def test_a_folder_made_stage_by_stage_names_its_recording(tmp_path):
    """`make maps` runs the stages one by one and writes no run log: the header names the
    recording decode read, and the table has no column it cannot fill."""
    from identification.maps import build_maps
    from identification.report import build_report

    settings = Settings.load(ROOT / "pipeline.toml")
    out = make_run_folder(tmp_path / "run")
    (out / "decoded").mkdir()
    (out / "decoded" / "summary.json").write_text(json.dumps(
        {"frames": 10, "seconds": 0.1, "input": {"path": "recordings/bus7.mcap",
                                                 "format": "mcap"}}))
    build_maps(out, settings)
    run = build_report(out, settings)
    page = (out / "report.html").read_text()
    assert run["recording"] == "recordings/bus7.mcap"
    assert "recording <b>recordings/bus7.mcap</b>" in page and "recording <b>?</b>" not in page
    assert "stage time s" in page and "wall time s" not in page
