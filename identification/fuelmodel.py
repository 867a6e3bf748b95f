"""Regression fuel models of the bus beside busmap's map-based model: VT-CPFM-1 and CMEM.

Wang & Rakha, "Fuel consumption model for conventional diesel buses", Applied Energy 170
(2016) 394-402 (``shared/seeds/001``):

* **vehicle power** (Eq. 5-6): P = (R + (1 + e) m a) v / (1000 η_d) kW, with the road
  load R = m g (f + k v + w v²) + ½ ρ C_d A v² + m g sin(atan G)
  (:mod:`simulation.roadload`; the paper's Rakha rolling terms are the f, k of it);
* **VT-CPFM-1** (Eq. 3): FC = a0 + a1 P + a2 P² for P ≥ 0, a0 for P < 0, calibrated by
  regression on second-by-second data, per bus or over a series of buses. An affine model
  (a2 = 0) makes the minimum-fuel control bang-bang (§2: with ṁ linear in P the optimum sits
  at P_min or P_max); the paper keeps |a2| of order 1e-7 (l/s)/kW². busmap bounds
  a2 ≥ ``a2_min`` > 0: a strictly convex FC(P) is what makes the optimal power interior.
  The unconstrained a2 is reported beside it (the paper's bus series came out concave);
* **CMEM, heavy-duty form** (Eq. 1, Barth et al. 2000): FR = φ (K N V + P/η) / LHV, FR in
  g/s, K the engine friction factor (kJ/(rev·l)), N the engine speed (rev/s), V the
  displacement (l), η ≈ 0.45, LHV 43.2 kJ/g; φ = 1 (no enrichment in a diesel). K is
  fitted (least squares, K ≥ 0), V, η, LHV are settings; P < 0 contributes no fuel;
* **validation** (§5.1): estimates smoothed exponentially, s_t = α x_t + (1 − α) s_{t−1},
  α = 0.1 (Eq. 15), then R² and slope of the regression line of estimate on measurement
  (slope < 1: the model underestimates); **fuel-optimal cruise speed** (§5.2): fuel per
  distance FC(P(v))/v at constant speed on a level road, minimised over v.

Mass comes from VW (aligned ``vehicle_mass_kg``) where the bus sends it; f, k, w, C_d A,
e and η_d are assumed in ``[identification.fuelmodel]`` until the road-load stage
identifies them (the JSON says so). Grade comes from ``road.parquet`` (busmap road) when
given, else VDS pitch, else a level road (said so).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import polars as pl

from acquisition.errors import InputError
from identification.driveline import col, read_aligned, stage_document, write_json
from simulation.roadload import aero_force_n, grade_force_n, inertia_force_n, rolling_force_n

G_PER_S_PER_G_PER_H = 1.0 / 3600.0


# ------------------------------------------------------------------------- estimators
class VTCPFM:
    """VT-CPFM-1: fuel = a0 + a1 P + a2 P² (P ≥ 0), a0 (P < 0); g/s over kW.

    ``fit(power_kw, fuel_g_per_s)``: bounded linear least squares (scipy ``lsq_linear``)
    with a2 ≥ ``a2_min`` (> 0 keeps the model strictly convex, never affine) and a0 ≥ 0.
    Learned: ``a0_``, ``a1_``, ``a2_``, ``coef_`` (a0, a1, a2), ``a2_unconstrained_``,
    ``bound_active_``, ``n_``.
    """

    def __init__(self, a2_min: float = 1e-5) -> None:
        if not a2_min > 0:
            raise ValueError("a2_min must be > 0: an affine model makes the control bang-bang")
        self.a2_min = a2_min

    @staticmethod
    def _design(power_kw) -> np.ndarray:
        p = np.maximum(np.asarray(power_kw, float), 0.0)
        return np.column_stack([np.ones_like(p), p, p * p])

    def fit(self, power_kw, fuel_g_per_s) -> "VTCPFM":
        from scipy.optimize import lsq_linear

        p, y = np.asarray(power_kw, float), np.asarray(fuel_g_per_s, float)
        ok = np.isfinite(p) & np.isfinite(y)
        if ok.sum() < 10:
            raise ValueError(f"VT-CPFM needs at least 10 samples, got {int(ok.sum())}")
        x = self._design(p[ok])
        scale = np.abs(x).max(axis=0)
        scale[scale == 0] = 1.0
        free = np.linalg.lstsq(x, y[ok], rcond=None)[0]
        res = lsq_linear(x / scale, y[ok], bounds=([0.0, -np.inf, self.a2_min * scale[2]],
                                                   [np.inf, np.inf, np.inf]))
        self.coef_ = res.x / scale
        self.a0_, self.a1_, self.a2_ = (float(c) for c in self.coef_)
        self.a2_unconstrained_ = float(free[2])
        self.bound_active_ = bool(self.a2_ <= self.a2_min * (1 + 1e-9))
        self.n_ = int(ok.sum())
        return self

    def predict(self, power_kw) -> np.ndarray:
        return self._design(power_kw) @ self.coef_

    def score(self, power_kw, fuel_g_per_s) -> float:
        return r2_score(fuel_g_per_s, self.predict(power_kw))


class CMEM:
    """CMEM heavy-duty fuel rate FR = φ (K N V + max(P, 0)/η) / LHV, g/s.

    Constructor: ``displacement_l`` V, ``efficiency`` η, ``lhv_kj_per_g``, ``phi`` φ.
    ``fit(power_kw, engine_speed_rps, fuel_g_per_s)`` finds the friction factor K ≥ 0
    (kJ/(rev·l)) by least squares. Learned: ``k_kj_per_rev_l_``, ``n_``.
    """

    def __init__(self, displacement_l: float, efficiency: float = 0.45,
                 lhv_kj_per_g: float = 43.2, phi: float = 1.0) -> None:
        self.displacement_l = displacement_l
        self.efficiency = efficiency
        self.lhv_kj_per_g = lhv_kj_per_g
        self.phi = phi

    def _parts(self, power_kw, engine_speed_rps):
        p = np.maximum(np.asarray(power_kw, float), 0.0)
        base = self.phi * p / self.efficiency / self.lhv_kj_per_g
        per_k = self.phi * np.asarray(engine_speed_rps, float) * self.displacement_l / self.lhv_kj_per_g
        return base, per_k

    def fit(self, power_kw, engine_speed_rps, fuel_g_per_s) -> "CMEM":
        base, per_k = self._parts(power_kw, engine_speed_rps)
        y = np.asarray(fuel_g_per_s, float)
        ok = np.isfinite(base) & np.isfinite(per_k) & np.isfinite(y)
        if ok.sum() < 10:
            raise ValueError(f"CMEM needs at least 10 samples, got {int(ok.sum())}")
        r, x = y[ok] - base[ok], per_k[ok]
        self.k_kj_per_rev_l_ = max(0.0, float(np.dot(x, r) / np.dot(x, x)))
        self.n_ = int(ok.sum())
        return self

    def predict(self, power_kw, engine_speed_rps) -> np.ndarray:
        base, per_k = self._parts(power_kw, engine_speed_rps)
        return base + self.k_kj_per_rev_l_ * per_k

    def score(self, power_kw, engine_speed_rps, fuel_g_per_s) -> float:
        return r2_score(fuel_g_per_s, self.predict(power_kw, engine_speed_rps))


# ------------------------------------------------------------------------- functions
def r2_score(measured, estimated) -> float:
    """Coefficient of determination 1 − SS_res/SS_tot of estimates against measurements."""
    y, f = np.asarray(measured, float), np.asarray(estimated, float)
    ok = np.isfinite(y) & np.isfinite(f)
    ss_tot = np.sum((y[ok] - y[ok].mean()) ** 2)
    return float(1 - np.sum((y[ok] - f[ok]) ** 2) / ss_tot) if ss_tot > 0 else float("nan")


def exponential_smoothing(x, alpha: float) -> np.ndarray:
    """s_t = α x_t + (1 − α) s_{t−1}, s_0 = x_0 (Wang & Rakha 2016 Eq. 15); NaN holds s."""
    from scipy.signal import lfilter

    x = np.asarray(x, float)
    ok = np.isfinite(x)
    if not ok.any():
        return x.copy()
    filled = x.copy()
    idx = np.where(ok, np.arange(len(x)), 0)
    np.maximum.accumulate(idx, out=idx)
    filled = x[idx]
    filled[:np.argmax(ok)] = x[np.argmax(ok)]
    zi = [(1 - alpha) * filled[0]]
    return lfilter([alpha], [1, -(1 - alpha)], filled, zi=zi)[0]


def best_alpha(measured, estimated, grid=np.round(np.arange(0.05, 1.0001, 0.05), 2)) -> float:
    """The smoothing factor with the least squared error against the measurement (the paper
    chose its α = 0.1 so, over 14 buses; on another logger's fuel signal it differs)."""
    y = np.asarray(measured, float)
    sse = [np.nansum((exponential_smoothing(estimated, a) - y) ** 2) for a in grid]
    return float(grid[int(np.argmin(sse))])


def validation(measured, estimated) -> dict:
    """R² and the regression line (slope, intercept) of estimate on measurement, n; with
    ``why`` when there is none: fewer than 3 seconds with both, or a measurement or an
    estimate that does not vary (no line through one point: polyfit's SVD fails on it)."""
    y, f = np.asarray(measured, float), np.asarray(estimated, float)
    ok = np.isfinite(y) & np.isfinite(f)
    none = {"n": int(ok.sum()), "r2": None, "slope": None, "intercept": None,
            "total_ratio": None}
    if ok.sum() < 3:
        return {**none, "why": f"{int(ok.sum())} seconds with a measured and an estimated "
                               "fuel rate, at least 3 needed"}
    for label, x in (("measured", y[ok]), ("estimated", f[ok])):
        if np.ptp(x) == 0:
            return {**none, "why": f"the {label} fuel rate is {x[0]:.4g} g/s in all "
                                   f"{int(ok.sum())} seconds: no regression line"}
    slope, intercept = np.polyfit(y[ok], f[ok], 1)
    total = float(y[ok].sum())
    return {"n": int(ok.sum()), "r2": float(np.corrcoef(y[ok], f[ok])[0, 1] ** 2),
            "slope": float(slope), "intercept": float(intercept),
            "total_ratio": float(f[ok].sum() / total) if total else None, "why": None}


def vehicle_power_kw(speed_m_per_s, acceleration_m_per_s2, grade, mass_kg, cfg: dict,
                     air_density_kg_per_m3) -> np.ndarray:
    """Wang & Rakha Eq. 5: (R + (1 + e) m a) v / η_d, kW, R the road load (Eq. 6) of
    :mod:`simulation.roadload`; the mass may vary per sample (VW)."""
    v = np.asarray(speed_m_per_s, float)
    m = np.asarray(mass_kg, float)
    force = (rolling_force_n(v, m, cfg["rolling_resistance_f"], cfg["k_s_per_m"], cfg["w_s2_per_m2"])
             + aero_force_n(v, cfg["cd"], cfg["frontal_area_m2"], air_density_kg_per_m3)
             + grade_force_n(grade, m)
             + inertia_force_n(acceleration_m_per_s2, m, cfg["rotating_mass_factor"]))
    return force * v / cfg["driveline_efficiency"] / 1000.0


def air_density(df: pl.DataFrame) -> np.ndarray | float:
    """ρ = p / (R T) from AMB SPN 108/171 where sent (dry air, R = 287.05 J/(kg K)), else ISA."""
    p = col(df, "barometric_pressure_kpa") * 1000.0
    t = col(df, "ambient_air_temp_degc") + 273.15
    rho = p / (287.05 * t)
    if not np.isfinite(rho).any():
        return 1.225
    return np.where(np.isfinite(rho), rho, np.nanmedian(rho))


def resample_1hz(t: np.ndarray, columns: dict[str, np.ndarray], period_s: float) -> dict:
    """Means over consecutive ``period_s`` windows (the paper's second-by-second records),
    on the table's forward clock: a series' table runs back in time where one bus's drive
    follows another's (busmap fleet), and its windows go on."""
    elapsed = np.concatenate([[0.0], np.cumsum(np.maximum(np.diff(t), 0.0))])
    k = np.floor(elapsed / period_s).astype(np.int64)
    n = int(k[-1]) + 1
    out = {"time_s": t[0] + period_s * (np.arange(n) + 0.5)}
    for name, x in columns.items():
        ok = np.isfinite(x)
        s = np.bincount(k[ok], weights=x[ok], minlength=n)
        c = np.bincount(k[ok], minlength=n)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[name] = np.where(c > 0, s / np.maximum(c, 1), np.nan)
    return out


def drive_table(df: pl.DataFrame, cfg: dict, assumed: dict, road: pl.DataFrame | None
                ) -> tuple[dict, dict]:
    """Per-second power, fuel, engine speed of one drive, and where each input came from."""
    t = col(df, "time_s")
    v = col(df, "vehicle_speed_m_per_s")
    a = col(df, "acceleration_m_per_s2")
    sources = {}
    mass = col(df, "vehicle_mass_kg")
    if np.isfinite(mass).any():
        mass = np.where(np.isfinite(mass), mass, np.nanmedian(mass))
        sources["mass"] = "VW SPN 582 (aligned vehicle_mass_kg)"
    else:
        mass = np.full(len(t), float(assumed["mass_kg"]))
        sources["mass"] = "assumed: pipeline.toml [identification.assumed] mass_kg"
    if road is not None:
        grade = np.interp(t, road["time_s"].to_numpy(), road["grade"].fill_null(0.0).to_numpy())
        sources["grade"] = "road.parquet (busmap road)"
    elif np.isfinite(col(df, "pitch_deg")).any():
        grade = np.nan_to_num(np.tan(np.radians(col(df, "pitch_deg"))))
        sources["grade"] = "VDS pitch SPN 583"
    else:
        grade = np.zeros(len(t))
        sources["grade"] = "none: level road assumed (no road.parquet, no VDS pitch)"
    rho = air_density(df)
    sources["air_density"] = "AMB SPN 108/171" if not np.isscalar(rho) else "ISA 1.225 kg/m3"
    power = vehicle_power_kw(v, a, grade, mass, cfg, rho)
    fuel = col(df, "fuel_rate_g_per_h") * G_PER_S_PER_G_PER_H
    rps = col(df, "engine_speed_rpm") / 60.0
    sec = resample_1hz(t, {"power_kw": power, "fuel_g_per_s": fuel, "engine_speed_rps": rps,
                           "speed_m_per_s": v, "mass_kg": mass}, cfg["resample_s"])
    sources["road_load"] = ("assumed: pipeline.toml [identification.fuelmodel] f, k, w, cd, "
                            "frontal_area_m2, rotating_mass_factor, driveline_efficiency "
                            "(until the road-load stage identifies them)")
    return sec, sources


def cruise_curve(speeds_km_per_h: np.ndarray, fuel_g_per_s_of, mass_kg: float, cfg: dict
                 ) -> tuple[np.ndarray, float]:
    """Fuel per km at constant speed on a level road, g/km, and the speed where it is least."""
    v = speeds_km_per_h / 3.6
    p = vehicle_power_kw(v, 0.0, 0.0, mass_kg, cfg, 1.225)
    g_per_km = fuel_g_per_s_of(p, v) / v * 1000.0
    return g_per_km, float(speeds_km_per_h[int(np.nanargmin(g_per_km))])


def engine_speed_by_vehicle_speed(sec: dict) -> tuple[np.ndarray, np.ndarray]:
    """Median engine speed (rev/s) per 2 km/h of vehicle speed seen in the drive: CMEM's N
    at a cruise speed (the gearbox's choice there)."""
    v = sec["speed_m_per_s"] * 3.6
    n = sec["engine_speed_rps"]
    ok = np.isfinite(v) & np.isfinite(n) & (v > 2)
    edges = np.arange(0, 120, 2.0)
    mids, meds = [], []
    for lo in edges:
        sel = ok & (v >= lo) & (v < lo + 2)
        if sel.sum() >= 5:
            mids.append(lo + 1)
            meds.append(np.median(n[sel]))
    return np.array(mids), np.array(meds)


def bus_model_estimate(bus_toml: Path, df: pl.DataFrame, sec: dict, grade_t: np.ndarray | None,
                       cfg: dict) -> np.ndarray:
    """busmap's own bus model (the identified maps of ``OUT/bus.toml``) driven backward on
    the recorded speed trace: fuel g/s per second window."""
    from simulation.bus import load_bus
    from simulation.cycles import Cycle
    from simulation.vehicle import simulate

    t = col(df, "time_s")
    v = np.nan_to_num(col(df, "vehicle_speed_m_per_s"))
    grade = np.zeros(len(t)) if grade_t is None else grade_t
    cycle = Cycle(t - t[0], np.maximum(v, 0), grade, v < 0.1, "recording")
    sim, _ = simulate(load_bus(bus_toml), cycle, mode="backward")
    fuel = np.interp(t - t[0], sim["time_s"].to_numpy(), sim["fuel_rate_g_per_h"].to_numpy())
    return resample_1hz(t, {"f": fuel * G_PER_S_PER_G_PER_H}, cfg["resample_s"])["f"]


# ------------------------------------------------------------------------- the stage
def _read_road(road: Path | None) -> pl.DataFrame | None:
    if road is None:
        return None
    from identification.road import read_road

    return read_road(road)


def _rel(path: Path, out: Path) -> str:
    """A path as the JSON names it: relative to the run folder (OUT) where it is inside."""
    try:
        return Path(path).resolve().relative_to(Path(out).resolve().parent).as_posix()
    except ValueError:
        return Path(path).name


def calibrate(drives: list[dict], cfg: dict) -> tuple[VTCPFM, CMEM]:
    """Both models fitted on the per-second samples of one or several drives."""
    p = np.concatenate([d["power_kw"] for d in drives])
    y = np.concatenate([d["fuel_g_per_s"] for d in drives])
    n = np.concatenate([d["engine_speed_rps"] for d in drives])
    vt = VTCPFM(cfg["a2_min_g_per_s_per_kw2"]).fit(p, y)
    cm = CMEM(cfg["cmem_displacement_l"], cfg["cmem_efficiency"], cfg["cmem_lhv_kj_per_g"],
              cfg["cmem_phi"]).fit(p, n, y)
    return vt, cm


def run_stage(aligned: list[Path], out: Path, cfg: dict, assumed: dict,
              road: list[Path | None] | None = None, bus_toml: Path | None = None) -> dict:
    """Fit VT-CPFM and CMEM on one drive (or a series: several aligned files), validate
    them (and busmap's bus model when ``bus_toml`` exists) on each drive, write
    ``out/fuelmodel.json``, ``out/validation.parquet``, ``out/cruise.parquet`` and plots."""
    started = time.monotonic()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    road = road or [None] * len(aligned)
    if len(road) != len(aligned):
        raise InputError("give one --road per aligned file (or none)")
    frames, drives, sources, counts = [], [], [], {}
    for path, rp in zip(aligned, road):
        df, _ = read_aligned(path)
        rdf = _read_road(rp)
        sec, src = drive_table(df, cfg, assumed, rdf)
        frames.append((df, rdf))
        drives.append(sec)
        sources.append(src)
        counts[_rel(path, out)] = {"samples": df.height, "seconds": len(sec["time_s"]),
                             "seconds_without_fuel": int((~np.isfinite(sec["fuel_g_per_s"])).sum()),
                             "seconds_without_power": int((~np.isfinite(sec["power_kw"])).sum())}
    not_identified: list[dict] = []
    try:
        vt, cm = calibrate(drives, cfg)
    except ValueError as err:
        raise InputError(f"cannot calibrate the fuel models: {err}", path=aligned[0]) from None

    rows = []
    for i, (sec, (df, rdf)) in enumerate(zip(drives, frames)):
        y = sec["fuel_g_per_s"]
        estimates = {"VT-CPFM-1": vt.predict(sec["power_kw"]),
                     "CMEM": cm.predict(sec["power_kw"], sec["engine_speed_rps"])}
        if bus_toml is not None and Path(bus_toml).is_file():
            grade_t = None if rdf is None else np.interp(
                col(df, "time_s"), rdf["time_s"].to_numpy(), rdf["grade"].fill_null(0.0).to_numpy())
            try:
                estimates["busmap bus model"] = bus_model_estimate(Path(bus_toml), df, sec, grade_t, cfg)
            except Exception as err:  # noqa: BLE001 - the bus model is a comparison, not the stage
                not_identified.append({"what": "busmap bus model comparison",
                                       "why": f"{type(err).__name__}: {err}".splitlines()[0]})
        for name, f in estimates.items():
            s = exponential_smoothing(f, cfg["smoothing_alpha"])
            best = best_alpha(y, f)
            rows.append({"drive": _rel(aligned[i], out), "model": name,
                         **validation(y, s), "r2_unsmoothed": validation(y, f)["r2"],
                         "slope_unsmoothed": validation(y, f)["slope"],
                         "alpha_best": best, "r2_best_alpha":
                             validation(y, exponential_smoothing(f, best))["r2"]})
            if rows[-1]["why"]:
                not_identified.append({"what": f"{name} R² and slope ({rows[-1]['drive']})",
                                       "why": rows[-1]["why"]})
        sec["estimates"] = estimates
    if bus_toml is None or not Path(bus_toml).is_file():
        not_identified.append({"what": "busmap bus model comparison",
                               "why": "no bus.toml (busmap maps) beside the run"})
    table = pl.DataFrame(rows)
    table.write_parquet(out / "validation.parquet")

    # cruise speed
    speeds = np.arange(cfg["cruise_min_km_per_h"], cfg["cruise_max_km_per_h"] + 1e-9,
                       cfg["cruise_step_km_per_h"])
    mass = float(np.nanmedian(np.concatenate([d["mass_kg"] for d in drives])))
    vt_curve, vt_opt = cruise_curve(speeds, lambda p, v: vt.predict(p), mass, cfg)
    nv, nn = engine_speed_by_vehicle_speed({k: np.concatenate([d[k] for d in drives])
                                            for k in ("speed_m_per_s", "engine_speed_rps")})
    cruise = {"speed_km_per_h": speeds, "VT-CPFM-1_g_per_km": vt_curve}
    cruise_opt = {"VT-CPFM-1": vt_opt}
    if len(nv) >= 2:
        cm_curve, cm_opt = cruise_curve(
            speeds, lambda p, v: cm.predict(p, np.interp(v * 3.6, nv, nn)), mass, cfg)
        cruise["CMEM_g_per_km"] = cm_curve
        cruise_opt["CMEM"] = cm_opt
    pl.DataFrame(cruise).write_parquet(out / "cruise.parquet")

    identified = {
        "vtcpfm": {"a0_g_per_s": vt.a0_, "a1_g_per_s_per_kw": vt.a1_,
                   "a2_g_per_s_per_kw2": vt.a2_, "a2_min_g_per_s_per_kw2": vt.a2_min,
                   "a2_unconstrained_g_per_s_per_kw2": vt.a2_unconstrained_,
                   "a2_bound_active": vt.bound_active_, "n": vt.n_,
                   "calibrated_on": [_rel(p, out) for p in aligned],
                   "mode": "series" if len(aligned) > 1 else "single"},
        "cmem": {"k_kj_per_rev_l": cm.k_kj_per_rev_l_, "displacement_l": cm.displacement_l,
                 "efficiency": cm.efficiency, "lhv_kj_per_g": cm.lhv_kj_per_g, "phi": cm.phi,
                 "n": cm.n_, "displacement_source": "assumed: pipeline.toml "
                 "[identification.fuelmodel] cmem_displacement_l (J1939 does not send it)"},
        "validation": rows,
        "cruise_optimum_km_per_h": cruise_opt,
        "cruise_mass_kg": mass,
        "sources": sources,
    }
    plots = _plots(drives, table, cruise, out)
    doc = stage_document("fuelmodel", [Path(p).name for p in aligned], cfg, identified,
                         not_identified, counts, plots, started, essential=["vtcpfm", "cmem"])
    write_json(doc, out / "fuelmodel.json")
    return doc


def _plots(drives: list[dict], table: pl.DataFrame, cruise: dict, out: Path) -> list[dict]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sec = drives[0]
    names = list(sec["estimates"])
    fig, ax = plt.subplots(1, len(names), figsize=(4.5 * len(names), 4.2), squeeze=False)
    y = sec["fuel_g_per_s"]
    for a, name in zip(ax[0], names):
        s = exponential_smoothing(sec["estimates"][name], 0.1)
        a.plot(y, s, ".", ms=2, alpha=0.4)
        top = np.nanmax(y)
        a.plot([0, top], [0, top], "k--", lw=1)
        r = table.filter(pl.col("model") == name).row(0, named=True)
        fmt = lambda v: "n/a" if v is None else f"{v:.2f}"  # no line: validation's why
        a.set(title=f"{name}: R² {fmt(r['r2'])}, slope {fmt(r['slope'])}",
              xlabel="measured fuel (g/s)", ylabel="estimated, smoothed (g/s)")
    fig.tight_layout()
    fig.savefig(out / "estimate_vs_measured.png", dpi=90)
    plt.close(fig)
    fig, a = plt.subplots(figsize=(6, 4))
    for key, values in cruise.items():
        if key.endswith("_g_per_km"):
            a.plot(cruise["speed_km_per_h"], values, label=key.replace("_g_per_km", ""))
    a.set(xlabel="cruise speed (km/h)", ylabel="fuel (g/km)", title="Fuel per km at constant speed, level road")
    a.legend()
    fig.tight_layout()
    fig.savefig(out / "cruise.png", dpi=90)
    plt.close(fig)
    return [{"file": f"{out.name}/estimate_vs_measured.png", "title": "Estimated (smoothed) over measured fuel rate"},
            {"file": f"{out.name}/cruise.png", "title": "Fuel per km over cruise speed"}]
