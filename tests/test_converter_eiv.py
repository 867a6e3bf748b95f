"""Issue 18 item 2: the converter's locked-phase force balance against a noisy VDS pitch
(errors-in-variables), on the real chain synth → decode → align → driveline → converter.

The synthetic city12 drives a gentle route (pipeline.toml's hills at a fifth of their
height: grade SD ≈ 0.24°) with the VDS pitch noise set in a pipeline.toml copy
(``[synth.sensor_noise] "VDS.pitch_deg"``) and ``--known all``. The truth of 1/η is
1/(η_axle η_gear), η_gear the bus file's gear efficiencies averaged over the locked driving
samples of the true trace (1.064 on seed 11). Figures measured on seed 11, 30 min (and seeds
3, 5 for the spread) are given with each test."""
from __future__ import annotations

import io
import json
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from simulation.maps import read_vtcc

REPO = Path(__file__).resolve().parents[1]
BUS = REPO / "simulation" / "buses" / "city12.toml"
HILL_SCALE = 0.2          # the route's hills at this share of pipeline.toml's
MINUTES, SEED = 30, 11
TOL_INV_ETA = 0.06        # |1/η − truth|: measured +0.00 (seed 11), +0.02 (3), −0.04 (5); DEM −0.04
MAX_MU_RMSE = 0.05        # μ(ν) against truth.vtcc: measured 0.013 (instrumented and DEM)


def busmap(config: Path, *args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "acquisition.cli", "--config", str(config),
                           *map(str, args)], cwd=REPO, capture_output=True, text=True)


def gentle_config(folder: Path, pitch_sigma_deg: float) -> Path:
    """pipeline.toml with the VDS pitch noise ``pitch_sigma_deg`` and the hills scaled by
    HILL_SCALE; its relative paths made absolute (the copy lives elsewhere)."""
    text = (REPO / "pipeline.toml").read_text()
    text, n = re.subn(r'(?m)^"VDS\.pitch_deg"\s*=\s*[^#\n]*', f'"VDS.pitch_deg" = {pitch_sigma_deg}',
                      text)
    assert n == 1
    hills = tomllib.loads(text)["synth"]["route"]["hills"]
    gentle = [[a * HILL_SCALE, wavelength, heading] for a, wavelength, heading in hills]
    text, n = re.subn(r"(?m)^hills\s*=\s*[^#\n]*", f"hills = {json.dumps(gentle)}", text)
    assert n == 1
    text = re.sub(r'"((?:simulation|dbc|recordings)/[^"]+)"',
                  lambda m: json.dumps(str(REPO / m.group(1))), text)
    path = folder / "pipeline.toml"
    path.write_text(text)
    return path


def chain(folder: Path, pitch_sigma_deg: float) -> dict:
    """synth → decode → align → driveline → converter in ``folder``; converter.json."""
    config = gentle_config(folder, pitch_sigma_deg)
    for args in (["synth", "-o", folder, "--no-log", "--minutes", MINUTES, "--seed", SEED,
                  "--known", "all", "--bus", BUS],
                 ["decode", folder / "recording.mcap", "-o", folder / "decoded", "--quiet"],
                 ["align", folder / "decoded", "-o", folder / "aligned.parquet", "--quiet"],
                 ["driveline", folder / "aligned.parquet", "-o", folder / "driveline", "--quiet"],
                 ["converter", folder / "aligned.parquet", "--driveline", folder / "driveline",
                  "-o", folder / "converter", "--quiet"]):
        r = busmap(config, *args)
        assert r.returncode == 0, r.stderr
    return {"folder": folder, "config": config,
            "doc": json.loads((folder / "converter" / "converter.json").read_text())}


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    """Pitch noise σ 0.4° on the gentle route: as large as the grade signal."""
    return chain(tmp_path_factory.mktemp("eiv_noisy"), 0.4)


@pytest.fixture(scope="module")
def very_noisy(tmp_path_factory):
    """Pitch noise σ 1.0° on the gentle route."""
    return chain(tmp_path_factory.mktemp("eiv_very_noisy"), 1.0)


def true_inverse_efficiency(folder: Path) -> float:
    """1/(η_axle η_gear) over the true trace's locked, driving, unbraked samples."""
    bus = tomllib.loads(BUS.read_text())["gearbox"]
    t = pl.read_parquet(folder / "truth_trace.parquet")
    use = (t["lockup"] & (t["gear"] >= 1) & (t["speed_m_per_s"] >= 2.0)
           & (t["engine_brake_torque_nm"] >= 50.0) & (t["brake"] <= 0))
    gear = t["gear"].filter(use).to_numpy().astype(int)
    eta = np.asarray(bus["efficiencies"])[gear - 1] * bus["axle_efficiency"]
    return float(np.mean(1.0 / eta))


