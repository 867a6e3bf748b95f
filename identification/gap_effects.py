"""The gap workflow's catalogue of candidate effects, and how each is fitted to the residual.

Every candidate is a form of :mod:`simulation.effects` whose power is linear in some of its
parameters (the amplitudes) and not in others (switch points, clutch period and phase,
reservoir constants: a grid of *variants*). Linearised around the simulated drive, an
effect that adds crankshaft power P(t) changes the fuel by ≈ ∂F/∂T(n, T) · P/ω (the
identified map's slope at the simulated operating points), seen through the fuel signal's
lag and averaged over the windows. So for each variant the residual is a linear model
r ≈ X θ, fitted by bounded least squares on Gram blocks (one per time block), which makes a
time-blocked cross-validation — with the variant re-chosen in every fold — cheap.

Evidence per candidate: the held-out SSE improvement (%, and t over the folds), ΔBIC
(Schwarz 1978; the grid's parameters counted), the parameters with a 95 % jackknife interval
over the folds, and a plausibility check of the fitted values against physical bounds of
pipeline.toml ``[gap.catalogue]``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from simulation.effects import Effect, G_M_PER_S2

#: Catalogue effects not fitted here yet (named in the report so that nobody assumes they were tried).
NOT_IN_CATALOGUE_YET = ("ambient correction of engine torque (no part-load fuel change in a "
                        "backward run)", "converter slip")


@dataclass
class Variant:
    """One choice of a candidate's non-linear parameters: the form's parameters with the
    linear ones at 1 (``linear``: their names), its fuel features X (windows × p) and the
    search bounds of the linear parameters."""

    parameters: dict
    linear: tuple[str, ...]
    X: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


@dataclass
class Candidate:
    effect: str
    form: str
    variants: list[Variant]
    grid_parameters: int
    plausible: object           # f(parameters) -> (bool, why)
    describe: str
    folds: np.ndarray | None = None   # fold of each window (None: the contiguous blocks)
    extra: dict = field(default_factory=dict)


# ---- features -------------------------------------------------------------------------------
class Linearisation:
    """Fuel features of a crankshaft power on the drive: ∂F/∂T · P/ω through the sensor."""

    def __init__(self, drive, windows, state, cfg) -> None:
        from identification.gap import on_grid

        self.drive, self.windows, self.cfg = drive, windows, cfg
        self.n = on_grid(state.sim, drive, "engine_speed_rpm")
        slope = np.interp(drive.time_s, state.sim["time_s"].to_numpy(), state.slope)
        omega = self.n * 2.0 * np.pi / 60.0
        self.gain = np.where(omega > 10.0, slope / np.maximum(omega, 1e-9), 0.0)
        self.channels = dict(drive.cycle.channels)
        self.channels["vehicle_speed_m_per_s"] = drive.cycle.speed_m_per_s

    def features(self, power_w: np.ndarray) -> np.ndarray:
        from identification.gap import sensor_view

        return self.windows.mean(sensor_view(self.gain * power_w, self.drive, self.cfg["dt_s"]))

    def variant(self, form: str, parameters: dict, linear: tuple[str, ...], lo, hi,
                channels: dict | None = None) -> Variant:
        cols = []
        for name in linear:
            params = {**parameters, **{k: (1.0 if k == name else 0.0) for k in linear}}
            power = Effect("candidate", form, params).power_w(self.n, channels or self.channels)
            cols.append(self.features(power))
        return Variant(parameters, linear, np.column_stack(cols), np.asarray(lo, float),
                       np.asarray(hi, float))


# ---- fitting --------------------------------------------------------------------------------
def _solve(G: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """argmin θᵀGθ − 2cᵀθ within [lo, hi] (bounded least squares on the normal equations)."""
    p = c.size
    ridge = 1e-9 * (np.trace(G) / max(p, 1) + 1e-30)
    if p == 1:
        return np.clip(c / (G[0, 0] + ridge), lo, hi)
    from scipy.optimize import lsq_linear

    L = np.linalg.cholesky(G + ridge * np.eye(p))
    b = np.linalg.solve(L, c)
    return lsq_linear(L.T, b, bounds=(lo, hi), method="bvls").x


def _sse(rr: float, G: np.ndarray, c: np.ndarray, theta: np.ndarray) -> float:
    return float(rr - 2.0 * theta @ c + theta @ G @ theta)


def block_stats(X: np.ndarray, r: np.ndarray, folds: np.ndarray, k: int):
    G = np.stack([X[folds == f].T @ X[folds == f] for f in range(k)])
    c = np.stack([X[folds == f].T @ r[folds == f] for f in range(k)])
    rr = np.array([float(r[folds == f] @ r[folds == f]) for f in range(k)])
    return G, c, rr


def contiguous_folds(count: int, k: int) -> np.ndarray:
    return np.minimum((np.arange(count) * k) // max(count, 1), k - 1)


def diebold_mariano(r: np.ndarray, pred: np.ndarray, lags: int = 10) -> float:
    """t of the held-out loss difference d = r² − (r − r̂)² (Diebold & Mariano 1995), its
    variance by Newey–West with ``lags`` windows (the residual is autocorrelated)."""
    d = r * r - (r - pred) ** 2
    n = d.size
    x = d - d.mean()
    var = float(x @ x) / n
    for j in range(1, min(lags, n - 1) + 1):
        var += 2.0 * (1.0 - j / (lags + 1)) * float(x[j:] @ x[:-j]) / n
    if var <= 0:
        return float("inf") if d.mean() > 0 else 0.0
    return float(d.mean() / math.sqrt(var / n))


def fit_candidate(cand: Candidate, r: np.ndarray, k: int) -> dict:
    """In-sample fit (best variant), time-blocked CV with the variant re-chosen per fold,
    BIC and jackknife intervals."""
    folds = cand.folds if cand.folds is not None else contiguous_folds(r.size, k)
    stats = [block_stats(v.X, r, folds, k) for v in cand.variants]
    rr_fold = stats[0][2]
    best, best_sse, best_theta = None, np.inf, None
    for v, (G, c, rr) in zip(cand.variants, stats):
        Gs, cs = G.sum(0), c.sum(0)
        theta = _solve(Gs, cs, v.lo, v.hi)
        sse = _sse(rr.sum(), Gs, cs, theta)
        if sse < best_sse:
            best, best_sse, best_theta = v, sse, theta
    held_new = np.zeros(k)
    pred = np.zeros(r.size)
    thetas = []
    for f in range(k):
        train = np.arange(k) != f
        choice, choice_sse, choice_theta, ci = None, np.inf, None, None
        for i, (v, (G, c, rr)) in enumerate(zip(cand.variants, stats)):
            Gt, ct = G[train].sum(0), c[train].sum(0)
            theta = _solve(Gt, ct, v.lo, v.hi)
            sse = _sse(rr[train].sum(), Gt, ct, theta)
            if sse < choice_sse:
                choice, choice_sse, choice_theta, ci = v, sse, theta, i
        G, c, rr = stats[ci]
        held_new[f] = _sse(rr[f], G[f], c[f], choice_theta)
        pred[folds == f] = choice.X[folds == f] @ choice_theta
        if choice is best:
            thetas.append(choice_theta)
    gain = rr_fold - held_new
    n = r.size
    p = best.X.shape[1] + cand.grid_parameters
    sse0 = float(rr_fold.sum())
    improvement = 100.0 * float(gain.sum()) / sse0 if sse0 > 0 else 0.0
    t_stat = diebold_mariano(r, pred)
    delta_bic = n * math.log(max(best_sse, 1e-12) / sse0) + p * math.log(n)
    if len(thetas) >= 2:
        th = np.array(thetas)
        half = 1.96 * np.sqrt((len(th) - 1) / len(th) * ((th - th.mean(0)) ** 2).sum(0))
    else:
        half = np.full(best_theta.size, float("nan"))
    if getattr(best, "vector", False):  # one parameter that is a list (per segment)
        params = {**best.parameters, best.linear[0]: [float(x) for x in best_theta]}
        ci = {best.linear[0]: [float(h) for h in half]}
    else:
        params = {**best.parameters, **{name: float(x) for name, x in zip(best.linear, best_theta)}}
        ci = {name: float(h) for name, h in zip(best.linear, half)}
    return {"variant": best, "theta": best_theta, "parameters": params,
            "ci95_half_width": ci,
            "sse_before": sse0, "sse_after": best_sse,
            "in_sample_improvement_pct": 100.0 * (1 - best_sse / sse0) if sse0 > 0 else 0.0,
            "cv_improvement_pct": improvement, "cv_t": t_stat, "cv_fold_gain": gain.tolist(),
            "delta_bic": float(delta_bic), "fit": best.X @ best_theta}


def rank_candidates(drive, windows, state, cfg) -> list[dict]:
    """Every candidate the drive allows, fitted and ranked (best held-out improvement first),
    each with ``accepted`` and ``why``."""
    lin = Linearisation(drive, windows, state, cfg)
    r = state.residual
    k = int(cfg["cv_blocks"])
    out = []
    for cand in catalogue(lin, state, cfg):
        if isinstance(cand, dict):  # not applicable on this drive
            out.append(cand)
            continue
        fit = fit_candidate(cand, r, k)
        ok, why_not = cand.plausible(fit["parameters"])
        reasons = []
        if fit["cv_improvement_pct"] < cfg["min_cv_improvement_pct"]:
            reasons.append(f"held-out improvement {fit['cv_improvement_pct']:.1f} % < "
                           f"{cfg['min_cv_improvement_pct']:g} %")
        if fit["cv_t"] < cfg["min_cv_t"]:
            reasons.append(f"not significant over the folds (t = {fit['cv_t']:.1f} < "
                           f"{cfg['min_cv_t']:g})")
        if fit["delta_bic"] > cfg["max_delta_bic"]:
            reasons.append(f"ΔBIC {fit['delta_bic']:.0f} > {cfg['max_delta_bic']:g}")
        if not ok:
            reasons.append(f"implausible: {why_not}")
        out.append({
            "effect": cand.effect, "form": cand.form, "describe": cand.describe,
            "parameters": _round(fit["parameters"]), "accepted": not reasons,
            "why": "; ".join(reasons) if reasons else "accepted",
            "plausible": ok, "plausibility": why_not if not ok else "within the bounds",
            "cv_improvement_pct": round(fit["cv_improvement_pct"], 2),
            "cv_t": round(fit["cv_t"], 2) if math.isfinite(fit["cv_t"]) else 999.0,
            "delta_bic": round(fit["delta_bic"], 1),
            "evidence": {
                "cv_improvement_pct": round(fit["cv_improvement_pct"], 2),
                "cv_t": round(fit["cv_t"], 2) if math.isfinite(fit["cv_t"]) else 999.0,
                "cv_fold_gain_g2_per_h2": [round(x, 1) for x in fit["cv_fold_gain"]],
                "cv": f"{k} time blocks" if cand.folds is None else cand.extra.get("cv", "folds"),
                "in_sample_improvement_pct": round(fit["in_sample_improvement_pct"], 2),
                "delta_bic": round(fit["delta_bic"], 1),
                "ci95_half_width": _round(fit["ci95_half_width"]),
                "variants_searched": len(cand.variants),
                "plausibility": why_not if not ok else "within the bounds",
                "linearised_fuel_g": round(float(fit["fit"].sum() * cfg["window_s"] / 3600), 1)},
            "_fit": fit,
        })
    out.sort(key=lambda c: (not c["accepted"], -(c["cv_improvement_pct"] if c["cv_improvement_pct"] is not None else -1e9)))
    return out


def _round(d: dict) -> dict:
    def r(v):
        if isinstance(v, float):
            return float(f"{v:.6g}") if math.isfinite(v) else v
        if isinstance(v, (list, tuple)):
            return [r(x) for x in v]
        return v
    return {k: r(v) for k, v in d.items()}


def skipped(effect: str, why: str) -> dict:
    return {"effect": effect, "form": None, "describe": "", "parameters": {}, "accepted": False,
            "why": f"not applicable: {why}", "plausible": None, "cv_improvement_pct": None,
            "cv_t": None, "delta_bic": None}


# ---- the catalogue --------------------------------------------------------------------------
def _bounds_check(checks):
    """f(parameters) -> (ok, why) from (label, value_of(params), lo, hi) tuples."""
    def check(params):
        for label, value_of, lo, hi in checks:
            value = value_of(params)
            if not lo <= value <= hi:
                return False, f"{label} = {value:.4g} outside [{lo:g}, {hi:g}]"
        return True, ""
    return check


def catalogue(lin: Linearisation, state, cfg) -> list:
    """The candidates (or a :func:`skipped` entry saying why one does not apply)."""
    cat = cfg["catalogue"]
    ch = lin.channels
    bus = state.bus
    mass = bus.road.mass_kg
    eta = float(np.mean(bus.gearbox.efficiencies)) * bus.gearbox.axle_efficiency
    inf = np.inf
    out: list = []

    # cooling fan: engaged by FD fan drive state, else by a coolant switch point
    fan_vars = []
    state_ch = ch.get("fan_drive_state")
    if state_ch is not None and np.isfinite(state_ch).any():
        if np.nanmax(state_ch) >= 1:
            base = {"n0_rpm": cat["fan_n0_rpm"], "engage_channel": "fan_drive_state",
                    "on_above": 1.0}
            fan_vars.append(lin.variant("fan_cubic", base, ("power_w",), [0.0], [inf]))
            if "fan_speed_rpm" in ch and np.nanmax(ch["fan_speed_rpm"]) > 0:
                fan_vars.append(lin.variant("fan_cubic", {**base, "speed_channel": "fan_speed_rpm"},
                                            ("power_w",), [0.0], [inf]))
        fan_why = "FD SPN 1638: the fan never engaged"
    else:
        fan_why = "no FD fan state and no coolant temperature"
        if "coolant_temp_degc" in ch:
            for sw in cat["fan_coolant_switch_degc"]:
                if np.nanmax(ch["coolant_temp_degc"]) >= sw:
                    fan_vars.append(lin.variant(
                        "fan_cubic", {"n0_rpm": cat["fan_n0_rpm"],
                                      "engage_channel": "coolant_temp_degc", "on_above": sw},
                        ("power_w",), [0.0], [inf]))
            fan_why = "the coolant never reached a switch point"
    if fan_vars:
        def fan_power_at_max(p):
            if p.get("speed_channel"):
                return p["power_w"] * (np.nanmax(ch["fan_speed_rpm"]) / p["n0_rpm"]) ** 3
            return p["power_w"]
        out.append(Candidate("cooling_fan", "fan_cubic", fan_vars, 1 if len(fan_vars) > 1 else 0,
                             _bounds_check([("fan power at its top speed (W)", fan_power_at_max,
                                             0.0, cat["fan_max_power_w"])]),
                             "P = P0 (n/n0)³ while engaged (FD fan state or coolant switch)"))
    else:
        out.append(skipped("cooling_fan", fan_why))

    # A/C compressor: clutch cycling, duty at the drive's ambient
    if "ambient_temp_degc" in ch and "time_s" in ch:
        amb = float(np.nanmedian(ch["ambient_temp_degc"]))
        ac_vars = _aircon_variants(lin, cat, amb, state.residual)
        out.append(Candidate("aircon_compressor", "aircon_cycling", ac_vars, 3,
                             _bounds_check([("A/C power (W)", lambda p: p["power_w"], 0.0,
                                             cat["aircon_max_power_w"]),
                                            ("ambient (°C)", lambda p: amb,
                                             cat["aircon_min_ambient_degc"], inf)]),
                             "P = P_max min(1, n/n_full) while the clutch is in (duty vs ambient, "
                             "period, phase)"))
    else:
        out.append(skipped("aircon_compressor", "no ambient temperature (AMB SPN 171)"))

    # air compressor loaded after braking
    if all(c in ch for c in ("brake_pedal_pct", "engine_speed_rpm", "time_s")):
        air_vars = []
        for use in cat["air_use_bar_per_application"]:
            for refill in cat["air_refill_bar_per_rev"]:
                params = {"ref_rpm": cat["air_ref_rpm"], "use_bar_per_application": use,
                          "leak_bar_per_s": cat["air_leak_bar_per_s"],
                          "refill_bar_per_rev": refill, "band_bar": cat["air_band_bar"]}
                from simulation.effects import AIR_LOADED_CHANNEL, _air_prepare
                pre = _air_prepare(dict(ch), **params)
                if not pre[AIR_LOADED_CHANNEL].any():
                    continue
                air_vars.append(lin.variant("air_compressor_governor", params,
                                            ("loaded_power_w", "unloaded_power_w"),
                                            [0.0, 0.0], [inf, inf], channels=pre))
        if air_vars:
            out.append(Candidate("air_compressor", "air_compressor_governor", air_vars, 2,
                                 _bounds_check([("loaded power (W)",
                                                 lambda p: p["loaded_power_w"], 0.0,
                                                 cat["air_max_loaded_power_w"])]),
                                 "loaded after brake use by a governor with hysteresis, ∝ n"))
        else:
            out.append(skipped("air_compressor", "the brake use never empties the reservoir "
                                                 "to cut-in on any grid point"))
    else:
        out.append(skipped("air_compressor", "no brake pedal (EBC1 SPN 521) or engine speed"))

    # road grade from the GPS/VDS altitude (only when the recording states no grade)
    grade_channels = [c for c in ch if c.startswith("road_grade_")]
    if grade_channels:
        lo, hi = cat["grade_mass_share"]
        out.append(Candidate("road_grade", "road_force",
                             [lin.variant("road_force", {"efficiency": eta, "grade_channel": c},
                                          ("grade_mass_kg",), [-inf], [inf])
                              for c in grade_channels],
                             1 if len(grade_channels) > 1 else 0, _bounds_check([("grade mass / bus mass",
                                                lambda p: p["grade_mass_kg"] / mass, lo, hi)]),
                             "ΔF = m g sin(atan G), G from the GPS/VDS altitude (road stage)"))
    else:
        out.append(skipped("road_grade", "the cycle already has the recorded grade "
                                         "(VDS pitch or DEM), or no altitude"))

    # vehicle mass: one offset, and per stop-to-stop segment
    need = ("acceleration_m_per_s2", "time_s")
    if all(c in ch for c in need):
        grade_ch = "cycle_grade"
        chans = {**ch, grade_ch: lin.drive.cycle.grade}
        mbase = {"efficiency": eta, "grade_channel": grade_ch, "rolling_f": bus.road.f,
                 "rotating_mass_factor": bus.road.rotating_mass_factor, "segment_start_s": [0.0]}
        lo, hi = cat["mass_offset_kg"]
        out.append(Candidate("vehicle_mass", "road_force",
                             [_mass_variant(lin, mbase, chans, [0.0])],
                             0, _bounds_check([("mass offset (kg)",
                                                lambda p: p["segment_mass_kg"][0], lo, hi)]),
                             "Δm (g (f cos θ + sin θ) + (1+e) a) v / η, one Δm for the drive"))
        starts = stop_to_stop_segments(lin.drive, cat["min_segment_s"])
        if len(starts) >= 3:
            lo, hi = cat["segment_mass_kg"]
            folds = interleaved_folds(lin.windows, lin.drive, int(cfg["cv_blocks"]),
                                      cfg["window_s"])
            out.append(Candidate("passenger_mass", "road_force",
                                 [_mass_variant(lin, mbase, chans, starts)], 0,
                                 _bounds_check([("segment mass min (kg)",
                                                 lambda p: min(p["segment_mass_kg"]), lo, hi),
                                                ("segment mass max (kg)",
                                                 lambda p: max(p["segment_mass_kg"]), lo, hi)]),
                                 f"Δm per stop-to-stop segment ({len(starts)} segments)",
                                 folds=folds,
                                 extra={"cv": f"{cfg['cv_blocks']} folds of 10 s chunks "
                                              "interleaved within the segments"}))
        else:
            out.append(skipped("passenger_mass", "fewer than 3 stop-to-stop segments"))

    # the simple ones: constant loads and road-load coefficients
    out.append(Candidate("alternator_load", "constant_power",
                         [lin.variant("constant_power", {}, ("power_w",), [-inf], [inf])], 0,
                         _bounds_check([("power (W)", lambda p: p["power_w"], 0.0,
                                         cat["alternator_max_power_w"])]),
                         "a constant electrical load through the alternator"))
    out.append(Candidate("idle_fuel_offset", "gated_power",
                         [lin.variant("gated_power", {"channel": "vehicle_speed_m_per_s",
                                                      "low": -1.0, "high": 0.05},
                                      ("power_w",), [-inf], [inf])], 0,
                         _bounds_check([("idle offset (W)", lambda p: abs(p["power_w"]), 0.0,
                                         cat["idle_max_power_w"])]),
                         "a constant offset while the bus stands"))
    if "coolant_temp_degc" in ch and np.nanmin(ch["coolant_temp_degc"]) < 70.0:
        cold = [lin.variant("gated_power", {"channel": "coolant_temp_degc", "low": -100.0,
                                            "high": T}, ("power_w",), [0.0], [inf])
                for T in (50.0, 60.0, 70.0, 80.0) if np.nanmin(ch["coolant_temp_degc"]) < T]
        out.append(Candidate("cold_engine", "gated_power", cold, 1,
                             _bounds_check([("extra friction power (W)",
                                             lambda p: p["power_w"], 0.0,
                                             cat["idle_max_power_w"] * 2)]),
                             "extra friction while the coolant is below a temperature"))
    else:
        out.append(skipped("cold_engine", "the engine is warm (coolant ≥ 70 °C) throughout"))
    rho = bus.ambient.air_density_kg_per_m3
    for name, key, label, scale, bounds in (
            ("rolling_resistance", "constant_n", "Δf", 1.0 / (mass * G_M_PER_S2),
             cat["rolling_f_delta"]),
            ("aero_drag", "quadratic_n_s2_per_m2", "Δ(Cd A) (m²)", 2.0 / rho,
             cat["drag_cda_delta_m2"]),
            ("rotating_inertia", "inertial_mass_kg", "Δe", 1.0 / mass,
             cat["rotating_share_delta"])):
        lo, hi = bounds
        out.append(Candidate(name, "road_force",
                             [lin.variant("road_force", {"efficiency": eta}, (key,), [-inf],
                                          [inf])], 0,
                             _bounds_check([(label, lambda p, k=key, s=scale: p[k] * s, lo, hi)]),
                             f"road-load term {key}"))
    return out


def _mass_variant(lin: Linearisation, base: dict, chans: dict, starts) -> Variant:
    """Per-segment masses: one feature per segment (the form is linear in each Δm)."""
    starts = [float(s) for s in starts]
    cols = []
    for j in range(len(starts)):
        dm = [0.0] * len(starts)
        dm[j] = 1.0
        power = Effect("candidate", "road_force",
                       {**base, "segment_start_s": starts, "segment_mass_kg": dm}
                       ).power_w(lin.n, chans)
        cols.append(lin.features(power))
    X = np.column_stack(cols)
    v = Variant({**base, "segment_start_s": starts, "grade_channel": base["grade_channel"]},
                ("segment_mass_kg",), X, np.full(len(starts), -np.inf),
                np.full(len(starts), np.inf))
    v.vector = True
    return v


def stop_to_stop_segments(drive, min_segment_s: float) -> list[float]:
    """Start times of the stop-to-stop segments (a departure after a stop), s; segments
    shorter than ``min_segment_s`` join the next."""
    stop = drive.cycle.stop
    t = drive.cycle.time_s
    departures = t[1:][stop[:-1] & ~stop[1:]]
    starts = [0.0]
    for d in departures:
        if d - starts[-1] >= min_segment_s:
            starts.append(float(d))
    return starts


def interleaved_folds(windows, drive, k: int, window_s: float, chunk_s: float = 10.0) -> np.ndarray:
    """Fold of each window: 10 s chunks dealt in turn to the k folds (every segment appears
    in training and held out)."""
    idx = np.arange(windows.count)[windows.valid]
    return ((idx * window_s) // chunk_s).astype(int) % k


def _aircon_variants(lin: Linearisation, cat: dict, ambient_degc: float, r) -> list[Variant]:
    """Clutch period × phase × duty, coarse; then finer phases and duties around the best."""
    base = {"full_power_rpm": cat["aircon_full_power_rpm"], "duty_ambient_degc": [ambient_degc]}
    t = lin.channels["time_s"]
    share = np.clip(lin.n / cat["aircon_full_power_rpm"], 0.0, 1.0)
    running = lin.n > 100.0
    unit = np.where(running, share, 0.0)

    def make(period, phase, duty):
        if period > 0:
            on = (np.mod(t - phase, period) / period < duty)
            x = lin.features(unit * on)
        else:
            x = lin.features(unit * duty)
        return Variant({**base, "duty": [duty], "period_s": period, "phase_s": phase},
                       ("power_w",), x[:, None], np.array([0.0]), np.array([np.inf]))

    out = [make(0.0, 0.0, d) for d in cat["aircon_duties"]]
    out += [make(P, P * j / cat["aircon_phases"], d) for P in cat["aircon_periods_s"]
            for j in range(cat["aircon_phases"]) for d in cat["aircon_duties"] if d < 1.0]

    def sse(v):
        x = v.X[:, 0]
        c = float(x @ r)
        return -c * c / float(x @ x) if c > 0 and x @ x > 0 else 0.0
    best = min(out, key=sse)
    P, ph, d = best.parameters["period_s"], best.parameters["phase_s"], best.parameters["duty"][0]
    if P > 0:
        step = P / cat["aircon_phases"]
        out += [make(P, ph + step * j / 8.0, dd) for j in range(-8, 9)
                for dd in (d - 0.05, d, d + 0.05) if 0 < dd < 1]
    return out


def to_effect(winner: dict, step: int) -> Effect:
    """The accepted candidate as bus-file data."""
    ev = winner["evidence"]
    params = {k: v for k, v in winner["parameters"].items()}
    ci = {k: v for k, v in ev["ci95_half_width"].items()
          if not (isinstance(v, float) and not math.isfinite(v))
          and not (isinstance(v, list) and not all(math.isfinite(x) for x in v))}
    return Effect(f"gap_{winner['effect']}", winner["form"], params, ci or None,
                  f"fitted: busmap gap step {step} ({winner['describe']}): held-out "
                  f"improvement {ev['cv_improvement_pct']:.1f} % (t = {ev['cv_t']:.1f}, "
                  f"{ev['cv']}), ΔBIC {ev['delta_bic']:.0f}", False)


def write_bus_with_effects(bus_path, dest, effects, out) -> None:
    """``bus.toml`` with ``effects`` appended as ``[[effects]]`` tables, written to ``dest``;
    the map paths are made relative to ``dest``'s folder."""
    import os
    import re
    from pathlib import Path

    from identification.maps import _toml

    bus_path, dest = Path(bus_path), Path(dest)
    lines = []
    for line in bus_path.read_text(encoding="utf-8").splitlines():
        m = re.match(r'^(fuel_map|full_load|file) = "(.*)"$', line)
        if m and not os.path.isabs(m.group(2)):
            rel = os.path.relpath(bus_path.parent / m.group(2), dest.parent)
            line = f'{m.group(1)} = {_toml(Path(rel).as_posix())}'
        lines.append(line)
    for e in effects:
        d = e.to_dict()
        lines += ["", "[[effects]]"]
        lines += [f"{k} = {_toml(v)}" for k, v in d.items() if not isinstance(v, dict)]
        for k, v in d.items():
            if isinstance(v, dict):
                lines += [f"[effects.{k}]"] + [f"{a} = {_toml(b)}" for a, b in v.items()
                                               if not (isinstance(b, float) and not math.isfinite(b))]
    dest.write_text("\n".join(lines) + "\n", encoding="utf-8")
