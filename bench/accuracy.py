"""How close a `busmap run` folder comes to the truth of the `busmap synth` recording it
was made from: the fuel map at the operating points the bus visited, beside a naive
baseline, and the fuel-signal delay. Used by the end-to-end tests and by `make bench`.

The truth side reads the synthetic bus's own files (truth.vmap, .vfld, .vtcc, truth.json,
truth_trace.parquet); the identified side only the run folder's files (maps/engine.vmap,
fuelmap/fuelmap.json, outliers/clean.parquet, points/samples.parquet, aligned.json,
torque/torque.json, driveline/driveline.json, converter/converter.json).
"""
from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import polars as pl
from matplotlib.path import Path as Polygon
from scipy.interpolate import griddata

from acquisition.settings import SHIPPED, Settings
from simulation.engine import FuelInterpolator
from simulation.maps import read_map, read_vfld, read_vtcc


#: EEC3 SPN 2978 (estimated engine parasitic losses) as busmap synth names it when omitted.
SPN2978 = "EEC3.est_parasitic_loss_pct"


def spn514_counts_known_auxiliaries(truth: Path) -> bool:
    """Whether the run's friction curve holds the engine-known auxiliaries: SPN 514 counts
    them (J1939-71) and, without SPN 2978 to take them out, busmap's map torque is net of
    them (docs/identification.md, the torque convention)."""
    doc = json.loads((Path(truth) / "truth.json").read_text())
    omitted = doc.get("injected", {}).get("omitted", {})
    return SPN2978 in omitted.get("signals", []) or "EEC3" in omitted.get("messages", [])


def known_by_speed_nm(trace: pl.DataFrame, settings: Settings) -> Callable:
    """The truth's known auxiliaries' torque averaged per engine-speed bin over the running
    samples (``[identification.align.friction] bin_rpm`` bins, engine speed at least
    ``[identification.points] min_engine_speed_rpm``): f(n), N m. On a bus without SPN 2978
    they are inside SPN 514, which busmap fits over speed with the friction, so its map axis
    is the bare torque less this mean at each speed (the known auxiliaries switch in time:
    their value at the sample is not what a curve over speed can hold)."""
    n = trace["engine_speed_rpm"].to_numpy()
    known = trace["aux_known_torque_nm"].to_numpy()
    width = float(settings.get("identification.align.friction.bin_rpm"))
    running = n >= float(settings.get("identification.points.min_engine_speed_rpm"))
    _, k = np.unique(np.floor(n[running] / width), return_inverse=True)
    count = np.bincount(k)
    centres = np.bincount(k, n[running]) / count
    means = np.bincount(k, known[running]) / count
    return lambda speed: np.interp(speed, centres, means)


