"""The longitudinal bus model: forward (PI driver) and backward (kinematic) simulation.

Chain of parts, each from its own module (units and references there)::

    driver ─► pedal/brake ─► engine (fuel map, limits, idle governor, fuel cut, ambient)
          └─► TCU (gear, lockup) ─► converter (Eq. 4–8) ─► gearbox ─► axle ─► wheel
    auxiliaries (alternator, fan + coolant, A/C, air compressor, steering) load the crank,
    and so do the bus file's effects given as data (``[[effects]]``, simulation/effects.py).

Road load (Yılmazlar & Taymaz 2024; :mod:`simulation.roadload`)::

    F = m g (f + k v + w v²) + ½ ρ Cd A v² + m g sin(atan G) + (1 + e) m a,
    ρ = p / (R T) from the bus's ambient air.

Engine torques (all at the crank, N m; what J1939-71 reports):

* indicated T_i — what combustion makes; ``T_i = pedal · (T_fl,corr(n) + T_f(n))``, or the
  idle governor's request if higher, clipped to [0, T_fl,corr + T_f].  T_fl,corr is the
  ``.vfld`` full load × fac(T, p) (Eq. 1–2) when the "ambient" effect is on;
* friction T_f = −motoring torque of the ``.vfld`` (the engine's own losses, > 0);
* auxiliaries T_aux = Σ P_aux / ω;
* brake T_b = T_i − T_f − T_aux (net, at the flywheel) = pump torque + J dω/dt.

Fuel: the fuel map at (n, T_i − T_f) (the map's torque is the dyno brake torque before the
auxiliaries), 0 when T_i = 0 (fuel cut: motoring with the pedal released above idle).

Forward mode: per 0.1 s step the PI driver sets pedal and brake from the speed error, the
TCU picks gear and lockup, the engine speed is integrated by implicit Euler (one Newton
step or two on the converter's pump-torque slope, so that the stiff converter coupling is
stable at 10 Hz), the vehicle speed by explicit Euler.  With the lockup closed the engine
turns with the turbine and its inertia is part of e.  In neutral the converter passes no
torque.  Backward mode imposes the trace exactly and solves the powertrain backwards
(converter inverse of :mod:`simulation.converter`), brakes taking what the engine drag
does not.

Every joule is booked per step (rectangle rule, row values): indicated = friction + aux +
brake work; brake = engine inertia + pump; pump = converter loss + turbine; turbine =
gearbox loss + gearbox output; output = axle loss + wheel work; wheel work = rolling +
aero + grade + (1+e) m a v + service-brake work.  :class:`SimulationSummary` holds the
sums and the closure residual.
"""
from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import asdict, dataclass, field

import numpy as np
import polars as pl

from acquisition.errors import BusmapError
from simulation.auxiliaries import ENGINE_RUNNING_RPM, AirCon, AirSystem, CoolingSystem
from simulation.bus import EFFECTS, BusParameters
from simulation.cycles import Cycle
from simulation.driver import DriverParameters, PiDriver, kinematic_demand
from simulation.gearbox import gears_along_trace, load_from_power
from simulation.roadload import G_M_PER_S2

RAD_S_PER_RPM = 2.0 * math.pi / 60.0
RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)
#: The model does not stall the engine: its speed is held at or above this share of idle.
ENGINE_SPEED_FLOOR_SHARE = 0.5
#: Below the fuel map's lowest speed by less than this (2 % of a 600 rpm idle: the governor
#: lets the engine dip that far when a load comes on) the map's edge is read, rpm.
IDLE_EDGE_RPM = 12.0
#: Fuel-grid resolution of the per-step lookup (feeds only the coolant model), rpm and N m.
_GRID_RPM, _GRID_NM = 10.0, 5.0

#: A cycle channel with the passengers' mass at each step (kg, added to the bus's mass in
#: the road load: boarding and alighting at stops; busmap synth ``passengers_max``).
PASSENGER_MASS_CHANNEL = "passenger_mass_kg"
#: Cycle channels with the gear and lockup state the bus recorded (ETC2 SPN 523, ETC1 SPN
#: 573): when a cycle has both, the backward mode drives in them instead of the TCU model's
#: (a recorded drive re-simulated as it happened; busmap gap).
RECORDED_GEAR_CHANNEL = "recorded_gear"
RECORDED_LOCKUP_CHANNEL = "recorded_lockup"
#: The auxiliaries in the order _Auxiliaries.step returns their powers.
AUXILIARIES_ORDER = ("alternator", "fan", "aircon", "air_compressor", "steering")
#: The result's columns in order (the contract; see :func:`simulate`).
CONTRACT_COLUMNS = (
    "time_s", "speed_m_per_s", "acceleration_m_per_s2", "distance_m", "grade", "gear",
    "lockup", "pedal", "brake", "engine_speed_rpm", "engine_brake_torque_nm",
    "engine_friction_torque_nm", "aux_torque_nm", "aux_known_torque_nm",
    "engine_indicated_torque_nm", "fuel_rate_g_per_h", "fuel_rate_l_per_h",
    "turbine_speed_rpm", "output_shaft_speed_rpm", "converter_speed_ratio",
    "converter_torque_ratio", "wheel_force_n", "brake_force_n", "alternator_power_w",
    "fan_power_w", "aircon_power_w", "air_compressor_power_w", "steering_power_w",
    "fan_engaged", "aircon_engaged", "coolant_temp_degc", "ambient_temp_degc",
    "ambient_pressure_kpa", "mass_kg",
)


@dataclass
class SimulationSummary:
    """Totals of one run.  Energies in J (``*_j``), over the whole cycle.

    The balance (every term ≥ 0 is a sink, except the kinetic term which can be either)::

        indicated = friction + auxiliaries + engine_inertia + converter_loss + gearbox_loss
                    + axle_loss + rolling + aero + grade + kinetic + service_brake
    """

    mode: str
    cycle: str
    effects: list[str]
    fuel_g: float
    fuel_l: float
    fuel_l_per_100km: float
    distance_m: float
    duration_s: float
    mean_speed_km_per_h: float
    max_speed_error_km_per_h: float
    fuel_energy_j: float
    indicated_work_j: float
    indicated_efficiency: float
    friction_work_j: float
    aux_work_j: float
    aux_work_by_name_j: dict[str, float]
    brake_work_j: float
    engine_inertia_work_j: float
    converter_loss_j: float
    gearbox_loss_j: float
    axle_loss_j: float
    wheel_work_j: float
    traction_work_j: float
    rolling_work_j: float
    aero_work_j: float
    grade_work_j: float
    kinetic_work_j: float
    service_brake_work_j: float
    closure_residual_j: float
    closure_relative: float
    gear_shifts: int
    extrapolated_fuel_steps: int
    engine_speed_clamped_steps: int
    unmet_steps: int
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


