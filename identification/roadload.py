"""Road load of the recorded bus: mass, rolling resistance f, k, w, drag, rotating mass e and
driveline efficiency η, identified where a hidden engine-side load cannot bias them.

Road-load equation (seed 002, Eq. 1; :mod:`simulation.roadload`)::

    F_res = m g sin(atan G) + ½ ρ Cd A v² + m g (f + k v + w v²) + (1 + e) m a

* **mass** — VW axle weights (SPN 582 by axle SPN 928) per stop-to-stop segment when the
  bus sends them (:func:`identification.driveline.mass`); otherwise a coefficient of the
  force balance below (m/η and m(1 + e)/η), and each segment's mass from its own rows.
* **the force balance** (``estimator = "force_balance"``, the default;
  :mod:`identification.roadload_structure`) — the wheel force from the brake torque
  (SPN 513 − friction curve − SPN 2978) × SPN 544 × gear × axle / r with the lockup closed,
  the engine-side load the controller does not report as a torque H(n) at the crank
  (standstill in neutral, gears at one road speed), fuel-cut and neutral coasting rows,
  the grade of the VDS pitch or the DEM: R(v) = A + B v + C v² → f = A/(m g),
  k = B/(m g), w = (C − ½ ρ Cd A)/(m g) with Cd·A held at the assumed value (w and Cd·A
  both multiply v²: they never separate), e and η (per gear) with block-bootstrap
  intervals. Written into bus.toml as identified.
* **cumulative-fuel check** — seed 002 §2.3's criterion as the validation: busmap's bus
  model (:func:`simulation.vehicle.simulate`, backward on the recorded trace, the bus of
  ``OUT/bus.toml``) burns what the bus burnt (LFE SPN 183) with the assumed values, with
  the identified ones, and with the identified crank load added
  (:func:`identification.roadload_fuel.fuel_check`). With ``estimator =
  "cumulative_fuel"`` the road load is fitted to it instead, as before (it puts every
  unexplained joule — a hidden fan — into f, k, w).
* **coasting check** — samples without fuel (SPN 513 at most ``fuel_cut_torque_pct``)
  and without the service brake, in neutral or with the lockup closed (so the engine's
  drag at the wheels is known from SPN 514): R(v) = F_w − (1 + e) m a − m g sin θ,
  compared per speed bin with the identified R(v).

The check drives the bus model, so this module, like the gap workflow of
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
from identification.roadload_fuel import (CumulativeFuelFit, fuel_check,  # noqa: F401
                                          fuel_fit_part, plot_fuel, plot_fuel_check,
                                          rejection, truncated_step)
from identification.roadload_structure import (G_M_PER_S2, KINDS, KIND_TEXT, KMH_PER_MS,
                                               SCALE_SPEED_M_PER_S, bootstrap, fit_structure,
                                               grade_candidates, road_load_force_n, samples,
                                               segment_masses, with_grade)

ESTIMATORS = ("force_balance", "cumulative_fuel")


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
    says whether its elevation came from a DEM or the GPS altitude), tan(VDS pitch), level.
    The grade the bus model is driven with in the fuel check."""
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


def road_grade_on(time_s: np.ndarray, road: pl.DataFrame | None) -> np.ndarray | None:
    """road.parquet's grade at ``time_s`` (None without it)."""
    if road is None:
        return None
    rt, rg = col(road, "time_s"), col(road, "grade")
    ok = np.isfinite(rt) & np.isfinite(rg)
    return np.interp(time_s, rt[ok], rg[ok]) if ok.sum() >= 2 else None


# ---------------------------------------------------------------------------- wheel force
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
    """(``estimator = "cumulative_fuel"`` only.) Mass and R(v) = A + B v + C v² from
    F_w = m ((1 + e) a + g sin θ) + R(v) with the bus file's efficiencies and e (least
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
    neutral or locked (engine drag known), per speed bin beside ``model.predict(v)``."""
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
                      "engine drag from SPN 514; neutral: F_w = 0), median per speed bin "
                      "(fuel_fit_n: the identified R(v) there)"}


# ---------------------------------------------------------------------------- the estimate
class RoadLoad:
    """The identified R(v) as the coasting check and the plots read it (``predict``)."""

    def __init__(self, abc, draws_abc: np.ndarray | None = None):
        self.abc = np.asarray(abc, float)
        self.draws = draws_abc

    def predict(self, speed_m_per_s) -> np.ndarray:
        a, b, c = self.abc
        v = np.asarray(speed_m_per_s, float)
        return a + b * v + c * v * v

    def band(self, speed_m_per_s, z: float) -> np.ndarray:
        """± z robust bootstrap standard errors of R(v), N."""
        v = np.atleast_1d(np.asarray(speed_m_per_s, float))
        if self.draws is None:
            return np.zeros(len(v))
        r = self.draws[:, :1] + self.draws[:, 1:2] * v + self.draws[:, 2:3] * v * v
        return z * robust_sd(r)


def robust_sd(draws: np.ndarray) -> np.ndarray:
    """Standard deviation of bootstrap draws per column from their interquartile range
    (IQR / 1.349): a draw whose refit ran away does not widen every interval."""
    q1, q3 = np.nanpercentile(draws, [25, 75], axis=0)
    return (q3 - q1) / 1.349


def vw_mass_per_sample(df: pl.DataFrame, cfg: dict) -> tuple[np.ndarray | None, dict | None]:
    """VW's mass at every sample (its stop-to-stop segment's median, the drive's median
    where a segment has none) and the mass document; (None, None) without VW."""
    doc = vw_mass(df, cfg)
    if doc is None:
        return None, None
    t, v = col(df, "time_s"), np.nan_to_num(col(df, "vehicle_speed_m_per_s"))
    seg = stop_segments(t, v, cfg["stop_speed_m_per_s"], cfg["min_stop_s"])
    of = {r["segment"]: r["mass_kg"] for r in doc["per_segment"]}
    return np.array([of.get(int(k), doc["median"]) for k in seg]), doc


