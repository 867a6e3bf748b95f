"""Effects given as data in a bus file (simulation/effects.py), drive cycles with measured
channels, and the bus model reproducing a recording that hides nothing from SPN 514."""
from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from acquisition.cli import main
from acquisition.errors import BusmapError, InputError
from simulation.bus import CITY12_TOML, load_bus
from simulation.cycles import Cycle, read_cycle_csv, sort_cycle, write_cycle_csv
from simulation.effects import FORMS, Effect, register_form
from simulation.vehicle import simulate

REPO = Path(__file__).resolve().parents[1]
CONFIG = str(REPO / "pipeline.toml")
OMEGA = 2 * math.pi / 60


def bus_text(enabled: str | None = None, extra: str = "") -> str:
    """city12.toml with absolute map paths (so it can live anywhere), other enabled effects
    and extra TOML appended."""
    text = CITY12_TOML.read_text().replace('"city12/', f'"{CITY12_TOML.parent}/city12/')
    if enabled is not None:
        text = re.sub(r"enabled = \[.*\]", f"enabled = {enabled}", text)
    return text + extra


def write_bus(tmp_path, name="bus.toml", **kw) -> Path:
    path = tmp_path / name
    path.write_text(bus_text(**kw))
    return path


# ---- forms ------------------------------------------------------------------------------------
def test_forms_compute_their_physics():
    n = np.array([0.0, 600.0, 1200.0, 2400.0])
    p = FORMS["torque_table"].power_w(n, None, speed_rpm=[600.0, 1800.0], torque_nm=[10.0, 40.0])
    # 0 when stopped; T linear (held beyond the table) times omega
    np.testing.assert_allclose(p, [0.0, 10 * 600 * OMEGA, 25 * 1200 * OMEGA, 40 * 2400 * OMEGA])
    np.testing.assert_allclose(FORMS["constant_power"].power_w(n, None, power_w=2500.0),
                               [0, 2500, 2500, 2500])
    law = FORMS["speed_power_law"].power_w(n, None, p0_w=1000.0, n0_rpm=1200.0, k=3.0)
    np.testing.assert_allclose(law, [0.0, 125.0, 1000.0, 8000.0])
    channel = {"parasitic_power_w": np.array([5.0, np.nan, 7.0, 9.0])}
    cc = FORMS["cycle_channel"].power_w(n, channel, channel="parasitic_power_w",
                                        speed_rpm=[600.0, 2400.0], power_w=[100.0, 400.0])
    np.testing.assert_allclose(cc, [0.0, 100.0, 7.0, 9.0])  # NaN falls back to the table
    fallback = FORMS["cycle_channel"].power_w(n, {}, channel="x", speed_rpm=[600.0, 2400.0],
                                              power_w=[100.0, 400.0])
    np.testing.assert_allclose(fallback, [0.0, 100.0, 200.0, 400.0])
    with pytest.raises(BusmapError, match="no channel 'x'"):
        FORMS["cycle_channel"].power_w(n, {}, channel="x")


def test_effect_checks_its_form_and_parameters():
    with pytest.raises(ValueError, match="unknown form 'magic'"):
        Effect("a", "magic")
    with pytest.raises(ValueError, match="needs torque_nm"):
        Effect("a", "torque_table", {"speed_rpm": [1.0, 2.0]})
    with pytest.raises(ValueError, match="unknown parameter.*watts"):
        Effect("a", "constant_power", {"power_w": 1.0, "watts": 2})
    with pytest.raises(ValueError, match="increase"):
        Effect("a", "torque_table", {"speed_rpm": [2.0, 1.0], "torque_nm": [1.0, 2.0]})
    with pytest.raises(ValueError, match="both"):
        Effect("a", "cycle_channel", {"channel": "c", "speed_rpm": [1.0, 2.0]})


def test_the_registry_takes_new_forms(tmp_path):
    def grade_share_w(engine_speed_rpm, channels=None, *, watts_per_rpm):
        """P = c n (a test form)."""
        return watts_per_rpm * np.asarray(engine_speed_rpm, float)

    register_form("test_linear", grade_share_w, required=("watts_per_rpm",))
    try:
        path = write_bus(tmp_path, extra='\n[[effects]]\nname = "lin"\nform = "test_linear"\n'
                                          'parameters = { watts_per_rpm = 2.0 }\n')
        bus = load_bus(path)
        assert bus.effects[0].power_w(np.array([1000.0]))[0] == pytest.approx(2000.0)
    finally:
        del FORMS["test_linear"]


