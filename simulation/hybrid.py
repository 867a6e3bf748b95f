"""The parallel hybrid on top of the conventional bus: motor/generator, reduction gear,
ultracapacitor bank, and the per-step control tables the optimisers read.

Layout (Kitanović et al., "Dynamic Programming Study of a Hybrid Electric Powertrain
System for a Transit Bus", §2.4)::

    engine ─ converter ─┬─ gearbox ─ axle ─ wheels
                        │ (reduction gear `reductor`, efficiency η_r)
                 motor/generator ─ inverter ─ ultracapacitor bank (n modules in series)

The drive is imposed: speed, gear, lockup, engine speed and the gearbox-input (turbine
shaft) torque T_req of each step come from the conventional bus's backward (kinematic)
simulation (:func:`conventional_drive`).  The motor adds T_gb at the gearbox input:

* motoring (T_gb > 0): motor shaft torque T_m = T_gb / (reductor η_r);
  generating (T_gb < 0): T_m = T_gb η_r / reductor; motor speed n_m = reductor · n_turbine;
* engine path: the turbine now carries T_req − T_gb.  With the lockup closed that is the
  engine's pump torque at the same speed (exact).  With the converter open the model keeps
  the conventional step's converter state (speed ratio ν, torque ratio μ, hence the same
  engine speed) and scales the pump torque, ΔT_pump = ΔT_turbine / μ — the option the
  study brief allows, chosen because it keeps the engine speed (and the auxiliaries,
  engine inertia and shift points tied to it) of the recorded-like drive; a real converter
  would slip less under less torque and let the engine turn slower, so the saving it gives
  is slightly conservative;
* engine indicated torque T_i = T_i,conv − ΔT_pump, clipped to [0, full load + friction]
  (0: fuel cut); fuel from the bus's fuel map at (n, T_i − T_f) exactly as
  :mod:`simulation.vehicle` books it, so that T_gb = 0 gives the conventional fuel;
* braking: the generator takes a share of what the service brake dissipated in the
  conventional run, brought to the gearbox input through axle and gear losses; the engine
  path (drag or idle) is unchanged.

Ultracapacitor (the paper's Table 2: one module 63 F, 18 mΩ, 125 V): n modules in series
have C = C₁/n, R = n R₁, V_max = n V₁.  SOC is defined on voltage, SOC = V_oc / V_max (so
that 50–100 % holds ¾ of ½ C V_max², the 0.37 MJ per module of Table 2).  Over one step of
constant current I (> 0 discharging) the open-circuit voltage falls linearly, so the
terminal power is P = V_mid I − R I², V_mid = V_oc − I Δt / (2C): with R' = R + Δt/(2C),
I = (V_oc − √(V_oc² − 4 R' P)) / (2 R'), and the stored energy ½ C V_oc² balances the
terminal energy and the ESR loss exactly.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.interpolate import RegularGridInterpolator

from acquisition.errors import InputError

RAD_S_PER_RPM = 2.0 * math.pi / 60.0
#: Service-brake forces below this are the backward solver's round-off, not braking, N.
MIN_BRAKE_FORCE_N = 1.0


# ---- motor/generator ------------------------------------------------------------------------
@dataclass(frozen=True)
class MotorGenerator:
    """An electric machine (with its inverter): torque limits over speed and an efficiency
    map over speed × |torque|.  Torques in N m (magnitudes), speeds in rpm."""

    name: str
    limit_speed_rpm: np.ndarray
    motoring_torque_nm: np.ndarray
    generating_torque_nm: np.ndarray
    eff_speed_rpm: np.ndarray
    eff_torque_nm: np.ndarray
    efficiency: np.ndarray
    reduction_efficiency: float
    rated_power_w: float
    scale: float = 1.0

    def scaled(self, motsize: float) -> "MotorGenerator":
        """The machine with its torques × ``motsize`` (Table 3): limits and the torque axis
        of the efficiency map scale, the efficiency values do not."""
        return replace(self, motoring_torque_nm=self.motoring_torque_nm * motsize,
                       generating_torque_nm=self.generating_torque_nm * motsize,
                       eff_torque_nm=self.eff_torque_nm * motsize,
                       rated_power_w=self.rated_power_w * motsize, scale=self.scale * motsize)

    def max_motoring_torque_nm(self, speed_rpm) -> np.ndarray:
        """Largest motoring torque at ``speed_rpm`` (0 beyond the curve), N m."""
        return np.interp(np.abs(speed_rpm), self.limit_speed_rpm, self.motoring_torque_nm,
                         right=0.0)

    def max_generating_torque_nm(self, speed_rpm) -> np.ndarray:
        """Largest generating torque magnitude at ``speed_rpm``, N m."""
        return np.interp(np.abs(speed_rpm), self.limit_speed_rpm, self.generating_torque_nm,
                         right=0.0)

    def efficiency_at(self, speed_rpm, torque_nm) -> np.ndarray:
        """Machine + inverter efficiency at (rpm, |N m|), bilinear on the map, held at its
        edges."""
        if self.scale == 0.0:
            return np.ones(np.broadcast(speed_rpm, torque_nm).shape)
        interp = RegularGridInterpolator((self.eff_speed_rpm, self.eff_torque_nm),
                                         self.efficiency, bounds_error=False, fill_value=None)
        n = np.clip(np.abs(speed_rpm), self.eff_speed_rpm[0], self.eff_speed_rpm[-1])
        t = np.clip(np.abs(torque_nm), self.eff_torque_nm[0], self.eff_torque_nm[-1])
        n, t = np.broadcast_arrays(n, t)
        return interp(np.stack([n.ravel(), t.ravel()], axis=1)).reshape(n.shape)

    def electrical_power_w(self, speed_rpm, torque_nm) -> np.ndarray:
        """Power the inverter draws from the bank (> 0) or feeds it (< 0), W:
        P_mech + loss, loss = |P| (1/η − 1) motoring and |P| (1 − η) generating, P_mech = T ω.

        Below the map's lowest speed the loss is the one at that speed and torque (copper
        loss does not vanish at stall, and the map cannot say more there)."""
        t = np.asarray(torque_nm, float)
        n = np.abs(np.asarray(speed_rpm, float))
        p_mech = t * n * RAD_S_PER_RPM
        eta = self.efficiency_at(n, t)
        p_loss = np.abs(t) * np.maximum(n, self.eff_speed_rpm[0]) * RAD_S_PER_RPM
        return p_mech + np.where(t > 0, p_loss * (1.0 / eta - 1.0), p_loss * (1.0 - eta))


def load_motor(path: str | Path) -> MotorGenerator:
    """A :class:`MotorGenerator` from a TOML file (simulation/buses/pmsm175.toml's layout)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("no such motor file", path=path) from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"not valid TOML: {exc}", path=path) from None
    try:
        lim, eff = data["max_torque"], data["efficiency"]
        arrays = {k: np.asarray(v, float) for k, v in (
            ("limit_speed_rpm", lim["speed_rpm"]), ("motoring_torque_nm", lim["motoring_torque_nm"]),
            ("generating_torque_nm", lim["generating_torque_nm"]),
            ("eff_speed_rpm", eff["speed_rpm"]), ("eff_torque_nm", eff["torque_nm"]),
            ("efficiency", eff["efficiency"]))}
        motor = MotorGenerator(name=str(data.get("name", path.stem)),
                               reduction_efficiency=float(data["reduction_gear"]["efficiency"]),
                               rated_power_w=float(data["rated_power_w"]), **arrays)
    except KeyError as exc:
        raise InputError(f"missing key {exc}", path=path) from None
    except (TypeError, ValueError) as exc:
        raise InputError(f"bad table: {exc}", path=path) from None
    _check_motor(motor, path)
    return motor


def _check_motor(m: MotorGenerator, path: Path) -> None:
    n = m.limit_speed_rpm
    if not (len(n) == len(m.motoring_torque_nm) == len(m.generating_torque_nm) >= 2):
        raise InputError("[max_torque] lists must have the same length (>= 2)", path=path)
    if np.any(np.diff(n) <= 0) or np.any(np.diff(m.eff_speed_rpm) <= 0) \
            or np.any(np.diff(m.eff_torque_nm) <= 0):
        raise InputError("speed and torque axes must be strictly increasing", path=path)
    if m.efficiency.shape != (len(m.eff_speed_rpm), len(m.eff_torque_nm)):
        raise InputError(f"[efficiency] efficiency must be {len(m.eff_speed_rpm)} rows of "
                         f"{len(m.eff_torque_nm)} values", path=path)
    if np.any(m.efficiency <= 0) or np.any(m.efficiency > 1):
        raise InputError("efficiencies must lie in (0, 1]", path=path)
    if not 0 < m.reduction_efficiency <= 1:
        raise InputError("[reduction_gear] efficiency must lie in (0, 1]", path=path)


# ---- ultracapacitor bank --------------------------------------------------------------------
@dataclass(frozen=True)
class UltracapBank:
    """``modules`` ultracapacitor modules in series (Table 2), SOC on voltage.

    capacitance_f, esr_ohm, rated_voltage_v : of the bank; current_limit_a : |I| bound
    (``inf``: none); soc_min, soc_max : usable range (Table 2: 0.5–1.0).
    """

    modules: int
    capacitance_f: float
    esr_ohm: float
    rated_voltage_v: float
    current_limit_a: float
    soc_min: float
    soc_max: float

    @classmethod
    def series(cls, modules: int, module_capacitance_f: float, module_esr_ohm: float,
               module_voltage_v: float, current_limit_a: float, soc_min: float,
               soc_max: float) -> "UltracapBank":
        """n identical modules in series: C/n, n·ESR, n·V (Table 2)."""
        n = int(modules)
        return cls(n, module_capacitance_f / n, module_esr_ohm * n, module_voltage_v * n,
                   float(current_limit_a), float(soc_min), float(soc_max))

    def stored_energy_j(self, soc) -> np.ndarray:
        """½ C V², V = SOC · V_max, J."""
        return 0.5 * self.capacitance_f * (np.asarray(soc, float) * self.rated_voltage_v) ** 2

    @property
    def usable_energy_j(self) -> float:
        """Energy between soc_min and soc_max, J (Table 2's last column)."""
        return float(self.stored_energy_j(self.soc_max) - self.stored_energy_j(self.soc_min))

    def step(self, soc, power_w, dt_s: float):
        """One step of terminal power ``power_w`` (> 0 discharging) from ``soc``.

        Returns (soc_next, current_a, feasible): the current from the quadratic of the
        module docstring (the root that tends to P/V as R → 0), and ``feasible`` False where
        the bank cannot give that power, the current exceeds the limit, or the SOC leaves
        [soc_min, soc_max].  Broadcasts ``soc`` against ``power_w``."""
        c, vmax = self.capacitance_f, self.rated_voltage_v
        r_eff = self.esr_ohm + dt_s / (2.0 * c)
        v = np.asarray(soc, float) * vmax
        p = np.asarray(power_w, float)
        disc = v * v - 4.0 * r_eff * p
        ok = disc >= 0.0
        root = np.sqrt(np.where(ok, disc, 0.0))
        # (v - root)/(2R') rewritten without cancellation: 2P/(v + root)
        with np.errstate(divide="ignore", invalid="ignore"):
            current = np.where(v + root > 0, 2.0 * p / (v + root), 0.0)
        soc_next = (v - current * dt_s / c) / vmax
        tol = 1e-9
        ok &= (np.abs(current) <= self.current_limit_a * (1 + 1e-12))
        ok &= (soc_next >= self.soc_min - tol) & (soc_next <= self.soc_max + tol)
        return soc_next, current, ok


# ---- the conventional drive -----------------------------------------------------------------
@dataclass(frozen=True)
class ConventionalDrive:
    """What the hybrid inherits from the conventional bus's backward run, one value per
    step of ``dt_s`` (arrays of equal length; torques N m, speeds rpm, forces N)."""

    dt_s: float
    time_s: np.ndarray
    speed_m_per_s: np.ndarray
    gear: np.ndarray
    lockup: np.ndarray
    engine_speed_rpm: np.ndarray
    turbine_speed_rpm: np.ndarray
    turbine_torque_nm: np.ndarray
    converter_torque_ratio: np.ndarray
    indicated_torque_nm: np.ndarray
    friction_torque_nm: np.ndarray
    max_indicated_torque_nm: np.ndarray
    brake_power_at_gearbox_input_w: np.ndarray
    fuel_g: np.ndarray
    distance_m: float
    cycle: str

    @property
    def steps(self) -> int:
        return len(self.time_s)

    @property
    def fuel_total_g(self) -> float:
        return float(self.fuel_g.sum())


def conventional_drive(bus, cycle, dt_s: float) -> tuple[ConventionalDrive, dict]:
    """Simulate ``bus`` backward (the trace imposed) on ``cycle`` at ``dt_s`` and keep what
    the hybrid needs; also the run's summary as a dict.

    The service-brake power is carried to the gearbox input through the axle and gear
    (each loses its share on the way in), which is what a generator there could recover."""
    from simulation.vehicle import simulate

    df, summary = simulate(bus, cycle, mode="backward", dt_s=dt_s)
    col = lambda k: df[k].to_numpy().astype(float)  # noqa: E731
    gear = df["gear"].to_numpy()
    v = col("speed_m_per_s")
    gb = bus.gearbox
    eff = np.where(gear > 0, gb.efficiency_of(gear), 0.0)
    # The backward solver leaves round-off (~1e-11 N) where it does not brake.
    p_brake = np.where(col("brake_force_n") > MIN_BRAKE_FORCE_N,
                       col("brake_force_n") * v * gb.axle_efficiency * eff, 0.0)
    n = col("engine_speed_rpm")
    fl = bus.engine.full_load
    t_max = (np.interp(n, fl.speed_rpm, fl.full_load_torque_nm)
             - np.interp(n, fl.speed_rpm, fl.motoring_torque_nm))
    t = col("time_s")
    dt = np.diff(t, append=t[-1] + (t[-1] - t[-2]))
    drive = ConventionalDrive(
        dt_s=float(dt_s), time_s=t, speed_m_per_s=v, gear=gear.astype(np.int64),
        lockup=df["lockup"].to_numpy().astype(bool), engine_speed_rpm=n,
        turbine_speed_rpm=col("turbine_speed_rpm"), turbine_torque_nm=col("turbine_torque_nm"),
        converter_torque_ratio=col("converter_torque_ratio"),
        indicated_torque_nm=col("engine_indicated_torque_nm"),
        friction_torque_nm=col("engine_friction_torque_nm"),
        max_indicated_torque_nm=np.maximum(t_max, col("engine_indicated_torque_nm")),
        brake_power_at_gearbox_input_w=np.where((gear > 0) & (v > 0), np.maximum(p_brake, 0), 0),
        fuel_g=col("fuel_rate_g_per_h") * dt / 3600.0, distance_m=float(summary.distance_m),
        cycle=summary.cycle)
    return drive, summary.to_dict()


# ---- per-step control tables ----------------------------------------------------------------
@dataclass(frozen=True)
class ControlTables:
    """Every admissible control of every step, precomputed (arrays of steps × controls).

    gearbox_torque_nm : the motor's torque at the gearbox input T_gb; motor_speed_rpm
    (steps × 1); motor_torque_nm : at the motor shaft; motor_limit_nm : the limit in that
    direction (magnitude); electrical_power_w : at the bank terminals (> 0 discharging);
    fuel_g : engine fuel over the step; feasible : what the engine and motor allow (the
    bank's limits depend on the state and are checked by :meth:`UltracapBank.step`)."""

    gearbox_torque_nm: np.ndarray
    motor_speed_rpm: np.ndarray
    motor_torque_nm: np.ndarray
    motor_limit_nm: np.ndarray
    electrical_power_w: np.ndarray
    fuel_g: np.ndarray
    feasible: np.ndarray
    traction: np.ndarray
    braking: np.ndarray


def control_tables(drive: ConventionalDrive, bus, motor: MotorGenerator, reductor: float,
                   traction_controls: np.ndarray, braking_controls: np.ndarray) -> ControlTables:
    """The controls of the paper's §2.5 for every step:

    * traction (T_req > 0 at the gearbox input): u ∈ ``traction_controls`` (−1…1), the
      motor's share T_gb = u · min(T_req, T_max,gb) when u ≥ 0 (engine/motor torque split),
      T_gb = u · min(T_req, T_gen,gb) when u < 0 (the engine also charges the bank);
    * braking (the conventional run used the service brake): u ∈ ``braking_controls``
      (0…1), the generator's share of the brake torque at the gearbox input, up to its
      limit; the friction brake takes the rest;
    * otherwise (standing, coasting on engine drag, neutral) the motor idles (u has no
      effect).

    T_max,gb = T_max(n_m) reductor η_r, T_gen,gb = T_gen(n_m) reductor / η_r.  Fuel from
    the bus's engine (module docstring); controls the engine cannot carry (charging beyond
    full load) are infeasible."""
    eta_r = motor.reduction_efficiency
    n_t = drive.turbine_speed_rpm[:, None]
    n_m = n_t * reductor
    geared = (drive.gear > 0)[:, None]
    t_req = drive.turbine_torque_nm[:, None]
    w_t = n_t * RAD_S_PER_RPM
    mot_gb = motor.max_motoring_torque_nm(n_m) * reductor * eta_r
    gen_gb = motor.max_generating_torque_nm(n_m) * reductor / eta_r
    traction = geared & (t_req > 0)
    braking = geared & (drive.brake_power_at_gearbox_input_w[:, None] > 0) & (w_t > 0)
    traction &= ~braking
    u_t = np.asarray(traction_controls, float)[None, :]
    u_b = np.asarray(braking_controls, float)[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_brake_gb = np.where(w_t > 0, drive.brake_power_at_gearbox_input_w[:, None] / w_t, 0.0)
    t_gb = np.where(traction, np.where(u_t >= 0, u_t * np.minimum(t_req, mot_gb),
                                       u_t * np.minimum(t_req, gen_gb)),
                    np.where(braking, -u_b * np.minimum(t_brake_gb, gen_gb), 0.0))
    t_m = np.where(t_gb >= 0, t_gb / (reductor * eta_r), t_gb * eta_r / reductor)
    limit = np.where(t_gb >= 0, motor.max_motoring_torque_nm(n_m),
                     motor.max_generating_torque_nm(n_m))
    p_el = motor.electrical_power_w(n_m, t_m) if motor.scale > 0 else np.zeros_like(t_m)
    # Engine: the turbine carries T_req - T_gb; pump torque changes by that over μ (open).
    mu = np.where(drive.lockup | (drive.gear == 0), 1.0, drive.converter_torque_ratio)[:, None]
    # In braking the generator takes the service brake's share; the engine path is as it was.
    t_i = drive.indicated_torque_nm[:, None] - np.where(traction, t_gb, 0.0) / mu
    t_imax = drive.max_indicated_torque_nm[:, None]
    feasible = (t_i <= t_imax + 1e-6) | (t_gb >= 0)
    t_i = np.clip(t_i, 0.0, t_imax)
    fuel = engine_fuel_g(bus, np.broadcast_to(drive.engine_speed_rpm[:, None], t_i.shape),
                         t_i, np.broadcast_to(drive.friction_torque_nm[:, None], t_i.shape),
                         drive.dt_s)
    # Steps where the motor has nothing to do keep the conventional fuel exactly.
    idle = ~(traction | braking)
    fuel = np.where(idle | (t_gb == 0), drive.fuel_g[:, None], fuel)
    shape = t_gb.shape
    return ControlTables(t_gb, np.broadcast_to(n_m, shape).copy(), t_m, limit, p_el, fuel,
                         np.broadcast_to(feasible, shape).copy(), traction[:, 0], braking[:, 0])


def engine_fuel_g(bus, speed_rpm, indicated_torque_nm, friction_torque_nm, dt_s: float):
    """Fuel over a step, g, as :mod:`simulation.vehicle` books it: the fuel map at
    (n, T_i − T_f) where T_i > 0 (nearest map value outside it), 0 under fuel cut."""
    n = np.asarray(speed_rpm, float)
    t_i = np.asarray(indicated_torque_nm, float)
    fire = t_i > 0
    out = np.zeros(t_i.shape)
    if fire.any():
        n_min = float(bus.engine.fuel_map.speed_rpm.min())
        nf = np.maximum(n[fire], n_min)
        out[fire] = bus.engine.map_fuel_g_per_h(nf, t_i[fire] - np.asarray(friction_torque_nm)[fire],
                                                outside="nearest")
    return out * dt_s / 3600.0
