"""Road load, rotating mass and driveline efficiency from the bus's own force balance, kept
apart from loads at the crank that the engine controller does not report.

SPN 513 (EEC1 actual engine torque) is the indicated torque and SPN 514 (EEC3 nominal
friction torque) the friction plus the auxiliaries the engine controller knows of
(J1939-71; :mod:`identification.align`), so the brake torque busmap reads,

    T_b = (SPN 513 − T_f(n) − SPN 2978) × SPN 544        (T_f: align's friction curve)

still holds every auxiliary the controller does not know (a fan, an A/C compressor): a
torque H(n) at the crank. Matched to the recorded fuel, H goes into the road load (issue
18: a negative constant force and a negative v² term on a bus with a hidden fan). The two
act at different places, and the drive shows it:

* **standstill in neutral** — the converter passes nothing and the engine idles steadily:
  T_b = H(n_idle) directly (idle rows);
* **locked converter in traction** — the wheels get F_w = (T_b − H) q η_g, q = i_g i_a / r
  (ETC2 gear SPN 523 with the driveline stage's ratios, the axle ratio over the dynamic
  radius), and F_w = m (1 + e) a + m g sin θ + R(v), R(v) = A + B v + C v² (seed 002
  Eq. 1), so

      T_b q = (1/η_g) [m (1 + e) a + m g sin θ + R(v)] + H(n) q.

  H(n) q follows the engine speed: at one road speed it differs from gear to gear, where
  R(v) does not, and within a gear it moves with n where the wheel terms move with v;
* **fuel cut in gear** (SPN 513 at most ``fuel_cut_torque_pct``, pedal and brake released)
  — the wheels drive the engine through the driveline, whose losses then divide (as in
  :mod:`simulation.vehicle`): T_b q = η_g [m (1 + e) a + m g sin θ + R(v)] + H(n) q, with
  T_b the motoring torque the friction curve gives;
* **coasting in neutral** — nothing at the wheels: 0 = m (1 + e) a + m g sin θ + R(v).

All rows go into one model linear in c = (m(1 + e), m, A, B, C)/η (with the mass from VW
per sample, (1 + e, 1, A, B, C)/η), the crank load's coefficients h (H(n) = Σ h_k s^k,
s = n/1000 rpm, exponents ``crank_load_exponents``: 0 a constant torque — compressors,
pumps —, 2 a fan's, whose power goes with n³) and each gear's factor s_g = η/η_g
(:class:`StructuralFit`). It is fitted by robust least squares — Tukey's biweight by
iteratively reweighted least squares (Holland & Welsch, Commun. Stat. A6, 1977) — so that
a load that cycles (an A/C clutch, a loaded air compressor) is taken as the outlier it is
rather than as road load; the gear factors and the fuel-cut rows' η² by alternation.

η is the grade's coefficient (1/η multiplies m g sin θ), e the acceleration's over it.
The grade (:func:`grade_candidates`) is the VDS pitch (SPN 583; as an inclinometer it may
also read k a/g, and k is taken out when the DEM can tell it), the DEM's grade (``busmap
road --dem``) or the GPS altitude's; each is fitted and the one whose force balance
leaves the smallest robust residual scale is taken (its error enters the residual as
m g × error, so the smaller scale is the smaller grade error, and the less its noise
attenuates 1/η: Fuller, *Measurement Error Models*, 1987, §1.1). With
``pitch_instrument = "profile"`` the pitch is instead instrumented by its own distance
profile (:mod:`identification.converter_grade`, two-stage least squares: consistent
whatever the noise, at a larger variance). Without VW (SPN 582) the mass is a
coefficient too, and m and η cannot be told apart (c₁ = m/η): η is then held at the bus
file's efficiencies.

Torques, speeds and the grade are centred means over ``window_s`` and the acceleration
the centred speed slope over the same samples, so every term is the mean over one
interval: the acceleration's noise (a difference of speeds) falls as 1/window. Rows
within ``shift_guard_s`` of a gear or lockup change, or whose window holds a braked,
shifting or other-state sample, are left out.

Units: forces N, torques N m at the crank, speeds m/s, s = n/1000 rpm, mass kg, q 1/m.
Intervals: block bootstrap over time blocks of ``ci_block_s`` (Carlstein, Ann. Stat. 14,
1986), the fit redone on each draw; normal intervals from the bootstrap standard errors
(Efron & Tibshirani, *An Introduction to the Bootstrap*, 1993, §13.2).

Not modelled: the engine's inertia with the lockup closed (as in :mod:`simulation.vehicle`,
where e carries it).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import polars as pl

from identification.driveline import col, near_change, per_gear
from identification.smoothing import window_sums

G_M_PER_S2 = 9.80665  # standard gravity (ISO 80000-3)
KMH_PER_MS = 3.6
#: Parameter scale: f, k·v, w·v² at this speed are each the coefficient's share of the
#: rolling coefficient, of one size (the seed-002 fit's units, and the rank's).
SCALE_SPEED_M_PER_S = 10.0
TRACTION, DRAG, NEUTRAL, IDLE = 0, 1, 2, 3
KINDS = {TRACTION: "traction_locked", DRAG: "fuel_cut_locked", NEUTRAL: "coasting_neutral",
         IDLE: "standstill_neutral"}
#: What each kind of row is, for the JSON.
KIND_TEXT = {
    "traction_locked": "lockup closed, in gear, brake released, brake torque at least "
                       "min_traction_torque_nm: T_b q = (1/η_g) F + H q",
    "fuel_cut_locked": "lockup closed, in gear, SPN 513 at most fuel_cut_torque_pct, pedal "
                       "and brake released: T_b q = η_g F + H q",
    "coasting_neutral": "neutral (ETC2 gear 0 or driveline disengaged), moving, pedal and "
                        "brake released: 0 = F",
    "standstill_neutral": "standing in neutral, pedal released, engine speed steady: T_b = H",
}
#: Tukey biweight tuning constant: 95 % efficiency at the normal (Holland & Welsch 1977).
TUKEY_C = 4.685


def road_load_force_n(speed_m_per_s, mass_kg: float, f: float, k_s_per_m: float,
                      w_s2_per_m2: float, cd_a_m2: float, air_density_kg_per_m3: float):
    """R(v) = m g (f + k v + w v²) + ½ ρ Cd A v², N, level road (seed 002 Eq. 1)."""
    v = np.asarray(speed_m_per_s, float)
    return (mass_kg * G_M_PER_S2 * (f + k_s_per_m * v + w_s2_per_m2 * v * v)
            + 0.5 * air_density_kg_per_m3 * cd_a_m2 * v * v)


# ---------------------------------------------------------------------------- the samples
def centred_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average over ``window`` samples (odd), NaN where any is missing."""
    x = np.asarray(x, float)
    if window <= 1:
        return x
    s, c = window_sums(x, window)
    return np.where(c > window - 0.5, s / window, np.nan)


