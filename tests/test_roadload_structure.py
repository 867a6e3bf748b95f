"""The road-load stage's force balance (identification/roadload_structure.py): road load,
rotating mass and driveline efficiency kept apart from a load at the crank the engine
controller does not report (issue 18, item 3).

Units first, on rows built from the model itself with known truth (no recording): the
fit recovers A, B, C, e, each gear's η and H(n) with a hidden crank load, a fit without
the crank terms does not (so the structure is what keeps them apart), a load cycling on
and off is found and kept out, and without VW the force balance tells m/η only.

Then two 40-minute drives of truth buses whose auxiliaries the engine controller partly
hides (``--known alternator,steering,air_compressor``: the fan and the A/C are in SPN 513
but not in SPN 514/2978), each a copy of tests/test_roadload.py's bus with a fan that runs
(it engages at 80 °C, and the coolant stays above that) — the case where matching the
recorded fuel put the hidden load into the road load (issue 18):

* city12 (VW sent, 20 °C: the A/C on ~12 % of the time), seed 11;
* artic18 (no VW, 27 °C: the A/C on ~50 % of the time), seed 12.

Both through ``busmap run --dem`` (tests/runcache.py). Tolerances are the issue's: the
road-load force at 20, 40 and 60 km/h within 5 % (and inside the stage's own 95 %
intervals), each gear's driveline efficiency within 2 %, the mass within 3 %. The
known-all drives of tests/test_roadload.py (the same cache entries) add the efficiency
claims there.
"""
from __future__ import annotations

import json
import math
import re
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest
import runcache
from test_roadload import (BUSES_UNDER_TEST, G, recipe as known_all_recipe, truth_bus_text,
                           truth_force_n)

from acquisition.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
BUSMAP = str(ROOT / ".venv" / "bin" / "busmap")
SPEEDS_KM_PER_H = (20.0, 40.0, 60.0)
#: The fan engages at 80 °C and leaves at 70 °C: it runs the whole drive.
FAN_ON = {"on_k": 353.15, "off_k": 343.15}
#: name: (truth bus, synth options): test_roadload's bus with the fan on, fan and A/C hidden.
HIDDEN = {
    "city12": ("city12.toml", ["--seed", "11", "--known", "alternator,steering,air_compressor"]),
    "artic18": ("artic18.toml", ["--seed", "12", "--omit", "VW",
                                 "--known", "alternator,air_compressor"]),
}


def cfg() -> dict:
    return Settings.load(None).section("identification.roadload")


# ---------------------------------------------------------------------------- rows of the model
TRUTH = {"mass_kg": 16000.0, "e": 0.10, "abc": (1000.0, 30.0, 5.5),
         "q_per_m": {1: 20.0, 2: 14.0, 3: 10.0}, "eta": {1: 0.93, 2: 0.95, 3: 0.94},
         "speeds_m_per_s": {1: (3.0, 8.0), 2: (5.0, 11.0), 3: (8.0, 15.0)},
         "crank": (5.0, 15.0)}   # H(n) = 5 + 15 (n/1000 rpm)² N m: a fan-like hidden load


def crank_truth_nm(n_rpm):
    h0, h2 = TRUTH["crank"]
    return h0 + h2 * (np.asarray(n_rpm) / 1000.0) ** 2


