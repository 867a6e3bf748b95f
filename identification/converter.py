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

with m from VW (SPN 582), θ from VDS pitch (SPN 1337 … as aligned), a and v from CCVS, i_g
and r_dyn/i_axle from the driveline stage. The coefficients — c_a = (1 + e)/η, c_g = 1/η,
c_0 = f/η, c_v = ½ρC_dA/η — are fitted by robust least squares (Huber, statsmodels RLM) on
locked-converter phases, where T_turbine = T_brake is known, and s_g is each gear's
remaining efficiency factor (median ratio there). As in the bus model
(:mod:`simulation.vehicle`), a locked converter's engine inertia is part of the effective
rotating mass; with the converter open it is on the pump side and taken out by J dω/dt.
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
from identification.driveline import (RAD_S_PER_RPM, col, missing, near_change, read_aligned,
                                      robust_stats, stage_document, write_json)

G_M_PER_S2 = 9.80665  # standard gravity (ISO 80000-3)


def centred_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average over ``window`` samples (odd), NaN-aware (NaN where none)."""
    if window <= 1:
        return np.asarray(x, float)
    ok = np.isfinite(x)
    k = np.ones(window)
    s = np.convolve(np.where(ok, x, 0.0), k, "same")
    c = np.convolve(ok.astype(float), k, "same")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(c >= window / 2, s / c, np.nan)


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
    i_g = np.array([ratio_of.get(int(g), np.nan) if np.isfinite(g) else np.nan for g in gear])
    mass = col(df, "vehicle_mass_kg")
    mass_source = "VW SPN 582"
    if not np.isfinite(mass).any():
        m = (driveline.get("mass_kg") or {}).get("median") or assumed["mass_kg"]
        mass, mass_source = np.full(len(t), float(m)), "assumed: pipeline.toml [identification.assumed] mass_kg"
    mass = np.where(np.isfinite(mass), mass, np.nanmedian(mass))
    pitch = col(df, "pitch_deg")
    grade_source = "VDS pitch"
    if not np.isfinite(pitch).any():
        pitch, grade_source = np.zeros(len(t)), "none: level road assumed (no VDS pitch)"
    pitch = np.where(np.isfinite(pitch), centred_mean(pitch, w), 0.0)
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
            "sin_theta": np.sin(np.radians(pitch)), "braking": braking, "shifting": shifting,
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


def _regressors(s: dict) -> np.ndarray:
    """[m a, m g sin θ, m g, v²]: the road-load terms, N (and m²/s² for the drag)."""
    return np.column_stack([s["m"] * s["a"], s["m"] * G_M_PER_S2 * s["sin_theta"],
                            s["m"] * G_M_PER_S2, s["v"] ** 2])


class ForceBalance:
    """Wheel-force model T_turbine · i_g / (r/i_axle) = s_g · X·c, fitted where the converter
    is locked (scikit-learn-like: ``fit``, ``predict``; learned ``coef_``, ``gear_scale_``)."""

    NAMES = ("(1+e)/eta", "1/eta", "f/eta", "0.5 rho CdA/eta")

    def __init__(self, min_samples: int) -> None:
        self.min_samples = min_samples

    def fit(self, x: np.ndarray, y: np.ndarray, gear: np.ndarray) -> "ForceBalance":
        import statsmodels.api as sm

        fit = sm.RLM(y, x, M=sm.robust.norms.HuberT()).fit()
        self.coef_ = np.asarray(fit.params)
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


def calibrate(s: dict, cfg: dict) -> tuple[ForceBalance | None, dict]:
    """The force balance on locked, driving, unbraked, steady samples."""
    y = s["brake_nm"] * s["i_g"] / s["k_m"]
    x = _regressors(s)
    use = ((s["lock"] == 1) & (s["gear"] >= 1) & ~s["braking"] & ~s["shifting"]
           & (s["v"] >= cfg["min_speed_m_per_s"]) & (s["brake_nm"] >= cfg["min_pump_torque_nm"])
           & np.isfinite(y) & np.all(np.isfinite(x), axis=1))
    counts = {"locked_samples": int(np.nansum(s["lock"] == 1)), "used": int(use.sum())}
    if use.sum() < cfg["min_calibration_samples"]:
        return None, counts
    model = ForceBalance(cfg["min_bin_samples"]).fit(x[use], y[use], s["gear"][use])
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


def run_stage(aligned: Path, driveline_dir: Path, out: Path, cfg: dict, assumed: dict) -> dict:
    """Read aligned.parquet and driveline.json, identify, write converter.json, points, plot."""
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
        _identify(df, meta, driveline, cfg, assumed, out, ident, nid, counts)
    doc = stage_document("converter", ["aligned.parquet", "driveline/driveline.json"], cfg,
                         ident, nid, counts, ident.pop("_plots", []), started,
                         ["mp1000_nm", "torque_ratio"])
    write_json(doc, out / "converter.json")
    return doc


def _identify(df, meta, driveline, cfg, assumed, out, ident, nid, counts) -> None:
    s = signals(df, meta, driveline, cfg, assumed)
    ident["assumptions"] = s["sources"]
    model = None
    need = missing(df, "vehicle_speed_m_per_s", "acceleration_m_per_s2", "current_gear")
    if need or not s["k_m"]:
        nid.append({"what": "torque ratio μ(ν)", "why": need or "no r_dyn/i_axle in driveline.json"})
    else:
        model, counts["calibration"] = calibrate(s, cfg)
        if model is None:
            nid.append({"what": "torque ratio μ(ν)", "why": "too few locked-converter samples "
                        "to calibrate the force balance"})
        elif bad := implausible(model, cfg["force_balance_bounds"]):
            nid.append({"what": "torque ratio μ(ν)", "why": "the wheel-force balance fitted "
                        "where the converter is locked is not physical (" + "; ".join(bad)
                        + f"); grade: {s['sources']['grade']}"})
            ident["force_balance_rejected"] = dict(zip(ForceBalance.NAMES, model.coef_.tolist()))
            model = None
    if model is None:
        # MP1000 needs no turbine torque: a unit model keeps the code path, μ is dropped.
        model = ForceBalance(1)
        model.coef_, model.gear_scale_ = np.full(4, np.nan), {1: 1.0}
    else:
        ident["force_balance"] = {
            "coefficients": dict(zip(ForceBalance.NAMES, model.coef_.tolist())),
            "gear_scale": model.gear_scale_, "n": model.n_,
            "median_abs_residual_n": model.residual_n_,
            "method": "robust least squares (Huber) on locked-converter phases"}
    lead = speed_lead(df, meta, driveline, cfg, assumed, model)
    ident["speed_lead"] = lead
    if lead["lead_s"]:
        s = signals(df, meta, driveline, cfg, assumed, lead_s=lead["lead_s"])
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
           "read_driveline"]
