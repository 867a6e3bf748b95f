"""align: one time base, the right sender, derived channels, the fuel-signal delay.

Checked against the synthetic bus's truth (recordings/sample and a second synthetic bus
with other source addresses and another fuel-signal lag, so nothing passes by being tuned
to the sample)."""
from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from acquisition.cli import main
from acquisition.settings import SHIPPED, Settings
from identification.align import COLUMNS, align, despike, resample_hold, resample_linear

ROOT = SHIPPED.parent
SAMPLE = ROOT / "recordings" / "sample"
START_S = Settings.load(SHIPPED).get("synth.start_ns") / 1e9  # epoch of truth_trace time 0


def truth_delay_s(truth: dict) -> float:
    """Mean delay of the synthetic LFE signal: lag τ plus half the moving average (the
    average's centroid is (w − dt)/2 on its 10 ms grid; within 5 ms of w/2)."""
    if "fuel_signal_delay_s" in truth:
        return truth["fuel_signal_delay_s"]
    inj = truth["injected"]
    return inj["fuel_lag_s"] + inj["fuel_average_s"] / 2


def _cfg(path=SHIPPED):
    s = Settings.load(path)
    return s.section("identification.align"), s.section("identification.assumed")


def _align(rec: Path, out: Path, config: Path = SHIPPED):
    assert main(["--config", str(config), "decode", str(rec), "-o", str(out / "decoded"),
                 "--quiet"]) == 0
    assert main(["--config", str(config), "align", str(out / "decoded"),
                 "-o", str(out / "aligned.parquet"), "--quiet"]) == 0
    return (pl.read_parquet(out / "aligned.parquet"),
            json.loads((out / "aligned.json").read_text()))


@pytest.fixture(scope="session")
def sample(tmp_path_factory):
    out = tmp_path_factory.mktemp("align_sample")
    table, doc = _align(SAMPLE / "recording.mcap", out)
    truth = json.loads((SAMPLE / "truth.json").read_text())
    trace = pl.read_parquet(SAMPLE / "truth_trace.parquet")
    return {"out": out, "table": table, "doc": doc, "truth": truth, "trace": trace}


OTHER_BUS = {"engine_sa": "0x05", "transmission_sa": "0x12", "cab_sa": "0x27",
             "fuel_lag_s": "0.35", "fuel_average_s": "0.5", "seed": "11"}


@pytest.fixture(scope="session")
def other_bus(tmp_path_factory):
    """A synthetic bus that differs from the sample: other source addresses, another
    fuel-signal lag and averaging window (synthesised with a modified pipeline.toml)."""
    out = tmp_path_factory.mktemp("align_other")
    text = SHIPPED.read_text()
    section = text.index("[synth]")
    head, tail = text[:section], text[section:]
    for key, value in OTHER_BUS.items():
        tail, n = re.subn(rf"(?m)^{key}\s*=\s*[^#\n]*", f"{key} = {value}   ", tail, count=1)
        assert n == 1, key
    config = out / "pipeline.toml"
    # paths in pipeline.toml are relative to it: point them at the shipped tree
    text = head + tail
    for rel in ("simulation/buses/city12.toml", "dbc/j1939.dbc"):
        text = text.replace(f'"{rel}"', json.dumps(str(ROOT / rel)))
    config.write_text(text)
    assert main(["--config", str(config), "synth", "-o", str(out / "rec"), "--minutes", "8",
                 "--no-log"]) == 0
    table, doc = _align(out / "rec" / "recording.mcap", out, config)
    truth = json.loads((out / "rec" / "truth.json").read_text())
    return {"table": table, "doc": doc, "truth": truth}


def _truth_at(table: pl.DataFrame, trace: pl.DataFrame, column, instant: str | None = None
              ) -> np.ndarray:
    """The truth trace's ``column`` at the table's times, each row value at the instant it
    belongs to (simulation.synth.sample_times_s: torques at the step's midpoint, ...);
    ``instant`` names the column whose instants a derived one shares."""
    from simulation.synth import sample_times_s

    t = table["time_s"].to_numpy() - START_S
    values = column(trace) if callable(column) else trace[column].to_numpy()
    at = sample_times_s(trace, "forward").get(instant or column if isinstance(column, str)
                                              else instant, trace["time_s"].to_numpy())
    return np.interp(t, at, np.asarray(values, float))