def assumed_bus(bus, assumed: dict):
    """The bus with pipeline.toml's assumed road load, e and efficiencies (what bus.toml
    holds before this stage; a rerun must not take its own earlier values for them)."""
    road = dataclasses.replace(bus.road, f=float(assumed["rolling_resistance_f"]),
                               k_s_per_m=float(assumed["k_s_per_m"]),
                               w_s2_per_m2=float(assumed["w_s2_per_m2"]),
                               rotating_mass_factor=float(assumed["rotating_mass_factor"]))
    gearbox = dataclasses.replace(
        bus.gearbox, efficiencies=tuple(float(assumed["gear_efficiency"])
                                        for _ in bus.gearbox.ratios),
        axle_efficiency=float(assumed["axle_efficiency"]))
    return bus.replace(road=road, gearbox=gearbox)


def _eta_assumed(bus) -> float:
    """The bus's driveline efficiency: mean gear efficiency × the axle's."""
    return float(np.mean(bus.gearbox.efficiencies) * bus.gearbox.axle_efficiency)


def road_bounds(bus, mass_kg: float, cfg: dict) -> tuple:
    """Bounds of B (N s/m) and C (N s²/m²) of R(v) from those of k and w
    (``k_min_s_per_m`` … ``w_max_s2_per_m2``) with the held Cd·A."""
    mg = mass_kg * G_M_PER_S2
    aero = 0.5 * bus.ambient.air_density_kg_per_m3 * bus.road.cd * bus.road.frontal_area_m2
    return ((mg * cfg["k_min_s_per_m"], mg * cfg["k_max_s_per_m"]),
            (mg * cfg["w_min_s2_per_m2"] + aero, mg * cfg["w_max_s2_per_m2"] + aero))


def _choose(base: dict, short: dict, candidates: list[dict], cfg: dict, eta: float,
            bounds: tuple | None) -> tuple[dict, object, dict, dict, list[dict]]:
    """The grade whose fit leaves the smallest robust wheel-residual scale: (candidate,
    fit, cycling, samples, every candidate's scale). ``short``: the samples over
    ``idle_window_s``, where a cycling load is looked for."""
    best, tried = None, []
    for cand in candidates:
        s = with_grade(base, cand)
        if (s["kind"] >= 0).sum() < cfg["min_force_samples"]:
            tried.append({"grade": cand["name"], "why": "too few rows with this grade"})
            continue
        fit, cyc = fit_structure(s, cfg, eta, bounds, with_grade(short, cand))
        tried.append({"grade": cand["name"], "residual_scale_n": fit.scales_["wheel"]})
        if best is None or fit.scales_["wheel"] < best[1].scales_["wheel"]:
            best = (cand, fit, cyc, fit.samples_)
    return (*best, tried) if best else (None, None, None, None, tried)


def _level(n: int) -> dict:
    return {"name": "level", "regressor": np.zeros(n), "instrument": None, "figures": {},
            "description": "none: a level road (no VDS pitch, no road.parquet): η not "
                           "identified, held at the bus file's"}


def structural_estimate(df: pl.DataFrame, bus, road_grade, road_kind, cfg: dict
                        ) -> dict | None:
    """The force balance (:mod:`identification.roadload_structure`) on the drive (``bus``:
    ratios, wheel, and the efficiencies η is held at without VW): the fit, its bootstrap
    draws and what the JSON needs; None with too few rows."""
    mass, vw = vw_mass_per_sample(df, cfg)
    candidates = grade_candidates(df, road_grade, road_kind, cfg)
    if not candidates and mass is None:  # level and no VW: m not told from (1 + e)
        mass = np.full(df.height, float(bus.road.mass_kg))
    base = samples(df, bus, mass, cfg)
    short = samples(df, bus, mass, {**cfg, "window_s": cfg["idle_window_s"]})
    m = float(np.nanmedian(mass)) if mass is not None else float(bus.road.mass_kg)
    bounds = road_bounds(bus, m, cfg) if cfg["bound_road_load"] else None
    cand, fit, cyc, s, tried = _choose(base, short, candidates or [_level(df.height)], cfg,
                                       _eta_assumed(bus), bounds)
    if fit is None:
        return None
    names, figures = _figure_names(fit, cfg)
    draws = bootstrap(fit, s, figures, cfg) if cfg["bootstrap_draws"] else None
    return {"fit": fit, "samples": s, "grade": cand, "cycling": cyc, "tried": tried,
            "names": names, "values": figures(fit), "draws": draws, "vw": vw,
            "mass_mean_kg": float(np.nanmean(s["mass"][s["kind"] == 0])) if s["mass_known"]
            else None}


def _figure_names(fit, cfg: dict):
    """Names of the figures drawn per bootstrap draw and the function that gives them."""
    speeds = np.asarray(cfg["report_speeds_km_per_h"], float) / KMH_PER_MS
    rpm = np.asarray(cfg["crank_load_report_rpm"], float)
    gears = sorted(fit.gear_scale_)
    names = (["eta", "e", "a_n", "b_n_s_per_m", "c_n_s2_per_m2", "mass_kg"]
             + [f"force_{v:g}" for v in cfg["report_speeds_km_per_h"]]
             + [f"crank_{n:g}" for n in rpm] + [f"eta_gear_{g}" for g in gears])

    def figures(f) -> np.ndarray:
        m = f.mass_kg()
        return np.r_[f.eta_, f.rotating_mass_factor(), f.road_load_abc(),
                     np.nan if m is None else m, f.road_force_n(speeds), f.crank_load_nm(rpm),
                     [f.eta_gear().get(g, np.nan) for g in gears]]
    return names, figures


