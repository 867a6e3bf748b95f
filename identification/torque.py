"""Full-load and motoring curves of the bare engine, on the VECTO map axis.

Sources (SAE J1939-71; docs/identification.md for the aligned columns):

* full load — the upper envelope of ``engine_map_torque_nm`` = (SPN 513 − SPN 514 +
  SPN 2978) × SPN 544 where the driver asks for full load: accelerator pedal (SPN 91) near
  100 % or the torque at the EC1 torque-curve limit, in an engine torque mode (SPN 899) in
  which the driver's demand rules. Per speed bin a high quantile (robust to noise and
  quantisation, unlike the max); the EC1 engine configuration's torque-curve points
  (PGN 65251: idle, points 3–5, point 6 and the endspeed governor, high idle) cross-check
  it, and outside the speed range the data support the curve follows the EC1 shape, scaled
  to the measured level and flagged as such;
* motoring — minus ``engine_friction_torque_nm`` = (SPN 514 − SPN 2978) × SPN 544, the
  bare engine's friction, fitted over speed as a polynomial (the Chen–Flynn friction form
  FMEP = a + b n + c n², Heywood, *Internal Combustion Engine Fundamentals*, 2nd ed. §13.6)
  by robust least squares: the fit averages the 1 % quantisation of SPN 514 that bin
  medians would keep; fuel-cut events (LFE SPN 183 ≈ 0 while the engine is dragged above
  idle) check it: there SPN 513 ≈ 0, so the map torque is the motoring torque.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import polars as pl

from identification.driveline import (col, has, missing, read_aligned, robust_stats,
                                      stage_document, write_json)


# ---- EC1 -------------------------------------------------------------------------------------
def ec1_curve(ec1: dict | None, reference_torque_nm: float | None) -> tuple[np.ndarray, np.ndarray] | None:
    """The EC1 torque curve (J1939-71 PGN 65251) as (speed rpm, torque N m), sorted by speed.

    Points: idle (SPN 188/539), point 3–5 (SPN 528–531, 540–542), point 6 (SPN 532, where the
    endspeed governor takes over; its torque read off the curve) and high idle (point 2,
    SPN 529/543). None without EC1 or the reference torque, or with fewer than 3 points.
    """
    if not ec1 or not reference_torque_nm:
        return None
    pts = []
    for prefix in ("idle", "point2", "point3", "point4", "point5"):
        n, pct = ec1.get(f"{prefix}_speed_rpm"), ec1.get(f"{prefix}_torque_pct")
        if n is not None and pct is not None and n > 0:
            pts.append((float(n), float(pct) / 100.0 * reference_torque_nm))
    pts = sorted(set(pts))
    if len(pts) < 3 or len({p[0] for p in pts}) < len(pts):
        return None
    speed, torque = np.array(pts).T
    return speed, torque


# ---- full load -------------------------------------------------------------------------------
def full_load_mask(df: pl.DataFrame, cfg: dict, ec1: tuple | None) -> tuple[np.ndarray, dict]:
    """Samples where the engine gives its full load: pedal ≥ ``full_pedal_pct``, or map
    torque ≥ ``ec1_limit_share`` × the EC1 curve; in an accepted torque mode (SPN 899; a
    missing mode is accepted); not during a shift; engine running."""
    n, t = col(df, "engine_speed_rpm"), col(df, "engine_map_torque_nm")
    pedal, mode = col(df, "accelerator_pedal_pct"), col(df, "engine_torque_mode")
    ok = np.isfinite(n) & np.isfinite(t) & (n >= cfg["min_engine_speed_rpm"])
    asked = pedal >= cfg["full_pedal_pct"]
    if ec1 is not None:
        limit = np.interp(n, *ec1, left=np.nan, right=np.nan)
        asked |= t >= cfg["ec1_limit_share"] * limit
    mode_ok = ~np.isfinite(mode) | np.isin(mode, cfg["full_load_torque_modes"])
    calm = ~(col(df, "shift_in_process") == 1)
    mask = ok & asked & mode_ok & calm
    counts = {"candidates": int((ok & asked).sum()),
              "rejected_torque_mode": int((ok & asked & ~mode_ok).sum()),
              "rejected_shift": int((ok & asked & mode_ok & ~calm).sum()), "used": int(mask.sum())}
    return mask, counts


def binned_quantile(speed: np.ndarray, value: np.ndarray, bin_rpm: float, q: float,
                    min_n: int) -> dict[str, np.ndarray]:
    """Per speed bin (width ``bin_rpm``): median speed, the ``q`` quantile of ``value``, n;
    only bins with at least ``min_n`` samples."""
    k = np.floor(speed / bin_rpm).astype(int)
    rows = []
    for b in np.unique(k):
        sel = k == b
        if sel.sum() >= min_n:
            rows.append((float(np.median(speed[sel])), float(np.quantile(value[sel], q)),
                         int(sel.sum()), float(np.subtract(*np.percentile(value[sel], [75, 25])))))
    arr = np.array(rows).reshape(-1, 4)
    return {"speed_rpm": arr[:, 0], "value": arr[:, 1], "n": arr[:, 2].astype(int),
            "iqr": arr[:, 3]}


def binned_mean(speed: np.ndarray, value: np.ndarray, bin_rpm: float, min_n: int) -> dict:
    """Per speed bin (width ``bin_rpm``): mean speed, mean value, n (bins with ≥ ``min_n``)."""
    k = np.floor(speed / bin_rpm).astype(int)
    rows = [(speed[k == b].mean(), value[k == b].mean(), (k == b).sum()) for b in np.unique(k)
            if (k == b).sum() >= min_n]
    arr = np.array(rows, float).reshape(-1, 3)
    return {"speed_rpm": arr[:, 0], "value": arr[:, 1], "n": arr[:, 2].astype(int)}


def speed_grid(df: pl.DataFrame, ec1: tuple | None, cfg: dict) -> np.ndarray:
    """Idle to cut-off (EC1's idle and high idle; else the speeds seen), every ``grid_step_rpm``."""
    if ec1 is not None:
        lo, hi = float(ec1[0][0]), float(ec1[0][-1])
    else:
        n = col(df, "engine_speed_rpm")
        n = n[np.isfinite(n) & (n >= cfg["min_engine_speed_rpm"])]
        if not len(n):
            return np.array([])
        lo, hi = np.percentile(n, [0.5, 99.5])
    step = cfg["grid_step_rpm"]
    grid = np.arange(math.floor(lo / step) * step, hi + step / 2, step)
    grid = np.unique(np.clip(grid, lo, hi))
    return np.union1d(grid, [lo, hi])


def reference_condition_factor(df: pl.DataFrame, cfg: dict, relative_humidity: float
                               ) -> tuple[np.ndarray, str]:
    """Per sample the engine's full-load derating in the air it breathes, min(1, fac(T, p))
    of ISO 1585 / Yılmazlar & Taymaz 2024 Eq. 2 (:func:`simulation.ambient.torque_correction_factor`,
    exponents ``ambient_cp``/``ambient_ct``), from AMB SPN 171 and SPN 108 with the assumed
    humidity (J1939 AMB sends none); 1 where AMB is missing. The ECU holds the declared curve in
    cooler air, so only derating is undone: the curve is brought to the reference conditions."""
    from simulation.ambient import celsius_to_kelvin, dry_air_pressure_kpa, torque_correction_factor

    temp, pres = col(df, "ambient_air_temp_degc"), col(df, "barometric_pressure_kpa")
    ok = np.isfinite(temp) & np.isfinite(pres) & (pres > 0)
    factor = np.ones(df.height)
    if not ok.any():
        return factor, "no AMB (PGN 65269): full load taken as measured, not corrected to ISO 1585"
    tk = celsius_to_kelvin(temp[ok])
    fac = torque_correction_factor(tk, dry_air_pressure_kpa(pres[ok], tk, relative_humidity),
                                   cp=cfg["ambient_cp"], ct=cfg["ambient_ct"])
    factor[ok] = np.minimum(1.0, fac)
    return factor, (f"corrected to ISO 1585 reference air (99 kPa dry, 298 K): median derating "
                    f"{float(np.median(factor[ok])):.4f}")


def full_load(df: pl.DataFrame, meta: dict, cfg: dict, relative_humidity: float
              ) -> tuple[dict | None, dict, list[dict]]:
    """identified.full_load of torque.json, its counts and what could not be identified."""
    ref = (meta.get("reference_torque_nm") or {}).get("value")
    ec1 = ec1_curve(meta.get("ec1"), ref)
    nid = []
    if ec1 is None:
        nid.append({"what": "EC1 cross-check and full load outside the measured speeds",
                    "why": "no EC1 (PGN 65251) torque-curve points in aligned.json"})
    why = missing(df, "engine_speed_rpm", "engine_map_torque_nm")
    if why:
        return None, {}, nid + [{"what": "full-load curve", "why": why}]
    mask, counts = full_load_mask(df, cfg, ec1)
    factor, ambient_note = reference_condition_factor(df, cfg, relative_humidity)
    n = col(df, "engine_speed_rpm")[mask]
    t = col(df, "engine_map_torque_nm")[mask] / factor[mask]
    bins = binned_quantile(n, t, cfg["bin_rpm"], cfg["full_load_quantile"],
                           cfg["min_bin_samples"])
    grid = speed_grid(df, ec1, cfg)
    measured = len(bins["speed_rpm"]) > 0
    if not measured and ec1 is None:
        return None, counts, nid + [{"what": "full-load curve", "why": "no full-load samples "
                                     f"(pedal ≥ {cfg['full_pedal_pct']} %) and no EC1"}]
    if measured:
        # Supported between the outermost bins' speeds: beyond them an interpolation would
        # hold the last bin's torque flat, wrong where the curve falls at rated power.
        lo, hi = float(bins["speed_rpm"][0]), float(bins["speed_rpm"][-1])
        supported = [max(lo, float(grid[0])), min(hi, float(grid[-1]))]
        inside = (grid >= supported[0]) & (grid <= supported[1])
        torque = np.interp(grid, bins["speed_rpm"], bins["value"])
    else:
        supported, inside, torque = None, np.zeros(len(grid), bool), np.zeros(len(grid))
    source = "measured envelope"
    scale = None
    if ec1 is not None:
        e = np.interp(grid, *ec1)
        if measured:
            scale = float(np.median(bins["value"] / np.interp(bins["speed_rpm"], *ec1)))
            source = "measured envelope; outside the supported speeds the EC1 shape scaled to it"
        else:
            scale = 1.0
            source = "EC1 torque-curve points (no full-load samples)"
            nid.append({"what": "measured full-load curve",
                        "why": f"no full-load samples (pedal ≥ {cfg['full_pedal_pct']} %)"})
        torque = np.where(inside, torque, e * scale)
    elif measured:
        grid, torque, inside = grid[inside], torque[inside], inside[inside]
    check = []
    if ec1 is not None:
        for sp, tq in zip(*ec1):
            if measured and supported[0] <= sp <= supported[1]:
                m = float(np.interp(sp, bins["speed_rpm"], bins["value"]))
                check.append({"speed_rpm": float(sp), "ec1_nm": float(tq), "measured_nm": m,
                              "diff_pct": (m - tq) / tq * 100.0 if tq else None})
            else:
                check.append({"speed_rpm": float(sp), "ec1_nm": float(tq), "measured_nm": None,
                              "diff_pct": None})
    result = {"speed_rpm": grid.tolist(), "torque_nm": np.maximum(torque, 0.0).tolist(),
              "extrapolated": (~inside).tolist(), "supported_rpm": supported, "source": source,
              "ec1_scale": scale, "ec1_check": check, "quantile": cfg["full_load_quantile"],
              "ambient": ambient_note,
              "bins": {"speed_rpm": bins["speed_rpm"].tolist(), "torque_nm": bins["value"].tolist(),
                       "n": bins["n"].tolist(), "iqr_nm": bins["iqr"].tolist()}}
    return result, counts, nid


# ---- motoring --------------------------------------------------------------------------------
def motoring(df: pl.DataFrame, grid: np.ndarray, cfg: dict) -> tuple[dict | None, dict, list[dict]]:
    """identified.motoring: −friction fitted over speed (robust polynomial), the bins behind
    it, the fuel-cut check; counts; not identified."""
    why = missing(df, "engine_speed_rpm", "engine_friction_torque_nm")
    if why:
        return None, {}, [{"what": "motoring curve", "why": why}]
    n, f = col(df, "engine_speed_rpm"), col(df, "engine_friction_torque_nm")
    ok = np.isfinite(n) & np.isfinite(f) & (n >= cfg["min_engine_speed_rpm"])
    coolant = col(df, "coolant_temp_degc")
    warm = ~np.isfinite(coolant) | (coolant >= cfg["min_coolant_temp_degc"])
    use = ok & warm
    counts = {"samples": int(ok.sum()), "rejected_cold": int((ok & ~warm).sum())}
    bins = binned_mean(n[use], f[use], cfg["bin_rpm"], cfg["motoring_min_bin_samples"])
    if len(bins["speed_rpm"]) < cfg["motoring_degree"] + 1:
        return None, counts, [{"what": "motoring curve", "why": "too few speed bins with "
                               "EEC3 friction (SPN 514) samples"}]
    # Bin means, equally weighted: the mean keeps what dither the known auxiliaries give the
    # 1 % steps of SPN 514 − SPN 2978 (a median would keep the steps), and equal weights stop
    # the hours at idle from pulling the curve there.
    x0 = float(np.mean(bins["speed_rpm"]))
    design = lambda s: np.vander((np.asarray(s, float) - x0) / 1000.0, cfg["motoring_degree"] + 1)  # noqa: E731
    params, *_ = np.linalg.lstsq(design(bins["speed_rpm"]), bins["value"], rcond=None)
    resid = bins["value"] - design(bins["speed_rpm"]) @ params
    supported = [float(bins["speed_rpm"][0]), float(bins["speed_rpm"][-1])]
    if len(grid) == 0:
        grid = np.arange(supported[0], supported[1] + 1, cfg["grid_step_rpm"])
    # Beyond the data the polynomial (the friction law's own form) is extrapolated, flagged.
    inside = (grid >= supported[0]) & (grid <= supported[1])
    friction = design(grid) @ params
    counts["used"] = int(use.sum())
    result = {"speed_rpm": grid.tolist(), "torque_nm": (-friction).tolist(),
              "extrapolated": (~inside).tolist(), "supported_rpm": supported,
              "source": "EEC3 nominal friction (SPN 514 − SPN 2978) × SPN 544, robust "
                        f"polynomial of degree {cfg['motoring_degree']} in speed",
              "residual_rms_nm": float(np.sqrt(np.mean(resid ** 2))),
              "bins": {"speed_rpm": bins["speed_rpm"].tolist(),
                       "torque_nm": (-bins["value"]).tolist(), "n": bins["n"].tolist()}}
    result["fuel_cut_check"], counts["fuel_cut"] = fuel_cut_check(df, grid, -friction, cfg)
    return result, counts, []


def fuel_cut_check(df: pl.DataFrame, grid: np.ndarray, motoring_nm: np.ndarray,
                   cfg: dict) -> tuple[dict | None, dict]:
    """Fuel cut: LFE rate ≤ ``fuel_cut_g_per_h`` with the pedal released above idle: there the
    map torque should be the motoring torque; per speed bin the median difference."""
    fuel = col(df, "fuel_rate_raw_g_per_h")
    if not np.isfinite(fuel).any():
        fuel = col(df, "fuel_rate_g_per_h")
    if not np.isfinite(fuel).any():
        return None, {"why": missing(df, "fuel_rate_g_per_h")}
    n, t = col(df, "engine_speed_rpm"), col(df, "engine_map_torque_nm")
    pedal, act = col(df, "accelerator_pedal_pct"), col(df, "actual_torque_pct")
    cut = (fuel <= cfg["fuel_cut_g_per_h"]) & np.isfinite(t) & (n >= cfg["fuel_cut_min_rpm"])
    if np.isfinite(pedal).any():
        cut &= pedal <= cfg["released_pedal_pct"]
    counts = {"samples": int(cut.sum())}
    if cut.sum() < cfg["min_bin_samples"]:
        return None, counts
    bins = binned_quantile(n[cut], t[cut], cfg["bin_rpm"], 0.5, cfg["min_bin_samples"])
    curve = np.interp(bins["speed_rpm"], grid, motoring_nm)
    return {"speed_rpm": bins["speed_rpm"].tolist(), "map_torque_nm": bins["value"].tolist(),
            "motoring_nm": curve.tolist(), "diff_nm": (bins["value"] - curve).tolist(),
            "n": bins["n"].tolist(),
            "median_actual_torque_pct": float(np.nanmedian(act[cut])) if np.isfinite(act[cut]).any() else None,
            "note": "SPN 513 near 0 % in fuel cut: it reports indicated torque, so the map "
                    "torque there is the motoring torque"}, counts


# ---- the stage -------------------------------------------------------------------------------
def plot(df: pl.DataFrame, meta: dict, ident: dict, cfg: dict, path: Path) -> None:
    """Full-load and motoring curves with the samples behind them and the EC1 points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref = (meta.get("reference_torque_nm") or {}).get("value")
    ec1 = ec1_curve(meta.get("ec1"), ref)
    n, t = col(df, "engine_speed_rpm"), col(df, "engine_map_torque_nm")
    fig, ax = plt.subplots(figsize=(8, 5))
    ok = np.isfinite(n) & np.isfinite(t)
    ax.plot(n[ok][::7], t[ok][::7], ".", ms=1, color="0.75", label="all samples (1 in 7)")
    fl = ident.get("full_load")
    if fl:
        mask, _ = full_load_mask(df, cfg, ec1)
        ax.plot(n[mask], t[mask], ".", ms=2.5, color="tab:orange", label="full-load samples")
        g, tq, ex = (np.array(fl[k]) for k in ("speed_rpm", "torque_nm", "extrapolated"))
        ax.plot(g, np.where(ex, np.nan, tq), "-", color="tab:red", lw=2, label="full load (measured)")
        ax.plot(g, np.where(ex, tq, np.nan), "--", color="tab:red", lw=1, label="full load (EC1 shape)")
    if ec1 is not None:
        ax.plot(*ec1, "ks", ms=5, mfc="none", label="EC1 torque-curve points")
    mo = ident.get("motoring")
    if mo:
        g, tq, ex = (np.array(mo[k]) for k in ("speed_rpm", "torque_nm", "extrapolated"))
        ax.plot(g, np.where(ex, np.nan, tq), "-", color="tab:blue", lw=2, label="motoring (EEC3)")
        ax.plot(g, np.where(ex, tq, np.nan), "--", color="tab:blue", lw=1)
        fc = mo.get("fuel_cut_check")
        if fc:
            ax.plot(fc["speed_rpm"], fc["map_torque_nm"], "v", color="tab:green", ms=5,
                    label="fuel-cut medians")
    ax.set_xlabel("engine speed, rpm (EEC1 SPN 190)")
    ax.set_ylabel("map torque, N m ((SPN 513 − 514 + 2978) × SPN 544)")
    ax.set_title("Full-load and motoring curves")
    ax.axhline(0, color="k", lw=0.5)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_stage(aligned: Path, out: Path, cfg: dict, assumed: dict) -> dict:
    """Read aligned.parquet (+ aligned.json), identify, write torque.json and the plot."""
    started = time.monotonic()
    df, meta = read_aligned(aligned)
    out.mkdir(parents=True, exist_ok=True)
    ident: dict = {}
    fl, c_fl, nid = full_load(df, meta, cfg, assumed["relative_humidity"])
    ident["full_load"] = fl
    ref = (meta.get("reference_torque_nm") or {}).get("value")
    grid = np.array(fl["speed_rpm"]) if fl else speed_grid(df, ec1_curve(meta.get("ec1"), ref), cfg)
    mo, c_mo, nid_mo = motoring(df, grid, cfg)
    ident["motoring"] = mo
    nid += nid_mo
    if not has(df, "reference_torque_nm"):
        nid.append({"what": "torques in N m", "why": "no reference torque (EC1 SPN 544)"})
    counts = {"rows": df.height, "full_load": c_fl, "motoring": c_mo}
    plots = []
    if fl or mo:
        plot(df, meta, ident, cfg, out / "full_load.png")
        plots.append({"file": f"{out.name}/full_load.png", "title": "Full-load and motoring curves"})
    doc = stage_document("torque", ["aligned.parquet", "aligned.json"], cfg, ident, nid, counts,
                         plots, started, ["full_load", "motoring"])
    write_json(doc, out / "torque.json")
    return doc


__all__ = ["ec1_curve", "full_load_mask", "binned_quantile", "full_load", "motoring",
           "fuel_cut_check", "run_stage", "robust_stats"]