def visited_points(run: Path, truth: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True (engine speed rpm, bare-engine torque N m, map torque N m) at the times of the
    run's steady samples: where the bus really was when the pipeline used its data. The map
    torque is busmap's axis, net of what SPN 514 counts: the bare torque, and on a bus
    without SPN 2978 less the known auxiliaries' mean at that speed
    (:func:`known_by_speed_nm`). Speeds a hair under the map's lowest speed (an idle
    governor settling) are read at its edge, as the bus model does."""
    settings = Settings.load(SHIPPED)
    start_s = settings.get("synth.start_ns") / 1e9
    trace = pl.read_parquet(truth / "truth_trace.parquet")
    samples = pl.read_parquet(run / "points" / "samples.parquet")
    t = trace["time_s"].to_numpy() + start_s
    i = np.clip(np.searchsorted(t, samples["time_s"].to_numpy() - 1e-6), 0, len(t) - 1)
    speed = trace["engine_speed_rpm"].to_numpy()[i]
    torque = (trace["engine_indicated_torque_nm"] - trace["engine_friction_torque_nm"]).to_numpy()[i]
    known = (known_by_speed_nm(trace, settings)(speed) if spn514_counts_known_auxiliaries(truth)
             else np.zeros_like(torque))
    speed = np.maximum(speed, read_map(truth / "truth.vmap").speed_rpm.min())
    return speed, torque, torque - known


def _errors_pct(estimate: np.ndarray, true: np.ndarray) -> dict:
    err = np.abs(estimate - true) / true * 100.0
    err = err[np.isfinite(err)]
    return {"points": int(len(err)), "median_abs_pct": round(float(np.median(err)), 3),
            "p95_abs_pct": round(float(np.percentile(err, 95)), 3),
            "signed_median_pct": round(float(np.median((estimate - true) / true * 100.0)), 3)}


def fuel_map_accuracy(run: Path, truth: Path) -> dict:
    """Fuel map against the truth at the visited points inside the measured hull (and with
    positive torque, where a relative error means something), each read at its own torque
    convention (:func:`visited_points`): busmap's map
    (maps/engine.vmap) and the naive baseline — bin means of the accepted bins,
    interpolated linearly by ``scipy.interpolate.griddata`` — side by side, and the ratio
    baseline / busmap of each figure."""
    run, truth = Path(run), Path(truth)
    speed, torque, axis = visited_points(run, truth)
    hull = Polygon(np.array(json.loads((run / "fuelmap" / "fuelmap.json").read_text())
                            ["identified"]["hull"]))
    inside = hull.contains_points(np.c_[speed, axis]) & (axis > 0)
    speed, torque, axis = speed[inside], torque[inside], axis[inside]
    true = FuelInterpolator(read_map(truth / "truth.vmap"))(speed, torque, outside="nearest")
    ours = FuelInterpolator(read_map(run / "maps" / "engine.vmap"))(speed, axis, outside="nearest")
    bins = pl.read_parquet(run / "outliers" / "clean.parquet").filter(~pl.col("rejected"))
    base = griddata(np.c_[bins["engine_speed_rpm"], bins["torque_nm"]], bins["fuel_mean_g_per_h"],
                    np.c_[speed, axis], method="linear")
    result = {"busmap": _errors_pct(ours, true), "baseline": _errors_pct(base, true)}
    result["baseline_points_outside_its_triangulation"] = int(np.isnan(base).sum())
    result["ratio_baseline_over_busmap"] = {
        k: round(result["baseline"][k] / max(result["busmap"][k], 1e-9), 2)
        for k in ("median_abs_pct", "p95_abs_pct")}
    return result


def fuel_map_difference(run: Path, reference_run: Path, truth: Path) -> dict:
    """One run's fuel map against another's (an attacked recording's against the clean one
    of the same drive): |difference| in % of the reference map at the reference run's
    visited points inside its hull with positive torque (as :func:`fuel_map_accuracy`)."""
    run, reference_run, truth = Path(run), Path(reference_run), Path(truth)
    speed, _, axis = visited_points(reference_run, truth)
    hull = Polygon(np.array(json.loads((reference_run / "fuelmap" / "fuelmap.json").read_text())
                            ["identified"]["hull"]))
    inside = hull.contains_points(np.c_[speed, axis]) & (axis > 0)
    speed, axis = speed[inside], axis[inside]
    ref = FuelInterpolator(read_map(reference_run / "maps" / "engine.vmap"))(speed, axis,
                                                                             outside="nearest")
    ours = FuelInterpolator(read_map(run / "maps" / "engine.vmap"))(speed, axis, outside="nearest")
    return _errors_pct(ours, ref)


def fuel_delay_error_s(run: Path, truth: Path) -> float:
    """Estimated minus true mean delay of the LFE fuel-rate signal, s."""
    found = json.loads((Path(run) / "aligned.json").read_text())["identified"]["fuel_lag"]["delay_s"]
    return float(found) - float(json.loads((Path(truth) / "truth.json").read_text())["fuel_signal_delay_s"])


def _stage(run: Path, name: str) -> dict:
    return json.loads((Path(run) / name / f"{name}.json").read_text())["identified"]


def map_axis_offset_nm(truth: Path) -> Callable:
    """What busmap's map axis lacks of the truth's bare-engine torque at each speed, N m:
    on a bus without SPN 2978 the known auxiliaries' mean (:func:`known_by_speed_nm`), which
    SPN 514's friction curve holds and so every curve on that axis (the fuel map, the full
    load, the motoring curve) is net of; else nothing."""
    truth = Path(truth)
    if not spn514_counts_known_auxiliaries(truth):
        return np.zeros_like
    return known_by_speed_nm(pl.read_parquet(truth / "truth_trace.parquet"), Settings.load(SHIPPED))


def curves_accuracy(run: Path, truth: Path) -> dict:
    """Full-load curve (largest |relative error| where the data support it) and motoring
    curve (largest |error| N m where supported) of torque/torque.json against truth.vfld,
    both on busmap's map axis as the fuel map is (:func:`map_axis_offset_nm`)."""
    ident, vfld = _stage(run, "torque"), read_vfld(Path(truth) / "truth.vfld")
    offset = map_axis_offset_nm(truth)
    out = {}
    for key, true_col, rel in (("full_load", vfld.full_load_torque_nm, True),
                               ("motoring", vfld.motoring_torque_nm, False)):
        c = ident[key]
        n, t, ex = (np.array(c[k], float) for k in ("speed_rpm", "torque_nm", "extrapolated"))
        n, t = n[~ex.astype(bool)], t[~ex.astype(bool)]
        true = np.interp(n, vfld.speed_rpm, true_col) - offset(n)
        err = np.abs(t / true - 1) * 100 if rel else np.abs(t - true)
        out[key] = {"supported_rpm": c["supported_rpm"], "points": int(len(n)),
                    ("max_abs_pct" if rel else "max_abs_nm"):
                        round(float(err.max()), 3) if len(err) else None}
    return out


