"""EC1 treated by its definition (issue 18, item 4; identification/torque.py).

J1939-71 defines EC1's torque-curve points (PGN 65251, SPN 539-543) as indicated torque, the
basis of SPN 513; many ECUs send the bare engine's brake full load instead. The torque stage
decides the basis from the full-pedal bins (else ``[identification.torque] ec1_basis``),
converts an indicated EC1 with the friction curve (SPN 514 - SPN 2978), extrapolates the
full-load curve with the converted EC1 (not an EC1 scaled to the measured level), and
refuses an impossible EC1 by name.

Against the truth: the synthetic bus's ``[synth] ec1_basis`` / ``ec1_override``
(simulation/synth.py ec1_values) on a copy of city12 in tmp_path, 15-minute drives; and
hand-built aligned tables with full-pedal samples in one narrow speed band.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from acquisition.errors import InputError
from acquisition.settings import Settings
from identification import torque
from simulation import synth
from simulation.bus import load_bus
from simulation.maps import read_vfld

REPO = Path(__file__).resolve().parents[1]
BUSES = REPO / "simulation" / "buses"
CFG = Settings.load(REPO / "pipeline.toml").section("identification.torque")
TRUTH = read_vfld(BUSES / "city12" / "engine.vfld")
REF_NM = 1300.0                                    # city12's SPN 544 (its full-load maximum)
T_MAX = float(TRUTH.full_load_torque_nm.max())
#: The EC1 points of city12 (simulation/synth.py ec1_values): idle, 3, 4, 5, 2.
SPEEDS = {"idle": 600.0, "point3": 1100.0, "point4": 1750.0, "point5": 2100.0, "point2": 2350.0}
NEGATIVE = ("idle_torque_pct = -5, point2_torque_pct = -20, point3_torque_pct = -10, "
            "point4_torque_pct = -10, point5_torque_pct = -12")


def busmap(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "acquisition.cli", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True)


def bus_copy(folder: Path, synth_table: str) -> Path:
    """city12.toml with ``[synth]`` ``synth_table`` beside a copy of its maps in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copytree(BUSES / "city12", folder / "city12", dirs_exist_ok=True)
    text = (BUSES / "city12.toml").read_text()
    assert "[synth]" not in text  # the table below is the bus's only [synth]
    path = folder / "city12.toml"
    path.write_text(text + f"\n[synth]\n{synth_table}\n")
    return path


def friction_fit(motoring: dict, speed: float) -> float:
    """The stage's friction at ``speed`` as the EC1 conversion extends it: −motoring within
    its supported speeds, the tangent at the end beyond (never falling)."""
    g, m = np.array(motoring["speed_rpm"]), -np.array(motoring["torque_nm"])
    lo, hi = motoring["supported_rpm"]
    if speed > hi:
        f_hi = float(np.interp(hi, g, m))
        slope = max(0.0, (f_hi - float(np.interp(hi - 50, g, m))) / 50)
        return f_hi + slope * (speed - hi)
    return float(np.interp(max(speed, lo), g, m))


def full_load_truth(speed) -> np.ndarray:
    return np.interp(speed, TRUTH.speed_rpm, TRUTH.full_load_torque_nm)


def friction_truth(speed) -> np.ndarray:
    return -np.interp(speed, TRUTH.speed_rpm, TRUTH.motoring_torque_nm)


# ---- synth: the basis and the override ---------------------------------------------------------
def test_synth_indicated_ec1_is_full_load_plus_friction(tmp_path):
    brake = synth.ec1_values(load_bus(BUSES / "city12.toml"))
    ind = synth.ec1_values(load_bus(bus_copy(tmp_path, 'ec1_basis = "indicated"')))
    for key, n in SPEEDS.items():
        assert brake[f"{key}_speed_rpm"] == ind[f"{key}_speed_rpm"] == n
        expect = (full_load_truth(n) + friction_truth(n)) / REF_NM * 100.0
        assert ind[f"{key}_torque_pct"] == pytest.approx(expect, abs=1e-9), key
        if key != "point2":
            assert brake[f"{key}_torque_pct"] == pytest.approx(full_load_truth(n) / REF_NM * 100)
    assert brake["point2_torque_pct"] == 0.0 and ind["point2_torque_pct"] > 10  # friction at high idle
    assert ind["reference_engine_torque_nm"] == brake["reference_engine_torque_nm"] == REF_NM