# ---- the contract --------------------------------------------------------------------------
def test_columns_and_time_base(sample):
    table, doc = sample["table"], sample["doc"]
    assert table.columns == COLUMNS
    dt = np.diff(table["time_s"].to_numpy())
    assert np.allclose(dt, doc["settings"]["dt_s"], atol=1e-6)
    eec1 = pl.read_parquet(sample["out"] / "decoded" / "EEC1.parquet")["timestamp_s"]
    assert table["time_s"][0] == pytest.approx(eec1.min())
    assert eec1.max() - table["time_s"][-1] < doc["settings"]["dt_s"]
    for key in ("stage", "version", "inputs", "settings", "status", "identified",
                "not_identified", "counts", "plots", "elapsed_s"):
        assert key in doc
    assert doc["stage"] == "align" and doc["status"] == "ok"
    assert doc["identified"]["reference_torque_nm"] == {"value": 1300.0, "source": "EC1 SPN 544"}
    assert doc["identified"]["engine_inertia_kg_m2"] == pytest.approx(
        sample["truth"]["engine"]["inertia_kg_m2"])


def test_derived_torques_follow_spn_definitions(sample):
    table = sample["table"]
    ref = table["reference_torque_nm"].to_numpy()
    act, fric, para = (table[c].to_numpy() for c in
                       ("actual_torque_pct", "friction_torque_pct", "parasitic_loss_pct"))
    ok = np.isfinite(act + fric + para)
    assert ok.mean() > 0.99
    np.testing.assert_allclose(table["engine_brake_torque_nm"].to_numpy()[ok],
                               ((act - fric) * ref / 100)[ok])
    np.testing.assert_allclose(table["engine_friction_raw_torque_nm"].to_numpy()[ok],
                               ((fric - para) * ref / 100)[ok])
    # the bare engine: indicated − the smooth friction curve fitted to SPN 514 − SPN 2978
    np.testing.assert_allclose(table["engine_map_torque_nm"].to_numpy()[ok],
                               (act * ref / 100 - table["engine_friction_torque_nm"].to_numpy())[ok])
    curve = sample["doc"]["identified"]["friction"]
    n = table["engine_speed_rpm"].to_numpy()[ok] / 1000.0
    np.testing.assert_allclose(table["engine_friction_torque_nm"].to_numpy()[ok],
                               np.polyval(curve["coefficients_nm"], n), rtol=1e-3)
    omega = table["engine_speed_rpm"].to_numpy() * 2 * np.pi / 60
    np.testing.assert_allclose(table["engine_power_kw"].to_numpy()[ok],
                               (table["engine_brake_torque_nm"].to_numpy() * omega / 1000)[ok])


def test_map_torque_matches_truth_within_resolution(sample):
    """engine_map_torque_nm = truth indicated − friction. SPNs 513, 514 and 2978 come in 1 %
    steps of the reference torque; with the friction as a smooth curve over speed the bias
    left is a fraction of a step (sample by sample it was ~5 N m, up to 18 at idle)."""
    table, trace = sample["table"], sample["trace"]
    truth = _truth_at(table, trace, lambda t: t["engine_indicated_torque_nm"].to_numpy()
                      - t["engine_friction_torque_nm"].to_numpy(), "engine_indicated_torque_nm")
    d = table["engine_map_torque_nm"].to_numpy() - truth
    # transients: the trace is 10 Hz and the frames are sampled in between; judge the bulk
    d = d[np.isfinite(d)]
    res = 13.0  # 1 % of 1300 N m
    assert abs(np.median(d)) < 0.2 * res
    assert np.percentile(np.abs(d), 90) < 1.5 * res
    friction = _truth_at(table, trace, "engine_friction_torque_nm")
    df = table["engine_friction_torque_nm"].to_numpy() - friction
    assert np.nanpercentile(np.abs(df), 95) < 0.4 * res
    speed = table["engine_speed_rpm"].to_numpy() - _truth_at(table, trace, "engine_speed_rpm")
    assert np.nanpercentile(np.abs(speed), 95) < 5.0


