"""The synthetic bus: frames at J1939 rates that decode back to the simulated truth.

The drive is a short city route through the real bus model (simulation.vehicle.simulate);
the recording is decoded with busmap's own decoder and compared with the simulation, signal
by signal, within half the SPN resolution (clean bus) or that plus the injected noise.
"""
from __future__ import annotations

import json
from pathlib import Path

import cantools
import numpy as np
import pyarrow as pa
import pytest

from acquisition.formats import read_frames
from acquisition.j1939 import split_ids
from acquisition.settings import Settings
from identification.decode import decode_batches
from simulation import synth
from simulation.j1939_encode import DatabaseEncoder
from simulation.route import city_route

REPO = Path(__file__).resolve().parents[1]
DBC = REPO / "dbc" / "j1939.dbc"
MINUTES = 3.0
SEED = 11
TRANSPORT = {"t1_ms": 750, "t2_ms": 1250, "t3_ms": 1250, "t4_ms": 1050, "tr_ms": 200}


@pytest.fixture(scope="module")
def cfg():
    return synth.synth_config(Settings.load(REPO / "pipeline.toml"))


@pytest.fixture(scope="module")
def bus():
    from simulation.bus import default_bus
    return default_bus()


def _drive(cfg, bus, noise: bool, tmp: Path):
    from simulation.vehicle import simulate

    route = synth.make_route("route", MINUTES, SEED, cfg["route"])
    sim, _, _, runs, mismatch = synth.simulate_on_route(
        simulate, bus, route, mode=cfg["mode"], effects=None, seed=SEED,
        tolerance=cfg["grade_tolerance"], max_runs=cfg["grade_max_runs"])
    assert mismatch <= cfg["grade_tolerance"]
    result = synth.synthesize(sim, bus, route, cfg, seed=SEED, noise=noise)
    summary_d, decoder = decode_batches([result.frames], DBC, None, chunk_frames=1_000_000,
                                        compression="lz4", transport=TRANSPORT)
    tables = {k: pa.concat_tables(v).to_pandas() for k, v in decoder.tables_.items()}
    return {"route": route, "sim": sim, "result": result, "summary": summary_d, "tables": tables}


@pytest.fixture(scope="module")
def clean(cfg, bus, tmp_path_factory):
    return _drive(cfg, bus, False, tmp_path_factory.mktemp("clean"))


@pytest.fixture(scope="module")
def noisy(cfg, bus, tmp_path_factory):
    return _drive(cfg, bus, True, tmp_path_factory.mktemp("noisy"))


@pytest.fixture(scope="module")
def plans():
    return DatabaseEncoder(DBC).messages


def _main_rows(d, name, sa):
    table = d["tables"][name]
    return table[table["source_address"] == sa].reset_index(drop=True)


def _fault_mask(result, name, n):
    bad = np.zeros(n, bool)
    for key, f in result.faults.items():
        if key.startswith(name + "."):
            bad[f["outlier"]] = True
            bad[f["not_available"]] = True
    return bad


def _sender(name):
    return next(sender for msg, sender in synth.SCHEDULE if msg == name)


# ---- decoding to the truth ------------------------------------------------------------------
def test_the_bus_felt_the_road_grade_where_it_was(clean, cfg):
    """The simulated grade is the road's grade at the simulated position (not at the trace's
    planned one, which a forward driver leaves by metres)."""
    sim, route = clean["sim"], clean["route"]
    road = route.at_distance(sim["distance_m"].to_numpy())["grade"]
    assert np.abs(sim["grade"].to_numpy() - road).max() <= cfg["grade_tolerance"]
    assert np.abs(road).max() > 0.005  # the check is not trivially true on a flat road


