"""fuelmap: regression kriging of the fuel map, against known truths.

Truths: the city12 engine of simulation/truth_engine.py on the sample recording's operating
points, a differently shaped engine defined here (other displacement, speeds, torque, friction
and efficiency shape), and simulation/buses/artic18.toml's engine on its own synthetic drive
when that bus exists.  Measurements: the LFE fuel-rate signal (SPN 183) with 0.1 L/h noise,
quantised to its 0.05 L/h resolution, binned 50 rpm × 25 N m as the points stage does.

Tolerances (issue 7): at the visited operating points inside the measured hull, median
|error| ≤ 1 % and 95th percentile ≤ 3 % of the true fuel rate.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from acquisition.cli import main
from acquisition.errors import InputError
from acquisition.settings import Settings
from identification import fuelmap as fm
from simulation import truth_engine as te

REPO = Path(__file__).resolve().parents[1]
SAMPLE_TRACE = REPO / "recordings" / "sample" / "truth_trace.parquet"
ARTIC18 = REPO / "simulation" / "buses" / "artic18.toml"
DENSITY_KG_PER_M3 = 835.0            # EN 590 diesel, as [identification.assumed]
LFE_NOISE_L_PER_H = 0.1              # [synth.sensor_noise] LFE.fuel_rate_l_per_h
LFE_RESOLUTION_L_PER_H = 0.05        # SPN 183 resolution
SPEED_BIN_RPM, TORQUE_BIN_NM, MIN_SAMPLES = 50.0, 25.0, 3
MEDIAN_TOL_PCT, P95_TOL_PCT = 1.0, 3.0


# --------------------------------------------------------------------------- truths

class WillansB:
    """A second truth engine, shaped unlike city12: 10.8 l, idle 700 rpm, cut-off 2200 rpm,
    1900 N m, friction fmep = 1.2 + 0.2 s + 0.25 s² bar (Chen–Flynn form, Heywood §13.5),
    indicated efficiency with an asymmetric (|s − 1.2|^1.5) speed term and a cubic load term,
    so that ISFC is *not* the quadratic the fuel-map trend assumes."""

    displacement_m3, idle_rpm, cutoff_rpm = 10.8e-3, 700.0, 2200.0

    def friction_nm(self, n):
        s = np.asarray(n, float) / 1000.0
        return (1.2 + 0.2 * s + 0.25 * s * s) * 1e5 * self.displacement_m3 / (4 * np.pi)

    def full_load_nm(self, n):
        n = np.asarray(n, float)
        rise = np.interp(n, [700.0, 1000.0, 1300.0], [1000.0, 1700.0, 1900.0])
        power = 300e3 / (n * 2 * np.pi / 60)
        droop = np.interp(n, [1900.0, 2200.0], [300e3 / (1900 * 2 * np.pi / 60), 0.0])
        return np.minimum(np.minimum(rise, power), np.where(n > 1900.0, droop, np.inf))

    def fuel_g_per_h(self, n, t):
        n = np.asarray(n, float)
        ti = np.maximum(np.asarray(t, float) + self.friction_nm(n), 0.0)
        s, x = n / 1000.0, ti / 2000.0
        eta = 0.47 - 0.07 * np.abs(s - 1.2) ** 1.5 - 0.30 * (x - 0.55) ** 2 + 0.08 * (x - 0.55) ** 3
        return ti * n * 2 * np.pi / 60 / (eta * te.LHV_J_PER_G) * 3600.0

    def curves(self) -> fm.TorqueCurves:
        speeds = np.arange(self.idle_rpm, self.cutoff_rpm + 1.0, 50.0)
        return fm.TorqueCurves(speeds, self.full_load_nm(speeds), speeds, -self.friction_nm(speeds))


def truth_curves(params=te.CITY12) -> fm.TorqueCurves:
    c = te.full_load_curve(params=params)
    return fm.TorqueCurves(c.speed_rpm, c.full_load_torque_nm, c.speed_rpm, c.motoring_torque_nm)


def trace_points(trace_path):
    """Operating points (rpm, map torque N m) of a synthetic drive's truth trace, 10 Hz."""
    tr = pl.read_parquet(trace_path)
    torque = tr["engine_indicated_torque_nm"] - tr["engine_friction_torque_nm"]
    return tr["engine_speed_rpm"].to_numpy(), torque.to_numpy()