# ---------------------------------------------------------------------------- its document
class Figures:
    """The estimate's figures by name: the drive's value, the bootstrap draws, intervals."""

    def __init__(self, names: list[str], values: np.ndarray, draws: np.ndarray | None,
                 z: float):
        self.at = {n: i for i, n in enumerate(names)}
        self.values, self.draws_, self.z = values, draws, z

    def __call__(self, name: str) -> float:
        return float(self.values[self.at[name]])

    def draws(self, name: str) -> np.ndarray | None:
        return None if self.draws_ is None else self.draws_[:, self.at[name]]

    def interval(self, name: str, known: bool = True) -> tuple[list[float], float | None]:
        """[low, high] ± z robust bootstrap standard errors, and that error (a point
        interval without draws or when ``known`` is False: held, not estimated)."""
        value, draws = self(name), self.draws(name) if known else None
        if draws is None or not np.isfinite(draws).any():
            return [value, value], None
        sd = float(robust_sd(draws[:, None])[0])
        return [value - self.z * sd, value + self.z * sd], sd


def with_rolling_coefficients(est: dict, bus) -> None:
    """Add f, k, w (of A, B, C with the mass and the held Cd·A) to the estimate's figures
    and draws, in place; ``est["mass_kg"]`` the mass they use."""
    at = {n: i for i, n in enumerate(est["names"])}
    rho = bus.ambient.air_density_kg_per_m3
    cda = bus.road.cd * bus.road.frontal_area_m2

    def fkw(row):
        mass = est["mass_mean_kg"] or row[at["mass_kg"]]
        mg = mass * G_M_PER_S2
        return [row[at["a_n"]] / mg, row[at["b_n_s_per_m"]] / mg,
                (row[at["c_n_s2_per_m2"]] - 0.5 * rho * cda) / mg]
    est["names"] = est["names"] + ["f", "k_s_per_m", "w_s2_per_m2"]
    est["values"] = np.r_[est["values"], fkw(est["values"])]
    if est["draws"] is not None:
        est["draws"] = np.column_stack([est["draws"], [fkw(r) for r in est["draws"]]])
    est.update(mass_kg=est["mass_mean_kg"] or est["fit"].mass_kg(), cd_a_m2=cda, rho=rho)


def structure_part(est: dict, bus, cfg: dict) -> dict:
    """``identified.road_load`` and the keys beside it (road_load_force_n,
    cannot_tell_apart) of the force-balance estimate."""
    from scipy import stats

    fit = est["fit"]
    with_rolling_coefficients(est, bus)
    fig = Figures(est["names"], est["values"], est["draws"],
                  float(stats.norm.ppf(0.5 + cfg["confidence"] / 2)))
    names = ("f", "k_s_per_m", "w_s2_per_m2", "rotating_mass_factor", "driveline_efficiency")
    keys = dict(zip(names, ("f", "k_s_per_m", "w_s2_per_m2", "e", "eta")))
    ci, se = {}, {}
    for name in names:
        ci[name], se[name] = fig.interval(keys[name], name != "driveline_efficiency"
                                          or fit.eta_estimated_)
    fkw = est["draws"][:, -3:] if est["draws"] is not None else None
    rank, cond, held = _rank(fkw, cfg["determined_sd"])
    part = {
        "method": "force balance at the wheels and the crank (identification/"
                  "roadload_structure.py): locked traction, fuel cut and neutral coasting rows "
                  "T_b q = s_g/η·[m(1+e)a + m g sin θ + A + B v + C v²] + H(n) q, idle rows "
                  "T_b = H(n); robust (Tukey biweight) least squares",
        **{name: fig(keys[name]) for name in names},
        **{k: fig(k) for k in ("a_n", "b_n_s_per_m", "c_n_s2_per_m2")},
        "driveline_efficiency_identified": bool(fit.eta_estimated_),
        "driveline_efficiency_per_gear": {
            str(g): {"value": fig(f"eta_gear_{g}"), "ci": fig.interval(f"eta_gear_{g}")[0]}
            for g in fit.gear_scale_} if fit.eta_estimated_ else {},
        "ci": ci, "std_error": se, "confidence": cfg["confidence"],
        "correlation": _correlation(fkw), "rank": rank, "condition_number": cond,
        "held_directions": held, "mass_kg_used": est["mass_kg"], "cd_a_m2_held": est["cd_a_m2"],
        "air_density_kg_per_m3": est["rho"], "grade": _grade_part(est),
        "rows": {KINDS[k]: {"n": fit.n_[KINDS[k]], "what": KIND_TEXT[KINDS[k]],
                            "outlier_share": fit.outlier_share()[KINDS[k]]} for k in KINDS},
        "gear_factors": {str(g): v for g, v in fit.gear_scale_.items()},
        "residual_scale": {"wheel_n": fit.scales_["wheel"], "idle_nm": fit.scales_["idle"]},
        "window_s": cfg["window_s"], "crank_load": _crank_part(est, fig, cfg),
        "bootstrap": {"draws": 0 if est["draws"] is None else len(est["draws"]),
                      "block_s": cfg["ci_block_s"], "iterations": cfg["bootstrap_iterations"],
                      "method": "time blocks resampled with replacement, the fit redone from "
                                "the drive's; normal intervals of the robust standard error "
                                "(IQR/1.349) of the draws"}}
    forces = [{"speed_km_per_h": float(kmh), "force_n": fig(f"force_{kmh:g}"),
               "ci_n": fig.interval(f"force_{kmh:g}")[0]} for kmh in cfg["report_speeds_km_per_h"]]
    return {"road_load": part, "road_load_force_n": forces,
            "cannot_tell_apart": cannot_tell_apart(part, est, cfg)}


def _grade_part(est: dict) -> dict:
    return {"source": est["grade"]["name"], "description": est["grade"]["description"],
            **est["grade"]["figures"], "candidates": est["tried"],
            "chosen_by": "smallest robust residual scale of the wheel rows (the grade error "
                         "enters it as m g × error)"}