# ---- plain-float tables --------------------------------------------------------------------
def _gearbox_out(t_turb: float, ratio: float, eff: float, i_axle: float, eta_axle: float,
                 r_m: float) -> tuple[float, float]:
    """(gearbox output torque N m, wheel force N) of turbine torque ``t_turb`` N m; the
    losses always against the power flow (efficiency divides when driven from the wheels)."""
    t_o = t_turb * ratio * eff if t_turb >= 0.0 else t_turb * ratio / eff
    t_w = t_o * i_axle * eta_axle if t_o >= 0.0 else t_o * i_axle / eta_axle
    return t_o, t_w / r_m


def _lin(xs: list, ys: list, x: float) -> float:
    """Linear interpolation on sorted breakpoints, held at the ends (np.interp on floats)."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    j = bisect_right(xs, x)
    x0 = xs[j - 1]
    return ys[j - 1] + (ys[j] - ys[j - 1]) * (x - x0) / (xs[j] - x0)


#: Fuel-map lookup grids by engine (building one takes about a second).
_GRID_CACHE: dict[int, tuple] = {}


class _Tables:
    """The bus's curves as Python lists, for a per-step loop without numpy calls."""

    def __init__(self, bus: BusParameters, ambient_on: bool) -> None:
        eng = bus.engine
        amb = bus.ambient
        # Eq. 2 exceeds 1 in air cooler or denser than the reference; the engine controller
        # still limits torque to the declared (.vfld) curve, so the factor only derates.
        self.fac = (min(1.0, float(eng.full_load_torque_nm(1.0, amb.temperature_k,
                                                           amb.dry_pressure_kpa)
                                   / eng.full_load_torque_nm(1.0))) if ambient_on else 1.0)
        fl = eng.full_load
        self.n = fl.speed_rpm.tolist()
        self.t_full = (fl.full_load_torque_nm * self.fac).tolist()
        self.t_fric = (-fl.motoring_torque_nm).tolist()
        self.t_ind_max = [a + b for a, b in zip(self.t_full, self.t_fric)]
        curve = bus.converter.curve
        self.nu = curve.speed_ratio.tolist()
        self.mu = curve.torque_ratio.tolist()
        self.mp = curve.mp1000_nm.tolist()
        self._fuel_grid(bus)

    def _fuel_grid(self, bus: BusParameters) -> None:
        engine = bus.engine
        cached = _GRID_CACHE.get(id(engine))
        if cached is None or cached[0] is not engine:
            m = engine.fuel_map
            n0, t0 = float(m.speed_rpm.min()), float(m.torque_nm.min())
            speeds = np.arange(n0, m.speed_rpm.max() + _GRID_RPM, _GRID_RPM)
            torques = np.arange(t0, m.torque_nm.max() + _GRID_NM, _GRID_NM)
            nn, tt = np.meshgrid(speeds, torques, indexing="ij")
            grid = engine.map_fuel_g_per_h(nn, tt, outside="nearest").ravel().tolist()
            if len(_GRID_CACHE) >= 8:
                _GRID_CACHE.clear()
            # The engine is kept in the entry so that its id cannot be reused while cached.
            cached = _GRID_CACHE[id(engine)] = (engine, n0, t0, len(speeds), len(torques), grid)
        _, self.g_n0, self.g_t0, self.g_nx, self.g_ny, self.grid = cached

    def fuel_g_per_h(self, n: float, t: float) -> float:
        """Bilinear on the fine grid of the fuel map (nearest value outside it), g/h."""
        x = (n - self.g_n0) / _GRID_RPM
        y = (t - self.g_t0) / _GRID_NM
        x = 0.0 if x < 0.0 else min(x, self.g_nx - 1.000001)
        y = 0.0 if y < 0.0 else min(y, self.g_ny - 1.000001)
        i, j = int(x), int(y)
        fx, fy = x - i, y - j
        g, ny = self.grid, self.g_ny
        b = i * ny + j
        return ((g[b] * (1 - fy) + g[b + 1] * fy) * (1 - fx)
                + (g[b + ny] * (1 - fy) + g[b + ny + 1] * fy) * fx)

    def converter(self, nu: float) -> tuple[float, float, float]:
        """(μ, MP1000 N m, dMP1000/dν N m) at speed ratio ν, held beyond the table."""
        xs = self.nu
        if nu <= xs[0]:
            j = 1
        elif nu >= xs[-1]:
            return self.mu[-1], self.mp[-1], 0.0
        else:
            j = bisect_right(xs, nu)
        x0, x1 = xs[j - 1], xs[j]
        s = (nu - x0) / (x1 - x0) if nu > x0 else 0.0
        slope = (self.mp[j] - self.mp[j - 1]) / (x1 - x0)
        return (self.mu[j - 1] + (self.mu[j] - self.mu[j - 1]) * s,
                self.mp[j - 1] + slope * s * (x1 - x0), slope)


def _effects(bus: BusParameters, effects) -> frozenset[str]:
    """The effects on: the bus's enabled ones and all its data effects (``effects=None``),
    or those named."""
    every = EFFECTS | bus.effect_names
    chosen = (bus.auxiliaries.enabled | bus.effect_names if effects is None
              else frozenset(effects))
    bad = sorted(chosen - every)
    if bad:
        raise BusmapError(f"unknown effect(s) {', '.join(bad)}; "
                          f"known: {', '.join(sorted(every))}")
    return chosen


class _Auxiliaries:
    """The auxiliaries' states, stepped once per step on floats; powers in W."""

    def __init__(self, bus: BusParameters, on: frozenset[str], seed, cycle: Cycle | None = None,
                 ) -> None:
        a = bus.auxiliaries
        self.on = on
        # Data effects: one step function each, over the cycle's channels.
        self.data = [(e, e.stepper(cycle.channels if cycle is not None else None))
                     for e in bus.effects if e.name in on]
        steps = len(cycle) if cycle is not None else 0
        self.data_cols = {e.name: [0.0] * steps for e, _ in self.data}
        self.data_w = self.data_known_w = 0.0
        self.alt_w = a.alternator_electrical_load_w / a.alternator_efficiency
        self.cooling = CoolingSystem(a.fan, a.coolant, a.initial_coolant_degc + 273.15)
        phase = float(np.random.default_rng(seed).uniform()) if seed is not None else 0.0
        self.aircon = AirCon(a.aircon, phase)
        self.air = AirSystem(a.air_system)
        st = a.steering
        self.steer_w_per_rpm = (st.displacement_m3 * st.drive_ratio / 60.0
                                * (st.standby_pressure_pa + a.steering_extra_pressure_pa)
                                / st.efficiency)
        self.ambient_k = bus.ambient.temperature_k
        self.ambient_pa = bus.ambient.pressure_kpa * 1000.0
        self.fan_engaged = False
        self.aircon_on = False
        self.fan_speed_rpm = 0.0

    def step_data(self, i: int, n: float) -> None:
        """The data effects' powers at step ``i`` and engine speed n: their sum ``data_w``
        and the part the engine controller knows of ``data_known_w``, W."""
        total = known = 0.0
        for effect, power_of in self.data:
            p = power_of(i, n)
            self.data_cols[effect.name][i] = p
            total += p
            if effect.known_to_engine:
                known += p
        self.data_w, self.data_known_w = total, known

    def step(self, dt: float, n: float, v: float, brake: float, fuel_power_w: float):
        """Powers (alternator, fan, aircon, air compressor, steering), W, at engine speed n."""
        on = self.on
        running = n > ENGINE_RUNNING_RPM
        alt = self.alt_w if running and "alternator" in on else 0.0
        c = self.cooling
        fan = c.step(dt, fuel_power_w, n, v, self.ambient_k)
        f = c.fan
        if "fan" in on:
            self.fan_engaged = c.engaged
            self.fan_speed_rpm = min(n * f.drive_ratio, f.rated_fan_speed_rpm) * (
                1.0 if c.engaged else f.disengaged_speed_share)
        else:
            # No fan fitted: the clutch never engages, nothing is driven.
            c.engaged, self.fan_engaged, self.fan_speed_rpm, fan = False, False, 0.0, 0.0
        ac = self.aircon.step(dt, n, self.ambient_k) if "aircon" in on else 0.0
        self.aircon_on = ac > 0.0
        air = (self.air.step(dt, n, brake, self.ambient_pa, self.ambient_k)
               if "air_compressor" in on else 0.0)
        steer = self.steer_w_per_rpm * n if running and "steering" in on else 0.0
        return alt, fan, ac, air, steer


