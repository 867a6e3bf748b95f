"""The second truth bus (simulation/buses/artic18.toml): other engine, converter, gearbox,
axles, source addresses and message rates, put on the bus by `busmap synth --bus` and read
back by `busmap decode`; and `--omit` / `--known`."""
from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from acquisition.cli import main
from acquisition.errors import BusmapError
from acquisition.formats import read_frames
from acquisition.j1939 import split_ids
from acquisition.settings import Settings
from simulation import synth, truth_engine
from simulation.bus import ARTIC18_TOML, default_bus, load_bus, write_artic18_maps

REPO = Path(__file__).resolve().parents[1]
CONFIG = str(REPO / "pipeline.toml")
MINUTES = 5.0


@pytest.fixture(scope="module")
def artic(tmp_path_factory):
    out = tmp_path_factory.mktemp("artic18")
    rec = out / "rec"
    assert main(["--config", CONFIG, "synth", "--bus", str(ARTIC18_TOML), "-o", str(rec),
                 "--minutes", str(MINUTES), "--seed", "3", "--no-log"]) == 0
    assert main(["--config", CONFIG, "decode", str(rec / "recording.mcap"), "-o",
                 str(out / "decoded")]) == 0
    return {"rec": rec, "decoded": out / "decoded",
            "truth": json.loads((rec / "truth.json").read_text()),
            "toml": tomllib.loads(ARTIC18_TOML.read_text())}


def test_artic18_maps_are_its_truth_engine(tmp_path):
    written = write_artic18_maps(tmp_path)
    for file in written.values():
        assert file.read_bytes() == (ARTIC18_TOML.parent / "artic18" / file.name).read_bytes()
    bus = load_bus(ARTIC18_TOML)
    assert bus.truth_engine == truth_engine.ARTIC18
    curve = bus.engine.full_load
    power_kw = curve.full_load_torque_nm * curve.speed_rpm * math.pi / 30 / 1e3
    assert 250 <= power_kw.max() <= 280 and 1600 <= curve.full_load_torque_nm.max() <= 1800
    np.testing.assert_allclose(truth_engine.fuel_rate_g_per_h(
        curve.speed_rpm, curve.motoring_torque_nm, truth_engine.ARTIC18), 0, atol=0.1)


def test_artic18_differs_from_city12_in_what_identification_must_not_assume():
    a, c = load_bus(ARTIC18_TOML), default_bus()
    cfg = synth.synth_config(Settings.load(CONFIG))
    ca, cc = synth.bus_config(cfg, a), synth.bus_config(cfg, c)
    assert a.engine.idle_speed_rpm != c.engine.idle_speed_rpm
    assert a.engine.inertia_kg_m2 != c.engine.inertia_kg_m2
    assert a.engine.full_load.speed_rpm[-1] != c.engine.full_load.speed_rpm[-1]       # cut-off
    assert synth.reference_torque_nm(a) != synth.reference_torque_nm(c)
    assert synth.reference_torque_nm(a) != a.engine.full_load.full_load_torque_nm.max()
    assert not np.allclose(np.interp(1500, a.engine.full_load.speed_rpm, -a.engine.full_load.motoring_torque_nm),
                           np.interp(1500, c.engine.full_load.speed_rpm, -c.engine.full_load.motoring_torque_nm))
    assert a.converter.curve.torque_ratio[0] != c.converter.curve.torque_ratio[0]
    assert a.converter.curve.mp1000_nm[0] != c.converter.curve.mp1000_nm[0]
    assert a.gearbox.gear_count != c.gearbox.gear_count and a.gearbox.axle_ratio != c.gearbox.axle_ratio
    assert a.wheel_radius_m != c.wheel_radius_m and a.road.mass_kg != c.road.mass_kg
    assert len(ca["axle_load_shares"]) == 3 != len(cc["axle_load_shares"])
    for key in synth.NAME_FUNCTIONS:
        assert ca[key] != cc[key], key
    for msg in ("EEC1", "CCVS", "LFE"):
        assert ca["periods_s"][msg] != cc["periods_s"][msg], msg
    assert a.auxiliaries.known != c.auxiliaries.known