def model_rows(seed: int = 0, minutes: float = 60.0, crank: bool = True,
               cycling: tuple[float, float, float] | None = None, mass_known: bool = True
               ) -> tuple[dict, np.ndarray]:
    """Samples as :func:`identification.roadload_structure.samples` gives them, made from
    the model with the truth above: blocks of 20 s standing in neutral, then 15-20 s in
    each gear (speeds overlapping from gear to gear, random acceleration and grade), some
    fuel-cut and neutral-coasting rows; torque noise 2 N m (1 N m standing). ``cycling``:
    (torque N m, on s, period s) of a load switching on and off. Returns the samples and
    the cycling load's true state."""
    from identification.roadload_structure import DRAG, IDLE, NEUTRAL, TRACTION

    rng = np.random.default_rng(seed)
    dt, n_total = 0.1, int(minutes * 600)
    t = np.arange(n_total) * dt
    kind = np.full(n_total, -1)
    gear = np.zeros(n_total)
    v = np.zeros(n_total)
    block = (t // 80).astype(int)
    phase = t % 80
    kind[phase < 20] = IDLE
    for g, (lo, hi) in zip((1, 2, 3), ((20, 37), (37, 57), (57, 80))):
        sel = (phase >= lo) & (phase < hi)
        kind[sel] = TRACTION
        gear[sel] = g
        vmin, vmax = TRUTH["speeds_m_per_s"][g]
        level = rng.uniform(vmin, vmax, int(block[sel].max()) + 1)[block[sel]]
        v[sel] = level + 0.3 * np.sin(phase[sel])
    a = rng.uniform(0.0, 0.7, n_total)
    grade = 0.03 * np.sin(t / 40.0) + 0.01 * np.sin(t / 7.0)
    drag = (kind == TRACTION) & (rng.uniform(size=n_total) < 0.05)
    kind[drag] = DRAG
    a[drag] = -rng.uniform(0.3, 0.6, int(drag.sum()))
    coast = (kind == TRACTION) & (rng.uniform(size=n_total) < 0.03)
    kind[coast], gear[coast] = NEUTRAL, 0
    m, e = TRUTH["mass_kg"], TRUTH["e"]
    a0, b0, c0 = TRUTH["abc"]
    force = m * (1 + e) * a + m * G * grade + a0 + b0 * v + c0 * v * v
    a[coast] = -(m * G * grade[coast] + a0 + b0 * v[coast] + c0 * v[coast] ** 2) / (m * (1 + e))
    gi = gear.astype(int)
    q = np.array([np.nan, *TRUTH["q_per_m"].values()])[gi]
    eta = np.array([1.0, *TRUTH["eta"].values()])[gi]
    n = np.where(kind == IDLE, 650.0 + rng.normal(0, 5, n_total), v * q * 60 / (2 * np.pi))
    n = np.where(kind == NEUTRAL, 650.0, n)
    hidden = crank_truth_nm(n) if crank else np.zeros(n_total)
    state = np.zeros(n_total)
    if cycling is not None:
        step, on_s, period_s = cycling
        state = ((t + 13.0) % period_s < on_s).astype(float)
        hidden = hidden + step * state
    torque = np.select([kind == TRACTION, kind == DRAG, kind == IDLE],
                       [force / (eta * q), force * eta / q, np.zeros(n_total)], np.nan) + hidden
    torque = torque + rng.normal(0, 1.0, n_total) * np.where(kind == IDLE, 1.0, 2.0)
    keep = (kind != TRACTION) | (force > 300)
    kind[~keep] = -1
    s = {"t": t, "window": 1, "window_idle": 1, "v": v, "a": a, "n": n, "torque": torque,
         "gear": gear, "q": q, "mass": np.full(n_total, m) if mass_known else np.ones(n_total),
         "mass_known": mass_known, "kind": kind, "sin_reg": grade, "sin_inst": None}
    return s, state


def fit_rows(s: dict, exponents=(0.0, 2.0), eta_assumed: float = 0.94, short: dict | None = None,
             rounds: int = 2):
    from identification.roadload_structure import fit_structure

    c = {**cfg(), "crank_load_exponents": list(exponents), "cycling_rounds": rounds}
    return fit_structure(s, c, eta_assumed, None, short)


def force_errors(fit) -> dict:
    a0, b0, c0 = TRUTH["abc"]
    out = {}
    for kmh in SPEEDS_KM_PER_H:
        v = kmh / 3.6
        out[kmh] = float(fit.road_force_n(v)) / (a0 + b0 * v + c0 * v * v) - 1
    return out


def test_force_balance_recovers_road_load_efficiency_and_crank_load():
    """Traction, fuel-cut, coasting and standing rows of the model with a hidden fan-like
    crank load: R(v) within 1 %, e within 0.005, each gear's η within 0.3 %, H(n) within
    1 N m (torque noise 2 N m)."""
    s, _ = model_rows()
    fit, _ = fit_rows(s)
    assert all(abs(x) < 0.01 for x in force_errors(fit).values()), force_errors(fit)
    assert fit.rotating_mass_factor() == pytest.approx(TRUTH["e"], abs=0.005)
    for g, eta in TRUTH["eta"].items():
        assert fit.eta_gear()[g] == pytest.approx(eta, rel=0.003), (g, fit.eta_gear())
    for n in (650.0, 1000.0, 1300.0, 1600.0):
        assert float(fit.crank_load_nm(n)[0]) == pytest.approx(float(crank_truth_nm(n)), abs=1.0)
    assert fit.n_["fuel_cut_locked"] > 0 and fit.n_["coasting_neutral"] > 0


def test_a_hidden_crank_load_goes_into_a_fit_without_its_terms():
    """The same rows fitted without the crank-load terms (as matching the fuel does): the
    hidden load turns up in the road load, at 20 km/h by more than 10 %."""
    s, _ = model_rows()
    fit, _ = fit_rows(s, exponents=())
    assert abs(force_errors(fit)[20.0]) > 0.10, force_errors(fit)


def test_a_cycling_load_is_found_and_kept_out_of_the_road_load():
    """A 70 N m load on 25 s of every 60 s (an A/C clutch at ~40 % duty, above what robust
    weights can take as outliers): found from the standing rows' two levels, its state at
    ≥ 97 % of the samples, its torque within 5 %, and the road load within 1.5 %. Without
    looking for it (cycling_rounds = 0) the standing rows scatter over both levels (their
    robust scale ≥ 10× larger) and the road load is at least 3× further off (measured:
    0.4 % with the state, 3.1 % without, at 40 km/h)."""
    s, state = model_rows(cycling=(70.0, 25.0, 60.0))
    fit, found = fit_rows(s, short=s)
    assert found["state"] is not None, found
    assert np.mean(found["state"] == state) >= 0.97
    assert fit.cycling_step_nm() == pytest.approx(70.0, rel=0.05)
    worst = max(abs(x) for x in force_errors(fit).values())
    assert worst < 0.015, force_errors(fit)
    blind, none = fit_rows(s, short=s, rounds=0)
    assert none["state"] is None
    assert blind.scales_["idle"] > 10 * fit.scales_["idle"]
    assert max(abs(x) for x in force_errors(blind).values()) > 3 * worst, force_errors(blind)


def test_without_the_mass_only_m_over_eta_is_told():
    """Without VW the mass is a coefficient: m = c₁ η with η held. With η held at the
    rows' own (traction-weighted) value the mass comes out within 1 %; held 3 % high, the
    mass is 3 % high too — the two cannot be told apart."""
    from identification.roadload_structure import TRACTION

    s, _ = model_rows(mass_known=False)
    gears = s["gear"][s["kind"] == TRACTION].astype(int)
    eta = 1 / np.mean([1 / TRUTH["eta"][g] for g in gears])
    fit, _ = fit_rows(s, eta_assumed=eta)
    assert not fit.eta_estimated_
    assert fit.mass_kg() == pytest.approx(TRUTH["mass_kg"], rel=0.01)
    high, _ = fit_rows(s, eta_assumed=eta * 1.03)
    assert high.mass_kg() / fit.mass_kg() == pytest.approx(1.03, rel=0.002)


def test_viterbi_finds_an_on_off_state():
    from identification.roadload_structure import viterbi_on_off

    rng = np.random.default_rng(1)
    t = np.arange(6000) * 0.1
    state = ((t % 45) < 12).astype(int)
    resid = 50.0 * state + rng.normal(0, 8.0, len(t))
    used = rng.uniform(size=len(t)) < 0.7       # rows missing between them carry the state
    found = viterbi_on_off(t, used, resid, np.full(len(t), 8.0), 50.0, 10.0)
    assert np.mean(found == state) > 0.99


def test_two_level_split():
    from identification.roadload_structure import two_level_split

    rng = np.random.default_rng(2)
    x = np.r_[rng.normal(3.0, 1.0, 700), rng.normal(60.0, 1.0, 300)]
    low, high, share = two_level_split(x, 0.05)
    assert (low, high, share) == (pytest.approx(3.0, abs=0.2), pytest.approx(60.0, abs=0.2),
                                  pytest.approx(0.3, abs=0.01))
    assert two_level_split(rng.normal(0, 1, 1000), 0.05) is not None  # noise splits too ...
    spike = np.r_[rng.normal(0, 1, 990), [40.0] * 10]
    assert two_level_split(spike, 0.05) is None  # ... a rare spike does not


def test_pitch_acceleration_share():
    """A pitch that reads θ + 0.7 a/g (an inclinometer) against a DEM grade with its own
    smooth error: k within 0.02."""
    from identification.roadload_structure import pitch_acceleration_share

    rng = np.random.default_rng(3)
    t = np.arange(20000) * 0.1
    theta = 0.03 * np.sin(t / 30.0)
    a = 0.5 * np.sin(t / 5.0) + rng.normal(0, 0.05, len(t))
    pitch = theta + 0.7 * a / G + rng.normal(0, 0.002, len(t))
    dem = theta + 0.002 * np.sin(t / 11.0)
    k = pitch_acceleration_share(pitch, dem, a, np.ones(len(t), bool))
    assert k == pytest.approx(0.7, abs=0.02)


def test_update_bus_toml_sets_the_gear_efficiencies(tmp_path):
    from identification.roadload import update_bus_toml

    path = tmp_path / "bus.toml"
    path.write_text('[gearbox]\nratios = [3.0, 1.5]\nefficiencies = [0.96, 0.96]\n\n'
                    '[provenance]\n"gearbox.efficiencies" = "assumed: x"\n')
    update_bus_toml(path, {"efficiencies": [0.97, 0.985]}, {"efficiencies": "identified: y"},
                    "gearbox")
    data = tomllib.loads(path.read_text())
    assert data["gearbox"]["efficiencies"] == [0.97, 0.985]
    assert data["provenance"]["gearbox.efficiencies"] == "identified: y"


# ---------------------------------------------------------------------------- 40-minute drives
def hidden_recipe(label: str) -> runcache.Recipe:
    name, options = HIDDEN[label]
    changes = {**BUSES_UNDER_TEST[label][1], **FAN_ON}
    return runcache.synth_recipe(
        f"roadload-hidden-{label}", "--bus", f"{{out}}/{name}", "--minutes", 40, *options,
        rec="rec", run="out", run_args=("--dem", "{out}/rec"),
        files={name: truth_bus_text(name, changes)})


@pytest.fixture(scope="module")
def hidden(run_cache):
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2) as pool:
        folders = dict(zip(HIDDEN, pool.map(lambda k: run_cache.get(hidden_recipe(k)), HIDDEN)))
    return {k: _run(f) for k, f in folders.items()}


