"""Benchmark of the fuelmap stage (issue 7): accuracy against known truths, and cost.

* ``accuracy`` — per truth engine (city12, a differently shaped Willans engine, artic18; the
  same synthetic measurements as tests/test_fuelmap.py: LFE noise 0.1 L/h, 0.05 L/h
  quantum, 50 rpm × 25 N m bins): median and 95th percentile |error| in % of the true fuel
  rate at the visited operating points inside the measured hull, for the model (both
  kriging modes) and the naive baseline (bin means — and bin medians — interpolated by
  ``scipy.interpolate.griddata`` linear), and baseline / model ratios.  Goal: median ≤ 1 %,
  p95 ≤ 3 %.  Also the error of the extrapolated cells (outside the hull), for information.
* ``pykrige_global_4000`` — 4,000 raw steady samples: pykrige's global OrdinaryKriging of
  the fuel rate (its own variogram fit, normalised axes) against FuelMapModel on the same
  points: wall time, peak memory, error against the truth, side by side.
* ``many_points_50000`` — 50,000 steady samples of a long synthetic drive through the whole
  stage (fit, k-fold CV, grid, plots, files).  Goal: ≤ 60 s and ≤ 2 GB.

Each timed case runs in a fresh process (spawn), so that its peak RSS (``ru_maxrss``) is its
own; ``peak_rss_mb`` is the process's peak RSS, imports (numpy, scipy, polars, ...) included.

``python bench/bench_fuelmap.py`` prints the result as JSON.
"""
from __future__ import annotations

import json
import resource
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from acquisition.settings import Settings  # noqa: E402
from identification import fuelmap as fm  # noqa: E402
from tests import test_fuelmap as truth  # noqa: E402  (the truths and measurements of the tests)

GOALS = {"median_abs_pct": 1.0, "p95_abs_pct": 3.0, "many_points_s": 60.0, "many_points_mb": 2048.0}
PYKRIGE_POINTS = 4000
MANY_POINTS = 50000
EVAL_POINTS = 3000          # visited points the 4,000-point comparison is scored at


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def _in_fresh_process(fn, *args):
    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


# --------------------------------------------------------------------------- accuracy

def _round(d: dict) -> dict:
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in d.items()}


def accuracy(case: dict, cfg: dict) -> dict:
    out = {}
    for mode in ("pykrige", "measurement_error"):
        model, used, _ = truth.fit_case(case, cfg, kriging=mode)
        n, t, true = truth.visited_inside_hull(case, used)
        pred, std = model.predict(n, t)
        out[mode] = _round(fm.error_figures(pred, true))
        out[mode]["share_within_3_std"] = round(float(np.mean(np.abs(pred - true) <= 3 * std)), 3)
        if mode == cfg["kriging"]:
            chosen, chosen_pred = model, pred
    for column, name in (("fuel_mean_g_per_h", "baseline_bin_means"),
                         ("fuel_rate_g_per_h", "baseline_bin_medians")):
        base = fm.baseline_predict(used["engine_speed_rpm"], used["torque_nm"], used[column], n, t)
        ok = np.isfinite(base)
        out[name] = _round(fm.error_figures(base[ok], true[ok]))
        out[name]["model_at_same_points"] = _round(fm.error_figures(chosen_pred[ok], true[ok]))
    ours, naive = out[cfg["kriging"]], out["baseline_bin_means"]
    out["ratio_baseline_over_model"] = {
        k: round(naive[k] / ours[k], 3) for k in ("median_abs_pct", "p95_abs_pct", "rmse_g_per_h")}
    grid, _ = fm.build_grid(chosen, case["curves"], used["engine_speed_rpm"].to_numpy(),
                            used["torque_nm"].to_numpy(), used["n"].to_numpy(),
                            cfg["grid_speed_step_rpm"], cfg["grid_torque_step_nm"])
    outside = grid.filter(~grid["inside_hull"] & (grid["torque_nm"] > 0))
    out["extrapolated_cells"] = _round(fm.error_figures(
        outside["fuel_rate_g_per_h"].to_numpy(),
        case["truth"](outside["engine_speed_rpm"].to_numpy(), outside["torque_nm"].to_numpy())))
    out["goal_met"] = ours["median_abs_pct"] <= GOALS["median_abs_pct"] and \
        ours["p95_abs_pct"] <= GOALS["p95_abs_pct"]
    out["bins_used"], out["visited_points"] = used.height, int(len(n))
    return out


# --------------------------------------------------------------------------- cost

def _pykrige_global(u, v, fuel, eu, ev, model: str) -> dict:
    from pykrige.ok import OrdinaryKriging

    t0 = time.perf_counter()
    ok = OrdinaryKriging(u, v, fuel, variogram_model=model)  # pykrige fits its variogram
    pred, _ = ok.execute("points", eu, ev)
    return {"wall_s": time.perf_counter() - t0, "pred": np.asarray(pred),
            "peak_rss_mb": _rss_mb(), "variogram": [float(x) for x in ok.variogram_model_parameters]}


def _ours(speed, torque, fuel, en, et, curves, cfg) -> dict:
    t0 = time.perf_counter()
    model = fm.FuelMapModel.from_settings(curves, cfg).fit(speed, torque, fuel)
    pred, _ = model.predict(en, et)
    return {"wall_s": time.perf_counter() - t0, "pred": pred, "peak_rss_mb": _rss_mb(),
            "kriging_points": model.kriging_points_}