def test_decode_reads_the_new_addresses_and_rates(artic):
    truth, decoded = artic["truth"], artic["decoded"]
    toml = artic["toml"]["synth"]
    sas = truth["source_addresses"]
    for key in synth.NAME_FUNCTIONS:
        assert sas[key] == toml[key]
    summary = json.loads((decoded / "summary.json").read_text())
    assert summary["transport"]["complete_bam"] == truth["frames"]["ec1_broadcasts"] > 0
    for msg, sender in synth.SCHEDULE:
        table = pl.read_parquet(decoded / f"{msg}.parquet")
        main_rows = table.filter(pl.col("source_address") == sas[sender])
        assert main_rows.height == truth["frames"]["per_message"][msg], msg
        period = toml["periods_s"][msg]
        t = main_rows["timestamp_s"].to_numpy()
        if msg == "VW":  # one VW per axle per period
            t = main_rows.filter(pl.col("axle_location") == 16)["timestamp_s"].to_numpy()
        assert np.median(np.diff(t)) == pytest.approx(period, rel=0.02), msg
    # the all-0xFF node at its own address sends ET1 with nothing in it
    et1 = pl.read_parquet(decoded / "ET1.parquet")
    silent = et1.filter(pl.col("source_address") == sas["silent_sa"])
    assert silent.height == truth["injected"]["silent_node"]["frames"] > 0
    assert silent["coolant_temp_degc"].null_count() == silent.height
    # EC1 says the reference torque the bus file gives, not the maximum torque
    ec1 = pl.read_parquet(decoded / "EC1.parquet")
    assert ec1["reference_engine_torque_nm"].unique().to_list() == [1850]
    assert truth["engine"]["reference_torque_nm"] == 1850 != truth["engine"]["max_torque_nm"]
    # three axles, each its own VW, weights summing to the mass
    vw = pl.read_parquet(decoded / "VW.parquet")
    assert sorted(vw["axle_location"].unique().to_list()) == [16, 32, 48]
    per_axle = vw.group_by("axle_location").agg(pl.col("axle_weight_kg").median()).sort("axle_location")
    np.testing.assert_allclose(per_axle["axle_weight_kg"], truth["vehicle"]["axle_weights_kg"], rtol=0.01)


def test_truth_json_states_what_a_test_needs(artic):
    truth, toml = artic["truth"], artic["toml"]
    v = truth["vehicle"]
    assert v["gear_ratios"] == toml["gearbox"]["ratios"]
    assert v["axle_ratio"] == toml["gearbox"]["axle_ratio"]
    assert v["mass_kg"] == toml["vehicle"]["mass_kg"]
    assert v["wheel_radius_m"] == pytest.approx(load_bus(ARTIC18_TOML).wheel_radius_m)
    assert sum(v["axle_weights_kg"]) == pytest.approx(v["mass_kg"])
    e = truth["engine"]
    assert e["idle_speed_rpm"] == 550 and e["inertia_kg_m2"] == 3.8
    assert e["truth_engine"]["displacement_m3"] == pytest.approx(9.3e-3)
    assert e["known_auxiliaries"] == ["air_compressor", "alternator"]
    inj = truth["injected"]
    assert inj["fuel_lag_s"] == 0.7 and inj["fuel_average_s"] == 0.2
    # the fuel-rate signal's mean delay: tau + w/2, to the 10 ms grid's half step
    assert truth["fuel_signal_delay_s"] == pytest.approx(0.7 + 0.2 / 2, abs=0.011)
    assert truth["fuel_signal_delay_s"] == inj["fuel_signal_delay_s"]
    assert truth["periods_s"]["EEC1"] == 0.010 and truth["senders"]["CCVS"] == "cab_sa"
    # no machine paths: the bus file and its maps by name (the output is outside the repo)
    assert truth["bus"]["bus"] == "artic18.toml" and truth["bus"]["fuel_map"] == "engine.vmap"
    text = (artic["rec"] / "truth.json").read_text()
    assert str(REPO) not in text and '"/' not in text


def test_fuel_signal_delay_is_the_filters_delay():
    """The stated delay against the filters themselves: the centroid of their impulse response."""
    t = np.arange(0.0, 30.0, 0.1)
    x = np.zeros_like(t)
    x[10] = 1.0 / 0.1  # a unit of fuel in one step
    grid, y = synth.fuel_rate_signal(t, x, 0.7, 0.2)
    pulse = np.interp(grid, t, x)
    centroid = lambda g, f: float(np.sum(g * f) / np.sum(f))  # noqa: E731
    assert centroid(grid, y) - centroid(grid, pulse) == pytest.approx(
        synth.fuel_signal_delay_s(0.7, 0.2), abs=1e-6)