def _crank_part(est: dict, fig: Figures, cfg: dict) -> dict:
    fit, cyc, s = est["fit"], est["cycling"], est["samples"]
    rows = [{"speed_rpm": float(n), "torque_nm": fig(f"crank_{n:g}"),
             "ci_nm": fig.interval(f"crank_{n:g}")[0]} for n in cfg["crank_load_report_rpm"]]
    k = len(fit.exponents)
    idle = s["kind"] == 3
    out = {"what": "torque at the crank the engine controller does not report (SPN 513 holds "
                   "it, SPN 514/2978 do not): H(n) = Σ h_k (n/1000 rpm)^k",
           "exponents": list(fit.exponents), "coefficients_nm": fit.coef_[5:5 + k].tolist(),
           "at_speed": rows,
           "idle_torque_nm": float(np.median(s["torque"][idle])) if idle.any() else None,
           "idle_source": "(SPN 513 − friction curve − SPN 2978) × SPN 544, standing in "
                          "neutral"}
    step = fit.cycling_step_nm()
    out["cycling"] = ({"found": True, "torque_on_nm": step, "on_share": cyc["on_share"],
                       "idle_levels_nm": cyc["idle_levels_nm"],
                       "method": "two levels of the idle crank torque; the state along the "
                                 "drive the Viterbi path of a two-state hidden Markov model of "
                                 "every engine row's crank-torque residual"}
                      if step is not None else {"found": False, "why": cyc.get("why")})
    return out


def _correlation(draws: np.ndarray | None) -> list:
    if draws is None or len(draws) < 3:
        return np.eye(3).tolist()
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.corrcoef(draws[np.all(np.isfinite(draws), axis=1)].T)
    c = np.nan_to_num(c)
    np.fill_diagonal(c, 1.0)
    return c.tolist()


def _rank(draws: np.ndarray | None, determined_sd: float) -> tuple[int, float, list]:
    """How many combinations of (f, k·10 m/s, w·(10 m/s)²) the drive determines: the
    directions of the draws' covariance whose standard deviation is at most
    ``determined_sd`` (in the rolling coefficient's units); its condition number; the
    others as unit vectors."""
    if draws is None or len(draws) < 4:
        return 3, float("nan"), []
    x = draws[np.all(np.isfinite(draws), axis=1)] * np.array(
        [1.0, SCALE_SPEED_M_PER_S, SCALE_SPEED_M_PER_S ** 2])
    if len(x) < 4:  # the refits failed (too short a drive): nothing is determined
        return 0, float("nan"), np.eye(3).tolist()
    q1, q3 = np.percentile(x, [25, 75], axis=0)
    keep = np.all((x >= q1 - 3 * (q3 - q1)) & (x <= q3 + 3 * (q3 - q1)), axis=1)
    lam, vec = np.linalg.eigh(np.cov(x[keep].T))
    lam = np.clip(lam, 1e-30, None)
    sd = np.sqrt(lam)
    bad = sd > determined_sd
    return (int((~bad).sum()), float(lam.max() / lam.min()),
            [vec[:, i].tolist() for i in np.flatnonzero(bad)])


def cannot_tell_apart(part: dict, est: dict, cfg: dict) -> list[str]:
    """Plain statements of what the drive cannot tell apart."""
    out = ["w and Cd·A cannot be told apart on any drive: both multiply v² (m g w v² and "
           "½ ρ Cd A v²); Cd·A is held at its assumed value and w carries the difference, so "
           "only their sum m g w + ½ ρ Cd A is identified"]
    names = ("f", "k_s_per_m", "w_s2_per_m2")
    corr = np.asarray(part["correlation"])
    for i in range(3):
        for j in range(i + 1, 3):
            if abs(corr[i, j]) > cfg["max_correlation"]:
                out.append(f"{names[i]} and {names[j]} cannot be told apart on this drive "
                           f"(estimate correlation {corr[i, j]:+.3f}, above "
                           f"{cfg['max_correlation']:g}): the road-load force at the speeds "
                           "driven is identified, not each coefficient")
    if part["rank"] < 3:
        held = "; ".join("(" + ", ".join(f"{c:+.2f}" for c in d) + ")"
                         for d in part["held_directions"])
        out.append(f"the drive determines {part['rank']} of the 3 combinations of f, k·10 m/s "
                   f"and w·(10 m/s)² to ±{cfg['determined_sd']:g} (bootstrap standard "
                   f"deviation): along {held} they are not determined")
    if not part["driveline_efficiency_identified"]:
        why = ("without VW (SPN 582) the force balance gives m/η, not m and η"
               if est["vw"] is None else "without a grade (no VDS pitch, no road.parquet)")
        out.append(f"the driveline efficiency η cannot be told on this drive ({why}): held at "
                   f"the bus file's {part['driveline_efficiency']:.4f}")
    if (part["grade"]["source"] == "pitch"
            and part["grade"].get("pitch_acceleration_share") is None):
        out.append("e and a VDS pitch that also reads the acceleration (k a/g, an "
                   "inclinometer) cannot be told apart without a DEM: e is e − k")
    return out


# ---------------------------------------------------------------------------- bus.toml
def update_bus_toml(path: Path, values: dict, provenance: dict[str, str],
                    section: str = "vehicle") -> None:
    """Set ``[section]`` keys (numbers or lists of numbers) and their ``[provenance]``
    entries in a bus file written by ``busmap maps`` (line edits: the rest of the file
    stays as written)."""
    lines = path.read_text(encoding="utf-8").splitlines()
    here, seen = "", set()
    prefix = section + "."
    for i, line in enumerate(lines):
        head = re.match(r"^\s*\[([^\]]+)\]\s*$", line)
        if head:
            here = head.group(1).strip()
            continue
        m = re.match(r'^\s*("?)([A-Za-z0-9_.]+)\1\s*=', line)
        if not m:
            continue
        key = m.group(2)
        if here == section and key in values:
            lines[i] = f"{key} = {_number(values[key])}"
            seen.add(key)
        elif here == "provenance" and key.startswith(prefix) and key[len(prefix):] in provenance:
            lines[i] = f'"{key}" = "{provenance[key[len(prefix):]]}"'
    absent = sorted(set(values) - seen)
    if absent:
        raise InputError(f"[{section}] has no {', '.join(absent)}: not a bus file of busmap "
                         "maps", path=path)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def _number(value) -> str:
    if isinstance(value, (list, tuple, np.ndarray)):
        return "[" + ", ".join(repr(float(round(float(v), 6))) for v in value) + "]"
    return repr(float(value))


