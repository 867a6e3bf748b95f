"""points: steady labels, mergeable per-bin statistics, unbiased bin medians.

Against the synthetic bus's truth (recordings/sample: truth_trace.parquet holds the true fuel
rate the LFE signal lags behind)."""
from __future__ import annotations

import json
import shutil

import numpy as np
from scipy.stats import trim_mean
import polars as pl
import pytest

from acquisition.cli import main
from acquisition.settings import SHIPPED, Settings
from identification.points import (REASONS, PointStats, _hist_median, accumulate, bin_table, stage_settings,
                                   label_steady, merge_points, points, read_points)

SAMPLE = SHIPPED.parent / "recordings" / "sample"
START_S = Settings.load(SHIPPED).get("synth.start_ns") / 1e9
CFG = stage_settings(Settings.load(SHIPPED))
FRICTION_NONE = pl.DataFrame(schema={"friction_bin": pl.Int32, "n": pl.Int64,
                                     "sum_speed_rpm": pl.Float64, "sum_friction_nm": pl.Float64})


@pytest.fixture(scope="session")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("points")
    assert main(["decode", str(SAMPLE / "recording.mcap"), "-o", str(out / "decoded"), "--quiet"]) == 0
    assert main(["align", str(out / "decoded"), "-o", str(out / "aligned.parquet"), "--quiet"]) == 0
    assert main(["points", str(out / "aligned.parquet"), "-o", str(out / "points"), "--quiet"]) == 0
    aligned = pl.read_parquet(out / "aligned.parquet")
    trace = pl.read_parquet(SAMPLE / "truth_trace.parquet")
    truth = np.interp(aligned["time_s"].to_numpy() - START_S, trace["time_s"].to_numpy(),
                      trace["fuel_rate_g_per_h"].to_numpy())
    return {"out": out, "aligned": aligned, "truth_fuel": truth,
            "doc": json.loads((out / "points" / "points.json").read_text())}


def _dt(aligned):
    return float(np.median(np.diff(aligned["time_s"].to_numpy())))


def test_files_and_json(run):
    folder = run["out"] / "points"
    bins = pl.read_parquet(folder / "bins.parquet")
    assert bins.columns == ["speed_bin", "torque_bin", "n", "time_s", "sum_speed_rpm",
                            "sum_indicated_torque_nm", "sum_fuel_g_per_h", "sum2_fuel_g_per_h"]
    assert pl.read_parquet(folder / "friction.parquet").columns == [
        "friction_bin", "n", "sum_speed_rpm", "sum_friction_nm"]
    assert pl.read_parquet(folder / "hist.parquet").columns == ["speed_bin", "torque_bin",
                                                                "fuel_q", "count"]
    samples = pl.read_parquet(folder / "samples.parquet")
    doc = run["doc"]
    assert doc["stage"] == "points" and doc["status"] == "ok"
    c = doc["counts"]
    # nothing dropped silently: steady + every transient reason = all samples
    assert c["steady"] + sum(c["transient"].values()) == c["samples"] == run["aligned"].height
    assert samples.height == c["steady"] == bins["n"].sum()
    assert set(c["transient"]) == set(REASONS)


def test_coverage_idle_cruise_and_ramps(run):
    """A 20-min city drive gives idle, cruise and quasi-steady acceleration bins."""
    table = bin_table(read_points(run["out"] / "points"))
    full = table.filter(pl.col("n") >= 10)
    assert full.height >= 40
    assert full["engine_speed_rpm"].min() < 650            # idle
    assert full["engine_speed_rpm"].max() > 1100           # above cruise
    assert full["torque_nm"].max() > 0.5 * 1300            # high load (accelerations)


def test_transients_are_never_steady(run):
    lab = label_steady(run["aligned"], CFG)
    assert not lab.filter(pl.col("shift_in_process") == 1)["steady"].any()
    assert not lab.filter(pl.col("actual_torque_pct") <= 0)["steady"].any()
    assert not lab.filter(pl.col("fuel_rate_g_per_h").is_null())["steady"].any()
    # a steady sample has steady neighbours: speed hardly moves around it
    st = lab.with_columns(pl.col("engine_speed_rpm").diff().abs().alias("d")).filter("steady")
    assert st["d"].quantile(0.99) < 15.0