@pytest.fixture(scope="module")
def known_all(run_cache):
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2) as pool:
        folders = dict(zip(BUSES_UNDER_TEST, pool.map(
            lambda k: run_cache.get(known_all_recipe(k)), BUSES_UNDER_TEST)))
    return {k: _run(f) for k, f in folders.items()}


def _run(folder: Path) -> dict:
    out = folder / "out"
    return {"folder": folder, "out": out,
            "doc": json.loads((out / "roadload" / "roadload.json").read_text()),
            "truth": json.loads((folder / "rec" / "truth.json").read_text()),
            "bus": tomllib.loads((out / "bus.toml").read_text())}


@pytest.mark.parametrize("label", list(HIDDEN))
def test_hidden_fan_does_not_bias_the_road_load(hidden, label):
    """The road-load force at 20, 40, 60 km/h within 5 % of the truth bus's, inside the
    stage's 95 % intervals, with the fan and the A/C hidden from SPN 514/2978."""
    run = hidden[label]
    ident = run["doc"]["identified"]
    assert ident["estimator"] == "force_balance"
    for row in ident["road_load_force_n"]:
        truth = truth_force_n(run["truth"], row["speed_km_per_h"] / 3.6)
        assert row["force_n"] == pytest.approx(truth, rel=0.05), (row, truth)
        assert row["ci_n"][0] <= truth <= row["ci_n"][1], (row, truth)


