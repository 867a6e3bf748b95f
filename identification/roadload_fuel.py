"""The road load by matching cumulative fuel (seed 002 §2.3): busmap's bus model driven
backward on the recorded trace, f, k, w fitted so that its cumulative fuel meets the
recorded one; and the cumulative-fuel check of any road load.

As the estimator (``[identification.roadload] estimator = "cumulative_fuel"``) it puts
every joule the model does not explain into the road load — an auxiliary the engine
controller does not report (SPN 514/2978), a driveline efficiency other than assumed —
which is why the stage's default is the force balance of
:mod:`identification.roadload_structure`; there the simulated cumulative fuel with the
identified values is the validation figure (:func:`fuel_check`).

The fit: the cumulative difference simulated − recorded is nearly a random walk (model
errors add up), so by default (``objective = "increments"``) the squares of its
increments over ``fuel_window_s`` are minimised — generalised least squares of the
paper's criterion, which weighs every part of the drive alike instead of the late ones
most; ``"cumulative"`` takes the paper's sum literally. Each residual costs a simulation
of the whole drive and the fuel is close to linear in (f, k, w) (the map's Willans line),
so it is solved by Gauss-Newton steps on a forward-difference Jacobian taken once at the
start (chord method: 4 simulations, then one a step), with an active set for the bounds,
through the truncated SVD of the Jacobian (:func:`truncated_step`): directions the drive
determines worse than ``max_condition`` stay at the assumed values. Covariance
s² (JᵀJ)⁻¹ inflated by the AR(1) factor (1 + ρ₁)/(1 − ρ₁) of the residuals (Box, Jenkins &
Reinsel, "Time Series Analysis", §2.1), t-quantile intervals.

Reference: D. Kitanović et al. (seed 002), "Dynamic programming study of a hybrid electric
powertrain system for a transit bus", §2.3 and Table 1.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import polars as pl

from acquisition.errors import InputError
from identification.driveline import col
from identification.roadload_structure import (G_M_PER_S2, KMH_PER_MS, SCALE_SPEED_M_PER_S,
                                               road_load_force_n)


def cumulative_fuel_g(time_s: np.ndarray, fuel_rate_g_per_h: np.ndarray) -> tuple[np.ndarray, int]:
    """Fuel consumed since the first sample, g (trapezoidal integral of the LFE rate,
    SPN 183); not-available samples are bridged linearly in time (their count returned)."""
    ok = np.isfinite(fuel_rate_g_per_h)
    if ok.sum() < 2:
        raise InputError("no fuel rate (LFE SPN 183): the road-load fit needs the fuel")
    rate = np.interp(time_s, time_s[ok], fuel_rate_g_per_h[ok]) / 3600.0
    steps = 0.5 * (rate[1:] + rate[:-1]) * np.diff(time_s)
    return np.concatenate([[0.0], np.cumsum(steps)]), int((~ok).sum())


def recorded_cycle(df, grade: np.ndarray, stop_speed: float, extra_channels: dict | None = None):
    """The recorded trace as a :class:`simulation.cycles.Cycle` from time 0, with the
    auxiliary power the engine reports that the map axis does not hold (SPN 2978 × SPN 544 ×
    ω; without SPN 2978 the known auxiliaries' deviation from their mean, align's
    ``engine_known_auxiliary_torque_nm``) as ``parasitic_power_w``
    (and ``extra_channels``, arrays per sample)."""
    from identification.align import known_auxiliary_column
    from simulation.cycles import Cycle

    t = col(df, "time_s")
    v = np.nan_to_num(col(df, "vehicle_speed_m_per_s"), nan=0.0)
    v = np.where(v < stop_speed, 0.0, v)
    omega = col(df, "engine_speed_rpm") * 2 * np.pi / 60
    parasitic = col(df, known_auxiliary_column(df.columns)) * omega
    channels = {"parasitic_power_w": parasitic} if np.isfinite(parasitic).any() else {}
    channels.update(extra_channels or {})
    return Cycle(t - t[0], v, grade, v < stop_speed, "recording", channels=channels)


def simulated_cumulative_fuel_g(bus, cycle, times_s: np.ndarray, dt_s: float) -> np.ndarray:
    """busmap's bus model backward on ``cycle``: its cumulative fuel, g, at ``times_s``."""
    from simulation.vehicle import simulate

    sim, _ = simulate(bus, cycle, mode="backward", dt_s=dt_s)
    t = sim["time_s"].to_numpy()
    rate = sim["fuel_rate_g_per_h"].to_numpy() / 3600.0
    cum = np.concatenate([[0.0], np.cumsum(rate[:-1] * np.diff(t))])
    return np.interp(times_s, t, cum)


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
        f, k, w = theta / self._scale()
        road = dataclasses.replace(bus.road, f=float(f), k_s_per_m=float(k), w_s2_per_m2=float(w))
        return simulated_cumulative_fuel_g(bus.replace(road=road), cycle, self.times_, self.dt_s)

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