# ---- the bus file -----------------------------------------------------------------------------
EFFECT = '''
[[effects]]
name = "{name}"
form = "constant_power"
parameters = {{ power_w = {power} }}
uncertainty = {{ power_w = 100.0 }}
source = "assumed: a test"
known_to_engine = {known}
'''


def test_bus_file_effects_and_provenance_load(tmp_path):
    extra = (EFFECT.format(name="hvac_blower", power=800.0, known="true")
             + '\n[provenance]\nmass_kg = "identified: VW SPN 582"\n')
    bus = load_bus(write_bus(tmp_path, extra=extra))
    (effect,) = bus.effects
    assert effect == Effect("hvac_blower", "constant_power", {"power_w": 800.0},
                            {"power_w": 100.0}, "assumed: a test", True)
    assert bus.provenance == {"mass_kg": "identified: VW SPN 582"}
    assert bus.effect_names == {"hvac_blower"}


@pytest.mark.parametrize("extra, message", [
    ('\n[provenance]\nmass_kg = 3\n', r"\[provenance\] values must be strings: mass_kg"),
    ('\n[[effects]]\nname = "x"\nform = "constant_power"\nparameters = { power_w = 1.0 }\n'
     'colour = "red"\n', r"unknown key\(s\) colour"),
    ('\n[[effects]]\nname = "x"\nform = "nope"\n', "unknown form 'nope'"),
    ('\n[[effects]]\nname = "fan"\nform = "constant_power"\nparameters = { power_w = 1.0 }\n',
     "the name 'fan' is taken"),
    ('\n[[effects]]\nform = "constant_power"\n', "needs 'name'"),
    ('\n[[effects]]\nname = "x"\nform = "constant_power"\nparameters = { power_w = 1.0 }\n'
     'known_to_engine = "yes"\n', "known_to_engine must be true or false"),
    ('\n[wheels]\ncount = 6\n', r"unknown key\(s\) wheels"),
    ('\n[synth]\nengine_sa = 300\n', "a source address is 0-253"),
    ('\n[synth.periods_s]\nXYZ = 0.1\n', "unknown message 'XYZ'"),
    ('\n[truth_engine]\ncylinders = 6\n', r"\[truth_engine\] unknown key\(s\) cylinders"),
])
def test_bad_bus_files_are_one_line_errors(tmp_path, extra, message):
    path = write_bus(tmp_path, extra=extra)
    with pytest.raises(InputError, match=message) as err:
        load_bus(path)
    assert str(err.value).startswith(str(path)) and "\n" not in str(err.value)


# ---- the bus model with data effects ----------------------------------------------------------
@pytest.fixture(scope="module")
def sort2():
    return sort_cycle(2).repeat(2)


def test_constant_power_effect_is_the_alternator(tmp_path, sort2):
    """The alternator (1500 W electrical / 0.6) and a constant 2500 W effect load the engine
    alike: the same fuel to rounding, the same auxiliary torque, SPN 514's share alike."""
    alt = load_bus(write_bus(tmp_path, "alt.toml", enabled='["alternator"]'))
    data = load_bus(write_bus(tmp_path, "data.toml", enabled="[]",
                              extra=EFFECT.format(name="electrics", power=2500.0, known="true")))
    for mode in ("backward", "forward"):
        a, sa = simulate(alt, sort2, mode=mode)
        d, sd = simulate(data, sort2, mode=mode)
        assert sd.fuel_g == pytest.approx(sa.fuel_g, rel=1e-9)
        np.testing.assert_allclose(d["aux_torque_nm"], a["aux_torque_nm"], atol=1e-9)
        np.testing.assert_allclose(d["aux_known_torque_nm"], a["aux_known_torque_nm"], atol=1e-9)
        np.testing.assert_allclose(d["electrics_power_w"], a["alternator_power_w"])
        assert sd.aux_work_by_name_j["electrics"] == pytest.approx(sa.aux_work_by_name_j["alternator"])
        assert abs(sd.closure_relative) < 1e-9
    # unknown to the engine controller: the same load, but not in SPN 514's share
    hidden = load_bus(write_bus(tmp_path, "hidden.toml", enabled="[]",
                                extra=EFFECT.format(name="electrics", power=2500.0, known="false")))
    h, sh = simulate(hidden, sort2)
    assert sh.fuel_g == pytest.approx(sd.fuel_g, rel=1e-9)
    assert np.all(h["aux_known_torque_nm"].to_numpy() == 0) and h["aux_torque_nm"].max() > 10
    # effects=... switches data effects like the others; None keeps them on
    off, so = simulate(data, sort2, effects=set())
    assert so.fuel_g < sd.fuel_g and "electrics_power_w" not in off.columns
    with pytest.raises(BusmapError, match="unknown effect"):
        simulate(data, sort2, effects={"electricz"})