def _truth_gear_eta(truth: dict) -> list[float]:
    v = truth["vehicle"]
    return [e * v["axle_efficiency"] for e in v["gear_efficiencies"]]


def test_hidden_fan_efficiency_per_gear_within_2_percent(hidden):
    """VW sent: every gear with its own factor within 2 % of gear × axle efficiency, at
    least three of them; bus.toml carries them (÷ the assumed axle efficiency)."""
    run = hidden["city12"]
    part = run["doc"]["identified"]["road_load"]
    assert part["driveline_efficiency_identified"]
    per = part["driveline_efficiency_per_gear"]
    truth = _truth_gear_eta(run["truth"])
    assert len(per) >= 3
    for g, row in per.items():
        assert row["value"] == pytest.approx(truth[int(g) - 1], rel=0.02), (g, row)
    axle = run["bus"]["gearbox"]["axle_efficiency"]
    for g, row in per.items():
        assert run["bus"]["gearbox"]["efficiencies"][int(g) - 1] * axle == pytest.approx(
            min(row["value"], axle), rel=1e-5)
    assert run["bus"]["provenance"]["gearbox.efficiencies"].startswith(
        "identified: roadload.json road_load")


def test_known_all_efficiency_per_gear_within_2_percent(known_all):
    """tests/test_roadload.py's city12 drive (nothing hidden, VW): each gear within 2 %."""
    run = known_all["city12"]
    per = run["doc"]["identified"]["road_load"]["driveline_efficiency_per_gear"]
    truth = _truth_gear_eta(run["truth"])
    assert len(per) >= 3
    for g, row in per.items():
        assert row["value"] == pytest.approx(truth[int(g) - 1], rel=0.02), (g, row)


