"""Road load of the recorded bus: mass, rolling resistance f, k, w and drag, identified.

Road-load equation (seed 002, Eq. 1; :mod:`simulation.roadload`)::

    F_res = m g sin(atan G) + ½ ρ Cd A v² + m g (f + k v + w v²)

Three estimates, each from other signals:

* **mass** — VW axle weights (SPN 582 by axle SPN 928) per stop-to-stop segment when the
  bus sends them (:func:`identification.driveline.mass`); otherwise the force balance in
  accelerations, per segment: with the lockup closed and the service brake released the
  wheels get F_w = T_b · i_g η_g · η_a / (r/i_a) (T_b = (SPN 513 − 514) × SPN 544, i_g =
  ETC1 SPN 161 / 191, r/i_a = v / ω_out), and F_w = m ((1 + e) a + g sin θ) + R(v), with
  R(v) = A + B v + C v² fitted over all such samples together with m (linear least
  squares) and each segment's m from its own samples with R subtracted; e includes the
  engine's inertia when the lockup is closed, as :mod:`simulation.vehicle` does. Its
  standard error is the residual scatter over √Σx².
* **f, k, w by cumulative fuel** — seed 002 §2.3: the parameters minimise the squared
  difference between the simulated and the recorded mass of fuel consumed along the route.
  The simulation is busmap's bus model (:func:`simulation.vehicle.simulate`, backward:
  the recorded speed imposed) with the identified bus (``OUT/bus.toml``: the maps, ratios,
  shift schedule, the auxiliaries the engine reports as a ``cycle_channel``), the grade
  (``grade_sources``: road.parquet from a DEM, else VDS pitch, else road.parquet from the
  GPS altitude, else level — GPS altitude errors are correlated over ~30 s, survive the
  road stage's spline as spurious hills, and their climbs cost fuel their descents do not
  give back: on a 40-min synthetic drive that grade made the model burn 12 % more than the
  bus with the true road load, VDS pitch 1 %) and the mass above. The cumulative
  difference simulated − recorded is nearly a random walk (model errors add up), so by
  default (``objective = "increments"``) the squares of its increments over
  ``fuel_window_s`` are minimised — generalised least squares of the paper's criterion,
  which weighs every part of the drive alike instead of the late ones most;
  ``"cumulative"`` takes the paper's sum literally. Each residual costs a
  simulation of the whole drive and the fuel is close to linear in (f, k, w) (the map's
  Willans line), so it is solved by Gauss-Newton steps on a forward-difference Jacobian
  taken once at the start (chord method: 4 simulations, then one a step, where
  :func:`scipy.optimize.least_squares` took 30 without converging), with an active set
  for the bounds. A city drive rarely determines all three: 1, v and
  v² over 0-60 km/h are nearly collinear in the cumulative fuel, and the weakest direction
  then only amplifies model error (grade, efficiencies) into k and w. The step is
  therefore taken through the truncated SVD of the Jacobian (:func:`truncated_step`):
  directions the drive determines worse than ``max_condition`` stay at the assumed values,
  and the JSON names them. Covariance
  s² (JᵀJ)⁻¹ from its Jacobian, inflated by (1 + ρ₁)/(1 − ρ₁) for the lag-1
  autocorrelation ρ₁ of the residuals (cumulative residuals are far from independent;
  the AR(1) variance-inflation factor, e.g. Box, Jenkins & Reinsel, "Time Series
  Analysis", §2.1), t-quantile confidence intervals. Whether the parameters can be told
  apart is read off the correlation matrix (pairs above ``max_correlation``) and its
  condition number. w and Cd·A never can: both multiply v² (m g w v² and ½ ρ Cd A v²), so
  Cd·A is held at its assumed value and w carries the difference — said in the JSON.
* **coasting check** — samples without fuel (SPN 513 at most ``fuel_cut_torque_pct``)
  and without the service brake, in neutral or with the lockup closed (so the engine's
  drag at the wheels is known from SPN 514): R(v) = F_w − (1 + e) m a − m g sin θ,
  compared per speed bin with the fuel fit.

The fit drives the bus model, so this module, like the gap workflow of
docs/architecture.md, imports both ``identification`` and ``simulation``; it reads the
bus only as files (``OUT/bus.toml`` and the maps it names), as any tool's maps would be.

Reference: D. Kitanović et al. (seed 002), "Dynamic programming study of a hybrid electric
powertrain system for a transit bus", §2.3 and Table 1 (f = 0.01643, k = 0.0003147 s/m,
w = 1.515e-5 s²/m² for their Belgrade bus).
"""
from __future__ import annotations

import dataclasses
import json
import math
import re
import time
from pathlib import Path

import numpy as np
import polars as pl

from acquisition.errors import InputError
from identification.driveline import (col, mass as vw_mass, near_change, read_aligned,
                                      stage_document, stop_segments, write_json)
from simulation.roadload import G_M_PER_S2

KMH_PER_MS = 3.6
#: Parameter scale: each fitted value is the coefficient's share of the rolling
#: coefficient at this speed (f, k·v, w·v²), so the three are of one size for the solver.
SCALE_SPEED_M_PER_S = 10.0


# ---------------------------------------------------------------------------- inputs
#: What each grade source of ``grade_sources`` is.
GRADE_SOURCES = {"road_dem": "road.parquet grade from the DEM (busmap road --dem)",
                 "road_gps": "road.parquet grade from the GPS altitude (busmap road, no DEM)",
                 "pitch": "VDS pitch SPN 583 (tan)", "level": "none: a level road assumed"}


def road_elevation_source(road: Path | None) -> str | None:
    """``road_dem`` or ``road_gps`` from the road.json of the road stage beside
    road.parquet (OUT/road/road.json), None without road.parquet."""
    if road is None:
        return None
    meta = Path(road).parent / "road" / "road.json"
    try:
        source = json.loads(meta.read_text(encoding="utf-8"))["identified"]["elevation_source"]
    except (OSError, ValueError, KeyError, TypeError):
        return "road_gps"  # unknown: taken as the noisier kind
    return "road_dem" if source == "dem" else "road_gps"