# ---- forward --------------------------------------------------------------------------------
def _forward(bus: BusParameters, cycle: Cycle, on: frozenset[str], seed,
             driver_params: DriverParameters, coast: str | None = None) -> tuple[dict, dict]:
    from simulation.gearbox import Tcu

    tab = _Tables(bus, "ambient" in on)
    aux = _Auxiliaries(bus, on, seed, cycle)
    road, eng, gb = bus.road, bus.engine, bus.gearbox
    m, m_eff = road.mass_kg, road.effective_mass_kg
    rho = bus.ambient.air_density_kg_per_m3
    aero_c = 0.5 * rho * road.cd * road.frontal_area_m2
    mg = m * G_M_PER_S2
    r = bus.wheel_radius_m
    out_per_v = gb.axle_ratio / r * RPM_PER_RAD_S
    ratios = (0.0, *map(float, gb.ratios))
    effs = (1.0, *map(float, gb.efficiencies))
    i_a, eta_a = gb.axle_ratio, gb.axle_efficiency
    idle = eng.idle_speed_rpm
    n_floor = ENGINE_SPEED_FLOOR_SHARE * idle
    k_rpm = RPM_PER_RAD_S / eng.inertia_kg_m2  # rpm/s per N m
    gov = bus.idle_governor
    kp, ki, gov_max = gov.kp_nm_per_rpm, gov.ki_nm_per_rpm_s, gov.max_torque_nm
    lhv = bus.lhv_j_per_g
    fmax_brake = bus.max_brake_force_n
    stop_v = driver_params.stop_speed_m_per_s
    hold_brake = driver_params.hold_brake
    driver = PiDriver(driver_params)
    tcu = Tcu(gb, bus.shift)
    n_fl, t_fric_l, t_imax_l = tab.n, tab.t_fric, tab.t_ind_max
    known = bus.auxiliaries.known
    # Passengers boarding and alighting at stops: the cycle's extra mass per step (kg).
    extra = cycle.channels.get(PASSENGER_MASS_CHANNEL)
    extra = np.nan_to_num(extra).tolist() if extra is not None else None
    e_rot = road.rotating_mass_factor

    t = cycle.time_s
    steps = len(t)
    dts = np.diff(t, append=t[-1] + (t[-1] - t[-2])).tolist()
    target = cycle.speed_m_per_s.tolist()
    target_acc = (np.diff(cycle.speed_m_per_s, append=cycle.speed_m_per_s[-1])
                  / np.asarray(dts)).tolist()
    grades = cycle.grade.tolist()
    names = ("speed_m_per_s", "pedal", "brake", "gear", "lockup", "engine_speed_rpm",
             "engine_indicated_torque_nm", "engine_friction_torque_nm", "aux_torque_nm",
             "aux_known_torque_nm", "pump_torque_nm", "engine_inertia_torque_nm",
             "turbine_speed_rpm", "output_shaft_speed_rpm", "converter_speed_ratio",
             "converter_torque_ratio", "turbine_torque_nm", "gearbox_output_torque_nm",
             "wheel_force_n", "brake_force_n", "rolling_force_n", "aero_force_n",
             "grade_force_n", "acceleration_m_per_s2", "alternator_power_w", "fan_power_w",
             "aircon_power_w", "air_compressor_power_w", "steering_power_w", "fan_engaged",
             "aircon_engaged", "fan_speed_rpm", "coolant_temp_degc", "full_load_torque_nm",
             "driver_demand_indicated_torque_nm", "air_reservoir_gauge_kpa")
    cols = {k: [0.0] * steps for k in names}
    c_v, c_ped, c_brk, c_gear, c_lock, c_n = (cols[k] for k in names[:6])
    c_ti, c_tf, c_ta, c_tk, c_tp, c_tj = (cols[k] for k in names[6:12])
    c_nt, c_no, c_nu, c_mu, c_tt, c_to = (cols[k] for k in names[12:18])
    c_fw, c_fb, c_fr, c_fa, c_fg, c_acc = (cols[k] for k in names[18:24])
    c_alt, c_fan, c_ac, c_air, c_st = (cols[k] for k in names[24:29])
    c_fe, c_ace, c_nf, c_cool, c_tfl, c_dd = (cols[k] for k in names[29:35])
    c_pres = cols["air_reservoir_gauge_kpa"]

    v = target[0]
    n_prev = n_last = idle  # the engine's state, and the last row's operating speed
    # A trace may start moving: let the TCU find its gear for the initial speed first.
    for _ in range(gb.gear_count):
        tcu.step(v * out_per_v, 0.0, bus.shift.min_time_in_gear_s)
    tcu.shifts = 0
    integ = 0.0
    fuel_power = 0.0
    clamped = 0
    for i in range(steps):
        dt = dts[i]
        if extra is not None:
            mg = (m + extra[i]) * G_M_PER_S2
            m_eff = (1.0 + e_rot) * (m + extra[i])
        f_grade = mg * math.sin(math.atan(grades[i]))
        f_roll = mg * (road.f + road.k_s_per_m * v + road.w_s2_per_m2 * v * v) if v > 0 else 0.0
        f_aero = aero_c * v * v
        pedal, brake = driver.step(target[i], target_acc[i], v, dt,
                                   (f_roll + f_aero + f_grade) / m_eff)
        if coast is not None:
            pedal, brake = 0.0, 0.0  # coast-down: hands and feet off
        elif target[i] < stop_v and target_acc[i] <= 0.0:
            # The trace stands still: the driver brakes the bus to a halt and holds it
            # (the PI alone would settle against the converter's creep torque).
            pedal, brake = 0.0, max(brake, hold_brake)
        n_out = v * out_per_v
        gear, lock = tcu.step(n_out, pedal, dt)
        if coast == "neutral" or bus.neutral_at_stop and v < stop_v and pedal == 0.0:
            gear, lock = 0, False
        ratio = ratios[gear]
        n_t = n_out * ratio
        # Auxiliaries at last row's engine speed (a 0.1 s lag, far below their time scales).
        p_alt, p_fan, p_ac, p_air, p_st = aux.step(dt, n_last, v, brake, fuel_power)
        p_aux = p_alt + p_fan + p_ac + p_air + p_st
        if aux.data:
            aux.step_data(i, n_last)
            p_aux += aux.data_w
        t_aux = p_aux / (n_last * RAD_S_PER_RPM) if n_last > ENGINE_RUNNING_RPM else 0.0
        # Idle governor (engine.IdleGovernor on floats), evaluated at the new speed inside
        # the implicit step: the indicated torque it asks for is gov_0 − gov_k · n.
        gov_k = kp + ki * dt
        gov_0 = kp * idle + ki * (integ + idle * dt)
        if lock:
            n = n_t
            t_aux = p_aux / (n * RAD_S_PER_RPM) if n > ENGINE_RUNNING_RPM else 0.0
            t_imax = _lin(n_fl, t_imax_l, n)
            t_gov = min(max(gov_0 - gov_k * n, 0.0), gov_max)
            t_i = max(pedal * t_imax, t_gov)
            t_i = min(max(t_i, 0.0), t_imax)
            t_f = _lin(n_fl, t_fric_l, n)
            t_p = t_i - t_f - t_aux
            t_j, nu, mu = 0.0, 1.0, 1.0
            t_turb = t_p
            n_row = n
        else:
            # Implicit midpoint rule: the torques act at the step's midpoint speeds — the
            # engine's n_m = (n_i + n_i+1)/2 and the turbine's, halfway to where the
            # vehicle's own step takes it — so that speeds, torques and the converter's
            # speed ratio belong to one instant (a backward-Euler engine against a turbine
            # speed from the step's start put ν Δν ≈ ṅ_t Δt / n off the torque that
            # came of it). The idle governor acts on the new speed, as an ECU would.
            n = n_prev
            acc = 0.0
            for _ in range(6):
                n_m = 0.5 * (n_prev + n)
                t_imax = _lin(n_fl, t_imax_l, n_m)
                t_gov = gov_0 - gov_k * n
                governs = 0.0 < t_gov < gov_max and t_gov > pedal * t_imax
                t_gov = min(max(t_gov, 0.0), gov_max)
                t_i = max(pedal * t_imax, t_gov)
                t_i = min(max(t_i, 0.0), t_imax)
                t_f = _lin(n_fl, t_fric_l, n_m)
                t_aux_m = p_aux / (n_m * RAD_S_PER_RPM) if n_m > ENGINE_RUNNING_RPM else 0.0
                if gear:
                    n_t_m = 0.5 * (n_t + max(v + acc * dt, 0.0) * out_per_v * ratio)
                    nu = n_t_m / n_m
                    mu, mp, dmp = tab.converter(nu)
                    s2 = n_m * n_m * 1e-6
                    t_p = mp * s2
                    slope = 0.5 * (-dmp * nu * s2 / n_m + 2.0 * mp * n_m * 1e-6)
                    f_w = _gearbox_out(mu * t_p, ratio, effs[gear], i_a, eta_a, r)[1]
                    acc = (f_w - f_roll - f_aero - f_grade - brake * fmax_brake) / m_eff
                else:
                    nu, mu, t_p, slope = 1.0, 1.0, 0.0, 0.0
                resid = (n - n_prev) - dt * k_rpm * (t_i - t_f - t_aux_m - t_p)
                slope = (slope if slope > 0.0 else 0.0) + (gov_k if governs else 0.0)
                step = resid / (1.0 + dt * k_rpm * slope)
                n -= step
                if n < n_floor:
                    n = n_floor
                if -0.01 < step < 0.01:
                    break
            if n <= n_floor:
                clamped += 1
            # The final operating point, at the midpoint of the speeds found.
            n_m = 0.5 * (n_prev + n)
            t_imax = _lin(n_fl, t_imax_l, n_m)
            t_gov = min(max(gov_0 - gov_k * n, 0.0), gov_max)
            t_i = min(max(max(pedal * t_imax, t_gov), 0.0), t_imax)
            t_f = _lin(n_fl, t_fric_l, n_m)
            t_aux = p_aux / (n_m * RAD_S_PER_RPM) if n_m > ENGINE_RUNNING_RPM else 0.0
            if gear:
                n_t = 0.5 * (n_t + max(v + acc * dt, 0.0) * out_per_v * ratio)
                nu = n_t / n_m
                mu, mp, _ = tab.converter(nu)
                t_p = mp * n_m * n_m * 1e-6
                t_turb = mu * t_p
            else:
                n_t, nu, mu, t_p, t_turb = n_m, 1.0, 1.0, 0.0, 0.0
            t_j = t_i - t_f - t_aux - t_p
            # The row is the step's midpoint operating point; the state goes on from n.
            n_row = n_m
        raw = gov_0 - gov_k * n
        if 0.0 <= raw <= gov_max:  # conditional integration (anti-windup), as IdleGovernor
            integ += (idle - n) * dt
        t_o, f_w = _gearbox_out(t_turb, ratio, effs[gear], i_a, eta_a, r) if gear else (0.0, 0.0)
        f_b = brake * fmax_brake
        acc = (f_w - f_roll - f_aero - f_grade - f_b) / m_eff
        v_new = v + acc * dt
        if v_new < 0.0:
            # The brakes stop the bus; they never push it backwards.
            v_new = 0.0
            acc = -v / dt
            f_b = f_w - f_roll - f_aero - f_grade - m_eff * acc
        t_map = t_i - t_f
        fuel_power = (tab.fuel_g_per_h(n_row, t_map) if t_i > 0.0 else 0.0) * lhv / 3600.0
        c_v[i], c_ped[i], c_brk[i], c_gear[i], c_lock[i], c_n[i] = v, pedal, brake, gear, lock, n_row
        c_ti[i], c_tf[i], c_ta[i], c_tp[i], c_tj[i] = t_i, t_f, t_aux, t_p, t_j
        c_tk[i] = (((p_alt if "alternator" in known else 0.0)
                    + (p_fan if "fan" in known else 0.0)
                    + (p_ac if "aircon" in known else 0.0)
                    + (p_air if "air_compressor" in known else 0.0)
                    + (p_st if "steering" in known else 0.0) + aux.data_known_w)
                   / (n_row * RAD_S_PER_RPM)
                   if n_row > ENGINE_RUNNING_RPM else 0.0)
        c_nt[i], c_no[i], c_nu[i], c_mu[i], c_tt[i], c_to[i] = n_t, n_out, nu, mu, t_turb, t_o
        c_fw[i], c_fb[i], c_fr[i], c_fa[i], c_fg[i] = f_w, f_b, f_roll, f_aero, f_grade
        c_acc[i] = acc
        c_alt[i], c_fan[i], c_ac[i], c_air[i], c_st[i] = p_alt, p_fan, p_ac, p_air, p_st
        c_fe[i], c_ace[i], c_nf[i] = aux.fan_engaged, aux.aircon_on, aux.fan_speed_rpm
        c_cool[i] = aux.cooling.coolant_k - 273.15
        c_pres[i] = aux.air.reservoir_gauge_pa / 1000.0
        c_tfl[i] = _lin(n_fl, tab.t_full, n_row)
        c_dd[i] = pedal * t_imax
        v, n_prev, n_last = v_new, n, n_row
    cols["gear"] = np.asarray(cols["gear"], np.int64)
    for k in ("lockup", "fan_engaged", "aircon_engaged"):
        cols[k] = np.asarray(cols[k], bool)
    cols.update({f"{k}_power_w": v for k, v in aux.data_cols.items()})
    stats = {"gear_shifts": tcu.shifts, "engine_speed_clamped_steps": clamped, "unmet_steps": 0,
             "ambient_factor": tab.fac}
    return cols, stats