def test_synth_ec1_override_and_bad_keys(tmp_path):
    values = synth.ec1_values(load_bus(bus_copy(tmp_path / "a", f"ec1_override = {{{NEGATIVE}}}")))
    assert values["point3_torque_pct"] == -10 and values["idle_torque_pct"] == -5
    assert values["point3_speed_rpm"] == SPEEDS["point3"]  # what it does not name stays
    for table, words in (('ec1_basis = "net"', "ec1_basis"),
                         ("ec1_override = {point9_torque_pct = 1}", "unknown EC1 field"),
                         ('ec1_override = {point3_torque_pct = "x"}', "must be a number")):
        with pytest.raises(InputError, match=words):
            load_bus(bus_copy(tmp_path / "b", table))


# ---- refusal rules -----------------------------------------------------------------------------
def points(**pct) -> list[dict]:
    pct = {"idle": 50.0, "point3": 100.0, "point4": 100.0, "point5": 84.0, "point2": 0.0, **pct}
    ec1 = {}
    for key, n in SPEEDS.items():
        ec1[f"{key}_speed_rpm"], ec1[f"{key}_torque_pct"] = n, pct[key]
    return torque.ec1_points(ec1)


def test_refusal_rules():
    assert torque.ec1_refusal(points()) is None
    why = torque.ec1_refusal(points(point3=-10.0))
    assert why.startswith("EC1 refused:") and "point 3 torque \u221210 % is negative" in why
    assert "point 4 torque is 0 %" in torque.ec1_refusal(points(point4=0.0))
    assert torque.ec1_refusal(points(point2=0.0)) is None  # 0 % at high idle (brake basis)
    shuffled = points()
    shuffled[2]["speed_rpm"] = 1000.0  # point 4 below point 3
    assert "point 4 at 1000 rpm is not above point 3 at 1100 rpm" in torque.ec1_refusal(shuffled)
    equal = points()
    equal[2]["speed_rpm"] = 1100.0  # point 4 = point 3: not increasing
    assert "point 4" in torque.ec1_refusal(equal)
    kick_in = points()
    kick_in[4]["speed_rpm"] = kick_in[3]["speed_rpm"]  # point 5 = point 2 is allowed
    assert torque.ec1_refusal(kick_in) is None
    assert "2 torque-curve point(s)" in torque.ec1_refusal(points()[:2])
    # read_ec1 names the reason, ec1_curve gives nothing to use
    meta = {"reference_torque_nm": {"value": REF_NM},
            "ec1": {f"{k}_{f}": v for p in points(point5=-3.0)
                    for k, f, v in ((p["key"], "speed_rpm", p["speed_rpm"]),
                                    (p["key"], "torque_pct", p["torque_pct"]))}}
    curve, why = torque.read_ec1(meta)
    assert curve is None and "point 5 torque \u22123 % is negative" in why
    assert torque.ec1_curve(meta["ec1"], REF_NM) is None


# ---- hand-built aligned tables -----------------------------------------------------------------
def table(band=(1175.0, 1280.0), seed=0) -> pl.DataFrame:
    """10 Hz-like samples of city12's bare engine: part load over 600-2300 rpm (up to 85 % of
    full load), full pedal only in ``band`` at the true full load; friction (SPN 514 - 2978)
    the truth's with noise."""
    rng = np.random.default_rng(seed)
    n_part = rng.uniform(600, 2300, 30000)
    t_part = rng.uniform(-friction_truth(n_part), 0.85 * full_load_truth(n_part))
    n_full = rng.uniform(*band, 800)
    t_full = full_load_truth(n_full) + rng.normal(0, 4, n_full.size)
    n = np.concatenate([n_part, n_full])
    return pl.DataFrame({
        "engine_speed_rpm": n, "engine_map_torque_nm": np.concatenate([t_part, t_full]),
        "accelerator_pedal_pct": np.concatenate([rng.uniform(0, 90, n_part.size),
                                                 np.full(n_full.size, 100.0)]),
        "engine_torque_mode": np.ones(n.size), "shift_in_process": np.zeros(n.size),
        "engine_friction_torque_nm": friction_truth(n) + rng.normal(0, 1.0, n.size),
        "coolant_temp_degc": np.full(n.size, 85.0), "reference_torque_nm": np.full(n.size, REF_NM)})