def rescale_points(n, t, src: fm.TorqueCurves, dst: fm.TorqueCurves):
    """city12's operating points carried onto another engine: same share of the speed range
    and of the motoring-to-full-load torque span at that speed."""
    (a0, a1), (b0, b1) = src.speed_range_rpm, dst.speed_range_rpm
    share = (n - a0) / (a1 - a0)
    load = (t - src.motoring(n)) / (src.full_load(n) - src.motoring(n))
    n2 = b0 + share * (b1 - b0)
    return n2, dst.motoring(n2) + load * (dst.full_load(n2) - dst.motoring(n2))


def measure(fuel_g_per_h, rng):
    """What the LFE signal reports: truth + 0.1 L/h noise, quantised to 0.05 L/h, in g/h."""
    litres = np.asarray(fuel_g_per_h) / DENSITY_KG_PER_M3 + rng.normal(0, LFE_NOISE_L_PER_H, len(fuel_g_per_h))
    return np.round(litres / LFE_RESOLUTION_L_PER_H) * LFE_RESOLUTION_L_PER_H * DENSITY_KG_PER_M3


def make_case(name, n, t, truth, curves, seed=1) -> dict:
    """Fuelled samples, their measurement, the bins (clean.parquet-like), the truth."""
    true = truth(n, t)
    fuelled = true > 0
    n, t, true = n[fuelled], t[fuelled], true[fuelled]
    meas = measure(true, np.random.default_rng(seed))
    # Each bin's fuel as the points stage gives it: a (trimmed) mean of the quantised LFE
    # samples, not their median, which a long cruise in one quantisation cell biases by up
    # to half a step (21 g/h).
    bins = fm.bin_table(n, t, meas, SPEED_BIN_RPM, TORQUE_BIN_NM, 0.1).with_columns(
        fuel_rate_g_per_h=pl.col("fuel_mean_g_per_h"))
    few = pl.col("n") < MIN_SAMPLES
    bins = bins.with_columns(rejected=few, reason=pl.when(few).then(pl.lit("too_few_samples")))
    return {"name": name, "speed": n, "torque": t, "true": true, "bins": bins,
            "truth": truth, "curves": curves}


def artic18_case(folder: Path, minutes: float = 20.0, seed: int = 5):
    """artic18 (simulation/buses/artic18.toml) on its own synthetic drive; truth: its truth.vmap."""
    assert main(["synth", "-o", str(folder), "--bus", str(ARTIC18), "--minutes", str(minutes),
                 "--seed", str(seed), "--no-log"]) == 0
    from simulation.engine import FuelInterpolator
    from simulation.maps import read_vfld, read_vmap

    vfld = read_vfld(folder / "truth.vfld")
    interp = FuelInterpolator(read_vmap(folder / "truth.vmap"))
    curves = fm.TorqueCurves(vfld.speed_rpm, vfld.full_load_torque_nm, vfld.speed_rpm,
                             vfld.motoring_torque_nm)
    n, t = trace_points(folder / "truth_trace.parquet")
    return make_case("artic18", n, t, lambda a, b: interp(a, b, outside="nan"), curves)


ENGINES = ["city12", "willans_b", "artic18"]


@pytest.fixture(scope="session")
def cfg():
    return Settings.load(REPO / "pipeline.toml").section("identification.fuelmap")


@pytest.fixture(scope="session")
def cases(tmp_path_factory):
    return truth_cases(tmp_path_factory.mktemp("artic18"))


def truth_cases(folder: Path) -> dict:
    """city12 and willans_b on the sample drive; artic18 on its own synthetic drive when its
    bus file exists, else its truth engine (simulation/truth_engine.py ARTIC18) on the
    sample drive's points carried over."""
    n, t = trace_points(SAMPLE_TRACE)
    city = truth_curves()
    b = WillansB()
    out = {"city12": make_case("city12", n, t, te.fuel_rate_g_per_h, city),
           "willans_b": make_case("willans_b", *rescale_points(n, t, city, b.curves()),
                                  b.fuel_g_per_h, b.curves(), seed=2)}
    if ARTIC18.exists():
        out["artic18"] = artic18_case(folder)
    else:
        artic = truth_curves(te.ARTIC18)
        out["artic18"] = make_case("artic18", *rescale_points(n, t, city, artic),
                                   lambda a, b: te.fuel_rate_g_per_h(a, b, te.ARTIC18), artic,
                                   seed=3)
    return out


def fit_case(case, cfg, **override):
    used, counts = fm.usable_bins(case["bins"], case["curves"], cfg["min_indicated_fraction"])
    model = fm.FuelMapModel.from_settings(case["curves"], {**cfg, **override})
    weight = (used["n"] * used["weight"]).to_numpy()
    model.fit(used["engine_speed_rpm"].to_numpy(), used["torque_nm"].to_numpy(),
              used["fuel_rate_g_per_h"].to_numpy(), weight)
    return model, used, counts