def test_truth_paths_are_relative_inside_the_repository(tmp_path):
    inside = REPO / "recordings" / "sample"
    assert synth.portable_path(REPO / "simulation/buses/city12.toml", inside) == \
        "../../simulation/buses/city12.toml"
    assert synth.portable_path(REPO / "simulation/buses/city12.toml", tmp_path) == "city12.toml"
    sample = json.loads((inside / "truth.json").read_text())
    assert all(not str(p).startswith("/") for p in sample["bus"].values())


# ---- leaving things out ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def short_drive():
    from simulation.vehicle import simulate

    cfg = synth.bus_config(synth.synth_config(Settings.load(CONFIG)), default_bus())
    route = synth.make_route("route", 2.0, 4, cfg["route"])
    sim, *_ = synth.simulate_on_route(simulate, default_bus(), route, mode="forward", effects=None,
                                      seed=4, tolerance=1e-3, max_runs=2)
    return cfg, route, sim


def test_omit_leaves_messages_and_signals_out(short_drive):
    from identification.decode import decode_batches
    import pyarrow as pa

    cfg, route, sim = short_drive
    bus = default_bus()
    full = synth.synthesize(sim, bus, route, cfg, seed=4)
    omit = synth.parse_omit("VW,EC1,VDS.pitch_deg,ETC1.converter_lockup_engaged")
    part = synth.synthesize(sim, bus, route, {**cfg, "omit": sorted(omit)}, seed=4)
    ids_full, ids_part = split_ids(full.frames.arbitration_id), split_ids(part.frames.arbitration_id)
    vw_pgn, dt_pgn = 65258, 0xEB00
    assert (ids_full.pgn == vw_pgn).sum() > 0 and (ids_part.pgn == vw_pgn).sum() == 0
    assert (ids_part.pgn == dt_pgn).sum() == 0 and part.ec1["broadcasts"] == 0
    assert "VW" not in part.frames_per_message
    # everything else is frame for frame the same (the same random draws), but the omitted signals
    keep = ~np.isin(ids_full.pgn, [vw_pgn, dt_pgn, 0xEC00])
    np.testing.assert_array_equal(full.frames.timestamp_ns[keep], part.frames.timestamp_ns)
    np.testing.assert_array_equal(full.frames.arbitration_id[keep], part.frames.arbitration_id)
    changed = np.any(full.frames.data[keep] != part.frames.data, axis=1)
    assert set(np.unique(split_ids(part.frames.arbitration_id[changed]).pgn)) == {65256, 61442}
    transport = dict(t1_ms=750, t2_ms=1250, t3_ms=1250, t4_ms=1050, tr_ms=200)
    _, dec = decode_batches([part.frames], synth.DBC_PATH, None, chunk_frames=1_000_000,
                            compression="lz4", transport=transport)
    tables = {k: pa.concat_tables(v).to_pandas() for k, v in dec.tables_.items()}
    assert "VW" not in tables and "EC1" not in tables
    assert tables["VDS"]["pitch_deg"].isna().all() and tables["VDS"]["altitude_m"].notna().all()
    assert tables["ETC1"]["converter_lockup_engaged"].isna().all()
    with pytest.raises(BusmapError, match="VDS.pitch"):
        synth.parse_omit("VDS.pitch")
    with pytest.raises(BusmapError, match="XYZ"):
        synth.parse_omit("XYZ")


def test_omit_and_known_from_the_command_line(tmp_path):
    out = tmp_path / "rec"
    assert main(["--config", CONFIG, "synth", "-o", str(out), "--minutes", "1.5", "--no-log",
                 "--omit", "VW,AMB.ambient_air_temp_degc", "--known", "none"]) == 0
    truth = json.loads((out / "truth.json").read_text())
    assert truth["injected"]["omitted"] == {"messages": ["VW"], "signals": ["AMB.ambient_air_temp_degc"]}
    assert truth["engine"]["known_auxiliaries"] == [] and "VW" not in truth["frames"]["per_message"]
    frames = next(iter(read_frames(out / "recording.mcap")))
    assert not np.any(split_ids(frames.arbitration_id).pgn == 65258)
    assert main(["--config", CONFIG, "synth", "-o", str(tmp_path / "x"), "--minutes", "1",
                 "--omit", "NOPE"]) == 2
    assert main(["--config", CONFIG, "synth", "-o", str(tmp_path / "y"), "--minutes", "1",
                 "--known", "fan,turbo"]) == 2
