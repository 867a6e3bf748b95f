"""Random truth buses (`busmap synth --random-bus SEED`, simulation/random_bus.py): drawn
inside the ranges of pipeline.toml [synth.random_bus], the same for the same seed, never
within 3 % of what [identification.assumed] assumes (nor are city12 and artic18), and a
recording of one that decode and align read."""
from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from acquisition.cli import main
from acquisition.errors import BusmapError, InputError
from acquisition.settings import Settings
from simulation import random_bus as rb
from simulation.bus import ARTIC18_TOML, CITY12_TOML, load_bus
from simulation.converter import TorqueConverter
from simulation.maps import read_vtcc
from simulation.synth import bus_synth_overrides, pitch_reading_deg

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "pipeline.toml"
#: No truth bus may lie this close (relative) to an [identification.assumed] value.
MARGIN = 0.03
#: Random buses checked against the assumptions (besides city12 and artic18).
RANDOM_SEEDS = range(20)
#: Drives end to end: seed 3 (the command of issue 18) and one whose ECU conventions are the
#: other way round in each respect (test_the_two_drives_cover_both_conventions).
E2E_SEEDS = (3, 51)


@pytest.fixture(scope="module")
def settings():
    return Settings.load(CONFIG)


@pytest.fixture(scope="module")
def ranges(settings):
    return settings.section("synth.random_bus")


@pytest.fixture(scope="module")
def assumed(settings):
    return settings.section("identification.assumed")


@pytest.fixture(scope="module")
def random_buses(settings, tmp_path_factory):
    """(draw, loaded bus) of each of RANDOM_SEEDS, written with its maps and read back."""
    root = tmp_path_factory.mktemp("random_buses")
    out = []
    for seed in RANDOM_SEEDS:
        drawn = rb.draw_bus(seed, settings)
        out.append((drawn, load_bus(rb.write_bus(drawn, root / str(seed)))))
    return out


# ---- the assumption is the class mean, and no truth bus is it --------------------------------
def test_assumed_values_are_the_class_means_of_the_ranges(ranges, assumed, settings):
    means = rb.class_means(ranges)
    for key in ("mass_kg", "rolling_resistance_f", "k_s_per_m", "w_s2_per_m2", "cd",
                "frontal_area_m2", "rotating_mass_factor", "gear_efficiency",
                "axle_efficiency", "engine_inertia_kg_m2", "idle_speed_rpm", "axle_ratio"):
        assert assumed[key] == pytest.approx(means[key], rel=1e-3), key
    assert assumed["gear_ratios"] == means["gear_ratios"]
    # a real tyre size: the one nearest the mean radius of the choices (within 1 %)
    assert rb.tyre_radius_m(assumed["tyre_size"]) == pytest.approx(means["tyre_radius_m"], rel=0.01)
    assert settings.resolve(assumed["converter"]).resolve() == rb.GENERIC_CONVERTER


def test_generic_converter_is_made_by_code_and_is_neither_truth_bus(tmp_path, settings):
    written = rb.write_generic_converter(tmp_path / "converter.vtcc", settings)
    assert written.read_bytes() == rb.GENERIC_CONVERTER.read_bytes()
    generic = read_vtcc(rb.GENERIC_CONVERTER)
    assert TorqueConverter(generic).check_monotone()
    for toml in (CITY12_TOML, ARTIC18_TOML):
        truth = load_bus(toml).converter.curve
        assert not np.array_equal(truth.torque_ratio, np.interp(
            truth.speed_ratio, generic.speed_ratio, generic.torque_ratio))


def _radius(size: str) -> float:
    return rb.tyre_radius_m(size)