# ---- backward -------------------------------------------------------------------------------
def _backward(bus: BusParameters, cycle: Cycle, on: frozenset[str], seed,
              driver_params: DriverParameters) -> tuple[dict, dict]:
    tab = _Tables(bus, "ambient" in on)
    eng, gb, road = bus.engine, bus.gearbox, bus.road
    extra = cycle.channels.get(PASSENGER_MASS_CHANNEL)
    if extra is not None:  # passengers: the road load of the mass at each step
        import dataclasses
        road = dataclasses.replace(road, mass_kg=road.mass_kg + np.nan_to_num(extra))
    rho = bus.ambient.air_density_kg_per_m3
    demand = kinematic_demand(cycle, road, rho)
    v = cycle.speed_m_per_s
    r = bus.wheel_radius_m
    n_out = v / r * gb.axle_ratio * RPM_PER_RAD_S
    f_dem = demand.wheel_force_n
    # Gearbox output torque the wheels need (through the axle, its loss either way).
    t_w = f_dem * r
    t_o_req = np.where(t_w >= 0, t_w / (gb.axle_ratio * gb.axle_efficiency),
                       t_w * gb.axle_efficiency / gb.axle_ratio)
    fl_n = np.asarray(tab.n)
    t_imax_of = lambda n: np.interp(n, fl_n, tab.t_ind_max)  # noqa: E731
    t_fric_of = lambda n: np.interp(n, fl_n, tab.t_fric)  # noqa: E731
    # Standing at a stop (not at the sample that pulls away): neutral, brakes hold.
    stopped = cycle.stop & (v <= 0.0) & (demand.acceleration_m_per_s2 <= 0.0)
    rated_w = float(np.max(eng.full_load.full_load_torque_nm * eng.full_load.speed_rpm)
                    * RAD_S_PER_RPM)
    pedal = load_from_power(demand.wheel_power_w, rated_w)
    recorded = _recorded_gears(cycle, bus)
    for _ in range(1 if recorded else 3):  # TCU load ↔ engine load: a short fixed point
        gear, lock = recorded or _gears(n_out, pedal, cycle.time_s, bus)
        if bus.neutral_at_stop:
            gear = np.where(stopped, 0, gear)
            lock = lock & ~stopped
        pt = _backward_powertrain(bus, tab, n_out, gear, lock, t_o_req)
        pedal = np.clip(np.where(pt["t_pump"] > 0, (pt["t_pump"] + t_fric_of(pt["n"]))
                                 / t_imax_of(pt["n"]), 0.0), 0.0, 1.0)
    return _backward_loop(bus, tab, cycle, on, seed, demand, n_out, gear, lock, pt, t_o_req)