def visited_inside_hull(case, used):
    _, inside = fm.hull_of(used["engine_speed_rpm"].to_numpy(), used["torque_nm"].to_numpy())
    keep = inside(case["speed"], case["torque"])
    return case["speed"][keep], case["torque"][keep], case["true"][keep]


# --------------------------------------------------------------------------- accuracy

@pytest.mark.parametrize("engine", ENGINES)
def test_accuracy_against_truth_and_baseline(cases, cfg, engine):
    case = cases[engine]
    model, used, _ = fit_case(case, cfg)
    n, t, true = visited_inside_hull(case, used)
    assert len(n) > 3000
    pred, std = model.predict(n, t)
    got = fm.error_figures(pred, true)
    assert got["median_abs_pct"] <= MEDIAN_TOL_PCT, got
    assert got["p95_abs_pct"] <= P95_TOL_PCT, got
    # the naive baseline on the same bin values (means), griddata linear, at the same points
    base = fm.baseline_predict(used["engine_speed_rpm"], used["torque_nm"],
                               used["fuel_rate_g_per_h"], n, t)
    ok = np.isfinite(base)
    naive = fm.error_figures(base[ok], true[ok])
    ours = fm.error_figures(pred[ok], true[ok])
    assert ours["p95_abs_pct"] < naive["p95_abs_pct"], (ours, naive)
    assert ours["rmse_g_per_h"] < naive["rmse_g_per_h"], (ours, naive)
    # the kriging std is a sane error scale: most true errors lie within 3 std (not all: it
    # leaves out the trend's uncertainty; measured coverage is in bench/bench_fuelmap.py)
    assert np.mean(np.abs(pred - true) <= 3 * std + 1e-9) > 0.8


def test_binned_kriging_of_many_points_keeps_accuracy(cases, cfg):
    case = cases["city12"]
    model, used, _ = fit_case(case, cfg, max_kriging_points=80)
    assert model.kriging_points_ <= 80 < used.height
    n, t, true = visited_inside_hull(case, used)
    got = fm.error_figures(model.predict(n, t)[0], true)
    assert got["median_abs_pct"] <= MEDIAN_TOL_PCT and got["p95_abs_pct"] <= P95_TOL_PCT, got


def test_variogram_fit_recovers_a_known_field():
    """A Gaussian random field with a spherical covariance (psill 4, range 0.3) plus white
    noise (nugget 1), sampled at 700 points: the fitted parameters come back within 35 %."""
    from pykrige.variogram_models import spherical_variogram_model
    from scipy.spatial.distance import cdist

    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 1, (700, 2))
    cov = 4.0 - spherical_variogram_model([4.0, 0.3, 0.0], cdist(xy, xy))
    z = np.linalg.cholesky(cov + 1e-9 * np.eye(700)) @ rng.normal(size=700)
    z += rng.normal(0, 1.0, 700)
    lag, gamma, count = fm.experimental_variogram(xy[:, 0], xy[:, 1], z, 20, 0.6)
    psill, rng_, nugget = fm.fit_variogram(lag, gamma, count, "spherical", 0.01, 0.6)
    assert psill == pytest.approx(4.0, rel=0.35)
    assert rng_ == pytest.approx(0.3, rel=0.35)
    assert nugget == pytest.approx(1.0, rel=0.35)


def test_fuel_zero_on_and_below_motoring_never_negative(cases, cfg):
    case = cases["willans_b"]
    model, _, _ = fit_case(case, cfg)
    speeds = np.linspace(*case["curves"].speed_range_rpm, 40)
    mot = case["curves"].motoring(speeds)
    fuel, std = model.predict(speeds, mot)
    assert np.all(fuel == 0.0) and np.all(std == 0.0)
    assert np.all(model.predict(speeds, mot - 50.0)[0] == 0.0)
    full = case["curves"].full_load(speeds)
    grid_t = np.linspace(mot, full, 12).ravel()
    assert np.all(model.predict(np.tile(speeds, 12), grid_t)[0] >= 0.0)


def test_score_is_r2(cases, cfg):
    model, used, _ = fit_case(cases["city12"], cfg)
    r2 = model.score(used["engine_speed_rpm"].to_numpy(), used["torque_nm"].to_numpy(),
                     used["fuel_rate_g_per_h"].to_numpy())
    assert 0.99 < r2 <= 1.0