def test_vehicle_channels_match_truth(sample):
    table, trace = sample["table"], sample["trace"]
    v = table["vehicle_speed_m_per_s"].to_numpy() - _truth_at(table, trace, "speed_m_per_s")
    assert np.nanpercentile(np.abs(v), 95) < 0.05
    a = table["acceleration_m_per_s2"].to_numpy() - _truth_at(table, trace, "acceleration_m_per_s2")
    assert abs(np.nanmedian(a)) < 0.01 and np.nanpercentile(np.abs(a), 90) < 0.1
    nu = table["converter_speed_ratio"].to_numpy() - _truth_at(table, trace, "converter_speed_ratio", "engine_speed_rpm")
    assert np.nanpercentile(np.abs(nu), 95) < 0.01
    mass = table["vehicle_mass_kg"].to_numpy()
    assert np.nanmedian(mass) == pytest.approx(sample["truth"]["vehicle"]["mass_kg"], rel=0.01)
    # gearbox ratio in gear, torque converter locked: one of the truth ratios
    locked = (table["lockup_engaged"] == 1) & (table["shift_in_process"] == 0)
    gear = table.filter(locked & table["gearbox_ratio"].is_not_null())
    ratios = np.array(sample["truth"]["vehicle"]["gear_ratios"])
    nearest = np.abs(gear["gearbox_ratio"].to_numpy()[:, None] - ratios[None, :]).min(axis=1)
    assert np.median(nearest) < 0.02


# ---- fuel-signal delay ------------------------------------------------------------------
@pytest.mark.parametrize("bus", ["sample", "other_bus"])
def test_fuel_signal_delay_within_0_1_s(bus, request):
    data = request.getfixturevalue(bus)
    lag = data["doc"]["identified"]["fuel_lag"]
    truth = truth_delay_s(data["truth"])
    assert abs(lag["delay_s"] - truth) < 0.1, (lag, truth)
    assert lag["correlation"] > 0.95
    assert lag["delay_s"] == pytest.approx(lag["dead_time_s"] + lag["time_constant_s"], abs=2e-4)


def test_fuel_rate_is_advanced_by_the_delay(sample):
    table, doc = sample["table"], sample["doc"]
    delay = doc["identified"]["fuel_lag"]["delay_s"]
    steps = delay / doc["settings"]["dt_s"]
    raw = table["fuel_rate_raw_g_per_h"].to_numpy()
    adv = table["fuel_rate_g_per_h"].to_numpy()
    k = int(np.floor(steps))
    f = steps - k
    expect = raw[k:-1] * (1 - f) + raw[k + 1:] * f
    got = adv[: len(expect)]
    ok = np.isfinite(expect) & np.isfinite(got)
    # the advanced signal interpolates the 10 Hz LFE frames, the raw column the grid
    assert np.median(np.abs(got[ok] - expect[ok])) < 5.0
    assert np.nanmean(adv) == pytest.approx(np.nanmean(raw), rel=0.01)


# ---- the sender of each message ------------------------------------------------------------
def test_all_na_node_is_ignored_and_reported(sample):
    sources = sample["doc"]["identified"]["sources"]
    silent = sample["truth"]["injected"]["silent_node"]
    chosen = sources[silent["message"]]
    assert chosen["source_address"] == "0x00"
    rejected = {r["source_address"]: r["why"] for r in chosen["rejected"]}
    assert "all 0xFF" in rejected[f"0x{silent['source_address']:02X}"]


def test_other_source_addresses_are_found(other_bus):
    sources = other_bus["doc"]["identified"]["sources"]
    assert sources["EEC1"]["source_address"] == "0x05"
    assert sources["EC1"]["source_address"] == "0x05"
    assert sources["ETC1"]["source_address"] == "0x12"
    assert sources["CCVS"]["source_address"] == "0x27"
    assert other_bus["doc"]["identified"]["reference_torque_nm"]["value"] == 1300.0