def meta_for(basis: str, **override) -> dict:
    """aligned.json's EC1 as city12's ECU would send it on ``basis``, in SPN 539-543's 1 % steps."""
    ec1 = {}
    for key, n in SPEEDS.items():
        brake = 0.0 if key == "point2" else full_load_truth(n)
        pct = (brake + (friction_truth(n) if basis == "indicated" else 0.0)) / REF_NM * 100.0
        ec1[f"{key}_speed_rpm"], ec1[f"{key}_torque_pct"] = n, float(np.round(pct))
    ec1.update(override)
    return {"reference_torque_nm": {"value": REF_NM}, "ec1": ec1}


def identify(df: pl.DataFrame, meta: dict, **cfg) -> tuple[dict, dict, list]:
    fit, _, why = torque.fit_friction(df, CFG)
    assert fit is not None, why
    friction = torque.conversion_friction(fit, fit.supported_rpm)
    return torque.full_load(df, meta, {**CFG, **cfg}, 0.5, friction, "test")


@pytest.mark.parametrize("basis", ["indicated", "brake"])
def test_narrow_band_extrapolated_by_the_converted_ec1(basis):
    df = table()
    fl, counts, nid = identify(df, meta_for(basis))
    assert not nid
    assert fl["ec1"]["basis"] == basis and fl["ec1"]["refused"] is None
    assert basis in fl["ec1"]["decision"] and "full-pedal bins" in fl["ec1"]["decision"]
    other = "brake" if basis == "indicated" else "indicated"
    # the wrong basis misses the bins by the friction, 6.5-8 % of SPN 544 at 1175-1280 rpm
    assert abs(fl["ec1"]["evidence"][basis]["deviation_pct"]) < 1.5
    assert 5.5 < abs(fl["ec1"]["evidence"][other]["deviation_pct"]) < 9.0
    g, t, ex = (np.array(fl[k]) for k in ("speed_rpm", "torque_nm", "extrapolated"))
    lo, hi = fl["supported_rpm"]
    assert 1150 <= lo and hi <= 1300  # only the band is measured ...
    assert g[0] == SPEEDS["idle"] and g[-1] == SPEEDS["point2"] and ex.sum() > 0.9 * len(g)
    true = full_load_truth(g)
    # ... and the rest is EC1 on the map axis: within 3 % up to rated (the linear
    # interpolation between EC1's 5 points costs up to 2.5 % at 800 rpm), within 3 % of the
    # maximum torque in the governor's fall to high idle (scaling the indicated EC1 to the
    # band instead gave +112 N m at 2300 rpm)
    rated = g <= SPEEDS["point5"]
    assert np.max(np.abs(t[rated] / true[rated] - 1)) <= 0.03
    assert np.max(np.abs(t - true)) <= 0.03 * T_MAX
    # the full-load mask with the converted curve does not take part load for full load
    assert counts["used"] < 2 * 800


def test_no_full_pedal_bins_takes_the_setting():
    df = table().filter(pl.col("accelerator_pedal_pct") < 98)
    meta = meta_for("indicated")
    fl, _, nid = identify(df, meta)
    assert fl["ec1"]["basis"] == "indicated" and "J1939-71" in fl["ec1"]["decision"]
    assert fl["supported_rpm"] is None and all(fl["extrapolated"])
    assert np.max(np.abs(np.array(fl["torque_nm"]) - full_load_truth(fl["speed_rpm"]))) <= 0.03 * T_MAX
    assert any(x["what"] == "measured full-load curve" for x in nid)
    fl_b, _, _ = identify(df, meta_for("brake"), ec1_basis="brake")
    assert fl_b["ec1"]["basis"] == "brake" and "setting" in fl_b["ec1"]["decision"]
    # auto on a brake EC1 without full-pedal bins: J1939-71's indicated, unless the samples
    # exceed it: here the part load near high idle lies above the indicated reading minus
    # friction, so that reading is ruled out ...
    fl_a, _, _ = identify(df, meta_for("brake"))
    assert fl_a["ec1"]["basis"] == "brake" and "indicated ruled out" in fl_a["ec1"]["decision"]
    assert fl_a["ec1"]["evidence"]["indicated"]["envelope_excess_pct"] > CFG["ec1_margin_pct"]
    # ... and where nothing tells (all samples below it), J1939-71's definition is taken
    n, t = df["engine_speed_rpm"].to_numpy(), df["engine_map_torque_nm"].to_numpy()
    low = df.filter(pl.Series(t < 0.8 * (full_load_truth(n) - friction_truth(n))))
    fl_l, _, _ = identify(low, meta_for("brake"))
    assert fl_l["ec1"]["basis"] == "indicated" and "J1939-71" in fl_l["ec1"]["decision"]