def grade_along(time_s: np.ndarray, road: pl.DataFrame | None, road_kind: str | None,
                pitch_deg: np.ndarray, order: list[str]) -> tuple[np.ndarray, str]:
    """Road grade (rise/run) at ``time_s`` from the first source of ``order`` the drive has
    (:data:`GRADE_SOURCES`): road.parquet's ``grade`` on its ``time_s`` (``road_kind``
    says whether its elevation came from a DEM or the GPS altitude), tan(VDS pitch), level."""
    bad = sorted(set(order) - set(GRADE_SOURCES))
    if bad:
        raise InputError(f"[identification.roadload] grade_sources: unknown {', '.join(bad)}; "
                         f"known: {', '.join(GRADE_SOURCES)}")
    for name in order:
        if name == road_kind and road is not None:
            rt, rg = col(road, "time_s"), col(road, "grade")
            ok = np.isfinite(rt) & np.isfinite(rg)
            if ok.sum() >= 2:
                return np.interp(time_s, rt[ok], rg[ok]), GRADE_SOURCES[name]
        if name == "pitch":
            ok = np.isfinite(pitch_deg)
            if ok.sum() >= 2:
                pitch = np.interp(time_s, time_s[ok], pitch_deg[ok])
                return np.tan(np.radians(pitch)), GRADE_SOURCES[name]
        if name == "level":
            break
    return np.zeros(len(time_s)), GRADE_SOURCES["level"]


def cumulative_fuel_g(time_s: np.ndarray, fuel_rate_g_per_h: np.ndarray) -> tuple[np.ndarray, int]:
    """Fuel consumed since the first sample, g (trapezoidal integral of the LFE rate,
    SPN 183); not-available samples are bridged linearly in time (their count returned)."""
    ok = np.isfinite(fuel_rate_g_per_h)
    if ok.sum() < 2:
        raise InputError("no fuel rate (LFE SPN 183): the road-load fit needs the fuel")
    rate = np.interp(time_s, time_s[ok], fuel_rate_g_per_h[ok]) / 3600.0
    steps = 0.5 * (rate[1:] + rate[:-1]) * np.diff(time_s)
    return np.concatenate([[0.0], np.cumsum(steps)]), int((~ok).sum())


def road_load_force_n(speed_m_per_s, mass_kg: float, f: float, k_s_per_m: float,
                      w_s2_per_m2: float, cd_a_m2: float, air_density_kg_per_m3: float):
    """R(v) = m g (f + k v + w v²) + ½ ρ Cd A v², N, level road (seed 002 Eq. 1)."""
    v = np.asarray(speed_m_per_s, float)
    return (mass_kg * G_M_PER_S2 * (f + k_s_per_m * v + w_s2_per_m2 * v * v)
            + 0.5 * air_density_kg_per_m3 * cd_a_m2 * v * v)


# ---------------------------------------------------------------------------- force balance
def wheel_force_n(df: pl.DataFrame, bus) -> np.ndarray:
    """Force the engine gives the wheels, N, where the lockup is closed (NaN elsewhere):
    F_w = T_b · i_g · η_g^±1 · η_a^±1 · i_a / r, T_b the brake torque (SPN 513 − 514) ×
    SPN 544, i_g the measured gearbox ratio (ETC1 SPN 161 / 191); the efficiencies divide
    when the wheels drive the engine. In neutral (ETC2 gear 0 or driveline disengaged) 0."""
    torque = col(df, "engine_brake_torque_nm")
    ratio = col(df, "gearbox_ratio")
    gear = col(df, "current_gear")
    locked = col(df, "lockup_engaged") == 1
    ratios = np.asarray(bus.gearbox.ratios)
    eff = np.asarray(bus.gearbox.efficiencies)
    idx = np.clip(np.nan_to_num(gear, nan=1).astype(int) - 1, 0, len(ratios) - 1)
    eta = eff[idx] * bus.gearbox.axle_efficiency
    eta = np.where(torque >= 0, eta, 1.0 / eta)
    force = torque * ratio * eta * bus.gearbox.axle_ratio / bus.wheel_radius_m
    neutral = (gear == 0) | (col(df, "driveline_engaged") == 0)
    return np.where(neutral, 0.0, np.where(locked & (gear >= 1), force, np.nan))


def usable(df: pl.DataFrame, cfg: dict) -> np.ndarray:
    """Samples whose wheel force is known: moving, service brake released, no shift near."""
    v = col(df, "vehicle_speed_m_per_s")
    brake = np.nan_to_num(col(df, "brake_pedal_pct"), nan=0.0)
    switch = np.nan_to_num(col(df, "brake_switch"), nan=0.0)
    t = col(df, "time_s")
    shifting = (near_change(t, col(df, "current_gear"), cfg["shift_guard_s"])
                | near_change(t, col(df, "lockup_engaged"), cfg["shift_guard_s"])
                | (col(df, "shift_in_process") == 1))
    return ((v > cfg["min_speed_m_per_s"]) & (brake <= cfg["max_brake_pedal_pct"])
            & (switch == 0) & ~shifting)


def force_balance(df: pl.DataFrame, bus, grade: np.ndarray, cfg: dict) -> dict | None:
    """Mass and R(v) = A + B v + C v² from F_w = m ((1 + e) a + g sin θ) + R(v) (least
    squares over the usable driving samples), and each segment's mass with R subtracted."""
    e = bus.road.rotating_mass_factor
    fw = wheel_force_n(df, bus)
    v, a, t = (col(df, "vehicle_speed_m_per_s"), col(df, "acceleration_m_per_s2"),
               col(df, "time_s"))
    x = (1.0 + e) * a + G_M_PER_S2 * np.sin(np.arctan(grade))
    ok = usable(df, cfg) & np.isfinite(fw) & np.isfinite(x) & (fw > 0)
    accel = ok & (a >= cfg["min_acceleration_m_per_s2"])
    if accel.sum() < cfg["min_force_samples"]:
        return None
    design = np.column_stack([x[ok], np.ones(ok.sum()), v[ok], v[ok] ** 2])
    coef, *_ = np.linalg.lstsq(design, fw[ok], rcond=None)
    m_all, a0, b0, c0 = (float(c) for c in coef)
    seg = stop_segments(t, np.nan_to_num(v), cfg["stop_speed_m_per_s"], cfg["min_stop_s"])
    y = fw - (a0 + b0 * v + c0 * v * v)
    rows = []
    for s in np.unique(seg[accel]):
        sel = ok & (seg == s)
        if (accel & sel).sum() < cfg["min_segment_samples"]:
            continue
        sxx = float(np.sum(x[sel] ** 2))
        m = float(np.sum(x[sel] * y[sel]) / sxx)
        resid = y[sel] - m * x[sel]
        se = float(np.std(resid, ddof=1) / math.sqrt(sxx))
        rows.append({"segment": int(s), "start_s": float(t[seg == s][0]),
                     "end_s": float(t[seg == s][-1]), "mass_kg": m, "std_error_kg": se,
                     "n": int(sel.sum())})
    if not rows:
        return None
    masses = np.array([r["mass_kg"] for r in rows])
    mad = float(np.median(np.abs(masses - np.median(masses))))
    return {"median": float(np.median(masses)),
            # standard error of a median: 1.253 σ/√n with σ = 1.4826 MAD
            "std_error_kg": 1.253 * 1.4826 * mad / math.sqrt(len(rows)),
            "segments": len(rows), "per_segment": rows, "global_fit_kg": m_all,
            "road_load_n": {"a_n": a0, "b_n_s_per_m": b0, "c_n_s2_per_m2": c0},
            "samples": int(ok.sum()), "acceleration_samples": int(accel.sum()),
            "source": "force balance in accelerations: (SPN 513 − 514) × SPN 544 × ETC1 "
                      "ratio × efficiencies / (CCVS v / ETC1 SPN 191), lockup closed"}