def centred_slope(x: np.ndarray, t: np.ndarray, window: int) -> np.ndarray:
    """(x(t + h) − x(t − h)) / 2h over ``window`` = 2h + 1 samples: the mean derivative over
    the samples a centred mean of the same window averages."""
    h = max(1, window // 2)
    out = np.full(len(x), np.nan)
    if len(x) > 2 * h:
        out[h:-h] = (x[2 * h:] - x[:-2 * h]) / (t[2 * h:] - t[:-2 * h])
    return out


def erode(mask: np.ndarray, window: int) -> np.ndarray:
    """True where the whole centred window of ``window`` samples is True."""
    if window <= 1:
        return np.asarray(mask, bool)
    _, c = window_sums(np.where(np.asarray(mask, bool), 1.0, np.nan), window)
    return c > window - 0.5


def brake_torque_nm(df: pl.DataFrame) -> np.ndarray:
    """The torque the engine gives the driveline and the auxiliaries its controller does not
    know of, N m: align's ``engine_net_torque_nm``, SPN 513 less what SPN 514 counts
    (:func:`identification.align.counted_torque_nm`: the smooth friction curve, which spares
    SPN 514's 1 % steps, 13 N m on a 1300 N m engine, ×q ≈ 300 N at the wheels in a low
    gear, plus the known auxiliaries at that moment: SPN 2978, or without it SPN 514's own
    deviation from the curve); SPN 513 − 514 where there is none (an older aligned.parquet:
    the map torque less SPN 2978)."""
    if "engine_net_torque_nm" in df.columns:
        net = col(df, "engine_net_torque_nm")
    else:
        net = col(df, "engine_map_torque_nm") - np.nan_to_num(col(df, "engine_parasitic_torque_nm"))
    return np.where(np.isfinite(net), net, col(df, "engine_brake_torque_nm"))


def wheel_factor_per_m(gear: np.ndarray, bus) -> np.ndarray:
    """q = i_g i_a / r, 1/m, per sample from ETC2's gear (SPN 523) and the bus file's
    (identified) gear ratios, axle ratio and wheel radius; NaN out of gear."""
    ratios = np.asarray(bus.gearbox.ratios, float)
    g = np.nan_to_num(gear, nan=0).astype(int)
    ok = (g >= 1) & (g <= len(ratios))
    i_g = np.where(ok, ratios[np.clip(g - 1, 0, len(ratios) - 1)], np.nan)
    return i_g * bus.gearbox.axle_ratio / bus.wheel_radius_m


def _row_kinds(df: pl.DataFrame, s: dict, cfg: dict) -> np.ndarray:
    """The kind (:data:`KINDS`) of every sample, −1 where none applies."""
    t, w = s["t"], s["window"]
    v = col(df, "vehicle_speed_m_per_s")
    gear, lock = col(df, "current_gear"), col(df, "lockup_engaged")
    brake = ((np.nan_to_num(col(df, "brake_pedal_pct")) > cfg["max_brake_pedal_pct"])
             | (col(df, "brake_switch") == 1))
    released = np.nan_to_num(col(df, "accelerator_pedal_pct")) <= cfg["coast_max_pedal_pct"]
    steady = ~(near_change(t, gear, cfg["shift_guard_s"])
               | near_change(t, lock, cfg["shift_guard_s"]) | (col(df, "shift_in_process") == 1))
    moving = erode((v >= cfg["min_speed_m_per_s"]) & ~brake & steady, w)
    locked = erode((lock == 1) & (gear >= 1), w) & moving
    neutral = (gear == 0) | (col(df, "driveline_engaged") == 0)
    cut = erode(col(df, "actual_torque_pct") <= cfg["fuel_cut_torque_pct"], w) & erode(released, w)
    idle = erode((v < cfg["stop_speed_m_per_s"]) & neutral & released
                 & (col(df, "engine_speed_rpm") >= cfg["idle_min_speed_rpm"]), s["window_idle"])
    idle &= np.abs(np.gradient(s["n"], t)) <= cfg["idle_max_speed_slope_rpm_per_s"]
    wheel_ok = np.isfinite(s["a"]) & np.isfinite(s["v"]) & np.isfinite(s["mass"])
    engine_ok = np.isfinite(s["torque"]) & np.isfinite(s["n"])
    kind = np.full(len(t), -1)
    kind[locked & (s["torque"] >= cfg["min_traction_torque_nm"]) & wheel_ok & engine_ok
         & np.isfinite(s["q"])] = TRACTION
    kind[locked & cut & wheel_ok & engine_ok & np.isfinite(s["q"])] = DRAG
    kind[erode(neutral & released, w) & moving & (v >= cfg["coast_min_speed_m_per_s"])
         & wheel_ok] = NEUTRAL
    kind[idle & engine_ok] = IDLE
    return kind


def samples(df: pl.DataFrame, bus, mass_kg: np.ndarray | None, cfg: dict) -> dict:
    """Per-sample quantities, centred means over ``window_s`` (the acceleration the speed's
    centred slope over the same samples), and each row's kind (:data:`KINDS`, −1 unused).
    ``mass_kg``: per sample (VW), or None (unknown: then a coefficient)."""
    t = col(df, "time_s")
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.1
    w = max(1, int(round(cfg["window_s"] / dt)) | 1)
    wi = max(1, int(round(cfg["idle_window_s"] / dt)) | 1)
    v = col(df, "vehicle_speed_m_per_s")
    n, torque = col(df, "engine_speed_rpm"), brake_torque_nm(df)
    s = {"t": t, "window": w, "window_idle": wi, "v": centred_mean(v, w),
         "a": centred_slope(v, t, w), "n": centred_mean(n, w), "torque": centred_mean(torque, w),
         "gear": col(df, "current_gear"), "q": wheel_factor_per_m(col(df, "current_gear"), bus),
         "mass": np.ones(len(t)) if mass_kg is None else np.asarray(mass_kg, float),
         "mass_known": mass_kg is not None}
    s["kind"] = _row_kinds(df, s, cfg)
    # Standing, nothing needs the acceleration: the idle rows average over the shorter
    # idle window, which keeps a cycling load's steps sharp.
    idle = s["kind"] == IDLE
    s["n"] = np.where(idle, centred_mean(n, wi), s["n"])
    s["torque"] = np.where(idle, centred_mean(torque, wi), s["torque"])
    return s


def with_grade(s: dict, grade: dict) -> dict:
    """``samples`` with a grade candidate's sin θ (``regressor``, ``instrument`` or None,
    per sample) as window means; wheel rows without a grade are left out."""
    out = dict(s)
    w = s["window"]
    out["sin_reg"] = centred_mean(grade["regressor"], w)
    inst = grade.get("instrument")
    out["sin_inst"] = None if inst is None else centred_mean(inst, w)
    ok = np.isfinite(out["sin_reg"]) & (True if inst is None else np.isfinite(out["sin_inst"]))
    out["kind"] = np.where((s["kind"] != IDLE) & ~ok, -1, s["kind"])
    return out


def crank_basis(s: np.ndarray, exponents) -> np.ndarray:
    """The crank load's columns s^k (s = n/1000 rpm), one per exponent."""
    s = np.asarray(s, float)
    if not len(exponents):
        return np.zeros((len(s), 0))
    return np.column_stack([s ** float(k) for k in exponents])


# ---------------------------------------------------------------------------- the grade
def pitch_acceleration_share(pitch_sin: np.ndarray, dem_sin: np.ndarray, a: np.ndarray,
                             moving: np.ndarray) -> float | None:
    """k of a VDS pitch that reads θ + k a/g (an accelerometer's specific force), by least
    squares of sin(pitch) − sin(θ_DEM) on a/g and 1 over moving samples (the DEM's error
    does not follow the acceleration); None with too few samples."""
    ok = moving & np.isfinite(pitch_sin) & np.isfinite(dem_sin) & np.isfinite(a)
    if ok.sum() < 100:
        return None
    x = np.column_stack([a[ok] / G_M_PER_S2, np.ones(int(ok.sum()))])
    return float(np.linalg.lstsq(x, (pitch_sin - dem_sin)[ok], rcond=None)[0][0])


def grade_candidates(df: pl.DataFrame, road_grade: np.ndarray | None, road_kind: str | None,
                     cfg: dict) -> list[dict]:
    """The grades the force balance may take, sin θ per sample: ``pitch`` (VDS SPN 583,
    less k a/g where the DEM tells k; with ``pitch_instrument = "profile"`` instrumented by
    its distance profile), ``road_dem`` / ``road_gps`` (road.parquet), in the order of
    ``force_grade_sources``; each {name, regressor, instrument, description, figures}."""
    out = []
    t = col(df, "time_s")
    v, a = col(df, "vehicle_speed_m_per_s"), col(df, "acceleration_m_per_s2")
    pitch = np.sin(np.radians(col(df, "pitch_deg")))
    dem = (np.sin(np.arctan(road_grade)) if road_grade is not None and road_kind == "road_dem"
           else None)
    for name in cfg["force_grade_sources"]:
        if name == "pitch" and np.isfinite(pitch).sum() >= cfg["min_force_samples"]:
            out.append(_pitch_candidate(df, t, v, a, pitch, dem, cfg))
        elif name == road_kind and road_grade is not None and np.isfinite(road_grade).any():
            what = "DEM (SRTM)" if name == "road_dem" else "GPS altitude"
            out.append({"name": name, "regressor": np.sin(np.arctan(road_grade)),
                        "instrument": None, "figures": {},
                        "description": f"road.parquet grade from the {what} (busmap road)"})
    return out


def _pitch_candidate(df, t, v, a, pitch, dem, cfg) -> dict:
    k = pitch_acceleration_share(pitch, dem, a, v > cfg["min_speed_m_per_s"]) \
        if dem is not None else None
    reg = pitch - (k or 0.0) * np.nan_to_num(a) / G_M_PER_S2
    figures = {"pitch_acceleration_share": k,
               "pitch_acceleration_share_method": "least squares of sin(pitch) − sin(θ_DEM) "
               "on a/g" if k is not None else "not known (no DEM): e carries k"}
    desc = "VDS pitch SPN 583" + (f", less {k:.3f} a/g (k from the DEM)" if k is not None else "")
    inst = None
    if cfg["pitch_instrument"] == "profile":
        from identification.converter_grade import cross_fitted_profile
        from identification.road import distance_from_speed

        distance, _ = distance_from_speed(t, v)
        prof = cross_fitted_profile(t, distance, col(df, "pitch_deg"), cfg)
        if "why" not in prof:
            inst = np.sin(np.radians(prof["instrument_deg"]))
            desc += ", instrumented by its distance profile (the other fold's spline)"
            figures.update(pitch_noise_deg=prof["noise_deg"], profile_lambda=prof["lambda"])
        else:
            figures["instrument_why_not"] = prof["why"]
    return {"name": "pitch", "regressor": reg, "instrument": inst, "description": desc,
            "figures": figures}


# ---------------------------------------------------------------------------- the fit
@dataclass
class StructuralFit:
    """T_b q = s_g c·X + h·Φ(n) q on wheel rows (T_b q = (η²/s_g) c·X + h·Φ q on fuel-cut
    rows, 0 = η c·X coasting in neutral) and T_b = h·Φ(n) on idle rows of
    :func:`samples`; X = [M a, M g sin θ, 1, v, v²], M the per-sample mass (1 when unknown),
    Φ = s^k of ``exponents``; robust two-stage least squares with alternating gear factors
    (module docstring).

    ``min_gear_samples``: traction rows a gear needs for its own factor s_g (the others take
    1); ``eta_assumed``: the η held when the mass is unknown or there is no grade (and the
    fuel-cut rows' start); ``iterations`` of the alternation.

    Learned: ``coef_`` (c then h), ``gear_scale_`` {gear: s_g}, ``eta_``, ``weights_``
    (robust, per used row), ``scales_`` {wheel N, idle N m} (robust residual scales),
    ``n_`` rows per kind, ``residual_`` (per sample, NaN where unused).
    """

    exponents: tuple = (0.0, 2.0)
    min_gear_samples: int = 200
    eta_assumed: float = 0.92
    iterations: int = 8
    #: (low, high) of B (N s/m) and of C (N s²/m²) of R(v), or None: a rolling resistance
    #: falling with speed (k < 0) is not physical, and a drive that cannot tell k from w
    #: would otherwise trade them freely.
    road_bounds: tuple | None = None
    coef_: np.ndarray | None = field(default=None, init=False)

    def _rows(self, s: dict, use: np.ndarray) -> dict:
        keys = ("t", "v", "a", "n", "torque", "gear", "q", "mass", "sin_reg", "sin_inst", "kind",
                "cycling")
        return {k: None if s.get(k) is None else s[k][use] for k in keys}

    def _design(self, r: dict, eta: float, scale: np.ndarray, grade: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        """(y, X) of the rows for the current η and gear factors."""
        k = r["kind"]
        wheel = k != IDLE
        factor = np.select([k == TRACTION, k == DRAG, k == NEUTRAL],
                           [scale, eta * eta / scale, np.full(len(k), eta)], 0.0)
        x = np.column_stack([r["mass"] * r["a"], r["mass"] * G_M_PER_S2 * grade,
                             np.ones(len(k)), r["v"], r["v"] ** 2])
        x = np.nan_to_num(x) * factor[:, None]
        q = np.where((k == TRACTION) | (k == DRAG), np.nan_to_num(r["q"]), 0.0)
        phi = crank_basis(r["n"] / 1000.0, self.exponents)
        if r["cycling"] is not None:  # a load switching on and off: its state's column
            phi = np.column_stack([phi, r["cycling"].astype(float)])
        phi = phi * np.where(wheel, q, 1.0)[:, None]
        y = np.where(wheel, r["torque"] * q, r["torque"])
        return np.nan_to_num(y), np.column_stack([x, np.nan_to_num(phi)])

    def fit(self, s: dict, multiplicity: np.ndarray | None = None,
            start: "StructuralFit | None" = None) -> "StructuralFit":
        """Fit on the rows of :func:`with_grade` (``multiplicity``: how often each sample
        counts, for the bootstrap; ``start``: a fit to start from, its gear factors, η and
        scales)."""
        use = s["kind"] >= 0
        if multiplicity is not None:
            use &= multiplicity > 0
        r = self._rows(s, use)
        mult = np.ones(int(use.sum())) if multiplicity is None else multiplicity[use].astype(float)
        gear = np.nan_to_num(r["gear"], nan=0).astype(int)
        k = r["kind"]
        self.n_ = {KINDS[j]: int((k == j).sum()) for j in KINDS}
        trac = k == TRACTION
        gears = [int(g) for g in np.unique(gear[trac])
                 if mult[trac & (gear == g)].sum() >= self.min_gear_samples]
        scale_of = dict(start.gear_scale_) if start is not None else {}
        eta = start.eta_ if start is not None else self.eta_assumed
        scales = dict(start.scales_) if start is not None else {"wheel": 1.0, "idle": 1.0}
        graded = bool(np.any(r["sin_reg"][k != IDLE]))
        estimate_eta = bool(s["mass_known"]) and graded
        robust = None
        for _ in range(self.iterations):
            scale = per_gear(gear, scale_of, 1.0)
            y, x = self._design(r, eta, scale, r["sin_reg"])
            z = None if r["sin_inst"] is None else self._design(r, eta, scale, r["sin_inst"])[1]
            sd = np.where(k == IDLE, scales["idle"], scales["wheel"])
            coef, robust = self._solve(y / sd, x / sd[:, None],
                                       None if z is None else z / sd[:, None], mult, robust,
                                       graded, eta)
            resid = y - x @ coef
            scales = {"wheel": _mad(resid[k != IDLE], mult[k != IDLE]),
                      "idle": _mad(resid[k == IDLE], mult[k == IDLE])}
            if estimate_eta and coef[1] > 0:
                eta = float(1.0 / coef[1])
            scale_of = self._gear_scales(r, coef, gear, gears, mult * robust, scale_of)
        self.coef_, self.weights_, self.scales_ = coef, robust, scales
        self.gear_scale_ = {int(g): float(v) for g, v in sorted(scale_of.items())}
        self.eta_, self.eta_estimated_ = eta, estimate_eta
        self.mass_known_ = bool(s["mass_known"])
        self.residual_ = np.full(len(s["kind"]), np.nan)
        self.residual_[use] = resid
        self.used_, self.kind_used_ = use, k
        return self

    def _bounds(self, p: int, eta: float, keep: np.ndarray):
        """Bounds of the coefficients: B/η and C/η within ``road_bounds``, the rest free."""
        if self.road_bounds is None:
            return None
        lo, hi = np.full(p, -np.inf), np.full(p, np.inf)
        (b_lo, b_hi), (c_lo, c_hi) = self.road_bounds
        lo[3], hi[3], lo[4], hi[4] = b_lo / eta, b_hi / eta, c_lo / eta, c_hi / eta
        return lo[keep], hi[keep]

    def _solve(self, y, x, z, mult, robust, graded: bool, eta: float):
        """:func:`irls`; on a level road (no grade) without the grade column, whose
        coefficient 1/η is then the assumed one (its term is 0 anyway)."""
        keep = np.arange(x.shape[1]) != 1 if not graded else np.ones(x.shape[1], bool)
        coef, robust = irls(y, x[:, keep], None if z is None else z[:, keep], mult, robust,
                            bounds=self._bounds(x.shape[1], eta, keep))
        return (coef if graded else np.insert(coef, 1, 1.0 / self.eta_assumed)), robust

    def _gear_scales(self, r: dict, coef: np.ndarray, gear: np.ndarray, gears: list,
                     weight: np.ndarray, old: dict) -> dict:
        """s_g of each gear with enough traction rows: the weighted slope through the origin
        of T_b q − H q on the wheel terms c·X (the grade from the instrument where there is
        one), normalised to a weighted mean of 1 over the traction rows."""
        k = r["kind"]
        grade = r["sin_reg"] if r["sin_inst"] is None else r["sin_inst"]
        _, x = self._design(r, 1.0, np.ones(len(k)), grade)
        wheel_terms = x[:, :5] @ coef[:5]
        y = np.nan_to_num(r["torque"] * r["q"]) - x[:, 5:] @ coef[5:]
        new = {}
        for g in gears:
            sel = (k == TRACTION) & (gear == g)
            den = float(np.sum(weight[sel] * wheel_terms[sel] ** 2))
            if den > 0:
                new[g] = float(np.sum(weight[sel] * wheel_terms[sel] * y[sel]) / den)
        trac = (k == TRACTION) & np.isin(gear, list(new))
        if not new or not np.sum(weight[trac]) > 0:
            return old
        mean = float(np.sum(weight[trac] * np.array([new[int(g)] for g in gear[trac]]))
                     / np.sum(weight[trac]))
        return {g: v / mean for g, v in new.items()}

    # ---- what the coefficients mean
    def eta_gear(self) -> dict[int, float]:
        """η_g = η / s_g of each gear with its own factor."""
        return {g: self.eta_ / v for g, v in self.gear_scale_.items()}

    def mass_kg(self) -> float | None:
        """m = c₁ η when the mass was a coefficient (None when VW gave it)."""
        return None if self.mass_known_ else float(self.coef_[1] * self.eta_)

    def rotating_mass_factor(self) -> float:
        """e = c₀ / c₁ − 1."""
        return float(self.coef_[0] / self.coef_[1] - 1.0)

    def road_load_abc(self) -> np.ndarray:
        """(A N, B N s/m, C N s²/m²) of R(v) = A + B v + C v²."""
        return np.asarray(self.coef_[2:5]) * self.eta_

    def road_force_n(self, speed_m_per_s) -> np.ndarray:
        """R(v) on a level road, N."""
        a, b, c = self.road_load_abc()
        v = np.asarray(speed_m_per_s, float)
        return a + b * v + c * v * v

    def crank_load_nm(self, speed_rpm) -> np.ndarray:
        """H(n), N m at the crank (with a cycling load off)."""
        n = np.atleast_1d(np.asarray(speed_rpm, float))
        k = len(self.exponents)
        return crank_basis(n / 1000.0, self.exponents) @ np.asarray(self.coef_[5:5 + k])

    def cycling_step_nm(self) -> float | None:
        """The cycling load's torque when on, N m (None without one)."""
        extra = self.coef_[5 + len(self.exponents):]
        return float(extra[0]) if len(extra) else None

    def residual_of(self, s: dict) -> np.ndarray:
        """T_b q − the fit's wheel and crank terms (without a cycling load) on the rows of
        another set of samples ``s`` (e.g. over a shorter window), N (idle rows N m)."""
        use = s["kind"] >= 0
        r = self._rows(dict(s, cycling=None), use)
        gear = np.nan_to_num(r["gear"], nan=0).astype(int)
        scale = per_gear(gear, self.gear_scale_, 1.0)
        y, x = self._design(r, self.eta_, scale, r["sin_reg"])
        out = np.full(len(s["kind"]), np.nan)
        out[use] = y - x @ self.coef_[:x.shape[1]]
        return out

    def outlier_share(self) -> dict[str, float]:
        """Share of each kind's rows the biweight weighs below ½ (a cycling load shows)."""
        k = self.kind_used_
        return {KINDS[j]: float(np.mean(self.weights_[k == j] < 0.5)) if (k == j).any() else 0.0
                for j in KINDS}


def _mad(resid: np.ndarray, weight: np.ndarray) -> float:
    """Robust scale 1.4826 × the weighted median |r| (rows counted by their multiplicity);
    1 without rows."""
    if not len(resid):
        return 1.0
    order = np.argsort(np.abs(resid))
    cum = np.cumsum(weight[order])
    med = float(np.abs(resid[order])[min(np.searchsorted(cum, cum[-1] / 2), len(cum) - 1)])
    return max(1.4826 * med, 1e-9)


def weighted_2sls(y: np.ndarray, x: np.ndarray, z: np.ndarray | None, w: np.ndarray,
                  bounds: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Weighted two-stage least squares (least squares without ``z``) on RMS-scaled
    columns: x̂ = z (zᵀWz)⁻¹ zᵀW x, c = (x̂ᵀW x)⁻¹ x̂ᵀW y; with ``bounds`` (low, high per
    coefficient) the second stage is bounded least squares
    (:func:`scipy.optimize.lsq_linear`)."""
    scale = np.sqrt(np.mean(x * x, axis=0))
    scale = np.where(scale > 0, scale, 1.0)
    xs = x / scale
    xhat = xs
    if z is not None:
        zs = z / scale
        zw = zs * w[:, None]
        xhat = zs @ np.linalg.lstsq(zw.T @ zs, zw.T @ xs, rcond=None)[0]
    xhw = xhat * w[:, None]
    coef = np.linalg.lstsq(xhw.T @ xs, xhw.T @ y, rcond=None)[0] / scale
    if bounds is None or np.all((coef >= bounds[0]) & (coef <= bounds[1])):
        return coef
    from scipy.optimize import lsq_linear

    root = np.sqrt(w)
    res = lsq_linear(xhat * root[:, None], y * root, bounds=(bounds[0] * scale, bounds[1] * scale))
    return res.x / scale


def irls(y: np.ndarray, x: np.ndarray, z: np.ndarray | None, mult: np.ndarray,
         weights: np.ndarray | None = None, iterations: int = 30, tol: float = 1e-6,
         bounds: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Robust (Tukey biweight, statsmodels' :class:`~statsmodels.robust.norms.TukeyBiweight`)
    two-stage least squares by iteratively reweighted least squares: weights ψ(u)/u of the
    structural residuals u = (y − x c)/σ̂ (σ̂ = 1.4826 MAD), the first stage refitted with
    each weight set (``z`` None: least squares). ``mult``: each row's multiplicity
    (bootstrap); ``weights``: where to start; ``bounds`` of the coefficients. Returns
    (coefficients, robust weights)."""
    from statsmodels.robust.norms import TukeyBiweight

    norm = TukeyBiweight(TUKEY_C)
    w = np.ones(len(y)) if weights is None else np.asarray(weights, float)
    coef = None
    for _ in range(iterations):
        new = weighted_2sls(y, x, z, w * mult, bounds)
        resid = y - x @ new
        w = norm.weights(resid / _mad(resid, mult))
        done = coef is not None and np.all(np.abs(new - coef) <= tol * (1 + np.abs(coef)))
        coef = new
        if done:
            break
    return coef, w


# ---------------------------------------------------------------------------- intervals
def block_multiplicities(t: np.ndarray, block_s: float, draws: int, seed: int):
    """Per draw, how often each sample counts: whole time blocks of ``block_s`` resampled
    with replacement (Carlstein 1986)."""
    block = np.floor((t - t[0]) / block_s).astype(int)
    n = int(block.max()) + 1
    rng = np.random.default_rng(seed)
    for _ in range(int(draws)):
        yield np.bincount(rng.integers(0, n, n), minlength=n)[block]


def bootstrap(fit: StructuralFit, s: dict, figures, cfg: dict) -> np.ndarray:
    """``figures(fit) -> 1-D array`` on ``bootstrap_draws`` block-bootstrap refits (each
    started from ``fit``, ``bootstrap_iterations`` alternations); one row per draw."""
    rows = []
    for mult in block_multiplicities(s["t"], cfg["ci_block_s"], cfg["bootstrap_draws"],
                                     cfg["bootstrap_seed"]):
        draw = StructuralFit(fit.exponents, fit.min_gear_samples, fit.eta_assumed,
                             int(cfg["bootstrap_iterations"]), fit.road_bounds
                             ).fit(s, mult, start=fit)
        rows.append(figures(draw))
    return np.array(rows)


# ---------------------------------------------------------------------------- a cycling load
def two_level_split(x: np.ndarray, min_share: float) -> tuple[float, float, float] | None:
    """(low level, high level, share of the high one) of a 1-D sample that falls into two
    groups (2-means: the split minimising the within-group squares), or None when the
    smaller group holds less than ``min_share``."""
    x = np.sort(np.asarray(x, float)[np.isfinite(x)])
    if len(x) < 20:
        return None
    c = np.cumsum(x)
    c2 = np.cumsum(x * x)
    n = len(x)
    k = np.arange(1, n)
    left = c2[:-1] - c[:-1] ** 2 / k
    right = (c2[-1] - c2[:-1]) - (c[-1] - c[:-1]) ** 2 / (n - k)
    j = int(np.argmin(left + right)) + 1
    share = (n - j) / n
    if min(share, 1 - share) < min_share:
        return None
    return float(np.median(x[:j])), float(np.median(x[j:])), float(share)


def viterbi_on_off(t: np.ndarray, used: np.ndarray, resid: np.ndarray, sigma: np.ndarray,
                   step: float, dwell_s: float, cap: float = 3.0) -> np.ndarray:
    """The on/off state (0/1) of a crank load of ``step`` N m at every sample, by the
    Viterbi path of a two-state hidden Markov model (Rabiner, Proc. IEEE 77, 1989): the
    crank-torque residual ``resid`` (N m, where ``used``) is N(0, σ²) off and N(step, σ²)
    on, each term capped at ``cap`` σ (an outlier does not switch the state alone); a switch
    costs log(dwell_s/dt), the log-odds of leaving a state held ``dwell_s`` on average.
    Samples without a row only carry the state."""
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.1
    switch = float(np.log(max(dwell_s / dt, 1.0)))
    u = np.where(used, resid / sigma, 0.0)
    d = np.where(used, step / sigma, 0.0)
    cost_off = np.minimum(u * u, cap * cap) / 2
    cost_on = np.minimum((u - d) ** 2, cap * cap) / 2
    n = len(t)
    back = np.zeros((n, 2), bool)  # came from the other state
    c0, c1 = float(cost_off[0]), float(cost_on[0])
    for i in range(1, n):
        stay0, from1 = c0, c1 + switch
        stay1, from0 = c1, c0 + switch
        back[i, 0], back[i, 1] = from1 < stay0, from0 < stay1
        c0 = min(stay0, from1) + float(cost_off[i])
        c1 = min(stay1, from0) + float(cost_on[i])
    state = np.zeros(n, np.int8)
    state[-1] = 1 if c1 < c0 else 0
    for i in range(n - 1, 0, -1):
        s = state[i]
        state[i - 1] = 1 - s if back[i, s] else s
    return state


def cycling_load(fit: StructuralFit, short: dict, cfg: dict) -> dict:
    """Whether a crank load switches on and off (an A/C clutch, a fan clutch, an air
    compressor) and when. On the rows of ``short`` (the samples over ``idle_window_s``,
    where a switch is a sharp step) the residual of ``fit`` as crank torque (wheel rows
    over q): when the idle rows' fall into two levels (:func:`two_level_split`, the smaller
    holding at least ``cycling_min_share``) at least ``cycling_min_step_nm`` and
    ``cycling_min_separation`` within-level scales apart, the state at every sample is the
    Viterbi path (:func:`viterbi_on_off`) of all engine rows. {"state": 0/1 per sample or
    None, figures}."""
    res = fit.residual_of(short)
    k = short["kind"]
    idle, wheel = k == IDLE, (k == TRACTION) | (k == DRAG)
    q = np.where(wheel, short["q"], 1.0)
    crank = np.where(idle | wheel, res / q, np.nan)
    split = two_level_split(crank[idle], cfg["cycling_min_share"])
    if split is None:
        return {"state": None, "why": "the idle crank torque shows one level"}
    low, high, share = split
    step = high - low
    # each row's distance to the nearer level: the scale within a level, mixture or not
    dev = np.minimum(np.abs(crank - low), np.abs(crank - high))
    spread = _mad(dev[idle], np.ones(int(idle.sum())))
    if step < cfg["cycling_min_step_nm"] or step < cfg["cycling_min_separation"] * spread:
        return {"state": None, "why": f"two idle levels {step:.1f} N m apart, within "
                f"{cfg['cycling_min_step_nm']:g} N m or {cfg['cycling_min_separation']:g} × "
                f"their scale {spread:.1f} N m"}
    wheel_n = _mad(dev[wheel] * q[wheel], np.ones(int(wheel.sum()))) if wheel.any() else 1.0
    sigma = np.where(idle, spread, wheel_n / q)
    used = np.isfinite(crank)
    state = viterbi_on_off(short["t"], used, np.nan_to_num(crank) - low,
                           np.maximum(np.nan_to_num(sigma, nan=1.0), 1e-6), step,
                           cfg["cycling_dwell_s"])
    return {"state": state, "idle_levels_nm": [low, high], "idle_on_share": share,
            "idle_level_scale_nm": spread,
            "on_share": float(state[used].mean()) if used.any() else 0.0}


def cycling_column(state: np.ndarray, s: dict) -> np.ndarray:
    """The cycling load's regressor: the share of each row's window the load is on (the
    row's torque is a window mean too; idle rows over the idle window)."""
    z = np.asarray(state, float)
    return np.where(s["kind"] == IDLE, centred_mean(z, s["window_idle"]),
                    centred_mean(z, s["window"]))


def fit_structure(s: dict, cfg: dict, eta_assumed: float, road_bounds: tuple | None = None,
                  short: dict | None = None) -> tuple[StructuralFit, dict]:
    """The structural fit (:class:`StructuralFit`, settings of ``cfg``, ``road_bounds`` of
    B and C), with a cycling crank load's state found on ``short`` (the same samples over
    ``idle_window_s``) and put in as a column when the idle rows show one
    (:func:`cycling_load`; ``cycling_rounds`` of state and refit). Returns the fit and what
    was found of the cycling load."""
    make = lambda: StructuralFit(tuple(cfg["crank_load_exponents"]),  # noqa: E731
                                 int(cfg["min_gear_samples"]), eta_assumed,
                                 int(cfg["iterations"]), road_bounds)
    s = dict(s, cycling=None)
    fit = make().fit(s)
    found = {"state": None, "why": "not looked for (cycling_rounds = 0)"}
    for _ in range(int(cfg["cycling_rounds"]) if short is not None else 0):
        found = cycling_load(fit, short, cfg)
        if found["state"] is None:
            break
        s = dict(s, cycling=cycling_column(found["state"], s), cycling_state=found["state"])
        fit = make().fit(s)
    fit.samples_ = s
    return fit, found


# ---------------------------------------------------------------------------- the mass
def segment_masses(fit: StructuralFit, s: dict, segment: np.ndarray, min_rows: int
                   ) -> list[dict]:
    """Each stop-to-stop segment's mass when the mass was a coefficient: the segment's
    traction rows' mass-proportional terms s_g (c₀ a + c₁ g sin θ) scaled to fit
    T_b q less the other terms (robust weights), × the drive's mass; with its standard
    error from the scatter."""
    use = fit.used_
    r = fit._rows(s, use)
    gear = np.nan_to_num(r["gear"], nan=0).astype(int)
    scale = per_gear(gear, fit.gear_scale_, 1.0)
    y, x = fit._design(r, fit.eta_, scale, r["sin_reg"])
    part = x[:, :2] @ fit.coef_[:2]
    rest = y - x[:, 2:] @ fit.coef_[2:]
    seg, w, trac = segment[use], fit.weights_, r["kind"] == TRACTION
    m, rows = fit.mass_kg(), []
    for k in np.unique(seg[trac]):
        sel = trac & (seg == k) & (w > 0)
        if sel.sum() < min_rows:
            continue
        sxx = float(np.sum(w[sel] * part[sel] ** 2))
        ratio = float(np.sum(w[sel] * part[sel] * rest[sel]) / sxx)
        scatter = float(np.sqrt(np.sum(w[sel] * (rest[sel] - ratio * part[sel]) ** 2)
                                / max(np.sum(w[sel]) - 1, 1)))
        rows.append({"segment": int(k), "start_s": float(s["t"][segment == k][0]),
                     "end_s": float(s["t"][segment == k][-1]), "mass_kg": m * ratio,
                     "std_error_kg": m * scatter / np.sqrt(sxx), "n": int(sel.sum())})
    return rows