def implausible(part: dict, cfg: dict) -> dict[str, str]:
    """Which identified groups leave their physical ranges (road load, e, η), and how."""
    out = {}
    f, lo, hi = part["f"], cfg["f_min"], cfg["f_max"]
    if not lo <= f <= hi:
        out["road_load"] = f"f = {f:.5f} outside [{lo:g}, {hi:g}]"
    e, (elo, ehi) = part["rotating_mass_factor"], cfg["rotating_mass_factor_bounds"]
    if not elo <= e <= ehi:
        out["rotating_mass_factor"] = (f"e = {e:.3f} outside [{elo:g}, {ehi:g}]" + (
            " (a VDS pitch that reads the acceleration lowers e by its share k)"
            if part["grade"]["source"] == "pitch" else ""))
    eta, (nlo, nhi) = part["driveline_efficiency"], cfg["driveline_efficiency_bounds"]
    gears = [v["value"] for v in part["driveline_efficiency_per_gear"].values()]
    if part["driveline_efficiency_identified"] and not all(
            nlo <= x <= nhi for x in [eta, *gears]):
        out["driveline_efficiency"] = (f"η = {eta:.4f} or a gear's outside [{nlo:g}, {nhi:g}]")
    negative = negative_crank_load(part, cfg["crank_load_min_nm"])
    if negative:
        # An engine-side load absorbs power: below 0 the fit has traded it against the road
        # terms (collinear on a drive whose engine speed follows the road speed), so none of
        # the coupled values is told.
        for key in ("road_load", "rotating_mass_factor", "driveline_efficiency"):
            out[key] = out.get(key, negative)
    return out


def negative_crank_load(part: dict, min_nm: float) -> str | None:
    """Why the crank load H(n) is impossible (its whole interval below ``min_nm`` at a
    reported speed), or None."""
    rows = (part.get("crank_load") or {}).get("at_speed") or []
    low = [r for r in rows if r.get("ci_nm") and r["ci_nm"][1] < min_nm]
    if not low:
        return None
    worst = min(low, key=lambda r: r["torque_nm"])
    return (f"the crank load H(n) is negative, {worst['torque_nm']:.0f} N m at "
            f"{worst['speed_rpm']:.0f} rpm (interval {worst['ci_nm'][0]:.0f} … "
            f"{worst['ci_nm'][1]:.0f}): an engine-side load absorbs power, so the fit traded "
            "it against the road terms")


def _structure_values(part: dict, bus, est: dict, rejected: dict, cfg: dict
                      ) -> dict[str, tuple[dict, dict]]:
    """{section: (values, provenance)} to set in bus.toml from the force balance."""
    pct = f"{cfg['confidence']:.0%} CI"
    rows = ", ".join(f"{k} {v['n']}" for k, v in part["rows"].items() if v["n"])
    cite = (f"identified: roadload.json road_load (force balance: (SPN 513 − friction curve − "
            f"SPN 2978) × SPN 544, ETC2 gear, CCVS speed, grade {part['grade']['source']}; "
            f"rows {rows}; crank load H(n) kept apart")
    vehicle, prov = {}, {}
    if "road_load" not in rejected:
        for key in ("f", "k_s_per_m", "w_s2_per_m2"):
            vehicle[key] = part[key]
            lo, hi = part["ci"][key]
            prov[key] = f"{cite}; {pct} {lo:.4g} … {hi:.4g})"
        prov["w_s2_per_m2"] = (prov["w_s2_per_m2"][:-1]
                               + "; it carries the v² term beyond the held Cd·A)")
        prov["cd"] = ("assumed: pipeline.toml [identification.assumed] cd (w and Cd·A cannot "
                      "be told apart: the v² term the data tell is in w_s2_per_m2)")
        prov["frontal_area_m2"] = ("assumed: pipeline.toml [identification.assumed] "
                                   "frontal_area_m2 (held with cd; see w_s2_per_m2)")
    if "rotating_mass_factor" not in rejected:
        lo, hi = part["ci"]["rotating_mass_factor"]
        vehicle["rotating_mass_factor"] = part["rotating_mass_factor"]
        prov["rotating_mass_factor"] = (f"{cite}; e over the acceleration rows, with the engine's "
                                        f"inertia when locked; {pct} {lo:.3g} … {hi:.3g})")
    if est["vw"] is None and est["fit"].mass_kg() is not None:
        vehicle["mass_kg"] = part["mass_kg_used"]
        prov["mass_kg"] = ("identified: roadload.json mass_kg (force balance: m/η and m(1+e)/η "
                           "as coefficients, no VW; η held at the bus file's)")
    out = {"vehicle": (vehicle, prov)} if vehicle else {}
    if part["driveline_efficiency_identified"] and "driveline_efficiency" not in rejected:
        out["gearbox"] = _efficiencies(part, bus, cite, pct)
    return out


def _efficiencies(part: dict, bus, cite: str, pct: str) -> tuple[dict, dict]:
    """Each gear's efficiency η_g / η_axle (the axle's share assumed), gears without their
    own factor the drive's η; at most 1."""
    axle = bus.gearbox.axle_efficiency
    per = part["driveline_efficiency_per_gear"]
    eta = part["driveline_efficiency"]
    effs = [min(1.0, (per[str(g)]["value"] if str(g) in per else eta) / axle)
            for g in range(1, len(bus.gearbox.ratios) + 1)]
    lo, hi = part["ci"]["driveline_efficiency"]
    own = ", ".join(sorted(per)) or "none"
    return ({"efficiencies": effs},
            {"efficiencies": f"{cite}; η_gear × η_axle from the grade's coefficient, gears "
                             f"{own} their own, the others the drive's η {eta:.4f} ({pct} "
                             f"{lo:.4f} … {hi:.4f}); divided by the assumed axle_efficiency "
                             f"{axle:g}: the drive tells the product)"})