def test_impossible_ec1_is_refused_and_not_used():
    df = table()
    pedal = int((df["accelerator_pedal_pct"] >= CFG["full_pedal_pct"]).sum())
    meta = meta_for("brake", point3_torque_pct=-10.0, point4_torque_pct=-10.0)
    fl, counts, nid = identify(df, meta)
    whys = [x["why"] for x in nid]
    assert any("EC1 refused" in w and "point 3 torque \u221210 % is negative" in w for w in whys)
    assert fl["ec1"] is None and fl["ec1_check"] == []
    assert counts["candidates"] == pedal  # the pedal alone: not every sample
    assert not any(fl["extrapolated"])  # nothing beyond the measured band
    t, g = np.array(fl["torque_nm"]), np.array(fl["speed_rpm"])
    assert np.max(np.abs(t / full_load_truth(g) - 1)) <= 0.02


@pytest.mark.parametrize("factor, words", [(1.15, "beyond ec1_margin_pct"),
                                           (0.80, "envelope")])
def test_ec1_beyond_the_measured_envelope_is_refused(factor, words):
    """An EC1 15 % above the full-pedal bins on both bases, or 20 % below what the engine gave."""
    df = table()
    if factor < 1:  # the engine gives its full load at part pedal too
        df = df.with_columns(pl.when(pl.col("accelerator_pedal_pct") > 80)
                             .then(pl.col("engine_speed_rpm").map_batches(
                                 lambda s: pl.Series(full_load_truth(s.to_numpy()))))
                             .otherwise(pl.col("engine_map_torque_nm")).alias("engine_map_torque_nm"))
    meta = meta_for("brake")
    for key in SPEEDS:
        meta["ec1"][f"{key}_torque_pct"] = round(meta["ec1"][f"{key}_torque_pct"] * factor)
    fl, _, nid = identify(df, meta)
    why = " ".join(x["why"] for x in nid)
    assert "EC1 refused" in why and words in why, why
    assert fl["ec1"]["basis"] is None and not any(fl["extrapolated"])


def test_decide_basis_needs_friction_for_indicated():
    df = table()
    curve, _ = torque.read_ec1(meta_for("indicated"))
    speed, tq = df["engine_speed_rpm"].to_numpy(), df["engine_map_torque_nm"].to_numpy()
    empty = {"speed_rpm": np.array([]), "value": np.array([])}
    out = torque.decide_ec1_basis(curve, None, empty, speed, tq, {**CFG, "ec1_basis": "indicated"})
    assert out["basis"] is None and "no friction curve" in out["refused"]
    with pytest.raises(ValueError, match="ec1_basis"):
        torque.decide_ec1_basis(curve, None, empty, speed, tq, {**CFG, "ec1_basis": "net"})


# ---- the real chain: synth -> decode -> align -> torque (and run) ----------------------------
def chain(folder: Path, bus: Path, seed: int, minutes: float = 15, stages=("torque",)) -> Path:
    steps = [["synth", "-o", folder, "--minutes", minutes, "--seed", seed, "--no-log", "--bus", bus]]
    if "run" in stages:
        steps.append(["run", folder / "recording.mcap", "-o", folder / "run"])
    else:
        steps += [["decode", folder / "recording.mcap", "-o", folder / "decoded", "--quiet"],
                  ["align", folder / "decoded", "-o", folder / "aligned.parquet", "--quiet"],
                  ["torque", folder / "aligned.parquet", "-o", folder / "torque", "--quiet"]]
    for args in steps:
        r = busmap(*args)
        assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    return folder


@pytest.fixture(scope="module")
def indicated_bus(tmp_path_factory):
    """city12 with an EC1 on J1939-71's indicated basis, 15 minutes, seed 5: full pedal only
    at ~1130-1280 rpm."""
    folder = tmp_path_factory.mktemp("ec1_indicated")
    chain(folder, bus_copy(folder / "bus", 'ec1_basis = "indicated"'), seed=5)
    return folder, json.loads((folder / "torque" / "torque.json").read_text())