def mu_rmse(folder: Path, ident: dict) -> float:
    truth = read_vtcc(folder / "truth.vtcc")
    nu, mu = np.array(ident["speed_ratio"]), np.array(ident["torque_ratio"])
    return float(np.sqrt(np.mean((mu - np.interp(nu, truth.speed_ratio, truth.torque_ratio)) ** 2)))


def without_pitch(run: dict, folder: Path) -> Path:
    """The run's aligned table with the VDS pitch all null (what ``--omit VDS.pitch_deg``
    gives the converter), beside its aligned.json."""
    df = pl.read_parquet(run["folder"] / "aligned.parquet")
    df.with_columns(pl.lit(None, dtype=pl.Float64).alias("pitch_deg")).write_parquet(
        folder / "aligned.parquet")
    shutil.copy(run["folder"] / "aligned.json", folder / "aligned.json")
    return folder / "aligned.parquet"


# ---- σ 0.4°: attenuation measured, the instrumented fit recovers 1/η --------------------------
def test_naive_regression_attenuates(noisy):
    """The Huber fit on the 1-s mean pitch (the old estimator) gives 1/η = 0.66 against the
    truth 1.064 (0.62×; seeds 3, 5: 0.78, 0.62): at least 15 % low. The pitch noise estimate
    (RMS about the other fold's profile, as aligned: the 5 Hz frames interpolated onto 10 Hz
    average neighbours, √0.75 × σ = 0.35°) measured 0.355°."""
    est = noisy["doc"]["identified"]["grade_estimator"]
    truth = true_inverse_efficiency(noisy["folder"])
    assert est["naive"]["1/eta"] <= 0.85 * truth, est["naive"]
    assert 0.75 * 0.4 <= est["pitch_noise_deg"] <= 1.05 * 0.4, est["pitch_noise_deg"]
    assert est["grade_signal_deg"] < 0.4  # the route is as gentle as the noise is large


def test_instrumented_force_balance_recovers_inverse_efficiency(noisy):
    """Two-stage least squares with the other fold's distance profile as the instrument:
    1/η = 1.062, 95 % CI [1.007, 1.128] (truth 1.064), first-stage F 8900; μ(ν) identified
    with RMSE 0.013 against truth.vtcc (tolerances TOL_INV_ETA, MAX_MU_RMSE)."""
    doc = noisy["doc"]
    ident = doc["identified"]
    est = ident["grade_estimator"]
    truth = true_inverse_efficiency(noisy["folder"])
    assert doc["status"] == "ok", doc["not_identified"]
    assert est["source"] == "vds_pitch" and "IV2SLS" in est["method"]
    assert abs(est["coefficients"]["1/eta"] - truth) <= TOL_INV_ETA, (est["coefficients"], truth)
    lo, hi = est["ci95"]["1/eta"]
    assert lo <= truth <= hi and (hi - lo) / 2 <= 0.1, est["ci95"]
    assert est["first_stage"]["f"] > 100
    assert ident["force_balance"]["coefficients"]["1/eta"] == est["coefficients"]["1/eta"]
    assert mu_rmse(noisy["folder"], ident) <= MAX_MU_RMSE


# ---- σ 1°: not identified, with the measured reason ------------------------------------------
def test_very_noisy_pitch_on_a_gentle_route_is_not_identified(very_noisy):
    """σ 1° against a 0.2° grade signal: the instrumented 1/η's CI is [0.93, 1.34] (seed 3:
    [1.06, 1.51]), wider than ±0.1, so μ(ν) is not identified, the reason naming the noise
    (measured 0.88°), the signal and the interval; MP1000(ν) needs no turbine torque and
    still is."""
    doc = very_noisy["doc"]
    ident = doc["identified"]
    assert doc["status"] == "partial" and ident["torque_ratio"] is None
    assert ident["mp1000_nm"] and "force_balance" not in ident
    why = doc["not_identified"][0]["why"]
    assert "not identified" in why and "pitch noise σ" in why and "grade signal" in why, why
    assert "CI" in why and "wider than" in why, why
    est = ident["grade_estimator"]
    assert est["pitch_noise_deg"] >= 0.7 and est["pitch_noise_deg"] > 2 * est["grade_signal_deg"]
    lo, hi = est["ci95"]["1/eta"]
    assert (hi - lo) / 2 > 0.1
    assert f"{est['pitch_noise_deg']:.2f}°" in why


# ---- no pitch: named, or the DEM -------------------------------------------------------------
def test_all_na_pitch_without_dem_is_named(noisy, tmp_path):
    aligned = without_pitch(noisy, tmp_path)
    r = busmap(noisy["config"], "converter", aligned, "--driveline", noisy["folder"] / "driveline",
               "-o", tmp_path / "converter", "--quiet")
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "converter" / "converter.json").read_text())
    assert doc["identified"]["torque_ratio"] is None
    why = doc["not_identified"][0]["why"]
    assert "no VDS pitch" in why and "--dem" in why, why
    assert doc["identified"]["grade_estimator"]["source"] == "none"