def _recorded_gears(cycle: Cycle, bus: BusParameters):
    """(gear, lockup) from the cycle's recorded channels, or None without both; a gear the
    gearbox does not have (park, not available) is neutral."""
    g = cycle.channels.get(RECORDED_GEAR_CHANNEL)
    lock = cycle.channels.get(RECORDED_LOCKUP_CHANNEL)
    if g is None or lock is None:
        return None
    g = np.round(np.nan_to_num(np.asarray(g, float))).astype(np.int64)
    g = np.where((g >= 1) & (g <= bus.gearbox.gear_count), g, 0)
    return g, (np.nan_to_num(np.asarray(lock, float)) > 0.5) & (g > 0)


def _gears(n_out, pedal, time_s, bus: BusParameters):
    """TCU gears along the trace; a trace that starts moving first lets the TCU settle
    into its gear at the initial speed (as the forward loop does)."""
    k = bus.gearbox.gear_count
    hold = bus.shift.min_time_in_gear_s
    lead_t = time_s[0] - hold * np.arange(k, 0, -1)
    gear, lock = gears_along_trace(np.r_[np.full(k, n_out[0]), n_out],
                                   np.r_[np.zeros(k), pedal], np.r_[lead_t, time_s],
                                   bus.gearbox, bus.shift)
    return gear[k:].astype(np.int64), lock[k:]


def _backward_powertrain(bus, tab, n_out, gear, lock, t_o_req) -> dict:
    """Engine speed and pump torque for the imposed trace (auxiliaries not yet known)."""
    gb, conv, eng = bus.gearbox, bus.converter, bus.engine
    ratio = gb.ratio_of(gear)
    eff = gb.efficiency_of(gear)
    n_t = n_out * ratio
    safe = np.where(ratio > 0, ratio, 1.0)
    t_t_req = np.where(ratio > 0, np.where(t_o_req >= 0, t_o_req / (safe * eff),
                                           t_o_req * eff / safe), 0.0)
    idle = eng.idle_speed_rpm
    fl_n = np.asarray(tab.n)
    with np.errstate(invalid="ignore", divide="ignore"):
        n_open = conv.pump_speed_for_turbine_torque_rpm(n_t, np.maximum(t_t_req, 0.0),
                                                        outside="nan")
        # Overrun: the turbine drags the engine; it settles where the pump torque equals
        # the motoring torque (fuel cut), found by a few fixed-point steps.
        n_over = np.full(n_t.shape, idle)
        for _ in range(4):
            drag = np.interp(n_over, fl_n, -np.asarray(tab.t_fric))
            n_over = conv.pump_speed_for_pump_torque_rpm(n_t, drag, outside="nan")
            n_over = np.where(np.isfinite(n_over), n_over, idle)
    n_open = np.where(t_t_req > 0, n_open, n_over)
    n_open = np.where(np.isfinite(n_open) & (n_open > idle), n_open, idle)
    n = np.where(gear == 0, idle, np.where(lock, n_t, n_open))
    state = conv.operate(n, np.where(gear == 0, n, n_t), lock, engine_torque_nm=t_t_req)
    t_pump = np.where(gear == 0, 0.0, np.where(lock, t_t_req, state.pump_torque_nm))
    return {"n": n, "n_t": np.where(gear == 0, n, n_t), "t_pump": t_pump,
            "nu": np.where(gear == 0, 1.0, state.speed_ratio),
            "mu": np.where(gear == 0, 1.0, state.torque_ratio), "ratio": ratio, "eff": eff}