def test_bin_medians_are_unbiased_against_truth(run):
    """Per bin, the median of the delay-compensated LFE rate against the median of the
    true fuel rate at the same samples: the fuel map later needs 1 % median / 3 % p95."""
    lab = label_steady(run["aligned"].with_columns(pl.Series("fuel_true", run["truth_fuel"])), CFG)
    st = lab.filter("steady").with_columns(
        (pl.col("engine_speed_rpm") / CFG["speed_bin_rpm"]).floor().alias("sb"),
        (pl.col("engine_map_torque_nm") / CFG["torque_bin_nm"]).floor().alias("tb"))
    g = (st.group_by("sb", "tb").agg(pl.len().alias("n"), pl.col("fuel_rate_g_per_h").median(),
                                     pl.col("fuel_true").median()).filter(pl.col("n") >= 10))
    err = ((g["fuel_rate_g_per_h"] - g["fuel_true"]) / g["fuel_true"] * 100).to_numpy()
    assert abs(np.median(err)) < 0.3
    assert np.median(np.abs(err)) < 0.6
    assert np.percentile(np.abs(err), 95) < 3.0


def test_without_fuel_lag_compensation_medians_are_worse(run):
    """The compensation matters: the raw (lagging) fuel rate scatters more."""
    a = run["aligned"]
    lab_raw = label_steady(a.with_columns(pl.col("fuel_rate_raw_g_per_h").alias("fuel_rate_g_per_h")), CFG)
    lab = label_steady(a, CFG)
    truth = pl.Series("fuel_true", run["truth_fuel"])
    def spread(lab):
        st = lab.with_columns(truth).filter("steady")
        return float(((st["fuel_rate_g_per_h"] - st["fuel_true"]) / st["fuel_true"]).abs().median())
    assert spread(lab) < 0.8 * spread(lab_raw)


def test_merging_parts_equals_the_whole(run):
    a, dt = run["aligned"], _dt(run["aligned"])
    lab = label_steady(a, CFG)
    whole = accumulate(lab, CFG, dt)
    rng = np.random.default_rng(3)
    cuts = np.sort(rng.choice(np.arange(1, lab.height), 4, replace=False))
    edges = [0, *cuts.tolist(), lab.height]
    parts = [accumulate(lab.slice(lo, hi - lo), CFG, dt) for lo, hi in zip(edges, edges[1:])]
    merged = merge_points(parts)
    assert merged.hist.equals(whole.hist)
    mb, wb = merged.bins, whole.bins
    assert mb.select("speed_bin", "torque_bin", "n").equals(wb.select("speed_bin", "torque_bin", "n"))
    for col in ("time_s", "sum_speed_rpm", "sum_indicated_torque_nm", "sum_fuel_g_per_h",
                "sum2_fuel_g_per_h"):
        np.testing.assert_allclose(mb[col].to_numpy(), wb[col].to_numpy(), rtol=1e-12)
    assert merged.friction.select("friction_bin", "n").equals(whole.friction.select("friction_bin", "n"))
    np.testing.assert_allclose(merged.friction["sum_friction_nm"].to_numpy(),
                               whole.friction["sum_friction_nm"].to_numpy(), rtol=1e-12)
    tm, tw = bin_table(merged), bin_table(whole)
    assert tm.select("fuel_rate_g_per_h", "fuel_median_g_per_h", "mad_g_per_h", "n").equals(
        tw.select("fuel_rate_g_per_h", "fuel_median_g_per_h", "mad_g_per_h", "n"))
    # the bare-engine torque comes from the friction curve of the merged statistics
    np.testing.assert_allclose(tm["torque_nm"].to_numpy(), tw["torque_nm"].to_numpy(), rtol=1e-9)
    assert merged.counts["steady"] == whole.counts["steady"]
    assert merged.counts["transient"] == whole.counts["transient"]


def _split_decoded(src, dst_a, dst_b, cut_s):
    for d in (dst_a, dst_b):
        d.mkdir()
    for f in src.glob("*.parquet"):
        t = pl.read_parquet(f)
        t.filter(pl.col("timestamp_s") < cut_s).write_parquet(dst_a / f.name)
        t.filter(pl.col("timestamp_s") >= cut_s).write_parquet(dst_b / f.name)


def test_recording_split_at_a_standstill_gives_the_same_bins(run, tmp_path):
    a = run["aligned"]
    v = a["vehicle_speed_m_per_s"].fill_null(1.0).to_numpy()
    t = a["time_s"].to_numpy()
    still = np.convolve(v < 0.05, np.ones(100), "same") >= 100  # 10 s standing
    mid = np.flatnonzero(still & (t > t[0] + 0.4 * (t[-1] - t[0])))[0]
    cut = float(t[mid])
    _split_decoded(run["out"] / "decoded", tmp_path / "a", tmp_path / "b", cut)
    dirs = []
    for part in ("a", "b"):
        assert main(["align", str(tmp_path / part), "-o", str(tmp_path / f"{part}.parquet"),
                     "--quiet"]) == 0
        assert main(["points", str(tmp_path / f"{part}.parquet"), "-o",
                     str(tmp_path / f"p{part}"), "--quiet"]) == 0
        dirs.append(str(tmp_path / f"p{part}"))
    assert main(["points", "--merge", *dirs, "-o", str(tmp_path / "merged"), "--quiet"]) == 0
    merged = bin_table(read_points(tmp_path / "merged"))
    whole = bin_table(read_points(run["out"] / "points"))
    j = whole.join(merged, on=["speed_bin", "torque_bin"], how="full", suffix="_m", coalesce=True)
    dn = (j["n"].fill_null(0) - j["n_m"].fill_null(0)).abs()
    # at the cut each part loses up to half a window at its edge, plus a frame or two
    window = int(round(CFG["window_s"] / _dt(a))) | 1
    assert dn.sum() <= 2 * window + 4
    both = j.filter((pl.col("n") >= 20) & (pl.col("n_m") >= 20))
    rel = ((both["fuel_rate_g_per_h"] - both["fuel_rate_g_per_h_m"]) / both["fuel_rate_g_per_h"]).abs()
    assert rel.max() < 0.01
    doc = json.loads((tmp_path / "merged" / "points.json").read_text())
    assert doc["counts"]["parts"] == 2