# --------------------------------------------------------------------------- the stage

def write_inputs(folder: Path, case) -> Path:
    (folder / "outliers").mkdir(parents=True)
    (folder / "torque").mkdir()
    case["bins"].write_parquet(folder / "outliers" / "clean.parquet")
    c = case["curves"]
    torque = {"stage": "torque", "version": 1, "status": "ok", "identified": {
        "full_load": {"speed_rpm": c.full_speed_rpm.tolist(), "torque_nm": c.full_torque_nm.tolist()},
        "motoring": {"speed_rpm": c.motoring_speed_rpm.tolist(),
                     "torque_nm": c.motoring_torque_nm.tolist()}}}
    (folder / "torque" / "torque.json").write_text(json.dumps(torque))
    return folder


@pytest.fixture(scope="session")
def stage_run(cases, tmp_path_factory):
    out = write_inputs(tmp_path_factory.mktemp("stage"), cases["willans_b"])
    code = main(["fuelmap", str(out / "outliers"), "--torque", str(out / "torque"),
                 "-o", str(out / "fuelmap"), "--quiet"])
    assert code == 0
    report = json.loads((out / "fuelmap" / "fuelmap.json").read_text())
    return out, report, pl.read_parquet(out / "fuelmap" / "grid.parquet")


def test_stage_json_follows_the_contract(stage_run):
    out, report, _ = stage_run
    assert report["stage"] == "fuelmap" and report["status"] == "ok"
    assert report["inputs"] == ["outliers/clean.parquet", "torque/torque.json"]
    ident = report["identified"]
    vario = ident["variogram"]
    assert vario["model"] in fm.VARIOGRAM_MODELS and vario["nugget"] > 0
    cv = ident["cv"]
    assert cv["method"] == "k-fold" and cv["k"] == report["settings"]["cv_folds"]
    for key in ("median_abs_pct", "p95_abs_pct", "rmse_g_per_h"):
        assert np.isfinite(cv[key]) and np.isfinite(cv["baseline"][key])
    # CV compares with noisy bin medians: the noise floor is in it, so it is looser than truth
    assert cv["median_abs_pct"] < 2.0 and cv["p95_abs_pct"] < 8.0
    assert len(ident["hull"]) >= 3
    assert {"g_per_kwh", "speed_rpm", "torque_nm"} <= set(ident["bsfc_min"])
    counts = report["counts"]
    assert counts["bins_in"] == (counts["bins_used"] + counts["near_motoring"]
                                 + sum(counts["rejected_upstream"].values())
                                 + counts["non_finite_or_zero_weight"])
    assert counts["rejected_upstream"].get("too_few_samples", 0) > 0
    cv_table = pl.read_parquet(out / "fuelmap" / "cv.parquet")
    assert cv_table.height == counts["bins_used"]
    for plot in report["plots"]:
        assert (out / plot["file"]).stat().st_size > 10_000


def test_grid_covers_motoring_to_full_load_and_flags_extrapolation(stage_run, cases):
    from matplotlib.path import Path as PolyPath

    _, report, grid = stage_run
    curves = cases["willans_b"]["curves"]
    lo, hi = curves.speed_range_rpm
    speeds = np.unique(grid["engine_speed_rpm"].to_numpy())
    assert speeds[0] == lo and speeds[-1] == hi
    per_speed = grid.group_by("engine_speed_rpm").agg(pl.col("torque_nm").min().alias("lo"),
                                                      pl.col("torque_nm").max().alias("hi"))
    n = per_speed["engine_speed_rpm"].to_numpy()
    np.testing.assert_allclose(per_speed["lo"], curves.motoring(n), atol=1e-9)
    np.testing.assert_allclose(per_speed["hi"], np.maximum(curves.full_load(n), curves.motoring(n)), atol=1e-9)
    motoring = grid.filter(pl.col("region") == "motoring")
    assert motoring.height == len(speeds) and (motoring["fuel_rate_g_per_h"] == 0.0).all()
    # BSFC null exactly where P <= 0
    p_pos = (grid["torque_nm"] > 0).to_numpy()
    assert grid["bsfc_g_per_kwh"].is_null().to_numpy().tolist() == (~p_pos).tolist()
    # inside_hull against an independent point-in-polygon test of the reported hull
    hull = PolyPath(np.array(report["identified"]["hull"]))
    pts = grid.select("engine_speed_rpm", "torque_nm").to_numpy()
    # (the sign of matplotlib's radius depends on the polygon's orientation: take both)
    grown, shrunk = hull.contains_points(pts, radius=0.5), hull.contains_points(pts, radius=-0.5)
    strictly_in, strictly_out = grown & shrunk, ~grown & ~shrunk
    assert grid["inside_hull"].to_numpy()[strictly_in].all()
    assert not grid["inside_hull"].to_numpy()[strictly_out].any()
    assert (grid["extrapolated"] == ~grid["inside_hull"]).all()
    assert grid.filter(pl.col("region") == "measured")["inside_hull"].all()
    assert not grid.filter(pl.col("region") == "extrapolated")["inside_hull"].any()
    assert grid.filter(~pl.col("inside_hull")).height > 0  # full load at cut-off was not driven
    # samples behind the cells add up; the kriging std grows away from the data
    assert grid["count"].sum() == report["counts"]["samples_used"]
    std_in = grid.filter(pl.col("region") == "measured")["kriging_std_g_per_h"].median()
    std_out = grid.filter(pl.col("region") == "extrapolated")["kriging_std_g_per_h"].median()
    assert std_out > std_in
    # the extrapolated map still tracks the truth's shape (not asserted to measured precision)
    truth = WillansB().fuel_g_per_h(grid["engine_speed_rpm"], grid["torque_nm"])
    fuelled = grid["torque_nm"].to_numpy() > 0
    rel = np.abs(grid["fuel_rate_g_per_h"].to_numpy() - truth)[fuelled] / truth[fuelled]
    assert np.median(rel) < 0.05