def _backward_loop(bus, tab, cycle, on, seed, demand, n_out, gear, lock, pt, t_o_req):
    """Auxiliaries, engine limits and brakes along the trace (sequential states)."""
    aux = _Auxiliaries(bus, on, seed, cycle)
    eng = bus.engine
    steps = len(cycle)
    dt = np.diff(cycle.time_s, append=cycle.time_s[-1] + cycle.time_s[-1] - cycle.time_s[-2])
    n = pt["n"]
    # Engine inertia where the converter is open (with lockup it is part of e).
    w = n * RAD_S_PER_RPM
    t_j = np.where(lock, 0.0, eng.inertia_kg_m2 * np.gradient(w, cycle.time_s))
    fl_n = np.asarray(tab.n)
    t_f = np.interp(n, fl_n, tab.t_fric)
    t_imax = np.interp(n, fl_n, tab.t_ind_max)
    known = bus.auxiliaries.known
    out = {k: np.zeros(steps) for k in ("alt", "fan", "ac", "air", "st", "t_aux", "t_known",
                                         "t_i", "cool", "nf", "pres")}
    fan_on = np.zeros(steps, bool)
    ac_on = np.zeros(steps, bool)
    unmet = 0
    brake_guess = np.clip(-demand.wheel_force_n / bus.max_brake_force_n, 0.0, 1.0)
    fuel_power = 0.0
    n_l, tp_l, tj_l, tf_l, timax_l = (a.tolist() for a in (n, pt["t_pump"], t_j, t_f, t_imax))
    v_l, dt_l, br_l = cycle.speed_m_per_s.tolist(), dt.tolist(), brake_guess.tolist()
    for i in range(steps):
        powers = aux.step(dt_l[i], n_l[i], v_l[i], br_l[i], fuel_power)
        if aux.data:
            aux.step_data(i, n_l[i])
        wi = n_l[i] * RAD_S_PER_RPM
        t_aux = (sum(powers) + aux.data_w) / wi if n_l[i] > ENGINE_RUNNING_RPM else 0.0
        t_i = tp_l[i] + tj_l[i] + tf_l[i] + t_aux
        if t_i < 0.0:
            t_i = 0.0  # fuel cut: the engine gives its drag, the brakes the rest
        elif t_i > timax_l[i]:
            t_i = timax_l[i]
            unmet += 1
        fuel_power = (tab.fuel_g_per_h(n_l[i], t_i - tf_l[i]) if t_i > 0 else 0.0) \
            * bus.lhv_j_per_g / 3600.0
        for key, p in zip(("alt", "fan", "ac", "air", "st"), powers):
            out[key][i] = p
        out["t_aux"][i] = t_aux
        out["t_known"][i] = (sum(p for name, p in zip(AUXILIARIES_ORDER, powers)
                                 if name in known) + aux.data_known_w) / wi \
            if n_l[i] > ENGINE_RUNNING_RPM else 0.0
        out["t_i"][i] = t_i
        out["cool"][i] = aux.cooling.coolant_k - 273.15
        out["nf"][i] = aux.fan_speed_rpm
        out["pres"][i] = aux.air.reservoir_gauge_pa / 1000.0
        fan_on[i], ac_on[i] = aux.fan_engaged, aux.aircon_on
    # What the powertrain delivers once the engine limits are applied: with the lockup
    # closed the pump torque gives way (the brakes take the rest); with it open (or in
    # neutral) the converter fixes the pump torque at these speeds and the engine's
    # inertia takes the difference.
    free = ~lock
    t_pump = np.where(free, pt["t_pump"], out["t_i"] - t_f - out["t_aux"])
    t_j = np.where(free, out["t_i"] - t_f - out["t_aux"] - t_pump, 0.0)
    gb = bus.gearbox
    n_t = pt["n_t"]
    conv_state_mu = pt["mu"]
    t_turb = np.where(lock | (gear == 0), np.where(gear == 0, 0.0, t_pump), conv_state_mu * t_pump)
    ratio, eff = pt["ratio"], pt["eff"]
    t_o = np.where(gear == 0, 0.0,
                   np.where(t_turb >= 0, t_turb * ratio * eff, t_turb * ratio / eff))
    t_w = np.where(t_o >= 0, t_o * gb.axle_ratio * gb.axle_efficiency,
                   t_o * gb.axle_ratio / gb.axle_efficiency)
    f_w = t_w / bus.wheel_radius_m
    f_b = f_w - demand.wheel_force_n
    # Traction short of the demand (beyond full load) cannot be made up by braking.
    unmet += int(np.sum(f_b < -1.0))
    forces = demand.forces
    accel = demand.acceleration_m_per_s2
    stop_hold = cycle.stop & (cycle.speed_m_per_s <= 0.0) & (accel <= 0.0)
    # Held at a stop the bus does not accelerate (the central difference at the last
    # braking sample would say it does); the brakes hold against whatever acts.
    accel = np.where(stop_hold, 0.0, accel)
    f_b = np.where(stop_hold, f_w - (forces.rolling_n + forces.aero_n + forces.grade_n), f_b)
    tfl = np.interp(n, fl_n, tab.t_full)
    cols = {
        "speed_m_per_s": cycle.speed_m_per_s, "acceleration_m_per_s2": accel,
        "pedal": np.clip(np.where(out["t_i"] > 0, out["t_i"] / t_imax, 0.0), 0.0, 1.0),
        "brake": np.clip(f_b / bus.max_brake_force_n, 0.0, 1.0), "gear": gear, "lockup": lock,
        "engine_speed_rpm": n, "engine_indicated_torque_nm": out["t_i"],
        "engine_friction_torque_nm": t_f, "aux_torque_nm": out["t_aux"],
        "aux_known_torque_nm": out["t_known"], "pump_torque_nm": t_pump,
        "engine_inertia_torque_nm": t_j, "turbine_speed_rpm": n_t,
        "output_shaft_speed_rpm": n_out, "converter_speed_ratio": pt["nu"],
        "converter_torque_ratio": pt["mu"], "turbine_torque_nm": t_turb,
        "gearbox_output_torque_nm": t_o, "wheel_force_n": f_w, "brake_force_n": f_b,
        "rolling_force_n": forces.rolling_n, "aero_force_n": forces.aero_n,
        "grade_force_n": forces.grade_n, "alternator_power_w": out["alt"],
        "fan_power_w": out["fan"], "aircon_power_w": out["ac"],
        "air_compressor_power_w": out["air"], "steering_power_w": out["st"],
        "fan_engaged": fan_on, "aircon_engaged": ac_on, "fan_speed_rpm": out["nf"],
        "air_reservoir_gauge_kpa": out["pres"],
        "coolant_temp_degc": out["cool"], "full_load_torque_nm": tfl,
        "driver_demand_indicated_torque_nm": out["t_i"],
        **{f"{k}_power_w": np.asarray(v) for k, v in aux.data_cols.items()},
    }
    stats = {"gear_shifts": int(np.count_nonzero(np.diff(gear[gear > 0]))),
             "engine_speed_clamped_steps": 0, "unmet_steps": unmet, "ambient_factor": tab.fac}
    return cols, stats