def collisions(bus, assumed: dict, converter, mu_margin: float) -> list[str]:
    """Every [identification.assumed] value with a counterpart in ``bus`` that lies within
    MARGIN of it (efficiencies by their loss 1 − η), and the converter if its μ(ν) RMSE
    against the assumed one is below ``mu_margin``.

    Not compared (no counterpart a drive identifies, or not a property of the bus): the
    fuel's density and LHV (EN 590 diesel, the same in every bus; EN 590 itself spans less
    than 3 %), ambient temperature, pressure and humidity (the weather; AMB sends the first
    two), pt1_s (a .vfld format column), neutral_at_stop (yes/no), the brake deceleration (a
    limit of the simulated driver), and the controller calibrations idle_governor and
    [identification.assumed.shift] (still city12's values)."""
    bad: list[str] = []

    def check(name: str, value: float, ref: float) -> None:
        if abs(value - ref) < MARGIN * abs(ref):
            bad.append(f"{bus.name} {name} {value:g} within {MARGIN:.0%} of assumed {ref:g}")

    road, gb = bus.road, bus.gearbox
    check("mass_kg", road.mass_kg, assumed["mass_kg"])
    check("f", road.f, assumed["rolling_resistance_f"])
    check("k_s_per_m", road.k_s_per_m, assumed["k_s_per_m"])
    check("w_s2_per_m2", road.w_s2_per_m2, assumed["w_s2_per_m2"])
    check("cd", road.cd, assumed["cd"])
    check("frontal_area_m2", road.frontal_area_m2, assumed["frontal_area_m2"])
    check("cd_a_m2", road.cd * road.frontal_area_m2, assumed["cd"] * assumed["frontal_area_m2"])
    check("rotating_mass_factor", road.rotating_mass_factor, assumed["rotating_mass_factor"])
    for k, eta in enumerate(gb.efficiencies):
        check(f"gear {k + 1} loss", 1.0 - eta, 1.0 - assumed["gear_efficiency"])
    check("axle loss", 1.0 - gb.axle_efficiency, 1.0 - assumed["axle_efficiency"])
    for k, ratio in enumerate(gb.ratios):
        for ref in assumed["gear_ratios"]:
            check(f"gear {k + 1} ratio", ratio, ref)
    check("axle_ratio", gb.axle_ratio, assumed["axle_ratio"])
    check("tyre radius m", bus.wheel_radius_m, _radius(assumed["tyre_size"]))
    check("engine inertia", bus.engine.inertia_kg_m2, assumed["engine_inertia_kg_m2"])
    check("idle speed", bus.engine.idle_speed_rpm, assumed["idle_speed_rpm"])
    check("converter MP1000(0)", float(bus.converter.curve.mp1000_nm[0]),
          float(converter.mp1000_nm[0]))
    rmse = rb.mu_rmse(bus.converter.curve, converter)
    if rmse < mu_margin:
        bad.append(f"{bus.name} converter mu RMSE {rmse:.4f} < {mu_margin:.4f}")
    return bad


def test_no_truth_bus_lies_within_3_percent_of_an_assumed_value(random_buses, assumed,
                                                                settings, ranges):
    converter = read_vtcc(settings.resolve(assumed["converter"]))
    mu_margin = ranges["converter_mu_rmse_margin"] * rb.mean_mu(converter)
    assert ranges["assumed_margin"] == MARGIN
    buses = [load_bus(CITY12_TOML), load_bus(ARTIC18_TOML)] + [b for _, b in random_buses]
    bad = [c for bus in buses for c in collisions(bus, assumed, converter, mu_margin)]
    assert not bad, "\n".join(bad)
    # the RMSE margin means something: the truth buses' converters are well beyond it
    assert min(rb.mu_rmse(b.converter.curve, converter) for b in buses) > mu_margin