def test_clean_bus_decodes_to_truth_within_half_a_resolution(clean, cfg, plans):
    result = clean["result"]
    checked = 0
    for name, truth in result.truth.items():
        if name == "VW":
            continue  # per-axle rows; see test_axle_weights_sum_to_the_mass
        rows = _main_rows(clean, name, cfg[_sender(name)])
        assert len(rows) == len(truth["time_s"]), name
        np.testing.assert_allclose(rows["timestamp_s"] - cfg["start_ns"] / 1e9, truth["time_s"], atol=2e-6)
        ok = ~_fault_mask(result, name, len(rows))
        for sig_name, values in truth.items():
            if sig_name == "time_s":
                continue
            sig = plans[name].signals[sig_name]
            expect = np.asarray(values, float)
            top = sig.offset + sig.valid_max_raw * sig.scale
            valid = ok & np.isfinite(expect)
            decoded = rows[sig_name].to_numpy(dtype=float)
            step = sig.scale
            if (name, sig_name) == ("EEC1", "actual_engine_torque_pct") and cfg["high_resolution_torque"]:
                # SPN 513 carries the whole percent, SPN 4154 the eighths (J1939-71)
                decoded = decoded + rows["actual_torque_high_res_pct"].to_numpy(dtype=float)
                step = 0.125
            err = np.abs(decoded[valid] - np.clip(expect[valid], sig.offset, top))
            assert err.max() <= step / 2 * (1 + 1e-9) + 1e-12, (name, sig_name, err.max())
            assert np.isnan(decoded[~np.isfinite(expect)]).all(), (name, sig_name)
            checked += 1
    assert checked > 40


def test_torque_signals_follow_the_engine(clean, bus):
    """SPN 513 = indicated torque, SPN 514 = friction + known auxiliaries (in % of SPN 544):
    513 − 514 is the brake torque plus the auxiliaries the controller does not know."""
    sim, result = clean["sim"], clean["result"]
    ref = float(round(bus.engine.full_load.full_load_torque_nm.max()))
    assert result.reference_torque_nm == ref
    from simulation.synth import sample_times_s

    # each column at the instant its row value belongs to (torques: the step's midpoint)
    at = sample_times_s(sim, "forward")
    t_sim = sim["time_s"].to_numpy()
    t_mid = at["engine_indicated_torque_nm"]
    assert np.allclose(t_mid - t_sim, 0.05) and (np.diff(at["engine_speed_rpm"]) >= 0).all()
    eec1 = _main_rows(clean, "EEC1", 0)
    t = result.truth["EEC1"]["time_s"]
    ok = ~_fault_mask(result, "EEC1", len(t))
    speed = np.interp(t, at["engine_speed_rpm"], sim["engine_speed_rpm"].to_numpy())
    assert np.abs(eec1["engine_speed_rpm"].to_numpy()[ok] - speed[ok]).max() <= 0.0625 + 1e-9
    indicated = np.interp(t, t_mid, sim["engine_indicated_torque_nm"].to_numpy()) / ref * 100
    # SPN 513 + SPN 4154 (fractional percent, 0.125 % steps)
    actual = eec1["actual_engine_torque_pct"].to_numpy() + eec1["actual_torque_high_res_pct"].to_numpy()
    assert np.abs(actual[ok] - indicated[ok]).max() <= 0.0625 + 1e-9
    eec3 = _main_rows(clean, "EEC3", 0)
    t3 = result.truth["EEC3"]["time_s"]
    pct513 = np.interp(t3, t_mid, sim["engine_indicated_torque_nm"].to_numpy()) / ref * 100
    unknown = np.interp(t3, t_mid, (sim["engine_brake_torque_nm"] + sim["aux_torque_nm"]
                                    - sim["aux_known_torque_nm"]).to_numpy()) / ref * 100
    gap = pct513 - eec3["nominal_friction_torque_pct"].to_numpy()
    assert np.abs(gap - unknown).max() <= 0.5 + 1e-9