def test_second_sender_with_fewer_frames_is_rejected(sample, tmp_path):
    """A second node sending EEC1 now and then (e.g. a retarder's ECU) is not mixed in."""
    dec = tmp_path / "decoded"
    shutil.copytree(sample["out"] / "decoded", dec)
    eec1 = pl.read_parquet(dec / "EEC1.parquet")
    intruder = eec1.gather_every(50).with_columns(
        pl.lit(0x0F, pl.UInt8).alias("source_address"),
        (pl.col("engine_speed_rpm") * 0 + 3000.0).alias("engine_speed_rpm"))
    pl.concat([eec1, intruder]).sort("timestamp_s").write_parquet(dec / "EEC1.parquet")
    cfg, assumed = _cfg()
    result = align(dec, cfg, assumed)
    src = result.report["identified"]["sources"]["EEC1"]
    assert src["source_address"] == "0x00"
    assert [r["source_address"] for r in src["rejected"]] == ["0x0F"]
    assert result.table["engine_speed_rpm"].max() < 2800


# ---- faults and missing messages --------------------------------------------------------
def test_spikes_are_rejected_and_counted(sample):
    spikes = sample["doc"]["counts"]["spikes_rejected"]
    injected = sample["truth"]["injected"]["faults"]
    for signal, faults in injected.items():
        got = spikes.get(signal, 0)
        # every injected outlier is a lone spike; a few land next to a gap or each other
        assert 0.8 * faults["outlier"] <= got <= faults["outlier"] + 2, (signal, got, faults)
    assert set(spikes) <= set(injected)


@pytest.mark.parametrize("gone", [["LFE"], ["EC1"], ["ETC1"], ["CCVS"], ["EEC3"],
                                  ["LFE", "EC1", "ETC1", "CCVS"]])
def test_missing_message_is_named_and_the_rest_runs(sample, tmp_path, gone):
    dec = tmp_path / "decoded"
    shutil.copytree(sample["out"] / "decoded", dec)
    for name in gone:
        (dec / f"{name}.parquet").unlink()
    out = tmp_path / "aligned.parquet"
    assert main(["align", str(dec), "-o", str(out), "--quiet"]) == 0
    doc = json.loads(out.with_suffix(".json").read_text())
    table = pl.read_parquet(out)
    assert doc["status"] == "partial"
    assert set(gone) <= set(doc["identified"]["missing_messages"])
    assert table.columns == COLUMNS and table["engine_speed_rpm"].null_count() < 100
    lost = {"LFE": ["fuel_rate_g_per_h", "fuel_rate_raw_g_per_h"],
            "EC1": ["engine_map_torque_nm", "reference_torque_nm"],
            "ETC1": ["converter_speed_ratio", "gearbox_ratio"],
            "CCVS": ["vehicle_speed_m_per_s", "acceleration_m_per_s2"],
            "EEC3": ["engine_brake_torque_nm", "engine_map_torque_nm"]}
    for name in gone:
        for col in lost[name]:
            assert table[col].null_count() == table.height, (name, col)
    text = json.dumps(doc["not_identified"])
    for name in gone:
        assert name in text or {"EC1": "PGN 65251", "LFE": "PGN 65266"}[name] in text
    if "LFE" in gone:
        assert doc["identified"]["fuel_lag"]["delay_s"] is None


def test_reference_torque_from_pipeline_toml_without_ec1(sample, tmp_path):
    dec = tmp_path / "decoded"
    shutil.copytree(sample["out"] / "decoded", dec)
    (dec / "EC1.parquet").unlink()
    cfg, assumed = _cfg()
    result = align(dec, {**cfg, "fallback_reference_torque_nm": 1250.0}, assumed)
    ref = result.report["identified"]["reference_torque_nm"]
    assert ref == {"value": 1250.0, "source": "pipeline.toml"}
    assert result.table["reference_torque_nm"].drop_nulls().unique().to_list() == [1250.0]