# ---- the draw ---------------------------------------------------------------------------------
def test_same_seed_same_bus_other_seed_other_bus(settings, tmp_path):
    a, b = rb.draw_bus(11, settings), rb.draw_bus(11, settings)
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    files_a = rb.write_bus(a, tmp_path / "a").parent
    files_b = rb.write_bus(b, tmp_path / "b").parent
    for name in ("bus.toml", "engine.vmap", "engine.vfld", "converter.vtcc"):
        assert (files_a / name).read_bytes() == (files_b / name).read_bytes(), name
    c = rb.draw_bus(12, settings)
    assert c["bus"]["vehicle"] != a["bus"]["vehicle"]
    assert c["bus"]["truth_engine"] != a["bus"]["truth_engine"]


def _inside(key: str, value, ranges: dict) -> bool:
    spec = ranges[key]
    if key.endswith("_choices"):
        return value in spec
    if key.endswith("_probability"):
        return isinstance(value, bool)
    return spec[0] <= value <= spec[1]


def test_every_drawn_value_is_inside_its_documented_range(random_buses, ranges):
    documented = (REPO / "pipeline.toml").read_text()
    section = documented[documented.index("[synth.random_bus]"):]
    section = section[:section.index("\n[", 1)]
    for key in ranges:  # every range has its reason beside it
        line = next(x for x in section.splitlines() if re.match(rf"{re.escape(key)}\s*=", x))
        assert "#" in line or key.startswith("periods_s_"), key
    for drawn, bus in random_buses:
        for label, value in drawn["draws"].items():
            key = label.split("[")[0]
            assert _inside(key, value, ranges), (drawn["seed"], label, value, ranges[key])
        c, b, s = drawn["class"], drawn["bus"], drawn["bus"]["synth"]
        assert c["axles"] == (2 if c["length_m"] <= ranges["three_axles_above_m"] else 3)
        assert len(s["axle_load_shares"]) == c["axles"]
        assert b["vehicle"]["mass_kg"] == pytest.approx(c["kerb_mass_kg"] + ranges["driver_mass_kg"]
                                                        + c["passengers"] * ranges["passenger_mass_kg"])
        assert 0 <= c["passengers"] <= c["passenger_capacity"]
        assert len(bus.gearbox.ratios) in ranges["gear_count_choices"]
        e = b["truth_engine"]
        lo, hi = ranges["rated_power_kw"]
        assert lo <= e["rated_power_w"] / 1e3 <= hi
        bmep = 4 * math.pi * e["max_torque_nm"] / e["displacement_m3"] / 1e5
        assert ranges["bmep_bar"][0] - 0.2 <= bmep <= ranges["bmep_bar"][1] + 0.2  # 0.1 l steps
        addresses = [s[k] for k in rb.ADDRESS_KEYS]
        assert len(set(addresses)) == len(addresses)
        for key in rb.ADDRESS_KEYS:
            assert s[key] in ranges[f"{key}_choices"]
        for msg in rb.PERIOD_MESSAGES:
            assert s["periods_s"][msg] in ranges[f"periods_s_{msg}_choices"]
        assert s["periods_s"]["VDS"] == s["periods_s"]["VP"]
        assert s["ec1_basis"] in ranges["ec1_basis_choices"]
        assert s["omit"] in ([], [rb.SPN2978_SIGNAL])
        assert set(bus.auxiliaries.known) <= set(rb.AUXILIARY_NAMES)
        assert TorqueConverter(bus.converter.curve).check_monotone()
        mu0 = float(bus.converter.curve.torque_ratio[0])
        assert ranges["stall_torque_ratio"][0] <= mu0 <= ranges["stall_torque_ratio"][1]
        coupling = float(bus.converter.curve.speed_ratio[
            np.flatnonzero(bus.converter.curve.torque_ratio <= 1.0)[0]])
        assert ranges["coupling_speed_ratio"][0] <= coupling <= ranges["coupling_speed_ratio"][1]
        assert bus.truth_engine.max_torque_nm == pytest.approx(
            bus.engine.full_load.full_load_torque_nm.max())