# ---------------------------------------------------------------------------- coasting
def coasting_check(df: pl.DataFrame, bus, mass_kg: float, grade: np.ndarray, cfg: dict,
                   model) -> dict:
    """R(v) = F_w − (1 + e) m a − m g sin θ on samples without fuel, brake or pedal, in
    neutral or locked (engine drag known), per speed bin beside the fuel fit's R(v)."""
    fw = wheel_force_n(df, bus)
    v, a = col(df, "vehicle_speed_m_per_s"), col(df, "acceleration_m_per_s2")
    cut = col(df, "actual_torque_pct") <= cfg["fuel_cut_torque_pct"]
    pedal = np.nan_to_num(col(df, "accelerator_pedal_pct"), nan=0.0) <= cfg["coast_max_pedal_pct"]
    neutral = fw == 0
    ok = (usable(df, cfg) & pedal & (cut | neutral) & np.isfinite(fw) & np.isfinite(a)
          & (v >= cfg["coast_min_speed_m_per_s"]))
    counts = {"samples": int(ok.sum()), "neutral": int((ok & neutral).sum()),
              "fuel_cut_locked": int((ok & ~neutral).sum())}
    if ok.sum() < cfg["coast_min_samples"]:
        return {"status": "not_identified", "counts": counts,
                "why": f"{int(ok.sum())} coasting samples (fuel cut or neutral, no pedal, no "
                       f"brake, at least {cfg['coast_min_speed_m_per_s']:g} m/s); "
                       f"{cfg['coast_min_samples']} needed"}
    e = bus.road.rotating_mass_factor
    r = fw - (1 + e) * mass_kg * a - mass_kg * G_M_PER_S2 * np.sin(np.arctan(grade))
    width = cfg["coast_speed_bin_m_per_s"]
    bins = np.floor(v[ok] / width)
    rows = []
    for b in np.unique(bins):
        sel = bins == b
        if sel.sum() < cfg["coast_min_samples"]:
            continue
        vm = float(np.mean(v[ok][sel]))
        measured = float(np.median(r[ok][sel]))
        fitted = float(model.predict(vm)) if model is not None else float("nan")
        rows.append({"speed_m_per_s": vm, "n": int(sel.sum()), "coasting_n": measured,
                     "fuel_fit_n": fitted, "diff_pct": 100 * (measured / fitted - 1)
                     if fitted else float("nan")})
    if not rows:
        return {"status": "not_identified", "counts": counts,
                "why": f"no speed bin of {width:g} m/s holds {cfg['coast_min_samples']} samples"}
    diffs = np.array([r_["diff_pct"] for r_ in rows])
    worst = float(np.nanmax(np.abs(diffs))) if np.isfinite(diffs).any() else float("nan")
    return {"status": "ok", "counts": counts, "bins": rows, "max_abs_diff_pct": worst,
            "agrees": bool(worst <= cfg["coast_tolerance_pct"]),
            "tolerance_pct": cfg["coast_tolerance_pct"],
            "method": "R = F_w − (1 + e) m a − m g sin θ (fuel cut with the lockup closed: "
                      "engine drag from SPN 514; neutral: F_w = 0), median per speed bin"}


# ---------------------------------------------------------------------------- the fuel fit
def truncated_step(jac: np.ndarray, resid: np.ndarray, max_condition: float
                   ) -> tuple[np.ndarray, int, np.ndarray, list[list[float]]]:
    """The Gauss-Newton step −J⁺ r through the truncated SVD of J: directions whose
    singular value σ_i has (σ_1/σ_i)² above ``max_condition`` (what J^T J's condition would
    be with them) are left out, i.e. held where they are (P. C. Hansen, "Rank-Deficient
    and Discrete Ill-Posed Problems", SIAM 1998, §3.2). Returns (step, rank, singular
    values, the held directions as unit vectors in the scaled parameters)."""
    u, sv, vt = np.linalg.svd(jac, full_matrices=False)
    keep = (sv[0] / np.maximum(sv, 1e-300)) ** 2 <= max_condition
    coef = (u[:, keep].T @ resid) / sv[keep]
    step = -(vt[keep].T @ coef)
    return step, int(keep.sum()), sv, vt[~keep].tolist()