def test_noisy_bus_within_noise(noisy, cfg, plans):
    result = noisy["result"]
    sigma = cfg["noise_sigma"]
    for key, s in sigma.items():
        name, _, sig_name = key.partition(".")
        if name == "VW":
            continue
        truth = result.truth[name]
        rows = _main_rows(noisy, name, cfg[_sender(name)])
        ok = ~_fault_mask(result, name, len(rows)) & np.isfinite(np.asarray(truth[sig_name], float))
        sig = plans[name].signals[sig_name]
        err = rows[sig_name].to_numpy(float)[ok] - np.asarray(truth[sig_name], float)[ok]
        assert np.abs(err).max() <= sig.scale / 2 + 5.5 * s, key
        # the noise is really there (if it is larger than the quantisation)
        if s > sig.scale:
            assert 0.5 * s < np.std(err) < 1.5 * s, key


def test_gps_noise_is_metres_and_altitude_is_the_road(noisy, clean):
    for d, limit_m in ((clean, 0.02), (noisy, 15.0)):
        vp = _main_rows(d, "VP", 0x1C)
        truth = d["result"].truth["VP"]
        terrain = d["route"].terrain
        x, y = terrain.to_local_m(vp["latitude_deg"], vp["longitude_deg"])
        tx, ty = terrain.to_local_m(truth["latitude_deg"], truth["longitude_deg"])
        assert np.hypot(x - tx, y - ty).max() <= limit_m
    vds = _main_rows(clean, "VDS", 0x1C)
    # VDS reports the fix that VP reported a few ms earlier
    where = clean["route"].at_distance(np.interp(clean["result"].truth["VP"]["time_s"],
                                                 clean["sim"]["time_s"], clean["sim"]["distance_m"]))
    assert np.abs(vds["altitude_m"] - where["altitude_m"]).max() <= 0.0625 + 1e-9


def test_axle_weights_sum_to_the_mass(clean, bus, cfg):
    vw = _main_rows(clean, "VW", cfg["body_sa"])
    assert sorted(set(vw["axle_location"])) == [0x10, 0x20]
    front = vw[vw["axle_location"] == 0x10]["axle_weight_kg"].to_numpy()
    rear = vw[vw["axle_location"] == 0x20]["axle_weight_kg"].to_numpy()
    n = min(len(front), len(rear))
    np.testing.assert_allclose(front[:n] + rear[:n], bus.road.mass_kg, atol=0.5)


def test_fuel_rate_lag_and_total(clean, cfg):
    """The LFE fuel rate lags the truth, but integrates to the same fuel."""
    sim = clean["sim"]
    lfe = _main_rows(clean, "LFE", 0)
    t = clean["result"].truth["LFE"]["time_s"]
    rate = lfe["fuel_rate_l_per_h"].to_numpy(float)
    ok = np.isfinite(rate) & ~_fault_mask(clean["result"], "LFE", len(rate))
    total_l = np.sum(np.interp(np.arange(t[0], t[-1], 0.1), t[ok], rate[ok])) * 0.1 / 3600
    true_l = synth.integral(sim["time_s"].to_numpy(), sim["fuel_rate_l_per_h"].to_numpy()) / 3600
    # LFE covers all but the first 0.3 s and the last period: the idle fuel there is < 0.2 %
    assert total_l == pytest.approx(true_l, rel=0.01)
    raw = np.interp(t, sim["time_s"], sim["fuel_rate_l_per_h"])
    assert np.abs(rate[ok] - raw[ok]).max() > 1.0  # a lag is visible in transients


def test_first_order_lag_step_response():
    tau, dt = 0.7, 0.01
    x = np.r_[np.zeros(100), np.ones(1000)]
    y = synth.first_order_lag(x, dt, tau)
    k = 100 + int(round(tau / dt)) - 1
    assert y[k] == pytest.approx(1 - np.exp(-1), abs=0.01)
    pulse = np.r_[np.zeros(100), np.ones(1000), np.zeros(1000)] * 10.0
    grid, z = synth.fuel_rate_signal(np.arange(len(pulse)) * dt, pulse, tau, 0.2)
    assert np.sum(z) == pytest.approx(np.sum(pulse), rel=1e-3)  # idle to idle: the integral is kept
    assert z[1100 + 70] == pytest.approx(10 * np.exp(-(70 - 10) / 70) * (1 - np.exp(-10)), rel=0.05)
    ma = synth.moving_average(np.r_[np.zeros(5), np.ones(10)], 4)
    np.testing.assert_allclose(ma[5:9], [0.25, 0.5, 0.75, 1.0])