def test_histogram_median_and_mad_are_exact():
    rng = np.random.default_rng(5)
    rows = []
    for b in range(30):
        n = 5 * int(rng.integers(1, 8))  # a multiple of 5: the 20 % trim cuts whole samples
        rows.append((b, rng.integers(0, 20, n)))
    hist = pl.DataFrame({"speed_bin": np.concatenate([[b] * len(v) for b, v in rows]),
                         "torque_bin": 0, "fuel_q": np.concatenate([v for _, v in rows])}
                        ).group_by("speed_bin", "torque_bin", "fuel_q").agg(pl.len().alias("count"))
    med = _hist_median(hist, "fuel_q", ["speed_bin", "torque_bin"]).sort("speed_bin")
    np.testing.assert_allclose(med["median"].to_numpy(), [np.median(v) for _, v in rows])
    stats = PointStats(hist.group_by("speed_bin", "torque_bin").agg(
        pl.col("count").sum().alias("n"), pl.lit(0.0).alias("time_s"),
        pl.lit(1000.0).alias("sum_speed_rpm"), pl.lit(0.0).alias("sum_indicated_torque_nm"),
        (pl.col("fuel_q") * pl.col("count")).sum().cast(pl.Float64).alias("sum_fuel_g_per_h"),
        pl.lit(0.0).alias("sum2_fuel_g_per_h")), hist, FRICTION_NONE,
        settings={"fuel_quantum_g_per_h": 2.0, "fuel_trim_share": 0.2,
                  "friction": {"degree": 2, "min_samples": 10}})
    table = bin_table(stats).sort("speed_bin")
    mads = [np.median(np.abs(v - np.median(v))) * 2.0 for _, v in rows]
    np.testing.assert_allclose(table["mad_g_per_h"].to_numpy(), mads)
    np.testing.assert_allclose(table["fuel_median_g_per_h"].to_numpy(),
                               [np.median(v) * 2.0 for _, v in rows])
    np.testing.assert_allclose(table["fuel_rate_g_per_h"].to_numpy(),
                               [trim_mean(v, 0.2) * 2.0 for _, v in rows])
    assert table["torque_nm"].is_nan().all()  # no friction statistics: no bare-engine torque


def test_merge_refuses_different_bins(run):
    stats = read_points(run["out"] / "points")
    other = PointStats(stats.bins, stats.hist, stats.friction, stats.counts,
                       {**stats.settings, "speed_bin_rpm": 100.0})
    with pytest.raises(Exception, match="speed_bin_rpm"):
        merge_points([stats, other])


def test_without_lfe_says_so(run, tmp_path):
    dec = tmp_path / "decoded"
    shutil.copytree(run["out"] / "decoded", dec)
    (dec / "LFE.parquet").unlink()
    assert main(["align", str(dec), "-o", str(tmp_path / "aligned.parquet"), "--quiet"]) == 0
    assert main(["points", str(tmp_path / "aligned.parquet"), "-o", str(tmp_path / "p"), "--quiet"]) == 0
    doc = json.loads((tmp_path / "p" / "points.json").read_text())
    assert doc["status"] == "not_identified"
    assert any("LFE" in item["why"] for item in doc["not_identified"])
    assert doc["counts"]["transient"]["missing_signal"] == doc["counts"]["samples"]


def test_bad_input_is_one_line(tmp_path, capsys):
    assert main(["points", str(tmp_path / "none.parquet"), "-o", str(tmp_path / "p")]) == 2
    assert main(["points", "--merge", str(tmp_path), "-o", str(tmp_path / "p")]) == 2
    pl.DataFrame({"x": [1.0]}).write_parquet(tmp_path / "x.parquet")
    assert main(["points", str(tmp_path / "x.parquet"), "-o", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if line.startswith("busmap: error:")]
    assert len(errors) == 3 and "engine_speed_rpm" in errors[2]