class CumulativeFuelFit:
    """f, k, w of the bus by matching the simulated to the recorded cumulative fuel
    (seed 002 §2.3), with busmap's bus model driven backward on the recorded trace.

    Parameters: ``dt_s`` simulation step; ``sample_s`` spacing of the cumulative fuel
    compared; ``objective``: ``"cumulative"`` (seed 002's squared differences of the
    cumulative fuel) or ``"increments"`` (of its increments over ``window_s``: the
    generalised least squares of the same criterion when the cumulative difference is a
    random walk, which its lag-1 autocorrelation of ~0.96 says it is); ``lower``/``upper`` bounds of (f, k s/m, w s²/m²) (w's lower bound is also
    held where the whole v² term m g w + ½ ρ Cd A would turn negative); ``max_iterations``
    Gauss-Newton steps at most, ``step`` the finite-difference step and ``tolerance`` the
    step that ends the iteration (both in the scaled units f, k·10 m/s, w·(10 m/s)²);
    ``confidence`` of the intervals; ``max_condition``: directions of the parameters the
    drive determines worse than this (condition number) are held at the start values
    (:func:`truncated_step`).

    Learned: ``f_``, ``k_s_per_m_``, ``w_s2_per_m2_``, ``covariance_`` (3×3, in those
    units), ``ci_`` {name: [lo, hi]}, ``correlation_``, ``condition_number_``,
    ``fuel_rms_g_``, ``fuel_final_diff_g_``, ``nfev_``, ``autocorrelation_``,
    ``simulated_``/``recorded_`` (cumulative fuel g at ``times_``), ``initial_`` (the
    same before the fit), ``rank_`` (parameter directions the fit moved), ``held_`` (the
    others), ``singular_values_`` (of the scaled Jacobian).
    """

    names = ("f", "k_s_per_m", "w_s2_per_m2")

    def __init__(self, dt_s: float, sample_s: float, lower, upper, max_iterations: int,
                 step: float, tolerance: float, confidence: float, max_condition: float,
                 objective: str = "increments", window_s: float = 60.0) -> None:
        if objective not in ("increments", "cumulative"):
            raise InputError(f"[identification.roadload] objective must be 'increments' or "
                             f"'cumulative', not {objective!r}")
        self.dt_s, self.sample_s, self.max_condition = dt_s, sample_s, max_condition
        self.objective, self.window_s = objective, window_s
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        self.max_iterations, self.step, self.tolerance = max_iterations, step, tolerance
        self.confidence = confidence

    def _scale(self) -> np.ndarray:
        return np.array([1.0, SCALE_SPEED_M_PER_S, SCALE_SPEED_M_PER_S ** 2])

    def _fuel(self, bus, cycle, theta: np.ndarray) -> np.ndarray:
        from simulation.vehicle import simulate

        f, k, w = theta / self._scale()
        road = dataclasses.replace(bus.road, f=float(f), k_s_per_m=float(k), w_s2_per_m2=float(w))
        sim, _ = simulate(bus.replace(road=road), cycle, mode="backward", dt_s=self.dt_s)
        t = sim["time_s"].to_numpy()
        rate = sim["fuel_rate_g_per_h"].to_numpy() / 3600.0
        cum = np.concatenate([[0.0], np.cumsum(rate[:-1] * np.diff(t))])
        return np.interp(self.times_, t, cum)

    def _jacobian(self, residuals, theta, resid, lo, hi) -> np.ndarray:
        """Forward differences of absolute step ``step`` (scaled units), backward at an
        upper bound."""
        jac = np.empty((len(resid), 3))
        for j in range(3):
            h = self.step if theta[j] + self.step <= hi[j] else -self.step
            probe = theta.copy()
            probe[j] += h
            jac[:, j] = (residuals(probe) - resid) / h
        return jac

    def _bounded_step(self, jac, resid, theta, lo, hi) -> np.ndarray:
        """The truncated Gauss-Newton step with an active set: a parameter the step would
        carry past a bound is put on it, and the others are solved again with it fixed."""
        step, self.rank_, self.singular_values_, self.held_ = truncated_step(
            jac, resid, self.max_condition)
        fixed = np.zeros(len(theta), bool)
        for _ in range(len(theta)):
            over = ~fixed & ((theta + step < lo - 1e-15) | (theta + step > hi + 1e-15))
            if not over.any():
                break
            fixed |= over
            step = np.where(fixed, np.clip(theta + step, lo, hi) - theta, step)
            if fixed.all():
                break
            r_fixed = resid + jac[:, fixed] @ step[fixed]
            sub, *_ = truncated_step(jac[:, ~fixed], r_fixed, self.max_condition)
            step[~fixed] = sub
        return step

    def fit(self, bus, cycle, recorded_time_s: np.ndarray, recorded_cum_g: np.ndarray,
            x0) -> "CumulativeFuelFit":
        """Fit on ``cycle`` (the recorded trace) to the recorded cumulative fuel
        ``recorded_cum_g`` at ``recorded_time_s`` (s from the trace's start), from ``x0``
        = (f, k, w) (the assumption; also where the held directions stay)."""
        self.bus_ = bus
        t_end = min(float(cycle.time_s[-1]), float(recorded_time_s[-1]))
        self.times_ = np.arange(0.0, t_end, self.sample_s)
        self.recorded_ = np.interp(self.times_, recorded_time_s, recorded_cum_g)
        scale = self._scale()
        mg = bus.road.mass_kg * G_M_PER_S2
        aero = 0.5 * bus.ambient.air_density_kg_per_m3 * bus.road.cd * bus.road.frontal_area_m2
        lower = self.lower.copy()
        lower[2] = max(lower[2], -aero / mg)
        lo, hi = lower * scale, self.upper * scale
        start = np.clip(np.asarray(x0, float) * scale, lo, hi)

        every = max(1, int(round(self.window_s / self.sample_s)))
        cumulative = {}

        def residuals(theta):
            diff = self._fuel(bus, cycle, theta) - self.recorded_
            cumulative[theta.tobytes()] = diff
            return diff if self.objective == "cumulative" else np.diff(diff[::every])

        theta, resid = start, residuals(start)
        self.initial_ = cumulative[start.tobytes()] + self.recorded_
        nfev, self.success_, self.message_ = 1, False, "iteration limit reached"
        # Chord method: the Jacobian of the start is kept (the fuel is near-linear in the
        # parameters), so each further step costs one simulation, not four.
        jac = self._jacobian(residuals, theta, resid, lo, hi)
        nfev += 3
        for _ in range(self.max_iterations):
            step = self._bounded_step(jac, resid, theta, lo, hi)
            trial = np.clip(theta + step, lo, hi)
            r_trial = residuals(trial)
            nfev += 1
            if r_trial @ r_trial >= resid @ resid:
                self.success_, self.message_ = True, "no further decrease of the squared residuals"
                break
            moved = np.abs(trial - theta)
            theta, resid = trial, r_trial
            if np.all(moved <= self.tolerance):
                self.success_, self.message_ = True, "step below tolerance"
                break
        self.jac_, self.nfev_ = jac, nfev
        active = (np.isclose(theta, lo, rtol=0, atol=1e-12)
                  | np.isclose(theta, hi, rtol=0, atol=1e-12))
        self.active_bounds_ = [k for k, a in zip(self.names, active) if a]
        self.f_, self.k_s_per_m_, self.w_s2_per_m2_ = (float(v) for v in theta / scale)
        self.simulated_ = cumulative[theta.tobytes()] + self.recorded_
        diff = self.simulated_ - self.recorded_
        self.fuel_rms_g_ = float(np.sqrt(np.mean(diff ** 2)))
        self.fuel_final_diff_g_ = float(diff[-1])
        self._uncertainty(resid, scale)
        return self

    def _uncertainty(self, resid: np.ndarray, scale: np.ndarray) -> None:
        """Covariance s² (JᵀJ)⁺ with the AR(1) factor (1 + ρ₁)/(1 − ρ₁), t intervals,
        correlation and condition number."""
        from scipy import stats

        n, p = len(resid), 3
        rho = float(np.corrcoef(resid[:-1], resid[1:])[0, 1]) if n > 3 else 0.0
        rho = min(max(rho, 0.0), 0.999)
        self.autocorrelation_ = rho
        s2 = float(resid @ resid) / max(n - p, 1) * (1 + rho) / (1 - rho)
        jac = self.jac_ * scale  # d residual / d (f, k, w) in their own units
        cov = s2 * np.linalg.pinv(jac.T @ jac)
        self.covariance_ = cov
        sd = np.sqrt(np.clip(np.diag(cov), 0, None))
        self.t_quantile_ = tq = float(stats.t.ppf(0.5 + self.confidence / 2, max(n - p, 1)))
        values = (self.f_, self.k_s_per_m_, self.w_s2_per_m2_)
        self.std_error_ = dict(zip(self.names, (float(v) for v in sd)))
        self.ci_ = {k: [v - tq * e, v + tq * e] for k, v, e in zip(self.names, values, sd)}
        with np.errstate(invalid="ignore", divide="ignore"):
            self.correlation_ = np.nan_to_num(cov / np.outer(sd, sd))
        sv = self.singular_values_
        self.condition_number_ = float((sv[0] / max(sv[-1], 1e-300)) ** 2)

    def predict(self, speed_m_per_s) -> np.ndarray:
        """R(v) on a level road with the fitted f, k, w and the bus's Cd·A, N."""
        road = self.bus_.road
        return road_load_force_n(speed_m_per_s, road.mass_kg, self.f_, self.k_s_per_m_,
                                 self.w_s2_per_m2_, road.cd * road.frontal_area_m2,
                                 self.bus_.ambient.air_density_kg_per_m3)

    def force_std_n(self, speed_m_per_s) -> np.ndarray:
        """Standard error of R(v), N: gᵀ Σ g with g = m g (1, v, v²)."""
        v = np.atleast_1d(np.asarray(speed_m_per_s, float))
        grad = self.bus_.road.mass_kg * G_M_PER_S2 * np.column_stack([np.ones_like(v), v, v * v])
        return np.sqrt(np.einsum("ij,jk,ik->i", grad, self.covariance_, grad))

    def score(self) -> float:
        """R² of the cumulative fuel (simulated against recorded)."""
        ss = float(np.sum((self.recorded_ - self.recorded_.mean()) ** 2))
        return 1.0 - float(np.sum((self.simulated_ - self.recorded_) ** 2)) / ss