@pytest.mark.parametrize("runs", ["hidden", "known_all"])
def test_without_vw_eta_is_held_and_said(request, runs):
    """artic18 without VW: the mass within 3 % from the force balance, η held at the bus
    file's (the gear efficiencies stay assumed in bus.toml), and the JSON says why."""
    run = request.getfixturevalue(runs)["artic18"]
    ident = run["doc"]["identified"]
    assert ident["mass_kg"]["value"] == pytest.approx(run["truth"]["vehicle"]["mass_kg"], rel=0.03)
    assert ident["mass_kg"]["source"].startswith("force balance")
    assert not ident["road_load"]["driveline_efficiency_identified"]
    assert run["bus"]["provenance"]["gearbox.efficiencies"].startswith("assumed:")
    said = " ".join(ident["cannot_tell_apart"])
    assert "the driveline efficiency η cannot be told on this drive" in said
    assert "m/η" in said


@pytest.mark.parametrize("label", list(HIDDEN))
def test_the_hidden_load_is_found_at_the_crank(hidden, label):
    """The A/C cycling on and off is found (its torque within 15 % of the truth's P/ω below
    full-power speed), and the steady crank load at 1300 rpm within 30 % of the fan's
    torque there (affinity law of the truth bus's fan, always engaged)."""
    run = hidden[label]
    crank = run["doc"]["identified"]["road_load"]["crank_load"]
    aux = run["truth"]["auxiliaries"]
    ac = aux["aircon"]
    ac_torque = ac["max_power_w"] / (ac["full_power_engine_rpm"] * 2 * math.pi / 60)
    assert crank["cycling"]["found"], crank["cycling"]
    assert crank["cycling"]["torque_on_nm"] == pytest.approx(ac_torque, rel=0.15)
    fan = aux["fan"]
    n = 1300.0
    fan_rpm = min(n * fan["drive_ratio"], fan["rated_fan_speed_rpm"])
    fan_w = fan["rated_power_w"] * (fan_rpm / fan["rated_fan_speed_rpm"]) ** 3
    fan_nm = fan_w / (n * 2 * math.pi / 60)
    at = {r["speed_rpm"]: r["torque_nm"] for r in crank["at_speed"]}
    assert at[n] == pytest.approx(fan_nm, rel=0.30), (at, fan_nm)


