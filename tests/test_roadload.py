"""The road-load stage (`busmap roadload`) against known truth buses, and `busmap run` with
road, roadload and fuelmodel wired in.

Two synthetic buses, each a copy of a shipped truth bus with its own f, k, w and mass (so
that the fit cannot just return pipeline.toml's assumption f = 0.008, k = w = 0), driven
40 min with an engine controller that hides no auxiliary (``--known all``: the recorded
fuel is then all explained by what the bus reports):

* A — simulation/buses/city12.toml, VW sent: mass from VW;
* B — simulation/buses/artic18.toml (other engine, gearbox, addresses, rates, Cd·A and
  rotating-mass factor than pipeline.toml assumes), ``--omit VW``: mass from the force balance.

Both go through the whole `busmap run` (with --dem: the route's SRTM tile), in parallel.
Tolerances are the issue's: mass within 3 %, road-load force at 20, 40 and 60 km/h within
5 % (and inside the stage's own 95 % confidence intervals).
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import runcache

from acquisition.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
BUSMAP = str(ROOT / ".venv" / "bin" / "busmap")
BUSES = ROOT / "simulation" / "buses"
G = 9.80665

#: name: (truth bus, changes to its [vehicle], synth options)
BUSES_UNDER_TEST = {
    "city12": ("city12.toml", {"mass_kg": 16500.0, "f": 0.0065, "k_s_per_m": 0.0002,
                               "w_s2_per_m2": 1.5e-5}, ["--seed", "11"]),
    "artic18": ("artic18.toml", {"mass_kg": 26000.0, "f": 0.0075, "k_s_per_m": 0.00015,
                                 "w_s2_per_m2": 1.0e-5}, ["--seed", "12", "--omit", "VW"]),
}


def _env():
    return {**os.environ, "MPLBACKEND": "Agg"}


def busmap(*args, check=True) -> subprocess.CompletedProcess:
    res = subprocess.run([BUSMAP, *map(str, args)], capture_output=True, text=True, cwd=ROOT,
                         env=_env())
    if check and res.returncode != 0:
        raise AssertionError(f"busmap {' '.join(map(str, args))}: exit {res.returncode}\n"
                             f"{res.stderr[-3000:]}")
    return res


def truth_bus_text(name: str, changes: dict) -> str:
    """The shipped bus file with other [vehicle] values; its map paths under ``{repo}``
    (tests/runcache.py writes it with the checkout's path)."""
    text = (BUSES / name).read_text(encoding="utf-8")
    stem = name.removesuffix(".toml")
    text = text.replace(f'"{stem}/', f'"{{repo}}/simulation/buses/{stem}/')
    for key, value in changes.items():
        text, n = re.subn(rf"(?m)^{key} = .*$", f"{key} = {value!r}", text, count=1)
        assert n == 1, key
    return text


def recipe(label: str) -> runcache.Recipe:
    """The bus copy, ``busmap synth`` into ``rec/``, ``busmap run --dem rec`` into ``out/``."""
    name, changes, options = BUSES_UNDER_TEST[label]
    return runcache.synth_recipe(
        f"roadload-{label}", "--bus", f"{{out}}/{name}", "--minutes", 40, "--known", "all",
        *options, rec="rec", run="out", run_args=("--dem", "{out}/rec"),
        files={name: truth_bus_text(name, changes)})


@pytest.fixture(scope="session")
def runs(run_cache):
    """Both buses synthesised and run through `busmap run` (tests/runcache.py: once per
    suite, two at a time; an entry exists only when ``busmap run`` exited 0)."""
    with ThreadPoolExecutor(2) as pool:
        folders = dict(zip(BUSES_UNDER_TEST, pool.map(lambda label: run_cache.get(recipe(label)),
                                                        BUSES_UNDER_TEST)))
    return {label: {"folder": folder, "out": folder / "out", "code": 0,
                    "stderr": runcache.output(folder, "run"),
                    "truth": json.loads((folder / "rec" / "truth.json").read_text())}
            for label, folder in folders.items()}


def _doc(run) -> dict:
    assert run["code"] == 0, run["stderr"][-3000:]
    return json.loads((run["out"] / "roadload" / "roadload.json").read_text())


def truth_force_n(truth: dict, speed_m_per_s: float) -> float:
    """R(v) of the truth bus on a level road at the air density the bus model used."""
    v = truth["vehicle"]
    amb = truth["ambient"]
    rho = amb.get("air_density_kg_per_m3") or (amb["pressure_kpa"] * 1000.0
                                               / (287.058 * (amb["temperature_degc"] + 273.15)))
    return (v["mass_kg"] * G * (v["f"] + v["k_s_per_m"] * speed_m_per_s
                                + v["w_s2_per_m2"] * speed_m_per_s ** 2)
            + 0.5 * rho * v["cd_a_m2"] * speed_m_per_s ** 2)


# ---- accuracy against the truth --------------------------------------------------------------
@pytest.mark.parametrize("label", list(BUSES_UNDER_TEST))
def test_mass_within_3_percent(runs, label):
    doc = _doc(runs[label])
    mass = doc["identified"]["mass_kg"]
    truth = runs[label]["truth"]["vehicle"]["mass_kg"]
    assert mass["value"] == pytest.approx(truth, rel=0.03), (mass["value"], truth)
    expected = "VW" if label == "city12" else "force balance"
    assert mass["source"].startswith(expected), mass["source"]
    assert mass["segments"] >= 5


@pytest.mark.parametrize("label", list(BUSES_UNDER_TEST))
def test_road_load_force_within_5_percent(runs, label):
    doc = _doc(runs[label])
    truth = runs[label]["truth"]
    rows = doc["identified"]["road_load_force_n"]
    assert [r["speed_km_per_h"] for r in rows] == [20.0, 40.0, 60.0]
    errors = {r["speed_km_per_h"]: r["force_n"] / truth_force_n(truth, r["speed_km_per_h"] / 3.6)
              - 1 for r in rows}
    assert all(abs(e) <= 0.05 for e in errors.values()), errors
    # the stage's own 95 % intervals hold the truth (at 60 km/h, seldom held on a city
    # route, they are about ±10 % wide: the drive tells the force there less well)
    for r in rows:
        assert r["ci_n"][0] <= truth_force_n(truth, r["speed_km_per_h"] / 3.6) <= r["ci_n"][1], r
    # ... the values moved off the assumption, and the bus model with them re-burns the
    # recorded fuel (nothing is hidden: --known all) within issue 18's control goal, 1.5 %.
    # The estimator is the force structure, not a fuel fit, so the assumed values may land
    # closer by chance (artic18: +0.06 % assumed, +1.2 % identified); the force test above
    # is the accuracy claim, this one the validation.
    fit = doc["identified"]["fuel_fit"]
    assumed = tomllib.loads((ROOT / "pipeline.toml").read_text())["identification"]["assumed"]
    assert all(abs(fit[key] - assumed[name]) > 0.03 * assumed[name] for key, name in
               (("f", "rolling_resistance_f"), ("k_s_per_m", "k_s_per_m"),
                ("w_s2_per_m2", "w_s2_per_m2"))), (fit, assumed)
    assert abs(fit["fuel_final_diff_pct"]) <= 1.5, fit


@pytest.mark.parametrize("label", list(BUSES_UNDER_TEST))
def test_confidence_intervals(runs, label):
    fit = _doc(runs[label])["identified"]["fuel_fit"]
    for name in ("f", "k_s_per_m", "w_s2_per_m2"):
        lo, hi = fit["ci"][name]
        assert lo <= fit[name] <= hi and hi > lo, (name, lo, fit[name], hi)
    corr = np.array(fit["correlation"])
    assert corr.shape == (3, 3) and np.allclose(np.diag(corr), 1.0)
    for row in _doc(runs[label])["identified"]["road_load_force_n"]:
        assert row["ci_n"][0] < row["force_n"] < row["ci_n"][1]


@pytest.mark.parametrize("label", list(BUSES_UNDER_TEST))
def test_what_cannot_be_told_apart_is_said(runs, label):
    ident = _doc(runs[label])["identified"]
    said = " ".join(ident["cannot_tell_apart"])
    assert "w and Cd·A cannot be told apart" in said
    fit = ident["fuel_fit"]
    if fit["rank"] < 3:
        assert f"determines {fit['rank']} of the 3" in said
    corr = np.array(fit["correlation"])
    for i, j in ((0, 1), (0, 2), (1, 2)):
        if abs(corr[i, j]) > 0.95:
            assert "cannot be told apart on this drive" in said


@pytest.mark.parametrize("label", list(BUSES_UNDER_TEST))
def test_coasting_check_is_reported(runs, label):
    coast = _doc(runs[label])["identified"]["coasting_check"]
    assert coast["status"] in ("ok", "not_identified")
    assert coast["counts"]["samples"] >= 0
    if coast["status"] == "ok":
        assert coast["bins"] and all(np.isfinite(b["coasting_n"]) for b in coast["bins"])
    else:
        assert "coasting samples" in coast["why"] or "speed bin" in coast["why"]


@pytest.mark.parametrize("label", list(BUSES_UNDER_TEST))
def test_bus_toml_carries_the_identified_road_load(runs, label):
    doc = _doc(runs[label])
    out = runs[label]["out"]
    bus = tomllib.loads((out / "bus.toml").read_text())
    fit = doc["identified"]["fuel_fit"]
    for key in ("f", "k_s_per_m", "w_s2_per_m2"):
        assert bus["vehicle"][key] == pytest.approx(fit[key], rel=1e-9, abs=1e-15)
        assert bus["provenance"][f"vehicle.{key}"].startswith("identified: roadload.json")
    assert bus["provenance"]["vehicle.cd"].startswith("assumed:")
    if label == "artic18":  # no VW: the estimated mass goes in too
        assert bus["vehicle"]["mass_kg"] == pytest.approx(doc["identified"]["mass_kg"]["value"])
        assert bus["provenance"]["vehicle.mass_kg"].startswith("identified: roadload.json")
    from simulation.bus import load_bus

    assert load_bus(out / "bus.toml").road.f == pytest.approx(fit["f"])


# ---- busmap run end to end -------------------------------------------------------------------
def test_run_includes_road_roadload_fuelmodel(runs):
    run = runs["city12"]
    assert run["code"] == 0, run["stderr"][-3000:]
    out = run["out"]
    for rel in ("road.parquet", "road/road.json", "roadload/roadload.json", "roadload/fuel.png",
                "roadload/force.png", "fuelmodel/fuelmodel.json", "report.html", "run.json"):
        assert (out / rel).is_file(), rel
    lines = [ln.split()[1] for ln in run["stderr"].splitlines() if ln.startswith("[")]
    assert lines[-4:] == ["road", "roadload", "fuelmodel", "report"], lines
    summary = json.loads((out / "run.json").read_text())
    for stage in ("road", "roadload", "fuelmodel"):
        assert summary["stages"][stage]["status"] in ("ok", "partial"), stage
    page = (out / "report.html").read_text()
    for title in ("Road-load force against speed", "Cumulative fuel: recorded and simulated",
                  "Elevation and grade"):
        assert title in page, title
    log = json.loads((out / "run_log.json").read_text())
    road = next(s for s in log["stages"] if s["stage"] == "road")
    assert "--dem" in road["argv"]


def test_cycle_takes_the_grade_from_road_parquet(runs, tmp_path):
    out = runs["city12"]["out"]
    busmap("cycle", "--from-recording", out / "decoded", "--road", out / "road.parquet",
           "-o", tmp_path / "road.csv")
    busmap("cycle", "--from-recording", out / "decoded", "-o", tmp_path / "pitch.csv")
    with_road = pl.read_csv(tmp_path / "road.csv", comment_prefix="#", infer_schema_length=None)
    with_pitch = pl.read_csv(tmp_path / "pitch.csv", comment_prefix="#", infer_schema_length=None)
    road = pl.read_parquet(out / "road.parquet")
    # the trace starts at the first valid CCVS speed (a silent node sends CCVS as N/A)
    ccvs = pl.read_parquet(out / "decoded" / "CCVS.parquet").drop_nulls("wheel_based_speed_km_per_h")
    t0 = ccvs["timestamp_s"].min()
    expected = 100 * np.interp(with_road["time_s"].to_numpy() + t0, road["time_s"].to_numpy(),
                               road["grade"].to_numpy())
    # within 0.01 %-points: the trace resamples the grade from the CCVS instants to its grid
    assert np.allclose(with_road["grade_pct"].to_numpy(), expected, atol=0.01)
    assert not np.allclose(with_road["grade_pct"].to_numpy(), with_pitch["grade_pct"].to_numpy(),
                           atol=1e-3)


# ---- small units: no recording needed ---------------------------------------------------------
def test_truncated_step_holds_what_the_data_cannot_tell():
    """Two identical columns (f and k act alike): the step moves their sum only and names
    the held direction (1, −1, 0)/√2."""
    from identification.roadload import truncated_step

    rng = np.random.default_rng(0)
    a, b = rng.normal(size=50), rng.normal(size=50)
    jac = np.column_stack([a, a, b])
    resid = -(0.3 * a + 0.5 * b)
    step, rank, sv, held = truncated_step(jac, resid, 1e6)
    assert rank == 2
    assert step[0] == pytest.approx(step[1]) and step[0] + step[1] == pytest.approx(0.3)
    assert step[2] == pytest.approx(0.5)
    assert abs(np.dot(held[0], [1, -1, 0])) == pytest.approx(np.sqrt(2), rel=1e-6)


def test_coasting_check_recovers_a_known_road_load():
    """Neutral coasting built from R(v) = 1200 + 3 v² N on 15 t (e 0.1): recovered per bin."""
    from acquisition.settings import Settings
    from identification.roadload import coasting_check
    from simulation.bus import load_bus

    cfg = Settings.load(None).section("identification.roadload")
    bus = load_bus(BUSES / "city12.toml")
    n = 4000
    t = np.arange(n) * 0.1
    v = np.linspace(14.0, 4.0, n)
    a = -(1200.0 + 3.0 * v ** 2) / (1.1 * 15000.0)
    df = pl.DataFrame({"time_s": t, "vehicle_speed_m_per_s": v, "acceleration_m_per_s2": a,
                       "current_gear": np.zeros(n), "lockup_engaged": np.zeros(n),
                       "engine_brake_torque_nm": np.full(n, -100.0),
                       "gearbox_ratio": np.full(n, np.nan), "actual_torque_pct": np.zeros(n),
                       "accelerator_pedal_pct": np.zeros(n), "brake_pedal_pct": np.zeros(n),
                       "brake_switch": np.zeros(n), "driveline_engaged": np.zeros(n),
                       "shift_in_process": np.zeros(n)})

    class Flat:
        def predict(self, speed):
            return 1200.0 + 3.0 * np.asarray(speed) ** 2

    coast = coasting_check(df, bus, 15000.0, np.zeros(n), cfg, Flat())
    assert coast["status"] == "ok" and coast["counts"]["neutral"] == coast["counts"]["samples"]
    assert len(coast["bins"]) >= 4
    assert coast["max_abs_diff_pct"] < 1.0 and coast["agrees"]


def test_update_bus_toml_sets_values_and_provenance(tmp_path):
    from identification.roadload import update_bus_toml

    path = tmp_path / "bus.toml"
    path.write_text('name = "x"\n\n[vehicle]\nmass_kg = 15000.0\nf = 0.008\nk_s_per_m = 0.0\n'
                    '\n[provenance]\n"vehicle.f" = "assumed: old"\n"vehicle.mass_kg" = "VW"\n')
    update_bus_toml(path, {"f": 0.0071, "k_s_per_m": 1e-4}, {"f": "identified: new"})
    data = tomllib.loads(path.read_text())
    assert data["vehicle"] == {"mass_kg": 15000.0, "f": 0.0071, "k_s_per_m": 1e-4}
    assert data["provenance"] == {"vehicle.f": "identified: new", "vehicle.mass_kg": "VW"}
    with pytest.raises(InputError, match="no w_s2_per_m2"):
        update_bus_toml(path, {"w_s2_per_m2": 1e-5}, {})


def test_bad_input_is_one_line(tmp_path):
    res = busmap("roadload", tmp_path / "nope", check=False)
    assert res.returncode != 0 and "Traceback" not in res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith("busmap: error:")
    assert "nope" in res.stderr
    res = busmap("cycle", "--from-recording", tmp_path, "--road", tmp_path / "r.parquet",
                 check=False)
    assert res.returncode != 0 and "Traceback" not in res.stderr


def test_without_bus_toml_it_says_so(tmp_path):
    """A run folder whose maps stage wrote no bus.toml: roadload.json not_identified, exit 0."""
    out = tmp_path / "out"
    out.mkdir()
    pl.DataFrame({"time_s": np.arange(10.0), "vehicle_speed_m_per_s": np.ones(10)}).write_parquet(
        out / "aligned.parquet")
    res = busmap("roadload", out)
    doc = json.loads((out / "roadload" / "roadload.json").read_text())
    assert doc["status"] == "not_identified"
    assert "bus.toml" in doc["not_identified"][0]["why"], res.stdout


def test_settings_stamp_knows_the_new_stages():
    from acquisition.settings import Settings
    from identification.run import STAGES, settings_of

    settings = Settings.load(None)
    assert "identification.roadload" in settings_of(settings, "roadload")
    assert settings_of(settings, "road")["identification.road"]
    for stage in ("road", "roadload", "fuelmodel"):
        assert stage in STAGES and stage in settings.get("identification.stages")


def test_grade_sources_in_their_order():
    """road.parquet from a DEM first; VDS pitch before a GPS-altitude grade; level last."""
    from identification.roadload import grade_along

    t = np.arange(100.0)
    road = pl.DataFrame({"time_s": t, "grade": np.full(100, 0.02)})
    pitch = np.full(100, np.degrees(np.arctan(0.01)))
    order = ["road_dem", "pitch", "road_gps", "level"]
    g, src = grade_along(t, road, "road_dem", pitch, order)
    assert np.allclose(g, 0.02) and "DEM" in src
    g, src = grade_along(t, road, "road_gps", pitch, order)
    assert np.allclose(g, 0.01) and "pitch" in src
    g, src = grade_along(t, road, "road_gps", np.full(100, np.nan), order)
    assert np.allclose(g, 0.02) and "GPS altitude" in src
    g, src = grade_along(t, None, None, np.full(100, np.nan), order)
    assert np.all(g == 0) and "level" in src
    with pytest.raises(InputError, match="grade_sources"):
        grade_along(t, road, "road_dem", pitch, ["lidar"])


def test_a_fit_on_its_bound_is_not_taken():
    from identification.roadload import rejection

    class Fit:
        lower = np.array([0.0, 0.0, -1e-3])
        recorded_ = np.array([0.0, 4000.0])

    fit = Fit()
    fit.active_bounds_, fit.f_, fit.fuel_final_diff_g_ = ["f"], 0.0, 150.0
    assert "lower bound" in rejection(fit, 1.0)
    fit.active_bounds_, fit.f_ = [], 0.007
    assert "3.8 %" in rejection(fit, 1.0)
    fit.fuel_final_diff_g_ = 20.0
    assert rejection(fit, 1.0) is None