# ---- the bus's traffic ----------------------------------------------------------------------
def test_message_rates_and_ids(clean, cfg, plans):
    frames = clean["result"].frames
    ids = split_ids(frames.arbitration_id)
    t = frames.timestamp_ns / 1e9
    db = cantools.database.load_file(str(DBC))
    for name, sender in synth.SCHEDULE:
        period = cfg["periods_s"][name]
        msg = plans[name].plan
        sel = (ids.pgn == msg.pgn) & (ids.source_address == cfg[sender])
        assert (ids.priority[sel] == db.get_message_by_name(name).frame_id >> 26 & 7).all()
        # VW comes once per axle (its first byte, SPN 928, says which)
        groups = np.unique(frames.data[sel, 0]) if name == "VW" else [None]
        assert len(groups) == (len(cfg["axle_load_shares"]) if name == "VW" else 1)
        for g in groups:
            one = sel & (frames.data[:, 0] == g) if g is not None else sel
            assert np.median(np.diff(t[one])) == pytest.approx(period, rel=0.02), name
            expected = (clean["sim"]["time_s"][-1] - synth.FIRST_FRAME_S) / period
            assert abs(one.sum() - expected) <= 2, name
            assert np.diff(t[one]).min() > 0.8 * period  # jitter (0.2 ms) is small against it
    assert np.all(np.diff(frames.timestamp_ns) >= 0)


def test_ec1_reassembles_with_the_engine_data(clean, bus):
    ec1 = clean["tables"]["EC1"]
    assert clean["summary"]["transport"]["complete_bam"] == len(ec1) > 0
    assert clean["summary"]["transport"]["broken"] == 0
    assert (ec1["reference_engine_torque_nm"] == round(bus.engine.full_load.full_load_torque_nm.max())).all()
    assert (ec1["idle_speed_rpm"] == bus.engine.idle_speed_rpm).all()
    fl = bus.engine.full_load
    for k in (3, 4, 5):
        speed = ec1[f"point{k}_speed_rpm"].iloc[0]
        expect = np.interp(speed, fl.speed_rpm, fl.full_load_torque_nm) / ec1["reference_engine_torque_nm"].iloc[0] * 100
        assert abs(ec1[f"point{k}_torque_pct"].iloc[0] - expect) <= 0.5
    assert ec1["engine_moment_of_inertia_kgm2"].iloc[0] == pytest.approx(bus.engine.inertia_kg_m2, abs=0.002)
    starts = np.diff(ec1["timestamp_s"].to_numpy())
    np.testing.assert_allclose(starts, 5.0, atol=1e-5)


def test_claims_unknown_traffic_and_silent_node(clean, cfg):
    s = clean["summary"]
    claimed = {c["source_address"] for c in s["address_claims"]}
    assert claimed == {cfg[k] for k in synth.NAME_FUNCTIONS}
    unknown = {(u["pgn"], u["source_address"]) for u in s["unknown_ids"]}
    assert unknown == {(synth.PROPRIETARY_PGN, f"0x{cfg['unrelated_sa']:02X}"),
                       (synth.DM1_PGN, f"0x{cfg['engine_sa']:02X}")}
    silent = f"0x{cfg['silent_sa']:02X}"
    assert s["messages"][synth.SILENT_MESSAGE]["source_addresses"][silent]["frames"] == clean["result"].silent_frames