def test_not_a_decoded_folder_is_one_line(tmp_path, capsys):
    assert main(["align", str(tmp_path / "nothing"), "-o", str(tmp_path / "a.parquet")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if line.startswith("busmap: error:")]
    assert len(errors) == 1 and "nothing" in errors[0]
    (tmp_path / "dec").mkdir()
    (tmp_path / "dec" / "EEC1.parquet").write_text("not parquet")
    assert main(["align", str(tmp_path / "dec"), "-o", str(tmp_path / "a.parquet")]) == 2
    assert "EEC1.parquet" in capsys.readouterr().err


# ---- resampling --------------------------------------------------------------------------
def test_resample_linear_nulls_across_gaps():
    t = np.array([0.0, 1.0, 2.0, 5.0, 6.0])
    x = np.array([0.0, 10.0, 20.0, 50.0, 60.0])
    grid = np.arange(-0.5, 6.6, 0.5)
    y = resample_linear(t, x, grid, max_gap_s=1.5)
    expect = np.interp(grid, t, x)
    inside = (grid >= 0) & (grid <= 6) & ~((grid > 2) & (grid < 5))
    np.testing.assert_allclose(y[inside], expect[inside])
    assert np.isnan(y[~inside]).all()


def test_resample_hold_keeps_the_last_state_until_stale():
    t = np.array([0.0, 1.0, 4.0])
    x = np.array([1.0, 2.0, 3.0])
    y = resample_hold(t, x, np.array([-0.1, 0.0, 0.9, 1.0, 1.5, 2.5, 4.0]), max_gap_s=1.0)
    np.testing.assert_array_equal(y[1:5], [1, 1, 2, 2])
    assert np.isnan(y[[0, 5]]).all() and y[6] == 3


def test_despike_only_lone_spikes():
    t = np.arange(200) * 0.02
    x = np.sin(t) * 100
    x[50] += 80          # lone spike
    x[120:140] += 80     # a real step up and down (20 samples)
    y, n = despike(t, x, 0.15)
    assert n == 1 and np.isnan(y[50]) and np.isfinite(np.delete(y, 50)).all()


def test_despike_leaves_a_noisy_signal_alone():
    """A real engine's fuel rate jitters from frame to frame (the truck log: ±2 L/h at
    10 Hz); its jitter is no spike, a frame far outside it is."""
    rng = np.random.default_rng(2)
    t = np.arange(3000) * 0.1
    x = 10 + 3 * np.sin(t / 5) + rng.normal(0, 1.0, len(t))
    y, n = despike(t, x, 0.15, 8.0)
    assert n == 0
    x[1000] += 30
    y, n = despike(t, x, 0.15, 8.0)
    assert n == 1 and np.isnan(y[1000])


@pytest.mark.parametrize("sends_2978", [False, True])
def test_net_torque_follows_known_auxiliaries_that_switch(sends_2978):
    """What SPN 514 counts at each sample (align.counted_torque_nm): the friction curve plus
    the known auxiliaries of that moment. A 60 N m load switching every 30 s is inside SPN
    514 (1 % steps of 1400 N m); without SPN 2978 the curve alone misses it by ~30 N m RMS,
    the sample's own SPN 514 averaged over 1 s by less than a step."""
    from identification.align import FrictionCurve, counted_torque_nm, friction_bins

    ref = 1400.0
    t = np.arange(0.0, 1200.0, 0.1)
    rng = np.random.default_rng(5)
    n = 1200.0 + 400.0 * np.sin(t / 37.0) + rng.normal(0.0, 5.0, t.size)
    friction = 40.0 + 50.0 * (n / 1000.0) + 25.0 * (n / 1000.0) ** 2
    known = np.where((t // 30.0) % 2 == 1, 60.0, 0.0)
    fric_pct = np.round((friction + known) / ref * 100.0)
    para_pct = np.round(known / ref * 100.0) if sends_2978 else np.full(t.size, np.nan)
    reported = (fric_pct - np.nan_to_num(para_pct)) * ref / 100.0
    curve = FrictionCurve(2, 10).fit(friction_bins(n, reported, 50.0))
    counted = counted_torque_nm(curve.predict(n), reported, fric_pct, para_pct, ref, 11)
    rms = lambda x: float(np.sqrt(np.mean(x ** 2)))  # noqa: E731
    assert rms(counted - friction - known) < 0.5 * ref / 100.0
    if not sends_2978:
        assert rms(curve.predict(n) - friction - known) > 25.0  # the case the window is for