def test_indicated_bus_full_load_within_3_percent(indicated_bus):
    folder, doc = indicated_bus
    truth = json.loads((folder / "truth.json").read_text())
    assert truth["engine"]["ec1_basis"] == "indicated"
    fl, mo = doc["identified"]["full_load"], doc["identified"]["motoring"]
    assert fl["ec1"]["basis"] == "indicated", fl["ec1"]["decision"]
    ev = fl["ec1"]["evidence"]
    assert abs(ev["indicated"]["deviation_pct"]) < 1.5 and ev["brake"]["deviation_pct"] > 5.5
    lo, hi = fl["supported_rpm"]
    assert hi - lo <= 500, "the drive is meant to have full pedal in a narrow band only"
    g, t, ex = (np.array(fl[k]) for k in ("speed_rpm", "torque_nm", "extrapolated"))
    true = full_load_truth(g)
    speed = pl.read_parquet(folder / "aligned.parquet")["engine_speed_rpm"].drop_nulls().to_numpy()
    v_lo, v_hi = np.percentile(speed[speed > CFG["min_engine_speed_rpm"]], [1, 99])
    visited = (g >= v_lo) & (g <= v_hi)
    assert visited.sum() >= 10 and ex[visited].sum() >= 5  # the visited speeds reach beyond the band
    assert np.max(np.abs(t[visited] / true[visited] - 1)) <= 0.03
    # idle to high idle: within 3 % of the maximum torque (the friction extrapolated from
    # ~1450 rpm to 2350 is the uncertain part; EC1 scaled to the band instead was 117 N m
    # high at 2300 rpm)
    assert np.max(np.abs(t - true)) <= 0.03 * T_MAX
    # each EC1 point on the map axis: indicated % x SPN 544 - friction
    for c in fl["ec1_check"]:
        n = c["speed_rpm"]
        assert c["ec1_nm"] == pytest.approx(max(0.0, c["torque_pct"] / 100 * REF_NM - friction_fit(mo, n)), abs=1.0)
        assert abs(c["ec1_nm"] - full_load_truth(n)) <= 0.03 * T_MAX, c


@pytest.fixture(scope="module")
def brake_bus(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ec1_brake")
    chain(folder, BUSES / "city12.toml", seed=5)
    return json.loads((folder / "torque" / "torque.json").read_text())


def test_brake_bus_stays_on_the_brake_basis(brake_bus):
    fl = brake_bus["identified"]["full_load"]
    assert brake_bus["status"] == "ok"
    assert fl["ec1"]["basis"] == "brake", fl["ec1"]["decision"]
    assert abs(fl["ec1"]["evidence"]["brake"]["deviation_pct"]) < 1.5
    g, t = np.array(fl["speed_rpm"]), np.array(fl["torque_nm"])
    assert np.max(np.abs(t - full_load_truth(g))) <= 0.03 * T_MAX


def test_impossible_ec1_in_busmap_run(tmp_path):
    """Every EC1 percent torque negative: refused by name, the pedal alone finds full load,
    and no map says anything wrong."""
    folder = chain(tmp_path, bus_copy(tmp_path / "bus", f"ec1_override = {{{NEGATIVE}}}"),
                   seed=11, stages=("run",))
    doc = json.loads((folder / "run" / "torque" / "torque.json").read_text())
    whys = [x["why"] for x in doc["not_identified"]]
    assert any(w.startswith("EC1 refused") and "point 3 torque \u221210 % is negative" in w
               for w in whys), whys
    counts = doc["counts"]["full_load"]
    assert counts["candidates"] < 0.05 * doc["counts"]["rows"]
    fl = doc["identified"]["full_load"]
    g, t = np.array(fl["speed_rpm"]), np.array(fl["torque_nm"])
    assert len(g) and not any(fl["extrapolated"])
    assert np.max(np.abs(t / full_load_truth(g) - 1)) <= 0.02
    vfld = folder / "run" / "maps" / "engine.vfld"
    if vfld.is_file():  # whatever the maps stage wrote agrees with the truth where it is
        curve = read_vfld(vfld)
        assert np.max(np.abs(curve.full_load_torque_nm / full_load_truth(curve.speed_rpm) - 1)) <= 0.03
    report = json.loads((folder / "run" / "run.json").read_text())
    assert "EC1 refused" in json.dumps(report)