def test_torque_table_and_power_law_effects_add_their_work(tmp_path, sort2):
    base = load_bus(write_bus(tmp_path, "base.toml", enabled="[]"))
    extra = ('\n[[effects]]\nname = "pump"\nform = "torque_table"\n'
             'parameters = { speed_rpm = [600.0, 2000.0], torque_nm = [8.0, 20.0] }\n'
             '\n[[effects]]\nname = "fan_law"\nform = "speed_power_law"\n'
             'parameters = { p0_w = 3000.0, n0_rpm = 1500.0, k = 3.0 }\n')
    bus = load_bus(write_bus(tmp_path, "two.toml", enabled="[]", extra=extra))
    _, s0 = simulate(base, sort2)
    df, s = simulate(bus, sort2)
    n = df["engine_speed_rpm"].to_numpy()
    # each step's power is the form at the previous step's engine speed (as the auxiliaries)
    n_prev = np.r_[base.engine.idle_speed_rpm, n[:-1]]
    np.testing.assert_allclose(df["pump_power_w"], np.interp(n_prev, [600, 2000], [8, 20]) * n_prev * OMEGA,
                               rtol=1e-9)
    np.testing.assert_allclose(df["fan_law_power_w"], 3000 * (n_prev / 1500) ** 3, rtol=1e-9)
    assert s.aux_work_j == pytest.approx(s.aux_work_by_name_j["pump"] + s.aux_work_by_name_j["fan_law"],
                                         rel=1e-6)
    assert s.fuel_g > s0.fuel_g and abs(s.closure_relative) < 1e-9


# ---- cycles with channels ---------------------------------------------------------------------
def test_cycle_channels_survive_csv_resample_and_repeat(tmp_path):
    t = np.array([0.0, 1.0, 2.0, 3.0])
    cycle = Cycle(t, np.array([0.0, 2.0, 4.0, 0.0]), np.zeros(4), np.array([1, 0, 0, 1], bool), "c",
                  channels={"parasitic_power_w": np.array([100.0, 200.0, np.nan, 400.0]),
                            "ambient_temp_degc": np.array([20.0, 21.0, 22.0, 23.0])})
    path = tmp_path / "c.csv"
    write_cycle_csv(cycle, path)
    assert path.read_text().splitlines()[0] == \
        "time_s,speed_km_per_h,grade_pct,parasitic_power_w,ambient_temp_degc"
    back = read_cycle_csv(path)
    np.testing.assert_allclose(back.channels["parasitic_power_w"], [100, 200, np.nan, 400])
    np.testing.assert_allclose(back.channels["ambient_temp_degc"], [20, 21, 22, 23])
    fine = back.resample(0.5)
    np.testing.assert_allclose(fine.channels["ambient_temp_degc"], np.arange(20, 23.01, 0.5))
    assert len(back.repeat(2).channels["ambient_temp_degc"]) == 7
    with pytest.raises(ValueError, match="channel x"):
        Cycle(t, np.zeros(4), np.zeros(4), np.zeros(4, bool), channels={"x": np.zeros(3)})
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,speed_km_per_h,parasitic_power_w\n0,0,1\n1,2,lots\n2,3,5\n")
    with pytest.raises(InputError, match=r"bad\.csv, line 3: not a number"):
        read_cycle_csv(bad)
    skipped = read_cycle_csv(bad, on_error="skip")
    assert skipped.rejected_rows[0][0] == 3 and len(skipped) == 2


def test_cycle_channel_effect_reads_the_cycle(tmp_path):
    t = np.arange(0.0, 60.0, 0.1)
    power = np.where(t < 30, 2000.0, 6000.0)
    cycle = Cycle(t, np.zeros_like(t), np.zeros_like(t), np.ones_like(t, bool), "idle",
                  channels={"parasitic_power_w": power})
    extra = ('\n[[effects]]\nname = "recorded"\nform = "cycle_channel"\n'
             'parameters = { channel = "parasitic_power_w" }\nknown_to_engine = true\n')
    bus = load_bus(write_bus(tmp_path, enabled="[]", extra=extra))
    df, _ = simulate(bus, cycle)
    np.testing.assert_allclose(df["recorded_power_w"], power)
    n = df["engine_speed_rpm"].to_numpy()
    np.testing.assert_allclose(df["aux_known_torque_nm"], power / (n * OMEGA), rtol=1e-9)
    with pytest.raises(BusmapError, match="no channel 'parasitic_power_w'"):
        simulate(bus, sort_cycle(1))