def test_the_family_varies(random_buses):
    """20 draws cover the class: lengths, gear counts, conventions both ways."""
    lengths = [d["class"]["length_m"] for d, _ in random_buses]
    assert max(lengths) - min(lengths) > 4.0
    assert {len(b.gearbox.ratios) for _, b in random_buses} == {4, 5, 6}
    synth = [d["bus"]["synth"] for d, _ in random_buses]
    for key in ("high_resolution_torque", "ec1_basis"):
        assert len({s[key] for s in synth}) == 2, key
    assert {bool(s["omit"]) for s in synth} == {True, False}
    assert {s["pitch_accel_factor"] > 0 for s in synth} == {True, False}


# ---- bad input ----------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [-1, 2.5, "3", True])
def test_a_bad_seed_is_a_clear_error(seed, settings):
    with pytest.raises(BusmapError, match="--random-bus SEED"):
        rb.draw_bus(seed, settings)


def _settings_with(settings, **changes) -> Settings:
    data = json.loads(json.dumps(settings.data))
    data["synth"]["random_bus"].update(changes)
    return Settings(data, settings.path)


@pytest.mark.parametrize("change, message", [
    ({"cd": [0.8, 0.5]}, r"cd = \[0\.8, 0\.5\]: must be a range"),
    ({"cd": "wide"}, "cd = 'wide': must be a range"),
    ({"spn2978_probability": 1.5}, "a probability is 0-1"),
    ({"gear_count_choices": []}, "must be a non-empty list"),
    ({"engine_sa_choices": [0x00], "transmission_sa_choices": [0x00]}, "every choice is taken"),
    ({"rolling_resistance_f": [0.009, 0.009]}, "rolling_resistance_f stayed within assumed_margin"),
    ({"rated_power_kw": [10.0, 20.0]}, "stayed outside rated_power_kw"),
    ({"plateau_start_rpm": [2500.0, 2600.0]}, "impossible engine: the torque plateau"),
])
def test_bad_ranges_are_located_errors(settings, change, message):
    with pytest.raises(InputError, match=message) as err:
        rb.draw_bus(1, _settings_with(settings, **change))
    assert "[synth.random_bus]" in str(err.value)


def test_a_missing_range_names_its_key(settings):
    data = json.loads(json.dumps(settings.data))
    del data["synth"]["random_bus"]["tyre_choices"]
    with pytest.raises(InputError, match="needs 'tyre_choices'"):
        rb.draw_bus(1, Settings(data, settings.path))


@pytest.mark.parametrize("table, message", [
    ({"pitch_accel_factor": -1}, "pitch_accel_factor = -1: must be a number >= 0"),
    ({"fuel_lag_s": "slow"}, "fuel_lag_s = 'slow'"),
    ({"high_resolution_torque": 1}, "high_resolution_torque = 1: true or false"),
    ({"omit": "EEC3"}, "a list of messages"),
    ({"omit": ["EEC3.nonsense"]}, "unknown message or signal EEC3.nonsense"),
    ({"sensor_noise": {"VDS.pitch_deg": -0.1}}, "sensor_noise must be a table"),
    ({"sensor_noise": {"VDS.nonsense": 0.1}}, "VDS.nonsense"),
])
def test_bad_sensor_keys_in_a_bus_file(table, message):
    with pytest.raises(InputError, match=re.escape(message)):
        bus_synth_overrides(table, path="bus.toml")