def fuel_fit_part(df: pl.DataFrame, bus, grade: np.ndarray, cfg: dict, assumed: dict,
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


def plot_fuel(fit: CumulativeFuelFit, path: Path) -> None:
    """The cumulative-fuel fit: recorded, simulated with the assumed and the fitted road load."""
    curves = {"times_s": fit.times_, "recorded": fit.recorded_, "assumed": fit.initial_,
              "fitted": fit.simulated_}
    plot_fuel_check(curves, {"assumed": "simulated, assumed road load",
                             "fitted": "simulated, fitted road load"}, path,
                    "Cumulative fuel matching (seed 002 §2.3)")


# ---------------------------------------------------------------------------- the check
def fuel_check(df: pl.DataFrame, buses: dict, grade: np.ndarray, cfg: dict,
               extra_channels: dict | None = None) -> dict:
    """The cumulative fuel of busmap's bus model (backward on the recorded trace with
    ``grade``) against the recorded one (LFE SPN 183), for each bus of ``buses`` (name →
    :class:`~simulation.bus.BusParameters`), every ``fuel_sample_s``: the difference at the
    end (g and % of the recorded fuel) and its RMS along the drive; the curves for the plot
    (seed 002 §2.3's criterion, here as a check of values identified otherwise)."""
    t = col(df, "time_s")
    cum, bridged = cumulative_fuel_g(t, col(df, "fuel_rate_g_per_h"))
    times = np.arange(0.0, float(t[-1] - t[0]), cfg["fuel_sample_s"])
    recorded = np.interp(times, t - t[0], cum)
    cycle = recorded_cycle(df, grade, cfg["stop_speed_m_per_s"], extra_channels)
    curves, rows = {}, {}
    for name, bus in buses.items():
        sim = simulated_cumulative_fuel_g(bus, cycle, times, cfg["simulation_dt_s"])
        diff = sim - recorded
        curves[name] = sim
        rows[name] = {"final_diff_g": float(diff[-1]),
                      "final_diff_pct": float(100 * diff[-1] / max(recorded[-1], 1e-9)),
                      "rms_g": float(np.sqrt(np.mean(diff ** 2)))}
    return {"recorded_fuel_g": float(recorded[-1]), "fuel_samples_bridged": bridged,
            "simulated": rows, "_curves": {"times_s": times, "recorded": recorded, **curves}}


def plot_fuel_check(curves: dict, labels: dict, path: Path,
                    title: str = "Cumulative fuel: the bus model with the road load identified "
                                 "(check)") -> None:
    """Cumulative fuel recorded and simulated (each bus of ``labels``), and the differences."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(2, 1, figsize=(8, 6), sharex=True,
                                 gridspec_kw={"height_ratios": [3, 1]})
    minutes = curves["times_s"] / 60
    ax.plot(minutes, curves["recorded"] / 1000, label="recorded (LFE SPN 183)", color="k")
    for name, label in labels.items():
        ax.plot(minutes, curves[name] / 1000, label=label, ls="--" if name == "assumed" else "-")
        bx.plot(minutes, curves[name] - curves["recorded"], ls="--" if name == "assumed" else "-")
    ax.set_ylabel("cumulative fuel, kg")
    ax.legend()
    bx.axhline(0, color="k", lw=0.5)
    bx.set_ylabel("sim − rec, g")
    bx.set_xlabel("time, min")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