def driveline_accuracy(run: Path, truth: Path) -> dict:
    """Gear ratios (largest |relative error|) and r_dyn / i_axle against truth.json."""
    ident = _stage(run, "driveline")
    vehicle = json.loads((Path(truth) / "truth.json").read_text())["vehicle"]
    got = {r["gear"]: r["ratio"] for r in ident["gear_ratios"]}
    errs = [abs(got[g] / r - 1) * 100 for g, r in enumerate(vehicle["gear_ratios"], 1) if g in got]
    k_true = vehicle["wheel_radius_m"] / vehicle["axle_ratio"]
    return {"gears_found": len(got), "gears_true": len(vehicle["gear_ratios"]),
            "gear_ratio_max_abs_pct": round(max(errs), 3),
            "radius_over_axle_abs_pct": round(
                abs(ident["wheel_radius_over_axle_ratio_m"] / k_true - 1) * 100, 3)}


def converter_accuracy(run: Path, truth: Path) -> dict:
    """μ(ν) RMSE and the largest |relative error| of MP1000 over the identified ν bins,
    against truth.vtcc."""
    ident, vtcc = _stage(run, "converter"), read_vtcc(Path(truth) / "truth.vtcc")
    nu = np.array(ident["speed_ratio"])
    mu_true = np.interp(nu, vtcc.speed_ratio, vtcc.torque_ratio)
    mp_true = np.interp(nu, vtcc.speed_ratio, vtcc.mp1000_nm)
    return {"bins": int(len(nu)), "speed_ratio_range": [round(float(nu.min()), 3),
                                                        round(float(nu.max()), 3)],
            "torque_ratio_rmse": round(float(np.sqrt(np.mean(
                (np.array(ident["torque_ratio"]) - mu_true) ** 2))), 4),
            "mp1000_max_abs_pct": round(float(np.max(np.abs(
                np.array(ident["mp1000_nm"]) / mp_true - 1))) * 100, 3)}