def _write_assumed(bus_toml: Path, assumed: dict, why: str) -> None:
    """Put the assumed f, k, w back (a rerun must not leave an earlier fit standing)."""
    keys = {"f": "rolling_resistance_f", "k_s_per_m": "k_s_per_m", "w_s2_per_m2": "w_s2_per_m2"}
    update_bus_toml(bus_toml, {k: float(assumed[a]) for k, a in keys.items()},
                    {k: f"assumed: pipeline.toml [identification.assumed] {a} (the road-load "
                        f"fit was not taken: {why})" for k, a in keys.items()})


# ---------------------------------------------------------------------------- the check
def identified_bus(bus, part: dict, updates: dict):
    """The bus of bus.toml with the values written into it (for the fuel check)."""
    vehicle = updates.get("vehicle", ({}, {}))[0]
    road = dataclasses.replace(bus.road, **{k: float(v) for k, v in vehicle.items()})
    gearbox = bus.gearbox
    if "gearbox" in updates:
        gearbox = dataclasses.replace(gearbox, efficiencies=tuple(
            updates["gearbox"][0]["efficiencies"]))
    return bus.replace(road=road, gearbox=gearbox)


def crank_load_channel(est: dict, df: pl.DataFrame) -> np.ndarray:
    """The identified crank load's power along the drive, W: H(n) ω (H ≥ 0) plus the
    cycling load's torque × ω where its state is on."""
    fit, s = est["fit"], est["samples"]
    n = col(df, "engine_speed_rpm")
    omega = n * 2 * np.pi / 60
    torque = np.maximum(fit.crank_load_nm(np.nan_to_num(n)), 0.0)
    step = fit.cycling_step_nm()
    if step is not None:
        torque = torque + step * s["cycling_state"]
    return np.where(np.isfinite(n) & (n > 0), torque * omega, 0.0)


def check_part(df, bus, part: dict, updates: dict, est: dict, grade, cfg: dict) -> dict:
    """``identified.fuel_fit``: the cumulative-fuel check of the identified road load (the
    key the seed-002 fit used; its f, k, w, intervals, correlation and rank are the force
    balance's, repeated here for readers of that layout)."""
    from simulation.effects import Effect

    ident = identified_bus(bus, part, updates)
    crank = Effect("identified_crank_load", "cycle_channel",
                   {"channel": "identified_crank_load_power_w"},
                   source="roadload.json road_load.crank_load", known_to_engine=False)
    with_crank = ident.replace(effects=(*ident.effects, crank))
    check = fuel_check(df, {"assumed": bus, "identified": ident, "with_crank_load": with_crank},
                       grade, cfg, {"identified_crank_load_power_w": crank_load_channel(est, df)})
    sim = check["simulated"]
    return {"role": "validation: the bus model with the identified values against the recorded "
                    "cumulative fuel (seed 002 §2.3's criterion as a check, not the estimator)",
            "f": part["f"], "k_s_per_m": part["k_s_per_m"], "w_s2_per_m2": part["w_s2_per_m2"],
            "ci": {k: part["ci"][k] for k in ("f", "k_s_per_m", "w_s2_per_m2")},
            "confidence": part["confidence"], "correlation": part["correlation"],
            "rank": part["rank"], "recorded_fuel_g": check["recorded_fuel_g"],
            "fuel_final_diff_g": sim["identified"]["final_diff_g"],
            "fuel_final_diff_pct": sim["identified"]["final_diff_pct"],
            "fuel_rms_g": sim["identified"]["rms_g"],
            "fuel_final_diff_initial_g": sim["assumed"]["final_diff_g"],
            "fuel_final_diff_with_crank_load_g": sim["with_crank_load"]["final_diff_g"],
            "fuel_final_diff_with_crank_load_pct": sim["with_crank_load"]["final_diff_pct"],
            "simulated": sim, "fuel_samples_bridged": check["fuel_samples_bridged"],
            "method": "busmap bus model, backward on the recorded trace (OUT/bus.toml as "
                      "written: assumed; with the identified values; and with the identified "
                      "crank load as a cycle_channel effect the engine does not know)",
            "_curves": check["_curves"]}