def test_injected_faults_appear_in_the_decoder_counts(noisy, cfg, plans):
    result, s = noisy["result"], noisy["summary"]
    assert set(result.faults) == set(cfg["fault_signals"])
    total = 0
    for key, f in result.faults.items():
        name, _, sig_name = key.partition(".")
        nulls = s["messages"][name]["nulls"].get(sig_name, {}).get("not_available", 0)
        assert nulls == len(f["not_available"]), key
        rows = _main_rows(noisy, name, cfg[_sender(name)])
        sig = plans[name].signals[sig_name]
        err = np.abs(rows[sig_name].to_numpy(float) - np.asarray(result.truth[name][sig_name], float))
        spikes = np.flatnonzero(err > 0.1 * sig.valid_max_raw * sig.scale)
        np.testing.assert_array_equal(spikes, f["outlier"])
        total += len(f["outlier"]) + len(f["not_available"])
    assert total > 0  # at these rates some faults are certain over 3 minutes


# ---- the encoder ----------------------------------------------------------------------------
def test_vectorised_encoder_equals_cantools_bit_for_bit(plans):
    db = cantools.database.load_file(str(DBC))
    rng = np.random.default_rng(3)
    for name, enc in plans.items():
        msg = db.get_message_by_name(name)
        n = 64
        raws = {}
        for sig in enc.plan.signals:
            top = sig.valid_max_raw if sig.valid_max_raw >= 0 else sig.mask
            raws[sig.name] = rng.integers(0, min(top, 2**40) + 1, n).astype(np.uint64)
        phys = {k: v.astype(float) * enc.signals[k].scale + enc.signals[k].offset for k, v in raws.items()}
        ours = enc.encode(phys, n)
        for i in range(n):
            ref = msg.encode({k: v[i] for k, v in phys.items()}, padding=True, strict=False)
            assert ours[i].tobytes() == ref, (name, i)


def test_encoder_special_values_and_clipping(plans):
    enc = plans["EEC1"]
    data = enc.encode({"engine_speed_rpm": np.array([np.nan, 1e9, -5.0, 1000.06])}, 4)
    speed = data[:, 3].astype(int) | data[:, 4].astype(int) << 8
    sig = enc.signals["engine_speed_rpm"]
    assert speed.tolist() == [0xFFFF, sig.valid_max_raw, 0, 8000]  # N/A, clipped, clipped, rounded
    assert (data[:, 0] == 0xFF).all()  # signals not given: not available


# ---- route, truth file, command line --------------------------------------------------------
def test_city_route_is_a_mixed_urban_drive(cfg):
    route = city_route(20 * 60.0, SEED, cfg["route"])
    c = route.cycle
    stats = c.stats()
    assert c.duration_s >= 20 * 60
    assert 12 <= stats["mean_speed_km_per_h"] <= 30
    assert 0.1 < stats["idle_share"] < 0.5
    assert 10 <= len(c.acceleration_phases()) <= 80
    grade = np.abs(route.grade)
    assert 0.01 < grade.max() < 0.08  # gentle hills: a few per cent
    assert np.hypot(route.x_m, route.y_m).max() < cfg["route"]["max_radius_m"] + cfg["route"]["street_length_m"][1] + 50
    # the grade is the slope of the altitude along the path
    slope = np.gradient(route.altitude_m, route.distance_m)
    assert np.abs(slope - route.grade).max() < 2e-3