def test_cli_rejects_bad_random_bus_arguments(tmp_path, capsys):
    assert main(["--config", str(CONFIG), "synth", "--random-bus", "-2", "-o",
                 str(tmp_path / "a")]) == 2
    assert "--random-bus SEED must be a whole number 0 or more" in capsys.readouterr().err
    assert main(["--config", str(CONFIG), "synth", "--random-bus", "1", "--bus",
                 str(CITY12_TOML), "-o", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert "not both" in err and "Traceback" not in err


def test_accelerometer_pitch_reads_the_acceleration():
    assert pitch_reading_deg(0.0, 0.0, 1.0) == 0.0
    assert pitch_reading_deg(2.0, 1.0, 0.0) == pytest.approx(2.0)
    # a bare inclinometer on a level road at 1 m/s²: asin(a/g)
    assert pitch_reading_deg(0.0, 1.0, 1.0) == pytest.approx(math.degrees(math.asin(1 / 9.80665)))
    assert pitch_reading_deg(3.0, -0.5, 0.5) == pytest.approx(
        math.degrees(math.asin(math.sin(math.radians(3.0)) - 0.25 / 9.80665)))


# ---- end to end ---------------------------------------------------------------------------------
def test_the_two_drives_cover_both_conventions(settings):
    a, b = (rb.draw_bus(seed, settings)["bus"]["synth"] for seed in E2E_SEEDS)
    for key in ("high_resolution_torque", "ec1_basis", "omit"):
        assert a[key] != b[key], key
    assert (a["pitch_accel_factor"] > 0) != (b["pitch_accel_factor"] > 0)
    assert max(a["fuel_rate_step_l_per_h"], b["fuel_rate_step_l_per_h"]) > 0.05


@pytest.fixture(scope="module", params=E2E_SEEDS)
def drive(tmp_path_factory, request):
    out = tmp_path_factory.mktemp(f"random_drive{request.param}")
    rec = out / "rec"
    assert main(["--config", str(CONFIG), "synth", "--random-bus", str(request.param),
                 "--minutes", "2", "--no-log", "-o", str(rec)]) == 0
    assert main(["--config", str(CONFIG), "decode", str(rec / "recording.mcap"), "-o",
                 str(out / "decoded"), "--quiet"]) == 0
    assert main(["--config", str(CONFIG), "align", str(out / "decoded"), "-o",
                 str(out / "aligned.parquet"), "--quiet"]) == 0
    return {"rec": rec, "decoded": out / "decoded", "aligned": out / "aligned.parquet",
            "truth": json.loads((rec / "truth.json").read_text()), "seed": request.param}


def test_synth_random_bus_prints_the_bus(tmp_path, capsys, settings):
    assert main(["--config", str(CONFIG), "synth", "--random-bus", "5", "--minutes", "0.5",
                 "--no-log", "-o", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("random bus 5: ") and rb.summary(rb.draw_bus(5, settings)) in out
    shutil.rmtree(tmp_path)


def test_truth_json_holds_the_whole_draw(drive, settings):
    truth = drive["truth"]
    drawn = json.loads(json.dumps(rb.draw_bus(drive["seed"], settings)))
    assert truth["random_bus"] == drawn
    assert truth["bus"]["bus"] == "bus/bus.toml" and truth["bus"]["name"] == drawn["name"]
    assert (drive["rec"] / truth["bus"]["bus"]).is_file()
    bus = drawn["bus"]
    assert truth["vehicle"]["mass_kg"] == bus["vehicle"]["mass_kg"]
    assert truth["vehicle"]["gear_ratios"] == bus["gearbox"]["ratios"]
    assert truth["engine"]["known_auxiliaries"] == sorted(bus["auxiliaries"]["known"])
    assert truth["engine"]["reference_torque_nm"] == bus["synth"]["reference_torque_nm"]
    assert truth["source_addresses"] == {k: bus["synth"][k] for k in rb.ADDRESS_KEYS}
    inj = truth["injected"]
    assert inj["noise_sigma"]["VDS.pitch_deg"] == bus["synth"]["sensor_noise"]["VDS.pitch_deg"]
    assert inj["fuel_lag_s"] == bus["synth"]["fuel_lag_s"]
    assert inj["pitch_accel_factor"] == bus["synth"]["pitch_accel_factor"]
    assert inj["omitted"]["signals"] == bus["synth"]["omit"]
    text = json.dumps(truth)  # no machine path
    assert str(drive["rec"]) not in text and str(REPO) not in text


def test_decode_and_align_read_the_random_bus(drive):
    truth, decoded = drive["truth"], drive["decoded"]
    synth = truth["random_bus"]["bus"]["synth"]
    summary = json.loads((decoded / "summary.json").read_text())["messages"]
    for msg, key in (("EEC1", "engine_sa"), ("ETC1", "transmission_sa"), ("CCVS", "cab_sa"),
                     ("VW", "body_sa"), ("VP", "navigation_sa")):
        sas = summary[msg]["source_addresses"]
        assert f"0x{synth[key]:02X}" in sas, (msg, sas)
    rate = summary["EEC1"]["source_addresses"][f"0x{synth['engine_sa']:02X}"]["rate_hz"]
    assert rate == pytest.approx(1.0 / synth["periods_s"]["EEC1"], rel=0.02)
    eec1 = pl.read_parquet(decoded / "EEC1.parquet")
    hires = eec1["actual_torque_high_res_pct"].drop_nulls().len()
    assert (hires > 0) == synth["high_resolution_torque"]
    eec3 = pl.read_parquet(decoded / "EEC3.parquet")
    assert (eec3["est_parasitic_loss_pct"].drop_nulls().len() > 0) == (not synth["omit"])
    aligned = pl.read_parquet(drive["aligned"])
    assert aligned.height > 1000 and aligned["engine_speed_rpm"].drop_nulls().len() > 1000


def test_the_ecu_steps_its_fuel_rate_and_the_pitch_reads_the_acceleration(drive, settings):
    """SPN 183 comes in the ECU's own step (fuel_rate_step_l_per_h), and the VDS pitch less
    the grade angle regresses on a/g with the drawn pitch_accel_factor (0: a GNSS/gyro pitch,
    which does not see the acceleration)."""
    synth = drive["truth"]["random_bus"]["bus"]["synth"]
    step, factor = synth["fuel_rate_step_l_per_h"], synth["pitch_accel_factor"]
    fuel = pl.read_parquet(drive["decoded"] / "LFE.parquet")["fuel_rate_l_per_h"].drop_nulls()
    on_step = np.abs(fuel.to_numpy() / step - np.round(fuel.to_numpy() / step)) < 1e-6
    assert on_step.mean() > 0.99  # all but the injected outliers
    vds = pl.read_parquet(drive["decoded"] / "VDS.parquet").drop_nulls("pitch_deg")
    trace = pl.read_parquet(drive["rec"] / "truth_trace.parquet")
    t = vds["timestamp_s"].to_numpy() - settings.get("synth.start_ns") / 1e9  # drive time
    tt = trace["time_s"].to_numpy()
    accel = np.interp(t, tt, trace["acceleration_m_per_s2"].to_numpy())
    grade = np.degrees(np.arctan(np.interp(t, tt, trace["road_grade"].to_numpy())))
    excess = vds["pitch_deg"].to_numpy() - grade
    slope = np.polyfit(np.degrees(accel / 9.80665), excess, 1)[0]
    assert slope == pytest.approx(factor, abs=0.1)


def test_align_takes_the_acceleration_out_of_the_pitch(drive):
    """align identifies the drawn pitch_accel_factor from the drive alone (no DEM, no truth)
    and takes it out of pitch_deg; a GNSS/gyro pitch (factor 0) is left as sent."""
    factor = drive["truth"]["random_bus"]["bus"]["synth"]["pitch_accel_factor"]
    share = json.loads(drive["aligned"].with_suffix(".json").read_text())["identified"][
        "pitch_acceleration_share"]
    aligned = pl.read_parquet(drive["aligned"])
    changed = (aligned["pitch_deg"] - aligned["pitch_raw_deg"]).abs().max()
    if factor > 0:
        assert share["applied"] and share["k"] == pytest.approx(factor, abs=0.06), share
        assert changed > 0.5
    else:
        assert not share["applied"] and abs(share["k"]) < 0.05, share
        assert changed == 0.0
