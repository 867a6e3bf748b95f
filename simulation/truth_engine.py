"""The synthetic bus's engine: a known truth for identification to be tested against.

The engine is a :class:`TruthEngineParameters`, a dataclass of its physical parameters;
every function here takes one (``params``, default :data:`CITY12`). A bus file may carry its
own as a ``[truth_engine]`` table (:func:`from_table`), from which its VECTO maps are written
(:func:`simulation.bus.write_truth_maps`). Two are shipped, :data:`CITY12` and :data:`ARTIC18`.
None of their numbers is one manufacturer's data; every number is an assumption chosen to be
typical, and the formulas are physically shaped so that the map behaves like a measured one.

:data:`CITY12` is a plausible 12 m city-bus diesel (the class of 7–9 l, 220–260 kW,
1200–1400 N m engines): 7.7 l, 240 kW at 2100 rpm, 1300 N m from 1100 rpm, idle 600 rpm,
governor cut-off at 2350 rpm. :data:`ARTIC18` is an 18 m articulated bus's 9.3 l engine:
265 kW at 1900 rpm, 1700 N m from 1000 rpm, idle 550 rpm, cut-off 2150 rpm, with its own
friction and efficiency shape.

Full load (N m), linear between the tabulated speeds: a boost-limited rise (``ramp_rpm`` →
``ramp_nm``) from idle to the plateau, the plateau ``max_torque_nm``, constant rated power
above the speed where that power meets the plateau, and the governor's droop from rated
speed to 0 N m at the cut-off speed.

Friction (motoring) torque from a friction mean effective pressure that grows with speed,
fmep = a + b s + c s² bar, s = n/1000 rpm (the Chen–Flynn form, Heywood, *Internal
Combustion Engine Fundamentals*, 2nd ed., §13.5; CITY12: a, b, c = 0.90, 0.35, 0.12),
T_f = fmep·V_d/(4π) for a four-stroke engine; the motoring torque is −T_f (VECTO sign).

Fuel (a Willans-type model with a load- and speed-dependent indicated efficiency; CITY12's
figures)::

    T_i   = T + T_f(n)                               indicated torque, N m
    x     = T_i / 1380 N m                           indicated load
    η_i   = 0.485 − 0.06 (s − 1.45)² − 0.25 (x − 0.60)²
    ṁ_f   = T_i ω / (η_i · LHV) · 3600               g/h, LHV = 42.8 kJ/g (EN 590 diesel)
    BSFC  = ṁ_f / (T ω / 1000)                       g/kWh

Fuel is exactly 0 on the motoring curve (T_i = 0) and rises linearly in T_i, as Willans
lines do.  BSFC rises toward low load (friction is a growing share of the indicated work)
and toward high speed (friction grows with speed, η_i falls away from s = 1.45); η_i's
fall at high load (richer, longer combustion) puts the optimum inside the map: CITY12's
minimum BSFC is **193.8 g/kWh at 1275 rpm and 71 % of full load (≈ 919 N m)** — see
:data:`BSFC_MINIMUM`, which a test re-derives by numerical optimisation.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from simulation.engine import Engine
from simulation.maps import FuelMap, FullLoadCurve


@dataclass(frozen=True)
class TruthEngineParameters:
    """The physical parameters of a truth engine (units in the names; see the module doc).

    displacement_m3 : swept volume V_d; rated_power_w at rated_speed_rpm; max_torque_nm :
    the plateau; idle_speed_rpm, cutoff_speed_rpm : low idle and the governor's 0 N m speed;
    inertia_kg_m2 : engine with flywheel; lhv_j_per_g : fuel lower heating value;
    ramp_rpm / ramp_nm : the boost-limited rise from idle (its last point starts the
    plateau); fmep_bar : (a, b, c) of fmep = a + b s + c s²; eta_peak, eta_speed_coef,
    eta_speed_opt (s at the optimum), eta_load_coef, eta_load_opt, indicated_ref_nm : the
    indicated efficiency η_i = peak − c_s (s − s_opt)² − c_x (T_i/T_ref − x_opt)²;
    map_step_rpm : speed step of the ``.vmap``/``.vfld`` tables.
    """

    displacement_m3: float = 7.7e-3
    rated_power_w: float = 240e3
    rated_speed_rpm: float = 2100.0
    max_torque_nm: float = 1300.0
    idle_speed_rpm: float = 600.0
    cutoff_speed_rpm: float = 2350.0
    inertia_kg_m2: float = 3.0
    lhv_j_per_g: float = 42800.0
    ramp_rpm: tuple[float, ...] = (600.0, 800.0, 1000.0, 1100.0)
    ramp_nm: tuple[float, ...] = (650.0, 930.0, 1180.0, 1300.0)
    fmep_bar: tuple[float, float, float] = (0.90, 0.35, 0.12)
    eta_peak: float = 0.485
    eta_speed_coef: float = 0.06
    eta_speed_opt: float = 1.45
    eta_load_coef: float = 0.25
    eta_load_opt: float = 0.60
    indicated_ref_nm: float = 1380.0
    map_step_rpm: float = 50.0

    def __post_init__(self) -> None:
        if len(self.ramp_rpm) != len(self.ramp_nm) or len(self.ramp_rpm) < 2:
            raise ValueError("ramp_rpm and ramp_nm need the same length (at least 2)")
        if np.any(np.diff(self.ramp_rpm) <= 0):
            raise ValueError("ramp_rpm must increase")
        if not self.idle_speed_rpm < self.rated_speed_rpm < self.cutoff_speed_rpm:
            raise ValueError("need idle_speed_rpm < rated_speed_rpm < cutoff_speed_rpm")
        if len(self.fmep_bar) != 3:
            raise ValueError("fmep_bar is (a, b, c) in bar")


#: busmap's 12 m city bus engine (7.7 l, 240 kW, 1300 N m): simulation/buses/city12.toml.
CITY12 = TruthEngineParameters()
#: An 18 m articulated city bus's engine (9.3 l, 265 kW at 1900 rpm, 1700 N m from 1000 to
#: ≈1490 rpm, idle 550 rpm, cut-off 2150 rpm, 3.8 kg m²); more friction at low speed, less
#: growth with speed, its efficiency optimum lower in speed: simulation/buses/artic18.toml.
ARTIC18 = TruthEngineParameters(
    displacement_m3=9.3e-3, rated_power_w=265e3, rated_speed_rpm=1900.0, max_torque_nm=1700.0,
    idle_speed_rpm=550.0, cutoff_speed_rpm=2150.0, inertia_kg_m2=3.8,
    ramp_rpm=(550.0, 700.0, 850.0, 1000.0), ramp_nm=(800.0, 1150.0, 1480.0, 1700.0),
    fmep_bar=(1.05, 0.25, 0.10), eta_peak=0.475, eta_speed_coef=0.08, eta_speed_opt=1.25,
    eta_load_coef=0.22, eta_load_opt=0.62, indicated_ref_nm=1820.0)

# CITY12's figures by their old names (other modules and the tests read them).
DISPLACEMENT_M3 = CITY12.displacement_m3
RATED_POWER_W = CITY12.rated_power_w
RATED_SPEED_RPM = CITY12.rated_speed_rpm
MAX_TORQUE_NM = CITY12.max_torque_nm
IDLE_SPEED_RPM = CITY12.idle_speed_rpm
CUTOFF_SPEED_RPM = CITY12.cutoff_speed_rpm
#: Rotating inertia with flywheel, kg m²: a typical figure for this class (assumption).
INERTIA_KG_M2 = CITY12.inertia_kg_m2
#: Lower heating value of EN 590 diesel, J/g (≈ 42.8 MJ/kg).
LHV_J_PER_G = CITY12.lhv_j_per_g

#: Where CITY12's BSFC minimum lies: (g/kWh, rpm, fraction of full-load torque).
BSFC_MINIMUM = {"bsfc_g_per_kwh": 193.8, "speed_rpm": 1275.0, "load_fraction": 0.71}


def from_table(table: dict) -> TruthEngineParameters:
    """A :class:`TruthEngineParameters` from a bus file's ``[truth_engine]`` table (its keys
    are the field names; missing ones take CITY12's values). Raises KeyError naming an
    unknown key and ValueError for inconsistent values."""
    names = {f.name for f in dataclasses.fields(TruthEngineParameters)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise KeyError(f"unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}")
    values = {k: tuple(float(x) for x in v) if isinstance(v, (list, tuple)) else float(v)
              for k, v in table.items()}
    return TruthEngineParameters(**values)


def _omega(speed_rpm) -> np.ndarray:
    return np.asarray(speed_rpm, float) * 2.0 * np.pi / 60.0


def full_load_torque_formula_nm(speed_rpm, params: TruthEngineParameters = CITY12) -> np.ndarray:
    """The full-load shape before tabulation, N m: min(ramp, plateau, P_rated/ω, droop)."""
    p = params
    n = np.asarray(speed_rpm, float)
    ramp = np.interp(n, p.ramp_rpm, p.ramp_nm)
    power_limited = p.rated_power_w / np.maximum(_omega(n), 1e-9)
    torque = np.minimum(np.minimum(ramp, p.max_torque_nm), power_limited)
    rated_torque = p.rated_power_w / _omega(p.rated_speed_rpm)
    droop = np.interp(n, (p.rated_speed_rpm, p.cutoff_speed_rpm), (rated_torque, 0.0))
    return np.where(n > p.rated_speed_rpm, np.minimum(torque, droop), torque)


def friction_torque_nm(speed_rpm, params: TruthEngineParameters = CITY12) -> np.ndarray:
    """Friction (incl. pumping) torque T_f = fmep·V_d/(4π), N m (positive)."""
    s = np.asarray(speed_rpm, float) / 1000.0
    a, b, c = params.fmep_bar
    return (a + b * s + c * s * s) * 1e5 * params.displacement_m3 / (4.0 * np.pi)


def indicated_efficiency(speed_rpm, indicated_torque_nm,
                         params: TruthEngineParameters = CITY12) -> np.ndarray:
    """η_i(n, T_i), dimensionless (see the module docstring)."""
    p = params
    s = np.asarray(speed_rpm, float) / 1000.0
    x = np.asarray(indicated_torque_nm, float) / p.indicated_ref_nm
    return (p.eta_peak - p.eta_speed_coef * (s - p.eta_speed_opt) ** 2
            - p.eta_load_coef * (x - p.eta_load_opt) ** 2)


def fuel_rate_g_per_h(speed_rpm, torque_nm, params: TruthEngineParameters = CITY12) -> np.ndarray:
    """True fuel rate, g/h, at engine speed (rpm) and brake torque (N m); 0 at or below the
    motoring curve (no fuel is injected when the engine is dragged)."""
    n = np.asarray(speed_rpm, float)
    indicated = np.maximum(np.asarray(torque_nm, float) + friction_torque_nm(n, params), 0.0)
    return (indicated * _omega(n) / (indicated_efficiency(n, indicated, params)
                                     * params.lhv_j_per_g) * 3600.0)


def bsfc_g_per_kwh(speed_rpm, torque_nm, params: TruthEngineParameters = CITY12) -> np.ndarray:
    """True brake-specific fuel consumption, g/kWh (NaN where the brake power is ≤ 0)."""
    power_kw = np.asarray(torque_nm, float) * _omega(speed_rpm) / 1e3
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(power_kw > 0, fuel_rate_g_per_h(speed_rpm, torque_nm, params) / power_kw,
                        np.nan)


def full_load_curve(step_rpm: float | None = None,
                    params: TruthEngineParameters = CITY12) -> FullLoadCurve:
    """The truth's ``.vfld``: idle to cut-off speed every ``step_rpm`` (default the
    parameters' ``map_step_rpm``) plus the corners (plateau start, rated, cut-off); the truth
    *is* this table, linear between its points."""
    p = params
    step = p.map_step_rpm if step_rpm is None else step_rpm
    speeds = np.union1d(np.arange(p.idle_speed_rpm, p.cutoff_speed_rpm + 1e-9, step),
                        [p.ramp_rpm[-1], p.rated_speed_rpm, p.cutoff_speed_rpm])
    return FullLoadCurve(speeds, np.round(full_load_torque_formula_nm(speeds, p), 3),
                         np.round(-friction_torque_nm(speeds, p), 3))


def fuel_map(speeds_rpm=None, load_fractions=None,
             params: TruthEngineParameters = CITY12) -> FuelMap:
    """The truth's ``.vmap`` on a grid: at each speed the motoring torque, 0 N m and the
    given fractions of full load (default every 10 %); fuel from :func:`fuel_rate_g_per_h`.

    Default speeds: idle to cut-off every ``map_step_rpm``, so that the map covers the whole
    region between the full-load and motoring curves (as VECTO requires of a ``.vmap``).
    """
    p = params
    curve = full_load_curve(params=p)
    speeds = (np.arange(p.idle_speed_rpm, p.cutoff_speed_rpm + 1e-9, p.map_step_rpm)
              if speeds_rpm is None else np.asarray(speeds_rpm, float))
    fractions = (np.linspace(0.1, 1.0, 10) if load_fractions is None
                 else np.asarray(load_fractions, float))
    full = np.interp(speeds, curve.speed_rpm, curve.full_load_torque_nm)
    motoring = np.interp(speeds, curve.speed_rpm, curve.motoring_torque_nm)
    torque = np.column_stack([motoring, np.zeros_like(speeds), np.outer(full, fractions)])
    speed = np.broadcast_to(speeds[:, None], torque.shape)
    keep = np.ones(torque.shape, bool)
    keep[:, 2:] = full[:, None] * fractions[None, :] > 0  # at cut-off full load is 0 N m
    n, t = speed[keep], np.round(torque[keep], 3)
    return FuelMap(n, t, np.round(fuel_rate_g_per_h(n, t, p), 3))


def truth_engine(params: TruthEngineParameters = CITY12, **options) -> Engine:
    """The truth as an :class:`~simulation.engine.Engine` (its idle speed and inertia)."""
    return Engine(fuel_map(params=params), full_load_curve(params=params),
                  params.idle_speed_rpm, params.inertia_kg_m2, **options)