def identifiability(fit: CumulativeFuelFit, max_correlation: float, max_condition: float
                    ) -> list[str]:
    """Plain statements of what the drive cannot tell apart."""
    out = ["w and Cd·A cannot be told apart on any drive: both multiply v² (m g w v² and "
           "½ ρ Cd A v²); Cd·A is held at its assumed value and w carries the difference, so "
           "only their sum m g w + ½ ρ Cd A is identified"]
    corr = fit.correlation_
    for i in range(3):
        for j in range(i + 1, 3):
            if abs(corr[i, j]) > max_correlation:
                out.append(f"{fit.names[i]} and {fit.names[j]} cannot be told apart on this "
                           f"drive (estimate correlation {corr[i, j]:+.3f}, above "
                           f"{max_correlation:g}): the road-load force at the speeds driven "
                           "is identified, not each coefficient")
    if fit.rank_ < 3:
        held = "; ".join("(" + ", ".join(f"{c:+.2f}" for c in d) + ")" for d in fit.held_)
        out.append(f"the drive determines {fit.rank_} of the 3 combinations of f, k·10 m/s and "
                   f"w·(10 m/s)² (condition number {fit.condition_number_:.3g} above "
                   f"{max_condition:g}): along {held} they stay at the assumed values")
    return out


# ---------------------------------------------------------------------------- bus.toml
def update_bus_toml(path: Path, values: dict[str, float], provenance: dict[str, str]) -> None:
    """Set ``[vehicle]`` keys and their ``[provenance]`` entries in a bus file written by
    ``busmap maps`` (line edits: the rest of the file stays as written)."""
    lines = path.read_text(encoding="utf-8").splitlines()
    section, seen = "", set()
    for i, line in enumerate(lines):
        head = re.match(r"^\s*\[([^\]]+)\]\s*$", line)
        if head:
            section = head.group(1).strip()
            continue
        m = re.match(r'^\s*("?)([A-Za-z0-9_.]+)\1\s*=', line)
        if not m:
            continue
        key = m.group(2)
        if section == "vehicle" and key in values:
            lines[i] = f"{key} = {float(values[key])!r}"
            seen.add(key)
        elif section == "provenance" and key.startswith("vehicle.") and key[8:] in provenance:
            lines[i] = f'"{key}" = "{provenance[key[8:]]}"'
    absent = sorted(set(values) - seen)
    if absent:
        raise InputError(f"[vehicle] has no {', '.join(absent)}: not a bus file of busmap maps",
                         path=path)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