# --------------------------------------------------------------------------- bad input

def _run(tmp_path, capsys):
    code = main(["fuelmap", str(tmp_path / "outliers"), "--torque", str(tmp_path / "torque"),
                 "-o", str(tmp_path / "fuelmap"), "--quiet"])
    # (lines about other stages' commands that are not installed are not this stage's output)
    err = capsys.readouterr().err.splitlines()
    return code, [line for line in err if "is unavailable" not in line]


@pytest.mark.parametrize("rows", [0, 5])
def test_empty_or_too_few_bins_is_not_identified(tmp_path, cases, capsys, rows):
    case = dict(cases["city12"])
    case["bins"] = case["bins"].filter(~pl.col("rejected")).head(rows)
    write_inputs(tmp_path, case)
    code, err = _run(tmp_path, capsys)
    report = json.loads((tmp_path / "fuelmap" / "fuelmap.json").read_text())
    assert code == 0 and err == []
    assert report["status"] == "not_identified"
    assert f"{rows} usable bins" in report["not_identified"][0]["why"]
    assert not (tmp_path / "fuelmap" / "grid.parquet").exists()


def test_torque_curves_missing_is_not_identified(tmp_path, cases, capsys):
    write_inputs(tmp_path, cases["city12"])
    (tmp_path / "torque" / "torque.json").write_text(json.dumps(
        {"stage": "torque", "status": "not_identified", "identified": {}}))
    code, _ = _run(tmp_path, capsys)
    report = json.loads((tmp_path / "fuelmap" / "fuelmap.json").read_text())
    assert code == 0 and report["status"] == "not_identified"
    assert "full_load curve not identified" in report["not_identified"][0]["why"]


@pytest.mark.parametrize("breakage, message", [
    ("no_column", "missing column(s) fuel_rate_g_per_h"),
    ("not_parquet", "not a parquet table"),
    ("no_file", "no such file"),
    ("bad_json", "not valid JSON"),
    ("positive_motoring", "must be ≤ 0"),
])
def test_bad_input_is_one_clear_line(tmp_path, cases, capsys, breakage, message):
    write_inputs(tmp_path, cases["city12"])
    clean, torque = tmp_path / "outliers" / "clean.parquet", tmp_path / "torque" / "torque.json"
    if breakage == "no_column":
        pl.read_parquet(clean).drop("fuel_rate_g_per_h").write_parquet(clean)
    elif breakage == "not_parquet":
        clean.write_text("speed,torque\n1,2\n")
    elif breakage == "no_file":
        clean.unlink()
    elif breakage == "bad_json":
        torque.write_text("{not json")
    else:
        data = json.loads(torque.read_text())
        data["identified"]["motoring"]["torque_nm"][0] = 5.0
        torque.write_text(json.dumps(data))
    code, err = _run(tmp_path, capsys)
    assert code == 2
    assert len(err) == 1 and err[0].startswith("busmap: error: ") and message in err[0], err
    assert ("clean.parquet" in err[0]) or ("torque.json" in err[0])


def test_reader_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match="torque.json: no such file"):
        fm.read_torque_curves(tmp_path)
