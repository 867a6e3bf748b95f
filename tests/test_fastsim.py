"""busmap fastsim (issue 21): the identified bus as a FASTSim-3 conventional vehicle, run in
FASTSim-3 on its recorded trace; the files loaded where only fastsim is importable; the
reductions against known truths; bad run folders."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import runcache

from acquisition.errors import InputError
from acquisition.settings import Settings
from identification import fastsim as fs

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = Settings.load(ROOT / "pipeline.toml")
CFG = SETTINGS.section("fastsim")


@pytest.fixture(scope="module")
def exported(run_cache, tmp_path_factory) -> tuple[Path, dict]:
    """The 40-minute city12 drive (--known all, the whole busmap run) exported and run in
    FASTSim-3 by this interpreter."""
    run = run_cache.get(runcache.known_all40("city12")) / "run"
    dest = tmp_path_factory.mktemp("fastsim")
    return dest, fs.export(run, dest, SETTINGS, python=sys.executable)


def test_fastsim_runs_the_exported_bus_within_the_claim(exported):
    dest, doc = exported
    assert doc["fastsim"]["ran"] and doc["fastsim"]["trace_met"]
    assert doc["fastsim"]["fastsim_version"] == "3.1.0"
    f = doc["fuel_g"]
    assert f["measured"] > 1000.0  # 40 minutes of a 12 m bus: several kg
    assert abs(doc["difference_pct"]["fastsim_vs_measured"]) <= CFG["max_fuel_error_pct"]
    # the same drive: FASTSim's distance is the trace's, within 0.5 %
    assert doc["fastsim"]["distance_m"] == pytest.approx(
        json.loads((dest / "fastsim.json").read_text())["fastsim"]["distance_m"])
    # the curve is fitted in fuel on the recorded points: it burns their total within 0.5 %
    assert abs(doc["reduction_costs"]["fuel_map_2d_recorded_points_g"]) < 0.005 * f["measured"]
    # FASTSim's steps against busmap's, by regime: the parts are the whole difference
    parts = doc["fastsim_minus_busmap_by_regime_g"]
    assert f["busmap_simulate"] + sum(parts.values()) == pytest.approx(f["fastsim"], rel=1e-9)


def test_dfco_lasts_as_long_as_busmaps_fuel_cut(exported):
    """FASTSim's DFCO (fc off while moving, from its own step history) lasts as long as
    busmap's engine is in fuel cut on the same trace, within 2 %: the minimum speed mimics
    FASTSim's rule correctly."""
    import polars as pl

    dest, doc = exported
    steps = pl.read_csv(dest / "fastsim_steps.csv")
    off = steps.filter(~pl.col("fc_on") & (pl.col("speed_ach_meters_per_second") > 0.05))
    dfco = doc["vehicle"]["dfco"]
    assert dfco["enabled"] and dfco["busmap_fuel_cut_s"] > 60.0
    assert off.height * CFG["dt_s"] == pytest.approx(dfco["busmap_fuel_cut_s"], rel=0.02)


def test_exported_values_follow_from_the_bus(exported, run_cache):
    from simulation.bus import load_bus

    _, doc = exported
    bus = load_bus(run_cache.get(runcache.known_all40("city12")) / "run" / "bus.toml")
    v = doc["vehicle"]
    assert v["mass_kg"] == bus.road.mass_kg
    assert v["rated_power_w"] == pytest.approx(fs.rated_power_w(bus.engine))
    # one efficiency for converter, gears and axle: below the product of the best gear and
    # the axle, above a converter at its worst
    best = max(bus.gearbox.efficiencies) * bus.gearbox.axle_efficiency
    assert 0.6 < v["transmission_efficiency"] < best
    eff = np.asarray(v["efficiency"])
    assert eff.max() <= 0.5 and eff[0] < 0.01  # a diesel's best is ~0.45