# ---- a recording that hides nothing, driven again -------------------------------------------
@pytest.fixture(scope="module")
def hides_nothing(tmp_path_factory):
    """city12's recording with every auxiliary known to the engine controller (SPN 514 and
    2978 include them all), decoded, and its trace with the measured channels."""
    out = tmp_path_factory.mktemp("known_all")
    rec = out / "rec"
    assert main(["--config", CONFIG, "synth", "-o", str(rec), "--minutes", "10", "--seed", "5",
                 "--known", "all", "--no-log"]) == 0
    assert main(["--config", CONFIG, "decode", str(rec / "recording.mcap"), "-o",
                 str(out / "decoded")]) == 0
    trace = out / "trace.csv"
    assert main(["--config", CONFIG, "cycle", "--from-recording", str(out / "decoded"),
                 "-o", str(trace)]) == 0
    return {"out": out, "truth": json.loads((rec / "truth.json").read_text()),
            "trace": trace, "sim": pl.read_parquet(rec / "truth_trace.parquet")}


def test_known_all_puts_every_auxiliary_into_spn_2978(hides_nothing):
    truth = hides_nothing["truth"]
    assert truth["engine"]["known_auxiliaries"] == sorted(
        ["alternator", "fan", "aircon", "air_compressor", "steering"])
    assert truth["engine"]["known_argument"] == "all"
    assert all(e["known_to_engine"] for k, e in truth["effects"].items() if k != "ambient")
    sim = hides_nothing["sim"]
    np.testing.assert_allclose(sim["aux_known_torque_nm"], sim["aux_torque_nm"], rtol=1e-6)
    cycle = read_cycle_csv(hides_nothing["trace"])
    # the recorded parasitic power is the true auxiliary power: mean over the drive within
    # 5 % (SPN 2978 has a resolution of 1 % of the reference torque, 13 N m: its rounding
    # of the steady loads at idle is a bias of a few percent)
    aux_w = sum(sim[c].to_numpy().astype(float) for c in
                ("alternator_power_w", "fan_power_w", "aircon_power_w",
                 "air_compressor_power_w", "steering_power_w"))
    assert cycle.channels["parasitic_power_w"].mean() == pytest.approx(aux_w.mean(), rel=0.05)
    assert np.nanmedian(cycle.channels["ambient_temp_degc"]) == pytest.approx(
        truth["ambient"]["temperature_degc"], abs=0.2)
    assert np.all(cycle.channels["mass_kg"] == pytest.approx(truth["vehicle"]["mass_kg"], rel=0.002))


def test_the_bus_model_reproduces_the_recorded_fuel(hides_nothing, tmp_path):
    """city12's maps with the auxiliaries replaced by the recorded parasitic power (a
    cycle_channel effect) driven on the recorded trace: total fuel within 3 % of the truth."""
    extra = ('\n[[effects]]\nname = "engine_reported_auxiliaries"\nform = "cycle_channel"\n'
             'parameters = { channel = "parasitic_power_w" }\n'
             'source = "EEC3 SPN 2978 x EC1 SPN 544 x EEC1 SPN 190"\nknown_to_engine = true\n')
    bus_file = write_bus(tmp_path, "identified.toml", enabled='["ambient"]', extra=extra)
    truth_l = hides_nothing["truth"]["totals"]["fuel_l"]
    for mode in ("forward", "backward"):
        result = tmp_path / f"{mode}.parquet"
        assert main(["--config", CONFIG, "simulate", "--bus", str(bus_file), "--cycle",
                     str(hides_nothing["trace"]), "--mode", mode, "-o", str(result)]) == 0
        summary = json.loads(result.with_suffix(".summary.json").read_text())
        assert summary["fuel_l"] == pytest.approx(truth_l, rel=0.03), mode
        assert summary["aux_work_by_name_j"]["engine_reported_auxiliaries"] > 0