# ---------------------------------------------------------------------------- plots
def plot_force(model, balance: dict | None, coast: dict, assumed_force, speeds_max: float,
               path: Path, z: float = 1.96, label: str = "identified") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    v = np.linspace(0, max(speeds_max, 1.0), 100)
    r = model.predict(v)
    s = model.band(v, z) if hasattr(model, "band") else model.force_std_n(v) * model.t_quantile_
    fig, ax = plt.subplots(figsize=(8, 5))
    ax.plot(v * KMH_PER_MS, r, label=label)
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
    ax.axhline(mass["median"] / 1000, color="k", lw=1, label=f"drive {mass['median']:.0f} kg")
    ax.set_xlabel("stop-to-stop segment")
    ax.set_ylabel("mass, t")
    ax.set_title(f"Mass per segment ({mass['source'].split(':')[0]})")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_crank_load(part: dict, path: Path) -> None:
    """H(n) at the report speeds with its band, and the idle crank torque."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = part["crank_load"]["at_speed"]
    n = [r["speed_rpm"] for r in rows]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(n, [r["torque_nm"] for r in rows], "o-", label="H(n), identified")
    ax.fill_between(n, [r["ci_nm"][0] for r in rows], [r["ci_nm"][1] for r in rows], alpha=0.25)
    idle = part["crank_load"]["idle_torque_nm"]
    if idle is not None:
        ax.axhline(idle, ls=":", color="k", label=f"standing in neutral: {idle:.1f} N m (median)")
    cyc = part["crank_load"]["cycling"]
    if cyc.get("found"):
        ax.plot(n, [r["torque_nm"] + cyc["torque_on_nm"] for r in rows], "--",
                label=f"with the cycling load on ({cyc['on_share']:.0%} of the time)")
    ax.set_xlabel("engine speed, rpm")
    ax.set_ylabel("torque at the crank, N m")
    ax.set_title("Load at the crank the engine does not report (SPN 513 − 514 − 2978)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ---------------------------------------------------------------------------- the stage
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


NO_SPEED = "no CCVS frames (PGN 65265): no speed trace"


def _why_no_fit(df: pl.DataFrame) -> str | None:
    for column, what in (("vehicle_speed_m_per_s", NO_SPEED),
                         ("fuel_rate_g_per_h", "no LFE frames (PGN 65266): no recorded fuel")):
        if int(np.isfinite(col(df, column)).sum()) < 2:
            return what
    return None


def _draw(plots: list, counts: dict, output: Path, name: str, title: str, draw) -> None:
    try:
        draw(output / name)
        plots.append({"file": f"{output.name}/{name}", "title": title})
    except (ValueError, RuntimeError) as err:
        counts.setdefault("plot_errors", []).append(f"{name}: {err}")


def _assumed_force(assumed: dict, bus, mass_kg: float):
    x0 = (float(assumed["rolling_resistance_f"]), float(assumed["k_s_per_m"]),
          float(assumed["w_s2_per_m2"]))
    cda = bus.road.cd * bus.road.frontal_area_m2
    return lambda v: road_load_force_n(v, mass_kg, *x0, cda, bus.ambient.air_density_kg_per_m3)


def _mass_doc(est: dict, cfg: dict, df: pl.DataFrame) -> dict:
    """``identified.mass_kg`` of the force balance (no VW): the drive's m and each segment's."""
    s = est["samples"]
    seg = stop_segments(s["t"], np.nan_to_num(col(df, "vehicle_speed_m_per_s")),
                        cfg["stop_speed_m_per_s"], cfg["min_stop_s"])
    rows = segment_masses(est["fit"], s, seg, int(cfg["min_segment_samples"]))
    at = est["names"].index("mass_kg")
    sd = None if est["draws"] is None else float(robust_sd(est["draws"][:, at:at + 1])[0])
    m = est["fit"].mass_kg()
    return {"value": m, "median": m, "segments": len(rows), "std_error_kg": sd,
            "per_segment": rows,
            "source": "force balance: m/η and m(1+e)/η coefficients of the wheel rows "
                      "(identification/roadload_structure.py), η held at the bus file's "
                      "efficiencies; std_error_kg from the bootstrap"}


def _force_balance_stage(df, bus, bus_toml, road_df, road_kind, grade, cfg, assumed,
                         ident, nid, counts, output) -> list[dict]:
    """The default estimator: the force balance, bus.toml, the fuel check; the plots."""
    est = structural_estimate(df, bus, road_grade_on(col(df, "time_s"), road_df), road_kind, cfg)
    if est is None:
        nid.append({"what": "f, k, w, e, η (force balance)", "why": "too few usable rows (lockup "
                    "closed in traction, coasting, standing in neutral) with a grade"})
        ident.update(fuel_fit=None, road_load=None)
        return []
    if est["vw"] is not None:
        ident["mass_kg"] = {"value": est["vw"]["median"], "source": est["vw"]["source"],
                            "segments": est["vw"]["segments"], "std_error_kg": None,
                            "per_segment": est["vw"]["per_segment"]}
    elif est["fit"].mass_known_:  # no VW and no grade: the mass cannot be told from e
        ident["mass_kg"] = None
        nid.append({"what": "mass", "why": "no VW axle weights (PGN 65258) and no grade to "
                    "tell m from m (1 + e); bus.toml's mass kept"})
    else:
        ident["mass_kg"] = _mass_doc(est, cfg, df)
        nid.append({"what": "mass from VW", "why": "no VW axle weights (PGN 65258): mass from "
                    "the force balance, with η held (m and η cannot be told apart)"})
    counts["force_balance_rows"] = est["fit"].n_
    ident.update(structure_part(est, bus, cfg))
    part = ident["road_load"]
    rejected = implausible(part, cfg)
    part["rejected"] = rejected or None
    for what, why in rejected.items():
        nid.append({"what": f"{what} into bus.toml", "why": why + "; bus.toml keeps the "
                    "assumed value"})
    updates = _structure_values(part, bus, est, rejected, cfg)
    if "road_load" in rejected:
        _write_assumed(bus_toml, assumed, rejected["road_load"])
    for section, (values, prov) in updates.items():
        update_bus_toml(bus_toml, values, prov, section)
    ident["bus_toml_updated"] = sorted(f"{s}.{k}" if s != "vehicle" else k
                                       for s, (v, _) in updates.items() for k in v)
    mass_kg = part["mass_kg_used"]
    if _why_no_fit(df) is None:
        ident["fuel_fit"] = check_part(df, bus.with_mass(mass_kg), part, updates, est, grade, cfg)
    else:
        ident["fuel_fit"] = None
        nid.append({"what": "cumulative-fuel check", "why": _why_no_fit(df)})
    model = RoadLoad(est["values"][2:5], None if est["draws"] is None else est["draws"][:, 2:5])
    coast = coasting_check(df, bus, mass_kg, grade, cfg, model)
    ident["coasting_check"] = coast
    counts["coasting"] = coast["counts"]
    if coast["status"] != "ok":
        nid.append({"what": "coasting check", "why": coast["why"]})
    return _structure_plots(output, ident, model, coast, cfg, assumed, bus, df, counts)


def _structure_plots(output, ident, model, coast, cfg, assumed, bus, df, counts) -> list[dict]:
    from scipy import stats

    plots: list[dict] = []
    part, check, mass = ident["road_load"], ident.get("fuel_fit"), ident.get("mass_kg")
    v_top = max(float(np.nanpercentile(col(df, "vehicle_speed_m_per_s"), 99.5)),
                max(cfg["report_speeds_km_per_h"]) / KMH_PER_MS)
    z = float(stats.norm.ppf(0.5 + cfg["confidence"] / 2))
    if check is not None:
        curves = check.pop("_curves")
        labels = {"assumed": "simulated, assumed values", "identified": "simulated, identified",
                  "with_crank_load": "simulated, identified + crank load"}
        _draw(plots, counts, output, "fuel.png", "Cumulative fuel: recorded and simulated",
              lambda p: plot_fuel_check(curves, labels, p))
    _draw(plots, counts, output, "force.png", "Road-load force against speed",
          lambda p: plot_force(model, None, coast, _assumed_force(assumed, bus,
                               part["mass_kg_used"]), v_top, p, z, "force balance"))
    _draw(plots, counts, output, "crank_load.png", "Load at the crank the engine does not report",
          lambda p: plot_crank_load(part, p))
    if mass is not None and mass.get("per_segment"):
        _draw(plots, counts, output, "mass.png", "Mass per stop-to-stop segment",
              lambda p: plot_mass({**mass, "median": mass["value"]}, p))
    return plots


def _fuel_fit_stage(df, bus, bus_toml, grade, cfg, assumed, ident, nid, counts, output
                    ) -> list[dict]:
    """``estimator = "cumulative_fuel"``: seed 002 §2.3 as before (mass by VW or the
    force balance with the assumed efficiencies, f, k, w fitted to the cumulative fuel)."""
    mass_kg, mass, balance, estimated = _mass(df, bus, grade, cfg, ident, nid)
    bus = bus.with_mass(mass_kg)
    fit, why = None, _why_no_fit(df)
    if why is None:
        fit, part = fuel_fit_part(df, bus, grade, cfg, assumed, counts)
        ident.update(part)
        rejected = rejection(fit, cfg["max_final_fuel_diff_pct"])
        ident["fuel_fit"]["rejected"] = rejected
        ident["bus_toml_updated"] = _write_fuel_fit(bus_toml, None if rejected else fit,
                                                    mass_kg, estimated, cfg["confidence"])
        if rejected:
            _write_assumed(bus_toml, assumed, rejected)
            nid.append({"what": "f, k, w into bus.toml", "why": rejected + "; bus.toml keeps "
                                                                 "the assumed road load"})
    else:
        ident["fuel_fit"] = None
        nid.append({"what": "f, k, w (cumulative fuel)", "why": why})
        ident["bus_toml_updated"] = _write_fuel_fit(bus_toml, None, mass_kg, estimated,
                                                    cfg["confidence"])
    coast = coasting_check(df, bus, mass_kg, grade, cfg, fit)
    ident["coasting_check"] = coast
    counts["coasting"] = coast["counts"]
    if coast["status"] != "ok":
        nid.append({"what": "coasting check", "why": coast["why"]})
    plots: list[dict] = []
    if fit is not None:
        v_top = max(float(np.nanpercentile(col(df, "vehicle_speed_m_per_s"), 99.5)),
                    max(cfg["report_speeds_km_per_h"]) / KMH_PER_MS)
        _draw(plots, counts, output, "fuel.png", "Cumulative fuel: recorded and simulated",
              lambda p: plot_fuel(fit, p))
        _draw(plots, counts, output, "force.png", "Road-load force against speed",
              lambda p: plot_force(fit, balance, coast, _assumed_force(assumed, bus, mass_kg),
                                   v_top, p, label="fuel fit"))
    if mass is not None:
        _draw(plots, counts, output, "mass.png", "Mass per stop-to-stop segment",
              lambda p: plot_mass(mass, p))
    return plots


def _mass(df: pl.DataFrame, bus, grade: np.ndarray, cfg: dict, ident: dict, nid: list
          ) -> tuple[float, dict | None, dict | None, bool]:
    """(``estimator = "cumulative_fuel"``.) (mass kg, its document, the force balance,
    estimated?): VW per segment, else the force balance, else bus.toml's mass (said so)."""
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