# ---------------------------------------------------------------------------- plots
def plot_fuel(fit: CumulativeFuelFit, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(2, 1, figsize=(8, 6), sharex=True,
                                 gridspec_kw={"height_ratios": [3, 1]})
    minutes = fit.times_ / 60
    ax.plot(minutes, fit.recorded_ / 1000, label="recorded (LFE SPN 183)", color="k")
    ax.plot(minutes, fit.initial_ / 1000, label="simulated, assumed road load", ls="--")
    ax.plot(minutes, fit.simulated_ / 1000, label="simulated, fitted road load")
    ax.set_ylabel("cumulative fuel, kg")
    ax.legend()
    bx.plot(minutes, fit.initial_ - fit.recorded_, ls="--")
    bx.plot(minutes, fit.simulated_ - fit.recorded_)
    bx.axhline(0, color="k", lw=0.5)
    bx.set_ylabel("sim − rec, g")
    bx.set_xlabel("time, min")
    fig.suptitle("Cumulative fuel matching (seed 002 §2.3)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_force(fit: CumulativeFuelFit, balance: dict | None, coast: dict, assumed_force,
               speeds_max: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    v = np.linspace(0, max(speeds_max, 1.0), 100)
    r = fit.predict(v)
    s = fit.force_std_n(v) * fit.t_quantile_
    fig, ax = plt.subplots(figsize=(8, 5))
    ax.plot(v * KMH_PER_MS, r, label="fuel fit")
    ax.fill_between(v * KMH_PER_MS, r - s, r + s, alpha=0.25, label="confidence band")
    ax.plot(v * KMH_PER_MS, assumed_force(v), ls="--", label="assumed (pipeline.toml)")
    if balance:
        rl = balance["road_load_n"]
        ax.plot(v * KMH_PER_MS, rl["a_n"] + rl["b_n_s_per_m"] * v + rl["c_n_s2_per_m2"] * v * v,
                ls=":", label="force balance (engine torque)")
    for row in coast.get("bins", []):
        ax.plot(row["speed_m_per_s"] * KMH_PER_MS, row["coasting_n"], "o", color="C3")
    if coast.get("bins"):
        ax.plot([], [], "o", color="C3", label="coasting check")
    ax.set_xlabel("speed, km/h")
    ax.set_ylabel("road-load force (level road), N")
    ax.set_ylim(bottom=0)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_mass(mass: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = mass["per_segment"]
    fig, ax = plt.subplots(figsize=(8, 4))
    x = [r["segment"] for r in rows]
    y = [r["mass_kg"] / 1000 for r in rows]
    err = [r.get("std_error_kg", r.get("iqr_kg", 0.0)) / 1000 for r in rows]
    ax.errorbar(x, y, yerr=err, fmt="o", ms=3)
    ax.axhline(mass["median"] / 1000, color="k", lw=1, label=f"median {mass['median']:.0f} kg")
    ax.set_xlabel("stop-to-stop segment")
    ax.set_ylabel("mass, t")
    ax.set_title(f"Mass per segment ({mass['source'].split(':')[0]})")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ---------------------------------------------------------------------------- the stage
def recorded_cycle(df: pl.DataFrame, grade: np.ndarray, stop_speed: float):
    """The recorded trace as a :class:`simulation.cycles.Cycle` from time 0, with the
    auxiliary power the engine reports (SPN 2978 × SPN 544 × ω) as ``parasitic_power_w``."""
    from simulation.cycles import Cycle

    t = col(df, "time_s")
    v = np.nan_to_num(col(df, "vehicle_speed_m_per_s"), nan=0.0)
    v = np.where(v < stop_speed, 0.0, v)
    omega = col(df, "engine_speed_rpm") * 2 * np.pi / 60
    parasitic = col(df, "engine_parasitic_torque_nm") * omega
    channels = {"parasitic_power_w": parasitic} if np.isfinite(parasitic).any() else {}
    return Cycle(t - t[0], v, grade, v < stop_speed, "recording", channels=channels)


def _rel(path: Path, out: Path) -> str:
    return path.relative_to(out).as_posix()


def longest_drive(df: pl.DataFrame, max_gap_s: float, max_duration_s: float
                  ) -> tuple[pl.DataFrame, dict]:
    """The longest stretch of rows without a time gap above ``max_gap_s``, cut to its first
    ``max_duration_s`` (a merged fleet group holds days of drives: the bus model is driven
    on one continuous trace). Returns it and what was used of how much."""
    t = col(df, "time_s")
    breaks = np.flatnonzero(np.diff(t) > max_gap_s) + 1
    starts = np.concatenate([[0], breaks])
    ends = np.concatenate([breaks, [len(t)]])
    k = int(np.argmax(ends - starts))
    lo, hi = int(starts[k]), int(ends[k])
    hi = lo + int(np.searchsorted(t[lo:hi], t[lo] + max_duration_s, side="right"))
    return df.slice(lo, hi - lo), {"drives": len(starts), "rows_used": hi - lo,
                                   "rows": df.height, "start_s": float(t[lo]),
                                   "end_s": float(t[hi - 1])}


def _mass(df: pl.DataFrame, bus, grade: np.ndarray, cfg: dict, ident: dict, nid: list
          ) -> tuple[float, dict | None, dict | None, bool]:
    """(mass kg, its document, the force balance, estimated?): VW per segment, else the
    force balance, else bus.toml's mass (said so)."""
    vw = vw_mass(df, cfg)
    balance = force_balance(df, bus, grade, cfg)
    if balance is not None:
        ident["force_balance"] = {k: balance[k] for k in (
            "median", "std_error_kg", "segments", "global_fit_kg", "road_load_n", "samples",
            "acceleration_samples")}
    if vw is not None:
        mass, estimated = vw, False
    elif balance is not None:
        mass, estimated = balance, True
        nid.append({"what": "mass from VW", "why": "no VW axle weights (PGN 65258): mass "
                                                   "estimated from the force balance"})
    else:
        nid.append({"what": "mass", "why": "no VW axle weights (PGN 65258) and too few "
                                           "accelerations with the lockup closed for the force "
                                           "balance; bus.toml's mass kept"})
        ident["mass_kg"] = None
        return bus.road.mass_kg, None, balance, False
    ident["mass_kg"] = {"value": mass["median"], "source": mass["source"],
                        "segments": mass["segments"], "std_error_kg": mass.get("std_error_kg"),
                        "per_segment": mass["per_segment"]}
    return mass["median"], mass, balance, estimated


def _why_no_fit(df: pl.DataFrame) -> str | None:
    for column, what in (("vehicle_speed_m_per_s", "no CCVS frames (PGN 65265): no speed trace"),
                         ("fuel_rate_g_per_h", "no LFE frames (PGN 65266): no recorded fuel")):
        if int(np.isfinite(col(df, column)).sum()) < 2:
            return what
    return None


def _fuel_fit(df: pl.DataFrame, bus, grade: np.ndarray, cfg: dict, assumed: dict,
              counts: dict) -> tuple[CumulativeFuelFit, dict]:
    """The cumulative-fuel fit and its part of ``identified``."""
    t = col(df, "time_s")
    cum, filled = cumulative_fuel_g(t, col(df, "fuel_rate_g_per_h"))
    counts["fuel_samples_bridged"] = filled
    cycle = recorded_cycle(df, grade, cfg["stop_speed_m_per_s"])
    fit = CumulativeFuelFit(cfg["simulation_dt_s"], cfg["fuel_sample_s"],
                            [cfg["f_min"], cfg["k_min_s_per_m"], cfg["w_min_s2_per_m2"]],
                            [cfg["f_max"], cfg["k_max_s_per_m"], cfg["w_max_s2_per_m2"]],
                            int(cfg["max_iterations"]), cfg["jacobian_step"],
                            cfg["step_tolerance"], cfg["confidence"], cfg["max_condition"],
                            cfg["objective"], cfg["fuel_window_s"])
    x0 = [float(assumed["rolling_resistance_f"]), float(assumed["k_s_per_m"]),
          float(assumed["w_s2_per_m2"])]
    fit.fit(bus, cycle, t - t[0], cum, x0)
    counts["simulations"] = fit.nfev_
    rho = bus.ambient.air_density_kg_per_m3
    cda = bus.road.cd * bus.road.frontal_area_m2
    speeds = np.asarray(cfg["report_speeds_km_per_h"], float) / KMH_PER_MS
    force, fsd = fit.predict(speeds), fit.force_std_n(speeds)
    part = {"fuel_fit": {
        "f": fit.f_, "k_s_per_m": fit.k_s_per_m_, "w_s2_per_m2": fit.w_s2_per_m2_,
        "ci": fit.ci_, "confidence": cfg["confidence"], "std_error": fit.std_error_,
        "correlation": fit.correlation_.tolist(), "condition_number": fit.condition_number_,
        "residual_autocorrelation": fit.autocorrelation_, "active_bounds": fit.active_bounds_,
        "fuel_rms_g": fit.fuel_rms_g_, "fuel_final_diff_g": fit.fuel_final_diff_g_,
        "fuel_final_diff_initial_g": float(fit.initial_[-1] - fit.recorded_[-1]),
        "recorded_fuel_g": float(fit.recorded_[-1]), "r2": fit.score(),
        "simulations": fit.nfev_, "converged": fit.success_, "message": fit.message_,
        "assumed_start": dict(zip(fit.names, x0)),
        "cd_a_m2_held": cda, "air_density_kg_per_m3": rho,
        "quadratic_n_s2_per_m2": bus.road.mass_kg * G_M_PER_S2 * fit.w_s2_per_m2_ + 0.5 * rho * cda,
        "objective": cfg["objective"], "rank": fit.rank_,
        "singular_values": fit.singular_values_.tolist(), "held_directions": fit.held_,
        "caveat": "fuel the model does not explain (auxiliaries the engine controller does "
                  "not report in SPN 2978/514, driveline efficiencies other than assumed) is "
                  "put into the road load",
        "method": "seed 002 §2.3: least squares of simulated − recorded cumulative fuel "
                  f"({cfg['objective']}; busmap bus model, backward, OUT/bus.toml)"},
        "road_load_force_n": [
            {"speed_km_per_h": float(kmh), "force_n": float(f),
             "ci_n": [float(f - fit.t_quantile_ * d), float(f + fit.t_quantile_ * d)]}
            for kmh, f, d in zip(cfg["report_speeds_km_per_h"], force, fsd)],
        "cannot_tell_apart": identifiability(fit, cfg["max_correlation"], cfg["max_condition"])}
    return fit, part


def rejection(fit: CumulativeFuelFit, max_final_diff_pct: float) -> str | None:
    """Why the fit is not physical enough to put into bus.toml, or None: f on its lower
    bound (the model burns more than the bus even with no rolling resistance: a grade too
    noisy — GPS altitude —, unreported loads the other way, a wrong map), or a cumulative
    fuel still off by more than ``max_final_diff_pct`` at the end."""
    if "f" in fit.active_bounds_ and fit.f_ <= fit.lower[0] + 1e-12:
        return (f"f went to its lower bound {fit.lower[0]:g}: the bus model burns more than "
                f"the recording even without rolling resistance (end difference "
                f"{fit.fuel_final_diff_g_:+.0f} g); check the grade (road.json elevation "
                f"source) and the fuel map")
    share = 100 * abs(fit.fuel_final_diff_g_) / max(float(fit.recorded_[-1]), 1e-9)
    if share > max_final_diff_pct:
        return (f"the fitted model still misses the recorded fuel by {share:.1f} % at the end "
                f"(more than {max_final_diff_pct:g} %)")
    return None


def _write_bus(bus_toml: Path, fit: CumulativeFuelFit | None, mass_kg: float,
               estimated: bool, confidence: float) -> list[str]:
    """Set the identified values (the fit's when given, the mass when estimated) in
    bus.toml with their provenance; the keys set."""
    values: dict[str, float] = {}
    prov: dict[str, str] = {}
    if fit is not None:
        cite = (f"identified: roadload.json fuel_fit (cumulative fuel, seed 002 §2.3; "
                f"{confidence:.0%} CI")
        values = {"f": fit.f_, "k_s_per_m": fit.k_s_per_m_, "w_s2_per_m2": fit.w_s2_per_m2_}
        prov = {k: f"{cite} {fit.ci_[k][0]:.4g} … {fit.ci_[k][1]:.4g})" for k in values}
        prov["cd"] = ("assumed: pipeline.toml [identification.assumed] cd (w and Cd·A cannot "
                      "be told apart: the v² term the data tell is in w_s2_per_m2)")
        prov["frontal_area_m2"] = ("assumed: pipeline.toml [identification.assumed] "
                                   "frontal_area_m2 (held with cd; see w_s2_per_m2)")
    if estimated:
        values["mass_kg"] = mass_kg
        prov["mass_kg"] = ("identified: roadload.json mass_kg (force balance in accelerations, "
                           "(SPN 513 − 514) × SPN 544, ETC1 ratio, CCVS)")
    if values:
        update_bus_toml(bus_toml, values, prov)
    return sorted(values)


def _write_assumed(bus_toml: Path, assumed: dict, why: str) -> None:
    """Put the assumed f, k, w back (a rerun must not leave an earlier fit standing)."""
    keys = {"f": "rolling_resistance_f", "k_s_per_m": "k_s_per_m", "w_s2_per_m2": "w_s2_per_m2"}
    update_bus_toml(bus_toml, {k: float(assumed[a]) for k, a in keys.items()},
                    {k: f"assumed: pipeline.toml [identification.assumed] {a} (the road-load "
                        f"fit was not taken: {why})" for k, a in keys.items()})


def _plots(output: Path, fit, balance, coast, mass, mass_kg, cfg, assumed, bus, df, counts
           ) -> list[dict]:
    plots = []
    speeds = np.asarray(cfg["report_speeds_km_per_h"], float) / KMH_PER_MS
    rho = bus.ambient.air_density_kg_per_m3
    cda = bus.road.cd * bus.road.frontal_area_m2
    x0 = (float(assumed["rolling_resistance_f"]), float(assumed["k_s_per_m"]),
          float(assumed["w_s2_per_m2"]))
    v_top = float(np.nanpercentile(col(df, "vehicle_speed_m_per_s"), 99.5))

    def assumed_force(v):
        return road_load_force_n(v, mass_kg, *x0, cda, rho)

    todo = [("mass.png", "Mass per stop-to-stop segment",
             (lambda p: plot_mass(mass, p)) if mass is not None else None)]
    if fit is not None:
        todo = [("fuel.png", "Cumulative fuel: recorded and simulated",
                 lambda p: plot_fuel(fit, p)),
                ("force.png", "Road-load force against speed",
                 lambda p: plot_force(fit, balance, coast, assumed_force,
                                      max(v_top, speeds.max()), p))] + todo
    for name, title, draw in todo:
        if draw is None:
            continue
        try:
            draw(output / name)
            plots.append({"file": f"{output.name}/{name}", "title": title})
        except (ValueError, RuntimeError) as err:
            counts.setdefault("plot_errors", []).append(f"{name}: {err}")
    return plots


def run_stage(out: str | Path, cfg: dict, assumed: dict, aligned: Path | None = None,
              road: Path | None = None, bus_toml: Path | None = None,
              output: Path | None = None) -> dict:
    """Read OUT's aligned.parquet, road.parquet (when there), bus.toml and maps; fit; write
    OUT/roadload/roadload.json and plots; set bus.toml's [vehicle] road load (and mass
    when estimated) as identified. Returns the stage document. Without bus.toml, speed or
    fuel the JSON says what could not be identified and why."""
    from identification.road import read_road
    from simulation.bus import load_bus

    started = time.monotonic()
    out = Path(out)
    aligned = aligned or out / "aligned.parquet"
    bus_toml = bus_toml or out / "bus.toml"
    output = output or out / "roadload"
    if road is None and (out / "road.parquet").is_file():
        road = out / "road.parquet"
    df, _ = read_aligned(aligned)
    df, used = longest_drive(df, cfg["max_gap_s"], cfg["max_fit_s"])
    road_df = read_road(road) if road is not None else None
    output.mkdir(parents=True, exist_ok=True)
    inputs = [p for p in (aligned, road, bus_toml) if p is not None and p.is_file()]
    inputs = [_rel(p.resolve(), out.resolve()) if p.resolve().is_relative_to(out.resolve())
              else p.name for p in inputs]
    ident: dict = {}
    nid: list[dict] = []
    counts: dict = {"rows": used["rows"], "drive": used}
    essential = ["mass_kg", "fuel_fit"]
    if not bus_toml.is_file():
        nid.append({"what": "mass, f, k, w", "why": f"no {bus_toml.name}: the maps stage wrote "
                                                    "no bus file (no fuel map or full-load curve)"})
        doc = stage_document("roadload", inputs, cfg, ident, nid, counts, [], started, essential)
        write_json(doc, output / "roadload.json")
        return doc
    bus = load_bus(bus_toml)
    grade, ident["grade_source"] = grade_along(col(df, "time_s"), road_df,
                                               road_elevation_source(road), col(df, "pitch_deg"),
                                               list(cfg["grade_sources"]))
    if road_df is None:
        nid.append({"what": "grade from road.parquet",
                    "why": f"no road.parquet; grade: {ident['grade_source']}"})
    mass_kg, mass, balance, estimated = _mass(df, bus, grade, cfg, ident, nid)
    bus = bus.with_mass(mass_kg)
    fit = None
    why = _why_no_fit(df)
    if why is None:
        fit, part = _fuel_fit(df, bus, grade, cfg, assumed, counts)
        ident.update(part)
        rejected = rejection(fit, cfg["max_final_fuel_diff_pct"])
        ident["fuel_fit"]["rejected"] = rejected
        ident["bus_toml_updated"] = _write_bus(bus_toml, None if rejected else fit, mass_kg,
                                               estimated, cfg["confidence"])
        if rejected:
            _write_assumed(bus_toml, assumed, rejected)
            nid.append({"what": "f, k, w into bus.toml", "why": rejected + "; bus.toml keeps "
                                                                 "the assumed road load"})
    else:
        ident["fuel_fit"] = None
        nid.append({"what": "f, k, w (cumulative fuel)", "why": why})
        ident["bus_toml_updated"] = _write_bus(bus_toml, None, mass_kg, estimated,
                                               cfg["confidence"])
    coast = coasting_check(df, bus, mass_kg, grade, cfg, fit)
    ident["coasting_check"] = coast
    counts["coasting"] = coast["counts"]
    if coast["status"] != "ok":
        nid.append({"what": "coasting check", "why": coast["why"]})
    plots = _plots(output, fit, balance, coast, mass, mass_kg, cfg, assumed, bus, df, counts)
    doc = stage_document("roadload", inputs, cfg, ident, nid, counts, plots, started, essential)
    write_json(doc, output / "roadload.json")
    return doc