# ---- result ---------------------------------------------------------------------------------
def _finish(bus: BusParameters, cycle: Cycle, cols: dict, stats: dict, mode: str,
            on: frozenset[str]) -> tuple[pl.DataFrame, SimulationSummary]:
    t = cycle.time_s
    dt = np.diff(t, append=t[-1] + (t[-1] - t[-2]))
    c = {k: np.asarray(val) for k, val in cols.items()}
    v = c["speed_m_per_s"].astype(float)
    n = c["engine_speed_rpm"].astype(float)
    t_i = c["engine_indicated_torque_nm"].astype(float)
    t_f = c["engine_friction_torque_nm"].astype(float)
    t_map = t_i - t_f
    fire = t_i > 0
    # An engine settling onto idle from below sits a hair under the map's lowest speed;
    # read that at the map's edge rather than count it as extrapolated.
    n_min = float(bus.engine.fuel_map.speed_rpm.min())
    n = np.where((n < n_min) & (n > n_min - IDLE_EDGE_RPM), n_min, n)
    fuel = np.zeros(len(t))
    outside = np.zeros(len(t), bool)
    if fire.any():
        # Exact map interpolation (Delaunay/grid of simulation.engine) on the whole run;
        # outside the map the nearest map value, and the step is flagged.
        inside = bus.engine.map_fuel_g_per_h(n[fire], t_map[fire], outside="nan")
        outside[fire] = np.isnan(inside)
        if outside.any():
            inside[np.isnan(inside)] = bus.engine.map_fuel_g_per_h(
                n[outside], t_map[outside], outside="nearest")
        fuel[fire] = inside
    extrapolated = int(outside.sum())
    t_b = t_i - t_f - c["aux_torque_nm"]
    distance = np.concatenate(([0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt[:-1])))
    m_eff = bus.road.effective_mass_kg
    frame = {
        "time_s": t, "speed_m_per_s": v, "acceleration_m_per_s2": c["acceleration_m_per_s2"],
        "distance_m": distance, "grade": cycle.grade, "gear": c["gear"].astype(np.int64),
        "lockup": c["lockup"].astype(bool), "pedal": c["pedal"], "brake": c["brake"],
        "engine_speed_rpm": c["engine_speed_rpm"], "engine_brake_torque_nm": t_b,
        "engine_friction_torque_nm": t_f,
        "aux_torque_nm": c["aux_torque_nm"], "aux_known_torque_nm": c["aux_known_torque_nm"],
        "engine_indicated_torque_nm": t_i, "fuel_rate_g_per_h": fuel,
        "fuel_rate_l_per_h": fuel / bus.fuel_density_kg_per_m3,
        "turbine_speed_rpm": c["turbine_speed_rpm"],
        "output_shaft_speed_rpm": c["output_shaft_speed_rpm"],
        "converter_speed_ratio": c["converter_speed_ratio"],
        "converter_torque_ratio": c["converter_torque_ratio"],
        "wheel_force_n": c["wheel_force_n"], "brake_force_n": c["brake_force_n"],
        **{k: c[k] for k in ("alternator_power_w", "fan_power_w", "aircon_power_w",
                             "air_compressor_power_w", "steering_power_w")},
        "fan_engaged": c["fan_engaged"].astype(bool),
        "aircon_engaged": c["aircon_engaged"].astype(bool),
        "coolant_temp_degc": c["coolant_temp_degc"],
        "ambient_temp_degc": np.full(len(t), bus.ambient.temperature_degc),
        "ambient_pressure_kpa": np.full(len(t), bus.ambient.pressure_kpa),
        "mass_kg": bus.road.mass_kg + np.nan_to_num(
            cycle.channels.get(PASSENGER_MASS_CHANNEL, np.zeros(len(t)))),
        # beyond the contract: the terms of the energy balance and what the synth may use
        "target_speed_m_per_s": cycle.speed_m_per_s,
        **{k: c[k] for k in ("pump_torque_nm", "engine_inertia_torque_nm", "turbine_torque_nm",
                             "gearbox_output_torque_nm", "rolling_force_n", "aero_force_n",
                             "grade_force_n", "fan_speed_rpm", "full_load_torque_nm",
                             "driver_demand_indicated_torque_nm", "air_reservoir_gauge_kpa")},
        "fuel_map_extrapolated": outside,
        **{f"{e.name}_power_w": c[f"{e.name}_power_w"] for e in bus.effects if e.name in on},
    }
    df = pl.DataFrame(frame)
    summary = _summary(bus, cycle, df, dt, stats, mode, on, extrapolated, m_eff)
    return df, summary


def energy_terms(df: pl.DataFrame, dt_s: np.ndarray, effective_mass_kg: float,
                 data_effects: tuple[str, ...] = ()) -> dict:
    """The energy balance's terms, J, from a result's columns (rectangle rule, row values);
    ``data_effects`` names the data effects whose ``<name>_power_w`` columns count as
    auxiliaries too."""
    col = lambda k: df[k].to_numpy().astype(float)  # noqa: E731
    w = col("engine_speed_rpm") * RAD_S_PER_RPM
    wt = col("turbine_speed_rpm") * RAD_S_PER_RPM
    wo = col("output_shaft_speed_rpm") * RAD_S_PER_RPM
    v = col("speed_m_per_s")
    e = lambda p: float(np.sum(p * dt_s))  # noqa: E731
    p_pump = col("pump_torque_nm") * w
    p_turb = col("turbine_torque_nm") * wt
    p_out = col("gearbox_output_torque_nm") * wo
    p_wheel = col("wheel_force_n") * v
    aux = {name: e(col(f"{name}_power_w")) for name in (*AUXILIARIES_ORDER, *data_effects)}
    return {
        "indicated_work_j": e(col("engine_indicated_torque_nm") * w),
        "friction_work_j": e(col("engine_friction_torque_nm") * w),
        "aux_work_j": e(col("aux_torque_nm") * w), "aux_work_by_name_j": aux,
        "brake_work_j": e(col("engine_brake_torque_nm") * w),
        "engine_inertia_work_j": e(col("engine_inertia_torque_nm") * w),
        "converter_loss_j": e(p_pump - p_turb), "gearbox_loss_j": e(p_turb - p_out),
        "axle_loss_j": e(p_out - p_wheel), "wheel_work_j": e(p_wheel),
        "traction_work_j": e(np.maximum(p_wheel, 0.0)),
        "rolling_work_j": e(col("rolling_force_n") * v), "aero_work_j": e(col("aero_force_n") * v),
        "grade_work_j": e(col("grade_force_n") * v),
        "kinetic_work_j": e(effective_mass_kg * col("acceleration_m_per_s2") * v),
        "service_brake_work_j": e(col("brake_force_n") * v),
    }


