"""Converter stage (identification/converter.py) against the truth of synthetic buses, on
the real chain synth → decode → align → driveline → converter; bad input; the truck log."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import runcache

from simulation.maps import read_vtcc

REPO = Path(__file__).resolve().parents[1]
BUSES = ["city12", "artic18"]


def busmap(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "acquisition.cli", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True)


@pytest.fixture(scope="session", params=BUSES)
def run(request, run_cache):
    """The chain on a 40-min recording made with ``--known all``: the engine controller
    counts every auxiliary in SPN 514/2978. Auxiliaries it does not count (fan, A/C on the
    bus files' defaults) load the engine beyond its reported brake torque, so T_pump =
    T_brake − J dω/dt would be too high by their torque: an effect the bus's frames cannot
    show (the gap workflow's job), not an error of this stage. With them hidden MP1000 is
    off by +4 % (city12) to +20 % (artic18) and μ by 0.05–0.14 (seeds 3, 11)."""
    entry = run_cache.get(runcache.known_all40(request.param))  # shared with test_run
    folder = entry / "run"
    doc = json.loads((folder / "converter" / "converter.json").read_text())
    return folder, read_vtcc(entry / "truth.vtcc"), doc


def chain(folder: Path, *synth_args) -> dict:
    """busmap synth (with ``synth_args``) → decode → align → driveline → converter in
    ``folder``; converter.json."""
    for args in (["synth", "-o", folder, "--no-log", *synth_args],
                 ["decode", folder / "recording.mcap", "-o", folder / "decoded", "--quiet"],
                 ["align", folder / "decoded", "-o", folder / "aligned.parquet", "--quiet"],
                 ["driveline", folder / "aligned.parquet", "-o", folder / "driveline", "--quiet"],
                 ["converter", folder / "aligned.parquet", "--driveline", folder / "driveline",
                  "-o", folder / "converter", "--quiet"]):
        r = busmap(*args)
        assert r.returncode == 0, r.stderr
    return json.loads((folder / "converter" / "converter.json").read_text())


def test_common_keys_points_plot(run):
    folder, _, doc = run
    assert doc["stage"] == "converter" and doc["status"] == "ok"
    pts = pl.read_parquet(folder / "converter" / "points.parquet")
    # Every sample is in points.parquet; bins with too few samples are not in the curve.
    assert 0.9 * pts.height <= sum(doc["identified"]["n"]) <= pts.height
    assert (folder / doc["plots"][0]["file"]).is_file()
    ident = doc["identified"]
    assert len(ident["mp1000_iqr"]) == len(ident["speed_ratio"]) == len(ident["torque_ratio_iqr"])
    lo, hi = ident["supported_speed_ratio"]
    assert hi - lo >= 0.3  # pull-aways reach well below the coupling point


def test_mp1000_within_5_percent(run):
    _, truth, doc = run
    nu, mp = np.array(doc["identified"]["speed_ratio"]), np.array(doc["identified"]["mp1000_nm"])
    true = np.interp(nu, truth.speed_ratio, truth.mp1000_nm)
    assert np.max(np.abs(mp / true - 1)) <= 0.05


def test_torque_ratio_rmse(run):
    """Issue 7: μ(ν) RMSE ≤ 0.03 against the truth (measured 0.014 city12, 0.022 artic18 on
    seed 11; 0.016–0.022 on seeds 3 and 5). First gear is never locked: its efficiency factor
    comes from its coupling plateau (without it, artic18's 0.94 first gear against its
    0.955 second put μ 0.02–0.05 low)."""
    _, truth, doc = run
    nu, mu = np.array(doc["identified"]["speed_ratio"]), np.array(doc["identified"]["torque_ratio"])
    true = np.interp(nu, truth.speed_ratio, truth.torque_ratio)
    assert np.sqrt(np.mean((mu - true) ** 2)) <= 0.03
    assert doc["identified"]["unlocked_gears"]["1"]["source"].startswith("coupling plateau")


def test_overrun_mp1000_against_the_truth(run):
    """The overrun branch (ν > 1, the wheels dragging the engine through the open converter,
    MP1000 < 0): measured 1 bin 14 % off on city12 (23 samples: most of its overrun is in
    downshifts, left out) and 5 bins within 5 % on artic18 (seed 11)."""
    _, truth, doc = run
    over = doc["identified"]["overrun"]
    nu, mp = np.array(over["speed_ratio"]), np.array(over["mp1000_nm"])
    assert len(nu) >= 1 and (nu > 1).all() and (mp < 0).all()
    true = np.interp(nu, truth.speed_ratio, truth.mp1000_nm)
    assert np.max(np.abs(mp / true - 1)) <= 0.15, (nu, mp, true)


def test_coupling_plateau_of_a_known_curve():
    """The plateau level of μ = max(2.4 − 1.6 ν, c) is read back, wherever the knee is."""
    from identification.converter import coupling_plateau

    cfg = {"speed_ratio_bin": 0.05, "min_bin_samples": 3, "min_coupling_bins": 2,
           "max_plateau_slope_share": 0.5, "min_branch_drop": 0.2}
    rng = np.random.default_rng(1)
    for c in (0.97, 1.0, 1.03):
        nu = rng.uniform(0.2, 1.0, 3000)  # at least two bins above every knee
        mu = np.maximum(2.4 - 1.6 * nu, c) + rng.normal(0, 0.01, nu.size)
        got = coupling_plateau(pl.DataFrame({"speed_ratio": nu, "torque_ratio": mu}), cfg)
        assert abs(got["plateau_torque_ratio"] - c) < 0.005, (c, got)
        assert abs(got["coupling_speed_ratio"] - (2.4 - c) / 1.6) < 0.06, (c, got)
    flat = coupling_plateau(pl.DataFrame({"speed_ratio": nu, "torque_ratio": np.ones(nu.size)}), cfg)
    assert flat is None  # no falling branch: nothing to calibrate against
    short = nu < 0.8  # the data stop before the knee (0.875 for c = 1.0): no plateau
    mu = np.maximum(2.4 - 1.6 * nu, 1.0) + rng.normal(0, 0.01, nu.size)
    assert coupling_plateau(pl.DataFrame({"speed_ratio": nu[short], "torque_ratio": mu[short]}),
                            cfg) is None


def test_no_etc1_not_identified_exit_0(run, tmp_path):
    folder = run[0]
    df = pl.read_parquet(folder / "aligned.parquet")
    df.with_columns([pl.lit(None, dtype=pl.Float64).alias(c) for c in
                     ("input_shaft_speed_rpm", "output_shaft_speed_rpm", "lockup_engaged",
                      "converter_speed_ratio", "gearbox_ratio", "shift_in_process")]
                    ).write_parquet(tmp_path / "aligned.parquet")
    (tmp_path / "aligned.json").write_text((folder / "aligned.json").read_text())
    r = busmap("converter", tmp_path / "aligned.parquet", "--driveline", folder / "driveline",
               "-o", tmp_path / "converter")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    doc = json.loads((tmp_path / "converter" / "converter.json").read_text())
    assert doc["status"] == "not_identified"
    assert "ETC1" in doc["not_identified"][0]["why"] and "61442" in doc["not_identified"][0]["why"]


def test_no_ec1_inertia_is_assumed_and_named(run, tmp_path):
    folder = run[0]
    (tmp_path / "aligned.parquet").write_bytes((folder / "aligned.parquet").read_bytes())
    meta = json.loads((folder / "aligned.json").read_text())
    meta["identified"]["engine_inertia_kg_m2"] = None
    (tmp_path / "aligned.json").write_text(json.dumps(meta))
    r = busmap("converter", tmp_path / "aligned.parquet", "--driveline", folder / "driveline",
               "-o", tmp_path / "converter", "--quiet")
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "converter" / "converter.json").read_text())
    assert "assumed" in doc["identified"]["assumptions"]["inertia_source"]


def test_missing_driveline_is_one_line_error(run, tmp_path):
    r = busmap("converter", run[0] / "aligned.parquet", "--driveline", tmp_path / "none",
               "-o", tmp_path / "c")
    assert r.returncode == 2 and "Traceback" not in r.stderr and "driveline.json" in r.stderr


def test_without_pitch_on_hills_mu_is_not_identified_mp1000_is(tmp_path):
    """No VDS pitch on a hilly route: the locked-phase force balance cannot see the grade (its
    grade column is 0, so the design's rank is 3 of 4). μ(ν) is then not identified (and says
    why) instead of written from a wrong turbine torque; MP1000 needs no turbine torque and
    stays within 5 % of the truth (test_maps: the .vtcc then takes the assumed μ)."""
    doc = chain(tmp_path, "--minutes", 20, "--seed", 3, "--known", "all", "--omit", "VDS.pitch_deg")
    assert doc["status"] == "partial" and doc["identified"]["torque_ratio"] is None
    why = doc["not_identified"][0]["why"]
    # without a grade the force balance's grade column is 0: refused by its rank, not fitted
    assert "rank 3 of 4" in why and "1/eta" in why and "no VDS pitch" in why, why
    truth = read_vtcc(tmp_path / "truth.vtcc")
    nu, mp = np.array(doc["identified"]["speed_ratio"]), np.array(doc["identified"]["mp1000_nm"])
    assert np.max(np.abs(mp / np.interp(nu, truth.speed_ratio, truth.mp1000_nm) - 1)) <= 0.05