def pykrige_comparison(case: dict, cfg: dict, seed: int) -> dict:
    """pykrige's global kriging and FuelMapModel on the same 4,000 raw samples."""
    rng = np.random.default_rng(seed)
    speed, torque = case["speed"], case["torque"]
    keep = (torque - case["curves"].motoring(speed)) > cfg["min_indicated_fraction"] * case["curves"].torque_span_nm
    pick = rng.choice(np.flatnonzero(keep), PYKRIGE_POINTS, replace=False)
    n, t = speed[pick], torque[pick]
    fuel = truth.measure(case["true"][pick], rng)
    _, inside = fm.hull_of(n, t)
    visited = np.flatnonzero(inside(speed, torque))
    ev = rng.choice(visited, min(EVAL_POINTS, len(visited)), replace=False)
    en, et, true = speed[ev], torque[ev], case["true"][ev]
    probe = fm.FuelMapModel.from_settings(case["curves"], cfg)
    u, v = probe.normalised(n, t)
    eu, evv = probe.normalised(en, et)
    out = {"points": PYKRIGE_POINTS, "scored_at": int(len(ev))}
    glob = _in_fresh_process(_pykrige_global, u, v, fuel, eu, evv, cfg["variogram_model"])
    out["pykrige_global"] = {**_round(fm.error_figures(glob.pop("pred"), true)), **_round(glob)}
    for mode in ("pykrige", "measurement_error"):
        res = _in_fresh_process(_ours, n, t, fuel, en, et, case["curves"], {**cfg, "kriging": mode})
        out[f"fuelmap_{mode}"] = {**_round(fm.error_figures(res.pop("pred"), true)), **_round(res)}
    ours = out[f"fuelmap_{cfg['kriging']}"]
    out["ratio_pykrige_global_over_fuelmap"] = {
        "wall_s": round(out["pykrige_global"]["wall_s"] / ours["wall_s"], 2),
        "peak_rss_mb": round(out["pykrige_global"]["peak_rss_mb"] / ours["peak_rss_mb"], 2),
        "median_abs_pct": round(out["pykrige_global"]["median_abs_pct"] / ours["median_abs_pct"], 2),
        "p95_abs_pct": round(out["pykrige_global"]["p95_abs_pct"] / ours["p95_abs_pct"], 2)}
    return out


def _stage_on_points(folder: str, config: str) -> dict:
    cfg = Settings.load(config).section("identification.fuelmap")
    t0 = time.perf_counter()
    c0 = _cpu_s()
    report = fm.run_stage(Path(folder) / "outliers", Path(folder) / "torque",
                          Path(folder) / "fuelmap", cfg)
    # cpu_s beside wall_s: on a shared machine the wall time includes waiting for a core
    return {"wall_s": time.perf_counter() - t0, "cpu_s": _cpu_s() - c0, "peak_rss_mb": _rss_mb(),
            "status": report["status"],
            "kriging_points": report["counts"].get("kriging_points"),
            "cv": {k: report["identified"]["cv"][k] for k in ("median_abs_pct", "p95_abs_pct")}}


def many_points(folder: Path, cfg: dict, seed: int) -> dict:
    """The whole stage on 50,000 steady samples (one row each) of a long city12 drive."""
    import polars as pl

    from acquisition.cli import main

    drive = folder / "drive"
    minutes = 110.0  # ≈ 0.8 of the samples are fuelled: > 50,000 at 10 Hz
    assert main(["synth", "-o", str(drive), "--minutes", str(minutes), "--seed", str(seed),
                 "--no-log"]) == 0
    n, t = truth.trace_points(drive / "truth_trace.parquet")
    case = truth.make_case("city12_long", n, t, truth.te.fuel_rate_g_per_h, truth.truth_curves(), seed=seed)
    keep = (case["torque"] - case["curves"].motoring(case["speed"])) > \
        cfg["min_indicated_fraction"] * case["curves"].torque_span_nm
    idx = np.flatnonzero(keep)[:MANY_POINTS]
    rows = pl.DataFrame({"engine_speed_rpm": case["speed"][idx], "torque_nm": case["torque"][idx],
                         "fuel_rate_g_per_h": truth.measure(case["true"][idx], np.random.default_rng(seed)),
                         "n": np.ones(len(idx), np.int64), "weight": np.ones(len(idx)),
                         "rejected": np.zeros(len(idx), bool)})
    stage = folder / "stage"
    truth.write_inputs(stage, {"bins": rows, "curves": case["curves"]})
    res = _in_fresh_process(_stage_on_points, str(stage), str(REPO / "pipeline.toml"))
    grid = pl.read_parquet(stage / "fuelmap" / "grid.parquet")
    measured = grid.filter(pl.col("region") == "measured")
    res["grid_cells_inside_hull_vs_truth"] = _round(fm.error_figures(
        measured["fuel_rate_g_per_h"].to_numpy(),
        truth.te.fuel_rate_g_per_h(measured["engine_speed_rpm"], measured["torque_nm"])))
    res["points"] = int(len(idx))
    res["goal_met"] = res["wall_s"] <= GOALS["many_points_s"] and res["peak_rss_mb"] <= GOALS["many_points_mb"]
    return _round(res)


def run(settings: Settings | None = None) -> dict:
    settings = settings or Settings.load(REPO / "pipeline.toml")
    cfg = settings.section("identification.fuelmap")
    with tempfile.TemporaryDirectory() as tmp:
        cases = truth.truth_cases(Path(tmp) / "artic18")
        result = {"goals": GOALS, "kriging": cfg["kriging"],
                  "accuracy": {name: accuracy(case, cfg) for name, case in cases.items()},
                  "pykrige_global_4000": pykrige_comparison(cases["city12"], cfg, seed=11),
                  "many_points_50000": many_points(Path(tmp), cfg, seed=21)}
    return result


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