def test_truth_json_and_cli(tmp_path):
    from acquisition.cli import main

    out = tmp_path / "synth"
    rc = main(["--config", str(REPO / "pipeline.toml"), "synth", "--minutes", "2", "-o", str(out)])
    assert rc == 0
    for name in ("recording.mcap", "recording.log", "truth.json", "truth.vmap", "truth.vfld",
                 "truth.vtcc", "truth_trace.parquet"):
        assert (out / name).is_file(), name
    truth = json.loads((out / "truth.json").read_text())
    v = truth["vehicle"]
    for key in ("mass_kg", "f", "k_s_per_m", "w_s2_per_m2", "cd_a_m2", "gear_ratios", "axle_ratio",
                "wheel_radius_m", "axle_weights_kg"):
        assert key in v, key
    assert sum(v["axle_weights_kg"]) == pytest.approx(v["mass_kg"])
    for key in ("fuel_map", "full_load", "converter"):
        assert len(truth["maps"][key]) >= 3
    for key in ("fuel_l", "fuel_g", "distance_m"):
        assert truth["totals"][key] > 0
    assert truth["seed"] == Settings.load(REPO / "pipeline.toml").get("synth.seed")
    assert set(truth["effects"]) == set(truth["active_effects"])
    for name, e in truth["effects"].items():
        assert "fuel_l" in e and "fuel_g" in e and "known_to_engine" in e
        assert ("energy_kwh" in e) == (name in synth.AUX_POWER_COLUMNS)
    assert truth["effects"]["alternator"]["fuel_l"] > 0
    for counts in truth["injected"]["faults"].values():
        assert set(counts) == {"outlier", "not_available"}
    assert truth["injected"]["silent_node"]["frames"] > 0
    assert truth["engine"]["reference_torque_nm"] == truth["engine"]["ec1"]["reference_engine_torque_nm"]
    assert truth["route"]["grade_mismatch_max"] <= Settings.load(REPO / "pipeline.toml").get("synth.grade_tolerance")
    assert truth["route"]["tile"].startswith("N44E020")
    import polars as pl
    trace = pl.read_parquet(out / "truth_trace.parquet")
    assert {"time_s", "grade", "altitude_m", "latitude_deg", "longitude_deg", "heading_deg"} <= set(trace.columns)
    assert (out / truth["route"]["tile"]).is_file()
    # MCAP and candump -L hold the same frames
    a = list(read_frames(out / "recording.mcap"))
    b = list(read_frames(out / "recording.log"))
    ts_a = np.concatenate([x.timestamp_ns for x in a])
    ts_b = np.concatenate([x.timestamp_ns for x in b])
    np.testing.assert_array_equal(ts_a, ts_b)
    np.testing.assert_array_equal(np.concatenate([x.data for x in a]), np.concatenate([x.data for x in b]))
    assert truth["frames"]["total"] == len(ts_a)


def test_no_effect_fuel_keeps_the_energy_and_leaves_out_the_fuel(tmp_path):
    """``--no-effect-fuel`` (the gap tests' drives): no simulation per effect, so truth.json's
    effects hold their energy but no fuel; the drive itself is the same."""
    from acquisition.cli import main
    args = ["--config", str(REPO / "pipeline.toml"), "synth", "--minutes", "0.5", "--no-log"]
    assert main([*args, "-o", str(tmp_path / "with")]) == 0
    assert main([*args, "--no-effect-fuel", "-o", str(tmp_path / "without")]) == 0
    with_, without = (json.loads((tmp_path / d / "truth.json").read_text()) for d in ("with", "without"))
    assert with_["effects"]["alternator"]["fuel_g"] > 0
    assert set(without["effects"]) == set(with_["effects"])
    for name, e in without["effects"].items():
        assert "fuel_g" not in e and "fuel_l" not in e, name
        assert e.get("energy_kwh") == with_["effects"][name].get("energy_kwh"), name
    assert without["totals"] == with_["totals"]


def test_cli_rejects_bad_arguments(tmp_path, capsys):
    from acquisition.cli import main

    rc = main(["--config", str(REPO / "pipeline.toml"), "synth", "--effects", "warp", "-o", str(tmp_path)])
    assert rc == 2 and "unknown effect" in capsys.readouterr().err
    rc = main(["--config", str(REPO / "pipeline.toml"), "synth", "--cycle", "nowhere.csv", "-o", str(tmp_path)])
    assert rc == 2 and "nowhere.csv" in capsys.readouterr().err