def test_cycle_channel_stepper_equals_the_array_form():
    """The per-step float path of cycle_channel gives what the array form gives, sample by
    sample: measured, not available (fallback table), engine standing."""
    from simulation.effects import Effect

    n = np.array([0.0, 500.0, 900.0, 1300.0, 1800.0, 2600.0])
    chan = np.array([100.0, np.nan, 2500.0, np.nan, np.inf, 4000.0])
    effect = Effect("aux", "cycle_channel", {"channel": "p", "speed_rpm": [600.0, 2000.0],
                                             "power_w": [1000.0, 3000.0]})
    step = effect.stepper({"p": chan})
    np.testing.assert_allclose([step(i, x) for i, x in enumerate(n)],
                               effect.power_w(n, {"p": chan}), rtol=0, atol=1e-9)
    bare = Effect("aux", "cycle_channel", {"channel": "p"}).stepper({"p": chan})
    assert bare(0, 900.0) == 100.0
    with pytest.raises(BusmapError, match="not available"):
        bare(1, 900.0)


def _cycle(size: int = 400, seed: int = 4) -> dict:
    rng = np.random.default_rng(seed)
    v = np.clip(np.cumsum(rng.normal(0, 0.3, size)), 0, 20)
    return {"time_s": np.arange(size, dtype=float), "vehicle_speed_m_per_s": v,
            "acceleration_m_per_s2": np.gradient(v), "road_grade": rng.normal(0, 0.03, size),
            "ambient_temp_degc": np.where(rng.random(size) < 0.05, np.nan, 25.0),
            "fan_drive_state": (rng.random(size) < 0.3).astype(float),
            "fan_speed_rpm": rng.uniform(0, 2500, size),
            "brake_pedal_pct": np.clip(rng.normal(5, 20, size), 0, 100),
            "engine_speed_rpm": rng.uniform(600, 2200, size)}


STEPPED_EFFECTS = {
    "road_force": {"efficiency": 0.9, "constant_n": 120.0, "linear_n_s_per_m": 8.0,
                   "quadratic_n_s2_per_m2": 0.4, "inertial_mass_kg": 300.0,
                   "grade_mass_kg": 500.0, "segment_start_s": [0.0, 150.0],
                   "segment_mass_kg": [200.0, -100.0], "rolling_f": 0.008,
                   "rotating_mass_factor": 0.1},
    "gated_power": {"power_w": 900.0, "channel": "vehicle_speed_m_per_s", "high": 0.5},
    "aircon_cycling": {"power_w": 6000.0, "full_power_rpm": 1500.0,
                       "duty_ambient_degc": [15.0, 35.0], "duty": [0.1, 0.9],
                       "period_s": 60.0, "phase_s": 7.0},
    "fan_cubic": {"power_w": 8000.0, "n0_rpm": 2000.0, "engage_channel": "fan_drive_state"},
    "air_compressor_governor": {"loaded_power_w": 4000.0, "ref_rpm": 1800.0,
                                "unloaded_power_w": 500.0, "band_bar": 0.8,
                                "use_bar_per_application": 0.3, "leak_bar_per_s": 0.001,
                                "refill_bar_per_rev": 0.0004},
}


@pytest.mark.parametrize("form", sorted(STEPPED_EFFECTS) + ["fan_cubic/speed", "fan_cubic/sort"])
def test_per_step_path_equals_the_array_form(form):
    """Each form's per-step path (the simulation's loop) gives what its array form gives,
    step by step, at engine speeds from standing to rated."""
    from simulation.effects import FORMS, Effect

    name, _, variant = form.partition("/")
    params = dict(STEPPED_EFFECTS[name])
    channels = _cycle()
    if variant == "speed":
        params["speed_channel"] = "fan_speed_rpm"
    if variant == "sort":  # a cycle without the fan's channels: the fitted default share
        params.update(default_engaged_share=0.4, default_speed_ratio=1.2)
        channels = {k: v for k, v in channels.items() if not k.startswith("fan_")}
    assert FORMS[name].stepper is not None, f"{name} has no per-step path"
    n = np.random.default_rng(8).uniform(0, 2600, len(channels["time_s"]))
    n[::17] = 0.0
    effect = Effect("e", name, params)
    step = effect.stepper(channels)
    want = effect.power_w(n, channels)
    assert np.abs(want).max() > 100.0  # the case exercises the form
    np.testing.assert_allclose([step(i, x) for i, x in enumerate(n)], want, rtol=1e-12,
                               atol=1e-9)