def _write_fuel_fit(bus_toml: Path, fit: CumulativeFuelFit | None, mass_kg: float,
                    estimated: bool, confidence: float) -> list[str]:
    """(``estimator = "cumulative_fuel"``.) Set the fit's f, k, w (and the mass when
    estimated) in bus.toml with their provenance; the keys set."""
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


def run_stage(out: str | Path, cfg: dict, assumed: dict, aligned: Path | None = None,
              road: Path | None = None, bus_toml: Path | None = None,
              output: Path | None = None) -> dict:
    """Read OUT's aligned.parquet, road.parquet (when there), bus.toml and maps; identify
    (``estimator``); write OUT/roadload/roadload.json and plots; set bus.toml's road load,
    e, gear efficiencies (and the mass when estimated) as identified. Returns the stage
    document. Without bus.toml, speed or fuel the JSON says what could not be identified
    and why."""
    from identification.road import read_road
    from simulation.bus import load_bus

    if cfg["estimator"] not in ESTIMATORS:
        raise InputError(f"[identification.roadload] estimator must be one of "
                         f"{', '.join(ESTIMATORS)}, not {cfg['estimator']!r}")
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
    ident: dict = {"estimator": cfg["estimator"]}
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
    if cfg["estimator"] == "force_balance":
        bus = assumed_bus(bus, assumed)
    road_kind = road_elevation_source(road)
    grade, ident["grade_source"] = grade_along(col(df, "time_s"), road_df, road_kind,
                                               col(df, "pitch_deg"), list(cfg["grade_sources"]))
    if road_df is None:
        nid.append({"what": "grade from road.parquet",
                    "why": f"no road.parquet; grade: {ident['grade_source']}"})
    if cfg["estimator"] == "force_balance" and _why_no_fit(df) != NO_SPEED:
        plots = _force_balance_stage(df, bus, bus_toml, road_df, road_kind, grade, cfg, assumed,
                                     ident, nid, counts, output)
    else:  # the seed-002 fit, or no speed trace (which says so)
        plots = _fuel_fit_stage(df, bus, bus_toml, grade, cfg, assumed, ident, nid, counts,
                                output)
    doc = stage_document("roadload", inputs, cfg, ident, nid, counts, plots, started, essential)
    write_json(doc, output / "roadload.json")
    return doc

