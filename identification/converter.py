"""Torque-converter characteristics μ(ν) and MP1000(ν) from the bus's own signals.

While the lockup clutch is open (ETC1 SPN 573 = 0) and a gear is engaged (VDI 2153 /
VECTO ``.vtcc`` form, :mod:`simulation.converter`):

    ν       = n_turbine / n_pump                 ETC1 SPN 161 / EEC1 SPN 190
    T_pump  = T_brake − J dω/dt                  (SPN 513 − 514) × SPN 544, J from EC1 SPN 1794,
                                                 dω/dt at the identified lead (speed_lead)
    MP1000  = T_pump / (n_pump / 1000)²
    μ       = T_turbine / T_pump

The bus does not send the turbine torque. It comes from the vehicle's force balance at the
wheels (Wang & Rakha 2016, Eq. 5; Gillespie 1992 ch. 4) carried back through the axle and
the gear,

    T_turbine · i_g / (r_dyn / i_axle) = s_g · [c_a m a + c_g m g sin θ + c_0 m g + c_v v²],

with m from VW (SPN 582), a and v from CCVS, i_g and r_dyn/i_axle from the driveline stage,
and θ from the DEM (``--dem``) or else the VDS pitch (SPN 583) instrumented by its own
distance profile (:mod:`identification.converter_grade`: a noisy pitch as the regressor
would attenuate 1/η). The coefficients — c_a = (1 + e)/η, c_g = 1/η, c_0 = f/η,
c_v = ½ρC_dA/η — are fitted on locked-converter phases, where T_turbine = T_brake is known
(robust least squares, Huber, statsmodels RLM, on the DEM grade; two-stage least squares
on the instrumented pitch), with 95 % intervals from a block bootstrap; s_g is each gear's
remaining efficiency factor (median ratio there). μ(ν) is not identified, and says why,
when the interval of 1/η is too wide or a coefficient leaves its physical range. As in the
bus model (:mod:`simulation.vehicle`), a locked converter's engine inertia is part of the
effective rotating mass; with the converter open it is on the pump side and taken out by
J dω/dt.
Gears never seen locked take s_g of the nearest gear that was. Samples with the service
brake applied, shifting, near a lockup engagement or release, or at too low speed or pump
torque are left out (counted). A gear the converter is never locked in (first gear, as a
rule) has no s_g of its own: its coupling plateau gives it (:func:`coupling_plateau`).
Every ν bin gives μ and MP1000 as medians with their IQR and n.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import polars as pl

from acquisition.errors import InputError
from identification.driveline import (RAD_S_PER_RPM, col, missing, near_change, per_gear,
                                      read_aligned, robust_stats, stage_document, write_json)
from identification.designs import rank_why
from identification.smoothing import centred_mean

G_M_PER_S2 = 9.80665  # standard gravity (ISO 80000-3)


def centred_slope(x: np.ndarray, t: np.ndarray, window: int) -> np.ndarray:
    """(x(t+h) − x(t−h)) / (2h Δt): the derivative averaged over the window (h = window // 2)."""
    h = max(1, window // 2)
    out = np.full(len(x), np.nan)
    out[h:-h] = (x[2 * h:] - x[:-2 * h]) / (t[2 * h:] - t[:-2 * h])
    return out


def read_driveline(folder: str | Path) -> dict:
    """``identified`` of driveline.json (a folder or the file)."""
    path = Path(folder)
    path = path if path.suffix == ".json" else path / "driveline.json"
    if not path.is_file():
        raise InputError("no such file (run `busmap driveline` first)", path=path)
    try:
        return json.loads(path.read_text())["identified"]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise InputError(f"not a driveline.json: {err}", path=path) from None


def signals(df: pl.DataFrame, meta: dict, driveline: dict, cfg: dict, assumed: dict,
            lead_s: float = 0.0) -> dict:
    """The per-sample quantities of the method (arrays), smoothed over ``window_s``;
    J dω/dt taken ``lead_s`` earlier than the torque (see :func:`speed_lead`)."""
    t = col(df, "time_s")
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.1
    # The turbine torque comes from the acceleration, a slope over window_s: the pump side
    # of μ is smoothed alike. MP1000 and ν are instantaneous: a short window (pump_window_s).
    w = max(1, int(round(cfg["window_s"] / dt)) | 1)
    wp = max(1, int(round(cfg["pump_window_s"] / dt)) | 1)
    n_p = centred_mean(col(df, "engine_speed_rpm"), wp)
    n_t = centred_mean(col(df, "input_shaft_speed_rpm"), wp)
    inertia = meta.get("engine_inertia_kg_m2")
    inertia_source = "EC1 SPN 1794"
    if not inertia:
        inertia, inertia_source = assumed["engine_inertia_kg_m2"], \
            "assumed: pipeline.toml [identification.assumed] engine_inertia_kg_m2"
    omega = col(df, "engine_speed_rpm") * RAD_S_PER_RPM
    if lead_s:
        omega = np.interp(t - lead_s, t, omega)
    domega, domega_p = centred_slope(omega, t, w), centred_slope(omega, t, wp)
    brake = centred_mean(col(df, "engine_brake_torque_nm"), w)
    brake_p = centred_mean(col(df, "engine_brake_torque_nm"), wp)
    gear = col(df, "current_gear")
    ratio_of = {r["gear"]: r["ratio"] for r in driveline.get("gear_ratios") or []}
    i_g = per_gear(gear, ratio_of)
    mass = col(df, "vehicle_mass_kg")
    mass_source = "VW SPN 582"
    if not np.isfinite(mass).any():
        m = (driveline.get("mass_kg") or {}).get("median") or assumed["mass_kg"]
        mass, mass_source = np.full(len(t), float(m)), "assumed: pipeline.toml [identification.assumed] mass_kg"
    mass = np.where(np.isfinite(mass), mass, np.nanmedian(mass))
    pitch = centred_mean(col(df, "pitch_deg"), w)
    grade_source = ("VDS pitch" if np.isfinite(pitch).any()
                    else "none: level road assumed (no VDS pitch)")
    braking = (col(df, "brake_switch") == 1) | (col(df, "brake_pedal_pct") > cfg["max_brake_pedal_pct"])
    # Only changes between driving gears are shifts: engaging first gear from neutral at a
    # pull-away is where the converter works near stall, the samples most wanted here.
    driving = np.where(gear >= 1, gear, np.nan)
    shifting = (col(df, "shift_in_process") == 1) | (
        near_change(t, driving, cfg["shift_guard_s"]) if np.isfinite(driving).any() else False)
    # Engaging or opening, the lockup clutch slips under control: neither the converter's
    # law nor the locked coupling holds, and the engine speed's swing makes J dω/dt large.
    lock = col(df, "lockup_engaged")
    locking = near_change(t, lock, cfg["lockup_guard_s"]) if np.isfinite(lock).any() else False
    return {"t": t, "n_p": n_p, "n_t": n_t, "nu": n_t / n_p, "brake_nm": brake,
            "locking": locking,
            "pump_nm": brake - inertia * domega, "inertia_nm": inertia * domega_p,
            "pump_instant_nm": brake_p - inertia * domega_p,
            "gear": gear, "i_g": i_g, "k_m": driveline.get("wheel_radius_over_axle_ratio_m"),
            "lock": col(df, "lockup_engaged"), "v": col(df, "vehicle_speed_m_per_s"),
            "a": col(df, "acceleration_m_per_s2"), "m": mass,
            "sin_theta": np.sin(np.radians(np.nan_to_num(pitch))),
            "pitch_sin_theta": np.sin(np.radians(pitch)), "braking": braking, "shifting": shifting,
            "pedal": col(df, "accelerator_pedal_pct"),
            "sources": {"engine_inertia_kg_m2": inertia, "inertia_source": inertia_source,
                        "mass": mass_source, "grade": grade_source}}


def mp1000_scatter(pts: pl.DataFrame, cfg: dict) -> float:
    """Median |ln MP1000 − its ν-bin median| of converter points: the capacity's scatter."""
    nu, mp = pts["speed_ratio"].to_numpy(), pts["mp1000_nm"].to_numpy()
    k = np.floor(nu / cfg["speed_ratio_bin"]).astype(int)
    ok = np.isfinite(mp) & (mp > 0)
    dev = [np.log(mp[sel]) - np.median(np.log(mp[sel])) for b in np.unique(k)
           if (sel := ok & (k == b)).sum() >= cfg["min_bin_samples"]]
    return float(np.median(np.abs(np.concatenate(dev)))) if dev else float("nan")


def speed_lead(df: pl.DataFrame, meta: dict, driveline: dict, cfg: dict, assumed: dict,
               model: "ForceBalance") -> dict:
    """The time by which the engine's torque (EEC1 SPN 513) refers to an earlier speed slope
    than the centred derivative of SPN 190 at its own sample, s, identified from the data.

    J1939-71 does not say at which instant within a frame period an ECU computes its torque
    against the speed it sends, nor over which interval a model integrates (an implicit
    step makes the torque of sample i the cause of the slope over [t_i−Δt, t_i]: a lead of
    Δt/2). Where the engine's acceleration changes quickly (the flare of a pull-away, the
    speed drop after a shift) a wrong instant biases T_pump = T_brake − J dω/dt by J ω̈ δ.
    The lead is the one in ±``max_speed_lead_s`` (every ``speed_lead_step_s``) that makes
    MP1000 = T_pump/(n/1000)² — a function of ν alone (VDI 2153) — scatter least over the
    same samples (those usable at no lead)."""
    base = converter_points(signals(df, meta, driveline, cfg, assumed), model, cfg,
                            keep_index=True)[0]
    index = base["index"].to_numpy()
    leads = np.arange(-cfg["max_speed_lead_s"], cfg["max_speed_lead_s"] + 1e-9,
                      cfg["speed_lead_step_s"])
    scatter = []
    for lead in leads:
        s = signals(df, meta, driveline, cfg, assumed, lead_s=float(lead))
        mp = s["pump_instant_nm"][index] / (s["n_p"][index] / 1000.0) ** 2
        scatter.append(mp1000_scatter(base.with_columns(mp1000_nm=pl.Series(mp)), cfg))
    scatter = np.array(scatter)
    if not np.isfinite(scatter).any():
        return {"lead_s": 0.0, "method": "none: no open-converter samples to identify it"}
    best = int(np.nanargmin(scatter))
    return {"lead_s": round(float(leads[best]), 6), "scatter_at_lead": float(scatter[best]),
            "scatter_at_zero": float(scatter[np.argmin(np.abs(leads))]), "samples": len(index),
            "method": "least median |ln MP1000 − bin median| over the lead grid"}


def _regressors(s: dict, sin_theta: np.ndarray | None = None) -> np.ndarray:
    """[m a, m g sin θ, m g, v²]: the road-load terms, N (and m²/s² for the drag); sin θ is
    ``s["sin_theta"]`` unless given."""
    sin_theta = s["sin_theta"] if sin_theta is None else sin_theta
    return np.column_stack([s["m"] * s["a"], s["m"] * G_M_PER_S2 * sin_theta,
                            s["m"] * G_M_PER_S2, s["v"] ** 2])


class ForceBalance:
    """Wheel-force model T_turbine · i_g / (r/i_axle) = s_g · X·c, fitted where the converter
    is locked (scikit-learn-like: ``fit``, ``predict``; learned ``coef_``, ``gear_scale_``).

    ``fit(x, y, gear)``: robust least squares (Huber); with instruments ``z`` (x with the
    instrumented column replaced) two-stage least squares. ``x_scale``: the regressors the
    gear factors s_g are taken with (the best grade estimate; default ``x``)."""

    NAMES = ("(1+e)/eta", "1/eta", "f/eta", "0.5 rho CdA/eta")

    def __init__(self, min_samples: int) -> None:
        self.min_samples = min_samples

    @staticmethod
    def coefficients(x: np.ndarray, y: np.ndarray, z: np.ndarray | None = None) -> np.ndarray:
        """c of y = X c: Huber RLM (statsmodels), or IV2SLS with instruments ``z``."""
        import statsmodels.api as sm

        if z is None:
            return np.asarray(sm.RLM(y, x, M=sm.robust.norms.HuberT()).fit().params)
        from statsmodels.sandbox.regression.gmm import IV2SLS

        return np.asarray(IV2SLS(y, x, z).fit().params)

    def fit(self, x: np.ndarray, y: np.ndarray, gear: np.ndarray, z: np.ndarray | None = None,
            x_scale: np.ndarray | None = None) -> "ForceBalance":
        self.coef_ = self.coefficients(x, y, z)
        x = x if x_scale is None else x_scale
        ratio = y / (x @ self.coef_)
        self.gear_scale_ = {}
        for g in np.unique(gear):
            sel = gear == g
            if sel.sum() >= self.min_samples:
                self.gear_scale_[int(g)] = float(np.median(ratio[sel]))
        self.n_ = len(y)
        self.residual_n_ = float(np.median(np.abs(y - self.predict(x, gear))))
        return self

    def scale(self, gear: np.ndarray) -> np.ndarray:
        """s_g; a gear not seen locked takes the nearest one's."""
        known = np.array(sorted(self.gear_scale_))
        g = np.nan_to_num(np.asarray(gear, float), nan=known[0])
        nearest = known[np.argmin(np.abs(g[:, None] - known[None, :]), axis=1)]
        return np.array([self.gear_scale_[int(k)] for k in nearest])

    def predict(self, x: np.ndarray, gear: np.ndarray) -> np.ndarray:
        return self.scale(gear) * (x @ self.coef_)


def implausible(model: ForceBalance, bounds: dict) -> list[str]:
    """The coefficients of a fitted force balance outside their physical ranges
    (``bounds``: name → [low, high], of those among (1+e)/η, 1/η, f/η, ½ρC_dA/η it names).
    A road grade the fit does not see (no VDS pitch on a hilly route) lands in the other
    terms — 1/η and (1+e)/η below 1, an efficiency above 100 % — and the turbine torque it
    would give is not the bus's."""
    return [f"{name} = {value:.4g} outside [{bounds[name][0]:g}, {bounds[name][1]:g}]"
            for name, value in zip(ForceBalance.NAMES, model.coef_)
            if name in bounds and not bounds[name][0] <= value <= bounds[name][1]]


def calibration_rows(s: dict, cfg: dict, grade: dict | None = None) -> dict:
    """The force balance's rows: locked, driving, unbraked, steady samples with every term
    finite (``use``); y, the regressors x (grade: ``grade["regressor"]``), the instruments z
    (``grade["instrument"]``, or None) and the regressors with the grade estimate (x_scale,
    ``grade["predict"]``). Without ``grade``, ``s["sin_theta"]`` throughout."""
    grade = grade or {"regressor": s["sin_theta"], "instrument": None, "predict": s["sin_theta"]}
    y = s["brake_nm"] * s["i_g"] / s["k_m"]
    x, xs = _regressors(s, grade["regressor"]), _regressors(s, grade["predict"])
    z = None if grade["instrument"] is None else _regressors(s, grade["instrument"])
    finite = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(xs), axis=1)
    if z is not None:
        finite &= np.all(np.isfinite(z), axis=1)
    use = ((s["lock"] == 1) & (s["gear"] >= 1) & ~s["braking"] & ~s["shifting"]
           & (s["v"] >= cfg["min_speed_m_per_s"]) & (s["brake_nm"] >= cfg["min_pump_torque_nm"])
           & np.isfinite(y) & finite)
    return {"use": use, "y": y[use], "x": x[use], "x_scale": xs[use], "t": s["t"][use],
            "gear": s["gear"][use], "z": None if z is None else z[use]}


def calibrate(s: dict, cfg: dict, grade: dict | None = None) -> tuple[ForceBalance | None, dict]:
    """The force balance on locked, driving, unbraked, steady samples
    (:func:`calibration_rows`)."""
    rows = calibration_rows(s, cfg, grade)
    counts = {"locked_samples": int(np.nansum(s["lock"] == 1)), "used": int(rows["use"].sum())}
    if rows["use"].sum() < cfg["min_calibration_samples"]:
        return None, counts
    if why := rank_why(rows["x"], ForceBalance.NAMES, rows["z"], "the force balance"):
        counts["singular"] = why
        return None, counts
    model = ForceBalance(cfg["min_bin_samples"]).fit(rows["x"], rows["y"], rows["gear"],
                                                     rows["z"], rows["x_scale"])
    return model, counts


def converter_points(s: dict, model: ForceBalance, cfg: dict, keep_index: bool = False
                     ) -> tuple[pl.DataFrame, dict]:
    """One row per usable open-converter sample: ν, T_pump, T_turbine, μ, MP1000 (and the
    sample's row in aligned.parquet as ``index`` with ``keep_index``)."""
    open_ = (s["lock"] == 0) & (s["gear"] >= 1) & np.isfinite(s["i_g"])
    # Each step keeps what the one before kept and passed its test; the rejections counted
    # under the step's name.
    tests = [("braking", ~s["braking"]), ("shifting", ~s["shifting"]),
             ("lockup_change", ~s["locking"]),
             ("too_slow", s["v"] >= cfg["min_converter_speed_m_per_s"]),
             ("low_pump_torque", np.minimum(s["pump_nm"], s["pump_instant_nm"]) >= cfg["min_pump_torque_nm"]),
             # Fast run-ups: the engine's inertia takes much of its torque, and the
             # difference T_brake − J dω/dt is too uncertain there.
             ("inertia_share", np.abs(s["inertia_nm"]) <= cfg["max_inertia_share"] * np.abs(s["pump_instant_nm"])),
             ("speed_ratio_range", (s["nu"] >= 0) & (s["nu"] <= cfg["max_speed_ratio"]))]
    kept = open_.copy()
    counts = {"open_in_gear": int(open_.sum())}
    for name, ok in tests:
        counts["rejected_" + name] = int((kept & ~ok).sum())
        kept &= ok
    x = _regressors(s)
    t_turb = model.predict(np.nan_to_num(x), s["gear"]) * (s["k_m"] or np.nan) / s["i_g"]
    use = kept & np.isfinite(s["pump_nm"])
    if np.isfinite(model.coef_).all():  # without a force balance MP1000 is still measured
        use &= np.isfinite(t_turb)
    counts["rejected_no_turbine_torque"] = int((kept & ~use).sum())
    counts["used"] = int(use.sum())
    pts = pl.DataFrame({
        "time_s": s["t"][use], "gear": s["gear"][use], "speed_ratio": s["nu"][use],
        "pump_speed_rpm": s["n_p"][use], "turbine_speed_rpm": s["n_t"][use],
        "pump_torque_nm": s["pump_nm"][use], "turbine_torque_nm": t_turb[use],
        "torque_ratio": t_turb[use] / s["pump_nm"][use],
        "mp1000_nm": s["pump_instant_nm"][use] / (s["n_p"][use] / 1000.0) ** 2})
    if keep_index:
        pts = pts.with_columns(index=pl.Series(np.flatnonzero(use)))
    return pts, counts


def coupling_plateau(pts: pl.DataFrame, cfg: dict) -> dict | None:
    """The torque ratio's level above the coupling point in these points: ν-bin medians
    split at ν_c into a falling branch (a parabola) and a plateau (its median c), ν_c where
    the two fit best (least squares).

    In a Trilok converter's coupling range the stator freewheels and μ = 1 (VDI 2153;
    Naunheimer et al., *Automotive Transmissions*, 2011, §8.3): where this gear's μ levels
    off at c ≠ 1 instead, its efficiency factor s_g is off by c. None where fewer than
    ``min_coupling_bins`` bins lie on the plateau, fewer than four below it, or no split has
    a falling branch (dropping at least ``min_branch_drop`` onto it) next to a plateau
    flatter than ``max_plateau_slope_share`` of its slope."""
    nu, mu = pts["speed_ratio"].to_numpy(), pts["torque_ratio"].to_numpy()
    k = np.floor(nu / cfg["speed_ratio_bin"]).astype(int)
    bins = [(np.median(nu[k == b]), np.median(mu[k == b])) for b in np.unique(k)
            if (k == b).sum() >= cfg["min_bin_samples"]]
    if len(bins) < cfg["min_coupling_bins"] + 4:
        return None
    x, y = np.array(bins).T
    best = None
    for split in range(4, len(x) - cfg["min_coupling_bins"] + 1):
        c = float(np.median(y[split:]))
        branch = np.polyfit(x[:split], y[:split], 2)
        sse = float(np.sum((np.polyval(branch, x[:split]) - y[:split]) ** 2)
                    + np.sum((y[split:] - c) ** 2))
        # A plateau is flat next to the branch falling onto it (data that stop short of
        # the coupling point have none).
        fall = np.polyval(np.polyder(branch), x[split - 1])
        flat = abs(np.polyfit(x[split:], y[split:], 1)[0]) <= cfg["max_plateau_slope_share"] * -fall
        drop = np.polyval(branch, x[0]) - c  # a converter multiplies torque, a coupling not
        if fall < 0 and flat and drop >= cfg["min_branch_drop"] and (best is None or sse < best[0]):
            best = (sse, float(x[split]), c, split)
    if best is None:
        return None
    return {"coupling_speed_ratio": best[1], "plateau_torque_ratio": best[2],
            "bins_on_plateau": len(x) - best[3]}


def calibrate_unlocked_gears(pts: pl.DataFrame, model: "ForceBalance", cfg: dict) -> dict:
    """s_g of each driving gear the force balance never saw locked, from its coupling
    plateau (:func:`coupling_plateau`), in place in ``model.gear_scale_``; what was done per
    gear. A gear without a plateau keeps the nearest locked gear's s_g, and says so."""
    done = {}
    for g in sorted({int(v) for v in pts["gear"].unique().to_list()} - set(model.gear_scale_)):
        near = float(model.scale(np.array([g]))[0])
        plateau = coupling_plateau(pts.filter(pl.col("gear") == g), cfg)
        if plateau is None or abs(plateau["plateau_torque_ratio"] - 1) > cfg["max_coupling_correction"]:
            done[g] = {"gear_scale": near, "source": "nearest locked gear (no usable coupling "
                       "plateau)", "plateau": plateau}
            continue
        done[g] = {"gear_scale": near / plateau["plateau_torque_ratio"],
                   "source": "coupling plateau: μ = 1 above the coupling point (VDI 2153)",
                   **plateau}
        model.gear_scale_[g] = done[g]["gear_scale"]
    return done


def overrun_points(s: dict, cfg: dict) -> tuple[pl.DataFrame, dict]:
    """Open-converter samples in gear driven from the wheels: ν above 1 (up to
    ``max_overrun_speed_ratio``) and the pump torque T_brake − J dω/dt below
    −``min_pump_torque_nm`` (the turbine drags the engine: decelerating in a low gear before
    the lockup closes). Only MP1000 = T_pump/(n_pump/1000)² (negative) is read: it needs no
    turbine torque, so service-brake samples count too (VDI 2153's overrun branch)."""
    nu, pump = s["nu"], s["pump_instant_nm"]
    open_ = (s["lock"] == 0) & (s["gear"] >= 1) & (nu > 1.0) & (nu <= cfg["max_overrun_speed_ratio"])
    tests = [("shifting", ~s["shifting"]), ("lockup_change", ~s["locking"]),
             ("too_slow", s["v"] >= cfg["min_converter_speed_m_per_s"]),
             ("low_pump_torque", pump <= -cfg["min_pump_torque_nm"])]
    kept, counts = open_.copy(), {"overrun_in_gear": int(open_.sum())}
    for name, ok in tests:
        counts["rejected_" + name] = int((kept & ~ok).sum())
        kept &= ok
    counts["used"] = int(kept.sum())
    return pl.DataFrame({"speed_ratio": nu[kept], "mp1000_nm": pump[kept] / (s["n_p"][kept] / 1000.0) ** 2,
                         "torque_ratio": np.full(int(kept.sum()), np.nan)}), counts


def bin_points(pts: pl.DataFrame, cfg: dict) -> dict:
    """Per ν bin: median ν, μ and MP1000 medians with IQR and n (bins with ≥ min_bin_samples)."""
    nu = pts["speed_ratio"].to_numpy()
    k = np.floor(nu / cfg["speed_ratio_bin"]).astype(int)
    out = {key: [] for key in ("speed_ratio", "torque_ratio", "torque_ratio_iqr", "mp1000_nm",
                               "mp1000_iqr", "n")}
    for b in np.unique(k):
        sel = k == b
        if sel.sum() < cfg["min_bin_samples"]:
            continue
        mu = robust_stats(pts["torque_ratio"].to_numpy()[sel])
        mp = robust_stats(pts["mp1000_nm"].to_numpy()[sel])
        out["speed_ratio"].append(float(np.median(nu[sel])))
        out["torque_ratio"].append(mu["median"])
        out["torque_ratio_iqr"].append(mu["iqr"])
        out["mp1000_nm"].append(mp["median"])
        out["mp1000_iqr"].append(mp["iqr"])
        out["n"].append(int(sel.sum()))
    return out


def plot(pts: pl.DataFrame, binned: dict, path: Path) -> None:
    """μ(ν) and MP1000(ν): every sample, and the bin medians with their IQR."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    nu = np.array(binned["speed_ratio"])
    for ax, key, iqr, label in ((a1, "torque_ratio", "torque_ratio_iqr", "torque ratio μ"),
                                (a2, "mp1000_nm", "mp1000_iqr", "MP1000, N m")):
        ax.plot(pts["speed_ratio"], pts[key], ".", ms=1.5, color="0.7", label="samples")
        ax.errorbar(nu, binned[key], yerr=np.array(binned[iqr]) / 2, fmt="o-", ms=4,
                    color="tab:red", label="bin median ± IQR/2")
        ax.set_xlabel("speed ratio ν = n_turbine / n_pump")
        ax.set_ylabel(label)
        ax.legend(fontsize=7)
    if len(pts):
        lo, hi = np.percentile(pts["torque_ratio"], [1, 99])
        a1.set_ylim(min(0.5, lo), max(2.6, hi))
    a1.set_title("Torque ratio (turbine torque from the force balance)")
    a2.set_title("Capacity MP1000 = T_pump / (n_pump/1000)²")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_stage(aligned: Path, driveline_dir: Path, out: Path, cfg: dict, assumed: dict,
              road_cfg: dict | None = None, dem: Path | None = None,
              recording: Path | None = None) -> dict:
    """Read aligned.parquet and driveline.json, identify, write converter.json, points, plot.
    ``dem`` (SRTM tiles) gives the force balance the DEM grade (the road stage's method,
    settings ``road_cfg`` = ``[identification.road]``; positions from ``recording``'s NMEA
    when given, else VP)."""
    started = time.monotonic()
    df, meta = read_aligned(aligned)
    driveline = read_driveline(driveline_dir)
    out.mkdir(parents=True, exist_ok=True)
    ident: dict = {"speed_ratio": None, "torque_ratio": None, "mp1000_nm": None}
    nid: list[dict] = []
    counts: dict = {"rows": df.height}
    why = missing(df, "engine_speed_rpm", "engine_brake_torque_nm", "input_shaft_speed_rpm",
                  "lockup_engaged")
    if why:
        nid.append({"what": "converter μ(ν) and MP1000(ν)", "why": why})
    elif not driveline.get("gear_ratios"):
        nid.append({"what": "converter μ(ν) and MP1000(ν)",
                    "why": "no gear ratios in driveline.json"})
    else:
        _identify(df, meta, driveline, cfg, assumed, out, ident, nid, counts, road_cfg, dem,
                  recording)
    inputs = (["aligned.parquet", "driveline/driveline.json"] + (["dem"] if dem else [])
              + (["recording"] if dem and recording else []))
    doc = stage_document("converter", inputs, cfg,
                         ident, nid, counts, ident.pop("_plots", []), started,
                         ["mp1000_nm", "torque_ratio"])
    write_json(doc, out / "converter.json")
    return doc


def grade_terms(df: pl.DataFrame, s: dict, cfg: dict, road_cfg: dict | None,
                dem: Path | None = None, recording: Path | None = None) -> dict:
    """The road grade the force balance takes (sin θ per sample): ``regressor`` (in the
    fit), ``instrument`` (two-stage least squares, or None), ``predict`` (the grade estimate
    the turbine torque and the gear factors are computed with), ``source`` (dem, vds_pitch,
    none), ``description``, ``figures`` and ``notes`` (why a better source was not used).
    The DEM's when ``dem`` is given and the road stage's method can read it, else the VDS
    pitch instrumented by its distance profile (:mod:`identification.converter_grade`),
    else none (a level road: the grade term cannot be fitted)."""
    from identification.converter_grade import cross_fitted_profile, dem_grade
    from identification.road import distance_from_speed

    notes: list[str] = []
    if dem is not None:
        got = dem_grade(df, road_cfg, dem, recording)
        if "why" not in got:
            g = got["sin_theta"]
            return {"source": "dem", "regressor": g, "instrument": None, "predict": g,
                    "description": "DEM (SRTM at the GPS positions, smoothing spline over "
                                   "distance)",
                    "method": "robust least squares (Huber RLM) with the DEM grade",
                    "figures": got["figures"], "notes": notes}
        notes.append(got["why"])
    level = {"source": "none", "regressor": s["sin_theta"], "instrument": None,
             "predict": s["sin_theta"], "method": "robust least squares (Huber RLM), level road",
             "figures": {}, "notes": notes}
    if not np.isfinite(s["pitch_sin_theta"]).any():
        if dem is None:
            notes.append("--dem DIR (SRTM tiles of the route) would give it the DEM grade")
        return {**level, "description": s["sources"]["grade"]}
    distance, _ = distance_from_speed(s["t"], s["v"])
    prof = cross_fitted_profile(s["t"], distance, col(df, "pitch_deg"), cfg)
    if "why" in prof:
        notes.append(f"VDS pitch: {prof['why']}")
        return {**level, "description": "none: level road assumed (the VDS pitch's distance "
                "profile could not be built, and the pitch itself would bias 1/η)"}
    return {"source": "vds_pitch", "regressor": s["pitch_sin_theta"],
            "instrument": np.sin(np.radians(prof["instrument_deg"])),
            "predict": np.sin(np.radians(prof["profile_deg"])),
            "description": "VDS pitch, instrumented by its distance profile",
            "method": "two-stage least squares (statsmodels IV2SLS): the 1-s mean pitch "
                      "instrumented by the other fold's smoothing spline of pitch over distance",
            "figures": {"pitch_noise_deg": prof["noise_deg"], "profile_lambda": prof["lambda"],
                        "lambda_at_bound": prof["lambda_at_bound"],
                        "bins_per_fold": prof["bins_per_fold"],
                        "pitch_noise_method": "RMS of the pitch (as aligned) about the other "
                                              "fold's profile"},
            "notes": notes}


def grade_estimate(s: dict, cfg: dict, grade: dict, model: ForceBalance) -> dict:
    """converter.json's ``grade_estimator``: the source and method, the coefficients and
    their 95 % block-bootstrap intervals, the grade signal where locked (SD of the grade
    estimate, °), the first stage of an instrumented fit, the naive Huber fit on the 1-s
    mean pitch (what the pitch's noise does to 1/η), and the grade source's figures."""
    from identification.converter_grade import block_bootstrap, first_stage, percentile_ci

    rows = calibration_rows(s, cfg, grade)
    x, y, z = rows["x"], rows["y"], rows["z"]
    draws = block_bootstrap(lambda i: ForceBalance.coefficients(
        x[i], y[i], None if z is None else z[i]), rows["t"], cfg)
    sin_theta = rows["x_scale"][:, 1] / rows["x_scale"][:, 2]
    est = {"source": grade["source"], "grade": grade["description"], "method": grade["method"],
           "coefficients": dict(zip(ForceBalance.NAMES, model.coef_.tolist())),
           "ci95": dict(zip(ForceBalance.NAMES, percentile_ci(draws))),
           "grade_signal_deg": float(np.degrees(np.std(np.arcsin(sin_theta)))),
           "bootstrap": {"draws": len(draws), "block_s": cfg["ci_block_s"],
                         "method": "blocks of locked samples resampled with replacement; "
                                   "percentile interval"},
           "n": int(len(y)), "notes": grade["notes"], **grade["figures"]}
    if z is not None:
        est["first_stage"] = first_stage(x[:, 1], z)
    if np.isfinite(s["pitch_sin_theta"]).any():
        naive = calibration_rows(s, cfg, {"regressor": s["pitch_sin_theta"], "instrument": None,
                                          "predict": s["pitch_sin_theta"]})
        c = ForceBalance.coefficients(naive["x"], naive["y"])
        est["naive"] = {**dict(zip(ForceBalance.NAMES, c.tolist())),
                        "method": "robust least squares (Huber RLM) on the 1-s mean VDS pitch: "
                                  "its noise attenuates 1/η"}
    return est


def fit_force_balance(s: dict, cfg: dict, grade: dict, ident: dict, nid: list,
                      counts: dict) -> ForceBalance | None:
    """The locked-phase force balance with ``grade`` (:func:`grade_terms`), its figures in
    ``ident["grade_estimator"]``; None (and why in ``nid``) when it is not identified: too
    few samples, 1/η not identified by the grade (:func:`converter_grade.unidentified_why`),
    or a coefficient outside ``force_balance_bounds``."""
    from identification.converter_grade import unidentified_why

    model, counts["calibration"] = calibrate(s, cfg, grade)
    notes = "".join(f"; {n}" for n in grade["notes"])
    if grade["source"] == "none":
        ident["grade_estimator"] = {"source": "none", "grade": grade["description"],
                                    "notes": grade["notes"]}
    if model is None:
        used = counts["calibration"]["used"]
        singular = counts["calibration"].get("singular")
        # a level road assumed (no pitch, no DEM) leaves the grade column 0: say where from
        nid.append({"what": "torque ratio μ(ν)", "why": (
            f"{singular}; grade: {grade['description']}{notes}" if singular else
            f"too few locked-converter samples to calibrate the force balance "
            f"({used} < min_calibration_samples {cfg['min_calibration_samples']})")})
        return None
    rejected = dict(zip(ForceBalance.NAMES, model.coef_.tolist()))
    if grade["source"] != "none":
        est = ident["grade_estimator"] = grade_estimate(s, cfg, grade, model)
        if why := unidentified_why(est, cfg):
            nid.append({"what": "torque ratio μ(ν)", "why": "the force balance's grade term "
                        f"is not identified by this drive: {why}{notes}"})
            ident["force_balance_rejected"] = rejected
            return None
    if bad := implausible(model, cfg["force_balance_bounds"]):
        low = cfg["force_balance_bounds"].get("(1+e)/eta", [-np.inf])[0]
        if grade["source"] == "vds_pitch" and model.coef_[0] < low:
            # pitch = θ + k a/g (an inclinometer reads the specific force): the fit takes
            # k m a into the pitch term, (1+e)/η comes out low by k/η; the DEM has no a/g
            notes += ("; a VDS pitch that also reads the acceleration (k a/g) lowers "
                      "(1+e)/η by k/η: --dem gives a grade that does not")
        nid.append({"what": "torque ratio μ(ν)", "why": "the wheel-force balance fitted "
                    "where the converter is locked is not physical (" + "; ".join(bad)
                    + f"); grade: {grade['description']}{notes}"})
        ident["force_balance_rejected"] = rejected
        return None
    return model


def _identify(df, meta, driveline, cfg, assumed, out, ident, nid, counts, road_cfg=None,
              dem=None, recording=None) -> None:
    s = signals(df, meta, driveline, cfg, assumed)
    ident["assumptions"] = s["sources"]
    model = grade = None
    need = missing(df, "vehicle_speed_m_per_s", "acceleration_m_per_s2", "current_gear")
    if need or not s["k_m"]:
        nid.append({"what": "torque ratio μ(ν)", "why": need or "no r_dyn/i_axle in driveline.json"})
    else:
        grade = grade_terms(df, s, cfg, road_cfg, dem, recording)
        s["sources"]["grade"] = grade["description"]
        s["sin_theta"] = grade["predict"]
        model = fit_force_balance(s, cfg, grade, ident, nid, counts)
    if model is None:
        # MP1000 needs no turbine torque: a unit model keeps the code path, μ is dropped.
        model = ForceBalance(1)
        model.coef_, model.gear_scale_ = np.full(4, np.nan), {1: 1.0}
    else:
        ident["force_balance"] = {
            "coefficients": dict(zip(ForceBalance.NAMES, model.coef_.tolist())),
            "ci95": ident["grade_estimator"].get("ci95"),
            "gear_scale": model.gear_scale_, "n": model.n_,
            "median_abs_residual_n": model.residual_n_,
            "method": grade["method"] + " on locked-converter phases"}
    lead = speed_lead(df, meta, driveline, cfg, assumed, model)
    ident["speed_lead"] = lead
    if lead["lead_s"]:
        s = signals(df, meta, driveline, cfg, assumed, lead_s=lead["lead_s"])
        if grade is not None:
            s["sin_theta"] = grade["predict"]
    pts, counts["points"] = converter_points(s, model, cfg)
    if np.isfinite(model.coef_).all() and len(pts):
        ident["unlocked_gears"] = calibrate_unlocked_gears(pts, model, cfg)
        pts, counts["points"] = converter_points(s, model, cfg)
        ident["force_balance"]["gear_scale"] = model.gear_scale_
    pts.write_parquet(out / "points.parquet")
    binned = bin_points(pts, cfg)
    if not binned["n"]:
        nid.append({"what": "converter μ(ν) and MP1000(ν)",
                    "why": "no open-converter samples in gear after the rejections"})
        return
    mu_known = bool(np.isfinite(model.coef_).all())
    ident.update({"speed_ratio": binned["speed_ratio"],
                  "torque_ratio": binned["torque_ratio"] if mu_known else None,
                  "torque_ratio_iqr": binned["torque_ratio_iqr"] if mu_known else None,
                  "mp1000_nm": binned["mp1000_nm"], "mp1000_iqr": binned["mp1000_iqr"],
                  "n": binned["n"],
                  "supported_speed_ratio": [min(binned["speed_ratio"]), max(binned["speed_ratio"])],
                  "method": "open converter in gear: ν = n_in/n_eng, T_pump = T_brake − J dω/dt, "
                            "T_turbine from the wheel-force balance calibrated where locked; "
                            "medians per ν bin"})
    over, counts["overrun"] = overrun_points(s, cfg)
    obinned = bin_points(over, cfg)
    ident["overrun"] = {"speed_ratio": obinned["speed_ratio"], "mp1000_nm": obinned["mp1000_nm"],
                        "mp1000_iqr": obinned["mp1000_iqr"], "n": obinned["n"],
                        "method": "open converter in gear, driven from the wheels (ν > 1): "
                                  "MP1000 = T_pump/(n/1000)² per ν bin; μ not read"}
    plot(pts, binned, out / "converter.png")
    ident["_plots"] = [{"file": f"{out.name}/converter.png",
                        "title": "Converter torque ratio and MP1000 over speed ratio"}]


__all__ = ["ForceBalance", "calibrate", "converter_points", "bin_points", "run_stage",
           "read_driveline", "grade_terms", "grade_estimate"]