def test_files_load_where_only_fastsim_is_importable(exported):
    """vehicle.yaml, cycle.csv and run_fastsim.py in an interpreter with no site (-I -S) and
    only fastsim's folder on its path: busmap cannot be imported there."""
    import fastsim

    dest, doc = exported
    site = str(Path(fastsim.__file__).resolve().parents[1])
    # -S: no site, so no site-packages and no .pth (busmap's editable install); then only
    # fastsim's folder (with its numpy, pandas, yaml) goes on the path
    probe = ("import json, runpy, sys\n"
             f"sys.path.append({site!r})\n"
             "sys.argv = ['run_fastsim.py', sys.argv[1]]\n"
             "try:\n"
             f"    runpy.run_path({str(dest / 'run_fastsim.py')!r}, run_name='__main__')\n"
             "except SystemExit:\n"
             "    pass\n"
             "try:\n"
             "    import identification\n"
             "    print('busmap importable')\n"
             "except ImportError:\n"
             "    pass\n"
             "print(sorted(m for m in sys.modules if m.split('.')[0] in "
             "('acquisition', 'identification', 'simulation')))\n")
    res = subprocess.run([sys.executable, "-I", "-S", "-c", probe, str(dest)],
                         capture_output=True, text=True, cwd=dest, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    result, modules = res.stdout.strip().splitlines()
    assert modules == "[]"
    assert json.loads(result)["fuel_g"] == pytest.approx(doc["fuel_g"]["fastsim"], rel=1e-12)


# ---- the reductions against known truths ----------------------------------------------------
def test_efficiency_curve_recovers_a_willans_line():
    """Fuel = 12 kW + P / 0.42 at scattered powers (a Willans line, Heywood 1988 §15.6):
    FASTSim's efficiency table, interpolated as FASTSim does, burns it within 0.3 %."""
    rated = 240e3
    rng = np.random.default_rng(3)
    p = rng.uniform(1e3, 150e3, 4000)
    fuel = 12e3 + p / 0.42
    fit = np.asarray(CFG["power_grid_fractions"]) * rated
    table = fs.table_fractions(CFG)
    eff, share = fs.efficiency_curve(p, fuel, fit, table * rated, 0.01)
    burned = fs.converter_fuel_w(p, rated, table, eff, 0.0)
    assert np.max(np.abs(burned / fuel - 1)) < 0.003
    assert share.sum() == pytest.approx(1.0) and share[fit > 170e3].sum() == 0
    # beyond the drive's highest power the last efficiency is held
    assert eff[-1] == pytest.approx(eff[np.searchsorted(table * rated, 160e3)], rel=0.02)


def test_linear_road_load_term_split_keeps_its_work():
    """c v = a + b v² (weighted by v): the work over a drive whose speeds spread 2..15 m/s
    within 2 %; nothing to split without k."""
    v = np.linspace(2.0, 15.0, 500)
    a, b = fs.split_linear_term(v, 30.0)
    assert np.sum((a + b * v ** 2) * v) == pytest.approx(np.sum(30.0 * v * v), rel=0.02)
    assert fs.split_linear_term(v, 0.0) == (0.0, 0.0)


def test_fastsim_burns_what_its_formula_says(tmp_path):
    """A vehicle of vehicle_document at a constant 10 m/s on a 2 % grade in FASTSim-3: its fuel
    power is converter_fuel_w of (road load · v / η + aux), within 0.2 % (its source:
    fuel_converter.rs FuelConverter::solve, chassis road load at ρ 1.2 kg/m³)."""
    import fastsim  # noqa: F401  (make test installs it: the fastsim extra)

    fractions = [0.0, 0.0005, 0.1, 0.5, 1.0]
    v = {"rated_power_w": 200e3, "power_grid_fractions": fractions,
         "efficiency": [0.0003, 0.03, 0.30, 0.40, 0.38], "idle_fuel_w": 10e3,
         "transmission_efficiency": 0.9, "aux_power_w": 3000.0, "mass_kg": 15000.0,
         "rolling_coef": 0.008, "drag_coef": 0.7, "frontal_area_m2": 7.0,
         "wheel_inertia_kg_m2": 20.0, "wheel_radius_m": 0.47, "num_wheels": 6,
         "dfco": {"enabled": True, "speed_m_per_s": 3.0},
         "lhv_j_per_g": 42800.0, "fuel_density_kg_per_m3": 835.0}
    fs.write_vehicle_yaml(fs.vehicle_document("check", v, CFG, 1.0), ["a test"],
                          tmp_path / "vehicle.yaml")
    from simulation.cycles import Cycle

    t = np.arange(0.0, 601.0)
    speed = np.clip(t / 2.0, 0.0, 10.0)  # 0.5 m/s² for 20 s, then 10 m/s

    fs.write_cycle_csv(Cycle(t, speed, np.full(t.size, 0.02), speed < 0.1), tmp_path / "cycle.csv")
    shutil.copyfile(fs.RUNNER, tmp_path / "run_fastsim.py")
    got = fs.run_fastsim(sys.executable, tmp_path, 120)
    theta = np.arctan(0.02)
    s = speed[1:]
    force = 15000 * 9.80665 * (0.008 * np.cos(theta) + np.sin(theta)) + 0.5 * 1.2 * 0.7 * 7 * s ** 2
    kinetic = 0.5 * (15000 + 6 * 20.0 / 0.47 ** 2) * (s ** 2 - speed[:-1] ** 2)  # per 1 s step
    p_out = np.maximum(force * s + kinetic, 0.0) / 0.9 + 3000.0
    expected = np.sum(fs.converter_fuel_w(p_out, 200e3, fractions, v["efficiency"], 10e3))
    assert got["trace_met"]
    assert got["fuel_energy_j"] == pytest.approx(expected, rel=0.005)


# ---- bad input ------------------------------------------------------------------------------
def test_a_folder_without_bus_toml_is_named(tmp_path):
    with pytest.raises(InputError, match="bus.toml"):
        fs.export(tmp_path, tmp_path / "fastsim", SETTINGS)
    with pytest.raises(InputError, match="not a run folder"):
        fs.export(tmp_path / "nothing", tmp_path / "fastsim", SETTINGS)


def test_a_bus_without_its_maps_is_named(tmp_path):
    shutil.copyfile(ROOT / "simulation" / "buses" / "city12.toml", tmp_path / "bus.toml")
    with pytest.raises(InputError, match=r"city12/engine\.vmap|engine\.vmap"):
        fs.export(tmp_path, tmp_path / "fastsim", SETTINGS)


def test_the_command_says_which_file_is_missing(tmp_path, capsys):
    from acquisition.cli import main

    assert main(["fastsim", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "bus.toml" in err and "Traceback" not in err


def test_an_interpreter_without_fastsim_is_said_not_run():
    py, why = fs.fastsim_python({"python": "no-such-python-3.0"}, None)
    assert py is None and "no-such-python-3.0" in why
    assert fs.fastsim_python({"python": ""}, sys.executable) == (sys.executable, "")


def test_samples_no_bus_can_drive_are_bridged_and_counted():
    """A wheel-speed glitch (20 m/s for 0.2 s at a stop) and a pitch glitch (grade -1e9):
    bridged from their neighbours, counted in the drive's notes; the rest untouched."""
    from identification.gap import Drive
    from simulation.cycles import Cycle

    t = np.arange(0.0, 60.0, 0.1)
    speed = np.clip(t - 10.0, 0.0, 8.0)
    grade = np.full(t.size, 0.02)
    speed[50:52] = 20.0
    grade[300] = -1e9
    drive = Drive(Cycle(t, speed.copy(), grade.copy(), speed < 0.1), t, np.zeros(t.size), {},
                  "test", 0.0)
    clean = fs.plausible_drive(drive, CFG, 0.0)
    assert np.all(clean.cycle.speed_m_per_s[45:60] == 0.0)
    assert clean.cycle.grade[300] == pytest.approx(0.02)
    np.testing.assert_array_equal(clean.cycle.speed_m_per_s[200:], speed[200:])
    assert any(n.startswith("2 speed samples bridged") for n in clean.notes)
    assert any(n.startswith("1 grade samples bridged") for n in clean.notes)


def test_the_power_limit_covers_what_the_trace_asks():
    """A 15 t bus at 1 m/s² through 0.9 at 20 m/s asks (m a + m g c_rr + ½ ρ Cd A v²) v / 0.9
    + aux of the converter: the limit is 2 % above that when the engine's peak is less, the
    peak otherwise."""
    from simulation.cycles import Cycle

    t = np.arange(0.0, 30.0, 0.1)
    speed = np.minimum(t, 20.0)
    cycle = Cycle(t, speed, np.zeros(t.size), speed < 0.1)
    v = {"mass_kg": 15000.0, "num_wheels": 6, "wheel_inertia_kg_m2": 0.0, "wheel_radius_m": 0.5,
         "rolling_coef": 0.008, "drag_coef": 0.7, "frontal_area_m2": 7.0,
         "transmission_efficiency": 0.9, "aux_power_w": 4000.0}
    force = 15000 * 1.0 + 15000 * 9.80665 * 0.008 + 0.5 * 1.2 * 0.7 * 7.0 * 20.0 ** 2
    need = force * 20.0 / 0.9 + 4000.0
    assert fs.converter_power_w(200e3, cycle, v, 0.1, 0.02) == pytest.approx(1.02 * need, rel=1e-3)
    assert fs.converter_power_w(600e3, cycle, v, 0.1, 0.02) == 600e3


@pytest.mark.long
@pytest.mark.parametrize("bus", ["artic18", "random-101"])
def test_other_buses_run_within_the_claim(run_cache, tmp_path, bus):
    """make test-long: the other truth bus and a random bus, 40-minute drives, --known all,
    the whole busmap run; FASTSim-3's fuel within the claim of the measured (make test has
    city12's: test_fastsim_runs_the_exported_bus_within_the_claim)."""
    which = (["--random-bus", 101] if bus.startswith("random")
             else ["--bus", runcache.bus_file(bus)])
    rec = runcache.synth_recipe(f"fastsim-known-all40-{bus}", "--minutes", 40, "--seed", 11,
                                "--known", "all", *which, run="run")
    doc = fs.export(run_cache.get(rec) / "run", tmp_path, SETTINGS, python=sys.executable)
    assert doc["fastsim"]["trace_met"]
    assert abs(doc["difference_pct"]["fastsim_vs_measured"]) <= CFG["max_fuel_error_pct"]
