"""busmap fuelmodel: VT-CPFM-1 and CMEM estimators, and the stage on synthetic drives.

Tolerances: coefficients generated from a known VT-CPFM are recovered within 2 %; on the
synthetic bus (an ideal logger: no fuel-signal averaging) the unsmoothed R² is > 0.9 and the
total fuel within 5 %; with the paper's α = 0.1 smoothing R² and slope lie in (0.3, 1.0]
(the smoothing lags a fuel signal that is not itself smoothed: lower than the paper's
0.70-0.85); the fuel-optimal cruise speed lies in 20-70 km/h (the paper: 40-50).
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from acquisition.settings import Settings
from identification.fuelmodel import CMEM, VTCPFM, exponential_smoothing, run_stage


def _busmap(*args):
    exe = Path(sys.executable).with_name("busmap")
    subprocess.run([str(exe), *map(str, args)], check=True, capture_output=True, text=True)


def test_vtcpfm_recovers_known_coefficients():
    rng = np.random.default_rng(0)
    p = rng.uniform(-80, 250, 5000)
    a0, a1, a2 = 0.6, 0.055, 1.2e-4
    y = np.where(p >= 0, a0 + a1 * p + a2 * p ** 2, a0) + rng.normal(0, 0.05, p.size)
    m = VTCPFM(a2_min=1e-6).fit(p, y)
    assert m.a0_ == pytest.approx(a0, rel=0.02)
    assert m.a1_ == pytest.approx(a1, rel=0.02)
    assert m.a2_ == pytest.approx(a2, rel=0.02)
    assert not m.bound_active_
    assert m.score(p, y) > 0.99


def test_vtcpfm_is_never_affine():
    rng = np.random.default_rng(1)
    p = rng.uniform(0, 200, 2000)
    y = 0.5 + 0.05 * p - 5e-5 * p ** 2 + rng.normal(0, 0.02, p.size)   # concave data
    m = VTCPFM(a2_min=1e-5).fit(p, y)
    assert m.a2_ >= 1e-5 and m.bound_active_
    assert m.a2_unconstrained_ < 0
    with pytest.raises(ValueError):
        VTCPFM(a2_min=0.0)


def test_cmem_recovers_its_friction_factor():
    rng = np.random.default_rng(2)
    p = rng.uniform(-50, 200, 3000)
    n = rng.uniform(10, 35, 3000)
    truth = CMEM(9.0)
    truth.k_kj_per_rev_l_ = 0.2
    y = truth.predict(p, n) + rng.normal(0, 0.03, p.size)
    assert CMEM(9.0).fit(p, n, y).k_kj_per_rev_l_ == pytest.approx(0.2, rel=0.02)


def test_exponential_smoothing_is_eq15():
    x = np.array([0.0, 10.0, 10.0, np.nan, 10.0])
    s = exponential_smoothing(x, 0.1)
    assert s[0] == 0 and s[1] == pytest.approx(1.0) and s[2] == pytest.approx(1.9)
    assert s[3] == pytest.approx(0.1 * 10 + 0.9 * 1.9)   # a gap holds the last input


@pytest.fixture(scope="session")
def drives(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuelmodel")
    out = []
    for seed in (4, 5):
        rec = root / f"rec{seed}"
        _busmap("synth", "-o", rec, "--minutes", 12, "--seed", seed, "--no-log")
        _busmap("decode", rec / "recording.mcap", "-o", root / f"out{seed}" / "decoded")
        _busmap("align", root / f"out{seed}" / "decoded", "-o", root / f"out{seed}" / "aligned.parquet")
        _busmap("road", root / f"out{seed}" / "aligned.parquet", "--dem", rec, "-o",
                root / f"out{seed}" / "road", "--quiet")
        out.append(root / f"out{seed}")
    s = Settings.load()
    return {"root": root, "outs": out, "cfg": s.section("identification.fuelmodel"),
            "assumed": s.section("identification.assumed")}


def test_single_drive_fit_and_validation(drives):
    out = drives["outs"][0]
    doc = run_stage([out / "aligned.parquet"], out / "fuelmodel", drives["cfg"], drives["assumed"],
                    [out / "road"], out / "bus.toml")
    ident = doc["identified"]
    vt = ident["vtcpfm"]
    assert vt["a2_g_per_s_per_kw2"] >= drives["cfg"]["a2_min_g_per_s_per_kw2"] > 0
    assert 0.02 < vt["a1_g_per_s_per_kw"] < 0.1       # 1/(eta LHV): eta 0.25-0.9 at the wheel
    for row in ident["validation"]:
        print(row)
        assert row["r2_unsmoothed"] > 0.9
        assert row["total_ratio"] == pytest.approx(1.0, abs=0.05)
        assert 0.3 < row["r2"] <= 1.0 and 0.3 < row["slope"] <= 1.0
    for model, v in ident["cruise_optimum_km_per_h"].items():
        assert 20 <= v <= 70, (model, v)
    assert ident["sources"][0]["grade"].startswith("road.parquet")
    assert "assumed" in ident["sources"][0]["road_load"]
    for f in ("fuelmodel.json", "validation.parquet", "cruise.parquet", "estimate_vs_measured.png",
              "cruise.png"):
        assert (out / "fuelmodel" / f).is_file()


def test_series_calibration_over_two_drives(drives):
    a, b = drives["outs"]
    cfg, assumed = drives["cfg"], drives["assumed"]
    series = run_stage([a / "aligned.parquet", b / "aligned.parquet"], drives["root"] / "series",
                       cfg, assumed, [a / "road", b / "road"])
    single = run_stage([a / "aligned.parquet"], drives["root"] / "single_a", cfg, assumed, [a / "road"])
    assert series["identified"]["vtcpfm"]["mode"] == "series"
    assert series["identified"]["vtcpfm"]["n"] > single["identified"]["vtcpfm"]["n"]
    rows = [r for r in series["identified"]["validation"] if r["model"] == "VT-CPFM-1"]
    assert len(rows) == 2
    # the paper: a series model is as good as a per-bus model (same bus here: within 0.03)
    own = [r for r in single["identified"]["validation"] if r["model"] == "VT-CPFM-1"][0]
    assert rows[0]["r2_unsmoothed"] == pytest.approx(own["r2_unsmoothed"], abs=0.03)