def _summary(bus, cycle, df, dt, stats, mode, on, extrapolated, m_eff) -> SimulationSummary:
    terms = energy_terms(df, dt, m_eff, tuple(e.name for e in bus.effects if e.name in on))
    fuel_g = float(np.sum(df["fuel_rate_g_per_h"].to_numpy() * dt) / 3600.0)
    fuel_l = fuel_g / bus.fuel_density_kg_per_m3
    distance = float(df["distance_m"][-1])
    duration = float(np.sum(dt[:-1]))
    sinks = ("friction_work_j", "aux_work_j", "engine_inertia_work_j", "converter_loss_j",
             "gearbox_loss_j", "axle_loss_j", "rolling_work_j", "aero_work_j", "grade_work_j",
             "kinetic_work_j", "service_brake_work_j")
    residual = terms["indicated_work_j"] - sum(terms[k] for k in sinks)
    fuel_energy = fuel_g * bus.lhv_j_per_g
    err = (df["speed_m_per_s"] - df["target_speed_m_per_s"]).abs().max()
    notes = []
    if extrapolated:
        notes.append(f"{extrapolated} steps read the fuel map outside its points (nearest value)")
    if stats["unmet_steps"]:
        notes.append(f"{stats['unmet_steps']} steps could not follow the trace (full load)")
    if stats["engine_speed_clamped_steps"]:
        notes.append(f"{stats['engine_speed_clamped_steps']} steps held the engine at its "
                     "speed floor")
    return SimulationSummary(
        mode=mode, cycle=cycle.name, effects=sorted(on), fuel_g=fuel_g, fuel_l=fuel_l,
        fuel_l_per_100km=fuel_l / distance * 1e5 if distance > 0 else float("nan"),
        distance_m=distance, duration_s=duration,
        mean_speed_km_per_h=distance / duration * 3.6 if duration > 0 else 0.0,
        max_speed_error_km_per_h=float(err) * 3.6,
        fuel_energy_j=fuel_energy,
        indicated_efficiency=(terms["indicated_work_j"] / fuel_energy if fuel_energy
                              else float("nan")),
        closure_residual_j=float(residual),
        closure_relative=(float(residual / terms["indicated_work_j"])
                          if terms["indicated_work_j"] else 0.0),
        gear_shifts=int(stats["gear_shifts"]), extrapolated_fuel_steps=extrapolated,
        engine_speed_clamped_steps=int(stats["engine_speed_clamped_steps"]),
        unmet_steps=int(stats["unmet_steps"]), notes=notes, **terms)


def coast_down(bus: BusParameters, initial_speed_m_per_s: float, duration_s: float, *,
               neutral: bool = True, grade: float = 0.0, effects: set[str] | None = None,
               dt_s: float = 0.1) -> tuple[pl.DataFrame, SimulationSummary]:
    """Let the bus roll from ``initial_speed_m_per_s`` with pedal and brake released, in
    neutral (``neutral=True``: a coast-down test, compare
    :func:`simulation.roadload.coast_down_speed_m_per_s`) or in gear (engine braking with
    fuel cut), on a constant ``grade``; same result contract as :func:`simulate`."""
    t = np.arange(0.0, duration_s + dt_s / 2, dt_s)
    speed = np.full(t.shape, float(initial_speed_m_per_s))
    cycle = Cycle(t, speed, np.full(t.shape, float(grade)), np.zeros(t.shape, bool),
                  "coast-down" + (" (neutral)" if neutral else " (in gear)"))
    on = _effects(bus, effects)
    cols, stats = _forward(bus, cycle, on, None, DriverParameters(),
                           coast="neutral" if neutral else "gear")
    return _finish(bus, cycle, cols, stats, "forward", on)


def simulate(bus: BusParameters, cycle: Cycle, *, mode: str = "forward",
             effects: set[str] | None = None, seed: int | None = None,
             driver: DriverParameters | None = None, dt_s: float = 0.1
             ) -> tuple[pl.DataFrame, SimulationSummary]:
    """Drive ``cycle`` with ``bus``; one row per time step of ``dt_s`` (the cycle is resampled).

    ``mode``: ``"forward"`` (PI driver follows the trace through the whole powertrain) or
    ``"backward"`` (the trace is imposed exactly; engine and brakes give what it needs).
    ``effects``: auxiliaries/effects switched on (``alternator``, ``fan``, ``aircon``,
    ``air_compressor``, ``steering``, ``ambient`` = full-load correction Eq. 1–2);
    ``None`` takes the bus's ``[auxiliaries] enabled``.  ``seed`` sets the phase of the
    A/C clutch cycle (``None``: phase 0, fully deterministic).  ``driver``: the PI driver's
    gains (default :class:`~simulation.driver.DriverParameters`).

    Result contract (a polars DataFrame, one row per step, values at the step's start
    and, for torques/forces, over the step; other code depends on these names/units):

    ==============================  ========================================================
    time_s                          time, s
    speed_m_per_s                   vehicle speed, m/s
    acceleration_m_per_s2           (v[i+1] − v[i]) / dt forward; central differences backward
    distance_m                      distance travelled, m
    grade                           road grade, rise/run
    gear                            int, 0 = neutral, 1..n
    lockup                          bool, lockup clutch closed
    pedal, brake                    driver's accelerator and brake, 0..1
    engine_speed_rpm                engine (pump) speed, rpm
    engine_brake_torque_nm          net flywheel torque = indicated − friction − aux, N m
                                    (= pump torque + engine inertia torque J dω/dt)
    engine_friction_torque_nm       friction + pumping losses (−motoring curve), > 0, N m
    aux_torque_nm                   all auxiliaries at the crank, N m
    aux_known_torque_nm             the auxiliaries the engine controller knows of, N m
                                    (bus ``[auxiliaries] known``)
    engine_indicated_torque_nm      brake + friction + aux, N m (SPN 513 × reference torque)
    fuel_rate_g_per_h / _l_per_h    fuel from the map (0 under fuel cut); l/h by fuel density
    turbine_speed_rpm               converter turbine = gearbox input speed, rpm
    output_shaft_speed_rpm          gearbox output speed, rpm
    converter_speed_ratio           ν = n_turbine/n_pump (1 when locked or in neutral)
    converter_torque_ratio          μ(ν) (1 when locked)
    wheel_force_n                   driveline force at the wheels, N (< 0: engine braking)
    brake_force_n                   service-brake force, N (≥ 0 while moving)
    alternator_power_w, fan_power_w, aircon_power_w, air_compressor_power_w,
    steering_power_w                mechanical power of each auxiliary at the crank, W
    fan_engaged, aircon_engaged     bool clutch states
    coolant_temp_degc               coolant temperature, °C
    ambient_temp_degc, ambient_pressure_kpa, mass_kg   the run's conditions
    ==============================  ========================================================

    Further columns (energy-balance terms and more): target_speed_m_per_s, pump_torque_nm,
    engine_inertia_torque_nm, turbine_torque_nm, gearbox_output_torque_nm, rolling_force_n,
    aero_force_n, grade_force_n, fan_speed_rpm, full_load_torque_nm (ambient-corrected),
    driver_demand_indicated_torque_nm, fuel_map_extrapolated (bool), and ``<name>_power_w``
    of each data effect on (``[[effects]]`` of the bus file: on when ``effects`` is None or
    names it; a ``cycle_channel`` effect reads the cycle's :attr:`~Cycle.channels`).
    """
    if mode not in ("forward", "backward"):
        raise BusmapError(f"mode must be 'forward' or 'backward', not {mode!r}")
    on = _effects(bus, effects)
    run = cycle.resample(dt_s)
    params = driver or DriverParameters()
    cols, stats = (_forward if mode == "forward" else _backward)(bus, run, on, seed, params)
    return _finish(bus, run, cols, stats, mode, on)