def test_all_na_pitch_with_dem_takes_the_dem_grade(noisy, tmp_path):
    """The SRTM tile busmap synth wrote: 1/η = 1.021, CI [0.954, 1.080]; μ RMSE 0.013."""
    aligned = without_pitch(noisy, tmp_path)
    r = busmap(noisy["config"], "converter", aligned, "--driveline", noisy["folder"] / "driveline",
               "--dem", noisy["folder"], "-o", tmp_path / "converter", "--quiet")
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "converter" / "converter.json").read_text())
    est = doc["identified"]["grade_estimator"]
    assert doc["status"] == "ok", doc["not_identified"]
    assert est["source"] == "dem" and "dem" in doc["inputs"]
    truth = true_inverse_efficiency(noisy["folder"])
    assert abs(est["coefficients"]["1/eta"] - truth) <= TOL_INV_ETA, est["coefficients"]
    assert mu_rmse(noisy["folder"], doc["identified"]) <= MAX_MU_RMSE


def test_busmap_run_gives_the_converter_the_dem(noisy, tmp_path):
    """``busmap run --dem`` calls the converter with ``--dem`` (and the recording's NMEA)."""
    from identification.run import STAGES, _parser, run_stage

    for name in ("aligned.parquet", "aligned.json"):
        shutil.copy(noisy["folder"] / name, tmp_path / name)
    shutil.copytree(noisy["folder"] / "driveline", tmp_path / "driveline")
    (tmp_path / "logs").mkdir()
    entry = run_stage(_parser(io.StringIO()), STAGES["converter"],
                      noisy["folder"] / "recording.mcap", tmp_path, str(noisy["config"]),
                      dem=noisy["folder"])
    assert entry["status"] == "ok", entry
    assert "--dem" in entry["argv"] and "--recording" in entry["argv"]
    doc = json.loads((tmp_path / "converter" / "converter.json").read_text())
    assert doc["identified"]["grade_estimator"]["source"] == "dem"


# ---- the estimator on a known balance (no synthesis) -----------------------------------------
def test_cross_fitted_instrument_on_a_known_grade():
    """A grade profile of SD 0.21° over 13 km, pitch noise 0.4° per 10 Hz sample, a force
    balance y = 1.05 m g sin θ + 0.01 m g + 1.17 m a + noise: least squares on the pitch
    gives 1.05 × the reliability ratio var θ/(var θ + σ²) = 0.22 (measured 0.216), two-stage
    least squares with the cross-fitted profile 1.05 ± 0.06 (measured 1.092 on this seed;
    over seeds 0-29 mean 1.054, SD 0.020: the tolerance is 3 SD); the noise estimate
    0.40 ± 0.03° (measured 0.404)."""
    import statsmodels.api as sm

    from identification.converter_grade import cross_fitted_profile
    from statsmodels.sandbox.regression.gmm import IV2SLS

    cfg = {"grade_fold_s": 4.0, "grade_fold_guard_s": 1.0, "grade_bin_m": 10.0,
           "grade_lambda_log10": [0.0, 13.0], "min_grade_bins": 20}
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 1800.0, 0.1)
    v = 5.0 + 4.0 * np.sin(2 * np.pi * t / 60.0) ** 2
    d = np.cumsum(v) * 0.1
    theta = 0.25 * (np.sin(2 * np.pi * d / 1500.0) + 0.6 * np.sin(2 * np.pi * d / 640.0 + 1.0))
    pitch = theta + rng.normal(0.0, 0.4, t.size)
    prof = cross_fitted_profile(t, d, pitch, cfg)
    assert abs(prof["noise_deg"] - 0.4) <= 0.03, prof["noise_deg"]
    m, a = 15000.0, 0.3 * np.cos(2 * np.pi * t / 60.0)
    g = 9.80665
    y = (1.05 * m * g * np.sin(np.radians(theta)) + 0.01 * m * g + 1.17 * m * a
         + rng.normal(0.0, 300.0, t.size))
    x = np.column_stack([m * a, m * g * np.sin(np.radians(pitch)), np.full(t.size, m * g)])
    z = x.copy()
    z[:, 1] = m * g * np.sin(np.radians(prof["instrument_deg"]))
    naive = sm.OLS(y, x).fit().params[1]
    iv = IV2SLS(y, x, z).fit().params[1]
    reliability = np.var(theta) / (np.var(theta) + 0.4 ** 2)
    assert abs(naive - 1.05 * reliability) <= 0.05, (naive, reliability)
    assert abs(iv - 1.05) <= 0.06, iv
