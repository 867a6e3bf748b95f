"""Torque stage (identification/torque.py) against the truth of synthetic buses, on the real
chain synth → decode → align → torque; bad input (no EC1, no EEC3); the real truck log."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import polars as pl
import pytest
import runcache

from simulation.maps import read_vfld

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.accuracy import SPN2978, map_axis_offset_nm  # noqa: E402

#: The shipped truth buses, and artic18 without SPN 2978: its SPN 514 counts the known
#: auxiliaries, whose mean at each speed the friction curve then holds (the map axis).
BUSES = ["city12", "artic18", "artic18-no2978"]
TRUCK_LOG = REPO.parent / "shared" / "data" / "real" / "csu-truck-normal.log"


def busmap(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "acquisition.cli", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True)


@pytest.fixture(scope="session", params=BUSES)
def run(request, run_cache):
    """40 minutes of the city route, seed 11 → decode → align → torque (tests/runcache.py,
    shared with tests/test_driveline.py)."""
    bus, _, variant = request.param.partition("-")
    folder = run_cache.get(runcache.drive40(bus, SPN2978 if variant == "no2978" else ""))
    return folder, on_map_axis(folder), json.loads((folder / "torque" / "torque.json").read_text())


def on_map_axis(folder: Path):
    """truth.vfld's curves on busmap's map axis: less the known auxiliaries' mean at each
    speed where SPN 2978 is not sent (bench/accuracy.py map_axis_offset_nm), else as written."""
    vfld = read_vfld(folder / "truth.vfld")
    offset = map_axis_offset_nm(folder)(vfld.speed_rpm)
    return SimpleNamespace(speed_rpm=vfld.speed_rpm,
                           full_load_torque_nm=vfld.full_load_torque_nm - offset,
                           motoring_torque_nm=vfld.motoring_torque_nm - offset)


def test_common_keys_and_plot(run):
    folder, _, doc = run
    assert doc["stage"] == "torque" and doc["status"] == "ok"
    assert (folder / doc["plots"][0]["file"]).is_file()


def test_full_load_within_two_percent_where_supported(run):
    _, truth, doc = run
    fl = doc["identified"]["full_load"]
    g, t, ex = (np.array(fl[k]) for k in ("speed_rpm", "torque_nm", "extrapolated"))
    assert fl["supported_rpm"][1] - fl["supported_rpm"][0] >= 200
    inside = ~ex
    true = np.interp(g[inside], truth.speed_rpm, truth.full_load_torque_nm)
    assert np.max(np.abs(t[inside] / true - 1)) <= 0.02
    # The whole range idle .. cut-off is written; outside the support it is flagged.
    assert ex.any() and g[0] < fl["supported_rpm"][0]


def test_full_load_checked_against_ec1(run):
    _, _, doc = run
    check = doc["identified"]["full_load"]["ec1_check"]
    assert len(check) >= 4
    assert all(c["measured_nm"] is None or abs(c["diff_pct"]) < 5 for c in check)


def test_motoring_within_5_nm_where_supported(run):
    _, truth, doc = run
    mo = doc["identified"]["motoring"]
    g, t, ex = (np.array(mo[k]) for k in ("speed_rpm", "torque_nm", "extrapolated"))
    true = np.interp(g[~ex], truth.speed_rpm, truth.motoring_torque_nm)
    assert np.all(t < 0)
    assert np.max(np.abs(t[~ex] - true)) <= 5.0
    fc = mo["fuel_cut_check"]
    assert fc is not None and abs(np.median(fc["diff_nm"])) < 15


def _copy(folder: Path, out: Path, null: tuple[str, ...], no_ec1: bool = False) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    df = pl.read_parquet(folder / "aligned.parquet")
    df.with_columns([pl.lit(None, dtype=pl.Float64).alias(c) for c in null]).write_parquet(
        out / "aligned.parquet")
    meta = json.loads((folder / "aligned.json").read_text())
    if no_ec1:
        meta["identified"]["ec1"] = None
    (out / "aligned.json").write_text(json.dumps(meta))
    return out / "aligned.parquet"


def test_no_ec1_still_measures_full_load(run, tmp_path):
    folder, truth, _ = run
    aligned = _copy(folder, tmp_path / "noec1", (), no_ec1=True)
    r = busmap("torque", aligned, "-o", tmp_path / "noec1" / "torque")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    doc = json.loads((tmp_path / "noec1" / "torque" / "torque.json").read_text())
    assert doc["status"] == "partial"
    assert any("EC1" in x["why"] and "65251" in x["why"] for x in doc["not_identified"])
    fl = doc["identified"]["full_load"]
    assert not any(fl["extrapolated"])  # no EC1 shape to extend it with
    assert doc["identified"]["motoring"] is not None


def test_no_eec3_says_motoring_not_identified(run, tmp_path):
    folder, _, _ = run
    aligned = _copy(folder, tmp_path / "noeec3", ("friction_torque_pct", "parasitic_loss_pct",
                                                  "engine_friction_torque_nm", "engine_map_torque_nm",
                                                  "engine_brake_torque_nm"))
    r = busmap("torque", aligned, "-o", tmp_path / "noeec3" / "torque")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    doc = json.loads((tmp_path / "noeec3" / "torque" / "torque.json").read_text())
    assert doc["identified"]["motoring"] is None
    whys = " ".join(x["why"] for x in doc["not_identified"] if "motoring" in x["what"] or "full-load" in x["what"])
    assert "EEC" in whys


def test_real_truck_log(tmp_path):
    if not TRUCK_LOG.is_file():
        pytest.fail(f"the real truck log is missing: {TRUCK_LOG}")
    for args in (["import", TRUCK_LOG, "-o", tmp_path / "truck.mcap"],
                 ["decode", tmp_path / "truck.mcap", "-o", tmp_path / "decoded", "--quiet"],
                 ["align", tmp_path / "decoded", "-o", tmp_path / "aligned.parquet", "--quiet"],
                 ["torque", tmp_path / "aligned.parquet", "-o", tmp_path / "torque"]):
        r = busmap(*args)
        assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    doc = json.loads((tmp_path / "torque" / "torque.json").read_text())
    assert doc["not_identified"], "30 s of a truck cannot support every curve"
    assert all(x["what"] and x["why"] for x in doc["not_identified"])