@pytest.mark.parametrize("label", list(HIDDEN))
def test_the_fuel_check_shows_the_hidden_load(hidden, label):
    """The bus model with the identified road load alone burns less than the bus (the
    hidden load is not in it, by more than 2 % of the fuel); with the identified crank load
    added it is within 2 % of the recorded fuel."""
    check = hidden[label]["doc"]["identified"]["fuel_fit"]
    assert check["fuel_final_diff_pct"] < -2.0, check["simulated"]
    assert abs(check["fuel_final_diff_with_crank_load_pct"]) < 2.0, check["simulated"]


@pytest.mark.parametrize("label", list(HIDDEN))
def test_bus_toml_carries_the_force_balance(hidden, label):
    run = hidden[label]
    part, bus = run["doc"]["identified"]["road_load"], run["bus"]
    for key in ("f", "k_s_per_m", "w_s2_per_m2", "rotating_mass_factor"):
        assert bus["vehicle"][key] == pytest.approx(part[key], rel=1e-9, abs=1e-15)
        prov = bus["provenance"][f"vehicle.{key}"]
        assert prov.startswith("identified: roadload.json road_load (force balance")
        assert "SPN 513" in prov and "SPN 544" in prov
    assert bus["provenance"]["vehicle.cd"].startswith("assumed:")


def test_matching_the_fuel_puts_the_hidden_load_into_the_road_load(hidden, tmp_path):
    """The contrast: the same city12 run folder with ``estimator = "cumulative_fuel"``
    (seed 002 §2.3 as the estimator) — the road-load force at 20 km/h more than 10 % off
    the truth, where the force balance is within 5 % (above)."""
    run = hidden["city12"]
    work = runcache.copy(run["out"], tmp_path / "out", ignore=("decoded", "points", "outliers"))
    text = (ROOT / "pipeline.toml").read_text(encoding="utf-8")
    text, n = re.subn(r'(?m)^estimator = "force_balance"', 'estimator = "cumulative_fuel"', text)
    assert n == 1
    (tmp_path / "pipeline.toml").write_text(text, encoding="utf-8")
    res = subprocess.run([BUSMAP, "--config", str(tmp_path / "pipeline.toml"), "roadload",
                          str(work), "--quiet"], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads((work / "roadload" / "roadload.json").read_text())
    assert doc["identified"]["estimator"] == "cumulative_fuel"
    row = doc["identified"]["road_load_force_n"][0]
    assert abs(row["force_n"] / truth_force_n(run["truth"], row["speed_km_per_h"] / 3.6) - 1) > 0.10


def test_rank_when_every_refit_failed():
    """Bootstrap draws that are all NaN (a drive too short for any refit) determine none
    of f, k, w: rank 0, all three held, never an internal error."""
    from identification.roadload import _rank

    rank, cond, held = _rank(np.full((50, 3), np.nan), 0.002)
    assert rank == 0 and np.isnan(cond) and len(held) == 3


@pytest.mark.parametrize("upper, refused", [(-6.3, True), (-4.0, False), (3.0, False)])
def test_a_negative_crank_load_refuses_the_coupled_values(upper, refused):
    """A crank load whose interval lies below [identification.roadload] crank_load_min_nm
    (-5 N m) at a reported speed is impossible (an engine-side load absorbs power): f, k,
    w, e and η of that fit are not written, with the reason."""
    from identification.roadload import implausible

    cfg = {"f_min": 0.0, "f_max": 0.05, "rotating_mass_factor_bounds": [0.0, 0.5],
           "driveline_efficiency_bounds": [0.8, 1.0], "crank_load_min_nm": -5.0}
    part = {"f": 0.02, "rotating_mass_factor": 0.08, "driveline_efficiency": 0.94,
            "driveline_efficiency_identified": True, "driveline_efficiency_per_gear": {},
            "grade": {"source": "pitch"},
            "crank_load": {"at_speed": [
                {"speed_rpm": 700.0, "torque_nm": upper - 10, "ci_nm": [upper - 20, upper]},
                {"speed_rpm": 1900.0, "torque_nm": 30.0, "ci_nm": [10.0, 50.0]}]}}
    out = implausible(part, cfg)
    if refused:
        assert set(out) == {"road_load", "rotating_mass_factor", "driveline_efficiency"}
        assert "crank load H(n) is negative" in out["road_load"] and "700 rpm" in out["road_load"]
    else:
        assert out == {}
