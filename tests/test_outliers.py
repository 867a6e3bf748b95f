"""outliers: known outliers injected into a clean point set from the truth fuel map are
rejected, and almost nothing else is."""
from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest
from scipy.interpolate import griddata

from acquisition.cli import main
from acquisition.settings import SHIPPED, Settings
from identification.outliers import bisquare_weights, reject, speed_bands
from simulation.maps import read_vmap

SAMPLE = SHIPPED.parent / "recordings" / "sample"
CFG = Settings.load(SHIPPED).section("identification.outliers")


def clean_points(seed: int, noise: float = 0.005) -> pl.DataFrame:
    """Bins on a grid inside the truth map, fuel = truth map × (1 + N(0, noise))."""
    vmap = read_vmap(SAMPLE / "truth.vmap")
    rng = np.random.default_rng(seed)
    s, t = np.meshgrid(np.arange(625, 1800, 50.0), np.arange(-25, 1000, 25.0), indexing="ij")
    s, t = s.ravel(), t.ravel()
    fuel = griddata((vmap.speed_rpm, vmap.torque_nm), vmap.fuel_g_per_h, (s, t), method="linear")
    keep = np.isfinite(fuel) & (fuel > 100)
    s, t, fuel = s[keep], t[keep], fuel[keep]
    keep = rng.random(len(s)) < 0.5  # a drive visits part of the map
    s, t, fuel = s[keep], t[keep], fuel[keep] * (1 + rng.normal(0, noise, keep.sum()))
    return pl.DataFrame({"speed_bin": (s // 50).astype(np.int32), "torque_bin": (t // 25).astype(np.int32),
                         "engine_speed_rpm": s, "torque_nm": t, "fuel_rate_g_per_h": fuel,
                         "mad_g_per_h": fuel * noise, "n": np.full(len(s), 30, np.int64),
                         "time_s": np.full(len(s), 3.0)})


def inject(table: pl.DataFrame, share: float, seed: int) -> tuple[pl.DataFrame, np.ndarray]:
    rng = np.random.default_rng(seed)
    bad = rng.random(table.height) < share
    factor = np.where(bad, 1 + rng.choice([-1, 1], table.height) * rng.uniform(0.1, 0.3, table.height), 1.0)
    return table.with_columns(pl.col("fuel_rate_g_per_h") * pl.Series(factor)), bad


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_injected_outliers_are_rejected_and_little_else(seed):
    table, bad = inject(clean_points(seed), 0.05, seed + 100)
    result, counts = reject(table, CFG)
    rejected = result["rejected"].to_numpy()
    recall = rejected[bad].mean()
    false_rate = rejected[~bad].mean()
    print(f"seed {seed}: {table.height} bins, {bad.sum()} outliers, recall {recall:.3f}, "
          f"false rejections {false_rate:.4f}")
    assert bad.sum() >= 5
    assert recall >= 0.9
    assert false_rate <= 0.02
    assert (result.filter(pl.col("rejected"))["reason"] == "bisquare").all()
    assert counts["rejected"]["bisquare"] == rejected.sum()
    assert counts["accepted"] + sum(counts["rejected"].values()) == counts["bins"]


def test_clean_set_keeps_almost_everything():
    table = clean_points(7)
    result, counts = reject(table, CFG)
    assert counts["rejected"]["bisquare"] <= 0.01 * table.height
    w = result["weight"].to_numpy()
    assert np.median(w) > 0.9


def test_too_few_and_fuel_cut_bins_have_their_reason():
    table = clean_points(4)
    n = table["n"].to_numpy().copy()
    n[:3] = 2
    fuel = table["fuel_rate_g_per_h"].to_numpy().copy()
    fuel[3:5] = 0.0
    table = table.with_columns(pl.Series("n", n), pl.Series("fuel_rate_g_per_h", fuel))
    result, counts = reject(table, CFG)
    assert result["reason"][:3].to_list() == ["too_few_samples"] * 3
    assert result["reason"][3:5].to_list() == ["fuel_cut"] * 2
    assert counts["rejected"]["too_few_samples"] == 3 and counts["rejected"]["fuel_cut"] == 2
    assert counts["samples_in_rejected_bins"]["too_few_samples"] == 6


def test_bisquare_weights_and_bands():
    w = bisquare_weights(np.array([0.0, 3.0, 6.0, -7.0]), np.ones(4), 6.0)
    np.testing.assert_allclose(w, [1.0, 0.5625, 0.0, 0.0])
    bands = speed_bands(np.array([600, 610, 620, 1000, 1010, 1020, 1030, 1500.0]), 100, 3)
    assert bands.tolist() == [0, 0, 0, 1, 1, 1, 1, 1]


def test_cli_on_the_sample(tmp_path):
    out = tmp_path
    assert main(["decode", str(SAMPLE / "recording.mcap"), "-o", str(out / "decoded"), "--quiet"]) == 0
    assert main(["align", str(out / "decoded"), "-o", str(out / "aligned.parquet"), "--quiet"]) == 0
    assert main(["points", str(out / "aligned.parquet"), "-o", str(out / "points"), "--quiet"]) == 0
    assert main(["outliers", str(out / "points"), "-o", str(out / "outliers"), "--quiet"]) == 0
    doc = json.loads((out / "outliers" / "outliers.json").read_text())
    clean = pl.read_parquet(out / "outliers" / "clean.parquet")
    assert doc["stage"] == "outliers" and doc["status"] == "ok"
    assert (out / doc["plots"][0]["file"]).is_file()
    for col in ("engine_speed_rpm", "torque_nm", "fuel_rate_g_per_h", "mad_g_per_h", "n",
                "time_s", "weight", "rejected", "reason"):
        assert col in clean.columns
    # the synthetic bus's steady bins are clean: only thin bins go
    assert doc["counts"]["rejected"]["bisquare"] <= 0.05 * clean.height
    assert doc["counts"]["accepted"] >= 40


def test_bad_input_is_one_line(tmp_path, capsys):
    assert main(["outliers", str(tmp_path / "nothing"), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert [line for line in err.splitlines() if line.startswith("busmap: error:")]
